"""Density-ratio interface: configuration, estimator object, input checks, weight helpers.

method.md [M8]. The estimators approximate the artificial weight
    w(x) = p_target(x) / p_ref(x),   x = (s, a),
with p_ref = d^D (offline samples, label 0) and p_target = d_{P_theta}^pi (simulated samples,
label 1).

Class-prior convention (used by every classifier here; see ``classifier_loss``):
  * ``balance_classes=True`` (default): both classes get total weight 1/2 in the loss
    (class-weighted full-batch loss for the fixed-feature logistic regressions; balanced
    minibatches with equally many ref and target rows for the MLP). The minimiser is then
    c(x) = p_t / (p_t + p_r), so logit(x) = log p_t(x)/p_r(x) and w = exp(logit) with NO
    N_D/N_S factor (log_offset = 0).
  * ``balance_classes=False``: the classes keep their natural proportions pi_r = N_D/(N_D+N_S),
    pi_t = N_S/(N_D+N_S); then logit = log(pi_t p_t / (pi_r p_r)) and
    w = (N_D/N_S) exp(logit) (log_offset = log(N_D/N_S)), the formula written in method.md [M8].
Both give the same w up to estimation error; self-normalisation (``compute_weights``)
removes any remaining constant factor anyway.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
import typing
from typing import Any, Callable, Literal, Optional

import jax
import jax.numpy as jnp
import numpy as np

from wme.early_stopping import EarlyStoppingConfig
from wme.precision import PRECISIONS, Precision
from wme.types import Array, Params

RatioMethod = Literal["logistic", "rbf", "rff", "mlp", "ulsif"]
"""The density-ratio estimators."""
METHODS = typing.get_args(RatioMethod)
"""Valid values of ``method`` for ``wme.ratio.fit``."""


# --------------------------------------------------------------------------------------
# configuration
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class RatioConfig(EarlyStoppingConfig):
    """Settings of every density-ratio estimator (each method reads the fields it needs).

    Defaults follow the authors' pendulum code (experiments.md [E0]): MLP 2 x 16 tanh, Adam lr 1e-3,
    weight decay 1e-4, batch 32, patience 20 epochs on a 10% hold-out. Their D4RL ratio model
    is 4 x 256 tanh, lr 1e-4, batch 512, patience 5: see ``d4rl_ratio_config``.

    The MLP's optimiser and early-stopping fields come from wme.early_stopping.EarlyStoppingConfig;
    for the MLP the weight decay applies to every parameter, an epoch visits every row of the larger
    class once, and holdout_fraction (in (0, 1)) is held out of each class (at least one row each).
    """

    # ---- shared ------------------------------------------------------------------------
    standardize: bool = True
    """Standardise inputs with a Normalizer fitted on the pooled (ref + target) samples."""
    balance_classes: bool = True
    """Give both classes total weight 1/2 in the classifier loss (then log w = logit); False:
    natural proportions (then log w = log(N_D/N_S) + logit). See the module docstring."""

    # ---- fixed-feature logistic regression ("logistic", "rbf", "rff") -------------------
    l2: float = 1e-4
    """L2 penalty (l2/2) * ||w||^2 on the feature weights (not the bias); the loss is a mean."""
    max_iter: int = 200
    """Maximum number of full-batch L-BFGS iterations (one jitted lax.scan)."""
    tol: float = 1e-5
    """L-BFGS stops (parameters frozen) once the gradient's L2 norm falls below this."""
    n_centers: int = 100
    """"rbf": number of Gaussian centres, a random subset of the pooled (normalised) samples."""
    rbf_bandwidth: Optional[float] = None
    """"rbf": kernel width sigma in normalised units; None = median pairwise distance."""
    n_fourier: int = 100
    """"rff": number of random Fourier features of a Gaussian kernel."""
    rff_bandwidth: Optional[float] = None
    """"rff": kernel width sigma in normalised units; None = median pairwise distance."""
    median_subsample: int = 1000
    """At most this many pooled samples enter the median-distance heuristic."""

    # ---- MLP classifier ("mlp") ---------------------------------------------------------
    hidden_sizes: tuple[int, ...] = (16, 16)
    """Hidden widths (authors' pendulum: (16, 16); their D4RL model: (256,) * 4)."""
    activation: Literal["tanh", "relu", "silu"] = "tanh"
    """Hidden activation."""
    batch_size: int = 32
    """Minibatch size: batch_size // 2 ref rows + batch_size // 2 target rows (balanced)."""
    patience: int = 20
    """Stop after this many epochs without improvement of the held-out loss (best kept)."""
    precision: Precision = "float32"
    """Matrix products of the hidden-to-hidden layers: float32, or bf16 (bfloat16 inputs, float32
    accumulation; parameters, loss and optimiser state float32; wme.precision)."""

    # ---- uLSIF ("ulsif") ----------------------------------------------------------------
    ulsif_n_centers: int = 100
    """Number of Gaussian basis centres, a random subset of the target samples."""
    ulsif_sigma_scales: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0)
    """Kernel widths tried by leave-one-out CV, as multiples of the median distance."""
    ulsif_lambdas: tuple[float, ...] = (1e-3, 1e-2, 1e-1, 1.0)
    """Ridge strengths tried by leave-one-out CV."""
    ulsif_floor: float = 1e-6
    """The uLSIF ratio is floored at this positive value before taking its log."""

    def __post_init__(self):
        checks = [
            (self.l2 >= 0, f"l2 must be >= 0, got {self.l2}"),
            (self.max_iter >= 1, f"max_iter must be >= 1, got {self.max_iter}"),
            (self.n_centers >= 1, f"n_centers must be >= 1, got {self.n_centers}"),
            (self.n_fourier >= 1, f"n_fourier must be >= 1, got {self.n_fourier}"),
            (self.batch_size >= 2, f"batch_size must be >= 2 (half per class), got {self.batch_size}"),
            (self.max_epochs >= 1, f"max_epochs must be >= 1, got {self.max_epochs}"),
            (self.patience >= 1, f"patience must be >= 1, got {self.patience}"),
            (0.0 < self.holdout_fraction < 1.0,
             f"holdout_fraction must lie in (0, 1), got {self.holdout_fraction}"),
            (self.epochs_per_chunk >= 1, f"epochs_per_chunk must be >= 1, got {self.epochs_per_chunk}"),
            (self.ulsif_n_centers >= 1, f"ulsif_n_centers must be >= 1, got {self.ulsif_n_centers}"),
            (len(self.ulsif_sigma_scales) >= 1 and min(self.ulsif_sigma_scales) > 0,
             f"ulsif_sigma_scales must be non-empty and positive, got {self.ulsif_sigma_scales}"),
            (len(self.ulsif_lambdas) >= 1 and min(self.ulsif_lambdas) > 0,
             f"ulsif_lambdas must be non-empty and positive, got {self.ulsif_lambdas}"),
            (self.ulsif_floor > 0, f"ulsif_floor must be > 0, got {self.ulsif_floor}"),
            (self.precision in PRECISIONS, f"unknown precision {self.precision!r}; choose one of {list(PRECISIONS)}"),
        ]
        for bw in (self.rbf_bandwidth, self.rff_bandwidth):
            checks.append((bw is None or bw > 0, f"bandwidths must be > 0 or None, got {bw}"))
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"RatioConfig: {msg}")


