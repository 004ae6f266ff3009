"""Argument validators (kornia's ``KORNIA_CHECK`` style): each returns the checked value or raises a ValueError
that names the argument and what was expected.  The package's one home for the checks of plain numbers and
choices; imports nothing of posematcher (only NumPy), so every layer may use it.

``bool`` is never a number here (``True`` is an ``int`` in Python, but a flag passed where a count is expected is a
bug): ``check_int(True, "n")`` raises.

Example:
    >>> check_int(3, "views", min=1)
    3
    >>> check_real(0.5, "ratio", min=0, max=1, max_open=True)
    0.5
    >>> check_choice("3d", "refine", ("3d", "2d", "none"))
    '3d'
"""
from __future__ import annotations

import math
import numbers
from typing import Any, Sequence

import numpy as np

__all__ = ["check_int", "check_real", "check_choice", "check_bool"]


def _bounds(min: float | None, max: float | None, min_open: bool, max_open: bool) -> str:
    lo = "" if min is None else (f"> {min}" if min_open else f">= {min}")
    hi = "" if max is None else (f"< {max}" if max_open else f"<= {max}")
    return " and ".join(s for s in (lo, hi) if s)


def _in_bounds(v: float, min, max, min_open: bool, max_open: bool) -> bool:
    if min is not None and (v <= min if min_open else v < min):
        return False
    return not (max is not None and (v >= max if max_open else v > max))


def check_int(value: Any, name: str, *, min: int | None = None, max: int | None = None, note: str = "") -> int:
    """``value`` as an int if it is an integer (not a bool) within ``[min, max]``; ``note`` says what a special
    value means, e.g. ``"0: off"``."""
    ok = isinstance(value, numbers.Integral) and not isinstance(value, bool) and not isinstance(value, np.bool_)
    if not ok or not _in_bounds(int(value), min, max, False, False):
        b = _bounds(min, max, False, False)
        raise ValueError(f"{name}: expected an int{' ' + b if b else ''}{f' ({note})' if note else ''}, "
                         f"got {value!r}")
    return int(value)


def check_real(value: Any, name: str, *, min: float | None = None, max: float | None = None,
               min_open: bool = False, max_open: bool = False, note: str = "") -> float:
    """``value`` as a float if it is a finite real number (not a bool) within the bounds (closed unless
    ``min_open`` / ``max_open``)."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and not isinstance(value, np.bool_)
    if not ok or not math.isfinite(float(value)) or not _in_bounds(float(value), min, max, min_open, max_open):
        b = _bounds(min, max, min_open, max_open)
        raise ValueError(f"{name}: expected a finite number{' ' + b if b else ''}{f' ({note})' if note else ''}, "
                         f"got {value!r}")
    return float(value)


def check_choice(value: Any, name: str, choices: Sequence[Any]) -> Any:
    """``value`` if it is one of ``choices``."""
    if isinstance(value, (list, dict, set)) or value not in tuple(choices):
        raise ValueError(f"{name}: expected one of {tuple(choices)}, got {value!r}")
    return value


def check_bool(value: Any, name: str) -> bool:
    """``value`` if it is a bool."""
    if not isinstance(value, bool):
        raise ValueError(f"{name}: expected True or False, got {value!r}")
    return value
