"""``retinject analyze``: JSON result, PNG, clear errors (never a traceback), and label volumes rasterised from
Supervisely polyline annotations like the public dataset's."""
import json

import numpy as np
import pytest

from retinject.cli import main
from retinject.rt.geometry.synth import synth_case

REQUIRED = ("needle_found", "tip", "ilm_row", "rpe_row", "relative_depth", "inpainted")


def _analyze(capsys, *args):
    rc = main(["analyze", *map(str, args)])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return rc, cap.out, cap.err


@pytest.fixture(scope="module")
def case():
    return synth_case(seed=5, depth_rows=45)


def test_json_on_labels(tmp_path, capsys, case):
    f = tmp_path / "lab.npy"
    np.save(f, case.labels)
    png = tmp_path / "out.png"
    rc, out, err = _analyze(capsys, f, "--labels", "--json", "--png", png, "--p", "0.4")
    assert rc == 0, err
    d = json.loads(out.strip().splitlines()[-1])
    for k in REQUIRED:
        assert k in d
    assert d["needle_found"] and d["tip"]["slice"] == case.tip_slice
    assert abs(d["tip"]["ascan"] - case.tip_ascan) < 1.5 and abs(d["tip"]["row"] - case.tip_row) < 1.5
    i = int(round(case.tip_ascan))
    assert abs(d["ilm_row"] - case.ilm[case.tip_slice, i]) < 1.5
    assert 0 < d["relative_depth"] < 1 and d["target_p"] == 0.4 and d["inpainted"]["rpe"] is True
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_spacing_changes_depths(tmp_path, capsys, case):
    f = tmp_path / "lab.npz"
    np.savez(f, labels=case.labels, image=case.image)
    rc, out, _ = _analyze(capsys, f, "--labels", "--json", "--spacing-um", "6.6,4,25")
    d = json.loads(out.strip().splitlines()[-1])
    assert rc == 0 and d["spacing_um"][0] == pytest.approx(6.6)
    assert d["tip_depth_um"] == pytest.approx(d["tip"]["row"] * 6.6, rel=1e-3)


def test_human_output(tmp_path, capsys, case):
    f = tmp_path / "lab.npy"
    np.save(f, case.labels)
    rc, out, _ = _analyze(capsys, f, "--labels")
    assert rc == 0 and "relative depth" in out


@pytest.mark.parametrize(
    "content, args, needle",
    [
        (None, ["--labels"], "no such file"),
        (b"not a numpy file", ["--labels"], "not a NumPy"),
        (np.zeros((1024, 1000), np.uint8), ["--labels"], "3-D volume"),
        (np.zeros((5, 64, 64), np.int32), ["--labels"], "uint8"),
        (np.full((5, 64, 64), 9, np.uint8), ["--labels"], "not a class"),
        (np.zeros((5, 64, 64), np.float32) + 2.0, [], "[0, 1]"),
        (np.zeros((5, 8, 8), np.uint8), ["--labels"], "too small"),
        (np.zeros((5, 64, 64), np.uint8), ["--labels", "--spacing-um", "1,2"], "three numbers"),
        (np.zeros((5, 64, 64), np.uint8), ["--labels", "--p", "1.5"], "between 0"),
        (np.zeros((5, 64, 64), np.uint8), ["--labels", "--spacing-um", "0,4,25"], "spacing"),
    ],
)
def test_bad_input_clear_message(tmp_path, capsys, content, args, needle):
    f = tmp_path / "in.npy"
    if isinstance(content, bytes):
        f.write_bytes(content)
    elif content is not None:
        np.save(f, content)
    rc, _, err = _analyze(capsys, f, *args)
    assert rc == 2 and needle in err and err.count("\n") == 1


def test_no_needle_nonzero_exit_with_json(tmp_path, capsys):
    f = tmp_path / "lab.npy"
    np.save(f, synth_case(seed=6, needle=False).labels)
    rc, out, err = _analyze(capsys, f, "--labels", "--json")
    d = json.loads(out.strip().splitlines()[-1])
    assert rc == 1 and "no needle" in err and d["needle_found"] is False and d["tip"] is None
    assert d["ilm_median_depth_um"] > 0


def test_intensities_need_the_segmenter(tmp_path, capsys, case, monkeypatch):
    """Without a shipped model the message says what to do (with a model, the segmenter runs first)."""
    f = tmp_path / "img.npy"
    np.save(f, case.image)
    rc, out, err = _analyze(capsys, f, "--json", "--set", "segmenter.model=/nonexistent/seg.onnx")
    assert rc == 2 and "segmenter model" in err and "--labels" in err


def _write_supervisely(root, ns=5):
    """A tiny dataset in the public dataset's Supervisely layout: polylines 'tool', 'ilm' (with the hook that
    bends down to the needle), 'rpe'; the needle absent from the outer slices 0 and 4."""
    from PIL import Image

    d = root / "ds0"
    (d / "img").mkdir(parents=True)
    (d / "ann").mkdir()
    tips = {}
    for s in range(ns):
        name = f"scan_{s:02d}.png"
        Image.fromarray(np.zeros((1024, 1000), np.uint8)).save(d / "img" / name)
        ilm = [[0, 180], [300, 170], [440, 176], [470, 205], [478, 228], [482, 214], [600, 168], [999, 175]]
        rpe = [[0, 330], [500, 318], [999, 326]]
        objs = [{"classTitle": "ilm", "geometryType": "line", "points": {"exterior": ilm, "interior": []}},
                {"classTitle": "rpe", "geometryType": "line", "points": {"exterior": rpe, "interior": []}}]
        if 1 <= s <= 3:
            drop = 0 if s == 2 else 4  # off-centre slices see the top surface lower, ending earlier
            end = 540 - (0 if s == 2 else 3)
            tool = [[300, 20 + drop], [420, 165 + drop], [end, 20 + drop + (end - 300) * 145 / 120]]
            objs.append({"classTitle": "tool", "geometryType": "line", "points": {"exterior": tool, "interior": []}})
            tips[s] = tool[-1]
        ann = {"size": {"height": 1024, "width": 1000}, "tags": [], "objects": objs}
        (d / "ann" / (name + ".json")).write_text(json.dumps(ann))
    return tips


def test_supervisely_rasterised_labels(tmp_path, capsys):
    sup = pytest.importorskip("retinject.tools.train.supervisely")
    tips = _write_supervisely(tmp_path / "sup")
    items = sup.load_supervisely(tmp_path / "sup")
    vol = np.stack([lab for _, _, lab in sorted(items)])
    assert vol.shape == (5, 1024, 1000)
    f = tmp_path / "sup.npy"
    np.save(f, vol)
    rc, out, err = _analyze(capsys, f, "--labels", "--json")
    assert rc == 0, err
    d = json.loads(out.strip().splitlines()[-1])
    assert d["tip"]["slice"] == 2  # the highest (centre) slice of the three that see the needle
    x, y = tips[2]
    assert abs(d["tip"]["ascan"] - x) < 2 and abs(d["tip"]["row"] - y) < 2
    assert d["ilm_row"] < d["tip"]["row"] < d["rpe_row"]
