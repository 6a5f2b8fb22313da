"""Ahead-of-time warm-up: load or compile every Numba kernel (``cache=True``) the daemon's processes use, in
this process, so that their on-disk cache is warm before a daemon starts.

A fresh install (or an update that changed a kernel's source) has an empty Numba cache: the first daemon
start then compiles in its children for tens of seconds on 2 cores. That start is safe (the control process
enables the drives and arms their watchdogs only when every other process is warm, see ``daemon.py``), but
slow; ``retinject warmup`` does the compiling once, e.g. right after ``pip install`` or as the systemd unit's
``ExecStartPre``. The cache lives where Numba puts it: ``__pycache__`` next to each module, or
``$NUMBA_CACHE_DIR`` when set (children inherit it).
"""
from __future__ import annotations

import time


def warm_all(cfg, parts: tuple[str, ...] = ("can", "world", "perception")) -> dict:
    """Run each part's own warm-up (the same calls its process makes before READY); returns seconds per part."""
    out: dict[str, float] = {}
    if "can" in parts:
        t0 = time.monotonic()
        from retinject.drivers.can import cycle_kernel as K

        K.warm()
        out["can"] = time.monotonic() - t0
    if "world" in parts and cfg.daemon.oct_source == "sim":
        t0 = time.monotonic()
        from retinject.drivers.sim.world import SimWorld

        world = SimWorld(cfg)
        tip0 = world.tip0_xyz_m
        world.acquire(0, lambda t: tip0, labels=False)
        world.acquire(world.frame_period_ns, lambda t: tip0, labels=True)
        out["world"] = time.monotonic() - t0
    elif "world" in parts and cfg.daemon.oct_source == "leica":
        t0 = time.monotonic()
        from retinject.drivers.oct.leica import warm_kernels

        warm_kernels()  # the stream's uint16 -> uint8 conversion kernel
        out["world"] = time.monotonic() - t0
    if "perception" in parts:
        t0 = time.monotonic()
        from retinject.rt.perception import Perception

        Perception(cfg).warmup()
        out["perception"] = time.monotonic() - t0
    return out
