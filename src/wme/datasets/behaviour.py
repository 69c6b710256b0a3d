"""Behaviour policies of the D4RL-protocol datasets: training settings, runs, shipped policies.

D4RL (Fu et al., 2020) shipped the policies its MuJoCo datasets were rolled out from; wme
does the same. For each task, ``policies/<task>/`` in this package holds the actor
parameters and SAC spec of the ``random`` (step 0), ``medium`` and ``expert``
checkpoints of one behaviour run, and ``run.json``: the exact training command and
settings, every checkpoint's evaluation record, which checkpoint each kind uses and why,
the sha256 of every shipped file, and the sha256 of the replay-buffer prefix that
``medium-replay`` is (so a re-run can be checked against it).

``BEHAVIOUR_PRESETS['d4rl']`` are the per-task settings the shipped runs were trained
with (``wme data behaviour <task>`` uses them); ``smoke``, ``cpu`` and ``paper`` are the
generic :func:`wme.agents.sac.online_preset` sizes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from wme.data import cache
from wme.data.names import KINDS, TASKS
from wme.rundir import sha256_file

MEDIUM_FRACTION = 1.0 / 3.0
SHIPPED_KINDS = ("random", "medium", "expert")
RUN_FILE = "run.json"

# Per-task behaviour settings of the shipped runs (chosen for speed on a 2-core CPU; see
# docs/experiments.md for the runs that led to them).
D4RL_BEHAVIOUR = {
    "hopper": dict(total_steps=500_000, hidden_sizes=(128, 128), batch_size=128, seed=1),
    "walker2d": dict(total_steps=450_000, hidden_sizes=(256, 256), batch_size=256, seed=0),
    "halfcheetah": dict(total_steps=400_000, hidden_sizes=(256, 256), batch_size=256, seed=0),
}
BEHAVIOUR_PRESETS = ("d4rl", "smoke", "cpu", "paper")


def default_seed(task: str, preset: str = "d4rl") -> int:
    """The seed of the shipped run for the d4rl preset, else 0."""
    return int(D4RL_BEHAVIOUR[task]["seed"]) if preset == "d4rl" and task in D4RL_BEHAVIOUR else 0


def behaviour_config(task: str, preset: str = "d4rl", *, seed: int | None = None, total_steps: int | None = None):
    """The OnlineConfig of a behaviour run for ``task`` (``preset`` in BEHAVIOUR_PRESETS);
    ``seed`` None means :func:`default_seed`."""
    from wme.agents.sac import SACConfig, online_preset
    from wme.eval.scores import GYM_IDS

    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {list(TASKS)}")
    if preset not in BEHAVIOUR_PRESETS:
        raise ValueError(f"unknown behaviour preset {preset!r}; choose one of {list(BEHAVIOUR_PRESETS)}")
    over: dict = {"seed": default_seed(task, preset) if seed is None else int(seed)}
    if preset == "d4rl":
        s = D4RL_BEHAVIOUR[task]
        over.update(total_steps=s["total_steps"],
                    sac=SACConfig(hidden_sizes=tuple(s["hidden_sizes"]), batch_size=s["batch_size"]))
        base = "cpu"
    else:
        base = preset
    if total_steps is not None:
        over["total_steps"] = int(total_steps)
    return online_preset(base, GYM_IDS[task], **over)


def behaviour_command(task: str, preset: str, seed: int | None, total_steps: int | None) -> str:
    cmd = f"wme data behaviour {task}"
    if preset != "d4rl":
        cmd += f" --preset {preset}"
    if total_steps is not None:
        cmd += f" --steps {int(total_steps)}"
    if seed is not None and int(seed) != default_seed(task, preset):
        cmd += f" --seed {int(seed)}"
    return cmd


def ensure_behaviour_run(task: str, preset: str = "d4rl", seed: int | None = None, total_steps: int | None = None, *,
                         train_missing: bool = True, progress: bool = True) -> Path:
    """Directory of a finished behaviour run for ``task`` in the cache, trained or resumed if allowed."""
    from wme.agents.sac import train_online

    cfg = behaviour_config(task, preset, seed=seed, total_steps=total_steps)
    out = cache.behaviour_dir(task, cfg.seed, cfg.total_steps, tag=preset)
    if (out / "summary.json").is_file():
        return out
    if not train_missing:
        raise FileNotFoundError(
            f"no finished behaviour run at {out}; train it with "
            f"`{behaviour_command(task, preset, seed, total_steps)}` (resumable), or drop --no-train")
    train_online(cfg, str(out), progress=progress)
    return out


def train_to(cfg, run_dir: Path, step: int, *, train_missing: bool, progress: bool, command: str) -> None:
    """Bring the behaviour run ``cfg`` in ``run_dir`` at least to ``step`` (resumably)."""
    from wme.agents.sac import train_online
    from wme.agents.sac.run_state import reached_step

    if (Path(run_dir) / "summary.json").is_file() or reached_step(run_dir) >= step:
        return
    if not train_missing:
        raise FileNotFoundError(
            f"{command} needs the behaviour run's replay buffer up to step {step}: it re-runs the seeded "
            f"behaviour training into {run_dir} (about {step:,} SAC steps); drop --no-train to allow it")
    if progress:
        import logging

        logging.getLogger(__name__).info(f"re-running the behaviour run to step {step} for its replay buffer ({run_dir})")
    train_online(cfg, str(run_dir), progress=progress, stop_at=step)


def medium_threshold(task: str) -> float:
    from wme.eval.scores import REFERENCE_RETURNS

    return MEDIUM_FRACTION * REFERENCE_RETURNS[task]["expert"]


def select_checkpoint(index: list[dict], kind: str, task: str) -> tuple[dict, bool]:
    """The behaviour checkpoint for ``kind`` from a run's checkpoint index (D4RL's rules).

    random: step 0 (untrained); expert: the best-evaluated checkpoint (ties: the later one),
    which is the final one once training has converged (D4RL's "fully trained" policy; with our
    short, unconverged runs the final evaluation can sit in a dip: hopper's 500k-step policy
    gives data scoring 42, its best-evaluated 440k one 92); medium / medium-replay: the first
    checkpoint whose evaluated return reaches MEDIUM_FRACTION x D4RL's expert reference, else
    the best one. Returns (entry, rule_met); rule_met is False only for
    the medium rule when no checkpoint reached the threshold.
    """
    index = sorted(index, key=lambda c: c["step"])
    if not index:
        raise ValueError("the behaviour run has no checkpoints")
    if kind == "random":
        if index[0]["step"] != 0:
            raise ValueError("the behaviour run has no step-0 (untrained) checkpoint")
        return index[0], True
    if kind == "expert":
        best = max(c["eval_return"] for c in index)
        return [c for c in index if c["eval_return"] == best][-1], True
    if kind in ("medium", "medium-replay"):
        thr = medium_threshold(task)
        for c in index:
            if c["eval_return"] >= thr:
                return c, True
        return max(index, key=lambda c: c["eval_return"]), False
    raise ValueError(f"no single checkpoint for kind {kind!r}; kinds: {list(KINDS)}")


def replay_prefix_sha256(arrays: dict, rows: int) -> str:
    """sha256 over the first ``rows`` rows of the D4RL fields, in a fixed order and dtype."""
    h = hashlib.sha256()
    for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        a = np.ascontiguousarray(arrays[k][:rows])
        h.update(k.encode())
        h.update(a.astype(bool if k in ("terminals", "timeouts") else np.float32).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------- shipped policies


def shipped_root() -> Path:
    """``$WME_SHIPPED_POLICIES`` if set (your own behaviour policies), else the package's."""
    env = os.environ.get("WME_SHIPPED_POLICIES")
    return Path(env).expanduser() if env else Path(__file__).with_name("policies")


