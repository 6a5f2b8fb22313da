"""The daemon and the real-time path must run without torch (training and export only)."""
import subprocess
import sys

RT_MODULES = [
    "retinject.rt.perception", "retinject.rt.segmenter", "retinject.rt.geometry.pipeline", "retinject.rt.control.controller", "retinject.rt.daemon.daemon",
    "retinject.rt.daemon.control_proc", "retinject.rt.daemon.perception_proc", "retinject.rt.daemon.oct_proc", "retinject.rt.daemon.drives_proc",
    "retinject.drivers.oct.sources", "retinject.drivers.oct.sim_source", "retinject.drivers.oct.replay_source",
    "retinject.drivers.can.cia402_master", "retinject.drivers.can.drive_sim", "retinject.drivers.sim.world", "retinject.cli",
    "retinject.commands.run", "retinject.commands.analyze",
]


def test_real_time_path_imports_no_torch():
    code = ("import sys\n" + "".join(f"import {m}\n" for m in RT_MODULES)
            + "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'monai', 'onnx', 'tools')\n"
            + "      or m.startswith('retinject.tools'))  # the training and export tools, by either name\n"
            + "print(bad)\nsys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
