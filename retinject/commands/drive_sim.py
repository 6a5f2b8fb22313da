"""``retinject drive-sim``: simulated CiA 402 drives served on a CAN bus until Ctrl-C / SIGTERM.

Prints ``drive-sim ready: ...`` on stdout once the drives are on the bus (tests wait for that line) and, at
exit, one JSON summary line. Refuses (exit 2, nothing sent but an SDO probe on a silent bus) a bus on which a
device with one of its node ids is already heard (``retinject.drivers.can.drive_sim.nodes_in_use``). Faults are injected
from any process by SDO to object 0x2F00 of a drive (see ``drivers/can/drive_sim.py``).
"""
from __future__ import annotations

HELP = "simulated CiA 402 drives on a CAN bus"


#: longest --duration (s): about 11.6 days; a timer beyond that is a typo, and 1e300 overflows threading.Timer
MAX_DURATION_S = 1e6


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("--interface", type=nonempty("--interface"), default=None,
                   help="python-can interface (default: can.interface of the config)")
    p.add_argument("--channel", type=nonempty("--channel"), default=None,
                   help="python-can channel (default: can.channel of the config)")
    p.add_argument("--nodes", default=None, help="comma-separated node ids, e.g. 1,2,3 (default: can.nodes)")
    p.add_argument("--eds", type=nonempty("--eds path"), default=None,
                   help="EDS file of the drives (default: the shipped retinject_drive.eds)")
    p.add_argument("--config", type=nonempty("--config path"), help="TOML configuration (robot.counts_per_mm is used)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--poll-us", type=number(float, 0.0, 100000.0), default=500.0,
                   help="serve the bus every this many us, 0..100000 (0 = wake on every frame; see DriveSimRunner.run)")
    p.add_argument("--duration", type=number(float, 0.0, MAX_DURATION_S), default=0.0,
                   help=f"exit after this many seconds, 0..{MAX_DURATION_S:g} (0 = run until signalled)")


def _parse_nodes(text: str) -> list[int]:
    from retinject.vocab.errors import UserError

    try:
        nodes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--nodes {text!r}: expected comma-separated integers such as 1,2,3") from None
    if not nodes or any(not 1 <= n <= 127 for n in nodes) or len(set(nodes)) != len(nodes):
        raise UserError(f"--nodes {text!r}: expected distinct node ids in 1..127")
    return nodes


def run(args) -> int:
    import json
    import signal
    import threading

    import can

    from retinject.drivers.can.drive_sim import DriveSimRunner, SimDrive, nodes_in_use
    from retinject.config import load_config
    from retinject.vocab.errors import UserError

    cfg = load_config(args.config, args.set)
    interface = args.interface or cfg.can.interface
    channel = args.channel or cfg.can.channel
    nodes = _parse_nodes(args.nodes) if args.nodes else list(cfg.can.nodes)
    if not 0 <= args.poll_us <= 100000:
        raise UserError(f"--poll-us {args.poll_us}: expected 0..100000")
    if args.duration < 0:
        raise UserError(f"--duration {args.duration}: must be >= 0")
    try:
        drives = [SimDrive(n, args.eds, counts_per_mm=cfg.robot.counts_per_mm) for n in nodes]
    except ValueError as e:
        raise UserError(str(e)) from None
    try:
        bus = can.Bus(interface=interface, channel=channel, bitrate=cfg.can.bitrate)
    except Exception as e:  # noqa: BLE001 - python-can raises several kinds
        raise UserError(f"cannot open CAN interface {interface!r} channel {channel!r}: {e}") from None
    try:
        taken = nodes_in_use(bus, nodes, listen_s=max(0.3, 3e-3 * cfg.can.heartbeat_producer_ms))
    except Exception as e:  # noqa: BLE001 - a broken interface: say so, never join blind
        bus.shutdown()
        raise UserError(f"cannot listen on CAN interface {interface!r} channel {channel!r}: {e}") from None
    if taken:
        bus.shutdown()
        what = "; ".join(f"node {n}: {why}" for n, why in sorted(taken.items()))
        raise UserError(f"node id(s) {sorted(taken)} already on the bus {interface} {channel} ({what}): another "
                        "drive-sim, a daemon's simulated drives or real drives serve them; refusing to join with the "
                        "same node ids (choose other --nodes or another --channel)")
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    runner = DriveSimRunner(bus, drives)
    print(f"drive-sim ready: nodes {nodes} on {interface} {channel}", flush=True)
    timer = None
    if args.duration > 0:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    try:
        runner.run(stop, poll_period_s=args.poll_us * 1e-6)
    finally:
        if timer is not None:
            timer.cancel()
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()
    print(json.dumps({"nodes": nodes, "frames_in": runner.frames_in, "send_errors": runner.send_errors,
                      "states": {d.node_id: d.state.name for d in drives},
                      "positions_counts": {d.node_id: round(d.position_counts, 1) for d in drives}}))
    return 0
