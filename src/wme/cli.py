"""The ``wme`` command: data (info, build, behaviour, list) | model | evaluate | train | bench | demo.

The CLI only parses arguments and calls library functions that users can call from Python too.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from wme import __version__
from wme.cli_config import add_dataclass_arguments, dataclass_from_args


def _cmd_data_info(args) -> int:
    from wme.data.summary import inspect_path_status

    text, ok = inspect_path_status(args.path)
    print(text, file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 2


def _cmd_data_build(args) -> int:
    from wme.data.names import build_command
    from wme.datasets import build_dataset

    source = "train" if args.retrain else "shipped"
    command = build_command(args.name, args.size, args.seed, retrain=args.retrain, out=args.out, fmt=args.format)
    path, card = build_dataset(
        args.name, size=args.size, seed=args.seed, source=source, behaviour_steps=args.behaviour_steps,
        behaviour_seed=args.behaviour_seed, behaviour_preset=args.behaviour_preset,
        train_missing=not args.no_train, progress=not args.no_progress, force=args.force,
        out_dir=args.out, fmt=args.format, command=command,
    )
    print(json.dumps({k: v for k, v in card.items() if k != "behaviour"}, indent=2))
    print(f"wrote {path}")
    return 0


def _cmd_data_behaviour(args) -> int:
    from wme.agents.sac import train_online
    from wme.data import cache
    from wme.datasets.behaviour import behaviour_config
    from wme.eval.scores import task_of

    task = task_of(args.task)
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps must be a positive number of environment steps, got {args.steps}")
    cfg = behaviour_config(task, args.preset, seed=args.seed, total_steps=args.steps)
    out = args.out or str(cache.behaviour_dir(task, cfg.seed, cfg.total_steps, tag=args.preset))
    summary = train_online(cfg, out, progress=not args.no_progress)
    print(json.dumps({k: v for k, v in summary.items() if k != "checkpoints"}, indent=2))
    print(f"run directory: {out}")
    return 0


def _cmd_data_list(args) -> int:
    from wme.checked_io import read_json_file
    from wme.data import cache

    root = cache.data_dir()
    cards = sorted(root.glob("*.card.json")) if root.is_dir() else []
    print(f"dataset cache: {root}")
    if not cards:
        print("(no built datasets; build one with `wme data build hopper-medium --size 200000`)")
    for c in cards:
        card = read_json_file(c, "dataset card")
        d4rl = card.get("d4rl_normalized_score")
        print(f"{card['name']:<26} {card['size']:>8} rows {card['episodes']:>5} episodes  "
              f"return {card['return_mean']:9.1f}  normalized {card['normalized_score_mean']:6.1f}"
              + ("" if d4rl is None else f"  (D4RL's data ~{d4rl:g})"))
    return 0


def _cmd_model_fit(args) -> int:
    import jax

    from wme import data as wdata
    from wme import models

    ds = wdata.load(args.data, drop_invalid=args.drop_invalid)
    base = models.model_preset(args.preset)
    cfg = dataclass_from_args(args, models.EnsembleConfig, "model", base=base)
    train, holdout = ds.split_by_episodes(holdout_fraction=args.test_fraction, seed=args.seed)
    model, hist = models.fit(jax.random.PRNGKey(args.seed), train, cfg, progress=True)
    test_nll = models.evaluate_nll(model, holdout)
    result = {
        "data": args.data,
        "train_rows": train.size,
        "test_rows": holdout.size,
        "test_episodes": holdout.num_episodes,
        "test_nll_per_member": test_nll.tolist(),
        "fit": hist.to_dict(),
    }
    print(json.dumps(result, indent=2))
    if args.out:
        models.save_model(model, args.out)
        with open(os.path.join(args.out, "fit.json"), "w") as f:
            json.dump(result, f, indent=2)
        print(f"saved model to {args.out}")
    return 0


def _cmd_evaluate_pendulum(args) -> int:
    """The paper's pendulum policy-evaluation study (experiments.md [E1], Fig. 1)."""
    from wme.bench.pendulum import pendulum_preset, run_pendulum_study

    cfg = pendulum_preset(args.preset)
    if args.seeds:
        cfg = dataclasses.replace(cfg, seeds=tuple(args.seeds))
    if args.methods:
        cfg = dataclasses.replace(cfg, methods=tuple(args.methods))
    out = args.out or os.path.join("runs", f"pendulum-{args.preset}")
    command = "wme " + " ".join(sys.argv[1:]) if argv_is_cli() else f"wme evaluate pendulum --preset {args.preset}"
    summary = run_pendulum_study(cfg, out, progress=not args.no_progress, command=command)
    print(f"true return {summary['true_return']:.2f}")
    for name, m in summary["methods"].items():
        print(f"{name:>10}: estimate {m['mean']:8.2f} +- {m['std']:.2f}   |error| {m['abs_error_mean']:.2f}")
    print(f"wrote {os.path.join(out, 'summary.json')}, report.md and figures")
    return 0


