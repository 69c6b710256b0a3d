"""The run directory of Algorithm 3 (:func:`wme.algorithms.optimization.optimize`): crash-safe and
resumable.

Run directory (``out_dir``)::

  config.json                       the resolved OptimizationConfig, dataset (name, size, sha256), task,
                                    seed / key, and ``run_id`` (a hash of all of these)
  metrics.jsonl                     one line per stage (model) and per M-step evaluation
  tensorboard/                      with ``logger="tensorboard"``: the same rows as event files (wme.loggers)
  iter{i}/stage/                    the model stage of iteration i, published as one directory:
      model/  error_model/            theta_{i+1} and c_hat
      stage.json                      b_hat (both formulas, the one used, penalty_coef, the penalty's size
                                      on the offline rows), h_min, losses, fit and weight diagnostics
      weights.npy  bhat_weights.npy   E-step weights, weights of b_hat (i >= 1; ones for alpha = 0)
      ratio.msgpack                   the density-ratio estimator the next E-step warm-starts from
                                      (none while alpha = 0: its E-step is skipped)
      manifest.json                   run_id, iteration, every file's size and sha256
  iter{i}/mstep_resume/chunk_XXXXXXXX/  M-step checkpoint after each evaluation chunk: carry.msgpack
                                    (SAC state, model-rollout buffer, model episodes, keys), progress.json
                                    (the curve so far), manifest.json; the newest two are kept
  iter{i}/mstep/                    the finished M-step: policy/, sac_state.msgpack, mstep.json, manifest.json
  snapshots/iter{i}_step{step}/     the actor at every evaluation point of every M-step (a policy directory;
                                    :mod:`wme.algorithms.optimization.snapshots`)
  final_eval.json  policy/  fig2.png  summary.json (written last: marks the run finished)

Iteration 0 (the ERM fit, c_hat, b_hat with unit weights, the first M-step) does not depend on alpha, so
runs that differ only in alpha may share it: :meth:`_RunDir.adopt_iteration0` copies a finished run's
``iter0/`` (validated against that run's manifests, re-published under this run's id) instead of
recomputing it (``optimize(..., iteration0_from=DIR)``).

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

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path
from typing import Optional

import flax.serialization
import jax
import numpy as np

from wme import models as wmodels
from wme import ratio as wratio
from wme.agents.sac import SACSpec, save_policy
from wme.agents.sac.agent import state_from_bytes, state_to_bytes
from wme.algorithms.optimization.snapshots import (
    SNAPSHOTS,
    copy_snapshots,
    remove_snapshots,
    save_snapshot,
    snapshot_name,
)
from wme.checked_io import read_json_file, restore_msgpack
from wme.jsonio import json_default, write_json_atomic
from wme.loggers import row_step
from wme.models import error_model as werr
from wme.precision import without_float32_precision
from wme.rundir import CorruptRunError, JsonlLog, publish_stage, remove_temporaries, step_dirs, validate_stage

KEEP_CHUNKS = 2

ADDED_LATER = {"start_states": "data", "model_episode_starts": "initial", "bc_weight": 0.0, "cql_weight": 0.0,
               "refit_stopping": None, "restart_mstep_state": False, "reload_elites": "validated"}
"""OptimizationConfig fields added after runs were written, with the value those runs had: left out of the run
id and the resume check while at that value, so an older run directory still resumes."""

MODEL_ADDED_LATER = {"stopping": "best", "weight_decay_scale": "per_member"}
"""The same for the fields of the ensemble's config (``config["model"]``)."""


def run_identity(header: dict) -> dict:
    """The part of a run's header that identifies it: "auto" precision entries resolved, without float32
    precision entries (``without_float32_precision``), without the header's ``resolved_precision`` record
    (the resolved entries say the same) and without the :data:`ADDED_LATER` fields at their old values."""
    h = without_float32_precision({k: v for k, v in header.items() if k != "resolved_precision"})
    cfg = h.get("config")
    if isinstance(cfg, dict):
        cfg = {k: v for k, v in cfg.items() if not (k in ADDED_LATER and v == ADDED_LATER[k])}
        if isinstance(cfg.get("model"), dict):
            cfg["model"] = {k: v for k, v in cfg["model"].items()
                            if not (k in MODEL_ADDED_LATER and v == MODEL_ADDED_LATER[k])}
        h = {**h, "config": cfg}
    return h


