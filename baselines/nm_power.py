"""NM-p*, the best power-law schedule under a cap: ``qdot* = k sgn(det J) |det J|^(1-p)``.

For each exponent ``p`` the gain ``k`` is calibrated so that the episode's capped metric
(peak joint torque by default) equals the cap (:func:`nm_gym.baselines.calibrate.calibrate_nm_power`:
the metric grows monotonically with ``k`` at a fixed ``p``); the distance of that
calibrated episode is then a function of ``p`` alone, ``D(p)``, with ``D(0)`` = NM under
the cap (NM-3 for CS-1's peak torque) and ``D(1)`` = CS under the cap (CS-1 itself).

The search for ``p* = argmax D(p)`` on [0, 1] (:func:`best_power_law`, for any rule that
gives ``k`` at a ``p``): a uniform grid of ``grid_points`` values (endpoints included), then
bounded Brent (:func:`scipy.optimize.minimize_scalar`, ``method="bounded"``) on ``-D`` in the
bracket between the best grid point's neighbours, to ``xatol``, within an optional budget of
episodes. Each evaluation of ``D`` is one calibration (about 4-8 episodes). The best of every
evaluated ``p`` is returned (grid, Brent or given), so the result never falls below the
grid's best even if ``D`` is not unimodal. :func:`best_nm_power` calibrates ``k`` to the cap
in one env; ``nm_gym.baselines.references`` holds it under a task's cap and limits.
"""

from __future__ import annotations

import math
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
from nm_gym.benchmarks import STUDY_CS_RATE_RAD_S
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.policies import ConstantSpeed
from nm_gym.rollout import EpisodeMetrics, make_env, rollout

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


@dataclass(frozen=True)
class PowerLawPoint:
    """One evaluated exponent: its gain and episode, or none (no gain meets the rule there).

    Attributes:
        k: the gain at this ``p`` ((rad/s) / m^(3 (1 - p))), or ``None``.
        metrics: the episode at ``(k, p)``, or ``None``.
        n_episodes: episodes the evaluation ran.
        info: anything else the rule reports (e.g. what limited ``k``).
    """

    k: float | None
    metrics: EpisodeMetrics | None
    n_episodes: int = 0
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def distance_m(self) -> float:
        """The episode's distance (Metres); ``-inf`` without one (never the best)."""
        return -math.inf if self.metrics is None else self.metrics.distance_m


@dataclass(frozen=True)
class PowerLawSearch:
    """The result of :func:`best_power_law`.

    Attributes:
        p: the best exponent found (``nan`` if no ``p`` had a gain).
        best: its point.
        tried: ``p -> point`` for every evaluated (or given) ``p``.
        n_episodes: episodes run by the search (the given points' not counted).
        budget_spent: the search stopped because ``max_episodes`` ran out.
    """

    p: float
    best: PowerLawPoint
    tried: dict[float, PowerLawPoint]
    n_episodes: int
    budget_spent: bool


class _BudgetSpent(Exception):
    """Raised inside Brent's objective to stop the search when its episodes ran out."""


