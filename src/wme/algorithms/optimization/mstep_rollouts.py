"""The M-step's data flow (method.md [M12]): one step of P model episodes with the penalised reward,
termination, divergence and resets (:func:`model_env_step`); the circular buffer of model transitions;
SAC minibatches of offline and model rows; the uniform warm-up policy before ``learning_starts``.
All pure JAX, traced inside the M-step's ``lax.scan`` (:mod:`wme.algorithms.optimization.mstep`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wme import rollout as wrollout
from wme.algorithms.optimization.penalty import _clipped_penalty


def _insert(buffer, ptr, size, trans: dict, valid):
    """Write the valid rows of ``trans`` (M, ...) contiguously at ptr (circular); invalid rows are dropped
    (scattered to the out-of-range index C with mode="drop")."""
    cap = buffer["rewards"].shape[0]
    v = valid.astype(jnp.int32)
    pos = (ptr + jnp.cumsum(v) - 1) % cap
    idx = jnp.where(valid, pos, cap)
    buffer = {k: buffer[k].at[idx].set(trans[k].astype(buffer[k].dtype), mode="drop") for k in buffer}
    n = jnp.sum(v)
    return buffer, (ptr + n) % cap, jnp.minimum(size + n, cap)


def model_env_step(key, env_obs, env_t, *, step_fn, policy, penalty_fn, coef, reward_clip, init_fn,
                   max_episode_steps, termination_fn=None, max_abs_state=1e10, state_bounds=None,
                   halt_bounds=None, halt_reward=0.0, halt_fn=None):
    """One step of P model episodes with the penalised reward, termination, divergence and resets.

    Args:
      env_obs (P, S), env_t (P,) int: current states and episode step counts.
      step_fn / policy: the model and the (stochastic) policy; penalty_fn(obs, act) -> (P,) c_hat - h_min.
      coef, reward_clip: r_tilde = clip(r_hat - coef * penalty, +-reward_clip); |r_hat| > reward_clip diverges.
      init_fn(key, n): fresh start states for ended episodes.
      max_abs_state, state_bounds: the divergence rule (wme.rollout.branched_rollout): a next state with
        |s| > max_abs_state or outside state_bounds = (low (S,), high (S,)) diverges (None: no box).
      halt_bounds: None, or (low (S,), high (S,)) of the halt box (``OptimizationConfig.halt_factor``): a
        step whose next state leaves it, or diverges, *halts*: it is stored (valid) as a terminal transition
        (done = 1) with reward ``halt_reward`` and next state = its start state (finite, never bootstrapped).
      halt_fn: None, or (obs, act) -> (P,) bool: these steps halt too (e.g. an ensemble-disagreement test);
        needs ``halt_bounds`` (pass (-inf, inf) for none).
    Returns (transition dict with observations, actions, rewards (r_tilde), next_observations, dones
    (terminated), raw_rewards (r_hat); valid (P,) = not diverged; next env_obs; next env_t; events dict
    of (P,) bools terminated / diverged / halted / truncated / ended and step lengths).
    A terminated step is stored with done = 1; a truncated one (max_episode_steps) with done = 0; a
    diverged one is not stored (valid False). Ended episodes restart from init_fn.
    """
    k_step, k_reset = jax.random.split(key)
    ro = wrollout.branched_rollout(k_step, step_fn, policy, env_obs, horizon=1, termination_fn=termination_fn,
                                   max_abs_state=max_abs_state, max_abs_reward=reward_clip, state_bounds=state_bounds)
    obs, act, r_hat, nxt = ro.obs[0], ro.actions[0], ro.rewards[0], ro.next_obs[0]
    term, div, valid = ro.terminals[0], ro.diverged[0], ro.valid[0]
    pen = _clipped_penalty(r_hat, penalty_fn(obs, act), coef, reward_clip)
    halted = jnp.zeros_like(div)
    if halt_bounds is not None:
        lo, hi = halt_bounds
        outside = jnp.any((nxt < lo) | (nxt > hi), axis=-1)
        if halt_fn is not None:
            outside = outside | halt_fn(obs, act)
        halted = div | (valid & outside & ~term)
        pen = jnp.where(halted, jnp.asarray(halt_reward, pen.dtype), pen)
        nxt = jnp.where(halted[:, None], obs, nxt)
        r_hat = jnp.where(div, 0.0, r_hat)
        valid = valid | halted
        term = term | halted
        div = div & ~halted
    t1 = env_t + 1
    trunc = (t1 >= max_episode_steps) & ~term & ~div
    ended = term | div | trunc
    fresh = init_fn(k_reset, env_obs.shape[0]).astype(env_obs.dtype)
    new_obs = jnp.where(ended[:, None], fresh, nxt)
    new_t = jnp.where(ended, 0, t1)
    trans = {"observations": obs, "actions": act, "rewards": pen, "next_observations": nxt,
             "dones": term.astype(jnp.float32), "raw_rewards": r_hat}
    events = {"terminated": term & ~halted, "diverged": div, "halted": halted, "truncated": trunc, "ended": ended,
              "length": jnp.where(div, env_t, t1)}
    return trans, valid, new_obs, new_t, events


def _sample_batch(key, data: dict, buffer: dict, size, n_real: int, n_model: int) -> dict:
    """One SAC minibatch: ``n_real`` offline rows of ``data`` (uniform with replacement) followed by
    ``n_model`` rows of the first ``size`` rows of the model-rollout ``buffer``; ``key`` is split into
    (offline key, buffer key)."""
    k_r, k_m = jax.random.split(key)
    parts = []
    if n_real:
        ir = jax.random.randint(k_r, (n_real,), 0, data["rewards"].shape[0])
        parts.append({k: data[k][ir] for k in data})
    if n_model:
        im = jax.random.randint(k_m, (n_model,), 0, jnp.maximum(size, 1))
        parts.append({k: buffer[k][im] for k in buffer})
    return {k: jnp.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}


def _warmup_policy(policy, warm, low: np.ndarray, high: np.ndarray):
    """``policy`` where ``warm`` (a traced bool) is False; else actions drawn uniformly from the box
    [low, high) (A,) with the policy's key: ``uniform(key, (B, A), low, high)``. Only the taken branch
    runs (``lax.cond``)."""
    low, high = np.asarray(low, np.float32), np.asarray(high, np.float32)

    def act(obs, key):
        def uniform():
            return jax.random.uniform(key, (obs.shape[0], low.shape[0]), jnp.float32, low, high)

        def learned():
            return policy(obs, key).astype(jnp.float32)

        return jax.lax.cond(warm, uniform, learned)

    return act
