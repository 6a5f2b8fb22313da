"""The perception side of the motion estimator (``retinject.rt.motion.MotionEstimator.update``: per-slice measurement,
Kalman filter, and every few frames the frequency search) allocates nothing after warm-up: the Numba runtime
(NRT) counters move only by the dispatcher's one argument wrapper per array argument (each kernel call is
counted through a wrapper around the module's dispatchers), and tracemalloc sees nothing retained and at most
a few transient scalar boxes per frame. In a subprocess: NUMBA_NRT_STATS must be set before Numba starts."""
import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = r"""
import json, math, tracemalloc
import numpy as np
from numba.core.registry import CPUDispatcher
from numba.core.runtime import rtsys
import retinject.rt.motion as mo
from retinject.config import load_config
from retinject.vocab.estimate import F_NEEDLE_FOUND, MO_LOCK1, MO_LOCK2, empty_estimate

cfg = load_config()
geom = cfg.scan_geometry()
me = mo.MotionEstimator(cfg, geom)
me.warmup()
ns, nc = geom.n_slices, 250                      # label columns (4x downsampled A-scans)
rows = np.full((3, ns, geom.n_ascans), np.nan)   # Geometry.rows: needle, ILM, RPE (full-resolution rows)
col = np.arange(nc)
base = 170.0 + 0.2 * col                         # a tilted ILM
T = cfg.sim.frame_period

class G:
    pass
g = G()
g.rows = rows
rec = empty_estimate()
rng = np.random.default_rng(0)

N = 802
layers = np.full((N, 2, ns, nc), np.nan)         # every frame's ILM/RPE rows, made before (the harness allocates)
for n in range(N):
    t = (n + 0.5) * T
    for s in range(ns):
        ts = t + (s - 2) * T / ns
        z = 50e-6 * math.sin(2 * math.pi * 0.27 * ts) + 10e-6 * math.sin(2 * math.pi * 1.2 * ts + 1.0)
        r = z / geom.spacing.axial_m
        layers[n, 0, s] = base + r + rng.normal(0.0, 0.3, nc)
        layers[n, 1, s] = base + 148.0 + r + rng.normal(0.0, 0.3, nc)
        layers[n, 0, s, 100:130] = np.nan        # the needle's shadow
        if n % 11 == 3:
            layers[n, 0, s] = np.nan             # no ILM in this frame: the RPE is the fallback
t_ns = [int((n + 0.5) * T * 1e9) for n in range(N)]
view = rows[1:, :, :nc]

def frame(n):
    if n % 29 == 7:                              # a frame perception rejected: the model coasts
        me.publish(rec)
        return
    view[...] = layers[n]
    rec["flags"] = F_NEEDLE_FOUND
    rec["tip_ascan"] = 480.0
    rec["tip_row"] = 230.0
    rec["ilm_row"] = 190.0
    me.update(rec, g, 4.0, t_ns[n], nc)

for n in range(400):                             # ~46 s: both oscillators lock, every path warmed
    frame(n)
locked = bool(int(rec["mo_flags"]) & MO_LOCK1 and int(rec["mo_flags"]) & MO_LOCK2)

# window 1, the library as it runs in perception: Python-side memory (tracemalloc)
frame(400)
tracemalloc.start()
frame(401)
snap0 = tracemalloc.take_snapshot()
cur0, _ = tracemalloc.get_traced_memory()
tracemalloc.reset_peak()
for n in range(402, 602):
    frame(n)
cur1, peak1 = tracemalloc.get_traced_memory()
snap1 = tracemalloc.take_snapshot()
tracemalloc.stop()

# window 2: count the array arguments of every kernel call made from Python (the dispatcher wraps each one:
# one NRT MemInfo per array argument and call, no data); calls between kernels are compiled and not counted
arrays = [0]
calls = {}
for name in dir(mo):
    f = getattr(mo, name)
    if isinstance(f, CPUDispatcher):
        def wrap(*a, _f=f, _n=name):
            arrays[0] += sum(isinstance(x, np.ndarray) for x in a)
            calls[_n] = calls.get(_n, 0) + 1
            return _f(*a)
        setattr(mo, name, wrap)
a0 = rtsys.get_allocation_stats()
for n in range(602, 802):
    frame(n)
a1 = rtsys.get_allocation_stats()
mine = [s for s in snap1.compare_to(snap0, "lineno") if "/rt/" in str(s.traceback) or "numba" in str(s.traceback)]
grown = [str(s) for s in mine if s.size_diff > 0]
print(json.dumps({"nrt_alloc": a1.alloc - a0.alloc, "nrt_free": a1.free - a0.free, "mi_alloc": a1.mi_alloc - a0.mi_alloc,
                  "array_args": arrays[0], "calls": calls, "py_retained": sum(s.size_diff for s in mine),
                  "grown": grown[:5], "py_peak_above": peak1 - cur0, "locked": locked, "acquisitions": calls.get("band_search", 0)}))
"""


def test_motion_update_allocates_nothing_after_warmup():
    env = dict(os.environ, NUMBA_NRT_STATS="1")
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["locked"], d  # breathing and heartbeat locked: the measured frames run the full filter
    assert d["acquisitions"] >= 20, d  # the frequency search ran many times in the measured frames
    # the kernels allocate nothing: the only NRT allocations are the argument wrappers, all freed
    assert d["nrt_alloc"] == d["array_args"] and d["mi_alloc"] == d["array_args"], d
    assert d["nrt_free"] == d["nrt_alloc"], d
    # nothing kept per frame on the Python side (200 frames measured): retaining even one 8-byte pointer per frame
    # would pass 1600 B; what stays is the scalar attributes each frame replaces and one-time cache entries
    # (a fresh clone with an empty Numba cache, as CI runs it, retained 272 B once)
    assert d["py_retained"] < 1024, d
    assert d["py_peak_above"] < 2048, d  # a few transient scalar boxes per frame at most (no arrays)
