"""Run the long commands the docs show, the way tests/test_docs.py runs the short ones.

Every ``nlsoft-min`` line of a code block or inline code span in docs/*.md, README.md and
micropython/README.md is a documented command. tests/test_docs.py runs the short ones;
LONG_COMMANDS names the others, with why and how long, and this script runs them one after
another, printing each one's exit status and wall time; it exits 1 if any failed. Commands
that talk to a board (``--port`` without ``--dry-run``) are run by neither.

A command runs as ``python -m nlsoft_min ...`` in a scratch copy of the repository (the
package, weights/, docs/, tests/golden/, micropython/, node_modules/), so nothing it writes
reaches the real tree, not even the defaults next to the package (``golden record``'s
tests/golden/, ``train-all``'s weights/). Placeholders (R, W, FILE, ...) become the values
in PLACEHOLDERS, ``weights/*.json`` is expanded as a shell would, and the logs the
commands read (INPUT_LOGS) are a short twin run, collected once. Each output file a command
names (--json, --out, --markdown, ...) must exist afterwards and, for JSON, parse.

Run: ``python3 benchmarks/docs_commands.py`` (options: ``--list`` prints the long
commands and why, without running them; ``--only SUBSTRING`` runs those containing it;
``--json OUT`` writes each one's exit status and seconds).
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from nlsoft_min import data
from nlsoft_min.cli import OneLineParser

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md",
                                                ROOT / "micropython" / "README.md"]
# Y0 Y1 Y2: about the twin's neutral point [mm], inside the models' workspace.
PLACEHOLDERS = {"R": "2", "S": "0", "G": "50", "W": "weights/gru.json", "FILE": "x.csv",
                "FILE.csv": "x.csv", "Y0": "9", "Y1": "0", "Y2": "8", "PORT": "/dev/ttyUSB0",
                "N": "3", "NAME": "gru", "fc|gru|lstm": "gru", "OUT": "out.json"}
# What the package reads or writes next to itself (its ROOT) and the docs' commands use.
SCRATCH_COPIES = ("nlsoft_min", "weights", "docs", "tests/golden", "micropython",
                  "node_modules", "package.json", "package-lock.json")
# Files the docs' commands read that an earlier step (collect, log, train) writes: the logs
# are a short twin run standing in for a rig's, the weights the shipped GRU.
INPUT_LOGS = ("x.csv", "my_rig.csv", "my_rig_heldout.csv")
INPUT_LOG = {"repeats": 1, "seed": 7}
INPUT_WEIGHTS = {"weights/my_gru.json": "weights/gru.json"}
OUTPUT_OPTIONS = ("--json", "--out", "--out-dir", "--markdown", "--csv", "--plot")
# Documented commands the test suite leaves to this script: why, and the wall time of one
# run measured on the 2-core development machine, busy with other work (stopped at 60 s).
# Some are short but left out to keep the suite's share under ~60 s: the suite runs a
# command doing the same work.
LONG_COMMANDS = {
    "nlsoft-min bench": ">60 s: 5,000 timed calls per median, per model and derivative mode",
    "nlsoft-min bench --json bench.json": ">60 s: as `nlsoft-min bench`",
    "nlsoft-min collect --out FILE":
        "15.4 s; the suite runs `collect --repeats 40 --seed 1 --max-load-g 0`, the same work",
    "nlsoft-min disturb": "6.9 s; the suite runs `disturb --weights W --seed S --json ...`",
    "nlsoft-min disturb --weights W --path eight --json W.json":
        "32.4 s in the suite (2026-12-17); the suite runs the same tracking experiment with "
        "shorter windows (test_experiments.py::test_disturb_while_tracking_a_path)",
    "nlsoft-min evaluate --weights weights/fc.json weights/gru.json weights/lstm.json":
        "5.4 s; `evaluate --weights weights/*.json`, run by the suite, evaluates them too",
    "nlsoft-min figures --out docs/figures": "16.9 s: four figures from twin runs",
    "nlsoft-min footprint --json footprint.json": "30.7 s: every model and mode, in MicroPython",
    "nlsoft-min golden record": "11.5 s: records twelve closed-loop episodes",
    "nlsoft-min golden verify": ">60 s: every golden episode replayed in every runtime",
    "nlsoft-min golden verify --json report.json": ">60 s: as `nlsoft-min golden verify`",
    "nlsoft-min golden verify --json benchmarks/results/golden_verify.json":
        ">60 s: as `nlsoft-min golden verify`",
    "nlsoft-min golden verify tests/golden/lstm_*.json":
        ">60 s: 15 min 0 s on the AMD EPYC host, other jobs beside: the LSTM's 4 episodes",
    "nlsoft-min hil --simulate-device --rate 0":
        "10.1 s: the whole Eight; the suite runs the 9 s one (`--seconds 9 ... --json`)",
    "nlsoft-min robust --runs 3": "57.5 s: three runs on each variant of the twin",
    "nlsoft-min robust --runs 3 --weights W --json robust.json": "59.9 s: as `robust --runs 3`",
    "nlsoft-min table --runs 10": ">60 s: ten runs of every model on every path",
    "nlsoft-min table --runs 10 --json table.json": ">60 s: as `table --runs 10`",
    "nlsoft-min table --runs 10 --markdown docs/results.md": ">60 s: as `table --runs 10`",
    "nlsoft-min table --runs 10 --Lam 500,500": ">60 s: as `table --runs 10`",
    "nlsoft-min track --weights weights/gru.json --path pringle --runs 2 --Lam 300,300":
        "9.7 s; the suite runs `track --runs 2 --Lam 2000,2000`, the same work",
    "nlsoft-min track --weights W --path eight --runs 1":
        "11.9 s; the suite runs `track --path eight --runs 2`, the same work and more",
    "nlsoft-min track --weights W --path eight --runs 2":
        "23.8 s; the suite runs `track --path eight --runs 2`, the same work",
    "nlsoft-min train --model fc|gru|lstm --seed S --data FILE --folds 2 --out NAME.json":
        "32.8 s: 2-fold training, on the one-repeat INPUT_LOG",
    "nlsoft-min train --model fc|gru|lstm --data FILE --folds 10 --out weights/NAME.json "
    "--json OUT": "44.1 s: 10-fold training, on the one-repeat INPUT_LOG",
    "nlsoft-min train --model gru --data FILE.csv --folds 10 --out weights/my_gru.json "
    "--json -": "42.5 s: 10-fold training, on the one-repeat INPUT_LOG",
    "nlsoft-min train --model gru --data my_rig.csv --folds 10 --out weights/my_gru.json "
    "--json my_gru_report.json": "41.7 s: 10-fold training, on the one-repeat INPUT_LOG",
    "nlsoft-min train-all": ">60 s: collects the shipped data set, trains fc, gru and lstm",
    "nlsoft-min train-all --json train_all.json": ">60 s: as `nlsoft-min train-all`",
    "nlsoft-min train-all [--models gru]": ">60 s: the shipped data set, one training",
    "nlsoft-min train-all --models lstm --seed 1":
        ">60 s: 18 min 21 s on the AMD EPYC host, another job beside: the LSTM's 10 folds",
}


def fenced_blocks(text, language=None):
    """The contents of ``` blocks (of one language, if given)."""
    blocks, current, lang = [], None, None
    for line in text.splitlines():
        if line.startswith("```"):
            if current is None:
                current, lang = [], line[3:].strip()
            else:
                if language is None or lang == language:
                    blocks.append(current)
                current = None
        elif current is not None:
            current.append(line)
    return blocks


