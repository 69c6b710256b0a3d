"""The user-facing policy-evaluation entry point: :func:`evaluate_policy`.

    import wme
    out = wme.evaluate_policy("hopper-medium", "path/to/sac/checkpoint", method="simplified", alpha=0.2)
    out.estimate, out.standard_error, out.diagnostics["ess"]

It wraps :func:`wme.algorithms.evaluation.evaluate` (ERM, Algorithm 2, Algorithm 1; SPEC
3.4, 3.5) with the choices a logged-data user would otherwise have to make: the start
states (the dataset's episode starts, our sample of rho), the task's termination rule in
model rollouts (from the dataset name or ``task=``), and a model size.
"""

from __future__ import annotations

import dataclasses
import os
import weakref
from typing import Callable, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from wme import models as wmodels
from wme import ratio as wratio
from wme.algorithms.evaluation import METHODS, EvaluationConfig, EvaluationResult, evaluate
from wme.data import Dataset, load
from wme.policy_checks import check_alpha_gamma, task_action_bounds

MUJOCO_TASKS = ("halfcheetah", "hopper", "walker2d")


@dataclasses.dataclass
class PolicyEvaluation:
    """What :func:`evaluate_policy` returns.

    estimate / standard_error: the model's Monte-Carlo estimate of eta^pi = E[sum_t gamma^t r_t]
      (start states drawn from the dataset's episode starts) and its standard error.
    diagnostics: ``ess`` (effective sample size / N of the selected weights), ``max_weight``,
      ``selected_iteration``, ``diverged_fraction`` (fraction of the estimate's model episodes
      ended by the divergence rule; a RuntimeWarning is raised above 5 %), ``divergence_factor``
      (the rule's factor, EvaluationConfig.divergence_factor), ``history`` (per iteration:
      estimate, diverged fraction, weighted loss, NLL, ESS, epochs), ``num_params_per_member``.
    result: the full :class:`~wme.algorithms.evaluation.EvaluationResult` (models, weights).
    """

    method: str
    alpha: float
    gamma: float
    estimate: float
    standard_error: float
    diagnostics: dict
    result: EvaluationResult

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

    def init_fn(key, n):
        return starts[jax.random.randint(key, (n,), 0, starts.shape[0])]

    return init_fn


def resolve_policy(policy, deterministic: bool = True) -> Callable:
    """A JAX-traceable ``(obs, key) -> action`` from a callable or a saved SAC checkpoint directory."""
    if callable(policy):
        return policy
    if isinstance(policy, (str, os.PathLike)):
        from wme.agents.sac import load_policy

        return load_policy(os.fspath(policy), deterministic=deterministic)[0]
    raise ValueError(f"policy must be a callable (obs, key) -> action or a SAC checkpoint directory, got {type(policy).__name__}")


def _task_from(data: Dataset, name) -> Optional[str]:
    cands = [data.metadata.get("task"), data.metadata.get("env_id"), data.metadata.get("name")]
    if isinstance(name, str):
        cands.append(os.path.basename(name))
    for c in cands:
        if isinstance(c, str):
            t = c.lower().split("-")[0]
            if t in MUJOCO_TASKS:
                return t
    return None


def evaluate_policy(
    dataset: Union[Dataset, str, os.PathLike],
    policy,
    method: str = "simplified",
    *,
    alpha: float = 1.0,
    gamma: float = 0.99,
    task: Optional[str] = None,
    horizon: Optional[int] = None,
    seed: int = 0,
    model_config: Optional[wmodels.EnsembleConfig] = None,
    ratio_config: Optional[wratio.RatioConfig] = None,
    erm_model=None,
    deterministic: bool = True,
    progress: bool = False,
    **config_overrides,
) -> PolicyEvaluation:
    """Estimate the discounted return of ``policy`` from logged ``dataset`` with a learned model.

    Args:
      dataset: a :class:`Dataset`, a path (D4RL HDF5, Minari dir, .npz) or a cached name.
      policy: JAX-traceable ``(obs (..., S), key) -> action (..., A)``, or a directory written
        by :func:`wme.agents.sac.save_policy` (loaded ``deterministic`` by default).
      method: "erm", "simplified" (Algorithm 2) or "full" (Algorithm 1; one-member models with a
        known reward and at most ``max_full_params`` parameters, refused otherwise).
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
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    alpha, gamma = check_alpha_gamma(alpha, gamma)
    data = load(dataset)
    pol = resolve_policy(policy, deterministic=deterministic)
    task = task or _task_from(data, dataset)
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
