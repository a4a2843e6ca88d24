"""The study's start/stop protocol: a quintic blend from and to rest."""

from __future__ import annotations


def quintic_ramp(time_s: float, duration_s: float, ramp_time_s: float) -> tuple[float, float]:
    """Speed factor ``rho(t)`` in [0, 1] and its rate ``d rho / dt`` (1/s).

    ``rho`` rises from 0 to 1 over the first ``ramp_time_s`` seconds with the quintic
    ``10 u^3 - 15 u^4 + 6 u^5`` (zero slope and curvature at both ends), stays 1, and
    falls back to 0 over the last ``ramp_time_s`` seconds. A quintic ramp covers half
    the distance the full speed would over the same time. ``ramp_time_s = 0`` gives
    ``rho = 1`` throughout.
    """
    if ramp_time_s <= 0.0:
        return 1.0, 0.0
    if time_s < ramp_time_s:
        u, sign = max(time_s, 0.0) / ramp_time_s, 1.0
    elif time_s > duration_s - ramp_time_s:
        u, sign = max(duration_s - time_s, 0.0) / ramp_time_s, -1.0
    else:
        return 1.0, 0.0
    u2 = u * u
    return u2 * u * (10.0 - 15.0 * u + 6.0 * u2), sign * 30.0 * u2 * (1.0 - u) * (1.0 - u) / ramp_time_s
