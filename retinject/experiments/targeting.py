"""Table II protocol: virtual target layer vs fixed-point targeting, closed loop, on randomised simulated eyes.

Grid: ``control.method`` {virtual_layer, fixed_point} x ``p`` {0.4, 0.6} x ``v_max`` {0.3, 0.4 mm/s} x N eyes
(seeds ``seed0 .. seed0 + N - 1``; the same eyes in every cell, so cells are paired). Eyes are drawn by
``retinject.drivers.sim.tissue.EyeParams.sample`` from the seed (thickness, tilt, curvature, stiffness = dent width and
RPE coupling, puncture threshold, bounce-back strength and time constants, start height ...); breathing is an
ablation (``--ablation breathing``). Each trial is replayable from its seed and spec (``--replay SEED``).

Per trial, the outcome of ``retinject.experiments.lockstep.run_trial`` (definitions of final error, success,
RPE breach and insertion time are in that module's docstring). Per cell: final error um and % of the local
thickness (mean +/- std, p95), thickness, successes, RPE breaches, insertion time.

Modes: ``lockstep`` (simulated clock, deterministic, parallel processes) and ``realtime`` (the whole daemon
``retinject.rt.daemon.daemon.Daemon``, one trial at a time because its control and perception processes each need a core
of the two and a second trial would make them miss deadlines).
"""
from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from retinject.experiments.lockstep import METHODS, TrialSpec

PS = (0.4, 0.6)
VMAXS = (0.3, 0.4)

#: Table II of the paper (ex-vivo porcine eyes, 5 eyes per cell, 20 per method), from DESIGN.md sec. 1.
PAPER_TABLE2 = {
    "virtual_layer": {"final_error_um": (17.0, 12.0), "final_error_pct": (7.9, 5.0), "bleb": "18/20"},
    "fixed_point": {"final_error_um": (100.0, 58.0), "final_error_pct": None, "bleb": "7/20"},
}

#: ablation name -> (what it changes, spec changes, configuration overrides)
ABLATIONS = {
    "baseline": ("as configured (9 Hz, latency compensation, our inpainting, bounce-back, no breathing)", {}, {}),
    "no_latcomp": ("without latency compensation", {}, {"control.latency_compensation": False}),
    "paper_inpaint": ("paper-like inpainting (per-slice straight bridge of the shadow) instead of ours",
                      {"inpaint": "paper"}, {}),
    "rate_4hz": ("OCT at 4 Hz (250 ms B5-scan)", {}, {"sim.frame_period_ms": 250.0}),
    "rate_30hz": ("OCT at 30 Hz (33.3 ms B5-scan)", {}, {"sim.frame_period_ms": 1000.0 / 30.0}),
    "no_bounce": ("without bounce-back after puncture", {}, {"sim.bounce_back": False}),
    "breathing": ("breathing 50 um at 0.25 Hz, no motion compensation", {},
                  {"sim.breathing_amp_um": 50.0, "sim.breathing_hz": 0.25, "control.motion_compensation": False}),
    "breathing_mc": ("breathing 50 um at 0.25 Hz, with motion compensation", {},
                     {"sim.breathing_amp_um": 50.0, "sim.breathing_hz": 0.25, "control.motion_compensation": True}),
    "breathing_heartbeat_mc": ("breathing 50 um at 0.3 Hz + heartbeat 10 um at 1.2 Hz, with motion compensation", {},
                               {"sim.breathing_amp_um": 50.0, "sim.breathing_hz": 0.3, "sim.heartbeat_amp_um": 10.0,
                                "sim.heartbeat_hz": 1.2, "control.motion_compensation": True}),
    "motion_random_mc": ("a physiological motion drawn per eye (sim.randomize_motion: breathing ~50 um, heartbeat "
                         "~10 um, varying, drift, jumps) and random OCT appearance, with motion compensation", {},
                         {"sim.breathing_amp_um": 50.0, "sim.breathing_hz": 0.3, "sim.heartbeat_amp_um": 10.0,
                          "sim.heartbeat_hz": 1.2, "sim.randomize_motion": True, "sim.randomize_appearance": True,
                          "control.motion_compensation": True}),
}

TARGETS = {"vl_mean_um": 8.0, "vl_p95_um": 20.0, "vl_success": 0.98, "vl_rpe_breaches": 0}


