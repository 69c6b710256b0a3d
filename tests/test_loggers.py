"""Metric sinks (``wme.loggers``): the rows of metrics.jsonl also go to TensorBoard (or W&B) with the same
names; metrics.jsonl stays the source of truth, and a resumed run's TensorBoard view equals its file.

Event files are read back with TensorBoard's own reader. W&B is not installed here: its sink is checked
against a fake ``wandb`` module, and its missing-package error with the real import machinery.
"""

import ast
import json
import math
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from wme import loggers as L
from wme.jsonio import json_default
from wme.rundir import JsonlLog

SRC = Path(__file__).resolve().parents[1] / "src"


# ------------------------------------------------------------------------------ helpers


def _read_rows(path) -> list[dict]:
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _numeric_fields(row: dict, prefix: str = "") -> dict:
    """The test's own reading of the rule: finite int / float / bool fields, dicts flattened with '/'."""
    out = {}
    for k, v in row.items():
        if isinstance(v, dict):
            out.update(_numeric_fields(v, f"{prefix}{k}/"))
        elif isinstance(v, (int, float)) and (isinstance(v, bool) or math.isfinite(v)):
            out[f"{prefix}{k}"] = float(v)
    return out


def _expected(rows: list[dict], step_of) -> dict:
    """tag -> [(step, float32 value)] in the order of the rows."""
    out: dict = {}
    for n, row in enumerate(rows):
        for name, value in _numeric_fields(row).items():
            out.setdefault(name, []).append((step_of(row, n), float(np.float32(value))))
    return out


def _tensorboard(logdir) -> dict:
    """tag -> [(step, value)] as TensorBoard's reader loads the directory (purges applied)."""
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _event_files(logdir) -> list[str]:
    return sorted(p.name for p in Path(logdir).glob("events.out.tfevents.*"))


# ------------------------------------------------------------------------------ rules and errors


def test_scalars_flatten_nested_fields_and_leave_out_non_numbers():
    row = {"step": 3, "loss": 0.5, "ok": True, "stage": "mstep", "none": None, "nan": float("nan"),
           "inf": float("inf"), "curve": [1.0, 2.0], "fit": {"epochs": 6, "inner": {"r2": 0.25}, "name": "x"}}
    assert L.scalars(row) == {"step": 3.0, "loss": 0.5, "ok": 1.0, "fit/epochs": 6.0, "fit/inner/r2": 0.25}


def test_step_rule():
    assert L.row_step({"step": 7, "env_step": 9, "iteration": 2}, 0) == 7
    assert L.row_step({"env_step": 9, "iteration": 2}, 0) == 9
    assert L.row_step({"iteration": 2, "step": None}, 0) == 2
    assert L.row_step({"step": 4.0}, 0) == 4  # an integral float
    assert L.row_step({"step": 4.5, "loss": 1.0}, 11) == 11  # no integer step field: the line number
    assert L.row_step({"step": True}, 5) == 5  # a bool is no step
    from wme.algorithms.optimization.run_directory import metrics_step

    assert metrics_step({"stage": "model", "iteration": 2}, 0, mstep_steps=120) == 240
    assert metrics_step({"stage": "mstep", "iteration": 2, "step": 60}, 0, mstep_steps=120) == 300
    assert metrics_step({"loss": 1.0}, 4, mstep_steps=120) == 4


def test_unknown_logger_names_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match=r"unknown logger 'tb'; choose one of none, tensorboard, wandb"):
        L.open_sinks("tb", tmp_path)
    with pytest.raises(ValueError, match="unknown logger"):
        L.check_kind(3)
    assert L.check_kind(None) == "none"
    assert not L.open_sinks("none", tmp_path) and not L.open_sinks(None, None)
    with pytest.raises(ValueError, match="pass a run directory"):
        L.open_sinks("tensorboard", None)


@pytest.mark.parametrize("kind,package", [("tensorboard", "tensorboardX"), ("wandb", "wandb")])
def test_missing_package_says_what_to_install(kind, package, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, package, None)  # makes ``import package`` fail
    with pytest.raises(ImportError, match=rf"pip install 'wme\[{kind}\]'"):
        L.open_sinks(kind, tmp_path)


