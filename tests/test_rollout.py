"""Tests of wme.rollout and wme.envs.termination against exact answers.

Tabular answers come from wme.envs.tabular (linear solves); the termination rules
are compared with gymnasium's own ``terminated`` flag.
"""

from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme import rollout as ro
from wme.envs import tabular as tb
from wme.envs.termination import canonical_task_name, get_termination_fn

GAMMA = 0.9
N_STATES, N_ACTIONS = 5, 2


@pytest.fixture(scope="module")
def mdp():
    return tb.random_mdp(jax.random.PRNGKey(0), N_STATES, N_ACTIONS, gamma=GAMMA)


@pytest.fixture(scope="module")
def adapters(mdp):
    # Build once so every test reuses the same static callables (one compilation).
    return mdp.step_fn(), mdp.policy(), mdp.init_fn()


def _per_chain_histograms(obs_tc1, n):
    idx = np.asarray(obs_tc1[..., 0]).round().astype(int)  # (T, C)
    onehot = np.eye(n)[idx]  # (T, C, n)
    return onehot.mean(axis=0)  # (C, n): chains are independent


def _histogram_error(obs_tc1, d):
    """Max abs error of the pooled histogram and its max z-score; the standard error
    comes from the spread of the independent per-chain histograms."""
    per_chain = _per_chain_histograms(obs_tc1, d.size)
    pooled = per_chain.mean(axis=0)
    se = per_chain.std(axis=0, ddof=1) / np.sqrt(per_chain.shape[0])
    err = np.abs(pooled - d)
    return err.max(), (err / se).max()


# ----------------------------------------------------------------------------------
# restart chain


def test_restart_chain_matches_exact_discounted_distribution(mdp, adapters):
    step, pol, init = adapters
    d = np.asarray(mdp.state_distribution())
    samples = ro.restart_chain(
        jax.random.PRNGKey(1), step, pol, init, gamma=GAMMA, num_chains=256, num_steps=2000
    )
    assert samples.obs.shape == (2000, 256, 1)
    max_err, max_z = _histogram_error(samples.obs, d)
    # Calibrated over 10 seeds: max error 0.0004-0.0022 (standard error ~0.001).
    assert max_err < 0.006, max_err
    assert max_z < 5.0, max_z

    # joint (s, a) law d(s) pi(a|s)
    s = np.asarray(samples.obs[..., 0]).round().astype(int).ravel()
    a = np.asarray(samples.actions[..., 0]).round().astype(int).ravel()
    joint = np.bincount(s * N_ACTIONS + a, minlength=N_STATES * N_ACTIONS) / s.size
    d_sa = np.asarray(mdp.state_action_distribution()).ravel()
    assert np.abs(joint - d_sa).max() < 0.006
    # restarts happen with probability 1 - gamma (no terminations here)
    assert abs(float(samples.continued.mean()) - GAMMA) < 0.003

    # The test can fail: a chain run with the wrong discount samples another law.
    wrong = ro.restart_chain(
        jax.random.PRNGKey(2), step, pol, init, gamma=0.5, num_chains=256, num_steps=2000
    )
    wrong_err, _ = _histogram_error(wrong.obs, d)
    assert wrong_err > 0.06, wrong_err  # observed 0.12, i.e. ~100 standard errors
    d_half = np.asarray(tb.discounted_state_distribution(mdp.theta, mdp.pi, mdp.rho, 0.5))
    assert _histogram_error(wrong.obs, d_half)[0] < 0.006


def test_restart_chain_bookkeeping(mdp, adapters):
    step, pol, init = adapters
    s = ro.restart_chain(
        jax.random.PRNGKey(3), step, pol, init, gamma=GAMMA, num_chains=16, num_steps=200, burn_in=5
    )
    assert s.actions.shape == (200, 16, 1) and s.rewards.shape == (200, 16)
    for field in ("continued", "terminated", "diverged"):
        assert getattr(s, field).dtype == jnp.bool_
    # the next chain state is the next recorded state
    np.testing.assert_array_equal(np.asarray(s.chain_next_obs[:-1]), np.asarray(s.obs[1:]))
    cont = np.asarray(s.continued)
    np.testing.assert_array_equal(
        np.asarray(s.chain_next_obs)[cont], np.asarray(s.next_obs)[cont]
    )
    # rewards are the table's r(s, a)
    si = np.asarray(s.obs[..., 0]).astype(int)
    ai = np.asarray(s.actions[..., 0]).astype(int)
    np.testing.assert_allclose(np.asarray(s.rewards), np.asarray(mdp.reward)[si, ai], rtol=1e-6)
    flat = s.flatten()
    assert flat.obs.shape == (3200, 1) and flat.continued.shape == (3200,)
    np.testing.assert_array_equal(np.asarray(flat.obs[16:32]), np.asarray(s.obs[1]))
    # deterministic given the key
    s2 = ro.restart_chain(
        jax.random.PRNGKey(3), step, pol, init, gamma=GAMMA, num_chains=16, num_steps=200, burn_in=5
    )
    np.testing.assert_array_equal(np.asarray(s.obs), np.asarray(s2.obs))


