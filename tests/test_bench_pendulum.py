"""The pendulum policy-evaluation study runner (experiments.md [E1]): smoke run, outputs, resumption."""

import json
import math
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from wme import envs
from wme import models as wmodels
from wme.bench import pendulum as bench_pendulum
from wme.bench.pendulum import (
    PendulumStudyConfig,
    format_report,
    load_paper_reference,
    make_target_policy,
    pendulum_preset,
    run_pendulum_study,
)

TOP_KEYS = {"true_return", "true_return_se", "methods", "config", "seconds", "machine", "date", "command"}
METHOD_KEYS = {"estimates", "mean", "std", "abs_error_mean", "abs_errors", "diverged_fractions", "histories",
               "final_grad_norms", "final_grad_norms_unregularised", "final_weighted_losses", "final_grad_norm_mean",
               "final_weighted_loss_mean"}
WEIGHTED = ("simplified", "full", "full_authors")
PNGS = ("fig1a_states.png", "fig1b_weighted_loss.png", "fig1c_simulated_states.png")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """One smoke study (1 seed x erm/simplified/full/full_authors, 2 iterations), shared by the tests."""
    out = tmp_path_factory.mktemp("pendulum_smoke")
    summary = run_pendulum_study(pendulum_preset("smoke"), str(out), progress=False, command="pytest smoke")
    return out, summary


