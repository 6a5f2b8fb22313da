"""MCAP telemetry: round trip, completeness through rings across processes, SIGKILL, disk full."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import time

import numpy as np
import pytest

from retinject.rt.daemon.shm import Ring
from retinject.rt.daemon.telemetry import (CYCLE_DTYPE, FRAME_DTYPE, TOPIC_BSCAN, TOPIC_CYCLE, RingDrain,
                                 TelemetryError, TelemetryWriter, read_run, schema_for)

CTX = mp.get_context("fork")
ODD = np.dtype([("t", np.int64), ("v", np.float32, (3,)), ("name", "S8"), ("ok", np.bool_), ("u", np.uint16)])


def test_roundtrip_any_dtype_nan_and_official_reader(tmp_path):
    p = tmp_path / "run.mcap"
    rec = np.zeros(4, ODD)
    rec["t"] = [10, 20, 30, 40]
    rec["v"] = [[1, 2, 3], [np.nan, 0, 1], [4, 5, 6], [0, 0, np.inf]]
    rec["name"] = [b"a", b"NaN", b"", b"x y"]
    rec["ok"] = [True, False, True, False]
    rec["u"] = [1, 2, 65535, 0]
    with TelemetryWriter(p, metadata={"config": "test"}) as w:
        w.add_channel("/odd", ODD, time_field="t")
        w.write_records("/odd", rec)
        w.write_event(15, "state", "IDLE -> APPROACH", state="APPROACH", reason="OPERATOR_START")
        img = (np.arange(64 * 50) % 251).astype(np.uint8).reshape(64, 50)
        w.write_image(TOPIC_BSCAN, 12, 3, img, slice_index=2, row_step=2)
    d = read_run(p)
    assert not d["_meta"]["truncated"] and d["_meta"]["metadata"]["retinject.run"]["config"] == "test"
    got = d["/odd"]
    assert got.dtype == ODD
    assert np.array_equal(got["t"], rec["t"]) and np.array_equal(got["u"], rec["u"])
    assert list(got["name"]) == list(rec["name"]) and list(got["ok"]) == list(rec["ok"])
    assert np.array_equal(got["v"][[0, 2]], rec["v"][[0, 2]]) and np.isnan(got["v"][1, 0]) and np.isnan(got["v"][3, 2])
    assert d["/events"][0]["reason"] == "OPERATOR_START"
    b = d[TOPIC_BSCAN][0]
    assert b["frame_seq"] == 3 and b["slice"] == 2 and b["row_step"] == 2 and np.array_equal(b["image"], img)
    # the mcap package's own reader: indexed (clean close) and every message is valid JSON
    from mcap.reader import make_reader

    with open(p, "rb") as f:
        r = make_reader(f)
        assert r.get_summary() is not None and r.get_summary().statistics.message_count == 6
        for schema, channel, message in r.iter_messages():
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(message.data)  # strict: no NaN tokens
            json.loads(schema.data)


def test_bad_inputs(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(TelemetryError, match="cannot create telemetry file"):
        TelemetryWriter(tmp_path / "afile" / "run.mcap")
    with pytest.raises(TelemetryError, match="compression"):
        TelemetryWriter(tmp_path / "r.mcap", compression="brotli")
    with TelemetryWriter(tmp_path / "r.mcap") as w:
        w.add_channel(TOPIC_CYCLE, CYCLE_DTYPE)
        with pytest.raises(TelemetryError, match="declared twice"):
            w.add_channel(TOPIC_CYCLE, CYCLE_DTYPE)
        with pytest.raises(TelemetryError, match="time field"):
            w.add_channel("/x", ODD, time_field="nope")
        with pytest.raises(TelemetryError, match="not declared"):
            w.write_records("/nope", np.zeros(1, CYCLE_DTYPE))
        with pytest.raises(TelemetryError, match="do not match"):
            w.write_records(TOPIC_CYCLE, np.zeros(1, FRAME_DTYPE))
        with pytest.raises(TelemetryError, match="2-D uint8"):
            w.write_image(TOPIC_BSCAN, 0, 0, np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(TelemetryError, match="structured"):
        schema_for(np.float64, "x")
    (tmp_path / "garbage.mcap").write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(TelemetryError, match="not a readable MCAP"):
        read_run(tmp_path / "garbage.mcap")
    with pytest.raises(TelemetryError, match="cannot open"):
        read_run(tmp_path / "missing.mcap")


def test_disk_full_mid_run_is_a_fault_not_a_crash(tmp_path):
    w = TelemetryWriter(tmp_path / "r.mcap")
    w.add_channel(TOPIC_CYCLE, CYCLE_DTYPE)
    recs = np.zeros(100, CYCLE_DTYPE)
    recs["cycle"] = np.arange(100)
    w.write_records(TOPIC_CYCLE, recs)
    w.flush()
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, w._f.fileno())  # the disk is now full
    os.close(full)
    w.write_records(TOPIC_CYCLE, recs)
    w.flush()
    assert w.fault and "No space left" in w.fault
    w.write_records(TOPIC_CYCLE, recs)  # further writes are dropped, counted, never raise
    s = w.close()
    assert s["dropped"] >= 100 and s["fault"] == w.fault


def _paced_writer(path, counter, period_s):
    w = TelemetryWriter(path, flush_interval_s=0.5)
    w.add_channel(TOPIC_CYCLE, CYCLE_DTYPE)
    i = 0
    t_next = time.monotonic()
    while True:  # 500 Hz records, written in batches of 5 like a 100 Hz drain
        batch = np.zeros(5, CYCLE_DTYPE)
        batch["cycle"] = np.arange(i, i + 5)
        batch["t_ns"] = batch["cycle"] * 2_000_000
        w.write_records(TOPIC_CYCLE, batch)
        i += 5
        counter.value = i
        t_next += 5 * period_s
        time.sleep(max(0.0, t_next - time.monotonic()))


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    p = tmp_path / "killed.mcap"
    counter = CTX.Value("q", 0)
    proc = CTX.Process(target=_paced_writer, args=(str(p), counter, 0.002))
    proc.start()
    time.sleep(2.5)
    written = counter.value
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(5)
    d = read_run(p)
    assert d["_meta"]["truncated"]  # no summary/footer: the writer never closed the file
    c = d[TOPIC_CYCLE]["cycle"]
    assert len(c) > 0
    assert np.array_equal(c, np.arange(len(c))), "gap in the recorded cycles"
    lost_s = (written - len(c)) * 0.002
    assert lost_s <= 1.0, f"lost {lost_s:.2f} s of records (wrote {written}, recovered {len(c)})"


def _ring_producer(name, n):
    ring = Ring(CYCLE_DTYPE, name=name, create=False)
    r = np.zeros((), CYCLE_DTYPE)
    t_next = time.monotonic()
    for i in range(n):  # 2000 Hz: faster than the daemon's 500 Hz
        r["cycle"] = i
        r["t_ns"] = i * 500_000
        r["state"] = i % 13
        ring.push(r)
        t_next += 0.0005
        d = t_next - time.monotonic()
        if d > 0:
            time.sleep(d)
    ring.close()
    os._exit(0)


def test_every_cycle_through_ring_to_disk(tmp_path):
    n = 3000
    ring = Ring(CYCLE_DTYPE, Ring.capacity_for(2000, seconds=2.0))
    p = tmp_path / "ring.mcap"
    w = TelemetryWriter(p)
    drain = RingDrain(w, {TOPIC_CYCLE: (ring, "t_ns")})
    proc = CTX.Process(target=_ring_producer, args=(ring.name, n))
    proc.start()
    while proc.is_alive():
        drain.drain_once()
        time.sleep(0.1)  # 10 Hz drain
    proc.join()
    drain.drain_once()
    assert drain.drops() == {TOPIC_CYCLE: 0}
    w.close()
    ring.close()
    ring.unlink()
    c = read_run(p)[TOPIC_CYCLE]
    assert np.array_equal(c["cycle"], np.arange(n)) and np.array_equal(c["state"], np.arange(n) % 13)


def test_flat_records_fast_path_exact(tmp_path):
    """Flat numeric dtypes use a %-template encoder: values round-trip exactly, non-finite -> null -> NaN."""
    from mcap.reader import make_reader

    rng = np.random.default_rng(1)
    r = np.zeros(300, CYCLE_DTYPE)
    for k in CYCLE_DTYPE.names:
        r[k] = rng.normal(0, 1e-3, 300) if CYCLE_DTYPE[k].kind == "f" else rng.integers(0, 100, 300)
    r["t_ns"] = np.arange(300) * 2_000_000
    r["cycle"] = np.arange(300)
    r["est_frame_seq"] = -1
    r["dist_m"][::7] = np.nan
    r["ilm_z_m"][::11] = np.inf
    r["rpe_z_m"][::13] = -np.inf
    r["v_cmd_m_s"][5] = 1e-300
    p = tmp_path / "flat.mcap"
    with TelemetryWriter(p) as w:
        w.add_channel(TOPIC_CYCLE, CYCLE_DTYPE)
        w.write_records(TOPIC_CYCLE, r)
    d = read_run(p)[TOPIC_CYCLE]
    for k in CYCLE_DTYPE.names:
        if CYCLE_DTYPE[k].kind == "f":
            fin = np.isfinite(r[k])
            assert np.array_equal(d[k][fin], r[k][fin]) and np.isnan(d[k][~fin]).all(), k
        else:
            assert np.array_equal(d[k], r[k]), k
    with open(p, "rb") as f:
        msgs = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    assert len(msgs) == 300 and msgs[7]["dist_m"] is None and msgs[11]["ilm_z_m"] is None


def test_memory_per_flush_is_bounded_and_indexed_reads_still_work(tmp_path):
    """A daemon flushes a chunk every 0.5 s for hours: the writer's in-memory index may grow by a few hundred
    bytes per chunk at most (with per-chunk message indexes, one offset per channel, a soak grew ~18 MB/h),
    and the file stays readable by topic through the mcap package's indexed reader."""
    import tracemalloc

    from mcap.reader import make_reader

    p = tmp_path / "long.mcap"
    rec = np.zeros(1, ODD)
    with TelemetryWriter(p, fsync=False) as w:
        for k in range(12):
            w.add_channel(f"/c{k}", ODD, time_field="t")
        w.flush()
        tracemalloc.start()
        m0 = tracemalloc.get_traced_memory()[0]
        n = 1500
        for i in range(n):
            rec["t"] = i
            for k in range(12):
                w.write_records(f"/c{k}", rec)
            w.flush()
        grown = tracemalloc.get_traced_memory()[0] - m0
        tracemalloc.stop()
    print(f"writer index growth: {grown / n:.0f} B per flush")
    assert grown / n < 150, f"{grown / n:.0f} B per flush"  # 7200 flushes/h -> < 1.1 MB/h
    with open(p, "rb") as f:
        r = make_reader(f)
        assert len(r.get_summary().chunk_indexes) >= n
        got = [m.log_time for _, _, m in r.iter_messages(topics=["/c7"])]
    assert len(got) == n and got == sorted(got)