def test_restart_chain_with_termination_samples_exact_law(mdp, adapters):
    """Transitions into state k terminate; the chain's law is then
    d_k proportional to rho^T (I - gamma Q)^{-1}, Q = P_pi with column k zeroed."""
    step, pol, init = adapters
    k = 3

    def term_fn(obs, action, next_obs):
        return jnp.round(next_obs[:, 0]) == k

    p_pi = np.asarray(tb.state_transition_under_pi(mdp.theta, mdp.pi), np.float64)
    q = p_pi.copy()
    q[:, k] = 0.0
    law = np.linalg.solve((np.eye(N_STATES) - GAMMA * q).T, np.asarray(mdp.rho, np.float64))
    law /= law.sum()
    s = ro.restart_chain(
        jax.random.PRNGKey(4), step, pol, init, gamma=GAMMA, num_chains=256, num_steps=1000,
        termination_fn=term_fn,
    )
    max_err, max_z = _histogram_error(s.obs, law)
    assert max_err < 0.008 and max_z < 5.0, (max_err, max_z)
    term = np.asarray(s.terminated)
    assert term.any()
    assert not np.asarray(s.continued)[term].any()
    np.testing.assert_array_equal(term, np.asarray(s.next_obs[..., 0]).round() == k)
    # the plain d differs from this law (so the check above has power)
    assert np.abs(np.asarray(mdp.state_distribution()) - law).max() > 0.05


def test_default_burn_in_and_tv_bound(mdp):
    assert ro.default_burn_in(0.9) == 66  # 0.9^66 = 9.6e-4 <= 1e-3 < 0.9^65
    assert ro.default_burn_in(0.99) == 688
    assert ro.default_burn_in(0.9999) == 5000  # capped
    assert ro.default_burn_in(0.0) == 0
    # exact marginal of the chain started from rho: mu_n = rho^T K^n with
    # K = gamma P_pi + (1-gamma) 1 rho^T; TV(mu_n, d) <= gamma^n
    p_pi = np.asarray(tb.state_transition_under_pi(mdp.theta, mdp.pi), np.float64)
    rho = np.asarray(mdp.rho, np.float64)
    kern = GAMMA * p_pi + (1 - GAMMA) * np.outer(np.ones(N_STATES), rho)
    d = np.asarray(mdp.state_distribution(), np.float64)
    mu = rho.copy()
    for n in range(1, 80):
        mu = mu @ kern
        tv = 0.5 * np.abs(mu - d).sum()
        assert tv <= GAMMA**n + 1e-6, (n, tv)


def test_restart_chain_under_outer_jit_traces_once(mdp):
    """The documented pattern for a model whose parameters change: close over them
    inside an outer jit; new parameters reuse the compilation."""
    traces = []
    pol, init = mdp.policy(), mdp.init_fn()

    @jax.jit
    def simulate(theta, key):
        traces.append(1)
        s = ro.restart_chain(key, tb.make_step_fn(theta, mdp.reward), pol, init, gamma=GAMMA,
                             num_chains=64, num_steps=500)
        return jnp.mean(jax.nn.one_hot(s.obs[..., 0].astype(jnp.int32), N_STATES), axis=(0, 1))

    other = mdp.theta[::-1]  # a different model
    for theta, key in ((mdp.theta, 0), (other, 1)):
        hist = np.asarray(simulate(theta, jax.random.PRNGKey(key)))
        d = np.asarray(tb.discounted_state_distribution(theta, mdp.pi, mdp.rho, GAMMA))
        assert np.abs(hist - d).max() < 0.03
    assert len(traces) == 1


