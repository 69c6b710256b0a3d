"""Fitted Q-Evaluation in JAX for K target policies at once (one compiled program, ``vmap`` over the
policies), the same algorithm as d3rlpy's ``FQE`` (:mod:`wme.baselines.fqe`, Le et al., ICML 2019).

For each target policy pi_k, with the target network Q'_k hard-copied from Q_k after every update whose
index (from 0) is a multiple of ``target_update_interval`` (d3rlpy's schedule),

    min_{Q_k}  E_(s,a,r,s',d)~D [ (Q_k(s, a) - r - gamma (1 - d) Q'_k(s', pi_k(s')))^2 ],

and eta^{pi_k} = mean over the dataset's episode starts s0 of Q_k(s0, pi_k(s0)). A deterministic target
policy's next actions pi_k(s') are the same at every step, so they are computed once for all N rows,
(K, N, A), and the fit itself needs only the Q networks: any policy callable works, JAX or not. A stochastic
policy gets D draws per row, (K, D, N, A), and every update takes one of them at random per minibatch row
(E_{a' ~ pi(s')} Q'(s', a') sampled as d3rlpy samples it, from D draws instead of fresh ones); its estimate
averages Q(s0, a0) over D draws of a0.

Shapes: observations (N, S), actions (N, A); parameters carry a leading (K, C) for K policies and C critics
(with C > 1 the target is the minimum over the critics, the loss their sum, the estimate their mean, as
d3rlpy's ensemble). What d3rlpy fixes and this module follows: Q(s, a) = MLP(concat(s, a)) with ReLU hidden
layers and a linear output, torch's default initialisation (weights and biases uniform in +-1/sqrt(fan_in)),
Adam (betas 0.9 / 0.999, eps 1e-8), minibatches drawn uniformly with replacement, states optionally
standardised by the data's mean and std (plus 1e-3). All K fits share one initialisation and one minibatch sequence
(common random numbers: the K estimates differ by their policies only).
"""

from __future__ import annotations

import functools
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wme.baselines.nets import init_mlp, mlp, standard_scaler
from wme.baselines.offline_chunk import device_rows
from wme.data import Dataset

EPOCHS = 10
"""The fit is run in this many equal parts; the estimate is read after each (``FQEResult.estimate_curve``)."""


def init_q(key, in_dim: int, hidden_sizes: Sequence[int]) -> list:
    """Parameters of one Q network: a list of layers {w, b}, widths in_dim -> hidden_sizes -> 1."""
    return init_mlp(key, [in_dim, *hidden_sizes, 1])


def q_value(params: list, obs, act):
    """Q(s, a) of one network: obs (..., S), act (..., A) -> (...)."""
    return mlp(params, jnp.concatenate([obs, act], axis=-1))[..., 0]


def _ensemble_q(params, obs, act):
    """(C, ...) values of the C critics (params with a leading C)."""
    return jax.vmap(q_value, in_axes=(0, None, None))(params, obs, act)


@functools.lru_cache(maxsize=8)
def _epoch_fn(gamma: float, interval: int, batch_size: int, learning_rate: float, steps: int):
    """Jitted ``(state, data, next_act (K, N, A), key, step0) -> (state, mean loss per policy (K,))`` of
    ``steps`` updates of every policy's Q ensemble; state = (params, target, opt_state), each (K, C, ...)."""
    opt = optax.adam(learning_rate, b1=0.9, b2=0.999, eps=1e-8)

    def one_policy(params, target, opt_state, batch, next_a):
        y_next = jnp.min(_ensemble_q(target, batch["next_obs"], next_a), axis=0)
        y = batch["rewards"] + gamma * (1.0 - batch["terminals"]) * y_next

        def loss_fn(p):
            q = _ensemble_q(p, batch["obs"], batch["actions"])  # (C, B)
            return jnp.sum(jnp.mean((q - y[None]) ** 2, axis=1))

        loss, g = jax.value_and_grad(loss_fn)(params)
        upd, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, loss

    def run(state, data, next_act, key, step0):
        k_rows, k_draw = jax.random.split(key)
        idx = jax.random.randint(k_rows, (steps, batch_size), 0, data["obs"].shape[0])
        draw = jax.random.randint(k_draw, (steps, batch_size), 0, next_act.shape[1])

        def step(carry, xs):
            params, target, opt_state = carry
            i, rows, d = xs
            batch = {k: v[rows] for k, v in data.items()}
            next_a = next_act[:, d, rows]  # (K, B, A): draw d[b] of row rows[b]
            params, opt_state, loss = jax.vmap(one_policy, in_axes=(0, 0, 0, None, 0))(
                params, target, opt_state, batch, next_a)
            sync = (i % interval) == 0
            target = jax.tree_util.tree_map(lambda t, p: jnp.where(sync, p, t), target, params)
            return (params, target, opt_state), loss

        state, losses = jax.lax.scan(step, state, (step0 + jnp.arange(steps), idx, draw))
        return state, jnp.mean(losses, axis=0)

    def init_opt(params):
        return jax.vmap(opt.init)(params)

    return jax.jit(run), jax.jit(init_opt)


