"""A small SDO client for start-up and shutdown: one generator per node, all nodes advanced together.

A *job* is a generator that yields requests and receives the answer frame: ``("sdo", 8 bytes, description)``
(sent to 0x600 + node; the answer from 0x580 + node is sent back into the generator) or ``("sleep", seconds)``.
``sdo_write`` / ``sdo_read`` are such generators for one object (expedited download, expedited or segmented
upload), to be used with ``yield from``; ``run_jobs`` drives one job per node on a bus through the caller's
``send`` / ``recv`` / clock (no threads, no canopen notifier), so several drives are set up in parallel.

Every failure raises ``Cia402StartupError`` naming the node, the object and what the drive answered (its SDO
abort code with the CiA 301 text, ``retinject.drivers.can.sdo_abort.abort_description``).
"""
from __future__ import annotations

import struct
from typing import Callable, Generator

from retinject.drivers.can.sdo_abort import abort_description
from retinject.vocab.cia402 import ABORT_NO_OBJECT, ABORT_NO_SUB, COB_SDO_RX, COB_SDO_TX
from retinject.vocab.errors import UserError

Job = Generator


class Cia402StartupError(UserError):
    """Start-up/shutdown step failed; the message names the node, the object and the drive's answer."""


def sdo_write(nid: int, idx: int, sub: int, fmt: str, value: int, name: str):
    """Job step: expedited download of ``value`` (struct format ``fmt``, at most 4 bytes) to ``idx:sub``."""
    raw = struct.pack(fmt, value)
    n = len(raw)
    req = bytes([0x23 | ((4 - n) << 2), idx & 0xFF, idx >> 8, sub]) + raw + bytes(4 - n)
    desc = f"writing 0x{idx:04X}:{sub} ({name}) = {value}"
    ans = yield ("sdo", req, desc)
    d = ans.data
    if len(d) >= 8 and d[0] == 0x80:
        code = struct.unpack_from("<I", d, 4)[0]
        raise Cia402StartupError(f"node {nid}: {desc}: drive answered {abort_description(code)}")
    if len(d) < 4 or d[0] != 0x60 or (d[1] | d[2] << 8) != idx or d[3] != sub:
        raise Cia402StartupError(f"node {nid}: {desc}: unexpected SDO answer {bytes(d).hex()}")


def sdo_read(nid: int, idx: int, sub: int, fmt: str | None, name: str, missing_ok: bool = False):
    """Job step: upload ``idx:sub``; returns the value (``fmt``) or the raw bytes (``fmt=None``); with
    ``missing_ok`` an object / sub-index the drive does not have gives None."""
    desc = f"reading 0x{idx:04X}:{sub} ({name})"
    ans = yield ("sdo", bytes([0x40, idx & 0xFF, idx >> 8, sub, 0, 0, 0, 0]), desc)
    d = ans.data
    if len(d) >= 8 and d[0] == 0x80:
        code = struct.unpack_from("<I", d, 4)[0]
        if missing_ok and code in (ABORT_NO_OBJECT, ABORT_NO_SUB):
            return None
        raise Cia402StartupError(f"node {nid}: {desc}: drive answered {abort_description(code)}")
    if len(d) < 8 or (d[0] & 0xE0) != 0x40 or (d[1] | d[2] << 8) != idx or d[3] != sub:
        raise Cia402StartupError(f"node {nid}: {desc}: unexpected SDO answer {bytes(d).hex()}")
    if d[0] & 0x02:  # expedited
        n = 4 - ((d[0] >> 2) & 3) if d[0] & 0x01 else 4
        raw = bytes(d[4:4 + n])
    else:  # segmented
        size = struct.unpack_from("<I", d, 4)[0] if d[0] & 0x01 else None
        buf = bytearray()
        t = 0
        while True:
            ans = yield ("sdo", bytes([0x60 | t << 4, 0, 0, 0, 0, 0, 0, 0]), desc + " (segment)")
            s = ans.data
            if len(s) >= 8 and s[0] == 0x80:
                code = struct.unpack_from("<I", s, 4)[0]
                raise Cia402StartupError(f"node {nid}: {desc}: drive answered {abort_description(code)}")
            if len(s) < 8 or (s[0] & 0xE0) != 0 or ((s[0] >> 4) & 1) != t:
                raise Cia402StartupError(f"node {nid}: {desc}: bad SDO segment {bytes(s).hex()}")
            buf += s[1:8 - ((s[0] >> 1) & 7)]
            t ^= 1
            if s[0] & 0x01:
                break
            if len(buf) > 4096:
                raise Cia402StartupError(f"node {nid}: {desc}: answer longer than 4096 bytes")
        raw = bytes(buf[:size] if size is not None else buf)
    if fmt is None:
        return raw
    if len(raw) < struct.calcsize(fmt):
        raise Cia402StartupError(f"node {nid}: {desc}: answered {len(raw)} bytes, expected {struct.calcsize(fmt)}")
    return struct.unpack_from(fmt, raw)[0]


def run_jobs(jobs: dict[int, Job], what: str, timeout: float, *, send: Callable[[int, bytes], None],
             recv: Callable[[float], object], now_s: Callable[[], float], other: Callable[[object], None],
             isolate: bool = False) -> dict[int, object]:
    """Run one job per node (``{node id: generator}``) until all are done; returns ``{node id: result}``.

    ``send(cob, data)`` sends a frame, ``recv(timeout_s)`` returns the next received ``can.Message`` or None,
    ``now_s()`` is the clock of the timeouts (s), ``other(msg)`` sees every frame that is not an awaited answer.
    ``timeout`` (s): per SDO request. ``isolate``: a failing node gets its error (an Exception) as its result
    instead of stopping the others."""
    results: dict[int, object] = {}
    cur: dict[int, tuple] = {}  # node -> (generator, request, deadline, description)

    def advance(nid, gen, answer):
        try:
            req = gen.send(answer)
        except StopIteration as st:
            results[nid] = st.value
            cur.pop(nid, None)
            return
        except Cia402StartupError as e:
            if not isolate:
                raise
            results[nid] = e
            cur.pop(nid, None)
            return
        if req[0] == "sdo":
            send(COB_SDO_RX + nid, req[1])
            cur[nid] = (gen, req, now_s() + timeout, req[2])
        elif req[0] == "sleep":
            cur[nid] = (gen, req, now_s() + req[1], "sleep")

    for nid, gen in jobs.items():
        advance(nid, gen, None)
    while cur:
        m = recv(0.002)
        now = now_s()
        if m is not None:
            cob = m.arbitration_id
            nid = cob - COB_SDO_TX
            if COB_SDO_TX + 1 <= cob <= COB_SDO_TX + 0x7F and nid in cur and cur[nid][1][0] == "sdo" \
                    and not m.is_error_frame:
                req, d = cur[nid][1][1], m.data
                # an answer names the object it answers: one to another request (a response probe of the
                # cycle, still in flight) is not this request's answer
                if len(d) < 4 or bytes(d[1:4]) == req[1:4] or (d[0] & 0xC0) == 0:  # (segments name none)
                    advance(nid, cur[nid][0], m)
            else:
                other(m)
        for nid, (gen, req, deadline, desc) in list(cur.items()):
            if now >= deadline:
                if req[0] == "sleep":
                    advance(nid, gen, None)
                else:
                    gen.close()
                    err = Cia402StartupError(f"node {nid}: no SDO answer to {desc} within {timeout:g} s ({what})")
                    if not isolate:
                        raise err
                    results[nid] = err
                    cur.pop(nid, None)
    return results
