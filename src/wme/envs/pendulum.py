"""The paper's pendulum task (experiments.md [E0] "Pendulum", experiments.md [E1]).

Dynamics, reward and start distributions of the authors' reference code
(numahha/wmopo, folder pendulum_experiments), written in pure JAX, plus a
gymnasium wrapper, the offline-dataset generator and the "true value" of a policy.

State ``(th, thdot)``: ``th = 0`` is upright (the only cost-free angle), ``th = pi``
hangs down. The angle is NOT wrapped; it is clamped to ``[-4 pi, 4 pi]``.
Action: a torque ``u`` of shape ``(1,)``, clipped to ``[-2.5, 2.5]``.

Everything here is float32 and jittable except the gymnasium class and the host
wrappers around the jitted kernels.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from wme.types import Array, Policy, PRNGKey

# --------------------------------------------------------------------------------------
# Constants (experiments.md [E0])
# --------------------------------------------------------------------------------------
DT: float = 0.1
"""Integration step (s)."""
GRAVITY: float = 10.0
"""Gravitational acceleration g."""
MASS: float = 1.0
"""Pendulum mass m (enters only through the reference formula, which uses 3/(m l^2) = 3)."""
LENGTH: float = 1.0
"""Pendulum length l."""
MAX_TORQUE: float = 2.5
"""Torque bound: actions are clipped to [-MAX_TORQUE, MAX_TORQUE]."""
DAMPING: float = 0.03
"""Linear velocity damping coefficient in the angular acceleration."""
MAX_ANGLE: float = 4.0 * np.pi
"""Angle clamp: th is clamped to [-MAX_ANGLE, MAX_ANGLE] and thdot set to 0 there."""
GAMMA: float = 0.99
"""Discount factor of the pendulum task."""
EPISODE_LENGTH: int = 200
"""Steps per episode (real evaluation episodes and offline episodes)."""
STATE_DIM: int = 2
"""Observation size (th, thdot)."""
ACTION_DIM: int = 1
"""Action size (torque)."""
EVAL_INIT_STD: float = 0.5
"""Std of the Gaussian evaluation start distribution around (pi, 0)."""
OFFLINE_TH_RANGE: tuple[float, float] = (-2.0 * np.pi, 4.0 * np.pi)
"""Uniform range of the start angle of offline episodes."""
OFFLINE_THDOT_RANGE: tuple[float, float] = (-15.0, 15.0)
"""Uniform range of the start angular velocity of offline episodes."""

ENV_ID = "wme/Pendulum-v0"
"""Gymnasium id under which :class:`WMEPendulumEnv` is registered."""


# --------------------------------------------------------------------------------------
# Pure-JAX dynamics and reward
# --------------------------------------------------------------------------------------
def pendulum_step(state: Array, action: Array) -> Array:
    """One deterministic pendulum step (experiments.md [E0]).

    With ``u = clip(action, -2.5, 2.5)``, ``g = 10``, ``l = 1``, ``dt = 0.1``::

        thdot' = thdot + ( -(3 g / (2 l)) sin(th + pi) - 0.03 thdot + 3 u ) dt
        th'    = th + thdot' dt                       (semi-implicit Euler)
        if |th'| > 4 pi:  th' = clip(th', -4 pi, 4 pi),  thdot' = 0

    The angular velocity is NOT clipped (experiments.md [E0] does not clip it; gym's
    Pendulum would clip it to [-8, 8]). The angle is not wrapped.

    Args:
      state: ``(..., 2)`` array ``(th, thdot)``.
      action: ``(..., 1)`` torque (any real value; clipped here).

    Returns:
      next_state: ``(..., 2)`` float32.
    """
    state = jnp.asarray(state, jnp.float32)
    action = jnp.asarray(action, jnp.float32)
    th = state[..., 0]
    thdot = state[..., 1]
    u = jnp.clip(action[..., 0], -MAX_TORQUE, MAX_TORQUE)
    thddot = -(3.0 * GRAVITY / (2.0 * LENGTH)) * jnp.sin(th + jnp.pi) - DAMPING * thdot + 3.0 * u
    new_thdot = thdot + thddot * DT
    new_th = th + new_thdot * DT
    clamped = jnp.abs(new_th) > MAX_ANGLE
    new_th = jnp.clip(new_th, -MAX_ANGLE, MAX_ANGLE)
    new_thdot = jnp.where(clamped, 0.0, new_thdot)
    return jnp.stack([new_th, new_thdot], axis=-1).astype(jnp.float32)


def pendulum_reward(state: Array, action: Array) -> Array:
    """Reward ``r(s, a) = -(1 - exp(-th^2))`` on the CURRENT state (experiments.md [E0]).

    The cost is charged on the state before the step (as gym's Pendulum does), so
    the reward of a transition ``(s, a, s')`` depends on ``s`` only; the action is
    accepted for the ``r(s, a)`` signature and ignored. Since the angle is not
    wrapped, only ``th = 0`` is cost-free (``th = 2 pi`` costs ``1 - exp(-4 pi^2)``).

    Args:
      state: ``(..., 2)``.
      action: ``(..., 1)`` (unused).

    Returns:
      reward: ``(...,)`` float32 in ``(-1, 0]``.
    """
    del action
    th = jnp.asarray(state, jnp.float32)[..., 0]
    return -(1.0 - jnp.exp(-jnp.square(th)))


def step_fn(obs: Array, action: Array, key: PRNGKey) -> tuple[Array, Array]:
    """:data:`wme.types.StepFn` adapter of the real pendulum (deterministic; ``key`` unused).

    Args:
      obs: ``(B, 2)``; action: ``(B, 1)``; key: ignored.

    Returns:
      ``(next_obs (B, 2), reward (B,))`` with the reward of :func:`pendulum_reward`
      on ``obs``.
    """
    del key
    return pendulum_step(obs, action), pendulum_reward(obs, action)


# --------------------------------------------------------------------------------------
# Start distributions
# --------------------------------------------------------------------------------------
def evaluation_initial_states(key: PRNGKey, n: int, std: float = EVAL_INIT_STD) -> Array:
    """Evaluation starts: ``(pi, 0) + N(0, std^2)`` per coordinate (experiments.md [E0]).

    Returns ``(n, 2)`` float32. (One of the authors' scripts uses ``std = 1.0``.)
    """
    noise = jax.random.normal(key, (n, STATE_DIM), jnp.float32)
    return jnp.array([jnp.pi, 0.0], jnp.float32) + jnp.asarray(std, jnp.float32) * noise


def offline_initial_states(key: PRNGKey, n: int) -> Array:
    """Offline-episode starts: ``th ~ U[-2 pi, 4 pi]``, ``thdot ~ U[-15, 15]`` (experiments.md [E0]).

    Returns ``(n, 2)`` float32.
    """
    k_th, k_thdot = jax.random.split(key)
    th = jax.random.uniform(k_th, (n,), jnp.float32, *OFFLINE_TH_RANGE)
    thdot = jax.random.uniform(k_thdot, (n,), jnp.float32, *OFFLINE_THDOT_RANGE)
    return jnp.stack([th, thdot], axis=-1)


# --------------------------------------------------------------------------------------
# Gymnasium environment
# --------------------------------------------------------------------------------------
_jit_step = jax.jit(pendulum_step)
_jit_reward = jax.jit(pendulum_reward)


class WMEPendulumEnv(gymnasium.Env):
    """Gymnasium wrapper of the paper's pendulum (experiments.md [E0]), id ``"wme/Pendulum-v0"``.

    * observation: ``(th, thdot)`` float32, ``Box([-4 pi, -inf], [4 pi, inf])`` (the
      angle clamp; the velocity is not clipped);
    * action: torque, ``Box(-2.5, 2.5, (1,))`` (out-of-range actions are clipped);
    * reward: :func:`pendulum_reward` of the state before the step;
    * ``terminated`` is always False; ``truncated`` becomes True after
      ``max_episode_steps`` (default 200) steps.

    The step calls the same jitted :func:`pendulum_step` as the pure-JAX code, so a
    rollout in this env equals a JAX rollout with the same actions bit for bit.

    Args:
      max_episode_steps: truncation horizon.
      init: ``"evaluation"`` (default; ``(pi, 0) + N(0, init_std^2)``) or
        ``"offline"`` (the uniform offline start distribution). Overridable per
        reset with ``options={"init": ...}``; ``options={"state": (th, thdot)}``
        starts from a given state.
      init_std: std of the evaluation start distribution.
    """

    metadata = {"render_modes": []}

    def __init__(self, max_episode_steps: int = EPISODE_LENGTH, init: str = "evaluation",
                 init_std: float = EVAL_INIT_STD):
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self._check_init(init)
        self.max_episode_steps = int(max_episode_steps)
        self.init = init
        self.init_std = float(init_std)
        high = np.array([MAX_ANGLE, np.inf], np.float32)
        self.observation_space = gymnasium.spaces.Box(-high, high, (STATE_DIM,), np.float32)
        self.action_space = gymnasium.spaces.Box(-MAX_TORQUE, MAX_TORQUE, (ACTION_DIM,), np.float32)
        self._state = np.zeros(STATE_DIM, np.float32)
        self._t = 0

    @staticmethod
    def _check_init(init: str) -> None:
        if init not in ("evaluation", "offline"):
            raise ValueError(f"init must be 'evaluation' or 'offline', got {init!r}")

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        if "state" in options:
            state = np.asarray(options["state"], np.float32).reshape(STATE_DIM)
        else:
            init = options.get("init", self.init)
            self._check_init(init)
            # Draw a JAX key from the gymnasium-seeded numpy generator.
            key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
            if init == "evaluation":
                state = evaluation_initial_states(key, 1, self.init_std)[0]
            else:
                state = offline_initial_states(key, 1)[0]
        self._state = np.asarray(state, np.float32)
        self._t = 0
        return self._state.copy(), {}

    def step(self, action):
        action = np.asarray(action, np.float32).reshape(ACTION_DIM)
        reward = float(_jit_reward(self._state, action))
        self._state = np.asarray(_jit_step(self._state, action), np.float32)
        self._t += 1
        truncated = self._t >= self.max_episode_steps
        return self._state.copy(), reward, False, truncated, {}


def _register() -> None:
    """Register :class:`WMEPendulumEnv` once (importing the module twice is harmless)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=WMEPendulumEnv,
                           max_episode_steps=None, disable_env_checker=False)


_register()


# --------------------------------------------------------------------------------------
# Offline dataset (experiments.md [E0]: 5 episodes x 200 steps, uniform random torque)
# --------------------------------------------------------------------------------------
@functools.partial(jax.jit, static_argnames=("num_episodes", "episode_length"))
def _rollout_random(key: PRNGKey, low: Array, high: Array, *, num_episodes: int,
                    episode_length: int) -> tuple[Array, Array, Array, Array]:
    """Random-torque episodes: returns obs, act, rew, next_obs each ``(E, T, .)``."""
    k_init, k_act = jax.random.split(key)
    s0 = offline_initial_states(k_init, num_episodes)
    actions = jax.random.uniform(k_act, (episode_length, num_episodes, ACTION_DIM),
                                 jnp.float32, low, high)

    def body(s, a):
        s_next = pendulum_step(s, a)
        return s_next, (s, pendulum_reward(s, a), s_next)

    _, (obs, rew, next_obs) = jax.lax.scan(body, s0, actions)
    swap = lambda x: jnp.swapaxes(x, 0, 1)  # (T, E, ...) -> (E, T, ...)
    return swap(obs), swap(actions), swap(rew), swap(next_obs)


def generate_offline_dataset(seed: int = 0, num_episodes: int = 5, episode_length: int = EPISODE_LENGTH,
                             *, low_torque: float = -MAX_TORQUE, high_torque: float = MAX_TORQUE) -> "wme.data.Dataset":
    """The paper's offline pendulum data (experiments.md [E0]): random-torque episodes.

    ``num_episodes`` episodes of ``episode_length`` steps, each started from
    :func:`offline_initial_states`, torque ``~ U[low_torque, high_torque]`` i.i.d.
    per step. Rows are episode-major (episode 0's steps first). ``terminals`` are
    all False; ``timeouts`` is True on the last step of every episode. Generation
    is one jitted ``lax.scan`` and deterministic for a seed.

    Returns:
      ``wme.data.Dataset`` with ``N = num_episodes * episode_length`` rows
        (default 1000), observations ``(N, 2)``, actions ``(N, 1)``, rewards ``(N,)``
        (:func:`pendulum_reward` of the observation) and next_observations ``(N, 2)``.
    """
    if num_episodes < 1 or episode_length < 1:
        raise ValueError(f"num_episodes and episode_length must be >= 1, got "
                         f"{num_episodes} and {episode_length}")
    if not low_torque <= high_torque:
        raise ValueError(f"low_torque ({low_torque}) must be <= high_torque ({high_torque})")
    from wme.data.dataset import Dataset  # lazy: keeps `import wme.envs` light

    obs, act, rew, next_obs = _rollout_random(
        jax.random.PRNGKey(seed), jnp.float32(low_torque), jnp.float32(high_torque),
        num_episodes=int(num_episodes), episode_length=int(episode_length))
    n = num_episodes * episode_length
    timeouts = np.zeros((num_episodes, episode_length), bool)
    timeouts[:, -1] = True
    return Dataset(
        observations=np.asarray(obs, np.float32).reshape(n, STATE_DIM),
        actions=np.asarray(act, np.float32).reshape(n, ACTION_DIM),
        rewards=np.asarray(rew, np.float32).reshape(n),
        next_observations=np.asarray(next_obs, np.float32).reshape(n, STATE_DIM),
        terminals=np.zeros(n, bool),
        timeouts=timeouts.reshape(n),
        metadata={
            "env": ENV_ID, "source": "wme.envs.pendulum.generate_offline_dataset",
            "seed": int(seed), "num_episodes": int(num_episodes),
            "episode_length": int(episode_length), "behaviour": "uniform random torque",
            "low_torque": float(low_torque), "high_torque": float(high_torque),
            "gamma": GAMMA,
        },
    )


# --------------------------------------------------------------------------------------
# True value of a policy (experiments.md [E1])
# --------------------------------------------------------------------------------------
def rollout(policy: Policy, key: PRNGKey, init_states: Array, horizon: int = EPISODE_LENGTH
            ) -> tuple[Array, Array, Array]:
    """Run ``policy`` in the real pendulum from ``init_states (B, 2)`` for ``horizon`` steps.

    Traceable (``lax.scan``); one fresh key per step for the policy.

    Returns:
      ``(states (horizon + 1, B, 2), actions (horizon, B, 1), rewards (horizon, B))``;
      ``rewards[t]`` is the reward of ``states[t]``.
    """
    keys = jax.random.split(key, horizon)

    def body(s, k):
        a = jnp.asarray(policy(s, k), jnp.float32).reshape(s.shape[:-1] + (ACTION_DIM,))
        return pendulum_step(s, a), (s, a, pendulum_reward(s, a))

    s_last, (states, actions, rewards) = jax.lax.scan(body, jnp.asarray(init_states, jnp.float32), keys)
    return jnp.concatenate([states, s_last[None]], axis=0), actions, rewards


@functools.partial(jax.jit, static_argnames=("policy", "num_episodes", "horizon"))
def _discounted_returns(policy: Policy, key: PRNGKey, gamma: Array, init_std: Array, *,
                        num_episodes: int, horizon: int) -> Array:
    k_init, k_pol = jax.random.split(key)
    s0 = evaluation_initial_states(k_init, num_episodes, init_std)
    _, _, rewards = rollout(policy, k_pol, s0, horizon)
    discounts = gamma ** jnp.arange(horizon, dtype=jnp.float32)
    return jnp.sum(rewards * discounts[:, None], axis=0)


def true_return(policy: Policy, key: PRNGKey, *, num_episodes: int = 100, horizon: int = EPISODE_LENGTH,
                gamma: float = GAMMA, init_std: float = EVAL_INIT_STD
                ) -> tuple[float, float, np.ndarray]:
    """The paper's "true value" of a policy (experiments.md [E1]).

    Mean of ``sum_{t<horizon} gamma^t r(s_t)`` over ``num_episodes`` real episodes
    started from :func:`evaluation_initial_states` (std ``init_std``).

    Args:
      policy: ``(obs (B, 2), key) -> action (B, 1)``, JAX-traceable and hashable
        (it is a static argument of the jitted rollout).

    Returns:
      ``(mean, standard_error, returns (num_episodes,))``; the standard error is
      ``std(returns, ddof=1) / sqrt(num_episodes)`` (0 for one episode).
    """
    if num_episodes < 1 or horizon < 1:
        raise ValueError(f"num_episodes and horizon must be >= 1, got {num_episodes} and {horizon}")
    returns = np.asarray(_discounted_returns(policy, key, jnp.float32(gamma), jnp.float32(init_std),
                                             num_episodes=int(num_episodes), horizon=int(horizon)))
    mean = float(returns.mean())
    se = float(returns.std(ddof=1) / np.sqrt(num_episodes)) if num_episodes > 1 else 0.0
    return mean, se, returns
