"""Project exceptions and the argument checks that raise them, with the offending value in the message."""

from __future__ import annotations

import argparse
import math
import numbers
from collections.abc import Callable

import numpy as np


class NmGymError(ValueError):
    """An invalid argument or state, raised instead of a bare ``assert``.

    Subclasses ``ValueError`` so callers that already catch ``ValueError`` keep working.
    """


class UnreachablePathError(NmGymError):
    """The requested path leaves the arm's reachable workspace or joint limits."""


def _is_real(value: object) -> bool:
    """A real number: int, float, a numpy number or a 0-d numeric array; not a bool or a string."""
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, np.ndarray):
        return value.ndim == 0 and value.dtype.kind in "iuf"
    return isinstance(value, (numbers.Real, np.integer, np.floating))


def check_finite(name: str, value: object) -> float:
    """``value`` as a finite float, or :class:`NmGymError` naming ``name`` and the value.

    Bools, strings and other non-numbers are refused (``float("0.5")`` would pass them).
    """
    if not _is_real(value):
        raise NmGymError(f"{name} must be a real number, got {value!r} ({type(value).__name__})")
    out = float(value)  # type: ignore[arg-type]
    if not math.isfinite(out):
        raise NmGymError(f"{name} must be finite, got {value!r}")
    return out


def check_positive(name: str, value: object) -> float:
    """``value`` as a finite float > 0, or :class:`NmGymError`."""
    out = check_finite(name, value)
    if out <= 0.0:
        raise NmGymError(f"{name} must be > 0, got {value!r}")
    return out


def check_non_negative(name: str, value: object) -> float:
    """``value`` as a finite float >= 0, or :class:`NmGymError`."""
    out = check_finite(name, value)
    if out < 0.0:
        raise NmGymError(f"{name} must be >= 0, got {value!r}")
    return out


def check_bool(name: str, value: object) -> bool:
    """``value`` if it is a ``bool`` (or numpy bool), else :class:`NmGymError`."""
    if not isinstance(value, (bool, np.bool_)):
        raise NmGymError(f"{name} must be a bool, got {value!r} ({type(value).__name__})")
    return bool(value)


def check_int_in(name: str, value: object, lo: int, hi: int) -> int:
    """``value`` as an int in ``[lo, hi]`` (ints and numpy integers only), else :class:`NmGymError`."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not lo <= int(value) <= hi:
        raise NmGymError(f"{name} must be an integer in [{lo}, {hi}], got {value!r} ({type(value).__name__})")
    return int(value)


def int_argument(name: str, lo: int, hi: int) -> Callable[[str], int]:
    """An argparse ``type`` for the option ``name``: an integer in ``[lo, hi]``, else argparse's error naming the value."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{name} must lie in [{lo}, {hi}], got {value}")
        return value

    return parse
