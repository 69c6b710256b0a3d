"""The M-step's curve: per-chunk summaries of the scanned training metrics, the evaluation points (simulated
and real returns of the deterministic actor) and the divergence warning. Used by :mod:`.mstep` (one seed) and
:mod:`.mstep_seeds` (seeds vmapped)."""
from __future__ import annotations

from typing import Optional

import numpy as np

from wme import rollout as wrollout
from wme.agents.sac import SACSpec
from wme.algorithms.optimization.config import OptimizationConfig
from wme.algorithms.optimization.returns import real_returns, simulated_evaluation
from wme.models.ensemble import EnsembleModel
from wme.models.error_model import ErrorModel

_SAC_METRICS = ("critic_loss", "q_mean", "actor_loss", "entropy", "alpha")
_OPTIONAL_METRICS = ("bc_mse", "cql_gap")
"""Metrics the update reports only when their term is on (bc_weight > 0, cql_weight > 0)."""


def _summarize_chunk(ys) -> dict:
    y = {k: np.asarray(v, np.float64) for k, v in ys.items()}
    upd = y["updated"]
    out = {"updates": float(upd.sum() * 1.0)}
    for k in _SAC_METRICS + tuple(k for k in _OPTIONAL_METRICS if k in y):
        out[k] = float((y[k] * upd).sum() / upd.sum()) if upd.sum() > 0 else None
    trans = y["transitions"].sum()
    out["transitions"] = float(trans)
    out["penalized_reward_mean"] = float(y["reward_sum"].sum() / trans) if trans else None
    out["model_reward_mean"] = float(y["raw_reward_sum"].sum() / trans) if trans else None
    eps = y["episodes"].sum()
    out["episodes"] = float(eps)
    out["episode_return_mean"] = float(y["episode_return_sum"].sum() / eps) if eps else None
    out["episode_penalized_return_mean"] = float(y["episode_penalized_sum"].sum() / eps) if eps else None
    out["episode_length_mean"] = float(y["episode_length_sum"].sum() / eps) if eps else None
    out["terminated"] = float(y["terminated"].sum())
    out["diverged"] = float(y["diverged"].sum())
    out["halted"] = float(y["halted"].sum())
    return out


def evaluation_point(key, step: int, actor_params, spec: SACSpec, model: EnsembleModel, error_model: ErrorModel,
                     coef: float, init_obs, config: OptimizationConfig, *, task: Optional[str], termination_fn,
                     reward_clip: float, state_bounds, eval_seed: int, reward_fn=None) -> dict:
    """One point of the M-step's curve after ``step`` iterations: the deterministic actor's simulated
    returns (r_hat and r_tilde, :func:`simulated_evaluation` with ``key``) and its real return in ``task``
    (None: skipped) with ``eval_seed``."""
    ev = simulated_evaluation(key, model, actor_params, spec, init_obs, config, error_model=error_model, coef=coef,
                              termination_fn=termination_fn, reward_clip=reward_clip, state_bounds=state_bounds,
                              reward_fn=reward_fn)
    sim, psim = ev["returns"], ev["penalized_returns"]
    point = {"step": step, "simulated_return": float(sim.mean()), "simulated_return_std": float(sim.std()),
             "simulated_penalized_return": float(psim.mean()), "simulated_penalized_return_std": float(psim.std()),
             "simulated_diverged_fraction": wrollout.diverged_fraction(ev["diverged"])}
    if task is not None:
        real = real_returns(task, actor_params, spec, config, config.eval_episodes, eval_seed)
        point.update(real_return=real["mean"], real_return_std=real["std"], real_normalized=real.get("normalized_mean"))
    else:
        point.update(real_return=None, real_return_std=None, real_normalized=None)
    return point


def warn_diverged(curve: list, desc: str, config: OptimizationConfig) -> None:
    """A RuntimeWarning when more than 5 % of an M-step's simulated-return episodes, or of its ended training
    episodes (episodes mode), diverged."""
    how = "OptimizationConfig.divergence_factor (larger widens the box; None: only non-finite / |s| > max_abs_state)"
    sim_fr = [p["simulated_diverged_fraction"] for p in curve if p.get("simulated_diverged_fraction") is not None]
    if sim_fr:
        wrollout.warn_if_diverged(float(np.mean(sim_fr)), f"{desc}'s simulated-return evaluation episodes",
                                  config.divergence_factor, how)
    n_ep = sum(p.get("episodes") or 0.0 for p in curve)
    if config.rollout_mode == "episodes" and n_ep:
        wrollout.warn_if_diverged(sum(p.get("diverged") or 0.0 for p in curve) / n_ep,
                                  f"{desc}'s ended model training episodes", config.divergence_factor, how)


__all__ = ["evaluation_point", "warn_diverged"]
