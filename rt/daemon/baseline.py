"""The machine's own timer floor, measured in the same run as the Python loop it is compared with.

``measure_floor`` compiles ``benchmarks/cyclic_baseline.c`` (a cyclictest-like C loop:
``clock_nanosleep`` TIMER_ABSTIME, pinned, SCHED_FIFO, mlockall, identical skip policy and lateness
definition as ``rt.daemon.scheduler``) with the system ``cc`` into a temporary directory and runs it;
without a compiler it runs ``cyclictest`` (rt-tests) when installed; otherwise it says why there is no
floor. Never raises for a missing tool: the result carries ``available`` and ``error``.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[2] / "benchmarks" / "cyclic_baseline.c"


def measure_floor(seconds: float, period_us: int = 2000, cpu: int | None = 0, prio: int | None = 80,
                  prefer: str = "c") -> dict:
    """Run the C baseline (or cyclictest) for ``seconds``; lateness figures in us.

    ``prefer="cyclictest"`` uses cyclictest first where installed. Returns a dict with ``available``,
    ``tool``, ``lateness_us`` {p50, p99, p999, max} (cyclictest: only max and avg), ``late_wakeups``
    and what the OS granted."""
    cc = shutil.which("cc") or shutil.which("gcc")
    ct = shutil.which("cyclictest")
    order = ["cyclictest", "c"] if prefer == "cyclictest" else ["c", "cyclictest"]
    errors = []
    for tool in order:
        if tool == "c":
            if not cc:
                errors.append("no C compiler (cc) found")
                continue
            if not SOURCE.is_file():
                errors.append(f"baseline source {SOURCE} not found")
                continue
            return _run_c(cc, seconds, period_us, cpu, prio)
        if tool == "cyclictest":
            if not ct:
                errors.append("cyclictest (rt-tests) not installed")
                continue
            return _run_cyclictest(ct, seconds, period_us, cpu, prio)
    return {"available": False, "tool": None, "error": "; ".join(errors)}


def _run_c(cc: str, seconds, period_us, cpu, prio) -> dict:
    with tempfile.TemporaryDirectory(prefix="retinject-floor-") as d:
        exe = Path(d) / "cyclic_baseline"
        r = subprocess.run([cc, "-O2", "-o", str(exe), str(SOURCE)], capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            return {"available": False, "tool": "cyclic_baseline", "error": f"cc failed: {r.stderr.strip()[:300]}"}
        args = [str(exe), str(int(period_us)), repr(float(seconds)), str(-1 if cpu is None else int(cpu)),
                str(0 if prio is None else int(prio))]
        r = subprocess.run(args, capture_output=True, text=True, timeout=seconds * 2 + 30)
        if r.returncode != 0:
            return {"available": False, "tool": "cyclic_baseline", "error": r.stderr.strip()[:300]}
        out = json.loads(r.stdout.strip().splitlines()[-1])
        out["available"] = True
        return out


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
