"""Telemetry to MCAP: every control cycle, every frame, events and (decimated) B-scans.

Encoding: **JSON messages with a JSON Schema per channel** (MCAP ``message_encoding="json"``, schema
encoding ``jsonschema``), the combination Foxglove and every ``mcap`` reader open without plugins. The
schema is generated from the record's numpy structured dtype (so any dtype can be logged: the control
process's command/feedback records, ``ESTIMATE_DTYPE`` ...) and carries the exact dtype
(``x-numpy-dtype``), so :func:`read_run` rebuilds identical numpy arrays. Flat numeric records are
encoded with one %-template per dtype (about half the cost of ``json.dumps``). A binary record would be cheaper
but needs a custom decoder in Foxglove. The chunk index is kept packed (``retinject.rt.daemon.mcap_index``).
Non-finite floats (NaN = "not measured") are written as JSON ``null`` and read back as NaN.

Crash safety: the current chunk is closed, written, flushed and ``fsync``-ed every ``flush_interval_s``
(default 0.5 s; call :meth:`TelemetryWriter.tick` from the drain loop), so a crash or SIGKILL loses at
most that much; :func:`read_run` reads a truncated file up to its last complete chunk. :meth:`close`
writes the summary and index. A write error (disk full, directory gone) never raises from ``write_*``:
it sets :attr:`TelemetryWriter.fault` (a one-line reason; the daemon raises ``Reason.TELEMETRY_FAULT``),
counts the dropped messages and ignores further writes.
"""
from __future__ import annotations

import base64
import json
import os
import re
import socket
import time
from pathlib import Path

import numpy as np

from retinject.rt.daemon.mcap_index import pack_chunk_indexes
from retinject.vocab.errors import UserError
from retinject.vocab.estimate import ESTIMATE_DTYPE

# -- record layouts ------------------------------------------------------------------------------------
#: One control cycle (what the control process pushes into its telemetry ring each period). Speeds in
#: m/s, positions in m, times in ns of the injected clock. The daemon may log any other structured
#: dtype instead (the writer is generic); this is the default layout.
CYCLE_DTYPE = np.dtype(
    [
        ("cycle", np.int64),  # consecutive cycle number (no gaps in a complete log)
        ("t_ns", np.int64),  # the cycle's deadline
        ("lateness_ns", np.int64),  # wake-up minus deadline
        ("cost_ns", np.int64),  # previous cycle's work time
        ("missed", np.int64),  # periods skipped so far (overrun policy)
        ("state", np.int32),  # retinject.vocab.states.State
        ("reason", np.int32),  # retinject.vocab.states.Reason of the last transition
        ("v_cmd_m_s", np.float64),  # commanded insertion speed (after Ruckig)
        ("vz_cmd_m_s", np.float64),  # commanded axial (motion compensation) speed
        ("v_meas_m_s", np.float64),  # measured insertion speed (drive feedback)
        ("s_meas_m", np.float64),  # measured insertion travel
        ("z_meas_m", np.float64),  # measured axial offset
        ("tip_z_pred_m", np.float64),  # predicted current tip depth (latency-compensated)
        ("target_z_m", np.float64),  # target layer depth used
        ("ilm_z_m", np.float64),
        ("rpe_z_m", np.float64),
        ("dist_m", np.float64),  # target minus predicted tip (> 0: still above the target)
        ("est_age_ns", np.int64),  # now minus the estimate's t_acq_ns
        ("est_frame_seq", np.int64),  # frame_seq of the estimate used (-1 none)
        ("drives_ok", np.uint8),
        ("quick_stop", np.uint8),
    ],
    align=True,
)

#: One processed frame: the estimate (with its acquisition/segmentation/geometry/publication times) plus
#: the simulator's ground truth where known (NaN otherwise).
FRAME_DTYPE = np.dtype(
    [(n, ESTIMATE_DTYPE.fields[n][0]) for n in ESTIMATE_DTYPE.names]
    + [("gt_tip_z_m", np.float64), ("gt_ilm_z_m", np.float64), ("gt_rpe_z_m", np.float64)],
    align=True,
)

