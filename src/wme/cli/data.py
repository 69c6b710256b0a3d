"""``wme data info | build | behaviour | list``: inspect datasets, build D4RL-protocol datasets,
train behaviour runs. Each command is a dataclass; tyro turns its fields into options."""

from __future__ import annotations

import dataclasses
import json
import sys
from typing import Literal, Optional

from tyro.conf import Positional

Task = Literal["halfcheetah", "hopper", "walker2d"]
"""wme.data.names.TASKS (tests/test_cli_commands.py checks they agree)."""
Format = Literal["hdf5", "minari"]
"""wme.datasets.FORMATS."""
BehaviourPreset = Literal["d4rl", "smoke", "cpu", "paper"]
"""wme.datasets.behaviour.BEHAVIOUR_PRESETS."""
Logger = Literal["none", "tensorboard", "wandb"]
"""Where metrics go besides metrics.jsonl (wme.loggers)."""


@dataclasses.dataclass(frozen=True)
class DataInfo:
    """Size, episodes, return statistics and validation problems of a dataset."""

    path: Positional[str]
    """D4RL HDF5 file, Minari dataset directory or id (read from $MINARI_DATASETS_PATH), wme .npz, or a
    dataset name in the cache."""
    download: bool = False
    """Download a Minari id missing from $MINARI_DATASETS_PATH (needs network)."""

    def run(self, command: str) -> int:
        from wme.data.summary import inspect_path_status

        if self.download:
            from wme.data import fetch_minari

            fetch_minari(self.path)

        text, ok = inspect_path_status(self.path)
        print(text, file=sys.stdout if ok else sys.stderr)
        return 0 if ok else 2


@dataclasses.dataclass(frozen=True)
class DataBuild:
    """Build a D4RL-protocol dataset (<task>-<kind>, tasks halfcheetah / hopper / walker2d, kinds random /
    medium / medium-replay / expert / medium-expert) from the behaviour policies shipped with wme (no
    training; medium-replay re-runs the shipped run's seeded training to the medium step for its replay
    buffer). --retrain trains (resumably) a behaviour run in the cache instead. See wme.datasets.build
    for the rules."""

    name: Positional[str]
    """Dataset name, e.g. hopper-medium, walker2d-medium-expert."""
    size: int = 1_000_000
    """Transitions per rollout dataset (wme.datasets.DEFAULT_SIZE)."""
    seed: int = 0
    """Rollout seed."""
    out: Optional[str] = None
    """Directory for the file and its card (default: the cache, $WME_DATA_DIR)."""
    format: Format = "hdf5"
    """hdf5 (D4RL layout) or minari (a Minari dataset wme/<name>-v0, under --out if given)."""
    retrain: bool = False
    """Use a behaviour run trained here instead of the shipped policies."""
    behaviour_preset: BehaviourPreset = "d4rl"
    """With --retrain: the behaviour run's settings."""
    behaviour_steps: Optional[int] = None
    """With --retrain: SAC steps (default: the preset's)."""
    behaviour_seed: Optional[int] = None
    """With --retrain: the run's seed (default: the preset's)."""
    train: bool = True
    """Train a missing behaviour run (--no-train: fail instead of training anything)."""
    force: bool = False
    """Rebuild even if built with the same settings."""
    progress: bool = True
    """Progress bars (--no-progress: none)."""

    def run(self, command: str) -> int:
        from wme.data.names import build_command
        from wme.datasets import build_dataset

        source = "train" if self.retrain else "shipped"
        recorded = build_command(self.name, self.size, self.seed, retrain=self.retrain, out=self.out, fmt=self.format)
        path, card = build_dataset(
            self.name, size=self.size, seed=self.seed, source=source, behaviour_steps=self.behaviour_steps,
            behaviour_seed=self.behaviour_seed, behaviour_preset=self.behaviour_preset,
            train_missing=self.train, progress=self.progress, force=self.force,
            out_dir=self.out, fmt=self.format, command=recorded,
        )
        print(json.dumps({k: v for k, v in card.items() if k != "behaviour"}, indent=2))
        print(f"wrote {path}")
        return 0


@dataclasses.dataclass(frozen=True)
class DataBehaviour:
    """Train (or resume) a SAC behaviour run in a MuJoCo task; re-running with the same --out resumes."""

    task: Positional[Task]
    """The MuJoCo task."""
    steps: Optional[int] = None
    """Environment steps (default: the preset's)."""
    seed: Optional[int] = None
    """Default: the d4rl preset's seed for the task, else 0."""
    preset: BehaviourPreset = "d4rl"
    """d4rl: the per-task settings of the shipped policies; smoke / cpu / paper: generic sizes."""
    out: Optional[str] = None
    """Run directory (default: the cache's behaviour/ folder)."""
    logger: Logger = "none"
    """Also log the metrics to TensorBoard (<out>/tensorboard) or W&B, with metrics.jsonl's names."""
    progress: bool = True
    """Progress bars (--no-progress: none)."""

    def run(self, command: str) -> int:
        from wme.agents.sac import train_online
        from wme.data import cache
        from wme.datasets.behaviour import behaviour_config
        from wme.eval.scores import task_of

        task = task_of(self.task)
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"--steps must be a positive number of environment steps, got {self.steps}")
        cfg = behaviour_config(task, self.preset, seed=self.seed, total_steps=self.steps)
        out = self.out or str(cache.behaviour_dir(task, cfg.seed, cfg.total_steps, tag=self.preset))
        summary = train_online(cfg, out, progress=self.progress, logger=self.logger)
        print(json.dumps({k: v for k, v in summary.items() if k != "checkpoints"}, indent=2))
        print(f"run directory: {out}")
        return 0


@dataclasses.dataclass(frozen=True)
class DataList:
    """Datasets built in the cache ($WME_DATA_DIR), with their cards."""

    def run(self, command: str) -> int:
        from wme.checked_io import read_json_file
        from wme.data import cache

        root = cache.data_dir()
        cards = sorted(root.glob("*.card.json")) if root.is_dir() else []
        print(f"dataset cache: {root}")
        if not cards:
            print("(no built datasets; build one with `wme data build hopper-medium --size 200000`)")
        for c in cards:
            card = read_json_file(c, "dataset card")
            d4rl = card.get("d4rl_normalized_score")
            print(f"{card['name']:<26} {card['size']:>8} rows {card['episodes']:>5} episodes  "
                  f"return {card['return_mean']:9.1f}  normalized {card['normalized_score_mean']:6.1f}"
                  + ("" if d4rl is None else f"  (D4RL's data ~{d4rl:g})"))
        return 0

