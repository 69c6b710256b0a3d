"""A fitted dynamics ensemble as an environment: :class:`ModelEnv` (``gymnasium.Env``, e.g. for
Stable-Baselines3) and :class:`FunctionalModelEnv` (pure JAX ``reset`` / ``step``; vmapped for
N episodes at once). Both are re-exported lazily as ``wme.envs.ModelEnv`` / ``wme.envs.FunctionalModelEnv``.

Layering: the module imports ``wme.models``, ``wme.rollout``, ``wme.eval`` and ``wme.data``, so it sits
above ``wme.rollout`` (docs/architecture.md), not inside ``wme.envs`` (a low layer imported by
``wme.agents``); ``wme.envs.__getattr__`` imports it on first use only.

One step from state s with action a (a clipped to the action box, as MuJoCo's ctrlrange does),
with (s', r_hat) ~ P_theta(. | s, a) (``wme.models.step``: a uniformly random elite member):

- reward   r = clip(r_hat - coef * (c_hat(s, a) - h_min), -reward_clip, reward_clip)
  (the penalised reward r_tilde of Algorithm 3, method.md [M12]; coef = 0 and no error model:
  r = clip(r_hat, +-reward_clip), by default r = r_hat);
- diverged when s', r_hat or a has a non-finite entry, s' leaves the box
  ``state_bounds`` = (low (S,), high (S,)) (``wme.rollout.divergence_bounds`` of the data in
  :meth:`ModelEnv.from_run`) intersected with |s'| <= max_abs_state, or |r_hat| > max_abs_reward
  (the rule of ``wme.rollout``). A diverged step ends the episode with ``terminated=True``,
  reward 0 and the observation left at s: like ``wme.rollout.discounted_returns`` it earns no
  further reward, i.e. it is absorbing with value 0 (a ``truncated`` end would make an agent
  bootstrap from a state the model cannot predict). ``info["diverged"]`` tells it apart;
- terminated when the task's rule fires on s' (``wme.envs.termination``; never when diverged),
  ``info["terminated_by_rule"]``; the step keeps its reward and s';
- truncated when the episode reaches ``max_episode_steps`` steps without ending otherwise.

Start states are drawn uniformly from ``init_obs`` (a dataset's episode starts, the empirical rho).

Vector form: :class:`FunctionalModelEnv` rather than a ``gymnasium.vector.VectorEnv``. Its
``reset(key)`` / ``step(state, action, key)`` are pure, so N episodes are ``jax.vmap`` of one
(one compiled call for all N, with per-episode keys) and a JAX agent (``wme.agents.sac``) can fuse
env and updates into one ``lax.scan`` with no host round-trip per step, which a VectorEnv forces;
SB3 builds its own vectorisation (``DummyVecEnv``) over :class:`ModelEnv` anyway. ``autoreset=True``
restarts ended episodes inside ``step`` (``info["final_obs"]`` keeps the last state).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, NamedTuple, Optional

import flax.struct
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from wme import rollout as wrollout
from wme.checked_io import read_json_file
from wme.models.ensemble import EnsembleModel, load_model, step as model_step
from wme.models.error_model import ErrorModel, load_error_model, predict_error
from wme.rundir import step_dirs, validate_stage
from wme.types import Array, PRNGKey, TerminationFn


class ModelEnvState(NamedTuple):
    """The state of one model episode: ``obs`` (S,) float32 and ``t`` () int32 steps taken."""

    obs: Array
    t: Array


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


@flax.struct.dataclass
class FunctionalModelEnv:
    """Pure-JAX model environment (a pytree; build it with :meth:`create`). Methods are
    unbatched (one episode, obs (S,), action (A,)); N episodes: ``jax.vmap(env.step)(states,
    actions, keys)`` with ``keys = jax.random.split(key, N)``.

    Fields: ``model``; ``init_obs`` (M, S); ``action_low``, ``action_high`` (A,); ``state_low``,
    ``state_high`` (S,) the divergence box already intersected with +-max_abs_state;
    ``max_abs_reward``, ``penalty_coef``, ``h_min``, ``reward_clip`` () float32 (inf: no bound);
    ``error_model`` (None: no penalty); ``max_episode_steps`` () int32; static ``termination_fn``,
    ``reward_fn`` (for models that do not learn the reward: ``(obs (B, S), action (B, A)) -> (B,)``).
    """

    model: EnsembleModel
    init_obs: Array
    action_low: Array
    action_high: Array
    state_low: Array
    state_high: Array
    max_abs_reward: Array
    error_model: Optional[ErrorModel]
    penalty_coef: Array
    h_min: Array
    reward_clip: Array
    max_episode_steps: Array
    termination_fn: Optional[TerminationFn] = flax.struct.field(pytree_node=False, default=None)
    reward_fn: Optional[Callable] = flax.struct.field(pytree_node=False, default=None)

    @classmethod
    def create(cls, model: EnsembleModel, init_obs, action_low, action_high, *, termination_fn=None,
               state_bounds=None, error_model: Optional[ErrorModel] = None, penalty_coef: float = 0.0,
               h_min: Optional[float] = None, reward_clip: float = np.inf, max_abs_state: float = 1e10,
               max_abs_reward: Optional[float] = None, max_episode_steps: int = 1000,
               reward_fn: Optional[Callable] = None) -> "FunctionalModelEnv":
        """Check and convert the arguments of :class:`ModelEnv` (its docstring) to float32 arrays."""
        s, a = model.obs_dim, model.act_dim
        init_obs = np.asarray(init_obs, np.float32)
        if init_obs.ndim != 2 or init_obs.shape[0] == 0 or init_obs.shape[1] != s:
            raise ValueError(f"init_obs must have shape (M, {s}) with M >= 1 (the model's state dim), "
                             f"got {init_obs.shape}")
        if not np.isfinite(init_obs).all():
            raise ValueError("init_obs contains non-finite values")
        if np.shape(action_low) not in ((), (a,)) or np.shape(action_high) not in ((), (a,)):
            raise ValueError(f"action_low / action_high must be scalars or have shape ({a},) (the model's action "
                             f"dim), got {np.shape(action_low)} and {np.shape(action_high)}")
        low = np.broadcast_to(np.asarray(action_low, np.float32), (a,))
        high = np.broadcast_to(np.asarray(action_high, np.float32), (a,))
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
            raise ValueError(f"the action box needs finite bounds with low < high, got {low} and {high}")
        if state_bounds is None:
            s_low, s_high = np.full(s, -np.inf, np.float32), np.full(s, np.inf, np.float32)
        else:
            try:
                s_low, s_high = (np.broadcast_to(np.asarray(b, np.float32), (s,)) for b in state_bounds)
            except (TypeError, ValueError):
                raise ValueError(f"state_bounds must be a pair (low, high) of arrays of shape ({s},)") from None
        if not max_abs_state > 0:
            raise ValueError(f"max_abs_state must be > 0, got {max_abs_state}")
        if not reward_clip > 0:
            raise ValueError(f"reward_clip must be > 0 (inf: no clipping), got {reward_clip}")
        if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
        if error_model is None and (penalty_coef != 0 or h_min is not None):
            raise ValueError("penalty_coef / h_min need the error model c_hat: pass error_model= "
                             "(wme.models.error_model.load_error_model)")
        if error_model is not None and error_model.in_dim != s + a:
            raise ValueError(f"the error model takes inputs of dim {error_model.in_dim}, the model (s, a) has {s + a}")
        if not np.isfinite(penalty_coef):
            raise ValueError(f"penalty_coef must be finite, got {penalty_coef}")
        if not model.config.learn_reward and reward_fn is None:
            raise ValueError("this model does not learn the reward: pass reward_fn(obs (B, S), action (B, A)) -> (B,)")
        h = 0.0 if error_model is None else (error_model.h_min if h_min is None else h_min)
        m = float(max_abs_state)
        return cls(model=model, init_obs=_f32(init_obs), action_low=_f32(low), action_high=_f32(high),
                   state_low=_f32(np.maximum(s_low, -m)), state_high=_f32(np.minimum(s_high, m)),
                   max_abs_reward=_f32(np.inf if max_abs_reward is None else max_abs_reward),
                   error_model=error_model, penalty_coef=_f32(penalty_coef), h_min=_f32(h),
                   reward_clip=_f32(reward_clip), max_episode_steps=jnp.asarray(int(max_episode_steps), jnp.int32),
                   termination_fn=termination_fn, reward_fn=reward_fn)

    def reset(self, key: PRNGKey) -> tuple[ModelEnvState, Array]:
        """A start state drawn uniformly from ``init_obs`` with ``key``: (state, obs (S,))."""
        obs = self.init_obs[jax.random.randint(key, (), 0, self.init_obs.shape[0])]
        return ModelEnvState(obs, jnp.zeros((), jnp.int32)), obs

    def step(self, state: ModelEnvState, action, key: PRNGKey, autoreset: bool = False):
        """One model step (module docstring): (state', obs' (S,), reward (), terminated (), truncated (),
        info). ``key`` goes to ``wme.models.step`` unchanged; with ``autoreset`` it is split first,
        ``split(key)[0]`` for the step and ``split(key)[1]`` for the restart of an ended episode
        (the state and obs returned are then the fresh start). info: ``diverged``, ``terminated_by_rule``,
        ``model_reward`` (r_hat, 0 where diverged), ``penalty`` (c_hat - h_min; 0 without an error model), ``t`` (steps
        taken, counting this one); with ``autoreset`` also ``final_obs`` (the state reached)."""
        if autoreset:
            key, k_reset = jax.random.split(key)
        obs = state.obs
        act = jnp.clip(jnp.asarray(action, jnp.float32).reshape(self.action_low.shape), self.action_low,
                       self.action_high)
        nxt, r_hat = model_step(self.model, obs[None], act[None], key, reward_fn=self.reward_fn)
        nxt, r_hat = nxt[0].astype(jnp.float32), jnp.reshape(r_hat, ()).astype(jnp.float32)
        diverged = wrollout.step_diverged(nxt, act, r_hat, self.state_low, self.state_high, self.max_abs_reward)
        rule = (jnp.zeros((), bool) if self.termination_fn is None else
                jnp.reshape(self.termination_fn(obs[None], act[None], nxt[None]), ()).astype(bool) & ~diverged)
        if self.error_model is None:
            penalty = jnp.zeros((), jnp.float32)
        else:
            penalty = predict_error(self.error_model, obs[None], act[None])[0] - self.h_min
        reward = jnp.clip(r_hat - self.penalty_coef * penalty, -self.reward_clip, self.reward_clip)
        reward = jnp.where(diverged, 0.0, reward).astype(jnp.float32)
        nxt = jnp.where(diverged, obs, nxt)
        t = state.t + 1
        terminated = rule | diverged
        truncated = (t >= self.max_episode_steps) & ~terminated
        info = {"diverged": diverged, "terminated_by_rule": rule, "model_reward": jnp.where(diverged, 0.0, r_hat),
                "penalty": penalty, "t": t}
        new_state = ModelEnvState(nxt, t)
        if autoreset:
            fresh, _ = self.reset(k_reset)
            ended = terminated | truncated
            new_state = jax.tree_util.tree_map(lambda f, n: jnp.where(ended, f, n), fresh, new_state)
            info["final_obs"] = nxt
        return new_state, new_state.obs, reward, terminated, truncated, info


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
    truncation: the module docstring).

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
        from wme import data as wdata
        from wme.envs.termination import canonical_task_name, get_termination_fn

        root = Path(path)
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: no such run directory")
        stages = step_dirs(root, "iter")
        stages = [(i, d / "stage") for i, d in stages if (d / "stage").is_dir()]
        factor, max_abs_state, use_termination, error_model = wrollout.DEFAULT_DIVERGENCE_FACTOR, 1e10, True, None
        if stages:
            header = read_json_file(root / "config.json", "the train run's configuration")
            cfg = dict(header.get("config") or {})
            found = dict(stages)
            i = stages[-1][0] if iteration is None else int(iteration)
            if i not in found:
                raise ValueError(f"{root} has no published iter{i}/stage/; it has iterations {sorted(found)}")
            validate_stage(found[i], recover=f"use another iteration or re-run wme train on {root}",
                           run=header.get("run_id"), iteration=i)
            stage = read_json_file(found[i] / "stage.json", "a model-stage record")
            model = load_model(str(found[i] / "model"))
            factor = cfg.get("divergence_factor", factor)
            max_abs_state = float(cfg.get("max_abs_state", max_abs_state))
            use_termination = bool(cfg.get("use_termination", True))
            max_episode_steps = max_episode_steps or int(cfg.get("max_episode_steps", 1000))
            kwargs.setdefault("max_abs_reward", float(stage["reward_clip"]))
            if penalized:
                error_model = load_error_model(str(found[i] / "error_model"))
                kwargs.setdefault("penalty_coef", float(stage["penalty_coef"]))
                kwargs.setdefault("reward_clip", float(stage["reward_clip"]))
                kwargs.setdefault("error_model", error_model)
            names, run_task, size = [header.get("dataset")], header.get("task"), header.get("dataset_size")
        elif (root / "state.msgpack").is_file():
            if iteration is not None:
                raise ValueError(f"{root} is a model directory (wme model fit), not a train run: it has no iterations")
            model = load_model(str(root))
            fit = read_json_file(root / "fit.json", "wme model fit's record") if (root / "fit.json").is_file() else {}
            names, run_task, size = [fit.get("data")], None, None
        else:
            raise ValueError(f"{root} is neither a `wme train` run (iter<i>/stage/) nor a model directory "
                             f"(`wme model fit --out`: config.json and state.msgpack)")
        if dataset is None:
            if not names[0]:
                raise ValueError(f"{root} does not name its dataset: pass dataset= (a Dataset, name or path)")
            try:
                dataset = wdata.load(names[0])
            except FileNotFoundError as e:
                raise FileNotFoundError(f"{root} names the dataset {names[0]!r}, which is not found ({e}); "
                                        f"pass dataset=") from None
        data = wdata.load(dataset)
        if (data.obs_dim, data.act_dim) != (model.obs_dim, model.act_dim):
            raise ValueError(f"the dataset has (obs, action) dims ({data.obs_dim}, {data.act_dim}) but the model "
                             f"in {root} has ({model.obs_dim}, {model.act_dim})")
        if size is not None and data.size != size:
            raise ValueError(f"the dataset has {data.size} rows but the run {root} was trained on {size}")
        cands = [task, run_task, data.metadata.get("task"), data.metadata.get("name"), names[0]]
        task_key = None
        for cand in (c for c in cands if c):
            try:
                task_key = canonical_task_name(os.path.basename(str(cand)))
                break
            except ValueError:
                if cand is task:
                    raise
        if action_low is None or action_high is None:
            if task_key is None:
                raise ValueError(f"cannot tell the task of {root} (for the action box): pass task= or "
                                 f"action_low= and action_high=")
            action_low, action_high = task_action_bounds(task_key)
        if task_key is not None:
            if use_termination:
                kwargs.setdefault("termination_fn", get_termination_fn(task_key))
            if task_key == "pendulum" and not model.config.learn_reward:
                from wme.envs.pendulum import pendulum_reward

                kwargs.setdefault("reward_fn", pendulum_reward)
        factor = factor if divergence_factor == "run" else divergence_factor
        kwargs.setdefault("state_bounds", wrollout.divergence_bounds(data.observations, factor,
                                                                     next_observations=data.next_observations))
        kwargs.setdefault("max_abs_state", max_abs_state)
        return cls(model, data.initial_observations, action_low, action_high,
                   max_episode_steps=max_episode_steps or 1000, **kwargs)


def task_action_bounds(task: str) -> tuple[np.ndarray, np.ndarray]:
    """(low (A,), high (A,)) float32 action box of a task (any name ``wme.envs.termination`` knows):
    ``wme.eval.scores.task_action_bounds`` (gymnasium's ``GYM_IDS[task]``) for hopper / walker2d /
    halfcheetah, +-``wme.envs.pendulum.MAX_TORQUE`` for the pendulum."""
    from wme.envs.termination import canonical_task_name
    from wme.eval.scores import task_action_bounds as gym_action_bounds

    key = canonical_task_name(task)
    if key == "pendulum":
        from wme.envs.pendulum import ACTION_DIM, MAX_TORQUE

        return np.full(ACTION_DIM, -MAX_TORQUE, np.float32), np.full(ACTION_DIM, MAX_TORQUE, np.float32)
    return gym_action_bounds(key)


__all__ = ["FunctionalModelEnv", "ModelEnv", "ModelEnvState", "task_action_bounds"]