def _cmd_bench_ope(args) -> int:
    from wme.bench.ope import ope_preset, run_ope_benchmark

    over = {}
    if args.datasets:
        over["datasets"] = tuple(args.datasets)
    if args.policies is not None:
        over["num_policies"] = args.policies
    if args.methods:
        over["methods"] = tuple(args.methods)
    if args.alphas:
        over["alphas"] = tuple(args.alphas)
    if args.seeds is not None:
        if args.seeds < 1:
            raise ValueError(f"--seeds must be >= 1 (the number of seeds 0..N-1), got {args.seeds}")
        over["seeds"] = tuple(range(args.seeds))
    if args.divergence_factor is not None:  # "none": only non-finite states or |s| > 1e10 diverge
        f = args.divergence_factor.strip().lower()
        try:
            over["divergence_factor"] = None if f == "none" else float(f)
        except ValueError:
            raise ValueError(f"--divergence-factor must be a number >= 0 or 'none', "
                             f"got {args.divergence_factor!r}") from None
    cfg = ope_preset(args.preset, **over)
    out = args.out or os.path.join("runs", f"ope-{args.preset}")
    command = "wme " + " ".join(sys.argv[1:]) if argv_is_cli() else f"wme bench ope --preset {args.preset}"
    summary = run_ope_benchmark(cfg, out, progress=not args.no_progress, backend=args.backend,
                                ray_address=args.ray_address, command=command)
    for name, d in summary["datasets"].items():
        for m, md in d["methods"].items():
            print(f"{name:<24} {m:<22} |err| {md['abs_error']['mean']:8.1f}  spearman "
                  f"{md['spearman']['mean'] if md['spearman']['mean'] is not None else float('nan'):6.2f}  "
                  f"regret@1 {md['regret_at_1']['mean'] if md['regret_at_1']['mean'] is not None else float('nan'):5.2f}")
    print(f"wrote {os.path.join(out, 'summary.json')}, report.md and scatter.png")
    return 0


def argv_is_cli() -> bool:
    return os.path.basename(sys.argv[0]) in ("wme", "cli.py", "__main__.py")


def _cmd_demo(args) -> int:
    """Embedded default job: fit the paper's pendulum model on a generated offline dataset."""
    import jax
    import numpy as np

    from wme import models
    from wme.envs import generate_offline_dataset

    if args.max_epochs < 1:
        raise ValueError(f"--max-epochs must be >= 1, got {args.max_epochs}")
    t0 = time.perf_counter()
    ds = generate_offline_dataset(seed=args.seed, num_episodes=10)
    train, test = ds.split_by_episodes(holdout_fraction=0.2, seed=args.seed)
    cfg = models.pendulum_model_config(max_epochs=args.max_epochs)
    untrained, _ = models.fit(jax.random.PRNGKey(args.seed), train, cfg, max_epochs=0)
    model, hist = models.fit(jax.random.PRNGKey(args.seed), train, cfg, progress=True)
    before = float(models.evaluate_nll(untrained, test)[0])
    after = float(models.evaluate_nll(model, test)[0])
    print(f"pendulum offline data: {ds.size} transitions, {ds.num_episodes} episodes (random torque)")
    print(f"model: 1 hidden layer x 8 tanh, {hist.epochs} epochs (early stop: {hist.stopped_early})")
    print(f"held-out NLL (unseen episodes): untrained {before:.3f} -> fitted {after:.3f} nats/transition")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0 if np.isfinite(after) else 1


