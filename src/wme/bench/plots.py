"""Figures of the pendulum policy-evaluation study (experiments.md [E1], paper Fig. 1).

Each function draws one PNG with matplotlib's object-oriented API on an Agg canvas (no
pyplot, no global backend switch, nothing shown on screen) and returns the path written.

- :func:`plot_offline_vs_real_states` (Fig. 1a): offline states vs real future states of the
  target policy.
- :func:`plot_weighted_loss_curves` (Fig. 1b): weighted loss L_hat(theta_i) per iteration,
  mean +- std over seeds, one curve per weighted method.
- :func:`plot_simulated_states` (Fig. 1c): simulated future states (d^pi in a model) drawn over
  the offline states coloured by the density-ratio weight w on a log colour scale.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

METHOD_LABELS = {
    "erm": "ERM",
    "simplified": "Alg. 2 (simplified)",
    "full": "Alg. 1 (full, descent on L_hat from Alg. 2)",
    "full_from_erm": "Alg. 1 (descent from ERM)",
    "full_authors": "Alg. 1 (authors' variant)",
    "full_weighted_fit": "Alg. 1 (old weighted-fit-centred scheme)",
}
"""Legend labels of the evaluation methods."""

_METHOD_COLORS = {"erm": "tab:gray", "simplified": "tab:blue", "full": "tab:red", "full_from_erm": "tab:pink",
                  "full_authors": "tab:orange",
                  "full_weighted_fit": "tab:purple"}


def _save(fig: Figure, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    return path


def _states(x, name: str) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or x.shape[1] < 2:
        raise ValueError(f"{name} must be (n, >=2) with columns (th, thdot, ...), got shape {x.shape}")
    return x[:, :2]


def plot_offline_vs_real_states(offline_states, real_states, path: str, *,
                                title: str = "Offline states vs real future states of the target policy") -> str:
    """Fig. 1(a): scatter of th vs thdot.

    Args:
      offline_states: (N, 2) states of the offline data D.
      real_states: (M, 2) states visited by the target policy in the real pendulum.
      path: PNG file to write.
    """
    off = _states(offline_states, "offline_states")
    real = _states(real_states, "real_states")
    fig = Figure(figsize=(6.0, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    ax.scatter(off[:, 0], off[:, 1], s=6, c="tab:gray", alpha=0.5, label=f"offline data (N={len(off)})")
    ax.scatter(real[:, 0], real[:, 1], s=6, c="tab:orange", alpha=0.5,
               label=f"real future states of pi (M={len(real)})")
    ax.set_xlabel(r"$\theta$ (0 = upright)")
    ax.set_ylabel(r"$\dot\theta$")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8, markerscale=2)
    return _save(fig, path)


def plot_weighted_loss_curves(histories: Mapping[str, Sequence[Sequence[Mapping]]], path: str, *,
                              key: str = "weighted_loss") -> str:
    """Fig. 1(b): learning curves of the weighted loss, mean +- std over seeds.

    Args:
      histories: method -> per seed a list of checkpoint dicts (``EvaluationResult.history``)
        with a ``key`` entry; checkpoint i is iteration i (0 = the ERM start). Seeds with
        different lengths are truncated to the shortest. Methods with one checkpoint (ERM)
        are drawn as a horizontal reference line.
      path: PNG file to write.
    """
    fig = Figure(figsize=(6.0, 4.5))
    ax = fig.add_subplot(1, 1, 1)
    drawn = 0
    for method, per_seed in histories.items():
        per_seed = [h for h in per_seed if len(h) > 0]
        if not per_seed:
            continue
        length = min(len(h) for h in per_seed)
        vals = np.array([[float(h[i][key]) for i in range(length)] for h in per_seed])  # (seeds, K+1)
        mean = np.nanmean(vals, axis=0)
        std = np.nanstd(vals, axis=0, ddof=1) if vals.shape[0] > 1 else np.zeros_like(mean)
        color = _METHOD_COLORS.get(method)
        label = f"{METHOD_LABELS.get(method, method)} ({vals.shape[0]} seed{'s' if vals.shape[0] > 1 else ''})"
        if length == 1:
            ax.axhline(mean[0], color=color, ls="--", lw=1, label=label)
        else:
            it = np.arange(length)
            ax.plot(it, mean, marker="o", ms=3, color=color, label=label)
            ax.fill_between(it, mean - std, mean + std, color=color, alpha=0.2)
        drawn += 1
    if drawn == 0:
        ax.text(0.5, 0.5, "no weighted method was run", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("iteration i (0 = ERM model)")
    ax.set_ylabel(r"weighted loss $\hat L(\theta_i)$" if key == "weighted_loss" else key)
    ax.set_title("Weighted loss from the ERM start (mean $\\pm$ std over seeds)", fontsize=10)
    if drawn:
        ax.legend(fontsize=8)
    return _save(fig, path)


def plot_simulated_states(offline_states, panels: Sequence[tuple[str, np.ndarray, np.ndarray]], path: str,
                          *, weight_floor: float = 1e-4) -> str:
    """Fig. 1(c): one panel per model: simulated states over offline states coloured by w.

    Args:
      offline_states: (N, 2) offline states.
      panels: (title, simulated_states (M, 2), weights (N,)) per panel; the weights are the
        density-ratio weights w = d^pi_theta / d^D of that model at the offline rows (mean 1).
        Colours use one shared logarithmic scale over all panels; weights below
        ``weight_floor`` (e.g. exact zeros of relu(r)) are drawn at the floor.
      path: PNG file to write.
    """
    off = _states(offline_states, "offline_states")
    if len(panels) == 0:
        raise ValueError("plot_simulated_states needs at least one panel")
    ws = []
    for title, sim, w in panels:
        w = np.asarray(w, np.float64).reshape(-1)
        if w.shape[0] != off.shape[0]:
            raise ValueError(f"panel {title!r}: weights have {w.shape[0]} rows, offline_states {off.shape[0]}")
        ws.append(np.maximum(np.where(np.isfinite(w), w, weight_floor), weight_floor))
    lo = max(min(float(w.min()) for w in ws), weight_floor)
    hi = max(float(w.max()) for w in ws)
    if hi <= lo:
        hi = lo * 10.0
    norm = LogNorm(vmin=lo, vmax=hi)
    fig = Figure(figsize=(5.2 * len(panels) + 1.0, 4.5))
    axes = [fig.add_subplot(1, len(panels), i + 1) for i in range(len(panels))]
    sc = None
    for i, (ax, (title, sim, _), w) in enumerate(zip(axes, panels, ws)):
        sim = _states(sim, f"simulated states of {title!r}")
        order = np.argsort(w)  # large weights on top
        sc = ax.scatter(off[order, 0], off[order, 1], s=8, c=w[order], cmap="viridis", norm=norm,
                        label="offline data (colour: w)")
        ax.scatter(sim[:, 0], sim[:, 1], s=4, c="tab:red", alpha=0.35, label=f"simulated d^pi (M={len(sim)})")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel(r"$\theta$")
        if i == 0:
            ax.set_ylabel(r"$\dot\theta$")
        ax.legend(loc="upper right", fontsize=7, markerscale=2)
    fig.colorbar(sc, ax=axes, label="density-ratio weight w (log scale)")
    return _save(fig, path)


__all__ = ["METHOD_LABELS", "plot_offline_vs_real_states", "plot_simulated_states", "plot_weighted_loss_curves"]
