"""The docs stay true: the walk-through prints what docs/walkthrough.md shows, and every
``nlsoft-min`` command line in the README's and docs' code blocks parses with today's
command line (the long ones, train-all or table, are run by hand: their figures in docs/
name the command and its time)."""

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from nlsoft_min.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md",
                                                ROOT / "micropython" / "README.md"]
PLACEHOLDERS = {"R": "2", "S": "0", "W": "weights/gru.json", "FILE": "x.csv", "Y0": "1",
                "Y1": "2", "Y2": "3", "PORT": "/dev/ttyUSB0", "N": "3", "NAME": "gru"}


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


def test_the_walkthrough_prints_what_the_page_shows():
    done = subprocess.run([sys.executable, "docs/walkthrough.py"], cwd=ROOT,
                          capture_output=True, text=True, check=True)
    shown = [line for block in fenced_blocks((ROOT / "docs" / "walkthrough.md").read_text(),
                                             "text") for line in block]
    assert done.stdout.splitlines() == shown


def documented_commands():
    """(file, command) for every nlsoft-min line of a code block or inline code span."""
    out = []
    for path in DOCS:
        text = path.read_text()
        lines = [line for block in fenced_blocks(text) for line in block]
        lines += re.findall(r"`(nlsoft-min [^`]+)`", text)
        for line in lines:
            line = line.strip().removeprefix("$ ").split("#")[0].strip()
            if line.startswith("nlsoft-min ") and "..." not in line and "(" not in line:
                out.append((path.name, line))
    return sorted(set(out))


@pytest.mark.parametrize("where, command", documented_commands())
def test_every_documented_command_parses(where, command):
    words = [PLACEHOLDERS.get(w, w) for w in shlex.split(command)[1:]]
    words = [re.sub(r"^\[|\]$", "", w) for w in words if w not in ("[", "]")]
    parser = build_parser()
    if len(words) == 1:  # a mention of the command in prose: it must exist
        commands = next(a for a in parser._actions if a.dest == "command").choices
        assert words[0] in commands, f"{where}: no command `{command}`"
        return
    try:
        parser.parse_args(words)
    except SystemExit as e:
        pytest.fail(f"{where}: `{command}` does not parse (exit {e.code})")
