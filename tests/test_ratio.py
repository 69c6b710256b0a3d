"""Tests of wme.ratio (method.md [M8]): closed-form Gaussian density ratios, helpers, warm start,
input validation, gradient and closed-form LOO checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import spearmanr

import wme.ratio as R

MU = np.array([0.5, -0.3])
M_QUAD, S_QUAD = 0.3, 0.7


def linear_case(n_ref=1000, n_target=1000, seed=0):
    """x_ref ~ N(0, I_2), x_target ~ N(mu, I_2): log ratio = mu.x - |mu|^2/2 (linear)."""
    rng = np.random.default_rng(seed)
    xr = rng.normal(size=(n_ref, 2)).astype(np.float32)
    xt = (rng.normal(size=(n_target, 2)) + MU).astype(np.float32)
    return xr, xt, xr.astype(np.float64) @ MU - 0.5 * MU @ MU


def quad_case(n=1000, seed=0):
    """x_ref ~ N(0, I_2), x_target ~ N(0.3, 0.7^2 I_2): quadratic log ratio."""
    rng = np.random.default_rng(seed)
    xr = rng.normal(size=(n, 2)).astype(np.float32)
    xt = (M_QUAD + S_QUAD * rng.normal(size=(n, 2))).astype(np.float32)
    x = xr.astype(np.float64)
    log_r = (-0.5 * np.sum((x - M_QUAD) ** 2, 1) / S_QUAD**2 - 2 * np.log(S_QUAD)
             + 0.5 * np.sum(x**2, 1))
    return xr, xt, log_r


def accuracy(est, xr, true_log_r):
    """(Spearman rho, median relative error) of the mean-1 weights on the ref samples."""
    w = np.asarray(R.compute_weights(est, xr, clip=None), np.float64)
    wt = np.exp(true_log_r)
    wt /= wt.mean()
    return spearmanr(w, wt).statistic, float(np.median(np.abs(w - wt) / wt))


# ---------------------------------------------------------------------------------------
# closed-form Gaussian ratios
# ---------------------------------------------------------------------------------------
def test_logistic_recovers_linear_log_ratio():
    xr, xt, log_r = linear_case()
    est = R.fit(xr, xt, "logistic", seed=0)
    rho, rel = accuracy(est, xr, log_r)
    # observed rho 0.996, rel 0.037 (constant weights would give rel 0.40)
    assert rho > 0.98
    assert rel < 0.07
    # the log-ratio is linear: its slope in raw units must be mu
    slope = np.asarray(est.params["w"]) / np.asarray(est.features.normalizer.std)
    np.testing.assert_allclose(slope, MU, atol=0.06)
    assert est.history["converged"][0]


@pytest.mark.parametrize("balanced", [True, False])
def test_class_prior_offset_gives_unnormalised_log_ratio(balanced):
    """With N_D = 1000, N_S = 400 both conventions must estimate log p_t/p_r itself
    (constant included): balanced -> log w = logit, natural -> log w = log(N_D/N_S) + logit."""
    xr, xt, log_r = linear_case(n_target=400)
    est = R.fit(xr, xt, "logistic", balance_classes=balanced)
    expected_offset = 0.0 if balanced else np.log(1000 / 400)
    assert est.log_offset == pytest.approx(expected_offset)
    err = np.mean(np.abs(np.asarray(est.log_weights(xr)) - log_r))
    assert err < 0.05  # observed 0.015 (balanced) / 0.018 (natural); omitting the offset: 0.9


# observed (rho, rel) on seed 0: rbf (0.990, 0.064), rff (0.982, 0.131),
# mlp (0.971, 0.139), ulsif (0.991, 0.082); constant weights give rel 0.54
QUAD_THRESHOLDS = {
    "rbf": (0.97, 0.10),
    "rff": (0.96, 0.17),
    "mlp": (0.95, 0.18),
    "ulsif": (0.97, 0.12),
}


@pytest.mark.parametrize("method", sorted(QUAD_THRESHOLDS))
def test_nonlinear_estimators_on_quadratic_log_ratio(method):
    xr, xt, log_r = quad_case()
    overrides = {"max_epochs": 300} if method == "mlp" else {}
    est = R.fit(xr, xt, method, seed=0, **overrides)
    rho, rel = accuracy(est, xr, log_r)
    min_rho, max_rel = QUAD_THRESHOLDS[method]
    assert rho > min_rho, (method, rho)
    assert rel < max_rel, (method, rel)
    w = np.asarray(est.weights(xr))
    assert w.shape == (1000,) and np.all(np.isfinite(w)) and np.all(w > 0)


def test_mlp_early_stopping_and_chunk_invariance():
    """Patience is applied per epoch inside the scan: the result cannot depend on the chunk."""
    xr, xt, _ = quad_case(n=200, seed=3)
    kw = dict(max_epochs=40, patience=3, learning_rate=1e-2, seed=1)
    a = R.fit(xr, xt, "mlp", epochs_per_chunk=3, **kw)
    b = R.fit(xr, xt, "mlp", epochs_per_chunk=10, **kw)
    assert a.history["val_loss"] == b.history["val_loss"]
    for la, lb in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    # replay the patience rule on the recorded losses: the run stops at the first epoch 3 epochs past
    # the best one (the start counts as epoch 0), else after max_epochs; the best epoch is the argmin
    best_val, best_ep, stop = a.history["init_val_loss"][0], 0, kw["max_epochs"]
    for epoch, v in enumerate(a.history["val_loss"], start=1):
        if v < best_val:
            best_val, best_ep = v, epoch
        if epoch - best_ep >= kw["patience"]:
            stop = epoch
            break
    assert len(a.history["val_loss"]) == stop and a.history["best_epoch"][0] == best_ep
    assert a.history["best_val_loss"][0] == pytest.approx(
        min([a.history["init_val_loss"][0]] + a.history["val_loss"]))


# ---------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------
def test_weight_helpers():
    rng = np.random.default_rng(0)
    w = rng.lognormal(size=257)
    wn = R.normalize_weights(w)
    assert isinstance(wn, np.ndarray)
    assert wn.mean() == pytest.approx(1.0, abs=1e-12)
    assert float(jnp.mean(R.normalize_weights(jnp.asarray(w, jnp.float32)))) == pytest.approx(1, abs=1e-6)

    ones = R.power_weights(w, 0.0)
    assert np.array_equal(ones, np.ones_like(w))
    np.testing.assert_allclose(R.power_weights(w, 1.0), wn, rtol=1e-12)
    np.testing.assert_allclose(R.power_weights(np.log(w), 1.0, log=True), wn, rtol=1e-10)
    half = R.power_weights(w, 0.5)
    np.testing.assert_allclose(half, np.sqrt(w) / np.sqrt(w).mean(), rtol=1e-12)
    np.testing.assert_allclose(R.power_weights(np.log(w), 0.5, log=True), half, rtol=1e-10)
    assert np.array_equal(np.asarray(R.power_weights(jnp.asarray(np.log(w)), 0.0, log=True)),
                          np.ones(257, np.float32))
    with pytest.warns(UserWarning):
        R.power_weights(w, 1.5)

    assert R.effective_sample_size(np.full(50, 3.7)) == pytest.approx(50.0)
    assert R.effective_sample_size(np.array([1.0, 0.0, 0.0, 0.0])) == pytest.approx(1.0)

    clipped = R.clip_log_weights(np.array([-20.0, -1.0, 0.5, 30.0]), -10.0, 10.0)
    np.testing.assert_array_equal(clipped, [-10.0, -1.0, 0.5, 10.0])


def test_compute_weights_pipeline():
    xr, xt, _ = linear_case()  # same shapes as above: no new compilation
    est = R.fit(xr, xt, "logistic")
    w = np.asarray(R.compute_weights(est, xr))
    assert w.mean() == pytest.approx(1.0, abs=1e-5)
    raw = np.exp(np.asarray(est.log_weights(xr), np.float64))
    np.testing.assert_allclose(w, raw / raw.mean(), rtol=1e-4)
    # alpha scales the clipped log-weights; clip bounds the spread
    w02 = np.asarray(R.compute_weights(est, xr, alpha=0.2))
    np.testing.assert_allclose(w02, raw**0.2 / np.mean(raw**0.2), rtol=1e-4)
    assert np.array_equal(np.asarray(R.compute_weights(est, xr, alpha=0.0)), np.ones(1000))
    wc = np.asarray(R.compute_weights(est, xr, clip=(-0.1, 0.1)))
    assert wc.max() / wc.min() <= np.exp(0.2) * (1 + 1e-5)
    assert wc.mean() == pytest.approx(1.0, abs=1e-5)
    # log_weights is traceable (usable inside other jitted code)
    np.testing.assert_allclose(np.asarray(jax.jit(est.log_weights)(xr)),
                               np.asarray(est.log_weights(xr)), rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------------------------------
# warm start
# ---------------------------------------------------------------------------------------
def test_warm_start_logistic_and_rbf():
    xr, xt, _ = quad_case(seed=2)
    first = R.fit(xr, xt, "rbf", tol=1e-3)
    again = R.fit(xr, xt, "rbf", init=first)
    # L-BFGS restarts exactly at the previous solution, with the same centres
    assert again.history["loss"][0] == pytest.approx(first.history["final_loss"][0], rel=1e-6)
    np.testing.assert_array_equal(np.asarray(again.features.centers),
                                  np.asarray(first.features.centers))
    assert again.history["final_loss"][0] <= first.history["final_loss"][0] + 1e-7

    xr, xt, _ = linear_case(seed=5)
    cold = R.fit(xr, xt, "logistic")
    warm = R.fit(xr, xt, "logistic", init=cold)
    assert len(warm.history["loss"]) < len(cold.history["loss"])
    assert warm.history["loss"][0] == pytest.approx(cold.history["final_loss"][0], rel=1e-6)


def test_warm_start_mlp():
    xr, xt, _ = quad_case(n=200, seed=4)
    kw = dict(max_epochs=10, patience=5, learning_rate=1e-2)
    first = R.fit(xr, xt, "mlp", **kw)
    again = R.fit(xr, xt, "mlp", init=first, **kw)  # same seed -> same hold-out split
    assert again.history["init_val_loss"][0] == pytest.approx(first.history["best_val_loss"][0],
                                                              rel=1e-5)
    fresh_start = first.history["init_val_loss"][0]
    assert again.history["init_val_loss"][0] < fresh_start - 0.01
    with pytest.raises(ValueError, match="hidden_sizes"):
        R.fit(xr, xt, "mlp", init=first, hidden_sizes=(8,))


# ---------------------------------------------------------------------------------------
# broken inputs
# ---------------------------------------------------------------------------------------
def test_invalid_inputs_raise():
    rng = np.random.default_rng(0)
    good = np.concatenate([linear_case()[0], rng.normal(size=(1000, 1))], 1).astype(np.float32)
    with pytest.raises(ValueError, match="same feature dimension"):
        R.fit(good, good[:, :2])
    with pytest.raises(ValueError, match="at least 2 samples"):
        R.fit(good[:1], good)
    with pytest.raises(ValueError, match="at least 2 samples"):
        R.fit(good, good[:1])
    bad = good.copy()
    bad[4, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite.*row 4"):
        R.fit(good, bad)
    bad[4, 1] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        R.fit(bad, good)
    with pytest.raises(ValueError, match="valid methods.*logistic"):
        R.fit(good, good, "kliep")
    with pytest.raises(ValueError, match="2-D"):
        R.fit(good[:, 0], good[:, 0])
    with pytest.raises(ValueError, match="unknown RatioConfig field"):
        R.fit(good, good, l2_strength=1.0)
    with pytest.raises(ValueError, match="holdout_fraction"):
        R.RatioConfig(holdout_fraction=1.5)
    est = R.fit(good[:, :2], good[:, :2] + 1.0, "logistic")  # shapes compiled above
    with pytest.raises(ValueError, match="method 'logistic'"):
        R.fit(good[:, :2], good[:, :2], "rbf", init=est)
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        est.log_weights(good)
    with pytest.raises(ValueError, match="alpha must be >= 0"):
        R.power_weights(np.ones(3), -0.1)
    with pytest.raises(ValueError, match="all-zero"):
        R.normalize_weights(np.zeros(4))
    with pytest.raises(ValueError, match="non-finite"):
        R.normalize_weights(np.array([1.0, np.inf]))
    with pytest.raises(ValueError, match="low < high"):
        R.clip_log_weights(np.zeros(3), 1.0, -1.0)


# ---------------------------------------------------------------------------------------
# gradient and closed-form checks (float64)
# ---------------------------------------------------------------------------------------
def test_logistic_loss_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        phi_r = jnp.asarray(rng.normal(size=(40, 4)))
        phi_t = jnp.asarray(rng.normal(size=(25, 4)) + 0.5)
        params = {"w": jnp.asarray(rng.normal(size=4)), "b": jnp.asarray(0.3)}

        def f(p):
            return R.logistic_loss(p, phi_r, phi_t, l2=0.1, w_ref=0.6, w_target=0.4)[0]

        g = jax.grad(f)(params)
        eps = 1e-6
        for name in ("w", "b"):
            flat = np.atleast_1d(np.asarray(params[name], np.float64))
            for i in range(flat.size):
                up, dn = flat.copy(), flat.copy()
                up[i] += eps
                dn[i] -= eps
                shape = params[name].shape
                fu = f({**params, name: jnp.asarray(up.reshape(shape))})
                fd = f({**params, name: jnp.asarray(dn.reshape(shape))})
                fdiff = (float(fu) - float(fd)) / (2 * eps)
                assert float(np.atleast_1d(np.asarray(g[name]))[i]) == pytest.approx(
                    fdiff, rel=1e-6, abs=1e-9)


def test_ulsif_closed_form_loo_matches_brute_force():
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        n_r, n_t, b = 30, 24, 6
        phi = jnp.asarray(rng.uniform(size=(n_r, b)))
        psi = jnp.asarray(rng.uniform(size=(n_t, b)) * 1.3)
        n_pairs = min(n_r, n_t)
        for lam in (0.01, 0.3):
            scores = []
            for i in range(n_pairs):
                keep_r = np.delete(np.arange(n_r), i)
                keep_t = np.delete(np.arange(n_t), i)
                alpha = R.ulsif_solve(phi[keep_r], psi[keep_t], lam)
                scores.append(0.5 * float(phi[i] @ alpha) ** 2 - float(psi[i] @ alpha))
            closed = float(R.ulsif_loo_score(phi, psi, lam, n_pairs))
            assert closed == pytest.approx(np.mean(scores), rel=1e-8)


def test_ulsif_repeated_fits_return(tmp_path):
    """Regression: back-to-back uLSIF fits on pendulum-like (s, a) samples used to hang inside the
    first LOO call (all threads asleep; fixed by materialising the grid inputs). Run in a child
    process so a hang fails the test after a timeout instead of blocking the suite."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import numpy as np, jax
        from wme import ratio
        rng = np.random.default_rng(0)
        x_off = np.c_[rng.uniform(-2 * np.pi, 4 * np.pi, 1000), rng.uniform(-15, 15, 1000),
                      rng.uniform(-2.5, 2.5, 1000)].astype(np.float32)
        x_sim = np.c_[rng.normal(np.pi, 1.0, 1000), rng.normal(0, 3, 1000), rng.uniform(-2.5, 2.5, 1000)]
        for i in range(4):
            est = ratio.fit(x_off, x_sim.astype(np.float32), "ulsif", key=jax.random.PRNGKey(i))
            w = np.asarray(ratio.compute_weights(est, x_off))
            assert np.isfinite(w).all() and abs(w.mean() - 1) < 1e-4
        print("ok")
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0 and out.stdout.strip().endswith("ok"), out.stderr[-2000:]


