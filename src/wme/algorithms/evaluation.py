"""Model-based policy evaluation: ERM, Algorithm 1 (full) and Algorithm 2 (simplified)
weighted model estimation (method.md [M10], 3.5; paper Sec. 4 and 6.1).

One routine, :func:`evaluate`, with a ``method`` switch:

- ``"erm"``: fit P_theta by maximum likelihood; estimate eta_{P_theta}^pi by Monte Carlo.
- ``"simplified"`` (Algorithm 2): from the ERM fit, repeat K times: simulate D_hat with
  (P_theta_i, pi) (restart chain, method.md [M2]), fit the density ratio w_i = d_theta_i^pi / d^D on
  the offline (s, a) (method.md [M8]), take w_i^alpha normalised to mean 1, and re-fit theta
  (warm-started) on the weighted NLL -(1/N) sum_n w_i,n ln P_theta(s'_n | s_n, a_n) (Eq. 7).
- ``"full"`` (Algorithm 1): as above, plus the extended-LSDG estimate z_i(s) of
  grad_theta ln d_theta^pi(s) (method.md [M9]) and the local surrogate of Eq. 5, whose extra term is
  linear in theta,  S_i(theta) = weighted NLL(theta; w_i) - <c_i, theta - theta_i>,
  c_i = (alpha/N) sum_n w_i,n ln P_theta_i(s'_n|s_n,a_n) (z_i(s_n) - zbar_i), zbar_i = (1/N) sum_n w_i,n z_i(s_n)
  (:func:`lsdg_coefficient`; zbar is the derivative of the renormalisation of w^alpha to mean 1).
  Its gradient at theta_i equals grad L_hat(theta_i) (tested exactly on a tabular MDP in
  tests/test_lsdg.py and for self-normalised weights in tests/test_evaluation.py).
  ``full_scheme`` chooses how the surrogate is used (:mod:`wme.algorithms.weighted_loop`):
  "descent" (default): a proximal-point descent on L_hat + R (R: the fits' regulariser):
  candidate theta_c = argmin S_i(theta) + (rho/2)||theta - theta_i||^2, accepted when L_hat
  re-estimated with common random numbers at theta_i and theta_c decreases by at least
  ``full_descent_accept_ratio`` x the predicted decrease (minus ``full_descent_noise_factor`` standard
  errors), else rho *= ``full_descent_rho_increase``; rho is at least the weight-space trust region of
  :func:`full_proximal_coefficient`; its fixed points are stationary points of L_hat + R.
  "weighted_fit" (the earlier scheme, an ablation): Algorithm 2's re-fit to theta_wfit, then
  argmin S_i + (rho_i/2)||theta - theta_wfit||^2. "previous": one surrogate re-fit centred at theta_i
  per iteration, always accepted. "authors" (numahha/wmopo): Algorithm 2's re-fit early-stopped on the
  surrogate's value (the z-term enters the score only).

Every checkpoint theta_0 (ERM), ..., theta_K (descent: one per accepted step, at most K + 1) gets its
weighted-loss score L_hat(theta_i) = -(1/N) sum_n w_{theta_i}(s_n,a_n) ln P_theta_i(s'_n|s_n,a_n)
computed with its own weights; following the authors' code the checkpoint with the lowest score is
returned (``select="best_loss"``; ``select="last"`` returns the last checkpoint).
:func:`estimate_stationarity` gives ||grad L_hat|| and L_hat of any one-member model under fresh weights.

ln P_theta is the log-density of the single member for one-member models (the pendulum). For an
ensemble, weights are shared by all members, each member is re-fitted with them, simulation
uses random elites and L_hat is the mean over elites of the per-member loss.

The loop over the checkpoints is :class:`wme.algorithms.weighted_loop.WeightedLoop`; Algorithm 1's
coefficients are in :mod:`wme.algorithms.full_surrogate` (re-exported here).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal, Optional

import jax
import numpy as np

from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.algorithms.full_surrogate import full_proximal_coefficient, lsdg_coefficient  # noqa: F401  (re-exported)
from wme.algorithms.weighted_loop import FULL_SCHEMES as _FULL_SCHEMES
from wme.algorithms.weighted_loop import WeightedLoop
from wme.models.ensemble import EnsembleModel
from wme.policy_checks import check_alpha_gamma, check_policy_actions, probe_states
from wme.types import InitialStateFn, Policy, TerminationFn

METHODS = ("erm", "simplified", "full")
FULL_SCHEMES = _FULL_SCHEMES
FULL_STARTS = ("simplified", "erm")
"""Where Algorithm 1's descent starts (EvaluationConfig.full_start)."""


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """Settings of model-based policy evaluation. Defaults: the authors' pendulum study (experiments.md [E0])."""

    method: Literal["erm", "simplified", "full"] = "simplified"
    """One of erm, simplified (Algorithm 2), full (Algorithm 1)."""
    alpha: float = 1.0
    """Power of the weight w^alpha (0 = ERM, 1 = full importance weighting; pendulum: 1)."""
    gamma: float = 0.99
    """Discount factor of the evaluation (and of d^pi_theta)."""
    num_iterations: int = 10
    """K outer iterations of the weighted loop (checkpoints theta_0..theta_K)."""
    num_sim_samples: int = 1000
    """Simulated (s, a) ~ d^pi_theta per iteration for the density ratio (N_S)."""
    sim_burn_in: Optional[int] = None
    """Burn-in steps of the restart chain (None: smallest n with gamma^n <= 1e-3)."""
    sim_num_chains: Optional[int] = None
    """Restart chains behind the num_sim_samples draws (None: one draw per chain, num_sim_samples chains;
    C: ceil(num_sim_samples / C) draws per chain, sim_stride steps apart, at a cost of C (burn-in + steps))."""
    sim_stride: int = 1
    """Steps between the recorded draws of one chain (with sim_num_chains)."""
    ratio_method: Literal["logistic", "rbf", "rff", "mlp", "ulsif"] = "mlp"
    """Density-ratio estimator: logistic, rbf, rff, mlp, ulsif (authors: MLP 2 x 16 tanh)."""
    ratio_warm_start: bool = True
    """Warm-start the ratio estimator from the previous iteration (authors' code)."""
    log_weight_clip: float = 10.0
    """log w is clipped to [-clip, clip] before the power and the renormalisation."""
    refit_max_epochs: int = 10_000
    """Maximum epochs of each weighted re-fit (warm-started, early stopping as the model config)."""
    refit_learning_rate: Optional[float] = None
    """Learning rate of the re-fits (None: the model config's)."""
    refit_holdout_fraction: Optional[float] = 0.0
    """Held-out fraction for early stopping of the weighted re-fits (None: the model config's).
    0 = stop on the weighted loss over all N rows: with effective sample sizes of a few percent
    of N, a 10% weighted hold-out is so noisy that early stopping keeps the warm start."""
    select: Literal["best_loss", "last"] = "best_loss"
    """Which checkpoint is returned: best_loss (lowest weighted loss, authors) or last."""
    eval_episodes: int = 1000
    """Monte-Carlo episodes in the model for eta_{P_theta}^pi."""
    eval_horizon: int = 200
    """Steps per Monte-Carlo episode (the pendulum's true value uses 200)."""
    lsdg_features: Literal["rbf", "polynomial"] = "rbf"
    """Features of z (full only): rbf (grid + constant) or polynomial ([1, x, x^2] per dim)."""
    lsdg_rbf_per_dim: int = 7
    """RBF centres per state dimension (grid over the 1st-99th percentile of simulated states)."""
    lsdg_ridge: float = 1e-3
    """Ridge added to the LSDG system matrix."""
    lsdg_num_chains: int = 500
    """Restart chains for the LSDG pairs (full only)."""
    lsdg_num_steps: int = 200
    """Recorded steps per LSDG chain: lsdg_num_chains * lsdg_num_steps pairs."""
    full_scheme: Literal["descent", "weighted_fit", "previous", "authors"] = "descent"
    """Algorithm 1's scheme (module doc): descent (a descent method on L_hat, default), weighted_fit
    (the earlier scheme: Algorithm 2's re-fit, then the surrogate with a proximal term centred at
    it), previous (one surrogate re-fit centred at theta_i per iteration, always accepted), authors
    (numahha/wmopo: the weighted re-fit early-stopped on the surrogate's value)."""
    full_proximal: float = 10.0
    """Algorithm 1: smallest proximal coefficient rho of (rho/2)||theta - centre||^2 added to the
    local surrogate (centre: theta_i for descent / previous, theta_wfit for weighted_fit; without it
    the linear z-term makes the surrogate unbounded below and a long re-fit diverges). Raised per
    iteration by full_max_log_weight_change (descent: the floor of rho at every iterate, and rho0)."""
    full_max_log_weight_change: Optional[float] = 0.5
    """Algorithm 1: trust region in weight space. The proximal coefficient of an iteration is
    raised above full_proximal until the linearised z-step c / rho changes log w by at most
    this much (rms over the weighted offline sample), see full_proximal_coefficient. None or 0:
    always full_proximal."""
    full_proximal_centre: Optional[str] = None
    """Deprecated alias of full_scheme for the two proximal-step schemes: "weighted_fit" or
    "previous" selects that scheme (it may be combined only with the default full_scheme or the same
    value). None: use full_scheme."""
    full_refit_max_epochs: Optional[int] = None
    """Algorithm 1: epochs of each surrogate re-fit (None: refit_max_epochs); with the weighted_fit
    scheme the preceding weighted-NLL re-fit uses refit_max_epochs."""
    full_descent_max_backtracks: int = 4
    """descent: rejected candidates allowed in one step (rho *= full_descent_rho_increase after each);
    one more ends the run (fewer than num_iterations + 1 checkpoints)."""
    full_descent_rho_increase: float = 4.0
    """descent: factor on rho after a rejected candidate (> 1)."""
    full_descent_accept_ratio: float = 0.1
    """descent: accept theta_c if the re-estimated decrease >= this x the surrogate's predicted
    decrease - slack (in [0, 1))."""
    full_descent_noise_factor: float = 1.0
    """descent: the margin by which a measured decrease must clear the test is this x the one-sided
    Student-t bound t_{full_descent_confidence, R-1} sd_r(d_r) / sqrt(R) of the decreases d_r measured with R
    independent key pairs (wme.algorithms.algorithm1_descent.paired_decrease); 0: no margin."""
    full_descent_noise_replicates: int = 2
    """descent: R, independent (simulation, ratio-fit) key pairs per comparison (common random numbers within
    a pair; each costs a simulation and a ratio fit at theta_i and at theta_c); at least 2 unless
    full_descent_noise_factor is 0."""
    full_descent_confidence: float = 0.95
    """descent: the one-sided level of the measured-decrease test (in [0.5, 1))."""
    full_descent_iterations: Optional[int] = None
    """descent: accepted steps at most (None: num_iterations)."""
    full_start: Literal["simplified", "erm"] = "simplified"
    """descent: where Algorithm 1 starts: simplified (Algorithm 2's num_iterations iterations first, or the
    ``start_model`` given to evaluate; the descent refines its returned model) or erm (the ERM fit)."""
    full_descent_resolution: Optional[float] = None
    """descent: stop when the predicted decrease is at most this (None: 16 float32 eps x |L_hat|)."""
    full_authors_proximal: float = 0.0
    """authors: rho_a of (rho_a/2)||theta - theta_i||^2 in the early-stopping score (their
    param_update_penalty p is rho_a = 2 p; their pendulum run uses 0)."""
    full_authors_keep: Literal["last", "best"] = "last"
    """authors: which parameters a re-fit returns: last (after the last epoch, their code) or best
    (the best score, as wme's other fits)."""
    max_full_params: int = 20_000
    """Algorithm 1 is refused for members with more parameters than this (LSDG is K x P)."""
    divergence_factor: Optional[float] = wrollout.DEFAULT_DIVERGENCE_FACTOR
    """Data-relative divergence rule of model rollouts (:func:`wme.rollout.divergence_bounds`): a
    model episode ends, without that step's reward, once a state leaves the data's per-dimension
    range [min_j, max_j] (observations and next_observations) widened by factor x (max_j - min_j)
    on each side (width floor 1.0). None: only non-finite states or |s| > max_abs_state."""
    max_abs_state: float = 1e10
    """Hard divergence threshold on |s| of simulated states (applies together with divergence_factor)."""

    def __post_init__(self):
        check_alpha_gamma(self.alpha, self.gamma)