def test_restart_chain_rejects_bad_arguments(adapters):
    step, pol, init = adapters
    with pytest.raises(ValueError, match="gamma"):
        ro.restart_chain(jax.random.PRNGKey(0), step, pol, init, gamma=1.0, num_chains=2, num_steps=2)
    with pytest.raises(ValueError, match="num_chains"):
        ro.restart_chain(jax.random.PRNGKey(0), step, pol, init, gamma=0.5, num_chains=0, num_steps=2)


# ----------------------------------------------------------------------------------
# divergence on a deterministic continuous toy system


def _zero_policy(obs, key):
    return jnp.zeros((obs.shape[0], 1), obs.dtype)


def _zero_init(key, n):
    return jnp.zeros((n, 1), jnp.float32)


def _doubling_step(obs, action, key):  # 0, 1, 3, 7, ..., 63, 127: diverges past 100
    return 2.0 * obs + 1.0, obs[:, 0] + 1.0


def _nan_step(obs, action, key):
    nxt = jnp.where(obs > 10.0, jnp.nan, 2.0 * obs + 1.0)
    return nxt, obs[:, 0]


def test_restart_chain_divergence_restarts_and_keeps_obs():
    s = ro.restart_chain(
        jax.random.PRNGKey(5), _doubling_step, _zero_policy, _zero_init, gamma=0.99,
        num_chains=8, num_steps=300, burn_in=0, max_abs_state=100.0,
    )
    obs, nxt = np.asarray(s.obs[..., 0]), np.asarray(s.next_obs[..., 0])
    div = np.asarray(s.diverged)
    np.testing.assert_array_equal(div, 2 * obs + 1 > 100)
    assert div.sum() > 10
    np.testing.assert_array_equal(nxt[div], obs[div])  # next_obs set to obs
    np.testing.assert_array_equal(np.asarray(s.rewards)[div], 0.0)
    assert not np.asarray(s.continued)[div].any()
    np.testing.assert_array_equal(np.asarray(s.chain_next_obs[..., 0])[div], 0.0)  # restarted
    assert not np.asarray(s.terminated).any()
    assert np.abs(obs).max() <= 63

    s = ro.restart_chain(
        jax.random.PRNGKey(6), _nan_step, _zero_policy, _zero_init, gamma=0.99,
        num_chains=8, num_steps=300, burn_in=0,
    )
    obs = np.asarray(s.obs[..., 0])
    np.testing.assert_array_equal(np.asarray(s.diverged), obs > 10)
    assert np.isfinite(np.asarray(s.next_obs)).all() and np.isfinite(np.asarray(s.chain_next_obs)).all()

    # reward threshold
    s = ro.restart_chain(
        jax.random.PRNGKey(7), _doubling_step, _zero_policy, _zero_init, gamma=0.99,
        num_chains=4, num_steps=100, burn_in=0, max_abs_reward=7.5,
    )
    np.testing.assert_array_equal(np.asarray(s.diverged), np.asarray(s.obs[..., 0]) + 1 > 7.5)


# ----------------------------------------------------------------------------------
# Monte-Carlo returns


def test_discounted_returns_matches_exact_eta(mdp, adapters):
    step, pol, init = adapters
    eta = float(mdp.expected_return())
    mean, se = ro.return_estimate(
        jax.random.PRNGKey(8), step, pol, init, gamma=GAMMA, horizon=150, num_episodes=8192
    )
    mean, se = float(mean), float(se)
    # truncation bias <= 0.9^150 / 0.1 = 1.4e-6, negligible
    assert 0.0 < se < 0.05, se
    assert abs(mean - eta) < 4 * se, (mean, eta, se)
    returns, info = ro.discounted_returns(
        jax.random.PRNGKey(8), step, pol, init, gamma=GAMMA, horizon=150, num_episodes=8192
    )
    assert returns.shape == (8192,)
    np.testing.assert_array_equal(np.asarray(info["lengths"]), 150)
    assert not np.asarray(info["terminated"]).any()


def _counter_step(obs, action, key):
    return obs + 1.0, jnp.ones(obs.shape[:1], obs.dtype)


def _counter_term(obs, action, next_obs):
    return next_obs[:, 0] >= 5.0


