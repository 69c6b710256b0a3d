"""The model-error estimate of Algorithm 3 (method.md [M12]; paper Sec. 5.2): c_hat, h_hat_min, b_hat.

Quantities (N offline rows, theta a fitted ensemble, w^alpha stabilised weights of mean 1):

- per-sample NLL   nll_n = -ln P_theta(s'_n, r_n | s_n, a_n), taken as the MEAN OVER ELITE MEMBERS
  of the per-member log-density (``wme.models.elite_mean_log_prob``; the same convention as the
  weighted loss of ``wme.algorithms.evaluation``). With a learned reward the density is the joint
  one of (r, s') (method.md [M1]-[M3]: the reward is learned jointly, as in MOPO).
- h_hat_min        = min_n nll_n                                                    (method.md [M12])
- L_hat(theta; pi) = (1/N) sum_n w^alpha_n nll_n                                    (paper Eq. 2 / 7)
- b_hat            = B' / (2 sqrt(L_hat - h_hat_min))                               (method.md [M12])
- c_hat(s, a)      : an L2 regression of nll on (s, a) by a small MLP (:func:`fit_error_model`).
  ``target="log"`` (default; the authors' D4RL code, experiments.md [E0]) regresses
  log(nll - h_hat_min + log_eps) and predicts c_hat = h_hat_min + exp(f(s, a)) - log_eps, so the
  penalty c_hat - h_hat_min stays above -log_eps (~0); ``target="nll"`` regresses nll itself
  (c_hat = f(s, a)).

Training is minibatch Adam with early stopping on a held-out split by
``wme.early_stopping.fit_with_early_stopping`` (the loop of ``wme.models.fit``): epochs are fused
into one jitted ``lax.scan`` per chunk and the best held-out parameters are tracked inside the scan.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Literal, Optional

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from wme.data.normalizer import Normalizer
from wme.early_stopping import (
    EarlyStoppingConfig,
    TrainingLoop,
    adam_l2,
    fit_with_early_stopping,
    holdout_split,
    kernel_mask,
    permutation_batches,
)
from wme.models.network import get_activation, model_inputs
from wme.precision import check_precision, dense, hidden_precisions, Precision

TARGETS = ("log", "nll")

# ----------------------------------------------------------------------------------------------
# method.md [M12] formulas
# ----------------------------------------------------------------------------------------------


def per_sample_nll(model, obs, actions, next_obs, rewards=None, batch_size: int = 65536) -> np.ndarray:
    """nll_n = -(1/K) sum_{e in elites} ln P_theta_e(s'_n, [r_n] | s_n, a_n): (N,) float32.

    obs (N, S), actions (N, A), next_obs (N, S), rewards (N,) (required when the model learns the
    reward). Evaluated in batches of ``batch_size`` rows (one compilation per distinct batch shape).
    """
    obs = np.asarray(obs, np.float32)
    n = obs.shape[0]
    if n == 0:
        raise ValueError("per_sample_nll got no rows")
    fn = _elite_nll_fn()
    out = []
    for i in range(0, n, batch_size):
        sl = slice(i, i + batch_size)
        r = None if rewards is None else jnp.asarray(np.asarray(rewards, np.float32)[sl])
        out.append(np.asarray(fn(model, jnp.asarray(obs[sl]), jnp.asarray(np.asarray(actions, np.float32)[sl]),
                                 jnp.asarray(np.asarray(next_obs, np.float32)[sl]), r)))
    return np.concatenate(out).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _elite_nll_fn():
    from wme.models.ensemble import elite_mean_log_prob

    @jax.jit
    def fn(model, obs, act, nxt, rew):
        return -elite_mean_log_prob(model, obs, act, nxt, rew)

    return fn


def dataset_nll(model, data) -> np.ndarray:
    """:func:`per_sample_nll` on every row of a Dataset (rewards passed iff the model learns them)."""
    rew = np.asarray(data.rewards) if model.config.learn_reward else None
    return per_sample_nll(model, data.observations, data.actions, data.next_observations, rew)


def h_hat_min(nll) -> float:
    """h_hat_min = min_n nll_n (method.md [M12]): the smallest per-sample NLL over the offline data."""
    nll = np.asarray(nll, np.float64).reshape(-1)
    if nll.size == 0 or not np.all(np.isfinite(nll)):
        raise ValueError("h_hat_min needs a non-empty vector of finite per-sample NLLs")
    return float(nll.min())


def weighted_loss(nll, weights=None) -> float:
    """L_hat = (1/N) sum_n w_n nll_n (paper Eq. 2 / 7); weights None = all ones (the ERM loss)."""
    nll = np.asarray(nll, np.float64).reshape(-1)
    if weights is None:
        return float(nll.mean())
    w = np.asarray(weights, np.float64).reshape(-1)
    if w.shape != nll.shape:
        raise ValueError(f"weights have {w.size} entries but there are {nll.size} per-sample NLLs")
    return float(np.mean(w * nll))


def b_hat(bprime: float, loss: float, h_min: float, floor: float = 1e-8) -> float:
    """b_hat = B' / (2 sqrt(L_hat - h_hat_min)) (method.md [M12], the majorisation constant of
    B' sqrt(L - h_min) at the current (theta, pi)).

    L_hat >= h_hat_min holds for weights of mean 1 (a weighted mean of values >= their minimum);
    the difference is floored at ``floor`` to keep b_hat finite. bprime must be >= 0.
    """
    if not bprime >= 0:
        raise ValueError(f"B' must be >= 0 (method.md [M6]: B' in [0, B]), got {bprime}")
    gap = float(loss) - float(h_min)
    if gap < -1e-4 * max(1.0, abs(float(h_min))):
        raise ValueError(
            f"L_hat ({loss:.6g}) is below h_hat_min ({h_min:.6g}): the weights must be non-negative with mean 1"
        )
    return float(bprime) / (2.0 * math.sqrt(max(gap, floor)))


# ----------------------------------------------------------------------------------------------
# c_hat: configuration, model, fit
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ErrorModelConfig(EarlyStoppingConfig):
    """The regression c_hat(s, a) of the per-sample NLL. Defaults: the authors' D4RL code (experiments.md [E0]):
    MLP 4 x 256 tanh, Adam lr 5e-3, fitted on log(nll - h_min). The optimiser and early-stopping fields
    come from wme.early_stopping.EarlyStoppingConfig; the held-out loss is the MSE, and holdout_fraction
    may be 0 (then the training rows select)."""

    hidden_sizes: tuple[int, ...] = (256, 256, 256, 256)
    """Hidden widths of the MLP."""
    activation: Literal["tanh", "relu", "silu", "elu", "gelu"] = "tanh"
    """Hidden activation."""
    target: Literal["log", "nll"] = "log"
    """log: regress log(nll - h_min + log_eps), c_hat = h_min + exp(f) - log_eps (authors);
    nll: plain L2 regression of nll, c_hat = f."""
    log_eps: float = 1e-3
    """Offset that keeps log(nll - h_min + log_eps) finite at the minimising row (target=log)."""
    learning_rate: float = 5e-3
    """Adam learning rate (authors: 5e-3)."""
    weight_decay: float = 0.0
    """Coupled L2 weight decay on the kernels."""
    max_epochs: int = 200
    """Upper bound on epochs."""
    max_holdout: int = 10_000
    """Cap on the held-out rows."""
    precision: Precision = "auto"
    """Matrix products of the hidden-to-hidden layers: auto (bf16 where the hardware multiplies bfloat16
    natively, float32 elsewhere; wme.precision.resolve_precision), bf16 (bfloat16 inputs, float32
    accumulation; parameters, loss and optimiser state float32) or float32."""

    def __post_init__(self):
        check_precision(self.precision)
        if self.target not in TARGETS:
            raise ValueError(f"ErrorModelConfig.target must be one of {TARGETS}, got {self.target!r}")
        get_activation(self.activation)
        checks = [
            (self.log_eps > 0, f"log_eps must be > 0, got {self.log_eps}"),
            (self.learning_rate > 0, f"learning_rate must be > 0, got {self.learning_rate}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.max_epochs >= 1, f"max_epochs must be >= 1, got {self.max_epochs}"),
            (self.patience >= 1, f"patience must be >= 1, got {self.patience}"),
            (0.0 <= self.holdout_fraction < 1.0, f"holdout_fraction must be in [0, 1), got {self.holdout_fraction}"),
            (self.epochs_per_chunk >= 1, f"epochs_per_chunk must be >= 1, got {self.epochs_per_chunk}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"ErrorModelConfig: {msg}")


class _RegressionMLP(nn.Module):
    """x (B, I) -> (B,); ``precision`` "bf16": hidden-to-hidden products in bfloat16 with float32
    accumulation (``wme.precision``; first and output layers float32)."""

    hidden_sizes: tuple[int, ...]
    activation: str
    precision: Precision = "float32"

    @nn.compact
    def __call__(self, x):
        act = get_activation(self.activation)
        precs = hidden_precisions(len(self.hidden_sizes), self.precision)
        for i, (width, prec) in enumerate(zip(self.hidden_sizes, precs)):
            x = act(dense(width, prec, name=f"hidden_{i}")(x))
        return nn.Dense(1, name="out")(x)[..., 0]


@flax.struct.dataclass
class ErrorModel:
    """A fitted c_hat. params: MLP parameters; input_norm over (s, a) (dim S + A); the regression
    target y is standardised with (target_mean, target_std); h_min = h_hat_min of the fitted NLLs."""

    params: dict
    input_norm: Normalizer
    target_mean: jnp.ndarray
    target_std: jnp.ndarray
    h_min: jnp.ndarray
    config: ErrorModelConfig = flax.struct.field(pytree_node=False)
    in_dim: int = flax.struct.field(pytree_node=False)


def _net(config: ErrorModelConfig) -> _RegressionMLP:
    return _RegressionMLP(tuple(config.hidden_sizes), config.activation, config.precision)


def predict_error(em: ErrorModel, obs, actions):
    """c_hat(s, a) for obs (B, S), actions (B, A) -> (B,) (JAX-traceable)."""
    x = em.input_norm.normalize(model_inputs(obs, actions))
    y = _net(em.config).apply({"params": em.params}, x) * em.target_std + em.target_mean
    if em.config.target == "log":
        return em.h_min + jnp.exp(y) - em.config.log_eps
    return y


def error_penalty(em: ErrorModel, obs, actions):
    """c_hat(s, a) - h_hat_min: (B,), the error estimate entering the penalised reward (method.md [M12])."""
    return predict_error(em, obs, actions) - em.h_min


def _targets(config: ErrorModelConfig, nll: np.ndarray, h_min: float) -> np.ndarray:
    if config.target == "log":
        return np.log(np.maximum(nll.astype(np.float64) - h_min, 0.0) + config.log_eps)
    return nll.astype(np.float64)


def _optimizer(config: ErrorModelConfig) -> optax.GradientTransformation:
    """Adam, with coupled L2 weight decay on the kernels when weight_decay > 0."""
    if config.weight_decay:
        return adam_l2(config.learning_rate, config.weight_decay, mask=kernel_mask)
    return optax.adam(config.learning_rate)


@functools.lru_cache(maxsize=16)
def _training_loop(config: ErrorModelConfig) -> TrainingLoop:
    """The early-stopping loop of c_hat on data (x_tr (N, I), y_tr (N,), x_ho, y_ho), normalised:
    minibatch MSE (1/B) sum_b (f(x_b) - y_b)^2 over one permutation of the training rows per epoch
    (``permutation_batches``), held-out MSE as the score."""
    net = _net(config)

    def mse(p, x, y):
        return jnp.mean(jnp.square(net.apply({"params": p}, x) - y))

    def loss(p, data, ib):
        x_tr, y_tr, _, _ = data
        value = mse(p, x_tr[ib], y_tr[ib])
        return value, value

    def score(p, data):
        _, _, x_ho, y_ho = data
        return mse(p, x_ho, y_ho)

    def draw(key, data):
        key, k = jax.random.split(key)
        return key, permutation_batches(k, data[0].shape[0], config.batch_size)

    return TrainingLoop(loss=loss, score=score, draw=draw, optimizer=_optimizer(config))


@dataclasses.dataclass
class ErrorFitInfo:
    """Diagnostics of :func:`fit_error_model`: epochs run, best held-out MSE (standardised target
    units), and the R^2 of c_hat on all rows in the target space."""

    epochs: int
    best_holdout_mse: float
    r2: float
    h_min: float

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def fit_error_model(key, inputs, nll, config: Optional[ErrorModelConfig] = None) -> tuple[ErrorModel, ErrorFitInfo]:
    """Fit c_hat by L2 regression of the per-sample NLL on (s, a) (method.md [M12]).

    Args:
      key: PRNG key (split into hold-out split, initialisation, minibatch order).
      inputs: (N, S + A) offline (s, a) rows (``Dataset.inputs()``).
      nll: (N,) per-sample NLLs -ln P_theta(s'_n | s_n, a_n) (:func:`dataset_nll`).
      config: :class:`ErrorModelConfig`.
    Returns:
      (ErrorModel, ErrorFitInfo). ``ErrorModel.h_min`` is h_hat_min = min(nll).
    """
    config = config or ErrorModelConfig()
    x = np.asarray(inputs, np.float32)
    y_raw = np.asarray(nll, np.float32).reshape(-1)
    if x.ndim != 2 or x.shape[0] != y_raw.shape[0]:
        raise ValueError(f"inputs must be (N, D) with N = len(nll); got {x.shape} and {y_raw.shape}")
    if x.shape[0] < 2:
        raise ValueError(f"need at least 2 rows to fit c_hat, got {x.shape[0]}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y_raw))):
        raise ValueError("fit_error_model got non-finite inputs or NLLs")
    h_min = h_hat_min(y_raw)
    t = _targets(config, y_raw, h_min)
    t_mean, t_std = float(t.mean()), float(max(t.std(), 1e-6))
    y = ((t - t_mean) / t_std).astype(np.float32)
    k_split, k_init, k_train = jax.random.split(key, 3)
    tr, ho = holdout_split(k_split, x.shape[0], config.holdout_fraction, max_rows=config.max_holdout, min_train=1)
    n_ho = ho.size
    norm = Normalizer.fit(x[tr])
    xs = np.asarray(norm.normalize(x))
    x_tr, y_tr = jnp.asarray(xs[tr]), jnp.asarray(y[tr])
    x_ho, y_ho = (jnp.asarray(xs[ho]), jnp.asarray(y[ho])) if n_ho else (x_tr, y_tr)
    net = _net(config)
    params = net.init(k_init, jnp.zeros((1, x.shape[1]), jnp.float32))["params"]
    res = fit_with_early_stopping(_training_loop(config), params, k_train, (x_tr, y_tr, x_ho, y_ho),
                                  max_epochs=config.max_epochs, patience=config.patience,
                                  epochs_per_chunk=config.epochs_per_chunk)
    em = ErrorModel(params=res.best_params, input_norm=norm, target_mean=jnp.float32(t_mean),
                    target_std=jnp.float32(t_std), h_min=jnp.float32(h_min), config=config, in_dim=int(x.shape[1]))
    pred = np.asarray(net.apply({"params": em.params}, jnp.asarray(xs)))
    r2 = 1.0 - float(np.mean((pred - y) ** 2) / max(np.var(y), 1e-12))
    info = ErrorFitInfo(epochs=res.epochs, best_holdout_mse=float(res.best_score), r2=r2, h_min=h_min)
    return em, info


# ----------------------------------------------------------------------------------------------
# save / load
# ----------------------------------------------------------------------------------------------


def _state(em: ErrorModel) -> dict:
    return {"params": em.params, "input_norm": {"mean": em.input_norm.mean, "std": em.input_norm.std},
            "target_mean": em.target_mean, "target_std": em.target_std, "h_min": em.h_min}


def save_error_model(em: ErrorModel, path: str) -> None:
    """Write ``path/error_config.json`` and ``path/error_state.msgpack``."""
    from wme.models.io import write_model_files

    write_model_files(path, "error_config.json", {"config": em.config, "in_dim": em.in_dim},
                      "error_state.msgpack", _state(em))


def load_error_model(path: str) -> ErrorModel:
    """Inverse of :func:`save_error_model`."""
    from wme.models.io import read_model_meta, read_model_state

    meta, config = read_model_meta(path, "error_config.json", "error model", ErrorModelConfig)
    in_dim = int(meta["in_dim"])
    params = _net(config).init(jax.random.PRNGKey(0), jnp.zeros((1, in_dim), jnp.float32))["params"]
    template = ErrorModel(params=params, input_norm=Normalizer.identity(in_dim), target_mean=jnp.float32(0),
                          target_std=jnp.float32(1), h_min=jnp.float32(0), config=config, in_dim=in_dim)
    st = read_model_state(path, "error_state.msgpack", _state(template))
    return template.replace(params=st["params"], input_norm=Normalizer(**st["input_norm"]),
                            target_mean=st["target_mean"], target_std=st["target_std"], h_min=st["h_min"])


__all__ = [
    "ErrorFitInfo", "ErrorModel", "ErrorModelConfig", "TARGETS", "b_hat", "dataset_nll", "error_penalty",
    "fit_error_model", "h_hat_min", "load_error_model", "per_sample_nll", "predict_error", "save_error_model",
    "weighted_loss",
]
