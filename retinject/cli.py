"""The one ``retinject`` entry point. Each subcommand lives in ``retinject/commands/<name>.py`` with
``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``; modules are imported lazily so that
``retinject --help`` stays fast and the real-time commands never import training code.

Machine-readable output (``--json``): one JSON object on the last line of stdout. Errors: one line on
stderr, non-zero exit, no traceback (set RETINJECT_DEBUG=1 to see one). A reader that goes away (``retinject
config --doc | head -1``) ends the command quietly with status 141 (128 + SIGPIPE), as a C tool would.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# name -> (module, one-line help). Order is the order of ``retinject --help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("retinject.commands.run", "run the real-time daemon (no config: a whole simulated autonomous insertion)"),
    "sim": ("retinject.commands.sim", "run the embedded-default simulated insertion; --json prints the summary"),
    "bench": ("retinject.commands.bench", "real-time figures of the whole daemon in simulation, with the machine's floor"),
    "ctl": ("retinject.commands.ctl", "operator commands to a running daemon: start|pause|resume|stop|retract|estop|status"),
    "simulate": ("retinject.commands.simulate", "write a recorded simulated insertion (images, labels, ground truth)"),
    "analyze": ("retinject.commands.analyze", "geometry (and segmentation) of one B5 volume (.npy)"),
    "drive-sim": ("retinject.commands.drive_sim", "simulated CiA 402 drives on a CAN bus"),
    "report": ("retinject.commands.report", "plots and an HTML page of a recorded run (MCAP)"),
    "view-export": ("retinject.commands.view_export", "a recorded run in the live view's Foxglove channels (MCAP)"),
    "experiment": ("retinject.commands.experiment", "the paper's protocols and the fault suite: accuracy|targeting|faults"),
    "train": ("retinject.commands.train", "train the segmenter on simulated (or Supervisely) data (needs the [train] extra)"),
    "warmup": ("retinject.commands.warmup", "compile every Numba kernel of the daemon ahead of time (first start after an install or update)"),
    "config": ("retinject.commands.config", "validate a configuration file, print the effective values or the key table"),
}


def version() -> str:
    """The installed distribution's version (the source tree's pyproject version when not installed)."""
    try:
        from importlib.metadata import PackageNotFoundError
        from importlib.metadata import version as dist_version

        return dist_version("retinject")
    except PackageNotFoundError:
        import tomllib
        from pathlib import Path

        try:
            return tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]["version"]
        except (OSError, KeyError, ValueError):
            return "unknown"


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line on stderr (the project's error convention), status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="retinject", description="Autonomous subretinal injection under iOCT guidance.")
    p.add_argument("--version", action="version", version=f"retinject {version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name, (mod, helptext) in COMMANDS.items():
        sp = sub.add_parser(name, help=helptext, description=helptext)
        sp.set_defaults(_module=mod)
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name == mod:
                sp.set_defaults(_missing=True)
                continue
            raise
        m.add_arguments(sp)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        return _main(argv)
    except BrokenPipeError:
        # the reader closed the pipe (| head): no traceback, and no second error when Python flushes stdout at exit
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 141


def _main(argv: list[str]) -> int:
    from retinject.config import ConfigError
    from retinject.vocab.errors import UserError
    from retinject.vocab.scan import ScanError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help / --version (0) or a usage error (2), already printed by argparse
        sys.stdout.flush()
        return int(e.code or 0) if not isinstance(e.code, str) else 2
    if not args.command:
        parser.print_help()
        return 2
    if getattr(args, "_missing", False):
        print(f"retinject: command {args.command!r} is not available in this build", file=sys.stderr)
        return 2
    try:
        rc = int(importlib.import_module(args._module).run(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, inside the BrokenPipeError handling of main()
        return rc
    except (ConfigError, UserError, ScanError) as e:
        if os.environ.get("RETINJECT_DEBUG"):
            raise
        print(f"retinject {args.command}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"retinject {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
