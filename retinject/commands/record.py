"""``retinject record``: B5-scans from an OCT source (a Leica EnFocus scanner, the simulator) to a file.

``--out FILE.mcap`` writes our recording format (``drivers/oct/recording.py``: replays through
``daemon.oct_source = replay``, ``retinject analyze``, training); ``--out FILE.npy`` an (N, n_slices, n_rows,
n_ascans) uint8 array. Volumes are stored as the source delivers them (time stamps: mid-acquisition on this
machine's monotonic clock). The last line of stdout is a JSON summary (``--json`` prints only that): volumes
written, the measured volume period, drops by reason, connections, and the share of samples at 0 and 255
(saturation: a hint for ``leica.window_lo`` / ``window_hi``) - the first things to look at on a new scanner.
If no volume arrives for ``--timeout`` s the command stops with what it has and says why (exit 1 when none).
"""
from __future__ import annotations

HELP = "record B5-scans from an OCT source (a Leica scanner, the simulator) to .mcap or .npy"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("--source", choices=("leica", "sim"), default="leica", help="where the volumes come from (default leica)")
    p.add_argument("--host", type=nonempty("--host"), default=None, help="scanner address (default: leica.host)")
    p.add_argument("--port", type=number(int, 1, 65535), default=None, help="scanner port (default: leica.port)")
    p.add_argument("--frames", type=number(int, 1, 10**6), default=20, help="volumes to record (default 20)")
    p.add_argument("--out", required=True, type=nonempty("--out file"), help="FILE.mcap or FILE.npy")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--timeout", type=number(float, 0.1, 3600.0), default=10.0,
                   help="give up when no volume came for this many s (default 10)")
    p.add_argument("--json", action="store_true", help="print only the JSON summary")
    p.add_argument("--config", type=nonempty("--config path"), help="TOML configuration (scan, leica, sim sections)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")


def _open_source(args, cfg, clock, events):
    if args.source == "sim":
        from retinject.drivers.oct.sim_source import SimOctSource

        src = SimOctSource.from_config(cfg, clock=clock)
    else:
        from retinject.drivers.oct.leica import LeicaSource
        from retinject.config import leica_geometry_problems
        from retinject.vocab.errors import UserError

        probs = leica_geometry_problems(cfg.raw)
        if probs:
            raise UserError(probs[0])
        over = {"fifo_priority": 0}  # recording is not real-time work: normal scheduling
        if args.host:
            over["host"] = args.host
        if args.port:
            over["port"] = args.port
        src = LeicaSource.from_config(cfg, clock=clock, **over)
        src._user_event = lambda kind, text: events.append(text)
    return src


def run(args) -> int:
    import json
    import os
    import sys
    import time
    from pathlib import Path

    import numpy as np

    from retinject.config import load_config
    from retinject.vocab.clock import MonotonicClock
    from retinject.vocab.errors import UserError

    out = Path(args.out)
    kind = out.suffix.lower()
    if kind not in (".mcap", ".npy"):
        raise UserError(f"--out {out}: expected a .mcap (recording) or .npy (array) file name")
    if out.exists() and not args.force:
        raise UserError(f"--out {out}: exists; choose another name or pass --force")
    if not out.parent.is_dir():
        raise UserError(f"--out {out}: directory {out.parent} does not exist")
    cfg = load_config(args.config, args.set)
    clock = MonotonicClock()
    events: list[str] = []
    say = (lambda *a: None) if args.json else (lambda *a: print(*a, file=sys.stderr, flush=True))
    src = _open_source(args, cfg, clock, events)
    g = src.geom
    img = np.zeros(g.shape, np.uint8)
    tmp = out.with_name(out.name + ".part")
    n = 0
    stamps: list[int] = []
    zeros = sat = 0
    writer = arr = None
    why_stopped = "done"
    try:
        if kind == ".mcap":
            from retinject.drivers.oct.recording import RecordingWriter

            info = {"source": args.source, "command": "retinject record"}
            if args.source == "leica":
                info.update(host=src.params.host, port=str(src.params.port), window=f"{src.params.window_lo}..{src.params.window_hi}",
                            latency_ms=str(src.params.latency_s * 1e3))
            writer = RecordingWriter(tmp, g, info=info)
        else:
            arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(args.frames, *g.shape))
        say(f"recording {args.frames} volumes {g.shape} from {args.source}"
            + (f" at {src.params.host}:{src.params.port}" if args.source == "leica" else "") + f" to {out}")
        src.open()  # connect last: volumes that queue up unread would arrive in a burst (stamped on arrival)
        last = time.monotonic()
        shown = 0
        while n < args.frames:
            while shown < len(events):
                say(f"  {events[shown]}")
                shown += 1
            st = src.read_into(img, 0.1)
            if st is None:
                if time.monotonic() - last > args.timeout:
                    why_stopped = f"no volume for {args.timeout:g} s"
                    break
                continue
            last = time.monotonic()
            if writer is not None:
                writer.write(img, st.t_acq_ns, st.frame_seq)
            else:
                arr[n] = img
            stamps.append(st.t_acq_ns)
            zeros += int(np.count_nonzero(img == 0))
            sat += int(np.count_nonzero(img == 255))
            n += 1
    except KeyboardInterrupt:
        why_stopped = "interrupted"
    except BaseException:
        src.close()
        if writer is not None:
            writer.close()
        arr = None  # drop the memmap before its file is removed
        tmp.unlink(missing_ok=True)
        raise
    src.close()
    if writer is not None:
        writer.close()
    if arr is not None:
        arr.flush()
        if n < args.frames and n > 0:
            np.save(out, np.asarray(arr[:n]))
            del arr
            tmp.unlink()
        else:
            del arr
    if n == 0:
        tmp.unlink(missing_ok=True)
    elif tmp.exists():
        os.replace(tmp, out)
    summ = {"out": str(out) if n else None, "volumes": n, "requested": args.frames, "stopped": why_stopped,
            "shape": list(g.shape)}
    if len(stamps) > 1:
        d = np.diff(np.asarray(stamps)) / 1e6
        summ["period_ms"] = {"median": float(np.median(d)), "min": float(d.min()), "max": float(d.max())}
    if n:
        tot = n * img.size
        summ["fraction_at_0"] = zeros / tot
        summ["fraction_at_255"] = sat / tot
    summ["dropped"] = src.stats.dropped
    summ["last_drop_reason"] = src.stats.last_drop_reason or None
    if args.source == "leica":
        summ["stream"] = src.client.stats.as_dict()
    print(json.dumps(summ), flush=True)
    if n == 0:
        reason = src.stats.last_drop_reason or (getattr(getattr(src, "client", None), "last_error", "") or "")
        print(f"retinject record: no volume recorded ({why_stopped}{'; ' + reason if reason else ''})",
              file=sys.stderr)
        return 1
    return 0
