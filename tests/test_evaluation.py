"""Policy evaluation routine (ERM, Algorithm 2, Algorithm 1) on the paper's pendulum."""

import dataclasses

import jax
import numpy as np
import pytest

from wme import models, ratio
from wme.algorithms import EvaluationConfig, evaluate
from wme.algorithms.evaluation import full_proximal_coefficient, lsdg_coefficient
from wme.envs import evaluation_initial_states, generate_offline_dataset, make_swing_up_policy, pendulum_reward

SMOKE = EvaluationConfig(num_iterations=2, refit_max_epochs=40, eval_episodes=64, num_sim_samples=300,
                         lsdg_num_chains=64, lsdg_num_steps=50, full_refit_max_epochs=20)
MODEL = models.pendulum_model_config(max_epochs=300)
RATIO = ratio.RatioConfig(max_epochs=30)


def _reward(s, a):
    return pendulum_reward(s, a)


@pytest.fixture(scope="module")
def setup():
    """The ERM model is fitted by a direct call of models.fit (not through evaluate), with the key
    evaluate(PRNGKey(0)) uses for its own ERM fit (the first half of split(key))."""
    policy = make_swing_up_policy(0.0)
    data = generate_offline_dataset(seed=0)
    erm_model, _ = models.fit(jax.random.split(jax.random.PRNGKey(0))[0], data, MODEL)
    erm = evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE,
                   model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method="erm", erm_model=erm_model)
    return policy, data, erm


@pytest.fixture(scope="module")
def simplified(setup):
    policy, data, erm = setup
    return evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, config=SMOKE,
                    model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method="simplified",
                    erm_model=erm.model)


def _leaves(m):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(m.params)]


def _direct_loss(model, data, w):
    """-(1/N) sum_n w_n ln P_theta(s'_n | s_n, a_n) of the one-member model, straight from log_prob."""
    lp = np.asarray(models.log_prob(model, data.observations, data.actions, data.next_observations), np.float64)[0]
    return float(-np.mean(np.asarray(w, np.float64) * lp))


@pytest.mark.parametrize("method", ["simplified", "full"])
def test_alpha_zero_returns_exactly_an_independent_erm_fit(setup, method):
    """evaluate fits its own ERM model here (no erm_model): with alpha = 0 the weights are exactly
    ones, no re-fit happens, and the returned model is bit-identical to the separately fitted one."""
    policy, data, erm = setup
    res = evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE,
                   model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method=method, alpha=0.0)
    assert res.history[0]["erm_epochs"] > 0  # evaluate fitted the ERM model itself
    for a, b in zip(_leaves(res.model), _leaves(erm.model)):
        np.testing.assert_array_equal(a, b)
    assert res.weights.shape == (data.size,) and np.all(res.weights == 1.0)
    assert res.selected_iteration == 0 and res.estimate == erm.estimate
    assert [h["refit_epochs"] for h in res.history[:-1]] == [0] * SMOKE.num_iterations
    for h in res.history:
        assert h["ess"] == 1.0 and h["max_weight"] == 1.0
        assert h["weighted_loss"] == h["nll"] == res.history[0]["nll"]
    assert res.history[0]["nll"] == pytest.approx(_direct_loss(erm.model, data, np.ones(data.size)), rel=1e-5)


def test_simplified_history_and_weights(setup, simplified):
    policy, data, erm = setup
    res = simplified
    assert len(res.history) == SMOKE.num_iterations + 1
    assert all(0 < h["ess"] <= 1 for h in res.history)
    np.testing.assert_allclose(np.mean(res.weights), 1.0, rtol=1e-5)
    # the selected checkpoint's diagnostics, recomputed from its model and weights by hand
    w = np.asarray(res.weights, np.float64)
    h = res.history[res.selected_iteration]
    assert h["ess"] == pytest.approx(w.sum() ** 2 / (w.size * np.sum(w**2)), rel=1e-5)
    assert h["max_weight"] == pytest.approx(w.max(), rel=1e-6)
    assert h["weighted_loss"] == pytest.approx(_direct_loss(res.model, data, w), rel=1e-4)
    assert h["nll"] == pytest.approx(_direct_loss(res.model, data, np.ones_like(w)), rel=1e-4)
    assert res.history[0]["estimate"] == pytest.approx(
        evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, config=SMOKE, model_config=MODEL,
                 reward_fn=_reward, method="erm", erm_model=erm.model).estimate)
    # the weighted re-fit actually changes the model
    assert any(np.max(np.abs(a - b)) > 1e-4 for a, b in zip(_leaves(res.checkpoint_models[1]), _leaves(erm.model)))
    sel = int(np.argmin([h["weighted_loss"] for h in res.history]))
    assert res.selected_iteration == sel


