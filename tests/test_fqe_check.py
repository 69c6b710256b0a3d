"""The behaviour-policy check of FQE (wme.bench.ope.fqe_check): the data's returns from the complete
episodes' starts, and FQE's estimate at the same starts."""

import numpy as np
import pytest

from wme.data import Dataset


def _data(gamma_len=(3, 5, 4)):
    """Three episodes: terminated after 3 steps, timed out at 5 (the limit), cut after 4 (the data's end)."""
    obs, rew, term, tout = [], [], [], []
    for e, n in enumerate(gamma_len):
        for t in range(n):
            obs.append([float(e), float(t)])
            rew.append(1.0 + e)
            term.append(e == 0 and t == n - 1)
            tout.append(e == 1 and t == n - 1)
    obs = np.asarray(obs, np.float32)
    nxt = obs + np.asarray([0.0, 1.0], np.float32)
    return Dataset(observations=obs, actions=np.zeros((len(obs), 1), np.float32), rewards=np.asarray(rew, np.float32),
                   next_observations=nxt, terminals=np.asarray(term), timeouts=np.asarray(tout))


def test_complete_episodes_and_the_data_return():
    from wme.bench.ope.fqe_check import complete_episodes

    d = _data()
    assert complete_episodes(d, max_steps=5).tolist() == [True, True, False]
    g = 0.9
    want = np.mean([sum(g ** t for t in range(3)) * 1.0, sum(g ** t for t in range(5)) * 2.0])
    assert np.asarray(d.episode_returns(g))[[0, 1]].mean() == pytest.approx(want, rel=1e-6)


def test_behaviour_check_compares_fqe_at_the_same_starts():
    pytest.importorskip("d3rlpy")
    import jax.numpy as jnp

    from wme.baselines.fqe import FQEConfig
    from wme.bench.ope.fqe_check import behaviour_check

    d = _data()
    res = behaviour_check(d, lambda obs, key: jnp.zeros(obs.shape[:-1] + (1,)),
                          {"raw": FQEConfig(n_steps=20, hidden_sizes=(8,), batch_size=4)}, gamma=0.9, max_steps=5)
    assert res["episodes"] == 2 and res["episodes_all"] == 3
    r = res["runs"]["raw"]
    assert r["gap"] == pytest.approx(r["estimate"] - res["data_return"])
    assert len(r["curve"]) == 10 and r["steps"] == 20
