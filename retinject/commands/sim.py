"""``retinject sim``: the embedded-default simulated insertion (the whole daemon), summary as JSON.

Always the insertion that starts and retracts by itself (``control.auto_start``, ``control.auto_retract``):
with ``--config FILE`` too, unless the file sets those keys itself (``retinject run --config FILE`` waits for
the operator's ``ctl start``, and says so)."""
from __future__ import annotations

HELP = "run the embedded-default simulated insertion; --json prints the summary"


def add_arguments(p) -> None:
    from retinject.commands.run import add_arguments as run_args

    run_args(p)


def run(args) -> int:
    from retinject.commands import run as runcmd

    args.sim_defaults = True  # with --config FILE too: auto_start / auto_retract unless the file sets them
    return runcmd.run(args)
