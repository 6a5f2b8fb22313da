"""Example 01: analyze a B5-scan recording -- segmenter + geometry on every frame, the estimate printed.

    python examples/01_analyze_a_recording.py [RECORDING.mcap] [--json]

With no file it first records a short simulated insertion (``retinject simulate`` does the same at length) into
a temporary directory. Each frame goes through ``retinject.rt.perception.Perception``: the shipped ONNX segmenter, the
Numba geometry, and the virtual target layer at ``control.target_p``. Printed per frame: the tip's depth, its
distance to the target layer and its relative depth between ILM (0) and RPE (1), the latter next to the
simulator's ground truth when the recording has it. ``--json``: the same as one JSON object on the last line.
"""
from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

from retinject.drivers.oct.recording import RecordingReader, RecordingWriter
from retinject.drivers.sim.world import SimWorld
from retinject.config import load_config
from retinject.vocab.errors import UserError
from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND, empty_estimate
from retinject.rt.perception import Perception


def make_recording(path: Path, frames: int = 6, final_rel_depth: float = 0.6) -> None:
    """A straight insertion along the needle's axis that reaches ``final_rel_depth`` at the last frame."""
    world = SimWorld(load_config())
    period_s = world.frame_period_ns * 1e-9
    speed = world.tissue.travel_to_rel_depth(final_rel_depth) / (frames * period_s)  # m/s
    a = world.tissue.angle_rad
    u, tip0 = np.array([math.cos(a), 0.0, math.sin(a)]), world.tip0_xyz_m
    with RecordingWriter(path, world.geom, labels=True, ground_truth=True, info={"source": "example 01"}) as w:
        for k in range(frames):
            f = world.acquire(k * world.frame_period_ns, lambda t_ns: tip0 + u * speed * t_ns * 1e-9)
            w.write(f.image, f.t_acq_ns, f.frame_seq, f.labels, f.truth)


def analyze(path: Path) -> list[dict]:
    rec = RecordingReader(path)
    g = rec.geom  # the recording's own scan geometry, not the configured one
    cfg = load_config().with_overrides({"scan.n_slices": g.n_slices, "scan.n_rows": g.n_rows, "scan.n_ascans": g.n_ascans,
                                        "scan.axial_um": g.spacing.axial_m * 1e6, "scan.lateral_um": g.spacing.lateral_m * 1e6,
                                        "scan.slice_um": g.spacing.slice_m * 1e6})
    perception = Perception(cfg, g)
    est = empty_estimate()
    out = []
    for fr in rec.frames():
        perception.process(fr.image, fr.t_acq_ns, fr.frame_seq, est, None)
        found = bool(est["flags"] & F_NEEDLE_FOUND) and bool(est["flags"] & F_LAYERS_FOUND)
        row = {"frame": int(fr.frame_seq), "found": found, "tip_z_um": float(est["tip_z_m"]) * 1e6,
               "rel_depth": float(est["rel_depth"]), "target_z_um": float(est["target_z_m"]) * 1e6,
               "dist_to_target_um": float(est["dist_m"]) * 1e6, "why_not": perception.last_error if not found else ""}
        if fr.truth is not None:
            row["true_rel_depth"] = float(fr.truth["rel_depth"])  # the recorded truth is a dict
        out.append(row)
    return out


def main(argv: list[str]) -> int:
    as_json = "--json" in argv
    files = [a for a in argv if a != "--json"]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(files[0]) if files else Path(tmp) / "recording.mcap"
        if not files:
            make_recording(path)
        try:
            rows = analyze(path)
        except UserError as e:  # not a recording, a damaged one, a missing file: one line, no traceback
            print(f"example 01: {e}", file=sys.stderr)
            return 2
    for r in rows:
        truth = f"   (truth {r['true_rel_depth']:+.2f})" if "true_rel_depth" in r else ""
        seen = (f"tip at {r['tip_z_um']:6.1f} um depth, {r['dist_to_target_um']:+6.1f} um to the target layer, "
                f"relative depth {r['rel_depth']:+.2f}" if r["found"] else f"no estimate ({r['why_not']})")
        print(f"frame {r['frame']:3d}: {seen}{truth}")
    if as_json:
        print(json.dumps({"frames": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
