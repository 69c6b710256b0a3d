"""Tests of wme.data: Dataset, loaders (D4RL HDF5, npz, Minari), validation, collection."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

import wme.data as wd
from wme.data import Dataset, DataWarning, load


# ----------------------------------------------------------------------------- helpers
def episodic_dataset(lengths, seed=0, flag_last="terminal"):
    """Episodes back to back; obs = (episode id, step t) so rows are identifiable.

    No terminal / timeout flags inside: boundaries come from the obs discontinuity
    only (next obs of the last row of episode e is (e, T_e) != (e+1, 0)).
    """
    rng = np.random.default_rng(seed)
    obs, nxt = [], []
    for e, T in enumerate(lengths):
        t = np.arange(T, dtype=np.float32)
        obs.append(np.stack([np.full(T, e, np.float32), t], 1))
        nxt.append(np.stack([np.full(T, e, np.float32), t + 1], 1))
    obs, nxt = np.concatenate(obs), np.concatenate(nxt)
    n = obs.shape[0]
    terminals = np.zeros(n, bool)
    if flag_last == "terminal":
        terminals[-1] = True
    return Dataset(
        observations=obs,
        actions=rng.normal(size=(n, 1)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=nxt,
        terminals=terminals,
        timeouts=np.zeros(n, bool),
        metadata={"task": "toy"},
    )


def raw_fields(n=10, s=2, a=1, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, s)).astype(np.float32)
    return dict(
        observations=obs[:-1].copy(),
        actions=rng.normal(size=(n, a)).astype(np.float32),
        rewards=rng.normal(size=n).astype(np.float32),
        next_observations=obs[1:].copy(),
        terminals=np.zeros(n, bool),
        timeouts=np.zeros(n, bool),
    )


def write_h5(path, **arrays):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)


def assert_same_arrays(a: Dataset, b: Dataset):
    for name in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype, name
        np.testing.assert_array_equal(x, y, err_msg=name)


# ------------------------------------------------------------------------ round trips
def test_hdf5_round_trip(tmp_path):
    d = episodic_dataset([3, 4, 5]).with_metadata(gamma=0.99, tags=["a", "b"], arr=np.arange(3))
    d.save(tmp_path / "d.hdf5")
    # the file is in the D4RL layout, readable by plain h5py
    with h5py.File(tmp_path / "d.hdf5", "r") as f:
        assert set(f.keys()) == {
            "observations", "actions", "rewards", "next_observations", "terminals", "timeouts"
        }
        assert f["observations"].shape == (12, 2) and f["terminals"].dtype == bool
    d2 = load(tmp_path / "d.hdf5")
    assert_same_arrays(d, d2)
    assert d2.metadata["task"] == "toy"
    assert d2.metadata["gamma"] == 0.99
    assert d2.metadata["tags"] == ["a", "b"]
    assert d2.metadata["arr"] == [0, 1, 2]
    assert d2.metadata["format"] == "d4rl-hdf5"
    assert d2.num_episodes == 3


def test_npz_round_trip(tmp_path):
    d = episodic_dataset([2, 6]).with_metadata(seed=3)
    d.save_npz(tmp_path / "d.npz")
    d2 = load(str(tmp_path / "d.npz"))
    assert_same_arrays(d, d2)
    assert d2.metadata["seed"] == 3 and d2.metadata["task"] == "toy"
    assert d2.metadata["format"] == "wme-npz"
    with pytest.raises(ValueError, match="must end with .npz"):
        d.save_npz(tmp_path / "d.bin")


# ------------------------------------------------------------------------- D4RL files
def test_d4rl_file_with_next_observations_and_extra_keys(tmp_path):
    f = raw_fields(n=7, s=3, a=2)
    path = tmp_path / "with_next.hdf5"
    with h5py.File(path, "w") as h:
        h.create_dataset("observations", data=f["observations"].astype(np.float64))
        h.create_dataset("actions", data=f["actions"])
        h.create_dataset("rewards", data=f["rewards"][:, None])  # (N, 1): squeezed
        h.create_dataset("next_observations", data=f["next_observations"])
        h.create_dataset("terminals", data=np.array([0, 0, 1, 0, 0, 0, 0], np.float32))
        h.create_dataset("timeouts", data=np.array([0, 0, 0, 0, 1, 0, 0], np.int64))
        h.create_dataset("infos/qpos", data=np.zeros((7, 4)))
        h.create_dataset("metadata/algorithm", data="SAC")
    d = load(path)
    assert d.size == 7 and d.obs_dim == 3 and d.act_dim == 2
    assert d.observations.dtype == np.float32 and d.rewards.shape == (7,)
    np.testing.assert_array_equal(d.observations, f["observations"])
    np.testing.assert_array_equal(d.rewards, f["rewards"])
    np.testing.assert_array_equal(d.terminals, [0, 0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(d.timeouts, [0, 0, 0, 0, 1, 0, 0])
    assert d.terminals.dtype == bool and d.timeouts.dtype == bool


def test_d4rl_file_missing_timeouts_warns_and_uses_zeros(tmp_path):
    f = raw_fields(n=5)
    del f["timeouts"]
    write_h5(tmp_path / "not.hdf5", **f)
    with pytest.warns(DataWarning, match="no 'timeouts'"):
        d = load(tmp_path / "not.hdf5")
    assert not d.timeouts.any() and d.size == 5


def test_d4rl_file_without_next_observations_follows_qlearning_dataset(tmp_path):
    # 8 rows, obs[i] = (i, 10 + i). Episode A: rows 0-2, terminal at row 2.
    # Episode B: rows 3-5, timeout at row 5. Episode C: rows 6-7, cut by the file end.
    obs = np.stack([np.arange(8), 10 + np.arange(8)], 1).astype(np.float32)
    actions = np.arange(8, dtype=np.float32)[:, None] * 0.5
    rewards = np.arange(8, dtype=np.float32) * 2.0
    terminals = np.array([0, 0, 1, 0, 0, 0, 0, 0], bool)
    timeouts = np.array([0, 0, 0, 0, 0, 1, 0, 0], bool)
    write_h5(tmp_path / "traj.h5", observations=obs, actions=actions, rewards=rewards,
             terminals=terminals, timeouts=timeouts)
    d = load(tmp_path / "traj.h5")
    kept = [0, 1, 2, 3, 4, 6]  # the timeout row 5 and the final row 7 are dropped
    np.testing.assert_array_equal(d.observations, obs[kept])
    np.testing.assert_array_equal(d.next_observations, obs[[1, 2, 3, 4, 5, 7]])
    np.testing.assert_array_equal(d.actions, actions[kept])
    np.testing.assert_array_equal(d.rewards, rewards[kept])
    np.testing.assert_array_equal(d.terminals, [0, 0, 1, 0, 0, 0])  # terminal row kept
    np.testing.assert_array_equal(d.timeouts, [0, 0, 0, 0, 1, 0])  # row before the dropped timeout
    np.testing.assert_array_equal(d.episode_ends, [0, 0, 1, 0, 1, 1])
    np.testing.assert_array_equal(d.initial_observations, obs[[0, 3, 6]])
    np.testing.assert_array_equal(d.episode_lengths(), [3, 2, 1])


def test_derive_next_observations_row_both_terminal_and_timeout():
    obs = np.arange(5, dtype=np.float32)[:, None]
    out = wd.derive_next_observations(dict(
        observations=obs, actions=obs, rewards=obs[:, 0],
        terminals=np.array([0, 1, 0, 0, 1]), timeouts=np.array([0, 1, 0, 0, 0]),
    ))
    # row 1 (terminal AND timeout) dropped like D4RL; row 4 is the file's last row
    np.testing.assert_array_equal(out["observations"][:, 0], [0, 2, 3])
    np.testing.assert_array_equal(out["next_observations"][:, 0], [1, 3, 4])
    np.testing.assert_array_equal(out["terminals"], [0, 0, 0])
    np.testing.assert_array_equal(out["timeouts"], [1, 0, 0])


# ---------------------------------------------------------------------------- Minari
def _collect_minari(monkeypatch, tmp_path, dataset_id, n_episodes=3, max_steps=12):
    import gymnasium as gym
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=max_steps), data_format="hdf5")
    rng = np.random.default_rng(0)
    recorded = []
    for ep in range(n_episodes):
        obs, _ = env.reset(seed=ep)
        o, a, r, te, tr = [obs], [], [], [], []
        while True:
            act = rng.uniform(-2, 2, size=1).astype(np.float32)
            obs, rew, term, trunc, _ = env.step(act)
            o.append(obs); a.append(act); r.append(rew); te.append(term); tr.append(trunc)
            if term or trunc:
                break
        recorded.append((np.array(o), np.array(a), np.array(r), np.array(te), np.array(tr)))
    env.create_dataset(dataset_id, algorithm_name="uniform")
    env.close()
    return recorded


@pytest.mark.filterwarnings("ignore::UserWarning:minari")
def test_minari_dataset_loaded_by_id_and_by_directory(monkeypatch, tmp_path):
    recorded = _collect_minari(monkeypatch, tmp_path, "wmetest/pendulum-random-v0", max_steps=12)
    for source in ("wmetest/pendulum-random-v0", tmp_path / "minari" / "wmetest" / "pendulum-random-v0"):
        d = load(source)
        assert d.size == 3 * 12 and d.num_episodes == 3 and d.obs_dim == 3 and d.act_dim == 1
        np.testing.assert_allclose(d.observations, np.concatenate([o[:-1] for o, *_ in recorded]), rtol=1e-6)
        np.testing.assert_allclose(d.next_observations, np.concatenate([o[1:] for o, *_ in recorded]), rtol=1e-6)
        np.testing.assert_allclose(d.actions, np.concatenate([a for _, a, *_ in recorded]), rtol=1e-6)
        np.testing.assert_allclose(d.rewards, np.concatenate([r for _, _, r, *_ in recorded]), rtol=1e-6)
        np.testing.assert_array_equal(d.terminals, np.zeros(36, bool))
        np.testing.assert_array_equal(d.timeouts, np.tile(np.arange(12) == 11, 3))
        np.testing.assert_allclose(d.initial_observations, np.stack([o[0] for o, *_ in recorded]), rtol=1e-6)
        assert d.metadata["minari_id"] == "wmetest/pendulum-random-v0"
        assert d.metadata["env_id"] == "Pendulum-v1"


@pytest.mark.filterwarnings("ignore::UserWarning:minari")
def test_minari_dict_observations_rejected(monkeypatch, tmp_path):
    import gymnasium as gym
    import minari

    class DictEnv(gym.Env):
        observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (2,), np.float32)})
        action_space = gym.spaces.Box(-1, 1, (1,), np.float32)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return {"x": np.zeros(2, np.float32)}, {}

        def step(self, action):
            self.t += 1
            return {"x": np.full(2, 0.1 * self.t, np.float32)}, 0.0, False, self.t >= 3, {}

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    env = minari.DataCollector(DictEnv(), data_format="hdf5")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(1, np.float32))
    env.create_dataset("dictobs-v0")
    with pytest.raises(ValueError, match="Dict observation space.*only flat Box"):
        load("dictobs-v0")


# ------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    "change, pattern",
    [
        (lambda f: f.update(actions=f["actions"][:-1]), "observations has 10 rows but actions has 9 rows"),
        (lambda f: f["rewards"].__setitem__(3, np.nan), r"dataset has 1 NaN rewards \(first at row 3\); clean the file or pass drop_invalid=True"),
        (lambda f: f["observations"].__setitem__((5, 1), np.inf), r"1 inf values in observations \(1 rows, first at row 5\)"),
        (lambda f: f["next_observations"].__setitem__((2, 0), -np.inf), r"inf values in next_observations .*first at row 2"),
        (lambda f: f.update(observations=f["observations"][:, 0]), r"observations has shape \(10,\); expected \(N, S\)"),
        (lambda f: f.update(rewards=np.zeros((10, 2), np.float32)), r"rewards has shape \(10, 2\); expected \(N,\)"),
        (lambda f: f.update(actions=np.zeros((10, 1, 1), np.float32)), r"actions has shape \(10, 1, 1\)"),
        (lambda f: f.update(next_observations=np.zeros((10, 3), np.float32)), "next_observations has 3 features per row but observations has 2"),
        (lambda f: f.update(rewards=np.array(["a"] * 10)), "rewards has non-numeric dtype <U1"),
        (lambda f: f.update(observations=np.full((10, 2), "x", dtype=object)), "observations has non-numeric dtype object"),
        (lambda f: f.update(terminals=np.full(10, 2)), r"terminals must be bool or 0/1, but has 10 other values \(first at row 0"),
        (lambda f: f.update({k: v[:0] for k, v in f.items()}), r"dataset is empty \(0 transitions\)"),
        (lambda f: f.update(timeouts=None), "missing the timeouts array"),
    ],
)
def test_dataset_validation_errors(change, pattern):
    f = raw_fields(n=10)
    change(f)
    with pytest.raises(ValueError, match=pattern):
        Dataset(**f)


def test_validation_collects_several_problems_and_coerces():
    f = raw_fields(n=10)
    f["rewards"][[4, 7]] = np.nan
    f["actions"] = f["actions"][:-2]
    with pytest.raises(wd.DatasetValidationError) as info:
        Dataset(**f)
    assert len(info.value.problems) == 2
    assert "dataset has 2 problems" in str(info.value)
    assert "2 NaN rewards (first at row 4)" in str(info.value)
    # coercion: float64 / int arrays, float flags, (N, 1) rewards
    g = raw_fields(n=4)
    d = Dataset(
        observations=g["observations"].astype(np.float64), actions=np.arange(4)[:, None],
        rewards=g["rewards"][:, None].astype(np.float64), next_observations=g["next_observations"],
        terminals=np.array([0.0, 1.0, 0.0, 0.0]), timeouts=[0, 0, 0, 1],
    )
    assert d.observations.dtype == np.float32 and d.actions.dtype == np.float32
    assert d.rewards.shape == (4,) and d.rewards.dtype == np.float32
    np.testing.assert_array_equal(d.terminals, [False, True, False, False])
    assert d.timeouts.dtype == bool


def test_file_errors(tmp_path, monkeypatch):
    f = raw_fields(n=6)
    write_h5(tmp_path / "nokey.hdf5", **{k: v for k, v in f.items() if k != "rewards"})
    with pytest.raises(ValueError, match=r"missing required key\(s\) \['rewards'\]; keys found: \['actions', 'next_observations'"):
        load(tmp_path / "nokey.hdf5")
    np.savez(tmp_path / "nokey.npz", observations=f["observations"])
    with pytest.raises(ValueError, match=r"missing required key\(s\) \['actions', 'rewards', 'terminals'\]"):
        load(tmp_path / "nokey.npz")
    (tmp_path / "data.csv").write_text("1,2,3\n")
    with pytest.raises(ValueError, match=r"unsupported file extension '.csv'"):
        load(tmp_path / "data.csv")
    (tmp_path / "broken.hdf5").write_bytes(b"not an hdf5 file")
    with pytest.raises(ValueError, match="could not read .* as HDF5"):
        load(tmp_path / "broken.hdf5")
    (tmp_path / "somedir").mkdir()
    with pytest.raises(ValueError, match="not a Minari dataset"):
        load(tmp_path / "somedir")
    monkeypatch.delenv("WME_DATA_DIR", raising=False)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    with pytest.raises(FileNotFoundError, match=r"no dataset found for 'hopper-nothing-v9'; looked for: .*Minari dataset at .*WME_DATA_DIR.*Supported formats: D4RL-layout HDF5"):
        load("hopper-nothing-v9")
    with pytest.raises(FileNotFoundError, match="missing.hdf5"):
        load(tmp_path / "missing.hdf5")


def test_wme_data_dir_name_resolution(tmp_path, monkeypatch):
    d = episodic_dataset([4, 4])
    d.save(tmp_path / "toy-random.hdf5")
    monkeypatch.setenv("WME_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    assert_same_arrays(load("toy-random"), d)


def test_drop_invalid(tmp_path):
    f = raw_fields(n=10)
    f["rewards"][2] = np.nan
    f["observations"][6, 0] = np.inf
    f["next_observations"][6, 1] = np.nan
    f["actions"][8, 0] = -np.inf
    write_h5(tmp_path / "bad.hdf5", **f)
    with pytest.raises(ValueError, match=r"1 NaN rewards \(first at row 2\)"):
        load(tmp_path / "bad.hdf5")
    with pytest.warns(DataWarning, match=r"dropped 3 of 10 rows .*first at row 2"):
        d = load(tmp_path / "bad.hdf5", drop_invalid=True)
    keep = [0, 1, 3, 4, 5, 7, 9]
    np.testing.assert_array_equal(d.observations, f["observations"][keep])
    np.testing.assert_array_equal(d.rewards, f["rewards"][keep])
    assert d.metadata["dropped_invalid_rows"] == 3


def test_inspect_path(tmp_path):
    f = raw_fields(n=10)
    f["rewards"][[1, 5]] = np.nan
    f["terminals"] = np.full(10, 3)
    write_h5(tmp_path / "bad.hdf5", **f)
    text = wd.inspect_path(tmp_path / "bad.hdf5")
    assert "validation problems (2)" in text
    assert "2 NaN rewards (first at row 1)" in text and "terminals must be bool or 0/1" in text
    write_h5(tmp_path / "nokey.hdf5", observations=f["observations"])
    assert "missing required key" in wd.inspect_path(tmp_path / "nokey.hdf5")
    assert "not found" in wd.inspect_path(tmp_path / "nothing.npz")
    good = episodic_dataset([3, 5])
    good.save(tmp_path / "good.hdf5")
    text = wd.inspect_path(tmp_path / "good.hdf5")
    assert "transitions : 8" in text and "episodes    : 2" in text


# ------------------------------------------------------------------ episodes & views
def test_episode_structure_and_returns():
    d = episodic_dataset([3, 1, 4])
    np.testing.assert_array_equal(d.episode_ends, [0, 0, 1, 1, 0, 0, 0, 1])
    np.testing.assert_array_equal(d.episode_starts, [1, 0, 0, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(d.episode_ids, [0, 0, 0, 1, 2, 2, 2, 2])
    assert d.num_episodes == 3 and len(d) == 8
    np.testing.assert_array_equal(d.episode_lengths(), [3, 1, 4])
    np.testing.assert_array_equal(d.initial_observations, [[0, 0], [1, 0], [2, 0]])
    r = d.rewards.astype(np.float64)
    expected = [r[0] + 0.5 * r[1] + 0.25 * r[2], r[3], r[4] + 0.5 * r[5] + 0.25 * r[6] + 0.125 * r[7]]
    np.testing.assert_allclose(d.episode_returns(0.5), expected, rtol=1e-6)
    np.testing.assert_allclose(d.episode_returns(), [r[:3].sum(), r[3], r[4:].sum()], rtol=1e-6)
    np.testing.assert_array_equal(d.inputs(), np.concatenate([d.observations, d.actions], 1))
    assert d.inputs().shape == (8, 3)
    # flags also end episodes even when the next observation is continuous
    e = Dataset(**{**d.as_dict(), "timeouts": np.eye(8, dtype=bool)[1]})
    np.testing.assert_array_equal(e.episode_ids, [0, 0, 1, 2, 3, 3, 3, 3])
    s = wd.summarize(d)
    assert s["episodes"] == 3 and s["length_min"] == 1 and s["length_max"] == 4
    assert s["terminals"] == 1 and s["timeouts"] == 0
    np.testing.assert_allclose(s["return_mean"], np.mean(d.episode_returns()), rtol=1e-6)


def test_subset_select_concatenate():
    d = episodic_dataset([3, 2, 4])
    sub = d.subset(np.array([0, 1, 5, 6]))
    np.testing.assert_array_equal(sub.observations, d.observations[[0, 1, 5, 6]])
    assert sub.metadata == d.metadata and sub.num_episodes == 2
    np.testing.assert_array_equal(d.subset(slice(3, 5)).observations, d.observations[3:5])
    mask = np.zeros(9, bool); mask[2] = True
    assert d.subset(mask).size == 1
    with pytest.raises(ValueError, match="out of range"):
        d.subset([9])
    sel = d.select_episodes([2, 0])
    np.testing.assert_array_equal(sel.observations, d.observations[[0, 1, 2, 5, 6, 7, 8]])
    assert sel.num_episodes == 2
    with pytest.raises(ValueError, match=r"episode ids must be in \[0, 3\)"):
        d.select_episodes([3])
    a, b = d.subset(slice(0, 5)), d.subset(slice(5, 9)).with_metadata(extra=1)
    c = Dataset.concatenate([a, b])
    assert_same_arrays(c, d)
    assert c.metadata["task"] == "toy" and "extra" not in c.metadata
    assert len(c.metadata["concatenated_from"]) == 2
    other = Dataset(**raw_fields(n=4, s=5))
    with pytest.raises(ValueError, match="obs_dim 5"):
        Dataset.concatenate([d, other])
    with pytest.raises(ValueError, match="at least one"):
        Dataset.concatenate([])
    assert d.with_metadata(x=2).metadata == {"task": "toy", "x": 2} and d.metadata == {"task": "toy"}


def test_split_by_episodes():
    lengths = list(np.random.default_rng(1).integers(1, 30, size=40))
    d = episodic_dataset(lengths)
    train, hold = d.split_by_episodes(0.2, seed=3)
    assert train.size + hold.size == d.size
    assert hold.size >= round(0.2 * d.size)
    tr_eps, ho_eps = set(train.observations[:, 0]), set(hold.observations[:, 0])
    assert not tr_eps & ho_eps and len(tr_eps | ho_eps) == 40
    # every episode is complete in its part
    for part, eps in ((train, tr_eps), (hold, ho_eps)):
        assert part.num_episodes == len(eps)
        np.testing.assert_array_equal(
            np.sort(part.episode_lengths()), np.sort([lengths[int(e)] for e in eps])
        )
    # deterministic for the seed
    train2, hold2 = d.split_by_episodes(0.2, seed=3)
    assert_same_arrays(hold, hold2)
    _, hold3 = d.split_by_episodes(0.2, seed=4)
    assert set(hold3.observations[:, 0]) != ho_eps
    with pytest.raises(ValueError, match="holdout_fraction must be in"):
        d.split_by_episodes(0.0)
    with pytest.raises(ValueError, match="would take all 2 episodes"):
        episodic_dataset([5, 5]).split_by_episodes(0.9)
    # one episode: random row split with a warning
    single = episodic_dataset([20])
    with pytest.warns(DataWarning, match="random row split"):
        tr, ho = single.split_by_episodes(0.25, seed=0)
    assert (tr.size, ho.size) == (15, 5)
    assert sorted(np.concatenate([tr.observations[:, 1], ho.observations[:, 1]])) == list(range(20))
    with pytest.warns(DataWarning), pytest.raises(ValueError, match="empty"):
        episodic_dataset([3]).split_by_episodes(0.1)


# ------------------------------------------------------------------------ collection
def _hopper_healthy(obs):
    """Hopper-v5 default health rule on observations (z, angle, then the rest)."""
    z, angle, rest = obs[:, 0], obs[:, 1], obs[:, 1:]
    return (z > 0.7) & (np.abs(angle) < 0.2) & np.all(np.abs(rest) < 100, axis=1)


def test_collect_random_hopper_deterministic_and_flags():
    d = wd.collect_random("Hopper-v5", 1500, seed=0)
    d2 = wd.collect_random("Hopper-v5", 1500, seed=0)
    d3 = wd.collect_random("Hopper-v5", 1500, seed=1)
    assert_same_arrays(d, d2)
    assert not np.array_equal(d.observations, d3.observations)
    assert d.size == 1500 and d.obs_dim == 11 and d.act_dim == 3
    assert np.all(np.abs(d.actions) <= 1.0)
    assert d.metadata["env_id"] == "Hopper-v5" and d.metadata["policy"] == "uniform_random"
    # every episode end carries a flag, and flags only at ends
    np.testing.assert_array_equal(d.episode_ends, d.terminals | d.timeouts)
    # within an episode the data is continuous
    inner = ~d.episode_ends[:-1]
    np.testing.assert_array_equal(d.next_observations[:-1][inner], d.observations[1:][inner])
    # terminal exactly when the next state is unhealthy (random Hopper falls quickly)
    assert d.terminals.sum() > 20
    np.testing.assert_array_equal(d.terminals, ~_hopper_healthy(d.next_observations))
    # resets start near the default pose (z = 1.25, noise 5e-3)
    assert np.all(np.abs(d.initial_observations[:, 0] - 1.25) <= 5e-3 + 1e-6)


def test_collect_time_limit_and_generic_policy():
    import gymnasium as gym

    d = wd.collect_random("Pendulum-v1", 70, seed=2, max_episode_steps=20)
    np.testing.assert_array_equal(d.episode_lengths(), [20, 20, 20, 10])
    np.testing.assert_array_equal(np.flatnonzero(d.timeouts), [19, 39, 59, 69])
    assert not d.terminals.any() and d.metadata["max_episode_steps"] == 20
    env = gym.make("Pendulum-v1", max_episode_steps=50)
    zero = wd.collect(env, lambda obs, rng: np.zeros(1, np.float32), 30, seed=5)
    np.testing.assert_array_equal(zero.actions, np.zeros((30, 1)))
    # Pendulum reward at zero torque: -(th^2 + 0.1 thdot^2), th from obs (cos, sin)
    th = np.arctan2(zero.observations[:, 1], zero.observations[:, 0])
    np.testing.assert_allclose(zero.rewards, -(th ** 2 + 0.1 * zero.observations[:, 2] ** 2), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="num_transitions must be positive"):
        wd.collect(env, lambda obs, rng: np.zeros(1), 0)


def test_package_exports():
    """The public names are exactly __all__, each the object of its defining module (a star import
    fails on a name in __all__ that the package does not define)."""
    import importlib

    # the submodules by name (wme.data.collect the attribute is the function, not the module)
    collect, dataset, loaders, normalizer, summary, validation = (
        importlib.import_module(f"wme.data.{m}") for m in ("collect", "dataset", "loaders", "normalizer", "summary",
                                                           "validation"))
    expected = {"Dataset": dataset.Dataset, "DataWarning": dataset.DataWarning,
                "DatasetValidationError": validation.DatasetValidationError, "Normalizer": normalizer.Normalizer,
                "collect": collect.collect, "collect_random": collect.collect_random,
                "derive_next_observations": loaders.derive_next_observations, "fetch_minari": loaders.fetch_minari,
                "format_summary": summary.format_summary,
                "inspect_path": summary.inspect_path, "load": loaders.load, "summarize": summary.summarize}
    assert sorted(wd.__all__) == sorted(expected)
    ns = {}
    exec("from wme.data import *", ns)
    assert {k: v for k, v in ns.items() if not k.startswith("__")} == expected
    assert issubclass(wd.DatasetValidationError, ValueError) and issubclass(wd.DataWarning, Warning)
