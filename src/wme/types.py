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
