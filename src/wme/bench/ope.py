"""Model-based off-policy evaluation benchmark in the style of DOPE (Fu et al., ICLR 2021).

Question (docs/method.md [M4]-[M6]): does weighting the model fit by the artificial weight make the
model a better judge of policies? For each dataset (a local D4RL-protocol build), take K
target policies of varied quality (SAC checkpoints of the dataset's behaviour run, spread
evenly over the ranks of their evaluated returns), compute each one's true discounted
return in the real environment, and estimate it from the dataset with each method:

- ``erm``: the maximum-likelihood ensemble, one fit per (dataset, seed) shared by all policies;
- ``simplified`` (Algorithm 2) for each alpha: weighted re-fits started from that ERM model,
  with weights between the offline (s, a) and the model's d^pi of each target policy.

Metrics per dataset and method (DOPE, Sec. 5): mean absolute error over policies (also divided
by the range max - min of the true returns), Spearman rank correlation between estimates and
true returns, and regret@1 = (max true return - true return of the policy ranked first by the
estimates) / (max - min). Each is computed per seed; the report gives mean and std over seeds.

Returns are discounted: eta^pi = E[sum_{t<H} gamma^t r_t], gamma = 0.99, H = 1000 (D4RL's
episode length) in both the real environment and the model; the model's start states are
the dataset's episode starts. A model episode ends, without further reward, once it diverges:
by default once a state leaves the data's per-dimension range widened by ``divergence_factor``
(1.0) times that range on each side (:func:`wme.rollout.divergence_bounds`). The fraction of
model episodes that diverged is recorded per (policy, method, seed) and summarised per method
(``diverged_fraction``); above 5 % a RuntimeWarning is raised. Resumable: every (dataset, seed)
and every true return is cached under ``out_dir/partial``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import shlex
import sys
import time
from pathlib import Path
from typing import Optional

import numpy as np
from tqdm.auto import tqdm

from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.bench.common import _clean, _read_json, _write_json, machine_info


@dataclasses.dataclass(frozen=True)
class OPEConfig:
    """Settings of the OPE benchmark (defaults: the ``cpu`` preset)."""

    datasets: tuple[str, ...] = ("hopper-medium", "walker2d-medium", "halfcheetah-medium")
    """cached dataset names (built with ``wme data build`` if missing)"""
    num_policies: int = 5
    """K target policies per dataset (behaviour checkpoints spread over the return ranks)"""
    methods: tuple[str, ...] = ("erm", "simplified")
    """erm and/or simplified (Algorithm 2)"""
    alphas: tuple[float, ...] = (0.2, 1.0)
    """powers of the weight for the simplified method"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """model-fitting seeds (also pick the data subsample)"""
    gamma: float = 0.99
    """discount of the evaluated return"""
    horizon: int = 1000
    """steps of the real and the model episodes"""
    true_episodes: int = 20
    """real episodes per target policy for its true return"""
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
    688 steps at gamma 0.99, which costs 2.3x more and dominates the CPU time)"""
    members: int = 5
    """ensemble members"""
    elites: int = 3
    """elite members"""
    hidden: tuple[int, ...] = (128, 128, 128)
    """hidden widths of each member"""
    model_max_epochs: int = 60
    """maximum epochs of the ERM fit (early stopping on a 10% hold-out)"""
    ratio_hidden: tuple[int, ...] = (64, 64)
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
    behaviour_preset: str = "d4rl"
    """preset of that behaviour run (wme.datasets.behaviour); it is trained in the cache if missing"""

    def model_config(self) -> wmodels.EnsembleConfig:
        return wmodels.mopo_model_config(num_members=self.members, num_elites=self.elites,
                                         hidden_sizes=tuple(self.hidden), max_epochs=self.model_max_epochs)

    def ratio_config(self) -> wratio.RatioConfig:
        return wratio.d4rl_ratio_config(hidden_sizes=tuple(self.ratio_hidden), learning_rate=1e-3, max_epochs=200)

    def method_names(self) -> list[str]:
        names = ["erm"] if "erm" in self.methods else []
        if "simplified" in self.methods:
            names += [f"simplified_alpha{a:g}" for a in self.alphas]
        return names


