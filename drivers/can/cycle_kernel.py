"""The CiA 402 master's work in one control cycle, as one Numba kernel (``run_cycle``).

One call does what ``Cia402Master.cycle`` promises: count freshness, read the received frames (TPDO1 position +
velocity, TPDO2 statusword, EMCY, heartbeats, error frames), latch the first fault, check heartbeats, TPDO
timeouts, drive states and the travel limits, limit the set-points (velocity and travel, in drive units), write
the RPDOs and the SYNC / master heartbeat into preallocated wire records, and, on a *raw port*, receive and send
them with plain ``recv``/``send``/``poll`` system calls. It also measures each drive's response latency: every
``can.probe_ms`` an expedited SDO upload of 0x1018:1..4 (the sub-index tags the probe) goes to every drive, and
``can.late_responses`` answers in a row later than ``can.max_response_ms`` (counted when the answer arrives late or
while it is still out) latch CAN_LATENCY. Motion supervision: per axis, the commanded velocity (the set-point sent
the cycle before) is integrated into an expected position; when it and the measured position differ by more
than ``robot.following_window_um`` + the recent peak commanded speed x ``robot.following_lag_ms`` the axis does
not follow (a stalled or decoupled drive, or one that moves by itself) and FOLLOWING_ERROR latches. Detection
of a drive that accepts commands but stands still, at axis speed v: within window / v + lag. A steady delay of
a drive's frames leaves no gap in its TPDOs and fools every other check; a single late answer (a host pause)
does not trip it. Why a kernel: the same logic in Python, with python-can ``Message`` objects and an exception
for every empty socket, cost several times as much per cycle (most of it cold-cache interpreter work after the
2 ms sleep); ``benchmarks/bench_can.py`` prints what the cycle costs on the machine it runs on (``--message-path``
for the python-can path).

Two feeders, one logic:
- raw port (a bus's ``retinject.drivers.can.record_port.RecordPort``, e.g. the ``retinject_uds`` test bus): the kernel
  reads the peers' sockets itself into the receive region and sends the transmit region to every peer (one
  ``send`` per peer). Membership changes, injected bus states and end-of-file are reported back as events that
  ``retinject.drivers.can.cycle_io.PortIO`` hands to the port outside the hot path.
- any other python-can bus (SocketCAN, PEAK, Kvaser, ``virtual``): ``retinject.drivers.can.cycle_io.MessageIO`` packs the
  received ``Message`` objects into the same records, the kernel runs without I/O, then copies the set-points
  into the preallocated messages and sends them.

Records: the 80-byte wire records of ``retinject.drivers.can.wire`` (kind, flags, dlc, state, arbitration id, timestamp,
data); kind 0 = frame, 1 = bus state injection. All memory is preallocated by the master:
- ``buf`` (uint8): receive region ``[0, rx_cap + RX_CHUNK)``, transmit region at ``tx0`` (one record per axis,
  then SYNC if the master produces it, then the master heartbeat), 8 bytes of ``struct pollfd`` at ``poll0``;
- ``S`` (int64): globals ``G_*``, the COB-ID table at ``LUT0`` (kind << 8 | axis, -1), per-axis state rows
  ``A_*`` at ``AX0`` (row r of axis i at ``AX0 + r * n + i``), the raw port's receive / transmit fds;
- ``F`` (float64): parameters ``P_*``, and per-axis position (m) / velocity (m/s) rows at ``FX0``.
Units: positions in counts, velocities in counts/s, times in ns (the loop's clock) unless named otherwise.
"""
from __future__ import annotations

import numba as nb
import numpy as np
from numba.core import types

from retinject.vocab.cia402 import CW_ENABLE_OPERATION, CW_QUICK_STOP, DS402, NMT_OPERATIONAL, state_of_statusword
from retinject.drivers.can.wire import DATA, F_ERR, F_EXT, F_RTR, KIND_FRAME, KIND_STATE, MAX_BATCH, REC, STATE_BUS_OFF
from retinject.vocab.states import Reason

