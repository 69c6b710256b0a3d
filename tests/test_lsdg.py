"""Extended LSDG (method.md [M9]) and the Algorithm-1 local surrogate (method.md [M10]) against
exact tabular answers: P_theta = softmax(theta), d_theta by a linear solve,
z = grad ln d_theta by autodiff through the solve."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme import lsdg
from wme import rollout as ro
from wme.envs import tabular as tb

GAMMA = 0.9
S, A = 5, 2
SHAPE = (S, A, S)


def enable_x64():
    """float64 context (jax.enable_x64 in new JAX, jax.experimental.enable_x64 in old)."""
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64 as ctx  # pragma: no cover - older JAX

    return ctx()


@pytest.fixture(scope="module")
def mdp():
    return tb.random_mdp(jax.random.PRNGKey(0), S, A, gamma=GAMMA)


def _flat_log_prob(theta, batch):
    """(theta (P,), (s (N,1), a (N,1), s' (N,1))) -> (N,) ln P_theta(s'|s,a)."""
    s, a, s2 = batch
    return tb.log_prob(theta.reshape(SHAPE), s[:, 0], a[:, 0], s2[:, 0])


def _as_f64(mdp):
    """theta, pi, rho in float64 (call inside enable_x64); pi and rho renormalised so
    their rows sum to 1 to float64 precision (the float32 originals do not)."""
    theta = jnp.asarray(mdp.theta, jnp.float64)
    pi = jnp.asarray(mdp.pi, jnp.float64)
    rho = jnp.asarray(mdp.rho, jnp.float64)
    return theta, pi / pi.sum(-1, keepdims=True), rho / rho.sum()


def _rel(x, y):
    return float(jnp.linalg.norm(x - y) / jnp.linalg.norm(y))


# ----------------------------------------------------------------------------------
# exact z


def test_exact_grad_log_d_matches_finite_differences(mdp):
    with enable_x64():
        theta, pi, rho = _as_f64(mdp)
        z = tb.grad_log_d(theta, pi, rho, GAMMA)
        assert z.shape == (S, S * A * S) and z.dtype == jnp.float64
        flat = theta.reshape(-1)
        eps = 1e-6
        for j in (0, 7, 23, 49):
            e = jnp.zeros_like(flat).at[j].set(eps)

            def log_d(v):
                return jnp.log(tb.discounted_state_distribution(v.reshape(SHAPE), pi, rho, GAMMA))

            fd = (log_d(flat + e) - log_d(flat - e)) / (2 * eps)
            np.testing.assert_allclose(np.asarray(z[:, j]), np.asarray(fd), rtol=1e-6, atol=1e-9)
        d = tb.discounted_state_distribution(theta, pi, rho, GAMMA)
        np.testing.assert_allclose(np.asarray(d @ z), 0.0, atol=1e-12)  # E_d[z] = 0
        assert float(jnp.abs(z).max()) > 0.1  # non-trivial


def test_population_lsdg_system_is_exact(mdp):
    """With the exact law of the chain pairs (enumerated, passed as weights) and
    one-hot features, the LSDG solution is z exactly."""
    with enable_x64():
        theta, pi, rho = _as_f64(mdp)
        z = tb.grad_log_d(theta, pi, rho, GAMMA)
        d = tb.discounted_state_distribution(theta, pi, rho, GAMMA)
        p = tb.transition_matrix(theta)
        # pair (s, a, s2 = model step, r = restart draw or "no restart" = S)
        s, a, s2, r = (x.ravel() for x in np.meshgrid(
            np.arange(S), np.arange(A), np.arange(S), np.arange(S + 1), indexing="ij"))
        delta = r == S
        s_next = np.where(delta, s2, np.minimum(r, S - 1))
        base = d[s] * pi[s, a] * p[s, a, s2]
        prob = jnp.where(delta, GAMMA * base, (1 - GAMMA) * base * rho[np.minimum(r, S - 1)])
        np.testing.assert_allclose(float(prob.sum()), 1.0, atol=1e-12)
        g = tb.per_sample_grad_log_prob(theta, s, a, s2)
        eye = jnp.eye(S, dtype=jnp.float64)
        est = lsdg.estimate_z(eye[s], eye[s_next], jnp.asarray(delta), g, ridge=0.0, weights=prob)
        np.testing.assert_allclose(np.asarray(est.apply(eye)), np.asarray(z), atol=1e-10)
        # NaN gradients on restart pairs are ignored (masked, not multiplied)
        g_nan = jnp.where(jnp.asarray(delta)[:, None], g, jnp.nan)
        est_nan = lsdg.estimate_z(eye[s], eye[s_next], jnp.asarray(delta), g_nan, ridge=0.0,
                                  weights=prob)
        np.testing.assert_allclose(np.asarray(est_nan.omega), np.asarray(est.omega), atol=1e-12)


def test_sampled_extended_lsdg_matches_exact_grad_log_d(mdp):
    z_exact = tb.grad_log_d(mdp.theta, mdp.pi, mdp.rho, GAMMA)
    samples = ro.restart_chain(
        jax.random.PRNGKey(11), mdp.step_fn(), mdp.policy(), mdp.init_fn(), gamma=GAMMA,
        num_chains=256, num_steps=2000,
    ).flatten()  # 512,000 pairs
    phi = lsdg.one_hot_features(S)
    g = tb.per_sample_grad_log_prob(
        mdp.theta, samples.obs[:, 0], samples.actions[:, 0], samples.next_obs[:, 0]
    )
    # per-sample gradients through the generic vmap(grad) helper agree
    batch = (samples.obs[:1000], samples.actions[:1000], samples.next_obs[:1000])
    np.testing.assert_allclose(
        np.asarray(lsdg.per_sample_grads(_flat_log_prob, mdp.theta.reshape(-1), batch)),
        np.asarray(g[:1000]), atol=1e-6,
    )
    est = lsdg.estimate_z(
        phi(samples.obs), phi(samples.chain_next_obs), samples.continued, g, ridge=1e-3
    )
    z_hat = est.apply(jnp.eye(S))
    err = _rel(z_hat, z_exact)
    # Calibrated over 5 seeds: 0.013-0.015 with ridge 1e-3 (0.006-0.010 with ridge 1e-5).
    assert err < 0.03, err
    # centred on the simulated next states
    np.testing.assert_allclose(
        np.asarray(jnp.mean(est.apply(phi(samples.chain_next_obs)), axis=0)), 0.0, atol=1e-5
    )
    # The comparison has power: z of the same MDP with gamma = 0.5 is far away.
    z_half = tb.grad_log_d(mdp.theta, mdp.pi, mdp.rho, 0.5)
    assert _rel(z_hat, z_half) > 0.2
    # evaluate_z / __call__ at arbitrary states
    states = jnp.array([[0.0], [3.0]])
    np.testing.assert_allclose(np.asarray(est(phi, states)), np.asarray(z_hat[jnp.array([0, 3])]),
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lsdg.evaluate_z(est, phi, states)),
                               np.asarray(est(phi, states)))

    # the chunked, gradient-on-the-fly version gives the same estimate
    est_chunked = lsdg.estimate_z_from_transitions(
        _flat_log_prob, mdp.theta.reshape(-1), phi, samples.obs, samples.actions,
        samples.next_obs, samples.chain_next_obs, samples.continued, ridge=1e-3, chunk_size=30000,
    )
    assert _rel(est_chunked.apply(jnp.eye(S)), z_hat) < 1e-4


def test_estimate_omega_shapes_and_errors():
    phi = jnp.ones((10, 3))
    with pytest.raises(ValueError, match="delta"):
        lsdg.estimate_omega(phi, phi, jnp.ones(9), jnp.ones((10, 4)))
    with pytest.raises(ValueError, match="g must"):
        lsdg.estimate_omega(phi, phi, jnp.ones(10), jnp.ones((9, 4)))
    omega = lsdg.estimate_omega(
        jax.random.normal(jax.random.PRNGKey(0), (10, 3)), phi, jnp.zeros(10), jnp.ones((10, 4))
    )
    assert omega.shape == (3, 4)


# ----------------------------------------------------------------------------------
# the local surrogate of Algorithm 1


def _offline_data(seed, n):
    """Offline (s, a) from a fixed tabular d^D(s,a) (a Dirichlet(1) draw), s' from a
    different true model P* = softmax(2 N(0, 1)); numpy RNG (nothing to compile)."""
    rng = np.random.default_rng(seed)
    d_data = rng.dirichlet(np.ones(S * A)).reshape(S, A)
    theta_true = 2.0 * rng.normal(size=SHAPE)
    p_true = np.exp(theta_true) / np.exp(theta_true).sum(-1, keepdims=True)
    sa = rng.choice(S * A, size=n, p=d_data.ravel())
    s, a = sa // A, sa % A
    cdf = np.cumsum(p_true[s, a], axis=-1)
    s2 = (rng.uniform(size=(n, 1)) * cdf[:, -1:] >= cdf[:, :-1]).sum(-1)
    return jnp.asarray(d_data), jnp.asarray(s), jnp.asarray(a), jnp.asarray(s2)


def _offline_problem(mdp, n=2000):
    """(theta_i (P,), batch, w_theta(s_n,a_n) function, jitted L_hat, exact z_i(s_n) (N, P))."""
    theta_i, pi, rho = _as_f64(mdp)
    d_data, s, a, s2 = _offline_data(42, n)
    batch = tuple(x.astype(jnp.float64)[:, None] for x in (s, a, s2))

    @jax.jit
    def weights(theta_flat):
        d_sa = tb.discounted_state_action_distribution(theta_flat.reshape(SHAPE), pi, rho, GAMMA)
        return (d_sa / d_data)[s, a]

    @jax.jit
    def l_hat(theta_flat):
        return -jnp.mean(weights(theta_flat) * _flat_log_prob(theta_flat, batch))

    z = tb.grad_log_d(theta_i, pi, rho, GAMMA)[s]
    return theta_i.reshape(-1), batch, weights, l_hat, z


def test_local_surrogate_gradient_equals_finite_difference_of_weighted_loss(mdp):
    with enable_x64():
        theta_i, batch, weights, l_hat, z = _offline_problem(mdp)
        w_i = weights(theta_i)
        grad_sur = jax.jit(jax.grad(
            lambda t: lsdg.local_surrogate_loss(_flat_log_prob, t, theta_i, batch, w_i, z)
        ))(theta_i)
        eps = 1e-6
        basis = jnp.eye(theta_i.size, dtype=jnp.float64)
        fd = jax.jit(jax.vmap(
            lambda e: (l_hat(theta_i + eps * e) - l_hat(theta_i - eps * e)) / (2 * eps)
        ))(basis)
        assert _rel(grad_sur, fd) < 1e-6, _rel(grad_sur, fd)
        np.testing.assert_allclose(np.asarray(grad_sur), np.asarray(jax.jit(jax.grad(l_hat))(theta_i)),
                                   rtol=1e-8, atol=1e-12)
        # the z term matters: Algorithm 2's gradient is not the gradient of L_hat
        grad_nll = jax.jit(jax.grad(
            lambda t: lsdg.weighted_nll(_flat_log_prob, t, batch, w_i)
        ))(theta_i)
        assert _rel(grad_nll, fd) > 0.05, _rel(grad_nll, fd)
        # the surrogate equals L_hat at theta_i
        np.testing.assert_allclose(
            float(lsdg.local_surrogate_loss(_flat_log_prob, theta_i, theta_i, batch, w_i, z)),
            float(l_hat(theta_i)), rtol=1e-12,
        )


def test_surrogate_with_zero_z_is_weighted_nll_and_linear_term_form(mdp):
    with enable_x64():
        theta_i, batch, weights, _, z = _offline_problem(mdp, n=500)
        w_i = weights(theta_i)
        theta = theta_i + 0.3 * jax.random.normal(jax.random.PRNGKey(5), theta_i.shape, jnp.float64)
        zero = jnp.zeros_like(z)
        sur0 = lsdg.local_surrogate_loss(_flat_log_prob, theta, theta_i, batch, w_i, zero)
        nll = lsdg.weighted_nll(_flat_log_prob, theta, batch, w_i)
        np.testing.assert_allclose(float(sur0), float(nll), rtol=1e-12)
        np.testing.assert_allclose(
            np.asarray(jax.grad(lambda t: lsdg.local_surrogate_loss(
                _flat_log_prob, t, theta_i, batch, w_i, zero))(theta)),
            np.asarray(jax.grad(lambda t: lsdg.weighted_nll(_flat_log_prob, t, batch, w_i))(theta)),
            rtol=1e-12, atol=1e-15,
        )
        # with weights 1 the weighted NLL is the plain mean NLL (ERM)
        np.testing.assert_allclose(
            float(lsdg.weighted_nll(_flat_log_prob, theta, batch, jnp.ones(500))),
            float(-jnp.mean(_flat_log_prob(theta, batch))), rtol=1e-12,
        )
        # precomputed linear term: same loss, and c = (1/N) sum w lnP_i z
        c = lsdg.surrogate_linear_term(_flat_log_prob, theta_i, batch, w_i, z)
        lp_i = _flat_log_prob(theta_i, batch)
        np.testing.assert_allclose(np.asarray(c), np.asarray(jnp.mean((w_i * lp_i)[:, None] * z, 0)),
                                   rtol=1e-10, atol=1e-14)
        full = lsdg.local_surrogate_loss(_flat_log_prob, theta, theta_i, batch, w_i, z)
        fast = lsdg.local_surrogate_loss_from_term(_flat_log_prob, theta, theta_i, batch, w_i, c)
        np.testing.assert_allclose(float(full), float(fast), rtol=1e-12)
        np.testing.assert_allclose(float(full), float(nll - jnp.dot(theta - theta_i, c)), rtol=1e-12)
    with pytest.raises(ValueError, match="z must have shape"):
        lsdg.surrogate_linear_term(_flat_log_prob, jnp.zeros(50), batch, jnp.ones(500), jnp.ones((500, 3)))


def test_flatten_log_prob_fn_round_trip():
    params = {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.ones(2)}

    def lp(p, x):
        return x @ p["w"].sum(0) + p["b"].sum()

    flat_fn, theta0, unravel = lsdg.flatten_log_prob_fn(lp, params)
    x = jnp.ones((4, 3))
    assert theta0.shape == (8,)
    np.testing.assert_allclose(np.asarray(flat_fn(theta0, x)), np.asarray(lp(params, x)))
    np.testing.assert_allclose(np.asarray(unravel(theta0)["w"]), np.asarray(params["w"]))


# ----------------------------------------------------------------------------------
# features


def test_feature_maps():
    rbf = lsdg.rbf_grid_features([-1.0, 0.0], [1.0, 4.0], 3)
    assert rbf.num_features == 10
    centres = jnp.array([[-1.0, 0.0], [0.0, 2.0], [1.0, 4.0]])
    out = rbf(centres)
    assert out.shape == (3, 10)
    np.testing.assert_allclose(np.asarray(out[:, 0]), 1.0)
    np.testing.assert_allclose(np.asarray(out.max(axis=1)), 1.0, rtol=1e-6)  # bump at its centre
    # neighbour one spacing away in one dimension: exp(-1/2) with the default bandwidth
    np.testing.assert_allclose(float(out[1, 1 + 1 * 3 + 0]), np.exp(-0.5), rtol=1e-5)
    with pytest.raises(ValueError, match="too large"):
        lsdg.rbf_grid_features(np.zeros(6), np.ones(6), 10)
    with pytest.raises(ValueError, match="low < high"):
        lsdg.rbf_grid_features([1.0], [0.0], 3)

    poly = lsdg.polynomial_features(2, state_dim=2)
    assert poly.num_features == 5
    np.testing.assert_allclose(np.asarray(poly(jnp.array([[2.0, -3.0]]))), [[1, 2, -3, 4, 9]])
    scaled = lsdg.polynomial_features(2, shift=[1.0, 0.0], scale=[2.0, 3.0])
    np.testing.assert_allclose(np.asarray(scaled(jnp.array([[3.0, -3.0]]))), [[1, 1, -1, 1, 1]])

    oh = lsdg.one_hot_features(4)
    np.testing.assert_array_equal(np.asarray(oh(jnp.array([[2.0], [0.0]]))), np.eye(4)[[2, 0]])
    np.testing.assert_array_equal(
        np.asarray(tb.one_hot_features(4)(jnp.array([[2.0], [0.0]]))), np.eye(4)[[2, 0]]
    )
