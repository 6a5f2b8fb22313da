"""``retinject sim``: the embedded-default simulated insertion (the whole daemon), summary as JSON."""
from __future__ import annotations

HELP = "run the embedded-default simulated insertion; --json prints the summary"


def add_arguments(p) -> None:
    from retinject.commands.run import add_arguments as run_args

    run_args(p)


def run(args) -> int:
    from retinject.commands import run as runcmd

    args.config = args.config  # same options as run
    return runcmd.run(args)
