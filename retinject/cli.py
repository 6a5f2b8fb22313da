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

# name -> module (its ``HELP`` is the one-line help). Order is the order of ``retinject --help``.
COMMANDS: dict[str, str] = {
    "run": "retinject.commands.run",
    "sim": "retinject.commands.sim",
    "bench": "retinject.commands.bench",
    "ctl": "retinject.commands.ctl",
    "simulate": "retinject.commands.simulate",
    "analyze": "retinject.commands.analyze",
    "drive-sim": "retinject.commands.drive_sim",
    "report": "retinject.commands.report",
    "view-export": "retinject.commands.view_export",
    "experiment": "retinject.commands.experiment",
    "train": "retinject.commands.train",
    "warmup": "retinject.commands.warmup",
    "record": "retinject.commands.record",
    "leica-sim": "retinject.commands.leica_sim",
    "import-reference": "retinject.commands.import_reference",
    "config": "retinject.commands.config",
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
    for name, mod in COMMANDS.items():
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name != mod:
                raise
            sub.add_parser(name, help="(not available in this build)").set_defaults(_module=mod, _missing=True)
            continue
        sp = sub.add_parser(name, help=m.HELP, description=m.HELP)
        sp.set_defaults(_module=mod)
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
