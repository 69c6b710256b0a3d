"""Algorithm 1 as a descent method on L_hat (wme.algorithms.algorithm1_descent) against the
comparison schemes (wme.algorithms.algorithm1_comparisons), exactly, on a small tabular MDP.

Problem (S = 5, A = 2, gamma = 0.9; pi and rho from wme.envs.tabular.random_mdp):
- model logits(theta) = (B theta).reshape(S, A, S), P_theta(s'|s,a) = softmax(logits[s, a])[s'];
  B = I (the full tabular model, P = 50) or a fixed random (50, 12) matrix ("shared": a
  misspecified model whose parameters are shared across (s, a), so the weights change the fit);
- offline data: 1000 (s, a) from a Dirichlet(1) law, s' from a true P* = softmax(N(0, 1)), plus one
  row of every (s, a, s') triple so that every transition is observed (finite ML logits, L_hat
  coercive); d^D(s, a) = the empirical law of the rows' (s, a);
- exact d_theta by the linear solve, w_theta = d_theta(s_n, a_n) / d^D(s_n, a_n), exact
  z = grad ln d_theta by autodiff through the solve (chained through B), L_hat of method.md [M5].
  With the empirical d^D, mean_n w_theta,n = sum_{s,a} d_theta(s, a) = 1 exactly, so the raw
  weights of [M5] and the self-normalised weights of evaluation.py coincide for alpha = 1
  (checked); alpha = 0.5 uses w^alpha / mean w^alpha and c = alpha (1/N) sum w ln P (z - zbar).

Everything runs in float64 (a module-wide jax.enable_x64 context): the tolerances (relative
gradients of 1e-6 and finite differences with eps 1e-6) are below float32's resolution.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme.algorithms import algorithm1_comparisons as ac
from wme.algorithms import algorithm1_descent as ad
from wme.envs import tabular as tb

S, A, GAMMA = 5, 2, 0.9
RTOL = 1e-5  # "stationary": ||grad L_hat|| <= RTOL * ||grad L_hat(theta_ERM)||
CFG = ad.DescentConfig(grad_rtol=1e-6)


def _enable_x64():
    if hasattr(jax, "enable_x64"):
        return jax.enable_x64(True)
    from jax.experimental import enable_x64 as ctx  # pragma: no cover - older JAX

    return ctx()


@pytest.fixture(scope="module", autouse=True)
def _x64():
    with _enable_x64():
        yield


class Problem:
    """The exact tabular weighted-loss problem (module doc) and its callbacks."""

    def __init__(self, shared_params=None, alpha=1.0, seed=0, n=1000):
        mdp = tb.random_mdp(jax.random.PRNGKey(seed), S, A, gamma=GAMMA)
        pi = np.asarray(mdp.pi, np.float64)
        rho = np.asarray(mdp.rho, np.float64)
        self.pi, self.rho = jnp.asarray(pi / pi.sum(-1, keepdims=True)), jnp.asarray(rho / rho.sum())
        rng = np.random.default_rng(100 + seed)
        d_gen = rng.dirichlet(np.ones(S * A))
        p_true = np.exp(rng.normal(size=(S, A, S)))
        p_true /= p_true.sum(-1, keepdims=True)
        sa = rng.choice(S * A, size=n, p=d_gen)
        s, a = sa // A, sa % A
        cdf = np.cumsum(p_true[s, a], -1)
        s2 = (rng.uniform(size=(n, 1)) * cdf[:, -1:] >= cdf[:, :-1]).sum(-1)
        grid = np.stack(np.meshgrid(np.arange(S), np.arange(A), np.arange(S), indexing="ij"), -1).reshape(-1, 3)
        s, a, s2 = (np.concatenate([x, grid[:, j]]) for j, x in enumerate((s, a, s2)))
        self.n = s.size
        counts = np.zeros((S, A))
        np.add.at(counts, (s, a), 1.0)
        self.d_data = jnp.asarray(counts / self.n)
        self.s, self.a, self.s2 = (jnp.asarray(x) for x in (s, a, s2))
        full = S * A * S
        self.basis = jnp.eye(full) if shared_params is None else jnp.asarray(
            rng.normal(size=(full, shared_params)) / np.sqrt(shared_params))
        self.num_params = int(self.basis.shape[1])
        self.alpha = alpha
        self.loss = jax.jit(lambda th: self.weighted_nll(th, self.weights(th)))
        self.grad = jax.jit(jax.grad(self.loss))
        self._local = jax.jit(self._local_info)
        self.callbacks = ad.WeightedLossProblem(
            weighted_nll=self.weighted_nll, weights_and_z=self.weights_and_z,
            objective=lambda th: float(self.loss(th)))
        self.minimiser = ad.make_newton_minimiser(self.weighted_nll)
        self.fit = ac.weighted_fit_from_minimiser(self.minimiser)
        self.erm = self.fit(jnp.zeros(self.num_params), jnp.ones(self.n))
        self.g_erm = float(jnp.linalg.norm(self.grad(self.erm)))
        self.tol = RTOL * self.g_erm

    def logits(self, theta):
        return (self.basis @ theta).reshape(S, A, S)

    def log_prob(self, theta):
        """(N,) ln P_theta(s'_n|s_n,a_n)."""
        return tb.log_prob(self.logits(theta), self.s, self.a, self.s2)

    def weighted_nll(self, theta, w):
        return -jnp.mean(w * self.log_prob(theta))

    def raw_weights(self, theta):
        """(N,) exact w_theta = d_theta(s_n,a_n) / d^D(s_n,a_n)."""
        d_sa = tb.discounted_state_action_distribution(self.logits(theta), self.pi, self.rho, GAMMA)
        return (d_sa / self.d_data)[self.s, self.a]

    def weights(self, theta):
        wa = self.raw_weights(theta) ** self.alpha
        return wa / jnp.mean(wa)

    def z(self, theta):
        """(N, P) exact z_theta(s_n) = grad_theta ln d_theta(s_n)."""
        return (tb.grad_log_d(self.logits(theta), self.pi, self.rho, GAMMA) @ self.basis)[self.s]

    def _local_info(self, theta):
        w, z = self.weights(theta), self.z(theta)
        zbar = w @ z / self.n
        return w, self.alpha * (w * self.log_prob(theta)) @ (z - zbar[None, :]) / self.n

    def weights_and_z(self, theta):
        return ad.LocalInfo(*self._local(theta))

    def gnorm(self, theta):
        return float(jnp.linalg.norm(self.grad(theta)))


@pytest.fixture(scope="module")
def full():
    return Problem()


@pytest.fixture(scope="module")
def shared():
    return Problem(shared_params=12)


@pytest.fixture(scope="module")
def results(full, shared):
    """Algorithm 1 (new) from ERM and Algorithm 2's fixed point, per problem (computed once)."""
    out = {}
    for name, pb in (("full", full), ("shared", shared)):
        alg1 = ad.algorithm1_descent(pb.erm, pb.callbacks, pb.minimiser, CFG)
        alg2 = ac.algorithm2_fixed_point(pb.erm, pb.callbacks, pb.fit)
        out[name] = (alg1, alg2)
    return out


def _fd_gradient(f, theta, eps=1e-6):
    basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
    return jax.jit(jax.vmap(lambda e: (f(theta + eps * e) - f(theta - eps * e)) / (2 * eps)))(basis)


def _rel(x, y):
    return float(jnp.linalg.norm(x - y) / jnp.linalg.norm(y))


# ----------------------------------------------------------------------------------------------
# the exact problem and the surrogate (d)


@pytest.mark.parametrize("which", ["full", "shared"])
def test_exact_gradient_weights_and_z_term(which, full, shared):
    pb = {"full": full, "shared": shared}[which]
    theta = pb.erm + 0.3 * jax.random.normal(jax.random.PRNGKey(1), pb.erm.shape, jnp.float64)
    assert pb.erm.dtype == jnp.float64
    # exact grad L_hat (autodiff through the linear solve) = central finite differences
    fd = _fd_gradient(pb.loss, theta)
    assert _rel(pb.grad(theta), fd) < 1e-6, _rel(pb.grad(theta), fd)
    # empirical d^D: the raw weights have mean 1, so raw [M5] and self-normalised weights agree
    np.testing.assert_allclose(float(jnp.mean(pb.raw_weights(theta))), 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(pb.weights(theta)), np.asarray(pb.raw_weights(theta)), rtol=1e-12)
    # c (the z-term) = -gradient of L_hat through the weights only, ln P frozen at theta
    info = pb.weights_and_z(theta)
    lp = pb.log_prob(theta)
    through_w = jax.grad(lambda t: -jnp.mean(pb.weights(t) * lp))(theta)
    np.testing.assert_allclose(np.asarray(-info.linear_term), np.asarray(through_w), rtol=1e-9, atol=1e-14)
    assert float(jnp.linalg.norm(info.linear_term)) > 1e-3


@pytest.mark.parametrize("which", ["full", "shared"])
def test_surrogate_gradient_equals_grad_L_hat(which, full, shared):
    """(d): S_i(theta_i) = L_hat(theta_i) and grad S_i(theta_i) = grad L_hat(theta_i) (finite
    differences of L_hat), at ERM and at a perturbed point; without the z-term it fails."""
    pb = {"full": full, "shared": shared}[which]
    for theta_i in (pb.erm, pb.erm + 0.3 * jax.random.normal(jax.random.PRNGKey(2), pb.erm.shape, jnp.float64)):
        info = pb.weights_and_z(theta_i)
        sur = jax.jit(lambda t: ad.surrogate_value(pb.weighted_nll, t, theta_i, info))
        np.testing.assert_allclose(float(sur(theta_i)), float(pb.loss(theta_i)), rtol=1e-13)
        fd = _fd_gradient(pb.loss, theta_i)
        g_sur = jax.grad(sur)(theta_i)
        assert _rel(g_sur, fd) < 1e-6, _rel(g_sur, fd)
        np.testing.assert_allclose(np.asarray(ad.loss_gradient(jax.grad(pb.weighted_nll), theta_i, info)),
                                   np.asarray(g_sur), rtol=1e-12, atol=1e-15)
        g_nll = jax.grad(pb.weighted_nll)(theta_i, info.weights)  # Algorithm 2's gradient
        assert _rel(g_nll, fd) > 0.05, _rel(g_nll, fd)


# ----------------------------------------------------------------------------------------------
# (a) Algorithm 1 (new): monotone descent to a stationary point


@pytest.mark.parametrize("which", ["full", "shared"])
def test_algorithm1_descends_monotonically_to_a_stationary_point(which, full, shared, results):
    pb = {"full": full, "shared": shared}[which]
    res, _ = results[which]
    assert res.converged and res.reason == "converged", res.reason
    losses = ad.history_array(res.history, "objective")
    assert np.all(np.diff(losses) < 0), np.diff(losses)  # every accepted iterate strictly lower
    # the history matches the exact objective, and the end point is stationary (independent autodiff)
    np.testing.assert_allclose(losses[-1], float(pb.loss(res.theta)), rtol=1e-14)
    assert pb.gnorm(res.theta) <= pb.tol, (pb.gnorm(res.theta), pb.tol)
    assert losses[-1] < float(pb.loss(pb.erm))
    assert len(res.history) < 60 and res.num_objective_evals == len(res.history) + sum(
        h["backtracks"] for h in res.history)  # no rejected-but-evaluated candidates here


@pytest.mark.parametrize("variant", ["linear_decrease_model", "alpha_half", "overshooting_minimiser", "rho_floor"])
def test_algorithm1_variants_converge(variant, shared):
    """The Armijo-type decrease model, self-normalised weights w^0.5 / mean w^0.5, and a minimiser
    that overshoots (3x its step: only the backtracking on rho rescues it) all converge monotonically."""
    pb, minimiser, cfg = shared, shared.minimiser, CFG
    if variant == "linear_decrease_model":
        cfg = ad.DescentConfig(grad_rtol=1e-6, decrease_model="linear")
    elif variant == "alpha_half":
        pb = Problem(shared_params=12, alpha=0.5)
        minimiser = pb.minimiser
    else:
        def minimiser(centre, info, rho):
            return centre + 3.0 * (shared.minimiser(centre, info, rho) - centre)
    floor = (lambda theta, info: 0.5) if variant == "rho_floor" else None
    res = ad.algorithm1_descent(pb.erm, pb.callbacks, minimiser, cfg, rho_floor=floor)
    losses = ad.history_array(res.history, "objective")
    assert res.converged, res.reason
    assert np.all(np.diff(losses) < 0)
    assert pb.gnorm(res.theta) <= pb.tol, (pb.gnorm(res.theta), pb.tol)
    backtracks = sum(h["backtracks"] for h in res.history)
    if floor is not None:
        assert min(h["rho"] for h in res.history[1:]) >= 0.5
    np.testing.assert_array_equal(np.asarray(res.history[-1]["theta"]), np.asarray(res.theta))
    if variant == "overshooting_minimiser":
        assert backtracks > 0
        # same stationary point as the exact minimiser's run
        ref = ad.algorithm1_descent(pb.erm, pb.callbacks, pb.minimiser, CFG)
        np.testing.assert_allclose(losses[-1], ref.history[-1]["objective"], rtol=1e-10)


def test_descent_without_the_z_term_stalls_at_algorithm2(shared, results):
    """The power of (a): the same driver with c = 0 (the surrogate reduced to Algorithm 2's
    weighted NLL) stops at a point where ||grad L_hat|| is far above the tolerance."""
    pb = shared

    def no_z(theta):
        return ad.LocalInfo(pb.weights_and_z(theta).weights, jnp.zeros(pb.num_params))

    cb = ad.WeightedLossProblem(pb.weighted_nll, no_z, pb.callbacks.objective)
    res = ad.algorithm1_descent(pb.erm, cb, pb.minimiser, CFG)
    assert pb.gnorm(res.theta) > 100 * pb.tol, pb.gnorm(res.theta)
    assert res.history[-1]["objective"] > results["shared"][0].history[-1]["objective"] + 1e-5


def test_objective_pair_with_common_random_numbers(shared, results):
    """An objective known only up to a shared offset per comparison (common random numbers, as a
    re-estimated L_hat with the same simulated samples would be) gives the same run."""
    pb = shared
    rng = np.random.default_rng(0)

    def pair(theta_i, theta_c):
        e = rng.normal(scale=0.1)
        return float(pb.loss(theta_i)) + e, float(pb.loss(theta_c)) + e

    res = ad.algorithm1_descent(pb.erm, pb.callbacks, pb.minimiser, CFG, objective_pair=pair)
    assert res.converged and pb.gnorm(res.theta) <= pb.tol
    np.testing.assert_allclose(np.asarray(res.theta), np.asarray(results["shared"][0].theta), atol=1e-8)


def test_descent_budget_and_config_errors(shared):
    res = ad.algorithm1_descent(shared.erm, shared.callbacks, shared.minimiser,
                                ad.DescentConfig(max_iterations=2))
    assert res.reason == "max_iterations" and not res.converged and len(res.history) == 3

    def ascent(centre, info, rho):  # a "minimiser" that always goes uphill
        return centre + (centre - shared.minimiser(centre, info, rho))

    res = ad.algorithm1_descent(shared.erm, shared.callbacks, ascent,
                                ad.DescentConfig(max_backtracks=5, fallback="none"))
    assert res.reason == "max_backtracks" and len(res.history) == 1
    np.testing.assert_array_equal(np.asarray(res.theta), np.asarray(shared.erm))
    # with the default fallback the uphill candidates are replaced by proximal gradient steps, which descend
    res = ad.algorithm1_descent(shared.erm, shared.callbacks, ascent, ad.DescentConfig(max_iterations=3))
    assert len(res.history) == 4 and {h["candidate"] for h in res.history[1:]} == {"gradient"}
    assert np.all(np.diff(ad.history_array(res.history, "objective")) < 0)
    with pytest.raises(ValueError, match="decrease_model"):
        ad.DescentConfig(decrease_model="nope")
    with pytest.raises(ValueError, match="rho_min"):
        ad.DescentConfig(rho0=0.0)


# ----------------------------------------------------------------------------------------------
# (b) Algorithm 2's fixed point is not stationary


@pytest.mark.parametrize("which", ["full", "shared"])
def test_algorithm2_fixed_point_is_not_stationary(which, full, shared, results):
    pb = {"full": full, "shared": shared}[which]
    alg1, alg2 = results[which]
    assert alg2.converged
    th2 = alg2.theta
    # a fixed point: the weighted re-fit with the weights frozen at th2 returns th2
    np.testing.assert_allclose(np.asarray(pb.fit(th2, pb.weights(th2))), np.asarray(th2), atol=1e-9)
    assert pb.gnorm(th2) > 100 * pb.tol, (pb.gnorm(th2), pb.tol)
    # there grad L_hat = -c (the z-term): the weighted NLL is stationary
    info = pb.weights_and_z(th2)
    assert float(jnp.linalg.norm(jax.grad(pb.weighted_nll)(th2, info.weights))) < 1e-10
    np.testing.assert_allclose(np.asarray(pb.grad(th2)), np.asarray(-info.linear_term), atol=1e-10)
    assert float(pb.loss(alg1.theta)) < float(pb.loss(th2)) - 1e-5
    if which == "full":
        # the full tabular model: weights are constant on each (s, a) block, so every weighted
        # fit is the ERM fit and Algorithm 2 never leaves it
        np.testing.assert_allclose(np.asarray(th2), np.asarray(pb.erm), atol=1e-9)
        w_rand = jnp.asarray(np.random.default_rng(3).uniform(0.1, 3.0, (S, A)))[pb.s, pb.a]  # any block weights
        np.testing.assert_allclose(np.asarray(pb.fit(jnp.zeros(pb.num_params), w_rand)), np.asarray(pb.erm), atol=1e-8)
    else:
        assert float(jnp.linalg.norm(th2 - pb.erm)) > 0.1
    # Algorithm 1 started at Algorithm 2's fixed point descends from it to a stationary point
    res = ad.algorithm1_descent(th2, pb.callbacks, pb.minimiser,
                                ad.DescentConfig(grad_tol=pb.tol / 10, grad_rtol=0.0))
    losses = ad.history_array(res.history, "objective")
    assert res.converged and np.all(np.diff(losses) < 0) and losses[-1] < losses[0] - 1e-5
    assert pb.gnorm(res.theta) <= pb.tol


# ----------------------------------------------------------------------------------------------
# (c) the old weighted-fit-centred scheme


@pytest.mark.parametrize("which", ["full", "shared"])
@pytest.mark.parametrize("rho", [1.0, 10.0])
def test_weighted_fit_centred_scheme_is_not_stationary(which, rho, full, shared, results):
    pb = {"full": full, "shared": shared}[which]
    old = ac.weighted_fit_centred_scheme(pb.erm, pb.callbacks, pb.minimiser, rho)
    assert old.converged
    th = old.theta
    wfit = pb.fit(th, pb.weights(th))  # theta_wfit* of the fixed point, recomputed
    np.testing.assert_allclose(np.asarray(wfit), np.asarray(old.extra["theta_wfit"]), atol=1e-9)
    g = pb.grad(th)
    # the fixed-point identity grad L_hat(theta*) = -rho (theta* - theta_wfit*), to the precision theta_wfit* is
    # recomputed with (1e-9 above, times rho); 1e-12 alone failed on an AVX2-only CPU (4.4e-11 at rho 10)
    np.testing.assert_allclose(np.asarray(g), np.asarray(-rho * (th - wfit)), rtol=1e-7, atol=rho * 1e-9)
    np.testing.assert_allclose(float(jnp.linalg.norm(g)), rho * float(jnp.linalg.norm(th - wfit)), rtol=1e-7)
    assert float(jnp.linalg.norm(g)) > 100 * pb.tol
    assert float(pb.loss(results[which][0].theta)) < float(pb.loss(th)) - 1e-5


# ----------------------------------------------------------------------------------------------
# the authors' variant (z-term and proximal term only in the early-stopping score)


def test_authors_variant(full, shared, results):
    # full tabular model from ERM: the weighted NLL's gradient is 0 there for any weights, so the
    # re-fit never moves: the variant is Algorithm 2 (= ERM) exactly
    res = ac.authors_variant(full.erm, full.callbacks, learning_rate=0.1, num_iterations=10)
    assert float(jnp.linalg.norm(res.theta - full.erm)) < 1e-9
    assert full.gnorm(res.theta) > 100 * full.tol
    # shared model: the authors' 10 iterations leave a non-stationary point above Algorithm 1's loss
    pb = shared
    res = ac.authors_variant(pb.erm, pb.callbacks, learning_rate=0.1, num_iterations=10)
    sel = res.selected
    assert pb.gnorm(sel) > 100 * pb.tol and pb.gnorm(res.theta) > 100 * pb.tol
    alg1, alg2 = results["shared"]
    assert float(pb.loss(sel)) > float(pb.loss(alg1.theta)) + 1e-5
    assert all(k > 20 for k in res.extra["inner_steps"])  # each re-fit runs past the patience
    # its outer fixed point is Algorithm 2's
    long = ac.authors_variant(pb.erm, pb.callbacks, learning_rate=0.1, num_iterations=200, step_tol=1e-10)
    assert long.converged and float(jnp.linalg.norm(long.theta - alg2.theta)) < 1e-7


# ----------------------------------------------------------------------------------------------
# the acceptance test accepts only a measured decrease


def _uphill_callbacks(pb, factor=3.0):
    """The exact problem with a corrupted z-term: c' = c + factor * grad L_hat, so the surrogate's gradient
    at theta_i is (1 - factor) grad L_hat and its minimiser moves UP L_hat while predicting a decrease."""

    def wz(theta):
        info = pb.weights_and_z(theta)
        return ad.LocalInfo(info.weights, info.linear_term + factor * pb.grad(theta))

    return ad.WeightedLossProblem(weighted_nll=pb.weighted_nll, weights_and_z=wz, objective=pb.callbacks.objective)


def test_uphill_candidate_is_rejected_with_exact_weights_and_z(shared):
    """Exact d, weights and z; a candidate built to raise L_hat (the surrogate of a corrupted z-term predicts
    a decrease there) is rejected at every rho: the run ends at theta_0 without an accepted step."""
    pb = shared
    cb = _uphill_callbacks(pb)
    info = cb.weights_and_z(pb.erm)
    cand = pb.minimiser(pb.erm, info, 1.0)
    pred = float(pb.weighted_nll(pb.erm, info.weights) - ad.surrogate_value(pb.weighted_nll, cand, pb.erm, info))
    assert pred > 0 and float(pb.loss(cand)) > float(pb.loss(pb.erm))  # the construction: predicted down, goes up
    res = ad.algorithm1_descent(pb.erm, cb, pb.minimiser, ad.DescentConfig(max_backtracks=8))
    assert res.reason == "max_backtracks" and len(res.history) == 1
    np.testing.assert_array_equal(np.asarray(res.theta), np.asarray(pb.erm))


def _noisy_pair(pb, rng, replicates, noise):
    """objective_pair of an ESTIMATED L_hat: replicate r shares an offset e_r at theta_i and theta_c (common
    random numbers) and adds independent noise of std ``noise`` to the candidate's side (the noise of the
    difference); the margin is paired_decrease's one-sided 95 % Student-t bound."""

    def pair(theta_i, theta_c):
        e = rng.normal(scale=0.1, size=replicates)
        ref = float(pb.loss(theta_i)) + e
        cand = float(pb.loss(theta_c)) + e + rng.normal(scale=noise, size=replicates)
        return ad.paired_decrease(ref, cand, confidence=0.95)

    return pair


def test_uphill_step_is_rejected_under_estimation_noise(shared):
    """A step that raises the exact L_hat by less than the noise of its estimate: the old slack rule
    (accept if act >= 0.1 pred - 2 sd) accepts it in most trials; the measured-decrease test (2 replicates,
    one-sided 95 %) accepts it in at most 5 % of them (here: the exact rate of the t-test is below 5 % since
    the step goes up). A step down by many noise units is accepted in most trials (the test can pass)."""
    pb = shared
    g = pb.grad(pb.erm)
    up = pb.erm + 1e-3 * g / jnp.linalg.norm(g)
    rise = float(pb.loss(up) - pb.loss(pb.erm))
    assert rise > 0
    noise = 5 * rise
    rng = np.random.default_rng(1)
    pred = 10 * rise  # what a wrong surrogate would predict
    n_trials = 400
    new_accepts = old_accepts = 0
    for _ in range(n_trials):
        ref, cand, margin = _noisy_pair(pb, rng, 2, noise)(pb.erm, up)
        act = ref - cand
        new_accepts += act - margin >= 1e-4 * pred
        old = _noisy_pair(pb, rng, 1, noise)(pb.erm, up)
        old_accepts += (old[0] - old[1]) >= 0.1 * pred - 2 * noise
    assert new_accepts <= 0.05 * n_trials, new_accepts
    assert old_accepts >= 0.5 * n_trials, old_accepts
    # the driver with that objective_pair and a surrogate that proposes the uphill step
    res = ad.algorithm1_descent(pb.erm, pb.callbacks, lambda centre, inf, rho: up,
                                ad.DescentConfig(max_backtracks=3, fallback="none"),
                                objective_pair=_noisy_pair(pb, np.random.default_rng(2), 2, noise))
    assert len(res.history) == 1 and res.reason == "max_backtracks"
    down = pb.erm - 1e-2 * g / jnp.linalg.norm(g)
    drop = float(pb.loss(pb.erm) - pb.loss(down))
    accepts_down = 0
    pair = _noisy_pair(pb, rng, 2, drop / 20)
    for _ in range(100):
        ref, cand, margin = pair(pb.erm, down)
        accepts_down += (ref - cand) - margin >= 1e-4 * drop
    assert accepts_down >= 80, accepts_down


def test_paired_decrease():
    ref, cand, margin = ad.paired_decrease([1.0, 1.2], [0.5, 0.9])
    assert ref == pytest.approx(1.1) and cand == pytest.approx(0.7)
    from scipy import stats

    d = np.array([0.5, 0.3])
    assert margin == pytest.approx(stats.t.ppf(0.95, 1) * d.std(ddof=1) / np.sqrt(2))
    assert ad.paired_decrease([1.0], [0.5])[2] == 0.0
    assert ad.paired_decrease([1.0, 1.2], [0.5, 0.9], factor=0.0)[2] == 0.0
    with pytest.raises(ValueError, match="confidence"):
        ad.paired_decrease([1.0, 1.2], [0.5, 0.9], confidence=1.0)


def test_descent_from_algorithm2_fixed_point_only_improves_on_it(shared, results):
    """Algorithm 1 started where Algorithm 2 ends (evaluation's full_start="simplified"), exactly: every accepted
    iterate lowers L_hat below Algorithm 2's fixed point, and the end point is stationary (where Algorithm 2's
    is not, test_algorithm2_fixed_point_is_not_stationary)."""
    pb = shared
    alg2 = results["shared"][1]
    res = ad.algorithm1_descent(alg2.theta, pb.callbacks, pb.minimiser, CFG)
    losses = ad.history_array(res.history, "objective")
    assert losses[0] == pytest.approx(float(pb.loss(alg2.theta)), rel=1e-14)
    assert len(losses) > 1 and np.all(np.diff(losses) < 0)
    assert res.converged and pb.gnorm(res.theta) <= pb.tol
    assert pb.gnorm(alg2.theta) > 100 * pb.tol


def test_stalled_minimiser_falls_back_to_the_proximal_gradient_step(shared, results):
    """A surrogate minimiser that returns its warm start (an early-stopped fit that kept its initial
    parameters, the stall seen on the pendulum) gives no predicted decrease: with ``fallback="none"`` the
    run stops at Algorithm 2's fixed point ("resolution"); with the default "gradient" it takes the proximal
    gradient steps theta_i - g_i / rho instead, every accepted one lowering the exact L_hat."""
    pb = shared
    alg2 = results["shared"][1]

    def stalled(centre, info, rho):
        return jnp.asarray(centre)

    cfg = ad.DescentConfig(grad_rtol=1e-6, max_iterations=40)
    stuck = ad.algorithm1_descent(alg2.theta, pb.callbacks, stalled, dataclasses.replace(cfg, fallback="none"))
    assert stuck.reason == "resolution" and len(stuck.history) == 1
    res = ad.algorithm1_descent(alg2.theta, pb.callbacks, stalled, cfg)
    losses = ad.history_array(res.history, "objective")
    assert len(losses) > 5 and np.all(np.diff(losses) < 0), losses
    assert {h["candidate"] for h in res.history[1:]} == {"gradient"}
    np.testing.assert_allclose(losses[-1], float(pb.loss(res.theta)), rtol=1e-14)
    assert pb.gnorm(res.theta) < 0.5 * pb.gnorm(alg2.theta), (pb.gnorm(res.theta), pb.gnorm(alg2.theta))
    # the exact minimiser's steps are still the minimiser's (no fallback where it makes progress)
    assert {h["candidate"] for h in results["shared"][0].history[1:]} == {"minimiser"}
    with pytest.raises(ValueError, match="fallback"):
        ad.DescentConfig(fallback="sometimes")
