"""Where relative resource paths point (the shipped segmenter ``models/onnx/segmenter.onnx``): one rule for a
source checkout and an installed wheel alike.

A source checkout keeps ``models/`` at the repository root; the wheel ships it inside the one import package
(``retinject.models``, see pyproject's package-dir mapping), where it is found through importlib.resources.
"""
from __future__ import annotations

import importlib.resources
from pathlib import Path


def resource_root() -> Path:
    """The directory relative resource paths are taken from: the parent of the ``retinject.models`` package when
    it is importable (an installed wheel: the ``retinject`` package directory; a checkout with the mapping: the
    repository), else the repository root of this source tree."""
    try:
        models = importlib.resources.files("retinject.models")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2]
    return Path(str(models)).parent


def resolve(path: str | Path) -> Path:
    """``path`` itself when absolute, else ``resource_root() / path``."""
    p = Path(path)
    return p if p.is_absolute() else resource_root() / p
