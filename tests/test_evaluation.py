"""Policy evaluation routine (ERM, Algorithm 2, Algorithm 1) on the paper's pendulum."""

import dataclasses

import jax
import numpy as np
import pytest

from wme import models, ratio
from wme.algorithms import EvaluationConfig, evaluate
from wme.envs import evaluation_initial_states, generate_offline_dataset, make_swing_up_policy, pendulum_reward

SMOKE = EvaluationConfig(num_iterations=2, refit_max_epochs=40, eval_episodes=64, num_sim_samples=300,
                         lsdg_num_chains=64, lsdg_num_steps=50, full_refit_max_epochs=20)
MODEL = models.pendulum_model_config(max_epochs=300)
RATIO = ratio.RatioConfig(max_epochs=30)


def _reward(s, a):
    return pendulum_reward(s, a)


@pytest.fixture(scope="module")
def setup():
    policy = make_swing_up_policy(0.0)
    data = generate_offline_dataset(seed=0)
    erm = evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE,
                   model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method="erm")
    return policy, data, erm


def _leaves(m):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(m.params)]


@pytest.mark.parametrize("method", ["simplified", "full"])
def test_alpha_zero_returns_exactly_the_erm_model(setup, method):
    policy, data, erm = setup
    res = evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE,
                   model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method=method, alpha=0.0)
    for a, b in zip(_leaves(res.model), _leaves(erm.model)):
        np.testing.assert_array_equal(a, b)
    assert res.estimate == erm.estimate
    assert all(h["ess"] == 1.0 for h in res.history)


def test_simplified_history_and_weights(setup):
    policy, data, erm = setup
    res = evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, config=SMOKE,
                   model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method="simplified",
                   erm_model=erm.model)
    assert len(res.history) == SMOKE.num_iterations + 1
    for h in res.history:
        for k in ("estimate", "standard_error", "weighted_loss", "nll", "ess", "max_weight"):
            assert np.isfinite(h[k]), (k, h)
        assert 0 < h["ess"] <= 1
    np.testing.assert_allclose(np.mean(res.weights), 1.0, rtol=1e-5)
    assert res.history[0]["estimate"] == pytest.approx(
        evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, config=SMOKE, model_config=MODEL,
                 reward_fn=_reward, method="erm", erm_model=erm.model).estimate)
    # the weighted re-fit actually changes the model
    assert any(np.max(np.abs(a - b)) > 1e-4 for a, b in zip(_leaves(res.checkpoint_models[1]), _leaves(erm.model)))
    sel = int(np.argmin([h["weighted_loss"] for h in res.history]))
    assert res.selected_iteration == sel


def test_full_runs_and_refuses_large_models(setup):
    policy, data, erm = setup
    res = evaluate(jax.random.PRNGKey(2), data, policy, evaluation_initial_states, config=SMOKE,
                   model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method="full", erm_model=erm.model)
    assert all(np.isfinite(h["lsdg_coef_norm"]) for h in res.history[:-1])
    big = models.pendulum_model_config(hidden_sizes=(256, 256), max_epochs=1)
    with pytest.raises(ValueError, match=r"at most max_full_params=20000 parameters .* this model has \d+"):
        evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE, model_config=big,
                 reward_fn=_reward, method="full")
    ens = models.pendulum_model_config(num_members=2, num_elites=2, max_epochs=1)
    with pytest.raises(ValueError, match="one-member model"):
        evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE, model_config=ens,
                 reward_fn=_reward, method="full")


def test_bad_arguments(setup):
    policy, data, erm = setup
    with pytest.raises(ValueError, match="unknown evaluation method"):
        evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE, reward_fn=_reward,
                 model_config=MODEL, method="nope")
    with pytest.raises(ValueError, match="reward_fn"):
        evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE, model_config=MODEL)
