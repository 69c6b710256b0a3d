"""Claim files: several jobs working through the same cached cells split the work instead of repeating it.

A job about to compute a cell whose result file ``R`` is missing first claims it: ``R.claim`` appears
atomically with its content (written to a private file, then ``os.link``-ed into place, which fails if a
claim is there) naming the job's host, pid and a random token. While the job computes, a heartbeat thread
touches the claim every :data:`HEARTBEAT_S` seconds. Another job that finds the claim skips that cell for
now and comes back to it at the end; it takes the cell over when the claim is abandoned: its heartbeat is
older than :data:`STALE_S` (any host), or it names a process of this host that no longer runs (a killed
job), or a process of this host whose token is not its own (a pid reused after a kill). The right to remove
an abandoned claim is itself a file created with ``O_CREAT | O_EXCL`` (``R.claim.reap-<id of that claim>``),
so of two jobs that both judged one claim abandoned exactly one removes it, and the other never removes
the claim the first then made: only one job can win a claim. A job removes only its own claim (and the
reap files of its cell), once its result is published.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path
from typing import Callable, Optional

HEARTBEAT_S = 30.0
"""Seconds between touches of a claim whose cell is being computed."""
STALE_S = 600.0
"""A claim not touched for this long is abandoned (its job died on another host, or hangs)."""
_TOKEN = uuid.uuid4().hex  # this process's claims


def claim_path(result: Path) -> Path:
    return Path(str(result) + ".claim")


def _me() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(), "token": _TOKEN}


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _holder(result: Path) -> Optional[dict]:
    """The claim's content ({} when unreadable or not a dict), or None without a claim."""
    try:
        who = json.loads(claim_path(result).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return who if isinstance(who, dict) else {}


def _is_mine(who: Optional[dict]) -> bool:
    return bool(who) and who.get("token") == _TOKEN and who.get("pid") == os.getpid()


def _abandoned(result: Path, who: dict) -> bool:
    try:
        age = time.time() - claim_path(result).stat().st_mtime
    except FileNotFoundError:
        return True
    if age > STALE_S:
        return True
    if who.get("host") == socket.gethostname():
        pid = who.get("pid")
        if not isinstance(pid, int) or not _alive(pid):
            return True
        if pid == os.getpid() and who.get("token") != _TOKEN:  # our pid, an earlier process's claim
            return True
    return False


def claimed_by_another(result: Path) -> bool:
    """Whether another job holds a live claim of ``result``."""
    who = _holder(result)
    return who is not None and not _is_mine(who) and not _abandoned(result, who)


def _claim_id(result: Path, who: dict) -> Optional[str]:
    """What identifies one claim file: its token, else (unreadable content) its inode and mtime."""
    if who.get("token"):
        return str(who["token"])
    try:
        st = claim_path(result).stat()
    except FileNotFoundError:
        return None
    return f"ino{st.st_ino}-{st.st_mtime_ns}"


def _remove_abandoned(result: Path, who: dict) -> None:
    """Remove the abandoned claim ``who`` (as read a moment ago): only the job that creates its reap file
    (``O_EXCL``: one job can) does, and only if the claim file is still that claim."""
    ident = _claim_id(result, who)
    if ident is None:
        return  # gone meanwhile
    p = claim_path(result)
    try:
        os.close(os.open(f"{p}.reap-{ident}", os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
    except FileExistsError:
        return  # another job is removing it (and will claim the cell)
    now = _holder(result)
    if now is not None and _claim_id(result, now) == ident:
        p.unlink(missing_ok=True)


def try_claim(result: Path) -> bool:
    """Claim ``result`` for this process: True if it holds the claim now, False if another live job does."""
    p = claim_path(result)
    from wme.rundir import unique_file

    mine = unique_file(p.parent, f".tmp-{p.name}-")  # unique, also across threads
    mine.write_text(json.dumps({**_me(), "time": time.time()}))
    try:
        for _ in range(3):
            try:
                os.link(mine, p)
                return True
            except FileExistsError:
                who = _holder(result)
                if who is None:
                    continue  # released meanwhile: try again
                if _is_mine(who):
                    return True
                if not _abandoned(result, who):
                    return False
                _remove_abandoned(result, who)
        return False
    finally:
        mine.unlink(missing_ok=True)


def release(result: Path) -> None:
    """Remove the claim of ``result`` if it is this process's (and, once ``result`` exists, the reap
    files of the claims taken over before it)."""
    if _is_mine(_holder(result)):
        p = claim_path(result)
        if result.exists():
            for reap in p.parent.glob(glob.escape(p.name) + ".reap-*"):
                reap.unlink(missing_ok=True)
        p.unlink(missing_ok=True)


@contextlib.contextmanager
def _heartbeat(result: Path):
    stop = threading.Event()

    def beat():
        while not stop.wait(HEARTBEAT_S):
            with contextlib.suppress(OSError):
                if _is_mine(_holder(result)):
                    os.utime(claim_path(result))

    t = threading.Thread(target=beat, daemon=True)
    t.start()
    try:
        yield
    finally:
        stop.set()
        t.join()


def compute_claimed(results: list[Path], compute: Callable[[int], None], *, poll_seconds: float = 10.0,
                    on_wait: Optional[Callable[[Path], None]] = None) -> None:
    """Make every file of ``results`` exist: ``compute(i)`` writes ``results[i]``. Cells with a result are
    skipped; cells another live job has claimed are left to it and waited for at the end (polling every
    ``poll_seconds``), and taken over if their claim is abandoned (see the module docstring)."""
    pending = list(range(len(results)))
    while pending:
        deferred = []
        for i in pending:
            r = results[i]
            if r.exists():
                continue
            if not try_claim(r):
                deferred.append(i)
                continue
            try:
                if not r.exists():
                    with _heartbeat(r):
                        compute(i)
            finally:
                release(r)
        if deferred:
            if on_wait is not None:
                on_wait(results[deferred[0]])
            time.sleep(poll_seconds)
        pending = deferred


__all__ = ["HEARTBEAT_S", "STALE_S", "claim_path", "claimed_by_another", "compute_claimed", "release", "try_claim"]
