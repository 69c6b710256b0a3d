"""``wme bench peers`` (d3rlpy's TD3+BC / IQL beside wme, the ``wme[fqe]`` extra): the evaluation protocol is
wme train's (the same env seeds, episodes and update counts, recorded from both programs' episode loops), a
cell killed mid-training resumes to the uninterrupted run's result, a finished cell is read back, unknown peers
and a missing extra are refused in one line, and the report (Welch intervals, wme rows from ``wme bench d4rl``
directories) refuses cells of another configuration or dataset build."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("d3rlpy", reason="the peers need the wme[fqe] extra (installed by make)")

from wme.bench import d4rl as D  # noqa: E402
from wme.bench.peers import cell as C  # noqa: E402
from wme.bench.peers import grid as G  # noqa: E402
from wme.bench.peers import trainers  # noqa: E402
from wme.bench.peers.protocol import wme_protocol  # noqa: E402
from wme.bench.peers.report import welch  # noqa: E402
from wme.bench.peers.wme_rows import read_wme_grid  # noqa: E402

WME = str(Path(sys.executable).with_name("wme"))
SEEDS = (1, 2)


class _Recorder:
    """Wraps wme.eval's episode loop: records (env id, time limit, episodes, first env seed) of every call."""

    def __init__(self, original):
        self.original, self.calls = original, []

    def __call__(self, env, act, episodes, seed, gamma=0.99):
        self.calls.append((env.spec.id, env.spec.max_episode_steps, int(episodes), int(seed)))
        return self.original(env, act, episodes, seed, gamma)


@pytest.fixture(scope="module")
def grids(smoke_cache, tmp_path_factory):
    """Smoke grids on the smoke hopper-medium (400 rows), seeds 1 and 2: wme's (alpha 0) and its real_ratio 1.0
    control by ``wme bench d4rl``, and d3rlpy's TD3+BC by ``wme bench peers`` (in this process), with the
    episode-loop calls of each."""
    import wme.eval
    import wme.eval.returns

    root = tmp_path_factory.mktemp("peers")
    mp = pytest.MonkeyPatch()
    rec = {}
    try:
        for name in ("wme", "control", "peers"):
            r = _Recorder(wme.eval.returns.run_episodes)
            mp.setattr(wme.eval.returns, "run_episodes", r)
            mp.setattr(wme.eval, "run_episodes", r)
            if name == "wme":
                D.run_d4rl_grid(["hopper-medium"], (0.0,), SEEDS, "smoke", str(root / "wme"), progress=False)
            elif name == "control":
                D.run_d4rl_grid(["hopper-medium"], (0.0,), SEEDS, "smoke", str(root / "control"), progress=False,
                                overrides={"real_ratio": 1.0})
            else:
                report = G.run_peers_grid(["td3bc"], ["hopper-medium"], SEEDS, "smoke", str(root / "peers"),
                                          progress=False, wme_dirs=[str(root / "wme"), str(root / "control")])
            rec[name] = r.calls
            mp.undo()
    finally:
        mp.undo()
    return {"root": root, "calls": rec, "report": report}


def test_peers_are_evaluated_on_wme_trains_episodes_at_its_update_counts(grids):
    wme_calls, peer_calls = grids["calls"]["wme"], grids["calls"]["peers"]
    proto = wme_protocol("smoke")
    per_seed = len(proto.eval_steps) + 1
    assert len(peer_calls) == len(SEEDS) * per_seed
    assert sorted(peer_calls) == sorted(wme_calls)  # same env, time limit, episodes and seeds, call for call
    assert {c[3] for c in peer_calls} == {10_000 + s for s in SEEDS} | {20_000 + s for s in SEEDS}
    for s in SEEDS:
        wme_cell = D.cell_dir(grids["root"] / "wme", "hopper-medium", 0.0, s)
        wme_summary = json.loads((wme_cell / "summary.json").read_text())
        wme_steps = [c["iteration"] * 120 + k for c in wme_summary["curves"] for k in c["steps"]]
        peer = json.loads((G.peer_cell_dir(grids["root"] / "peers", "td3bc", "hopper-medium", s) / "summary.json")
                          .read_text())
        assert [p["step"] for p in peer["curve"]] == wme_steps == list(proto.eval_steps)
        assert peer["updates"] == proto.total_updates == 240 and peer["torch_threads"] == 1
        assert peer["final_eval"]["seed"] == 20_000 + s and peer["final_eval"]["episodes"] == 2
        assert peer["normalized_score"] == pytest.approx(peer["final_eval"]["normalized_mean"])


