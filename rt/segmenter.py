"""ONNX Runtime segmenter: one B5-scan -> coarse labels (background / needle / ILM / RPE), on one CPU core.

No torch here. The model file ``segmenter.onnx`` comes with ``segmenter.json`` (same stem) that states the
scan shape it was trained for, the pooling, the space-to-depth factor, the normalisation and the class map
(written by ``tools/export/export.py``). Per call, allocation-free after construction:

1. ``pool_s2d`` (Numba): area mean over ``pool`` = (rows, A-scans) full-resolution pixels, normalisation
   ``(x/255 - mean)/std`` (``x - mean`` for float input in [0, 1]), zero-intensity padding to the network's
   size, written straight into the network input in space-to-depth order; the same pass gathers the frame's
   mean intensity, saturated fraction and (float input) non-finite / out-of-range counts.
2. ONNX Runtime on preallocated, bound input/output buffers (``IOBinding``), ``intra_op_num_threads=threads``.
3. ``argmax_d2s`` (Numba): depth-to-space + argmax over the classes -> ``uint8`` labels of shape
   ``(n_slices, n_rows // pool_r, n_ascans // pool_c)``.

``row_scale`` / ``col_scale`` are the full-resolution rows / A-scans per label pixel: label pixel (r, c)
covers full-resolution rows ``[r*row_scale, (r+1)*row_scale)`` and A-scans ``[c*col_scale, (c+1)*col_scale)``.

Bad input: wrong type/shape/dtype, NaN/inf or floats outside [0, 1] raise ``ScanError`` (clear message).
A frame with no usable signal (all black, or mostly saturated) is not segmented: the labels are all
background and ``usable`` is False with ``status`` / ``reason`` saying why. A missing or corrupt model, its
metadata, or a model made for another scan size raise ``ModelError`` at construction.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numba as nb
import numpy as np

from retinject.vocab.errors import UserError
from retinject.vocab.scan import ScanError, ScanGeometry

METADATA_FORMAT = "retinject-segmenter/1"

STATUS_OK = 0
STATUS_BLACK = 1
STATUS_SATURATED = 2
STATUS_TEXT = {STATUS_OK: "ok", STATUS_BLACK: "all-black frame (no signal)", STATUS_SATURATED: "saturated frame"}


class ModelError(UserError):
    """The segmenter model or its metadata is missing, corrupt or does not fit the configured scan."""


# ----------------------------------------------------------------------------------------- kernels
@nb.njit(cache=True, nogil=True)
def _pool_row(vol, s, r0, pr, rowsum, isint):
    """rowsum[c] = sum of vol[s, r0:r0+pr, c]; returns (min, max) of the values read (float input only)."""
    A = rowsum.shape[0]
    lo = np.float32(0.0)
    hi = np.float32(0.0)
    if isint:
        a0 = vol[s, r0]
        for c in range(A):
            rowsum[c] = np.float32(a0[c])
        for rr in range(r0 + 1, r0 + pr):
            ar = vol[s, rr]
            for c in range(A):
                rowsum[c] += np.float32(ar[c])
    else:
        for c in range(A):
            rowsum[c] = 0.0
        for rr in range(r0, r0 + pr):
            ar = vol[s, rr]
            for c in range(A):
                v = np.float32(ar[c])
                rowsum[c] += v
                lo = min(lo, v)
                hi = max(hi, v)
    return lo, hi


@nb.njit(cache=True, nogil=True)
def pool_s2d(vol, isint, pr, pc, k, scale, bias, pad, x, rowsum, stats):
    """Area-mean pool + normalise + pad + space-to-depth into ``x`` (S, k*k, Gh, Gw) float32.

    ``vol`` (S, R, A) uint8 (``isint`` True) or float in [0, 1]; pooled value = mean(block) * scale + bias
    (uint8: scale = 1/(255*std), float: 1/std; bias = -mean/std); pooled pixels beyond the scan get ``pad``.
    Pooled pixel (h, w) goes to channel (h % k) * k + (w % k) at (h // k, w // k) (torch pixel_unshuffle).
    ``rowsum`` float32 scratch of length A. ``stats`` float64 (4,): [sum of pooled means (0..1 scale),
    pooled pixels >= 250/255, 1 if any value is NaN/inf, 1 if any value is outside [0, 1]].
    """
    S, R, A = vol.shape
    Hv = R // pr
    Wv = A // pc
    Gh = x.shape[2]
    Gw = x.shape[3]
    inv = 1.0 / (pr * pc)
    ga = np.float32(inv * scale)
    gb = np.float32(bias)
    gp = np.float32(pad)
    full = 255.0 if isint else 1.0
    sat = np.float32(250.0 / 255.0 * full * (pr * pc))
    total = 0.0
    nsat = 0
    lo = np.float32(0.0)
    hi = np.float32(0.0)
    for s in range(S):
        for gh in range(Gh):
            for i in range(k):
                h = gh * k + i
                if h >= Hv:
                    for j in range(k):
                        xr = x[s, i * k + j, gh]
                        for gw in range(Gw):
                            xr[gw] = gp
                    continue
                l, u = _pool_row(vol, s, h * pr, pr, rowsum, isint)
                lo = min(lo, l)
                hi = max(hi, u)
                # pooled row (Wv,) into the head of rowsum (in place: w * pc >= w)
                rs = np.float32(0.0)
                ns = 0
                if pc == 4:
                    for w in range(Wv):
                        acc = rowsum[4 * w] + rowsum[4 * w + 1] + rowsum[4 * w + 2] + rowsum[4 * w + 3]
                        rowsum[w] = acc
                        rs += acc
                        ns += acc >= sat
                else:
                    for w in range(Wv):
                        c0 = w * pc
                        acc = rowsum[c0]
                        for q in range(1, pc):
                            acc += rowsum[c0 + q]
                        rowsum[w] = acc
                        rs += acc
                        ns += acc >= sat
                total += rs
                nsat += ns
                for j in range(k):
                    xr = x[s, i * k + j, gh]
                    nw = (Wv - j + k - 1) // k
                    for gw in range(nw):
                        xr[gw] = rowsum[gw * k + j] * ga + gb
                    for gw in range(nw, Gw):
                        xr[gw] = gp
    stats[0] = total * inv / full
    stats[1] = nsat
    stats[2] = 0.0 if np.isfinite(total) else 1.0
    stats[3] = 1.0 if (lo < 0.0 or hi > 1.0) else 0.0
    return 0


@nb.njit(cache=True, nogil=True)
def argmax_d2s(y, k, n_classes, out):
    """Depth-to-space + argmax: ``y`` (S, n_classes*k*k, Gh, Gw) logits -> ``out`` (S, Hv, Wv) uint8 labels.

    Inverse of torch ``pixel_shuffle`` followed by argmax over classes, cropped to ``out``; ties go to the
    lower class (NaN logits never win)."""
    S, Hv, Wv = out.shape
    kk = k * k
    Gh = y.shape[2]
    for s in range(S):
        for gh in range(Gh):
            for i in range(k):
                h = gh * k + i
                if h >= Hv:
                    continue
                orow = out[s, h]
                for j in range(k):
                    ch = i * k + j
                    nw = (Wv - j + k - 1) // k
                    if n_classes == 4:
                        p0 = y[s, ch, gh]
                        p1 = y[s, kk + ch, gh]
                        p2 = y[s, 2 * kk + ch, gh]
                        p3 = y[s, 3 * kk + ch, gh]
                        for gw in range(nw):
                            b = p0[gw]
                            lab = np.uint8(0)
                            v = p1[gw]
                            if v > b:
                                b = v
                                lab = np.uint8(1)
                            v = p2[gw]
                            if v > b:
                                b = v
                                lab = np.uint8(2)
                            if p3[gw] > b:
                                lab = np.uint8(3)
                            orow[gw * k + j] = lab
                    else:
                        for gw in range(nw):
                            b = y[s, ch, gh, gw]
                            lab = 0
                            for c in range(1, n_classes):
                                v = y[s, c * kk + ch, gh, gw]
                                if v > b:
                                    b = v
                                    lab = c
                            orow[gw * k + j] = lab


def label_first_occurrence(labels: np.ndarray, cls: int) -> np.ndarray:
    """Row index of the first pixel of class ``cls`` along each A-scan: (S, W) int, -1 where absent."""
    hit = labels == cls
    first = hit.argmax(axis=1)
    return np.where(hit.any(axis=1), first, -1)


# ----------------------------------------------------------------------------------------- metadata
def metadata_path_for(model_path: str | Path) -> Path:
    return Path(model_path).with_suffix(".json")


def load_metadata(model_path: str | Path) -> dict:
    """Read and check the metadata beside ``model_path``; ModelError with the reason if unusable."""
    mp = metadata_path_for(model_path)
    try:
        meta = json.loads(mp.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelError(f"segmenter metadata {mp} does not exist (export writes it beside the .onnx)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelError(f"segmenter metadata {mp} cannot be read: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != METADATA_FORMAT:
        raise ModelError(f"segmenter metadata {mp}: format is not {METADATA_FORMAT!r}")
    try:
        pre = meta["preprocess"]
        int(pre["pool"][0]), int(pre["pool"][1]), int(pre["k"]), float(pre["mean"]), float(pre["std"])
        [int(v) for v in meta["scan_shape"]]
        [int(v) for v in meta["input"]["shape"]], [int(v) for v in meta["output"]["shape"]]
        meta["input"]["name"], meta["output"]["name"], meta["classes"]
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ModelError(f"segmenter metadata {mp}: missing or malformed field ({e!r})") from None
    if float(pre["std"]) <= 0:
        raise ModelError(f"segmenter metadata {mp}: preprocess.std must be > 0")
    return meta


# ----------------------------------------------------------------------------------------- wrapper
class Segmenter:
    """ONNX Runtime segmenter for one scan geometry; see the module docstring.

    ``segment(vol)`` returns the internal label buffer (overwritten by the next call) unless ``out`` is given.
    After each call: ``usable`` (bool), ``status`` (STATUS_*), ``reason`` (text), ``mean_intensity`` (0..1),
    ``saturated_fraction`` (0..1).
    """

    def __init__(self, model_path, geom: ScanGeometry | None = None, threads: int = 1, *,
                 min_mean_intensity: float = 0.01, max_saturated_fraction: float = 0.5, verify_hash: bool = True):
        import onnxruntime as ort

        geom = ScanGeometry() if geom is None else geom
        self.geom = geom
        model_path = Path(model_path)
        if not model_path.is_file():
            raise ModelError(f"segmenter model {model_path} does not exist")
        meta = load_metadata(model_path)
        self.meta = meta
        scan_shape = tuple(int(v) for v in meta["scan_shape"])
        if scan_shape != geom.shape:
            raise ModelError(f"segmenter model {model_path} was made for scans of shape {scan_shape}, "
                             f"the configured scan is {geom.shape}; retrain/export it for this size")
        if verify_hash and meta.get("sha256"):
            digest = hashlib.sha256(model_path.read_bytes()).hexdigest()
            if digest != meta["sha256"]:
                raise ModelError(f"segmenter model {model_path} does not match its metadata (sha256 differs): "
                                 "corrupt or replaced file")
        pre = meta["preprocess"]
        self.pool_r, self.pool_c = int(pre["pool"][0]), int(pre["pool"][1])
        self.k = int(pre["k"])
        self.n_classes = len(meta["classes"])
        mean, std = float(pre["mean"]), float(pre["std"])
        self._scale_u8 = 1.0 / (255.0 * std)
        self._scale_f = 1.0 / std
        self._bias = -mean / std
        self._pad = self._bias  # zero intensity
        self.row_scale = self.pool_r
        self.col_scale = self.pool_c
        hv, wv = geom.n_rows // self.pool_r, geom.n_ascans // self.pool_c
        in_shape = tuple(int(v) for v in meta["input"]["shape"])
        out_shape = tuple(int(v) for v in meta["output"]["shape"])
        kk = self.k * self.k
        if (in_shape[0] != geom.n_slices or in_shape[1] != kk or in_shape[2] * self.k < hv or in_shape[3] * self.k < wv
                or out_shape != (in_shape[0], self.n_classes * kk, in_shape[2], in_shape[3])):
            raise ModelError(f"segmenter metadata {metadata_path_for(model_path)}: input {in_shape} / output "
                             f"{out_shape} do not fit scan {geom.shape} with pool {self.pool_r}x{self.pool_c}, k={self.k}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(model_path), so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for unreadable graphs
            raise ModelError(f"segmenter model {model_path} cannot be loaded by ONNX Runtime: {e}") from None
        si, so_ = self.session.get_inputs()[0], self.session.get_outputs()[0]
        if si.name != meta["input"]["name"] or tuple(si.shape) != in_shape or so_.name != meta["output"]["name"]:
            raise ModelError(f"segmenter model {model_path}: graph input {si.name}{si.shape} / output {so_.name} "
                             f"do not match its metadata ({meta['input']['name']}{list(in_shape)})")
        self.threads = int(threads)
        self._x = np.zeros(in_shape, np.float32)
        self._y = np.zeros(out_shape, np.float32)
        self._labels = np.zeros((geom.n_slices, hv, wv), np.uint8)
        self._rowsum = np.zeros(geom.n_ascans, np.float32)
        self._stats = np.zeros(4, np.float64)
        self._io = self.session.io_binding()
        self._xv = ort.OrtValue.ortvalue_from_numpy(self._x)
        self._yv = ort.OrtValue.ortvalue_from_numpy(self._y)
        self._io.bind_ortvalue_input(si.name, self._xv)
        self._io.bind_ortvalue_output(so_.name, self._yv)
        self.min_mean_intensity = float(min_mean_intensity)
        self.max_saturated_fraction = float(max_saturated_fraction)
        self._n_pooled = geom.n_slices * hv * wv
        self.usable = False
        self.status = STATUS_BLACK
        self.reason = "not run yet"
        self.mean_intensity = 0.0
        self.saturated_fraction = 0.0

    @property
    def label_shape(self) -> tuple[int, int, int]:
        return self._labels.shape

    @classmethod
    def from_config(cls, cfg, root: str | Path | None = None) -> "Segmenter":
        """Build from the ``[segmenter]`` section; relative model paths are taken from ``root`` (default: the
        resource root, ``retinject.vocab.resources``: the repository in a checkout, the package in a wheel)."""
        from retinject.vocab.resources import resolve

        sec = cfg.segmenter
        p = Path(sec.model)
        if not p.is_absolute():
            p = Path(root) / p if root else resolve(p)
        return cls(p, cfg.scan_geometry(), sec.threads, min_mean_intensity=sec.min_mean_intensity,
                   max_saturated_fraction=sec.max_saturated_fraction)

    def preprocess(self, vol: np.ndarray) -> np.ndarray:
        """Validate ``vol`` and fill the network input; returns the (bound) input buffer. Raises ScanError."""
        if not isinstance(vol, np.ndarray):
            raise ScanError(f"segmenter: expected a numpy array, got {type(vol).__name__}")
        if vol.shape != self.geom.shape:
            raise ScanError(f"segmenter: volume shape {vol.shape} does not match the configured scan {self.geom.shape}")
        if vol.dtype == np.uint8:
            scale = self._scale_u8
        elif vol.dtype == np.float32:
            scale = self._scale_f
        else:
            raise ScanError(f"segmenter: dtype {vol.dtype} is not supported (uint8, or float32 in [0, 1])")
        pool_s2d(vol, vol.dtype == np.uint8, self.pool_r, self.pool_c, self.k, scale, self._bias, self._pad, self._x, self._rowsum, self._stats)
        if self._stats[2] > 0:
            raise ScanError("segmenter: volume contains NaN or inf")
        if self._stats[3] > 0:
            raise ScanError("segmenter: float intensities must lie in [0, 1]")
        return self._x

    def segment(self, vol: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Labels (S, n_rows // row_scale, n_ascans // col_scale) uint8 of one B5-scan; see class doc."""
        self.preprocess(vol)
        labels = self._labels if out is None else out
        if out is not None and (out.shape != self._labels.shape or out.dtype != np.uint8):
            raise ScanError(f"segmenter: out must be uint8 {self._labels.shape}, got {out.dtype} {out.shape}")
        self.mean_intensity = self._stats[0] / self._n_pooled
        self.saturated_fraction = self._stats[1] / self._n_pooled
        if self.mean_intensity < self.min_mean_intensity:
            return self._unusable(labels, STATUS_BLACK)
        if self.saturated_fraction > self.max_saturated_fraction:
            return self._unusable(labels, STATUS_SATURATED)
        self.session.run_with_iobinding(self._io)
        argmax_d2s(self._y, self.k, self.n_classes, labels)
        self.usable = True
        self.status = STATUS_OK
        self.reason = STATUS_TEXT[STATUS_OK]
        return labels

    def _unusable(self, labels: np.ndarray, status: int) -> np.ndarray:
        labels[...] = 0
        self.usable = False
        self.status = status
        self.reason = (f"{STATUS_TEXT[status]}: mean intensity {self.mean_intensity:.3f}, "
                       f"saturated fraction {self.saturated_fraction:.2f}")
        return labels

    def logits(self) -> np.ndarray:
        """The network output of the last usable call (S, n_classes*k*k, Gh, Gw), space-to-depth order."""
        return self._y

    def warmup(self, n: int = 3) -> None:
        """Compile the kernels and run the network ``n`` times on a synthetic layered frame."""
        g = self.geom
        vol = np.zeros(g.shape, np.uint8)
        vol[:, g.n_rows // 6: g.n_rows // 3, :] = 120
        for _ in range(max(1, n)):
            self.segment(vol)
        self.usable, self.status, self.reason = False, STATUS_BLACK, "not run yet"
