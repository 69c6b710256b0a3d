"""Algorithm 3's fidelity to the paper and the authors' code (numahha/wmopo, experiments.md [E0]):
alpha = 0 keeps the ERM model (no E-step), penalised offline rows in SAC minibatches, uniform actions
before learning_starts in the first M-step, both b_hat formulas with the penalty's size in the
summary, and penalised and unpenalised simulated returns in the Fig. 2 curves."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme import models as wmodels
from wme import ratio as wratio
from wme import rollout as wrollout
from wme.agents.sac import init_state, load_policy, make_policy
from wme.algorithms import optimization as O
from wme.algorithms.optimization import estep as OE
from wme.algorithms.optimization import loop as OL
from wme.algorithms.optimization import mstep as OM
from wme.algorithms.optimization import penalty as OP
from wme.algorithms.optimization import returns as ORt
from wme.rollout import uniform_start_sampler
from wme.data import load
from wme.envs.termination import get_termination_fn
from wme.models import error_model as E

SEED = 1
ALPHAS = (0.0, 0.2)
HOPPER = get_termination_fn("hopper")


def _cfg(alpha, **kw):
    return O.optimization_preset("smoke", alpha=alpha, mstep_steps=60, eval_interval=30, learning_starts=10, **kw)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _same(a, b):
    la, lb = _leaves(a), _leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


@pytest.fixture(scope="module")
def runs(smoke_cache, tmp_path_factory):
    """Two smoke runs (alpha 0 and 0.2) of 2 x 60 M-step iterations, with the simulations, ratio fits,
    model fits, c_hat fits and the M-steps' uniform_warmup flag counted / recorded."""
    mp = pytest.MonkeyPatch()
    mp.setenv("WME_DATA_DIR", str(smoke_cache[0]))
    calls = {}

    def counting(module, name, tag, record=None):
        orig = getattr(module, name)

        def wrapped(*args, **kwargs):
            calls[tag] = calls.get(tag, 0) + 1
            if record is not None:
                calls.setdefault(record, []).append(kwargs.get("uniform_warmup"))
            return orig(*args, **kwargs)

        mp.setattr(module, name, wrapped)

    counting(OE, "simulate_sac_state_actions", "simulate")
    counting(wratio, "fit", "ratio_fit")
    counting(wmodels, "fit", "model_fit")
    counting(E, "fit_error_model", "error_fit")
    counting(OL, "m_step", "m_step", record="uniform_warmup")
    out = {"data": load("hopper-medium")}
    try:
        for alpha in ALPHAS:
            calls.clear()
            d = tmp_path_factory.mktemp(f"fidelity_alpha{alpha}")
            res = O.optimize(SEED, "hopper-medium", None, _cfg(alpha), out_dir=str(d), progress=False)
            out[alpha] = {"dir": d, "res": res, "calls": dict(calls)}
    finally:
        mp.undo()
    return out


def _stage(d, i):
    return json.loads((d / f"iter{i}" / "stage" / "stage.json").read_text())


# ------------------------------------------------------------------------------ 1. alpha = 0 keeps the ERM model


