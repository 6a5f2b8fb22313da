"""``retinject run``: the real-time daemon. With no ``--config``, a whole autonomous insertion in simulation."""
from __future__ import annotations

import json

HELP = "run the real-time daemon (no config: a whole simulated autonomous insertion)"

#: What the embedded-default run adds to the defaults: start by itself, retract by itself.
SIM_DEFAULTS = {"control.auto_start": True, "control.auto_retract": True}


def add_arguments(p) -> None:
    p.add_argument("--config", help="TOML configuration (default: embedded simulation defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--no-rt", action="store_true", help="no SCHED_FIFO / pinning / mlockall (unprivileged use)")
    p.add_argument("--run-dir", help="where the MCAP telemetry goes (default daemon.run_dir)")
    p.add_argument("--socket", help="operator socket path (default daemon.socket)")
    p.add_argument("--keep-running", action="store_true",
                   help="serve many insertions: after DONE/FAULT, 'ctl reset' then 'ctl start' (ends on SIGTERM/SIGINT)")
    p.add_argument("--json", action="store_true", help="print the run summary as one JSON object on the last line")


def load(args):
    from retinject.config import load_config

    cfg = load_config(args.config)
    if args.config is None:
        cfg = cfg.with_overrides(SIM_DEFAULTS)
    if args.set:
        cfg = cfg.with_overrides(args.set)
    if getattr(args, "no_rt", False):
        cfg = cfg.with_overrides({"daemon.rt": False})
    if getattr(args, "keep_running", False):
        cfg = cfg.with_overrides({"daemon.keep_running": True})
    return cfg


def print_summary(s: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(s, default=str))
        return
    def f(x, nd=1):
        return "n/a" if x is None else f"{x:.{nd}f}"
    print(f"stop: {s.get('stop_reason')}")
    print(f"final error to the target layer: {f(s.get('final_error_um'))} um "
          f"(target p = {s.get('target_relative_depth')}, reached {f(s.get('final_relative_depth'), 3)})")
    print(f"success: {s.get('success')}   RPE breached: {s.get('rpe_breached')}   "
          f"closest to RPE: {f(s.get('min_rpe_margin_um'))} um")
    lat = s.get("control_lateness_us") or {}
    per = s.get("perception_ms") or {}
    print(f"duration {f(s.get('duration_s'))} s, frames {s.get('frames')}, overruns {s.get('overruns')}; "
          f"perception p50/p99 {f(per.get('p50'))}/{f(per.get('p99'))} ms; control lateness p50/p99/max "
          f"{f(lat.get('p50'))}/{f(lat.get('p99'))}/{f(lat.get('max'))} us")
    print(f"telemetry: {s.get('telemetry')}")


def run(args) -> int:
    from rt.daemon.daemon import Daemon

    cfg = load(args)
    d = Daemon(cfg, run_dir=args.run_dir, socket_path=args.socket, quiet=False)
    s = d.run()
    print_summary(s, args.json)
    ok = s.get("stop_reason") in ("done", "injected") or s.get("stop_reason", "").startswith("signal")
    if cfg.daemon.keep_running and s.get("insertions"):  # a serving daemon: every insertion that started must succeed
        ok = ok and all(i.get("success") for i in s["insertions"] if i.get("started"))
    return 0 if ok else 1
