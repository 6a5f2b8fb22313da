"""``retinject leica-sim``: a simulated Leica EnFocus scanner on a TCP port (``drivers/sim/leica_scanner.py``).

Serves the simulator's B5-scans as the scanner's B-scan stream until Ctrl-C / SIGTERM (or ``--duration``,
``--frames``). With ``--follow SOCKET`` it follows a running daemon (its operator socket): the needle is where
that daemon's simulated drives put it (their ``axes`` shared-memory slot, as the daemon's own simulated
scanner reads it) and the simulator's ground truth goes into the daemon's ``truth`` slot, so that the run's
summary reports the outcome as with ``daemon.oct_source = sim``. Without it the needle stays at its start.
One eye per scanner process: a daemon's next insertion (``ctl reset``) gets no new eye from it.

SIGUSR1 damages the header of every B-scan from then on (the fault suite's bad-header fault mid-insertion).

Prints ``leica-sim ready: ...`` on stdout once it listens (tests wait for that line) with the
``leica.latency_ms`` to configure (half the frame period: its volumes go out when their render is done) and,
at exit, one JSON summary line.
"""
from __future__ import annotations

HELP = "a simulated Leica EnFocus scanner speaking its B-scan stream protocol"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("--port", type=number(int, 0, 65535), default=2000, help="TCP port (0: a free one, printed; default 2000)")
    p.add_argument("--host", type=nonempty("--host"), default="127.0.0.1",
                   help="address to bind (default 127.0.0.1; 0.0.0.0 serves other machines)")
    p.add_argument("--config", type=nonempty("--config path"), help="TOML configuration (scan, sim sections)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--follow", metavar="SOCKET", default=None,
                   help="operator socket of a running daemon: the needle follows its simulated drives")
    p.add_argument("--frames", type=number(int, 0, 10**9), default=0, help="stop after this many volumes (0 = no limit)")
    p.add_argument("--duration", type=number(float, 0.0, 1e6), default=0.0, help="stop after this many s (0 = no limit)")
    g = p.add_argument_group("faults")
    g.add_argument("--drop-every", type=number(int, 0, 10**6), default=0, help="leave out every n-th B-scan")
    g.add_argument("--bad-header-every", type=number(int, 0, 10**6), default=0,
                   help="damage the header of every n-th B-scan (label length, EXPECTEDBYTES, cut short, in turn)")
    g.add_argument("--slow-kbps", type=number(float, 0.0, 1e9), default=0.0, help="write at most this many kB/s")
    g.add_argument("--stall-after", type=number(float, 0.0, 1e6), default=0.0, help="stop sending after this many s ...")
    g.add_argument("--stall-s", type=number(float, 0.0, 1e6), default=0.0, help="... for this many s (connection kept)")
    g.add_argument("--disconnect-after", type=number(float, 0.0, 1e6), default=0.0,
                   help="close the client's connection this many s after it opened (once)")


