"""Algorithm 3's settings: :class:`OptimizationConfig` (defaults = the authors' D4RL settings,
experiments.md [E0]) and the named presets smoke / cpu / paper."""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Annotated, Callable, Literal, Optional

import tyro

from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.agents.sac import SACConfig
from wme.models.error_model import ErrorModelConfig

RolloutMode = Literal["episodes", "branched"]
StartStates = Literal["data", "task"]
ModelEpisodeStarts = Literal["initial", "offline"]
PenaltyFormula = Literal["paper", "authors"]
ROLLOUT_MODES, START_STATES = typing.get_args(RolloutMode), typing.get_args(StartStates)
MODEL_EPISODE_STARTS, PENALTY_FORMULAS = typing.get_args(ModelEpisodeStarts), typing.get_args(PenaltyFormula)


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
    """Power of the weight w^alpha in the E-step (paper: 0.2). 0: the MOPO-like baseline: the E-step is
    skipped (no simulation, no ratio fit, no re-fit) and the ERM model and its c_hat are kept, as the
    paper's remark (the E-step is then ERM) and the authors' code (it reloads the ERM model) do."""
    gamma: float = 0.995
    """Discount factor of d^pi, of the penalty factor (1-gamma) and of SAC (overrides sac.gamma)."""
    bprime: float = 0.01
    """B', scale of the penalty B' sqrt(L - h_min) (paper Eq. 3; authors: 0.01 for every dataset)."""
    penalty_formula: PenaltyFormula = "authors"
    """How b_hat is computed from the data at every model stage (weights w_n: those of L_hat, i.e. w^alpha
    of mean 1; ones at iteration 0 and for alpha = 0). "authors" (the authors' D4RL code, experiments.md
    [E0]): b = 0.5 B' / (sum_n w_n (nll_n - h_min))^(1/4), applied without (1-gamma); "paper" (method.md
    [M12]): b = B' / (2 sqrt(L_hat - h_min)), L_hat = mean_n w_n nll_n, applied with (1-gamma)."""
    penalty_coef: Optional[float] = None
    """If set, use this b instead of the formula of ``penalty_formula`` (the formulas are still recorded)."""
    penalty_one_minus_gamma: Optional[bool] = None
    """Multiply b by (1-gamma) in r_tilde (method.md [M12]). None: as the formula is applied (paper: True,
    authors: False); True is refused with the authors' formula (their code applies it without (1-gamma));
    False with the paper's formula is the mix the authors' code variant used before."""
    reward_clip_factor: float = 10.0
    """The penalised reward is clipped to +-factor * max|r| of the data; |r_hat| above it diverges."""

    # ---- dynamics model and E-step ------------------------------------------------------
    model: wmodels.EnsembleConfig = wmodels.EnsembleConfig()
    """Ensemble (authors: 7 members, 5 elites, 6 x 256 SiLU, lr 1e-3, batch 512, patience 5)."""
    refit_max_epochs: Optional[int] = None
    """Epoch cap of the warm-started E-step re-fit (None: model.max_epochs)."""
    refit_holdout_fraction: Optional[float] = None
    """Held-out fraction of the E-step re-fit (None: model.holdout_fraction; weights travel with rows). The
    re-fit draws its own random hold-out (its key is not the ERM fit's), as the authors' code does."""
    refit_stopping: Optional[Literal["best", "authors"]] = None
    """Early-stopping rule of the E-step re-fit (None: model.stopping; ``wme.models.EnsembleConfig.stopping``).
    "authors": the authors' patience rule with the last parameters kept, capped at ``refit_max_epochs``."""
    ratio_method: wratio.RatioMethod = "mlp"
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
    error_model: Annotated[ErrorModelConfig, tyro.conf.arg(name="error")] = ErrorModelConfig()
    """c_hat regression (authors: MLP 4 x 256 tanh, lr 5e-3, on log(nll - h_min))."""

    # ---- M-step ---------------------------------------------------------------------------
    sac: SACConfig = _paper_sac()
    """SAC (authors: 2 x 256, lr 1e-3, fixed temperature 0.2, tau 0.005, batch 512); gamma is overridden."""
    rollout_mode: RolloutMode = "episodes"
    """episodes: full model episodes from real initial states (authors); branched: MOPO-style."""
    num_envs: int = 1
    """episodes mode: model episodes run in parallel (one step each per iteration)."""
    max_episode_steps: int = 1000
    """episodes mode: time limit of a model episode (a truncation, not a terminal)."""
    model_episode_starts: ModelEpisodeStarts = "initial"
    """episodes mode, M-step training episodes only: where a model episode (re)starts. "initial": the start
    states of ``start_states`` (the authors: real initial states, so every episode is rolled up to
    ``max_episode_steps`` from the start). "offline": a uniformly drawn offline state s_n (any row of the data),
    so with a short ``max_episode_steps`` H each episode is an H-step branch from the data's states, as in
    MBPO's branched rollouts (Janner et al., NeurIPS 2019), and the model's error compounds over at most H
    steps. The E-step's simulation and the simulated-return evaluations keep ``start_states``."""
    branch_horizon: int = 5
    """branched mode: rollout length h (MOPO: 5)."""
    branch_batch_size: int = 50_000
    """branched mode: rollouts started per rollout round from offline states (MOPO: 50,000)."""
    branch_every: int = 1000
    """branched mode: iterations between rollout rounds (MOPO: 1000)."""
    real_ratio: Optional[float] = None
    """Fraction of each SAC minibatch from the offline data (None: 0.5 in episodes mode, the
    authors' half; 0.05 in branched mode, MOPO's). Offline rows keep their terminal flags; their
    reward: see ``penalise_offline_rows``."""
    penalise_offline_rows: bool = True
    """Offline rows in SAC minibatches carry the penalised reward clip(r_n - k (nll_n - h_min), +-reward_clip)
    with the model rows' k, h_min and clip, nll_n = -ln P_theta(s'_n, r_n | s_n, a_n) of the M-step's model
    (computed once per M-step), as the authors' code does (their ReplayMemory2: r - b (nll - min nll),
    clipped). False: the recorded reward r_n (MOPO)."""
    mstep_steps: int = 500_000
    """Iterations per M-step (authors: 500,000 model steps, one update each)."""
    learning_starts: int = 10_000
    """SAC updates start after this many iterations of each M-step (authors: 10,000)."""
    uniform_warmup: bool = True
    """Before ``learning_starts``, an M-step that starts from a fresh SAC state (the first one; every one
    with warm_start_policy=False) acts uniformly at random in the action box, as the authors' code does
    (start_steps = 10,000 in the first M-step, 0 in the second); later warm-started M-steps act with their
    policy from the first step. False: the (untrained) policy acts from the first step."""
    updates_per_iteration: int = 1
    """SAC gradient steps per iteration."""
    buffer_size: int = 1_000_000
    """Capacity of the model-rollout replay buffer (circular; fresh for each M-step; authors: 1M)."""
    warm_start_policy: bool = True
    """M-steps i >= 1 continue from the previous SAC state (actor, critics, optimisers)."""
    restart_mstep_state: bool = False
    """With ``warm_start_policy``: every M-step i >= 1 keeps the actor and the critics but starts its target
    critics at the first M-step's initial critic parameters (a random initialisation) and its optimiser
    states (and update counter) fresh, as the authors' code does (each M-step is a new process that loads
    only the actor and the critic, re-seeded like the first). False: all of the SAC state carries over."""
    start_states: StartStates = "data"
    """Start states of every model episode (E-step simulation, M-step episodes, simulated returns): "data":
    the dataset's episode starts (the authors' D4RL code: real initial states); "task": a fixed sample of
    :data:`~wme.envs.start_states.TASK_START_SAMPLES` states from the task's own start
    distribution, where wme has it in closed form (the pendulum: (pi, 0) + N(0, 0.5^2), the pendulum
    study's and the real evaluation's; random-torque logs start anywhere in th in [-2pi, 4pi])."""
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
    halt_factor: Optional[float] = None
    """episodes mode, M-step only: a model step whose next state leaves the data box widened by this factor
    (``wme.rollout.divergence_bounds``; 0: the data's own per-dimension range) or diverges is stored as a
    *terminal* transition with reward ``halt_reward`` and the episode ends: leaving the data's support is
    treated like a fall (MOReL's absorbing HALT state, Kidambi et al., NeurIPS 2020, with the data box in
    place of its ensemble-disagreement detector). None (the authors): such an episode just ends, the
    diverged step is not stored, and nothing tells SAC that going there was bad."""
    halt_disagreement_quantile: Optional[float] = None
    """episodes mode, M-step only: a model step also halts (as with ``halt_factor``) where the elites'
    disagreement d(s, a) (``wme.models.elite_disagreement``: the largest distance between two elites'
    normalised means) exceeds this quantile of d over the offline rows, computed once per M-step with its
    model (1.0: the data's largest; MOReL's unknown-state detector, Kidambi et al., NeurIPS 2020). None: off."""
    halt_reward: Optional[float] = None
    """Reward of a halting step (None: the minimum reward of the offline data)."""
    bc_weight: float = 0.0
    """M-step: weight w of a behaviour-cloning term in SAC's actor loss on the offline rows of each minibatch,
    L_pi + w sg(mean |Q|) mean ((mu(s_n) - a_n) / scale)^2 (``wme.agents.sac.losses.make_losses``; TD3+BC's
    objective, Fujimoto & Gu, NeurIPS 2021, whose alpha = 2.5 is w = 0.4). It keeps the policy near the
    data's actions where the model cannot be trusted. 0 (the authors, the paper): off. Needs real_ratio > 0."""
    cql_weight: float = 0.0
    """M-step: weight beta of a conservative term in SAC's critic loss, beta sum_j [mean Q_j(s, a~pi) over the
    minibatch's model rows - mean Q_j(s, a) over its offline rows] (``wme.agents.sac.losses.make_losses``;
    COMBO's regulariser, Yu et al., NeurIPS 2021, with mu = pi): Q is pushed down where the policy acts in
    model states and up on the data's own actions, so model states whose error the ensemble does not see are
    worth no more than the data unless the Bellman targets say so. 0 (the authors, the paper): off. Needs
    0 < real_ratio < 1 (both kinds of rows in every minibatch)."""

    reload_elites: Literal["validated", "first"] = "validated"
    """Elites of the previous model theta_i at the start of iterations i >= 1. "validated": those chosen on
    the hold-out. "first" (an ablation, never a default): members 0 .. num_elites - 1, as in the authors'
    code, which saves no elite indices, so a reloaded model uses its first members: with alpha = 0 (theta_i
    kept) they give h_min, b_hat, the offline rows' penalty and the M-step's rollouts (c_hat is kept); with
    alpha > 0 they simulate the E-step's weights, and the re-fit picks its own elites."""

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
        if self.penalty_formula not in PENALTY_FORMULAS:
            raise ValueError(f"penalty_formula must be one of {PENALTY_FORMULAS}, got {self.penalty_formula!r}")
        if self.penalty_formula == "authors" and self.penalty_one_minus_gamma:
            raise ValueError("penalty_one_minus_gamma=True does not go with penalty_formula='authors' (the "
                             "authors' b is applied without (1-gamma)); use penalty_formula='paper' or leave it None")
        if not self.reward_clip_factor > 0:
            raise ValueError(f"reward_clip_factor must be > 0, got {self.reward_clip_factor}")
        if self.rollout_mode not in ROLLOUT_MODES:
            raise ValueError(f"rollout_mode must be one of {ROLLOUT_MODES}, got {self.rollout_mode!r}")
        if not (math.isfinite(self.bc_weight) and self.bc_weight >= 0):
            raise ValueError(f"bc_weight must be a finite number >= 0, got {self.bc_weight!r}")
        if self.bc_weight > 0 and self.resolved_real_ratio <= 0:
            raise ValueError("bc_weight > 0 needs offline rows in the SAC minibatches (real_ratio > 0)")
        if not (math.isfinite(self.cql_weight) and self.cql_weight >= 0):
            raise ValueError(f"cql_weight must be a finite number >= 0, got {self.cql_weight!r}")
        if self.cql_weight > 0 and not 0 < self.resolved_real_ratio < 1:
            raise ValueError("cql_weight > 0 needs offline and model rows in the SAC minibatches "
                             f"(0 < real_ratio < 1), got real_ratio {self.resolved_real_ratio}")
        if self.model_episode_starts not in MODEL_EPISODE_STARTS:
            raise ValueError(f"model_episode_starts must be one of {MODEL_EPISODE_STARTS}, "
                             f"got {self.model_episode_starts!r}")
        if self.model_episode_starts != "initial" and self.rollout_mode != "episodes":
            raise ValueError("model_episode_starts applies to rollout_mode='episodes' only (branched rollouts "
                             "always start from offline states); leave it 'initial'")
        if self.start_states not in START_STATES:
            raise ValueError(f"start_states must be one of {START_STATES}, got {self.start_states!r}")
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
        if self.refit_stopping not in (None, "best", "authors"):
            raise ValueError(f"refit_stopping must be None, best or authors, got {self.refit_stopping!r}")
        if self.reload_elites not in ("validated", "first"):
            raise ValueError(f"reload_elites must be validated or first, got {self.reload_elites!r}")
        if self.restart_mstep_state and not self.warm_start_policy:
            raise ValueError("restart_mstep_state applies to warm-started M-steps (warm_start_policy=True)")
        if self.refit_max_epochs is not None and self.refit_max_epochs < 1:
            raise ValueError(f"refit_max_epochs must be >= 1 or None, got {self.refit_max_epochs}")
        if self.halt_factor is not None:
            if not (math.isfinite(self.halt_factor) and self.halt_factor >= 0):
                raise ValueError(f"halt_factor must be a finite number >= 0 or None, got {self.halt_factor!r}")
            if self.rollout_mode != "episodes":
                raise ValueError("halt_factor applies to the model episodes of rollout_mode='episodes' only; with "
                                 "rollout_mode='branched' set halt_factor=None (CLI: --halt-factor None)")
        if self.halt_disagreement_quantile is not None:
            if not 0.0 < self.halt_disagreement_quantile <= 1.0:
                raise ValueError("halt_disagreement_quantile must be in (0, 1] or None, got "
                                 f"{self.halt_disagreement_quantile!r}")
            if self.rollout_mode != "episodes":
                raise ValueError("halt_disagreement_quantile applies to rollout_mode='episodes' only")
        if self.halt_reward is not None and not math.isfinite(self.halt_reward):
            raise ValueError(f"halt_reward must be finite or None, got {self.halt_reward!r}")
        per_round = self.num_envs if self.rollout_mode == "episodes" else self.branch_batch_size * self.branch_horizon
        if self.buffer_size < per_round:
            raise ValueError(
                f"buffer_size ({self.buffer_size}) must hold one rollout round ({per_round} transitions); "
                "raise buffer_size or lower num_envs / branch_batch_size")

    @property
    def resolved_real_ratio(self) -> float:
        """real_ratio with its mode-dependent default."""
        if self.real_ratio is not None:
            return float(self.real_ratio)
        return 0.5 if self.rollout_mode == "episodes" else 0.05

    @property
    def resolved_penalty_one_minus_gamma(self) -> bool:
        """penalty_one_minus_gamma with its formula-dependent default (paper: True, authors: False)."""
        if self.penalty_one_minus_gamma is not None:
            return bool(self.penalty_one_minus_gamma)
        return self.penalty_formula == "paper"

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
        sac=dataclasses.replace(_paper_sac(), hidden_sizes=(128, 128), batch_size=128),
        mstep_steps=120_000, learning_starts=2_000, eval_interval=10_000, buffer_size=200_000,
        halt_factor=1.0, real_ratio=0.9, bc_weight=0.4,
    )
    base.update(kw)
    return OptimizationConfig(**base)


