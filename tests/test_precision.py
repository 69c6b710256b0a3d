"""Mixed precision (``wme.precision``): the bfloat16 matmul and its VJP against float32 products of
bf16-rounded operands, and the ``precision`` option of the four networks (dynamics ensemble, SAC actor
and critics, density-ratio MLP, error model c_hat): same parameters, outputs close to but not equal to
float32, float32 parameters and gradients, bf16 training runs, unknown values refused."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wme.ratio as R
from wme import models
from wme.agents.sac import SACConfig, init_state, make_policy, make_spec, make_train_steps
from wme.agents.sac.agent import SACSpec
from wme.agents.sac.online import _config_dict, config_from_dict, online_preset
from wme.models import error_model as werr
from wme.precision import PRECISIONS, bf16_dot_general, bf16_matmul, check_precision, dense, hidden_precisions
from wme.ratio.mlp import MLPClassifier, _make_score

from test_models import _toy  # (obs 2, action 1) toy transitions shared with the model tests

BF16, F32 = jnp.bfloat16, jnp.float32


def _round(x):
    """x rounded to bfloat16, as float32."""
    return jnp.asarray(x).astype(BF16).astype(F32)


def _rel(a, b) -> float:
    """||a - b|| / ||b|| over all leaves (float64)."""
    la = [np.asarray(v, np.float64) for v in jax.tree_util.tree_leaves(a)]
    lb = [np.asarray(v, np.float64) for v in jax.tree_util.tree_leaves(b)]
    num = sum(float(np.sum((x - y) ** 2)) for x, y in zip(la, lb))
    den = sum(float(np.sum(y**2)) for y in lb)
    return float(np.sqrt(num / den))


def _operands(seed=0, n=37, i=24, o=19):
    k = jax.random.split(jax.random.PRNGKey(seed), 3)
    return jax.random.normal(k[0], (n, i)), jax.random.normal(k[1], (i, o)), jax.random.normal(k[2], (n, o))


# ---------------------------------------------------------------------------------------------- wme.precision
def test_bf16_matmul_forward_is_the_float32_product_of_rounded_operands():
    x, w, _ = _operands()
    out = bf16_matmul(x, w)
    assert out.dtype == F32 and out.shape == (37, 19)
    ref = jnp.matmul(_round(x), _round(w), precision=jax.lax.Precision.HIGHEST)
    assert _rel(out, ref) < 1e-6
    assert _rel(out, x @ w) > 1e-4  # the operands really are rounded
    np.testing.assert_allclose(np.asarray(jax.jit(bf16_matmul)(x, w)), np.asarray(out), rtol=1e-6, atol=1e-6)


def test_bf16_matmul_vjp_is_the_float32_vjp_of_rounded_operands_and_cotangent():
    x, w, g = _operands(1)
    out, vjp = jax.vjp(bf16_matmul, x, w)
    dx, dw = vjp(g)
    # the float32 VJP of a @ b at the rounded operands with the rounded cotangent (differentiating
    # through .astype(bf16) would round the reference gradients themselves, so the rounding is done first)
    _, ref_vjp = jax.vjp(lambda a, b: jnp.matmul(a, b, precision=jax.lax.Precision.HIGHEST), _round(x), _round(w))
    rdx, rdw = ref_vjp(_round(g))
    assert dx.dtype == dw.dtype == F32 and dx.shape == x.shape and dw.shape == w.shape
    assert _rel(dx, rdx) < 1e-6 and _rel(dw, rdw) < 1e-6
    # jit, and grad of a scalar loss, give the same
    jdx, jdw = jax.jit(jax.grad(lambda a, b: jnp.sum(bf16_matmul(a, b) * g), argnums=(0, 1)))(x, w)
    assert _rel(jdx, rdx) < 1e-6 and _rel(jdw, rdw) < 1e-6


def test_bf16_matmul_under_vmap_equals_a_loop_over_members():
    m = 3
    xs, ws, gs = (jnp.stack(v) for v in zip(*[_operands(s, n=11, i=8, o=5) for s in range(m)]))
    out, vjp = jax.vjp(jax.jit(jax.vmap(bf16_matmul)), xs, ws)
    dxs, dws = vjp(gs)
    for e in range(m):
        o_e, vjp_e = jax.vjp(bf16_matmul, xs[e], ws[e])
        dx_e, dw_e = vjp_e(gs[e])
        assert _rel(out[e], o_e) < 1e-6 and _rel(dxs[e], dx_e) < 1e-6 and _rel(dws[e], dw_e) < 1e-6
    # shared inputs, per-member weights (the critics' nn.vmap with in_axes=None)
    out2, vjp2 = jax.vjp(jax.vmap(bf16_matmul, in_axes=(None, 0)), xs[0], ws)
    dx2, dw2 = vjp2(gs)
    assert _rel(out2[1], bf16_matmul(xs[0], ws[1])) < 1e-6
    assert _rel(dx2, sum(jax.vjp(bf16_matmul, xs[0], ws[e])[1](gs[e])[0] for e in range(m))) < 1e-6
    assert _rel(dw2[2], jax.vjp(bf16_matmul, xs[0], ws[2])[1](gs[2])[1]) < 1e-6


def test_bf16_dot_general_and_dense_on_three_dim_inputs():
    k = jax.random.split(jax.random.PRNGKey(4), 2)
    x, w = jax.random.normal(k[0], (2, 5, 6)), jax.random.normal(k[1], (6, 4))
    out = bf16_dot_general(x, w, (((2,), (0,)), ((), ())))
    ref = jnp.einsum("abi,io->abo", _round(x), _round(w), precision=jax.lax.Precision.HIGHEST)
    assert out.shape == (2, 5, 4) and out.dtype == F32 and _rel(out, ref) < 1e-6
    with pytest.raises(ValueError, match="contraction"):
        bf16_dot_general(x, w, (((1,), (0,)), ((), ())))
    layer = dense(4, "bf16")
    params = layer.init(jax.random.PRNGKey(0), x)
    assert params["params"]["kernel"].dtype == F32
    y = layer.apply(params, x)
    ref = jnp.einsum("abi,io->abo", _round(x), _round(params["params"]["kernel"]),
                     precision=jax.lax.Precision.HIGHEST) + params["params"]["bias"]
    assert y.shape == (2, 5, 4) and _rel(y, ref) < 1e-6


def test_check_precision_and_hidden_precisions():
    assert PRECISIONS == ("float32", "bf16", "auto")
    assert check_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match=r"fp16.*float32.*bf16"):
        check_precision("fp16")
    with pytest.raises(ValueError, match="fp16"):
        dense(4, "fp16")
    assert hidden_precisions(3, "bf16") == ["float32", "bf16", "bf16"]
    assert hidden_precisions(1, "bf16") == ["float32"]
    assert hidden_precisions(2, "float32") == ["float32", "float32"]


# ---------------------------------------------------------------------------------------------- the networks
def _check_pair(params32, params16, out32, out16, grads16):
    """Same parameter pytree (structure, shapes, values); outputs close but not equal; float32 gradients."""
    assert jax.tree_util.tree_structure(params32) == jax.tree_util.tree_structure(params16)
    for a, b in zip(jax.tree_util.tree_leaves(params32), jax.tree_util.tree_leaves(params16)):
        assert a.shape == b.shape and a.dtype == b.dtype == F32
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rel = _rel(out16, out32)  # about 1e-3 (8-bit mantissas of the hidden products)
    assert 0.0 < rel < 1e-2, rel
    assert jax.tree_util.tree_structure(grads16) == jax.tree_util.tree_structure(params32)
    for g in jax.tree_util.tree_leaves(grads16):
        assert g.dtype == F32 and bool(jnp.all(jnp.isfinite(g)))


def _x(n=64, d=5, seed=0):
    return jax.random.normal(jax.random.PRNGKey(seed), (n, d))


def test_ensemble_network_precision():
    cfg32 = models.EnsembleConfig(num_members=3, num_elites=2, hidden_sizes=(32, 32, 32), precision="float32")
    cfg16 = dataclasses.replace(cfg32, precision="bf16")
    assert models.EnsembleConfig().precision == "auto"  # the default (bf16 where native, wme.precision)
    m32 = models.init_ensemble(jax.random.PRNGKey(0), 3, 2, cfg32)
    m16 = models.init_ensemble(jax.random.PRNGKey(0), 3, 2, cfg16)
    obs, act = _x(d=3), _x(d=2, seed=1)
    out32, out16 = models.predict(m32, obs, act), models.predict(m16, obs, act)
    net = m16.network()
    x = jnp.concatenate([obs, act], -1)

    def loss(params):
        mean, logvar = jax.vmap(lambda p: net.apply({"params": p}, x)[:2])(params)
        return jnp.sum(mean) + jnp.sum(logvar)

    _check_pair(m32.params, m16.params, out32, out16, jax.grad(loss)(m16.params))


def test_auto_precision_resolves_by_the_hardware(monkeypatch):
    import wme.precision as P

    assert P.resolve_precision("float32") == "float32" and P.resolve_precision("bf16") == "bf16"
    with pytest.raises(ValueError, match="unknown precision"):
        P.resolve_precision("fp16")
    for native, expect in ((True, "bf16"), (False, "float32")):
        monkeypatch.setattr(P, "native_bf16", lambda native=native: native)
        assert P.resolve_precision("auto") == expect
        assert list(P.hidden_precisions(3, "auto")) == ["float32", expect, expect]
        layer = P.dense(4, "auto")
        assert (layer.dot_general is P.bf16_dot_general) == (expect == "bf16")
    # this machine's answer agrees with its CPU flags (or the backend)
    monkeypatch.undo()
    P.native_bf16.cache_clear()
    if jax.default_backend() == "cpu":
        flags = open("/proc/cpuinfo").read()
        assert P.native_bf16() == any(f in flags.split() for f in P.NATIVE_BF16_CPU_FLAGS)


def test_sac_actor_and_critic_precision():
    s32 = make_spec(3, [-1.0, -2.0], [1.0, 2.0], SACConfig(hidden_sizes=(32, 32)))
    s16 = make_spec(3, [-1.0, -2.0], [1.0, 2.0], SACConfig(hidden_sizes=(32, 32), precision="bf16"))
    assert s16.actor.precision == s16.critic.precision == "bf16"
    st32, st16 = init_state(jax.random.PRNGKey(0), s32), init_state(jax.random.PRNGKey(0), s16)
    obs, act = _x(d=3), _x(d=2, seed=1)
    _check_pair(st32.actor_params, st16.actor_params, s32.actor.apply(st32.actor_params, obs),
                s16.actor.apply(st16.actor_params, obs),
                jax.grad(lambda p: sum(jnp.sum(v) for v in s16.actor.apply(p, obs)))(st16.actor_params))
    q32, q16 = s32.critic.apply(st32.critic_params, obs, act), s16.critic.apply(st16.critic_params, obs, act)
    assert q16.shape == (2, 64)
    _check_pair(st32.critic_params, st16.critic_params, q32, q16,
                jax.grad(lambda p: jnp.sum(s16.critic.apply(p, obs, act)))(st16.critic_params))
    # each critic of the vmapped pair is rounded
    assert float(jnp.min(jnp.max(jnp.abs(q16 - q32), axis=1))) > 0


def test_ratio_mlp_precision():
    x = _x(d=4)
    n32 = MLPClassifier(hidden_sizes=(32, 32), activation="tanh")
    n16 = MLPClassifier(hidden_sizes=(32, 32), activation="tanh", precision="bf16")
    p32, p16 = n32.init(jax.random.PRNGKey(0), x), n16.init(jax.random.PRNGKey(0), x)
    _check_pair(p32, p16, n32.apply(p32, x), n16.apply(p16, x), jax.grad(lambda p: jnp.sum(n16.apply(p, x)))(p16))
    # the estimator's score function follows the config
    norm = SimpleNamespace(normalize=lambda v: v)
    cfg = R.RatioConfig(hidden_sizes=(32, 32))
    s32 = _make_score(cfg)(p32, norm, x)
    s16 = _make_score(dataclasses.replace(cfg, precision="bf16"))(p32, norm, x)
    np.testing.assert_allclose(np.asarray(s32), np.asarray(n32.apply(p32, x)), rtol=1e-5, atol=1e-6)  # (jit vs eager)
    np.testing.assert_allclose(np.asarray(s16), np.asarray(n16.apply(p32, x)), rtol=1e-5, atol=1e-6)
    assert 0.0 < _rel(s16, s32) < 1e-2


def test_error_model_network_precision():
    x = _x(d=5)
    cfg16 = werr.ErrorModelConfig(hidden_sizes=(32, 32), precision="bf16")
    n32, n16 = werr._net(dataclasses.replace(cfg16, precision="float32")), werr._net(cfg16)
    assert n16.precision == "bf16"
    p32, p16 = n32.init(jax.random.PRNGKey(0), x), n16.init(jax.random.PRNGKey(0), x)
    _check_pair(p32, p16, n32.apply(p32, x), n16.apply(p16, x), jax.grad(lambda p: jnp.sum(n16.apply(p, x)))(p16))


# ---------------------------------------------------------------------------------------------- bf16 training
def test_ensemble_fit_in_bf16():
    cfg = models.EnsembleConfig(num_members=2, num_elites=2, hidden_sizes=(16, 16), batch_size=64, max_epochs=4,
                                patience=5, precision="bf16")
    data = _toy()
    model, hist = models.fit(jax.random.PRNGKey(0), data, cfg)
    assert model.config.precision == "bf16" and hist.epochs == 4
    assert np.all(np.isfinite(hist.train_loss)) and np.all(np.isfinite(hist.holdout_loss))
    assert hist.holdout_loss[-1].mean() < hist.holdout_loss[0].mean()
    assert all(p.dtype == F32 for p in jax.tree_util.tree_leaves(model.params))
    lp = models.log_prob(model, data.observations, data.actions, data.next_observations, data.rewards)
    assert bool(jnp.all(jnp.isfinite(lp)))


def test_bf16_fit_reaches_the_float32_held_out_nll():
    """Same seed (split, initialisation, minibatches), same epochs: the bf16 ensemble's held-out NLL is within
    noise of float32's. The noise scale is the spread over seeds of the float32 fit itself; a wrong bf16
    gradient (e.g. a missing transpose in the custom VJP) leaves the NLL far above it."""
    data = _toy(n=2000)
    cfg = models.EnsembleConfig(num_members=3, num_elites=3, hidden_sizes=(64, 64, 64), batch_size=64,
                                max_epochs=15, patience=100, precision="float32")

    def final_nll(precision, seed):
        _, hist = models.fit(jax.random.PRNGKey(seed), data, dataclasses.replace(cfg, precision=precision))
        return float(np.mean(hist.holdout_loss[-1])), float(np.mean(hist.holdout_loss[0]))

    f32 = [final_nll("float32", s) for s in range(3)]
    b16 = [final_nll("bf16", s) for s in range(3)]
    spread = np.ptp([v for v, _ in f32])
    learned = np.mean([first - last for last, first in f32])  # what 15 epochs of training gained
    diffs = [b - f for (b, _), (f, _) in zip(b16, f32)]
    assert learned > 0.5, learned
    assert abs(np.mean(diffs)) < max(spread, 0.02 * learned), (diffs, spread, learned)


def test_ratio_mlp_fit_in_bf16(tmp_path):
    rng = np.random.default_rng(0)
    xr = rng.normal(size=(200, 2)).astype(np.float32)
    xt = (rng.normal(size=(200, 2)) + 0.5).astype(np.float32)
    est = R.fit(xr, xt, "mlp", hidden_sizes=(16, 16), batch_size=64, max_epochs=5, precision="bf16")
    assert est.config.precision == "bf16"
    assert np.all(np.isfinite(est.history["train_loss"])) and np.all(np.isfinite(est.history["val_loss"]))
    w = np.asarray(R.compute_weights(est, xr))
    assert np.all(np.isfinite(w)) and w.mean() == pytest.approx(1.0, rel=1e-5)
    assert all(p.dtype == F32 for p in jax.tree_util.tree_leaves(est.params))
    # saved and loaded, the estimator keeps its precision and scores exactly as before
    loaded = R.load_estimator(R.save_estimator(est, tmp_path / "r.msgpack"))
    assert loaded.config == est.config
    np.testing.assert_array_equal(np.asarray(loaded.logits(xr)), np.asarray(est.logits(xr)))


def test_error_model_fit_in_bf16(tmp_path):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(300, 4)).astype(np.float32)
    nll = (x[:, 0] ** 2 + 0.1 * rng.normal(size=300)).astype(np.float32)
    cfg = werr.ErrorModelConfig(hidden_sizes=(16, 16), batch_size=64, max_epochs=4, precision="bf16")
    em, info = werr.fit_error_model(jax.random.PRNGKey(0), x, nll, cfg)
    assert np.isfinite(info.best_holdout_mse) and np.isfinite(info.r2)
    pen = werr.error_penalty(em, jnp.asarray(x[:, :3]), jnp.asarray(x[:, 3:]))
    assert bool(jnp.all(jnp.isfinite(pen)))
    werr.save_error_model(em, str(tmp_path / "em"))
    assert werr.load_error_model(str(tmp_path / "em")).config == cfg


def test_sac_updates_in_bf16():
    spec = make_spec(3, [-1.0, -2.0], [1.0, 2.0], SACConfig(hidden_sizes=(32, 32), batch_size=16, precision="bf16"))
    rng = np.random.default_rng(0)
    data = {"observations": rng.normal(size=(64, 3)), "actions": rng.uniform(-1, 1, size=(64, 2)),
            "rewards": rng.normal(size=64), "next_observations": rng.normal(size=(64, 3)),
            "dones": (rng.uniform(size=64) < 0.2)}
    data = {k: jnp.asarray(v, F32) for k, v in data.items()}

    def sample_fn(key, d):
        idx = jax.random.randint(key, (16,), 0, 64)
        return jax.tree_util.tree_map(lambda v: v[idx], d)

    state, metrics = make_train_steps(spec, sample_fn, 3)(init_state(jax.random.PRNGKey(0), spec), data,
                                                          jax.random.PRNGKey(1))
    assert int(state.steps) == 3
    assert all(np.isfinite(float(v)) for v in metrics.values())
    leaves = jax.tree_util.tree_leaves((state.actor_params, state.critic_params, state.target_params,
                                        state.actor_opt, state.critic_opt))
    assert all(v.dtype in (F32, jnp.int32) and bool(jnp.all(jnp.isfinite(v))) for v in leaves)
    act = make_policy(spec, state.actor_params)(data["observations"], jax.random.PRNGKey(2))
    assert act.shape == (64, 2) and bool(jnp.all(jnp.isfinite(act)))


# ---------------------------------------------------------------------------------------------- configs
@pytest.mark.parametrize("make", [
    lambda p: models.EnsembleConfig(precision=p),
    lambda p: SACConfig(precision=p),
    lambda p: R.RatioConfig(precision=p),
    lambda p: werr.ErrorModelConfig(precision=p),
], ids=["ensemble", "sac", "ratio", "error_model"])
def test_configs_refuse_unknown_precision_and_stay_hashable(make):
    with pytest.raises(ValueError, match=r"fp16.*float32.*bf16"):
        make("fp16")
    a, b = make("bf16"), make("bf16")
    assert a == b and hash(a) == hash(b) and a != make("float32") and make("float32").precision == "float32"
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.precision = "float32"


def test_sac_config_dicts_round_trip_and_omit_the_default_precision():
    spec = make_spec(3, [-1.0], [1.0], SACConfig(hidden_sizes=(8, 8), precision="bf16"))
    assert spec.to_dict()["config"]["precision"] == "bf16"
    assert SACSpec.from_dict(spec.to_dict()) == spec
    plain = dataclasses.replace(spec, config=SACConfig(hidden_sizes=(8, 8)))
    assert "precision" not in plain.to_dict()["config"]  # as written before the field existed
    assert SACSpec.from_dict(plain.to_dict()) == plain
    for sac in (SACConfig(hidden_sizes=(8, 8)), SACConfig(hidden_sizes=(8, 8), precision="bf16")):
        cfg = online_preset("smoke", "Pendulum-v1", sac=sac)
        d = _config_dict(cfg)
        assert ("precision" in d["sac"]) == (sac.precision == "bf16")
        assert config_from_dict(d) == cfg


def test_runs_written_before_the_precision_fields_still_resume(tmp_path):
    """A run directory whose config.json predates the precision fields (no "precision" keys anywhere;
    every network was float32) opens with the same config with all networks float32; a config with a
    bf16 network (e.g. today's default ensemble) is a different run."""
    import json

    from wme.algorithms.optimization import optimization_preset
    from wme.algorithms.optimization.run_directory import _RunDir
    from wme.precision import without_float32_precision

    base = optimization_preset("smoke", alpha=0.2)
    cfg = dataclasses.replace(  # every network float32, as every run before the fields existed was
        base, model=dataclasses.replace(base.model, precision="float32"),
        error_model=dataclasses.replace(base.error_model, precision="float32"),
        ratio=dataclasses.replace(base.ratio, precision="float32"), sac=dataclasses.replace(base.sac, precision="float32"))
    header = {"config": cfg.to_dict(), "dataset": "x"}
    assert sum(json.dumps(header).count(f'"{k}"') for k in ("precision",)) == 4  # model, ratio, c_hat, sac
    old = without_float32_precision(header)
    assert "precision" not in json.dumps(old)
    (tmp_path / "config.json").write_text(json.dumps(old))
    run = _RunDir(str(tmp_path), header)  # no "holds a run with other settings"
    assert run.run_id == _RunDir(None, old).run_id
    bf16 = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, precision="bf16"))
    with pytest.raises(ValueError, match="config.model"):
        _RunDir(str(tmp_path), {"config": bf16.to_dict(), "dataset": "x"})
    assert without_float32_precision({"a": [{"precision": "bf16"}, {"precision": "float32", "b": 1}]}) == \
        {"a": [{"precision": "bf16"}, {"b": 1}]}


