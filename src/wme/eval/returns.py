"""Real-environment evaluation of a policy: K episodes, undiscounted and discounted returns."""

from __future__ import annotations

import jax
import numpy as np


def run_episodes(env, act, episodes: int, seed: int, gamma: float = 0.99) -> dict:
    """Run ``episodes`` episodes of ``act(obs (S,) numpy, episode, t) -> action`` in ``env``.

    Episode i is reset with seed ``seed + i``. Returns a dict with per-episode
    ``returns`` (undiscounted), ``discounted_returns`` (sum_t gamma^t r_t), ``lengths``,
    and their means / standard deviations.
    """
    returns, disc, lengths = [], [], []
    for i in range(int(episodes)):
        obs, _ = env.reset(seed=int(seed) + i)
        total, dsum, discount, t = 0.0, 0.0, 1.0, 0
        while True:
            obs, reward, terminated, truncated, _ = env.step(act(obs, i, t))
            total += float(reward)
            dsum += discount * float(reward)
            discount *= gamma
            t += 1
            if terminated or truncated:
                break
        returns.append(total)
        disc.append(dsum)
        lengths.append(t)
    r = np.asarray(returns)
    d = np.asarray(disc)
    return {
        "returns": r.tolist(),
        "discounted_returns": d.tolist(),
        "lengths": lengths,
        "mean": float(r.mean()),
        "std": float(r.std()),
        "standard_error": float(r.std(ddof=1) / np.sqrt(len(r))) if len(r) > 1 else float("nan"),
        "discounted_mean": float(d.mean()),
        "discounted_std": float(d.std()),
        "episodes": int(episodes),
        "gamma": float(gamma),
    }


PROBE_EPISODES = 3
"""First states of this many episodes on which evaluate_policy_returns checks the policy's actions."""


def _probe(env, act_jit, episodes: int, seed: int, env_id: str) -> None:
    """check_policy_actions on the reset states of episodes 0..episodes-1 (their own keys)."""
    from gymnasium.spaces import Box

    from wme.policy_checks import check_policy_actions

    space = env.action_space
    if not (isinstance(space, Box) and len(space.shape) == 1):
        return
    for i in range(int(episodes)):
        obs, _ = env.reset(seed=int(seed) + i)
        check_policy_actions(lambda o, _key: act_jit(o, i, 0), np.asarray(obs, np.float32), space.shape[0],
                             (space.low, space.high), name=env_id)


def evaluate_policy_returns(
    env_id_or_env,
    policy,
    episodes: int = 10,
    seed: int = 0,
    gamma: float = 0.99,
    max_episode_steps: int | None = 1000,
) -> dict:
    """Evaluate a JAX-traceable ``policy(obs (S,), key) -> action (A,)`` in a real env.

    ``env_id_or_env`` is a gymnasium id (made with ``max_episode_steps``) or an env.
    The policy is jitted once; episode i uses env seed ``seed + i`` and the key
    ``fold_in(PRNGKey(seed), i)`` split per step. Adds ``normalized_mean`` when the
    env is one of the D4RL tasks.

    Before the episodes, the policy is called on the first states of the first few episodes:
    for a Box action space, actions of a shape other than the space's, non-finite actions and
    actions outside its bounds raise ValueError (refused: MuJoCo would clamp the control but
    charge the control cost of the unclipped action).
    """
    import gymnasium as gym

    from wme.eval.scores import REFERENCE_RETURNS, normalized_score

    own = isinstance(env_id_or_env, str)
    if own:
        kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
        env = gym.make(env_id_or_env, **kwargs)
    else:
        env = env_id_or_env
    base = jax.random.PRNGKey(seed)

    @jax.jit
    def act_jit(obs, episode, t):
        return policy(obs, jax.random.fold_in(jax.random.fold_in(base, episode), t))

    def act(obs, episode, t):
        return np.asarray(act_jit(np.asarray(obs, np.float32), episode, t))

    env_id = env.spec.id if getattr(env, "spec", None) is not None else str(env_id_or_env)
    try:
        _probe(env, act_jit, min(int(episodes), PROBE_EPISODES), seed, env_id)
        out = run_episodes(env, act, episodes, seed, gamma)
    finally:
        if own:
            env.close()
    task = env_id.lower().split("-")[0]
    out["env_id"] = env_id
    if task in REFERENCE_RETURNS:
        out["normalized_mean"] = normalized_score(task, out["mean"])
    return out
