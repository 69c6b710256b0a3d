"""Algorithm 3's EM loop (method.md [M12]): :func:`optimize` alternates the model stage (ERM fit or
E-step, c_hat, b_hat) and the M-step for ``num_iterations`` iterations over the crash-safe run
directory of :mod:`wme.algorithms.optimization.run_directory`, then evaluates the final policy."""

from __future__ import annotations

import dataclasses
import functools
import logging
import os
import time
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np

from wme import __version__
from wme.agents.sac import SACSpec, init_state, make_policy, make_spec, save_policy
from wme.algorithms.optimization.config import OptimizationConfig, optimization_preset
from wme.algorithms.optimization.mstep import init_mstep_carry, m_step
from wme.algorithms.optimization.restart import restart_sac_state
from wme.algorithms.optimization.returns import plot_curves, real_returns
from wme.algorithms.optimization.run_directory import _as_json, _RunDir, dataset_sha256, metrics_step
from wme.algorithms.optimization.stage import model_stage
from wme.algorithms.optimization.tasks import (
    MUJOCO_TASKS,
    action_bounds,
    known_reward_fn,
    normalized_score,
    reference_returns,
    resolve_task,
    start_observations,
)
from wme.checked_io import read_json_file
from wme.jsonio import write_json_atomic
from wme.loggers import open_sinks
from wme.models.ensemble import EnsembleModel
from wme.models.error_model import ErrorModel
from wme.precision import resolved_precisions
from wme.rundir import fault_point, publish_dir


@dataclasses.dataclass
class OptimizationResult:
    """Output of :func:`optimize`: the summary dict (as summary.json), the final policy (spec and
    actor parameters), the last model theta and error model c_hat, and the per-iteration history."""

    summary: dict
    spec: SACSpec
    actor_params: Any
    model: EnsembleModel
    error_model: ErrorModel
    history: list
    out_dir: Optional[str] = None

    def policy(self, deterministic: bool = True):
        return make_policy(self.spec, self.actor_params, deterministic=deterministic)


# ---------------------------------------------------------------------------------------------- inputs

_log = logging.getLogger(__name__)


def _resolve_data(data):
    from wme.data import Dataset, load

    if isinstance(data, Dataset):
        return data, str(data.metadata.get("name") or data.metadata.get("source") or "dataset")
    if isinstance(data, (str, os.PathLike)):
        ds = load(data)
        name = os.fspath(data)
        return ds, str(ds.metadata.get("name") or name)
    raise ValueError(f"data must be a wme.data.Dataset or a dataset name / path, got {type(data).__name__}")


def _key_and_seed(key, seed):
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key)), int(key) if seed is None else int(seed)
    return key, seed


# ---------------------------------------------------------------------------------------------- Algorithm 3


