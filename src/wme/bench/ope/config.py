"""The settings of the OPE benchmark: :class:`OPEConfig` (with the model and ratio configurations it
resolves to and its method names) and the named presets of :func:`ope_preset`."""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Annotated, Literal, Optional

import tyro

from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.baselines.fqe import FQEConfig


OPEMethod = Literal["erm", "simplified", "fqe"]
OPE_METHODS = typing.get_args(OPEMethod)
"""The OPE benchmark's estimators: the ERM model, Algorithm 2 once per alpha, and FQE (wme's JAX backend or
d3rlpy's, the optional extra ``wme[fqe]``)."""

PolicySet = Literal["shipped", "behaviour"]
POLICY_SETS = typing.get_args(PolicySet)
"""Where the target policies come from: the shipped DOPE-sized set of each task
(:mod:`wme.bench.ope.targets`, datasets built from the shipped behaviour policies), or the checkpoints of a
behaviour run trained in the cache (``behaviour_preset``; the smoke preset's tiny run)."""


@dataclasses.dataclass(frozen=True)
class OPEConfig:
    """Settings of the OPE benchmark (defaults: the ``cpu`` preset)."""

    datasets: tuple[str, ...] = ("hopper-medium", "walker2d-medium", "halfcheetah-medium")
    """cached dataset names (built with ``wme data build`` if missing)"""
    num_policies: Annotated[int, tyro.conf.arg(aliases=("--policies",))] = 11
    """K target policies per dataset (shipped set: K of its 11 spread over their values; behaviour set:
    checkpoints spread over the return ranks)"""
    policy_set: PolicySet = "shipped"
    """shipped (the package's 11 target policies per task, datasets from the shipped behaviour policies) or
    behaviour (checkpoints of a behaviour run trained in the cache); one of POLICY_SETS"""
    methods: tuple[OPEMethod, ...] = ("erm", "simplified", "fqe")
    """erm, simplified (Algorithm 2) and/or fqe (Fitted Q-Evaluation; on FQE's d3rlpy backend it needs pip
    install 'wme[fqe]', and the command line leaves it out of the default methods where that is not
    installed, and says so)"""
    alphas: tuple[float, ...] = (0.2, 1.0)
    """powers of the weight for the simplified method"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """model-fitting seeds (also pick the data subsample); a range A-B works too"""
    gamma: float = 0.99
    """discount of the evaluated return"""
    horizon: int = 1000
    """steps of the real and the model episodes"""
    true_episodes: int = 20
    """real episodes per target policy for its true return (at least; see true_se_fraction)"""
    true_se_fraction: Optional[float] = 0.02
    """more real episodes (doubling, up to max_true_episodes) for each policy whose true return's standard
    error exceeds this fraction of the range of the true returns; None: exactly true_episodes"""
    max_true_episodes: int = 320
    """cap of those extra episodes"""
    model_episodes: int = 50
    """Monte-Carlo episodes in the model per estimate"""
    max_transitions: Optional[int] = 20_000
    """episodes drawn at random (per seed) until this many rows; None = the whole dataset"""
    num_iterations: int = 2
    """K iterations of Algorithm 2"""
    refit_max_epochs: int = 10
    """epochs of each weighted re-fit (warm-started from the ERM model)"""
    num_sim_samples: int = 500
    """simulated (s, a) per density-ratio fit (one per restart chain)"""
    sim_burn_in: Optional[int] = 300
    """restart-chain burn-in (TV to d^pi <= gamma^burn_in = 0.049 at 300; None: the 1e-3 default,
    688 steps at gamma 0.99, which costs more and dominates the run time)"""
    members: Annotated[int, tyro.conf.arg(name="model.num_members")] = 5
    """ensemble members"""
    elites: Annotated[int, tyro.conf.arg(name="model.num_elites")] = 3
    """elite members"""
    hidden: Annotated[tuple[int, ...], tyro.conf.arg(name="model.hidden_sizes")] = (128, 128, 128)
    """hidden widths of each member"""
    model_max_epochs: Annotated[int, tyro.conf.arg(name="model.max_epochs")] = 60
    """maximum epochs of the ERM fit (early stopping on a 10% hold-out)"""
    ratio_hidden: Annotated[tuple[int, ...], tyro.conf.arg(name="ratio.hidden_sizes")] = (64, 64)
    """hidden widths of the density-ratio MLP classifier"""
    divergence_factor: Optional[float] = wrollout.DEFAULT_DIVERGENCE_FACTOR
    """a model episode ends (the diverged step's reward and all later ones not counted) once a state
    leaves the data's per-dimension range [min_j, max_j] widened by factor x (max_j - min_j) on each
    side (wme.rollout.divergence_bounds, default 1.0); None: only non-finite values or |s| > 1e10 end
    it. Needed for tasks without a termination rule (HalfCheetah), whose 1000-step model rollouts
    otherwise explode (estimates of -3e8 under the 1e10 rule)."""
    dataset_size: int = 200_000
    """size used when a missing dataset is built"""
    behaviour_steps: Optional[int] = None
    """SAC steps of the behaviour run whose checkpoints are the target policies (None: the preset's)"""
    behaviour_preset: Literal["d4rl", "smoke", "cpu", "paper"] = "d4rl"
    """preset of that behaviour run (wme.datasets.behaviour); it is trained in the cache if missing"""
    fqe: FQEConfig = FQEConfig()
    """FQE's settings (d3rlpy's defaults with standardised states and 100,000 gradient steps = 1,000 target
    copies; the estimate after each tenth of the steps is recorded)"""

    def __post_init__(self):
        bad = [m for m in self.methods if m not in OPE_METHODS]
        if bad or not self.methods:
            raise ValueError(f"methods must be a non-empty subset of {', '.join(OPE_METHODS)}, got {list(self.methods)}")
        if self.policy_set not in POLICY_SETS:
            raise ValueError(f"unknown policy_set {self.policy_set!r}; choose one of {list(POLICY_SETS)}")
        if self.true_se_fraction is not None and not (math.isfinite(self.true_se_fraction)
                                                      and self.true_se_fraction > 0):
            raise ValueError(f"true_se_fraction must be a positive number or None, got {self.true_se_fraction}")
        if self.max_true_episodes < self.true_episodes:
            raise ValueError(f"max_true_episodes ({self.max_true_episodes}) must be >= true_episodes "
                             f"({self.true_episodes})")
        if not self.datasets:
            raise ValueError("datasets must name at least one dataset")
        if not self.seeds:
            raise ValueError("seeds must hold at least one seed")
        if self.num_policies < 2:
            raise ValueError(f"num_policies must be >= 2 (Spearman and regret@1 compare policies), "
                             f"got {self.num_policies}")
        if "simplified" in self.methods and not self.alphas:
            raise ValueError("the simplified method needs at least one alpha")
        if any(not (math.isfinite(a) and a >= 0) for a in self.alphas):
            raise ValueError(f"alphas must be finite and >= 0, got {list(self.alphas)}")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if self.divergence_factor is not None and not (math.isfinite(self.divergence_factor)
                                                       and self.divergence_factor >= 0):
            raise ValueError(f"divergence_factor must be a finite number >= 0 or None, got {self.divergence_factor}")

    def model_config(self) -> wmodels.EnsembleConfig:
        return wmodels.mopo_model_config(num_members=self.members, num_elites=self.elites,
                                         hidden_sizes=tuple(self.hidden), max_epochs=self.model_max_epochs)

    def ratio_config(self) -> wratio.RatioConfig:
        return wratio.d4rl_ratio_config(hidden_sizes=tuple(self.ratio_hidden), learning_rate=1e-3, max_epochs=200)

    def evaluation_kwargs(self, task: Optional[str]) -> dict:
        """The keywords of :func:`wme.evaluate_policy` for a model-based estimate with these settings (discount,
        horizon, model and ratio networks, Algorithm 2's budget, the divergence box); ``task`` names the
        termination rule of the model episodes."""
        return dict(gamma=self.gamma, task=task, horizon=self.horizon, model_config=self.model_config(),
                    ratio_config=self.ratio_config(), eval_episodes=self.model_episodes,
                    num_iterations=self.num_iterations, refit_max_epochs=self.refit_max_epochs,
                    num_sim_samples=self.num_sim_samples, sim_burn_in=self.sim_burn_in,
                    divergence_factor=self.divergence_factor)

    def method_names(self) -> list[str]:
        names = ["erm"] if "erm" in self.methods else []
        if "simplified" in self.methods:
            names += [f"simplified_alpha{a:g}" for a in self.alphas]
        if "fqe" in self.methods:
            names.append("fqe")
        return names

    def model_methods(self) -> list[str]:
        """The method names whose estimates come from a learned model (all but fqe)."""
        return [m for m in self.method_names() if m != "fqe"]


def ope_preset(name: str, **overrides) -> OPEConfig:
    """smoke: < 1 min (tests; a smoke-built hopper dataset, a tiny behaviour run's checkpoints); cpu: the CPU
    study (the shipped 11-policy sets); paper: full data."""
    presets = {
        "smoke": dict(datasets=("hopper-medium",), num_policies=3, seeds=(0,), horizon=100, true_episodes=3,
                      model_episodes=20, max_transitions=None, num_iterations=1, refit_max_epochs=3,
                      num_sim_samples=200, sim_burn_in=50, members=2, elites=1, hidden=(32, 32), model_max_epochs=10,
                      ratio_hidden=(16,), dataset_size=400, behaviour_steps=None, behaviour_preset="smoke",
                      policy_set="behaviour", true_se_fraction=None,
                      fqe=FQEConfig(n_steps=300, hidden_sizes=(32, 32), target_update_interval=20)),
        "cpu": dict(),
        "paper": dict(max_transitions=None, members=7, elites=5,
                      model_max_epochs=1000, num_iterations=5, num_sim_samples=2000, sim_burn_in=None, refit_max_epochs=100, true_episodes=100,
                      model_episodes=1000, hidden=(200, 200, 200, 200), dataset_size=1_000_000, behaviour_steps=1_000_000,
                      behaviour_preset="paper", ratio_hidden=(256, 256, 256, 256),
                      fqe=FQEConfig(n_steps=100_000)),
    }
    if name not in presets:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
    return OPEConfig(**{**presets[name], **overrides})


__all__ = ["OPEMethod", "OPE_METHODS", "OPEConfig", "POLICY_SETS", "PolicySet", "ope_preset"]
