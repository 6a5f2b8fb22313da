"""Control step cost: supervisor + law + envelope + latency compensation + Ruckig, per cycle.

Runs whole simulated insertions (default eye, 500 Hz, 9 Hz estimates) and times every
``Controller.step`` with ``time.perf_counter_ns`` (gc disabled as in the control process): inside the
lockstep harness (simulation in the same process: the pessimistic case for caches), and replayed alone
from the recorded inputs (the control process's situation), hot and with a 0.5 ms sleep between steps.
Prints the median / p99 / max in us, the allocation check, and with ``--compare`` the latency-compensation table
of ``retinject.harness.trials``. ``--json``: one JSON object on the last line.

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

from retinject.harness.trials import compare, make_trial, sim_config  # noqa: E402
from retinject.vocab.states import State  # noqa: E402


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

        def timed(now_ns, est, fb, cmd, out, *more, raw=raw, buf=buf, n=n, pc=pc):
            t0 = pc()
            raw(now_ns, est, fb, cmd, out, *more)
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


def replay_steps(trials: int = 2, sleep_s: float = 0.0):
    """Step cost with the controller alone: record a closed-loop trial's inputs (estimate, feedback,
    commands), then replay them through a fresh Controller, timing only ``step`` (the control process's
    situation: no simulation in the same process). ``sleep_s`` between steps lets caches cool as in a
    real fixed-rate loop."""
    from retinject.rt.control.controller import Controller
    from retinject.vocab.records import FEEDBACK_DTYPE, empty_command, empty_feedback
    from retinject.vocab.estimate import ESTIMATE_DTYPE, empty_estimate

    all_us = []
    for seed in range(trials):
        cfg = sim_config({"sim.randomize_eye": seed > 0, "pump.volume_ul": 20.0})
        lp = make_trial(cfg, 0.115, seed=seed)
        ctl = lp.controller
        raw = ctl.step
        n_max = 40 * 500 + 10
        fbs = np.zeros(n_max, FEEDBACK_DTYPE)
        ests = np.zeros(n_max, ESTIMATE_DTYPE)
        nows = np.zeros(n_max, np.int64)
        n = [0]

        def rec(now_ns, est, fb, cmd, out, *more):
            k = n[0]
            fbs[k] = fb
            ests[k] = est
            nows[k] = now_ns
            n[0] = k + 1
            raw(now_ns, est, fb, cmd, out, *more)

        ctl.step = rec
        lp.run(40.0, until_state=State.DONE, record=False)
        c2 = Controller.from_config(cfg, 115_000_000)
        est, fb, out = empty_estimate(), empty_feedback(), empty_command()
        us = np.zeros(n[0], np.int64)
        pc = time.perf_counter_ns
        gc.collect()
        gc.disable()
        try:
            last_seq = None
            for k in range(n[0]):
                if ests[k]["frame_seq"] != last_seq:
                    est[()] = ests[k]
                    last_seq = ests[k]["frame_seq"]
                fb[()] = fbs[k]
                now = int(nows[k])
                t0 = pc()
                c2.step(now, est, fb, 0, out)
                us[k] = pc() - t0
                if sleep_s:
                    time.sleep(sleep_s)
        finally:
            gc.enable()
        if c2.sup.state != State.DONE:
            print(f"warning: replay {seed} ended in {State(c2.sup.state).name}", file=sys.stderr)
        all_us.append(us)
    return np.concatenate(all_us) / 1e3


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
    for sleep_s, name in ((0.0, "step_us_replay"), (0.0005, "step_us_replay_sleep")):
        us = replay_steps(a.trials, sleep_s)
        s = res[name] = dict(n=int(us.size), median=float(np.median(us)), p99=float(np.percentile(us, 99)),
                             p999=float(np.percentile(us, 99.9)), max=float(us.max()))
        print(f"control step alone (replayed inputs{', 0.5 ms sleep between steps' if sleep_s else ''}): n={s['n']} "
              f"median {s['median']:.1f} us, p99 {s['p99']:.1f} us, p99.9 {s['p999']:.1f} us, max {s['max']:.1f} us")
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
