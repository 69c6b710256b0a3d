"""Runs every performance benchmark in one go and summarises them (`make bench`; shown in docs/performance.md).

Every performance benchmark in one run, and one summary of them (``make bench``).

Steps (each a script of this folder, run as a subprocess in this order, one at a time so that none
disturbs another's timing; each writes a JSON into ``--out``):

  peak            machine_peak.py          float32 / bf16 matmul peak and same-shape rates
  ensemble_epoch  ensemble_epoch.py        wme.models.fit rows/s (7 x 4 x 200, batch 256, 100k Hopper rows), both precisions
  ensemble_step   ensemble_throughput.py   one fused training step: samples/s and fraction of peak, per precision
  sac             sac_throughput.py        SAC updates/s and fraction of peak, per precision
  mstep           algorithm3_throughput.py --mopo: M-step SAC steps/s incl. branched rollouts, one rollout round
                                           (50,000 x 5 model steps), E-step and the fractions of peak, per precision
  cost_curves     cost_curves.py           ERM epoch, E-step and 10,000 M-step iterations at 100k ... 1M rows
  quality         precision_quality.py     float32 vs bf16: ensemble NLL, ratio accuracy, c_hat, SAC return
  precision_auto  precision_auto.py        "auto" vs float32 vs bf16 in one process (ensemble, ratio, SAC, M-step)
  peers_row       ../peers/td3bc_row.py    d3rlpy TD3+BC and SAC updates/s beside wme's JAX TD3+BC, cpu-preset M-step and SAC

A step whose JSON is already in ``--out`` is skipped (``--force`` reruns it), so a killed run resumes.
Datasets come from ``$WME_DATA_DIR`` (hopper-medium etc.; ``wme data build``), also with ``--quick`` for
the mstep, cost_curves and quality steps (ensemble_epoch's quick check uses synthetic rows); with ``--quick`` every
script runs its own functionality check on tiny or synthetic inputs (seconds to minutes; the numbers are
not a measurement) and writes into a temporary folder unless ``--out`` is given. Tests never time anything:
this is the place where speed is measured.

    WME_DATA_DIR=... .venv/bin/python benchmarks/performance/run_all.py [--only ensemble_epoch sac] [--out benchmarks/performance/results]
    .venv/bin/python benchmarks/performance/run_all.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
PRECISIONS = ("float32", "bf16")


def steps(out: str, quick: bool) -> list[tuple[str, str, list[str]]]:
    """(step, output JSON, argv) of every benchmark run, in order."""
    q = ["--quick"] if quick else []
    peak = os.path.join(out, "machine_peak.json")  # this run's peak (step "peak"), not another machine's
    runs = [("peak", "machine_peak.json",
             ["machine_peak.py", "--out", os.path.join(out, "machine_peak.json")] + (q or ["--repeats", "5"])),
            ("ensemble_epoch", "ensemble_epoch.json",
             ["ensemble_epoch.py", "--json", os.path.join(out, "ensemble_epoch.json")]
             + (q or ["--epochs", "5", "--seeds", "0", "1", "2"]))]
    for p in PRECISIONS:
        runs.append(("ensemble_step", f"ensemble_throughput_{p}.json",
                     ["ensemble_throughput.py", "--precision", p, "--peak", peak, "--json", os.path.join(out, f"ensemble_throughput_{p}.json")]
                     + (q or ["--repeats", "5"])))
    for p in PRECISIONS:
        runs.append(("sac", f"sac_throughput_{p}.json",
                     ["sac_throughput.py", "--precision", p, "--peak", peak, "--json", os.path.join(out, f"sac_throughput_{p}.json")]
                     + (q or ["--steps", "500", "--repeats", "3"])))
    for p in PRECISIONS:
        runs.append(("mstep", f"algorithm3_mopo_{p}.json",
                     ["algorithm3_throughput.py", "--mopo", "--precision", p, "--peak", peak,
                      "--json", os.path.join(out, f"algorithm3_mopo_{p}.json")]
                     + (q or ["--preset", "cpu", "--max-rows", "100000", "--chunks", "3"])))
    runs.append(("cost_curves", "cost_curves.json",
                 ["cost_curves.py", "--precision", "bf16", "--out", os.path.join(out, "cost_curves.json")] + q))
    runs.append(("quality", "precision_quality.json",
                 ["precision_quality.py", "--json", os.path.join(out, "precision_quality.json")] + q))
    runs.append(("precision_auto", "precision_auto.json",
                 ["precision_auto.py", "--json", os.path.join(out, "precision_auto.json")] + q))
    runs.append(("peers_row", "peers_row.json", [os.path.join("..", "peers", "td3bc_row.py"), "--json", os.path.join(out, "peers_row.json")] + q))
    return runs


def _load(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def summary(out: str) -> str:
    """A markdown summary of whatever JSONs of the steps are in ``out`` (missing ones are said so)."""
    j = {name: _load(os.path.join(out, name)) for _, name, _ in steps(out, False)}
    lines = ["| measurement | float32 | bf16 |", "| --- | --- | --- |"]

    def row(label, fn):
        cells = []
        for p in PRECISIONS:
            try:
                cells.append(fn(p))
            except (TypeError, KeyError, IndexError, ValueError):
                cells.append("not run")
        lines.append(f"| {label} | {cells[0]} | {cells[1]} |")

    ee = j["ensemble_epoch.json"]
    row("ensemble training (wme.models.fit), rows/s, median over seeds",
        lambda p: f"{ee['summary'][p]['rows_per_second_median']:,.0f}")
    def rate(name, key, fraction, p, digits=1):
        d = j[name.format(p=p)]
        return f"{d[key]:,.{digits}f} ({100 * d[fraction]:.1f} %)"

    row("ensemble training step, member-samples/s (fraction of float32 peak)",
        lambda p: rate("ensemble_throughput_{p}.json", "vmapped_samples_per_second", "vmapped_fraction_of_peak", p, 0))
    row("SAC only, updates/s scan-fused (fraction of float32 peak)",
        lambda p: rate("sac_throughput_{p}.json", "scan_fused_updates_per_second", "scan_fused_fraction_of_peak", p))
    row("policy learning incl. rollouts (M-step, MOPO settings), SAC updates/s, median",
        lambda p: f"{j[f'algorithm3_mopo_{p}.json']['mstep']['sac_steps_per_second_median']:,.1f}")
    row("M-step fraction of float32 peak, median",
        lambda p: f"{100 * j[f'algorithm3_mopo_{p}.json']['flops']['mstep_fraction_of_peak_median']:.1f} %")
    row("one rollout round (50,000 x 5 model steps), s, median",
        lambda p: f"{j[f'algorithm3_mopo_{p}.json']['rollout_round']['seconds_median']:.2f}")
    text = "\n".join(lines)
    pk = j["machine_peak.json"]
    if pk:
        text = (f"Machine peak (machine_peak.json): float32 {pk['peak']['float32']['gflops']:.1f}, bf16 "
                f"{pk['peak']['bfloat16']['gflops']:.1f} GFLOP/s.\n\n" + text) if "peak" in pk else text
    cc = os.path.join(out, "cost_curves.md")
    text += "\n\nCost curves: " + (f"see {cc}" if os.path.exists(cc) else "not run")
    parts = [j["precision_quality.json"]] if j["precision_quality.json"] else [
        _load(os.path.join(out, f)) for f in sorted(os.listdir(out)) if f.startswith("precision_quality_")]
    tables = [q["table"] for q in parts if q]  # one run (this script), or runs of some --parts each
    text += "\n\nPrecision quality (precision_quality*.json):\n\n" + ("\n\n".join(tables) if tables else "not run")
    pa = j["precision_auto.json"]
    text += "\n\nPrecision auto (precision_auto.json): " + (pa["table"] if pa else "not run")
    pr = j["peers_row.json"]
    text += "\n\nPeers row (peers_row.json): " + (
        f"d3rlpy TD3+BC {pr['td3bc']['updates_per_second']:.1f} updates/s, wme M-step (cpu preset) "
        f"{pr['wme_mstep']['updates_per_second']:.1f} SAC updates/s ({pr['wme_over_td3bc']:.2f}x), same rows, one process"
        + (f"; d3rlpy SAC {pr['d3rlpy_sac']['updates_per_second']:.1f} updates/s, wme SAC "
           f"{pr['wme_sac']['updates_per_second']:.1f} ({pr['wme_sac_over_d3rlpy_sac']:.2f}x)" if "wme_sac" in pr else "")
        + (f"; wme's JAX TD3+BC {pr['jax_td3bc']['updates_per_second']:.1f} updates/s "
           f"({pr['jax_td3bc_over_td3bc']:.2f}x d3rlpy's)" if "jax_td3bc" in pr else "")
        if pr else "not run")
    return text


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    names = sorted({s for s, _, _ in steps(".", False)})
    p.add_argument("--only", nargs="+", choices=names, default=None, help="run these steps only")
    p.add_argument("--out", default=None, help="folder of the JSONs (default benchmarks/performance/results; --quick: a temp dir)")
    p.add_argument("--force", action="store_true", help="rerun steps whose JSON exists")
    p.add_argument("--quick", action="store_true", help="every script's functionality check (not a measurement)")
    p.add_argument("--summary-only", action="store_true", help="print the summary of --out and run nothing")
    args = p.parse_args()
    out = args.out or (tempfile.mkdtemp(prefix="wme_bench_quick_") if args.quick else os.path.join(HERE, "results"))
    os.makedirs(out, exist_ok=True)
    if not args.summary_only:
        todo = [s for s in steps(out, args.quick) if args.only is None or s[0] in args.only]
        for i, (step, name, argv) in enumerate(todo, 1):
            path = os.path.join(out, name)
            if os.path.exists(path) and not args.force:
                print(f"[{i}/{len(todo)}] {step}: {path} exists, skipped (--force reruns it)", flush=True)
                continue
            print(f"[{i}/{len(todo)}] {step}: {' '.join(argv)}", flush=True)
            t0 = time.perf_counter()
            rc = subprocess.run([sys.executable, os.path.join(HERE, argv[0]), *argv[1:]]).returncode
            print(f"[{i}/{len(todo)}] {step}: exit {rc} after {time.perf_counter() - t0:.0f} s", flush=True)
            if rc != 0:
                raise SystemExit(f"benchmark step {step} failed (exit {rc}): {' '.join(argv)}")
    print("\n" + summary(out))
    if args.quick:
        print("\n(--quick: functionality checks; these numbers are not a measurement)")


if __name__ == "__main__":
    main()