@dataclasses.dataclass
class EvaluationResult:
    """Output of :func:`evaluate`.

    estimate / standard_error: eta_{P_theta}^pi of the returned model (Monte Carlo).
    history: one dict per checkpoint i = 0..K with keys iteration, estimate, standard_error,
      diverged_fraction (fraction of the eval_episodes model episodes that diverged),
      weighted_loss (L_hat(theta_i) with its own weights), nll (unweighted), ess (effective
      sample size of w_i^alpha / N), max_weight, refit_epochs (of the step from i), seconds; Algorithm 1
      adds lsdg_coef_norm, lsdg_dlogw, grad_norm (||grad (L_hat + R)(theta_i)|| estimate, R the fits'
      regulariser) and grad_norm_unregularised where c_i was computed, and the descent scheme's
      rows (one per accepted iterate, at most K + 1) rho, backtracks, accepted and the descent_*
      entries of :meth:`wme.algorithms.weighted_loop.WeightedLoop.run_descent`.
    """

    method: str
    model: EnsembleModel
    estimate: float
    standard_error: float
    selected_iteration: int
    history: list
    config: EvaluationConfig
    weights: Optional[np.ndarray] = None
    erm_model: Optional[EnsembleModel] = None
    checkpoint_models: list = dataclasses.field(default_factory=list)
    checkpoint_weights: list = dataclasses.field(default_factory=list)
    """The weights (N,) of every checkpoint (those of its weighted_loss)."""
    start_history: list = dataclasses.field(default_factory=list)
    """Algorithm 1 from Algorithm 2 (full_start="simplified"): the history of the Algorithm 2 iterations it
    ran first (empty when they were given as start_model, or for another method); history then holds the
    descent's checkpoints, the first of which is Algorithm 2's returned model."""

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "estimate": self.estimate,
            "standard_error": self.standard_error,
            "selected_iteration": self.selected_iteration,
            "history": self.history,
            "start_history": self.start_history,
            "config": dataclasses.asdict(self.config),
        }


