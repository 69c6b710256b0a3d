"""Offline policy selection: rank candidate policies by their off-policy value estimate from logged data.

:func:`select_policy` estimates, for every candidate pi_k, eta^{pi_k} = E[sum_t gamma^t r_t] from the dataset
alone, with the estimators of :func:`wme.evaluate_policy`:

- ``"simplified"`` (default): Algorithm 2, the model re-fitted on the offline rows weighted by
  w_k^alpha, w_k = d^{pi_k}_theta / d^D (alpha 0.2 by default), started from one ERM model;
- ``"erm"``: the ERM model's Monte-Carlo estimate (alpha = 0);
- ``"fqe"``: Fitted Q-Evaluation (:mod:`wme.baselines.fqe`; the jax backend fits every candidate's Q in one
  compiled program with a shared initialisation and minibatch sequence; d3rlpy's, one fit per candidate).

and returns them ranked (rank 1 = highest estimate = the chosen policy) with their standard errors. The
settings (model size, Algorithm 2's budget, the rows used, FQE's budget) are those of the OPE benchmark's
presets (:func:`wme.bench.ope.ope_preset`: ``smoke`` or ``cpu``); every candidate uses the same seed
(common random numbers: the same subsample, ERM model and Monte-Carlo keys).

With ``out``, the work is cached and a re-run resumes: ``out/model/`` holds the ERM model (fitted once
per dataset, preset and seed; shared by every method and candidate, guarded by ``out/model/fit.json``),
``out/estimates/<method>/<candidate>.json`` each candidate's estimate (FQE's one fit of all candidates is
checkpointed after each tenth of its steps in ``out/estimates/fqe/fit-<id>.ckpt`` until they are kept), and
``out/ranking.json`` / ``out/ranking.md`` the ranking.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import time
from pathlib import Path
from typing import Optional

import jax

from wme.selection.candidates import Candidate, resolve_candidates

SELECT_METHODS = ("simplified", "erm", "fqe")
SELECT_PRESETS = ("smoke", "cpu")


@dataclasses.dataclass
class Selection:
    """What :func:`select_policy` returns: ``ranking`` (one dict per candidate, best first: name, source,
    rank, estimate, standard_error, ess, diverged_fraction, seconds, info), ``chosen`` (the rank-1 name),
    the settings, ``model_fit_seconds`` (0 when the model came from the cache or FQE was used) and
    ``seconds`` (this call's wall time)."""

    dataset: str
    method: str
    alpha: float
    preset: str
    seed: int
    rows: int
    ranking: list
    chosen: str
    model_fit_seconds: float
    seconds: float
    candidates: list = dataclasses.field(default_factory=list, repr=False)
    out: Optional[str] = None

    def policy(self):
        """The chosen candidate's policy ``(obs, key) -> action``."""
        return next(c.policy for c in self.candidates if c.name == self.chosen)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("dataset", "method", "alpha", "preset", "seed", "rows", "chosen",
                                               "model_fit_seconds", "seconds", "ranking")}


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "__", name)


def _file_sha(path: str) -> Optional[str]:
    p = Path(path) / "policy.msgpack" if Path(path).is_dir() else Path(path)
    if not p.is_file():
        return None
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _check(method: str, alpha: float, preset: str, seed) -> float:
    if method not in SELECT_METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(SELECT_METHODS)}")
    if preset not in SELECT_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {', '.join(SELECT_PRESETS)}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not (math.isfinite(alpha) and alpha >= 0):
        raise ValueError(f"alpha must be a finite number >= 0, got {alpha!r}")
    if method == "fqe":
        from wme.baselines.fqe import require_fqe
        from wme.bench.ope.config import ope_preset

        require_fqe(ope_preset(preset).fqe)  # the d3rlpy backend without its extra: the install line, before any work
    return 0.0 if method != "simplified" else float(alpha)


def _erm_model(sub, cfg, seed: int, fingerprint: dict, d: Optional[Path], progress: bool):
    """(ERM model, fit seconds): fitted with evaluate_policy's ERM key of ``seed``, or read from ``d`` (seconds 0;
    the fit's own duration is kept in ``d/fit_seconds.json``)."""
    from wme import models as wmodels
    from wme.bench.common import _clean, _read_json, _write_json

    if d is not None and (d / "fit.json").is_file():
        if _read_json(d / "fit.json") != json.loads(json.dumps(_clean(fingerprint))):
            raise ValueError(f"{d} holds a model of another dataset, preset or seed; use a new --out or delete it")
        return wmodels.load_model(str(d)), 0.0
    t0 = time.perf_counter()
    k_erm, _ = jax.random.split(jax.random.PRNGKey(seed))
    model, _ = wmodels.fit(k_erm, sub, cfg.model_config(), progress=progress, desc="ERM fit")
    secs = time.perf_counter() - t0
    if d is not None:
        wmodels.save_model(model, str(d))
        _write_json(d / "fit_seconds.json", {"seconds": secs})
        _write_json(d / "fit.json", fingerprint)
    return model, secs