# flags lines as /proc/cpuinfo prints them (trimmed): this project's AVX2 AMD EPYC VM, an Intel Sapphire
# Rapids (AMX-BF16 and AVX512-BF16), a Cooper Lake (AVX512-BF16 only) and an ARM host (no flags lines)
_AMD_AVX2 = ("processor\t: {i}\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"
             "flags\t\t: fpu sse sse2 ssse3 fma sse4_1 sse4_2 avx f16c avx2 bmi2 sha_ni clzero\n\n")
_SPR = ("processor\t: {i}\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) Platinum 8480+\n"
        "flags\t\t: fpu sse sse2 avx avx2 avx512f avx512bw avx512_bf16 amx_bf16 amx_tile amx_int8\n\n")
_CPL = "processor\t: {i}\nflags\t\t: fpu avx avx2 avx512f avx512_bf16 avx512_vnni\n\n"
_AMX_ONLY = "processor\t: {i}\nflags\t\t: fpu avx avx2 avx512f amx_tile amx_bf16\n\n"
_ARM = "processor\t: 0\nBogoMIPS\t: 50.00\nFeatures\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 bf16\n\n"


def test_native_bf16_is_read_from_the_cpu_flags_not_the_vendor(tmp_path, monkeypatch):
    import wme.precision as P

    two = lambda t: t.format(i=0) + t.format(i=1)  # noqa: E731
    assert not P.cpuinfo_has_native_bf16(two(_AMD_AVX2))
    assert P.cpuinfo_has_native_bf16(two(_SPR)) and P.cpuinfo_has_native_bf16(two(_CPL))
    assert P.cpuinfo_has_native_bf16(two(_AMX_ONLY))
    assert not P.cpuinfo_has_native_bf16(_SPR.format(i=0) + _AMD_AVX2.format(i=1))  # every processor must have it
    assert not P.cpuinfo_has_native_bf16(_ARM) and not P.cpuinfo_has_native_bf16("")
    # an AMD CPU that has the instruction (Zen 4's avx512_bf16) counts: the flag decides, not the vendor
    assert P.cpuinfo_has_native_bf16(two(_AMD_AVX2.replace("clzero", "clzero avx512f avx512_bf16")))
    # native_bf16 and resolve_precision("auto") follow the file on a CPU backend
    monkeypatch.setattr(P.jax, "default_backend", lambda: "cpu")
    P.native_bf16.cache_clear()
    for name, text, expect in (("amd", two(_AMD_AVX2), False), ("spr", two(_SPR), True), ("arm", _ARM, False)):
        (tmp_path / name).write_text(text)
        assert P.native_bf16(str(tmp_path / name)) is expect
    assert P.native_bf16(str(tmp_path / "missing")) is False
    (tmp_path / "spr").write_text(two(_SPR))
    monkeypatch.setattr(P, "native_bf16", lambda: P.cpuinfo_has_native_bf16((tmp_path / "spr").read_text()))
    assert P.resolve_precision("auto") == "bf16"
    monkeypatch.setattr(P, "native_bf16", lambda: P.cpuinfo_has_native_bf16((tmp_path / "amd").read_text()))
    assert P.resolve_precision("auto") == "float32"
    # any accelerator backend multiplies bfloat16 natively
    monkeypatch.undo()
    P.native_bf16.cache_clear()
    monkeypatch.setattr(P.jax, "default_backend", lambda: "gpu")
    assert P.native_bf16(str(tmp_path / "amd")) is True
    monkeypatch.undo()
    P.native_bf16.cache_clear()


