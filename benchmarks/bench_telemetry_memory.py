"""Memory growth of the telemetry writer over hours of daemon time, fast-forwarded: RSS per daemon-hour.

    .venv/bin/python benchmarks/bench_telemetry_memory.py [--minutes 120] [--message-indexes] [--json]

Writes what the daemon's parent writes per 0.5 s flush (500 control-cycle records, 4 estimate records, a
decimated B-scan every 2 s, an event every 15 s) into an MCAP file under a temporary directory, flushing after
each 0.5 s of daemon time and without sleeping (``fsync`` off), and prints the process's RSS every 20
daemon-minutes and its slope after the first 20 minutes (MB per daemon-hour). ``--message-indexes`` writes
the per-chunk message indexes the writer used to keep (the comparison for ``rt/daemon/telemetry.py``'s choice).
It measures the writer alone: a slope here is a lower bound of what the daemon's parent grows in a soak.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=120.0, help="daemon-minutes to write (default 120)")
    ap.add_argument("--message-indexes", action="store_true", help="keep the per-chunk message indexes")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if not a.minutes >= 30.0:
        ap.error("--minutes: at least 30 (the slope is taken after the first 20)")
    if a.message_indexes:
        import mcap.writer as mw

        init = mw.Writer.__init__

        def with_indexes(self, *args, **kw):
            kw["index_types"] = mw.IndexType.ALL
            init(self, *args, **kw)

        mw.Writer.__init__ = with_indexes
    from retinject.rt.daemon.telemetry import CYCLE_DTYPE, TelemetryWriter
    from retinject.vocab.estimate import ESTIMATE_DTYPE

    cyc = np.zeros(500, CYCLE_DTYPE)
    est = np.zeros(4, ESTIMATE_DTYPE)
    img = (np.arange(512 * 500) % 251).astype(np.uint8).reshape(512, 500)
    rows = []
    with tempfile.TemporaryDirectory() as d:
        w = TelemetryWriter(Path(d) / "bench.mcap", fsync=False)
        w.add_channel("/control/cycle", CYCLE_DTYPE)
        w.add_channel("/perception/frame", ESTIMATE_DTYPE, time_field="t_acq_ns")
        n = int(a.minutes * 120)
        for k in range(n):
            cyc["cycle"] = np.arange(k * 500, (k + 1) * 500)
            cyc["t_ns"] = cyc["cycle"] * 2_000_000
            w.write_records("/control/cycle", cyc)
            est["t_acq_ns"] = k * 500_000_000 + np.arange(4) * 115_000_000
            w.write_records("/perception/frame", est)
            if k % 4 == 0:
                w.write_image("/oct/bscan", k * 500_000_000, k, img, 2, 2, 2)
            if k % 30 == 0:
                w.write_event(k * 500_000_000, "state", "bench", state="HOLD", reason="NONE")
            w.flush()
            if k % 2400 == 0 or k == n - 1:
                rows.append((k / 120.0, rss_mb()))
                if not a.json:
                    print(f"daemon-time {k / 120.0:6.1f} min  RSS {rows[-1][1]:7.1f} MB", flush=True)
        w.close()
    late = [(t, r) for t, r in rows if t >= 20.0]
    slope = float(np.polyfit([t for t, _ in late], [r for _, r in late], 1)[0] * 60.0) if len(late) >= 2 else None
    out = {"minutes": a.minutes, "message_indexes": a.message_indexes, "rss_mb": [round(r, 1) for _, r in rows],
           "slope_mb_per_daemon_h": None if slope is None else round(slope, 2)}
    if a.json:
        print(json.dumps(out))
    else:
        print(f"slope after 20 min: {out['slope_mb_per_daemon_h']} MB per daemon-hour"
              f" ({'with' if a.message_indexes else 'without'} per-chunk message indexes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
