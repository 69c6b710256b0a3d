"""Reading offline datasets from disk: D4RL HDF5, our .npz, local Minari datasets.

``load(path_or_name)`` dispatches on what it is given:

1. an existing file: ``.hdf5`` / ``.h5`` -> D4RL layout; ``.npz`` -> our format;
   any other extension -> ValueError;
2. an existing directory that is a local Minari dataset (holds ``data/metadata.json``
   and its data file, e.g. ``data/main_data.hdf5``), or the ``data`` folder itself;
3. a Minari dataset id found under the local Minari root
   (``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``); nothing is downloaded;
4. :func:`_resolve_name`: a dataset name in the cache (``$WME_DATA_DIR/<name>.hdf5``, default ``~/.cache/wme``);
5. otherwise FileNotFoundError saying where it looked and which formats are supported.

D4RL files without ``next_observations`` are converted with the rule of D4RL's
``qlearning_dataset`` (see :func:`derive_next_observations`).
"""

from __future__ import annotations

import json
import os
import warnings
from typing import Union
from pathlib import Path

import numpy as np

from wme.data.dataset import Dataset, DataWarning
from wme.data.validation import ARRAY_FIELDS, check_required_keys, nonfinite_row_mask

D4RL_REQUIRED = ("observations", "actions", "rewards", "terminals")
HDF5_EXTENSIONS = (".hdf5", ".h5")
NPZ_EXTENSIONS = (".npz",)

SUPPORTED_FORMATS = (
    "D4RL-layout HDF5 file (.hdf5 / .h5: observations, actions, rewards, terminals, "
    "optional timeouts and next_observations); "
    "wme .npz file (Dataset.save_npz); "
    "local Minari dataset directory (containing data/metadata.json) or a Minari dataset id "
    "present under $MINARI_DATASETS_PATH or ~/.minari/datasets; "
    "a name <name> with $WME_DATA_DIR/<name>.hdf5"
)


# --------------------------------------------------------------------- public entry
def load(path_or_name: Union[str, os.PathLike, Dataset], *, drop_invalid: bool = False) -> Dataset:
    """Load an offline dataset as a :class:`Dataset`.

    Args:
      path_or_name: a file path, a Minari dataset directory, a local Minari dataset id,
        or a name resolved by :func:`_resolve_name`.
      drop_invalid: drop rows whose observations / actions / rewards / next
        observations hold NaN or inf (a DataWarning says how many) instead of raising.

    Raises:
      FileNotFoundError: nothing matched (the message lists what was looked for).
      ValueError: unsupported extension, missing keys, or invalid arrays (the message
        names the array and the problem).
    """
    if isinstance(path_or_name, Dataset):
        return path_or_name
    path = locate(path_or_name)
    if path.is_file():
        return _load_file(path, drop_invalid=drop_invalid)
    data_dir = _minari_data_dir(path)
    if data_dir is None:
        raise ValueError(
            f"{path} is a directory but not a Minari dataset (no data/metadata.json inside). "
            f"Supported: {SUPPORTED_FORMATS}"
        )
    return _load_minari(data_dir, drop_invalid=drop_invalid)


def locate(path_or_name) -> Path:
    """The file or directory :func:`load` reads for ``path_or_name``, found without reading it:
    an existing path, a local Minari dataset id, or a name in the cache (:func:`_resolve_name`).
    FileNotFoundError lists what was looked for (so a grid can check its inputs before it starts)."""
    raw = os.fspath(path_or_name)
    path = Path(raw).expanduser()
    if path.exists():
        return path
    looked: list[str] = [f"a file or directory at {path.resolve()}"]
    if not path.is_absolute():
        candidate = _minari_root() / raw
        looked.append(f"a Minari dataset at {candidate}")
        if candidate.is_dir() and _minari_data_dir(candidate) is not None:
            return candidate
    if path.suffix.lower() in HDF5_EXTENSIONS + NPZ_EXTENSIONS or len(path.parts) > 1 and not _looks_like_minari_id(raw):
        raise FileNotFoundError(f"no dataset file {path.resolve()}{_suggest_file(path)}")
    return _resolve_name(raw, looked_for=looked)


def _looks_like_minari_id(raw: str) -> bool:
    """'mujoco/hopper/medium-v0', 'wme/hopper-medium-v0': a relative name ending in -v<N>."""
    import re

    return not os.path.isabs(raw) and re.search(r"-v\d+$", raw) is not None


