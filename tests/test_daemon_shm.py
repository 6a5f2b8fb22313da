"""Seqlock slots and SPSC rings, in-process and across processes."""
from __future__ import annotations

import multiprocessing as mp
import os
import time
import uuid

import numpy as np
import pytest

from retinject.rt.daemon.shm import Ring, SeqlockSlot, ShmError
from retinject.vocab.estimate import ESTIMATE_DTYPE, empty_estimate

BIG = np.dtype([("k", np.int64), ("a", np.float64, (1024,)), ("z", np.int64)])
REC = np.dtype([("i", np.int64), ("x", np.float64), ("y", np.int32)])
CTX = mp.get_context("fork")


def _name(tag):
    return f"rtj-test-{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def test_slot_roundtrip_estimate():
    with SeqlockSlot(ESTIMATE_DTYPE) as w:
        r = SeqlockSlot(ESTIMATE_DTYPE, name=w.name, create=False)
        out = empty_estimate()
        assert r.read(out) == 0  # never written
        e = empty_estimate()
        e["frame_seq"] = 7
        e["tip_z_m"] = 1.5e-4
        assert w.write(e) == 1
        assert r.read(out) == 1 and out["frame_seq"] == 7 and out["tip_z_m"] == 1.5e-4
        rec = w.begin()
        rec["frame_seq"] = 8
        assert r.read(out) == -1  # write in progress: bounded retries, then failure (no spinning forever)
        assert w.commit() == 2
        assert r.read(out) == 2 and out["frame_seq"] == 8
        r.close()


def test_slot_begin_commit_misuse():
    with SeqlockSlot(REC) as w:
        with pytest.raises(RuntimeError):
            w.commit()
        w.begin()
        with pytest.raises(RuntimeError):
            w.begin()
        w.commit()


def test_bad_inputs_give_clear_errors():
    with pytest.raises(ShmError, match="structured"):
        SeqlockSlot(np.float64)
    with pytest.raises(ShmError, match="not a numpy dtype"):
        SeqlockSlot("no-such-type")
    with pytest.raises(ShmError, match="objects"):
        Ring(np.dtype([("o", object)]), 4)
    with pytest.raises(ShmError, match="does not exist"):
        SeqlockSlot(REC, name=_name("missing"), create=False)
    with pytest.raises(ShmError, match="name"):
        SeqlockSlot(REC, name="a/b")
    with pytest.raises(ShmError, match="capacity"):
        Ring(REC, 0)
    with SeqlockSlot(REC) as w:
        with pytest.raises(ShmError, match="different dtype"):
            SeqlockSlot(BIG, name=w.name, create=False)
        with pytest.raises(ShmError, match="not a retinject ring"):
            Ring(REC, name=w.name, create=False)
        with pytest.raises(ShmError, match="already exists"):
            SeqlockSlot(REC, name=w.name, create=True)
    with Ring(REC, 8) as ring:
        with pytest.raises(ShmError, match="different dtype"):
            Ring(BIG, name=ring.name, create=False)


def test_unlink_removes_name():
    w = SeqlockSlot(REC, name=_name("unlink"))
    name = w.name
    w.close()
    w.unlink()
    w.unlink()  # idempotent
    with pytest.raises(ShmError, match="does not exist"):
        SeqlockSlot(REC, name=name, create=False)


def _hammer_slot(name, seconds):
    s = SeqlockSlot(BIG, name=name, create=False)
    rec = np.zeros((), BIG)
    k = 0
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        k += 1
        rec["k"] = k
        rec["a"] = k
        rec["z"] = k
        s.write(rec)
    s.close()
    os._exit(0)


def test_slot_no_torn_reads_across_processes():
    with SeqlockSlot(BIG) as slot:
        p = CTX.Process(target=_hammer_slot, args=(slot.name, 1.5))
        p.start()
        out = np.zeros((), BIG)
        reads = fails = 0
        last_ver = last_k = 0
        deadline = time.monotonic() + 20
        while p.is_alive() and time.monotonic() < deadline:
            v = slot.read(out)
            if v < 0:
                fails += 1
                continue
            if v == 0:
                continue
            k = int(out["k"])
            assert out["z"] == k and np.all(out["a"] == k), f"inconsistent record at version {v}"
            assert v >= last_ver and k >= last_k  # never goes back in time
            last_ver, last_k = v, k
            reads += 1
        p.join(10)
        assert p.exitcode == 0
        assert reads > 100, reads
        v = slot.read(out)
        assert v > 0 and int(out["k"]) == v  # the final record is the writer's last write
        print(f"reads={reads} torn_retries={slot.torn} failed={fails} writes={v}")


