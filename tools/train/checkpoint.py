"""The segmenter checkpoint: what the trainer writes and the exporter / ``train --init`` read, as plain data.

A checkpoint is a ``torch.save`` of one dict of plain values (str, int, float, bool, None, lists, dicts) and
tensors (``state_dict``); ``FORMAT`` names the layout. It is read with ``torch.load(weights_only=True)``: the
restricted unpickler that builds only tensors and containers, so that a crafted ``.pt`` (a pickle whose
``__reduce__`` calls ``os.system``) is refused before any of its code runs. Every other defect (not a file,
not a checkpoint, missing or wrong keys, weights that do not fit the architecture) is a ``CheckpointError``
with one clear line.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

FORMAT = "retinject-segmenter-ckpt/1"
#: arch keys and their types (``SegCore(k, channels, dec0, n_classes)``)
_ARCH = {"k": int, "channels": list, "dec0": bool, "n_classes": int}


class CheckpointError(ValueError):
    """The file is not a usable retinject segmenter checkpoint; the message says why."""


def plain(obj):
    """``obj`` as plain JSON-able values (numpy scalars, tuples -> float/int/list); NaN/inf kept as floats."""
    return json.loads(json.dumps(obj, default=lambda o: o.item() if hasattr(o, "item") else str(o)))


def read_checkpoint(path) -> dict:
    """Load and check a checkpoint file (see the module docstring); raises ``CheckpointError``."""
    import pickle

    import torch

    p = Path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint {p} does not exist")
    if not p.is_file():
        raise CheckpointError(f"checkpoint {p} is not a file")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        glob = next((ln for ln in lines if "global" in ln.lower() and "weights_only" not in ln), None)
        if glob is not None:  # the pickle names a function or class to call: code, not data
            raise CheckpointError(f"checkpoint {p} refused: it holds objects other than tensors and plain containers "
                                  f"(loading it would run code from the file): {glob[:200]}") from None
        why = next((ln for ln in lines if not ln.startswith(("Weights only load failed", "Check the documentation",
                                                                "Please file an issue"))), "")
        raise CheckpointError(f"checkpoint {p} cannot be read (damaged, or not a torch checkpoint): "
                              f"{' '.join(why.split())[:200]}") from None
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for a damaged file
        why = " ".join(str(e).split())[:200]
        raise CheckpointError(f"checkpoint {p} cannot be read: {type(e).__name__}: {why}") from None
    check_checkpoint(ck, str(p))
    return ck


def check_checkpoint(ck, where: str = "checkpoint") -> None:
    """The layout ``FORMAT`` promises: raises ``CheckpointError`` naming the first bad key."""
    import torch

    if not isinstance(ck, dict) or ck.get("format") != FORMAT:
        raise CheckpointError(f"{where} is not a retinject segmenter checkpoint (no format {FORMAT!r})")
    a = ck.get("arch")
    if not isinstance(a, dict):
        raise CheckpointError(f"{where}: 'arch' is missing or not a table")
    for key, typ in _ARCH.items():
        if key == "dec0" and key not in a:
            continue
        v = a.get(key)
        if not isinstance(v, typ) or (typ is int and isinstance(v, bool)):
            raise CheckpointError(f"{where}: arch.{key} must be {typ.__name__}, got {type(v).__name__} {' '.join(str(v).split())[:40]}")
    if not 1 <= a["k"] <= 16 or not 2 <= a["n_classes"] <= 16:
        raise CheckpointError(f"{where}: arch k={a['k']} / n_classes={a['n_classes']} out of range")
    ch = a["channels"]
    if len(ch) != 4 or not all(isinstance(c, int) and not isinstance(c, bool) and 1 <= c <= 1024 for c in ch):
        raise CheckpointError(f"{where}: arch.channels must be 4 integers 1..1024, got {str(ch)[:60]}")
    sd = ck.get("state_dict")
    if not isinstance(sd, dict) or not sd or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in sd.items()):
        raise CheckpointError(f"{where}: 'state_dict' must map parameter names to tensors")
    for key in ("scan_shape", "spacing_um"):
        v = ck.get(key)
        if v is not None and not (isinstance(v, list) and len(v) == 3 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0 for x in v)):
            raise CheckpointError(f"{where}: {key} must be 3 positive numbers, got {str(v)[:60]}")
    norm = ck.get("norm")
    if norm is not None and not (isinstance(norm, dict) and all(
            isinstance(norm.get(k), (int, float)) and math.isfinite(norm[k]) for k in ("mean", "std")) and norm["std"] > 0):
        raise CheckpointError(f"{where}: norm must be {{'mean': finite, 'std': > 0}}, got {str(norm)[:60]}")


def build_core(ck: dict, where: str = "checkpoint"):
    """``SegCore`` of the checkpoint's architecture with its weights, in eval mode (``CheckpointError`` when the
    weights do not fit)."""
    from retinject.tools.train.model import SegCore

    a = ck["arch"]
    core = SegCore(a["k"], a["channels"], a.get("dec0", False), a["n_classes"])
    load_weights(core, ck, where)
    return core.eval()


def load_weights(core, ck: dict, where: str = "checkpoint") -> None:
    try:
        core.load_state_dict(ck["state_dict"])
    except (RuntimeError, KeyError, TypeError) as e:
        raise CheckpointError(f"{where}: the weights do not fit the architecture {ck['arch']}: "
                              f"{str(e).strip().splitlines()[0][:200]}") from None
