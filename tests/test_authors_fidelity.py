"""The settings that follow the authors' D4RL code (numahha/wmopo, d4rl_experiments/; docs/choices.md):
their patience rule, their weight-decay normalisation, the M-step restart, the elites of a reloaded model,
and the ``authors`` preset."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wme import models
from wme.early_stopping import TrainingLoop, fit_with_early_stopping


def authors_stop_epoch(scores: np.ndarray, patience: int, cap: int) -> int:
    """Epochs run by the authors' loop (model_dyna_nn_torch.py, ModelDynaNNEnsemble.train) on scores (T, E)."""
    best = np.full(scores.shape[1], 1e12)
    count = 0
    for i in range(cap):
        improved = False
        for e in range(scores.shape[1]):
            if scores[i, e] < best[e]:
                best[e] = scores[i, e]
                improved = True
                count = 0
        if not improved and i > patience:
            count += 1
        if count >= patience:
            return i + 1
    return cap


def _scripted_fit(scores, patience, cap, chunk):
    """fit_with_early_stopping with the authors' rule on a scripted score sequence: the parameter t counts
    epochs (one SGD step of -sum t per epoch), the score after epoch t is scores[t - 1]."""
    e = scores.shape[1]
    loop = TrainingLoop(loss=lambda p, d, b: (-jnp.sum(p["t"]), p["t"]),
                        score=lambda p, d: d[p["t"].astype(jnp.int32) - 1, jnp.arange(e)],
                        draw=lambda key, d: (key, jnp.zeros((1,))), optimizer=optax.sgd(1.0))
    return fit_with_early_stopping(loop, {"t": jnp.zeros(e)}, jax.random.PRNGKey(0), jnp.asarray(scores),
                                   max_epochs=cap, patience=patience, epochs_per_chunk=chunk,
                                   init_score=jnp.full((e,), jnp.inf), grace=patience + 1)


def test_authors_patience_rule_stops_at_the_authors_epoch():
    # improvements at epochs 1-3 only: epochs 4-6 (0-based 3-5) do not count, 7-11 do: stop after 11
    flat = np.array([[3.0, 3.0], [2.0, 2.5], [1.0, 2.4]] + [[1.0, 2.4]] * 40, np.float32)
    assert authors_stop_epoch(flat, 5, 100) == 11
    # member 1 improves at epoch 9: the counter restarts, stop after 9 + 5 = 14
    late = flat.copy()
    late[8:, 1] = 2.0
    assert authors_stop_epoch(late, 5, 100) == 14
    for scores, want in ((flat, 11), (late, 14)):
        for chunk in (1, 4, 50):
            r = _scripted_fit(scores, 5, 100, chunk)
            assert r.epochs == want and r.stopped_early
            np.testing.assert_array_equal(np.asarray(r.last_params["t"]), [want, want])  # the last parameters
    capped = _scripted_fit(flat, 5, 8, 3)
    assert capped.epochs == 8 and not capped.stopped_early
    rng = np.random.default_rng(0)
    for _ in range(20):  # random walks: plateaus and late improvements
        scores = np.cumsum(rng.normal(0, 1, (60, 3)) * (rng.random((60, 3)) < 0.3), 0).astype(np.float32)
        for p in (2, 5):
            assert _scripted_fit(scores, p, 60, 7).epochs == authors_stop_epoch(scores, p, 60)


def _tiny_data(n=300, s=3, a=2, seed=0):
    from wme.data import Dataset

    r = np.random.default_rng(seed)
    obs = r.normal(size=(n, s)).astype(np.float32)
    act = r.uniform(-1, 1, (n, a)).astype(np.float32)
    nxt = (obs + 0.1 * np.tanh(obs @ r.normal(size=(s, s)) + act @ r.normal(size=(a, s)))).astype(np.float32)
    rew = (obs[:, 0] - 0.1 * np.sum(act ** 2, 1)).astype(np.float32)
    z = np.zeros(n, bool)
    return Dataset(observations=obs, actions=act, rewards=rew, next_observations=nxt, terminals=z, timeouts=z)


