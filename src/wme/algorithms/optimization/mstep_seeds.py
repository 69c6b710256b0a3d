"""Several seeds' M-steps as one compiled program: the chunk of :func:`~wme.algorithms.optimization.mstep.m_step`
(model rollouts + SAC updates in one ``lax.scan``) vmapped over a leading seed axis of its carry and inputs.

For small runs (the pendulum; smoke settings) one seed's M-step keeps the CPU's cores idle between tiny
matmuls; S seeds in one program do S times the arithmetic per step of the scan. Whether that is faster on a
given machine is what ``benchmarks/performance/mstep_seeds.py`` measures (a first probe on a busy 2-core CPU, 4 seeds x
2,000 iterations: 0.80x, i.e. slower; the M-step is already one scan without host round trips). Each seed
keeps its own keys, SAC state, buffer, model, c_hat and data, and its result equals its own :func:`m_step`
up to floating-point reordering: equal to 1e-5 after 120 iterations with a bf16
c_hat (tested; with a float32 c_hat they drift apart by up to 4e-3, an open case); over thousands of SAC updates
the reordering differences grow as any perturbation of SAC's training does (largest parameter difference
0.47 after 2,000 iterations in that probe). The only other difference: ``lax.cond`` on a per-seed predicate
becomes a select, so before ``learning_starts`` the SAC updates are computed and discarded. The evaluations after each chunk
(simulated and real returns) run per seed, as in :func:`m_step`. No chunk checkpoints: a batch is re-run
as a whole (the callers checkpoint finished M-steps).

Needs equal shapes across seeds: datasets of one size with the same number of episode starts, models and
error models of one configuration.
"""

from __future__ import annotations

import functools
import time
from typing import Optional, Sequence

import jax
import jax.numpy as jnp
from tqdm.auto import tqdm

from wme.agents.sac import SACSpec
from wme.algorithms.optimization.config import OptimizationConfig
from wme.algorithms.optimization.mstep import (
    MStepResult,
    _chunk_fn,
    _static_for,
    init_mstep_carry,
    mstep_inputs,
    reset_rows,
    start_states_for,
)
from wme.algorithms.optimization.mstep_curve import _summarize_chunk, evaluation_point, warn_diverged


def stack_trees(trees: Sequence):
    """One pytree whose leaves are the leaves of ``trees`` stacked on a new leading axis."""
    return jax.tree_util.tree_map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def tree_index(tree, i: int):
    """Seed ``i`` of a stacked pytree."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


@functools.lru_cache(maxsize=8)
def _batched_chunk_fn(static, length: int):
    return jax.jit(jax.vmap(_chunk_fn(static, length)))


def m_step_seeds(keys: Sequence, sac_states: Sequence, spec: SACSpec, models: Sequence, error_models: Sequence,
                 coefs: Sequence[float], datas: Sequence, task: Optional[str], config: OptimizationConfig, *,
                 reward_clips: Sequence[float], eval_seeds: Sequence[int], termination_fn=None,
                 uniform_warmup: Optional[bool] = None, reward_fn=None, progress: bool = False,
                 desc: str = "M-step") -> list[MStepResult]:
    """:func:`~wme.algorithms.optimization.mstep.m_step` for S seeds at once (every argument a sequence of S,
    but ``spec``, ``task``, ``config`` and the static functions): S :class:`MStepResult`, seed i's equal to
    ``m_step(keys[i], sac_states[i], spec, models[i], error_models[i], coefs[i], datas[i], task, config,
    reward_clip=reward_clips[i], eval_seed=eval_seeds[i], ...)`` up to floating-point reordering. ``seconds``
    of each result is the batch's wall time."""
    n = len(keys)
    lens = {len(x) for x in (sac_states, models, error_models, coefs, datas, reward_clips, eval_seeds)}
    if n < 1 or lens != {n}:
        raise ValueError(f"m_step_seeds needs one of each argument per seed; got lengths {sorted(lens | {n})}")
    shapes = {(d.size, d.initial_observations.shape[0]) for d in datas}
    if len(shapes) != 1:
        raise ValueError(f"the seeds' datasets must have one size and one number of episode starts, got {sorted(shapes)}")
    warm = config.uniform_warmup if uniform_warmup is None else bool(uniform_warmup)
    static = _static_for(spec, config, termination_fn, uniform_warmup=warm, reward_fn=reward_fn)
    split = [jax.random.split(k) for k in keys]  # (loop key, evaluation key), as m_step
    inps = [mstep_inputs(m, em, c, d, config, reward_clip=rc, init_obs=start_states_for(task, d, config))
            for m, em, c, d, rc in zip(models, error_models, coefs, datas, reward_clips)]
    carry = stack_trees([init_mstep_carry(kl, s, spec, reset_rows(static, pi), config)
                         for (kl, _), s, pi in zip(split, sac_states, inps)])
    inp = stack_trees(inps)
    total, done, n_eval = int(config.mstep_steps), 0, 0
    curves: list[list] = [[] for _ in range(n)]
    t0 = time.perf_counter()
    bar = tqdm(total=total, desc=f"{desc} ({n} seeds)", disable=not progress, leave=False)
    while done < total:
        length = min(int(config.eval_interval), total - done)
        tc = time.perf_counter()
        carry, ys = _batched_chunk_fn(static, length)(carry, inp)
        ys = jax.device_get(ys)
        chunk_s = time.perf_counter() - tc
        done += length
        bar.update(length)
        for i in range(n):
            te = time.perf_counter()
            stats = _summarize_chunk({k: v[i] for k, v in ys.items()})
            pi = inps[i]
            point = evaluation_point(jax.random.fold_in(split[i][1], n_eval), done,
                                     tree_index(carry.sac.actor_params, i), spec, models[i], error_models[i],
                                     coefs[i], pi.init_obs, config, task=task, termination_fn=termination_fn,
                                     reward_clip=reward_clips[i], state_bounds=(pi.state_low, pi.state_high),
                                     eval_seed=eval_seeds[i], reward_fn=reward_fn)
            point.update(stats, chunk_seconds=chunk_s, eval_seconds=time.perf_counter() - te,
                         iterations_per_second=n * length / max(chunk_s, 1e-9), batched_seeds=n,
                         episode_diverged_fraction=stats["diverged"] / stats["episodes"] if stats["episodes"] else None)
            curves[i].append(point)
        n_eval += 1
    bar.close()
    seconds = time.perf_counter() - t0
    for i in range(n):
        warn_diverged(curves[i], f"{desc} (seed {i} of the batch)", config)
    return [MStepResult(sac_state=tree_index(carry.sac, i), curve=curves[i], seconds=seconds) for i in range(n)]


__all__ = ["m_step_seeds", "stack_trees", "tree_index"]
