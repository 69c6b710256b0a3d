"""The settings of the pendulum policy-evaluation study (experiments.md [E0], [E1]):
:class:`PendulumStudyConfig` (with the evaluation, model and ratio configurations it resolves to) and
the named presets of :func:`pendulum_preset`."""

from __future__ import annotations

import dataclasses
import typing
from typing import Annotated, Any, Literal, Optional

import tyro

from wme import models as wmodels
from wme import ratio as wratio
from wme.algorithms.evaluation import EvaluationConfig

StudyMethod = Literal["erm", "simplified", "full", "full_from_erm", "full_authors", "full_weighted_fit"]
STUDY_METHODS = typing.get_args(StudyMethod)
"""The study's method names, in report order: erm, simplified (Algorithm 2), full (Algorithm 1, the
descent scheme from Algorithm 2's result), full_from_erm (the descent from the ERM fit, an ablation),
full_authors (Algorithm 1 as the authors' code: the z-term only in the early-stopping score),
full_weighted_fit (the earlier scheme centred at Algorithm 2's re-fit, an ablation)."""

_FULL_SCHEME_OF = {"full": {}, "full_from_erm": {"full_start": "erm"}, "full_authors": {"full_scheme": "authors"},
                   "full_weighted_fit": {"full_scheme": "weighted_fit"}}
"""Study method -> the EvaluationConfig fields that select it (empty: the library default, the descent
from Algorithm 2's result)."""


