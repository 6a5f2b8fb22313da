"""Export tool: checkpoint -> ONNX with parity against torch, metadata, errors (needs torch + onnx)."""
import json
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_CKPT = ROOT / "models" / "onnx" / "segmenter.pt"


def random_checkpoint(path):
    """A checkpoint in the trainer's format with random weights and non-trivial BatchNorm statistics."""
    from retinject.tools.train.model import DEFAULT_ARCH, SegNet

    torch.manual_seed(3)
    core = SegNet(DEFAULT_ARCH).core
    for m in core.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    torch.save({"format": "retinject-segmenter-ckpt/1", "arch": DEFAULT_ARCH, "state_dict": core.state_dict(),
                "norm": {"mean": 0.18, "std": 0.2}, "pool": [4, 4], "k": 4, "grid": [64, 64],
                "scan_shape": [5, 1024, 1000], "spacing_um": [3.3, 4.0, 25.0], "seed": 0, "val_seed": 90001,
                "train_frames": 0, "val_frames": 0, "supervisely": None, "steps": 0, "wall_s": 0.0,
                "git_revision": "test", "val_metrics": None}, path)
    return path


def test_export_random_checkpoint_parity_and_metadata(tmp_path, capsys):
    from retinject.tools.export.export import main

    ck = random_checkpoint(tmp_path / "c.pt")
    out = tmp_path / "m" / "seg.onnx"
    rc = main([str(ck), "--out", str(out), "--val-frames", "2", "--json"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "label agreement" in text and "max |logit diff|" in text
    res = json.loads(text.strip().splitlines()[-1])
    assert res["parity"]["label_agreement"] >= 0.999
    assert res["parity"]["max_abs_logit_diff"] < 1e-3
    meta = json.loads(out.with_suffix(".json").read_text())
    for key in ("scan_shape", "preprocess", "classes", "spacing_um", "training", "validation", "sha256", "input", "output"):
        assert key in meta, key
    assert meta["opset"] >= 17 and meta["classes"]["2"] == "ilm"
    assert meta["training"]["seed"] == 0 and meta["training"]["git_revision"] == "test"
    import onnx

    m = onnx.load(str(out))
    assert not [n for n in m.graph.node if n.op_type == "BatchNormalization"]  # folded
    assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) >= 17
    from retinject.rt.segmenter import Segmenter

    assert Segmenter(out).label_shape == (5, 256, 250)


@pytest.mark.skipif(not SHIPPED_CKPT.is_file(), reason="no shipped checkpoint")
def test_shipped_checkpoint_reexports_to_the_shipped_model(tmp_path, capsys):
    """Re-export the shipped checkpoint: parity >= 99.9 % on validation frames, same labels as the shipped ONNX."""
    from retinject.rt.segmenter import Segmenter
    from retinject.tools.export.export import main, sim_frames
    from retinject.tools.train.train import VAL_SEED

    out = tmp_path / "seg.onnx"
    assert main([str(SHIPPED_CKPT), "--out", str(out), "--val-frames", "3"]) == 0
    text = capsys.readouterr().out
    assert "label agreement 100" in text or "label agreement 99.9" in text, text
    a = Segmenter(out)
    b = Segmenter(ROOT / "models" / "onnx" / "segmenter.onnx")
    for img, _, _ in sim_frames(a.geom, 2, VAL_SEED):
        assert (a.segment(img) == b.segment(img)).mean() >= 0.999


def test_export_errors(tmp_path, capsys):
    from retinject.tools.export.export import main

    assert main([str(tmp_path / "none.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    assert main([str(tmp_path / "bad.pt")]) == 2
    assert "cannot be read" in capsys.readouterr().err
    assert main([str(random_checkpoint(tmp_path / "c.pt")), "--opset", "13"]) == 2
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "quantis" in capsys.readouterr().out
