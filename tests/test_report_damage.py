"""``retinject report`` reads past damage and knows a B5-scan recording (issue 20, item 8).

The attacks: one corrupted byte inside one ``/control/cycle`` message gave a ``JSONDecodeError`` traceback
and made every intact cycle unreachable; ``retinject report`` on a ``retinject simulate`` recording gave a
``UnicodeDecodeError`` traceback. Now the damaged message (or chunk) is skipped, counted and named, the rest
is reported; a recording gets its own page. Hypothesis fuzzes the telemetry reader with byte flips of a run."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from retinject.run_report import make_report, summarize
from retinject.rt.daemon.telemetry import CYCLE_DTYPE, TOPIC_CYCLE, TelemetryError, TelemetryWriter, read_run

ROOT = Path(__file__).resolve().parents[1]


def _run_file(path, n=3000, compression="none"):
    c = np.zeros(n, CYCLE_DTYPE)
    c["cycle"] = np.arange(n)
    c["t_ns"] = 1_000_000_000 + np.arange(n) * 2_000_000
    c["state"] = 2
    c["v_cmd_m_s"] = 0.3e-3
    with TelemetryWriter(path, compression=compression) as w:
        w.add_channel(TOPIC_CYCLE, CYCLE_DTYPE)
        for i in range(0, n, 50):
            w.write_records(TOPIC_CYCLE, c[i:i + 50])
            if i % 500 == 450:
                w.flush()  # one chunk per second of cycles, as the daemon's periodic flush makes them
        w.write_event(int(c["t_ns"][-1]), "state", "-> APPROACH", state="APPROACH")
    return path


def _corrupt_one_message(path, cycle=1234):
    raw = bytearray(path.read_bytes())
    key = f'{{"cycle":{cycle},'.encode()
    i = raw.find(key)
    assert i > 0, "test premise: uncompressed JSON records in the file"
    raw[i + 3] = 0xFF  # inside the key: the message is no longer JSON (and not UTF-8)
    path.write_bytes(bytes(raw))


def test_one_damaged_cycle_message_is_skipped_counted_and_named(tmp_path):
    p = _run_file(tmp_path / "run.mcap")
    _corrupt_one_message(p)
    run = read_run(p)
    cyc = run[TOPIC_CYCLE]
    assert len(cyc) == 2999 and 1234 not in set(cyc["cycle"].tolist())
    s = summarize(run)
    # named twice: the chunk whose CRC no longer matches (its other messages kept), and the message itself
    assert len(s["damaged"]) == 2, s["damaged"]
    assert "CRCValidationError" in s["damaged"][0] and "kept: messages that still decode" in s["damaged"][0]
    assert s["damaged"][1].startswith(f"{TOPIC_CYCLE}: 1 damaged message(s) skipped, first sequence")
    proc = subprocess.run([sys.executable, "-m", "retinject.cli", "report", str(p), "--json", "--bscans", "0"],
                          capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "damaged, skipped: /control/cycle: 1 damaged message" in proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["summary"]["cycles"] == 2999
    assert "The file is damaged" in Path(res["html"]).read_text()


def test_a_damaged_compressed_chunk_is_skipped_and_the_rest_read(tmp_path):
    p = _run_file(tmp_path / "z.mcap", compression="zstd")
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    raw = bytearray(p.read_bytes())
    with open(p, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) >= 3, "test premise: several chunks"
    blob = bytes(chunks[len(chunks) // 2].data)
    at = raw.find(blob) + len(blob) // 2
    assert at > len(blob) // 2
    for k in range(8):
        raw[at + k] ^= 0x5A  # inside the compressed data of one chunk in the middle
    p.write_bytes(bytes(raw))
    run = read_run(p)
    s = summarize(run)
    assert not run["_meta"]["truncated"], run["_meta"]
    assert len(s["damaged"]) == 1 and s["damaged"][0].startswith("chunk of log time"), s["damaged"]
    assert 1000 <= s["cycles"] < 3000  # every other chunk, before and after the damaged one
    res = make_report(p, tmp_path / "rep", max_bscans=0)
    assert res["summary"]["damaged"] == s["damaged"]


def test_report_on_a_simulate_recording_renders_it(tmp_path):
    out = tmp_path / "rec"
    sim = subprocess.run([sys.executable, "-m", "retinject.cli", "simulate", "--out", str(out), "--frames", "3",
                          "--set", "scan.n_rows=256", "--set", "scan.n_ascans=200", "--set", "scan.axial_um=13.2",
                          "--set", "scan.lateral_um=20"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert sim.returncode == 0, sim.stderr
    mcaps = sorted(out.glob("*.mcap"))
    assert mcaps, list(out.iterdir())
    proc = subprocess.run([sys.executable, "-m", "retinject.cli", "report", str(mcaps[0]), "--json"],
                          capture_output=True, text=True, cwd=ROOT, timeout=180)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["summary"]["kind"] == "recording" and res["summary"]["frames"] == 3
    assert any(x.endswith("bscans.png") for x in res["images"])
    assert "B5-scan recording" in Path(res["html"]).read_text()
    d = subprocess.run([sys.executable, "-m", "retinject.cli", "report", str(out)], capture_output=True, text=True,
                       cwd=ROOT, timeout=60)
    assert d.returncode == 2 and "is a directory" in d.stderr


_GOOD = {}


def _good(tmp_path_factory):
    if "b" not in _GOOD:
        p = _run_file(tmp_path_factory.mktemp("fz") / "g.mcap", n=400)
        _GOOD["b"] = p.read_bytes()
    return _GOOD["b"]


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_fuzz_telemetry_reader_never_raises_anything_but_a_telemetry_error(tmp_path_factory, data):
    raw = bytearray(_good(tmp_path_factory))
    for _ in range(data.draw(st.integers(1, 6))):
        op = data.draw(st.sampled_from(["flip", "cut", "zero"]))
        if op == "flip" and raw:
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
        elif op == "cut" and len(raw) > 1:
            raw = raw[: data.draw(st.integers(1, len(raw) - 1))]
        elif op == "zero" and raw:
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i:i + 16] = bytes(len(raw[i:i + 16]))
    p = tmp_path_factory.mktemp("fzc") / "f.mcap"
    p.write_bytes(bytes(raw))
    try:
        run = read_run(p)
    except TelemetryError:
        return
    s = summarize(run)
    cyc = run.get(TOPIC_CYCLE)
    assert cyc is None or len(cyc) <= 400
    assert isinstance(s.get("damaged", []), list)
