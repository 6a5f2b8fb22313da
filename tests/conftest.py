"""Shared fixtures."""
from __future__ import annotations

import pytest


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
#: bus, shared memory): under ``pytest -n 2`` they all run in one worker, one daemon at a time, so two control
#: loops never compete at the same priority on the same CPU; every other test runs beside them in the other
#: worker (the load these tests must hold under anyway)
WHOLE_DAEMON_MODULES = frozenset({
    "test_cli_hardening", "test_daemon_coldstart", "test_daemon_insertions", "test_daemon_leica",
    "test_daemon_operator", "test_daemon_system", "test_drive_sim_admission", "test_faults_config",
    "test_faults_system", "test_oct_plugin_daemon", "test_operator_urgent", "test_scoring",
    "test_view_console", "test_view_system",
})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in WHOLE_DAEMON_MODULES:
            item.add_marker(pytest.mark.xdist_group("daemon"))
