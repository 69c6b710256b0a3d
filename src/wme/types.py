"""Type aliases and protocols shared across wme.

Shapes are written with B = batch, E = ensemble members, S = state dim, A = action dim.
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

import jax

PRNGKey = jax.Array
Array = jax.Array
Params = Any  # a pytree of arrays


class Policy(Protocol):
    """A policy is any JAX-traceable callable ``(obs (..., S), key) -> action (..., A)``."""

    def __call__(self, obs: Array, key: PRNGKey) -> Array: ...


# step_fn(obs (B, S), action (B, A), key) -> (next_obs (B, S), reward (B,))
StepFn = Callable[[Array, Array, PRNGKey], tuple[Array, Array]]
# init_fn(key, n) -> obs (n, S)
InitialStateFn = Callable[[PRNGKey, int], Array]
# termination_fn(obs (B, S), action (B, A), next_obs (B, S)) -> done (B,) bool
TerminationFn = Callable[[Array, Array, Array], Array]


class ParametricPolicy:
    """A policy written as ``apply(params, obs, key)`` plus its ``params``; callable as a Policy.

    Jitted routines that take a policy as a static argument (model rollouts, restart chains)
    treat ``apply`` as static and ``params`` as a traced input, so policies that share an
    ``apply`` (e.g. SAC checkpoints of one architecture) share one compilation.
    ``apply`` must be hashable and stable (a module-level or cached function).
    """

    __slots__ = ("apply", "params")

    def __init__(self, apply: Callable, params: Any):
        self.apply = apply
        self.params = params

    def __call__(self, obs: Array, key: PRNGKey) -> Array:
        return self.apply(self.params, obs, key)