def pendulum_ratio_config(**overrides) -> RatioConfig:
    """The authors' pendulum ratio model (experiments.md [E0]): MLP 2 x 16 tanh, Adam lr 1e-3, weight
    decay 1e-4, batch 32, patience 20 (these are also RatioConfig's defaults)."""
    return make_config(RatioConfig(), **overrides)


def d4rl_ratio_config(**overrides) -> RatioConfig:
    """The authors' D4RL ratio model (experiments.md [E0]): MLP 4 x 256 tanh, Adam lr 1e-4, weight decay
    1e-4, batch 512, 10% hold-out, patience 5; hidden products in precision "auto" (bf16 where the
    hardware multiplies bfloat16 natively, float32 elsewhere; RatioConfig's own default, the pendulum's
    2 x 16 MLP, stays float32)."""
    base = RatioConfig(
        hidden_sizes=(256, 256, 256, 256),
        activation="tanh",
        learning_rate=1e-4,
        weight_decay=1e-4,
        batch_size=512,
        patience=5,
        epochs_per_chunk=2,
        precision="auto",
    )
    return make_config(base, **overrides)


def make_config(config: Optional[RatioConfig] = None, **overrides) -> RatioConfig:
    """``dataclasses.replace(config or RatioConfig(), **overrides)`` with a clear error."""
    config = RatioConfig() if config is None else config
    if not isinstance(config, RatioConfig):
        raise ValueError(f"config must be a RatioConfig, got {type(config).__name__}")
    if not overrides:
        return config
    valid = {f.name for f in dataclasses.fields(RatioConfig)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ValueError(f"unknown RatioConfig field(s) {unknown}; valid fields: {sorted(valid)}")
    return dataclasses.replace(config, **overrides)


# --------------------------------------------------------------------------------------
# the estimator object
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True, eq=False)
class RatioEstimator:
    """A fitted density-ratio estimator (returned by ``wme.ratio.fit``).

    method:     one of METHODS.
    config:     the RatioConfig used.
    params:     the trained parameters (pytree).
    features:   fixed, non-trained state: Normalizer, feature map (centres, frequencies,
                bandwidth) — reused when this estimator warm-starts another fit.
    log_offset: constant added to the logit (0 with balanced classes, log(N_D/N_S) otherwise).
    history:    dict of per-iteration / per-epoch lists (e.g. "loss", "train_loss", "val_loss").
    n_ref, n_target: sample counts used for fitting; dim: the input dimension D.
    score_fn:   pure ``(params, features, x (n, D)) -> (n,)``: the logit for classifiers, the
                log of the floored ratio for uLSIF (jitted, traceable).

    ``fit`` runs on the host (Python control flow); ``logits`` / ``log_weights`` / ``weights``
    are traceable and may be called inside jitted code (the estimator is closed over).
    Compared by identity (eq=False): it holds arrays and a history dict.
    """

    method: str
    config: RatioConfig
    params: Params
    features: Any
    log_offset: float
    history: dict
    n_ref: int
    n_target: int
    dim: int
    score_fn: Callable[[Params, Any, Array], Array] = dataclasses.field(repr=False)

    def _check_x(self, x) -> Array:
        x = jnp.asarray(x, dtype=jnp.float32)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(
                f"x must have shape (n, {self.dim}) like the fitted samples, got {tuple(x.shape)}"
            )
        return x

    def logits(self, x) -> Array:
        """x (n, D) -> (n,) raw classifier logit (uLSIF: log of the floored ratio)."""
        return self.score_fn(self.params, self.features, self._check_x(x))

    def log_weights(self, x) -> Array:
        """x (n, D) -> (n,) estimate of log p_target(x)/p_ref(x) (not clipped or normalised)."""
        return self.logits(x) + jnp.float32(self.log_offset)

    def weights(self, x) -> Array:
        """x (n, D) -> (n,) exp(log_weights(x))."""
        return jnp.exp(self.log_weights(x))


