"""examples/01_analyze_a_recording.py runs as documented: a short simulated recording, analyzed frame by frame."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "01_analyze_a_recording.py"


def _run(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, str(EXAMPLE), *args], capture_output=True, text=True, timeout=600,
                          cwd=cwd, env=env)


def test_example_01_analyzes_a_simulated_recording(warm_numba_cache, tmp_path):
    r = _run("--json", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.strip().splitlines()
    rows = json.loads(lines[-1])["frames"]
    assert len(rows) == 6 and len(lines) == 7  # one line per frame, then the JSON object
    assert all(row["found"] for row in rows), rows
    rel = [row["rel_depth"] for row in rows]
    assert rel == sorted(rel) and rel[0] < 0 < rel[-1]  # from above the ILM into the retina
    for row in rows:  # the estimate follows the simulator's truth (a sanity bound, not an accuracy figure)
        assert abs(row["rel_depth"] - row["true_rel_depth"]) < 0.2, row
    assert list(tmp_path.iterdir()) == []  # the temporary recording is gone


def test_example_01_refuses_a_file_that_is_not_a_recording(tmp_path):
    bad = tmp_path / "not_a_recording.mcap"
    bad.write_bytes(b"not mcap at all")
    for path in (bad, tmp_path / "missing.mcap"):
        r = _run(str(path), cwd=tmp_path)
        assert r.returncode == 2, r.stdout + r.stderr
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
