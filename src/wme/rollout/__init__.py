"""Rollouts of a policy in a model: the restart chain of d_P^pi, Monte-Carlo returns,
and MOPO-style branched rollouts (method.md [M2], [M9], [M10] step 1; experiments.md [E0] "Simulated data",
"Divergence").

Conventions (see :mod:`wme.types`):

- ``policy(obs (B, S), key) -> action (B, A)``;
- ``step_fn(obs (B, S), action (B, A), key) -> (next_obs (B, S), reward (B,))``;
- ``init_fn(key, n) -> obs (n, S)`` samples rho (:func:`uniform_start_sampler`: uniform draws from
  a dataset's episode starts);
- ``termination_fn(obs, action, next_obs) -> done (B,) bool`` (optional).

A step *diverges* when the action, the next state or the reward has a non-finite
entry, when ``next_obs`` leaves the state box ``low <= s <= high`` in some coordinate
(``state_bounds=(low, high)``, arrays of shape (S,), intersected with
``|s| <= max_abs_state``), or (if given) when ``|reward| > max_abs_reward``. A diverged step
ends the episode / forces a restart; its stored ``next_obs`` is set to the current ``obs``
and its reward to 0 (experiments.md [E0]).

The data-relative box (the default of every routine that has a dataset: model-based
evaluation, the OPE benchmark, Algorithm 3) is :func:`divergence_bounds`: the data's
per-dimension range widened by ``factor`` (default :data:`DEFAULT_DIVERGENCE_FACTOR` = 1)
times that range on each side. The functions here default to ``state_bounds=None``: only
non-finite values and ``|s| > max_abs_state`` (1e10) diverge.
``terminated`` and ``diverged`` are exclusive: a diverged step is never reported as
terminated. A terminated step keeps its (finite) reached ``next_obs`` and reward.

Every function is jitted with the callables (and sizes) as static arguments, so pass
the *same* callable objects between calls to reuse the compilation. For a model whose
parameters change (the learned ensemble), close over the parameters inside an outer
``jax.jit`` instead of building a new closure per call, e.g.::

    @jax.jit
    def simulate(params, key):
        return restart_chain(key, functools.partial(model_step, params), policy,
                             init_fn, gamma=0.99, num_chains=200, num_steps=5,
                             burn_in=700)

(inside a trace ``gamma`` may be a tracer, in which case ``burn_in`` must be given).
"""

from wme.rollout.branched import Rollout, branched_rollout
from wme.rollout.chains import BURN_IN_TV, MAX_BURN_IN, ChainSamples, default_burn_in, restart_chain
from wme.rollout.divergence import (
    DEFAULT_DIVERGENCE_FACTOR,
    DIVERGED_WARN_FRACTION,
    DIVERGENCE_MIN_WIDTH,
    CheckedStep,
    checked_step,
    diverged_fraction,
    divergence_bounds,
    state_bound_arrays,
    step_diverged,
    warn_if_diverged,
)
from wme.rollout.returns import discounted_returns, return_estimate
from wme.rollout.start_states import draw_rows, uniform_start_sampler

__all__ = [
    "BURN_IN_TV", "DEFAULT_DIVERGENCE_FACTOR", "DIVERGED_WARN_FRACTION", "DIVERGENCE_MIN_WIDTH", "MAX_BURN_IN",
    "ChainSamples", "CheckedStep", "Rollout", "branched_rollout", "checked_step", "default_burn_in",
    "discounted_returns", "diverged_fraction", "divergence_bounds", "draw_rows", "restart_chain", "return_estimate",
    "state_bound_arrays", "step_diverged", "uniform_start_sampler", "warn_if_diverged",
]
