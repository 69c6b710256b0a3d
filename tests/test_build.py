"""D4RL-protocol dataset builds (smoke size, Hopper-v5): layout, flags, checkpoint rules, cards,
the cache and determinism; shipped policies (no training), --out, Minari export."""

import json
import os

import h5py
import numpy as np
import pytest

from wme.data import cache, load
from wme.data.names import KINDS, parse_name
from wme.datasets import behaviour as BH
from wme.datasets import build as B

SMOKE = dict(size=400, seed=0, source="train", behaviour_preset="smoke", progress=False)


@pytest.fixture(scope="module")
def built(smoke_cache):
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(smoke_cache[0]))
    out = {kind: B.build_dataset(f"hopper-{kind}", **SMOKE) for kind in KINDS}
    yield smoke_cache[0], out
    mp.undo()


@pytest.fixture(scope="module")
def smoke_run(smoke_cache):
    assert smoke_cache[1] == cache.behaviour_dir("hopper", 0, 1500, tag="smoke")
    return smoke_cache[1]


def _episode_ends_consistent(f):
    obs, nxt = f["observations"][:], f["next_observations"][:]
    term, tout = f["terminals"][:], f["timeouts"][:]
    flagged = term | tout
    # wherever the next row does not continue this row's next state, an episode ended
    breaks = np.nonzero(np.any(nxt[:-1] != obs[1:], axis=1))[0]
    assert np.all(flagged[breaks]), "an episode end carries no terminal/timeout flag"
    # and every flagged row is followed by a reset (or is the last row)
    flagged_rows = np.nonzero(flagged[:-1])[0]
    assert np.all(np.any(nxt[flagged_rows] != obs[flagged_rows + 1], axis=1))
    assert flagged[-1]
    assert not np.any(term & tout)
    # no episode is longer than the 1000-step limit
    ends = np.nonzero(flagged)[0]
    assert np.all(np.diff(np.concatenate([[-1], ends])) <= B.MAX_EPISODE_STEPS)


def _assert_valid_d4rl_file(path, obs_dim, act_dim):
    with h5py.File(path, "r") as f:
        for key in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
            assert key in f
        n = f["rewards"].shape[0]
        assert f["observations"].shape == (n, obs_dim) and f["actions"].shape == (n, act_dim)
        assert f["terminals"].dtype == bool
        assert np.all(np.abs(f["actions"][:]) <= 1.0)
        _episode_ends_consistent(f)
    return n


@pytest.mark.parametrize("kind", KINDS)
def test_build_writes_a_valid_d4rl_file(built, kind, in_smoke_cache):
    root, out = built
    path, card = out[kind]
    assert path == root / f"hopper-{kind}.hdf5"
    n = _assert_valid_d4rl_file(path, 11, 3)
    data = load(f"hopper-{kind}")  # resolved through the cache by name
    assert data.size == n == card["size"]
    assert card["episodes"] == data.num_episodes
    np.testing.assert_allclose(card["return_mean"], np.mean(data.episode_returns()), rtol=1e-5)
    for field in ("task", "kind", "size", "episodes", "return_mean", "return_min", "return_max",
                  "normalized_score_mean", "d4rl_normalized_score", "seed", "wme_version", "command",
                  "behaviour"):
        assert field in card
    assert card["behaviour"]["source"] == "train" and card["behaviour"]["config"]["total_steps"] == 1500
    if kind != "medium-expert":
        assert len(card["policy_sha256"]) == 64
    on_disk = json.loads((root / f"hopper-{kind}.card.json").read_text())
    assert on_disk["size"] == card["size"]
    expected = 2 * SMOKE["size"] if kind == "medium-expert" else SMOKE["size"]
    assert n == expected


def test_checkpoint_rules(built, smoke_run):
    root, out = built
    index = json.loads((smoke_run / "checkpoints.json").read_text())
    assert out["random"][1]["behaviour_checkpoint"]["step"] == 0
    best = max(c["eval_return"] for c in index)
    assert out["expert"][1]["behaviour_checkpoint"]["step"] == [c["step"] for c in index if c["eval_return"] == best][-1]
    med = out["medium"][1]
    # the smoke budget (1,500 steps) cannot reach 1078: the best checkpoint stands in, and the card says so
    assert max(c["eval_return"] for c in index) < BH.medium_threshold("hopper")
    assert med["medium_rule_met"] is False
    assert med["behaviour_checkpoint"]["eval_return"] == max(c["eval_return"] for c in index)
    # synthetic index: the first checkpoint over the threshold wins
    thr = BH.medium_threshold("hopper")
    fake = [{"step": s, "eval_return": r, "name": f"s{s}"} for s, r in [(0, 1), (10, thr + 5), (20, thr + 50)]]
    assert BH.select_checkpoint(fake, "medium", "hopper") == (fake[1], True)
    assert BH.select_checkpoint(fake, "expert", "hopper")[0]["step"] == 20
    dip = fake + [{"step": 30, "eval_return": thr, "name": "s30"}, {"step": 40, "eval_return": thr + 50, "name": "s40"}]
    assert BH.select_checkpoint(dip, "expert", "hopper")[0]["step"] == 40  # best, ties: the later
    assert BH.select_checkpoint(fake[:1] + [{"step": 10, "eval_return": thr - 1, "name": "x"}], "medium", "hopper") == (
        {"step": 10, "eval_return": thr - 1, "name": "x"}, False)


