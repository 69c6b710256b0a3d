"""Running the pendulum study end to end (:func:`run_pendulum_study`): the true return, every (seed,
method) cell in turn, the three Fig. 1 panels, ``summary.json`` and ``report.md`` (package docstring)."""

from __future__ import annotations

import dataclasses
import datetime
import shlex
import sys
import time
from pathlib import Path
from typing import Any, Optional

from tqdm.auto import tqdm

from wme import envs
from wme.bench import plots
from wme.bench.common import _clean, _write_json, machine_info
from wme.bench.pendulum.cells import _check_fingerprint, _seed_keys, _Study
from wme.bench.pendulum.config import PendulumStudyConfig
from wme.bench.pendulum.report import _method_summary, format_report, method_label


def _figure_method(methods: tuple[str, ...]) -> Optional[str]:
    """The weighted method of Fig. 1(c): the first of full, full_from_erm, full_authors, full_weighted_fit,
    simplified that was run, else None (ERM only)."""
    for m in ("full", "full_from_erm", "full_authors", "full_weighted_fit", "simplified"):
        if m in methods:
            return m
    return None


def _run_seed(study: _Study, seed: int, alg_method: Optional[str], records: dict, bar, with_figure: bool):
    """Every method of one seed (loaded when finished, else run; the weighted ones from the seed's ERM
    model), appended to ``records``; returns the seed's figure data when ``with_figure`` (else None)."""
    config = study.config
    data = envs.generate_offline_dataset(int(seed), num_episodes=config.num_offline_episodes)
    k_erm, k_weighted, k_fig = _seed_keys(seed)
    seed_models: dict[str, Any] = {}
    seed_records: dict[str, dict] = {}
    for m in config.run_methods:
        if study.done(seed, m):
            rec, model, status = study.load_record(seed, m), None, "loaded"
        else:
            if m == "erm":
                rec, model = study.run_stage(seed, m, data, k_erm, None)
            else:
                if seed_models.get("erm") is None:
                    seed_models["erm"] = study.load_model(seed, "erm")
                erm = seed_models["erm"]
                start = start_it = None
                if m == "full" and "simplified" in config.run_methods:
                    # Algorithm 1 starts where Algorithm 2 ends: the simplified cell's model (same keys)
                    if seed_models.get("simplified") is None:
                        seed_models["simplified"] = study.load_model(seed, "simplified")
                    start, start_it = seed_models["simplified"], int(seed_records["simplified"]["selected_iteration"])
                rec, model = study.run_stage(seed, m, data, k_weighted, erm, start, start_it)
            status = "ran"
        if model is not None:
            seed_models[m] = model
        seed_records[m] = rec
        records[m].append(rec)
        bar.update(1)
        bar.set_postfix(seed=seed, method=m, estimate=f"{rec['estimate']:.2f}" if rec["estimate"] is not None else "nan",
                        status=status)
    if with_figure:
        return study.plot_data(seed, alg_method, data, k_fig, seed_models, seed_records)
    return None


def _seed_in_worker(config: PendulumStudyConfig, out_dir: str, seed: int, alg_method: Optional[str],
                    with_figure: bool) -> int:
    """One seed's cells (and its figure data when ``with_figure``) in a worker process; the results go to
    ``out_dir/partial``, from where the main process loads them."""
    study = _Study(config, Path(out_dir))
    records: dict[str, list[dict]] = {m: [] for m in config.run_methods}
    _run_seed(study, seed, alg_method, records, tqdm(total=0, disable=True), with_figure)
    return int(seed)


def _run_seeds_in_pool(study: _Study, alg_method: Optional[str], workers: int, progress: bool) -> None:
    """The unfinished seeds in a pool of ``workers`` spawned processes, one task per seed (a process keeps
    its compiled functions from one seed to the next). Each small pendulum fit is bound by per-step
    dispatch on one core, so two processes on two cores run about twice as many seeds per minute."""
    import concurrent.futures as cf
    import multiprocessing as mp

    config = study.config
    methods = config.run_methods
    first = config.seeds[0]
    todo = [s for s in config.seeds if not all(study.done(s, m) for m in methods)
            or (s == first and not (study.part / f"plot_data_seed{s}.npz").exists())]
    if not todo:
        return
    bar = tqdm(total=len(todo) * len(methods), desc=f"pendulum study ({workers} workers)", disable=not progress)
    # spawn, not fork: a forked child of a process that has started JAX's thread pools can deadlock
    with cf.ProcessPoolExecutor(max_workers=int(workers), mp_context=mp.get_context("spawn")) as pool:
        futs = [pool.submit(_seed_in_worker, config, str(study.out), s, alg_method, s == first) for s in todo]
        for fut in cf.as_completed(futs):
            bar.update(len(methods))
            bar.set_postfix(seed=fut.result())
    bar.close()


def _run_cells(study: _Study, alg_method: Optional[str], progress: bool) -> tuple[dict, dict]:
    """(records {method: [record per seed]}, figure data of the first seed)."""
    config = study.config
    methods = config.run_methods
    records: dict[str, list[dict]] = {m: [] for m in methods}
    fig_data = None
    bar = tqdm(total=len(config.seeds) * len(methods), desc="pendulum study", disable=not progress)
    for si, seed in enumerate(config.seeds):
        out = _run_seed(study, seed, alg_method, records, bar, with_figure=si == 0)
        if si == 0:
            fig_data = out
    bar.close()
    return records, fig_data


