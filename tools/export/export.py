"""Export a segmenter checkpoint to ONNX, verify it against torch, optionally quantise it, write its metadata.

    python -m retinject.tools.export.export CHECKPOINT [--out models/onnx/segmenter.onnx] [--opset 17]
                                  [--val-frames 120] [--quantize] [--calib-frames 24] [--json]

Steps:
1. Build the network core from the checkpoint (``tools/train/model.py``), fold every BatchNorm into its
   convolution, export with a static input ``(n_slices, k*k, Gh, Gw)`` (batch = the B5-scan's slices).
2. ``onnx.checker``; then run ``--val-frames`` held-out simulated B5-scans (the training validation seed)
   through ``retinject.rt.segmenter.Segmenter`` (the production path: Numba pre-processing, ONNX Runtime on one thread,
   Numba argmax) and through torch on the identical network input; print the max abs logit difference and
   the label agreement (must be >= 99.9 %, else the export fails with exit status 1).
3. Validation metrics of the ONNX model on those frames: per-class Dice, surface errors at the tip A-scan by
   phase (``tools/train/metrics.py``).
4. ``--quantize``: static int8 quantisation (QDQ, per-channel int8 weights, uint8 activations) calibrated
   on ``--calib-frames`` simulated frames from a separate seed; prints its latency against fp32 (one pinned
   thread) and its accuracy cost (label agreement with fp32, Dice), written to ``<out stem>_int8.onnx`` with
   its own metadata. The fp32 model stays the shipped one unless int8 is both faster and as accurate.
5. Metadata JSON beside the model (``segmenter.json``): scan shape, pooling, k, normalisation, input/output
   names and shapes, class map, spacing, training seed/steps/wall time, git revision, validation metrics,
   export parity, sha256 of the .onnx file, and the command lines that made the checkpoint and the export.

Exit status 0 on success, 1 when the parity check fails, 2 on bad input (missing checkpoint, ...).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

CALIB_SEED = 77_017
PARITY_MIN = 0.999


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m retinject.tools.export.export", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 2)[2], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="training checkpoint (.pt) written by tools/train/train.py")
    p.add_argument("--out", default="models/onnx/segmenter.onnx", help="ONNX file to write (metadata beside it, .json)")
    p.add_argument("--opset", type=int, default=17, help="ONNX opset (>= 17, default 17)")
    p.add_argument("--val-frames", type=int, default=120, help="held-out simulated B5-scans for parity and metrics")
    p.add_argument("--quantize", action="store_true", help="also write a static int8 model and report its cost")
    p.add_argument("--calib-frames", type=int, default=24, help="simulated calibration frames for --quantize")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    return p


def fold_bn(core):
    """Return a copy of ``core`` with every Conv2d+BatchNorm2d pair fused (eval mode)."""
    import copy

    import torch
    from torch import nn
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    core = copy.deepcopy(core).eval()
    for mod in core.modules():
        if isinstance(mod, nn.Sequential):
            for i in range(len(mod) - 1):
                if isinstance(mod[i], nn.Conv2d) and isinstance(mod[i + 1], nn.BatchNorm2d):
                    mod[i] = fuse_conv_bn_eval(mod[i], mod[i + 1])
                    mod[i + 1] = nn.Identity()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in core.modules())
    return core


def load_checkpoint(path: str):
    """(checkpoint dict, SegCore in eval mode); ``retinject.tools.train.checkpoint``: plain data only
    (``torch.load(weights_only=True)``), every defect a ``ValueError`` (``CheckpointError``) with one line."""
    from retinject.tools.train.checkpoint import build_core, read_checkpoint

    ck = read_checkpoint(path)
    return ck, build_core(ck, str(path))


def export_onnx(core, ck, out: Path, opset: int) -> None:
    import onnx
    import torch

    S = ck["scan_shape"][0]
    k = ck["k"]
    gh, gw = ck["grid"]
    x = torch.zeros(S, k * k, gh, gw)
    out.parent.mkdir(parents=True, exist_ok=True)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(fold_bn(core), x, str(out), input_names=["x"], output_names=["logits"], opset_version=opset,
                          do_constant_folding=True, dynamo=False)
    m = onnx.load(str(out))
    onnx.checker.check_model(m, full_check=True)
    bn = [n for n in m.graph.node if n.op_type == "BatchNormalization"]
    if bn:
        raise RuntimeError("BatchNorm left in the exported graph")


def metadata(ck, onnx_path: Path, opset: int, argv) -> dict:
    from retinject.vocab.scan import CLASS_NAMES
    from retinject.rt.segmenter import METADATA_FORMAT

    S, R, A = ck["scan_shape"]
    k = ck["k"]
    gh, gw = ck["grid"]
    nc = ck["arch"].get("n_classes", 4)
    return {
        "format": METADATA_FORMAT,
        "onnx": onnx_path.name,
        "sha256": hashlib.sha256(onnx_path.read_bytes()).hexdigest(),
        "opset": opset,
        "scan_shape": [S, R, A],
        "spacing_um": {"axial": ck["spacing_um"][0], "lateral": ck["spacing_um"][1], "slice": ck["spacing_um"][2]},
        "preprocess": {
            "pool": ck["pool"], "k": k, "mean": ck["norm"]["mean"], "std": ck["norm"]["std"],
            "doc": "area mean over pool (rows, A-scans); v = (x/255 - mean)/std (float input in [0,1]: (x - mean)/std); "
                   "zero intensity beyond the scan; space-to-depth by k (torch pixel_unshuffle order)",
        },
        "input": {"name": "x", "shape": [S, k * k, gh, gw], "dtype": "float32"},
        "output": {"name": "logits", "shape": [S, nc * k * k, gh, gw], "dtype": "float32",
                   "doc": "depth-to-space by k (torch pixel_shuffle order) then argmax over classes = labels"},
        "label_shape": [S, R // ck["pool"][0], A // ck["pool"][1]],
        "classes": {str(i): n for i, n in enumerate(CLASS_NAMES[:nc])},
        "arch": ck["arch"],
        "training": {
            "seed": ck["seed"], "val_seed": ck["val_seed"], "steps": ck["steps"], "wall_s": round(ck["wall_s"], 1),
            "train_frames": ck["train_frames"], "val_frames": ck["val_frames"], "supervisely": ck.get("supervisely"),
            "git_revision": ck["git_revision"], "command": ck.get("command", ""),
            "val_metrics_torch": ck.get("val_metrics"),
        },
        "export": {"command": " ".join(["python -m retinject.tools.export.export"] + list(argv)), "opset": opset},
    }


def _time_session(path: str, x: np.ndarray, n: int = 30) -> float:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    name = s.get_inputs()[0].name
    for _ in range(5):
        s.run(None, {name: x})
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        s.run(None, {name: x})
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3)


def verify(core, seg, frames, ck):
    """Parity torch vs ONNX (the production wrapper) and validation metrics of the ONNX labels."""
    import torch
    import torch.nn.functional as F

    from retinject.tools.train.metrics import SurfaceErrors, dice_counts, dice_from_counts

    pool, k = ck["pool"], ck["k"]
    S, R, A = ck["scan_shape"]
    hv, wv = R // pool[0], A // pool[1]
    coarse = np.zeros((S, ck["grid"][0] * k, ck["grid"][1] * k), np.uint8)
    from retinject.tools.train.data import coarse_labels

    agree = total = 0
    maxdiff = 0.0
    counts = np.zeros((4, 3), np.int64)
    se = SurfaceErrors(ck["spacing_um"][0], ck["spacing_um"][1])
    labs = []
    for img, lab, truth in frames:
        onnx_lab = seg.segment(img).copy()
        x = torch.from_numpy(seg._x.copy())
        with torch.no_grad():
            logits = core(x)
        maxdiff = max(maxdiff, float(np.abs(logits.numpy() - seg.logits()).max()))
        tl = F.pixel_shuffle(logits, k).argmax(1)[:, :hv, :wv].numpy().astype(np.uint8)
        agree += int((tl == onnx_lab).sum())
        total += tl.size
        coarse_labels(lab, pool[0], pool[1], coarse)
        counts += dice_counts(onnx_lab, coarse[:, :hv, :wv])
        se.add(onnx_lab, truth, pool[0], pool[1])
        labs.append(onnx_lab)
    d = dice_from_counts(counts)
    return {"max_abs_logit_diff": maxdiff, "label_agreement": agree / max(total, 1)}, {
        "dice": d, "dice_fg_mean": float(np.mean([d["needle"], d["ilm"], d["rpe"]])), "surface": se.summary(),
        "frames": len(frames)}, labs


def sim_frames(geom, n, seed):
    from retinject.tools.train.data import SimFrames

    src = SimFrames(geom, seed)
    out = []
    for _ in range(n):
        img, lab, t = src.next()
        out.append((img.copy(), lab.copy(), t))
    return out


def quantize(onnx_path: Path, meta: dict, seg_fp32, frames, calib, argv) -> dict:
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quant_pre_process, quantize_static

    from retinject.rt.segmenter import Segmenter
    from retinject.tools.train.metrics import dice_counts, dice_from_counts

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.items = []
            for img, _, _ in calib:
                seg_fp32.preprocess(img)
                self.items.append(seg_fp32._x.copy())
            self.i = 0

        def get_next(self):
            if self.i >= len(self.items):
                return None
            self.i += 1
            return {"x": self.items[self.i - 1]}

    q_path = onnx_path.with_name(onnx_path.stem + "_int8.onnx")
    pre = onnx_path.with_name(onnx_path.stem + "_pre.tmp.onnx")
    quant_pre_process(str(onnx_path), str(pre))
    quantize_static(str(pre), str(q_path), Reader(), quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, per_channel=True)
    pre.unlink(missing_ok=True)
    qmeta = dict(meta)
    qmeta["onnx"] = q_path.name
    qmeta["sha256"] = hashlib.sha256(q_path.read_bytes()).hexdigest()
    qmeta["quantization"] = {"type": "static int8 QDQ, per-channel int8 weights, uint8 activations",
                             "calib_seed": CALIB_SEED, "calib_frames": len(calib)}
    q_path.with_suffix(".json").write_text(json.dumps(qmeta, indent=1))
    seg_q = Segmenter(q_path, seg_fp32.geom, threads=1)
    agree = total = 0
    counts = np.zeros((4, 3), np.int64)
    from retinject.tools.train.data import coarse_labels

    S = seg_fp32.geom.n_slices
    coarse = np.zeros((S,) + tuple(v * meta["preprocess"]["k"] for v in meta["input"]["shape"][2:]), np.uint8)
    hv, wv = meta["label_shape"][1:]
    for img, lab, _ in frames:
        a = seg_fp32.segment(img).copy()
        b = seg_q.segment(img)
        agree += int((a == b).sum())
        total += a.size
        coarse_labels(lab, meta["preprocess"]["pool"][0], meta["preprocess"]["pool"][1], coarse)
        counts += dice_counts(b, coarse[:, :hv, :wv])
    x = seg_fp32._x.copy()
    t32 = _time_session(str(onnx_path), x)
    t8 = _time_session(str(q_path), x)
    res = {"path": str(q_path), "label_agreement_vs_fp32": agree / max(total, 1), "dice": dice_from_counts(counts),
           "latency_ms_fp32": t32, "latency_ms_int8": t8}
    qmeta["quantization"].update(res)
    q_path.with_suffix(".json").write_text(json.dumps(qmeta, indent=1))
    return res


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser().parse_args(argv)
    if args.opset < 17:
        print("export: --opset must be >= 17", file=sys.stderr)
        return 2
    try:
        ck, core = load_checkpoint(args.checkpoint)
    except (FileNotFoundError, ValueError) as e:
        print(f"export: {e}", file=sys.stderr)
        return 2
    import torch

    torch.set_num_threads(2)
    from retinject.vocab.scan import ScanGeometry, Spacing
    from retinject.rt.segmenter import Segmenter
    from retinject.tools.train.metrics import format_surface_table

    S, R, A = ck["scan_shape"]
    geom = ScanGeometry(S, R, A, Spacing.from_um(*ck["spacing_um"]))
    out = Path(args.out)
    t0 = time.monotonic()
    export_onnx(core, ck, out, args.opset)
    meta = metadata(ck, out, args.opset, argv)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    print(f"exported {out} ({out.stat().st_size / 1024:.0f} KiB), opset {args.opset}")
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})
    except (AttributeError, OSError):
        pass
    seg = Segmenter(out, geom, threads=1)
    from retinject.tools.train.train import VAL_SEED

    frames = sim_frames(geom, args.val_frames, VAL_SEED)
    parity, val, _ = verify(core, seg, frames, ck)
    print(f"parity on {len(frames)} validation B5-scans: max |logit diff| {parity['max_abs_logit_diff']:.3g}, "
          f"label agreement {100 * parity['label_agreement']:.4f} %")
    d = val["dice"]
    print(f"validation (ONNX): Dice needle {d['needle']:.3f} ILM {d['ilm']:.3f} RPE {d['rpe']:.3f} "
          f"background {d['background']:.4f}")
    print(format_surface_table(val["surface"]))
    meta["export"]["parity"] = parity
    meta["validation"] = val
    res = {"onnx": str(out), "parity": parity, "dice": d}
    if args.quantize:
        calib = sim_frames(geom, args.calib_frames, CALIB_SEED)
        q = quantize(out, meta, seg, frames, calib, argv)
        meta["export"]["int8"] = q
        print(f"int8: {q['path']}: label agreement with fp32 {100 * q['label_agreement_vs_fp32']:.3f} %, Dice needle "
              f"{q['dice']['needle']:.3f} ILM {q['dice']['ilm']:.3f} RPE {q['dice']['rpe']:.3f}; network latency "
              f"(1 thread) fp32 {q['latency_ms_fp32']:.2f} ms, int8 {q['latency_ms_int8']:.2f} ms")
        res["int8"] = q
    meta["export"]["wall_s"] = round(time.monotonic() - t0, 1)
    out.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    ok = parity["label_agreement"] >= PARITY_MIN
    if not ok:
        print(f"export: FAILED parity: label agreement {parity['label_agreement']:.5f} < {PARITY_MIN}", file=sys.stderr)
    if args.json:
        print(json.dumps(res))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
