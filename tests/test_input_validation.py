"""Early, one-message errors (issue 14): alpha / gamma of wme.evaluate_policy, EvaluationConfig /
evaluate (Algorithm 3's config: tests/test_optimization.py::test_config_validation), and policies
whose actions have the wrong shape, are not finite or leave the action bounds, in model-based
evaluation (before any model fit) and in real-environment evaluation (before any episode)."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wme
from wme import models
from wme.algorithms import EvaluationConfig, evaluate
from wme.data import Dataset
from wme.envs import evaluation_initial_states, generate_offline_dataset, pendulum_reward
from wme.eval import evaluate_policy_returns
from wme.policy_checks import BOUNDS_RTOL, check_policy_actions, probe_states

ALPHA = r"alpha must be finite and >= 0 \(0 = ERM, 1 = full weighting\), got "
GAMMA = r"gamma must be in \(0, 1\), got "


def _hopper_like(n=40, seed=0):
    """A small dataset with Hopper's dimensions (S = 11, A = 3) and task metadata."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(scale=0.1, size=(n, 11)).astype(np.float32)
    obs[:, 0] += 1.25
    nxt = obs + rng.normal(scale=0.01, size=obs.shape).astype(np.float32)
    timeouts = np.zeros(n, bool)
    timeouts[9::10] = True
    return Dataset(obs, rng.uniform(-1, 1, size=(n, 3)).astype(np.float32), rng.normal(size=n).astype(np.float32),
                   nxt, np.zeros(n, bool), timeouts, metadata={"task": "hopper"})


@pytest.fixture
def no_fit(monkeypatch):
    """Any model fit raises: a check that passes lets evaluation reach the fit and see this error."""

    def boom(*args, **kwargs):
        raise RuntimeError("model fit reached")

    monkeypatch.setattr(models, "fit", boom)


def _actions(value, a=3):
    return lambda obs, key: jnp.full(obs.shape[:-1] + (a,), value, jnp.float32)


@pytest.mark.parametrize("alpha", [-0.1, float("nan"), float("inf")])
def test_bad_alpha_is_refused_before_loading_the_data(alpha):
    # the dataset path does not exist: the alpha check comes first
    with pytest.raises(ValueError, match=ALPHA):
        wme.evaluate_policy("no/such/dataset.hdf5", _actions(0.0), "simplified", alpha=alpha)
    with pytest.raises(ValueError, match=ALPHA):
        EvaluationConfig(alpha=alpha)


@pytest.mark.parametrize("gamma", [0.0, 1.0, 1.5, -0.5, float("nan")])
def test_bad_gamma_is_refused_before_loading_the_data(gamma):
    with pytest.raises(ValueError, match=GAMMA):
        wme.evaluate_policy("no/such/dataset.hdf5", _actions(0.0), "erm", gamma=gamma)
    with pytest.raises(ValueError, match=GAMMA):
        EvaluationConfig(gamma=gamma)


def test_evaluate_checks_overrides_and_policy_before_any_fit(no_fit):
    data = generate_offline_dataset(seed=0, num_episodes=2)
    policy = _actions(0.5, 1)
    kw = dict(model_config=models.pendulum_model_config(max_epochs=1), reward_fn=pendulum_reward)
    with pytest.raises(ValueError, match=GAMMA + "1.0"):
        evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, gamma=1.0, **kw)
    with pytest.raises(ValueError, match=ALPHA + "-1"):
        evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=EvaluationConfig(), alpha=-1,
                 **kw)
    # the pendulum's actions are (B, 1): (B,) and (B, 2) are refused, naming both shapes
    with pytest.raises(ValueError, match=r"policy returns actions of shape \(8,\), expected \(8, 1\)"):
        evaluate(jax.random.PRNGKey(0), data, lambda o, k: jnp.zeros(o.shape[:-1]), evaluation_initial_states, **kw)
    with pytest.raises(ValueError, match=r"policy returns actions of shape \(8, 2\), expected \(8, 1\)"):
        evaluate(jax.random.PRNGKey(0), data, _actions(0.0, 2), evaluation_initial_states, **kw)
    with pytest.raises(ValueError, match=r"policy returns non-finite actions \(NaN or inf\) on 8 dataset states"):
        evaluate(jax.random.PRNGKey(0), data, _actions(np.nan, 1), evaluation_initial_states, **kw)
    # bounds are checked when given (no task name: none in the message)
    with pytest.raises(ValueError, match=r"leave the action bounds \[-2.5, 2.5\] \(max \|a\| = 3 on 8 dataset"):
        evaluate(jax.random.PRNGKey(0), data, _actions(-3.0, 1), evaluation_initial_states, action_bounds=(-2.5, 2.5),
                 **kw)
    # a valid policy passes every check and reaches the (patched) fit
    with pytest.raises(RuntimeError, match="model fit reached"):
        evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, action_bounds=(-2.5, 2.5), **kw)