def test_discounted_returns_stop_at_termination_and_divergence():
    g = 0.9
    rets, info = ro.discounted_returns(
        jax.random.PRNGKey(0), _counter_step, _zero_policy, _zero_init, gamma=g, horizon=20,
        num_episodes=3, termination_fn=_counter_term,
    )
    # steps 0..4 (the terminating step's reward counts)
    np.testing.assert_allclose(np.asarray(rets), sum(g**t for t in range(5)), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(info["lengths"]), 5)
    assert np.asarray(info["terminated"]).all() and not np.asarray(info["diverged"]).any()

    def nan_at_2(obs, action, key):
        return jnp.where(obs >= 2.0, jnp.nan, obs + 1.0), jnp.ones(obs.shape[:1])

    rets, info = ro.discounted_returns(
        jax.random.PRNGKey(0), nan_at_2, _zero_policy, _zero_init, gamma=g, horizon=20,
        num_episodes=3,
    )
    np.testing.assert_allclose(np.asarray(rets), 1.0 + g, rtol=1e-6)  # diverging step excluded
    np.testing.assert_array_equal(np.asarray(info["lengths"]), 2)
    assert np.asarray(info["diverged"]).all() and not np.asarray(info["terminated"]).any()

    def huge_at_3(obs, action, key):
        return jnp.where(obs >= 3.0, 1e12, obs + 1.0), jnp.ones(obs.shape[:1])

    rets, _ = ro.discounted_returns(
        jax.random.PRNGKey(0), huge_at_3, _zero_policy, _zero_init, gamma=g, horizon=20,
        num_episodes=2,
    )
    np.testing.assert_allclose(np.asarray(rets), 1.0 + g + g**2, rtol=1e-6)

    # the state box: the counter visits 1, 2, 3, 4, ...; with high = 3 the states 1, 2, 3 are inside
    # (their rewards count) and the step reaching 4 diverges (its reward does not count)
    box = (jnp.asarray([-1.0]), jnp.asarray([3.0]))
    rets, info = ro.discounted_returns(
        jax.random.PRNGKey(0), _counter_step, _zero_policy, _zero_init, gamma=g, horizon=20,
        num_episodes=3, state_bounds=box,
    )
    np.testing.assert_allclose(np.asarray(rets), 1.0 + g + g**2, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(info["lengths"]), 3)
    assert np.asarray(info["diverged"]).all() and not np.asarray(info["terminated"]).any()
    # max_abs_state still applies inside a wider box: |s| > 2.5 diverges at the state 3
    rets, info = ro.discounted_returns(
        jax.random.PRNGKey(0), _counter_step, _zero_policy, _zero_init, gamma=g, horizon=20,
        num_episodes=3, state_bounds=(jnp.asarray([-10.0]), jnp.asarray([10.0])), max_abs_state=2.5,
    )
    np.testing.assert_allclose(np.asarray(rets), 1.0 + g, rtol=1e-6)
    # the lower end: a counter going down from 0 leaves [-2, 5] on the step reaching -3
    down = lambda obs, action, key: (obs - 1.0, jnp.ones(obs.shape[:1], obs.dtype))  # noqa: E731
    rets, info = ro.discounted_returns(
        jax.random.PRNGKey(0), down, _zero_policy, _zero_init, gamma=g, horizon=20,
        num_episodes=2, state_bounds=(np.array([-2.0], np.float32), np.array([5.0], np.float32)),
    )
    np.testing.assert_allclose(np.asarray(rets), 1.0 + g, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(info["lengths"]), 2)
    with pytest.raises(ValueError, match="state_bounds have 2 dimensions but the states have 1"):
        ro.discounted_returns(jax.random.PRNGKey(0), _counter_step, _zero_policy, _zero_init, gamma=g,
                              horizon=5, num_episodes=2, state_bounds=(jnp.zeros(2), jnp.ones(2)))


