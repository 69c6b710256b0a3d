"""The Table-1 report of the D4RL grid (:func:`wme.bench.d4rl.run_d4rl_grid`): the paper's Table 1 (from the
package's copy), the data's own score, our per-alpha scores over seeds, and paired differences to the first alpha
(percentile bootstrap, Student-t, exact sign-flip test), on the final score and on the mean of the last M-step's
evaluations; as a dict, Markdown and a figure."""

from __future__ import annotations

import datetime
import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from wme.bench.common import _write_json, machine_info, paper_reference_path
from wme.checked_io import read_json_file

PAPER_TABLE1_SOURCE = (
    "Hishinuma & Senda (NeurIPS 2021), 'Weighted model estimation for offline model-based reinforcement "
    "learning', Table 1: D4RL MuJoCo v2, normalized scores, mean and std over 5 runs; the CQL and original "
    "MOPO columns are quoted by the paper from their own papers (no std given for CQL)."
)
"""Citation of :data:`PAPER_TABLE1` (whose numbers are read from wme/eval/reference/paper_table1.json)."""


def _paper_table1() -> tuple[tuple[str, ...], dict[str, dict[str, tuple[float, Optional[float]]]]]:
    """(columns, {dataset: {column: (mean, std or None)}}) of the package's copy of Table 1
    (:func:`wme.bench.common.paper_reference_path`), rows in the file's order."""
    table = read_json_file(paper_reference_path(), "the paper's Table 1")
    columns = tuple(table["columns"])
    return columns, {name: dict(zip(columns, (tuple(cell) for cell in row))) for name, row in table["rows"].items()}


PAPER_COLUMNS, PAPER_TABLE1 = _paper_table1()
"""PAPER_COLUMNS: ("CQL", "MOPO", "alpha=0", "alpha=0.2").
PAPER_TABLE1: paper Table 1 (normalised score mean, std) per dataset and column; see :data:`PAPER_TABLE1_SOURCE`."""

def paper_row(dataset: str) -> Optional[dict]:
    """Paper Table 1 entries of a dataset name ('hopper-medium', 'hopper-medium-v2', a path ...), or None."""
    base = os.path.basename(str(dataset)).lower()
    for suffix in (".hdf5", ".h5", ".npz"):
        if base.endswith(suffix):
            base = base[: -len(suffix)]
    for v in ("-v0", "-v1", "-v2"):
        if base.endswith(v):
            base = base[: -len(v)]
    return PAPER_TABLE1.get(base)


def _stats(values: list) -> dict:
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size), "values": v.tolist()}


def _fmt(mean, std) -> str:
    if mean is None:
        return "-"
    return f"{mean:.1f}" if std is None else f"{mean:.1f} ± {std:.1f}"


def data_score(dataset: str) -> Optional[dict]:
    """The dataset's own score: ``return_mean`` (mean undiscounted return of its episodes, the last one
    possibly cut by the dataset's end), ``normalized_score`` (normalised with the dataset's own reference
    returns where it has them, a Minari dataset's, else D4RL's; its task from the dataset's metadata or name) and ``episodes``; None when the dataset cannot be read or its task is unknown."""
    from wme.algorithms.optimization.tasks import dataset_task, normalized_score, reference_returns
    from wme.data import load

    try:
        data = load(dataset)
        task = dataset_task(data.metadata, os.path.basename(str(dataset)))
        ret = float(np.mean(data.episode_returns()))
        score = normalized_score(task, ret, reference_returns(data.metadata)) if task else None
        if score is None:
            return None
        from wme.algorithms.optimization.run_directory import dataset_sha256

        return {"return_mean": ret, "normalized_score": float(score), "episodes": int(data.num_episodes),
                "sha256": dataset_sha256(data)}
    except (ValueError, FileNotFoundError, KeyError, OSError):
        return None


