"""Fitting the dynamics ensemble by (weighted) maximum likelihood with early stopping (method.md [M7]).

Minimises, for every member e independently (all at once with vmap),
    L_e(theta) = (1/B) sum_b w_b * NLL_e(y_b | x_b) + c * (sum max_logvar - sum min_logvar)
                 [ - <linear_coef_e, theta_e> ]                                   (optional)
with minibatch Adam. ``weights`` all ones (or None) is ordinary maximum likelihood (ERM);
weights w^alpha give paper Eq. 7 (Algorithm 2); the optional linear term turns the loss into
Algorithm 1's local surrogate (paper Eq. 5), whose z-term is linear in theta.

Epochs are fused into one jitted ``lax.scan`` per chunk; the host only checks early stopping
between chunks. Best parameters per member (lowest weighted held-out NLL) are tracked inside
the scan, so the result is exactly "stop after `patience` epochs without improvement".
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from wme.data.normalizer import Normalizer
from wme.models.config import EnsembleConfig
from wme.models.ensemble import EnsembleModel, _member_forward, init_ensemble, make_network
from wme.models.losses import gaussian_nll, logvar_bound_penalty
from wme.rundir import fault_point


@dataclasses.dataclass
class FitHistory:
    """Per-epoch losses (original units, i.e. including the target-normaliser Jacobian).

    train_loss, holdout_loss: (epochs, E) weighted mean NLL; best_holdout: (E,);
    stopped_early: whether patience ran out before max_epochs.
    """

    train_loss: np.ndarray
    holdout_loss: np.ndarray
    best_holdout: np.ndarray
    best_epoch: np.ndarray
    epochs: int
    stopped_early: bool
    elites: np.ndarray
    seconds: float
    num_train: int
    num_holdout: int

    def to_dict(self) -> dict:
        return {
            "epochs": self.epochs,
            "stopped_early": self.stopped_early,
            "best_holdout": self.best_holdout.tolist(),
            "best_epoch": self.best_epoch.tolist(),
            "elites": self.elites.tolist(),
            "seconds": self.seconds,
            "num_train": self.num_train,
            "num_holdout": self.num_holdout,
        }


def _as_arrays(data):
    """(obs, actions, next_obs, rewards) float32 numpy arrays from a Dataset-like object."""
    try:
        obs = np.asarray(data.observations, np.float32)
        act = np.asarray(data.actions, np.float32)
        nxt = np.asarray(data.next_observations, np.float32)
        rew = np.asarray(data.rewards, np.float32).reshape(-1)
    except AttributeError as e:
        raise TypeError(
            "fit expects a wme.data.Dataset (or an object with observations, actions, "
            f"next_observations and rewards arrays): {e}"
        ) from None
    n = obs.shape[0]
    for name, arr in (("actions", act), ("next_observations", nxt), ("rewards", rew)):
        if arr.shape[0] != n:
            raise ValueError(f"{name} has {arr.shape[0]} rows but observations has {n}")
    return obs, act, nxt, rew


def _targets(config: EnsembleConfig, obs, nxt, rew):
    delta = nxt - obs
    return np.concatenate([rew[:, None], delta], axis=1) if config.learn_reward else delta


def _check_weights(weights, n, name="weights"):
    """(N,) float32 per-row weights: None -> ones; refuses wrong shapes or row counts, non-finite or
    negative entries, and weights that are all zero (the weighted loss would be identically 0)."""
    if weights is None:
        return np.ones((n,), np.float32)
    w = np.asarray(weights, np.float32)
    if w.ndim == 2 and w.shape[1] == 1:
        w = w[:, 0]
    if w.ndim != 1:
        raise ValueError(f"{name} must have shape (N,) (one weight per row), got shape {w.shape}")
    if w.shape[0] != n:
        raise ValueError(f"{name} has {w.shape[0]} rows but the dataset has {n}")
    if not np.all(np.isfinite(w)):
        bad = np.nonzero(~np.isfinite(w))[0]
        raise ValueError(f"{name} contain {bad.size} non-finite values (first at row {bad[0]})")
    if np.any(w < 0):
        raise ValueError(f"{name} must be non-negative (min {w.min():.3g} at row {int(np.argmin(w))})")
    if not np.any(w > 0):
        raise ValueError(f"{name} are all zero: the weighted loss would be identically 0 (nothing to fit)")
    return w


def _architecture(c: EnsembleConfig):
    return (c.num_members, tuple(c.hidden_sizes), c.activation, c.learn_reward, c.state_independent_logvar)


def _kernel_mask(params):
    return jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", None) == "kernel", params
    )


def make_optimizer(config: EnsembleConfig, params) -> optax.GradientTransformation:
    """Adam with PyTorch-style (coupled) L2 weight decay on the dense kernels."""
    return optax.chain(
        optax.add_decayed_weights(config.weight_decay, mask=_kernel_mask(params)),
        optax.adam(config.learning_rate),
    )


def fit(
    key,
    data,
    config: Optional[EnsembleConfig] = None,
    *,
    weights=None,
    holdout=None,
    holdout_weights=None,
    init: Optional[EnsembleModel] = None,
    linear_coef=None,
    proximal: float = 0.0,
    max_epochs: Optional[int] = None,
    progress: bool = False,
    desc: str = "model fit",
) -> tuple[EnsembleModel, FitHistory]:
    """Fit the ensemble on ``data`` (a Dataset) with per-sample ``weights`` (N,) (None = ERM).

    holdout: an optional separate Dataset for early stopping (with ``holdout_weights``); by
      default a random ``config.holdout_fraction`` of the rows (capped at max_holdout) is held
      out and the weights travel with their rows.
    init: warm start from this model (its parameters AND its normalisers are kept, so a
      weighted re-fit starts exactly at the ERM solution, as in the authors' code).
    linear_coef: optional pytree like ``model.params`` (stacked over members): the loss gets
      ``- <linear_coef_e, theta_e>`` (Algorithm 1's surrogate, method.md [M10]).
    proximal: rho >= 0; with ``linear_coef`` the loss also gets (rho/2) ||theta_e - theta_init,e||^2
      (a trust region around the warm start that leaves the gradient there unchanged; it keeps
      the linear surrogate bounded below). Requires ``init``.
    Returns the fitted model (best held-out parameters per member, elites by held-out loss)
    and a :class:`FitHistory`.
    """
    if config is None:
        config = init.config if init is not None else EnsembleConfig()
    if init is not None and _architecture(init.config) != _architecture(config):
        raise ValueError(
            "config describes a different network than the init model: "
            f"{_architecture(config)} vs {_architecture(init.config)}"
        )
    max_epochs = config.max_epochs if max_epochs is None else int(max_epochs)
    obs, act, nxt, rew = _as_arrays(data)
    n = obs.shape[0]
    if n < 2:
        raise ValueError(f"need at least 2 transitions to fit a model, got {n}")
    w = _check_weights(weights, n)
    for name, arr in (("observations", obs), ("actions", act), ("next_observations", nxt), ("rewards", rew)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contain non-finite values; clean the dataset first")
    k_split, k_init, k_train = jax.random.split(key, 3)

    x_all = np.concatenate([obs, act], axis=1)
    y_all = _targets(config, obs, nxt, rew)
    if holdout is not None:
        h_obs, h_act, h_nxt, h_rew = _as_arrays(holdout)
        x_tr, y_tr, w_tr = x_all, y_all, w
        x_ho = np.concatenate([h_obs, h_act], axis=1)
        y_ho = _targets(config, h_obs, h_nxt, h_rew)
        w_ho = _check_weights(holdout_weights, x_ho.shape[0], "holdout_weights")
    else:
        n_ho = min(config.max_holdout, int(round(n * config.holdout_fraction)))
        if config.holdout_fraction > 0:
            n_ho = max(n_ho, 1)
        perm = np.asarray(jax.random.permutation(k_split, n))
        ho, tr = perm[:n_ho], perm[n_ho:]
        x_tr, y_tr, w_tr = x_all[tr], y_all[tr], w[tr]
        if n_ho > 0:
            x_ho, y_ho, w_ho = x_all[ho], y_all[ho], w[ho]
            if weights is not None and not np.any(w_tr > 0):
                raise ValueError(f"weights are zero on all {tr.size} training rows (the other {n_ho} rows "
                                 f"are held out); the weighted loss would be identically 0")
            if weights is not None and not np.any(w_ho > 0):
                raise ValueError(f"weights are zero on all {n_ho} held-out rows (holdout_fraction="
                                 f"{config.holdout_fraction}): early stopping would see a constant loss; pass "
                                 f"holdout= or config.holdout_fraction=0")
        else:  # no hold-out: select on the training rows
            x_ho, y_ho, w_ho = x_tr, y_tr, w_tr

    if init is not None:
        if init.obs_dim != obs.shape[1] or init.act_dim != act.shape[1]:
            raise ValueError(
                f"init model has dims (S={init.obs_dim}, A={init.act_dim}) but data has "
                f"(S={obs.shape[1]}, A={act.shape[1]})"
            )
        model = init.replace(config=config)
    else:
        in_norm = Normalizer.fit(x_tr) if config.normalize_inputs else Normalizer.identity(x_tr.shape[1])
        tg_norm = Normalizer.fit(y_tr) if config.normalize_targets else Normalizer.identity(y_tr.shape[1])
        model = init_ensemble(k_init, obs.shape[1], act.shape[1], config, in_norm, tg_norm)

    if proximal:
        if init is None or linear_coef is None:
            raise ValueError("proximal needs init (the centre) and linear_coef")
        # (rho/2)||theta - theta0||^2 = (rho/2)||theta||^2 - rho <theta0, theta> + const
        linear_coef = jax.tree_util.tree_map(lambda c, p0: c + proximal * p0, linear_coef, init.params)
    lin_arg = None if linear_coef is None else (linear_coef, jnp.float32(proximal))

    xs_tr = jnp.asarray(model.input_norm.normalize(x_tr))
    ys_tr = jnp.asarray(model.target_norm.normalize(y_tr))
    xs_ho = jnp.asarray(model.input_norm.normalize(x_ho))
    ys_ho = jnp.asarray(model.target_norm.normalize(y_ho))
    w_tr_j, w_ho_j = jnp.asarray(w_tr), jnp.asarray(w_ho)
    log_jac = float(np.sum(np.log(np.asarray(model.target_norm.std))))

    in_dim, has_linear = model.obs_dim + model.act_dim, linear_coef is not None
    _, eval_fn, opt = _steps_for(config, in_dim, model.target_dim, has_linear)
    n_tr = xs_tr.shape[0]
    batch = min(config.batch_size, n_tr)
    steps_per_epoch = max(1, n_tr // batch)
    chunk = config.epochs_per_chunk or int(max(1, min(max_epochs, 4096 // steps_per_epoch)))

    params = model.params
    opt_state = opt.init(params)
    init_ho = eval_fn(params, xs_ho, ys_ho, w_ho_j, lin_arg)
    carry = dict(
        params=params,
        opt_state=opt_state,
        best_params=params,
        best_loss=init_ho,
        best_epoch=jnp.zeros((config.num_members,), jnp.int32),
        since=jnp.zeros((config.num_members,), jnp.int32),
        done=jnp.array(False),
        epoch=jnp.array(0, jnp.int32),
        key=k_train,
    )
    t0 = time.perf_counter()
    tr_hist, ho_hist = [], []
    epochs_done = 0
    bar = tqdm(total=max_epochs, desc=desc, disable=not progress, leave=False)
    while epochs_done < max_epochs and not bool(carry["done"]):
        length = min(chunk, max_epochs - epochs_done)
        run_chunk = _chunk_runner(config, in_dim, model.target_dim, has_linear, n_tr, batch, steps_per_epoch, length)
        carry, (tr_l, ho_l, active) = run_chunk(carry, (xs_tr, ys_tr, w_tr_j, xs_ho, ys_ho, w_ho_j, lin_arg))
        fault_point("model_fit")
        active = np.asarray(active)
        k = int(active.sum())
        tr_hist.append(np.asarray(tr_l)[:k])
        ho_hist.append(np.asarray(ho_l)[:k])
        epochs_done += k
        bar.update(k)
        if k:
            bar.set_postfix(holdout=float(np.min(ho_hist[-1][-1])) + log_jac)
        if k < length:
            break
    bar.close()
    seconds = time.perf_counter() - t0
    best_loss = np.asarray(carry["best_loss"]) + log_jac
    order = np.argsort(best_loss)
    elites = np.sort(order[: config.num_elites]).astype(np.int32)
    fitted = model.replace(params=carry["best_params"], elites=jnp.asarray(elites))
    e = config.num_members
    history = FitHistory(
        train_loss=(np.concatenate(tr_hist, 0) if tr_hist else np.zeros((0, e))) + log_jac,
        holdout_loss=(np.concatenate(ho_hist, 0) if ho_hist else np.zeros((0, e))) + log_jac,
        best_holdout=best_loss,
        best_epoch=np.asarray(carry["best_epoch"]),
        epochs=epochs_done,
        stopped_early=bool(carry["done"]),
        elites=elites,
        seconds=seconds,
        num_train=int(n_tr),
        num_holdout=int(xs_ho.shape[0]),
    )
    return fitted, history


def _linear(c, p):
    """<c, p> summed over all leaves of two pytrees of the same structure."""
    return sum(jnp.vdot(ci, pi) for ci, pi in zip(jax.tree_util.tree_leaves(c), jax.tree_util.tree_leaves(p)))


def _make_steps(model: EnsembleModel, config: EnsembleConfig, linear_coef):
    """(train_step, eval_fn, optimizer) for this model's architecture; see :func:`_steps_for`."""
    return _steps_for(config, model.obs_dim + model.act_dim, model.target_dim, linear_coef is not None)


@functools.lru_cache(maxsize=32)
def _steps_for(config: EnsembleConfig, in_dim: int, target_dim: int, has_linear: bool):
    """Pure step functions, cached on the static configuration so repeated fits (the EM and
    policy-evaluation loops re-fit the same architecture many times) reuse compilations.

    train_step(params, opt_state, x (E,B,I), y (E,B,D), w (E,B), c) and
    eval_fn(params, x (N,I), y (N,D), w (N,), c) take the linear coefficient c (a pytree like
    params, or None) as an argument."""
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

    def total_loss(params, x, y, w, c):
        losses, nlls = jax.vmap(member_loss, in_axes=(0, 0, 0, 0, c_axis))(params, x, y, w, c)
        return jnp.sum(losses), nlls

    template = jax.eval_shape(lambda k: net.init(k, jnp.zeros((1, in_dim)))["params"], jax.random.PRNGKey(0))
    opt = make_optimizer(config, template)

    def train_step(params, opt_state, x, y, w, c=None):
        (_, nlls), grads = jax.value_and_grad(total_loss, has_aux=True)(params, x, y, w, c)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, nlls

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

    return train_step, jax.jit(eval_fn), opt


@functools.lru_cache(maxsize=32)
def _chunk_runner(config: EnsembleConfig, in_dim: int, target_dim: int, has_linear: bool,
                  n_tr: int, batch: int, steps_per_epoch: int, length: int):
    """A jitted ``run(carry, data) -> (carry, (train_loss, holdout_loss, active))`` of ``length``
    epochs; cached on everything static so repeated fits of one architecture compile once."""
    train_step, eval_fn, _ = _steps_for(config, in_dim, target_dim, has_linear)
    e = config.num_members

    def epoch(carry, data):
        xs_tr, ys_tr, w_tr, xs_ho, ys_ho, w_ho, c = data
        key, k_perm = jax.random.split(carry["key"])
        perms = jax.vmap(lambda k: jax.random.permutation(k, n_tr))(jax.random.split(k_perm, e))
        idx = perms[:, : steps_per_epoch * batch].reshape(e, steps_per_epoch, batch).transpose(1, 0, 2)

        def sgd(state, ib):  # ib (E, B)
            params, opt_state = state
            params, opt_state, nll = train_step(params, opt_state, xs_tr[ib], ys_tr[ib], w_tr[ib], c)
            return (params, opt_state), nll

        (params, opt_state), nlls = jax.lax.scan(sgd, (carry["params"], carry["opt_state"]), idx)
        ho = eval_fn(params, xs_ho, ys_ho, w_ho, c)
        best = carry["best_loss"]
        improved = (best - ho) > config.min_rel_improvement * jnp.abs(best)
        best_params = jax.tree_util.tree_map(
            lambda new, old: jnp.where(improved.reshape((e,) + (1,) * (new.ndim - 1)), new, old),
            params,
            carry["best_params"],
        )
        ep = carry["epoch"] + 1
        since = jnp.where(improved, 0, carry["since"] + 1)
        new = dict(
            params=params,
            opt_state=opt_state,
            best_params=best_params,
            best_loss=jnp.where(improved, ho, best),
            best_epoch=jnp.where(improved, ep, carry["best_epoch"]),
            since=since,
            done=jnp.all(since >= config.patience),
            epoch=ep,
            key=key,
        )
        return new, (jnp.mean(nlls, axis=0), ho)

    def body(carry, data):
        def run(c):
            c2, out = epoch(c, data)
            return c2, (out[0], out[1], jnp.array(True))

        def skip(c):
            z = jnp.zeros((e,), jnp.float32)
            return c, (z, z, jnp.array(False))

        return jax.lax.cond(carry["done"], skip, run, carry)

    @jax.jit
    def run_chunk(carry, data):
        return jax.lax.scan(lambda c, _: body(c, data), carry, None, length=length)

    return run_chunk


def evaluate_nll(model: EnsembleModel, data, weights=None) -> np.ndarray:
    """Weighted mean NLL per member on ``data`` in original units: (E,) = -(1/N) sum_n w_n ln P_e.

    With weights w^alpha this is the paper's empirical loss L_hat (Eq. 2 / Eq. 7).
    """
    from wme.models.ensemble import log_prob

    obs, act, nxt, rew = _as_arrays(data)
    w = _check_weights(weights, obs.shape[0])
    lp = log_prob(model, jnp.asarray(obs), jnp.asarray(act), jnp.asarray(nxt), jnp.asarray(rew) if model.config.learn_reward else None)
    return np.asarray(-jnp.mean(jnp.asarray(w) * lp, axis=-1))
