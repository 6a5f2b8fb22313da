"""``retinject warmup``: compile (or load) every Numba kernel of the daemon once, ahead of its first start.

``warm_all``: load or compile every Numba kernel (``cache=True``) the daemon's processes use, in
this process, so that their on-disk cache is warm before a daemon starts.

A fresh install (or an update that changed a kernel's source) has an empty Numba cache: the first daemon
start then compiles in its children for tens of seconds on 2 cores. That start is safe (the control process
enables the drives and arms their watchdogs only when every other process is warm, see ``daemon.py``), but
slow; ``retinject warmup`` does the compiling once, e.g. right after ``pip install`` or as the systemd unit's
``ExecStartPre``. The cache lives where Numba puts it: ``__pycache__`` next to each module, or
``$NUMBA_CACHE_DIR`` when set (children inherit it).
"""
from __future__ import annotations

import json
import time

HELP = "compile every Numba kernel of the daemon ahead of time (first start after an install or update)"


def add_arguments(p) -> None:
    p.add_argument("--config", help="TOML configuration (default: embedded simulation defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--json", action="store_true", help="print seconds per part as one JSON object")


def run(args) -> int:
    import os

    from retinject.config import load_config

    cfg = load_config(args.config)
    if args.set:
        cfg = cfg.with_overrides(args.set)
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    t0 = time.monotonic()
    parts = warm_all(cfg)
    out = {"parts_s": {k: round(v, 2) for k, v in parts.items()}, "total_s": round(time.monotonic() - t0, 2),
           "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR") or "__pycache__ next to each module"}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"warm-up done in {out['total_s']:.1f} s ({', '.join(f'{k} {v:.1f} s' for k, v in out['parts_s'].items())}); "
              f"Numba cache: {out['numba_cache_dir']}")
    return 0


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
