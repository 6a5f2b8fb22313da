"""Fixed-layout records exchanged by the control process: drive feedback in, commands out.

Both are numpy structured dtypes so that one record can sit in a shared-memory seqlock slot and in
telemetry rings. The controller reads and writes *0-d* records (``np.zeros((), FEEDBACK_DTYPE)`` or a
0-d view into shared memory). SI units: m, m/s, m/s^2; times are integer ns of the injected clock.

Feedback (filled by the CAN master / simulated drives, and by the daemon for the pump):
    t_ns            time the drive feedback was sampled
    s_m, v_s_m_s    insertion travel along the needle axis and its velocity (``retinject.rt.kinematics``)
    z_m, v_z_m_s    axial (Z-only, motion compensation) coordinate and its velocity
    drives_ok       1 when every drive is in OPERATION ENABLED without fault
    drive_reason    a ``retinject.vocab.states.Reason`` of a drive/CAN fault (0 none)
    pump_state      a ``PumpState``
    pump_volume_ul  volume infused so far in this injection (ul)
    overruns_1s     control periods missed in the last second

Command (written by ``Controller.step`` every cycle):
    t_ns, cycle        time and cycle counter of this step
    state, reason      supervisor ``State`` and the reason of the last transition
    v_insert_m_s, v_z_m_s, a_insert_m_s2, a_z_m_s2   Ruckig-smoothed set-points
    quick_stop         1 in ESTOP: the driver quick-stops the drives
    pump_cmd           a ``PumpCmd``
    pred_dist_m        predicted signed distance target - tip (axial, m; > 0 target still deeper)
    pred_rel_depth     predicted relative depth of the tip (0 ILM, 1 RPE)
    pred_tip_z_m       predicted tip depth now (scan z, m)
    est_age_ns         age of the estimate in use (now - t_acq), -1 when none
    est_frame_seq      frame_seq of that estimate, -1 when none
    flags              ``CF_*`` bits
    refused_cmd        the last operator ``Command`` refused in this state (0 none)
    travel_m           insertion travel past the ILM contact point (m; 0 before contact)
    target_v_m_s       the law's (clamped) target insertion velocity before smoothing
    eye_z_pred_m       motion compensation: predicted retina axial offset now since START (m; NaN when none)
    motion_sigma_m     its standard deviation (m; NaN when no motion model)
    target_z_m         L_target of the estimate in use (``retinject.vocab.estimate.target_layer_z`` with the
                       controller's p, scan z, m; NaN before one): what telemetry logs as the target layer
"""
from __future__ import annotations

import struct
from enum import IntEnum

import numpy as np


class PumpState(IntEnum):
    UNKNOWN = 0  # no pump / not connected yet
    IDLE = 1  # connected, stopped
    INFUSING = 2
    DONE = 3  # the configured volume has been infused
    FAULT = 4  # stall, alarm, communication lost


class PumpCmd(IntEnum):
    NONE = 0  # leave the pump as it is
    INFUSE = 1  # start (or keep) infusing the configured volume
    STOP = 2  # stop now


# command flags
CF_SPEED_CLAMPED = 1 << 0  # a commanded speed was above safety.v_limit and was clamped
CF_PREDICTED = 1 << 1  # latency compensation applied to the estimate
CF_NEW_ESTIMATE = 1 << 2  # a new estimate arrived this cycle
CF_REFUSED = 1 << 3  # an operator command was refused this cycle
CF_BACKOFF = 1 << 4  # backing off after a depth / RPE envelope stop
CF_MOTION_COMP = 1 << 5  # axial motion compensation active
CF_RUCKIG_FALLBACK = 1 << 6  # Ruckig returned an error; a plain deceleration ramp was used
CF_ESTIMATE_INVALID = 1 << 7  # the newest estimate was invalid (the last valid one is used)
CF_HOLD_SETTLED = 1 << 8  # hold error within tolerance
CF_CONTACTED = 1 << 9  # the tip has reached the ILM in this insertion: travel_m is a measured value
CF_IN_TISSUE = 1 << 10  # the needle may be in the tissue (past the ILM entry point, less RESET_CLEARANCE_M): no reset
CF_AWAIT_ARM = 1 << 11  # homed after a reset, waiting for the next insertion to be armed (new eye, fresh estimates)

