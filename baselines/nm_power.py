"""NM-p*, the best power-law schedule under a cap: ``qdot* = k sgn(det J) |det J|^(1-p)``.

For each exponent ``p`` the gain ``k`` is calibrated so that the episode's capped metric
(peak joint torque by default) equals the cap (:func:`nm_gym.baselines.calibrate.calibrate_nm_power`:
the metric grows monotonically with ``k`` at a fixed ``p``); the distance of that
calibrated episode is then a function of ``p`` alone, ``D(p)``, with ``D(0)`` = NM under
the cap (NM-3 for CS-1's peak torque) and ``D(1)`` = CS under the cap (CS-1 itself).

The search for ``p* = argmax D(p)`` on [0, 1]: a uniform grid of ``grid_points`` values
(endpoints included), then bounded Brent (:func:`scipy.optimize.minimize_scalar`,
``method="bounded"``) on ``-D`` in the bracket between the best grid point's neighbours,
to ``xatol``. Each evaluation of ``D`` is one calibration (about 4-8 episodes). The best
of every evaluated ``p`` is returned (grid or Brent), so the result never falls below the
grid's best even if ``D`` is not unimodal.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import minimize_scalar

from nm_gym.baselines.calibrate import (
    DEFAULT_TOLERANCE,
    MATCH_METRICS,
    calibrate_nm_power,
    initial_k_guess,
)
from nm_gym.policies import ConstantSpeed
from nm_gym.rollout import EpisodeMetrics, make_env, rollout
from nm_gym.baselines.study import STUDY_CS_RATE_RAD_S
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams

DEFAULT_GRID_POINTS = 5
# Brent's tolerance on p: D(p) is flat at its maximum, so 0.01 in p costs well under 0.1 % of distance.
DEFAULT_XATOL = 0.01


@dataclass(frozen=True)
class NmPowerResult:
    """The best NM-p under a cap, and every ``p`` tried.

    Attributes:
        p: the best exponent found, in [0, 1].
        k: its calibrated gain ((rad/s) / m^(3 (1 - p))).
        metrics: the episode at ``(k, p)``.
        match: the capped metric (a key of :data:`MATCH_METRICS`).
        cap: the cap on it (N m, rad/s or m).
        tried: ``p -> (k, distance_m)`` for every evaluated ``p``.
        n_episodes: episodes run here (calibrations and the reference, if any; not the
            ``known`` ones).
    """

    p: float
    k: float
    metrics: EpisodeMetrics
    match: str
    cap: float
    tried: dict[float, tuple[float, float]] = field(default_factory=dict)
    n_episodes: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: ``p``, ``k``, the cap, the episode metrics and the trials."""
        return {
            "p": self.p,
            "k": self.k,
            "match": self.match,
            "cap": self.cap,
            **self.metrics.to_dict(),
            "tried": [{"p": p, "k": k, "distance_m": d} for p, (k, d) in sorted(self.tried.items())],
            "n_episodes": self.n_episodes,
        }