class _Follower:
    """The daemon side of ``--follow``: finds the run's shared memory through the operator socket (a thread, so
    the serving loop never waits on it), then feeds the stage positions to the simulator and publishes the
    ground truth like the daemon's own OCT process does for ``daemon.oct_source = sim``."""

    def __init__(self, sock_path: str, src, clock) -> None:
        import threading

        import numpy as np

        from retinject.rt.daemon import channels as ch
        from retinject.rt.daemon.opclient import OperatorError, send_command

        # imported here, in the caller's thread: a broken import fails the command at start instead of killing
        # the watcher thread silently (the needle would then never move in the images)
        self._send_command, self._operator_error = send_command, OperatorError
        self.sock_path = sock_path
        self.src = src
        self.clock = clock
        self.ch = ch
        self.prefix = None
        self._attached = None
        self.axes = self.truth_slot = None
        self.axes_rec = np.zeros((), ch.AXES_DTYPE)
        self.truth = np.zeros((), ch.TRUTH_DTYPE)
        self.pos = np.zeros(3, np.float64)
        self.axes_ver = 0
        self.next_truth = 0
        self.last_seq = -1
        self.attaches = 0
        self.watch_error = None  # the first unexpected error of the watcher (reported once on stderr, kept trying)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._watch, daemon=True)
        self._t.start()

    def _watch(self) -> None:
        import sys

        while not self._stop.is_set():
            try:
                r = self._send_command(self.sock_path, "status", timeout=1.0)
                p = r.get("shm_prefix") if isinstance(r, dict) else None
                if p:
                    self.prefix = p
            except self._operator_error:  # no daemon (yet / any more): keep the needle where it is
                pass
            except Exception as e:  # noqa: BLE001 - never silently: a follower that cannot follow is a broken run
                if self.watch_error is None:
                    self.watch_error = f"{type(e).__name__}: {e}"
                    print(f"leica-sim: cannot follow the daemon at {self.sock_path}: {self.watch_error}",
                          file=sys.stderr, flush=True)
            self._stop.wait(0.5)

    def _attach(self, prefix: str) -> None:
        from retinject.rt.daemon.shm import SeqlockSlot

        self.close_slots()
        try:
            self.axes = SeqlockSlot(self.ch.AXES_DTYPE, name=f"{prefix}_axes", create=False)
            self.truth_slot = SeqlockSlot(self.ch.TRUTH_DTYPE, name=f"{prefix}_truth", create=False)
        except Exception:  # noqa: BLE001 - gone again: retry on the next status
            self.close_slots()
            return
        self._attached = prefix
        self.attaches += 1
        self.truth["min_rpe_margin_m"] = float("inf")
        self.truth["max_rel_depth"] = float("-inf")
        prev = self.truth.copy()
        if self.truth_slot.read(prev) > 0:  # a scanner before this one followed the run: go on from its extremes
            self.truth["min_rpe_margin_m"] = prev["min_rpe_margin_m"]
            self.truth["max_rel_depth"] = prev["max_rel_depth"]
        self.axes_ver = 0

    def close_slots(self) -> None:
        for s in (self.axes, self.truth_slot):
            if s is not None:
                try:
                    s.close()
                except Exception:  # noqa: BLE001
                    pass
        self.axes = self.truth_slot = None
        self._attached = None

    def tick(self) -> None:
        p = self.prefix
        if p and p != self._attached:
            self._attach(p)
        if self.axes is None:
            return
        ax = self.axes
        v = ax.version()
        if v != self.axes_ver and ax.read(self.axes_rec) > 0:
            self.axes_ver = v
            self.pos[:] = self.axes_rec["pos_m"][:3]
            self.src.record_tip(int(self.axes_rec["t_ns"]), self.pos)
        now = self.clock.now_ns()
        tr = self.truth
        g = self.src.last_truth()
        f = self.src.last_sim_frame
        if g is not None and f is not None and f.frame_seq != self.last_seq:
            self.last_seq = f.frame_seq
            tr["t_ns"] = f.t_acq_ns
            tr["frame_seq"] = f.frame_seq
            tr["tip_x_m"], tr["tip_y_m"], tr["tip_z_m"] = g.tip_xyz_m
            tr["ilm_z_m"], tr["rpe_z_m"], tr["rel_depth"] = g.ilm_z_m, g.rpe_z_m, g.rel_depth
            tr["punctured"] = g.punctured
            tr["phase"] = self.ch.PHASES.index(g.phase)
        if now >= self.next_truth:
            self.next_truth = now + 5_000_000
            tip, ilm_z, rpe_z = self.src.truth_at(now)
            margin = rpe_z - tip[2]
            if margin < tr["min_rpe_margin_m"]:
                tr["min_rpe_margin_m"] = margin
            rel = (tip[2] - ilm_z) / max(rpe_z - ilm_z, 1e-9)
            if rel > tr["max_rel_depth"]:
                tr["max_rel_depth"] = rel
            tr["axis_pos_m"] = self.pos
            self.truth_slot.write(tr)

    def close(self) -> None:
        self._stop.set()
        self.close_slots()


def run(args) -> int:
    import json
    import signal
    import threading

    from retinject.drivers.oct.sim_source import SimOctSource
    from retinject.drivers.sim.leica_scanner import LeicaScannerSim, ScannerFaults
    from retinject.config import load_config
    from retinject.vocab.clock import MonotonicClock
    from retinject.vocab.errors import UserError

    cfg = load_config(args.config, args.set)
    clock = MonotonicClock()
    src = SimOctSource.from_config(cfg, clock=clock)
    faults = ScannerFaults(drop_every=args.drop_every, bad_header_every=args.bad_header_every,
                           slow_kbps=args.slow_kbps, stall_after_s=args.stall_after, stall_s=args.stall_s,
                           disconnect_after_s=args.disconnect_after, exit_after_s=args.duration)
    follow = None
    try:
        srv = LeicaScannerSim(src, host=args.host, port=args.port, faults=faults, max_volumes=args.frames)
    except OSError as e:
        raise UserError(f"cannot listen on {args.host}:{args.port}: {e.strerror or e}") from None
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    def bad_headers_from_now(*_):  # the fault suite's "bad header" mid-insertion: every B-scan's header damaged
        faults.bad_header_every = 1

    signal.signal(signal.SIGUSR1, bad_headers_from_now)
    try:
        src.open()  # warm-up render (Numba kernels) before the clock starts
        if args.follow:
            follow = _Follower(args.follow, src, clock)
            srv.on_tick = follow.tick
        half = src.frame_period_ns / 2e6
        print(f"leica-sim ready: serving on {srv.host}:{srv.port}, a B5-scan every {src.frame_period_ns / 1e6:g} ms "
              f"({src.geom.n_slices} x {src.geom.n_rows} x {src.geom.n_ascans}); configure the client with "
              f"leica.latency_ms={half:g}" + (f"; following the daemon at {args.follow}" if args.follow else ""),
              flush=True)
        srv.serve(stop)
    finally:
        srv.close()
        src.close()
        out = srv.stats.as_dict()
        if follow is not None:
            out["daemon_attaches"] = follow.attaches
            if follow.watch_error is not None:
                out["follow_error"] = follow.watch_error
            follow.close()
        g = src.last_truth()
        if g is not None:
            out["last_truth"] = {"rel_depth": float(g.rel_depth), "phase": g.phase, "punctured": bool(g.punctured)}
        print(json.dumps(out), flush=True)
    return 0
