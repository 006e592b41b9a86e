"""A real MicroPython interpreter for the tests and the ``golden``/``footprint`` commands.

The official MicroPython WebAssembly build (npm package
``@micropython/micropython-webassembly-pyscript``, pinned with its lock file in the
repository's ``package.json``) runs under Node.js: ``run`` writes files into its file
system (the board's flash), changes into ``cwd`` and runs the code. That build has
``json``, ``math``, ``gc`` and ``time.ticks_us`` and double-precision floats, but no
ulab, so the port runs there on its pure-Python array backend.

``nlsoft-min install-micropython`` (part of the README's test command) checks for
Node.js and npm and runs ``npm ci`` in the repository.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
from pathlib import Path

from nlsoft_min.errors import InputError
from nlsoft_min.files import ROOT  # package.json and micropython/ are there

NPM_PACKAGE = "@micropython/micropython-webassembly-pyscript"
RUNNER = Path(__file__).resolve().parent / "mpvm.mjs"
HEAP_BYTES = 8 * 1024 * 1024  # an ESP32-WROVER with PSRAM offers ~4 MB; 8 MB leaves room
NODE_HELP = ("Node.js 18 or newer, with npm, is needed to run MicroPython here: install it "
             "(Debian/Ubuntu: apt install nodejs npm; or https://nodejs.org), then run "
             "nlsoft-min install-micropython")


class MicroPythonError(RuntimeError):
    """The MicroPython program raised; ``str`` is its traceback."""


def node() -> str:
    """The node executable, or InputError saying what to install."""
    exe = shutil.which("node")
    if exe is None:
        raise InputError(NODE_HELP)
    return exe


def package_module() -> Path:
    """micropython.mjs of the installed npm package, or InputError saying how to get it."""
    module = ROOT / "node_modules" / NPM_PACKAGE / "micropython.mjs"
    if not module.is_file():
        raise InputError(f"{module}: the MicroPython WebAssembly package is not installed: "
                         "run nlsoft-min install-micropython")
    return module


def install() -> None:
    """``npm ci`` in the repository: the pinned MicroPython WebAssembly package."""
    node()
    npm = shutil.which("npm")
    if npm is None:
        raise InputError(NODE_HELP)
    if not (ROOT / "package-lock.json").is_file():
        raise InputError(f"{ROOT / 'package-lock.json'}: missing, cannot pin the MicroPython "
                         "package (run from a checkout of the repository)")
    done = subprocess.run([npm, "ci", "--no-audit", "--no-fund"], cwd=ROOT,
                          capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise InputError(f"npm ci in {ROOT} failed: {last}")


def board_files(folder, prefix="/board") -> dict:
    """{path in the VM: text} for every .py and .json file under ``folder``."""
    folder = Path(folder)
    files = {}
    for path in sorted(folder.rglob("*")):
        if path.suffix in (".py", ".json") and "__pycache__" not in path.parts:
            files[f"{prefix}/{path.relative_to(folder).as_posix()}"] = path.read_text()
    return files


def run(code: str, files: dict | None = None, cwd: str = "/board",
        heap_bytes: int = HEAP_BYTES, timeout_s: float = 600.0) -> str:
    """Run ``code`` under MicroPython with ``files`` ({path: text or bytes}) on its file system;
    return what it printed. Raises MicroPythonError with the traceback if it raised."""
    files = {path: {"base64": base64.b64encode(content).decode("ascii")}
             if isinstance(content, bytes) else content for path, content in (files or {}).items()}
    files.setdefault(cwd.rstrip("/") + "/.keep", "")
    job = json.dumps({"files": files, "cwd": cwd, "code": code, "heap_bytes": heap_bytes})
    done = subprocess.run([node(), str(RUNNER), str(package_module())], input=job,
                          capture_output=True, text=True, timeout=timeout_s)
    if done.returncode != 0:
        raise MicroPythonError(done.stderr.strip() or f"node exited {done.returncode}")
    return done.stdout