def plan(trials: int = 5, seed0: int = 0, methods=METHODS, ps=PS, vmaxs=VMAXS, ablations=("baseline",),
         replay=None, **spec_kw) -> list[TrialSpec]:
    """The trial specifications of a campaign (``replay``: these seeds instead of ``seed0 ..``)."""
    if trials < 1:
        raise ValueError(f"--trials {trials}: need at least 1 eye per cell")
    for m in methods:
        if m not in METHODS:
            raise ValueError(f"method {m!r}: use {', '.join(METHODS)}")
    for p in ps:
        if not 0.05 <= p <= 0.95:
            raise ValueError(f"p={p}: the target layer's relative depth must be within 0.05..0.95")
    for v in vmaxs:
        if not 0.01 <= v <= 1.0:
            raise ValueError(f"v_max={v} mm/s must be within 0.01..1.0")
    for a in ablations:
        if a not in ABLATIONS:
            raise ValueError(f"ablation {a!r}: use one of {', '.join(ABLATIONS)}")
    seeds = list(replay) if replay else list(range(seed0, seed0 + trials))
    for s in seeds:
        if not 0 <= int(s) < 2**31:
            raise ValueError(f"seed {s}: must be within 0..2^31-1")
    specs = []
    for a in ablations:
        _, sk, ov = ABLATIONS[a]
        for m in methods:
            for p in ps:
                for v in vmaxs:
                    for s in seeds:
                        kw = dict(spec_kw)
                        kw.update(sk)
                        o = dict(kw.pop("overrides", {}) or {})
                        o.update(ov)
                        specs.append(TrialSpec(seed=int(s), method=m, p=float(p), v_max_mm_s=float(v),
                                               overrides=o, ablation=a, **kw))
    return specs


def _ms(x) -> tuple:
    x = np.asarray([v for v in x if v is not None and math.isfinite(v)], np.float64)
    if x.size == 0:
        return (None, None, None)
    return (float(x.mean()), float(x.std(ddof=1)) if x.size > 1 else 0.0, float(np.percentile(x, 95)))


def summarise(results: list[dict], key=("ablation", "method", "p", "v_max_mm_s")) -> list[dict]:
    """Per cell (and per method over all its cells, p = v_max = 'all') aggregates."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        k = tuple(r.get(c) for c in key)
        groups.setdefault(k, []).append(r)
        groups.setdefault((r.get("ablation"), r.get("method"), "all", "all"), []).append(r)
    rows = []
    for k, rs in groups.items():
        ok = [r for r in rs if not r.get("error")]
        fe = _ms([r.get("final_error_um") for r in ok])
        fp = _ms([r.get("final_error_pct") for r in ok])
        th = _ms([r.get("thickness_um") for r in ok])
        it = _ms([r.get("insertion_time_s") for r in ok])
        n = len(rs)
        succ = sum(bool(r.get("success")) for r in rs)
        rows.append({
            "ablation": k[0], "method": k[1], "p": k[2], "v_max_mm_s": k[3], "n": n,
            "errors": n - len(ok),
            "final_error_um_mean": fe[0], "final_error_um_std": fe[1], "final_error_um_p95": fe[2],
            "final_error_pct_mean": fp[0], "final_error_pct_std": fp[1],
            "thickness_um_mean": th[0], "thickness_um_std": th[1],
            "success": succ, "success_rate": succ / n if n else None,
            "injected": sum(bool(r.get("injected")) for r in ok),
            "rpe_breaches": sum(bool(r.get("rpe_breach")) for r in ok),
            "insertion_time_s_mean": it[0], "insertion_time_s_std": it[1],
        })
    order = {m: i for i, m in enumerate(METHODS)}
    abl = {a: i for i, a in enumerate(ABLATIONS)}
    rows.sort(key=lambda r: (abl.get(r["ablation"], 99), order.get(r["method"], 9), str(r["p"]), str(r["v_max_mm_s"])))
    return rows


def check_targets(rows: list[dict]) -> dict:
    """The issue's simulation targets on the baseline cells (stated for 100 trials per cell)."""
    vl = next((r for r in rows if r["ablation"] == "baseline" and r["method"] == "virtual_layer" and r["p"] == "all"), None)
    fp = next((r for r in rows if r["ablation"] == "baseline" and r["method"] == "fixed_point" and r["p"] == "all"), None)
    out = {}
    if vl and vl["final_error_um_mean"] is not None:
        out["vl_mean_le_8um"] = vl["final_error_um_mean"] <= TARGETS["vl_mean_um"]
        out["vl_p95_le_20um"] = vl["final_error_um_p95"] <= TARGETS["vl_p95_um"]
        out["vl_success_ge_98pct"] = vl["success_rate"] >= TARGETS["vl_success"]
        out["vl_zero_rpe_breaches"] = vl["rpe_breaches"] == 0
        out["n_virtual_layer"] = vl["n"]
    if vl and fp and fp["final_error_um_mean"] is not None and vl["final_error_um_mean"] is not None:
        out["fixed_point_worse"] = (fp["final_error_um_mean"] > vl["final_error_um_mean"]
                                    and fp["success_rate"] < vl["success_rate"])
    return out


