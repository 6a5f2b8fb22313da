"""Argument types shared by the subcommands: numbers that are finite and in range, non-empty strings.

argparse turns an ``ArgumentTypeError`` into one line on stderr and exit status 2 (never a traceback), and the
value never reaches code that would choke on it (``nan`` that compares false with every bound, ``1e300``
seconds that overflow a timer, an empty ``--channel`` that would fall back to the live default bus).
"""
from __future__ import annotations

import argparse
import math


def number(kind: type = float, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    """An argparse ``type``: ``kind`` (int or float), finite, within [lo, hi] (``lo_open``: lo excluded)."""

    def parse(text: str):
        try:
            v = kind(text)
        except (TypeError, ValueError):
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if kind is float and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
        if (lo is not None and (v < lo or (lo_open and v == lo))) or (hi is not None and v > hi):
            if lo is not None and hi is not None:
                rng = f"between {lo:g} and {hi:g}" + (f" ({lo:g} excluded)" if lo_open else "")
            elif lo is not None:
                rng = f"{'>' if lo_open else '>='} {lo:g}"
            else:
                rng = f"<= {hi:g}"
            raise argparse.ArgumentTypeError(f"{text!r}: must be {rng}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def nonempty(what: str = "value"):
    """An argparse ``type``: a string that is not empty or blank (an empty path or channel is a mistake)."""

    def parse(text: str) -> str:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"empty {what}")
        return text

    parse.__name__ = "str"
    return parse
