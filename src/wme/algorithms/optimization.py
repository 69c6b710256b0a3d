"""Policy optimisation by weighted model estimation, EM style: Algorithm 3 (method.md [M12]; paper Sec. 5.2,
6.2), with the authors' D4RL settings (experiments.md [E0]) as defaults.

The objective (paper Eq. 3) J(theta, pi) = -eta_{P_theta}^pi + B' sqrt(L^pi(theta) - h_min) is
majorised at the current (theta_i, pi) by
    J_surr = -E_{d_{P_theta}^pi}[ r/(1-gamma) - b_hat (c_theta(s,a) - h_min) ] + const,
    b_hat  = B' / (2 sqrt(L_hat(theta_i; pi) - h_hat_min)),   h_hat_min = min_n -ln P_theta_i(s'_n|s_n,a_n),
and minimised alternately in theta (E-step) and pi (M-step). ``optimize`` runs, for
i = 0 .. num_iterations-1 (the paper: twice):

1. model: i = 0: theta_1 = ERM fit.  i >= 1: E-step (:func:`e_step`): simulate D_hat(theta_i, pi_i)
   (restart chain of d^pi_theta from the data's episode starts), fit the density ratio
   w = d_{theta_i}^{pi_i} / d^D on the offline (s, a), take w^alpha (clipped, mean 1) and re-fit
   theta warm-started from theta_i on the weighted NLL (paper Eq. 9 with a learned reward = Eq. 7).
   alpha = 0 runs the SAME code (ratio fit included); its weights are exactly ones, so it is the
   ERM re-fit warm-started from theta_i (MOPO-like baseline of Table 1).
   Before the re-fit b_hat(theta_i, pi_i) is logged.
2. c_hat: L2 regression of -ln P_theta_{i+1}(s'_n|s_n,a_n) on (s_n, a_n) (``wme.models.error_model``).
3. b_hat for (theta_{i+1}, pi_i): L_hat with the weights of (theta_{i+1}, pi_i) (a fresh simulation and
   a warm-started ratio fit; ``recompute_weights=False`` reuses the E-step weights); at i = 0 the
   weights are ones (pi_0 is only SAC's random initialisation and theta_1 is the ERM fit).
4. M-step (:func:`m_step`): SAC in the model MDP with the penalised reward
   r_tilde = clip(r_hat - (1-gamma) b_hat (c_hat(s,a) - h_hat_min), +-reward_clip), reward_clip =
   reward_clip_factor * max|r| of the data, sampling each minibatch half from the offline data and
   half from model rollouts. The whole loop (model rollouts + SAC updates) is one jitted
   ``lax.scan`` per chunk of ``eval_interval`` iterations; the host only evaluates and logs between
   chunks (real return in the gymnasium task, simulated return in the model: the Fig. 2 curves).
   The M-step of i >= 1 continues from the SAC state of the previous one.

Rollouts (``rollout_mode``): "episodes" (authors): ``num_envs`` model episodes from real initial states,
ended by the termination rule, divergence or ``max_episode_steps``; "branched" (MOPO): every
``branch_every`` iterations, ``branch_batch_size`` rollouts of ``branch_horizon`` steps from offline
states. Divergence (non-finite, a state outside the data's box of ``divergence_factor``
(``wme.rollout.divergence_bounds``), |s| > max_abs_state, |r_hat| > reward_clip) ends an episode;
the diverged step is not stored.

The driver, :func:`wme.algorithms.optimization_run.optimize`, runs this loop over a crash-safe,
resumable run directory (its layout is in that module's docstring).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.agents.sac import SACConfig, SACSpec, SACState, make_policy, make_update
from wme.models import error_model as werr
from wme.models.ensemble import EnsembleModel
from wme.models.error_model import ErrorModel, ErrorModelConfig
from wme.rundir import fault_point

ROLLOUT_MODES = ("episodes", "branched")
_SAC_METRICS = ("critic_loss", "q_mean", "actor_loss", "entropy", "alpha")


def _paper_sac() -> SACConfig:
    """SAC of the authors' M-step (experiments.md [E0]): 2 x 256, lr 1e-3, fixed temperature 0.2, tau 0.005, batch 512."""
    return SACConfig(hidden_sizes=(256, 256), actor_lr=1e-3, critic_lr=1e-3, alpha_lr=1e-3, gamma=0.995,
                     tau=0.005, batch_size=512, init_alpha=0.2, auto_alpha=False)


