"""``wme train --select last|ope``: which of a finished run's policies is *the* run's policy.

``last`` (the default): the final M-step's last actor, as Algorithm 3 ends. ``ope``: the snapshot
(:mod:`wme.algorithms.optimization.snapshots`) with the highest weighted-model estimate
(:func:`wme.selection.select_policy`, method "simplified", alpha 0.2, the OPE ``cpu`` settings, or ``smoke``
for the smoke preset), computed from the run's dataset only. The chosen actor is evaluated in the real task
(``final_eval_episodes``, the final evaluation's seed) and published as ``policy/``; summary.json gets
``selection`` (the rule, the chosen and the last snapshot with both real scores, the estimates) and its
``normalized_score`` / ``return_mean`` / ``return_std`` become the chosen policy's (the last policy's stay under
``selection.last``). The selection's cache is ``run/selection/``, so re-running resumes and switching back
to ``last`` restores the final M-step's policy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

SELECT_RULES = ("last", "ope")
OPE_ALPHA = 0.2


def _ope_preset(train_preset: str) -> str:
    return "smoke" if train_preset == "smoke" else "cpu"


def select_run_policy(result, rule: str = "last", *, data=None, train_preset: str = "cpu", progress: bool = False):
    """Apply ``rule`` to the finished run of ``result`` (an :class:`~wme.algorithms.optimization.OptimizationResult`
    with ``out_dir``); returns ``result`` with the chosen policy and the updated summary (module docstring).
    ValueError for an unknown rule, a run without a directory, or ``ope`` on a run without snapshots."""
    from wme.agents.sac import load_policy, save_policy
    from wme.algorithms.optimization.returns import real_returns
    from wme.algorithms.optimization.snapshots import list_snapshots
    from wme.algorithms.optimization.tasks import normalized_score
    from wme.checked_io import read_json_file
    from wme.jsonio import write_json_atomic
    from wme.rundir import publish_dir
    from wme.selection.select import select_policy

    if rule not in SELECT_RULES:
        raise ValueError(f"unknown --select {rule!r}; choose one of {', '.join(SELECT_RULES)}")
    if result.out_dir is None:
        if rule == "last":
            return result
        raise ValueError("--select ope needs the run directory (out): the snapshots are kept there")
    root = Path(result.out_dir)
    cfg = read_json_file(root / "config.json", "the run's configuration")
    summary = dict(result.summary)
    last_scores = summary.get("selection", {}).get("last") or {
        "normalized_score": summary["normalized_score"], "return_mean": summary["return_mean"],
        "return_std": summary["return_std"]}
    snaps = list_snapshots(root)
    n_iter = int(cfg["config"]["num_iterations"])
    last_name = snaps[-1]["name"] if snaps else None
    sel_rec = {"rule": rule, "last": {"snapshot": last_name, **last_scores}}
    final_dir = root / f"iter{n_iter - 1}" / "mstep" / "policy"
    if rule == "last":
        chosen_dir, chosen_scores = final_dir, last_scores
        sel_rec["chosen"] = {"snapshot": last_name, **last_scores}
    else:
        if not snaps:
            raise ValueError(f"{root} has no policy snapshots ({root / 'snapshots'}): it was written before wme kept "
                             "them; --select ope needs a run trained with this version")
        sel = select_policy(data if data is not None else summary["dataset"], [s["path"] for s in snaps],
                            "simplified", alpha=OPE_ALPHA, preset=_ope_preset(train_preset), seed=int(summary["seed"] or 0),
                            out=root / "selection", task=summary["task"], progress=progress)
        chosen = next(s for s in snaps if Path(s["path"]).name == Path(sel.ranking[0]["source"]).name)
        chosen_dir = Path(chosen["path"])
        ev_path = root / "selection" / f"real_eval_{chosen['name']}.json"
        if ev_path.is_file():
            ev = read_json_file(ev_path, "the chosen snapshot's real evaluation")
        else:
            _, spec, params, _ = load_policy(str(chosen_dir), deterministic=True)
            r = real_returns(summary["task"], params, spec, _config_like(cfg["config"]), int(summary["final_eval_episodes"]),
                             20_000 + int(summary["seed"] or 0))
            ev = {"mean": float(r["mean"]), "std": float(r["std"])}
            write_json_atomic(ev_path, ev)
        chosen_scores = {"normalized_score": normalized_score(summary["task"], ev["mean"]),
                         "return_mean": ev["mean"], "return_std": ev["std"]}
        sel_rec.update(chosen={"snapshot": chosen["name"], **chosen_scores}, method="simplified", alpha=OPE_ALPHA,
                       preset=sel.preset, model_fit_seconds=sel.model_fit_seconds, select_seconds=sel.seconds,
                       estimates=[{k: r[k] for k in ("name", "rank", "estimate", "standard_error", "ess")}
                                  for r in sel.ranking])
    _, spec, params, info = load_policy(str(chosen_dir), deterministic=True)
    publish_dir(root / "policy", lambda tmp: save_policy(str(tmp), spec, params, {**info, "selection": rule}))
    summary.update(chosen_scores, selection=sel_rec)
    write_json_atomic(root / "summary.json", summary)
    result.summary, result.actor_params = summary, params
    return result


def _config_like(d: dict):
    """A stand-in with the fields :func:`real_returns` reads (deterministic_eval, gamma, eval_max_episode_steps)."""
    from types import SimpleNamespace

    return SimpleNamespace(deterministic_eval=d.get("deterministic_eval", True), gamma=d["gamma"],
                           eval_max_episode_steps=d["eval_max_episode_steps"])


__all__ = ["OPE_ALPHA", "SELECT_RULES", "select_run_policy"]