def _f(v, w=6, d=1):
    return f"{v:{w}.{d}f}" if v is not None else f"{'-':>{w}}"


def table(rows: list[dict], out=None) -> None:
    """Print the Table II layout (+ the paper's numbers per method)."""
    out = out or sys.stdout
    print(f"{'ablation':<13} {'method':<13} {'p':>4} {'v_max':>5} {'n':>4} {'final error um':>21} {'p95':>6} "
          f"{'% thickness':>15} {'thick um':>8} {'success':>8} {'RPE':>4} {'insertion s':>13}", file=out)
    for r in rows:
        pv = "all" if r["p"] == "all" else f"{r['p']:.1f}"
        vv = "all" if r["v_max_mm_s"] == "all" else f"{r['v_max_mm_s']:.1f}"
        print(f"{r['ablation']:<13} {r['method']:<13} {pv:>4} {vv:>5} {r['n']:>4} "
              f"{_f(r['final_error_um_mean'], 9)} +/- {_f(r['final_error_um_std'], 7)} {_f(r['final_error_um_p95'])} "
              f"{_f(r['final_error_pct_mean'], 5)} +/- {_f(r['final_error_pct_std'], 5)} {_f(r['thickness_um_mean'], 8, 0)} "
              f"{r['success']:>3}/{r['n']:<4} {r['rpe_breaches']:>4} "
              f"{_f(r['insertion_time_s_mean'], 5)} +/- {_f(r['insertion_time_s_std'], 4)}"
              + (f"  ({r['errors']} trial errors)" if r["errors"] else ""), file=out)
    for m, pv in PAPER_TABLE2.items():
        e, pct = pv["final_error_um"], pv["final_error_pct"]
        print(f"{'paper':<13} {m:<13} {'all':>4} {'all':>5} {20:>4} {e[0]:9.1f} +/- {e[1]:7.1f} {'-':>6} "
              f"{(f'{pct[0]:5.1f} +/- {pct[1]:5.1f}') if pct else '-':>15} {'-':>8} {'bleb ' + pv['bleb']:>13}  "
              "(ex-vivo porcine eyes)", file=out)