# --------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------
def check_samples(x_ref, x_target) -> tuple[np.ndarray, np.ndarray]:
    """Validate and convert both sample sets to float32 numpy arrays of shape (N, D)."""
    out = []
    for name, x in (("x_ref", x_ref), ("x_target", x_target)):
        arr = np.asarray(x, dtype=np.float32)
        if arr.ndim != 2:
            raise ValueError(
                f"{name} must be a 2-D array (N, D), got shape {arr.shape}; "
                "reshape a 1-D sample with x.reshape(-1, 1)"
            )
        if arr.shape[0] < 2:
            raise ValueError(f"{name} needs at least 2 samples, got {arr.shape[0]}")
        bad = ~np.isfinite(arr)
        if bad.any():
            first = np.argwhere(bad)[0]
            raise ValueError(
                f"{name} has {int(bad.sum())} non-finite entries (NaN/inf; first at row "
                f"{int(first[0])}, column {int(first[1])}); drop or repair those rows"
            )
        out.append(arr)
    if out[0].shape[1] != out[1].shape[1]:
        raise ValueError(
            f"x_ref and x_target must have the same feature dimension, got "
            f"{out[0].shape[1]} and {out[1].shape[1]}"
        )
    return out[0], out[1]


# --------------------------------------------------------------------------------------
# losses
# --------------------------------------------------------------------------------------
def class_weights(n_ref: int, n_target: int, balanced: bool) -> tuple[float, float]:
    """(weight of the ref-class mean, weight of the target-class mean) in ``classifier_loss``."""
    if balanced:
        return 0.5, 0.5
    total = n_ref + n_target
    return n_ref / total, n_target / total


def prior_log_offset(n_ref: int, n_target: int, balanced: bool) -> float:
    """Constant added to the logit to get log w: 0 (balanced) or log(N_D/N_S) (natural)."""
    return 0.0 if balanced else math.log(n_ref / n_target)


