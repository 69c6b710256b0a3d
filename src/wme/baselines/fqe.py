"""Fitted Q-Evaluation (Le et al., ICML 2019; among the strongest OPE methods in DOPE, Fu et al., ICLR 2021)
on a wme :class:`~wme.data.Dataset`, with two backends of the same algorithm: wme's JAX one
(:mod:`wme.baselines.fqe_jax`, the default: K policies in one compiled program, no extra needed) and d3rlpy's
``d3rlpy.ope.FQE`` (``FQEConfig(backend="d3rlpy")``, the optional extra ``pip install 'wme[fqe]'``: d3rlpy
2.8.0 and the CPU build of torch), the reference the JAX backend is tested against.

FQE fits Q^pi by repeated regression on the Bellman target: with the target network Q' (copied every
``target_update_interval`` gradient steps),

    min_Q  E_(s,a,r,s',d)~D [ (Q(s, a) - r - gamma (1 - d) Q'(s', pi(s')))^2 ],

and estimates eta^pi = E_{s0 ~ rho}[Q(s0, pi(s0))], the mean over the dataset's episode starts (the same
sample of rho that wme's model-based methods start their model episodes from). For the d3rlpy backend this
module converts the data, wraps the JAX policy as the target d3rlpy's FQE asks actions of
(``predict_best_action`` on a batch of next states) and reads the estimate.
"""

from __future__ import annotations

import contextlib
import io
import time
from typing import Callable, Optional

import numpy as np

from wme.baselines.fqe_common import FQE_EXTRA_HINT, FQEConfig, FQEResult, _check_policy, batched_actions
from wme.data import Dataset



def fqe_available() -> bool:
    """Whether the optional extra ``wme[fqe]`` (d3rlpy and torch) is installed (found, not imported)."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("d3rlpy", "torch"))


def require_fqe(config: Optional["FQEConfig"] = None) -> None:
    """ImportError with the install line where ``config`` (default: :class:`FQEConfig`) uses the d3rlpy
    backend and the optional extra is missing."""
    if (config or FQEConfig()).backend == "d3rlpy" and not fqe_available():
        raise ImportError(FQE_EXTRA_HINT)


def _import_d3rlpy():
    """(d3rlpy, torch), imported once: the notice that d3rlpy's dependency gym prints on import is
    swallowed, and d3rlpy's per-epoch info lines are filtered (structlog, process-wide: warnings only)."""
    import sys

    fresh = "d3rlpy" not in sys.modules
    try:
        with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
            import d3rlpy
            import torch
    except ImportError as e:  # the optional extra is absent
        raise ImportError(f"{FQE_EXTRA_HINT} ({e})") from None
    if fresh:
        import logging

        import structlog

        structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    return d3rlpy, torch


def to_mdp_dataset(data: Dataset):
    """The d3rlpy ``MDPDataset`` of ``data`` with every one of its N transitions.

    d3rlpy stores episodes as state sequences and takes a transition's next state from the following row,
    so the last row of an episode that is not terminated would have none and is dropped. wme has
    ``next_observations``: after each such row an extra row holding s' (action 0, reward 0) ends the
    episode as a timeout; d3rlpy never trains on that row itself (a truncated episode of L + 1 rows
    gives L transitions), so the transitions are exactly wme's rows. Terminal rows end their episode as
    terminated (no bootstrap)."""
    d3rlpy, _ = _import_d3rlpy()
    ends = np.asarray(data.episode_ends, bool)
    terminal = np.asarray(data.terminals, bool) & ends
    open_end = ends & ~terminal  # truncated episodes (or jumps in the data): append s' as a row
    n, extra = data.size, int(open_end.sum())
    pos = np.arange(n) + np.concatenate([[0], np.cumsum(open_end)[:-1]])  # row n's index after the insertions
    m = n + extra
    obs = np.zeros((m, data.obs_dim), np.float32)
    act = np.zeros((m, data.act_dim), np.float32)
    rew = np.zeros((m, 1), np.float32)
    term = np.zeros(m, np.float32)
    tout = np.zeros(m, np.float32)
    obs[pos], act[pos], rew[pos, 0] = data.observations, data.actions, data.rewards
    term[pos[terminal]] = 1.0
    ins = pos[open_end] + 1
    obs[ins] = np.asarray(data.next_observations, np.float32)[open_end]
    tout[ins] = 1.0
    return d3rlpy.dataset.MDPDataset(observations=obs, actions=act, rewards=rew, terminals=term, timeouts=tout,
                                     action_space=d3rlpy.constants.ActionSpace.CONTINUOUS)


class _TargetImpl:
    """What d3rlpy's FQE asks of the evaluated algorithm's implementation: actions for a batch of states."""

    def __init__(self, act: Callable, torch):
        self._act, self._torch = act, torch

    def predict_best_action(self, x):
        a = self._act(np.asarray(x.detach().cpu().numpy(), np.float32))
        return self._torch.from_numpy(np.array(a, np.float32)).to(x.device)  # a copy: JAX arrays are read-only


