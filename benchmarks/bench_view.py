"""The live view's cost (issue 18): ``retinject bench --view`` with a browser page and a Foxglove client connected.

Runs ``retinject bench --view --seconds S --json`` (control loop, perception and the simulated world for S
seconds, then the C timer floor for as long), opens the console in the system Chromium (headless, Selenium)
and subscribes a Foxglove-protocol client (websockets) to every channel for the whole run; then, unless
``--no-baseline``, the same bench without the view. Prints both benches' lateness ratios to their own floors,
perception p99, the view process's CPU and RSS, the page's frame latency and the Foxglove message rates, and
one JSON object on the last line. Run it under the heavy-benchmark lock:

    flock /tmp/retinject-heavy.lock python benchmarks/bench_view.py --seconds 300
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _bench(seconds: float, view: bool, work: Path, tag: str, sets=()) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "retinject.cli", "bench", "--seconds", str(seconds), "--json", "--run-dir", str(work),
           "--socket", str(work / "op.sock"), "--set", f"can.channel=bv{os.getpid()}{tag}"]
    if view:
        cmd += ["--view", "--set", "view.foxglove_port=0", "--set", "view.console_port=0"]
    for kv in sets:
        cmd += ["--set", kv]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)


def _foxglove(port: int, stop: threading.Event, out: dict) -> None:
    from websockets.sync.client import connect

    counts, by_id = {}, {}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=2**24) as ws:
        t0 = time.monotonic()
        while not stop.is_set():
            try:
                m = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except Exception:
                break
            if isinstance(m, str):
                j = json.loads(m)
                if j["op"] == "advertise":
                    new = [c for c in j["channels"] if c["id"] not in by_id]
                    by_id.update({c["id"]: c for c in new})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]}
                                                                           for c in new]}))
            else:
                sub = struct.unpack_from("<I", m, 1)[0]
                t = by_id[sub]["topic"]
                counts[t] = counts.get(t, 0) + 1
        dt = time.monotonic() - t0
    out["rates_hz"] = {t: round(n / dt, 2) for t, n in sorted(counts.items())}


def _browser(port: int):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    os.environ["SE_OFFLINE"] = "true"
    o = webdriver.ChromeOptions()
    o.binary_location = "/usr/bin/chromium"
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1000",
              "--disable-extensions", "--no-first-run", "--disable-background-networking", "--no-proxy-server",
              "--disable-background-timer-throttling", "--disable-renderer-backgrounding"):
        o.add_argument(a)
    d = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=o)
    try:
        d.get(f"http://127.0.0.1:{port}/")
    except Exception:
        d.quit()
        raise
    return d


def _cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            x = f.read().rsplit(")", 1)[1].split()
        return (int(x[11]) + int(x[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return None


def _summary(out: str) -> dict:
    lines = [ln for ln in out.strip().splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=300.0)
    ap.add_argument("--no-baseline", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a configuration override for both benches (e.g. view.cpus=[1])")
    a = ap.parse_args()
    res = {"seconds": a.seconds, "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="bench-view-") as tmp:
        work = Path(tmp) / "view"
        work.mkdir()
        p = _bench(a.seconds, True, work, "v", a.set)
        drv, stop, fox, chrome_pids = None, threading.Event(), {}, []
        try:
            t_end = time.monotonic() + 600
            info = None
            while time.monotonic() < t_end and info is None and p.poll() is None:
                for f in glob.glob(str(work / "view-*.json")):
                    info = json.loads(Path(f).read_text())
                time.sleep(0.5)
            if info is None:
                o, e = p.communicate()
                raise SystemExit(f"the view did not come up: {e[-2000:]}\n{o[-3000:]}")
            for _ in range(30):  # the page (the view may have been restarted meanwhile: read its ports again)
                try:
                    drv = _browser(info["console_port"])
                    break
                except Exception as e:
                    print(f"bench_view: console {info} not answering yet: {str(e).splitlines()[0]}", file=sys.stderr)
                    time.sleep(1.0)
                    for f in glob.glob(str(work / "view-*.json")):
                        info = json.loads(Path(f).read_text())
            if drv is None:
                raise SystemExit("the console did not answer")
            th = threading.Thread(target=_foxglove, args=(info["foxglove_port"], stop, fox), daemon=True)
            th.start()
            cpu0, t0 = _cpu_s(info["pid"]), time.monotonic()
            timing = None
            while p.poll() is None:
                try:
                    timing = drv.execute_script("return rj.status && rj.status.timing;") or timing
                    cpu1, t1 = _cpu_s(info["pid"]), time.monotonic()
                except Exception:
                    break
                time.sleep(1.0)
            res["page_frames"] = drv.execute_script("return rj.frames;")
            res["page_timing"] = timing
            if cpu0 is not None and cpu1 is not None:
                res["view_cpu_percent_with_clients"] = round(100 * (cpu1 - cpu0) / (t1 - t0), 2)
        finally:
            stop.set()
            if drv is not None:
                drv.quit()
            out, err = p.communicate(timeout=900)
        s = _summary(out)
        res["bench_stderr_tail"] = err[-1500:]
        try:  # what ended the run, from its telemetry (the work directory goes away with this process)
            from retinject.rt.daemon.telemetry import read_run

            ev = read_run(s["telemetry"], topics={"/events"}).get("/events", [])
            res["view"] = {"faults": [e["text"] for e in ev if e.get("kind") == "fault"][:5]}
        except Exception as e:
            res["view"] = {"faults": f"telemetry not readable: {e}"}
        res["view"] |= {k: s.get(k) for k in ("ratio_to_floor", "control_lateness_us", "perception_ms", "overruns", "view",
                                             "stop_reason")} | {"floor": (s.get("floor") or {}).get("lateness_us")}
        res["foxglove"] = fox
        res["load_mid"] = os.getloadavg()
        if not a.no_baseline:
            w2 = Path(tmp) / "base"
            w2.mkdir()
            p2 = _bench(a.seconds, False, w2, "b", a.set)
            out2, _ = p2.communicate(timeout=3 * a.seconds + 600)
            s2 = _summary(out2)
            res["baseline"] = {k: s2.get(k) for k in ("ratio_to_floor", "control_lateness_us", "perception_ms", "overruns",
                                                      "stop_reason")} | {"floor": (s2.get("floor") or {}).get("lateness_us")}
        res["load_after"] = os.getloadavg()
    for k in ("view", "baseline"):
        if k in res:
            r = res[k]
            print(f"{k}: ratio to floor {r.get('ratio_to_floor')}; perception p99 {(r.get('perception_ms') or {}).get('p99')} ms; "
                  f"overruns {r.get('overruns')}")
    print(f"view process: {res['view'].get('view')}; with clients {res.get('view_cpu_percent_with_clients')} % CPU")
    print(f"page: {res.get('page_frames')} frames, timing {res.get('page_timing')}; foxglove {fox.get('rates_hz')}")
    print(json.dumps(res, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
