"""Algorithm 3 for several seeds with vmapped M-steps (optimize_seeds) against optimize, seed by seed.

The comparison runs in a child process at XLA's default optimisation level: under the suite's
``--xla_backend_optimization_level=0`` (conftest, for compilation speed) the vmapped M-step program turns
some of SAC's actor parameters to NaN after some tens of iterations. Isolated by
``benchmarks/performance/xla_level0_probe.py`` (docs/experiments.md, "The test suite"): from one saved state,
one iteration of the jitted vmapped program at level 0 returns 1,746 non-finite entries, while the same
iteration op by op, each seed's program alone, and the vmapped program at levels 1, 2 and the default are
finite; the sub-computation that turns non-finite (the SAC-update scan) is finite when compiled alone on the
inputs captured from the failing program. The HLO is the same at every level (the flag selects LLVM's
passes), so the fault is in XLA's CPU code generation at -O0, not in the library's arithmetic, which the
library never compiles at that level.

This child is also where every compiled hot path runs at the default level, the level users run: the
ensemble fit (the model stages), the SAC updates, the M-step and the model rollouts, both in ``optimize`` and
vmapped over seeds in ``optimize_seeds``, compared seed by seed."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from wme import models as wmodels
from wme.algorithms import optimization as O
from wme.algorithms.optimization.seeds import optimize_seeds
from wme.envs.pendulum import generate_offline_dataset

SEEDS = (0, 1)


def _cfg(**kw):
    return O.optimization_preset("smoke", gamma=0.99, model=wmodels.pendulum_model_config(max_epochs=5),
                                 max_episode_steps=50, eval_max_episode_steps=50, divergence_factor=None,
                                 mstep_steps=60, eval_interval=30, learning_starts=10, start_states="task", **kw)


def _data():
    return generate_offline_dataset(seed=0, num_episodes=2)


_CHILD = textwrap.dedent("""
    import json, os, sys
    assert "optimization_level" not in os.environ.get("XLA_FLAGS", ""), "not at XLA's default level"
    sys.path.insert(0, {tests!r})
    from test_optimize_seeds import SEEDS, _cfg, _data
    from wme.algorithms import optimization as O
    from wme.algorithms.optimization.seeds import optimize_seeds
    data = _data()
    batched = optimize_seeds(SEEDS, data, _cfg(), alphas=(0.0, 0.2), task="pendulum", log=lambda m: None)
    single = {{f"{{a:g}}/{{s}}": O.optimize(s, data, "pendulum", _cfg(alpha=a), progress=False).summary
              for a in (0.0, 0.2) for s in SEEDS}}
    with open({out!r}, "w") as f:
        json.dump({{"batched": batched, "single": single}}, f, default=float)
""")


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    out = tmp_path_factory.mktemp("optimize_seeds") / "both.json"
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                                if "xla_backend_optimization_level" not in f)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    code = _CHILD.format(tests=os.path.dirname(os.path.abspath(__file__)), out=str(out))
    subprocess.run([sys.executable, "-c", code], check=True, env=env, timeout=900)
    res = json.loads(out.read_text())
    single = {(float(k.split("/")[0]), int(k.split("/")[1])): v for k, v in res["single"].items()}
    return res["batched"], single


@pytest.mark.slow
def test_every_seed_and_alpha_matches_its_own_optimize_run(both):
    batched, single = both
    for a in (0.0, 0.2):
        for got in batched["alphas"][f"{a:g}"]["summaries"]:
            want = single[(a, got["seed"])]
            # iteration 0's model stage is the same code on the same keys: equal to the bit
            assert got["history"][0]["h_min"] == want["history"][0]["h_min"]
            assert got["history"][0]["b_hat"] == want["history"][0]["b_hat"]
            # later stages and the final policy: equal up to the vmapped M-step's float reordering
            for h_got, h_want in zip(got["history"], want["history"]):
                np.testing.assert_allclose(h_got["weighted_loss"], h_want["weighted_loss"], rtol=1e-3)
                np.testing.assert_allclose(h_got["penalty_coef"], h_want["penalty_coef"], rtol=1e-3)
            assert got["history"][-1].get("estep_skipped", False) == (a == 0)
            assert got["normalized_score"] is None and want["normalized_score"] is None  # pendulum: no D4RL score
            np.testing.assert_allclose(got["return_mean"], want["return_mean"], rtol=2e-2, atol=0.5)
            assert [c["steps"] for c in got["curves"]] == [c["steps"] for c in want["curves"]]


@pytest.mark.slow
def test_iteration0_is_shared_between_alphas_and_timings_are_recorded(both):
    batched, _ = both
    h0 = [s["history"][0] for a in ("0", "0.2") for s in batched["alphas"][a]["summaries"] if s["seed"] == 0]
    assert h0[0] == h0[1]
    assert set(batched["timings"]) == {"iteration0_model_stages", "iteration0_mstep"}
    for a in ("0", "0.2"):
        assert set(batched["alphas"][a]["timings"]) == {"model_stages", "msteps", "final_eval"}


def test_optimize_seeds_refuses_empty_axes():
    data = _data()
    with pytest.raises(ValueError, match="at least one seed"):
        optimize_seeds([], data, _cfg())
    with pytest.raises(ValueError, match="at least one alpha"):
        optimize_seeds([0], data, _cfg(), alphas=[])
