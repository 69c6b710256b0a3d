"""Measures d3rlpy's TD3+BC and SAC updates/s beside wme's, the peers row of `make bench` (shown in docs/performance.md).

The short peers row of ``make bench``: d3rlpy's TD3+BC updates/s and wme's M-step updates/s (the ``cpu``
preset: SAC + BC on nine tenths data rows and a tenth model rows, model episodes included), and d3rlpy's SAC
updates/s beside wme's SAC alone, on the same rows, in one process, from PyPI packages alone (the ``fqe``
extra brings d3rlpy and torch).

  td3bc  d3rlpy's TD3+BC as ``wme bench peers`` trains it (``wme.bench.peers``: alpha 2.5, state
         normalisation, batch 256), ``--steps`` updates after ``--warmup``, torch on ``--threads`` threads
  jax    wme's JAX TD3+BC (``wme bench peers --backend jax``: d3rlpy's algorithm update for update), the same
         rows and settings, ``--steps`` updates in one compiled scan after the compiling call
  sac    d3rlpy's SAC (2 x 256 actor and 2 critics of 2 x 256, batch 256, its other defaults) on the rows,
         ``--steps`` updates after ``--warmup``; wme's SAC (``precision_auto.py``'s sac piece: 2 x 256, batch 256,
         sampling in the graph, precision "auto", on 100,000 Hopper-shaped random rows; the median of 3 calls
         after the compiling one) in the same process
  wme    ``m_step`` of the ``cpu`` preset (``benchmarks/performance/precision_auto.py``'s piece, default
         precision "auto"), SAC updates/s of one timed chunk of ``--wme-iters`` iterations after the warm-up

Rows: hopper-medium's first 100,000 rows from ``$WME_DATA_DIR`` (``--dataset``).

    WME_DATA_DIR=... .venv/bin/python benchmarks/peers/td3bc_row.py --json benchmarks/results/peers_row.json
    .venv/bin/python benchmarks/peers/td3bc_row.py --quick     # functionality check, not a measurement
"""

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(HERE), "performance"))
sys.path.insert(0, os.path.dirname(HERE))


def _timed_updates(algo, sampler, d3rlpy, steps: int, warmup: int) -> float:
    """Seconds of ``steps`` ``algo.update`` calls on fresh minibatches (sampling included), after ``warmup``."""
    for _ in range(warmup):
        algo.update(sampler.sample(d3rlpy))
    t0 = time.perf_counter()
    for _ in range(steps):
        algo.update(sampler.sample(d3rlpy))
    return time.perf_counter() - t0


def td3bc_rate(data, steps: int, warmup: int, threads: int) -> dict:
    """d3rlpy TD3+BC as ``wme bench peers`` builds it (``wme.bench.peers.trainers.build_peer``: its published
    settings, scalers fitted on the rows; ``UniformSampler`` minibatches, sampling included), ``algo.update``
    ``steps`` times after ``warmup`` untimed updates."""
    from wme.bench.peers.algos import PEER_SETTINGS, import_peers
    from wme.bench.peers.trainers import UniformSampler, build_peer

    d3rlpy, torch = import_peers()
    torch.set_num_threads(threads)
    d3rlpy.seed(1)
    algo = build_peer("td3bc", data, 240_000)
    sampler = UniformSampler(data, PEER_SETTINGS["td3bc"]["batch_size"])
    secs = _timed_updates(algo, sampler, d3rlpy, steps, warmup)
    return {"updates_per_second": steps / secs, "steps": steps, "warmup": warmup, "threads": threads,
            "d3rlpy": d3rlpy.__version__, "torch": torch.__version__}


def jax_td3bc_rate(data, steps: int) -> dict:
    """wme's JAX TD3+BC as ``wme bench peers --backend jax`` trains it (``wme.bench.peers.trainers.JaxTrainer``:
    the same settings, ``steps`` updates in one compiled scan, sampling included), timed on the second call."""
    from wme.bench.peers.trainers import make_trainer

    trainer = make_trainer("jax", "td3bc", data, 240_000, 1)
    trainer.train(steps)  # compiles
    t0 = time.perf_counter()
    trainer.train(steps)
    return {"updates_per_second": steps / (time.perf_counter() - t0), "steps": steps}


