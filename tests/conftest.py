"""Shared fixtures."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def warm_numba_cache():
    """Compile (or load) every Numba kernel the daemon's children use, once, in this process.

    The kernels are ``cache=True``: compiling here writes the on-disk cache, so that the daemon's spawned
    processes load them in ~0.2 s each instead of compiling for tens of seconds on a fresh clone."""
    from drivers.can import cycle_kernel
    from drivers.sim.world import SimWorld
    from retinject.config import load_config
    from rt.perception import Perception

    cfg = load_config()
    cycle_kernel.warm()
    Perception(cfg).warmup()
    w = SimWorld(cfg)
    tip0 = w.tip0_xyz_m
    w.acquire(0, lambda t: tip0, labels=False)
    w.acquire(w.frame_period_ns, lambda t: tip0, labels=True)
    return True
