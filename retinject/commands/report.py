"""``retinject report RUN.mcap``: PNG plots and one HTML page of a recorded run."""
from __future__ import annotations

import json

HELP = "plots and an HTML page of a recorded run (MCAP)"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty, number

    p.add_argument("run", metavar="RUN.mcap", type=nonempty("run file path"),
                   help="telemetry file written by 'retinject run' (or a B5-scan recording of 'retinject simulate')")
    p.add_argument("--out", type=nonempty("--out directory"), help="output directory (default: RUN_report/ next to the file)")
    p.add_argument("--bscans", type=number(int, 0, 32), default=4, help="how many recorded B-scans to show, 0..32 (default 4)")
    p.add_argument("--insertion", type=int, default=None, metavar="K",
                   help="a run with several insertions: report only insertion K (default: an index and a page each)")
    p.add_argument("--json", action="store_true", help="print paths and the run's summary as one JSON object")


def run(args) -> int:
    from pathlib import Path

    from retinject.vocab.errors import UserError
    from retinject.run_report import make_report

    import sys

    p = Path(args.run)
    if p.is_dir():
        raise UserError(f"{args.run} is a directory, not a run file (give the .mcap inside it)")
    if not p.is_file():
        raise UserError(f"{args.run}: no such file")
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise UserError(f"--out {args.out} is a file, not a directory")
    if args.insertion is not None and args.insertion < 0:
        raise UserError(f"--insertion {args.insertion}: expected an insertion number >= 0")
    res = make_report(args.run, args.out, max_bscans=args.bscans, insertion=args.insertion)
    for line in res["summary"].get("damaged") or []:
        print(f"retinject report: damaged, skipped: {line}", file=sys.stderr)
    if args.json:
        print(json.dumps(res, default=str))
    else:
        kind = " (a B5-scan recording, not a daemon run)" if res["summary"].get("kind") == "recording" else ""
        extra = f", {len(res['insertions'])} insertions" if res.get("insertions") else ""
        print(f"report: {res['html']} ({len(res['images'])} images{extra}){kind}")
    return 0
