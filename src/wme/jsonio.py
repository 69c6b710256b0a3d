"""JSON helpers shared by every layer: a numpy-aware ``default`` and an atomic writer."""

from __future__ import annotations

import json
import os
import uuid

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
    """Write ``obj`` as indented JSON to ``path`` via a temporary file and ``os.replace``,
    so the file either exists completely or not at all."""
    path = os.fspath(path)
    tmp = f"{path}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"  # unique: two writers of one file never share it
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, default=json_default, allow_nan=allow_nan)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def read_json(path):
    with open(path) as f:
        return json.load(f)
