"""The cells of the OPE benchmark: the inputs of a dataset (its build, its target policies and their true
returns) and one (dataset, seed) cell, the ERM, Algorithm 2 and FQE estimates of every target policy, each
cached under ``out_dir/partial`` (the model-based ones per cell, FQE's per policy); cells run in this
process or as Ray tasks."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm.auto import tqdm

from wme.bench.claims import compute_claimed
from wme.bench.common import _clean, _read_json, _write_json, start_ray
from wme.checked_io import read_checkpoint_index
from wme.bench.ope.config import OPEConfig
from wme.bench.ope.metrics import value_bounds
from wme.precision import without_float32_precision
from wme.rundir import fault_point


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
        # FQE's cells carry their own settings; the true returns are extended in place (episode i: seed 123456 + i)
        skip = ("datasets", "seeds", "methods", "alphas", "fqe", "true_episodes", "true_se_fraction", "max_true_episodes")
        fp = _clean({k: v for k, v in dataclasses.asdict(cfg).items() if k not in skip})
        # the resolved networks too, so a change of a library default (e.g. precision) is detected
        fp.update(without_float32_precision(_clean({"model": dataclasses.asdict(cfg.model_config()),
                                                    "ratio": dataclasses.asdict(cfg.ratio_config())})))
        if fp_path.exists() and _read_json(fp_path) != fp:
            raise ValueError(f"{self.part} holds results of another OPE configuration; use a new --out or delete it")
        _write_json(fp_path, fp)

    def dataset(self, name: str):
        from wme.datasets import build_dataset

        if self.cfg.policy_set == "shipped":  # the datasets of the shipped behaviour policies
            return build_dataset(name, size=self.cfg.dataset_size, source="shipped", progress=self.progress)
        return build_dataset(name, size=self.cfg.dataset_size, source="train", behaviour_steps=self.cfg.behaviour_steps,
                             behaviour_preset=self.cfg.behaviour_preset, progress=self.progress)

    def policies(self, card) -> list[dict]:
        if self.cfg.policy_set == "shipped":
            from wme.bench.ope.targets import shipped_targets, spread_over_values

            pols = shipped_targets(card["task"])
            if self.cfg.num_policies > len(pols):
                raise ValueError(f"asked for {self.cfg.num_policies} target policies but the shipped {card['task']} "
                                 f"set has {len(pols)}")
            keep = spread_over_values([p["screen_value"] for p in pols], self.cfg.num_policies)
            return [dict(pols[i], source="shipped") for i in keep]
        run = Path(card["behaviour"]["run_dir"])
        index = read_checkpoint_index(run)
        chosen = select_target_policies(index, self.cfg.num_policies)
        return [dict(c, path=str(run / "checkpoints" / c["name"]), source=f"behaviour run {run.name}") for c in chosen]

    def _real_episodes(self, name: str, task: str, pol: dict, episodes: int) -> dict:
        """The real-episode record of ``pol`` with at least ``episodes`` episodes (cached; extended in place:
        episode i always has env seed 123456 + i)."""
        from wme.agents.sac import load_policy
        from wme.eval import GYM_IDS, evaluate_policy_returns

        path = self.part / f"true_{name}_{pol['name']}.json"
        rec = _read_json(path) if path.exists() else None
        have = [] if rec is None else list(rec["discounted_returns"])
        und = [] if rec is None else list(rec["undiscounted_returns"])
        if len(have) < episodes:
            policy = load_policy(pol["path"], deterministic=True)[0]
            ev = evaluate_policy_returns(GYM_IDS[task], policy, episodes=episodes - len(have), seed=123_456 + len(have),
                                         gamma=self.cfg.gamma, max_episode_steps=self.cfg.horizon)
            have += list(ev["discounted_returns"])
            und += list(ev["returns"])
        d = np.asarray(have, np.float64)
        rec = {"policy": pol["name"], "step": pol["step"], "true_return": float(d.mean()),
               "true_return_se": float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else None,
               "undiscounted_return": float(np.mean(und)), "episodes": int(d.size),
               "discounted_returns": have, "undiscounted_returns": und}
        fault_point("true_return")  # a kill here loses this policy's episodes only: the resume redoes them
        _write_json(path, rec)
        return rec

    def true_returns(self, name: str, task: str, pols: list[dict]) -> list[dict]:
        """Every target policy's true discounted return from ``true_episodes`` real episodes, then (with
        ``true_se_fraction``) doubled episode counts for those whose standard error exceeds that fraction of
        the range of the true returns, until none does or ``max_true_episodes`` is reached."""
        cfg = self.cfg
        recs = [self._real_episodes(name, task, p, cfg.true_episodes) for p in pols]
        if cfg.true_se_fraction is None:
            return recs
        while True:
            vals = [r["true_return"] for r in recs]
            limit = cfg.true_se_fraction * (max(vals) - min(vals))
            more = [j for j, r in enumerate(recs) if r["true_return_se"] is not None and r["true_return_se"] > limit
                    and r["episodes"] < cfg.max_true_episodes]
            if not more or limit <= 0:
                capped = [pols[j]["name"] for j, r in enumerate(recs)
                          if r["true_return_se"] is not None and r["true_return_se"] > limit]
                if capped:
                    import warnings

                    warnings.warn(f"{name}: the true returns of {capped} still have a standard error above "
                                  f"{cfg.true_se_fraction:g} x the range after {cfg.max_true_episodes} episodes "
                                  f"(raise --max-true-episodes)", RuntimeWarning, stacklevel=2)
                return recs
            for j in more:
                recs[j] = self._real_episodes(name, task, pols[j], min(2 * recs[j]["episodes"], cfg.max_true_episodes))

    def _evaluation_kwargs(self, task: str) -> dict:
        """The keywords of :func:`wme.api.evaluate_policy` shared by every estimate of a cell."""
        return self.cfg.evaluation_kwargs(task)  # the box of the seed's subsample

    def _estimate_policy(self, sub, pol, seed: int, key_seed: int, erm_model, common: dict, rows: dict,
                         diag: dict, secs: dict):
        """ERM (``seed``; the one ERM fit of the cell, reused once made) and, if run, Algorithm 2 for each
        alpha (``key_seed``) of one target policy, appended to ``rows`` / ``diag``, their wall times to
        ``secs`` (ERM's first call includes the ERM fit; Algorithm 2's start from that fit); returns the ERM
        model."""
        from wme.api import evaluate_policy

        cfg = self.cfg
        t0 = time.perf_counter()
        erm = evaluate_policy(sub, pol, "erm", seed=seed, erm_model=erm_model, **common)
        secs["erm"].append(time.perf_counter() - t0)
        erm_model = erm.result.erm_model
        if "erm" in rows:
            rows["erm"].append(erm.estimate)
            diag["erm"].append({"standard_error": erm.standard_error,
                                "diverged_fraction": erm.diagnostics["diverged_fraction"]})
        if "simplified" in cfg.methods:
            for a in cfg.alphas:
                t0 = time.perf_counter()
                r = evaluate_policy(sub, pol, "simplified", alpha=a, seed=key_seed, erm_model=erm_model, **common)
                m = f"simplified_alpha{a:g}"
                secs[m].append(time.perf_counter() - t0)
                rows[m].append(r.estimate)
                diag[m].append({"standard_error": r.standard_error, "ess": r.diagnostics["ess"],
                                "diverged_fraction": r.diagnostics["diverged_fraction"],
                                "selected_iteration": r.diagnostics["selected_iteration"],
                                "weighted_loss": [h["weighted_loss"] for h in r.diagnostics["history"]],
                                "estimates": [h["estimate"] for h in r.diagnostics["history"]]})
        return erm_model

    def model_cell(self, name: str, task: str, data, pols: list[dict], seed: int) -> dict:
        """The model-based estimates of the (dataset, seed) cell: every target policy on the seed's
        subsample of ``data`` (policy j's Algorithm 2 fits use the seed ``seed * 1000 + j``); cached in
        ``partial/<dataset>_seed<s>.json`` (re-run if it lacks one of the methods asked for)."""
        from wme.agents.sac import load_policy

        cfg = self.cfg
        path = self.part / f"{name}_seed{seed}.json"
        if path.exists():
            rec = _read_json(path)
            if all(m in rec["estimates"] for m in cfg.model_methods()):
                return rec
        sub = subsample_episodes(data, cfg.max_transitions, seed)
        t0 = time.perf_counter()
        common = self._evaluation_kwargs(task)
        policies = [load_policy(p["path"], deterministic=True)[0] for p in pols]
        erm_model = None
        methods = ["erm"] + [f"simplified_alpha{a:g}" for a in cfg.alphas] if "simplified" in cfg.methods else ["erm"]
        rows, diag, secs = ({m: [] for m in methods} for _ in range(3))
        for j, pol in enumerate(tqdm(policies, desc=f"{name} seed {seed}", disable=not self.progress, leave=False)):
            erm_model = self._estimate_policy(sub, pol, seed, seed * 1000 + j, erm_model, common, rows, diag, secs)
        rec = {"dataset": name, "seed": seed, "rows": sub.size, "episodes": sub.num_episodes,
               "estimates": rows, "diagnostics": diag, "method_seconds": secs,
               "erm_fit_seconds": secs["erm"][0],  # the first ERM call: the one fit + one estimate
               "seconds": time.perf_counter() - t0}
        _write_json(path, rec)
        return rec

    def fqe_cell(self, name: str, data, pols: list[dict], seed: int) -> dict:
        """d3rlpy FQE's estimate of every target policy from the seed's subsample (the model-based methods'
        rows), torch seeded by ``seed * 1000 + j``; cached per policy in
        ``partial/fqe_<dataset>_seed<s>_<policy>_<tag>.json``, the tag a hash of the FQE settings (the thread
        count and device do not count), so runs with other FQE settings sit beside each other. Jobs sharing
        an out dir split the fits (:mod:`wme.bench.claims`): each skips the policies another live job is
        fitting and waits for them at the end."""
        from wme.agents.sac import load_policy
        from wme.baselines.fqe import fqe_evaluate

        cfg = self.cfg
        want = _clean({k: v for k, v in dataclasses.asdict(cfg.fqe).items() if k not in ("torch_threads", "device")})
        sub = subsample_episodes(data, cfg.max_transitions, seed)
        tag = hashlib.sha256(json.dumps(want, sort_keys=True).encode()).hexdigest()[:8]  # FQE settings in the name
        paths = [self.part / f"fqe_{name}_seed{seed}_{p['name']}_{tag}.json" for p in pols]
        for p, path in zip(pols, paths):
            old = self.part / f"fqe_{name}_seed{seed}_{p['name']}.json"  # written before the tag
            if path.exists() and _read_json(path).get("fqe_config") != want:
                path.unlink(missing_ok=True)  # not these settings after all: redo
            if not path.exists() and old.exists() and _read_json(old).get("fqe_config") == want:
                _write_json(path, _read_json(old))
        bar = tqdm(total=len(pols), initial=sum(p.exists() for p in paths), desc=f"{name} seed {seed} FQE",
                   disable=not self.progress, leave=False)

        def compute(j: int) -> None:
            policy = load_policy(pols[j]["path"], deterministic=True)[0]
            r = fqe_evaluate(sub, policy, gamma=cfg.gamma, seed=seed * 1000 + j, config=cfg.fqe)
            _write_json(paths[j], {"policy": pols[j]["name"], "estimate": r.estimate,
                                   "standard_error": r.standard_error,
                                   "seconds": r.seconds, "losses": r.losses, "estimate_curve": r.estimate_curve,
                                   "steps": r.steps, "fqe_config": want, "rows": sub.size})
            fault_point("fqe")  # a kill after a policy's FQE record: the resume fits only the policies left
            bar.update(1)

        # several jobs on one out dir split the policies (claim files) instead of fitting the same ones
        compute_claimed(paths, compute, on_wait=lambda r: bar.set_postfix_str(f"waiting for {r.name}"))
        bar.close()
        est, diag, secs = [], [], []
        # no policy's discounted value can leave [min(0, min r), max(0, max r)] / (1 - gamma) of the data's rewards
        lo, hi = value_bounds(sub.rewards, cfg.gamma)
        for path in paths:
            rec = _read_json(path)
            est.append(rec["estimate"])
            c = rec["estimate_curve"]
            change = abs(c[-1] - c[-2]) / max(abs(c[-1]), 1e-6) if len(c) > 1 else None
            diag.append({"standard_error": rec["standard_error"],
                         "final_loss": rec["losses"][-1] if rec["losses"] else None,
                         "last_tenth_change": change, "value_bounds": [lo, hi],
                         "outside_value_bounds": not lo <= rec["estimate"] <= hi})
            secs.append(rec["seconds"])
        return {"estimates": est, "diagnostics": diag, "seconds": secs}

    def seed_run(self, name: str, task: str, data, pols: list[dict], seed: int) -> dict:
        """The (dataset, seed) cell: :meth:`model_cell` for the model-based methods asked for and
        :meth:`fqe_cell` if fqe is, merged into one record."""
        cfg = self.cfg
        rec = {"dataset": name, "seed": seed, "estimates": {}, "diagnostics": {}, "method_seconds": {}, "seconds": 0.0}
        if cfg.model_methods():
            m = self.model_cell(name, task, data, pols, seed)
            rec.update({k: v for k, v in m.items() if k not in ("estimates", "diagnostics", "method_seconds")})
            for key in ("estimates", "diagnostics", "method_seconds"):
                rec[key].update({k: v for k, v in m.get(key, {}).items() if k in cfg.model_methods()})
        if "fqe" in cfg.methods:
            f = self.fqe_cell(name, data, pols, seed)
            rec["estimates"]["fqe"], rec["diagnostics"]["fqe"] = f["estimates"], f["diagnostics"]
            rec["method_seconds"]["fqe"] = f["seconds"]
            rec["seconds"] += float(np.sum(f["seconds"]))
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
