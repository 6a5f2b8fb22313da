"""A recording as an ``OctSource`` (``daemon.oct_source = "replay"``, ``daemon.replay_file``).

Real time (``read_into``, the daemon's OCT process): the recorded volumes are delivered at the recording's own
spacing, starting one frame period after the first ``read_into``, and re-stamped on the injected clock:
``t_acq_ns`` = the moment the volume would have been mid-acquisition (delivery time minus half a period), so
the daemon's age checks see them as a live scanner's. When the recording ends, ``read_into`` raises
``EndOfStream`` (the controller then sees the estimates go stale and stops, as with a scanner that stops
sending); with ``loop`` it starts over. ``finite`` is True: the OCT process waits for its consumers before the
first read, so none of the recording goes unseen.

Offline (``next_frame``): the frames exactly as recorded (time stamps, labels, ground truth); ``loop`` restarts
at the end with the time stamps continued (shifted by the recording's span plus one frame period).

``frame_period_ns``: the spacing of the first two recorded frames; for a one-frame recording
``fallback_period_ns`` (``from_config``: ``sim.frame_period_ms``). ``ReplaySource(path)`` opens the file at once
(header and first frames read: a bad file fails here with a ``RecordingError``, a ``UserError``).
"""
from __future__ import annotations

import collections

import numpy as np

from retinject.drivers.oct.sources import EndOfStream, FrameStamp, OctFrame, OctSource, OctSourceError


class ReplaySource(OctSource):
    """Frames of a recording (see the module docstring)."""

    finite = True

    def __init__(self, path, *, loop: bool = False, allow_truncated: bool = True, clock=None,
                 fallback_period_ns: int = 115_000_000) -> None:
        super().__init__(clock)
        from retinject.drivers.oct.recording import RecordingReader

        self.path = str(path)
        self.reader = RecordingReader(path, allow_truncated=allow_truncated)
        self.geom = self.reader.geom
        self.loop = loop
        self._ahead: collections.deque = collections.deque()
        self._it = self.reader.frames()
        self._shift = 0
        self._first_t = None
        self._last_t = None
        self._fill(2)
        if not self._ahead:
            raise OctSourceError(f"{self.path}: the recording holds no frame")
        if len(self._ahead) > 1 and self._ahead[1].t_acq_ns > self._ahead[0].t_acq_ns:
            self.frame_period_ns = int(self._ahead[1].t_acq_ns - self._ahead[0].t_acq_ns)
        else:
            self.frame_period_ns = int(fallback_period_ns)
        self.open()
        self._t_next = None  # real time: when the next volume is due (clock ns); None before the first read
        self._rt_prev_t = None

    @classmethod
    def from_config(cls, cfg, *, clock=None) -> "ReplaySource":
        path = str(cfg.daemon.replay_file)
        if not path:
            raise OctSourceError("daemon.oct_source = replay needs daemon.replay_file (a recording)")
        return cls(path, loop=False, clock=clock, fallback_period_ns=int(round(cfg.sim.frame_period * 1e9)))

    @property
    def truncated(self) -> str | None:
        return self.reader.truncated

    def _fill(self, n: int) -> None:
        """Read ahead until ``n`` frames are buffered (fewer at the end of the recording)."""
        while len(self._ahead) < n and self._it is not None:
            try:
                self._ahead.append(next(self._it))
            except StopIteration:
                self._it = None

    def _take(self):
        """The next recorded frame (None at the end; with ``loop`` the recording starts over)."""
        self._fill(1)
        if not self._ahead:
            if not self.loop or self._first_t is None:
                return None
            self._shift += self._last_t - self._first_t + self.frame_period_ns
            self._it = self.reader.frames()
            self._fill(1)
            if not self._ahead:
                return None
        r = self._ahead.popleft()
        if self._first_t is None:
            self._first_t = r.t_acq_ns
        if self._shift == 0:
            self._last_t = r.t_acq_ns
        return r

    # -- real time ----------------------------------------------------------------------------------
    def _read_internal(self, img, timeout_s):
        clock = self.clock
        now = clock.now_ns()
        if self._t_next is None:
            self._t_next = now + self.frame_period_ns
        self._fill(1)
        if not self._ahead and not self.loop:
            raise EndOfStream(f"{self.path}: end of the recording")
        due = self._t_next
        if now < due:
            if timeout_s is None:
                clock.sleep_until(due)
            elif timeout_s > 0:
                clock.sleep_until(min(due, now + int(timeout_s * 1e9)))
            now = clock.now_ns()
            if now < due:
                return None
        r = self._take()
        if r is None:
            raise EndOfStream(f"{self.path}: end of the recording")
        np.copyto(img, r.image)
        t_rec = r.t_acq_ns + self._shift
        step = self.frame_period_ns
        self._fill(1)
        if self._ahead:
            nxt = self._ahead[0].t_acq_ns + self._shift
            if nxt > t_rec:
                step = nxt - t_rec
        self._t_next = due + step
        return FrameStamp(now - self.frame_period_ns // 2, int(r.frame_seq))

    # -- offline ------------------------------------------------------------------------------------
    def next_frame(self, img_out=None, lab_out=None, t_start_ns=None) -> OctFrame | None:
        from retinject.drivers.oct.recording import ground_truth_from_dict

        self._check_out(img_out, lab_out)
        r = self._take()
        if r is None:
            return None
        image, labels = r.image, r.labels
        if img_out is not None:
            np.copyto(img_out, image)
            image = img_out
        if lab_out is not None and labels is not None:
            np.copyto(lab_out, labels)
            labels = lab_out
        truth = ground_truth_from_dict(r.truth) if r.truth is not None else None
        self.stats.frames += 1
        return OctFrame(image, labels, r.t_acq_ns + self._shift, r.frame_seq, truth)

    def _close(self) -> None:
        self._it = None
        self._ahead.clear()
