"""wme's JAX FQE (wme.baselines.fqe_jax): closed-form values on problems whose Q^pi is known, state by state;
d3rlpy's FQE side by side on the same problem; the batched fit of K policies against K single fits; a
stochastic policy through its action draws; bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wme.baselines import FQEConfig, fqe_evaluate, fqe_evaluate_batch
from test_fqe import _constant  # the constant policy pi(s) = c
from wme.data import Dataset

GAMMA, LAM = 0.5, 0.9
CFG = FQEConfig(n_steps=1000, hidden_sizes=(32, 32), target_update_interval=50, learning_rate=1e-3, batch_size=64,
                observation_scaler=None)


def _linear_state_data(n_episodes=40, length=20, seed=0) -> Dataset:
    """s in R^2, s' = LAM s + 0.1 eps (not clipped), actions uniform in [-1, 1], r = s_0 - a^2, episodes ended by
    timeouts. For pi(s) = c: V(s) = s_0 / (1 - GAMMA LAM) - c^2 / (1 - GAMMA), so eta at a start s is V(s)."""
    rng = np.random.default_rng(seed)
    obs, act, nxt, to = [], [], [], []
    for _ in range(n_episodes):
        s = rng.uniform(-1, 1, 2)
        for t in range(length):
            a = rng.uniform(-1, 1, 1)
            s2 = LAM * s + 0.1 * rng.normal(size=2)
            obs.append(s), act.append(a), nxt.append(s2), to.append(t == length - 1)
            s = s2
    obs, act = np.asarray(obs, np.float32), np.asarray(act, np.float32)
    return Dataset(obs, act, obs[:, 0] - act[:, 0] ** 2, np.asarray(nxt, np.float32), np.zeros(len(obs), bool),
                   np.asarray(to, bool))


def _exact(data, c):
    return np.asarray(data.initial_observations, np.float64)[:, 0] / (1 - GAMMA * LAM) - c ** 2 / (1 - GAMMA)


def _close_to_exact(r, exact):
    """FQE's value at each start state against the exact one (start values spread over about +-1.8): within
    0.12 on average over the starts (both backends: 0.03-0.09 on seeds 0-3), correlated above 0.99 (the
    state-dependence followed), the estimate within 0.12 of the exact mean (both: |bias| <= 0.085)."""
    assert np.mean(np.abs(r.initial_values - exact)) < 0.12, (r.initial_values, exact)
    assert np.corrcoef(r.initial_values, exact)[0, 1] > 0.99
    assert r.estimate == pytest.approx(exact.mean(), abs=0.12)


def test_every_start_states_value_matches_the_closed_form():
    data = _linear_state_data()
    res = fqe_evaluate_batch(data, [_constant(0.0), _constant(0.9)], gamma=GAMMA, seed=0, config=CFG)
    for c, r in zip((0.0, 0.9), res):
        exact = _exact(data, c)
        assert r.initial_values.shape == exact.shape == (data.num_episodes,)
        _close_to_exact(r, exact)
        assert len(r.losses) == len(r.estimate_curve) == 10 and r.steps == 1000
        assert r.estimate_curve[-1] == pytest.approx(r.estimate, abs=1e-6)


def test_d3rlpy_side_by_side_on_the_same_problem():
    """The same settings in both backends: both close to the exact values, and the two estimates within 0.12
    of each other (0.005-0.05 apart on seeds 0-3)."""
    pytest.importorskip("d3rlpy")  # in the test install (the fqe extra); without it the reference is absent
    data = _linear_state_data()
    for c in (0.0, 0.9):
        ours = fqe_evaluate(data, _constant(c), gamma=GAMMA, seed=1, config=CFG)
        ref = fqe_evaluate(data, _constant(c), gamma=GAMMA, seed=1, config=FQEConfig(**{
            **{f: getattr(CFG, f) for f in ("n_steps", "hidden_sizes", "target_update_interval", "learning_rate",
                                            "batch_size", "observation_scaler")}, "backend": "d3rlpy"}))
        _close_to_exact(ref, _exact(data, c))
        _close_to_exact(ours, _exact(data, c))
        assert ours.estimate == pytest.approx(ref.estimate, abs=0.12)
        assert ours.steps == ref.steps and len(ours.estimate_curve) == len(ref.estimate_curve)


def test_the_batched_fit_equals_each_policys_own_fit():
    data = _linear_state_data(n_episodes=3, length=40)
    cfg = FQEConfig(n_steps=200, hidden_sizes=(16,), target_update_interval=20, learning_rate=1e-3, batch_size=32,
                    n_critics=2, observation_scaler="standard")
    pols = [_constant(0.0), _constant(0.5), lambda o, k: jnp.tanh(o[..., :1])]
    both = fqe_evaluate_batch(data, pols, gamma=0.9, seed=3, config=cfg)
    for p, b in zip(pols, both):
        alone = fqe_evaluate_batch(data, [p], gamma=0.9, seed=3, config=cfg)[0]
        np.testing.assert_allclose(alone.initial_values, b.initial_values, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(alone.estimate_curve, b.estimate_curve, rtol=1e-4, atol=1e-5)
    assert len({round(b.estimate, 4) for b in both}) == 3  # the policies' estimates differ
    # another seed: another initialisation and minibatch sequence
    other = fqe_evaluate_batch(data, pols[:1], gamma=0.9, seed=4, config=cfg)[0]
    assert other.estimate != both[0].estimate


def test_a_stochastic_policy_through_its_action_draws():
    """pi = uniform on [-1, 1] on the cost-of-action problem (r = -a^2): V = -(1/3) / (1 - gamma) whatever the
    state, and Q(s0, a) averaged over a ~ pi is V."""
    rng = np.random.default_rng(0)
    n, length = 8, 100
    obs = rng.uniform(-1, 1, (n * length, 2)).astype(np.float32)
    act = rng.uniform(-1, 1, (n * length, 1)).astype(np.float32)
    to = np.zeros(n * length, bool)
    to[length - 1::length] = True
    data = Dataset(obs, act, -(act[:, 0] ** 2), obs[::-1].copy(), np.zeros(n * length, bool), to)

    def uniform(o, key):
        return jax.random.uniform(key, o.shape[:-1] + (1,), jnp.float32, -1.0, 1.0)

    r = fqe_evaluate(data, uniform, gamma=GAMMA, seed=0, config=CFG, action_samples=16)
    assert r.estimate == pytest.approx(-(1 / 3) / (1 - GAMMA), abs=0.1)


def test_bad_input():
    data = _linear_state_data(n_episodes=2, length=10)
    with pytest.raises(ValueError, match="at least one policy"):
        fqe_evaluate_batch(data, [], config=CFG)
    with pytest.raises(ValueError, match="action_samples must be a positive integer"):
        fqe_evaluate_batch(data, [_constant(0.0)], config=CFG, action_samples=0)
    with pytest.raises(ValueError, match="gamma must be in"):
        fqe_evaluate_batch(data, [_constant(0.0)], gamma=1.0, config=CFG)
    with pytest.raises(ValueError, match="backend must be 'jax' or 'd3rlpy'"):
        FQEConfig(backend="torch")
    with pytest.raises(ValueError, match="actions of shape"):
        fqe_evaluate_batch(data, [_constant(0.0), lambda o, k: jnp.zeros(o.shape[:-1] + (2,))], config=CFG)
    with pytest.raises(ValueError, match="outside the task's bounds"):
        fqe_evaluate_batch(data, [_constant(2.0)], config=CFG, action_bounds=([-1.0], [1.0]))


def test_a_killed_fit_resumes_from_its_checkpoint_to_the_uninterrupted_result(tmp_path, monkeypatch):
    from wme.baselines import fqe_jax

    data = _linear_state_data(n_episodes=3, length=40)
    cfg = FQEConfig(n_steps=200, hidden_sizes=(16,), target_update_interval=20, learning_rate=1e-3, batch_size=32,
                    n_critics=2, observation_scaler="standard")
    pols = [_constant(0.0), _constant(0.5)]
    whole = fqe_evaluate_batch(data, pols, gamma=0.9, seed=3, config=cfg)
    ckpt = tmp_path / "fit.ckpt"
    save = fqe_jax._save_checkpoint

    def killed_after_part_4(path, fp, epoch, *a):
        save(path, fp, epoch, *a)
        if epoch == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(fqe_jax, "_save_checkpoint", killed_after_part_4)
    with pytest.raises(KeyboardInterrupt):
        fqe_evaluate_batch(data, pols, gamma=0.9, seed=3, config=cfg, checkpoint=ckpt)
    monkeypatch.setattr(fqe_jax, "_save_checkpoint", save)
    ran = []
    run = fqe_jax._epoch_fn

    def counted(*a):  # the resumed call runs only the 6 parts left
        fn, init = run(*a)
        return (lambda *b: ran.append(1) or fn(*b)), init

    monkeypatch.setattr(fqe_jax, "_epoch_fn", counted)
    resumed = fqe_evaluate_batch(data, pols, gamma=0.9, seed=3, config=cfg, checkpoint=ckpt)
    assert len(ran) == 6
    for w, r in zip(whole, resumed):
        np.testing.assert_array_equal(w.initial_values, r.initial_values)
        np.testing.assert_array_equal(w.estimate_curve, r.estimate_curve)
        np.testing.assert_array_equal(w.losses, r.losses)
    with pytest.raises(ValueError, match="checkpoint of another FQE fit"):  # another seed: another fit
        fqe_evaluate_batch(data, pols, gamma=0.9, seed=4, config=cfg, checkpoint=ckpt)