def last_mstep_mean(cell: dict) -> Optional[float]:
    """Mean of the last M-step's real-environment evaluations (``curves[-1]["real_normalized"]``, D4RL-normalised)
    of a finished cell's summary; None without them. Less noisy than the final score of one policy, whose
    evaluations swing by tens of points between evaluation points."""
    curves = cell.get("curves") or []
    vals = [v for v in (curves[-1].get("real_normalized") or []) if v is not None] if curves else []
    return float(np.mean(vals)) if vals else None


def _final_score(cell: dict) -> Optional[float]:
    return cell.get("normalized_score")


def _paired_to_first(results: dict, ds: str, alphas: Sequence[float], seeds: Sequence[int],
                     value=_final_score) -> dict:
    """Per alpha after the first: the paired difference of ``value(cell)`` (default: the final score) to
    ``alphas[0]`` over the seeds where both cells have one (:func:`wme.bench.stats.paired_bootstrap`, with
    their ``seeds``, the Student-t interval ``t_ci`` and the sign-flip ``sign_flip_p``; None without a pair)."""
    from wme.bench.stats import paired_bootstrap, paired_difference, sign_flip_p

    def score(a, s):
        return value(results.get((ds, a, s), {}))

    out = {}
    for a in alphas[1:]:
        both = [s for s in seeds if score(a, s) is not None and score(alphas[0], s) is not None]
        d = None
        if both:
            hi, lo = [score(a, s) for s in both], [score(alphas[0], s) for s in both]
            d = {**paired_bootstrap(hi, lo), "seeds": both, "t_ci": paired_difference(hi, lo)["ci"]}
            d["sign_flip_p"] = sign_flip_p(d["per_seed"])
        out[f"alpha={float(a):g}"] = d
    return out


def aggregate_iqm(results: dict, datasets: Sequence[str], alphas: Sequence[float], seeds: Sequence[int]) -> dict:
    """Per alpha (``"alpha=A"``): :func:`wme.bench.stats.iqm_stratified_bootstrap` of the final normalised
    scores of its finished cells, stratified by dataset."""
    from wme.bench.stats import iqm_stratified_bootstrap

    out = {}
    for a in alphas:
        by_ds = {ds: [results.get((ds, a, s), {}).get("normalized_score") for s in seeds] for ds in datasets}
        out[f"alpha={float(a):g}"] = iqm_stratified_bootstrap(by_ds)
    return out


