"""Claim files: several jobs working through the same cached cells split the work instead of repeating it.

A job about to compute a cell whose result file ``R`` is missing first creates ``R.claim`` exclusively
(``O_CREAT | O_EXCL``: of two jobs racing, one wins) holding its host and pid; another job that finds the
claim skips that cell for now and comes back to it at the end, when it is either done (its result file is
there) or abandoned (the claim is gone, or it names a process of this host that no longer runs: a killed
job), and then computes it itself. The claim is removed once the result is published.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Callable, Optional


def claim_path(result: Path) -> Path:
    return Path(str(result) + ".claim")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def claimed_by_another(result: Path) -> bool:
    """Whether a live job other than this one holds the claim of ``result`` (a dead one's claim, on this host,
    is removed)."""
    p = claim_path(result)
    try:
        who = json.loads(p.read_text())
    except FileNotFoundError:
        return False
    except (OSError, ValueError):  # half-written by a job being killed: treat as abandoned
        p.unlink(missing_ok=True)
        return False
    if who.get("host") == socket.gethostname() and who.get("pid") == os.getpid():
        return False
    if who.get("host") == socket.gethostname() and not _alive(int(who.get("pid", -1))):
        p.unlink(missing_ok=True)
        return False
    return True


def try_claim(result: Path) -> bool:
    """Claim ``result`` for this process: True if it now holds the claim, False if a live other job does."""
    p = claim_path(result)
    for _ in range(2):
        try:
            fd = os.open(p, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if claimed_by_another(result):
                return False
            continue  # a stale claim was removed: try again
        with os.fdopen(fd, "w") as f:
            json.dump({"host": socket.gethostname(), "pid": os.getpid(), "time": time.time()}, f)
        return True
    return False


def release(result: Path) -> None:
    claim_path(result).unlink(missing_ok=True)


def compute_claimed(results: list[Path], compute: Callable[[int], None], *, poll_seconds: float = 10.0,
                    on_wait: Optional[Callable[[Path], None]] = None) -> None:
    """Make every file of ``results`` exist: ``compute(i)`` writes ``results[i]``; cells with a result are
    skipped, cells claimed by another live job are left to it and waited for at the end (polling every
    ``poll_seconds``; taken over if that job dies)."""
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
                    compute(i)
            finally:
                release(r)
        if deferred:
            if on_wait is not None:
                on_wait(results[deferred[0]])
            time.sleep(poll_seconds)
        pending = deferred


__all__ = ["claim_path", "claimed_by_another", "compute_claimed", "release", "try_claim"]
