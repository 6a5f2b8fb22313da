"""Control step cost: supervisor + law + envelope + latency compensation + Ruckig, per cycle.

Runs whole simulated insertions (default eye, 500 Hz, 9 Hz estimates) and times every
``Controller.step`` with ``time.perf_counter_ns`` (gc disabled as in the control process); prints the
median / p99 / max in us, the allocation check, and with ``--compare`` the latency-compensation table
of ``rt.closed_loop``. ``--json``: one JSON object on the last line.

    .venv/bin/python benchmarks/bench_control.py [--trials 3] [--compare] [--json]
"""
from __future__ import annotations

import argparse
import gc
import json
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rt.closed_loop import compare, make_trial, sim_config  # noqa: E402
from rt.states import State  # noqa: E402


def time_steps(trials: int = 3, mc: bool = False):
    samples = []
    for seed in range(trials):
        cfg = sim_config({"control.motion_compensation": mc, "sim.randomize_eye": seed > 0, "pump.volume_ul": 20.0})
        lp = make_trial(cfg, 0.115, seed=seed)
        ctl = lp.controller
        raw = ctl.step
        buf = np.zeros(40 * 500 + 10, dtype=np.int64)
        n = [0]
        pc = time.perf_counter_ns

        def timed(now_ns, est, fb, cmd, out, raw=raw, buf=buf, n=n, pc=pc):
            t0 = pc()
            raw(now_ns, est, fb, cmd, out)
            buf[n[0]] = pc() - t0
            n[0] += 1

        ctl.step = timed
        gc.collect()
        gc.disable()
        try:
            r = lp.run(40.0, until_state=State.DONE, record=False)
        finally:
            gc.enable()
        samples.append(buf[: n[0]])
        if r.final_state != "DONE":
            print(f"warning: trial {seed} ended in {r.final_state} ({r.final_reason})", file=sys.stderr)
    us = np.concatenate(samples) / 1e3
    return us


def alloc_check(steps: int = 20000) -> tuple[int, int]:
    """(net growth, transient peak) in bytes over ``steps`` steady-state steps of a full closed loop's controller."""
    cfg = sim_config({"pump.volume_ul": 1000.0})  # long injection: steady state
    lp = make_trial(cfg, 0.115)
    lp.begin(200.0, record=False)
    lp.run_until(State.INJECT, 30.0)
    ctl = lp.controller
    est, fb, out = lp.est, lp.fb, lp.out
    for _ in range(500):
        lp.cycle()
    # replay the last inputs through the controller alone (the harness allocates, the controller must not)
    t0 = lp.clock.now_ns()
    gc.collect()
    tracemalloc.start()
    ctl.step(t0, est, fb, 0, out)
    before, _ = tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    dt = ctl.dt_ns
    for k in range(steps):
        t = t0 + (k + 1) * dt
        fb["t_ns"] = t
        ctl.step(t, est, fb, 0, out)
    after, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return after - before, peak - before


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--compare", action="store_true", help="also print the latency-compensation comparison")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if a.trials < 1:
        print("bench_control: --trials must be >= 1", file=sys.stderr)
        return 2
    res = {}
    for mc in (False, True):
        us = time_steps(a.trials, mc)
        key = "step_us_motion_comp" if mc else "step_us"
        res[key] = dict(n=int(us.size), median=float(np.median(us)), p99=float(np.percentile(us, 99)),
                        p999=float(np.percentile(us, 99.9)), max=float(us.max()))
        s = res[key]
        print(f"control step{' (motion compensation on)' if mc else ''}: n={s['n']} median {s['median']:.1f} us, "
              f"p99 {s['p99']:.1f} us, p99.9 {s['p999']:.1f} us, max {s['max']:.1f} us (targets: median <= 20, p99 <= 50)")
    g, pk = alloc_check()
    res["alloc"] = dict(growth_bytes=int(g), transient_peak_bytes=int(pk), steps=20000)
    print(f"allocation over 20000 steady-state steps: net growth {g} B, transient peak {pk} B")
    if a.compare:
        res["compare"] = compare()["summary"]
    if a.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
