"""Report of a recorded run (MCAP from ``retinject.rt.daemon.telemetry``): PNG plots and one HTML page.

Plots: depth of the tip / ILM / RPE / target layer over time (with simulator ground truth when
recorded), commanded and measured speed with the supervisor state, the state changes, histograms of
control lateness, cycle cost and perception latency, and a few B-scans with the segmentation overlay
and the estimate's tip / layers. Works on whatever channels the file holds; fields are looked up by
name, so a run logged with another record layout still gets the plots whose fields exist.
Units: the plots show um, mm/s, us and ms; the file holds SI and ns.

Damaged files are read past (``read_run``): the report names every skipped chunk / damaged message (summary
``damaged``, a list of lines, also on the page). A B5-scan recording of ``retinject simulate`` /
``retinject record`` (no control cycles, B5 frames) gets its own page: ground-truth depths over the frames and
a few B-scans with their labels (``make_recording_report``).

A daemon run with several insertions (``/insertion`` boundaries) gets an index page (one row per
insertion: eye seed, target, outcome, link) and one page per insertion in ``insertion-K/``; a file over
``MAX_FULL_READ_BYTES`` (a long soak) gets the index only, and ``insertion=K`` (``retinject report
--insertion K``) reads and reports just that insertion.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from retinject.rt.daemon.scheduler import percentiles_us
from retinject.rt.daemon.telemetry import (TOPIC_BSCAN, TOPIC_CYCLE, TOPIC_EVENTS, TOPIC_FRAME, TOPIC_INSERTION, TOPIC_LABELS,
                                 TelemetryError, describe_damage, read_run)

MAX_FULL_READ_BYTES = 64 << 20  # larger files: index page only, one insertion at a time on request

_LABEL_COLOURS = {1: (1.0, 0.2, 0.2), 2: (0.2, 1.0, 0.2), 3: (0.3, 0.5, 1.0)}  # needle, ILM, RPE


def _col(arr, *names):
    if arr is None or arr.dtype.names is None:
        return None
    for n in names:
        if n in arr.dtype.names:
            return np.asarray(arr[n], dtype=np.float64)
    return None


def _state_name(v) -> str:
    from retinject.vocab.states import State

    try:
        return State(int(v)).name
    except ValueError:
        return str(v)


def summarize(run: dict) -> dict:
    """Figures of one run (JSON-friendly): cycles, gaps, lateness, perception latency, final depth."""
    cyc = run.get(TOPIC_CYCLE)
    frm = run.get(TOPIC_FRAME)
    out: dict = {"truncated": bool(run["_meta"]["truncated"])}
    dmg = describe_damage(run["_meta"])
    if dmg:
        out["damaged"] = dmg
    if cyc is not None and len(cyc):
        c = _col(cyc, "cycle")
        t = _col(cyc, "t_ns")
        out["cycles"] = int(len(cyc))
        if c is not None:
            out["cycle_gaps"] = int(np.count_nonzero(np.diff(c) != 1))
        if t is not None:
            out["duration_s"] = round(float(t[-1] - t[0]) / 1e9, 3)
        lat = _col(cyc, "lateness_ns")
        if lat is not None:
            out["control_lateness_us"] = percentiles_us(lat)
        cost = _col(cyc, "cost_ns")
        if cost is not None:
            out["control_cost_us"] = percentiles_us(cost)
        miss = _col(cyc, "missed")
        if miss is not None:
            out["missed_periods"] = int(miss[-1])
        st = _col(cyc, "state")
        if st is not None:
            out["final_state"] = _state_name(st[-1])
    if frm is not None and len(frm):
        out["frames"] = int(len(frm))
        done, pub = _col(frm, "t_frame_done_ns"), _col(frm, "t_pub_ns")
        if done is not None and pub is not None:
            ok = np.isfinite(done) & np.isfinite(pub) & (pub > 0) & (done > 0)
            if ok.any():
                p = np.percentile((pub - done)[ok] / 1e6, [50, 99])
                out["perception_ms"] = {"p50": round(float(p[0]), 3), "p99": round(float(p[1]), 3)}
        rd = _col(frm, "rel_depth")
        if rd is not None and np.isfinite(rd).any():
            out["final_relative_depth"] = round(float(rd[np.isfinite(rd)][-1]), 4)
    ev = run.get(TOPIC_EVENTS) or []
    out["events"] = len(ev)
    out["faults"] = [e.get("text") for e in ev if e.get("kind") == "fault"]
    return out


def insertions_of(mcap_path) -> list[dict]:
    """The insertions of a run from its ``/insertion`` channel: index, t_begin_ns, t_end_ns (None while open),
    seed, target_p, outcome (the end message's, None if the run ended without one)."""
    msgs = read_run(mcap_path, topics={TOPIC_INSERTION}).get(TOPIC_INSERTION) or []
    out: dict[int, dict] = {}
    for m in msgs:
        k = int(m["index"])
        d = out.setdefault(k, {"index": k, "t_begin_ns": None, "t_end_ns": None, "seed": m.get("seed"),
                               "target_p": m.get("target_p"), "outcome": None})
        if m.get("event") == "begin":
            d["t_begin_ns"] = int(m["t_ns"])
        elif m.get("event") == "end":
            d["t_end_ns"] = int(m["t_ns"])
            d["outcome"] = m.get("outcome")
            d["target_p"] = m.get("target_p", d["target_p"])
    rows = [out[k] for k in sorted(out)]
    for i, r in enumerate(rows):  # an insertion lasts until the next begins (its end may be missing: a crash)
        nxt = rows[i + 1]["t_begin_ns"] if i + 1 < len(rows) else None
        if r["t_end_ns"] is None or (nxt is not None and r["t_end_ns"] < nxt):
            r["t_end_ns"] = nxt if nxt is not None else r["t_end_ns"]
    return rows


def _slice(run: dict, t0: int, t1: int | None) -> dict:
    """The part of a read run within [t0, t1) (record time of each channel)."""
    t1 = np.iinfo(np.int64).max if t1 is None else t1
    out = {"_meta": run["_meta"]}
    for topic, v in run.items():
        if topic == "_meta":
            continue
        if isinstance(v, np.ndarray) and v.dtype.names:
            tf = "t_ns" if "t_ns" in v.dtype.names else ("t_acq_ns" if "t_acq_ns" in v.dtype.names else None)
            out[topic] = v if tf is None else v[(v[tf] >= t0) & (v[tf] < t1)]
        elif isinstance(v, list):
            out[topic] = [m for m in v if not isinstance(m, dict) or m.get("t_ns") is None or t0 <= int(m["t_ns"]) < t1]
        else:
            out[topic] = v
    return out


def make_report(mcap_path, out_dir=None, max_bscans: int = 4, insertion: int | None = None) -> dict:
    """Write PNGs and ``index.html`` for ``mcap_path`` into ``out_dir`` (default: ``<run>_report/``).

    Several insertions: see the module docstring (``insertion``: only that one). Returns ``{"html": path,
    "images": [paths], "summary": summarize(...)}`` plus ``insertions`` (rows, with each page) when several."""
    mcap_path = Path(mcap_path)
    out = Path(out_dir) if out_dir else mcap_path.with_name(mcap_path.stem + "_report")
    ins = insertions_of(mcap_path)
    if insertion is not None:
        row = next((r for r in ins if r["index"] == insertion), None)
        if row is None:
            have = ", ".join(str(r["index"]) for r in ins) or "none recorded"
            raise TelemetryError(f"{mcap_path}: no insertion {insertion} (insertions: {have})")
        run = read_run(mcap_path, t_range=(row["t_begin_ns"], row["t_end_ns"] or np.iinfo(np.int64).max))
        return _page(run, mcap_path, _mkdir(out), max_bscans, f"insertion {insertion}", _ins_table([row], None))
    if len(ins) <= 1:
        return _page(read_run(mcap_path), mcap_path, _mkdir(out), max_bscans)
    big = mcap_path.stat().st_size > MAX_FULL_READ_BYTES
    run = None if big else read_run(mcap_path)
    pages = {}
    if run is not None:
        for r in ins:
            if r["t_begin_ns"] is None:
                continue
            sub = _slice(run, r["t_begin_ns"], r["t_end_ns"])
            try:
                res = _page(sub, mcap_path, _mkdir(out / f"insertion-{r['index']}"), max_bscans, f"insertion {r['index']}",
                            _ins_table([r], None))
            except TelemetryError:
                continue  # an insertion without cycles or frames (armed, never run)
            pages[r["index"]] = res["html"]
    note = "" if run is not None else (
        f"<p>The file is larger than {MAX_FULL_READ_BYTES >> 20} MB: report one insertion with "
        f"<code>retinject report {html.escape(mcap_path.name)} --insertion K</code>.</p>")
    whole = {"insertions": len(ins), "succeeded": sum(bool((r["outcome"] or {}).get("success")) for r in ins)}
    if run is not None:
        whole.update(summarize(run))
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(json.dumps(v))}</td></tr>"
                   for k, v in whole.items() if k != "faults")
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>retinject run {html.escape(mcap_path.name)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 8px;font-size:13px}}</style></head><body>
<h1>retinject run: {html.escape(mcap_path.name)} ({len(ins)} insertions)</h1>{note}
<h2>Insertions</h2>{_ins_table(ins, {k: Path(v).relative_to(_mkdir(out)).as_posix() for k, v in pages.items()})}
<h2>Whole run</h2><table>{rows}</table></body></html>"""
    html_path = _mkdir(out) / "index.html"
    try:
        html_path.write_text(page, encoding="utf-8")
    except OSError as e:
        raise TelemetryError(f"cannot write {html_path}: {e.strerror or e}") from None
    return {"html": str(html_path), "images": [], "summary": whole,
            "insertions": [{"index": r["index"], "seed": r["seed"], "target_p": r["target_p"],
                            "success": (r["outcome"] or {}).get("success"),
                            "final_error_um": (r["outcome"] or {}).get("final_error_um"),
                            "html": pages.get(r["index"])} for r in ins]}


def _mkdir(out: Path) -> Path:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TelemetryError(f"cannot create report directory {out}: {e.strerror or e}") from None
    return out


def _ins_table(rows, links) -> str:
    def f(v, nd=1):
        return "" if v is None else (f"{v:.{nd}f}" if isinstance(v, float) else html.escape(str(v)))

    body = ""
    for r in rows:
        o = r.get("outcome") or {}
        k = r["index"]
        name = f'<a href="{html.escape(links[k])}">{k}</a>' if links and k in links else str(k)
        dur = None if r["t_end_ns"] is None or r["t_begin_ns"] is None else (r["t_end_ns"] - r["t_begin_ns"]) / 1e9
        body += (f"<tr><td>{name}</td><td>{f(r.get('seed'))}</td><td>{f(r.get('target_p'), 2)}</td>"
                 f"<td>{f(o.get('success'))}</td><td>{f(o.get('final_error_um'))}</td>"
                 f"<td>{f(o.get('final_relative_depth'), 3)}</td><td>{f(dur)}</td>"
                 f"<td>{html.escape('; '.join(o.get('faults') or []))}</td></tr>")
    return ("<table><tr><th>insertion</th><th>eye seed</th><th>target p</th><th>success</th><th>final error [um]</th>"
            f"<th>final rel. depth</th><th>duration [s]</th><th>faults</th></tr>{body}</table>")


def _page(run: dict, mcap_path: Path, out: Path, max_bscans: int, title: str | None = None, extra_html: str = "") -> dict:
    """One report page (PNGs + index.html in ``out``) of ``run`` (a read run, or a slice of one)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cyc, frm = run.get(TOPIC_CYCLE), run.get(TOPIC_FRAME)
    if (cyc is None or not len(cyc)) and (frm is None or not len(frm)):
        if title is None and ("retinject.scan" in run["_meta"]["metadata"] or "/oct/b5scan" in run["_meta"]["other_topics"]):
            return make_recording_report(mcap_path, out, max_bscans)
        raise TelemetryError(f"{mcap_path} holds no control cycles and no frames{' in ' + title if title else ''}: "
                             "nothing to report")
    t0 = min([float(x[0]) for x in (_col(cyc, "t_ns"), _col(frm, "t_acq_ns")) if x is not None and len(x)])
    ev = [e for e in (run.get(TOPIC_EVENTS) or [])
          if isinstance(e, dict) and isinstance(e.get("t_ns"), (int, float)) and not isinstance(e.get("t_ns"), bool)]
    state_ev = [e for e in ev if e.get("kind") == "state"]
    images = []

    def stamp(ax):
        for e in state_ev:
            x = (e["t_ns"] - t0) / 1e9
            ax.axvline(x, color="0.6", lw=0.7, ls=":")
            ax.text(x, 1.0, e.get("state") or "", rotation=90, va="top", ha="right", fontsize=7,
                    transform=ax.get_xaxis_transform(), color="0.35")

    def save(fig, name):
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        images.append(p)

    # 1. depths
    # fixed margins: constrained/tight layout would double the rendering time
    fig, ax = plt.subplots(figsize=(10, 5))
    fig.subplots_adjust(left=0.08, right=0.98, top=0.93, bottom=0.1)
    drew = False
    if frm is not None and len(frm):
        tf = (_col(frm, "t_acq_ns") - t0) / 1e9
        for name, label, style in (("tip_z_m", "tip", "C3"), ("ilm_z_m", "ILM", "C2"), ("rpe_z_m", "RPE", "C0"),
                                   ("target_z_m", "target layer", "C1")):
            v = _col(frm, name)
            if v is not None and np.isfinite(v).any():
                ax.plot(tf, v * 1e6, style, marker=".", ms=3, lw=1, label=f"{label} (estimate)")
                drew = True
        for name, label, style in (("gt_tip_z_m", "tip truth", "C3"), ("gt_ilm_z_m", "ILM truth", "C2"),
                                   ("gt_rpe_z_m", "RPE truth", "C0")):
            v = _col(frm, name)
            if v is not None and np.isfinite(v).any():
                ax.plot(tf, v * 1e6, style, ls="--", lw=0.8, alpha=0.7, label=label)
    pz = _col(cyc, "tip_z_pred_m", "pred_tip_z_m")
    if pz is not None and np.isfinite(pz).any():
        ax.plot((_col(cyc, "t_ns") - t0) / 1e9, pz * 1e6, "k", lw=0.6, alpha=0.6, label="tip (predicted, control)")
        drew = True
    if drew:
        ax.invert_yaxis()
        ax.set_xlabel("time [s]")
        ax.set_ylabel("depth z [um] (down = deeper)")
        ax.set_title("Needle tip, ILM, RPE and target layer")
        ax.legend(fontsize=7, ncol=2, loc="lower left")
        stamp(ax)
        save(fig, "depth.png")
    else:
        plt.close(fig)

    # 2. speeds and state
    if cyc is not None and len(cyc):
        tc = (_col(cyc, "t_ns") - t0) / 1e9
        fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, gridspec_kw={"height_ratios": [3, 1]})
        fig.subplots_adjust(left=0.11, right=0.98, top=0.94, bottom=0.08, hspace=0.08)
        for names, label, st in ((("v_cmd_m_s", "v_insert_m_s"), "commanded", "C1"),
                                 (("v_meas_m_s", "v_s_m_s"), "measured", "C0"),
                                 (("vz_cmd_m_s", "v_z_m_s"), "axial (Z) commanded", "C2")):
            name = names[0]
            v = _col(cyc, *names)
            if v is not None and np.isfinite(v).any() and (name != "vz_cmd_m_s" or np.nanmax(np.abs(v)) > 0):
                a1.plot(tc, v * 1e3, st, lw=0.9, label=label)
        a1.set_ylabel("insertion speed [mm/s]")
        a1.legend(fontsize=8)
        a1.set_title("Commanded and measured speed")
        stamp(a1)
        st = _col(cyc, "state")
        if st is not None:
            a2.step(tc, st, where="post", color="k", lw=0.9)
            used = sorted(set(int(x) for x in np.unique(st)))
            a2.set_yticks(used)
            a2.set_yticklabels([_state_name(u) for u in used], fontsize=7)
        a2.set_xlabel("time [s]")
        save(fig, "speed_state.png")

    # 3. timing histograms
    hists = []
    if cyc is not None and len(cyc):
        for name, label in (("lateness_ns", "control lateness [us]"), ("cost_ns", "control cycle cost [us]")):
            v = _col(cyc, name)
            if v is not None:
                hists.append((v / 1e3, label))
    if frm is not None and len(frm):
        done, pub, acq = _col(frm, "t_frame_done_ns"), _col(frm, "t_pub_ns"), _col(frm, "t_acq_ns")
        if done is not None and pub is not None:
            hists.append(((pub - done) / 1e6, "frame complete -> estimate published [ms]"))
        if acq is not None and pub is not None:
            hists.append(((pub - acq) / 1e6, "mid-acquisition -> published (estimate age) [ms]"))
    if hists:
        fig, axs = plt.subplots(1, len(hists), figsize=(4 * len(hists), 3.4), squeeze=False)
        fig.subplots_adjust(left=0.05, right=0.99, top=0.9, bottom=0.16, wspace=0.25)
        for ax, (v, label) in zip(axs[0], hists):
            v = v[np.isfinite(v)]
            if len(v):
                ax.hist(v, bins=60, color="C0", log=True)
                p = np.percentile(v, [50, 99])
                ax.set_title(f"p50 {p[0]:.3g}  p99 {p[1]:.3g}  max {v.max():.3g}", fontsize=8)
            ax.set_xlabel(label, fontsize=8)
        axs[0][0].set_ylabel("count")
        save(fig, "timing.png")

    # 4. B-scans with overlays
    scans = run.get(TOPIC_BSCAN) or []
    labs = {(d["frame_seq"], d["slice"]): d for d in (run.get(TOPIC_LABELS) or [])}
    if scans:
        pick = np.unique(np.linspace(0, len(scans) - 1, min(max_bscans, len(scans))).round().astype(int))
        fig, axs = plt.subplots(1, len(pick), figsize=(4.2 * len(pick), 4.4), squeeze=False)
        fig.subplots_adjust(left=0.01, right=0.99, top=0.93, bottom=0.01, wspace=0.04)
        fseq = _col(frm, "frame_seq")
        for ax, i in zip(axs[0], pick):
            b = scans[i]
            ax.imshow(b["image"], cmap="gray", aspect="auto", interpolation="nearest")
            lab = labs.get((b["frame_seq"], b["slice"]))
            if lab is not None and lab["image"].shape == b["image"].shape:
                rgba = np.zeros(lab["image"].shape + (4,))
                for k, colour in _LABEL_COLOURS.items():
                    m = lab["image"] == k
                    rgba[m, :3] = colour
                    rgba[m, 3] = 0.55
                ax.imshow(rgba, aspect="auto", interpolation="nearest")
            if fseq is not None:
                j = np.flatnonzero(fseq == b["frame_seq"])
                if len(j):
                    e = frm[j[-1]]
                    rs, cs = b.get("row_step") or 1, b.get("col_step") or 1
                    x = float(e["tip_ascan"]) / cs
                    for name, colour, lbl in (("ilm_row", "lime", "ILM"), ("rpe_row", "deepskyblue", "RPE")):
                        if np.isfinite(e[name]):
                            ax.plot([x - 25, x + 25], [e[name] / rs] * 2, color=colour, lw=1.2)
                    if np.isfinite(e["ilm_row"]) and np.isfinite(e["rpe_row"]) and np.isfinite(e["target_p"]):
                        tr = e["ilm_row"] + e["target_p"] * (e["rpe_row"] - e["ilm_row"])
                        ax.plot([x - 25, x + 25], [tr / rs] * 2, color="orange", lw=1.2, ls="--")
                    if np.isfinite(e["tip_row"]):
                        ax.plot([x], [e["tip_row"] / rs], "r+", ms=12, mew=2)
                    rd = float(e["rel_depth"])
                    ax.set_title(f"frame {b['frame_seq']} slice {b['slice']}  rel. depth {rd:.2f}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        save(fig, "bscans.png")

    summary = summarize(run)
    html_path = out / "index.html"
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(json.dumps(v))}</td></tr>"
                   for k, v in summary.items() if k != "faults")
    evrows = "".join(
        f"<tr><td>{(e['t_ns'] - t0) / 1e9:.3f}</td><td>{html.escape(str(e.get('kind')))}</td>"
        f"<td>{html.escape(str(e.get('state') or ''))}</td><td>{html.escape(str(e.get('reason') or ''))}</td>"
        f"<td>{html.escape(str(e.get('text')))}</td></tr>" for e in ev[:500])
    imgs = "".join(f'<p><img src="{p.name}" alt="{p.stem}" style="max-width:100%"></p>' for p in images)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>retinject run {html.escape(mcap_path.name)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 8px;font-size:13px}}</style></head><body>
