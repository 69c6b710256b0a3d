"""collect_parallel: K lockstepped environments equal K sequential collections of their shares."""

import gymnasium as gym
import numpy as np
import pytest

from wme.data.collect import collect, collect_parallel


def _policy(obs):  # deterministic, depends on the state
    obs = np.asarray(obs, np.float32)  # collect passes the env's float64, collect_parallel float32
    return np.tanh(obs[..., :3] - 0.1 * obs[..., 3:6])


def test_blocks_equal_sequential_collections():
    make = lambda: gym.make("Hopper-v5", max_episode_steps=60)  # noqa: E731 - short episodes: several resets
    n, k, seed = 250, 4, 3
    par = collect_parallel(make, lambda obs, t: _policy(obs), n, seed=seed, num_envs=k)
    assert par.size == n and par.metadata["rollout_envs"] == k
    start = 0
    for i in range(k):
        q = n // k + (1 if i < n % k else 0)
        env = make()
        seq = collect(env, lambda obs, rng: _policy(obs), q, seed=seed + i)
        env.close()
        for f in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts"):
            np.testing.assert_array_equal(getattr(par, f)[start:start + q], getattr(seq, f), err_msg=f"env {i} {f}")
        start += q
    # every env's block ends in a flag, so episodes never run across blocks
    assert par.num_episodes >= k


def test_bad_arguments():
    make = lambda: gym.make("Hopper-v5")  # noqa: E731
    with pytest.raises(ValueError, match="num_transitions must be positive"):
        collect_parallel(make, lambda o, t: _policy(o), 0)
    with pytest.raises(ValueError, match="num_envs must be positive"):
        collect_parallel(make, lambda o, t: _policy(o), 10, num_envs=0)
    with pytest.raises(ValueError, match="returned actions of size 2"):
        collect_parallel(make, lambda o, t: o[:, :2], 10, num_envs=2)


def test_rollout_env_count_keeps_cut_episodes_rare():
    from wme.datasets.build import rollout_envs

    assert [rollout_envs(n) for n in (400, 20_000, 99_999, 200_000, 1_000_000, 10**7)] == [1, 1, 1, 4, 16, 16]
