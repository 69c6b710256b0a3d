"""The pendulum policy-evaluation study (experiments.md [E1], paper Sec. 6.1 and Fig. 1).

:func:`run_pendulum_study` reproduces the paper's experiment end to end:

1. the true discounted return of the target policy (a swing-up controller, experiments.md [E1]) from
   ``true_return_episodes`` real episodes (experiments.md [E0]: 100 episodes of 200 steps, gamma 0.99);
2. per seed: the offline data (``generate_offline_dataset(seed)``: 5 random-torque episodes),
   ONE ERM fit (``evaluate(method="erm")``), then Algorithm 2 ("simplified", method.md [M11]) and
   Algorithm 1 ("full", method.md [M10]) both started from that same ERM model (``erm_model=``),
   as in Fig. 1(b);
3. ``summary.json``, ``report.md`` (side by side with the paper's numbers) and the three
   Fig. 1 panels (:mod:`wme.bench.plots`) in ``out_dir``.

Resumable: every finished (seed, method) publishes its selected model
``out_dir/partial/seed{S}_{method}_model`` (one directory renamed into place), then writes
``out_dir/partial/seed{S}_{method}.json`` (atomically; it marks the pair complete) (the ERM model of a seed is
``seed{S}_erm_model``); a re-run with the same ``out_dir`` loads them instead of recomputing.
The true return (``partial/true_return.json``) and the data of the figures
(``partial/plot_data_seed{S}.npz``) are cached the same way. ``partial/study_config.json``
guards against mixing configurations: a re-run whose settings differ in anything but
``seeds`` / ``methods`` raises ValueError.

Randomness: seed S uses ``generate_offline_dataset(S)`` for its data and the study key
``fold_in(PRNGKey(S), 2021)`` split into (ERM key, weighted-loop key, figure key); the two
weighted methods share the weighted-loop key (common random numbers: their checkpoint 0 is
identical). The true return uses ``PRNGKey(true_return_seed)``.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import math
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Optional

import jax
import numpy as np
from tqdm.auto import tqdm

from wme import envs
from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.algorithms.evaluation import METHODS, EvaluationConfig, evaluate
from wme.algorithms.model_rollouts import simulate_state_actions
from wme.bench import plots
from wme.bench.common import _clean, _read_json, _write_json, machine_info
from wme.rundir import publish_dir

_STUDY_SALT = 2021
"""Folded into PRNGKey(seed) to derive the study key of a seed (keeps it apart from the data key)."""

_PAPER_KEY = "pendulum_policy_evaluation"
"""Key of the pendulum numbers in the paper reference file."""

_FINGERPRINT_EXCLUDE = ("seeds", "methods")
"""Study fields that may change between a run and its resumption."""


@dataclasses.dataclass(frozen=True)
class PendulumStudyConfig:
    """Settings of the pendulum policy-evaluation study (experiments.md [E0] "Pendulum", 4.1).

    Defaults are the authors' settings (EvaluationConfig's defaults: 10 iterations, 1000
    simulated samples, MLP ratio, best-weighted-loss checkpoint) with 5 seeds.
    """

    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Seeds of the offline data and of the fits; one estimate per seed and method."""
    methods: tuple[str, ...] = ("erm", "simplified", "full")
    """Methods to run (subset of erm, simplified, full). ERM is always fitted and reported:
    it is the common start of the weighted methods."""
    noise_std: float = 0.0
    """Std of the Gaussian torque noise of the target swing-up policy (0 = deterministic)."""
    num_offline_episodes: int = 5
    """Offline episodes of 200 random-torque steps per seed (experiments.md [E0]: 5 -> N = 1000)."""
    num_iterations: int = 10
    """K outer iterations of Algorithms 1 and 2 (checkpoints theta_0..theta_K)."""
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
    lsdg_num_chains: int = 500
    """Algorithm 1: restart chains of the LSDG estimate of z."""
    lsdg_num_steps: int = 200
    """Algorithm 1: recorded steps per LSDG chain."""
    ratio_max_epochs: int = 1000
    """Epoch cap of each density-ratio fit (early stopping, patience 20)."""
    model_hidden_sizes: tuple[int, ...] = (8,)
    """Hidden widths of the tanh dynamics model (authors' code: one layer of 8; the paper's text:
    "two-layer neural networks with 8 units")."""
    divergence_factor: Optional[float] = None
    """The divergence rule of the model rollouts. None (this study's default): only non-finite states
    or |s| > 1e10 end a rollout, as in the paper's pendulum study: the pendulum's states are bounded
    (|theta_dot| <= 8), and the data-relative box of ``wme.rollout.divergence_bounds`` (the library's
    default elsewhere), fitted to five random-torque episodes, restarts the restart chains wherever
    the swing-up policy's simulated states leave that data, which changes the weights: measured on
    the quick preset (seeds 0-4, 2026-12-15) it raised Algorithm 2's mean absolute error from 23.8
    to 34.9 (Algorithm 1: 34.5 to 34.7). A number f: that box, widened by f x the data's range."""
    evaluation_overrides: tuple[tuple[str, Any], ...] = ()
    """Further (field, value) pairs for EvaluationConfig (e.g. (("alpha", 0.5),)); the
    fields above and ``method`` cannot be given here."""
    true_return_episodes: int = 100
    """Real episodes (200 steps) for the true discounted return (experiments.md [E0]: 100)."""
    true_return_seed: int = 0
    """Seed of the real episodes (true return and Fig. 1(a))."""
    plot_real_episodes: int = 20
    """Real episodes whose states are drawn as 'real future states' in Fig. 1(a)."""

    def __post_init__(self):
        if len(self.seeds) == 0:
            raise ValueError("seeds must contain at least one seed, e.g. seeds=(0,)")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct, got {self.seeds}")
        if len(self.methods) == 0:
            raise ValueError(f"methods must contain at least one of {METHODS}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown method(s) {bad}; choose from {METHODS}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods must be distinct, got {self.methods}")
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")
        positive = ("num_offline_episodes", "num_iterations", "erm_max_epochs", "refit_max_epochs",
                    "eval_episodes", "num_sim_samples", "lsdg_num_chains", "lsdg_num_steps",
                    "ratio_max_epochs", "plot_real_episodes")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if len(self.model_hidden_sizes) == 0 or any(int(h) < 1 for h in self.model_hidden_sizes):
            raise ValueError(f"model_hidden_sizes must be positive widths, got {self.model_hidden_sizes}")
        if self.true_return_episodes < 2:
            raise ValueError(f"true_return_episodes must be >= 2 (for a standard error), got {self.true_return_episodes}")
        if self.full_refit_max_epochs is not None and self.full_refit_max_epochs < 1:
            raise ValueError(f"full_refit_max_epochs must be >= 1 or None, got {self.full_refit_max_epochs}")
        valid = {f.name for f in dataclasses.fields(EvaluationConfig)}
        own = {"method", "num_iterations", "refit_max_epochs", "full_refit_max_epochs", "eval_episodes",
               "num_sim_samples", "lsdg_num_chains", "lsdg_num_steps", "divergence_factor"}
        for item in self.evaluation_overrides:
            if not (isinstance(item, tuple) and len(item) == 2):
                raise ValueError(f"evaluation_overrides must be (field, value) pairs, got {item!r}")
            if item[0] not in valid:
                raise ValueError(f"evaluation_overrides: {item[0]!r} is not an EvaluationConfig field; valid: {sorted(valid)}")
            if item[0] in own:
                raise ValueError(f"evaluation_overrides: set {item[0]!r} with the PendulumStudyConfig field instead")

    @property
    def run_methods(self) -> tuple[str, ...]:
        """The methods actually run, in canonical order: always erm, then the weighted ones."""
        return ("erm",) + tuple(m for m in METHODS[1:] if m in self.methods)

    def evaluation_config(self, method: str) -> EvaluationConfig:
        """The EvaluationConfig of ``method`` for this study."""
        return dataclasses.replace(
            EvaluationConfig(), method=method, num_iterations=int(self.num_iterations),
            refit_max_epochs=int(self.refit_max_epochs), full_refit_max_epochs=self.full_refit_max_epochs,
            eval_episodes=int(self.eval_episodes), num_sim_samples=int(self.num_sim_samples),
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
    "quick": dict(seeds=(0, 1, 2, 3, 4), erm_max_epochs=10_000, refit_max_epochs=2_000),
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


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=4)
def make_target_policy(noise_std: float = 0.0):
    """The study's target policy (the swing-up controller, experiments.md [E1]), built once per noise
    level (the same object is returned again, so jitted rollouts are reused across calls).

    The policy is called once eagerly after construction so that its value table is a
    concrete constant before any jitted code closes over it.
    """
    policy = envs.make_swing_up_policy(float(noise_std))
    policy(np.zeros((1, envs.STATE_DIM), np.float32), jax.random.PRNGKey(0))
    return policy


