"""HTML + PNG report of a targeting campaign (and the accuracy table when given): per-method final-error
distributions, depth-vs-time traces of a few trials per method (ILM, RPE, target layer, tip), the tables with
the paper's numbers beside ours. matplotlib with the Agg backend (no display needed)."""
from __future__ import annotations

import html
import io
from pathlib import Path

import numpy as np

from retinject.experiments.targeting import PAPER_TABLE2, table

_COL = {"virtual_layer": "#1f77b4", "fixed_point": "#d62728"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def error_distributions(results: list[dict], path: Path, ablation: str = "baseline") -> Path | None:
    """Strip + box plot of the final error per cell (method x p x v_max), paper mean +/- std beside."""
    rs = [r for r in results if r.get("ablation", "baseline") == ablation and r.get("final_error_um") is not None]
    if not rs:
        return None
    plt = _plt()
    cells = sorted({(r["method"], r["p"], r["v_max_mm_s"]) for r in rs}, key=lambda c: (c[0] != "virtual_layer", c[1], c[2]))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(cells) + 2.5), 4.2))
    data = [[r["final_error_um"] for r in rs if (r["method"], r["p"], r["v_max_mm_s"]) == c] for c in cells]
    ax.boxplot(data, positions=range(len(cells)), widths=0.5, showfliers=False)
    rng = np.random.default_rng(0)
    for i, (c, d) in enumerate(zip(cells, data)):
        fails = [not r["success"] for r in rs if (r["method"], r["p"], r["v_max_mm_s"]) == c]
        x = i + rng.uniform(-0.15, 0.15, len(d))
        ax.scatter(x, d, s=14, c=["k" if f else _COL[c[0]] for f in fails], zorder=3)
    k = len(cells)
    for j, (m, pv) in enumerate(PAPER_TABLE2.items()):
        e, s = pv["final_error_um"]
        ax.errorbar([k + j], [e], yerr=[s], fmt="s", color=_COL[m], capsize=4)
    ax.set_xticks(range(k + 2))
    ax.set_xticklabels([f"{'VL' if c[0] == 'virtual_layer' else 'FP'}\np={c[1]}\nv={c[2]}" for c in cells]
                       + ["paper\nVL", "paper\nFP"], fontsize=8)
    ax.axhline(30, color="grey", ls=":", lw=1)
    ax.text(k + 1.4, 31, "30 um band", fontsize=7, color="grey", ha="right")
    ax.set_ylabel("final axial error |tip - L_target| (um)")
    ax.set_title(f"Final error per cell ({ablation}); black = not a success")
    ax.set_yscale("symlog", linthresh=10)
    ax.set_ylim(bottom=0)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def traces(results: list[dict], path: Path, per_method: int = 2) -> Path | None:
    """Depth vs time of a few trials per method: ILM, RPE, target layer, tip (true) and the estimated tip."""
    by = {}
    for r in results:
        if r.get("trace") and r.get("ablation", "baseline") == "baseline":
            by.setdefault(r["method"], []).append(r)
    if not by:
        return None
    plt = _plt()
    methods = [m for m in ("virtual_layer", "fixed_point") if m in by]
    n = max(min(per_method, len(by[m])) for m in methods)
    fig, axes = plt.subplots(len(methods), n, figsize=(5.2 * n, 3.6 * len(methods)), squeeze=False)
    for i, m in enumerate(methods):
        for j in range(n):
            ax = axes[i][j]
            if j >= len(by[m]):
                ax.axis("off")
                continue
            r = by[m][j]
            cols = r["trace_cols"]
            a = np.asarray(r["trace"], np.float64)
            c = {k: a[:, cols.index(k)] for k in cols}
            t = c["t_s"]
            ax.plot(t, c["ilm_z_m"] * 1e6, color="#2ca02c", label="ILM")
            ax.plot(t, c["rpe_z_m"] * 1e6, color="#9467bd", label="RPE")
            ax.plot(t, c["target_z_m"] * 1e6, color="orange", ls="--", label="target layer")
            ax.plot(t, c["tip_z_m"] * 1e6, color="k", label="tip (true)")
            ax.plot(t, c["est_tip_z_m"] * 1e6, color="k", ls=":", lw=0.8, label="tip (estimate)")
            ax.invert_yaxis()
            ax.set_xlabel("t (s)")
            ax.set_ylabel("depth (um, +down)")
            fe = r.get("final_error_um")
            ax.set_title(f"{m} p={r['p']} v={r['v_max_mm_s']} seed {r['seed']}: "
                         f"{'%.1f um' % fe if fe is not None else r['final_state']}"
                         f"{'' if r['success'] else ' (fail)'}", fontsize=9)
            if i == 0 and j == 0:
                ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_html(out_dir: Path, results: list[dict], rows: list[dict], meta: dict, accuracy_text: str | None = None) -> Path:
    """report.html + PNGs in ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = []
    for abl in sorted({r.get("ablation", "baseline") for r in results}):
        p = error_distributions(results, out_dir / f"final_error_{abl}.png", abl)
        if p:
            figs.append((f"Final error distribution ({abl})", p.name))
    p = traces(results, out_dir / "traces.png")
    if p:
        figs.append(("Depth vs time (baseline)", p.name))
    buf = io.StringIO()
    table(rows, out=buf)
    parts = ["<!doctype html><meta charset='utf-8'><title>retinject experiments</title>",
             "<style>body{font-family:sans-serif;max-width:1300px;margin:auto} pre{font-size:12px;background:#f6f6f6;"
             "padding:8px;overflow-x:auto}</style>",
             "<h1>retinject: the paper's protocols in simulation</h1>",
             f"<p>{html.escape(meta.get('command', ''))}</p>",
             "<h2>Table II analog: targeting</h2><pre>" + html.escape(buf.getvalue()) + "</pre>",
             "<p>Success: the injection ran to the end, the tip stayed inside the retina and within "
             f"{meta.get('band_um', 30)} um of L_target for the whole injection, and never reached the RPE. "
             "Final error: |tip - L_target| (true, axial) at the end of the injection; % of the local thickness. "
             "Insertion time: start to arrival on the layer. The paper's numbers are ex-vivo porcine eyes "
             "(5 per cell); ours are simulated eyes.</p>"]
    if accuracy_text:
        parts.append("<h2>Table I analog: estimation accuracy</h2><pre>" + html.escape(accuracy_text) + "</pre>")
    for title, name in figs:
        parts.append(f"<h3>{html.escape(title)}</h3><img src='{html.escape(name)}' style='max-width:100%'>")
    parts.append("<h3>Run</h3><pre>" + html.escape("\n".join(f"{k}: {v}" for k, v in meta.items())) + "</pre>")
    path = out_dir / "report.html"
    path.write_text("\n".join(parts))
    return path
