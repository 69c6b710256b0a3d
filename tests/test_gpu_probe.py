"""benchmarks/d4rl/gpu/table1_probe.{sh,py}: the GPU script's logic, run on the CPU with --tiny."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks" / "d4rl" / "gpu"))
import table1_probe  # noqa: E402


def test_plan_fits_the_budget_in_whole_chunks_between_one_chunk_and_the_paper():
    # 1,000 it/s, 60 % of 300 s over 1 + 2 M-steps = 60,000 iterations each, in chunks of 10,000
    assert table1_probe.plan_mstep_steps(1000.0, 300.0, 0.6, 2, 10_000) == 60_000
    assert table1_probe.plan_mstep_steps(1000.0, 290.0, 0.6, 2, 10_000) == 50_000  # 58,000 rounds down
    assert table1_probe.plan_mstep_steps(10.0, 60.0, 0.6, 2, 10_000) == 10_000  # at least one chunk
    assert table1_probe.plan_mstep_steps(1e6, 600.0, 0.6, 2, 10_000) == 500_000  # at most the paper's
    assert table1_probe.plan_mstep_steps(1000.0, -5.0, 0.6, 2, 10_000) == 10_000  # budget already spent


def _run_script(smoke_cache, out: Path, *args) -> dict:
    env = dict(os.environ, OUT=str(out), WME_DATA_DIR=str(smoke_cache[0]), PYTHON=sys.executable)
    # the vmapped M-step miscompiles at the suite's LLVM level 0 (benchmarks/performance/xla_level0_probe.py);
    # level 1 compiles it correctly and faster than the default (tests/test_optimize_seeds.py runs the default)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "optimization_level" not in f]
    env["XLA_FLAGS"] = " ".join(flags + ["--xla_backend_optimization_level=1"])
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    subprocess.run(["bash", str(ROOT / "benchmarks" / "d4rl" / "gpu" / "table1_probe.sh"), *args], check=True, env=env,
                   timeout=900, cwd=out)
    return json.loads((out / "table1_probe.json").read_text())


@pytest.mark.slow
def test_the_shell_script_runs_the_tiny_probe_and_writes_one_json(smoke_cache, tmp_path):
    """The script once (it compiles the vmapped Algorithm 3, the suite's slowest program): the calibration
    with its budget already spent plans one chunk, then the probe's record. The calibration chunk has the
    smoke preset's length, so the probe's M-steps reuse its compiled program."""
    rec = _run_script(smoke_cache, tmp_path, "--tiny", "--calibrate", "--calibration-steps", "60", "--budget-s", "1")
    cal = rec["calibration"]
    assert cal["steps_per_chunk"] == 60 and cal["seeds"] == 2 and cal["remaining_budget_s"] < 0
    assert cal["iterations_per_second_per_seed"] == pytest.approx(60 / cal["second_chunk_seconds"])
    assert rec["mstep_steps"] == 60  # one chunk of the smoke preset (eval_interval 60)
    assert rec["preset"] == "smoke" and rec["seeds"] == [0, 1] and rec["alphas"] == [0.0, 0.2]
    assert rec["mstep_steps"] == 60 and rec["paper_fraction_of_mstep"] == 60 / 500_000
    assert set(rec["scores"]) == {"0", "0.2"}
    for al in ("0", "0.2"):
        assert set(rec["scores"][al]["per_seed"]) == {"0", "1"}
        assert all(isinstance(v, float) for v in rec["scores"][al]["per_seed"].values())
    d = rec["scores"]["0.2"]["paired_difference_to_first_alpha"]["per_seed"]
    assert d == pytest.approx([rec["scores"]["0.2"]["per_seed"][s] - rec["scores"]["0"]["per_seed"][s] for s in "01"])
    assert rec["timings"]["iteration0"]["iteration0_mstep"] > 0 and rec["seconds_total"] >= rec["seconds_algorithm3"]
    assert rec["machine"]["backend"] == "cpu"
    assert (tmp_path / "table1_probe.log").is_file()
