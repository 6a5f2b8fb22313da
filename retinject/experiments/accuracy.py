"""Table I protocol: accuracy of the needle tip, ILM and RPE depth estimates on simulated B5-scans, per phase.

Each sample is a fresh randomised eye (``EyeParams.sample`` from the sample's seed, random OCT appearance per
frame) and a needle advancing along its axis at a random speed (0.1-0.4 mm/s). The needle is driven, with the
tissue model stepping every 5 ms, until a randomly drawn state of one phase is reached, cycling through

* outside: tip 15-250 um above the ILM,
* border: pressing on the ILM, dent 5-98 % of the eye's puncture indentation (not yet through),
* inside: through the ILM, relative depth 0.15-0.85,
* deep: through the ILM, relative depth 0.72-0.97 (the real deep insertions: the ILM often hooked onto the
  shaft where the needle entered, 30-60 A-scans behind the tip),

then one B5-scan is acquired while the needle keeps moving (as during an insertion) and goes through the real
perception (``retinject.rt.perception.Perception``: the ONNX segmenter, or the renderer's exact labels with
``labels="truth"``, then the Numba geometry). The phase of a sample is the simulator's ground-truth phase at
the frame's mid-acquisition (``GroundTruth.phase``), not the drawn one; the "deep" row holds every punctured sample
whose true relative depth is >= ``DEEP_REL_DEPTH`` (0.7), whatever was drawn (they are also in "inside").

Errors (estimate - truth, reported as |error| mean +/- std and p95 in um, plus the signed mean = bias):
tip depth against the tip while the tip slice was acquired; ILM and RPE depth at the estimated tip A-scan of the
tip slice, against the exact layer rows the renderer drew there; retina thickness there. Also the error of the
layers filled under the needle's shadow, over every shadowed A-scan (not observed in the segmentation, inside
the scan), for our fill and for the paper's OpenCV inpainting (``lockstep.paper_layer_row``), on the same frames.
"""
from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from retinject.experiments.lockstep import frame_errors, model_available, paper_fill, resolve_labels, world_layers

PHASES = ("outside", "border", "inside")
DRAWN = PHASES + ("deep",)  # the states drawn in turn
DEEP_REL_DEPTH = 0.7  # the "deep" row: punctured, true relative depth >= this

#: Table I of the paper (ex-vivo porcine eyes), overall, um (mean +/- std), from DESIGN.md sec. 1.
PAPER_TABLE1 = {"tip": (10.7, 13.7), "ilm": (18.2, 16.3), "rpe": (26.5, 44.0)}
TARGET_MEAN_UM = 5.0  # the target: each error <= 5 um mean in every phase


def _drive_to(world, rng, phase: str, v_m_s: float, dt_s: float = 0.005, t_max_s: float = 12.0) -> tuple[float, callable]:
    """Advance the world's tissue along the needle axis until a state of ``phase`` is reached; returns (t, tip_of_t)."""
    tis = world.tissue
    p = world.params
    a = math.radians(world.cfg.robot.insertion_angle_deg)
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    tip0 = world.tip0_xyz_m

    def tip_of_t(t_ns):
        return tip0 + u * (v_m_s * t_ns * 1e-9)

    if phase == "outside":
        h = rng.uniform(15e-6, 250e-6)
        cond = lambda gt: (not gt.punctured) and gt.ilm_rest_z_m - gt.tip_xyz_m[2] <= h
    elif phase == "border":
        f = rng.uniform(0.05, 0.98)
        cond = lambda gt: (not gt.punctured) and gt.indentation_m >= f * p.puncture_depth_m
    elif phase == "deep":
        r = rng.uniform(0.72, 0.97)
        cond = lambda gt: gt.punctured and gt.rel_depth >= r
        t_max_s = max(t_max_s, 30.0)  # a thick retina at 0.1 mm/s: ~1.7 mm of travel
    else:
        r = rng.uniform(0.15, 0.85)
        cond = lambda gt: gt.punctured and gt.rel_depth >= r
    t = 0.0
    while t < t_max_s:
        tis.advance(t, tip_of_t(int(t * 1e9)))
        if cond(tis.ground_truth()):
            break
        t += dt_s
    return t, tip_of_t


