"""Fitting the dynamics ensemble by (weighted) maximum likelihood with early stopping (method.md [M7]).

Minimises, for every member e independently (all at once with vmap),
    L_e(theta) = (1/B) sum_b w_b * NLL_e(y_b | x_b) + c * (sum max_logvar - sum min_logvar)
                 [ - <linear_coef_e, theta_e> ]                                   (optional)
with minibatch Adam. ``weights`` all ones (or None) is ordinary maximum likelihood (ERM);
weights w^alpha give paper Eq. 7 (Algorithm 2); the optional linear term turns the loss into
Algorithm 1's local surrogate (paper Eq. 5), whose z-term is linear in theta. With
``linear_in_loss=False`` that term (and its proximal part) enters only the early-stopping score,
not the loss (the authors' Algorithm 1, method.md [M10]); ``keep="last"`` returns the parameters
after the last epoch instead of the best-scoring ones (as the authors' code does).

The steps of :func:`fit`: split and validate the rows (``wme.models.fit_data``), initialise or warm
start the model, normalise the rows, train with ``wme.early_stopping.fit_with_early_stopping`` on the
objective of ``wme.models.objective`` (epochs fused into jitted ``lax.scan`` chunks, best parameters
per member, lowest weighted held-out NLL, tracked inside the scan, so the result is exactly "stop
after `patience` epochs without improvement"), then pick the elites.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wme.data.normalizer import Normalizer
from wme.early_stopping import EarlyStoppingResult, fit_with_early_stopping, minibatch_shape
from wme.models.config import EnsembleConfig
from wme.models.ensemble import EnsembleModel, init_ensemble, log_prob
from wme.models.fit_data import FitRows, check_weights, dataset_arrays, split_rows
from wme.models.objective import (  # noqa: F401 (_make_steps, make_optimizer: re-exported for tests, benchmarks)
    FitData,
    _make_steps,
    ensemble_loop,
    linear_term,
    make_optimizer,
)
from wme.precision import resolve_precision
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
    precision: str = "float32"
    """the hidden products' precision the fit ran with, resolved ("float32" or "bf16"; wme.precision)"""

    def to_dict(self) -> dict:
        return {
            "precision": self.precision,
            "epochs": self.epochs,
            "stopped_early": self.stopped_early,
            "best_holdout": self.best_holdout.tolist(),
            "best_epoch": self.best_epoch.tolist(),
            "elites": self.elites.tolist(),
            "seconds": self.seconds,
            "num_train": self.num_train,
            "num_holdout": self.num_holdout,
        }


def _architecture(c: EnsembleConfig):
    return (c.num_members, tuple(c.hidden_sizes), c.activation, c.learn_reward, c.state_independent_logvar)


