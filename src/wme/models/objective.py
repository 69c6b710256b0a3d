"""The ensemble's training objective, its optimiser and its early-stopping loop (method.md [M7], [M10]).

For every member e (all at once with vmap), on a minibatch of B rows with weights w_b:

    L_e(theta) = (1/B) sum_b w_b NLL_e(y_b | x_b) + c (sum max_logvar - sum min_logvar)
                 [ - <coef_e, theta_e> + (rho/2) ||theta_e||^2 ]                 (optional linear term)

and the held-out criterion is the same without the log-variance bound penalty. The optional term
is Algorithm 1's linear surrogate (coef = linear_coef) with a proximal term (rho/2) ||theta -
theta_0||^2 folded in: (rho/2)||theta - theta_0||^2 = (rho/2)||theta||^2 - rho <theta_0, theta> +
const, so coef = linear_coef + rho theta_0 (:func:`linear_term`).

With ``linear_in_loss=False`` (:func:`ensemble_loop`) the optional term enters the held-out
criterion only: the gradient steps are those of the weighted NLL alone (Algorithm 2's), and the
term changes only which epoch is best and when patience runs out. This is the authors' Algorithm 1
(numahha/wmopo builds its z-term and proximal term from detached parameters ``p.data``, method.md [M10]).

The step functions are cached on the static configuration, so the EM and policy-evaluation loops,
which re-fit one architecture many times, compile once.
"""

from __future__ import annotations

import functools
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import optax

from wme.early_stopping import TrainingLoop, adam_l2, gradient_step, kernel_mask, permutation_batches
from wme.models.config import EnsembleConfig
from wme.models.ensemble import EnsembleModel, _member_forward, make_network
from wme.models.losses import gaussian_nll, logvar_bound_penalty


def effective_weight_decay(config: EnsembleConfig, target_dim: int) -> float:
    """The coupled L2 coefficient on each member's kernels, against the member's data term mean_b w_b NLL_e:
    ``weight_decay`` ("per_member"), or ``weight_decay * E * D / 2`` ("authors": their loss averages the
    squared-error-plus-log-variance term over E members and D = ``target_dim`` output dimensions, without the
    1/2 of the NLL, and adds weight_decay / 2 times the sum of squared kernels of all members)."""
    if config.weight_decay_scale == "authors":
        return float(config.weight_decay) * config.num_members * int(target_dim) / 2.0
    if config.weight_decay_scale != "per_member":
        raise ValueError(f"weight_decay_scale must be per_member or authors, got {config.weight_decay_scale!r}")
    return float(config.weight_decay)


def make_optimizer(config: EnsembleConfig, params, target_dim: Optional[int] = None) -> optax.GradientTransformation:
    """Adam with PyTorch-style (coupled) L2 weight decay on the dense kernels of ``params``, of coefficient
    :func:`effective_weight_decay` (``target_dim`` needed with ``weight_decay_scale="authors"``)."""
    if config.weight_decay_scale != "per_member" and target_dim is None:
        raise ValueError("weight_decay_scale='authors' needs the target dimension D")
    wd = effective_weight_decay(config, target_dim or 0) if target_dim is not None else float(config.weight_decay)
    return adam_l2(config.learning_rate, wd, mask=kernel_mask(params))


def _linear(c, p):
    """<c, p> summed over all leaves of two pytrees of the same structure."""
    return sum(jnp.vdot(ci, pi) for ci, pi in zip(jax.tree_util.tree_leaves(c), jax.tree_util.tree_leaves(p)))


def linear_term(linear_coef, proximal: float, init: Optional[EnsembleModel]):
    """The optional linear term's argument (coef, rho) of the step functions, or None.

    linear_coef: a pytree like the stacked params (or None); proximal: rho >= 0, which needs
    ``init`` (the centre theta_0) and ``linear_coef``; coef = linear_coef + rho theta_0.
    """
    if proximal:
        if init is None or linear_coef is None:
            raise ValueError("proximal needs init (the centre) and linear_coef")
        # (rho/2)||theta - theta0||^2 = (rho/2)||theta||^2 - rho <theta0, theta> + const
        linear_coef = jax.tree_util.tree_map(lambda c, p0: c + proximal * p0, linear_coef, init.params)
    return None if linear_coef is None else (linear_coef, jnp.float32(proximal))


class FitData(NamedTuple):
    """Device arrays of a fit, in normalised units: training x_tr (N, I), y_tr (N, D), w_tr (N,);
    hold-out x_ho (M, I), y_ho (M, D), w_ho (M,); linear: the :func:`linear_term` argument or None."""

    x_tr: jax.Array
    y_tr: jax.Array
    w_tr: jax.Array
    x_ho: jax.Array
    y_ho: jax.Array
    w_ho: jax.Array
    linear: Optional[tuple]


