"""Supervisely loader: a tiny dataset in the public layout, written by the test itself (no torch needed)."""
import json

import numpy as np
import pytest
from PIL import Image

from retinject.tools.train.supervisely import (SuperviselyError, annotation_to_labels, load_supervisely, load_supervisely_set,
                                     rasterize_polyline)

H, W = 1024, 1000


def _obj(title, pts, gt="polyline"):
    return {"classTitle": title, "geometryType": gt, "points": {"exterior": pts, "interior": []}}


def write_dataset(root, n=2, folder="exp1"):
    d = root / folder
    (d / "img").mkdir(parents=True)
    (d / "ann").mkdir()
    (d / "masks_machine").mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        img = (rng.random((H, W)) * 60).astype(np.uint8)
        img[200 + 10 * i: 350 + 10 * i] += 80
        Image.fromarray(img).save(d / "img" / f"b{i}.jpg", quality=95)
        ann = {"size": {"height": H, "width": W}, "objects": [
            _obj("ilm", [[0, 200 + 10 * i], [999, 220 + 10 * i]]),
            _obj("rpe", [[0, 350 + 10 * i], [500, 360 + 10 * i], [999, 355 + 10 * i]]),
            _obj("tool", [[100, 0], [300, 242]], gt="line"),
        ]}
        (d / "ann" / f"b{i}.jpg.json").write_text(json.dumps(ann))
    # one image annotated only by a machine mask (values 0..3)
    img = np.full((H, W), 40, np.uint8)
    Image.fromarray(img).save(d / "img" / "m0.png")
    mask = np.zeros((H, W), np.uint8)
    mask[300:304] = 2
    mask[450:454] = 3
    Image.fromarray(mask).save(d / "masks_machine" / "m0.png")
    # and one without any annotation: skipped
    Image.fromarray(img).save(d / "img" / "unlabelled.png")
    return root


def test_rasterise_band_starts_at_the_line_with_documented_thickness():
    lab = np.zeros((50, 40), np.uint8)
    rasterize_polyline(lab, [[0, 10], [39, 10]], 2, thickness=4)
    assert (lab[10:14] == 2).all() and (lab[:10] == 0).all() and (lab[14:] == 0).all()
    rasterize_polyline(lab, [[0, 12], [39, 12]], 1, thickness=3)  # needle has priority over the ILM
    assert (lab[12:15] == 1).all() and (lab[10:12] == 2).all()
    rasterize_polyline(lab, [[0, 14], [39, 14]], 3, thickness=4)  # RPE does not overwrite either
    assert (lab[10:12] == 2).all() and (lab[12:15] == 1).all() and (lab[15:18] == 3).all() and (lab[18] == 0).all()


def test_loader_reads_annotations_and_masks(tmp_path):
    root = write_dataset(tmp_path)
    items = load_supervisely(root)
    names = [n for n, _, _ in items]
    assert names == ["exp1/b0.jpg", "exp1/b1.jpg", "exp1/m0.png"]
    _, img, lab = items[0]
    assert img.shape == (H, W) and lab.shape == (H, W) and lab.dtype == np.uint8
    # ILM first occurrence follows the polyline: row 200 at column 0, ~210 in the middle, 220 at the end
    col = lab[:, 999]
    assert np.flatnonzero(col == 2)[0] == 220 and (np.flatnonzero(col == 2) < 224).all()
    assert np.flatnonzero(lab[:, 0] == 2)[0] == 200
    assert np.flatnonzero(lab[:, 500] == 3)[0] == 360
    # the needle (diagonal line) appears at column 200 near row 121
    assert abs(np.flatnonzero(lab[:, 200] == 1)[0] - 121) <= 1
    _, _, mlab = items[2]
    assert (mlab[300:304] == 2).all() and (mlab[450:454] == 3).all()


def test_loader_reduces_to_network_view(tmp_path):
    root = write_dataset(tmp_path)
    x, y = load_supervisely_set(root, (4, 4), 4, (64, 64))
    assert x.shape == (3, 16, 64, 64) and x.dtype == np.float16
    assert y.shape == (3, 256, 256) and set(np.unique(y)) <= {0, 1, 2, 3}
    assert np.flatnonzero(y[0, :, 0] == 2)[0] == 200 // 4  # first occurrence kept at the coarse scale
    assert float(x.max()) <= 1.0 and float(x.min()) >= 0.0


def test_errors_name_the_problem(tmp_path):
    with pytest.raises(SuperviselyError, match="not a directory"):
        load_supervisely(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SuperviselyError, match="no dataset folder"):
        load_supervisely(tmp_path / "empty")
    root = write_dataset(tmp_path / "bad")
    (root / "exp1" / "ann" / "b0.jpg.json").write_text("{broken")
    with pytest.raises(SuperviselyError, match="b0.jpg.json: cannot read annotation"):
        load_supervisely(root)
    with pytest.raises(SuperviselyError, match="unknown classTitle"):
        annotation_to_labels({"size": {"height": 10, "width": 10}, "objects": [_obj("cornea", [[0, 0]])]}, (10, 10))
    with pytest.raises(SuperviselyError, match="geometryType 'bitmap'"):
        annotation_to_labels({"size": {"height": 10, "width": 10}, "objects": [_obj("ilm", [[0, 0]], "bitmap")]}, (10, 10))
    with pytest.raises(SuperviselyError, match="does not match the image"):
        annotation_to_labels({"size": {"height": 12, "width": 10}, "objects": []}, (10, 10))
    root = write_dataset(tmp_path / "size")
    Image.fromarray(np.zeros((512, 500), np.uint8)).save(root / "exp1" / "img" / "small.png")
    with pytest.raises(SuperviselyError, match="small.png: image is 512 x 500"):
        load_supervisely(root)
