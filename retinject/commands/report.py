"""``retinject report RUN.mcap``: PNG plots and one HTML page of a recorded run."""
from __future__ import annotations

import json

HELP = "plots and an HTML page of a recorded run (MCAP)"


def add_arguments(p) -> None:
    p.add_argument("run", metavar="RUN.mcap", help="telemetry file written by 'retinject run'")
    p.add_argument("--out", help="output directory (default: RUN_report/ next to the file)")
    p.add_argument("--bscans", type=int, default=4, help="how many recorded B-scans to show (default 4)")
    p.add_argument("--insertion", type=int, default=None, metavar="K",
                   help="a run with several insertions: report only insertion K (default: an index and a page each)")
    p.add_argument("--json", action="store_true", help="print paths and the run's summary as one JSON object")


def run(args) -> int:
    from pathlib import Path

    from retinject.errors import UserError
    from rt.daemon.report import make_report

    if not Path(args.run).is_file():
        raise UserError(f"{args.run}: no such file")
    if not 0 <= args.bscans <= 32:
        raise UserError(f"--bscans {args.bscans}: expected 0..32")
    if args.insertion is not None and args.insertion < 0:
        raise UserError(f"--insertion {args.insertion}: expected an insertion number >= 0")
    res = make_report(args.run, args.out, max_bscans=args.bscans, insertion=args.insertion)
    if args.json:
        print(json.dumps(res))
    else:
        extra = f", {len(res['insertions'])} insertions" if res.get("insertions") else ""
        print(f"report: {res['html']} ({len(res['images'])} images{extra})")
    return 0