def test_evaluate_policy_refuses_actions_outside_the_task_bounds(no_fit):
    data = _hopper_like()
    with pytest.raises(ValueError, match=r"policy actions leave the action bounds \[-1, 1\] of hopper "
                                         r"\(max \|a\| = 1.5 on 8 dataset states\)"):
        wme.evaluate_policy(data, _actions(1.5), "erm")
    with pytest.raises(ValueError, match=r"leave the action bounds \[-1, 1\] of hopper \(max \|a\| = 1.001"):
        wme.evaluate_policy(data, _actions(-1.001), "erm")
    with pytest.raises(ValueError, match=r"policy returns actions of shape \(8, 6\), expected \(8, 3\)"):
        wme.evaluate_policy(data, _actions(0.0, 6), "erm")
    # float round-off at the bound is accepted: the policy reaches the fit
    for edge in (1.0, 1.0 + 0.5 * BOUNDS_RTOL, -1.0 - 0.5 * BOUNDS_RTOL):
        with pytest.raises(RuntimeError, match="model fit reached"):
            wme.evaluate_policy(data, _actions(edge), "erm")
    # without a task (pendulum data) only the shape is checked
    pend = generate_offline_dataset(seed=0, num_episodes=2)
    with pytest.raises(RuntimeError, match="model fit reached"):
        wme.evaluate_policy(pend, _actions(7.0, 1), "erm")


def test_probe_states_spread_over_the_dataset():
    obs = np.arange(100, dtype=np.float32).reshape(50, 2)
    np.testing.assert_array_equal(probe_states(obs, 3), obs[[0, 24, 49]])
    np.testing.assert_array_equal(probe_states(obs[:2], 8), obs[:2])
    with pytest.raises(ValueError, match=r"need observations of shape \(N, S\) with N >= 1"):
        probe_states(obs[:0])
    # per-dimension bounds are printed per dimension
    with pytest.raises(ValueError, match=r"action bounds \[\[-1, -2\], \[1, 2\]\] \(max \|a\| = 1.5"):
        check_policy_actions(_actions(1.5, 2), obs[:4], 2, (np.array([-1.0, -2.0]), np.array([1.0, 2.0])))
    assert check_policy_actions(_actions(1.5, 2), obs[:4], 2, ([-2, -2], [2, 2])).shape == (4, 2)


class _CountSteps(gym.Wrapper):
    def __init__(self, env):
        super().__init__(env)
        self.steps = 0

    def step(self, action):
        self.steps += 1
        return self.env.step(action)


def test_real_env_evaluation_checks_the_policy_before_any_episode():
    env = _CountSteps(gym.make("Pendulum-v1", max_episode_steps=5))
    with pytest.raises(ValueError, match=r"policy returns actions of shape \(2,\), expected \(1,\) \(probed on one"):
        evaluate_policy_returns(env, lambda obs, key: jnp.zeros(2), episodes=2)
    with pytest.raises(ValueError, match=r"policy actions leave the action bounds \[-2, 2\] of Pendulum-v1 "
                                         r"\(max \|a\| = 2.5 on one state\)"):
        evaluate_policy_returns(env, lambda obs, key: jnp.full(1, 2.5), episodes=2)
    with pytest.raises(ValueError, match="non-finite actions"):
        evaluate_policy_returns(env, lambda obs, key: jnp.full(1, jnp.inf), episodes=2)
    assert env.steps == 0
    # a valid policy: the probe takes no step, the episodes run as before
    out = evaluate_policy_returns(env, lambda obs, key: jnp.full(1, 2.0), episodes=2)
    assert out["lengths"] == [5, 5] and env.steps == 10
    with pytest.raises(ValueError, match=r"of Hopper-v5 \(max \|a\| = 1.2 on one state\)"):
        evaluate_policy_returns("Hopper-v5", lambda obs, key: jnp.full(3, 1.2), episodes=1, max_episode_steps=3)
