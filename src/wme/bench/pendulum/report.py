"""The pendulum study's aggregation and report: per-method statistics over seeds, the paper's numbers
(``wme/eval/reference/paper_table1.json``) and the Markdown report beside them (experiments.md [E1])."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import numpy as np

from wme.bench import plots
from wme.bench.common import _read_json, paper_reference_path

_PAPER_KEY = "pendulum_policy_evaluation"
"""Key of the pendulum numbers in the paper reference file."""


def default_reference_path() -> Path:
    """The package's copy of the paper's tables: ``wme/eval/reference/paper_table1.json``."""
    return paper_reference_path()


def load_paper_reference(path: Optional[str] = None) -> tuple[Optional[dict], str]:
    """The paper's pendulum numbers ``{"true_return", "erm_estimate", "algorithm1_estimate",
    "gamma"}`` and a note; ``(None, reason)`` when the file is missing or lacks the key."""
    p = Path(path) if path is not None else default_reference_path()
    if not p.exists():
        return None, f"paper reference file {p} not found; paper columns left empty"
    try:
        ref = _read_json(p)[_PAPER_KEY]
    except (KeyError, ValueError, TypeError) as e:
        return None, f"paper reference file {p} has no usable {_PAPER_KEY!r} entry ({e!r}); paper columns left empty"
    return ref, f"paper numbers from {p}"


METHOD_LABELS = {**plots.METHOD_LABELS, "full_authors": "Alg. 1 (authors' variant)",
                 "full_weighted_fit": "Alg. 1 (weighted-fit centre)"}
"""Labels of the study's methods (wme.bench.plots' and the two Algorithm 1 ablations)."""


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def _stat(records: list[dict], key: str) -> list:
    """Per seed ``record["stationarity"][key]`` (None for records without it)."""
    return [(r.get("stationarity") or {}).get(key) for r in records]


def _mean(values: list) -> Optional[float]:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else None


def _method_summary(records: list[dict], true_mean: float) -> dict:
    """Per method: estimates, their mean / std / absolute errors, the selected checkpoints' diverged
    fractions, the stationarity of the returned models (final_grad_norms = ||grad (L_hat + R)||,
    final_grad_norms_unregularised = ||grad L_hat||, final_weighted_losses = L_hat, each per seed under
    the seed's common fresh weights, and their means) and the histories."""
    est = np.array([np.nan if r["estimate"] is None else float(r["estimate"]) for r in records])
    err = np.abs(est - true_mean)
    # fraction of the selected checkpoint's model episodes that diverged (None: older records)
    div = [r["history"][int(r["selected_iteration"])].get("diverged_fraction") for r in records]
    grads, losses = _stat(records, "grad_norm"), _stat(records, "weighted_loss")
    return {
        "estimates": est.tolist(),
        "diverged_fractions": div,
        "mean": float(np.mean(est)),
        "std": float(np.std(est, ddof=1)) if len(est) > 1 else 0.0,
        "abs_error_mean": float(np.mean(err)),
        "abs_errors": err.tolist(),
        "final_grad_norms": grads,
        "final_grad_norms_unregularised": _stat(records, "grad_norm_unregularised"),
        "final_weighted_losses": losses,
        "final_grad_norm_mean": _mean(grads),
        "final_weighted_loss_mean": _mean(losses),
        "histories": [r["history"] for r in records],
    }


def _fmt(x, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(float(x)) else f"{float(x):.{digits}f}"


def _estimate_table(summary: dict, ref: Optional[dict], ref_note: str) -> list[str]:
    """The header and the table of true return and estimates (ours beside the paper's)."""
    study = summary["config"]["study"]
    seeds = study["seeds"]
    true = summary["true_return"]
    paper_true = ref.get("true_return") if ref else None
    alg1 = ref.get("algorithm1_estimate") if ref else None
    # the paper's Algorithm 1 number came from the authors' code: it is also the authors' variant's
    paper_vals = {"erm": ref.get("erm_estimate") if ref else None, "simplified": None, "full": alg1,
                  "full_authors": alg1}
    lines = [
        "# Pendulum policy evaluation (experiments.md [E1]; paper Sec. 6.1, Fig. 1)",
        "",
        f"Target policy: swing-up controller (torque noise std {study['noise_std']}); gamma "
        f"{summary['config']['evaluation']['erm']['gamma']}; {len(seeds)} seed(s) {seeds}; "
        f"{study['num_iterations']} weighted iterations; offline data {study['num_offline_episodes']} x 200 "
        "random-torque steps per seed.",
        "",
        f"| quantity | ours (mean ± std over {len(seeds)} seeds) | ours: mean abs. error | paper | paper abs. error |",
        "|---|---|---|---|---|",
        f"| true discounted return ({study['true_return_episodes']} real episodes; ours ± s.e.) | "
        f"{_fmt(true, 2)} ± {_fmt(summary['true_return_se'], 2)} | – | {_fmt(paper_true)} | – |",
    ]
    for m, s in summary["methods"].items():
        pv = paper_vals.get(m)
        perr = abs(pv - paper_true) if (pv is not None and paper_true is not None) else None
        paper_cell = _fmt(pv) if pv is not None else ("n/a (reported to beat ERM)" if m == "simplified" and ref else "n/a")
        lines.append(f"| {method_label(m)} estimate | {_fmt(s['mean'], 2)} ± {_fmt(s['std'], 2)} | "
                     f"{_fmt(s['abs_error_mean'], 2)} | {paper_cell} | {_fmt(perr) if perr is not None else '–'} |")
    lines += ["", f"Reference: {ref_note}.",
              "The paper's target policy is a SAC policy (true value -15.7); ours is a swing-up controller, "
              "so compare absolute errors rather than raw values.", ""]
    return lines


def _per_seed_table(summary: dict, records: Optional[dict]) -> list[str]:
    """Each seed's estimates (with the selected iteration when ``records`` are given)."""
    seeds = summary["config"]["study"]["seeds"]
    ms = list(summary["methods"])
    lines = ["## Per seed", "",
             "| seed | " + " | ".join(f"{method_label(m)} (selected iteration)" for m in ms) + " |",
             "|---|" + "---|" * len(ms)]
    for i, seed in enumerate(seeds):
        cells = []
        for m in ms:
            est = summary["methods"][m]["estimates"][i]
            sel = records[m][i]["selected_iteration"] if records is not None else None
            cells.append(f"{_fmt(est, 2)}" + (f" ({sel})" if sel is not None else ""))
        lines.append(f"| {seed} | " + " | ".join(cells) + " |")
    return lines


def _stationarity_table(summary: dict) -> list[str]:
    """Per method the mean over seeds of the returned model's ||grad (L_hat + R)||, ||grad L_hat|| and L_hat
    (fresh weights, common to all methods of a seed), and the checkpoints it ran."""
    lines = ["", "## Stationarity of the returned models", "",
             "Under fresh weights (a ratio fitted from scratch on new simulated samples, the same keys for "
             "every method of a seed) and a fresh LSDG z-term: R is the fits' regulariser (log-variance "
             "bound penalty, weight decay). Lower gradient norms: closer to a stationary point of the "
             "weighted loss.", "",
             "| method | mean ‖∇(L̂+R)‖ | mean ‖∇L̂‖ | mean L̂ | checkpoints per seed |",
             "|---|---|---|---|---|"]
    if all(s.get("final_grad_norm_mean") is None for s in summary["methods"].values()):
        return lines[:3] + ["Not measured in this run (`--stationarity false`)."]
    for m, s in summary["methods"].items():
        unreg = _mean(s.get("final_grad_norms_unregularised", []))
        ckpts = ", ".join(str(len(h)) for h in s["histories"])
        lines.append(f"| {method_label(m)} | {_fmt(s.get('final_grad_norm_mean'), 3)} | {_fmt(unreg, 3)} | "
                     f"{_fmt(s.get('final_weighted_loss_mean'), 4)} | {ckpts} |")
    return lines


def _figures_and_run(summary: dict, compute_seconds: Optional[float]) -> list[str]:
    """The figure list and the run's facts (time, command, date, machine)."""
    return ["", "## Figures", "",
            "- `fig1a_states.png`: offline states vs real future states of the target policy (first seed).",
            "- `fig1b_weighted_loss.png`: weighted loss of the weighted methods from the ERM start, mean ± std over "
            "seeds (per checkpoint; Alg. 1's descent has one checkpoint per accepted step).",
            "- `fig1c_simulated_states.png`: simulated states under the ERM model and the selected weighted "
            "model over the offline states coloured by w (first seed).",
            "", "## Run", "",
            f"- wall time of this invocation: {summary['seconds']:.1f} s"
            + (f"; compute time recorded in the (seed, method) results: {compute_seconds:.1f} s"
               if compute_seconds is not None else ""),
            f"- command: `{summary['command']}`",
            f"- date: {summary['date']}",
            f"- machine: {summary['machine']['platform']}, {summary['machine']['cpu_count']} CPUs, "
            f"JAX {summary['machine']['jax']} ({summary['machine']['jax_backend']})",
            ""]


def format_report(summary: dict, records: Optional[dict] = None, *, reference_path: Optional[str] = None,
                  compute_seconds: Optional[float] = None) -> str:
    """Markdown report of a study summary, side by side with the paper (experiments.md [E1])."""
    ref, ref_note = load_paper_reference(reference_path)
    lines = (_estimate_table(summary, ref, ref_note) + _per_seed_table(summary, records)
             + _stationarity_table(summary) + _figures_and_run(summary, compute_seconds))
    return "\n".join(lines)

__all__ = ["METHOD_LABELS", "default_reference_path", "format_report", "load_paper_reference", "method_label"]