def _suggest_file(path: Path) -> str:
    from wme.suggest import did_you_mean

    parent = path.parent if path.parent.is_dir() else None
    if parent is None:
        return f" (the folder {path.parent} does not exist either)"
    return did_you_mean(path.name, [p.name for p in parent.iterdir()])


def local_minari_ids() -> list[str]:
    """The Minari dataset ids present under the local Minari root (``$MINARI_DATASETS_PATH``)."""
    root = _minari_root()
    if not root.is_dir():
        return []
    return sorted(str(p.parent.relative_to(root)) for p in root.glob("**/data/metadata.json")
                  if p.parent.parent != root)


def fetch_minari(dataset_id: str) -> Path:
    """The local directory of Minari dataset ``dataset_id``, downloaded (``minari.download_dataset``, into
    ``$MINARI_DATASETS_PATH``) if it is not there; needs network. A path or a cached name is returned as
    :func:`locate` finds it, with no download."""
    try:
        return locate(dataset_id)
    except FileNotFoundError:
        if not _looks_like_minari_id(str(dataset_id)):
            raise
    import minari

    minari.download_dataset(str(dataset_id))
    return locate(dataset_id)


def _resolve_name(name: str, looked_for: list[str] | None = None) -> Path:
    """Map a dataset name to a built file in the cache (:mod:`wme.data.cache`).

    ``name`` resolves to ``data_dir()/<name>.hdf5`` (``$WME_DATA_DIR`` or
    ``~/.cache/wme``). A D4RL-protocol name (``hopper-medium``...) that is not built yet
    raises FileNotFoundError giving the exact ``wme data build`` command.
    """
    from wme.data import cache

    looked = list(looked_for or [])
    candidate = cache.dataset_path(name)
    if candidate.is_file():
        return candidate
    looked.append(f"{candidate} (the dataset cache: $WME_DATA_DIR or ~/.cache/wme)")
    hint = ""
    try:
        from wme.data.names import build_command, parse_name

        parse_name(name)
        hint = f" The dataset {name!r} is not built yet: build it with `{build_command(name)}`."
    except ValueError:
        pass
    if not hint:
        try:
            names = [p.name[: -len(".hdf5")] for p in cache.data_dir().glob("*.hdf5")]
        except OSError:
            names = []
        from wme.data.names import KINDS, TASKS
        from wme.suggest import did_you_mean

        hint = did_you_mean(name, names + local_minari_ids() + [f"{t}-{k}" for t in TASKS for k in KINDS])
        if hint:
            hint = " " + hint.strip(" ()")[0].upper() + hint.strip(" ()")[1:]
        if _looks_like_minari_id(name):
            hint += (f" A Minari id is read from {_minari_root()} ($MINARI_DATASETS_PATH); nothing is downloaded "
                     "unless --download is given (download=True).")
    raise FileNotFoundError(
        f"no dataset found for {name!r}; looked for: " + "; ".join(looked) + "."
        + hint + f" Supported formats: {SUPPORTED_FORMATS}"
    )


# --------------------------------------------------------------------------- files
def _load_file(path: Path, *, drop_invalid: bool) -> Dataset:
    suffix = path.suffix.lower()
    if suffix in HDF5_EXTENSIONS:
        fields, metadata = _read_hdf5(path)
        fmt = "d4rl-hdf5"
    elif suffix in NPZ_EXTENSIONS:
        fields, metadata = _read_npz(path)
        fmt = "wme-npz"
    else:
        raise ValueError(
            f"unsupported file extension {path.suffix!r} for {path}; supported: "
            f"{', '.join(HDF5_EXTENSIONS + NPZ_EXTENSIONS)} files or a Minari dataset directory"
        )
    rows = int(np.asarray(fields["observations"]).shape[0]) if "observations" in fields else None
    derived = "next_observations" not in fields
    t_rows = int(np.asarray(fields["timeouts"]).reshape(-1)[:-1].astype(bool).sum()) if "timeouts" in fields else 0
    fields = _complete_fields(fields, source=str(path))
    metadata = {**metadata, "source": str(path), "format": fmt}
    if derived and rows is not None:
        kept = int(np.asarray(fields["observations"]).shape[0])
        metadata["next_observations_derived"] = {"rows_in_file": rows, "transitions": kept,
                                                 "dropped_rows": rows - kept, "dropped_timeout_rows": t_rows}
        import logging

        logging.getLogger(__name__).info(
            "%s has no next_observations: %d rows -> %d transitions (D4RL's rule: the last row and time-out rows "
            "are dropped)", path, rows, kept)
    return _build(fields, metadata, drop_invalid=drop_invalid)


