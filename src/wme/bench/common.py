"""Helpers shared by the benchmark grids: JSON-safe atomic writes, machine facts, the package's copy of
the paper's tables and the start-up of the optional Ray backend."""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path
from typing import Optional

import jax
import numpy as np

from wme.checked_io import read_json_file
from wme.jsonio import write_json_atomic


def _clean(x):
    """JSON-safe copy: numpy -> Python, tuples -> lists, non-finite floats -> None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def _read_json(path):
    """A benchmark record; a truncated or garbled file raises CorruptFileError naming it."""
    return read_json_file(path, "a benchmark record")


def _write_json(path: Path, obj) -> None:
    """Atomic JSON write of the JSON-safe copy (:func:`_clean`; non-finite floats become null)."""
    write_json_atomic(path, _clean(obj), allow_nan=False)


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, where ``platform.processor()`` is empty), else
    ``platform.processor()`` or the architecture."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """Platform, Python, CPU model and count, and JAX backend of this process."""
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


def paper_reference_path() -> Path:
    """The package's copy of the paper's tables: ``wme/eval/reference/paper_table1.json``."""
    return Path(__file__).resolve().parents[1] / "eval" / "reference" / "paper_table1.json"


def start_ray(address: Optional[str] = None):
    """The ``ray`` module, connected: ``ray.init(address=address or $RAY_ADDRESS)`` unless Ray is already
    initialised in this process. When neither is set, a new local instance without the dashboard (and so
    without its jobs API: no HTTP server that accepts jobs from any local user). ValueError when Ray (the
    optional extra ``wme[ray]``) is not installed."""
    try:
        import ray
    except ImportError as e:  # pragma: no cover - depends on the optional extra
        raise ValueError("backend 'ray' needs the optional extra: pip install 'wme[ray]'") from e
    address = address or os.environ.get("RAY_ADDRESS")
    if not ray.is_initialized():
        ray.init(address=address) if address else ray.init(include_dashboard=False)
    return ray
