"""Claim files (wme.bench.claims): jobs sharing cached cells split them; abandoned claims are taken over."""

import json
import multiprocessing as mp
import os
import socket
import time

import pytest

from wme.bench import claims


def _write_claim(r, **who):
    claims.claim_path(r).write_text(json.dumps(who))


def _age(r, seconds):
    t = time.time() - seconds
    os.utime(claims.claim_path(r), (t, t))


def test_claims_are_exclusive_and_abandoned_ones_are_taken_over(tmp_path):
    r = tmp_path / "cell.json"
    assert claims.try_claim(r) and not claims.claimed_by_another(r)  # our own claim
    assert claims.try_claim(r)  # claiming again what we hold
    claims.release(r)
    assert not claims.claim_path(r).exists()
    host = socket.gethostname()
    # a live process of this host (our parent) holds it: blocked; released by us? no: not ours
    _write_claim(r, host=host, pid=os.getppid(), token="x")
    assert claims.claimed_by_another(r) and not claims.try_claim(r)
    claims.release(r)
    assert claims.claim_path(r).exists()
    # a dead process of this host: taken over
    p = mp.get_context("spawn").Process(target=time.sleep, args=(0,))
    p.start()
    p.join()
    _write_claim(r, host=host, pid=p.pid, token="x")
    assert claims.try_claim(r)
    assert json.loads(claims.claim_path(r).read_text())["pid"] == os.getpid()
    claims.release(r)
    # our own pid with another token (a pid reused after a kill): taken over, not waited for forever
    _write_claim(r, host=host, pid=os.getpid(), token="an earlier process")
    assert not claims.claimed_by_another(r) and claims.try_claim(r)
    claims.release(r)
    # another host: live while fresh, abandoned once its heartbeat is older than STALE_S
    _write_claim(r, host="elsewhere", pid=1, token="y")
    assert claims.claimed_by_another(r) and not claims.try_claim(r)
    _age(r, claims.STALE_S + 5)
    assert claims.try_claim(r)
    claims.release(r)
    # unreadable content: the same age rule
    claims.claim_path(r).write_text("{half")
    assert not claims.try_claim(r)
    _age(r, claims.STALE_S + 5)
    assert claims.try_claim(r)
    claims.release(r)
    assert not list(tmp_path.glob("*.new")) and not list(tmp_path.glob("*.stale"))  # no private files left


def test_compute_claimed_skips_done_and_claimed_cells_then_waits_for_them(tmp_path):
    rs = [tmp_path / f"c{i}.json" for i in range(4)]
    rs[0].write_text("{}")  # done already
    _write_claim(rs[2], host=socket.gethostname(), pid=os.getppid(), token="other")  # a live other job's
    order, waits = [], []

    def compute(i):
        assert json.loads(claims.claim_path(rs[i]).read_text())["pid"] == os.getpid()  # held while computing
        order.append(i)
        rs[i].write_text("{}")

    def on_wait(r):  # the other job finishes cell 2 while we wait
        waits.append(r.name)
        rs[2].write_text("{}")
        claims.claim_path(rs[2]).unlink()

    claims.compute_claimed(rs, compute, poll_seconds=0.01, on_wait=on_wait)
    assert order == [1, 3] and waits == ["c2.json"]
    assert all(r.exists() for r in rs) and not any(claims.claim_path(r).exists() for r in rs)


def test_compute_claimed_releases_the_claim_when_the_computation_fails(tmp_path):
    r = tmp_path / "c.json"

    def boom(i):
        raise RuntimeError("fit failed")

    with pytest.raises(RuntimeError, match="fit failed"):
        claims.compute_claimed([r], boom)
    assert not claims.claim_path(r).exists() and not r.exists()


def test_a_claim_is_touched_while_its_cell_is_computed(tmp_path, monkeypatch):
    monkeypatch.setattr(claims, "HEARTBEAT_S", 0.05)
    r = tmp_path / "c.json"
    seen = []

    def slow(i):
        _age(r, 100)  # as if the claim were old: the heartbeat must renew it
        time.sleep(0.3)
        seen.append(time.time() - claims.claim_path(r).stat().st_mtime)
        r.write_text("{}")

    claims.compute_claimed([r], slow)
    assert seen and seen[0] < 1.0


def test_two_jobs_taking_over_one_abandoned_claim_cannot_both_win(tmp_path, monkeypatch):
    """The interleaving that let two jobs win: both read the same abandoned claim, the first removes it
    and claims the cell, then the second (still acting on what it read) must not remove the first's claim."""
    r = tmp_path / "cell.json"
    p = mp.get_context("spawn").Process(target=time.sleep, args=(0,))
    p.start()
    p.join()
    _write_claim(r, host=socket.gethostname(), pid=p.pid, token="dead")
    seen_by_a = claims._holder(r)
    seen_by_b = claims._holder(r)
    assert claims._abandoned(r, seen_by_a) and claims._abandoned(r, seen_by_b)
    claims._remove_abandoned(r, seen_by_a)  # job A (another live process: our parent) removes it ...
    monkeypatch.setattr(claims, "_me", lambda: {"host": socket.gethostname(), "pid": os.getppid(), "token": "job-a"})
    assert claims.try_claim(r)  # ... and claims the cell
    monkeypatch.undo()
    claims._remove_abandoned(r, seen_by_b)  # job B (this process), late, acting on the dead claim it read
    assert claims._holder(r)["token"] == "job-a"
    assert not claims.try_claim(r) and claims.claimed_by_another(r)  # B does not win
    claims.claim_path(r).unlink()  # A finished; B computes it later and publishes
    assert claims.try_claim(r)
    r.write_text("{}")
    claims.release(r)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["cell.json"]  # claim and reap file gone


def test_two_processes_racing_for_an_abandoned_claim_one_wins(tmp_path):
    """Real processes (one round: the interleavings are the simulated test's job): exactly one of two racing
    takers of an abandoned claim holds the cell."""
    ctx = mp.get_context("spawn")
    dead = ctx.Process(target=time.sleep, args=(0,))
    dead.start()
    dead.join()
    for k in range(1):
        r = tmp_path / f"cell{k}.json"
        _write_claim(r, host=socket.gethostname(), pid=dead.pid, token="dead")
        q = ctx.Queue()
        procs = [ctx.Process(target=_race, args=(r, q)) for _ in range(2)]
        for pr in procs:
            pr.start()
        won = [q.get(timeout=120) for _ in procs]
        for pr in procs:
            pr.join()
        assert sum(won) == 1, won


def _race(r, q):
    ok = claims.try_claim(r)
    time.sleep(0.5)  # hold it while the other finishes its attempt
    q.put(ok and claims._is_mine(claims._holder(r)))
