"""Mixed precision for the networks ``wme`` trains: the ``precision`` setting of the ensemble, the
density-ratio MLP, the error model c_hat and SAC.

``"float32"``: every matrix product in float32 (flax's ``nn.Dense``).
``"auto"`` (the default of the D4RL-scale ensemble, error model c_hat and ratio MLP): ``"bf16"`` where the
hardware multiplies bfloat16 natively (a GPU or TPU backend; a CPU whose /proc/cpuinfo flags include
``amx_bf16`` or ``avx512_bf16``), else ``"float32"`` (:func:`resolve_precision`). A CPU without those
instructions converts bfloat16 operands back to float32 in software, so there bf16 products cost time
instead of saving it (docs/performance.md). Runs record the resolved value (:func:`resolved_precisions`).
``"bf16"``: the products of the HIDDEN-TO-HIDDEN layers take bfloat16 inputs and accumulate in float32:

    z = bf16(h) @ bf16(W) -> float32,    dh = bf16(g) @ bf16(W)^T -> float32,    dW = bf16(h)^T @ bf16(g) -> float32

(g = dL/dz). Parameters, biases, activations, losses, gradients as stored and the optimiser state stay
float32; only the matmul operands are rounded (8 significant bits). The first layer (its inputs are the
data, e.g. 14 columns for Hopper's (s, a)) and the output layer (its outputs are means and
log-variances, whose rounding the likelihood would feel) stay float32: they are a few per cent of the
FLOPs of a 4 x 200 or 2 x 256 network and run no faster in bfloat16 on CPU (machine_peak.py).

Why a custom VJP: on XLA's CPU backend a bfloat16 product runs on the fast (YNNPACK / AMX) path only
when its left operand contracts over its last axis. The forward product and dh do; JAX's own transpose
rule writes dW as a contraction over the batch axis of h, which XLA then silently computes in float32
(and a plain transpose of h is folded back into the product). :func:`bf16_matmul` therefore gives dW
a physically transposed h, built with a gather by a fixed permutation (which XLA does not fold), on
CPU; other backends (GPU tensor cores) take the plain transpose.
"""

from __future__ import annotations

import functools
from typing import Literal, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

PRECISIONS = ("float32", "bf16", "auto")
Precision = Literal["float32", "bf16", "auto"]
"""The type of every config's ``precision`` field (the CLI lists the three choices)."""
NATIVE_BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
"""/proc/cpuinfo flags of x86 CPUs with bfloat16 matrix instructions."""


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ValueError naming them."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {list(PRECISIONS)}")
    return precision


def cpuinfo_has_native_bf16(cpuinfo: str) -> bool:
    """Whether a /proc/cpuinfo text lists one of :data:`NATIVE_BF16_CPU_FLAGS` on a ``flags`` line of EVERY
    processor it describes (a processor without them would run the products slowly); False for a text
    without ``flags`` lines (e.g. an ARM cpuinfo, whose ``Features`` lines name no such flag)."""
    per_cpu = [set(line.split(":", 1)[1].split()) for line in cpuinfo.splitlines()
               if line.split(":", 1)[0].strip() == "flags" and ":" in line]
    return bool(per_cpu) and all(any(f in flags for f in NATIVE_BF16_CPU_FLAGS) for flags in per_cpu)


@functools.lru_cache(maxsize=4)
def native_bf16(cpuinfo_path: str = "/proc/cpuinfo") -> bool:
    """Whether JAX's default backend multiplies bfloat16 natively: any non-CPU backend (GPU, TPU); a CPU
    whose ``cpuinfo_path`` says so (:func:`cpuinfo_has_native_bf16`; False where the file is unreadable)."""
    if jax.default_backend() != "cpu":
        return True
    try:
        with open(cpuinfo_path) as f:
            return cpuinfo_has_native_bf16(f.read())
    except OSError:
        return False


def resolve_precision(precision: str) -> str:
    """``"float32"`` or ``"bf16"``: ``precision`` itself, or for ``"auto"`` bf16 iff :func:`native_bf16`."""
    check_precision(precision)
    if precision == "auto":
        return "bf16" if native_bf16() else "float32"
    return precision


@functools.lru_cache(maxsize=64)
def _transpose_permutation(rows: int, cols: int) -> np.ndarray:
    """Flat indices p with x.reshape(-1)[p].reshape(cols, rows) == x.T for x of shape (rows, cols)."""
    return np.arange(rows * cols, dtype=np.int32).reshape(rows, cols).T.reshape(-1)