def _direct_return(policy, key, n, step):
    """Mean and standard error of sum_{t<200} 0.99^t r(s_t) over n episodes from the evaluation start
    states, by a plain Python loop: s_{t+1} = step(s_t, a_t, key_t), r = pendulum_reward (charged on s_t)."""

    @jax.jit
    def one_step(s, key):  # jitted for speed only; the loop and the discounting stay in Python
        k_pol, k_step = jax.random.split(key)
        a = policy(s, k_pol)
        return step(s, a, k_step), envs.pendulum_reward(s, a)

    k0, key = jax.random.split(key)
    s = envs.evaluation_initial_states(k0, n)
    total, disc = np.zeros(n), 1.0
    for k in jax.random.split(key, envs.EPISODE_LENGTH):
        s, r = one_step(s, k)
        total += disc * np.asarray(r, np.float64)
        disc *= envs.GAMMA
    return float(total.mean()), float(total.std(ddof=1) / np.sqrt(n))


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_smoke_outputs(smoke_run):
    out, summary = smoke_run
    cfg = pendulum_preset("smoke")
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary
    assert set(summary) == TOP_KEYS
    assert _finite(summary["true_return"]) and _finite(summary["true_return_se"])
    assert summary["true_return_se"] > 0
    # the true return is the target policy's: an independent loop over the real dynamics (other keys)
    # agrees within the Monte-Carlo error of both
    policy = make_target_policy(cfg.noise_std)
    mean, se = _direct_return(policy, jax.random.PRNGKey(99), 200, lambda s, a, k: envs.pendulum_step(s, a))
    assert abs(summary["true_return"] - mean) < 4 * np.hypot(summary["true_return_se"], se), (summary["true_return"], mean)
    assert summary["command"] == "pytest smoke"
    assert _finite(summary["seconds"]) and summary["seconds"] > 0
    assert summary["machine"]["cpu_count"] >= 1 and summary["date"]
    assert summary["config"]["study"]["seeds"] == [0]
    assert list(summary["methods"]) == ["erm", "simplified", "full", "full_authors"]
    true = summary["true_return"]
    for m, s in summary["methods"].items():
        assert set(s) == METHOD_KEYS, m
        assert len(s["estimates"]) == len(cfg.seeds) and all(_finite(e) for e in s["estimates"])
        np.testing.assert_allclose(s["mean"], np.mean(s["estimates"]), rtol=1e-12)
        assert s["std"] == 0.0  # one seed
        np.testing.assert_allclose(s["abs_errors"], np.abs(np.array(s["estimates"]) - true), rtol=1e-12)
        np.testing.assert_allclose(s["abs_error_mean"], np.mean(s["abs_errors"]), rtol=1e-12)
        assert len(s["histories"]) == len(cfg.seeds)
        # per seed: the fraction of diverged model episodes of the selected checkpoint
        assert len(s["diverged_fractions"]) == len(cfg.seeds)
        assert s["diverged_fractions"][0] in [h["diverged_fraction"] for h in s["histories"][0]]
        assert all(0.0 <= f <= 1.0 for f in s["diverged_fractions"])
        hist = s["histories"][0]
        if m == "full":  # the descent scheme: one checkpoint per accepted step, at most K + 1
            assert 1 <= len(hist) <= cfg.num_iterations + 1 and hist[-1]["descent_stop"]
            assert all(_finite(h["grad_norm"]) for h in hist) and hist[0]["accepted"] is False
        else:
            assert len(hist) == (1 if m == "erm" else cfg.num_iterations + 1)
        assert [h["iteration"] for h in hist] == list(range(len(hist)))
        for h in hist:
            assert _finite(h["estimate"]) and _finite(h["weighted_loss"]) and _finite(h["nll"])
        # the returned model's stationarity, under the seed's common fresh weights
        assert len(s["final_grad_norms"]) == len(cfg.seeds) and all(_finite(g) and g > 0 for g in s["final_grad_norms"])
        assert all(_finite(v) for v in s["final_weighted_losses"] + s["final_grad_norms_unregularised"])
        assert s["final_grad_norm_mean"] == pytest.approx(np.mean(s["final_grad_norms"]))
    # the weighted methods start from the same ERM model with the same keys: checkpoint 0 agrees; Algorithm 1
    # (full) starts at Algorithm 2's returned model, with its Monte-Carlo estimate
    h_s = summary["methods"]["simplified"]["histories"][0][0]
    for m in WEIGHTED[2:]:
        h_f = summary["methods"][m]["histories"][0][0]
        assert h_s["estimate"] == h_f["estimate"] and h_s["weighted_loss"] == h_f["weighted_loss"], m
    assert summary["methods"]["full"]["histories"][0][0]["estimate"] == summary["methods"]["simplified"]["estimates"][0]
    # ... and its unweighted NLL is the ERM model's
    np.testing.assert_allclose(h_s["nll"], summary["methods"]["erm"]["histories"][0][0]["nll"], rtol=1e-6)
    # the ERM estimate is its saved model's return: the same loop with the model's steps agrees
    h_erm = summary["methods"]["erm"]["histories"][0][0]
    assert h_erm.get("diverged_fraction", 0.0) == 0.0  # no model episode was cut (the loop cuts none)
    erm_model = wmodels.load_model(str(out / "partial" / "seed0_erm_model"))
    step = lambda s, a, k: wmodels.step(erm_model, s, a, k, reward_fn=envs.pendulum_reward)[0]  # noqa: E731
    mean, se = _direct_return(policy, jax.random.PRNGKey(7), 200, step)
    assert abs(summary["methods"]["erm"]["estimates"][0] - mean) < 4 * np.hypot(h_erm["standard_error"], se)
    # the reported estimate is the selected (lowest weighted loss) checkpoint's
    for m in WEIGHTED:
        hist = summary["methods"][m]["histories"][0]
        best = int(np.argmin([h["weighted_loss"] for h in hist]))
        assert summary["methods"][m]["estimates"][0] == hist[best]["estimate"]

    for name in PNGS:
        data = (out / name).read_bytes()
        assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n", name
    report = (out / "report.md").read_text()
    assert "pytest smoke" in report and "| Alg. 1 (full, descent on L_hat from Alg. 2) estimate |" in report
    assert "| Alg. 1 (authors' variant) estimate |" in report and "## Stationarity of the returned models" in report
    # the package's copy of the paper's numbers always exists (cross-check with the project's shared
    # copy: tests/test_eval_scores.py), and the report quotes them
    ref, note = load_paper_reference()
    assert ref is not None, note
    assert (ref["true_return"], ref["erm_estimate"], ref["algorithm1_estimate"]) == (-15.7, -80.7, -17.8)
    assert "-15.7" in report and "-80.7" in report and "-17.8" in report
    for m in ("erm",) + WEIGHTED:
        assert (out / "partial" / f"seed0_{m}.json").exists()
        assert (out / "partial" / f"seed0_{m}_model" / "state.msgpack").exists()


def test_rerun_resumes(smoke_run, monkeypatch):
    """A finished study re-run recomputes nothing: no evaluation, true return or figure simulation
    runs (each would raise here) and no partial file is rewritten."""
    out, summary = smoke_run
    stamps = {p: p.stat().st_mtime_ns for p in (out / "partial").rglob("*") if p.is_file()}

    def boom(*args, **kwargs):
        raise AssertionError("a finished study recomputed something")

    for name in ("evaluate", "simulate_state_actions"):  # as the study's cells (wme.bench.pendulum.cells) call them
        monkeypatch.setattr(bench_pendulum.cells, name, boom)
    monkeypatch.setattr(bench_pendulum.cells.envs, "true_return", boom)
    again = run_pendulum_study(pendulum_preset("smoke"), str(out), progress=False, command="pytest smoke")
    assert {p: p.stat().st_mtime_ns for p in (out / "partial").rglob("*") if p.is_file()} == stamps
    assert again["methods"] == summary["methods"]
    assert again["true_return"] == summary["true_return"]


