"""``retinject config``: validate a file, print effective values, or the key table."""
from __future__ import annotations

import json

HELP = "validate a configuration file, print the effective values or the key table"


def add_arguments(p) -> None:
    from retinject.commands._args import nonempty

    p.add_argument("--config", type=nonempty("--config path"), help="TOML file (default: embedded defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--doc", action="store_true", help="print the table of all keys (Markdown)")
    p.add_argument("--json", action="store_true", help="print the effective configuration as JSON")


def run(args) -> int:
    from retinject.config import doc_table, load_config

    if args.doc:
        print(doc_table())
        return 0
    import sys

    from retinject.config import missing_files

    cfg = load_config(args.config, args.set)
    missing = missing_files(cfg)
    if args.json:
        print(json.dumps(cfg.as_dict()))
    for m in missing:
        print(f"retinject config: {m}", file=sys.stderr)
    if missing:
        return 2
    if not args.json:
        print(f"{cfg.source}: ok")
    return 0
