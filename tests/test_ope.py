"""OPE benchmark: DOPE metrics against hand-computed values, target-policy selection, the
wme.evaluate_policy API, one compilation per policy architecture, and a smoke run."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

import wme
from wme.bench import ope


def test_spearman_matches_hand_computed_values():
    assert ope.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert ope.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # ranks (0,1,2,3) vs (1,0,3,2): d = (1,1,1,1), rho = 1 - 6*4/(4*15) = 0.6
    assert ope.spearman([1, 2, 3, 4], [2, 1, 4, 3]) == pytest.approx(0.6)
    # ties share average ranks: a = (0, 1.5, 1.5, 3), b = (0, 1, 2, 3) -> Pearson of ranks
    a, b = np.array([0, 1.5, 1.5, 3]), np.arange(4.0)
    expected = np.corrcoef(a, b)[0, 1]
    assert ope.spearman([5, 7, 7, 9], [1, 2, 3, 4]) == pytest.approx(expected)
    assert ope.spearman([1, 1, 1], [1, 2, 3]) is None


def test_ope_metrics_exact():
    true = [0.0, 10.0, 20.0]
    est = [5.0, 30.0, 10.0]  # ranks the middle policy first
    m = ope.ope_metrics(est, true)
    assert m["abs_error"] == pytest.approx((5 + 20 + 10) / 3)
    assert m["abs_error_normalized"] == pytest.approx(35 / 3 / 20)
    assert m["median_abs_error"] == pytest.approx(10.0)
    assert m["regret_at_1_raw"] == pytest.approx(10.0)
    assert m["regret_at_1"] == pytest.approx(0.5)
    assert m["spearman"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="at least 2 policies"):
        ope.ope_metrics([1.0], [1.0])
    from wme.bench.ope.metrics import value_bounds

    assert value_bounds([-1.0, 0.5, 3.0], 0.9) == pytest.approx((-10.0, 30.0))
    assert value_bounds([1.0, 2.0], 0.9) == pytest.approx((0.0, 20.0))  # an episode may end at once: 0 inside
    assert value_bounds([-2.0, -1.0], 0.5) == pytest.approx((-4.0, 0.0))
    with pytest.raises(ValueError, match="finite rewards"):
        value_bounds([np.nan], 0.9)


def test_select_target_policies_spreads_over_ranks():
    index = [{"step": 10 * i, "eval_return": r, "name": f"c{i}"} for i, r in enumerate([5, 1, 9, 3, 7, 2, 8])]
    chosen = ope.select_target_policies(index, 3)
    assert [c["eval_return"] for c in chosen] == [1, 5, 9]
    assert len(ope.select_target_policies(index, 7)) == 7
    with pytest.raises(ValueError, match="8 target policies but the behaviour run has 7"):
        ope.select_target_policies(index, 8)


def test_subsample_episodes_keeps_whole_episodes():
    from wme.envs import generate_offline_dataset

    data = generate_offline_dataset(seed=0, num_episodes=10)  # 10 x 200 rows
    sub = ope.subsample_episodes(data, 650, seed=1)
    assert sub.size == 600 and sub.num_episodes == 3
    assert ope.subsample_episodes(data, None, seed=1) is data


def _toy_dataset():
    from wme.envs import generate_offline_dataset

    return generate_offline_dataset(seed=0, num_episodes=2)


def test_evaluate_policy_api_errors_and_erm_result():
    data = _toy_dataset()
    pol = lambda obs, key: jnp.zeros(obs.shape[:-1] + (1,))  # noqa: E731
    with pytest.raises(ValueError, match="unknown method 'dope'"):
        wme.evaluate_policy(data, pol, "dope")
    with pytest.raises(ValueError, match="must be a callable"):
        wme.evaluate_policy(data, 3, "erm")
    from wme import models

    small = models.mopo_model_config(num_members=1, num_elites=1, hidden_sizes=(200, 200), max_epochs=2)
    with pytest.raises(ValueError, match="known reward"):
        wme.evaluate_policy(data, pol, "full", model_config=small, horizon=10)
    out = wme.evaluate_policy(data, pol, "erm", horizon=20, eval_episodes=16,
                              model_config=models.mopo_model_config(num_members=2, num_elites=1, hidden_sizes=(16,),
                                                                    max_epochs=3))
    assert out.diagnostics["ess"] == 1.0 and out.diagnostics["max_weight"] == 1.0  # ERM: all weights one
    # the estimate is the model's discounted return: a plain Python loop over models.step (other keys,
    # the same start states) agrees within the Monte-Carlo error of both. Same model, no fit; without
    # the data-relative box (divergence_factor=None) no episode is cut, as in the loop.
    many = wme.evaluate_policy(data, pol, "erm", gamma=0.9, horizon=20, eval_episodes=512, divergence_factor=None,
                               erm_model=out.result.erm_model)
    assert many.diagnostics["diverged_fraction"] == 0.0
    mean, se = _direct_model_return(out.result.model, data, pol, gamma=0.9, horizon=20, episodes=512)
    assert many.standard_error > 0 and se > 0
    assert abs(many.estimate - mean) < 4 * np.hypot(many.standard_error, se), (many.estimate, mean, se)
    # ... and a loop with another discount (undiscounted, or the default 0.99) does not
    for other in (1.0, 0.99):
        m2, _ = _direct_model_return(out.result.model, data, pol, gamma=other, horizon=20, episodes=512)
        assert abs(many.estimate - m2) > 4 * np.hypot(many.standard_error, se), (other, many.estimate, m2)
    k = out.diagnostics["diverged_fraction"] * 16  # a whole number of the 16 episodes
    assert k == pytest.approx(round(k), abs=1e-6) and out.diagnostics["divergence_factor"] == 1.0
    assert json.dumps(out.to_dict())


def _direct_model_return(model, data, policy, *, gamma, horizon, episodes, seed=12345):
    """Mean and standard error of sum_{t<horizon} gamma^t r_t in the model, by a Python loop over
    wme.models.step from uniformly drawn episode starts of ``data`` (no termination, no divergence cut)."""
    from wme import models

    starts = np.asarray(data.initial_observations)
    s = jnp.asarray(starts[np.random.default_rng(seed).integers(0, len(starts), episodes)])
    key = jax.random.PRNGKey(seed)
    total = np.zeros(episodes)
    for t in range(horizon):
        key, k_pol, k_step = jax.random.split(key, 3)
        s, r = models.step(model, s, policy(s, k_pol), k_step)
        total += gamma**t * np.asarray(r, np.float64)
    return float(total.mean()), float(total.std(ddof=1) / np.sqrt(episodes))


def test_sac_checkpoints_share_one_compilation():
    from wme import models
    from wme import rollout as wrollout
    from wme.agents.sac import SACConfig, init_state, make_policy, make_spec
    from wme.agents.sac.agent import policy_apply_fn
    from wme.algorithms import model_rollouts as ev
    from wme.api import initial_state_sampler
    from wme.types import ParametricPolicy

    data = _toy_dataset()
    spec = make_spec(data.obs_dim, [-2.5], [2.5], SACConfig(hidden_sizes=(8,)))
    cfg = models.mopo_model_config(num_members=1, num_elites=1, hidden_sizes=(8,), max_epochs=2)
    model, _ = models.fit(jax.random.PRNGKey(0), data, cfg)
    init_fn = initial_state_sampler(data)
    kw = dict(gamma=0.9, horizon=7, num_episodes=5)
    pols = [make_policy(spec, init_state(jax.random.PRNGKey(i), spec).actor_params) for i in range(3)]
    # checkpoints of one architecture share one cached apply function: the static part of the jit key
    assert pols[1].apply is pols[0].apply is policy_apply_fn(spec, False)
    # count traces: a Python side effect in the policy runs only while jax traces (= compiles) anew
    traces = []
    sac_apply = pols[0].apply

    def counting_apply(params, obs, key):
        traces.append(obs.shape)
        return sac_apply(params, obs, key)

    pols = [ParametricPolicy(counting_apply, p.params) for p in pols]
    ev.model_return(model, jax.random.PRNGKey(0), pols[0], init_fn, **kw)
    first = len(traces)
    assert first >= 1  # the policy was traced (were it called eagerly, every call would add to traces)
    vals = [ev.model_return(model, jax.random.PRNGKey(0), p, init_fn, **kw)[0] for p in pols[1:]]
    assert len(traces) == first  # no new trace for new parameters
    assert vals[0] != vals[1]  # but the parameters do reach the rollout
    # nor for another dataset's divergence box or another max_abs_state (traced, not static)
    for f in (1.0, 3.0):
        box = wrollout.divergence_bounds(data.observations[: 50 * int(f)], f)
        ev.model_return(model, jax.random.PRNGKey(0), pols[0], init_fn, state_bounds=box, max_abs_state=1e3 * f, **kw)
    assert len(traces) == first


@pytest.mark.slow
def test_ope_smoke_benchmark(tmp_path, in_smoke_cache):
    cfg = ope.ope_preset("smoke")
    summary = ope.run_ope_benchmark(cfg, str(tmp_path / "out"), progress=False, command="test")
    d = summary["datasets"]["hopper-medium"]
    assert len(d["true_returns"]) == cfg.num_policies
    assert set(d["methods"]) == {"erm", "simplified_alpha0.2", "simplified_alpha1", "fqe"}
    tru = np.asarray(d["true_returns"], np.float64)
    span = tru.max() - tru.min()
    assert span > 0
    for m in d["methods"].values():
        est = np.asarray(m["estimates"], np.float64)
        assert est.shape == (len(cfg.seeds), cfg.num_policies)
        # the DOPE metrics recomputed here with numpy / scipy (not ope_metrics): per seed, then mean / std
        abs_err = np.abs(est - tru[None]).mean(axis=1)
        regret = (tru.max() - tru[np.argmax(est, axis=1)]) / span
        rho = np.array([scipy.stats.spearmanr(e, tru)[0] for e in est])
        med_err = np.median(np.abs(est - tru[None]), axis=1)
        for k, v in (("abs_error", abs_err), ("abs_error_normalized", abs_err / span), ("regret_at_1", regret),
                     ("spearman", rho), ("median_abs_error", med_err)):
            assert m[k]["n"] == len(cfg.seeds), k
            assert m[k]["mean"] == pytest.approx(v.mean(), rel=1e-9, abs=1e-12), k
            assert m[k]["std"] == pytest.approx(v.std(), rel=1e-9, abs=1e-12), k
        assert m["seconds"]["n"] == len(cfg.seeds) and m["seconds"]["mean"] > 0
    cells = [json.loads((tmp_path / "out" / "partial" / f"hopper-medium_seed{s}.json").read_text()) for s in cfg.seeds]
    for name, m in d["methods"].items():
        if name == "fqe":  # no model episodes
            assert m["diverged_fraction"]["mean"] is None
            # estimates beyond [min r, max r] / (1 - gamma) of each seed's subsample, counted
            recs = [json.loads(p.read_text()) for p in sorted((tmp_path / "out" / "partial").glob("fqe_*.json"))]
            assert m["outside_value_bounds"]["of"] == len(recs) == len(cfg.seeds) * cfg.num_policies
            # ... recounted here: each seed's subsample (the rows FQE saw), its bounds by hand
            from wme.data import load

            outside = 0
            for s, est_s in zip(cfg.seeds, m["estimates"]):
                r = ope.subsample_episodes(load("hopper-medium"), cfg.max_transitions, s).rewards
                lo, hi = min(0.0, float(r.min())) / (1 - cfg.gamma), max(0.0, float(r.max())) / (1 - cfg.gamma)
                outside += sum(not lo <= e <= hi for e in est_s)
            assert m["outside_value_bounds"]["count"] == outside
        else:
            # per seed the mean over the target policies of each estimate's diverged fraction, then over seeds
            per_seed = [np.mean([dg["diverged_fraction"] for dg in c["diagnostics"][name]]) for c in cells]
            assert [p["diverged_fraction"] for p in m["per_seed"]] == pytest.approx(per_seed)
            assert m["diverged_fraction"]["mean"] == pytest.approx(np.mean(per_seed))
    for f in ("summary.json", "report.md", "scatter.png"):
        assert (tmp_path / "out" / f).is_file()
    # resumable: a second run reads the partial results and gives the same summary
    again = ope.run_ope_benchmark(cfg, str(tmp_path / "out"), progress=False, command="test")
    assert again["datasets"]["hopper-medium"]["methods"]["erm"]["estimates"] == d["methods"]["erm"]["estimates"]
    with pytest.raises(ValueError, match="another OPE configuration"):
        ope.run_ope_benchmark(ope.ope_preset("smoke", horizon=50), str(tmp_path / "out"), progress=False)


def test_divergence_bound_ends_model_episodes():
    """The default data-relative rule (divergence_factor 1.0, OPEConfig -> EvaluationConfig) ends
    model episodes without further reward. A model that moves every state by +100 per step leaves
    the data's box (theta in [-12.6, 12.6] -> [-37.7, 37.7]; omega about [-15, 14] -> [-44, 43]) on
    its first step: every episode diverges, nothing is counted (estimate exactly 0), the diverged
    fraction 1.0 is in the diagnostics and a warning names it. Under the old rule (factor None:
    |s| > 1e10) or a factor of 1000 (a box of +-2.5e4, beyond the |s| < 6e3 these 20 steps reach) the
    same episodes run to the end."""
    from wme import models
    from wme.data.normalizer import Normalizer

    data = _toy_dataset()
    pol = lambda obs, key: jnp.zeros(obs.shape[:-1] + (1,))  # noqa: E731
    cfg = models.mopo_model_config(num_members=2, num_elites=1, hidden_sizes=(16,), max_epochs=3)
    kw = dict(horizon=20, eval_episodes=8, model_config=cfg)
    free = wme.evaluate_policy(data, pol, "erm", **kw)
    tn = free.result.erm_model.target_norm  # targets (r, s' - s): shift the predicted delta by +100
    blown = free.result.erm_model.replace(target_norm=Normalizer(mean=tn.mean.at[1:].add(100.0), std=tn.std))
    with pytest.warns(RuntimeWarning, match=r"100\.0% of the 8 model episodes of the erm estimate diverged.*"
                                            r"factor=1 .*EvaluationConfig\.divergence_factor"):
        bounded = wme.evaluate_policy(data, pol, "erm", erm_model=blown, **kw)
    assert bounded.estimate == 0.0 and bounded.standard_error == 0.0
    assert bounded.diagnostics["diverged_fraction"] == 1.0
    assert bounded.diagnostics["history"][0]["diverged_fraction"] == 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # nothing diverges: no warning
        old = wme.evaluate_policy(data, pol, "erm", erm_model=blown, divergence_factor=None, **kw)
        wide = wme.evaluate_policy(data, pol, "erm", erm_model=blown, divergence_factor=1e3, **kw)
    assert old.diagnostics["diverged_fraction"] == wide.diagnostics["diverged_fraction"] == 0.0
    assert old.estimate != 0.0 and wide.estimate == old.estimate  # same episodes, none cut
    # the hard |s| bound still applies on top of the box
    with pytest.warns(RuntimeWarning, match="100.0% of the 8 model episodes"):
        tiny = wme.evaluate_policy(data, pol, "erm", erm_model=free.result.erm_model, max_abs_state=1e-6, **kw)
    assert tiny.estimate == 0.0 and tiny.diagnostics["diverged_fraction"] == 1.0
    assert ope.OPEConfig().divergence_factor == 1.0
    assert ope.ope_preset("cpu", divergence_factor=10.0).divergence_factor == 10.0


def test_ope_summary_diverged_fraction_and_factor_check(tmp_path):
    rec = {"diagnostics": {"erm": [{"diverged_fraction": 0.0}, {"diverged_fraction": 0.5}],
                           "simplified_alpha1": [{"standard_error": 1.0}]}}  # a record from before the count
    assert ope._diverged_mean(rec, "erm") == 0.25
    assert ope._diverged_mean(rec, "simplified_alpha1") is None
    with pytest.raises(ValueError, match="divergence_factor must be a finite number >= 0 or None"):
        ope.run_ope_benchmark(ope.ope_preset("smoke", divergence_factor=-1.0), str(tmp_path), progress=False)
    from wme.cli import main

    assert main(["bench", "ope", "--divergence-factor", "abc", "--out", str(tmp_path)]) == 2


def test_paired_difference_and_the_goal_against_fqe_by_hand():
    from wme.bench.stats import paired_difference

    d = paired_difference([1.0, 2.0, 4.0], [0.0, 0.0, 1.0])  # d = 1, 2, 3: mean 2, std 1, t_{0.975, 2} = 4.3027
    assert d["mean"] == 2.0 and d["std"] == pytest.approx(1.0) and d["n"] == 3
    assert d["ci"] == pytest.approx([2 - 4.302653 / 3 ** 0.5, 2 + 4.302653 / 3 ** 0.5], rel=1e-6)
    assert paired_difference([1.0, None], [0.0, 2.0])["ci"] is None  # one pair left
    with pytest.raises(ValueError, match="equal lengths"):
        paired_difference([1.0], [1.0, 2.0])

    def method(errs, rhos):
        return {"abs_error": {"mean": float(np.mean(errs))}, "spearman": {"mean": float(np.mean(rhos))},
                "per_seed": [{"abs_error": e, "spearman": r} for e, r in zip(errs, rhos)]}

    ds = {"methods": {"erm": method([5, 5], [0.1, 0.1]), "simplified_alpha0.2": method([4, 6], [0.5, 0.7]),
                      "simplified_alpha1": method([3, 4], [0.2, 0.4]), "fqe": method([4, 5], [0.4, 0.2])}}
    vs = ope.versus_fqe(ds)
    assert vs["best_weighted"] == "simplified_alpha1"  # mean error 3.5 < 5.0
    assert set(vs["per_alpha"]) == {"simplified_alpha0.2", "simplified_alpha1"}
    assert vs["per_alpha"]["simplified_alpha0.2"]["higher_spearman"]  # 0.6 > 0.3
    assert vs["abs_error"]["per_seed"] == [-1.0, -1.0] and vs["spearman"]["per_seed"] == pytest.approx([-0.2, 0.2])
    assert vs["lower_abs_error"] and not vs["higher_spearman"] and not vs["goal_met"]  # 0.3 vs 0.3: not higher
    assert ope.versus_fqe({"methods": {"erm": method([1, 1], [0, 0])}}) is None


def test_shipped_policy_set_in_the_runner_and_true_returns_to_the_se_rule(tmp_path, monkeypatch):
    """The cpu preset's targets are the shipped 11 (or K of them spread over their values); true returns get
    more episodes (doubling, from seed 123456 + the episodes already run) until SE <= 2 % of the range."""
    from wme.bench.ope import cells

    runner = cells._Runner(ope.ope_preset("cpu"), tmp_path, progress=False)
    pols = runner.policies({"task": "hopper"})
    assert len(pols) == 11 and {p["source"] for p in pols} == {"shipped"}
    five = cells._Runner(ope.ope_preset("cpu", num_policies=5), tmp_path / "b", progress=False).policies({"task": "hopper"})
    assert len(five) == 5 and five[0]["name"] == pols[0]["name"] and five[-1]["name"] == pols[-1]["name"]

    calls = []

    def fake_returns(env_id, policy, episodes, seed, gamma, max_episode_steps):
        calls.append((policy, episodes, seed))
        rng = np.random.default_rng(seed)  # policy "a": value 0, sd 1; "b": 100, sd 30; "c": 50, sd 0
        mu, sd = {"a": (0.0, 1.0), "b": (100.0, 30.0), "c": (50.0, 0.0)}[policy]
        d = mu + sd * rng.standard_normal(episodes)
        return {"discounted_returns": d.tolist(), "returns": d.tolist(), "discounted_mean": float(d.mean())}

    monkeypatch.setattr("wme.eval.evaluate_policy_returns", fake_returns)
    monkeypatch.setattr("wme.agents.sac.load_policy", lambda path, deterministic: (path, None))
    runner.cfg = ope.ope_preset("cpu", true_episodes=4, max_true_episodes=64)
    fake = [{"name": n, "step": 0, "path": n} for n in ("a", "b", "c")]
    with pytest.warns(RuntimeWarning, match=r"\['b'\] still have a standard error above 0.02 x the range after 64"):
        recs = runner.true_returns("hopper-medium", "hopper", fake)
    # b (sd 30, range about 100): SE 30 / sqrt(n) <= 2 -> n >= 225 > 64: doubled 4 -> 8 -> 16 -> 32 -> 64, then a warning
    assert [r["episodes"] for r in recs] == [4, 64, 4]
    b_calls = [(e, s) for p, e, s in calls if p == "b"]
    assert b_calls == [(4, 123456), (4, 123460), (8, 123464), (16, 123472), (32, 123488)]
    with pytest.warns(RuntimeWarning, match="still have a standard error above"):
        again = runner.true_returns("hopper-medium", "hopper", fake)  # cached: no new episodes
    assert [r["episodes"] for r in again] == [4, 64, 4] and len(calls) == 7