def test_full_weighted_fit_scheme_runs_and_refuses_large_models(setup, simplified):
    """The earlier Algorithm 1 (full_scheme="weighted_fit", an ablation since the descent scheme became
    the default): Algorithm 2's re-fit, then the surrogate centred at it."""
    policy, data, erm = setup
    res = evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, config=SMOKE,
                   model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method="full", erm_model=erm.model,
                   full_scheme="weighted_fit")
    assert len(res.history) == SMOKE.num_iterations + 1
    assert all(h["grad_norm"] > 0 for h in res.history[:-1])
    # same key and ERM start as Algorithm 2's run: checkpoint 0 (ERM model, first ratio fit) is identical
    for k in ("estimate", "standard_error", "weighted_loss", "nll", "ess", "max_weight"):
        assert res.history[0][k] == simplified.history[0][k], k
    # ... and the re-fits differ: the z-term (non-zero c) moved Algorithm 1 away from Algorithm 2
    assert all(h["lsdg_coef_norm"] > 0 for h in res.history[:-1])
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(res.checkpoint_models[1]),
                                                         _leaves(simplified.checkpoint_models[1])))
    for h in res.history[:-1]:  # the per-iteration trust region (weight space) is what was used
        assert h["full_proximal"] == pytest.approx(
            full_proximal_coefficient(SMOKE.full_proximal, h["lsdg_dlogw"], SMOKE.full_max_log_weight_change))
        assert h["full_proximal"] >= SMOKE.full_proximal and h["wfit_epochs"] >= 1
        # the linearised z-step c / rho changes log w by at most full_max_log_weight_change
        assert h["lsdg_dlogw"] / h["full_proximal"] <= SMOKE.full_max_log_weight_change * (1 + 1e-6)
    # the returned checkpoint has the lowest weighted loss, and that loss is its own (model, weights)'s
    assert res.selected_iteration == int(np.argmin([h["weighted_loss"] for h in res.history]))
    assert res.model is res.checkpoint_models[res.selected_iteration]
    assert res.history[res.selected_iteration]["weighted_loss"] == pytest.approx(
        _direct_loss(res.model, data, res.weights), rel=1e-4)
    bad = [dict(full_proximal_centre="nope"), dict(full_scheme="nope"),
           dict(full_scheme="authors", full_proximal_centre="previous"), dict(full_authors_keep="nope"),
           dict(full_descent_accept_ratio=1.0), dict(full_descent_rho_increase=1.0), dict(full_proximal=0.0)]
    for kw, match in zip(bad, ["full_proximal_centre must", "full_scheme must", "conflicts with full_scheme",
                               "full_authors_keep", "full_descent_accept_ratio", "full_descent_rho_increase",
                               "full_proximal > 0"]):
        with pytest.raises(ValueError, match=match):
            evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, config=SMOKE, model_config=MODEL,
                     reward_fn=_reward, method="full", erm_model=erm.model, **kw)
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


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_lsdg_coefficient_is_gradient_of_self_normalised_weighted_loss(alpha):
    """Weights w_theta(x) = exp(theta . f(x)) have grad ln w = f exactly, so z = f. L_hat uses the
    weights w^alpha renormalised to mean 1; -lsdg_coefficient must equal grad L_hat through the
    weights, exactly (autodiff). Dropping the renormalisation term zbar fails this test."""
    import jax.numpy as jnp

    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(3), 3)
    n, p = 200, 6
    f = jax.random.normal(k1, (n, p)) + 0.7  # mean far from 0, as an estimated z on D is
    lnp = jax.random.normal(k2, (n,)) * 2.0 - 1.0
    theta = 0.3 * jax.random.normal(k3, (p,))

    def loss(th):
        wa = jnp.exp(alpha * (f @ th))
        return -jnp.mean(wa / jnp.mean(wa) * lnp)

    wa = jnp.exp(alpha * (f @ theta))
    w = wa / jnp.mean(wa)
    c = lsdg_coefficient(w, lnp, f, alpha)
    np.testing.assert_allclose(np.asarray(-c), np.asarray(jax.grad(loss)(theta)), rtol=1e-4, atol=1e-6)
    c_old = alpha * (w * lnp) @ f / n  # the formula without the renormalisation term
    assert float(jnp.linalg.norm(c_old - c)) > 0.1 * float(jnp.linalg.norm(c))
    with pytest.raises(ValueError, match="need w"):
        lsdg_coefficient(w, lnp[:-1], f)