def test_alpha_zero_skips_the_estep_and_keeps_the_erm_model(runs):
    d0, d2 = runs[0.0]["dir"], runs[0.2]["dir"]
    c0, c2 = runs[0.0]["calls"], runs[0.2]["calls"]
    # alpha = 0: the ERM fit is the only model fit, c_hat is fitted once, and nothing is simulated / no ratio fitted
    assert c0.get("simulate", 0) == 0 and c0.get("ratio_fit", 0) == 0
    assert c0["model_fit"] == 1 and c0["error_fit"] == 1
    # alpha > 0: E-step simulation + ratio fit, and again for the weights of b_hat (recompute_weights); a re-fit
    assert c2["simulate"] == 2 and c2["ratio_fit"] == 2 and c2["model_fit"] == 2 and c2["error_fit"] == 2
    # the model (and c_hat) after the alpha = 0 E-step are bit-identical to the ERM stage's
    m_erm = wmodels.load_model(str(d0 / "iter0" / "stage" / "model"))
    assert _same(wmodels.load_model(str(d0 / "iter1" / "stage" / "model")).params, m_erm.params)
    assert _same(E.load_error_model(str(d0 / "iter1" / "stage" / "error_model")),
                 E.load_error_model(str(d0 / "iter0" / "stage" / "error_model")))
    # the alpha = 0.2 run starts from the same ERM model (iteration 0 does not depend on alpha) and re-fits it
    assert _same(wmodels.load_model(str(d2 / "iter0" / "stage" / "model")).params, m_erm.params)
    assert not _same(wmodels.load_model(str(d2 / "iter1" / "stage" / "model")).params, m_erm.params)
    s0, s2 = _stage(d0, 1), _stage(d2, 1)
    assert s0["estep_skipped"] is True and "fit" not in s0 and s0["estep_weights"]["num_sim_samples"] == 0
    assert s0["error_model"] == {"kept_from_iteration": 0}
    assert s2["estep_skipped"] is False and s2["fit"]["epochs"] >= 1
    assert not (d0 / "iter1" / "stage" / "ratio.msgpack").exists()
    assert (d2 / "iter1" / "stage" / "ratio.msgpack").is_file()
    assert np.all(np.load(d0 / "iter1" / "stage" / "weights.npy") == 1.0)
    assert np.all(np.load(d0 / "iter1" / "stage" / "bhat_weights.npy") == 1.0)
    # the same model, c_hat and unit weights: the alpha = 0 model stage repeats iteration 0's numbers
    s00 = _stage(d0, 0)
    for k in ("h_min", "b_hat", "penalty_coef", "penalty_relative"):
        assert s0[k] == s00[k], k


def test_e_step_with_alpha_zero_returns_its_input_model(runs):
    data = runs["data"]
    d = runs[0.0]["dir"]
    model = wmodels.load_model(str(d / "iter0" / "stage" / "model"))
    _, spec, actor, _ = load_policy(str(d / "iter0" / "mstep" / "policy"))
    sentinel = object()
    res = O.e_step(jax.random.PRNGKey(3), model, actor, spec, data, data.initial_observations, _cfg(0.0),
                   termination_fn=HOPPER, ratio_init=sentinel)
    assert res.skipped and res.model is model and res.ratio is sentinel and res.history is None
    assert res.weights.shape == (data.size,) and np.all(res.weights == 1.0) and res.info["ess_fraction"] == 1.0


# ------------------------------------------------------------------------------ 2. penalised offline rows


def _sampled_offline_rows(batch, data, n_real):
    """Row index in ``data`` of each of the batch's first n_real rows (matched by observation and action)."""
    obs, act = np.asarray(batch["observations"])[:n_real], np.asarray(batch["actions"])[:n_real]
    idx = []
    for o, a in zip(obs, act):
        hit = np.flatnonzero(np.all(data.observations == o, axis=1) & np.all(data.actions == a, axis=1))
        assert hit.size == 1
        idx.append(int(hit[0]))
    return np.asarray(idx)


@pytest.mark.parametrize("penalise", [True, False])
def test_offline_rows_in_sac_minibatches_carry_the_penalised_reward(runs, penalise):
    data = runs["data"]
    d = runs[0.2]["dir"]
    stage = _stage(d, 1)
    model = wmodels.load_model(str(d / "iter1" / "stage" / "model"))
    em = E.load_error_model(str(d / "iter1" / "stage" / "error_model"))
    cfg = _cfg(0.2, penalise_offline_rows=penalise)
    assert O.optimization_preset("smoke").penalise_offline_rows and O.OptimizationConfig().penalise_offline_rows
    coef, clip = 50.0 * stage["penalty_coef"], 0.5 * float(np.abs(data.rewards).max())  # large: the clip bites
    inp = OM.mstep_inputs(model, em, coef, data, cfg, reward_clip=clip)
    # a minibatch as the jitted M-step draws it: n_real offline rows, then model-buffer rows
    n_real, n_model = 32, 32
    buf = {k: jnp.zeros((8,) + v.shape[1:], v.dtype) for k, v in inp.data.items()}
    batch = OM._sample_batch(jax.random.PRNGKey(5), inp.data, buf, jnp.int32(8), n_real, n_model)
    idx = _sampled_offline_rows(batch, data, n_real)
    got = np.asarray(batch["rewards"])[:n_real]
    r = data.rewards.astype(np.float64)[idx]
    if penalise:
        nll = E.dataset_nll(model, data).astype(np.float64)[idx]
        h_min = float(em.h_min)
        assert h_min == pytest.approx(stage["h_min"], rel=1e-6)
        want = np.clip(r - coef * (nll - h_min), -clip, clip).astype(np.float32)
        np.testing.assert_array_equal(got, want)
        assert np.all(got <= data.rewards[idx]) and np.any(got < data.rewards[idx])
    else:
        np.testing.assert_array_equal(got, data.rewards[idx])
    np.testing.assert_array_equal(np.asarray(batch["rewards"])[n_real:], 0.0)  # the (zero) buffer rows


