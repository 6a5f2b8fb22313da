"""The live view on a running daemon (issue 18): a Foxglove-protocol client (plain ``websockets``) checks the
channels, schemas and rates; the view process killed is restarted and the insertion goes on; the browser
console in a real Chromium (system package, driven by Selenium; nothing downloads a browser): frames and
plot update, read-only without the token, Start, E-stop within its bound, a whole insertion to DONE.

Real processes on the 2-core machine: the bounds are generous (regression catchers, not figures)."""
from __future__ import annotations

import base64
import glob
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("websockets")
pytest.importorskip("foxglove")

from retinject.rt.daemon.opclient import send_command  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
TOKEN = "view-test-token-0123456789"
CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
pytestmark = [pytest.mark.skipif(not MODEL.exists(), reason="shipped segmenter model missing"),
              pytest.mark.usefixtures("warm_numba_cache")]


class _Run:
    """``retinject run --view --keep-running`` in a subprocess, its view's ports from ``view-<pid>.json``."""

    def __init__(self, tmp_path: Path, *extra: str) -> None:
        self.dir = tmp_path
        self.sock = str(tmp_path / "op.sock")
        cmd = [sys.executable, "-m", "retinject.cli", "run", "--view", "--keep-running", "--json", "--run-dir",
               str(tmp_path), "--socket", self.sock, "--set", f"can.channel=v{os.getpid()}{tmp_path.name[-6:]}",
               "--set", "view.foxglove_port=0", "--set", "view.console_port=0", "--set", f"view.token={TOKEN}",
               "--set", "daemon.max_duration_s=300", *extra]
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.summary = None
        self.err = ""
        self.view_pids: set[int] = set()

    def view_info(self, timeout: float = 240.0, not_pid: int | None = None) -> dict:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for f in glob.glob(str(self.dir / "view-*.json")):
                try:
                    info = json.loads(Path(f).read_text())
                except (OSError, ValueError):
                    continue
                if info.get("pid") != not_pid and _alive(info["pid"]):
                    self.view_pids.add(info["pid"])
                    return info
            assert self.p.poll() is None, f"daemon ended: {self.p.communicate()[1][-2000:]}"
            time.sleep(0.2)
        raise AssertionError("the view did not come up")

    def status(self) -> dict:
        return send_command(self.sock, "status", timeout=2.0)

    def wait_state(self, want: set, timeout: float = 120.0) -> dict:
        t_end = time.monotonic() + timeout
        last = None
        while time.monotonic() < t_end:
            try:
                last = self.status()
                if last.get("state") in want:
                    return last
            except Exception as e:
                last = str(e)
            time.sleep(0.05)
        raise AssertionError(f"state {want} not reached: {last}")

    def stop(self) -> dict:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
        try:
            out, self.err = self.p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            self.p.kill()
            out, self.err = self.p.communicate()
        lines = [ln for ln in (out or "").strip().splitlines() if ln.startswith("{")]
        self.summary = json.loads(lines[-1]) if lines else None
        return self.summary

    def close(self) -> None:
        if self.p.poll() is None:
            self.stop()
        assert not glob.glob(str(self.dir / "view-*.json")), "the daemon left its view's port file behind"
        for pid in self.view_pids:  # a view left behind would be a leak: none may be
            t_end = time.monotonic() + 5
            while _alive(pid) and time.monotonic() < t_end:
                time.sleep(0.1)
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
                raise AssertionError(f"view process {pid} outlived its daemon")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------- Foxglove
EXPECTED = {
    "/oct/tip_bscan": ("foxglove.CompressedImage", "protobuf"),
    "/oct/tip_bscan/annotations": ("foxglove.ImageAnnotations", "protobuf"),
    "/scene/ilm": ("foxglove.PointCloud", "protobuf"), "/scene/rpe": ("foxglove.PointCloud", "protobuf"),
    "/scene/needle_points": ("foxglove.PointCloud", "protobuf"), "/scene/target": ("foxglove.PointCloud", "protobuf"),
    "/scene/needle": ("foxglove.SceneUpdate", "protobuf"), "/tf": ("foxglove.FrameTransform", "protobuf"),
    "/events": ("foxglove.Log", "protobuf"), "/view/depth": ("retinject.view.Depth", "json"),
    "/view/control": ("retinject.view.Control", "json"), "/view/timing": ("retinject.view.Timing", "json"),
}


