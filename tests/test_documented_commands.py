"""Every ``wme`` command line written in README.md and docs/*.md parses with today's command line, in the
spelling ``--help`` shows (no deprecated flag, no underscore where the help has a hyphen). The files are
read when the test runs, so it checks the README and docs that are there.

A usage synopsis is filled in before it is parsed: ``[--out DIR]`` -> ``--out DIR``, ``smoke|cpu|paper``
-> its first choice, placeholders (``PATH``, ``DIR``, ``<task>``, ...) -> example values, ``...``
(other options) dropped, ``# comments`` and line continuations handled."""

import re
from pathlib import Path

import pytest

from wme.cli import COMMANDS, parse_command

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("**/*.md"))]
HISTORY = "## History: results as they were recorded"
"""docs/experiments.md from this heading on keeps the commands as they were run (old spellings included)."""


def _current_part(path: Path) -> str:
    text = path.read_text()
    return text.split(HISTORY)[0] if path.name == "experiments.md" else text

PLACEHOLDERS = {"PATH": "data.hdf5", "DIR": "runs/x", "D": "hopper-medium", "S": "1", "N": "2", "F": "1.0",
                "A": "0.2", "NAME": "hopper-medium", "<task>": "hopper", "<name>": "hopper-medium",
                "<kind>": "medium", "ID": "mujoco/hopper/medium-v0"}
WORDS = {w for k in COMMANDS for w in k}


def _candidates(text: str):
    """(file line, command line) of every ``wme ...`` in fenced code blocks and inline code spans."""
    out = []
    in_block, buf, start = False, "", 0
    for i, line in enumerate(text.splitlines(), 1):
        if line.strip().startswith("```"):
            in_block = not in_block
            continue
        if in_block:
            s = line.strip()
            if s.startswith("$ "):
                s = s[2:]
            if buf:
                buf += " " + s
            elif s.startswith("wme ") or re.match(r"^(\w+=\S+ )+wme ", s):
                buf, start = s, i
            else:
                continue
            if buf.endswith("\\"):
                buf = buf[:-1]
                continue
            out.append((start, buf))
            buf = ""
    for m in re.finditer(r"`([^`\n]*(?:\n[^`\n]*)?)`", text):  # inline spans (one may wrap a line)
        span = " ".join(m.group(1).split())
        if span.startswith("wme "):
            out.append((text.count("\n", 0, m.start()) + 1, span))
    return out


def _words(cmd: str) -> tuple[list[str], bool]:
    """(the command line's words after ``wme``, filled in; whether it elides options with ``...``)."""
    cmd = re.sub(r"^(\w+=\S+ )+", "", cmd)  # VAR=value prefixes
    cmd = re.split(r"\s#", cmd)[0]
    cmd = re.sub(r"\[([^\[\]]*)\]", r"\1", cmd)  # optional parts given
    toks, elided = [], False
    for t in cmd.split()[1:]:
        if t in ("|", "&&", ";", ">", "2>&1"):
            break
        if t in ("...", "…"):
            elided = True
            if toks and toks[-1].startswith("--"):  # "--datasets ...": some values: drop the option
                toks.pop()
            continue
        if "|" in t and not t.startswith("--"):
            t = t.split("|")[0]
        toks.append(PLACEHOLDERS.get(t, t))
    return toks, elided


def _documented():
    seen = []
    for path in DOCS:
        for line, cmd in _candidates(_current_part(path)):
            words, elided = _words(cmd)
            if not words or words[0] not in WORDS:  # prose ("wme does ...") or a shell pipe
                continue
            seen.append(pytest.param(words, elided, id=f"{path.relative_to(ROOT)}:{line}"))
    return seen


@pytest.mark.parametrize("argv,elided", _documented())
def test_documented_command_parses_as_written(argv, elided, capsys):
    if "--help" in argv or "-h" in argv:
        return
    named = tuple(a for a in argv if not a.startswith("-"))
    just_a_name = any(named[:len(k)] == k and len(argv) == len(k) for k in COMMANDS)  # `wme train` in a sentence
    try:
        parse_command(argv)
    except SystemExit as e:
        pytest.fail(f"`wme {' '.join(argv)}` does not parse (exit {e.code}): {capsys.readouterr().err.strip()}")
    except Exception as e:  # noqa: BLE001 - the message names what is wrong
        if type(e).__name__ == "_Listing":  # a group (`wme bench`): lists its commands
            return
        if "missing " in str(e) and "required" in str(e) and (elided or just_a_name):
            pass
        else:
            pytest.fail(f"`wme {' '.join(argv)}`: {e}")
    err = capsys.readouterr().err
    assert "deprecated" not in err, f"`wme {' '.join(argv)}` uses an old spelling: {err.strip()}"
    flags = [a for a in argv if a.startswith("--")]
    assert all("_" not in f.split("=")[0] for f in flags), f"`wme {' '.join(argv)}`: write the flags as --help does (hyphens)"


def test_the_docs_hold_commands():
    assert len(_documented()) >= 10