def shipped_run(task: str) -> dict:
    """The shipped ``run.json`` of ``task`` (FileNotFoundError if none is shipped)."""
    path = shipped_root() / task / RUN_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"no shipped behaviour policies for {task!r} at {path.parent}; train them with "
            f"`wme data build {task}-medium --retrain` or `wme data behaviour {task}`")
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise ValueError(f"{path}: not valid JSON ({e}); reinstall wme or restore the file") from None


def shipped_policy(task: str, kind: str) -> tuple[Path, dict, str]:
    """(checkpoint directory, its selection entry, policy sha256) of a shipped policy.

    The policy file's sha256 is checked against ``run.json``.
    """
    if kind not in SHIPPED_KINDS:
        raise ValueError(f"no shipped policy for kind {kind!r}; shipped kinds: {list(SHIPPED_KINDS)}")
    run = shipped_run(task)
    d = shipped_root() / task / kind
    for name in ("policy.msgpack", "sac_spec.json"):
        fp = d / name
        if not fp.is_file():
            raise FileNotFoundError(f"{fp}: the shipped {task}-{kind} policy is missing this file")
        want = run["files"][f"{kind}/{name}"]
        if sha256_file(fp) != want:
            raise ValueError(f"{fp}: sha256 does not match {shipped_root() / task / RUN_FILE} (corrupt or replaced)")
    return d, run["selected"][kind], run["files"][f"{kind}/policy.msgpack"]