def _read_hdf5(path: Path) -> tuple[dict, dict]:
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"could not read {path} as HDF5 ({exc}); is the file complete?") from exc
    with f:
        keys = list(f.keys())
        check_required_keys(keys, D4RL_REQUIRED, str(path))
        fields = {}
        for name in ARRAY_FIELDS:
            if name in f:
                node = f[name]
                if not isinstance(node, h5py.Dataset):
                    raise ValueError(f"{path}: {name!r} is an HDF5 group, expected an array dataset")
                fields[name] = node[()]
        metadata = {}
        for k, v in f.attrs.items():
            if isinstance(v, bytes):
                v = v.decode("utf-8", errors="replace")
            if isinstance(v, str):
                try:
                    v = json.loads(v)
                except json.JSONDecodeError:
                    pass
            elif isinstance(v, np.ndarray):
                v = v.tolist()
            elif isinstance(v, np.generic):
                v = v.item()
            metadata[str(k)] = v
    return fields, metadata


def _read_npz(path: Path) -> tuple[dict, dict]:
    try:
        npz = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ValueError(f"could not read {path} as .npz ({exc})") from exc
    with npz:
        keys = list(npz.files)
        check_required_keys(keys, D4RL_REQUIRED, str(path))
        fields = {name: npz[name] for name in ARRAY_FIELDS if name in keys}
        metadata = {}
        if "metadata" in keys:
            try:
                metadata = json.loads(str(npz["metadata"]))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}: the 'metadata' entry is not valid JSON ({exc})") from exc
            if not isinstance(metadata, dict):
                raise ValueError(f"{path}: the 'metadata' entry must encode a JSON object")
    return fields, metadata


def _complete_fields(fields: dict, source: str) -> dict:
    """Fill in optional timeouts (zeros, with a warning) and next_observations (D4RL rule)."""
    fields = dict(fields)
    if "timeouts" not in fields:
        n = np.asarray(fields["rewards"]).shape[0]
        warnings.warn(
            f"{source} has no 'timeouts' array; assuming no time-limit truncations (all False)",
            DataWarning,
            stacklevel=4,
        )
        fields["timeouts"] = np.zeros(n, dtype=bool)
    if "next_observations" not in fields:
        fields = derive_next_observations(fields)
    return fields


def derive_next_observations(fields: dict) -> dict:
    """D4RL ``qlearning_dataset`` conversion of a trajectory layout to transitions.

    Input: observations (N, S), actions, rewards, terminals, timeouts, rows in time
    order with episodes back to back. For i < N-1: next_observations[i] =
    observations[i+1]. Rows kept / dropped exactly as ``d4rl.qlearning_dataset``
    (terminate_on_end=False) does:

    * a row with timeouts[i] = True is DROPPED (its successor is the next episode's
      first observation, not s'_i), also when terminals[i] is True as well;
    * a row with terminals[i] = True (and no timeout) is KEPT: its next observation
      is then the next episode's first row, which is harmless because the terminal
      flag stops bootstrapping;
    * the last row of the file (no successor) is DROPPED whatever its flags.

    Addition to D4RL (which returns no timeouts): the kept row just before a dropped
    timeout row gets timeouts = True, so the truncated episode's end stays explicit.
    """
    obs = np.asarray(fields["observations"])
    actions = np.asarray(fields["actions"])
    rewards = np.asarray(fields["rewards"])
    if rewards.ndim == 2 and rewards.shape[1] == 1:
        rewards = rewards[:, 0]
    terminals = np.asarray(fields["terminals"]).reshape(-1).astype(bool)
    timeouts = np.asarray(fields["timeouts"]).reshape(-1).astype(bool)
    n = obs.shape[0]
    for name, arr in (("actions", actions), ("rewards", rewards), ("terminals", terminals), ("timeouts", timeouts)):
        if arr.shape[0] != n:
            raise ValueError(f"mismatched lengths: observations has {n} rows but {name} has {arr.shape[0]} rows")
    if n < 2:
        raise ValueError(
            f"cannot derive next_observations from {n} row(s): need at least 2 consecutive observations"
        )
    keep = ~timeouts
    keep[-1] = False
    # The kept row right before a dropped timeout row ends a truncated episode.
    before_timeout = np.zeros(n, dtype=bool)
    before_timeout[:-1] = timeouts[1:]
    new_timeouts = before_timeout & keep & ~terminals
    kept = keep[:-1]  # the last row is never kept, so rows 0..N-2 decide
    return {
        "observations": obs[:-1][kept],
        "next_observations": obs[1:][kept],
        "actions": actions[:-1][kept],
        "rewards": rewards[:-1][kept],
        "terminals": terminals[:-1][kept],
        "timeouts": new_timeouts[:-1][kept],
    }


