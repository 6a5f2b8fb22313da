"""The daemon (supervising parent): start-up and shutdown order, operator commands, health, telemetry.

Process layout (DESIGN.md sec. 4)::

    parent (this; unpinned, normal priority)
      |- drives      simulated CiA 402 drives on the CAN bus (simulation only)
      |- world       simulated eye + OCT scanner, needle placed by the drives (simulation only)
      |- perception  core daemon.perception_cpu: frame -> segmentation -> geometry -> estimate
      '- control     core daemon.control_cpu, SCHED_FIFO: feedback -> Controller -> CAN set-points

Start-up order: operator socket, shared memory -> all four processes start together and warm up (imports,
Numba kernels - compiled when the cache is cold -, the model) -> drives answering on the bus, world (frames
flow) and perception (warmed up) READY -> the *go* slot: only now the control process configures the drives
to OPERATION ENABLED (arming their heartbeat consumer and, with the first SYNC, their SYNC watchdog) and runs
its loop -> READY (sd_notify). No watchdog is armed and no drive enabled while a process still compiles. Shutdown: the controller brings the needle to rest (jerk-limited) and leaves the
drives disabled, then perception and world exit; telemetry is drained to the end and the MCAP file closed;
shared memory is unlinked. SIGTERM / SIGINT: the same controlled stop, exit status 0.

The parent loop (~50 Hz) drains the telemetry rings to MCAP, answers the operator socket, runs the pump
driver on the controller's pump command, watches the children (a dead or silent child stops the run with a
recorded reason), prints progress on a terminal, and ends the run when the insertion is done, failed, or
exceeded ``daemon.max_duration_s``.
"""
from __future__ import annotations

import json
import logging
import math
import multiprocessing as mp
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

from rt.states import Command, Reason, State

log = logging.getLogger("retinject.daemon")

_CMD = {"start": Command.START, "pause": Command.PAUSE, "resume": Command.RESUME, "stop": Command.STOP,
        "retract": Command.RETRACT, "estop": Command.ESTOP, "inject": Command.INJECT}
_TERMINAL = {int(State.DONE), int(State.FAULT), int(State.ESTOP), int(State.STOPPED)}
_HOLDING = {int(State.HOLD), int(State.INJECT), int(State.INJECTED)}
PERCEPTION_SILENCE_S = 2.0  # a child that has not beaten its heart for this long is declared dead


def _percentiles(x, qs=(50, 99)) -> dict:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {f"p{q}".replace(".", ""): None for q in qs}
    return {f"p{q}".replace(".", ""): float(np.percentile(x, q)) for q in qs}


