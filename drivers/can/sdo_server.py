"""The simulated drive's object dictionary entries (``ODVar``, from the EDS through ``canopen``) and its SDO
server (``SdoServer``): expedited and segmented upload / download over the drive's values, with the standard
abort codes of ``retinject.vocab.cia402`` (0x06020000 no object, 0x06090011 no sub-index, 0x06010002 read only,
0x06010001 write only, 0x06070010 length, 0x05030000 toggle bit, 0x05040001 command; the drive's own checks add
value range and PDO mapping codes). Block transfers are not supported (answered with 0x05040001).
"""
from __future__ import annotations

import struct
from typing import Callable

from retinject.vocab.cia402 import (ABORT_COMMAND, ABORT_LENGTH, ABORT_NO_OBJECT, ABORT_NO_SUB, ABORT_READ_WO,
                                ABORT_TOGGLE, ABORT_WRITE_RO)

# data type -> struct format (CiA 301 basic types used here)
_FMT = {0x1: "<?", 0x2: "<b", 0x3: "<h", 0x4: "<i", 0x5: "<B", 0x6: "<H", 0x7: "<I", 0x8: "<f"}
_STRUCT = {k: struct.Struct(v) for k, v in _FMT.items()}
_STR_TYPES = (0x9, 0xA, 0xF)  # visible string, octet string, domain


class ODVar:
    """One object-dictionary entry (index, sub-index) as the EDS declares it; ``st``: its struct (numbers)."""

    __slots__ = ("index", "sub", "name", "dt", "access", "default", "lo", "hi", "mappable", "st")

    def __init__(self, v) -> None:
        self.index, self.sub, self.name = v.index, v.subindex, v.name
        self.dt, self.access = v.data_type, v.access_type
        self.default = v.default if v.default is not None else (b"" if v.data_type in _STR_TYPES else 0)
        if v.data_type in _STR_TYPES and isinstance(self.default, str):
            self.default = self.default.encode("latin-1")
        self.lo, self.hi = v.min, v.max
        self.mappable = bool(v.pdo_mappable)
        self.st = _STRUCT.get(v.data_type)

    @property
    def bits(self) -> int:
        return self.st.size * 8 if self.st else 0


def load_object_dictionary(path, node_id: int) -> tuple[dict[tuple[int, int], ODVar], dict[int, list[int]]]:
    """The entries of the EDS at ``path``: ``{(index, sub): ODVar}`` and ``{index: [subs]}``; ``ValueError``
    when the file cannot be read."""
    import canopen

    try:
        od = canopen.import_od(str(path), node_id)
    except Exception as e:  # the EDS parser raises many kinds
        raise ValueError(f"cannot load EDS {path}: {e}") from None
    entries: dict[tuple[int, int], ODVar] = {}
    objects: dict[int, list[int]] = {}
    for obj in od.values():
        items = [obj] if isinstance(obj, canopen.objectdictionary.ODVariable) else list(obj.values())
        for v in items:
            entries[(v.index, v.subindex)] = ODVar(v)
            objects.setdefault(v.index, []).append(v.subindex)
    return entries, objects