def build_report(results: dict, datasets: Sequence[str], alphas: Sequence[float], seeds: Sequence[int],
                 preset: str, data_scores: Optional[dict] = None, identity: Optional[dict] = None) -> dict:
    """Table-1 report dict from cell summaries ``results[(dataset, alpha, seed)]``; ``data_scores[dataset]``:
    :func:`data_score` of each dataset (computed here when not given). Per dataset: ``data`` (the data's own
    score), ``ours`` (per alpha: mean, std, values ...; ``beats_data``: the seeds whose score exceeds the
    data's; ``last_mstep_mean``: :func:`last_mstep_mean` over seeds), ``paired`` (per later alpha: the paired
    difference of the final scores to the first alpha), ``paired_last_mstep`` (the same of the last M-step means)
    and ``paper``. ``identity`` (:func:`wme.bench.identity.grid_identity`) is kept as the report's ``identity``:
    what :func:`merge_reports` compares, and the settings that differ from the paper's in the header."""
    rows = {}
    for ds in datasets:
        data = data_scores.get(ds) if data_scores is not None else data_score(ds)
        ours = {}
        for a in alphas:
            cells = [results.get((ds, a, s), {}) for s in seeds]
            ok = [c for c in cells if "normalized_score" in c]
            st = _stats([c["normalized_score"] for c in ok])
            st["returns"] = [c["return_mean"] for c in ok]
            st["failed"] = [s for s, c in zip(seeds, cells) if "normalized_score" not in c]
            st["errors"] = {str(s): c.get("error", "not run") for s, c in zip(seeds, cells)
                            if "normalized_score" not in c}
            st["b_hat"] = [c.get("b_hat") for c in ok]
            st["last_curve_normalized"] = _stats([c["last_curve_normalized"] for c in ok
                                                  if c.get("last_curve_normalized") is not None])
            st["last_mstep_mean"] = _stats([m for m in map(last_mstep_mean, ok) if m is not None])
            if data is not None:
                st["beats_data"] = [s for s, c in zip(seeds, cells)
                                    if c.get("normalized_score", -np.inf) > data["normalized_score"]]
            ours[f"alpha={float(a):g}"] = st
        paper = paper_row(ds)
        rows[ds] = {"data": data, "ours": ours, "paired": _paired_to_first(results, ds, alphas, seeds),
                    "paired_last_mstep": _paired_to_first(results, ds, alphas, seeds, value=last_mstep_mean),
                    "paper": None if paper is None else {k: {"mean": v[0], "std": v[1]} for k, v in paper.items()}}
    return {
        "title": "Policy optimisation by weighted model estimation (Algorithm 3): D4RL-normalised scores",
        "ours_label": "ours, locally built data (D4RL protocol, gymnasium MuJoCo v5)",
        "paper_label": "paper, original D4RL data (v2)",
        "paper_source": PAPER_TABLE1_SOURCE,
        "preset": preset, "alphas": [float(a) for a in alphas], "seeds": [int(s) for s in seeds],
        "score": "final real-environment evaluation of the last M-step, D4RL-normalised; mean ± std "
                 "(population std) over seeds",
        "data_column": "the dataset's own score: mean return of its episodes, D4RL-normalised",
        "paired_column": "paired difference to the first alpha over the seeds where both finished: mean "
                         "[percentile bootstrap 95 % interval, 10,000 resamples]; t: the Student-t 95 % interval; "
                         "p: the exact two-sided sign-flip test of a zero difference (smallest possible with n "
                         "seeds: 2 / 2^n). With 5 seeds the bootstrap interval is too narrow; read t and p",
        "rows": rows,
        "aggregate": aggregate_iqm(results, datasets, alphas, seeds),
        "aggregate_column": "interquartile mean of every finished run's final score pooled over the datasets "
                            "[stratified percentile bootstrap 95 % interval: runs resampled within each dataset] "
                            "(Agarwal et al., NeurIPS 2021); beside the per-dataset means above",
        "created": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": machine_info(),
        "identity": identity,
    }


def _fmt_paired(d: Optional[dict]) -> str:
    if d is None:
        return "-"
    ci = "" if d["ci"] is None else f" [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}]"
    extra = ""
    if d.get("t_ci") is not None:
        extra = f"; t [{d['t_ci'][0]:+.1f}, {d['t_ci'][1]:+.1f}]; p = {d['sign_flip_p']:.3g}"
    return f"{d['mean']:+.1f}{ci} (n={d['n']}{extra})"


def _differs_lines(report: dict) -> list[str]:
    """The header lines listing the settings of the run that differ from the paper preset's."""
    ident = report.get("identity")
    if not ident:
        return ["- Settings against the paper's: not recorded (a report of an older wme)."]
    differs = ident.get("differs_from_paper") or {}
    if not differs:
        return [f"- Settings: the paper's (preset `{ident.get('preset')}`), wme {ident.get('wme_version')}."]
    items = "; ".join(f"`{k}` {v['ours']!r} (paper {v['paper']!r})" for k, v in differs.items())
    return [f"- Settings that differ from the paper's ({len(differs)}, wme {ident.get('wme_version')}): {items}."]


