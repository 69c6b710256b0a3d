"""Algorithm 3 on the paper's pendulum: the task's facts (gym id, torque box, no normalised score), its
known reward in every model rollout of a model that does not learn the reward, and a smoke run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme import models as wmodels
from wme.agents.sac import init_state, make_spec
from wme.algorithms import optimization as O
from wme.algorithms.optimization import tasks
from wme.algorithms.optimization.returns import simulated_evaluation
from wme.envs.pendulum import ENV_ID, MAX_TORQUE, generate_offline_dataset, pendulum_reward


def test_task_facts():
    assert tasks.resolve_task(None, {"task": "pendulum"}, "x") == "pendulum"
    assert tasks.resolve_task(None, {}, "/data/hopper-medium.hdf5") == "hopper"
    with pytest.raises(ValueError, match="cannot tell the task"):
        tasks.resolve_task(None, {}, "mystery.npz")
    assert tasks.gym_id("pendulum") == ENV_ID and tasks.gym_id("hopper") == "Hopper-v5"
    low, high = tasks.action_bounds("pendulum")
    assert low.tolist() == [-MAX_TORQUE] and high.tolist() == [MAX_TORQUE]
    assert tasks.normalized_score("pendulum", -10.0) is None
    assert tasks.normalized_score("hopper", 3234.3) == pytest.approx(100.0)
    assert tasks.known_reward_fn("pendulum") is pendulum_reward and tasks.known_reward_fn("hopper") is None


def test_model_rollouts_use_the_known_reward_exactly():
    """With reward_fn = -1 per step every counted step earns exactly -1: returns == -lengths."""
    data = generate_offline_dataset(seed=0, num_episodes=2)
    cfg = O.optimization_preset("smoke", model=wmodels.pendulum_model_config(max_epochs=5),
                                eval_max_episode_steps=30, sim_eval_episodes=6)
    model, _ = wmodels.fit(jax.random.PRNGKey(0), data, cfg.model)
    spec = make_spec(2, *tasks.action_bounds("pendulum"), cfg.sac)
    params = init_state(jax.random.PRNGKey(1), spec).actor_params
    minus_one = lambda s, a: -jnp.ones(s.shape[:-1])  # noqa: E731
    ev = simulated_evaluation(jax.random.PRNGKey(2), model, params, spec, data.initial_observations, cfg,
                              reward_fn=minus_one)
    np.testing.assert_array_equal(ev["returns"], -ev["lengths"].astype(np.float32))
    assert ev["lengths"].max() > 0
    with pytest.raises(ValueError, match="does not learn the reward"):
        simulated_evaluation(jax.random.PRNGKey(2), model, params, spec, data.initial_observations, cfg)


@pytest.mark.slow
def test_algorithm3_smoke_run_on_the_pendulum(tmp_path):
    data = generate_offline_dataset(seed=0, num_episodes=2)
    cfg = O.optimization_preset("smoke", alpha=0.2, gamma=0.99, model=wmodels.pendulum_model_config(max_epochs=20),
                                max_episode_steps=50, eval_max_episode_steps=50, divergence_factor=None)
    res = O.optimize(0, data, task="pendulum", config=cfg, out_dir=str(tmp_path / "run"), progress=False)
    s = res.summary
    assert s["task"] == "pendulum" and s["normalized_score"] is None
    assert np.isfinite(s["return_mean"]) and np.isfinite(s["discounted_return_mean"])
    assert s["return_mean"] <= 0 and len(s["curves"]) == cfg.num_iterations
    assert (tmp_path / "run" / "summary.json").is_file() and (tmp_path / "run" / "fig2.png").is_file()
    hopper_cfg = O.optimization_preset("smoke", model=wmodels.pendulum_model_config(max_epochs=2))
    with pytest.raises(ValueError, match="needs a task with a known reward"):
        O.optimize(0, data, task="hopper", config=hopper_cfg, progress=False)
