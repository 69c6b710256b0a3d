"""A fitted dynamics ensemble as an environment: :class:`ModelEnv` (``gymnasium.Env``, e.g. for
Stable-Baselines3) and :class:`FunctionalModelEnv` (pure JAX ``reset`` / ``step``; vmapped for
N episodes at once). Both are re-exported lazily as ``wme.envs.ModelEnv`` / ``wme.envs.FunctionalModelEnv``.

Layering: the package imports ``wme.models``, ``wme.rollout``, ``wme.eval`` and ``wme.data``, so it sits
above ``wme.rollout`` (docs/architecture.md), not inside ``wme.envs`` (a low layer imported by
``wme.agents``); ``wme.envs.__getattr__`` imports it on first use only.

One step from state s with action a (a clipped to the action box, as MuJoCo's ctrlrange does),
with (s', r_hat) ~ P_theta(. | s, a) (``wme.models.step``: a uniformly random elite member):

- reward   r = clip(r_hat - coef * (c_hat(s, a) - h_min), -reward_clip, reward_clip)
  (the penalised reward r_tilde of Algorithm 3, method.md [M12]; coef = 0 and no error model:
  r = clip(r_hat, +-reward_clip), by default r = r_hat);
- diverged when s', r_hat or a has a non-finite entry, s' leaves the box
  ``state_bounds`` = (low (S,), high (S,)) (``wme.rollout.divergence_bounds`` of the data in
  :meth:`ModelEnv.from_run`) intersected with |s'| <= max_abs_state, or |r_hat| > max_abs_reward
  (the rule of ``wme.rollout``). A diverged step ends the episode with ``terminated=True``,
  reward 0 and the observation left at s: like ``wme.rollout.discounted_returns`` it earns no
  further reward, i.e. it is absorbing with value 0 (a ``truncated`` end would make an agent
  bootstrap from a state the model cannot predict). ``info["diverged"]`` tells it apart;
- terminated when the task's rule fires on s' (``wme.envs.termination``; never when diverged),
  ``info["terminated_by_rule"]``; the step keeps its reward and s';
- truncated when the episode reaches ``max_episode_steps`` steps without ending otherwise.

Start states are drawn uniformly from ``init_obs`` (a dataset's episode starts, the empirical rho).

Vector form: :class:`FunctionalModelEnv` rather than a ``gymnasium.vector.VectorEnv``. Its
``reset(key)`` / ``step(state, action, key)`` are pure, so N episodes are ``jax.vmap`` of one
(one compiled call for all N, with per-episode keys) and a JAX agent (``wme.agents.sac``) can fuse
env and updates into one ``lax.scan`` with no host round-trip per step, which a VectorEnv forces;
SB3 builds its own vectorisation (``DummyVecEnv``) over :class:`ModelEnv` anyway. ``autoreset=True``
restarts ended episodes inside ``step`` (``info["final_obs"]`` keeps the last state).

Modules: :mod:`~wme.model_env.functional` (the pure-JAX env and its step rule),
:mod:`~wme.model_env.gym_env` (the gymnasium wrapper), :mod:`~wme.model_env.from_run` (loading a run
directory's model, dataset, task and settings).
"""

from wme.model_env.from_run import task_action_bounds
from wme.model_env.functional import FunctionalModelEnv, ModelEnvState
from wme.model_env.gym_env import ModelEnv, _jit_reset, _jit_step  # noqa: F401  (the jitted calls: tests)

__all__ = ["FunctionalModelEnv", "ModelEnv", "ModelEnvState", "task_action_bounds"]
