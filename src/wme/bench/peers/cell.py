"""One cell of ``wme bench peers``: a d3rlpy peer trained on a wme dataset, evaluated as ``wme train`` is,
crash-safe and resumable.

Cell directory::

  cell.json      what identifies the cell: peer and settings, dataset (name, size, sha256), seed, protocol,
                 d3rlpy and torch versions; a re-run with another identity is refused (ValueError)
  state.pt       after every evaluation: the networks, optimisers and schedules (d3rlpy's ``save_model``),
                 the update count, the numpy / torch / Python random states and the curve so far, written
                 to a temporary file and renamed, so a killed run resumes from its last evaluation and
                 continues exactly as an uninterrupted one (same minibatches, same noise)
  summary.json   written last: the final score, the curve, timings (marks the cell finished; a finished
                 cell is read back, never recomputed)

Training is d3rlpy's update step (``algo.update``) on minibatches of ``batch_size`` rows drawn uniformly with
replacement from the dataset's N transitions (indices from numpy's global generator, seeded by
``d3rlpy.seed(seed)``), the distribution d3rlpy's replay buffer samples from, drawn as one array instead of
one row at a time. The transitions are wme's rows as they are (s, a, r, s', terminal): a terminal row does
not bootstrap, a time-out row does. torch runs on one thread.
"""

from __future__ import annotations

import dataclasses
import io
import os
import random
import time
from pathlib import Path
from typing import Optional

import numpy as np

from wme.bench.common import _clean, _read_json, _write_json, machine_info
from wme.bench.peers.algos import PEER_SETTINGS, import_peers, make_peer
from wme.bench.peers.protocol import EvalProtocol, evaluate_actions
from wme.rundir import fault_point


def dataset_key(dataset: str) -> str:
    """The name a dataset's cells are filed under (its file name without the extension)."""
    return os.path.basename(str(dataset).rstrip("/")).rsplit(".", 1)[0] if str(dataset).endswith(
        (".hdf5", ".h5", ".npz")) else os.path.basename(str(dataset).rstrip("/"))


class UniformSampler:
    """Minibatches of d3rlpy's ``TransitionMiniBatch`` from a wme Dataset: B row indices ~ U{0..N-1} (numpy's
    global generator), rewards and terminals as (B, 1) float32, intervals 1."""

    def __init__(self, data, batch_size: int):
        self.obs = np.asarray(data.observations, np.float32)
        self.act = np.asarray(data.actions, np.float32)
        self.rew = np.asarray(data.rewards, np.float32)[:, None]
        self.next_obs = np.asarray(data.next_observations, np.float32)
        self.term = np.asarray(data.terminals, np.float32)[:, None]
        self.batch_size = int(batch_size)

    def sample(self, d3rlpy):
        i = np.random.randint(self.obs.shape[0], size=self.batch_size)
        act = self.act[i]
        return d3rlpy.dataset.TransitionMiniBatch(
            observations=self.obs[i], actions=act, rewards=self.rew[i], next_observations=self.next_obs[i],
            next_actions=np.zeros_like(act), terminals=self.term[i],
            intervals=np.ones((self.batch_size, 1), np.float32), transitions=[])


def build_peer(name: str, data, total_updates: int):
    """The d3rlpy algorithm ``name`` (:func:`~wme.bench.peers.algos.make_peer`) with its scalers fitted on ``data``
    (d3rlpy's ``build_scalers_with_transition_picker`` on :func:`wme.baselines.fqe.to_mdp_dataset`, whose
    transitions are exactly the data's rows) and its networks created."""
    from d3rlpy.algos.utility import build_scalers_with_transition_picker

    from wme.baselines.fqe import to_mdp_dataset

    algo = make_peer(name, total_updates)
    build_scalers_with_transition_picker(algo, to_mdp_dataset(data))
    algo.create_impl((data.obs_dim,), data.act_dim)
    return algo


def cell_identity(algo: str, data, name: str, task: str, seed: int, preset: str, protocol: EvalProtocol) -> dict:
    """What decides whether two cells are the same run (cell.json)."""
    from wme.algorithms.optimization.run_directory import dataset_sha256

    d3rlpy, torch = import_peers()
    return _clean({"algo": algo, "settings": PEER_SETTINGS[algo], "dataset": name, "task": task,
                   "dataset_size": data.size, "dataset_sha256": dataset_sha256(data), "seed": int(seed),
                   "preset": preset, "protocol": dataclasses.asdict(protocol), "sampler": "uniform rows, numpy",
                   "d3rlpy": d3rlpy.__version__, "torch": torch.__version__.split("+")[0]})


