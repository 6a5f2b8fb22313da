"""Steady state of Geometry.run allocates nothing: the Numba runtime (NRT) counters move only by the
dispatcher's one argument wrapper per array argument (no array data is ever allocated), and tracemalloc sees
no Python memory retained and at most a few transient scalar boxes per call. Runs in a subprocess because NUMBA_NRT_STATS must be set before
Numba starts."""
import json
import os
import subprocess
import sys
from pathlib import Path

SCRIPT = r"""
import json, tracemalloc, numpy as np
from numba.core.runtime import rtsys
from retinject.config import load_config
from retinject.vocab.estimate import ESTIMATE_DTYPE
from retinject.rt.geometry.pipeline import Geometry
from retinject.rt.geometry.synth import synth_case
geo = Geometry(None, load_config())
geo.warmup()
c = synth_case(seed=3)
lab4 = np.ascontiguousarray(c.labels[:, ::4, ::4])
img_f = c.image.astype(np.float32) / 255
shm = np.zeros(2, ESTIMATE_DTYPE)
rec = shm[1:2].reshape(())
cases = [(c.labels, None, 1.0), (lab4, c.image, 4.0), (lab4, img_f, 4.0), (np.zeros_like(lab4), c.image, 4.0)]
for lab, img, sc in cases:  # warm every path
    geo.run(lab, rec, intensities=img, row_scale=sc, col_scale=sc)
a0 = rtsys.get_allocation_stats()
tracemalloc.start()
for lab, img, sc in cases:
    geo.run(lab, rec, intensities=img, row_scale=sc, col_scale=sc)
snap0 = tracemalloc.take_snapshot()
cur0, _ = tracemalloc.get_traced_memory()
tracemalloc.reset_peak()
for i in range(50):
    for lab, img, sc in cases:
        geo.run(lab, rec, intensities=img, row_scale=sc, col_scale=sc)
cur1, peak1 = tracemalloc.get_traced_memory()
snap1 = tracemalloc.take_snapshot()
tracemalloc.stop()
a1 = rtsys.get_allocation_stats()
# what the library retained (this harness's own loop variables excluded): allocations attributed to rt/ or numba
mine = [s for s in snap1.compare_to(snap0, "lineno") if "/rt/" in str(s.traceback) or "numba" in str(s.traceback)]
grown = [str(s) for s in mine if s.size_diff > 0]
retained = sum(s.size_diff for s in mine)
print(json.dumps({"nrt_alloc": [a0.alloc, a1.alloc], "nrt_free": [a0.free, a1.free], "mi_alloc": [a0.mi_alloc, a1.mi_alloc],
                  "py_retained": retained, "py_peak_above": peak1 - cur0, "grown": grown[:5], "runs": 204,
                  "array_args": geo.N_ARRAY_ARGS}))
"""

def test_steady_state_allocates_nothing(tmp_path):
    env = dict(os.environ, NUMBA_NRT_STATS="1")
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=300,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0, r.stderr[-3000:]
    d = json.loads(r.stdout.strip().splitlines()[-1])
    # The only NRT allocations are the dispatcher's argument wrappers: exactly one MemInfo per array argument
    # per call (no data buffer), all freed on return. The kernels themselves allocate nothing.
    n_args = d["array_args"]
    assert d["nrt_alloc"][1] - d["nrt_alloc"][0] == n_args * d["runs"], d
    assert d["mi_alloc"][1] - d["mi_alloc"][0] == n_args * d["runs"], d
    assert d["nrt_free"][1] - d["nrt_free"][0] == d["nrt_alloc"][1] - d["nrt_alloc"][0], d
    assert d["py_retained"] <= 0 and not d["grown"], d  # nothing kept on the Python side
    assert d["py_peak_above"] < 2048, d  # transient boxing of a few scalars per call at most
