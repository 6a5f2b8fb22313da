"""Loader for the public dataset's Supervisely layout (demirarikan/subretinal-injection-oct-dataset).

Layout (one or more dataset folders under the root, or the root itself being one)::

    ROOT/<folder>/ann/<image name>.json     Supervisely annotation: {"size": {"height", "width"},
                                            "objects": [{"classTitle": "tool"|"ilm"|"rpe",
                                                         "geometryType": "line"|"polyline",
                                                         "points": {"exterior": [[x, y], ...]}}]}
    ROOT/<folder>/img/<image name>          the B-scan (grey JPEG/PNG, 1024 rows x 1000 A-scans)
    ROOT/<folder>/masks_machine/<stem>.png  optional machine masks (pixel value = class index)

Rasterisation (documented thickness): each polyline is sampled every 0.25 px along its segments; at each
sample (x, y) the pixels of column ``round(x)``, rows ``round(y) .. round(y) + thickness - 1`` get the class
(``thickness`` = 4 rows by default, the same band the simulator's labels use: the band starts at the surface,
so the first occurrence of a class along an A-scan is the annotated surface). Classes: tool -> 1 (needle top
surface), ilm -> 2, rpe -> 3; later classes do not overwrite the needle (priority needle > ILM > RPE, as in
``tools/train/data.coarse_labels``). An image with no ``ann`` file but a ``masks_machine`` PNG uses the mask;
its values are mapped through ``obj_class_to_machine_color.json`` at the root when present (class title ->
colour, first channel = value), else taken as 0..3 directly.

Errors (missing folders, unreadable JSON/images, unknown class or geometry, an image of another size than
the scan) raise ``SuperviselyError`` naming the file.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from retinject.vocab.scan import LABEL_ILM, LABEL_NEEDLE, LABEL_RPE

CLASS_OF_TITLE = {"tool": LABEL_NEEDLE, "needle": LABEL_NEEDLE, "ilm": LABEL_ILM, "rpe": LABEL_RPE}
DEFAULT_THICKNESS = 4
_PRIORITY = {0: 0, LABEL_RPE: 1, LABEL_ILM: 2, LABEL_NEEDLE: 3}
_IMG_EXT = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")


class SuperviselyError(ValueError):
    """The Supervisely dataset cannot be read; the message names the file and the reason."""


def rasterize_polyline(lab: np.ndarray, points, cls: int, thickness: int = DEFAULT_THICKNESS) -> None:
    """Draw one polyline (list of [x, y] in pixel units) into ``lab`` (H, W) uint8, band of ``thickness`` rows
    starting at the line, not overwriting a class of higher priority."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    H, W = lab.shape
    if len(pts) == 0:
        return
    if len(pts) == 1:
        samples = pts
    else:
        segs = []
        for (x0, y0), (x1, y1) in zip(pts[:-1], pts[1:]):
            n = max(2, int(np.ceil(max(abs(x1 - x0), abs(y1 - y0)) * 4)) + 1)
            t = np.linspace(0.0, 1.0, n)
            segs.append(np.stack([x0 + (x1 - x0) * t, y0 + (y1 - y0) * t], axis=1))
        samples = np.concatenate(segs)
    xs = np.floor(samples[:, 0] + 0.5).astype(np.int64)
    ys = np.floor(samples[:, 1] + 0.5).astype(np.int64)
    pr = _PRIORITY[cls]
    for d in range(int(thickness)):
        r = ys + d
        ok = (xs >= 0) & (xs < W) & (r >= 0) & (r < H)
        rr, cc = r[ok], xs[ok]
        cur = lab[rr, cc]
        keep = np.array([_PRIORITY[int(v)] < pr for v in range(4)])[cur]
        lab[rr[keep], cc[keep]] = cls


def annotation_to_labels(ann: dict, shape, thickness: int = DEFAULT_THICKNESS, where: str = "annotation") -> np.ndarray:
    """Supervisely annotation dict -> (H, W) uint8 labels."""
    H, W = shape
    size = ann.get("size") if isinstance(ann, dict) else None
    if not isinstance(size, dict) or int(size.get("height", -1)) != H or int(size.get("width", -1)) != W:
        raise SuperviselyError(f"{where}: size {size} does not match the image ({H} x {W})")
    lab = np.zeros((H, W), np.uint8)
    objs = ann.get("objects", [])
    order = sorted(objs, key=lambda o: _PRIORITY.get(CLASS_OF_TITLE.get(str(o.get("classTitle", "")).lower(), 0), 0))
    for o in order:
        title = str(o.get("classTitle", "")).lower()
        if title not in CLASS_OF_TITLE:
            raise SuperviselyError(f"{where}: unknown classTitle {o.get('classTitle')!r} (expected tool, ilm or rpe)")
        gt = o.get("geometryType")
        if gt not in ("line", "polyline"):
            raise SuperviselyError(f"{where}: object of class {title!r} has geometryType {gt!r}; only line/polyline are supported")
        try:
            pts = o["points"]["exterior"]
            rasterize_polyline(lab, pts, CLASS_OF_TITLE[title], thickness)
        except (KeyError, TypeError, ValueError) as e:
            raise SuperviselyError(f"{where}: malformed points of a {title!r} object ({e!r})") from None
    return lab