def best_power_law(
    evaluate: Callable[[float], PowerLawPoint],
    *,
    grid_points: int = DEFAULT_GRID_POINTS,
    xatol: float = DEFAULT_XATOL,
    max_episodes: int | None = None,
    known: Mapping[float, PowerLawPoint] | None = None,
) -> PowerLawSearch:
    """The exponent ``p`` in [0, 1] whose point ``evaluate(p)`` travels farthest (module docstring).

    Args:
        evaluate: the rule's gain and episode at ``p`` (e.g. calibrated under a cap).
        grid_points: grid values of ``p`` before Brent (>= 3, endpoints included).
        xatol: Brent's absolute tolerance on ``p`` (in (0, 1)).
        max_episodes: no new ``p`` is evaluated once the search has run this many episodes
            (``None``: no budget); the grid comes first.
        known: points already evaluated (``p -> point``), used instead of evaluating them.

    Raises:
        NmGymError: bad arguments.
    """
    if isinstance(grid_points, bool) or not isinstance(grid_points, int) or grid_points < 3:
        raise NmGymError(f"grid_points must be an integer >= 3, got {grid_points!r}")
    if not (isinstance(xatol, (int, float)) and 0.0 < xatol < 1.0):
        raise NmGymError(f"xatol must be a number in (0, 1), got {xatol!r}")
    if max_episodes is not None and (isinstance(max_episodes, bool) or not isinstance(max_episodes, int) or max_episodes < 1):
        raise NmGymError(f"max_episodes must be None or a positive integer, got {max_episodes!r}")
    trials: dict[float, PowerLawPoint] = {}
    for p, point in (known or {}).items():
        if not (0.0 <= float(p) <= 1.0 and isinstance(point, PowerLawPoint)):
            raise NmGymError(f"known must map p in [0, 1] to a PowerLawPoint, got {p!r}: {point!r}")
        trials[float(p)] = point
    n_episodes = 0

    def distance_at(p: float) -> float:
        nonlocal n_episodes
        p = float(min(max(p, 0.0), 1.0))
        if p not in trials:
            if max_episodes is not None and n_episodes >= max_episodes:
                raise _BudgetSpent
            trials[p] = evaluate(p)
            n_episodes += trials[p].n_episodes
        return trials[p].distance_m

    spent = False
    grid = np.linspace(0.0, 1.0, grid_points)
    try:
        distances = [distance_at(p) for p in grid]
        best = int(np.argmax(distances))
        lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, grid_points - 1)]
        # -D is finite for Brent: a p without a gain counts as no distance at all.
        minimize_scalar(
            lambda p: -max(distance_at(p), 0.0), bounds=(lo, hi), method="bounded", options={"xatol": xatol}
        )
    except _BudgetSpent:
        spent = True
    p_best = max(trials, key=lambda q: trials[q].distance_m)
    if trials[p_best].metrics is None:
        p_best = math.nan
    best_point = trials[p_best] if not math.isnan(p_best) else PowerLawPoint(None, None)
    return PowerLawSearch(p_best, best_point, trials, n_episodes, spent)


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

    Each ``p``'s ``k`` is calibrated so that the ``match`` metric equals ``cap`` within
    ``tolerance`` (either side) in one env (:func:`best_power_law` searches ``p``).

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
    seeds: dict[float, PowerLawPoint] = {}
    for p, (k, metrics) in (known or {}).items():
        if not (0.0 <= float(p) <= 1.0 and float(k) > 0.0):
            raise NmGymError(f"known must map p in [0, 1] to (k > 0, metrics), got {p!r}: {k!r}")
        seeds[float(p)] = PowerLawPoint(float(k), metrics)
    env = make_env(env_kwargs)
    try:
        n_reference = 0
        if cap is None:
            reference = rollout(env, ConstantSpeed.from_env(env, STUDY_CS_RATE_RAD_S)).metrics
            cap = float(getattr(reference, MATCH_METRICS[match]))
            n_reference = 1
        elif isinstance(cap, bool) or not isinstance(cap, (int, float)) or not (np.isfinite(cap) and cap > 0.0):
            raise NmGymError(f"cap must be a positive finite number, got {cap!r}")
        target = float(cap)
        done: dict[float, PowerLawPoint] = dict(seeds)

        def evaluate(p: float) -> PowerLawPoint:
            # Start from the nearest p calibrated so far, rescaled to the same start rate.
            guess = initial_k_guess(env, STUDY_CS_RATE_RAD_S, p)
            calibrated = {q: pt for q, pt in done.items() if pt.k is not None}
            if calibrated:
                near = min(calibrated, key=lambda q: abs(q - p))
                guess *= float(calibrated[near].k) / initial_k_guess(env, STUDY_CS_RATE_RAD_S, near)  # type: ignore[arg-type]
            cal = calibrate_nm_power(env, p, match, target, k_guess=guess, tolerance=tolerance)
            if progress is not None:
                progress(
                    f"  p = {p:.4f}: k = {cal.b:.6g}, distance {cal.metrics.distance_m:.4f} m "
                    f"({MATCH_METRICS[match]} {cal.achieved:.6g}, {cal.n_runs} runs)"
                )
            done[p] = PowerLawPoint(cal.b, cal.metrics, cal.n_runs)
            return done[p]

        search = best_power_law(evaluate, grid_points=grid_points, xatol=xatol, known=seeds)
    finally:
        env.close()
    best = search.best
    if best.k is None or best.metrics is None:
        raise NmGymError("no p was calibrated")  # never: every evaluation raises or calibrates
    tried = {q: (float(pt.k), pt.distance_m) for q, pt in search.tried.items() if pt.k is not None}
    return NmPowerResult(search.p, best.k, best.metrics, match, target, tried, search.n_episodes + n_reference)
