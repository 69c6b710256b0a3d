"""Measures ensemble training in rows per second as `wme.models.fit` runs it (shown in docs/performance.md).

Ensemble training in rows per second, measured as ``wme.models.fit`` runs it, and the held-out NLL it reaches.

The setting of the peers' comparison table (OfflineRL-Kit / unifloral / wme): 7 members of 4 x 200 SiLU
(``mopo_model_config``), batch 256 per member, Hopper sizes (S = 11, A = 3, reward learned), one epoch =
every member takes one pass over the training rows in its own random order. rows/s = training rows x
epochs / wall seconds of the fit (an epoch over 95,000 rows is 95,000 rows whatever the member count, as in
the table). The timed fit runs ``--epochs`` epochs with patience off, after an untimed 1-epoch fit that
compiles the same chunk function (``epochs_per_chunk=1``), so compilation is excluded; it includes
everything a fit does per epoch: the per-member permutations, the minibatch gathers, the Adam steps, the
hold-out evaluation and the host loop over chunks.

Quality: the mean over members of the held-out NLL (original units, the fit's own hold-out rows) after
the same epochs, for each ``--precision`` and ``--seeds`` (the same seed gives both precisions the same
split, initialisation and minibatch order), and the paired difference bf16 - float32 per seed.

Data: the first whole episodes of ``--dataset`` (default hopper-medium from $WME_DATA_DIR) up to
``--rows`` rows (default 100,000); without a dataset, ``--synthetic`` rows (normal inputs, a smooth target).

    WME_DATA_DIR=... .venv/bin/python benchmarks/performance/ensemble_epoch.py [--rows 100000] [--epochs 3]
        [--precision float32 bf16] [--seeds 0 1 2] [--json benchmarks/performance/results/ensemble_epoch.json]
    .venv/bin/python benchmarks/performance/ensemble_epoch.py --quick      # functionality check, not a measurement
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import numpy as np

from wme import models
from wme.data.dataset import Dataset
from wme.models.config import mopo_model_config

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import machine_peak  # noqa: E402  (benchmarks/performance/machine_peak.py: write_result)


def first_episodes(data, rows: int):
    """The first whole episodes of ``data`` with at most ``rows`` rows in total (at least one)."""
    lengths = data.episode_lengths()
    keep = np.flatnonzero(np.cumsum(lengths) <= rows)
    return data.select_episodes(keep if keep.size else np.array([0]))


def synthetic(rows: int, seed: int = 0) -> Dataset:
    """Hopper-shaped rows (S = 11, A = 3) with a smooth nonlinear next state and reward (one episode
    per 1,000 rows); for machines without the dataset cache."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(rows, 11)).astype(np.float32)
    act = rng.uniform(-1, 1, size=(rows, 3)).astype(np.float32)
    nxt = (obs + 0.1 * np.tanh(obs @ rng.normal(size=(11, 11)) + act @ rng.normal(size=(3, 11)))
           + 0.01 * rng.normal(size=(rows, 11))).astype(np.float32)
    rew = (np.sin(obs[:, 0]) + 0.1 * act.sum(1)).astype(np.float32)
    term = np.zeros(rows, bool)
    tout = np.zeros(rows, bool)
    tout[999::1000] = True
    tout[-1] = True
    return Dataset(observations=obs, actions=act, next_observations=nxt, rewards=rew, terminals=term,
                   timeouts=tout)


