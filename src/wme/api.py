"""The user-facing entry points: :func:`evaluate_policy` (policy evaluation) and :func:`train`
(policy optimisation, Algorithm 3).

    import wme
    out = wme.evaluate_policy("hopper-medium", "path/to/sac/checkpoint", method="simplified", alpha=0.2)
    out.estimate, out.standard_error, out.diagnostics["ess"]
    res = wme.train("hopper-medium", alpha=0.2, preset="cpu", out="runs/hopper-medium-a0.2")
    res.summary["normalized_score"], res.policy()

``evaluate_policy`` wraps :func:`wme.algorithms.evaluation.evaluate` (ERM, Algorithm 2, Algorithm 1; SPEC
3.4, 3.5), or with ``method="fqe"`` Fitted Q-Evaluation (:mod:`wme.baselines.fqe`: wme's JAX backend, or
d3rlpy's with the optional extra ``wme[fqe]``), with the choices a logged-data user would otherwise have to make: the start
states (the dataset's episode starts, our sample of rho), the task's termination rule in
model rollouts (from the dataset name or ``task=``), and a model size. ``train`` is ``wme train``
from Python: :func:`wme.algorithms.optimization.optimize` with a named preset and field overrides.
"""

from __future__ import annotations

import dataclasses
import os
import weakref
from typing import TYPE_CHECKING, Any, Callable, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme import ratio as wratio
from wme.algorithms.evaluation import METHODS, EvaluationConfig, EvaluationResult, evaluate
from wme.data import Dataset, load
from wme.eval.scores import task_action_bounds
from wme.policy_checks import DEFAULT_ALPHA, check_alpha_gamma
from wme.rollout import uniform_start_sampler

if TYPE_CHECKING:  # d3rlpy is an optional extra: imported only where FQE runs
    from wme.baselines.fqe import FQEResult

MUJOCO_TASKS = ("halfcheetah", "hopper", "walker2d")


@dataclasses.dataclass
class PolicyEvaluation:
    """What :func:`evaluate_policy` returns.

    estimate / standard_error: the model's Monte-Carlo estimate of eta^pi = E[sum_t gamma^t r_t]
      (start states drawn from the dataset's episode starts) and its standard error.
    diagnostics (model-based methods): ``ess`` (effective sample size / N of the selected weights), ``max_weight``,
      ``selected_iteration``, ``diverged_fraction`` (fraction of the estimate's model episodes
      ended by the divergence rule; a RuntimeWarning is raised above 5 %), ``divergence_factor``
      (the rule's factor, EvaluationConfig.divergence_factor), ``history`` (per iteration:
      estimate, diverged fraction, weighted loss, NLL, ESS, epochs), ``num_params_per_member``.
    result: the full :class:`~wme.algorithms.evaluation.EvaluationResult` (models, weights).

    For ``method="fqe"``: standard_error is that of the mean of Q(s0, pi(s0)) over the episode starts,
    diagnostics hold ``losses`` (FQE's TD loss per logging epoch), ``estimate_curve`` (the estimate after each
    of the 10 epochs), ``seconds``, ``fqe_config`` and ``task``,
    and result is the :class:`~wme.baselines.fqe.FQEResult` (with the fitted d3rlpy object on the d3rlpy backend).
    """

    method: str
    alpha: float
    gamma: float
    estimate: float
    standard_error: float
    diagnostics: dict
    result: "EvaluationResult | FQEResult"

    def to_dict(self) -> dict:
        return {"method": self.method, "alpha": self.alpha, "gamma": self.gamma, "estimate": self.estimate,
                "standard_error": self.standard_error, "diagnostics": self.diagnostics}


_SAMPLERS: "weakref.WeakKeyDictionary" = None  # filled lazily: Dataset -> init_fn


def initial_state_sampler(data: Dataset):
    """init_fn(key, n) -> (n, S): uniform draws (with replacement) from the dataset's episode starts.

    One function object per Dataset object (cached), so jitted model rollouts that take it as
    a static argument compile once per dataset, not once per call.
    """
    global _SAMPLERS
    if _SAMPLERS is None:
        _SAMPLERS = weakref.WeakKeyDictionary()
    try:
        return _SAMPLERS[data]
    except (KeyError, TypeError):
        pass
    fn = _make_sampler(data)
    try:
        _SAMPLERS[data] = fn
    except TypeError:
        pass
    return fn


