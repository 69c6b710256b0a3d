"""``wme.train`` (issue 15, item 7): Algorithm 3 from Python, the run ``wme train`` makes.

One smoke run on the session's smoke hopper-medium dataset (400 rows) is shared by the module; the
bad-input tests raise before any data is read, so they need no dataset.
"""

import dataclasses
import json

import jax
import numpy as np
import pytest

import wme
from wme.algorithms.optimization import OptimizationResult, optimization_preset
from wme.data import load
from _smoke import TRAIN_OVERRIDES

ALPHA = 0.2
OVERRIDES = dict(bprime=0.02, sac={"init_alpha": 0.1}, num_iterations=1, **TRAIN_OVERRIDES)
"""Overrides of the shared run: flat fields (one short EM iteration keeps the module fast) and a
nested one given as a dict over the preset's."""


@pytest.fixture(scope="module")
def trained(smoke_cache, tmp_path_factory):
    """(result of wme.train on the smoke preset, its run directory)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(smoke_cache[0]))
    out = tmp_path_factory.mktemp("api_train") / "run"
    try:
        res = wme.train("hopper-medium", ALPHA, preset="smoke", seed=3, out=out, progress=False, **OVERRIDES)
    finally:
        mp.undo()
    return res, out


def test_train_returns_the_summary_it_writes(trained):
    res, out = trained
    assert isinstance(res, OptimizationResult)
    written = json.loads((out / "summary.json").read_text())
    assert res.summary == written
    assert written["dataset"] == "hopper-medium" and written["task"] == "hopper"
    assert written["alpha"] == ALPHA and written["seed"] == 3 and written["bprime"] == 0.02
    assert np.isfinite(written["normalized_score"])
    for name in ("config.json", "metrics.jsonl", "fig2.png", "policy"):
        assert (out / name).exists(), name


def test_train_runs_the_preset_with_the_overrides(trained):
    res, out = trained
    base = optimization_preset("smoke")
    expected = optimization_preset("smoke", alpha=ALPHA, bprime=0.02, sac=dataclasses.replace(base.sac, init_alpha=0.1),
                                   num_iterations=1, **TRAIN_OVERRIDES)
    assert json.loads((out / "config.json").read_text())["config"] == expected.to_dict()


def test_train_result_has_a_policy_and_a_model(in_smoke_cache, trained):
    res, _ = trained
    data = load("hopper-medium")
    obs = np.asarray(data.observations[:5], np.float32)
    act = np.asarray(res.policy()(obs, jax.random.PRNGKey(0)))
    assert act.shape == (5, data.act_dim) and np.all(np.abs(act) <= 1.0)
    assert res.model is not None and res.error_model is not None and len(res.history) == 1


@pytest.mark.parametrize("kwargs,match", [
    (dict(alpha=-0.5), "alpha must be finite and >= 0"),
    (dict(alpha=float("nan")), "alpha must be finite and >= 0"),
    (dict(alpha="lots"), "alpha must be a number"),
    (dict(preset="gpu"), r"unknown preset 'gpu'; choose one of \['authors', 'cpu', 'paper', 'smoke'\]"),
    (dict(bogus=1, mstep_step=5), r"unknown OptimizationConfig field\(s\) \['bogus', 'mstep_step'\]; valid fields: "
                                  r"\[.*'mstep_steps'"),
    (dict(sac={"batchsize": 64}), r"unknown SACConfig field\(s\) \['batchsize'\] in sac=.*'batch_size'"),
    (dict(bprime={"x": 1}), "bprime is not a nested config"),
    (dict(gamma=1.0), r"gamma must be in \(0, 1\)"),
    (dict(num_iterations=0), "num_iterations must be a positive integer"),
    (dict(seed=1.5), "seed must be an integer"),
    (dict(task="ant"), r"unknown task 'ant'; choose one of \['halfcheetah', 'hopper', 'walker2d'\]"),
])
def test_bad_inputs_raise_before_any_data_is_read(kwargs, match):
    with pytest.raises(ValueError, match=match):
        wme.train("no-such-dataset-anywhere", **{"preset": "smoke", **kwargs})


def test_bad_dataset_type_raises():
    with pytest.raises(ValueError, match="dataset must be a wme.data.Dataset, a dataset name or a path, got int"):
        wme.train(3, preset="smoke")