def _proto_class(channel: dict):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


def _foxglove_session(port: int, seconds: float, until=(), max_s: float = 40.0,
                      on_subscribed=None) -> tuple[dict, dict, dict]:
    """Subscribe to every channel for ``seconds``: (channels by topic, message counts, last payload by topic).
    Then on until every topic in ``until`` has had a message, at most ``max_s`` in all: the view's publisher runs
    at nice 19 and gets almost no CPU while both cores are busy (it drops data then, as it should).
    ``on_subscribed()``: called once, after the first subscription was sent."""
    from websockets.sync.client import connect

    chans, counts, last = {}, {}, {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                 max_size=2**24, open_timeout=10) as ws:
        assert ws.subprotocol in ("foxglove.sdk.v1", "foxglove.websocket.v1")
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo" and info["name"] == "retinject"
        assert "clientPublish" not in info.get("capabilities", [])  # read-only
        by_id, t0, t_end = {}, None, None
        t_max = time.monotonic() + max_s
        while (t_end is None or time.monotonic() < t_end
               or any(counts.get(t, 0) < 1 for t in until)) and time.monotonic() < t_max:
            try:
                m = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(m, str):
                j = json.loads(m)
                if j["op"] == "advertise":
                    new = [c for c in j["channels"] if c["id"] not in by_id]
                    for c in new:
                        by_id[c["id"]] = c
                        chans[c["topic"]] = c
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                           for c in new]}))
                    if t0 is None:
                        t0 = time.monotonic()
                        t_end = t0 + seconds
                        if on_subscribed is not None:
                            on_subscribed()
                continue
            assert m[0] == 1  # message data
            sub, _log_ns = struct.unpack_from("<IQ", m, 1)
            topic = by_id[sub]["topic"]
            counts[topic] = counts.get(topic, 0) + 1
            last[topic] = bytes(m[13:])
    return chans, counts, last


