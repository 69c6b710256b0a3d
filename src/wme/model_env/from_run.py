"""What :meth:`ModelEnv.from_run` reads from a run directory: the model (of a ``wme train`` stage or a
``wme model fit`` directory), its dataset (start states, divergence box), its task (termination rule,
action box) and the run's reward and divergence settings, as the arguments of :class:`ModelEnv`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple, Optional

import numpy as np

from wme import rollout as wrollout
from wme.checked_io import read_json_file
from wme.models.ensemble import EnsembleModel, load_model
from wme.models.error_model import load_error_model
from wme.rundir import step_dirs, validate_stage


class _RunModel(NamedTuple):
    """A run directory's model and the settings its rollouts used."""

    model: EnsembleModel
    divergence_factor: Optional[float]
    max_abs_state: float
    use_termination: bool
    max_episode_steps: Optional[int]
    dataset_name: Optional[str]
    task: Optional[str]
    dataset_size: Optional[int]
    start_states: str = "data"


def _train_stage_model(root: Path, stages, iteration, penalized: bool, max_episode_steps, kwargs: dict) -> _RunModel:
    """The model of ``iter{i}/stage/`` of a ``wme train`` run (the last one, or ``iteration``), checked
    against its manifest; sets the stage's reward bound (and, ``penalized``, its penalised reward) in
    ``kwargs`` unless given."""
    header = read_json_file(root / "config.json", "the train run's configuration")
    cfg = dict(header.get("config") or {})
    found = dict(stages)
    i = stages[-1][0] if iteration is None else int(iteration)
    if i not in found:
        raise ValueError(f"{root} has no published iter{i}/stage/; it has iterations {sorted(found)}")
    validate_stage(found[i], recover=f"use another iteration or re-run wme train on {root}",
                   run=header.get("run_id"), iteration=i)
    stage = read_json_file(found[i] / "stage.json", "a model-stage record")
    model = load_model(str(found[i] / "model"))
    factor = cfg.get("divergence_factor", wrollout.DEFAULT_DIVERGENCE_FACTOR)
    max_abs_state = float(cfg.get("max_abs_state", 1e10))
    use_termination = bool(cfg.get("use_termination", True))
    max_episode_steps = max_episode_steps or int(cfg.get("max_episode_steps", 1000))
    kwargs.setdefault("max_abs_reward", float(stage["reward_clip"]))
    if penalized:
        error_model = load_error_model(str(found[i] / "error_model"))
        kwargs.setdefault("penalty_coef", float(stage["penalty_coef"]))
        kwargs.setdefault("reward_clip", float(stage["reward_clip"]))
        kwargs.setdefault("error_model", error_model)
    return _RunModel(model, factor, max_abs_state, use_termination, max_episode_steps, header.get("dataset"),
                     header.get("task"), header.get("dataset_size"), str(cfg.get("start_states", "data")))


def _model_dir_model(root: Path, iteration, max_episode_steps) -> _RunModel:
    """The model of a ``wme model fit --out`` (or ``save_model``) directory, with the library's defaults."""
    if iteration is not None:
        raise ValueError(f"{root} is a model directory (wme model fit), not a train run: it has no iterations")
    model = load_model(str(root))
    fit = read_json_file(root / "fit.json", "wme model fit's record") if (root / "fit.json").is_file() else {}
    return _RunModel(model, wrollout.DEFAULT_DIVERGENCE_FACTOR, 1e10, True, max_episode_steps, fit.get("data"),
                     None, None)


def _run_model(root: Path, iteration, penalized: bool, max_episode_steps, kwargs: dict) -> _RunModel:
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such run directory")
    stages = [(i, d / "stage") for i, d in step_dirs(root, "iter") if (d / "stage").is_dir()]
    if stages:
        return _train_stage_model(root, stages, iteration, penalized, max_episode_steps, kwargs)
    if (root / "state.msgpack").is_file():
        return _model_dir_model(root, iteration, max_episode_steps)
    raise ValueError(f"{root} is neither a `wme train` run (iter<i>/stage/) nor a model directory "
                     f"(`wme model fit --out`: config.json and state.msgpack)")


