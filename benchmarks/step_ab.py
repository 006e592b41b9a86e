"""The control step's time on this tree against another revision's, interleaved.

    python3 benchmarks/step_ab.py --rev 880493a --json benchmarks/results/step_ab.json

On a host whose speed drifts from minute to minute (the 2-core EPYC of 2026-12-23 moved
by up to two times), two ``nlsoft-min bench`` runs made minutes apart compare the hosts'
moods as much as the code. This checks the revision out into a temporary git worktree
and times both trees in alternating child processes (``--rounds`` of each), every
model and derivative mode, N = 3, at the twin's start pose with ``bench``'s own step
timer (``experiments._step_ms``, each tree's); it reports each tree's median over the
rounds of the per-round medians, and their ratio. The child
processes import nlsoft_min from their tree through PYTHONPATH, so neither tree's code
is loaded into this process.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MODELS = ("fc", "gru", "lstm")
MODES = ("stencil", "stencil-shared", "backprop", "chain")

# Run in a child process, with PYTHONPATH set to the tree to time: one line of JSON. The
# timing is bench's own (experiments._step_ms), so both trees are timed by their own code.
CHILD = """
import json, sys
from nlsoft_min.experiments import _step_ms
from nlsoft_min.files import ROOT
from nlsoft_min.model import load_model
from nlsoft_min.plant import PlantParams, SoftActuator
models, modes, steps = sys.argv[1].split(","), sys.argv[2].split(","), int(sys.argv[3])
params = PlantParams()
obs = SoftActuator(params, seed=0).reset()
out = {f"{arch}/{mode}": _step_ms(load_model(ROOT / "weights" / f"{arch}.json"), 3, mode,
                                  obs.sensors, obs.position_mm, params.u_start_rad, steps)
       for arch in models for mode in modes}
print(json.dumps({"root": str(ROOT), "step_ms": out}))
"""


def time_tree(tree: Path, models, modes, steps: int, cwd: str) -> dict:
    """{model/mode: median step [ms]} of one child process on ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    done = subprocess.run([sys.executable, "-c", CHILD, ",".join(models), ",".join(modes),
                           str(steps)], cwd=cwd, env=env, capture_output=True, text=True,
                          check=True)
    result = json.loads(done.stdout)
    if Path(result["root"]).resolve() != tree.resolve():
        raise RuntimeError(f"the child imported nlsoft_min from {result['root']}, not {tree}")
    return result["step_ms"]


def compare(rev: str, models=MODELS, modes=MODES, rounds: int = 4, steps: int = 3000,
            log=print) -> dict:
    """Both trees, ``rounds`` alternating child processes each; medians and ratios."""
    runs = {"this tree": [], rev: []}
    with tempfile.TemporaryDirectory() as scratch:
        other = Path(scratch) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(other), rev],
                       check=True, capture_output=True, text=True)
        try:
            for r in range(rounds):
                for name, tree in ((rev, other), ("this tree", ROOT)):
                    runs[name].append(time_tree(tree, models, modes, steps, scratch))
                    log(f"round {r + 1}/{rounds}: {name}")
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(other)], check=True, capture_output=True, text=True)
    keys = list(runs["this tree"][0])
    median = {name: {k: statistics.median(run[k] for run in rs) for k in keys}
              for name, rs in runs.items()}
    return {"rev": rev, "rounds": rounds, "steps": steps, "N": 3, "median_step_ms": median,
            "ratio_this_tree_to_rev": {k: median["this tree"][k] / median[rev][k]
                                       for k in keys},
            "runs_step_ms": runs}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rev", required=True, help="git revision to compare with")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--json", help="write the report here")
    args = parser.parse_args()
    for name in ("rounds", "steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} {getattr(args, name)}: must be at least 1")
    try:
        report = compare(args.rev, rounds=args.rounds, steps=args.steps)
    except subprocess.CalledProcessError as e:
        last = ((e.stderr or "").strip().splitlines() or [f"exit status {e.returncode}"])[-1]
        print(f"step_ab: {' '.join(e.cmd[:4])} ...: {last}", file=sys.stderr)
        return 2
    for key, ratio in report["ratio_this_tree_to_rev"].items():
        print(f"{key:20s} {args.rev} {report['median_step_ms'][args.rev][key]:.3f} ms, "
              f"this tree {report['median_step_ms']['this tree'][key]:.3f} ms, "
              f"ratio {ratio:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
