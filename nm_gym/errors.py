"""Project exceptions: bad input raises these, with the offending value in the message."""

from __future__ import annotations

import math


class NmGymError(ValueError):
    """An invalid argument or state, raised instead of a bare ``assert``.

    Subclasses ``ValueError`` so callers that already catch ``ValueError`` keep working.
    """


class UnreachablePathError(NmGymError):
    """The requested path leaves the arm's reachable workspace or joint limits."""


def check_finite(name: str, value: object) -> float:
    """``value`` as a float, or :class:`NmGymError` naming ``name`` and the value."""
    try:
        out = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise NmGymError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(out):
        raise NmGymError(f"{name} must be finite, got {value!r}")
    return out


def check_positive(name: str, value: object) -> float:
    """``value`` as a float > 0, or :class:`NmGymError`."""
    out = check_finite(name, value)
    if out <= 0.0:
        raise NmGymError(f"{name} must be > 0, got {value!r}")
    return out


def check_non_negative(name: str, value: object) -> float:
    """``value`` as a float >= 0, or :class:`NmGymError`."""
    out = check_finite(name, value)
    if out < 0.0:
        raise NmGymError(f"{name} must be >= 0, got {value!r}")
    return out