RX_CHUNK = MAX_BATCH * REC  # one recv offers room for the largest packet (MAX_BATCH records): never truncated

# globals in S
G_N, G_REASON, G_FAULT_AXIS, G_FAULT_CODE, G_QS, G_QS_ON_FAULT, G_ACTIVE, G_BUS_STATE = range(8)
G_RX, G_BAD, G_EV, G_CLAMPED, G_COMMANDING, G_OK, G_DROPPED, G_EOF_MASK = range(8, 16)
G_TXGONE_MASK, G_STATE_CODE, G_HB, G_SYNC, G_NTX, G_NRXFD, G_NTXFD, G_LFD = range(16, 24)
G_MAX_DRAIN, G_SEND_ERRORS, G_RAW, G_RX0, G_TX0, G_POLL0 = range(24, 30)
G_PROBE_EVERY, G_PROBE_DUE, G_PROBE_SEQ, G_PROBE_MASK, G_PROBE_SUB, G_LATE_N, G_TMPL0 = range(32, 39)
G_T_PREV, G_FOLLOW = 39, 40  # the previous cycle's time (ns); 1 when its set-points are supervised this cycle
LUT0 = 48
LUT_N = 2048  # 11-bit COB-IDs
AX0 = LUT0 + LUT_N
A_POS, A_VEL, A_SW, A_ST, A_NMT, A_FRESH, A_EMCY, A_HAVE_POS, A_LAST_HB, A_TPDO_NS, A_CMD = range(11)
# response probes (SDO upload of 0x1018:tag+1, tags 0..3): send times (0 = none out), the consecutive late
# answers, which outstanding tags were already counted late (bit mask), the last measured latency (ns)
A_PROBE_T0 = 11
A_LATE, A_COUNTED, A_LAT_NS = 15, 16, 17
NA = 18
N_TAGS = 4
PROBE_INDEX = 0x1018  # identity object: subs 1..4 tag the probes (read at start-up only, never in the cycle)
MAX_FDS = 32  # raw-port fds of each direction (peers beyond are served by the python-can path)
# events (G_EV bits) for Python to handle after the kernel
EV_FAULT, EV_EOF, EV_TXGONE, EV_STATE, EV_NEWCOMER, EV_DROPPED = 1, 2, 4, 8, 16, 32
# parameters in F
P_JUMP_MIN, P_JUMP_PER_NS, P_HB_LIM_NS, P_TPDO_LIM, P_TRAVEL, P_VLIM, P_CPM, P_INV_CPM = range(8)
P_RESP_LIM_NS = 8
P_FE_MIN, P_FE_LAG_S = 9, 10  # following window (counts; <= 0: no motion supervision), lag allowance (s)
FX0 = 12
# per-axis float rows: position (m), velocity (m/s), expected position (counts), decaying peak commanded speed
# (counts/s), following error = expected - measured (counts)
X_POS_M, X_VEL_M_S, X_EXP, X_VPK, X_FE = range(5)
NX = 5

_OE = int(DS402.OPERATION_ENABLED)
_QSA = int(DS402.QUICK_STOP_ACTIVE)
STATE_LUT = np.array([int(state_of_statusword(k)) for k in range(0x70)], np.int64)  # statusword & 0x6F -> DS402
R_BUS_OFF, R_CAN_ERROR, R_BAD_FRAME = int(Reason.BUS_OFF), int(Reason.CAN_ERROR), int(Reason.BAD_FRAME)
R_POSITION_JUMP, R_DRIVE_EMCY, R_TPDO_TIMEOUT = int(Reason.POSITION_JUMP), int(Reason.DRIVE_EMCY), int(Reason.TPDO_TIMEOUT)
R_HEARTBEAT_LOST, R_DRIVE_FAULT = int(Reason.HEARTBEAT_LOST), int(Reason.DRIVE_FAULT)
R_POSITION_LIMIT, R_SPEED_LIMIT = int(Reason.POSITION_LIMIT), int(Reason.SPEED_LIMIT)
R_CAN_LATENCY = int(Reason.CAN_LATENCY)
R_FOLLOWING_ERROR = int(Reason.FOLLOWING_ERROR)

