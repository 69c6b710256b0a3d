"""The OPE benchmark's report: the Markdown tables of ``report.md`` and the estimate-vs-true scatter plot
of ``scatter.png``."""

from __future__ import annotations

import numpy as np


def _fmt(m: dict, digits: int = 2) -> str:
    if m["mean"] is None:
        return "n/a"
    return f"{m['mean']:.{digits}f} ± {m['std']:.{digits}f}"


def format_report(summary: dict) -> str:
    cfg = summary["config"]
    fqe = cfg.get("fqe") or {}
    lines = [
        "# Off-policy evaluation (DOPE-style): wme's model-based estimators and FQE", "",
        f"- command: `{summary['command']}`",
        f"- date: {summary['date']}; machine: {summary['machine']['platform']}, {summary['machine']['cpu_count']} CPUs, "
        f"JAX {summary['machine']['jax']} ({summary['machine']['jax_backend']})",
        f"- seeds {cfg['seeds']}, {cfg['num_policies']} target policies per dataset, gamma {cfg['gamma']}, "
        f"horizon {cfg['horizon']}, true returns from at least {cfg['true_episodes']} real episodes "
        f"(more where the standard error exceeded {cfg.get('true_se_fraction')} x the range; count per policy below), "
        f"model estimates from {cfg['model_episodes']} model episodes",
        f"- model: {cfg['members']} members ({cfg['elites']} elites) x {cfg['hidden']}; data subsample "
        f"{cfg['max_transitions']} rows per seed; Algorithm 2: {cfg['num_iterations']} iterations, "
        f"{cfg['refit_max_epochs']} epochs per re-fit",
        f"- FQE ({fqe.get('backend', 'd3rlpy')} backend): {fqe.get('n_steps')} gradient steps, batch {fqe.get('batch_size')}, lr "
        f"{fqe.get('learning_rate')}, target copy every {fqe.get('target_update_interval')} steps, Q network "
        f"{fqe.get('hidden_sizes')}, states {fqe.get('observation_scaler') or 'raw'}; on the same subsample as "
        f"the models" if "fqe" in cfg["methods"] else
        "- FQE not run",
        f"- target policies: {cfg.get('policy_set', 'behaviour')} set",
        f"- wall time: {summary['wall_time_s']:.0f} s", "",
        "Metrics are mean ± std over seeds. |err|/range divides by max - min of the true returns; median abs "
        "error: the median over the policies of one seed (robust to one estimate gone astray), then mean ± std; "
        "regret@1 is normalised the same way (0 = the best policy is ranked first). compute: wall seconds per "
        "seed for all target policies (ERM's and Algorithm 2's both include the one ERM model fit of the seed, "
        "which Algorithm 2 starts from; FQE's include its data conversion). "
        "diverged: fraction of "
        "the model episodes ended by the divergence rule (a state outside the data's per-dimension range "
        f"widened by {cfg.get('divergence_factor')} x that range; None: only non-finite / |s| > 1e10).", "",
    ]
    for name, d in summary["datasets"].items():
        se = d.get("true_se_over_range_max")
        lines += [f"## {name}", "",
                  f"true returns: max standard error / range = {se:.3f}" if se is not None else "", "",
                  "| policy | steps | true discounted return (episodes) | " + " | ".join(d["methods"]) + " |",
                  "|---|---|---|" + "---|" * len(d["methods"])]
        for j, p in enumerate(d["policies"]):
            cells = []
            for m, md in d["methods"].items():
                vals = [e[j] for e in md["estimates"]]
                cells.append(f"{np.mean(vals):.1f} ± {np.std(vals):.1f}")
            lines.append(f"| {p['name']} | {p['step']} | {p['true_return']:.1f} ({p.get('episodes')}) | "
                         + " | ".join(cells) + " |")
        lines += ["", "| method | abs error | abs error / range | median abs error | Spearman | regret@1 | compute s | "
                      "diverged |", "|---|---|---|---|---|---|---|---|"]
        for m, md in d["methods"].items():
            div = md.get("diverged_fraction", {"mean": None})
            secs = md.get("seconds", {"mean": None})
            med = md.get("median_abs_error", {"mean": None})
            lines.append(f"| {m} | {_fmt(md['abs_error'], 1)} | {_fmt(md['abs_error_normalized'])} | {_fmt(med, 1)} | "
                         f"{_fmt(md['spearman'])} | {_fmt(md['regret_at_1'])} | {_fmt(secs, 0)} | {_fmt(div, 3)} |")
        fq = d["methods"].get("fqe", {}).get("last_tenth_change")
        if fq and fq["mean"] is not None:
            lines += ["", f"FQE convergence: the estimate moved by {100 * fq['mean']:.1f} % on average (at most "
                          f"{100 * fq['max']:.1f} %) over the last tenth of its steps."]
        ob = d["methods"].get("fqe", {}).get("outside_value_bounds")
        if ob and ob["of"]:
            lines += ["", f"FQE estimates outside every policy's possible values ([min(0, min r), max(0, max r)] / "
                          f"(1 - gamma) of the data): {ob['count']} of {ob['of']}."]
        vs = d.get("versus_fqe")
        if vs:
            def ci(x):
                return "n/a" if x["ci"] is None else f"{x['mean']:+.2f} [{x['ci'][0]:+.2f}, {x['ci'][1]:+.2f}]"
            lines += ["", "Weighted methods vs FQE (paired over seeds, weighted - FQE, 95 % t-interval; the best one "
                          "is chosen on these seeds, which favours it):", "",
                      "| method | abs error difference | Spearman difference | lower error | higher Spearman |",
                      "|---|---|---|---|---|"]
            for m, v in vs["per_alpha"].items():
                star = " (best)" if m == vs["best_weighted"] else ""
                lines.append(f"| {m}{star} | {ci(v['abs_error'])} | {ci(v['spearman'])} | {v['lower_abs_error']} | "
                             f"{v['higher_spearman']} |")
        lines.append("")
    g = summary.get("goal_vs_fqe")
    if g:
        lines += [f"Goal (the best weighted method has lower error and higher Spearman than FQE on at least two "
                  f"datasets): met on {g['datasets_won']} of {g['datasets']} -> {'met' if g['met'] else 'not met'}.", ""]
    agg = summary.get("aggregate") or {}
    if agg and len(summary["datasets"]) > 1:
        def iqm(x):
            if x.get("iqm") is None:
                return "-"
            return f"{x['iqm']:.2f}" + ("" if x.get("ci") is None else f" [{x['ci'][0]:.2f}, {x['ci'][1]:.2f}]")
        lines += ["## Over the datasets", "",
                  "Interquartile mean over every (dataset, seed) run [stratified bootstrap 95 % interval: runs "
                  "resampled within each dataset] (Agarwal et al., NeurIPS 2021), beside the per-dataset means above.",
                  "", "| method | abs error / range | Spearman | runs |", "|---|---|---|---|"]
        for m, a in agg.items():
            lines.append(f"| {m} | {iqm(a['abs_error_normalized'])} | {iqm(a['spearman'])} | "
                         f"{a['abs_error_normalized']['n_runs']} |")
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
        span = max(float(tru.max() - tru.min()), 1e-6)
        # the window: the true range widened by one range on each side; estimates beyond it are drawn on
        # its edge as triangles (and counted in the title), so one diverged estimate cannot hide the rest
        lo, hi = float(tru.min()) - span, float(tru.max()) + span
        outside = 0
        for k, (m, md) in enumerate(d["methods"].items()):
            est = np.asarray(md["estimates"], np.float64).ravel()  # (seeds * K,)
            x = np.tile(tru, len(est) // len(tru))
            inside = (est >= lo) & (est <= hi)
            colour = f"C{k}"
            ax.scatter(x[inside], est[inside], label=m, alpha=0.7, s=22, color=colour)
            above, below = est > hi, est < lo
            ax.scatter(x[above], np.full(above.sum(), hi), marker="^", s=40, color=colour, alpha=0.9)
            ax.scatter(x[below], np.full(below.sum(), lo), marker="v", s=40, color=colour, alpha=0.9)
            outside += int(above.sum() + below.sum())
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="estimate = true")
        ax.set_ylim(lo - 0.03 * (hi - lo), hi + 0.03 * (hi - lo))
        ax.set_title(name if not outside else f"{name} ({outside} estimates beyond the window: triangles)",
                     fontsize=9 if outside else None)
        ax.set_xlabel("true discounted return")
        ax.set_ylabel("estimate")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = ["format_report", "plot_scatter"]
