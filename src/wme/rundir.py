"""Crash-safe run directories: atomic publication, manifests, validated reads, JSON-lines logs.

Every long run in wme (``wme train``, ``wme bench d4rl|ope|pendulum``, ``wme data behaviour``)
writes its checkpoints and stage records with these primitives:

* :func:`publish_dir` writes a directory under a temporary sibling name (``.tmp-NAME-PID``)
  and renames it into place once complete, so a kill at any moment leaves the old directory
  or the new one, never a mixture. :func:`publish_stage` does the same and adds
  ``manifest.json`` (every file's size and sha256 plus the caller's fields);
  :func:`validate_stage` checks a directory against its manifest and raises
  :class:`CorruptRunError` naming the first bad file and how to recover.
* Single files are written by ``wme.jsonio.write_json_atomic`` (temporary file + ``os.replace``)
  and read by ``wme.checked_io.read_json_file``, which names a truncated or garbled file.
* :class:`JsonlLog` is an append-only ``metrics.jsonl``: a partial last line left by a kill is
  cut off (with a warning) before anything is appended, and ``drop`` removes the rows of a
  stage that is being redone, so a resumed run's log equals an uninterrupted run's. With
  ``sinks`` (``wme.loggers.open_sinks``: TensorBoard, W&B) every appended row is also forwarded,
  parsed back from the line just written, so the sinks see the file's names and values.

:func:`fault_point` is a test hook: with ``WME_FAULT=NAME:K`` in the environment the process
kills itself with SIGKILL the K-th time it reaches the point ``NAME`` (the kill-and-resume
tests use it to stop a run at a chosen place: during a model fit, an E-step, an M-step
chunk, between writing a checkpoint and publishing it). Without the variable it does nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import warnings
from pathlib import Path
from typing import Callable, Optional

from wme.checked_io import CorruptFileError

MANIFEST = "manifest.json"


class CorruptRunError(CorruptFileError):
    """A run directory's checkpoint, stage record or log is incomplete or inconsistent."""


# ---------------------------------------------------------------------------------- fault hook
_fault_counts: dict = {}


def fault_point(name: str) -> None:
    """SIGKILL this process the K-th time ``name`` is reached if ``WME_FAULT=name:K`` (tests only)."""
    spec = os.environ.get("WME_FAULT")
    if not spec:
        return
    target, _, k = spec.partition(":")
    if target != name:
        return
    _fault_counts[name] = _fault_counts.get(name, 0) + 1
    if _fault_counts[name] >= int(k or 1):
        os.kill(os.getpid(), signal.SIGKILL)


# ---------------------------------------------------------------------------------- hashing
def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files_under(root: Path) -> list[str]:
    out = []
    for dirpath, _, names in os.walk(root):
        for n in names:
            rel = os.path.relpath(os.path.join(dirpath, n), root)
            if rel != MANIFEST:
                out.append(rel.replace(os.sep, "/"))
    return sorted(out)


# ---------------------------------------------------------------------------------- publication
def publish_dir(final, write: Callable[[Path], None]) -> Path:
    """Create ``final`` atomically: ``write(tmp_dir)`` fills a temporary sibling, then rename.

    An existing ``final`` (left by a run that crashed after publishing it but before the
    record that makes it redundant) is replaced. ``fault_point("publish")`` sits between the
    write and the rename.
    """
    final = Path(final)
    tmp = final.parent / f".tmp-{final.name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    write(tmp)
    fault_point("publish")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def write_manifest(directory, **fields) -> dict:
    """Write ``directory/manifest.json``: ``fields`` plus {"files": {relpath: {bytes, sha256}}} of
    every file below ``directory``. Returns the manifest."""
    directory = Path(directory)
    files = {rel: {"bytes": (directory / rel).stat().st_size, "sha256": sha256_file(directory / rel)}
             for rel in _files_under(directory)}
    man = {**fields, "files": files}
    with open(directory / MANIFEST, "w") as f:
        json.dump(man, f, indent=1)
    return man


def publish_stage(final, write: Callable[[Path], None], **fields) -> Path:
    """:func:`publish_dir` with a manifest (:func:`write_manifest`) written last inside it."""

    def fill(tmp: Path):
        write(tmp)
        write_manifest(tmp, **fields)

    return publish_dir(final, fill)