_real_rollout = jax.jit(envs.rollout, static_argnums=(0, 3))


def _fingerprint(config: PendulumStudyConfig) -> dict:
    """What partial results depend on: the study fields except seeds / methods, and the
    resolved evaluation, model and ratio configurations (so a change of a library default
    is detected too)."""
    d = dataclasses.asdict(config)
    for k in _FINGERPRINT_EXCLUDE:
        d.pop(k)
    ev = dataclasses.asdict(config.evaluation_config("full"))
    ev.pop("method")
    return _clean({"study": d, "evaluation": ev, "model": dataclasses.asdict(config.model_config()),
                   "ratio": dataclasses.asdict(config.ratio_config())})


def _check_fingerprint(part: Path, config: PendulumStudyConfig) -> None:
    path = part / "study_config.json"
    fp = _fingerprint(config)
    if path.exists():
        old = _read_json(path)
        if old != fp:
            diff = sorted(f"{g}.{k}" for g in fp for k in set(old.get(g, {})) | set(fp[g])
                          if old.get(g, {}).get(k) != fp[g].get(k))
            raise ValueError(
                f"{part} holds partial results of a different study configuration (fields {diff} differ); "
                f"use a new out_dir or delete {part} to start over"
            )
    else:
        _write_json(path, fp)


