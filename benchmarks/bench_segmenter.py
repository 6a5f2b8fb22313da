"""Segmenter benchmark: latency of one full B5-scan on ONE pinned core, accuracy on held-out simulated frames.

    .venv/bin/python benchmarks/bench_segmenter.py [--model models/onnx/segmenter.onnx] [--iters 300]
        [--cpu N] [--accuracy 60] [--no-reference] [--argmax-compare] [--candidates] [--json]

Latency: ``Segmenter.segment`` (Numba pre-processing + ONNX Runtime, intra_op_num_threads=1 + Numba argmax)
of (5, 1024, 1000) uint8 simulated B5-scans, with the process pinned to one CPU (``os.sched_setaffinity``);
median, p90, p99, max, and the split into pre-processing / inference / post-processing. The reference (the
published approach: MONAI UNet, channels 16..512, five stride-2 levels, on the 5 x 1 x 1024 x 1024 padded
input, exported to ONNX, same single thread, no softmax, argmax in numpy) runs in the same process for the
ratio (needs the ``[train]`` extra: torch + monai; ``--no-reference`` skips it). ``--argmax-compare`` times
the same network with the depth-to-space + ArgMax + Cast(uint8) in the ONNX graph instead of the Numba
kernel; ``--candidates`` times the other architectures that were considered (random weights).

Accuracy (``--accuracy N`` frames from the training validation seed, never trained on): per-class Dice of
the coarse labels; surface errors at the tip A-scan by phase from the labels alone (first occurrence) and,
when ``retinject.rt.geometry.pipeline.Geometry`` is available, after its refinement on the full-resolution
intensities; plus the floor that the coarse ground-truth labels themselves give through the same chain.

Timings depend on what else runs on the machine: the 2-core development box is shared, so state the load.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TARGET_MEDIAN_MS = 10.0
TARGET_P99_MS = 15.0


def pin(cpu: int | None) -> int:
    cpus = sorted(os.sched_getaffinity(0))
    c = cpus[-1] if cpu is None else cpu
    os.sched_setaffinity(0, {c})
    return c


def stats_ms(ts) -> dict:
    a = np.asarray(ts) * 1e3
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "n": int(a.size)}


def sim_frames(geom, n, seed):
    from retinject.tools.train.data import SimFrames

    src = SimFrames(geom, seed)
    return [tuple(v.copy() if isinstance(v, np.ndarray) else v for v in src.next()) for _ in range(n)]


def bench_segmenter(seg, frames, iters):
    """End-to-end and split timings of ``seg.segment`` cycling over ``frames``."""
    from retinject.rt.segmenter import argmax_d2s

    seg.warmup()
    for i in range(10):
        seg.segment(frames[i % len(frames)][0])
    total, pre, inf, post = [], [], [], []
    pc = time.perf_counter
    for i in range(iters):
        vol = frames[i % len(frames)][0]
        t0 = pc()
        seg.segment(vol)
        t1 = pc()
        total.append(t1 - t0)
    for i in range(max(30, iters // 5)):
        vol = frames[i % len(frames)][0]
        t0 = pc()
        seg.preprocess(vol)
        t1 = pc()
        seg.session.run_with_iobinding(seg._io)
        t2 = pc()
        argmax_d2s(seg._y, seg.k, seg.n_classes, seg._labels)
        t3 = pc()
        pre.append(t1 - t0)
        inf.append(t2 - t1)
        post.append(t3 - t2)
    return {"total": stats_ms(total), "pre": stats_ms(pre), "inference": stats_ms(inf), "post": stats_ms(post)}


def bench_in_graph_argmax(model_path, seg, frames, iters):
    """Same network with DepthToSpace + ArgMax + Cast(uint8) + Slice appended in the graph."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    m = onnx.load(str(model_path))
    k = seg.k
    S, hv, wv = seg.label_shape
    g = m.graph
    out = g.output[0].name
    g.node.extend([
        helper.make_node("DepthToSpace", [out], ["d2s"], blocksize=k, mode="CRD"),
        helper.make_node("ArgMax", ["d2s"], ["am"], axis=1, keepdims=0),
        helper.make_node("Cast", ["am"], ["am8"], to=TensorProto.UINT8),
        helper.make_node("Slice", ["am8", "st", "en", "ax"], ["labels"]),
    ])
    g.initializer.extend([helper.make_tensor("st", TensorProto.INT64, [2], [0, 0]),
                          helper.make_tensor("en", TensorProto.INT64, [2], [hv, wv]),
                          helper.make_tensor("ax", TensorProto.INT64, [2], [1, 2])])
    del g.output[:]
    g.output.append(helper.make_tensor_value_info("labels", TensorProto.UINT8, [S, hv, wv]))
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    s = ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])
    ts = []
    agree = 0
    for i in range(iters):
        vol = frames[i % len(frames)][0]
        t0 = time.perf_counter()
        x = seg.preprocess(vol)
        lab = s.run(None, {"x": x})[0]
        ts.append(time.perf_counter() - t0)
        if i < len(frames):
            agree += int((lab == seg.segment(vol)).all())
    return {"total": stats_ms(ts), "identical_frames": agree, "of": min(iters, len(frames))}