MSG_DONTWAIT, MSG_NOSIGNAL = 0x40, 0x4000
POLLIN = 0x1
EAGAIN, EINTR = 11, 4
# libc by symbol name (resolved when the kernel is loaded, so the compiled kernel can be cached on disk)
_recv = types.ExternalFunction("recv", types.intp(types.int32, types.voidptr, types.uintp, types.int32))
_send = types.ExternalFunction("send", types.intp(types.int32, types.voidptr, types.uintp, types.int32))
_poll = types.ExternalFunction("poll", types.int32(types.voidptr, types.uintp, types.int32))
_errno = types.ExternalFunction("__errno_location", types.CPointer(types.int32)())


def layout(n_axes: int, max_drain: int) -> dict:
    """Sizes and offsets of ``buf``, ``S`` and ``F`` for ``n_axes`` axes and ``max_drain`` frames per cycle.

    Transmit region at ``tx0``: one RPDO per axis, the SYNC, then a tail written each cycle (the master heartbeat
    when due, one response probe per axis when due); templates of the heartbeat and the probes at ``tmpl0``."""
    rx_cap = max_drain * REC
    tx0 = rx_cap + RX_CHUNK
    tmpl0 = tx0 + (2 * n_axes + 2) * REC
    poll0 = tmpl0 + (n_axes + 1) * REC
    fd0 = AX0 + NA * n_axes
    return {"buf": poll0 + 8, "S": fd0 + 2 * MAX_FDS, "F": FX0 + NX * n_axes, "tx0": tx0, "tmpl0": tmpl0,
            "poll0": poll0, "fd0": fd0, "rx_cap": rx_cap}


@nb.njit(cache=True, nogil=True, inline="always")
def _latch(S, reason, axis, code):
    """Latch the first fault (later ones are ignored until the master clears it)."""
    if S[G_REASON] == 0:
        S[G_REASON] = reason
        S[G_FAULT_AXIS] = axis
        S[G_FAULT_CODE] = code
        if S[G_QS_ON_FAULT]:
            S[G_QS] = 1
        S[G_EV] |= EV_FAULT


@nb.njit(cache=True, nogil=True, inline="always")
def _u32(buf, o):
    return np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8) | (np.int64(buf[o + 2]) << 16) | (np.int64(buf[o + 3]) << 24)


@nb.njit(cache=True, nogil=True, inline="always")
def _i32(buf, o):
    v = _u32(buf, o)
    return v - 4294967296 if v >= 2147483648 else v


@nb.njit(cache=True, nogil=True, inline="always")
def _put_cw_vel(buf, o, cw, v):
    buf[o] = cw & 0xFF
    buf[o + 1] = (cw >> 8) & 0xFF
    u = v & 0xFFFFFFFF
    buf[o + 2] = u & 0xFF
    buf[o + 3] = (u >> 8) & 0xFF
    buf[o + 4] = (u >> 16) & 0xFF
    buf[o + 5] = (u >> 24) & 0xFF


