"""One cell of ``wme bench peers``: a peer (d3rlpy's implementation or wme's JAX one of the same algorithm,
:mod:`wme.bench.peers.trainers`) trained on a wme dataset, evaluated as ``wme train`` is, crash-safe and
resumable.

Cell directory::

  cell.json      what identifies the cell: peer and settings, dataset (name, size, sha256), seed, protocol,
                 backend and library versions; a re-run with another identity is refused (ValueError)
  state.pt       after every evaluation (state.pkl with the jax backend): the networks, optimisers and
                 schedules, the update count, the random states and the curve so far, written to a
                 temporary file and renamed, so a killed run resumes from its last evaluation and continues
                 exactly as an uninterrupted one (same minibatches, same noise)
  summary.json   written last: the final score, the curve, timings (marks the cell finished; a finished
                 cell is read back, never recomputed)

Training is the peer's update step on minibatches of ``batch_size`` rows drawn uniformly with replacement
from the dataset's N transitions, the distribution d3rlpy's replay buffer samples from (d3rlpy: indices from
numpy's global generator seeded by ``d3rlpy.seed(seed)``, one ``algo.update`` per minibatch; jax: indices
from ``jax.random``, the updates between two evaluations in one compiled scan). The transitions are wme's
rows as they are (s, a, r, s', terminal): a terminal row does
not bootstrap, a time-out row does. torch runs on one thread; JAX on what the process is given.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Optional

import numpy as np

from wme.bench.common import _clean, _read_json, _write_json, machine_info
from wme.bench.peers.algos import PEER_SETTINGS
from wme.bench.peers.protocol import EvalProtocol, evaluate_actions


def dataset_key(dataset: str) -> str:
    """The name a dataset's cells are filed under (its file name without the extension)."""
    return os.path.basename(str(dataset).rstrip("/")).rsplit(".", 1)[0] if str(dataset).endswith(
        (".hdf5", ".h5", ".npz")) else os.path.basename(str(dataset).rstrip("/"))


def cell_identity(algo: str, data, name: str, task: str, seed: int, preset: str, protocol: EvalProtocol,
                  trainer_identity: dict) -> dict:
    """What decides whether two cells are the same run (cell.json); ``trainer_identity``: the trainer's part
    (:mod:`wme.bench.peers.trainers`: sampler and library versions, the backend when it is not d3rlpy)."""
    from wme.algorithms.optimization.run_directory import dataset_sha256

    return _clean({"algo": algo, "settings": PEER_SETTINGS[algo], "dataset": name, "task": task,
                   "dataset_size": data.size, "dataset_sha256": dataset_sha256(data), "seed": int(seed),
                   "preset": preset, "protocol": dataclasses.asdict(protocol), **trainer_identity})


def _point(step: int, ev: dict, seconds: float, updates: int, eval_seconds: float, cpu_seconds: float) -> dict:
    """One evaluation point; updates_per_second over the chunk's wall time, updates_per_cpu_second over its
    process CPU time (the rate on a core of its own, where other jobs share the cores)."""
    return {"step": int(step), "real_return": float(ev["mean"]), "real_normalized": ev["normalized_mean"],
            "returns": ev["returns"], "seed": ev["seed"], "episodes": ev["episodes"],
            "updates_per_second": updates / seconds if seconds > 0 else None,
            "updates_per_cpu_second": updates / cpu_seconds if cpu_seconds > 0 else None, "eval_seconds": eval_seconds}


def last_evals_mean(curve: list, protocol_or_start) -> Optional[float]:
    """Mean of the curve's D4RL-normalised evaluations after ``last_block_start`` updates (the last M-step's
    points in wme's protocol); None without any."""
    start = getattr(protocol_or_start, "last_block_start", protocol_or_start)
    vals = [p["real_normalized"] for p in curve if p["step"] > start and p["real_normalized"] is not None]
    return float(np.mean(vals)) if vals else None


