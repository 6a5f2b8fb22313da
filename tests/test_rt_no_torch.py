"""The daemon and the real-time path must run without torch (training and export only)."""
import subprocess
import sys

RT_MODULES = [
    "rt.perception", "rt.segmenter", "rt.geometry.pipeline", "rt.control.controller", "rt.daemon.daemon",
    "rt.daemon.control_proc", "rt.daemon.perception_proc", "rt.daemon.oct_proc", "rt.daemon.drives_proc",
    "drivers.oct.sources", "drivers.oct.sim_source", "drivers.oct.replay_source",
    "drivers.can.cia402_master", "drivers.can.drive_sim", "drivers.sim.world", "retinject.cli",
    "retinject.commands.run", "retinject.commands.analyze",
]


def test_real_time_path_imports_no_torch():
    code = ("import sys\n" + "".join(f"import {m}\n" for m in RT_MODULES)
            + "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'monai', 'onnx', 'tools'))\n"
            + "print(bad)\nsys.exit(1 if bad else 0)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
