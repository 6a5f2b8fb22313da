"""Relative resource paths (the shipped segmenter) resolve the same way from any working directory."""
from __future__ import annotations

import os
from pathlib import Path

from retinject.config import load_config, missing_files
from retinject.vocab.resources import resolve, resource_root


def test_the_default_model_resolves_from_another_directory(tmp_path):
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        p = resolve(load_config().segmenter.model)
        assert p.is_absolute() and p.is_file() and p.with_suffix(".json").is_file(), p
        assert p.parent.parent.parent == resource_root()  # models/onnx/segmenter.onnx under the root
        assert missing_files(load_config()) == []
    finally:
        os.chdir(cwd)


def test_absolute_and_missing_paths():
    assert resolve("/nowhere/model.onnx") == Path("/nowhere/model.onnx")
    cfg = load_config().with_overrides({"segmenter.model": "models/onnx/no_such_model.onnx"})
    (msg,) = missing_files(cfg)
    assert "no_such_model.onnx" in msg and "does not exist" in msg