def test_cli_on_the_finished_study(smoke_run):
    """``wme evaluate pendulum``, the installed console script in a subprocess (its bad input:
    tests/test_cli_commands.py), on the finished smoke study: it resumes it (no partial result is
    rewritten), prints summary.json's table and writes summary.json and report.md with its command."""
    out, summary = smoke_run
    stamps = {p: p.stat().st_mtime_ns for p in (out / "partial").rglob("*") if p.is_file()}
    exe = str(Path(sys.executable).with_name("wme"))
    res = subprocess.run([exe, "evaluate", "pendulum", "--preset", "smoke", "--out", str(out), "--no-progress"],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert {p: p.stat().st_mtime_ns for p in (out / "partial").rglob("*") if p.is_file()} == stamps
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["methods"] == summary["methods"] and on_disk["true_return"] == summary["true_return"]
    assert on_disk["command"] == f"wme evaluate pendulum --preset smoke --out {out} --no-progress"
    assert on_disk["command"] in (out / "report.md").read_text()
    lines = res.stdout.splitlines()
    assert lines[0] == f"true return {summary['true_return']:.2f}"
    for name, m in summary["methods"].items():
        assert f"{name:>10}: estimate {m['mean']:8.2f} +- {m['std']:.2f}   |error| {m['abs_error_mean']:.2f}" in lines
    assert lines[-1] == f"wrote {out / 'summary.json'}, report.md and figures"
    for name in PNGS:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_partial_rerun_recomputes_only_missing_and_is_deterministic(smoke_run):
    """A (seed, method) record removed is recomputed, also after ``wme evaluate pendulum`` was killed while
    it replaced that pair's model directory (``WME_FAULT=publish_swap``): a complete model directory is in
    place, the record not yet written; the resume gives the first run's numbers."""
    import os
    import signal

    out, summary = smoke_run
    (out / "partial" / "seed0_full.json").unlink()
    exe = str(Path(sys.executable).with_name("wme"))
    res = subprocess.run([exe, "evaluate", "pendulum", "--preset", "smoke", "--out", str(out), "--no-progress"],
                         capture_output=True, text=True, env={**os.environ, "WME_FAULT": "publish_swap:1"})
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]
    assert not (out / "partial" / "seed0_full.json").exists()
    assert (out / "partial" / "seed0_full_model" / "state.msgpack").is_file()
    again = run_pendulum_study(pendulum_preset("smoke"), str(out), progress=False, command="pytest smoke")
    # full was recomputed from the ERM model saved on disk: the same numbers as the first run
    assert again["methods"]["full"]["estimates"] == summary["methods"]["full"]["estimates"]
    strip = lambda hist: [{k: v for k, v in h.items() if k != "seconds"} for h in hist[0]]  # timings differ
    assert strip(again["methods"]["full"]["histories"]) == strip(summary["methods"]["full"]["histories"])
    for m in ("erm", "simplified", "full_authors"):
        assert again["methods"][m] == summary["methods"][m], m
    assert again["methods"]["full"]["final_grad_norms"] == summary["methods"]["full"]["final_grad_norms"]


def test_seeds_in_worker_processes_give_the_same_study(tmp_path):
    """workers=2 runs the seeds in spawned processes; every number equals the in-process run's (here
    without the stationarity measurement, which the report then says was not made)."""
    cfg = pendulum_preset("smoke", seeds=(0, 1), methods=("erm", "simplified"), stationarity=False)
    one = run_pendulum_study(cfg, str(tmp_path / "one"), progress=False, command="pytest")
    two = run_pendulum_study(cfg, str(tmp_path / "two"), progress=False, command="pytest", workers=2)
    strip = lambda m: {k: (v if k != "histories" else [[{a: b for a, b in h.items() if a != "seconds"} for h in hs]
                                                       for hs in v]) for k, v in m.items()}
    for m in ("erm", "simplified"):
        assert strip(two["methods"][m]) == strip(one["methods"][m]), m
    for name in ("fig1a_states.png", "fig1b_weighted_loss.png", "fig1c_simulated_states.png", "report.md"):
        assert (tmp_path / "two" / name).exists(), name
    assert two["methods"]["simplified"]["final_grad_norms"] == [None, None]
    assert "Not measured in this run" in (tmp_path / "two" / "report.md").read_text()
    with pytest.raises(ValueError, match="workers"):
        run_pendulum_study(cfg, str(tmp_path / "three"), progress=False, workers=0)