def ope_preset(name: str, **overrides) -> OPEConfig:
    """smoke: < 1 min (tests; a smoke-built hopper dataset); cpu: the CPU study; paper: full data."""
    presets = {
        "smoke": dict(datasets=("hopper-medium",), num_policies=3, seeds=(0,), horizon=100, true_episodes=3,
                      model_episodes=20, max_transitions=None, num_iterations=1, refit_max_epochs=3,
                      num_sim_samples=200, sim_burn_in=50, members=2, elites=1, hidden=(32, 32), model_max_epochs=10,
                      ratio_hidden=(16,), dataset_size=400, behaviour_steps=None, behaviour_preset="smoke"),
        "cpu": dict(),
        "paper": dict(max_transitions=None, members=7, elites=5,
                      model_max_epochs=1000, num_iterations=5, num_sim_samples=2000, sim_burn_in=None, refit_max_epochs=100, true_episodes=100,
                      model_episodes=1000, hidden=(200, 200, 200, 200), dataset_size=1_000_000, behaviour_steps=1_000_000,
                      behaviour_preset="paper", ratio_hidden=(256, 256, 256, 256)),
    }
    if name not in presets:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(presets)}")
    return OPEConfig(**{**presets[name], **overrides})


# ----------------------------------------------------------------------------- pieces


def select_target_policies(index: list[dict], k: int) -> list[dict]:
    """K checkpoints spread evenly over the ranks of their evaluated returns (lowest to highest)."""
    ranked = sorted(index, key=lambda c: (c["eval_return"], c["step"]))
    if k > len(ranked):
        raise ValueError(f"asked for {k} target policies but the behaviour run has {len(ranked)} checkpoints")
    pos = np.unique(np.round(np.linspace(0, len(ranked) - 1, k)).astype(int))
    return [ranked[i] for i in pos]


def ope_metrics(estimates, true_returns) -> dict:
    """DOPE metrics of estimates (K,) against true returns (K,)."""
    est = np.asarray(estimates, np.float64)
    tru = np.asarray(true_returns, np.float64)
    if est.shape != tru.shape or est.ndim != 1 or est.size < 2:
        raise ValueError(f"need matching 1-D arrays of at least 2 policies, got {est.shape} and {tru.shape}")
    rng = float(tru.max() - tru.min())
    abs_err = float(np.mean(np.abs(est - tru)))
    regret = float(tru.max() - tru[int(np.argmax(est))])
    return {
        "abs_error": abs_err,
        "abs_error_normalized": abs_err / rng if rng > 0 else None,
        "spearman": spearman(est, tru),
        "regret_at_1": regret / rng if rng > 0 else None,
        "regret_at_1_raw": regret,
    }


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (ties share the mean of their positions), 0-based."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x), np.float64)
    ranks[order] = np.arange(len(x), dtype=np.float64)
    for v in np.unique(x):
        m = x == v
        if m.sum() > 1:
            ranks[m] = ranks[m].mean()
    return ranks


def spearman(a, b) -> Optional[float]:
    """Spearman rank correlation (Pearson correlation of average ranks); None if a side is constant."""
    ra, rb = _ranks(np.asarray(a, np.float64)), _ranks(np.asarray(b, np.float64))
    sa, sb = ra.std(), rb.std()
    if sa == 0 or sb == 0:
        return None
    return float(np.mean((ra - ra.mean()) * (rb - rb.mean())) / (sa * sb))


def subsample_episodes(data, max_rows: Optional[int], seed: int):
    """Whole episodes in a random order (seeded) until ``max_rows`` rows; all rows when None."""
    if max_rows is None or data.size <= max_rows:
        return data
    rng = np.random.default_rng(seed)
    order = rng.permutation(data.num_episodes)
    lengths = data.episode_lengths()
    keep = order[: max(1, int(np.searchsorted(np.cumsum(lengths[order]), max_rows, side="right")))]
    return data.select_episodes(np.sort(keep))


# ----------------------------------------------------------------------------- runner


class _Runner:
    def __init__(self, cfg: OPEConfig, out: Path, progress: bool):
        self.cfg, self.out, self.progress = cfg, out, progress
        self.part = out / "partial"
        self.part.mkdir(parents=True, exist_ok=True)
        fp_path = self.part / "config.json"
        fp = _clean({k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("datasets", "seeds", "methods", "alphas")})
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

    def seed_run(self, name: str, task: str, data, pols: list[dict], seed: int) -> dict:
        from wme.agents.sac import load_policy
        from wme.api import evaluate_policy

        path = self.part / f"{name}_seed{seed}.json"
        if path.exists():
            return _read_json(path)
        cfg = self.cfg
        sub = subsample_episodes(data, cfg.max_transitions, seed)
        t0 = time.perf_counter()
        common = dict(gamma=cfg.gamma, task=task, horizon=cfg.horizon, model_config=cfg.model_config(),
                      ratio_config=cfg.ratio_config(), eval_episodes=cfg.model_episodes,
                      num_iterations=cfg.num_iterations, refit_max_epochs=cfg.refit_max_epochs,
                      num_sim_samples=cfg.num_sim_samples, sim_burn_in=cfg.sim_burn_in,
                      divergence_factor=cfg.divergence_factor)  # the box of the seed's subsample
        policies = [load_policy(p["path"], deterministic=True)[0] for p in pols]
        erm_model = None
        rows = {m: [] for m in cfg.method_names()}
        diag = {m: [] for m in cfg.method_names()}
        for j, pol in enumerate(tqdm(policies, desc=f"{name} seed {seed}", disable=not self.progress, leave=False)):
            key_seed = seed * 1000 + j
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
        rec = {"dataset": name, "seed": seed, "rows": sub.size, "episodes": sub.num_episodes,
               "estimates": rows, "diagnostics": diag, "seconds": time.perf_counter() - t0}
        _write_json(path, rec)
        return rec


