"""The M-step of Algorithm 3 (method.md [M12]): SAC in the penalised model MDP, model rollouts and
SAC updates fused in one jitted ``lax.scan`` per evaluation chunk, with checkpoints between chunks."""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wme import models as wmodels
from wme import rollout as wrollout
from wme.agents.sac import SACSpec, SACState, make_policy, make_update
from wme.algorithms.optimization.config import OptimizationConfig
from wme.algorithms.optimization.mstep_curve import (_SAC_METRICS, _summarize_chunk,
                                                     evaluation_point, warn_diverged)
from wme.algorithms.optimization.mstep_rollouts import _insert, _sample_batch, _warmup_policy, model_env_step
from wme.algorithms.optimization.penalty import _clipped_penalty, offline_rewards
from wme.algorithms.optimization.simulation import data_state_bounds
from wme.rollout import uniform_start_sampler
from wme.models import error_model as werr
from wme.models.ensemble import EnsembleModel
from wme.models.error_model import ErrorModel
from wme.rundir import fault_point


class MStepCarry(NamedTuple):
    """State of the jitted M-step loop (P = num_envs, C = buffer_size)."""

    sac: SACState
    buffer: dict
    """observations (C, S), actions (C, A), rewards (C,) penalised, next_observations (C, S), dones (C,)."""
    ptr: jax.Array
    size: jax.Array
    env_obs: jax.Array
    """(P, S) current states of the model episodes."""
    env_t: jax.Array
    """(P,) steps taken in the current episodes."""
    env_return: jax.Array
    """(P,) running sum of r_hat of the current episodes."""
    env_penalized: jax.Array
    """(P,) running sum of r_tilde of the current episodes."""
    it: jax.Array
    """() iterations done in this M-step."""
    key: jax.Array


class MStepInputs(NamedTuple):
    """Arrays the M-step loop reads (passed as arguments, so a new model does not recompile)."""

    model: EnsembleModel
    error_model: ErrorModel
    coef: jax.Array
    """() k of r_tilde = r_hat - k (c_hat - h_min)."""
    reward_clip: jax.Array
    """() clip of r_tilde and divergence threshold of |r_hat|."""
    max_abs_state: jax.Array
    """() divergence threshold of |s|."""
    state_low: jax.Array
    """(S,) lower end of the data-relative divergence box (:func:`data_state_bounds`; -inf: none)."""
    state_high: jax.Array
    """(S,) upper end of that box (+inf: none)."""
    halt_low: jax.Array
    """(S,) lower end of the halt box (``config.halt_factor``; -inf when off: then unused)."""
    halt_high: jax.Array
    """(S,) upper end of the halt box."""
    halt_reward: jax.Array
    """() reward of a halting step (``config.halt_reward``; None: the data's minimum reward)."""
    halt_disagreement: jax.Array
    """() disagreement threshold of the halt rule (``config.halt_disagreement_quantile`` of the data's; inf: off)."""
    data: dict
    """offline observations (N, S), actions, rewards (N,), next_observations, dones (N,); the rewards are
    the penalised ones of :func:`~wme.algorithms.optimization.penalty.offline_rewards` with
    ``penalise_offline_rows`` (:func:`mstep_inputs`)."""
    init_obs: jax.Array
    """(M, S) start states of the model episodes: the data's episode starts (the empirical rho) or a sample
    of the task's start distribution (:func:`start_states_for`)."""


@dataclasses.dataclass(frozen=True)
class _Static:
    spec: SACSpec
    mode: str
    num_envs: int
    max_episode_steps: int
    branch_horizon: int
    branch_batch_size: int
    branch_every: int
    learning_starts: int
    updates_per_iteration: int
    n_real: int
    n_model: int
    termination_fn: Optional[Callable]
    uniform_warmup: bool = False
    reward_fn: Optional[Callable] = None
    """the known reward of a model that does not learn it (the pendulum's); None: the model's r_hat"""
    halt: bool = False
    """model episodes halt at the halt box (config.halt_factor or halt_disagreement_quantile is set)"""
    halt_disagreement: bool = False
    """model episodes halt where the elites disagree more than inp.halt_disagreement"""
    bc_weight: float = 0.0
    """weight of the actor's behaviour-cloning term on the minibatches' n_real offline rows (0: off)"""
    cql_weight: float = 0.0
    """weight of the critic's conservative (COMBO) term: model rows' policy actions vs offline rows (0: off)"""
    offline_starts: bool = False
    """training model episodes (re)start from offline states inp.data["observations"] instead of inp.init_obs
    (config.model_episode_starts == "offline")"""


