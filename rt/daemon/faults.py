"""Fault injection for the whole simulated system (the fault suite, ``retinject experiment faults``).

A fault plan is a list of dicts, given to the daemon (``Daemon(cfg, fault_plan=...)``)::

    {"kind": "drive_fault", "state": "INSERT", "delay_s": 0.3, "node": 2, "code": 0x5530}

A fault fires once, ``delay_s`` after the controller first enters ``state`` (default APPROACH, i.e. the
insertion started), and is applied by the process it belongs to:

OCT process (any source; the re-rendering kinds and eye_jump need the simulator)
    oct_stop             frames stop arriving
    oct_pause            no frames for ``duration_s``, then they resume (late frames, then a burst)
    oct_zeros / oct_saturated / oct_missing_slice / oct_noise    the next ``frames`` frames are corrupted
    oct_no_needle        the needle is invisible for ``frames`` frames (the frame is re-rendered with the needle
                         far above the image, so the tissue still deforms under the real needle)
    oct_no_layers        ILM and RPE out of view for ``frames`` frames (re-rendered with the layers below the
                         image's depth range: the scanner lost the retina; the needle is still seen)
    oct_late             every frame is published ``delay_ms`` after its acquisition, for ``frames`` frames
    oct_freeze           the image freezes: the next ``frames`` frames repeat the first one's pixels with new
                         frame numbers and times (a frame grabber re-sending its last buffer)
    eye_jump             the whole retina jumps by ``amplitude_um`` (eye motion beyond plausible)
drives process (the simulated CiA 402 drives and the bus)
    drive_fault          drive ``node`` goes to FAULT and sends EMCY ``code``
    drive_drop_tpdo      drive ``node`` stops sending TPDOs
    drive_hb_stop        drive ``node`` stops its heartbeat
    drive_pos_jump       drive ``node``'s position jumps by ``counts``
    drive_bus_off        drive ``node`` leaves the bus for ``duration_s``
    drive_delay          drive ``node`` delays its frames by ``delay_s``
    drive_stall          drive ``node`` accepts commands and reports OPERATION ENABLED but does not move
    bus_error            the bus reports ``bus_state`` ("passive" | "off") to every participant
perception process
    perc_crash / perc_hang / perc_slow (``extra_ms`` per frame)
    perc_motion_blind    the retina's motion is no longer measured (needle and layers still are): the motion
                         model coasts, its uncertainty grows (MOTION_UNCERTAIN with motion compensation on)
control process
    overrun_storm        ``extra_ms`` of extra work per cycle for ``duration_s``

Lockstep trials (``retinject.experiments.lockstep`` hooks, ``retinject experiment chaos``) apply the same plan
entries at the same points of their single loop, on the simulated clock, and also host two groups that the
daemon's plan does not carry (``LOCKSTEP_KINDS``):

pump (the simulated syringe pump behind ``retinject.drivers.pump.PumpService``)
    pump_stall           the motor stalls: the pump stops and answers with alarm ``?S``
    pump_silent          the pump stops answering (cable pulled): every command times out
    pump_no_start        the pump acknowledges ``RUN`` but never infuses
operator (commands as the operator socket delivers them to the controller)
    op_stop / op_estop / op_retract   the command at that moment
    op_pause             PAUSE, then RESUME ``pause_s`` later
    op_wrong             ``cmd`` (START, RESUME or INJECT) sent in a state that does not accept it
"""
from __future__ import annotations

import time

import numpy as np

from retinject.vocab.states import State

WORLD_KINDS = {"oct_stop", "oct_pause", "oct_zeros", "oct_saturated", "oct_missing_slice", "oct_noise",
               "oct_no_needle", "oct_no_layers", "oct_late", "oct_freeze", "eye_jump"}
DRIVE_KINDS = {"drive_fault", "drive_drop_tpdo", "drive_hb_stop", "drive_pos_jump", "drive_bus_off", "drive_delay",
               "drive_stall", "bus_error"}
PERCEPTION_KINDS = {"perc_crash", "perc_hang", "perc_slow", "perc_motion_blind"}
CONTROL_KINDS = {"overrun_storm"}
ALL_KINDS = WORLD_KINDS | DRIVE_KINDS | PERCEPTION_KINDS | CONTROL_KINDS
PUMP_KINDS = {"pump_stall", "pump_silent", "pump_no_start"}
OPERATOR_KINDS = {"op_stop", "op_estop", "op_retract", "op_pause", "op_wrong"}
LOCKSTEP_KINDS = ALL_KINDS | PUMP_KINDS | OPERATOR_KINDS  # what a lockstep trial can host


