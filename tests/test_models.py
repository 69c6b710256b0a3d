"""Tests of the probabilistic dynamics ensemble (method.md [M7]): exact densities, ERM invariants,
per-sample gradients, sampling, early stopping, persistence, and learning on Hopper data."""

import dataclasses
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme import models
from wme.models import losses
from wme.models.fit import _make_steps


def _toy(n=400, seed=0, reward=True):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(n, 1)).astype(np.float32)
    nxt = (obs + 0.3 * np.tanh(obs) + 0.2 * act + 0.05 * rng.normal(size=obs.shape)).astype(np.float32)
    rew = (-(obs[:, 0] ** 2) + 0.01 * rng.normal(size=n)).astype(np.float32)
    return SimpleNamespace(observations=obs, actions=act, next_observations=nxt, rewards=rew)


SMALL = models.EnsembleConfig(
    num_members=3, num_elites=2, hidden_sizes=(16, 16), activation="tanh", batch_size=64, max_epochs=30, patience=5
)


def test_gaussian_nll_matches_hand_computed_values():
    mean = jnp.array([[0.0, 1.0]])
    logvar = jnp.array([[0.0, math.log(4.0)]])
    target = jnp.array([[1.0, 2.0]])
    # dim 1: N(1; 0, 1): 0.5*(1 + 0 + log 2pi); dim 2: N(2; 1, 4): 0.5*(1/4 + log 4 + log 2pi)
    expected = 0.5 * (1.0 + math.log(2 * math.pi)) + 0.5 * (0.25 + math.log(4.0) + math.log(2 * math.pi))
    np.testing.assert_allclose(np.asarray(losses.gaussian_nll(mean, logvar, target)), [expected], rtol=1e-6)
    with pytest.raises(ValueError, match="shapes disagree"):
        losses.gaussian_nll(mean, logvar, target[:, :1])


def test_log_prob_is_the_closed_form_density_in_original_units():
    data = _toy()
    model, _ = models.fit(jax.random.PRNGKey(0), data, SMALL)
    obs, act, nxt, rew = (jnp.asarray(x) for x in (data.observations, data.actions, data.next_observations, data.rewards))
    lp = np.asarray(models.log_prob(model, obs[:20], act[:20], nxt[:20], rew[:20]))
    mean, var = models.predict(model, obs[:20], act[:20])
    target = np.concatenate([np.asarray(rew[:20])[:, None], np.asarray(nxt[:20] - obs[:20])], axis=1)
    m, v = np.asarray(mean, np.float64), np.asarray(var, np.float64)
    expected = np.sum(-0.5 * (target - m) ** 2 / v - 0.5 * np.log(2 * np.pi * v), axis=-1)
    assert lp.shape == (SMALL.num_members, 20)
    np.testing.assert_allclose(lp, expected, rtol=1e-4, atol=1e-3)


