"""Merges the Table-1 reports of a `wme bench d4rl` grid run in parts into one report (the grids of docs/results.md, learning a policy).

Merge the Table-1 reports of a `wme bench d4rl` grid run in parts (other output directories or machines, e.g.
after a VM was replaced and its cells' directories were lost) into one report: the union of the finished cells,
paired differences over every seed both alphas finished (`wme.bench.d4rl_report.merge_reports`).

    python benchmarks/d4rl/d4rl_merge_reports.py PART1/report.json PART2/report.json --datasets walker2d-medium \
        --out DIR          # writes DIR/report.{json,md,png}

Refused: parts of different presets, a dataset whose data score differs between parts (another build), a cell
finished in two parts.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from wme.bench.d4rl_report import merge_reports, report_markdown, write_report
from wme.checked_io import read_json_file


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("reports", nargs="+", help="report.json files written by `wme bench d4rl`")
    p.add_argument("--datasets", nargs="*", default=None, help="keep only these datasets' rows (default: all)")
    p.add_argument("--out", required=True, help="directory for the merged report.json, report.md and report.png")
    args = p.parse_args(argv)
    parts = []
    for path in args.reports:
        rep = read_json_file(path, what="grid report")
        if args.datasets is not None:
            missing = [d for d in args.datasets if d not in rep["rows"]]
            rep = {**rep, "rows": {d: r for d, r in rep["rows"].items() if d in args.datasets}}
            if not rep["rows"]:
                raise SystemExit(f"{path} has none of the datasets {args.datasets} (missing: {missing})")
        parts.append(rep)
    merged = merge_reports(parts)
    merged["merged_from"] = [{**m, "path": str(Path(f).resolve())} for m, f in zip(merged["merged_from"], args.reports)]
    write_report(Path(args.out), merged)
    print(report_markdown(merged))
    return merged


if __name__ == "__main__":
    main()
