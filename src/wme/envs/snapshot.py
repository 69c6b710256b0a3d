"""Exact snapshots of a gymnasium MuJoCo environment in the middle of an episode.

A resumed behaviour run must continue the episode it was in, bit for bit, so that it
equals an uninterrupted run. A snapshot holds MuJoCo's full integration state
(``mj_getState`` with ``mjSTATE_INTEGRATION``: time, qpos, qvel, act, the solver's warm
start, controls and applied forces), the ``TimeLimit`` wrapper's step counter and the
states of the environment's and the action space's random generators. Everything is
JSON-serialisable (float64 values round-trip exactly through Python's ``repr``).
"""

from __future__ import annotations

import numpy as np


def _time_limit(env):
    e = env
    while e is not None:
        if hasattr(e, "_elapsed_steps") and hasattr(e, "_max_episode_steps"):
            return e
        e = getattr(e, "env", None)
    return None


def supports_snapshot(env) -> bool:
    u = env.unwrapped
    return hasattr(u, "model") and hasattr(u, "data") and type(u.model).__module__.startswith("mujoco")


def snapshot(env) -> dict:
    """The environment's state as a JSON-ready dict (see the module docstring)."""
    import mujoco

    if not supports_snapshot(env):
        raise TypeError(f"cannot snapshot {env.unwrapped!r}: not a MuJoCo environment")
    u = env.unwrapped
    kind = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(u.model, kind), np.float64)
    mujoco.mj_getState(u.model, u.data, state, kind)
    tl = _time_limit(env)
    return {
        "mujoco_state": state.tolist(),
        "elapsed_steps": None if tl is None else int(tl._elapsed_steps),
        "np_random": u.np_random.bit_generator.state,
        "action_space_rng": env.action_space.np_random.bit_generator.state,
    }


def restore(env, snap: dict, seed: int = 0) -> None:
    """Put ``env`` into the state ``snap`` was taken in (resets it first, for the wrappers)."""
    import mujoco

    env.reset(seed=int(seed))
    u = env.unwrapped
    kind = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.asarray(snap["mujoco_state"], np.float64)
    expected = mujoco.mj_stateSize(u.model, kind)
    if state.shape != (expected,):
        raise ValueError(f"environment snapshot has {state.size} state values, this model needs {expected}")
    mujoco.mj_setState(u.model, u.data, state, kind)
    mujoco.mj_forward(u.model, u.data)
    tl = _time_limit(env)
    if tl is not None and snap.get("elapsed_steps") is not None:
        tl._elapsed_steps = int(snap["elapsed_steps"])
    u.np_random.bit_generator.state = snap["np_random"]
    env.action_space.np_random.bit_generator.state = snap["action_space_rng"]