FEEDBACK_DTYPE = np.dtype(
    [
        ("t_ns", np.int64),
        ("s_m", np.float64),
        ("v_s_m_s", np.float64),
        ("z_m", np.float64),
        ("v_z_m_s", np.float64),
        ("drives_ok", np.uint8),
        ("drive_reason", np.int32),
        ("pump_state", np.int32),
        ("pump_volume_ul", np.float64),
        ("overruns_1s", np.int32),
    ],
    align=True,
)

COMMAND_DTYPE = np.dtype(
    [
        ("t_ns", np.int64),
        ("cycle", np.int64),
        ("state", np.int32),
        ("reason", np.int32),
        ("v_insert_m_s", np.float64),
        ("v_z_m_s", np.float64),
        ("a_insert_m_s2", np.float64),
        ("a_z_m_s2", np.float64),
        ("quick_stop", np.uint8),
        ("pump_cmd", np.int32),
        ("pred_dist_m", np.float64),
        ("pred_rel_depth", np.float64),
        ("pred_tip_z_m", np.float64),
        ("est_age_ns", np.int64),
        ("est_frame_seq", np.int64),
        ("flags", np.uint32),
        ("refused_cmd", np.int32),
        ("travel_m", np.float64),
        ("target_v_m_s", np.float64),
        ("eye_z_pred_m", np.float64),
        ("motion_sigma_m", np.float64),
        ("target_z_m", np.float64),
    ],
    align=True,
)


def empty_feedback() -> np.ndarray:
    """A zeroed 0-d feedback record (drives not ok, pump unknown)."""
    return np.zeros((), dtype=FEEDBACK_DTYPE)


def empty_command() -> np.ndarray:
    """A zeroed 0-d command record (INIT, no motion), est fields -1 / NaN."""
    rec = np.zeros((), dtype=COMMAND_DTYPE)
    rec["est_age_ns"] = -1
    rec["est_frame_seq"] = -1
    for k in ("pred_dist_m", "pred_rel_depth", "pred_tip_z_m", "eye_z_pred_m", "motion_sigma_m", "target_z_m"):
        rec[k] = np.nan
    return rec


_CODES = {("i", 8): "q", ("i", 4): "i", ("i", 2): "h", ("i", 1): "b", ("u", 8): "Q", ("u", 4): "I", ("u", 2): "H",
          ("u", 1): "B", ("f", 8): "d", ("f", 4): "f", ("b", 1): "?"}


def record_struct(dtype: np.dtype) -> struct.Struct:
    """A ``struct.Struct`` with exactly the byte layout of a flat structured ``dtype`` (padding included),
    so a record can be read/written in one ``unpack_from``/``pack_into`` on its buffer (faster than numpy
    field access, and it allocates nothing that outlives the call)."""
    fmt = "<"
    pos = 0
    for name in dtype.names:
        f, off = dtype.fields[name][:2]
        if (f.kind, f.itemsize) not in _CODES or f.shape:
            raise TypeError(f"field {name!r} of dtype {f} has no struct code")
        if off > pos:
            fmt += f"{off - pos}x"
        fmt += _CODES[(f.kind, f.itemsize)]
        pos = off + f.itemsize
    if dtype.itemsize > pos:
        fmt += f"{dtype.itemsize - pos}x"
    s = struct.Struct(fmt)
    if s.size != dtype.itemsize:
        raise TypeError(f"struct layout {fmt} ({s.size} B) does not match the dtype ({dtype.itemsize} B)")
    return s


def record_buffer(rec, dtype: np.dtype, writable: bool):
    """The memoryview of a single record ``rec`` of ``dtype`` (0-d or one-element, C-contiguous), or None
    when the record cannot be accessed as raw bytes (then numpy field access is used). TypeError when
    ``rec`` is not a record of ``dtype`` at all."""
    if not isinstance(rec, np.ndarray) or rec.dtype != dtype:
        got = rec.dtype if isinstance(rec, np.ndarray) else type(rec).__name__
        raise TypeError(f"expected a record of the control dtype {dtype.names[:3]}..., got {got}")
    if rec.size != 1 or not rec.flags.c_contiguous or (writable and not rec.flags.writeable):
        return None
    return rec.data
