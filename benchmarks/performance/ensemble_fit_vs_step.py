"""Measures how much of the bare ensemble training step's rate `wme.models.fit` keeps (shown in docs/performance.md).

How much of the bare training step's rate ``wme.models.fit`` keeps: interleaved rounds in one process.

Each round times one epoch-length scan (371 steps) of the fused bf16 ensemble step on random minibatches
(``wme.models.objective._make_steps``, the step ``fit`` runs) and then a 3-epoch ``wme.models.fit`` on the first
100,000 rows of hopper-medium (7 x 4 x 200 SiLU, batch 256, bf16, patience off), and prints both rates in rows/s
and their ratio; interleaving cancels most of the machine's drift.

    WME_DATA_DIR=... .venv/bin/python benchmarks/performance/ensemble_fit_vs_step.py
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from wme import models
from wme.data import load
from wme.models import objective
from wme.models.config import mopo_model_config

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ensemble_epoch  # noqa: E402  (benchmarks/performance/ensemble_epoch.py: first_episodes)
import ensemble_throughput  # noqa: E402  (benchmarks/performance/ensemble_throughput.py: scanned_steps)

ROUNDS, STEPS, ROWS = 4, 371, 95_000  # 371 steps of 7 x 256 rows = one epoch over 95,000 training rows


def main():
    data = ensemble_epoch.first_episodes(load("hopper-medium"), 100_000)
    cfg = mopo_model_config(precision="bf16", max_epochs=3, patience=10 ** 6, epochs_per_chunk=1)
    models.fit(jax.random.PRNGKey(0), data, dataclasses.replace(cfg, max_epochs=1))  # compiles the fit
    S, A, D, E, B = 11, 3, 12, cfg.num_members, cfg.batch_size
    model = models.init_ensemble(jax.random.PRNGKey(0), S, A, cfg)
    step, _, opt = objective._make_steps(model, cfg, None)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(ROWS, S + A)).astype(np.float32))
    y = jnp.asarray(rng.normal(size=(ROWS, D)).astype(np.float32))
    w = jnp.ones((ROWS,))
    idx = jnp.asarray(rng.integers(0, ROWS, size=(STEPS, E, B)))

    run = ensemble_throughput.scanned_steps(step, x, y, w)

    p, s = run(model.params, opt.init(model.params), idx)
    jax.block_until_ready(p)
    for r in range(ROUNDS):
        t = time.perf_counter()
        p, s = run(p, s, idx)
        jax.block_until_ready(p)
        step_rate = STEPS * B / (time.perf_counter() - t)
        t = time.perf_counter()
        m, h = models.fit(jax.random.PRNGKey(r), data, cfg)
        jax.block_until_ready(m.params)
        fit_rate = h.num_train * h.epochs / (time.perf_counter() - t)
        print(f"round {r}: step {step_rate:,.0f} rows/s (one epoch-length scan), fit {fit_rate:,.0f} rows/s, "
              f"ratio {fit_rate / step_rate:.3f}", flush=True)


if __name__ == "__main__":
    main()
