"""OCT sources: where B5-scans come from (the simulator, a recording, a live scanner, a plugin).

The contract every source keeps (template methods, after python-can's ``BusABC.recv -> _recv_internal``)::

    cls = source_class("sim")                      # by name: register_source(), entry points, built-ins
    src = cls.from_config(cfg, clock=clock)        # parameters only, no I/O; cfg duck-typed (never imported here)
    src.open()                                     # connect / open the file; OctSourceError (a UserError) if it can't
    src.geom                                       # ScanGeometry of its volumes (known after open)
    src.frame_period_ns                            # the source's own frame period, int ns > 0 (known after open)
    st = src.read_into(img, timeout_s=0.01)        # img: preallocated C-contiguous uint8 geom.shape, filled in place
    #   -> FrameStamp(t_acq_ns, frame_seq): a whole new volume is in img (t_acq_ns mid-acquisition, on ``clock``)
    #   -> None: no volume within timeout_s (img may hold a partial write: use it only after a FrameStamp)
    #   raises EndOfStream once the source will never deliver again (recording over, closed)
    src.stats                                      # SourceStats: frames, dropped, last_drop_reason, last_drop_t_ns
    src.finite                                     # True for a recording (the daemon waits for its consumers first)
    src.simulator                                  # optional hook (None for real sources): see SimulatorHook
    src.close()                                    # idempotent; also a context manager (``with src: ...``)

Rules for a source (what the daemon's OCT process relies on):

* ``read_into`` never returns a partial or mixed volume; a volume it cannot complete (missing B-scan, bad
  header, wrong size, spans too long) is dropped with ``self._drop(reason)``, and ``read_into`` goes on
  waiting within its timeout. A lost connection is a state (reconnect, count, return None), not an exception.
* ``timeout_s`` bounds the wait (0: poll once; None: block until a volume or the end). The OCT process calls it
  with a few milliseconds and does its other work in between, so a source must not hold the GIL while waiting
  (block in ``select``/``recv_into``/``sleep``, not in a spin).
* Time stamps come from the injected ``clock`` (``clock.now_ns()``), mid-acquisition, and never go back;
  ``frame_seq`` increases (gaps are allowed: they are frames the source dropped).
* Errors of configuration or the device at ``open`` raise ``OctSourceError`` with one clear line.
* Subclasses implement ``from_config``, ``_open``, ``_read_internal(img, timeout_s)`` and, if needed, ``_close``.

Offline use (lockstep runs, recordings, tests): ``next_frame(img_out=None, lab_out=None, t_start_ns=None)``
-> ``OctFrame`` (image, labels or None, t_acq_ns, frame_seq, truth or None) or None at the end; the
simulator and replay sources implement it (without pacing: a lockstep caller owns the time).

Plugins register a class under the entry-point group ``retinject.oct_sources`` (``name = "module:Class"``);
``daemon.oct_source = "<name>"`` selects it (see README, "Plugins for other OCT sources"). A script may also
``register_source(name, cls)`` for its own process. A plugin's own parameters: ``source_options(cfg)`` (the
``daemon.oct_source_options`` key, ``"key=value,key=value"``) or its own configuration section.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from retinject.vocab.errors import UserError
from retinject.vocab.scan import ScanError, ScanGeometry

ENTRY_POINT_GROUP = "retinject.oct_sources"
#: the sources this package ships, used when no entry point of that name is installed (e.g. an older editable
#: install whose metadata predates an entry point)
BUILTIN_SOURCES = {
    "sim": "retinject.drivers.oct.sim_source:SimOctSource",
    "replay": "retinject.drivers.oct.replay_source:ReplaySource",
    "leica": "retinject.drivers.oct.leica:LeicaSource",
}


class OctSourceError(UserError):
    """A source that cannot be built or opened (unknown name, bad parameters, device/file unusable)."""


class EndOfStream(Exception):
    """Raised by ``read_into`` once a source will never deliver another volume (recording over, closed)."""


class FrameStamp(NamedTuple):
    """What ``read_into`` returns with a volume: mid-acquisition time (ns, the source's clock) and its number."""

    t_acq_ns: int
    frame_seq: int


@dataclass
class SourceStats:
    """Counters a source keeps (read by the OCT process for health and telemetry)."""

    frames: int = 0  # volumes delivered by read_into
    dropped: int = 0  # volumes started but not delivered (incomplete, malformed, too slow, ...)
    last_drop_reason: str = ""  # one line: why the last one was dropped
    last_drop_t_ns: int = 0  # when (source clock), 0 never
    reconnects: int = 0  # live sources: connections (re)established after the first


@dataclass
class OctFrame:
    """One frame of the offline API (``next_frame``)."""

    image: np.ndarray
    labels: np.ndarray | None
    t_acq_ns: int
    frame_seq: int
    truth: object | None  # retinject.drivers.sim.tissue.GroundTruth


@runtime_checkable
class SimulatorHook(Protocol):
    """What a simulated source offers beyond the contract (``src.simulator``; None for every real source).
    The daemon's OCT process uses it to move the simulated needle, swap eyes and publish the ground truth."""

    def record_tip(self, t_ns: int, axis_pos_m) -> None:
        """The stage's axis positions (x, y, z m) at ``t_ns``: where the needle is (rendered in later volumes)."""

    def new_eye(self, seed: int, t_ns: int | None = None) -> None:
        """Put in a new eye (``seed``) from ``t_ns`` on (None: as soon as it is ready, ``eye_t_ns`` says when):
        acquisition restarts, no volume mixes two eyes."""

    def last_truth(self):
        """``GroundTruth`` of the last delivered volume (at its mid-acquisition), or None."""

    def truth_at(self, t_ns: int):
        """(tip xyz m, ILM z m, RPE z m) under the needle at ``t_ns`` (for the closest approach to the RPE)."""

    @property
    def eye_seed(self) -> int:
        """Seed of the eye now rendered."""

    @property
    def eye_t_ns(self) -> int:
        """When the current eye's acquisition started (clock ns): frames acquired before belong to another eye."""


class OctSource(ABC):
    """A stream of B5-scans (the contract is in the module docstring)."""

    geom: ScanGeometry
    frame_period_ns: int = 0
    simulator: SimulatorHook | None = None
    finite: bool = False  # a recording: the OCT process starts reading only when its consumers are ready

    def __init__(self, clock=None) -> None:
        if clock is None:
            from retinject.vocab.clock import MonotonicClock

            clock = MonotonicClock()
        self.clock = clock
        self.stats = SourceStats()
        self._opened = False
        self._closed = False

    # -- building ---------------------------------------------------------------------------------
    @classmethod
    @abstractmethod
    def from_config(cls, cfg, *, clock=None) -> "OctSource":
        """A source with its parameters read from the configuration object (duck-typed)."""

    # -- lifecycle --------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the source (connect, read headers); afterwards ``geom`` and ``frame_period_ns`` hold."""
        if self._closed:
            raise OctSourceError(f"{type(self).__name__}: open() after close()")
        if self._opened:
            return
        self._open()
        if not isinstance(getattr(self, "geom", None), ScanGeometry):
            raise OctSourceError(f"{type(self).__name__}: open() left no scan geometry (geom)")
        if not (isinstance(self.frame_period_ns, (int, np.integer)) and self.frame_period_ns > 0):
            raise OctSourceError(f"{type(self).__name__}: frame_period_ns must be a positive int after open(), "
                                 f"got {self.frame_period_ns!r}")
        self.frame_period_ns = int(self.frame_period_ns)
        self._opened = True

    def _open(self) -> None:
        pass

    def read_into(self, img: np.ndarray, timeout_s: float | None = 0.0) -> FrameStamp | None:
        """Wait up to ``timeout_s`` for the next whole volume and write it into ``img`` (see the module docstring)."""
        if self._closed:
            raise EndOfStream(f"{type(self).__name__} is closed")
        if not self._opened:
            self.open()
        g = self.geom
        if (not isinstance(img, np.ndarray) or img.shape != g.shape or img.dtype != np.uint8
                or not img.flags.c_contiguous or not img.flags.writeable):
            raise ScanError(f"read_into: expected a writable C-contiguous uint8 array of shape {g.shape}, got "
                            f"{getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}")
        if timeout_s is not None and not (timeout_s >= 0.0):
            raise ValueError(f"read_into: timeout_s must be >= 0 or None, got {timeout_s!r}")
        st = self._read_internal(img, timeout_s)
        if st is not None:
            self.stats.frames += 1
        return st

    @abstractmethod
    def _read_internal(self, img: np.ndarray, timeout_s: float | None) -> FrameStamp | None:
        """Fill ``img`` with the next volume within ``timeout_s``; None on timeout; raise EndOfStream at the end."""

    def _drop(self, reason: str) -> None:
        """Count a volume that is not delivered (for subclasses)."""
        s = self.stats
        s.dropped += 1
        s.last_drop_reason = reason
        s.last_drop_t_ns = self.clock.now_ns()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._close()

    def _close(self) -> None:
        pass

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()

    # -- offline API (sim, replay) ----------------------------------------------------------------
    def next_frame(self, img_out: np.ndarray | None = None, lab_out: np.ndarray | None = None,
                   t_start_ns: int | None = None) -> OctFrame | None:
        """The next frame without pacing, or None at the end (only where a source implements it)."""
        raise NotImplementedError(f"{type(self).__name__} has no offline next_frame(); use read_into()")

    def _check_out(self, img_out, lab_out) -> None:
        for name, arr in (("img_out", img_out), ("lab_out", lab_out)):
            if arr is not None and (not isinstance(arr, np.ndarray) or arr.shape != self.geom.shape
                                    or arr.dtype != np.uint8 or not arr.flags.c_contiguous or not arr.flags.writeable):
                raise ScanError(f"{name}: expected a writable C-contiguous uint8 array of shape {self.geom.shape}")


# -- registry -------------------------------------------------------------------------------------------
_REGISTERED: dict[str, object] = {}  # register_source(): this process only


def register_source(name: str, target) -> None:
    """Register an ``OctSource`` subclass (or ``"module:Class"``) under ``name`` in this process (scripts, tests);
    it takes precedence over entry points. The daemon's processes are spawned: for them, install an entry point."""
    if not (isinstance(name, str) and name.strip()):
        raise OctSourceError(f"register_source: bad name {name!r}")
    if not (isinstance(target, str) or (isinstance(target, type) and issubclass(target, OctSource))):
        raise OctSourceError(f"register_source({name!r}): {target!r} is neither an OctSource subclass nor 'module:Class'")
    _REGISTERED[name] = target


def _entry_points() -> dict:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_sources() -> list[str]:
    """Names ``source_class`` accepts: installed entry points and the built-ins."""
    return sorted(set(_REGISTERED) | set(_entry_points()) | set(BUILTIN_SOURCES))


def source_class(name: str) -> type[OctSource]:
    """The ``OctSource`` subclass registered as ``name``: ``register_source`` first, then an installed entry point,
    then the built-in table."""
    import importlib

    try:
        eps = _entry_points()
        reg = _REGISTERED.get(name)
        if reg is not None and not isinstance(reg, str):
            target, cls = f"{reg.__module__}:{reg.__qualname__}", reg
        elif reg is None and name in eps:
            target, cls = eps[name].value, eps[name].load()
        elif reg is not None or name in BUILTIN_SOURCES:
            target = reg if reg is not None else BUILTIN_SOURCES[name]
            mod, _, attr = target.partition(":")
            if not mod or not attr:
                raise OctSourceError(f"OCT source {name!r}: {target!r} is not 'module:Class'")
            cls = importlib.import_module(mod)
            for part in attr.split("."):
                cls = getattr(cls, part)
        else:
            raise OctSourceError(f"unknown OCT source {name!r}: installed sources are "
                                 f"{', '.join(available_sources())} (plugins register under the entry-point group "
                                 f"{ENTRY_POINT_GROUP!r})")
    except OctSourceError:
        raise
    except Exception as e:  # a broken plugin: one line naming it
        raise OctSourceError(f"OCT source {name!r} could not be loaded: {type(e).__name__}: {e}") from None
    if not (isinstance(cls, type) and issubclass(cls, OctSource)):
        raise OctSourceError(f"OCT source {name!r} ({target}) is not an OctSource subclass")
    return cls


def source_options(cfg) -> dict[str, str]:
    """``daemon.oct_source_options`` (``"key=value,key=value"``) as a dict: a plugin's parameters."""
    text = str(getattr(getattr(cfg, "daemon", None), "oct_source_options", "") or "")
    out = {}
    for item in filter(None, (x.strip() for x in text.split(","))):
        k, eq, v = item.partition("=")
        if not eq or not k.strip():
            raise OctSourceError(f"daemon.oct_source_options: {item!r} is not key=value")
        out[k.strip()] = v.strip()
    return out


def open_source(name: str, cfg, *, clock=None) -> OctSource:
    """Build the source ``name`` from the configuration and open it."""
    src = source_class(name).from_config(cfg, clock=clock)
    try:
        src.open()
    except BaseException:
        src.close()
        raise
    return src


def __getattr__(name: str):  # the concrete built-ins, imported on first use (``from retinject.drivers.oct.sources import ...``)
    if name == "SimOctSource":
        from retinject.drivers.oct.sim_source import SimOctSource

        return SimOctSource
    if name == "ReplaySource":
        from retinject.drivers.oct.replay_source import ReplaySource

        return ReplaySource
    raise AttributeError(name)
