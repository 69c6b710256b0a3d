"""Measures this machine's sustained matmul throughput with JAX, the ceiling in docs/performance.md.

Sustained matrix-multiply throughput of this machine with JAX (the ceiling the other benchmarks are
compared with).

For float32 (float32 inputs and accumulation) and bfloat16 (bfloat16 inputs, float32 accumulation:
``jnp.matmul(a, b, preferred_element_type=jnp.float32)``) it times

* large square products n x n x n (default n = 1024, 2048, 4096), and
* the shapes of the project's hot loops, with their member axis:
  - dynamics ensemble (E = 7 members, batch B = 256, Hopper S = 11, A = 3, width 200):
    E x B x (S+A=14) by E x 14 x 200, E x B x 200 by E x 200 x 200, and E x B x 200 by E x 200 x 24
    (the head 2 (S + 1));
  - SAC (width 256, batch 256): one network's hidden layer 256 x 256 x 256, the twin critics' hidden layer
    as a 2-member batch 2 x 256 x 256 x 256, and their input layer 2 x 256 x 14 x 256.

Each measurement is a jitted ``lax.fori_loop`` of many products. Every iteration multiplies a different
left operand (one of 4 pre-generated ones, picked by the loop index, so XLA cannot hoist the product out
of the loop) and adds the product into an accumulator that is returned (so it cannot be dropped); the
accumulation is m x n extra additions per 2 m k n FLOPs, which are not counted (for k = 14 that is
about 3.6 % of extra work, so small-k rates are slightly understated). The number of iterations is
calibrated so that one repeat takes about ``--min-time`` seconds; the figure reported is the best of
``--repeats`` repeats (``block_until_ready`` before the clock stops). FLOPs: 2 m k n per product
(times the member count).

The peak of a precision is the best rate over all its cases. Prints a table and writes JSON
(``--out``, default ``benchmarks/performance/results/machine_peak.json``) with the machine (CPU model, cores,
memory, JAX version, device), the date and the command. Other benchmarks import :func:`load_peak`
/ :func:`resolve_peak` (and :func:`measure_peak` for an in-process estimate).

    .venv/bin/python benchmarks/performance/machine_peak.py [--repeats 5] [--min-time 1.0] [--sizes 1024 2048 4096]
    .venv/bin/python benchmarks/performance/machine_peak.py --quick      # a functionality check (seconds; not a measurement)
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import shlex
import sys
import time
from typing import Iterable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
DEFAULT_OUT = os.path.join(HERE, "results", "machine_peak.json")
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
_NUM_OPERANDS = 4  # distinct left operands cycled through by the loop index


# ----------------------------------------------------------------------------------------------
# cases
# ----------------------------------------------------------------------------------------------


def case(name: str, m: int, k: int, n: int, batch: int = 1, group: str = "") -> dict:
    """One product shape: ``batch`` independent (m, k) x (k, n) products (batch 1: a plain 2-D matmul)."""
    return {"name": name, "group": group, "batch": int(batch), "m": int(m), "k": int(k), "n": int(n),
            "flops_per_product": 2 * int(batch) * int(m) * int(k) * int(n)}


def default_cases(sizes: Sequence[int] = (1024, 2048, 4096), *, members: int = 7, batch: int = 256,
                  obs_dim: int = 11, act_dim: int = 3, model_hidden: int = 200, sac_hidden: int = 256,
                  sac_batch: int = 256, num_critics: int = 2) -> list[dict]:
    """The square cases and the hot-loop cases described in the module docstring."""
    inp, head = obs_dim + act_dim, 2 * (obs_dim + 1)
    out = [case(f"square {s}", s, s, s, group="square") for s in sizes]
    out += [
        case(f"ensemble in {members}x{batch}x{inp}x{model_hidden}", batch, inp, model_hidden, members, "ensemble"),
        case(f"ensemble hidden {members}x{batch}x{model_hidden}x{model_hidden}", batch, model_hidden, model_hidden,
             members, "ensemble"),
        case(f"ensemble out {members}x{batch}x{model_hidden}x{head}", batch, model_hidden, head, members, "ensemble"),
        case(f"sac hidden {sac_batch}x{sac_hidden}x{sac_hidden}", sac_batch, sac_hidden, sac_hidden, 1, "sac"),
        case(f"sac twin hidden {num_critics}x{sac_batch}x{sac_hidden}x{sac_hidden}", sac_batch, sac_hidden, sac_hidden,
             num_critics, "sac"),
        case(f"sac twin in {num_critics}x{sac_batch}x{inp}x{sac_hidden}", sac_batch, inp, sac_hidden, num_critics,
             "sac"),
    ]
    return out


# ----------------------------------------------------------------------------------------------
# measurement
# ----------------------------------------------------------------------------------------------


def _loop_fn(c: dict, dtype):
    lead = () if c["batch"] == 1 else (c["batch"],)

    @jax.jit
    def run(a_stack, b, iters):
        def body(i, acc):
            a = jax.lax.dynamic_index_in_dim(a_stack, i % _NUM_OPERANDS, axis=0, keepdims=False)
            return acc + jnp.matmul(a, b, preferred_element_type=jnp.float32)

        return jax.lax.fori_loop(0, iters, body, jnp.zeros(lead + (c["m"], c["n"]), jnp.float32))

    key = jax.random.PRNGKey(c["m"] * 7 + c["k"] * 13 + c["n"])
    ka, kb = jax.random.split(key)
    a = jax.random.normal(ka, (_NUM_OPERANDS,) + lead + (c["m"], c["k"]), jnp.float32).astype(dtype)
    b = (jax.random.normal(kb, lead + (c["k"], c["n"]), jnp.float32) / math.sqrt(c["k"])).astype(dtype)
    return run, a, b


def _time(run, a, b, iters: int) -> float:
    n = jnp.asarray(iters, jnp.int32)
    t0 = time.perf_counter()
    run(a, b, n).block_until_ready()
    return time.perf_counter() - t0


def measure_case(c: dict, dtype: str = "float32", *, repeats: int = 5, min_time: float = 1.0,
                 max_call_seconds: float = 30.0) -> dict:
    """Best-of-``repeats`` GFLOP/s of case ``c`` in ``dtype`` ("float32" or "bfloat16").

    The loop length is calibrated so that a repeat takes >= ``min_time`` s. A case whose single product
    takes longer than ``max_call_seconds`` is skipped (returned with ``skipped``)."""
    run, a, b = _loop_fn(c, DTYPES[dtype])
    t_compile = _time(run, a, b, 1)  # compiles; one product
    t1 = _time(run, a, b, 1)
    res = {**c, "dtype": dtype, "compile_and_first_call_s": t_compile}
    if t1 > max_call_seconds:
        return {**res, "skipped": f"one product took {t1:.1f} s > max_call_seconds={max_call_seconds}"}
    probe = max(1, int(min(1000, 0.1 * min_time / max(t1, 1e-7))))
    per = _time(run, a, b, probe) / probe
    iters = max(1, int(math.ceil(min_time / max(per, 1e-9))))
    secs = [_time(run, a, b, iters) for _ in range(max(1, int(repeats)))]
    rates = [iters * c["flops_per_product"] / s / 1e9 for s in secs]
    return {**res, "iterations": iters, "repeats": len(secs), "seconds": secs,
            "gflops_best": max(rates), "gflops_median": float(np.median(rates)),
            "us_per_product_best": 1e6 * min(secs) / iters}


def machine_info() -> dict:
    """CPU model (/proc/cpuinfo), logical / usable / physical cores, memory, the JAX device and versions."""
    info = {"platform": platform.platform(), "machine": platform.machine(), "python": platform.python_version(),
            "cpu_model": platform.processor() or None, "logical_cpus": os.cpu_count()}
    try:
        info["usable_cpus"] = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        info["usable_cpus"] = os.cpu_count()
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
        blocks = [b for b in text.split("\n\n") if b.strip()]
        kv = [dict((ln.split(":", 1)[0].strip(), ln.split(":", 1)[1].strip()) for ln in b.splitlines() if ":" in ln)
              for b in blocks]
        if kv:
            info["cpu_model"] = kv[0].get("model name", info["cpu_model"])
            cores = {(d.get("physical id"), d.get("core id")) for d in kv if "core id" in d}
            info["physical_cores"] = len(cores) or None
            info["cpu_mhz"] = kv[0].get("cpu MHz")
            flags = set(kv[0].get("flags", "").split())
            info["simd_flags"] = sorted(flags & {"avx", "avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni",
                                                  "amx_bf16", "amx_tile", "amx_int8", "avx_vnni"})
    except OSError:
        pass
    try:
        with open("/proc/meminfo") as f:
            for ln in f:
                if ln.startswith("MemTotal:"):
                    info["memory_gib"] = round(int(ln.split()[1]) / 2**20, 1)
    except OSError:
        pass
    try:
        info["load_average_at_start"] = list(os.getloadavg())
    except OSError:
        pass
    dev = jax.devices()[0]
    import jaxlib

    info.update({"jax": jax.__version__, "jaxlib": getattr(jaxlib, "__version__", None),
                 "backend": jax.default_backend(), "device": f"{dev.platform} ({getattr(dev, 'device_kind', '')})",
                 "device_count": jax.device_count(), "XLA_FLAGS": os.environ.get("XLA_FLAGS")})
    return info


def measure_peak(dtypes: Iterable[str] = ("float32", "bfloat16"), cases: Optional[Sequence[dict]] = None, *,
                 repeats: int = 5, min_time: float = 1.0, max_call_seconds: float = 30.0,
                 verbose: bool = True) -> dict:
    """Measure every case in every dtype. Returns the JSON-ready dict: ``machine``, ``settings``,
    ``results`` (one row per case and dtype), ``peak`` = {dtype: {gflops, case}} (the best rate of the dtype over
    all cases: the figure other benchmarks divide by) and ``peak_by_group`` = {dtype: {group: {gflops, case}}}."""
    cases = default_cases() if cases is None else list(cases)
    info = machine_info()  # before the measurements (its load average is the one at the start)
    date = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    results = []
    for dt in dtypes:
        for c in cases:
            r = measure_case(c, dt, repeats=repeats, min_time=min_time, max_call_seconds=max_call_seconds)
            results.append(r)
            if verbose:
                print(_row(r), flush=True)
    peak, by_group = {}, {}
    for dt in dtypes:
        ok = [r for r in results if r["dtype"] == dt and "gflops_best" in r]
        if ok:
            best = max(ok, key=lambda r: r["gflops_best"])
            peak[dt] = {"gflops": best["gflops_best"], "case": best["name"]}
            by_group[dt] = {}
            for g in sorted({r["group"] for r in ok}):
                bg = max((r for r in ok if r["group"] == g), key=lambda r: r["gflops_best"])
                by_group[dt][g] = {"gflops": bg["gflops_best"], "case": bg["name"]}
    return {"machine": info, "date": date,
            "settings": {"repeats": repeats, "min_time_s": min_time, "max_call_seconds": max_call_seconds,
                         "operands_cycled": _NUM_OPERANDS, "flops": "2*m*k*n per product (times the batch)",
                         "statistic": "best of repeats"},
            "results": results, "peak": peak, "peak_by_group": by_group}


HEADER = (f"{'dtype':9s} {'case':34s} {'GFLOP/s best':>12s} {'median':>9s} {'us/product':>11s} {'iters':>7s}")


def _row(r: dict) -> str:
    if "gflops_best" not in r:
        return f"{r['dtype']:9s} {r['name']:34s} skipped: {r.get('skipped')}"
    return (f"{r['dtype']:9s} {r['name']:34s} {r['gflops_best']:12.2f} {r['gflops_median']:9.2f} "
            f"{r['us_per_product_best']:11.1f} {r['iterations']:7d}")


# ----------------------------------------------------------------------------------------------
# reading the peak back (used by the throughput benchmarks)
# ----------------------------------------------------------------------------------------------


def _show(path: str) -> str:
    """``path`` relative to the working directory when it lies below it, else absolute."""
    ap = os.path.abspath(path)
    rel = os.path.relpath(ap)
    return ap if rel.startswith("..") else rel


def load_peak(path: str = DEFAULT_OUT) -> Optional[dict]:
    """The dict written by this script, or None when ``path`` does not exist."""
    if not path or not os.path.exists(path):
        return None
    with open(path) as f:
        return json.load(f)


def case_rate(peak_data: Optional[dict], dtype: str, *, batch: int, m: int, k: int, n: int) -> Optional[float]:
    """Best GFLOP/s measured for exactly this product shape and dtype in ``peak_data`` (None if absent)."""
    for r in (peak_data or {}).get("results", []):
        if (r.get("dtype") == dtype and "gflops_best" in r
                and (r["batch"], r["m"], r["k"], r["n"]) == (batch, m, k, n)):
            return float(r["gflops_best"])
    return None


def resolve_peak(dtype: str = "float32", path: str = DEFAULT_OUT, *, quick_sizes: Sequence[int] = (512, 1024),
                 quick_min_time: float = 0.2, quick_repeats: int = 3) -> tuple[float, str, Optional[dict]]:
    """(peak GFLOP/s for ``dtype``, a sentence saying where it comes from, the peak data or None).

    Reads ``path`` (written by this script) when it has a peak for ``dtype``; otherwise measures a quick
    in-process estimate: n^3 product loops for n in ``quick_sizes``, best of ``quick_repeats`` each, and
    the best of those (a few seconds; less reliable than a full run of this script)."""
    data = load_peak(path)
    if data and dtype in data.get("peak", {}):
        p = data["peak"][dtype]
        m = data.get("machine", {})
        tag = " [written by a --quick run: NOT a measurement]" if data.get("quick") else ""
        return (float(p["gflops"]), f"{dtype} peak {p['gflops']:.1f} GFLOP/s from {_show(path)} "
                f"({p['case']}; {m.get('cpu_model')}, {data.get('date')}){tag}", data)
    rows = [measure_case(case(f"square {n}", n, n, n, group="square"), dtype, repeats=quick_repeats,
                         min_time=quick_min_time) for n in quick_sizes]
    best = max(rows, key=lambda r: r["gflops_best"])
    why = "not found" if data is None else f"has no {dtype} peak"
    return (float(best["gflops_best"]), f"{dtype} peak {best['gflops_best']:.1f} GFLOP/s measured in-process "
            f"(quick estimate: best of {quick_repeats} x ~{quick_min_time} s loops of n^3 products, "
            f"n in {list(quick_sizes)}, best at {best['name']}; {_show(path)} {why}; "
            f"run benchmarks/performance/machine_peak.py for the real ceiling)", {"results": rows})


def peak_with_shape_rate(path: str, hidden: Sequence[int], *, batch: int, m: int):
    """(float32 peak, its source line, the file's rate of the hidden-layer product batch x m x h x h, or None when the
    hidden widths differ or the file lacks that case): what the throughput scripts compare themselves with."""
    peak, source, data = resolve_peak("float32", path)
    h = tuple(hidden)
    rate = case_rate(data, "float32", batch=batch, m=m, k=h[0], n=h[0]) if len(set(h)) == 1 else None
    return peak, source, rate


def command_line() -> str:
    return " ".join(shlex.quote(a) for a in [sys.executable, *sys.argv])


def add_rate_arguments(p: argparse.ArgumentParser) -> None:
    """The options every throughput script shares: --precision, --json, --peak."""
    p.add_argument("--precision", default="float32", choices=["float32", "bf16"],
                   help="matmul precision of the hidden-to-hidden layers (wme.precision)")
    p.add_argument("--json", default=None, help="also write the rates to this JSON file")
    p.add_argument("--peak", default=DEFAULT_OUT,
                   help="machine_peak.py JSON with the float32 peak (if missing: a quick in-process estimate)")


def write_result(path: str, payload: dict) -> dict:
    """Write ``payload`` with the machine (:func:`machine_info`), the UTC date and the command line to
    ``path`` (JSON, parent directories created); returns what was written."""
    out = {**payload, "machine": machine_info(), "command": command_line(),
           "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=2, default=float)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=5, help="timed repeats per case (best reported)")
    p.add_argument("--min-time", type=float, default=1.0, help="seconds per repeat (sets the loop length)")
    p.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048, 4096], help="square sizes n (n^3 products)")
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=sorted(DTYPES))
    p.add_argument("--groups", nargs="+", default=["square", "ensemble", "sac"], choices=["square", "ensemble", "sac"],
                   help="which cases to run")
    p.add_argument("--members", type=int, default=7, help="ensemble members of the ensemble cases")
    p.add_argument("--batch", type=int, default=256, help="per-member batch of the ensemble cases")
    p.add_argument("--max-call-seconds", type=float, default=30.0, help="skip a case whose single product is slower")
    p.add_argument("--quick", action="store_true",
                   help="functionality check: sizes 256 512, repeats 2, min-time 0.05 (not a measurement)")
    p.add_argument("--out", default=None,
                   help=f"JSON output ('' to skip; default {os.path.relpath(DEFAULT_OUT)}, none with --quick)")
    args = p.parse_args()
    if args.quick:
        args.sizes, args.repeats, args.min_time = [256, 512], 2, 0.05
    if args.out is None:
        args.out = "" if args.quick else DEFAULT_OUT
    cases = [c for c in default_cases(args.sizes, members=args.members, batch=args.batch) if c["group"] in args.groups]

    print(f"machine: {machine_info().get('cpu_model')}, {os.cpu_count()} cpus, jax {jax.__version__} "
          f"({jax.default_backend()})")
    print(f"best of {args.repeats} repeats of ~{args.min_time} s each; FLOPs = 2 m k n per product"
          + ("  [--quick: functionality check, NOT a measurement]" if args.quick else ""))
    print(HEADER)
    res = measure_peak(args.dtypes, cases, repeats=args.repeats, min_time=args.min_time,
                       max_call_seconds=args.max_call_seconds)
    res["command"] = command_line()
    res["quick"] = bool(args.quick)
    try:
        res["machine"]["load_average_at_end"] = list(os.getloadavg())
    except OSError:
        pass
    for dt, pk in res["peak"].items():
        groups = ", ".join(f"{g} {v['gflops']:.1f}" for g, v in res["peak_by_group"][dt].items())
        print(f"peak {dt:9s}: {pk['gflops']:10.2f} GFLOP/s  ({pk['case']}; best per group: {groups})")
    print(f"command: {res['command']}")
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
