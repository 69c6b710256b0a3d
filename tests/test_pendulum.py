"""Tests of the paper's pendulum task (experiments.md [E0] "Pendulum", experiments.md [E1])."""

from __future__ import annotations

import importlib
import math

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import wme.envs as envs
from wme.envs import (
    ENV_ID,
    MAX_ANGLE,
    WMEPendulumEnv,
    evaluation_initial_states,
    generate_offline_dataset,
    make_swing_up_policy,
    offline_initial_states,
    pendulum_reward,
    pendulum_step,
    rollout,
    step_fn,
    swing_up_policy,
    true_return,
)
from wme.envs import pendulum_policy


def _step_reference(th, thdot, u):
    """The experiments.md [E0] formula in float64 Python, written independently of the library."""
    u = min(max(u, -2.5), 2.5)
    thdot_new = thdot + (-(3 * 10.0 / 2.0) * math.sin(th + math.pi) - 0.03 * thdot + 3 * u) * 0.1
    th_new = th + thdot_new * 0.1
    if abs(th_new) > 4 * math.pi:
        th_new = math.copysign(4 * math.pi, th_new)
        thdot_new = 0.0
    return th_new, thdot_new


def _zero_policy(obs, key):
    return jnp.zeros(obs.shape[:-1] + (1,), jnp.float32)


# ----------------------------------------------------------------------------- dynamics
@pytest.mark.parametrize(
    "state, action",
    [
        ((math.pi / 2, 1.0), 1.0),  # thddot = 15 - 0.03 + 3 = 17.97 -> thdot' = 2.797
        ((0.0, 0.0), 10.0),  # torque clipped to 2.5: thdot' = 0.75, th' = 0.075
        ((0.0, 0.0), -10.0),  # clipped to -2.5
        ((math.pi, 0.0), 0.0),  # hanging at rest stays (up to sin(2 pi) rounding)
        ((-1.3, -4.0), -0.7),
        ((4 * math.pi - 0.01, 5.0), 0.0),  # crosses +4 pi: clamped, velocity zeroed
        ((-4 * math.pi + 0.01, -5.0), 0.0),  # crosses -4 pi
        ((0.0, 20.0), 0.0),  # velocity is NOT clipped (gym's Pendulum would clip at 8)
    ],
)
def test_step_matches_formula(state, action):
    got = np.asarray(pendulum_step(jnp.array(state, jnp.float32), jnp.array([action], jnp.float32)))
    want = _step_reference(*state, action)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=2e-6)


def test_step_hand_computed_values():
    got = np.asarray(pendulum_step(jnp.array([math.pi / 2, 1.0]), jnp.array([1.0])))
    np.testing.assert_allclose(got, [math.pi / 2 + 0.2797, 2.797], atol=2e-6)
    got = np.asarray(pendulum_step(jnp.array([0.0, 0.0]), jnp.array([10.0])))
    np.testing.assert_allclose(got, [0.075, 0.75], atol=2e-6)
    got = np.asarray(pendulum_step(jnp.array([4 * math.pi - 0.01, 5.0]), jnp.array([0.0])))
    np.testing.assert_allclose(got, [MAX_ANGLE, 0.0], atol=1e-6)
    assert got[1] == 0.0
    got = np.asarray(pendulum_step(jnp.array([-4 * math.pi + 0.01, -5.0]), jnp.array([0.0])))
    np.testing.assert_allclose(got, [-MAX_ANGLE, 0.0], atol=1e-6)
    got = np.asarray(pendulum_step(jnp.array([0.0, 20.0]), jnp.array([0.0])))
    np.testing.assert_allclose(got[1], 20.0 - 0.06, atol=1e-5)  # > 8: not clipped


def test_step_batches_over_leading_axes():
    key = jax.random.PRNGKey(0)
    s = jax.random.normal(key, (3, 4, 2)) * 3.0
    a = jax.random.normal(jax.random.PRNGKey(1), (3, 4, 1)) * 3.0
    out = np.asarray(pendulum_step(s, a))
    assert out.shape == (3, 4, 2) and out.dtype == np.float32
    for i in range(3):
        for j in range(4):
            want = _step_reference(float(s[i, j, 0]), float(s[i, j, 1]), float(a[i, j, 0]))
            np.testing.assert_allclose(out[i, j], want, rtol=1e-5, atol=1e-5)


