"""apply_rt reports what it got and warns (never fails) where the OS refuses; sd_notify datagrams."""
from __future__ import annotations

import gc
import multiprocessing as mp
import os
import socket
import uuid

import pytest

from retinject.rt.daemon import rtutil
from retinject.rt.daemon.sdnotify import SdNotifier

CTX = mp.get_context("fork")


def _child(conn, kwargs, drop_to_nobody):
    try:
        if drop_to_nobody:
            os.setgid(65534)
            os.setuid(65534)
        conn.send(rtutil.apply_rt(**kwargs))
    except BaseException as e:  # report, the parent asserts
        conn.send({"crashed": repr(e)})
    os._exit(0)


def _in_child(drop=False, **kwargs):
    a, b = CTX.Pipe()
    p = CTX.Process(target=_child, args=(b, kwargs, drop))
    p.start()
    rep = a.recv()
    p.join(10)
    return rep


def test_no_rt_changes_nothing():
    rep = _in_child(cpu=0, fifo_priority=80, lock_memory=True, want_rt=False)
    assert "crashed" not in rep
    assert rep["warnings"] == [] and rep["policy"] == "SCHED_OTHER" and rep["mlockall"] is False
    assert rep["requested"]["rt"] is False


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root for SCHED_FIFO/mlockall")
def test_root_gets_fifo_pinning_and_lock():
    rep = _in_child(cpu=0, fifo_priority=10, lock_memory=True, want_rt=True)
    assert rep["warnings"] == [], rep["warnings"]
    assert rep["affinity"] == [0] and rep["policy"] == "SCHED_FIFO" and rep["priority"] == 10
    assert rep["mlockall"] is True and rep["locked_kb"] > 0


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop privileges")
def test_unprivileged_warns_but_does_not_fail():
    rep = _in_child(drop=True, cpu=0, fifo_priority=80, lock_memory=False, want_rt=True)
    assert "crashed" not in rep, rep
    assert any("SCHED_FIFO refused" in w for w in rep["warnings"]), rep["warnings"]
    assert rep["policy"] == "SCHED_OTHER"


def test_bad_cpu_and_priority_warn():
    rep = _in_child(cpu=250, fifo_priority=150, lock_memory=False, want_rt=True)
    assert "crashed" not in rep, rep
    assert any("CPU pinning to 250" in w for w in rep["warnings"])
    assert any("priority 150" in w for w in rep["warnings"])


def test_freeze_gc_roundtrip():
    try:
        info = rtutil.freeze_gc()
        assert info["gc_frozen"] and not gc.isenabled() and gc.get_freeze_count() > 0
    finally:
        rtutil.unfreeze_gc()
    assert gc.isenabled() and gc.get_freeze_count() == 0
    assert set(rtutil.rt_throttling()) == {"runtime_us", "period_us"}


def test_sdnotify_noop_without_systemd():
    n = SdNotifier(env={})
    assert not n.enabled and n.ready() is False and n.watchdog() is False and n.watchdog_interval_s() is None


@pytest.mark.parametrize("abstract", [False, True])
def test_sdnotify_sends_datagrams(tmp_path, abstract):
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"retinject-test-{uuid.uuid4().hex}"
        srv.bind("\0" + name)
        env = {"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    else:
        path = str(tmp_path / "notify.sock")
        srv.bind(path)
        env = {"NOTIFY_SOCKET": path}
    srv.settimeout(2)
    n = SdNotifier(env=env)
    assert n.enabled
    assert n.ready("up\nand running")
    assert srv.recv(4096) == b"READY=1\nSTATUS=up and running"
    assert n.watchdog() and srv.recv(4096) == b"WATCHDOG=1"
    assert n.status("cycle 5") and srv.recv(4096) == b"STATUS=cycle 5"
    assert n.watchdog_interval_s() == (2.0 if abstract else None)
    srv.close()
    if not abstract:
        os.unlink(path)
    assert n.watchdog() is False  # systemd gone: no exception
    n.close()


def test_sample_systemd_unit():
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "systemd" / "retinject.service").read_text()
    keys = dict(line.split("=", 1) for line in text.splitlines() if "=" in line and not line.startswith("#"))
    assert keys["Type"] == "notify" and keys["KillSignal"] == "SIGTERM"
    for k in ("WatchdogSec", "CPUAffinity", "LimitRTPRIO", "LimitMEMLOCK", "ExecStart"):
        assert keys.get(k), k
    assert "retinject run" in keys["ExecStart"]
