"""Measures what bf16 matmuls do to quality: float32 against bf16 with the same seeds (shown in docs/performance.md).

What bf16 matmuls (``precision="bf16"``, ``wme.precision``) do to quality: float32 vs bf16, same seeds.

Four measurements, each with the same seed for both precisions (same data, split, initialisation and
minibatch order), reported as mean +- std over seeds and the paired difference bf16 - float32 with a
t-interval (95 %):

1. ``ensemble``: the dynamics ensemble at the peers' comparison setting (``mopo_model_config``: 7 x 4 x 200 SiLU,
   batch 256) fitted for ``--ensemble-epochs`` epochs (patience off) on the first ``--rows`` rows (whole
   episodes) of ``--dataset``; its mean-over-members NLL (original units) on the fit's hold-out rows and
   on a TEST set: the next whole episodes of the dataset (up to 20,000 rows), never seen by the fit.
2. ``ratio``: the density-ratio MLP of the D4RL preset (``d4rl_ratio_config``: 4 x 256 tanh) on two
   Gaussians with a closed-form ratio, x_ref ~ N(0, I_d), x_target ~ N(0.3, 0.7^2 I_d), d = ``--ratio-dim``,
   5,000 samples each: Spearman rho of the estimated and true weights on the reference samples, the median
   relative error of the mean-1 weights, and the RMSE of the centred log-ratio.
3. ``error_model``: c_hat (``ErrorModelConfig``: 4 x 256) regressing the ensemble's per-sample NLL of
   part 1 (the float32 ensemble of the same seed): best held-out MSE (standardised units) and R^2.
4. ``sac``: online SAC (2 x 256) on gymnasium ``--sac-env`` for ``--sac-steps`` environment steps
   (``online_preset("cpu")`` otherwise), mean return of 10 deterministic episodes at the end.

    WME_DATA_DIR=... .venv/bin/python benchmarks/performance/precision_quality.py [--parts ensemble ratio error_model sac]
        [--seeds 0 1 2] [--json benchmarks/performance/results/precision_quality.json]
    .venv/bin/python benchmarks/performance/precision_quality.py --quick     # functionality check, not a measurement
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import jax
import numpy as np
from scipy import stats

from wme import models
from wme.models import error_model as werr
from wme.models.config import mopo_model_config

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ensemble_epoch  # noqa: E402  (benchmarks/performance/ensemble_epoch.py: first_episodes, synthetic)
import machine_peak  # noqa: E402  (benchmarks/performance/machine_peak.py: write_result)

PRECISIONS = ("float32", "bf16")


def split_data(args):
    """(train, test) Datasets: the first ``rows`` rows of whole episodes and the next episodes (<= 20k rows)."""
    if args.synthetic:
        full = ensemble_epoch.synthetic(args.rows + 20_000)
    else:
        from wme.data import load

        full = load(args.dataset)
    train = ensemble_epoch.first_episodes(full, args.rows)
    rest = full.select_episodes(np.arange(train.num_episodes, full.num_episodes))
    return train, ensemble_epoch.first_episodes(rest, 20_000)


def ensemble_part(args, seed, precision, data, state):
    cfg = mopo_model_config(precision=precision, max_epochs=args.ensemble_epochs, patience=10 ** 6)
    t0 = time.perf_counter()
    model, hist = models.fit(jax.random.PRNGKey(seed), data[0], cfg)
    secs = time.perf_counter() - t0
    if precision == "float32":
        state[seed] = model
    return {"holdout_nll": float(np.mean(hist.holdout_loss[-1])),
            "test_nll": float(np.mean(models.evaluate_nll(model, data[1]))), "seconds": secs}


def gaussians(dim, n, seed):
    rng = np.random.default_rng(1000 + seed)
    xr = rng.normal(size=(n, dim))
    xt = 0.3 + 0.7 * rng.normal(size=(n, dim))
    log_r = -0.5 * np.sum((xr - 0.3) ** 2, 1) / 0.49 - dim * np.log(0.7) + 0.5 * np.sum(xr ** 2, 1)
    return xr.astype(np.float32), xt.astype(np.float32), log_r


def ratio_part(args, seed, precision, data, state):
    import wme.ratio as R
    from wme.ratio.base import d4rl_ratio_config

    xr, xt, log_r = gaussians(args.ratio_dim, args.ratio_samples, seed)
    est = R.fit(xr, xt, "mlp", seed=seed, config=d4rl_ratio_config(precision=precision))
    w = np.asarray(R.compute_weights(est, xr, clip=None), np.float64)
    wt = np.exp(log_r - log_r.max())
    wt /= wt.mean()
    lw = np.asarray(est.log_weights(xr), np.float64)
    return {"spearman": float(stats.spearmanr(w, wt).statistic),
            "median_rel_error": float(np.median(np.abs(w - wt) / wt)),
            "log_ratio_rmse_centred": float(np.sqrt(np.mean(((lw - lw.mean()) - (log_r - log_r.mean())) ** 2)))}


def error_model_part(args, seed, precision, data, state):
    model = state.get(seed)
    if model is None:
        model, _ = models.fit(jax.random.PRNGKey(seed), data[0],
                              mopo_model_config(max_epochs=args.ensemble_epochs, patience=10 ** 6))
        state[seed] = model
    nll = werr.dataset_nll(model, data[0])
    _, info = werr.fit_error_model(jax.random.PRNGKey(seed), data[0].inputs(), nll,
                                   werr.ErrorModelConfig(precision=precision))
    return {"best_holdout_mse": float(info.best_holdout_mse), "r2": float(info.r2), "epochs": int(info.epochs)}


def sac_part(args, seed, precision, data, state):
    from wme.agents.sac.agent import SACConfig
    from wme.agents.sac.online import online_preset, train_online

    base = online_preset("smoke" if args.quick else "cpu", env_id=args.sac_env)
    cfg = dataclasses.replace(base, total_steps=args.sac_steps, eval_every=args.sac_steps, seed=seed,
                              sac=dataclasses.replace(base.sac if args.quick else SACConfig(), precision=precision))
    with tempfile.TemporaryDirectory() as out:
        summary = train_online(cfg, out, progress=False)
    return {"return": float(summary["final_eval_return"]), "wall_time_s": float(summary["wall_time_s"])}


PARTS = {"ensemble": (ensemble_part, ("holdout_nll", "test_nll")),
         "ratio": (ratio_part, ("spearman", "median_rel_error", "log_ratio_rmse_centred")),
         "error_model": (error_model_part, ("best_holdout_mse", "r2")),
         "sac": (sac_part, ("return",))}


def paired(a, b):
    """mean, std of b - a and its 95 % t-interval (None with one seed)."""
    d = np.asarray(b, float) - np.asarray(a, float)
    if d.size < 2:
        return {"mean": float(d.mean()), "std": None, "ci95": None}
    half = stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    return {"mean": float(d.mean()), "std": float(d.std(ddof=1)), "ci95": [float(d.mean() - half), float(d.mean() + half)]}


def table(results) -> str:
    lines = ["| part | metric | float32 (mean +- std) | bf16 (mean +- std) | bf16 - float32 (paired, 95 % CI) |",
             "| --- | --- | --- | --- | --- |"]
    for part, res in results.items():
        for metric in PARTS[part][1]:
            cols = []
            for prec in PRECISIONS:
                v = [r[metric] for r in res[prec]]
                cols.append(f"{np.mean(v):.4f} +- {np.std(v, ddof=1) if len(v) > 1 else 0:.4f}")
            p = paired([r[metric] for r in res["float32"]], [r[metric] for r in res["bf16"]])
            ci = f" [{p['ci95'][0]:+.4f}, {p['ci95'][1]:+.4f}]" if p["ci95"] else ""
            lines.append(f"| {part} | {metric} | {cols[0]} | {cols[1]} | {p['mean']:+.4f}{ci} |")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--dataset", default="hopper-medium")
    p.add_argument("--synthetic", action="store_true")
    p.add_argument("--rows", type=int, default=100_000)
    p.add_argument("--ensemble-epochs", type=int, default=10)
    p.add_argument("--ratio-dim", type=int, default=4)
    p.add_argument("--ratio-samples", type=int, default=5000)
    p.add_argument("--sac-env", default="Hopper-v5")
    p.add_argument("--sac-steps", type=int, default=30_000)
    p.add_argument("--json", default=None)
    p.add_argument("--quick", action="store_true", help="tiny sizes, 1 seed: a functionality check")
    args = p.parse_args()
    if args.quick:
        args.synthetic, args.rows, args.ensemble_epochs, args.seeds = True, 3000, 1, [0]
        args.ratio_samples, args.sac_steps = 500, 1500
    data = split_data(args) if {"ensemble", "error_model"} & set(args.parts) else None
    results, state = {}, {}
    for part in args.parts:
        fn = PARTS[part][0]
        results[part] = {prec: [] for prec in PRECISIONS}
        for seed in args.seeds:
            for prec in PRECISIONS:
                r = fn(args, seed, prec, data, state)
                r["seed"] = seed
                results[part][prec].append(r)
                shown = ", ".join(f"{m} {r[m]:.4f}" for m in PARTS[part][1])
                print(f"{part:11s} seed {seed} {prec:8s}: {shown}", flush=True)
    md = table(results)
    print(md)
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if args.json:
        machine_peak.write_result(args.json, {"data_dir": os.environ.get("WME_DATA_DIR"), "seeds": args.seeds,
                                              "results": results, "table": md})


if __name__ == "__main__":
    main()
