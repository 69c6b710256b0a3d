"""``wme train`` (Algorithm 3 on one dataset) and ``wme bench d4rl`` (the Table 1 grid).

Every field of :class:`~wme.algorithms.optimization.OptimizationConfig` is an option: the flat
ones as ``--FIELD`` (``--alpha``, ``--mstep_steps``, ...), the nested configs as ``--model.FIELD``,
``--ratio.FIELD``, ``--error.FIELD`` and ``--sac.FIELD``. Their defaults are the chosen
``--preset``'s; a field given on the command line overrides it. The work is done by
:func:`wme.algorithms.optimization.optimize` and :func:`wme.bench.d4rl.run_d4rl_grid`.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import sys
from typing import Annotated, Literal, Optional

import tyro

from wme.algorithms.optimization import OptimizationConfig, optimization_preset
from wme.cli.data import Logger

Preset = Literal["smoke", "cpu", "paper", "authors"]
"""wme.algorithms.optimization.PRESETS."""
FlatConfig = Annotated[OptimizationConfig, tyro.conf.arg(name="")]


@dataclasses.dataclass(frozen=True)
class GridConfig(OptimizationConfig):
    """OptimizationConfig without ``--alpha`` (a grid's weight powers are ``--alphas``)."""

    alpha: Annotated[float, tyro.conf.Suppress] = 0.0


def grid_config(cfg: OptimizationConfig) -> GridConfig:
    return GridConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(OptimizationConfig)})


def _default_out(dataset: str, alpha: float, seed: int, preset: str) -> str:
    name = os.path.basename(dataset.rstrip("/")).rsplit(".", 1)[0] or "dataset"
    return os.path.join("runs", f"train-{name}-alpha{alpha:g}-seed{seed}-{preset}")


def _required_alpha(cfg: OptimizationConfig) -> OptimizationConfig:
    """A copy of ``cfg`` whose ``alpha`` is tyro's MISSING, so that ``--alpha`` is required and shown so
    (set without ``__post_init__``: tyro builds the real config, checked, from the parsed values)."""
    cfg = copy.copy(cfg)
    object.__setattr__(cfg, "alpha", tyro.MISSING)
    return cfg


@dataclasses.dataclass(frozen=True)
class Train:
    """Algorithm 3 of Hishinuma & Senda (2021): ERM model + M-step, then E-step (weighted re-fit with
    w^alpha) + M-step, SAC in the penalised model MDP. --dataset and --alpha are required.
    Re-running with the same --out resumes."""

    PRESETS = ("smoke", "cpu", "paper", "authors")
    DEFAULT_PRESET = "cpu"
    HELP_FIRST = ("dataset", "alpha", "preset", "seed", "out", "logger", "mstep_steps")

    dataset: str
    """Dataset: a name in the cache (e.g. hopper-medium), a file path, or a Minari id (e.g.
    mujoco/hopper/medium-v0, read from $MINARI_DATASETS_PATH)."""
    preset: Preset = "cpu"
    """smoke (seconds), cpu (this machine), paper (the authors' settings), authors (the authors' code at a
    CPU-sized M-step)."""
    seed: int = 0
    """PRNG seed of the run."""
    task: Optional[str] = None
    """hopper / walker2d / halfcheetah / pendulum (default: from the dataset; one that contradicts the
    dataset's metadata is refused)."""
    out: Optional[str] = None
    """Run directory (default runs/train-DATASET-alphaA-seedS-PRESET)."""
    download: bool = False
    """Download a Minari id missing from $MINARI_DATASETS_PATH (needs network)."""
    logger: Logger = "none"
    """Also log the metrics to TensorBoard (<out>/tensorboard) or W&B, with metrics.jsonl's names."""
    progress: bool = True
    """Progress bars (--no-progress: none)."""
    select: Literal["last", "ope"] = "last"
    """The run's policy: the last one, or the snapshot with the highest off-policy estimate (weighted model,
    alpha 0.2, from the dataset alone); summary.json records both."""
    config: FlatConfig = OptimizationConfig()

    @classmethod
    def with_preset(cls, preset: str) -> "Train":
        return cls(dataset=tyro.MISSING, preset=preset, config=_required_alpha(optimization_preset(preset)))

    def run(self, command: str) -> int:
        from wme.algorithms.optimization import optimize

        from wme.data import fetch_minari

        cfg = self.config
        if self.download:
            fetch_minari(self.dataset)
        out = self.out or _default_out(self.dataset, cfg.alpha, self.seed, self.preset)
        from wme.selection.run import select_run_policy

        res = optimize(self.seed, self.dataset, self.task, cfg, out_dir=out, progress=self.progress,
                       logger=self.logger)
        res = select_run_policy(res, self.select, data=self.dataset, train_preset=self.preset,
                                progress=self.progress)
        s = res.summary
        print(json.dumps({k: s[k] for k in ("dataset", "task", "alpha", "seed", "normalized_score", "return_mean",
                                             "return_std", "b_hat", "h_min")}, indent=2))
        if self.select != "last":
            sel = s["selection"]
            print(f"policy: snapshot {sel['chosen']['snapshot']} (--select {self.select}; normalized score "
                  f"{sel['chosen']['normalized_score']:.1f}, the last snapshot's {sel['last']['normalized_score']:.1f})")
        print(f"run directory: {out} (summary.json, metrics.jsonl, fig2.png, policy/, snapshots/)")
        return 0


