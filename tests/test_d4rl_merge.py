"""Merging Table-1 reports of grids run in parts (`wme.bench.d4rl_report.merge_reports`): the merged rows equal
the rows of one report built from all the cells, and inconsistent parts are refused."""
import copy
import json

import pytest

from wme.bench import d4rl_report as D

DATA = {"x": {"normalized_score": 12.0, "return_mean": 100.0, "episodes": 7}}


def _cell(a, s):
    """A finished cell's summary with distinct per-seed values (final, return, b_hat, curve)."""
    score = 10.0 * s + 30.0 * a + (3.0 if s % 2 else -2.0)
    return {"normalized_score": score, "return_mean": 40.0 * score, "b_hat": 1e-4 * s,
            "last_curve_normalized": score - 1.0,
            "curves": [{"real_normalized": [0.0]}, {"real_normalized": [score, score / 2 + a, s * 1.0]}]}


def _report(cells, alphas, seeds, preset="cpu", data=DATA):
    return D.build_report(cells, ["x"], alphas, seeds, preset, data_scores=data)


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
    cut = copy.deepcopy(one)
    cut["rows"]["x"]["ours"]["alpha=0"]["b_hat"] = []
    with pytest.raises(ValueError, match="list lengths"):
        D.merge_reports([cut])
    with pytest.raises(ValueError, match="at least one"):
        D.merge_reports([])


def test_merge_script_writes_the_merged_report(tmp_path):
    """benchmarks/d4rl_merge_reports.py on two report.json files, keeping one dataset: report.{json,md,png}."""
    import subprocess
    import sys
    from pathlib import Path

    every = {("x", a, s): _cell(a, s) for a in (0.0, 0.2) for s in (1, 2)}
    first = _report({k: v for k, v in every.items() if k[2] == 1}, (0.0, 0.2), (1,))
    second = D.build_report({**{k: v for k, v in every.items() if k[2] == 2},
                             ("y", 0.0, 2): _cell(0.0, 2), ("y", 0.2, 2): _cell(0.2, 2)}, ["x", "y"], (0.0, 0.2),
                            (2,), "cpu", data_scores={**DATA, "y": DATA["x"]})
    paths = []
    for i, rep in enumerate((first, second)):
        paths.append(tmp_path / f"part{i}.json")
        paths[-1].write_text(json.dumps(rep))
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "d4rl_merge_reports.py"
    out = tmp_path / "merged"
    subprocess.run([sys.executable, str(script), *map(str, paths), "--datasets", "x", "--out", str(out)],
                   check=True, capture_output=True, text=True)
    merged = json.loads((out / "report.json").read_text())
    assert list(merged["rows"]) == ["x"] and merged["rows"]["x"]["paired"]["alpha=0.2"]["seeds"] == [1, 2]
    assert _rows(merged) == _rows(_report(every, (0.0, 0.2), (1, 2)))
    assert [m["path"] for m in merged["merged_from"]] == [str(p.resolve()) for p in paths]
    assert "| x | 12.0 |" in (out / "report.md").read_text() and (out / "report.png").stat().st_size > 1000