@dataclasses.dataclass(frozen=True)
class OptimizationConfig:
    """Algorithm 3 (method.md [M12]). Defaults: the authors' D4RL settings (experiments.md [E0] / 4.2); deviations
    are marked. Step counts of the M-step count *iterations*: one iteration = one model step of
    every rollout env (episodes mode) followed by ``updates_per_iteration`` SAC updates; with the
    default ``num_envs = 1`` this is the authors' "one update per model step"."""

    # ---- EM loop -------------------------------------------------------------------------
    num_iterations: int = 2
    """Iterations of the main loop (the paper runs it twice: ERM + M-step, E-step + M-step)."""
    alpha: float = 0.0
    """Power of the weight w^alpha in the E-step (0 = ERM re-fit, MOPO-like baseline; paper: 0.2)."""
    gamma: float = 0.995
    """Discount factor of d^pi, of the penalty factor (1-gamma) and of SAC (overrides sac.gamma)."""
    bprime: float = 0.01
    """B', scale of the penalty B' sqrt(L - h_min) (paper Eq. 3; authors: 0.01 for every dataset)."""
    penalty_coef: Optional[float] = None
    """If set, use this b instead of the formula b_hat = B' / (2 sqrt(L_hat - h_min)) (lets the
    authors' code variant, which computes b differently, be run with its value)."""
    penalty_one_minus_gamma: bool = True
    """Multiply the penalty by (1-gamma) as in method.md [M12] (the authors' D4RL code omits it: False)."""
    reward_clip_factor: float = 10.0
    """The penalised reward is clipped to +-factor * max|r| of the data; |r_hat| above it diverges."""

    # ---- dynamics model and E-step ------------------------------------------------------
    model: wmodels.EnsembleConfig = wmodels.EnsembleConfig()
    """Ensemble (authors: 7 members, 5 elites, 6 x 256 SiLU, lr 1e-3, batch 512, patience 5)."""
    refit_max_epochs: Optional[int] = None
    """Epoch cap of the warm-started E-step re-fit (None: model.max_epochs)."""
    refit_holdout_fraction: Optional[float] = None
    """Held-out fraction of the E-step re-fit (None: model.holdout_fraction; weights travel with rows)."""
    ratio_method: str = "mlp"
    """Density-ratio estimator of wme.ratio (authors: MLP classifier)."""
    ratio: wratio.RatioConfig = wratio.d4rl_ratio_config()
    """Ratio model (authors: MLP 4 x 256 tanh, lr 1e-4, weight decay 1e-4, batch 512, patience 5)."""
    log_weight_clip: float = 10.0
    """log w is clipped to [-clip, clip] before the power alpha and the renormalisation."""
    num_sim_samples: Optional[int] = None
    """Simulated (s, a) ~ d^pi_theta per ratio fit (None: N, the dataset size, as the authors)."""
    sim_num_chains: int = 200
    """Parallel restart chains of the simulation (authors: 200 episodes in parallel)."""
    sim_burn_in: Optional[int] = None
    """Unrecorded burn-in steps of the chains (None: smallest n with gamma^n <= 1e-3, which makes the
    samples exact draws of d^pi up to TV 1e-3; deviation: the authors record from the first step)."""
    recompute_weights: bool = True
    """Recompute the weights for (theta_{i+1}, pi_i) after the E-step for b_hat (method.md [M12]); False
    reuses the E-step weights (one simulation and ratio fit fewer)."""
    error_model: ErrorModelConfig = ErrorModelConfig()
    """c_hat regression (authors: MLP 4 x 256 tanh, lr 5e-3, on log(nll - h_min))."""

    # ---- M-step ---------------------------------------------------------------------------
    sac: SACConfig = _paper_sac()
    """SAC (authors: 2 x 256, lr 1e-3, fixed temperature 0.2, tau 0.005, batch 512); gamma is overridden."""
    rollout_mode: str = "episodes"
    """episodes: full model episodes from real initial states (authors); branched: MOPO-style."""
    num_envs: int = 1
    """episodes mode: model episodes run in parallel (one step each per iteration)."""
    max_episode_steps: int = 1000
    """episodes mode: time limit of a model episode (a truncation, not a terminal)."""
    branch_horizon: int = 5
    """branched mode: rollout length h (MOPO: 5)."""
    branch_batch_size: int = 50_000
    """branched mode: rollouts started per rollout round from offline states (MOPO: 50,000)."""
    branch_every: int = 1000
    """branched mode: iterations between rollout rounds (MOPO: 1000)."""
    real_ratio: Optional[float] = None
    """Fraction of each SAC minibatch from the offline data (None: 0.5 in episodes mode, the
    authors' half; 0.05 in branched mode, MOPO's). Offline rows keep their recorded reward (not
    penalised, as in MOPO) and terminal flags."""
    mstep_steps: int = 500_000
    """Iterations per M-step (authors: 500,000 model steps, one update each)."""
    learning_starts: int = 10_000
    """SAC updates start after this many iterations of each M-step (authors: 10,000)."""
    updates_per_iteration: int = 1
    """SAC gradient steps per iteration."""
    buffer_size: int = 1_000_000
    """Capacity of the model-rollout replay buffer (circular; fresh for each M-step; authors: 1M)."""
    warm_start_policy: bool = True
    """M-steps i >= 1 continue from the previous SAC state (actor, critics, optimisers)."""
    use_termination: bool = True
    """End simulated episodes by the task's termination rule (wme.envs.termination)."""
    divergence_factor: Optional[float] = wrollout.DEFAULT_DIVERGENCE_FACTOR
    """Data-relative divergence rule of every model rollout (E-step simulation, M-step episodes and
    branched rollouts, simulated-return evaluations; wme.rollout.divergence_bounds): a simulated state
    outside the data's per-dimension range [min_j, max_j] (observations and next_observations)
    widened by factor x (max_j - min_j) on each side diverges: the episode ends and the step is not
    stored / counted. None: only non-finite states, |s| > max_abs_state and |r_hat| > reward_clip."""
    max_abs_state: float = 1e10
    """A simulated state with a coordinate beyond this diverges (ends the episode), with divergence_factor too."""

    # ---- evaluation -----------------------------------------------------------------------
    eval_interval: int = 10_000
    """Iterations between evaluations; also the length of one jitted chunk (authors: 10,000)."""
    eval_episodes: int = 5
    """Real episodes per evaluation (authors: 5)."""
    sim_eval_episodes: int = 5
    """Model episodes per evaluation (authors: 5; undiscounted predicted reward r_hat)."""
    final_eval_episodes: int = 10
    """Real episodes of the final evaluation (summary's normalized_score)."""
    eval_max_episode_steps: int = 1000
    """Time limit of real and simulated evaluation episodes (D4RL: 1000)."""
    deterministic_eval: bool = True
    """Evaluate the mean action (tanh of the Gaussian mean) instead of sampling."""

    def __post_init__(self):
        pos = ("num_iterations", "sim_num_chains", "num_envs", "max_episode_steps", "branch_horizon",
               "branch_batch_size", "branch_every", "mstep_steps", "updates_per_iteration", "buffer_size",
               "eval_interval", "eval_episodes", "sim_eval_episodes", "final_eval_episodes",
               "eval_max_episode_steps")
        for name in pos:
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"OptimizationConfig.{name} must be a positive integer, got {v!r}")
        from wme.policy_checks import check_alpha_gamma

        check_alpha_gamma(self.alpha, self.gamma)
        if not self.bprime >= 0:
            raise ValueError(f"bprime must be >= 0, got {self.bprime}")
        if self.penalty_coef is not None and not self.penalty_coef >= 0:
            raise ValueError(f"penalty_coef must be >= 0 or None, got {self.penalty_coef}")
        if not self.reward_clip_factor > 0:
            raise ValueError(f"reward_clip_factor must be > 0, got {self.reward_clip_factor}")
        if self.rollout_mode not in ROLLOUT_MODES:
            raise ValueError(f"rollout_mode must be one of {ROLLOUT_MODES}, got {self.rollout_mode!r}")
        if self.ratio_method not in wratio.METHODS:
            raise ValueError(f"ratio_method must be one of {wratio.METHODS}, got {self.ratio_method!r}")
        if self.real_ratio is not None and not 0.0 <= self.real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1] or None, got {self.real_ratio}")
        if self.learning_starts < 0:
            raise ValueError(f"learning_starts must be >= 0, got {self.learning_starts}")
        if self.num_sim_samples is not None and self.num_sim_samples < 2:
            raise ValueError(f"num_sim_samples must be >= 2 or None, got {self.num_sim_samples}")
        if self.sim_burn_in is not None and self.sim_burn_in < 0:
            raise ValueError(f"sim_burn_in must be >= 0 or None, got {self.sim_burn_in}")
        if self.refit_max_epochs is not None and self.refit_max_epochs < 1:
            raise ValueError(f"refit_max_epochs must be >= 1 or None, got {self.refit_max_epochs}")
        per_round = self.num_envs if self.rollout_mode == "episodes" else self.branch_batch_size * self.branch_horizon
        if self.buffer_size < per_round:
            raise ValueError(
                f"buffer_size ({self.buffer_size}) must hold one rollout round ({per_round} transitions); "
                "raise buffer_size or lower num_envs / branch_batch_size")
        if not self.model.learn_reward:
            raise ValueError("Algorithm 3 on D4RL data needs a model that learns the reward (model.learn_reward=True)")

    @property
    def resolved_real_ratio(self) -> float:
        """real_ratio with its mode-dependent default."""
        if self.real_ratio is not None:
            return float(self.real_ratio)
        return 0.5 if self.rollout_mode == "episodes" else 0.05

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))


