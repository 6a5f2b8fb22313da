"""Many insertions in one daemon: ctl reset / start --p, the reset's refusals, /insertion telemetry, the report
of a multi-insertion file, and the soak's JSON.

The system tests run the whole daemon on the 2-core machine: bounds are generous (they catch regressions,
not figures); a fast insertion (1 ul injected, 0.2 s hold) keeps them short."""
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
from retinject.vocab.states import Command, Reason, State

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
FAST = ["pump.volume_ul=1", "control.hold_s=0.2", "daemon.keep_running=true", "control.auto_retract=true",
        "control.auto_start=false", "safety.max_overruns_per_s=1000", "daemon.max_duration_s=120"]


# ---------------------------------------------------------------------------------------------- controller
def _ctl():
    from retinject.rt.control.controller import Controller

    return Controller.from_config(load_config())


def test_reset_is_refused_with_a_reason_where_unsafe():
    from retinject.rt.control.supervisor import command_allowed

    c = _ctl()
    for st in (State.APPROACH, State.INSERT, State.HOLD, State.INJECT, State.INJECTED, State.RETRACT, State.PAUSED,
               State.STOPPING):
        c.sup.state = int(st)
        assert not command_allowed(int(st), Command.RESET)
        why = c.reset_refusal()
        assert st.name in why and "first" in why, why
    c.sup.state = int(State.INIT)
    assert c.reset_refusal()
    # DONE / FAULT with the needle still past the ILM entry point: refused, the reason says retract
    for st in (State.DONE, State.FAULT, State.ESTOP):
        c.sup.state = int(st)
        c.contacted, c.s_contact = True, 1.0e-3
        c.last_s = 1.2e-3
        why = c.reset_refusal()
        assert "inside the retina" in why and "200 um" in why and "retract" in why, why
        c.last_s = 0.5e-3  # backed out 500 um: allowed
        assert c.reset_refusal() == ""
    c.sup.state = int(State.HOMING)
    assert "already in progress" in c.reset_refusal()


def test_homing_brings_the_needle_back_and_arm_starts_a_fresh_insertion():
    """Pure controller: DONE -> RESET -> HOMING moves back to the start pose (jerk-limited, both ways), INIT
    waits for arm(); estimates older than the epoch are ignored; START may carry a new p."""
    from retinject.vocab.records import CF_AWAIT_ARM, FEEDBACK_DTYPE, empty_command
    from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate

    c = _ctl()
    fb = np.zeros((), FEEDBACK_DTYPE)
    fb["drives_ok"] = 1
    est = empty_estimate()
    out = empty_command()
    dt = c.dt_ns
    now = 1_000_000_000
    s = z = 0.0
    c.step(now, est, fb, 0, out)  # INIT -> IDLE, start pose s = 0 recorded
    assert State(int(out["state"])) == State.IDLE and c.home_set
    # pretend an insertion happened: DONE 0.6 mm behind the start pose... ahead of it, out of the tissue
    c.sup.state = int(State.DONE)
    s = 0.6e-3
    c.contacted, c.s_contact = True, 0.45e-3 + 0.4e-3
    c.motion.reset()  # the pretend insertion moved the needle without set-points: not a motion mismatch
    for cmd in (int(Command.RESET),) + (0,) * 20000:
        now += dt
        fb["t_ns"], fb["s_m"], fb["z_m"] = now, s, z
        c.step(now, est, fb, cmd, out)
        s += float(out["v_insert_m_s"]) * dt * 1e-9  # ideal drives
        z += float(out["v_z_m_s"]) * dt * 1e-9
        if int(out["state"]) == int(State.INIT):
            break
    assert State(int(out["state"])) == State.INIT and int(out["reason"]) == int(Reason.HOMED)
    assert abs(s) < 20e-6, s
    assert int(out["flags"]) & CF_AWAIT_ARM
    for _ in range(5):  # not armed: stays in INIT
        now += dt
        c.step(now, est, fb, 0, out)
    assert State(int(out["state"])) == State.INIT
    epoch = now
    assert c.arm(1, epoch)
    # an estimate acquired before the epoch is ignored; one after it is taken
    est["flags"] = F_NEEDLE_FOUND | F_LAYERS_FOUND
    est["tip_z_m"], est["ilm_z_m"], est["rpe_z_m"], est["confidence"] = 1.0e-3, 1.3e-3, 1.8e-3, 1.0
    est["tip_conf"] = est["ilm_conf"] = est["rpe_conf"] = 1.0
    est["t_acq_ns"], est["frame_seq"] = epoch - 1000, 7
    now += dt
    c.step(now, est, fb, 0, out)
    assert State(int(out["state"])) == State.IDLE and not c.has_est
    est["t_acq_ns"], est["frame_seq"] = now, 8
    now += dt
    c.step(now, est, fb, 0, out)
    assert c.has_est
    now += dt
    c.step(now, est, fb, int(Command.START), out, op_p=0.4)
    assert State(int(out["state"])) == State.APPROACH and c.p == 0.4
    # p out of range is ignored by the controller (the daemon refuses it with a reason first)
    c2 = _ctl()
    c2.step(now, est, fb, 0, out)
    c2.step(now + dt, est, fb, int(Command.START), out, op_p=1.5)
    assert c2.p == load_config().control.target_p