def documented_commands():
    """(file, command, inline) for every nlsoft-min line of a code block (inline False)
    or inline code span (True)."""
    out = []
    for path in DOCS:
        text = path.read_text()
        lines = [(line, False) for block in fenced_blocks(text) for line in block]
        lines += [(span, True) for span in re.findall(r"`(nlsoft-min [^`]+)`", text)]
        for line, inline in lines:
            # An inline span may wrap across lines: it reads as one line with spaces.
            line = " ".join(line.strip().removeprefix("$ ").split("#")[0].split())
            if line.startswith("nlsoft-min ") and "..." not in line and "(" not in line:
                out.append((path.name, line, inline))
    return sorted(set(out))


def unique_commands():
    """(command, files, kind) once per documented command, sorted by command."""
    found = {}
    for where, command, inline in documented_commands():
        files, inlines = found.setdefault(command, (set(), set()))
        files.add(where)
        inlines.add(inline)
    return [(c, sorted(files), kind(c, all(inlines))) for c, (files, inlines)
            in sorted(found.items())]


def command_words(command):
    """The arguments of ``command`` after ``nlsoft-min``, placeholders filled in and the
    brackets of optional parts dropped (the optional part is kept)."""
    words = [re.sub(r"^\[|\]$", "", w) for w in shlex.split(command)[1:]
             if w not in ("[", "]")]
    return [PLACEHOLDERS.get(w, w) for w in words]