def _check_config(cfg: EvaluationConfig) -> str:
    """Validate ``cfg``; returns Algorithm 1's resolved scheme."""
    if cfg.method not in METHODS:
        raise ValueError(f"unknown evaluation method {cfg.method!r}; choose one of {METHODS}")
    if cfg.select not in ("best_loss", "last"):
        raise ValueError(f"select must be best_loss or last, got {cfg.select!r}")
    scheme = resolved_full_scheme(cfg)
    if cfg.method == "full" and scheme == "descent":
        if not cfg.full_proximal > 0:
            raise ValueError(f"full_scheme='descent' needs full_proximal > 0 (rho's floor), got {cfg.full_proximal}")
        if cfg.full_descent_max_backtracks < 0 or not cfg.full_descent_rho_increase > 1:
            raise ValueError("need full_descent_max_backtracks >= 0 and full_descent_rho_increase > 1, got "
                             f"{cfg.full_descent_max_backtracks}, {cfg.full_descent_rho_increase}")
        if not 0 <= cfg.full_descent_accept_ratio < 1:
            raise ValueError(f"full_descent_accept_ratio must be in [0, 1), got {cfg.full_descent_accept_ratio}")
        if cfg.full_descent_noise_factor < 0 or cfg.full_descent_noise_replicates < 1:
            raise ValueError("need full_descent_noise_factor >= 0 and full_descent_noise_replicates >= 1")
        if cfg.full_descent_noise_factor > 0 and cfg.full_descent_noise_replicates < 2:
            raise ValueError("full_descent_noise_replicates must be >= 2 (the margin is a spread over replicates) "
                             "unless full_descent_noise_factor is 0")
        if not 0.5 <= cfg.full_descent_confidence < 1:
            raise ValueError(f"full_descent_confidence must be in [0.5, 1), got {cfg.full_descent_confidence}")
        if cfg.full_descent_iterations is not None and cfg.full_descent_iterations < 0:
            raise ValueError(f"full_descent_iterations must be >= 0 or None, got {cfg.full_descent_iterations}")
        if cfg.full_start not in FULL_STARTS:
            raise ValueError(f"full_start must be one of {FULL_STARTS}, got {cfg.full_start!r}")
    if cfg.full_authors_keep not in ("best", "last"):
        raise ValueError(f"full_authors_keep must be best or last, got {cfg.full_authors_keep!r}")
    if cfg.full_authors_proximal < 0:
        raise ValueError(f"full_authors_proximal must be >= 0, got {cfg.full_authors_proximal}")
    return scheme