def test_divergence_bounds_on_a_hand_made_array():
    obs = np.array([[0.0, 5.0, 1.0], [2.0, 5.0, 3.0]], np.float32)
    nxt = np.array([[1.0, 5.0, -1.0]], np.float32)
    # ranges over obs and next_obs: [0, 2] (2), [5, 5] (0 -> floor 1), [-1, 3] (4)
    low, high = ro.divergence_bounds(obs, 0.5, next_observations=nxt)
    assert low.dtype == high.dtype == np.float32 and low.shape == high.shape == (3,)
    np.testing.assert_array_equal(low, [0.0 - 0.5 * 2, 5.0 - 0.5 * 1, -1.0 - 0.5 * 4])
    np.testing.assert_array_equal(high, [2.0 + 0.5 * 2, 5.0 + 0.5 * 1, 3.0 + 0.5 * 4])
    # the default factor 1.0 and width floor 1.0, observations only
    assert ro.DEFAULT_DIVERGENCE_FACTOR == 1.0 and ro.DIVERGENCE_MIN_WIDTH == 1.0
    low, high = ro.divergence_bounds(obs)
    np.testing.assert_array_equal(low, [-2.0, 4.0, -1.0])
    np.testing.assert_array_equal(high, [4.0, 6.0, 5.0])
    low, high = ro.divergence_bounds(obs, 1.0, min_width=4.0)  # the floor also lifts dimension 0
    np.testing.assert_array_equal(low, [-4.0, 1.0, -3.0])
    low, high = ro.divergence_bounds(obs, None)  # the old rule: no box
    assert np.isneginf(low).all() and np.isposinf(high).all() and low.shape == (3,)
    with pytest.raises(ValueError, match="factor must be a finite number >= 0"):
        ro.divergence_bounds(obs, -1.0)
    with pytest.raises(ValueError, match="shape \\(N, S\\)"):
        ro.divergence_bounds(obs[0])
    with pytest.raises(ValueError, match="next_observations must have shape"):
        ro.divergence_bounds(obs, 1.0, next_observations=nxt[:, :2])
    with pytest.raises(ValueError, match="non-finite"):
        ro.divergence_bounds(np.array([[0.0], [np.inf]]))


def test_warn_if_diverged_threshold():
    assert ro.DIVERGED_WARN_FRACTION == 0.05
    assert not ro.warn_if_diverged(0.05, "the episodes", 1.0, "factor=")  # not above 5 %
    with pytest.warns(RuntimeWarning, match=r"6\.0% of the episodes diverged .*factor=1 .*Change the rule with X"):
        assert ro.warn_if_diverged(0.06, "the episodes", 1.0, "X")
    assert ro.diverged_fraction(np.array([True, False, False, False])) == 0.25


# ----------------------------------------------------------------------------------
# branched rollouts


def test_branched_rollout_shapes_and_valid_masks():
    start = jnp.arange(6, dtype=jnp.float32)[:, None]  # 0..5
    h = 6
    r = ro.branched_rollout(
        jax.random.PRNGKey(0), _counter_step, _zero_policy, start, horizon=h,
        termination_fn=_counter_term,
    )
    assert r.obs.shape == (h, 6, 1) and r.actions.shape == (h, 6, 1)
    assert r.rewards.shape == r.valid.shape == r.terminals.shape == (h, 6)
    steps = np.arange(h)[:, None]
    b = np.arange(6)[None, :]
    end = np.maximum(4 - b, 0)  # start b reaches >= 5 on step 4 - b (b = 5: at once)
    np.testing.assert_array_equal(np.asarray(r.valid), steps <= end)
    np.testing.assert_array_equal(np.asarray(r.terminals), steps == end)
    np.testing.assert_array_equal(np.asarray(r.obs[0, :, 0]), np.arange(6))
    valid = np.asarray(r.valid)
    np.testing.assert_array_equal(
        np.asarray(r.next_obs[..., 0])[valid], np.asarray(r.obs[..., 0])[valid] + 1
    )
    assert r.flatten().obs.shape == (h * 6, 1)

    def nan_at_3(obs, action, key):
        return jnp.where(obs >= 3.0, jnp.nan, obs + 1.0), jnp.ones(obs.shape[:1])

    r = ro.branched_rollout(jax.random.PRNGKey(0), nan_at_3, _zero_policy, start, horizon=h)
    div_step = np.maximum(3 - b, 0)
    np.testing.assert_array_equal(np.asarray(r.diverged), steps == div_step)
    np.testing.assert_array_equal(np.asarray(r.valid), steps < div_step)
    assert not np.asarray(r.terminals).any()
    np.testing.assert_array_equal(
        np.asarray(r.next_obs[..., 0])[np.asarray(r.diverged)],
        np.asarray(r.obs[..., 0])[np.asarray(r.diverged)],
    )
    assert np.isfinite(np.asarray(r.next_obs)).all()

    # a box [-1, 4.5] x ...: start b reaches 5 (outside) on step 4 - b; that step diverges
    r = ro.branched_rollout(jax.random.PRNGKey(0), _counter_step, _zero_policy, start, horizon=h,
                            state_bounds=(jnp.asarray([-1.0]), jnp.asarray([4.5])))
    out_step = np.maximum(4 - b, 0)
    np.testing.assert_array_equal(np.asarray(r.diverged), steps == out_step)
    np.testing.assert_array_equal(np.asarray(r.valid), steps < out_step)
    np.testing.assert_array_equal(np.asarray(r.rewards)[np.asarray(r.diverged)], 0.0)


