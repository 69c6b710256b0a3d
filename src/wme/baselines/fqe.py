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
import dataclasses
import io
import time
from typing import Callable, Literal, Optional

import jax
import numpy as np

from wme.data import Dataset

FQE_EXTRA_HINT = "FQE needs the optional extra: pip install 'wme[fqe]' (d3rlpy and torch)"


@dataclasses.dataclass(frozen=True)
class FQEConfig:
    """Settings of FQE (defaults: d3rlpy 2.8's ``FQEConfig``, except the budget, which d3rlpy leaves to the
    caller, and standardised states: on hopper-medium both settings estimate the behaviour policy's value
    within 1 standard error of the data's return once the estimate stops moving, at about 100,000 steps;
    docs/selection.md)."""

    n_steps: int = 100_000
    """gradient steps, rounded up to 10 equal epochs (d3rlpy has no default; its documentation's example
    uses 100,000). At the default copy interval, n_steps / 100 Bellman backups: the part of the value beyond
    that many steps is missing (gamma^1000 at gamma 0.99). On hopper-medium the behaviour policy's estimate
    is 12 % short of the data's return after 20,000 steps and stops moving from about 80,000"""
    batch_size: int = 100
    """minibatch size (d3rlpy's default)"""
    learning_rate: float = 1e-4
    """Adam learning rate (d3rlpy's default)"""
    target_update_interval: int = 100
    """gradient steps between hard target-network copies (d3rlpy's default)"""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """ReLU widths of the Q network (d3rlpy's default encoder)"""
    n_critics: int = 1
    """Q networks (d3rlpy's default; with more, targets take their minimum, estimates their mean)"""
    observation_scaler: Optional[Literal["standard"]] = "standard"
    """"standard" (d3rlpy's StandardObservationScaler: states standardised by the dataset's mean and std) or
    None (d3rlpy's default: raw states)"""
    backend: Literal["jax", "d3rlpy"] = "jax"
    """jax (wme's implementation of the same algorithm: several policies in one compiled program, no extra
    needed) or d3rlpy (d3rlpy's FQE; needs pip install 'wme[fqe]')"""
    device: str = "cpu:0"
    """torch device (d3rlpy backend)"""
    torch_threads: Optional[int] = None
    """torch's intra-op threads (d3rlpy backend; process-wide; None: torch's default, one per core). 1 when another job
    shares the cores (two thread pools on the same cores slow FQE down)"""

    def __post_init__(self):
        for name in ("n_steps", "batch_size", "target_update_interval", "n_critics"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"FQEConfig.{name} must be a positive integer, got {v!r}")
        if isinstance(self.learning_rate, bool) or not isinstance(self.learning_rate, (int, float)) or not (
                np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"FQEConfig.learning_rate must be a positive number, got {self.learning_rate!r}")
        if self.torch_threads is not None and (isinstance(self.torch_threads, bool) or int(self.torch_threads) < 1):
            raise ValueError(f"FQEConfig.torch_threads must be a positive integer or None, got {self.torch_threads!r}")
        if self.backend not in ("jax", "d3rlpy"):
            raise ValueError(f"FQEConfig.backend must be 'jax' or 'd3rlpy', got {self.backend!r}")
        if self.observation_scaler not in (None, "standard"):
            raise ValueError(f"FQEConfig.observation_scaler must be None or 'standard', got {self.observation_scaler!r}")
        if not self.hidden_sizes or any(int(h) < 1 for h in self.hidden_sizes):
            raise ValueError(f"FQEConfig.hidden_sizes must be positive widths, got {self.hidden_sizes!r}")


@dataclasses.dataclass
class FQEResult:
    """What :func:`fqe_evaluate` returns: the estimate, Q(s0, pi(s0)) per episode start (M,), the TD loss
    d3rlpy logged per epoch and the estimate after each epoch (10 epochs: its convergence), the wall time
    of the whole call (conversion, the policy's compilation, training, estimate) and the settings."""

    estimate: float
    standard_error: float
    initial_values: np.ndarray
    losses: list
    estimate_curve: list
    seconds: float
    config: FQEConfig
    gamma: float
    steps: int
    """gradient steps done (n_steps rounded up to a multiple of the 10 epochs)"""
    fqe: object = dataclasses.field(repr=False, default=None)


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


def batched_actions(policy: Callable, seed: int = 0) -> Callable:
    """A jitted ``(B, S) numpy -> (B, A)`` of a wme policy ``(obs, key) -> action`` (one fixed key: the
    target policies of OPE are deterministic; a stochastic one is sampled with fresh keys per call)."""
    base = jax.random.PRNGKey(seed)
    counter = [0]

    @jax.jit
    def act(obs, i):
        return policy(obs, jax.random.fold_in(base, i))

    def call(obs):
        counter[0] += 1
        return np.asarray(act(obs, counter[0]))

    return call


def _check_policy(act: Callable, data: Dataset, action_bounds=None) -> None:
    """The policy's actions on a few dataset states: shape (B, A), finite, inside ``action_bounds``."""
    a = act(np.asarray(data.observations[: min(8, data.size)], np.float32))
    want = (min(8, data.size), data.act_dim)
    if a.shape != want:
        raise ValueError(f"the policy returned actions of shape {a.shape} for {want[0]} states; expected {want}")
    if not np.all(np.isfinite(a)):
        raise ValueError("the policy returned non-finite actions on dataset states")
    if action_bounds is not None:
        low, high = (np.asarray(b, np.float32) for b in action_bounds)
        if np.any(a < low - 1e-6) or np.any(a > high + 1e-6):
            raise ValueError(f"the policy returned actions outside the task's bounds [{low.tolist()}, {high.tolist()}] "
                             f"(refused, not clipped)")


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


__all__ = ["FQEConfig", "FQEResult", "fqe_evaluate", "to_mdp_dataset"]