def _resolve_config(config: Optional[EnsembleConfig], init: Optional[EnsembleModel]) -> EnsembleConfig:
    """``config``, else ``init``'s, else the default; refuses a config whose network differs from ``init``'s."""
    if config is None:
        config = init.config if init is not None else EnsembleConfig()
    if init is not None and _architecture(init.config) != _architecture(config):
        raise ValueError(
            "config describes a different network than the init model: "
            f"{_architecture(config)} vs {_architecture(init.config)}"
        )
    return config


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
    linear_in_loss: bool = True,
    keep: str = "best",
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
    linear_in_loss: False: the linear and proximal terms enter the early-stopping score only
      (score = weighted NLL - <linear_coef, theta> + (rho/2)||theta - theta_init||^2), the
      gradient steps are exactly those without them.
    keep: "best" (the parameters of the best held-out score, per member) or "last" (those after
      the last epoch run; the history's best_holdout / best_epoch still describe the best score).
      ``config.stopping="authors"`` always keeps the last (and picks the elites by the last epoch's score).
    Returns the fitted model (elites by best held-out loss) and a :class:`FitHistory`.
    """
    if keep not in ("best", "last"):
        raise ValueError(f"keep must be best or last, got {keep!r}")
    config = _resolve_config(config, init)
    max_epochs = config.max_epochs if max_epochs is None else int(max_epochs)
    k_split, k_init, k_train = jax.random.split(key, 3)
    rows = split_rows(k_split, data, config, weights, holdout, holdout_weights)
    model = _start_model(k_init, rows, config, init)
    arrays = _normalized(model, rows, linear_term(linear_coef, proximal, init))
    log_jac = float(np.sum(np.log(np.asarray(model.target_norm.std))))
    t0 = time.perf_counter()
    result = _train(k_train, model, arrays, max_epochs, log_jac, progress, desc, linear_in_loss)
    if keep == "last" or config.stopping == "authors":
        result.best_params = result.last_params
    return _finish(model, result, log_jac, time.perf_counter() - t0, arrays)


def _start_model(key, rows: FitRows, config: EnsembleConfig, init: Optional[EnsembleModel]) -> EnsembleModel:
    """``init`` with ``config`` (warm start: parameters and normalisers kept), else a fresh ensemble
    whose normalisers are fitted on the training rows (identity where normalisation is off)."""
    if init is not None:
        if init.obs_dim != rows.obs_dim or init.act_dim != rows.act_dim:
            raise ValueError(
                f"init model has dims (S={init.obs_dim}, A={init.act_dim}) but data has "
                f"(S={rows.obs_dim}, A={rows.act_dim})"
            )
        return init.replace(config=config)
    in_norm = Normalizer.fit(rows.x_tr) if config.normalize_inputs else Normalizer.identity(rows.x_tr.shape[1])
    tg_norm = Normalizer.fit(rows.y_tr) if config.normalize_targets else Normalizer.identity(rows.y_tr.shape[1])
    return init_ensemble(key, rows.obs_dim, rows.act_dim, config, in_norm, tg_norm)


def _normalized(model: EnsembleModel, rows: FitRows, linear) -> FitData:
    """The rows as device arrays in the model's normalised units."""
    return FitData(
        x_tr=jnp.asarray(model.input_norm.normalize(rows.x_tr)),
        y_tr=jnp.asarray(model.target_norm.normalize(rows.y_tr)),
        w_tr=jnp.asarray(rows.w_tr),
        x_ho=jnp.asarray(model.input_norm.normalize(rows.x_ho)),
        y_ho=jnp.asarray(model.target_norm.normalize(rows.y_ho)),
        w_ho=jnp.asarray(rows.w_ho),
        linear=linear,
    )


def _train(key, model: EnsembleModel, arrays: FitData, max_epochs: int, log_jac: float, progress: bool,
           desc: str, linear_in_loss: bool = True) -> EarlyStoppingResult:
    """Early-stopped training from ``model.params``; chunks of ``config.epochs_per_chunk`` epochs
    (None: about 4096 gradient steps), a tqdm bar when ``progress``, a fault point per chunk."""
    config = model.config
    loop = ensemble_loop(config, model.obs_dim + model.act_dim, model.target_dim, arrays.linear is not None,
                         bool(linear_in_loss))
    _, steps_per_epoch = minibatch_shape(arrays.x_tr.shape[0], config.batch_size)
    chunk = config.epochs_per_chunk or int(max(1, min(max_epochs, 4096 // steps_per_epoch)))
    bar = tqdm(total=max_epochs, desc=desc, disable=not progress, leave=False)

    def on_chunk(_, train, holdout):
        fault_point("model_fit")
        bar.update(len(holdout))
        if len(holdout):
            bar.set_postfix(holdout=float(np.min(holdout[-1])) + log_jac)

    rule = {}
    if config.stopping == "authors":  # best starts at +inf; the first patience + 1 epochs never count
        rule = dict(init_score=jnp.full((config.num_members,), jnp.inf, jnp.float32), grace=config.patience + 1)
    elif config.stopping != "best":
        raise ValueError(f"EnsembleConfig.stopping must be best or authors, got {config.stopping!r}")
    try:
        return fit_with_early_stopping(loop, model.params, key, arrays, max_epochs=max_epochs,
                                       patience=config.patience, epochs_per_chunk=chunk, on_chunk=on_chunk, **rule)
    finally:
        bar.close()


def _finish(model: EnsembleModel, result: EarlyStoppingResult, log_jac: float, seconds: float,
            arrays: FitData) -> tuple[EnsembleModel, FitHistory]:
    """The fitted model (best parameters, the num_elites members of lowest held-out loss as elites: the best
    loss, or with ``stopping="authors"`` the last epoch's) and its history in original units (+ log_jac, the
    target normaliser's log-Jacobian)."""
    best_loss = np.asarray(result.best_score) + log_jac
    select = best_loss
    if model.config.stopping == "authors" and result.epochs > 0:
        select = np.asarray(result.score[-1]) + log_jac
    order = np.argsort(select)
    elites = np.sort(order[: model.config.num_elites]).astype(np.int32)
    fitted = model.replace(params=result.best_params, elites=jnp.asarray(elites))
    history = FitHistory(
        train_loss=result.train_loss + log_jac,
        holdout_loss=result.score + log_jac,
        best_holdout=best_loss,
        best_epoch=np.asarray(result.best_epoch),
        epochs=result.epochs,
        stopped_early=result.stopped_early,
        elites=elites,
        seconds=seconds,
        num_train=int(arrays.x_tr.shape[0]),
        num_holdout=int(arrays.x_ho.shape[0]),
        precision=resolve_precision(model.config.precision),
    )
    return fitted, history


def evaluate_nll(model: EnsembleModel, data, weights=None) -> np.ndarray:
    """Weighted mean NLL per member on ``data`` in original units: (E,) = -(1/N) sum_n w_n ln P_e.

    With weights w^alpha this is the paper's empirical loss L_hat (Eq. 2 / Eq. 7).
    """
    obs, act, nxt, rew = dataset_arrays(data)
    w = check_weights(weights, obs.shape[0])
    lp = log_prob(model, jnp.asarray(obs), jnp.asarray(act), jnp.asarray(nxt), jnp.asarray(rew) if model.config.learn_reward else None)
    return np.asarray(-jnp.mean(jnp.asarray(w) * lp, axis=-1))