def _paper(**kw) -> OptimizationConfig:
    return OptimizationConfig(**kw)


AUTHORS_MAX_EPOCHS = 200
"""The ``authors`` preset's epoch cap of the ERM fit and of each E-step re-fit (the authors: 10,000)."""


def _authors(**kw) -> OptimizationConfig:
    model = wmodels.EnsembleConfig(stopping="authors", weight_decay_scale="authors", max_epochs=AUTHORS_MAX_EPOCHS,
                                   max_holdout=10**9, normalize_targets=False, precision="float32")
    base = dict(
        model=model, refit_max_epochs=AUTHORS_MAX_EPOCHS, restart_mstep_state=True,
        ratio=wratio.d4rl_ratio_config(max_epochs=100, precision="float32"),
        error_model=ErrorModelConfig(precision="float32"),
        sac=dataclasses.replace(_paper_sac(), precision="float32"),
        divergence_factor=None, sim_burn_in=0,
        mstep_steps=120_000, buffer_size=200_000,
    )
    base.update(kw)
    return OptimizationConfig(**base)


PRESETS: dict[str, Callable[..., OptimizationConfig]] = {"smoke": _smoke, "cpu": _cpu, "paper": _paper,
                                                         "authors": _authors}


def optimization_preset(name: str, **overrides) -> OptimizationConfig:
    """Named settings of Algorithm 3.

    - ``smoke``: seconds (tests): 2 x (32, 32) members, a 120-iteration M-step with 4 envs.
    - ``cpu``: 2 x 120,000 SAC steps of a 2 x 128 SAC at batch 128 (24 % of the paper's 1M steps; 2 x 128
      at batch 128, not the paper's 2 x 256 at 512: on the 2-core AMD VM it runs 230-470 M-step iterations
      per second on one core against 55-120 for 2 x 256 at batch 128, and learns hopper-medium as well,
      docs/experiments.md [E2] probes 2, 3 and 10); 5 members (3 elites) of 4 x 200 SiLU with batch 512, ERM
      capped at 15 epochs and each E-step re-fit at 4; 50,000 simulated samples per ratio fit; evaluation
      every 10,000 steps; model episodes halt where they leave the divergence box (``halt_factor`` 1.0: the
      step is stored as a terminal with the data's minimum reward, MOReL's HALT state; the authors' code just
      ends such an episode; docs/experiments.md [E2] probes 12-17: one seed, whose differences are within
      what the thread count alone changes, so the 5-seed grid decides); SAC minibatches 90 % offline rows
      (``real_ratio`` 0.9, the authors: 0.5) with TD3+BC's behaviour-cloning term on them (``bc_weight`` 0.4,
      TD3+BC's alpha 2.5): with the authors' half the policy exploits the walker2d-medium model's compounding
      bias and ends far below its data (5 seeds x 2 alphas, 10 of 10 runs); whether the tenth of model rows
      helps against all-offline minibatches is not decided (two seeds: ahead in both M-steps' means on both,
      the finals split; docs/experiments.md [E2] probes 26-29). One run takes 15-20
      minutes on about one core beside another (walker2d-medium, alpha 0; docs/results.md).
    - ``paper``: the authors' D4RL settings (experiments.md [E0]): 7 x (6 x 256) ensemble, 2 x 500,000 SAC
      steps of batch 512, evaluation every 10,000 steps (GPU scale).
    - ``authors``: the authors' D4RL code (numahha/wmopo ``d4rl_experiments/``, docs/choices.md) in every
      respect this machine allows, at 2 x 120,000 M-step steps (their 2 x 500,000): 7 members (5 elites) of
      6 x 256 SiLU, float32, raw targets, their weight-decay normalisation; ERM and every E-step re-fit run to
      their patience rule (a fresh random 10 % hold-out, the last parameters kept, elites by the last epoch),
      capped at :data:`AUTHORS_MAX_EPOCHS` epochs (theirs: 10,000); the ratio fit capped at 100 epochs; their
      SAC (2 x 256, batch 512, half of every minibatch offline rows, no behaviour cloning, no HALT state),
      their penalty (b = 0.5 B' / (sum w (nll - h_min))^(1/4), no (1-gamma), offline rows penalised), their
      divergence rule (non-finite, |s| > 1e10, |r_hat| > 10 max|r|) and simulation (recorded from the first
      step), and their M-step restart (target critics re-initialised, optimisers fresh).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown optimization preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name](**overrides)
