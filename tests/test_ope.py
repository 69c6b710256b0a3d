"""OPE benchmark: DOPE metrics against hand-computed values, target-policy selection, the
wme.evaluate_policy API, one compilation per policy architecture, and a smoke run."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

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
    assert m["regret_at_1_raw"] == pytest.approx(10.0)
    assert m["regret_at_1"] == pytest.approx(0.5)
    assert m["spearman"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="at least 2 policies"):
        ope.ope_metrics([1.0], [1.0])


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
    assert np.isfinite(out.estimate) and out.standard_error >= 0
    assert out.diagnostics["ess"] == pytest.approx(1.0)  # ERM: all weights one
    assert json.dumps(out.to_dict())


def test_sac_checkpoints_share_one_compilation():
    from wme import models
    from wme.agents.sac import SACConfig, init_state, make_policy, make_spec
    from wme.algorithms import evaluation as ev

    data = _toy_dataset()
    spec = make_spec(data.obs_dim, [-2.5], [2.5], SACConfig(hidden_sizes=(8,)))
    cfg = models.mopo_model_config(num_members=1, num_elites=1, hidden_sizes=(8,), max_epochs=2)
    model, _ = models.fit(jax.random.PRNGKey(0), data, cfg)
    init_fn = wme.api.initial_state_sampler(data)
    kw = dict(gamma=0.9, horizon=7, num_episodes=5)
    pols = [make_policy(spec, init_state(jax.random.PRNGKey(i), spec).actor_params) for i in range(3)]
    ev.model_return(model, jax.random.PRNGKey(0), pols[0], init_fn, **kw)
    size = ev._mc_returns_jit._cache_size()
    vals = [ev.model_return(model, jax.random.PRNGKey(0), p, init_fn, **kw)[0] for p in pols[1:]]
    assert ev._mc_returns_jit._cache_size() == size  # no new compilation for new parameters
    assert vals[0] != vals[1]  # but the parameters do reach the rollout


@pytest.mark.slow
def test_ope_smoke_benchmark(tmp_path, in_smoke_cache):
    cfg = ope.ope_preset("smoke")
    summary = ope.run_ope_benchmark(cfg, str(tmp_path / "out"), progress=False, command="test")
    d = summary["datasets"]["hopper-medium"]
    assert len(d["true_returns"]) == cfg.num_policies
    assert set(d["methods"]) == {"erm", "simplified_alpha0.2", "simplified_alpha1"}
    for m in d["methods"].values():
        for k in ("abs_error", "abs_error_normalized", "spearman", "regret_at_1"):
            assert k in m
        assert np.asarray(m["estimates"]).shape == (len(cfg.seeds), cfg.num_policies)
        again = ope.ope_metrics(m["estimates"][0], d["true_returns"])["abs_error"]
        assert m["abs_error"]["mean"] == pytest.approx(again)
    for f in ("summary.json", "report.md", "scatter.png"):
        assert (tmp_path / "out" / f).is_file()
    # resumable: a second run reads the partial results and gives the same summary
    again = ope.run_ope_benchmark(cfg, str(tmp_path / "out"), progress=False, command="test")
    assert again["datasets"]["hopper-medium"]["methods"]["erm"]["estimates"] == d["methods"]["erm"]["estimates"]
    with pytest.raises(ValueError, match="another OPE configuration"):
        ope.run_ope_benchmark(ope.ope_preset("smoke", horizon=50), str(tmp_path / "out"), progress=False)


def test_divergence_bound_ends_model_episodes():
    """A state bound (OPEConfig.divergence_factor -> EvaluationConfig.max_abs_state) ends model
    episodes without further reward: with a bound below every state the estimate is exactly 0."""
    from wme import models

    data = _toy_dataset()
    pol = lambda obs, key: jnp.zeros(obs.shape[:-1] + (1,))  # noqa: E731
    cfg = models.mopo_model_config(num_members=2, num_elites=1, hidden_sizes=(16,), max_epochs=3)
    free = wme.evaluate_policy(data, pol, "erm", horizon=20, eval_episodes=8, model_config=cfg)
    bounded = wme.evaluate_policy(data, pol, "erm", horizon=20, eval_episodes=8, model_config=cfg,
                                  erm_model=free.result.erm_model, max_abs_state=1e-6)
    assert free.estimate != 0.0
    assert bounded.estimate == 0.0
    assert ope.ope_preset("cpu", divergence_factor=10.0).divergence_factor == 10.0
