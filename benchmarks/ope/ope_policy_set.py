"""Screens the behaviour runs and writes the OPE benchmark's shipped target-policy sets (their values are listed in docs/datasets.md).

Write the OPE benchmark's shipped target-policy sets (11 per task) from the behaviour runs.

    python benchmarks/ope/ope_policy_set.py --runs /work/cache/behaviour [--tasks hopper walker2d halfcheetah]
        [--early-tasks hopper walker2d] [--k 11] [--episodes 5] [--dest src/wme/datasets/policies] [--scratch DIR]

For each task, the behaviour run ``<runs>/<task>-d4rl-seed<S>-<steps>`` whose seed and length match the
shipped ``run.json`` (the run the shipped random / medium / expert policies came from) is screened, and for
the ``--early-tasks`` also an early run (``<runs>/<task>-early-seed2-15000``: the same SAC settings, seed 2,
15,000 steps, a checkpoint every 1,000; trained here if missing, about 2 minutes): the main runs' first
checkpoint after the random one already scores about half of the final value, so without the early run the
low half of the range would hold one policy. Every checkpoint's discounted return (gamma 0.99,
deterministic actions, ``--episodes`` real episodes) is cached in ``--scratch`` so an interrupted screening
resumes; then :func:`wme.bench.ope.targets.export_target_set`
copies the ``--k`` checkpoints spread over the screened values into ``<dest>/<task>/targets``.
The true values the benchmark reports are computed later, by ``wme bench ope``, from more episodes.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from wme.bench.ope.targets import export_target_set, screen_checkpoints
from wme.datasets.behaviour import shipped_run


EARLY = {"seed": 2, "total_steps": 15_000, "eval_every": 1_000}


def early_run(task: str, runs: Path) -> Path:
    """The early behaviour run of ``task`` under ``runs`` (trained, or resumed, if unfinished)."""
    import dataclasses

    from wme.agents.sac import train_online
    from wme.datasets.behaviour import behaviour_config

    out = runs / f"{task}-early-seed{EARLY['seed']}-{EARLY['total_steps']}"
    if not (out / "summary.json").is_file():
        cfg = dataclasses.replace(behaviour_config(task, "d4rl", seed=EARLY["seed"], total_steps=EARLY["total_steps"]),
                                  eval_every=EARLY["eval_every"])
        train_online(cfg, str(out), progress=True)
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", required=True, help="folder holding the behaviour runs (e.g. the cache's behaviour/)")
    p.add_argument("--tasks", nargs="+", default=["hopper", "walker2d", "halfcheetah"])
    p.add_argument("--early-tasks", nargs="*", default=["hopper", "walker2d"])
    p.add_argument("--k", type=int, default=11)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--dest", default=str(Path(__file__).resolve().parents[2] / "src" / "wme" / "datasets" / "policies"))
    p.add_argument("--scratch", default="/tmp/wme-ope-policy-set")
    a = p.parse_args(argv)
    command = "python benchmarks/ope/ope_policy_set.py " + " ".join(shlex.quote(x) for x in (argv or sys.argv[1:]))
    scratch = Path(a.scratch)
    scratch.mkdir(parents=True, exist_ok=True)
    for task in a.tasks:
        cfg = shipped_run(task)["config"]
        run_dir = Path(a.runs) / f"{task}-d4rl-seed{cfg['seed']}-{cfg['total_steps']}"
        if not (run_dir / "checkpoints.json").is_file():
            raise FileNotFoundError(f"{run_dir}: not a finished behaviour run (no checkpoints.json)")
        runs = [run_dir] + ([early_run(task, Path(a.runs))] if task in a.early_tasks else [])
        screened = screen_checkpoints(runs, task, episodes=a.episodes, gamma=a.gamma,
                                      cache=scratch / f"{task}_screen_e{a.episodes}_g{a.gamma:g}.json")
        dest = export_target_set(a.runs, task, screened, a.k, a.dest, command=command,
                                 screen_settings={"episodes": a.episodes, "gamma": a.gamma, "seed": 777,
                                                  "deterministic": True, "horizon": 1000})
        print(f"{task}: {a.k} targets from {len(screened)} checkpoints -> {dest}")


if __name__ == "__main__":
    main()
