"""``retinject analyze FILE``: the geometry (and, for intensities, the segmentation) of one B5 volume.

FILE is a ``.npy`` array (slice, row, A-scan): with ``--labels`` a label volume (uint8, 0 background,
1 needle, 2 ILM, 3 RPE), otherwise intensities (uint8, or float32 in [0, 1]) that the shipped segmenter
labels first. A ``.npz`` is accepted too (key ``labels`` with ``--labels``, else ``image``/``images``/``vol``;
a single array is used as is). The scan geometry is the file's shape with ``--spacing-um`` (default the
reference Leica spacing). Prints a human summary, or with ``--json`` one JSON object on the last line of
stdout (rows/A-scans are full-resolution scan units, depths um). Exit 0 with a needle found, 1 when no
needle was found (JSON still printed, message on stderr), 2 on unusable input (message on stderr).
"""
from __future__ import annotations

import json
import math
import sys

HELP = "geometry (and segmentation) of one B5 volume (.npy)"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("file", metavar="FILE", type=nonempty("volume file path"), help=".npy volume (slice, row, A-scan); .npz accepted")
    p.add_argument("--labels", action="store_true", help="FILE holds labels (0..3), not intensities")
    p.add_argument("--json", action="store_true", help="print one JSON object (last line of stdout)")
    p.add_argument("--spacing-um", metavar="AXIAL,LATERAL,SLICE", help="voxel spacing in um (default 3.30,4.0,25.0)")
    p.add_argument("--p", type=number(float, 0.0, 1.0), default=None, metavar="P",
                   help="relative depth of the virtual target layer, 0 ILM .. 1 RPE (default control.target_p)")
    p.add_argument("--png", metavar="OUT", type=nonempty("--png path"),
                   help="also write the five B-scans with surfaces, shadow fills, tip, target (an existing directory: "
                        "FILE_analysis.png inside it; no extension: .png)")
    p.add_argument("--config", help="TOML configuration (default: embedded defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a config key")


#: largest volume accepted from a file (bytes): 200 reference B5-scans of float32; a header that claims more is
#: refused before anything is allocated
MAX_VOLUME_BYTES = 1 << 30


