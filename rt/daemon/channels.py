"""The shared-memory channels of one daemon run, created by the parent and attached by the children.

Every channel is a single-writer ``SeqlockSlot`` (latest value) or a single-producer ``Ring`` (telemetry);
names carry the run's prefix so that two daemons on one host never share memory.

| channel    | kind  | writer     | readers            | content |
|------------|-------|------------|--------------------|---------|
| frame      | slot  | oct        | perception, parent | the newest B5-scan + its timestamps (a newer frame replaces an unread one) |
| truth      | slot  | oct (sim)  | parent             | simulator ground truth (tip, layers, closest approach to the RPE), 200 Hz |
| truth_ring | ring  | oct (sim)  | parent             | ground truth per frame (telemetry) |
| estimate   | slot  | perception | control, parent    | ``ESTIMATE_DTYPE`` |
| labels     | slot  | perception | parent             | the newest segmentation (for decimated telemetry) |
| perc_ring  | ring  | perception | parent             | every processed frame (``FRAME_DTYPE``) |
| status     | slot  | control    | parent             | the newest ``COMMAND_DTYPE`` record |
| cycle_ring | ring  | control    | parent             | every control cycle (``CYCLE_SLOT``; telemetry reads it as ``CYCLE_RECORD``) |
| opcmd      | slot  | parent     | control            | operator command with a sequence number (and a STOP's reason) |
| opack      | slot  | control    | parent             | the controller's answer to the last command: accepted or why refused |
| pump       | slot  | parent     | control            | pump state and infused volume |
| axes       | slot  | drives     | oct                | simulated stage positions (m), every drive step (1 ms) |
| go         | slot  | parent     | control            | "every other process is warm": control may configure the drives; the source's frame period |
| fault      | slot  | control    | parent             | the facts of the newest fault (``FAULT_DTYPE``): reason, node, axis, code, state it hit |
| insertion  | slot  | parent     | oct, perception, control | the insertion in progress: index, eye seed, target p, armed + epoch |
| eye        | slot  | oct (sim)  | parent             | the simulated eye: insertion index, seed, when it was put in |
| source     | slot  | oct        | parent             | the OCT source: name, frame period, frames, drops and the last drop's reason |
| health     | slot x4 | each child | parent           | liveness: stage, ready flag, heartbeat time, error text |
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from retinject.vocab.records import COMMAND_DTYPE, FEEDBACK_DTYPE
from retinject.rt.daemon.shm import Ring, SeqlockSlot
from retinject.rt.daemon.telemetry import CYCLE_DTYPE, FRAME_DTYPE
from retinject.vocab.estimate import ESTIMATE_DTYPE


def frame_dtype(shape: tuple[int, int, int]) -> np.dtype:
    return np.dtype(
        [("frame_seq", np.int64), ("t_acq_ns", np.int64), ("t_done_ns", np.int64), ("image", np.uint8, shape)],
        align=True,
    )


def labels_dtype(shape: tuple[int, int, int]) -> np.dtype:
    return np.dtype([("frame_seq", np.int64), ("shape", np.int32, 3), ("labels", np.uint8, shape)], align=True)


TRUTH_DTYPE = np.dtype(
    [
        ("t_ns", np.int64),
        ("frame_seq", np.int64),
        ("tip_x_m", np.float64),
        ("tip_y_m", np.float64),
        ("tip_z_m", np.float64),
        ("ilm_z_m", np.float64),
        ("rpe_z_m", np.float64),
        ("rel_depth", np.float64),
        ("punctured", np.uint8),
        ("phase", np.int32),  # 0 outside, 1 border, 2 inside
        ("min_rpe_margin_m", np.float64),  # smallest rpe_z - tip_z seen so far (< 0: RPE breached)
        ("max_rel_depth", np.float64),
        ("axis_pos_m", np.float64, 3),
    ],
    align=True,
)
PHASES = ("outside", "border", "inside")

#: One control cycle as the control process writes it into ``cycle_ring``: the scheduler's figures, the whole
#: command record (``cmd``) and feedback record (``fb``) of the cycle as sub-records (two copies per cycle), the
#: layers of the newest estimate and the axes.
CYCLE_SLOT = np.dtype(
    [
        ("cycle", np.int64),
        ("t_ns", np.int64),
        ("lateness_ns", np.int64),
        ("cost_ns", np.int64),
        ("missed", np.int64),
        ("cmd", COMMAND_DTYPE),
        ("fb", FEEDBACK_DTYPE),
        ("ilm_z_m", np.float64),
        ("rpe_z_m", np.float64),
        ("axis_pos_m", np.float64, 3),
        ("axis_vel_cmd_m_s", np.float64, 3),
    ],
    align=True,
)


def _cycle_record() -> np.dtype:
    """The flat ``/control/cycle`` telemetry record (``CYCLE_DTYPE``'s fields plus what the controller adds), as a
    view of ``CYCLE_SLOT``: each field sits where the slot holds it (no copy when the parent drains the ring)."""
    sub = {  # telemetry name -> (sub-record, field)
        "state": ("cmd", "state"), "reason": ("cmd", "reason"), "v_cmd_m_s": ("cmd", "v_insert_m_s"),
        "vz_cmd_m_s": ("cmd", "v_z_m_s"), "v_meas_m_s": ("fb", "v_s_m_s"), "s_meas_m": ("fb", "s_m"),
        "z_meas_m": ("fb", "z_m"), "tip_z_pred_m": ("cmd", "pred_tip_z_m"), "target_z_m": ("cmd", "target_z_m"),
        "dist_m": ("cmd", "pred_dist_m"), "est_age_ns": ("cmd", "est_age_ns"), "est_frame_seq": ("cmd", "est_frame_seq"),
        "drives_ok": ("fb", "drives_ok"), "quick_stop": ("cmd", "quick_stop"), "flags": ("cmd", "flags"),
        "pump_cmd": ("cmd", "pump_cmd"), "pump_state": ("fb", "pump_state"), "target_v_m_s": ("cmd", "target_v_m_s"),
        "travel_m": ("cmd", "travel_m"), "pred_rel_depth": ("cmd", "pred_rel_depth"), "refused_cmd": ("cmd", "refused_cmd"),
        "drive_reason": ("fb", "drive_reason"),
    }
    names = list(CYCLE_DTYPE.names) + ["flags", "pump_cmd", "pump_state", "target_v_m_s", "travel_m", "pred_rel_depth",
                                       "refused_cmd", "drive_reason", "axis_pos_m", "axis_vel_cmd_m_s"]
    formats, offsets = [], []
    for n in names:
        if n in sub:
            rec, f = sub[n]
            dt, off = CYCLE_SLOT.fields[rec][0].fields[f][:2]
            off += CYCLE_SLOT.fields[rec][1]
        else:
            dt, off = CYCLE_SLOT.fields[n][:2]
        want = (CYCLE_DTYPE.fields[n][0] if n in CYCLE_DTYPE.names else dt)
        if dt.base != want.base and n in CYCLE_DTYPE.names:
            raise TypeError(f"cycle record field {n}: {dt} in the slot, {want} in telemetry")
        formats.append(dt)
        offsets.append(off)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": CYCLE_SLOT.itemsize})


#: One control cycle in telemetry (``/control/cycle``): a view of ``CYCLE_SLOT`` with the flat field names.
CYCLE_RECORD = _cycle_record()

OPCMD_DTYPE = np.dtype([("seq", np.int64), ("cmd", np.int32), ("t_ns", np.int64), ("reason", np.int32),
                        ("p", np.float64)], align=True)  # reason: a STOP's; p: a new target relative depth with START (NaN: keep)
#: the control process's acknowledgement of operator command ``seq``: accepted (1) or refused (0, with a
#: ``retinject.vocab.states.Refusal``), the state it was in and the state/reason after the cycle that applied it; the
#: ``prev_*`` fields repeat the one before (a stop may be acknowledged right after the command it overtook)
_ACK_FIELDS = [("seq", np.int64), ("cmd", np.int32), ("accepted", np.int32), ("refusal", np.int32),
               ("state_before", np.int32), ("state", np.int32), ("reason", np.int32), ("t_ns", np.int64)]
OPACK_DTYPE = np.dtype(_ACK_FIELDS + [("prev_" + n, t) for n, t in _ACK_FIELDS], align=True)
ACK_FIELDS = tuple(n for n, _ in _ACK_FIELDS)
#: One insertion of a daemon run (parent -> children). The parent writes it unarmed after the controller
#: homed (the world then puts in the eye of ``seed``), then armed with ``epoch_ns`` (the new eye's first
#: acquisition may start then; older frames belong to the last insertion).
INSERTION_DTYPE = np.dtype([("index", np.int64), ("seed", np.int64), ("p", np.float64), ("armed", np.uint8),
                            ("epoch_ns", np.int64), ("t_ns", np.int64)], align=True)
#: The eye the simulated scanner renders (OCT process -> parent): for which insertion, its seed, when it was put in.
EYE_DTYPE = np.dtype([("index", np.int64), ("seed", np.int64), ("t_swap_ns", np.int64)], align=True)
PUMP_DTYPE = np.dtype([("state", np.int32), ("volume_ul", np.float64), ("t_ns", np.int64)], align=True)
HEALTH_DTYPE = np.dtype(
    [
        ("pid", np.int64),
        ("stage", np.int32),  # 0 starting, 1 ready, 2 running, 3 stopping, 4 exited, 5 failed
        ("t_ns", np.int64),  # last heartbeat
        ("count", np.int64),  # loops / frames / cycles done
        ("exit_request", np.uint8),  # parent -> child (written via its own slot by the parent: see Channels.request_exit)
        ("error", "S200"),
        ("info", "S400"),  # JSON: what the process got (affinity, policy, mlock), figures at exit
    ],
    align=True,
)
STAGE_STARTING, STAGE_READY, STAGE_RUNNING, STAGE_STOPPING, STAGE_EXITED, STAGE_FAILED = range(6)
EXIT_DTYPE = np.dtype([("exit", np.uint8), ("reason", np.int32)], align=True)  # exit: 1 control only, 2 everyone
EXIT_CONTROL, EXIT_ALL = 1, 2

AXES_DTYPE = np.dtype([("t_ns", np.int64), ("pos_m", np.float64, 8)], align=True)
#: parent -> control: the processes that feed the control loop (drives, OCT, perception) are warm, so the
#: drives may be configured and enabled and the watchdogs armed (``go`` = 1; ``t_ns`` when it was given);
#: ``frame_period_ns``: the OCT source's own frame period (what the estimate-age limit is counted in)
GO_DTYPE = np.dtype([("go", np.uint8), ("t_ns", np.int64), ("frame_period_ns", np.int64)], align=True)
#: OCT process -> parent: the source it opened and its counters (``retinject.drivers.oct.sources.SourceStats``); written
#: before READY and whenever a counter changes. ``simulated``: the source has the simulator hook (eyes, truth).
SOURCE_DTYPE = np.dtype([("frame_period_ns", np.int64), ("simulated", np.uint8), ("ended", np.uint8),
                         ("frames", np.int64), ("dropped", np.int64), ("reconnects", np.int64),
                         ("last_drop_t_ns", np.int64), ("t_ns", np.int64), ("name", "S32"),
                         ("last_drop_reason", "S200")], align=True)
#: control -> parent: one record per fault the controller entered (``seq`` counts them). ``reason`` a
#: ``retinject.vocab.states.Reason``; ``state`` the supervisor ``State`` it was in when the fault hit; ``drive_reason``,
#: ``node`` (0 none), ``axis`` (-1 none), ``code`` (EMCY code, statusword, ...: see ``retinject.rt.daemon.faultinfo``)
#: the CAN master's latched facts at that moment; ``emcy`` the last EMCY code of every axis.
FAULT_DTYPE = np.dtype([("seq", np.int64), ("t_ns", np.int64), ("cycle", np.int64), ("reason", np.int32),
                        ("state", np.int32), ("drive_reason", np.int32), ("node", np.int32), ("axis", np.int32),
                        ("code", np.int64), ("emcy", np.int64, 8)], align=True)

PROCS = ("drives", "oct", "perception", "control")


@dataclass
class ChannelSpec:
    """What a child needs to attach: the name prefix, the scan shape and the label shape."""

    prefix: str
    shape: tuple[int, int, int]
    label_shape: tuple[int, int, int]
    cycle_capacity: int
    frame_capacity: int


class Channels:
    """Create (parent) or attach (child) every channel of a run."""

    def __init__(self, spec: ChannelSpec, create: bool) -> None:
        self.spec = spec
        self._ppid = os.getppid()  # child side: the daemon that spawned us
        p = spec.prefix
        mk = lambda dt, n: SeqlockSlot(dt, name=f"{p}_{n}", create=create)  # noqa: E731
        ring = lambda dt, n, cap: Ring(dt, cap, name=f"{p}_{n}", create=create)  # noqa: E731
        self._all = []
        self.frame = mk(frame_dtype(spec.shape), "frame")
        self.truth = mk(TRUTH_DTYPE, "truth")
        self.estimate = mk(ESTIMATE_DTYPE, "est")
        self.labels = mk(labels_dtype(spec.label_shape), "labels")
        self.status = mk(COMMAND_DTYPE, "status")
        self.opcmd = mk(OPCMD_DTYPE, "opcmd")
        self.opack = mk(OPACK_DTYPE, "opack")
        self.pump = mk(PUMP_DTYPE, "pump")
        self.exit = mk(EXIT_DTYPE, "exit")
        self.axes = mk(AXES_DTYPE, "axes")
        self.go = mk(GO_DTYPE, "go")
        self.fault = mk(FAULT_DTYPE, "fault")
        self.insertion = mk(INSERTION_DTYPE, "ins")
        self.eye = mk(EYE_DTYPE, "eye")
        self.source = mk(SOURCE_DTYPE, "src")
        self.health = {n: mk(HEALTH_DTYPE, f"h_{n}") for n in PROCS}
        self.cycle_ring = ring(CYCLE_SLOT, "cycles", spec.cycle_capacity)
        self.perc_ring = ring(FRAME_DTYPE, "frames", spec.frame_capacity)
        self.truth_ring = ring(TRUTH_DTYPE, "truths", spec.frame_capacity)
        self._all = [self.frame, self.truth, self.estimate, self.labels, self.status, self.opcmd, self.opack, self.pump,
                     self.exit, self.axes, self.go, self.fault, self.insertion, self.eye, self.source, *self.health.values(),
                     self.cycle_ring, self.perc_ring, self.truth_ring]

    @staticmethod
    def new_spec(geom, label_shape, control_rate_hz: float, frame_rate_hz: float) -> ChannelSpec:
        prefix = f"rj{os.getpid()}_{os.urandom(3).hex()}"
        return ChannelSpec(prefix, tuple(geom.shape), tuple(label_shape),
                           Ring.capacity_for(control_rate_hz, 20.0), Ring.capacity_for(max(frame_rate_hz, 10.0), 60.0))

    def exit_requested(self, rec, level: int = 2) -> bool:
        """Child side: has the parent asked processes of this ``level`` to exit (1 control, 2 the others), or is
        the parent gone (this process was orphaned: nobody supervises it any more)? ``rec`` is a preallocated
        EXIT_DTYPE 0-d record."""
        if os.getppid() != self._ppid:
            return True
        if self.exit.version() == 0:
            return False
        self.exit.read(rec)
        return int(rec["exit"]) >= level

    def go_given(self, rec) -> bool:
        """Control side: has the parent said that every other process is warm? ``rec``: a GO_DTYPE 0-d record."""
        if self.go.version() == 0:
            return False
        self.go.read(rec)
        return bool(rec["go"])

    def close(self) -> None:
        for c in self._all:
            try:
                c.close()
            except Exception:
                pass

    def unlink(self) -> None:
        for c in self._all:
            try:
                c.unlink()
            except Exception:
                pass


class Health:
    """A child's own health slot writer."""

    def __init__(self, slot: SeqlockSlot, clock) -> None:
        self.slot = slot
        self.clock = clock
        self.rec = np.zeros((), HEALTH_DTYPE)
        self.rec["pid"] = os.getpid()

    def set(self, stage: int | None = None, count: int | None = None, error: str | None = None,
            info: str | None = None) -> None:
        r = self.rec
        if stage is not None:
            r["stage"] = stage
        if count is not None:
            r["count"] = count
        if error is not None:
            r["error"] = error.encode("utf-8", "replace")[:199]
        if info is not None:
            r["info"] = info.encode("utf-8", "replace")[:399]
        r["t_ns"] = self.clock.now_ns()
        self.slot.write(r)

    def beat(self, count: int) -> None:
        r = self.rec
        r["count"] = count
        r["t_ns"] = self.clock.now_ns()
        self.slot.write(r)


def attach_child(cfg_raw: dict, spec: ChannelSpec, role: str):
    """A child process's start: its configuration, clock, the parent's channels and its own health slot
    (``role``: its key in ``Channels.health``), announced as STARTING. Returns (cfg, clock, chans, health)."""
    from retinject.config import Config
    from retinject.vocab.clock import MonotonicClock

    cfg = Config(cfg_raw, "<daemon>")
    clock = MonotonicClock()
    chans = Channels(spec, create=False)
    health = Health(chans.health[role], clock)
    health.set(stage=STAGE_STARTING)
    return cfg, clock, chans, health