def test_foxglove_channels_schemas_rates_and_view_restart(tmp_path):
    # the daemon waits in IDLE (frames, estimates and status flow; no insertion to be faulted by the load)
    pin = {0, 1} <= os.sched_getaffinity(0)  # view.cpus: the view kept off the control loop's CPU (0)
    run = _Run(tmp_path, "--set", "control.auto_start=false", *(("--set", "view.cpus=[1]") if pin else ()))
    try:
        info = run.view_info()
        if pin:
            assert os.sched_getaffinity(info["pid"]) == {1}, os.sched_getaffinity(info["pid"])
        run.wait_state({"IDLE"}, 120)
        secs = 6.0
        chans, counts, last = _foxglove_session(info["foxglove_port"], secs, [t for t in EXPECTED if t != "/events"])
        for topic, (schema, enc) in EXPECTED.items():
            assert topic in chans, f"{topic} not advertised: {sorted(chans)}"
            assert chans[topic]["schemaName"] == schema and chans[topic]["encoding"] == enc, chans[topic]
        rates = {t: counts.get(t, 0) / secs for t in EXPECTED}  # over 6 s or more: a lower bound
        print("foxglove rates (Hz):", json.dumps({k: round(v, 2) for k, v in rates.items()}))
        # every data channel delivers (the rates themselves: the slow browser test, which watches them together
        # with a page; the view runs at nice 19 and drops data when the machine is busy, as it should)
        assert all(counts.get(t, 0) >= 1 for t in EXPECTED if t != "/events"), counts
        d = json.loads(last["/view/depth"])
        assert {"tip_um", "ilm_um", "rpe_um", "target_um", "rel_depth", "to_rpe_um", "valid"} <= set(d)
        assert d["valid"] and d["ilm_um"] < d["rpe_um"], d
        c = json.loads(last["/view/control"])
        assert c["state_name"] == "IDLE" and c["v_insert_mm_s"] == 0.0 and c["pump_state"] == "IDLE", c
        img = _proto_class(chans["/oct/tip_bscan"]).FromString(last["/oct/tip_bscan"])
        assert img.format == "jpeg" and img.data[:2] == b"\xff\xd8" and img.frame_id == "bscan"
        ann = _proto_class(chans["/oct/tip_bscan/annotations"]).FromString(last["/oct/tip_bscan/annotations"])
        assert len(ann.points) >= 2 and all(len(p.points) >= 2 for p in ann.points)
        pc = _proto_class(chans["/scene/ilm"]).FromString(last["/scene/ilm"])
        xyz = np.frombuffer(pc.data, np.float32).reshape(-1, 3)
        assert pc.frame_id == "scan" and pc.point_stride == 12 and len(xyz) > 100
        assert np.all(xyz[:, 2] > 0) and np.all(np.abs(xyz[:, 1]) <= 100e-6)  # metres, inside the B5 volume
        su = _proto_class(chans["/scene/needle"]).FromString(last["/scene/needle"])
        assert {e.id for e in su.entities} >= {"needle", "target_layer"}

        # the view process dies: the daemon starts another and goes on; an insertion starts meanwhile
        os.kill(info["pid"], signal.SIGKILL)
        time.sleep(0.3)
        r = send_command(run.sock, "start", timeout=3.0)
        assert r["ok"] and r["accepted"], r
        info2 = run.view_info(timeout=60, not_pid=info["pid"])
        assert info2["pid"] != info["pid"]
        import threading

        pause = threading.Timer(1.0, lambda: send_command(run.sock, "pause", timeout=3.0))  # an event to log,
        _, counts2, last2 = _foxglove_session(info2["foxglove_port"], 4.0, ["/view/control", "/events"],
                                              on_subscribed=pause.start)  # once Foxglove is subscribed to it
        pause.join(5)
        assert counts2.get("/view/control", 0) >= 1 and counts2.get("/events", 0) >= 1, counts2
        assert json.loads(last2["/view/control"])["state_name"] not in ("IDLE", "INIT")  # the insertion went on
        log = _proto_class(chans["/events"]).FromString(last2["/events"])
        assert log.message and log.name.startswith("retinject.")
        s = run.stop()
    finally:
        run.close()
    assert s is not None, run.err[-2000:]
    assert s["view"]["restarts"] >= 1, s["view"]
    assert "view process exited" in run.err and "Traceback" not in run.err.split("view process exited")[0][-3000:]
    assert not any("view" in (f.get("message") or "") for f in s["faults"]), s["faults"]
    # the recorded run in the same channels (retinject view-export): what Foxglove shows of it
    out = tmp_path / "foxglove.mcap"
    r = subprocess.run([sys.executable, "-m", "retinject.cli", "view-export", s["telemetry"], str(out), "--json"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        summ = make_reader(f).get_summary()
    got = {c.topic: (summ.schemas[c.schema_id].name, c.message_encoding) for c in summ.channels.values()}
    n = {summ.channels[k].topic: v for k, v in summ.statistics.channel_message_counts.items()}
    for t in ("/view/depth", "/view/control", "/view/timing", "/events", "/oct/tip_bscan", "/scene/ilm"):
        assert got[t] == EXPECTED[t] and n[t] > 0, (t, got.get(t), n.get(t))


# ---------------------------------------------------------------------------------------------- browser
def _browser():
    if not (os.path.exists(CHROMIUM) and os.path.exists(CHROMEDRIVER)):
        pytest.skip("system Chromium / chromedriver not installed (apt-get install chromium chromium-driver)")
    pytest.importorskip("selenium")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"  # Selenium Manager must never download a browser or driver
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1000",
              "--disable-extensions", "--no-first-run", "--disable-background-networking",
              "--disable-background-timer-throttling", "--disable-renderer-backgrounding"):
        opts.add_argument(a)
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def _js_until(drv, expr: str, timeout: float, what: str):
    t_end = time.monotonic() + timeout
    v = None
    while time.monotonic() < t_end:
        v = drv.execute_script(f"return {expr};")
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"{what}: not seen in {timeout:g} s (last {v!r}; page state "
                         f"{drv.execute_script('return JSON.stringify({s: rj.state, f: rj.frames, e: rj.errors.slice(-2)})')})")


