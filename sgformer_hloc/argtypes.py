"""Argparse types of the jobs' numeric options: each checks its value where it is parsed and names
the valid range, which the option's ``--help`` repeats (:func:`range_help`).

``type=positive_int`` (1, 2, ...), ``type=nonnegative_int`` (0, 1, ...), ``type=int_in(lo, hi)``
and ``type=finite_float_in(lo, hi, ...)`` (nan and inf refused; open or closed ends). A bad value
is an :class:`argparse.ArgumentTypeError`: argparse prints ``argument --x: ...`` and exits 2.
Imports nothing of the package, so every job (the training-data tools too) can take it.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def int_in(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """An integer in ``[lo, hi]`` (``hi`` None: no upper bound)."""
    def parse(text: str) -> int:
        v = _int(text)
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{v} is out of range: needs {_int_range(lo, hi)}")
        return v
    parse.__name__ = "integer"
    parse.range = _int_range(lo, hi)  # type: ignore[attr-defined]
    return parse


def _int_range(lo: int, hi: int | None) -> str:
    return f"an integer >= {lo}" if hi is None else f"an integer in {lo}..{hi}"


positive_int = int_in(1)
nonnegative_int = int_in(0)


def finite_float_in(lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False,
                    hi_open: bool = False) -> Callable[[str], float]:
    """A finite float between ``lo`` and ``hi`` (ends included unless ``*_open``); nan, inf and
    text refused."""
    rng = _float_range(lo, hi, lo_open, hi_open)

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(v) or v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi):
            raise argparse.ArgumentTypeError(f"{text} is out of range: needs {rng}")
        return v
    parse.__name__ = "number"
    parse.range = rng  # type: ignore[attr-defined]
    return parse


def _float_range(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    if math.isinf(lo) and math.isinf(hi):
        return "a finite number"
    if math.isinf(hi):
        return f"a finite number {'>' if lo_open else '>='} {lo:g}"
    if math.isinf(lo):
        return f"a finite number {'<' if hi_open else '<='} {hi:g}"
    return f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


positive_float = finite_float_in(0.0, lo_open=True)
nonnegative_float = finite_float_in(0.0)
unit_interval = finite_float_in(0.0, 1.0)
angle_degrees = finite_float_in(0.0, 180.0, hi_open=True)


def range_help(kind: Callable[[str], object], text: str) -> str:
    """``text`` with the valid range of the type ``kind`` appended: ``"... (a number in [0, 1])"``."""
    return f"{text}; {kind.range}"  # type: ignore[attr-defined]