class Daemon:
    """One run of the real-time system. ``run()`` returns the summary dict."""

    def __init__(self, cfg, *, run_dir: str | None = None, fault_plan: list | None = None, progress: bool | None = None,
                 socket_path: str | None = None, quiet: bool = False, floor_seconds: float = 0.0,
                 bench_seconds: float = 0.0) -> None:
        from rt.daemon.faults import validate_plan

        self.cfg = cfg
        self.geom = cfg.scan_geometry()
        self.fault_plan = validate_plan(fault_plan or [])
        self.run_dir = Path(run_dir or cfg.daemon.run_dir)
        self.socket_path = socket_path or cfg.daemon.socket
        self.progress = sys.stderr.isatty() if progress is None else progress
        self.quiet = quiet
        self.events: list[dict] = []
        self.faults: list[dict] = []  # every fault the controller entered, with its facts (rt.daemon.faultinfo)
        self.stop_reason = ""
        self._signal = 0
        self.summary: dict = {}
        self.truth_last = None
        self.hold_truths = []
        self.floor_seconds = float(floor_seconds)
        self.bench_seconds = float(bench_seconds)
        self.floor: dict | None = None
        self.ch = None
        self.tw = None

    # ------------------------------------------------------------------ helpers
    def _event(self, kind: str, text: str, t_ns: int | None = None, **kw) -> None:
        t = time.monotonic_ns() if t_ns is None else t_ns
        if kind in ("fault", "signal") and "state" not in kw and getattr(self, "_status_rec", None) is not None:
            st = int(self._status_rec["state"])  # the supervisor state the fault hit
            kw["state"] = State(st).name if st in State._value2member_map_ else str(st)
            text = f"{text} (in {kw['state']})"
        ev = {"t_ns": t, "kind": kind, "text": text, **kw}
        self.events.append(ev)
        if self.tw is not None:
            self.tw.write_event(t, kind, text, state=kw.get("state"), reason=kw.get("reason"))
        if not self.quiet and kind in ("fault", "process", "signal", "operator", "error", "stop"):
            print(f"retinject: {kind}: {text}", file=sys.stderr, flush=True)

    def _send(self, cmd: Command, reason: Reason = Reason.NONE) -> None:
        """The daemon's own command (a stop for a signal, a time limit, a dead child) with its reason."""
        self._link.submit(int(cmd), int(reason), origin="daemon")

    def _on_command_result(self, it) -> None:
        r = it.result or {}
        verdict = "accepted" if r.get("ok") else f"refused: {r.get('error')}"
        self._event("operator" if it.origin == "operator" else "info",
                    f"{it.origin} command {Command(it.cmd).name.lower()}: {verdict}", state=r.get("state"))

    def _read_health(self) -> dict:
        from rt.daemon.channels import HEALTH_DTYPE

        out = {}
        rec = np.zeros((), HEALTH_DTYPE)
        for n, slot in self.ch.health.items():
            slot.read(rec)
            out[n] = {"stage": int(rec["stage"]), "t_ns": int(rec["t_ns"]), "count": int(rec["count"]),
                      "error": rec["error"][()].decode("utf-8", "replace"), "info": rec["info"][()].decode("utf-8", "replace")}
        return out

    def _read_fault(self) -> dict | None:
        """The newest fault the control process recorded (``rt.daemon.faultinfo.facts`` + ``message``), or None;
        every new one is kept in ``self.faults``."""
        from rt.daemon import faultinfo
        from rt.daemon.channels import FAULT_DTYPE

        rec = np.zeros((), FAULT_DTYPE)
        if self.ch is None or self.ch.fault.read(rec) <= 0:
            return self.faults[-1] if self.faults else None
        if not self.faults or self.faults[-1]["seq"] != int(rec["seq"]):
            f = faultinfo.facts(rec, list(self.cfg.can.nodes))
            f["seq"] = int(rec["seq"])
            f["message"] = faultinfo.message(f)
            self.faults.append(f)
        return self.faults[-1]

    @staticmethod
    def _fault_brief(f: dict | None) -> dict | None:
        if f is None:
            return None
        return {k: f[k] for k in ("reason", "state", "drive", "emcy", "message") if k in f}

    def _operator(self, req: dict):
        """One operator request: ``status`` at once; a command goes to the controller and is answered with its
        verdict (``rt.daemon.oplink``): ``{"ok": true, "accepted": true, "from_state", "state", "reason"}`` or
        ``{"ok": false, "accepted": false, "refusal", "state", "error"}``."""
        from rt.daemon.operator import Pending

        cmd = req.get("cmd")
        if cmd == "status":
            return self._status()
        if not self._ready:
            return {"ok": False, "accepted": False, "refusal": "STARTING", "state": "INIT",
                    "error": f"{cmd} refused: the daemon is starting (its processes are not ready yet)"}
        link = self._link
        it = link.submit(int(_CMD[cmd]))
        if it.result is not None:
            return it.result

        def check():
            link.service()
            return it.result

        return Pending(check, timeout_s=link.ack_timeout_s + 0.5,
                       timeout_error=f"{cmd}: no answer from the control process in time")

    def _status(self) -> dict:
        """The operator's view; a value not (yet) measured is ``None``, never 0.0: before the control loop runs
        every figure, travel before the tip reached the ILM, the pump's volume while it is not connected."""
        from rt.control.records import CF_CONTACTED, PumpState

        r = self._status_rec
        st = int(r["state"])
        running = self._status_ver > 0
        fin = lambda x, k=1.0: float(x) * k if running and math.isfinite(float(x)) else None  # noqa: E731
        pst = int(self._pump_rec["state"])
        link = getattr(self, "_link", None)
        return {
            "state": State(st).name,
            "reason": Reason(int(r["reason"])).name if int(r["reason"]) in Reason._value2member_map_ else int(r["reason"]),
            "v_insert_mm_s": fin(r["v_insert_m_s"], 1e3),
            "pred_rel_depth": fin(r["pred_rel_depth"]),
            "pred_dist_um": fin(r["pred_dist_m"], 1e6),
            "travel_um": fin(r["travel_m"], 1e6) if int(r["flags"]) & CF_CONTACTED else None,
            "estimate_age_ms": float(r["est_age_ns"]) / 1e6 if running and int(r["est_age_ns"]) >= 0 else None,
            "refused": Command(int(r["refused_cmd"])).name if int(r["refused_cmd"]) else None,
            "last_refused": None if link is None else link.last_refused,
            "frames": int(self._frames),
            "pump": {"state": PumpState(pst).name if pst in PumpState._value2member_map_ else pst,
                     "volume_ul": None if pst == int(PumpState.UNKNOWN) or not math.isfinite(float(self._pump_rec["volume_ul"]))
                     else float(self._pump_rec["volume_ul"])},
            # the newest fault: reason, the state it hit, which drive (node, axis), its code and what it means
            "fault": self._fault_brief(self._read_fault()) if int(r["reason"]) >= 32 else None,
        }

    # ------------------------------------------------------------------ run
    def run(self) -> dict:
        from drivers.pump import PumpService
        from rt.control.records import PumpState, empty_command
        from rt.daemon import channels as chn
        from rt.daemon.operator import OperatorServer
        from rt.daemon.sdnotify import SdNotifier
        from rt.daemon.telemetry import TelemetryWriter

        cfg = self.cfg
        self.tw = None
        self.sd = SdNotifier()
        t_begin = time.monotonic_ns()
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:  # before anything starts: one line for the operator, exit 2
            from retinject.errors import UserError

            raise UserError(f"telemetry directory {self.run_dir} cannot be created: {e.strerror or e}") from None
        stamp = time.strftime("%Y%m%d-%H%M%S")
        self.mcap_path = self.run_dir / f"run-{stamp}-{os.getpid()}.mcap"
        # the operator socket first: a second daemon on the same socket must fail before touching the bus
        self._status_rec = empty_command()
        from rt.control.records import PumpState as _PS

        self._pump_rec = np.zeros((), chn.PUMP_DTYPE)
        self._pump_rec["state"] = int(_PS.UNKNOWN)
        self._frames = 0
        self._status_ver = 0
        label_shape = self._label_shape()
        srv = OperatorServer(self.socket_path, self._operator)
        self._srv = srv  # answered during start-up too (status; commands refused until READY)
        self._ready = False
        if cfg.daemon.sim_drives:  # a busy bus refuses the start before anything exists: no telemetry file, no summary
            try:
                self._refuse_busy_bus()
            except BaseException:
                srv.close()
                raise
        spec = chn.Channels.new_spec(self.geom, label_shape, cfg.control.rate_hz, 1.0 / cfg.sim.frame_period)
        self.ch = chn.Channels(spec, create=True)
        from rt.daemon.oplink import CommandLink

        self._link = CommandLink(self.ch.opcmd, self.ch.opack, on_result=self._on_command_result)
        self._status_ver = 0
        procs: dict[str, mp.Process] = {}
        old_handlers = {}
        try:
            self.tw = TelemetryWriter(self.mcap_path, flush_interval_s=0.5,
                                      metadata={"config": json.dumps(cfg.as_dict()), "fault_plan": json.dumps(self.fault_plan)})
            from rt.daemon.telemetry import RingDrain

            drain = RingDrain(self.tw, {"/control/cycle": (self.ch.cycle_ring, "t_ns"),
                                        "/perception/frame": (self.ch.perc_ring, "t_acq_ns"),
                                        "/sim/truth": (self.ch.truth_ring, "t_ns")})
            for s in (signal.SIGTERM, signal.SIGINT):
                old_handlers[s] = signal.signal(s, self._on_signal)
            pump = PumpService.from_config(cfg)
            pump.configure()
            if pump.state == PumpState.FAULT:
                self._event("fault", f"pump: {pump.error}", reason="PUMP_FAULT")
            # one thread per process: no BLAS/OpenMP pools competing with the pinned loops, and no thread
            # stacks for mlockall to pin
            for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            ctx = mp.get_context("spawn")
            from rt.daemon.control_proc import run_control
            from rt.daemon.drives_proc import run_drives
            from rt.daemon.perception_proc import run_perception
            from rt.daemon.world_proc import run_world

            raw = cfg.as_dict()
            from rt.daemon.replay_proc import run_replay

            targets = {"drives": run_drives, "world": run_world if cfg.daemon.oct_source == "sim" else run_replay,
                       "perception": run_perception, "control": run_control}
            t_ready = {}

            def start(name):
                p = ctx.Process(target=targets[name], args=(raw, spec, self.fault_plan), name=f"retinject-{name}",
                                daemon=False)
                # children start with SIGINT ignored (an ignored signal survives exec, and Python then installs
                # no KeyboardInterrupt handler): Ctrl-C goes to the whole process group, the parent decides
                h = signal.signal(signal.SIGINT, signal.SIG_IGN)
                try:
                    p.start()
                finally:
                    signal.signal(signal.SIGINT, h)
                procs[name] = p
                self._event("process", f"{name} started (pid {p.pid})")

            # every process starts together (imports, Numba kernels and model warm-up in parallel); the control
            # process warms up, then waits for the go: it configures and enables the drives (which arms their
            # heartbeat and SYNC watchdogs) only when every process that feeds it is warm (issue 14)
            for name in ("drives", "world", "perception", "control"):
                if name != "drives" or cfg.daemon.sim_drives:
                    start(name)
            self._startup_drain = drain
            for name in ("drives", "world", "perception"):
                if name not in procs:
                    continue
                if not self._wait_ready(name, procs, timeout_s=cfg.daemon.startup_timeout_s):
                    raise RuntimeError(self.stop_reason or f"{name} process did not become ready")
                t_ready[name] = (time.monotonic_ns() - t_begin) / 1e9
            go = np.zeros((), chn.GO_DTYPE)
            go["go"], go["t_ns"] = 1, time.monotonic_ns()
            self.ch.go.write(go)
            self._event("info", f"drives, world and perception warm after {(time.monotonic_ns() - t_begin) / 1e9:.2f} s: "
                                "control enables the drives")
            if not self._wait_ready("control", procs, timeout_s=cfg.daemon.startup_timeout_s):
                raise RuntimeError(self.stop_reason or "control process did not become ready")
            t_ready["control"] = (time.monotonic_ns() - t_begin) / 1e9
            health = self._read_health()
            for name, h in health.items():
                if name in procs:
                    self._event("process", f"{name} ready: {h['info']}")
            self.startup_s = (time.monotonic_ns() - t_begin) / 1e9
            self._ready = True
            self.sd.ready(f"ready in {self.startup_s:.2f} s")
            self._event("info", f"ready in {self.startup_s:.2f} s")
            self._loop(procs, drain, pump, srv, t_begin)
        except Exception as e:
            self.stop_reason = self.stop_reason or f"{type(e).__name__}: {e}"
            self._event("error", self.stop_reason)
            if os.environ.get("RETINJECT_DEBUG"):
                raise
        finally:
            self._shutdown(procs, srv)
            for s, h in old_handlers.items():
                signal.signal(s, h)
        return self.summary

    def _label_shape(self):
        """Loads the model once here too: a missing/corrupt/wrong-size model fails before anything starts."""
        from rt.segmenter import Segmenter

        seg = Segmenter.from_config(self.cfg)
        shp = tuple(int(x) for x in seg.label_shape)
        del seg
        return shp

    def _refuse_busy_bus(self, listen_s: float = 0.25) -> None:
        """Before starting simulated drives: the bus must be silent (no other daemon's drives or master on it),
        else a second set of drives with the same node ids would disturb the running system."""
        import can

        from retinject.errors import UserError

        c = self.cfg.can
        try:
            bus = can.Bus(interface=c.interface, channel=c.channel, bitrate=c.bitrate)
        except Exception as e:  # python-can raises many kinds for a missing adapter
            raise UserError(f"CAN bus {c.interface}:{c.channel} cannot be opened: {e}") from None
        try:
            t_end = time.monotonic() + listen_s
            while time.monotonic() < t_end:
                m = bus.recv(0.05)
                if m is not None and not m.is_error_frame:
                    raise UserError(f"CAN bus {c.interface}:{c.channel} is in use (frame 0x{m.arbitration_id:03X} heard): "
                                    "another daemon or drives are on it; refusing to start simulated drives")
        finally:
            bus.shutdown()

    def _on_signal(self, signum, frame) -> None:
        self._signal = signum

    def _wait_ready(self, name: str, procs, timeout_s: float) -> bool:
        from rt.daemon.channels import STAGE_FAILED, STAGE_READY

        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            h = self._read_health()[name]
            if h["stage"] >= STAGE_READY and h["stage"] != STAGE_FAILED:
                return True
            if h["stage"] == STAGE_FAILED or not procs[name].is_alive():
                self.stop_reason = f"{name} process failed at start-up: {h['error'] or 'exit code %s' % procs[name].exitcode}"
                return False
            if self._signal:
                self.stop_reason = f"signal {signal.Signals(self._signal).name} during start-up"
                return False
            if getattr(self, "_startup_drain", None) is not None:
                self._startup_drain.drain_once()  # control may already be cycling: its ring must not overflow
            if getattr(self, "_srv", None) is not None:
                self._srv.poll(0.0)
            time.sleep(0.02)
        h = self._read_health()[name]
        doing = f" (it said: {h['info'][:120]})" if h["info"] else ""
        self.stop_reason = (f"{name} process not ready after {timeout_s:.0f} s{doing}; drives not enabled. A cold Numba "
                            "cache compiles for a minute or more on 2 cores: run `retinject warmup` once, or raise "
                            "daemon.startup_timeout_s")
        return False

    def _loop(self, procs, drain, pump, srv, t_begin) -> None:
        from rt.daemon.channels import STAGE_FAILED, TRUTH_DTYPE, labels_dtype

        cfg = self.cfg
        t_limit = time.monotonic_ns() + int(cfg.daemon.max_duration_s * 1e9)
        truth = np.zeros((), TRUTH_DTYPE)
        last_state = -1
        last_reason = -1
        stop_sent_ns = 0
        done_ns = 0
        last_wd = 0
        last_progress = 0
        self.hold_truths: list[tuple] = []
        self.truth_last = None
        labels_buf = np.zeros((), labels_dtype(self.ch.spec.label_shape))
        frame_buf = None
        last_label_ver = 0
        while True:
            now = time.monotonic_ns()
            self._status_ver = max(self._status_ver, self.ch.status.read(self._status_rec))
            self._link.service()
            srv.poll(0.0)
            st = int(self._status_rec["state"])
            rs = int(self._status_rec["reason"])
            if st != last_state or rs != last_reason:
                self._state_event(st, rs)
                last_state, last_reason = st, rs
            # pump: follow the controller's level
            pst, vol = pump.service(int(self._status_rec["pump_cmd"]))
            if int(pst) != int(self._pump_rec["state"]) or abs(vol - float(self._pump_rec["volume_ul"])) > 1e-6:
                self._pump_rec["state"] = int(pst)
                self._pump_rec["volume_ul"] = vol
                self._pump_rec["t_ns"] = now
                self.ch.pump.write(self._pump_rec)
                if pump.error and int(pst) == 4:
                    self._event("fault", f"pump: {pump.error}", reason="PUMP_FAULT")
            # telemetry
            drain.drain_once()
            if self.ch.truth.read(truth) > 0:
                self.truth_last = truth.copy()
                if st in _HOLDING:
                    self.hold_truths.append((st, float(truth["tip_z_m"]), float(truth["ilm_z_m"]), float(truth["rpe_z_m"]),
                                             float(truth["rel_depth"]), int(truth["frame_seq"])))
            self._frames = int(self._read_frames())
            rec_every = cfg.daemon.record_frames_every
            if rec_every:
                v = self.ch.labels.version()
                if v != last_label_ver and self.ch.labels.read(labels_buf) > 0:
                    last_label_ver = v
                    if frame_buf is None:
                        frame_buf = np.zeros((), self.ch.frame.dtype)
                    if self.ch.frame.read(frame_buf) > 0:
                        fs = int(frame_buf["frame_seq"])
                        img = frame_buf["image"]
                        mid = img.shape[0] // 2
                        self.tw.write_image("/oct/bscan", int(frame_buf["t_acq_ns"]), fs, img[mid, ::2, ::2], mid, 2, 2)
                        lab = labels_buf["labels"][mid]
                        self.tw.write_image("/oct/labels", int(frame_buf["t_acq_ns"]), int(labels_buf["frame_seq"]), lab, mid,
                                            img.shape[1] // lab.shape[0], img.shape[2] // lab.shape[1])
            if self.tw.fault and not getattr(self, "_tw_fault_seen", False):
                self._tw_fault_seen = True
                self._event("fault", f"telemetry: {self.tw.fault}", reason="TELEMETRY_FAULT")
                if not stop_sent_ns:
                    self._send(Command.STOP, Reason.TELEMETRY_FAULT)
                    stop_sent_ns = now
            # children
            health = self._read_health()
            for name, p in procs.items():
                h = health[name]
                dead = (not p.is_alive()) or h["stage"] == STAGE_FAILED
                silent = bool(h["t_ns"]) and (now - h["t_ns"]) > PERCEPTION_SILENCE_S * 1e9
                if (dead or silent) and not getattr(p, "_reported", False):
                    p._reported = True
                    why = h["error"] or (f"exit code {p.exitcode}" if not p.is_alive() else "no heartbeat")
                    self._event("fault", f"{name} process {'died' if dead else 'silent'}: {why}",
                                reason="PERCEPTION_DEAD" if name == "perception" else "WATCHDOG")
                    if name == "control":
                        self.stop_reason = self.stop_reason or f"control process {'died' if dead else 'hung'}: {why}"
                        return
                    if not stop_sent_ns:
                        self._send(Command.STOP, Reason.PERCEPTION_DEAD if name == "perception" else Reason.WATCHDOG)
                        stop_sent_ns = now
            if self._signal and not stop_sent_ns:
                name = signal.Signals(self._signal).name
                self._event("signal", f"{name}: controlled stop", reason="SIGNAL_STOP")
                self.stop_reason = f"signal {name}"
                self._send(Command.STOP, Reason.SIGNAL_STOP)
                stop_sent_ns = now
            if self.bench_seconds and not stop_sent_ns and now - t_begin > (self.startup_s + self.bench_seconds) * 1e9:
                self.stop_reason = "bench done"
                self._send(Command.STOP, Reason.BENCH_DONE)
                stop_sent_ns = now
            elif now > t_limit and not stop_sent_ns:
                self._event("stop", f"run reached daemon.max_duration_s={cfg.daemon.max_duration_s}: controlled stop",
                            reason="MAX_DURATION")
                self.stop_reason = "max duration exceeded"
                self._send(Command.STOP, Reason.MAX_DURATION)
                stop_sent_ns = now
            # end of the run
            at_rest = abs(float(self._status_rec["v_insert_m_s"])) < 1e-9 and abs(float(self._status_rec["v_z_m_s"])) < 1e-9
            if st in _TERMINAL or (stop_sent_ns and at_rest and st not in (int(State.STOPPING),)):
                if not done_ns:
                    done_ns = now
                if now - done_ns > 0.3e9:  # let the last telemetry arrive
                    if not self.stop_reason:
                        self.stop_reason = State(st).name.lower()
                    return
            if stop_sent_ns and now - stop_sent_ns > 10e9:
                self.stop_reason = self.stop_reason or "stop did not complete in 10 s"
                self._event("fault", "stop did not complete in 10 s: quick stop", reason="WATCHDOG")
                self._send(Command.ESTOP)
                return
            if now - last_wd > 1e9:
                last_wd = now
                self.sd.watchdog()
                self.sd.status(State(st).name)
            if self.progress and now - last_progress > 0.2e9:
                last_progress = now
                s = self._status()
                rd = s["pred_rel_depth"]
                sys.stderr.write(f"\r{s['state']:<9} rel.depth {rd if rd is None else round(rd, 3)!s:<6} "
                                 f"speed {s['v_insert_mm_s']:.3f} mm/s  travel {s['travel_um']:.0f} um  "
                                 f"frames {s['frames']}   ")
                sys.stderr.flush()
            time.sleep(0.02)

    def _state_event(self, st: int, rs: int) -> None:
        rname = Reason(rs).name if rs in Reason._value2member_map_ else str(rs)
        kind = "fault" if rs >= 32 else "state"
        text, extra = f"{State(st).name} ({rname})", {}
        f = self._read_fault() if kind == "fault" else None
        if f is not None and f["reason"] == rname:  # which drive, which code, the state it hit
            text, extra = f"{text} {f['message']}", {"fault": f}
        self._event(kind, text, state=State(st).name, reason=rname, **extra)
        self._last_sr = (st, rs)

    def _read_frames(self) -> int:
        return self.ch.estimate.version()

    @staticmethod
    def _rss_mb(pid: int) -> float | None:
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) / 1024.0
        except OSError:
            return None
        return None

    def _shutdown(self, procs, srv) -> None:
        from rt.daemon.channels import EXIT_ALL, EXIT_CONTROL, EXIT_DTYPE

        if self.progress:
            sys.stderr.write("\n")
        if self.ch is None:
            if srv is not None:
                srv.close()
            return
        self.rss_mb = {n: self._rss_mb(p.pid) for n, p in procs.items() if p.is_alive()}
        ex = np.zeros((), EXIT_DTYPE)
        # control first (it stops the needle and disables the drives), then the others
        for name in ("control", "perception", "world", "drives"):
            ex["exit"] = EXIT_CONTROL if name == "control" else EXIT_ALL
            self.ch.exit.write(ex)
            p = procs.get(name)
            if p is None:
                continue
            p.join(timeout=12.0 if name == "control" else 5.0)
            if name == "control" and p.exitcode not in (0, None):
                time.sleep(1.5)  # control died: let the simulated drives' own watchdogs act, recorded in the truth
            if name == "control" and self.floor_seconds and self.ch is not None:
                self._measure_floor()
            if p.is_alive():
                self._event("process", f"{name} did not exit: terminating")
                p.terminate()
                p.join(timeout=2.0)
                if p.is_alive():
                    p.kill()
                    p.join(timeout=2.0)
        health = self._read_health()
        # the controller's last word (a stop may have completed while the processes exited)
        if self.ch.status.read(self._status_rec) > 0:
            sr = (int(self._status_rec["state"]), int(self._status_rec["reason"]))
            if sr != getattr(self, "_last_sr", None):
                self._state_event(*sr)
        from rt.daemon.channels import TRUTH_DTYPE

        tr = np.zeros((), TRUTH_DTYPE)
        if self.ch.truth.read(tr) > 0:
            self.truth_last = tr
        try:
            from rt.daemon.telemetry import RingDrain  # noqa: F401

            if self.tw is not None:
                # final drain: everything the children pushed before exiting
                self._final_drain()
        except Exception as e:  # never lose the summary because of a telemetry error
            self._event("error", f"final telemetry drain: {e}")
        self.summary = self._summarise(health)
        if self.tw is not None:
            self.tw.write_event(time.monotonic_ns(), "summary", json.dumps(self.summary, default=str))
            self.tw.close()
        srv.close()
        self.ch.close()
        self.ch.unlink()

    def _measure_floor(self) -> None:
        """The machine's own timer floor (C clock_nanosleep loop, SCHED_FIFO on the control CPU) measured
        right after the control loop, with the world and perception still running: the same load."""
        from rt.daemon.baseline import measure_floor

        cfg = self.cfg
        period_us = int(round(1e6 / cfg.control.rate_hz))
        rt = cfg.daemon.rt
        self.floor = measure_floor(self.floor_seconds, period_us, cfg.daemon.control_cpu if rt else None,
                                   cfg.daemon.fifo_priority if rt else None)

    def _final_drain(self) -> None:
        from rt.daemon.telemetry import CYCLE_DTYPE  # noqa: F401

        for topic, ring, tf in (("/control/cycle", self.ch.cycle_ring, "t_ns"), ("/perception/frame", self.ch.perc_ring, "t_acq_ns"),
                                ("/sim/truth", self.ch.truth_ring, "t_ns")):
            buf = np.zeros(ring.capacity, ring.dtype)
            n = ring.drain(buf)
            if n:
                self.tw.write_records(topic, buf[:n])
        self.cycle_drops = self.ch.cycle_ring.drops

    def _states(self, cyc) -> list[str]:
        """Every state of the run as ``"STATE (REASON)"``, in order: INIT (where the supervisor starts), each
        change recorded in ``/control/cycle``, then those the daemon saw after the last recorded cycle (a
        telemetry file cut short) up to the controller's final state."""
        def nm(enum, v):
            return enum(v).name if v in enum._value2member_map_ else str(v)

        seq = [("INIT", "NONE")]
        t_last = -1
        if cyc is not None and len(cyc):
            st = cyc["state"].astype(np.int64)
            rs = cyc["reason"].astype(np.int64)
            idx = [0, *(np.nonzero((np.diff(st) != 0) | (np.diff(rs) != 0))[0] + 1)]
            seq += [(nm(State, int(st[i])), nm(Reason, int(rs[i]))) for i in idx]
            t_last = int(cyc["t_ns"][-1])
        for e in self.events:
            if e["kind"] in ("state", "fault") and e.get("state") and (t_last < 0 or e["t_ns"] > t_last):
                seq.append((e["state"], e.get("reason") or "NONE"))
        out = []
        for x in seq:
            if not out or out[-1] != x:
                out.append(x)
        return [f"{a} ({b})" for a, b in out]

    def _summarise(self, health: dict) -> dict:
        """The run summary (what ``retinject sim --json`` prints)."""
        from rt.daemon.telemetry import read_run

        cfg = self.cfg
        p = float(cfg.control.target_p)
        out: dict = {"stop_reason": self.stop_reason, "telemetry": str(self.mcap_path)}
        try:
            self.tw.flush()
            run = read_run(self.mcap_path)
        except Exception as e:
            out["telemetry_error"] = str(e)
            run = {}
        cyc = run.get("/control/cycle")
        frm = run.get("/perception/frame")
        tru = run.get("/sim/truth")
        # final error: ground truth during the injection (INJECT) or else the last hold sample
        ht = self.hold_truths
        inj = [h for h in ht if h[0] == int(State.INJECT)] or [h for h in ht if h[0] in _HOLDING]
        final_err = final_rel = None
        band_ok = False
        if inj:
            errs = [abs(h[1] - (h[2] + p * (h[3] - h[2]))) for h in inj]
            last = inj[-1]
            final_err = errs[-1] * 1e6
            final_rel = last[4]
            band_ok = max(errs) <= 30e-6 and all(0.0 < h[4] < 1.0 for h in inj)
        tl = self.truth_last
        rpe_breached = bool(tl is not None and float(tl["min_rpe_margin_m"]) < 0.0)
        out.update({
            "final_error_um": final_err,
            "target_relative_depth": p,
            "final_relative_depth": final_rel,
            "success": bool(final_err is not None and band_ok and not rpe_breached
                            and any(e["text"].startswith("INJECT") for e in self.events)),
            "rpe_breached": rpe_breached,
            "min_rpe_margin_um": None if tl is None else float(tl["min_rpe_margin_m"]) * 1e6,
            "max_rel_depth": None if tl is None else float(tl["max_rel_depth"]),
            "duration_s": None,
            "startup_s": getattr(self, "startup_s", None),
            "states": self._states(cyc),
            "method": cfg.control.method,
            "v_max_mm_s": cfg.control.v_max_mm_s,
        })
        if cyc is not None and len(cyc):
            out["duration_s"] = float(cyc["t_ns"][-1] - cyc["t_ns"][0]) / 1e9
            lat = cyc["lateness_ns"] / 1e3
            out["control_lateness_us"] = _percentiles(lat, (50, 99, 99.9)) | {"max": float(np.max(lat))}
            out["control_cycles"] = int(len(cyc))
            gaps = np.diff(cyc["cycle"])
            out["telemetry_cycle_gaps"] = int(np.sum(gaps != 1)) if len(gaps) else 0
            out["overruns"] = int(cyc["missed"][-1])
        else:
            out["control_lateness_us"] = {"p50": None, "p99": None, "p999": None, "max": None}
            out["overruns"] = None
        if frm is not None and len(frm):
            pub = (frm["t_pub_ns"] - frm["t_frame_done_ns"]) / 1e6
            out["perception_ms"] = _percentiles(pub)
            out["frames"] = int(len(frm))
            out["frames_bad"] = int(np.sum((frm["flags"].astype(np.int64) & 16) != 0))
        else:
            out["perception_ms"] = {"p50": None, "p99": None}
            out["frames"] = 0
        if cyc is not None and frm is not None and len(cyc) and len(frm):
            # frame complete -> first cycle that used it (its set-point goes out in that cycle)
            first = {}
            seqs = cyc["est_frame_seq"]
            change = np.nonzero(np.diff(seqs) != 0)[0] + 1
            for i in change:
                first.setdefault(int(seqs[i]), int(cyc["t_ns"][i]))
            d = [(first[int(s)] - int(td)) / 1e6 for s, td in zip(frm["frame_seq"], frm["t_frame_done_ns"]) if int(s) in first]
            out["frame_to_setpoint_ms"] = _percentiles(d)
        out["processes"] = {n: {"stage": h["stage"], "error": h["error"]} for n, h in health.items()}
        if tru is not None and len(tru):
            out["truth_frames"] = int(len(tru))
        self._read_fault()
        # every fault: the controller's (reason, state, drive, emcy, message) and the parent's own (message only)
        out["faults"] = [self._fault_brief(f) for f in self.faults] + [
            {"message": e["text"]} for e in self.events if e["kind"] == "fault" and not e.get("state")]
        out["fault"] = out["faults"][0] if self.faults else None  # the first: what stopped the run
        out["fault_events"] = [e["text"] for e in self.events if e["kind"] == "fault"]
        out["events"] = len(self.events)
        out["rss_mb"] = getattr(self, "rss_mb", {})
        if self.floor is not None:
            out["floor"] = self.floor
        return out
