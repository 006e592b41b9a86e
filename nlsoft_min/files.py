"""Where the repository keeps its files, and writing files so that a failure never
damages what is already on disk."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

from nlsoft_min.errors import InputError

ROOT = Path(__file__).resolve().parent.parent  # the repository (an editable install's)
WEIGHTS_DIR = ROOT / "weights"  # the shipped weights, weights/NAME.json
MICROPYTHON_DIR = ROOT / "micropython"  # the port and the ESP32 application


def shipped_weights(name: str) -> Path:
    """The shipped weights file of model ``name`` (fc, gru, lstm)."""
    return WEIGHTS_DIR / f"{name}.json"


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, binary: bool = False):
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    The temporary file sits in the same folder (os.replace cannot cross file systems),
    under a unique name, opened with "x" so it never overwrites anything; its mode
    follows the umask, like any new file. On any error it is removed and ``path`` is
    left as it was; an OSError becomes an InputError naming ``path``.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(f"{path}: folder '{path.parent}' does not exist")
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb" if binary else "x", encoding=None if binary else "utf-8") as f:
            yield f
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise InputError(f"{path}: cannot write ({e.strerror or e})") from e
        raise


def check_folder(name, folder) -> Path:
    """folder as a Path, or InputError naming it (``name``: the option or the path itself)
    when it is missing or is a file."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{name}: not a folder")
    if not folder.is_dir():
        raise InputError(f"{name}: folder does not exist")
    return folder