def _run_dataset(root: Path, dataset, run: _RunModel):
    """``dataset`` (a Dataset, name or path), else the one the run names; checked against the model's dims
    and the run's row count."""
    from wme import data as wdata

    if dataset is None:
        if not run.dataset_name:
            raise ValueError(f"{root} does not name its dataset: pass dataset= (a Dataset, name or path)")
        try:
            dataset = wdata.load(run.dataset_name)
        except FileNotFoundError as e:
            raise FileNotFoundError(f"{root} names the dataset {run.dataset_name!r}, which is not found ({e}); "
                                    f"pass dataset=") from None
    data = wdata.load(dataset)
    model = run.model
    if (data.obs_dim, data.act_dim) != (model.obs_dim, model.act_dim):
        raise ValueError(f"the dataset has (obs, action) dims ({data.obs_dim}, {data.act_dim}) but the model "
                         f"in {root} has ({model.obs_dim}, {model.act_dim})")
    if run.dataset_size is not None and data.size != run.dataset_size:
        raise ValueError(f"the dataset has {data.size} rows but the run {root} was trained on {run.dataset_size}")
    return data


def _task_key(task, run: _RunModel, data) -> Optional[str]:
    """The canonical task name of the first of ``task``, the run's task, the dataset's metadata task / name
    and the run's dataset name that names one (a bad explicit ``task`` raises); None if none does."""
    from wme.envs.termination import canonical_task_name

    for cand in (c for c in (task, run.task, data.metadata.get("task"), data.metadata.get("name"),
                             run.dataset_name) if c):
        try:
            return canonical_task_name(os.path.basename(str(cand)))
        except ValueError:
            if cand is task:
                raise
    return None


def model_env_arguments(path, dataset=None, *, penalized: bool = True, iteration: Optional[int] = None,
                        task: Optional[str] = None, action_low=None, action_high=None, divergence_factor="run",
                        max_episode_steps: Optional[int] = None, **kwargs) -> tuple[tuple, dict]:
    """(args, kwargs) of :class:`ModelEnv` for the run directory ``path``: args = (model, init_obs (M, S),
    action_low, action_high); the rules are :meth:`ModelEnv.from_run`'s docstring."""
    from wme.envs.termination import get_termination_fn

    root = Path(path)
    run = _run_model(root, iteration, penalized, max_episode_steps, kwargs)
    data = _run_dataset(root, dataset, run)
    task_key = _task_key(task, run, data)
    if action_low is None or action_high is None:
        if task_key is None:
            raise ValueError(f"cannot tell the task of {root} (for the action box): pass task= or "
                             f"action_low= and action_high=")
        action_low, action_high = task_action_bounds(task_key)
    if task_key is not None:
        if run.use_termination:
            kwargs.setdefault("termination_fn", get_termination_fn(task_key))
        if task_key == "pendulum" and not run.model.config.learn_reward:
            from wme.envs.pendulum import pendulum_reward

            kwargs.setdefault("reward_fn", pendulum_reward)
    factor = run.divergence_factor if divergence_factor == "run" else divergence_factor
    kwargs.setdefault("state_bounds", wrollout.divergence_bounds(data.observations, factor,
                                                                 next_observations=data.next_observations))
    kwargs.setdefault("max_abs_state", run.max_abs_state)
    kwargs["max_episode_steps"] = run.max_episode_steps or 1000
    if run.start_states == "data":
        init_obs = data.initial_observations
    else:  # the run's model episodes started from the task's start distribution: so do these
        from wme.envs.start_states import task_start_states

        init_obs = task_start_states(task_key) if task_key is not None else None
        if init_obs is None:
            raise ValueError(f"{root} started its model episodes from the task's start distribution "
                             f"(start_states={run.start_states!r}), which wme does not know for task {task_key!r}")
    return (run.model, init_obs, action_low, action_high), kwargs


def task_action_bounds(task: str) -> tuple[np.ndarray, np.ndarray]:
    """(low (A,), high (A,)) float32 action box of a task (any name ``wme.envs.termination`` knows):
    ``wme.eval.scores.task_action_bounds`` (gymnasium's ``GYM_IDS[task]``) for hopper / walker2d /
    halfcheetah, +-``wme.envs.pendulum.MAX_TORQUE`` for the pendulum."""
    from wme.envs.termination import canonical_task_name
    from wme.eval.scores import task_action_bounds as gym_action_bounds

    key = canonical_task_name(task)
    if key == "pendulum":
        from wme.envs.pendulum import ACTION_DIM, MAX_TORQUE

        return np.full(ACTION_DIM, -MAX_TORQUE, np.float32), np.full(ACTION_DIM, MAX_TORQUE, np.float32)
    return gym_action_bounds(key)


__all__ = ["model_env_arguments", "task_action_bounds"]
