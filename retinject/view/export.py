"""A recorded run in the live view's Foxglove channels: ``retinject view-export RUN.mcap OUT.mcap``.

The daemon's telemetry (``retinject.rt.daemon.telemetry``) is written for analysis (every control cycle and frame as
JSON records). This reads it back (``read_run``) and writes, with the same code and schemas the live view
publishes (``retinject.view.foxglove_out``), an MCAP file that ``docs/foxglove-layout.json`` shows as it shows
a live run: ``/view/depth`` per frame, ``/view/control`` and ``/view/timing`` at ``view.status_hz``,
``/events`` as ``foxglove.Log``, and, for the frames the telemetry recorded (every
``daemon.record_frames_every``-th, its middle slice), the B-scan with its overlays and that slice's layer
points in the 3D scene. Log times are the run's own (wall clock at the run).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from retinject.vocab.errors import UserError
from retinject.vocab.states import Reason, State


def _name(enum, v: int) -> str:
    return enum(v).name if v in enum._value2member_map_ else str(v)


def _fin(x, k=1.0, nd=3):
    x = float(x)
    return round(x * k, nd) if math.isfinite(x) else None


def export(run_path: str, out_path: str, overwrite: bool = False) -> dict:
    """Write ``out_path``; returns the number of messages per topic."""
    import foxglove

    from retinject.config import Config
    from retinject.view import scene
    from retinject.view.foxglove_out import FoxglovePublisher
    from retinject.rt.daemon.telemetry import TelemetryError, read_run

    if Path(out_path).exists() and not overwrite:
        raise UserError(f"{out_path} exists (--overwrite to replace it)")
    try:
        run = read_run(run_path)
    except TelemetryError as e:
        raise UserError(str(e)) from None
    meta = run["_meta"]["metadata"]
    try:
        cfg = Config(json.loads(meta.get("config", "{}")), str(run_path))
    except Exception as e:
        raise UserError(f"{run_path}: no usable configuration in its metadata ({e}): not a daemon run?") from None
    geom = cfg.scan_geometry()
    off = int(meta.get("time_offset_ns", 0))
    fox = FoxglovePublisher(None, 0, geom, cfg.robot.insertion_angle_deg, serve=False, wall_offset_ns=off)
    counts: dict[str, int] = {}
    try:
        w = foxglove.open_mcap(out_path, allow_overwrite=overwrite, context=fox.ctx)
    except Exception as e:
        raise UserError(f"cannot write {out_path}: {e}") from None
    try:
        frm = run.get("/perception/frame")
        cyc = run.get("/control/cycle")
        t0 = int(cyc["t_ns"][0]) if cyc is not None and len(cyc) else 0
        by_seq = {}
        if frm is not None:
            for rec in frm:
                d = scene.depth_sample(rec, float(rec["target_p"]), t0)
                fox.publish_json(fox.depth, int(rec["t_acq_ns"]), d)
                by_seq[int(rec["frame_seq"])] = rec
            counts["/view/depth"] = len(frm)
        if cyc is not None and len(cyc):
            every = max(1, int(round(cfg.control.rate_hz / cfg.view.status_hz)))
            lat = cyc["lateness_ns"] / 1e3
            win = int(cfg.control.rate_hz)  # the last second, as live
            n = 0
            for i in range(0, len(cyc), every):
                r = cyc[i]
                t = int(r["t_ns"])
                fox.publish_json(fox.control, t, {
                    "state": int(r["state"]), "state_name": _name(State, int(r["state"])),
                    "reason": _name(Reason, int(r["reason"])), "v_insert_mm_s": _fin(r["v_cmd_m_s"], 1e3, 4),
                    "v_z_mm_s": _fin(r["vz_cmd_m_s"], 1e3, 4), "target_v_mm_s": _fin(r["target_v_m_s"], 1e3, 4),
                    "pred_rel_depth": _fin(r["pred_rel_depth"]), "pred_dist_um": _fin(r["dist_m"], 1e6, 1),
                    "travel_um": _fin(r["travel_m"], 1e6, 1), "pump_volume_ul": None,
                    "pump_state": str(int(r["pump_state"]))})
                w_lat = lat[max(0, i - win):i + 1]
                fox.publish_json(fox.timing, t, {
                    "late_p50_us": _fin(np.percentile(w_lat, 50), 1, 1), "late_p99_us": _fin(np.percentile(w_lat, 99), 1, 1),
                    "late_max_us": _fin(w_lat.max(), 1, 1), "cost_p99_us": None, "missed": int(r["missed"]),
                    "perception_p50_ms": None, "perception_p99_ms": None,
                    "estimate_age_ms": _fin(int(r["est_age_ns"]) / 1e6, 1, 1) if int(r["est_age_ns"]) >= 0 else None})
                n += 1
            counts["/view/control"] = counts["/view/timing"] = n
        for e in run.get("/events", []):
            fox.publish_event(int(e["t_ns"]), str(e.get("kind", "")), str(e.get("text", "")))
            counts["/events"] = counts.get("/events", 0) + 1
        labels = {int(x["frame_seq"]): x for x in run.get("/oct/labels", [])}
        for b in run.get("/oct/bscan", []):
            lab = labels.get(int(b["frame_seq"]))
            rec = by_seq.get(int(b["frame_seq"]))
            if lab is None or rec is None:
                continue
            p = float(rec["target_p"])
            lab3 = np.asarray(lab["image"])[None]
            ov = scene.overlays(lab3, rec, 0, lab["row_step"], lab["col_step"], int(b["row_step"]), p)
            if int(rec["tip_slice"]) != int(b["slice"]):
                ov["tip"] = ov["at_tip"] = None  # the tip is in another slice than the recorded one
            jpeg = scene.encode_jpeg(np.asarray(b["image"], np.uint8), cfg.view.jpeg_quality)
            fox.publish_bscan(int(b["t_ns"]), jpeg, ov, f"frame {int(b['frame_seq'])} slice {int(b['slice'])} (recorded)")
            pts = scene.scene_points(lab3, geom, lab["row_step"], lab["col_step"], p)
            for k in pts:  # the recorded slice sits at its own y
                pts[k][:, 1] = float(geom.y_of_slice(int(b["slice"])))
            fox.publish_scene(int(b["t_ns"]), pts, rec, p)
            counts["/oct/tip_bscan"] = counts.get("/oct/tip_bscan", 0) + 1
    finally:
        w.close()
        fox.close()
    return counts