def optimize(key, data, task: Optional[str] = None, config: Optional[OptimizationConfig] = None,
             out_dir: Optional[str] = None, progress: bool = True, *, seed: Optional[int] = None,
             logger: str = "none", iteration0_from: Optional[str] = None) -> OptimizationResult:
    """Algorithm 3 (method.md [M12]): weighted-model-estimation policy optimisation on offline ``data``.

    Args:
      key: PRNG key, or an int seed (then ``PRNGKey(seed)`` and summary["seed"] = seed).
      data: a :class:`wme.data.Dataset` or a dataset name / path for :func:`wme.data.load`.
      task: hopper / walker2d / halfcheetah / pendulum (None: from the dataset's metadata or name); the
        real evaluation env, action box and termination rule are the task's
        (:mod:`~wme.algorithms.optimization.tasks`). A model with ``learn_reward=False`` is refused except
        on the pendulum, whose known reward then replaces r_hat in every model rollout.
      config: :class:`~wme.algorithms.optimization.OptimizationConfig` (default: the paper preset).
      out_dir: run directory (see the module docstring); re-running resumes. None: nothing written.
      seed: recorded in the summary when ``key`` is a key.
      logger: "none" (default), "tensorboard" or "wandb": every metrics.jsonl row also goes there, with
        the same names (:mod:`wme.loggers`; TensorBoard files in ``out_dir/tensorboard/``), at step
        :func:`~wme.algorithms.optimization.run_directory.metrics_step`. Needs ``out_dir``; no part
        of the run id, so a run may be resumed with another logger.
      iteration0_from: the run directory of a run that differs from this one only in alpha: its finished
        iteration 0 (ERM stage and first M-step, which do not depend on alpha) is copied instead of
        recomputed (:meth:`~wme.algorithms.optimization.run_directory._RunDir.adopt_iteration0`; nothing
        is copied while it has none, and this run computes its own). Needs ``out_dir``. The summary's
        ``iteration0_from`` says where iteration 0 came from (None: computed here).
    Returns:
      :class:`OptimizationResult`; ``summary`` has dataset, task, alpha, seed, normalized_score
      (final real evaluation), return_mean, return_std, b_hat, h_min, the penalty's formula and size
      (penalty_formula, penalty_one_minus_gamma, penalise_offline_rows, penalty_coef and
      penalty_relative per iteration and of the last one: mean |r_tilde_n - r_n| over the offline
      rows / mean |r_n|), curves (one per M-step: steps, real_return, simulated_return,
      simulated_penalized_return, real_normalized) and the per-iteration history.

    Model stage of iteration i >= 1 with alpha = 0: the E-step is skipped (:func:`e_step`) and c_hat is
    kept, so theta, c_hat, h_min and b_hat are iteration 0's (no simulation, no ratio fit).

    Randomness: ``key`` is split into num_iterations + 1 keys; iteration i splits its key into
    (model, weights, c_hat, SAC init, M-step) keys; the last key drives the final evaluation.
    Iteration 0 does not depend on alpha (ERM, unit weights), so runs that differ only in alpha share it.
    """
    cfg = config or optimization_preset("paper")
    open_sinks(logger, out_dir).close()  # a bad logger name, a missing package or no out_dir: before any work
    key, seed = _key_and_seed(key, seed)
    data, name = _resolve_data(data)
    task = resolve_task(task, data.metadata, name)
    refs = reference_returns(data.metadata)
    from wme.envs.termination import get_termination_fn

    termination_fn = get_termination_fn(task) if cfg.use_termination else None
    reward_fn = None if cfg.model.learn_reward else known_reward_fn(task)
    if not cfg.model.learn_reward and reward_fn is None:
        raise ValueError(f"model.learn_reward=False needs a task with a known reward (pendulum); {task} has none")
    low, high = action_bounds(task)
    if data.act_dim != low.shape[0]:
        raise ValueError(f"dataset has actions of dim {data.act_dim} but {task} has {low.shape[0]}")
    spec = make_spec(data.obs_dim, low, high, dataclasses.replace(cfg.sac, gamma=float(cfg.gamma)))
    max_abs_r = float(np.max(np.abs(data.rewards)))
    reward_clip = cfg.reward_clip_factor * max(max_abs_r, 1e-6)
    init_obs = start_observations(task, data, cfg.start_states)
    key_data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    header = {"config": cfg.to_dict(), "dataset": name, "task": task, "seed": seed,
              "key": np.asarray(key_data).tolist(), "dataset_size": data.size,
              "dataset_sha256": dataset_sha256(data), "resolved_precision": resolved_precisions(cfg.to_dict())}
    sinks = open_sinks(logger, out_dir, config=_as_json(header),
                       run_name=None if out_dir is None else os.path.basename(os.path.abspath(out_dir)),
                       step_of=functools.partial(metrics_step, mstep_steps=cfg.mstep_steps))
    try:
        run = _RunDir(out_dir, header, sinks=sinks)
        log = _log.info  # the CLI shows these lines (above the progress bars); a Python caller configures logging
        if iteration0_from is not None:
            if out_dir is None:
                raise ValueError("iteration0_from needs out_dir (the shared iteration 0 is copied into it)")
            if run.adopt_iteration0(iteration0_from, spec):
                log(f"[iter 0] copied from {iteration0_from} (a run that differs only in alpha)")

        iter_keys = jax.random.split(key, cfg.num_iterations + 1)
        model: Optional[EnsembleModel] = None
        em: Optional[ErrorModel] = None
        sac_state = None
        ratio_est = None
        history, curves = [], []
        t_run = time.perf_counter()
        for i in range(cfg.num_iterations):
            k_model, k_w, k_c, k_init, k_m = jax.random.split(iter_keys[i], 5)
            # ---------------------------------------------------------------- model stage
            loaded = run.load_stage(i)
            if loaded is not None:
                stage, model, em, ratio_loaded = loaded
                ratio_est = ratio_loaded if ratio_loaded is not None else ratio_est
                log(f"[iter {i}] loaded model stage from {run.path(f'iter{i}', 'stage')}")
            else:
                run.begin_stage(i)
                res = model_stage(i, (k_model, k_w, k_c), data, cfg, spec, model=model, error_model=em,
                                  actor_params=None if sac_state is None else sac_state.actor_params,
                                  ratio_init=ratio_est, init_obs=init_obs, termination_fn=termination_fn,
                                  reward_clip=reward_clip, reward_fn=reward_fn, progress=progress)
                model, em, ratio_est = res.model, res.error_model, res.ratio
                stage = _as_json(res.stage)
                run.publish_stage(i, stage, model, em, ratio_est, res.weights, res.bhat_weights)
                r2 = stage["error_model"].get("r2")
                log(f"[iter {i}] model stage: h_min {stage['h_min']:.3f}  L_hat {stage['weighted_loss']:.3f}  "
                    f"b_hat {stage['b_hat']:.4g} ({cfg.penalty_formula})  penalty/|r| {stage['penalty_relative']:.3g}"
                    f"  c_hat R^2 {'kept' if r2 is None else f'{r2:.3f}'}")
            # ---------------------------------------------------------------- M-step
            finished = run.load_mstep(i, spec)
            if finished is not None:
                sac_state, curve = finished
                log(f"[iter {i}] loaded finished M-step from {run.path(f'iter{i}', 'mstep')}")
            else:
                run.computed_mstep(i)
                fresh = sac_state is None or not cfg.warm_start_policy
                if fresh:
                    sac_state = init_state(k_init, spec)
                elif cfg.restart_mstep_state:  # the authors' new process: only actor and critics carried
                    sac_state = restart_sac_state(sac_state, spec, jax.random.split(iter_keys[0], 5)[3])
                resume = run.latest_chunk(  # the template (a buffer of zeros) is built only if a checkpoint exists
                    i, lambda: init_mstep_carry(jax.random.PRNGKey(0), sac_state, spec, init_obs, cfg))
                snap_meta = {"dataset": name, "alpha": cfg.alpha, "seed": seed}
                if resume is not None:
                    log(f"[iter {i}] M-step resumes after step {resume[1][-1]['step']}")
                    run.ensure_snapshot(i, spec, resume[0].sac.actor_params, resume[1][-1], snap_meta)

                def on_eval(point, i=i):
                    run.metrics.add(_as_json({"stage": "mstep", "iteration": i, **point}))

                mr = m_step(k_m, sac_state, spec, model, em, stage["penalty_coef"], data, task, cfg,
                              termination_fn=termination_fn, reward_clip=reward_clip, eval_seed=10_000 + (seed or 0),
                              on_eval=on_eval, progress=progress, desc=f"M-step {i + 1}/{cfg.num_iterations}",
                              resume_from=resume,
                              on_chunk=lambda carry, curve, i=i: (run.save_chunk(i, carry, curve),
                                                                  run.save_snapshot(i, spec, carry, curve, snap_meta)),
                              uniform_warmup=cfg.uniform_warmup and fresh, reward_fn=reward_fn, init_obs=init_obs)
                sac_state, curve = mr.sac_state, _as_json(mr.curve)
                run.publish_mstep(i, spec, sac_state, curve, mr.seconds, {"iteration": i, "dataset": name,
                                                                           "alpha": cfg.alpha})
                last = curve[-1]
                log(f"[iter {i}] M-step done: real {last['real_return']}  simulated {last['simulated_return']:.1f}")
            history.append(dict(stage))
            curves.append({"iteration": i, "steps": [p["step"] for p in curve],
                           "real_return": [p["real_return"] for p in curve],
                           "real_normalized": [p["real_normalized"] if refs is None or p["real_return"] is None
                                               else normalized_score(task, p["real_return"], refs) for p in curve],
                           "simulated_return": [p["simulated_return"] for p in curve],
                           "simulated_penalized_return": [p.get("simulated_penalized_return") for p in curve]})

        # -------------------------------------------------------------------- final evaluation
        final_path = run.path("final_eval.json")
        if final_path is not None and final_path.is_file():
            final = read_json_file(final_path, "the final evaluation")
        else:
            final = real_returns(task, sac_state.actor_params, spec, cfg, cfg.final_eval_episodes,
                                   20_000 + (seed or 0))
            if final_path is not None:
                write_json_atomic(final_path, _as_json(final))
        last_stage = history[-1]
        summary = {
            "dataset": name, "task": task, "alpha": float(cfg.alpha), "seed": seed, "bprime": float(cfg.bprime),
            "normalized_score": normalized_score(task, final["mean"], refs),
            "normalization": ("D4RL" if task in MUJOCO_TASKS else None) if refs is None else
                             {"source": "the dataset's reference returns", "random": refs[0], "expert": refs[1]},
            "return_mean": float(final["mean"]), "return_std": float(final["std"]),
            "discounted_return_mean": float(final["discounted_mean"]),
            "final_eval_episodes": int(cfg.final_eval_episodes),
            "last_curve_normalized": curves[-1]["real_normalized"][-1],
            "b_hat": float(last_stage["b_hat"]), "h_min": float(last_stage["h_min"]),
            "b_hat_per_iteration": [float(h["b_hat"]) for h in history],
            "h_min_per_iteration": [float(h["h_min"]) for h in history],
            "penalty_formula": cfg.penalty_formula,
            "penalty_one_minus_gamma": cfg.resolved_penalty_one_minus_gamma,
            "penalise_offline_rows": bool(cfg.penalise_offline_rows),
            "penalty_coef": float(last_stage["penalty_coef"]),
            "penalty_coef_per_iteration": [float(h["penalty_coef"]) for h in history],
            "penalty_relative": float(last_stage["penalty_relative"]),
            "penalty_relative_per_iteration": [float(h["penalty_relative"]) for h in history],
            "curves": curves, "history": history, "dataset_size": data.size,
            "resolved_precision": header["resolved_precision"],
            "iteration0_from": run.iteration0_source(),
            "wme_version": __version__,
            "seconds": time.perf_counter() - t_run,
        }
        if run.root is not None:
            meta = {"dataset": name, "alpha": cfg.alpha, "seed": seed, "normalized_score": summary["normalized_score"]}
            publish_dir(run.root / "policy", lambda tmp: save_policy(str(tmp), spec, sac_state.actor_params, meta))
            plot_curves(read_json_file(run.path(f"iter{cfg.num_iterations - 1}", "mstep", "mstep.json"),
                                       "a finished M-step record")["curve"], str(run.path("fig2.png")),
                        title=f"{name}, alpha={cfg.alpha}: M-step {cfg.num_iterations} (real vs simulated return)")
            fault_point("train_summary")  # policy/ published, summary.json not yet: a re-run publishes it again
            write_json_atomic(run.path("summary.json"), _as_json(summary))
        run.metrics.sync_sinks()  # a finished run re-run with a logger: its rows, once
        return OptimizationResult(summary=summary, spec=spec, actor_params=sac_state.actor_params, model=model,
                                  error_model=em, history=history, out_dir=out_dir)
    finally:
        sinks.close()
