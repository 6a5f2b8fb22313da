"""Per-frame cost of the simulated OCT renderer on one core: median and p99, labels on and off.

    .venv/bin/python benchmarks/bench_render.py [--frames 200] [--cpu 0] [--randomize] [--json]

Pins itself to one CPU (``os.sched_setaffinity``), renders a mid-insertion B5-scan (needle indenting the
ILM, reference geometry 5 x 1024 x 1000) ``--frames`` times per mode and prints wall-clock and thread CPU
time per frame. On a shared machine the wall-clock figure includes time stolen by other processes; the CPU
figure is the renderer's own cost. Numba compilation is excluded (warm-up frames).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--cpu", type=int, default=0)
    ap.add_argument("--randomize", action="store_true", help="per-frame appearance randomisation on")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {a.cpu})
        except OSError as e:
            print(f"warning: cannot pin to CPU {a.cpu}: {e}", file=sys.stderr)

    from retinject.drivers.sim.oct_render import OctRenderer
    from retinject.drivers.sim.tissue import EyeParams, Tissue
    from retinject.vocab.scan import ScanGeometry

    g = ScanGeometry()
    t = Tissue(EyeParams.default(), g)
    u = np.array([math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4)])
    tip = t.tip0_xyz_m + u * 500e-6
    t.advance(0.0, tip)
    r = OctRenderer(g, seed=0, randomize=a.randomize)
    img = np.empty(g.shape, np.uint8)
    lab = np.empty(g.shape, np.uint8)
    res = {"shape": list(g.shape), "frames": a.frames, "cpu": a.cpu, "randomize": a.randomize}
    for mode, lo in (("labels_on", lab), ("labels_off", None)):
        for _ in range(5):
            r.render(t, tip, img, lo, labels=lo is not None)
        wall, cpu = [], []
        for _ in range(a.frames):
            w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
            r.render(t, tip, img, lo, labels=lo is not None)
            cpu.append((time.thread_time_ns() - c0) * 1e-6)
            wall.append((time.perf_counter_ns() - w0) * 1e-6)
        res[mode] = {
            "wall_median_ms": float(np.median(wall)), "wall_p99_ms": float(np.percentile(wall, 99)),
            "cpu_median_ms": float(np.median(cpu)), "cpu_p99_ms": float(np.percentile(cpu, 99)),
        }
        m = res[mode]
        print(f"{mode:10s}: wall median {m['wall_median_ms']:.2f} ms  p99 {m['wall_p99_ms']:.2f} ms | "
              f"cpu median {m['cpu_median_ms']:.2f} ms  p99 {m['cpu_p99_ms']:.2f} ms  ({a.frames} frames, CPU {a.cpu})")
    if a.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
