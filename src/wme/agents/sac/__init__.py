"""Soft actor-critic in JAX: twin critics, target networks, automatic entropy tuning;
updates fused with ``lax.scan``. Used online (real environments, ``train_online``) and
inside learned models (policy optimisation)."""

from wme.agents.sac.agent import (
    SACConfig,
    SACSpec,
    SACState,
    init_state,
    jitted_policy,
    load_policy,
    make_policy,
    make_spec,
    make_train_steps,
    make_update,
    policy_log_prob,
    save_policy,
    spec_for_env,
)
from wme.agents.sac.buffer import ReplayBuffer
from wme.agents.sac.online import OnlineConfig, online_preset, train_online

__all__ = [
    "OnlineConfig", "ReplayBuffer", "SACConfig", "SACSpec", "SACState", "init_state", "jitted_policy",
    "load_policy", "make_policy", "make_spec", "make_train_steps", "make_update", "online_preset",
    "policy_log_prob", "save_policy", "spec_for_env", "train_online",
]