def test_the_report_puts_wme_and_its_control_beside_the_best_peer_with_welch_intervals(grids):
    from scipy import stats

    row = grids["report"]["rows"]["hopper-medium"]
    assert set(row["methods"]) == {"d3rlpy td3bc", "wme smoke alpha=0", "wme smoke real_ratio=1 alpha=0"}
    assert row["best_peer"] == "d3rlpy td3bc"
    peer = row["methods"]["d3rlpy td3bc"]
    wme_m = row["methods"]["wme smoke alpha=0"]
    assert peer["final"]["n"] == wme_m["final"]["n"] == 2 and peer["seconds"]["n"] == 2
    assert all(v > 0 for v in peer["updates_per_second"]["values"] + wme_m["updates_per_second"]["values"])
    d = row["differences"]["wme smoke alpha=0 − d3rlpy td3bc"]["final"]
    x, y = np.array(wme_m["final"]["values"]), np.array(peer["final"]["values"])
    vx, vy = x.var(ddof=1) / 2, y.var(ddof=1) / 2  # Welch by hand: the difference ± t_{0.975, nu} sqrt(vx + vy)
    nu = (vx + vy) ** 2 / (vx ** 2 + vy ** 2)
    half = stats.t.ppf(0.975, nu) * np.sqrt(vx + vy)
    assert d["difference"] == pytest.approx(x.mean() - y.mean())
    assert d["ci"] == pytest.approx([x.mean() - y.mean() - half, x.mean() - y.mean() + half])
    assert "wme smoke alpha=0 − wme smoke real_ratio=1 alpha=0" in row["differences"]
    assert len(wme_m["curve"]["steps"]) == 4 and wme_m["curve"]["steps"] == peer["curve"]["steps"]
    md = (grids["root"] / "peers" / "report.md").read_text()
    assert "| d3rlpy td3bc |" in md and "wme smoke alpha=0 − d3rlpy td3bc: final" in md
    assert (grids["root"] / "peers" / "report.png").stat().st_size > 0


def test_welch_needs_two_values_a_side():
    assert welch([1.0], [2.0, 3.0]) is None
    assert welch([1.0, 2.0], [2.0, 4.0])["n"] == [2, 2]


def test_a_wme_cell_of_another_configuration_is_refused(grids, tmp_path):
    bad = tmp_path / "wme"
    shutil.copytree(grids["root"] / "wme", bad)
    cfg_path = D.cell_dir(bad, "hopper-medium", 0.0, 2) / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["config"]["bprime"] = 0.5
    cfg_path.write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="another configuration.*bprime=0.5"):
        read_wme_grid(bad)


def test_a_cell_of_another_dataset_build_is_refused(grids, tmp_path):
    out = tmp_path / "peers"
    shutil.copytree(grids["root"] / "peers", out)
    for name in ("summary.json", "cell.json"):
        p = G.peer_cell_dir(out, "td3bc", "hopper-medium", 1) / name
        rec = json.loads(p.read_text())
        rec["dataset_sha256"] = "0" * 64
        p.write_text(json.dumps(rec))
    with pytest.raises(ValueError, match="another build of hopper-medium"):
        G.run_peers_grid(["td3bc"], ["hopper-medium"], SEEDS, "smoke", str(out), progress=False, report_only=True)
    with pytest.raises(ValueError, match="another configuration or dataset"):  # and it is not re-trained over
        C.run_peer_cell("td3bc", "hopper-medium", 1, G.peer_cell_dir(out, "td3bc", "hopper-medium", 1),
                        wme_protocol("smoke"), "smoke")


def test_a_wme_grid_of_another_protocol_is_refused(grids, tmp_path):
    other = tmp_path / "wme"
    shutil.copytree(grids["root"] / "wme", other)
    with pytest.raises(ValueError, match="other update counts"):  # smoke wme cells beside cpu-protocol peers
        G.run_peers_grid(["td3bc"], ["hopper-medium"], SEEDS, "cpu", str(tmp_path / "p"), progress=False,
                         wme_dirs=[str(other)], report_only=True)


def test_a_finished_cell_is_read_back_not_recomputed(grids, monkeypatch):
    monkeypatch.setattr(trainers, "make_trainer", lambda *a, **k: pytest.fail("a finished cell was recomputed"))
    out = G.peer_cell_dir(grids["root"] / "peers", "td3bc", "hopper-medium", 1)
    before = (out / "summary.json").read_text()
    s = C.run_peer_cell("td3bc", "hopper-medium", 1, out, wme_protocol("smoke"), "smoke")
    assert s == json.loads(before) and (out / "summary.json").read_text() == before


