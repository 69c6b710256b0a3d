"""Measures how many simulated samples the weights need (shown in docs/experiments.md).

How many simulated samples the weights need: the density-ratio weights w_theta^alpha and the weighted
loss L_hat(theta) = -(1/N) sum_n w_n ln P_theta(s'_n|s_n,a_n) of the pendulum study, estimated from
N_S = 1,000 / 10,000 / 50,000 draws of d_theta^pi (JAX restart chains) and a ratio fitted from scratch.

Per seed the ERM model of the ``quick`` preset is fitted (the study's ERM key) and, for each N_S, the weights
are estimated with ``--keys`` independent (simulation, ratio-fit) key pairs. Against a reference (the mean
of ``--reference-keys`` estimates at ``--reference-size`` samples) it reports per N_S:

- L_hat: mean, spread (std over keys), RMSE against the reference L_hat;
- weights: rms over the offline rows of log w - log w_ref, and the effective sample size ESS / N;
- seconds per weight estimate (simulation + ratio fit, compiled; one process).

    python benchmarks/pendulum/sim_samples.py --seeds 10 11 --out benchmarks/pendulum/results/sim_samples.json
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import time

import jax
import numpy as np

from wme import envs
from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.algorithms.model_rollouts import simulate_state_actions
from wme.bench.common import machine_info
from wme.bench.pendulum.cells import _seed_keys, make_target_policy
from wme.bench.pendulum.config import pendulum_preset


def weights(model, data, policy, cfg, ratio_cfg, n_sim, key):
    """(w (N,), L_hat, seconds) from ``n_sim`` simulated samples and a ratio fitted from scratch."""
    k_sim, k_ratio = jax.random.split(key)
    bounds = wrollout.divergence_bounds(data.observations, cfg.divergence_factor,
                                        next_observations=data.next_observations)
    t0 = time.perf_counter()
    x_sim = simulate_state_actions(model, k_sim, policy, envs.evaluation_initial_states, gamma=cfg.gamma,
                                   num_samples=int(n_sim), burn_in=cfg.sim_burn_in, reward_fn=envs.pendulum_reward,
                                   max_abs_state=cfg.max_abs_state, state_bounds=bounds,
                                   num_chains=cfg.sim_num_chains, stride=cfg.sim_stride)
    est = wratio.fit(data.inputs(), x_sim, cfg.ratio_method, key=k_ratio, config=ratio_cfg)
    w = np.asarray(wratio.compute_weights(est, data.inputs(), alpha=cfg.alpha,
                                          clip=(-cfg.log_weight_clip, cfg.log_weight_clip)))
    sec = time.perf_counter() - t0
    return w, float(wmodels.evaluate_nll(model, data, w)[0]), sec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[10, 11])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 50_000])
    ap.add_argument("--keys", type=int, default=4)
    ap.add_argument("--reference-size", type=int, default=100_000)
    ap.add_argument("--reference-keys", type=int, default=2)
    ap.add_argument("--chains", type=int, default=None, help="sim_num_chains (default: the quick preset's)")
    ap.add_argument("--stride", type=int, default=None, help="sim_stride (default: the quick preset's)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    t_start = time.perf_counter()
    study = pendulum_preset("quick", seeds=tuple(a.seeds))
    cfg, ratio_cfg, model_cfg = study.evaluation_config("simplified"), study.ratio_config(), study.model_config()
    over = {k: v for k, v in (("sim_num_chains", a.chains), ("sim_stride", a.stride)) if v is not None}
    cfg = dataclasses.replace(cfg, **over)
    print(f"sim_num_chains {cfg.sim_num_chains}, sim_stride {cfg.sim_stride}", flush=True)
    policy = make_target_policy(study.noise_std)
    rows = {n: [] for n in a.sizes}
    per_seed = []
    for seed in a.seeds:
        data = envs.generate_offline_dataset(int(seed), num_episodes=study.num_offline_episodes)
        k_erm, _, _ = _seed_keys(seed)
        model, _ = wmodels.fit(k_erm, data, model_cfg)
        base = jax.random.fold_in(jax.random.PRNGKey(int(seed)), 40)
        weights(model, data, policy, cfg, ratio_cfg, 1000, base)  # compile
        ref = [weights(model, data, policy, cfg, ratio_cfg, a.reference_size, jax.random.fold_in(base, 1000 + r))
               for r in range(a.reference_keys)]
        log_w_ref = np.mean([np.log(w) for w, _, _ in ref], axis=0)
        l_ref = float(np.mean([l for _, l, _ in ref]))
        seed_row = {"seed": int(seed), "reference_loss": l_ref,
                    "reference_loss_spread": float(np.std([l for _, l, _ in ref], ddof=1)) if len(ref) > 1 else None,
                    "reference_ess": float(np.mean([wratio.effective_sample_size(w) / w.size for w, _, _ in ref])),
                    "sizes": {}}
        for n in a.sizes:
            est = [weights(model, data, policy, cfg, ratio_cfg, n, jax.random.fold_in(base, 10 * n + r))
                   for r in range(a.keys)]
            ls = np.array([l for _, l, _ in est])
            lw_err = [float(np.sqrt(np.mean((np.log(w) - log_w_ref) ** 2))) for w, _, _ in est]
            r = {"loss_mean": float(ls.mean()), "loss_std": float(ls.std(ddof=1)),
                 "loss_rmse": float(np.sqrt(np.mean((ls - l_ref) ** 2))),
                 "log_weight_rms_error": float(np.mean(lw_err)),
                 "ess": float(np.mean([wratio.effective_sample_size(w) / w.size for w, _, _ in est])),
                 "seconds": float(np.mean([s for _, _, s in est]))}
            seed_row["sizes"][str(n)] = r
            rows[n].append(r)
            print(f"seed {seed} N_S {n}: L_hat {r['loss_mean']:.3f} +- {r['loss_std']:.3f} (ref {l_ref:.3f}, "
                  f"rmse {r['loss_rmse']:.3f}), rms log-w error {r['log_weight_rms_error']:.3f}, ESS/N {r['ess']:.3f}, "
                  f"{r['seconds']:.2f} s", flush=True)
        per_seed.append(seed_row)
    table = {str(n): {k: float(np.mean([r[k] for r in rows[n]])) for k in rows[n][0]} for n in a.sizes}
    print("| N_S | L_hat spread over keys | L_hat RMSE vs reference | rms log-w error | ESS / N | seconds |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in a.sizes:
        t = table[str(n)]
        print(f"| {n:,} | {t['loss_std']:.3f} | {t['loss_rmse']:.3f} | {t['log_weight_rms_error']:.3f} | "
              f"{t['ess']:.3f} | {t['seconds']:.2f} |")
    out = {"command": "python benchmarks/pendulum/sim_samples.py " + " ".join(
               f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
               for k, v in vars(a).items() if k != "out"),
           "seeds": a.seeds, "keys": a.keys, "reference_size": a.reference_size, "reference_keys": a.reference_keys,
           "sim_num_chains": cfg.sim_num_chains, "sim_stride": cfg.sim_stride, "table": table, "per_seed": per_seed, "machine": machine_info(),
           "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "seconds": time.perf_counter() - t_start}
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