class _Target:
    """A stand-in for a d3rlpy algorithm: FQE only uses ``impl.predict_best_action`` and ``predict``."""

    def __init__(self, act: Callable, torch):
        self.impl = _TargetImpl(act, torch)
        self._act = act

    def predict(self, x):
        return np.asarray(self._act(np.asarray(x, np.float32)))

    sample_action = predict  # the target policies of OPE are deterministic

    def save_policy(self, fname):
        raise NotImplementedError("the evaluated policy is a wme (JAX) policy: save it with wme.agents.sac.save_policy")


def fqe_evaluate(data: Dataset, policy: Callable, *, gamma: float = 0.99, seed: int = 0,
                 config: Optional[FQEConfig] = None, progress: bool = False, action_bounds=None,
                 action_samples: int = 1) -> FQEResult:
    """FQE's estimate of eta^pi for ``policy`` (``(obs, key) -> action``) from ``data``, by ``config.backend``
    (the jax backend: :func:`wme.baselines.fqe_jax.fqe_evaluate_batch` with this one policy).

    Training: ``config.n_steps`` rounded up to 10 epochs of equal length (``FQEResult.steps``); the estimate
    is read after each epoch (``estimate_curve``). Side effects, process-wide as in d3rlpy: numpy's, torch's
    and Python's global random states are seeded by ``d3rlpy.seed(seed)``; ``config.torch_threads`` sets
    torch's thread count. ``action_bounds`` = (low, high): actions outside are refused (ValueError).
    ``action_samples``: the jax backend's draws of the policy's action per state (> 1 for a stochastic policy;
    d3rlpy draws fresh actions at every update).
    """
    cfg = config or FQEConfig()
    if cfg.backend == "jax":
        from wme.baselines.fqe_jax import fqe_evaluate_batch

        return fqe_evaluate_batch(data, [policy], gamma=gamma, seed=seed, config=cfg, progress=progress,
                                  action_bounds=action_bounds, action_samples=action_samples)[0]
    t_start = time.perf_counter()
    d3rlpy, torch = _import_d3rlpy()
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1), got {gamma}")
    if data.size < 2 or data.num_episodes < 1:
        raise ValueError(f"FQE needs a dataset of at least 2 rows, got {data.size}")
    if cfg.torch_threads is not None:
        torch.set_num_threads(int(cfg.torch_threads))
    act = batched_actions(policy, seed)
    _check_policy(act, data, action_bounds)
    d3rlpy.seed(int(seed))
    mdp = to_mdp_dataset(data)
    if mdp.transition_count < 1:
        raise ValueError("FQE got no transitions from the dataset")
    fqe_cfg = d3rlpy.ope.FQEConfig(
        batch_size=cfg.batch_size, gamma=float(gamma), learning_rate=cfg.learning_rate,
        target_update_interval=cfg.target_update_interval, n_critics=cfg.n_critics,
        observation_scaler=d3rlpy.preprocessing.StandardObservationScaler() if cfg.observation_scaler == "standard" else None,
        encoder_factory=d3rlpy.models.encoders.VectorEncoderFactory(hidden_units=list(cfg.hidden_sizes)))
    fqe = d3rlpy.ope.FQE(algo=_Target(act, torch), config=fqe_cfg, device=cfg.device)
    s0 = np.asarray(data.initial_observations, np.float32)
    a0 = act(s0)
    epochs = min(cfg.n_steps, 10)  # d3rlpy logs once per epoch; the estimate is read after each
    per_epoch = -(-cfg.n_steps // epochs)
    losses, curve = [], []
    for epoch, metrics in fqe.fitter(mdp, n_steps=per_epoch * epochs, n_steps_per_epoch=per_epoch,
                                     show_progress=progress, save_interval=10**9,
                                     logger_adapter=d3rlpy.logging.NoopAdapterFactory()):
        losses.append(float(metrics.get("loss", np.nan)))
        curve.append(float(np.mean(fqe.predict_value(s0, a0))))
    values = np.asarray(fqe.predict_value(s0, a0), np.float64).reshape(-1)
    if not np.all(np.isfinite(values)):
        raise FloatingPointError("FQE's Q values at the start states are not finite (the fit diverged)")
    se = float(values.std(ddof=1) / np.sqrt(values.size)) if values.size > 1 else 0.0
    seconds = time.perf_counter() - t_start  # all of it: conversion, the policy's compilation, fit, estimate
    return FQEResult(float(values.mean()), se, values, losses, curve, seconds, cfg, float(gamma),
                     per_epoch * epochs, fqe)


__all__ = ["FQEConfig", "FQEResult", "FQE_EXTRA_HINT", "batched_actions", "fqe_available", "fqe_evaluate", "require_fqe",
           "to_mdp_dataset"]
