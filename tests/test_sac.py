"""SAC: exact checks of the tanh-Gaussian density, the losses and the scan-fused update;
learning on Pendulum-v1; checkpoints, save/load and resume."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme.agents.sac import (
    OnlineConfig,
    SACConfig,
    init_state,
    load_policy,
    make_policy,
    make_spec,
    make_train_steps,
    make_update,
    online_preset,
    save_policy,
    train_online,
)
from wme.agents.sac.losses import make_losses
from wme.agents.sac.networks import sample_tanh_gaussian


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    key = jax.random.PRNGKey(0)
    mean = jnp.array([[0.3, -1.2], [0.0, 0.5]])
    log_std = jnp.array([[-0.5, 0.2], [0.1, -1.0]])
    scale, bias = jnp.array([2.0, 0.5]), jnp.array([0.0, 1.0])
    a, logp = sample_tanh_gaussian(mean, log_std, key, scale, bias)
    # invert a = scale tanh(u) + bias and apply the density of u times |du/da|
    y = (np.asarray(a, np.float64) - np.asarray(bias)) / np.asarray(scale)
    u = np.arctanh(y)
    std = np.exp(np.asarray(log_std, np.float64))
    log_n = -0.5 * ((u - np.asarray(mean)) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    log_jac = np.log(np.asarray(scale) * (1 - y**2))
    expected = np.sum(log_n - log_jac, axis=-1)
    np.testing.assert_allclose(np.asarray(logp), expected, rtol=1e-4, atol=1e-4)
    assert np.all(np.abs(y) < 1)


def _spec(hidden=(16, 16), **kw):
    return make_spec(3, [-1.0, -2.0], [1.0, 2.0], SACConfig(hidden_sizes=hidden, batch_size=8, **kw))


def _batch(key, n=8):
    ks = jax.random.split(key, 5)
    return {
        "observations": jax.random.normal(ks[0], (n, 3)),
        "actions": jax.random.uniform(ks[1], (n, 2), minval=-1, maxval=1),
        "rewards": jax.random.normal(ks[2], (n,)),
        "next_observations": jax.random.normal(ks[3], (n, 3)),
        "dones": (jax.random.uniform(ks[4], (n,)) < 0.3).astype(jnp.float32),
    }


def test_critic_loss_matches_hand_computed_soft_bellman_target():
    spec = _spec()
    state = init_state(jax.random.PRNGKey(1), spec)
    target_params = jax.tree_util.tree_map(lambda x: x + 0.01, state.critic_params)
    batch = _batch(jax.random.PRNGKey(2))
    critic_loss, _, _ = make_losses(spec.actor, spec.critic, gamma=0.9, action_scale=spec.action_scale,
                                    action_bias=spec.action_bias, target_entropy=-2.0)
    log_alpha = jnp.log(0.3)
    key = jax.random.PRNGKey(3)
    loss, _ = critic_loss(state.critic_params, target_params, state.actor_params, log_alpha, batch, key)
    # by hand
    mean, log_std = spec.actor.apply(state.actor_params, batch["next_observations"])
    a2, logp2 = sample_tanh_gaussian(mean, log_std, key, spec.action_scale, spec.action_bias)
    q_t = np.asarray(spec.critic.apply(target_params, batch["next_observations"], a2))
    y = np.asarray(batch["rewards"]) + 0.9 * (1 - np.asarray(batch["dones"])) * (q_t.min(0) - 0.3 * np.asarray(logp2))
    q = np.asarray(spec.critic.apply(state.critic_params, batch["observations"], batch["actions"]))
    expected = 0.5 * ((q - y) ** 2).mean(axis=1).sum()
    np.testing.assert_allclose(float(loss), expected, rtol=1e-5)


def _metric_first_and_last(spec, batch, name: str, steps: int, **update_kw) -> tuple[float, float]:
    """``name``'s value at the first and the last of ``steps`` updates of a fresh state on one ``batch``."""
    update = jax.jit(make_update(spec, **update_kw))
    s, values = init_state(jax.random.PRNGKey(1), spec), []
    for k in jax.random.split(jax.random.PRNGKey(4), steps):
        s, m = update(s, batch, k)
        values.append(float(m[name]))
    return values[0], values[-1]


