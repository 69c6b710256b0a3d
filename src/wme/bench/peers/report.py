"""The peers report: per dataset, the data's score, every peer's and wme's final score and last-evaluations
mean (mean ± std over seeds), wme minus the best peer with a Welch 95 % interval, the learning curves, and the
wall time and updates/s of every method; as report.json, report.md and report.png.

Welch's interval of a difference of means (``scipy.stats.ttest_ind(equal_var=False)``):
mean(x) - mean(y) ± t_{0.975, nu} sqrt(s_x^2/n_x + s_y^2/n_y), nu the Welch-Satterthwaite degrees of freedom.
The peers' and wme's seeds are not paired (different programs), hence Welch, not a paired interval.

Refused (ValueError), never mixed: a cell run on another build of a dataset (its sha256 differs from the file's
now), a peer cell of another protocol or settings, a wme grid evaluated at other update counts or on other
episodes than the peers.
"""

from __future__ import annotations

import dataclasses
import datetime
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from wme.bench.common import _clean, _write_json, machine_info
from wme.bench.peers.algos import PEER_SETTINGS
from wme.bench.peers.protocol import EvalProtocol, mstep_eval_steps
from wme.bench.peers.wme_rows import curve_mean


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size), "values": v.tolist()}


def welch(x: Sequence[float], y: Sequence[float]) -> Optional[dict]:
    """mean(x) - mean(y) with its Welch 95 % interval, p-value and degrees of freedom; None with fewer than two
    values on a side (no variance to estimate)."""
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2 or y.size < 2:
        return None
    r = stats.ttest_ind(x, y, equal_var=False)
    ci = r.confidence_interval(0.95)
    return {"difference": float(x.mean() - y.mean()), "ci": [float(ci.low), float(ci.high)],
            "p": float(r.pvalue), "df": float(r.df), "n": [int(x.size), int(y.size)]}


def _method(cells: dict, seeds: Sequence[int], kind: str) -> dict:
    """Stats of one method's finished cells ``{seed: record}``."""
    ok = {s: c for s, c in cells.items() if "normalized_score" in c}
    return {"kind": kind, "seeds": sorted(ok), "missing": [s for s in seeds if s not in ok],
            "final": _stats([ok[s]["normalized_score"] for s in sorted(ok)]),
            "last_evals_mean": _stats([ok[s].get("last_evals_mean") for s in sorted(ok)]),
            "curve": curve_mean([ok[s]["curve"] for s in sorted(ok)]),
            "seconds": _stats([ok[s].get("seconds") for s in sorted(ok)]),
            "updates_per_second": _stats([ok[s].get("updates_per_second") for s in sorted(ok)]),
            "updates_per_cpu_second": _stats([ok[s].get("updates_per_cpu_second") for s in sorted(ok)]),
            "errors": {str(s): c["error"] for s, c in cells.items() if "error" in c and c["error"] != "not finished"}}


def _same_data(a: Optional[dict], b: Optional[dict]) -> bool:
    """Two data scores (wme.bench.d4rl_report.data_score) of one build: the same episodes and mean return."""
    return (a is not None and b is not None and int(a["episodes"]) == int(b["episodes"])
            and abs(float(a["return_mean"]) - float(b["return_mean"])) <= 1e-6 * max(1.0, abs(float(b["return_mean"]))))


def _check_wme_protocol(grid: dict, protocol: EvalProtocol) -> None:
    cfg = grid["config"]
    points = [j * int(cfg["mstep_steps"]) + p for j in range(int(cfg["num_iterations"]))
              for p in mstep_eval_steps(int(cfg["mstep_steps"]), int(cfg["eval_interval"]))]
    same = (tuple(points) == tuple(protocol.eval_steps) and int(cfg["eval_episodes"]) == protocol.eval_episodes
            and int(cfg["final_eval_episodes"]) == protocol.final_episodes
            and int(cfg["eval_max_episode_steps"]) == protocol.max_episode_steps
            and bool(cfg["deterministic_eval"]) == protocol.deterministic)
    if not same:
        raise ValueError(f"the wme grid {grid['dir']} is evaluated at other update counts or on other episodes than "
                         f"the peers (preset {grid['preset']} vs the peers' protocol): refused, never mixed")


