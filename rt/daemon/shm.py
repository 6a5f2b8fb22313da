"""Shared memory between the real-time processes: seqlock "latest value" slots and SPSC rings.

Both live in one ``multiprocessing.shared_memory`` block each, with a small header and numpy views, and
are attached by name from another process (``create=False``). No locks, no pickling, no system calls
on the read/write path.

``SeqlockSlot`` -- one record of a numpy structured dtype, one writer, any number of readers. The writer
makes a 64-bit sequence counter odd, copies the record, makes it even again; a reader copies the record
between two reads of the counter and retries when they differ or are odd (torn read). The writer never
waits; a reader gives up after ``max_retries`` and says so (returns -1) rather than spin forever.

``Ring`` -- a lock-free single-producer single-consumer ring of records for telemetry. ``head`` (records
pushed, written only by the producer) and ``tail`` (records consumed, written only by the consumer) are
free-running 64-bit counters; ``push`` never blocks and counts a drop when the ring is full.

Memory ordering (the assumption this code rests on): counters are 8-byte aligned uint64, read and
written through a ``memoryview`` cast to ``'Q'`` (CPython copies the 8 bytes with a fixed-size memcpy,
compiled to one aligned 8-byte load/store (atomic on x86-64 and AArch64). On x86-64 (TSO) stores are
seen by other cores in program order and loads are not reordered with other loads, so "data stores, then
counter store" on one side and "counter load, then data loads" on the other is enough; every numpy
operation is an opaque C call, so the compiler cannot reorder across them either. On a weakly ordered
CPU (ARM, POWER) explicit fences would be needed: ``STRONG_ORDERING`` is False there and the classes
warn once at construction.
"""
from __future__ import annotations

import platform
import threading
import warnings
import zlib
from multiprocessing import resource_tracker, shared_memory

import numpy as np

#: True on CPUs whose store/load ordering makes the seqlock and the ring correct without fences.
STRONG_ORDERING = platform.machine().lower() in ("x86_64", "amd64", "i386", "i686")

_SLOT_MAGIC = 0x52544A534C4F5431  # "RTJSLOT1"
_RING_MAGIC = 0x52544A52494E4731  # "RTJRING1"
_HEADER = 64  # bytes; records start 64-byte aligned
_attach_lock = threading.Lock()
_warned = False


class ShmError(ValueError):
    """Bad name, dtype or layout of a shared-memory channel (message says which and why)."""


def dtype_hash(dtype: np.dtype) -> int:
    """Stable 32-bit fingerprint of a dtype's layout (names, formats, offsets, itemsize)."""
    d = np.dtype(dtype)
    return zlib.crc32(repr((d.descr, d.itemsize)).encode())


def _check_dtype(dtype) -> np.dtype:
    try:
        d = np.dtype(dtype)
    except TypeError as e:
        raise ShmError(f"not a numpy dtype: {dtype!r} ({e})") from None
    if d.names is None:
        raise ShmError(f"expected a structured dtype (with named fields), got {d}")
    if d.hasobject:
        raise ShmError(f"dtype {d} holds Python objects, which cannot live in shared memory")
    if d.itemsize == 0:
        raise ShmError("dtype has zero size")
    return d


def _check_name(name) -> None:
    if name is None:
        return
    if not isinstance(name, str) or not name or "/" in name.lstrip("/") or len(name) > 200:
        raise ShmError(f"bad shared-memory name {name!r}: expected a non-empty string without '/' (<= 200 chars)")


def _open(name: str | None, create: bool, size: int, what: str) -> shared_memory.SharedMemory:
    global _warned
    if not STRONG_ORDERING and not _warned:
        _warned = True
        warnings.warn(f"retinject.rt.daemon.shm: CPU {platform.machine()} is weakly ordered; seqlock/ring need fences here")
    _check_name(name)
    if create:
        try:
            with _attach_lock:  # never inside another thread's attach window (see below)
                return shared_memory.SharedMemory(name=name, create=True, size=size)
        except FileExistsError:
            raise ShmError(f"{what} {name!r} already exists (another daemon running, or a stale block: "
                           f"remove /dev/shm/{name.lstrip('/')})") from None
    if name is None:
        raise ShmError(f"{what}: a name is needed to attach (create=False)")
    # Python 3.11 registers attached blocks with the resource tracker, which would unlink them when the
    # attaching process exits; only the creator owns the block, so suppress that for the attach.
    # (Unregistering afterwards is not an option: forked children share the creator's tracker, and that
    # would drop the creator's registration too.) Creation through this module takes the same lock;
    # SharedMemory blocks created by other code in another thread at this very moment would go untracked.
    with _attach_lock:
        orig = resource_tracker.register
        resource_tracker.register = lambda n, rtype: None if rtype == "shared_memory" else orig(n, rtype)
        try:
            return shared_memory.SharedMemory(name=name, create=False)
        except FileNotFoundError:
            raise ShmError(f"{what} {name!r} does not exist (is the creating process running?)") from None
        finally:
            resource_tracker.register = orig


