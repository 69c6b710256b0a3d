"""The pendulum policy-evaluation study runner (experiments.md [E1]): smoke run, outputs, resumption."""

import json
import math
import time

import numpy as np
import pytest

from wme.bench.pendulum import (
    PendulumStudyConfig,
    format_report,
    load_paper_reference,
    pendulum_preset,
    run_pendulum_study,
)

TOP_KEYS = {"true_return", "true_return_se", "methods", "config", "seconds", "machine", "date", "command"}
METHOD_KEYS = {"estimates", "mean", "std", "abs_error_mean", "abs_errors", "histories"}
PNGS = ("fig1a_states.png", "fig1b_weighted_loss.png", "fig1c_simulated_states.png")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """One smoke study (1 seed x erm/simplified/full, 2 iterations), shared by the tests."""
    out = tmp_path_factory.mktemp("pendulum_smoke")
    t0 = time.perf_counter()
    summary = run_pendulum_study(pendulum_preset("smoke"), str(out), progress=False, command="pytest smoke")
    return out, summary, time.perf_counter() - t0


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x)


def test_smoke_outputs(smoke_run):
    out, summary, _ = smoke_run
    cfg = pendulum_preset("smoke")
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == summary
    assert set(summary) == TOP_KEYS
    assert _finite(summary["true_return"]) and _finite(summary["true_return_se"])
    assert summary["true_return_se"] > 0
    # the swing-up controller's discounted return lies in (-1/(1-gamma), 0]; it reaches the top
    assert -100.0 < summary["true_return"] < -5.0
    assert summary["command"] == "pytest smoke"
    assert _finite(summary["seconds"]) and summary["seconds"] > 0
    assert summary["machine"]["cpu_count"] >= 1 and summary["date"]
    assert summary["config"]["study"]["seeds"] == [0]
    assert list(summary["methods"]) == ["erm", "simplified", "full"]
    true = summary["true_return"]
    for m, s in summary["methods"].items():
        assert set(s) == METHOD_KEYS, m
        assert len(s["estimates"]) == len(cfg.seeds) and all(_finite(e) for e in s["estimates"])
        assert all(-100.0 <= e <= 0.0 for e in s["estimates"])  # rewards lie in (-1, 0]
        np.testing.assert_allclose(s["mean"], np.mean(s["estimates"]), rtol=1e-12)
        assert s["std"] == 0.0  # one seed
        np.testing.assert_allclose(s["abs_errors"], np.abs(np.array(s["estimates"]) - true), rtol=1e-12)
        np.testing.assert_allclose(s["abs_error_mean"], np.mean(s["abs_errors"]), rtol=1e-12)
        assert len(s["histories"]) == len(cfg.seeds)
        n_ckpt = 1 if m == "erm" else cfg.num_iterations + 1
        hist = s["histories"][0]
        assert [h["iteration"] for h in hist] == list(range(n_ckpt))
        for h in hist:
            assert _finite(h["estimate"]) and _finite(h["weighted_loss"]) and _finite(h["nll"])
    # both weighted methods start from the same ERM model with the same keys: checkpoint 0 agrees
    h_s, h_f = summary["methods"]["simplified"]["histories"][0][0], summary["methods"]["full"]["histories"][0][0]
    assert h_s["estimate"] == h_f["estimate"] and h_s["weighted_loss"] == h_f["weighted_loss"]
    # ... and its unweighted NLL is the ERM model's
    np.testing.assert_allclose(h_s["nll"], summary["methods"]["erm"]["histories"][0][0]["nll"], rtol=1e-6)
    # the reported estimate is the selected (lowest weighted loss) checkpoint's
    for m in ("simplified", "full"):
        hist = summary["methods"][m]["histories"][0]
        best = int(np.argmin([h["weighted_loss"] for h in hist]))
        assert summary["methods"][m]["estimates"][0] == hist[best]["estimate"]

    for name in PNGS:
        data = (out / name).read_bytes()
        assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n", name
    report = (out / "report.md").read_text()
    assert "pytest smoke" in report and "| Alg. 1 (full) estimate |" in report
    if load_paper_reference()[0] is not None:
        assert "-15.7" in report and "-80.7" in report and "-17.8" in report
    for m in ("erm", "simplified", "full"):
        assert (out / "partial" / f"seed0_{m}.json").exists()
        assert (out / "partial" / f"seed0_{m}_model" / "state.msgpack").exists()


def test_rerun_resumes(smoke_run):
    out, summary, first_seconds = smoke_run
    t0 = time.perf_counter()
    again = run_pendulum_study(pendulum_preset("smoke"), str(out), progress=False, command="pytest smoke")
    elapsed = time.perf_counter() - t0
    assert elapsed < max(0.25 * first_seconds, 5.0), (elapsed, first_seconds)
    assert again["methods"] == summary["methods"]
    assert again["true_return"] == summary["true_return"]


def test_partial_rerun_recomputes_only_missing_and_is_deterministic(smoke_run):
    out, summary, _ = smoke_run
    (out / "partial" / "seed0_full.json").unlink()
    again = run_pendulum_study(pendulum_preset("smoke"), str(out), progress=False, command="pytest smoke")
    # full was recomputed from the ERM model saved on disk: the same numbers as the first run
    assert again["methods"]["full"]["estimates"] == summary["methods"]["full"]["estimates"]
    strip = lambda hist: [{k: v for k, v in h.items() if k != "seconds"} for h in hist[0]]  # timings differ
    assert strip(again["methods"]["full"]["histories"]) == strip(summary["methods"]["full"]["histories"])
    assert again["methods"]["erm"] == summary["methods"]["erm"]
    assert again["methods"]["simplified"] == summary["methods"]["simplified"]


def test_changed_config_in_same_dir_is_refused(smoke_run):
    out, _, _ = smoke_run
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
    with pytest.raises(ValueError, match="PendulumStudyConfig"):
        run_pendulum_study({"seeds": (0,)}, "/nonexistent")


def test_presets():
    quick, paper = pendulum_preset("quick"), pendulum_preset("paper")
    assert quick.seeds == (0, 1, 2, 3, 4) and len(paper.seeds) == 10
    assert paper.evaluation_config("full").num_iterations == 10
    assert paper.model_config().max_epochs == 50_000 and paper.model_config().hidden_sizes == (8,)
    assert paper.evaluation_config("simplified").num_sim_samples == 1000


def test_report_without_reference_file(smoke_run, tmp_path):
    _, summary, _ = smoke_run
    text = format_report(summary, reference_path=str(tmp_path / "missing.json"))
    assert "not found" in text and "| ERM estimate |" in text
    ref, note = load_paper_reference(str(tmp_path / "missing.json"))
    assert ref is None and "not found" in note