def test_offline_rewards_formula():
    got = OP.offline_rewards([1.0, 2.0, -3.0, 0.5], [1.0, 3.0, 11.0, 101.0], coef=0.5, h_min=1.0, reward_clip=4.0)
    # r - 0.5 (nll - 1) = [1, 1, -8, -49.5] -> clip +-4
    np.testing.assert_array_equal(got, np.float32([1.0, 1.0, -4.0, -4.0]))
    assert got.dtype == np.float32


# ------------------------------------------------------------------------- 3. uniform actions before learning_starts


def test_first_mstep_acts_uniformly_before_learning_starts(runs, monkeypatch):
    data = runs["data"]
    d = runs[0.0]["dir"]
    # optimize: uniform warm-up for the first M-step only (the second continues from the first policy)
    assert runs[0.0]["calls"]["uniform_warmup"] == [True, False]
    model = wmodels.load_model(str(d / "iter0" / "stage" / "model"))
    em = E.load_error_model(str(d / "iter0" / "stage" / "error_model"))
    _, spec, _, _ = load_policy(str(d / "iter0" / "mstep" / "policy"))
    const = np.float32(0.3)

    def constant_policy(spec_, params, deterministic=False):  # the "SAC policy" of the rollouts: a sentinel
        return lambda obs, key: jnp.full((obs.shape[0], spec_.action_dim), const, jnp.float32)

    monkeypatch.setattr(OM, "make_policy", constant_policy)
    OM._chunk_fn.cache_clear()
    ls = 20
    cfg = O.optimization_preset("smoke", mstep_steps=2 * ls, eval_interval=ls, learning_starts=ls, num_envs=4)
    low, high = np.asarray(spec.action_low, np.float32), np.asarray(spec.action_high, np.float32)
    try:
        for warm in (True, False):
            sizes, acts = [], []

            def on_chunk(carry, curve):
                sizes.append(int(carry.size))
                acts.append(np.asarray(carry.buffer["actions"]))

            OM.m_step(jax.random.PRNGKey(2), init_state(jax.random.PRNGKey(0), spec), spec, model, em, 1e-3, data,
                      None, cfg, termination_fn=HOPPER, reward_clip=10 * float(np.abs(data.rewards).max()),
                      on_chunk=on_chunk, uniform_warmup=warm)
            before, after = acts[0][:sizes[0]], acts[1][sizes[0]:sizes[1]]
            assert before.shape[0] >= 20 and after.shape[0] >= 1
            np.testing.assert_array_equal(after, const)  # after learning_starts: the policy acts
            if warm:  # before: uniform draws in the action box, never the policy's action
                assert np.all((before >= low) & (before < high)) and not np.any(before == const)
                assert np.all(np.abs(before.mean(axis=0) - (low + high) / 2) < 0.25 * (high - low))
                assert np.all(np.abs(before.std(axis=0) - (high - low) / np.sqrt(12)) < 0.1 * (high - low))
            else:
                np.testing.assert_array_equal(before, const)
    finally:
        OM._chunk_fn.cache_clear()  # the patched policy is compiled into these programs


# ------------------------------------------------------------------------------ 4. b_hat formulas, penalty size