# ---------------------------------------------------------------------------------------------- ctl / bad input
def test_ctl_bad_input_is_a_clear_error(tmp_path):
    sock = str(tmp_path / "none.sock")
    for extra, want in ((["start", "--p", "1.5"], "--p 1.5"), (["stop", "--p", "0.4"], "goes with 'start'"),
                        (["start", "--seed", "3"], "goes with 'reset'"), (["reset", "--seed", "-1"], "--seed -1")):
        r = subprocess.run([sys.executable, "-m", "retinject.cli", "ctl", *extra, "--socket", sock],
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert r.returncode == 2, (extra, r.stdout, r.stderr)
        assert want in r.stderr and "Traceback" not in r.stderr, r.stderr


# ---------------------------------------------------------------------------------------------- soak figures
def test_soak_monitor_windows_ratios_and_slopes():
    from retinject.rt.daemon.soak import LogHist, SoakMonitor

    h = LogHist()
    x = np.random.default_rng(0).exponential(50_000, 20_000).astype(np.int64)
    h.add(x)
    p = h.percentiles_us()
    assert abs(p["p99"] - np.percentile(x, 99) / 1e3) / (np.percentile(x, 99) / 1e3) < 0.03
    assert p["max"] == round(x.max() / 1e3, 3)
    m = SoakMonitor(window_s=60.0, sample_s=0.0)
    t0 = 10**12
    m.begin(t0)
    rec = np.zeros(3000, [("cycle", np.int64), ("t_ns", np.int64), ("lateness_ns", np.int64), ("missed", np.int64)])
    rec["cycle"] = np.arange(3000)
    rec["t_ns"] = t0 + np.arange(3000) * 40_000_000  # 2 min
    rec["lateness_ns"] = 10_000
    rec["missed"][2000:] = 3
    m.tap("/control/cycle", rec[:1500])
    m.tap("/control/cycle", rec[1500:])
    m.floor = (rec["t_ns"] + 1_000_000, np.full(3000, 5_000, np.int64))
    for i in range(13):  # 2 min of samples: parent grows 1 MB per 10 s = 360 MB/h
        m.samples.setdefault("parent", []).append((t0 + i * 10_000_000_000, 100.0 + i, 40))
    r = m.report(t0 + 120_000_000_000)
    assert [w["t_min"] for w in r["windows"]] == [0.0, 1.0]
    assert all(abs(w["ratio_p999"] - 2.0) < 0.1 for w in r["windows"]), r["windows"]
    assert [w["overruns"] for w in r["windows"]] == [0, 3]
    assert r["cycle_gaps"] == 0 and r["fds"]["parent"] == [40, 40] and r["fds_constant"]
    assert abs(r["rss_mb_per_h"]["parent"] - 360.0) < 1.0


# ---------------------------------------------------------------------------------------------- report
def test_report_of_a_file_with_several_insertions(tmp_path):
    from retinject.run_report import make_report
    from retinject.rt.daemon.telemetry import CYCLE_DTYPE, TelemetryWriter

    path = tmp_path / "run.mcap"
    tw = TelemetryWriter(path, fsync=False)
    tw.add_channel("/control/cycle", CYCLE_DTYPE)
    t = 10**12
    for k in range(3):
        tw.write_insertion(t, k, "begin", seed=k, target_p=0.6)
        rec = np.zeros(500, CYCLE_DTYPE)
        rec["cycle"] = np.arange(500) + 500 * k
        rec["t_ns"] = t + np.arange(500) * 2_000_000
        rec["state"] = int(State.INSERT)
        rec["s_meas_m"] = np.linspace(0, 1e-3, 500)
        tw.write_records("/control/cycle", rec)
        t += 500 * 2_000_000
        tw.write_insertion(t, k, "end", seed=k, target_p=0.6, outcome={"success": k != 1, "final_error_um": 3.0 + k})
        t += 1
    tw.close()
    res = make_report(path, tmp_path / "rep", max_bscans=0)
    assert [r["index"] for r in res["insertions"]] == [0, 1, 2]
    assert [r["success"] for r in res["insertions"]] == [True, False, True]
    page = Path(res["html"]).read_text()
    assert "3 insertions" in page and "insertion-1/index.html" in page
    for k in range(3):
        sub = Path(res["insertions"][k]["html"])
        assert sub.is_file() and f"insertion {k}" in sub.read_text()
    one = make_report(path, tmp_path / "one", max_bscans=0, insertion=2)
    assert one["summary"]["cycles"] == 500
    from retinject.rt.daemon.telemetry import TelemetryError

    with pytest.raises(TelemetryError, match="no insertion 7"):
        make_report(path, tmp_path / "x", insertion=7)


# ---------------------------------------------------------------------------------------------- system
def _status(sock):
    from retinject.rt.daemon.opclient import send_command

    return send_command(sock, "status", timeout=2.0)


def _wait(sock, want, timeout=180.0, proc=None):
    t_end = time.monotonic() + timeout
    last = None
    while time.monotonic() < t_end:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"daemon exited ({proc.returncode}) waiting for {want}: {proc.stderr.read()[-3000:]}")
        try:
            last = _status(sock)
            if last.get("state") in want:
                return last
        except Exception as e:  # noqa: BLE001 - not up yet / busy starting
            last = str(e)
        time.sleep(0.1)
    raise AssertionError(f"state {want} not reached: {last}")


