"""Algorithm 1 as a descent method on the weighted loss L_hat (method.md [M5], [M9], [M10]).

The objective (method.md [M5], SPEC 3.4) on a flat parameter vector theta (P,):

    L_hat(theta) = -(1/N) sum_n w_theta(s_n,a_n) ln P_theta(s'_n|s_n,a_n),   w_theta = d_theta^pi / d^D,

    grad L_hat(theta_i) = grad_theta [ -(1/N) sum_n w_i,n ln P_theta,n ]_{theta_i} - c_i,
    c_i = (1/N) sum_n w_i,n ln P_theta_i,n z_i(s_n),      z = grad_theta ln d_theta^pi  ([M9]),

(for self-normalised weights w^alpha / mean w^alpha, c_i gets the factor alpha and z_n - zbar).
The local surrogate of Eq. 5 ([M10]; :mod:`wme.lsdg.surrogate`)

    S_i(theta) = -(1/N) sum_n w_i,n ln P_theta,n - (theta - theta_i) . c_i

has S_i(theta_i) = L_hat(theta_i) and grad S_i(theta_i) = grad L_hat(theta_i).

Scheme chosen: a proximal-point method with backtracking on rho (a Levenberg-Marquardt /
trust-region ratio test). At iterate theta_i:

 (a) (w_i, c_i) = weights_and_z(theta_i), g_i = grad S_i(theta_i) = grad L_hat(theta_i);
 (b)-(c) candidate theta_c = argmin_theta S_i(theta) + (rho/2) ||theta - theta_i||^2 (centred at the
     ITERATE, so a small step is a preconditioned gradient step -(H_nll + rho I)^-1 g_i);
 (d) predicted decrease pred = S_i(theta_i) - S_i(theta_c) (>= (rho/2)||theta_c - theta_i||^2 > 0 for an
     exact minimiser; ``decrease_model="linear"`` uses -g_i . (theta_c - theta_i), the Armijo form),
     actual decrease act = L_hat(theta_i) - L_hat(theta_c) with L_hat RE-ESTIMATED at theta_c.
     Accept if act - margin >= accept_ratio * pred - noise_tolerance, margin >= 0 the noise of an
     estimated act (:func:`paired_decrease`: a one-sided Student-t bound over replicate estimates,
     so only a MEASURED decrease passes); then rho *= decrease when act / pred >= good_ratio.
     Otherwise rho *= increase and retry from theta_i (backtracking).
 Stop when ||g_i|| <= max(grad_tol, grad_rtol ||g_0||), or when the iteration / backtrack / rho
 budget is spent.

Why this and not an Armijo line search along theta_c - theta_i: the surrogate is unbounded below
in general (its z-term is linear), so its minimiser without a proximal term need not exist and a
line search has no direction to search; with the proximal term the candidate exists for every
rho > 0 (strongly convex when the weighted NLL is convex, e.g. softmax logits), moves along -g_i
as rho -> infinity (so act / pred -> 1 and backtracking always terminates for smooth L_hat), and
tends to the surrogate's Newton-type step as rho -> 0. Growing rho is the same one-parameter
family the existing ``full`` method already uses, only the centre changes from theta_wfit to
theta_i, so the fixed point is grad L_hat = 0 instead of grad L_hat = -rho (theta* - theta_wfit*).
With noise_tolerance = 0 every accepted step strictly decreases the objective the driver sees; with an
estimated objective and the margin of :func:`paired_decrease`, an accepted step's decrease exceeds the
one-sided ``confidence`` bound of its replicate estimates (for Gaussian replicate noise a step that does
not decrease the expected objective passes with probability at most 1 - confidence).

Comparison schemes (Algorithm 2, the old weighted-fit-centred scheme, the authors' variant)
are in :mod:`wme.algorithms.algorithm1_comparisons`. For the neural dynamics model (L_hat estimated
from simulated samples and a fitted density ratio) the callbacks are
:class:`wme.algorithms.full_surrogate.FullDescent` (``evaluate(method="full")``'s default
``full_scheme="descent"``), with common random numbers in ``objective_pair``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from wme.types import Array


class LocalInfo(NamedTuple):
    """What Algorithm 1 needs at an iterate theta_i (steps 1-3 of [M10])."""

    weights: Array
    """(N,) w_i,n, the weights at theta_i (exact or estimated)."""
    linear_term: Array
    """(P,) c_i with grad L_hat(theta_i) = grad_theta weighted_nll(theta, w_i)|_{theta_i} - c_i."""


WeightedNLL = Callable[[Array, Array], Array]
"""``(theta (P,), w (N,)) -> scalar`` -(1/N) sum_n w_n ln P_theta,n; JAX-traceable."""
SurrogateMinimiser = Callable[[Array, LocalInfo, float], Array]
"""``(centre (P,), info, rho) -> theta (P,)``: (approximately) argmin_theta
weighted_nll(theta, info.weights) - theta . info.linear_term + (rho/2)||theta - centre||^2,
warm-started at ``centre`` (the constant c . theta_i of S_i does not move the argmin)."""


@dataclasses.dataclass(frozen=True)
class WeightedLossProblem:
    """The callbacks every scheme of this module and of algorithm1_comparisons uses."""

    weighted_nll: WeightedNLL
    weights_and_z: Callable[[Array], LocalInfo]
    """theta (P,) -> LocalInfo at theta (re-estimated: ratio fit, LSDG, ... for a neural model)."""
    objective: Callable[[Array], float]
    """theta (P,) -> L_hat(theta), with the weights at theta (exact, or re-estimated)."""


def surrogate_value(weighted_nll: WeightedNLL, theta: Array, theta_i: Array, info: LocalInfo) -> Array:
    """Scalar S_i(theta) = weighted_nll(theta, w_i) - (theta - theta_i) . c_i (paper Eq. 5)."""
    return weighted_nll(theta, info.weights) - jnp.dot(theta - theta_i, info.linear_term)


def loss_gradient(grad_nll: Callable, theta_i: Array, info: LocalInfo) -> Array:
    """(P,) grad L_hat(theta_i) = grad S_i(theta_i) = grad_nll(theta_i, w_i) - c_i, with
    ``grad_nll = jax.grad(weighted_nll)``."""
    return grad_nll(theta_i, info.weights) - info.linear_term


@dataclasses.dataclass(frozen=True)
class DescentConfig:
    """Settings of :func:`algorithm1_descent` (defaults suit an exact float64 problem)."""

    rho0: float = 1.0
    rho_min: float = 1e-6
    rho_max: float = 1e12
    increase: float = 4.0
    """rho *= increase after a rejected candidate (backtracking)."""
    decrease: float = 0.5
    """rho *= decrease after an accepted step with act / pred >= good_ratio."""
    accept_ratio: float = 1e-4
    """Sufficient decrease: accept if act >= accept_ratio * pred - noise_tolerance."""
    good_ratio: float = 0.75
    decrease_model: str = "surrogate"
    """pred = S_i(theta_i) - S_i(theta_c) ("surrogate") or -g_i . (theta_c - theta_i) ("linear")."""
    noise_tolerance: float = 0.0
    """A fixed LOOSENING of the test (act >= accept_ratio * pred - noise_tolerance); 0 (the default) for
    every scheme of wme: the noise of an estimated L_hat enters as ``objective_pair``'s margin instead,
    which TIGHTENS it."""
    grad_tol: float = 0.0
    grad_rtol: float = 1e-6
    """Stop when ||g_i|| <= max(grad_tol, grad_rtol * ||g_0||)."""
    resolution: Optional[float] = None
    """Stop (reason "resolution") when |pred| <= resolution: L_hat differences that small are
    round-off. None: 16 eps max(1, |L_hat(theta_i)|) in theta's dtype."""
    max_iterations: int = 1000
    max_backtracks: int = 40
    """Rejected candidates allowed in one iteration before the run stops."""
    fallback: str = "gradient"
    """What to try when the surrogate minimiser returns a candidate without a predicted decrease above the
    resolution (an early-stopped fit that kept its warm start, a non-finite or uphill fit): "gradient" the
    proximal gradient step theta_i - g_i / rho (the large-rho limit of the proximal candidate; its
    predicted decrease is ||g_i||^2 / rho to first order) for this and the iteration's later backtracks;
    "none" stop with reason "resolution" (round-off) or backtrack (uphill), as before."""

    def __post_init__(self):
        if self.decrease_model not in ("surrogate", "linear"):
            raise ValueError(f"decrease_model must be surrogate or linear, got {self.decrease_model!r}")
        if self.fallback not in ("gradient", "none"):
            raise ValueError(f"fallback must be gradient or none, got {self.fallback!r}")
        if not (0 < self.rho_min <= self.rho0 <= self.rho_max) or self.increase <= 1 or not 0 < self.decrease <= 1:
            raise ValueError("need 0 < rho_min <= rho0 <= rho_max, increase > 1, 0 < decrease <= 1")