<h1>retinject run: {html.escape(mcap_path.name)}{(" - " + html.escape(title)) if title else ""}</h1>{extra_html}
{"<p><b>The file is truncated (the writer did not close it); shown up to its last complete chunk.</b></p>" if summary["truncated"] else ""}
{_damage_html(summary)}
<h2>Summary</h2><table>{rows}</table>
{imgs}
<h2>Events</h2><table><tr><th>t [s]</th><th>kind</th><th>state</th><th>reason</th><th>text</th></tr>{evrows}</table>
</body></html>"""
    try:
        html_path.write_text(page, encoding="utf-8")
    except OSError as e:
        raise TelemetryError(f"cannot write {html_path}: {e.strerror or e}") from None
    return {"html": str(html_path), "images": [str(p) for p in images], "summary": summary}


def _damage_html(summary: dict) -> str:
    d = summary.get("damaged")
    if not d:
        return ""
    items = "".join(f"<li>{html.escape(x)}</li>" for x in d)
    return f"<p><b>The file is damaged; these parts were skipped, the rest is shown:</b></p><ul>{items}</ul>"


def make_recording_report(path, out_dir=None, max_bscans: int = 4) -> dict:
    """Page of a B5-scan recording (``retinject.drivers.oct.recording``): the scan geometry and source, the ground-truth
    tip / ILM / RPE depth over the frames (when recorded), and ``max_bscans`` B-scans (middle slice) with their
    labels. Returns ``{"html", "images", "summary"}`` like ``make_report`` (``summary["kind"] = "recording"``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from retinject.drivers.oct.recording import RecordingError, RecordingReader

    path = Path(path)
    try:
        rec = RecordingReader(path, allow_truncated=True)
        frames = []
        for fr in rec.frames():
            frames.append(fr)
    except RecordingError as e:
        raise TelemetryError(f"{path} is a B5-scan recording that cannot be read: {e}") from None
    if not frames:
        raise TelemetryError(f"{path} is a B5-scan recording without a single complete frame: nothing to report")
    out = Path(out_dir) if out_dir else path.with_name(path.stem + "_report")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise TelemetryError(f"cannot create report directory {out}: {e.strerror or e}") from None
    g = rec.geom
    images = []
    t0 = frames[0].t_acq_ns
    truths = [(fr.t_acq_ns, fr.truth) for fr in frames if isinstance(fr.truth, dict)]
    if truths:
        fig, ax = plt.subplots(figsize=(10, 4.5))
        fig.subplots_adjust(left=0.08, right=0.98, top=0.92, bottom=0.12)
        tt = np.array([(t - t0) / 1e9 for t, _ in truths])

        def series(get):
            vals = []
            for _, d in truths:
                try:
                    vals.append(float(get(d)))
                except (KeyError, TypeError, ValueError, IndexError):
                    vals.append(np.nan)
            return np.array(vals) * 1e6

        ax.plot(tt, series(lambda d: d["tip_xyz_m"][2]), "C3", marker=".", label="tip (truth)")
        ax.plot(tt, series(lambda d: d["ilm_z_m"]), "C2", marker=".", label="ILM under the tip (truth)")
        ax.plot(tt, series(lambda d: d["rpe_z_m"]), "C0", marker=".", label="RPE under the tip (truth)")
        ax.invert_yaxis()
        ax.set_xlabel("acquisition time [s]")
        ax.set_ylabel("depth z [um] (down = deeper)")
        ax.set_title("Recorded ground truth")
        ax.legend(fontsize=8)
        p = out / "truth.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        images.append(p)
    pick = np.unique(np.linspace(0, len(frames) - 1, min(max(max_bscans, 0), len(frames))).round().astype(int))
    if len(pick):
        mid = g.n_slices // 2
        fig, axs = plt.subplots(1, len(pick), figsize=(4.2 * len(pick), 4.4), squeeze=False)
        fig.subplots_adjust(left=0.01, right=0.99, top=0.93, bottom=0.01, wspace=0.04)
        for ax, i in zip(axs[0], pick):
            fr = frames[i]
            ax.imshow(fr.image[mid], cmap="gray", aspect="auto", interpolation="nearest")
            if fr.labels is not None:
                rgba = np.zeros(fr.labels[mid].shape + (4,))
                for k, colour in _LABEL_COLOURS.items():
                    m = fr.labels[mid] == k
                    rgba[m, :3] = colour
                    rgba[m, 3] = 0.55
                ax.imshow(rgba, aspect="auto", interpolation="nearest")
            phase = fr.truth.get("phase") if isinstance(fr.truth, dict) else None
            ax.set_title(f"frame {fr.frame_seq} slice {mid}" + (f"  {phase}" if phase else ""), fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        p = out / "bscans.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        images.append(p)
    summary = {"kind": "recording", "frames": len(frames), "scan_shape": list(g.shape),
               "spacing_um": [round(x, 4) for x in g.spacing.as_um()], "labels": bool(rec.has_labels),
               "ground_truth": bool(rec.has_truth), "duration_s": round((frames[-1].t_acq_ns - t0) / 1e9, 3),
               "truncated": rec.truncated, "info": {k: v for k, v in (rec.info or {}).items() if k != "config"}}
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{html.escape(json.dumps(v, default=str))}</td></tr>"
                   for k, v in summary.items())
    imgs = "".join(f'<p><img src="{p.name}" alt="{p.stem}" style="max-width:100%"></p>' for p in images)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>retinject recording {html.escape(path.name)}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1200px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:2px 8px;font-size:13px}}</style></head><body>
<h1>retinject B5-scan recording: {html.escape(path.name)}</h1>
<p>A recording of B5-scans (retinject simulate / record), not a run of the daemon: no control data.</p>
<h2>Summary</h2><table>{rows}</table>
{imgs}
</body></html>"""
    html_path = out / "index.html"
    try:
        html_path.write_text(page, encoding="utf-8")
    except OSError as e:
        raise TelemetryError(f"cannot write {html_path}: {e.strerror or e}") from None
    return {"html": str(html_path), "images": [str(p) for p in images], "summary": summary}
