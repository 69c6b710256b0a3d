"""Algorithm 3 (policy optimisation by weighted model estimation, method.md [M12]) at smoke scale: the run
directory and summary, alpha = 0 vs alpha > 0, the b_hat / h_min / penalised-reward formulas, the
termination rule in model episodes, resuming, the D4RL grid report and the CLI."""

import dataclasses
import json
import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme import models as wmodels
from wme.agents.sac import init_state, load_policy
from wme.algorithms import optimization as O
from wme.algorithms.optimization import mstep as OM
from wme.algorithms.optimization import run_directory as ORD
from wme.rollout import uniform_start_sampler
from wme.bench import d4rl as D
from wme.data import load
from wme.datasets import build_dataset
from wme.envs.termination import get_termination_fn
from wme.eval import normalized_score
from wme.models import error_model as E

SEED = 1
ALPHAS = (0.0, 0.2)


@pytest.fixture(scope="module")
def grid(tmp_path_factory, smoke_cache):
    """A smoke hopper-medium dataset and the smoke grid {alpha 0, 0.2} x {seed 1} (both full runs)."""
    root = smoke_cache[0]
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(root))
    build_dataset("hopper-medium", size=400, seed=0, source="train", behaviour_preset="smoke", progress=False)
    out = tmp_path_factory.mktemp("d4rl_grid")
    report = D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(out), progress=False)
    yield {"out": out, "report": report, "data": load("hopper-medium")}
    mp.undo()


def _cell(grid, alpha):
    return D.cell_dir(grid["out"], "hopper-medium", alpha, SEED)


def _summary(grid, alpha):
    with open(_cell(grid, alpha) / "summary.json") as f:
        return json.load(f)


def _leaves(model):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(model.params)]


# ------------------------------------------------------------------------------ full runs


@pytest.mark.parametrize("alpha", ALPHAS)
def test_smoke_run_writes_a_complete_run_directory(grid, alpha):
    cfg = O.optimization_preset("smoke", alpha=alpha)
    d = _cell(grid, alpha)
    s = _summary(grid, alpha)
    for k in ("dataset", "alpha", "seed", "normalized_score", "return_mean", "return_std", "b_hat", "h_min", "curves"):
        assert k in s, k
    assert s["dataset"] == "hopper-medium" and s["alpha"] == alpha and s["seed"] == SEED
    assert np.isclose(s["normalized_score"], normalized_score("hopper", s["return_mean"]))
    with open(d / "final_eval.json") as f:
        final = json.load(f)
    assert len(final["returns"]) == cfg.final_eval_episodes
    assert np.isclose(np.mean(final["returns"]), s["return_mean"])
    # one curve per M-step, one point per eval interval, real and simulated returns finite
    assert len(s["curves"]) == cfg.num_iterations
    for i, c in enumerate(s["curves"]):
        assert c["iteration"] == i
        assert c["steps"] == list(range(cfg.eval_interval, cfg.mstep_steps + 1, cfg.eval_interval))
        assert np.all(np.isfinite(c["real_return"])) and np.all(np.isfinite(c["simulated_return"]))
    assert s["b_hat"] > 0 and np.isfinite(s["h_min"])
    # SAC updates start after learning_starts iterations; at most num_envs transitions per iteration
    for i in range(cfg.num_iterations):
        with open(d / f"iter{i}" / "mstep" / "mstep.json") as f:
            curve = json.load(f)["curve"]
        assert sum(p["updates"] for p in curve) == cfg.mstep_steps - cfg.learning_starts
        assert 0 < sum(p["transitions"] for p in curve) <= cfg.mstep_steps * cfg.num_envs
        # diverged counts of the simulated-return evaluations (episodes mode: also of the training episodes)
        # a whole number of the sim_eval_episodes episodes; diverged / ended training episodes of its chunk
        for p in curve:
            k = p["simulated_diverged_fraction"] * cfg.sim_eval_episodes
            assert k == pytest.approx(round(k), abs=1e-6)
            assert p["episode_diverged_fraction"] == (p["diverged"] / p["episodes"] if p["episodes"] else None)
    # files: config, metrics, checkpoints, plot
    with open(d / "config.json") as f:
        assert json.load(f)["config"] == cfg.to_dict()
    lines = [json.loads(x) for x in open(d / "metrics.jsonl") if x.strip()]
    assert [(r["stage"], r["iteration"]) for r in lines if r["stage"] == "model"] == [("model", 0), ("model", 1)]
    assert len([r for r in lines if r["stage"] == "mstep"]) == cfg.num_iterations * len(s["curves"][0]["steps"])
    for i in range(cfg.num_iterations):
        wmodels.load_model(str(d / f"iter{i}" / "stage" / "model"))
        E.load_error_model(str(d / f"iter{i}" / "stage" / "error_model"))
        assert (d / f"iter{i}" / "stage" / "ratio.msgpack").is_file() == (i > 0 and alpha > 0)  # alpha 0: no ratio
        _, spec, _, info = load_policy(str(d / f"iter{i}" / "mstep" / "policy"))
        assert info["iteration"] == i and spec.config.gamma == cfg.gamma
    policy, _, _, info = load_policy(str(d / "policy"))
    assert info["alpha"] == alpha
    assert (d / "fig2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_alpha_only_changes_the_estep_weights(grid):
    s0, s2 = _summary(grid, 0.0), _summary(grid, 0.2)
    # iteration 0 (ERM, unit weights, first M-step) does not depend on alpha: identical
    m0 = wmodels.load_model(str(_cell(grid, 0.0) / "iter0" / "stage" / "model"))
    m2 = wmodels.load_model(str(_cell(grid, 0.2) / "iter0" / "stage" / "model"))
    for a, b in zip(_leaves(m0), _leaves(m2)):
        np.testing.assert_array_equal(a, b)
    assert s0["b_hat_per_iteration"][0] == s2["b_hat_per_iteration"][0]
    assert s0["curves"][0] == s2["curves"][0]
    # the grid computes it once per (dataset, seed): the alpha 0.2 cell copied the alpha 0 cell's
    assert s0["iteration0_from"] is None and s2["iteration0_from"] == str(_cell(grid, 0.0).resolve())
    # the E-step weights: exactly ones for alpha = 0, not for alpha = 0.2 (both of mean 1)
    w0 = np.load(_cell(grid, 0.0) / "iter1" / "stage" / "weights.npy")
    w2 = np.load(_cell(grid, 0.2) / "iter1" / "stage" / "weights.npy")
    assert w0.shape == w2.shape == (grid["data"].size,)
    assert np.all(w0 == 1.0)
    assert not np.all(w2 == 1.0) and np.isclose(w2.mean(), 1.0, atol=1e-4) and np.all(w2 > 0)
    assert np.all(np.load(_cell(grid, 0.0) / "iter1" / "stage" / "bhat_weights.npy") == 1.0)


def test_grid_first_alpha_copies_iteration0_from_a_later_alphas_finished_cell(grid, tmp_path):
    """A later alpha's finished cell (here: the grid's alpha 0.2 cell copied into a fresh grid directory, as a
    probe run placed there would be) lends its iteration 0 to the first alpha's cell, which then ends as the
    cell that computed everything itself (up to wall-clock fields)."""
    out = tmp_path / "grid2"
    shutil.copytree(_cell(grid, 0.2), D.cell_dir(out, "hopper-medium", 0.2, SEED))
    assert D._finished_iteration0(None) is None
    assert D._finished_iteration0([str(D.cell_dir(out, "hopper-medium", 0.0, SEED))]) is None
    src = D.cell_dir(out, "hopper-medium", 0.2, SEED)
    assert D._finished_iteration0(str(src)) == D._finished_iteration0((str(tmp_path / "none"), str(src))) == str(src)
    D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(out), progress=False)
    with open(D.cell_dir(out, "hopper-medium", 0.0, SEED) / "summary.json") as f:
        s = json.load(f)
    assert s["iteration0_from"] == str(src.resolve())
    assert ORD.without_clock(s) == ORD.without_clock(_summary(grid, 0.0))


