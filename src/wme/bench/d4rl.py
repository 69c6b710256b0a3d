"""The D4RL-style policy-optimisation benchmark (experiments.md [E2], paper Table 1 and Fig. 2).

:func:`run_d4rl_grid` runs Algorithm 3 (:func:`wme.algorithms.optimization.optimize`) for every
(dataset, alpha, seed) cell, locally one after another or as one Ray task per cell, and writes a
Table-1-style report (``report.md`` + ``report.json``): our D4RL-normalised score (mean +- std over
seeds of each cell's final real-environment evaluation) beside the paper's CQL, MOPO, alpha = 0 and
alpha = 0.2 columns.

Our numbers come from datasets built locally by the D4RL protocol (``wme data build``) in the
gymnasium MuJoCo v5 tasks; the paper's come from the original D4RL v2 files. They are reported side
by side, clearly labelled, not as a like-for-like comparison.

Layout of ``out_dir``: ``cells/<dataset>/alpha<a>/seed<s>/`` (an :func:`optimize` run directory,
resumable: a re-run skips finished stages and finished cells), ``grid.json`` (the grid and preset),
``report.md``, ``report.json``, ``report.png`` (:mod:`wme.bench.d4rl_report`,
:func:`wme.bench.d4rl_plot.plot_grid_scores`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from wme.bench.common import _read_json, _write_json, start_ray
from wme.bench.d4rl_report import (
    PAPER_COLUMNS,
    PAPER_TABLE1,
    PAPER_TABLE1_SOURCE,
    build_report,
    data_score,
    last_mstep_mean,
    paper_row,
    report_markdown,
    write_report,
)
from wme.bench.identity import cell_mismatch, current_dataset_sha256, grid_identity
from wme.loggers import check_kind

DEFAULT_DATASETS = tuple(PAPER_TABLE1)
"""The 12 datasets of Table 1."""

DEFAULT_ALPHAS = (0.0, 0.2)
"""The paper's alphas."""


def _alpha_tag(alpha: float) -> str:
    return f"alpha{float(alpha):g}"


def cell_dir(out_dir, dataset: str, alpha: float, seed: int) -> Path:
    """Run directory of one cell: ``out_dir/cells/<dataset>/alpha<a>/seed<s>``."""
    name = os.path.basename(str(dataset)).replace(os.sep, "_") or "dataset"
    return Path(out_dir) / "cells" / name / _alpha_tag(alpha) / f"seed{int(seed)}"


def _finished_iteration0(candidates, cfg=None) -> Optional[str]:
    """The first of ``candidates`` (run directories; one path or a sequence) whose iteration 0 is finished
    (``iter0/mstep`` published) and, with ``cfg`` (an OptimizationConfig), whose configuration equals ``cfg`` but
    for alpha; else None."""
    if candidates is None:
        return None
    for d in ([candidates] if isinstance(candidates, (str, os.PathLike)) else candidates):
        if (Path(d) / "iter0" / "mstep").is_dir() and (Path(d) / "config.json").is_file():
            if cfg is None or _same_but_alpha(Path(d) / "config.json", cfg):
                return str(d)
    return None


def _identity_config(run_config: dict, drop: tuple = ()) -> dict:
    """The configuration part of a run's identity (``run_identity``: what decides whether two runs are the same),
    without the fields in ``drop``."""
    from wme.algorithms.optimization.run_directory import run_identity

    return {k: v for k, v in (run_identity(run_config).get("config") or {}).items() if k not in drop}


def _same_but_alpha(cfg_path: Path, cfg) -> bool:
    return _identity_config(_read_json(cfg_path), ("alpha",)) == _identity_config({"config": cfg.to_dict()}, ("alpha",))


def share_candidates(out_dir, dataset: str, alpha: float, seed: int, alphas: Sequence[float]) -> tuple[str, ...]:
    """Where a cell may copy its alpha-independent iteration 0 from, in order: the cells of the same dataset and
    seed with the other ``alphas`` of this call, then any other alpha's cell of them already in ``out_dir``
    (from an earlier call with other alphas, e.g. a grid run in parts). Only a finished one whose configuration
    differs in alpha alone is used (:func:`run_cell`)."""
    own = cell_dir(out_dir, dataset, alpha, seed)
    listed = [cell_dir(out_dir, dataset, b, seed) for b in alphas if float(b) != float(alpha)]
    found = sorted(p for p in own.parent.parent.glob(f"alpha*/{own.name}") if p != own and p not in listed)
    return tuple(str(p) for p in listed + found)


def finished_cell(out, cfg, dataset_sha256: Optional[str] = None) -> Optional[dict]:
    """The summary of the cell directory ``out`` if it has finished with the configuration ``cfg`` (an
    OptimizationConfig) and, given ``dataset_sha256``, on that dataset (the full run identity,
    :func:`wme.bench.identity.cell_mismatch`), else None."""
    if cell_mismatch(out, cfg, dataset_sha256) is not None:
        return None
    return _read_json(Path(out) / "summary.json")


