"""Online SAC in a real gymnasium environment, with evaluated checkpoints and resume.

The loop alternates ``update_every`` environment steps (one jitted action call per
step) with ``update_every`` gradient steps fused in one ``lax.scan`` call, i.e. one
update per environment step on average (the SpinningUp ``update_every`` schedule).

Run directory layout (``out_dir``):
  config.json            resolved OnlineConfig and SAC spec
  metrics.jsonl          one line per evaluation: step, returns, train metrics, timing
  tensorboard/           with ``logger="tensorboard"``: the same rows as event files (wme.loggers)
  checkpoints/step_XXXXXXXX/   policy.msgpack + sac_spec.json (info: step, evaluated returns)
  checkpoints.json       index of the checkpoints with their evaluated returns
  resume/step_XXXXXXXX/  SAC state, replay buffer, RNG states, counters and the environment's
                         exact state, with a manifest of sizes and hashes (the latest two)
  replay.npz             the whole replay buffer in environment-step order (never wraps), at the end
  summary.json           written when the run finishes

Checkpoints and resume states are step-stamped directories published by an atomic
rename (``wme.agents.sac.run_state``): a kill at any moment leaves a resumable run.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from wme.agents.sac.agent import (
    SACConfig,
    SACSpec,
    init_state,
    load_state,
    make_policy,
    make_update,
    sac_config_dict,
    save_policy,
    spec_for_env,
    state_to_bytes,
)
from wme.agents.sac import run_state
from wme.agents.sac.buffer import ReplayBuffer
from wme.agents.sac.run_state import CorruptRunError
from wme.envs import snapshot as env_snapshot
from wme.jsonio import write_json_atomic as _write_json
from wme.loggers import MetricSinks, open_sinks
from wme.rundir import JsonlLog, atomic_path, fault_point, publish_dir, sha256_file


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


def config_from_dict(d: dict) -> OnlineConfig:
    """Inverse of :func:`_config_dict` (a run's ``config.json["online"]``)."""
    d = dict(d)
    sac = dict(d.pop("sac"))
    sac["hidden_sizes"] = tuple(sac["hidden_sizes"])
    return OnlineConfig(**d, sac=SACConfig(**sac))


def _config_dict(cfg: OnlineConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["sac"] = sac_config_dict(cfg.sac)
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


def _open_run_dir(cfg: OnlineConfig, spec: SACSpec, out_dir: str) -> None:
    cfg_path = os.path.join(out_dir, "config.json")
    if os.path.exists(cfg_path):
        try:
            with open(cfg_path) as f:
                old = json.load(f)["online"]
        except (ValueError, KeyError) as e:
            raise CorruptRunError(f"{cfg_path}: unreadable run config ({e}); delete {out_dir} to start anew") from None
        new = _config_dict(cfg)
        diff = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v}
        if set(diff) == {"total_steps"}:
            _change_budget(out_dir, cfg, spec, old, new)
        elif diff:
            raise ValueError(
                f"{out_dir} holds a run with another config; use a new --out or delete it. Differences: {diff}")
    else:
        _write_json(cfg_path, {"online": _config_dict(cfg), "spec": spec.to_dict()})


def _change_budget(out_dir: str, cfg: OnlineConfig, spec: SACSpec, old: dict, new: dict) -> None:
    """Accept a new ``total_steps`` for an existing run (longer, or shorter but not below the step
    it has reached). Training up to step T does not depend on the budget (constant learning rates,
    a buffer that never wraps), so the result equals a run started with the new budget."""
    run = Path(out_dir)
    reached = max(run_state.reached_step(run), 0)
    if new["total_steps"] < reached:
        raise ValueError(f"{out_dir} has reached step {reached}; its budget cannot be cut to {new['total_steps']}")
    meta = json.loads((run / "config.json").read_text())
    changes = meta.get("budget_changes", []) + [
        {"from": old["total_steps"], "to": new["total_steps"], "at_step": reached}]
    for name in ("summary.json", "replay.npz"):  # a finished run that is extended is no longer final
        if (run / name).exists() and new["total_steps"] > old["total_steps"]:
            (run / name).unlink()
    _write_json(run / "config.json", {"online": new, "spec": spec.to_dict(), "budget_changes": changes})


class _Loop:
    """The mutable state of an online run: what a resume state must restore exactly."""

    def __init__(self, cfg: OnlineConfig, spec: SACSpec, env):
        key = jax.random.PRNGKey(cfg.seed)
        key, k_init = jax.random.split(key)
        self.key, self.k_explore = jax.random.split(key)
        self.state = init_state(k_init, spec)
        self.buffer = ReplayBuffer(spec.obs_dim, spec.action_dim, cfg.total_steps)
        self.step = 0
        self.rng = np.random.default_rng(cfg.seed)
        self.index: list[dict] = []
        self.elapsed = 0.0
        self.episode_returns: list[float] = []
        self.train_metrics: dict = {}
        env.action_space.seed(int(cfg.seed))
        obs, _ = env.reset(seed=int(cfg.seed))
        self.obs = np.asarray(obs)
        self.ep_return, self.ep_len = 0.0, 0

    def progress(self, env, elapsed: float) -> dict:
        return {
            "step": self.step, "numpy_rng": self.rng.bit_generator.state,
            "jax_key": np.asarray(self.key).tolist(), "explore_key": np.asarray(self.k_explore).tolist(),
            "index": self.index, "elapsed_s": elapsed, "episode_returns": self.episode_returns,
            "train_metrics": {k: float(v) for k, v in self.train_metrics.items()},
            "obs": np.asarray(self.obs, np.float64).tolist(), "ep_return": self.ep_return, "ep_len": self.ep_len,
            "env": env_snapshot.snapshot(env) if env_snapshot.supports_snapshot(env) else None,
        }

    def restore(self, cfg: OnlineConfig, spec: SACSpec, env, found: dict) -> None:
        prog, path = found["progress"], found["path"]
        self.state = load_state(str(path / "state.msgpack"), spec)
        self.buffer = ReplayBuffer.load(str(path / "replay.npz"), capacity=cfg.total_steps)
        self.step = int(prog["step"])
        self.rng.bit_generator.state = prog["numpy_rng"]
        self.key = jnp.asarray(np.asarray(prog["jax_key"], np.uint32))
        self.k_explore = jnp.asarray(np.asarray(prog["explore_key"], np.uint32))
        self.index = prog["index"]
        self.elapsed = float(prog["elapsed_s"])
        self.episode_returns = list(prog["episode_returns"])
        self.train_metrics = dict(prog["train_metrics"])
        if prog.get("env") is not None:
            env_snapshot.restore(env, prog["env"], seed=cfg.seed)
            self.obs = np.asarray(prog["obs"], np.float64)
            self.ep_return, self.ep_len = float(prog["ep_return"]), int(prog["ep_len"])
        else:  # not a MuJoCo env: the interrupted episode ends at the resume point
            self.buffer.mark_cut()
            obs, _ = env.reset(seed=int(cfg.seed) + self.step)
            self.obs = np.asarray(obs)
            self.ep_return, self.ep_len = 0.0, 0


def train_online(cfg: OnlineConfig, out_dir: str, *, progress: bool = True, resume: bool = True,
                 stop_at: int | None = None, logger: str = "none") -> dict:
    """Train SAC in ``cfg.env_id``; returns the summary dict (also written to summary.json).

    Re-running with the same ``out_dir`` resumes from the last complete resume state
    (``wme.agents.sac.run_state``). For MuJoCo environments the interrupted episode
    continues exactly (``wme.envs.snapshot``), so a resumed run equals an uninterrupted
    one with the same seed. ``stop_at`` pauses the run at the first evaluation point at
    or after that step (a time-boxed session); the returned dict then has
    ``"finished": False``. ``logger`` ("none", "tensorboard" or "wandb", :mod:`wme.loggers`)
    also sends every metrics.jsonl row there, with the same names, at the row's ``step``
    (environment steps); TensorBoard files go to ``out_dir/tensorboard/``. It is no part of
    the run's configuration: a run may be resumed with another logger.
    """
    sinks = open_sinks(logger, out_dir, config={"online": _config_dict(cfg)},
                       run_name=os.path.basename(os.path.abspath(out_dir)))
    try:
        return _train_online(cfg, out_dir, progress=progress, resume=resume, stop_at=stop_at, sinks=sinks)
    finally:
        sinks.close()


def _train_online(cfg: OnlineConfig, out_dir: str, *, progress: bool, resume: bool, stop_at: int | None,
                  sinks: MetricSinks) -> dict:
    """:func:`train_online` with its metric sinks open."""
    import gymnasium as gym

    from wme.eval.scores import REFERENCE_RETURNS, normalized_score

    os.makedirs(os.path.join(out_dir, "checkpoints"), exist_ok=True)
    env = gym.make(cfg.env_id, max_episode_steps=cfg.max_episode_steps)
    eval_env = gym.make(cfg.env_id, max_episode_steps=cfg.max_episode_steps)
    spec = spec_for_env(env, cfg.sac)
    task = cfg.env_id.lower().split("-")[0]
    scored = task in REFERENCE_RETURNS
    train_on_batches, explore, greedy = _compiled(spec)
    run = Path(out_dir)
    summary_path = run / "summary.json"
    _open_run_dir(cfg, spec, out_dir)

    if resume and summary_path.is_file():
        with open(summary_path) as f:
            summary = json.load(f)
        if summary.get("finished") and summary.get("total_steps") == cfg.total_steps:
            return summary

    loop = _Loop(cfg, spec, env)
    found = run_state.latest_resume(run) if resume else None
    if found is not None:
        run_state.drop_after(run, int(found["progress"]["step"]))
        loop.restore(cfg, spec, env, found)
        run_state.check_checkpoints(run, loop.index)
        _write_json(run / "checkpoints.json", loop.index)  # the resume state's index is the one in force
    else:
        run_state.drop_after(run, -1)
        with open(run / "metrics.jsonl", "w"):
            pass
    metrics = JsonlLog(str(run / "metrics.jsonl"), sinks=sinks)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.total_steps, initial=loop.step, desc=f"SAC {cfg.env_id}", unit="step", dynamic_ncols=True)
    t_start = time.perf_counter() - loop.elapsed

    def evaluate_and_checkpoint():
        t_eval = time.perf_counter()
        ev = evaluate_greedy(eval_env, greedy, loop.state.actor_params, cfg.eval_episodes, seed=10_000 + cfg.seed)
        step = loop.step
        row = {"step": step, "eval_return": ev["mean"], "eval_return_std": ev["std"],
               "eval_time_s": time.perf_counter() - t_eval,
               "eval_length": float(np.mean(ev["lengths"])), "time_s": time.perf_counter() - t_start,
               "train_return_recent": float(np.mean(loop.episode_returns[-10:])) if loop.episode_returns else None}
        if scored:
            row["eval_normalized"] = normalized_score(task, ev["mean"])
        row.update({k: float(v) for k, v in loop.train_metrics.items()})
        name = checkpoint_name(step)
        info = {"step": step, "eval_return": ev["mean"], "eval_return_std": ev["std"],
                "eval_returns": ev["returns"], "eval_episodes": cfg.eval_episodes, "env_id": cfg.env_id,
                "seed": cfg.seed}
        if scored:
            info["eval_normalized"] = row["eval_normalized"]
        actor = jax.device_get(loop.state.actor_params)
        publish_dir(run / "checkpoints" / name, lambda tmp: save_policy(str(tmp), spec, actor, info))
        loop.index = [c for c in loop.index if c["step"] != step] + [dict(info, name=name)]
        metrics.add(row)
        # the index before the resume point: a kill between them resumes from the previous point, which
        # rewrites the index from its own (below); the resume point last, so everything it refers to exists
        _write_json(run / "checkpoints.json", loop.index)
        fault_point("behaviour_index")
        run_state.write_resume(run, step, state_bytes=state_to_bytes(loop.state), buffer=loop.buffer,
                               progress=loop.progress(env, time.perf_counter() - t_start))
        if bar is not None:
            bar.set_postfix(eval_return=f"{ev['mean']:.1f}", refresh=False)
        return row

    if loop.step == 0 and not loop.index:
        evaluate_and_checkpoint()  # the untrained policy: D4RL's "random" behaviour

    while loop.step < cfg.total_steps:
        chunk = min(cfg.update_every, cfg.total_steps - loop.step)
        _collect(cfg, env, explore, loop, chunk)
        if loop.step >= cfg.learning_starts:
            batches = loop.buffer.sample_batches(loop.rng, chunk, cfg.sac.batch_size)
            loop.key, k_up = jax.random.split(loop.key)
            loop.state, loop.train_metrics = train_on_batches(loop.state, batches, k_up)
        if bar is not None:
            bar.update(chunk)
            if loop.episode_returns:
                bar.set_postfix(train_return=f"{np.mean(loop.episode_returns[-10:]):.1f}", refresh=False)
        if loop.step % cfg.eval_every == 0 or loop.step >= cfg.total_steps:
            evaluate_and_checkpoint()
            if stop_at is not None and stop_at <= loop.step < cfg.total_steps:
                if bar is not None:
                    bar.close()
                env.close()
                eval_env.close()
                return {"finished": False, "step": loop.step, "checkpoints": loop.index}
    if bar is not None:
        bar.close()
    loop.buffer.mark_cut()
    with atomic_path(run / "replay.npz") as tmp:  # (suffix .npz: numpy would add one)
        loop.buffer.save(tmp)
    final = loop.index[-1]
    summary = {
        "env_id": cfg.env_id, "total_steps": cfg.total_steps, "seed": cfg.seed,
        "wall_time_s": time.perf_counter() - t_start,
        "final_eval_return": final["eval_return"],
        "best_eval_return": max(c["eval_return"] for c in loop.index),
        "checkpoints": loop.index,
        "replay_sha256": sha256_file(run / "replay.npz"),
        "finished": True,
    }
    if scored:
        summary["final_eval_normalized"] = final["eval_normalized"]
    _write_json(summary_path, summary)
    env.close()
    eval_env.close()
    return summary


def _collect(cfg: OnlineConfig, env, explore, loop: _Loop, n: int) -> None:
    """``n`` environment steps into the replay buffer (uniform actions before learning_starts)."""
    for _ in range(n):
        if loop.step < cfg.learning_starts:
            action = env.action_space.sample()
        else:
            action = np.asarray(explore(loop.state.actor_params, np.asarray(loop.obs, np.float32),
                                        loop.k_explore, loop.step))
        next_obs, reward, terminated, truncated, _ = env.step(action)
        loop.buffer.add(loop.obs, action, reward, next_obs, bool(terminated), bool(truncated))
        loop.ep_return += float(reward)
        loop.ep_len += 1
        loop.step += 1
        if terminated or truncated:
            loop.episode_returns = (loop.episode_returns + [loop.ep_return])[-100:]
            obs, _ = env.reset()
            loop.obs = np.asarray(obs)
            loop.ep_return, loop.ep_len = 0.0, 0
        else:
            loop.obs = np.asarray(next_obs)
