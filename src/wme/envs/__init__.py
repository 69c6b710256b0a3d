"""Environments: the paper's pendulum (experiments.md [E0], 4.1) and its target policy.

Importing this package registers the gymnasium id ``"wme/Pendulum-v0"``; nothing is
compiled at import time.

``wme.envs.ModelEnv`` / ``FunctionalModelEnv`` / ``ModelEnvState`` (a fitted model as an env) live in
:mod:`wme.model_env`, above ``wme.models`` and ``wme.rollout`` in the layering (docs/architecture.md);
they are imported from there on first access (module ``__getattr__``), so this package stays low.
"""

from wme.envs.pendulum import (
    ACTION_DIM,
    DAMPING,
    DT,
    ENV_ID,
    EPISODE_LENGTH,
    EVAL_INIT_STD,
    GAMMA,
    GRAVITY,
    LENGTH,
    MASS,
    MAX_ANGLE,
    MAX_TORQUE,
    OFFLINE_TH_RANGE,
    OFFLINE_THDOT_RANGE,
    STATE_DIM,
    WMEPendulumEnv,
    evaluation_initial_states,
    generate_offline_dataset,
    offline_initial_states,
    pendulum_reward,
    pendulum_step,
    rollout,
    step_fn,
    true_return,
)
from wme.envs.pendulum_policy import (
    SwingUpConfig,
    lqr_gain,
    make_swing_up_policy,
    swing_up_policy,
)

__all__ = [
    "ACTION_DIM", "DAMPING", "DT", "ENV_ID", "EPISODE_LENGTH", "EVAL_INIT_STD", "GAMMA",
    "GRAVITY", "LENGTH", "MASS", "MAX_ANGLE", "MAX_TORQUE", "OFFLINE_TH_RANGE",
    "OFFLINE_THDOT_RANGE", "STATE_DIM", "WMEPendulumEnv", "evaluation_initial_states",
    "generate_offline_dataset", "offline_initial_states", "pendulum_reward", "pendulum_step",
    "rollout", "step_fn", "true_return",
    "SwingUpConfig", "lqr_gain", "make_swing_up_policy", "swing_up_policy",
]

_LAZY = {"ModelEnv": "wme.model_env", "FunctionalModelEnv": "wme.model_env", "ModelEnvState": "wme.model_env"}


def __getattr__(name: str):
    """The names of :data:`_LAZY`, imported from a higher layer on first access."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
