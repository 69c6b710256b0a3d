"""JSON helpers shared by every layer: a numpy-aware ``default`` and an atomic writer."""

from __future__ import annotations

import json
import os

import numpy as np


def json_default(obj):
    """``json.dump(default=...)`` for numpy arrays / scalars, paths and sets; else ``str``."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (set, tuple)):
        return list(obj)
    return str(obj)


def write_json_atomic(path, obj, *, allow_nan: bool = True) -> None:
    """Write ``obj`` as indented JSON to ``path`` via a unique temporary file in the same directory,
    ``fsync`` and ``os.replace`` (``wme.rundir.atomic_path``), so the file either exists completely
    or not at all, also after a power loss, and two writers of one file never share a temporary."""
    from wme.rundir import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, default=json_default, allow_nan=allow_nan)


def read_json(path):
    with open(path) as f:
        return json.load(f)
