"""The authors' start of an M-step after the first (``OptimizationConfig.restart_mstep_state``).

In numahha/wmopo (``d4rl_experiments/main.py``, ``sac/sac.py``, ``sac/m_step_parallel.py``) every M-step
runs in a new process that is seeded like the first, builds a fresh SAC (whose target critic is a copy of
the critic's random initialisation, with fresh Adam states) and then loads only the saved actor and critic.
So M-step i >= 1 starts with the previous actor and critics, the target critics of the first M-step's
initial critic, and every optimiser state (and the update counter) at its initial value:

    restart(state, fresh) = fresh with (actor_params, critic_params) := (state.actor_params, state.critic_params)

where ``fresh`` = ``init_state(k, spec)`` with the key ``k`` of the first M-step's initialisation. Adam's
initial state (zero moments, count 0) depends only on the parameters' shapes, so ``fresh``'s optimiser
states are those of a fresh optimiser on the loaded parameters.
"""

from __future__ import annotations

from wme.agents.sac import SACSpec, init_state
from wme.agents.sac.agent import SACState


def restart_sac_state(state: SACState, spec: SACSpec, first_init_key) -> SACState:
    """``state``'s actor and critics in an otherwise fresh SAC state: target critics = the critic parameters of
    ``init_state(first_init_key, spec)`` (the first M-step's initial critic), fresh optimiser states, the
    initial temperature and update counter (module docstring)."""
    fresh = init_state(first_init_key, spec)
    return fresh._replace(actor_params=state.actor_params, critic_params=state.critic_params)


__all__ = ["restart_sac_state"]