def _bytes_of(a, dtype: np.dtype):
    """A flat uint8 view of a C-contiguous array (any shape) of ``dtype``, or None (then copy field-wise)."""
    if isinstance(a, np.ndarray) and a.dtype == dtype and a.flags.c_contiguous and a.size >= 1:
        return a.reshape(-1).view(np.uint8)
    return None


class _ViewCache:
    """Remembers the byte view of the last record object seen (identity), so the hot path does not
    build a new view object per call: raw byte copies are ~20x faster than numpy's field-wise copy
    of an aligned structured dtype."""

    __slots__ = ("obj", "view")

    def __init__(self):
        self.obj = None
        self.view = None

    def get(self, a, dtype):
        if a is self.obj:
            return self.view
        v = _bytes_of(a, dtype)
        if v is not None and v.size == dtype.itemsize:
            self.obj, self.view = a, v
            return v
        return None


def _release(m) -> None:
    if isinstance(m, memoryview):
        m.release()


class _Block:
    """Common owner/attach/close/unlink logic."""

    _shm: shared_memory.SharedMemory
    _owner: bool

    @property
    def name(self) -> str:
        """Name to attach from another process."""
        return self._shm.name

    def close(self) -> None:
        """Drop this process's mapping (views become invalid). Idempotent."""
        shm = getattr(self, "_shm", None)
        if shm is None:
            return
        self._release_views()
        try:
            shm.close()
        except BufferError:  # a caller still holds a view; leave the mapping to the GC
            pass

    def unlink(self) -> None:
        """Remove the block's name (creator only; attached processes keep their mapping). Idempotent."""
        if self._owner:
            self._owner = False
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass

    def _release_views(self) -> None:  # pragma: no cover - overridden
        pass

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        self.unlink()

    def _check_header(self, magic: int, what: str, dtype: np.dtype, extra: str = "") -> None:
        h = self._hdr
        if int(h[0]) != magic:
            raise ShmError(f"{what} {self.name!r} is not a retinject {what} (bad magic)")
        if int(h[1]) != dtype.itemsize or int(h[2]) != dtype_hash(dtype):
            raise ShmError(f"{what} {self.name!r} holds a different dtype (itemsize {int(h[1])}, "
                           f"hash {int(h[2]):#x}) than {dtype} (itemsize {dtype.itemsize}, hash {dtype_hash(dtype):#x})"
                           + extra)