@jax.jit
def _values(params, s0, a0):
    """(K, M) estimates Q_k(s0, a0_k): the mean over each policy's C critics and the D draws of a0 (K, D, M, A)."""
    return jax.vmap(lambda p, a: jnp.mean(jax.vmap(lambda ad: _ensemble_q(p, s0, ad))(a), axis=(0, 1)))(params, a0)


def _fingerprint(arrays: Sequence[np.ndarray], **settings) -> str:
    """sha256 of the arrays' bytes and the settings: a checkpoint is resumed only by the same fit."""
    import hashlib
    import json

    h = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _save_checkpoint(path, fingerprint: str, epoch: int, seconds: float, losses: list, curve: list, state) -> None:
    """Publish the fit after ``epoch`` + 1 parts atomically (flax msgpack: the state and the curves so far)."""
    from flax import serialization

    from wme.rundir import write_bytes_atomic

    blob = serialization.msgpack_serialize({
        "fingerprint": fingerprint, "epoch": int(epoch), "seconds": float(seconds),
        "losses": np.asarray(losses, np.float64), "curve": np.asarray(curve, np.float64),
        "state": serialization.to_state_dict(jax.device_get(state))})
    write_bytes_atomic(path, blob)


def _load_checkpoint(path, fingerprint: str, template):
    """(next epoch, seconds so far, losses, curve, state) from ``path``, or None when there is none; a checkpoint
    of another fit (other data, policies, settings or seed) is refused (ValueError)."""
    import os

    from flax import serialization

    if path is None or not os.path.isfile(path):
        return None
    with open(path, "rb") as f:
        d = serialization.msgpack_restore(f.read())
    if d.get("fingerprint") != fingerprint:
        raise ValueError(f"{path} is the checkpoint of another FQE fit (other data, policies, settings or seed); "
                         "delete it or give another checkpoint path")
    state = serialization.from_state_dict(template, d["state"])
    return (int(d["epoch"]) + 1, float(d["seconds"]), [np.asarray(x) for x in d["losses"]],
            [np.asarray(x) for x in d["curve"]], state)


