"""Algorithm 3 for several seeds (and alphas) at once, the M-steps of all seeds in one vmapped program
(:func:`~wme.algorithms.optimization.mstep_seeds.m_step_seeds`): for accelerators, where one seed's M-step
leaves most of the device idle, and for the GPU probe ``benchmarks/d4rl/gpu/table1_probe.py``.

Per seed s the randomness is :func:`~wme.algorithms.optimization.loop.optimize`'s for ``key = PRNGKey(s)``
(the same key splits, SAC initialisation, evaluation seeds 10,000 + s and 20,000 + s), so seed s's result
equals ``optimize(s, data, task, config with alpha)``'s up to the floating-point reordering of the vmapped
M-step (tested on the smoke preset). Iteration 0 (ERM fit, c_hat, first M-step) does not depend on alpha:
it is computed once per seed and shared by every alpha, as ``wme bench d4rl`` shares it between cells.
The model stages (ERM fit, E-step, c_hat) run seed after seed (:func:`~wme.algorithms.optimization.stage.
model_stage`); nothing is written to disk (no run directory, no resume): this is a measurement driver, and
:func:`optimize` remains the crash-safe way to run one seed.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional, Sequence

import jax
import numpy as np

from wme.agents.sac import init_state, make_spec
from wme.algorithms.optimization.restart import restart_sac_state
from wme.algorithms.optimization.config import OptimizationConfig
from wme.algorithms.optimization.mstep_seeds import m_step_seeds
from wme.algorithms.optimization.returns import real_returns
from wme.algorithms.optimization.run_directory import _as_json
from wme.algorithms.optimization.stage import model_stage
from wme.algorithms.optimization.tasks import (
    action_bounds,
    known_reward_fn,
    normalized_score,
    resolve_task,
    start_observations,
)


@dataclasses.dataclass
class _SeedState:
    model: object
    error_model: object
    ratio: object
    sac_state: object
    stages: list
    curves: list


def _curve_summary(i: int, curve: list) -> dict:
    return {"iteration": i, "steps": [p["step"] for p in curve],
            "real_return": [p.get("real_return") for p in curve],
            "real_normalized": [p.get("real_normalized") for p in curve],
            "simulated_return": [p["simulated_return"] for p in curve],
            "simulated_penalized_return": [p.get("simulated_penalized_return") for p in curve],
            "iterations_per_second": [p.get("iterations_per_second") for p in curve]}


def optimize_seeds(seeds: Sequence[int], data, config: OptimizationConfig, *, alphas: Optional[Sequence[float]] = None,
                   task: Optional[str] = None, progress: bool = False, log=print) -> dict:
    """Algorithm 3 on ``data`` (a :class:`wme.data.Dataset`) for every seed of ``seeds`` and every alpha of
    ``alphas`` (None: ``config.alpha`` alone).

    Returns ``{"alphas": {alpha_str: {"summaries": [per seed: seed, alpha, normalized_score, return_mean,
    return_std, discounted_return_mean, history (stage records), curves]}}, "timings": {...}}`` where the
    timings are wall seconds: ``iteration0_model_stages`` (all seeds), ``iteration0_mstep`` (the vmapped
    first M-step), per alpha ``model_stages`` and ``msteps`` (later iterations) and ``final_eval``.
    """
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("optimize_seeds needs at least one seed")
    alphas = [float(config.alpha)] if alphas is None else [float(a) for a in alphas]
    if not alphas:
        raise ValueError("optimize_seeds needs at least one alpha")
    name = str(data.metadata.get("name") or "dataset")
    task = resolve_task(task, data.metadata, name)
    from wme.envs.termination import get_termination_fn

    termination_fn = get_termination_fn(task) if config.use_termination else None
    reward_fn = None if config.model.learn_reward else known_reward_fn(task)
    low, high = action_bounds(task)
    spec = make_spec(data.obs_dim, low, high, dataclasses.replace(config.sac, gamma=float(config.gamma)))
    reward_clip = config.reward_clip_factor * max(float(np.max(np.abs(data.rewards))), 1e-6)
    init_obs = start_observations(task, data, config.start_states)
    iter_keys = {s: jax.random.split(jax.random.PRNGKey(s), config.num_iterations + 1) for s in seeds}
    timings: dict = {}

    def keys_of(s, i):  # optimize's (k_model, k_w, k_c, k_init, k_m) of seed s, iteration i
        return jax.random.split(iter_keys[s][i], 5)

    def stage_for(cfg, i, s, st: Optional[_SeedState]):
        return model_stage(i, tuple(keys_of(s, i)[:3]), data, cfg, spec, model=None if st is None else st.model,
                           error_model=None if st is None else st.error_model,
                           actor_params=None if st is None else st.sac_state.actor_params,
                           ratio_init=None if st is None else st.ratio, init_obs=init_obs,
                           termination_fn=termination_fn, reward_clip=reward_clip, reward_fn=reward_fn,
                           progress=progress)

    def msteps(cfg, i, states: list, fresh: bool):
        res = m_step_seeds([keys_of(s, i)[4] for s in seeds], [st.sac_state for st in states],
                           spec, [st.model for st in states], [st.error_model for st in states],
                           [st.stages[-1]["penalty_coef"] for st in states], [data] * len(seeds), task, cfg,
                           reward_clips=[reward_clip] * len(seeds), eval_seeds=[10_000 + s for s in seeds],
                           termination_fn=termination_fn, uniform_warmup=cfg.uniform_warmup and fresh,
                           reward_fn=reward_fn, progress=progress, desc=f"M-step {i + 1}/{cfg.num_iterations}")
        for st, r in zip(states, res):
            st.sac_state = r.sac_state
            st.curves.append(_curve_summary(i, _as_json(r.curve)))

    # ---- iteration 0: alpha-free, once per seed
    cfg0 = dataclasses.replace(config, alpha=alphas[0])
    t0 = time.perf_counter()
    base = []
    for s in seeds:
        r = stage_for(cfg0, 0, s, None)
        base.append(_SeedState(r.model, r.error_model, r.ratio, init_state(keys_of(s, 0)[3], spec), [_as_json(r.stage)], []))
        log(f"[seed {s}] iteration 0 model stage: {r.stage['seconds']:.1f} s")
    timings["iteration0_model_stages"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    msteps(cfg0, 0, base, fresh=True)
    timings["iteration0_mstep"] = time.perf_counter() - t0
    log(f"iteration 0 M-step ({len(seeds)} seeds vmapped): {timings['iteration0_mstep']:.1f} s")

    out: dict = {"alphas": {}, "timings": timings, "seeds": seeds, "task": task, "dataset": name}
    for alpha in alphas:
        cfg = dataclasses.replace(config, alpha=alpha)
        states = [dataclasses.replace(b, stages=list(b.stages), curves=list(b.curves)) for b in base]
        t_stage = t_m = 0.0
        for i in range(1, cfg.num_iterations):
            t0 = time.perf_counter()
            for s, st in zip(seeds, states):
                r = stage_for(cfg, i, s, st)
                st.model, st.error_model, st.ratio = r.model, r.error_model, r.ratio
                st.stages.append(_as_json(r.stage))
            t_stage += time.perf_counter() - t0
            if not cfg.warm_start_policy:
                for s, st in zip(seeds, states):
                    st.sac_state = init_state(keys_of(s, i)[3], spec)
            elif cfg.restart_mstep_state:
                for s, st in zip(seeds, states):
                    st.sac_state = restart_sac_state(st.sac_state, spec, keys_of(s, 0)[3])
            t0 = time.perf_counter()
            msteps(cfg, i, states, fresh=not cfg.warm_start_policy)
            t_m += time.perf_counter() - t0
        t0 = time.perf_counter()
        summaries = []
        for s, st in zip(seeds, states):
            final = real_returns(task, st.sac_state.actor_params, spec, cfg, cfg.final_eval_episodes, 20_000 + s)
            summaries.append({"seed": s, "alpha": alpha, "normalized_score": normalized_score(task, final["mean"]),
                              "return_mean": float(final["mean"]), "return_std": float(final["std"]),
                              "discounted_return_mean": float(final["discounted_mean"]),
                              "history": st.stages, "curves": st.curves})
        t_final = time.perf_counter() - t0
        out["alphas"][f"{alpha:g}"] = {"summaries": summaries,
                                       "timings": {"model_stages": t_stage, "msteps": t_m, "final_eval": t_final}}
        scores = [x["normalized_score"] if x["normalized_score"] is not None else x["return_mean"] for x in summaries]
        log(f"alpha {alpha:g}: final {np.mean(scores):.2f} +- {np.std(scores):.2f} over {len(seeds)} seeds "
            f"(model stages {t_stage:.1f} s, M-steps {t_m:.1f} s)")
    return out


__all__ = ["optimize_seeds"]