def test_authors_stopping_keeps_the_last_parameters_and_picks_elites_by_the_last_epoch():
    data = _tiny_data()
    cfg = models.EnsembleConfig(num_members=3, num_elites=2, hidden_sizes=(8,), batch_size=64, max_epochs=12,
                                patience=2, stopping="authors", precision="float32")
    m, hist = models.fit(jax.random.PRNGKey(1), data, cfg)
    assert hist.epochs >= 2 * cfg.patience + 1
    # the same fit to exactly that many epochs with the best-rule bookkeeping keeps "last": same parameters
    m_last, h_last = models.fit(jax.random.PRNGKey(1), data, dataclasses.replace(cfg, stopping="best", patience=10**6),
                                keep="last", max_epochs=hist.epochs)
    for x, y in zip(jax.tree_util.tree_leaves(m.params), jax.tree_util.tree_leaves(m_last.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    want = np.sort(np.argsort(h_last.holdout_loss[-1])[: cfg.num_elites])
    np.testing.assert_array_equal(np.asarray(m.elites), want)


def test_authors_weight_decay_normalisation_is_the_authors_loss_gradient():
    """The per-member gradient + effective decay equals E D / 2 times the gradient of the authors' loss:
    mean over members x rows x dims of w (err^2 exp(-logvar) + logvar) + 1e-5 sum_e ||kernels_e||^2 / 2."""
    from wme.models.ensemble import _member_forward, make_network
    from wme.models.objective import _objective, effective_weight_decay
    from wme.early_stopping import kernel_mask

    e, d_in, d = 3, 5, 4
    cfg = models.EnsembleConfig(num_members=e, num_elites=2, hidden_sizes=(16, 16), weight_decay=1e-2,
                                weight_decay_scale="authors", logvar_bound_coef=0.0, precision="float32")
    assert effective_weight_decay(cfg, d) == pytest.approx(1e-2 * e * d / 2)
    assert effective_weight_decay(dataclasses.replace(cfg, weight_decay_scale="per_member"), d) == 1e-2
    net = make_network(cfg, d)
    params = jax.vmap(lambda k: net.init(k, jnp.zeros((1, d_in)))["params"])(jax.random.split(jax.random.PRNGKey(0), e))
    r = np.random.default_rng(0)
    x = jnp.asarray(r.normal(size=(e, 32, d_in)), jnp.float32)
    y = jnp.asarray(r.normal(size=(e, 32, d)), jnp.float32)
    w = jnp.asarray(r.uniform(0.5, 1.5, (e, 32)), jnp.float32)
    total_loss, _, opt = _objective(cfg, d_in, d, False)

    def authors(p):
        def one(pe, xe, ye, we):
            mean, logvar, _, _ = _member_forward(net, pe, xe)
            return jnp.mean(we[:, None] * ((mean - ye) ** 2 * jnp.exp(-logvar) + logvar))
        data = jnp.mean(jax.vmap(one)(p, x, y, w))
        mask = kernel_mask(p)
        sq = sum(jnp.sum(leaf ** 2) for leaf, m in zip(jax.tree_util.tree_leaves(p), jax.tree_util.tree_leaves(mask)) if m)
        return data + cfg.weight_decay * sq / 2

    g_auth = jax.grad(authors)(params)
    g_data = jax.grad(lambda p: total_loss(p, x, y, w)[0])(params)
    # the optimiser's first transform adds the decay: compare g_data + decay with E D / 2 * g_auth
    decay = optax.add_decayed_weights(effective_weight_decay(cfg, d), mask=kernel_mask(params))
    upd, _ = decay.update(g_data, decay.init(params), params)
    scale = e * d / 2
    for a, b in zip(jax.tree_util.tree_leaves(upd), jax.tree_util.tree_leaves(g_auth)):
        np.testing.assert_allclose(np.asarray(a), scale * np.asarray(b), rtol=2e-4, atol=1e-6)
    # and the optimiser the fit builds uses that coefficient (its first update on zero gradients is Adam of the decay)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, params)
    u_fit, _ = opt.update(zeros, opt.init(params), params)
    ref = optax.chain(optax.add_decayed_weights(effective_weight_decay(cfg, d), mask=kernel_mask(params)),
                      optax.adam(cfg.learning_rate))
    u_ref, _ = ref.update(zeros, ref.init(params), params)
    for a, b in zip(jax.tree_util.tree_leaves(u_fit), jax.tree_util.tree_leaves(u_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def test_restart_gives_the_first_initial_critic_as_target_and_fresh_optimisers():
    from wme.agents.sac import init_state, make_spec, SACConfig
    from wme.algorithms.optimization.restart import restart_sac_state

    spec = make_spec(3, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), SACConfig(hidden_sizes=(8, 8), batch_size=4))
    k0 = jax.random.PRNGKey(7)
    first = init_state(k0, spec)
    trained = jax.tree_util.tree_map(lambda v: v + 1.0 if jnp.issubdtype(v.dtype, jnp.floating) else v + 3, first)
    out = restart_sac_state(trained, spec, k0)
    leaves = lambda t: [np.asarray(v) for v in jax.tree_util.tree_leaves(t)]  # noqa: E731
    for a, b in zip(leaves(out.target_params), leaves(first.critic_params)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(leaves(out.actor_params) + leaves(out.critic_params),
                    leaves(trained.actor_params) + leaves(trained.critic_params)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(leaves((out.actor_opt, out.critic_opt, out.alpha_opt, out.steps)),
                    leaves((first.actor_opt, first.critic_opt, first.alpha_opt, first.steps))):
        np.testing.assert_array_equal(a, b)


def test_restart_and_first_elites_inside_optimize(in_smoke_cache, monkeypatch):
    """In a run: the second M-step starts from the first M-step's actor and critics, the first M-step's initial
    critic as target and fresh optimisers; with alpha = 0 and reload_elites="first" the kept ERM model's elites
    are members 0, 1 and h_min comes from them."""
    from wme.agents.sac import init_state
    from wme.algorithms import optimization as O
    from wme.algorithms.optimization import loop as L
    from wme.data import load
    from wme.models import error_model as werr

    smoke = O.optimization_preset("smoke")
    cfg = O.optimization_preset("smoke", alpha=0.0, restart_mstep_state=True, reload_elites="first",
                                model=dataclasses.replace(smoke.model, num_members=4, num_elites=2))
    calls = []
    real_m_step = L.m_step

    def spy(key, sac_state, spec, *a, **kw):
        out = real_m_step(key, sac_state, spec, *a, **kw)
        calls.append((sac_state, out.sac_state, spec))
        return out

    monkeypatch.setattr(L, "m_step", spy)
    res = O.optimize(3, "hopper-medium", config=cfg, progress=False)
    (start0, end0, spec), (start1, _, _) = calls
    k_init0 = jax.random.split(jax.random.split(jax.random.PRNGKey(3), cfg.num_iterations + 1)[0], 5)[3]
    leaves = lambda t: [np.asarray(v) for v in jax.tree_util.tree_leaves(t)]  # noqa: E731
    for a, b in zip(leaves(start1.target_params), leaves(init_state(k_init0, spec).critic_params)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(leaves(start1.target_params), leaves(start0.target_params)):
        np.testing.assert_array_equal(a, b)  # = the first M-step's initial critic
    for a, b in zip(leaves((start1.actor_params, start1.critic_params)), leaves((end0.actor_params, end0.critic_params))):
        np.testing.assert_array_equal(a, b)
    assert not any(np.array_equal(a, b) for a, b in zip(leaves(end0.target_params), leaves(start1.target_params)))
    for a, b in zip(leaves((start1.actor_opt, start1.critic_opt, start1.steps)),
                    leaves((start0.actor_opt, start0.critic_opt, start0.steps))):
        np.testing.assert_array_equal(a, b)
    assert res.history[1]["elites"] == [0, 1] and np.asarray(res.model.elites).tolist() == [0, 1]
    nll = werr.dataset_nll(res.model, load("hopper-medium"))
    assert res.history[1]["h_min"] == pytest.approx(werr.h_hat_min(nll))
    # without the settings: the validated elites, the carried target critics
    calls.clear()
    base = O.optimize(3, "hopper-medium", config=dataclasses.replace(cfg, restart_mstep_state=False,
                                                                     reload_elites="validated"), progress=False)
    assert "elites" not in base.history[1]
    assert np.asarray(base.model.elites).tolist() == base.history[0]["fit"]["elites"]
    for a, b in zip(leaves(calls[1][0].target_params), leaves(calls[0][1].target_params)):
        np.testing.assert_array_equal(a, b)


def test_authors_preset_resolves_and_runs(in_smoke_cache, tmp_path):
    """``wme train --preset authors`` and ``wme bench d4rl --preset authors`` resolve to the preset, and the
    preset runs end to end (smoke-sized overrides of its sizes, its rules kept)."""
    from wme.algorithms import optimization as O
    from wme.cli import parse_command

    a = O.optimization_preset("authors")
    assert (a.model.num_members, a.model.num_elites, a.model.hidden_sizes, a.model.activation) == (7, 5, (256,) * 6, "silu")
    assert (a.model.stopping, a.model.weight_decay_scale, a.model.precision, a.refit_stopping) == (
        "authors", "authors", "float32", None)
    assert (a.resolved_real_ratio, a.bc_weight, a.halt_factor, a.penalty_formula, a.restart_mstep_state,
            a.reload_elites) == (0.5, 0.0, None, "authors", True, "validated")
    assert a.mstep_steps >= 120_000 and a.num_iterations == 2
    assert parse_command(["bench", "d4rl", "--preset", "authors"]).config.to_dict() == a.to_dict()
    small = ["--model.hidden_sizes", "16", "16", "--model.max_epochs", "13", "--refit_max_epochs", "13",
             "--ratio.hidden_sizes", "16", "--ratio.max_epochs", "3", "--error.hidden_sizes", "16",
             "--error.max_epochs", "3", "--sac.hidden_sizes", "16", "16", "--sac.batch_size", "32",
             "--num_sim_samples", "300", "--sim_num_chains", "20", "--mstep_steps", "60", "--learning_starts", "20",
             "--eval_interval", "30", "--buffer_size", "500", "--max_episode_steps", "50",
             "--eval_max_episode_steps", "50", "--eval_episodes", "1", "--sim_eval_episodes", "1",
             "--final_eval_episodes", "1"]
    cmd = parse_command(["train", "--dataset", "hopper-medium", "--alpha", "0.2", "--preset", "authors",
                         "--seed", "1", "--out", str(tmp_path / "run"), "--no-progress", *small])
    c = cmd.config
    assert (c.model.stopping, c.model.weight_decay_scale, c.model.num_members, c.restart_mstep_state, c.alpha) == (
        "authors", "authors", 7, True, 0.2)
    assert cmd.run("wme train") == 0
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    for h in s["history"]:
        fit = h["fit"]
        assert fit["epochs"] == 13 or (fit["stopped_early"] and fit["epochs"] >= 11)
    assert len(s["curves"]) == 2 and np.isfinite(s["return_mean"])


def test_new_settings_at_their_defaults_leave_run_identities_unchanged():
    """A run directory written before these settings existed (no such keys) has the identity of today's
    default config; a setting away from its default is a different run."""
    from wme.algorithms import optimization as O
    from wme.algorithms.optimization.run_directory import run_identity

    for preset in ("smoke", "cpu", "paper"):
        cfg = O.optimization_preset(preset).to_dict()
        old = {k: v for k, v in cfg.items() if k not in ("refit_stopping", "restart_mstep_state", "reload_elites")}
        old["model"] = {k: v for k, v in cfg["model"].items() if k not in ("stopping", "weight_decay_scale")}
        assert run_identity({"config": cfg}) == run_identity({"config": old})
    for change in (dict(restart_mstep_state=True), dict(reload_elites="first"), dict(refit_stopping="authors"),
                   dict(model=dataclasses.replace(O.optimization_preset("cpu").model, stopping="authors")),
                   dict(model=dataclasses.replace(O.optimization_preset("cpu").model, weight_decay_scale="authors"))):
        other = O.optimization_preset("cpu", **change).to_dict()
        assert run_identity({"config": other}) != run_identity({"config": O.optimization_preset("cpu").to_dict()})


def test_ablation_flags_parse():
    from wme.algorithms import optimization as O
    from wme.cli import parse_command

    c = parse_command(["bench", "d4rl", "--preset", "authors", "--restart_mstep_state", "False",
                       "--reload_elites", "first", "--refit_stopping", "best"]).config
    assert (c.restart_mstep_state, c.reload_elites, c.refit_stopping) == (False, "first", "best")
    assert c.to_dict() == O.optimization_preset("authors", restart_mstep_state=False, reload_elites="first",
                                                refit_stopping="best").to_dict()
    with pytest.raises(ValueError, match="reload_elites"):
        O.optimization_preset("cpu", reload_elites="last")