def _metric_names(static: "_Static") -> tuple:
    """The SAC metrics the M-step's updates report (``bc_mse`` / ``cql_gap`` too with a behaviour-cloning /
    conservative critic term)."""
    return _SAC_METRICS + (("bc_mse",) if static.bc_weight > 0 else ()) + (("cql_gap",) if static.cql_weight > 0 else ())


def _zero_metrics(static: "_Static"):
    return {k: jnp.zeros((), jnp.float32) for k in _metric_names(static)}


@functools.lru_cache(maxsize=16)
def _chunk_fn(static: _Static, length: int):
    """Jitted ``run(carry, inputs) -> (carry, per-iteration stats)`` of ``length`` M-step iterations."""
    spec = static.spec
    update = make_update(spec, bc_weight=static.bc_weight, cql_weight=static.cql_weight, offline_rows=static.n_real)

    def sample(key, data, buffer, size):
        return _sample_batch(key, data, buffer, size, static.n_real, static.n_model)

    def iteration(carry: MStepCarry, inp: MStepInputs):
        key, k_roll, k_upd = jax.random.split(carry.key, 3)
        policy = make_policy(spec, carry.sac.actor_params)
        if static.uniform_warmup and static.learning_starts > 0:
            policy = _warmup_policy(policy, carry.it < static.learning_starts, np.asarray(spec.action_low),
                                    np.asarray(spec.action_high))
        step_fn = wmodels.make_step_fn(inp.model, reward_fn=static.reward_fn)
        penalty_fn = functools.partial(werr.error_penalty, inp.error_model)
        zero = jnp.zeros((), jnp.float32)
        if static.mode == "episodes":
            trans, valid, env_obs, env_t, ev = model_env_step(
                k_roll, carry.env_obs, carry.env_t, step_fn=step_fn, policy=policy, penalty_fn=penalty_fn,
                coef=inp.coef, reward_clip=inp.reward_clip, init_fn=uniform_start_sampler(reset_rows(static, inp)),
                max_episode_steps=static.max_episode_steps, termination_fn=static.termination_fn,
                max_abs_state=inp.max_abs_state, state_bounds=(inp.state_low, inp.state_high),
                halt_bounds=(inp.halt_low, inp.halt_high) if static.halt else None, halt_reward=inp.halt_reward,
                halt_fn=((lambda o, a: wmodels.elite_disagreement(inp.model, o, a) > inp.halt_disagreement)
                         if static.halt_disagreement else None))
            raw = trans.pop("raw_rewards")
            ret = carry.env_return + jnp.where(valid, raw, 0.0)
            pret = carry.env_penalized + jnp.where(valid, trans["rewards"], 0.0)
            ended = ev["ended"]
            buffer, ptr, size = _insert(carry.buffer, carry.ptr, carry.size, trans, valid)
            stats = {
                "transitions": jnp.sum(valid.astype(jnp.float32)),
                "reward_sum": jnp.sum(jnp.where(valid, trans["rewards"], 0.0)),
                "raw_reward_sum": jnp.sum(jnp.where(valid, raw, 0.0)),
                "episodes": jnp.sum(ended.astype(jnp.float32)),
                "episode_return_sum": jnp.sum(jnp.where(ended, ret, 0.0)),
                "episode_penalized_sum": jnp.sum(jnp.where(ended, pret, 0.0)),
                "episode_length_sum": jnp.sum(jnp.where(ended, ev["length"], 0).astype(jnp.float32)),
                "terminated": jnp.sum(ev["terminated"].astype(jnp.float32)),
                "diverged": jnp.sum(ev["diverged"].astype(jnp.float32)),
                "halted": jnp.sum(ev["halted"].astype(jnp.float32)),
            }
            env = dict(env_obs=env_obs, env_t=env_t, env_return=jnp.where(ended, 0.0, ret),
                       env_penalized=jnp.where(ended, 0.0, pret))
        else:
            def rollout(args):
                buffer, ptr, size, k = args
                k_start, k_ro = jax.random.split(k)
                starts = inp.data["observations"][
                    jax.random.randint(k_start, (static.branch_batch_size,), 0, inp.data["rewards"].shape[0])]
                ro = wrollout.branched_rollout(k_ro, step_fn, policy, starts, horizon=static.branch_horizon,
                                               termination_fn=static.termination_fn,
                                               max_abs_state=inp.max_abs_state, max_abs_reward=inp.reward_clip,
                                               state_bounds=(inp.state_low, inp.state_high))
                flat = ro.flatten()
                pen = _clipped_penalty(flat.rewards, penalty_fn(flat.obs, flat.actions), inp.coef, inp.reward_clip)
                trans = {"observations": flat.obs, "actions": flat.actions, "rewards": pen,
                         "next_observations": flat.next_obs, "dones": flat.terminals.astype(jnp.float32)}
                buffer, ptr, size = _insert(buffer, ptr, size, trans, flat.valid)
                v = flat.valid
                st = {"transitions": jnp.sum(v.astype(jnp.float32)), "reward_sum": jnp.sum(jnp.where(v, pen, 0.0)),
                      "raw_reward_sum": jnp.sum(jnp.where(v, flat.rewards, 0.0)),
                      "terminated": jnp.sum(flat.terminals.astype(jnp.float32)),
                      "diverged": jnp.sum(flat.diverged.astype(jnp.float32))}
                return buffer, ptr, size, st

            def no_rollout(args):
                buffer, ptr, size, _ = args
                return buffer, ptr, size, {k: zero for k in ("transitions", "reward_sum", "raw_reward_sum",
                                                             "terminated", "diverged")}

            buffer, ptr, size, st = jax.lax.cond(carry.it % static.branch_every == 0, rollout, no_rollout,
                                                 (carry.buffer, carry.ptr, carry.size, k_roll))
            stats = dict(st, halted=zero, episodes=zero, episode_return_sum=zero, episode_penalized_sum=zero,
                         episode_length_sum=zero)
            env = dict(env_obs=carry.env_obs, env_t=carry.env_t, env_return=carry.env_return,
                       env_penalized=carry.env_penalized)

        def do_updates(args):
            sac, k = args

            def one(s, kk):
                k_s, k_u = jax.random.split(kk)
                return update(s, sample(k_s, inp.data, buffer, size), k_u)

            sac, m = jax.lax.scan(one, sac, jax.random.split(k, static.updates_per_iteration))
            return sac, {name: jnp.mean(m[name]) for name in _metric_names(static)}

        def skip_updates(args):
            return args[0], _zero_metrics(static)

        can = carry.it >= static.learning_starts
        sac, metrics = jax.lax.cond(can, do_updates, skip_updates, (carry.sac, k_upd))
        stats.update(metrics)
        stats["updated"] = can.astype(jnp.float32)
        new = MStepCarry(sac=sac, buffer=buffer, ptr=ptr, size=size, it=carry.it + 1, key=key, **env)
        return new, stats

    @jax.jit
    def run(carry, inp):
        return jax.lax.scan(lambda c, _: iteration(c, inp), carry, None, length=length)

    return run


