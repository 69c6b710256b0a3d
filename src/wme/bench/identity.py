"""The identity of a benchmark run, so that results of different runs are never mixed silently.

A cached ``wme bench d4rl`` cell is reused only when its run identity equals the request's: the resolved
configuration (:func:`wme.algorithms.optimization.run_directory.run_identity`), the sha256 of the dataset's
arrays (``dataset_sha256``) and the wme version that wrote it (:func:`cell_mismatch`). A report carries the
grid's identity (:func:`grid_identity`: version, preset, resolved configuration without alpha, and the
settings that differ from the paper preset's), and :func:`identity_differences` names what differs between
two of them, so that reports of different runs are refused by ``merge_reports``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

from wme.checked_io import read_json_file

NO_ALPHA = ("alpha",)


def flatten(d: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (lists kept as values)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _config_identity(config: dict) -> dict:
    from wme.algorithms.optimization.run_directory import run_identity

    return flatten(run_identity({"config": config}).get("config") or {})


def _json_like(x):
    import json

    from wme.jsonio import json_default

    return json.loads(json.dumps(x, default=json_default))


def grid_identity(preset: str, alpha: float, overrides: Optional[dict] = None) -> dict:
    """{"wme_version", "preset", "config" (flattened, without alpha), "differs_from_paper" ({field: {"ours",
    "paper"}}: where the resolved configuration is not the paper preset's)}."""
    from wme import __version__
    from wme.algorithms.optimization import optimization_preset

    ours = _json_like(_config_identity(optimization_preset(preset, alpha=float(alpha), **(overrides or {})).to_dict()))
    paper = _json_like(_config_identity(optimization_preset("paper", alpha=float(alpha)).to_dict()))
    for k in NO_ALPHA:
        ours.pop(k, None)
        paper.pop(k, None)
    differs = {k: {"ours": ours.get(k), "paper": paper.get(k)} for k in sorted(set(ours) | set(paper))
               if ours.get(k) != paper.get(k)}
    return {"wme_version": __version__, "preset": preset, "config": ours, "differs_from_paper": differs}


def identity_differences(a: Optional[dict], b: Optional[dict]) -> list[str]:
    """What differs between two :func:`grid_identity` dicts: ``wme_version 0.1.0 != 0.2.0``, ``config.x 1 != 2``."""
    if a is None or b is None:
        return ["run identity (a report written by an older wme has none: rebuild it with --report-only)"]
    out = [f"{k} {a.get(k)!r} != {b.get(k)!r}" for k in ("wme_version", "preset") if a.get(k) != b.get(k)]
    ca, cb = a.get("config") or {}, b.get("config") or {}
    out += [f"config.{k} {ca.get(k)!r} != {cb.get(k)!r}" for k in sorted(set(ca) | set(cb)) if ca.get(k) != cb.get(k)]
    return out


@functools.lru_cache(maxsize=64)
def _dataset_sha(path: str, mtime_ns: int, size: int) -> str:
    from wme.algorithms.optimization.run_directory import dataset_sha256
    from wme.data import load

    return dataset_sha256(load(path))


def current_dataset_sha256(dataset: str) -> Optional[str]:
    """sha256 of the arrays of the dataset ``dataset`` resolves to now (cached per file and mtime); None if it
    cannot be read."""
    from wme.data.loaders import locate

    try:
        p = Path(locate(dataset))
        st = p.stat()
        return _dataset_sha(str(p), st.st_mtime_ns, st.st_size)
    except (ValueError, FileNotFoundError, KeyError, OSError):
        return None


def cell_mismatch(out, cfg, dataset_sha256: Optional[str] = None) -> Optional[str]:
    """Why the cell directory ``out`` cannot be reused for the configuration ``cfg`` (an OptimizationConfig) and
    the dataset whose arrays have ``dataset_sha256`` (None: not checked): "not finished", or the fields of its
    run identity that differ; None when it can. A finished cell whose ``policy/`` is missing (a kill while it
    was replaced) is not finished: its resume publishes it again."""
    from wme import __version__
    from wme.rundir import recover_dir

    out = Path(out)
    summary_path, cfg_path = out / "summary.json", out / "config.json"
    if not (summary_path.is_file() and cfg_path.is_file()):
        return "not finished"
    recover_dir(out / "policy")
    if not (out / "policy" / "policy.msgpack").is_file():
        return "not finished (policy/ missing)"
    header = read_json_file(cfg_path, "a cell's configuration")
    old, new = _config_identity(header.get("config") or {}), _json_like(_config_identity(cfg.to_dict()))
    diff = [f"config.{k} {old.get(k)!r} != {new.get(k)!r}" for k in sorted(set(old) | set(new))
            if old.get(k) != new.get(k)]
    if dataset_sha256 is not None and header.get("dataset_sha256") != dataset_sha256:
        diff.append(f"dataset_sha256 {str(header.get('dataset_sha256'))[:12]} != {dataset_sha256[:12]} "
                    "(the dataset was rebuilt since the cell ran)")
    summary = read_json_file(summary_path, "a cell's summary")
    if summary.get("wme_version") not in (None, __version__):
        diff.append(f"wme_version {summary.get('wme_version')!r} != {__version__!r}")
    if diff:
        return f"{out} was run with another identity: " + "; ".join(diff)
    return None


__all__ = ["cell_mismatch", "current_dataset_sha256", "flatten", "grid_identity", "identity_differences"]
