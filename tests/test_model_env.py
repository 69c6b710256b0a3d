"""Tests of wme.model_env (wme.envs.ModelEnv): a fitted ensemble as a gymnasium env and as a
functional JAX env: gymnasium's checker, exactness against the model's own step, the termination,
divergence, penalised-reward and time-limit rules, seeding, loading from `wme model fit` and
`wme train` run directories, SB3 SAC in the env, and vmapped episodes."""

import json
import sys

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from wme import models
from wme import rollout as wrollout
from wme.data import Dataset
from wme.data.normalizer import Normalizer
from wme.envs import FunctionalModelEnv, ModelEnv
from wme.envs.termination import get_termination_fn
from wme.model_env import _jit_step, task_action_bounds
from wme.models import error_model as werr
from wme.rundir import CorruptRunError, publish_stage

S, A = 11, 3  # Hopper's observation and action dims
TINY = models.EnsembleConfig(num_members=2, num_elites=2, hidden_sizes=(16, 16), activation="tanh",
                             batch_size=64, max_epochs=5, patience=5)
HOPPER = get_termination_fn("hopper")


def _hopper_like(n=300, episode=50, seed=0) -> Dataset:
    """Random Hopper-shaped rows: torso height ~1.25, angle ~0 (healthy), episodes of ``episode`` rows."""
    rng = np.random.default_rng(seed)
    obs = (0.3 * rng.normal(size=(n, S))).astype(np.float32)
    obs[:, 0] += 1.25
    obs[:, 1] *= 0.1
    act = rng.uniform(-1, 1, size=(n, A)).astype(np.float32)
    nxt = (obs + 0.01 * rng.normal(size=obs.shape)).astype(np.float32)
    rew = (1.0 + 0.1 * rng.normal(size=n)).astype(np.float32)
    timeouts = (np.arange(n) % episode) == episode - 1
    return Dataset(obs, act, rew, nxt, np.zeros(n, bool), timeouts, metadata={"task": "hopper"})


@pytest.fixture(scope="module")
def data():
    return _hopper_like()


@pytest.fixture(scope="module")
def model(data):
    """A freshly initialised 2-member (16, 16) ensemble with normalisers fitted to ``data`` (a fit only
    costs compile time here: the env's semantics do not depend on the parameters' values)."""
    from wme.models.ensemble import make_targets

    targets = make_targets(TINY, data.observations, data.next_observations, data.rewards)
    return models.init_ensemble(jax.random.PRNGKey(0), S, A, TINY, input_norm=Normalizer.fit(data.inputs()),
                                target_norm=Normalizer.fit(np.asarray(targets)))


@pytest.fixture(scope="module")
def error_model(model, data):
    cfg = werr.ErrorModelConfig(hidden_sizes=(8,), max_epochs=2, batch_size=128)
    return werr.fit_error_model(jax.random.PRNGKey(1), data.inputs(), werr.dataset_nll(model, data), cfg)[0]


def _shift_model(delta, reward=1.0):
    """A model whose every member predicts s' = s + delta and r = reward (up to 1e-6 x the net's output)."""
    m = models.init_ensemble(jax.random.PRNGKey(3), S, A, TINY)
    mean = jnp.concatenate([jnp.array([reward], jnp.float32), jnp.broadcast_to(jnp.float32(delta), (S,))])
    return m.replace(target_norm=Normalizer(mean=mean, std=jnp.full(S + 1, 1e-6, jnp.float32)))


def _healthy(z=1.25):
    s = np.zeros(S, np.float32)
    s[0] = z
    return s


@pytest.mark.filterwarnings("ignore:.*Box observation space m.*:UserWarning")  # unbounded by design
def test_gymnasium_env_checker_passes(model, data):
    env = ModelEnv(model, data.initial_observations, -1.0, 1.0, termination_fn=HOPPER,
                   state_bounds=wrollout.divergence_bounds(data.observations, 1.0))
    check_env(env, skip_render_check=True)
    assert env.observation_space.dtype == np.float32 and env.observation_space.shape == (S,)
    assert env.action_space.shape == (A,) and np.all(env.action_space.high == 1.0)


