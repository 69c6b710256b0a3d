"""Figure of the selection benchmark (:func:`wme.bench.selection.run_benchmark`): one panel per dataset, the
regret of every run per rule (dots; a run's regrets joined by a grey line, the pairing of the paired
differences), the mean per rule (black bar) and regret 0 (the oracle, dashed).

Drawn with matplotlib's object-oriented API on an Agg canvas (no pyplot, nothing shown)."""

from __future__ import annotations

import math

from matplotlib.figure import Figure

from wme.bench.plots import _save

ORDER = ("last", "wme", "erm", "fqe")
"""The rules, left to right."""


def plot_regrets(summary: dict, path: str) -> str:
    """Write the per-run regret figure of a :func:`~wme.bench.selection.summarize` dict to ``path`` (PNG);
    returns ``path``."""
    n = max(len(summary), 1)
    cols = min(n, 3)
    fig = Figure(figsize=(4.2 * cols, 3.6 * math.ceil(n / cols)))
    for k, (ds, row) in enumerate(summary.items()):
        ax = fig.add_subplot(math.ceil(n / cols), cols, k + 1)
        rules = [r for r in ORDER if r in row["regret"]]
        runs = max((len(row["regret"][r]["per_run"]) for r in rules), default=0)
        for i in range(runs):
            pts = [(j, row["regret"][r]["per_run"][i]) for j, r in enumerate(rules)
                   if i < len(row["regret"][r]["per_run"])]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], color="0.7", lw=0.8, zorder=1)
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=22, zorder=2, color="tab:blue")
        for j, r in enumerate(rules):
            m = row["regret"][r]["mean"]
            if m is not None:
                ax.plot([j - 0.2, j + 0.2], [m, m], color="black", lw=2.5, zorder=3)
        ax.axhline(0.0, color="tab:green", ls="--", lw=1.0)
        ax.set_xticks(range(len(rules)), rules)
        ax.set_xlim(-0.5, len(rules) - 0.5)
        ax.set_title(f"{ds} ({row['runs']} runs)", fontsize=10)
        ax.set_ylabel("regret (normalised score)")
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle("regret of each selection rule per run (dots, a run's joined), mean (bar), oracle (dashed)",
                 fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


__all__ = ["plot_regrets"]