def kind(command, inline):
    """How a documented command is run: "mention" (a bare command name in prose: not
    run), "board" (needs hardware: not run), "long" (LONG_COMMANDS) or "short"."""
    words = command_words(command)
    if len(words) == 1 and inline:
        return "mention"
    if "--port" in words and "--dry-run" not in words:
        return "board"
    return "long" if command in LONG_COMMANDS else "short"


def make_log(path):
    """Write the log that stands in for INPUT_LOGS to ``path``."""
    data.save(data.collect(INPUT_LOG["repeats"], INPUT_LOG["seed"]), path)


def make_scratch(dest, log):
    """Fill the folder ``dest`` with a copy of the repository's SCRATCH_COPIES (those it
    has), with ``log`` under each name in INPUT_LOGS and with INPUT_WEIGHTS."""
    for name in SCRATCH_COPIES:
        src, dst = ROOT / name, Path(dest) / name
        if src.is_dir():
            shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__"))
        elif src.is_file():
            shutil.copy2(src, dst)
    for name in INPUT_LOGS:
        shutil.copy2(log, Path(dest) / name)
    for name, src in INPUT_WEIGHTS.items():
        shutil.copy2(ROOT / src, Path(dest) / name)


def run(command, cwd, timeout=None):
    """Run the documented ``command`` in the scratch folder ``cwd``; return its
    CompletedProcess, its wall time [s] and what is wrong with its output files."""
    cwd = Path(cwd)
    words = []
    for w in command_words(command):  # as a shell would, weights/*.json becomes the files
        matches = sorted(str(p.relative_to(cwd)) for p in cwd.glob(w)) if "*" in w else []
        words += matches or [w]
    outputs = [cwd / v for o, v in zip(words, words[1:]) if o in OUTPUT_OPTIONS and v != "-"]
    before = {p: p.stat().st_mtime_ns for p in outputs if p.is_file()}
    t0 = time.perf_counter()
    # -m puts cwd first on sys.path: the scratch copy's package runs, and its defaults
    # (tests/golden/, weights/ beside the package) are in the scratch copy too.
    done = subprocess.run([sys.executable, "-m", "nlsoft_min", *words], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)
    seconds = time.perf_counter() - t0
    problems = []
    for p in outputs:
        if not p.exists():
            problems.append(f"{p.relative_to(cwd)}: not written")
        elif p in before and p.stat().st_mtime_ns == before[p]:
            problems.append(f"{p.relative_to(cwd)}: left as it was")
        elif p.suffix == ".json":
            try:
                json.loads(p.read_text())
            except ValueError as e:
                problems.append(f"{p.relative_to(cwd)}: not JSON ({e})")
    return done, seconds, problems


def main():
    parser = OneLineParser(description=__doc__.splitlines()[0])
    parser.add_argument("--list", action="store_true", help="print the long commands; run none")
    parser.add_argument("--only", default="", metavar="SUBSTRING",
                        help="run only the long commands containing SUBSTRING")
    parser.add_argument("--json", metavar="OUT", help="write exit status and seconds here")
    args = parser.parse_args()

    commands = unique_commands()
    chosen = [c for c, _, k in commands if k == "long" and args.only in c]
    if args.list:
        for c in chosen:
            print(f"{c}\n    {LONG_COMMANDS[c]}")
        for c in (c for c, _, k in commands if k == "board" and args.only in c):
            print(f"{c}\n    not run: needs a board")
        return 0
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.csv"
        make_log(log)
        for i, c in enumerate(chosen):
            scratch = Path(tmp) / str(i)
            scratch.mkdir()
            make_scratch(scratch, log)
            done, seconds, problems = run(c, scratch)
            failed = done.returncode != 0 or problems
            print(f"{'FAIL' if failed else 'ok  '} exit {done.returncode} {seconds:8.1f} s  {c}",
                  flush=True)
            for line in problems + (done.stderr.splitlines()[-1:] if done.returncode else []):
                print(f"     {line}")
            results.append({"command": c, "exit": done.returncode, "seconds": round(seconds, 1),
                            "problems": problems})
            shutil.rmtree(scratch)  # each command gets a fresh copy; keep the disk small
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 1 if any(r["exit"] or r["problems"] for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
