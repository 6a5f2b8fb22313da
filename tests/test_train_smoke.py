"""A short training run (a few steps on tiny data) and the ``retinject train`` command (needs torch)."""
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")


def _args(tmp_path, **kw):
    from retinject.tools.train.train import build_parser

    a = build_parser().parse_args(["--out", str(tmp_path / "run")])
    a.steps, a.train_frames, a.val_frames, a.batch, a.eval_every, a.crop_cols = 4, 1, 1, 2, 2, 8
    a.no_progress = True
    for k, v in kw.items():
        setattr(a, k, v)
    return a


def test_training_smoke_run_writes_checkpoints_and_metrics(tmp_path):
    from retinject.tools.train.train import train

    res = train(_args(tmp_path))
    out = tmp_path / "run"
    for f in ("best.pt", "last.pt", "metrics.json", "train.log"):
        assert (out / f).is_file(), f
    hist = json.loads((out / "metrics.json").read_text())
    assert [h["step"] for h in hist] == [2, 4]
    assert np.isfinite(hist[-1]["loss"])
    assert set(hist[-1]["dice"]) == {"background", "needle", "ilm", "rpe"}
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ck["steps"] == 4 and ck["scan_shape"] == [5, 1024, 1000] and ck["pool"] == [4, 4]
    assert ck["norm"]["std"] > 0 and ck["seed"] == 0
    assert res["wall_s"] < 60


def test_training_with_a_supervisely_set(tmp_path):
    from test_train_supervisely import write_dataset
    from retinject.tools.train.train import train

    root = write_dataset(tmp_path / "sup", n=1)
    train(_args(tmp_path, supervisely=str(root), supervisely_weight=1.0, steps=2, needle_weight=4.0))
    log = (tmp_path / "run" / "train.log").read_text()
    assert "supervisely: 2 B-scans" in log


def test_cli_train_rejects_bad_arguments_and_bad_data(tmp_path, capsys):
    from retinject.cli import main

    assert main(["train", "--out", str(tmp_path / "x"), "--steps", "0"]) == 2
    assert "--steps" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "x"), "--steps", "1", "--train-frames", "1", "--val-frames", "1",
                 "--supervisely", str(tmp_path / "nothing"), "--no-progress"]) == 2
    assert "not a directory" in capsys.readouterr().err
