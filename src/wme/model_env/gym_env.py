"""The ``gymnasium.Env`` face of a fitted ensemble, :class:`ModelEnv`: host-side episode bookkeeping and
gymnasium seeding around one jitted :class:`~wme.model_env.functional.FunctionalModelEnv` step."""

from __future__ import annotations

from typing import Any, Callable, Optional

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from wme.model_env.from_run import model_env_arguments
from wme.model_env.functional import FunctionalModelEnv, ModelEnvState, _f32
from wme.models.ensemble import EnsembleModel
from wme.models.error_model import ErrorModel
from wme.types import TerminationFn


@jax.jit
def _jit_reset(fenv: FunctionalModelEnv, key):
    key, k_init = jax.random.split(key)
    state, _ = fenv.reset(k_init)
    return state, key


@jax.jit
def _jit_step(fenv: FunctionalModelEnv, state: ModelEnvState, action, key):
    key, k_step = jax.random.split(key)
    return fenv.step(state, action, k_step), key


class ModelEnv(gymnasium.Env):
    """A fitted ensemble as a ``gymnasium.Env`` (dynamics, reward, divergence, termination and
    truncation: the package docstring of :mod:`wme.model_env`).

    Args:
      model: the fitted ``wme.models.EnsembleModel``.
      init_obs: (M, S) start states, drawn uniformly at each reset (``Dataset.initial_observations``).
      action_low, action_high: the action box, scalars or (A,) (the task's; actions are clipped to it).
      termination_fn: the task's rule ``(obs, action, next_obs) -> done``
        (``wme.envs.termination.get_termination_fn``); None: never (halfcheetah, pendulum).
      state_bounds: (low (S,), high (S,)) divergence box (``wme.rollout.divergence_bounds``); None: none.
      error_model, penalty_coef, h_min, reward_clip: the penalised reward
        r = clip(r_hat - penalty_coef (c_hat(s, a) - h_min), +-reward_clip); h_min None: the error
        model's own h_hat_min (what Algorithm 3's M-step uses).
      max_abs_state, max_abs_reward: further divergence thresholds on |s'| and |r_hat| (None: none).
      max_episode_steps: time limit (``truncated``).
      reward_fn: ``(obs (B, S), action (B, A)) -> (B,)`` for a model that does not learn the reward.

    Randomness: each reset takes a JAX key, ``options["key"]`` or else ``PRNGKey(n)`` with n drawn
    from the gymnasium-seeded ``np_random`` (so ``reset(seed=s)`` fixes the episode), then
    ``key, k = split(key)``: k draws the start state; every step ``key, k = split(key)`` and k is the
    key of ``wme.models.step``. ``options["state"]`` (S,) starts from a given state. One jitted step
    (module-level, shared by every env of the same shapes) runs per call; ``functional`` is the
    :class:`FunctionalModelEnv` it runs, ``num_steps`` counts all steps taken.
    """

    metadata = {"render_modes": []}

    def __init__(self, model: EnsembleModel, init_obs, action_low, action_high, *,
                 termination_fn: Optional[TerminationFn] = None, state_bounds=None,
                 error_model: Optional[ErrorModel] = None, penalty_coef: float = 0.0, h_min: Optional[float] = None,
                 reward_clip: float = np.inf, max_abs_state: float = 1e10, max_abs_reward: Optional[float] = None,
                 max_episode_steps: int = 1000, reward_fn: Optional[Callable] = None):
        self.functional = FunctionalModelEnv.create(
            model, init_obs, action_low, action_high, termination_fn=termination_fn, state_bounds=state_bounds,
            error_model=error_model, penalty_coef=penalty_coef, h_min=h_min, reward_clip=reward_clip,
            max_abs_state=max_abs_state, max_abs_reward=max_abs_reward, max_episode_steps=max_episode_steps,
            reward_fn=reward_fn)
        f = self.functional
        self.max_episode_steps = int(max_episode_steps)
        self.observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (model.obs_dim,), np.float32)
        self.action_space = gymnasium.spaces.Box(np.asarray(f.action_low), np.asarray(f.action_high),
                                                 (model.act_dim,), np.float32)
        self.num_steps = 0
        self._state: Optional[ModelEnvState] = None
        self._key = None
        self._done = True

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None):
        super().reset(seed=seed)
        options = dict(options or {})
        key = options.get("key")
        if key is None:
            key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        state, self._key = _jit_reset(self.functional, key)
        if "state" in options:
            obs = np.asarray(options["state"], np.float32)
            if obs.shape != self.observation_space.shape or not np.isfinite(obs).all():
                raise ValueError(f"options['state'] must be a finite array of shape {self.observation_space.shape}, "
                                 f"got {obs.shape}")
            state = ModelEnvState(_f32(obs), jnp.zeros((), jnp.int32))
        self._state, self._done = state, False
        return np.asarray(state.obs, np.float32).copy(), {}

    def step(self, action):
        if self._state is None or self._done:
            raise gymnasium.error.ResetNeeded("call reset() before step() (and after an episode has ended)")
        action = np.asarray(action, np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        (state, obs, reward, term, trunc, info), self._key = _jit_step(self.functional, self._state, action, self._key)
        obs, reward, term, trunc, info = jax.device_get((obs, reward, term, trunc, info))
        self._state, self.num_steps = state, self.num_steps + 1
        self._done = bool(term) or bool(trunc)
        info = {k: (bool(v) if np.asarray(v).dtype == bool else v.item()) for k, v in info.items()}
        return np.asarray(obs, np.float32).copy(), float(reward), bool(term), bool(trunc), info

    @classmethod
    def from_run(cls, path, dataset=None, *, penalized: bool = True, iteration: Optional[int] = None,
                 task: Optional[str] = None, action_low=None, action_high=None, divergence_factor="run",
                 max_episode_steps: Optional[int] = None, **kwargs) -> "ModelEnv":
        """A :class:`ModelEnv` from a run directory:

        - ``wme train --out DIR`` (Algorithm 3, ``wme.algorithms.optimization``'s run layout): the
          model of the last published ``iter{i}/stage/`` (or of ``iteration``), checked against its
          manifest, with that stage's penalised reward by default (its error model, ``penalty_coef``
          and ``reward_clip``; h_min = c_hat's h_hat_min, as the M-step) and |r_hat| > reward_clip
          diverging (as in the M-step); ``penalized=False``: the raw model reward r_hat. The run's
          ``divergence_factor``, ``max_abs_state``, ``use_termination`` and ``max_episode_steps`` apply.
        - ``wme model fit --out DIR`` (``config.json``, ``state.msgpack``, ``fit.json``) or any
          ``wme.models.save_model`` directory: the model with its raw reward; the divergence factor
          defaults to ``wme.rollout.DEFAULT_DIVERGENCE_FACTOR``, ``max_episode_steps`` to 1000.

        The dataset (start states, divergence box) is ``dataset`` (a Dataset, name or path) or the one
        the run names (config.json's ``dataset``, fit.json's ``data``). The task (termination rule,
        action box) is ``task``, else the run's, else the dataset's metadata or name; the action box
        comes from ``wme.eval.GYM_IDS[task]`` (the pendulum's torque bound for pendulum) unless
        ``action_low`` / ``action_high`` are given. ``divergence_factor``: "run" (the run's) or a
        value for ``wme.rollout.divergence_bounds``. Other keywords go to :class:`ModelEnv`.
        """
        args, kw = model_env_arguments(path, dataset, penalized=penalized, iteration=iteration, task=task,
                                       action_low=action_low, action_high=action_high,
                                       divergence_factor=divergence_factor, max_episode_steps=max_episode_steps,
                                       **kwargs)
        return cls(*args, **kw)


__all__ = ["ModelEnv"]