def test_full_proximal_coefficient():
    assert full_proximal_coefficient(10.0, 2.0, 0.5) == 10.0  # step c/10 changes log w by 0.2 < 0.5
    assert full_proximal_coefficient(10.0, 40.0, 0.5) == 80.0  # raised: c/80 changes log w by 0.5
    assert full_proximal_coefficient(10.0, 40.0, None) == 10.0


DESCENT_STOPS = ("max_iterations", "max_backtracks", "rho_max", "resolution", "converged")


def test_full_descent_scheme(setup, simplified):
    """Algorithm 1's default scheme, the descent on L_hat + R: each checkpoint is an accepted iterate,
    and with no noise slack every accepted step decreased the objective re-estimated with common random
    numbers at theta_{j-1} and theta_j (descent_reference -> descent_objective) by at least
    accept_ratio x the predicted decrease; the weights of a checkpoint are those of that comparison
    (memoised), so its weighted loss + R is the descent objective; the gradient norms are recorded."""
    from wme.algorithms.full_surrogate import flat_weighted_nll

    policy, data, erm = setup
    cfg = dataclasses.replace(SMOKE, num_iterations=3, full_descent_noise_factor=0.0, full_start="erm")
    res = evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, config=cfg, model_config=MODEL,
                   ratio_config=RATIO, reward_fn=_reward, method="full", erm_model=erm.model)
    assert cfg.full_scheme == "descent"
    hist = res.history
    assert 2 <= len(hist) <= cfg.num_iterations + 1
    assert [h["iteration"] for h in hist] == list(range(len(hist)))
    assert hist[-1]["descent_stop"] in DESCENT_STOPS
    if len(hist) < cfg.num_iterations + 1:
        assert hist[-1]["descent_stop"] != "max_iterations"
    # checkpoint 0: the ERM model with Algorithm 2's checkpoint-0 draws (same key)
    for k in ("estimate", "weighted_loss", "ess", "max_weight"):
        assert hist[0][k] == simplified.history[0][k], k
    assert hist[0]["accepted"] is False and all(h["accepted"] for h in hist[1:])
    for j, h in enumerate(hist):
        assert h["grad_norm"] > 0 and h["grad_norm_unregularised"] > 0 and h["lsdg_coef_norm"] > 0
        model, w = res.checkpoint_models[j], np.asarray(res.checkpoint_weights[j])
        theta, _, _, reg = flat_weighted_nll(model, data, model.config)
        assert h["weighted_loss"] == pytest.approx(_direct_loss(model, data, w), rel=1e-4)
        assert h["descent_objective"] == pytest.approx(h["weighted_loss"] + float(reg(theta)), rel=1e-4, abs=1e-5)
        if j == 0:
            continue
        prev = hist[j - 1]
        assert h["rho"] >= prev["rho_floor"] * (1 - 1e-6)
        assert h["descent_predicted"] > 0 and h["descent_tolerance"] == 0.0
        assert h["descent_objective"] <= h["descent_reference"] - cfg.full_descent_accept_ratio * h["descent_predicted"]
        assert h["descent_actual"] == pytest.approx(h["descent_reference"] - h["descent_objective"], rel=1e-5)
        assert len(prev["descent_fit_epochs"]) == h["backtracks"] + 1 and prev["refit_epochs"] >= 1
        assert any(np.max(np.abs(a - b)) > 0 for a, b in zip(_leaves(model), _leaves(res.checkpoint_models[j - 1])))
    assert res.selected_iteration == int(np.argmin([h["weighted_loss"] for h in hist]))
    assert res.model is res.checkpoint_models[res.selected_iteration]