def report_markdown(report: dict) -> str:
    """The report as a Markdown table."""
    alphas = [f"alpha={a:g}" for a in report["alphas"]]
    diffs = [f"{a} − {alphas[0]}" for a in alphas[1:]]
    head = (["dataset", "data"] + [f"ours {a}" for a in alphas] + [f"ours {d}" for d in diffs]
            + [f"ours {d}, last M-step mean" for d in diffs] + [f"paper {c}" for c in PAPER_COLUMNS])
    lines = [f"# {report['title']}", "",
             f"- **ours**: {report['ours_label']}; preset `{report['preset']}`, seeds {report['seeds']}.",
             f"- **paper**: {report['paper_label']}. Source: {report['paper_source']}",
             f"- Score: {report['score']}; [k/n > data]: k of the n finished seeds score above the data.",
             f"- data: {report.get('data_column', '-')}.",
             f"- ours {diffs[0] if diffs else 'difference'}: {report.get('paired_column', '-')}.",
             "- last M-step mean: the same paired difference of each run's mean over its last M-step's real "
             "evaluations (every eval_interval iterations) instead of its final score; the per-alpha cells show "
             "it as {m} after the final score.",
             "- The two halves use different data (ours are built locally), so they are shown side by side, "
             "not as a like-for-like comparison.", *_differs_lines(report), "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds, row in report["rows"].items():
        data = row.get("data")
        cells = [ds, "-" if data is None else f"{data['normalized_score']:.1f}"]
        for a in alphas:
            o = row["ours"][a]
            txt = _fmt(o["mean"], o["std"] if o["n"] > 1 else None)
            if o["n"]:
                txt += f" (n={o['n']})"
                lm = o.get("last_mstep_mean") or {}
                if lm.get("n"):
                    txt += " {" + _fmt(lm["mean"], lm["std"] if lm["n"] > 1 else None) + "}"
                if "beats_data" in o:
                    txt += f" [{len(o['beats_data'])}/{o['n']} > data]"
            errors = o.get("errors", {})
            waiting = [s for s in o["failed"] if errors.get(str(s)) == "not finished"]
            failed = [s for s in o["failed"] if s not in waiting]
            if failed:
                txt += f" [failed seeds {failed}]"
            if waiting:
                txt += f" [not finished: seeds {waiting}]"
            cells.append(txt)
        for key in ("paired", "paired_last_mstep"):
            for a in alphas[1:]:
                cells.append(_fmt_paired((row.get(key) or {}).get(a)))
        p = row["paper"]
        cells += ([_fmt(p[c]["mean"], p[c]["std"]) for c in PAPER_COLUMNS] if p else ["-"] * len(PAPER_COLUMNS))
        lines.append("| " + " | ".join(cells) + " |")
    agg = report.get("aggregate") or {}
    if agg and len(report["rows"]) > 1:
        lines += ["", f"Over the datasets: {report.get('aggregate_column', 'interquartile mean')}.", ""]
        for a in alphas:
            g = agg.get(a) or {}
            if g.get("iqm") is None:
                lines.append(f"- ours {a}: no finished runs")
                continue
            ci = "" if g.get("ci") is None else f" [{g['ci'][0]:.1f}, {g['ci'][1]:.1f}]"
            lines.append(f"- ours {a}: IQM {g['iqm']:.1f}{ci} ({g['n_runs']} runs, {g['n_datasets']} datasets)")
    return "\n".join(lines) + "\n"


def write_report(out: Path, report: dict) -> dict:
    """``report`` as out/report.json, report.md and the per-seed figure report.png; returns it."""
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "report.json", report)
    with open(out / "report.md", "w") as f:
        f.write(report_markdown(report))
    from wme.bench.d4rl_plot import plot_grid_scores

    plot_grid_scores(report, str(out / "report.png"))
    return report


def cells_from_report(report: dict) -> dict:
    """The cells of a written report as minimal cell summaries ``{(dataset, alpha, seed): summary}``: finished
    ones with their final score and return, b_hat, the last curve point and the last M-step's mean as a one-point
    curve (enough for :func:`build_report` to rebuild the same rows), the others as ``{"error": ...}``. Raises
    ValueError when the report's per-seed lists disagree in length (a hand-edited or truncated file)."""
    cells = {}
    for ds, row in report["rows"].items():
        for a in report["alphas"]:
            o = row["ours"][f"alpha={float(a):g}"]
            done = [s for s in report["seeds"] if s not in o["failed"]]
            lists = {"values": o["values"], "returns": o["returns"], "b_hat": o["b_hat"],
                     "last_curve_normalized": o["last_curve_normalized"]["values"],
                     "last_mstep_mean": o["last_mstep_mean"]["values"]}
            bad = {k: len(v) for k, v in lists.items() if len(v) != len(done)}
            if bad:
                raise ValueError(f"report row {ds} alpha={a:g}: {len(done)} finished seeds but list lengths {bad}")
            for i, s in enumerate(done):
                cells[(ds, float(a), int(s))] = {
                    "normalized_score": lists["values"][i], "return_mean": lists["returns"][i],
                    "b_hat": lists["b_hat"][i], "last_curve_normalized": lists["last_curve_normalized"][i],
                    "curves": [{"real_normalized": [lists["last_mstep_mean"][i]]}]}
            for s in o["failed"]:
                cells[(ds, float(a), int(s))] = {"error": o["errors"].get(str(s), "not finished")}
    return cells