def test_reward_values():
    s = jnp.array([[0.0, 3.0], [2 * math.pi, 0.0], [math.pi, -1.0], [-0.5, 0.0]])
    r = np.asarray(pendulum_reward(s, jnp.ones((4, 1))))
    np.testing.assert_allclose(r[0], 0.0, atol=0)
    np.testing.assert_allclose(r[1], -(1 - math.exp(-4 * math.pi**2)), atol=1e-7)  # ~ -1, not 0
    np.testing.assert_allclose(r[2], -(1 - math.exp(-math.pi**2)), atol=1e-7)  # -0.99994828
    np.testing.assert_allclose(r[3], -(1 - math.exp(-0.25)), atol=1e-7)
    # Cost on the current state only: independent of velocity and action.
    np.testing.assert_array_equal(pendulum_reward(s, jnp.zeros((4, 1))), r)
    np.testing.assert_array_equal(pendulum_reward(s.at[:, 1].set(9.0), None), r)


def test_step_fn_adapter():
    obs = jnp.array([[0.3, -1.0], [3.0, 2.0]])
    act = jnp.array([[0.5], [-3.0]])
    nxt, rew = step_fn(obs, act, jax.random.PRNGKey(0))
    assert nxt.shape == (2, 2) and rew.shape == (2,)
    np.testing.assert_array_equal(nxt, pendulum_step(obs, act))
    np.testing.assert_array_equal(rew, pendulum_reward(obs, act))
    nxt2, _ = step_fn(obs, act, jax.random.PRNGKey(7))  # deterministic
    np.testing.assert_array_equal(nxt, nxt2)


def test_initial_state_distributions():
    s = np.asarray(evaluation_initial_states(jax.random.PRNGKey(0), 20_000))
    assert s.shape == (20_000, 2) and s.dtype == np.float32
    np.testing.assert_allclose(s.mean(0), [math.pi, 0.0], atol=0.02)  # 4.5 std errors
    np.testing.assert_allclose(s.std(0), [0.5, 0.5], atol=0.015)
    s1 = np.asarray(evaluation_initial_states(jax.random.PRNGKey(0), 20_000, std=1.0))
    np.testing.assert_allclose(s1.std(0), [1.0, 1.0], atol=0.03)
    o = np.asarray(offline_initial_states(jax.random.PRNGKey(1), 20_000))
    assert o[:, 0].min() >= -2 * math.pi and o[:, 0].max() <= 4 * math.pi
    assert o[:, 1].min() >= -15 and o[:, 1].max() <= 15
    np.testing.assert_allclose(o.mean(0), [math.pi, 0.0], atol=0.1)
    np.testing.assert_allclose(o.std(0), [6 * math.pi / math.sqrt(12), 30 / math.sqrt(12)], rtol=0.02)


# ----------------------------------------------------------------------------- gymnasium
def test_gym_env_matches_jax_rollout():
    env = gymnasium.make(ENV_ID)
    obs, info = env.reset(seed=3)
    assert obs.shape == (2,) and obs.dtype == np.float32
    env.action_space.seed(3)
    actions = np.stack([env.action_space.sample() for _ in range(200)])
    actions[::7] *= 3.0  # out-of-range actions are clipped by both
    states, rewards, truncs = [obs], [], []
    for t in range(200):
        obs, rew, term, trunc, _ = env.step(actions[t])
        assert term is False
        states.append(obs)
        rewards.append(rew)
        truncs.append(trunc)
    assert truncs == [False] * 199 + [True]

    def body(s, a):
        return pendulum_step(s, a), (pendulum_step(s, a), pendulum_reward(s, a))

    _, (nxt, rew) = jax.lax.scan(body, jnp.asarray(states[0]), jnp.asarray(actions))
    np.testing.assert_allclose(np.stack(states[1:]), np.asarray(nxt), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rewards, np.asarray(rew), atol=1e-6)
    env.close()


def test_gym_env_reset_options_and_checker():
    from gymnasium.utils.env_checker import check_env

    env = WMEPendulumEnv()
    check_env(env, skip_render_check=True)
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    np.testing.assert_array_equal(a, b)
    s, _ = env.reset(options={"state": (0.2, -0.1)})
    np.testing.assert_allclose(s, [0.2, -0.1], atol=1e-7)
    nxt, rew, *_ = env.step(np.array([0.0], np.float32))
    np.testing.assert_allclose(nxt, _step_reference(0.2, -0.1, 0.0), atol=1e-6)
    np.testing.assert_allclose(rew, -(1 - math.exp(-0.04)), atol=1e-6)
    offline = np.stack([env.reset(seed=i, options={"init": "offline"})[0] for i in range(30)])
    assert offline[:, 0].min() >= -2 * math.pi and offline[:, 0].max() <= 4 * math.pi
    assert np.abs(offline[:, 1]).max() <= 15 and offline[:, 1].std() > 3  # not the eval dist
    with pytest.raises(ValueError, match="init must be"):
        WMEPendulumEnv(init="uniform")
    # Registration is idempotent: registering again (as a second import would) does not raise.
    importlib.import_module("wme.envs.pendulum")._register()
    assert gymnasium.registry[ENV_ID].entry_point is WMEPendulumEnv