def test_ring_order_wrap_and_drops():
    with Ring(REC, 4) as ring:
        out = np.zeros(10, REC)
        r = np.zeros((), REC)
        for i in range(6):
            r["i"] = i
            ring.push(r)
        assert ring.drops == 2 and len(ring) == 4 and ring.pushed == 4
        n = ring.drain(out[:3])
        assert n == 3 and list(out["i"][:3]) == [0, 1, 2]
        for i in (10, 11, 12):
            r["i"] = i
            assert ring.push(r)
        slot = ring.claim()
        assert slot is None and ring.drops == 3
        n = ring.drain(out)
        assert n == 4 and list(out["i"][:4]) == [3, 10, 11, 12]  # wrapped around the end
        v = ring.claim()
        v["i"] = 99
        assert ring.drain(out) == 0  # not yet published
        ring.publish()
        assert ring.drain(out) == 1 and out["i"][0] == 99
        with pytest.raises(RuntimeError):
            ring.publish()


def _produce(name, n):
    ring = Ring(REC, name=name, create=False)
    r = np.zeros((), REC)
    i = 0
    while i < n:
        r["i"] = i
        r["x"] = i * 0.5
        r["y"] = i % 1000
        if ring.push(r):
            i += 1
        # full: retry (the test wants to see every record; the real producer counts a drop instead)
    ring.close()
    os._exit(0)


def test_ring_no_loss_across_processes():
    n = 50000
    with Ring(REC, 256) as ring:
        p = CTX.Process(target=_produce, args=(ring.name, n))
        p.start()
        out = np.zeros(64, REC)
        got = []
        deadline = time.monotonic() + 30
        while sum(len(g) for g in got) < n and time.monotonic() < deadline:
            k = ring.drain(out)
            if k:
                got.append(out[:k].copy())
        p.join(10)
        allr = np.concatenate(got)
        assert len(allr) == n
        assert np.array_equal(allr["i"], np.arange(n))
        assert np.array_equal(allr["x"], np.arange(n) * 0.5)
        assert np.array_equal(allr["y"], np.arange(n) % 1000)


def test_ring_sized_for_10hz_drain_loses_nothing_at_500hz():
    cap = Ring.capacity_for(500, seconds=1.0)
    with Ring(REC, cap) as ring:
        r = np.zeros((), REC)
        out = np.zeros(cap, REC)
        total = 0
        for i in range(5000):  # 10 s at 500 Hz, drained every 50 records (10 Hz)
            r["i"] = i
            ring.push(r)
            if i % 50 == 49:
                total += ring.drain(out)
        assert ring.drops == 0 and total == 5000


def test_hot_paths_do_not_allocate():
    """Slot write/read and ring push/claim/publish/drain allocate nothing that survives (after warm-up;
    numpy fills some bounded internal caches on first use)."""
    import tracemalloc

    with SeqlockSlot(ESTIMATE_DTYPE) as slot, Ring(REC, 1024) as ring:
        est = empty_estimate()
        rec = np.zeros((), REC)
        out = np.zeros(1024, REC)
        got = []

        def loop(n, keep):
            for i in range(n):
                slot.write(est)
                slot.read(est)
                ring.push(rec)
                v = ring.claim()
                v["i"] = i
                ring.publish()
                if i % 200 == 199:
                    k = ring.drain(out)
                    if keep:
                        got.append(k)

        loop(20000, False)
        tracemalloc.start()
        try:
            base, _ = tracemalloc.get_traced_memory()
            loop(20000, False)
            cur, _ = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        assert cur - base < 1024, f"hot paths grew memory by {cur - base} B over 20000 cycles"
        loop(400, True)
        assert ring.drops == 0 and got == [400, 400]


def test_fieldwise_fallback_for_non_contiguous_records():
    with SeqlockSlot(REC) as slot:
        arr = np.zeros(4, REC)
        arr["i"] = [1, 2, 3, 4]
        slot.write(arr[2])  # a np.void record, not an ndarray: field-wise copy path
        out = np.zeros(3, REC)[1:2].reshape(())  # 0-d view
        assert slot.read(out) == 1 and out["i"] == 3
