"""``retinject warmup``: compile (or load) every Numba kernel of the daemon once, ahead of its first start."""
from __future__ import annotations

import json

HELP = "compile every Numba kernel of the daemon ahead of time (first start after an install or update)"


def add_arguments(p) -> None:
    p.add_argument("--config", help="TOML configuration (default: embedded simulation defaults)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override a key")
    p.add_argument("--json", action="store_true", help="print seconds per part as one JSON object")


def run(args) -> int:
    import os
    import time

    from retinject.config import load_config
    from retinject.rt.daemon.warmup import warm_all

    cfg = load_config(args.config)
    if args.set:
        cfg = cfg.with_overrides(args.set)
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    t0 = time.monotonic()
    parts = warm_all(cfg)
    out = {"parts_s": {k: round(v, 2) for k, v in parts.items()}, "total_s": round(time.monotonic() - t0, 2),
           "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR") or "__pycache__ next to each module"}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"warm-up done in {out['total_s']:.1f} s ({', '.join(f'{k} {v:.1f} s' for k, v in out['parts_s'].items())}); "
              f"Numba cache: {out['numba_cache_dir']}")
    return 0
