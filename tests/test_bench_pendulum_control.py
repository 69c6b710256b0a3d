"""``wme bench pendulum-control``: the paired bootstrap by hand, and a smoke grid (resumable, the summary's
numbers recomputed from the cells)."""

import json

import numpy as np
import pytest

from wme.bench import pendulum_control as PC
from wme.bench.stats import paired_bootstrap


def test_paired_bootstrap_by_hand():
    d = paired_bootstrap([3.0, 5.0, 4.0], [1.0, 2.0, 2.0])  # d = 2, 3, 2
    assert d["per_seed"] == [2.0, 3.0, 2.0] and d["mean"] == pytest.approx(7 / 3) and d["n"] == 3
    lo, hi = d["ci"]
    assert 2.0 <= lo <= d["mean"] <= hi <= 3.0  # resampled means of {2, 3, 2} lie in [2, 3]
    assert paired_bootstrap([1.0, 1.0], [0.0, 0.0])["ci"] == [1.0, 1.0]  # constant differences
    assert paired_bootstrap([1.0], [0.0])["ci"] is None  # one pair: no interval
    with pytest.raises(ValueError, match="finite"):
        paired_bootstrap([1.0, float("nan")], [0.0, 0.0])
    assert paired_bootstrap([1.0, 2.0, 7.0], [0.0, 0.0, 0.0], seed=1) == paired_bootstrap([1.0, 2.0, 7.0], [0.0] * 3, seed=1)
    with pytest.raises(ValueError, match="equal, non-zero lengths"):
        paired_bootstrap([1.0], [])


def test_config_checks():
    with pytest.raises(ValueError, match="alphas"):
        PC.PendulumControlConfig(alphas=(-1.0,))
    with pytest.raises(ValueError, match="distinct"):
        PC.PendulumControlConfig(seeds=(0, 0))
    with pytest.raises(ValueError, match="alphas must be distinct"):
        PC.PendulumControlConfig(alphas=(0.1234561, 0.1234564))
    with pytest.raises(ValueError, match="unknown preset"):
        PC.pendulum_control_preset("huge")


@pytest.mark.slow
def test_pendulum_control_smoke_grid(tmp_path):
    """The smoke grid, first run as ``wme bench pendulum-control`` killed in its second cell (seed 0, alpha 0.2:
    at its first E-step, ``WME_FAULT=estep:1``), then resumed here; the resumed cell equals an uninterrupted
    run of it, and the summary's numbers are the cells'."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    from pathlib import Path

    cfg = PC.pendulum_control_preset("smoke")
    out = tmp_path / "pc"
    exe = str(Path(sys.executable).with_name("wme"))
    res = subprocess.run([exe, "bench", "pendulum-control", "--preset", "smoke", "--out", str(out), "--no-progress"],
                         capture_output=True, text=True, env={**os.environ, "WME_FAULT": "estep:1"})
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]
    assert sorted(p.name for p in (out / "cells").iterdir()) == ["seed0_alpha0.json"]
    s = PC.run_pendulum_control(cfg, str(out), progress=False, command="test")
    # the killed-and-resumed cell against an uninterrupted run of it (its iteration 0 copied from the same source)
    ref = tmp_path / "ref"
    shutil.copytree(out / "runs" / "seed0_alpha0", ref / "runs" / "seed0_alpha0")
    want = PC.run_cell(cfg, ref, 0, 0.2)
    got = json.loads((out / "cells" / "seed0_alpha0.2.json").read_text())
    for k in ("true_return", "true_return_se", "curves", "b_hat", "penalty_relative"):
        assert got[k] == want[k], k
    res = s["results"]
    assert set(res["alphas"]) == {"0", "0.2"}
    cells = {(c["seed"], c["alpha"]): c for c in (json.loads(p.read_text()) for p in (out / "cells").glob("*.json"))}
    assert len(cells) == 4
    for a, row in res["alphas"].items():
        vals = [cells[(sd, float(a))]["true_return"] for sd in cfg.seeds]
        assert row["returns"] == vals and row["mean"] == pytest.approx(np.mean(vals))
    # each cell's true value is that of the policy its run published (true_return, key 0, the preset's episodes)
    import jax

    from wme.agents.sac import load_policy
    from wme.envs.pendulum import true_return

    for sd in cfg.seeds:
        for a in cfg.alphas:
            policy = load_policy(str(out / "runs" / PC._cell_name(sd, a) / "policy"), deterministic=True)[0]
            ret = true_return(policy, jax.random.PRNGKey(0), num_episodes=cfg.true_return_episodes)[0]
            assert ret == pytest.approx(cells[(sd, a)]["true_return"], rel=1e-5, abs=1e-4)
    d = res["alphas"]["0.2"]["vs_alpha0"]
    base = [cells[(sd, 0.0)]["true_return"] for sd in cfg.seeds]
    assert d["per_seed"] == pytest.approx(list(np.subtract(res["alphas"]["0.2"]["returns"], base)))
    assert res["references"]["controller"]["mean"] > res["references"]["random"]["mean"]
    for sd in cfg.seeds:  # iteration 0 is alpha-independent: the alpha 0.2 run copied it from the alpha 0 run
        assert cells[(sd, 0.0)]["iteration0_from"] is None
        assert cells[(sd, 0.2)]["iteration0_from"] == str((out / "runs" / f"seed{sd}_alpha0").resolve())
    for f in ("summary.json", "report.md", "learning_curves.png"):
        assert (out / f).is_file()
    again = PC.run_pendulum_control(cfg, str(out), progress=False, command="test")  # resumes from the cells
    assert again["results"]["alphas"] == res["alphas"]
    with pytest.raises(ValueError, match="another pendulum-control configuration"):
        PC.run_pendulum_control(PC.pendulum_control_preset("smoke", num_offline_episodes=3), str(out), progress=False)