def reset_rows(static: _Static, inp: MStepInputs) -> jax.Array:
    """(R, S) the rows training model episodes (re)start from: the offline states with
    ``static.offline_starts``, else ``inp.init_obs``."""
    return inp.data["observations"] if static.offline_starts else inp.init_obs


def init_mstep_carry(key, sac_state: SACState, spec: SACSpec, init_obs, config: OptimizationConfig) -> MStepCarry:
    """Fresh buffer and model episodes (started from init_obs rows) around ``sac_state``."""
    k_env, k_loop = jax.random.split(key)
    cap, s, a = int(config.buffer_size), spec.obs_dim, spec.action_dim
    buffer = {"observations": jnp.zeros((cap, s), jnp.float32), "actions": jnp.zeros((cap, a), jnp.float32),
              "rewards": jnp.zeros((cap,), jnp.float32), "next_observations": jnp.zeros((cap, s), jnp.float32),
              "dones": jnp.zeros((cap,), jnp.float32)}
    p = int(config.num_envs)
    env_obs = uniform_start_sampler(jnp.asarray(init_obs, jnp.float32))(k_env, p)
    return MStepCarry(sac=sac_state, buffer=buffer, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32),
                      env_obs=env_obs, env_t=jnp.zeros((p,), jnp.int32), env_return=jnp.zeros((p,), jnp.float32),
                      env_penalized=jnp.zeros((p,), jnp.float32), it=jnp.zeros((), jnp.int32), key=k_loop)


def _static_for(spec: SACSpec, config: OptimizationConfig, termination_fn, uniform_warmup: bool = False,
                reward_fn=None) -> _Static:
    batch = int(spec.config.batch_size)
    n_real = int(round(config.resolved_real_ratio * batch))
    return _Static(spec=spec, mode=config.rollout_mode, num_envs=int(config.num_envs),
                   max_episode_steps=int(config.max_episode_steps), branch_horizon=int(config.branch_horizon),
                   branch_batch_size=int(config.branch_batch_size), branch_every=int(config.branch_every),
                   learning_starts=int(config.learning_starts), updates_per_iteration=int(config.updates_per_iteration),
                   n_real=n_real, n_model=batch - n_real, termination_fn=termination_fn,
                   uniform_warmup=bool(uniform_warmup), reward_fn=reward_fn,
                   halt=config.halt_factor is not None or config.halt_disagreement_quantile is not None,
                   halt_disagreement=config.halt_disagreement_quantile is not None,
                   offline_starts=config.model_episode_starts == "offline", bc_weight=float(config.bc_weight),
                   cql_weight=float(config.cql_weight))


