"""The machine's own timer floor, measured in the same run as the Python loop it is compared with.

``benchmarks/cyclic_baseline.c`` is a cyclictest-like C loop (``clock_nanosleep`` TIMER_ABSTIME,
pinned, SCHED_FIFO, mlockall) with the same lateness definition and skip policy as
``retinject.rt.daemon.scheduler``. ``FloorTool`` compiles it once with the system ``cc`` into a temporary
directory and runs it as often as needed (``run(seconds)`` returns every cycle's lateness), so a
benchmark can interleave floor and Python slices under the same load. ``measure_floor`` is the one-shot
form; without a compiler it runs ``cyclictest`` (rt-tests) when installed; otherwise it says why there
is no floor. Neither raises for a missing tool: results carry ``available`` and ``error``.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from retinject.rt.daemon.scheduler import percentiles_us

SOURCE = Path(__file__).resolve().parents[2] / "benchmarks" / "cyclic_baseline.c"


def summarize_lateness(lat_ns, period_ns: int) -> dict:
    """Lateness percentiles (us), wake-ups later than one period, and periods those skipped."""
    lat = np.asarray(lat_ns, dtype=np.int64)
    late = lat[lat >= period_ns]
    return {"cycles": int(lat.size), "lateness_us": percentiles_us(lat), "late_wakeups": int(late.size),
            "missed_periods": int((late // period_ns).sum())}


class FloorTool:
    """Compiled C baseline, reusable. ``error`` is set (and ``run`` returns None) when it cannot run."""

    def __init__(self, period_us: int = 2000, cpu: int | None = 0, prio: int | None = 80):
        self.period_us = int(period_us)
        self.cpu = -1 if cpu is None else int(cpu)
        self.prio = 0 if prio is None else int(prio)
        self.error: str | None = None
        self.granted: dict = {}
        self._dir = tempfile.TemporaryDirectory(prefix="retinject-floor-")
        self.exe = Path(self._dir.name) / "cyclic_baseline"
        cc = shutil.which("cc") or shutil.which("gcc")
        if not cc:
            self.error = "no C compiler (cc) found"
        elif not SOURCE.is_file():
            self.error = f"baseline source {SOURCE} not found"
        else:
            r = subprocess.run([cc, "-O2", "-o", str(self.exe), str(SOURCE)], capture_output=True, text=True, timeout=120)
            if r.returncode != 0:
                self.error = f"cc failed: {r.stderr.strip()[:300]}"

    @property
    def available(self) -> bool:
        return self.error is None

    def run(self, seconds: float):
        """Run for ``seconds``; returns every cycle's lateness (int64 ns, in order) or None on failure."""
        if self.error:
            return None
        raw = Path(self._dir.name) / "raw.bin"
        args = [str(self.exe), str(self.period_us), repr(float(seconds)), str(self.cpu), str(self.prio), str(raw)]
        r = subprocess.run(args, capture_output=True, text=True, timeout=seconds * 2 + 30)
        if r.returncode != 0:
            self.error = r.stderr.strip()[:300] or f"exit status {r.returncode}"
            return None
        info = json.loads(r.stdout.strip().splitlines()[-1])
        self.granted = {k: info[k] for k in ("fifo", "pinned", "mlockall")}
        return np.fromfile(raw, dtype=np.int64)

    def close(self) -> None:
        self._dir.cleanup()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def measure_floor(seconds: float, period_us: int = 2000, cpu: int | None = 0, prio: int | None = 80,
                  prefer: str = "c") -> dict:
    """Run the C baseline (or cyclictest) once for ``seconds``; lateness figures in us.

    Returns ``available``, ``tool``, ``lateness_us`` {p50, p99, p999, max} (cyclictest: min/avg/max
    only), ``late_wakeups``, ``missed_periods`` and what the OS granted, or ``error``."""
    errors = []
    order = ["cyclictest", "c"] if prefer == "cyclictest" else ["c", "cyclictest"]
    for tool in order:
        if tool == "c":
            with FloorTool(period_us, cpu, prio) as ft:
                lat = ft.run(seconds)
                if lat is None:
                    errors.append(ft.error)
                    continue
                out = {"available": True, "tool": "cyclic_baseline", "period_us": int(period_us)}
                out.update(summarize_lateness(lat, int(period_us) * 1000))
                out.update(ft.granted)
                return out
        ct = shutil.which("cyclictest")
        if not ct:
            errors.append("cyclictest (rt-tests) not installed")
            continue
        res = _run_cyclictest(ct, seconds, period_us, cpu, prio)
        if res["available"]:
            return res
        errors.append(res["error"])
    return {"available": False, "tool": None, "error": "; ".join(e for e in errors if e)}


def _run_cyclictest(ct: str, seconds, period_us, cpu, prio) -> dict:
    args = [ct, "-m", "-q", "-i", str(int(period_us)), "-D", f"{max(1, int(seconds))}s", "-l", "0"]
    if cpu is not None:
        args += ["-a", str(int(cpu))]
    if prio:
        args += ["-p", str(int(prio))]
    r = subprocess.run(args, capture_output=True, text=True, timeout=seconds * 2 + 30)
    m = re.search(r"C:\s*(\d+).*?Min:\s*(\d+).*?Avg:\s*(\d+).*?Max:\s*(\d+)", r.stdout)
    if r.returncode != 0 or not m:
        return {"available": False, "tool": "cyclictest", "error": (r.stderr or r.stdout).strip()[:300]}
    return {"available": True, "tool": "cyclictest", "cycles": int(m.group(1)), "period_us": int(period_us),
            "lateness_us": {"avg": float(m.group(3)), "max": float(m.group(4)), "min": float(m.group(2))},
            "note": "cyclictest summary has no percentiles; install cc for p50/p99/p99.9"}