# ----------------------------------------------------------------------------------
# termination rules


def _rule(env_id, next_obs):
    """wme's termination rule on a stack of next observations (K, S) -> (K,) bool."""
    n = jnp.asarray(np.stack(next_obs), jnp.float32)
    return np.asarray(get_termination_fn(env_id)(n, None, n))


def _healthy_with_clipped_velocities(u, qpos, qvel):
    """gymnasium's is_healthy for the state whose velocities are clipped to [-10, 10], i.e. the state
    as far as the observation shows it (restores the original state afterwards)."""
    u.set_state(qpos, np.clip(qvel, -10.0, 10.0))
    healthy = bool(u.is_healthy)
    u.set_state(qpos, qvel)
    return healthy


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5"])
def test_termination_rules_agree_with_gymnasium(env_id):
    """Random rollouts from several seeds, states with forced large velocities (set_state) and
    states with NaN / inf entries: wme's rule against gymnasium's own terminated flag / is_healthy.
    The two documented deviations are asserted exactly: Hopper's state range applies to the
    unclipped velocities in gymnasium (the rule sees the observation's [-10, 10] clip, so it
    disagrees exactly when some |qvel| >= 100), and the rule also ends on any non-finite entry
    of the observation (Walker2d's gymnasium check reads only z and the angle)."""
    env = gym.make(env_id)
    u = env.unwrapped
    hopper = env_id.startswith("Hopper")
    # 1. random rollouts from five seeds: the terminated flag, exactly
    nxt, flags = [], []
    for seed in range(5):
        env.action_space.seed(seed)
        env.reset(seed=seed)
        for _ in range(100):
            next_obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            nxt.append(next_obs)
            flags.append(terminated)
            if terminated or truncated:
                env.reset()
    flags = np.asarray(flags)
    assert 10 < flags.sum() < len(flags) - 10  # both outcomes occur
    np.testing.assert_array_equal(_rule(env_id, nxt), flags)

    # 2. forced velocities from 0 to 1e6 on one or all joints, checked at the state and after one step
    rng = np.random.default_rng(0)
    at_state, after_step = [], []  # (next_obs, gym unhealthy, unhealthy with clipped qvel, max |qvel|)
    for seed in range(4):
        env.reset(seed=100 + seed)
        qpos0, qvel0 = u.data.qpos.copy(), u.data.qvel.copy()
        for scale in (0.0, 5.0, 50.0, 99.0, 150.0, 1e3, 1e6):
            for joints in (rng.integers(u.model.nv, size=1), np.arange(u.model.nv)):
                qvel = qvel0.copy()
                qvel[joints] = scale * rng.choice([-1.0, 1.0], size=joints.size)
                u.set_state(qpos0, qvel)
                at_state.append((u._get_obs(), not u.is_healthy, not _healthy_with_clipped_velocities(u, qpos0, qvel),
                                 np.abs(qvel).max()))
                next_obs, _, terminated, _, _ = env.step(env.action_space.sample())
                qp, qv = u.data.qpos.copy(), u.data.qvel.copy()
                assert terminated == (not u.is_healthy)
                after_step.append((next_obs, terminated, not _healthy_with_clipped_velocities(u, qp, qv),
                                   np.abs(qv).max()))
    for rows in (at_state, after_step):
        obs, gym_done, clipped_done, vmax = (np.asarray(x) for x in zip(*rows))
        done = _rule(env_id, list(obs))
        np.testing.assert_array_equal(done, clipped_done)  # the rule is gymnasium's on what obs shows
        small = vmax < 100.0
        np.testing.assert_array_equal(done[small], gym_done[small])  # and gymnasium's own, below |qvel| 100
        if hopper:  # the documented deviation, and only it: |qvel| >= 100 is unhealthy in gymnasium
            assert np.all(gym_done[~small])
        else:
            np.testing.assert_array_equal(done, gym_done)
    if hopper:  # the deviation case was exercised: unhealthy in gymnasium, healthy as observed
        assert any(r[1] and not r[2] for r in at_state)
    assert 0 < sum(r[1] for r in after_step) < len(after_step)  # both outcomes after the step

    # 3. NaN or +-inf in each coordinate of qpos and qvel (no step: MuJoCo would reset such a state)
    env.reset(seed=7)
    qpos0, qvel0 = u.data.qpos.copy(), u.data.qvel.copy()
    rows = []
    for bad in (np.nan, np.inf, -np.inf):
        for part, j in [("qpos", j) for j in range(u.model.nq)] + [("qvel", j) for j in range(u.model.nv)]:
            qpos, qvel = qpos0.copy(), qvel0.copy()
            (qpos if part == "qpos" else qvel)[j] = bad
            u.set_state(qpos, qvel)
            rows.append((u._get_obs(), not u.is_healthy, not _healthy_with_clipped_velocities(u, qpos, qvel),
                         part == "qpos" and j == 0, part == "qvel" and np.isinf(bad), part == "qpos" and j in (1, 2)))
    obs, gym_done, clipped_done, x_pos, inf_vel, z_or_angle = (np.asarray(x) for x in zip(*rows))
    done = _rule(env_id, list(obs))
    finite = np.array([np.all(np.isfinite(o)) for o in obs])
    # the observation holds every coordinate but the x position, and clips an infinite velocity to +-10
    np.testing.assert_array_equal(finite, x_pos | inf_vel)
    assert done[~finite].all()  # any NaN / inf in the observation ends the episode
    np.testing.assert_array_equal(done, clipped_done | ~finite)
    if hopper:  # gymnasium checks every coordinate: they agree but on the infinite velocities (|qvel| >= 100)
        np.testing.assert_array_equal(gym_done, ~x_pos)
        np.testing.assert_array_equal(done != gym_done, inf_vel)
    else:  # gymnasium reads only z = qpos[1] and the angle qpos[2]; the rule ends on any non-finite entry
        np.testing.assert_array_equal(gym_done, z_or_angle)
        np.testing.assert_array_equal(done, gym_done | ~finite)
    env.close()


