"""Campaign throughput: the same targeting campaign (lockstep, the ONNX segmenter, CiA 402 drives on the virtual
bus) on 1 and 2 local workers, on a Ray head + worker node (1 CPU each) and on a Dask scheduler with two
workers, the clusters started as separate processes on loopback and joined by address
(``tests/clusters.py``). Prints trials/minute per engine (wall time of the whole command: engine start-up,
worker warm-up and every trial), the machine's load average before and after, and whether every engine gave
the same per-trial records as the first (``campaign.comparable``). Last line: one JSON object.

    flock /tmp/retinject-heavy.lock .venv/bin/python benchmarks/bench_campaign.py [--trials 6] [--engines local1,local2,ray,dask]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

import clusters  # noqa: E402
from retinject.experiments.campaign import TrialLog, comparable  # noqa: E402


def run_cli(args: list, cwd: Path) -> tuple[dict, float]:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "retinject.cli", "experiment", "targeting", *args, "--json"],
                       capture_output=True, text=True, env=clusters.env_for_workers(), cwd=cwd)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"campaign failed ({args}): {r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1]), wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=6, help="eyes per method (one cell p=0.6, v_max=0.3; 2 methods)")
    ap.add_argument("--engines", default="local1,local2,ray,dask")
    a = ap.parse_args()
    base = ["--trials", str(a.trials), "--p", "0.6", "--vmax", "0.3", "--no-report"]
    rows = []
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-campaign-") as td:
        td = Path(td)
        for eng in a.engines.split(","):
            out = td / eng
            if eng.startswith("local"):
                s, wall = run_cli([*base, "--workers", eng[5:] or "1", "--out", str(out)], td)
            elif eng == "ray":
                with clusters.ray_cluster(td / "ray-cluster") as c:
                    s, wall = run_cli([*base, "--engine", "ray", "--address", c.address, "--out", str(out)], td)
            elif eng == "dask":
                with clusters.dask_cluster(td / "dask-cluster", n_workers=2) as c:
                    s, wall = run_cli([*base, "--engine", "dask", "--scheduler", c.address, "--out", str(out)], td)
            else:
                raise SystemExit(f"engine {eng!r}: local1, local2, ray or dask")
            recs = {h: comparable(r) for h, r in TrialLog(out / "trials.jsonl").load().items()}
            rows.append({"engine": eng, "workers": s["workers"], "nodes": s.get("nodes"), "trials": s["trials"],
                         "wall_s": wall, "campaign_wall_s": s["wall_s"], "trials_per_min": s["trials"] / wall * 60.0,
                         "trial_wall_s_mean": s["trial_wall_s_mean"], "labels": s["labels"],
                         "load_after": os.getloadavg()[0], "_records": recs})
            print(f"{eng:<7} {s['workers']:>2} workers {s['trials']:>3} trials in {wall:6.1f} s: "
                  f"{rows[-1]['trials_per_min']:5.1f} trials/min ({s['trial_wall_s_mean']:.1f} s per trial; "
                  f"load {os.getloadavg()[0]:.2f})", flush=True)
    same = all(r["_records"] == rows[0]["_records"] for r in rows)
    for r in rows:
        r.pop("_records")
    print(f"load average before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f}; identical per-trial records on every "
          f"engine: {same}")
    print(json.dumps({"rows": rows, "identical_records": same, "load_before": load0, "load_after": os.getloadavg(),
                      "cpus": os.cpu_count()}))
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
