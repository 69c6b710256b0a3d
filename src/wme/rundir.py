"""Crash-safe run directories: atomic publication, manifests, validated reads, JSON-lines logs.

Every long run in wme (``wme train``, ``wme bench d4rl|ope|pendulum``, ``wme data behaviour``)
writes its checkpoints and stage records with these primitives:

* :func:`publish_dir` writes a directory under a unique temporary sibling name
  (``.tmp-NAME-XXXXXXXX``), ``fsync``s it and puts it in place: where ``final`` exists, by one
  atomic exchange of the two names (Linux ``renameat2(RENAME_EXCHANGE)``), else (another OS or
  file system) by renaming the old directory aside to ``.old-NAME-XXXXXXXX`` first, which
  :func:`recover_dir` (called by every reader here) puts back if a kill came before the new one
  was renamed in. So a kill or a power loss at any moment leaves the old complete directory or
  the new one, never a mixture and never neither. :func:`publish_stage` does the same and adds
  ``manifest.json`` (every file's size and sha256 plus the caller's fields);
  :func:`validate_stage` checks a directory against its manifest and raises
  :class:`CorruptRunError` naming the first bad file and how to recover.
* Single files are written by :func:`atomic_path` (a unique temporary name in the same directory,
  ``fsync``, ``os.replace``, ``fsync`` of the directory), JSON by ``wme.jsonio.write_json_atomic``,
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

import contextlib
import ctypes
import errno
import hashlib
import json
import os
import shutil
import secrets
import signal
import warnings
from pathlib import Path
from typing import Callable, Iterator, Optional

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


# ---------------------------------------------------------------------------------- durability
def fsync_file(path) -> None:
    """Flush ``path``'s content to the disk (a power loss after this keeps it)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path) -> None:
    """Flush ``path``'s directory entries (a rename in it survives a power loss); a no-op where a
    directory cannot be opened (Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(root) -> None:
    """:func:`fsync_file` every file below ``root`` and :func:`fsync_dir` every directory."""
    for dirpath, _, names in os.walk(root):
        for n in names:
            fsync_file(os.path.join(dirpath, n))
        fsync_dir(dirpath)


def unique_file(directory, prefix: str, suffix: str = "") -> Path:
    """Create and return a new empty file ``directory/PREFIX<random>SUFFIX`` (``O_CREAT | O_EXCL``: no other
    process or thread gets the same one), with the permissions the umask gives (unlike ``tempfile``'s 0600)."""
    for _ in range(100):
        p = Path(directory) / f"{prefix}{secrets.token_hex(4)}{suffix}"
        try:
            os.close(os.open(p, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
            return p
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name {prefix}*{suffix} in {directory}")


def unique_dir(directory, prefix: str) -> Path:
    """Create and return a new empty directory ``directory/PREFIX<random>`` (the umask's permissions)."""
    for _ in range(100):
        p = Path(directory) / f"{prefix}{secrets.token_hex(4)}"
        try:
            p.mkdir(0o777)
            return p
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name {prefix}* in {directory}")


@contextlib.contextmanager
def atomic_path(path, suffix: Optional[str] = None) -> Iterator[str]:
    """Yield a unique temporary path beside ``path`` (``.tmp-NAME-XXXXXXXX[suffix]``, suffix default
    ``path``'s, for writers that add one); once the block has written it: ``fsync``, ``os.replace``
    onto ``path``, ``fsync`` of the directory. An exception removes the temporary file and leaves
    ``path`` as it was; a kill leaves a ``.tmp-*`` file that :func:`remove_temporaries` deletes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = str(unique_file(path.parent, f".tmp-{path.name}-", path.suffix if suffix is None else suffix))
    try:
        yield tmp
        fsync_file(tmp)
        fault_point("replace")
        os.replace(tmp, path)
        fsync_dir(path.parent)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


# ---------------------------------------------------------------------------------- publication
_AT_FDCWD, _RENAME_EXCHANGE = -100, 2
_exchange_available: Optional[bool] = None  # None: not tried yet; tests set False for the fallback


def _exchange(a: Path, b: Path) -> bool:
    """Swap the names ``a`` and ``b`` in one atomic step (Linux renameat2); False where unsupported."""
    global _exchange_available
    if _exchange_available is False:
        return False
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError):
        _exchange_available = False
        return False
    rc = fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE)
    if rc == 0:
        _exchange_available = True
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        _exchange_available = False
        return False
    raise OSError(err, os.strerror(err), str(a))


def recover_dir(final) -> None:
    """Undo a publication interrupted between renaming the old ``final`` aside and renaming the new
    one in (only the fallback without an atomic exchange has that moment): the old directory
    ``.old-NAME-*`` goes back to ``final``. Where ``final`` exists, leftover ``.old-NAME-*`` are
    deleted."""
    final = Path(final)
    olds = sorted(final.parent.glob(f".old-{final.name}-*"), key=lambda p: p.stat().st_mtime)
    if not olds:
        return
    if not final.exists():
        os.rename(olds.pop(), final)
        fsync_dir(final.parent)
    for p in olds:
        shutil.rmtree(p, ignore_errors=True)


def _rename_new(tmp: Path, final: Path) -> bool:
    """Rename ``tmp`` to a ``final`` that did not exist; False if another process published it meanwhile."""
    try:
        os.rename(tmp, final)
        return True
    except OSError as e:
        if e.errno in (errno.ENOTEMPTY, errno.EEXIST):
            return False
        raise


def publish_dir(final, write: Callable[[Path], None]) -> Path:
    """Create or replace ``final`` atomically: ``write(tmp_dir)`` fills a unique temporary sibling,
    which is ``fsync``ed and then swapped in (see the module docstring): at every moment ``final``
    is the old complete directory or the new one (or, in the fallback, the old one is recoverable
    by :func:`recover_dir`). ``fault_point("publish")`` sits between the write and the swap,
    ``fault_point("publish_swap")`` inside the swap (after the exchange; in the fallback, between
    the two renames).
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = unique_dir(final.parent, f".tmp-{final.name}-")
    try:
        write(tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return install_dir(tmp, final)


def install_dir(tmp, final) -> Path:
    """Put the complete directory ``tmp`` (on ``final``'s file system) in place as ``final``, replacing
    an existing ``final`` as :func:`publish_dir` does (``fsync``, fault points, exchange or fallback)."""
    tmp, final = Path(tmp), Path(final)
    recover_dir(final)
    try:
        fsync_tree(tmp)
        fault_point("publish")
        if not final.exists() and _rename_new(tmp, final):
            pass
        elif _exchange(tmp, final):
            fault_point("publish_swap")  # the new directory is in place, the old one under tmp's name
        else:
            old = unique_dir(final.parent, f".old-{final.name}-")
            os.rename(final, old)  # (an empty directory is replaced by rename on POSIX)
            fault_point("publish_swap")
            os.rename(tmp, final)
            fsync_dir(final.parent)
            shutil.rmtree(old, ignore_errors=True)
        fsync_dir(final.parent)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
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
    recover_dir(directory)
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
    """Delete the ``.tmp-*`` leftovers of interrupted publications under ``root`` (one level), after
    putting back any directory an interrupted publication had renamed aside (:func:`recover_dir`)."""
    root = Path(root)
    if root.is_dir():
        for p in root.glob(".old-*"):
            name = p.name[len(".old-"):].rsplit("-", 1)[0]
            recover_dir(root / name)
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
        write_bytes_atomic(self.path, raw)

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
    "CorruptRunError", "JsonlLog", "MANIFEST", "atomic_path", "fault_point", "fsync_dir", "fsync_file",
    "fsync_tree", "install_dir", "publish_dir", "publish_stage", "recover_dir", "remove_temporaries", "sha256_file",
    "step_dirs",
    "unique_dir", "unique_file", "validate_stage", "write_bytes_atomic", "write_manifest",
]
