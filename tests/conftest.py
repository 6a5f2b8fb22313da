"""Shared fixtures."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def warm_numba_cache():
    """Compile (or load) every Numba kernel the daemon's children use, once, in this process.

    The kernels are ``cache=True``: compiling here writes the on-disk cache, so that the daemon's spawned
    processes load them in ~0.2 s each instead of compiling for tens of seconds on a fresh clone."""
    from retinject.config import load_config
    from retinject.rt.daemon.warmup import warm_all

    warm_all(load_config())  # what `retinject warmup` does (tests/test_daemon_coldstart.py starts cold instead)
    return True