def test_bhat_formulas_by_hand():
    nll = np.array([1.0, 2.0, 4.0])
    # paper: B' / (2 sqrt(mean(nll) - min)) = 0.01 / (2 sqrt(7/3 - 1)) = 0.005 sqrt(3) / 2
    assert OP.b_hat_paper(0.01, nll) == pytest.approx(0.005 * np.sqrt(3.0) / 2.0, rel=1e-12)
    # authors: 0.5 B' / (sum (nll - min))^(1/4) = 0.005 / 4^(1/4) = 0.005 / sqrt(2)
    assert OP.b_hat_authors(0.01, nll) == pytest.approx(0.005 / np.sqrt(2.0), rel=1e-12)
    w = np.array([0.5, 1.0, 5.0])
    # weighted: sum w (nll - 1) = 0 + 1 + 15 = 16 -> 0.005 / 2; L = (0.5 + 2 + 20) / 3 = 7.5 -> 0.01 / (2 sqrt(6.5))
    assert OP.b_hat_authors(0.01, nll, w) == pytest.approx(0.0025, rel=1e-12)
    assert OP.b_hat_paper(0.01, nll, w) == pytest.approx(0.01 / (2.0 * np.sqrt(6.5)), rel=1e-12)
    assert OP.penalty_scale("authors", 0.01, nll, w) == OP.b_hat_authors(0.01, nll, w)
    assert OP.penalty_scale("paper", 0.01, nll, w) == OP.b_hat_paper(0.01, nll, w)
    assert OP.b_hat_authors(0.0, nll) == 0.0
    with pytest.raises(ValueError, match="penalty formula"):
        OP.penalty_scale("mopo", 0.01, nll)
    with pytest.raises(ValueError, match="B'"):
        OP.b_hat_authors(-1.0, nll)


def test_penalty_formula_setting_and_the_one_minus_gamma_factor():
    for preset in ("smoke", "cpu", "paper"):
        c = O.optimization_preset(preset)
        assert c.penalty_formula == "authors" and c.resolved_penalty_one_minus_gamma is False
    paper = O.OptimizationConfig(penalty_formula="paper")
    assert paper.resolved_penalty_one_minus_gamma is True
    assert O.OptimizationConfig(penalty_formula="paper", penalty_one_minus_gamma=False
                                ).resolved_penalty_one_minus_gamma is False
    with pytest.raises(ValueError, match="penalty_formula must be one of"):
        O.OptimizationConfig(penalty_formula="mopo")
    with pytest.raises(ValueError, match="without \\(1-gamma\\)"):
        O.OptimizationConfig(penalty_formula="authors", penalty_one_minus_gamma=True)
    assert O.penalty_coefficient(2.0, 0.995, paper.resolved_penalty_one_minus_gamma) == pytest.approx(0.01)
    assert O.penalty_coefficient(2.0, 0.995, O.OptimizationConfig().resolved_penalty_one_minus_gamma) == 2.0


def test_stages_and_summary_record_the_formula_and_the_penalty_size(runs):
    data = runs["data"]
    for alpha in ALPHAS:
        d = runs[alpha]["dir"]
        summary = json.loads((d / "summary.json").read_text())
        assert summary["penalty_formula"] == "authors" and summary["penalty_one_minus_gamma"] is False
        assert summary["penalise_offline_rows"] is True
        for i in range(2):
            stage = _stage(d, i)
            model = wmodels.load_model(str(d / f"iter{i}" / "stage" / "model"))
            nll = E.dataset_nll(model, data).astype(np.float64)
            w = np.ones(data.size) if i == 0 else np.load(d / f"iter{i}" / "stage" / "bhat_weights.npy")
            h_min = nll.min()
            b_auth = 0.5 * 0.01 / np.sum(w * (nll - h_min)) ** 0.25
            b_paper = 0.01 / (2 * np.sqrt(np.mean(w * nll) - h_min))
            assert stage["penalty_formula"] == "authors"
            assert stage["b_hat"] == stage["b_hat_authors"] == pytest.approx(b_auth, rel=1e-5)
            assert stage["b_hat_paper"] == pytest.approx(b_paper, rel=1e-4)
            assert stage["penalty_coef"] == stage["b_hat"]  # no (1 - gamma) with the authors' formula
            r = data.rewards.astype(np.float64)
            clip = stage["reward_clip"]
            pen = np.mean(np.abs(np.clip(r - stage["penalty_coef"] * (nll - h_min), -clip, clip) - r))
            assert stage["offline_penalty_mean"] == pytest.approx(pen, rel=1e-4)
            assert stage["reward_abs_mean"] == pytest.approx(np.mean(np.abs(r)), rel=1e-6)
            assert stage["penalty_relative"] == pytest.approx(pen / np.mean(np.abs(r)), rel=1e-4)
            assert stage["penalty_relative"] > 0
        assert summary["penalty_coef_per_iteration"] == [_stage(d, i)["penalty_coef"] for i in range(2)]
        assert summary["penalty_relative_per_iteration"] == [_stage(d, i)["penalty_relative"] for i in range(2)]
        assert summary["penalty_relative"] == summary["penalty_relative_per_iteration"][-1]
        assert summary["penalty_coef"] == summary["penalty_coef_per_iteration"][-1]


