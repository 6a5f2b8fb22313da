"""Train the segmenter (torch) on simulated B5-scans, optionally mixed with a Supervisely dataset.

    python -m retinject.tools.train.train --out runs/seg --steps 3000 --seed 0        (or: retinject train ...)

Writes into ``--out``: ``last.pt`` (every ``--eval-every`` steps and at the end), ``best.pt`` (best mean
foreground Dice on the validation set), ``metrics.json`` (per evaluation: step, loss, per-class Dice,
surface errors at the tip A-scan by phase), and ``train.log``. A checkpoint holds the architecture, the
weights, the normalisation, pooling, scan geometry, seeds, steps, wall time and validation metrics: all that
``tools/export/export.py`` needs.

Loss: cross-entropy with class weights (thin bands: needle/ILM/RPE are < 1 % of the coarse pixels) plus a
soft Dice over the three foreground classes. Validation: ``--val-frames`` frames from a fixed seed
(``VAL_SEED``, independent of ``--seed``), never seen in training. Intensity augmentation on top of the
renderer's appearance randomisation: gain, gamma, offset, additive noise (per sample).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

VAL_SEED = 90_001
CLASS_WEIGHTS = (1.0, 8.0, 4.0, 4.0)


def git_revision() -> str:
    try:
        root = Path(__file__).resolve().parents[2]
        rev = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True, text=True,
                             timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "tools", "rt/segmenter.py"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return (rev + ("+dirty" if dirty else "")) if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def build_parser(p: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    from retinject.commands._args import number

    p = p or argparse.ArgumentParser(prog="python -m retinject.tools.train.train", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="output directory (checkpoints, metrics)")
    p.add_argument("--steps", type=number(int, 1, 10**7), default=3000, help="optimiser steps (default 3000)")
    p.add_argument("--seed", type=number(int, 0, 2**31 - 1), default=0, help="seed of the training data and the initial weights")
    p.add_argument("--batch", type=number(int, 1, 4096), default=16, help="B-scans per step (default 16)")
    p.add_argument("--train-frames", type=number(int, 1, 10**6), default=600, help="simulated B5-scans in the training set")
    p.add_argument("--val-frames", type=number(int, 1, 10**6), default=120, help="simulated B5-scans in the validation set")
    p.add_argument("--lr", type=number(float, 0.0, 10.0, lo_open=True), default=4e-3, help="peak learning rate (one-cycle)")
    p.add_argument("--eval-every", type=number(int, 1, 10**7), default=500, help="validate and checkpoint every N steps")
    p.add_argument("--crop-cols", type=number(int, 0, 100000), default=32,
                   help="train on random crops this many core-grid columns wide (k*pool A-scans each; 0 = full width)")
    p.add_argument("--threads", type=number(int, 1, 256), default=1, help="torch threads (default 1: on a shared 2-core box one thread trains ~3x faster than two)")
    p.add_argument("--supervisely", metavar="DIR", help="also train on a Supervisely dataset (real B-scans)")
    p.add_argument("--supervisely-weight", type=number(float, 0.0, 1.0), default=0.5,
                   help="fraction of each batch drawn from the Supervisely set (default 0.5)")
    p.add_argument("--init", metavar="CKPT", help="start from this checkpoint's weights (fine-tuning)")
    p.add_argument("--needle-weight", type=number(float, 0.0, 1000.0), default=0.0,
                   help="extra cross-entropy weight on pixels within 3 label pixels of the needle (its end is "
                        "the tip, the surface error that matters most; 0 = off)")
    p.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    p.add_argument("--cache", metavar="DIR", help="keep generated data sets here (reused for the same seeds/sizes)")
    return p


def _sim_set(geom, n, seed, pool, k, progress, cache):
    from retinject.tools.train.data import FrameTruth, make_sim_set

    if cache:
        f = Path(cache) / f"sim_{geom.n_slices}x{geom.n_rows}x{geom.n_ascans}_{n}_{seed}_{pool[0]}x{pool[1]}_k{k}.npz"
        if f.is_file():
            z = np.load(f, allow_pickle=False)
            truths = [FrameTruth(**t) for t in json.loads(str(z["truth"]))]
            return {"x": z["x"], "y": z["y"], "truth": truths, "pool": tuple(pool), "k": k,
                    "grid": tuple(z["grid"]), "seed": seed}
    d = make_sim_set(geom, n, seed, pool, k, progress=progress)
    if cache:
        Path(cache).mkdir(parents=True, exist_ok=True)
        np.savez(f, x=d["x"], y=d["y"], grid=np.array(d["grid"]),
                 truth=json.dumps([t.__dict__ for t in d["truth"]]))
    return d


def evaluate(core, x16, y, truths, norm, k, geom, pool, batch=20):
    """Validation: per-class Dice and surface errors (numpy metrics on the argmax labels)."""
    import torch
    import torch.nn.functional as F

    from retinject.tools.train.metrics import SurfaceErrors, dice_counts, dice_from_counts

    S = geom.n_slices
    hv, wv = geom.n_rows // pool[0], geom.n_ascans // pool[1]
    mean, std = norm
    counts = np.zeros((4, 3), np.int64)
    se = SurfaceErrors(geom.spacing.axial_m * 1e6, geom.spacing.lateral_m * 1e6)
    was = core.training
    core.eval()
    preds = np.zeros((len(x16), hv, wv), np.uint8)
    with torch.no_grad():
        for i in range(0, len(x16), batch):
            xb = torch.from_numpy(x16[i:i + batch].astype(np.float32))
            xb = (xb - mean) / std
            lab = F.pixel_shuffle(core(xb), k).argmax(1)[:, :hv, :wv]
            preds[i:i + batch] = lab.numpy().astype(np.uint8)
    core.train(was)
    counts += dice_counts(preds, y[:, :hv, :wv])
    for f, t in enumerate(truths):
        se.add(preds[f * S:(f + 1) * S], t, pool[0], pool[1])
    d = dice_from_counts(counts)
    return {"dice": d, "dice_fg_mean": float(np.mean([d["needle"], d["ilm"], d["rpe"]])), "surface": se.summary()}


def train(args) -> dict:
    import torch

    from retinject.tools.train.checkpoint import FORMAT, plain
    import torch.nn.functional as F
    from tqdm import tqdm

    from retinject.vocab.scan import ScanGeometry
    from retinject.tools.train.data import class_counts, grid_for
    from retinject.tools.train.metrics import format_surface_table
    from retinject.tools.train.model import DEFAULT_ARCH, SegNet, macs_per_slice

    t_start = time.monotonic()
    init_ck = None
    if args.init:  # checked before any work: plain weights only (a crafted pickle is refused, nothing of it runs)
        from retinject.tools.train.checkpoint import read_checkpoint

        init_ck = read_checkpoint(args.init)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log = open(out / "train.log", "a", encoding="utf-8")

    def say(msg):
        print(msg, flush=True)
        log.write(msg + "\n")
        log.flush()

    torch.set_num_threads(max(1, args.threads))
    torch.manual_seed(args.seed)
    rng = np.random.default_rng([args.seed, 0x7A1])
    geom = ScanGeometry()
    arch = dict(DEFAULT_ARCH)
    k = arch["k"]
    pool = (4, 4)
    grid = grid_for(geom, pool, k)
    progress = not args.no_progress
    say(f"train: out={out} steps={args.steps} seed={args.seed} batch={args.batch} train_frames={args.train_frames} "
        f"val_frames={args.val_frames} threads={args.threads} git={git_revision()}")
    tr = _sim_set(geom, args.train_frames, args.seed, pool, k, progress, args.cache)
    va = _sim_set(geom, args.val_frames, VAL_SEED, pool, k, progress, args.cache)
    xs, ys = [tr["x"]], [tr["y"]]
    n_sim = len(tr["x"])
    sup_n = 0
    if args.supervisely:
        from retinject.tools.train.supervisely import load_supervisely_set

        sx, sy = load_supervisely_set(args.supervisely, pool, k, grid)
        sup_n = len(sx)
        xs.append(sx)
        ys.append(sy)
        say(f"supervisely: {sup_n} B-scans from {args.supervisely}")
    X = np.concatenate(xs) if len(xs) > 1 else xs[0]
    Y = np.concatenate(ys) if len(ys) > 1 else ys[0]
    hv, wv = geom.n_rows // pool[0], geom.n_ascans // pool[1]
    valid = np.zeros((grid[0] * k, grid[1] * k), bool)
    valid[:hv, :wv] = True
    xv = X[: min(len(X), 400)].astype(np.float32)
    vmask = F.pixel_unshuffle(torch.from_numpy(valid[None, None].astype(np.float32)), k)[0].numpy() > 0
    vals = xv[:, vmask]
    norm = (float(vals.mean()), float(vals.std() + 1e-6))
    cc = class_counts(Y)
    say(f"data: {len(X)} B-scans ({n_sim} simulated), classes {cc.tolist()}, norm mean {norm[0]:.4f} std {norm[1]:.4f}, "
        f"generated in {time.monotonic() - t_start:.0f} s")

    model = SegNet(arch)
    core = model.core
    if init_ck is not None:
        from retinject.tools.train.checkpoint import load_weights

        load_weights(core, init_ck, str(args.init))
        say(f"init from {args.init}")
    say(f"model: {arch}, {sum(p.numel() for p in core.parameters())} parameters, "
        f"{macs_per_slice(core, *grid) / 1e6:.1f} M MAC per B-scan")
    opt = torch.optim.AdamW(core.parameters(), lr=args.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=max(args.steps, 1), pct_start=0.15)
    wts = torch.tensor(CLASS_WEIGHTS, dtype=torch.float32)
    vmask_t = torch.from_numpy(vmask.astype(np.float32))[None]
    valid_t = torch.from_numpy(valid)[None]
    history = []
    best = -1.0
    metrics = None

    def checkpoint(path, step, metrics):
        torch.save({k: (v if k == "state_dict" else plain(v)) for k, v in {
            "format": FORMAT, "arch": plain(arch), "state_dict": core.state_dict(),
            "norm": {"mean": norm[0], "std": norm[1]}, "pool": list(pool), "k": k, "grid": list(grid),
            "scan_shape": list(geom.shape), "spacing_um": list(geom.spacing.as_um()),
            "seed": args.seed, "val_seed": VAL_SEED, "train_frames": args.train_frames, "val_frames": args.val_frames,
            "supervisely": args.supervisely, "steps": step, "wall_s": time.monotonic() - t_start,
            "git_revision": git_revision(), "val_metrics": plain(metrics),
            "command": " ".join(sys.argv) if sys.argv else "",
        }.items()}, path)

    bar = tqdm(range(1, args.steps + 1), desc="train", unit="step", disable=not progress, mininterval=2.0)
    run_loss = None
    for step in bar:
        if sup_n and rng.random() < args.supervisely_weight:
            idx = rng.integers(n_sim, len(X), size=args.batch)
        else:
            idx = rng.integers(0, n_sim, size=args.batch)
        c0, c1 = 0, grid[1]
        if 0 < args.crop_cols < grid[1]:
            c0 = int(rng.integers(0, grid[1] - args.crop_cols + 1))
            c1 = c0 + args.crop_cols
        xb = torch.from_numpy(X[idx, :, :, c0:c1].astype(np.float32))
        yb = torch.from_numpy(Y[idx, :, c0 * k:c1 * k].astype(np.int64))
        vm = vmask_t[..., c0:c1]
        vt = valid_t[..., c0 * k:c1 * k]
        # intensity augmentation in [0, 1] before normalising; the padding stays at 0
        b = xb.shape[0]
        gain = torch.empty(b, 1, 1, 1).uniform_(0.75, 1.3)
        gamma = torch.exp(torch.empty(b, 1, 1, 1).uniform_(-0.3, 0.3))
        off = torch.empty(b, 1, 1, 1).uniform_(-0.04, 0.06)
        noise = torch.empty(b, 1, 1, 1).uniform_(0.0, 0.04)
        xb = (xb.clamp(0, 1) ** gamma * gain + off + noise * torch.randn_like(xb)).clamp(0, 1) * vm
        xb = (xb - norm[0]) / norm[1]
        logits = F.pixel_shuffle(core(xb), k)
        ce = F.cross_entropy(logits, yb, weight=wts, reduction="none")
        oh = F.one_hot(yb, 4).permute(0, 3, 1, 2).float()
        if args.needle_weight > 0:  # the needle's neighbourhood (3 label pixels around it) counts more
            near = F.max_pool2d(oh[:, 1:2], 7, stride=1, padding=3)[:, 0]
            ce = ce * (1.0 + args.needle_weight * near)
        ce = (ce * vt).sum() / (vt.sum() * b)
        prob = logits.softmax(1)
        m = vt[:, None].float()
        inter = (prob * oh * m).sum((0, 2, 3))
        den = (prob * m).sum((0, 2, 3)) + (oh * m).sum((0, 2, 3))
        dice = 1 - ((2 * inter + 1.0) / (den + 1.0))[1:].mean()
        loss = ce + dice
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        lv = float(loss.detach())
        run_loss = lv if run_loss is None else 0.98 * run_loss + 0.02 * lv
        if step % 20 == 0:
            bar.set_postfix(loss=f"{run_loss:.3f}", ce=f"{float(ce.detach()):.3f}", dice=f"{float(dice.detach()):.3f}")
        if step % args.eval_every == 0 or step == args.steps:
            metrics = evaluate(core, va["x"], va["y"], va["truth"], norm, k, geom, pool)
            metrics.update(step=step, loss=run_loss, wall_s=time.monotonic() - t_start)
            history.append(metrics)
            d = metrics["dice"]
            say(f"step {step}: loss {run_loss:.4f}  Dice needle {d['needle']:.3f} ILM {d['ilm']:.3f} "
                f"RPE {d['rpe']:.3f} background {d['background']:.4f}  ({metrics['wall_s']:.0f} s)")
            checkpoint(out / "last.pt", step, metrics)
            if metrics["dice_fg_mean"] > best:
                best = metrics["dice_fg_mean"]
                checkpoint(out / "best.pt", step, metrics)
            (out / "metrics.json").write_text(json.dumps(history, indent=1))
    if metrics is not None:
        say(format_surface_table(metrics["surface"]))
    wall = time.monotonic() - t_start
    say(f"done: {args.steps} steps in {wall:.0f} s wall ({os.cpu_count()} CPUs, shared with other work)")
    log.close()
    return {"out": str(out), "steps": args.steps, "wall_s": wall, "best_dice_fg_mean": best,
            "final": metrics, "checkpoint": str(out / "best.pt")}


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    res = train(args)
    print(json.dumps({k: v for k, v in res.items() if k != "final"}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
