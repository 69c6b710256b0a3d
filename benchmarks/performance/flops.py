"""Counts the matrix-multiply FLOPs of the hot loops, for the fractions of peak in docs/performance.md.

Analytic matrix-multiply FLOP counts of the project's hot loops (used by the throughput benchmarks).

Conventions (all functions below):

* Only matrix products are counted, 2 * m * k * n FLOPs for an (m, k) x (k, n) product (one multiply
  and one add per term). Bias additions, activations, losses, Adam / Polyak updates, minibatch
  gathers and random numbers are *not* counted: they are O(parameters) or O(batch x width) work,
  small next to the products at these widths, and they are not what a matmul peak measures.
  ``python benchmarks/performance/flops.py`` shows how small: it prints XLA's own total (``cost_analysis``, which
  includes the element-wise work) beside the analytic count.
* A dense layer l with fan-in i_l and fan-out o_l on a batch of B rows:
    forward                          F_l = 2 B i_l o_l
    gradient wrt its weights         F_l   (x^T g)
    gradient wrt its input           F_l   (g W^T)
  so a full backward pass is ~2x the forward pass. The input gradient of the *first* layer is
  needed only when the network input itself is differentiated (JAX does not compute it
  otherwise, and neither do we count it): for the dynamics model and the actor the inputs are
  data, so their first-layer input gradient is NOT counted; for the critic inside the SAC actor
  loss the input (s, a_pi) is differentiated (for the action), so it IS counted, over the full
  S + A input width (XLA forms g W_1^T for the concatenated input, then slices the action part).
* Members (ensemble members, twin critics) multiply everything by their number.

``python benchmarks/performance/flops.py`` is a self-check: it compares these formulas with the matmul FLOPs
found in the HLO that JAX/XLA produce for the library's real functions (one plain MLP forward+backward,
one model-ensemble training step, one SAC update, one M-step iteration), and prints XLA's
``cost_analysis()['flops']`` beside them (exit status 1 if an analytic count differs).
"""

from __future__ import annotations

import math
import re
from typing import Sequence

# ----------------------------------------------------------------------------------------------
# building blocks
# ----------------------------------------------------------------------------------------------


def matmul_flops(m: int, k: int, n: int, batch: int = 1) -> int:
    """FLOPs of ``batch`` independent (m, k) x (k, n) products: batch * 2 * m * k * n."""
    return int(batch) * 2 * int(m) * int(k) * int(n)


def mlp_layers(in_dim: int, hidden: Sequence[int], out_dim: int) -> list[tuple[int, int]]:
    """(fan-in, fan-out) of every dense layer of an MLP in_dim -> hidden[0] -> ... -> out_dim."""
    dims = [int(in_dim), *map(int, hidden), int(out_dim)]
    return list(zip(dims[:-1], dims[1:]))


def mlp_forward_flops(rows: int, layers: Sequence[tuple[int, int]]) -> int:
    """Forward pass on ``rows`` inputs: 2 * rows * sum_l i_l * o_l."""
    return 2 * int(rows) * sum(i * o for i, o in layers)


def mlp_backward_flops(rows: int, layers: Sequence[tuple[int, int]], *, weight_grads: bool = True,
                       first_input_grad: bool = False) -> int:
    """Backward pass on ``rows`` inputs.

    weight_grads: gradients wrt every layer's weights, 2 * rows * sum_l i_l o_l (False when only the
      input is differentiated, e.g. the critic inside the SAC actor loss).
    Input gradients of layers 2..L are always needed to reach earlier layers: 2 * rows * sum_{l>=2} i_l o_l;
    the first layer's input gradient 2 * rows * i_1 o_1 only with ``first_input_grad``.
    """
    fwd = [2 * int(rows) * i * o for i, o in layers]
    w = sum(fwd) if weight_grads else 0
    x = sum(fwd[1:]) + (fwd[0] if first_input_grad else 0)
    return w + x


def mlp_train_flops(rows: int, layers: Sequence[tuple[int, int]], members: int = 1) -> int:
    """One gradient of a loss on an MLP whose input is data, for ``members`` independent copies:
    members * (3 * F - F_1), F = 2 * rows * sum_l i_l o_l, F_1 = 2 * rows * i_1 o_1
    (forward + weight gradients + input gradients of layers 2..L)."""
    return int(members) * (mlp_forward_flops(rows, layers) + mlp_backward_flops(rows, layers))