def _materialized_transpose(x):
    """x.T (2-D) as a new array: a gather on CPU (see the module doc), ``x.T`` elsewhere."""
    if jax.default_backend() != "cpu":
        return x.T
    rows, cols = x.shape
    return x.reshape(-1)[_transpose_permutation(rows, cols)].reshape(cols, rows)


@jax.custom_vjp
def bf16_matmul(x, w):
    """x (N, I) @ w (I, O) -> (N, O) float32, from bfloat16 operands (float32 accumulation)."""
    return jnp.matmul(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), preferred_element_type=jnp.float32)


def _bf16_matmul_fwd(x, w):
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    return jnp.matmul(xb, wb, preferred_element_type=jnp.float32), (xb, wb)


def _bf16_matmul_bwd(residuals, g):
    xb, wb = residuals
    gb = g.astype(jnp.bfloat16)
    dx = jnp.einsum("no,io->ni", gb, wb, preferred_element_type=jnp.float32)
    dw = jnp.matmul(_materialized_transpose(xb), gb, preferred_element_type=jnp.float32)
    return dx, dw


bf16_matmul.defvjp(_bf16_matmul_fwd, _bf16_matmul_bwd)


def bf16_dot_general(inputs, kernel, dimension_numbers, precision=None, preferred_element_type=None):
    """A ``dot_general`` for ``nn.Dense``: inputs (..., I) @ kernel (I, O) by :func:`bf16_matmul`.

    Only Dense's own contraction (last axis of inputs with the first of kernel, no batch axes) is
    accepted; ``precision`` and ``preferred_element_type`` are ignored (the result is float32).
    """
    (lhs_contract, rhs_contract), (lhs_batch, rhs_batch) = dimension_numbers
    if tuple(lhs_contract) != (inputs.ndim - 1,) or tuple(rhs_contract) != (0,) or lhs_batch or rhs_batch:
        raise ValueError(f"bf16_dot_general supports Dense's contraction only, got {dimension_numbers}")
    lead = inputs.shape[:-1]
    out = bf16_matmul(inputs.reshape(-1, inputs.shape[-1]), kernel)
    return out.reshape(*lead, kernel.shape[-1])


def dense(features: int, precision: str = "float32", name=None, **kwargs) -> nn.Dense:
    """``nn.Dense(features)`` whose product is float32 or :func:`bf16_matmul` (parameters float32 either way;
    ``"auto"``: :func:`resolve_precision`)."""
    if resolve_precision(precision) == "bf16":
        kwargs["dot_general"] = bf16_dot_general
    return nn.Dense(features, name=name, **kwargs)


def hidden_precisions(num_hidden: int, precision: str) -> Sequence[str]:
    """The precision of each of ``num_hidden`` hidden Dense layers: the first (fed by the data) is
    float32, the others ``precision`` resolved (:func:`resolve_precision`; the output layer, not counted
    here, is always float32)."""
    return ["float32"] + [resolve_precision(precision)] * max(0, num_hidden - 1)


def resolved_precisions(config: dict, prefix: str = "") -> dict:
    """``{path: "float32" | "bf16"}`` for every ``precision`` entry of ``config`` (nested dicts of a
    config's JSON form), resolved (:func:`resolve_precision`), e.g. ``{"model": "float32", "sac": "float32"}``
    for an OptimizationConfig's dict on a CPU without native bfloat16 ("" for a top-level entry; nested
    paths joined by "."). What a run records beside its configuration, which keeps ``"auto"`` as given."""
    out = {}
    for k, v in config.items():
        if k == "precision" and isinstance(v, str):
            out[prefix] = resolve_precision(v)
        elif isinstance(v, dict):
            out.update(resolved_precisions(v, f"{prefix}.{k}" if prefix else k))
    return out


def without_float32_precision(obj):
    """``obj`` (nested dicts / lists of a config's JSON form) with every ``"precision": "auto"`` entry
    replaced by what it resolves to here (:func:`resolve_precision`), then every ``"precision": "float32"``
    entry removed, for run ids, fingerprints and stored configs. Every run written before the ``precision``
    fields existed was float32 and holds no such entry, so a float32 run (or an ``"auto"`` one that resolves
    to float32) still compares equal and resumes; a bf16 one is a different run, whether it says
    ``"bf16"`` or ``"auto"`` on a machine with native bfloat16."""
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if k == "precision" and v == "auto":
                v = resolve_precision(v)
            if not (k == "precision" and v == "float32"):
                out[k] = without_float32_precision(v)
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(without_float32_precision(v) for v in obj)
    return obj
