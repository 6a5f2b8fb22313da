"""``retinject import-reference DIR --out FILE.mcap``: a run directory of the authors' reference implementation
(github.com/demirarikan/oct-depth-control) as our recording, to replay (``daemon.oct_source = replay``),
analyse or fine-tune on.

What it reads: ``DIR/oct_volumes/volume_<n>.npy`` (``n`` = the volume's number; sorted by it), each a float
array (n_slices, n_rows, n_ascans + 2 * pad) - (5, 1024, 1024) for the reference geometry: the 1000 A-scans
with ``pad`` = 12 columns added on each side for the network. Values are in 0..1 or in 0..255 (the reference
scaled its samples by 1/65536, and by 255 for its network): the scale is detected from the whole run (its
largest value) and the volumes are stored as uint8 ``round(x * 255)`` or ``round(x)``. ``seg_images/`` and
``result_oct/`` are not imported (they are the reference's own outputs). Frames are stamped
``n * --frame-period-ms`` (the reference logs no acquisition times), ``frame_seq`` = ``n``.

Everything is checked before anything is written: a file that does not load, has another shape, holds
non-finite or negative values, or a run whose values exceed 255 is refused with a line naming the file.
"""
from __future__ import annotations

HELP = "the reference implementation's run directory (oct_volumes/*.npy) as a recording"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("dir", type=nonempty("run directory"), help="the reference's run directory (holds oct_volumes/)")
    p.add_argument("--out", required=True, type=nonempty("--out file"), help="FILE.mcap")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--pad", type=number(int, 0, 4096), default=12, help="columns of padding on each side (default 12)")
    p.add_argument("--frame-period-ms", type=number(float, 1.0, 10000.0), default=115.0,
                   help="time between volumes for the stamps (default 115)")
    p.add_argument("--json", action="store_true", help="print only the JSON summary")
    p.add_argument("--config", type=nonempty("--config path"), help="TOML configuration (the scan section)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")


def find_volumes(d):
    """``(n, path)`` of ``d/oct_volumes/volume_<n>.npy``, sorted by ``n``; other names are left out."""
    import re

    vd = d / "oct_volumes"
    out = []
    for p in vd.iterdir():
        m = re.fullmatch(r"volume_(\d+)\.npy", p.name)
        if m and p.is_file():
            out.append((int(m.group(1)), p))
    return sorted(out)


def run(args) -> int:
    import json
    import os
    import sys
    from pathlib import Path

    import numpy as np

    from retinject.drivers.oct.recording import RecordingWriter
    from retinject.config import load_config
    from retinject.vocab.errors import UserError

    d = Path(args.dir)
    out = Path(args.out)
    if not d.is_dir():
        raise UserError(f"{d}: not a directory")
    if not (d / "oct_volumes").is_dir():
        raise UserError(f"{d}: no oct_volumes/ directory (not a run directory of the reference implementation)")
    if out.suffix.lower() != ".mcap":
        raise UserError(f"--out {out}: expected a .mcap file name")
    if out.exists() and not args.force:
        raise UserError(f"--out {out}: exists; choose another name or pass --force")
    cfg = load_config(args.config, args.set)
    g = cfg.scan_geometry()
    want = (g.n_slices, g.n_rows, g.n_ascans + 2 * args.pad)
    vols = find_volumes(d)
    if not vols:
        raise UserError(f"{d / 'oct_volumes'}: no volume_<n>.npy files")
    skipped = sorted(p.name for p in (d / "oct_volumes").iterdir() if p.name not in {q.name for _, q in vols})
    # pass 1: every file loads, has the shape, finite values >= 0; the run's largest value decides the scale
    vmax = 0.0
    for n, p in vols:
        try:
            a = np.load(p, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise UserError(f"{p}: cannot be read as a numpy array: {e}") from None
        if a.shape != want:
            hint = ""
            if a.ndim == 3 and a.shape[:2] == want[:2]:
                hint = (f" ({a.shape[2]} columns = {g.n_ascans} A-scans + 2 x {(a.shape[2] - g.n_ascans) / 2:g} padding? "
                        "then pass --pad accordingly)")
            raise UserError(f"{p}: shape {a.shape}, expected {want} (scan {g.n_slices} x {g.n_rows} x {g.n_ascans} "
                            f"plus {args.pad} padding columns on each side){hint}")
        if a.dtype.kind not in "fiu":
            raise UserError(f"{p}: dtype {a.dtype} is not numeric")
        a = np.asarray(a, np.float64)
        if not np.isfinite(a).all():
            raise UserError(f"{p}: holds NaN or infinite values")
        lo, hi = float(a.min()), float(a.max())
        if lo < 0.0:
            raise UserError(f"{p}: holds negative values (min {lo:g}): not OCT intensities in 0..1 or 0..255")
        vmax = max(vmax, hi)
    if vmax > 255.0 + 1e-6:
        raise UserError(f"{d}: values up to {vmax:g}: neither 0..1 nor 0..255 (the reference's two scales)")
    scale = 255.0 if vmax <= 1.0 + 1e-6 else 1.0
    # pass 2: write
    period_ns = int(round(args.frame_period_ms * 1e6))
    tmp = out.with_name(out.name + ".part")
    img = np.zeros(g.shape, np.uint8)
    info = {"source": "reference", "dir": str(d.resolve()), "scale": "0..1" if scale == 255.0 else "0..255",
            "pad": str(args.pad), "files": str(len(vols)), "frame_period_ms": f"{args.frame_period_ms:g}",
            "not_imported": ",".join(x for x in ("seg_images", "result_oct") if (d / x).exists())}
    try:
        with RecordingWriter(tmp, g, info=info) as w:
            for n, p in vols:
                a = np.load(p, mmap_mode="r", allow_pickle=False)
                crop = np.array(a[:, :, args.pad:args.pad + g.n_ascans], np.float64)  # a copy (the file is mapped read-only)
                np.clip(np.rint(crop * scale), 0, 255, out=crop)
                img[...] = crop
                w.write(img, n * period_ns, n)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, out)
    summ = {"out": str(out), "volumes": len(vols), "first": vols[0][0], "last": vols[-1][0],
            "scale": info["scale"], "pad": args.pad, "shape": list(g.shape), "skipped_files": skipped[:20]}
    if not args.json:
        print(f"imported {len(vols)} volumes ({info['scale']}, {args.pad} padding columns removed each side) to {out}",
              file=sys.stderr)
    print(json.dumps(summ), flush=True)
    return 0