def test_unit_weights_give_exactly_the_erm_loss_and_fit():
    data = _toy()
    model = models.init_ensemble(jax.random.PRNGKey(1), 2, 1, SMALL)
    train_step, eval_fn, _ = _make_steps(model, SMALL, None)
    x = jnp.asarray(np.concatenate([data.observations, data.actions], 1))
    y = jnp.asarray(np.concatenate([data.rewards[:, None], data.next_observations - data.observations], 1))
    ones = jnp.ones((x.shape[0],))
    erm = jax.jit(jax.vmap(lambda p: jnp.mean(losses.gaussian_nll(*model.network().apply({"params": p}, x)[:2], y))))(model.params)
    np.testing.assert_array_equal(np.asarray(eval_fn(model.params, x, y, ones)), np.asarray(erm))
    # fitting with weights of all ones (= w^alpha with alpha = 0) is bit-identical to ERM
    key = jax.random.PRNGKey(2)
    m_erm, h_erm = models.fit(key, data, SMALL)
    m_one, h_one = models.fit(key, data, SMALL, weights=np.ones(len(data.rewards)))
    w_alpha0 = np.random.default_rng(0).uniform(0.1, 5, size=len(data.rewards)) ** 0.0
    m_a0, _ = models.fit(key, data, SMALL, weights=w_alpha0)
    for a, b, c in zip(jax.tree_util.tree_leaves(m_erm.params), jax.tree_util.tree_leaves(m_one.params), jax.tree_util.tree_leaves(m_a0.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    np.testing.assert_array_equal(h_erm.holdout_loss, h_one.holdout_loss)


def test_weights_improve_the_weighted_held_out_loss():
    """Weighted MLE minimises the weighted loss: on fresh rows weighted by the same rule (1.9 where x_0 > 0,
    else 0.1) its elites' weighted NLL is lower than the ERM fit's and than a fit whose weights were
    shuffled against the rows (same weights, wrong rows). Margins measured at seeds 3 and 4: 0.34 to 0.49
    nats below either; the test asks 0.1."""
    data, fresh = _toy(), _toy(n=400, seed=1)
    rule = lambda d: np.where(d.observations[:, 0] > 0, 1.9, 0.1).astype(np.float32)  # noqa: E731
    w = rule(data)
    key = jax.random.PRNGKey(3)
    fits = {"erm": models.fit(key, data, SMALL)[0], "weighted": models.fit(key, data, SMALL, weights=w)[0],
            "shuffled": models.fit(key, data, SMALL, weights=np.random.default_rng(0).permutation(w))[0]}
    loss = {k: float(np.mean(models.evaluate_nll(m, fresh, rule(fresh))[np.asarray(m.elites)]))
            for k, m in fits.items()}
    assert loss["weighted"] < loss["erm"] - 0.1 and loss["weighted"] < loss["shuffled"] - 0.1, loss


def test_bad_weights_are_refused_with_one_message():
    data = _toy(n=100)
    key = jax.random.PRNGKey(3)
    w = np.ones(100, np.float32)
    with pytest.raises(ValueError, match="weights has 99 rows but the dataset has 100"):
        models.fit(key, data, SMALL, weights=w[:-1])
    with pytest.raises(ValueError, match=r"weights must have shape \(N,\) \(one weight per row\), got shape \(100, 2\)"):
        models.fit(key, data, SMALL, weights=np.ones((100, 2)))
    with pytest.raises(ValueError, match=r"weights contain 2 non-finite values \(first at row 7\)"):
        models.fit(key, data, SMALL, weights=np.where(np.isin(np.arange(100), [7, 50]), np.inf, w))
    with pytest.raises(ValueError, match=r"weights must be non-negative \(min -0.5 at row 3\)"):
        models.fit(key, data, SMALL, weights=np.where(np.arange(100) == 3, -0.5, w))
    with pytest.raises(ValueError, match=r"weights are all zero: the weighted loss would be identically 0"):
        models.fit(key, data, SMALL, weights=np.zeros(100))
    with pytest.raises(ValueError, match="holdout_weights are all zero"):
        models.fit(key, data, SMALL, weights=w, holdout=_toy(n=20, seed=1), holdout_weights=np.zeros(20))
    with pytest.raises(ValueError, match="weights has 99 rows but the dataset has 100"):
        models.evaluate_nll(models.init_ensemble(key, 2, 1, SMALL), data, w[:-1])
    # one non-zero weight: whichever side of the random hold-out split it falls on, the other side
    # is all zero, so every placement is refused; exactly n_holdout = 10 placements are held-out rows
    msgs = []
    for row in range(100):
        with pytest.raises(ValueError, match="weights are zero on all") as e:
            models.fit(key, data, SMALL, weights=(np.arange(100) == row).astype(np.float32))
        msgs.append(str(e.value))
    assert sum("on all 90 training rows (the other 10 rows are held out)" in m for m in msgs) == 10
    assert sum("on all 10 held-out rows (holdout_fraction=0.1)" in m for m in msgs) == 90
    # a (N, 1) column of weights is one weight per row (the shapes of test_weights_change_the_fit)
    big = _toy()
    m_col, _ = models.fit(key, big, SMALL, weights=np.full((400, 1), 2.0))
    m_vec, _ = models.fit(key, big, SMALL, weights=np.full(400, 2.0))
    for a, b in zip(jax.tree_util.tree_leaves(m_col.params), jax.tree_util.tree_leaves(m_vec.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_weighted_nll_equals_weighted_mean_of_log_prob():
    data = _toy()
    model, _ = models.fit(jax.random.PRNGKey(0), data, SMALL)
    w = np.random.default_rng(1).uniform(0, 2, size=len(data.rewards)).astype(np.float32)
    lp = np.asarray(models.log_prob(model, data.observations, data.actions, data.next_observations, data.rewards), np.float64)
    np.testing.assert_allclose(models.evaluate_nll(model, data, w), -(lp * w).mean(axis=1), rtol=1e-5)


def test_per_sample_grads_match_finite_differences():
    data = _toy(n=50)
    cfg = dataclasses.replace(SMALL, num_members=2, num_elites=1, hidden_sizes=(4,))
    model, _ = models.fit(jax.random.PRNGKey(0), data, cfg)
    o, a, o2, r = (jnp.asarray(x[:3]) for x in (data.observations, data.actions, data.next_observations, data.rewards))
    g = np.asarray(models.per_sample_grads(model, o, a, o2, r, member=1))
    theta, _, fn = models.member_log_prob_fn(model, member=1)
    assert g.shape == (3, theta.size)
    rng = np.random.default_rng(0)
    for j in rng.choice(theta.size, size=8, replace=False):
        eps = 1e-2
        e = jnp.zeros_like(theta).at[j].set(eps)
        fd = (np.asarray(fn(theta + e, o, a, o2, r), np.float64) - np.asarray(fn(theta - e, o, a, o2, r), np.float64)) / (2 * eps)
        np.testing.assert_allclose(g[:, j], fd, rtol=2e-2, atol=2e-3)
    # the flat function agrees with the ensemble's log_prob for that member
    np.testing.assert_allclose(np.asarray(fn(theta, o, a, o2, r)), np.asarray(models.log_prob(model, o, a, o2, r)[1]), rtol=1e-5)


def test_step_samples_match_the_predictive_gaussian():
    data = _toy()
    model, _ = models.fit(jax.random.PRNGKey(0), data, SMALL)
    o = jnp.repeat(jnp.asarray(data.observations[:1]), 20000, 0)
    a = jnp.repeat(jnp.asarray(data.actions[:1]), 20000, 0)
    s2, r = models.step(model, o, a, jax.random.PRNGKey(5), member=0)
    mean, var = models.predict(model, o[:1], a[:1])
    np.testing.assert_allclose(np.mean(np.asarray(r)), float(mean[0, 0, 0]), atol=4 * math.sqrt(float(var[0, 0, 0]) / 20000) + 1e-6)
    np.testing.assert_allclose(np.var(np.asarray(s2 - o)[:, 0]), float(var[0, 0, 1]), rtol=0.05)
    det, _ = models.step(model, o[:1], a[:1], jax.random.PRNGKey(5), member=0, deterministic=True)
    np.testing.assert_allclose(np.asarray(det - o[:1])[0], np.asarray(mean[0, 0, 1:]), rtol=1e-5, atol=1e-6)
    # random elites only
    s_many, _ = models.step(model, o[:64], a[:64], jax.random.PRNGKey(6), deterministic=True)
    elite_means = np.asarray(models.predict(model, o[:1], a[:1])[0])[np.asarray(model.elites), 0, 1:] + np.asarray(o[:1])
    dist = np.min(np.abs(np.asarray(s_many)[:, None, :] - elite_means[None]).max(-1), axis=1)
    assert dist.max() < 1e-5
    known = dataclasses.replace(SMALL, learn_reward=False)
    m2, _ = models.fit(jax.random.PRNGKey(0), data, known)
    with pytest.raises(ValueError, match="reward_fn"):
        models.step(m2, o[:2], a[:2], jax.random.PRNGKey(0))
    _, r2 = models.step(m2, o[:2], a[:2], jax.random.PRNGKey(0), reward_fn=lambda s, u: -s[:, 0])
    np.testing.assert_allclose(np.asarray(r2), -np.asarray(o[:2, 0]))


def test_early_stopping_respects_patience_and_keeps_best():
    data = _toy(n=300)
    cfg = dataclasses.replace(SMALL, max_epochs=2000, patience=3, learning_rate=3e-2, epochs_per_chunk=7)
    model, hist = models.fit(jax.random.PRNGKey(0), data, cfg)
    assert hist.stopped_early and hist.epochs < 2000
    # stopped exactly when the last member ran out of patience
    assert hist.epochs == int(hist.best_epoch.max()) + cfg.patience
    np.testing.assert_allclose(hist.best_holdout, hist.holdout_loss.min(axis=0), rtol=1e-6)
    assert list(hist.elites) == sorted(np.argsort(hist.best_holdout)[: cfg.num_elites].tolist())


def test_shared_early_stopping_loop_keeps_each_members_best_and_is_chunk_independent():
    """wme.early_stopping on a toy problem: theta_e rises by 1 per epoch (one SGD step of lr 1 on
    -sum theta), the score (theta_e - target_e)^2 is best at epoch target_e, so member e's best
    epoch is target_e and the fit stops when the last member's patience runs out."""
    import optax

    from wme.early_stopping import TrainingLoop, fit_with_early_stopping, holdout_split

    loop = TrainingLoop(loss=lambda p, d, b: (-jnp.sum(p["t"]), p["t"]), score=lambda p, d: (p["t"] - d) ** 2,
                        draw=lambda key, d: (key, jnp.zeros((1,))), optimizer=optax.sgd(1.0))

    def run(target, **kw):
        kw = {"max_epochs": 50, "patience": 3, "epochs_per_chunk": 4, **kw}
        return fit_with_early_stopping(loop, {"t": jnp.zeros(2)}, jax.random.PRNGKey(0), jnp.asarray(target), **kw)

    epochs = np.arange(1, 8, dtype=np.float32)[:, None]
    for chunk in (1, 3, 50):
        r = run([2.0, 4.0], epochs_per_chunk=chunk)
        assert r.epochs == 7 and r.stopped_early  # 4 (member 1's best) + patience 3
        np.testing.assert_array_equal(np.asarray(r.best_params["t"]), [2.0, 4.0])
        np.testing.assert_array_equal(np.asarray(r.best_epoch), [2, 4])
        np.testing.assert_array_equal(r.score, (epochs - [2.0, 4.0]) ** 2)
        np.testing.assert_array_equal(r.train_loss, np.broadcast_to(epochs - 1, (7, 2)))
    capped = run([2.0, 4.0], max_epochs=3)
    assert capped.epochs == 3 and not capped.stopped_early
    np.testing.assert_array_equal(np.asarray(capped.best_params["t"]), [2.0, 3.0])
    flat = run([0.0, 0.0], patience=2)  # never improves on the initial parameters
    assert flat.epochs == 2 and flat.stopped_early
    np.testing.assert_array_equal(np.asarray(flat.best_params["t"]), [0.0, 0.0])
    np.testing.assert_array_equal(np.asarray(flat.best_epoch), [0, 0])
    # the hold-out split: round(n * fraction) rows, capped, at least one, leaving min_train rows
    assert [holdout_split(jax.random.PRNGKey(0), 10, f, max_rows=m, min_train=t)[1].size
            for f, m, t in ((0.5, None, 0), (0.5, 3, 0), (0.0, None, 0), (0.01, None, 0), (0.99, None, 1))] == [5, 3, 0, 1, 9]


def test_fit_configs_share_the_early_stopping_fields_with_their_own_defaults():
    from wme.early_stopping import EarlyStoppingConfig
    from wme.models.error_model import ErrorModelConfig
    from wme.ratio import RatioConfig

    shared = [f.name for f in dataclasses.fields(EarlyStoppingConfig)]
    assert shared == ["learning_rate", "weight_decay", "batch_size", "max_epochs", "patience", "holdout_fraction",
                      "epochs_per_chunk"]
    defaults = {
        models.EnsembleConfig: (1e-3, 1e-5, 512, 1000, 5, 0.1, None),
        ErrorModelConfig: (5e-3, 0.0, 512, 200, 5, 0.1, 10),
        RatioConfig: (1e-3, 1e-4, 32, 1000, 20, 0.1, 10),
    }
    for cls, values in defaults.items():
        assert issubclass(cls, EarlyStoppingConfig)
        assert tuple(getattr(cls(), name) for name in shared) == values, cls.__name__


def test_warm_start_and_save_load(tmp_path):
    data = _toy()
    m, _ = models.fit(jax.random.PRNGKey(0), data, SMALL)
    models.save_model(m, str(tmp_path / "m"))
    m2 = models.load_model(str(tmp_path / "m"))
    lp1 = models.log_prob(m, data.observations, data.actions, data.next_observations, data.rewards)
    lp2 = models.log_prob(m2, data.observations, data.actions, data.next_observations, data.rewards)
    np.testing.assert_array_equal(np.asarray(lp1), np.asarray(lp2))
    np.testing.assert_array_equal(np.asarray(m.elites), np.asarray(m2.elites))
    # a warm start with zero epochs returns the init model unchanged
    m3, h3 = models.fit(jax.random.PRNGKey(9), data, SMALL, init=m2, max_epochs=0)
    np.testing.assert_array_equal(np.asarray(models.log_prob(m3, data.observations, data.actions, data.next_observations, data.rewards)), np.asarray(lp1))
    with pytest.raises(FileNotFoundError):
        models.load_model(str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="different network"):
        models.fit(jax.random.PRNGKey(0), data, dataclasses.replace(SMALL, hidden_sizes=(8,)), init=m)


def test_presets():
    p = models.pendulum_model_config()
    assert p.num_members == 1 and p.hidden_sizes == (8,) and p.activation == "tanh" and p.state_independent_logvar
    assert not p.learn_reward and p.batch_size == 32 and p.patience == 20
    assert models.mopo_model_config().hidden_sizes == (200,) * 4
    assert models.paper_d4rl_model_config().hidden_sizes == (256,) * 6
    with pytest.raises(ValueError, match="unknown model preset"):
        models.model_preset("nope")


def test_training_lowers_heldout_nll_on_hopper_random_data():
    from wme.data import collect_random

    data = collect_random("Hopper-v5", 3000, seed=0)
    train, holdout = data.split_by_episodes(holdout_fraction=0.2, seed=0)
    cfg = models.EnsembleConfig(num_members=3, num_elites=2, hidden_sizes=(64, 64), batch_size=128, max_epochs=40, patience=5)
    untrained, _ = models.fit(jax.random.PRNGKey(0), train, cfg, max_epochs=0)
    fitted, hist = models.fit(jax.random.PRNGKey(0), train, cfg)
    # (a) the fit's own held-out rows: mean NLL falls by a wide margin from the untrained model
    assert np.all(hist.best_holdout < hist.holdout_loss[0] + 0.0)
    assert np.all(hist.best_holdout < models.evaluate_nll(untrained, train) - 10.0)
    # (b) whole episodes never seen in training: the median per-sample NLL falls by > 10 nats.
    # (The mean on unseen episodes is dominated by a few contact/fall transitions whose
    # NLL is in the thousands for a sharp model fitted on 2.4k random-policy rows.)
    args = (holdout.observations, holdout.actions, holdout.next_observations, holdout.rewards)
    before = np.median(-np.asarray(models.log_prob(untrained, *args)), axis=1)
    after = np.median(-np.asarray(models.log_prob(fitted, *args)), axis=1)
    assert np.all(after < before - 10.0), (before, after)