def test_medium_replay_is_the_buffer_prefix_and_medium_expert_the_concatenation(built, smoke_run, in_smoke_cache):
    with np.load(smoke_run / "replay.npz") as z:
        buf_obs = z["observations"]
    mr = load("hopper-medium-replay")
    np.testing.assert_array_equal(mr.observations, buf_obs[: mr.size])
    me, m, e = load("hopper-medium-expert"), load("hopper-medium"), load("hopper-expert")
    np.testing.assert_array_equal(me.observations, np.concatenate([m.observations, e.observations]))
    np.testing.assert_array_equal(me.terminals, np.concatenate([m.terminals, e.terminals]))


def test_rebuild_is_deterministic_and_cached(built, in_smoke_cache):
    root, out = built
    path, card = out["medium"]
    before = load(path).observations.copy()
    again_path, again_card = B.build_dataset("hopper-medium", **SMOKE)
    assert again_card == card  # same settings: nothing is rebuilt
    _, forced = B.build_dataset("hopper-medium", force=True, **SMOKE)
    np.testing.assert_array_equal(load(path).observations, before)
    assert forced["return_mean"] == card["return_mean"]


def test_bad_names_and_missing_builds(tmp_path, monkeypatch):
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path))
    with pytest.raises(ValueError, match="unknown dataset name 'hopper-great'"):
        B.build_dataset("hopper-great", **SMOKE)
    with pytest.raises(ValueError, match="unknown dataset name 'ant-medium'"):
        parse_name("ant-medium")
    with pytest.raises(FileNotFoundError, match=r"build it with `wme data build walker2d-medium`"):
        load("walker2d-medium")
    with pytest.raises(FileNotFoundError, match="wme data behaviour hopper --preset smoke"):
        B.build_dataset("hopper-medium", train_missing=False, **SMOKE)
    with pytest.raises(ValueError, match="size must be positive"):
        B.build_dataset("hopper-medium", **{**SMOKE, "size": 0})
    with pytest.raises(ValueError, match="unknown format 'csv'"):
        B.build_dataset("hopper-medium", fmt="csv", **SMOKE)


# ----------------------------------------------------------------------------- shipped policies


@pytest.fixture(scope="module")
def fake_shipped(built, smoke_run, tmp_path_factory):
    """The smoke behaviour run exported the way the real policies are shipped."""
    root = tmp_path_factory.mktemp("shipped")
    BH.export_shipped(smoke_run, "hopper", root, command="wme data behaviour hopper --preset smoke")
    return root


def test_export_records_files_selection_and_replay_hash(fake_shipped, smoke_run):
    run = json.loads((fake_shipped / "hopper" / "run.json").read_text())
    best = max(c["eval_return"] for c in run["checkpoints"])
    assert run["selected"]["random"]["step"] == 0 and run["selected"]["expert"]["eval_return"] == best
    assert set(run["files"]) == {f"{k}/{f}" for k in BH.SHIPPED_KINDS for f in ("policy.msgpack", "sac_spec.json")}
    assert run["medium_replay"]["rows"] == run["selected"]["medium"]["step"]
    assert run["config"]["total_steps"] == 1500 and run["command"].startswith("wme data behaviour")


def test_shipped_build_needs_no_training(fake_shipped, tmp_path, monkeypatch):
    monkeypatch.setenv("WME_SHIPPED_POLICIES", str(fake_shipped))
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    for kind in ("random", "medium", "expert", "medium-expert"):
        path, card = B.build_dataset(f"hopper-{kind}", size=300, train_missing=False, progress=False)
        assert card["behaviour"]["source"] == "shipped"
        _assert_valid_d4rl_file(path, 11, 3)
    assert not (tmp_path / "cache" / "behaviour").exists(), "a shipped build trained something"
    # the shipped file is checked against its recorded hash
    (fake_shipped / "hopper" / "expert" / "policy.msgpack").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"expert/policy.msgpack: sha256 does not match"):
        B.build_dataset("hopper-expert", size=300, force=True, progress=False)


def test_shipped_medium_replay_reruns_the_seeded_run_and_matches_its_hash(fake_shipped, tmp_path, monkeypatch):
    monkeypatch.setenv("WME_SHIPPED_POLICIES", str(fake_shipped))
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    with pytest.raises(FileNotFoundError, match="needs the behaviour run's replay buffer up to step"):
        B.build_dataset("hopper-medium-replay", size=10_000, train_missing=False, progress=False)
    path, card = B.build_dataset("hopper-medium-replay", size=10_000, progress=False)
    assert card["replay_matches_shipped_run"] is True
    assert card["size"] == card["behaviour_checkpoint"]["step"]


