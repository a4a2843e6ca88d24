"""Project exceptions: bad input raises these, with the offending value in the message."""

from __future__ import annotations


class NmGymError(ValueError):
    """An invalid argument or state, raised instead of a bare ``assert``.

    Subclasses ``ValueError`` so callers that already catch ``ValueError`` keep working.
    """


class UnreachablePathError(NmGymError):
    """The requested path leaves the arm's reachable workspace or joint limits."""
