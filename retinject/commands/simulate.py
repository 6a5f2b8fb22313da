"""``retinject simulate``: write a recorded simulated insertion (images, labels, ground truth).

The needle advances along its axis at constant speed from its start above the ILM, dents the ILM, punctures
it and ends inside the retina (by default at relative depth 0.65 of the rest retina), over ``--frames``
B5-scans, so that all phases (outside, border, inside) appear. Output in ``--out``: ``recording.mcap``
(format: ``drivers/oct/recording.py``), ``summary.json``, and with ``--png`` one PNG per chosen frame with the
five B-scans and the label overlay. The same seed and configuration give the same data (byte-identical file).
"""
from __future__ import annotations

import json
import math
import sys

HELP = "write a recorded simulated insertion (images, labels, ground truth)"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("--out", required=True, type=nonempty("--out directory"), help="output directory (created)")
    p.add_argument("--force", action="store_true", help="overwrite a recording already in --out")
    p.add_argument("--frames", type=number(int, 1, 100000), default=40, help="number of B5-scans, 1..100000 (default 40)")
    p.add_argument("--seed", type=number(int, 0, 2**31 - 1), default=None, help="seed of eye, OCT noise (default: sim.seed)")
    p.add_argument("--speed-mm-s", type=number(float, 0.001, 10.0), default=None,
                   help="insertion speed along the needle axis (default: chosen to reach --final-depth)")
    p.add_argument("--final-depth", type=number(float, 0.0, 1.5, lo_open=True), default=0.65,
                   help="relative depth (0 ILM, 1 RPE) of the tip at the last frame, rest retina (default 0.65)")
    p.add_argument("--png", action="store_true", help="save PNGs (five B-scans + label overlay) of some frames")
    p.add_argument("--png-frames", default=None, metavar="I,J,..",
                   help="frames to save with --png (default: one per phase: last outside, deepest dent, last)")
    p.add_argument("--no-labels", action="store_true", help="do not store labels")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on the last line")
    p.add_argument("--config", help="TOML configuration file (default: embedded defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from retinject.config import load_config
    from retinject.vocab.errors import UserError

    if not (1 <= args.frames <= 100000):
        raise UserError(f"--frames {args.frames}: must be in 1 .. 100000")
    if not (0.0 < args.final_depth < 1.5):
        raise UserError(f"--final-depth {args.final_depth}: must be in (0, 1.5)")
    if args.speed_mm_s is not None and not (0.001 <= args.speed_mm_s <= 10.0):
        raise UserError(f"--speed-mm-s {args.speed_mm_s}: must be in 0.001 .. 10 mm/s")
    if args.seed is not None and not (0 <= args.seed < 2**31):
        raise UserError(f"--seed {args.seed}: must be in 0 .. 2^31-1")
    cfg = load_config(args.config, args.set)
    if args.seed is not None:
        cfg = cfg.with_overrides({"sim.seed": args.seed})
    png_frames = None
    if args.png_frames:
        try:
            png_frames = sorted({int(x) for x in args.png_frames.split(",") if x.strip()})
        except ValueError:
            raise UserError(f"--png-frames {args.png_frames!r}: expected comma-separated frame numbers") from None
        bad = [i for i in png_frames if not 0 <= i < args.frames]
        if bad:
            raise UserError(f"--png-frames: {bad} outside 0 .. {args.frames - 1}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a directory")
    if (out / "recording.mcap").exists() and not args.force:
        raise UserError(f"--out {out}: already holds a recording (recording.mcap); choose another directory or "
                        "pass --force to overwrite it")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out}: cannot create the directory: {e.strerror or e}") from None

    from tqdm import tqdm

    from retinject.drivers.oct.recording import RecordingWriter
    from retinject.drivers.sim.world import SimWorld

    world = SimWorld(cfg)
    tissue = world.tissue
    period = world.frame_period_ns
    travel = tissue.travel_to_rel_depth(args.final_depth)
    dur_s = args.frames * period * 1e-9
    speed = args.speed_mm_s * 1e-3 if args.speed_mm_s is not None else travel / dur_s
    a = tissue.angle_rad
    u = np.array([math.cos(a), 0.0, math.sin(a)])
    tip0 = world.tip0_xyz_m

    def tip_of_t(t_ns: int):
        return tip0 + u * (speed * t_ns * 1e-9)

    info = {"source": "retinject simulate", "seed": world.seed, "frames": args.frames,
            "speed_m_s": repr(speed), "config": json.dumps(cfg.as_dict(), sort_keys=True),
            "eye": json.dumps(world.params.as_dict(), sort_keys=True)}
    rec_path = out / "recording.mcap"
    truths = []
    keep = {}
    want = set(png_frames or [])
    with RecordingWriter(rec_path, world.geom, labels=not args.no_labels, ground_truth=True, info=info) as w:
        for k in tqdm(range(args.frames), desc="simulate", unit="frame", file=sys.stderr, disable=None):
            f = world.acquire(k * period, tip_of_t)
            w.write(f.image, f.t_acq_ns, f.frame_seq, f.labels, f.truth)
            truths.append(f.truth)
            if args.png and (k in want or png_frames is None):
                keep[k] = (f.image.copy(), f.labels.copy() if f.labels is not None else None, f.truth)
                if png_frames is None:  # only what the default choice may need
                    keep = _prune_default(keep, truths)
    phases = [t.phase for t in truths]
    punct = next((i for i, t in enumerate(truths) if t.punctured), None)
    summary = {
        "out": str(rec_path), "frames": args.frames, "seed": world.seed, "speed_mm_s": speed * 1e3,
        "frame_period_ms": period * 1e-6,
        "phases": {p: phases.count(p) for p in ("outside", "border", "inside")},
        "puncture_frame": punct,
        "max_indentation_um": max(t.indentation_m for t in truths) * 1e6,
        "final_rel_depth": truths[-1].rel_depth,
        "pngs": [],
    }
    if args.png:
        chosen = png_frames if png_frames is not None else _default_png_frames(truths)
        for k in chosen:
            img, lab, tr = keep[k]
            p = out / f"frame_{k:04d}.png"
            save_png(p, img, lab, tr, world.geom, title=f"frame {k}")
            summary["pngs"].append(str(p))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"wrote {rec_path} ({args.frames} frames; phases {summary['phases']}; puncture at frame {punct})")
    return 0


