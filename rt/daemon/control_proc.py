"""The control process: the fixed-rate loop ``read -> update -> write`` on an absolute deadline.

Pinned to ``daemon.control_cpu``, SCHED_FIFO ``daemon.fifo_priority`` and ``mlockall`` where the OS allows
(warns otherwise, ``daemon.rt = false`` skips), garbage collector collected, frozen and disabled before the
loop. Per cycle (``control.rate_hz``, default 500 Hz), with no allocation that survives the cycle, no
logging, no locks, no blocking call:

1. wait for the deadline (``FixedRateScheduler``: sleep, then spin the last ``daemon.spin_us``);
2. read (``retinject.rt.control.cycle.ControlCycle.read``): the CAN master's last drained TPDOs -> insertion travel and Z;
   pump state and the newest operator command from their slots; the newest estimate when its version changed;
3. update: ``Controller.step`` (supervisor + law + envelope + Ruckig);
4. write: the axis velocities to ``Cia402Master.cycle`` (RPDOs + SYNC; quick stop on ESTOP);
5. status slot + one telemetry record into the cycle ring (every cycle, so a log has no gaps): the command and
   feedback records copied whole (``channels.CYCLE_SLOT``).

Many insertions: the parent's ``insertion`` slot arms the next insertion after a RESET (``Controller.arm``);
a RESET after a drive fault or a quick stop, and a RETRACT in FAULT after a drive fault (the needle may be
in the retina: it must be able to back out), first re-run the drives' 402 fault reset and enable sequence
(``Cia402Master.recover``, outside the cycle, the master's SYNC and heartbeat kept going meanwhile so that no
drive watchdog fires), then the loop is re-anchored (no catch-up, no overrun counted for the pause).

A missed period is skipped, never caught up (drives hold the last set-point; Ruckig continues from its own
state, the controller from the measured feedback). The loop ends when the parent asks and the needle is
at rest, or at once on a fatal error (after a quick stop); ``shutdown()`` always leaves the drives disabled.
"""
from __future__ import annotations

import json
import signal
import time

import numpy as np