# ----------------------------------------------------------------------------------------------
# presets
# ----------------------------------------------------------------------------------------------


def _smoke(**kw) -> OptimizationConfig:
    base = dict(
        model=wmodels.EnsembleConfig(num_members=2, num_elites=2, hidden_sizes=(32, 32), batch_size=128,
                                     max_epochs=6, patience=2, epochs_per_chunk=3),
        refit_max_epochs=3,
        ratio=wratio.RatioConfig(hidden_sizes=(16, 16), batch_size=64, max_epochs=3, patience=2, epochs_per_chunk=3),
        num_sim_samples=400, sim_num_chains=40, sim_burn_in=10,
        error_model=ErrorModelConfig(hidden_sizes=(32, 32), learning_rate=1e-3, batch_size=128, max_epochs=6,
                                     patience=2, epochs_per_chunk=3),
        sac=SACConfig(hidden_sizes=(32, 32), actor_lr=1e-3, critic_lr=1e-3, gamma=0.995, batch_size=64,
                      init_alpha=0.2, auto_alpha=False),
        num_envs=4, max_episode_steps=100, mstep_steps=120, learning_starts=20, eval_interval=60,
        buffer_size=2000, eval_episodes=1, sim_eval_episodes=2, final_eval_episodes=2, eval_max_episode_steps=100,
    )
    base.update(kw)
    return OptimizationConfig(**base)


def _cpu(**kw) -> OptimizationConfig:
    base = dict(
        model=wmodels.EnsembleConfig(num_members=5, num_elites=3, hidden_sizes=(200, 200, 200, 200),
                                     batch_size=512, max_epochs=15),
        refit_max_epochs=4,
        ratio=wratio.d4rl_ratio_config(hidden_sizes=(128, 128), learning_rate=1e-3, max_epochs=20),
        num_sim_samples=50_000,
        error_model=ErrorModelConfig(hidden_sizes=(128, 128), learning_rate=1e-3, max_epochs=30),
        sac=dataclasses.replace(_paper_sac(), batch_size=256),
        mstep_steps=40_000, learning_starts=2_000, eval_interval=5_000, buffer_size=200_000,
    )
    base.update(kw)
    return OptimizationConfig(**base)


def _paper(**kw) -> OptimizationConfig:
    return OptimizationConfig(**kw)


PRESETS: dict[str, Callable[..., OptimizationConfig]] = {"smoke": _smoke, "cpu": _cpu, "paper": _paper}