def validate_plan(plan: list, kinds: set[str] = ALL_KINDS) -> list[dict]:
    """Check a fault plan (entries of ``kinds``: the daemon's by default); raise ValueError naming the bad entry."""
    out = []
    for i, f in enumerate(plan or []):
        if not isinstance(f, dict) or f.get("kind") not in kinds:
            raise ValueError(f"fault plan entry {i}: kind must be one of {sorted(kinds)}, got {f!r}")
        st = f.get("state", "APPROACH")
        if st not in State.__members__:
            raise ValueError(f"fault plan entry {i}: state {st!r} is not a supervisor state")
        d = dict(f)
        d["state"] = st
        d["delay_s"] = float(f.get("delay_s", 0.0))
        out.append(d)
    return out


class Trigger:
    """Fires each planned fault once, ``delay_s`` after the controller first entered its ``state``.

    Reads the controller's ``status`` slot (cheap: only when its version changed)."""

    def __init__(self, plan: list[dict], kinds: set[str], status_slot) -> None:
        from retinject.vocab.records import empty_command

        self.items = [f for f in validate_plan(plan, LOCKSTEP_KINDS) if f["kind"] in kinds]
        self.status = status_slot
        self._rec = empty_command()
        self._seen: dict[int, int] = {}  # state -> first time seen (ns)
        self._fired = [False] * len(self.items)
        self._ver = 0

    def due(self, now_ns: int) -> list[dict]:
        if not self.items or all(self._fired):
            return []
        v = self.status.version()
        if v != self._ver and self.status.read(self._rec) >= 0:
            self._ver = v
            s = int(self._rec["state"])
            self._seen.setdefault(s, now_ns)
        out = []
        for i, f in enumerate(self.items):
            if self._fired[i]:
                continue
            t0 = self._seen.get(int(State[f["state"]]))
            if t0 is not None and now_ns - t0 >= f["delay_s"] * 1e9:
                self._fired[i] = True
                f["fired_ns"] = now_ns
                out.append(f)
        return out


class DriveFaults:
    """Applies drive and bus faults to the simulated drives (in the drives process, or a lockstep trial's loop).

    ``bus``: the bus class whose ``inject_state(channel, state)`` reaches every participant (the drives
    process passes the class of the bus it opened, the cross-process test bus; lockstep trials pass
    ``retinject.drivers.can.localbus.LocalBus``). A bus without it cannot host ``bus_error``."""

    def __init__(self, plan: list, drives, status_slot=None, channel: str = "", bus=None) -> None:
        self.trigger = Trigger(plan, DRIVE_KINDS, status_slot) if (plan and status_slot is not None) else None
        self.drives = {d.node_id: d for d in drives}
        self.channel = channel
        self.bus = bus
        self.fired: list[dict] = []

    def poll(self, now_ns: int, now_s: float | None = None) -> None:
        """Apply the faults due at ``now_ns`` (trigger clock); ``now_s``: the drives' clock (default monotonic)."""
        if self.trigger is None:
            return
        for f in self.trigger.due(now_ns):
            self.fired.append(f)
            self._apply(f, now_s)

    def _apply(self, f: dict, now_s: float | None = None) -> None:
        k = f["kind"]
        now_s = time.monotonic() if now_s is None else now_s
        d = self.drives.get(int(f.get("node", next(iter(self.drives)))))
        if d is None and k != "bus_error":
            raise ValueError(f"fault {k}: no drive with node id {f.get('node')}")
        if k == "drive_fault":
            d.raise_fault(int(f.get("code", 0x5530)), now_s)
        elif k == "drive_drop_tpdo":
            d.drop_tpdo = True
        elif k == "drive_hb_stop":
            d.heartbeat_stopped = True
        elif k == "drive_pos_jump":
            d.jump_position(float(f.get("counts", 5000)))
        elif k == "drive_bus_off":
            d.go_bus_off(float(f.get("duration_s", 1.0)), now_s)
        elif k == "drive_delay":
            d.delay_s = float(f.get("frame_delay_s", 0.05))
        elif k == "drive_stall":
            d.stalled = True
        elif k == "bus_error":
            from can import BusState

            inject = getattr(self.bus, "inject_state", None)
            if inject is None:
                raise ValueError(f"fault bus_error: the bus {getattr(self.bus, '__name__', self.bus)!r} cannot "
                                 "inject a bus state (only the test buses can)")
            st = BusState.ERROR if f.get("bus_state", "off") == "off" else BusState.PASSIVE
            inject(self.channel, st)