def merge_reports(reports: Sequence[dict]) -> dict:
    """One report from grids run in parts (other machines, other output directories) of one preset: the union
    of their finished cells, rebuilt by :func:`build_report` over the union of their datasets, alphas (sorted:
    the smallest is the paired baseline) and seeds, so paired differences use every seed both alphas finished in
    any of them; ``merged_from`` records each part's date, machine, alphas and seeds. Raises ValueError naming the
    difference for different presets or run identities (``identity``: the wme version and the resolved
    configuration, :func:`wme.bench.identity.identity_differences`; a report without one is refused), a dataset
    whose arrays (sha256) or data score differ between the reports (a different build), or a cell finished in
    two reports. A cell finished in none keeps the first part's error ("not finished" where no part ran it)."""
    from wme.bench.identity import identity_differences

    if not reports:
        raise ValueError("merge_reports needs at least one report")
    presets = {r["preset"] for r in reports}
    if len(presets) != 1:
        raise ValueError(f"reports of different presets cannot be merged: {sorted(presets)}")
    for i, r in enumerate(reports[1:], 2):
        diff = identity_differences(reports[0].get("identity"), r.get("identity"))
        if diff:
            raise ValueError(f"report 1 and report {i} are of different runs: {'; '.join(diff)}")
    results, data = {}, {}
    for r in reports:
        for key, cell in cells_from_report(r).items():
            prev = results.get(key)
            if "error" in cell:
                results.setdefault(key, cell)
            elif prev is not None and "error" not in prev:
                raise ValueError(f"cell {key} is finished in two of the reports; keep one")
            else:
                results[key] = cell
        for ds, row in r["rows"].items():
            d = row["data"]
            if ds in data and d is not None and data[ds] is not None and d.get("sha256") != data[ds].get("sha256"):
                raise ValueError(f"{ds}: the dataset's sha256 differs between the reports ({data[ds].get('sha256')} "
                                 f"vs {d.get('sha256')}): different builds of the dataset")
            if ds in data and d is not None and data[ds] is not None and \
                    abs(d["normalized_score"] - data[ds]["normalized_score"]) > 1e-6:
                raise ValueError(f"{ds}: data scores differ between the reports ({data[ds]['normalized_score']:.4f} "
                                 f"vs {d['normalized_score']:.4f}): different builds of the dataset")
            data.setdefault(ds, d)
    datasets = list(dict.fromkeys(ds for r in reports for ds in r["rows"]))
    alphas = sorted({float(a) for r in reports for a in r["alphas"]})
    seeds = sorted({int(s) for r in reports for s in r["seeds"]})
    for key in [(ds, a, s) for ds in datasets for a in alphas for s in seeds]:
        results.setdefault(key, {"error": "not finished"})
    merged = build_report(results, datasets, alphas, seeds, presets.pop(), data_scores=data,
                          identity=reports[0].get("identity"))
    merged["merged_from"] = [{k: r.get(k) for k in ("created", "machine", "alphas", "seeds")} for r in reports]
    return merged


__all__ = ["PAPER_COLUMNS", "PAPER_TABLE1", "PAPER_TABLE1_SOURCE", "build_report", "cells_from_report", "data_score",
           "last_mstep_mean", "merge_reports", "paper_row", "report_markdown", "write_report"]