def test_a_step_is_the_models_own_prediction_for_the_documented_key(model, data):
    env = ModelEnv(model, data.initial_observations, -1.0, 1.0)
    key = jax.random.PRNGKey(7)
    s0 = data.observations[10]
    a = np.array([0.3, -0.5, 0.9], np.float32)
    obs, _ = env.reset(options={"key": key, "state": s0})
    np.testing.assert_array_equal(obs, s0)
    key, _ = jax.random.split(key)  # the reset's draw
    step_fn = jax.jit(models.make_step_fn(model))
    for _ in range(3):
        key, k = jax.random.split(key)
        want_obs, want_r = step_fn(jnp.asarray(obs)[None], jnp.asarray(a)[None], k)
        obs, r, term, trunc, info = env.step(a)
        np.testing.assert_allclose(obs, np.asarray(want_obs[0]), rtol=1e-6, atol=1e-6)
        assert r == pytest.approx(float(want_r[0]), rel=1e-6, abs=1e-6)
        assert info["model_reward"] == pytest.approx(r) and info["penalty"] == 0.0
        assert not (term or trunc or info["diverged"])
        if _ == 0:
            compiled = _jit_step._cache_size()
    assert _jit_step._cache_size() == compiled  # one compiled step, reused by every call
    # the start state is a uniform draw of the dataset's episode starts
    starts = {tuple(s) for s in data.initial_observations}
    assert all(tuple(env.reset(seed=i)[0]) in starts for i in range(5))


def test_hopper_termination_rule_ends_the_episode_and_keeps_the_reward(data):
    fall = ModelEnv(_shift_model(np.r_[-1.0, np.zeros(S - 1)], reward=2.0), data.initial_observations,
                    -1.0, 1.0, termination_fn=HOPPER)
    obs, _ = fall.reset(seed=0, options={"state": _healthy()})
    obs, r, term, trunc, info = fall.step(np.zeros(A, np.float32))
    assert term and not trunc and info["terminated_by_rule"] and not info["diverged"]
    assert obs[0] == pytest.approx(0.25, abs=1e-4) and r == pytest.approx(2.0, abs=1e-4)
    with pytest.raises(gymnasium.error.ResetNeeded):
        fall.step(np.zeros(A, np.float32))
    stay = ModelEnv(_shift_model(0.0), data.initial_observations, -1.0, 1.0, termination_fn=HOPPER)
    stay.reset(seed=0, options={"state": _healthy()})
    assert not stay.step(np.zeros(A, np.float32))[2]


def test_leaving_the_divergence_box_or_a_non_finite_state_ends_with_reward_zero(data):
    box = (np.full(S, -1.0), np.full(S, 2.0))
    env = ModelEnv(_shift_model(np.r_[0.6, np.zeros(S - 1)], reward=3.0), data.initial_observations, -1.0, 1.0,
                   termination_fn=HOPPER, state_bounds=box)
    s0 = _healthy(1.0)
    env.reset(seed=0, options={"state": s0})
    obs, r, term, trunc, info = env.step(np.zeros(A, np.float32))  # z = 1.6: inside the box
    assert not term and r == pytest.approx(3.0, abs=1e-4)
    obs2, r, term, trunc, info = env.step(np.zeros(A, np.float32))  # z = 2.2 > 2: diverged
    assert term and not trunc and info["diverged"] and not info["terminated_by_rule"]
    assert r == 0.0 and info["model_reward"] == 0.0
    np.testing.assert_array_equal(obs2, obs)  # the observation stays at the last state inside the box
    bad = _shift_model(0.0).replace(target_norm=Normalizer(mean=jnp.full(S + 1, jnp.nan), std=jnp.ones(S + 1)))
    env = ModelEnv(bad, data.initial_observations, -1.0, 1.0)
    env.reset(seed=0, options={"state": s0})
    obs, r, term, _, info = env.step(np.zeros(A, np.float32))
    assert term and info["diverged"] and r == 0.0 and np.all(np.isfinite(obs))
    np.testing.assert_array_equal(obs, s0)


def test_the_penalised_reward_is_the_clipped_formula(model, data, error_model):
    s0, a = data.observations[3], data.actions[3]
    c_hat = float(werr.predict_error(error_model, jnp.asarray(s0)[None], jnp.asarray(a)[None])[0])
    h_min, coef = float(error_model.h_min), 0.7
    for clip in (np.inf, 0.05):
        env = ModelEnv(model, data.initial_observations, -1.0, 1.0, error_model=error_model, penalty_coef=coef,
                       reward_clip=clip)
        env.reset(seed=1, options={"state": s0})
        _, r, _, _, info = env.step(a)
        assert info["penalty"] == pytest.approx(c_hat - h_min, rel=1e-5, abs=1e-5)
        want = float(np.clip(info["model_reward"] - coef * (c_hat - h_min), -clip, clip))
        assert r == pytest.approx(want, rel=1e-5, abs=1e-5)
    # an explicit h_min replaces c_hat's own h_hat_min
    env = ModelEnv(model, data.initial_observations, -1.0, 1.0, error_model=error_model, penalty_coef=coef, h_min=-2.0)
    env.reset(seed=1, options={"state": s0})
    _, r, _, _, info = env.step(a)
    assert r == pytest.approx(info["model_reward"] - coef * (c_hat + 2.0), rel=1e-5, abs=1e-5)
    with pytest.raises(ValueError, match="need the error model"):
        ModelEnv(model, data.initial_observations, -1.0, 1.0, penalty_coef=1.0)