def run_cell(dataset: str, alpha: float, seed: int, preset: str, out: str, overrides: Optional[dict] = None,
             progress: bool = False, logger: str = "none", iteration0_from=None) -> dict:
    """One (dataset, alpha, seed) cell: :func:`optimize` with ``optimization_preset(preset, alpha=alpha,
    **overrides)`` and ``key = PRNGKey(seed)``; returns its summary (finished cells are read back, or,
    with a ``logger`` other than "none", resumed so that their metrics reach it). ``iteration0_from``: the
    cell(s) of the same dataset and seed with other alphas (one path or a sequence, tried in order,
    :func:`share_candidates`); the first whose iteration 0 (alpha-independent) is finished and whose configuration
    differs from this cell's in alpha alone has it copied instead of recomputed
    (``optimize(iteration0_from=...)``)."""
    from wme.algorithms.optimization import optimization_preset, optimize

    cfg = optimization_preset(preset, alpha=float(alpha), **(overrides or {}))
    done = finished_cell(out, cfg, current_dataset_sha256(dataset))
    if done is not None and logger == "none":
        return done
    res = optimize(int(seed), dataset, None, cfg, out_dir=str(out), progress=progress, logger=logger,
                   iteration0_from=_finished_iteration0(iteration0_from, cfg))
    return res.summary


def _cell_or_error(ds, a, s, preset, out, overrides, progress, logger="none", share=None) -> dict:
    """run_cell, with a failure returned as {"error": ...} so the other cells still run."""
    try:
        return run_cell(ds, a, s, preset, str(out), overrides, progress, logger, share)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        return {"error": f"{type(e).__name__}: {e}"}


def _report_cell(i, n, ds, a, s, res, seconds, clock="s"):
    status = f"score {res['normalized_score']:.1f}" if "normalized_score" in res else f"FAILED ({res.get('error')})"
    print(f"[{i}/{n}] {ds} alpha={a:g} seed={s}: {status} ({seconds:.0f} {clock})", flush=True)


def _run_local(cells, preset, overrides, progress, workers: int = 1, logger: str = "none"):
    """Cells in turn in this process (workers = 1) or in a pool of ``workers`` spawned processes."""
    results = {}
    if workers <= 1:
        for i, (ds, a, s, out, share) in enumerate(cells):
            t0 = time.perf_counter()
            results[(ds, a, s)] = _cell_or_error(ds, a, s, preset, out, overrides, progress, logger, share)
            if progress or "error" in results[(ds, a, s)]:  # a failure is always said
                _report_cell(i + 1, len(cells), ds, a, s, results[(ds, a, s)], time.perf_counter() - t0)
        return results
    import concurrent.futures as cf
    import multiprocessing as mp

    t0 = time.perf_counter()
    # spawn, not fork: a forked child of a process that has started JAX's thread pools can deadlock
    with cf.ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(_cell_or_error, ds, a, s, preset, str(out), overrides, False, logger, share): (ds, a, s)
                for ds, a, s, out, share in cells}
        for i, fut in enumerate(cf.as_completed(futs)):
            key = futs[fut]
            try:
                results[key] = fut.result()
            except Exception as e:  # a crashed worker process is recorded, the others kept
                results[key] = {"error": f"{type(e).__name__}: {e}"}
            if progress:
                _report_cell(i + 1, len(cells), *key, results[key], time.perf_counter() - t0, "s since the start")
    return results


def _run_ray(cells, preset, overrides, address, num_cpus, num_gpus, logger="none"):
    """One Ray task per cell (:func:`run_cell` with ``num_cpus`` / ``num_gpus``), WME_DATA_DIR and
    XDG_CACHE_HOME forwarded; a failed task is recorded as {"error": ...}."""
    ray = start_ray(address)
    env_vars = {k: os.environ[k] for k in ("WME_DATA_DIR", "XDG_CACHE_HOME") if k in os.environ}
    remote = ray.remote(num_cpus=num_cpus, num_gpus=num_gpus)(run_cell)
    if env_vars:
        remote = remote.options(runtime_env={"env_vars": env_vars})
    refs = {(ds, a, s): remote.remote(ds, a, s, preset, str(out), overrides, False, logger, share)
            for ds, a, s, out, share in cells}
    results = {}
    for k, ref in refs.items():
        try:
            results[k] = ray.get(ref)
        except Exception as e:  # a failed remote task is reported, the others kept
            results[k] = {"error": f"{type(e).__name__}: {e}"}
    return results


