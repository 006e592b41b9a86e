"""Where the repository keeps its files, and writing files so that a failure never
damages what is already on disk."""

from __future__ import annotations

import contextlib
import os
import secrets
import tempfile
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
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically
    (or, if ``path`` is a symlink, the file it points to). A read-only ``path`` is not
    replaced.

    The temporary file sits in the same folder (os.replace cannot cross file systems),
    under a unique name, opened with "x" so it never overwrites anything; its mode
    follows the umask, like any new file. On any error it is removed and ``path`` is
    left as it was; an OSError becomes an InputError naming ``path``.
    """
    path = Path(path)
    target = _target(path, path)
    if not target.parent.is_dir():
        raise InputError(f"{path}: folder '{path.parent}' does not exist")
    tmp = target.with_name(f".{target.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with open(tmp, "xb" if binary else "x", encoding=None if binary else "utf-8") as f:
            yield f
        os.replace(tmp, target)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise InputError(f"{path}: cannot write ({e.strerror or e})") from e
        raise


def check_folder(name, folder) -> Path:
    """folder as a Path, or InputError naming it (``name``: the option or the path itself)
    when it is missing, is a file, or takes no new file."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{name}: not a folder")
    if not folder.is_dir():
        raise InputError(f"{name}: folder does not exist")
    _probe(name, folder)
    return folder


def check_writable(name, path) -> None:
    """InputError naming ``name`` unless ``atomic_open`` can write ``path``: not a folder,
    nor a device or pipe (which it would replace), nor a file its owner made read-only,
    in a folder that takes a new file.
    Checked before any work, so that a command never fails at its last write."""
    if Path(path).is_dir():
        raise InputError(f"{name}: is a folder, expected a file name")
    folder = _target(name, path).parent
    if not folder.is_dir():
        raise InputError(f"{name}: folder {folder} does not exist")
    _probe(name, folder)


def _target(name, path) -> Path:
    """The file ``atomic_open`` replaces for ``path``: through a symlink (the link stays a
    link); InputError naming ``name`` if it exists and is not a regular file, or is one
    this user may not write (replacing it would only need the folder's permission)."""
    target = Path(os.path.realpath(path))
    if target.exists():
        if not target.is_file():
            raise InputError(f"{name}: not a regular file (a device or a pipe?), not replaced")
        if not os.access(target, os.W_OK):
            raise InputError(f"{name}: the file is read-only, not replaced")
    return target


def _probe(name, folder: Path) -> None:
    """InputError unless a file can be made in ``folder`` (made and removed at once): a
    folder that exists may still refuse it (read-only, /proc)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".nlsoft-min-probe.", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"{name}: cannot write in {folder} ({e.strerror or e})") from None