def optimization_preset(name: str, **overrides) -> OptimizationConfig:
    """Named settings of Algorithm 3.

    - ``smoke``: seconds (tests): 2 x (32, 32) members, a 120-iteration M-step with 4 envs.
    - ``cpu``: one run in about 15 minutes on 2 CPU cores for a 200k-transition dataset
      (the budget: 2 x 40,000 SAC steps of batch 256, i.e. 8% of the paper's 1M; 5 members
      (3 elites) of 4 x 200 SiLU with batch 512, ERM capped at 15 epochs and each E-step re-fit at
      4; 50,000 simulated samples per ratio fit; evaluation every 5,000 steps).
    - ``paper``: the authors' D4RL settings (experiments.md [E0]): 7 x (6 x 256) ensemble, 2 x 500,000 SAC
      steps of batch 512, evaluation every 10,000 steps (GPU scale).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown optimization preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name](**overrides)


# ----------------------------------------------------------------------------------------------
# the penalised reward (method.md [M12])
# ----------------------------------------------------------------------------------------------


def penalty_coefficient(b: float, gamma: float, one_minus_gamma: bool = True) -> float:
    """The factor k of r_tilde = r_hat - k (c_hat - h_min): (1-gamma) b (method.md [M12]) or b (authors' D4RL code)."""
    return float(b) * ((1.0 - float(gamma)) if one_minus_gamma else 1.0)


def penalized_reward(r_hat, c_hat, *, b_hat, h_min, gamma, reward_clip, one_minus_gamma: bool = True):
    """r_tilde = clip(r_hat - (1-gamma) b_hat (c_hat - h_min), -reward_clip, reward_clip) (method.md [M12]).

    r_hat, c_hat: (B,) predicted rewards and error estimates c_hat(s, a). Without
    ``one_minus_gamma`` the factor (1-gamma) is dropped. Works on numpy and JAX arrays.
    """
    k = b_hat * ((1.0 - gamma) if one_minus_gamma else 1.0)
    return _clipped_penalty(r_hat, c_hat - h_min, k, reward_clip)


def _clipped_penalty(r_hat, err, coef, reward_clip):
    """clip(r_hat - coef * err, -reward_clip, reward_clip)."""
    xp = jnp if any(isinstance(v, jax.Array) for v in (r_hat, err, coef, reward_clip)) else np
    return xp.clip(r_hat - coef * err, -reward_clip, reward_clip)


# ----------------------------------------------------------------------------------------------
# simulation of d^pi_theta and the E-step
# ----------------------------------------------------------------------------------------------


def _uniform_rows(init_obs):
    """init_fn(key, n) drawing rows of init_obs (M, S) uniformly (the empirical rho)."""

    def init_fn(key, n):
        return init_obs[jax.random.randint(key, (n,), 0, init_obs.shape[0])]

    return init_fn


def data_state_bounds(data, config: OptimizationConfig) -> tuple[jax.Array, jax.Array]:
    """(low (S,), high (S,)) float32 of the data-relative divergence rule of ``data``'s model rollouts:
    ``wme.rollout.divergence_bounds(observations, config.divergence_factor, next_observations=...)``
    ((-inf, inf) when the factor is None); passed to the jitted rollouts as traced arrays."""
    low, high = wrollout.divergence_bounds(data.observations, config.divergence_factor,
                                           next_observations=data.next_observations)
    return jnp.asarray(low), jnp.asarray(high)


def _bounds_or_unbounded(state_bounds, obs_dim: int) -> tuple[jax.Array, jax.Array]:
    """``state_bounds`` as two float32 (S,) arrays; None: (-inf, inf)."""
    if state_bounds is None:
        inf = jnp.full((obs_dim,), jnp.inf, jnp.float32)
        return -inf, inf
    low, high = (jnp.asarray(b, jnp.float32) for b in state_bounds)
    if low.shape != (obs_dim,) or high.shape != (obs_dim,):
        raise ValueError(f"state_bounds must be two arrays of shape ({obs_dim},), got {low.shape} and {high.shape}")
    return low, high


@functools.partial(jax.jit, static_argnames=("spec", "termination_fn", "gamma", "num_chains", "num_steps", "burn_in"))
def _simulate(model, actor_params, init_obs, key, low, high, max_abs_state, max_abs_reward, *, spec, termination_fn,
              gamma, num_chains, num_steps, burn_in):
    cs = wrollout.restart_chain(
        key, wmodels.make_step_fn(model), make_policy(spec, actor_params), _uniform_rows(init_obs), gamma=gamma,
        num_chains=num_chains, num_steps=num_steps, burn_in=burn_in, termination_fn=termination_fn,
        max_abs_state=max_abs_state, max_abs_reward=max_abs_reward, state_bounds=(low, high))
    flat = cs.flatten()
    return jnp.concatenate([flat.obs, flat.actions], axis=1)


def simulate_state_actions(key, model: EnsembleModel, actor_params, spec: SACSpec, init_obs, config: OptimizationConfig,
                           *, num_samples: int, termination_fn=None, reward_clip: float = np.inf,
                           state_bounds=None) -> np.ndarray:
    """(num_samples, S + A) samples of d^pi_theta: ``config.sim_num_chains`` restart chains of the
    stochastic policy in the model from rows of ``init_obs`` (M, S) (method.md [M2]), after
    ``config.sim_burn_in`` steps, recorded until num_samples states are collected.

    A diverged step restarts its chain: ``state_bounds`` = (low (S,), high (S,)) of the divergence
    rule (:func:`estimate_weights` passes :func:`data_state_bounds` of the data; None: only
    non-finite states, |s| > config.max_abs_state and |r_hat| > reward_clip)."""
    burn = wrollout.default_burn_in(config.gamma) if config.sim_burn_in is None else int(config.sim_burn_in)
    chains = int(min(config.sim_num_chains, num_samples))
    steps = int(math.ceil(num_samples / chains))
    init_obs = jnp.asarray(init_obs, jnp.float32)
    low, high = _bounds_or_unbounded(state_bounds, init_obs.shape[1])
    x = _simulate(model, actor_params, init_obs, key, low, high, jnp.float32(config.max_abs_state),
                  jnp.float32(reward_clip), spec=spec, termination_fn=termination_fn, gamma=float(config.gamma),
                  num_chains=chains, num_steps=steps, burn_in=burn)
    return np.asarray(x)[:num_samples]


def estimate_weights(key, model: EnsembleModel, actor_params, spec: SACSpec, data, init_obs,
                     config: OptimizationConfig, *, termination_fn=None, reward_clip: float = np.inf,
                     ratio_init=None) -> tuple[np.ndarray, Any, dict]:
    """w^alpha on the offline rows for (theta, pi) (method.md [M8], 3.6): simulate D_hat(theta, pi), fit the
    ratio d^pi_theta / d^D on (s, a), clip log w, power alpha, renormalise to mean 1.

    Returns (weights (N,), fitted ratio estimator, info). alpha = 0 gives exactly ones (same path).
    ``key`` is split into (simulation key, ratio key).
    """
    k_sim, k_ratio = jax.random.split(key)
    x_off = data.inputs()
    n_sim = int(config.num_sim_samples or data.size)
    x_sim = simulate_state_actions(k_sim, model, actor_params, spec, init_obs, config, num_samples=n_sim,
                                   termination_fn=termination_fn, reward_clip=reward_clip,
                                   state_bounds=data_state_bounds(data, config))
    est = wratio.fit(x_off, x_sim, config.ratio_method, key=k_ratio, config=config.ratio, init=ratio_init)
    w = np.asarray(wratio.compute_weights(est, x_off, alpha=config.alpha,
                                          clip=(-config.log_weight_clip, config.log_weight_clip)), np.float32)
    info = {"ess_fraction": float(wratio.effective_sample_size(w)) / len(w), "max_weight": float(w.max()),
            "min_weight": float(w.min()), "num_sim_samples": n_sim}
    return w, est, info


def refit_model_config(config: OptimizationConfig, model_config: wmodels.EnsembleConfig) -> wmodels.EnsembleConfig:
    """The ensemble config of the E-step re-fit: ``model_config`` with ``refit_holdout_fraction``."""
    if config.refit_holdout_fraction is None:
        return model_config
    return dataclasses.replace(model_config, holdout_fraction=config.refit_holdout_fraction)


@dataclasses.dataclass
class EStepResult:
    """Output of :func:`e_step`: the re-fitted model theta_{i+1}, the weights w^alpha (N,) of
    (theta_i, pi_i), the ratio estimator, the fit history and diagnostics."""

    model: EnsembleModel
    weights: np.ndarray
    ratio: Any
    history: wmodels.FitHistory
    info: dict


def e_step(key, model: EnsembleModel, actor_params, spec: SACSpec, data, init_obs, config: OptimizationConfig, *,
           termination_fn=None, reward_clip: float = np.inf, ratio_init=None) -> EStepResult:
    """E-step of Algorithm 3 (method.md [M12], paper Eq. 9 with a learned reward = the weighted NLL of Eq. 7).

    ``key`` is split into (weights key, fit key): weights = :func:`estimate_weights` of
    (model = theta_i, pi_i); theta_{i+1} = ``wmodels.fit(fit key, data, refit_model_config(config,
    model.config), weights=w, init=model, max_epochs=config.refit_max_epochs)``. With alpha = 0
    the weights are exactly ones, so theta_{i+1} is bit-exactly the ERM re-fit warm-started from theta_i.
    """
    k_w, k_fit = jax.random.split(key)
    w, est, info = estimate_weights(k_w, model, actor_params, spec, data, init_obs, config,
                                    termination_fn=termination_fn, reward_clip=reward_clip, ratio_init=ratio_init)
    fault_point("estep")  # between the weights and the weighted re-fit
    new_model, hist = wmodels.fit(k_fit, data, refit_model_config(config, model.config), weights=w, init=model,
                                  max_epochs=config.refit_max_epochs)
    return EStepResult(new_model, w, est, hist, info)


# ----------------------------------------------------------------------------------------------
# the M-step: model rollouts + SAC updates, scan-fused
# ----------------------------------------------------------------------------------------------


class MStepCarry(NamedTuple):
    """State of the jitted M-step loop (P = num_envs, C = buffer_size)."""

    sac: SACState
    buffer: dict
    """observations (C, S), actions (C, A), rewards (C,) penalised, next_observations (C, S), dones (C,)."""
    ptr: jax.Array
    size: jax.Array
    env_obs: jax.Array
    """(P, S) current states of the model episodes."""
    env_t: jax.Array
    """(P,) steps taken in the current episodes."""
    env_return: jax.Array
    """(P,) running sum of r_hat of the current episodes."""
    env_penalized: jax.Array
    """(P,) running sum of r_tilde of the current episodes."""
    it: jax.Array
    """() iterations done in this M-step."""
    key: jax.Array


class MStepInputs(NamedTuple):
    """Arrays the M-step loop reads (passed as arguments, so a new model does not recompile)."""

    model: EnsembleModel
    error_model: ErrorModel
    coef: jax.Array
    """() k of r_tilde = r_hat - k (c_hat - h_min)."""
    reward_clip: jax.Array
    """() clip of r_tilde and divergence threshold of |r_hat|."""
    max_abs_state: jax.Array
    """() divergence threshold of |s|."""
    state_low: jax.Array
    """(S,) lower end of the data-relative divergence box (:func:`data_state_bounds`; -inf: none)."""
    state_high: jax.Array
    """(S,) upper end of that box (+inf: none)."""
    data: dict
    """offline observations (N, S), actions, rewards (N,), next_observations, dones (N,)."""
    init_obs: jax.Array
    """(M, S) episode starts of the data (the empirical rho)."""


@dataclasses.dataclass(frozen=True)
class _Static:
    spec: SACSpec
    mode: str
    num_envs: int
    max_episode_steps: int
    branch_horizon: int
    branch_batch_size: int
    branch_every: int
    learning_starts: int
    updates_per_iteration: int
    n_real: int
    n_model: int
    termination_fn: Optional[Callable]


def _insert(buffer, ptr, size, trans: dict, valid):
    """Write the valid rows of ``trans`` (M, ...) contiguously at ptr (circular); invalid rows are dropped
    (scattered to the out-of-range index C with mode="drop")."""
    cap = buffer["rewards"].shape[0]
    v = valid.astype(jnp.int32)
    pos = (ptr + jnp.cumsum(v) - 1) % cap
    idx = jnp.where(valid, pos, cap)
    buffer = {k: buffer[k].at[idx].set(trans[k].astype(buffer[k].dtype), mode="drop") for k in buffer}
    n = jnp.sum(v)
    return buffer, (ptr + n) % cap, jnp.minimum(size + n, cap)


def model_env_step(key, env_obs, env_t, *, step_fn, policy, penalty_fn, coef, reward_clip, init_fn,
                   max_episode_steps, termination_fn=None, max_abs_state=1e10, state_bounds=None):
    """One step of P model episodes with the penalised reward, termination, divergence and resets.

    Args:
      env_obs (P, S), env_t (P,) int: current states and episode step counts.
      step_fn / policy: the model and the (stochastic) policy; penalty_fn(obs, act) -> (P,) c_hat - h_min.
      coef, reward_clip: r_tilde = clip(r_hat - coef * penalty, +-reward_clip); |r_hat| > reward_clip diverges.
      init_fn(key, n): fresh start states for ended episodes.
      max_abs_state, state_bounds: the divergence rule (wme.rollout.branched_rollout): a next state with
        |s| > max_abs_state or outside state_bounds = (low (S,), high (S,)) diverges (None: no box).
    Returns (transition dict with observations, actions, rewards (r_tilde), next_observations, dones
    (terminated), raw_rewards (r_hat); valid (P,) = not diverged; next env_obs; next env_t; events dict
    of (P,) bools terminated / diverged / truncated / ended and step lengths).
    A terminated step is stored with done = 1; a truncated one (max_episode_steps) with done = 0; a
    diverged one is not stored (valid False). Ended episodes restart from init_fn.
    """
    k_step, k_reset = jax.random.split(key)
    ro = wrollout.branched_rollout(k_step, step_fn, policy, env_obs, horizon=1, termination_fn=termination_fn,
                                   max_abs_state=max_abs_state, max_abs_reward=reward_clip, state_bounds=state_bounds)
    obs, act, r_hat, nxt = ro.obs[0], ro.actions[0], ro.rewards[0], ro.next_obs[0]
    term, div, valid = ro.terminals[0], ro.diverged[0], ro.valid[0]
    pen = _clipped_penalty(r_hat, penalty_fn(obs, act), coef, reward_clip)
    t1 = env_t + 1
    trunc = (t1 >= max_episode_steps) & ~term & ~div
    ended = term | div | trunc
    fresh = init_fn(k_reset, env_obs.shape[0]).astype(env_obs.dtype)
    new_obs = jnp.where(ended[:, None], fresh, nxt)
    new_t = jnp.where(ended, 0, t1)
    trans = {"observations": obs, "actions": act, "rewards": pen, "next_observations": nxt,
             "dones": term.astype(jnp.float32), "raw_rewards": r_hat}
    events = {"terminated": term, "diverged": div, "truncated": trunc, "ended": ended,
              "length": jnp.where(div, env_t, t1)}
    return trans, valid, new_obs, new_t, events


def _zero_metrics():
    return {k: jnp.zeros((), jnp.float32) for k in _SAC_METRICS}


@functools.lru_cache(maxsize=16)
def _chunk_fn(static: _Static, length: int):
    """Jitted ``run(carry, inputs) -> (carry, per-iteration stats)`` of ``length`` M-step iterations."""
    spec = static.spec
    update = make_update(spec)

    def sample(key, data, buffer, size):
        k_r, k_m = jax.random.split(key)
        parts = []
        if static.n_real:
            ir = jax.random.randint(k_r, (static.n_real,), 0, data["rewards"].shape[0])
            parts.append({k: data[k][ir] for k in data})
        if static.n_model:
            im = jax.random.randint(k_m, (static.n_model,), 0, jnp.maximum(size, 1))
            parts.append({k: buffer[k][im] for k in buffer})
        return {k: jnp.concatenate([p[k] for p in parts], axis=0) for k in parts[0]}

    def iteration(carry: MStepCarry, inp: MStepInputs):
        key, k_roll, k_upd = jax.random.split(carry.key, 3)
        policy = make_policy(spec, carry.sac.actor_params)
        step_fn = wmodels.make_step_fn(inp.model)
        penalty_fn = functools.partial(werr.error_penalty, inp.error_model)
        zero = jnp.zeros((), jnp.float32)
        if static.mode == "episodes":
            trans, valid, env_obs, env_t, ev = model_env_step(
                k_roll, carry.env_obs, carry.env_t, step_fn=step_fn, policy=policy, penalty_fn=penalty_fn,
                coef=inp.coef, reward_clip=inp.reward_clip, init_fn=_uniform_rows(inp.init_obs),
                max_episode_steps=static.max_episode_steps, termination_fn=static.termination_fn,
                max_abs_state=inp.max_abs_state, state_bounds=(inp.state_low, inp.state_high))
            raw = trans.pop("raw_rewards")
            ret = carry.env_return + jnp.where(valid, raw, 0.0)
            pret = carry.env_penalized + jnp.where(valid, trans["rewards"], 0.0)
            ended = ev["ended"]
            buffer, ptr, size = _insert(carry.buffer, carry.ptr, carry.size, trans, valid)
            stats = {
                "transitions": jnp.sum(valid.astype(jnp.float32)),
                "reward_sum": jnp.sum(jnp.where(valid, trans["rewards"], 0.0)),
                "raw_reward_sum": jnp.sum(jnp.where(valid, raw, 0.0)),
                "episodes": jnp.sum(ended.astype(jnp.float32)),
                "episode_return_sum": jnp.sum(jnp.where(ended, ret, 0.0)),
                "episode_penalized_sum": jnp.sum(jnp.where(ended, pret, 0.0)),
                "episode_length_sum": jnp.sum(jnp.where(ended, ev["length"], 0).astype(jnp.float32)),
                "terminated": jnp.sum(ev["terminated"].astype(jnp.float32)),
                "diverged": jnp.sum(ev["diverged"].astype(jnp.float32)),
            }
            env = dict(env_obs=env_obs, env_t=env_t, env_return=jnp.where(ended, 0.0, ret),
                       env_penalized=jnp.where(ended, 0.0, pret))
        else:
            def rollout(args):
                buffer, ptr, size, k = args
                k_start, k_ro = jax.random.split(k)
                starts = inp.data["observations"][
                    jax.random.randint(k_start, (static.branch_batch_size,), 0, inp.data["rewards"].shape[0])]
                ro = wrollout.branched_rollout(k_ro, step_fn, policy, starts, horizon=static.branch_horizon,
                                               termination_fn=static.termination_fn,
                                               max_abs_state=inp.max_abs_state, max_abs_reward=inp.reward_clip,
                                               state_bounds=(inp.state_low, inp.state_high))
                flat = ro.flatten()
                pen = _clipped_penalty(flat.rewards, penalty_fn(flat.obs, flat.actions), inp.coef, inp.reward_clip)
                trans = {"observations": flat.obs, "actions": flat.actions, "rewards": pen,
                         "next_observations": flat.next_obs, "dones": flat.terminals.astype(jnp.float32)}
                buffer, ptr, size = _insert(buffer, ptr, size, trans, flat.valid)
                v = flat.valid
                st = {"transitions": jnp.sum(v.astype(jnp.float32)), "reward_sum": jnp.sum(jnp.where(v, pen, 0.0)),
                      "raw_reward_sum": jnp.sum(jnp.where(v, flat.rewards, 0.0)),
                      "terminated": jnp.sum(flat.terminals.astype(jnp.float32)),
                      "diverged": jnp.sum(flat.diverged.astype(jnp.float32))}
                return buffer, ptr, size, st

            def no_rollout(args):
                buffer, ptr, size, _ = args
                return buffer, ptr, size, {k: zero for k in ("transitions", "reward_sum", "raw_reward_sum",
                                                             "terminated", "diverged")}

            buffer, ptr, size, st = jax.lax.cond(carry.it % static.branch_every == 0, rollout, no_rollout,
                                                 (carry.buffer, carry.ptr, carry.size, k_roll))
            stats = dict(st, episodes=zero, episode_return_sum=zero, episode_penalized_sum=zero,
                         episode_length_sum=zero)
            env = dict(env_obs=carry.env_obs, env_t=carry.env_t, env_return=carry.env_return,
                       env_penalized=carry.env_penalized)

        def do_updates(args):
            sac, k = args

            def one(s, kk):
                k_s, k_u = jax.random.split(kk)
                return update(s, sample(k_s, inp.data, buffer, size), k_u)

            sac, m = jax.lax.scan(one, sac, jax.random.split(k, static.updates_per_iteration))
            return sac, {name: jnp.mean(m[name]) for name in _SAC_METRICS}

        def skip_updates(args):
            return args[0], _zero_metrics()

        can = carry.it >= static.learning_starts
        sac, metrics = jax.lax.cond(can, do_updates, skip_updates, (carry.sac, k_upd))
        stats.update(metrics)
        stats["updated"] = can.astype(jnp.float32)
        new = MStepCarry(sac=sac, buffer=buffer, ptr=ptr, size=size, it=carry.it + 1, key=key, **env)
        return new, stats

    @jax.jit
    def run(carry, inp):
        return jax.lax.scan(lambda c, _: iteration(c, inp), carry, None, length=length)

    return run


def init_mstep_carry(key, sac_state: SACState, spec: SACSpec, init_obs, config: OptimizationConfig) -> MStepCarry:
    """Fresh buffer and model episodes (started from init_obs rows) around ``sac_state``."""
    k_env, k_loop = jax.random.split(key)
    cap, s, a = int(config.buffer_size), spec.obs_dim, spec.action_dim
    buffer = {"observations": jnp.zeros((cap, s), jnp.float32), "actions": jnp.zeros((cap, a), jnp.float32),
              "rewards": jnp.zeros((cap,), jnp.float32), "next_observations": jnp.zeros((cap, s), jnp.float32),
              "dones": jnp.zeros((cap,), jnp.float32)}
    p = int(config.num_envs)
    env_obs = _uniform_rows(jnp.asarray(init_obs, jnp.float32))(k_env, p)
    return MStepCarry(sac=sac_state, buffer=buffer, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32),
                      env_obs=env_obs, env_t=jnp.zeros((p,), jnp.int32), env_return=jnp.zeros((p,), jnp.float32),
                      env_penalized=jnp.zeros((p,), jnp.float32), it=jnp.zeros((), jnp.int32), key=k_loop)


