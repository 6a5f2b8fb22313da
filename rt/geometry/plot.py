"""Figure of one analysed B5 volume: the five B-scans with surfaces, filled spans, tip and target layer.

Used by ``retinject analyze --png``; matplotlib (Agg backend), imported only here.
"""
from __future__ import annotations

import numpy as np


def plot_analysis(path, image, labels, rec, geo, row_scale: float = 1.0, col_scale: float = 1.0) -> None:
    """Write a PNG. ``image``: full-res intensities or None (the labels are shown instead)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from retinject.vocab.estimate import F_LAYERS_FOUND, F_NEEDLE_FOUND

    ns, nr, na = geo.geom.shape
    nc = labels.shape[2]
    xs = (np.arange(nc) + 0.5) * col_scale - 0.5
    flags = int(rec["flags"])
    p = float(rec["target_p"])
    fig, axes = plt.subplots(1, ns, figsize=(4.0 * ns, 4.4), squeeze=False)
    for s in range(ns):
        ax = axes[0, s]
        if image is not None:
            ax.imshow(image[s], cmap="gray", aspect="auto", vmin=0, vmax=255 if image.dtype == np.uint8 else 1.0,
                      extent=(-0.5, na - 0.5, nr - 0.5, -0.5), interpolation="nearest")
        else:
            ax.imshow(labels[s], cmap="magma", aspect="auto", vmin=0, vmax=3,
                      extent=(-0.5, nc * col_scale - 0.5, labels.shape[1] * row_scale - 0.5, -0.5), interpolation="nearest")
        needle = geo.rows[0, s, :nc]
        ax.plot(xs, needle, ".", color="#ffd400", ms=1.5, label="needle (first row)")
        for k, (name, col) in enumerate((("ILM", "#00d0ff"), ("RPE", "#ff4fd8"))):
            obs = geo.rows[1 + k, s, :nc]
            fil = geo.filled[k, s, :nc]
            ax.plot(xs, obs, "-", color=col, lw=1.0, label=f"{name} observed")
            gap = ~np.isfinite(obs) & np.isfinite(fil)
            if gap.any():
                ax.plot(xs, np.where(gap, fil, np.nan), "--", color=col, lw=1.4, label=f"{name} filled")
        if flags & F_LAYERS_FOUND:
            tgt = geo.filled[0, s, :nc] + p * (geo.filled[1, s, :nc] - geo.filled[0, s, :nc])
            ax.plot(xs, tgt, ":", color="#7CFC00", lw=1.2, label=f"target layer p={p:.2f}")
        if flags & F_NEEDLE_FOUND and int(rec["tip_slice"]) == s:
            ax.plot([float(rec["tip_ascan"])], [float(rec["tip_row"])], "x", color="red", ms=10, mew=2, label="tip")
            ax.set_title(f"slice {s} (tip, rel. depth {float(rec['rel_depth']):.2f})", fontsize=9)
        else:
            ax.set_title(f"slice {s}", fontsize=9)
        ax.set_xlim(-0.5, na - 0.5)
        ax.set_ylim(nr - 0.5, -0.5)
        ax.set_xlabel("A-scan")
        if s == 0:
            ax.set_ylabel("row")
    h, lab = axes[0, 0].get_legend_handles_labels()
    for s in range(1, ns):
        h2, l2 = axes[0, s].get_legend_handles_labels()
        for a, b in zip(h2, l2):
            if b not in lab:
                h.append(a)
                lab.append(b)
    fig.legend(h, lab, loc="lower center", ncol=min(len(lab), 8), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=90)
    plt.close(fig)
