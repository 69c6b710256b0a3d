"""d3rlpy's FQE in wme (the ``wme[fqe]`` extra, installed by ``make``): the data conversion, an exact answer
on a problem whose Q function is known in closed form, the ``wme.evaluate_policy(method="fqe")`` API, and the
OPE benchmark's shipped target-policy set and its selection rule."""

import json
import shutil

import jax.numpy as jnp
import numpy as np
import pytest

import wme
from wme.baselines import FQEConfig, fqe_evaluate
from wme.baselines.fqe import to_mdp_dataset
from wme.bench.ope import targets as T
from wme.data import Dataset


def _cost_of_action_data(n_episodes=8, length=100, seed=0) -> Dataset:
    """States a random walk in [-1, 1]^2, actions uniform in [-1, 1], reward -a^2, no terminals; episodes end
    by timeouts. For a constant policy pi(s) = c the exact Q^pi(s, a) = -a^2 - gamma c^2 / (1 - gamma), so
    eta^pi = Q(s0, c) = -c^2 / (1 - gamma) whatever the start state."""
    rng = np.random.default_rng(seed)
    obs, act, nxt, to = [], [], [], []
    for _ in range(n_episodes):
        s = rng.uniform(-1, 1, 2)
        for t in range(length):
            a = rng.uniform(-1, 1, 1)
            s2 = np.clip(s + 0.1 * rng.normal(size=2), -1, 1)
            obs.append(s), act.append(a), nxt.append(s2), to.append(t == length - 1)
            s = s2
    act = np.asarray(act, np.float32)
    return Dataset(np.asarray(obs, np.float32), act, -(act[:, 0] ** 2), np.asarray(nxt, np.float32),
                   np.zeros(len(obs), bool), np.asarray(to, bool))


def _constant(c):
    return lambda obs, key: jnp.full(obs.shape[:-1] + (1,), c, jnp.float32)


def test_mdp_dataset_keeps_episodes_terminals_and_drops_the_last_row_of_truncated_episodes():
    data = _cost_of_action_data(n_episodes=3, length=10)
    term = data.terminals.copy()
    term[14] = True  # episode 2 terminates at row 14 (its 5th row): rows 15..19 become a new episode
    data = Dataset(data.observations, data.actions, data.rewards, data.next_observations, term, data.timeouts)
    mdp = to_mdp_dataset(data)
    sizes = [e.size() for e in mdp.episodes]
    assert sizes == [11, 5, 6, 11]  # a truncated episode carries its last s' as an extra row
    assert [bool(e.terminated) for e in mdp.episodes] == [False, True, False, False]
    assert mdp.transition_count == data.size  # every row is a transition, none dropped
    np.testing.assert_array_equal(mdp.episodes[1].observations, data.observations[10:15])
    np.testing.assert_array_equal(mdp.episodes[2].observations[-1], data.next_observations[19])
    picker = d3rlpy_transition_picker()
    for e, rows in ((mdp.episodes[0], range(0, 10)), (mdp.episodes[2], range(15, 20))):
        for i, n in enumerate(rows):  # d3rlpy's (s, a, r, s', terminal) = wme's row
            t = picker(e, i)
            np.testing.assert_array_equal(t.observation, data.observations[n])
            np.testing.assert_array_equal(t.action, data.actions[n])
            np.testing.assert_array_equal(t.next_observation, data.next_observations[n])
            assert float(t.reward[0]) == float(data.rewards[n]) and t.terminal == 0.0
    assert picker(mdp.episodes[1], 4).terminal == 1.0
    # episodes of one row each (e.g. shuffled rows): still every row
    shuffled = Dataset(data.observations, data.actions, data.rewards, data.next_observations,
                       np.zeros(data.size, bool), np.ones(data.size, bool))
    assert to_mdp_dataset(shuffled).transition_count == data.size


