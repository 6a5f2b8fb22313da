"""``retinject run``: the real-time daemon. With no ``--config``, a whole autonomous insertion in simulation."""
from __future__ import annotations

import json

HELP = "run the real-time daemon (no config: a whole simulated autonomous insertion)"

#: What the embedded-default run adds to the defaults: start by itself, retract by itself.
SIM_DEFAULTS = {"control.auto_start": True, "control.auto_retract": True}


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty

    p.add_argument("--config", type=nonempty("--config path"), help="TOML configuration (default: embedded simulation defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--no-rt", action="store_true", help="no SCHED_FIFO / pinning / mlockall (unprivileged use)")
    p.add_argument("--run-dir", type=nonempty("--run-dir"), help="where the MCAP telemetry goes (default daemon.run_dir)")
    p.add_argument("--socket", type=nonempty("--socket path"), help="operator socket path (default daemon.socket)")
    p.add_argument("--keep-running", action="store_true",
                   help="serve many insertions: after DONE/FAULT, 'ctl reset' then 'ctl start' (ends on SIGTERM/SIGINT)")
    p.add_argument("--view", action="store_true",
                   help="serve the live view: Foxglove ws://127.0.0.1:8765 and the browser console http://127.0.0.1:8080/ "
                        "(view.* keys; needs the 'view' extra)")
    p.add_argument("--json", action="store_true", help="print the run summary as one JSON object on the last line")


def _given(path: str) -> set[str]:
    """``section.key`` names the TOML file sets itself (it was validated by ``load_config`` already)."""
    import tomllib

    with open(path, "rb") as f:
        raw = tomllib.load(f)
    return {f"{s}.{k}" for s, t in raw.items() if isinstance(t, dict) for k in t}


def load(args):
    from retinject.config import load_config

    cfg = load_config(args.config)
    if args.config is None:
        cfg = cfg.with_overrides(SIM_DEFAULTS)
    elif getattr(args, "sim_defaults", False):  # ``retinject sim --config FILE``: still the self-starting insertion,
        given = _given(args.config)            # unless the file itself says otherwise
        cfg = cfg.with_overrides({k: v for k, v in SIM_DEFAULTS.items() if k not in given})
    if args.set:
        cfg = cfg.with_overrides(args.set)
    if getattr(args, "no_rt", False):
        cfg = cfg.with_overrides({"daemon.rt": False})
    if getattr(args, "keep_running", False):
        cfg = cfg.with_overrides({"daemon.keep_running": True})
    if getattr(args, "view", False):
        cfg = cfg.with_overrides({"view.enabled": True})
    return cfg


def check_view(cfg) -> None:
    """With ``view.enabled``: its packages must be installed (one line, before anything starts)."""
    if not cfg.view.enabled:
        return
    import importlib.util

    from retinject.vocab.errors import UserError

    need = [m for m, on in (("foxglove", cfg.view.foxglove), ("websockets", cfg.view.console), ("PIL", True)) if on]
    missing = [m for m in need if importlib.util.find_spec(m) is None]
    if missing:
        raise UserError(f"the live view needs {', '.join(missing)}: pip install 'retinject[view]'")


def print_summary(s: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(s, default=str))
        return
    def f(x, nd=1):
        return "n/a" if x is None else f"{x:.{nd}f}"
    print(f"stop: {s.get('stop_reason')}")
    if s.get("fault"):  # the first fault: reason, the state it hit, which drive and what its code means
        print(f"fault: {s['fault'].get('reason')} {s['fault'].get('message', '')}")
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
    from retinject.rt.daemon.daemon import Daemon

    import sys

    from retinject.config import missing_files
    from retinject.vocab.errors import UserError

    cfg = load(args)
    missing = missing_files(cfg)
    if missing:  # before any process, socket or telemetry file exists
        raise UserError("; ".join(missing))
    from retinject.drivers.oct.sources import source_class

    source_class(cfg.daemon.oct_source)  # an unknown or broken source: OctSourceError (a UserError) before anything starts
    check_view(cfg)
    if cfg.daemon.oct_source == "replay":
        from retinject.drivers.oct.recording import RecordingReader

        g = RecordingReader(cfg.daemon.replay_file).geom  # RecordingError (a UserError) for a bad file
        if tuple(g.shape) != tuple(cfg.scan_geometry().shape):
            raise UserError(f"daemon.replay_file {cfg.daemon.replay_file} holds scans of shape {tuple(g.shape)}, the "
                            f"configuration's scan is {tuple(cfg.scan_geometry().shape)}: set scan.* to the recording's")
    if not cfg.control.auto_start:
        sock = args.socket or cfg.daemon.socket
        print(f"retinject {getattr(args, 'command', 'run')}: control.auto_start is off: the insertion waits in IDLE for "
              f"'retinject ctl start --socket {sock}' (at most daemon.max_duration_s = {cfg.daemon.max_duration_s:g} s)",
              file=sys.stderr)
    d = Daemon(cfg, run_dir=args.run_dir, socket_path=args.socket, quiet=False)
    s = d.run()
    print_summary(s, args.json)
    ok = s.get("stop_reason") in ("done", "injected") or s.get("stop_reason", "").startswith("signal")
    if cfg.daemon.keep_running and s.get("insertions"):  # a serving daemon: every insertion that started must succeed
        ok = ok and all(i.get("success") for i in s["insertions"] if i.get("started"))
    return 0 if ok else 1
