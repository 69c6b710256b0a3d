"""The selection benchmark's summary over runs of several datasets (no training: records built by hand)."""

import numpy as np
import pytest
from scipy import stats

from wme.bench.selection import POOLED, pooled, report_markdown, summarize

RULES = ["wme", "erm"]


def _record(ds: str, seed: int, regrets: dict, k: int = 4) -> dict:
    return {"dataset": ds, "seed": seed, "snapshots": [{"name": f"s{i}", "real_normalized": 0.0} for i in range(k)],
            "rules": {rule: {"regret": reg, "spearman": 0.1 * seed, "model_fit_seconds": 10.0,
                             "estimate_seconds": 2.0 * seed} for rule, reg in regrets.items()}}


RECORDS = [_record("a", 1, {"last": 10.0, "wme": 4.0, "erm": 6.0}),
           _record("a", 2, {"last": 20.0, "wme": 12.0, "erm": 15.0}),
           _record("b", 1, {"last": 5.0, "wme": 7.0, "erm": 1.0}, k=6),
           _record("b", 2, {"last": 8.0, "wme": 2.0, "erm": 9.0}, k=6),
           _record("b", 3, {"last": 3.0, "wme": 0.0, "erm": 3.0}, k=6)]


def test_the_pooled_row_takes_every_run_of_every_dataset_as_one_pair():
    pool = pooled(RECORDS, RULES)
    d = np.array([r["rules"]["wme"]["regret"] - r["rules"]["last"]["regret"] for r in RECORDS])
    got = pool["paired"]["wme-last"]
    assert pool["runs"] == 5 and got["n"] == 5 and got["mean"] == pytest.approx(d.mean())
    half = stats.t.ppf(0.975, 4) * d.std(ddof=1) / np.sqrt(5)
    assert got["ci"] == pytest.approx([d.mean() - half, d.mean() + half])
    assert pool["regret"]["erm"]["mean"] == pytest.approx(np.mean([6, 15, 1, 9, 3]))
    assert pool["spearman"]["wme"]["mean"] == pytest.approx(np.mean([0.1, 0.2, 0.1, 0.2, 0.3]))
    # the per-dataset rows are not changed by it
    per = summarize(RECORDS, RULES)
    assert sorted(per) == ["a", "b"] and per["a"]["paired"]["wme-last"]["n"] == 2
    assert per["b"]["regret"]["last"]["mean"] == pytest.approx(16 / 3)


def test_one_dataset_has_no_pooled_row_and_the_report_shows_it_only_with_two():
    only_a = [r for r in RECORDS if r["dataset"] == "a"]
    assert pooled(only_a, RULES) is None
    md_one = report_markdown(summarize(only_a, RULES), only_a, {}, pooled(only_a, RULES))
    assert POOLED not in md_one and "| a | 2 | 4 |" in md_one
    md = report_markdown(summarize(RECORDS, RULES), RECORDS, {}, pooled(RECORDS, RULES))
    assert f"| {POOLED} | 5 | 4/6 |" in md and "| b | 3 | 6 |" in md
    assert f"| {POOLED} | wme-last | -4.2 |" in md  # mean of (-6, -8, +2, -6, -3)