@pytest.mark.parametrize("method", ["logistic", "rff", "mlp", "ulsif"])
def test_saved_estimator_scores_and_warm_starts_exactly_like_the_original(method, tmp_path):
    """Algorithm 3's resume reads the density ratio back from disk: the loaded estimator must
    give the same log-weights and the same warm-started fit (bit for bit)."""
    from wme.checked_io import CorruptFileError

    rng = np.random.default_rng(0)
    xr, xt = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 0.5
    kw = dict(hidden_sizes=(8,), max_epochs=3) if method == "mlp" else {}
    est = R.fit(xr, xt, method, key=jax.random.PRNGKey(0), **kw)
    path = R.save_estimator(est, tmp_path / "r.msgpack")
    back = R.load_estimator(path)
    assert (back.method, back.dim, back.n_ref, back.n_target, back.config) == (
        est.method, est.dim, est.n_ref, est.n_target, est.config)
    np.testing.assert_array_equal(np.asarray(back.log_weights(xr)), np.asarray(est.log_weights(xr)))
    if method != "ulsif":  # uLSIF is closed form: no warm start
        a = R.fit(xr, xt, method, key=jax.random.PRNGKey(1), init=est, **kw)
        b = R.fit(xr, xt, method, key=jax.random.PRNGKey(1), init=back, **kw)
        np.testing.assert_array_equal(np.asarray(a.log_weights(xt)), np.asarray(b.log_weights(xt)))
    cut = tmp_path / "cut.msgpack"
    cut.write_bytes(open(path, "rb").read()[:60])
    with pytest.raises(CorruptFileError, match=r"cut.msgpack: cannot be read as a density-ratio estimator"):
        R.load_estimator(cut)