def test_non_terminating_tasks_and_non_finite_states():
    obs = jnp.zeros((3, 17))
    nxt = jnp.zeros((3, 17)).at[1, 4].set(jnp.nan).at[2, 0].set(jnp.inf)
    act = jnp.zeros((3, 6))
    for task in ("halfcheetah", "HalfCheetah-v5", "pendulum", "Pendulum-v1"):
        np.testing.assert_array_equal(np.asarray(get_termination_fn(task)(obs, act, nxt)),
                                      [False, True, True])
    healthy_hopper = jnp.zeros((2, 11)).at[:, 0].set(1.25)
    bad = healthy_hopper.at[1, 5].set(jnp.nan)
    np.testing.assert_array_equal(
        np.asarray(get_termination_fn("hopper")(obs[:2, :11], act[:2, :3], bad)), [False, True]
    )
    # Hopper range edges: z must exceed 0.7, |angle| < 0.2, others within +-100
    cases = jnp.zeros((4, 11)).at[:, 0].set(1.0)
    cases = cases.at[1, 0].set(0.7).at[2, 1].set(0.2).at[3, 7].set(100.0)
    np.testing.assert_array_equal(
        np.asarray(get_termination_fn("hopper")(cases, None, cases)), [False, True, True, True]
    )
    walker = jnp.zeros((4, 17)).at[:, 0].set(1.2)
    walker = walker.at[1, 0].set(2.0).at[2, 1].set(-1.0).at[3, 10].set(1e3)
    np.testing.assert_array_equal(
        np.asarray(get_termination_fn("walker2d")(walker, None, walker)), [False, True, True, False]
    )


def test_termination_task_names():
    assert canonical_task_name("hopper-medium") == "hopper"
    assert canonical_task_name("Hopper-v5") == "hopper"
    assert canonical_task_name("halfcheetah-medium-expert-v2") == "halfcheetah"
    assert canonical_task_name("mujoco/walker2d/medium-v0") == "walker2d"
    assert canonical_task_name("PENDULUM") == "pendulum"
    with pytest.raises(ValueError, match="known tasks are"):
        get_termination_fn("ant-medium-v2")