# ----------------------------------------------------------------------------------------------
# dynamics ensemble (wme.models.network.GaussianMLP, wme.models.fit train_step / eval_fn)
# ----------------------------------------------------------------------------------------------


def ensemble_layers(obs_dim: int, act_dim: int, hidden: Sequence[int], *, learn_reward: bool = True,
                    state_independent_logvar: bool = False) -> list[tuple[int, int]]:
    """Layers of one GaussianMLP member: input S + A, the hidden widths, and the head
    2 * D (mean and raw log-variance, D = S + 1 with a learned reward, else S) or D alone with a
    state-independent log-variance (then the log-variance is a parameter vector, no product)."""
    d = int(obs_dim) + (1 if learn_reward else 0)
    out = d if state_independent_logvar else 2 * d
    return mlp_layers(int(obs_dim) + int(act_dim), hidden, out)


def ensemble_train_step_flops(members: int, batch: int, obs_dim: int, act_dim: int, hidden: Sequence[int],
                              **kw) -> int:
    """One ensemble training step (``wme.models.fit`` train_step: every member takes one Adam step on
    its own minibatch of ``batch`` rows):

        E * (3 F - F_1),  F = 2 B sum_l i_l o_l over the member's layers (S+A) -> h_1 .. h_L -> 2D,
                          F_1 = 2 B (S + A) h_1   (no input gradient for the data input).

    Hopper defaults (S=11, A=3, D=12, 4 x 200, B=256, E=7):
        F = 2*256*(14*200 + 3*200*200 + 200*24) = 65,331,200;  step = 7 * (3F - 2*256*14*200) = 1,361,920,000.
    """
    layers = ensemble_layers(obs_dim, act_dim, hidden, **kw)
    return mlp_train_flops(batch, layers, members)


def ensemble_forward_flops(members: int, rows: int, obs_dim: int, act_dim: int, hidden: Sequence[int],
                           **kw) -> int:
    """All members forward on ``rows`` inputs (``forward_normalized`` / ``step`` / eval_fn): E * F(rows)."""
    return int(members) * mlp_forward_flops(rows, ensemble_layers(obs_dim, act_dim, hidden, **kw))


