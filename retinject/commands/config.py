"""``retinject config``: validate a file, print effective values, or the key table."""
from __future__ import annotations

import json

HELP = "validate a configuration file, print the effective values or the key table"


def add_arguments(p) -> None:
    p.add_argument("--config", help="TOML file (default: embedded defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--doc", action="store_true", help="print the table of all keys (Markdown)")
    p.add_argument("--json", action="store_true", help="print the effective configuration as JSON")


def run(args) -> int:
    from retinject.config import doc_table, load_config

    if args.doc:
        print(doc_table())
        return 0
    cfg = load_config(args.config, args.set)
    if args.json:
        print(json.dumps(cfg.as_dict()))
    else:
        print(f"{cfg.source}: ok")
    return 0
