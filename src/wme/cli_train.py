"""``wme train`` (Algorithm 3 on one dataset) and ``wme bench d4rl`` (the Table 1 grid).

Only argument parsing: the work is done by :func:`wme.algorithms.optimization.optimize` and
:func:`wme.bench.d4rl.run_d4rl_grid`. Wire into ``wme.cli.build_parser``::

    from wme.cli_train import add_bench_d4rl_parser, add_train_parser
    add_train_parser(sub)          # sub = the top-level subparsers
    add_bench_d4rl_parser(bsub)    # bsub = the subparsers of ``wme bench``

Every flat field of :class:`OptimizationConfig` is an option ``--FIELD`` (``--alpha`` and
``--bprime`` are the explicit ones below); the nested configs are ``--model.FIELD``,
``--ratio.FIELD``, ``--error.FIELD`` and ``--sac.FIELD``. A field given on the command line
overrides the chosen preset; the defaults shown by ``--help`` are the paper preset's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import typing

from wme.cli_config import _parse_bool, add_dataclass_arguments, dataclass_from_args, field_docs

_NESTED = {"model": "model", "ratio": "ratio", "error_model": "error", "sac": "sac"}
"""OptimizationConfig's nested config fields and their option prefixes."""

_EXPLICIT = ("alpha", "bprime")
"""OptimizationConfig fields with their own explicit option."""




def _converter(tp):
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is typing.Union or (origin is not None and type(None) in args):
        inner = [a for a in args if a is not type(None)][0]
        conv = _converter(inner)
        return lambda s: None if s.lower() == "none" else conv(s)
    if tp is bool:
        return _parse_bool
    if tp in (int, float, str):
        return tp
    raise TypeError(f"no command-line converter for {tp!r}")


def _add_flat_fields(parser: argparse.ArgumentParser, cls, defaults, skip=()) -> None:
    """``--FIELD`` for every non-dataclass field of ``cls`` (help from the field docstrings)."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    group = parser.add_argument_group(f"{cls.__name__} (override the preset)")
    for f in dataclasses.fields(cls):
        if f.name in skip or f.name in _NESTED:
            continue
        default = getattr(defaults, f.name)
        group.add_argument(f"--{f.name}", dest=f.name, type=_converter(hints[f.name]), default=argparse.SUPPRESS,
                           help=f"{docs.get(f.name, '')} (paper preset: {default!r})")


def _add_config_options(parser: argparse.ArgumentParser) -> None:
    from wme.algorithms.optimization import OptimizationConfig, optimization_preset
    from wme.models import EnsembleConfig
    from wme.models.error_model import ErrorModelConfig
    from wme.ratio import RatioConfig
    from wme.agents.sac import SACConfig

    paper = optimization_preset("paper")
    _add_flat_fields(parser, OptimizationConfig, paper, skip=_EXPLICIT)
    for field, prefix, cls in (("model", "model", EnsembleConfig), ("ratio", "ratio", RatioConfig),
                               ("error_model", "error", ErrorModelConfig), ("sac", "sac", SACConfig)):
        add_dataclass_arguments(parser, cls, prefix, defaults=getattr(paper, field))


def config_from_args(args: argparse.Namespace, preset: str, **fixed):
    """The OptimizationConfig of ``preset`` with the command-line overrides and ``fixed`` fields."""
    from wme.algorithms.optimization import OptimizationConfig, optimization_preset

    base = optimization_preset(preset)
    nested = {}
    for field, prefix in _NESTED.items():
        sub = getattr(base, field)
        nested[field] = dataclass_from_args(args, type(sub), prefix, base=sub)
    flat = {f.name: getattr(args, f.name) for f in dataclasses.fields(OptimizationConfig)
            if f.name not in _NESTED and f.name not in _EXPLICIT and hasattr(args, f.name)}
    flat.update({k: v for k, v in fixed.items() if v is not None})
    return dataclasses.replace(base, **nested, **flat)


# ----------------------------------------------------------------------------------------------
# wme train
# ----------------------------------------------------------------------------------------------


def _default_out(dataset: str, alpha: float, seed: int, preset: str) -> str:
    name = os.path.basename(dataset.rstrip("/")).rsplit(".", 1)[0] or "dataset"
    return os.path.join("runs", f"train-{name}-alpha{alpha:g}-seed{seed}-{preset}")


def _cmd_train(args) -> int:
    from wme.algorithms.optimization import optimize

    cfg = config_from_args(args, args.preset, alpha=args.alpha, bprime=args.bprime)
    out = args.out or _default_out(args.dataset, args.alpha, args.seed, args.preset)
    res = optimize(args.seed, args.dataset, args.task, cfg, out_dir=out, progress=not args.no_progress)
    s = res.summary
    print(json.dumps({k: s[k] for k in ("dataset", "task", "alpha", "seed", "normalized_score", "return_mean",
                                         "return_std", "b_hat", "h_min")}, indent=2))
    print(f"run directory: {out} (summary.json, metrics.jsonl, fig2.png, policy/)")
    return 0


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``wme train --dataset NAME_OR_PATH --alpha A [--bprime B] [--preset P] [--seed S] [--out DIR]``."""
    from wme.algorithms.optimization import PRESETS

    p = subparsers.add_parser(
        "train", help="policy optimisation by weighted model estimation (Algorithm 3, EM) on an offline dataset",
        description="Algorithm 3 of Hishinuma & Senda (2021): ERM model + M-step, then E-step (weighted re-fit "
                    "with w^alpha) + M-step, SAC in the penalised model MDP. Re-running with the same --out resumes.")
    p.add_argument("--dataset", required=True, help="dataset name in the cache (e.g. hopper-medium) or a file path")
    p.add_argument("--alpha", type=float, required=True, help="weight power alpha (0 = ERM / MOPO-like; paper: 0.2)")
    p.add_argument("--bprime", type=float, default=None, help="penalty scale B' (default: the preset's, 0.01)")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS), help="smoke (seconds), cpu, paper")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the run")
    p.add_argument("--task", default=None, help="hopper / walker2d / halfcheetah (default: from the dataset)")
    p.add_argument("--out", default=None, help="run directory (default runs/train-DATASET-alphaA-seedS-PRESET)")
    p.add_argument("--no-progress", action="store_true")
    _add_config_options(p)
    p.set_defaults(func=_cmd_train)
    return p