def run_peer_cell(algo_name: str, dataset: str, seed: int, out, protocol: EvalProtocol, preset: str,
                  progress: bool = False, backend: str = "d3rlpy") -> dict:
    """Train peer ``algo_name`` on ``dataset`` (a name in the cache or a path) with seed ``seed`` for
    ``protocol.total_updates`` updates, evaluating at ``protocol.eval_steps``; returns the summary
    (summary.json). ``backend``: "d3rlpy" (d3rlpy's implementation) or "jax" (wme's, checked against it:
    :mod:`wme.bench.peers.trainers`). A finished cell is read back; an interrupted one resumes from its state
    file."""
    from wme.algorithms.optimization.tasks import resolve_task
    from wme.bench.peers import trainers
    from wme.data import load

    trainers.check_backend(backend, [algo_name])
    out = Path(out)
    data = load(dataset)
    name = str(data.metadata.get("name") or os.path.basename(str(dataset)))
    task = resolve_task(None, data.metadata, name)
    ident = cell_identity(algo_name, data, name, task, seed, preset, protocol, trainers.trainer_identity(backend))
    if (out / "cell.json").is_file():
        old = _read_json(out / "cell.json")
        if old != ident:
            diff = sorted(k for k in set(old) | set(ident) if old.get(k) != ident.get(k))
            raise ValueError(f"{out} holds a peer cell of another configuration or dataset (differs in {diff}); "
                             "use another --out")
        if (out / "summary.json").is_file():
            return _read_json(out / "summary.json")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "cell.json", ident)

    t_build = time.perf_counter()
    trainer = trainers.make_trainer(backend, algo_name, data, protocol.total_updates, seed)
    build_seconds = time.perf_counter() - t_build
    state_path = out / trainers.STATE_FILES[backend]
    for tmp in out.glob(f"{state_path.name}.*.tmp"):  # a state written but not published when the cell was killed
        tmp.unlink()
    step, curve = 0, []
    clock = {"train_seconds": 0.0, "train_cpu_seconds": 0.0, "eval_seconds": 0.0, "build_seconds": 0.0,
             "resumed_from": []}
    if state_path.is_file():
        st = trainer.load(state_path)
        step, curve, clock = int(st["step"]), list(st["curve"]), dict(st["clock"])
        clock["resumed_from"] = list(clock["resumed_from"]) + [step]
    clock["build_seconds"] += build_seconds

    seeds = protocol.seeds(seed)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=protocol.total_updates, initial=step, desc=f"{algo_name} {name} seed {seed}")
    # d3rlpy: the bar moves every 100 updates; jax: after each compiled chunk (below)
    tick = None if bar is None or backend == "jax" else (lambda k: bar.update(100) if k % 100 == 0 else None)
    for target in protocol.eval_steps:
        if target <= step:
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        trainer.train(target - step, tick)
        train, train_cpu = time.perf_counter() - t0, time.process_time() - c0
        if bar is not None:
            bar.update(target - bar.n)
        t0 = time.perf_counter()
        ev = evaluate_actions(task, trainer.act, protocol.eval_episodes, seeds["eval"], protocol.max_episode_steps)
        ev_s = time.perf_counter() - t0
        curve.append(_point(target, ev, train, target - step, ev_s, train_cpu))
        clock["train_seconds"] += train
        clock["train_cpu_seconds"] = clock.get("train_cpu_seconds", 0.0) + train_cpu
        clock["eval_seconds"] += ev_s
        step = target
        trainer.save(state_path, {"step": int(step), "curve": curve, "clock": clock})
    if bar is not None:
        bar.close()
    t0 = time.perf_counter()
    final = evaluate_actions(task, trainer.act, protocol.final_episodes, seeds["final"], protocol.max_episode_steps)
    clock["eval_seconds"] += time.perf_counter() - t0
    summary = {**ident, "normalized_score": final["normalized_mean"], "return_mean": final["mean"],
               "return_std": final["std"], "final_eval": final, "curve": curve,
               "last_evals_mean": last_evals_mean(curve, protocol),
               "updates": step, "train_seconds": clock["train_seconds"], "eval_seconds": clock["eval_seconds"],
               "build_seconds": clock["build_seconds"],
               "seconds": clock["train_seconds"] + clock["eval_seconds"] + clock["build_seconds"],
               "updates_per_second": step / clock["train_seconds"] if clock["train_seconds"] > 0 else None,
               "train_cpu_seconds": clock.get("train_cpu_seconds"),
               "updates_per_cpu_second": (step / clock["train_cpu_seconds"]
                                          if clock.get("train_cpu_seconds") else None),
               "resumed_from": clock["resumed_from"], "torch_threads": trainer.threads(),
               "machine": machine_info()}
    _write_json(out / "summary.json", summary)
    return _read_json(out / "summary.json")


__all__ = ["cell_identity", "dataset_key", "last_evals_mean", "run_peer_cell"]