def reference_onnx(cache: Path):
    """The reference MONAI UNet (random weights: cost only) as ONNX on (5, 1, 1024, 1024)."""
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / "reference_monai_unet_5x1x1024x1024.onnx"
    if path.is_file():
        return path
    import warnings

    import torch
    from monai.networks.nets import UNet

    torch.manual_seed(0)
    net = UNet(spatial_dims=2, in_channels=1, out_channels=4, channels=(16, 32, 64, 128, 256, 512),
               strides=(2, 2, 2, 2, 2), num_res_units=0).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, torch.zeros(5, 1, 1024, 1024), str(path), input_names=["x"], output_names=["logits"],
                          opset_version=17, dynamo=False)
    return path


def bench_reference(frames, iters, cache):
    import onnxruntime as ort

    path = reference_onnx(cache)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    x = np.zeros((5, 1, 1024, 1024), np.float32)
    ts = []
    for i in range(iters + 1):
        vol = frames[i % len(frames)][0]
        t0 = time.perf_counter()
        x[:, 0, :, :1000] = vol * (1.0 / 255.0)
        y = s.run(None, {"x": x})[0]
        lab = y[:, :, :, :1000].argmax(1).astype(np.uint8)  # noqa: F841
        if i:
            ts.append(time.perf_counter() - t0)
    return {"total": stats_ms(ts), "model": "MONAI UNet 16..512, 5 stride-2 levels, 5x1x1024x1024, ORT 1 thread"}


def bench_candidates():
    """Network-only latency of the architectures considered (random weights, batch 5, one thread)."""
    import tempfile
    import warnings

    import onnxruntime as ort
    import torch

    from retinject.tools.train.model import SegCore, macs_per_slice

    rows = []
    for k, ch, dec0 in [(1, (8, 16, 24, 32), True), (2, (8, 16, 32, 32), False), (2, (16, 16, 32, 32), True),
                        (4, (16, 16, 32, 32), False), (4, (16, 16, 32, 32), True), (4, (16, 32, 32, 32), True)]:
        core = SegCore(k, ch, dec0).eval()
        g = 256 // k
        x = torch.randn(5, k * k, g, g)
        with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            p = os.path.join(d, "m.onnx")
            torch.onnx.export(core, x, p, input_names=["x"], output_names=["y"], opset_version=17, dynamo=False)
            so = ort.SessionOptions()
            so.intra_op_num_threads = 1
            so.log_severity_level = 3
            s = ort.InferenceSession(p, so, providers=["CPUExecutionProvider"])
            xn = x.numpy()
            for _ in range(5):
                s.run(None, {"x": xn})
            ts = []
            for _ in range(30):
                t0 = time.perf_counter()
                s.run(None, {"x": xn})
                ts.append(time.perf_counter() - t0)
        rows.append({"k": k, "channels": list(ch), "dec0": dec0, "mmac_per_bscan": macs_per_slice(core, g, g) / 1e6,
                     "median_ms": float(np.median(ts) * 1e3)})
    return rows