def test_changed_config_in_same_dir_is_refused(smoke_run):
    out, _ = smoke_run
    with pytest.raises(ValueError, match="different study configuration"):
        run_pendulum_study(pendulum_preset("smoke", eval_episodes=51), str(out), progress=False)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="unknown method"):
        PendulumStudyConfig(methods=("erm", "bogus"))
    with pytest.raises(ValueError, match="unknown method"):
        pendulum_preset("smoke", methods=("simplfied",))
    with pytest.raises(ValueError, match="unknown pendulum preset"):
        pendulum_preset("huge")
    with pytest.raises(ValueError, match="seeds"):
        PendulumStudyConfig(seeds=())
    with pytest.raises(ValueError, match="not an EvaluationConfig field"):
        PendulumStudyConfig(evaluation_overrides=(("no_such_field", 1),))
    with pytest.raises(ValueError, match="chosen by the method name"):
        PendulumStudyConfig(evaluation_overrides=(("full_scheme", "weighted_fit"),))
    with pytest.raises(ValueError, match="PendulumStudyConfig"):
        run_pendulum_study({"seeds": (0,)}, "/nonexistent")


def test_presets():
    quick, paper = pendulum_preset("quick"), pendulum_preset("paper")
    assert quick.seeds == (0, 1, 2, 3, 4) and len(paper.seeds) == 10
    assert paper.evaluation_config("full").num_iterations == 10
    assert paper.model_config().max_epochs == 50_000 and paper.model_config().hidden_sizes == (8,)
    assert paper.evaluation_config("simplified").num_sim_samples == 1000
    assert quick.methods == ("erm", "simplified", "full") and paper.methods == ("erm", "simplified", "full", "full_authors")
    # Algorithm 1's schemes by method name: full = descent (default), full_authors, full_weighted_fit
    for m, scheme, start in (("full", "descent", "simplified"), ("full_from_erm", "descent", "erm"),
                             ("full_authors", "authors", "simplified"),
                             ("full_weighted_fit", "weighted_fit", "simplified")):
        ev = quick.evaluation_config(m)
        assert (ev.method, ev.full_scheme, ev.full_start) == ("full", scheme, start)
    # the quick preset's weights come from 10,000 simulated draws (1,000 chains, 10 draws 10 steps apart)
    ev = quick.evaluation_config("full")
    assert (ev.num_sim_samples, ev.sim_num_chains, ev.sim_stride) == (10_000, 1_000, 10)
    with pytest.raises(ValueError, match="chosen by the method name"):
        PendulumStudyConfig(evaluation_overrides=(("full_start", "erm"),))
    # a two-layer model and a longer descent can be asked for (the presets' numbers are unchanged)
    big = pendulum_preset("quick", model_hidden_sizes=(8, 8), num_iterations=40)
    assert big.model_config().hidden_sizes == (8, 8) and big.evaluation_config("full").num_iterations == 40
    assert quick.num_iterations == 10 and quick.model_hidden_sizes == (8,)


def test_report_without_reference_file(smoke_run, tmp_path):
    _, summary = smoke_run
    text = format_report(summary, reference_path=str(tmp_path / "missing.json"))
    assert "not found" in text and "| ERM estimate |" in text
    ref, note = load_paper_reference(str(tmp_path / "missing.json"))
    assert ref is None and "not found" in note


def test_divergence_rule_of_the_study():
    """The study keeps the paper's rule (no data box) unless asked; the field reaches every method's
    EvaluationConfig, and cannot be set twice."""
    cfg = pendulum_preset("smoke")
    assert cfg.divergence_factor is None
    assert all(cfg.evaluation_config(m).divergence_factor is None for m in ("erm",) + WEIGHTED)
    assert pendulum_preset("smoke", divergence_factor=2.0).evaluation_config("simplified").divergence_factor == 2.0
    with pytest.raises(ValueError, match="set 'divergence_factor' with the PendulumStudyConfig field"):
        pendulum_preset("smoke", evaluation_overrides=(("divergence_factor", 1.0),))