# ----------------------------------------------------------------------------- dataset
def test_offline_dataset():
    ds = generate_offline_dataset(seed=0)
    assert ds.size == 1000 and ds.num_episodes == 5
    assert ds.observations.shape == (1000, 2) and ds.actions.shape == (1000, 1)
    assert ds.rewards.shape == (1000,) and ds.next_observations.shape == (1000, 2)
    assert not ds.terminals.any()
    np.testing.assert_array_equal(np.flatnonzero(ds.timeouts), [199, 399, 599, 799, 999])
    starts = ds.observations[::200]
    assert (starts[:, 0] >= -2 * math.pi).all() and (starts[:, 0] <= 4 * math.pi).all()
    assert (np.abs(starts[:, 1]) <= 15).all()
    np.testing.assert_allclose(ds.initial_observations, starts)
    a = ds.actions[:, 0]
    assert a.min() >= -2.5 and a.max() <= 2.5 and a.min() < -2.4 and a.max() > 2.4
    assert abs(a.mean()) < 0.25  # U[-2.5, 2.5]: std of the mean of 1000 draws is 0.046
    np.testing.assert_allclose(ds.next_observations, pendulum_step(ds.observations, ds.actions),
                               rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(ds.rewards, pendulum_reward(ds.observations, ds.actions), atol=1e-7)
    ends = np.zeros(1000, bool)
    ends[199::200] = True
    np.testing.assert_array_equal(ds.next_observations[:-1][~ends[:-1]], ds.observations[1:][~ends[:-1]])
    again = generate_offline_dataset(seed=0)
    np.testing.assert_array_equal(again.observations, ds.observations)
    np.testing.assert_array_equal(again.actions, ds.actions)
    other = generate_offline_dataset(seed=1)
    assert not np.allclose(other.observations[:5], ds.observations[:5])
    small = generate_offline_dataset(seed=2, num_episodes=3, episode_length=10, low_torque=0.0, high_torque=1.0)
    assert small.size == 30 and small.num_episodes == 3
    assert small.actions.min() >= 0.0 and small.actions.max() <= 1.0
    with pytest.raises(ValueError, match="low_torque"):
        generate_offline_dataset(low_torque=1.0, high_torque=0.0)


# ----------------------------------------------------------------------------- returns
def test_true_return_equals_python_loop():
    key = jax.random.PRNGKey(4)
    mean, se, returns = true_return(_zero_policy, key, num_episodes=4, horizon=30, gamma=0.9)
    k_init, _ = jax.random.split(key)
    s0 = np.asarray(evaluation_initial_states(k_init, 4))
    for i in range(4):
        th, thdot = map(float, s0[i])
        ret = 0.0
        for t in range(30):
            ret += 0.9**t * -(1 - math.exp(-th * th))
            th, thdot = _step_reference(th, thdot, 0.0)
        np.testing.assert_allclose(returns[i], ret, rtol=1e-5)
    np.testing.assert_allclose(mean, returns.mean(), rtol=1e-6)
    np.testing.assert_allclose(se, returns.std(ddof=1) / 2.0, rtol=1e-6)


# ----------------------------------------------------------------------------- policy
def test_lqr_gain_solves_riccati():
    a, b = pendulum_policy.linearised_dynamics()
    np.testing.assert_allclose(a, [[1.15, 0.0997], [1.5, 0.997]], atol=1e-12)
    np.testing.assert_allclose(b, [[0.03], [0.3]], atol=1e-12)
    q, r = np.diag([1.0, 0.1]), np.array([[1.0]])
    p = scipy.linalg.solve_discrete_are(a, b, q, r)
    k_want = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)[0]
    k = pendulum_policy.lqr_gain((1.0, 0.1), 1.0)
    np.testing.assert_allclose(k, k_want, rtol=1e-6)
    assert np.abs(np.linalg.eigvals(a - b @ k[None])).max() < 1.0
    # The linearisation is the Jacobian of pendulum_step at the upright state.
    jac_s = jax.jacobian(lambda s: pendulum_step(s, jnp.zeros(1)))(jnp.zeros(2))
    jac_a = jax.jacobian(lambda u: pendulum_step(jnp.zeros(2), u))(jnp.zeros(1))
    np.testing.assert_allclose(jac_s, a, atol=1e-5)
    np.testing.assert_allclose(jac_a, b, atol=1e-6)