def build_report(results: dict, algos: Sequence[str], datasets: Sequence[str], seeds: Sequence[int], preset: str,
                 protocol: EvalProtocol, wme_grids: Sequence[dict] = (), backend: str = "d3rlpy") -> dict:
    """The report dict from peer cell summaries ``results[(peer, dataset, seed)]`` and wme grids
    (:func:`wme.bench.peers.wme_rows.read_wme_grid`); ``backend``: the peers' implementation (a cell of another
    is refused)."""
    from wme.algorithms.optimization.run_directory import dataset_sha256
    from wme.bench.d4rl_report import data_score
    from wme.bench.peers.cell import dataset_key
    from wme.data import load

    want_protocol = _clean(dataclasses.asdict(protocol))
    for g in wme_grids:
        _check_wme_protocol(g, protocol)
    rows = {}
    for ds in datasets:
        key = dataset_key(ds)
        sha = dataset_sha256(load(ds))
        data = data_score(ds)
        methods = {}
        for algo in algos:
            cells = {}
            for s in seeds:
                c = results.get((algo, ds, s), {"error": "not finished"})
                if "normalized_score" in c:
                    if c.get("dataset_sha256") != sha:
                        raise ValueError(f"the {algo} cell of {key} seed {s} was trained on another build of {key} "
                                         "(dataset sha256 differs): refused, never mixed")
                    if c.get("protocol") != want_protocol or c.get("settings") != PEER_SETTINGS[algo]:
                        raise ValueError(f"the {algo} cell of {key} seed {s} has another protocol or settings: "
                                         "refused, never mixed")
                    if c.get("backend", "d3rlpy") != backend:
                        raise ValueError(f"the {algo} cell of {key} seed {s} was trained by the "
                                         f"{c.get('backend', 'd3rlpy')} backend, not {backend}: refused, never mixed")
                cells[s] = c
            methods[f"{backend} {algo}"] = _method(cells, seeds, "peer")
        for g in wme_grids:
            for label, cells in g["methods"].items():
                mine = {s: c for (d, s), c in cells.items() if d == key}
                for s, c in mine.items():
                    if c["dataset_sha256"] is None:  # a report's cell: the build is checked by the data's score
                        if not _same_data(c.get("data_score"), data):
                            raise ValueError(f"{g['dir']}: its {key} is another build of {key} (the data's score "
                                             "differs from the file's now): refused, never mixed")
                    elif c["dataset_sha256"] != sha:
                        raise ValueError(f"the wme cell {g['dir']} {key} seed {s} was run on another build of {key} "
                                         "(dataset sha256 differs): refused, never mixed")
                if mine:
                    methods[label] = _method(mine, sorted(mine), "wme")
                    methods[label]["dir"] = g["dir"]
                    # every minibatch row from the data: no model row reaches the policy, alpha cannot matter
                    methods[label]["alpha_free"] = float(g["config"].get("real_ratio") or 0.0) >= 1.0
        peers = {m: v for m, v in methods.items() if v["kind"] == "peer" and v["final"]["n"]}
        best = max(peers, key=lambda m: peers[m]["final"]["mean"]) if peers else None
        diffs = {}
        for m, v in methods.items():
            if v["kind"] != "wme" or best is None:
                continue
            diffs[f"{m} − {best}"] = {
                "final": welch(v["final"]["values"], methods[best]["final"]["values"]),
                "last_evals_mean": welch(v["last_evals_mean"]["values"], methods[best]["last_evals_mean"]["values"])}
        plain = f"wme {preset} alpha="
        for m, v in methods.items():  # the plain preset minus each of its controls (same alpha, other settings)
            if v["kind"] == "wme" and not m.startswith(plain):
                alpha = m.rsplit("alpha=", 1)[-1]
                alphas = [k[len(plain):] for k in methods if k.startswith(plain)] if v["alpha_free"] else [alpha]
                for base in [f"{plain}{x}" for x in alphas]:
                    if base not in methods:
                        continue
                    diffs[f"{base} − {m}"] = {
                        "final": welch(methods[base]["final"]["values"], v["final"]["values"]),
                        "last_evals_mean": welch(methods[base]["last_evals_mean"]["values"],
                                                 v["last_evals_mean"]["values"])}
        rows[key] = {"data": data, "dataset_sha256": sha, "methods": methods, "best_peer": best,
                     "differences": diffs}
    return {
        "title": "wme beside the offline RL algorithms a user would pick instead: D4RL-normalised scores",
        "preset": preset, "algos": list(algos), "backend": backend, "seeds": [int(s) for s in seeds],
        "protocol": want_protocol,
        "peer_settings": {a: PEER_SETTINGS[a] for a in algos},
        "wme_grids": [{"dir": g["dir"], "label": g["label"], "preset": g["preset"],
                       "assumed_preset": bool(g.get("assumed_preset"))} for g in wme_grids],
        "score": "final: the final real-environment evaluation (the protocol's final episodes); last-evaluations "
                 "mean: the mean of the evaluations after last_block_start updates (wme's last M-step); both "
                 "D4RL-normalised, mean ± std (population) over seeds",
        "difference": "mean difference [Welch 95 % interval] (scipy.stats.ttest_ind, equal_var=False); unpaired",
        "timing": "seconds: wall time per cell (peers: building, updates and evaluations; wme: model stages and "
                  "M-steps, iteration 0 counted in every alpha's cell); updates/s: peers: updates per second of "
                  "training (d3rlpy: on one torch thread; jax: the jitted scan on the process's cores); wme: "
                  "M-step iterations per second of the jitted "
                  "training chunks (one model step and one SAC update each); updates per CPU second (peers): "
                  "over the process's CPU time, the rate on a core of its own where other jobs share the cores",
        "rows": rows, "created": datetime.datetime.now().isoformat(timespec="seconds"), "machine": machine_info(),
    }