class SeqlockSlot(_Block):
    """Single-writer "latest value" slot of one record of ``dtype``.

    Header (uint64): [magic, itemsize, dtype hash, seq]. ``seq`` is even when stable, odd while a
    write is in progress; ``seq // 2`` is the number of completed writes (the "version").
    """

    def __init__(self, dtype, name: str | None = None, create: bool = True, max_retries: int = 1000):
        self.dtype = _check_dtype(dtype)
        self.max_retries = int(max_retries)
        self._owner = bool(create)
        size = _HEADER + self.dtype.itemsize
        self._shm = _open(name, create, size, "seqlock slot")
        if self._shm.size < _HEADER:
            self._shm.close()
            raise ShmError(f"seqlock slot {name!r} is too small to be a seqlock slot")
        self._hdr = np.ndarray((8,), np.uint64, self._shm.buf, 0)
        self._seq = self._shm.buf[24:32].cast("Q")  # counter: one aligned 8-byte load/store
        if not create:
            try:
                self._check_header(_SLOT_MAGIC, "seqlock slot", self.dtype)
                if self._shm.size < size:
                    raise ShmError(f"seqlock slot {name!r} is smaller than its header says")
            except ShmError:
                self.close()
                raise
        self._rec = np.ndarray((), self.dtype, self._shm.buf, _HEADER)
        self._recb = np.ndarray((self.dtype.itemsize,), np.uint8, self._shm.buf, _HEADER)
        self._win = _ViewCache()
        self._rout = _ViewCache()
        if create:
            self._hdr[1] = self.dtype.itemsize
            self._hdr[2] = dtype_hash(self.dtype)
            self._seq[0] = 0
            self._hdr[0] = _SLOT_MAGIC
        self._writing = False
        self.torn = 0  # torn reads seen (and retried) by this process's reader

    def _release_views(self) -> None:
        _release(getattr(self, "_seq", None))
        self._hdr = self._seq = None
        self._rec = self._recb = None
        self._win = self._rout = None

    # -- writer ------------------------------------------------------------------------------------
    def write(self, rec) -> int:
        """Publish ``rec`` (a record or 0-d array of ``dtype``); returns the new version. Never waits."""
        s = self._seq[0]
        b = self._win.get(rec, self.dtype)
        self._seq[0] = s + 1  # odd: write in progress
        if b is not None:
            self._recb[:] = b
        else:
            self._rec[...] = rec
        self._seq[0] = s + 2
        return (s + 2) >> 1

    def begin(self) -> np.ndarray:
        """Start an in-place write: returns the 0-d record view in shared memory to fill. Then ``commit()``."""
        if self._writing:
            raise RuntimeError("SeqlockSlot.begin() called twice without commit()")
        self._writing = True
        self._seq[0] = self._seq[0] + 1
        return self._rec

    def commit(self) -> int:
        """Finish an in-place write; returns the new version."""
        if not self._writing:
            raise RuntimeError("SeqlockSlot.commit() without begin()")
        s = self._seq[0] + 1
        self._seq[0] = s
        self._writing = False
        return s >> 1

    # -- reader ------------------------------------------------------------------------------------
    def read(self, out: np.ndarray) -> int:
        """Copy the newest record into ``out`` (0-d array of ``dtype``).

        Returns the version (completed writes; 0 = never written, ``out`` then holds zeros) or -1 if no
        consistent copy was obtained within ``max_retries`` (``out`` is then undefined)."""
        seq = self._seq
        b = self._rout.get(out, self.dtype)
        src = self._recb if b is not None else self._rec
        dst = b if b is not None else out
        for _ in range(self.max_retries):
            s1 = seq[0]
            if s1 & 1:
                self.torn += 1
                continue
            dst[...] = src
            if seq[0] == s1:
                return s1 >> 1
            self.torn += 1
        return -1

    def read_with(self, take):
        """Seqlock read of a part of the record (a reader that needs one slice of a large image, not all of it):
        ``take(view)`` gets the 0-d record view in shared memory and must return a *copy* of what it needs.
        Returns ``(version, value)``; ``(0, None)`` never written, ``(-1, None)`` no consistent copy within
        ``max_retries``. ``take`` may see a torn record (it is then called again): it must not fail on any bytes."""
        seq = self._seq
        for _ in range(self.max_retries):
            s1 = seq[0]
            if s1 & 1:
                self.torn += 1
                continue
            if s1 == 0:
                return 0, None
            v = take(self._rec)
            if seq[0] == s1:
                return s1 >> 1, v
            self.torn += 1
        return -1, None

    def version(self) -> int:
        """Completed writes so far (cheap: reads only the counter)."""
        return self._seq[0] >> 1