def fqe_evaluate_batch(data: Dataset, policies: Sequence[Callable], *, gamma: float = 0.99, seed: int = 0,
                       config=None, progress: bool = False, action_bounds=None, action_samples: int = 1,
                       checkpoint=None) -> list:
    """FQE's estimate of eta^pi for every policy of ``policies`` (each ``(obs, key) -> action``), one
    :class:`~wme.baselines.fqe.FQEResult` per policy, in order; ``seconds`` is the whole fit's wall time
    (resumed parts included) divided by K. ``config``: a :class:`~wme.baselines.fqe.FQEConfig` (its d3rlpy-only
    fields ``device`` and ``torch_threads`` are unused). ``config.n_steps`` is rounded up to 10 equal parts
    (``FQEResult.steps``). ``action_bounds`` = (low, high): a policy with actions outside is refused
    (ValueError). ``action_samples``: D, the draws of each policy's action per state (1 for deterministic
    policies: every draw is the same).
    ``checkpoint``: a file path; the fit is saved there after each of its 10 parts and a re-run with the same
    data, policies' actions, settings and seed resumes from it (the same result as an uninterrupted fit; one
    of another fit is refused). The caller deletes it once the results are kept."""
    from wme.baselines.fqe_common import FQEConfig, FQEResult, _check_policy, batched_actions

    t_start = time.perf_counter()
    cfg = config or FQEConfig()
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must be in (0, 1), got {gamma}")
    if data.size < 2 or data.num_episodes < 1:
        raise ValueError(f"FQE needs a dataset of at least 2 rows, got {data.size}")
    if not policies:
        raise ValueError("give at least one policy")
    if isinstance(action_samples, bool) or not isinstance(action_samples, int) or action_samples < 1:
        raise ValueError(f"action_samples must be a positive integer, got {action_samples!r}")
    obs = np.asarray(data.observations, np.float32)
    nxt = np.asarray(data.next_observations, np.float32)
    s0 = np.asarray(data.initial_observations, np.float32)
    next_act, a0 = [], []
    for j, pol in enumerate(policies):  # each deterministic policy's actions, once
        act = batched_actions(pol, seed)
        _check_policy(act, data, action_bounds)
        next_act.append(np.stack([np.concatenate([act(nxt[i:i + 65536]) for i in range(0, len(nxt), 65536)])
                                  for _ in range(action_samples)]))  # (D, N, A): fresh keys per call
        a0.append(np.stack([act(s0) for _ in range(action_samples)]))
    next_act, a0 = np.stack(next_act).astype(np.float32), np.stack(a0).astype(np.float32)
    mean, std = standard_scaler(obs, cfg.observation_scaler)
    scale = lambda x: jnp.asarray((x - mean) / std, jnp.float32)
    dev = device_rows(data, mean, std)
    k = len(policies)
    per_epoch = -(-cfg.n_steps // EPOCHS) if cfg.n_steps >= EPOCHS else 1
    epochs = EPOCHS if cfg.n_steps >= EPOCHS else cfg.n_steps
    run, init_opt = _epoch_fn(float(gamma), int(cfg.target_update_interval), int(cfg.batch_size),
                              float(cfg.learning_rate), int(per_epoch))
    key_init, key_fit = jax.random.split(jax.random.PRNGKey(int(seed)))
    one = jax.vmap(lambda kk: init_q(kk, obs.shape[1] + next_act.shape[3], cfg.hidden_sizes))(
        jax.random.split(key_init, cfg.n_critics))  # (C, ...): one initialisation, shared by the K fits
    params = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (k, *x.shape)), one)
    state = (params, params, init_opt(params))
    s0_dev, a0_dev, next_dev = scale(s0), jnp.asarray(a0), jnp.asarray(next_act)
    losses, curve, first, before = [], [], 0, 0.0
    fp = None
    if checkpoint is not None:
        fp = _fingerprint([obs, nxt, s0, np.asarray(data.actions), np.asarray(data.rewards),
                           np.asarray(data.terminals), next_act, a0], gamma=float(gamma), seed=int(seed), k=k,
                          steps=per_epoch * epochs, config={f: getattr(cfg, f) for f in (
                              "n_steps", "batch_size", "learning_rate", "target_update_interval", "hidden_sizes",
                              "n_critics", "observation_scaler")})
        resumed = _load_checkpoint(checkpoint, fp, state)
        if resumed is not None:
            first, before, losses, curve, state = resumed
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=epochs * per_epoch, initial=first * per_epoch, desc=f"FQE ({k} policies)", unit="step")
    for e, key in enumerate(jax.random.split(key_fit, epochs)):
        if e < first:
            continue
        state, loss = run(state, dev, next_dev, key, jnp.int32(e * per_epoch))
        losses.append(np.asarray(loss, np.float64))
        curve.append(np.asarray(_values(state[0], s0_dev, a0_dev), np.float64).mean(axis=1))
        if checkpoint is not None:
            _save_checkpoint(checkpoint, fp, e, before + time.perf_counter() - t_start, losses, curve, state)
        if bar is not None:
            bar.update(per_epoch)
    if bar is not None:
        bar.close()
    values = np.asarray(_values(state[0], s0_dev, a0_dev), np.float64)  # (K, M)
    if not np.all(np.isfinite(values)):
        bad = np.flatnonzero(~np.all(np.isfinite(values), axis=1)).tolist()
        raise FloatingPointError(f"FQE's Q values at the start states are not finite for policies {bad} "
                                 "(the fit diverged)")
    seconds = (before + time.perf_counter() - t_start) / k
    m = values.shape[1]
    out = []
    for j in range(k):
        se = float(values[j].std(ddof=1) / np.sqrt(m)) if m > 1 else 0.0
        out.append(FQEResult(float(values[j].mean()), se, values[j], [float(x[j]) for x in losses],
                             [float(c[j]) for c in curve], seconds, cfg, float(gamma), per_epoch * epochs))
    return out


__all__ = ["fqe_evaluate_batch", "init_q", "q_value"]