def test_behaviour_cloning_term_is_the_td3bc_penalty_on_the_first_rows():
    spec = _spec()
    state = init_state(jax.random.PRNGKey(1), spec)
    batch = _batch(jax.random.PRNGKey(2))
    kw = dict(gamma=0.9, action_scale=spec.action_scale, action_bias=spec.action_bias, target_entropy=-2.0)
    _, plain, _ = make_losses(spec.actor, spec.critic, **kw)
    _, bc, _ = make_losses(spec.actor, spec.critic, bc_weight=0.4, bc_rows=5, **kw)
    key, log_alpha = jax.random.PRNGKey(3), jnp.log(0.3)
    args = (state.actor_params, state.critic_params, log_alpha, batch["observations"], key, batch["actions"])
    l0, aux0 = plain(*args)
    l1, aux1 = bc(*args)
    # by hand: 0.4 mean|min_j Q_j(s, a~pi)| mean_{n<5,k} ((scale tanh(mean) + bias - a) / scale)^2
    mean, log_std = spec.actor.apply(state.actor_params, batch["observations"])
    a, _ = sample_tanh_gaussian(mean, log_std, key, spec.action_scale, spec.action_bias)
    q = np.asarray(spec.critic.apply(state.critic_params, batch["observations"], a)).min(0)
    sc, bi = np.asarray(spec.action_scale), np.asarray(spec.action_bias)
    mu = np.tanh(np.asarray(mean[:5])) * sc + bi
    mse = (((mu - np.asarray(batch["actions"][:5])) / sc) ** 2).mean()
    np.testing.assert_allclose(float(aux1["bc_mse"]), mse, rtol=1e-5)
    np.testing.assert_allclose(float(l1) - float(l0), 0.4 * np.abs(q).mean() * mse, rtol=1e-4, atol=1e-6)
    assert "bc_mse" not in aux0
    # with a large weight (|Q| starts near 0) the updates move the deterministic action onto the first rows' actions
    first, last = _metric_first_and_last(_spec(actor_lr=1e-2), batch, "bc_mse", 300, bc_weight=1e4, offline_rows=5)
    assert last < 0.05 * first


def test_conservative_critic_term_is_combos_gap_between_model_and_offline_rows():
    spec = _spec()
    state = init_state(jax.random.PRNGKey(1), spec)
    target_params = jax.tree_util.tree_map(lambda x: x + 0.01, state.critic_params)
    batch = _batch(jax.random.PRNGKey(2))
    kw = dict(gamma=0.9, action_scale=spec.action_scale, action_bias=spec.action_bias, target_entropy=-2.0)
    plain, _, _ = make_losses(spec.actor, spec.critic, **kw)
    cql, _, _ = make_losses(spec.actor, spec.critic, cql_weight=0.7, cql_rows=5, **kw)
    key, log_alpha = jax.random.PRNGKey(3), jnp.log(0.3)
    args = (state.critic_params, target_params, state.actor_params, log_alpha, batch, key)
    (l0, aux0), (l1, aux1) = plain(*args), cql(*args)
    # by hand: 0.7 sum_j [mean_{n>=5} Q_j(s_n, a~pi(s_n)) - mean_{n<5} Q_j(s_n, a_n)], a~ drawn with fold_in(key, 1)
    obs = batch["observations"]
    mean, log_std = spec.actor.apply(state.actor_params, obs[5:])
    a_pi, _ = sample_tanh_gaussian(mean, log_std, jax.random.fold_in(key, 1), spec.action_scale, spec.action_bias)
    q_pi = np.asarray(spec.critic.apply(state.critic_params, obs[5:], a_pi))
    q_data = np.asarray(spec.critic.apply(state.critic_params, obs[:5], batch["actions"][:5]))
    gap = q_pi.mean(axis=1) - q_data.mean(axis=1)
    np.testing.assert_allclose(float(l1) - float(l0), 0.7 * gap.sum(), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(float(aux1["cql_gap"]), gap.mean(), rtol=1e-4, atol=1e-6)
    assert "cql_gap" not in aux0
    # the term's gradient reaches the critic only through Q (the sampled actions are constants)
    g = jax.grad(lambda p: cql(p, *args[1:])[0] - plain(p, *args[1:])[0])(state.critic_params)
    g_hand = jax.grad(lambda p: 0.7 * jnp.sum(jnp.mean(spec.critic.apply(p, obs[5:], a_pi), axis=1)
                                               - jnp.mean(spec.critic.apply(p, obs[:5], batch["actions"][:5]),
                                                          axis=1)))(state.critic_params)
    for x, y in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g_hand)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-3, atol=1e-5)
    # a large weight drives Q on the policy's actions at the model rows below Q on the offline rows' actions
    first, last = _metric_first_and_last(_spec(critic_lr=1e-2), batch, "cql_gap", 200, cql_weight=5.0, offline_rows=5)
    assert last < first - 1.0 and last < 0


def test_scan_fused_steps_equal_a_loop_of_single_updates():
    spec = _spec()
    state0 = init_state(jax.random.PRNGKey(0), spec)
    data = _batch(jax.random.PRNGKey(5), n=64)

    def sample_fn(key, d):
        idx = jax.random.randint(key, (8,), 0, 64)
        return jax.tree_util.tree_map(lambda x: x[idx], d)

    steps = 7
    fused = make_train_steps(spec, sample_fn, steps)
    key = jax.random.PRNGKey(9)
    s_fused, _ = fused(state0, data, key)
    update = jax.jit(make_update(spec))
    s_loop = state0
    for k in jax.random.split(key, steps):
        k_sample, k_update = jax.random.split(k)
        s_loop, _ = update(s_loop, sample_fn(k_sample, data), k_update)
    assert int(s_fused.steps) == int(s_loop.steps) == steps
    for a, b in zip(jax.tree_util.tree_leaves(s_fused), jax.tree_util.tree_leaves(s_loop)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-6)
    # the update moved the parameters and the targets follow by Polyak averaging
    moved = [np.abs(np.asarray(a) - np.asarray(b)).max()
             for a, b in zip(jax.tree_util.tree_leaves(s_fused.actor_params), jax.tree_util.tree_leaves(state0.actor_params))]
    assert max(moved) > 0


