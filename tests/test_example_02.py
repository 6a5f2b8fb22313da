"""examples/02_closed_loop_in_lockstep.py runs and its insertion succeeds; bad input is one line, exit 2."""
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EX = ROOT / "examples" / "02_closed_loop_in_lockstep.py"


def _run(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, str(EX), *args], capture_output=True, text=True, env=env, timeout=300)


def test_example_02_closed_loop_in_lockstep():
    p = _run("--json")
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout.strip().splitlines()[-1])
    assert r["success"] and r["injected"] and not r["rpe_breach"]
    assert r["final_error_um"] < 10.0


def test_example_02_bad_input():
    p = _run("--p", "2")
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--p" in p.stderr
