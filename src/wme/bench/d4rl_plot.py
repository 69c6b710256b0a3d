"""Figure of the D4RL grid report (:func:`wme.bench.d4rl.run_d4rl_grid`): one panel per dataset, the final
score of every seed per alpha (dots; a seed's cells joined by a grey line, the pairing of the paired
difference), the mean per alpha (black bar) and the data's own score (dashed line).

Drawn with matplotlib's object-oriented API on an Agg canvas (no pyplot, nothing shown)."""

from __future__ import annotations

import math

from matplotlib.figure import Figure

from wme.bench.plots import _save


def plot_grid_scores(report: dict, path: str) -> str:
    """Write the per-seed score figure of a :func:`~wme.bench.d4rl.build_report` dict to ``path`` (PNG);
    returns ``path``. A dataset without finished cells gets an empty panel titled "(no finished cells)"."""
    rows = report["rows"]
    alphas = [f"alpha={a:g}" for a in report["alphas"]]
    seeds = list(report["seeds"])
    n = max(len(rows), 1)
    cols = min(n, 3)
    fig = Figure(figsize=(4.2 * cols, 3.6 * math.ceil(n / cols)))
    for k, (ds, row) in enumerate(rows.items()):
        ax = fig.add_subplot(math.ceil(n / cols), cols, k + 1)
        per_seed = {s: [None] * len(alphas) for s in seeds}
        for j, a in enumerate(alphas):
            o = row["ours"][a]
            done = [s for s in seeds if s not in o["failed"]]
            for s, v in zip(done, o["values"]):
                per_seed[s][j] = v
            if o["n"]:
                ax.plot([j - 0.2, j + 0.2], [o["mean"], o["mean"]], color="black", lw=2.5, zorder=3)
        for s, vals in per_seed.items():
            pts = [(j, v) for j, v in enumerate(vals) if v is not None]
            if len(pts) > 1:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], color="0.7", lw=0.8, zorder=1)
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=22, zorder=2, color="tab:blue")
        if row.get("data") is not None:
            ax.axhline(row["data"]["normalized_score"], color="tab:red", ls="--", lw=1.2,
                       label=f"data ({row['data']['normalized_score']:.1f})")
            ax.legend(loc="best", fontsize=8)
        finished = sum(row["ours"][a]["n"] for a in alphas)
        ax.set_title(ds if finished else f"{ds} (no finished cells)", fontsize=10)
        ax.set_xticks(range(len(alphas)), alphas)
        ax.set_xlim(-0.5, len(alphas) - 0.5)
        ax.set_ylabel("D4RL-normalised score")
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"preset {report['preset']}: final score per seed (dots), mean (bar), data (dashed)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


__all__ = ["plot_grid_scores"]