def resolved_full_scheme(cfg: EvaluationConfig) -> str:
    """Algorithm 1's scheme of ``cfg``: full_scheme, or the deprecated full_proximal_centre's value."""
    if cfg.full_scheme not in FULL_SCHEMES:
        raise ValueError(f"full_scheme must be one of {FULL_SCHEMES}, got {cfg.full_scheme!r}")
    centre = cfg.full_proximal_centre
    if centre is None:
        return cfg.full_scheme
    if centre not in ("weighted_fit", "previous"):
        raise ValueError(f"full_proximal_centre must be weighted_fit, previous or None, got {centre!r}")
    if cfg.full_scheme not in ("descent", centre):
        raise ValueError(f"full_proximal_centre={centre!r} conflicts with full_scheme={cfg.full_scheme!r}; "
                         "set full_scheme only")
    return centre


def _check_full_model(model: EnsembleModel, cfg: EvaluationConfig) -> None:
    """Algorithm 1's limits: one member, a known reward, at most ``cfg.max_full_params`` parameters."""
    p = model.num_params_per_member()
    if model.num_members != 1:
        raise ValueError(f"Algorithm 1 (full) needs a one-member model, got {model.num_members} members")
    if model.config.learn_reward:
        raise ValueError("Algorithm 1 (full) supports models with a known reward (learn_reward=False)")
    if p > cfg.max_full_params:
        raise ValueError(
            f"Algorithm 1 (full) is limited to models with at most max_full_params={cfg.max_full_params} "
            f"parameters (LSDG solves a K x P system); this model has {p}. Use method='simplified'."
        )