def _make_steps(model: EnsembleModel, config: EnsembleConfig, linear_coef):
    """(train_step, eval_fn, optimizer) for this model's architecture; see :func:`_steps_for`."""
    return _steps_for(config, model.obs_dim + model.act_dim, model.target_dim, linear_coef is not None)


@functools.lru_cache(maxsize=32)
def _objective(config: EnsembleConfig, in_dim: int, target_dim: int, has_linear: bool):
    """(total_loss, jitted eval_fn, optimizer), pure functions of the static configuration.

    total_loss(params, x (E,B,I), y (E,B,D), w (E,B), c) -> (sum_e L_e, per-member weighted NLL (E,));
    eval_fn(params, x (N,I), y (N,D), w (N,), c) -> (E,) held-out criterion. c: the linear term's
    argument (a pytree like params and rho), or None.
    """
    net = make_network(config, target_dim)
    c_axis = (0, None) if has_linear else None

    def member_loss(p, x, y, w, c):
        mean, logvar, max_lv, min_lv = _member_forward(net, p, x)
        nll = gaussian_nll(mean, logvar, y)
        loss = jnp.mean(w * nll) + logvar_bound_penalty(max_lv, min_lv, config.logvar_bound_coef)
        if c is not None:
            coef, prox = c
            loss = loss - _linear(coef, p) + 0.5 * prox * _linear(p, p)
        return loss, jnp.mean(w * nll)

    def total_loss(params, x, y, w, c=None):
        losses, nlls = jax.vmap(member_loss, in_axes=(0, 0, 0, 0, c_axis))(params, x, y, w, c)
        return jnp.sum(losses), nlls

    def eval_fn(params, x, y, w, c=None):
        """Held-out criterion per member: weighted mean NLL (minus the linear term, if any)."""

        def one(p, c_e):
            mean, logvar, _, _ = _member_forward(net, p, x)
            val = jnp.mean(w * gaussian_nll(mean, logvar, y))
            if c_e is not None:
                coef, prox = c_e
                val = val - _linear(coef, p) + 0.5 * prox * _linear(p, p)
            return val

        return jax.vmap(one, in_axes=(0, c_axis))(params, c)

    template = jax.eval_shape(lambda k: net.init(k, jnp.zeros((1, in_dim)))["params"], jax.random.PRNGKey(0))
    return total_loss, jax.jit(eval_fn), make_optimizer(config, template, target_dim)


@functools.lru_cache(maxsize=32)
def _steps_for(config: EnsembleConfig, in_dim: int, target_dim: int, has_linear: bool):
    """(train_step, eval_fn, optimizer): train_step(params, opt_state, x (E,B,I), y (E,B,D), w (E,B), c)
    -> (params, opt_state, per-member NLL (E,)) is one Adam step on :func:`_objective`'s total loss."""
    total_loss, eval_fn, opt = _objective(config, in_dim, target_dim, has_linear)
    return functools.partial(gradient_step, total_loss, opt), eval_fn, opt


@functools.lru_cache(maxsize=32)
def ensemble_loop(config: EnsembleConfig, in_dim: int, target_dim: int, has_linear: bool,
                  linear_in_loss: bool = True) -> TrainingLoop:
    """The :class:`~wme.early_stopping.TrainingLoop` of a fit on :class:`FitData`.

    Each epoch every member draws its own permutation of the training rows (E keys split from one),
    cut into steps x batch minibatches (``permutation_batches``); a member's
    held-out criterion improves when (best - new) > min_rel_improvement * |best|.
    linear_in_loss: False puts the optional linear term (``FitData.linear``) into the held-out
    criterion only; the minibatch loss is then exactly the one without it (module doc).
    """
    _, eval_fn, opt = _objective(config, in_dim, target_dim, has_linear)
    loss_has_linear = has_linear and linear_in_loss
    total_loss = _objective(config, in_dim, target_dim, loss_has_linear)[0]
    e = config.num_members

    def loss(params, d: FitData, ib):  # ib (E, B) row indices
        return total_loss(params, d.x_tr[ib], d.y_tr[ib], d.w_tr[ib], d.linear if loss_has_linear else None)

    def score(params, d: FitData):
        return eval_fn(params, d.x_ho, d.y_ho, d.w_ho, d.linear)

    def draw(key, d: FitData):  # -> (steps, E, B)
        key, k_perm = jax.random.split(key)
        batches = jax.vmap(lambda k: permutation_batches(k, d.x_tr.shape[0], config.batch_size))
        return key, batches(jax.random.split(k_perm, e)).transpose(1, 0, 2)

    def improved(best, new):
        if config.min_rel_improvement == 0:  # also right for best = +inf (the "authors" rule's start)
            return new < best
        return (best - new) > config.min_rel_improvement * jnp.abs(best)

    return TrainingLoop(loss=loss, score=score, draw=draw, optimizer=opt, improved=improved)
