"""Environments: the paper's pendulum (experiments.md [E0], 4.1) and its target policy.

Importing this package registers the gymnasium id ``"wme/Pendulum-v0"``; nothing is
compiled at import time.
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
