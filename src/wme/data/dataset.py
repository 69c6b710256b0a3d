"""The offline transition dataset D = {(s_n, a_n, r_n, s'_n)} of docs/method.md [M1]-[M3].

``Dataset`` is an immutable (frozen) container of aligned numpy arrays with N rows,
named as in D4RL. Episodes are not stored explicitly: they are recovered from the
rows (see :attr:`Dataset.episode_ends`), so a dataset made of several files, a
subset of rows, or a D4RL file with dropped timeout rows still splits into the
right episodes. The rows at episode starts estimate the initial distribution rho.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import warnings
from collections.abc import Sequence
from dataclasses import field

import numpy as np

from wme.data.validation import ARRAY_FIELDS, validate_fields
from wme.jsonio import json_default as _json_default


class DataWarning(UserWarning):
    """Something about a dataset was repaired or approximated (missing timeouts, dropped rows...)."""


def metadata_to_json(value) -> str:
    """JSON-encode a metadata value (numpy values become lists / Python scalars)."""
    return json.dumps(value, default=_json_default)


# Tolerances for "next_observations[i] equals observations[i+1]" (same episode).
_CONT_RTOL = 1e-5
_CONT_ATOL = 1e-6


@dataclasses.dataclass(frozen=True, eq=False, repr=False)
class Dataset:
    """Offline transitions, row n = (s_n, a_n, r_n, s'_n, terminal_n, timeout_n).

    Construction validates every array (``ValueError`` naming the problem) and
    coerces float arrays to float32 and flags to bool (0/1 ints or floats accepted;
    (N, 1) rewards / flags are squeezed).
    """

    observations: np.ndarray  # (N, S) float32: s_n
    actions: np.ndarray  # (N, A) float32: a_n
    rewards: np.ndarray  # (N,) float32: r_n
    next_observations: np.ndarray  # (N, S) float32: s'_n
    terminals: np.ndarray  # (N,) bool: the environment terminated at s'_n (no bootstrapping)
    timeouts: np.ndarray  # (N,) bool: the episode was truncated after this row (time limit)
    metadata: dict = field(default_factory=dict)  # free-form: task name, source path, ...

    def __post_init__(self):
        arrays = validate_fields({name: getattr(self, name) for name in ARRAY_FIELDS})
        for name, value in arrays.items():
            object.__setattr__(self, name, value)
        object.__setattr__(self, "metadata", dict(self.metadata or {}))

    # ------------------------------------------------------------------ sizes
    @property
    def size(self) -> int:
        """N, the number of transitions."""
        return int(self.observations.shape[0])

    def __len__(self) -> int:
        return self.size

    @property
    def obs_dim(self) -> int:
        """S."""
        return int(self.observations.shape[1])

    @property
    def act_dim(self) -> int:
        """A."""
        return int(self.actions.shape[1])

    def __repr__(self) -> str:
        return (
            f"Dataset(size={self.size}, obs_dim={self.obs_dim}, act_dim={self.act_dim}, "
            f"episodes={self.num_episodes}, metadata keys={sorted(self.metadata)})"
        )

    # --------------------------------------------------------------- episodes
    @functools.cached_property
    def episode_ends(self) -> np.ndarray:
        """Bool (N,): row n is the last transition of its episode.

        True where terminals | timeouts, where next_observations[n] differs from
        observations[n+1] (np.isclose, rtol 1e-5, atol 1e-6: the data jumps to
        another episode), and at the last row.
        """
        ends = self.terminals | self.timeouts
        if self.size > 1:
            same = np.isclose(
                self.next_observations[:-1], self.observations[1:], rtol=_CONT_RTOL, atol=_CONT_ATOL
            ).all(axis=1)
            ends = ends.copy()
            ends[:-1] |= ~same
        else:
            ends = ends.copy()
        ends[-1] = True
        ends.setflags(write=False)
        return ends

    @functools.cached_property
    def episode_starts(self) -> np.ndarray:
        """Bool (N,): row n is the first transition of its episode (row 0, and rows after an end)."""
        starts = np.empty(self.size, dtype=bool)
        starts[0] = True
        starts[1:] = self.episode_ends[:-1]
        starts.setflags(write=False)
        return starts

    @functools.cached_property
    def episode_ids(self) -> np.ndarray:
        """Int64 (N,): episode index of each row, 0..M-1 in row order."""
        ids = np.cumsum(self.episode_starts, dtype=np.int64) - 1
        ids.setflags(write=False)
        return ids

    @property
    def num_episodes(self) -> int:
        """M, the number of episodes."""
        return int(self.episode_starts.sum())

    @property
    def initial_observations(self) -> np.ndarray:
        """(M, S) float32: observations at episode starts; our sample of rho (method.md [M1])."""
        return self.observations[self.episode_starts]

    def episode_lengths(self) -> np.ndarray:
        """Int64 (M,): number of transitions of each episode."""
        return np.bincount(self.episode_ids, minlength=self.num_episodes).astype(np.int64)

    def episode_returns(self, gamma: float = 1.0) -> np.ndarray:
        """Float32 (M,): sum_t gamma^t r_t over each episode (t = step within the episode).

        Accumulated in float64. gamma = 1 gives the undiscounted return.
        """
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        ids = self.episode_ids
        start_rows = np.flatnonzero(self.episode_starts)
        t = np.arange(self.size) - start_rows[ids]
        disc = np.power(np.float64(gamma), t) if gamma != 1.0 else np.ones(self.size)
        returns = np.bincount(ids, weights=disc * self.rewards.astype(np.float64), minlength=len(start_rows))
        return returns.astype(np.float32)

    # ------------------------------------------------------------- selection
    def subset(self, idx) -> "Dataset":
        """Rows ``idx`` (int indices, bool mask of shape (N,), or slice), metadata kept."""
        if isinstance(idx, slice):
            rows = idx
        else:
            rows = np.asarray(idx)
            if rows.dtype.kind == "b":
                if rows.shape != (self.size,):
                    raise ValueError(f"bool mask has shape {rows.shape}; expected ({self.size},)")
            elif rows.dtype.kind in "iu":
                rows = rows.reshape(-1)
                if rows.size and (rows.min() < -self.size or rows.max() >= self.size):
                    raise ValueError(f"row indices out of range for a dataset of {self.size} rows")
            else:
                raise ValueError(f"subset expects int indices, a bool mask or a slice, got dtype {rows.dtype}")
        return Dataset(
            **{name: getattr(self, name)[rows] for name in ARRAY_FIELDS},
            metadata=dict(self.metadata),
        )

    def select_episodes(self, ids) -> "Dataset":
        """The rows of the episodes ``ids`` (ints in [0, M)), kept in their original row order."""
        ids = np.unique(np.asarray(ids, dtype=np.int64).reshape(-1))
        if ids.size == 0:
            raise ValueError("select_episodes got no episode ids")
        if ids.min() < 0 or ids.max() >= self.num_episodes:
            raise ValueError(
                f"episode ids must be in [0, {self.num_episodes}); got min {ids.min()}, max {ids.max()}"
            )
        return self.subset(np.isin(self.episode_ids, ids))

    def split_by_episodes(self, holdout_fraction: float = 0.1, seed: int = 0) -> tuple["Dataset", "Dataset"]:
        """Random split into (train, holdout) made of whole episodes.

        Episodes are taken in a random order (numpy Generator seeded with ``seed``)
        into the holdout until it holds at least round(holdout_fraction * N) rows
        (at least one episode). Rows keep their original order in both parts, so no
        episode straddles the split. With fewer than 2 episodes it falls back to a
        random row split and warns. Raises ValueError if the holdout would be empty
        or the whole dataset.
        """
        if not 0.0 < holdout_fraction < 1.0:
            raise ValueError(f"holdout_fraction must be in (0, 1), got {holdout_fraction}")
        rng = np.random.default_rng(seed)
        target = int(round(holdout_fraction * self.size))
        m = self.num_episodes
        if m < 2:
            warnings.warn(
                f"dataset has {m} episode(s): split_by_episodes falls back to a random row split",
                DataWarning,
                stacklevel=2,
            )
            if target == 0 or target >= self.size:
                raise ValueError(
                    f"holdout of {holdout_fraction} x {self.size} rows = {target} rows would be "
                    f"{'empty' if target == 0 else 'the whole dataset'}"
                )
            mask = np.zeros(self.size, dtype=bool)
            mask[rng.choice(self.size, size=target, replace=False)] = True
            return self.subset(~mask), self.subset(mask)
        lengths = self.episode_lengths()
        order = rng.permutation(m)
        cum = np.cumsum(lengths[order])
        n_hold = int(np.searchsorted(cum, max(target, 1))) + 1  # smallest prefix with >= target rows
        if n_hold >= m:
            raise ValueError(
                f"a holdout of {holdout_fraction:.3g} of {self.size} rows would take all {m} episodes; "
                "use a smaller holdout_fraction or more data"
            )
        mask = np.isin(self.episode_ids, order[:n_hold])
        return self.subset(~mask), self.subset(mask)

    @classmethod
    def concatenate(cls, datasets: Sequence["Dataset"]) -> "Dataset":
        """Rows of ``datasets`` one after another.

        Metadata: the keys whose values agree in every part, plus
        ``concatenated_from``: the list of the parts' metadata. Episode boundaries
        between parts come from the next-observation discontinuity (no flag is added).
        """
        datasets = list(datasets)
        if not datasets:
            raise ValueError("Dataset.concatenate needs at least one dataset")
        for i, d in enumerate(datasets):
            if not isinstance(d, Dataset):
                raise ValueError(f"Dataset.concatenate: item {i} is a {type(d).__name__}, not a Dataset")
            if (d.obs_dim, d.act_dim) != (datasets[0].obs_dim, datasets[0].act_dim):
                raise ValueError(
                    f"Dataset.concatenate: dataset {i} has obs_dim {d.obs_dim}, act_dim {d.act_dim} but "
                    f"dataset 0 has obs_dim {datasets[0].obs_dim}, act_dim {datasets[0].act_dim}"
                )
        common = {}
        for k, v in datasets[0].metadata.items():
            enc = metadata_to_json(v)
            if all(k in d.metadata and metadata_to_json(d.metadata[k]) == enc for d in datasets[1:]):
                common[k] = v
        common["concatenated_from"] = [dict(d.metadata) for d in datasets]
        return cls(
            **{name: np.concatenate([getattr(d, name) for d in datasets]) for name in ARRAY_FIELDS},
            metadata=common,
        )

    # ----------------------------------------------------------------- views
    def inputs(self) -> np.ndarray:
        """(N, S + A) float32: concat(observations, actions), the model / ratio input x = (s, a)."""
        return np.concatenate([self.observations, self.actions], axis=1)

    def with_metadata(self, **kw) -> "Dataset":
        """A copy whose metadata is updated with ``kw`` (arrays shared)."""
        return dataclasses.replace(self, metadata={**self.metadata, **kw})

    def as_dict(self) -> dict[str, np.ndarray]:
        """The six arrays by D4RL name."""
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    # ------------------------------------------------------------------- I/O
    def save(self, path) -> None:
        """Write the D4RL HDF5 layout: top-level datasets ``observations, actions, rewards,
        next_observations, terminals, timeouts``; each metadata entry is a root attribute
        holding its JSON encoding. Read back with :func:`wme.data.load`."""
        import h5py

        path = os.fspath(path)
        with h5py.File(path, "w") as f:
            for name in ARRAY_FIELDS:
                f.create_dataset(name, data=getattr(self, name))
            for k, v in self.metadata.items():
                f.attrs[str(k)] = metadata_to_json(v)

    def save_npz(self, path) -> None:
        """Write an uncompressed .npz with the six arrays and ``metadata`` (a JSON string)."""
        path = os.fspath(path)
        if not path.endswith(".npz"):
            raise ValueError(f"save_npz path must end with .npz (numpy would append it), got {path}")
        np.savez(path, **self.as_dict(), metadata=np.array(metadata_to_json(self.metadata)))