def test_full_descent_starts_where_algorithm2_ends(setup, simplified):
    """full_start="simplified" (the default): Algorithm 1 runs Algorithm 2's iterations with the same keys (its
    start_history is Algorithm 2's history) and descends from its returned model: checkpoint 0 is that model
    with Algorithm 2's Monte-Carlo estimate; given as start_model (with its selected iteration) the run is the
    same. Every accepted step cleared the measured-decrease margin of 2 replicate key pairs."""
    policy, data, erm = setup
    kw = dict(config=SMOKE, model_config=MODEL, ratio_config=RATIO, reward_fn=_reward, method="full",
              erm_model=erm.model)
    assert SMOKE.full_start == "simplified" and SMOKE.full_descent_noise_replicates == 2
    res = evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, **kw)
    assert [h["weighted_loss"] for h in res.start_history] == [h["weighted_loss"] for h in simplified.history]
    for a, b in zip(_leaves(res.checkpoint_models[0]), _leaves(simplified.model)):
        np.testing.assert_array_equal(a, b)
    assert res.history[0]["estimate"] == simplified.estimate
    for h in res.history[1:]:
        assert h["descent_tolerance"] > 0
        assert h["descent_actual"] - h["descent_tolerance"] >= SMOKE.full_descent_accept_ratio * h["descent_predicted"]
    given = evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, start_model=simplified.model,
                     start_iteration=simplified.selected_iteration, **kw)
    assert given.start_history == [] and given.estimate == res.estimate
    assert [h["weighted_loss"] for h in given.history] == [h["weighted_loss"] for h in res.history]
    for kw2, match in [(dict(full_start="nope"), "full_start must"),
                       (dict(full_descent_noise_replicates=1), "full_descent_noise_replicates must be >= 2"),
                       (dict(full_descent_confidence=1.0), "full_descent_confidence")]:
        with pytest.raises(ValueError, match=match):
            evaluate(jax.random.PRNGKey(0), data, policy, evaluation_initial_states, **{**kw, **kw2})


def test_full_authors_scheme_runs(setup, simplified):
    """The authors' Algorithm 1 (full_scheme="authors"): K iterations of the weighted re-fit whose z-term
    enters only the early-stopping score; the same checkpoint 0 as Algorithm 2 (same key)."""
    policy, data, erm = setup
    res = evaluate(jax.random.PRNGKey(1), data, policy, evaluation_initial_states, config=SMOKE, model_config=MODEL,
                   ratio_config=RATIO, reward_fn=_reward, method="full", erm_model=erm.model, full_scheme="authors")
    assert len(res.history) == SMOKE.num_iterations + 1
    assert res.history[0]["weighted_loss"] == simplified.history[0]["weighted_loss"]
    for h in res.history[:-1]:
        assert h["full_proximal"] == SMOKE.full_authors_proximal == 0.0
        assert 1 <= h["refit_epochs"] <= SMOKE.full_refit_max_epochs and 0 <= h["refit_best_epoch"] <= h["refit_epochs"]
        assert h["grad_norm"] > 0 and h["lsdg_coef_norm"] > 0
    assert res.selected_iteration == int(np.argmin([h["weighted_loss"] for h in res.history]))


def test_fit_with_the_linear_term_in_the_score_only(setup, simplified):
    """models.fit(linear_in_loss=False): the z-term (and proximal term) enter the early-stopping score
    only. The gradient steps are exactly Algorithm 2's (same key: identical per-epoch training records
    and, after as many epochs, identical parameters), while the stopping epoch differs: with
    c = -M d (d the direction in which Algorithm 2's fit moves) the score rises from the first epoch,
    so patience runs out at epoch `patience` with best epoch 0. With the term in the loss the steps differ."""
    from jax.flatten_util import ravel_pytree

    from wme.algorithms.full_surrogate import stacked_coef

    _, data, erm = setup
    cfg = dataclasses.replace(MODEL, holdout_fraction=0.0)
    w = simplified.weights
    key = jax.random.PRNGKey(5)
    a_model, a = models.fit(key, data, cfg, weights=w, init=erm.model, max_epochs=200)
    assert a.epochs > cfg.patience + 1
    flat = lambda m: ravel_pytree(m.member_params(0))[0]  # noqa: E731
    d = flat(a_model) - flat(erm.model)
    coef = stacked_coef(erm.model, -1e4 * d / float(np.linalg.norm(d)))
    b_model, b = models.fit(key, data, cfg, weights=w, init=erm.model, linear_coef=coef, linear_in_loss=False,
                            keep="last", max_epochs=200)
    assert b.epochs == cfg.patience and int(b.best_epoch[0]) == 0 and b.epochs < a.epochs
    np.testing.assert_array_equal(b.train_loss, a.train_loss[: b.epochs])
    assert not np.allclose(b.holdout_loss, a.holdout_loss[: b.epochs])  # the scores differ
    a20_model, _ = models.fit(key, data, cfg, weights=w, init=erm.model, max_epochs=cfg.patience, keep="last")
    for x, y in zip(_leaves(b_model), _leaves(a20_model)):
        np.testing.assert_array_equal(x, y)
    _, c = models.fit(key, data, cfg, weights=w, init=erm.model, linear_coef=coef, max_epochs=3)
    assert not np.allclose(c.train_loss, a.train_loss[:3])  # in the loss, the term changes the steps
    with pytest.raises(ValueError, match="keep must be"):
        models.fit(key, data, cfg, weights=w, init=erm.model, keep="nope")