TOPIC_CYCLE = "/control/cycle"
TOPIC_FRAME = "/perception/frame"
TOPIC_EVENTS = "/events"
TOPIC_BSCAN = "/oct/bscan"
TOPIC_LABELS = "/oct/labels"
TOPIC_INSERTION = "/insertion"  # one message when an insertion begins and one when it ends (its outcome)

_INSERTION_SCHEMA = {
    "title": "retinject.Insertion",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer"},
        "index": {"type": "integer", "description": "insertion number in this daemon run, from 0"},
        "event": {"type": "string", "description": "begin | end"},
        "seed": {"type": ["integer", "null"], "description": "simulated eye seed"},
        "target_p": {"type": ["number", "null"]},
        "outcome": {"type": ["object", "null"], "description": "end: final error, success, states ..."},
    },
    "required": ["t_ns", "index", "event"],
}

_NONFINITE = re.compile(r"(?<=[:\[,\s])(?:-?Infinity|NaN)(?=[,\]\}\s])")
_NONFINITE_PY = re.compile(r"(?<=:)(?:nan|-?inf)(?=[,}])")  # str() of a float in the fast template path


class TelemetryError(UserError):
    """Telemetry file cannot be created/read; the message says which file and why."""


def _json_type(dt: np.dtype) -> dict:
    if dt.subdtype is not None:
        base, shape = dt.subdtype
        item = _json_type(base)
        for n in reversed(shape):
            item = {"type": "array", "items": item, "minItems": n, "maxItems": n}
        return item
    k = dt.kind
    if k == "b":
        return {"type": "boolean"}
    if k in "iu":
        return {"type": "integer"}
    if k == "f":
        return {"type": ["number", "null"]}
    if k in "SU":
        return {"type": "string"}
    raise TelemetryError(f"field type {dt} cannot be logged (numbers, bools, fixed strings and arrays of them only)")


def schema_for(dtype: np.dtype, title: str) -> dict:
    """JSON Schema of one record of a structured ``dtype``; ``x-numpy-dtype`` holds the exact layout."""
    dtype = np.dtype(dtype)
    if dtype.names is None:
        raise TelemetryError(f"{title}: expected a structured dtype, got {dtype}")
    props = {n: _json_type(dtype.fields[n][0]) for n in dtype.names}
    return {
        "title": title,
        "type": "object",
        "properties": props,
        "required": list(dtype.names),
        "x-numpy-dtype": {"names": list(dtype.names), "formats": [dtype.fields[n][0].str if dtype.fields[n][0].subdtype is None
                                                                  else [dtype.fields[n][0].subdtype[0].str, list(dtype.fields[n][0].subdtype[1])]
                                                                  for n in dtype.names],
                          "offsets": [dtype.fields[n][1] for n in dtype.names], "itemsize": dtype.itemsize},
    }


def dtype_from_schema(schema: dict) -> np.dtype:
    """Inverse of :func:`schema_for`."""
    d = schema["x-numpy-dtype"]
    fmts = [f if isinstance(f, str) else (f[0], tuple(f[1])) for f in d["formats"]]
    return np.dtype({"names": d["names"], "formats": fmts, "offsets": d["offsets"], "itemsize": d["itemsize"]})


_EVENT_SCHEMA = {
    "title": "retinject.Event",
    "type": "object",
    "properties": {
        "t_ns": {"type": "integer"},
        "kind": {"type": "string", "description": "state | fault | operator | process | info"},
        "text": {"type": "string"},
        "state": {"type": ["string", "null"]},
        "reason": {"type": ["string", "null"]},
    },
    "required": ["t_ns", "kind", "text"],
}
_IMAGE_SCHEMA = {  # foxglove.RawImage (JSON: bytes as base64), plus our own fields
    "title": "foxglove.RawImage",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "width": {"type": "integer"},
        "height": {"type": "integer"},
        "encoding": {"type": "string"},
        "step": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "t_ns": {"type": "integer"},
        "frame_seq": {"type": "integer"},
        "slice": {"type": "integer"},
        "row_step": {"type": "integer", "description": "rows of the full-resolution scan per image row"},
        "col_step": {"type": "integer", "description": "A-scans of the full-resolution scan per image column"},
    },
}