def _ready(sock, proc=None, timeout=180.0):
    """Wait for IDLE. A fault before anything started (on this loaded 2-core machine the drives' SYNC watchdog
    can trip at start-up: a separate issue) is cleared the way an operator would: ``reset``."""
    from retinject.rt.daemon.opclient import send_command

    for _ in range(3):
        s = _wait(sock, {"IDLE", "FAULT"}, timeout=timeout, proc=proc)
        if s["state"] == "IDLE":
            return s
        assert not s["in_tissue"], s
        send_command(sock, "reset", timeout=3.0)
    return _wait(sock, {"IDLE"}, timeout=timeout, proc=proc)


def _start_when_ready(sock, proc, **kw):
    from retinject.rt.daemon.opclient import send_command

    t_end = time.monotonic() + 30.0
    _ready(sock, proc)
    while time.monotonic() < t_end:  # START needs a fresh estimate of the (new) eye
        s = _wait(sock, {"IDLE", "APPROACH", "INSERT"}, proc=proc)
        if s["state"] != "IDLE":
            return s
        if s.get("estimate_age_ms") is not None:
            r = send_command(sock, "start", timeout=3.0, **kw)
            assert r["ok"], r
        time.sleep(0.3)
        if _status(sock)["state"] != "IDLE":
            return _status(sock)
    raise AssertionError("START not accepted")


@pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing")
@pytest.mark.usefixtures("warm_numba_cache")
def test_two_insertions_in_one_daemon_via_ctl_reset_and_start(tmp_path):
    from retinject.rt.daemon.opclient import send_command
    from retinject.rt.daemon.telemetry import read_run

    sock = str(tmp_path / "op.sock")
    cmd = [sys.executable, "-m", "retinject.cli", "run", "--json", "--run-dir", str(tmp_path), "--socket", sock,
           "--set", f"can.channel=ins{os.getpid()}{tmp_path.name[-6:]}"]
    for kv in FAST:
        cmd += ["--set", kv]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        _ready(sock, p)
        bad = send_command(sock, "start", timeout=3.0, p=1.5)
        assert not bad["ok"] and "p=1.5" in bad["error"] and "0.95" in bad["error"], bad
        assert not send_command(sock, "reset", timeout=3.0, seed="x")["ok"]
        _start_when_ready(sock, p, p=0.45)
        r = send_command(sock, "reset", timeout=3.0)  # mid-insertion: refused, with the reason
        assert not r["ok"] and "reset refused" in r["error"], r
        s = _wait(sock, {"DONE", "FAULT"}, timeout=120.0, proc=p)
        assert s["state"] == "DONE", json.dumps(s)
        assert s["insertion"]["target_p"] == 0.45
        r = send_command(sock, "reset", timeout=3.0, seed=77)
        assert r["ok"], r
        k = r["next_insertion"]  # 1, or more after a start-up fault that was reset
        s = _wait(sock, {"IDLE"}, timeout=60.0, proc=p)
        assert s["insertion"]["index"] == k and s["insertion"]["seed"] == 77, s
        _start_when_ready(sock, p)
        s = _wait(sock, {"DONE", "FAULT"}, timeout=120.0, proc=p)
        assert s["state"] == "DONE", json.dumps(s)
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    summ = json.loads(out.strip().splitlines()[-1])
    ins = [i for i in summ["insertions"] if i["started"]][-2:]
    assert [i["index"] for i in ins] == [k - 1, k], summ["insertions"]
    assert ins[1]["seed"] == 77
    assert ins[0]["target_relative_depth"] == 0.45 and ins[1]["target_relative_depth"] == 0.6
    for i in ins:
        assert i["success"], (i, err[-2000:])
        assert i["final_error_um"] < 40.0
    run = read_run(summ["telemetry"], topics={"/insertion", "/control/cycle"})
    marks = [(m["index"], m["event"]) for m in run["/insertion"]]
    assert marks == [(j, e) for j in range(k + 1) for e in ("begin", "end")], marks
    assert np.all(np.diff(run["/control/cycle"]["cycle"]) == 1)  # one file, no gap across the reset
    st = run["/control/cycle"]["state"]
    assert int(State.HOMING) in set(st.tolist())


