"""The cells of the OPE benchmark: the inputs of a dataset (its build, its target policies and their true
returns) and one (dataset, seed) cell, the ERM and Algorithm 2 estimates of every target policy, each
cached under ``out_dir/partial``; cells run in this process or as Ray tasks."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm.auto import tqdm

from wme.bench.common import _clean, _read_json, _write_json, start_ray
from wme.bench.ope.config import OPEConfig
from wme.precision import without_float32_precision


def select_target_policies(index: list[dict], k: int) -> list[dict]:
    """K checkpoints spread evenly over the ranks of their evaluated returns (lowest to highest)."""
    ranked = sorted(index, key=lambda c: (c["eval_return"], c["step"]))
    if k > len(ranked):
        raise ValueError(f"asked for {k} target policies but the behaviour run has {len(ranked)} checkpoints")
    pos = np.unique(np.round(np.linspace(0, len(ranked) - 1, k)).astype(int))
    return [ranked[i] for i in pos]


def subsample_episodes(data, max_rows: Optional[int], seed: int):
    """Whole episodes in a random order (seeded) until ``max_rows`` rows; all rows when None."""
    if max_rows is None or data.size <= max_rows:
        return data
    rng = np.random.default_rng(seed)
    order = rng.permutation(data.num_episodes)
    lengths = data.episode_lengths()
    keep = order[: max(1, int(np.searchsorted(np.cumsum(lengths[order]), max_rows, side="right")))]
    return data.select_episodes(np.sort(keep))


class _Runner:
    """The cells of one run_ope_benchmark call in ``out/partial`` (whose config.json guards the settings)."""

    def __init__(self, cfg: OPEConfig, out: Path, progress: bool):
        self.cfg, self.out, self.progress = cfg, out, progress
        self.part = out / "partial"
        self.part.mkdir(parents=True, exist_ok=True)
        fp_path = self.part / "config.json"
        fp = _clean({k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("datasets", "seeds", "methods", "alphas")})
        # the resolved networks too, so a change of a library default (e.g. precision) is detected
        fp.update(without_float32_precision(_clean({"model": dataclasses.asdict(cfg.model_config()),
                                                    "ratio": dataclasses.asdict(cfg.ratio_config())})))
        if fp_path.exists() and _read_json(fp_path) != fp:
            raise ValueError(f"{self.part} holds results of another OPE configuration; use a new --out or delete it")
        _write_json(fp_path, fp)

    def dataset(self, name: str):
        from wme.datasets import build_dataset

        path, card = build_dataset(name, size=self.cfg.dataset_size, source="train",
                                   behaviour_steps=self.cfg.behaviour_steps,
                                   behaviour_preset=self.cfg.behaviour_preset, progress=self.progress)
        return path, card

    def policies(self, card) -> list[dict]:
        run = Path(card["behaviour"]["run_dir"])
        index = json.loads((run / "checkpoints.json").read_text())
        chosen = select_target_policies(index, self.cfg.num_policies)
        return [dict(c, path=str(run / "checkpoints" / c["name"])) for c in chosen]

    def true_return(self, name: str, task: str, pol: dict) -> dict:
        from wme.agents.sac import load_policy
        from wme.eval import GYM_IDS, evaluate_policy_returns

        path = self.part / f"true_{name}_{pol['name']}.json"
        if path.exists():
            return _read_json(path)
        policy = load_policy(pol["path"], deterministic=True)[0]
        ev = evaluate_policy_returns(GYM_IDS[task], policy, episodes=self.cfg.true_episodes, seed=123_456,
                                     gamma=self.cfg.gamma, max_episode_steps=self.cfg.horizon)
        rec = {"policy": pol["name"], "step": pol["step"], "true_return": ev["discounted_mean"],
               "true_return_se": float(np.std(ev["discounted_returns"], ddof=1) / np.sqrt(len(ev["returns"])))
               if len(ev["returns"]) > 1 else None,
               "undiscounted_return": ev["mean"], "episodes": ev["episodes"]}
        _write_json(path, rec)
        return rec

    def _evaluation_kwargs(self, task: str) -> dict:
        """The keywords of :func:`wme.api.evaluate_policy` shared by every estimate of a cell."""
        cfg = self.cfg
        return dict(gamma=cfg.gamma, task=task, horizon=cfg.horizon, model_config=cfg.model_config(),
                    ratio_config=cfg.ratio_config(), eval_episodes=cfg.model_episodes,
                    num_iterations=cfg.num_iterations, refit_max_epochs=cfg.refit_max_epochs,
                    num_sim_samples=cfg.num_sim_samples, sim_burn_in=cfg.sim_burn_in,
                    divergence_factor=cfg.divergence_factor)  # the box of the seed's subsample

    def _estimate_policy(self, sub, pol, seed: int, key_seed: int, erm_model, common: dict, rows: dict,
                         diag: dict):
        """ERM (``seed``; the one ERM fit of the cell, reused once made) and, if run, Algorithm 2 for each
        alpha (``key_seed``) of one target policy, appended to ``rows`` / ``diag``; returns the ERM model."""
        from wme.api import evaluate_policy

        cfg = self.cfg
        erm = evaluate_policy(sub, pol, "erm", seed=seed, erm_model=erm_model, **common)
        erm_model = erm.result.erm_model
        if "erm" in rows:
            rows["erm"].append(erm.estimate)
            diag["erm"].append({"standard_error": erm.standard_error,
                                "diverged_fraction": erm.diagnostics["diverged_fraction"]})
        if "simplified" in cfg.methods:
            for a in cfg.alphas:
                r = evaluate_policy(sub, pol, "simplified", alpha=a, seed=key_seed, erm_model=erm_model, **common)
                m = f"simplified_alpha{a:g}"
                rows[m].append(r.estimate)
                diag[m].append({"standard_error": r.standard_error, "ess": r.diagnostics["ess"],
                                "diverged_fraction": r.diagnostics["diverged_fraction"],
                                "selected_iteration": r.diagnostics["selected_iteration"],
                                "weighted_loss": [h["weighted_loss"] for h in r.diagnostics["history"]],
                                "estimates": [h["estimate"] for h in r.diagnostics["history"]]})
        return erm_model

    def seed_run(self, name: str, task: str, data, pols: list[dict], seed: int) -> dict:
        """The (dataset, seed) cell: every target policy's estimates on the seed's subsample of ``data``
        (policy j's Algorithm 2 fits use the seed ``seed * 1000 + j``); cached in
        ``partial/<dataset>_seed<s>.json``."""
        from wme.agents.sac import load_policy

        path = self.part / f"{name}_seed{seed}.json"
        if path.exists():
            return _read_json(path)
        cfg = self.cfg
        sub = subsample_episodes(data, cfg.max_transitions, seed)
        t0 = time.perf_counter()
        common = self._evaluation_kwargs(task)
        policies = [load_policy(p["path"], deterministic=True)[0] for p in pols]
        erm_model = None
        rows = {m: [] for m in cfg.method_names()}
        diag = {m: [] for m in cfg.method_names()}
        for j, pol in enumerate(tqdm(policies, desc=f"{name} seed {seed}", disable=not self.progress, leave=False)):
            erm_model = self._estimate_policy(sub, pol, seed, seed * 1000 + j, erm_model, common, rows, diag)
        rec = {"dataset": name, "seed": seed, "rows": sub.size, "episodes": sub.num_episodes,
               "estimates": rows, "diagnostics": diag, "seconds": time.perf_counter() - t0}
        _write_json(path, rec)
        return rec


def _run_ray(cfg: OPEConfig, out: Path, jobs, address: Optional[str]) -> dict:
    """Every (dataset, seed) cell of ``jobs`` as one Ray task (:meth:`_Runner.seed_run` in a worker, which
    must see the same paths): {(dataset, seed): record}."""
    ray = start_ray(address)

    @ray.remote
    def cell(name, task, path, pols, seed):
        from wme.data import load

        runner = _Runner(cfg, out, progress=False)
        return runner.seed_run(name, task, load(path), pols, seed)

    refs = {(name, s): cell.remote(name, task, str(path), pols, s)
            for name, task, path, card, pols, trues in jobs for s in cfg.seeds}
    return {k: ray.get(v) for k, v in refs.items()}


__all__ = ["select_target_policies", "subsample_episodes"]
