"""The ``wme bench peers`` grid: every (peer, dataset, seed) cell (:func:`~wme.bench.peers.cell.run_peer_cell`),
in turn or in a pool of spawned processes (one torch thread each), then the report.

Layout of ``out_dir``: ``grid.json`` (peers, datasets, seeds, preset, protocol),
``cells/<peer>/<dataset>/seed<s>/`` (resumable cell directories), ``report.md`` / ``report.json`` /
``report.png`` (:mod:`wme.bench.peers.report`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Optional, Sequence

from wme.bench.common import _write_json
from wme.bench.peers.algos import check_peers, import_peers
from wme.bench.peers.cell import dataset_key, run_peer_cell
from wme.bench.peers.protocol import EvalProtocol, wme_protocol
from wme.bench.peers.trainers import check_backend

log = logging.getLogger(__name__)

DEFAULT_DATASETS = ("hopper-medium", "walker2d-medium", "walker2d-medium-expert")
"""The datasets of the comparison."""


def peer_cell_dir(out_dir, algo: str, dataset: str, seed: int) -> Path:
    """``out_dir/cells/<peer>/<dataset>/seed<s>``."""
    return Path(out_dir) / "cells" / algo / dataset_key(dataset) / f"seed{int(seed)}"


def _cell_or_error(algo, ds, seed, out, protocol, preset, progress, backend="d3rlpy") -> dict:
    """run_peer_cell, a failure returned as {"error": ...} so the other cells still run."""
    try:
        return run_peer_cell(algo, ds, seed, out, protocol, preset, progress, backend)
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        return {"error": f"{type(e).__name__}: {e}"}


def _say(i, n, key, res, seconds):
    algo, ds, s = key
    status = (f"score {res['normalized_score']:.1f}, {res['updates_per_second']:.1f} updates/s"
              if "normalized_score" in res else f"FAILED ({res.get('error')})")
    log.info("[%d/%d] %s %s seed %d: %s (%.0f s)", i, n, algo, ds, s, status, seconds)


def run_cells(cells, protocol: EvalProtocol, preset: str, workers: int = 1, progress: bool = False,
              backend: str = "d3rlpy") -> dict:
    """``{(peer, dataset, seed): summary or {"error": ...}}`` of ``cells`` = [(peer, dataset, seed, dir)]."""
    results = {}
    if workers <= 1:
        for i, (algo, ds, s, out) in enumerate(cells):
            t0 = time.perf_counter()
            results[(algo, ds, s)] = _cell_or_error(algo, ds, s, str(out), protocol, preset, progress, backend)
            _say(i + 1, len(cells), (algo, ds, s), results[(algo, ds, s)], time.perf_counter() - t0)
        return results
    import concurrent.futures as cf
    import multiprocessing as mp

    t0 = time.perf_counter()
    with cf.ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn")) as pool:
        futs = {pool.submit(_cell_or_error, algo, ds, s, str(out), protocol, preset, False, backend): (algo, ds, s)
                for algo, ds, s, out in cells}
        for i, fut in enumerate(cf.as_completed(futs)):
            key = futs[fut]
            try:
                results[key] = fut.result()
            except Exception as e:  # a crashed worker is recorded, the other cells kept
                results[key] = {"error": f"{type(e).__name__}: {e}"}
            _say(i + 1, len(cells), key, results[key], time.perf_counter() - t0)
    return results


def finished_peer_cells(out_dir, algos, datasets, seeds) -> dict:
    """The summaries of the cells of ``out_dir`` that have finished (the others as {"error": "not finished"})."""
    from wme.bench.common import _read_json

    out = {}
    for algo in algos:
        for ds in datasets:
            for s in seeds:
                p = peer_cell_dir(out_dir, algo, ds, s) / "summary.json"
                out[(algo, ds, s)] = _read_json(p) if p.is_file() else {"error": "not finished"}
    return out


def run_peers_grid(algos: Sequence[str] = ("td3bc", "iql"), datasets: Sequence[str] = DEFAULT_DATASETS,
                   seeds: Sequence[int] = (1, 2, 3, 4, 5), preset: str = "cpu", out_dir: str = "runs/peers-cpu", *,
                   steps: Optional[int] = None, workers: int = 1, progress: bool = True,
                   wme_dirs: Sequence[str] = (), report_only: bool = False, backend: str = "d3rlpy") -> dict:
    """Train every peer on every dataset with every seed (resumable) and write the report beside the wme grids
    ``wme_dirs`` (``wme bench d4rl`` output directories or report.json files). ``steps``: updates per cell
    (None: the preset's
    num_iterations x mstep_steps, 240,000 for cpu); evaluated by :func:`~wme.bench.peers.protocol.wme_protocol`.
    ``report_only``: run nothing, report the cells finished so far. ``backend``: "d3rlpy" (d3rlpy's
    implementations) or "jax" (wme's of TD3+BC and IQL, :mod:`wme.bench.peers.trainers`). Returns the report
    dict. Everything is
    checked (peers known, d3rlpy installed, datasets found, wme directories readable) before any cell runs."""
    from wme.data.loaders import locate
    from wme.bench.peers.report import build_report, write_report
    from wme.bench.peers.wme_rows import read_wme_source

    algos = check_peers(algos)
    seeds = tuple(int(s) for s in seeds)
    datasets = tuple(datasets)
    if not seeds or not datasets:
        raise ValueError("give at least one dataset and one seed")
    if int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    protocol = wme_protocol(preset, steps)
    check_backend(backend, algos)
    if backend == "d3rlpy":
        try:
            import_peers()
        except ImportError as e:  # one line for the user, with the install command
            raise ValueError(str(e)) from None
    for ds in datasets:
        locate(ds)
    wme = [read_wme_source(d) for d in wme_dirs]
    out = Path(out_dir)
    if report_only:
        results = finished_peer_cells(out, algos, datasets, seeds)
    else:
        out.mkdir(parents=True, exist_ok=True)
        _write_json(out / "grid.json", {"algos": list(algos), "datasets": list(datasets), "seeds": list(seeds),
                                        "preset": preset, "protocol": dataclasses.asdict(protocol),
                                        "backend": backend})
        cells = [(a, ds, s, peer_cell_dir(out, a, ds, s)) for ds in datasets for a in algos for s in seeds]
        results = run_cells(cells, protocol, preset, workers, progress, backend)
    report = build_report(results, algos, datasets, seeds, preset, protocol, wme, backend)
    return write_report(out, report)


__all__ = ["DEFAULT_DATASETS", "dataset_key", "finished_peer_cells", "peer_cell_dir", "run_cells", "run_peers_grid"]