def _build(fields: dict, metadata: dict, *, drop_invalid: bool) -> Dataset:
    """Dataset from raw arrays; with drop_invalid, first drop rows holding NaN / inf."""
    if drop_invalid:
        bad = _invalid_rows_or_none(fields)
        if bad is not None and bad.any():
            warnings.warn(
                f"drop_invalid=True: dropped {int(bad.sum())} of {bad.size} rows with NaN or inf values "
                f"(first at row {int(np.flatnonzero(bad)[0])})",
                DataWarning,
                stacklevel=3,
            )
            fields = {k: np.asarray(v)[~bad] for k, v in fields.items()}
            metadata = {**metadata, "dropped_invalid_rows": int(bad.sum())}
    return Dataset(**{k: fields.get(k) for k in ARRAY_FIELDS}, metadata=metadata)


def _invalid_rows_or_none(fields: dict) -> np.ndarray | None:
    """Bool (N,) rows with non-finite floats, or None when the arrays are too broken
    (non-numeric, mismatched lengths) to drop rows: then validation reports them."""
    try:
        lengths = {np.asarray(fields[k]).shape[0] for k in ARRAY_FIELDS if k in fields}
        if len(lengths) != 1:
            return None
        return nonfinite_row_mask(fields)
    except (TypeError, ValueError, IndexError):
        return None


# -------------------------------------------------------------------------- Minari
def _minari_root() -> Path:
    """Local Minari root, as minari computes it (without creating it)."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    if root:
        return Path(root).expanduser()
    return Path("~/.minari/datasets").expanduser()


def _minari_data_dir(path: Path) -> Path | None:
    """``path/data`` if path is a Minari dataset directory, ``path`` if it is its data folder."""
    if (path / "data" / "metadata.json").is_file():
        return path / "data"
    if path.name == "data" and (path / "metadata.json").is_file():
        return path
    return None


def _load_minari(data_dir: Path, *, drop_invalid: bool) -> Dataset:
    """Read a local Minari dataset with minari's own reader (never downloads)."""
    import gymnasium as gym
    import minari

    try:
        mds = minari.MinariDataset(str(data_dir))
    except ImportError as exc:
        raise ValueError(
            f"cannot read the Minari dataset at {data_dir}: its storage format needs a package "
            f"that is not installed ({exc})"
        ) from exc
    for label, space in (("observation", mds.observation_space), ("action", mds.action_space)):
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(
                f"Minari dataset {mds.id} has a {type(space).__name__} {label} space ({space}); "
                "only flat Box observation and action spaces are supported"
            )
        if len(space.shape) != 1:
            raise ValueError(
                f"Minari dataset {mds.id} has a {label} space of shape {space.shape}; "
                "only flat (1-D) Box spaces are supported"
            )
    parts = {k: [] for k in ARRAY_FIELDS}
    episodes = 0
    for ep in mds.iterate_episodes():
        o = np.asarray(ep.observations)
        t = len(ep.rewards)
        if o.shape[0] != t + 1:
            raise ValueError(
                f"Minari dataset {mds.id} episode {ep.id} has {o.shape[0]} observations for {t} steps "
                "(expected steps + 1)"
            )
        parts["observations"].append(o[:-1])
        parts["next_observations"].append(o[1:])
        parts["actions"].append(np.asarray(ep.actions).reshape(t, -1))
        parts["rewards"].append(np.asarray(ep.rewards).reshape(t))
        parts["terminals"].append(np.asarray(ep.terminations).reshape(t))
        parts["timeouts"].append(np.asarray(ep.truncations).reshape(t))
        episodes += 1
    if episodes == 0:
        raise ValueError(f"Minari dataset {mds.id} at {data_dir} has no episodes (empty dataset)")
    fields = {k: np.concatenate(v) for k, v in parts.items()}
    metadata = {
        "source": str(data_dir.parent),
        "format": "minari",
        "minari_id": mds.id,
        "minari_episodes": episodes,
    }
    if mds.env_spec is not None:
        metadata["env_id"] = mds.env_spec.id
    stored = getattr(mds.storage, "metadata", {}) or {}
    for key in ("ref_min_score", "ref_max_score"):
        if stored.get(key) is not None:
            metadata[key] = float(stored[key])
    return _build(fields, metadata, drop_invalid=drop_invalid)
