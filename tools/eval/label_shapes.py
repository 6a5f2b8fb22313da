"""The geometry on label volumes shaped like real annotations: tip, ILM, RPE and relative-depth errors.

    python -m retinject.tools.eval.label_shapes [--n 200] [--seed 0] [--kinds deep,shallow,split,partial] [--json]

Generates ``--n`` label volumes with ``retinject.rt.geometry.synth.annotation_case`` (seeds ``seed .. seed + n - 1``, the
kinds in turn), runs each through the same path as ``retinject analyze FILE --labels --json`` (``Geometry.run``
on the labels alone, full resolution, embedded configuration plus ``--set`` overrides) and prints median / p90 /
max of the errors against the polylines: tip row (in the slice nearest the needle's axis), ILM and RPE row at
the estimated tip's A-scan, relative depth. A needle not found counts as an infinite tip error. The targets of
issue 15 are printed beside the figures; exit status 0 whether or not they are met.
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

TARGETS = {  # (median, p90) limits; tip max 10 rows
    "tip_rows": (2.0, 4.0),
    "ilm_rows": (1.5, 4.0),
    "rpe_rows": (1.5, 4.0),
    "rel_depth": (0.01, 0.04),
}
TIP_MAX_ROWS = 10.0


def case_errors(case, rec) -> dict:
    """Errors of one estimate record against an AnnotationCase's truth (rows; NaN where not estimated)."""
    from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND

    f = int(rec["flags"])
    out = {"tip_rows": math.inf, "tip_ascans": math.inf, "ilm_rows": math.nan, "rpe_rows": math.nan,
           "rel_depth": math.nan, "confidence": float(rec["confidence"]), "tip_conf": float(rec["tip_conf"])
           if "tip_conf" in rec.dtype.names else math.nan}
    if not f & F_NEEDLE_FOUND:
        return out
    out["tip_rows"] = abs(float(rec["tip_row"]) - case.tip_row)
    out["tip_ascans"] = abs(float(rec["tip_ascan"]) - case.tip_ascan)
    if f & F_LAYERS_FOUND:
        s = int(rec["tip_slice"])
        ax = np.arange(case.ilm.shape[1], dtype=float)
        a = float(rec["tip_ascan"])
        out["ilm_rows"] = abs(float(rec["ilm_row"]) - float(np.interp(a, ax, case.ilm[s])))
        out["rpe_rows"] = abs(float(rec["rpe_row"]) - float(np.interp(a, ax, case.rpe[s])))
        out["rel_depth"] = abs(float(rec["rel_depth"]) - case.rel_depth)
    return out


def evaluate(n: int = 200, seed: int = 0, kinds=None, overrides=()) -> dict:
    from retinject.config import load_config
    from retinject.vocab.estimate import empty_estimate
    from retinject.rt.geometry.pipeline import Geometry
    from retinject.rt.geometry.synth import ANNOTATION_KINDS, annotation_case

    kinds = list(kinds or ANNOTATION_KINDS)
    cfg = load_config(None, list(overrides))
    geom = cfg.scan_geometry()
    geo = Geometry(geom, cfg)
    rec = empty_estimate()
    rows = []
    for i in range(n):
        kind = kinds[i % len(kinds)]
        case = annotation_case(geom, seed + i, kind)
        geo.run(case.labels, rec, row_scale=1.0, col_scale=1.0, target_p=cfg.control.target_p)
        e = case_errors(case, rec)
        e.update(seed=seed + i, kind=kind, true_rel_depth=case.rel_depth)
        rows.append(e)
    return summarise(rows)


def _stats(v):
    v = np.asarray(v, float)
    missing = int(np.count_nonzero(np.isnan(v)))
    v = v[~np.isnan(v)]
    if v.size == 0:
        return {"median": None, "p90": None, "max": None, "missing": missing}
    r = lambda x: (float(x) if math.isfinite(x) else None)  # noqa: E731
    return {"median": r(np.median(v)), "p90": r(np.percentile(v, 90)), "max": r(np.max(v)), "missing": missing}


def summarise(rows) -> dict:
    out = {"n": len(rows), "by_kind": {}, "all": {}}
    keys = ("tip_rows", "tip_ascans", "ilm_rows", "rpe_rows", "rel_depth")
    for k in keys:
        out["all"][k] = _stats([r[k] for r in rows])
    for kind in sorted({r["kind"] for r in rows}):
        sub = [r for r in rows if r["kind"] == kind]
        out["by_kind"][kind] = {k: _stats([r[k] for r in sub]) for k in keys}
        out["by_kind"][kind]["n"] = len(sub)
    ok = True
    for k, (med, p90) in TARGETS.items():
        st = out["all"][k]
        if st["median"] is None or st["median"] > med or st["p90"] is None or st["p90"] > p90 or st["missing"]:
            ok = False
    tmax = out["all"]["tip_rows"]["max"]
    if tmax is None or tmax > TIP_MAX_ROWS:
        ok = False
    out["targets_met"] = ok
    worst = sorted(rows, key=lambda r: -(r["tip_rows"] if math.isfinite(r["tip_rows"]) else 1e9))[:5]
    out["worst_tip"] = [{"seed": r["seed"], "kind": r["kind"], "tip_rows": r["tip_rows"] if math.isfinite(r["tip_rows"]) else None,
                         "true_rel_depth": round(r["true_rel_depth"], 3)} for r in worst]
    return out


def _fmt(st):
    f = lambda x: "  -  " if x is None else f"{x:6.3f}"  # noqa: E731
    return f"median {f(st['median'])}  p90 {f(st['p90'])}  max {f(st['max'])}" + (f"  missing {st['missing']}" if st["missing"] else "")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m retinject.tools.eval.label_shapes", description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200, help="label volumes (default 200)")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--kinds", default=None, help="comma list of deep,shallow,split,partial (default all)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override")
    ap.add_argument("--json", action="store_true", help="one JSON object on the last line")
    a = ap.parse_args(argv)
    if a.n < 1:
        print("--n must be at least 1", file=sys.stderr)
        return 2
    kinds = a.kinds.split(",") if a.kinds else None
    try:
        res = evaluate(a.n, a.seed, kinds, a.set)
    except ValueError as e:
        print(f"label_shapes: {e}", file=sys.stderr)
        return 2
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"{res['n']} label volumes (seeds {a.seed}..{a.seed + a.n - 1})")
    for k in ("tip_rows", "tip_ascans", "ilm_rows", "rpe_rows", "rel_depth"):
        tgt = TARGETS.get(k)
        print(f"  {k:10s} {_fmt(res['all'][k])}" + (f"   (target median <= {tgt[0]}, p90 <= {tgt[1]})" if tgt else ""))
    for kind, d in res["by_kind"].items():
        print(f"  [{kind}, n={d['n']}] tip {_fmt(d['tip_rows'])} | RPE {_fmt(d['rpe_rows'])}")
    print(f"  worst tips: {res['worst_tip']}")
    print(f"  targets met: {res['targets_met']} (tip max <= {TIP_MAX_ROWS} rows)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
