"""The control step's time on this tree against another revision's, paired in one process.

    python3 benchmarks/step_ab.py --rev d53fa56 --json benchmarks/results/step_ab.json

On the 2-core EPYC host of 2026-12-23 the step time of one process flips between two
levels, about 1.5 times apart, every few seconds: two ``nlsoft-min bench`` runs, or two
child processes, compare the host's moods as much as the code. So both trees run in
this process: the revision's ``nlsoft_min/`` is read with ``git show``, renamed to the
package ``nlsoft_rev`` (imports included) in a temporary folder, and imported beside
this tree's ``nlsoft_min``. For every model and derivative mode both controllers hold
the twin's start pose at N = 3, as ``bench`` times them (here after WARMUP steps), and
are stepped in alternating blocks (``--blocks`` each, an even number, ``--block-steps``
steps per block, which tree goes first alternating too); a block's time is the median of
its steps, and each pair of adjacent blocks gives one ratio, this tree / the revision.
The report holds the median of those paired ratios with their quartiles, and each
tree's median block time and every block time. The inputs (weights from this tree's
weights/, the twin's start from this tree's plant) are the same for both.
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import nlsoft_min
from nlsoft_min.cli import OneLineParser
from nlsoft_min.experiments import median_ms
from nlsoft_min.plant import PlantParams, SoftActuator

ROOT = Path(__file__).resolve().parent.parent
MODELS = ("fc", "gru", "lstm")
MODES = ("stencil", "stencil-shared", "backprop", "chain")
WARMUP = 200  # steps before timing, per controller
REV_PACKAGE = "nlsoft_rev"


class StepABError(Exception):
    """A revision that cannot be timed: one line for the user."""


def load_revision(rev: str, folder: Path) -> str:
    """REV's nlsoft_min/, renamed nlsoft_rev, written into ``folder`` and imported as a
    package from there (registered in sys.modules; ``unload_revision`` removes it)."""
    names = subprocess.run(["git", "-C", str(ROOT), "ls-tree", "-r", "--name-only", rev,
                            "nlsoft_min/"], check=True, capture_output=True,
                           text=True).stdout.splitlines()
    sources = [name for name in names if name.endswith(".py")]
    if not sources:
        raise StepABError(f"--rev {rev}: it has no nlsoft_min/ package")
    package = folder / REV_PACKAGE
    for name in sources:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{name}"],
                              check=True, capture_output=True, text=True).stdout
        target = package / Path(name).relative_to("nlsoft_min")
        target.parent.mkdir(parents=True, exist_ok=True)
        # Every nlsoft_min becomes nlsoft_rev, strings too: commands that start a child
        # process (footprint, golden) then name a package the child cannot import; the
        # control step, all this script runs, starts none.
        target.write_text(re.sub(r"\bnlsoft_min\b", REV_PACKAGE, text))
    spec = importlib.util.spec_from_file_location(
        REV_PACKAGE, package / "__init__.py", submodule_search_locations=[str(package)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[REV_PACKAGE] = module
    try:
        spec.loader.exec_module(module)
    except ImportError as e:
        raise StepABError(f"--rev {rev}: its nlsoft_min does not import here ({e})") from e
    return REV_PACKAGE


def unload_revision() -> None:
    """Forget every nlsoft_rev module, so a later compare() imports its own revision."""
    for name in [n for n in sys.modules if n.split(".")[0] == REV_PACKAGE]:
        del sys.modules[name]


def controller(package: str, arch: str, mode: str, start):
    """A controller of ``package`` for N = 3, reset at the start pose and warmed up."""
    ctl_mod = importlib.import_module(f"{package}.controller")
    model = importlib.import_module(f"{package}.model").load_model(
        ROOT / "weights" / f"{arch}.json")
    ctl = ctl_mod.Controller(model, ctl_mod.ControllerConfig(N=3, mode=mode))
    l, y0, u0 = start
    ctl.reset(u0, y0)
    ref = np.tile(y0, (3, 1))
    for _ in range(WARMUP):
        ctl.step(l, ref)
    _check_no_fault(ctl, package)
    return ctl, l, ref


def _check_no_fault(ctl, package: str) -> None:
    """A controller holding on a fault times the hold path, not the control step."""
    if ctl.fault is not None:
        raise StepABError(f"{package}: the controller reports the fault {ctl.fault!r} "
                          "at the start pose")


def block_ms(job, steps: int) -> float:
    """Median time of ``steps`` control steps [ms], by bench's timer (this tree's, for both)."""
    ctl, l, ref = job
    ms = median_ms(lambda: ctl.step(l, ref), steps)
    _check_no_fault(ctl, type(ctl).__module__.split(".")[0])
    return ms


def compare(rev: str, models=MODELS, modes=MODES, blocks: int = 40, block_steps: int = 300,
            log=print) -> dict:
    """Paired block ratios of this tree against ``rev`` for every model and mode."""
    if blocks < 2 or blocks % 2:
        raise StepABError(f"--blocks {blocks}: need an even number, at least 2")
    if block_steps < 2:
        raise StepABError(f"--block-steps {block_steps}: must be at least 2")
    params = PlantParams()
    obs = SoftActuator(params, seed=0).reset()
    start = (obs.sensors, obs.position_mm, params.u_start_rad)
    out = {"rev": rev, "blocks": blocks, "block_steps": block_steps, "N": 3, "cells": {}}
    if any(name.split(".")[0] == REV_PACKAGE for name in sys.modules):
        raise StepABError(f"a package {REV_PACKAGE} is already imported in this process")
    with tempfile.TemporaryDirectory() as scratch:
        try:
            other = load_revision(rev, Path(scratch))
            _cells(out, rev, other, models, modes, blocks, block_steps, start, log)
        finally:
            unload_revision()
    return out


def _rev_controller(rev, package, arch, mode, start):
    """controller() of the revision: an API it lacks is the revision's error, told so."""
    try:
        return controller(package, arch, mode, start)
    except (ImportError, AttributeError, TypeError) as e:
        raise StepABError(f"--rev {rev}: its nlsoft_min cannot be timed here "
                          f"({type(e).__name__}: {e})") from e