def test_grid_call_with_other_alphas_copies_iteration0_from_an_earlier_calls_cell(grid, tmp_path):
    """A call with only alpha 0.2 (a grid run in parts) finds the alpha 0 cell an earlier call left in the same
    directory and copies its iteration 0; a sibling cell of another configuration is passed over, not an error."""
    out = tmp_path / "grid3"
    src = D.cell_dir(out, "hopper-medium", 0.0, SEED)
    shutil.copytree(_cell(grid, 0.0), src)
    other = src.parent.parent / "alpha-1" / src.name          # sorts before alpha0: tried first
    shutil.copytree(_cell(grid, 0.0), other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["config"]["mstep_steps"] += 1
    (other / "config.json").write_text(json.dumps(cfg))
    assert D.share_candidates(out, "hopper-medium", 0.2, SEED, (0.2,)) == (str(other), str(src))
    assert D.share_candidates(out, "hopper-medium", 0.2, SEED, (0.0, 0.2)) == (str(src), str(other))
    assert D._finished_iteration0((str(other), str(src))) == str(other)
    D.run_d4rl_grid(["hopper-medium"], (0.2,), 1, "smoke", str(out), progress=False)
    s = json.loads((D.cell_dir(out, "hopper-medium", 0.2, SEED) / "summary.json").read_text())
    assert s["iteration0_from"] == str(src.resolve())
    assert ORD.without_clock(s) == ORD.without_clock(_summary(grid, 0.2))


def test_alpha_zero_estep_keeps_the_erm_model(grid):
    """alpha = 0 (the paper's remark, the authors' code): no simulation, ratio fit or re-fit; the
    E-step returns theta_i itself with weights exactly one. alpha > 0 re-fits."""
    data = grid["data"]
    d = _cell(grid, 0.0)
    model = wmodels.load_model(str(d / "iter0" / "stage" / "model"))
    _, spec, actor, _ = load_policy(str(d / "iter0" / "mstep" / "policy"))
    key = jax.random.PRNGKey(7)
    term = get_termination_fn("hopper")
    res = {}
    for alpha in ALPHAS:
        cfg = O.optimization_preset("smoke", alpha=alpha)
        res[alpha] = O.e_step(key, model, actor, spec, data, data.initial_observations, cfg, termination_fn=term,
                              reward_clip=10 * float(np.abs(data.rewards).max()))
    expected = model
    assert np.all(res[0.0].weights == 1.0) and res[0.0].info["ess_fraction"] == 1.0
    for a, b in zip(_leaves(res[0.0].model), _leaves(expected)):
        np.testing.assert_array_equal(a, b)
    assert not np.all(res[0.2].weights == 1.0)
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(res[0.2].model), _leaves(expected)))


# ------------------------------------------------------------------------------ formulas


def test_bhat_and_hmin_match_a_hand_computation(grid):
    data = grid["data"]
    for alpha in ALPHAS:
        d = _cell(grid, alpha)
        for i in range(2):
            with open(d / f"iter{i}" / "stage" / "stage.json") as f:
                stage = json.load(f)
            model = wmodels.load_model(str(d / f"iter{i}" / "stage" / "model"))
            # Gaussian log-density of (r, s' - s) by hand from the predicted mean / variance, elite mean
            mean, var = (np.asarray(x, np.float64) for x in wmodels.predict(model, jnp.asarray(data.observations),
                                                                              jnp.asarray(data.actions)))
            y = np.concatenate([data.rewards[:, None], data.next_observations - data.observations], axis=1)
            lp = -0.5 * np.sum(np.log(2 * np.pi * var) + (y[None] - mean) ** 2 / var, axis=-1)  # (E, N)
            nll = -lp[np.asarray(model.elites)].mean(axis=0)
            np.testing.assert_allclose(E.dataset_nll(model, data), nll, rtol=1e-4, atol=1e-3)
            h_min = nll.min()
            w = np.ones(data.size) if i == 0 else np.load(d / f"iter{i}" / "stage" / "bhat_weights.npy")
            loss = np.mean(w * nll)
            b = 0.5 * 0.01 / np.sum(w * (nll - h_min)) ** 0.25  # the authors' formula (the presets' default)
            assert np.isclose(stage["h_min"], h_min, rtol=1e-4, atol=1e-3)
            assert np.isclose(stage["weighted_loss"], loss, rtol=1e-4, atol=1e-3)
            assert np.isclose(stage["b_hat"], b, rtol=1e-3)
            assert np.isclose(stage["b_hat_paper"], 0.01 / (2 * np.sqrt(loss - h_min)), rtol=1e-3)
            assert np.isclose(stage["penalty_coef"], stage["b_hat"], rtol=1e-6)  # no (1 - gamma) factor
            em = E.load_error_model(str(d / f"iter{i}" / "stage" / "error_model"))
            assert np.isclose(float(em.h_min), stage["h_min"], rtol=1e-6)


def test_formula_helpers_exact_values():
    assert E.h_hat_min([3.0, -1.5, 2.0]) == -1.5
    assert E.weighted_loss([1.0, 2.0, 3.0], [0.5, 1.0, 1.5]) == pytest.approx((0.5 + 2 + 4.5) / 3)
    assert E.b_hat(0.01, 3.0, -1.0) == pytest.approx(0.01 / (2 * 2.0))
    assert E.b_hat(0.0, 3.0, -1.0) == 0.0
    with pytest.raises(ValueError, match="below h_hat_min"):
        E.b_hat(0.01, -2.0, -1.0)
    with pytest.raises(ValueError, match="B'"):
        E.b_hat(-0.1, 3.0, -1.0)