def accuracy(seg, frames, geom, overrides=()):
    from retinject.tools.train.data import coarse_labels
    from retinject.tools.train.metrics import SurfaceErrors, dice_counts, dice_from_counts

    S, hv, wv = seg.label_shape
    ax_um, lat_um = geom.spacing.axial_m * 1e6, geom.spacing.lateral_m * 1e6
    counts = np.zeros((4, 3), np.int64)
    se = SurfaceErrors(ax_um, lat_um)
    coarse = np.zeros((S, seg._x.shape[2] * seg.k, seg._x.shape[3] * seg.k), np.uint8)
    from retinject.config import load_config

    cfg = load_config(overrides=list(overrides))  # a bad override is the caller's error, not "geometry unavailable"
    try:
        from retinject.vocab.estimate import ESTIMATE_DTYPE, F_NEEDLE_FOUND
        from retinject.rt.geometry.pipeline import Geometry

        geo = Geometry(geom, cfg)
        geo.warmup()
        rec = np.zeros((), ESTIMATE_DTYPE)
    except Exception as e:  # geometry not available in this build
        geo = None
        geo_err = repr(e)
    refined = {"net": {}, "gt_labels": {}}
    for img, lab, truth in frames:
        pred = seg.segment(img)
        coarse_labels(lab, seg.row_scale, seg.col_scale, coarse)
        gt = np.ascontiguousarray(coarse[:, :hv, :wv])
        counts += dice_counts(pred, gt)
        se.add(pred, truth, seg.row_scale, seg.col_scale)
        if geo is None or truth.phase == "none":
            continue
        for name, labs in (("net", pred), ("gt_labels", gt)):
            geo.run(labs, rec, intensities=img, row_scale=seg.row_scale, col_scale=seg.col_scale)
            d = refined[name].setdefault(truth.phase, {"needle": [], "ilm": [], "rpe": [], "tip_lateral": [], "missed": 0})
            if not (int(rec["flags"]) & F_NEEDLE_FOUND) or not np.isfinite(rec["tip_row"]):
                d["missed"] += 1
                continue
            d["needle"].append(abs(float(rec["tip_row"]) - truth.tip_row) * ax_um)
            d["tip_lateral"].append(abs(float(rec["tip_ascan"]) - truth.tip_ascan) * lat_um)
            if np.isfinite(rec["ilm_row"]):
                d["ilm"].append(abs(float(rec["ilm_row"]) - truth.ilm_row) * ax_um)
            if np.isfinite(rec["rpe_row"]):
                d["rpe"].append(abs(float(rec["rpe_row"]) - truth.rpe_row) * ax_um)
    out = {"frames": len(frames), "dice": dice_from_counts(counts), "labels_only": se.summary()}
    if geo is not None:
        summ = {}
        for name, per in refined.items():
            summ[name] = {}
            for ph, d in per.items():
                summ[name][ph] = {"missed": d["missed"]}
                for key in ("needle", "ilm", "rpe", "tip_lateral"):
                    v = np.asarray(d[key])
                    summ[name][ph][key] = {"n": int(v.size), "mean_um": float(v.mean()) if v.size else None,
                                           "p95_um": float(np.percentile(v, 95)) if v.size else None}
        out["geometry_refined"] = summ
    else:
        out["geometry_refined"] = f"unavailable: {geo_err}"
    return out