def _cells(out, rev, other, models, modes, blocks, block_steps, start, log) -> None:
    """Fill out["cells"]: the paired blocks of every model and mode."""
    for arch in models:
        for mode in modes:
            jobs = {rev: _rev_controller(rev, other, arch, mode, start),
                    "this tree": controller("nlsoft_min", arch, mode, start)}
            times = {rev: [], "this tree": []}
            ratios = []
            for b in range(blocks):
                order = (rev, "this tree") if b % 2 == 0 else ("this tree", rev)
                for name in order:
                    times[name].append(block_ms(jobs[name], block_steps))
                ratios.append(times["this tree"][-1] / times[rev][-1])
            q1, _, q3 = statistics.quantiles(ratios, n=4, method="inclusive")
            cell = {"ratio_median": statistics.median(ratios), "ratio_quartiles": [q1, q3],
                    "median_block_ms": {name: statistics.median(t) for name, t in times.items()},
                    "block_ms": times}  # in the order run: the host's drift shows here
            out["cells"][f"{arch}/{mode}"] = cell
            log(f"{arch + '/' + mode:20s} {rev} {cell['median_block_ms'][rev]:.3f} ms, this "
                f"tree {cell['median_block_ms']['this tree']:.3f} ms, paired ratio "
                f"{cell['ratio_median']:.3f} (quartiles {q1:.3f}-{q3:.3f})")


def main() -> int:
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rev", required=True, help="git revision to compare with")
    parser.add_argument("--blocks", type=int, default=40, help="blocks per tree, even")
    parser.add_argument("--block-steps", type=int, default=300)
    parser.add_argument("--json", help="write the report here")
    args = parser.parse_args()
    here = Path(nlsoft_min.__file__).resolve().parent.parent
    if here != ROOT:
        print(f"step_ab: nlsoft_min is imported from {here}, not from this tree {ROOT}: "
              "install this tree (pip install -e .)", file=sys.stderr)
        return 2
    try:
        report = compare(args.rev, blocks=args.blocks, block_steps=args.block_steps)
    except subprocess.CalledProcessError as e:
        last = ((e.stderr or "").strip().splitlines() or [f"exit status {e.returncode}"])[-1]
        print(f"step_ab: {' '.join(e.cmd[:4])} ...: {last}", file=sys.stderr)
        return 2
    except StepABError as e:
        print(f"step_ab: {e}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
