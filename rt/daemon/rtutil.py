"""Real-time set-up of a process: CPU pinning, SCHED_FIFO, mlockall, and the garbage collector.

``apply_rt`` asks the OS for what the control (or perception) process wants and reports what it got; it
warns -- never fails -- where the OS refuses (no root, no CAP_SYS_NICE, RLIMIT_RTPRIO/MEMLOCK, a CPU that
does not exist), so the same daemon runs unprivileged with ``--no-rt`` or a plain user account. Call it
once at process start, before the loop; call ``freeze_gc()`` right before entering the loop.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os

log = logging.getLogger("retinject.rt")

MCL_CURRENT = 1
MCL_FUTURE = 2
_POLICY_NAMES = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
                 if hasattr(os, n)}


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def mlockall(current: bool = True, future: bool = True) -> tuple[bool, str]:
    """Lock the process's memory (no page faults in the loop). Returns (ok, message)."""
    flags = (MCL_CURRENT if current else 0) | (MCL_FUTURE if future else 0)
    try:
        rc = _libc().mlockall(flags)
    except (OSError, AttributeError) as e:
        return False, f"mlockall unavailable: {e}"
    if rc != 0:
        err = ctypes.get_errno()
        return False, f"mlockall refused: {os.strerror(err)} (errno {err}; raise RLIMIT_MEMLOCK or run as root)"
    return True, "locked"


def munlockall() -> bool:
    """Undo ``mlockall`` (tests, shutdown)."""
    try:
        return _libc().munlockall() == 0
    except (OSError, AttributeError):
        return False


def freeze_gc() -> dict:
    """Before the loop: collect everything, move survivors to the permanent generation, disable the
    collector (reference counting still frees; only cycles leak, and the loop must create none)."""
    t0 = _now()
    gc.collect()
    gc.freeze()
    gc.disable()
    return {"gc_frozen": True, "gc_frozen_objects": gc.get_freeze_count(), "gc_collect_ms": round((_now() - t0) / 1e6, 3)}


def unfreeze_gc() -> None:
    """After the loop: re-enable the collector."""
    gc.unfreeze()
    gc.enable()


def _now() -> int:
    import time

    return time.monotonic_ns()


def current_rt() -> dict:
    """What this process has now: affinity, policy, priority, locked memory (kB)."""
    pol = os.sched_getscheduler(0)
    out = {
        "affinity": sorted(os.sched_getaffinity(0)),
        "policy": _POLICY_NAMES.get(pol, str(pol)),
        "priority": os.sched_getparam(0).sched_priority,
        "locked_kb": None,
        "gc_enabled": gc.isenabled(),
    }
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    out["locked_kb"] = int(line.split()[1])
    except OSError:
        pass
    return out


def rt_throttling() -> dict:
    """The kernel's RT throttling: a FIFO task may run ``runtime_us`` of every ``period_us`` (-1 = off)."""
    out = {}
    for k in ("sched_rt_runtime_us", "sched_rt_period_us"):
        try:
            with open(f"/proc/sys/kernel/{k}") as f:
                out[k.replace("sched_rt_", "")] = int(f.read().strip())
        except (OSError, ValueError):
            out[k.replace("sched_rt_", "")] = None
    return out


def apply_rt(cpu: int | None, fifo_priority: int | None, lock_memory: bool = True, want_rt: bool = True) -> dict:
    """Pin to ``cpu``, switch to SCHED_FIFO ``fifo_priority``, ``mlockall`` -- each where the OS allows.

    ``want_rt=False`` (``--no-rt``) skips all three. ``cpu=None`` / ``fifo_priority=None`` skip that part.
    Returns a report: ``requested``, ``affinity``, ``policy``, ``priority``, ``mlockall`` (bool),
    ``warnings`` (list of one-line reasons). Never raises for an OS refusal."""
    warns: list[str] = []
    locked = False
    if want_rt:
        if cpu is not None:
            try:
                avail = os.sched_getaffinity(0)
                if cpu not in avail and cpu >= (os.cpu_count() or 1):
                    raise OSError(f"CPU {cpu} does not exist (this machine has {os.cpu_count()})")
                os.sched_setaffinity(0, {int(cpu)})
            except (OSError, ValueError) as e:
                warns.append(f"CPU pinning to {cpu} refused: {e}")
        if fifo_priority is not None:
            try:
                lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
                if not lo <= fifo_priority <= hi:
                    raise ValueError(f"priority {fifo_priority} outside {lo}..{hi}")
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(fifo_priority)))
            except PermissionError:
                warns.append("SCHED_FIFO refused: no permission (run as root, or set LimitRTPRIO / CAP_SYS_NICE)")
            except (OSError, ValueError) as e:
                warns.append(f"SCHED_FIFO refused: {e}")
        if lock_memory:
            locked, msg = mlockall()
            if not locked:
                warns.append(msg)
    report = {"requested": {"rt": bool(want_rt), "cpu": cpu, "fifo_priority": fifo_priority, "lock_memory": bool(lock_memory)}}
    report.update(current_rt())
    report["mlockall"] = locked
    report["warnings"] = warns
    for w in warns:
        log.warning("%s", w)
    return report


def rss_mb(pid: int) -> float | None:
    """Resident set size of process ``pid`` in MB (``/proc/PID/status`` VmRSS), None where /proc cannot tell."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None