def _fmt(st: dict) -> str:
    if not st or not st["n"]:
        return "-"
    return f"{st['mean']:.1f}" + (f" ± {st['std']:.1f}" if st["n"] > 1 else "")


def _fmt_diff(d: Optional[dict]) -> str:
    if d is None:
        return "- (fewer than 2 seeds)"
    return (f"{d['difference']:+.1f} [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}] "
            f"(p = {d['p']:.2g}, n = {d['n'][0]}/{d['n'][1]})")


def report_markdown(report: dict) -> str:
    """The report as Markdown: one table per dataset, then the differences."""
    p = report["protocol"]
    lines = [f"# {report['title']}", "",
             f"- preset `{report['preset']}`: evaluations after {', '.join(str(s) for s in p['eval_steps'][:3])}, ... "
             f"{p['eval_steps'][-1]} updates, {p['eval_episodes']} real episodes each (env seeds 10,000 + seed + i), "
             f"final: {p['final_episodes']} episodes (env seeds 20,000 + seed + i), deterministic actions; the "
             "same protocol as `wme train`.",
             f"- {report['score']}.", f"- difference: {report['difference']}.", f"- timing: {report['timing']}.",
             f"- peers: {', '.join(report['algos'])} with their papers' settings "
             "(`wme.bench.peers.algos.PEER_SETTINGS`), "
             + ("d3rlpy's implementations" if report.get("backend", "d3rlpy") == "d3rlpy" else
                "wme's JAX implementations of d3rlpy's algorithms (checked against d3rlpy update for update)")
             + "; wme: "
             + (", ".join(f"`{g['dir']}` ({g['label']}"
                          + (": a report that records no settings, taken as the plain preset" if g["assumed_preset"]
                             else "") + ")" for g in report["wme_grids"]) or "none given") + ".", ""]
    for ds, row in report["rows"].items():
        data = row["data"]
        lines += [f"## {ds} (data {'-' if data is None else format(data['normalized_score'], '.1f')})", "",
                  "| method | final | last-evaluations mean | seeds | wall time per cell (h) | updates/s | "
                  "updates per CPU second |", "|---|---|---|---|---|---|---|"]
        for m, v in row["methods"].items():
            sec = v["seconds"]
            hours = "-" if not sec["n"] else f"{sec['mean'] / 3600:.2f}"
            missing = f" (not finished: {v['missing']})" if v["missing"] else ""
            lines.append(f"| {m} | {_fmt(v['final'])} | {_fmt(v['last_evals_mean'])} | {v['final']['n']}{missing} | "
                         f"{hours} | {_fmt(v['updates_per_second'])} | {_fmt(v.get('updates_per_cpu_second') or {})} |")
        lines.append("")
        for name, d in row["differences"].items():
            lines.append(f"- {name}: final {_fmt_diff(d['final'])}; last-evaluations mean "
                         f"{_fmt_diff(d['last_evals_mean'])}")
        lines.append("")
    cpu = report['machine'].get('cpu_model') or report['machine'].get('processor')
    lines.append(f"Created {report['created']} on {cpu} "
                 f"({report['machine'].get('cpu_count')} CPUs), JAX {report['machine'].get('jax')}.")
    return "\n".join(lines) + "\n"


def plot_curves(report: dict, path: str) -> str:
    """Learning curves (mean ± std over seeds of the D4RL-normalised evaluations against updates) of every
    method, one panel per dataset, the data's score dashed; PNG written via a temporary name."""
    import os

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows = report["rows"]
    fig = Figure(figsize=(5.0 * max(1, len(rows)), 3.8))
    FigureCanvasAgg(fig)
    for k, (ds, row) in enumerate(rows.items()):
        ax = fig.add_subplot(1, max(1, len(rows)), k + 1)
        for m, v in row["methods"].items():
            c = v["curve"]
            if not c["steps"]:
                continue
            x, mu, sd = np.asarray(c["steps"]), np.asarray(c["mean"]), np.asarray(c["std"])
            line, = ax.plot(x, mu, "-" if v["kind"] == "wme" else "--", label=f"{m} (n={c['n']})")
            ax.fill_between(x, mu - sd, mu + sd, color=line.get_color(), alpha=0.15)
        if row["data"] is not None:
            ax.axhline(row["data"]["normalized_score"], color="gray", ls=":", label="data")
        ax.set_title(ds, fontsize=9)
        ax.set_xlabel("updates")
        ax.set_ylabel("D4RL-normalised score")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    return path


def write_report(out: Path, report: dict) -> dict:
    """``report`` as out/report.json, report.md and report.png; returns it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "report.json", report)
    (out / "report.md").write_text(report_markdown(report))
    plot_curves(report, str(out / "report.png"))
    return report


__all__ = ["build_report", "plot_curves", "report_markdown", "welch", "write_report"]
