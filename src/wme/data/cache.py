"""Where built datasets and behaviour-training runs live.

``data_dir()`` is ``$WME_DATA_DIR`` when set, else ``$XDG_CACHE_HOME/wme`` (default
``~/.cache/wme``). A dataset named ``hopper-medium`` is the file
``data_dir()/hopper-medium.hdf5`` with its card ``hopper-medium.card.json``; the SAC
behaviour run it came from (when trained here) is ``data_dir()/behaviour/<task>-<preset>-seed<S>-<steps>``.
"""

from __future__ import annotations

import os
from pathlib import Path


def data_dir() -> Path:
    env = os.environ.get("WME_DATA_DIR")
    if env:
        return Path(env).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(cache) / "wme"


def dataset_path(name: str) -> Path:
    return data_dir() / f"{name}.hdf5"


def card_path(name: str) -> Path:
    return data_dir() / f"{name}.card.json"


def behaviour_dir(task: str, seed: int, total_steps: int, tag: str = "d4rl") -> Path:
    """Run directory of a behaviour run: ``behaviour/<task>-<tag>-seed<S>-<steps>``."""
    return data_dir() / "behaviour" / f"{task}-{tag}-seed{int(seed)}-{int(total_steps)}"
