"""Collecting offline data by running a policy in a gymnasium environment.

``collect`` records ``num_transitions`` consecutive transitions of ``policy_fn`` in
``env``, resetting between episodes; termination (``terminated``) and time-limit
truncation (``truncated``) are stored apart as ``terminals`` and ``timeouts``.
``collect_random`` does it for a uniformly random policy (the D4RL "random"
protocol, experiments.md [E1] / 4.2 offline data).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from wme.data.dataset import Dataset

# policy_fn(obs (S,) float numpy, rng numpy Generator) -> action (A,) numpy
NumpyPolicy = Callable[[np.ndarray, np.random.Generator], np.ndarray]


def _check_spaces(env) -> None:
    import gymnasium as gym

    obs_space = env.observation_space
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(
            f"collect needs a flat Box observation space, got {obs_space}; wrap the env "
            "(e.g. gymnasium.wrappers.FlattenObservation) first"
        )


def collect(env, policy_fn: NumpyPolicy, num_transitions: int, seed: int = 0, progress: bool = False) -> Dataset:
    """Run ``policy_fn`` in ``env`` for ``num_transitions`` steps.

    Determinism: the first ``env.reset`` gets ``seed`` (later resets continue the
    env's own generator), ``env.action_space`` is seeded with ``seed``, and
    ``policy_fn`` receives ``np.random.default_rng(seed)``.

    Rows: observations[n] = s_n, actions[n] = a_n (as returned by the policy, cast to
    float32 with shape (A,)), rewards[n], next_observations[n] = the observation
    returned by ``step`` (the final one at an episode end, before reset),
    terminals[n] = terminated, timeouts[n] = truncated. The final row is also marked
    as a timeout when its episode is cut by the collection budget, so every episode
    end in the data carries a flag.

    Returns a :class:`Dataset` with N = num_transitions rows.
    """
    if int(num_transitions) <= 0:
        raise ValueError(f"num_transitions must be positive, got {num_transitions}")
    num_transitions = int(num_transitions)
    _check_spaces(env)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    obs_dim = int(np.prod(env.observation_space.shape))
    observations = np.empty((num_transitions, obs_dim), np.float32)
    next_observations = np.empty((num_transitions, obs_dim), np.float32)
    rewards = np.empty(num_transitions, np.float32)
    terminals = np.zeros(num_transitions, bool)
    timeouts = np.zeros(num_transitions, bool)
    actions = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=num_transitions, desc="rollouts", unit="step", dynamic_ncols=True, mininterval=1.0)
    for n in range(num_transitions):
        if bar is not None and n % 1000 == 0 and n:
            bar.update(1000)
        action = np.asarray(policy_fn(np.asarray(obs), rng))
        flat_action = np.asarray(action, np.float32).reshape(-1)
        if actions is None:
            actions = np.empty((num_transitions, flat_action.shape[0]), np.float32)
        elif flat_action.shape[0] != actions.shape[1]:
            raise ValueError(
                f"policy_fn returned an action of size {flat_action.shape[0]} at step {n}, "
                f"earlier ones had size {actions.shape[1]}"
            )
        next_obs, reward, terminated, truncated, _ = env.step(action)
        observations[n] = np.asarray(obs, np.float32).reshape(-1)
        actions[n] = flat_action
        rewards[n] = reward
        next_observations[n] = np.asarray(next_obs, np.float32).reshape(-1)
        terminals[n] = bool(terminated)
        timeouts[n] = bool(truncated)
        if terminated or truncated:
            obs, _ = env.reset()
        else:
            obs = next_obs
    if bar is not None:
        bar.close()
    if not terminals[-1]:
        timeouts[-1] = True  # cut by the collection budget
    spec = getattr(env, "spec", None)
    metadata = {"collection_seed": int(seed), "num_transitions": num_transitions}
    if spec is not None:
        metadata["env_id"] = spec.id
        metadata["max_episode_steps"] = spec.max_episode_steps
    return Dataset(
        observations=observations,
        actions=actions,
        rewards=rewards,
        next_observations=next_observations,
        terminals=terminals,
        timeouts=timeouts,
        metadata=metadata,
    )


def uniform_policy(action_space) -> NumpyPolicy:
    """policy_fn drawing actions uniformly in a bounded Box ``action_space``."""
    import gymnasium as gym

    if not isinstance(action_space, gym.spaces.Box):
        raise ValueError(f"a uniform random policy needs a Box action space, got {action_space}")
    low = np.asarray(action_space.low, np.float64)
    high = np.asarray(action_space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"a uniform random policy needs finite action bounds, got low={low}, high={high}")

    def policy_fn(obs, rng):
        del obs
        return rng.uniform(low, high).astype(action_space.dtype)

    return policy_fn


def collect_random(
    env_id: str,
    num_transitions: int,
    seed: int = 0,
    max_episode_steps: int | None = None,
) -> Dataset:
    """Uniformly random policy in ``gymnasium.make(env_id)`` (e.g. "Hopper-v5").

    Args:
      env_id: a registered gymnasium id.
      num_transitions: N, the number of rows.
      seed: seeds the env reset, its action space and the action generator; the same
        seed gives the same dataset.
      max_episode_steps: time limit passed to ``gymnasium.make`` (None: the env's default).

    Returns a :class:`Dataset` (see :func:`collect` for the row layout) whose metadata
    holds env_id, policy "uniform_random", seed and max_episode_steps.
    """
    import gymnasium as gym

    kwargs = {} if max_episode_steps is None else {"max_episode_steps": int(max_episode_steps)}
    env = gym.make(env_id, **kwargs)
    try:
        data = collect(env, uniform_policy(env.action_space), num_transitions, seed=seed)
    finally:
        env.close()
    return data.with_metadata(env_id=env_id, policy="uniform_random")


# batch_policy_fn(obs (K, S) float32 numpy, step t) -> actions (K, A) numpy
BatchPolicy = Callable[[np.ndarray, int], np.ndarray]


def collect_parallel(make_env: Callable[[], object], batch_policy_fn: BatchPolicy, num_transitions: int,
                     seed: int = 0, num_envs: int = 16, progress: bool = False) -> Dataset:
    """``num_envs`` copies of the sequential protocol of :func:`collect`, stepped in lockstep.

    Env i (seed ``seed + i`` for its first reset and its action space) records exactly
    ``q_i`` consecutive transitions, q_i = N // K (+1 for the first N % K envs), resetting
    between episodes and marking its last row as a time-out if its episode is cut there;
    the K blocks are concatenated in env order. So the data are K independent runs of
    the sequential protocol (K cut episodes instead of one) and the policy is called
    once per lockstep for all envs: a batched, jitted policy makes this many times
    faster than :func:`collect` for small networks.

    Returns a :class:`Dataset` with N = num_transitions rows.
    """
    n, k = int(num_transitions), int(num_envs)
    if n <= 0:
        raise ValueError(f"num_transitions must be positive, got {num_transitions}")
    if k <= 0:
        raise ValueError(f"num_envs must be positive, got {num_envs}")
    k = min(k, n)
    quota = [n // k + (1 if i < n % k else 0) for i in range(k)]
    envs = [make_env() for _ in range(k)]
    try:
        _check_spaces(envs[0])
        obs_dim = int(np.prod(envs[0].observation_space.shape))
        act_dim = int(np.prod(envs[0].action_space.shape))
        blocks = [{"observations": np.empty((q, obs_dim), np.float32), "actions": np.empty((q, act_dim), np.float32),
                   "rewards": np.empty(q, np.float32), "next_observations": np.empty((q, obs_dim), np.float32),
                   "terminals": np.zeros(q, bool), "timeouts": np.zeros(q, bool)} for q in quota]
        obs = np.empty((k, obs_dim), np.float32)
        for i, env in enumerate(envs):
            env.action_space.seed(seed + i)
            obs[i] = np.asarray(env.reset(seed=seed + i)[0], np.float32).reshape(-1)
        filled = [0] * k
        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=n, desc="rollouts", unit="step", dynamic_ncols=True, mininterval=1.0)
        t = 0
        while any(f < q for f, q in zip(filled, quota)):
            actions = np.asarray(batch_policy_fn(obs, t), np.float32).reshape(k, -1)
            if actions.shape[1] != act_dim:
                raise ValueError(f"batch_policy_fn returned actions of size {actions.shape[1]}, the env needs {act_dim}")
            t += 1
            for i, env in enumerate(envs):
                m = filled[i]
                if m >= quota[i]:
                    continue
                next_obs, reward, terminated, truncated, _ = env.step(actions[i])
                b = blocks[i]
                b["observations"][m] = obs[i]
                b["actions"][m] = actions[i]
                b["rewards"][m] = reward
                b["next_observations"][m] = np.asarray(next_obs, np.float32).reshape(-1)
                b["terminals"][m] = bool(terminated)
                b["timeouts"][m] = bool(truncated)
                filled[i] = m + 1
                if terminated or truncated:
                    obs[i] = np.asarray(env.reset()[0], np.float32).reshape(-1)
                else:
                    obs[i] = b["next_observations"][m]
            if bar is not None and t % 200 == 0:
                bar.n = sum(filled)
                bar.refresh()
        if bar is not None:
            bar.n = n
            bar.close()
        for b in blocks:
            if not b["terminals"][-1]:
                b["timeouts"][-1] = True  # this env's run was cut by its quota
        spec = getattr(envs[0], "spec", None)
    finally:
        for env in envs:
            env.close()
    metadata = {"collection_seed": int(seed), "num_transitions": n, "rollout_envs": k}
    if spec is not None:
        metadata["env_id"] = spec.id
        metadata["max_episode_steps"] = spec.max_episode_steps
    fields = {f: np.concatenate([b[f] for b in blocks]) for f in blocks[0]}
    return Dataset(**fields, metadata=metadata)
