"""MLP classifier density ratio (method.md [M8]; the authors' ratio model, experiments.md [E0]).

logit(x) = MLP(x_norm), hidden ``config.hidden_sizes`` with ``config.activation``, linear
scalar output. (The authors' network ends in a softplus r(x) > 0 and trains
mean log(1+r) over ref + mean [log(1+r) - log r] over target; with logit = log r this is
exactly the balanced logistic loss used here, so the two parametrise the same model.)

Training: balanced minibatches (batch_size // 2 ref rows and batch_size // 2 target rows
per step, each class reshuffled every epoch; the smaller class cycles through extra
permutations), Adam with PyTorch-style weight decay (L2 added to the gradient), early
stopping on a held-out split (``holdout_fraction`` of each class) with patience
``patience`` epochs; the parameters with the best held-out loss are returned. The loop is
``wme.early_stopping.fit_with_early_stopping``: an epoch is a ``lax.scan`` over minibatches,
``epochs_per_chunk`` epochs are one jitted ``lax.scan`` with the patience rule applied inside it
per epoch, so the result does not depend on the chunk size.
"""

from __future__ import annotations

import math
from functools import lru_cache, partial
from typing import NamedTuple, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wme.early_stopping import TrainingLoop, adam_l2, fit_with_early_stopping, holdout_split
from wme.precision import dense, hidden_precisions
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
    """x (B, D) normalised -> logit (B,). ``precision`` "bf16": the hidden-to-hidden products in
    bfloat16 with float32 accumulation (``wme.precision``; first and output layers float32)."""

    hidden_sizes: tuple[int, ...]
    activation: str = "tanh"
    precision: str = "float32"

    @nn.compact
    def __call__(self, x):
        act = _ACTIVATIONS[self.activation]
        h = x
        precs = hidden_precisions(len(self.hidden_sizes), self.precision)
        for i, (width, prec) in enumerate(zip(self.hidden_sizes, precs)):
            h = act(dense(width, prec, name=f"hidden_{i}")(h))
        return nn.Dense(1, name="out")(h)[..., 0]


def _module(config: RatioConfig) -> MLPClassifier:
    if config.activation not in _ACTIVATIONS:
        raise ValueError(
            f"unknown activation {config.activation!r}; choose one of {sorted(_ACTIVATIONS)}"
        )
    return MLPClassifier(hidden_sizes=tuple(config.hidden_sizes), activation=config.activation,
                         precision=config.precision)


def _epoch_indices(key: PRNGKey, n: int, total: int) -> Array:
    """``total`` indices into range(n): concatenated independent permutations, truncated."""
    reps = math.ceil(total / n)
    keys = jax.random.split(key, reps)
    perms = jax.vmap(lambda k: jax.random.permutation(k, n))(keys)
    return perms.reshape(-1)[:total]


class _Data(NamedTuple):
    """Normalised training rows xr (n_r, D), xt (n_t, D), held-out rows xr_val, xt_val, and the
    class weights w_ref, w_target of ``classifier_loss`` (float32 scalars)."""

    xr: Array
    xt: Array
    xr_val: Array
    xt_val: Array
    w_ref: Array
    w_target: Array


@lru_cache(maxsize=32)
def _training_loop(hidden_sizes: tuple[int, ...], activation: str, precision: str, learning_rate: float,
                   weight_decay: float, batch_size: int) -> TrainingLoop:
    """The early-stopping loop of the classifier on :class:`_Data` (cached on what changes the program).

    Each epoch: steps = ceil(max(n_r, n_t) / half) balanced minibatches of half = batch_size // 2
    rows of each class (key split in three: next key, ref order, target order); the held-out score
    is the class-weighted ``classifier_loss`` on the held-out rows.
    """
    module = MLPClassifier(hidden_sizes=hidden_sizes, activation=activation, precision=precision)
    half = batch_size // 2

    def bce(params, d: _Data, a, b):
        return classifier_loss(module.apply(params, a), module.apply(params, b), w_ref=d.w_ref, w_target=d.w_target)

    def loss(params, d: _Data, idx):
        ir, it = idx
        value = bce(params, d, d.xr[ir], d.xt[it])
        return value, value

    def score(params, d: _Data):
        return bce(params, d, d.xr_val, d.xt_val)

    def draw(key, d: _Data):
        n_r, n_t = d.xr.shape[0], d.xt.shape[0]
        steps = max(1, math.ceil(max(n_r, n_t) / half))
        key, k_r, k_t = jax.random.split(key, 3)
        ir = _epoch_indices(k_r, n_r, steps * half).reshape(steps, half)
        it = _epoch_indices(k_t, n_t, steps * half).reshape(steps, half)
        return key, (ir, it)

    return TrainingLoop(loss=loss, score=score, draw=draw, optimizer=adam_l2(learning_rate, weight_decay))


@partial(jax.jit, static_argnames=("hidden_sizes", "activation", "precision"))
def _apply(params, xn, *, hidden_sizes, activation, precision="float32"):
    return MLPClassifier(hidden_sizes=hidden_sizes, activation=activation, precision=precision).apply(params, xn)


def _make_score(config: RatioConfig):
    hs, act, prec = tuple(config.hidden_sizes), config.activation, config.precision

    def score(params, normalizer, x):
        """x (n, D) -> (n,) logit."""
        return _apply(params, normalizer.normalize(x), hidden_sizes=hs, activation=act, precision=prec)

    return score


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
    tr_r, va_r = holdout_split(k_split_r, x_ref.shape[0], config.holdout_fraction, min_train=1)
    tr_t, va_t = holdout_split(k_split_t, x_target.shape[0], config.holdout_fraction, min_train=1)
    xr = normalizer.normalize(jnp.asarray(x_ref))
    xt = normalizer.normalize(jnp.asarray(x_target))
    n_r, n_t = len(tr_r), len(tr_t)
    w_ref, w_target = class_weights(n_r, n_t, config.balance_classes)
    data = _Data(xr[tr_r], xt[tr_t], xr[va_r], xt[va_t], jnp.float32(w_ref), jnp.float32(w_target))
    loop = _training_loop(tuple(config.hidden_sizes), config.activation, config.precision,
                          float(config.learning_rate), float(config.weight_decay), int(config.batch_size))
    res = fit_with_early_stopping(loop, params, k_train, data, max_epochs=config.max_epochs,
                                  patience=config.patience, epochs_per_chunk=config.epochs_per_chunk)
    keep = ~np.isnan(res.score)  # (an epoch with a NaN held-out loss is left out of the history)
    history = {
        "train_loss": [float(v) for v in res.train_loss[keep]],
        "val_loss": [float(v) for v in res.score[keep]],
        "init_val_loss": [float(res.init_score)],
        "best_val_loss": [float(res.best_score)],
        "best_epoch": [int(res.best_epoch)],
    }
    return RatioEstimator(
        method="mlp", config=config, params=res.best_params, features=normalizer,
        log_offset=prior_log_offset(n_r, n_t, config.balance_classes), history=history,
        n_ref=x_ref.shape[0], n_target=x_target.shape[0], dim=x_ref.shape[1],
        score_fn=_make_score(config),
    )