@dataclasses.dataclass
class DescentResult:
    """theta (P,) the last accepted iterate; history: one dict per accepted iterate
    (iteration 0 = theta0) with objective, grad_norm, rho (of the accepted step), backtracks,
    ratio (act / pred), predicted, actual, reference (the L_hat(theta_i) the step was compared
    with: the cached value, or the pair's first), tolerance (the noise slack of its test),
    step_norm, theta (the iterate, (P,)), candidate ("minimiser" or "gradient": which made the accepted step),
    attempts (every candidate of that step, the accepted one last: candidate, rho, predicted, actual, tolerance);
    reason: converged, max_iterations,
    max_backtracks, rho_max or resolution; num_objective_evals counts calls of ``objective``
    (or of ``objective_pair``)."""

    theta: Array
    history: list
    converged: bool
    reason: str
    num_objective_evals: int
    final_attempts: list = dataclasses.field(default_factory=list)
    """The candidates tried in the step that ended the run without an accepted one (each a dict of candidate,
    rho, predicted, actual, tolerance; actual None where it was not measured); empty when the budget ended it."""


def algorithm1_descent(
    theta0: Array,
    problem: WeightedLossProblem,
    surrogate_minimiser: SurrogateMinimiser,
    config: Optional[DescentConfig] = None,
    *,
    objective_pair: Optional[Callable[[Array, Array], tuple]] = None,
    rho_floor: Optional[Callable[[Array, LocalInfo], float]] = None,
    on_accept: Optional[Callable[[dict], None]] = None,
) -> DescentResult:
    """Descend L_hat from ``theta0`` (P,) by proximal steps on Algorithm 1's surrogate (module doc).

    objective_pair: optional ``(theta_i, theta_c) -> (L_hat(theta_i), L_hat(theta_c))`` evaluated
      with common random numbers (same simulated samples / ratio-fit seed for both), used for the
      acceptance test instead of the cached L_hat(theta_i) and objective(theta_c): for an
      estimated L_hat the paired difference is far less noisy than two independent estimates.
      The history's objective is then the pair's second value at each accepted candidate. It may
      return a third value, a margin >= 0 by which the measured decrease must exceed the test's
      threshold (act - margin >= accept_ratio * pred - noise_tolerance; e.g. :func:`paired_decrease`'s
      one-sided Student-t bound over replicate key pairs), recorded as the row's ``tolerance``.
    rho_floor: optional ``(theta_i, info_i) -> rho`` lower bound applied at the start of each
      iteration (e.g. the weight-space trust region of evaluation.full_proximal_coefficient).
    on_accept: optional callback with each history row as soon as it is recorded (theta0's row
      first, then every accepted iterate's, after ``weights_and_z`` of that iterate was called):
      lets a caller score the checkpoints (Monte-Carlo estimates, progress) as they come.
    """
    cfg = config or DescentConfig()
    grad_nll = jax.jit(jax.grad(problem.weighted_nll))
    nll = jax.jit(problem.weighted_nll)
    theta = jnp.asarray(theta0)
    info = problem.weights_and_z(theta)
    g = loss_gradient(grad_nll, theta, info)
    obj = float(problem.objective(theta))
    n_evals = 1
    gnorm = float(jnp.linalg.norm(g))
    tol = max(cfg.grad_tol, cfg.grad_rtol * gnorm)
    rho = cfg.rho0
    history = [dict(iteration=0, objective=obj, grad_norm=gnorm, rho=None, backtracks=0, ratio=None,
                    predicted=None, actual=None, reference=None, tolerance=None, step_norm=0.0, theta=theta,
                    candidate=None)]
    if on_accept is not None:
        on_accept(history[0])
    reason = "max_iterations"
    rejected = []
    for it in range(1, cfg.max_iterations + 1):
        if gnorm <= tol:
            reason = "converged"
            break
        s_i = float(nll(theta, info.weights))
        res = (cfg.resolution if cfg.resolution is not None
               else 16 * float(jnp.finfo(theta.dtype).eps) * max(1.0, abs(obj), abs(s_i)))
        if rho_floor is not None:
            rho = max(rho, float(rho_floor(theta, info)))
        accepted = False
        backtracks = 0
        kind = "minimiser"
        attempts = []
        while True:
            cand = (jnp.asarray(surrogate_minimiser(theta, info, rho)) if kind == "minimiser"
                    else theta - g / rho)
            step = cand - theta
            if cfg.decrease_model == "surrogate":
                pred = s_i - float(surrogate_value(nll, cand, theta, info))
            else:
                pred = -float(jnp.dot(g, step))
            finite = math.isfinite(pred) and bool(jnp.all(jnp.isfinite(cand)))
            attempt = dict(candidate=kind, rho=rho, predicted=pred, actual=None, tolerance=None)
            attempts.append(attempt)
            if kind == "minimiser" and cfg.fallback == "gradient" and not (finite and pred > res):
                kind = "gradient"  # the minimiser made no predicted progress: the proximal gradient step instead
                continue
            if finite and abs(pred) <= res:
                reason = "resolution"
                break
            if finite and pred > 0:
                slack = 0.0
                if objective_pair is not None:
                    vals = [float(v) for v in objective_pair(theta, cand)]
                    ref, obj_c = vals[0], vals[1]
                    if len(vals) > 2:
                        slack = vals[2]
                else:
                    ref, obj_c = obj, float(problem.objective(cand))
                n_evals += 1
                act = ref - obj_c
                tolerance = slack
                attempt.update(actual=act, tolerance=tolerance)
                if math.isfinite(act) and act - slack >= cfg.accept_ratio * pred - cfg.noise_tolerance:
                    accepted = True
                    break
            backtracks += 1
            rho *= cfg.increase
            if backtracks > cfg.max_backtracks or rho > cfg.rho_max:
                reason = "max_backtracks" if backtracks > cfg.max_backtracks else "rho_max"
                break
        if not accepted:
            rejected = attempts
            break
        ratio = act / pred
        theta = cand
        # the cached objective of the new iterate: with common random numbers the next pair re-estimates it
        obj = obj_c
        info = problem.weights_and_z(theta)
        g = loss_gradient(grad_nll, theta, info)
        gnorm = float(jnp.linalg.norm(g))
        history.append(dict(iteration=it, objective=obj, grad_norm=gnorm, rho=rho, backtracks=backtracks,
                            ratio=ratio, predicted=pred, actual=act, reference=ref, tolerance=tolerance,
                            step_norm=float(jnp.linalg.norm(step)), theta=theta, candidate=kind,
                            attempts=attempts))
        if on_accept is not None:
            on_accept(history[-1])
        if ratio >= cfg.good_ratio:
            rho = max(cfg.rho_min, rho * cfg.decrease)
    else:
        if gnorm <= tol:
            reason = "converged"
    return DescentResult(theta=theta, history=history, converged=reason == "converged", reason=reason,
                         num_objective_evals=n_evals, final_attempts=rejected)