def classifier_loss(logits_ref: Array, logits_target: Array, *, w_ref: float = 0.5,
                    w_target: float = 0.5) -> Array:
    """Binary cross-entropy from logits, label 0 = ref, label 1 = target (method.md [M8]).

    logits_ref (n_r,), logits_target (n_t,) ->
        w_ref * mean softplus(logit_ref) + w_target * mean softplus(-logit_target).
    With w_ref = w_target = 1/2 the population minimiser is logit = log p_t/p_r; with the
    natural proportions (N_D, N_S)/(N_D + N_S) it is the ordinary BCE over the pooled sample.
    (Equal to the authors' loss on r = exp(logit): mean log(1+r) over ref + mean
    log(1+r) - log r over target, up to the factor 1/2.)
    """
    return w_ref * jnp.mean(jax.nn.softplus(logits_ref)) + w_target * jnp.mean(
        jax.nn.softplus(-logits_target)
    )


# --------------------------------------------------------------------------------------
# weight helpers (pure; numpy in -> numpy out, jax in -> jax out)
# --------------------------------------------------------------------------------------
def _xp(x):
    return np if isinstance(x, (np.ndarray, np.generic, list, tuple, float, int)) else jnp


def _concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def normalize_weights(w):
    """w (n,) -> w / mean(w): mean exactly 1 up to rounding (method.md [M8] self-normalisation).

    Raises ValueError (for concrete inputs) when w is empty, non-finite, negative or all zero.
    """
    xp = _xp(w)
    w = xp.asarray(w)
    if _concrete(w):
        wn = np.asarray(w)
        if wn.size == 0:
            raise ValueError("normalize_weights got an empty array")
        if not np.all(np.isfinite(wn)):
            raise ValueError(
                f"normalize_weights got {int((~np.isfinite(wn)).sum())} non-finite weights; "
                "clip the log-weights first (clip_log_weights / compute_weights)"
            )
        if np.any(wn < 0):
            raise ValueError(f"normalize_weights got {int((wn < 0).sum())} negative weights")
        if not np.any(wn > 0):
            raise ValueError("normalize_weights got all-zero weights; their mean cannot be 1")
    return w / xp.mean(w)


def clip_log_weights(log_w, low: float = -10.0, high: float = 10.0):
    """Clip log-weights (n,) to [low, high] (method.md [M8]: clip log w to a configurable range)."""
    if not low < high:
        raise ValueError(f"clip_log_weights needs low < high, got low={low}, high={high}")
    xp = _xp(log_w)
    return xp.clip(xp.asarray(log_w), low, high)


def power_weights(w_or_log_w, alpha: float, *, log: bool = False):
    """Stabilised weight (paper Sec 5.1.1): w^alpha renormalised to mean 1.

    w_or_log_w (n,): weights w >= 0, or log-weights when ``log=True``.
    alpha = 0 returns exactly all ones (ERM); alpha = 1 returns normalize_weights(w)
    (full importance weighting). alpha must be >= 0; alpha > 1 is allowed with a warning.
    """
    if _concrete(alpha):
        alpha = float(alpha)
        if not alpha >= 0.0:
            raise ValueError(f"alpha must be >= 0 (0 = ERM, 1 = full weighting), got {alpha}")
        if alpha > 1.0:
            warnings.warn(f"alpha = {alpha} > 1 exaggerates the importance weights", stacklevel=2)
    xp = _xp(w_or_log_w)
    x = xp.asarray(w_or_log_w)
    if _concrete(alpha) and alpha == 0.0:
        return xp.ones(x.shape, dtype=x.dtype if xp.issubdtype(x.dtype, xp.floating) else xp.float32)
    if log:
        if _concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise ValueError("power_weights(log=True) got non-finite log-weights; clip them first")
        z = alpha * x
        return normalize_weights(xp.exp(z - xp.max(z)))
    if _concrete(alpha) and alpha == 1.0:
        return normalize_weights(x)
    return normalize_weights(x**alpha)


def effective_sample_size(w):
    """Kish's effective sample size (sum w)^2 / sum w^2 of weights w (n,) (n for constant w)."""
    xp = _xp(w)
    w = xp.asarray(w)
    return xp.sum(w) ** 2 / xp.sum(w**2)


def compute_weights(est: RatioEstimator, x, *, alpha: float = 1.0,
                    clip: Optional[tuple[float, float]] = (-10.0, 10.0)) -> Array:
    """The full method.md [M8] weight pipeline on samples x (n, D) -> w (n,) with mean 1 over x.

    log w = est.log_weights(x) (from logits) -> clipped to ``clip`` (None: no clipping)
    -> times alpha -> exp -> self-normalised to mean 1. alpha = 0 gives exactly all ones.
    """
    log_w = est.log_weights(x)
    if clip is not None:
        log_w = clip_log_weights(log_w, *clip)
    return power_weights(log_w, alpha, log=True)