def _estimate(sub, cand: Candidate, method: str, alpha: float, cfg, task, seed: int, erm_model) -> dict:
    from wme.api import evaluate_policy

    t0 = time.perf_counter()
    if method == "fqe":
        r = evaluate_policy(sub, cand.policy, "fqe", gamma=cfg.gamma, seed=seed, task=task, fqe_config=cfg.fqe)
        diag = {"ess": None, "diverged_fraction": None, "estimate_curve": r.diagnostics["estimate_curve"]}
    else:
        r = evaluate_policy(sub, cand.policy, method, alpha=alpha, seed=seed, erm_model=erm_model,
                            **cfg.evaluation_kwargs(task))
        diag = {"ess": r.diagnostics["ess"], "diverged_fraction": r.diagnostics["diverged_fraction"],
                "selected_iteration": r.diagnostics["selected_iteration"]}
    return {"estimate": r.estimate, "standard_error": r.standard_error, **diag, "seconds": time.perf_counter() - t0}


def _fqe_batch(sub, cands: list, cfg, task, seed: int, progress: bool, checkpoint=None) -> list:
    """The jax backend's FQE of every candidate in one fit (:func:`wme.baselines.fqe_jax.fqe_evaluate_batch`:
    shared initialisation and minibatches, resumed from ``checkpoint`` when given); ``seconds``: the fit's
    wall time / K."""
    from wme.baselines.fqe_jax import fqe_evaluate_batch
    from wme.api import MUJOCO_TASKS
    from wme.eval.scores import task_action_bounds

    res = fqe_evaluate_batch(sub, [c.policy for c in cands], gamma=cfg.gamma, seed=seed, config=cfg.fqe,
                             progress=progress, checkpoint=checkpoint,
                             action_bounds=task_action_bounds(task) if task in MUJOCO_TASKS else None)
    return [{"estimate": r.estimate, "standard_error": r.standard_error, "ess": None, "diverged_fraction": None,
             "estimate_curve": r.estimate_curve, "seconds": r.seconds} for r in res]


def _estimator_settings(method: str, cfg, task) -> str:
    """sha256 (16 hex digits) of the settings an estimate of ``method`` depends on: FQE's configuration (not its
    device or thread count), or the model-based estimate's keywords."""
    import hashlib

    from wme.bench.common import _clean

    if method == "fqe":
        d = {k: v for k, v in dataclasses.asdict(cfg.fqe).items() if k not in ("device", "torch_threads")}
    else:
        d = {k: (dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v)
             for k, v in cfg.evaluation_kwargs(task).items()}
    return hashlib.sha256(json.dumps(_clean(d), sort_keys=True, default=str).encode()).hexdigest()[:16]


def _publish(path: Optional[Path], rec: dict) -> None:
    from wme.bench.common import _write_json

    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_json(path, rec)


