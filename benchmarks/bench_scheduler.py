"""Benchmark: the Python fixed-rate loop against the machine's C timer floor, in the same run.

    .venv/bin/python benchmarks/bench_scheduler.py --seconds 60 --load          # figures for the report
    .venv/bin/python benchmarks/bench_scheduler.py --seconds 5 --json --no-rt   # unprivileged

The loop (a child process: pinned to --cpu, SCHED_FIFO --prio when root, mlockall, gc frozen) runs
retinject.rt.daemon.scheduler.FixedRateScheduler at --rate Hz doing the control process's shared-memory work per
cycle (one seqlock read of an estimate, one telemetry record into a ring, drained every 50 cycles).
The floor is benchmarks/cyclic_baseline.c (clock_nanosleep TIMER_ABSTIME, same CPU/priority/mlockall,
same lateness definition and skip policy), compiled with cc at run time, or cyclictest if cc is
missing. --load runs a busy process pinned to --load-cpu during both measurements. The two are
interleaved in --slices slices each (floor, py, py, floor, ...), so both see the same load over time;
compare ratios, not absolute numbers (a KVM guest: the host pauses vCPUs for milliseconds).
Output: a table, then one JSON object on the last line.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from retinject.vocab.clock import MonotonicClock  # noqa: E402
from retinject.rt.daemon.baseline import FloorTool, measure_floor, summarize_lateness  # noqa: E402
from retinject.rt.daemon.rtutil import apply_rt, freeze_gc, unfreeze_gc  # noqa: E402
from retinject.rt.daemon.scheduler import FixedRateScheduler  # noqa: E402
from retinject.rt.daemon.shm import Ring, SeqlockSlot  # noqa: E402
from retinject.rt.daemon.telemetry import CYCLE_DTYPE  # noqa: E402
from retinject.vocab.estimate import ESTIMATE_DTYPE, empty_estimate  # noqa: E402


def _python_loop(conn, seconds, rate_hz, cpu, prio, spin_us, rt):
    try:
        rep = apply_rt(cpu, prio if rt else None, lock_memory=rt, want_rt=rt)
        period = int(round(1e9 / rate_hz))
        n = int(seconds * rate_hz)
        slot = SeqlockSlot(ESTIMATE_DTYPE)
        slot.write(empty_estimate())
        ring = Ring(CYCLE_DTYPE, 1024)
        est = empty_estimate()
        buf = np.zeros(1024, CYCLE_DTYPE)
        s = FixedRateScheduler(period, MonotonicClock(), spin_ns=int(spin_us * 1000), history=n + 1)
        for _ in range(3):  # warm the code paths
            slot.read(est)
        rep.update(freeze_gc())
        s.start()
        for _ in range(n):
            c = s.wait()
            slot.read(est)
            r = ring.claim()
            if r is not None:
                r["cycle"] = c
                r["t_ns"] = s.deadline_ns
                r["lateness_ns"] = s.last_lateness_ns
                r["cost_ns"] = s.last_cost_ns
                ring.publish()
            if c % 50 == 49:
                ring.drain(buf)
            s.end_cycle()
        unfreeze_gc()
        st = s.stats()
        st["ring_drops"] = ring.drops
        st["_lateness_ns"] = s.recorded()[0].tobytes()
        slot.close(), slot.unlink(), ring.close(), ring.unlink()
        conn.send({"rt": rep, "stats": st})
    except BaseException as e:  # report to the parent, never hang it
        conn.send({"error": f"{type(e).__name__}: {e}"})


def _load(cpu):
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError:
        pass
    a = np.random.rand(120, 120)
    x = 0
    while True:  # mixed Python and numpy work: cache and memory traffic like perception
        for i in range(20000):
            x += i * i
        a = a @ a.T
        a /= np.abs(a).max()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="duration of each measurement (default 10)")
    p.add_argument("--rate", type=float, default=500.0, help="loop rate in Hz (default 500)")
    p.add_argument("--cpu", type=int, default=0, help="CPU of the loop (default 0)")
    p.add_argument("--prio", type=int, default=80, help="SCHED_FIFO priority (default 80)")
    p.add_argument("--spin-us", type=float, default=150.0, help="sleep until this long before the deadline, then spin")
    p.add_argument("--load", action="store_true", help="busy background process on --load-cpu during both runs")
    p.add_argument("--load-cpu", type=int, default=1)
    p.add_argument("--no-rt", action="store_true", help="no FIFO / pinning / mlockall (unprivileged)")
    p.add_argument("--no-baseline", action="store_true", help="skip the C floor")
    p.add_argument("--baseline", choices=("c", "cyclictest"), default="c", help="preferred floor tool")
    p.add_argument("--slices", type=int, default=4,
                   help="interleave floor and Python in this many slices each (ABBA order), so both see the same "
                        "load over time (default 4; 1 = one run each)")
    p.add_argument("--json", action="store_true", help="only the JSON line")
    a = p.parse_args(argv)
    if not (0.5 <= a.seconds <= 3600) or not (10 <= a.rate <= 5000):
        print("bench_scheduler: --seconds must be 0.5..3600 and --rate 10..5000", file=sys.stderr)
        return 2
    ctx = mp.get_context("fork")
    load = None
    if a.load:
        load = ctx.Process(target=_load, args=(a.load_cpu,), daemon=True)
        load.start()
        time.sleep(0.2)
    period_us = int(round(1e6 / a.rate))
    period_ns = period_us * 1000
    k = max(1, int(a.slices))
    dt = a.seconds / k
    py_lat, fl_lat, py_stats, rtrep = [], [], [], None
    floor_tool = None
    floor = {"available": False, "error": "skipped (--no-baseline)"}
    try:
        if not a.no_baseline:
            if a.baseline == "cyclictest" or not (floor_tool := FloorTool(period_us, None if a.no_rt else a.cpu,
                                                                             None if a.no_rt else a.prio)).available:
                if floor_tool is not None:
                    floor_tool.close()
                floor_tool = None
                floor = measure_floor(a.seconds, period_us, None if a.no_rt else a.cpu, None if a.no_rt else a.prio,
                                      prefer=a.baseline)
        order = []
        for i in range(k):
            order += (["floor", "py"] if i % 2 == 0 else ["py", "floor"])
        for what in order:
            if what == "floor":
                if floor_tool is not None:
                    lat = floor_tool.run(dt)
                    if lat is None:
                        floor = {"available": False, "error": floor_tool.error}
                        floor_tool.close()
                        floor_tool = None
                    else:
                        fl_lat.append(lat)
                continue
            rx, tx = ctx.Pipe(duplex=False)
            child = ctx.Process(target=_python_loop, args=(tx, dt, a.rate, a.cpu, a.prio, a.spin_us, not a.no_rt))
            child.start()
            res = rx.recv() if rx.poll(dt * 3 + 60) else {"error": "the loop process did not report"}
            child.join(10)
            if "error" in res:
                print(f"bench_scheduler: {res['error']}", file=sys.stderr)
                return 1
            rtrep = res["rt"]
            py_lat.append(np.frombuffer(res["stats"].pop("_lateness_ns"), np.int64))
            py_stats.append(res["stats"])
    finally:
        if load is not None:
            load.terminate()
            load.join(5)
        if floor_tool is not None:
            granted = floor_tool.granted
            floor_tool.close()
            if fl_lat:
                floor = {"available": True, "tool": "cyclic_baseline", "period_us": period_us, **granted,
                         **summarize_lateness(np.concatenate(fl_lat), period_ns)}
    lat = np.concatenate(py_lat)
    st = {"period_us": float(period_us), **summarize_lateness(lat, period_ns),
          "cost_us": {q: max(x["cost_us"][q] for x in py_stats) if q == "max" else
                      round(float(np.mean([x["cost_us"][q] for x in py_stats])), 3) for q in ("p50", "p99", "p999", "max")},
          "overruns": sum(x["overruns"] for x in py_stats), "ring_drops": sum(x["ring_drops"] for x in py_stats),
          # the scheduler's own counters (they include periods skipped after a long cycle, not only late wake-ups)
          "late_wakeups": sum(x["late_wakeups"] for x in py_stats),
          "missed_periods": sum(x["missed_periods"] for x in py_stats),
          "slices": k}
    res = {"rt": rtrep, "stats": st}
    st = res["stats"]
    out = {"rate_hz": a.rate, "seconds": a.seconds, "slices": k, "load": a.load, "rt": res["rt"], "python": st, "floor": floor}
    if floor.get("available") and "p99" in floor.get("lateness_us", {}):
        fl = floor["lateness_us"]
        out["ratio_to_floor"] = {k: round(st["lateness_us"][k] / fl[k], 3) if fl[k] > 0 else None
                                 for k in ("p50", "p99", "p999", "max")}
    if not a.json:
        print(f"500 Hz loop {a.seconds:g} s, load={'on CPU %d' % a.load_cpu if a.load else 'off'}; "
              f"policy {res['rt']['policy']} prio {res['rt']['priority']} affinity {res['rt']['affinity']} "
              f"mlockall {res['rt']['mlockall']}" + (f" warnings: {res['rt']['warnings']}" if res['rt']['warnings'] else ""))
        print(f"{'lateness [us]':<22}{'p50':>10}{'p99':>10}{'p99.9':>10}{'max':>12}{'late>1T':>9}{'missed':>8}")
        L = st["lateness_us"]
        print(f"{'python scheduler':<22}{L['p50']:>10.2f}{L['p99']:>10.2f}{L['p999']:>10.2f}{L['max']:>12.1f}"
              f"{st['late_wakeups']:>9}{st['missed_periods']:>8}")
        if floor.get("available"):
            F = floor["lateness_us"]
            print(f"{floor['tool'] + ' (floor)':<22}{F.get('p50', float('nan')):>10.2f}{F.get('p99', float('nan')):>10.2f}"
                  f"{F.get('p999', float('nan')):>10.2f}{F['max']:>12.1f}{floor.get('late_wakeups', -1):>9}"
                  f"{floor.get('missed_periods', -1):>8}")
        else:
            print(f"floor: not measured ({floor.get('error')})")
        C = st["cost_us"]
        print(f"cycle cost [us] (mean of slices' p50/p99, max of max): p50 {C['p50']:.2f} p99 {C['p99']:.2f} "
              f"max {C['max']:.1f}; overruns {st['overruns']}; "
              f"ring drops {st['ring_drops']}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
