"""Crash-safe behaviour runs: atomic step-stamped checkpoints, validated resume states, and a
resumed run that equals an uninterrupted one (same seed), including after a real SIGKILL."""

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from wme.agents.sac import load_policy, online_preset, train_online
from wme.agents.sac.run_state import CorruptRunError

CFG = online_preset("smoke", "Hopper-v5")  # 1,500 steps, a checkpoint every 500


@pytest.fixture(scope="module")
def reference(smoke_cache):
    """The session's smoke behaviour run: the same config (``wme data behaviour hopper --preset smoke``)."""
    out = smoke_cache[1]
    assert json.loads((out / "config.json").read_text())["online"]["total_steps"] == CFG.total_steps
    return out, json.loads((out / "summary.json").read_text())


def _final_params(run):
    return load_policy(str(Path(run) / "checkpoints" / "step_00001500"))[2]


def _assert_same_run(run, reference):
    ref_dir, ref_summary = reference
    summary = json.loads((Path(run) / "summary.json").read_text())
    assert summary["replay_sha256"] == ref_summary["replay_sha256"]
    assert [c["eval_return"] for c in summary["checkpoints"]] == [c["eval_return"] for c in ref_summary["checkpoints"]]
    same = jax.tree_util.tree_map(lambda a, b: bool(np.array_equal(a, b)), _final_params(run), _final_params(ref_dir))
    assert all(jax.tree_util.tree_leaves(same)), "the resumed run's final policy differs from the uninterrupted run's"
    rows = [json.loads(line) for line in open(Path(run) / "metrics.jsonl")]
    assert [r["step"] for r in rows] == [0, 500, 1000, 1500]


def test_paused_and_resumed_run_equals_uninterrupted(reference, tmp_path):
    run = tmp_path / "run"
    part = train_online(CFG, str(run), progress=False, stop_at=500)
    assert part["finished"] is False and not (run / "summary.json").exists()
    assert sorted(p.name for p in (run / "resume").iterdir()) == ["step_00000000", "step_00000500"]
    train_online(CFG, str(run), progress=False)
    _assert_same_run(run, reference)
    # only the newest two resume states are kept
    assert sorted(p.name for p in (run / "resume").iterdir()) == ["step_00001000", "step_00001500"]


def _paused_at_1000(tmp_path):
    run = tmp_path / "run"
    train_online(CFG, str(run), progress=False, stop_at=1000)
    return run


def test_truncated_newest_resume_state_falls_back_to_the_previous_one(reference, tmp_path):
    run = _paused_at_1000(tmp_path)
    replay = run / "resume" / "step_00001000" / "replay.npz"
    replay.write_bytes(replay.read_bytes()[:1000])           # a file cut short
    (run / "resume" / ".tmp-step_00001500-999").mkdir()       # a half-written state from a kill
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 1500, "eval_ret')                    # a partial metrics line
    with pytest.warns(UserWarning, match=r"step_00001000/replay.npz: .* bytes, the manifest says"):
        train_online(CFG, str(run), progress=False)
    _assert_same_run(run, reference)
    assert not list((run / "resume").glob(".tmp-*"))


def test_pieces_from_two_steps_are_refused(tmp_path):
    run = _paused_at_1000(tmp_path)
    shutil.rmtree(run / "resume" / "step_00000500")
    newest = run / "resume" / "step_00001000"
    # the progress file of another step (what a non-atomic writer could leave behind)
    prog = json.loads((newest / "progress.json").read_text())
    prog["step"] = 500
    (newest / "progress.json").write_text(json.dumps(prog))
    with pytest.raises(CorruptRunError, match=r"step_00001000/progress.json: .*(truncated or replaced|does not match)"):
        train_online(CFG, str(run), progress=False)
    # a missing manifest is named too
    (newest / "manifest.json").unlink()
    with pytest.raises(CorruptRunError, match=r"step_00001000/manifest.json: missing or unreadable manifest"):
        train_online(CFG, str(run), progress=False)


def test_checkpoint_published_after_the_last_resume_state_is_redone(reference, tmp_path):
    run = _paused_at_1000(tmp_path)
    # a kill after checkpoint 1000 was published but before its resume state
    shutil.rmtree(run / "resume" / "step_00001000")
    train_online(CFG, str(run), progress=False)
    _assert_same_run(run, reference)


def test_sigkill_at_the_write_points_of_a_behaviour_run_then_resume(reference, tmp_path):
    """Real kills of ``wme data behaviour`` at its write points (``WME_FAULT``, see ``wme.rundir.fault_point``):
    while checkpoint 500 is published (after its files, before its rename), then at the last step between
    ``checkpoints.json`` and the resume state; the resumed run equals the uninterrupted one, its
    ``checkpoints.json`` included (it feeds expert selection and the OPE target sets)."""
    import os

    run = tmp_path / "killed"
    exe = Path(sys.executable).with_name("wme")
    cmd = [str(exe), "data", "behaviour", "hopper", "--preset", "smoke", "--out", str(run), "--no-progress"]

    def go(fault):
        env = {k: v for k, v in os.environ.items() if k != "WME_FAULT"}
        if fault:
            env["WME_FAULT"] = fault
        res = subprocess.run(cmd, capture_output=True, text=True, env=env)
        assert res.returncode == (-signal.SIGKILL if fault else 0), res.stderr[-3000:]

    # publications: checkpoint 0, resume 0, checkpoint 500 (the third), ...
    go("publish:3")
    assert not (run / "checkpoints" / "step_00000500").exists() and list((run / "checkpoints").glob(".tmp-*"))
    go("behaviour_index:3")  # the resumed process's third evaluation: step 1500, the last
    assert [c["step"] for c in json.loads((run / "checkpoints.json").read_text())][-1] == 1500
    assert sorted(p.name for p in (run / "resume").iterdir()) == ["step_00000500", "step_00001000"]
    assert not (run / "summary.json").exists()
    go(None)
    _assert_same_run(run, reference)
    ref_dir = reference[0]
    assert json.loads((run / "checkpoints.json").read_text()) == json.loads((ref_dir / "checkpoints.json").read_text())
    assert not list((run / "checkpoints").glob(".tmp-*"))


def test_run_directory_of_an_older_layout_is_refused(tmp_path):
    run = tmp_path / "old"
    train_online(CFG, str(run), progress=False, stop_at=500)
    shutil.rmtree(run / "resume")
    (run / "resume").mkdir()
    (run / "resume" / "progress.json").write_text("{}")
    with pytest.raises(CorruptRunError, match="older wme"):
        train_online(CFG, str(run), progress=False)


def test_budget_change_equals_a_run_with_that_budget(reference, tmp_path):
    """A run started with 1,000 steps and extended to 1,500 equals the 1,500-step run; a run
    cannot be cut below the step it has reached."""
    import dataclasses

    run = tmp_path / "run"
    short = dataclasses.replace(CFG, total_steps=1000)
    assert train_online(short, str(run), progress=False)["total_steps"] == 1000
    with pytest.raises(ValueError, match="has reached step 1000; its budget cannot be cut to 500"):
        train_online(dataclasses.replace(CFG, total_steps=500), str(run), progress=False)
    train_online(CFG, str(run), progress=False)
    _assert_same_run(run, reference)
    meta = json.loads((run / "config.json").read_text())
    assert meta["online"]["total_steps"] == 1500
    assert meta["budget_changes"] == [{"from": 1000, "to": 1500, "at_step": 1000}]
