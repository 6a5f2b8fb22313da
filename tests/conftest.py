"""Shared fixtures."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest


@pytest.fixture
def short_tmp():
    """A fresh directory with a short path under /tmp, removed afterwards: AF_UNIX socket paths (the CAN test
    bus's sockets) are limited to 107 bytes, and pytest's ``tmp_path`` under xdist
    (``/tmp/pytest-of-root/pytest-N/popen-gw0/<test name>/``) leaves too little of them."""
    d = Path(tempfile.mkdtemp(prefix="rj-", dir="/tmp"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="session")
def warm_numba_cache():
    """Compile (or load) every Numba kernel the daemon's children use, once, in this process.

    The kernels are ``cache=True``: compiling here writes the on-disk cache, so that the daemon's spawned
    processes load them in ~0.2 s each instead of compiling for tens of seconds on a fresh clone."""
    from retinject.config import load_config
    from retinject.commands.warmup import warm_all

    warm_all(load_config())  # what `retinject warmup` does (tests/test_daemon_coldstart.py starts cold instead)
    return True


#: test modules that start the whole daemon (its control loop at SCHED_FIFO on the control CPU, the CAN test
#: bus, shared memory): marked ``daemon``. The README's test command runs the other tests in two workers first
#: (``-m "not slow and not daemon" -n 2``), then these alone, one daemon at a time, as they always ran: beside a
#: busy second worker they stopped on OVERRUN (once in a 2-worker run with them in one worker, 2026-12-17)
WHOLE_DAEMON_MODULES = frozenset({
    "test_cli_hardening", "test_daemon_coldstart", "test_daemon_insertions", "test_daemon_leica",
    "test_daemon_operator", "test_daemon_system", "test_drive_sim_admission", "test_faults_config",
    "test_faults_system", "test_oct_plugin_daemon", "test_operator_urgent", "test_scoring",
    "test_view_console", "test_view_system",
})


@pytest.hookimpl(tryfirst=True)  # before the marks are used to select (-m)
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in WHOLE_DAEMON_MODULES:
            item.add_marker(pytest.mark.daemon)
