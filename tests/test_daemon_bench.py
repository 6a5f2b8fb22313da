"""Smoke test of the scheduler benchmark and the C floor (generous bounds; the benchmark prints the figures)."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import numpy as np

from retinject.rt.daemon.baseline import SOURCE, FloorTool, measure_floor, summarize_lateness

ROOT = Path(__file__).resolve().parents[1]


def test_baseline_source_shipped():
    assert SOURCE.is_file() and SOURCE.parent.name == "benchmarks"


@pytest.mark.skipif(not (shutil.which("cc") or shutil.which("gcc")), reason="no C compiler")
def test_floor_measures():
    f = measure_floor(0.5, 2000, cpu=None, prio=None)
    assert f["available"] and f["tool"] == "cyclic_baseline", f
    assert 240 <= f["cycles"] <= 260 and 0 <= f["lateness_us"]["p50"] < 2000
    with FloorTool(1000, None, None) as ft:  # reusable: raw samples, twice
        a, b = ft.run(0.1), ft.run(0.1)
        assert a.dtype == np.int64 and 95 <= len(a) <= 105 and len(b) == len(a) and (a >= 0).all()
    assert summarize_lateness([0, 10, 2500, 5000], 2000)["missed_periods"] == 3


def test_bench_runs_and_prints_json():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_scheduler.py"), "--seconds", "1", "--json", "--no-rt"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    py = out["python"]
    assert py["cycles"] == 500 and py["ring_drops"] == 0 and out["slices"] == 4
    assert py["lateness_us"]["p50"] < 1000  # generous: loaded 2-core VM, no RT
    assert out["rt"]["policy"] == "SCHED_OTHER" and out["rt"]["warnings"] == []
    assert "floor" in out


def test_bench_rejects_bad_arguments():
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_scheduler.py"), "--seconds", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--seconds" in r.stderr