def d3rlpy_transition_picker():
    import d3rlpy

    return d3rlpy.dataset.BasicTransitionPicker()


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["jax", "d3rlpy"])
def test_fqe_matches_the_closed_form_and_moves_with_the_policy(backend):
    """gamma 0.5: eta = -c^2 / (1 - gamma) = 0 for c = 0 and -1.62 for c = 0.9 (exact, any start state)."""
    data = _cost_of_action_data()
    # 1,000 steps = 20 target updates: the error of the fixed point is below 0.5^20; seeds 0-2 land within 0.03
    cfg = FQEConfig(n_steps=1000, hidden_sizes=(32, 32), target_update_interval=50, learning_rate=1e-3,
                    batch_size=64, backend=backend, observation_scaler=None)
    got = {c: fqe_evaluate(data, _constant(c), gamma=0.5, seed=0, config=cfg) for c in (0.0, 0.9)}
    assert got[0.0].estimate == pytest.approx(0.0, abs=0.1)
    assert got[0.9].estimate == pytest.approx(-0.81 / 0.5, abs=0.15)
    r = got[0.9]
    assert r.initial_values.shape == (data.num_episodes,) and np.all(np.isfinite(r.initial_values))
    assert len(r.losses) == len(r.estimate_curve) == 10 and r.seconds > 0 and r.steps == 1000
    assert r.estimate_curve[-1] == pytest.approx(r.estimate, abs=1e-6)


def test_evaluate_policy_fqe_api_and_errors():
    data = _cost_of_action_data(n_episodes=2, length=30)
    cfg = FQEConfig(n_steps=50, hidden_sizes=(8,), observation_scaler=None)
    out = wme.evaluate_policy(data, _constant(0.5), "fqe", gamma=0.9, fqe_config=cfg)
    assert isinstance(out, wme.PolicyEvaluation) and out.method == "fqe"
    assert np.isfinite(out.estimate) and np.isfinite(out.standard_error)
    assert set(out.to_dict()) >= {"method", "estimate", "standard_error", "diagnostics"}
    assert out.diagnostics["fqe_config"]["n_steps"] == 50 and len(out.diagnostics["estimate_curve"]) == 10
    with pytest.raises(ValueError, match="method 'fqe' takes fqe_config="):
        wme.evaluate_policy(data, _constant(0.5), "fqe", num_iterations=3)
    with pytest.raises(ValueError, match="fqe_config must be a wme.baselines.FQEConfig"):
        wme.evaluate_policy(data, _constant(0.5), "fqe", fqe_config={"n_steps": 5})
    with pytest.raises(ValueError, match="actions of shape"):
        wme.evaluate_policy(data, lambda o, k: jnp.zeros(o.shape[:-1] + (3,)), "fqe", fqe_config=cfg)
    with pytest.raises(ValueError, match="positive integer"):
        FQEConfig(n_steps=0)
    with pytest.raises(ValueError, match="positive number"):
        FQEConfig(learning_rate="x")
    with pytest.raises(ValueError, match="observation_scaler"):
        FQEConfig(observation_scaler="minmax")
    scaled = wme.evaluate_policy(data, _constant(0.5), "fqe", gamma=0.9,
                                 fqe_config=FQEConfig(n_steps=50, hidden_sizes=(8,), observation_scaler="standard"))
    assert np.isfinite(scaled.estimate) and scaled.estimate != out.estimate
    with pytest.raises(ValueError, match="do not apply"):
        wme.evaluate_policy(data, _constant(0.5), "fqe", horizon=10, fqe_config=cfg)
    odd = wme.evaluate_policy(data, _constant(0.5), "fqe", gamma=0.9, fqe_config=FQEConfig(n_steps=25, hidden_sizes=(8,)))
    assert odd.diagnostics["steps"] == 30 and len(odd.diagnostics["estimate_curve"]) == 10  # 10 epochs of 3
    with pytest.raises(ValueError, match="unknown method"):
        wme.evaluate_policy(data, _constant(0.5), "fqe2")