def test_penalized_reward_exact_and_clipped():
    r = np.array([1.0, 2.0, -3.0, 50.0, -20.0])
    c = np.array([5.0, 7.0, 4.0, 1.0, 1.0])
    # (1 - gamma) b = 0.1 * 2 = 0.2;  r - 0.2 (c - 1) = [0.2, 0.8, -3.6, 50, -20] -> clip +-10
    out = O.penalized_reward(r, c, b_hat=2.0, h_min=1.0, gamma=0.9, reward_clip=10.0)
    np.testing.assert_allclose(out, [0.2, 0.8, -3.6, 10.0, -10.0], rtol=1e-12)
    # the authors' variant without (1 - gamma): r - 2 (c - 1) = [-7, -10, -9, 50, -20] -> clip
    out = O.penalized_reward(r, c, b_hat=2.0, h_min=1.0, gamma=0.9, reward_clip=10.0, one_minus_gamma=False)
    np.testing.assert_allclose(out, [-7.0, -10.0, -9.0, 10.0, -10.0], rtol=1e-12)
    assert O.penalty_coefficient(2.0, 0.9) == pytest.approx(0.2)


# ------------------------------------------------------------------------------ model episodes


def _dummy_step(targets, rewards):
    """A 'model' that moves env p to targets[p] with reward rewards[p] whatever the action."""

    def step_fn(obs, act, key):
        return jnp.asarray(targets, jnp.float32), jnp.asarray(rewards, jnp.float32)

    return step_fn


def test_model_episodes_end_by_termination_divergence_and_time_limit():
    s = 11
    healthy = np.zeros(s, np.float32)
    healthy[0] = 1.25  # torso height, angle 0: a healthy Hopper state
    fallen = healthy.copy()
    fallen[0] = 0.5  # z < 0.7: Hopper-v5 terminates
    tilted = healthy.copy()
    tilted[1] = 0.3  # |angle| > 0.2: terminates
    huge = healthy.copy()
    huge[3] = 1e11  # beyond max_abs_state: diverges
    obs = np.stack([healthy + 0.01 * k for k in range(5)])
    targets = np.stack([fallen, healthy, huge, healthy, tilted])
    env_t = jnp.asarray([3, 3, 3, 9, 0])  # env 3 reaches the time limit of 10 steps
    init_obs = jnp.asarray(np.stack([healthy + 7.0, healthy + 8.0]))
    init_rows = {tuple(np.asarray(x)) for x in init_obs}
    policy = lambda o, k: jnp.zeros((o.shape[0], 3))  # noqa: E731
    penalty = lambda o, a: jnp.full((o.shape[0],), 2.0)  # noqa: E731
    rewards = np.array([1.0, 2.0, 3.0, 4.0, 5.0], np.float32)
    trans, valid, new_obs, new_t, ev = O.model_env_step(
        jax.random.PRNGKey(0), jnp.asarray(obs), env_t, step_fn=_dummy_step(targets, rewards), policy=policy,
        penalty_fn=penalty, coef=jnp.float32(0.5), reward_clip=jnp.float32(100.0),
        init_fn=uniform_start_sampler(init_obs), max_episode_steps=10, termination_fn=get_termination_fn("hopper"),
        max_abs_state=1e10)
    np.testing.assert_array_equal(np.asarray(ev["terminated"]), [True, False, False, False, True])
    np.testing.assert_array_equal(np.asarray(ev["diverged"]), [False, False, True, False, False])
    np.testing.assert_array_equal(np.asarray(ev["truncated"]), [False, False, False, True, False])
    np.testing.assert_array_equal(np.asarray(valid), [True, True, False, True, True])
    np.testing.assert_array_equal(np.asarray(trans["dones"]), [1.0, 0.0, 0.0, 0.0, 1.0])
    # stored reward = r_hat - coef * penalty, the stored next state is the reached one
    np.testing.assert_allclose(np.asarray(trans["rewards"])[[0, 1, 3, 4]], rewards[[0, 1, 3, 4]] - 1.0)
    np.testing.assert_allclose(np.asarray(trans["next_observations"])[1], healthy)
    # ended episodes restart from the initial states with t = 0; the healthy one continues
    np.testing.assert_array_equal(np.asarray(new_t), [0, 4, 0, 0, 0])
    np.testing.assert_allclose(np.asarray(new_obs)[1], healthy)
    for p in (0, 2, 3, 4):
        assert tuple(np.asarray(new_obs)[p]) in init_rows
    # a data box with z <= 1.0: every target but the fallen one (z = 0.5) leaves it and diverges
    # (the tilted one too: divergence wins over termination); only the fallen step is stored
    high = np.full(s, np.inf, np.float32)
    high[0] = 1.0
    trans, valid, new_obs, new_t, ev = O.model_env_step(
        jax.random.PRNGKey(0), jnp.asarray(obs), env_t, step_fn=_dummy_step(targets, rewards), policy=policy,
        penalty_fn=penalty, coef=jnp.float32(0.5), reward_clip=jnp.float32(100.0),
        init_fn=uniform_start_sampler(init_obs), max_episode_steps=10, termination_fn=get_termination_fn("hopper"),
        state_bounds=(-np.inf * np.ones(s, np.float32), high))
    np.testing.assert_array_equal(np.asarray(ev["diverged"]), [False, True, True, True, True])
    np.testing.assert_array_equal(np.asarray(ev["terminated"]), [True, False, False, False, False])
    np.testing.assert_array_equal(np.asarray(ev["truncated"]), [False] * 5)
    np.testing.assert_array_equal(np.asarray(valid), [True, False, False, False, False])


