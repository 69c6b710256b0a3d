"""Measures why Algorithm 1's descent accepts few steps on the pendulum (shown in docs/experiments.md).

Re-runs Algorithm 1 (the descent from Algorithm 2's result, ``method="full"``) on one seed of a finished
``wme evaluate pendulum`` run, with ``EvaluationConfig`` overrides, and prints every candidate the descent
tried: which candidate (the surrogate re-fit or the proximal gradient step), rho, the predicted decrease, the
measured decrease (mean over the replicate key pairs, common random numbers on both sides) and the margin the
measured decrease had to clear. The study's ERM and Algorithm 2 models of that seed are loaded, so only the
descent runs; the keys are the study's.

    python benchmarks/pendulum/descent_probe.py RUN_DIR SEED ['[{}, {"full_descent_noise_replicates": 4}]'] [--json OUT]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from wme import envs
from wme.algorithms.evaluation import evaluate
from wme.bench.pendulum.cells import _seed_keys, _Study
from wme.bench.pendulum.config import pendulum_preset


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("seed", type=int)
    ap.add_argument("variants", nargs="?", default="[{}]", help="JSON list of EvaluationConfig overrides")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cfg = pendulum_preset(args.preset)
    study = _Study(cfg, args.run)
    seed = args.seed
    data = envs.generate_offline_dataset(seed, num_episodes=cfg.num_offline_episodes)
    _, k_weighted, _ = _seed_keys(seed)
    erm, start = study.load_model(seed, "erm"), study.load_model(seed, "simplified")
    start_it = int(study.load_record(seed, "simplified")["selected_iteration"])
    truth = json.loads((args.run / "partial" / "true_return.json").read_text())["mean"]
    out = []
    for overrides in json.loads(args.variants):
        ec = dataclasses.replace(cfg.evaluation_config("full"), **overrides)
        t0 = time.perf_counter()
        res = evaluate(k_weighted, data, study.policy, envs.evaluation_initial_states, config=ec,
                       model_config=study.model_config, ratio_config=study.ratio_config, reward_fn=envs.pendulum_reward,
                       erm_model=erm, start_model=start, start_iteration=start_it, progress=False)
        hist = res.history
        attempts = [dict(a, step=r["iteration"]) for r in hist for a in (r.get("descent_attempts") or [])]
        attempts += [dict(a, step=len(hist)) for a in (hist[-1].get("descent_final_attempts") or [])]
        rec = dict(overrides=overrides, seed=seed, estimate=res.estimate, abs_error=abs(res.estimate - truth),
                   accepted_steps=len(hist) - 1, stop=hist[-1].get("descent_stop"), attempts=attempts,
                   seconds=time.perf_counter() - t0)
        out.append(rec)
        print(f"{json.dumps(overrides)}: seed {seed} estimate {res.estimate:.2f} (|error| {rec['abs_error']:.2f}), "
              f"{rec['accepted_steps']} accepted steps, stop {rec['stop']}, {rec['seconds']:.0f} s")
        print("  step | candidate | rho | predicted | measured | margin")
        for a in attempts:
            fmt = lambda x: "-" if x is None else f"{x:.4g}"
            print(f"  {a['step']} | {a['candidate']} | {a['rho']:.4g} | {fmt(a['predicted'])} | {fmt(a['actual'])} | "
                  f"{fmt(a['tolerance'])}")
    if args.json:
        Path(args.json).write_text(json.dumps(dict(run=str(args.run), preset=args.preset, results=out), indent=1))


if __name__ == "__main__":
    main()