def timed_fit(data, precision: str, epochs: int, seed: int) -> dict:
    """Compile with a 1-epoch fit, then time an ``epochs``-epoch fit; rows/s and the held-out NLL."""
    cfg = mopo_model_config(precision=precision, max_epochs=epochs, patience=10 ** 6, epochs_per_chunk=1)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    models.fit(key, data, dataclasses.replace(cfg, max_epochs=1))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    model, hist = models.fit(key, data, cfg)
    jax.block_until_ready(model.params)
    secs = time.perf_counter() - t0
    return {
        "precision": precision, "seed": seed, "epochs": int(hist.epochs), "num_train": int(hist.num_train),
        "num_holdout": int(hist.num_holdout), "seconds": secs, "first_fit_seconds_incl_compilation": compile_s,
        "rows_per_second": hist.num_train * hist.epochs / secs,
        "member_samples_per_second": cfg.num_members * hist.num_train * hist.epochs / secs,
        "holdout_nll_last_epoch_mean": float(np.mean(hist.holdout_loss[-1])),
        "holdout_nll_best_mean": float(np.mean(hist.best_holdout)),
    }


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="hopper-medium", help="wme.data.load name or path")
    p.add_argument("--synthetic", action="store_true", help="synthetic Hopper-shaped rows instead of a dataset")
    p.add_argument("--rows", type=int, default=100_000)
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--precision", nargs="+", default=["float32", "bf16"], choices=["float32", "bf16"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--json", default=None)
    p.add_argument("--quick", action="store_true", help="--synthetic --rows 3000 --epochs 1 (not a measurement)")
    args = p.parse_args()
    if args.quick:
        args.synthetic, args.rows, args.epochs = True, 3000, 1
    if args.synthetic:
        data, source = synthetic(args.rows), f"synthetic Hopper-shaped, {args.rows} rows"
    else:
        from wme.data import load

        data = first_episodes(load(args.dataset), args.rows)
        source = f"{args.dataset}: first {data.num_episodes} episodes, {data.size} rows"
    print(f"data: {source}; 7 x 4 x 200 SiLU, batch 256 per member; {args.epochs} timed epochs", flush=True)
    records = []
    for seed in args.seeds:
        for prec in args.precision:
            r = timed_fit(data, prec, args.epochs, seed)
            records.append(r)
            print(f"seed {seed} {prec:8s}: {r['rows_per_second']:9,.0f} rows/s ({r['member_samples_per_second']:,.0f} "
                  f"member-samples/s; {r['seconds']:.2f} s for {r['epochs']} x {r['num_train']} rows)  held-out NLL "
                  f"after {r['epochs']} epochs {r['holdout_nll_last_epoch_mean']:.4f}", flush=True)
    summary = {}
    for prec in args.precision:
        rs = [r for r in records if r["precision"] == prec]
        summary[prec] = {"rows_per_second_median": float(np.median([r["rows_per_second"] for r in rs])),
                         "holdout_nll_mean": float(np.mean([r["holdout_nll_last_epoch_mean"] for r in rs])),
                         "holdout_nll_std": float(np.std([r["holdout_nll_last_epoch_mean"] for r in rs]))}
    if {"float32", "bf16"} <= set(args.precision):
        by = {(r["seed"], r["precision"]): r for r in records}
        diffs = [by[(s, "bf16")]["holdout_nll_last_epoch_mean"] - by[(s, "float32")]["holdout_nll_last_epoch_mean"]
                 for s in args.seeds]
        summary["paired_nll_difference_bf16_minus_float32"] = {"per_seed": diffs, "mean": float(np.mean(diffs))}
        summary["speedup_bf16_over_float32"] = (summary["bf16"]["rows_per_second_median"]
                                                / summary["float32"]["rows_per_second_median"])
        print(f"bf16 / float32 rows/s: {summary['speedup_bf16_over_float32']:.2f}x; paired held-out NLL difference "
              f"(bf16 - float32) per seed: {', '.join(f'{d:+.4f}' for d in diffs)}")
    for prec in args.precision:
        s = summary[prec]
        print(f"{prec:8s}: median {s['rows_per_second_median']:,.0f} rows/s; held-out NLL {s['holdout_nll_mean']:.4f} "
              f"+- {s['holdout_nll_std']:.4f} over {len(args.seeds)} seed(s)")
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if args.json:
        machine_peak.write_result(args.json, {"data_dir": os.environ.get("WME_DATA_DIR"), "data": source,
                                              "records": records, "summary": summary})


if __name__ == "__main__":
    main()
