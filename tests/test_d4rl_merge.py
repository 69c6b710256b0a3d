"""Merging Table-1 reports of grids run in parts (`wme.bench.d4rl_report.merge_reports`): the merged rows equal
the rows of one report built from all the cells, and inconsistent parts are refused."""
import copy
import json

import pytest

from wme.bench import d4rl_report as D
from wme.bench.identity import grid_identity

DATA = {"x": {"normalized_score": 12.0, "return_mean": 100.0, "episodes": 7, "sha256": "a" * 64}}
IDENTITY = {p: grid_identity(p, 0.0) for p in ("cpu", "smoke")}


def _cell(a, s):
    """A finished cell's summary with distinct per-seed values (final, return, b_hat, curve)."""
    score = 10.0 * s + 30.0 * a + (3.0 if s % 2 else -2.0)
    return {"normalized_score": score, "return_mean": 40.0 * score, "b_hat": 1e-4 * s,
            "last_curve_normalized": score - 1.0,
            "curves": [{"real_normalized": [0.0]}, {"real_normalized": [score, score / 2 + a, s * 1.0]}]}


def _report(cells, alphas, seeds, preset="cpu", data=DATA, identity=None):
    return D.build_report(cells, ["x"], alphas, seeds, preset, data_scores=data, identity=identity or IDENTITY[preset])


def _rows(report):
    return json.loads(json.dumps(report["rows"]))


def test_merged_parts_equal_the_report_of_all_cells():
    every = {("x", a, s): _cell(a, s) for a in (0.0, 0.2) for s in range(1, 6)}
    full = _report(every, (0.0, 0.2), (1, 2, 3, 4, 5))
    # part A: alpha 0 seeds 1-5 and alpha 0.2 seeds 1-3 (4-5 not finished); part B: alpha 0.2 seeds 4-5 alone
    unfinished = {("x", 0.2, 4): {"error": "not finished"}, ("x", 0.2, 5): {"error": "not finished"}}
    part_a = _report({**{k: v for k, v in every.items() if k[1] == 0.0 or k[2] <= 3}, **unfinished}, (0.0, 0.2),
                     (1, 2, 3, 4, 5))
    part_b = _report({k: v for k, v in every.items() if k[1] == 0.2 and k[2] >= 4}, (0.2,), (4, 5))
    assert part_a["rows"]["x"]["paired"]["alpha=0.2"]["seeds"] == [1, 2, 3]
    merged = D.merge_reports([part_a, part_b])
    assert _rows(merged) == _rows(full)
    assert merged["rows"]["x"]["paired"]["alpha=0.2"]["seeds"] == [1, 2, 3, 4, 5]
    assert merged["alphas"] == [0.0, 0.2] and merged["seeds"] == [1, 2, 3, 4, 5] and merged["preset"] == "cpu"
    assert [m["seeds"] for m in merged["merged_from"]] == [[1, 2, 3, 4, 5], [4, 5]]
    # a seed finished in no part is listed as not finished, as --report-only lists it
    partial = D.merge_reports([part_a])
    o = partial["rows"]["x"]["ours"]["alpha=0.2"]
    assert o["failed"] == [4, 5] and o["errors"] == {"4": "not finished", "5": "not finished"}
    assert "[not finished: seeds [4, 5]]" in D.report_markdown(partial)
    # a cell that no part ran: not finished
    lone = D.merge_reports([_report({("x", 0.0, s): _cell(0.0, s) for s in (1, 2)}, (0.0,), (1, 2)),
                            _report({("x", 0.2, 2): _cell(0.2, 2)}, (0.2,), (2,))])
    assert lone["rows"]["x"]["ours"]["alpha=0.2"]["errors"] == {"1": "not finished"}
    assert lone["rows"]["x"]["paired"]["alpha=0.2"]["seeds"] == [2]
    # a report read back from its own cells is itself
    assert _rows(D.merge_reports([full])) == _rows(full)


def test_inconsistent_parts_are_refused():
    cells = {("x", 0.0, 1): _cell(0.0, 1), ("x", 0.2, 1): _cell(0.2, 1)}
    one = _report(cells, (0.0, 0.2), (1,))
    with pytest.raises(ValueError, match="finished in two"):
        D.merge_reports([one, one])
    with pytest.raises(ValueError, match="different presets"):
        D.merge_reports([one, _report({("x", 0.0, 2): _cell(0.0, 2)}, (0.0,), (2,), preset="smoke")])
    other_build = {"x": {**DATA["x"], "normalized_score": 12.5}}
    with pytest.raises(ValueError, match="data scores differ"):
        D.merge_reports([one, _report({("x", 0.0, 2): _cell(0.0, 2)}, (0.0,), (2,), data=other_build)])
    # the same preset name, but settings changed between the two grids (another code version, an override)
    changed = grid_identity("cpu", 0.0, {"mstep_steps": 1000})
    with pytest.raises(ValueError, match=r"different runs: config.mstep_steps 120000 != 1000"):
        D.merge_reports([one, _report({("x", 0.0, 2): _cell(0.0, 2)}, (0.0,), (2,), identity=changed)])
    with pytest.raises(ValueError, match=r"wme_version '0.1.0' != '9.9'"):
        D.merge_reports([one, _report({("x", 0.0, 2): _cell(0.0, 2)}, (0.0,), (2,),
                                      identity={**IDENTITY["cpu"], "wme_version": "9.9"})])
    old = copy.deepcopy(one)
    old.pop("identity")
    with pytest.raises(ValueError, match="has none"):
        D.merge_reports([one, old])
    # a rebuilt dataset whose score happens to be the same: its arrays' sha256 tells
    rebuilt = {"x": {**DATA["x"], "sha256": "b" * 64}}
    with pytest.raises(ValueError, match="sha256 differs"):
        D.merge_reports([one, _report({("x", 0.0, 2): _cell(0.0, 2)}, (0.0,), (2,), data=rebuilt)])
    cut = copy.deepcopy(one)
    cut["rows"]["x"]["ours"]["alpha=0"]["b_hat"] = []
    with pytest.raises(ValueError, match="list lengths"):
        D.merge_reports([cut])
    with pytest.raises(ValueError, match="at least one"):
        D.merge_reports([])


