"""``retinject bench``: real-time figures of the whole daemon in simulation, with the machine's own floor.

Runs the daemon (world + perception + control processes, the shipped model, simulated drives on the test
bus) for ``--seconds`` of control loop: one insertion, then holding on the layer (no retraction), so that
perception and the simulated world keep loading the machine the whole time. Right after the control loop
ends, with world and perception still running (the same load), the C timer floor (clock_nanosleep loop,
SCHED_FIFO, pinned, mlockall: ``rt/daemon/baseline.py``) runs on the control CPU for the same duration.
The figures that count are the ratios to that floor.

``--soak MINUTES``: back-to-back simulated insertions in one daemon for that long (each: a new eye,
``sim.seed`` + its index, drawn anew with ``sim.randomize_eye``; auto start, auto retract, then ``reset``
through the operator command path). Prints every insertion's outcome and, per 5-minute window, the control
lateness percentiles against the floor measured beside the loop in the same window (``rt/daemon/soak.py``),
perception p99 and missed periods; per process RSS at start and end and its slope (MB/h), open file
descriptors, ring high-water marks, shared-memory bytes and the telemetry gap check. Exit status 0 only when
every target holds (every insertion succeeded, no fault, RSS slope <= 5 MB/h, fd counts constant, telemetry
gap-free, lateness p99.9 <= 2x the floor in every window).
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
    p.add_argument("--soak", type=float, default=None, metavar="MINUTES",
                   help="back-to-back insertions in one daemon for MINUTES (memory, descriptor and timing drift)")
    p.add_argument("--view", action="store_true",
                   help="with the live view on (view.*): its process's CPU and RSS are reported under 'view'")
    p.add_argument("--json", action="store_true", help="one JSON object on the last line")


def run(args) -> int:
    import resource

    from retinject.config import load_config
    from retinject.vocab.errors import UserError
    from retinject.rt.daemon.daemon import Daemon

    if args.soak is not None:
        return _soak(args)
    if not (1.0 <= args.seconds <= 3600.0):
        raise UserError("--seconds must be within 1 .. 3600")
    cfg = load_config(args.config)
    ov = {"control.auto_start": True, "control.auto_retract": False,
          "daemon.max_duration_s": args.seconds + 120.0}
    cfg = _with_bench_overrides(cfg, ov, args)
    from retinject.commands.run import check_view

    check_view(cfg)
    d = Daemon(cfg, run_dir=args.run_dir or "runs/bench", socket_path=args.socket, quiet=args.json,
               floor_seconds=0.0 if args.no_floor else args.seconds, bench_seconds=args.seconds)
    s = d.run()
    out = {k: s.get(k) for k in ("stop_reason", "duration_s", "control_cycles", "overruns", "control_lateness_us",
                                  "perception_ms", "frame_to_setpoint_ms", "frames", "startup_s", "telemetry_cycle_gaps",
                                  "telemetry", "processes", "view")}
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
        if out.get("view"):
            vw = out["view"]
            print(f"view process: CPU {vw.get('cpu_percent')} % of one core over {vw.get('wall_s')} s, RSS {vw.get('rss_mb')} MB, "
                  f"restarts {vw.get('restarts')}")
    print(json.dumps(out, default=str))
    sys.stdout.flush()
    return 0 if s.get("stop_reason") == "bench done" else 1


#: targets of the soak (issue 14): per process RSS slope, worst window's p99.9 ratio to the floor
SOAK_RSS_MB_PER_H = 5.0
SOAK_RATIO_P999 = 2.0


def _soak(args) -> int:
    from retinject.config import load_config
    from retinject.vocab.errors import UserError
    from retinject.rt.daemon.daemon import Daemon

    if not (0.5 <= args.soak <= 24 * 60):
        raise UserError(f"--soak {args.soak:g}: expected 0.5 .. 1440 minutes")
    cfg = load_config(args.config)
    ov = {"control.auto_start": True, "control.auto_retract": True, "daemon.keep_running": True,
          "sim.randomize_eye": True, "daemon.max_duration_s": 120.0}
    cfg = _with_bench_overrides(cfg, ov, args)
    d = Daemon(cfg, run_dir=args.run_dir or "runs/soak", socket_path=args.socket, quiet=args.json,
               keep_running=True, soak_seconds=args.soak * 60.0)
    s = d.run()
    out = soak_summary(s, args.soak)
    if not args.json:
        for i in out["insertions"]:
            e = i["final_error_um"]
            print(f"insertion {i['index']:3d} (eye {i['seed']}): {'ok  ' if i['success'] else 'FAIL'} final error "
                  f"{'n/a' if e is None else f'{e:.1f}'} um")
        for w in out["windows"]:
            L, F = w["lateness_us"], w["floor_us"] or {}
            print(f"window {w['t_min']:6.1f} min ({w['minutes']:.1f} min): lateness p99 {L['p99']} p99.9 {L['p999']} "
                  f"max {L['max']} us; floor p99 {F.get('p99')} p99.9 {F.get('p999')} us; ratio p99 {w['ratio_p99']} "
                  f"p99.9 {w['ratio_p999']}; perception p99 {w['perception_p99_ms']} ms; missed {w['overruns']}")
        print(f"RSS MB [start, end]: {out['rss_mb']}; slope MB/h: {out['rss_mb_per_h']}")
        print(f"open fds [start, end]: {out['fds']}; telemetry gap-free: {out['telemetry_gap_free']}; "
              f"faults: {len(out['faults'])}; targets met: {out['targets_met']}")
    print(json.dumps(out, default=str))
    sys.stdout.flush()
    return 0 if out["targets_met"] else 1


def soak_summary(s: dict, minutes: float) -> dict:
    """The soak's JSON object from the daemon summary (keys of issue 14 first) and the target checks."""
    sk = s.get("soak") or {}
    ins = [{"index": i.get("index"), "seed": i.get("seed"), "final_error_um": i.get("final_error_um"),
            "success": bool(i.get("success")), "final_relative_depth": i.get("final_relative_depth"),
            "target_relative_depth": i.get("target_relative_depth"), "duration_s": i.get("duration_s"),
            "faults": i.get("faults", [])} for i in s.get("insertions", [])]
    faults = [f for i in ins for f in i["faults"]]
    windows = [{"t_min": w["t_min"], "minutes": w["minutes"], "ratio_p99": w["ratio_p99"], "ratio_p999": w["ratio_p999"],
                "perception_p99_ms": w["perception_p99_ms"], "overruns": w["overruns"], "cycles": w["cycles"],
                "lateness_us": w["lateness_us"], "floor_us": w["floor_us"]} for w in sk.get("windows", [])]
    slopes = sk.get("rss_mb_per_h", {})
    checks = {
        "every_insertion_succeeded": bool(ins) and all(i["success"] for i in ins),
        "no_faults": not faults,
        "rss_slope_ok": bool(slopes) and all(v is not None and v <= SOAK_RSS_MB_PER_H for v in slopes.values()),
        "fds_constant": bool(sk.get("fds_constant")),
        "telemetry_gap_free": bool(sk.get("telemetry_gap_free")),
        "ratio_p999_ok": bool(windows) and all(w["ratio_p999"] is not None and w["ratio_p999"] <= SOAK_RATIO_P999
                                               for w in windows),
    }
    errs = [i["final_error_um"] for i in ins if i["final_error_um"] is not None]
    return {
        "minutes_requested": minutes, "minutes": sk.get("minutes"), "stop_reason": s.get("stop_reason"),
        "insertions": ins, "n_insertions": len(ins), "n_success": sum(i["success"] for i in ins),
        "final_error_um_mean": (sum(errs) / len(errs)) if errs else None,
        "faults": faults, "rss_mb_per_h": slopes, "rss_mb": sk.get("rss_mb"), "fds": sk.get("fds"),
        "fds_max": sk.get("fds_max"), "windows": windows, "lateness_us": sk.get("lateness_us"),
        "floor_us": sk.get("floor_us"), "floor": sk.get("floor_info"),
        "ring_high_water": sk.get("ring_high_water"), "ring_drops": sk.get("ring_drops"),
        "shm_bytes": sk.get("shm_bytes"), "telemetry_cycle_gaps": sk.get("cycle_gaps"),
        "telemetry_dropped": sk.get("telemetry_dropped"), "telemetry_gap_free": sk.get("telemetry_gap_free"),
        "cycles": sk.get("cycles"), "startup_s": s.get("startup_s"), "telemetry": s.get("telemetry"),
        "checks": checks, "targets_met": all(checks.values()),
    }


def _with_bench_overrides(cfg, ov: dict, args):
    """``cfg`` with the benchmark's own overrides ``ov``, ``--frame-rate``, ``--no-rt`` and then ``--set``."""
    from retinject.vocab.errors import UserError

    if args.frame_rate is not None:
        if not (1.0 <= args.frame_rate <= 100.0):
            raise UserError("--frame-rate must be within 1 .. 100 Hz")
        ov["sim.frame_period_ms"] = 1000.0 / args.frame_rate
    if args.no_rt:
        ov["daemon.rt"] = False
    if getattr(args, "view", False):
        ov["view.enabled"] = True
    cfg = cfg.with_overrides(ov)
    if args.set:
        cfg = cfg.with_overrides(args.set)
    return cfg