def default_reference_path() -> Path:
    """The package's copy of the paper's tables: ``wme/eval/reference/paper_table1.json``."""
    return Path(__file__).resolve().parents[1] / "eval" / "reference" / "paper_table1.json"


def load_paper_reference(path: Optional[str] = None) -> tuple[Optional[dict], str]:
    """The paper's pendulum numbers ``{"true_return", "erm_estimate", "algorithm1_estimate",
    "gamma"}`` and a note; ``(None, reason)`` when the file is missing or lacks the key."""
    p = Path(path) if path is not None else default_reference_path()
    if not p.exists():
        return None, f"paper reference file {p} not found; paper columns left empty"
    try:
        ref = _read_json(p)[_PAPER_KEY]
    except (KeyError, ValueError, TypeError) as e:
        return None, f"paper reference file {p} has no usable {_PAPER_KEY!r} entry ({e!r}); paper columns left empty"
    return ref, f"paper numbers from {p}"


def _seed_keys(seed: int):
    k = jax.random.fold_in(jax.random.PRNGKey(int(seed)), _STUDY_SALT)
    return jax.random.split(k, 3)  # ERM, weighted loop, figures


def _offline_x(data) -> np.ndarray:
    return np.concatenate([np.asarray(data.observations), np.asarray(data.actions)], axis=1).astype(np.float32)