@dataclasses.dataclass(frozen=True)
class PendulumStudyConfig:
    """Settings of the pendulum policy-evaluation study (experiments.md [E0] "Pendulum", 4.1).

    Defaults are the authors' settings (EvaluationConfig's defaults: 10 iterations, 1000
    simulated samples, MLP ratio, best-weighted-loss checkpoint) with 5 seeds.
    """

    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds of the offline data and of the fits; one estimate per seed and method."""
    methods: tuple[StudyMethod, ...] = ("erm", "simplified", "full", "full_authors")
    """Methods to run (subset of STUDY_METHODS: erm, simplified, full, full_from_erm, full_authors,
    full_weighted_fit).
    ERM is always fitted and reported: it is the common start of the weighted methods."""
    noise_std: float = 0.0
    """Std of the Gaussian torque noise of the target swing-up policy (0 = deterministic)."""
    num_offline_episodes: int = 5
    """Offline episodes of 200 random-torque steps per seed (experiments.md [E0]: 5 -> N = 1000)."""
    num_iterations: int = 10
    """K outer iterations of Algorithms 1 and 2 (checkpoints theta_0..theta_K; for full, the descent
    scheme, at most K accepted steps)."""
    erm_max_epochs: int = 50_000
    """Epoch cap of the ERM fit (early stopping, patience 20, usually stops far earlier)."""
    refit_max_epochs: int = 10_000
    """Epoch cap of each weighted re-fit (warm-started, early stopping)."""
    full_refit_max_epochs: Optional[int] = None
    """Algorithm 1: epoch cap of each surrogate re-fit (None: refit_max_epochs)."""
    eval_episodes: int = 1000
    """Monte-Carlo episodes (200 steps) in the model for each estimate eta_{P_theta}^pi."""
    num_sim_samples: int = 1000
    """Simulated (s, a) ~ d^pi_theta per iteration for the density ratio (also the number of
    simulated states drawn in Fig. 1(c))."""
    sim_num_chains: Optional[int] = None
    """Restart chains behind the num_sim_samples draws (None: one draw per chain; C: ceil(num_sim_samples / C)
    draws per chain, sim_stride steps apart)."""
    sim_stride: int = 1
    """Steps between the recorded draws of one chain (with sim_num_chains)."""
    lsdg_num_chains: int = 500
    """Algorithm 1: restart chains of the LSDG estimate of z."""
    lsdg_num_steps: int = 200
    """Algorithm 1: recorded steps per LSDG chain."""
    ratio_max_epochs: int = 1000
    """Epoch cap of each density-ratio fit (early stopping, patience 20)."""
    model_hidden_sizes: Annotated[tuple[int, ...], tyro.conf.arg(name="model.hidden_sizes")] = (8,)
    """Hidden widths of the tanh dynamics model (authors' code: one layer of 8; the paper's text:
    "two-layer neural networks with 8 units")."""
    divergence_factor: Optional[float] = None
    """The divergence rule of the model rollouts. None (this study's default): only non-finite states
    or |s| > 1e10 end a rollout, as in the paper's pendulum study: the pendulum's states are bounded
    (|theta_dot| <= 8), and the data-relative box of ``wme.rollout.divergence_bounds`` (the library's
    default elsewhere), fitted to five random-torque episodes, restarts the restart chains wherever
    the swing-up policy's simulated states leave that data, which changes the weights and raised the
    methods' absolute errors on the quick preset (docs/experiments.md). A number f: that box, widened
    by f x the data's range."""
    evaluation_overrides: tuple[tuple[str, Any], ...] = ()
    """Further (field, value) pairs for EvaluationConfig (e.g. (("alpha", 0.5),) or
    (("full_descent_max_backtracks", 6),)); the fields above, ``method`` and Algorithm 1's scheme
    (``full_scheme``, ``full_proximal_centre``: choose it with the method name) cannot be given here."""
    true_return_episodes: int = 100
    """Real episodes (200 steps) for the true discounted return (experiments.md [E0]: 100)."""
    true_return_seed: int = 0
    """Seed of the real episodes (true return and Fig. 1(a))."""
    plot_real_episodes: int = 20
    """Real episodes whose states are drawn as 'real future states' in Fig. 1(a)."""
    stationarity: bool = True
    """Measure every returned model's ||grad (L_hat + R)|| and L_hat under fresh weights (the
    stationarity figures; it adds a compilation to every process and time to every cell). ``make demo``
    turns it off (``--no-stationarity``); a run may switch it between resumptions (cells run without it
    report no stationarity)."""

    def __post_init__(self):
        if len(self.seeds) == 0:
            raise ValueError("seeds must contain at least one seed, e.g. seeds=(0,)")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct, got {self.seeds}")
        if len(self.methods) == 0:
            raise ValueError(f"methods must contain at least one of {STUDY_METHODS}")
        bad = [m for m in self.methods if m not in STUDY_METHODS]
        if bad:
            raise ValueError(f"unknown method(s) {bad}; choose from {STUDY_METHODS}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must be distinct, got {self.methods}")
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        positive = ("num_offline_episodes", "num_iterations", "erm_max_epochs", "refit_max_epochs",
                    "eval_episodes", "num_sim_samples", "lsdg_num_chains", "lsdg_num_steps",
                    "ratio_max_epochs", "sim_stride", "plot_real_episodes")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if len(self.model_hidden_sizes) == 0 or any(int(h) < 1 for h in self.model_hidden_sizes):
            raise ValueError(f"model_hidden_sizes must be positive widths, got {self.model_hidden_sizes}")
        if self.true_return_episodes < 2:
            raise ValueError(f"true_return_episodes must be >= 2 (for a standard error), got {self.true_return_episodes}")
        if self.sim_num_chains is not None and self.sim_num_chains < 1:
            raise ValueError(f"sim_num_chains must be >= 1 or None, got {self.sim_num_chains}")
        if self.full_refit_max_epochs is not None and self.full_refit_max_epochs < 1:
            raise ValueError(f"full_refit_max_epochs must be >= 1 or None, got {self.full_refit_max_epochs}")
        valid = {f.name for f in dataclasses.fields(EvaluationConfig)}
        own = {"method", "num_iterations", "refit_max_epochs", "full_refit_max_epochs", "eval_episodes",
               "num_sim_samples", "sim_num_chains", "sim_stride", "lsdg_num_chains", "lsdg_num_steps",
               "divergence_factor"}
        schemes = {"full_scheme", "full_proximal_centre", "full_start"}
        for item in self.evaluation_overrides:
            if not (isinstance(item, tuple) and len(item) == 2):
                raise ValueError(f"evaluation_overrides must be (field, value) pairs, got {item!r}")
            if item[0] not in valid:
                raise ValueError(f"evaluation_overrides: {item[0]!r} is not an EvaluationConfig field; valid: {sorted(valid)}")
            if item[0] in own:
                raise ValueError(f"evaluation_overrides: set {item[0]!r} with the PendulumStudyConfig field instead")
            if item[0] in schemes:
                raise ValueError(f"evaluation_overrides: {item[0]!r} is chosen by the method name "
                                 "(full, full_from_erm, full_authors, full_weighted_fit)")

    @property
    def run_methods(self) -> tuple[str, ...]:
        """The methods actually run, in canonical order: always erm, then the weighted ones."""
        return ("erm",) + tuple(m for m in STUDY_METHODS[1:] if m in self.methods)

    def evaluation_config(self, method: str) -> EvaluationConfig:
        """The EvaluationConfig of study method ``method`` (full_from_erm / full_authors / full_weighted_fit:
        method "full" with full_start "erm" / that full_scheme)."""
        if method not in STUDY_METHODS:
            raise ValueError(f"unknown method {method!r}; choose from {STUDY_METHODS}")
        extra = dict(_FULL_SCHEME_OF.get(method, {}))
        return dataclasses.replace(
            EvaluationConfig(), method="full" if method in _FULL_SCHEME_OF else method, **extra,
            num_iterations=int(self.num_iterations),
            refit_max_epochs=int(self.refit_max_epochs), full_refit_max_epochs=self.full_refit_max_epochs,
            eval_episodes=int(self.eval_episodes), num_sim_samples=int(self.num_sim_samples),
            sim_num_chains=self.sim_num_chains, sim_stride=int(self.sim_stride),
            lsdg_num_chains=int(self.lsdg_num_chains), lsdg_num_steps=int(self.lsdg_num_steps),
            divergence_factor=self.divergence_factor, **dict(self.evaluation_overrides),
        )

    def model_config(self) -> wmodels.EnsembleConfig:
        """The authors' pendulum model (experiments.md [E0]) with ``erm_max_epochs``."""
        return wmodels.pendulum_model_config(max_epochs=int(self.erm_max_epochs),
                                             hidden_sizes=tuple(int(h) for h in self.model_hidden_sizes))

    def ratio_config(self) -> wratio.RatioConfig:
        """The authors' pendulum ratio model (experiments.md [E0]) with ``ratio_max_epochs``."""
        return wratio.pendulum_ratio_config(max_epochs=int(self.ratio_max_epochs))


_PRESETS = {
    # Seconds: for tests and CLI smoke runs. Numbers are meaningless.
    "smoke": dict(seeds=(0,), num_iterations=2, erm_max_epochs=30, refit_max_epochs=5, eval_episodes=50,
                  num_sim_samples=200, lsdg_num_chains=50, lsdg_num_steps=50, ratio_max_epochs=20,
                  true_return_episodes=20, plot_real_episodes=4),
    # 5 seeds with the authors' loop settings; the epoch caps are safety bounds (the early
    # stopping with patience 20 ends the fits long before them on this data).
    # make demo (at most 5 minutes on 2 cores): ERM, Algorithm 2 and ours; the authors' variant and the old
    # scheme are ablations (--methods erm simplified full full_authors full_weighted_fit).
    # The weights from 10,000 simulated draws (1,000 restart chains, 10 draws each 10 steps apart: about the
    # simulation cost of 1,000 independent chains; benchmarks/pendulum/sim_samples.py measures 1,000 / 10,000 /
    # 50,000 draws).
    "quick": dict(seeds=(0, 1, 2, 3, 4), erm_max_epochs=10_000, refit_max_epochs=2_000,
                  num_sim_samples=10_000, sim_num_chains=1_000, sim_stride=10,
                  methods=("erm", "simplified", "full")),
    # The authors' full settings (experiments.md [E0]), 10 seeds as their Fig. 1(b).
    "paper": dict(seeds=tuple(range(10))),
}


def pendulum_preset(name: str, **overrides) -> PendulumStudyConfig:
    """Named study configurations: "smoke" (seconds, for tests), "quick" (5 seeds, the
    authors' loop with capped epochs), "paper" (10 seeds, the authors' settings, experiments.md [E0]).
    ``**overrides`` replace fields of the preset."""
    if name not in _PRESETS:
        raise ValueError(f"unknown pendulum preset {name!r}; choose one of {sorted(_PRESETS)}")
    return PendulumStudyConfig(**{**_PRESETS[name], **overrides})


__all__ = ["STUDY_METHODS", "PendulumStudyConfig", "pendulum_preset"]