def ensemble_fit_flops(members: int, batch: int, obs_dim: int, act_dim: int, hidden: Sequence[int], *,
                       epochs: int, num_train: int, num_holdout: int, **kw) -> int:
    """One ``wme.models.fit`` call that ran ``epochs`` epochs on ``num_train`` training rows:

        epochs * (steps_per_epoch * train_step(B) + E F(num_holdout)) + E F(num_holdout)
        with B = min(batch, num_train), steps_per_epoch = max(1, num_train // B);

    the last term is the held-out evaluation before the first epoch."""
    b = min(int(batch), int(num_train))
    steps = max(1, int(num_train) // b)
    step = ensemble_train_step_flops(members, b, obs_dim, act_dim, hidden, **kw)
    ho = ensemble_forward_flops(members, num_holdout, obs_dim, act_dim, hidden, **kw)
    return int(epochs) * (steps * step + ho) + ho


# ----------------------------------------------------------------------------------------------
# SAC (wme.agents.sac.networks, losses, agent.make_update)
# ----------------------------------------------------------------------------------------------


def sac_actor_layers(obs_dim: int, act_dim: int, hidden: Sequence[int]) -> list[tuple[int, int]]:
    """TanhGaussianActor: S -> hidden -> 2A (mean and raw log-std)."""
    return mlp_layers(obs_dim, hidden, 2 * int(act_dim))


def sac_critic_layers(obs_dim: int, act_dim: int, hidden: Sequence[int]) -> list[tuple[int, int]]:
    """One Q network of TwinCritic: (S + A) -> hidden -> 1."""
    return mlp_layers(int(obs_dim) + int(act_dim), hidden, 1)


def sac_update_flops(obs_dim: int, act_dim: int, hidden: Sequence[int], batch: int, num_critics: int = 2) -> dict:
    """Matmul FLOPs of one SAC gradient step (``wme.agents.sac.make_update``), by part.

    With Fa = actor forward on B rows, Fa1 its first layer, Fc = one critic forward on B rows,
    Fc1 its first layer, C = num_critics (2, the twin critics, computed as one 2-member batch):

      critic loss (grad wrt critic params):
        actor forward on s' (a' ~ pi(.|s'); not differentiated)        Fa
        target critics forward on (s', a')  (not differentiated)        C Fc
        critics forward on (s, a) + backward (weights, inputs of l>=2)  C (3 Fc - Fc1)
      actor loss (grad wrt actor params):
        actor forward on s + backward (weights, inputs of l>=2)         3 Fa - Fa1
        critics forward on (s, a_pi)                                     C Fc
        critics backward for the input gradient only (all layers,
          first included; no critic weight gradients)                   C Fc
      alpha loss, Adam, Polyak target update: no matrix products.

      total = 4 Fa - Fa1 + C (6 Fc - Fc1)

    Hopper defaults (S=11, A=3, 256 x 256, B=256): Fa = 2*256*(11*256 + 256*256 + 256*6) = 35,782,656,
    Fc = 2*256*(14*256 + 256*256 + 256) = 35,520,512, total = 564,264,960 FLOPs per update.
    Returns a dict of the parts and ``total``.
    """
    B, C = int(batch), int(num_critics)
    la, lc = sac_actor_layers(obs_dim, act_dim, hidden), sac_critic_layers(obs_dim, act_dim, hidden)
    fa, fc = mlp_forward_flops(B, la), mlp_forward_flops(B, lc)
    parts = {
        "critic_loss.actor_forward_next": fa,
        "critic_loss.target_critics_forward": C * fc,
        "critic_loss.critics_forward_backward": C * (fc + mlp_backward_flops(B, lc)),
        "actor_loss.actor_forward_backward": fa + mlp_backward_flops(B, la),
        "actor_loss.critics_forward": C * fc,
        "actor_loss.critics_input_grad": C * mlp_backward_flops(B, lc, weight_grads=False, first_input_grad=True),
    }
    parts["total"] = sum(parts.values())
    return parts


def sac_policy_flops(rows: int, obs_dim: int, act_dim: int, hidden: Sequence[int]) -> int:
    """Actor forward (a sampled action) on ``rows`` states: Fa(rows)."""
    return mlp_forward_flops(rows, sac_actor_layers(obs_dim, act_dim, hidden))


# ----------------------------------------------------------------------------------------------
# Algorithm 3 M-step (wme.algorithms.optimization.mstep._chunk_fn)
# ----------------------------------------------------------------------------------------------


def model_transition_flops(rows: int, obs_dim: int, act_dim: int, sac_hidden: Sequence[int], model_members: int,
                           model_hidden: Sequence[int], error_hidden: Sequence[int], *,
                           learn_reward: bool = True, state_independent_logvar: bool = False) -> int:
    """Products of ``rows`` penalised model transitions of the M-step: the policy's action
    (actor forward), ALL E members of the ensemble forward (``wme.models.step`` evaluates every member,
    then picks an elite per row), and the error model c_hat forward ((S + A) -> error hidden -> 1):

        Fa(rows) + E F_model(rows) + F_err(rows)."""
    return (sac_policy_flops(rows, obs_dim, act_dim, sac_hidden)
            + ensemble_forward_flops(model_members, rows, obs_dim, act_dim, model_hidden, learn_reward=learn_reward,
                                     state_independent_logvar=state_independent_logvar)
            + mlp_forward_flops(rows, mlp_layers(int(obs_dim) + int(act_dim), error_hidden, 1)))


def mstep_rows_in_chunk(mode: str, start_iteration: int, length: int, *, num_envs: int, branch_every: int,
                        branch_batch_size: int, branch_horizon: int) -> int:
    """Model transitions computed (valid or not: the shapes are fixed) by iterations
    [start, start + length) of the M-step: num_envs per iteration in ``episodes`` mode; in ``branched``
    mode branch_batch_size * branch_horizon at every iteration that is a multiple of branch_every."""
    if mode == "episodes":
        return int(num_envs) * int(length)
    start, stop = int(start_iteration), int(start_iteration) + int(length)
    rounds = (stop - 1) // int(branch_every) - (start - 1) // int(branch_every)  # multiples of branch_every
    return rounds * int(branch_batch_size) * int(branch_horizon)


def mstep_chunk_flops(*, length: int, updates_per_iteration: int, sac_batch: int, rows: int, obs_dim: int,
                      act_dim: int, sac_hidden: Sequence[int], model_members: int, model_hidden: Sequence[int],
                      error_hidden: Sequence[int], **kw) -> dict:
    """One M-step chunk in which every iteration updates:

        length * upi * sac_update(B) + model_transition(rows)

    (rows from :func:`mstep_rows_in_chunk`). Returns the parts and ``total``."""
    sac = sac_update_flops(obs_dim, act_dim, sac_hidden, sac_batch)["total"]
    upd = int(length) * int(updates_per_iteration) * sac
    roll = model_transition_flops(rows, obs_dim, act_dim, sac_hidden, model_members, model_hidden, error_hidden, **kw)
    return {"sac_updates": upd, "model_transitions": roll, "sac_update_each": sac, "total": upd + roll}


# ----------------------------------------------------------------------------------------------
# achieved rate vs peak
# ----------------------------------------------------------------------------------------------


def gflops(flops: float, seconds: float) -> float:
    return float(flops) / float(seconds) / 1e9


def rate_line(label: str, flops: float, seconds: float, peak: float | None, shape_peak: float | None = None) -> str:
    """'label: X GFLOP/s = p % of peak [(q % of the same-shape matmul rate)]'."""
    g = gflops(flops, seconds)
    s = f"{label}: {g:9.2f} GFLOP/s"
    if peak:
        s += f" = {100.0 * g / peak:5.1f} % of peak ({peak:.1f})"
    if shape_peak:
        s += f", {100.0 * g / shape_peak:5.1f} % of the same-shape matmul rate ({shape_peak:.1f})"
    return s


# ----------------------------------------------------------------------------------------------
# self-check: analytic counts vs the matmuls in XLA's HLO
# ----------------------------------------------------------------------------------------------

_TENSOR = re.compile(r"tensor<([0-9x]*)x?[a-z]+[0-9]*>")


def _dims(s: str) -> list[int]:
    return [int(v) for v in s.split("x") if v] if s else []


def stablehlo_dot_flops(text: str) -> int:
    """Sum of 2 * prod(output) * prod(contracted dims) over the ``stablehlo.dot_general`` ops of a lowered
    module's text (before XLA's optimisations; ops inside called functions are counted once per definition)."""
    total = 0
    for line in text.splitlines():
        if "stablehlo.dot_general" not in line:
            continue
        sig = line.rsplit(" : ", 1)[1]
        shapes = [_dims(m.group(1).rstrip("x")) for m in _TENSOR.finditer(sig)]
        lhs, out = shapes[0], shapes[-1]
        cm = re.search(r"contracting_dims = \[([0-9, ]*)\] x", line)
        contract = [int(v) for v in cm.group(1).split(",") if v.strip()] if cm else []
        total += 2 * math.prod(out) * math.prod(lhs[d] for d in contract)
    return total


_HLO_DEF = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+) = [a-z0-9]+\[([0-9,]*)\]")