def test_model_episodes_halt_outside_the_halt_box_as_terminal_steps_with_the_halt_reward():
    s = 11
    healthy = np.zeros(s, np.float32)
    healthy[0] = 1.25
    fallen = healthy.copy()
    fallen[0] = 0.5  # Hopper-v5 terminates
    fast = healthy.copy()
    fast[5] = 3.0  # inside the divergence box, outside the halt box (|x_5| <= 2)
    huge = healthy.copy()
    huge[3] = 1e11  # diverges (max_abs_state)
    obs = np.stack([healthy + 0.01 * k for k in range(4)])
    targets = np.stack([fallen, healthy, fast, huge])
    rewards = np.array([1.0, 2.0, 3.0, 4.0], np.float32)
    init_obs = jnp.asarray(np.stack([healthy + 7.0]))
    box = (np.full(s, -2.0, np.float32), np.full(s, 2.0, np.float32))
    args = dict(step_fn=_dummy_step(targets, rewards), policy=lambda o, k: jnp.zeros((o.shape[0], 3)),
                penalty_fn=lambda o, a: jnp.full((o.shape[0],), 2.0), coef=jnp.float32(0.5),
                reward_clip=jnp.float32(100.0), init_fn=uniform_start_sampler(init_obs), max_episode_steps=10,
                termination_fn=get_termination_fn("hopper"), max_abs_state=1e10)
    trans, valid, new_obs, new_t, ev = O.model_env_step(jax.random.PRNGKey(0), jnp.asarray(obs),
                                                        jnp.asarray([3, 3, 3, 3]), halt_bounds=box,
                                                        halt_reward=-7.0, **args)
    np.testing.assert_array_equal(np.asarray(ev["halted"]), [False, False, True, True])
    np.testing.assert_array_equal(np.asarray(ev["terminated"]), [True, False, False, False])
    np.testing.assert_array_equal(np.asarray(ev["diverged"]), [False] * 4)
    np.testing.assert_array_equal(np.asarray(ev["ended"]), [True, False, True, True])
    # halted steps are stored as terminals with the halt reward and a finite next state (their start)
    np.testing.assert_array_equal(np.asarray(valid), [True] * 4)
    np.testing.assert_array_equal(np.asarray(trans["dones"]), [1.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(trans["rewards"]), [0.0, 1.0, -7.0, -7.0])
    np.testing.assert_allclose(np.asarray(trans["next_observations"])[2:], obs[2:])
    assert np.isfinite(np.asarray(trans["raw_rewards"])).all() and float(trans["raw_rewards"][3]) == 0.0
    np.testing.assert_array_equal(np.asarray(new_t), [0, 4, 0, 0])
    # without a halt box the same steps: the fast one continues, the huge one diverges and is dropped
    trans, valid, _, _, ev = O.model_env_step(jax.random.PRNGKey(0), jnp.asarray(obs), jnp.asarray([3, 3, 3, 3]),
                                              **args)
    np.testing.assert_array_equal(np.asarray(ev["halted"]), [False] * 4)
    np.testing.assert_array_equal(np.asarray(ev["diverged"]), [False, False, False, True])
    np.testing.assert_array_equal(np.asarray(valid), [True, True, True, False])


def test_halt_factor_settings_are_checked():
    with pytest.raises(ValueError, match="halt_factor"):
        O.optimization_preset("smoke", halt_factor=-1.0)
    with pytest.raises(ValueError, match="episodes"):
        O.optimization_preset("smoke", halt_factor=0.1, rollout_mode="branched")
    with pytest.raises(ValueError, match="halt_reward"):
        O.optimization_preset("smoke", halt_reward=float("nan"))


def test_branched_mstep_runs_mopo_style_rollouts(grid):
    data = grid["data"]
    d = _cell(grid, 0.0)
    model = wmodels.load_model(str(d / "iter0" / "stage" / "model"))
    em = E.load_error_model(str(d / "iter0" / "stage" / "error_model"))
    _, spec, _, _ = load_policy(str(d / "iter0" / "mstep" / "policy"))
    cfg = O.optimization_preset("smoke", rollout_mode="branched", branch_batch_size=50, branch_every=10,
                                mstep_steps=20, eval_interval=20, learning_starts=5)
    state = init_state(jax.random.PRNGKey(0), spec)
    res = O.m_step(jax.random.PRNGKey(1), state, spec, model, em, 1e-3, data, None, cfg,
                   termination_fn=get_termination_fn("hopper"), reward_clip=10 * float(np.abs(data.rewards).max()))
    (point,) = res.curve
    assert point["step"] == 20 and point["real_return"] is None and np.isfinite(point["simulated_return"])
    # diverged counts: a fraction of the 5 simulated-return episodes; no ended episodes in branched mode
    assert point["simulated_diverged_fraction"] in [k / cfg.sim_eval_episodes for k in range(cfg.sim_eval_episodes + 1)]
    assert point["episode_diverged_fraction"] is None
    assert point["updates"] == 15
    assert 0 < point["transitions"] <= 2 * 50 * cfg.branch_horizon  # two rollout rounds (iterations 0, 10)
    assert int(res.sac_state.steps) == 15


def _short_mstep_point(grid, **overrides) -> dict:
    """The one curve point of a 40-iteration smoke M-step (learning from iteration 5) with ``overrides``,
    from a fresh SAC state, on the grid's alpha = 0 ERM model."""
    data = grid["data"]
    d = _cell(grid, 0.0)
    model = wmodels.load_model(str(d / "iter0" / "stage" / "model"))
    em = E.load_error_model(str(d / "iter0" / "stage" / "error_model"))
    _, spec, _, _ = load_policy(str(d / "iter0" / "mstep" / "policy"))
    cfg = O.optimization_preset("smoke", mstep_steps=40, eval_interval=40, learning_starts=5, **overrides)
    res = O.m_step(jax.random.PRNGKey(1), init_state(jax.random.PRNGKey(0), spec), spec, model, em, 1e-3, data,
                   None, cfg, termination_fn=get_termination_fn("hopper"),
                   reward_clip=10 * float(np.abs(data.rewards).max()))
    (point,) = res.curve
    return point


def test_mstep_with_a_zero_halt_factor_halts_model_episodes(grid):
    counts = {}
    for factor in (None, 0.0):
        point = _short_mstep_point(grid, halt_factor=factor)
        counts[factor] = (point["halted"], point["diverged"], point["transitions"])
    # no halt box: nothing halts; the data's own box (factor 0): the random-policy episodes leave it and halt,
    # every step is stored (40 iterations x 4 envs) and nothing is left to diverge
    assert counts[None][0] == 0
    assert counts[0.0][0] > 0 and counts[0.0][1] == 0 and counts[0.0][2] == 40 * 4


def test_mstep_with_a_behaviour_cloning_weight_reports_the_offline_rows_bc_error(grid):
    plain, bc = _short_mstep_point(grid), _short_mstep_point(grid, bc_weight=0.4)
    assert "bc_mse" not in plain
    assert np.isfinite(bc["bc_mse"]) and bc["bc_mse"] > 0
    assert bc["actor_loss"] != plain["actor_loss"]
    with pytest.raises(ValueError, match="real_ratio"):
        O.optimization_preset("smoke", bc_weight=0.4, real_ratio=0.0)
    with pytest.raises(ValueError, match="bc_weight"):
        O.optimization_preset("smoke", bc_weight=-1.0)


def test_mstep_with_a_conservative_critic_weight_reports_the_q_gap(grid):
    plain, cql = _short_mstep_point(grid), _short_mstep_point(grid, cql_weight=1.0)
    assert "cql_gap" not in plain
    assert np.isfinite(cql["cql_gap"])
    assert cql["critic_loss"] != plain["critic_loss"]
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="real_ratio"):
            O.optimization_preset("smoke", cql_weight=1.0, real_ratio=bad)
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="cql_weight"):
            O.optimization_preset("smoke", cql_weight=bad)


def _one_step_episode_starts(grid, starts: str) -> np.ndarray:
    """The stored observations of 30 iterations x 4 model episodes of one step each (max_episode_steps 1, so
    every stored row is an episode's first state) with ``model_episode_starts=starts``."""
    data = grid["data"]
    d = _cell(grid, 0.0)
    model = wmodels.load_model(str(d / "iter0" / "stage" / "model"))
    em = E.load_error_model(str(d / "iter0" / "stage" / "error_model"))
    _, spec, _, _ = load_policy(str(d / "iter0" / "mstep" / "policy"))
    cfg = O.optimization_preset("smoke", max_episode_steps=1, learning_starts=100, divergence_factor=None,
                                model_episode_starts=starts)
    static = OM._static_for(spec, cfg, None, uniform_warmup=True)
    inp = OM.mstep_inputs(model, em, 1e-3, data, cfg, reward_clip=10 * float(np.abs(data.rewards).max()))
    carry = OM.init_mstep_carry(jax.random.PRNGKey(2), init_state(jax.random.PRNGKey(0), spec), spec,
                                OM.reset_rows(static, inp), cfg)
    carry, _ = OM._chunk_fn(static, 30)(carry, inp)
    assert int(carry.size) == 30 * 4
    return np.asarray(carry.buffer["observations"][: int(carry.size)])