def without_clock(obj):
    """``obj`` (a run's summary, or any JSON-like value) without its wall-clock fields (keys containing
    "seconds", ``iterations_per_second``) and the iteration-0 source (``iteration0_from``), recursively: what
    a resumed run, or one that copied iteration 0, may change; the rest equals an uninterrupted run's."""
    if isinstance(obj, dict):
        return {k: without_clock(v) for k, v in obj.items()
                if "seconds" not in k and k not in ("iterations_per_second", "iteration0_from")}
    if isinstance(obj, list):
        return [without_clock(v) for v in obj]
    return obj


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


def metrics_step(row: dict, index: int, mstep_steps: int) -> int:
    """The TensorBoard / W&B step of a metrics row of :func:`optimize`: M-step steps since the run's
    start, ``iteration * mstep_steps + row["step"]`` (a model-stage row, which has no "step", sits at
    the start of its iteration: ``iteration * mstep_steps``), so the iterations' curves follow one
    another on one axis. A row without an iteration falls back to :func:`wme.loggers.row_step`."""
    if "iteration" not in row:
        return row_step(row, index)
    return int(row["iteration"]) * int(mstep_steps) + int(row.get("step", 0))


def _differing_fields(new: dict, old: dict, *, both_sides: bool) -> list[str]:
    """The header fields where ``new`` and ``old`` differ, ``config.<field>`` for those inside config; over
    ``new``'s keys only, or (``both_sides``) over the keys of either."""
    def keys(a: dict, b: dict):
        return sorted(set(a) | set(b)) if both_sides else list(a)

    diff = [k for k in keys(new, old) if old.get(k) != new.get(k)]
    if "config" in diff:
        cn, co = new.get("config") or {}, old.get("config") or {}
        diff += [f"config.{k}" for k in keys(cn, co) if co.get(k) != cn.get(k)]
    return diff


def _read_rows(path: Path) -> list[dict]:
    """The rows of a metrics.jsonl another process may be appending to (read only; a partial last line is
    skipped, not repaired)."""
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except ValueError:
            continue
    return rows


# ---------------------------------------------------------------------------------------------- run directory