def _strip_clock(x):
    if isinstance(x, dict):
        return {k: _strip_clock(v) for k, v in x.items()
                if "second" not in k and k not in ("resumed_from", "machine")}  # wall / CPU clocks and rates
    if isinstance(x, list):
        return [_strip_clock(v) for v in x]
    return x


def _peers_cmd(out):
    return [WME, "bench", "peers", "--algos", "td3bc", "--datasets", "hopper-medium", "--seeds", "1",
            "--preset", "smoke", "--out", str(out), "--no-progress"]


@pytest.mark.parametrize("fault", ["peers-update:90", "peers-state:2"])
def test_a_killed_cell_resumes_to_the_uninterrupted_result(grids, smoke_cache, tmp_path, fault):
    env = {**os.environ, "WME_DATA_DIR": str(smoke_cache[0]), "WME_FAULT": fault}
    res = subprocess.run(_peers_cmd(tmp_path), env=env, capture_output=True, text=True)
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]
    cell = G.peer_cell_dir(tmp_path, "td3bc", "hopper-medium", 1)
    assert (cell / "state.pt").is_file() and not (cell / "summary.json").exists()
    env.pop("WME_FAULT")
    res = subprocess.run(_peers_cmd(tmp_path), env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    resumed = json.loads((cell / "summary.json").read_text())
    assert resumed["resumed_from"] == [60]  # the last state published before the kill
    assert not list(cell.glob("*.tmp"))
    whole = json.loads((G.peer_cell_dir(grids["root"] / "peers", "td3bc", "hopper-medium", 1) / "summary.json")
                       .read_text())
    assert whole["resumed_from"] == []
    assert _strip_clock(resumed) == _strip_clock(whole)


def test_an_unknown_peer_is_refused_in_one_line(capsys):
    from wme.cli.main import main

    assert main(["bench", "peers", "--algos", "dqn", "--preset", "smoke"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any("dqn" in line for line in err)
    with pytest.raises(ValueError, match="unknown peer algorithm 'dqn'"):
        G.run_peers_grid(["dqn"], ["hopper-medium"], (1,), "smoke", "unused", progress=False)


def test_a_missing_extra_is_refused_with_the_install_line(smoke_cache, monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "d3rlpy", None)  # import d3rlpy -> ImportError, as without the extra
    with pytest.raises(ValueError, match=r"pip install 'wme\[fqe\]'"):
        G.run_peers_grid(["td3bc"], ["hopper-medium"], (1,), "smoke", str(tmp_path), progress=False)


def test_a_wme_report_file_gives_the_same_rows_and_its_build_is_checked(grids, tmp_path):
    from wme.bench.peers.wme_rows import read_wme_source

    cells = read_wme_grid(grids["root"] / "control")
    beside = read_wme_source(grids["root"] / "control" / "report.json")  # its grid.json beside it: the control
    assert beside["label"] == cells["label"] == "wme smoke real_ratio=1" and not beside["assumed_preset"]
    key = "wme smoke real_ratio=1 alpha=0"
    for k, c in cells["methods"][key].items():
        r = beside["methods"][key][k]
        assert r["normalized_score"] == pytest.approx(c["normalized_score"])
        assert r["last_evals_mean"] == pytest.approx(c["last_evals_mean"])
    rep = json.loads((grids["root"] / "wme" / "report.json").read_text())
    (tmp_path / "alone.json").write_text(json.dumps(rep))
    alone = read_wme_source(tmp_path / "alone.json")  # no grid.json, no overrides recorded: the plain preset
    assert alone["assumed_preset"] and set(alone["methods"]) == {"wme smoke alpha=0"}
    shutil.copytree(grids["root"] / "peers", tmp_path / "peers")  # report_only rewrites the report: a copy
    report = G.run_peers_grid(["td3bc"], ["hopper-medium"], SEEDS, "smoke", str(tmp_path / "peers"),
                              progress=False, wme_dirs=[str(tmp_path / "alone.json")], report_only=True)
    m = report["rows"]["hopper-medium"]["methods"]["wme smoke alpha=0"]
    assert m["final"]["n"] == 2 and m["curve"]["steps"] == []
    rep["rows"]["hopper-medium"]["data"]["return_mean"] += 1.0  # another build of the dataset
    (tmp_path / "other.json").write_text(json.dumps(rep))
    with pytest.raises(ValueError, match="another build of hopper-medium"):
        G.run_peers_grid(["td3bc"], ["hopper-medium"], SEEDS, "smoke", str(tmp_path / "p"), progress=False,
                         wme_dirs=[str(tmp_path / "other.json")], report_only=True)


def _jax_cmd(out):
    return [WME, "bench", "peers", "--algos", "iql", "--datasets", "hopper-medium", "--seeds", "1",
            "--preset", "smoke", "--backend", "jax", "--out", str(out), "--no-progress"]


def test_a_jax_cell_killed_between_evaluations_resumes_to_the_uninterrupted_result(grids, smoke_cache, tmp_path):
    """wme's JAX IQL as a peer: a cell killed after its third training chunk (before that chunk's state was
    published) resumes from the second evaluation and ends as the uninterrupted cell (same minibatches: the
    chunk's key is a function of the seed and the update count); its report names the backend; a cell of
    the other backend in its directory is refused."""
    whole = G.run_peers_grid(["iql"], ["hopper-medium"], (1,), "smoke", str(tmp_path / "whole"), progress=False,
                             backend="jax")
    m = whole["rows"]["hopper-medium"]["methods"]
    assert set(m) == {"jax iql"} and m["jax iql"]["final"]["n"] == 1
    assert "wme's JAX implementations" in (tmp_path / "whole" / "report.md").read_text()
    env = {**os.environ, "WME_DATA_DIR": str(smoke_cache[0]), "WME_FAULT": "peers-update:3"}
    res = subprocess.run(_jax_cmd(tmp_path / "killed"), env=env, capture_output=True, text=True)
    assert res.returncode == -signal.SIGKILL, res.stderr[-2000:]
    cell = G.peer_cell_dir(tmp_path / "killed", "iql", "hopper-medium", 1)
    assert (cell / "state.pkl").is_file() and not (cell / "summary.json").exists()
    env.pop("WME_FAULT")
    res = subprocess.run(_jax_cmd(tmp_path / "killed"), env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    resumed = json.loads((cell / "summary.json").read_text())
    ref = json.loads((G.peer_cell_dir(tmp_path / "whole", "iql", "hopper-medium", 1) / "summary.json").read_text())
    steps = wme_protocol("smoke").eval_steps
    assert resumed["resumed_from"] == [steps[1]] and ref["resumed_from"] == []
    assert resumed["backend"] == "jax" and "torch" not in resumed
    assert _strip_clock(resumed) == _strip_clock(ref)
    with pytest.raises(ValueError, match="another configuration"):
        C.run_peer_cell("iql", "hopper-medium", 1, cell, wme_protocol("smoke"), "smoke", backend="d3rlpy")
    with pytest.raises(ValueError, match="by the jax backend, not d3rlpy"):  # the report never mixes backends
        G.run_peers_grid(["iql"], ["hopper-medium"], (1,), "smoke", str(tmp_path / "killed"), progress=False,
                         report_only=True)


def test_the_jax_backend_refuses_a_peer_it_does_not_implement(capsys):
    from wme.cli.main import main

    assert main(["bench", "peers", "--algos", "cql", "--preset", "smoke", "--backend", "jax"]) == 2
    assert "the jax backend implements td3bc, iql, not cql" in capsys.readouterr().err


def test_a_real_ratio_1_control_is_set_against_every_alpha_of_the_plain_preset(grids, smoke_cache):
    """With every minibatch row from the data no model row reaches the policy, so the control run at alpha 0
    stands for every alpha: each plain alpha gets its difference to it (here a second alpha made from the
    first one's cells, so its difference equals the first's)."""
    from wme.bench.peers.report import build_report

    wme = read_wme_grid(grids["root"] / "wme")
    control = read_wme_grid(grids["root"] / "control")
    wme["methods"]["wme smoke alpha=0.2"] = dict(wme["methods"]["wme smoke alpha=0"])
    results = G.finished_peer_cells(grids["root"] / "peers", ["td3bc"], ["hopper-medium"], SEEDS)
    rep = build_report(results, ["td3bc"], ["hopper-medium"], SEEDS, "smoke", wme_protocol("smoke"), [wme, control])
    d = rep["rows"]["hopper-medium"]["differences"]
    a0 = d["wme smoke alpha=0 − wme smoke real_ratio=1 alpha=0"]["final"]
    a2 = d["wme smoke alpha=0.2 − wme smoke real_ratio=1 alpha=0"]["final"]
    assert a0["difference"] == pytest.approx(a2["difference"]) and a0["ci"] == pytest.approx(a2["ci"])
