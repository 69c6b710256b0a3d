"""Measures the authors-preset grid on walker2d-medium-expert (shown in docs/experiments.md).

The ``authors``-preset grid (alphas 0, 0.001, 0.2): its Table-1 report, the paired differences that separate
weighting from extra training, and per-cell times and patience-stop epochs, as small files for the repository.

alpha = 0.001 gives the E-step re-fit's extra training with weights within a hair of 1, so
0.001 - 0 is the effect of the extra training and 0.2 - 0.001 the effect of the weights.

    # the grid (resumable; run in parts, seed by seed, with --seed-list S):
    WME_DATA_DIR=/work/cache/d4rl-200k wme bench d4rl --datasets walker2d-medium-expert --alphas 0 0.001 0.2 \
        --seed-list 1 2 3 4 5 --preset authors --workers 1 --out GRID --no-progress
    wme bench d4rl ... --out GRID --report-only          # GRID/report.json of the cells finished so far
    python benchmarks/d4rl/authors_grid.py GRID/report.json [PART2/report.json ...] --grid GRID [GRID2 ...] \
        --out benchmarks/d4rl/results --name authors_walker2d-medium-expert

Writes OUT/NAME_report.{json,md,png} (the merged Table-1 report: `wme.bench.d4rl_report.merge_reports`, which
also merges a later part with this archived report.json), OUT/NAME_pairs.json (the paired differences of the
final scores and of the last M-step means for 0.001 - 0, 0.2 - 0.001 and 0.2 - 0: mean, Student-t 95 %
interval, exact sign-flip p, seeds) and OUT/NAME_cells.json (per cell of the ``--grid`` directories, finished
or not: stage and M-step seconds, and per model fit the epochs run, whether the patience rule stopped it or
the cap did, and the epoch cap), printed as markdown too.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from wme.bench.d4rl_report import cells_from_report, last_mstep_mean, merge_reports, write_report
from wme.bench.stats import paired_difference, sign_flip_p
from wme.checked_io import read_json_file

PAIRS = ((0.001, 0.0), (0.2, 0.001), (0.2, 0.0))


def pairs(report: dict) -> dict:
    """Per dataset and pair (hi, lo): paired differences of the final score and of the last M-step mean."""
    cells = cells_from_report(report)
    out = {}
    for ds in report["rows"]:
        row = {}
        for hi, lo in PAIRS:
            if hi not in report["alphas"] or lo not in report["alphas"]:
                continue
            for what, value in (("final", lambda c: c.get("normalized_score")), ("last_mstep_mean", last_mstep_mean)):
                a = {s: value(cells.get((ds, hi, s), {})) for s in report["seeds"]}
                b = {s: value(cells.get((ds, lo, s), {})) for s in report["seeds"]}
                both = [s for s in report["seeds"] if a[s] is not None and b[s] is not None]
                d = None
                if both:
                    pd = paired_difference([a[s] for s in both], [b[s] for s in both])
                    d = {"mean": pd["mean"], "t_ci": pd["ci"], "n": pd["n"], "seeds": both,
                         "per_seed": pd["per_seed"], "sign_flip_p": sign_flip_p(pd["per_seed"])}
                row[f"{hi:g}-{lo:g} {what}"] = d
        out[ds] = row
    return out


def cell_records(grid: Path) -> list[dict]:
    """Per cell directory under ``grid/cells``: what has finished, its seconds and its fits' epochs."""
    recs = []
    for cfg_path in sorted(grid.glob("cells/*/alpha*/seed*/config.json")):
        d = cfg_path.parent
        rec = {"cell": str(d.relative_to(grid)), "finished": (d / "summary.json").is_file(), "iterations": []}
        if rec["finished"]:
            s = read_json_file(d / "summary.json", "a run summary")
            rec.update(seconds=s.get("seconds"), normalized_score=s.get("normalized_score"),
                       iteration0_from=s.get("iteration0_from"))
        cap = read_json_file(cfg_path, "a run config").get("config", {})
        for it in sorted(d.glob("iter*")):
            i = {"iteration": it.name}
            st = it / "stage" / "stage.json"
            if st.is_file():
                stage = read_json_file(st, "a model-stage record")
                fit = stage.get("fit")
                i["stage_seconds"] = stage.get("seconds")
                if fit:
                    i["fit_epochs"], i["fit_stopped_by_patience"] = fit.get("epochs"), fit.get("stopped_early")
                    i["fit_seconds"] = fit.get("seconds")
                    i["epoch_cap"] = (cap.get("model", {}).get("max_epochs") if it.name == "iter0"
                                      else cap.get("refit_max_epochs") or cap.get("model", {}).get("max_epochs"))
                i["estep_skipped"] = stage.get("estep_skipped")
            ms = it / "mstep" / "mstep.json"
            if ms.is_file():
                i["mstep_seconds"] = read_json_file(ms, "an M-step record").get("seconds")
            rec["iterations"].append(i)
        recs.append(rec)
    return recs


def markdown(p: dict, cells: list[dict]) -> str:
    lines = ["| dataset | difference | n | mean | t 95 % | sign-flip p |", "|---|---|---|---|---|---|"]
    for ds, row in p.items():
        for k, d in row.items():
            if d is None:
                lines.append(f"| {ds} | {k} | 0 | - | - | - |")
                continue
            ci = "-" if d["t_ci"] is None else f"[{d['t_ci'][0]:+.1f}, {d['t_ci'][1]:+.1f}]"
            lines.append(f"| {ds} | {k} | {d['n']} | {d['mean']:+.1f} | {ci} | {d['sign_flip_p']:.3g} |")
    lines += ["", "| cell | finished | iteration | fit epochs (cap) | stopped by patience | fit s | stage s | M-step s |",
              "|---|---|---|---|---|---|---|---|"]
    for c in cells:
        for i in c["iterations"] or [{}]:
            ep = "-" if i.get("fit_epochs") is None else f"{i['fit_epochs']} ({i.get('epoch_cap')})"
            lines.append(f"| {c['cell']} | {c['finished']} | {i.get('iteration', '-')} | "
                         f"{'skipped (alpha 0)' if i.get('estep_skipped') else ep} | {i.get('fit_stopped_by_patience', '-')} | "
                         f"{_s(i.get('fit_seconds'))} | {_s(i.get('stage_seconds'))} | {_s(i.get('mstep_seconds'))} |")
    return "\n".join(lines)


def _s(x) -> str:
    return "-" if x is None else f"{x:.0f}"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", help="report.json files of `wme bench d4rl --preset authors` (parts)")
    ap.add_argument("--grid", nargs="*", default=[], help="grid output directories (for the per-cell records)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--name", default="authors_walker2d-medium-expert")
    args = ap.parse_args(argv)
    reps = [read_json_file(r, what="grid report") for r in args.reports]
    report = reps[0] if len(reps) == 1 else merge_reports(reps)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".{args.name}_report"
    write_report(tmp, report)
    for ext in ("json", "md", "png"):
        if (tmp / f"report.{ext}").is_file():
            (tmp / f"report.{ext}").replace(out / f"{args.name}_report.{ext}")
    tmp.rmdir() if tmp.exists() and not any(tmp.iterdir()) else None
    p = pairs(report)
    cells = [c for g in args.grid for c in cell_records(Path(g))]
    (out / f"{args.name}_pairs.json").write_text(json.dumps(p, indent=1))
    (out / f"{args.name}_cells.json").write_text(json.dumps(cells, indent=1))
    print((out / f"{args.name}_report.md").read_text())
    print(markdown(p, cells))


if __name__ == "__main__":
    main()
