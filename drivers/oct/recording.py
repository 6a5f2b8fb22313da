"""B5-scan recordings: MCAP files (https://mcap.dev, the ``mcap`` package), written frame by frame and
readable up to the last complete frame when the writer died mid-file.

API::

    with RecordingWriter(path, geom, labels=True, ground_truth=True, info={...}) as w:
        w.write(image, t_acq_ns, frame_seq, labels=None, truth=None)     # truth: GroundTruth or dict
    rec = RecordingReader(path, allow_truncated=True)   # opens and checks the header; RecordingError if bad
    rec.geom, rec.info, rec.has_labels, rec.has_truth
    for fr in rec.frames(): ...                         # RecordedFrame(image, labels, t_acq_ns, frame_seq, truth)
    rec.truncated                                       # None, or why the file ended early (after iterating)

Layout (format version 1):

* MCAP, no profile, chunked (one chunk per message, zstd), CRCs on; a summary and index at the end when the
  writer closed cleanly. Records are written in the order below, so a truncated file still has the metadata.
* Metadata record ``retinject.scan``: ``format_version`` "1", ``n_slices``, ``n_rows``, ``n_ascans``,
  ``axial_m``, ``lateral_m``, ``slice_m`` (decimal strings, metres), ``dtype`` "uint8".
  Metadata record ``retinject.recording``: free-form strings (``source``, ``seed``, ``config`` as JSON ...).
* Channels (per frame, written in this order; the image last, so a frame is complete once its image is in):
  ``/sim/ground_truth`` (message encoding ``json``, schema ``retinject.GroundTruth`` in ``jsonschema``):
  the ground truth with ``frame_seq`` and ``t_acq_ns`` added;
  ``/oct/labels`` and ``/oct/b5scan`` (message encoding ``retinject.b5``, no schema): a 32-byte
  little-endian header ``struct '<4sIQqHHHBB'`` = magic ``B5F1``, header size (32), frame_seq, t_acq_ns,
  n_slices, n_rows, n_ascans, dtype code (1 = uint8), kind (0 image, 1 labels), then the volume's bytes in
  C order (slice, row, A-scan). Message log and publish time = t_acq_ns; sequence = frame_seq mod 2^32.

Errors: anything unusable (not MCAP, wrong format version, missing metadata, a frame whose header or size
does not match the scan, a corrupt chunk) raises ``RecordingError`` naming the file and the problem. A file that
simply ends early (writer killed) yields every complete frame; then ``truncated`` says where it ended, or, with
``allow_truncated=False``, a ``RecordingError`` is raised there.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Iterator

import numpy as np

from retinject.vocab.errors import UserError
from retinject.vocab.scan import ScanGeometry, ScanError, Spacing

FORMAT_VERSION = "1"
TOPIC_IMAGE = "/oct/b5scan"
TOPIC_LABELS = "/oct/labels"
TOPIC_TRUTH = "/sim/ground_truth"
B5_ENCODING = "retinject.b5"
_HDR = struct.Struct("<4sIQqHHHBB")
_MAGIC = b"B5F1"
_KIND_IMAGE, _KIND_LABELS = 0, 1

GROUND_TRUTH_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "retinject.GroundTruth",
    "type": "object",
    "properties": {
        "frame_seq": {"type": "integer"},
        "t_acq_ns": {"type": "integer"},
        "t_s": {"type": "number", "description": "simulation time, s"},
        "tip_xyz_m": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3},
        "tip_slice": {"type": "integer"},
        "tip_ascan": {"type": "number"},
        "tip_row": {"type": "number"},
        "ilm_z_m": {"type": "number"},
        "rpe_z_m": {"type": "number"},
        "ilm_row": {"type": "number"},
        "rpe_row": {"type": "number"},
        "thickness_m": {"type": "number"},
        "rel_depth": {"type": "number"},
        "punctured": {"type": "boolean"},
        "phase": {"enum": ["outside", "border", "inside"]},
        "indentation_m": {"type": "number"},
        "ilm_rest_z_m": {"type": "number"},
        "eye_motion_z_m": {"type": "number"},
        "puncture_t_s": {"type": ["number", "null"]},
    },
    "required": ["frame_seq", "t_acq_ns", "tip_xyz_m", "ilm_z_m", "rpe_z_m", "rel_depth", "phase"],
}


class RecordingError(UserError):
    """A recording that cannot be read (or written); the message names the file and what is wrong."""


@dataclass
class RecordedFrame:
    image: np.ndarray  # uint8 (n_slices, n_rows, n_ascans), read-only view
    labels: np.ndarray | None
    t_acq_ns: int
    frame_seq: int
    truth: dict | None  # the ground-truth JSON object (GroundTruth.as_dict() + frame_seq, t_acq_ns)


def _geom_meta(geom: ScanGeometry) -> dict[str, str]:
    sp = geom.spacing
    return {
        "format_version": FORMAT_VERSION, "n_slices": str(geom.n_slices), "n_rows": str(geom.n_rows),
        "n_ascans": str(geom.n_ascans), "axial_m": repr(sp.axial_m), "lateral_m": repr(sp.lateral_m),
        "slice_m": repr(sp.slice_m), "dtype": "uint8",
    }


class RecordingWriter:
    """Writes a B5-scan stream to an MCAP file, frame by frame (flushed after each frame)."""

    def __init__(self, path, geom: ScanGeometry, *, labels: bool = False, ground_truth: bool = False,
                 info: dict | None = None, compression: str = "zstd"):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.geom = geom
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise RecordingError(f"{self.path}: unknown compression {compression!r} (zstd, lz4, none)")
        try:
            self._f = open(self.path, "wb")
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot create the recording: {e.strerror or e}") from None
        self._w = Writer(self._f, chunk_size=1, compression=comp)  # one chunk per message: durable frames
        self._w.start(profile="", library="retinject")
        self._w.add_metadata("retinject.scan", _geom_meta(geom))
        self._w.add_metadata("retinject.recording", {str(k): str(v) for k, v in (info or {}).items()})
        self._ch_truth = None
        self._ch_labels = None
        if ground_truth:
            sid = self._w.register_schema("retinject.GroundTruth", "jsonschema",
                                          json.dumps(GROUND_TRUTH_SCHEMA).encode())
            self._ch_truth = self._w.register_channel(TOPIC_TRUTH, "json", sid)
        if labels:
            self._ch_labels = self._w.register_channel(TOPIC_LABELS, B5_ENCODING, 0, {"classes": "0 background, 1 needle, 2 ilm, 3 rpe"})
        self._ch_image = self._w.register_channel(TOPIC_IMAGE, B5_ENCODING, 0)
        self.frames = 0
        self._closed = False

    def _b5(self, vol: np.ndarray, seq: int, t: int, kind: int, what: str) -> bytes:
        g = self.geom
        if not isinstance(vol, np.ndarray) or vol.shape != g.shape or vol.dtype != np.uint8:
            raise ScanError(f"{self.path}: {what} must be uint8 {g.shape}, got "
                            f"{getattr(vol, 'dtype', type(vol).__name__)} {getattr(vol, 'shape', '')}")
        hdr = _HDR.pack(_MAGIC, _HDR.size, seq, t, g.n_slices, g.n_rows, g.n_ascans, 1, kind)
        return hdr + np.ascontiguousarray(vol).tobytes()

    def write(self, image: np.ndarray, t_acq_ns: int, frame_seq: int, labels: np.ndarray | None = None,
              truth=None) -> None:
        """Append one frame (image, and labels / ground truth when the recording has those channels)."""
        if self._closed:
            raise RecordingError(f"{self.path}: recording is closed")
        t, seq = int(t_acq_ns), int(frame_seq)
        if t < 0 or seq < 0:
            raise RecordingError(f"{self.path}: t_acq_ns and frame_seq must be non-negative (got {t}, {seq})")
        if self._ch_truth is not None:
            if truth is None:
                raise RecordingError(f"{self.path}: this recording stores ground truth; frame {seq} has none")
            d = truth.as_dict() if hasattr(truth, "as_dict") else dict(truth)
            d["frame_seq"], d["t_acq_ns"] = seq, t
            self._w.add_message(self._ch_truth, t, json.dumps(d).encode(), t, seq & 0xFFFFFFFF)
        if self._ch_labels is not None:
            if labels is None:
                raise RecordingError(f"{self.path}: this recording stores labels; frame {seq} has none")
            self._w.add_message(self._ch_labels, t, self._b5(labels, seq, t, _KIND_LABELS, "labels"), t, seq & 0xFFFFFFFF)
        self._w.add_message(self._ch_image, t, self._b5(image, seq, t, _KIND_IMAGE, "image"), t, seq & 0xFFFFFFFF)
        self._f.flush()
        self.frames += 1

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._w.finish()
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class _FileBound:
    """A file whose ``read(n)`` never asks for more than the file still holds: a damaged length field inside a
    record (a chunk claiming 24 GiB) would otherwise make the reader allocate that much before finding the end."""

    def __init__(self, f) -> None:
        self._f = f
        f.seek(0, 2)
        self._size = f.tell()
        f.seek(0)

    def read(self, n: int = -1) -> bytes:
        left = self._size - self._f.tell()
        return self._f.read(left if n is None or n < 0 or n > left else n)

    def close(self) -> None:
        self._f.close()


class RecordingReader:
    """Reads a recording written by ``RecordingWriter`` (see the module docstring)."""

    def __init__(self, path, *, allow_truncated: bool = True):
        self.path = Path(path)
        self.allow_truncated = allow_truncated
        self.truncated: str | None = None
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording file")
        with open(self.path, "rb") as f:
            head = f.read(8)
        if head != b"\x89MCAP0\r\n":
            raise RecordingError(f"{self.path}: not an MCAP recording (bad magic bytes)")
        # read the header part (metadata, channels) from the start of the stream
        it = self._records()
        self.info: dict[str, str] = {}
        scan = None
        self._channels: dict[int, str] = {}
        self._pending = []
        for rec in it:
            name = type(rec).__name__
            if name == "Metadata":
                if rec.name == "retinject.scan":
                    scan = dict(rec.metadata)
                elif rec.name == "retinject.recording":
                    self.info = dict(rec.metadata)
            elif name == "Channel":
                self._channels[rec.id] = rec.topic
            elif name == "Message":
                self._pending.append(rec)
                break
        it.close()
        if self.truncated is not None and not self._pending:
            raise RecordingError(f"{self.path}: truncated before its first frame ({self.truncated})")
        if scan is None:
            raise RecordingError(f"{self.path}: missing the retinject.scan metadata (not a retinject recording?)")
        if scan.get("format_version") != FORMAT_VERSION:
            raise RecordingError(f"{self.path}: format version {scan.get('format_version')!r} is not supported "
                                 f"(this build reads {FORMAT_VERSION})")
        try:
            sp = Spacing(float(scan["axial_m"]), float(scan["lateral_m"]), float(scan["slice_m"]))
            self.geom = ScanGeometry(int(scan["n_slices"]), int(scan["n_rows"]), int(scan["n_ascans"]), sp)
        except (KeyError, ValueError) as e:
            raise RecordingError(f"{self.path}: bad retinject.scan metadata: {e}") from None
        if scan.get("dtype") != "uint8":
            raise RecordingError(f"{self.path}: dtype {scan.get('dtype')!r} is not supported (uint8)")
        topics = set(self._channels.values())
        if TOPIC_IMAGE not in topics:
            raise RecordingError(f"{self.path}: no {TOPIC_IMAGE} channel")
        self.has_labels = TOPIC_LABELS in topics
        self.has_truth = TOPIC_TRUTH in topics

    def _records(self):
        from mcap.exceptions import EndOfFile, McapError
        from mcap.stream_reader import StreamReader

        f = _FileBound(open(self.path, "rb"))
        try:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 31)
            try:
                for rec in reader.records:
                    yield rec
            except (EndOfFile, struct.error):
                self.truncated = "the file ends inside a record (the writer stopped before closing it)"
            except McapError as e:
                raise RecordingError(f"{self.path}: corrupt MCAP data: {e}") from None
            except Exception as e:  # decompression and decoding errors of damaged chunks
                if type(e).__name__ in ("ZstdError", "LZ4FrameError") or "compress" in str(e).lower():
                    raise RecordingError(f"{self.path}: corrupt compressed chunk: {e}") from None
                # (OverflowError, MemoryError: a damaged chunk header's uncompressed size of 2^63 or 2^40 bytes,
                # given to the decompressor)
                if isinstance(e, (ValueError, OSError, RuntimeError, OverflowError, MemoryError)):
                    raise RecordingError(f"{self.path}: corrupt MCAP data: {e}") from None
                raise
        finally:
            f.close()

    def _decode(self, data: bytes, kind: int, what: str, seq_hint: int):
        g = self.geom
        if len(data) < _HDR.size:
            raise RecordingError(f"{self.path}: {what} message of frame ~{seq_hint} is shorter than its header")
        magic, hsize, seq, t, ns, nr, na, dt, k = _HDR.unpack_from(data)
        if magic != _MAGIC or hsize != _HDR.size or dt != 1 or k != kind:
            raise RecordingError(f"{self.path}: {what} message of frame ~{seq_hint} has a bad header")
        if (ns, nr, na) != g.shape:
            raise RecordingError(f"{self.path}: frame {seq}: {what} shape {(ns, nr, na)} differs from the scan {g.shape}")
        n = ns * nr * na
        if len(data) != _HDR.size + n:
            raise RecordingError(f"{self.path}: frame {seq}: {what} has {len(data) - _HDR.size} bytes, expected {n}")
        arr = np.frombuffer(data, np.uint8, n, _HDR.size).reshape(g.shape)
        if kind == _KIND_LABELS and n and int(arr.max()) > 3:
            raise RecordingError(f"{self.path}: frame {seq}: label value {int(arr.max())} is not a class (0..3)")
        return arr, int(seq), int(t)

    def frames(self) -> Iterator[RecordedFrame]:
        """Yield the complete frames in order (see the module docstring about truncation)."""
        self.truncated = None
        labels = truth = None
        n = 0
        for rec in self._records():
            name = type(rec).__name__
            if name == "Channel":
                self._channels[rec.id] = rec.topic
                continue
            if name != "Message":
                continue
            topic = self._channels.get(rec.channel_id)
            if topic == TOPIC_TRUTH:
                try:
                    truth = json.loads(rec.data)
                except ValueError as e:
                    raise RecordingError(f"{self.path}: ground truth after frame {n} is not valid JSON: {e}") from None
                if not isinstance(truth, dict) or "frame_seq" not in truth:
                    raise RecordingError(f"{self.path}: ground truth after frame {n} lacks frame_seq")
            elif topic == TOPIC_LABELS:
                labels = self._decode(rec.data, _KIND_LABELS, "labels", n)
            elif topic == TOPIC_IMAGE:
                img, seq, t = self._decode(rec.data, _KIND_IMAGE, "image", n)
                lab = None
                if self.has_labels:
                    if labels is None or labels[1] != seq:
                        raise RecordingError(f"{self.path}: frame {seq} has no labels")
                    lab = labels[0]
                tr = None
                if self.has_truth:
                    if truth is None or truth.get("frame_seq") != seq:
                        raise RecordingError(f"{self.path}: frame {seq} has no ground truth")
                    tr = truth
                labels = truth = None
                n += 1
                yield RecordedFrame(img, lab, t, seq, tr)
        if self.truncated is not None:
            self.truncated = f"truncated after {n} complete frame(s): {self.truncated}"
            if not self.allow_truncated:
                raise RecordingError(f"{self.path}: {self.truncated}")
        if n == 0:
            raise RecordingError(f"{self.path}: contains no complete frame")

    def read_all(self) -> list[RecordedFrame]:
        return list(self.frames())


def ground_truth_from_dict(d: dict):
    """A ``retinject.drivers.sim.tissue.GroundTruth`` from a recorded ground-truth object (extra keys ignored)."""
    from retinject.drivers.sim.tissue import GroundTruth

    names = {f.name for f in fields(GroundTruth)}
    kw = {k: v for k, v in d.items() if k in names}
    kw["tip_xyz_m"] = tuple(kw["tip_xyz_m"])
    return GroundTruth(**kw)