def _refit_config(erm_model: EnsembleModel, cfg: EvaluationConfig) -> wmodels.EnsembleConfig:
    """The ERM model's config with the re-fits' learning rate and hold-out fraction (where set)."""
    refit_over = {}
    if cfg.refit_learning_rate is not None:
        refit_over["learning_rate"] = cfg.refit_learning_rate
    if cfg.refit_holdout_fraction is not None:
        refit_over["holdout_fraction"] = cfg.refit_holdout_fraction
    return dataclasses.replace(erm_model.config, **refit_over)


def _selected_index(cfg: EvaluationConfig, history: list) -> int:
    """The selected checkpoint: lowest weighted loss (best_loss) or the last."""
    if cfg.select == "best_loss":
        return int(np.argmin([h["weighted_loss"] for h in history]))
    return len(history) - 1


def _selected_result(cfg: EvaluationConfig, history: list, checkpoints: list, erm_model) -> EvaluationResult:
    """The result of the selected checkpoint (lowest weighted loss, or the last)."""
    sel = _selected_index(cfg, history)
    chosen, w_sel = checkpoints[sel]
    return EvaluationResult(
        method=cfg.method,
        model=chosen,
        estimate=history[sel]["estimate"],
        standard_error=history[sel]["standard_error"],
        selected_iteration=sel,
        history=history,
        config=cfg,
        weights=w_sel,
        erm_model=erm_model,
        checkpoint_models=[m for m, _ in checkpoints],
        checkpoint_weights=[w for _, w in checkpoints],
    )