def sac_rate(data, steps: int, warmup: int, threads: int) -> dict:
    """d3rlpy's SAC with wme's SAC sizes (actor and critics 2 x 256, 2 critics, batch 256; d3rlpy's other
    defaults), created for the rows' shapes; ``algo.update`` on uniform minibatches, sampling included."""
    from wme.bench.peers.algos import import_peers
    from wme.bench.peers.trainers import UniformSampler

    d3rlpy, torch = import_peers()
    torch.set_num_threads(threads)
    d3rlpy.seed(1)
    enc = d3rlpy.models.encoders.VectorEncoderFactory([256, 256])
    algo = d3rlpy.algos.SACConfig(batch_size=256, actor_encoder_factory=enc, critic_encoder_factory=enc,
                                  n_critics=2).create(device="cpu:0")
    algo.create_impl((data.obs_dim,), data.act_dim)
    sampler = UniformSampler(data, 256)
    secs = _timed_updates(algo, sampler, d3rlpy, steps, warmup)
    return {"updates_per_second": steps / secs, "steps": steps, "warmup": warmup, "threads": threads}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="hopper-medium")
    p.add_argument("--rows", type=int, default=100_000)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--wme-iters", type=int, default=1000)
    p.add_argument("--json", default=None)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    if args.quick:
        args.steps, args.warmup, args.wme_iters, args.rows = 30, 5, 20, 3000
    import jax

    import precision_auto as PA  # benchmarks/performance/precision_auto.py
    from ensemble_epoch import first_episodes  # benchmarks/ensemble_epoch.py
    from wme import data as wdata
    from wme.precision import resolve_precision

    data = first_episodes(wdata.load(args.dataset), args.rows)
    out = {"dataset": args.dataset, "rows": int(data.size), "jax": jax.__version__, "loadavg": {}}
    out["loadavg"]["td3bc"] = os.getloadavg()[0]
    out["td3bc"] = td3bc_rate(data, args.steps, args.warmup, args.threads)
    print("d3rlpy TD3+BC", out["td3bc"], flush=True)
    out["loadavg"]["jax_td3bc"] = os.getloadavg()[0]
    out["jax_td3bc"] = jax_td3bc_rate(data, args.steps)
    print("wme's JAX TD3+BC", out["jax_td3bc"], flush=True)
    out["jax_td3bc_over_td3bc"] = out["jax_td3bc"]["updates_per_second"] / out["td3bc"]["updates_per_second"]
    out["loadavg"]["d3rlpy_sac"] = os.getloadavg()[0]
    out["d3rlpy_sac"] = sac_rate(data, args.steps, args.warmup, args.threads)
    print("d3rlpy SAC", out["d3rlpy_sac"], flush=True)
    out["loadavg"]["wme_sac"] = os.getloadavg()[0]
    wme_sac = PA.sac_piece(args.steps, "auto")
    wme_sac()  # compiles
    out["wme_sac"] = {"updates_per_second": float(np.median([wme_sac() for _ in range(3)])), "steps": args.steps,
                      "precision": "auto", "resolved_precision": resolve_precision("auto")}
    print("wme SAC", out["wme_sac"], flush=True)
    out["wme_sac_over_d3rlpy_sac"] = out["wme_sac"]["updates_per_second"] / out["d3rlpy_sac"]["updates_per_second"]
    run = PA.mstep_piece(args.wme_iters, "auto", args.rows, mopo=False)
    out["loadavg"]["wme"] = os.getloadavg()[0]
    out["wme_mstep"] = {"updates_per_second": run(), "iterations": args.wme_iters, "preset": "cpu",
                        "precision": "auto", "resolved_precision": resolve_precision("auto")}
    print("wme M-step (cpu preset)", out["wme_mstep"], flush=True)
    out["wme_over_td3bc"] = out["wme_mstep"]["updates_per_second"] / out["td3bc"]["updates_per_second"]
    print(f"wme M-step / TD3+BC updates/s: {out['wme_over_td3bc']:.2f}; wme SAC / d3rlpy SAC: "
          f"{out['wme_sac_over_d3rlpy_sac']:.2f}")
    if args.quick:
        print("(--quick: a functionality check; these numbers are not a measurement)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
