"""A fault, as the operator reads it: which drive (node id and axis), which code and what it means, the
reason and the supervisor state it hit.

The control process writes one ``channels.FAULT_DTYPE`` record per fault it enters (``fault`` slot);
``facts(rec, nodes)`` turns it into a dict (JSON-ready: the ``ctl status`` answer, the run summary, the fault
events) and ``message(facts, state)`` into the line a fault event prints, e.g.::

    STOPPING (DRIVE_EMCY) in INSERT: node 1 (axis x): EMCY 0x8700 (sync controller (the drive lost the master's SYNC))
"""
from __future__ import annotations

from retinject.vocab.cia402 import axis_name, drive_fact, emcy_text
from retinject.vocab.states import Reason, State

#: Reasons that come from the CAN master (a drive or the bus); the others are the controller's own.
DRIVE_REASONS = {"DRIVE_FAULT", "DRIVE_EMCY", "HEARTBEAT_LOST", "TPDO_TIMEOUT", "CAN_ERROR", "BUS_OFF",
                 "POSITION_JUMP", "POSITION_LIMIT", "BAD_FRAME", "CAN_LATENCY"}

_REASON_TEXT = {
    "ESTIMATE_STALE": "the newest usable estimate is older than safety.max_estimate_age_frames frame periods",
    "ESTIMATE_INVALID": "safety.max_invalid_frames invalid estimates in a row",
    "NO_NEEDLE": "the needle is not seen in the B5-scan",
    "NO_LAYERS": "ILM / RPE not found under the needle tip",
    "MAX_REL_DEPTH": "the predicted tip deeper than safety.max_rel_depth",
    "RPE_PROXIMITY": "the tip within safety.min_rpe_distance_um of the RPE",
    "MAX_INSERTION": "insertion travel beyond safety.max_insertion_um",
    "SPEED_LIMIT": "commanded speed beyond the limit",
    "RUCKIG_ERROR": "the trajectory generator failed",
    "OVERRUN": "more than safety.max_overruns_per_s missed control periods in one second",
    "SIGNAL": "a signal asked the daemon to stop",
    "PERCEPTION_DEAD": "the perception process died or went silent",
    "EYE_JUMP": "the retina moved more than safety.max_eye_jump_um between two frames",
    "PUMP_FAULT": "the syringe pump reported a fault",
    "TELEMETRY_FAULT": "the telemetry could not be written",
    "WATCHDOG": "a process or the run exceeded its time",
    "BAD_FRAME": "B5-scans refused by perception (blank, saturated or a slice without signal)",
    "IMAGE_NOT_FOLLOWING": ("the needle tip in the B5-scans moved less than half as far as the robot moved it "
                            "(judged over the last safety.image_follow_um of axial travel, median of three frames): a frozen or "
                            "replayed image stream"),
    "MOTION_UNCERTAIN": ("the retina motion prediction's standard deviation passed safety.max_motion_sigma_um "
                         "(no motion measurement for too long: the model coasted)"),
}


def _name(enum, v: int) -> str:
    return enum(v).name if v in enum._value2member_map_ else str(v)


def facts(rec, nodes) -> dict:
    """A ``FAULT_DTYPE`` record as a dict: ``reason``, ``state`` (the state the fault hit), ``cycle``, ``t_ns``,
    and, when the CAN master had latched a fault, ``drive`` {``reason``, ``node``, ``axis``, ``code``,
    ``code_hex``, ``text``} plus ``emcy`` {node: "0xCODE meaning"} for every axis whose last EMCY is not 0."""
    reason = _name(Reason, int(rec["reason"]))
    out = {"reason": reason, "state": _name(State, int(rec["state"])), "cycle": int(rec["cycle"]), "t_ns": int(rec["t_ns"])}
    dr = int(rec["drive_reason"])
    if dr:
        drn = _name(Reason, dr)
        node, axis, code = int(rec["node"]), int(rec["axis"]), int(rec["code"])
        out["drive"] = {"reason": drn, "node": node or None, "axis": axis_name(axis) if axis >= 0 else None,
                        "code": code, "code_hex": f"0x{code & 0xFFFFFFFF:04X}", "text": drive_fact(drn, node, axis, code)}
        if drn == "DRIVE_EMCY":
            out["drive"]["meaning"] = emcy_text(code)
    em = {}
    for i, nid in enumerate(nodes):
        c = int(rec["emcy"][i]) if i < len(rec["emcy"]) else 0
        if c:
            em[str(nid)] = f"0x{c:04X} {emcy_text(c)}"
    if em:
        out["emcy"] = em
    return out


def message(f: dict) -> str:
    """What the fault means, after 'STATE (REASON)': ``in INSERT: node 1 (axis x): EMCY 0x8700 (...)``."""
    text = f"in {f['state']}"
    d = f.get("drive")
    if d and d.get("text"):
        text += f": {d['text']}"
        if d["reason"] != f["reason"]:
            text += f" ({d['reason']})"
    elif f["reason"] in _REASON_TEXT:
        text += f": {_REASON_TEXT[f['reason']]}"
    return text