class SdoServer:
    """SDO server of one drive. ``entries``/``objects``: its dictionary (``load_object_dictionary``); ``values``:
    its current values; ``write(var, value)`` stores a value with the drive's side effects and returns 0 or an
    abort code; ``tx(data)`` sends an answer (8 bytes, COB-ID 0x580 + node id)."""

    def __init__(self, entries: dict, objects: dict, values: dict, write: Callable[[ODVar, object], int],
                 tx: Callable[[bytes], None]) -> None:
        self._vars = entries
        self._objects = objects
        self.values = values
        self._write = write
        self._tx = tx
        self.transfer = None  # segmented transfer in progress: [kind, index, sub, data, toggle]

    def reset(self) -> None:
        self.transfer = None

    def request(self, d: bytes) -> None:
        """One request frame (8 data bytes) from the client; the answer goes out through ``tx``."""
        if len(d) < 8:
            if len(d) >= 4:
                self._abort(d[1] | d[2] << 8, d[3], ABORT_COMMAND)
            return
        ccs = d[0] >> 5
        idx, sub = d[1] | d[2] << 8, d[3]
        if ccs == 4:  # abort from the client
            self.transfer = None
            return
        if ccs == 1:  # initiate download
            self.transfer = None
            var = self._vars.get((idx, sub))
            code = self._check_access(idx, sub, var, write=True)
            if code:
                return self._abort(idx, sub, code)
            if d[0] & 0x02:  # expedited
                n = 4 - ((d[0] >> 2) & 3) if d[0] & 0x01 else 4
                code = self._store(var, d[4:4 + n])
                if code:
                    return self._abort(idx, sub, code)
            else:
                self.transfer = ["dl", idx, sub, bytearray(), 0]
            self._tx(bytes([0x60, d[1], d[2], sub, 0, 0, 0, 0]))
        elif ccs == 0:  # download segment
            st = self.transfer
            if st is None or st[0] != "dl":
                return self._abort(0, 0, ABORT_COMMAND)
            t = (d[0] >> 4) & 1
            if t != st[4]:
                self.transfer = None
                return self._abort(st[1], st[2], ABORT_TOGGLE)
            n = 7 - ((d[0] >> 1) & 7)
            st[3] += d[1:1 + n]
            st[4] ^= 1
            if d[0] & 0x01:
                self.transfer = None
                code = self._store(self._vars[(st[1], st[2])], bytes(st[3]))
                if code:
                    return self._abort(st[1], st[2], code)
            self._tx(bytes([0x20 | t << 4, 0, 0, 0, 0, 0, 0, 0]))
        elif ccs == 2:  # initiate upload
            self.transfer = None
            var = self._vars.get((idx, sub))
            code = self._check_access(idx, sub, var, write=False)
            if code:
                return self._abort(idx, sub, code)
            raw = self._encode(var)
            if len(raw) <= 4:
                self._tx(bytes([0x43 | ((4 - len(raw)) << 2), d[1], d[2], sub]) + raw + bytes(4 - len(raw)))
            else:
                self.transfer = ["ul", idx, sub, raw, 0]
                self._tx(bytes([0x41, d[1], d[2], sub]) + struct.pack("<I", len(raw)))
        elif ccs == 3:  # upload segment
            st = self.transfer
            if st is None or st[0] != "ul":
                return self._abort(0, 0, ABORT_COMMAND)
            t = (d[0] >> 4) & 1
            if t != st[4]:
                self.transfer = None
                return self._abort(st[1], st[2], ABORT_TOGGLE)
            chunk, st[3] = st[3][:7], st[3][7:]
            last = not st[3]
            st[4] ^= 1
            if last:
                self.transfer = None
            self._tx(bytes([(t << 4) | ((7 - len(chunk)) << 1) | (1 if last else 0)]) + chunk + bytes(7 - len(chunk)))
        else:  # block transfers are not supported
            self.transfer = None
            self._abort(idx, sub, ABORT_COMMAND)

    def _check_access(self, idx: int, sub: int, var, write: bool) -> int:
        if var is None:
            return ABORT_NO_SUB if idx in self._objects else ABORT_NO_OBJECT
        if write and var.access in ("ro", "const"):
            return ABORT_WRITE_RO
        if not write and var.access == "wo":
            return ABORT_READ_WO
        return 0

    def _encode(self, var: ODVar) -> bytes:
        val = self.values[(var.index, var.sub)]
        if var.st is not None:
            return var.st.pack(val)
        return bytes(val) if not isinstance(val, str) else val.encode("latin-1")

    def _store(self, var: ODVar, raw: bytes) -> int:
        if var.st is not None:
            if len(raw) != var.st.size:
                return ABORT_LENGTH
            val = var.st.unpack(raw)[0]
        else:
            val = bytes(raw)
        return self._write(var, val)

    def _abort(self, idx: int, sub: int, code: int) -> None:
        self._tx(struct.pack("<BHBI", 0x80, idx, sub, code))