def _static_for(spec: SACSpec, config: OptimizationConfig, termination_fn) -> _Static:
    batch = int(spec.config.batch_size)
    n_real = int(round(config.resolved_real_ratio * batch))
    return _Static(spec=spec, mode=config.rollout_mode, num_envs=int(config.num_envs),
                   max_episode_steps=int(config.max_episode_steps), branch_horizon=int(config.branch_horizon),
                   branch_batch_size=int(config.branch_batch_size), branch_every=int(config.branch_every),
                   learning_starts=int(config.learning_starts), updates_per_iteration=int(config.updates_per_iteration),
                   n_real=n_real, n_model=batch - n_real, termination_fn=termination_fn)


@functools.lru_cache(maxsize=16)
def _sim_eval_fn(spec: SACSpec, num_episodes: int, horizon: int, gamma: float, termination_fn, deterministic: bool):
    @jax.jit
    def run(model, actor_params, init_obs, key, low, high, max_abs_state, reward_clip):
        _, info = wrollout.discounted_returns(
            key, wmodels.make_step_fn(model), make_policy(spec, actor_params, deterministic=deterministic),
            _uniform_rows(init_obs), gamma=gamma, horizon=horizon, num_episodes=num_episodes,
            termination_fn=termination_fn, max_abs_state=max_abs_state, max_abs_reward=reward_clip,
            state_bounds=(low, high))
        return info["undiscounted_returns"], info["lengths"], info["diverged"]

    return run


