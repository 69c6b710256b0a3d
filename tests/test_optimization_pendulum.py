"""Algorithm 3 on the paper's pendulum: the task's facts (gym id, torque box, no normalised score), its
known reward in every model rollout of a model that does not learn the reward, and a smoke run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme import models as wmodels
from wme.models import error_model as werr
from wme.agents.sac import init_state, make_spec
from wme.algorithms import optimization as O
from wme.algorithms.optimization import mstep as ms
from wme.algorithms.optimization import run_directory as ORD
from wme.algorithms.optimization import tasks
from wme.algorithms.optimization.returns import simulated_evaluation
from wme.envs.pendulum import ENV_ID, MAX_TORQUE, generate_offline_dataset, pendulum_reward
from wme.envs.start_states import TASK_START_SAMPLES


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


def test_start_states_of_the_task_or_of_the_data():
    """start_states="task" on the pendulum: TASK_START_SAMPLES fixed draws of (pi, 0) + N(0, 0.5^2) (not the
    random-torque logs' starts, th ~ U[-2pi, 4pi]); "data": the episode starts; refused where wme has no
    start distribution, and unknown rules refused by the config."""
    data = generate_offline_dataset(seed=0, num_episodes=3)
    np.testing.assert_array_equal(tasks.start_observations("pendulum", data, "data"), data.initial_observations)
    s0 = tasks.start_observations("pendulum", data, "task")
    assert s0.shape == (TASK_START_SAMPLES, 2) and s0.dtype == np.float32
    np.testing.assert_allclose(s0.mean(0), [np.pi, 0.0], atol=0.05)
    np.testing.assert_allclose(s0.std(0), [0.5, 0.5], rtol=0.08)
    np.testing.assert_array_equal(s0, tasks.start_observations("pendulum", data, "task"))  # fixed sample
    with pytest.raises(ValueError, match="start distribution"):
        tasks.start_observations("hopper", data, "task")
    with pytest.raises(ValueError, match="start_states must be one of"):
        O.optimization_preset("smoke", start_states="random")


def test_mstep_episodes_start_from_the_given_start_states():
    """m_step's model episodes start (and restart) from rows of init_obs: with one start state and episodes
    of 2 steps, every other stored transition starts there."""
    data = generate_offline_dataset(seed=0, num_episodes=2)
    cfg = O.optimization_preset("smoke", model=wmodels.pendulum_model_config(max_epochs=3), mstep_steps=8,
                                learning_starts=4, eval_interval=8, num_envs=3, max_episode_steps=2,
                                divergence_factor=None, sim_eval_episodes=2)
    model, _ = wmodels.fit(jax.random.PRNGKey(0), data, cfg.model)
    nll = werr.dataset_nll(model, data)
    em, _ = werr.fit_error_model(jax.random.PRNGKey(1), data.inputs(), nll, cfg.error_model)
    spec = make_spec(2, *tasks.action_bounds("pendulum"), cfg.sac)
    start = np.array([[0.25, -1.5]], np.float32)
    inp = ms.mstep_inputs(model, em, 0.0, data, cfg, reward_clip=10.0, init_obs=start)
    np.testing.assert_array_equal(np.asarray(inp.init_obs), start)
    carry = ms.init_mstep_carry(jax.random.PRNGKey(2), init_state(jax.random.PRNGKey(3), spec), spec,
                                     inp.init_obs, cfg)
    np.testing.assert_array_equal(np.asarray(carry.env_obs), np.repeat(start, 3, axis=0))
    chunks = []
    res = O.m_step(jax.random.PRNGKey(4), init_state(jax.random.PRNGKey(3), spec), spec, model, em, 0.0, data,
                   None, cfg, reward_clip=10.0, reward_fn=pendulum_reward, init_obs=start,
                   on_chunk=lambda carry, curve: chunks.append(carry))
    assert res.curve[-1]["step"] == 8
    buf, size = chunks[-1].buffer, int(chunks[-1].size)
    assert size == 8 * 3  # 8 iterations x 3 envs, none diverged
    obs = np.asarray(buf["observations"][:size]).reshape(8, 3, 2)
    np.testing.assert_array_equal(obs[0::2], np.broadcast_to(start, (4, 3, 2)))  # steps 0, 2, 4, 6: (re)starts
    assert not np.any(np.all(obs[1::2] == start, axis=-1))  # steps 1, 3, ...: moved on


def test_optimize_starts_every_model_episode_from_the_start_states_of_its_setting(monkeypatch):
    """optimize hands the E-step, the weights and the M-step the start states of ``start_states``: the
    dataset's episode starts ("data") or the task's sample ("task")."""
    from wme.algorithms.optimization import loop

    data = generate_offline_dataset(seed=0, num_episodes=2)
    seen = {}

    class Stop(Exception):
        pass

    def fake_m_step(*args, init_obs=None, **kwargs):
        seen["m_step"] = np.asarray(init_obs)
        raise Stop

    monkeypatch.setattr(loop, "m_step", fake_m_step)
    task_starts = tasks.start_observations("pendulum", data, "task")
    for rule, want in (("data", data.initial_observations), ("task", task_starts)):
        cfg = O.optimization_preset("smoke", model=wmodels.pendulum_model_config(max_epochs=3), start_states=rule,
                                    divergence_factor=None)
        with pytest.raises(Stop):
            O.optimize(0, data, task="pendulum", config=cfg, progress=False)
        np.testing.assert_array_equal(seen["m_step"], want)


@pytest.mark.slow
def test_algorithm3_smoke_run_on_the_pendulum(tmp_path):
    data = generate_offline_dataset(seed=0, num_episodes=2)
    cfg = O.optimization_preset("smoke", alpha=0.2, gamma=0.99, model=wmodels.pendulum_model_config(max_epochs=20),
                                max_episode_steps=50, eval_max_episode_steps=50, divergence_factor=None)
    res = O.optimize(0, data, task="pendulum", config=cfg, out_dir=str(tmp_path / "run"), progress=False)
    s = res.summary
    assert s["task"] == "pendulum" and s["normalized_score"] is None
    assert np.isfinite(s["return_mean"]) and np.isfinite(s["discounted_return_mean"])
    assert len(s["curves"]) == cfg.num_iterations
    assert (tmp_path / "run" / "summary.json").is_file() and (tmp_path / "run" / "fig2.png").is_file()
    # the reported score is the returned policy's, and the published policy/ is that policy: each evaluated
    # again (the final evaluation's episodes, seed 20,000 + seed) gives the summary's return
    from wme.agents.sac import load_policy
    from wme.algorithms.optimization.returns import real_returns

    again = real_returns("pendulum", res.actor_params, res.spec, cfg, cfg.final_eval_episodes, 20_000)
    assert again["mean"] == pytest.approx(s["return_mean"], rel=1e-6)
    saved = load_policy(str(tmp_path / "run" / "policy"))[2]
    assert real_returns("pendulum", saved, res.spec, cfg, cfg.final_eval_episodes, 20_000)["mean"] == \
        pytest.approx(s["return_mean"], rel=1e-6)
    hopper_cfg = O.optimization_preset("smoke", model=wmodels.pendulum_model_config(max_epochs=2))
    with pytest.raises(ValueError, match="needs a task with a known reward"):
        O.optimize(0, data, task="hopper", config=hopper_cfg, progress=False)


@pytest.mark.slow
def test_a_shared_iteration0_gives_the_run_that_computes_it(tmp_path):
    """optimize(iteration0_from=...) copies a finished run's iteration 0 when the runs differ only in alpha:
    the alpha 0.2 run that copies it from an alpha 0 run has the summary of the alpha 0.2 run that computes
    it; a source with other settings is refused; a source without a finished iteration 0 is not used."""
    data = generate_offline_dataset(seed=0, num_episodes=2)
    cfg = O.optimization_preset("smoke", gamma=0.99, model=wmodels.pendulum_model_config(max_epochs=20),
                                max_episode_steps=50, eval_max_episode_steps=50, divergence_factor=None,
                                start_states="task")
    import dataclasses

    O.optimize(0, data, task="pendulum", config=cfg, out_dir=str(tmp_path / "a0"), progress=False)
    cfg2 = dataclasses.replace(cfg, alpha=0.2)
    shared = O.optimize(0, data, task="pendulum", config=cfg2, out_dir=str(tmp_path / "a2_shared"), progress=False,
                        iteration0_from=str(tmp_path / "a0"))
    own = O.optimize(0, data, task="pendulum", config=cfg2, out_dir=str(tmp_path / "a2_own"), progress=False)
    src = str((tmp_path / "a0").resolve())
    assert shared.summary["iteration0_from"] == src and own.summary["iteration0_from"] is None
    assert ORD.without_clock(shared.summary) == ORD.without_clock(own.summary)
    assert (tmp_path / "a2_shared" / "iter1" / "stage" / "ratio.msgpack").is_file()  # its own E-step ran
    # resuming the finished shared run reads it back, with its source still recorded
    again = O.optimize(0, data, task="pendulum", config=cfg2, out_dir=str(tmp_path / "a2_shared"), progress=False,
                       iteration0_from=str(tmp_path / "a0"))
    assert again.summary["iteration0_from"] == src
    # killed after copying the stage, before the M-step: the next call finishes the copy
    import shutil

    shutil.copytree(tmp_path / "a2_shared", tmp_path / "a2_killed")
    for p in ("iter0/mstep", "iter1", "summary.json", "final_eval.json", "policy"):
        q = tmp_path / "a2_killed" / p
        shutil.rmtree(q) if q.is_dir() else q.unlink()
    resumed = O.optimize(0, data, task="pendulum", config=cfg2, out_dir=str(tmp_path / "a2_killed"), progress=False,
                         iteration0_from=str(tmp_path / "a0"))
    assert resumed.summary["iteration0_from"] == src
    assert ORD.without_clock(resumed.summary) == ORD.without_clock(own.summary)
    with pytest.raises(ValueError, match="differs in more than alpha"):
        O.optimize(1, data, task="pendulum", config=cfg2, out_dir=str(tmp_path / "other_seed"), progress=False,
                   iteration0_from=str(tmp_path / "a0"))
    lone = O.optimize(0, data, task="pendulum", config=cfg2, out_dir=str(tmp_path / "lone"), progress=False,
                      iteration0_from=str(tmp_path / "missing"))
    assert lone.summary["iteration0_from"] is None
    assert ORD.without_clock(lone.summary) == ORD.without_clock(own.summary)