def _fmt(v):
    return "-" if v is None else f"{v:.1f}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models/onnx/segmenter.onnx"))
    p.add_argument("--iters", type=int, default=300, help="timed B5-scans (default 300)")
    p.add_argument("--cpu", type=int, help="CPU to pin to (default: the last one allowed)")
    p.add_argument("--frames", type=int, default=8, help="distinct simulated B5-scans cycled in the timing")
    p.add_argument("--accuracy", type=int, default=0, metavar="N", help="accuracy on N held-out frames (0: skip)")
    p.add_argument("--no-reference", action="store_true", help="skip the reference MONAI UNet")
    p.add_argument("--reference-iters", type=int, default=3)
    p.add_argument("--argmax-compare", action="store_true", help="also time ArgMax inside the ONNX graph")
    p.add_argument("--candidates", action="store_true", help="also time the candidate architectures")
    p.add_argument("--int8", action="store_true", help="also time <model>_int8.onnx if present")
    p.add_argument("--cache", default="/tmp/retinject-bench", help="where the reference ONNX is kept")
    p.add_argument("--json", action="store_true", help="one JSON object as the last line")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="configuration override for the accuracy's geometry (e.g. geometry.drop_shadowed_layers=false); repeatable")
    args = p.parse_args(argv)

    cpu = pin(args.cpu)
    from retinject.vocab.scan import ScanGeometry
    from retinject.rt.segmenter import ModelError, Segmenter

    geom = ScanGeometry()
    try:
        seg = Segmenter(args.model, geom, threads=1)
    except ModelError as e:
        print(f"bench_segmenter: {e}", file=sys.stderr)
        return 2
    load = os.getloadavg()
    res = {"cpu": cpu, "loadavg_1m": load[0], "model": args.model, "label_shape": list(seg.label_shape),
           "row_scale": seg.row_scale, "col_scale": seg.col_scale}
    frames = sim_frames(geom, args.frames, 4242)
    r = bench_segmenter(seg, frames, args.iters)
    res["segmenter"] = r
    t = r["total"]
    print(f"segmenter on CPU {cpu} (1 thread), load avg {load[0]:.2f}: median {t['median']:.2f} ms, p90 {t['p90']:.2f}, "
          f"p99 {t['p99']:.2f}, max {t['max']:.2f} ms over {t['n']} B5-scans "
          f"(targets: median <= {TARGET_MEDIAN_MS}, p99 <= {TARGET_P99_MS})")
    print(f"  split (medians): pre-processing {r['pre']['median']:.2f} ms, inference {r['inference']['median']:.2f} ms, "
          f"post-processing {r['post']['median']:.2f} ms")
    res["targets_met"] = bool(t["median"] <= TARGET_MEDIAN_MS and t["p99"] <= TARGET_P99_MS)
    if args.int8:
        q = Path(args.model).with_name(Path(args.model).stem + "_int8.onnx")
        if q.is_file():
            rq = bench_segmenter(Segmenter(q, geom, threads=1), frames, max(50, args.iters // 3))
            res["int8"] = rq
            print(f"int8 model: median {rq['total']['median']:.2f} ms, p99 {rq['total']['p99']:.2f} ms "
                  f"(inference {rq['inference']['median']:.2f} ms)")
    if args.argmax_compare:
        a = bench_in_graph_argmax(args.model, seg, frames, max(50, args.iters // 3))
        res["in_graph_argmax"] = a
        print(f"in-graph DepthToSpace+ArgMax+Cast: median {a['total']['median']:.2f} ms end to end "
              f"(identical labels on {a['identical_frames']}/{a['of']} frames) vs Numba argmax {t['median']:.2f} ms")
    if args.candidates:
        res["candidates"] = bench_candidates()
        for c in res["candidates"]:
            print(f"  candidate k={c['k']} channels={c['channels']} dec0={c['dec0']}: {c['mmac_per_bscan']:.1f} MMAC/B-scan, "
                  f"network {c['median_ms']:.2f} ms")
    if not args.no_reference:
        try:
            ref = bench_reference(frames, args.reference_iters, Path(args.cache))
            res["reference"] = ref
            ratio = ref["total"]["median"] / t["median"]
            res["speedup_vs_reference"] = ratio
            print(f"reference ({ref['model']}): median {ref['total']['median']:.0f} ms -> this segmenter is {ratio:.0f}x faster")
        except ImportError as e:
            res["reference"] = f"skipped: {e}"
            print(f"reference skipped ({e}); install the [train] extra for it")
    if args.accuracy:
        from retinject.tools.train.metrics import format_surface_table
        from retinject.tools.train.train import VAL_SEED

        acc = accuracy(seg, sim_frames(geom, args.accuracy, VAL_SEED), geom, args.set)
        res["accuracy"] = acc
        d = acc["dice"]
        print(f"accuracy on {acc['frames']} held-out simulated B5-scans: Dice needle {d['needle']:.3f} ILM {d['ilm']:.3f} "
              f"RPE {d['rpe']:.3f} background {d['background']:.4f}")
        print("surface error at the tip A-scan, coarse labels only (first occurrence, block middle):")
        print(format_surface_table(acc["labels_only"]))
        gr = acc["geometry_refined"]
        if isinstance(gr, dict):
            print("after retinject.rt.geometry (refined on full-res intensities), um mean / p95  [net labels | ground-truth coarse labels]:")
            for ph in ("outside", "border", "inside"):
                a, b = gr["net"].get(ph), gr["gt_labels"].get(ph)
                if not a:
                    continue
                parts = [f"{key} {_fmt(a[key]['mean_um'])}/{_fmt(a[key]['p95_um'])} | {_fmt(b[key]['mean_um'])}/{_fmt(b[key]['p95_um'])}"
                         for key in ("needle", "ilm", "rpe", "tip_lateral")]
                print(f"  {ph:8s} " + "   ".join(parts) + f"   (missed {a['missed']} | {b['missed']})")
        else:
            print(f"geometry refinement: {gr}")
    if args.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