def _make_sampler(data: Dataset):
    starts = jnp.asarray(data.initial_observations, jnp.float32)
    if starts.shape[0] == 0:
        raise ValueError("the dataset has no episode starts to draw initial states from")
    return uniform_start_sampler(starts)


def resolve_policy(policy, deterministic: bool = True) -> Callable:
    """A JAX-traceable ``(obs, key) -> action`` from a callable or a saved SAC checkpoint directory."""
    if callable(policy):
        return policy
    if isinstance(policy, (str, os.PathLike)):
        from wme.agents.sac import load_policy

        return load_policy(os.fspath(policy), deterministic=deterministic)[0]
    raise ValueError(f"policy must be a callable (obs, key) -> action or a SAC checkpoint directory, got {type(policy).__name__}")


def _task_from(data: Dataset, name, task: Optional[str] = None) -> Optional[str]:
    """``task`` checked against the dataset's metadata (a contradiction is refused, naming both), else the
    MuJoCo task the dataset's metadata or name tells (None: none)."""
    from wme.algorithms.optimization.tasks import dataset_task, resolve_task

    label = name if isinstance(name, (str, os.PathLike)) else "the dataset"
    if task is not None:
        return resolve_task(task, data.metadata, os.fspath(label))
    found = dataset_task(data.metadata, os.fspath(name) if isinstance(name, (str, os.PathLike)) else None)
    return found if found in MUJOCO_TASKS else None