# ----------------------------------------------------------------------------------------------
# wme bench d4rl
# ----------------------------------------------------------------------------------------------


def _cmd_bench_d4rl(args) -> int:
    from wme.algorithms.optimization import OptimizationConfig
    from wme.bench.d4rl import DEFAULT_DATASETS, report_markdown, run_d4rl_grid

    full = config_from_args(args, args.preset)
    base = config_from_args(argparse.Namespace(), args.preset)
    overrides = {f.name: getattr(full, f.name) for f in dataclasses.fields(OptimizationConfig)
                 if f.name != "alpha" and getattr(full, f.name) != getattr(base, f.name)}
    out = args.out or os.path.join("runs", f"d4rl-{args.preset}")
    report = run_d4rl_grid(tuple(args.datasets or DEFAULT_DATASETS), tuple(args.alphas), args.seeds, args.preset, out,
                           backend=args.backend, ray_address=args.ray_address, overrides=overrides,
                           progress=not args.no_progress, workers=args.workers)
    sys.stdout.write(report_markdown(report))
    print(f"wrote {os.path.join(out, 'report.md')} and report.json")
    failed = any(o["failed"] for r in report["rows"].values() for o in r["ours"].values())
    return 1 if failed else 0


def add_bench_d4rl_parser(bench_subparsers) -> argparse.ArgumentParser:
    """Add ``wme bench d4rl [--datasets ...] [--alphas 0 0.2] [--seeds N] [--preset P] [--backend local|ray]
    [--ray-address ADDR] [--out DIR]`` (paper Table 1 / Fig. 2)."""
    from wme.algorithms.optimization import PRESETS

    p = bench_subparsers.add_parser(
        "d4rl", help="D4RL-style policy optimisation grid (paper Table 1): datasets x alphas x seeds",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Runs `wme train` for every cell (resumable) and writes report.md / report.json with our "
                    "scores beside the paper's. Build the datasets first: `wme data build hopper-medium`.")
    p.add_argument("--datasets", nargs="*", default=None, help="dataset names or paths (default: the 12 of Table 1)")
    p.add_argument("--alphas", type=float, nargs="+", default=[0.0, 0.2], help="weight powers alpha")
    p.add_argument("--seeds", type=int, default=5, help="number of seeds (1..N, as the authors' seeds 1-5)")
    p.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
    p.add_argument("--backend", default="local", choices=["local", "ray"])
    p.add_argument("--ray-address", default=None,
                   help="Ray cluster address (default: $RAY_ADDRESS or a local instance)")
    p.add_argument("--workers", type=int, default=1,
                   help="local backend: cells run at once in spawned processes (1 = in turn, in this process)")
    p.add_argument("--out", default=None, help="output directory (default runs/d4rl-PRESET); re-running resumes")
    p.add_argument("--no-progress", action="store_true")
    _add_config_options(p)
    p.set_defaults(func=_cmd_bench_d4rl)
    return p


__all__ = ["add_bench_d4rl_parser", "add_train_parser", "config_from_args"]