class _RunDir:
    """The run directory of one :func:`optimize` call (``root`` None: nothing is written).

    ``sinks`` (``wme.loggers.open_sinks``) get every metrics row too; they are no part of the run id."""

    def __init__(self, root: Optional[str], header: dict, sinks=None):
        self.root = None if root is None else Path(root)
        self.header = _as_json(header)
        # the id and the resume check ignore float32 precision entries: runs from before the field existed match
        self._identity = run_identity(self.header)
        self.run_id = hashlib.sha256(json.dumps(self._identity, sort_keys=True).encode()).hexdigest()[:16]
        self.metrics = JsonlLog(None if root is None else os.path.join(root, "metrics.jsonl"), default=json_default,
                                sinks=sinks)
        if self.root is not None:
            self._open()

    def _open(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        remove_temporaries(self.root)  # what a kill left of a publication or a file replace (policy/, summary.json)
        if (self.root / "iter0" / "stage.json").is_file():
            raise CorruptRunError(f"{self.root} was written by an older wme (iter0/stage.json, not a published "
                                  f"iter0/stage/ directory); it cannot be resumed. Use a new out_dir or delete it.")
        cfg_path = self.root / "config.json"
        if cfg_path.is_file():
            old = run_identity(read_json_file(cfg_path, "the run's configuration"))
            new = self._identity
            diff = _differing_fields(new, old, both_sides=False)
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
        (idir / "adopted_from.json").unlink(missing_ok=True)
        for n, p in step_dirs(self.root, "iter"):
            if n > i:
                shutil.rmtree(p, ignore_errors=True)
        remove_snapshots(self.root, i)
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

    def adopt_iteration0(self, source, spec: SACSpec) -> bool:
        """Copy iteration 0 (model stage and finished M-step) of the run in ``source`` into this run; True if
        copied. ``source`` must hold a run whose configuration, dataset, task and key equal this run's except
        ``config.alpha`` (iteration 0 is computed from the same keys with unit weights, so it is the same),
        else ValueError. Nothing is copied (False) when this run has its own iteration 0 or ``source`` has no
        finished one (or an unreadable one: a warning). ``source`` is only read (it may be a live run): its
        published directories are validated against its manifests, its metrics rows parsed without repair.
        The copy is marked first (``iter0/adopted_from.json``), so a kill between the stage and the M-step is
        finished by the next call."""
        if self.root is None:
            return False
        src_root = Path(source).resolve()
        marker = self.root / "iter0" / "adopted_from.json"
        have_stage, have_mstep = (self.root / "iter0" / "stage").is_dir(), (self.root / "iter0" / "mstep").is_dir()
        if src_root == self.root.resolve() or have_mstep or (have_stage and not marker.is_file()):
            return False
        if not (src_root / "config.json").is_file():
            return False
        other = run_identity(read_json_file(src_root / "config.json", "the source run's configuration"))
        src_id = other.pop("run_id", None)

        def strip(h: dict) -> dict:
            return {**h, "config": {k: v for k, v in (h.get("config") or {}).items() if k != "alpha"}}

        diff = _differing_fields(strip(self._identity), strip(other), both_sides=True)
        if diff:
            raise ValueError(f"cannot share iteration 0 with {src_root}: its run differs in more than alpha "
                             f"({', '.join(diff)})")
        sd, md = src_root / "iter0" / "stage", src_root / "iter0" / "mstep"
        if not (sd.is_dir() and md.is_dir()):
            return False
        try:
            validate_stage(sd, run=src_id, iteration=0)
            validate_stage(md, run=src_id, iteration=0)
            stage = read_json_file(sd / "stage.json", "a model-stage record")
            mres = read_json_file(md / "mstep.json", "a finished M-step record")
            with open(md / "sac_state.msgpack", "rb") as f:
                sac_state = state_from_bytes(spec, f.read())
            rows = _read_rows(src_root / "metrics.jsonl")
            model = None if have_stage else wmodels.load_model(str(sd / "model"))
            em = None if have_stage else werr.load_error_model(str(sd / "error_model"))
        except (CorruptRunError, ValueError, OSError) as e:
            warnings.warn(f"not sharing iteration 0 with {src_root} (unreadable: {e}); computing it here", stacklevel=3)
            return False
        if not have_stage:
            self.begin_stage(0)
            marker.parent.mkdir(parents=True, exist_ok=True)
            write_json_atomic(marker, {"source": os.fspath(src_root)})
            self.publish_stage(0, stage, model, em, None, None, None)
        self.metrics.drop(lambda r: r.get("stage") == "mstep" and r.get("iteration") == 0)
        for row in rows:
            if row.get("stage") == "mstep" and row.get("iteration") == 0:
                self.metrics.add(row)
        copy_snapshots(src_root, self.root, 0)
        self.publish_mstep(0, spec, sac_state, mres["curve"], mres["seconds"],
                           {"iteration": 0, "dataset": self.header.get("dataset"),
                            "alpha": (self.header.get("config") or {}).get("alpha")})
        return True

    def computed_mstep(self, i: int) -> None:
        """Iteration ``i``'s M-step is computed here: iteration 0 is then no longer a copy."""
        if self.root is not None and i == 0:
            (self.root / "iter0" / "adopted_from.json").unlink(missing_ok=True)

    def iteration0_source(self) -> Optional[str]:
        """The run directory iteration 0 was copied from (:meth:`adopt_iteration0`), or None."""
        p = self.path("iter0", "adopted_from.json")
        return None if p is None or not p.is_file() else read_json_file(p, "a shared iteration-0 record")["source"]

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

    def latest_chunk(self, i: int, make_template):
        """(carry, curve) of the newest valid M-step checkpoint of iteration i (older ones are tried
        when a newer one is bad, with a warning), or None. ``make_template()`` builds the carry
        structure a checkpoint is restored into (called only when one exists). The metrics rows after
        the checkpoint are dropped."""
        root = self.path(f"iter{i}", "mstep_resume")
        if root is None:
            return None
        remove_temporaries(root)
        problems, template = [], None
        for step, d in reversed(step_dirs(root, "chunk_")):
            template = make_template() if template is None else template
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

    def save_snapshot(self, i: int, spec, carry, curve: list, meta: Optional[dict] = None) -> None:
        """The snapshot of the actor at the newest evaluation point of M-step ``i`` (``snapshots/``), written
        after that point's chunk checkpoint (:meth:`save_chunk`); one lost to a kill in between is written on
        resume (:meth:`ensure_snapshot`)."""
        if self.root is not None:
            save_snapshot(self.root, i, spec, carry.sac.actor_params, curve[-1], meta)

    def ensure_snapshot(self, i: int, spec, actor_params, point: dict, meta: Optional[dict] = None) -> None:
        """The snapshot of M-step ``i`` at ``point`` (a resumed checkpoint's newest), written if missing."""
        if self.root is not None and not (self.root / SNAPSHOTS / snapshot_name(i, point["step"])).is_dir():
            save_snapshot(self.root, i, spec, actor_params, point, meta)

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
