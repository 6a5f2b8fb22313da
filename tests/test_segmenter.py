"""The ONNX Runtime segmenter wrapper (no torch): kernels, the shipped model, bad input, bad models."""
import json
import shutil
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from retinject.vocab.scan import ScanError, ScanGeometry
from retinject.rt.segmenter import (STATUS_BLACK, STATUS_OK, STATUS_SATURATED, ModelError, Segmenter, argmax_d2s,
                          label_first_occurrence, pool_s2d)

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "onnx" / "segmenter.onnx"
GEOM = ScanGeometry()


@pytest.fixture(scope="module")
def seg():
    s = Segmenter(MODEL, GEOM, threads=1)
    s.warmup(1)
    return s


@pytest.fixture(scope="module")
def frame():
    from retinject.tools.train.data import SimFrames

    src = SimFrames(GEOM, seed=31)
    img, lab, truth = src.next("inside")
    return img.copy(), lab.copy(), truth


def _ref_pool_s2d(vol, pr, pc, k, scale, bias, pad, grid):
    S, R, A = vol.shape
    pooled = vol.astype(np.float64).reshape(S, R // pr, pr, A // pc, pc).mean(axis=(2, 4)) * scale + bias
    gh, gw = grid
    full = np.full((S, gh * k, gw * k), pad)
    full[:, : R // pr, : A // pc] = pooled
    # pixel_unshuffle: (S, H, W) -> (S, k*k, H/k, W/k), channel i*k + j holds pixel (k*h + i, k*w + j)
    return full.reshape(S, gh, k, gw, k).transpose(0, 2, 4, 1, 3).reshape(S, k * k, gh, gw)


def test_pool_s2d_matches_numpy_reference():
    rng = np.random.default_rng(0)
    vol = rng.integers(0, 256, (5, 64, 40), dtype=np.uint8)
    k, grid = 4, (4, 4)  # pooled 16 x 10 padded to 16 x 16
    x = np.zeros((5, k * k) + grid, np.float32)
    stats = np.zeros(4)
    pool_s2d(vol, True, 4, 4, k, 1 / 51.0, -0.5, -0.5, x, np.zeros(40, np.float32), stats)
    ref = _ref_pool_s2d(vol, 4, 4, k, 1 / 51.0, -0.5, -0.5, grid)
    np.testing.assert_allclose(x, ref, atol=1e-5)
    assert stats[0] == pytest.approx(vol.reshape(5, 16, 4, 10, 4).mean(axis=(2, 4)).sum() / 255.0, rel=1e-6)
    xf = np.zeros_like(x)
    pool_s2d((vol / 255.0).astype(np.float32), False, 4, 4, k, 1 / 0.2, -0.5, -0.5, xf, np.zeros(40, np.float32), stats)
    np.testing.assert_allclose(xf, ref, atol=1e-4)
    assert stats[2] == 0 and stats[3] == 0


def test_argmax_d2s_matches_numpy_reference():
    rng = np.random.default_rng(1)
    k, n = 4, 4
    y = rng.normal(size=(2, n * k * k, 3, 5)).astype(np.float32)
    out = np.zeros((2, 11, 17), np.uint8)  # cropped from 12 x 20
    argmax_d2s(y, k, n, out)
    # pixel_shuffle: (S, n*k*k, h, w) -> (S, n, h*k, w*k)
    ps = y.reshape(2, n, k, k, 3, 5).transpose(0, 1, 4, 2, 5, 3).reshape(2, n, 12, 20)
    np.testing.assert_array_equal(out, ps.argmax(1)[:, :11, :17])


def test_shipped_model_segments_a_simulated_frame(seg, frame):
    from retinject.tools.train.data import coarse_labels

    img, lab, truth = frame
    labels = seg.segment(img)
    assert labels.dtype == np.uint8 and labels.shape == (5, 256, 250)
    assert seg.row_scale == 4 and seg.col_scale == 4 and seg.usable and seg.status == STATUS_OK
    assert labels.max() <= 3
    ref = np.zeros((5, 256, 256), np.uint8)
    coarse_labels(lab, 4, 4, ref)
    ref = ref[:, :256, :250]
    for cls in (2, 3):  # ILM and RPE found where they are, within two label rows on most A-scans
        fp, fr = label_first_occurrence(labels, cls), label_first_occurrence(ref, cls)
        both = (fp >= 0) & (fr >= 0)
        assert both.mean() > 0.5
        assert np.mean(np.abs(fp[both] - fr[both]) <= 2) > 0.9, cls
    assert (labels == 1).sum() > 0  # the needle is there


def test_float_input_gives_the_same_labels(seg, frame):
    img = frame[0]
    a = seg.segment(img).copy()
    b = seg.segment(img.astype(np.float32) / 255.0)
    assert (a == b).mean() > 0.999


def test_segment_reuses_its_buffers(seg, frame):
    img = frame[0]
    first = seg.segment(img)
    tracemalloc.start()
    for _ in range(5):
        again = seg.segment(img)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert again is first
    assert peak < 64 * 1024, peak
    out = np.zeros(seg.label_shape, np.uint8)
    assert seg.segment(img, out=out) is out


@pytest.mark.parametrize("vol, needle", [
    ([[1, 2]], "numpy array"),
    (np.zeros((5, 1024, 999), np.uint8), "does not match the configured scan"),
    (np.zeros((1024, 1000), np.uint8), "does not match"),
    (np.zeros((5, 1024, 1000), np.int16), "dtype int16"),
    (np.zeros((5, 1024, 1000), np.float64), "dtype float64"),
])
def test_bad_volumes_raise_scan_error(seg, vol, needle):
    with pytest.raises(ScanError, match=needle):
        seg.segment(vol)


@pytest.mark.parametrize("value, needle", [(np.nan, "NaN or inf"), (np.inf, "NaN or inf"), (1.5, r"\[0, 1\]"), (-0.1, r"\[0, 1\]")])
def test_non_finite_or_out_of_range_floats_raise(seg, value, needle):
    vol = np.full((5, 1024, 1000), 0.3, np.float32)
    vol[2, 500, 321] = value
    with pytest.raises(ScanError, match=needle):
        seg.segment(vol)


def test_black_and_saturated_frames_are_flagged_not_segmented(seg, frame):
    lab = seg.segment(np.zeros(GEOM.shape, np.uint8))
    assert not seg.usable and seg.status == STATUS_BLACK and "black" in seg.reason
    assert lab.max() == 0
    lab = seg.segment(np.full(GEOM.shape, 255, np.uint8))
    assert not seg.usable and seg.status == STATUS_SATURATED and "saturated" in seg.reason
    assert lab.max() == 0
    seg.segment(frame[0])  # and it recovers on the next good frame
    assert seg.usable and seg.status == STATUS_OK


def _copy_model(tmp_path):
    m = tmp_path / "segmenter.onnx"
    shutil.copy(MODEL, m)
    shutil.copy(MODEL.with_suffix(".json"), m.with_suffix(".json"))
    return m


def test_missing_model_or_metadata(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        Segmenter(tmp_path / "nope.onnx", GEOM)
    m = _copy_model(tmp_path)
    m.with_suffix(".json").unlink()
    with pytest.raises(ModelError, match="metadata .* does not exist"):
        Segmenter(m, GEOM)


def test_corrupt_model_and_metadata(tmp_path):
    m = _copy_model(tmp_path)
    m.write_bytes(b"\x08\x07garbage" * 100)
    with pytest.raises(ModelError, match="sha256 differs"):
        Segmenter(m, GEOM)
    with pytest.raises(ModelError, match="cannot be loaded by ONNX Runtime"):
        Segmenter(m, GEOM, verify_hash=False)
    m = _copy_model(tmp_path)
    m.with_suffix(".json").write_text("{not json")
    with pytest.raises(ModelError, match="cannot be read"):
        Segmenter(m, GEOM)
    meta = json.loads(MODEL.with_suffix(".json").read_text())
    del meta["preprocess"]
    m.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="malformed"):
        Segmenter(m, GEOM)


def test_model_for_another_scan_size_is_refused(tmp_path):
    with pytest.raises(ModelError, match="was made for scans of shape"):
        Segmenter(MODEL, ScanGeometry(5, 512, 500))
    m = _copy_model(tmp_path)
    meta = json.loads(m.with_suffix(".json").read_text())
    meta["input"]["shape"] = [5, 16, 32, 32]
    m.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="do not fit|do not match"):
        Segmenter(m, GEOM)


def test_from_config():
    from retinject.config import load_config

    s = Segmenter.from_config(load_config(overrides=["segmenter.max_saturated_fraction=0.2"]))
    assert s.max_saturated_fraction == 0.2 and s.threads == 1
    with pytest.raises(ModelError):
        Segmenter.from_config(load_config(overrides=["segmenter.model='models/onnx/missing.onnx'"]))