def test_spread_over_values_hand_cases():
    # levels 0, 5, 10 of [0, 10]: nearest free candidates 0 (0.0), 2 (4.0; 6.5 is farther), 4 (10.0)
    assert T.spread_over_values([0.0, 1.0, 4.0, 6.5, 10.0], 3) == [0, 2, 4]
    # a taken candidate is not reused: both middle levels (3.33, 6.67) are nearest to 5.0 -> 5.0 then 9.0
    assert T.spread_over_values([0.0, 5.0, 9.0, 10.0], 4) == [0, 1, 2, 3]
    assert T.spread_over_values([3.0, 1.0, 2.0], 3) == [1, 2, 0]  # in increasing order of value
    with pytest.raises(ValueError, match="2 <= k <= 3"):
        T.spread_over_values([1.0, 2.0, 3.0], 4)
    with pytest.raises(ValueError, match="finite"):
        T.spread_over_values([1.0, np.nan], 2)


@pytest.mark.parametrize("task", ["hopper", "walker2d", "halfcheetah"])
def test_shipped_target_sets_are_eleven_policies_spread_over_their_values(task):
    pols = T.shipped_targets(task)  # checks every file's sha256
    assert len(pols) == 11 and len({p["name"] for p in pols}) == 11
    vals = np.array([p["screen_value"] for p in pols])
    assert np.all(np.diff(vals) >= 0)
    gaps = np.diff(vals) / (vals.max() - vals.min())
    assert gaps.max() < 0.25  # no hole of a quarter of the range (10 even gaps would be 0.1 each)
    root = T.shipped_root() / task / T.TARGETS_DIR
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    assert size < 3_500_000, f"{root} holds {size} bytes"
    from wme.agents.sac import load_policy

    act = load_policy(pols[-1]["path"], deterministic=True)[0]
    assert act(jnp.zeros((2, load_policy(pols[-1]["path"])[1].obs_dim)), None).shape[0] == 2


def test_shipped_targets_detect_a_corrupt_or_missing_policy(tmp_path, monkeypatch):
    src = T.shipped_root() / "hopper"
    dst = tmp_path / "hopper"
    shutil.copytree(src, dst)
    monkeypatch.setenv("WME_SHIPPED_POLICIES", str(tmp_path))
    name = json.loads((dst / "targets" / "targets.json").read_text())["targets"][3]["name"]
    f = dst / "targets" / name / "policy.msgpack"
    f.write_bytes(f.read_bytes()[:-4] + b"\0\0\0\0")
    with pytest.raises(ValueError, match="sha256 does not match"):
        T.shipped_targets("hopper")
    f.unlink()
    with pytest.raises(FileNotFoundError, match="missing"):
        T.shipped_targets("hopper")
    with pytest.raises(FileNotFoundError, match="no shipped OPE target set"):
        T.shipped_targets("walker2d")


def test_without_the_extra_fqe_says_how_to_get_it_and_the_model_methods_do_not_need_it(monkeypatch, tmp_path):
    import sys

    from wme.baselines import fqe as F
    from wme.bench import ope

    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # import d3rlpy -> ImportError, as without the extra
    with pytest.raises(ImportError, match=r"pip install 'wme\[fqe\]'"):
        F._import_d3rlpy()
    d3 = F.FQEConfig(n_steps=300, hidden_sizes=(32, 32), target_update_interval=20, backend="d3rlpy")
    with pytest.raises(ImportError, match="or leave fqe out of --methods"):
        ope.run_ope_benchmark(ope.ope_preset("smoke", fqe=d3), str(tmp_path), progress=False)
    with pytest.raises(ImportError, match=r"pip install 'wme\[fqe\]'"):
        F.fqe_evaluate(_cost_of_action_data(n_episodes=2, length=30), _constant(0.5), config=d3)
    # the jax backend (the default) needs no extra
    r = F.fqe_evaluate(_cost_of_action_data(n_episodes=2, length=30), _constant(0.5), gamma=0.9,
                       config=F.FQEConfig(n_steps=20, hidden_sizes=(8,)))
    assert np.isfinite(r.estimate)
    data = _cost_of_action_data(n_episodes=2, length=30)
    out = wme.evaluate_policy(data, _constant(0.5), "erm", gamma=0.9, horizon=20, eval_episodes=4, divergence_factor=None,
                              model_config=wme.models.mopo_model_config(num_members=2, num_elites=1, hidden_sizes=(8,),
                                                                        max_epochs=2))
    assert np.isfinite(out.estimate)