def test_out_dir_and_minari_export(fake_shipped, tmp_path, monkeypatch):
    import minari

    monkeypatch.setenv("WME_SHIPPED_POLICIES", str(fake_shipped))
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    out = tmp_path / "elsewhere"
    path, card = B.build_dataset("hopper-medium", size=300, out_dir=out, progress=False)
    assert path == out / "hopper-medium.hdf5" and (out / "hopper-medium.card.json").is_file()
    assert not (tmp_path / "cache" / "hopper-medium.hdf5").exists()
    assert "--out" in card["command"]
    mpath, mcard = B.build_dataset("hopper-medium", size=300, out_dir=out, fmt="minari", progress=False)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out))
    mds = minari.load_dataset("wme/hopper-medium-v0")
    ref = load(path)
    assert mds.total_steps == ref.size and mds.total_episodes == ref.num_episodes
    eps = list(mds.iterate_episodes())
    np.testing.assert_array_equal(np.concatenate([e.observations[:-1] for e in eps]), ref.observations)
    np.testing.assert_array_equal(np.concatenate([e.rewards for e in eps]), ref.rewards)
    # and wme reads its own export back
    back = load(mpath)
    np.testing.assert_array_equal(back.next_observations, ref.next_observations)
    np.testing.assert_array_equal(back.terminals, ref.terminals)


def test_a_killed_forced_rebuild_is_not_served_under_the_old_card(fake_shipped, tmp_path, monkeypatch):
    """``--force --seed 1`` killed after the new file, before its card (``WME_FAULT=dataset_card``): the card
    still says seed 0; the next seed-0 request sees that the file's sha256 is not the card's and rebuilds."""
    import signal
    import subprocess
    import sys

    from wme.rundir import sha256_file

    monkeypatch.setenv("WME_SHIPPED_POLICIES", str(fake_shipped))
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    out = tmp_path / "data"
    path, card = B.build_dataset("hopper-medium", size=300, out_dir=out, progress=False)
    assert card["sha256"] == sha256_file(path)
    ref = load(path)
    code = ("import sys; from wme.datasets import build_dataset; "
            "build_dataset('hopper-medium', size=300, seed=1, out_dir=sys.argv[1], force=True, progress=False)")
    res = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True,
                         env={**os.environ, "WME_FAULT": "dataset_card:1"})
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]
    assert json.loads((out / "hopper-medium.card.json").read_text())["settings"]["seed"] == 0
    assert sha256_file(path) != card["sha256"]  # the seed-1 file under the seed-0 card
    path2, card2 = B.build_dataset("hopper-medium", size=300, out_dir=out, progress=False)
    back = load(path2)
    np.testing.assert_array_equal(back.observations, ref.observations)
    np.testing.assert_array_equal(back.actions, ref.actions)
    assert card2["sha256"] == sha256_file(path2) and card2["settings"]["seed"] == 0
    assert sorted(p.name for p in out.iterdir()) == ["hopper-medium.card.json", "hopper-medium.hdf5"]


def test_cli_data_build_out_and_errors(fake_shipped, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("wme"))
    env = dict(os.environ, WME_SHIPPED_POLICIES=str(fake_shipped), WME_DATA_DIR=str(tmp_path / "cache"))
    out = tmp_path / "out"
    res = subprocess.run([exe, "data", "build", "hopper-random", "--size", "300", "--out", str(out), "--no-train",
                          "--no-progress"], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    card = json.loads((out / "hopper-random.card.json").read_text())
    assert card["size"] == 300 and card["behaviour"]["source"] == "shipped"
    assert f"wrote {out / 'hopper-random.hdf5'}" in res.stdout
    bad = subprocess.run([exe, "data", "build", "hopper-great", "--out", str(out)], capture_output=True, text=True, env=env)
    assert bad.returncode == 2 and "unknown dataset name 'hopper-great'" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.parametrize("fault", ["publish:1", "publish_swap:1"])
def test_a_killed_minari_re_export_leaves_a_whole_dataset(fake_shipped, tmp_path, monkeypatch, fault):
    """A forced seed-1 re-export killed before its swap (``publish``) leaves the seed-0 Minari dataset whole;
    killed just after the swap (``publish_swap``) leaves the whole new one: never a missing or partial one."""
    import signal
    import subprocess
    import sys

    import minari

    monkeypatch.setenv("WME_SHIPPED_POLICIES", str(fake_shipped))
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path / "cache"))
    out = tmp_path / "data"
    B.build_dataset("hopper-medium", size=300, out_dir=out, fmt="minari", progress=False)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out))

    def observations():
        return np.concatenate([e.observations[:-1] for e in minari.load_dataset("wme/hopper-medium-v0").iterate_episodes()])

    old = observations()
    code = ("import sys; from wme.datasets import build_dataset; build_dataset('hopper-medium', size=300, seed=1, "
            "out_dir=sys.argv[1], fmt='minari', force=True, progress=False)")
    res = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True,
                         env={**os.environ, "WME_FAULT": fault})
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]
    now = observations()
    assert now.shape == old.shape and minari.load_dataset("wme/hopper-medium-v0").total_steps == 300
    if fault.startswith("publish:"):
        np.testing.assert_array_equal(now, old)
    else:
        assert not np.array_equal(now, old)