def _default_png_frames(truths) -> list[int]:
    out = []
    outside = [i for i, t in enumerate(truths) if t.phase == "outside" and not t.punctured]
    if outside:
        out.append(outside[-1])
    border = [i for i, t in enumerate(truths) if t.phase == "border"]
    if border:
        out.append(max(border, key=lambda i: truths[i].indentation_m))
    out.append(len(truths) - 1)
    return sorted(set(out))


def _prune_default(keep, truths):
    # keep only frames that can still be chosen by _default_png_frames: the newest frame, the newest outside
    # frame, and the deepest-dent border frame so far
    cand = set(_default_png_frames(truths))
    return {k: v for k, v in keep.items() if k in cand}


def save_png(path, img, lab, truth, geom, title: str = "", dpi: int = 80) -> None:
    """The five B-scans (top row) and the same with the label overlay (bottom row: needle red, ILM green,
    RPE cyan, true tip yellow +)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ns = img.shape[0]
    rows = 2 if lab is not None else 1
    fig, axes = plt.subplots(rows, ns, figsize=(3.0 * ns, 3.1 * rows + 0.4), squeeze=False)
    colors = np.array([[0, 0, 0, 0], [1, 0.15, 0.1, 1], [0.1, 1, 0.2, 1], [0.1, 0.8, 1, 1]])
    for s in range(ns):
        for r in range(rows):
            ax = axes[r, s]
            ax.imshow(img[s], cmap="gray", vmin=0, vmax=255, aspect="auto", interpolation="antialiased")
            if r == 1:
                m = lab[s]
                th = m.copy()
                for d in range(1, 4):  # thicken the bands for visibility at figure scale
                    th[d:] = np.maximum(th[d:], m[:-d])
                ax.imshow(colors[th], aspect="auto", interpolation="nearest")
                if truth is not None and truth.tip_slice == s:
                    ax.plot([truth.tip_ascan], [truth.tip_row], marker="+", color="yellow", ms=10, mew=1.5)
            ax.set_xticks([])
            ax.set_yticks([])
        axes[0, s].set_title(f"slice {s}", fontsize=9)
    if truth is not None:
        title = (f"{title}  phase {truth.phase}, tip rel. depth {truth.rel_depth:.2f}, "
                 f"ILM dent {truth.indentation_m * 1e6:.0f} um")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