def test_swing_up_policy_reaches_and_holds_upright():
    # First call inside a jitted rollout: the value table must not leak tracers.
    pendulum_policy._default_policy.cache_clear()
    pendulum_policy.value_table.cache_clear()
    s0 = evaluation_initial_states(jax.random.PRNGKey(0), 100)
    states, actions, _ = jax.jit(lambda s: rollout(swing_up_policy, jax.random.PRNGKey(1), s))(s0)
    final = np.asarray(states[-1])
    ok = (np.abs(final[:, 0]) < 0.1) & (np.abs(final[:, 1]) < 0.5)
    assert ok.mean() >= 0.95, f"only {ok.mean():.2f} of the episodes end upright"
    assert np.abs(np.asarray(actions)).max() <= 2.5
    # The upright angle reached is 0 itself, not +-2 pi (the angle is not wrapped).
    assert np.abs(final[:, 0]).max() < 0.1

    mean, se, returns = true_return(swing_up_policy, jax.random.PRNGKey(0))
    zero_mean, _, _ = true_return(_zero_policy, jax.random.PRNGKey(0))
    # Measured (CPU, float32): -13.97 +- 0.26; zero torque: -86.56.
    assert mean > -15.0, mean
    assert zero_mean < -80.0
    assert mean > zero_mean + 60.0
    assert returns.shape == (100,) and 0 < se < 1.0


def test_energy_policy_and_stochastic_policy():
    energy = make_swing_up_policy(method="energy")
    mean, _, _ = true_return(energy, jax.random.PRNGKey(0))
    assert mean > -18.5, mean  # measured -16.33
    s0 = offline_initial_states(jax.random.PRNGKey(3), 200)  # far from the hanging start
    states, _, _ = jax.jit(lambda s: rollout(energy, jax.random.PRNGKey(0), s, 300))(s0)
    final = np.asarray(states[-1])
    assert ((np.abs(final[:, 0]) < 0.1) & (np.abs(final[:, 1]) < 0.5)).mean() >= 0.95

    noisy = make_swing_up_policy(noise_std=0.5)
    obs = jnp.array([[3.0, 0.0], [0.05, 0.1], [-2.0, 4.0]])
    a1 = np.asarray(noisy(obs, jax.random.PRNGKey(0)))
    a2 = np.asarray(noisy(obs, jax.random.PRNGKey(1)))
    assert a1.shape == (3, 1) and np.abs(a1).max() <= 2.5
    assert not np.allclose(a1, a2)
    np.testing.assert_array_equal(a1, noisy(obs, jax.random.PRNGKey(0)))
    np.testing.assert_array_equal(swing_up_policy(obs, jax.random.PRNGKey(0)),
                                  swing_up_policy(obs, jax.random.PRNGKey(5)))
    noisy_mean, _, _ = true_return(noisy, jax.random.PRNGKey(0))
    assert noisy_mean > -20.0, noisy_mean  # measured -16.5
    # Near the top the hold is the LQR: u = -K x.
    k = pendulum_policy.lqr_gain()
    x = jnp.array([[0.05, -0.2]])
    np.testing.assert_allclose(swing_up_policy(x, None), [[-(k[0] * 0.05 - k[1] * 0.2)]], rtol=1e-5)
    with pytest.raises(ValueError, match="method"):
        make_swing_up_policy(method="sac")


def test_exports():
    """The public names are exactly __all__ and each is its defining module's object."""
    from wme.envs import pendulum

    ns = {}
    exec("from wme.envs import *", ns)  # fails on a name in __all__ that the package does not define
    public = {k: v for k, v in ns.items() if not k.startswith("__")}
    assert sorted(public) == sorted(envs.__all__)
    for name, obj in public.items():
        home = pendulum_policy if name in ("SwingUpConfig", "lqr_gain", "make_swing_up_policy", "swing_up_policy") \
            else pendulum
        assert getattr(home, name) is obj, name
    assert {"pendulum_step", "pendulum_reward", "step_fn", "WMEPendulumEnv", "swing_up_policy", "make_swing_up_policy",
            "generate_offline_dataset", "true_return", "evaluation_initial_states", "offline_initial_states"} <= set(public)
    # and the exported functions work together: one step from (th, thdot) = (0, 0) at zero torque stays put
    s0 = jnp.zeros((1, envs.STATE_DIM))
    np.testing.assert_allclose(np.asarray(envs.pendulum_step(s0, jnp.zeros((1, envs.ACTION_DIM)))), s0, atol=1e-6)
    assert float(envs.pendulum_reward(s0, jnp.zeros((1, 1)))[0]) == 0.0
    assert envs.GAMMA == 0.99 and envs.EPISODE_LENGTH == 200 and envs.MAX_TORQUE == 2.5
