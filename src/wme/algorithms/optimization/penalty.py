"""The penalised reward of the M-step (method.md [M12]):
r_tilde = clip(r_hat - k (c_hat - h_min), +-reward_clip), k = (1 - gamma) b_hat (paper) or b_hat (authors' code),
for model rows; offline rows use their per-sample NLL in place of c_hat (:func:`offline_rewards`).

b_hat by either formula (:func:`b_hat_paper`, :func:`b_hat_authors`, selected by :func:`penalty_scale`);
both take the per-sample NLLs nll_n of the current model on the offline rows and the weights w_n of L_hat.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from wme.algorithms.optimization.config import PENALTY_FORMULAS as FORMULAS
from wme.models import error_model as werr


def penalty_coefficient(b: float, gamma: float, one_minus_gamma: bool = True) -> float:
    """The factor k of r_tilde = r_hat - k (c_hat - h_min): (1-gamma) b (method.md [M12]) or b (authors' D4RL code)."""
    return float(b) * ((1.0 - float(gamma)) if one_minus_gamma else 1.0)


def penalized_reward(r_hat, c_hat, *, b_hat, h_min, gamma, reward_clip, one_minus_gamma: bool = True):
    """r_tilde = clip(r_hat - (1-gamma) b_hat (c_hat - h_min), -reward_clip, reward_clip) (method.md [M12]).

    r_hat, c_hat: (B,) predicted rewards and error estimates c_hat(s, a). Without
    ``one_minus_gamma`` the factor (1-gamma) is dropped. Works on numpy and JAX arrays.
    """
    k = b_hat * ((1.0 - gamma) if one_minus_gamma else 1.0)
    return _clipped_penalty(r_hat, c_hat - h_min, k, reward_clip)


def _clipped_penalty(r_hat, err, coef, reward_clip):
    """clip(r_hat - coef * err, -reward_clip, reward_clip)."""
    xp = jnp if any(isinstance(v, jax.Array) for v in (r_hat, err, coef, reward_clip)) else np
    return xp.clip(r_hat - coef * err, -reward_clip, reward_clip)


def offline_rewards(rewards, nll, *, coef: float, h_min: float, reward_clip: float) -> np.ndarray:
    """The penalised rewards of the offline rows in SAC minibatches (the authors' D4RL code, experiments.md
    [E0]): clip(r_n - coef (nll_n - h_min), +-reward_clip), with the model rows' coef, h_min and clip.

    rewards, nll: (N,) recorded rewards and per-sample NLLs of the M-step's model. Computed in float64,
    returned as float32 (N,)."""
    r = np.asarray(rewards, np.float64).reshape(-1)
    e = np.asarray(nll, np.float64).reshape(-1)
    if r.shape != e.shape:
        raise ValueError(f"offline_rewards got {r.size} rewards but {e.size} per-sample NLLs")
    return np.clip(r - float(coef) * (e - float(h_min)), -float(reward_clip), float(reward_clip)).astype(np.float32)


def b_hat_paper(bprime: float, nll, weights=None) -> float:
    """b_hat = B' / (2 sqrt(L_hat - h_min)), L_hat = (1/N) sum_n w_n nll_n, h_min = min_n nll_n (method.md [M12];
    :func:`wme.models.error_model.b_hat`). weights None: ones."""
    return werr.b_hat(bprime, werr.weighted_loss(nll, weights), werr.h_hat_min(nll))


def b_hat_authors(bprime: float, nll, weights=None, floor: float = 1e-8) -> float:
    """The authors' D4RL b (experiments.md [E0]): 0.5 B' / (sum_n w_n (nll_n - h_min))^(1/4), h_min = min_n
    nll_n: a sum, not a mean, and one more square root than :func:`b_hat_paper` (their code applies it
    without (1-gamma)). weights None: ones; the sum is floored at ``floor``."""
    if not bprime >= 0:
        raise ValueError(f"B' must be >= 0 (method.md [M6]: B' in [0, B]), got {bprime}")
    e = np.asarray(nll, np.float64).reshape(-1)
    gap = e - werr.h_hat_min(e)
    if weights is None:
        total = float(gap.sum())
    else:
        w = np.asarray(weights, np.float64).reshape(-1)
        if w.shape != e.shape:
            raise ValueError(f"weights have {w.size} entries but there are {e.size} per-sample NLLs")
        if np.any(w < 0):
            raise ValueError("b_hat_authors needs non-negative weights")
        total = float(np.sum(w * gap))
    return 0.5 * float(bprime) / math.sqrt(math.sqrt(max(total, floor)))


def penalty_scale(formula: str, bprime: float, nll, weights=None) -> float:
    """b_hat of ``formula`` ("paper": :func:`b_hat_paper`, "authors": :func:`b_hat_authors`)."""
    if formula == "paper":
        return b_hat_paper(bprime, nll, weights)
    if formula == "authors":
        return b_hat_authors(bprime, nll, weights)
    raise ValueError(f"penalty formula must be one of {FORMULAS}, got {formula!r}")
