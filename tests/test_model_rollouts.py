"""Samples of d_theta^pi in a fitted pendulum model (wme.algorithms.model_rollouts.simulate_state_actions):
several draws per restart chain (num_chains, stride) against one draw per chain."""

import jax
import numpy as np
import pytest
from scipy import stats

from wme import models
from wme.algorithms.model_rollouts import simulate_state_actions
from wme.envs import evaluation_initial_states, generate_offline_dataset, make_swing_up_policy, pendulum_reward


@pytest.fixture(scope="module")
def model_and_policy():
    data = generate_offline_dataset(seed=0)
    model, _ = models.fit(jax.random.PRNGKey(0), data, models.pendulum_model_config(max_epochs=50))
    return model, make_swing_up_policy(0.0)


def test_draws_per_chain_sample_the_same_law(model_and_policy):
    """4,000 draws from 200 chains x 20 draws 10 steps apart have the law of 4,000 independent chains'
    draws (two-sample Kolmogorov-Smirnov per coordinate; the test fails for draws from rho itself, which
    has another law); a number of draws that is not a multiple of the chains is cut from the last round."""
    model, policy = model_and_policy
    kw = dict(gamma=0.99, num_samples=4000, reward_fn=pendulum_reward)
    one = simulate_state_actions(model, jax.random.PRNGKey(1), policy, evaluation_initial_states, **kw)
    many = simulate_state_actions(model, jax.random.PRNGKey(2), policy, evaluation_initial_states, num_chains=200,
                                  stride=10, **kw)
    assert one.shape == many.shape == (4000, 3)
    for j in range(3):
        assert stats.ks_2samp(one[:, j], many[:, j]).pvalue > 1e-3, j
    start = np.asarray(evaluation_initial_states(jax.random.PRNGKey(3), 4000))
    assert stats.ks_2samp(one[:, 0], start[:, 0]).pvalue < 1e-6  # the KS test can fail
    odd = simulate_state_actions(model, jax.random.PRNGKey(2), policy, evaluation_initial_states, num_chains=200,
                                 stride=1, **{**kw, "num_samples": 4001})
    assert odd.shape == (4001, 3)  # ceil(4001 / 200) = 21 draws per chain, the first 4001 rows kept
    with pytest.raises(ValueError, match="stride"):
        simulate_state_actions(model, jax.random.PRNGKey(2), policy, evaluation_initial_states, num_chains=200,
                               stride=0, **kw)