@nb.njit(cache=True, nogil=True, inline="always")
def _receive(buf, S, nrx):
    """Raw port: drain every peer socket into the receive region (non-blocking); returns the bytes held."""
    base = buf.ctypes.data
    cap = S[G_MAX_DRAIN] * REC
    fd0 = S[G_RX0]
    for f in range(S[G_NRXFD]):
        fd = np.int32(S[fd0 + f])
        while nrx < cap:
            r = _recv(fd, base + nrx, RX_CHUNK, MSG_DONTWAIT)
            if r > 0:
                if r == REC and buf[nrx] == KIND_STATE:  # an injected bus state: Python applies it
                    S[G_STATE_CODE] = buf[nrx + 3]
                    S[G_EV] |= EV_STATE
                    if buf[nrx + 3] == STATE_BUS_OFF:  # bus-off: the controller hears nothing more
                        return nrx
                    continue
                nrx += r - r % REC
                continue
            if r == 0:  # end of file: the peer left or crashed
                S[G_EOF_MASK] |= np.int64(1) << f
                S[G_EV] |= EV_EOF
            else:
                e = _errno()[0]
                if e != EAGAIN and e != EINTR:
                    S[G_EOF_MASK] |= np.int64(1) << f
                    S[G_EV] |= EV_EOF
            break
    return nrx