def _diverged_mean(record: dict, method: str) -> Optional[float]:
    """Mean over the target policies of the diverged fraction of ``method``'s model episodes in one
    seed record (None for records written before the count existed)."""
    vals = [d.get("diverged_fraction") for d in record["diagnostics"][method]]
    return None if any(v is None for v in vals) or not vals else float(np.mean(vals))


def _mean_std(values):
    vals = [v for v in values if v is not None]
    if not vals:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(np.mean(vals)), "std": float(np.std(vals)), "n": len(vals)}


def run_ope_benchmark(cfg: OPEConfig, out_dir: str, *, progress: bool = True, backend: str = "local",
                      ray_address: Optional[str] = None, command: Optional[str] = None) -> dict:
    """Run the grid; write summary.json, report.md and scatter.png in ``out_dir``; return the summary."""
    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be local or ray, got {backend!r}")
    for m in cfg.methods:
        if m not in ("erm", "simplified"):
            raise ValueError(f"OPE methods are erm and simplified (Algorithm 1 is limited to tiny models), got {m!r}")
    f = cfg.divergence_factor
    if f is not None and not (isinstance(f, (int, float)) and np.isfinite(f) and f >= 0):
        raise ValueError(f"divergence_factor must be a finite number >= 0 or None, got {f!r}")
    from wme.data import load
    from wme.data.names import parse_name

    out = Path(out_dir)
    runner = _Runner(cfg, out, progress)
    t0 = time.perf_counter()
    summary = {"config": _clean(dataclasses.asdict(cfg)), "datasets": {}, "machine": machine_info(),
               "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
               "command": command or "wme " + " ".join(shlex.quote(a) for a in sys.argv[1:])}
    jobs = []
    for name in cfg.datasets:
        task, _ = parse_name(name)
        path, card = runner.dataset(name)
        pols = runner.policies(card)
        trues = [runner.true_return(name, task, p) for p in pols]
        jobs.append((name, task, path, card, pols, trues))
    if backend == "ray":
        seed_records = _run_ray(cfg, out, jobs, ray_address)
    else:
        seed_records = {}
        for name, task, path, card, pols, trues in jobs:
            data = load(path)
            for s in cfg.seeds:
                seed_records[(name, s)] = runner.seed_run(name, task, data, pols, s)
    for name, task, path, card, pols, trues in jobs:
        true_vals = [t["true_return"] for t in trues]
        methods = {}
        for m in cfg.method_names():
            per_seed = []
            ests = []
            for s in cfg.seeds:
                e = seed_records[(name, s)]["estimates"][m]
                ests.append(e)
                per_seed.append(dict(ope_metrics(e, true_vals),
                                     diverged_fraction=_diverged_mean(seed_records[(name, s)], m)))
            methods[m] = {
                **{k: _mean_std([p[k] for p in per_seed]) for k in ("abs_error", "abs_error_normalized", "spearman",
                                                                  "regret_at_1", "diverged_fraction")},
                "estimates": ests, "per_seed": per_seed,
            }
            wrollout.warn_if_diverged(methods[m]["diverged_fraction"]["mean"],
                                      f"the {name} {m} model episodes (mean over seeds and policies)",
                                      cfg.divergence_factor, "OPEConfig.divergence_factor / wme bench ope "
                                      "--divergence-factor (larger widens the box; none: only non-finite / |s| > 1e10)")
        summary["datasets"][name] = {
            "task": task, "card": {k: card.get(k) for k in ("size", "episodes", "return_mean", "normalized_score_mean")},
            "policies": [{"name": p["name"], "step": p["step"], "eval_return": p["eval_return"], **t}
                         for p, t in zip(pols, trues)],
            "true_returns": true_vals, "methods": methods,
            "seconds_per_seed": [seed_records[(name, s)]["seconds"] for s in cfg.seeds],
        }
    summary["wall_time_s"] = time.perf_counter() - t0
    _write_json(out / "summary.json", summary)
    (out / "report.md").write_text(format_report(summary))
    plot_scatter(summary, str(out / "scatter.png"))
    return summary