def test_target_update_is_polyak_average():
    spec = _spec(tau=0.1)
    state = init_state(jax.random.PRNGKey(0), spec)
    new, _ = jax.jit(make_update(spec))(state, _batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    for t_new, c_new, t_old in zip(jax.tree_util.tree_leaves(new.target_params),
                                   jax.tree_util.tree_leaves(new.critic_params),
                                   jax.tree_util.tree_leaves(state.target_params)):
        np.testing.assert_allclose(np.asarray(t_new), 0.1 * np.asarray(c_new) + 0.9 * np.asarray(t_old), rtol=1e-5, atol=1e-7)


def test_policy_bounds_and_save_load_roundtrip(tmp_path):
    spec = _spec()
    state = init_state(jax.random.PRNGKey(0), spec)
    obs = jax.random.normal(jax.random.PRNGKey(1), (100, 3)) * 5
    pol = make_policy(spec, state.actor_params)
    a = np.asarray(pol(obs, jax.random.PRNGKey(2)))
    assert a.shape == (100, 2)
    assert np.all(np.abs(a[:, 0]) <= 1) and np.all(np.abs(a[:, 1]) <= 2)
    save_policy(str(tmp_path / "p"), spec, state.actor_params, {"step": 3})
    pol2, spec2, _, info = load_policy(str(tmp_path / "p"), deterministic=True)
    assert spec2 == spec and info == {"step": 3}
    det = make_policy(spec, state.actor_params, deterministic=True)
    np.testing.assert_array_equal(np.asarray(pol2(obs, None)), np.asarray(det(obs, None)))
    with pytest.raises(FileNotFoundError, match="no SAC policy"):
        load_policy(str(tmp_path / "missing"))


def test_bad_action_bounds_are_refused():
    with pytest.raises(ValueError, match="finite action bounds"):
        make_spec(3, [-np.inf], [1.0])
    with pytest.raises(ValueError, match="unknown preset"):
        online_preset("huge")


@pytest.mark.slow
def test_sac_learns_pendulum(tmp_path):
    """SAC beats a threshold on Pendulum-v1 that the untrained and a uniform random policy miss."""
    import gymnasium as gym

    from wme.eval import run_episodes

    cfg = OnlineConfig(env_id="Pendulum-v1", total_steps=8000, learning_starts=500, update_every=50,
                       eval_every=2000, eval_episodes=10, max_episode_steps=200,
                       sac=SACConfig(hidden_sizes=(128, 128), batch_size=128))
    summary = train_online(cfg, str(tmp_path / "run"), progress=False)
    returns = [c["eval_return"] for c in summary["checkpoints"]]
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(0)
    random_ret = run_episodes(env, lambda o, i, t: rng.uniform(-2, 2, size=1).astype(np.float32), 10, seed=10_000)
    threshold = -400.0
    assert random_ret["mean"] < threshold and returns[0] < threshold
    assert summary["final_eval_return"] > threshold, returns


def test_online_run_writes_checkpoints_and_resumes(tmp_path):
    cfg = online_preset("smoke", "Hopper-v5", total_steps=1000, eval_every=250, learning_starts=250)
    out = str(tmp_path / "run")
    part = train_online(cfg, out, progress=False, stop_at=500)
    assert part["finished"] is False and part["step"] == 500
    assert not os.path.exists(os.path.join(out, "summary.json"))
    summary = train_online(cfg, out, progress=False)
    assert summary["finished"] is True
    steps = [c["step"] for c in summary["checkpoints"]]
    assert steps == [0, 250, 500, 750, 1000]
    for c in summary["checkpoints"]:
        assert os.path.isfile(os.path.join(out, "checkpoints", c["name"], "policy.msgpack"))
    with np.load(os.path.join(out, "replay.npz")) as z:
        assert int(z["size"]) == 1000
        # the episode interrupted by the pause at step 500 goes on after the resume
        assert not (z["terminals"][499] or z["timeouts"][499])
        np.testing.assert_array_equal(z["next_observations"][499], z["observations"][500])
        np.testing.assert_array_equal(z["rewards"].shape, (1000,))
    lines = [json.loads(line) for line in open(os.path.join(out, "metrics.jsonl"))]
    assert [line["step"] for line in lines] == steps
    assert all("eval_normalized" in line for line in lines)
    # a finished run is returned as is; a different config in the same dir is refused
    assert train_online(cfg, out, progress=False)["wall_time_s"] == summary["wall_time_s"]
    with pytest.raises(ValueError, match="another config"):
        train_online(online_preset("smoke", "Hopper-v5", total_steps=2000), out, progress=False)
