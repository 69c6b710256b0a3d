"""D4RL-protocol datasets built locally (SPEC 4.2; Fu et al., 2020, "D4RL", Sec. 5).

A dataset name is ``<task>-<kind>`` with task in {halfcheetah, hopper, walker2d} and
kind one of:

- ``random``: the untrained SAC policy (checkpoint at step 0), sampled stochastically;
- ``medium``: the first checkpoint whose evaluated return (deterministic policy, mean
  of the run's evaluation episodes) reaches one third of D4RL's expert reference
  return (``MEDIUM_FRACTION`` * expert_ref; hopper 1078.1, walker2d 1530.8,
  halfcheetah 4045.0). If no checkpoint reaches it within the behaviour budget, the
  best-evaluated checkpoint is used and the card says ``medium_rule_met: false``;
- ``medium-replay``: the replay buffer of the behaviour run (every environment step in
  order, including the uniform-random warm-up) up to the medium checkpoint;
- ``expert``: the final checkpoint of the behaviour run (its score is whatever the
  budget reached; the card reports it);
- ``medium-expert``: the medium and expert datasets of the same size, concatenated.

Rollouts sample actions from the stochastic policy; episodes end at termination or at
1000 steps (``timeouts``); the final row of a dataset cut by the size budget is marked
as a time-out. Each build writes ``<name>.hdf5`` (D4RL layout) and ``<name>.card.json``
into :func:`wme.data.cache.data_dir`. A build is deterministic for a seed on a given
machine and software stack (XLA's floating point may differ across CPUs).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from wme.data import cache
from wme.data.dataset import Dataset

TASKS = ("halfcheetah", "hopper", "walker2d")
KINDS = ("random", "medium", "medium-replay", "expert", "medium-expert")
MEDIUM_FRACTION = 1.0 / 3.0
DEFAULT_SIZE = 1_000_000
MAX_EPISODE_STEPS = 1000


def parse_name(name: str) -> tuple[str, str]:
    """'hopper-medium-expert' -> ('hopper', 'medium-expert'); clear error otherwise."""
    task, _, kind = str(name).partition("-")
    if task not in TASKS or kind not in KINDS:
        raise ValueError(
            f"unknown dataset name {name!r}: expected <task>-<kind> with task in {list(TASKS)} "
            f"and kind in {list(KINDS)}, e.g. 'hopper-medium'"
        )
    return task, kind


def build_command(name: str, size: int | None = None, seed: int = 0, behaviour_steps: int | None = None) -> str:
    cmd = f"wme data build {name}"
    if size is not None:
        cmd += f" --size {int(size)}"
    if seed:
        cmd += f" --seed {int(seed)}"
    if behaviour_steps is not None:
        cmd += f" --behaviour-steps {int(behaviour_steps)}"
    return cmd


def medium_threshold(task: str) -> float:
    from wme.eval.scores import REFERENCE_RETURNS

    return MEDIUM_FRACTION * REFERENCE_RETURNS[task]["expert"]


def select_checkpoint(index: list[dict], kind: str, task: str) -> tuple[dict, bool]:
    """The behaviour checkpoint for ``kind`` from a run's checkpoint index (sorted by step).

    Returns (checkpoint entry, rule_met). ``rule_met`` is False only for the medium
    rule when no checkpoint reached the threshold (the best one is returned).
    """
    index = sorted(index, key=lambda c: c["step"])
    if not index:
        raise ValueError("the behaviour run has no checkpoints")
    if kind == "random":
        first = index[0]
        if first["step"] != 0:
            raise ValueError("the behaviour run has no step-0 (untrained) checkpoint")
        return first, True
    if kind == "expert":
        return index[-1], True
    if kind in ("medium", "medium-replay"):
        thr = medium_threshold(task)
        for c in index:
            if c["eval_return"] >= thr:
                return c, True
        return max(index, key=lambda c: c["eval_return"]), False
    raise ValueError(f"no single checkpoint for kind {kind!r}")


def ensure_behaviour_run(task: str, behaviour_steps: int, seed: int = 0, *, preset: str = "cpu",
                         train_missing: bool = True, progress: bool = True) -> Path:
    """Directory of a finished SAC behaviour run for ``task`` (trains or resumes it if allowed)."""
    from wme.agents.sac import online_preset, train_online
    from wme.eval.scores import GYM_IDS

    out = cache.behaviour_dir(task, seed, behaviour_steps)
    if (out / "summary.json").is_file():
        return out
    if not train_missing:
        raise FileNotFoundError(
            f"no finished behaviour run at {out}; train it with "
            f"`wme data behaviour {task} --steps {behaviour_steps} --seed {seed}` (resumable)"
        )
    cfg = online_preset(preset, GYM_IDS[task], total_steps=int(behaviour_steps), seed=int(seed))
    train_online(cfg, str(out), progress=progress)
    return out


def _stochastic_policy_fn(run_dir: Path, checkpoint: dict, seed: int):
    """numpy policy_fn for :func:`wme.data.collect` sampling from a saved SAC checkpoint."""
    import jax

    from wme.agents.sac import load_policy

    policy, _, actor_params, _ = load_policy(str(run_dir / "checkpoints" / checkpoint["name"]))
    base = jax.random.PRNGKey(seed)

    @jax.jit
    def act(obs, t):
        return policy(obs, jax.random.fold_in(base, t))

    counter = [0]

    def policy_fn(obs, rng):
        del rng
        counter[0] += 1
        return np.asarray(act(np.asarray(obs, np.float32), counter[0]))

    return policy_fn


def _rollout_dataset(task: str, run_dir: Path, checkpoint: dict, size: int, seed: int) -> Dataset:
    import gymnasium as gym

    from wme.data.collect import collect
    from wme.eval.scores import GYM_IDS

    env = gym.make(GYM_IDS[task], max_episode_steps=MAX_EPISODE_STEPS)
    try:
        return collect(env, _stochastic_policy_fn(run_dir, checkpoint, seed), size, seed=seed)
    finally:
        env.close()


def _replay_dataset(run_dir: Path, end_step: int, size: int) -> Dataset:
    path = run_dir / "replay.npz"
    with np.load(path) as z:
        n = min(int(end_step), int(z["size"]), int(size))
        arrays = {k: z[k][:n] for k in ("observations", "actions", "rewards", "next_observations",
                                         "terminals", "timeouts")}
    if n and not arrays["terminals"][-1]:
        arrays["timeouts"][-1] = True
    return Dataset(**arrays)


def dataset_card(name: str, data: Dataset, **extra) -> dict:
    from wme import __version__
    from wme.eval.scores import normalized_score

    task, kind = parse_name(name)
    returns = data.episode_returns()
    card = {
        "name": name, "task": task, "kind": kind, "size": data.size, "episodes": data.num_episodes,
        "return_mean": float(np.mean(returns)), "return_min": float(np.min(returns)),
        "return_max": float(np.max(returns)),
        "normalized_score_mean": normalized_score(task, float(np.mean(returns))),
        "terminals": int(data.terminals.sum()), "timeouts": int(data.timeouts.sum()),
        "wme_version": __version__,
        "medium_rule": f"first checkpoint with evaluated return >= {MEDIUM_FRACTION:.4f} x D4RL expert "
                       f"reference ({medium_threshold(task):.1f})",
    }
    card.update(extra)
    return card


def build_dataset(
    name: str,
    size: int = DEFAULT_SIZE,
    seed: int = 0,
    behaviour_steps: int = 150_000,
    behaviour_seed: int = 0,
    *,
    behaviour_preset: str = "cpu",
    train_missing: bool = True,
    progress: bool = True,
    force: bool = False,
    command: str | None = None,
) -> tuple[Path, dict]:
    """Build ``name`` into the cache; returns (hdf5 path, card). Skips work already done.

    Args:
      name: ``<task>-<kind>`` (see the module docstring).
      size: transitions per rollout dataset (medium-expert has 2 x size; medium-replay
        has at most size rows: the buffer prefix up to the medium checkpoint).
      seed: seeds the rollout environment and the policy's action noise.
      behaviour_steps / behaviour_seed / behaviour_preset: the SAC behaviour run used
        (trained first, resumably, if missing and ``train_missing``).
      force: rebuild even when a file with the same settings exists.
    """
    task, kind = parse_name(name)
    size = int(size)
    if size <= 0:
        raise ValueError(f"size must be positive, got {size}")
    path, card_file = cache.dataset_path(name), cache.card_path(name)
    settings = {"size": size, "seed": int(seed), "behaviour_steps": int(behaviour_steps),
                "behaviour_seed": int(behaviour_seed), "behaviour_preset": behaviour_preset}
    if not force and path.is_file() and card_file.is_file():
        with open(card_file) as f:
            card = json.load(f)
        if card.get("settings") == settings:
            return path, card
    t0 = time.perf_counter()
    run_dir = ensure_behaviour_run(task, behaviour_steps, behaviour_seed, preset=behaviour_preset,
                                   train_missing=train_missing, progress=progress)
    with open(run_dir / "checkpoints.json") as f:
        index = json.load(f)
    extra: dict = {}
    if kind == "medium-expert":
        parts, sub_cards = [], {}
        for sub in ("medium", "expert"):
            sub_path, sub_card = build_dataset(
                f"{task}-{sub}", size, seed, behaviour_steps, behaviour_seed, behaviour_preset=behaviour_preset,
                train_missing=train_missing, progress=progress, force=force, command=command)
            from wme.data.loaders import load

            parts.append(load(sub_path))
            sub_cards[sub] = sub_card
            extra[f"{sub}_checkpoint"] = sub_card["behaviour_checkpoint"]
            extra[f"{sub}_card"] = {k: sub_card[k] for k in ("size", "episodes", "return_mean",
                                                              "normalized_score_mean")}
        data = Dataset.concatenate(parts)
        extra["medium_rule_met"] = sub_cards["medium"].get("medium_rule_met")
        extra["behaviour_checkpoint"] = [sub_cards["medium"]["behaviour_checkpoint"],
                                         sub_cards["expert"]["behaviour_checkpoint"]]
    else:
        ckpt, rule_met = select_checkpoint(index, kind, task)
        extra["behaviour_checkpoint"] = {k: ckpt[k] for k in ckpt if k != "seed"}
        if kind in ("medium", "medium-replay"):
            extra["medium_rule_met"] = bool(rule_met)
        if kind == "medium-replay":
            data = _replay_dataset(run_dir, ckpt["step"], size)
        else:
            if progress:
                print(f"rolling out {name}: {size} transitions from {ckpt['name']} "
                      f"(evaluated return {ckpt['eval_return']:.1f})", file=sys.stderr)
            data = _rollout_dataset(task, run_dir, ckpt, size, seed)
    data = data.with_metadata(name=name, task=task, kind=kind, seed=int(seed),
                              behaviour_run=str(run_dir), medium_rule_met=extra.get("medium_rule_met"))
    os.makedirs(path.parent, exist_ok=True)
    tmp = path.with_suffix(".tmp.hdf5")
    data.save(tmp)
    os.replace(tmp, path)
    card = dataset_card(
        name, data, seed=int(seed), behaviour_run=str(run_dir), settings=settings,
        build_time_s=time.perf_counter() - t0,
        command=command or build_command(name, size, seed, behaviour_steps), **extra,
    )
    with open(card_file, "w") as f:
        json.dump(card, f, indent=2)
    return path, card