def _check_header(f, avail: int, where: str) -> None:
    """Read an .npy header from ``f`` and refuse what must not be loaded: object dtypes (pickles), shapes that
    are no B5 volume, and more data than the file (or zip member) holds or than ``MAX_VOLUME_BYTES``."""
    import numpy as np

    from retinject.vocab.errors import UserError

    fmt = np.lib.format
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = fmt.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = fmt.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy format version {version}")
    except Exception as e:  # noqa: BLE001 - a forged header makes numpy's parser raise many kinds
        raise UserError(f"{where}: not a valid .npy array ({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
    if dtype.hasobject:
        raise UserError(f"{where}: holds Python objects (dtype {dtype}), not numbers: refused (loading it would unpickle)")
    if len(shape) != 3:
        raise UserError(f"{where}: expected a 3-D volume (slice, row, A-scan), the header says shape {shape}")
    n = 1
    for d in shape:
        n *= int(d)
    need = n * dtype.itemsize
    if need > MAX_VOLUME_BYTES:
        raise UserError(f"{where}: the header claims shape {shape} ({need / 2**30:.1f} GiB of {dtype}); at most "
                        f"{MAX_VOLUME_BYTES / 2**30:.0f} GiB is accepted")
    here = f.tell()
    if avail - here < need:
        raise UserError(f"{where}: the header claims shape {shape} of {dtype} ({need} bytes) but only "
                        f"{max(avail - here, 0)} bytes follow: truncated or forged")


def _load(path: str, labels: bool):
    import zipfile
    from pathlib import Path

    import numpy as np

    from retinject.vocab.errors import UserError

    p = Path(path)
    if not p.exists():
        raise UserError(f"{path}: no such file")
    if p.is_dir():
        raise UserError(f"{path} is a directory, not a volume file")
    if not p.is_file():
        raise UserError(f"{path}: not a regular file")
    try:
        with open(p, "rb") as f:
            magic = f.read(6)
    except OSError as e:
        raise UserError(f"{path}: cannot be read: {e.strerror or e}") from None
    if magic.startswith(b"PK"):  # .npz: a zip of .npy members
        try:
            with zipfile.ZipFile(p) as z:
                members = {n[:-4] if n.endswith(".npy") else n: n for n in z.namelist()}
                keys = list(members)
                order = ["labels", "label", "lab"] if labels else ["image", "images", "img", "vol", "volume", "intensities"]
                key = next((k for k in order if k in keys), keys[0] if len(keys) == 1 else None)
                if key is None:
                    raise UserError(f"{path}: .npz holds {keys}; expected a key named {' or '.join(order)}")
                info = z.getinfo(members[key])
                with z.open(info) as f:
                    _check_header(f, info.file_size, f"{path} [{key}]")
                with z.open(info) as f:
                    arr = np.lib.format.read_array(f, allow_pickle=False)
        except UserError:
            raise
        except Exception as e:  # noqa: BLE001 - zipfile and numpy raise many kinds for a damaged archive
            raise UserError(f"{path}: not a readable .npz archive ({type(e).__name__}: "
                            f"{' '.join(str(e).split())[:120]})") from None
    elif magic.startswith(b"\x93NUMPY"):
        try:
            with open(p, "rb") as f:
                _check_header(f, p.stat().st_size, str(path))
                f.seek(0)
                arr = np.lib.format.read_array(f, allow_pickle=False)
        except UserError:
            raise
        except Exception as e:  # noqa: BLE001 - numpy raises many kinds for a damaged array
            raise UserError(f"{path}: damaged .npy array ({type(e).__name__}: {' '.join(str(e).split())[:120]})") from None
    else:
        raise UserError(f"{path}: not a NumPy .npy/.npz array file")
    if not isinstance(arr, np.ndarray) or arr.dtype == object:
        raise UserError(f"{path}: does not hold a numeric array")
    return np.ascontiguousarray(arr)


def _png_path(text: str, volume_file: str):
    """Where ``--png`` writes: an existing directory gets ``<volume>_analysis.png`` inside it; no extension gets
    ``.png``; an extension matplotlib cannot write, or a missing directory, is a ``UserError`` (before any work)."""
    from pathlib import Path

    from retinject.vocab.errors import UserError

    p = Path(text)
    if p.is_dir():
        p = p / f"{Path(volume_file).stem}_analysis.png"
    elif not p.suffix:
        p = p.with_suffix(".png")
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backend_bases import FigureCanvasBase

    kinds = FigureCanvasBase.get_supported_filetypes()
    if p.suffix.lower().lstrip(".") not in kinds:
        raise UserError(f"--png {text}: unknown image type {p.suffix!r} (use one of {', '.join(sorted(kinds))})")
    if not p.parent.is_dir():
        raise UserError(f"--png {text}: directory {p.parent} does not exist")
    if p.exists() and not p.is_file():
        raise UserError(f"--png {text}: {p} exists and is not a file")
    return p


#: more labelled pixels than this fraction: not a segmentation (surfaces are thin bands; noise fills the volume)
MAX_LABELLED_FRACTION = 0.35


def _spacing(text: str | None):
    from retinject.vocab.errors import UserError
    from retinject.vocab.scan import Spacing

    if text is None:
        return Spacing()
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise UserError(f"--spacing-um {text!r}: expected three numbers AXIAL,LATERAL,SLICE in um") from None
    if len(vals) != 3 or not all(math.isfinite(v) and 0 < v <= 10000 for v in vals):
        raise UserError(f"--spacing-um {text!r}: expected three numbers AXIAL,LATERAL,SLICE in um (each > 0, <= 10000)")
    return Spacing.from_um(*vals)


def _num(v, nd=3):
    v = float(v)
    return round(v, nd) if math.isfinite(v) else None


def result_dict(rec, geom, diag: dict | None = None) -> dict:
    """JSON-able summary of one estimate record (rows/A-scans full-res, depths um)."""
    from retinject.vocab.estimate import (
        F_ILM_INPAINTED,
        F_LAYERS_FOUND,
        F_NEEDLE_FOUND,
        F_RPE_INPAINTED,
        F_TIP_ABOVE_ILM,
        F_TIP_EXTENDED,
    )

    f = int(rec["flags"])
    um = 1e6
    found = bool(f & F_NEEDLE_FOUND)
    d = {
        "needle_found": found,
        "layers_found": bool(f & F_LAYERS_FOUND),
        "tip": {"slice": int(rec["tip_slice"]), "ascan": _num(rec["tip_ascan"]), "row": _num(rec["tip_row"])}
        if found else None,
        "ilm_row": _num(rec["ilm_row"]),
        "rpe_row": _num(rec["rpe_row"]),
        "relative_depth": _num(rec["rel_depth"], 4),
        "inpainted": {"ilm": bool(f & F_ILM_INPAINTED), "rpe": bool(f & F_RPE_INPAINTED)},
        "tip_above_ilm": bool(f & F_TIP_ABOVE_ILM),
        "tip_depth_um": _num(rec["tip_z_m"] * um, 2),
        "ilm_depth_um": _num(rec["ilm_z_m"] * um, 2),
        "rpe_depth_um": _num(rec["rpe_z_m"] * um, 2),
        "thickness_um": _num(rec["thickness_m"] * um, 2),
        "target_p": _num(rec["target_p"], 4),
        "target_depth_um": _num(rec["target_z_m"] * um, 2),
        "target_row": _num(rec["target_z_m"] / geom.spacing.axial_m),
        "distance_to_target_um": _num(rec["dist_m"] * um, 2),
        "ilm_median_depth_um": _num(rec["ilm_median_z_m"] * um, 2),
        "ilm_nearest_observed_um": _num(rec["ilm_conf_m"] * um, 2),
        "rpe_nearest_observed_um": _num(rec["rpe_conf_m"] * um, 2),
        "confidence": _num(rec["confidence"], 4),
        "confidences": {"tip": _num(rec["tip_conf"], 4), "ilm": _num(rec["ilm_conf"], 4), "rpe": _num(rec["rpe_conf"], 4)},
        "tip_extended": bool(f & F_TIP_EXTENDED),
        "n_needle_points": int(rec["n_needle_points"]),
        "n_inliers": int(rec["n_inliers"]),
        "flags": f,
        "spacing_um": [round(v, 4) for v in geom.spacing.as_um()],
        "shape": list(geom.shape),
    }
    if diag is not None:
        d["diagnostics"] = diag
    return d


def run(args) -> int:
    import numpy as np

    from retinject.config import load_config
    from retinject.vocab.errors import UserError
    from retinject.vocab.estimate import empty_estimate
    from retinject.rt.geometry.pipeline import Geometry
    from retinject.vocab.scan import ScanGeometry, validate_volume

    cfg = load_config(args.config, args.set)
    p = cfg.control.target_p if args.p is None else float(args.p)
    if not (math.isfinite(p) and 0.0 <= p <= 1.0):
        raise UserError(f"--p {args.p}: must be between 0 (ILM) and 1 (RPE)")
    spacing = _spacing(args.spacing_um)
    png = _png_path(args.png, args.file) if args.png is not None else None
    vol = _load(args.file, args.labels)
    if vol.ndim != 3:
        raise UserError(f"{args.file}: expected a 3-D volume (slice, row, A-scan), got shape {vol.shape}")
    if min(vol.shape) < 1 or vol.shape[1] < 16 or vol.shape[2] < 16:
        raise UserError(f"{args.file}: shape {vol.shape} is too small for a B5 volume (>= 16 rows and A-scans)")
    geom = ScanGeometry(vol.shape[0], vol.shape[1], vol.shape[2], spacing)
    what = "label volume" if args.labels else "intensity volume"
    vol = validate_volume(vol, geom, labels=args.labels, what=f"{args.file} ({what})")
    if args.labels:  # surfaces are bands a few rows thick; random labels fill most of the volume
        frac = np.count_nonzero(vol) / vol.size
        if frac > MAX_LABELLED_FRACTION:
            raise UserError(f"{args.file}: {100 * frac:.0f} % of the voxels are labelled; a segmentation labels "
                            f"surfaces (thin bands, a few % of the voxels, at most {100 * MAX_LABELLED_FRACTION:.0f} %): "
                            "this is not a label volume of needle / ILM / RPE surfaces")
    if not args.labels and vol.dtype == np.uint8 and 0 < int(vol.max()) <= 3:
        print(f"retinject analyze: warning: {args.file} looks like a label volume; did you mean --labels?", file=sys.stderr)
    geo = Geometry(geom, cfg)
    rec = empty_estimate()
    if args.labels:
        labels, rs, cs, intens = vol, 1.0, 1.0, None
    else:
        labels, rs, cs, intens = _segment(cfg, geom, vol)
    if not geo.run(labels, rec, intensities=intens, row_scale=rs, col_scale=cs, target_p=p):
        raise UserError(f"{args.file}: {geo.last_error}")
    out = result_dict(rec, geom, geo.diagnostics())
    out["file"] = str(args.file)
    out["input"] = "labels" if args.labels else "intensities"
    out["label_scale"] = [rs, cs]
    if png is not None:
        from retinject.rt.geometry.plot import plot_analysis

        try:
            plot_analysis(png, vol if not args.labels else None, labels, rec, geo, rs, cs)
        except OSError as e:
            raise UserError(f"--png {args.png}: cannot write {png}: {e.strerror or e}") from None
        out["png"] = str(png)
    if args.json:
        print(json.dumps(out))
    else:
        _print_human(out)
    if not out["needle_found"]:
        print(f"retinject analyze: no needle found in {args.file} "
              f"({out['n_needle_points']} needle points, {out['n_inliers']} on a line)", file=sys.stderr)
        return 1
    return 0


def _segment(cfg, geom, vol):
    from retinject.vocab.errors import UserError

    try:
        from retinject.rt.segmenter import ModelError, Segmenter
    except ImportError as e:
        raise UserError(f"the segmenter is not available in this build ({e}); analyze a label volume with --labels") from None
    c = cfg.with_overrides({"scan.n_slices": geom.n_slices, "scan.n_rows": geom.n_rows, "scan.n_ascans": geom.n_ascans,
                            "scan.axial_um": geom.spacing.axial_m * 1e6, "scan.lateral_um": geom.spacing.lateral_m * 1e6,
                            "scan.slice_um": geom.spacing.slice_m * 1e6})
    from retinject.vocab.resources import resolve

    model = resolve(c.segmenter.model)
    if not model.is_file():
        raise UserError(f"segmenter model {model} does not exist: export one (tools/export) or analyze a label "
                        "volume with --labels")
    try:
        seg = Segmenter(model, c.scan_geometry(), threads=c.segmenter.threads)
    except ModelError as e:
        raise UserError(f"{e} (or analyze a label volume with --labels)") from None
    labels = seg.segment(vol).copy()
    if not getattr(seg, "usable", True):
        raise UserError(f"the volume cannot be segmented: {getattr(seg, 'reason', 'unusable frame')}")
    return labels, float(seg.row_scale), float(seg.col_scale), vol


def _print_human(d: dict) -> None:
    if not d["needle_found"]:
        print(f"{d['file']}: no needle found; ILM median depth {d['ilm_median_depth_um']} um")
        return
    t = d["tip"]
    inp = [k for k, v in d["inpainted"].items() if v]
    print(f"{d['file']}: tip slice {t['slice']}, A-scan {t['ascan']}, row {t['row']}")
    print(f"  ILM row {d['ilm_row']}, RPE row {d['rpe_row']} at the tip A-scan"
          f"{' (inpainted: ' + ', '.join(inp) + ')' if inp else ''}; thickness {d['thickness_um']} um")
    print(f"  relative depth {d['relative_depth']} (target p={d['target_p']}: {d['distance_to_target_um']} um to go);"
          f" confidence {d['confidence']} (tip {d['confidences']['tip']}, ILM {d['confidences']['ilm']},"
          f" RPE {d['confidences']['rpe']}){'; tip end from other slices' if d['tip_extended'] else ''}")