def validate_stage(directory, recover: str = "", **expect) -> dict:
    """The manifest of a published directory after checking every file it lists (present, same
    size, same sha256) and that ``manifest[k] == v`` for each ``expect`` item; else
    :class:`CorruptRunError` naming the file, what is wrong and ``recover`` (how to recover)."""
    directory = Path(directory)
    tail = f". {recover}" if recover else ""
    man_path = directory / MANIFEST
    try:
        with open(man_path) as f:
            man = json.load(f)
        files = dict(man["files"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise CorruptRunError(f"{man_path}: missing or unreadable manifest ({e}){tail}") from None
    for k, v in expect.items():
        if man.get(k) != v:
            raise CorruptRunError(f"{man_path}: {k} is {man.get(k)!r}, expected {v!r} (from another run?){tail}")
    for rel, rec in files.items():
        fp = directory / rel
        if not fp.is_file():
            raise CorruptRunError(f"{fp}: missing{tail}")
        size = fp.stat().st_size
        if size != rec["bytes"]:
            raise CorruptRunError(f"{fp}: {size} bytes, the manifest says {rec['bytes']} (truncated or replaced){tail}")
        if sha256_file(fp) != rec["sha256"]:
            raise CorruptRunError(f"{fp}: content does not match the manifest's sha256 (garbled or replaced){tail}")
    return man


def step_dirs(root, prefix: str = "step_") -> list[tuple[int, Path]]:
    """(number, path) of the directories ``root/PREFIX<digits>``, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    out = []
    for p in root.iterdir():
        if p.is_dir() and p.name.startswith(prefix) and p.name[len(prefix):].isdigit():
            out.append((int(p.name[len(prefix):]), p))
    return sorted(out)


def remove_temporaries(root) -> None:
    """Delete the ``.tmp-*`` leftovers of interrupted publications under ``root`` (one level)."""
    root = Path(root)
    if root.is_dir():
        for p in root.glob(".tmp-*"):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------- JSON lines
class JsonlLog:
    """An append-only JSON-lines file (``metrics.jsonl``); ``path`` None makes every call a no-op.

    On construction a partial last line (a kill during a write) is cut off with a warning; a
    garbled line elsewhere raises :class:`CorruptRunError` naming the file and the line number.

    ``sinks`` (a :class:`wme.loggers.MetricSinks`, or anything with ``replay(rows)`` and
    ``add(row, index)``) receive every row after its line is in the file. Before the first row this
    object writes, and again after a :meth:`drop` that removed rows, the sinks are given the rows
    the file holds (``replay``), so their view can be rebuilt to equal the file. The file is written
    first and is the source of truth; closing the sinks is the caller's job.
    """

    def __init__(self, path: Optional[str], default: Optional[Callable] = None, sinks=None):
        self.path, self.default, self.sinks = path, default, sinks
        self._forwarded: Optional[int] = None  # rows of the file the sinks know of; None: replay first
        if path is not None and os.path.isfile(path):
            self._repair()

    def _repair(self) -> None:
        with open(self.path, "rb") as f:
            raw = f.read()
        if raw and not raw.endswith(b"\n"):
            cut = raw.rfind(b"\n") + 1
            warnings.warn(f"{self.path}: dropping a partial last line ({len(raw) - cut} bytes) left by an "
                          "interrupted write", stacklevel=3)
            self._rewrite(raw[:cut])
        self.rows()  # garbled complete lines are an error

    def _rewrite(self, raw: bytes) -> None:
        tmp = self.path + ".tmp"
        with open(tmp, "wb") as f:
            f.write(raw)
        os.replace(tmp, self.path)

    def rows(self) -> list[dict]:
        if self.path is None or not os.path.isfile(self.path):
            return []
        out = []
        with open(self.path) as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    out.append(json.loads(line))
                except ValueError:
                    raise CorruptRunError(f"{self.path}, line {n}: not valid JSON (garbled); delete the line "
                                          "or the file (it is a log: the run's results do not depend on it)") from None
        return out

    def add(self, record: dict) -> None:
        """Append ``record`` as one line (then forward it to the sinks, if any)."""
        if self.path is None:
            return
        line = json.dumps(record, default=self.default)
        self.sync_sinks()
        with open(self.path, "a") as f:
            f.write(line + "\n")
        if self.sinks:
            self.sinks.add(json.loads(line), self._forwarded)
            self._forwarded += 1

    def sync_sinks(self) -> None:
        """Give the sinks the rows the file holds now if they have not seen them (first use, or after a
        :meth:`drop`); a run that adds no row (a finished run re-run with a logger) still gets its view."""
        if self.path is not None and self.sinks and self._forwarded is None:
            kept = self.rows() if os.path.isfile(self.path) else []
            self.sinks.replay(kept)
            self._forwarded = len(kept)

    def drop(self, predicate: Callable[[dict], bool]) -> None:
        """Remove every row for which ``predicate(row)`` is true (atomic rewrite)."""
        if self.path is None or not os.path.isfile(self.path):
            return
        rows = self.rows()
        keep = [r for r in rows if not predicate(r)]
        if len(keep) != len(rows):
            self._rewrite("".join(json.dumps(r, default=self.default) + "\n" for r in keep).encode())
            self._forwarded = None  # the sinks may hold dropped rows: rebuild them at the next add


__all__ = [
    "CorruptRunError", "JsonlLog", "MANIFEST", "fault_point", "publish_dir", "publish_stage",
    "remove_temporaries", "sha256_file", "step_dirs", "validate_stage", "write_manifest",
]