def run_control(cfg_raw: dict, spec, fault_plan: list | None = None) -> int:
    from retinject.rt.control.controller import Controller
    from retinject.rt.control.cycle import ControlCycle
    from retinject.rt.daemon import channels as ch
    from retinject.rt.daemon import faults as flt
    from retinject.rt.daemon.rtutil import apply_rt, freeze_gc, unfreeze_gc
    from retinject.rt.daemon.scheduler import FixedRateScheduler
    from retinject.rt.kinematics import Kinematics
    from retinject.vocab.states import Command, Reason, State

    cfg, clock, chans, health = ch.attach_child(cfg_raw, spec, "control")
    stop_signal = [0]

    def on_signal(signum, frame):  # the parent handles SIGTERM/SIGINT; a direct signal means stop now
        stop_signal[0] = signum

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the whole group: the parent decides
    master = None
    try:
        from retinject.drivers.can.cia402_master import Cia402Master, Lifecycle

        kin = Kinematics.from_config(cfg)
        period_ns = int(round(1e9 / cfg.control.rate_hz))
        sched = FixedRateScheduler(period_ns, clock, spin_ns=min(int(cfg.daemon.spin_us * 1e3), period_ns // 2))
        storm = _OverrunStorm(flt.Trigger(fault_plan or [], flt.CONTROL_KINDS, chans.status), clock)
        op = np.zeros((), ch.OPCMD_DTYPE)
        ack = _Acks(chans.opack)
        pump = np.zeros((), ch.PUMP_DTYPE)
        exit_rec = np.zeros((), ch.EXIT_DTYPE)
        ins = np.zeros((), ch.INSERTION_DTYPE)
        ins_slot = chans.insertion
        ins_ver = 0
        _reset, _retract, _fault = int(Command.RESET), int(Command.RETRACT), int(State.FAULT)
        op_p = float("nan")
        nan = op_p
        zero_vel = np.zeros(kin.n_axes)
        ring = chans.cycle_ring
        est_slot, op_slot, pump_slot, status = chans.estimate, chans.opcmd, chans.pump, chans.status
        est_ver = op_ver = pump_ver = 0
        op_seq = 0
        overruns = _OverrunWindow(max(1, int(cfg.control.rate_hz)))  # missed periods in the last second
        faults = _FaultFacts(chans.fault, kin.n_axes)
        go_rec = np.zeros((), ch.GO_DTYPE)
        # Start-up order (issue 14): everything that allocates, compiles or may take long happens before the
        # drives are configured, and the drives are configured only when the parent says that every other
        # process is warm (a cold Numba cache compiles for tens of seconds on these 2 cores). Configuring arms
        # the drives' heartbeat consumer, the first SYNC their SYNC watchdog (100 ms): from then on the loop
        # must run without a gap, so nothing but a few shared-memory writes lies between the two.
        from retinject.drivers.can import cycle_kernel as K

        K.warm()  # load (or compile) the cycle kernel at normal priority: a cold compile must not run at SCHED_FIFO
        rt_info = apply_rt(cfg.daemon.control_cpu, cfg.daemon.fifo_priority, lock_memory=True, want_rt=cfg.daemon.rt)
        master = Cia402Master(cfg)
        health.set(info="warm: waiting for the drives, OCT and perception to be warm")
        while not chans.go_given(go_rec):
            if chans.exit_requested(exit_rec, ch.EXIT_CONTROL) or stop_signal[0]:
                health.set(stage=ch.STAGE_EXITED, info="asked to exit before the drives were enabled")
                return 0
            time.sleep(0.005)
        # the estimate-age limit counts in the OCT source's own frame period (retinject.drivers.oct.sources.OctSource
        # .frame_period_ns, e.g. a recording's spacing), handed over with the go once the OCT process has opened it
        ctl = Controller.from_config(cfg, int(go_rec["frame_period_ns"]))
        cc = ControlCycle(ctl, kin)
        est, fb, out = cc.est, cc.fb, cc.out
        gc_info = freeze_gc()  # a full collection takes tens of ms: before any watchdog is armed
        master.configure()
        master.activate()
        ctl.reset(clock.now_ns())
        # a command written before this loop was ready is not for it (the daemon refuses commands until READY)
        op_ver = op_slot.version()
        if op_slot.read(op) > 0:
            op_seq = int(op["seq"])
        last_fb = master.cycle(zero_vel)  # first exchange (the first SYNC): feedback flowing, nothing commanded
        sched.start()
        health.set(stage=ch.STAGE_READY, info=json.dumps({"rt": rt_info, "gc": gc_info, "startup_s": round(master.startup_s, 3),
                                                         "bus_load": str(getattr(master, "bus_load", ""))},
                                                        default=str)[:399])
        cycle = 0
        exiting = False
        stop_sent_cycle = 0
        stop_grace_cycles = int(5.0 * cfg.control.rate_hz)  # a controlled stop takes well under 5 s
        while True:
            cycle = sched.wait()
            now = clock.now_ns()
            # -- read -------------------------------------------------------------------------------
            v = pump_slot.version()
            if v != pump_ver and pump_slot.read(pump) >= 0:
                pump_ver = v
                cc.pump(pump["state"], pump["volume_ul"])
            n_over = overruns.update(cycle, sched.missed)
            cc.read(last_fb.t_ns, last_fb.pos_m, last_fb.vel_m_s, last_fb.ok, last_fb.reason, n_over)
            v = est_slot.version()
            if v != est_ver and est_slot.read(est) >= 0:
                est_ver = v
            cmd = 0
            cmd_reason = 0
            op_new = 0  # seq of an operator command read this cycle (acknowledged after the step)
            op_p = nan
            v = op_slot.version()
            if v != op_ver and op_slot.read(op) >= 0:
                op_ver = v
                if int(op["seq"]) != op_seq:
                    op_seq = int(op["seq"])
                    op_new = op_seq
                    cmd = int(op["cmd"])
                    cmd_reason = int(op["reason"])
                    op_p = float(op["p"])
            v = ins_slot.version()
            if v != ins_ver and ins_slot.read(ins) >= 0:
                ins_ver = v
                if ins["armed"] and ctl.await_arm:
                    ctl.arm(int(ins["index"]), int(ins["epoch_ns"]), float(ins["p"]))
            if not exiting and ((cmd == _reset and not ctl.reset_refusal()) or (cmd == _retract and ctl.sup.state == _fault)) \
                    and (not last_fb.ok or last_fb.quick_stop or master.lifecycle is not Lifecycle.ACTIVE):
                # outside the cycle: fault reset + enable of every drive, then re-anchor the schedule
                err = _recover(master, cfg, period_ns)
                health.set(info=json.dumps({"recover": err or "ok", "t_ns": clock.now_ns()})[:399])
                last_fb = master.cycle(zero_vel)
                sched.start()
                now = clock.now_ns()  # the recovery took a while: this cycle's clock must not lie before its frames
                if err:
                    cmd = 0  # stays in FAULT/ESTOP; the parent reports why
                cc.read(last_fb.t_ns, last_fb.pos_m, last_fb.vel_m_s, last_fb.ok, last_fb.reason, n_over)
            own = 0
            if stop_signal[0] and not exiting:
                own = int(Command.STOP)
                # SIGTERM to this process: a signal stop; the parent asking us to exit while moving: shutdown
                cmd_reason = int(Reason.SIGNAL_STOP) if stop_signal[0] != 1 else int(Reason.SHUTDOWN)
                exiting = True
                stop_sent_cycle = cycle
            elif exiting and cycle - stop_sent_cycle > stop_grace_cycles and not out["quick_stop"]:
                own = int(Command.ESTOP)  # the controlled stop did not bring the needle to rest in time
                cmd_reason = 0
                stop_sent_cycle = cycle
            st_before = int(out["state"])
            prev_rs = int(out["reason"])  # (ints: out["..."] of a 0-d record is a view that step() overwrites)
            # -- update -----------------------------------------------------------------------------
            if own:
                cc.update(now, own, cmd_reason)
            else:
                cc.update(now, cmd, cmd_reason, op_p)
            if op_new:
                ack.send(op_new, cmd, own, ctl.refusal, st_before, out, now)
            rs = int(out["reason"])
            if rs >= 32 and rs != prev_rs:  # a fault hit in state st_before: its facts for the parent (rare)
                faults.send(now, cycle, rs, st_before, last_fb)
            # -- write ------------------------------------------------------------------------------
            axis_vel = cc.write()
            if cc.quick_stop:
                master.quick_stop()
            last_fb = master.cycle(axis_vel, now)
            status.write(out)
            r = ring.claim()
            if r is not None:
                r["cycle"] = cycle
                r["t_ns"] = sched.deadline_ns
                r["lateness_ns"] = sched.last_lateness_ns
                r["cost_ns"] = sched.last_cost_ns
                r["missed"] = sched.missed
                r["cmd"] = out
                r["fb"] = fb
                r["ilm_z_m"] = est["ilm_z_m"]
                r["rpe_z_m"] = est["rpe_z_m"]
                r["axis_pos_m"] = last_fb.pos_m
                r["axis_vel_cmd_m_s"] = axis_vel
                ring.publish()
            storm.apply(now, cycle)
            if (cycle & 255) == 0:
                health.beat(cycle)
                # exit when the parent asks or is gone (an orphaned loop must not keep commanding the drives), or
                # when a signal came to this process directly: always bring the needle to rest first
                if chans.exit_requested(exit_rec, ch.EXIT_CONTROL) or stop_signal[0]:
                    if _at_rest_or_stopped(out):
                        break
                    if not exiting:  # parent wants out while moving: stop first (jerk-limited), then exit
                        stop_signal[0] = stop_signal[0] or 1
            sched.end_cycle()
        unfreeze_gc()
        health.set(stage=ch.STAGE_STOPPING, error=("drives: " + last_fb.describe()) if int(last_fb.reason) else "",
                   info=json.dumps({"scheduler": sched.stats(), "rt": rt_info}, default=str)[:399])
        master.shutdown()
        master = None
        health.set(stage=ch.STAGE_EXITED)
        return 0
    except Exception as e:
        import traceback

        if master is not None:
            try:
                master.quick_stop()
            except Exception:
                pass
        health.set(stage=ch.STAGE_FAILED, error=f"{type(e).__name__}: {e}", info=traceback.format_exc()[-390:])
        return 1
    finally:
        if master is not None:
            master.shutdown()
        chans.close()


def _at_rest_or_stopped(out) -> bool:
    """The loop may end: the needle is at rest, or the insertion is over (FAULT, ESTOP, DONE)."""
    from retinject.vocab.states import State

    st = int(out["state"])
    at_rest = abs(float(out["v_insert_m_s"])) < 1e-9 and abs(float(out["v_z_m_s"])) < 1e-9
    return at_rest or st in (int(State.FAULT), int(State.ESTOP), int(State.DONE))


class _OverrunWindow:
    """Control periods missed in the last ``win`` cycles (one second): the feedback's ``overruns_1s``."""

    def __init__(self, win: int) -> None:
        self.win = int(win)
        n = 1 << (2 * self.win - 1).bit_length()  # power of two >= 2 s of cycles
        self.mask = n - 1
        self.hist = np.zeros(n, np.int64)  # the scheduler's missed-period counter per cycle

    def update(self, cycle: int, missed: int) -> int:
        self.hist[cycle & self.mask] = missed
        return int(missed - self.hist[(cycle - self.win) & self.mask]) if cycle >= self.win else int(missed)


class _Acks:
    """The acknowledgement of each operator command (``opack`` slot): accepted or why refused; the one before
    is repeated in the ``prev_*`` fields."""

    def __init__(self, slot) -> None:
        from retinject.rt.daemon.channels import ACK_FIELDS, OPACK_DTYPE

        self.slot = slot
        self.rec = np.zeros((), OPACK_DTYPE)
        self.prev = [("prev_" + k, k) for k in ACK_FIELDS]

    def send(self, seq: int, cmd: int, superseded: int, refusal: int, state_before: int, out, now: int) -> None:
        from retinject.vocab.states import Refusal

        ack = self.rec
        for pk, k in self.prev:
            ack[pk] = ack[k]
        refused = int(out["refused_cmd"])
        ack["seq"] = seq
        ack["cmd"] = cmd
        ack["accepted"] = 0 if (superseded or refused) else 1
        ack["refusal"] = int(Refusal.SUPERSEDED) if superseded else (refusal if refused else 0)
        ack["state_before"] = state_before
        ack["state"] = out["state"]
        ack["reason"] = out["reason"]
        ack["t_ns"] = now
        self.slot.write(ack)


class _FaultFacts:
    """The facts of a fault the controller just entered (``fault`` slot, ``FAULT_DTYPE``): reason, the state it
    hit, and the drive's node, axis, code and EMCY codes from the CAN master's feedback."""

    def __init__(self, slot, n_axes: int) -> None:
        from retinject.rt.daemon.channels import FAULT_DTYPE

        self.slot = slot
        self.rec = np.zeros((), FAULT_DTYPE)
        self.seq = 0
        self.n = int(n_axes)

    def send(self, now: int, cycle: int, reason: int, state_before: int, last_fb) -> None:
        f = self.rec
        self.seq += 1
        f["seq"] = self.seq
        f["t_ns"] = now
        f["cycle"] = cycle
        f["reason"] = reason
        f["state"] = state_before
        f["drive_reason"] = int(last_fb.reason)
        f["node"] = last_fb.fault_node
        f["axis"] = last_fb.fault_axis
        f["code"] = last_fb.fault_code
        f["emcy"][:self.n] = last_fb.emcy[:self.n]
        self.slot.write(f)


class _OverrunStorm:
    """Fault ``overrun_storm`` (``retinject.rt.daemon.faults``): from its time on, every cycle works ``extra_ms`` longer
    (a busy wait, so the scheduler sees real overruns) for ``duration_s``."""

    def __init__(self, trigger, clock) -> None:
        self.trig = trigger
        self.clock = clock
        self.until = 0
        self.extra_ns = 0

    def apply(self, now: int, cycle: int) -> None:
        if self.until:
            if now < self.until:
                t_end = self.clock.now_ns() + self.extra_ns
                while self.clock.now_ns() < t_end:
                    pass
            else:
                self.until = 0
        if self.trig.items and (cycle & 63) == 0:
            for f in self.trig.due(now):
                self.extra_ns = int(float(f.get("extra_ms", 5.0)) * 1e6)
                self.until = now + int(float(f.get("duration_s", 1.0)) * 1e9)


def _recover(master, cfg, period_ns: int) -> str:
    """Fault reset and re-enable every drive (``Cia402Master.recover``), then ACTIVE; '' or why it failed.

    While the SDO sequence runs the loop is not cycling, so the master's SYNC and heartbeat are sent from the
    wait loop (every control period) and no drive's SYNC watchdog or heartbeat consumer fires meanwhile."""
    import time

    import can

    c = cfg.can
    sync = can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)
    hb = can.Message(arbitration_id=0x700 + int(c.master_node_id), data=bytes([0x05]), is_extended_id=False)
    hb_every = max(1, int(round(c.heartbeat_producer_ms * 1e6 / period_ns)))
    last = [0, 0]

    def keepalive():
        now = time.monotonic_ns()
        if now - last[0] >= period_ns:
            last[0] = now
            last[1] += 1
            try:
                if c.sync_producer:
                    master.bus.send(sync)
                if last[1] % hb_every == 0:
                    master.bus.send(hb)
            except can.CanError:
                pass
        time.sleep(0.0002)

    try:
        master.recover(pump=keepalive)
        master.activate()
        return ""
    except Exception as e:  # noqa: BLE001 - a failed recovery leaves the drives disabled, the loop running
        return f"{type(e).__name__}: {e}"