# --------------------------------------------------------------------------------------
# the study
# --------------------------------------------------------------------------------------
class _Study:
    """Host-side state of one run_pendulum_study call (lazy policy, partial-result I/O)."""

    def __init__(self, config: PendulumStudyConfig, out: Path):
        self.config = config
        self.out = out
        self.part = out / "partial"
        self._policy = None
        self.model_config = config.model_config()
        self.ratio_config = config.ratio_config()

    @property
    def policy(self):
        if self._policy is None:
            self._policy = make_target_policy(self.config.noise_std)
        return self._policy

    def true_return(self) -> tuple[float, float]:
        path = self.part / "true_return.json"
        if path.exists():
            d = _read_json(path)
            return float(d["mean"]), float(d["se"])
        mean, se, _ = envs.true_return(self.policy, jax.random.PRNGKey(self.config.true_return_seed),
                                       num_episodes=self.config.true_return_episodes)
        _write_json(path, {"mean": mean, "se": se, "episodes": self.config.true_return_episodes})
        return mean, se

    def _paths(self, seed: int, method: str) -> tuple[Path, Path]:
        return self.part / f"seed{seed}_{method}.json", self.part / f"seed{seed}_{method}_model"

    def done(self, seed: int, method: str) -> bool:
        js, md = self._paths(seed, method)
        return js.exists() and (md / "config.json").exists() and (md / "state.msgpack").exists()

    def load_record(self, seed: int, method: str) -> dict:
        return _read_json(self._paths(seed, method)[0])

    def load_model(self, seed: int, method: str):
        return wmodels.load_model(str(self._paths(seed, method)[1]))

    def run_stage(self, seed: int, method: str, data, key, erm_model) -> tuple[dict, Any]:
        """Run one (seed, method), save its model and record; returns (record, model)."""
        t0 = time.perf_counter()
        res = evaluate(key, data, self.policy, envs.evaluation_initial_states,
                       config=self.config.evaluation_config(method), model_config=self.model_config,
                       ratio_config=self.ratio_config, reward_fn=envs.pendulum_reward,
                       erm_model=erm_model, progress=False)
        rec = {
            "seed": int(seed), "method": method, "estimate": res.estimate,
            "standard_error": res.standard_error, "selected_iteration": res.selected_iteration,
            "history": res.history, "weights": np.asarray(res.weights, np.float64),
            "seconds": time.perf_counter() - t0,
        }
        js, md = self._paths(seed, method)
        # the model directory is published atomically first; the JSON record (atomic) marks completion
        publish_dir(md, lambda tmp: wmodels.save_model(res.model, str(tmp)))
        _write_json(js, rec)
        return _read_json(js), res.model

    def plot_data(self, seed: int, alg_method: Optional[str], data, key, models: dict, records: dict) -> dict:
        """Arrays of the three figures for ``seed`` (cached in partial/plot_data_seed{S}.npz)."""
        path = self.part / f"plot_data_seed{seed}.npz"
        tag = alg_method or ""
        if path.exists():
            with np.load(path) as z:
                cached = {k: z[k] for k in z.files}
            if str(cached["alg_method"]) == tag:
                return cached
        cfg = self.config.evaluation_config(alg_method or "erm")
        k_real0, k_real, k_sim_erm, k_ratio, k_sim_alg = jax.random.split(key, 5)
        # Fig. 1(a): states of real episodes of the target policy from the evaluation start.
        k_tr = jax.random.fold_in(jax.random.PRNGKey(self.config.true_return_seed), 1)
        k_s0, k_pol = jax.random.split(k_tr)
        s0 = envs.evaluation_initial_states(k_s0, self.config.plot_real_episodes)
        states, _, _ = _real_rollout(self.policy, k_pol, s0, envs.EPISODE_LENGTH)
        real_states = np.asarray(states[:-1]).reshape(-1, envs.STATE_DIM)
        # Fig. 1(c): d^pi in the ERM model and in the selected weighted model.
        get = lambda m: models[m] if models.get(m) is not None else self.load_model(seed, m)
        bounds = wrollout.divergence_bounds(data.observations, cfg.divergence_factor,
                                            next_observations=data.next_observations)  # as evaluate()
        sim_kw = dict(gamma=cfg.gamma, num_samples=self.config.num_sim_samples, burn_in=cfg.sim_burn_in,
                      reward_fn=envs.pendulum_reward, max_abs_state=cfg.max_abs_state, state_bounds=bounds)
        x_off = _offline_x(data)
        erm_sim = simulate_state_actions(get("erm"), k_sim_erm, self.policy, envs.evaluation_initial_states, **sim_kw)
        # the ERM model's own weights w_theta_0 (its density ratio; not stored by evaluate)
        est = wratio.fit(x_off, erm_sim, cfg.ratio_method, key=k_ratio, config=self.ratio_config)
        erm_w = np.asarray(wratio.compute_weights(est, x_off, alpha=cfg.alpha,
                                                  clip=(-cfg.log_weight_clip, cfg.log_weight_clip)))
        out = {"alg_method": np.array(tag), "offline_states": np.asarray(data.observations),
               "real_states": real_states, "erm_sim": erm_sim[:, :envs.STATE_DIM], "erm_w": erm_w}
        if alg_method is not None:
            alg_sim = simulate_state_actions(get(alg_method), k_sim_alg, self.policy,
                                             envs.evaluation_initial_states, **sim_kw)
            out["alg_sim"] = alg_sim[:, :envs.STATE_DIM]
            out["alg_w"] = np.array([np.nan if v is None else v for v in records[alg_method]["weights"]], np.float64)
            out["alg_selected"] = np.array(int(records[alg_method]["selected_iteration"]))
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:  # written whole or not at all
            np.savez(f, **out)
        os.replace(tmp, path)
        return out


