"""Builds the 15 D4RL-protocol datasets and tabulates their size and data score (shown in docs/datasets.md and docs/results.md).

Build the 15 D4RL-protocol datasets from the shipped behaviour policies and tabulate them.

    python benchmarks/datasets/dataset_table.py --size 200000 --out /work/cache/d4rl-200k \
        --cards benchmarks/datasets/results/dataset_cards --md benchmarks/datasets/results/datasets.md

Each dataset is built by ``wme.datasets.build_dataset`` (re-running resumes: finished files
with the same settings are kept), its card is copied to ``--cards``, and a markdown table
(rows, episodes, return, normalised score beside D4RL's own data score, the behaviour
checkpoint, whether the medium rule was met, build time) plus a table of the shipped
behaviour runs (settings, training time, medium step) is written to ``--md``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import shutil
import sys
from pathlib import Path

from wme.data.names import KINDS, TASKS


def _ckpt(c) -> str:
    cs = c if isinstance(c, list) else [c]
    return "; ".join(f"{x['step'] // 1000}k: {x['eval_return']:.0f}, {x.get('eval_normalized', float('nan')):.1f}"
                     for x in cs)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=200_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="directory for the datasets (passed as --out)")
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--kinds", nargs="+", default=list(KINDS))
    p.add_argument("--cards", default=None, help="copy every card here")
    p.add_argument("--md", default=None, help="write the markdown tables here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)

    from wme.datasets import build_dataset
    from wme.datasets.behaviour import shipped_run

    rows, runs = [], []
    for task in args.tasks:
        run = shipped_run(task)
        cfg = run["config"]
        sel = run["selected"]
        runs.append(f"| {task} | {cfg['sac']['hidden_sizes']} | {cfg['sac']['batch_size']} | {cfg['total_steps']:,} "
                    f"| {cfg['seed']} | {run['wall_time_s'] / 60:.1f} | {sel['medium']['step'] // 1000}k "
                    f"({sel['medium']['eval_return']:.0f}; rule met: {sel['medium']['rule_met']}) "
                    f"| {sel['expert']['eval_return']:.0f} ({sel['expert']['eval_normalized']:.1f}) | `{run['command']}` |")
        for kind in args.kinds:
            name = f"{task}-{kind}"
            path, card = build_dataset(name, size=args.size, seed=args.seed, out_dir=args.out,
                                       progress=not args.no_progress)
            if args.cards:
                os.makedirs(args.cards, exist_ok=True)
                shutil.copy(Path(args.out) / f"{name}.card.json", Path(args.cards) / f"{name}.card.json")
            d4rl = card.get("d4rl_normalized_score")
            ck = card.get("behaviour_checkpoint") or [card["medium_checkpoint"], card["expert_checkpoint"]]
            extra = ""
            if kind == "medium-replay":
                extra = f" (replay matches the shipped run: {card.get('replay_matches_shipped_run')})"
            rule = card.get("medium_rule_met")
            rows.append(f"| {name} | {card['size']:,} | {card['episodes']} | {card['return_mean']:.0f} "
                        f"({card['return_min']:.0f} / {card['return_max']:.0f}) | {card['normalized_score_mean']:.1f} "
                        f"| {'-' if d4rl is None else f'~{d4rl:g}'} | {_ckpt(ck)} | "
                        f"{'-' if rule is None else ('yes' if rule else 'no')}{extra} | {card['build_time_s']:.0f} |")
            print(rows[-1], flush=True)
    head = (f"`{' '.join([os.path.basename(sys.executable), *sys.argv])}`\n\n"
            f"{platform.machine()} {os.cpu_count()}-core CPU, {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='minutes')}, "
            f"rollout seed {args.seed}\n\n")
    runs_md = ("| task | hidden | batch | SAC steps | seed | training min | medium checkpoint | expert (best-evaluated) "
               "evaluated return (normalised) | command |\n|---|---|---|---|---|---|---|---|---|\n" + "\n".join(runs))
    data_md = ("| dataset | rows | episodes | data return mean (min / max) | data normalised score | D4RL's data score "
               "| behaviour checkpoint (step: evaluated return, normalised) | medium rule met | build time (s) |\n"
               "|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows))
    text = head + "Shipped behaviour runs:\n\n" + runs_md + "\n\nDatasets:\n\n" + data_md + "\n"
    if args.md:
        Path(args.md).write_text(text)
    print(text)
    (Path(args.out) / "table.json").write_text(json.dumps({"runs": runs, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