def compiled_dot_flops(text: str) -> int:
    """The same sum over the ``dot(...)`` instructions of XLA's optimised HLO (``compiled.as_text()``),
    resolving operand shapes from their definitions. XLA may have rewritten some products (e.g. a
    product with an output width of 1 into multiply + reduce), which this count then misses."""
    shapes = {}
    for line in text.splitlines():
        m = _HLO_DEF.match(line)
        if m:
            shapes[m.group(1)] = _dims(m.group(2).replace(",", "x"))
    total = 0
    for line in text.splitlines():
        m = _HLO_DEF.match(line)
        if not m or " dot(" not in line:
            continue
        out = shapes[m.group(1)]
        ops = re.search(r" dot\(%([\w.\-]+), %([\w.\-]+)\)", line)
        cm = re.search(r"lhs_contracting_dims=\{([0-9,]*)\}", line)
        if not ops or ops.group(1) not in shapes:
            continue
        lhs = shapes[ops.group(1)]
        contract = [int(v) for v in cm.group(1).split(",") if v] if cm else []
        total += 2 * math.prod(out) * math.prod(lhs[d] for d in contract)
    return total


def xla_counts(fn, *args) -> dict:
    """Matmul FLOPs of jit(fn)(*args) in the lowered (StableHLO) and compiled (HLO) programs, and
    XLA's ``cost_analysis()['flops']`` (all FLOPs, element-wise ones included) where available."""
    import jax

    lowered = jax.jit(fn).lower(*args)
    compiled = lowered.compile()
    out = {"stablehlo_dots": stablehlo_dot_flops(lowered.as_text()), "compiled_dots": None, "cost_analysis": None}
    try:
        out["compiled_dots"] = compiled_dot_flops(compiled.as_text())
    except Exception:  # noqa: BLE001 - a diagnostic only
        pass
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        out["cost_analysis"] = float(ca["flops"]) if ca and "flops" in ca else None
    except Exception:  # noqa: BLE001
        pass
    return out


