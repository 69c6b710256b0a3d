"""The schemes :func:`wme.algorithms.algorithm1_descent.algorithm1_descent` is compared with,
on the same :class:`~wme.algorithms.algorithm1_descent.WeightedLossProblem` (theta flat, (P,)).

- :func:`algorithm2_fixed_point` (method.md [M11], SPEC 3.5): theta_{i+1} = argmin_theta
  -(1/N) sum_n w_{theta_i,n} ln P_theta,n (weights frozen at theta_i). A fixed point theta* solves
  grad_theta weighted_nll(theta*, w_theta*) = 0, so grad L_hat(theta*) = -c(theta*) (the z-term),
  which is not 0 in general.
- :func:`weighted_fit_centred_scheme` (evaluation.py's earlier ``method="full"``, now
  ``full_scheme="weighted_fit"``):
  theta_wfit,i = argmin weighted_nll(., w_i), then theta_{i+1} = argmin S_i(theta) +
  (rho_i/2)||theta - theta_wfit,i||^2. At a fixed point grad S_i(theta*) + rho (theta* - theta_wfit*) = 0
  and grad S_i(theta*) = grad L_hat(theta*), so grad L_hat(theta*) = -rho (theta* - theta_wfit*) != 0.
- :func:`authors_variant` (numahha/wmopo ``regression.py``, SPEC 4.0; evaluation.py's
  ``full_scheme="authors"`` for the neural model): the z-term and the proximal
  term are built from detached parameters, so the re-fit descends the weighted NLL only and the
  two terms enter the early-stopping score. Modelled here deterministically: full-batch gradient
  descent theta_{k+1} = theta_k - lr grad weighted_nll(theta_k, w_i) from theta_i, score_k =
  S_i(theta_k) + penalty ||theta_k - theta_i||^2 (the authors' penalty form; their pendulum run uses 0),
  stopped once the score has not improved for more than ``patience`` steps, returning the LAST
  iterate (their code keeps the final parameters); K outer iterations, the checkpoint with the
  lowest L_hat selected (as their Estep). Every inner run takes at least patience + 1 steps of
  descent on the weighted NLL, so a fixed point of the outer loop has grad weighted_nll = 0:
  it is Algorithm 2's fixed point, the score changes only how far each re-fit goes. On a full
  tabular softmax model the weights are constant on each (s, a) block, the weighted NLL's
  minimiser is the ERM fit for every weight vector and its gradient at ERM is 0: started from ERM
  the variant (like Algorithm 2) never moves.

Each returns a :class:`SchemeResult` whose history has objective = L_hat and grad_norm =
||grad L_hat|| per iterate.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional, Union

import jax
import jax.numpy as jnp

from wme.algorithms.algorithm1_descent import (
    LocalInfo,
    SurrogateMinimiser,
    WeightedLossProblem,
    loss_gradient,
    surrogate_value,
)
from wme.types import Array

WeightedFit = Callable[[Array, Array], Array]
"""``(start (P,), w (N,)) -> argmin_theta weighted_nll(theta, w)`` warm-started at ``start``."""


@dataclasses.dataclass
class SchemeResult:
    """theta (P,) the last iterate (``selected`` the checkpoint a scheme would return, if
    different); history: one dict per iterate with iteration, objective, grad_norm, step_norm
    and scheme-specific entries; converged: ||theta_{i+1} - theta_i|| <= step_tol was reached."""

    theta: Array
    history: list
    converged: bool
    selected: Optional[Array] = None
    extra: dict = dataclasses.field(default_factory=dict)


def weighted_fit_from_minimiser(minimiser: SurrogateMinimiser) -> WeightedFit:
    """The weighted re-fit as the surrogate minimiser with c = 0 and rho = 0."""

    def fit(start, w):
        return minimiser(start, LocalInfo(w, jnp.zeros_like(start)), 0.0)

    return fit


def _row(problem, grad_nll, it, theta, info, step_norm, **extra):
    g = loss_gradient(grad_nll, theta, info)
    return dict(iteration=it, objective=float(problem.objective(theta)), grad_norm=float(jnp.linalg.norm(g)),
                step_norm=step_norm, **extra)


def algorithm2_fixed_point(theta0: Array, problem: WeightedLossProblem, weighted_fit: WeightedFit, *,
                           max_iterations: int = 500, step_tol: float = 1e-11) -> SchemeResult:
    """Iterate theta_{i+1} = weighted_fit(theta_i, w_{theta_i}) (Eq. 7) until
    ||theta_{i+1} - theta_i|| <= step_tol or ``max_iterations``."""
    grad_nll = jax.jit(jax.grad(problem.weighted_nll))
    theta = jnp.asarray(theta0)
    info = problem.weights_and_z(theta)
    history = [_row(problem, grad_nll, 0, theta, info, 0.0)]
    converged = False
    for it in range(1, max_iterations + 1):
        new = jnp.asarray(weighted_fit(theta, info.weights))
        step = float(jnp.linalg.norm(new - theta))
        theta = new
        info = problem.weights_and_z(theta)
        history.append(_row(problem, grad_nll, it, theta, info, step))
        if step <= step_tol:
            converged = True
            break
    return SchemeResult(theta=theta, history=history, converged=converged)


def weighted_fit_centred_scheme(theta0: Array, problem: WeightedLossProblem, minimiser: SurrogateMinimiser,
                                rho: Union[float, Callable[[Array, LocalInfo], float]], *,
                                weighted_fit: Optional[WeightedFit] = None, max_iterations: int = 500,
                                step_tol: float = 1e-11) -> SchemeResult:
    """The old Algorithm 1: theta_wfit,i = weighted_fit(theta_i, w_i);
    theta_{i+1} = argmin S_i(theta) + (rho_i/2)||theta - theta_wfit,i||^2 (``rho`` a constant or
    ``(theta_i, info_i) -> rho_i``, e.g. the weight-space rule of evaluation.full_proximal_coefficient).
    ``extra`` holds theta_wfit and rho of the last iteration (for the fixed-point identity
    grad L_hat(theta*) = -rho (theta* - theta_wfit*))."""
    weighted_fit = weighted_fit or weighted_fit_from_minimiser(minimiser)
    grad_nll = jax.jit(jax.grad(problem.weighted_nll))
    theta = jnp.asarray(theta0)
    info = problem.weights_and_z(theta)
    history = [_row(problem, grad_nll, 0, theta, info, 0.0)]
    converged, wfit, rho_i = False, None, None
    for it in range(1, max_iterations + 1):
        rho_i = float(rho(theta, info) if callable(rho) else rho)
        wfit = jnp.asarray(weighted_fit(theta, info.weights))
        new = jnp.asarray(minimiser(wfit, info, rho_i))
        step = float(jnp.linalg.norm(new - theta))
        theta = new
        info = problem.weights_and_z(theta)
        history.append(_row(problem, grad_nll, it, theta, info, step, rho=rho_i,
                            wfit_distance=float(jnp.linalg.norm(theta - wfit))))
        if step <= step_tol:
            converged = True
            break
    return SchemeResult(theta=theta, history=history, converged=converged,
                        extra=dict(theta_wfit=wfit, rho=rho_i))


def authors_variant(theta0: Array, problem: WeightedLossProblem, *, learning_rate: float,
                    patience: int = 20, max_inner_steps: int = 10_000, num_iterations: int = 10,
                    penalty: float = 0.0, step_tol: float = 0.0) -> SchemeResult:
    """The authors' Algorithm 1 (module doc): K = ``num_iterations`` outer iterations of a
    gradient-descent re-fit of the weighted NLL early-stopped on
    score(theta) = S_i(theta) + penalty ||theta - theta_i||^2 (value only, no gradient).
    ``selected`` is the checkpoint (theta_0..theta_K) with the lowest L_hat; ``extra["inner_steps"]``
    lists the re-fit lengths."""
    wnll = problem.weighted_nll
    grad_nll = jax.jit(jax.grad(wnll))

    @jax.jit
    def refit(theta_i, w, c):
        info = LocalInfo(w, c)

        def score(theta):
            return surrogate_value(wnll, theta, theta_i, info) + penalty * jnp.sum((theta - theta_i) ** 2)

        def body(state):
            theta, best, since, k = state
            sc = score(theta)
            new = theta - learning_rate * jax.grad(wnll)(theta, w)
            improved = sc < best
            return new, jnp.where(improved, sc, best), jnp.where(improved, 0, since + 1), k + 1

        def cond(state):
            return (state[2] <= patience) & (state[3] < max_inner_steps)

        init = (theta_i, jnp.asarray(jnp.inf, theta_i.dtype), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))
        theta, _, _, k = jax.lax.while_loop(cond, body, init)
        return theta, k

    theta = jnp.asarray(theta0)
    info = problem.weights_and_z(theta)
    history = [_row(problem, grad_nll, 0, theta, info, 0.0)]
    checkpoints, steps, converged = [theta], [], False
    for it in range(1, num_iterations + 1):
        new, k = refit(theta, info.weights, info.linear_term)
        step = float(jnp.linalg.norm(new - theta))
        theta = new
        info = problem.weights_and_z(theta)
        steps.append(int(k))
        history.append(_row(problem, grad_nll, it, theta, info, step, inner_steps=int(k)))
        checkpoints.append(theta)
        if step <= step_tol:
            converged = True
            break
    best = min(range(len(history)), key=lambda j: history[j]["objective"])
    return SchemeResult(theta=theta, history=history, converged=converged, selected=checkpoints[best],
                        extra=dict(inner_steps=steps, selected_iteration=best))


__all__ = [
    "SchemeResult",
    "WeightedFit",
    "algorithm2_fixed_point",
    "authors_variant",
    "weighted_fit_centred_scheme",
    "weighted_fit_from_minimiser",
]
