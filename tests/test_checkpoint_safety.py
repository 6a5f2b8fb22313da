"""Checkpoints are data, never code (issue 20, item 4), and every malformed one is one clear line.

The attack: a crafted ``.pt`` (a pickle whose ``__reduce__`` runs a command) ran that command in
``tools/export/export.py`` and in ``retinject train --init`` before either said it was not a checkpoint. Both
now read through ``retinject.tools.train.checkpoint.read_checkpoint`` (``torch.load(weights_only=True)``): refused,
the command never runs. Hypothesis fuzzes the reader with damaged files and wrong layouts."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from retinject.tools.train.checkpoint import FORMAT, CheckpointError, build_core, read_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "onnx" / "segmenter.pt"


class _Evil:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):  # what an attacker's pickle does on load
        return (os.system, (f"touch {self.marker}",))


def _evil_checkpoint(tmp_path, where="arch"):
    marker = tmp_path / "PWNED"
    ck = {"format": FORMAT, "arch": {"k": 4, "channels": [16, 16, 32, 32], "dec0": False, "n_classes": 4},
          "state_dict": {}}
    ck[where] = _Evil(marker)
    path = tmp_path / "evil.pt"
    torch.save(ck, path)
    return path, marker


def test_the_crafted_pickle_really_would_run_code(tmp_path):
    """The test's own premise: loaded the old way, the file runs its command."""
    path, marker = _evil_checkpoint(tmp_path)
    torch.load(path, map_location="cpu", weights_only=False)
    assert marker.exists()


def test_export_refuses_a_checkpoint_that_runs_code(tmp_path):
    path, marker = _evil_checkpoint(tmp_path)
    p = subprocess.run([sys.executable, "-m", "retinject.tools.export.export", str(path), "--out", str(tmp_path / "x.onnx")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2, p
    assert "refused" in p.stderr and "run code" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not marker.exists(), "the checkpoint's code ran"
    assert not (tmp_path / "x.onnx").exists()


def test_train_init_refuses_a_checkpoint_that_runs_code_before_any_work(tmp_path):
    path, marker = _evil_checkpoint(tmp_path, where="state_dict")
    p = subprocess.run([sys.executable, "-m", "retinject.cli", "train", "--out", str(tmp_path / "t"), "--init", str(path),
                        "--steps", "1", "--train-frames", "1", "--val-frames", "1", "--no-progress"],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2, p
    assert "refused" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not marker.exists(), "the checkpoint's code ran"
    assert "data:" not in p.stdout  # refused before the training data was generated


def test_the_shipped_checkpoint_loads_as_plain_weights():
    if not SHIPPED.exists():
        pytest.skip("shipped checkpoint missing")
    ck = read_checkpoint(SHIPPED)
    core = build_core(ck)
    assert sum(p.numel() for p in core.parameters()) > 1000


def _valid(tmp_path):
    from retinject.tools.train.model import DEFAULT_ARCH, SegNet

    core = SegNet(DEFAULT_ARCH).core
    return {"format": FORMAT, "arch": dict(DEFAULT_ARCH), "state_dict": core.state_dict(), "norm": {"mean": 0.2, "std": 0.2},
            "scan_shape": [5, 1024, 1000], "spacing_um": [3.3, 4.0, 25.0]}


@pytest.mark.parametrize("mutate,match", [
    (lambda ck: ck.pop("arch"), "'arch' is missing"),  # issue 20 item 9: was a KeyError traceback
    (lambda ck: ck["arch"].pop("k"), "arch.k"),
    (lambda ck: ck["arch"].update(channels=[16, 16]), "arch.channels"),
    (lambda ck: ck["arch"].update(channels=[8, 8, 8, 8]), "do not fit"),
    (lambda ck: ck.update(format="other"), "not a retinject segmenter checkpoint"),
    (lambda ck: ck.update(state_dict=[1, 2]), "state_dict"),
    (lambda ck: ck.update(scan_shape=[5, -1, 1000]), "scan_shape"),
    (lambda ck: ck.update(norm={"mean": float("nan"), "std": 1.0}), "norm"),
])
def test_malformed_checkpoints_are_one_line_each(tmp_path, mutate, match):
    from retinject.tools.export.export import main

    ck = _valid(tmp_path)
    mutate(ck)
    path = tmp_path / "c.pt"
    torch.save(ck, path)
    with pytest.raises(CheckpointError, match=match):
        build_core(read_checkpoint(path))
    assert main([str(path), "--out", str(tmp_path / "o.onnx")]) == 2


def test_directories_and_missing_files_are_named_as_such(tmp_path):
    with pytest.raises(CheckpointError, match="is not a file"):
        read_checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="does not exist"):
        read_checkpoint(tmp_path / "nope.pt")


_BASE = None


def _base_bytes(tmp_path_factory=None):
    global _BASE
    if _BASE is None:
        import io

        buf = io.BytesIO()
        from retinject.tools.train.model import DEFAULT_ARCH, SegNet

        torch.save({"format": FORMAT, "arch": dict(DEFAULT_ARCH), "state_dict": SegNet(DEFAULT_ARCH).core.state_dict()}, buf)
        _BASE = buf.getvalue()
    return _BASE


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzz_damaged_checkpoint_files_are_refused_cleanly(tmp_path, data):
    raw = bytearray(_base_bytes())
    kind = data.draw(st.sampled_from(["flip", "truncate", "random"]))
    if kind == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] = data.draw(st.integers(0, 255))
    elif kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        raw = bytearray(data.draw(st.binary(max_size=4096)))
    path = tmp_path / "f.pt"
    path.write_bytes(bytes(raw))
    try:
        build_core(read_checkpoint(path))
    except CheckpointError as e:
        assert "\n" not in str(e), str(e)  # one line for the operator
    # anything else (KeyError, RuntimeError, UnpicklingError ...) escapes and fails the test


_plain = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True) | st.text(max_size=8),
                      lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4), max_leaves=12)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(arch=st.dictionaries(st.sampled_from(["k", "channels", "dec0", "n_classes", "x"]), _plain, max_size=5),
       extra=st.dictionaries(st.sampled_from(["norm", "scan_shape", "spacing_um", "state_dict"]), _plain, max_size=3))
def test_fuzz_checkpoint_layouts_are_refused_cleanly(tmp_path, arch, extra):
    ck = {"format": FORMAT, "arch": arch, "state_dict": {"w": torch.zeros(1)}, **extra}
    path = tmp_path / "l.pt"
    torch.save(ck, path)
    with pytest.raises(CheckpointError) as e:
        build_core(read_checkpoint(path))
    assert "\n" not in str(e.value), str(e.value)