def evaluate_policy(
    dataset: Union[Dataset, str, os.PathLike],
    policy: Union[Callable, str, os.PathLike],
    method: str = "simplified",
    *,
    alpha: float = DEFAULT_ALPHA,
    gamma: float = 0.99,
    task: Optional[str] = None,
    horizon: Optional[int] = None,
    seed: int = 0,
    model_config: Optional[wmodels.EnsembleConfig] = None,
    ratio_config: Optional[wratio.RatioConfig] = None,
    erm_model: Optional[wmodels.EnsembleModel] = None,
    deterministic: bool = True,
    progress: bool = False,
    **config_overrides: Any,
) -> PolicyEvaluation:
    """Estimate the discounted return of ``policy`` from logged ``dataset`` with a learned model.

    Args:
      dataset: a :class:`Dataset`, a path (D4RL HDF5, Minari dir, .npz) or a cached name.
      policy: JAX-traceable ``(obs (..., S), key) -> action (..., A)``, or a directory written
        by :func:`wme.agents.sac.save_policy` (loaded ``deterministic`` by default).
      method: "erm", "simplified" (Algorithm 2), "full" (Algorithm 1; one-member models with a
        known reward and at most ``max_full_params`` parameters, refused otherwise) or "fqe" (Fitted
        Q-Evaluation; its d3rlpy backend needs ``pip install 'wme[fqe]'``; ``fqe_config=`` a :class:`~wme.baselines.fqe.FQEConfig`;
        alpha is not used (the result says 0) and horizon, model_config, ratio_config, erm_model are
        refused).
      alpha: power of the artificial weight w^alpha (finite, >= 0; 0 = ERM). gamma: discount in (0, 1).
      task: "hopper" | "walker2d" | "halfcheetah" selects the termination rule of model rollouts
        (default: read from the dataset's metadata or name; None = never terminate).
      horizon: steps per Monte-Carlo episode in the model (default 1000 for the MuJoCo tasks,
        i.e. D4RL's episode length; else EvaluationConfig.eval_horizon).
      model_config: the ensemble (default: MOPO's 7 x 4 x 200).
      erm_model: reuse a fitted ERM model (several policies / alphas on one dataset).
      **config_overrides: fields of :class:`EvaluationConfig` (num_iterations, refit_max_epochs,
        divergence_factor (default 1.0: a model episode ends once a state leaves the data's
        per-dimension range widened by that multiple of the range; None: only non-finite / |s| > 1e10), ...).

    Before any fit, ``policy`` is called once on a few dataset states: actions of the wrong
    shape, non-finite actions, or (for the MuJoCo tasks) actions outside the task's action
    bounds raise ValueError (refused, not clipped).
    """
    if method not in METHODS + ("fqe",):
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS + ('fqe',)}")
    alpha, gamma = check_alpha_gamma(alpha, gamma)
    data = load(dataset)
    pol = resolve_policy(policy, deterministic=deterministic)
    task = _task_from(data, dataset, task)
    if method == "fqe":
        unused = [n for n, v in (("horizon", horizon), ("model_config", model_config), ("ratio_config", ratio_config),
                                 ("erm_model", erm_model)) if v is not None]
        if unused:
            raise ValueError(f"method 'fqe' has no model: {unused} do not apply (FQE's settings: fqe_config=)")
        return _evaluate_fqe(data, pol, gamma, seed, task, progress, config_overrides)
    termination_fn = action_bounds = None
    if task is not None:
        from wme.envs.termination import get_termination_fn

        termination_fn = get_termination_fn(task)
        if task in MUJOCO_TASKS:
            action_bounds = task_action_bounds(task)
    if horizon is None and task in MUJOCO_TASKS:
        horizon = 1000
    over = dict(config_overrides)
    if horizon is not None:
        over["eval_horizon"] = int(horizon)
    cfg = EvaluationConfig(method=method, alpha=float(alpha), gamma=float(gamma), **over)
    model_config = model_config or wmodels.mopo_model_config()
    res = evaluate(
        jax.random.PRNGKey(seed), data, pol, initial_state_sampler(data), config=cfg,
        model_config=model_config, ratio_config=ratio_config or wratio.d4rl_ratio_config(),
        termination_fn=termination_fn, erm_model=erm_model, action_bounds=action_bounds, task=task,
        progress=progress,
    )
    sel = res.history[res.selected_iteration]
    diagnostics = {
        "ess": sel["ess"], "max_weight": sel["max_weight"], "selected_iteration": res.selected_iteration,
        "diverged_fraction": sel["diverged_fraction"], "divergence_factor": res.config.divergence_factor,
        "history": res.history, "num_params_per_member": res.model.num_params_per_member(),
        "task": task,
    }
    return PolicyEvaluation(method, float(alpha), float(gamma), res.estimate, res.standard_error, diagnostics, res)


def _evaluate_fqe(data: Dataset, pol, gamma: float, seed: int, task, progress: bool, over: dict) -> PolicyEvaluation:
    """evaluate_policy's ``method="fqe"``: FQE on ``data`` (``fqe_config.backend``) (only ``fqe_config=`` may be passed)."""
    from wme.baselines.fqe import FQEConfig, fqe_evaluate

    bad = sorted(set(over) - {"fqe_config"})
    if bad:
        raise ValueError(f"method 'fqe' takes fqe_config= (a wme.baselines.FQEConfig), not {bad}")
    cfg = over.get("fqe_config") or FQEConfig()
    if not isinstance(cfg, FQEConfig):
        raise ValueError(f"fqe_config must be a wme.baselines.FQEConfig, got {type(cfg).__name__}")
    bounds = task_action_bounds(task) if task in MUJOCO_TASKS else None
    r = fqe_evaluate(data, pol, gamma=gamma, seed=seed, config=cfg, progress=progress, action_bounds=bounds)
    diagnostics = {"losses": r.losses, "estimate_curve": r.estimate_curve, "steps": r.steps, "seconds": r.seconds, "fqe_config": dataclasses.asdict(cfg), "task": task}
    return PolicyEvaluation("fqe", 0.0, float(gamma), r.estimate, r.standard_error, diagnostics, r)