def select_policy(dataset, candidates, method: str = "simplified", *, alpha: float = 0.2, preset: str = "cpu",
                  seed: int = 0, out=None, task: Optional[str] = None, progress: bool = False,
                  model_dir=None) -> Selection:
    """Rank ``candidates`` by their value estimated from ``dataset`` and choose the best (module docstring).

    Args:
      dataset: a :class:`wme.data.Dataset`, a path (D4RL HDF5, Minari directory, .npz) or a cached name.
      candidates: policy directories, ``wme train`` run directories (their snapshots), directories of policy
        directories, d3rlpy saved models (``.d3``), callables ``(obs, key) -> action`` or ``{name: callable}``
        dicts, or a list of them (:func:`wme.selection.candidates.resolve_candidates`).
      method: "simplified" (Algorithm 2 with w^alpha), "erm" or "fqe". alpha: the weight power of
        "simplified" (>= 0; the others record 0).
      preset: "smoke" (seconds) or "cpu" (the OPE benchmark's CPU settings: 20,000 rows, 5 x 3 x 128 ensemble).
      seed: the subsample, model fit and Monte-Carlo keys (the same for every candidate).
      out: a directory for the cache and ranking.json / ranking.md (None: nothing written).
      task: "hopper" | "walker2d" | "halfcheetah" (default: from the dataset's metadata or name).
      model_dir: where the ERM model is cached (default ``out/model``; one directory can serve several
        selections on the same dataset, preset and seed: a model of other ones there is refused).
    Returns: :class:`Selection`. Raises ValueError for an unknown method or preset, no candidates, or a
    candidate whose observation or action shape does not match the data (named).
    """
    from wme.algorithms.optimization.run_directory import dataset_sha256
    from wme.api import _task_from
    from wme.bench.common import _read_json, _write_json
    from wme.bench.ope.cells import subsample_episodes
    from wme.bench.ope.config import ope_preset
    from wme.data import load

    t_start = time.perf_counter()
    alpha = _check(method, alpha, preset, seed)
    data = load(dataset)
    name = str(data.metadata.get("name") or (os.fspath(dataset) if isinstance(dataset, (str, os.PathLike))
                                              else "dataset"))
    task = _task_from(data, dataset, task)
    cands = resolve_candidates(candidates, data)
    cfg = ope_preset(preset)
    sub = subsample_episodes(data, cfg.max_transitions, seed)
    out = None if out is None else Path(out)
    fingerprint = {"dataset": name, "dataset_sha256": dataset_sha256(data), "rows": sub.size, "preset": preset,
                   "seed": seed, "model": dataclasses.asdict(cfg.model_config())}
    model_dir = Path(model_dir) if model_dir is not None else (None if out is None else out / "model")
    erm, fit_s = (None, 0.0) if method == "fqe" else _erm_model(sub, cfg, seed, fingerprint, model_dir, progress)
    tag = "fqe" if method == "fqe" else f"{method}_alpha{alpha:g}"
    from tqdm.auto import tqdm

    settings = _estimator_settings(method, cfg, task)  # in every cached estimate's key: other settings, other file
    paths, keys, recs = [], [], []
    for cand in cands:
        path = None if out is None else out / "estimates" / tag / f"{_safe(cand.name)}.json"
        key = {"candidate": cand.name, "source": cand.source, "policy_sha256": _file_sha(cand.source),
               "dataset_sha256": fingerprint["dataset_sha256"], "preset": preset, "seed": seed, "settings": settings}
        rec = _read_json(path) if path is not None and path.is_file() else None
        paths.append(path), keys.append(key)
        recs.append(None if rec is None or rec.get("key") != key or cand.source == "callable" else rec)
    todo = [j for j, r in enumerate(recs) if r is None]
    if method == "fqe" and cfg.fqe.backend == "jax" and todo:  # one compiled fit for all of them
        ckpt = None  # the fit's parts so far, named by the candidates it fits: a killed selection resumes it
        if out is not None:
            ident = hashlib.sha256(json.dumps([keys[j] for j in todo], sort_keys=True).encode()).hexdigest()[:16]
            ckpt = out / "estimates" / tag / f"fit-{ident}.ckpt"
            ckpt.parent.mkdir(parents=True, exist_ok=True)
        for j, est in zip(todo, _fqe_batch(sub, [cands[j] for j in todo], cfg, task, seed, progress, ckpt)):
            recs[j] = {"key": keys[j], **est}
            _publish(paths[j], recs[j])
        if ckpt is not None:
            ckpt.unlink(missing_ok=True)
        todo = []
    for j in tqdm(todo, desc=f"select ({tag})", disable=not progress, leave=False):
        recs[j] = {"key": keys[j], **_estimate(sub, cands[j], method, alpha, cfg, task, seed, erm)}
        _publish(paths[j], recs[j])
    rows = [{"name": c.name, "source": c.source, **{k: v for k, v in r.items() if k != "key"}, "info": c.info}
            for c, r in zip(cands, recs)]
    order = sorted(range(len(rows)), key=lambda j: (-(rows[j]["estimate"] if rows[j]["estimate"] is not None
                                                      and math.isfinite(rows[j]["estimate"]) else -math.inf), j))
    ranking = []
    for r, j in enumerate(order, start=1):
        ranking.append({**rows[j], "rank": r})
    sel = Selection(dataset=name, method=method, alpha=alpha, preset=preset, seed=seed, rows=sub.size,
                    ranking=ranking, chosen=ranking[0]["name"], model_fit_seconds=fit_s,
                    seconds=time.perf_counter() - t_start, candidates=cands, out=None if out is None else os.fspath(out))
    if out is not None:
        _write_json(out / "ranking.json", sel.to_dict())
        (out / "ranking.md").write_text(ranking_markdown(sel))
    return sel


def _fmt(v, spec=".4g") -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def ranking_markdown(sel: Selection) -> str:
    """ranking.md: the settings and one row per candidate, best first."""
    how = {"simplified": f"weighted model (Algorithm 2), alpha {sel.alpha:g}", "erm": "ERM model",
           "fqe": "FQE"}[sel.method]
    lines = [f"# Policy selection on {sel.dataset}", "",
             f"Estimator: {how}; preset {sel.preset}, seed {sel.seed}, {sel.rows} rows. "
             f"Chosen: **{sel.chosen}**.", "",
             "| rank | candidate | estimate | standard error | ESS | diverged | recorded real score |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    for r in sel.ranking:
        lines.append(f"| {r['rank']} | {r['name']} | {_fmt(r['estimate'])} | {_fmt(r['standard_error'])} | "
                     f"{_fmt(r.get('ess'), '.3f')} | {_fmt(r.get('diverged_fraction'), '.3f')} | "
                     f"{_fmt(r['info'].get('real_normalized'), '.1f')} |")
    lines += ["", "The recorded real score (a snapshot's real evaluation during training, where the run had one) "
              "is shown for reference; the ranking does not use it.", ""]
    return "\n".join(lines)


__all__ = ["SELECT_METHODS", "SELECT_PRESETS", "Selection", "ranking_markdown", "select_policy"]
