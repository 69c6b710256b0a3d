"""Crash-safe run directories for online SAC: atomic step-stamped checkpoints and resume states.

Layout under a run directory:

  checkpoints/step_XXXXXXXX/   policy.msgpack + sac_spec.json   (every evaluation; kept)
  resume/step_XXXXXXXX/        state.msgpack  SAC state (parameters, optimisers, log alpha)
                               replay.npz     the replay buffer, rows 0 .. step-1
                               progress.json  counters, RNG states, the environment snapshot
                               manifest.json  step, buffer rows, and each file's size and sha256
                               (the latest ``KEEP_RESUME`` are kept)

Every directory is written under a temporary name (``.tmp-...``) and renamed into place
only once complete, so a kill at any moment leaves either the old or the new directory,
never a mixture. :func:`latest_resume` validates a resume directory against its
manifest (sizes, hashes, and that the progress, buffer and manifest agree on the step)
and falls back to the previous complete one, saying which file was bad.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

from wme.rundir import CorruptRunError, publish_stage, step_dirs, validate_stage, write_bytes_atomic

KEEP_RESUME = 2
MANIFEST = "manifest.json"
RESUME_FILES = ("state.msgpack", "replay.npz", "progress.json")


def step_name(step: int) -> str:
    return f"step_{int(step):08d}"


def write_resume(run_dir: Path, step: int, *, state_bytes: bytes, buffer, progress: dict) -> Path:
    """Publish ``resume/step_XXXXXXXX`` and prune all but the newest ``KEEP_RESUME``."""
    root = Path(run_dir) / "resume"

    def write(tmp: Path):
        (tmp / "state.msgpack").write_bytes(state_bytes)
        buffer.save(str(tmp / "replay.npz"))
        with open(tmp / "progress.json", "w") as f:
            json.dump(progress, f)

    out = publish_stage(root / step_name(step), write, step=int(step), buffer_rows=int(buffer.size))
    for old in step_dirs(root)[:-KEEP_RESUME]:
        shutil.rmtree(old[1], ignore_errors=True)
    return out


def reached_step(run_dir) -> int:
    """The newest step with a resume directory in ``run_dir`` (complete or not), or -1."""
    return max((s for s, _ in step_dirs(Path(run_dir) / "resume")), default=-1)


def validate_resume(path: Path) -> dict:
    """The manifest and progress of a resume directory, or CorruptRunError naming the bad file."""
    path = Path(path)
    man = validate_stage(path)
    step = int(man.get("step", -1))
    for name in RESUME_FILES:
        if name not in man["files"]:
            raise CorruptRunError(f"{path / MANIFEST} does not list {name}")
    with open(path / "progress.json") as f:
        progress = json.load(f)
    if int(progress.get("step", -1)) != step or path.name != step_name(step):
        raise CorruptRunError(f"{path / 'progress.json'} is for step {progress.get('step')}, the directory for {step}")
    if int(man["buffer_rows"]) != step:
        raise CorruptRunError(f"{path / 'replay.npz'} holds {man['buffer_rows']} rows, expected {step} (one per step)")
    return {"manifest": man, "progress": progress, "path": path}


def latest_resume(run_dir: Path) -> dict | None:
    """The newest valid resume directory of ``run_dir`` (see :func:`validate_resume`), or None.

    A newer directory that fails validation is skipped with a warning naming the bad
    file; if every one fails, CorruptRunError says how to recover.
    """
    run_dir = Path(run_dir)
    legacy = run_dir / "resume" / "progress.json"
    if legacy.is_file():
        raise CorruptRunError(
            f"{run_dir} was written by an older wme (resume/progress.json, not step-stamped resume "
            f"directories); it cannot be resumed safely. Start a new run directory or delete {run_dir}.")
    problems = []
    for step, path in reversed(step_dirs(run_dir / "resume")):
        try:
            found = validate_resume(path)
        except CorruptRunError as e:
            problems.append(str(e))
            continue
        for p in problems:
            warnings.warn(f"skipping a bad resume state: {p}; resuming from step {step}", stacklevel=2)
        return found
    if problems:
        raise CorruptRunError(
            "no complete resume state in " + str(run_dir / "resume") + ": " + "; ".join(problems)
            + f". Delete the bad directories to restart from the beginning, or the whole run directory {run_dir}.")
    return None


def drop_after(run_dir: Path, step: int) -> None:
    """Remove what a crashed run wrote beyond ``step``: later checkpoints and metrics rows."""
    run_dir = Path(run_dir)
    ckpts = run_dir / "checkpoints"
    if ckpts.is_dir():
        for p in ckpts.iterdir():
            if p.name.startswith(".tmp-"):
                shutil.rmtree(p, ignore_errors=True)
            elif p.name.startswith("step_") and p.name[5:].isdigit() and int(p.name[5:]) > step:
                shutil.rmtree(p, ignore_errors=True)
    for p in (run_dir / "resume").glob(".tmp-*"):
        shutil.rmtree(p, ignore_errors=True)
    metrics = run_dir / "metrics.jsonl"
    if metrics.is_file():
        keep = []
        with open(metrics) as f:
            for line in f:
                try:
                    row = json.loads(line)
                except ValueError:
                    continue  # a partial last line from a kill
                if int(row.get("step", -1)) <= step:
                    keep.append(json.dumps(row))
        write_bytes_atomic(metrics, "".join(k + "\n" for k in keep).encode())


def check_checkpoints(run_dir: Path, index: list[dict]) -> None:
    """Every checkpoint the index lists must exist with its policy file."""
    for c in index:
        d = Path(run_dir) / "checkpoints" / c["name"]
        if not (d / "policy.msgpack").is_file() or not (d / "sac_spec.json").is_file():
            raise CorruptRunError(f"{d}: listed in the resume state's checkpoint index but missing or incomplete")