def _mstep_iteration_case(S: int, A: int):
    import dataclasses

    import jax
    import jax.numpy as jnp
    import numpy as np

    from wme.agents.sac import init_state, make_spec
    from wme.algorithms.optimization import mstep as ms
    from wme.algorithms.optimization import optimization_preset
    from wme.data.normalizer import Normalizer
    from wme.models import init_ensemble
    from wme.models import error_model as werr

    cfg = optimization_preset("cpu", num_envs=4, learning_starts=0)
    spec = make_spec(S, [-1.0] * A, [1.0] * A, dataclasses.replace(cfg.sac, gamma=float(cfg.gamma)))
    model = init_ensemble(jax.random.PRNGKey(0), S, A, cfg.model)
    ecfg = cfg.error_model
    net = werr._net(ecfg)
    em = werr.ErrorModel(params=net.init(jax.random.PRNGKey(1), jnp.zeros((1, S + A)))["params"],
                         input_norm=Normalizer.identity(S + A), target_mean=jnp.float32(0.0),
                         target_std=jnp.float32(1.0), h_min=jnp.float32(0.0), config=ecfg, in_dim=S + A)
    n = 1000
    d = {"observations": jnp.zeros((n, S)), "actions": jnp.zeros((n, A)), "rewards": jnp.zeros((n,)),
         "next_observations": jnp.zeros((n, S)), "dones": jnp.zeros((n,))}
    init_obs = jnp.zeros((10, S))
    inp = ms.MStepInputs(model=model, error_model=em, coef=jnp.float32(0.1), reward_clip=jnp.float32(100.0),
                         max_abs_state=jnp.float32(1e10), state_low=jnp.full((S,), -np.inf, jnp.float32),
                         state_high=jnp.full((S,), np.inf, jnp.float32), halt_low=jnp.full((S,), -np.inf, jnp.float32),
                         halt_high=jnp.full((S,), np.inf, jnp.float32), halt_reward=jnp.float32(0.0),
                         halt_disagreement=jnp.float32(np.inf), data=d,
                         init_obs=init_obs)
    carry = ms.init_mstep_carry(jax.random.PRNGKey(2), init_state(jax.random.PRNGKey(3), spec), spec, init_obs,
                                dataclasses.replace(cfg, buffer_size=1000))
    run = ms._chunk_fn(ms._static_for(spec, cfg, None), 1)
    f = mstep_chunk_flops(length=1, updates_per_iteration=cfg.updates_per_iteration,
                          sac_batch=spec.config.batch_size, rows=cfg.num_envs, obs_dim=S, act_dim=A,
                          sac_hidden=spec.config.hidden_sizes, model_members=cfg.model.num_members,
                          model_hidden=cfg.model.hidden_sizes, error_hidden=ecfg.hidden_sizes)
    return ("M-step iteration (cpu preset, 4 envs)", f["total"], xla_counts(run, carry, inp))


