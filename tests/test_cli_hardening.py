"""The command line under careless or hostile input (issue 20, items 9-14): every case of the issue performed,
each a one-line error with a non-zero status (never a traceback, never a hang), or the right behaviour.
Hypothesis fuzzes the numeric options of every command with hostile numbers (nan, inf, 1e300, huge ints)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from retinject.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _cli(*argv, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "retinject.cli", *argv], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout, **kw)


def _one_line_error(capsys, rc, *want):
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    for w in want:
        assert w in err, err
    return err


# ---- item 9: analyze inputs ------------------------------------------------------------------------------
def test_analyze_npz_with_an_object_member(tmp_path, capsys):
    p = tmp_path / "o.npz"
    np.savez(p, labels=np.array([{"x": 1}], dtype=object))
    _one_line_error(capsys, main(["analyze", str(p), "--labels"]), "holds Python objects")


def test_analyze_header_claiming_a_huge_volume_allocates_nothing(tmp_path, capsys):
    p = tmp_path / "huge.npy"
    with open(p, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|u1", "fortran_order": False, "shape": (5, 100000, 100000)})
        f.write(b"\0" * 64)
    _one_line_error(capsys, main(["analyze", str(p), "--labels"]), "claims shape (5, 100000, 100000)")
    q = tmp_path / "short.npy"
    with open(q, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": (5, 64, 64)})
        f.write(b"\0" * 64)
    _one_line_error(capsys, main(["analyze", str(q)]), "only 64 bytes follow")


def _labels(tmp_path):
    from retinject.rt.geometry.synth import synth_case
    from retinject.vocab.scan import ScanGeometry

    case = synth_case(ScanGeometry(5, 256, 250), seed=3)
    p = tmp_path / "lab.npy"
    np.save(p, case.labels)
    return p


def test_analyze_png_paths(tmp_path, capsys):
    lab = _labels(tmp_path)
    base = ["analyze", str(lab), "--labels", "--spacing-um", "13.2,16,25", "--json"]
    _one_line_error(capsys, main(base + ["--png", str(tmp_path / "missing" / "x.png")]), "does not exist")
    _one_line_error(capsys, main(base + ["--png", str(tmp_path / "x.weird")]), "unknown image type '.weird'")
    d = tmp_path / "pngdir"
    d.mkdir()
    rc = main(base + ["--png", str(d)])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc in (0, 1) and out["png"] == str(d / "lab_analysis.png") and Path(out["png"]).is_file()
    assert not Path(str(d) + ".png").exists()
    rc = main(base + ["--png", str(tmp_path / "noext")])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["png"] == str(tmp_path / "noext.png") and (tmp_path / "noext.png").is_file()


def test_analyze_random_labels_are_not_a_segmentation(tmp_path, capsys):
    rng = np.random.default_rng(0)
    p = tmp_path / "r.npy"
    np.save(p, rng.integers(0, 4, (5, 256, 250), dtype=np.uint8))
    _one_line_error(capsys, main(["analyze", str(p), "--labels", "--json"]), "not a label volume")
    from retinject.config import load_config

    min_conf = load_config().safety.min_confidence
    # 30 % noise passes the density check: its "layers" are the first noisy rows, a few um apart: no retina
    dense = (rng.random((5, 256, 250)) < 0.3) * rng.integers(1, 4, (5, 256, 250))
    q = tmp_path / "d.npy"
    np.save(q, dense.astype(np.uint8))
    rc = main(["analyze", str(q), "--labels", "--json"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc in (0, 1) and not out["layers_found"] and out["confidence"] == 0.0, out
    # sparse noise (5 %) at a coarse spacing: plausible-looking rows by chance, but a confidence the
    # controller refuses (below safety.min_confidence)
    sparse = (rng.random((5, 256, 250)) < 0.05) * rng.integers(1, 4, (5, 256, 250))
    q = tmp_path / "s.npy"
    np.save(q, sparse.astype(np.uint8))
    rc = main(["analyze", str(q), "--labels", "--json", "--spacing-um", "13.2,16,25"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc in (0, 1) and out["confidence"] < min_conf, out


def test_directories_are_named_as_directories(tmp_path, capsys):
    _one_line_error(capsys, main(["analyze", str(tmp_path), "--labels"]), "is a directory")
    _one_line_error(capsys, main(["config", "--config", str(tmp_path)]), "is a directory")
    _one_line_error(capsys, main(["report", str(tmp_path)]), "is a directory")


# ---- item 9: numbers and pipes -------------------------------------------------------------------------
@pytest.mark.parametrize("argv,what", [
    (["experiment", "targeting", "--p", ","], "--p"),
    (["experiment", "targeting", "--compare-realtime", "-1"], "--compare-realtime"),
    (["train", "--out", "x", "--eval-every", "0"], "--eval-every"),
    (["drive-sim", "--duration", "nan"], "--duration"),
    (["drive-sim", "--duration", "1e300"], "--duration"),
    (["ctl", "status", "--timeout", "nan"], "--timeout"),
    (["bench", "--seconds", "inf"], "--seconds"),
    (["report", "x.mcap", "--bscans", "-1"], "--bscans"),
    (["analyze", "x.npy", "--p", "nan"], "--p"),
])
def test_bad_numbers_are_usage_errors(argv, what, capsys):
    _one_line_error(capsys, main(argv), what)


def test_version():
    p = _cli("--version", timeout=60)
    assert p.returncode == 0 and p.stdout.startswith("retinject ") and p.stdout.split()[1][0].isdigit()


@pytest.mark.parametrize("argv", [["config", "--doc"], ["--help"], ["ctl", "--help"]])
def test_a_closed_pipe_ends_quietly(argv):
    """``retinject config --doc | head -1``: the reader is gone before the writer writes: no traceback."""
    r, w = os.pipe()
    os.close(r)  # nobody will read
    try:
        p = subprocess.run([sys.executable, "-m", "retinject.cli", *argv], stdout=w, stderr=subprocess.PIPE, text=True,
                           cwd=ROOT, timeout=60)
    finally:
        os.close(w)
    assert "Traceback" not in p.stderr and "BrokenPipeError" not in p.stderr, p.stderr
    # argparse's own help printing ignores a closed pipe (status 0); everything else ends with 128 + SIGPIPE
    assert p.returncode == (141 if argv[0] == "config" else 0), p.returncode


# ---- item 13: empty strings, overwrites, referenced files -----------------------------------------------
@pytest.mark.parametrize("argv,what", [
    (["run", "--run-dir", ""], "--run-dir"), (["run", "--socket", ""], "--socket"), (["sim", "--socket", " "], "--socket"),
    (["drive-sim", "--channel", ""], "--channel"), (["ctl", "status", "--socket", ""], "--socket"),
    (["config", "--set", "can.channel="], "can.channel is empty"), (["config", "--set", "daemon.socket="], "daemon.socket"),
    (["config", "--set", "daemon.run_dir= "], "daemon.run_dir"),
    (["simulate", "--out", ""], "--out"),
])
def test_empty_names_are_refused_not_defaulted(argv, what, capsys):
    _one_line_error(capsys, main(argv), what)


def test_config_checks_the_files_it_names(tmp_path, capsys):
    _one_line_error(capsys, main(["config", "--set", "segmenter.model=nowhere/model.onnx"]), "does not exist")
    _one_line_error(capsys, main(["config", "--set", "daemon.oct_source=replay", "--set",
                                  f"daemon.replay_file={tmp_path / 'none.mcap'}", "--set", "daemon.sim_drives=false"]),
                    "daemon.replay_file", "does not exist")


def test_run_with_a_missing_replay_file_starts_nothing_and_writes_no_telemetry(tmp_path):
    p = _cli("run", "--no-rt", "--run-dir", str(tmp_path / "runs"), "--socket", str(tmp_path / "op.sock"),
             "--set", "daemon.oct_source=replay", "--set", f"daemon.replay_file={tmp_path / 'none.mcap'}",
             "--set", "daemon.sim_drives=false", timeout=120)
    assert p.returncode == 2 and "daemon.replay_file" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert p.stdout.strip() == ""  # no summary of a run that never was
    assert not list((tmp_path).rglob("*.mcap")) and not (tmp_path / "op.sock").exists()


def test_simulate_does_not_overwrite_a_recording(tmp_path):
    small = ["--set", "scan.n_rows=256", "--set", "scan.n_ascans=200", "--set", "scan.axial_um=13.2",
             "--set", "scan.lateral_um=20", "--frames", "1"]
    out = tmp_path / "rec"
    assert _cli("simulate", "--out", str(out), *small, timeout=300).returncode == 0
    before = (out / "recording.mcap").read_bytes()
    p = _cli("simulate", "--out", str(out), *small, "--seed", "7", timeout=300)
    assert p.returncode == 2 and "--force" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert (out / "recording.mcap").read_bytes() == before
    assert _cli("simulate", "--out", str(out), *small, "--seed", "7", "--force", timeout=300).returncode == 0
    assert (out / "recording.mcap").read_bytes() != before


# ---- item 14 -------------------------------------------------------------------------------------------
def test_simulate_with_a_depth_range_without_the_retina_is_refused(tmp_path):
    p = _cli("simulate", "--out", str(tmp_path / "r16"), "--frames", "2", "--set", "scan.n_rows=16", timeout=120)
    assert p.returncode == 2 and "does not contain the simulated retina" in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "r16" / "recording.mcap").exists()


def test_sim_with_a_config_file_keeps_the_self_starting_insertion(tmp_path):
    from retinject.commands import run as runcmd

    empty = tmp_path / "empty.toml"
    empty.write_text("")
    args = type("A", (), {"config": str(empty), "set": [], "no_rt": True, "sim_defaults": True})()
    cfg = runcmd.load(args)
    assert cfg.control.auto_start and cfg.control.auto_retract
    own = tmp_path / "own.toml"
    own.write_text("[control]\nauto_start = false\n")
    args.config = str(own)
    cfg = runcmd.load(args)
    assert not cfg.control.auto_start and cfg.control.auto_retract  # the file's own choice wins
    args.sim_defaults = False  # retinject run --config FILE: the operator starts
    args.config = str(empty)
    assert not runcmd.load(args).control.auto_start


# ---- fuzzing: every numeric option with hostile numbers -------------------------------------------------
_NUMERIC = [
    ["drive-sim", "--duration"], ["drive-sim", "--poll-us"], ["ctl", "status", "--timeout"], ["bench", "--seconds"],
    ["bench", "--frame-rate"], ["report", "x.mcap", "--bscans"], ["analyze", "x.npy", "--p"],
    ["experiment", "targeting", "--trials"], ["experiment", "targeting", "--workers"],
    ["experiment", "targeting", "--compare-realtime"], ["experiment", "targeting", "--band-um"],
    ["experiment", "targeting", "--p"], ["experiment", "targeting", "--vmax"], ["experiment", "accuracy", "--frames"],
    ["train", "--out", "x", "--eval-every"], ["train", "--out", "x", "--steps"], ["simulate", "--out", "x", "--frames"],
]
_HOSTILE = st.one_of(st.sampled_from(["nan", "-nan", "inf", "-inf", "1e300", "-1e300", "1e309", "0", "-0", "-1", "",
                                      " ", "0x10", "1_000", "9" * 40, "-9" * 20, ",", "1,", "nan,1"]),
                     st.floats(allow_nan=True, allow_infinity=True).map(repr),
                     st.integers(-10**30, 10**30).map(str))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(opt=st.sampled_from(_NUMERIC), value=_HOSTILE)
def test_fuzz_numeric_options_are_parsed_or_refused_in_one_line(opt, value, capsys):
    """Parsing only (the command does not run): a value is accepted within its documented range, or argparse
    refuses it with status 2 and one line; never an exception."""
    from retinject.cli import build_parser

    parser = build_parser()
    try:
        args = parser.parse_args([*opt, value])
    except SystemExit as e:
        assert e.code == 2
        err = capsys.readouterr().err
        assert "Traceback" not in err and "error:" in err
        return
    v = getattr(args, opt[-1].lstrip("-").replace("-", "_"))
    for x in (v if isinstance(v, list) else [v]):
        assert isinstance(x, (int, float)) and x == x and abs(x) != float("inf"), (opt, value, v)
        assert abs(x) < 1e12, (opt, value, v)


# ---- fuzzing: .npy / .npz headers and payloads ------------------------------------------------------------
def _npy_bytes(shape, descr, payload: bytes, version=(1, 0)) -> bytes:
    import io

    buf = io.BytesIO()
    d = {"descr": descr, "fortran_order": False, "shape": tuple(shape)}
    if version == (1, 0):
        np.lib.format.write_array_header_1_0(buf, d)
    else:
        np.lib.format.write_array_header_2_0(buf, d)
    return buf.getvalue() + payload


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(shape=st.lists(st.integers(0, 2**40), min_size=0, max_size=4),
       descr=st.sampled_from(["|u1", "<f4", "<f8", "|O", "<i8", "|b1", "<U4", "|V3"]),
       extra=st.integers(-64, 64), version=st.sampled_from([(1, 0), (2, 0)]), npz=st.booleans(),
       flips=st.lists(st.tuples(st.integers(0, 200), st.integers(0, 255)), max_size=3))
def test_fuzz_npy_npz_headers_are_loaded_exactly_or_refused(tmp_path, shape, descr, extra, version, npz, flips):
    import zipfile

    from retinject.commands.analyze import MAX_VOLUME_BYTES, _load
    from retinject.vocab.errors import UserError

    n = 1
    for d in shape:
        n *= d
    item = np.dtype(descr).itemsize if descr != "|O" else 8
    want = n * item
    size = max(0, min(want, 1 << 16) + extra)  # never more than 64 KiB on disk, whatever the header claims
    raw = bytearray(_npy_bytes(shape, descr, bytes(size), version))
    for i, b in flips:
        if i < len(raw):
            raw[i] = b
    p = tmp_path / ("f.npz" if npz else "f.npy")
    if npz:
        with zipfile.ZipFile(p, "w") as z:
            z.writestr("labels.npy", bytes(raw))
    else:
        p.write_bytes(bytes(raw))
    try:
        arr = _load(str(p), labels=True)
    except UserError as e:
        assert "\n" not in str(e)
        return
    # accepted: exactly what a valid header promised, within the byte limit, numbers only
    assert arr.ndim == 3 and arr.dtype != object and arr.nbytes <= MAX_VOLUME_BYTES
