"""MLP classifier density ratio (method.md [M8]; the authors' ratio model, experiments.md [E0]).

logit(x) = MLP(x_norm), hidden ``config.hidden_sizes`` with ``config.activation``, linear
scalar output. (The authors' network ends in a softplus r(x) > 0 and trains
mean log(1+r) over ref + mean [log(1+r) - log r] over target; with logit = log r this is
exactly the balanced logistic loss used here, so the two parametrise the same model.)

Training: balanced minibatches (batch_size // 2 ref rows and batch_size // 2 target rows
per step, each class reshuffled every epoch; the smaller class cycles through extra
permutations), Adam with PyTorch-style weight decay (L2 added to the gradient), early
stopping on a held-out split (``holdout_fraction`` of each class) with patience
``patience`` epochs; the parameters with the best held-out loss are returned. An epoch is a
``lax.scan`` over minibatches, ``epochs_per_chunk`` epochs are one jitted ``lax.scan``, and
the patience rule is applied inside that scan per epoch (epochs after the stop are skipped by
``lax.cond``), so the result does not depend on the chunk size; the host only loops over
chunks and stops once the scan reports it has stopped.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from wme.ratio.base import (
    RatioConfig,
    RatioEstimator,
    class_weights,
    classifier_loss,
    prior_log_offset,
)
from wme.ratio.features import fit_normalizer
from wme.types import Array, PRNGKey

_ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "silu": nn.silu}


class MLPClassifier(nn.Module):
    """x (B, D) normalised -> logit (B,)."""

    hidden_sizes: tuple[int, ...]
    activation: str = "tanh"

    @nn.compact
    def __call__(self, x):
        act = _ACTIVATIONS[self.activation]
        h = x
        for i, width in enumerate(self.hidden_sizes):
            h = act(nn.Dense(width, name=f"hidden_{i}")(h))
        return nn.Dense(1, name="out")(h)[..., 0]


def _module(config: RatioConfig) -> MLPClassifier:
    if config.activation not in _ACTIVATIONS:
        raise ValueError(
            f"unknown activation {config.activation!r}; choose one of {sorted(_ACTIVATIONS)}"
        )
    return MLPClassifier(hidden_sizes=tuple(config.hidden_sizes), activation=config.activation)


def _optimizer(config: RatioConfig) -> optax.GradientTransformation:
    return optax.chain(optax.add_decayed_weights(config.weight_decay),
                       optax.adam(config.learning_rate))


class TrainState(NamedTuple):
    """Carry of the epoch scan."""

    params: dict
    opt_state: optax.OptState
    key: jax.Array
    best_params: dict
    best_val: jax.Array   # () best held-out loss so far
    best_epoch: jax.Array  # () int32, epoch count at which best_val was reached (0 = init)
    epoch: jax.Array       # () int32, number of epochs completed


def _tree_where(cond, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(cond, x, y), a, b)


def _epoch_indices(key: PRNGKey, n: int, total: int) -> Array:
    """``total`` indices into range(n): concatenated independent permutations, truncated."""
    reps = math.ceil(total / n)
    keys = jax.random.split(key, reps)
    perms = jax.vmap(lambda k: jax.random.permutation(k, n))(keys)
    return perms.reshape(-1)[:total]


class _Static(NamedTuple):
    """The settings that change the compiled program (everything else is traced)."""

    hidden_sizes: tuple[int, ...]
    activation: str
    learning_rate: float
    weight_decay: float
    batch_size: int
    n_epochs: int


@partial(jax.jit, static_argnames=("static",))
def _train_chunk(state: TrainState, xr, xt, xr_val, xt_val, w_ref, w_target, max_epochs,
                 patience, *, static: _Static):
    """Run ``static.n_epochs`` epochs (skipping those after early stopping).

    xr (n_r, D), xt (n_t, D) normalised training rows; xr_val, xt_val held-out rows;
    max_epochs, patience: int32 scalars. Returns (state, train (n_epochs,), val (n_epochs,)):
    per-epoch mean training loss and held-out loss (NaN for skipped epochs).
    """
    module = MLPClassifier(hidden_sizes=static.hidden_sizes, activation=static.activation)
    opt = optax.chain(optax.add_decayed_weights(static.weight_decay),
                      optax.adam(static.learning_rate))
    half = static.batch_size // 2
    n_r, n_t = xr.shape[0], xt.shape[0]
    steps = max(1, math.ceil(max(n_r, n_t) / half))

    def loss_fn(params, a, b):
        return classifier_loss(module.apply(params, a), module.apply(params, b),
                               w_ref=w_ref, w_target=w_target)

    grad_fn = jax.value_and_grad(loss_fn)

    def sgd_step(carry, idx):
        params, opt_state = carry
        ir, it = idx
        loss, g = grad_fn(params, xr[ir], xt[it])
        updates, opt_state = opt.update(g, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    def run_epoch(s: TrainState):
        key, k_r, k_t = jax.random.split(s.key, 3)
        ir = _epoch_indices(k_r, n_r, steps * half).reshape(steps, half)
        it = _epoch_indices(k_t, n_t, steps * half).reshape(steps, half)
        (params, opt_state), losses = jax.lax.scan(sgd_step, (s.params, s.opt_state), (ir, it))
        val = loss_fn(params, xr_val, xt_val)
        epoch = s.epoch + 1
        improved = val < s.best_val
        new = TrainState(
            params=params, opt_state=opt_state, key=key,
            best_params=_tree_where(improved, params, s.best_params),
            best_val=jnp.where(improved, val, s.best_val),
            best_epoch=jnp.where(improved, epoch, s.best_epoch),
            epoch=epoch,
        )
        return new, (jnp.mean(losses), val)

    def skip(s: TrainState):
        nan = jnp.float32(jnp.nan)
        return s, (nan, nan)

    def body(s: TrainState, _):
        active = (s.epoch < max_epochs) & (s.epoch - s.best_epoch < patience)
        return jax.lax.cond(active, run_epoch, skip, s)

    state, (train, val) = jax.lax.scan(body, state, None, length=static.n_epochs)
    return state, train, val


@partial(jax.jit, static_argnames=("hidden_sizes", "activation"))
def _apply(params, xn, *, hidden_sizes, activation):
    return MLPClassifier(hidden_sizes=hidden_sizes, activation=activation).apply(params, xn)


def _make_score(config: RatioConfig):
    hs, act = tuple(config.hidden_sizes), config.activation

    def score(params, normalizer, x):
        """x (n, D) -> (n,) logit."""
        return _apply(params, normalizer.normalize(x), hidden_sizes=hs, activation=act)

    return score


def _split(key: PRNGKey, n: int, frac: float) -> tuple[np.ndarray, np.ndarray]:
    """Random (train_idx, val_idx) with max(1, round(frac n)) validation rows (n >= 2)."""
    n_val = min(max(1, int(round(frac * n))), n - 1)
    perm = np.asarray(jax.random.permutation(key, n))
    return perm[n_val:], perm[:n_val]


def fit_mlp(x_ref: np.ndarray, x_target: np.ndarray, config: RatioConfig, key: PRNGKey,
            init: Optional[RatioEstimator] = None) -> RatioEstimator:
    """Fit the MLP classifier. x_ref (N_D, D), x_target (N_S, D) validated float32 arrays.

    With ``init`` its normaliser and parameters are reused (warm start); the optimiser state
    starts fresh. history: "train_loss", "val_loss" per epoch, "init_val_loss" (held-out loss
    of the starting parameters), "best_epoch".
    """
    module = _module(config)
    k_split_r, k_split_t, k_init, k_train = jax.random.split(key, 4)
    if init is not None:
        normalizer = init.features
        params = init.params
    else:
        normalizer = fit_normalizer(np.concatenate([x_ref, x_target]), config.standardize)
        params = module.init(k_init, jnp.zeros((1, x_ref.shape[1]), jnp.float32))
    tr_r, va_r = _split(k_split_r, x_ref.shape[0], config.holdout_fraction)
    tr_t, va_t = _split(k_split_t, x_target.shape[0], config.holdout_fraction)
    xr = normalizer.normalize(jnp.asarray(x_ref))
    xt = normalizer.normalize(jnp.asarray(x_target))
    xr_tr, xr_va, xt_tr, xt_va = xr[tr_r], xr[va_r], xt[tr_t], xt[va_t]
    n_r, n_t = len(tr_r), len(tr_t)
    w_ref, w_target = class_weights(n_r, n_t, config.balance_classes)
    w_ref, w_target = jnp.float32(w_ref), jnp.float32(w_target)

    val0 = classifier_loss(module.apply(params, xr_va), module.apply(params, xt_va),
                           w_ref=w_ref, w_target=w_target)
    state = TrainState(
        params=params, opt_state=_optimizer(config).init(params), key=k_train,
        best_params=params, best_val=val0, best_epoch=jnp.int32(0), epoch=jnp.int32(0),
    )
    static = _Static(tuple(config.hidden_sizes), config.activation, float(config.learning_rate),
                     float(config.weight_decay), int(config.batch_size),
                     int(config.epochs_per_chunk))
    max_epochs, patience = jnp.int32(config.max_epochs), jnp.int32(config.patience)
    train_hist, val_hist = [], []
    n_chunks = math.ceil(config.max_epochs / config.epochs_per_chunk)
    for _ in range(n_chunks):
        state, tr, va = _train_chunk(state, xr_tr, xt_tr, xr_va, xt_va, w_ref, w_target,
                                     max_epochs, patience, static=static)
        tr, va = np.asarray(tr), np.asarray(va)
        keep = ~np.isnan(va)
        train_hist += [float(v) for v in tr[keep]]
        val_hist += [float(v) for v in va[keep]]
        epoch, best_epoch = int(state.epoch), int(state.best_epoch)
        if epoch >= config.max_epochs or epoch - best_epoch >= config.patience:
            break
    history = {
        "train_loss": train_hist,
        "val_loss": val_hist,
        "init_val_loss": [float(val0)],
        "best_val_loss": [float(state.best_val)],
        "best_epoch": [int(state.best_epoch)],
    }
    return RatioEstimator(
        method="mlp", config=config, params=state.best_params, features=normalizer,
        log_offset=prior_log_offset(n_r, n_t, config.balance_classes), history=history,
        n_ref=x_ref.shape[0], n_target=x_target.shape[0], dim=x_ref.shape[1],
        score_fn=_make_score(config),
    )