def test_auto_is_the_default_where_bf16_was_and_runs_resolve_it(monkeypatch):
    """The D4RL-scale ensemble, c_hat and ratio MLP default to "auto"; the pendulum ones and SAC stay float32.
    ``resolved_precisions`` lists every entry resolved; ``without_float32_precision`` (run ids) resolves "auto",
    so an auto run is the same run as one that names what auto resolves to, on either kind of machine."""
    import wme.precision as P
    from wme.algorithms.optimization import optimization_preset
    from wme.algorithms.optimization.run_directory import run_identity
    from wme.models import EnsembleConfig, mopo_model_config, pendulum_model_config
    from wme.models.error_model import ErrorModelConfig
    from wme.ratio import RatioConfig
    from wme.ratio.base import d4rl_ratio_config

    assert EnsembleConfig().precision == mopo_model_config().precision == "auto"
    assert ErrorModelConfig().precision == d4rl_ratio_config().precision == "auto"
    assert pendulum_model_config().precision == RatioConfig().precision == SACConfig().precision == "float32"
    cfg = optimization_preset("cpu").to_dict()
    assert cfg["model"]["precision"] == cfg["error_model"]["precision"] == "auto"
    for native, expect in ((False, "float32"), (True, "bf16")):
        monkeypatch.setattr(P, "native_bf16", lambda native=native: native)
        rp = P.resolved_precisions(cfg)
        assert rp == {"model": expect, "ratio": cfg["ratio"]["precision"].replace("auto", expect),
                      "error_model": expect, "sac": "float32"}
        named = {**cfg, **{k: {**cfg[k], "precision": expect} for k in ("model", "error_model")}}
        other = {**cfg, **{k: {**cfg[k], "precision": {"float32": "bf16", "bf16": "float32"}[expect]}
                           for k in ("model", "error_model")}}
        h = {"config": cfg, "resolved_precision": rp}
        assert run_identity(h) == run_identity({"config": named}) != run_identity({"config": other})
    assert P.resolved_precisions({"precision": "bf16", "a": {"b": {"precision": "float32"}}}) == \
        {"": "bf16", "a.b": "float32"}
