"""MkDocs hook: pages generated at build time, so that they cannot drift from their source.

- ``reference/cli.md``: the command-line reference, from the commands' own ``--help``
  (``wme.cli.main.COMMANDS``);
- ``changelog.md``: the repository's ``CHANGELOG.md``."""

from __future__ import annotations

import contextlib
import html
import importlib
import io
import os

from pathlib import Path

from mkdocs.structure.files import File

PAGE = "reference/cli.md"
ROOT = Path(__file__).resolve().parents[2]


def _help(main, words: list[str]) -> str:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
        try:
            code = main(words + ["--help"])
        except SystemExit as exc:  # tyro exits after printing the help
            code = exc.code
    if code not in (0, None):
        raise RuntimeError(f"`wme {' '.join(words)} --help` exited with {code}")
    return buf.getvalue().rstrip()


def cli_reference() -> str:
    """The page's markdown: ``wme --help``, then one section per command with its ``--help``."""
    os.environ["COLUMNS"] = "88"  # the width of the site's code blocks, whatever the terminal's
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    cli = importlib.import_module("wme.cli.main")
    parts = ["# Command line", "",
             "Generated when the site is built, from each command's own `--help`: every option with its "
             "default (the chosen `--preset`'s, where a command has presets).", "",
             "```text", _help(cli.main, []), "```", ""]
    for words, (_, summary) in cli.COMMANDS.items():
        name = " ".join(words)
        parts += [f"## wme {name}", "", html.escape(summary[:1].upper() + summary[1:]) + ".", "",
                  "```text", _help(cli.main, list(words)), "```", ""]
    return "\n".join(parts)


def on_files(files, config):
    files.append(File.generated(config, PAGE, content=cli_reference()))
    changelog = (ROOT / "CHANGELOG.md").read_text()
    files.append(File.generated(config, "changelog.md", content=changelog.replace("](docs/", "](")))
    return files
