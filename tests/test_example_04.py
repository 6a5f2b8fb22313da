"""examples/04_custom_oct_source.py: a custom OctSource registered by name and run through perception."""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "04_custom_oct_source.py"


def test_example_04_runs_its_source_through_perception(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, str(EXAMPLE), "--frames", "4", "--out", str(tmp_path / "v.npy")],
                       capture_output=True, text=True, timeout=600, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["frames"] == 4 and out["dropped"] == 0
    assert [e["frame_seq"] for e in out["estimates"]] == [0, 1, 2, 3]
    for e in out["estimates"]:  # the needle found where it is, from above the ILM into the retina
        assert abs(e["rel_depth"] - e["truth"]) < 0.15, out


def _example():
    spec = importlib.util.spec_from_file_location("example_04", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_04_source_refuses_bad_files_with_one_line(tmp_path):
    from retinject.drivers.oct.sources import OctSourceError
    from retinject.config import load_config

    NpySource = _example().NpySource
    np.save(tmp_path / "f.npy", np.zeros((2, 5, 16, 16), np.float32))
    for opts, msg in ((f"path={tmp_path / 'none.npy'}", "cannot read"), (f"path={tmp_path / 'f.npy'}", r"not \(N, 5, rows")):
        src = NpySource.from_config(load_config(overrides=[f"daemon.oct_source_options={opts}"]))
        with pytest.raises(OctSourceError, match=msg) as e:
            src.open()
        assert "\n" not in str(e.value)


def test_readme_shows_the_example_source_as_it_runs():
    ex = EXAMPLE.read_text()
    cls = ex[ex.index("class NpySource"):ex.index("\n\ndef main")].rstrip()
    readme = (ROOT / "README.md").read_text()
    assert "## Plugins for other OCT sources" in readme and cls in readme