def paired_decrease(reference_values, candidate_values, *, confidence: float = 0.95,
                    factor: float = 1.0) -> tuple[float, float, float]:
    """The measured decrease of an estimated objective over R replicate comparisons.

    reference_values, candidate_values (R,): estimates of F(theta_i) and F(theta_c), replicate r from
    its own independent keys (simulation, ratio fit) and the SAME keys on both sides (common random
    numbers), so d_r = F_r(theta_i) - F_r(theta_c) are R independent draws of the estimated decrease.
    Returns (mean_r F_r(theta_i), mean_r F_r(theta_c), margin) with

        margin = factor * t_{confidence, R-1} * sd(d) / sqrt(R)      (sd with ddof 1; 0 for R = 1),

    so ``mean(d) - margin > 0`` is the one-sided Student-t test that the expected decrease is positive
    (``algorithm1_descent``'s acceptance test with the margin of ``objective_pair``). factor 0: no margin."""
    from scipy import stats

    ref = np.asarray(reference_values, np.float64)
    cand = np.asarray(candidate_values, np.float64)
    if ref.shape != cand.shape or ref.ndim != 1 or ref.size < 1:
        raise ValueError(f"need two (R,) arrays of one shape, got {ref.shape} and {cand.shape}")
    if not 0.5 <= confidence < 1 or factor < 0:
        raise ValueError(f"need confidence in [0.5, 1) and factor >= 0, got {confidence}, {factor}")
    r = ref.size
    margin = 0.0
    if r > 1 and factor > 0:
        d = ref - cand
        margin = float(factor * stats.t.ppf(confidence, r - 1) * d.std(ddof=1) / math.sqrt(r))
    return float(ref.mean()), float(cand.mean()), margin


