"""Policy snapshots of ``wme train``, ``wme train --select``, ``wme.select_policy`` / ``wme select`` and
``wme evaluate policy`` on the session's smoke hopper-medium dataset (400 rows)."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wme
from wme.agents.sac import load_policy
from wme.algorithms.optimization.snapshots import list_snapshots
from wme.cli.main import main
from wme.data import load
from wme.selection import select_run_policy
from _smoke import TRAIN_ARGS, TRAIN_OVERRIDES

OVERRIDES = dict(num_iterations=2, **TRAIN_OVERRIDES)
"""Two EM iterations of two evaluation points each: four snapshots."""


@pytest.fixture(scope="module")
def run(smoke_cache, tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(smoke_cache[0]))
    out = tmp_path_factory.mktemp("select") / "run"
    try:
        res = wme.train("hopper-medium", 0.2, preset="smoke", seed=1, out=out, progress=False, **OVERRIDES)
    finally:
        mp.undo()
    return res, out


def _params_equal(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_every_evaluation_point_has_a_snapshot(run):
    res, out = run
    snaps = list_snapshots(out)
    assert [(s["iteration"], s["step"]) for s in snaps] == [(0, 30), (0, 60), (1, 30), (1, 60)]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    evals = {(r["iteration"], r["step"]): r for r in rows if r.get("stage") == "mstep"}
    for s in snaps:  # the recorded real evaluation is that of the metrics row of the same point
        assert s["real_return"] == evals[(s["iteration"], s["step"])]["real_return"]
    # the last snapshot is the run's final policy
    _, _, last, _ = load_policy(snaps[-1]["path"])
    assert _params_equal(last, res.actor_params)
    res = select_run_policy(res, "last")
    assert res.summary["selection"]["rule"] == "last"
    assert res.summary["selection"]["chosen"]["snapshot"] == snaps[-1]["name"]


def test_select_ope_returns_the_best_estimated_snapshot(run, in_smoke_cache):
    res, out = run
    last_score = res.summary["normalized_score"]
    r2 = select_run_policy(wme.train("hopper-medium", 0.2, preset="smoke", seed=1, out=out, progress=False,
                                     **OVERRIDES), "ope", train_preset="smoke")
    sel = r2.summary["selection"]
    ranking = json.loads((out / "selection" / "ranking.json").read_text())
    best = max(ranking["ranking"], key=lambda r: r["estimate"])
    assert sel["chosen"]["snapshot"] == best["name"].split("/")[-1] == ranking["chosen"].split("/")[-1]
    assert sel["last"]["normalized_score"] == last_score
    assert r2.summary["normalized_score"] == sel["chosen"]["normalized_score"]
    assert json.loads((out / "summary.json").read_text())["selection"] == sel
    _, _, params, _ = load_policy(str(out / "policy"))
    _, _, chosen, _ = load_policy(str(out / "snapshots" / sel["chosen"]["snapshot"]))
    assert _params_equal(params, chosen)
    # resumed: the model and the estimates come from the cache
    r3 = select_run_policy(wme.train("hopper-medium", 0.2, preset="smoke", seed=1, out=out, progress=False,
                                     **OVERRIDES), "ope", train_preset="smoke")
    assert r3.summary["selection"]["model_fit_seconds"] == 0.0
    assert r3.summary["selection"]["estimates"] == sel["estimates"]
    # back to last: the final M-step's policy again
    r4 = select_run_policy(wme.train("hopper-medium", 0.2, preset="smoke", seed=1, out=out, progress=False,
                                     **OVERRIDES), "last", train_preset="smoke")
    assert r4.summary["normalized_score"] == last_score
    _, _, params, _ = load_policy(str(out / "policy"))
    assert _params_equal(params, res.actor_params)


def test_select_bad_choice_and_no_snapshots(run, in_smoke_cache, tmp_path, capsys):
    res, out = run
    with pytest.raises(ValueError, match="unknown --select 'best'"):
        select_run_policy(res, "best")
    old = tmp_path / "old_run"  # a run directory from before snapshots
    shutil.copytree(out, old)
    shutil.rmtree(old / "snapshots")
    with pytest.raises(ValueError, match="has no policy snapshots"):
        select_run_policy(wme.train("hopper-medium", 0.2, preset="smoke", seed=1, out=old, progress=False,
                                    **OVERRIDES), "ope", train_preset="smoke")
    rc = main(["train", "--dataset", "hopper-medium", "--alpha", "0.2", "--preset", "smoke", "--select", "best"])
    assert rc == 2


def test_select_policy_callables_and_wrong_shapes(in_smoke_cache, tmp_path):
    data = load("hopper-medium")
    a = data.act_dim

    def zeros(obs, key):
        return jnp.zeros(obs.shape[:-1] + (a,))

    def half(obs, key):
        return jnp.full(obs.shape[:-1] + (a,), 0.5)

    sel = wme.select_policy("hopper-medium", {"zeros": zeros, "half": half}, "erm", preset="smoke", out=tmp_path)
    assert {r["name"] for r in sel.ranking} == {"zeros", "half"}
    assert sel.ranking[0]["estimate"] >= sel.ranking[1]["estimate"]
    assert sel.chosen == sel.ranking[0]["name"] and [r["rank"] for r in sel.ranking] == [1, 2]
    assert all(r["standard_error"] > 0 for r in sel.ranking)
    assert (tmp_path / "ranking.md").read_text().count("| zeros |") == 1
    # the ERM estimate of one candidate equals wme.evaluate_policy's with the same settings and model
    from wme.bench.ope import ope_preset
    from wme.bench.ope.cells import subsample_episodes

    cfg = ope_preset("smoke")
    sub = subsample_episodes(data, cfg.max_transitions, 0)
    from wme import models as wmodels

    erm = wmodels.load_model(str(tmp_path / "model"))
    direct = wme.evaluate_policy(sub, zeros, "erm", seed=0, erm_model=erm, **cfg.evaluation_kwargs("hopper"))
    assert next(r for r in sel.ranking if r["name"] == "zeros")["estimate"] == pytest.approx(direct.estimate, rel=1e-6)

    def wide(obs, key):
        return jnp.zeros(obs.shape[:-1] + (a + 1,))

    with pytest.raises(ValueError, match="candidate 'wide' gives actions of shape"):
        wme.select_policy("hopper-medium", {"ok": zeros, "wide": wide}, "erm", preset="smoke")
    with pytest.raises(ValueError, match="unknown method 'dr'"):
        wme.select_policy("hopper-medium", [zeros], "dr", preset="smoke")


def test_wrong_observation_size_policy_dir_is_refused_by_name(in_smoke_cache, tmp_path):
    from wme.agents.sac import SACConfig, init_state, make_spec, save_policy

    spec = make_spec(5, -np.ones(3), np.ones(3), SACConfig(hidden_sizes=(8,)))
    save_policy(str(tmp_path / "other_task"), spec, init_state(jax.random.PRNGKey(0), spec).actor_params)
    with pytest.raises(ValueError, match="candidate 'other_task' .* takes 5 observations and gives 3 actions"):
        wme.select_policy("hopper-medium", [tmp_path / "other_task"], "erm", preset="smoke")
    rc = main(["evaluate", "policy", "--dataset", "hopper-medium", "--policy", str(tmp_path / "other_task"),
               "--preset", "smoke", "--out", str(tmp_path / "ev")])
    assert rc == 2


def test_cli_select_and_evaluate_policy(smoke_cache, in_smoke_cache, tmp_path, capsys):
    ckpts = smoke_cache[1] / "checkpoints"
    out = tmp_path / "sel"
    rc = main(["select", "--dataset", "hopper-medium", "--policies", str(ckpts), "--method", "simplified",
               "--alpha", "0.2", "--preset", "smoke", "--seed", "0", "--out", str(out), "--no-progress"])
    assert rc == 0
    rk = json.loads((out / "ranking.json").read_text())
    n = len([p for p in ckpts.iterdir() if (p / "policy.msgpack").is_file()])
    assert len(rk["ranking"]) == n and rk["method"] == "simplified" and rk["alpha"] == 0.2
    assert rk["chosen"] == rk["ranking"][0]["name"]
    assert "chosen:" in capsys.readouterr().out
    one = rk["ranking"][-1]
    rc = main(["evaluate", "policy", "--dataset", "hopper-medium", "--policy", one["source"], "--preset", "smoke",
               "--out", str(out), "--no-progress"])  # same out: the model and this estimate are reused
    assert rc == 0
    ev = json.loads((out / "evaluation.json").read_text())
    assert ev["estimate"] == one["estimate"] and ev["standard_error"] == one["standard_error"]
    assert 0 < ev["ess"] <= 1 and 0 <= ev["diverged_fraction"] <= 1
    assert main(["evaluate", "policy", "--dataset", "hopper-medium", "--policy", one["source"],
                 "--method", "dr"]) == 2


def test_d3rlpy_model_is_a_candidate(in_smoke_cache, tmp_path):
    d3rlpy = pytest.importorskip("d3rlpy")
    data = load("hopper-medium")
    algo = d3rlpy.algos.BCConfig().create(device="cpu:0")
    algo.create_impl((data.obs_dim,), data.act_dim)
    algo.save(str(tmp_path / "bc.d3"))
    sel = wme.select_policy("hopper-medium", [tmp_path / "bc.d3"], "erm", preset="smoke")
    assert sel.chosen == "bc" and np.isfinite(sel.ranking[0]["estimate"])


def test_selection_benchmark_end_to_end(run, smoke_cache, in_smoke_cache, tmp_path):
    """The benchmark script on two smoke runs (seeds 1, 2): regrets, paired differences, Spearman, cost."""
    import importlib.util
    from pathlib import Path

    _, out1 = run
    out2 = tmp_path / "run2"
    wme.train("hopper-medium", 0.2, preset="smoke", seed=2, out=out2, progress=False, **OVERRIDES)
    spec = importlib.util.spec_from_file_location(
        "selection_script", Path(__file__).parents[1] / "benchmarks" / "ope" / "selection.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rules = ["wme", "erm", "fqe"]
    bench = tmp_path / "bench"
    assert mod.main(["--runs", str(out1), str(out2), "--rules", *rules, "--preset", "smoke", "--out", str(bench)]) == 0
    res = json.loads((bench / "selection.json").read_text())
    assert len(res["runs"]) == 2
    for rec in res["runs"]:
        real = [s["real_normalized"] for s in rec["snapshots"]]
        assert rec["oracle"]["score"] == max(real)
        for rule in ["last", *rules]:
            r = rec["rules"][rule]
            chosen = next(s["real_normalized"] for s in rec["snapshots"] if s["name"] == r["chosen"])
            assert r["score"] == chosen and r["regret"] == pytest.approx(max(real) - chosen) and r["regret"] >= 0
            if rule != "last":  # the chosen snapshot is the one with the highest estimate
                assert r["chosen"] == rec["snapshots"][int(np.argmax(r["estimates"]))]["name"]
    row = res["summary"]["hopper-medium"]
    for rule in ["last", *rules]:
        per = [rec["rules"][rule]["regret"] for rec in res["runs"]]
        assert row["regret"][rule]["mean"] == pytest.approx(np.mean(per))
    d = row["paired"]["wme-last"]
    assert d["n"] == 2 and d["mean"] == pytest.approx(np.mean(
        [rec["rules"]["wme"]["regret"] - rec["rules"]["last"]["regret"] for rec in res["runs"]]))
    assert "| hopper-medium | 2 | 4 |" in (bench / "selection.md").read_text()
    assert (bench / "selection.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # one ERM model for the dataset and seed, fitted for the first run and read back for the second; both runs'
    # cost counts its fit
    assert sorted(p.name for p in (bench / "models").iterdir()) == ["hopper-medium_seed0"]
    assert not [p for p in bench.iterdir() if (p / "model").exists()]  # no run keeps a model of its own
    fits = [rec["rules"]["wme"]["model_fit_seconds"] for rec in res["runs"]]
    assert fits[0] > 0 and fits[0] == fits[1] == [rec["rules"]["erm"]["model_fit_seconds"] for rec in res["runs"]][1]


def test_a_kill_between_checkpoint_and_snapshot_is_repaired_on_resume(run, smoke_cache, tmp_path):
    """Publications of a fresh run: iteration 0's model stage (1), the first chunk checkpoint (2), its snapshot
    (3): killed at the third, the resumed run writes that snapshot from the checkpoint; every snapshot then
    equals the uninterrupted run's."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from wme.rundir import sha256_file

    _, ref = run
    out = tmp_path / "killed"
    cmd = [str(Path(sys.executable).with_name("wme")), "train", "--dataset", "hopper-medium", "--alpha", "0.2",
           "--preset", "smoke", "--seed", "1", "--num_iterations", "2", *TRAIN_ARGS,
           "--out", str(out), "--no-progress"]
    env = {**os.environ, "WME_DATA_DIR": str(smoke_cache[0]), "WME_FAULT": "publish:3"}
    env["PYTHONPATH"] = os.pathsep.join([str(Path(wme.__file__).parents[1]), env.get("PYTHONPATH", "")])
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert r.returncode == -signal.SIGKILL, r.stderr[-2000:]
    assert (out / "iter0" / "mstep_resume" / "chunk_00000030").is_dir()
    assert not (out / "snapshots" / "iter0_step00000030").exists()
    env.pop("WME_FAULT")
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    names = [s["name"] for s in list_snapshots(out)]
    assert names == [s["name"] for s in list_snapshots(ref)]
    for n in names:
        assert sha256_file(out / "snapshots" / n / "policy.msgpack") == sha256_file(ref / "snapshots" / n / "policy.msgpack")