def _read_image(path: Path) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("L"), dtype=np.uint8).copy()
    except (OSError, ValueError) as e:
        raise SuperviselyError(f"{path}: cannot read image ({e})") from None


def _machine_map(root: Path) -> dict[int, int] | None:
    f = root / "obj_class_to_machine_color.json"
    if not f.is_file():
        return None
    try:
        m = json.loads(f.read_text(encoding="utf-8"))
        return {int(col[0]): CLASS_OF_TITLE[str(t).lower()] for t, col in m.items() if str(t).lower() in CLASS_OF_TITLE}
    except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
        raise SuperviselyError(f"{f}: cannot read the machine colour map ({e!r})") from None


def dataset_folders(root: str | Path) -> list[Path]:
    root = Path(root)
    if not root.is_dir():
        raise SuperviselyError(f"Supervisely dataset {root} is not a directory")
    if (root / "img").is_dir():
        return [root]
    folders = sorted(p for p in root.iterdir() if p.is_dir() and (p / "img").is_dir())
    if not folders:
        raise SuperviselyError(f"{root}: no dataset folder with an img/ directory (expected ROOT/<folder>/img, ann)")
    return folders


def load_supervisely(root: str | Path, shape=(1024, 1000), thickness: int = DEFAULT_THICKNESS):
    """All annotated B-scans under ``root``: list of (name, image (H, W) uint8, labels (H, W) uint8)."""
    root = Path(root)
    out = []
    mmap = _machine_map(root)
    for folder in dataset_folders(root):
        imgs = sorted(p for p in (folder / "img").iterdir() if p.suffix.lower() in _IMG_EXT)
        for ip in imgs:
            img = _read_image(ip)
            if img.shape != tuple(shape):
                raise SuperviselyError(f"{ip}: image is {img.shape[0]} x {img.shape[1]}, the scan is {shape[0]} x {shape[1]} "
                                       "(rows x A-scans)")
            ap = folder / "ann" / (ip.name + ".json")
            mp = folder / "masks_machine" / (ip.stem + ".png")
            if ap.is_file():
                try:
                    ann = json.loads(ap.read_text(encoding="utf-8"))
                except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
                    raise SuperviselyError(f"{ap}: cannot read annotation ({e})") from None
                lab = annotation_to_labels(ann, img.shape, thickness, where=str(ap))
            elif mp.is_file():
                raw = _read_image(mp)
                if raw.shape != img.shape:
                    raise SuperviselyError(f"{mp}: mask shape {raw.shape} differs from the image {img.shape}")
                if mmap is None:
                    if raw.max() > 3:
                        raise SuperviselyError(f"{mp}: mask values up to {raw.max()} without obj_class_to_machine_color.json")
                    lab = raw
                else:
                    lab = np.zeros_like(raw)
                    for v, c in mmap.items():
                        lab[raw == v] = c
            else:
                continue  # not annotated
            out.append((f"{folder.name}/{ip.name}", img, lab))
    if not out:
        raise SuperviselyError(f"{root}: no annotated images (ann/*.json or masks_machine/*.png)")
    return out


def load_supervisely_set(root, pool=(4, 4), k: int = 4, grid=(64, 64), shape=(1024, 1000),
                         thickness: int = DEFAULT_THICKNESS):
    """The dataset reduced to the network view (as ``retinject.tools.train.data.make_sim_set``): x (n, k*k, Gh, Gw)
    float16 pooled intensities in [0, 1], y (n, Gh*k, Gw*k) uint8 coarse labels."""
    from retinject.tools.train.data import reduce_frame

    items = load_supervisely(root, shape, thickness)
    gh, gw = grid
    x = np.zeros((len(items), k * k, gh, gw), np.float16)
    y = np.zeros((len(items), gh * k, gw * k), np.uint8)
    xs = np.zeros((1, k * k, gh, gw), np.float32)
    for i, (_, img, lab) in enumerate(items):
        reduce_frame(img[None], lab[None], pool, k, grid, xs, y[i:i + 1])
        x[i] = xs[0]
    return x, y