def _method_summary(records: list[dict], true_mean: float) -> dict:
    est = np.array([np.nan if r["estimate"] is None else float(r["estimate"]) for r in records])
    err = np.abs(est - true_mean)
    # fraction of the selected checkpoint's model episodes that diverged (None: older records)
    div = [r["history"][int(r["selected_iteration"])].get("diverged_fraction") for r in records]
    return {
        "estimates": est.tolist(),
        "diverged_fractions": div,
        "mean": float(np.mean(est)),
        "std": float(np.std(est, ddof=1)) if len(est) > 1 else 0.0,
        "abs_error_mean": float(np.mean(err)),
        "abs_errors": err.tolist(),
        "histories": [r["history"] for r in records],
    }


def run_pendulum_study(config: PendulumStudyConfig, out_dir: str, progress: bool = True, *,
                       command: Optional[str] = None, reference_path: Optional[str] = None) -> dict:
    """Run the pendulum policy-evaluation study (experiments.md [E1]) into ``out_dir``.

    Args:
      config: :class:`PendulumStudyConfig` (see :func:`pendulum_preset`).
      out_dir: output folder (created); holds summary.json, report.md, fig1a_states.png,
        fig1b_weighted_loss.png, fig1c_simulated_states.png and partial/ (resume state).
      progress: show a tqdm bar over (seed, method).
      command: the command line to record (default: this process's argv).
      reference_path: the paper reference JSON (default :func:`default_reference_path`).
    Returns:
      the summary dict written to ``summary.json``: true_return, true_return_se, methods
      (erm / simplified / full as run -> estimates (per seed), mean, std (ddof 1; 0 for one
      seed), abs_error_mean, abs_errors, diverged_fractions (per seed: fraction of the selected
      checkpoint's model episodes that diverged), histories (per seed the checkpoint dicts)), config,
      seconds (wall time of this call), machine, date, command. Non-finite numbers become null.
    """
    if not isinstance(config, PendulumStudyConfig):
        raise ValueError(f"config must be a PendulumStudyConfig (see pendulum_preset), got {type(config).__name__}")
    t_start = time.perf_counter()
    command = command if command is not None else shlex.join(sys.argv)
    out = Path(out_dir)
    study = _Study(config, out)
    study.part.mkdir(parents=True, exist_ok=True)
    _check_fingerprint(study.part, config)

    true_mean, true_se = study.true_return()
    methods = config.run_methods
    weighted = [m for m in methods if m != "erm"]
    alg_method = "full" if "full" in weighted else ("simplified" if weighted else None)
    records: dict[str, list[dict]] = {m: [] for m in methods}
    fig_data = None
    bar = tqdm(total=len(config.seeds) * len(methods), desc="pendulum study", disable=not progress)
    for si, seed in enumerate(config.seeds):
        data = envs.generate_offline_dataset(int(seed), num_episodes=config.num_offline_episodes)
        k_erm, k_weighted, k_fig = _seed_keys(seed)
        seed_models: dict[str, Any] = {}
        seed_records: dict[str, dict] = {}
        for m in methods:
            if study.done(seed, m):
                rec, model, status = study.load_record(seed, m), None, "loaded"
            else:
                if m == "erm":
                    rec, model = study.run_stage(seed, m, data, k_erm, None)
                else:
                    if seed_models.get("erm") is None:
                        seed_models["erm"] = study.load_model(seed, "erm")
                    erm = seed_models["erm"]
                    rec, model = study.run_stage(seed, m, data, k_weighted, erm)
                status = "ran"
            if model is not None:
                seed_models[m] = model
            seed_records[m] = rec
            records[m].append(rec)
            bar.update(1)
            bar.set_postfix(seed=seed, method=m, estimate=f"{rec['estimate']:.2f}" if rec["estimate"] is not None else "nan",
                            status=status)
        if si == 0:
            fig_data = study.plot_data(seed, alg_method, data, k_fig, seed_models, seed_records)
    bar.close()

    # figures (first seed for 1a / 1c; all seeds for 1b)
    plots.plot_offline_vs_real_states(fig_data["offline_states"], fig_data["real_states"], str(out / "fig1a_states.png"))
    plots.plot_weighted_loss_curves({m: [r["history"] for r in records[m]] for m in weighted},
                                    str(out / "fig1b_weighted_loss.png"))
    seed0 = config.seeds[0]
    panels = [(f"ERM model (seed {seed0})", fig_data["erm_sim"], fig_data["erm_w"])]
    if alg_method is not None:
        panels.append((f"{plots.METHOD_LABELS[alg_method]}, selected iteration {int(fig_data['alg_selected'])} "
                       f"(seed {seed0})", fig_data["alg_sim"], fig_data["alg_w"]))
    plots.plot_simulated_states(fig_data["offline_states"], panels, str(out / "fig1c_simulated_states.png"))

    summary = {
        "true_return": true_mean,
        "true_return_se": true_se,
        "methods": {m: _method_summary(records[m], true_mean) for m in methods},
        "config": {
            "study": dataclasses.asdict(config),
            "evaluation": {m: dataclasses.asdict(config.evaluation_config(m)) for m in methods},
            "model": dataclasses.asdict(study.model_config),
            "ratio": dataclasses.asdict(study.ratio_config),
        },
        "seconds": time.perf_counter() - t_start,
        "machine": machine_info(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": command,
    }
    summary = _clean(summary)
    compute_seconds = sum(float(r["seconds"]) for m in methods for r in records[m])
    with open(out / "report.md", "w") as f:
        f.write(format_report(summary, records, reference_path=reference_path, compute_seconds=compute_seconds))
    _write_json(out / "summary.json", summary)
    return summary


# --------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------
def _fmt(x, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(float(x)) else f"{float(x):.{digits}f}"


def format_report(summary: dict, records: Optional[dict] = None, *, reference_path: Optional[str] = None,
                  compute_seconds: Optional[float] = None) -> str:
    """Markdown report of a study summary, side by side with the paper (experiments.md [E1])."""
    ref, ref_note = load_paper_reference(reference_path)
    study = summary["config"]["study"]
    seeds = study["seeds"]
    true = summary["true_return"]
    paper_true = ref.get("true_return") if ref else None
    paper_vals = {"erm": ref.get("erm_estimate") if ref else None,
                  "simplified": None,
                  "full": ref.get("algorithm1_estimate") if ref else None}
    lines = [
        "# Pendulum policy evaluation (experiments.md [E1]; paper Sec. 6.1, Fig. 1)",
        "",
        f"Target policy: swing-up controller (torque noise std {study['noise_std']}); gamma "
        f"{summary['config']['evaluation']['erm']['gamma']}; {len(seeds)} seed(s) {seeds}; "
        f"{study['num_iterations']} weighted iterations; offline data {study['num_offline_episodes']} x 200 "
        "random-torque steps per seed.",
        "",
        f"| quantity | ours (mean ± std over {len(seeds)} seeds) | ours: mean abs. error | paper | paper abs. error |",
        "|---|---|---|---|---|",
        f"| true discounted return ({study['true_return_episodes']} real episodes; ours ± s.e.) | "
        f"{_fmt(true, 2)} ± {_fmt(summary['true_return_se'], 2)} | – | {_fmt(paper_true)} | – |",
    ]
    for m, s in summary["methods"].items():
        pv = paper_vals.get(m)
        perr = abs(pv - paper_true) if (pv is not None and paper_true is not None) else None
        paper_cell = _fmt(pv) if pv is not None else ("n/a (reported to beat ERM)" if m == "simplified" and ref else "n/a")
        lines.append(f"| {plots.METHOD_LABELS[m]} estimate | {_fmt(s['mean'], 2)} ± {_fmt(s['std'], 2)} | "
                     f"{_fmt(s['abs_error_mean'], 2)} | {paper_cell} | {_fmt(perr) if perr is not None else '–'} |")
    lines += ["", f"Reference: {ref_note}.",
              "The paper's target policy is a SAC policy (true value -15.7); ours is a swing-up controller, "
              "so compare absolute errors rather than raw values.", ""]
    # per-seed table
    ms = list(summary["methods"])
    lines += ["## Per seed", "",
              "| seed | " + " | ".join(f"{plots.METHOD_LABELS[m]} (selected iteration)" for m in ms) + " |",
              "|---|" + "---|" * len(ms)]
    for i, seed in enumerate(seeds):
        cells = []
        for m in ms:
            est = summary["methods"][m]["estimates"][i]
            sel = records[m][i]["selected_iteration"] if records is not None else None
            cells.append(f"{_fmt(est, 2)}" + (f" ({sel})" if sel is not None else ""))
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    lines += ["", "## Figures", "",
              "- `fig1a_states.png`: offline states vs real future states of the target policy (first seed).",
              "- `fig1b_weighted_loss.png`: weighted loss of Alg. 1 / Alg. 2 from the ERM start, mean ± std over seeds.",
              "- `fig1c_simulated_states.png`: simulated states under the ERM model and the selected weighted "
              "model over the offline states coloured by w (first seed).",
              "", "## Run", "",
              f"- wall time of this invocation: {summary['seconds']:.1f} s"
              + (f"; compute time recorded in the (seed, method) results: {compute_seconds:.1f} s"
                 if compute_seconds is not None else ""),
              f"- command: `{summary['command']}`",
              f"- date: {summary['date']}",
              f"- machine: {summary['machine']['platform']}, {summary['machine']['cpu_count']} CPUs, "
              f"JAX {summary['machine']['jax']} ({summary['machine']['jax_backend']})",
              ""]
    return "\n".join(lines)


__all__ = [
    "PendulumStudyConfig", "default_reference_path", "format_report", "load_paper_reference",
    "machine_info", "make_target_policy", "pendulum_preset", "run_pendulum_study",
]