def _canvas_lit(drv, cid: str) -> int:
    return drv.execute_script(f"""const c = document.getElementById('{cid}'), d = c.getContext('2d')
        .getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 16) if (d[i] + d[i+1] + d[i+2] > 60) n++; return n;""")


def _page_sees_frames_and_plot(drv) -> None:
    _js_until(drv, "rj.connected && rj.frames >= 2 && rj.estimates >= 2 && rj.statuses >= 2", 60, "first frames")
    f0, e0 = drv.execute_script("return [rj.frames, rj.estimates];")
    # updating: a new frame and a new estimate (at 9 Hz when the machine has time; the view's publisher runs at
    # nice 19 and, with every core busy, delivers a frame every few seconds: it drops data, as it should)
    _js_until(drv, f"rj.frames > {int(f0)} && rj.estimates > {int(e0)}", 30, "B-scan / plot updating")
    assert _canvas_lit(drv, "bscan") > 500 and _canvas_lit(drv, "plot") > 50


def test_console_in_a_browser_read_only_then_start_and_estop(tmp_path):
    """CI: the page updates; without the token Start is refused; with it Start moves the needle and E-stop stops
    the drives within the bound."""
    from retinject.rt.daemon.telemetry import read_run

    drv = None
    run = _Run(tmp_path, "--set", "control.auto_start=false")
    try:
        info = run.view_info()
        run.wait_state({"IDLE"}, 120)
        drv = _browser()
        drv.get(f"http://127.0.0.1:{info['console_port']}/")
        _page_sees_frames_and_plot(drv)
        assert drv.find_element("id", "estop").is_displayed()
        assert "read-only" in drv.find_element("id", "role").text
        drv.find_element("id", "b_start").click()
        _js_until(drv, "rj.errors.some(e => e.error.includes('read-only'))", 10, "read-only refusal")
        assert "refused" in drv.find_element("id", "reply").text
        time.sleep(0.5)
        st = run.status()
        assert st["state"] != "APPROACH" and st["last_refused"] is None, st  # nothing reached the controller
        drv.find_element("id", "token").send_keys(TOKEN)
        drv.find_element("id", "tokbtn").click()
        _js_until(drv, "rj.operator", 10, "operator role")
        if st["state"] != "IDLE":  # the busy machine faulted the waiting daemon (OVERRUN): the operator resets
            drv.find_element("id", "b_reset").click()
            run.wait_state({"IDLE"}, 60)
        drv.find_element("id", "b_start").click()
        _js_until(drv, "rj.replies.some(r => r.cmd === 'start' && r.ok)", 15, "start accepted")
        st = run.wait_state({"APPROACH", "INSERT"}, 20)
        t_wait = time.monotonic() + 10  # moving: the needle has speed
        while time.monotonic() < t_wait and not (st.get("v_insert_mm_s") or 0) > 0.05:
            st = run.status()
            time.sleep(0.05)
        assert st["v_insert_mm_s"] > 0.05, st
        t_click, t_click_wall = time.monotonic_ns(), time.time_ns()
        drv.find_element("id", "estop").click()
        _js_until(drv, "rj.state === 'ESTOP'", 10, "ESTOP on the page")
        _js_until(drv, "rj.replies.some(r => r.cmd === 'estop')", 10, "the daemon's answer to the e-stop")
        r = drv.execute_script("return rj.replies.filter(r => r.cmd === 'estop')[0];")
        page_ms = drv.execute_script("return rj.lastSent.wall_ms;") - t_click_wall / 1e6
        assert r["ok"] and r["state"] == "ESTOP", r
        time.sleep(1.0)
        s = run.stop()
    finally:
        if drv is not None:
            drv.quit()
        run.close()
    cyc = read_run(s["telemetry"])["/control/cycle"]
    from retinject.vocab.states import State

    est = np.nonzero(cyc["state"] == int(State.ESTOP))[0]
    assert len(est), s["states"]
    t_est = int(cyc["t_ns"][est[0]])
    i_rest = est[0] + np.nonzero(np.abs(cyc["v_meas_m_s"][est[0]:]) < 1e-6)[0][0]
    t_rest = int(cyc["t_ns"][i_rest])
    # from the moment the page sent it (its click handler; Selenium's own click dispatch, 0.2-0.3 s here under
    # load, is the test harness, not the console): the page's wall clock mapped onto the monotonic clock
    t_send = t_click + int(page_ms * 1e6)
    served_ms, rest_ms = (t_est - t_send) / 1e6, (t_rest - t_send) / 1e6
    print(f"e-stop from the page: ESTOP {served_ms:.0f} ms after the page sent it (the view had it after "
          f"{(r['t_recv_ns'] - t_send) / 1e6:.0f} ms, its round trip to the daemon {r['ms']} ms), drives at rest after "
          f"{rest_ms:.0f} ms; Selenium's click took {page_ms:.0f} ms to reach the page")
    # the bound of the operator-socket e-stop under load (docs/FAULTS.md socket_churn: 500 ms), plus the drives'
    # quick stop (v / quick_stop_decel: 0.3 mm/s at 10 mm/s^2 = 30 ms) with margin
    assert 0 < served_ms <= 500.0 and rest_ms <= 650.0, (served_ms, rest_ms)
    assert (t_est - t_click) / 1e6 <= 3000.0  # the harness's click included
    assert "OPERATOR_ESTOP" in " ".join(s["states"])