def start_states_for(task: Optional[str], data, config: OptimizationConfig, init_obs=None):
    """``init_obs`` if given, else the model episodes' start states of ``config.start_states``
    (:func:`~wme.algorithms.optimization.tasks.start_observations`; "task" needs ``task``)."""
    if init_obs is not None:
        return init_obs
    from wme.algorithms.optimization.tasks import start_observations

    return start_observations(task, data, config.start_states)


def mstep_inputs(model: EnsembleModel, error_model: ErrorModel, coef: float, data, config: OptimizationConfig, *,
                 reward_clip: float, init_obs=None) -> MStepInputs:
    """The arrays the jitted M-step reads (:class:`MStepInputs`). The offline rows' rewards: with
    ``config.penalise_offline_rows`` (the authors' code) clip(r_n - coef (nll_n - h_min), +-reward_clip)
    (:func:`~wme.algorithms.optimization.penalty.offline_rewards`), nll_n the per-sample NLL of ``model``
    (``wme.models.error_model.dataset_nll``, batched and jitted: once per M-step) and h_min the error
    model's (= min_n nll_n when c_hat was fitted on this model's NLLs), i.e. the model rows' coef, h_min
    and clip with the exact nll in place of c_hat; else the recorded r_n. ``init_obs`` (M, S): the model
    episodes' start states (None: the dataset's episode starts)."""
    rewards = np.asarray(data.rewards, np.float32)
    if config.penalise_offline_rows:
        nll = werr.dataset_nll(model, data)
        rewards = offline_rewards(rewards, nll, coef=coef, h_min=float(error_model.h_min), reward_clip=reward_clip)
    d = {"observations": jnp.asarray(data.observations), "actions": jnp.asarray(data.actions),
         "rewards": jnp.asarray(rewards), "next_observations": jnp.asarray(data.next_observations),
         "dones": jnp.asarray(data.terminals.astype(np.float32))}
    low, high = data_state_bounds(data, config)
    hlow, hhigh = wrollout.divergence_bounds(data.observations, config.halt_factor,
                                             next_observations=data.next_observations)
    halt_reward = float(np.min(data.rewards)) if config.halt_reward is None else float(config.halt_reward)
    threshold = np.inf
    if config.halt_disagreement_quantile is not None:
        threshold = float(np.quantile(wmodels.dataset_disagreement(model, data.observations, data.actions),
                                      config.halt_disagreement_quantile))
    return MStepInputs(model=model, error_model=error_model, coef=jnp.float32(coef),
                       reward_clip=jnp.float32(reward_clip), max_abs_state=jnp.float32(config.max_abs_state),
                       state_low=low, state_high=high, halt_low=jnp.asarray(hlow), halt_high=jnp.asarray(hhigh),
                       halt_reward=jnp.float32(halt_reward), halt_disagreement=jnp.float32(threshold), data=d,
                       init_obs=jnp.asarray(data.initial_observations if init_obs is None else init_obs, jnp.float32))


@dataclasses.dataclass
class MStepResult:
    """Output of :func:`m_step`: final SAC state, the evaluation curve (one dict per evaluation point
    with step, real_return, real_return_std, real_normalized, simulated_return (predicted reward r_hat),
    simulated_penalized_return (r_tilde, the same episodes), their stds, simulated_diverged_fraction,
    episode_diverged_fraction, chunk statistics)."""

    sac_state: SACState
    curve: list
    seconds: float