def test_loggers_module_sits_low_and_imports_no_optional_package():
    tree = ast.parse((SRC / "wme" / "loggers.py").read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert not [m for m in names if m == "wme" or m.startswith("wme.")]
    code = ("import sys, wme.loggers, wme.rundir\n"
            "assert 'tensorboardX' not in sys.modules and 'wandb' not in sys.modules")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


# ------------------------------------------------------------------------------ TensorBoard on hand-made rows


ROWS = [
    {"step": 0, "eval_return": np.float64(-3.5), "train": None, "stage": "a"},
    {"step": 10, "eval_return": 1.25, "fit": {"epochs": 6, "holdout": [0.1, 0.2]}, "flag": False},
    {"env_step": 20, "eval_return": float("nan"), "loss": 0.75},
    {"iteration": 3, "loss": 0.5},
    {"loss": 0.25},  # no step field: its line number
]


def test_tensorboard_sink_gets_every_row_with_the_file_names(tmp_path):
    path = tmp_path / "metrics.jsonl"
    sinks = L.open_sinks("tensorboard", tmp_path)
    assert not (tmp_path / "tensorboard").exists()  # nothing is created before the first row
    log = JsonlLog(str(path), default=json_default, sinks=sinks)
    try:
        for row in ROWS:
            log.add(row)
    finally:
        sinks.close()
    rows = _read_rows(path)
    assert len(rows) == len(ROWS)
    got = _tensorboard(tmp_path / "tensorboard")
    assert got == _expected(rows, L.row_step)
    assert got["loss"] == [(20, 0.75), (3, 0.5), (4, 0.25)]
    assert got["fit/epochs"] == [(10, 6.0)] and got["flag"] == [(10, 0.0)]
    assert [s for s, _ in got["eval_return"]] == [0, 10]  # NaN left out


def test_dropped_rows_leave_tensorboard_too(tmp_path):
    """A rerun drops the rows of redone work: the next write rebuilds TensorBoard's view from the file,
    in a new process (a new JsonlLog) and after a drop in the same one."""
    path, logdir = tmp_path / "metrics.jsonl", tmp_path / "tensorboard"
    first = L.open_sinks("tensorboard", tmp_path)
    log = JsonlLog(str(path), sinks=first)
    for s in range(4):
        log.add({"step": s, "x": float(s), "old_only": 1.0})
    first.close()
    # the rerun: rows after step 1 are dropped, then redone with other values and without old_only
    log = JsonlLog(str(path))
    log.drop(lambda r: r["step"] > 1)
    second = L.open_sinks("tensorboard", tmp_path)
    log = JsonlLog(str(path), sinks=second)
    try:
        log.add({"step": 2, "x": 20.0})
        log.drop(lambda r: r["step"] == 2)  # a drop after rows were forwarded in this process
        log.add({"step": 2, "x": 200.0})
        log.add({"step": 3, "x": 300.0})
    finally:
        second.close()
    rows = _read_rows(path)
    assert [r["x"] for r in rows] == [0.0, 1.0, 200.0, 300.0]
    got = _tensorboard(logdir)
    assert got == _expected(rows, L.row_step)
    assert got["old_only"] == [(0, 1.0), (1, 1.0)]
    assert len(_event_files(logdir)) == 1  # the earlier files are gone, not only purged


def test_a_stale_event_file_seen_before_the_rebuild_is_purged(tmp_path):
    """A TensorBoard that loaded an old event file before the rebuild deleted it: the new file's purge
    (step 0) removes the old values from its view."""
    logdir = tmp_path / "tensorboard"
    sinks = L.open_sinks("tensorboard", tmp_path)
    log = JsonlLog(str(tmp_path / "metrics.jsonl"), sinks=sinks)
    log.add({"step": 5, "x": 1.0})
    sinks.close()
    stale = tmp_path / "stale"
    stale.mkdir()
    shutil.copy(logdir / _event_files(logdir)[0], stale / "events.out.tfevents.0000000001.old")
    log.drop(lambda r: True)
    sinks = L.open_sinks("tensorboard", tmp_path)
    log = JsonlLog(str(tmp_path / "metrics.jsonl"), sinks=sinks)
    log.add({"step": 5, "x": 2.0})
    sinks.close()
    shutil.copy(logdir / _event_files(logdir)[0], stale / "events.out.tfevents.0000000002.new")
    assert _tensorboard(stale) == {"step": [(5, 5.0)], "x": [(5, 2.0)]}  # not x = 1.0 of the old file


# ------------------------------------------------------------------------------ W&B against a fake module


class _FakeRun:
    def __init__(self, calls):
        self.calls = calls

    def log(self, data, step=None):
        self.calls.append(("log", dict(data), step))

    def finish(self):
        self.calls.append(("finish",))


def test_wandb_sink_inits_lazily_and_logs_the_same_scalars(tmp_path, monkeypatch):
    calls = []
    fake = types.ModuleType("wandb")
    fake.init = lambda **kw: (calls.append(("init", kw)), _FakeRun(calls))[1]
    monkeypatch.setitem(sys.modules, "wandb", fake)
    monkeypatch.delenv("WANDB_PROJECT", raising=False)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    sinks = L.open_sinks("wandb", run_dir, config={"alpha": 0.2}, run_name="run")
    assert calls == []  # nothing online before the first row
    log = JsonlLog(str(run_dir / "metrics.jsonl"), sinks=sinks)
    for row in ROWS[:3]:
        log.add(row)
    sinks.close()
    assert calls[0] == ("init", {"project": "wme", "dir": str(run_dir), "id": L.wandb_run_id(run_dir),
                                 "name": "run", "config": {"alpha": 0.2}, "resume": "allow"})
    rows = _read_rows(run_dir / "metrics.jsonl")
    assert calls[1:] == [("log", L.scalars(r), L.row_step(r, n)) for n, r in enumerate(rows)] + [("finish",)]
    assert calls[1][1] == {"step": 0.0, "eval_return": -3.5}
    assert L.wandb_run_id(run_dir) == L.wandb_run_id(str(run_dir) + "/") != L.wandb_run_id(tmp_path)


# ------------------------------------------------------------------------------ real runs


def test_optimize_writes_tensorboard_events_equal_to_its_metrics(in_smoke_cache, tmp_path):
    from wme.algorithms import optimization as O
    from wme.algorithms.optimization.run_directory import metrics_step

    with pytest.raises(ValueError, match="unknown logger"):  # before any data is read
        O.optimize(0, "no-such-dataset-anywhere", logger="tb", out_dir=str(tmp_path / "x"))
    with pytest.raises(ValueError, match="pass a run directory"):
        O.optimize(0, "no-such-dataset-anywhere", logger="tensorboard")

    cfg = O.optimization_preset("smoke", num_iterations=1, mstep_steps=60, eval_interval=30)
    out = tmp_path / "run"
    res = O.optimize(1, "hopper-medium", None, cfg, out_dir=str(out), progress=False, logger="tensorboard")

    def step_of(row, n):
        return metrics_step(row, n, cfg.mstep_steps)

    rows = _read_rows(out / "metrics.jsonl")
    assert [(r["stage"], r.get("step")) for r in rows] == [("model", None), ("mstep", 30), ("mstep", 60)]
    got = _tensorboard(out / "tensorboard")
    assert got == _expected(rows, step_of)
    assert sorted(got) == sorted(set().union(*(_numeric_fields(r) for r in rows)))
    assert {"h_min", "b_hat", "fit/epochs", "real_return", "simulated_return"} <= set(got)
    assert [s for s, _ in got["simulated_return"]] == [30, 60] and [s for s, _ in got["h_min"]] == [0]

    # the logger is no part of the run: the finished run reads back without it, and a redone M-step
    # (its record deleted) rebuilds the TensorBoard view from the kept rows
    again = O.optimize(1, "hopper-medium", None, cfg, out_dir=str(out), progress=False)
    assert again.summary["normalized_score"] == res.summary["normalized_score"]
    shutil.rmtree(out / "iter0" / "mstep")
    O.optimize(1, "hopper-medium", None, cfg, out_dir=str(out), progress=False, logger="tensorboard")
    rows2 = _read_rows(out / "metrics.jsonl")
    assert [(r["stage"], r.get("step")) for r in rows2] == [("model", None), ("mstep", 30), ("mstep", 60)]
    assert _tensorboard(out / "tensorboard") == _expected(rows2, step_of)


def test_online_sac_writes_tensorboard_events_across_a_pause(tmp_path):
    from wme.agents.sac import online_preset, train_online

    cfg = online_preset("smoke", "Pendulum-v1", total_steps=200, learning_starts=100, update_every=50,
                        eval_every=100, eval_episodes=1, max_episode_steps=50)
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="unknown logger"):
        train_online(cfg, str(out), progress=False, logger="tb")
    part = train_online(cfg, str(out), progress=False, stop_at=100, logger="tensorboard")
    assert part["finished"] is False
    assert [s for s, _ in _tensorboard(out / "tensorboard")["eval_return"]] == [0, 100]
    train_online(cfg, str(out), progress=False, logger="tensorboard")
    rows = _read_rows(out / "metrics.jsonl")
    assert [r["step"] for r in rows] == [0, 100, 200]
    got = _tensorboard(out / "tensorboard")
    assert got == _expected(rows, L.row_step)
    assert {"eval_return", "eval_length", "critic_loss"} <= set(got)
    assert [s for s, _ in got["train_return_recent"]] == [100, 200]  # None at step 0 is left out
    assert len(_event_files(out / "tensorboard")) == 1
