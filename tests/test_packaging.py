"""Packaging: one installed import name (``retinject``), the folders mapped into it, the model shipped inside.

Written by rename_toplevel.py (issue 16)."""
from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAPPING = {"retinject": "retinject", "retinject.rt": "rt", "retinject.drivers": "drivers",
           "retinject.tools": "tools", "retinject.models": "models"}


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_package_dir_mapping():
    assert _setuptools()["package-dir"] == MAPPING


def test_every_package_folder_is_listed():
    """A new sub-package must be added to pyproject's ``packages`` (else the wheel silently lacks it)."""
    want = set()
    for name, folder in MAPPING.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            if "__pycache__" in init.parts:
                continue
            rel = init.parent.relative_to(ROOT / folder).parts
            want.add(".".join((name,) + rel))
    assert sorted(set(_setuptools()["packages"])) == sorted(want)


def test_mapped_names_are_the_folders():
    for name, folder in MAPPING.items():
        m = importlib.import_module(name)
        assert Path(m.__file__).resolve().parent == (ROOT / folder).resolve(), name


def test_the_model_is_package_data():
    data = _setuptools()["package-data"]["retinject.models.onnx"]
    assert "segmenter.onnx" in data and "segmenter.json" in data


@pytest.mark.slow
def test_the_wheel_holds_one_top_level_name(tmp_path):
    """Builds the wheel (pip, with build isolation: needs the package registry) and reads its top level."""
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(tmp_path), str(ROOT)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    (whl,) = tmp_path.glob("retinject-*.whl")
    names = zipfile.ZipFile(whl).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"retinject"}, sorted(top)
    for need in ("retinject/rt/daemon/daemon.py", "retinject/drivers/can/retinject_drive.eds",
                 "retinject/models/onnx/segmenter.onnx", "retinject/models/onnx/segmenter.json",
                 "retinject/tools/export/export.py"):
        assert need in names, need


def test_every_module_that_starts_the_daemon_is_marked_daemon():
    """The README's test command runs the tests that start the whole daemon apart from the 2-worker part (two
    control loops at SCHED_FIFO on one CPU, or one beside a busy worker, make each other late): a test module
    that starts the whole daemon must be in ``conftest.WHOLE_DAEMON_MODULES``."""
    import importlib.util
    import re

    spec = importlib.util.spec_from_file_location("_conftest_read", ROOT / "tests" / "conftest.py")
    conf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(conf)
    WHOLE_DAEMON_MODULES = conf.WHOLE_DAEMON_MODULES
    starts = re.compile(r"\bDaemon\(|run_scenario\(|retinject\.cli\", \"(run|sim)\"|_cli\(\"(run|sim)\"")
    found = {p.stem for p in (ROOT / "tests").glob("test_*.py") if starts.search(p.read_text())}
    assert found - WHOLE_DAEMON_MODULES == set(), sorted(found - WHOLE_DAEMON_MODULES)
