"""Claim files (wme.bench.claims): jobs sharing cached cells split them; a dead job's claim is taken over."""

import json
import multiprocessing as mp
import os
import socket
import time

from wme.bench import claims


def test_claims_are_exclusive_and_a_dead_jobs_claim_is_taken_over(tmp_path):
    r = tmp_path / "cell.json"
    assert claims.try_claim(r) and not claims.claimed_by_another(r)  # our own claim
    claims.release(r)
    assert not claims.claim_path(r).exists()
    # a live other process's claim blocks; a dead one's is removed
    claims.claim_path(r).write_text(json.dumps({"host": socket.gethostname(), "pid": os.getppid()}))
    assert claims.claimed_by_another(r) and not claims.try_claim(r)
    p = mp.get_context("spawn").Process(target=time.sleep, args=(0,))
    p.start()
    p.join()
    claims.claim_path(r).write_text(json.dumps({"host": socket.gethostname(), "pid": p.pid}))
    assert claims.try_claim(r)  # the dead process's claim was replaced by ours
    assert json.loads(claims.claim_path(r).read_text())["pid"] == os.getpid()
    claims.release(r)
    claims.claim_path(r).write_text("{half")  # a half-written claim (its writer killed): abandoned
    assert claims.try_claim(r)


def test_compute_claimed_skips_done_and_claimed_cells_then_waits_for_them(tmp_path):
    rs = [tmp_path / f"c{i}.json" for i in range(4)]
    rs[0].write_text("{}")  # done already
    other = {"host": socket.gethostname(), "pid": os.getppid()}  # a live other job holds cell 2
    claims.claim_path(rs[2]).write_text(json.dumps(other))
    order, waits = [], []

    def compute(i):
        order.append(i)
        rs[i].write_text("{}")

    def on_wait(r):  # the other job finishes cell 2 while we wait
        waits.append(r.name)
        rs[2].write_text("{}")
        claims.release(rs[2])

    claims.compute_claimed(rs, compute, poll_seconds=0.01, on_wait=on_wait)
    assert order == [1, 3] and waits == ["c2.json"]
    assert all(r.exists() for r in rs) and not any(claims.claim_path(r).exists() for r in rs)


def test_compute_claimed_releases_the_claim_when_the_computation_fails(tmp_path):
    r = tmp_path / "c.json"

    def boom(i):
        raise RuntimeError("fit failed")

    try:
        claims.compute_claimed([r], boom)
    except RuntimeError:
        pass
    assert not claims.claim_path(r).exists() and not r.exists()