@pytest.mark.slow
def test_console_in_a_browser_whole_insertion_to_done_and_frame_latency(tmp_path):
    """Slow: with the token in the address, Start at p = 0.5 from the page, watch HOLD and DONE; the page's
    frame latency (estimate published -> frame drawn, echoed by the page) at 9 Hz."""
    drv = None
    run = _Run(tmp_path, "--set", "control.auto_start=false")
    try:
        info = run.view_info()
        run.wait_state({"IDLE"}, 120)
        drv = _browser()
        drv.get(f"http://127.0.0.1:{info['console_port']}/#token={TOKEN}")
        _page_sees_frames_and_plot(drv)
        _js_until(drv, "rj.operator", 10, "operator role")
        assert "token" not in drv.current_url  # taken out of the address bar
        import threading

        fox = {}
        th = threading.Thread(target=lambda: fox.update(zip(("chans", "counts", "last"),
                                                            _foxglove_session(info["foxglove_port"], 20.0))))
        th.start()  # a Foxglove client watches too
        p = drv.find_element("id", "pval")
        p.clear()
        p.send_keys("0.5")
        drv.find_element("id", "b_start").click()
        seen = set()
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end and "DONE" not in seen:
            seen.add(drv.execute_script("return rj.state;"))
            assert not seen & {"FAULT", "ESTOP"}, (seen, drv.execute_script("return rj.status.fault;"))
            time.sleep(0.05)
        assert {"HOLD", "DONE"} <= seen, seen
        t = drv.execute_script("return rj.status.timing;")
        th.join(60)
        s = run.stop()
    finally:
        if drv is not None:
            drv.quit()
        run.close()
    print(f"page frame latency: p50 {t['shown_p50_ms']} ms, max {t['shown_max_ms']} ms over the last {t['shown_n']} frames")
    rates = {k: v / 20.0 for k, v in fox["counts"].items()}
    print("foxglove rates (Hz) with the page open:", json.dumps({k: round(v, 2) for k, v in sorted(rates.items())}))
    # frames at 8.7 Hz, status at 20 Hz (view.status_hz), the transform at 1 Hz
    assert rates.get("/view/depth", 0) >= 6.0 and rates.get("/oct/tip_bscan", 0) >= 4.0, rates
    assert rates.get("/view/control", 0) >= 12.0 and rates.get("/scene/ilm", 0) >= 4.0 and rates.get("/tf", 0) >= 0.5, rates
    assert t["shown_n"] >= 20 and t["shown_p50_ms"] <= 100.0, t
    assert s["insertions"][0]["target_relative_depth"] == 0.5 and s["insertions"][0]["success"], s["insertions"]
