"""D4RL-protocol datasets built locally (experiments.md [E2]; Fu et al., 2020, "D4RL", Sec. 5).

A dataset name is ``<task>-<kind>`` with task in {halfcheetah, hopper, walker2d} and
kind one of (rules in :func:`wme.datasets.behaviour.select_checkpoint`):

- ``random``: the untrained SAC policy (step 0), sampled stochastically;
- ``medium``: the first checkpoint whose evaluated return (deterministic policy) reaches
  one third of D4RL's expert reference return (hopper 1078.1, walker2d 1530.8,
  halfcheetah 4045.0), else the best one (the card then says ``medium_rule_met: false``);
- ``medium-replay``: the behaviour run's replay buffer (every environment step in order,
  warm-up included) up to the medium checkpoint;
- ``expert``: the best-evaluated checkpoint of the behaviour run (D4RL: the final one; see
  :func:`wme.datasets.behaviour.select_checkpoint`);
- ``medium-expert``: the medium and expert datasets of the same size, concatenated.

By default (``source="shipped"``) the policies are the ones shipped with wme
(:mod:`wme.datasets.behaviour`), so ``random``, ``medium``, ``expert`` and
``medium-expert`` build by rollouts alone, with no training. ``medium-replay`` needs the
behaviour run's buffer: it re-runs the shipped run's seeded training up to the medium
step (minutes) and checks the prefix's sha256 against the one recorded when the policies
were shipped (the card says whether it matched). ``source="train"`` (``--retrain``)
trains, or resumes, a behaviour run in the cache and applies the same rules to it.

Rollouts sample actions from the stochastic policy in :func:`rollout_envs` environments
(one per 50,000 rows, 1 to 16) stepped in lockstep, each recording its share of the rows as
consecutive episodes (:func:`wme.data.collect.collect_parallel`); episodes end at
termination or at 1000 steps (``timeouts``); each environment's last episode, cut by its
share, ends in a time-out. Each build writes ``<name>.hdf5`` (D4RL layout) and
``<name>.card.json`` (which holds the file's sha256: a file that is not the card's is
rebuilt) into the cache (:func:`wme.data.cache.data_dir`) or ``out_dir``; ``fmt="minari"``
writes a Minari dataset instead (:mod:`wme.datasets.minari_export`). A build is deterministic for
a seed on a given machine and software stack.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from wme.checked_io import read_checkpoint_index
from wme.data import cache
from wme.data.dataset import Dataset
from wme.data.names import KINDS, TASKS, build_command, parse_name
from wme.datasets import behaviour as B
from wme.jsonio import write_json_atomic
from wme.rundir import atomic_path, fault_point, sha256_file

DEFAULT_SIZE = 1_000_000
MAX_EPISODE_STEPS = 1000
SOURCES = ("shipped", "train")
FORMATS = ("hdf5", "minari")
ROLLOUT_ENVS = 16
"""at most this many environments stepped in lockstep by a rollout (wme.data.collect.collect_parallel)"""
ROWS_PER_ROLLOUT_ENV = 50_000
"""one environment per this many rows (at least one): each environment's last episode is cut by its
share of the rows, so few environments keep cut episodes rare (they lower the mean episode return)"""

__all__ = ["DEFAULT_SIZE", "FORMATS", "KINDS", "SOURCES", "TASKS", "build_dataset", "dataset_card", "parse_name"]


def rollout_envs(size: int) -> int:
    """Environments for a rollout of ``size`` rows: size // 50,000, between 1 and 16."""
    return max(1, min(ROLLOUT_ENVS, int(size) // ROWS_PER_ROLLOUT_ENV))


def _batch_policy_fn(checkpoint_dir: Path, seed: int):
    """``(obs (K, S), t) -> actions (K, A)``: the checkpoint's stochastic policy, one jitted call
    per lockstep of the K rollout environments (key ``fold_in(PRNGKey(seed), t)``)."""
    import jax

    from wme.agents.sac import load_policy

    policy = load_policy(str(checkpoint_dir))[0]
    base = jax.random.PRNGKey(seed)

    @jax.jit
    def act(obs, t):
        return policy(obs, jax.random.fold_in(base, t))

    return lambda obs, t: np.asarray(act(obs, t))


def _rollout_dataset(task: str, checkpoint_dir: Path, size: int, seed: int, progress: bool = False) -> Dataset:
    import gymnasium as gym

    from wme.data.collect import collect_parallel
    from wme.eval.scores import GYM_IDS

    return collect_parallel(lambda: gym.make(GYM_IDS[task], max_episode_steps=MAX_EPISODE_STEPS),
                            _batch_policy_fn(checkpoint_dir, seed), size, seed=seed, num_envs=rollout_envs(size),
                            progress=progress)


def _replay_dataset(run_dir: Path, end_step: int, size: int) -> tuple[Dataset, str]:
    """The buffer prefix (rows 0 .. min(end_step, size) - 1) and the sha256 of rows 0..end_step-1."""
    from wme.agents.sac import ReplayBuffer

    final = run_dir / "replay.npz"
    if final.is_file():
        buf = ReplayBuffer.load(str(final))
    else:  # a run brought only as far as the medium step: its newest resume state
        from wme.agents.sac.run_state import latest_resume

        found = latest_resume(run_dir)
        if found is None:
            raise FileNotFoundError(f"{run_dir} has neither replay.npz nor a resume state")
        buf = ReplayBuffer.load(str(found["path"] / "replay.npz"))
    arrays = buf.arrays()
    if buf.size < end_step:
        raise ValueError(f"{run_dir}: the replay buffer has {buf.size} rows, the medium step is {end_step}")
    digest = B.replay_prefix_sha256(arrays, end_step)
    n = min(int(end_step), int(size))
    arrays = {k: np.array(v[:n]) for k, v in arrays.items()}
    if n and not arrays["terminals"][-1]:
        arrays["timeouts"][-1] = True
    return Dataset(**arrays), digest


def dataset_card(name: str, data: Dataset, **extra) -> dict:
    from wme import __version__
    from wme.eval.scores import d4rl_dataset_scores, normalized_score

    task, kind = parse_name(name)
    returns = data.episode_returns()
    card = {
        "name": name, "task": task, "kind": kind, "size": data.size, "episodes": data.num_episodes,
        "return_mean": float(np.mean(returns)), "return_min": float(np.min(returns)),
        "return_max": float(np.max(returns)),
        "normalized_score_mean": normalized_score(task, float(np.mean(returns))),
        "d4rl_normalized_score": d4rl_dataset_scores().get(name),
        "terminals": int(data.terminals.sum()), "timeouts": int(data.timeouts.sum()),
        "wme_version": __version__,
        "medium_rule": f"first checkpoint with evaluated return >= {B.MEDIUM_FRACTION:.4f} x D4RL expert "
                       f"reference ({B.medium_threshold(task):.1f})",
    }
    card.update(extra)
    return card


class _Behaviour:
    """Where a build's policies come from: the shipped ones or a run trained in the cache."""

    def __init__(self, task, source, preset, seed, steps, train_missing, progress):
        if source not in SOURCES:
            raise ValueError(f"unknown source {source!r}; choose one of {list(SOURCES)}")
        self.task, self.source, self.progress, self.train_missing = task, source, progress, train_missing
        if source == "shipped":
            self.run = B.shipped_run(task)
            self.settings = {"source": "shipped", "command": self.run.get("command"), "config": self.run["config"]}
            self.identity = sha256_file(B.shipped_root() / task / B.RUN_FILE)
        else:
            self.run_dir = B.ensure_behaviour_run(task, preset, seed, steps, train_missing=train_missing,
                                                  progress=progress)
            cfg = json.loads((self.run_dir / "config.json").read_text())
            self.index = read_checkpoint_index(self.run_dir)
            self.settings = {"source": "train", "command": B.behaviour_command(task, preset, seed, steps),
                             "config": cfg["online"], "run_dir": str(self.run_dir)}
            self.identity = sha256_file(self.run_dir / "checkpoints.json")

    def checkpoint(self, kind: str) -> tuple[Path, dict, bool, str | None]:
        """(checkpoint dir, entry, rule_met, policy sha256) for a single-checkpoint kind."""
        if self.source == "shipped":
            d, entry, digest = B.shipped_policy(self.task, "medium" if kind == "medium-replay" else kind)
            return d, entry, bool(entry.get("rule_met", True)), digest
        entry, rule_met = B.select_checkpoint(self.index, kind, self.task)
        d = self.run_dir / "checkpoints" / entry["name"]
        return d, entry, rule_met, sha256_file(d / "policy.msgpack")

    def replay(self, medium_step: int, size: int) -> tuple[Dataset, dict]:
        if self.source == "train":
            data, digest = _replay_dataset(self.run_dir, medium_step, size)
            return data, {"replay_prefix_sha256": digest}
        from wme.agents.sac.online import config_from_dict

        cfg = config_from_dict(self.run["config"])
        run_dir = cache.behaviour_dir(self.task, cfg.seed, cfg.total_steps, tag="shipped")
        trained = cache.behaviour_dir(self.task, cfg.seed, cfg.total_steps, tag="d4rl")
        if (trained / "config.json").is_file() and \
                json.loads((trained / "config.json").read_text())["online"] == self.run["config"]:
            run_dir = trained  # the same seeded run, already trained here (`wme data behaviour`)
        B.train_to(cfg, run_dir, medium_step, train_missing=self.train_missing, progress=self.progress,
                   command=f"wme data build {self.task}-medium-replay")
        data, digest = _replay_dataset(run_dir, medium_step, size)
        want = self.run["medium_replay"]["sha256"]
        return data, {"replay_prefix_sha256": digest, "replay_matches_shipped_run": digest == want,
                      "replay_rebuilt_in": str(run_dir)}


def build_dataset(
    name: str,
    size: int = DEFAULT_SIZE,
    seed: int = 0,
    *,
    source: str = "shipped",
    behaviour_preset: str = "d4rl",
    behaviour_seed: int | None = None,
    behaviour_steps: int | None = None,
    train_missing: bool = True,
    progress: bool = True,
    force: bool = False,
    out_dir: str | os.PathLike | None = None,
    fmt: str = "hdf5",
    command: str | None = None,
) -> tuple[Path, dict]:
    """Build ``name``; returns (path of the file or Minari dataset, card). Skips work already done.

    Args:
      name: ``<task>-<kind>`` (see the module docstring).
      size: transitions per rollout dataset (medium-expert has 2 x size; medium-replay
        has at most size rows: the buffer prefix up to the medium checkpoint).
      seed: seeds the rollout environment and the policy's action noise.
      source: ``"shipped"`` (the policies in the package) or ``"train"`` (a behaviour run
        in the cache with ``behaviour_preset`` / ``behaviour_seed`` / ``behaviour_steps``,
        trained first, resumably, if missing and ``train_missing``).
      out_dir: where to write (default: the cache); fmt: ``"hdf5"`` or ``"minari"``.
      force: rebuild even when a file with the same settings exists.
    """
    task, kind = parse_name(name)
    size = int(size)
    if size <= 0:
        raise ValueError(f"size must be positive, got {size}")
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; choose one of {list(FORMATS)}")
    root = Path(out_dir) if out_dir is not None else cache.data_dir()
    path, card_file = root / f"{name}.hdf5", root / f"{name}.card.json"
    settings = {"size": size, "seed": int(seed), "source": source, "rollout_envs": rollout_envs(size)}
    if source == "train":
        settings.update(behaviour_preset=behaviour_preset, behaviour_seed=behaviour_seed,
                        behaviour_steps=behaviour_steps)
    t0 = time.perf_counter()
    beh = _Behaviour(task, source, behaviour_preset, behaviour_seed, behaviour_steps, train_missing, progress)
    settings["behaviour_sha256"] = beh.identity  # a new shipped policy or a retrained run rebuilds
    if fmt == "hdf5" and not force and path.is_file() and card_file.is_file():
        card = json.loads(card_file.read_text())
        if card.get("settings") == settings and card.get("sha256") == sha256_file(path):
            return path, card  # (another sha256: the file is not the card's, e.g. a rebuild was killed)
    extra: dict = {"behaviour": beh.settings}
    if kind == "medium-expert":
        from wme.data.loaders import load

        parts = []
        for sub in ("medium", "expert"):  # built (or found already built) beside it, then concatenated
            sub_path, sub_card = build_dataset(
                f"{task}-{sub}", size, seed, source=source, behaviour_preset=behaviour_preset,
                behaviour_seed=behaviour_seed, behaviour_steps=behaviour_steps, train_missing=train_missing,
                progress=progress, force=force, out_dir=out_dir)
            parts.append(load(sub_path))
            extra[f"{sub}_checkpoint"] = sub_card["behaviour_checkpoint"]
            extra[f"{sub}_policy_sha256"] = sub_card["policy_sha256"]
            extra[f"{sub}_card"] = {k: sub_card[k] for k in ("size", "episodes", "return_mean", "normalized_score_mean")}
            if sub == "medium":
                extra["medium_rule_met"] = sub_card["medium_rule_met"]
        data = Dataset.concatenate(parts)
    else:
        data, more = _single(beh, task, kind, size, seed, progress)
        extra.update(more)
    data = data.with_metadata(name=name, task=task, kind=kind, seed=int(seed), behaviour_source=source,
                              medium_rule_met=extra.get("medium_rule_met"))
    cmd = command or build_command(name, size, seed, retrain=source == "train",
                                   out=None if out_dir is None else str(out_dir), fmt=fmt)
    card = dataset_card(name, data, seed=int(seed), settings=settings, build_time_s=time.perf_counter() - t0,
                        command=cmd, **extra)
    root.mkdir(parents=True, exist_ok=True)
    if fmt == "minari":
        from wme.datasets.minari_export import write_minari

        target = write_minari(data, name, card, root if out_dir is not None else None)
        card["minari_dataset"] = str(target)
        write_json_atomic(root / f"{name}.minari.card.json", card)
        return target, card
    with atomic_path(path) as tmp:
        data.save(tmp)
        card["sha256"] = sha256_file(tmp)
    fault_point("dataset_card")  # a kill here leaves the new file under the old card: its sha256 tells
    write_json_atomic(card_file, card)
    return path, card


def _single(beh: _Behaviour, task: str, kind: str, size: int, seed: int, progress: bool) -> tuple[Dataset, dict]:
    d, entry, rule_met, digest = beh.checkpoint(kind)
    extra = {"behaviour_checkpoint": {k: entry[k] for k in entry if k not in ("seed", "eval_returns")},
             "policy_sha256": digest}
    if kind in ("medium", "medium-replay"):
        extra["medium_rule_met"] = bool(rule_met)
    if kind == "medium-replay":
        data, more = beh.replay(int(entry["step"]), size)
        extra.update(more)
        return data, extra
    if progress:
        logging.getLogger(__name__).info(f"rolling out {task}-{kind}: {size} transitions from the {beh.source} "
                                         f"policy at step {entry['step']} (evaluated return {entry['eval_return']:.1f})")
    return _rollout_dataset(task, d, size, seed, progress), extra
