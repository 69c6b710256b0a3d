"""Why does Algorithm 1 miss the paper's pendulum error? One study per variant (issue 3).

Each variant is the ``quick`` pendulum study (SPEC 4.1; 5 seeds, the authors' loop) with one
change along the axes the issue names: weight estimator, number of iterations, model capacity,
data coverage (and LSDG features). Algorithms 2 and 1 are run; ERM is shared with ``--base``
(a finished ``wme evaluate pendulum --preset quick`` directory) when the variant does not change
the data or the model, else fitted anew. Every variant is its own resumable study directory
``OUT/<name>``. Prints a table and writes it as JSON::

    .venv/bin/python benchmarks/pendulum_ablation.py --base runs/pendulum-quick \\
        --out runs/pendulum-ablation --variants ulsif clip3 iters20 poly hidden8x8 data10 \\
        --json benchmarks/results/pendulum_ablation.json

A seed "escapes" when its estimate is within 5 of the true return (the ERM estimates are ~60 away).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from wme.bench.common import machine_info
from wme.bench.pendulum import pendulum_preset, run_pendulum_study
from wme.jsonio import write_json_atomic

# name -> (PendulumStudyConfig overrides, EvaluationConfig overrides, methods, what it tests)
VARIANTS = {
    "baseline": ({}, {}, ("simplified", "full"), "the quick preset itself"),
    "ulsif": ({}, {"ratio_method": "ulsif"}, ("simplified", "full"),
              "weight estimator: uLSIF (kernel least squares, LOO-CV) instead of the MLP classifier"),
    "clip3": ({}, {"log_weight_clip": 3.0}, ("simplified", "full"),
              "weight estimator: log w clipped to [-3, 3] (larger effective sample size)"),
    "iters20": ({"num_iterations": 20}, {}, ("simplified", "full"), "number of iterations: 20 instead of 10"),
    "poly": ({}, {"lsdg_features": "polynomial"}, ("full",),
             "LSDG features: the authors' [1, s, s^2] instead of the RBF grid"),
    "hidden8x8": ({"model_hidden_sizes": (8, 8)}, {}, ("simplified", "full"),
                  "model capacity: two hidden layers of 8 (the paper's text)"),
    "hidden16": ({"model_hidden_sizes": (16,)}, {}, ("simplified", "full"), "model capacity: one layer of 16"),
    "data10": ({"num_offline_episodes": 10}, {}, ("simplified", "full"),
               "data coverage: 10 random episodes (N = 2000) instead of 5"),
}
_ERM_FIELDS = ("model_hidden_sizes", "num_offline_episodes", "erm_max_epochs")
ESCAPE = 5.0


def _seed_erm_from_base(base: Path, out: Path) -> int:
    """Copy the base study's ERM records and models (and true return) into out/partial."""
    src, dst = base / "partial", out / "partial"
    dst.mkdir(parents=True, exist_ok=True)
    n = 0
    for p in sorted(src.glob("seed*_erm*")) + [src / "true_return.json"]:
        if p.exists() and not (dst / p.name).exists():
            (shutil.copytree if p.is_dir() else shutil.copy)(p, dst / p.name)
            n += 1
    return n


def run_variant(name: str, out_root: Path, base: Path | None) -> dict:
    study_over, eval_over, methods, what = VARIANTS[name]
    cfg = pendulum_preset("quick", methods=methods, evaluation_overrides=tuple(eval_over.items()), **study_over)
    out = out_root / name
    reuse_erm = base is not None and not any(k in study_over for k in _ERM_FIELDS)
    if reuse_erm:
        _seed_erm_from_base(base, out)
    s = run_pendulum_study(cfg, str(out), progress=False)
    true = s["true_return"]
    # compute time of the weighted methods (and of a fresh ERM), summed over the per-(seed, method)
    # records, so a resumed or read-back variant reports the time its fits took
    secs = sum(json.loads(f.read_text())["seconds"] for m in methods + (() if reuse_erm else ("erm",))
               for f in (out / "partial").glob(f"seed*_{m}.json"))
    row = {"variant": name, "what": what, "study_overrides": study_over, "evaluation_overrides": eval_over,
           "true_return": true, "seconds": secs, "methods": {}}
    for m, v in s["methods"].items():
        est = np.asarray(v["estimates"], float)
        row["methods"][m] = {"abs_error_mean": v["abs_error_mean"], "estimates": est.tolist(),
                             "escaped": int(np.sum(np.abs(est - true) <= ESCAPE)), "seeds": int(est.size)}
    return row


def table(rows: list[dict]) -> str:
    lines = ["| variant | what | ERM err | Alg 2 err (escaped) | Alg 1 err (escaped) | compute seconds |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        def cell(m):
            v = r["methods"].get(m)
            return "-" if v is None else f"{v['abs_error_mean']:.1f} ({v['escaped']}/{v['seeds']})"
        lines.append(f"| {r['variant']} | {r['what']} | {cell('erm')} | {cell('simplified')} | {cell('full')} "
                     f"| {r['seconds']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--base", default=None, help="finished quick study to take the ERM fits from")
    p.add_argument("--out", default="runs/pendulum-ablation")
    p.add_argument("--json", default=None, help="write the rows (merged with an existing file) here")
    a = p.parse_args(argv)
    out_root = Path(a.out)
    rows = []
    for name in a.variants:
        rows.append(run_variant(name, out_root, Path(a.base) if a.base else None))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
        if a.json:  # after every variant, so an interrupted sweep keeps what it finished
            _write_rows(a.json, rows)
    print(table(rows))
    return 0


def _write_rows(path: str, rows: list[dict]) -> None:
    """Merge ``rows`` into the JSON file at ``path`` (by variant name)."""
    old = {}
    if os.path.exists(path):
        with open(path) as f:
            old = {r["variant"]: r for r in json.load(f)["rows"]}
    old.update({r["variant"]: r for r in rows})
    write_json_atomic(path, {"command": " ".join([os.path.basename(sys.executable)] + sys.argv),
                             "machine": machine_info(), "date": time.strftime("%Y-%m-%dT%H:%MZ", time.gmtime()),
                             "escape_threshold": ESCAPE, "rows": list(old.values())})


if __name__ == "__main__":
    sys.exit(main())