def _shadow_errors(perception, frame, layers, geom) -> dict:
    """Filled-layer errors (m) over the shadowed A-scans of slices with a needle: ours and the paper's."""
    g = perception.geometry
    lab = perception.last_labels
    seg = perception.segmenter
    rs, cs = float(seg.row_scale), float(seg.col_scale)
    ax = geom.spacing.axial_m
    out = {"ilm_ours": [], "rpe_ours": [], "ilm_paper": [], "rpe_paper": []}
    if lab is None:
        return out
    ns, _, nc = lab.shape
    cols_full = np.arange(geom.n_ascans)
    for s in range(ns):
        if not (lab[s] == 1).any():
            continue
        for k, cls, name in ((1, 2, "ilm"), (2, 3, "rpe")):
            obs = g.rows[k, s, :nc]
            fill = g.filled[k - 1, s, :nc]
            ok = np.isfinite(obs)
            if ok.sum() < 2:
                continue
            c_obs = np.nonzero(ok)[0]
            gap = np.nonzero(~ok)[0]
            gap = gap[(gap > c_obs[0]) & (gap < c_obs[-1])]  # shadowed: between observed columns
            if gap.size == 0:
                continue
            truth = layers[k - 1][s]
            paper, _ = paper_fill(lab[s], cls, obs, rs)
            a_full = (gap + 0.5) * cs - 0.5
            t_row = np.interp(a_full, cols_full, truth)
            good = np.isfinite(fill[gap])
            out[f"{name}_ours"].extend(((fill[gap][good] - t_row[good]) * ax).tolist())
            good = np.isfinite(paper[gap])
            out[f"{name}_paper"].extend(((paper[gap][good] - t_row[good]) * ax).tolist())
    return out


def _stats(v) -> dict:
    v = np.asarray([x for x in v if x is not None and math.isfinite(x)], np.float64) * 1e6
    if v.size == 0:
        return {"n": 0, "abs_mean": None, "abs_std": None, "p95": None, "bias": None}
    a = np.abs(v)
    return {"n": int(v.size), "abs_mean": float(a.mean()), "abs_std": float(a.std(ddof=1)) if v.size > 1 else 0.0,
            "p95": float(np.percentile(a, 95)), "bias": float(v.mean())}


