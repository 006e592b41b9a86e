"""The docs stay true: the walk-through prints what docs/walkthrough.md shows, every
``nlsoft-min`` command line in the README's and docs' code blocks parses with today's
command line, and every short one that needs no board runs: exit status 0, and each file it
names written (JSON that parses), in a scratch copy of the repository. The long ones
(train, train-all, table, bench, golden verify, ...) are LONG_COMMANDS, with their measured
times, in benchmarks/docs_commands.py, which runs them; those talking to a board
(``--port`` without ``--dry-run``) are run by hand on the rig."""

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

from nlsoft_min.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
# The command discovery lives in the benchmark that runs the long commands; neither folder
# is a package, so its file is loaded by path: one copy of the code, sys.path untouched.
_SPEC = importlib.util.spec_from_file_location("docs_commands",
                                               ROOT / "benchmarks" / "docs_commands.py")
docs_commands = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(docs_commands)
RUN_TIMEOUT_S = 60  # the cap the LONG_COMMANDS times were measured with
SHORT = [(c, files) for c, files, kind in docs_commands.unique_commands() if kind == "short"]


def test_the_walkthrough_prints_what_the_page_shows():
    done = subprocess.run([sys.executable, "docs/walkthrough.py"], cwd=ROOT,
                          capture_output=True, text=True, check=True)
    shown = [line for block in docs_commands.fenced_blocks(
        (ROOT / "docs" / "walkthrough.md").read_text(), "text") for line in block]
    assert done.stdout.splitlines() == shown


def test_the_bring_your_own_plant_loop_prints_what_the_page_shows():
    """docs/controller.md's loop, run as shown from the repository's root."""
    text = (ROOT / "docs" / "controller.md").read_text()
    loop = "\n".join(docs_commands.fenced_blocks(text, "python")[0])
    shown = re.search(r"It prints `([^`]+)`", text).group(1)
    done = subprocess.run([sys.executable, "-c", loop], cwd=ROOT, capture_output=True,
                          text=True, check=True, timeout=120)
    assert done.stdout.strip() == shown


@pytest.mark.parametrize("where, command",
                         sorted({(w, c) for w, c, _ in docs_commands.documented_commands()}))
def test_every_documented_command_parses(where, command):
    words = docs_commands.command_words(command)
    parser = build_parser()
    if len(words) == 1:  # a mention of the command in prose: it must exist
        commands = next(a for a in parser._actions if a.dest == "command").choices
        assert words[0] in commands, f"{where}: no command `{command}`"
        return
    try:
        parser.parse_args(words)
    except SystemExit as e:
        pytest.fail(f"{where}: `{command}` does not parse (exit {e.code})")


def test_long_commands_are_documented():
    documented = {c for c, _, _ in docs_commands.unique_commands()}
    assert set(docs_commands.LONG_COMMANDS) <= documented, "stale LONG_COMMANDS entries"


@pytest.fixture(scope="module")
def input_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("input") / "log.csv"
    docs_commands.make_log(log)
    return log


@pytest.mark.parametrize("command, files", SHORT, ids=[c for c, _ in SHORT])
def test_every_short_documented_command_runs(command, files, input_log, tmp_path):
    docs_commands.make_scratch(tmp_path, input_log)
    where = ", ".join(files)
    try:
        done, _, problems = docs_commands.run(command, tmp_path, timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{where}: `{command}` ran over {RUN_TIMEOUT_S} s: add it to LONG_COMMANDS")
    last = (done.stderr.strip().splitlines() or [""])[-1]
    assert done.returncode == 0, f"{where}: `{command}` exit {done.returncode}: {last}"
    assert not problems, f"{where}: `{command}`: {'; '.join(problems)}"
