"""``wme bench pendulum-control``: Algorithm 3 on the paper's pendulum, alpha 0 vs alpha > 0 over seeds
(:mod:`wme.bench.pendulum_control`). Every field of its config is an option; the Algorithm 3 settings are
named as in ``wme train`` (``--model.hidden-sizes``, ``--mstep-steps``, ...)."""

from __future__ import annotations

import dataclasses
import os
from typing import Annotated, Literal, Optional

import tyro

from wme.algorithms.optimization import OptimizationConfig
from wme.bench.pendulum_control import PendulumControlConfig, pendulum_control_preset
from wme.cli.train import GridConfig, grid_config


@dataclasses.dataclass(frozen=True)
class _ControlConfig(PendulumControlConfig):
    """PendulumControlConfig with Algorithm 3's settings as flat options, named as in ``wme train``
    (``--model.hidden-sizes``, ``--mstep-steps``; no ``--alpha``: the weight powers are ``--alphas``)."""

    optimization: Annotated[GridConfig, tyro.conf.arg(name="")] = GridConfig()
    """Algorithm 3's settings (alpha is set per cell)"""

    def library_config(self) -> PendulumControlConfig:
        opt = OptimizationConfig(**{f.name: getattr(self.optimization, f.name) for f in dataclasses.fields(OptimizationConfig)})
        return PendulumControlConfig(**{f.name: getattr(self, f.name) for f in dataclasses.fields(PendulumControlConfig)
                                        if f.name != "optimization"}, optimization=opt)


def _cli_config(cfg: PendulumControlConfig) -> _ControlConfig:
    return _ControlConfig(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(PendulumControlConfig)
                             if f.name != "optimization"}, optimization=grid_config(cfg.optimization))


@dataclasses.dataclass(frozen=True)
class BenchPendulumControl:
    """Algorithm 3 on the paper's pendulum (random-torque offline data), every (seed, alpha) cell
    resumable; writes summary.json (real returns of the final policies per alpha, the paired difference
    to alpha 0 with a bootstrap 95 % interval), report.md and learning_curves.png. Algorithm 3's settings
    are options named as in wme train."""

    PRESETS = ("smoke", "quick", "paper")
    DEFAULT_PRESET = "quick"

    preset: Literal["smoke", "quick", "paper"] = "quick"
    """smoke (seconds), quick (10 seeds at the pendulum's scale), paper (longer M-steps, the study's epochs)."""
    out: Optional[str] = None
    """Output directory (default runs/pendulum-control-PRESET); re-running resumes."""
    progress: bool = True
    """Progress bars (--no-progress: none)."""
    config: Annotated[_ControlConfig, tyro.conf.arg(name="")] = _ControlConfig()

    @classmethod
    def with_preset(cls, preset: str) -> "BenchPendulumControl":
        return cls(preset=preset, config=_cli_config(pendulum_control_preset(preset)))

    def run(self, command: str) -> int:
        from wme.bench.pendulum_control import run_pendulum_control

        out = self.out or os.path.join("runs", f"pendulum-control-{self.preset}")
        summary = run_pendulum_control(self.config.library_config(), out, progress=self.progress, command=command)
        refs = summary["results"]["references"]
        print(f"swing-up controller {refs['controller']['mean']:.2f}, random policy {refs['random']['mean']:.2f}")
        for a, r in summary["results"]["alphas"].items():
            d = r.get("vs_alpha0")
            diff = "" if d is None else f"  vs alpha 0: {d['mean']:+.2f}" + (
                "" if d["ci"] is None else f" [{d['ci'][0]:+.2f}, {d['ci'][1]:+.2f}]")
            print(f"alpha {a:>4}: real return {r['mean']:8.2f}{diff}")
        print(f"wrote {os.path.join(out, 'summary.json')}, report.md and learning_curves.png")
        return 0


__all__ = ["BenchPendulumControl"]
