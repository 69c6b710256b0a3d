"""Validation and dtype coercion of offline transition arrays (docs/method.md [M1]-[M3], data D).

A transition dataset is six aligned arrays with N rows:

    observations       (N, S) float32
    actions            (N, A) float32
    rewards            (N,)   float32   ((N, 1) is squeezed)
    next_observations  (N, S) float32
    terminals          (N,)   bool      ((N, 1) is squeezed; 0/1 ints or floats accepted)
    timeouts           (N,)   bool      (same)

``validate_fields`` collects every problem it can find (rather than stopping at the
first) and raises one :class:`DatasetValidationError` (a ``ValueError``) whose
message names each problem precisely: which array, which shape / dtype / length,
how many non-finite values and the first row holding one. The ``problems``
attribute keeps the individual messages (``wme data info`` prints them as a list).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

FLOAT_FIELDS: tuple[str, ...] = ("observations", "actions", "rewards", "next_observations")
FLAG_FIELDS: tuple[str, ...] = ("terminals", "timeouts")
ARRAY_FIELDS: tuple[str, ...] = FLOAT_FIELDS + FLAG_FIELDS

# Expected number of dimensions of each array after squeezing.
_NDIM = {
    "observations": 2,
    "actions": 2,
    "rewards": 1,
    "next_observations": 2,
    "terminals": 1,
    "timeouts": 1,
}
_SHAPE_TEXT = {
    "observations": "(N, S)",
    "actions": "(N, A)",
    "rewards": "(N,)",
    "next_observations": "(N, S)",
    "terminals": "(N,)",
    "timeouts": "(N,)",
}

DROP_HINT = "clean the file or pass drop_invalid=True"


class DatasetValidationError(ValueError):
    """A dataset failed validation. ``problems``: one message per problem found."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        if len(self.problems) == 1:
            message = self.problems[0]
        else:
            message = f"dataset has {len(self.problems)} problems: " + "; ".join(self.problems)
        super().__init__(message)


def check_required_keys(found: Iterable[str], required: Iterable[str], source: str) -> None:
    """Raise ValueError if any of ``required`` is missing from ``found``.

    The message lists the missing keys and every key that was found, e.g.
    ``"/x/hopper.hdf5 is missing required key(s) ['rewards']; keys found: [...]"``.
    """
    found = list(found)
    missing = [k for k in required if k not in found]
    if missing:
        raise ValueError(
            f"{source} is missing required key(s) {missing}; keys found: {sorted(found)}. "
            f"A D4RL-style dataset needs {list(required)}."
        )


def _is_numeric(arr: np.ndarray, allow_bool: bool) -> bool:
    kinds = "iuf" + ("b" if allow_bool else "")
    return arr.dtype.kind in kinds


def _first_row(bad_rows: np.ndarray) -> int:
    return int(np.flatnonzero(bad_rows)[0])


def _nonfinite_problems(name: str, arr: np.ndarray) -> list[str]:
    """Messages for NaN and for +-inf entries of a float array of shape (N,) or (N, D)."""
    problems = []
    for label, bad in (("NaN", np.isnan(arr)), ("inf", np.isinf(arr))):
        count = int(bad.sum())
        if count == 0:
            continue
        bad_rows = bad if bad.ndim == 1 else bad.any(axis=1)
        first = _first_row(bad_rows)
        if bad.ndim == 1:
            problems.append(f"dataset has {count} {label} {name} (first at row {first}); {DROP_HINT}")
        else:
            problems.append(
                f"dataset has {count} {label} values in {name} ({int(bad_rows.sum())} rows, "
                f"first at row {first}); {DROP_HINT}"
            )
    return problems


def nonfinite_row_mask(fields: Mapping[str, np.ndarray]) -> np.ndarray:
    """Bool (N,): True for rows where any float field (obs, actions, rewards, next obs)
    holds a NaN or inf. Fields absent from ``fields`` are ignored."""
    mask = None
    for name in FLOAT_FIELDS:
        if name not in fields:
            continue
        arr = np.asarray(fields[name])
        bad = ~np.isfinite(arr)
        bad = bad.reshape(bad.shape[0], -1).any(axis=1) if bad.ndim > 1 else bad
        mask = bad if mask is None else (mask | bad)
    if mask is None:
        raise ValueError("nonfinite_row_mask needs at least one of " + ", ".join(FLOAT_FIELDS))
    return mask


def validate_fields(fields: Mapping[str, object]) -> dict[str, np.ndarray]:
    """Validate and coerce the six dataset arrays; return them as numpy arrays.

    Float fields become float32, flags become bool, (N, 1) rewards / flags are
    squeezed to (N,). Raises :class:`DatasetValidationError` listing every problem:
    missing field, non-numeric dtype, wrong ndim / shape, mismatched lengths,
    next_observations dim != observations dim, empty dataset, NaN / inf values,
    flags with values other than 0/1.
    """
    problems: list[str] = []
    arrays: dict[str, np.ndarray] = {}

    # 1. presence, dtype and ndim: per array.
    for name in ARRAY_FIELDS:
        if name not in fields or fields[name] is None:
            problems.append(f"dataset is missing the {name} array")
            continue
        try:
            arr = np.asarray(fields[name])
        except Exception as exc:  # ragged lists and the like
            problems.append(f"{name} could not be converted to an array ({exc})")
            continue
        is_flag = name in FLAG_FIELDS
        if not _is_numeric(arr, allow_bool=is_flag):
            wanted = "bool or 0/1 numbers" if is_flag else "numbers (float or int)"
            problems.append(f"{name} has non-numeric dtype {arr.dtype}; expected {wanted}")
            continue
        want = _NDIM[name]
        if want == 1 and arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        if arr.ndim != want:
            extra = " or (N, 1)" if want == 1 else ""
            problems.append(
                f"{name} has shape {arr.shape}; expected {_SHAPE_TEXT[name]}{extra}"
            )
            continue
        if want == 2 and arr.shape[1] == 0:
            problems.append(f"{name} has shape {arr.shape}: zero features per row")
            continue
        arrays[name] = arr

    # 2. lengths, against observations (or the first array that survived).
    if arrays:
        ref = "observations" if "observations" in arrays else next(iter(arrays))
        n = arrays[ref].shape[0]
        for name, arr in list(arrays.items()):
            if name != ref and arr.shape[0] != n:
                problems.append(
                    f"mismatched lengths: {ref} has {n} rows but {name} has {arr.shape[0]} rows"
                )
                del arrays[name]
        if n == 0:
            problems.append("dataset is empty (0 transitions)")
    if "observations" in arrays and "next_observations" in arrays:
        s, s2 = arrays["observations"].shape[1], arrays["next_observations"].shape[1]
        if s != s2:
            problems.append(
                f"next_observations has {s2} features per row but observations has {s}"
            )

    # 3. values.
    for name in FLOAT_FIELDS:
        if name in arrays:
            arr = arrays[name]
            if arr.dtype.kind == "f":
                problems.extend(_nonfinite_problems(name, arr))
            arrays[name] = arr.astype(np.float32, copy=False)
    for name in FLAG_FIELDS:
        if name in arrays:
            arr = arrays[name]
            if arr.dtype.kind != "b":
                bad = ~((arr == 0) | (arr == 1))
                if bad.any():
                    first = _first_row(bad)
                    problems.append(
                        f"{name} must be bool or 0/1, but has {int(bad.sum())} other values "
                        f"(first at row {first}: {arr[first]!r})"
                    )
                    continue
            arrays[name] = arr.astype(bool, copy=False)

    if problems:
        raise DatasetValidationError(problems)
    return arrays