def test_model_episodes_restart_from_offline_states_with_model_episode_starts_offline(grid):
    data = grid["data"]
    offline = {r.tobytes() for r in np.asarray(data.observations, np.float32)}
    initial = {r.tobytes() for r in np.asarray(data.initial_observations, np.float32)}
    first = {starts: [r.tobytes() for r in _one_step_episode_starts(grid, starts)] for starts in ("initial", "offline")}
    # "initial": every episode starts at one of the data's episode starts (the authors)
    assert all(r in initial for r in first["initial"])
    # "offline": at offline rows, almost none of which is an episode start
    assert all(r in offline for r in first["offline"])
    assert sum(r not in initial for r in first["offline"]) > 0.8 * len(first["offline"])
    with pytest.raises(ValueError, match="model_episode_starts"):
        O.optimization_preset("smoke", model_episode_starts="anywhere")
    with pytest.raises(ValueError, match="episodes' only"):
        O.optimization_preset("smoke", rollout_mode="branched", model_episode_starts="offline")


def test_elite_disagreement_is_the_largest_distance_between_two_elites_normalised_means(grid):
    from wme.models.ensemble import forward_normalized

    data = grid["data"]
    model = wmodels.load_model(str(_cell(grid, 0.0) / "iter0" / "stage" / "model"))
    obs, act = data.observations[:50], data.actions[:50]
    mean = np.asarray(forward_normalized(model, jnp.asarray(obs), jnp.asarray(act))[0], np.float64)
    el = np.asarray(model.elites)
    expect = np.array([max(np.linalg.norm(mean[i, b] - mean[j, b]) for i in el for j in el) for b in range(50)])
    np.testing.assert_allclose(np.asarray(wmodels.elite_disagreement(model, obs, act)), expect, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(wmodels.dataset_disagreement(model, obs, act, batch_size=7), expect, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="matching rows"):
        wmodels.dataset_disagreement(model, obs, act[:3])


def test_mstep_halts_where_the_elites_disagree_more_than_on_the_data(grid):
    halted = {q: _short_mstep_point(grid, halt_disagreement_quantile=q)["halted"] for q in (None, 1e-3)}
    # a threshold at the data's 0.1 % quantile: almost every model step (random actions) is above it
    assert halted[None] == 0 and halted[1e-3] > 40
    with pytest.raises(ValueError, match="halt_disagreement_quantile"):
        O.optimization_preset("smoke", halt_disagreement_quantile=0.0)


def test_model_drift_script_on_a_finished_run(grid, tmp_path):
    """benchmarks/d4rl/model_drift.py reads a finished run, rolls its policy in the real task and writes its
    one-step and k-step error summary."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "drift.json"
    subprocess.run([sys.executable, str(root / "benchmarks" / "d4rl" / "model_drift.py"), str(_cell(grid, 0.2)),
                    "--rows", "200", "--steps", "300", "--json", str(out)], check=True, capture_output=True)
    res = json.loads(out.read_text())
    assert res["iteration"] == 1 and res["dataset"] == "hopper-medium"
    assert res["data"]["rows"] == 200 and res["policy"]["rows"] == 300
    s = grid["data"].observations.shape[1]
    for part in ("data", "policy"):
        assert len(res[part]["next_state_abs_error"]) == s and np.isfinite(res[part]["next_state_abs_error"]).all()
        assert 0 <= res[part]["both"] <= min(res[part]["real_terminals"], res[part]["predicted_terminals"])
    assert sum(res["policy_episode_lengths"]) == 300
    assert res["drift"][0]["k"] == 1 and all(np.isfinite(d["height_abs_error"]) for d in res["drift"])


def test_buffer_insert_drops_invalid_rows_and_wraps():
    buf = {"rewards": jnp.zeros((4,)), "observations": jnp.zeros((4, 1))}
    trans = {"rewards": jnp.asarray([1.0, 2.0, 3.0]), "observations": jnp.asarray([[1.0], [2.0], [3.0]])}
    # two valid rows written contiguously from ptr = 3 (the second wraps to row 0), the invalid one dropped
    buf, ptr, size = OM._insert(buf, jnp.int32(3), jnp.int32(2), trans, jnp.asarray([True, False, True]))
    np.testing.assert_array_equal(np.asarray(buf["rewards"]), [3.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(np.asarray(buf["observations"])[:, 0], [3.0, 0.0, 0.0, 1.0])
    assert int(ptr) == 1 and int(size) == 4


def test_config_validation():
    with pytest.raises(ValueError, match="rollout_mode"):
        O.OptimizationConfig(rollout_mode="mbpo")
    with pytest.raises(ValueError, match="buffer_size"):
        O.optimization_preset("smoke", rollout_mode="branched", branch_batch_size=1000)
    for alpha in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"alpha must be finite and >= 0 \(0 = ERM, 1 = full weighting\), got "):
            O.OptimizationConfig(alpha=alpha)
        with pytest.raises(ValueError, match="alpha must be finite"):
            O.optimization_preset("smoke", alpha=alpha)
    for gamma in (0.0, 1.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\), got "):
            O.OptimizationConfig(gamma=gamma)
    assert O.OptimizationConfig(alpha=0.0, gamma=0.5).gamma == 0.5
    with pytest.raises(ValueError, match="unknown optimization preset"):
        O.optimization_preset("huge")
    assert O.optimization_preset("smoke", rollout_mode="branched", branch_batch_size=50, buffer_size=2000
                                 ).resolved_real_ratio == 0.05
    paper = O.optimization_preset("paper")
    assert (paper.num_iterations, paper.gamma, paper.bprime, paper.mstep_steps, paper.resolved_real_ratio) == (
        2, 0.995, 0.01, 500_000, 0.5)


# ------------------------------------------------------------------------------ resume


def test_resume_skips_finished_stages_and_redoes_only_missing_work(grid):
    d = _cell(grid, 0.2)
    cfg = O.optimization_preset("smoke", alpha=0.2)
    before = _summary(grid, 0.2)
    stamps = {p: p.stat().st_mtime_ns for p in d.rglob("*") if p.is_file()}
    res = O.optimize(SEED, "hopper-medium", None, cfg, out_dir=str(d), progress=False)
    for k in ("normalized_score", "return_mean", "b_hat", "h_min", "curves"):
        assert res.summary[k] == before[k]
    for p, t in stamps.items():
        if p.name not in ("summary.json", "fig2.png") and "policy" not in p.parts[-2:]:
            assert p.stat().st_mtime_ns == t, f"{p} was rewritten by a resumed run"
    # drop the second M-step: only it (and the final evaluation) is redone, with the same result
    shutil.rmtree(d / "iter1" / "mstep")
    os.remove(d / "final_eval.json")
    res = O.optimize(SEED, "hopper-medium", None, cfg, out_dir=str(d), progress=False)
    for p in ("iter0/stage/model/state.msgpack", "iter0/mstep/mstep.json", "iter1/stage/model/state.msgpack",
              "iter1/stage/stage.json"):
        assert (d / p).stat().st_mtime_ns == stamps[d / p]
    assert res.summary["curves"] == before["curves"]
    lines = [json.loads(x) for x in open(d / "metrics.jsonl") if x.strip()]
    assert len([r for r in lines if r["stage"] == "mstep" and r["iteration"] == 1]) == len(before["curves"][1]["steps"])
    assert not (d / "iter1" / "mstep_resume").exists()  # chunk checkpoints go once the M-step is published
    with pytest.raises(ValueError, match="other settings"):
        O.optimize(SEED, "hopper-medium", None, dataclasses.replace(cfg, bprime=0.5), out_dir=str(d), progress=False)


def test_resume_refuses_bad_or_foreign_stages_naming_the_file(grid, tmp_path):
    """A stage of another run (here: the alpha = 0 cell's, same dataset and seed) or a stage file
    changed after publication is refused with the file's name and how to recover."""
    from wme.rundir import CorruptRunError

    cfg = O.optimization_preset("smoke", alpha=0.2)
    d = tmp_path / "cell"
    shutil.copytree(_cell(grid, 0.2), d)
    shutil.rmtree(d / "iter1" / "stage")
    shutil.copytree(_cell(grid, 0.0) / "iter1" / "stage", d / "iter1" / "stage")
    with pytest.raises(CorruptRunError, match=r"iter1/stage/manifest.json: run is .*from another run.*delete "):
        O.optimize(SEED, "hopper-medium", None, cfg, out_dir=str(d), progress=False)
    shutil.rmtree(d / "iter1" / "stage")
    shutil.copytree(_cell(grid, 0.2) / "iter1" / "stage", d / "iter1" / "stage")
    w = d / "iter1" / "stage" / "weights.npy"
    w.write_bytes(w.read_bytes()[:-8])
    with pytest.raises(CorruptRunError, match=r"iter1/stage/weights.npy: \d+ bytes, the manifest says"):
        O.optimize(SEED, "hopper-medium", None, cfg, out_dir=str(d), progress=False)
    # another dataset under the same name is refused before anything is read
    data = load("hopper-medium")
    other = data.subset(np.arange(data.size - 1))
    other.metadata.update(name="hopper-medium")
    with pytest.raises(ValueError, match="other settings.*dataset_size.*dataset_sha256"):
        O.optimize(SEED, other, None, cfg, out_dir=str(d), progress=False)


def test_interrupted_mstep_resumes_from_its_chunk_checkpoint_or_skips_a_bad_one(grid, tmp_path, monkeypatch):
    """An M-step stopped after its first chunk resumes from that checkpoint; a garbled checkpoint
    is skipped with a warning naming the file (the M-step then restarts). Both equal the
    uninterrupted run."""
    cfg = O.optimization_preset("smoke", alpha=0.2)
    before = _summary(grid, 0.2)
    d = tmp_path / "cell"
    shutil.copytree(_cell(grid, 0.2), d)
    shutil.rmtree(d / "iter1" / "mstep")
    for name in ("final_eval.json", "summary.json"):
        os.remove(d / name)
    save = ORD._RunDir.save_chunk

    class Stop(Exception):
        pass

    def save_then_stop(self, i, carry, curve):
        save(self, i, carry, curve)
        raise Stop

    monkeypatch.setattr(ORD._RunDir, "save_chunk", save_then_stop)
    with pytest.raises(Stop):
        O.optimize(SEED, "hopper-medium", None, cfg, out_dir=str(d), progress=False)
    monkeypatch.setattr(ORD._RunDir, "save_chunk", save)
    chunk = d / "iter1" / "mstep_resume" / f"chunk_{cfg.eval_interval:08d}"
    assert chunk.is_dir()
    work = tmp_path / "garbled"
    shutil.copytree(d, work)
    res = O.optimize(SEED, "hopper-medium", None, cfg, out_dir=str(d), progress=False)
    assert res.summary["curves"] == before["curves"] and res.summary["return_mean"] == before["return_mean"]
    carry = work / "iter1" / "mstep_resume" / chunk.name / "carry.msgpack"
    blob = bytearray(carry.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    carry.write_bytes(bytes(blob))
    with pytest.warns(UserWarning, match=r"carry.msgpack: content does not match the manifest's sha256"):
        res = O.optimize(SEED, "hopper-medium", None, cfg, out_dir=str(work), progress=False)
    assert res.summary["curves"] == before["curves"]


# ------------------------------------------------------------------------------ report and CLI


def test_grid_report_beside_the_paper(grid):
    rep = grid["report"]
    row = rep["rows"]["hopper-medium"]
    for alpha in ALPHAS:
        o = row["ours"][f"alpha={alpha:g}"]
        assert o["n"] == 1 and o["failed"] == []
        assert o["mean"] == pytest.approx(_summary(grid, alpha)["normalized_score"])
    assert row["paper"]["alpha=0"] == {"mean": 100.9, "std": 2.7}
    assert row["paper"]["alpha=0.2"] == {"mean": 104.1, "std": 1.2}
    assert row["paper"]["CQL"] == {"mean": 86.6, "std": None}
    md = (grid["out"] / "report.md").read_text()
    assert "ours, locally built data" in md and "paper, original D4RL data" in md and "| hopper-medium |" in md
    # the embedded table equals the package's data file of the paper's Table 1
    import wme.eval.scores

    table = json.loads((Path(wme.eval.scores.__file__).with_name("reference") / "paper_table1.json").read_text())
    assert tuple(table["columns"]) == D.PAPER_COLUMNS
    for name, cols in table["rows"].items():
        assert [list(D.PAPER_TABLE1[name][c]) for c in D.PAPER_COLUMNS] == cols
    assert D.paper_row("hopper-medium-v2") == D.PAPER_TABLE1["hopper-medium"]


def test_grid_report_data_column_and_paired_difference(grid):
    """The report's data column is the dataset's own normalised mean episode return; the paired column is
    the per-seed difference alpha 0.2 - alpha 0 of the cells' final scores; the figure is written."""
    from wme.eval import normalized_score as ns

    row = grid["report"]["rows"]["hopper-medium"]
    data = grid["data"]
    assert row["data"]["normalized_score"] == pytest.approx(ns("hopper", float(np.mean(data.episode_returns()))))
    assert row["data"]["episodes"] == data.num_episodes
    a0, a2 = _summary(grid, 0.0)["normalized_score"], _summary(grid, 0.2)["normalized_score"]
    d = row["paired"]["alpha=0.2"]
    assert d["n"] == 1 and d["seeds"] == [SEED] and d["per_seed"] == [pytest.approx(a2 - a0)] and d["ci"] is None
    for alpha, v in ((0.0, a0), (0.2, a2)):
        assert row["ours"][f"alpha={alpha:g}"]["beats_data"] == ([SEED] if v > row["data"]["normalized_score"] else [])
    md = (grid["out"] / "report.md").read_text()
    assert "| dataset | data | ours alpha=0 | ours alpha=0.2 | ours alpha=0.2 − alpha=0 |" in md
    assert f"| hopper-medium | {row['data']['normalized_score']:.1f} |" in md and f"{a2 - a0:+.1f} (n=1)" in md
    assert (grid["out"] / "report.png").stat().st_size > 1000

    # two seeds with a missing cell: the pairs are the seeds where both finished, with a bootstrap interval
    fake = {("x", 0.0, 1): {"normalized_score": 10.0}, ("x", 0.2, 1): {"normalized_score": 14.0},
            ("x", 0.0, 2): {"normalized_score": 20.0}, ("x", 0.2, 2): {"normalized_score": 22.0},
            ("x", 0.0, 3): {"normalized_score": 5.0}, ("x", 0.2, 3): {"error": "boom"}}
    for c in fake.values():
        c.setdefault("return_mean", 0.0)
    rep = D.build_report(fake, ["x"], (0.0, 0.2), (1, 2, 3), "cpu", data_scores={"x": {"normalized_score": 12.0}})
    d = rep["rows"]["x"]["paired"]["alpha=0.2"]
    assert d["seeds"] == [1, 2] and d["per_seed"] == [4.0, 2.0] and d["mean"] == 3.0 and 2.0 <= d["ci"][0] <= d["ci"][1] <= 4.0
    # Student-t: 3 -+ t_{0.975, 1} sd / sqrt 2 = 3 -+ 12.7062 x 1.41421 / 1.41421; sign flips of (4, 2): |mean| 3, 1,
    # 1, 3: p = 2 / 4
    assert d["t_ci"] == [pytest.approx(3 - 12.7062, abs=1e-3), pytest.approx(3 + 12.7062, abs=1e-3)]
    assert d["sign_flip_p"] == 0.5
    assert "+3.0 [" in D.report_markdown(rep) and "; t [-9.7, +15.7]; p = 0.5)" in D.report_markdown(rep)
    assert rep["rows"]["x"]["ours"]["alpha=0"]["beats_data"] == [2]
    assert rep["rows"]["x"]["ours"]["alpha=0.2"]["beats_data"] == [1, 2]
    assert "[1/3 > data]" in D.report_markdown(rep) and "[2/2 > data]" in D.report_markdown(rep)
    assert D.data_score("no-such-dataset") is None
    # the last M-step's evaluations: their mean per run, over seeds, and paired
    for (_, a, s), c in fake.items():
        if "normalized_score" in c:
            c["curves"] = [{"real_normalized": [0.0]}, {"real_normalized": [c["normalized_score"], 2 * a * 10 + s, None]}]
    rep = D.build_report(fake, ["x"], (0.0, 0.2), (1, 2, 3), "cpu", data_scores={"x": {"normalized_score": 12.0}})
    # alpha 0: means of (10, 1), (20, 2), (5, 3); alpha 0.2: of (14, 5), (22, 6)
    assert rep["rows"]["x"]["ours"]["alpha=0"]["last_mstep_mean"]["values"] == [5.5, 11.0, 4.0]
    d = rep["rows"]["x"]["paired_last_mstep"]["alpha=0.2"]
    assert d["seeds"] == [1, 2] and d["per_seed"] == [4.0, 3.0] and d["sign_flip_p"] == 0.5
    md = D.report_markdown(rep)
    assert "ours alpha=0.2 − alpha=0, last M-step mean |" in md and "{6.8 ± 3.0}" in md and "+3.5 [" in md
    assert D.last_mstep_mean({}) is None and D.last_mstep_mean({"curves": [{"real_normalized": [None]}]}) is None


def test_report_only_reads_the_finished_cells_and_runs_nothing(grid, tmp_path, monkeypatch, caplog):
    """``report_only``: the finished smoke cells' report equals the grid's, a seed that has not run is listed as
    not finished (not failed), a cell finished with another configuration or on a dataset rebuilt since (another
    sha256 under the same name) does not count and is named, nothing is trained."""
    out = tmp_path / "grid"
    shutil.copytree(grid["out"] / "cells", out / "cells")
    rep = D.run_d4rl_grid(["hopper-medium"], ALPHAS, 2, "smoke", str(out), progress=False, report_only=True)
    row = rep["rows"]["hopper-medium"]["ours"]
    for alpha in ALPHAS:
        o = row[f"alpha={alpha:g}"]
        assert o["n"] == 1 and o["mean"] == pytest.approx(_summary(grid, alpha)["normalized_score"])
        assert o["failed"] == [2] and o["errors"] == {"2": "not finished"}
    md = (out / "report.md").read_text()
    assert "[not finished: seeds [2]]" in md and "failed seeds" not in md
    assert not (out / "grid.json").exists() and not (out / "cells" / "hopper-medium" / "alpha0" / "seed2").exists()
    other = D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(out), progress=False, report_only=True,
                            overrides={"mstep_steps": 60})
    assert all(o["n"] == 0 for o in other["rows"]["hopper-medium"]["ours"].values())
    assert "config.mstep_steps 120 != 60" in other["rows"]["hopper-medium"]["ours"]["alpha=0"]["errors"]["1"]
    # `wme data build hopper-medium --force --seed 1` as a new user would: same name, other rows
    from wme.data import Dataset, load

    rebuilt = tmp_path / "rebuilt"
    rebuilt.mkdir()
    d = load("hopper-medium")
    Dataset(**{k: getattr(d, k) for k in ("observations", "actions", "next_observations", "terminals", "timeouts")},
            rewards=d.rewards + 1.0).with_metadata(**d.metadata).save(rebuilt / "hopper-medium.hdf5")
    monkeypatch.setenv("WME_DATA_DIR", str(rebuilt))
    mixed = D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(out), progress=False, report_only=True)
    for o in mixed["rows"]["hopper-medium"]["ours"].values():
        assert o["n"] == 0 and "(the dataset was rebuilt since the cell ran)" in o["errors"]["1"]
    assert "left out: " in caplog.text


def test_cli_train_and_bench_resume_finished_cells(grid):
    """``wme train`` and ``wme bench d4rl``, the installed console script in subprocesses (their bad
    inputs: tests/test_cli_commands.py), on the finished smoke cells: train resumes its cell and
    prints its summary; bench d4rl reads the cells back and writes the same report."""
    import subprocess
    import sys

    from wme.cli import parse_command

    train = ["train", "--dataset", "hopper-medium", "--alpha", "0.2", "--preset", "smoke", "--seed", str(SEED),
             "--out", str(_cell(grid, 0.2)), "--no-progress"]
    assert parse_command(train).config == O.optimization_preset("smoke", alpha=0.2)
    c = parse_command(["train", "--dataset", "x", "--alpha", "0", "--mstep_steps", "30", "--model.hidden_sizes", "8",
                       "8", "--real_ratio", "none", "--bprime", "0.5", "--preset", "smoke"]).config
    assert (c.mstep_steps, c.model.hidden_sizes, c.real_ratio, c.bprime) == (30, (8, 8), None, 0.5)
    assert c == dataclasses.replace(O.optimization_preset("smoke", alpha=0.0, mstep_steps=30, real_ratio=None,
                                                          bprime=0.5),
                                    model=dataclasses.replace(O.optimization_preset("smoke").model, hidden_sizes=(8, 8)))
    exe = str(Path(sys.executable).with_name("wme"))  # WME_DATA_DIR: the grid's cache, set by the fixture
    before = _summary(grid, 0.2)
    res = subprocess.run([exe, *train, "--logger", "tensorboard"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    # --logger tensorboard on the resumed (finished) cell: its metrics.jsonl rows, replayed under their names
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(_cell(grid, 0.2) / "tensorboard"))
    acc.Reload()
    rows = [json.loads(x) for x in (_cell(grid, 0.2) / "metrics.jsonl").read_text().splitlines()]
    numeric = {k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and abs(v) < float("inf")}
    assert numeric and numeric <= set(acc.Tags()["scalars"]), (numeric, acc.Tags()["scalars"])
    printed = json.loads(res.stdout.split("run directory")[0])
    assert printed == {k: before[k] for k in printed} and printed["alpha"] == 0.2 and "normalized_score" in printed
    assert f"run directory: {_cell(grid, 0.2)} (summary.json" in res.stdout
    assert _summary(grid, 0.2)["normalized_score"] == before["normalized_score"]
    res = subprocess.run([exe, "bench", "d4rl", "--datasets", "hopper-medium", "--seeds", "1", "--preset", "smoke",
                          "--out", str(grid["out"]), "--no-progress"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "| hopper-medium |" in res.stdout and f"wrote {grid['out'] / 'report.md'}, report.json and report.png" in res.stdout
    assert json.loads((grid["out"] / "report.json").read_text())["rows"] == grid["report"]["rows"]
    assert (grid["out"] / "report.md").read_text() in res.stdout


class _FakeRay:
    """Stands in for the ray module: remote tasks run at once in this process; calls are recorded."""

    def __init__(self):
        self.inits, self.remotes, self.options = [], [], []
        self._init = False

    def is_initialized(self):
        return self._init

    def init(self, address=None):
        self._init = True
        self.inits.append(address)

    def remote(self, **resources):
        fake = self

        def wrap(fn):
            class Remote:
                def options(self, **kw):
                    fake.options.append(kw)
                    return self

                def remote(self, *args):
                    fake.remotes.append((resources, args))
                    return fn(*args)

            return Remote()

        return wrap

    def get(self, ref):
        return ref


def test_ray_backend_one_task_per_cell_and_clear_error_without_ray(grid, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "ray", None)
    with pytest.raises(ValueError, match=r"pip install 'wme\[ray\]'"):
        D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(grid["out"]), backend="ray", progress=False)
    with pytest.raises(ValueError, match="backend"):
        D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(grid["out"]), backend="spark")
    fake = _FakeRay()
    monkeypatch.setitem(__import__("sys").modules, "ray", fake)
    monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
    rep = D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(grid["out"]), backend="ray", progress=False)
    assert fake.inits == ["ray://head:10001"]
    assert sorted((args[0], args[1], args[2]) for _, args in fake.remotes) == [("hopper-medium", 0.0, 1),
                                                                              ("hopper-medium", 0.2, 1)]
    assert all(r == {"num_cpus": 1, "num_gpus": 0} for r, _ in fake.remotes)
    assert fake.options and fake.options[0]["runtime_env"]["env_vars"]["WME_DATA_DIR"] == os.environ["WME_DATA_DIR"]
    assert rep["rows"] == grid["report"]["rows"]


def test_local_process_pool_reads_back_finished_cells(grid, capsys):
    """workers=2 runs the cells in spawned processes: finished cells are read back there (the config
    in each cell's config.json matches), so the report equals the sequential one."""
    rep = D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(grid["out"]), progress=True, workers=2)
    assert rep["rows"] == grid["report"]["rows"]
    printed = capsys.readouterr().out
    assert printed.count("hopper-medium alpha=") == 2 and "FAILED" not in printed
    with pytest.raises(ValueError, match="workers"):
        D.run_d4rl_grid(["hopper-medium"], ALPHAS, 1, "smoke", str(grid["out"]), workers=0)


