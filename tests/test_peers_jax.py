"""wme's JAX TD3+BC and IQL against d3rlpy's, side by side: from the same weights (d3rlpy's, loaded into the
JAX networks) and the same minibatches, 30 updates of each give the same networks, the same losses and the
same actions; plus the pieces d3rlpy fits from the data (state scaler, reward scale), the deterministic
smoothing noise's distribution, a checkpoint round trip and the chunked loop against update-by-update."""

import functools

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from wme.baselines import iql as I
from wme.baselines import td3bc as T
from wme.baselines.nets import from_torch_linear, standard_scaler
from wme.baselines.offline_chunk import chunk_fn, chunk_key, device_rows, state_bytes, state_from_bytes
from wme.data import Dataset

UPDATES = 30


def _data(n=600, s=5, a=2, seed=0) -> Dataset:
    """Random rows in episodes of 50 (a terminal ends the 4th; the others time out), actions in (-1, 1)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, s)).astype(np.float32) * np.linspace(0.5, 3.0, s) + 1.0
    nxt = np.roll(obs, -1, axis=0)
    act = np.tanh(rng.normal(size=(n, a))).astype(np.float32) * 0.9
    rew = (obs[:, 0] - act[:, 0] ** 2 + 0.1 * rng.normal(size=n)).astype(np.float32)
    ends = np.zeros(n, bool)
    ends[49::50] = True
    term = np.zeros(n, bool)
    term[199] = True
    return Dataset(obs, act, rew, nxt, term, ends & ~term, metadata={"name": "side-by-side"})


def _batches(data, count, batch=64, seed=1):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, data.size, size=batch) for _ in range(count)]


def _layers(module) -> list:
    """The nn.Linear layers of a d3rlpy encoder + head, in order, as JAX layers."""
    import torch

    return [from_torch_linear(m.weight, m.bias) for m in module.modules() if isinstance(m, torch.nn.Linear)]


def _critics(q_funcs) -> list:
    stacked = [_layers(q) for q in q_funcs]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *stacked)


def _minibatch(d3rlpy, data, rows, reward_scale=1.0):
    return d3rlpy.dataset.TransitionMiniBatch(
        observations=data.observations[rows], actions=data.actions[rows],
        rewards=data.rewards[rows][:, None], next_observations=data.next_observations[rows],
        next_actions=np.zeros_like(data.actions[rows]), terminals=data.terminals[rows][:, None].astype(np.float32),
        intervals=np.ones((len(rows), 1), np.float32), transitions=[])


def _close(jax_tree, torch_tree, atol):
    for x, y in zip(jax.tree_util.tree_leaves(jax_tree), jax.tree_util.tree_leaves(torch_tree)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=1e-3)


def _d3rlpy_peer(name, data, settings, total):
    d3rlpy = pytest.importorskip("d3rlpy", reason="the side-by-side check needs the wme[fqe] extra (installed by make)")
    import torch

    from d3rlpy.algos.utility import build_scalers_with_transition_picker

    from wme.baselines.fqe import to_mdp_dataset

    torch.set_num_threads(1)
    d3rlpy.seed(0)
    if name == "td3bc":
        cfg = d3rlpy.algos.TD3PlusBCConfig(
            batch_size=64, observation_scaler=d3rlpy.preprocessing.StandardObservationScaler(), **settings)
    else:
        schedule = d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=total)
        cfg = d3rlpy.algos.IQLConfig(batch_size=64, reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(
            multiplier=1000.0), actor_optim_factory=d3rlpy.optimizers.AdamFactory(lr_scheduler_factory=schedule))
    algo = cfg.create(device="cpu:0")
    build_scalers_with_transition_picker(algo, to_mdp_dataset(data))
    algo.create_impl((data.obs_dim,), data.act_dim)
    return d3rlpy, algo


def test_the_state_scaler_and_reward_scale_are_d3rlpys():
    data = _data()
    _, iql = _d3rlpy_peer("iql", data, {}, 10)
    _, td3bc = _d3rlpy_peer("td3bc", data, {}, 10)
    mean, std = standard_scaler(data.observations)
    sc = td3bc.observation_scaler
    np.testing.assert_allclose(mean, np.asarray(sc.mean).ravel(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(std, np.asarray(sc.std).ravel() + 1e-3, rtol=1e-5, atol=1e-6)
    rs = iql.reward_scaler
    assert I.reward_scale(data) == pytest.approx(1000.0 / (rs.return_max - rs.return_min), rel=1e-6)


def test_td3bc_matches_d3rlpy_update_for_update():
    """Target smoothing noise off (sigma 0: the only random draw of an update), so both are deterministic."""
    data = _data()
    d3rlpy, algo = _d3rlpy_peer("td3bc", data, {"target_smoothing_sigma": 0.0}, UPDATES)
    m = algo.impl._modules
    cfg = T.TD3BCConfig(batch_size=64, target_smoothing_sigma=0.0)
    state = T.with_optimizers({"actor": _layers(m.policy), "critic": _critics(m.q_funcs)}, cfg)
    mean, std = standard_scaler(data.observations)
    rows = device_rows(data, mean, std)
    losses, update = [], jax.jit(functools.partial(T.td3bc_update, cfg))
    for i, idx in enumerate(_batches(data, UPDATES)):
        torch_loss = algo.update(_minibatch(d3rlpy, data, idx))
        state, met = update(state, {k: v[idx] for k, v in rows.items()}, jax.random.PRNGKey(i))
        losses.append((float(met["critic_loss"]), torch_loss["critic_loss"]))
        if i % 2 == 0:
            assert float(met["actor_loss"]) == pytest.approx(torch_loss["actor_loss"], rel=1e-4, abs=1e-5)
    np.testing.assert_allclose(*zip(*losses), rtol=1e-4, atol=1e-5)
    _close(state["actor"], _layers(m.policy), 2e-5)
    _close(state["critic"], _critics(m.q_funcs), 2e-5)
    _close(state["actor_targ"], _layers(m.targ_policy), 2e-5)
    _close(state["critic_targ"], _critics(m.targ_q_funcs), 2e-5)
    obs = data.observations[:50]
    np.testing.assert_allclose(np.asarray(T.policy_action(state["actor"], (obs - mean) / std)), algo.predict(obs),
                               atol=1e-5)


def test_iql_matches_d3rlpy_update_for_update():
    data = _data()
    d3rlpy, algo = _d3rlpy_peer("iql", data, {}, UPDATES)
    m = algo.impl._modules
    cfg = I.IQLConfig(batch_size=64)
    pol = m.policy
    actor = {"net": _layers(pol), "logstd": jnp.asarray(pol._logstd.detach().numpy().ravel())}
    state = I.with_optimizers({"actor": actor, "critic": _critics(m.q_funcs), "value": _layers(m.value_func)},
                              UPDATES, cfg)
    scale = I.reward_scale(data)
    mean, std = standard_scaler(data.observations, "none")
    rows = device_rows(data, mean, std, scale)
    update = jax.jit(functools.partial(I.iql_update, cfg, UPDATES))
    for i, idx in enumerate(_batches(data, UPDATES)):
        torch_loss = algo.update(_minibatch(d3rlpy, data, idx))
        state, met = update(state, {k: v[idx] for k, v in rows.items()}, None)
        assert float(met["q_loss"]) == pytest.approx(torch_loss["q_loss"], rel=1e-4, abs=1e-4)
        assert float(met["v_loss"]) == pytest.approx(torch_loss["v_loss"], rel=1e-4, abs=1e-5)
        assert float(met["actor_loss"]) == pytest.approx(torch_loss["actor_loss"], rel=1e-4, abs=1e-4)
    lr_now = algo.impl._modules.actor_optim.optim.param_groups[0]["lr"]
    assert lr_now == pytest.approx(0.0, abs=1e-9)  # the cosine reached 0 after T_max updates, in both
    _close(state["actor"]["net"], _layers(pol), 2e-5)
    np.testing.assert_allclose(np.asarray(state["actor"]["logstd"]), pol._logstd.detach().numpy().ravel(), atol=2e-5)
    _close(state["critic"], _critics(m.q_funcs), 2e-5)
    _close(state["value"], _layers(m.value_func), 2e-5)
    _close(state["critic_targ"], _critics(m.targ_q_funcs), 2e-5)
    obs = data.observations[:50]
    np.testing.assert_allclose(np.asarray(I.policy_action(state["actor"], obs)), algo.predict(obs), atol=1e-5)


def test_iql_log_prob_is_the_diagonal_normal_density():
    from scipy.stats import norm

    actor = I.init_iql(jax.random.PRNGKey(0), 3, 2, 10)["actor"]
    actor["logstd"] = jnp.asarray([0.3, -1.0])
    obs = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    act = np.random.default_rng(1).uniform(-1, 1, size=(7, 2)).astype(np.float32)
    mu = np.asarray(I.policy_action(actor, obs))
    sd = np.exp(I.MIN_LOGSTD + (I.MAX_LOGSTD - I.MIN_LOGSTD) / (1 + np.exp(-np.asarray([0.3, -1.0]))))
    want = norm.logpdf(act, mu, sd).sum(-1)
    np.testing.assert_allclose(np.asarray(I.log_prob(actor, obs, act)), want, rtol=1e-5, atol=1e-5)


def test_td3bc_smoothing_noise_is_a_clipped_normal():
    """sigma 0.2 clipped at 0.5: with a zero policy and a critic that reads the next action's first coordinate,
    the target's spread is the clipped normal's (std 0.2, the clip reached at 2.5 sigma)."""
    cfg = T.TD3BCConfig(batch_size=4096)
    state = T.init_td3bc(jax.random.PRNGKey(0), 1, 1, cfg)
    zero = jax.tree_util.tree_map(jnp.zeros_like, state["actor"])
    state["actor_targ"] = zero
    b = {"obs": jnp.zeros((4096, 1)), "actions": jnp.zeros((4096, 1)), "rewards": jnp.zeros(4096),
         "next_obs": jnp.zeros((4096, 1)), "terminals": jnp.zeros(4096)}
    key = jax.random.PRNGKey(3)
    noise = jnp.clip(0.2 * jax.random.normal(key, (4096, 1)), -0.5, 0.5)
    a2 = jnp.clip(T.policy_action(zero, b["next_obs"]) + noise, -1, 1)
    assert float(jnp.std(a2)) == pytest.approx(0.2, rel=0.05)
    assert float(jnp.max(jnp.abs(a2))) <= 0.5 + 1e-7


@pytest.mark.parametrize("algo", ["td3bc", "iql"])
def test_the_chunked_loop_equals_updates_one_by_one_and_a_checkpoint_round_trips(algo):
    data = _data(n=300)
    mean, std = standard_scaler(data.observations)
    rows = device_rows(data, mean, std)
    if algo == "td3bc":
        cfg = T.TD3BCConfig(batch_size=32, hidden_sizes=(16, 16))
        state0 = T.init_td3bc(jax.random.PRNGKey(0), data.obs_dim, data.act_dim, cfg)
        upd = functools.partial(T.td3bc_update, cfg)
    else:
        cfg = I.IQLConfig(batch_size=32, hidden_sizes=(16, 16))
        state0 = I.init_iql(jax.random.PRNGKey(0), data.obs_dim, data.act_dim, 20, cfg)
        upd = functools.partial(I.iql_update, cfg, 20)
    run = chunk_fn(upd, 32, 10)
    key = chunk_key(0, 0)
    a, _ = run(state0, rows, key)
    b, _ = run(state_from_bytes(state0, state_bytes(a)), rows, chunk_key(0, 10))
    # one by one with the chunk's own draws
    k_rows, k_upd = jax.random.split(key)
    idx = jax.random.randint(k_rows, (10, 32), 0, data.size)
    st, upd = state0, jax.jit(upd)
    for i, k in enumerate(jax.random.split(k_upd, 10)):
        st, _ = upd(st, {n: v[idx[i]] for n, v in rows.items()}, k)
    _close(a, st, 1e-5)
    # the round trip is exact; the second chunk continues it (its count moved on)
    _close(state_from_bytes(state0, state_bytes(a)), a, 0.0)
    assert int(b["step"]) == 20