def test_time_limit_truncates_at_max_episode_steps(data):
    env = ModelEnv(_shift_model(0.0), data.initial_observations, -1.0, 1.0, max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(np.zeros(A, np.float32))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(A, np.float32))
    env.reset()
    assert env.step(np.zeros(A, np.float32))[4]["t"] == 1 and env.num_steps == 4


def test_reset_seed_fixes_the_episode(model, data):
    def episode(seed):
        env = ModelEnv(model, data.initial_observations, -1.0, 1.0)
        out = [env.reset(seed=seed)[0]]
        out += [env.step(np.full(A, 0.2, np.float32))[0] for _ in range(4)]
        return np.stack(out)

    np.testing.assert_array_equal(episode(3), episode(3))
    assert not np.array_equal(episode(3), episode(4))


def _save_dataset(data, path):
    data.save_npz(str(path))
    return str(path)


def test_from_run_loads_a_wme_model_fit_directory(tmp_path, model, data):
    path = _save_dataset(data, tmp_path / "hopper-tiny.npz")
    out = tmp_path / "fit"  # what `wme model fit PATH --out DIR` writes (running it costs ~10 s of compiling)
    models.save_model(model, str(out))
    (out / "fit.json").write_text(json.dumps({"data": path, "train_rows": data.size, "fit": {}}))
    env = ModelEnv.from_run(out)
    f = env.functional
    assert f.termination_fn is HOPPER
    np.testing.assert_array_equal(np.asarray(f.init_obs), data.initial_observations)
    low, high = wrollout.divergence_bounds(data.observations, wrollout.DEFAULT_DIVERGENCE_FACTOR,
                                           next_observations=data.next_observations)
    np.testing.assert_array_equal(np.asarray(f.state_low), low)
    np.testing.assert_array_equal(np.asarray(f.state_high), high)
    assert env.action_space.shape == (A,) and np.all(env.action_space.low == -1.0)
    assert f.error_model is None and env.max_episode_steps == 1000
    env.reset(seed=0)
    env.step(env.action_space.sample())
    with pytest.raises(ValueError, match="neither"):
        ModelEnv.from_run(tmp_path)
    low, high = task_action_bounds("Pendulum-v1")
    assert low.dtype == np.float32 and low.tolist() == [-2.5] and high.tolist() == [2.5]


def test_from_run_on_a_train_directory_uses_the_last_stage_and_its_penalty(tmp_path, model, data, error_model):
    root = tmp_path / "train"
    root.mkdir()
    path = _save_dataset(data, tmp_path / "hopper-tiny.npz")
    cfg = {"divergence_factor": 2.0, "max_abs_state": 1e10, "use_termination": True, "max_episode_steps": 50}
    (root / "config.json").write_text(json.dumps({"config": cfg, "dataset": path, "task": "hopper",
                                                  "dataset_size": data.size, "run_id": "r1"}))
    other = _shift_model(0.0)
    for i, (m, coef) in enumerate([(other, 0.1), (model, 0.25)]):
        def write(tmp, m=m, coef=coef):
            models.save_model(m, str(tmp / "model"))
            werr.save_error_model(error_model, str(tmp / "error_model"))
            (tmp / "stage.json").write_text(json.dumps({"iteration": i, "h_min": float(error_model.h_min),
                                                        "penalty_coef": coef, "reward_clip": 40.0}))
        publish_stage(root / f"iter{i}" / "stage", write, run="r1", iteration=i)
    env = ModelEnv.from_run(root)
    f = env.functional
    np.testing.assert_array_equal(np.asarray(f.model.target_norm.mean), np.asarray(model.target_norm.mean))
    assert f.error_model is not None and float(f.penalty_coef) == 0.25 and float(f.reward_clip) == 40.0
    assert float(f.max_abs_reward) == 40.0 and float(f.h_min) == float(error_model.h_min)
    assert env.max_episode_steps == 50 and f.termination_fn is HOPPER
    low, _ = wrollout.divergence_bounds(data.observations, 2.0, next_observations=data.next_observations)
    np.testing.assert_array_equal(np.asarray(f.state_low), low)
    raw = ModelEnv.from_run(root, penalized=False).functional
    assert raw.error_model is None and float(raw.penalty_coef) == 0.0 and float(raw.max_abs_reward) == 40.0
    first = ModelEnv.from_run(root, data, iteration=0).functional
    assert float(first.penalty_coef) == pytest.approx(0.1)
    assert float(first.model.target_norm.std[0]) == pytest.approx(1e-6)  # iter0's model
    (root / "iter1" / "stage" / "stage.json").write_text("{}")
    with pytest.raises(CorruptRunError, match="stage.json"):
        ModelEnv.from_run(root)
    with pytest.raises(ValueError, match="rows"):
        ModelEnv.from_run(root, _hopper_like(n=200), iteration=0)


