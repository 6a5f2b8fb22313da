"""``retinject view-export RUN.mcap OUT.mcap``: a recorded run in the live view's Foxglove channels."""
from __future__ import annotations

import json

HELP = "write a recorded run (MCAP telemetry) in the live view's Foxglove channels (docs/foxglove-layout.json)"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty

    p.add_argument("run", type=nonempty("run file"), metavar="RUN.mcap", help="telemetry of a daemon run")
    p.add_argument("out", type=nonempty("output file"), metavar="OUT.mcap", help="where to write the Foxglove recording")
    p.add_argument("--overwrite", action="store_true", help="replace OUT.mcap if it exists")
    p.add_argument("--json", action="store_true", help="messages per topic as one JSON object")


def run(args) -> int:
    import importlib.util

    from retinject.vocab.errors import UserError

    if importlib.util.find_spec("foxglove") is None:
        raise UserError("view-export needs foxglove-sdk: pip install 'retinject[view]'")
    from retinject.view.export import export

    counts = export(args.run, args.out, overwrite=args.overwrite)
    if args.json:
        print(json.dumps({"out": args.out, "messages": counts}))
    else:
        print(f"{args.out}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return 0