def _train_config(preset: str, alpha: float, overrides: dict):
    """The OptimizationConfig of ``preset`` with ``alpha`` and ``overrides`` (checked: names, nested dicts)."""
    from wme.algorithms.optimization import PRESETS, OptimizationConfig, optimization_preset

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    fields = [f.name for f in dataclasses.fields(OptimizationConfig) if f.name != "alpha"]
    unknown = sorted(set(overrides) - set(fields))
    if unknown:
        raise ValueError(f"unknown OptimizationConfig field(s) {unknown}; valid fields: {sorted(fields)}")
    alpha, _ = check_alpha_gamma(alpha, overrides.get("gamma", OptimizationConfig.gamma))
    over = dict(overrides)
    base = None
    for name, value in overrides.items():
        if isinstance(value, dict):  # a nested config's fields, over the preset's
            base = base or optimization_preset(preset)
            sub = getattr(base, name)
            if not dataclasses.is_dataclass(sub):
                raise ValueError(f"OptimizationConfig.{name} is not a nested config; got a dict {value!r}")
            sub_fields = [f.name for f in dataclasses.fields(sub)]
            bad = sorted(set(value) - set(sub_fields))
            if bad:
                raise ValueError(f"unknown {type(sub).__name__} field(s) {bad} in {name}=...; valid fields: "
                                 f"{sorted(sub_fields)}")
            over[name] = dataclasses.replace(sub, **value)
    return optimization_preset(preset, alpha=alpha, **over)


def train(
    dataset: Union[Dataset, str, os.PathLike],
    alpha: float = DEFAULT_ALPHA,
    *,
    preset: str = "cpu",
    seed: int = 0,
    task: Optional[str] = None,
    out: Optional[Union[str, os.PathLike]] = None,
    progress: bool = True,
    logger: str = "none",
    **overrides: Any,
):
    """Policy optimisation by weighted model estimation (Algorithm 3) on logged ``dataset``: ``wme train``
    from Python.

    Args:
      dataset: a :class:`Dataset`, a path (D4RL HDF5, Minari dir, .npz) or a cached name ("hopper-medium").
      alpha: power of the weight w^alpha in the E-step (finite, >= 0; 0 = ERM re-fit, the MOPO-like
        baseline; the paper's 0.2).
      preset: "smoke" (seconds, tests), "cpu" (about 15 minutes on 2 cores for 200k rows) or "paper"
        (the authors' settings; GPU scale): :func:`wme.algorithms.optimization.optimization_preset`.
      seed: integer PRNG seed of the run (recorded in the summary).
      task: "hopper" | "walker2d" | "halfcheetah" (default: from the dataset's metadata or name).
      out: run directory, as ``wme train --out`` writes it (config.json, metrics.jsonl, summary.json,
        fig2.png, policy/); re-running with the same ``out`` resumes. None: nothing is written.
      logger: "none", "tensorboard" or "wandb": the metrics also go there (needs ``out``; :mod:`wme.loggers`).
      **overrides: fields of :class:`~wme.algorithms.optimization.OptimizationConfig` over the preset
        (``bprime=0.05``, ``mstep_steps=10_000``, ...); a nested config (model, ratio, error_model, sac)
        is a config object, or a dict of its fields over the preset's (``sac={"batch_size": 128}``).

    Returns the :class:`~wme.algorithms.optimization.OptimizationResult` of ``wme train``: ``.summary``
    (the dict of summary.json: normalized_score, return_mean, b_hat, h_min, curves, history, ...),
    ``.policy()`` (the final policy, ``(obs, key) -> action``), ``.model``, ``.error_model``, ``.history``.

    alpha, the preset, the override names and the configuration are checked before any data is read
    (ValueError naming the valid choices).
    """
    from wme.algorithms.optimization import optimize

    config = _train_config(preset, alpha, overrides)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    if task is not None and str(task).lower().split("-")[0] not in MUJOCO_TASKS:
        raise ValueError(f"unknown task {task!r}; choose one of {list(MUJOCO_TASKS)} (or None: from the dataset)")
    if not isinstance(dataset, (Dataset, str, os.PathLike)):
        raise ValueError(f"dataset must be a wme.data.Dataset, a dataset name or a path, got {type(dataset).__name__}")
    return optimize(int(seed), dataset, task, config, out_dir=None if out is None else os.fspath(out),
                    progress=progress, logger=logger)
