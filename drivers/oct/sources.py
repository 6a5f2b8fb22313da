"""OCT sources: where B5-scans come from (simulation, a recording; a real scanner driver would be another).

API (template method, after python-can's ``BusABC.recv -> _recv_internal``)::

    src = SimOctSource(world, tip_of_t, t0_ns=0)      # or ReplaySource(path, loop=False)
    src.geom, src.frame_period_ns
    fr = src.next_frame(img_out=None, lab_out=None, t_start_ns=None)   # OctFrame, or None at the end
    src.close()                                       # also a context manager

``OctFrame``: ``image`` uint8 (n_slices, n_rows, n_ascans), ``labels`` (or None), ``t_acq_ns`` (mid-acquisition
time stamp), ``frame_seq``, ``truth`` (``GroundTruth`` or None). With ``img_out``/``lab_out`` the volumes are
copied into those arrays (preallocated, C-contiguous uint8) and the frame refers to them.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from retinject.vocab.scan import ScanError, ScanGeometry


@dataclass
class OctFrame:
    image: np.ndarray
    labels: np.ndarray | None
    t_acq_ns: int
    frame_seq: int
    truth: object | None  # drivers.sim.tissue.GroundTruth


class OctSource(ABC):
    """A stream of B5-scans. Subclasses implement ``_next_frame_internal``."""

    geom: ScanGeometry
    frame_period_ns: int | None = None

    def next_frame(self, img_out: np.ndarray | None = None, lab_out: np.ndarray | None = None,
                   t_start_ns: int | None = None) -> OctFrame | None:
        """The next frame, or None when the source has no more."""
        for name, arr in (("img_out", img_out), ("lab_out", lab_out)):
            if arr is not None and (not isinstance(arr, np.ndarray) or arr.shape != self.geom.shape
                                    or arr.dtype != np.uint8 or not arr.flags.c_contiguous or not arr.flags.writeable):
                raise ScanError(f"{name}: expected a writable C-contiguous uint8 array of shape {self.geom.shape}")
        fr = self._next_frame_internal(t_start_ns)
        if fr is None:
            return None
        if img_out is not None:
            img_out[...] = fr.image
            fr.image = img_out
        if lab_out is not None and fr.labels is not None:
            lab_out[...] = fr.labels
            fr.labels = lab_out
        return fr

    @abstractmethod
    def _next_frame_internal(self, t_start_ns: int | None) -> OctFrame | None: ...

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SimOctSource(OctSource):
    """Frames from a ``SimWorld``: back-to-back acquisitions from ``t0_ns``, or at ``t_start_ns`` when given
    (lockstep runners pass their clock). ``tip_of_t(t_ns) -> xyz m`` gives the needle tip."""

    def __init__(self, world, tip_of_t, t0_ns: int = 0, labels: bool = True):
        self.world = world
        self.geom = world.geom
        self.frame_period_ns = world.frame_period_ns
        self.tip_of_t = tip_of_t
        self._next_t = int(t0_ns)
        self.labels = labels
        self.last_sim_frame = None

    def _next_frame_internal(self, t_start_ns):
        t = self._next_t if t_start_ns is None else int(t_start_ns)
        f = self.world.acquire(t, self.tip_of_t, labels=self.labels)
        self._next_t = t + self.frame_period_ns
        self.last_sim_frame = f
        return OctFrame(f.image, f.labels, f.t_acq_ns, f.frame_seq, f.truth)


class ReplaySource(OctSource):
    """Frames of a recording, exactly as recorded (time stamps included). ``loop`` restarts at the end
    (time stamps then continue, shifted by the recording's span plus one frame period)."""

    def __init__(self, path, *, loop: bool = False, allow_truncated: bool = True):
        from drivers.oct.recording import RecordingReader

        self.reader = RecordingReader(path, allow_truncated=allow_truncated)
        self.geom = self.reader.geom
        self.loop = loop
        self._it = None
        self._shift = 0
        self._first_t = None
        self._last_t = None
        self.frame_period_ns = None
        self._open()

    @property
    def truncated(self) -> str | None:
        return self.reader.truncated

    def _open(self):
        self._it = self.reader.frames()

    def _next_frame_internal(self, t_start_ns):
        from drivers.oct.recording import ground_truth_from_dict

        try:
            r = next(self._it)
        except StopIteration:
            if not self.loop or self._first_t is None:
                return None
            period = self.frame_period_ns or 0
            self._shift += self._last_t - self._first_t + period
            self._open()
            r = next(self._it)
        if self._first_t is None:
            self._first_t = r.t_acq_ns
        elif self._last_t is not None and self.frame_period_ns is None and self._shift == 0:
            self.frame_period_ns = r.t_acq_ns - self._last_t
        if self._shift == 0:
            self._last_t = r.t_acq_ns
        truth = ground_truth_from_dict(r.truth) if r.truth is not None else None
        return OctFrame(r.image, r.labels, r.t_acq_ns + self._shift, r.frame_seq, truth)
