"""``wme evaluate pendulum`` (the paper's pendulum policy-evaluation study, Fig. 1) and
``wme bench ope`` (the DOPE-style off-policy evaluation benchmark). Every field of the study's
config is an option (``--seeds 0 1 2``, ``--methods erm simplified``, ...) whose default is the
chosen ``--preset``'s."""

from __future__ import annotations

import dataclasses
import os
import shlex
from typing import Annotated, Literal, Optional

import tyro

from wme.bench.ope import OPEConfig, ope_preset
from wme.bench.pendulum import PendulumStudyConfig, pendulum_preset

Flat = tyro.conf.arg(name="")
"""A nested config whose fields are options without a prefix (``--seeds``, not ``--study.seeds``)."""


@dataclasses.dataclass(frozen=True)
class EvaluatePendulum:
    """ERM vs Algorithm 2 (simplified) vs Algorithm 1 (full: ours, a descent method on L_hat from Algorithm 2's
    result; full_from_erm: the descent from ERM; full_authors: the authors' variant; full_weighted_fit: the
    old scheme) on the paper's pendulum (Fig. 1): estimates
    of the swing-up controller's return from random-torque data, per seed and method.
    Re-running with the same --out resumes."""

    PRESETS = ("smoke", "quick", "paper")
    DEFAULT_PRESET = "quick"

    preset: Literal["smoke", "quick", "paper"] = "quick"
    """smoke (seconds), quick (make demo, minutes), paper (the paper's settings)."""
    out: Optional[str] = None
    """Output directory (default runs/pendulum-PRESET); re-running resumes."""
    progress: bool = True
    """Progress bars (--no-progress: none)."""
    workers: int = 1
    """Seeds run at once in spawned processes (1: in turn, in this process; make demo uses 2). The
    results do not depend on it."""
    study: Annotated[PendulumStudyConfig, Flat] = PendulumStudyConfig()

    @classmethod
    def with_preset(cls, preset: str) -> "EvaluatePendulum":
        return cls(preset=preset, study=pendulum_preset(preset))

    def run(self, command: str) -> int:
        from wme.bench.pendulum import run_pendulum_study

        out = self.out or os.path.join("runs", f"pendulum-{self.preset}")
        summary = run_pendulum_study(self.study, out, progress=self.progress, command=command,
                                     workers=self.workers)
        print(f"true return {summary['true_return']:.2f}")
        for name, m in summary["methods"].items():
            print(f"{name:>10}: estimate {m['mean']:8.2f} +- {m['std']:.2f}   |error| {m['abs_error_mean']:.2f}")
        print(f"wrote {os.path.join(out, 'summary.json')}, report.md and figures")
        return 0


@dataclasses.dataclass(frozen=True)
class BenchOPE:
    """DOPE-style off-policy evaluation benchmark: ERM vs weighted-model estimates of SAC checkpoints'
    discounted returns, against their true values from real episodes (absolute error, Spearman,
    regret@1). Re-running with the same --out resumes."""

    PRESETS = ("smoke", "cpu", "paper")
    DEFAULT_PRESET = "cpu"

    preset: Literal["smoke", "cpu", "paper"] = "cpu"
    """smoke (seconds), cpu (this machine's scale), paper (the full data)."""
    backend: Literal["local", "ray"] = "local"
    """Run the (dataset, seed) cells here, or as Ray tasks."""
    ray_address: Optional[str] = None
    """Ray cluster address (default: $RAY_ADDRESS or a local instance)."""
    out: Optional[str] = None
    """Output directory (default runs/ope-PRESET); re-running resumes."""
    progress: bool = True
    """Progress bars (--no-progress: none)."""
    config: Annotated[OPEConfig, Flat] = OPEConfig()

    @classmethod
    def with_preset(cls, preset: str) -> "BenchOPE":
        return cls(preset=preset, config=ope_preset(preset))

    def resolved_config(self, command: str) -> OPEConfig:
        """The config a run uses: methods whose optional extra is missing left out of the default
        methods (one logged line), refused (the install line) where ``command`` names them in --methods."""
        from wme.baselines.fqe import FQE_EXTRA_HINT, fqe_available
        from wme.cli.conventions import optional_methods

        explicit = any(a.split("=")[0] == "--methods" for a in shlex.split(command))
        methods = optional_methods(self.config.methods, explicit=explicit,
                                   extras={"fqe": (self.config.fqe.backend == "jax" or fqe_available(),
                                                   FQE_EXTRA_HINT.split(": ", 1)[-1])})
        return self.config if methods == tuple(self.config.methods) else dataclasses.replace(self.config, methods=methods)

    def run(self, command: str) -> int:
        from wme.bench.ope import run_ope_benchmark

        cfg = self.resolved_config(command)
        out = self.out or os.path.join("runs", f"ope-{self.preset}")
        summary = run_ope_benchmark(cfg, out, progress=self.progress, backend=self.backend,
                                    ray_address=self.ray_address, command=command)
        for name, d in summary["datasets"].items():
            for m, md in d["methods"].items():
                print(f"{name:<24} {m:<22} |err| {md['abs_error']['mean']:8.1f}  spearman "
                      f"{_num(md['spearman']['mean']):6.2f}  regret@1 {_num(md['regret_at_1']['mean']):5.2f}")
        print(f"wrote {os.path.join(out, 'summary.json')}, report.md and scatter.png")
        return 0


def _num(x) -> float:
    return float("nan") if x is None else x