def _save_state(path: Path, algo, step: int, curve: list, clock: dict) -> None:
    import torch

    buf = io.BytesIO()
    algo.impl.save_model(buf)
    state = {"step": int(step), "grad_step": int(algo.grad_step), "modules": buf.getvalue(),
             "np_rng": np.random.get_state(), "torch_rng": torch.get_rng_state(), "py_rng": random.getstate(),
             "curve": curve, "clock": clock}
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    torch.save(state, tmp)
    fault_point("peers-state")  # tests: a kill between writing the new state and publishing it
    os.replace(tmp, path)


def _load_state(path: Path, algo) -> dict:
    import torch

    state = torch.load(path, weights_only=False)  # the cell's own file (numpy random state inside)
    algo.impl.load_model(io.BytesIO(state["modules"]))
    algo.set_grad_step(int(state["grad_step"]))
    np.random.set_state(state["np_rng"])
    torch.set_rng_state(state["torch_rng"])
    random.setstate(state["py_rng"])
    return state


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
                  progress: bool = False) -> dict:
    """Train peer ``algo_name`` on ``dataset`` (a name in the cache or a path) with seed ``seed`` for
    ``protocol.total_updates`` updates, evaluating at ``protocol.eval_steps``; returns the summary
    (summary.json). A finished cell is read back; an interrupted one resumes from its state.pt."""
    from wme.algorithms.optimization.tasks import resolve_task
    from wme.data import load

    out = Path(out)
    data = load(dataset)
    name = str(data.metadata.get("name") or os.path.basename(str(dataset)))
    task = resolve_task(None, data.metadata, name)
    ident = cell_identity(algo_name, data, name, task, seed, preset, protocol)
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

    d3rlpy, torch = import_peers()
    torch.set_num_threads(1)
    d3rlpy.seed(int(seed))
    t_build = time.perf_counter()
    algo = build_peer(algo_name, data, protocol.total_updates)
    sampler = UniformSampler(data, PEER_SETTINGS[algo_name]["batch_size"])
    build_seconds = time.perf_counter() - t_build
    state_path = out / "state.pt"
    for tmp in out.glob("state.pt.*.tmp"):  # a state written but not published when the cell was killed
        tmp.unlink()
    step, curve = 0, []
    clock = {"train_seconds": 0.0, "train_cpu_seconds": 0.0, "eval_seconds": 0.0, "build_seconds": 0.0,
             "resumed_from": []}
    if state_path.is_file():
        st = _load_state(state_path, algo)
        step, curve, clock = int(st["step"]), list(st["curve"]), dict(st["clock"])
        clock["resumed_from"] = list(clock["resumed_from"]) + [step]
    clock["build_seconds"] += build_seconds

    def act(obs):
        return algo.predict(obs[None])[0]

    seeds = protocol.seeds(seed)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=protocol.total_updates, initial=step, desc=f"{algo_name} {name} seed {seed}")
    for target in protocol.eval_steps:
        if target <= step:
            continue
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(target - step):
            algo.update(sampler.sample(d3rlpy))
            fault_point("peers-update")  # tests: SIGKILL after the K-th update (WME_FAULT=peers-update:K)
            if bar is not None and (k + 1) % 100 == 0:
                bar.update(100)
        train, train_cpu = time.perf_counter() - t0, time.process_time() - c0
        if bar is not None:
            bar.update(target - bar.n)
        t0 = time.perf_counter()
        ev = evaluate_actions(task, act, protocol.eval_episodes, seeds["eval"], protocol.max_episode_steps)
        ev_s = time.perf_counter() - t0
        curve.append(_point(target, ev, train, target - step, ev_s, train_cpu))
        clock["train_seconds"] += train
        clock["train_cpu_seconds"] = clock.get("train_cpu_seconds", 0.0) + train_cpu
        clock["eval_seconds"] += ev_s
        step = target
        _save_state(state_path, algo, step, curve, clock)
    if bar is not None:
        bar.close()
    t0 = time.perf_counter()
    final = evaluate_actions(task, act, protocol.final_episodes, seeds["final"], protocol.max_episode_steps)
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
               "resumed_from": clock["resumed_from"], "torch_threads": torch.get_num_threads(),
               "machine": machine_info()}
    _write_json(out / "summary.json", summary)
    return _read_json(out / "summary.json")


__all__ = ["UniformSampler", "build_peer", "cell_identity", "dataset_key", "last_evals_mean", "run_peer_cell"]