def best_nm_power(
    env_kwargs: Mapping[str, Any] | EnvParams | None = None,
    cap: float | None = None,
    *,
    match: str = "peak-torque",
    grid_points: int = DEFAULT_GRID_POINTS,
    xatol: float = DEFAULT_XATOL,
    tolerance: float = DEFAULT_TOLERANCE,
    known: Mapping[float, tuple[float, EpisodeMetrics]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> NmPowerResult:
    """NM-p*: the exponent ``p`` in [0, 1] whose calibrated NM-p travels farthest under ``cap``.

    Args:
        env_kwargs: env keyword arguments or an ``EnvParams`` (``None``: the study's settings).
        cap: the cap on the ``match`` metric (N m for peak torque); ``None``: CS-1's value
            of it in this env (CS at :data:`STUDY_CS_RATE_RAD_S`, one extra episode).
        match: the capped metric, a key of :data:`MATCH_METRICS`; ``"distance"`` makes no
            sense here (it is what is maximised) and is refused.
        grid_points: grid values of ``p`` before Brent (>= 3, endpoints included).
        xatol: Brent's absolute tolerance on ``p`` (> 0).
        tolerance: relative tolerance of each calibration on the cap.
        known: calibrations already run in this env under this cap, ``p -> (k, metrics)``
            (e.g. ``{0.0: (b of NM-3, its metrics), 1.0: (CS-1's rate, its metrics)}``):
            used instead of calibrating those ``p`` again.
        progress: called with one line per evaluated ``p`` calibrated here.

    Returns:
        ``(p*, k*, metrics)`` and the trials (:class:`NmPowerResult`).

    Raises:
        NmGymError: bad arguments or env kwargs; ``CalibrationError`` if a calibration fails.
    """
    if match not in MATCH_METRICS or match == "distance":
        raise NmGymError(f"match must be one of {sorted(set(MATCH_METRICS) - {'distance'})}, got {match!r}")
    if isinstance(grid_points, bool) or not isinstance(grid_points, int) or grid_points < 3:
        raise NmGymError(f"grid_points must be an integer >= 3, got {grid_points!r}")
    if not (isinstance(xatol, (int, float)) and 0.0 < xatol < 1.0):
        raise NmGymError(f"xatol must be a number in (0, 1), got {xatol!r}")
    env = make_env(env_kwargs)
    try:
        n_episodes = 0
        if cap is None:
            reference = rollout(env, ConstantSpeed.from_env(env, STUDY_CS_RATE_RAD_S)).metrics
            cap = float(getattr(reference, MATCH_METRICS[match]))
            n_episodes += 1
        elif isinstance(cap, bool) or not isinstance(cap, (int, float)) or not (np.isfinite(cap) and cap > 0.0):
            raise NmGymError(f"cap must be a positive finite number, got {cap!r}")
        cap = float(cap)
        # p -> (k, metrics): the calibrations so far, seeded with those the caller knows.
        trials: dict[float, tuple[float, EpisodeMetrics]] = {}
        for p, (k, metrics) in (known or {}).items():
            if not (0.0 <= float(p) <= 1.0 and float(k) > 0.0):
                raise NmGymError(f"known must map p in [0, 1] to (k > 0, metrics), got {p!r}: {k!r}")
            trials[float(p)] = (float(k), metrics)

        def distance_at(p: float) -> float:
            nonlocal n_episodes
            p = float(min(max(p, 0.0), 1.0))
            if p not in trials:
                # Start from the nearest p calibrated so far, rescaled to the same start rate.
                guess = initial_k_guess(env, STUDY_CS_RATE_RAD_S, p)
                if trials:
                    near = min(trials, key=lambda q: abs(q - p))
                    guess *= trials[near][0] / initial_k_guess(env, STUDY_CS_RATE_RAD_S, near)
                cal = calibrate_nm_power(env, p, match, cap, k_guess=guess, tolerance=tolerance)
                trials[p] = (cal.b, cal.metrics)
                n_episodes += cal.n_runs
                if progress is not None:
                    progress(
                        f"  p = {p:.4f}: k = {cal.b:.6g}, distance {cal.metrics.distance_m:.4f} m "
                        f"({MATCH_METRICS[match]} {cal.achieved:.6g}, {cal.n_runs} runs)"
                    )
            return trials[p][1].distance_m

        grid = np.linspace(0.0, 1.0, grid_points)
        best = int(np.argmax([distance_at(p) for p in grid]))
        lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, grid_points - 1)]
        minimize_scalar(lambda p: -distance_at(p), bounds=(lo, hi), method="bounded", options={"xatol": xatol})
        p_best = max(trials, key=lambda q: trials[q][1].distance_m)
        k_best, metrics = trials[p_best]
        tried = {p: (k, m.distance_m) for p, (k, m) in trials.items()}
        return NmPowerResult(p_best, k_best, metrics, match, cap, tried, n_episodes)
    finally:
        env.close()
