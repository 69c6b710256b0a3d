"""Algorithm 3's driver: :func:`optimize` runs the EM loop of ``wme.algorithms.optimization``
(method.md [M12]) over a crash-safe, resumable run directory.

Run directory (``out_dir``)::

  config.json                       the resolved OptimizationConfig, dataset (name, size, sha256), task,
                                    seed / key, and ``run_id`` (a hash of all of these)
  metrics.jsonl                     one line per stage (model) and per M-step evaluation
  iter{i}/stage/                    the model stage of iteration i, published as one directory:
      model/  error_model/            theta_{i+1} and c_hat
      stage.json                      b_hat, h_min, losses, fit and weight diagnostics
      weights.npy  bhat_weights.npy   E-step weights, weights of b_hat (i >= 1)
      ratio.msgpack                   the density-ratio estimator the next E-step warm-starts from
      manifest.json                   run_id, iteration, every file's size and sha256
  iter{i}/mstep_resume/chunk_XXXXXXXX/  M-step checkpoint after each evaluation chunk: carry.msgpack
                                    (SAC state, model-rollout buffer, model episodes, keys), progress.json
                                    (the curve so far), manifest.json; the newest two are kept
  iter{i}/mstep/                    the finished M-step: policy/, sac_state.msgpack, mstep.json, manifest.json
  final_eval.json  policy/  fig2.png  summary.json (written last: marks the run finished)

Every directory is written under a temporary name and renamed into place
(``wme.rundir.publish_stage``), single files via a temporary file and ``os.replace``. On a
re-run with the same ``out_dir`` the published stages are validated against their manifests
(a bad file is named, with how to recover) and reused; an interrupted model stage is redone
from its start, an interrupted M-step continues from its newest valid chunk checkpoint. Every
random key is derived from the run's key, so a resumed run's summary.json equals an
uninterrupted run's except for the wall-clock fields (``*seconds``, ``iterations_per_second``).
A different configuration or dataset raises ValueError.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any, Optional

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wme import models as wmodels
from wme import ratio as wratio
from wme.agents.sac import SACSpec, init_state, make_policy, make_spec, save_policy
from wme.agents.sac.agent import state_from_bytes, state_to_bytes
from wme.algorithms import optimization as O
from wme.checked_io import read_json_file, restore_msgpack
from wme.jsonio import json_default, write_json_atomic
from wme.models import error_model as werr
from wme.models.ensemble import EnsembleModel
from wme.models.error_model import ErrorModel
from wme.rundir import (CorruptRunError, JsonlLog, publish_dir, publish_stage, remove_temporaries, step_dirs,
                        validate_stage)

KEEP_CHUNKS = 2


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


def plot_curves(curve: list, path: str, title: str = "") -> str:
    """Fig. 2: real and simulated return against M-step steps (one M-step's ``curve``) as a PNG
    (written to a temporary name, then renamed)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.5, 3.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    steps = [p["step"] for p in curve]
    sim = [p["simulated_return"] for p in curve]
    real = [np.nan if p.get("real_return") is None else p["real_return"] for p in curve]
    ax.plot(steps, real, "o-", color="tab:blue", label="real return")
    ax.plot(steps, sim, "s--", color="tab:orange", label="simulated return (model)")
    ax.set_xlabel("SAC steps in the M-step")
    ax.set_ylabel("undiscounted return")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------- inputs


def _resolve_data(data):
    from wme.data import Dataset, load

    if isinstance(data, Dataset):
        return data, str(data.metadata.get("name") or data.metadata.get("source") or "dataset")
    if isinstance(data, (str, os.PathLike)):
        ds = load(data)
        name = os.fspath(data)
        return ds, str(ds.metadata.get("name") or name)
    raise ValueError(f"data must be a wme.data.Dataset or a dataset name / path, got {type(data).__name__}")


def _resolve_task(task, data, name) -> str:
    from wme.eval.scores import task_of

    cand = task or data.metadata.get("task") or name
    try:
        return task_of(os.path.basename(str(cand)))
    except ValueError:
        raise ValueError(
            f"cannot tell the task of dataset {name!r}; pass task='hopper' / 'walker2d' / 'halfcheetah'") from None


def _action_bounds(task: str):
    import gymnasium as gym

    from wme.eval import GYM_IDS

    env = gym.make(GYM_IDS[task])
    try:
        return np.asarray(env.action_space.low), np.asarray(env.action_space.high)
    finally:
        env.close()


def _key_and_seed(key, seed):
    if isinstance(key, (int, np.integer)):
        return jax.random.PRNGKey(int(key)), int(key) if seed is None else int(seed)
    return key, seed


def dataset_sha256(data) -> str:
    """sha256 over the dataset's arrays (observations, actions, rewards, next_observations, terminals,
    timeouts): two datasets with the same name but other rows differ here."""
    h = hashlib.sha256()
    for a in (data.observations, data.actions, data.rewards, data.next_observations, data.terminals, data.timeouts):
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _as_json(obj):
    return json.loads(json.dumps(obj, default=json_default))


# ---------------------------------------------------------------------------------------------- run directory


class _RunDir:
    """The run directory of one :func:`optimize` call (``root`` None: nothing is written)."""

    def __init__(self, root: Optional[str], header: dict):
        self.root = None if root is None else Path(root)
        self.header = _as_json(header)
        self.run_id = hashlib.sha256(json.dumps(self.header, sort_keys=True).encode()).hexdigest()[:16]
        self.metrics = JsonlLog(None if root is None else os.path.join(root, "metrics.jsonl"), default=json_default)
        if self.root is not None:
            self._open()

    def _open(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        if (self.root / "iter0" / "stage.json").is_file():
            raise CorruptRunError(f"{self.root} was written by an older wme (iter0/stage.json, not a published "
                                  f"iter0/stage/ directory); it cannot be resumed. Use a new out_dir or delete it.")
        cfg_path = self.root / "config.json"
        if cfg_path.is_file():
            old = read_json_file(cfg_path, "the run's configuration")
            diff = [k for k in self.header if old.get(k) != self.header[k]]
            if "config" in diff:
                diff += [f"config.{k}" for k in self.header["config"]
                         if (old.get("config") or {}).get(k) != self.header["config"][k]]
            if diff:
                raise ValueError(f"{self.root} holds a run with other settings ({', '.join(diff)}); "
                                 "use a new out_dir or delete it")
        else:
            write_json_atomic(cfg_path, {**self.header, "run_id": self.run_id})

    def path(self, *parts) -> Optional[Path]:
        return None if self.root is None else self.root.joinpath(*parts)

    def _has_metric(self, stage: str, i: int) -> bool:
        return any(r.get("stage") == stage and r.get("iteration") == i for r in self.metrics.rows())

    # -------------------------------------------------------------- the model stage of iteration i
    def load_stage(self, i: int):
        """(stage dict, model, error model, ratio estimator or None) of a published stage, else None."""
        d = self.path(f"iter{i}", "stage")
        if d is None or not d.is_dir():
            return None
        validate_stage(d, recover=f"delete {d} to redo iteration {i} from its model stage", run=self.run_id,
                       iteration=i)
        stage = read_json_file(d / "stage.json", "a model-stage record")
        ratio = wratio.load_estimator(d / "ratio.msgpack") if (d / "ratio.msgpack").is_file() else None
        if not self._has_metric("model", i):  # killed after publishing, before logging
            self.metrics.add({"stage": "model", **stage})
        return stage, wmodels.load_model(str(d / "model")), werr.load_error_model(str(d / "error_model")), ratio

    def begin_stage(self, i: int) -> None:
        """A model stage is (re)done: everything downstream of it is stale and removed."""
        if self.root is None:
            return
        idir = self.root / f"iter{i}"
        remove_temporaries(idir)
        for p in [idir / "mstep", idir / "mstep_resume", self.root / "policy"]:
            shutil.rmtree(p, ignore_errors=True)
        for n, p in step_dirs(self.root, "iter"):
            if n > i:
                shutil.rmtree(p, ignore_errors=True)
        for name in ("final_eval.json", "summary.json", "fig2.png"):
            (self.root / name).unlink(missing_ok=True)
        self.metrics.drop(lambda r: int(r.get("iteration", -1)) > i or
                          (r.get("iteration") == i and r.get("stage") in ("model", "mstep")))

    def publish_stage(self, i: int, stage: dict, model, em, ratio, weights, bhat_weights) -> None:
        if self.root is None:
            return

        def write(tmp: Path):
            wmodels.save_model(model, str(tmp / "model"))
            werr.save_error_model(em, str(tmp / "error_model"))
            if weights is not None:
                np.save(tmp / "weights.npy", weights)
            if bhat_weights is not None:
                np.save(tmp / "bhat_weights.npy", bhat_weights)
            if ratio is not None:
                wratio.save_estimator(ratio, tmp / "ratio.msgpack")
            write_json_atomic(tmp / "stage.json", _as_json(stage))

        publish_stage(self.root / f"iter{i}" / "stage", write, run=self.run_id, iteration=i)
        self.metrics.add({"stage": "model", **stage})

    # -------------------------------------------------------------- the M-step of iteration i
    def load_mstep(self, i: int, spec: SACSpec):
        """(SAC state, curve) of a finished M-step, else None."""
        d = self.path(f"iter{i}", "mstep")
        if d is None or not d.is_dir():
            return None
        validate_stage(d, recover=f"delete {d} to redo iteration {i}'s M-step", run=self.run_id, iteration=i)
        mres = read_json_file(d / "mstep.json", "a finished M-step record")
        with open(d / "sac_state.msgpack", "rb") as f:
            return state_from_bytes(spec, f.read()), mres["curve"]

    def latest_chunk(self, i: int, template):
        """(carry, curve) of the newest valid M-step checkpoint of iteration i (older ones are tried
        when a newer one is bad, with a warning), or None. The metrics rows after it are dropped."""
        import warnings

        root = self.path(f"iter{i}", "mstep_resume")
        if root is None:
            return None
        remove_temporaries(root)
        problems = []
        for step, d in reversed(step_dirs(root, "chunk_")):
            try:
                validate_stage(d, run=self.run_id, iteration=i, step=step)
                prog = read_json_file(d / "progress.json", "an M-step checkpoint's progress")
                carry = restore_msgpack(d / "carry.msgpack", template, "an M-step checkpoint of this run")
            except (CorruptRunError, ValueError) as e:
                problems.append(str(e))
                continue
            for p in problems:
                warnings.warn(f"skipping a bad M-step checkpoint: {p}; resuming from step {step}", stacklevel=3)
            self.metrics.drop(lambda r: r.get("stage") == "mstep" and r.get("iteration") == i
                              and int(r.get("step", 0)) > step)
            return carry, prog["curve"]
        if problems:
            warnings.warn("no valid M-step checkpoint (" + "; ".join(problems) + f"); iteration {i}'s M-step "
                          "restarts from its beginning", stacklevel=3)
        self.metrics.drop(lambda r: r.get("stage") == "mstep" and r.get("iteration") == i)
        return None

    def save_chunk(self, i: int, carry, curve: list) -> None:
        if self.root is None:
            return
        root = self.root / f"iter{i}" / "mstep_resume"
        step = int(curve[-1]["step"])

        def write(tmp: Path):
            (tmp / "carry.msgpack").write_bytes(flax.serialization.to_bytes(jax.device_get(carry)))
            write_json_atomic(tmp / "progress.json", _as_json({"step": step, "curve": curve}))

        publish_stage(root / f"chunk_{step:08d}", write, run=self.run_id, iteration=i, step=step)
        for _, old in step_dirs(root, "chunk_")[:-KEEP_CHUNKS]:
            shutil.rmtree(old, ignore_errors=True)

    def publish_mstep(self, i: int, spec, sac_state, curve, seconds, meta: dict) -> None:
        if self.root is None:
            return

        def write(tmp: Path):
            save_policy(str(tmp / "policy"), spec, sac_state.actor_params, meta)
            (tmp / "sac_state.msgpack").write_bytes(state_to_bytes(sac_state))
            write_json_atomic(tmp / "mstep.json", _as_json({"iteration": i, "curve": curve, "seconds": seconds}))

        idir = self.root / f"iter{i}"
        publish_stage(idir / "mstep", write, run=self.run_id, iteration=i)
        shutil.rmtree(idir / "mstep_resume", ignore_errors=True)


# ---------------------------------------------------------------------------------------------- Algorithm 3


def optimize(key, data, task: Optional[str] = None, config: Optional[O.OptimizationConfig] = None,
             out_dir: Optional[str] = None, progress: bool = True, *, seed: Optional[int] = None) -> OptimizationResult:
    """Algorithm 3 (method.md [M12]): weighted-model-estimation policy optimisation on offline ``data``.

    Args:
      key: PRNG key, or an int seed (then ``PRNGKey(seed)`` and summary["seed"] = seed).
      data: a :class:`wme.data.Dataset` or a dataset name / path for :func:`wme.data.load`.
      task: hopper / walker2d / halfcheetah (None: from the dataset's metadata or name); the real
        evaluation env is ``wme.eval.GYM_IDS[task]``, the termination rule that task's.
      config: :class:`~wme.algorithms.optimization.OptimizationConfig` (default: the paper preset).
      out_dir: run directory (see the module docstring); re-running resumes. None: nothing written.
      seed: recorded in the summary when ``key`` is a key.
    Returns:
      :class:`OptimizationResult`; ``summary`` has dataset, task, alpha, seed, normalized_score
      (final real evaluation), return_mean, return_std, b_hat, h_min, curves (one per M-step:
      steps, real_return, simulated_return, real_normalized) and the per-iteration history.

    Randomness: ``key`` is split into num_iterations + 1 keys; iteration i splits its key into
    (model, weights, c_hat, SAC init, M-step) keys; the last key drives the final evaluation.
    Iteration 0 does not depend on alpha (ERM, unit weights), so runs that differ only in alpha share it.
    """
    cfg = config or O.optimization_preset("paper")
    key, seed = _key_and_seed(key, seed)
    data, name = _resolve_data(data)
    task = _resolve_task(task, data, name)
    from wme.envs.termination import get_termination_fn
    from wme.eval.scores import normalized_score

    termination_fn = get_termination_fn(task) if cfg.use_termination else None
    low, high = _action_bounds(task)
    if data.act_dim != low.shape[0]:
        raise ValueError(f"dataset has actions of dim {data.act_dim} but {task} has {low.shape[0]}")
    spec = make_spec(data.obs_dim, low, high, dataclasses.replace(cfg.sac, gamma=float(cfg.gamma)))
    max_abs_r = float(np.max(np.abs(data.rewards)))
    reward_clip = cfg.reward_clip_factor * max(max_abs_r, 1e-6)
    init_obs = data.initial_observations
    key_data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    header = {"config": cfg.to_dict(), "dataset": name, "task": task, "seed": seed,
              "key": np.asarray(key_data).tolist(), "dataset_size": data.size,
              "dataset_sha256": dataset_sha256(data)}
    run = _RunDir(out_dir, header)
    log = (lambda msg: tqdm.write(msg)) if progress else (lambda msg: None)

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
            t0 = time.perf_counter()
            stage = {"iteration": i}
            if i == 0:
                model, hist = wmodels.fit(k_model, data, cfg.model, progress=progress, desc="ERM fit")
                weights = None
                stage["fit"] = hist.to_dict()
            else:
                prev_nll = werr.dataset_nll(model, data)
                es = O.e_step(k_model, model, sac_state.actor_params, spec, data, init_obs, cfg,
                              termination_fn=termination_fn, reward_clip=reward_clip, ratio_init=ratio_est)
                ratio_est = es.ratio
                loss_before = werr.weighted_loss(prev_nll, es.weights)
                stage["b_hat_before_estep"] = werr.b_hat(cfg.bprime, loss_before, werr.h_hat_min(prev_nll))
                stage["weighted_loss_before_estep"] = loss_before
                stage["estep_weights"] = es.info
                stage["fit"] = es.history.to_dict()
                model = es.model
                weights = es.weights
            nll = werr.dataset_nll(model, data)
            h_min = werr.h_hat_min(nll)
            if i == 0:
                w_b = None
            elif cfg.recompute_weights:
                w_b, ratio_est, winfo = O.estimate_weights(k_w, model, sac_state.actor_params, spec, data, init_obs,
                                                           cfg, termination_fn=termination_fn,
                                                           reward_clip=reward_clip, ratio_init=ratio_est)
                stage["bhat_weights"] = winfo
            else:
                w_b = weights
            loss = werr.weighted_loss(nll, w_b)
            b = werr.b_hat(cfg.bprime, loss, h_min)
            em, einfo = werr.fit_error_model(k_c, data.inputs(), nll, cfg.error_model)
            b_used = b if cfg.penalty_coef is None else float(cfg.penalty_coef)
            stage.update(h_min=h_min, weighted_loss=loss, nll_mean=float(nll.mean()), b_hat=b, b_used=b_used,
                         penalty_coef=O.penalty_coefficient(b_used, cfg.gamma, cfg.penalty_one_minus_gamma),
                         reward_clip=reward_clip, error_model=einfo.to_dict(), seconds=time.perf_counter() - t0)
            stage = _as_json(stage)
            run.publish_stage(i, stage, model, em, ratio_est, weights, w_b)
            log(f"[iter {i}] model stage: h_min {h_min:.3f}  L_hat {loss:.3f}  b_hat {b:.4g}  "
                f"c_hat R^2 {einfo.r2:.3f}")
        # ---------------------------------------------------------------- M-step
        finished = run.load_mstep(i, spec)
        if finished is not None:
            sac_state, curve = finished
            log(f"[iter {i}] loaded finished M-step from {run.path(f'iter{i}', 'mstep')}")
        else:
            if sac_state is None or not cfg.warm_start_policy:
                sac_state = init_state(k_init, spec)
            template = O.init_mstep_carry(jax.random.PRNGKey(0), sac_state, spec, init_obs, cfg)
            resume = run.latest_chunk(i, template) if run.root is not None else None
            if resume is not None:
                log(f"[iter {i}] M-step resumes after step {resume[1][-1]['step']}")

            def on_eval(point, i=i):
                run.metrics.add(_as_json({"stage": "mstep", "iteration": i, **point}))

            mr = O.m_step(k_m, sac_state, spec, model, em, stage["penalty_coef"], data, task, cfg,
                          termination_fn=termination_fn, reward_clip=reward_clip, eval_seed=10_000 + (seed or 0),
                          on_eval=on_eval, progress=progress, desc=f"M-step {i + 1}/{cfg.num_iterations}",
                          resume_from=resume, on_chunk=lambda carry, curve, i=i: run.save_chunk(i, carry, curve))
            sac_state, curve = mr.sac_state, _as_json(mr.curve)
            run.publish_mstep(i, spec, sac_state, curve, mr.seconds, {"iteration": i, "dataset": name,
                                                                       "alpha": cfg.alpha})
            last = curve[-1]
            log(f"[iter {i}] M-step done: real {last['real_return']}  simulated {last['simulated_return']:.1f}")
        history.append(dict(stage))
        curves.append({"iteration": i, "steps": [p["step"] for p in curve],
                       "real_return": [p["real_return"] for p in curve],
                       "real_normalized": [p["real_normalized"] for p in curve],
                       "simulated_return": [p["simulated_return"] for p in curve]})

    # -------------------------------------------------------------------- final evaluation
    final_path = run.path("final_eval.json")
    if final_path is not None and final_path.is_file():
        final = read_json_file(final_path, "the final evaluation")
    else:
        final = O.real_returns(task, sac_state.actor_params, spec, cfg, cfg.final_eval_episodes,
                               20_000 + (seed or 0))
        if final_path is not None:
            write_json_atomic(final_path, _as_json(final))
    last_stage = history[-1]
    summary = {
        "dataset": name, "task": task, "alpha": float(cfg.alpha), "seed": seed, "bprime": float(cfg.bprime),
        "normalized_score": float(normalized_score(task, final["mean"])),
        "return_mean": float(final["mean"]), "return_std": float(final["std"]),
        "final_eval_episodes": int(cfg.final_eval_episodes),
        "last_curve_normalized": curves[-1]["real_normalized"][-1],
        "b_hat": float(last_stage["b_hat"]), "h_min": float(last_stage["h_min"]),
        "b_hat_per_iteration": [float(h["b_hat"]) for h in history],
        "h_min_per_iteration": [float(h["h_min"]) for h in history],
        "curves": curves, "history": history, "dataset_size": data.size,
        "seconds": time.perf_counter() - t_run,
    }
    if run.root is not None:
        meta = {"dataset": name, "alpha": cfg.alpha, "seed": seed, "normalized_score": summary["normalized_score"]}
        publish_dir(run.root / "policy", lambda tmp: save_policy(str(tmp), spec, sac_state.actor_params, meta))
        plot_curves(read_json_file(run.path(f"iter{cfg.num_iterations - 1}", "mstep", "mstep.json"),
                                   "a finished M-step record")["curve"], str(run.path("fig2.png")),
                    title=f"{name}, alpha={cfg.alpha}: M-step {cfg.num_iterations} (real vs simulated return)")
        write_json_atomic(run.path("summary.json"), _as_json(summary))
    return OptimizationResult(summary=summary, spec=spec, actor_params=sac_state.actor_params, model=model,
                              error_model=em, history=history, out_dir=out_dir)


__all__ = ["OptimizationResult", "dataset_sha256", "optimize", "plot_curves"]