def test_ray_backend_against_a_local_ray_instance(grid, tmp_path):
    """The real Ray path (the suite's one real Ray instance): the local instance ``start_ray`` starts, with no
    dashboard and so no jobs API, runs one smoke cell as a remote task in a Ray worker process
    (WME_DATA_DIR forwarded) and gets the same summary as the local run."""
    import socket

    import ray  # in the test extra, so this runs (never skips) wherever the tests run
    assert not ray.is_initialized()
    try:
        rep = D.run_d4rl_grid(["hopper-medium"], [0.0], 1, "smoke", str(tmp_path), backend="ray", progress=False)
        node = ray._private.worker.global_worker.node
        assert not node.address_info.get("webui_url")  # no dashboard, no jobs API
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", 8265)) != 0, "something serves the dashboard's default port"
    finally:
        ray.shutdown()
    ours = rep["rows"]["hopper-medium"]["ours"]["alpha=0"]
    local = grid["report"]["rows"]["hopper-medium"]["ours"]["alpha=0"]
    assert ours["failed"] == [] and ours["n"] == 1
    assert ours["values"] == pytest.approx(local["values"], rel=1e-5, abs=1e-4)
    assert (D.cell_dir(tmp_path, "hopper-medium", 0.0, 1) / "summary.json").is_file()


def test_run_records_the_resolved_precision_in_config_and_summary(grid):
    """config.json keeps the configured precisions ("auto" for the smoke ensemble and c_hat) and records what
    each resolved to on this machine beside them; summary.json records the same."""
    from wme.precision import resolve_precision, resolved_precisions

    cfg = json.loads((_cell(grid, 0.2) / "config.json").read_text())
    assert cfg["config"]["model"]["precision"] == "auto"
    rp = cfg["resolved_precision"]
    assert rp == resolved_precisions(cfg["config"]) and rp["model"] == resolve_precision("auto")
    assert set(rp) == {"model", "ratio", "error_model", "sac"} and set(rp.values()) <= {"float32", "bf16"}
    assert _summary(grid, 0.2)["resolved_precision"] == rp