def build_parser() -> argparse.ArgumentParser:
    from wme import models

    p = argparse.ArgumentParser(prog="wme", description="Weighted model estimation for offline model-based RL.")
    p.add_argument("--version", action="version", version=f"wme {__version__}")
    p.add_argument("--debug", action="store_true", help="show the full traceback of an error")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    from wme.cli_train import add_bench_d4rl_parser, add_train_parser

    d = sub.add_parser("data", help="inspect datasets")
    dsub = d.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    info = dsub.add_parser("info", help="size, episodes, return statistics and validation problems of a dataset")
    info.add_argument("path", help="D4RL HDF5 file, Minari dataset directory, or wme .npz")
    info.set_defaults(func=_cmd_data_info)
    from wme.data.names import KINDS, TASKS
    from wme.datasets import DEFAULT_SIZE, FORMATS
    from wme.datasets.behaviour import BEHAVIOUR_PRESETS

    build = dsub.add_parser(
        "build", help="build a D4RL-protocol dataset (<task>-<kind>) from the shipped behaviour policies",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description=f"tasks: {', '.join(TASKS)}; kinds: {', '.join(KINDS)}. Rolls out the behaviour policy shipped "
                    "with wme (no training; medium-replay re-runs the shipped run's seeded training to the medium "
                    "step for its replay buffer). --retrain trains (resumably) a behaviour run in the cache "
                    "instead. See wme.datasets.build for the rules.")
    build.add_argument("name", help="e.g. hopper-medium, walker2d-medium-expert")
    build.add_argument("--size", type=int, default=DEFAULT_SIZE, help="transitions per rollout dataset")
    build.add_argument("--seed", type=int, default=0, help="rollout seed")
    build.add_argument("--out", default=None, help="directory for the file and its card (default: the cache, $WME_DATA_DIR)")
    build.add_argument("--format", default="hdf5", choices=list(FORMATS),
                       help="hdf5 (D4RL layout) or minari (a Minari dataset wme/<name>-v0, under --out if given)")
    build.add_argument("--retrain", action="store_true", help="use a behaviour run trained here instead of the shipped policies")
    build.add_argument("--behaviour-preset", default="d4rl", choices=list(BEHAVIOUR_PRESETS), help="with --retrain")
    build.add_argument("--behaviour-steps", type=int, default=None, help="with --retrain: SAC steps (default: the preset's)")
    build.add_argument("--behaviour-seed", type=int, default=None, help="with --retrain (default: the preset's seed)")
    build.add_argument("--no-train", action="store_true", help="fail instead of training anything")
    build.add_argument("--force", action="store_true", help="rebuild even if built with the same settings")
    build.add_argument("--no-progress", action="store_true")
    build.set_defaults(func=_cmd_data_build)
    beh = dsub.add_parser("behaviour", help="train (or resume) a SAC behaviour run in a MuJoCo task",
                          formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    beh.add_argument("task", choices=list(TASKS))
    beh.add_argument("--steps", type=int, default=None, help="environment steps (default: the preset's)")
    beh.add_argument("--seed", type=int, default=None, help="default: the d4rl preset's seed for the task, else 0")
    beh.add_argument("--preset", default="d4rl", choices=list(BEHAVIOUR_PRESETS),
                     help="d4rl: the per-task settings of the shipped policies")
    beh.add_argument("--out", default=None, help="run directory (default: the cache's behaviour/ folder)")
    beh.add_argument("--no-progress", action="store_true")
    beh.set_defaults(func=_cmd_data_behaviour)
    lst = dsub.add_parser("list", help="datasets built in the cache, with their cards")
    lst.set_defaults(func=_cmd_data_list)

    m = sub.add_parser("model", help="fit dynamics models")
    msub = m.add_subparsers(dest="model_command", metavar="SUBCOMMAND")
    mf = msub.add_parser("fit", help="fit the ensemble by maximum likelihood and report held-out NLL",
                         formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    mf.add_argument("data", help="dataset path or name")
    mf.add_argument("--preset", default="paper", choices=["pendulum", "mopo", "paper"], help="model preset")
    mf.add_argument("--seed", type=int, default=0)
    mf.add_argument("--test-fraction", type=float, default=0.1, help="fraction of episodes held out for the test NLL")
    mf.add_argument("--drop-invalid", action="store_true", help="drop rows with NaN/inf instead of failing")
    mf.add_argument("--out", default=None, help="directory to save the model")
    add_dataclass_arguments(mf, models.EnsembleConfig, "model")
    mf.set_defaults(func=_cmd_model_fit)

    ev = sub.add_parser("evaluate", help="policy-evaluation studies")
    esub = ev.add_subparsers(dest="evaluate_command", metavar="TASK")
    ep = esub.add_parser("pendulum", help="ERM vs Algorithm 2 vs Algorithm 1 on the paper's pendulum (Fig. 1)",
                         formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ep.add_argument("--preset", default="quick", choices=["smoke", "quick", "paper"])
    ep.add_argument("--seeds", type=int, nargs="*", default=None, help="override the preset's seeds")
    ep.add_argument("--methods", nargs="*", default=None, choices=["erm", "simplified", "full"])
    ep.add_argument("--out", default=None, help="output directory (default runs/pendulum-PRESET); re-running resumes")
    ep.add_argument("--no-progress", action="store_true")
    ep.set_defaults(func=_cmd_evaluate_pendulum)
    add_train_parser(sub)

    bench = sub.add_parser("bench", help="benchmark grids (off-policy evaluation, D4RL policy optimisation)")
    bsub = bench.add_subparsers(dest="bench_command", metavar="BENCHMARK")
    ope = bsub.add_parser("ope", help="DOPE-style OPE benchmark: ERM vs weighted model estimates of SAC checkpoints",
                          formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ope.add_argument("--preset", default="cpu", choices=["smoke", "cpu", "paper"])
    ope.add_argument("--datasets", nargs="*", default=None, help="dataset names (default: the preset's)")
    ope.add_argument("--policies", type=int, default=None, help="target policies per dataset")
    ope.add_argument("--methods", nargs="*", default=None, choices=["erm", "simplified"])
    ope.add_argument("--alphas", type=float, nargs="*", default=None, help="alphas of the simplified method")
    ope.add_argument("--seeds", type=int, default=None, help="number of seeds (0..N-1)")
    ope.add_argument("--divergence-factor", default=None, metavar="F|none",
                     help="end a model episode (no further reward) once a state leaves the data's per-dimension "
                          "range [min_j, max_j] widened by F x (max_j - min_j) on each side; 'none': only non-finite "
                          "states or |s| > 1e10; not given (%(default)s): the preset's F = 1.0")
    ope.add_argument("--backend", default="local", choices=["local", "ray"])
    ope.add_argument("--ray-address", default=None, help="Ray cluster address (default: $RAY_ADDRESS or a local instance)")
    ope.add_argument("--out", default=None, help="output directory (default runs/ope-PRESET); re-running resumes")
    ope.add_argument("--no-progress", action="store_true")
    ope.set_defaults(func=_cmd_bench_ope)
    add_bench_d4rl_parser(bsub)

    demo = sub.add_parser("demo", help="run the embedded default job (no downloads)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--max-epochs", type=int, default=5000)
    demo.set_defaults(func=_cmd_demo)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        # a group without its subcommand: show that group's help
        parser.parse_args((argv or sys.argv[1:]) + ["--help"])
        return 2
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        print("wme: interrupted (long runs resume where they stopped when re-run)", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line for the user; --debug shows the traceback
        if args.debug:
            raise
        kind = "" if isinstance(e, (ValueError, FileNotFoundError)) else f"{type(e).__name__}: "
        print(f"wme: error: {kind}{e} (run with --debug for the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
