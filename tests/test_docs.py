"""The front door: the README and the documentation site.

- the README stays short, and each figure of its tables appears in docs/results.md (the current results);
- (that every ``wme ...`` command in the README and the docs parses: tests/test_documented_commands.py);
- no issue numbers in the README, the docs' user pages, the sources' help texts and package data, pyproject;
- each benchmark script's first docstring line names the docs page that shows its result;
- ``mkdocs build --strict`` (what ``make docs`` runs) passes: broken links, references and docstring
  problems fail it.
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
HISTORY = {"experiments.md"}  # the experiment log: its history keeps the issue numbers of its time
USER_PAGES = sorted(p for p in DOCS.glob("*.md") if p.name not in HISTORY)
NUMBER = re.compile(r"(?<![\w.])[-+]?\d[\d,]*(?:\.\d+)?")


def _numbers(text: str) -> set[str]:
    return {m.group(0).lstrip("+").replace(",", "") for m in NUMBER.finditer(text)}


def _table_rows(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("|") and not re.match(r"^\|[\s|:-]+\|$", line)]


def missing_figures(readme: str, results: str) -> list[tuple[str, str]]:
    """(figure, README row) for every number of a README table row that docs/results.md does not hold."""
    have = _numbers(results)
    return [(n, row) for row in _table_rows(readme) for n in sorted(_numbers(row)) if n not in have]


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines (at most 250)"


def test_readme_figures_appear_in_results():
    readme = (ROOT / "README.md").read_text()
    results = (DOCS / "results.md").read_text()
    assert len(_table_rows(readme)) > 10  # the headline tables are there
    missing = missing_figures(readme, results)
    assert not missing, "README figures not in docs/results.md:\n  " + "\n  ".join(f"{n}  in  {r}" for n, r in missing)


def test_missing_figure_is_caught():
    assert missing_figures("| ERM | -75.18 ± 5.00 |", "ERM -75.19 ± 5.00") == [("-75.18", "| ERM | -75.18 ± 5.00 |")]
    assert missing_figures("| x | 7,495.8 |", "7,495.8") == []


ISSUE = re.compile(r"issue[ #-]?[0-9]", re.I)


def _issue_number_hits() -> list[str]:
    files = [ROOT / "README.md", ROOT / "pyproject.toml"] + USER_PAGES
    files += [p for p in (ROOT / "src").rglob("*") if p.is_file() and p.suffix in (".py", ".json", ".md", ".txt")]
    hits = []
    for f in files:
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if ISSUE.search(line):
                hits.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()[:120]}")
    return hits


def test_no_issue_numbers_outside_the_experiment_log():
    hits = _issue_number_hits()
    assert not hits, "issue numbers mean nothing to a user:\n  " + "\n  ".join(hits)


def test_benchmark_scripts_say_what_and_where():
    scripts = sorted((ROOT / "benchmarks").rglob("*.py"))
    assert len(scripts) > 10
    bad = []
    for s in scripts:
        doc = ast.get_docstring(ast.parse(s.read_text())) or ""
        first = doc.splitlines()[0] if doc else ""
        pages = re.findall(r"docs/([a-z_]+\.md)", first)
        if not pages or not all((DOCS / p).exists() for p in pages):
            bad.append(f"{s.relative_to(ROOT)}: {first!r}")
    assert not bad, "first docstring line must name an existing docs page:\n  " + "\n  ".join(bad)


def test_benchmark_folders_are_the_studies():
    folders = {p.name for p in (ROOT / "benchmarks").iterdir() if p.is_dir()}
    assert folders == {"datasets", "pendulum", "ope", "d4rl", "peers", "performance"}, folders


@pytest.mark.slow
def test_docs_build_strict(tmp_path):
    """`make docs`: the site builds with warnings as errors (needs the `docs` extra, which `make` installs)."""
    try:
        import mkdocs  # noqa: F401
        import mkdocstrings  # noqa: F401
    except ImportError as exc:  # a failure, not a skip: `make test` installs the docs extra
        pytest.fail(f"the docs extra is not installed ({exc}); pip install -e '.[docs]'")
    env = dict(os.environ, JAX_PLATFORMS="cpu", NO_MKDOCS_2_WARNING="1",
               PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-5000:]
    site = tmp_path / "site"
    assert (site / "index.html").exists()
    cli = (site / "reference" / "cli" / "index.html").read_text()
    assert "wme bench d4rl" in cli and "--alphas" in cli  # generated from --help
    api = (site / "api" / "wme" / "index.html").read_text()
    assert "evaluate_policy" in api