# ------------------------------------------------------------------------------ 5. penalised and unpenalised curves


def test_curves_record_penalised_and_unpenalised_simulated_returns(runs):
    for alpha in ALPHAS:
        d = runs[alpha]["dir"]
        cfg = _cfg(alpha)
        summary = json.loads((d / "summary.json").read_text())
        rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines() if x.strip()]
        mrows = [r for r in rows if r["stage"] == "mstep"]
        assert len(mrows) == 4
        for i, c in enumerate(summary["curves"]):
            stage = _stage(d, i)
            curve = json.loads((d / f"iter{i}" / "mstep" / "mstep.json").read_text())["curve"]
            assert c["simulated_penalized_return"] == [p["simulated_penalized_return"] for p in curve]
            assert c["simulated_return"] == [p["simulated_return"] for p in curve]
            # r_tilde <= r_hat + coef * log_eps per counted step (c_hat - h_min >= -log_eps)
            slack = stage["penalty_coef"] * cfg.error_model.log_eps * cfg.eval_max_episode_steps + 1e-3
            for p in curve:
                assert np.isfinite(p["simulated_penalized_return"])
                assert np.isfinite(p["simulated_penalized_return_std"])
                assert p["simulated_penalized_return"] <= p["simulated_return"] + slack
        for r in mrows:
            assert "simulated_penalized_return" in r and "simulated_return" in r
        assert (d / "fig2.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_simulated_evaluation_same_episodes_both_returns(runs):
    data = runs["data"]
    d = runs[0.0]["dir"]
    model = wmodels.load_model(str(d / "iter0" / "stage" / "model"))
    em = E.load_error_model(str(d / "iter0" / "stage" / "error_model"))
    _, spec, actor, _ = load_policy(str(d / "iter0" / "mstep" / "policy"))
    cfg = _cfg(0.0, sim_eval_episodes=4, eval_max_episode_steps=50)
    clip = 10 * float(np.abs(data.rewards).max())
    bounds = O.data_state_bounds(data, cfg)
    key = jax.random.PRNGKey(11)
    kw = dict(termination_fn=HOPPER, reward_clip=clip, state_bounds=bounds)
    zero = ORt.simulated_evaluation(key, model, actor, spec, data.initial_observations, cfg, error_model=em,
                                    coef=0.0, **kw)
    big = ORt.simulated_evaluation(key, model, actor, spec, data.initial_observations, cfg, error_model=em,
                                   coef=1.0, **kw)
    # the unpenalised returns are those of wme.rollout.discounted_returns on the same keys
    _, info = wrollout.discounted_returns(
        key, wmodels.make_step_fn(model), make_policy(spec, actor, deterministic=True),
        uniform_start_sampler(jnp.asarray(data.initial_observations, jnp.float32)), gamma=cfg.gamma,
        horizon=cfg.eval_max_episode_steps, num_episodes=cfg.sim_eval_episodes, termination_fn=HOPPER,
        max_abs_state=cfg.max_abs_state, max_abs_reward=clip, state_bounds=bounds)
    np.testing.assert_allclose(zero["returns"], np.asarray(info["undiscounted_returns"]), rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(zero["lengths"], np.asarray(info["lengths"]))
    np.testing.assert_array_equal(big["returns"], zero["returns"])
    # coef 0: r_tilde = clip(r_hat) = r_hat (a counted step has |r_hat| <= clip)
    np.testing.assert_array_equal(zero["penalized_returns"], zero["returns"])
    # coef 1: r_tilde = clip(r_hat - (c_hat - h_min)), below r_hat by the mean penalty at least log_eps away
    slack = cfg.error_model.log_eps * big["lengths"] + 1e-4
    assert np.all(big["penalized_returns"] <= big["returns"] + slack)
    assert np.all(big["penalized_returns"] < big["returns"] - 1e-3)
    plain = O.simulated_returns(key, model, actor, spec, data.initial_observations, cfg, **kw)
    np.testing.assert_array_equal(plain, zero["returns"])