def m_step(key, sac_state: SACState, spec: SACSpec, model: EnsembleModel, error_model: ErrorModel, coef: float,
           data, task: Optional[str], config: OptimizationConfig, *, termination_fn=None, reward_clip: float,
           eval_seed: int = 0, on_eval: Optional[Callable[[dict], None]] = None, progress: bool = False,
           desc: str = "M-step", resume_from: Optional[tuple] = None,
           on_chunk: Optional[Callable[[MStepCarry, list], None]] = None,
           uniform_warmup: Optional[bool] = None, reward_fn=None, init_obs=None) -> MStepResult:
    """M-step of Algorithm 3 (method.md [M12]): ``config.mstep_steps`` iterations of model rollouts + SAC
    updates with r_tilde = clip(r_hat - coef (c_hat - h_min), +-reward_clip), run as jitted lax.scan
    chunks of ``eval_interval`` iterations. After each chunk the deterministic policy is evaluated
    in the real task (``task``; None skips it) and in the model; ``on_eval(point)`` is called with
    each evaluation point. ``key`` is split into (loop key, evaluation key).

    Checkpoints: ``on_chunk(carry, curve)`` is called after each chunk and its evaluation (the
    driver publishes them); ``resume_from=(carry, curve)`` continues after such a checkpoint
    (the carry restored into the structure of :func:`init_mstep_carry`), which gives exactly the
    result of the uninterrupted M-step: the carry holds every random key, the evaluations' keys
    are ``fold_in(k_eval, n)`` with n = len(curve) and the real-task evaluations use ``eval_seed``.

    Actions: before ``config.learning_starts`` iterations, with ``uniform_warmup`` (None:
    ``config.uniform_warmup``; :func:`optimize` passes it for the M-steps that start from a fresh SAC
    state), uniform draws from the action box (:func:`_warmup_policy`), after it (or without) the
    stochastic SAC policy. SAC minibatches: :func:`mstep_inputs` (penalised offline rows). Model episodes
    start from rows of ``init_obs`` (M, S) (None: :func:`start_states_for` ``config.start_states``: the
    dataset's episode starts, or a sample of the task's start distribution).

    Simulated returns (the Fig. 2 curve): ``simulated_return`` sums r_hat, ``simulated_penalized_return``
    sums r_tilde = clip(r_hat - coef (c_hat - h_min), +-reward_clip) over the same episodes
    (:func:`~wme.algorithms.optimization.returns.simulated_evaluation`).

    Divergence: every model rollout uses :func:`data_state_bounds` of ``data`` (config.divergence_factor).
    Each evaluation point records ``simulated_diverged_fraction`` (of its sim_eval_episodes model
    episodes) and, in episodes mode, ``episode_diverged_fraction`` (diverged / ended training episodes
    of the chunk; None without ended episodes). Above 5 % over the whole M-step a RuntimeWarning is raised.
    """
    k_loop, k_eval = jax.random.split(key)
    warm = config.uniform_warmup if uniform_warmup is None else bool(uniform_warmup)
    static = _static_for(spec, config, termination_fn, uniform_warmup=warm, reward_fn=reward_fn)
    inp = mstep_inputs(model, error_model, coef, data, config, reward_clip=reward_clip,
                       init_obs=start_states_for(task, data, config, init_obs))
    carry = init_mstep_carry(k_loop, sac_state, spec, reset_rows(static, inp), config)
    init_obs, low, high = inp.init_obs, inp.state_low, inp.state_high
    total = int(config.mstep_steps)
    done, curve, n_eval = 0, [], 0
    if resume_from is not None:
        carry, curve = resume_from
        curve = list(curve)
        done, n_eval = (int(curve[-1]["step"]), len(curve)) if curve else (0, 0)
    t0 = time.perf_counter()
    bar = tqdm(total=total, initial=done, desc=desc, disable=not progress, leave=False)
    while done < total:
        length = min(int(config.eval_interval), total - done)
        tc = time.perf_counter()
        carry, ys = _chunk_fn(static, length)(carry, inp)
        fault_point("mstep_chunk")  # a kill here loses this chunk: the resume redoes it
        stats = _summarize_chunk(jax.device_get(ys))
        chunk_s = time.perf_counter() - tc
        done += length
        bar.update(length)
        te = time.perf_counter()
        point = evaluation_point(jax.random.fold_in(k_eval, n_eval), done, carry.sac.actor_params, spec, model,
                                 error_model, coef, init_obs, config, task=task, termination_fn=termination_fn,
                                 reward_clip=reward_clip, state_bounds=(low, high), eval_seed=eval_seed,
                                 reward_fn=reward_fn)
        point.update(stats, chunk_seconds=chunk_s, eval_seconds=time.perf_counter() - te,
                     iterations_per_second=length / max(chunk_s, 1e-9),
                     episode_diverged_fraction=stats["diverged"] / stats["episodes"] if stats["episodes"] else None)
        n_eval += 1
        curve.append(point)
        if on_eval is not None:
            on_eval(point)
        if on_chunk is not None:
            on_chunk(carry, curve)
        bar.set_postfix(real=f"{point['real_return'] or float('nan'):.1f}", sim=f"{point['simulated_return']:.1f}")
    bar.close()
    warn_diverged(curve, desc, config)
    return MStepResult(sac_state=carry.sac, curve=curve, seconds=time.perf_counter() - t0)
