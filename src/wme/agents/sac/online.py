"""Online SAC in a real gymnasium environment, with evaluated checkpoints and resume.

The loop alternates ``update_every`` environment steps (one jitted action call per
step) with ``update_every`` gradient steps fused in one ``lax.scan`` call, i.e. one
update per environment step on average (the SpinningUp ``update_every`` schedule).

Run directory layout (``out_dir``):
  config.json            resolved OnlineConfig and SAC spec
  metrics.jsonl          one line per evaluation: step, returns, train metrics, timing
  checkpoints/step_XXXXXXXX/   policy.msgpack + sac_spec.json (info: step, evaluated return)
  checkpoints.json       index of the checkpoints with their evaluated returns
  replay.npz             the replay buffer in environment-step order (never wraps)
  resume/                SAC state, rng state and counters, written at every evaluation
  summary.json           written when the run finishes
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from wme.agents.sac.agent import (
    SACConfig,
    SACSpec,
    init_state,
    make_policy,
    make_update,
    save_policy,
    spec_for_env,
    state_from_bytes,
    state_to_bytes,
)
from wme.agents.sac.buffer import ReplayBuffer
from wme.jsonio import write_json_atomic as _write_json


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Behaviour-policy training by SAC in a real environment."""

    env_id: str = "Hopper-v5"
    """gymnasium id"""
    total_steps: int = 300_000
    """environment steps"""
    learning_starts: int = 5_000
    """uniform-random actions and no updates before this many steps"""
    update_every: int = 50
    """environment steps between fused update calls (that many gradient steps per call)"""
    eval_every: int = 10_000
    """evaluate, checkpoint and write the resume state every this many steps"""
    eval_episodes: int = 10
    """episodes per evaluation (deterministic policy)"""
    max_episode_steps: int = 1000
    """time limit of an episode (D4RL: 1000)"""
    seed: int = 0
    """seeds the parameters, the environment, the exploration and the minibatches"""
    sac: SACConfig = SACConfig()


def online_preset(name: str, env_id: str = "Hopper-v5", **overrides) -> OnlineConfig:
    """smoke: seconds (tests); cpu: 150k steps, what one 2-core session affords for three
    tasks (about 25 min each); paper: D4RL-scale 1M steps."""
    presets = {
        "smoke": dict(total_steps=1_500, learning_starts=500, update_every=50, eval_every=500,
                      eval_episodes=2, sac=SACConfig(hidden_sizes=(64, 64), batch_size=64)),
        "cpu": dict(total_steps=150_000, eval_every=10_000, eval_episodes=10),
        "paper": dict(total_steps=1_000_000, eval_every=10_000, eval_episodes=10),
    }
    if name not in presets:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
    kw = dict(presets[name], env_id=env_id)
    kw.update(overrides)
    return OnlineConfig(**kw)