class WorldFaults:
    """Applies world-side faults to the simulated eye and scanner."""

    def __init__(self, plan: list, status_slot=None, tissue=None, world=None) -> None:
        self.trigger = Trigger(plan, WORLD_KINDS, status_slot) if (plan and status_slot is not None) else None
        self.world = world  # retinject.drivers.sim.world.SimWorld: re-renders frames without needle / layers
        self.tissue = tissue if tissue is not None or world is None else world.tissue
        self.late_ns = 0
        self._late_left = 0
        self.frames_stopped = False
        self._pause_until = 0
        self._corrupt: list[tuple[str, int]] = []  # (kind, frames left)
        self._frozen: np.ndarray | None = None  # oct_freeze: the image that is repeated
        self.fired: list[dict] = []

    def poll(self, now_ns: int) -> None:
        if self.trigger is None:
            return
        for f in self.trigger.due(now_ns):
            self.fired.append(f)
            self._apply(f, now_ns)
        if self._pause_until and now_ns >= self._pause_until:
            self._pause_until = 0
            self.frames_stopped = False

    def _apply(self, f: dict, now_ns: int) -> None:
        k = f["kind"]
        if k == "oct_stop":
            self.frames_stopped = True
        elif k == "oct_pause":
            self.frames_stopped = True
            self._pause_until = now_ns + int(float(f.get("duration_s", 0.5)) * 1e9)
        elif k == "oct_late":
            self.late_ns = int(float(f.get("delay_ms", 500.0)) * 1e6)
            self._late_left = int(f.get("frames", 1000000))
        elif k in ("oct_zeros", "oct_saturated", "oct_missing_slice", "oct_noise", "oct_no_needle", "oct_no_layers",
                   "oct_freeze"):
            self._corrupt.append((k, int(f.get("frames", 1000000))))
        elif k == "eye_jump" and self.tissue is not None:
            self.tissue.jump_m = getattr(self.tissue, "jump_m", 0.0) + float(f.get("amplitude_um", 300.0)) * 1e-6

    def corrupt_frame(self, img: np.ndarray, now_ns: int) -> np.ndarray | None:
        """The frame to publish (possibly corrupted in place), or None to drop it."""
        if not self._corrupt:
            return img
        k, left = self._corrupt[0]
        if k == "oct_zeros":
            img[...] = 0
        elif k == "oct_saturated":
            img[...] = 255
        elif k == "oct_missing_slice":
            img[img.shape[0] // 2] = 0
        elif k == "oct_noise":
            img[...] = np.random.default_rng(now_ns & 0xFFFFFFFF).integers(0, 40, img.shape, dtype=np.uint8)
        elif k == "oct_no_needle":
            if self.world is not None:  # the same layers, the needle 20 mm above the image
                w = self.world
                tips = w._tips.copy()
                tips[:, 2] -= 20e-3
                w.renderer.render_layers(w._ilm, w._rpe, tips, img)
            else:  # no world to re-render with: blank the rows above the ILM (crude)
                img[:, : img.shape[1] // 8] = img[:, : img.shape[1] // 8].min()
        elif k == "oct_freeze":
            if self._frozen is None or self._frozen.shape != img.shape:
                self._frozen = img.copy()  # (once: the frame the stream freezes on)
            else:
                img[...] = self._frozen
        elif k == "oct_no_layers" and self.world is not None:  # retina below the depth range, needle seen
            w = self.world
            below = float(img.shape[1] + 200) - w._ilm.min()
            w.renderer.render_layers(w._ilm + below, w._rpe + below, w._tips, img)
        left -= 1
        if left <= 0:
            self._corrupt.pop(0)
        else:
            self._corrupt[0] = (k, left)
        return img

    def delay_frame(self, now_ns: int) -> bool:
        """True to drop this frame (kept for the OCT process's hook; late frames use ``hold_ns``)."""
        return False

    def hold_ns(self) -> int:
        """How long to hold the frame just acquired before publishing it (``oct_late``), in ns."""
        if not self._late_left:
            return 0
        self._late_left -= 1
        return self.late_ns