def export_shipped(run_dir, task: str, dest_root=None, *, command: str | None = None) -> Path:
    """Write ``<dest_root>/<task>/`` (see the module docstring) from a finished behaviour run."""
    import datetime
    import platform

    import jax

    from wme import __version__

    run_dir = Path(run_dir)
    with open(run_dir / "summary.json") as f:
        summary = json.load(f)
    with open(run_dir / "config.json") as f:
        config = json.load(f)
    index = summary["checkpoints"]
    dest = Path(dest_root or shipped_root()) / task
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    selected, files = {}, {}
    for kind in SHIPPED_KINDS:
        from wme.checked_io import checked_file_name

        entry, rule_met = select_checkpoint(index, kind, task)
        name = checked_file_name(entry["name"], run_dir / "summary.json")
        shutil.copytree(run_dir / "checkpoints" / name, dest / kind)
        selected[kind] = dict(entry, rule_met=bool(rule_met))
        for name in ("policy.msgpack", "sac_spec.json"):
            files[f"{kind}/{name}"] = sha256_file(dest / kind / name)
    medium_step = selected["medium"]["step"]
    with np.load(run_dir / "replay.npz") as z:
        arrays = {k: z[k] for k in z.files if k not in ("size", "capacity")}
    run = {
        "task": task, "env_id": config["online"]["env_id"], "command": command,
        "config": config["online"], "spec": config["spec"], "wme_version": __version__,
        "wall_time_s": summary["wall_time_s"], "total_steps": summary["total_steps"],
        "trained": {"machine": f"{platform.machine()} {os.cpu_count()}-core CPU, JAX {jax.__version__}",
                    "finished": datetime.datetime.fromtimestamp((run_dir / "summary.json").stat().st_mtime,
                                                                 datetime.timezone.utc).isoformat(timespec="minutes")},
        "medium_threshold": medium_threshold(task), "medium_rule": (
            f"first checkpoint with evaluated return >= {MEDIUM_FRACTION:.4f} x D4RL expert reference"),
        "selected": selected, "files": files,
        "medium_replay": {"rows": int(medium_step), "sha256": replay_prefix_sha256(arrays, medium_step)},
        "checkpoints": [{k: c[k] for k in ("step", "eval_return", "eval_return_std", "eval_normalized", "name")
                         if k in c} for c in index],
    }
    (dest / RUN_FILE).write_text(json.dumps(run, indent=1))
    return dest