def _config_dict(cfg: OnlineConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["sac"]["hidden_sizes"] = list(cfg.sac.hidden_sizes)
    return d


@functools.lru_cache(maxsize=None)
def _compiled(spec: SACSpec):
    update = make_update(spec)

    @jax.jit
    def train_on_batches(state, batches, key):
        """batches: dict of (K, B, ...) arrays; K scanned updates."""
        k = batches["rewards"].shape[0]
        keys = jax.random.split(key, k)

        def step(state, inp):
            batch, kk = inp
            return update(state, batch, kk)

        state, metrics = jax.lax.scan(step, state, (batches, keys))
        return state, jax.tree_util.tree_map(jnp.mean, metrics)

    @jax.jit
    def explore(actor_params, obs, key, t):
        return make_policy(spec, actor_params)(obs, jax.random.fold_in(key, t))

    @jax.jit
    def greedy(actor_params, obs):
        return make_policy(spec, actor_params, deterministic=True)(obs, None)

    return train_on_batches, explore, greedy


def checkpoint_name(step: int) -> str:
    return f"step_{int(step):08d}"


def evaluate_greedy(env, greedy, actor_params, episodes: int, seed: int) -> dict:
    from wme.eval.returns import run_episodes

    def act(obs, i, t):
        return np.asarray(greedy(actor_params, np.asarray(obs, np.float32)))

    return run_episodes(env, act, episodes, seed)


def train_online(cfg: OnlineConfig, out_dir: str, *, progress: bool = True, resume: bool = True,
                 stop_at: int | None = None) -> dict:
    """Train SAC in ``cfg.env_id``; returns the summary dict (also written to summary.json).

    Re-running with the same ``out_dir`` resumes from the last evaluation point (the
    environment is reset there; the interrupted episode is marked as a time-out).
    ``stop_at`` pauses the run at the first evaluation point at or after that step
    (a time-boxed session); the returned dict then has ``"finished": False``.
    """
    import gymnasium as gym

    from wme.eval.scores import REFERENCE_RETURNS, normalized_score

    os.makedirs(os.path.join(out_dir, "checkpoints"), exist_ok=True)
    env = gym.make(cfg.env_id, max_episode_steps=cfg.max_episode_steps)
    eval_env = gym.make(cfg.env_id, max_episode_steps=cfg.max_episode_steps)
    spec = spec_for_env(env, cfg.sac)
    task = cfg.env_id.lower().split("-")[0]
    scored = task in REFERENCE_RETURNS
    train_on_batches, explore, greedy = _compiled(spec)
    cfg_path = os.path.join(out_dir, "config.json")
    resume_dir = os.path.join(out_dir, "resume")
    progress_path = os.path.join(resume_dir, "progress.json")
    index_path = os.path.join(out_dir, "checkpoints.json")
    summary_path = os.path.join(out_dir, "summary.json")

    if os.path.exists(cfg_path):
        with open(cfg_path) as f:
            old = json.load(f)["online"]
        if old != _config_dict(cfg):
            raise ValueError(
                f"{out_dir} holds a run with another config; use a new --out or delete it. "
                f"Differences: { {k: (old.get(k), v) for k, v in _config_dict(cfg).items() if old.get(k) != v} }"
            )
    else:
        _write_json(cfg_path, {"online": _config_dict(cfg), "spec": spec.to_dict()})

    if resume and os.path.exists(summary_path) and os.path.exists(progress_path):
        with open(progress_path) as f:
            if json.load(f)["step"] >= cfg.total_steps:
                with open(summary_path) as g:
                    return json.load(g)

    if resume and os.path.exists(progress_path):
        with open(progress_path) as f:
            prog = json.load(f)
        with open(os.path.join(resume_dir, "state.msgpack"), "rb") as f:
            state = state_from_bytes(spec, f.read())
        buffer = ReplayBuffer.load(os.path.join(resume_dir, "replay.npz"), capacity=cfg.total_steps)
        buffer.mark_cut()
        step = int(prog["step"])
        rng = np.random.default_rng()
        rng.bit_generator.state = prog["numpy_rng"]
        key = jnp.asarray(np.asarray(prog["jax_key"], np.uint32))
        index = prog["index"]
        elapsed = float(prog["elapsed_s"])
        episode_returns = prog.get("episode_returns", [])
    else:
        key = jax.random.PRNGKey(cfg.seed)
        key, k_init = jax.random.split(key)
        state = init_state(k_init, spec)
        buffer = ReplayBuffer(spec.obs_dim, spec.action_dim, cfg.total_steps)
        step = 0
        rng = np.random.default_rng(cfg.seed)
        index = []
        elapsed = 0.0
        episode_returns = []
        with open(os.path.join(out_dir, "metrics.jsonl"), "w"):
            pass

    key, k_explore = jax.random.split(key)
    env.action_space.seed(int(cfg.seed) + step)
    obs, _ = env.reset(seed=int(cfg.seed) + step)
    ep_return, ep_len = 0.0, 0
    train_metrics: dict = {}
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.total_steps, initial=step, desc=f"SAC {cfg.env_id}", unit="step", dynamic_ncols=True)
    t_start = time.perf_counter() - elapsed

    def evaluate_and_checkpoint(step):
        nonlocal index
        t_eval = time.perf_counter()
        ev = evaluate_greedy(eval_env, greedy, state.actor_params, cfg.eval_episodes, seed=10_000 + cfg.seed)
        row = {"step": step, "eval_return": ev["mean"], "eval_return_std": ev["std"],
               "eval_time_s": time.perf_counter() - t_eval,
               "eval_length": float(np.mean(ev["lengths"])), "time_s": time.perf_counter() - t_start,
               "train_return_recent": float(np.mean(episode_returns[-10:])) if episode_returns else None}
        if scored:
            row["eval_normalized"] = normalized_score(task, ev["mean"])
        row.update({k: float(v) for k, v in train_metrics.items()})
        with open(os.path.join(out_dir, "metrics.jsonl"), "a") as f:
            f.write(json.dumps(row) + "\n")
        name = checkpoint_name(step)
        info = {"step": step, "eval_return": ev["mean"], "eval_return_std": ev["std"],
                "eval_episodes": cfg.eval_episodes, "env_id": cfg.env_id, "seed": cfg.seed}
        if scored:
            info["eval_normalized"] = row["eval_normalized"]
        save_policy(os.path.join(out_dir, "checkpoints", name), spec, state.actor_params, info)
        index = [c for c in index if c["step"] != step] + [dict(info, name=name)]
        _write_json(index_path, index)
        # resume point
        os.makedirs(resume_dir, exist_ok=True)
        with open(os.path.join(resume_dir, "state.msgpack.tmp"), "wb") as f:
            f.write(state_to_bytes(state))
        os.replace(os.path.join(resume_dir, "state.msgpack.tmp"), os.path.join(resume_dir, "state.msgpack"))
        buffer.save(os.path.join(resume_dir, "replay.tmp.npz"))
        os.replace(os.path.join(resume_dir, "replay.tmp.npz"), os.path.join(resume_dir, "replay.npz"))
        _write_json(progress_path, {
            "step": step, "numpy_rng": rng.bit_generator.state, "jax_key": np.asarray(key).tolist(),
            "index": index, "elapsed_s": time.perf_counter() - t_start,
            "episode_returns": episode_returns[-100:],
        })
        if bar is not None:
            bar.set_postfix(eval_return=f"{ev['mean']:.1f}", refresh=False)
        return row

    if step == 0 and not index:
        evaluate_and_checkpoint(0)  # the untrained policy: D4RL's "random" behaviour

    while step < cfg.total_steps:
        chunk = min(cfg.update_every, cfg.total_steps - step)
        for _ in range(chunk):
            if step < cfg.learning_starts:
                action = env.action_space.sample()
            else:
                action = np.asarray(explore(state.actor_params, np.asarray(obs, np.float32), k_explore, step))
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(obs, action, reward, next_obs, bool(terminated), bool(truncated))
            ep_return += float(reward)
            ep_len += 1
            step += 1
            if terminated or truncated:
                episode_returns.append(ep_return)
                obs, _ = env.reset()
                ep_return, ep_len = 0.0, 0
            else:
                obs = next_obs
        if step >= cfg.learning_starts:
            batches = buffer.sample_batches(rng, chunk, cfg.sac.batch_size)
            key, k_up = jax.random.split(key)
            state, m = train_on_batches(state, batches, k_up)
            train_metrics = m
        if bar is not None:
            bar.update(chunk)
            if episode_returns:
                bar.set_postfix(train_return=f"{np.mean(episode_returns[-10:]):.1f}", refresh=False)
        if step % cfg.eval_every == 0 or step >= cfg.total_steps:
            evaluate_and_checkpoint(step)
            if stop_at is not None and step >= stop_at and step < cfg.total_steps:
                if bar is not None:
                    bar.close()
                env.close()
                eval_env.close()
                return {"finished": False, "step": step, "checkpoints": index}
    if bar is not None:
        bar.close()
    buffer.mark_cut()
    buffer.save(os.path.join(out_dir, "replay.npz"))
    final = index[-1]
    summary = {
        "env_id": cfg.env_id, "total_steps": cfg.total_steps, "seed": cfg.seed,
        "wall_time_s": time.perf_counter() - t_start,
        "final_eval_return": final["eval_return"],
        "best_eval_return": max(c["eval_return"] for c in index),
        "checkpoints": index,
        "finished": True,
    }
    if scored:
        summary["final_eval_normalized"] = final["eval_normalized"]
    _write_json(summary_path, summary)
    env.close()
    eval_env.close()
    return summary
