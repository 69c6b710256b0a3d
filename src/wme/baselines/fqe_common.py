"""What both FQE backends share (:mod:`wme.baselines.fqe`, :mod:`wme.baselines.fqe_jax`): the settings, the
result, and the target policy's batched actions with their checks."""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal, Optional

import jax
import numpy as np

from wme.data import Dataset

FQE_EXTRA_HINT = "FQE needs the optional extra: pip install 'wme[fqe]' (d3rlpy and torch)"


@dataclasses.dataclass(frozen=True)
class FQEConfig:
    """Settings of FQE (defaults: d3rlpy 2.8's ``FQEConfig``, except the budget, which d3rlpy leaves to the
    caller, and standardised states; the behaviour-policy check behind both: docs/selection.md)."""

    n_steps: int = 100_000
    """gradient steps, rounded up to 10 equal epochs (d3rlpy has no default; its documentation's example
    uses 100,000). At the default copy interval, n_steps / 100 Bellman backups: the part of the value beyond
    that many steps is missing (gamma^1000 at gamma 0.99); why 100,000: docs/selection.md"""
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


__all__ = ["FQEConfig", "FQEResult", "FQE_EXTRA_HINT", "batched_actions"]