def _checked_grid(datasets, alphas, seeds, preset: str, backend: str, workers: int) -> tuple[tuple, tuple, tuple]:
    """(datasets, alphas (float), seeds (int)) of :func:`run_d4rl_grid`, refused (ValueError) before any cell
    starts when the backend, workers or preset is unknown, an axis is empty, a dataset is missing or an
    alpha is bad; ``seeds`` = N means seeds 1..N."""
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be local or ray, got {backend!r}")
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    from wme.algorithms.optimization import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    if isinstance(seeds, (int, np.integer)):
        if seeds < 1:
            raise ValueError(f"seeds must be >= 1, got {seeds}")
        seeds = tuple(range(1, int(seeds) + 1))
    seeds = tuple(int(s) for s in seeds)
    datasets, alphas = tuple(datasets), tuple(float(a) for a in alphas)
    if not datasets or not alphas or not seeds:
        raise ValueError("datasets, alphas and seeds must each be non-empty")
    from wme.data.loaders import locate
    from wme.policy_checks import check_alpha_gamma

    for ds in datasets:
        locate(ds)
    for a in alphas:
        check_alpha_gamma(a, 0.5)
    return datasets, alphas, seeds


def run_d4rl_grid(datasets: Sequence[str] = DEFAULT_DATASETS, alphas: Sequence[float] = DEFAULT_ALPHAS,
                  seeds: Union[int, Sequence[int]] = 5, preset: str = "cpu", out_dir: str = "runs/d4rl",
                  backend: str = "local", ray_address: Optional[str] = None, *, overrides: Optional[dict] = None,
                  progress: bool = True, ray_num_cpus: float = 1, ray_num_gpus: float = 0,
                  workers: int = 1, logger: str = "none", report_only: bool = False) -> dict:
    """Run Algorithm 3 on every (dataset, alpha, seed) and write the Table-1 report.

    Args:
      datasets: dataset names resolved by :func:`wme.data.load` (build them first with
        ``wme data build NAME``) or paths.
      alphas: E-step weight powers (paper: 0 and 0.2).
      seeds: a number N (seeds 1..N, as the authors' seeds 1-5) or explicit seeds.
      preset: :func:`wme.algorithms.optimization.optimization_preset` name; ``overrides`` replace
        OptimizationConfig fields of every cell.
      backend: "local" (cells in turn in this process, or in a pool of ``workers`` spawned
        processes) or "ray" (one remote task per cell with
        ``ray_num_cpus`` / ``ray_num_gpus``; ``ray.init(address=ray_address or $RAY_ADDRESS)``;
        WME_DATA_DIR is forwarded to the workers, which must see the same paths).
      logger: "none", "tensorboard" or "wandb": every cell's metrics also go there
        (:func:`wme.algorithms.optimization.optimize`; TensorBoard files in each cell's directory).
      report_only: run nothing: the report of the cells that have finished with this configuration (the
        others are listed as failed with the error "not finished"), e.g. of a grid still running in another
        process; grid.json is left as it is.
    Returns the report dict (also ``out_dir/report.json``; ``report.md`` and the per-seed figure ``report.png``
    beside it). A failing cell
    is recorded (its seeds listed under "failed") and the other cells still run.
    """
    datasets, alphas, seeds = _checked_grid(datasets, alphas, seeds, preset, backend, workers)
    check_kind(logger)
    out = Path(out_dir)
    if report_only:
        from wme.algorithms.optimization import optimization_preset

        results = {}
        for ds in datasets:
            sha = current_dataset_sha256(ds)
            for a in alphas:
                cfg = optimization_preset(preset, alpha=float(a), **(overrides or {}))
                for s in seeds:
                    d = cell_dir(out, ds, a, s)
                    why = cell_mismatch(d, cfg, sha)
                    results[(ds, a, s)] = _read_json(d / "summary.json") if why is None else {"error": why}
                    if why is not None and not why.startswith("not finished"):
                        logging.getLogger(__name__).warning("%s alpha=%g seed=%s left out: %s", ds, a, s, why)
        return write_report(out, build_report(results, datasets, alphas, seeds, preset,
                                              identity=grid_identity(preset, alphas[0], overrides)))
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "grid.json", {"datasets": list(datasets), "alphas": list(alphas), "seeds": list(seeds),
                                    "preset": preset, "backend": backend,
                                    "overrides": {k: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
                                                  for k, v in (overrides or {}).items()}})
    # iteration 0 does not depend on alpha: a cell copies it from another alpha's cell of its (dataset, seed)
    # that has finished it (the first alpha's first; in turn the first alpha's cell always has: it runs first;
    # in a pool or on Ray: when it is done first; a cell of any alpha from an earlier call counts too)
    cells = [(ds, a, s, cell_dir(out, ds, a, s), share_candidates(out, ds, a, s, alphas))
             for ds in datasets for a in alphas for s in seeds]
    if backend == "local":
        results = _run_local(cells, preset, overrides, progress, workers, logger)
    else:
        results = _run_ray(cells, preset, overrides, ray_address, ray_num_cpus, ray_num_gpus, logger)
    return write_report(out, build_report(results, datasets, alphas, seeds, preset,
                                          identity=grid_identity(preset, alphas[0], overrides)))


__all__ = [
    "DEFAULT_ALPHAS", "DEFAULT_DATASETS", "PAPER_COLUMNS", "PAPER_TABLE1", "PAPER_TABLE1_SOURCE", "build_report",
    "cell_dir", "data_score", "finished_cell", "last_mstep_mean", "paper_row", "report_markdown", "run_cell", "run_d4rl_grid",
    "share_candidates",
]
