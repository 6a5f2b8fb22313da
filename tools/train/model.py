"""The segmenter network: a very small UNet on a space-to-depth view of the pooled B-scan.

Data flow (all but the core is done by Numba kernels in ``retinject.rt.segmenter`` at inference):

    B-scan (1024, 1000) uint8
      -> area mean over pool = (4, 4) full-resolution pixels, normalised  -> pooled (256, 250), padded (256, 256)
      -> space-to-depth by k = 4                                          -> core input (16, 64, 64)
      -> ``SegCore`` (this module, exported to ONNX)                        -> logits (4 * 16, 64, 64)
      -> depth-to-space by k + argmax over the 4 classes                  -> labels (256, 250) uint8

So the convolutions run on a 64 x 64 grid (16 x 16 full-resolution pixels per cell) with 16+ channels, the
size ONNX Runtime's blocked (NCHWc, AVX-512) kernels handle best on one core, while the labels keep the pooled
resolution (4 rows = 13 um, 4 A-scans = 16 um per label pixel). Measured on this 2-core Zen 4 box, one ORT
thread, random weights, batch 5 (see ``benchmarks/bench_segmenter.py --candidates``): the same
channels at k = 1 (a plain UNet on the 256 x 256 pooled image) cost 50 ms; k = 2, (8, 16, 32, 32): 12 ms;
k = 4, (16, 16, 32, 32): 7 ms.

Channel order of the space-to-depth / depth-to-space views is torch's ``pixel_unshuffle`` / ``pixel_shuffle``:
pooled pixel (k*h + i, k*w + j) of class c  <->  core channel ``c*k*k + i*k + j`` at (h, w).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

N_CLASSES = 4
DEFAULT_ARCH = {"name": "s2d-unet", "k": 4, "channels": [16, 16, 32, 32], "dec0": False, "n_classes": N_CLASSES}


def _cbr(cin: int, cout: int, stride: int = 1, k: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class SegCore(nn.Module):
    """(N, k*k, H/k, W/k) space-to-depth pooled image -> (N, n_classes*k*k, H/k, W/k) logits.

    Encoder c0 (grid) -> c1 (1/2) -> c2 (1/4) -> c3 (1/8, two convs); decoder: 1x1 projection, nearest x2
    upsampling, additive skip, 3x3 conv (the 3x3 at the full grid only with ``dec0``); 1x1 head.
    H/k and W/k must be multiples of 8.
    """

    def __init__(self, k: int = 4, channels=(16, 16, 32, 32), dec0: bool = False, n_classes: int = N_CLASSES):
        super().__init__()
        c0, c1, c2, c3 = (int(c) for c in channels)
        self.k = int(k)
        self.stem = _cbr(self.k * self.k, c0)
        self.down1 = _cbr(c0, c1, stride=2)
        self.down2 = _cbr(c1, c2, stride=2)
        self.down3 = nn.Sequential(_cbr(c2, c3, stride=2), _cbr(c3, c3))
        self.up2, self.dec2 = _cbr(c3, c2, k=1), _cbr(c2, c2)
        self.up1, self.dec1 = _cbr(c2, c1, k=1), _cbr(c1, c1)
        self.up0 = _cbr(c1, c0, k=1)
        self.dec0 = _cbr(c0, c0) if dec0 else nn.Identity()
        self.head = nn.Conv2d(c0, n_classes * self.k * self.k, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x0 = self.stem(x)
        x1 = self.down1(x0)
        x2 = self.down2(x1)
        x3 = self.down3(x2)
        y = self.dec2(F.interpolate(self.up2(x3), scale_factor=2.0, mode="nearest") + x2)
        y = self.dec1(F.interpolate(self.up1(y), scale_factor=2.0, mode="nearest") + x1)
        y = self.dec0(F.interpolate(self.up0(y), scale_factor=2.0, mode="nearest") + x0)
        return self.head(y)


class SegNet(nn.Module):
    """Training view: pooled image (N, 1, H, W) -> logits (N, n_classes, H, W) at the pooled resolution."""

    def __init__(self, arch: dict | None = None):
        super().__init__()
        a = dict(DEFAULT_ARCH if arch is None else arch)
        self.arch = a
        self.core = SegCore(a["k"], a["channels"], a.get("dec0", False), a.get("n_classes", N_CLASSES))

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        k = self.core.k
        return F.pixel_shuffle(self.core(F.pixel_unshuffle(pooled, k)), k)


def macs_per_slice(core: SegCore, grid_h: int, grid_w: int) -> int:
    """Multiply-accumulates of the convolutions for one slice on a (grid_h, grid_w) core grid."""
    total = 0

    def hook(mod, inp, out):
        nonlocal total
        total += out[0].numel() * (mod.in_channels // mod.groups) * mod.kernel_size[0] * mod.kernel_size[1]

    hooks = [m.register_forward_hook(hook) for m in core.modules() if isinstance(m, nn.Conv2d)]
    was = core.training
    core.eval()
    with torch.no_grad():
        core(torch.zeros(1, core.k * core.k, grid_h, grid_w))
    core.train(was)
    for h in hooks:
        h.remove()
    return total
