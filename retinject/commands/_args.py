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
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise argparse.ArgumentTypeError(f"{text!r}: must be {'>' if lo_open else '>='} {lo:g}"
                                             + (f" and <= {hi:g}" if hi is not None else ""))
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{text!r}: must be <= {hi:g}" + (f" and >= {lo:g}" if lo is not None else ""))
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