@dataclasses.dataclass(frozen=True)
class BenchD4RL:
    """Runs `wme train` for every (dataset, alpha, seed) cell (resumable) and writes report.md /
    report.json with our scores beside the paper's Table 1. Build the datasets first:
    `wme data build hopper-medium`. The config options override the preset in every cell."""

    PRESETS = ("smoke", "cpu", "paper", "authors")
    DEFAULT_PRESET = "cpu"
    HELP_FIRST = ("datasets", "alphas", "seeds", "preset", "out", "workers", "logger", "mstep_steps")

    datasets: Optional[tuple[str, ...]] = None
    """Dataset names or paths (default: the 12 of Table 1)."""
    alphas: tuple[float, ...] = (0.0, 0.2)
    """Weight powers alpha, one column each."""
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Seeds of the runs (the authors': 1-5; a grid's later seeds, e.g. 4 5, run in parts; a range A-B
    works too)."""
    preset: Preset = "cpu"
    """smoke (seconds), cpu (this machine), paper (the authors' settings), authors (the authors' code at a
    CPU-sized M-step)."""
    backend: Literal["local", "ray"] = "local"
    """Run the cells here, or as Ray tasks."""
    ray_address: Optional[str] = None
    """Ray cluster address (default: $RAY_ADDRESS or a local instance)."""
    workers: int = 1
    """Local backend: cells run at once in spawned processes (1 = in turn, in this process)."""
    out: Optional[str] = None
    """Output directory (default runs/d4rl-PRESET); re-running resumes."""
    logger: Logger = "none"
    """Also log every cell's metrics to TensorBoard (<cell>/tensorboard) or W&B."""
    progress: bool = True
    """Progress bars (--no-progress: none)."""
    report_only: bool = False
    """Run nothing: write the report of the cells finished so far (e.g. of a grid running elsewhere)."""
    config: Annotated[GridConfig, tyro.conf.arg(name="")] = GridConfig()

    @classmethod
    def with_preset(cls, preset: str) -> "BenchD4RL":
        return cls(preset=preset, config=grid_config(optimization_preset(preset)))

    def overrides(self) -> dict:
        """The config fields given on the command line: those that differ from the preset's."""
        base = optimization_preset(self.preset)
        return {f.name: getattr(self.config, f.name) for f in dataclasses.fields(OptimizationConfig)
                if f.name != "alpha" and getattr(self.config, f.name) != getattr(base, f.name)}

    def run(self, command: str) -> int:
        from wme.bench.d4rl import DEFAULT_DATASETS, report_markdown, run_d4rl_grid

        out = self.out or os.path.join("runs", f"d4rl-{self.preset}")
        seeds = tuple(int(s) for s in self.seeds)
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"--seeds must be distinct seeds, got {list(seeds)}")
        report = run_d4rl_grid(tuple(self.datasets or DEFAULT_DATASETS), tuple(self.alphas), seeds, self.preset,
                               out, backend=self.backend, ray_address=self.ray_address, overrides=self.overrides(),
                               progress=self.progress, workers=self.workers, logger=self.logger,
                               report_only=self.report_only)
        sys.stdout.write(report_markdown(report))
        print(f"wrote {os.path.join(out, 'report.md')}, report.json and report.png")
        failed = any(o["failed"] for r in report["rows"].values() for o in r["ours"].values())
        return 1 if failed and not self.report_only else 0
