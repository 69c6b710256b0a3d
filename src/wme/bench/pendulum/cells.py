"""The cells of the pendulum study: the target policy, the per-seed keys, and :class:`_Study`, which runs
one (seed, method) evaluation, the true return and the data of the figures, each cached under
``out_dir/partial`` (the resume rules are in the package docstring)."""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path
from typing import Any, Optional

import jax
import numpy as np

from wme import envs
from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.algorithms.evaluation import estimate_stationarity, evaluate
from wme.algorithms.model_rollouts import simulate_state_actions
from wme.bench.common import _clean, _read_json, _write_json
from wme.bench.pendulum.config import PendulumStudyConfig
from wme.precision import without_float32_precision
from wme.rundir import publish_dir

_STUDY_SALT = 2021
"""Folded into PRNGKey(seed) to derive the study key of a seed (keeps it apart from the data key)."""

_FINGERPRINT_EXCLUDE = ("seeds", "methods", "stationarity")
"""Study fields that may change between a run and its resumption."""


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
    return without_float32_precision(_clean({"study": d, "evaluation": ev,
                                             "model": dataclasses.asdict(config.model_config()),
                                             "ratio": dataclasses.asdict(config.ratio_config())}))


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


def _seed_keys(seed: int):
    k = jax.random.fold_in(jax.random.PRNGKey(int(seed)), _STUDY_SALT)
    return jax.random.split(k, 3)  # ERM, weighted loop, figures


def _stationarity_key(seed: int):
    """The key of every method's stationarity estimate for ``seed`` (common random numbers across methods;
    folded from the study key, so the keys of :func:`_seed_keys` are unchanged)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(int(seed)), _STUDY_SALT), 1)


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

    def run_stage(self, seed: int, method: str, data, key, erm_model, start_model=None,
                  start_iteration=None) -> tuple[dict, Any]:
        """Run one (seed, method), save its model and record; returns (record, model). The record's
        ``stationarity`` is :func:`estimate_stationarity` of the returned model with the seed's
        stationarity key (the same for every method; None when ``config.stationarity`` is off) and
        ``stationarity_seconds`` its time. ``start_model``: Algorithm 2's model of the seed, the start of
        method "full" (evaluate's start_model, with its record's selected iteration start_iteration; None: it
        runs Algorithm 2's iterations itself)."""
        t0 = time.perf_counter()
        cfg = self.config.evaluation_config(method)
        res = evaluate(key, data, self.policy, envs.evaluation_initial_states, config=cfg,
                       model_config=self.model_config, ratio_config=self.ratio_config,
                       reward_fn=envs.pendulum_reward, erm_model=erm_model, start_model=start_model,
                       start_iteration=start_iteration, progress=False)
        t1 = time.perf_counter()
        stat = None
        if self.config.stationarity:
            stat = estimate_stationarity(_stationarity_key(seed), data, res.model, self.policy,
                                         envs.evaluation_initial_states, config=cfg, ratio_config=self.ratio_config,
                                         reward_fn=envs.pendulum_reward)
        rec = {
            "seed": int(seed), "method": method, "estimate": res.estimate,
            "standard_error": res.standard_error, "selected_iteration": res.selected_iteration,
            "history": res.history, "start_history": res.start_history,
            "weights": np.asarray(res.weights, np.float64),
            "stationarity": stat, "seconds": t1 - t0, "stationarity_seconds": time.perf_counter() - t1,
        }
        js, md = self._paths(seed, method)
        # the model directory is published atomically first; the JSON record (atomic) marks completion
        publish_dir(md, lambda tmp: wmodels.save_model(res.model, str(tmp)))
        _write_json(js, rec)
        return _read_json(js), res.model

    def _real_states(self) -> np.ndarray:
        """Fig. 1(a): the states (n, S) of ``plot_real_episodes`` real episodes of the target policy from the
        evaluation start, keys from ``fold_in(PRNGKey(true_return_seed), 1)``."""
        k_tr = jax.random.fold_in(jax.random.PRNGKey(self.config.true_return_seed), 1)
        k_s0, k_pol = jax.random.split(k_tr)
        s0 = envs.evaluation_initial_states(k_s0, self.config.plot_real_episodes)
        states, _, _ = _real_rollout(self.policy, k_pol, s0, envs.EPISODE_LENGTH)
        return np.asarray(states[:-1]).reshape(-1, envs.STATE_DIM)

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
        real_states = self._real_states()
        # Fig. 1(c): d^pi in the ERM model and in the selected weighted model.
        get = lambda m: models[m] if models.get(m) is not None else self.load_model(seed, m)
        bounds = wrollout.divergence_bounds(data.observations, cfg.divergence_factor,
                                            next_observations=data.next_observations)  # as evaluate()
        sim_kw = dict(gamma=cfg.gamma, num_samples=self.config.num_sim_samples, burn_in=cfg.sim_burn_in,
                      reward_fn=envs.pendulum_reward, max_abs_state=cfg.max_abs_state, state_bounds=bounds,
                      num_chains=cfg.sim_num_chains, stride=cfg.sim_stride)
        x_off = data.inputs()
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
        _save_npz(path, out)
        return out


def _save_npz(path: Path, arrays: dict) -> None:
    """``np.savez`` of ``arrays`` to ``path``, written whole or not at all (a temporary file renamed)."""
    from wme.rundir import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

__all__ = ["make_target_policy"]
