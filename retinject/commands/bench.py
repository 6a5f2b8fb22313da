"""``retinject bench``: real-time figures of the whole daemon in simulation, with the machine's own floor.

Runs the daemon (world + perception + control processes, the shipped model, simulated drives on the test
bus) for ``--seconds`` of control loop: one insertion, then holding on the layer (no retraction), so that
perception and the simulated world keep loading the machine the whole time. Right after the control loop
ends, with world and perception still running (the same load), the C timer floor (clock_nanosleep loop,
SCHED_FIFO, pinned, mlockall: ``rt/daemon/baseline.py``) runs on the control CPU for the same duration.
The figures that count are the ratios to that floor.
"""
from __future__ import annotations

import json
import sys

HELP = "real-time figures of the whole daemon in simulation, with the machine's floor"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("--seconds", type=number(float, 1.0, 3600.0), default=300.0,
                   help="control-loop duration, 1..3600 (default 300 = 5 min)")
    p.add_argument("--frame-rate", type=number(float, 1.0, 100.0), default=None,
                   help="OCT frame rate in Hz, 1..100 (default: sim.frame_period_ms)")
    p.add_argument("--no-floor", action="store_true", help="skip the C timer floor")
    p.add_argument("--no-rt", action="store_true", help="no SCHED_FIFO / pinning / mlockall")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--config", type=nonempty("--config path"), help="TOML configuration (default: embedded simulation defaults)")
    p.add_argument("--run-dir", type=nonempty("--run-dir"), default=None)
    p.add_argument("--socket", type=nonempty("--socket path"), default=None)
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")


def run(args) -> int:
    import resource

    from retinject.config import load_config
    from retinject.errors import UserError
    from rt.daemon.daemon import Daemon

    if not (1.0 <= args.seconds <= 3600.0):
        raise UserError("--seconds must be within 1 .. 3600")
    cfg = load_config(args.config)
    ov = {"control.auto_start": True, "control.auto_retract": False,
          "daemon.max_duration_s": args.seconds + 120.0}
    if args.frame_rate is not None:
        if not (1.0 <= args.frame_rate <= 100.0):
            raise UserError("--frame-rate must be within 1 .. 100 Hz")
        ov["sim.frame_period_ms"] = 1000.0 / args.frame_rate
    if args.no_rt:
        ov["daemon.rt"] = False
    cfg = cfg.with_overrides(ov)
    if args.set:
        cfg = cfg.with_overrides(args.set)
    d = Daemon(cfg, run_dir=args.run_dir or "runs/bench", socket_path=args.socket, quiet=args.json,
               floor_seconds=0.0 if args.no_floor else args.seconds, bench_seconds=args.seconds)
    s = d.run()
    out = {k: s.get(k) for k in ("stop_reason", "duration_s", "control_cycles", "overruns", "control_lateness_us",
                                  "perception_ms", "frame_to_setpoint_ms", "frames", "startup_s", "telemetry_cycle_gaps",
                                  "telemetry", "processes")}
    out["frame_rate_hz"] = 1.0 / cfg.sim.frame_period
    out["children_max_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    fl = s.get("floor")
    out["floor"] = fl
    lat = s.get("control_lateness_us") or {}
    if fl and fl.get("available"):
        F = fl["lateness_us"]
        out["ratio_to_floor"] = {k: (round(lat[k] / F[k], 3) if lat.get(k) is not None and F.get(k) else None)
                                 for k in ("p50", "p99", "p999", "max")}
    if not args.json:
        L, P, Q = lat, out.get("perception_ms") or {}, out.get("frame_to_setpoint_ms") or {}
        print(f"control loop {cfg.control.rate_hz:g} Hz for {out['duration_s']} s: lateness p50 {L.get('p50')} "
              f"p99 {L.get('p99')} p99.9 {L.get('p999')} max {L.get('max')} us; missed periods {out['overruns']}")
        if fl and fl.get("available"):
            F = fl["lateness_us"]
            print(f"floor ({fl.get('tool')}): p50 {F.get('p50')} p99 {F.get('p99')} p99.9 {F.get('p999')} max "
                  f"{F.get('max')} us; late wake-ups {fl.get('late_wakeups')}; ratio {out.get('ratio_to_floor')}")
        print(f"perception (frame complete -> published) p50 {P.get('p50')} p99 {P.get('p99')} ms at "
              f"{out['frame_rate_hz']:.1f} Hz; frame -> first set-point p50 {Q.get('p50')} p99 {Q.get('p99')} ms")
        print(f"start-up {out['startup_s']} s; children max RSS {out['children_max_rss_mb']:.0f} MB")
    print(json.dumps(out, default=str))
    sys.stdout.flush()
    return 0 if s.get("stop_reason") == "bench done" else 1