def _draw_figures(out: Path, seed0: int, fig_data: dict, records: dict, alg_method: Optional[str]) -> None:
    """fig1a (first seed), fig1b (all seeds), fig1c (first seed) in ``out``."""
    weighted = [m for m in records if m != "erm"]
    plots.plot_offline_vs_real_states(fig_data["offline_states"], fig_data["real_states"], str(out / "fig1a_states.png"))
    # keyed by method name where wme.bench.plots knows it (its colours), else by the study's label
    plots.plot_weighted_loss_curves({(m if m in plots.METHOD_LABELS else method_label(m)):
                                     [r["history"] for r in records[m]] for m in weighted},
                                    str(out / "fig1b_weighted_loss.png"))
    panels = [(f"ERM model (seed {seed0})", fig_data["erm_sim"], fig_data["erm_w"])]
    if alg_method is not None:
        panels.append((f"{method_label(alg_method)}, selected iteration {int(fig_data['alg_selected'])} "
                       f"(seed {seed0})", fig_data["alg_sim"], fig_data["alg_w"]))
    plots.plot_simulated_states(fig_data["offline_states"], panels, str(out / "fig1c_simulated_states.png"))


def _summary(study: _Study, records: dict, true_mean: float, true_se: float, t_start: float, command: str) -> dict:
    """The JSON-safe summary (:func:`run_pendulum_study`'s Returns)."""
    config = study.config
    methods = config.run_methods
    summary = {
        "true_return": true_mean,
        "true_return_se": true_se,
        "methods": {m: _method_summary(records[m], true_mean) for m in methods},
        "config": {
            "study": dataclasses.asdict(config),
            "evaluation": {m: dataclasses.asdict(config.evaluation_config(m)) for m in methods},
            "model": dataclasses.asdict(study.model_config),
            "ratio": dataclasses.asdict(study.ratio_config),
        },
        "seconds": time.perf_counter() - t_start,
        "machine": machine_info(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": command,
    }
    return _clean(summary)


def run_pendulum_study(config: PendulumStudyConfig, out_dir: str, progress: bool = True, *,
                       command: Optional[str] = None, reference_path: Optional[str] = None,
                       workers: int = 1) -> dict:
    """Run the pendulum policy-evaluation study (experiments.md [E1]) into ``out_dir``.

    Args:
      config: :class:`PendulumStudyConfig` (see :func:`pendulum_preset`).
      out_dir: output folder (created); holds summary.json, report.md, fig1a_states.png,
        fig1b_weighted_loss.png, fig1c_simulated_states.png and partial/ (resume state).
      progress: show a tqdm bar over (seed, method).
      command: the command line to record (default: this process's argv).
      reference_path: the paper reference JSON (default :func:`default_reference_path`).
      workers: 1: the cells in turn in this process; more: the unfinished seeds in a pool of that many
        spawned processes (:func:`_run_seeds_in_pool`), then everything is loaded here. The results are
        the same either way (every cell's keys come from its seed).
    Returns:
      the summary dict written to ``summary.json``: true_return, true_return_se, methods
      (erm / simplified / full / full_authors / full_weighted_fit as run -> estimates (per seed), mean,
      std (ddof 1; 0 for one seed), abs_error_mean, abs_errors, diverged_fractions (per seed: fraction
      of the selected checkpoint's model episodes that diverged), final_grad_norms,
      final_grad_norms_unregularised, final_weighted_losses (per seed: the returned model's
      ||grad (L_hat + R)||, ||grad L_hat|| and L_hat under fresh weights common to the seed's methods),
      final_grad_norm_mean, final_weighted_loss_mean, histories (per seed the checkpoint dicts)), config,
      seconds (wall time of this call), machine, date, command. Non-finite numbers become null.
    """
    if not isinstance(config, PendulumStudyConfig):
        raise ValueError(f"config must be a PendulumStudyConfig (see pendulum_preset), got {type(config).__name__}")
    t_start = time.perf_counter()
    command = command if command is not None else shlex.join(sys.argv)
    out = Path(out_dir)
    study = _Study(config, out)
    study.part.mkdir(parents=True, exist_ok=True)
    _check_fingerprint(study.part, config)

    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    true_mean, true_se = study.true_return()
    alg_method = _figure_method(config.run_methods)
    if int(workers) > 1 and len(config.seeds) > 1:
        _run_seeds_in_pool(study, alg_method, int(workers), progress)
    records, fig_data = _run_cells(study, alg_method, progress)
    _draw_figures(out, config.seeds[0], fig_data, records, alg_method)
    summary = _summary(study, records, true_mean, true_se, t_start, command)
    compute_seconds = sum(float(r["seconds"]) for m in config.run_methods for r in records[m])
    with open(out / "report.md", "w") as f:
        f.write(format_report(summary, records, reference_path=reference_path, compute_seconds=compute_seconds))
    _write_json(out / "summary.json", summary)
    return summary


__all__ = ["run_pendulum_study"]
