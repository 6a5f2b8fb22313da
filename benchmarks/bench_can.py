"""CAN driver benchmark: Cia402Master at 500 Hz with 3 simulated drives in another process on ``retinject_uds``.

Prints: start-up time to OPERATION ENABLED, the bus load, the master's own cost per cycle (wall and thread CPU
time, median / p99 / max), the loop's wake-up lateness on this machine (the floor the cost sits on), how often a
TPDO was late, and the test bus's one-way frame latency between two processes (receiver blocked in ``recv``,
sender's CLOCK_MONOTONIC in the frame). Last line: one JSON object.

    .venv/bin/python benchmarks/bench_can.py [--seconds 6] [--rt]

``--rt``: run the loop SCHED_FIFO 80 (as the control process does) when permitted. ``--message-path``: the
master's python-can path (``Message`` objects, as on SocketCAN/PEAK/Kvaser) instead of the test bus's raw port
(the cycle kernel reads and writes the sockets). Also printed: the drives' response-probe round trip. Targets (issue 5): master
median <= 50 us, p99 <= 150 us per cycle; start-up < 1 s. Numbers on a shared 2-core VM are noisy.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_RX = textwrap.dedent("""
    import sys, time, struct, can
    b = can.Bus(interface="retinject_uds", channel=sys.argv[1]); n = int(sys.argv[2])
    print("ready", flush=True)
    lat = []
    while len(lat) < n:
        m = b.recv(2.0)
        if m is None:
            break
        if m.arbitration_id == 0x7E5:
            lat.append(time.monotonic_ns() - struct.unpack("<q", m.data)[0])
    lat.sort()
    b.shutdown()
    print(lat[len(lat) // 2] / 1e3 if lat else -1, lat[int(len(lat) * 0.99)] / 1e3 if lat else -1, len(lat), flush=True)
""")


def stats(a) -> dict:
    a = np.asarray(a, float)
    return {"median": round(float(np.median(a)), 1), "p99": round(float(np.percentile(a, 99)), 1),
            "max": round(float(a.max()), 1)}


def latency(channel: str, n: int = 2000) -> dict:
    import can

    p = subprocess.Popen([sys.executable, "-c", _RX, channel, str(n)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    bus = can.Bus(interface="retinject_uds", channel=channel)
    time.sleep(0.1)
    msg = can.Message(arbitration_id=0x7E5, data=bytearray(8), is_extended_id=False)
    for _ in range(n):
        msg.data[:] = time.monotonic_ns().to_bytes(8, "little", signed=True)
        bus.send(msg)
        time.sleep(0.001)
    med, p99, got = p.stdout.readline().split()
    p.wait(10)
    bus.shutdown()
    return {"median_us": float(med), "p99_us": float(p99), "frames": int(got)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO 80 for the loop where permitted")
    ap.add_argument("--drive-poll-us", type=float, default=0.0, help="drive-sim --poll-us (0: wake on every frame)")
    ap.add_argument("--message-path", action="store_true",
                    help="python-can Message objects instead of the test bus's raw port (can.raw_port = false)")
    args = ap.parse_args()
    os.environ.setdefault("RETINJECT_CAN_DIR", tempfile.mkdtemp(prefix="retinject-can-bench-"))
    ch = f"bench{os.getpid()}"

    from retinject.drivers.can.cia402_master import Cia402Master
    from retinject.config import load_config

    drives = subprocess.Popen([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", ch, "--nodes", "1,2,3",
                               "--poll-us", str(args.drive_poll_us)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert drives.stdout.readline().startswith("drive-sim ready")
        cfg = load_config(overrides={"can.channel": ch, "can.raw_port": not args.message_path})
        m = Cia402Master(cfg)
        print(m.bus_load)
        m.configure()
        print(f"start-up to OPERATION ENABLED (3 drives): {m.startup_s * 1e3:.0f} ms")
        floor = np.zeros(300)  # before the first cycle: the drives' watchdogs are not armed yet
        for k in range(300):  # the cost of one trivial system call after a 2 ms sleep, for scale
            time.sleep(0.002)
            c0 = time.thread_time_ns()
            os.getppid()
            floor[k] = time.thread_time_ns() - c0
        m.activate()
        rt = "SCHED_OTHER"
        if args.rt:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
                rt = "SCHED_FIFO 80"
            except (PermissionError, OSError) as e:
                rt = f"SCHED_OTHER (SCHED_FIFO refused: {e})"
        import gc

        gc.collect()
        gc.freeze()
        gc.disable()
        v = np.array([0.3e-3, 0.1e-3, -0.2e-3])
        n = int(args.seconds * 500)
        wall, cpu, late, stale = np.zeros(n), np.zeros(n), np.zeros(n), 0
        resp = np.zeros(n)
        period = 2_000_000
        nxt = time.monotonic_ns() + period
        for k in range(n):
            dt = nxt - time.monotonic_ns()
            if dt > 0:
                time.sleep(dt * 1e-9)
            t_wake = time.monotonic_ns()
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            fb = m.cycle(v, t_wake)
            wall[k] = time.perf_counter_ns() - t0
            cpu[k] = time.thread_time_ns() - c0
            late[k] = t_wake - nxt
            stale += fb.fresh.max() > 0
            resp[k] = fb.response_ns.max()
            nxt += period
        gc.enable()
        if args.rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        ok, desc = fb.ok, fb.describe()
        final = m.shutdown()
    finally:
        drives.terminate()
        drives.wait(10)
    skip = min(100, n // 10)
    res = {
        "loop": rt, "cycles": n, "ok": bool(ok), "fault": desc, "final_states": final,
        "startup_ms": round(m.startup_s * 1e3, 1), "bus_load_pct": round(100 * m.bus_load.load, 1),
        "cycle_wall_us": stats(wall[skip:] / 1e3), "cycle_cpu_us": stats(cpu[skip:] / 1e3),
        "wake_late_us": stats(late[skip:] / 1e3), "tpdo_late_fraction": round(stale / n, 4),
        "syscall_after_sleep_cpu_us": stats(floor / 1e3), "drive_poll_us": args.drive_poll_us,
        "path": "python-can messages" if args.message_path else "raw port",
        "response_probe_ms": stats(resp[skip:][resp[skip:] > 0] / 1e6) if (resp[skip:] > 0).any() else None,
    }
    res["testbus_one_way_latency"] = latency(ch + "lat")
    print(f"master cycle ({rt}, {res['path']}): wall median {res['cycle_wall_us']['median']} us, p99 {res['cycle_wall_us']['p99']} us; "
          f"thread CPU median {res['cycle_cpu_us']['median']} us, p99 {res['cycle_cpu_us']['p99']} us "
          f"(target median <= 50, p99 <= 150)")
    print(f"scale: one trivial system call after a 2 ms sleep costs {res['syscall_after_sleep_cpu_us']['median']} us "
          f"(median); TPDO later than one period in {100 * res['tpdo_late_fraction']:.1f} % of cycles")
    print(f"loop wake-up lateness (machine floor): median {res['wake_late_us']['median']} us, "
          f"p99 {res['wake_late_us']['p99']} us, max {res['wake_late_us']['max']} us")
    if res["response_probe_ms"]:
        rp = res["response_probe_ms"]
        print(f"drive response probes (SDO round trip, read at the next cycle): median {rp['median']} ms, "
              f"p99 {rp['p99']} ms, max {rp['max']} ms (late above {load_config().can.max_response_ms} ms)")
    lat = res["testbus_one_way_latency"]
    print(f"test-bus one-way frame latency (process to process): median {lat['median_us']:.0f} us, "
          f"p99 {lat['p99_us']:.0f} us over {lat['frames']} frames")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
