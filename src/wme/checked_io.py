"""Reading saved files with one clear error per problem: the file, and what is wrong with it.

Every loader of a saved model, policy or SAC state goes through :func:`restore_msgpack`,
and JSON records through :func:`read_json_file`, so a truncated, garbled or mismatched
file is refused with a message naming the file instead of a traceback from deep inside
a serialisation library.
"""

from __future__ import annotations

import json
import os

import flax.serialization
import jax
import numpy as np


class CorruptFileError(ValueError):
    """A saved file is missing, truncated, garbled or written for another architecture."""


def checked_file_name(name, source) -> str:
    """``name`` (read from the file ``source``) if it is a plain file name that stays in its directory: a non-empty
    string without path separators, not ``.`` or ``..``, no NUL; else CorruptFileError naming ``source``."""
    if (not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name
            or (os.sep in name) or (os.altsep and os.altsep in name) or "\0" in name):
        raise CorruptFileError(f"{source}: the name {name!r} is not a plain file name (no path separators, "
                               "not '.' or '..'); the file is garbled or was not written by wme")
    return name


def read_checkpoint_index(run_dir) -> list[dict]:
    """The entries of a behaviour run's ``checkpoints.json`` (a list of dicts), each ``name`` checked by
    :func:`checked_file_name` before it goes into a path; CorruptFileError naming the file otherwise."""
    path = os.path.join(os.fspath(run_dir), "checkpoints.json")
    index = read_json_file(path, "a behaviour run's checkpoint index")
    if not isinstance(index, list) or not all(isinstance(c, dict) for c in index):
        raise CorruptFileError(f"{path}: not a list of checkpoint entries (garbled)")
    for c in index:
        checked_file_name(c.get("name"), path)
    return index


def read_json_file(path, what: str) -> dict:
    """The JSON object in ``path``; CorruptFileError if it is missing or not valid JSON."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CorruptFileError(f"{path}: missing ({what})")
    try:
        with open(path) as f:
            return json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise CorruptFileError(f"{path}: not valid JSON ({what}; {e}); it is truncated or garbled") from None


def read_bytes(path, what: str) -> tuple[str, bytes]:
    """(path as str, the file's bytes); CorruptFileError if it is missing."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CorruptFileError(f"{path}: missing ({what})")
    with open(path, "rb") as f:
        return path, f.read()


def restore_msgpack(path, template, what: str):
    """The pytree in msgpack file ``path``, checked leaf by leaf against ``template``'s structure
    and shapes (flax's ``from_bytes`` alone accepts arrays of any shape)."""
    path, blob = read_bytes(path, what)
    try:
        state = flax.serialization.from_bytes(template, blob)
    except Exception as e:  # noqa: BLE001 - msgpack / flax raise many types for bad bytes
        raise CorruptFileError(f"{path}: cannot be read as {what} ({type(e).__name__}: {e}); "
                               "the file is truncated, garbled or of another kind") from None
    want = jax.tree_util.tree_flatten_with_path(template)[0]
    got = jax.tree_util.tree_flatten_with_path(state)[0]
    if len(want) != len(got):
        raise CorruptFileError(f"{path}: holds {len(got)} arrays, {what} has {len(want)} (another architecture)")
    for (kp, a), (_, b) in zip(want, got):
        if np.shape(a) != np.shape(b):
            name = jax.tree_util.keystr(kp)
            raise CorruptFileError(f"{path}: {name} has shape {np.shape(b)}, {what} needs {np.shape(a)} "
                                   "(a checkpoint of another architecture or task)")
    return state
