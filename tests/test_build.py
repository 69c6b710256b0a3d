"""D4RL-protocol dataset builds (smoke size, Hopper-v5): layout, flags, checkpoint rules,
cards, the cache and determinism."""

import json

import h5py
import numpy as np
import pytest

from wme.data import build as B
from wme.data import cache, load

SMOKE = dict(size=400, seed=0, behaviour_steps=1500, behaviour_preset="smoke", progress=False)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("wme_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(root))
    out = {kind: B.build_dataset(f"hopper-{kind}", **SMOKE) for kind in B.KINDS}
    yield root, out
    mp.undo()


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


@pytest.mark.parametrize("kind", B.KINDS)
def test_build_writes_a_valid_d4rl_file(built, kind):
    root, out = built
    path, card = out[kind]
    assert path == root / f"hopper-{kind}.hdf5"
    with h5py.File(path, "r") as f:
        for key in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
            assert key in f
        n = f["rewards"].shape[0]
        assert f["observations"].shape == (n, 11) and f["actions"].shape == (n, 3)
        assert f["terminals"].dtype == bool
        _episode_ends_consistent(f)
    data = load(f"hopper-{kind}")  # resolved through the cache by name
    assert data.size == n == card["size"]
    assert card["episodes"] == data.num_episodes
    np.testing.assert_allclose(card["return_mean"], np.mean(data.episode_returns()), rtol=1e-5)
    for field in ("task", "kind", "size", "episodes", "return_mean", "return_min", "return_max",
                  "normalized_score_mean", "behaviour_checkpoint", "seed", "wme_version", "command"):
        assert field in card
    on_disk = json.loads((root / f"hopper-{kind}.card.json").read_text())
    assert on_disk["size"] == card["size"]
    expected = 2 * SMOKE["size"] if kind == "medium-expert" else SMOKE["size"]
    assert n == expected


def test_checkpoint_rules(built):
    root, out = built
    index = json.loads((cache.behaviour_dir("hopper", 0, 1500) / "checkpoints.json").read_text())
    steps = [c["step"] for c in index]
    assert out["random"][1]["behaviour_checkpoint"]["step"] == 0
    assert out["expert"][1]["behaviour_checkpoint"]["step"] == max(steps)
    med = out["medium"][1]
    thr = B.medium_threshold("hopper")
    reached = [c for c in index if c["eval_return"] >= thr]
    if reached:
        assert med["medium_rule_met"] and med["behaviour_checkpoint"]["step"] == reached[0]["step"]
    else:  # the smoke budget cannot reach 1078: the best checkpoint stands in, and the card says so
        assert med["medium_rule_met"] is False
        assert med["behaviour_checkpoint"]["eval_return"] == max(c["eval_return"] for c in index)
    # synthetic index: the first checkpoint over the threshold wins
    fake = [{"step": s, "eval_return": r, "name": f"s{s}"} for s, r in [(0, 1), (10, thr + 5), (20, thr + 50)]]
    assert B.select_checkpoint(fake, "medium", "hopper")[0]["step"] == 10
    assert B.select_checkpoint(fake, "expert", "hopper")[0]["step"] == 20


def test_medium_replay_is_the_buffer_prefix_and_medium_expert_the_concatenation(built):
    root, out = built
    with np.load(cache.behaviour_dir("hopper", 0, 1500) / "replay.npz") as z:
        buf_obs = z["observations"]
    mr = load("hopper-medium-replay")
    np.testing.assert_array_equal(mr.observations, buf_obs[: mr.size])
    me, m, e = load("hopper-medium-expert"), load("hopper-medium"), load("hopper-expert")
    np.testing.assert_array_equal(me.observations, np.concatenate([m.observations, e.observations]))
    np.testing.assert_array_equal(me.terminals, np.concatenate([m.terminals, e.terminals]))


def test_rebuild_is_deterministic_and_cached(built):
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
        B.parse_name("ant-medium")
    with pytest.raises(FileNotFoundError, match=r"build it with `wme data build walker2d-medium`"):
        load("walker2d-medium")
    with pytest.raises(FileNotFoundError, match="wme data behaviour hopper --steps 1500"):
        B.build_dataset("hopper-medium", train_missing=False, **SMOKE)
    with pytest.raises(ValueError, match="size must be positive"):
        B.build_dataset("hopper-medium", **{**SMOKE, "size": 0})