class Ring(_Block):
    """Lock-free single-producer single-consumer ring of ``capacity`` records of ``dtype``.

    Header (uint64): [magic, itemsize, dtype hash, capacity, head, tail, drops]. ``head`` and ``drops``
    are written only by the producer, ``tail`` only by the consumer. When attaching (``create=False``)
    ``capacity`` is ignored and read from the header. Size it with ``capacity_for(rate, seconds)`` so
    that the consumer may stall ``seconds`` without a drop.
    """

    def __init__(self, dtype, capacity: int = 8192, name: str | None = None, create: bool = True):
        self.dtype = _check_dtype(dtype)
        if create and (not isinstance(capacity, (int, np.integer)) or isinstance(capacity, bool) or capacity < 1):
            raise ShmError(f"ring capacity must be a positive integer, got {capacity!r}")
        self._owner = bool(create)
        if create:
            size = _HEADER + self.dtype.itemsize * int(capacity)
            self._shm = _open(name, True, size, "ring")
            self._hdr = np.ndarray((8,), np.uint64, self._shm.buf, 0)
            self._hdr[1] = self.dtype.itemsize
            self._hdr[2] = dtype_hash(self.dtype)
            self._hdr[3] = int(capacity)
            self._hdr[4:7] = 0
            self._hdr[0] = _RING_MAGIC
        else:
            self._shm = _open(name, False, 0, "ring")
            if self._shm.size < _HEADER:
                self._shm.close()
                raise ShmError(f"ring {name!r} is too small to be a ring")
            self._hdr = np.ndarray((8,), np.uint64, self._shm.buf, 0)
            try:
                self._check_header(_RING_MAGIC, "ring", self.dtype)
            except ShmError:
                self.close()
                raise
        self.capacity = int(self._hdr[3])
        if self._shm.size < _HEADER + self.dtype.itemsize * self.capacity:
            self.close()
            raise ShmError(f"ring {name!r} is smaller than its header says")
        self._buf = np.ndarray((self.capacity,), self.dtype, self._shm.buf, _HEADER)
        self._bufb = np.ndarray((self.capacity, self.dtype.itemsize), np.uint8, self._shm.buf, _HEADER)
        self._pin = _ViewCache()
        self._head = self._shm.buf[32:40].cast("Q")  # counters: one aligned 8-byte load/store each
        self._tail = self._shm.buf[40:48].cast("Q")
        self._drops = self._shm.buf[48:56].cast("Q")
        self._claimed = -1

    @staticmethod
    def capacity_for(rate_hz: float, seconds: float = 10.0) -> int:
        """Capacity that holds ``seconds`` of records at ``rate_hz`` (the consumer may stall that long)."""
        return max(16, int(np.ceil(rate_hz * seconds)))

    def _release_views(self) -> None:
        for k in ("_head", "_tail", "_drops"):
            _release(getattr(self, k, None))
        self._hdr = self._buf = self._bufb = self._head = self._tail = self._drops = None
        self._pin = None

    # -- producer ----------------------------------------------------------------------------------
    def push(self, rec) -> bool:
        """Append a copy of ``rec``; False (and one more drop counted) if the ring is full. Never waits."""
        h = self._head[0]
        if h - self._tail[0] >= self.capacity:
            self._drops[0] = self._drops[0] + 1
            return False
        b = self._pin.get(rec, self.dtype)
        if b is not None:
            self._bufb[h % self.capacity] = b
        else:
            self._buf[h % self.capacity] = rec
        self._head[0] = h + 1  # publish after the data (TSO: store order is kept)
        return True

    def claim(self):
        """In-place push: the next free record view to fill, or None (drop counted) if full; then ``publish()``."""
        h = self._head[0]
        if h - self._tail[0] >= self.capacity:
            self._drops[0] = self._drops[0] + 1
            return None
        self._claimed = h
        return self._buf[h % self.capacity]

    def publish(self) -> None:
        """Make the record returned by ``claim()`` visible to the consumer."""
        if self._claimed < 0:
            raise RuntimeError("Ring.publish() without a successful claim()")
        self._head[0] = self._claimed + 1
        self._claimed = -1

    # -- consumer ----------------------------------------------------------------------------------
    def drain(self, out: np.ndarray) -> int:
        """Move up to ``len(out)`` records, oldest first, into ``out[:n]``; returns n."""
        t = self._tail[0]
        n = min(self._head[0] - t, len(out))
        if n <= 0:
            return 0
        i = t % self.capacity
        first = min(n, self.capacity - i)
        ob = _bytes_of(out, self.dtype)
        if ob is not None:
            ob = ob.reshape(len(out), self.dtype.itemsize)
            ob[:first] = self._bufb[i:i + first]
            if n > first:
                ob[first:n] = self._bufb[:n - first]
        else:
            out[:first] = self._buf[i:i + first]
            if n > first:
                out[first:n] = self._buf[:n - first]
        self._tail[0] = t + n  # release the slots after copying
        return n

    # -- either side -------------------------------------------------------------------------------
    @property
    def pushed(self) -> int:
        """Records pushed so far (free-running)."""
        return self._head[0]

    @property
    def drops(self) -> int:
        """Records the producer could not push because the ring was full."""
        return self._drops[0]

    def __len__(self) -> int:
        return self._head[0] - self._tail[0]
