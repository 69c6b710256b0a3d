"""The behaviour policies shipped in the package: complete, hash-checked, loadable, and their
rollouts are valid D4RL files; the medium rule was met for every task."""

import json

import numpy as np
import pytest

from wme.agents.sac import load_policy
from wme.data.names import TASKS
from wme.datasets import behaviour as BH
from wme.datasets import build as B

from test_build import _assert_valid_d4rl_file

DIMS = {"hopper": (11, 3), "walker2d": (17, 6), "halfcheetah": (17, 6)}


@pytest.mark.parametrize("task", TASKS)
def test_shipped_run_is_complete_and_small(task):
    root = BH.shipped_root() / task
    run = BH.shipped_run(task)
    assert run["command"].startswith(f"wme data behaviour {task}")
    assert run["config"] == json.loads(json.dumps(run["config"]))
    steps = [c["step"] for c in run["checkpoints"]]
    assert steps == sorted(steps) and steps[0] == 0 and steps[-1] == run["config"]["total_steps"]
    sel = run["selected"]
    best = max(c["eval_return"] for c in run["checkpoints"])
    assert sel["random"]["step"] == 0 and sel["expert"]["eval_return"] == best
    # D4RL's medium rule: the first checkpoint at >= 1/3 of the expert reference return
    assert sel["medium"]["rule_met"] is True
    first = next(c for c in run["checkpoints"] if c["eval_return"] >= BH.medium_threshold(task))
    assert sel["medium"]["step"] == first["step"]
    assert run["medium_replay"]["rows"] == sel["medium"]["step"]
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and "targets" not in p.relative_to(root).parts)
    assert size < 1_000_000, f"{root} holds {size} bytes (the OPE target set in targets/ not counted)"


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("kind", BH.SHIPPED_KINDS)
def test_shipped_policy_loads_and_acts_within_bounds(task, kind):
    d, entry, digest = BH.shipped_policy(task, kind)
    policy, spec, params, info = load_policy(str(d), deterministic=True)
    assert (spec.obs_dim, spec.action_dim) == DIMS[task]
    assert info["step"] == entry["step"] and len(digest) == 64
    a = np.asarray(policy(np.zeros((4, spec.obs_dim), np.float32), None))
    assert a.shape == (4, spec.action_dim) and np.all(np.abs(a) <= 1.0)


@pytest.mark.parametrize("task", TASKS)
def test_rollouts_of_the_shipped_policies_are_valid_d4rl_files(task, tmp_path, monkeypatch):
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    for kind in ("random", "medium", "expert"):
        path, card = B.build_dataset(f"{task}-{kind}", size=400, out_dir=tmp_path, train_missing=False, progress=False)
        n = _assert_valid_d4rl_file(path, *DIMS[task])
        assert n == 400 and card["behaviour"]["source"] == "shipped"
        assert card["policy_sha256"] == BH.shipped_run(task)["files"][f"{kind}/policy.msgpack"]
    assert not (tmp_path / "cache").exists(), "building from the shipped policies trained something"