def simulated_returns(key, model, actor_params, spec, init_obs, config: OptimizationConfig, *, termination_fn=None,
                      reward_clip=np.inf, state_bounds=None, return_diverged: bool = False):
    """Undiscounted predicted-reward returns of ``config.sim_eval_episodes`` model episodes from
    init_obs rows (at most eval_max_episode_steps steps): (n,) numpy; with ``return_diverged`` the pair
    (returns (n,), diverged (n,) bool). An episode ends, without that step's reward, when it diverges:
    ``state_bounds`` = (low (S,), high (S,)) (:func:`m_step` passes :func:`data_state_bounds`; None:
    no box), |s| > config.max_abs_state or |r_hat| > reward_clip."""
    fn = _sim_eval_fn(spec, int(config.sim_eval_episodes), int(config.eval_max_episode_steps), float(config.gamma),
                      termination_fn, bool(config.deterministic_eval))
    init_obs = jnp.asarray(init_obs, jnp.float32)
    low, high = _bounds_or_unbounded(state_bounds, init_obs.shape[1])
    r, _, div = fn(model, actor_params, init_obs, key, low, high, jnp.float32(config.max_abs_state),
                   jnp.float32(reward_clip))
    return (np.asarray(r), np.asarray(div)) if return_diverged else np.asarray(r)


