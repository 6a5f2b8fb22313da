"""Configuration faults: every key with an out-of-range, wrong-type or missing value, unknown keys; a model
file missing/corrupt/for another input size and an unwritable telemetry directory at ``retinject run``; an
EDS that does not match what the driver needs. Each must stop before anything moves, with one line that
names the culprit, exit status 2, no traceback. (``tests/test_config.py`` covers values above the upper
bound and a few named cases; ``tests/test_segmenter.py`` the model errors of the component;
``tests/test_can_master.py`` identity mismatches: this file does not repeat them.)"""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from retinject.config import SCHEMA, ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
KEYS = [(sec, k) for sec, keys in SCHEMA.items() for k in keys]


def _wrong_type_values(k):
    if k.type is bool:
        return ["yes", 1, 0.0, [True]]
    if k.type is str:
        return [1, 2.5, True, ["a"], {"a": 1}]
    if k.type is list:
        return ["1,2,3", 3, {"a": 1}, [["x"]] if k.item is list else ([1] if k.item is str else ["x"])]
    return ["1", True, [1], {"v": 1}] + ([1.5] if k.type is int else [])


def _out_of_range_values(k):
    out = []
    if k.type in (int, float):
        if k.lo is not None:
            out.append(k.lo - abs(k.lo) - 1)
        if k.type is float:
            out += [math.nan, -math.inf, math.inf] if (k.lo is not None or k.hi is not None) else [math.nan]
    return out


@pytest.mark.parametrize("sec,k", KEYS, ids=[f"{s}.{k.name}" for s, k in KEYS])
def test_every_key_rejects_wrong_types_and_out_of_range_values(sec, k):
    for v in _wrong_type_values(k) + _out_of_range_values(k):
        with pytest.raises(ConfigError) as e:
            load_config().with_overrides({f"{sec}.{k.name}": v})
        assert f"{sec}.{k.name}" in str(e.value), (v, str(e.value))
        assert "\n" not in str(e.value)


@pytest.mark.parametrize("sec", list(SCHEMA))
def test_unknown_key_in_every_section_and_missing_values_in_files(sec, tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(f"[{sec}]\nno_such_key_um = 1\n")
    with pytest.raises(ConfigError, match=f"unknown key {sec}.no_such_key_um"):
        load_config(p)
    name = SCHEMA[sec][0].name
    p.write_text(f"[{sec}]\n{name} =\n")  # a key without a value
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    p.write_text(f"[{sec}]\n{name} = \"\"\n")  # an empty value
    if SCHEMA[sec][0].type is not str or SCHEMA[sec][0].choices:
        with pytest.raises(ConfigError, match=f"{sec}.{name}"):
            load_config(p)


def _run_cli(tmp_path, *extra, timeout=120):
    cmd = [sys.executable, "-m", "retinject.cli", "run", "--json", "--socket", str(tmp_path / "op.sock"),
           "--set", f"can.channel=cf{os.getpid()}", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _assert_refused(p, needle):
    assert p.returncode == 2, (p.returncode, p.stderr[-800:])
    assert needle in p.stderr and "Traceback" not in p.stderr, p.stderr[-800:]
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_daemon_refuses_a_missing_corrupt_or_wrong_size_model(tmp_path):
    import shutil

    p = _run_cli(tmp_path, "--run-dir", str(tmp_path), "--set", f"segmenter.model={tmp_path / 'none.onnx'}")
    _assert_refused(p, "does not exist")
    if not MODEL.exists():
        pytest.skip("shipped segmenter model missing")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(os.urandom(4096))
    shutil.copy(MODEL.with_suffix(".json"), bad.with_suffix(".json"))
    p = _run_cli(tmp_path, "--run-dir", str(tmp_path), "--set", f"segmenter.model={bad}")
    _assert_refused(p, "corrupt")
    p = _run_cli(tmp_path, "--run-dir", str(tmp_path), "--set", "scan.n_rows=512")
    _assert_refused(p, "was made for scans of shape (5, 1024, 1000)")
    assert not list(tmp_path.glob("*.mcap")), "nothing may start (no telemetry) before the model is checked"


def test_daemon_refuses_an_unwritable_telemetry_directory(tmp_path):
    if not MODEL.exists():
        pytest.skip("shipped segmenter model missing")
    f = tmp_path / "a_file"
    f.write_text("x")
    p = _run_cli(tmp_path, "--run-dir", str(f / "runs"))
    _assert_refused(p, str(f / "runs"))


def test_eds_without_csv_is_refused_by_the_master_naming_node_and_object(tmp_path, short_tmp, monkeypatch):
    """Drives served from another process with an EDS whose 0x6502 lacks CSV (bit 8): start-up refuses."""
    import re
    import time

    from retinject.drivers.can.cia402_master import Cia402Master, Cia402StartupError
    from retinject.drivers.can.drive_sim import DEFAULT_EDS

    text = DEFAULT_EDS.read_text()
    m = re.search(r"(\[6502\][^\[]*?DefaultValue=)([^\n]*)", text)
    assert m, "shipped EDS has no 0x6502 default"
    eds = tmp_path / "no_csv.eds"
    eds.write_text(text[:m.start(2)] + "0x00000001" + text[m.end(2):])
    monkeypatch.setenv("RETINJECT_CAN_DIR", str(short_tmp / "can"))
    ch = "edsx"
    srv = subprocess.Popen([sys.executable, "-m", "retinject.cli", "drive-sim", "--channel", ch, "--nodes", "1,2,3",
                            "--eds", str(eds)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                           env=os.environ | {"RETINJECT_CAN_DIR": str(short_tmp / "can")})
    try:
        line = srv.stdout.readline()
        assert line.startswith("drive-sim ready"), (line, srv.stderr.read() if srv.poll() is not None else "")
        cfg = load_config().with_overrides({"can.channel": ch})
        mst = Cia402Master(cfg)
        t0 = time.monotonic()
        with pytest.raises(Cia402StartupError, match=r"node \d: supported drive modes 0x6502 = 0x00000001 lacks cyclic"):
            mst.configure()
        assert time.monotonic() - t0 < 10.0
    finally:
        srv.terminate()
        srv.communicate(timeout=10)
