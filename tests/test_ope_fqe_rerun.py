"""benchmarks/ope/fqe_rerun.py: the OPE table set beside a re-run of its FQE rows. Against the table itself the
paired differences are the table's own (its versus_fqe record); a re-run whose target policies or true values
differ is refused."""

import copy
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "benchmarks" / "ope" / "results" / "ope_cpu11_summary.json"


def _script():
    spec = importlib.util.spec_from_file_location("fqe_rerun", ROOT / "benchmarks" / "ope" / "fqe_rerun.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_table_beside_itself_gives_the_tables_own_differences(tmp_path):
    mod = _script()
    table = json.loads(TABLE.read_text())
    res = mod.compare(table, [table])
    for ds, row in res.items():
        want = table["datasets"][ds]["versus_fqe"]
        got = row["paired"][f"{want['best_weighted']} - fqe (re-run)"]
        for k in ("abs_error", "spearman"):
            assert got[k]["per_seed"] == pytest.approx(want[k]["per_seed"])
            assert got[k]["ci"] == pytest.approx(want[k]["ci"])
    assert mod.main(["--fqe", str(TABLE), "--out", str(tmp_path / "r")]) == 0
    assert "fqe (re-run)" in (tmp_path / "r.md").read_text() and (tmp_path / "r.json").is_file()


def test_other_policies_or_true_values_are_refused():
    mod = _script()
    table = json.loads(TABLE.read_text())
    other = copy.deepcopy(table)
    pol = other["datasets"]["hopper-medium"]["policies"][3]
    pol["true_return"] += 50.0
    with pytest.raises(ValueError, match="true value of"):
        mod.compare(table, [other])
    other = copy.deepcopy(table)
    other["datasets"]["hopper-medium"]["policies"][0]["name"] = "another policy"
    with pytest.raises(ValueError, match="other target policies"):
        mod.compare(table, [other])