def evaluate(
    key: jax.Array,
    data,
    policy: Policy,
    init_fn: InitialStateFn,
    *,
    config: Optional[EvaluationConfig] = None,
    model_config: Optional[wmodels.EnsembleConfig] = None,
    ratio_config: Optional[wratio.RatioConfig] = None,
    reward_fn: Optional[Callable] = None,
    termination_fn: Optional[TerminationFn] = None,
    erm_model: Optional[EnsembleModel] = None,
    start_model: Optional[EnsembleModel] = None,
    start_iteration: Optional[int] = None,
    action_bounds: Optional[tuple] = None,
    task: Optional[str] = None,
    progress: bool = False,
    **overrides,
) -> EvaluationResult:
    """Estimate eta^pi = E[sum_t gamma^t r_t] of ``policy`` from offline ``data`` (a Dataset).

    Args:
      key: PRNG key. data: offline Dataset. policy: JAX-traceable ``(obs, key) -> action``.
      init_fn: ``(key, n) -> (n, S)`` start states of the evaluation (rho).
      config: :class:`EvaluationConfig`; ``**overrides`` replace its fields.
      model_config: the dynamics model (default: the pendulum model when ``reward_fn`` is given,
        else the paper's D4RL ensemble).
      reward_fn: known reward ``(obs, actions) -> (B,)`` (then the model predicts delta s only).
      erm_model: a previously fitted ERM model to start from (skips the ERM fit; lets several
        methods share one ERM start, as in Fig. 1(b)).
      start_model: Algorithm 1 with ``full_start="simplified"``: Algorithm 2's returned model for the same
        key, data and ERM model (skips its iterations; ``method="simplified"``'s result is that model);
        ignored otherwise. start_iteration: that result's selected_iteration (its Monte-Carlo key is then
        the descent's, so a start the descent does not move keeps Algorithm 2's estimate exactly).
      action_bounds: optional (low, high) of the action space (scalars or (A,) arrays); ``task``
        only names them in messages. Before any fit the policy is called once on a few dataset states:
        actions of the wrong shape, non-finite actions and (with bounds) actions outside them
        raise ValueError.
    Returns:
      :class:`EvaluationResult`.
    """
    cfg = dataclasses.replace(config or EvaluationConfig(), **overrides)
    scheme = _check_config(cfg)
    check_policy_actions(policy, probe_states(data.observations), np.asarray(data.actions).shape[-1],
                         action_bounds, name=task)
    if model_config is None:
        model_config = (wmodels.pendulum_model_config() if reward_fn is not None
                        else wmodels.paper_d4rl_model_config())
    if model_config.learn_reward == (reward_fn is not None):
        raise ValueError("pass reward_fn exactly when the model does not learn the reward (learn_reward=False)")
    ratio_config = ratio_config or wratio.RatioConfig()
    # the data-relative divergence rule of every model rollout below (None factor: (-inf, inf))
    bounds = wrollout.divergence_bounds(data.observations, cfg.divergence_factor,
                                        next_observations=data.next_observations)
    k_erm, k_loop = jax.random.split(key)
    if erm_model is None:
        erm_model, erm_hist = wmodels.fit(k_erm, data, model_config, progress=progress, desc="ERM fit")
        erm_epochs = erm_hist.epochs
    else:
        erm_epochs = 0
    if cfg.method == "full":
        _check_full_model(erm_model, cfg)
    loop = WeightedLoop(cfg=cfg, data=data, x_off=data.inputs(), policy=policy, init_fn=init_fn, reward_fn=reward_fn,
                        termination_fn=termination_fn, bounds=bounds, ratio_config=ratio_config,
                        refit_cfg=_refit_config(erm_model, cfg), scheme=scheme)
    start_history = []
    if cfg.method == "full" and scheme == "descent" and cfg.alpha != 0.0 and cfg.full_start == "simplified":
        # Algorithm 1 from Algorithm 2's result: its iterations (the keys of method="simplified") unless given
        if start_model is None:
            alg2 = dataclasses.replace(loop, cfg=dataclasses.replace(cfg, method="simplified"))
            start_history, start_checkpoints = alg2.run(k_loop, erm_model, erm_epochs, progress)
            start_iteration = _selected_index(cfg, start_history)
            start_model = start_checkpoints[start_iteration][0]
        eval_key = None
        if start_iteration is not None:  # the Monte-Carlo key of Algorithm 2's selected checkpoint (WeightedLoop.run)
            eval_key = jax.random.split(jax.random.split(k_loop, cfg.num_iterations + 1)[int(start_iteration)], 5)[0]
        history, checkpoints = loop.run(jax.random.fold_in(k_loop, 1), start_model, 0, progress, eval_key=eval_key)
    else:
        history, checkpoints = loop.run(k_loop, erm_model, erm_epochs, progress)
    result = _selected_result(cfg, history, checkpoints, erm_model)
    result.start_history = start_history
    # called here, not in a helper: the warning names evaluate's caller (stacklevel)
    wrollout.warn_if_diverged(
        history[result.selected_iteration]["diverged_fraction"],
        f"the {cfg.eval_episodes} model episodes of the {cfg.method} estimate",
        cfg.divergence_factor, "EvaluationConfig.divergence_factor (a larger factor widens the box; None keeps only "
        "non-finite states and |s| > max_abs_state)")
    return result


