"""What the view reads from a running daemon: seqlock reads of its latest-value slots, nothing else.

``DaemonSource`` attaches the run's channels (``retinject.rt.daemon.channels``) and the two blocks the parent made for
the view (``retinject.rt.daemon.viewlink``). It never consumes a ring the parent drains, never writes a slot and never
waits for a writer: a read that keeps meeting a write in progress gives up (the view then shows the previous
value). The tip slice's B-scan is read as one decimated slice (``SeqlockSlot.read_with``), not the whole
volume. Units as in the records: SI (m, s, ns).
"""
from __future__ import annotations

import os

import numpy as np

from retinject.vocab.estimate import ESTIMATE_DTYPE, empty_estimate
from retinject.vocab.records import empty_command
from retinject.rt.daemon import channels as chn
from retinject.rt.daemon.shm import Ring, SeqlockSlot
from retinject.rt.daemon.viewlink import VIEW_EVENT_DTYPE, VIEW_STATS_DTYPE


class DaemonSource:
    """The running daemon as the view sees it. ``poll()`` refreshes the small records and says what is new."""

    def __init__(self, spec: chn.ChannelSpec, stats_slot: str, events_ring: str, image_step: int = 2) -> None:
        self.ch = chn.Channels(spec, create=False)
        self.stats_slot = SeqlockSlot(VIEW_STATS_DTYPE, name=stats_slot, create=False)
        self.events_ring = Ring(VIEW_EVENT_DTYPE, name=events_ring, create=False)
        self.spec = spec
        self.step = max(1, int(image_step))
        self.status = empty_command()
        self.estimate = empty_estimate()
        self.pump = np.zeros((), chn.PUMP_DTYPE)
        self.fault = np.zeros((), chn.FAULT_DTYPE)
        self.insertion = np.zeros((), chn.INSERTION_DTYPE)
        self.insertion["p"] = np.nan
        self.truth = np.zeros((), chn.TRUTH_DTYPE)
        self.stats = np.zeros((), VIEW_STATS_DTYPE)
        self._events = np.zeros(64, VIEW_EVENT_DTYPE)
        self._lab = np.zeros((), chn.labels_dtype(spec.label_shape))
        self._ver = {}
        self.events_seen = 0

    def _fresh(self, name: str, slot: SeqlockSlot, out) -> bool:
        """Read ``slot`` into ``out`` if it was written since the last time; True when ``out`` is new."""
        v = slot.version()
        if v == 0 or v == self._ver.get(name):
            return False
        if slot.read(out) <= 0:
            return False  # torn every retry: try again next poll
        self._ver[name] = v
        return True

    def poll(self) -> dict:
        """Refresh status, estimate, pump, fault, insertion, truth, stats; ``{name: True}`` for what changed."""
        c = self.ch
        new = {}
        for name, slot, out in (("status", c.status, self.status), ("estimate", c.estimate, self.estimate),
                                ("pump", c.pump, self.pump), ("fault", c.fault, self.fault),
                                ("insertion", c.insertion, self.insertion), ("truth", c.truth, self.truth),
                                ("stats", self.stats_slot, self.stats)):
            if self._fresh(name, slot, out):
                new[name] = True
        return new

    def labels(self) -> np.ndarray | None:
        """The newest segmentation (network resolution, (slices, rows, cols)) or None; a copy."""
        if self._fresh("labels", self.ch.labels, self._lab):
            return self._lab["labels"].copy()
        return None

    def labels_seq(self) -> int:
        return int(self._lab["frame_seq"])

    def bscan(self, slice_index: int):
        """``(frame_seq, t_acq_ns, image)`` of one slice of the newest frame, decimated by ``image_step`` in rows
        and A-scans (uint8, a copy), or None."""
        n = self.spec.shape[0]
        k = min(max(int(slice_index), 0), n - 1)
        st = self.step

        def take(rec):
            return int(rec["frame_seq"]), int(rec["t_acq_ns"]), rec["image"][k, ::st, ::st].copy()

        v, got = self.ch.frame.read_with(take)
        return got if v > 0 else None

    def new_events(self) -> list[tuple[int, str, str]]:
        """Daemon events since the last call: ``(t_ns, kind, text)`` (the parent drops them when we lag)."""
        out = []
        while True:
            n = self.events_ring.drain(self._events)
            for r in self._events[:n]:
                out.append((int(r["t_ns"]), r["kind"].decode("ascii", "replace"),
                            r["text"].decode("utf-8", "replace")))
            if n < len(self._events):
                break
        self.events_seen += len(out)
        return out

    def health(self) -> dict:
        rec = np.zeros((), chn.HEALTH_DTYPE)
        out = {}
        for n, slot in self.ch.health.items():
            if slot.read(rec) > 0:
                out[n] = {"stage": int(rec["stage"]), "t_ns": int(rec["t_ns"]),
                          "error": rec["error"][()].decode("utf-8", "replace")}
        return out

    def ring_drops(self) -> dict:
        """Records the real-time producers could not push into the parent's rings (read from the headers)."""
        return {"cycles": int(self.ch.cycle_ring.drops), "frames": int(self.ch.perc_ring.drops)}

    def parent_alive(self, parent_pid: int) -> bool:
        return os.getppid() == parent_pid

    def close(self) -> None:
        for b in (self.stats_slot, self.events_ring):
            try:
                b.close()
            except Exception:
                pass
        self.ch.close()


ESTIMATE_FIELDS = ESTIMATE_DTYPE.names