def self_check(verbose: bool = True) -> bool:
    """Compare the analytic counts with XLA's for (1) a plain ReLU MLP forward + backward, (2) one
    ensemble training step of the library (Hopper sizes, 7 x 4 x 200, batch 256), (3) one SAC update of
    the library (256 x 256, batch 256), (4) one Algorithm 3 M-step iteration of the library (``cpu``
    preset networks, 4 model envs). Returns True when the analytic count equals the StableHLO matmul
    count in every case."""
    import jax
    import jax.numpy as jnp
    import flax.linen as nn

    from wme.agents.sac import SACConfig, init_state, make_spec, make_update
    from wme.models import EnsembleConfig, init_ensemble
    from wme.models.fit import _make_steps

    S, A, B = 11, 3, 256
    rows = []

    # (1) plain MLP: x (B, 14) -> 200 -> 200 -> 24, squared-error loss, gradient wrt the parameters
    class _MLP(nn.Module):
        @nn.compact
        def __call__(self, x):
            for w in (200, 200):
                x = nn.relu(nn.Dense(w)(x))
            return nn.Dense(24)(x)

    mlp = _MLP()
    x = jnp.ones((B, S + A))
    p = mlp.init(jax.random.PRNGKey(0), x)
    layers = mlp_layers(S + A, (200, 200), 24)
    rows.append(("MLP 14-200-200-24 fwd+bwd, B=256", mlp_train_flops(B, layers),
                 xla_counts(jax.grad(lambda p, x: jnp.mean(mlp.apply(p, x) ** 2)), p, x)))

    # (2) one ensemble training step (the library's train_step, Adam included)
    E, hidden = 7, (200, 200, 200, 200)
    cfg = EnsembleConfig(num_members=E, num_elites=5, hidden_sizes=hidden, batch_size=B)
    model = init_ensemble(jax.random.PRNGKey(0), S, A, cfg)
    step, _, opt = _make_steps(model, cfg, None)
    xs, ys, ws = jnp.ones((E, B, S + A)), jnp.ones((E, B, S + 1)), jnp.ones((E, B))
    rows.append((f"ensemble train step {E} x 4x200, B=256", ensemble_train_step_flops(E, B, S, A, hidden),
                 xla_counts(lambda p, o, x, y, w: step(p, o, x, y, w)[:2], model.params, opt.init(model.params),
                            xs, ys, ws)))

    # (3) one SAC update (the library's make_update)
    spec = make_spec(S, [-1.0] * A, [1.0] * A, SACConfig(hidden_sizes=(256, 256), batch_size=B))
    state = init_state(jax.random.PRNGKey(1), spec)
    batch = {"observations": jnp.ones((B, S)), "actions": jnp.zeros((B, A)), "rewards": jnp.zeros((B,)),
             "next_observations": jnp.ones((B, S)), "dones": jnp.zeros((B,))}
    upd = make_update(spec)
    rows.append(("SAC update 256x256 twin critics, B=256", sac_update_flops(S, A, (256, 256), B)["total"],
                 xla_counts(lambda s, b, k: upd(s, b, k)[0], state, batch, jax.random.PRNGKey(2))))

    # (4) one M-step iteration of Algorithm 3 (the library's _chunk_fn with length 1, episodes mode): rollout of
    # num_envs model steps + one SAC update; the cpu preset's networks with 4 envs (the loop body's products
    # appear once in the program, so this is one iteration's count)
    rows.append(_mstep_iteration_case(S, A))

    ok = True
    if verbose:
        print(f"jax {jax.__version__}, backend {jax.default_backend()}")
        print(f"{'case':42s} {'analytic':>14s} {'StableHLO dots':>15s} {'compiled dots':>14s} "
              f"{'cost_analysis':>14s}  analytic/cost")
    for name, ana, xc in rows:
        ok &= ana == xc["stablehlo_dots"]
        if verbose:
            fmt = lambda v: f"{v:14,.0f}" if v is not None else f"{'n/a':>14s}"  # noqa: E731
            ratio = f"{ana / xc['cost_analysis']:.3f}" if xc["cost_analysis"] else "n/a"
            print(f"{name:42s} {ana:14,d} {xc['stablehlo_dots']:15,d} {fmt(xc['compiled_dots'])} "
                  f"{fmt(xc['cost_analysis'])}  {ratio}")
    if verbose:
        print("analytic == StableHLO matmul FLOPs for every case:", ok)
        print("(compiled dots can be lower where XLA rewrote a width-1 product as multiply+reduce; cost_analysis "
              "also counts element-wise FLOPs: activations, losses, Adam)")
    return ok


if __name__ == "__main__":
    import sys

    sys.exit(0 if self_check() else 1)