class TelemetryWriter:
    """MCAP writer of numpy records, events and images; see the module doc for encoding and flushing.

    ``time_offset_ns`` is added to record times to form the MCAP log times (default: wall minus
    monotonic at open, so Foxglove shows wall-clock times); record payloads keep their own ns."""

    def __init__(self, path, flush_interval_s: float = 0.5, compression: str = "zstd", fsync: bool = True,
                 time_offset_ns: int | None = None, metadata: dict | None = None):
        from mcap.writer import CompressionType, IndexType, Writer

        self.path = Path(path)
        self.flush_interval_ns = int(flush_interval_s * 1e9)
        self.fsync = fsync
        self.fault: str | None = None
        self.dropped = 0
        self.counts: dict[str, int] = {}
        self._channels: dict[str, tuple[int, np.dtype, str, list, bool]] = {}
        self._last_flush = time.monotonic_ns()
        self._closed = False
        self.time_offset_ns = (time.time_ns() - time.monotonic_ns()) if time_offset_ns is None else int(time_offset_ns)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise TelemetryError(f"telemetry compression {compression!r}: expected zstd, lz4 or none")
        try:
            if not self.path.parent.exists():
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "wb")
        except OSError as e:
            raise TelemetryError(f"cannot create telemetry file {self.path}: {e.strerror or e}") from None
        self._w = Writer(self._f, chunk_size=4 << 20, compression=comp, index_types=IndexType.ALL & ~IndexType.MESSAGE)
        pack_chunk_indexes(self._w)  # no per-chunk message indexes; each chunk's index kept as its record bytes
        self._guard(self._w.start, "retinject", "retinject telemetry")
        meta = {"host": socket.gethostname(), "started_wall": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                "time_offset_ns": str(self.time_offset_ns)}
        meta.update({k: str(v) for k, v in (metadata or {}).items()})
        self._guard(self._w.add_metadata, "retinject.run", meta)
        self._event_ch = self._register(TOPIC_EVENTS, _EVENT_SCHEMA, "retinject.Event")
        self._img_ch: dict[str, int] = {}
        self.flush()
        if self.fault:
            raise TelemetryError(self.fault)

    # -- internals ---------------------------------------------------------------------------------
    def _guard(self, fn, *a, **kw):
        """Run a writer call; on an OS error record the fault (first one wins) and return None."""
        if self.fault is not None:
            return None
        try:
            return fn(*a, **kw)
        except (OSError, ValueError) as e:  # ValueError: write to a closed file
            self.fault = f"telemetry write to {self.path} failed: {getattr(e, 'strerror', None) or e}"
            return None

    def _register(self, topic: str, schema: dict, name: str) -> int:
        sid = self._guard(self._w.register_schema, name=name, encoding="jsonschema", data=json.dumps(schema).encode())
        cid = self._guard(self._w.register_channel, topic=topic, message_encoding="json", schema_id=sid or 0)
        self.counts[topic] = 0
        return cid or 0

    def _add(self, cid: int, topic: str, t_ns: int, data: bytes, seq: int = 0) -> None:
        if self.fault is not None or self._closed:
            self.dropped += 1
            return
        lt = max(0, int(t_ns) + self.time_offset_ns)
        if self._guard(self._w.add_message, channel_id=cid, log_time=lt, publish_time=lt, data=data,
                       sequence=seq & 0xFFFFFFFF) is None and self.fault:
            self.dropped += 1
            return
        self.counts[topic] += 1

    # -- public ------------------------------------------------------------------------------------
    def add_channel(self, topic: str, dtype, time_field: str = "t_ns", title: str | None = None) -> None:
        """Declare a record channel of structured ``dtype``; ``time_field`` (int ns) gives each message's time."""
        dtype = np.dtype(dtype)
        if topic in self._channels or topic in self.counts:
            raise TelemetryError(f"telemetry channel {topic} declared twice")
        schema = schema_for(dtype, title or topic.strip("/").replace("/", "."))
        if time_field not in dtype.names or dtype.fields[time_field][0].kind not in "iu":
            raise TelemetryError(f"{topic}: time field {time_field!r} must be an integer field of the dtype")
        names = list(dtype.names)
        convert = any(dtype.fields[n][0].kind in "SU" or dtype.fields[n][0].subdtype is not None for n in names)
        # flat numeric records: one %-template per dtype (~3x faster than json.dumps of a dict)
        flat = all(dtype.fields[n][0].kind in "iuf" and dtype.fields[n][0].subdtype is None for n in names)
        tmpl = ("{" + ",".join(f"{json.dumps(n)}:%s" for n in names) + "}") if flat else None
        floats = [n for n in names if dtype.fields[n][0].kind == "f"]
        cid = self._register(topic, schema, schema["title"])
        self._channels[topic] = (cid, dtype, time_field, names, convert, tmpl, floats)

    def write_records(self, topic: str, recs: np.ndarray) -> int:
        """Write a batch of records (1-d array of the channel's dtype, e.g. drained from a Ring)."""
        try:
            cid, dtype, tf, names, convert, tmpl, floats = self._channels[topic]
        except KeyError:
            raise TelemetryError(f"telemetry channel {topic} was not declared (add_channel)") from None
        recs = np.atleast_1d(recs)
        if recs.dtype != dtype:
            raise TelemetryError(f"{topic}: records of dtype {recs.dtype} do not match the channel's {dtype}")
        times = recs[tf].tolist()
        seqs = recs[names[0]].tolist() if recs.dtype.fields[names[0]][0].kind in "iu" else [0] * len(recs)
        if tmpl is not None:
            bad = np.zeros(len(recs), bool)
            for n in floats:
                bad |= ~np.isfinite(recs[n])
            for row, t, sq, b in zip(recs.tolist(), times, seqs, bad.tolist()):
                s = tmpl % row
                if b:
                    s = _NONFINITE_PY.sub("null", s)
                self._add(cid, topic, t, s.encode(), sq)
        else:
            dumps = json.dumps
            for row, t, sq in zip(recs.tolist(), times, seqs):
                if convert:
                    row = [v.decode("utf-8", "replace") if isinstance(v, bytes) else
                           (v.tolist() if isinstance(v, np.ndarray) else v) for v in row]
                s = dumps(dict(zip(names, row)), separators=(",", ":"))
                if "N" in s or "I" in s:
                    s = _NONFINITE.sub("null", s)
                self._add(cid, topic, t, s.encode(), sq)
        self.tick()
        return len(recs)

    def write_event(self, t_ns: int, kind: str, text: str, state: str | None = None, reason: str | None = None,
                    **extra) -> None:
        """An event on ``/events``: state transitions, faults, operator commands, process reports."""
        msg = {"t_ns": int(t_ns), "kind": str(kind), "text": str(text), "state": state, "reason": reason}
        msg.update(extra)
        self._add(self._event_ch, TOPIC_EVENTS, t_ns, json.dumps(msg, default=str).encode())
        self.tick()

    def write_insertion(self, t_ns: int, index: int, event: str, **fields) -> None:
        """An insertion boundary on ``/insertion`` (``event`` begin | end; ``fields``: seed, target_p, outcome)."""
        if TOPIC_INSERTION not in self.counts:
            self._ins_ch = self._register(TOPIC_INSERTION, _INSERTION_SCHEMA, "retinject.Insertion")
        msg = {"t_ns": int(t_ns), "index": int(index), "event": str(event)}
        msg.update(fields)
        s = json.dumps(msg, default=str)
        if "N" in s or "I" in s:
            s = _NONFINITE.sub("null", s)
        self._add(self._ins_ch, TOPIC_INSERTION, t_ns, s.encode(), int(index))
        self.tick()

    def write_image(self, topic: str, t_ns: int, frame_seq: int, img: np.ndarray, slice_index: int = 0,
                    row_step: int = 1, col_step: int = 1) -> None:
        """A 2-D uint8 image (a B-scan, or its labels) as ``foxglove.RawImage`` mono8."""
        img = np.ascontiguousarray(img)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise TelemetryError(f"{topic}: expected a 2-D uint8 image, got {img.dtype} {img.shape}")
        if topic not in self._img_ch:
            self._img_ch[topic] = self._register(topic, _IMAGE_SCHEMA, "foxglove.RawImage")
        lt = int(t_ns) + self.time_offset_ns
        msg = {"timestamp": {"sec": lt // 1_000_000_000, "nsec": lt % 1_000_000_000}, "frame_id": "oct",
               "width": int(img.shape[1]), "height": int(img.shape[0]), "encoding": "mono8", "step": int(img.shape[1]),
               "data": base64.b64encode(img.tobytes()).decode("ascii"), "t_ns": int(t_ns), "frame_seq": int(frame_seq),
               "slice": int(slice_index), "row_step": int(row_step), "col_step": int(col_step)}
        self._add(self._img_ch[topic], topic, t_ns, json.dumps(msg).encode(), frame_seq)
        self.tick()

    def tick(self, now_ns: int | None = None) -> None:
        """Flush if ``flush_interval_s`` has passed since the last flush (call at >= 2 Hz)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        if now - self._last_flush >= self.flush_interval_ns:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress, write it, flush and fsync: everything so far survives a crash."""
        self._last_flush = time.monotonic_ns()
        if self.fault is not None or self._closed:
            return
        fl = getattr(self._w, "flush", None) or getattr(self._w, "_Writer__finalize_chunk")
        self._guard(fl)
        self._guard(self._f.flush)
        if self.fsync:
            self._guard(os.fsync, self._f.fileno())

    def close(self) -> dict:
        """Write summary and index, close the file. Returns ``summary()``. Idempotent; never raises."""
        if not self._closed:
            self._guard(self._w.finish)
            self._guard(self._f.flush)
            if self.fsync:
                self._guard(os.fsync, self._f.fileno())
            self._closed = True
            try:
                self._f.close()
            except OSError as e:
                self.fault = self.fault or f"telemetry close of {self.path} failed: {e.strerror or e}"
        return self.summary()

    def summary(self) -> dict:
        return {"path": str(self.path), "messages": dict(self.counts), "dropped": self.dropped, "fault": self.fault,
                "closed": self._closed}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RingDrain:
    """Moves records from shared-memory rings to a writer: ``drain_once()`` from the parent at >= 10 Hz.

    ``channels`` maps topic -> (Ring, time_field) or (Ring, time_field, record_dtype): a ``record_dtype`` of the
    ring's item size is the layout written to the file (a view of the ring's records, e.g. ``CYCLE_RECORD`` of the
    control process's ``CYCLE_SLOT``). Buffers are preallocated at the ring's capacity.
    ``tap(topic, records)``: also called with every drained batch (e.g. the soak's statistics; the records are
    a view of the reused buffer: copy what you keep). ``high_water``: the most records found in each ring at
    one drain (its fill level at the worst moment the parent looked), against ``capacity``."""

    def __init__(self, writer: TelemetryWriter, channels: dict, tap=None):
        self.writer = writer
        self.tap = tap
        self.high_water: dict[str, int] = {t: 0 for t in channels}
        self.capacity: dict[str, int] = {t: int(c[0].capacity) for t, c in channels.items()}
        self._items = []
        for topic, (ring, tf, *rec) in channels.items():
            buf = np.zeros(ring.capacity, ring.dtype)
            view = buf.view(rec[0]) if rec and rec[0] is not None else buf
            writer.add_channel(topic, view.dtype, time_field=tf)
            self._items.append((topic, ring, buf, view))

    def drain_once(self) -> int:
        """Drain every ring completely; returns the number of records written."""
        total = 0
        for topic, ring, buf, view in self._items:
            n = ring.drain(buf)
            if n:
                if n > self.high_water[topic]:
                    self.high_water[topic] = n
                self.writer.write_records(topic, view[:n])
                if self.tap is not None:
                    self.tap(topic, view[:n])
                total += n
        self.writer.tick()
        return total

    def drops(self) -> dict:
        """Records each producer could not push (ring full): should stay 0."""
        return {topic: ring.drops for topic, ring, _, _ in self._items}


# -- reading -------------------------------------------------------------------------------------------
def _fill_flat(arr: np.ndarray, decoded: list) -> bool:
    """Fast column fill for flat numeric records whose keys are in dtype order (what the writer
    writes); False (nothing assumed) otherwise, and the caller falls back to per-field lookup."""
    dt = arr.dtype
    names = list(dt.names)
    if not decoded or any(dt.fields[n][0].kind not in "biuf" or dt.fields[n][0].subdtype is not None for n in names):
        return False
    try:
        if any(list(m) != names for m in (decoded[0], decoded[-1])):
            return False
        obj = np.array([tuple(m.values()) for m in decoded], dtype=object)
        if obj.shape != (len(decoded), len(names)):
            return False
        for i, n in enumerate(names):
            arr[n] = obj[:, i].astype(np.float64 if dt.fields[n][0].kind == "f" else dt.fields[n][0])
        return True
    except (TypeError, ValueError, OverflowError):
        return False


def read_run(path, topics: set[str] | None = None, t_range: tuple[int, int] | None = None) -> dict:
    """Read a telemetry file (complete, truncated by a crash, or damaged) into numpy.

    ``t_range`` = (t0_ns, t1_ns): only messages whose record time (monotonic ns, as the records carry it)
    lies in [t0, t1) are decoded (e.g. one insertion of a long run; the file is still streamed once).

    Returns ``{topic: structured array}`` for record channels, ``{"/events": [dict, ...]}``, image topics
    as lists of ``{"t_ns", "frame_seq", "slice", "row_step", "col_step", "image"}``, and ``"_meta"``:
    ``{"truncated": bool, "metadata": {...}, "error": str|None, "damaged": [...], "other_topics": {...}}``.

    Damage is read past, never fatal: a chunk that cannot be decompressed or parsed is skipped (``damaged``
    names its file offset and the error; a chunk whose CRC does not match is parsed anyway and named), a
    message that is not a JSON object of its channel is dropped and counted per topic (``damaged`` entries
    ``{"topic", "messages", "first": "sequence S, log time T ns: error"}``). Channels that are not JSON (the
    B5-scan frames of a ``retinject simulate`` recording) are listed in ``other_topics`` (topic -> message
    encoding) and not decoded here."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    path = Path(path)
    if path.is_dir():
        raise TelemetryError(f"{path} is a directory, not a telemetry file")
    try:
        f = open(path, "rb")
    except OSError as e:
        raise TelemetryError(f"cannot open telemetry file {path}: {e.strerror or e}") from None
    schemas, channels, msgs, meta = {}, {}, {}, {}
    truncated, error, header = False, None, False
    damaged: list[dict] = []
    lo = hi = None  # t_range in log time (the run's time offset added once its metadata is read)

    def take(rec):
        nonlocal header, lo, hi
        if isinstance(rec, Header):
            header = True
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is not None and (topics is None or ch.topic in topics):
                if lo is not None and not lo <= rec.log_time < hi:
                    return
                msgs.setdefault(ch.topic, (ch, []))[1].append(rec)  # the channel as it was when the message came
        elif isinstance(rec, Metadata):
            meta[rec.name] = dict(rec.metadata)
            if t_range is not None and rec.name == "retinject.run":
                off = int(rec.metadata.get("time_offset_ns", 0))
                lo, hi = int(t_range[0]) + off, int(t_range[1]) + off

    with f:
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records:
                if not isinstance(rec, Chunk):
                    take(rec)
                    continue
                where = f"chunk of log time {rec.message_start_time}..{rec.message_end_time} ns"
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as e_crc:  # noqa: BLE001 - decompression / CRC / record errors
                    try:  # a CRC mismatch on an intact structure: keep what still parses, name the chunk
                        inner = breakup_chunk(rec, validate_crc=False)
                        damaged.append({"chunk": where, "error": f"{type(e_crc).__name__}: {e_crc}"[:200],
                                        "kept": "messages that still decode"})
                    except Exception as e:  # noqa: BLE001
                        damaged.append({"chunk": where, "error": f"{type(e).__name__}: {e}"[:200], "kept": "nothing"})
                        continue
                for r in inner:
                    take(r)
        except (McapError, EOFError, OSError, ValueError, KeyError) as e:
            truncated, error = True, f"{type(e).__name__}: {e}"
        except Exception as e:  # zstd/struct errors on a torn tail: keep what was read
            truncated, error = True, f"{type(e).__name__}: {e}"
    if not header:
        raise TelemetryError(f"{path} is not a readable MCAP telemetry file ({error or 'no channels'})")
    out: dict = {"_meta": {"truncated": truncated, "metadata": meta, "error": error, "damaged": damaged,
                           "other_topics": {}}}
    for topic, (ch, recs) in msgs.items():
        if ch.message_encoding != "json":
            out["_meta"]["other_topics"][topic] = ch.message_encoding
            continue
        sch = schemas.get(ch.schema_id)
        try:
            js = json.loads(sch.data) if sch is not None and sch.data else {}
        except ValueError as e:
            damaged.append({"topic": topic, "messages": len(recs), "first": f"schema: {e}"[:200]})
            continue
        datas = [r.data for r in recs]
        try:  # one parse of the whole channel is much cheaper than one per message
            decoded = json.loads(b"[" + b",".join(datas) + b"]")
            if len(decoded) != len(datas):  # a damaged message that parses as two values
                raise ValueError("message count")
        except ValueError:
            decoded = []
            bad, first = 0, None
            for r in recs:
                try:
                    m = json.loads(r.data)
                    if not isinstance(m, dict):
                        raise ValueError(f"a JSON {type(m).__name__}, not an object")
                    decoded.append(m)
                except ValueError as e:
                    bad += 1
                    if first is None:
                        first = f"sequence {r.sequence}, log time {r.log_time} ns: {type(e).__name__}: {e}"[:200]
            if bad:
                damaged.append({"topic": topic, "messages": bad, "first": first})
        if "x-numpy-dtype" in js:
            dt = dtype_from_schema(js)
            decoded = [m for m in decoded if isinstance(m, dict)]
            arr = np.zeros(len(decoded), dt)
            if _fill_flat(arr, decoded):
                out[topic] = arr
                continue
            for n in dt.names:
                col = [m.get(n) for m in decoded]
                kind = dt.fields[n][0].kind
                try:
                    if kind in "SU":
                        arr[n] = [c if isinstance(c, str) else "" for c in col]
                    else:
                        arr[n] = np.array(col, dtype=np.float64 if kind == "f" else None)
                except (TypeError, ValueError, OverflowError):  # damaged values: per record, NaN / 0 where unusable
                    for i, c in enumerate(col):
                        try:
                            arr[n][i] = c
                        except (TypeError, ValueError, OverflowError):
                            arr[n][i] = np.nan if kind == "f" else 0
            out[topic] = arr
        elif js.get("title") == "foxglove.RawImage":
            imgs = []
            bad, first = 0, None
            for m in decoded:
                try:
                    img = np.frombuffer(base64.b64decode(m["data"]), np.uint8).reshape(m["height"], m["width"])
                except (KeyError, TypeError, ValueError) as e:
                    bad += 1
                    first = first or f"image: {type(e).__name__}: {e}"[:200]
                    continue
                imgs.append({"t_ns": m.get("t_ns"), "frame_seq": m.get("frame_seq"), "slice": m.get("slice", 0),
                             "row_step": m.get("row_step", 1), "col_step": m.get("col_step", 1), "image": img})
            if bad:
                damaged.append({"topic": topic, "messages": bad, "first": first})
            out[topic] = imgs
        else:
            out[topic] = decoded
    return out


def describe_damage(meta: dict) -> list[str]:
    """One line per damaged chunk / topic of ``read_run(...)["_meta"]`` (empty when the file is intact)."""
    lines = []
    for d in meta.get("damaged") or []:
        if "chunk" in d:
            lines.append(f"{d['chunk']}: {d['error']} (kept: {d['kept']})")
        else:
            lines.append(f"{d['topic']}: {d['messages']} damaged message(s) skipped, first {d['first']}")
    return lines
