"""A plugin OCT source through the whole daemon: installed as an entry point (a dist-info directory on
sys.path, which the spawned processes inherit), selected by ``daemon.oct_source``, its parameters from
``daemon.oct_source_options``. The source is the numpy-file source of ``examples/04_custom_oct_source.py``."""
import math
import os
import shutil
from pathlib import Path

import numpy as np

from retinject.config import load_config
from retinject.rt.daemon.telemetry import read_run

ROOT = Path(__file__).resolve().parents[1]


def _install_plugin(d: Path) -> None:
    shutil.copy(ROOT / "examples" / "04_custom_oct_source.py", d / "rj_npy_plugin.py")
    info = d / "rj_npy_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: rj-npy-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[retinject.oct_sources]\nnpy = rj_npy_plugin:NpySource\n"
                                           "npy_crash = rj_crash_plugin:CrashingSource\n")
    (d / "rj_crash_plugin.py").write_text(CRASHING)


CRASHING = '''
from rj_npy_plugin import NpySource

class CrashingSource(NpySource):
    """The numpy source with a bug: its fourth read raises."""
    def _read_internal(self, img, timeout_s):
        st = super()._read_internal(img, timeout_s)
        if st is not None and st.frame_seq == 3:
            raise RuntimeError("driver bug: lost its buffer")
        return st
'''


def _volumes(path: Path, n: int) -> None:
    from retinject.drivers.sim.world import SimWorld

    w = SimWorld(load_config(), seed=5)
    T, tip0, a = w.frame_period_ns, w.tip0_xyz_m, w.tissue.angle_rad
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    travel = w.tissue.travel_to_rel_depth(0.5)
    vols = np.empty((n, *w.geom.shape), np.uint8)
    for k in range(n):
        vols[k] = w.acquire(k * T, lambda t: tip0 + u * travel * t / (n * T), labels=False).image
    np.save(path, vols)


def test_a_plugin_source_runs_the_daemon_and_its_end_stops_the_needle(tmp_path, monkeypatch):
    from retinject.drivers.oct.sources import available_sources
    from retinject.rt.daemon.daemon import Daemon

    plug = tmp_path / "site"
    plug.mkdir()
    _install_plugin(plug)
    monkeypatch.syspath_prepend(str(plug))
    assert "npy" in available_sources()
    npy = tmp_path / "v.npy"
    _volumes(npy, 10)
    cfg = load_config().with_overrides({
        "control.auto_start": True, "daemon.max_duration_s": 90.0, "daemon.socket": str(tmp_path / "op.sock"),
        "can.channel": f"t{os.getpid()}_{tmp_path.name[-8:]}", "daemon.oct_source": "npy",
        "daemon.oct_source_options": f"path={npy},period_ms=115"})
    d = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True)
    s = d.run()
    assert s["oct_source"]["name"] == "npy" and s["oct_source"]["frames"] == 10 and s["oct_source"]["ended"], s
    assert s["oct_source"]["frame_period_ns"] == 115_000_000
    assert s["frames"] == 10, s  # every volume of the file went through perception
    assert "ESTIMATE_STALE" in " ".join(s["states"]), s["states"]  # the end of the stream stops the needle
    assert any("no more volumes" in e["text"] for e in d.events if e["kind"] == "oct")
    assert abs(read_run(s["telemetry"])["/control/cycle"]["v_cmd_m_s"][-1]) < 1e-9
    assert s["processes"]["oct"]["error"] == ""


def test_a_plugin_that_raises_mid_insertion_ends_in_a_controlled_stop(tmp_path, monkeypatch):
    """A source that breaks (an exception out of read_into) ends the OCT process with its error; the parent
    stops the insertion (WATCHDOG) and the needle comes to rest with the drives disabled."""
    from retinject.rt.daemon.daemon import Daemon

    plug = tmp_path / "site"
    plug.mkdir()
    _install_plugin(plug)
    monkeypatch.syspath_prepend(str(plug))
    npy = tmp_path / "v.npy"
    _volumes(npy, 10)
    cfg = load_config().with_overrides({
        "control.auto_start": True, "daemon.max_duration_s": 90.0, "daemon.socket": str(tmp_path / "op.sock"),
        "can.channel": f"c{os.getpid()}_{tmp_path.name[-8:]}", "daemon.oct_source": "npy_crash",
        "daemon.oct_source_options": f"path={npy},period_ms=115"})
    s = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True).run()
    assert any("oct process died" in e and "driver bug: lost its buffer" in e for e in s["fault_events"]), s["fault_events"]
    assert s["processes"]["oct"]["stage"] == 5  # FAILED, with its error
    assert s["frames"] == 3, s  # what it delivered before it broke
    cyc = read_run(s["telemetry"])["/control/cycle"]
    assert abs(cyc["v_cmd_m_s"][-1]) < 1e-9
    assert s["states"][-1].split()[0] in ("STOPPED", "FAULT"), s["states"]


def test_an_unknown_plugin_fails_the_start_with_its_name(tmp_path):
    from retinject.rt.daemon.daemon import Daemon

    cfg = load_config().with_overrides({
        "daemon.socket": str(tmp_path / "op.sock"), "can.channel": f"u{os.getpid()}_{tmp_path.name[-8:]}",
        "daemon.oct_source": "no_such_scanner", "daemon.startup_timeout_s": 120.0})
    s = Daemon(cfg, run_dir=str(tmp_path), progress=False, quiet=True).run()
    assert "unknown OCT source 'no_such_scanner'" in s["stop_reason"], s["stop_reason"]
    assert s["states"] == ["INIT (NONE)"]  # the drives were never enabled