@pytest.mark.slow
@pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing")
@pytest.mark.usefixtures("warm_numba_cache")
def test_soak_json_of_a_short_soak(tmp_path):
    cmd = [sys.executable, "-m", "retinject.cli", "bench", "--soak", "0.75", "--json", "--run-dir", str(tmp_path),
           "--socket", str(tmp_path / "op.sock"), "--set", f"can.channel=soak{os.getpid()}{tmp_path.name[-6:]}",
           "--set", "pump.volume_ul=1", "--set", "control.hold_s=0.2"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for k in ("insertions", "faults", "rss_mb_per_h", "fds", "windows", "telemetry_gap_free", "checks", "floor"):
        assert k in out, k
    assert len(out["insertions"]) >= 2, out["insertions"]
    assert all(set(i) >= {"final_error_um", "success"} for i in out["insertions"])
    assert set(out["rss_mb_per_h"]) == {"parent", "drives", "oct", "perception", "control"}
    assert all(len(v) == 2 for v in out["fds"].values())
    w = out["windows"][0]
    assert set(w) >= {"t_min", "ratio_p99", "ratio_p999", "perception_p99_ms", "overruns"}
    assert out["telemetry_gap_free"], out
    assert r.returncode == (0 if out["targets_met"] else 1)


@pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing")
@pytest.mark.usefixtures("warm_numba_cache")
def test_reset_after_a_drive_fault_re_enables_the_drives_and_the_next_insertion_succeeds(tmp_path):
    """A drive faults inside the retina: FAULT; ``reset`` is refused (retract first); ``retract`` re-runs the 402
    fault reset and enable sequence in the control process and backs out; ``reset`` homes the needle, and the
    next insertion succeeds."""
    import threading

    from retinject.rt.daemon.daemon import Daemon
    from retinject.rt.daemon.opclient import send_command

    sock = str(tmp_path / "op.sock")
    ov = dict(kv.split("=", 1) for kv in FAST)
    ov.update({"can.channel": f"rf{os.getpid()}{tmp_path.name[-6:]}", "daemon.socket": sock})
    cfg = load_config().with_overrides([f"{k}={v}" for k, v in ov.items()])
    plan = [{"kind": "drive_fault", "state": "INSERT", "delay_s": 0.3, "node": 2, "code": 0x5530}]
    d = Daemon(cfg, run_dir=str(tmp_path), fault_plan=plan, progress=False, quiet=True)
    seen: dict = {}

    def drive():
        try:
            _start_when_ready(sock, None)
            seen["fault"] = _wait(sock, {"FAULT", "DONE"}, timeout=60.0)
            seen["reset_in_tissue"] = send_command(sock, "reset", timeout=3.0)
            seen["retract"] = send_command(sock, "retract", timeout=3.0)
            seen["retracted"] = _wait(sock, {"DONE"}, timeout=30.0)
            seen["reset"] = send_command(sock, "reset", timeout=3.0)
            seen["idle"] = _wait(sock, {"IDLE"}, timeout=60.0)
            _start_when_ready(sock, None)
            seen["done"] = _wait(sock, {"DONE", "FAULT"}, timeout=120.0)
        except BaseException as e:  # noqa: BLE001 - reported by the assertions below
            seen["error"] = repr(e)
        finally:
            os.kill(os.getpid(), signal.SIGTERM)  # the daemon's handler: a controlled stop and the summary

    th = threading.Thread(target=drive, daemon=True)
    th.start()
    s = d.run()
    th.join(timeout=30)
    assert "error" not in seen, json.dumps(seen, default=str)
    assert seen["fault"]["state"] == "FAULT" and seen["fault"]["in_tissue"], seen["fault"]
    r = seen["reset_in_tissue"]
    assert not r["ok"] and "inside the retina" in r["error"] and "retract first" in r["error"], r
    assert seen["retracted"]["state"] == "DONE" and not seen["retracted"]["in_tissue"], seen["retracted"]
    assert seen["reset"]["ok"], seen["reset"]
    assert seen["done"]["state"] == "DONE", seen["done"]
    ins = [i for i in s["insertions"] if i["started"]][-2:]
    assert len(ins) == 2 and ins[0]["faults"] and not ins[0]["success"], s["insertions"]
    assert ins[1]["success"] and not ins[1]["faults"], ins[1]
