"""FQE where it must be good: the behaviour policy of the data itself.

For the policy that logged the data, the data's own episodes are Monte-Carlo samples of its value: from each
episode start s0_m, G_m = sum_t gamma^t r_t along the logged episode. FQE's estimate Q(s0_m, pi(s0_m)) at the
same starts should match mean_m G_m (over the complete episodes: ended by termination or by the time limit,
not cut by the data's size). :func:`behaviour_check` fits FQE with each of several settings (raw or
standardised states, step budgets) and reports the estimate after every tenth of the steps (the curve that
shows whether it has stopped moving), the final estimate and its gap to the data's return in units of the
return's standard error.
"""

from __future__ import annotations

from typing import Optional

import numpy as np


def complete_episodes(data, max_steps: int = 1000) -> np.ndarray:
    """Bool (M,): episodes ended by termination or by reaching ``max_steps`` (not cut by the data's size)."""
    ends = np.flatnonzero(data.episode_ends)
    return np.asarray(data.terminals, bool)[ends] | (data.episode_lengths() >= max_steps)


def behaviour_check(data, policy, configs: dict, *, gamma: float = 0.99, seed: int = 0,
                    max_steps: int = 1000, progress: bool = False, action_samples: int = 16) -> dict:
    """{"data_return": mean G_m, "data_return_se", "episodes", "runs": {name: {estimate, standard_error, curve,
    steps, seconds, gap, gap_in_se}}} for ``policy`` (the data's behaviour policy, ``(obs, key) -> action``,
    stochastic as it logged) and every :class:`~wme.baselines.fqe.FQEConfig` of ``configs``; estimate and gap
    over the complete episodes' starts only (:func:`complete_episodes`). ``action_samples``: the jax backend's
    draws of the policy's action per state (:func:`wme.baselines.fqe_jax.fqe_evaluate_batch`)."""
    from wme.baselines.fqe import fqe_evaluate

    keep = complete_episodes(data, max_steps)
    if not keep.any():
        raise ValueError("the data has no complete episode to compare FQE with")
    g = np.asarray(data.episode_returns(gamma), np.float64)[keep]
    se_g = float(g.std(ddof=1) / np.sqrt(g.size)) if g.size > 1 else 0.0
    out = {"data_return": float(g.mean()), "data_return_se": se_g, "episodes": int(g.size),
           "episodes_all": int(keep.size), "gamma": gamma, "runs": {}}
    for name, cfg in configs.items():
        r = fqe_evaluate(data, policy, gamma=gamma, seed=seed, config=cfg, progress=progress,
                         action_samples=action_samples)
        v = np.asarray(r.initial_values, np.float64).reshape(-1)[keep]
        est = float(v.mean())
        out["runs"][name] = {"estimate": est, "standard_error": float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1
                             else 0.0, "estimate_all_starts": r.estimate, "curve": r.estimate_curve,
                             "losses": r.losses, "steps": r.steps, "seconds": r.seconds,
                             "gap": est - out["data_return"],
                             "gap_in_se": (est - out["data_return"]) / se_g if se_g > 0 else None,
                             "observation_scaler": cfg.observation_scaler, "n_steps": cfg.n_steps,
                             "backend": cfg.backend}
    return out


def plot_curves(check: dict, path: str, title: str = "") -> Optional[str]:
    """The estimate after each tenth of the steps, per setting, against the data's return (a band of +-2 SE)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for name, r in check["runs"].items():
        xs = np.linspace(r["steps"] / len(r["curve"]), r["steps"], len(r["curve"]))
        ax.plot(xs, r["curve"], marker="o", label=name)
    m, se = check["data_return"], check["data_return_se"]
    ax.axhline(m, color="k", lw=1, label="data's discounted return")
    ax.axhspan(m - 2 * se, m + 2 * se, color="k", alpha=0.1)
    ax.set_xlabel("FQE gradient steps")
    ax.set_ylabel("estimate of the behaviour policy's value")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    return path


__all__ = ["behaviour_check", "complete_episodes", "plot_curves"]
