"""The whole daemon in simulation: processes, shared memory, CAN test bus, telemetry, operator socket.

These run real processes on the 2-core machine: bounds are generous (they catch regressions, not
figures; ``retinject bench`` prints the figures)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from retinject.config import load_config
from retinject.rt.daemon.telemetry import read_run

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
pytestmark = [pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing"),
              pytest.mark.usefixtures("warm_numba_cache")]


def _cfg(tmp_path, **ov):
    base = {"control.auto_start": True, "control.auto_retract": True, "daemon.max_duration_s": 90.0,
            "can.channel": f"t{os.getpid()}_{tmp_path.name[-8:]}", "daemon.socket": str(tmp_path / "op.sock")}
    base.update(ov)
    return load_config().with_overrides(base)


def test_whole_insertion_end_to_end(tmp_path):
    from retinject.rt.daemon.daemon import Daemon

    cfg = _cfg(tmp_path)
    s = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True).run()
    states = " ".join(s["states"])
    assert s["stop_reason"] == "done", s
    for st in ("APPROACH", "INSERT", "HOLD", "INJECT", "RETRACT", "DONE"):
        assert st in states, states
    assert not s["rpe_breached"]
    assert s["final_error_um"] is not None and s["final_error_um"] < 40.0, s
    assert 0.0 < s["final_relative_depth"] < 1.0
    assert s["frames"] >= 20
    # telemetry: every control cycle present, readable, closed properly
    run = read_run(s["telemetry"])
    assert not run["_meta"]["truncated"]
    cyc = run["/control/cycle"]
    assert len(cyc) > 1000
    assert np.all(np.diff(cyc["cycle"]) == 1), "cycles missing from telemetry"
    assert len(run["/perception/frame"]) == s["frames"]
    assert any(e["kind"] == "summary" for e in run["/events"])
    # generous real-time bounds (a regression catcher, not the benchmark)
    assert s["perception_ms"]["p50"] < 200.0
    assert s["control_lateness_us"]["p50"] < 2000.0


def _wait_state(sock, want, timeout=180.0, proc=None):
    """Poll ``status`` until the state is one of ``want``; ``proc``: the daemon's process (its exit ends the wait
    with its stderr, instead of polling a socket nobody will open)."""
    from retinject.rt.daemon.opclient import send_command

    t_end = time.monotonic() + timeout
    last = None
    while time.monotonic() < t_end:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the daemon exited (rc {proc.returncode}) before {want}: {proc.stderr.read()[-3000:]}")
        try:
            last = send_command(sock, "status", timeout=1.0)
            if last.get("state") in want:
                return last
        except Exception as e:  # not up yet
            last = str(e)
        time.sleep(0.1)
    raise AssertionError(f"state {want} not reached: {last}")


def _spawn(tmp_path, *extra):
    sock = str(tmp_path / "op.sock")
    cmd = [sys.executable, "-m", "retinject.cli", "run", "--json", "--run-dir", str(tmp_path), "--socket", sock,
           "--set", f"can.channel=t{os.getpid()}{tmp_path.name[-6:]}", *extra]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    return p, sock


def test_sigterm_mid_insertion_is_a_controlled_stop(tmp_path):
    p, sock = _spawn(tmp_path)
    try:
        _wait_state(sock, {"INSERT", "HOLD"}, proc=p)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=40)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "Traceback" not in err
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stop_reason"].startswith("signal SIGTERM")
    assert not s["rpe_breached"]
    run = read_run(s["telemetry"])
    assert not run["_meta"]["truncated"]
    cyc = run["/control/cycle"]
    assert np.all(np.diff(cyc["cycle"]) == 1)
    assert abs(cyc["v_cmd_m_s"][-1]) < 1e-9  # at rest at the end
    assert any(e["kind"] == "signal" for e in run["/events"])
    assert s["processes"]["control"]["stage"] == 4  # exited cleanly (drives disabled by shutdown)
    # its own reason, and not a FAULT: nothing failed (issue 20, item 12); every state from INIT on
    assert s["states"][0] == "INIT (NONE)" and s["states"][-1] == "STOPPED (SIGNAL_STOP)", s["states"]
    assert "STOPPING (SIGNAL_STOP)" in s["states"] and s["faults"] == []


def test_operator_commands_and_second_daemon(tmp_path):
    from retinject.rt.daemon.opclient import send_command

    p, sock = _spawn(tmp_path, "--set", "control.auto_start=false")
    try:
        st = _wait_state(sock, {"IDLE"})
        assert st["state"] == "IDLE"
        # a second daemon on the same socket refuses to start, with a clear message
        p2 = subprocess.run([sys.executable, "-m", "retinject.cli", "run", "--socket", sock, "--run-dir", str(tmp_path)],
                            capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert p2.returncode != 0 and "already listening" in p2.stderr and "Traceback" not in p2.stderr
        # garbage on the socket does not hurt
        import socket as _s

        c = _s.socket(_s.AF_UNIX, _s.SOCK_STREAM)
        c.connect(sock)
        c.sendall(b"\xff\xfe not json\n" + b"x" * 10000 + b"\n")
        c.close()
        r = send_command(sock, "retract")  # wrong state: refused by the controller, answered so, recorded
        assert r["ok"] is False and r["refusal"] == "WRONG_STATE" and "not accepted in IDLE" in r["error"], r
        st = _wait_state(sock, {"IDLE"}, 5)
        assert st["last_refused"]["cmd"] == "RETRACT" and st["travel_um"] is None  # not measured yet: null
        r = send_command(sock, "start")
        assert r["ok"] and r["accepted"] and r["from_state"] == "IDLE" and r["state"] == "APPROACH", r
        r = send_command(sock, "start")  # twice: refused
        assert r["ok"] is False and "not accepted in APPROACH" in r["error"], r
        _wait_state(sock, {"APPROACH", "INSERT"}, 10)
        r = send_command(sock, "inject")  # not in HOLD: refused
        assert r["ok"] is False and r["refusal"] == "WRONG_STATE", r
        assert send_command(sock, "pause")["state"] == "PAUSED"
        r = send_command(sock, "stop")
        assert r["ok"] and r["state"] == "STOPPING" and r["reason"] == "OPERATOR_STOP", r
        st = _wait_state(sock, {"STOPPED"}, 10)
        assert st["reason"] == "OPERATOR_STOP"  # nothing failed: not FAULT
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=40)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    s = json.loads(out.strip().splitlines()[-1])
    assert "Traceback" not in err
    run = read_run(s["telemetry"])
    ev = [e["text"] for e in run["/events"] if e["kind"] == "operator"]
    assert any("start: accepted" in t for t in ev) and any("pause: accepted" in t for t in ev)
    assert any("retract: refused: retract refused: not accepted in IDLE" in t for t in ev), ev
    assert s["states"][0] == "INIT (NONE)" and s["states"][-1] == "STOPPED (OPERATOR_STOP)", s["states"]
    assert s["faults"] == [], s["faults"]


def test_replay_source_runs_the_chain_on_a_recording_and_stops_when_it_ends(tmp_path):
    """daemon.oct_source = replay: perception and control on recorded B5-scans; the end of the recording
    is a scanner that stops sending: the estimate goes stale and the controller stops the needle."""
    from retinject.drivers.oct.recording import RecordingReader
    from retinject.rt.daemon.daemon import Daemon

    rec = tmp_path / "rec"
    r = subprocess.run([sys.executable, "-m", "retinject.cli", "simulate", "--out", str(rec), "--frames", "12", "--seed", "2"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    path = rec / "recording.mcap"
    n = sum(1 for _ in RecordingReader(path).frames())
    cfg = _cfg(tmp_path, **{"daemon.oct_source": "replay", "daemon.replay_file": str(path)})
    s = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True).run()
    assert s["frames"] == n, s  # every recorded frame went through perception
    assert "ESTIMATE_STALE" in " ".join(s["states"])
    run = read_run(s["telemetry"])
    assert abs(run["/control/cycle"]["v_cmd_m_s"][-1]) < 1e-9


def _children(pid):
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[1]) == pid:
                    out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _gone(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True


def test_children_stop_and_exit_when_the_daemon_is_killed(tmp_path):
    """SIGKILL of the parent: nobody supervises the children any more; the control process brings the
    needle to rest, disables the drives and exits, and every other child exits too (no orphaned loops)."""
    p, sock = _spawn(tmp_path)
    try:
        _wait_state(sock, {"INSERT", "HOLD"}, proc=p)
        kids = _children(p.pid)
        kids = [k for k in kids if "resource_tracker" not in open(f"/proc/{k}/cmdline").read()]
        assert len(kids) >= 4, kids
        p.kill()
        p.wait(10)
        t_end = time.monotonic() + 30.0
        while time.monotonic() < t_end and not all(_gone(k) for k in kids):
            time.sleep(0.1)
        assert all(_gone(k) for k in kids), [k for k in kids if not _gone(k)]
    finally:
        if p.poll() is None:
            p.kill()


def test_max_duration_is_a_controlled_stop_with_its_own_reason(tmp_path):
    """Issue 20 item 12: the time limit used to end as FAULT (OPERATOR_STOP) with a WATCHDOG fault event;
    nothing failed, so it ends STOPPED (MAX_DURATION), with no faults."""
    from retinject.rt.daemon.daemon import Daemon

    cfg = _cfg(tmp_path, **{"daemon.max_duration_s": 2.0, "sim.frame_period_ms": 300.0})
    s = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True).run()
    assert s["stop_reason"] == "max duration exceeded", s["stop_reason"]
    assert s["states"][0] == "INIT (NONE)", s["states"]
    if "APPROACH (OPERATOR_START)" in s["states"]:  # started within the 2 s (not on a very loaded machine)
        assert s["states"][-2:] == ["STOPPING (MAX_DURATION)", "STOPPED (MAX_DURATION)"], s["states"]
    assert s["faults"] == [] and not any("FAULT" in x for x in s["states"]), s
    run = read_run(s["telemetry"])
    assert any(e["kind"] == "stop" and "max_duration_s" in e["text"] for e in run["/events"])