def real_returns(task: str, actor_params, spec: SACSpec, config: OptimizationConfig, episodes: int, seed: int) -> dict:
    """``wme.eval.evaluate_policy_returns`` in the gymnasium task (GYM_IDS[task])."""
    from wme.eval import GYM_IDS, evaluate_policy_returns

    policy = make_policy(spec, actor_params, deterministic=config.deterministic_eval)
    return evaluate_policy_returns(GYM_IDS[task], policy, episodes=int(episodes), seed=int(seed),
                                   gamma=float(config.gamma), max_episode_steps=int(config.eval_max_episode_steps))


@dataclasses.dataclass
class MStepResult:
    """Output of :func:`m_step`: final SAC state, the evaluation curve (one dict per evaluation point
    with step, real_return, real_return_std, real_normalized, simulated_return,
    simulated_diverged_fraction, episode_diverged_fraction, chunk statistics)."""

    sac_state: SACState
    curve: list
    seconds: float


def _summarize_chunk(ys) -> dict:
    y = {k: np.asarray(v, np.float64) for k, v in ys.items()}
    upd = y["updated"]
    out = {"updates": float(upd.sum() * 1.0)}
    for k in _SAC_METRICS:
        out[k] = float((y[k] * upd).sum() / upd.sum()) if upd.sum() > 0 else None
    trans = y["transitions"].sum()
    out["transitions"] = float(trans)
    out["penalized_reward_mean"] = float(y["reward_sum"].sum() / trans) if trans else None
    out["model_reward_mean"] = float(y["raw_reward_sum"].sum() / trans) if trans else None
    eps = y["episodes"].sum()
    out["episodes"] = float(eps)
    out["episode_return_mean"] = float(y["episode_return_sum"].sum() / eps) if eps else None
    out["episode_penalized_return_mean"] = float(y["episode_penalized_sum"].sum() / eps) if eps else None
    out["episode_length_mean"] = float(y["episode_length_sum"].sum() / eps) if eps else None
    out["terminated"] = float(y["terminated"].sum())
    out["diverged"] = float(y["diverged"].sum())
    return out


