"""Kill-and-resume equivalence of ``wme train`` and of an OPE cell (``wme bench ope``): runs are
SIGKILLed at chosen places (``WME_FAULT=POINT:K``, see ``wme.rundir.fault_point``), resumed, and
their results compared with an uninterrupted run of the same seed. Exact on this CPU: the runs
are the same XLA programs on the same inputs and every random key is restored, so only the
wall-clock fields (``*seconds``, ``iterations_per_second``) may differ and are left out."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from wme.rundir import recover_dir, sha256_file
from _smoke import TRAIN_ARGS

WME = str(Path(sys.executable).with_name("wme"))


def _env(root, fault=None):
    env = {**os.environ, "WME_DATA_DIR": str(root)}
    env.pop("WME_FAULT", None)
    if fault:
        env["WME_FAULT"] = fault
    return env


def _strip_timing(x):
    if isinstance(x, dict):
        return {k: _strip_timing(v) for k, v in x.items() if "seconds" not in k and "per_second" not in k}
    if isinstance(x, list):
        return [_strip_timing(v) for v in x]
    return x


def _rows(path):
    return [_strip_timing(json.loads(line)) for line in open(path) if line.strip()]


def _run(cmd, env, killed: bool):
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if killed:
        assert res.returncode == -signal.SIGKILL, f"expected a SIGKILL, got {res.returncode}: {res.stderr[-2000:]}"
    else:
        assert res.returncode == 0, res.stderr[-3000:]
    return res


@pytest.fixture(scope="module")
def train_data(smoke_cache):
    """The cache root holding the smoke hopper-medium dataset (400 rows)."""
    return smoke_cache[0]


def _train(out):
    # three EM iterations: the third E-step warm-starts its density ratio from the second's
    # (M-steps of two 30-iteration chunks: half the smoke preset's, enough for a chunk checkpoint)
    return [WME, "train", "--dataset", "hopper-medium", "--alpha", "0.2", "--preset", "smoke", "--seed", "1",
            "--num_iterations", "3", *TRAIN_ARGS,
            "--out", str(out), "--no-progress"]


def test_train_killed_at_every_kind_of_place_equals_an_uninterrupted_run(train_data, tmp_path):
    ref, run = tmp_path / "ref", tmp_path / "run"
    _run(_train(ref), _env(train_data), killed=False)
    # 1. during the ERM fit (iteration 0's model stage: nothing published yet)
    _run(_train(run), _env(train_data, "model_fit:1"), killed=True)
    assert not (run / "iter0" / "stage").exists()
    # 2. during M-step 0's second chunk: the resume continues after the first chunk's checkpoint
    _run(_train(run), _env(train_data, "mstep_chunk:2"), killed=True)
    assert [p.name for p in (run / "iter0" / "mstep_resume").iterdir()] == ["chunk_00000030"]
    # 3. during iteration 2's E-step (its density ratio warm-starts from iteration 1's, read back from disk)
    _run(_train(run), _env(train_data, "estep:2"), killed=True)
    assert (run / "iter1" / "stage" / "ratio.msgpack").is_file() and not (run / "iter2" / "stage").exists()
    # 4. while a checkpoint is written (after its files, before the rename): the second publication
    #    of this process is M-step 2's first chunk checkpoint
    _run(_train(run), _env(train_data, "publish:2"), killed=True)
    assert (run / "iter2" / "stage").is_dir() and not (run / "iter2" / "mstep_resume" / "chunk_00000030").exists()
    assert list((run / "iter2" / "mstep_resume").glob(".tmp-*"))
    # 5. after the final policy/ was published, before summary.json: the re-run publishes policy/ again ...
    _run(_train(run), _env(train_data, "train_summary:1"), killed=True)
    assert (run / "policy" / "policy.msgpack").is_file() and not (run / "summary.json").exists()
    before = sha256_file(run / "policy" / "policy.msgpack")
    # ... over the old one, killed in the middle of that swap: a complete policy/ is in place (with an atomic
    # exchange at every moment; without one, the old one is put back by the reader's recovery)
    _run(_train(run), _env(train_data, "publish_swap:1"), killed=True)
    recover_dir(run / "policy")
    assert sha256_file(run / "policy" / "policy.msgpack") == before and (run / "policy" / "sac_spec.json").is_file()
    # 6. a partial metrics line (a kill while appending), then the resume that finishes
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"stage": "mstep", "itera')
    res = _run(_train(run), _env(train_data), killed=False)
    assert "partial last line" in res.stderr
    a = _strip_timing(json.loads((ref / "summary.json").read_text()))
    b = _strip_timing(json.loads((run / "summary.json").read_text()))
    assert a == b
    assert _rows(ref / "metrics.jsonl") == _rows(run / "metrics.jsonl")
    assert sha256_file(ref / "policy" / "policy.msgpack") == sha256_file(run / "policy" / "policy.msgpack")
    assert not list(run.glob(".tmp-*")) and not list(run.glob(".old-*"))
    for i in range(3):
        assert (sha256_file(ref / f"iter{i}" / "stage" / "model" / "state.msgpack")
                == sha256_file(run / f"iter{i}" / "stage" / "model" / "state.msgpack"))


def _ope(out):
    # the ERM estimates only: the cell's restart is what is tested, not the weighted methods
    return [WME, "bench", "ope", "--preset", "smoke", "--methods", "erm", "--out", str(out), "--no-progress"]


def test_ope_cell_killed_mid_cell_equals_an_uninterrupted_run(train_data, ope_smoke_run, tmp_path):
    """``wme bench ope``: a kill while the true returns are computed (after the first target policy's real
    episodes were recorded, during the second's) loses only that policy's; a kill in the middle of a (dataset,
    seed) cell (during its ERM fit, after the true returns were recorded) loses only that cell; the resumed
    summary equals the uninterrupted one."""
    ref, run = ope_smoke_run["out"], tmp_path / "run"
    _run(_ope(run), _env(train_data, "true_return:2"), killed=True)
    assert len(list((run / "partial").glob("true_*.json"))) == 1
    _run(_ope(run), _env(train_data, "model_fit:1"), killed=True)
    part = run / "partial"
    assert sorted(p.name for p in part.glob("true_*.json"))  # the true returns were kept
    assert not (part / "hopper-medium_seed0.json").exists() and not (run / "summary.json").exists()
    _run(_ope(run), _env(train_data), killed=False)
    a = json.loads((ref / "summary.json").read_text())
    b = json.loads((run / "summary.json").read_text())
    assert _strip_timing(a["datasets"]) == _strip_timing(b["datasets"])
    assert _strip_timing(json.loads((ref / "partial" / "hopper-medium_seed0.json").read_text())) == \
        _strip_timing(json.loads((part / "hopper-medium_seed0.json").read_text()))


def test_ope_killed_during_fqe_equals_an_uninterrupted_run(train_data, ope_smoke_run, tmp_path):
    """``wme bench ope --methods erm fqe`` on a copy of the shared ERM run (its true returns and ERM cell are
    reused, so only FQE runs): a kill after the first target policy's FQE record keeps that record and no
    other; the resumed run's summary equals an uninterrupted one's, FQE estimates included."""
    ref = ope_smoke_run["out"]
    runs = {}
    for name in ("killed", "uninterrupted"):
        runs[name] = tmp_path / name
        shutil.copytree(ref, runs[name])
        (runs[name] / "summary.json").unlink()

    def cmd(out):
        return [WME, "bench", "ope", "--preset", "smoke", "--methods", "erm", "fqe", "--out", str(out), "--no-progress"]

    _run(cmd(runs["killed"]), _env(train_data, "fqe:1"), killed=True)
    assert len(list((runs["killed"] / "partial").glob("fqe_*.json"))) == 1
    assert not (runs["killed"] / "summary.json").exists()
    _run(cmd(runs["killed"]), _env(train_data), killed=False)
    _run(cmd(runs["uninterrupted"]), _env(train_data), killed=False)
    a, b = (json.loads((runs[n] / "summary.json").read_text()) for n in ("killed", "uninterrupted"))
    assert "fqe" in a["datasets"]["hopper-medium"]["methods"]
    assert _strip_timing(a["datasets"]) == _strip_timing(b["datasets"])