def run(frames: int = 150, seed: int = 0, labels: str = "auto", out_dir: Path | None = None, progress=None,
        cfg=None) -> dict:
    """Run the protocol; returns the result dict (per phase and overall statistics, per-sample rows)."""
    from retinject.drivers.sim.world import SimWorld
    from retinject.config import load_config
    from retinject.experiments.lockstep import _perception

    if frames < len(DRAWN):
        raise ValueError(f"--frames {frames}: need at least {len(DRAWN)} (one per drawn phase)")
    if labels not in ("auto", "model", "truth"):
        raise ValueError(f"labels {labels!r}: use auto, model or truth")
    base = cfg or load_config()
    base = base.with_overrides({"sim.randomize_eye": True, "sim.randomize_appearance": True})
    labels = resolve_labels(base, labels)
    if labels == "model" and not model_available(base):
        raise ValueError(f"the segmenter model {base.segmenter.model} is not there: use --labels truth")
    perc = _perception(base, labels)
    geom = base.scan_geometry()
    rows = []
    shadow = {"ilm_ours": [], "rpe_ours": [], "ilm_paper": [], "rpe_paper": []}
    t0 = time.perf_counter()
    proc_ms = []
    for i in range(frames):
        sd = seed + i
        rng = np.random.default_rng([sd, 0xACC])
        drawn = DRAWN[i % len(DRAWN)]
        world = SimWorld(base, seed=sd)
        v = rng.uniform(0.1e-3, 0.4e-3)
        t_hit, tip_of_t = _drive_to(world, rng, drawn, v)
        fr = world.acquire(int(round(t_hit * 1e9)) + 1, tip_of_t, labels=True)
        if labels == "truth":
            perc.segmenter.labels = fr.labels
        rec = np.zeros((), perc._blank.dtype)
        if hasattr(perc, "reset"):
            perc.reset()  # every sample is a new eye: no temporal reference from the previous one
        tp = time.perf_counter()
        perc.process(fr.image, fr.t_acq_ns, fr.frame_seq, rec, None)
        proc_ms.append((time.perf_counter() - tp) * 1e3)
        layers = world_layers(world)
        e = frame_errors(fr, layers, rec, geom)
        row = {"seed": sd, "drawn": drawn, "phase": fr.truth.phase, "speed_mm_s": v * 1e3,
               "true_rel_depth": fr.truth.rel_depth, "true_thickness_um": fr.truth.thickness_m * 1e6,
               "punctured": bool(fr.truth.punctured),
               "found": e is not None, "flags": int(rec["flags"])}
        if e is not None:
            row.update({"tip_err_um": e["tip_m"] * 1e6, "ilm_err_um": e["ilm_m"] * 1e6, "rpe_err_um": e["rpe_m"] * 1e6,
                        "thickness_err_um": e["thickness_m"] * 1e6, "tip_lateral_ascans": e["tip_lateral_ascans"],
                        "ilm_inpainted": e["ilm_inpainted"], "rpe_inpainted": e["rpe_inpainted"]})
            sh = _shadow_errors(perc, fr, layers, geom)
            for k in shadow:
                shadow[k].extend(sh[k])
        rows.append(row)
        if progress is not None:
            progress(i + 1, frames, row)
    wall = time.perf_counter() - t0
    res = {"labels": labels, "frames": frames, "seed": seed, "wall_s": wall,
           "perception_ms_p50": float(np.median(proc_ms)), "phases": {}, "paper": PAPER_TABLE1}
    def member(r, ph):
        if ph == "all":
            return True
        if ph == "deep":
            return r["punctured"] and r["true_rel_depth"] >= DEEP_REL_DEPTH
        return r["phase"] == ph

    for ph in PHASES + ("deep", "all"):
        sel = [r for r in rows if member(r, ph)]
        found = [r for r in sel if r["found"]]
        d = {"n": len(sel), "found": len(found)}
        for q in ("tip", "ilm", "rpe", "thickness"):
            d[q] = _stats([r[f"{q}_err_um"] * 1e-6 for r in found])
        d["true_thickness_um"] = _stats([r["true_thickness_um"] * 1e-6 for r in sel])
        d["ilm_inpainted_at_tip"] = _stats([r["ilm_err_um"] * 1e-6 for r in found if r["ilm_inpainted"]])
        d["rpe_inpainted_at_tip"] = _stats([r["rpe_err_um"] * 1e-6 for r in found if r["rpe_inpainted"]])
        res["phases"][ph] = d
    res["shadow"] = {k: _stats(v) for k, v in shadow.items()}
    res["targets"] = {ph: all((res["phases"][ph][q]["abs_mean"] or 1e9) <= TARGET_MEAN_UM for q in ("tip", "ilm", "rpe"))
                      for ph in PHASES + ("deep",) if res["phases"][ph]["found"]}
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        with (out_dir / "accuracy_samples.csv").open("w", newline="") as f:
            keys = sorted({k for r in rows for k in r})
            w = csv.DictWriter(f, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
        with (out_dir / "accuracy_table.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["phase", "n", "found", "quantity", "abs_mean_um", "abs_std_um", "p95_um", "bias_um"])
            for ph, d in res["phases"].items():
                for q in ("tip", "ilm", "rpe", "thickness", "true_thickness_um", "ilm_inpainted_at_tip", "rpe_inpainted_at_tip"):
                    s = d[q]
                    w.writerow([ph, d["n"], d["found"], q, s["abs_mean"], s["abs_std"], s["p95"], s["bias"]])
            for k, s in res["shadow"].items():
                w.writerow(["shadow", s["n"], s["n"], k, s["abs_mean"], s["abs_std"], s["p95"], s["bias"]])
        (out_dir / "accuracy.json").write_text(json.dumps({k: v for k, v in res.items()}, indent=1))
        res["files"] = {"samples": str(out_dir / "accuracy_samples.csv"), "table": str(out_dir / "accuracy_table.csv"),
                        "json": str(out_dir / "accuracy.json")}
    return res


def _c(s: dict) -> str:
    if not s["n"]:
        return f"{'-':>20}"
    return f"{s['abs_mean']:6.1f} +/- {s['abs_std']:5.1f} ({s['p95']:5.1f})"


def table(res: dict, out=None) -> None:
    """Print Table I's layout: per phase, |error| mean +/- std (p95) in um, and the paper's overall row."""
    out = out or sys.stdout
    print(f"Table I analog ({res['labels']} labels, {res['frames']} B5-scans): |estimate - truth| um, mean +/- std (p95)", file=out)
    print(f"{'phase':<8} {'n':>4} {'found':>5} {'needle tip':>22} {'ILM':>22} {'RPE':>22} {'thickness err':>22} "
          f"{'true thickness':>15}", file=out)
    for ph, d in res["phases"].items():
        tt = d["true_thickness_um"]
        tts = f"{tt['abs_mean']:6.0f} +/- {tt['abs_std']:4.0f}" if tt["n"] else "-"
        print(f"{ph:<8} {d['n']:>4} {d['found']:>5} {_c(d['tip'])} {_c(d['ilm'])} {_c(d['rpe'])} {_c(d['thickness'])} "
              f"{tts:>15}", file=out)
    p = res["paper"]
    print(f"{'paper':<8} {'':>4} {'':>5} {p['tip'][0]:6.1f} +/- {p['tip'][1]:5.1f}{'':8} {p['ilm'][0]:6.1f} +/- "
          f"{p['ilm'][1]:5.1f}{'':8} {p['rpe'][0]:6.1f} +/- {p['rpe'][1]:5.1f}{'':8} (ex-vivo porcine, overall)", file=out)
    sh = res["shadow"]
    print("layers filled under the needle's shadow (every shadowed A-scan), |error| um mean +/- std (p95):", file=out)
    for layer in ("ilm", "rpe"):
        print(f"  {layer.upper()}: ours {_c(sh[layer + '_ours'])} [n={sh[layer + '_ours']['n']}]   "
              f"paper (OpenCV NS) {_c(sh[layer + '_paper'])} [n={sh[layer + '_paper']['n']}]", file=out)
    for ph, d in res["phases"].items():
        for q in ("ilm_inpainted_at_tip", "rpe_inpainted_at_tip"):
            if ph == "all" and d[q]["n"]:
                print(f"  {q.replace('_', ' ')}: {_c(d[q])} [n={d[q]['n']}]", file=out)