def write_outputs(out_dir: Path, results: list[dict], rows: list[dict], meta: dict, trials_written: bool = False) -> dict:
    """trials.jsonl (every trial with its spec: replayable; unless ``trials_written``: the campaign's append-only
    log, ``retinject.experiments.campaign``, is already there), cells.csv, summary.json. Returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    tj = out_dir / "trials.jsonl"
    if not trials_written:
        with tj.open("w") as f:
            for r in results:
                f.write(json.dumps({k: v for k, v in r.items() if k != "trace"}) + "\n")
    cc = out_dir / "cells.csv"
    with cc.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    sj = out_dir / "summary.json"
    sj.write_text(json.dumps({"meta": meta, "cells": rows}, indent=1))
    return {"trials": str(tj), "cells": str(cc), "summary": str(sj)}


# ---------------------------------------------------------------------------------------------- real time
def run_realtime(spec: TrialSpec, run_dir: Path, band_um: float | None = None) -> dict:
    """One trial through the whole daemon (processes, CAN test bus, real-time loop). One at a time. Scored by the
    daemon with the one score (``retinject.rt.scoring``) and the success band ``band_um`` (default the spec's)."""
    import os

    from retinject.experiments.lockstep import trial_config
    from retinject.rt.daemon.daemon import Daemon

    band = float(spec.band_um if band_um is None else band_um)
    cfg = trial_config(spec).with_overrides({"sim.success_band_um": band})
    run_dir.mkdir(parents=True, exist_ok=True)
    sock = f"/tmp/retinject-exp-{os.getpid()}-{spec.seed}-{int(time.time() * 1e3) % 100000}.sock"
    t0 = time.perf_counter()
    s = Daemon(cfg, run_dir=str(run_dir), progress=False, socket_path=sock, quiet=True).run()
    wall = time.perf_counter() - t0
    rel = s.get("final_relative_depth")
    fe = s.get("final_error_um")
    return {
        "spec": spec.as_dict(), "mode": "realtime", "seed": spec.seed, "method": spec.method, "p": spec.p,
        "v_max_mm_s": spec.v_max_mm_s, "ablation": spec.ablation,
        "final_error_um": fe, "final_rel_depth": rel, "success": bool(s.get("success")),
        "rpe_breach": bool(s.get("rpe_breached")), "injected": bool(s.get("injected")), "band_um": s.get("band_um"),
        "thickness_um": None, "final_error_pct": None, "insertion_time_s": None,
        "duration_s": s.get("duration_s"), "perception_ms": s.get("perception_ms"),
        "control_lateness_us": s.get("control_lateness_us"), "overruns": s.get("overruns"),
        "stop_reason": s.get("stop_reason"), "wall_s": wall, "daemon_summary": s,
    }


def compare_modes(specs: list[TrialSpec], out_dir: Path, tolerance_um: float = 10.0, out=None) -> dict:
    """Each spec in real time, then in lockstep with the processing latency the daemon measured (p50), and
    the outcomes side by side. Agreement: same success and RPE-breach outcome, |final error difference| <=
    ``tolerance_um`` (the hold keeps the tip within ``control.hold_tolerance_um`` = 8 um of the layer; the
    remaining difference comes from the real-time loop's frame timing and perception-latency jitter)."""
    from dataclasses import replace

    from retinject.experiments.lockstep import run_trial

    out = out or sys.stdout
    rows = []
    print(f"{'seed':>5} {'method':<13} {'p':>4} {'v':>4} {'lockstep um':>11} {'realtime um':>11} {'diff':>6} "
          f"{'success ls/rt':>13} {'RPE ls/rt':>9} {'agree':>5}", file=out)
    for sp in specs:
        rt = run_realtime(sp, out_dir / f"rt-{sp.method}-p{sp.p}-v{sp.v_max_mm_s}-s{sp.seed}")
        pm = (rt.get("perception_ms") or {}).get("p50")
        ls = run_trial(replace(sp, labels="model", processing_ms=pm if pm is not None else sp.processing_ms))
        a, b = ls.get("final_error_um"), rt.get("final_error_um")
        diff = (a - b) if (a is not None and b is not None) else None
        agree = (ls["success"] == rt["success"] and ls["rpe_breach"] == rt["rpe_breach"]
                 and ((diff is not None and abs(diff) <= tolerance_um) or (a is None and b is None)))
        rows.append({"seed": sp.seed, "method": sp.method, "p": sp.p, "v_max_mm_s": sp.v_max_mm_s,
                     "lockstep_error_um": a, "realtime_error_um": b, "diff_um": diff,
                     "lockstep_success": ls["success"], "realtime_success": rt["success"],
                     "lockstep_rpe": ls["rpe_breach"], "realtime_rpe": rt["rpe_breach"], "agree": bool(agree),
                     "realtime_perception_ms_p50": pm, "realtime_lateness_us": rt.get("control_lateness_us"),
                     "realtime_stop": rt.get("stop_reason")})
        print(f"{sp.seed:>5} {sp.method:<13} {sp.p:4.1f} {sp.v_max_mm_s:4.1f} {_f(a, 11)} {_f(b, 11)} {_f(diff)} "
              f"{str(ls['success'])[0]}/{str(rt['success'])[0]:>11} {str(ls['rpe_breach'])[0]}/{str(rt['rpe_breach'])[0]:>7} "
              f"{'yes' if agree else 'NO':>5}", file=out, flush=True)
    n_ok = sum(r["agree"] for r in rows)
    print(f"agreement: {n_ok}/{len(rows)} within {tolerance_um:g} um and the same success / RPE outcome", file=out)
    return {"rows": rows, "agree": n_ok, "n": len(rows), "tolerance_um": tolerance_um}