def m_step(key, sac_state: SACState, spec: SACSpec, model: EnsembleModel, error_model: ErrorModel, coef: float,
           data, task: Optional[str], config: OptimizationConfig, *, termination_fn=None, reward_clip: float,
           eval_seed: int = 0, on_eval: Optional[Callable[[dict], None]] = None, progress: bool = False,
           desc: str = "M-step", resume_from: Optional[tuple] = None,
           on_chunk: Optional[Callable[[MStepCarry, list], None]] = None) -> MStepResult:
    """M-step of Algorithm 3 (method.md [M12]): ``config.mstep_steps`` iterations of model rollouts + SAC
    updates with r_tilde = clip(r_hat - coef (c_hat - h_min), +-reward_clip), run as jitted lax.scan
    chunks of ``eval_interval`` iterations. After each chunk the deterministic policy is evaluated
    in the real task (``task``; None skips it) and in the model; ``on_eval(point)`` is called with
    each evaluation point. ``key`` is split into (loop key, evaluation key).

    Checkpoints: ``on_chunk(carry, curve)`` is called after each chunk and its evaluation (the
    driver publishes them); ``resume_from=(carry, curve)`` continues after such a checkpoint
    (the carry restored into the structure of :func:`init_mstep_carry`), which gives exactly the
    result of the uninterrupted M-step: the carry holds every random key, the evaluations' keys
    are ``fold_in(k_eval, n)`` with n = len(curve) and the real-task evaluations use ``eval_seed``.

    Divergence: every model rollout uses :func:`data_state_bounds` of ``data`` (config.divergence_factor).
    Each evaluation point records ``simulated_diverged_fraction`` (of its sim_eval_episodes model
    episodes) and, in episodes mode, ``episode_diverged_fraction`` (diverged / ended training episodes
    of the chunk; None without ended episodes). Above 5 % over the whole M-step a RuntimeWarning is raised.
    """
    k_loop, k_eval = jax.random.split(key)
    static = _static_for(spec, config, termination_fn)
    carry = init_mstep_carry(k_loop, sac_state, spec, data.initial_observations, config)
    d = {"observations": jnp.asarray(data.observations), "actions": jnp.asarray(data.actions),
         "rewards": jnp.asarray(data.rewards), "next_observations": jnp.asarray(data.next_observations),
         "dones": jnp.asarray(data.terminals.astype(np.float32))}
    init_obs = jnp.asarray(data.initial_observations, jnp.float32)
    low, high = data_state_bounds(data, config)
    inp = MStepInputs(model=model, error_model=error_model, coef=jnp.float32(coef),
                      reward_clip=jnp.float32(reward_clip), max_abs_state=jnp.float32(config.max_abs_state),
                      state_low=low, state_high=high, data=d, init_obs=init_obs)
    total = int(config.mstep_steps)
    done, curve, n_eval = 0, [], 0
    if resume_from is not None:
        carry, curve = resume_from
        curve = list(curve)
        done, n_eval = (int(curve[-1]["step"]), len(curve)) if curve else (0, 0)
    t0 = time.perf_counter()
    bar = tqdm(total=total, initial=done, desc=desc, disable=not progress, leave=False)
    while done < total:
        length = min(int(config.eval_interval), total - done)
        tc = time.perf_counter()
        carry, ys = _chunk_fn(static, length)(carry, inp)
        fault_point("mstep_chunk")  # a kill here loses this chunk: the resume redoes it
        stats = _summarize_chunk(jax.device_get(ys))
        chunk_s = time.perf_counter() - tc
        done += length
        bar.update(length)
        te = time.perf_counter()
        params = carry.sac.actor_params
        sim, sim_div = simulated_returns(jax.random.fold_in(k_eval, n_eval), model, params, spec, init_obs, config,
                                         termination_fn=termination_fn, reward_clip=reward_clip,
                                         state_bounds=(low, high), return_diverged=True)
        point = {"step": done, "simulated_return": float(sim.mean()), "simulated_return_std": float(sim.std()),
                 "simulated_diverged_fraction": wrollout.diverged_fraction(sim_div)}
        if task is not None:
            real = real_returns(task, params, spec, config, config.eval_episodes, eval_seed)
            point.update(real_return=real["mean"], real_return_std=real["std"],
                         real_normalized=real.get("normalized_mean"))
        else:
            point.update(real_return=None, real_return_std=None, real_normalized=None)
        point.update(stats, chunk_seconds=chunk_s, eval_seconds=time.perf_counter() - te,
                     iterations_per_second=length / max(chunk_s, 1e-9),
                     episode_diverged_fraction=stats["diverged"] / stats["episodes"] if stats["episodes"] else None)
        n_eval += 1
        curve.append(point)
        if on_eval is not None:
            on_eval(point)
        if on_chunk is not None:
            on_chunk(carry, curve)
        bar.set_postfix(real=f"{point['real_return'] or float('nan'):.1f}", sim=f"{point['simulated_return']:.1f}")
    bar.close()
    how = "OptimizationConfig.divergence_factor (larger widens the box; None: only non-finite / |s| > max_abs_state)"
    sim_fr = [p["simulated_diverged_fraction"] for p in curve if p.get("simulated_diverged_fraction") is not None]
    if sim_fr:
        wrollout.warn_if_diverged(float(np.mean(sim_fr)), f"{desc}'s simulated-return evaluation episodes",
                                  config.divergence_factor, how)
    n_ep = sum(p.get("episodes") or 0.0 for p in curve)
    if config.rollout_mode == "episodes" and n_ep:
        wrollout.warn_if_diverged(sum(p.get("diverged") or 0.0 for p in curve) / n_ep,
                                  f"{desc}'s ended model training episodes", config.divergence_factor, how)
    return MStepResult(sac_state=carry.sac, curve=curve, seconds=time.perf_counter() - t0)


__all__ = [
    "EStepResult", "MStepCarry", "MStepInputs", "MStepResult", "OptimizationConfig", "PRESETS",
    "ROLLOUT_MODES", "data_state_bounds", "e_step", "estimate_weights", "init_mstep_carry", "m_step", "model_env_step",
    "optimization_preset", "penalized_reward", "penalty_coefficient", "real_returns", "refit_model_config",
    "simulate_state_actions", "simulated_returns",
]