@nb.njit(cache=True, nogil=True, inline="always")
def _parse(buf, S, F, nrx, now):
    n = S[G_N]
    jmin, jrate = F[P_JUMP_MIN], F[P_JUMP_PER_NS]
    inv = F[P_INV_CPM]
    for k in range(nrx // REC):
        o = k * REC
        if buf[o] != KIND_FRAME:
            continue
        flags = buf[o + 1]
        dlc = np.int64(buf[o + 2])
        if dlc > 64:
            continue
        arb = _u32(buf, o + 4)
        S[G_RX] += 1
        if flags & F_ERR:
            if arb & 0x40:
                S[G_BUS_STATE] = 2
                _latch(S, R_BUS_OFF, -1, arb)
            elif not arb & 0x100:  # 0x100 = controller restarted
                if S[G_BUS_STATE] < 1:
                    S[G_BUS_STATE] = 1
                _latch(S, R_CAN_ERROR, -1, arb)
            continue
        if flags & (F_EXT | F_RTR) or arb >= LUT_N:
            continue
        ka = S[LUT0 + arb]
        if ka < 0:
            continue
        kind = ka >> 8
        i = ka & 0xFF
        d = o + DATA
        if kind == 1:  # TPDO1: position actual, velocity actual
            if dlc != 8:
                S[G_BAD] += 1
                _latch(S, R_BAD_FRAME, i, arb)
                continue
            pos = _i32(buf, d)
            vel = _i32(buf, d + 4)
            if S[AX0 + A_HAVE_POS * n + i]:
                step = pos - S[AX0 + A_POS * n + i]
                dt_ns = now - S[AX0 + A_TPDO_NS * n + i]
                lim = jmin + jrate * (dt_ns if dt_ns > 0 else 0)  # a caller's clock behind the last TPDO: no time passed
                if step > lim or step < -lim:
                    _latch(S, R_POSITION_JUMP, i, step)
            S[AX0 + A_HAVE_POS * n + i] = 1
            S[AX0 + A_POS * n + i] = pos
            S[AX0 + A_VEL * n + i] = vel
            S[AX0 + A_FRESH * n + i] = 0
            S[AX0 + A_TPDO_NS * n + i] = now
            F[FX0 + X_POS_M * n + i] = pos * inv
            F[FX0 + X_VEL_M_S * n + i] = vel * inv
        elif kind == 2:  # TPDO2: statusword
            if dlc != 2:
                S[G_BAD] += 1
                _latch(S, R_BAD_FRAME, i, arb)
                continue
            sw = np.int64(buf[d]) | (np.int64(buf[d + 1]) << 8)
            if sw != S[AX0 + A_SW * n + i]:
                S[AX0 + A_SW * n + i] = sw
                S[AX0 + A_ST * n + i] = STATE_LUT[sw & 0x6F]
        elif kind == 3:  # EMCY
            if dlc < 2:
                S[G_BAD] += 1
                _latch(S, R_BAD_FRAME, i, arb)
                continue
            code = np.int64(buf[d]) | (np.int64(buf[d + 1]) << 8)
            if code:
                S[AX0 + A_EMCY * n + i] = code
                _latch(S, R_DRIVE_EMCY, i, code)
        elif kind == 4:  # heartbeat
            if dlc < 1:
                S[G_BAD] += 1
                continue
            S[AX0 + A_LAST_HB * n + i] = now
            S[AX0 + A_NMT * n + i] = buf[d]
        else:  # SDO answer: one of our response probes (upload or abort of 0x1018:1..4), others are not ours
            if dlc != 8 or ((buf[d] & 0xE0) != 0x40 and buf[d] != 0x80):
                continue
            if (np.int64(buf[d + 1]) | (np.int64(buf[d + 2]) << 8)) != PROBE_INDEX:
                continue
            tag = np.int64(buf[d + 3]) - 1
            if tag < 0 or tag >= N_TAGS:
                continue
            t_sent = S[AX0 + (A_PROBE_T0 + tag) * n + i]
            if t_sent == 0:
                continue
            lat = now - t_sent
            S[AX0 + (A_PROBE_T0 + tag) * n + i] = 0
            S[AX0 + A_LAT_NS * n + i] = lat
            bit = np.int64(1) << tag
            cm = S[AX0 + A_COUNTED * n + i]
            if cm & bit:  # already counted late while outstanding
                S[AX0 + A_COUNTED * n + i] = cm & ~bit
            elif lat > F[P_RESP_LIM_NS]:
                S[AX0 + A_LATE * n + i] += 1
            else:
                S[AX0 + A_LATE * n + i] = 0


@nb.njit(cache=True, nogil=True, inline="always")
def _follow(S, F, now):
    """Motion supervision (before this cycle's set-points overwrite ``A_CMD``, which still holds the last
    cycle's): integrate the set-point sent last cycle into the expected position, compare with the measured
    one. Returns False when an axis does not follow (FOLLOWING_ERROR latched, code = the error in counts)."""
    n = S[G_N]
    t_prev = S[G_T_PREV]
    S[G_T_PREV] = now
    lim0 = F[P_FE_MIN]
    lag = F[P_FE_LAG_S]
    on = lim0 > 0.0 and S[G_FOLLOW] != 0 and t_prev > 0 and now > t_prev
    dt = (now - t_prev) * 1e-9 if on else 0.0
    keep = 1.0 - dt / lag if lag > 0.0 else 0.0
    if keep < 0.0:
        keep = 0.0
    ok = True
    for i in range(n):
        pos = np.float64(S[AX0 + A_POS * n + i])
        if not on or S[AX0 + A_HAVE_POS * n + i] == 0:
            F[FX0 + X_EXP * n + i] = pos
            F[FX0 + X_VPK * n + i] = 0.0
            F[FX0 + X_FE * n + i] = 0.0
            continue
        v = np.float64(S[AX0 + A_CMD * n + i])
        exp = F[FX0 + X_EXP * n + i] + v * dt
        av = v if v >= 0.0 else -v
        vpk = F[FX0 + X_VPK * n + i] * keep
        if av > vpk:
            vpk = av
        F[FX0 + X_VPK * n + i] = vpk
        fe = exp - pos
        F[FX0 + X_FE * n + i] = fe
        lim = lim0 + vpk * lag
        if fe > lim or fe < -lim:
            ok = False
            _latch(S, R_FOLLOWING_ERROR, i, np.int64(fe))
        F[FX0 + X_EXP * n + i] = exp
    return ok


@nb.njit(cache=True, nogil=True, inline="always")
def _send_all(buf, S, ntx):
    """Raw port: send the transmit region to every peer, unless a participant is waiting to join (then Python
    accepts it first, so that it gets this cycle's frames too, as on a real bus)."""
    base = buf.ctypes.data
    p = S[G_POLL0]
    lfd = S[G_LFD]
    if lfd >= 0:
        buf[p] = lfd & 0xFF
        buf[p + 1] = (lfd >> 8) & 0xFF
        buf[p + 2] = (lfd >> 16) & 0xFF
        buf[p + 3] = (lfd >> 24) & 0xFF
        buf[p + 4] = POLLIN
        buf[p + 5] = 0
        buf[p + 6] = 0
        buf[p + 7] = 0
        if _poll(base + p, 1, 0) > 0 and buf[p + 6] & POLLIN:
            S[G_EV] |= EV_NEWCOMER
            return
    t0 = S[G_TX0]
    fd0 = S[G_RX0] + MAX_FDS
    for f in range(S[G_NTXFD]):
        r = _send(np.int32(S[fd0 + f]), base + t0, ntx, MSG_DONTWAIT | MSG_NOSIGNAL)
        if r < 0:
            e = _errno()[0]
            if e == EAGAIN:
                S[G_DROPPED] += 1
                S[G_EV] |= EV_DROPPED
            elif e != EINTR:
                S[G_TXGONE_MASK] |= np.int64(1) << f
                S[G_EV] |= EV_TXGONE


@nb.njit(cache=True, nogil=True)
def run_cycle(buf, S, F, vin, nrx, now):
    """One control cycle (see the module docstring). ``vin``: (n,) commanded axis velocities in m/s (used only
    when ``S[G_ACTIVE]``); ``nrx``: bytes of records Python already put in the receive region; ``now``: ns.
    With ``S[G_RAW]`` the kernel also receives and sends on the raw port. Returns the transmit bytes."""
    n = S[G_N]
    for i in range(n):
        S[AX0 + A_FRESH * n + i] += 1
    if S[G_RAW]:
        nrx = _receive(buf, S, nrx)
    _parse(buf, S, F, nrx, now)
    ok = _follow(S, F, now)
    hb_lim = F[P_HB_LIM_NS]
    tpdo_lim = F[P_TPDO_LIM]
    travel = F[P_TRAVEL]
    qs = S[G_QS] != 0
    for i in range(n):
        fresh = S[AX0 + A_FRESH * n + i]
        if fresh > tpdo_lim:
            ok = False
            _latch(S, R_TPDO_TIMEOUT, i, fresh)
        nmt = S[AX0 + A_NMT * n + i]
        if now - S[AX0 + A_LAST_HB * n + i] > hb_lim:
            ok = False
            _latch(S, R_HEARTBEAT_LOST, i, 0)
        elif nmt != NMT_OPERATIONAL:
            ok = False
            _latch(S, R_DRIVE_FAULT, i, nmt)
        st = S[AX0 + A_ST * n + i]
        if st != _OE and not (qs and st == _QSA):
            ok = False
            _latch(S, R_DRIVE_FAULT, i, S[AX0 + A_SW * n + i])
        pos = S[AX0 + A_POS * n + i]
        if pos > travel or pos < -travel:
            _latch(S, R_POSITION_LIMIT, i, 0)
        if S[G_PROBE_EVERY] > 0:  # a steady link latency: every answer late, several in a row
            for tag in range(N_TAGS):
                t_sent = S[AX0 + (A_PROBE_T0 + tag) * n + i]
                bit = np.int64(1) << tag
                if t_sent != 0 and not S[AX0 + A_COUNTED * n + i] & bit and now - t_sent > F[P_RESP_LIM_NS]:
                    S[AX0 + A_COUNTED * n + i] |= bit
                    S[AX0 + A_LATE * n + i] += 1
            if S[AX0 + A_LATE * n + i] >= S[G_LATE_N]:
                ok = False
                lat = S[AX0 + A_LAT_NS * n + i]
                for tag in range(N_TAGS):
                    t_sent = S[AX0 + (A_PROBE_T0 + tag) * n + i]
                    if t_sent != 0 and now - t_sent > lat:
                        lat = now - t_sent
                _latch(S, R_CAN_LATENCY, i, lat // 1000000)
    qs = S[G_QS] != 0
    commanding = S[G_ACTIVE] != 0 and not qs and S[G_REASON] == 0
    clamped = False
    cw = CW_QUICK_STOP if qs else CW_ENABLE_OPERATION
    vlim = F[P_VLIM]
    cpm = F[P_CPM]
    t0 = S[G_TX0]
    for i in range(n):
        vi = 0
        if commanding:
            v = vin[i] * cpm
            if v != v or v == np.inf or v == -np.inf:
                v = 0.0
                clamped = True
                _latch(S, R_SPEED_LIMIT, i, 0)
            elif v > vlim or v < -vlim:
                v = vlim if v > 0 else -vlim
                clamped = True
                _latch(S, R_SPEED_LIMIT, i, 0)
            pos = S[AX0 + A_POS * n + i]
            if (pos >= travel and v > 0) or (pos <= -travel and v < 0):
                v = 0.0
                clamped = True
                _latch(S, R_POSITION_LIMIT, i, 0)
            vi = np.int64(np.rint(v))
        S[AX0 + A_CMD * n + i] = vi
        _put_cw_vel(buf, t0 + i * REC + DATA, cw, vi)
    if S[G_QS] and not qs:  # a fault latched while checking the set-points: stop now, not next cycle
        for i in range(n):
            S[AX0 + A_CMD * n + i] = 0
            _put_cw_vel(buf, t0 + i * REC + DATA, CW_QUICK_STOP, 0)
    # the tail: master heartbeat when due, then one response probe per axis when due
    o = t0 + (n + S[G_SYNC]) * REC
    tm = S[G_TMPL0]
    if S[G_HB]:
        for b in range(REC):
            buf[o + b] = buf[tm + b]
        o += REC
    S[G_PROBE_MASK] = 0
    if S[G_PROBE_EVERY] > 0:
        S[G_PROBE_DUE] -= 1
        if S[G_PROBE_DUE] <= 0:
            S[G_PROBE_DUE] = S[G_PROBE_EVERY]
            tag = S[G_PROBE_SEQ] % N_TAGS
            S[G_PROBE_SEQ] += 1
            S[G_PROBE_SUB] = tag + 1
            for i in range(n):
                if S[AX0 + (A_PROBE_T0 + tag) * n + i] != 0:  # that tag is still out (counted late): skip
                    continue
                src = tm + (1 + i) * REC
                for b in range(REC):
                    buf[o + b] = buf[src + b]
                buf[o + DATA + 3] = tag + 1
                o += REC
                S[AX0 + (A_PROBE_T0 + tag) * n + i] = now if now != 0 else 1
                S[G_PROBE_MASK] |= np.int64(1) << i
    ntx = o - t0
    S[G_NTX] = ntx
    if S[G_RAW]:
        _send_all(buf, S, ntx)
    S[G_CLAMPED] = clamped
    S[G_COMMANDING] = commanding
    S[G_FOLLOW] = 1 if (S[G_QS] == 0 and S[G_REASON] == 0) else 0  # next cycle checks these set-points
    S[G_OK] = ok and S[G_REASON] == 0
    return ntx


def warm() -> None:
    """Load (or compile) the kernel now, outside the real-time loop: the first call in a process costs ~40 ms."""
    lay = layout(1, 8)
    buf, S, F = np.zeros(lay["buf"], np.uint8), np.zeros(lay["S"], np.int64), np.zeros(lay["F"])
    S[G_N], S[G_MAX_DRAIN], S[G_RX0], S[G_TX0], S[G_POLL0], S[G_LFD] = 1, 8, lay["fd0"], lay["tx0"], lay["poll0"], -1
    S[G_TMPL0], S[G_PROBE_EVERY], S[G_LATE_N] = lay["tmpl0"], 1, 3
    S[LUT0:LUT0 + LUT_N] = -1
    run_cycle(buf, S, F, np.zeros(1), 0, 0)
