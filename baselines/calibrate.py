"""Calibrate the natural-motion gain ``b`` so that NM matches a target metric (NM-1/2/3).

Distance, peak joint speed and peak joint torque all grow monotonically with ``b``
(``qdot* = b det J`` scales every rate), and so with NM-p's ``k`` at a fixed ``p``
(:func:`calibrate_nm_power`); :func:`calibrate_gain` calibrates any such one-gain family
in an env, and :func:`match_gain`, the one root finder under it, any measurement that
grows with a gain (e.g. a physics mode's gravity-removed torque,
:mod:`nm_gym.baselines.physics_modes`). The gain is found by a bracketing root finder
on ``metric(b) / target - 1``: the bracket grows geometrically from a first guess until
the sign changes, then :func:`scipy.optimize.brentq` closes it. The achieved metric is
re-checked against the target; a miss raises :class:`CalibrationError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import gymnasium as gym
from scipy.optimize import brentq

from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CS_RATE_RAD_S
from nm_gym.errors import NmGymError, check_finite
from nm_gym.policies import ConstantSpeed, NaturalMotion, NaturalMotionPower
from nm_gym.rollout import EpisodeMetrics, Policy, make_env, rollout

# --match name -> EpisodeMetrics field (the study's NM-1, NM-2, NM-3).
MATCH_METRICS: dict[str, str] = {
    "distance": "distance_m",
    "peak-speed": "peak_joint_speed_rad_s",
    "peak-torque": "peak_joint_torque_nm",
}
# The study's criterion for "same as CS-1" (relative).
DEFAULT_TOLERANCE = 0.002
# A first guess for b ((rad/s)/m^3) when the caller has none: 0.1 rad/s at det J = 0.01 m^3.
DEFAULT_B_GUESS = 10.0
# brentq's tolerance on b, as a fraction of the metric tolerance. The metrics grow at
# most about as b^2 (torque at high speed), so an error of tol/20 in b costs at most
# ~tol/10 in the metric.
_B_RTOL_FRACTION = 0.05
_MAX_REFINEMENTS = 3


R = TypeVar("R")


class CalibrationError(NmGymError):
    """No ``b`` reaches the target metric within the tolerance (e.g. only past a limit)."""


@dataclass(frozen=True)
class Calibration:
    """Result of :func:`calibrate_nm`.

    Attributes:
        match: which metric was matched (a key of :data:`MATCH_METRICS`).
        target: the target value of that metric (its unit: m, rad/s or N m).
        b: the calibrated gain: NM's ``b`` ((rad/s)/m^3), or NM-p's ``k`` from
            :func:`calibrate_nm_power`.
        metrics: the episode metrics at ``b``.
        n_runs: episodes run (bracketing, root finding and checks).
    """

    match: str
    target: float
    b: float
    metrics: EpisodeMetrics
    n_runs: int

    @property
    def achieved(self) -> float:
        """The matched metric at ``b``."""
        return float(getattr(self.metrics, MATCH_METRICS[self.match]))

    @property
    def relative_error(self) -> float:
        """``achieved / target - 1``."""
        return self.achieved / self.target - 1.0


def _number_above(name: str, value: Any, low: float) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError) as exc:
        raise NmGymError(f"{name} must be a number > {low}, got {value!r}") from exc
    if not (math.isfinite(out) and out > low):
        raise NmGymError(f"{name} must be a finite number > {low}, got {value!r}")
    return out


def initial_b_guess(env: gym.Env, rate_rad_s: float) -> float:
    """The ``b`` whose NM starts at CS's rate: ``rate / det J`` at the reset pose ((rad/s)/m^3).

    A first guess for calibrating against a CS run at ``rate_rad_s``; det J is read
    from the reset observation, as the policy would.

    Raises:
        NmGymError: det J at reset is zero or the rate is not positive.
    """
    obs, _ = env.reset()
    det_j = float(NaturalMotion.det_j_m3(obs)[0])
    if not (det_j != 0.0 and math.isfinite(det_j)) or not rate_rad_s > 0.0:
        raise NmGymError(f"no first guess for b from rate {rate_rad_s!r} rad/s and det J {det_j!r} m^3")
    return abs(rate_rad_s / det_j)


def next_study_b_guess(
    case: str,
    reference: Mapping[str, Any],
    calibrated: Mapping[str, tuple[float, Mapping[str, Any]]],
    torque_key: str = "peak_joint_torque_nm",
) -> float:
    """A first guess of ``b`` ((rad/s)/m^3) for NM-2 or NM-3 from the NM cases calibrated before it.

    NM-2 (CS-1's peak joint speed): NM-1's ``b`` scaled by the speed ratio (every joint rate
    scales with ``b``). NM-3 (CS-1's peak torque): the power law ``torque ~ b^p`` through
    NM-1 and NM-2.

    Args:
        case: ``"NM-2"`` or ``"NM-3"``.
        reference: CS-1's figures (``table1.json`` keys).
        calibrated: ``"NM-1"`` (and for NM-3 ``"NM-2"``) -> ``(b, figures)``.
        torque_key: the torque NM-3 matches (a physics mode's gravity-removed peak).

    Raises:
        NmGymError: another case, or the cases it needs are missing.
    """
    needs = {"NM-2": ("NM-1",), "NM-3": ("NM-1", "NM-2")}
    if case not in needs or any(k not in calibrated for k in needs[case]):
        raise NmGymError(f"a guess for {case!r} needs {needs.get(case, 'NM-2 or NM-3')}, calibrated: {sorted(calibrated)}")
    b1, nm1 = calibrated["NM-1"]
    if case == "NM-2":
        return float(b1 * reference["peak_joint_speed_rad_s"] / nm1["peak_joint_speed_rad_s"])
    b2, nm2 = calibrated["NM-2"]
    p = math.log(nm2[torque_key] / nm1[torque_key]) / math.log(b2 / b1)
    return float(b1 * (reference[torque_key] / nm1[torque_key]) ** (1.0 / p))


def calibrate_gain(
    env: gym.Env,
    policy_of: Callable[[float], Policy],
    match: str,
    target: float,
    *,
    gain_guess: float = DEFAULT_B_GUESS,
    tolerance: float = DEFAULT_TOLERANCE,
    growth: float = 1.5,
    max_expansions: int = 40,
    progress: Callable[[str], None] | None = None,
    gain_name: str = "b",
) -> Calibration:
    """Find the gain ``g`` such that ``policy_of(g)``'s ``match`` metric equals ``target``.

    For any policy family whose every rate scales with one gain (NM's ``b``, NM-p's ``k``
    at a fixed ``p``, CS's rate), so that the metric grows monotonically with it. An
    episode that ends on a limit (singular, joint speed/torque/position, tracking error)
    counts as overshooting: limits are crossed only by going faster, i.e. by a larger gain.
    :func:`match_gain` with the episodes of ``policy_of(g)`` in ``env``.

    Args:
        env: the benchmark env (one instance, reused for every run).
        policy_of: the policy at a gain (> 0).
        match: ``"distance"``, ``"peak-speed"`` or ``"peak-torque"``.
        target: target value (m, rad/s or N m), > 0; typically the CS run's metric.
        gain_guess: first gain to try, > 0.
        tolerance: allowed relative miss of the achieved metric.
        growth: factor by which the bracket grows per expansion, > 1.
        max_expansions: give up bracketing after this many expansions.
        progress: called with a one-line message after each run, if given.
        gain_name: the gain's name in messages (``"b"``, ``"k"``).

    Returns:
        The calibrated gain (``Calibration.b``) with its metrics.

    Raises:
        NmGymError: a bad argument (unknown ``match``, non-positive target or guess).
        CalibrationError: the target could not be bracketed or matched.
    """
    if match not in MATCH_METRICS:
        raise NmGymError(f"match must be one of {sorted(MATCH_METRICS)}, got {match!r}")
    field = MATCH_METRICS[match]

    def measure(g: float) -> tuple[float, bool, EpisodeMetrics]:
        m = rollout(env, policy_of(g)).metrics
        return float(getattr(m, field)), m.hit_limit, m

    found = match_gain(
        measure,
        target,
        field,
        gain_guess=gain_guess,
        tolerance=tolerance,
        growth=growth,
        max_expansions=max_expansions,
        progress=progress,
        gain_name=gain_name,
    )
    return Calibration(match, float(target), found.gain, found.result, found.n_runs)


@dataclass(frozen=True)
class GainMatch(Generic[R]):
    """Result of :func:`match_gain`.

    Attributes:
        gain: the gain whose measured value matches the target.
        value: that value.
        result: the measurement's result at ``gain`` (episode metrics, a case's figures, ...).
        n_runs: measurements made (bracketing, root finding and checks).
    """

    gain: float
    value: float
    result: R
    n_runs: int


def match_gain(
    measure: Callable[[float], tuple[float, bool, R]],
    target: float,
    metric: str,
    *,
    gain_guess: float = DEFAULT_B_GUESS,
    tolerance: float = DEFAULT_TOLERANCE,
    growth: float = 1.5,
    max_expansions: int = 40,
    progress: Callable[[str], None] | None = None,
    gain_name: str = "b",
) -> GainMatch[R]:
    """Find the gain whose measured value equals ``target`` within ``tolerance`` (relative): the one routine of every calibration.

    The bracket grows geometrically (by ``growth``) from ``gain_guess`` until the sign of
    ``value / target - 1`` changes, then :func:`scipy.optimize.brentq` closes it (to
    ``tolerance / 20`` relative on the gain) and the value there is checked against the
    target; a miss closes in on the tightest bracket seen and tries again with a finer
    tolerance, up to three times.

    Args:
        measure: the gain (> 0) -> ``(value, hit_limit, result)``; the value grows with the
            gain and a run that hit a limit counts as overshooting.
        target: the target value, > 0.
        metric: the value's name in messages (e.g. ``"distance_m"``).
        gain_guess, tolerance, growth, max_expansions, progress, gain_name: as
            :func:`calibrate_gain`'s.

    Raises:
        NmGymError: a non-positive target, guess or tolerance, or a growth not above 1.
        CalibrationError: the target could not be bracketed or matched.
    """
    target, gain_guess, tolerance, growth = (
        _number_above(name, value, low)
        for name, value, low in (
            ("target", target, 0.0),
            (f"{gain_name}_guess", gain_guess, 0.0),
            ("tolerance", tolerance, 0.0),
            ("growth", growth, 1.0),
        )
    )
    runs: dict[float, tuple[float, bool, R]] = {}

    def measured(g: float) -> tuple[float, bool, R]:
        if g not in runs:
            runs[g] = measure(g)
            if progress is not None:
                value, hit, _ = runs[g]
                note = " (hit a limit)" if hit else ""
                progress(f"  {gain_name} = {g:.6g}: {metric} = {value:.6g}{note}")
        return runs[g]

    def excess(g: float) -> float:
        value, hit, _ = measured(g)
        rel = value / target - 1.0
        return max(rel, 1.0) if hit else rel

    def found(g: float) -> GainMatch[R]:
        value, _, result = runs[g]
        return GainMatch(g, value, result, len(runs))

    # Bracket: grow geometrically away from the guess until the sign changes.
    lo = hi = float(gain_guess)
    f0 = excess(lo)
    if f0 == 0.0:
        return found(lo)
    for _ in range(max_expansions):
        if f0 < 0.0:
            lo, hi = hi, hi * growth
            if excess(hi) >= 0.0:
                break
        else:
            lo, hi = lo / growth, lo
            if excess(lo) <= 0.0:
                break
    else:
        raise CalibrationError(
            f"could not bracket {metric} = {target!r} in {max_expansions} expansions from {gain_name} = {gain_guess!r} "
            f"(last {gain_name} in [{lo:.6g}, {hi:.6g}])"
        )

    rtol = _B_RTOL_FRACTION * tolerance
    for _ in range(_MAX_REFINEMENTS):
        g = float(brentq(excess, lo, hi, xtol=1e-12 * hi, rtol=rtol))
        value, hit, _ = measured(g)
        if abs(value / target - 1.0) <= tolerance and not hit:
            return found(g)
        # Close in on the tightest bracket seen so far and try again with a finer tolerance.
        below = [x for x in runs if x <= g and excess(x) < 0.0]
        above = [x for x in runs if x >= g and excess(x) > 0.0]
        if not below or not above:
            break
        lo, hi, rtol = max(below), min(above), rtol / 10.0
    value, hit, _ = measured(g)
    raise CalibrationError(
        f"cannot match {metric} = {target:.6g} within {tolerance:.2%}: {gain_name} = {g:.6g} gives "
        f"{value:.6g}{' and hits a limit' if hit else ''}"
    )


def calibrate_nm(
    env: gym.Env,
    match: str,
    target: float,
    *,
    b_guess: float = DEFAULT_B_GUESS,
    tolerance: float = DEFAULT_TOLERANCE,
    growth: float = 1.5,
    max_expansions: int = 40,
    progress: Callable[[str], None] | None = None,
) -> Calibration:
    """Find ``b`` such that NM's ``match`` metric equals ``target`` within ``tolerance``.

    :func:`calibrate_gain` with ``NaturalMotion(b)``; see it for the arguments.

    Args:
        env: the benchmark env (one instance, reused for every run).
        match: ``"distance"`` (NM-1), ``"peak-speed"`` (NM-2) or ``"peak-torque"`` (NM-3).
        target: target value (m, rad/s or N m), > 0; typically the CS run's metric.
        b_guess: first ``b`` to try ((rad/s)/m^3), > 0.
        tolerance: allowed relative miss of the achieved metric.
        growth: factor by which the bracket grows per expansion, > 1.
        max_expansions: give up bracketing after this many expansions.
        progress: called with a one-line message after each run, if given.

    Returns:
        The calibrated ``b`` with its metrics.

    Raises:
        NmGymError: a bad argument (unknown ``match``, non-positive target or guess).
        CalibrationError: the target could not be bracketed or matched.
    """
    return calibrate_gain(
        env,
        lambda b: NaturalMotion.from_env(env, b),
        match,
        target,
        gain_guess=b_guess,
        tolerance=tolerance,
        growth=growth,
        max_expansions=max_expansions,
        progress=progress,
        gain_name="b",
    )


def initial_k_guess(env: gym.Env, rate_rad_s: float, p: float) -> float:
    """The ``k`` whose NM-p starts at CS's rate: ``rate / |det J|^(1-p)`` at the reset pose.

    Raises:
        NmGymError: det J at reset is zero, the rate is not positive or ``p`` is outside [0, 1].
    """
    check_finite("p", p)
    if not 0.0 <= p <= 1.0:
        raise NmGymError(f"p must lie in [0, 1], got {p!r}")
    b = initial_b_guess(env, rate_rad_s)  # rate / |det J0|
    det_j = rate_rad_s / b
    return rate_rad_s / det_j ** (1.0 - p)


def calibrate_nm_power(
    env: gym.Env,
    p: float,
    match: str,
    target: float,
    *,
    k_guess: float | None = None,
    tolerance: float = DEFAULT_TOLERANCE,
    progress: Callable[[str], None] | None = None,
) -> Calibration:
    """Find NM-p's ``k`` at a fixed ``p`` such that its ``match`` metric equals ``target``.

    :func:`calibrate_gain` with ``NaturalMotionPower(k, p)`` (every rate scales with ``k``).

    Args:
        env: the benchmark env.
        p: NM-p's exponent in [0, 1].
        match: a key of :data:`MATCH_METRICS`.
        target: target value of that metric (m, rad/s or N m), > 0.
        k_guess: first ``k`` ((rad/s)/m^(3(1-p))); default: NM-p starting at CS-1's rate
            (:func:`initial_k_guess`).
        tolerance: allowed relative miss.
        progress: called with a line after each run.

    Returns:
        The calibration; its ``b`` field holds ``k``.

    Raises:
        NmGymError: bad arguments; ``CalibrationError`` on a miss.
    """
    check_finite("p", p)
    if not 0.0 <= p <= 1.0:
        raise NmGymError(f"p must lie in [0, 1] (0: NM, 1: CS), got {p!r}")
    guess = initial_k_guess(env, STUDY_CS_RATE_RAD_S, p) if k_guess is None else k_guess
    return calibrate_gain(
        env,
        lambda k: NaturalMotionPower.from_env(env, k, p),
        match,
        target,
        gain_guess=guess,
        tolerance=tolerance,
        progress=progress,
        gain_name="k",
    )


def calibrate_nm_gain(
    case: str,
    env_kwargs: Mapping[str, Any] | None = None,
    *,
    cs_rate_rad_s: float = STUDY_CS_RATE_RAD_S,
    tolerance: float = DEFAULT_TOLERANCE,
) -> float:
    """``b`` ((rad/s)/m^3) of the study's case ``"NM-1"``, ``"NM-2"`` or ``"NM-3"`` in a fresh env.

    Runs CS at ``cs_rate_rad_s`` and calibrates NM against it (:func:`calibrate_nm`).

    Args:
        case: the NM case; see :data:`STUDY_CASE_MATCH` for the metric it matches.
        env_kwargs: env keyword arguments (``None``: the study's settings).
        cs_rate_rad_s: the CS rate of the reference run (rad/s).
        tolerance: relative tolerance on the matched metric.

    Raises:
        NmGymError: unknown case or bad env kwargs; ``CalibrationError`` on a miss.
    """
    if case not in STUDY_CASE_MATCH:
        raise NmGymError(f"case must be one of {sorted(STUDY_CASE_MATCH)}, got {case!r}")
    match = STUDY_CASE_MATCH[case]
    env = make_env(env_kwargs)
    try:
        reference = rollout(env, ConstantSpeed.from_env(env, cs_rate_rad_s)).metrics
        target = getattr(reference, MATCH_METRICS[match])
        return calibrate_nm(env, match, target, b_guess=initial_b_guess(env, cs_rate_rad_s), tolerance=tolerance).b
    finally:
        env.close()


@dataclass(frozen=True)
class GainSearch(Generic[R]):
    """Result of :func:`largest_gain_within_limits`.

    Attributes:
        k: the largest gain found whose run keeps every limit.
        result: that run's result.
        k_limit: the smallest gain run that ends on a limit, ``k < k_limit <= k (1 + tolerance)``.
        limit_result: that run's result.
        n_runs: runs made by the search (the given failing run not counted).
    """

    k: float
    result: R
    k_limit: float
    limit_result: R
    n_runs: int


def largest_gain_within_limits(
    run: Callable[[float], R],
    keeps: Callable[[R], bool],
    k_fails: float,
    fails_result: R,
    k_guess: float,
    tolerance: float = DEFAULT_TOLERANCE,
    k_min: float | None = None,
    max_runs: int = 60,
) -> GainSearch[R]:
    """The largest gain below ``k_fails`` whose ``run`` keeps every limit, to a relative ``tolerance``.

    Assumes one crossing: runs keep the limits up to some gain and cross one above it (a
    policy whose every rate scales with the gain goes faster and farther with it). The
    first run is at ``k_guess`` (at most ``k_fails / (1 + tolerance)``); when it keeps the
    limits, the next is ``(1 + tolerance)`` above it (a guess from a linear scaling of the
    joint speeds is often that close), when it does not the gain falls by factors that
    square at every failure until a run keeps them. Then geometric bisection until the
    bracket's ratio is at most ``1 + tolerance``. Both ends of the result are runs made.

    Args:
        run: the run at a gain (> 0).
        keeps: whether a run's result keeps every limit.
        k_fails: a gain whose run ends on a limit (> 0).
        fails_result: that run's result.
        k_guess: the first gain to try (> 0).
        tolerance: the bracket's relative width at the end (> 0).
        k_min: give up below this gain (default ``k_fails * 1e-3``).
        max_runs: give up after this many runs.

    Returns:
        The :class:`GainSearch`.

    Raises:
        NmGymError: a gain or the tolerance is not a positive number.
        CalibrationError: no run down to ``k_min`` keeps the limits, or ``max_runs`` ran out.
    """
    for name, value in (("k_fails", k_fails), ("k_guess", k_guess), ("tolerance", tolerance)):
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
            raise NmGymError(f"{name} must be a finite number > 0, got {value!r}")
    ratio = 1.0 + tolerance
    k_min = k_fails * 1e-3 if k_min is None else k_min
    lo: float | None = None
    lo_result: R | None = None
    hi, hi_result = float(k_fails), fails_result
    k, step, first = min(float(k_guess), hi / ratio), ratio, True
    for n in range(1, max_runs + 1):
        result = run(k)
        if keeps(result):
            lo, lo_result = k, result
        else:
            hi, hi_result = k, result
        if lo is not None and lo_result is not None and hi <= lo * ratio * (1.0 + 1e-12):
            return GainSearch(lo, lo_result, hi, hi_result, n)
        if lo is None:
            if k <= k_min:
                raise CalibrationError(
                    f"no gain down to k_min = {k_min:.6g} keeps the limits (k_fails = {k_fails:.6g})"
                )
            step *= step
            k = max(hi / step, k_min)
        elif first:  # the guess kept the limits: try just above it
            k = min(lo * ratio, math.sqrt(lo * hi))
        else:
            k = math.sqrt(lo * hi)
        first = False
    raise CalibrationError(
        f"no bracket of ratio {ratio!r} in max_runs = {max_runs} runs (last [{lo!r}, {hi!r}], k_fails = {k_fails!r})"
    )