def _run_ray(cfg: OPEConfig, out: Path, jobs, address: Optional[str]) -> dict:
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the optional extra
        raise ValueError("backend 'ray' needs the optional extra: pip install 'wme[ray]'") from e
    address = address or os.environ.get("RAY_ADDRESS")
    if not ray.is_initialized():
        ray.init(address=address) if address else ray.init()

    @ray.remote
    def cell(name, task, path, pols, seed):
        from wme.data import load

        runner = _Runner(cfg, out, progress=False)
        return runner.seed_run(name, task, load(path), pols, seed)

    refs = {(name, s): cell.remote(name, task, str(path), pols, s)
            for name, task, path, card, pols, trues in jobs for s in cfg.seeds}
    return {k: ray.get(v) for k, v in refs.items()}


def _fmt(m: dict, digits: int = 2) -> str:
    if m["mean"] is None:
        return "n/a"
    return f"{m['mean']:.{digits}f} ± {m['std']:.{digits}f}"


def format_report(summary: dict) -> str:
    cfg = summary["config"]
    lines = [
        "# Model-based off-policy evaluation (DOPE-style)", "",
        f"- command: `{summary['command']}`",
        f"- date: {summary['date']}; machine: {summary['machine']['platform']}, {summary['machine']['cpu_count']} CPUs, "
        f"JAX {summary['machine']['jax']} ({summary['machine']['jax_backend']})",
        f"- seeds {cfg['seeds']}, {cfg['num_policies']} target policies per dataset, gamma {cfg['gamma']}, "
        f"horizon {cfg['horizon']}, true returns from {cfg['true_episodes']} real episodes, "
        f"model estimates from {cfg['model_episodes']} model episodes",
        f"- model: {cfg['members']} members ({cfg['elites']} elites) x {cfg['hidden']}; data subsample "
        f"{cfg['max_transitions']} rows per seed; Algorithm 2: {cfg['num_iterations']} iterations, "
        f"{cfg['refit_max_epochs']} epochs per re-fit",
        f"- wall time: {summary['wall_time_s']:.0f} s", "",
        "Metrics are mean ± std over seeds. |err|/range divides by max - min of the true returns; "
        "regret@1 is normalised the same way (0 = the best policy is ranked first). diverged: fraction of "
        "the model episodes ended by the divergence rule (a state outside the data's per-dimension range "
        f"widened by {cfg.get('divergence_factor')} x that range; None: only non-finite / |s| > 1e10).", "",
    ]
    for name, d in summary["datasets"].items():
        lines += [f"## {name}", "",
                  "| policy | steps | true discounted return | " + " | ".join(d["methods"]) + " |",
                  "|---|---|---|" + "---|" * len(d["methods"])]
        for j, p in enumerate(d["policies"]):
            cells = []
            for m, md in d["methods"].items():
                vals = [e[j] for e in md["estimates"]]
                cells.append(f"{np.mean(vals):.1f} ± {np.std(vals):.1f}")
            lines.append(f"| {p['name']} | {p['step']} | {p['true_return']:.1f} | " + " | ".join(cells) + " |")
        lines += ["", "| method | abs error | abs error / range | Spearman | regret@1 | diverged |",
                  "|---|---|---|---|---|---|"]
        for m, md in d["methods"].items():
            div = md.get("diverged_fraction", {"mean": None})
            lines.append(f"| {m} | {_fmt(md['abs_error'], 1)} | {_fmt(md['abs_error_normalized'])} | "
                         f"{_fmt(md['spearman'])} | {_fmt(md['regret_at_1'])} | {_fmt(div, 3)} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def plot_scatter(summary: dict, path: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary["datasets"])
    fig, axes = plt.subplots(1, len(names), figsize=(4.5 * len(names), 4.2), squeeze=False)
    for ax, name in zip(axes[0], names):
        d = summary["datasets"][name]
        tru = np.asarray(d["true_returns"])
        for m, md in d["methods"].items():
            est = np.asarray(md["estimates"])  # (seeds, K)
            ax.scatter(np.tile(tru, est.shape[0]), est.ravel(), label=m, alpha=0.7, s=22)
        lo = min(tru.min(), min(np.min(md["estimates"]) for md in d["methods"].values()))
        hi = max(tru.max(), max(np.max(md["estimates"]) for md in d["methods"].values()))
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="estimate = true")
        ax.set_title(name)
        ax.set_xlabel("true discounted return")
        ax.set_ylabel("model estimate")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