def _sb3_env(model, data):
    return ModelEnv(model, data.initial_observations, -1.0, 1.0, termination_fn=HOPPER, max_episode_steps=40,
                    state_bounds=wrollout.divergence_bounds(data.observations, 1.0))


def test_the_model_env_steps_with_random_actions_and_resets(model, data):
    env = _sb3_env(model, data)
    env.reset(seed=0)
    ends = 0
    for _ in range(200):
        if any(env.step(env.action_space.sample())[2:4]):
            ends += 1
            env.reset()
    assert env.num_steps == 200


def test_sb3_sac_trains_in_the_model_env(model, data):
    """stable-baselines3 (in the test extra) trains SAC in the model env: gradient steps are taken and the
    actor's weights move; its deterministic actions are in the action box."""
    import torch
    from stable_baselines3 import SAC

    env = _sb3_env(model, data)
    agent = SAC("MlpPolicy", env, learning_starts=50, batch_size=32, buffer_size=500, train_freq=4, seed=0,
                device="cpu", policy_kwargs={"net_arch": [16, 16]})
    before = [p.detach().clone() for p in agent.actor.parameters()]
    agent.learn(total_timesteps=200)
    assert env.num_steps == 200 and agent.num_timesteps == 200
    # one gradient step at every train_freq-th step after learning_starts
    assert agent._n_updates == len([t for t in range(51, 201) if t % 4 == 0])
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor.parameters()))
    action, _ = agent.predict(env.reset(seed=0)[0], deterministic=True)
    assert action.shape == (A,) and np.all(np.abs(action) <= 1.0)


def test_vmapped_functional_episodes_equal_single_episodes_with_the_same_keys(model, data):
    fenv = FunctionalModelEnv.create(model, data.initial_observations, -1.0, 1.0, termination_fn=HOPPER,
                                     max_episode_steps=2)
    n = 5
    reset_keys = jax.random.split(jax.random.PRNGKey(0), n)
    step_keys = jax.random.split(jax.random.PRNGKey(1), n)
    actions = jax.random.uniform(jax.random.PRNGKey(2), (n, A), minval=-1, maxval=1)
    reset, step = jax.jit(fenv.reset), jax.jit(fenv.step, static_argnames="autoreset")
    states, obs = jax.jit(jax.vmap(fenv.reset))(reset_keys)
    batch = jax.jit(jax.vmap(fenv.step))(states, actions, step_keys)
    for i in range(n):
        st, o = reset(reset_keys[i])
        np.testing.assert_array_equal(np.asarray(obs[i]), np.asarray(o))
        one = step(st, actions[i], step_keys[i])
        for got, want in zip(jax.tree_util.tree_leaves(batch), jax.tree_util.tree_leaves(one)):
            np.testing.assert_allclose(np.asarray(got[i]), np.asarray(want), rtol=1e-6, atol=1e-6)
    # autoreset: after max_episode_steps every episode restarts from reset(split(key)[1])
    s1 = batch[0]
    s2, o2, _, _, trunc, info = jax.jit(jax.vmap(lambda s, a, k: step(s, a, k, autoreset=True)))(s1, actions, step_keys)
    ended = np.asarray(trunc) | np.asarray(info["diverged"]) | np.asarray(info["terminated_by_rule"])
    assert ended.all() and np.all(np.asarray(s2.t) == 0)
    for i in range(n):
        _, want = reset(jax.random.split(step_keys[i])[1])
        np.testing.assert_array_equal(np.asarray(o2[i]), np.asarray(want))
