

"""Policy optimisation by weighted model estimation, EM style: Algorithm 3 (method.md [M12]; paper Sec. 5.2,
6.2), with the authors' D4RL settings (experiments.md [E0]) as defaults.

The objective (paper Eq. 3) J(theta, pi) = -eta_{P_theta}^pi + B' sqrt(L^pi(theta) - h_min) is
majorised at the current (theta_i, pi) by
    J_surr = -E_{d_{P_theta}^pi}[ r/(1-gamma) - b_hat (c_theta(s,a) - h_min) ] + const,
    b_hat  = B' / (2 sqrt(L_hat(theta_i; pi) - h_hat_min)),   h_hat_min = min_n -ln P_theta_i(s'_n|s_n,a_n),
(``penalty_formula="paper"``; the presets use the authors' code's b = 0.5 B' / (sum_n w_n (nll_n - h_min))^(1/4)
without the (1 - gamma) factor, ``penalty_formula="authors"``, docs/choices.md) and minimised alternately in theta (E-step) and pi (M-step). ``optimize`` runs, for
i = 0 .. num_iterations-1 (the paper: twice):

1. model: i = 0: theta_1 = ERM fit.  i >= 1: E-step (:func:`e_step`): simulate D_hat(theta_i, pi_i)
   (restart chain of d^pi_theta from the data's episode starts), fit the density ratio
   w = d_{theta_i}^{pi_i} / d^D on the offline (s, a), take w^alpha (clipped, mean 1) and re-fit
   theta warm-started from theta_i on the weighted NLL (paper Eq. 9 with a learned reward = Eq. 7).
   alpha = 0 (the paper's remark, the authors' code) skips the E-step: no simulation, ratio fit or
   re-fit; the ERM model and its c_hat are kept (MOPO-like baseline of Table 1).
   Before the re-fit b_hat(theta_i, pi_i) is logged.
2. c_hat: L2 regression of -ln P_theta_{i+1}(s'_n|s_n,a_n) on (s_n, a_n) (``wme.models.error_model``).
3. b_hat for (theta_{i+1}, pi_i): L_hat with the weights of (theta_{i+1}, pi_i) (a fresh simulation and
   a warm-started ratio fit; ``recompute_weights=False`` reuses the E-step weights); at i = 0 the
   weights are ones (pi_0 is only SAC's random initialisation and theta_1 is the ERM fit).
4. M-step (:func:`m_step`): SAC in the model MDP with the penalised reward
   r_tilde = clip(r_hat - k (c_hat(s,a) - h_hat_min), +-reward_clip), k = (1-gamma) b_hat or b_hat,
   reward_clip = reward_clip_factor * max|r| of the data, sampling each minibatch half from the
   offline data (penalised by k (nll_n - h_hat_min) too, ``penalise_offline_rows``, as the authors) and
   half from model rollouts; before ``learning_starts`` the first M-step acts uniformly at random. The whole loop (model rollouts + SAC updates) is one jitted
   ``lax.scan`` per chunk of ``eval_interval`` iterations; the host only evaluates and logs between
   chunks (real return in the gymnasium task, simulated return in the model: the Fig. 2 curves).
   The M-step of i >= 1 continues from the SAC state of the previous one.

Rollouts (``rollout_mode``): "episodes" (authors): ``num_envs`` model episodes from real initial states,
ended by the termination rule, divergence or ``max_episode_steps``; "branched" (MOPO): every
``branch_every`` iterations, ``branch_batch_size`` rollouts of ``branch_horizon`` steps from offline
states. Divergence (non-finite, a state outside the data's box of ``divergence_factor``
(``wme.rollout.divergence_bounds``), |s| > max_abs_state, |r_hat| > reward_clip) ends an episode;
the diverged step is not stored.

Modules: ``config`` (OptimizationConfig, presets), ``penalty`` (r_tilde), ``simulation`` (d^pi_theta
restart chains, divergence box), ``estep``, ``mstep``, ``returns`` (real and simulated returns, Fig. 2),
``run_directory`` (the crash-safe run directory) and ``loop`` (:func:`optimize`: the EM loop over it;
the directory layout is in ``run_directory``'s docstring).
"""

from wme.algorithms.optimization.config import (
    PENALTY_FORMULAS,
    PRESETS,
    ROLLOUT_MODES,
    OptimizationConfig,
    optimization_preset,
)
from wme.algorithms.optimization.estep import EStepResult, e_step, estimate_weights, refit_model_config
from wme.algorithms.optimization.loop import OptimizationResult, optimize
from wme.algorithms.optimization.mstep import (
    MStepCarry,
    MStepInputs,
    MStepResult,
    init_mstep_carry,
    m_step,
    model_env_step,
)
from wme.algorithms.optimization.penalty import (
    b_hat_authors,
    b_hat_paper,
    offline_rewards,
    penalized_reward,
    penalty_coefficient,
    penalty_scale,
)
from wme.algorithms.optimization.returns import plot_curves, real_returns, simulated_evaluation, simulated_returns
from wme.algorithms.optimization.run_directory import dataset_sha256
from wme.algorithms.optimization.simulation import data_state_bounds, simulate_sac_state_actions

__all__ = [
    "PENALTY_FORMULAS", "b_hat_authors", "b_hat_paper", "offline_rewards", "penalty_scale", "simulated_evaluation",
    "EStepResult", "MStepCarry", "MStepInputs", "MStepResult", "OptimizationConfig", "OptimizationResult", "PRESETS",
    "ROLLOUT_MODES", "data_state_bounds", "dataset_sha256", "e_step", "estimate_weights", "init_mstep_carry",
    "m_step", "model_env_step", "optimization_preset", "optimize", "penalized_reward", "penalty_coefficient",
    "plot_curves", "real_returns", "refit_model_config", "simulate_sac_state_actions", "simulated_returns",
]
