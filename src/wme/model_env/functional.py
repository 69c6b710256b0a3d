"""The pure-JAX model environment :class:`FunctionalModelEnv` (unbatched ``reset`` / ``step``, vmapped for
N episodes) and its episode state :class:`ModelEnvState`; the step rule is the package docstring's."""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from wme.models.ensemble import EnsembleModel, step as model_step
from wme.models.error_model import ErrorModel, predict_error
from wme.rollout import checked_step, draw_rows
from wme.types import Array, PRNGKey, TerminationFn


class ModelEnvState(NamedTuple):
    """The state of one model episode: ``obs`` (S,) float32 and ``t`` () int32 steps taken."""

    obs: Array
    t: Array


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


def _checked_init_obs(init_obs, s: int) -> np.ndarray:
    """``init_obs`` as a finite float32 (M, S) array, M >= 1."""
    init_obs = np.asarray(init_obs, np.float32)
    if init_obs.ndim != 2 or init_obs.shape[0] == 0 or init_obs.shape[1] != s:
        raise ValueError(f"init_obs must have shape (M, {s}) with M >= 1 (the model's state dim), "
                         f"got {init_obs.shape}")
    if not np.isfinite(init_obs).all():
        raise ValueError("init_obs contains non-finite values")
    return init_obs


def _checked_action_box(action_low, action_high, a: int) -> tuple[np.ndarray, np.ndarray]:
    """(low (A,), high (A,)) float32 from scalars or (A,) arrays; finite with low < high."""
    if np.shape(action_low) not in ((), (a,)) or np.shape(action_high) not in ((), (a,)):
        raise ValueError(f"action_low / action_high must be scalars or have shape ({a},) (the model's action "
                         f"dim), got {np.shape(action_low)} and {np.shape(action_high)}")
    low = np.broadcast_to(np.asarray(action_low, np.float32), (a,))
    high = np.broadcast_to(np.asarray(action_high, np.float32), (a,))
    if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
        raise ValueError(f"the action box needs finite bounds with low < high, got {low} and {high}")
    return low, high


def _checked_state_box(state_bounds, s: int, max_abs_state: float) -> tuple[np.ndarray, np.ndarray]:
    """(low (S,), high (S,)) float32 of the divergence box: ``state_bounds`` (None: unbounded)
    intersected with [-max_abs_state, max_abs_state]."""
    if state_bounds is None:
        s_low, s_high = np.full(s, -np.inf, np.float32), np.full(s, np.inf, np.float32)
    else:
        try:
            s_low, s_high = (np.broadcast_to(np.asarray(b, np.float32), (s,)) for b in state_bounds)
        except (TypeError, ValueError):
            raise ValueError(f"state_bounds must be a pair (low, high) of arrays of shape ({s},)") from None
    if not max_abs_state > 0:
        raise ValueError(f"max_abs_state must be > 0, got {max_abs_state}")
    m = float(max_abs_state)
    return np.maximum(s_low, -m), np.minimum(s_high, m)


def _check_reward_terms(model, error_model, penalty_coef, h_min, reward_fn, in_dim: int) -> None:
    """The penalised reward's arguments: an error model exactly when penalised and of input dim S + A,
    a finite coefficient, and ``reward_fn`` for a model that does not learn the reward."""
    if error_model is None and (penalty_coef != 0 or h_min is not None):
        raise ValueError("penalty_coef / h_min need the error model c_hat: pass error_model= "
                         "(wme.models.error_model.load_error_model)")
    if error_model is not None and error_model.in_dim != in_dim:
        raise ValueError(f"the error model takes inputs of dim {error_model.in_dim}, the model (s, a) has {in_dim}")
    if not np.isfinite(penalty_coef):
        raise ValueError(f"penalty_coef must be finite, got {penalty_coef}")
    if not model.config.learn_reward and reward_fn is None:
        raise ValueError("this model does not learn the reward: pass reward_fn(obs (B, S), action (B, A)) -> (B,)")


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
        init_obs = _checked_init_obs(init_obs, s)
        low, high = _checked_action_box(action_low, action_high, a)
        s_low, s_high = _checked_state_box(state_bounds, s, max_abs_state)
        if not reward_clip > 0:
            raise ValueError(f"reward_clip must be > 0 (inf: no clipping), got {reward_clip}")
        if int(max_episode_steps) != max_episode_steps or max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
        _check_reward_terms(model, error_model, penalty_coef, h_min, reward_fn, s + a)
        h = 0.0 if error_model is None else (error_model.h_min if h_min is None else h_min)
        return cls(model=model, init_obs=_f32(init_obs), action_low=_f32(low), action_high=_f32(high),
                   state_low=_f32(s_low), state_high=_f32(s_high),
                   max_abs_reward=_f32(np.inf if max_abs_reward is None else max_abs_reward),
                   error_model=error_model, penalty_coef=_f32(penalty_coef), h_min=_f32(h),
                   reward_clip=_f32(reward_clip), max_episode_steps=jnp.asarray(int(max_episode_steps), jnp.int32),
                   termination_fn=termination_fn, reward_fn=reward_fn)

    def reset(self, key: PRNGKey) -> tuple[ModelEnvState, Array]:
        """A start state drawn uniformly from ``init_obs`` with ``key``: (state, obs (S,))."""
        obs = draw_rows(key, self.init_obs)
        return ModelEnvState(obs, jnp.zeros((), jnp.int32)), obs

    def _model_step(self, obs, action, key):
        """(s' (B, S), r_hat (B,)) ~ P_theta(. | s, a) (``wme.models.step``, or ``reward_fn`` for r)."""
        return model_step(self.model, obs, action, key, reward_fn=self.reward_fn)

    def step(self, state: ModelEnvState, action, key: PRNGKey, autoreset: bool = False):
        """One model step (package docstring): (state', obs' (S,), reward (), terminated (), truncated (),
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
        st = checked_step(self._model_step, self.termination_fn, obs[None], act[None], key, self.state_low,
                          self.state_high, self.max_abs_reward)
        nxt, r_hat, rule, diverged = st.next_obs[0], st.reward[0], st.terminated[0], st.diverged[0]
        if self.error_model is None:
            penalty = jnp.zeros((), jnp.float32)
        else:
            penalty = predict_error(self.error_model, obs[None], act[None])[0] - self.h_min
        reward = jnp.clip(r_hat - self.penalty_coef * penalty, -self.reward_clip, self.reward_clip)
        reward = jnp.where(diverged, 0.0, reward).astype(jnp.float32)
        t = state.t + 1
        terminated = rule | diverged
        truncated = (t >= self.max_episode_steps) & ~terminated
        info = {"diverged": diverged, "terminated_by_rule": rule, "model_reward": r_hat, "penalty": penalty, "t": t}
        new_state = ModelEnvState(nxt, t)
        if autoreset:
            fresh, _ = self.reset(k_reset)
            ended = terminated | truncated
            new_state = jax.tree_util.tree_map(lambda f, n: jnp.where(ended, f, n), fresh, new_state)
            info["final_obs"] = nxt
        return new_state, new_state.obs, reward, terminated, truncated, info


__all__ = ["FunctionalModelEnv", "ModelEnvState"]
