"""Minibatch training with early stopping on a held-out score: the one training loop behind every
network ``wme`` fits (the dynamics ensemble ``wme.models.fit``, the error model c_hat
``wme.models.error_model.fit_error_model``, the MLP density ratio ``wme.ratio.fit(method="mlp")``).

Epoch t = 1, 2, ... of :func:`fit_with_early_stopping` (theta the parameters, ``data`` a pytree of arrays):

    key, batches = draw(key, data)                          # leading axis of batches: steps per epoch
    for b in batches:                                       # lax.scan
        (J_b, r_b), g = value_and_grad(loss)(theta, data, b)   # J_b objective, r_b its record
        theta, opt_state = optimizer step on g               # optax
    v_t = score(theta, data)                                # held-out score, () or (E,): lower is better
    where improved(v_best, v_t):  (v_best, theta_best, t_best) <- (v_t, theta, t)
    stop once t - max(t_best, grace) >= patience (for every member), and never run more than max_epochs epochs.

theta_best starts at the initial parameters with v_best = their score, so the result is exactly "the
best held-out parameters, stopping after ``patience`` epochs without improvement". A score of shape
(E,) (one per ensemble member, the members stacked on the leading axis of every parameter leaf) is
tracked per member: each member keeps its own best parameters and best epoch, and the fit stops when
every member's patience has run out.

``grace`` (default 0) epochs at the start never count against the patience. With ``grace = patience + 1``
and ``init_score = +inf`` the rule is the authors' D4RL ensemble rule (numahha/wmopo,
``d4rl_experiments/model_env/model_dyna_nn_torch.py``): a counter of epochs in which no member's
hold-out loss improved on its best, reset by any member's improvement, incremented only from the
(0-based) epoch ``patience + 1`` on, and the fit stops when it reaches ``patience``: at least
2 patience + 1 epochs. (Stopping when t - max_e t_best,e >= patience is the same as stopping when
every member's own t - t_best,e is.)

``epochs_per_chunk`` epochs are one jitted ``lax.scan`` (epochs after the stop or the cap are skipped
by ``lax.cond``), so the result does not depend on the chunk size; the host only loops over chunks
and checks the stop flag between them. ``max_epochs`` and ``patience`` are traced (changing them does
not recompile); a :class:`TrainingLoop` is static, so build it once per architecture (e.g. under
``functools.lru_cache``) and repeated fits reuse one compilation.

Also here: the settings these fits share (:class:`EarlyStoppingConfig`), their random hold-out split
(:func:`holdout_split`) and minibatches (:func:`permutation_batches`), Adam with coupled L2 weight decay (:func:`adam_l2`, :func:`kernel_mask`), one
optimiser step (:func:`gradient_step`) and :func:`tree_select`. This module imports nothing from
``wme``: it sits below ``wme.models`` and ``wme.ratio``.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax


@dataclasses.dataclass(frozen=True)
class EarlyStoppingConfig:
    """Optimiser and early-stopping settings of a fit by :func:`fit_with_early_stopping`: the base of
    EnsembleConfig, ErrorModelConfig and RatioConfig, which override the defaults where theirs differ."""

    learning_rate: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 1e-4
    """L2 penalty weight_decay * theta added to the gradient before Adam (PyTorch-Adam style weight decay)."""
    batch_size: int = 512
    """Minibatch size (the whole training split when it is smaller)."""
    max_epochs: int = 1000
    """Upper bound on training epochs."""
    patience: int = 5
    """Stop after this many epochs without improvement of the held-out loss (best parameters kept)."""
    holdout_fraction: float = 0.1
    """Fraction of the rows held out for early stopping."""
    epochs_per_chunk: int = 10
    """Epochs fused in one jitted lax.scan call; early stopping is checked between calls."""


# ----------------------------------------------------------------------------------------------
# rows: the hold-out split and one epoch's minibatches
# ----------------------------------------------------------------------------------------------


def holdout_split(key, n: int, fraction: float, *, max_rows: Optional[int] = None,
                  min_train: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(train rows, hold-out rows): numpy index arrays of a random (``key``) permutation of range(n).

    The hold-out gets round(n * fraction) rows, capped at ``max_rows`` (None: no cap) and, when
    fraction > 0, at least 1 and at most n - min_train (fraction 0: no hold-out rows).
    """
    n_ho = int(round(n * fraction))
    if max_rows is not None:
        n_ho = min(max_rows, n_ho)
    if fraction > 0:
        n_ho = min(max(n_ho, 1), n - min_train)
    perm = np.asarray(jax.random.permutation(key, n))
    return perm[n_ho:], perm[:n_ho]