def test_merge_script_writes_the_merged_report(tmp_path):
    """benchmarks/d4rl/d4rl_merge_reports.py on two report.json files, keeping one dataset: report.{json,md,png}."""
    import subprocess
    import sys
    from pathlib import Path

    every = {("x", a, s): _cell(a, s) for a in (0.0, 0.2) for s in (1, 2)}
    first = _report({k: v for k, v in every.items() if k[2] == 1}, (0.0, 0.2), (1,))
    second = D.build_report({**{k: v for k, v in every.items() if k[2] == 2},
                             ("y", 0.0, 2): _cell(0.0, 2), ("y", 0.2, 2): _cell(0.2, 2)}, ["x", "y"], (0.0, 0.2),
                            (2,), "cpu", data_scores={**DATA, "y": DATA["x"]}, identity=IDENTITY["cpu"])
    paths = []
    for i, rep in enumerate((first, second)):
        paths.append(tmp_path / f"part{i}.json")
        paths[-1].write_text(json.dumps(rep))
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "d4rl" / "d4rl_merge_reports.py"
    out = tmp_path / "merged"
    subprocess.run([sys.executable, str(script), *map(str, paths), "--datasets", "x", "--out", str(out)],
                   check=True, capture_output=True, text=True)
    merged = json.loads((out / "report.json").read_text())
    assert list(merged["rows"]) == ["x"] and merged["rows"]["x"]["paired"]["alpha=0.2"]["seeds"] == [1, 2]
    assert _rows(merged) == _rows(_report(every, (0.0, 0.2), (1, 2)))
    assert [m["path"] for m in merged["merged_from"]] == [str(p.resolve()) for p in paths]
    assert "| x | 12.0 |" in (out / "report.md").read_text() and (out / "report.png").stat().st_size > 1000


def test_report_header_lists_the_settings_that_differ_from_the_papers():
    rep = _report({("x", 0.0, 1): _cell(0.0, 1)}, (0.0,), (1,))
    md = D.report_markdown(rep)
    differs = IDENTITY["cpu"]["differs_from_paper"]
    assert differs["mstep_steps"] == {"ours": 120000, "paper": 500000}
    assert f"Settings that differ from the paper's ({len(differs)}, wme 0.1.0)" in md
    assert "`mstep_steps` 120000 (paper 500000)" in md and "`model.num_members` 5 (paper 7)" in md
    assert grid_identity("paper", 0.2)["differs_from_paper"] == {}


def _fake_cell(tmp_path, cfg, sha, version="0.1.0"):
    """A finished cell directory as `wme train` leaves it (config.json header, summary.json, policy/)."""
    from wme.jsonio import write_json_atomic

    d = tmp_path / "cell"
    (d / "policy").mkdir(parents=True)
    (d / "policy" / "policy.msgpack").write_bytes(b"p")
    write_json_atomic(d / "config.json", {"config": cfg.to_dict(), "dataset": "x", "dataset_sha256": sha})
    write_json_atomic(d / "summary.json", {"normalized_score": 1.0, "wme_version": version})
    return d


def test_a_cached_cell_is_reused_only_with_its_full_run_identity(tmp_path):
    from wme.algorithms.optimization import optimization_preset
    from wme.bench.d4rl import finished_cell
    from wme.bench.identity import cell_mismatch

    cfg = optimization_preset("smoke", alpha=0.2)
    d = _fake_cell(tmp_path, cfg, "a" * 64)
    assert cell_mismatch(d, cfg, "a" * 64) is None and finished_cell(d, cfg, "a" * 64)["normalized_score"] == 1.0
    why = cell_mismatch(d, cfg, "b" * 64)  # the dataset was rebuilt (wme data build --force --seed 1)
    assert "dataset_sha256 aaaaaaaaaaaa != bbbbbbbbbbbb" in why and finished_cell(d, cfg, "b" * 64) is None
    why = cell_mismatch(d, optimization_preset("smoke", alpha=0.2, mstep_steps=60), "a" * 64)
    assert "config.mstep_steps 120 != 60" in why
    (d / "summary.json").write_text(json.dumps({"normalized_score": 1.0, "wme_version": "0.0.9"}))
    assert "wme_version '0.0.9' != '0.1.0'" in cell_mismatch(d, cfg, "a" * 64)
    (d / "summary.json").write_text(json.dumps({"normalized_score": 1.0, "wme_version": "0.1.0"}))
    # a kill while policy/ was replaced (the fallback's moment: renamed aside): recovered on read
    (d / "policy").rename(d / ".old-policy-abc")
    assert cell_mismatch(d, cfg, "a" * 64) is None and (d / "policy" / "policy.msgpack").is_file()
    import shutil

    shutil.rmtree(d / "policy")
    assert cell_mismatch(d, cfg, "a" * 64) == "not finished (policy/ missing)"