def test_every_other_snapshot_keeps_the_last_and_refuses_bad_counts(run, tmp_path):
    from wme.bench.selection import run_selection

    _, out = run
    names = [s["name"] for s in list_snapshots(out)]
    rec = run_selection(out, ["last"], "smoke", tmp_path / "sel", every=2)
    assert [s["name"] for s in rec["snapshots"]] == names[1::2] and rec["rules"]["last"]["chosen"] == names[-1]
    assert rec["every"] == 2 and rec["oracle"]["score"] == max(s["real_normalized"] for s in rec["snapshots"])
    with pytest.raises(ValueError, match="every must be a positive integer"):
        run_selection(out, ["last"], "smoke", tmp_path / "sel", every=0)


def test_a_cached_estimate_of_other_settings_is_recomputed(run, in_smoke_cache, tmp_path, monkeypatch):
    """FQE estimates of two snapshots cached in --out: read back as they are by a second call, recomputed once
    the FQE settings change (the settings are in every cached estimate's key)."""
    import dataclasses

    from wme.bench.ope import config as C

    _, out = run
    snaps = [s["path"] for s in list_snapshots(out)][:2]
    first = wme.select_policy("hopper-medium", snaps, "fqe", preset="smoke", out=tmp_path)
    again = wme.select_policy("hopper-medium", snaps, "fqe", preset="smoke", out=tmp_path)
    assert [r["seconds"] for r in again.ranking] == [r["seconds"] for r in first.ranking]  # read, not refitted
    assert not list((tmp_path / "estimates" / "fqe").glob("*.ckpt"))  # the fit's checkpoint, gone once kept
    smoke = C.ope_preset

    def longer(name, **kw):
        cfg = smoke(name, **kw)
        return dataclasses.replace(cfg, fqe=dataclasses.replace(cfg.fqe, n_steps=2 * cfg.fqe.n_steps))

    monkeypatch.setattr(C, "ope_preset", longer)
    other = wme.select_policy("hopper-medium", snaps, "fqe", preset="smoke", out=tmp_path)
    est = lambda sel: {r["name"]: r["estimate"] for r in sel.ranking}
    assert est(other) != est(first) and all(np.isfinite(list(est(other).values())))