def minibatch_shape(n: int, batch_size: int) -> tuple[int, int]:
    """(batch, steps) of an epoch on n rows: batch = min(batch_size, n), steps = max(1, n // batch)."""
    batch = min(batch_size, n)
    return batch, max(1, n // batch)


def permutation_batches(key, n: int, batch_size: int):
    """One epoch's minibatches: (steps, batch) int32 row indices, a uniformly random permutation of
    range(n) cut into :func:`minibatch_shape` minibatches (the remaining n - steps * batch rows sit this
    epoch out). Works under vmap (one permutation per key).

    On the CPU backend the permutation is drawn by numpy on the host (``jax.pure_callback``, seeded by
    128 bits drawn from ``key``, so it is a deterministic function of ``key``): XLA's CPU sort, which
    ``jax.random.permutation`` uses, took 309 ms for 7 permutations of 95,000 rows against 7.5 ms here,
    about a tenth of an epoch of ensemble training in bf16. Other backends use ``jax.random.permutation``.
    """
    batch, steps = minibatch_shape(n, batch_size)
    if jax.default_backend() != "cpu":
        return jax.random.permutation(key, n)[: steps * batch].reshape(steps, batch)
    seed = jax.random.bits(key, (4,), jnp.uint32)
    out = jax.ShapeDtypeStruct(seed.shape[:-1] + (steps, batch), jnp.int32)
    return jax.pure_callback(partial(_host_permutations, n=n, steps=steps, batch=batch), out, seed,
                             vmap_method="expand_dims")


def _host_permutations(seed, *, n: int, steps: int, batch: int) -> np.ndarray:
    """seed (..., 4) uint32 -> (..., steps, batch) int32: for each seed, numpy's permutation of range(n)
    (PCG64 seeded by the seed's four words), first steps * batch entries."""
    seed = np.asarray(seed)
    lead = seed.shape[:-1]
    flat = seed.reshape(-1, 4)
    out = np.empty((flat.shape[0], steps * batch), np.int32)
    for i, words in enumerate(flat):
        rng = np.random.Generator(np.random.PCG64([int(w) for w in words]))
        out[i] = rng.permutation(n)[: steps * batch]
    return out.reshape(*lead, steps, batch)


# ----------------------------------------------------------------------------------------------
# optimiser pieces
# ----------------------------------------------------------------------------------------------


def kernel_mask(params):
    """A pytree of bools like ``params``: True on the dense kernels (leaves named "kernel")."""
    return jax.tree_util.tree_map_with_path(lambda path, _: getattr(path[-1], "key", None) == "kernel", params)


def adam_l2(learning_rate: float, weight_decay: float, mask=None) -> optax.GradientTransformation:
    """Adam on g + weight_decay * theta (PyTorch-Adam style, coupled L2 weight decay).

    mask: which leaves are decayed, as for ``optax.masked`` (a pytree of bools, or a callable
    params -> such a pytree, e.g. :func:`kernel_mask`); None decays every parameter.
    """
    return optax.chain(optax.add_decayed_weights(weight_decay, mask=mask), optax.adam(learning_rate))


def gradient_step(loss: Callable, optimizer: optax.GradientTransformation, params, opt_state, *args):
    """One optimiser step on ``loss(params, *args) -> (objective, record)``.

    Returns (params + updates, new opt_state, record), ``updates`` being ``optimizer``'s transform
    of grad_params objective (the record is not differentiated).
    """
    (_, record), grads = jax.value_and_grad(loss, has_aux=True)(params, *args)
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, record


def tree_select(cond, on_true, on_false):
    """Leafwise ``where(cond, a, b)`` of two pytrees of one structure.

    cond: bool of shape () or (E,); it is broadcast along the LEADING axes of every leaf (so (E,)
    picks per member when the members are stacked on axis 0).
    """

    def pick(a, b):
        c = jnp.reshape(cond, jnp.shape(cond) + (1,) * (jnp.ndim(a) - jnp.ndim(cond)))
        return jnp.where(c, a, b)

    return jax.tree_util.tree_map(pick, on_true, on_false)


# ----------------------------------------------------------------------------------------------
# the loop
# ----------------------------------------------------------------------------------------------


def strictly_lower(best, new):
    """The default improvement rule: ``new < best`` (elementwise)."""
    return new < best


class TrainingLoop(NamedTuple):
    """What an early-stopped fit trains: static (hashable; its functions compare by identity).

    loss(params, data, batch) -> (objective (), record): the minibatch objective and the value
      reported as the training loss of that step (same shape as the score: () or (E,)).
    score(params, data) -> () or (E,): the held-out criterion, lower is better.
    draw(key, data) -> (key, batches): the next key and one epoch's minibatches, a pytree whose
      leaves have a leading axis of steps per epoch (each slice is the ``batch`` of one step).
    optimizer: the optax transformation applied to grad_params objective.
    improved(best, new) -> bool of the score's shape: does ``new`` beat ``best`` (default ``new < best``)?
    """

    loss: Callable
    score: Callable
    draw: Callable
    optimizer: optax.GradientTransformation
    improved: Callable = strictly_lower


class StoppingState(NamedTuple):
    """The carry of the epoch scan. best_score, best_epoch: the score's shape (best_epoch 0 = the
    initial parameters); epoch: () int32, epochs run; stopped: () bool, patience has run out."""

    params: Any
    opt_state: Any
    key: jax.Array
    best_params: Any
    best_score: jax.Array
    best_epoch: jax.Array
    epoch: jax.Array
    stopped: jax.Array


@dataclasses.dataclass
class EarlyStoppingResult:
    """What :func:`fit_with_early_stopping` returns.

    best_params: the parameters with the best held-out score (per member); best_score, best_epoch:
    jax arrays of the score's shape; init_score: the score of the initial parameters; epochs: epochs
    run; stopped_early: patience ran out before max_epochs; train_loss, score: numpy (epochs,) +
    score shape, the per-epoch mean training record and the held-out score after each epoch;
    last_params: the parameters after the last epoch run (the initial ones when none ran).
    """

    best_params: Any
    best_score: jax.Array
    best_epoch: jax.Array
    init_score: jax.Array
    epochs: int
    stopped_early: bool
    train_loss: np.ndarray
    score: np.ndarray
    last_params: Any = None


def _epoch(loop: TrainingLoop, patience, state: StoppingState, data, grace=0):
    """One epoch: the SGD scan over ``loop.draw``'s minibatches, then the held-out bookkeeping."""
    key, batches = loop.draw(state.key, data)

    def sgd(carry, batch):
        params, opt_state, record = gradient_step(loop.loss, loop.optimizer, *carry, data, batch)
        return (params, opt_state), record

    (params, opt_state), records = jax.lax.scan(sgd, (state.params, state.opt_state), batches)
    score = loop.score(params, data)
    improved = loop.improved(state.best_score, score)
    epoch = state.epoch + 1
    best_epoch = jnp.where(improved, epoch, state.best_epoch)
    new = StoppingState(
        params=params,
        opt_state=opt_state,
        key=key,
        best_params=tree_select(improved, params, state.best_params),
        best_score=jnp.where(improved, score, state.best_score),
        best_epoch=best_epoch,
        epoch=epoch,
        stopped=jnp.all(epoch - jnp.maximum(best_epoch, grace) >= patience),
    )
    return new, (jnp.mean(records, axis=0), score)


@partial(jax.jit, static_argnames=("loop", "length"))
def run_chunk(state: StoppingState, data, max_epochs, patience, grace=0, *, loop: TrainingLoop, length: int):
    """``length`` epochs in one ``lax.scan``; an epoch runs only while not stopped and epoch < max_epochs.

    max_epochs, patience, grace: int32 scalars. Returns (state, (train (length, ...), score (length, ...),
    active (length,) bool)); skipped epochs leave the state unchanged and report NaN.
    """

    def body(s: StoppingState, _):
        def run(s):
            s, (train, score) = _epoch(loop, patience, s, data, grace)
            return s, (train, score, jnp.array(True))

        def skip(s):
            nan = jnp.full_like(s.best_score, jnp.nan)
            return s, (nan, nan, jnp.array(False))

        return jax.lax.cond(~s.stopped & (s.epoch < max_epochs), run, skip, s)

    return jax.lax.scan(body, state, None, length=length)


def fit_with_early_stopping(
    loop: TrainingLoop,
    params,
    key,
    data,
    *,
    max_epochs: int,
    patience: int,
    epochs_per_chunk: int,
    init_score=None,
    grace: int = 0,
    on_chunk: Optional[Callable[[int, np.ndarray, np.ndarray], None]] = None,
) -> EarlyStoppingResult:
    """Train ``params`` by ``loop`` from a fresh ``loop.optimizer`` state (see the module docstring).

    key: PRNG key of the minibatch order (``loop.draw`` splits it once per epoch).
    data: pytree of (device) arrays handed to ``loop``'s functions (traced, not baked in).
    init_score: the held-out score of ``params`` (the value to beat); default ``loop.score(params,
      data)``, called outside jit (+inf: the first epoch always improves).
    grace: epochs at the start that never count against the patience (module docstring).
    on_chunk(epochs so far, train (k, ...), score (k, ...)): host callback after each chunk with its
      k active epochs (progress bars, fault injection).
    """
    if init_score is None:
        init_score = loop.score(params, data)
    state = StoppingState(
        params=params,
        opt_state=loop.optimizer.init(params),
        key=key,
        best_params=params,
        best_score=init_score,
        best_epoch=jnp.zeros(jnp.shape(init_score), jnp.int32),
        epoch=jnp.array(0, jnp.int32),
        stopped=jnp.array(False),
    )
    caps = (jnp.int32(max_epochs), jnp.int32(patience), jnp.int32(grace))
    train, scores = [], []
    epochs = 0
    while epochs < max_epochs and not bool(state.stopped):
        state, (tr, sc, active) = run_chunk(state, data, *caps, loop=loop, length=int(epochs_per_chunk))
        k = int(np.asarray(active).sum())
        train.append(np.asarray(tr)[:k])
        scores.append(np.asarray(sc)[:k])
        epochs += k
        if on_chunk is not None:
            on_chunk(epochs, train[-1], scores[-1])
    empty = np.zeros((0,) + tuple(jnp.shape(init_score)), np.float32)
    return EarlyStoppingResult(
        best_params=state.best_params,
        best_score=state.best_score,
        best_epoch=state.best_epoch,
        init_score=init_score,
        epochs=epochs,
        stopped_early=bool(state.stopped),
        train_loss=np.concatenate(train, 0) if train else empty,
        score=np.concatenate(scores, 0) if scores else empty,
        last_params=state.params,
    )


__all__ = [
    "EarlyStoppingConfig", "EarlyStoppingResult", "StoppingState", "TrainingLoop", "adam_l2",
    "fit_with_early_stopping", "gradient_step", "holdout_split", "kernel_mask", "minibatch_shape",
    "permutation_batches", "run_chunk", "strictly_lower", "tree_select",
]