def make_newton_minimiser(weighted_nll: WeightedNLL, *, tol: float = 1e-13, max_iter: int = 100,
                          rcond: float = 1e-10) -> SurrogateMinimiser:
    """A :data:`SurrogateMinimiser` for small P: damped Newton with an Armijo backtracking line
    search on F(theta) = weighted_nll(theta, w) - theta . c + (rho/2)||theta - centre||^2, all inside
    one jitted ``lax.while_loop`` (Hessian P x P by ``jax.hessian``). Exact (to ||grad F|| <= tol)
    when the weighted NLL is convex (softmax logits linear in theta). The step is the minimum-norm
    one: eigen-directions of the Hessian with curvature <= rcond * max |curvature| (softmax shift
    invariance when rho = 0, along which grad F vanishes) are left untouched, so rho = 0 (the
    weighted re-fit) does not drift along them."""

    def f(theta, w, c, rho, centre):
        return weighted_nll(theta, w) - jnp.dot(theta, c) + 0.5 * rho * jnp.sum((theta - centre) ** 2)

    grad_f, hess_f = jax.grad(f), jax.hessian(f)

    @jax.jit
    def solve(centre, w, c, rho):
        def newton_step(state):
            theta, k, _, _ = state
            gr = grad_f(theta, w, c, rho, centre)
            h = hess_f(theta, w, c, rho, centre)
            lam, vec = jnp.linalg.eigh(h)
            inv = jnp.where(lam > rcond * jnp.max(jnp.abs(lam)), 1.0 / jnp.where(lam > 0, lam, 1.0), 0.0)
            d = -vec @ (inv * (vec.T @ gr))  # minimum-norm Newton step on the positive-curvature space
            f0, slope = f(theta, w, c, rho, centre), jnp.dot(gr, d)

            def ls_cond(t_j):
                t, j = t_j
                return (f(theta + t * d, w, c, rho, centre) > f0 + 1e-4 * t * slope) & (j < 60)

            t, _ = jax.lax.while_loop(ls_cond, lambda t_j: (0.5 * t_j[0], t_j[1] + 1),
                                      (jnp.ones((), theta.dtype), jnp.zeros((), jnp.int32)))
            new = theta + t * d
            return new, k + 1, jnp.linalg.norm(grad_f(new, w, c, rho, centre)), jnp.linalg.norm(t * d)

        def cond(state):
            _, k, gn, sn = state
            return (k < max_iter) & (gn > tol) & (sn > 0)

        gn0 = jnp.linalg.norm(grad_f(centre, w, c, rho, centre))
        init = (centre, jnp.zeros((), jnp.int32), gn0, jnp.ones((), centre.dtype))
        return jax.lax.while_loop(cond, newton_step, init)[0]

    def minimiser(centre, info, rho):
        centre = jnp.asarray(centre)
        return solve(centre, info.weights, info.linear_term, jnp.asarray(rho, centre.dtype))

    return minimiser


def history_array(history: list, key: str) -> np.ndarray:
    """The column ``key`` of a history (list of dicts) as a float array (None -> nan)."""
    return np.array([np.nan if h.get(key) is None else h[key] for h in history], dtype=float)


__all__ = [
    "DescentConfig",
    "DescentResult",
    "LocalInfo",
    "SurrogateMinimiser",
    "WeightedLossProblem",
    "algorithm1_descent",
    "history_array",
    "loss_gradient",
    "make_newton_minimiser",
    "paired_decrease",
    "surrogate_value",
]
