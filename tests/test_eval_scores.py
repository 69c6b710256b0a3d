"""Normalised scores against the package's D4RL reference file, and real-environment evaluation."""

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from wme.eval import REFERENCE_RETURNS, evaluate_policy_returns, normalized_score, task_of

import wme.eval.scores as _scores

IN_REPO = Path(_scores.__file__).with_name("reference")


def test_reference_returns_match_the_packaged_data_files():
    ref = json.loads((IN_REPO / "d4rl_reference_scores.json").read_text())
    assert set(REFERENCE_RETURNS) == {k for k in ref if not k.startswith("_")} == {"halfcheetah", "hopper", "walker2d"}
    for task, r in REFERENCE_RETURNS.items():
        assert r["random"] == ref[task]["min"] and r["expert"] == ref[task]["max"]
        assert r["random"] < r["expert"]


@pytest.mark.parametrize("task", sorted(REFERENCE_RETURNS))
def test_normalized_score_endpoints_and_linearity(task):
    r = REFERENCE_RETURNS[task]
    assert normalized_score(task, r["random"]) == pytest.approx(0.0, abs=1e-9)
    assert normalized_score(f"{task}-medium-replay", r["expert"]) == pytest.approx(100.0)
    mid = 0.5 * (r["random"] + r["expert"])
    np.testing.assert_allclose(normalized_score(task, np.array([mid, r["expert"]])), [50.0, 100.0])


def test_unknown_task():
    with pytest.raises(ValueError, match="no D4RL reference returns for 'ant'"):
        task_of("ant")


def test_evaluate_policy_returns_zero_torque_pendulum():
    out = evaluate_policy_returns("Pendulum-v1", lambda obs, key: jnp.zeros(1), episodes=3, seed=1,
                                  max_episode_steps=50, gamma=0.9)
    assert out["episodes"] == 3 and out["lengths"] == [50, 50, 50]
    assert out["mean"] == pytest.approx(np.mean(out["returns"]))
    assert all(d >= r for d, r in zip(out["discounted_returns"], out["returns"]))  # rewards <= 0
    assert "normalized_mean" not in out