def estimate_stationarity(key, data, model: EnsembleModel, policy: Policy, init_fn: InitialStateFn, *,
                          config: Optional[EvaluationConfig] = None, ratio_config: Optional[wratio.RatioConfig] = None,
                          reward_fn: Optional[Callable] = None, termination_fn: Optional[TerminationFn] = None,
                          **overrides) -> dict:
    """How stationary a one-member ``model`` is for the weighted loss, under fresh weights (any method's
    result, so the numbers compare; the same ``key`` for several models gives them common random numbers).

    With w (N,) from ``num_sim_samples`` draws of d^pi_theta and a density ratio fitted from scratch, and
    c (P,) from extended LSDG (``lsdg_*`` settings): returns dict(weighted_loss = L_hat(theta),
    objective = L_hat + R, grad_norm = ||grad weighted_nll(theta; w) - c|| (R included),
    grad_norm_unregularised = ||grad L_hat||, lsdg_coef_norm = ||c||, ess). ``config.method`` is ignored
    (the weights are w^alpha even for an ERM result); the model's own config is the fits' (for R)."""
    cfg = dataclasses.replace(config or EvaluationConfig(), method="full", **overrides)
    _check_config(cfg)
    _check_full_model(model, cfg)
    bounds = wrollout.divergence_bounds(data.observations, cfg.divergence_factor,
                                        next_observations=data.next_observations)
    loop = WeightedLoop(cfg=cfg, data=data, x_off=data.inputs(), policy=policy, init_fn=init_fn, reward_fn=reward_fn,
                        termination_fn=termination_fn, bounds=bounds, ratio_config=ratio_config or wratio.RatioConfig(),
                        refit_cfg=_refit_config(model, cfg))
    return loop.stationarity(model, key)


__all__ = [
    "FULL_SCHEMES", "METHODS", "EvaluationConfig", "EvaluationResult", "estimate_stationarity", "evaluate",
    "resolved_full_scheme",
    "full_proximal_coefficient", "lsdg_coefficient",  # Algorithm 1's coefficients, from wme.algorithms.full_surrogate
]
