"""examples/03_drive_a_simulated_cia402_drive.py runs as a script from another directory and does what it says:
the drive reaches OPERATION ENABLED, follows the commanded velocity, and is left disabled."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "03_drive_a_simulated_cia402_drive.py"


def test_example_03_drives_a_simulated_drive_to_the_commanded_position(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, str(EXAMPLE)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    out = r.stdout
    assert out.startswith("node 1: OPERATION_ENABLED after"), out
    m = re.search(r"after 1 s at 0.5 mm/s: position ([0-9.]+) mm \(the drive itself: ([0-9.]+) mm\)", out)
    assert m, out
    fb_mm, true_mm = float(m.group(1)), float(m.group(2))
    # 0.5 mm/s for 1 s, less the drive's acceleration ramp and one period of feedback age (lockstep: exact)
    assert 0.48 < fb_mm < 0.5 and 0.48 < true_mm < 0.5 and 0.0 <= true_mm - fb_mm < 0.002, out
    assert ", ok\n" in out and "faulted" not in out
    assert out.rstrip().endswith("shutdown: {1: 'SWITCH_ON_DISABLED'}"), out
