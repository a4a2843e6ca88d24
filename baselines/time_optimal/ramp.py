"""The fair ceiling: the time-optimal profile under the start/stop ramp the env imposes on every policy.

With ``ramp=True`` the env's path rate is ``qdot*(t) = rho(t) c`` with the policy's command
``c <= R = max_path_rate`` and the quintic ``rho`` of :func:`nm_gym.ramp.quintic_ramp`, so no
policy can exceed ``qdot*(t) <= R rho(t)``: a time-dependent bound, which toppra
(position-indexed) cannot hold directly. It becomes a position-dependent one exactly:

* From rest at ``t = 0``, ``q*(t) <= R P(t)`` with ``P(t) = int_0^t rho`` (the farthest any
  policy can be), so a plan reaches ``q*`` no earlier than ``t_min(q*) = P^-1(q* / R)``.
  On the rise ``rho`` increases, hence ``rho(t) >= rho(t_min(q*))`` and the position bound
  ``qdot*(q*) <= R rho(t_min(q*))`` implies the time bound (it is sufficient). Where it
  binds the plan rides the ramp itself, ``q*(t) = R P(t)``, i.e. ``t = t_min(q*)``: there
  the two bounds are the same, so nothing is given away. (In the phase plane the bound
  curve's slope grows with ``rho'`` up to mid-ramp; once the torque caps take over, the
  plan falls below the curve and does not meet it again. :func:`ramp_violation` checks
  the planned profile against ``R rho(t)`` at its own times, and the episode run *with*
  the env's ramps is the final check.)
* The fall is the mirror image in the distance to go ``r = end - q*`` and the time to go:
  ``qdot* <= R rho_up(P^-1(r / R))``. A plan shorter than the episode stops early and
  keeps it a fortiori.

So :func:`ramp_aware_ceiling_plan` is one toppra ceiling search (Brent on the distance)
with ``qdot* <= min(R rho_up(P^-1(q*/R)), R rho_up(P^-1((end - q*)/R)))`` as an extra
path-rate bound, held at the grid points
(:class:`~nm_gym.baselines.time_optimal.constraints.PathRateConstraint`) and inside each
interval (:class:`~nm_gym.baselines.time_optimal.constraints.IntervalPathRateConstraint`:
``B^2 ~ q*^(3/2)`` is convex at the start, so a plan held only at grid points runs ahead
of the ramp between them); no fixed-point iteration is needed. One approximation remains:
inside intervals the bound is held only where it exceeds ``1e-3 R`` (toppra's solver fails
on smaller squared bounds), i.e. not in the first and last ~1 s of a 15 s ramp, where the
plan can run a few hundredths of a second ahead of the ramp. At the study's settings this
costs its execution 0.2 % of the planned distance (7.780 m planned, 7.762 m run). The plan is executed in the env *with* its ramps by
:class:`~nm_gym.baselines.time_optimal.policy.RampedTimeOptimalPolicy`, which commands
``c = qdot*_plan / rho(t)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nm_gym.baselines.time_optimal.caps import Caps
from nm_gym.baselines.time_optimal.constraints import RateBound
from nm_gym.baselines.time_optimal.planner import TimeOptimal, TimeOptimalPlan, planner_follows_env
from nm_gym.baselines.time_optimal.policy import run_plan, run_ramped_plan
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.ramp import quintic_ramp
from nm_gym.rollout import make_env

# Table of the ramp's travel P(t) for its inverse (samples over one ramp).
_TABLE_SAMPLES = 4001
# The bound's floor, as a fraction of max_path_rate (0: none). A floor lets the plan run
# ahead of the ramp from the start, and everything after is early: keep it at 0.
_FLOOR_FRACTION = 0.0
# The re-plan loop's resolution (relative): 0.2 % of torque costs about 0.1 % of distance.
DEFAULT_FIT_RTOL = 0.002


def rho_up(time_s: ArrayLike, ramp_time_s: float) -> NDArray[np.float64]:
    """The ramp's rising half ``rho(t)`` for ``t`` in [0, ramp_time], 1 after (:func:`nm_gym.ramp.quintic_ramp`)."""
    t = np.clip(np.asarray(time_s, dtype=np.float64), 0.0, ramp_time_s)
    # quintic_ramp over an episode of exactly two ramps: its rise covers [0, ramp_time].
    return np.array([quintic_ramp(x, 2.0 * ramp_time_s, ramp_time_s)[0] for x in t.ravel()]).reshape(t.shape)


def ramp_factor(time_s: ArrayLike, duration_s: float, ramp_time_s: float) -> NDArray[np.float64]:
    """The env's ``rho(t)`` (both ends) at times (Seconds)."""
    t = np.asarray(time_s, dtype=np.float64)
    return np.array([quintic_ramp(x, duration_s, ramp_time_s)[0] for x in t.ravel()]).reshape(t.shape)


def ramp_travel_s(time_s: ArrayLike, ramp_time_s: float) -> NDArray[np.float64]:
    """``P(t) = int_0^t rho_up`` (Seconds): the farthest path angle from rest is ``max_path_rate P(t)``.

    ``P = T_r (5/2 u^4 - 3 u^5 + u^6)`` with ``u = t / T_r`` on the rise (the integral of
    ``10 u^3 - 15 u^4 + 6 u^5``), ``T_r / 2 + (t - T_r)`` after it.
    """
    t = np.maximum(np.asarray(time_s, dtype=np.float64), 0.0)
    u = np.minimum(t / ramp_time_s, 1.0)
    rise = ramp_time_s * u**4 * (2.5 - 3.0 * u + u * u)
    return rise + np.maximum(t - ramp_time_s, 0.0)


def ramp_rate_bound(ramp_time_s: float, max_rate_rad_s: float) -> RateBound:
    """The position-dependent cap ``min(R rho_up(P^-1(q*/R)), R rho_up(P^-1((end - q*)/R)))`` (rad/s).

    See the module docstring; ``end`` is the plan's end (the second argument). Floored at
    ``_FLOOR_FRACTION R``.

    Raises:
        NmGymError: a ramp time or rate that is not positive and finite.
    """
    for name, value in (("ramp_time_s", ramp_time_s), ("max_rate_rad_s", max_rate_rad_s)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
            raise NmGymError(f"{name} must be a positive finite number, got {value!r}")
    t_table = np.linspace(0.0, ramp_time_s, _TABLE_SAMPLES)
    s_table = max_rate_rad_s * ramp_travel_s(t_table, ramp_time_s)  # increasing: invert by interpolation
    rate_table = max_rate_rad_s * rho_up(t_table, ramp_time_s)
    floor = _FLOOR_FRACTION * max_rate_rad_s

    def bound(q_star_rad: NDArray[np.float64], end_rad: float) -> NDArray[np.float64]:
        g = np.asarray(q_star_rad, dtype=np.float64)
        up = np.interp(g, s_table, rate_table)  # right of the table: past the rise, R
        down = np.interp(end_rad - g, s_table, rate_table)
        return np.maximum(np.minimum(up, down), floor)

    return bound


def ramp_violation(plan: TimeOptimalPlan, duration_s: float, ramp_time_s: float, max_rate_rad_s: float) -> float:
    """Largest relative excess of a plan's ``qdot*`` over the env's ``rho(t) max_path_rate`` at its own times.

    The plan starts at ``t = 0`` as in the env (a plan shorter than ``duration_s`` stops
    early). 0 when the plan keeps the ramp bound; e.g. 0.01 when it is 1 % above it at
    worst. Only grid points where the bound exceeds ``1e-3 max_path_rate`` count (at the
    very start and end both are ~0 and their ratio is noise).
    """
    limit = max_rate_rad_s * ramp_factor(np.clip(plan.time_s, 0.0, duration_s), duration_s, ramp_time_s)
    ok = limit > 1e-3 * max_rate_rad_s
    if not np.any(ok):
        return 0.0
    return float(max(np.max(plan.path_rate_rad_s[ok] / limit[ok] - 1.0), 0.0))


@dataclass(frozen=True)
class RampAwarePlan:
    """The ramp-aware ceiling plan next to the ramp-free one.

    Attributes:
        plan: the ramp-aware plan (rest to rest, at most the episode's duration).
        ramp_free: the ramp-free ceiling plan (TO-3's).
        ramp_bound_excess: :func:`ramp_violation` of ``plan`` (0: it keeps ``rho(t) max_path_rate``).
    """

    plan: TimeOptimalPlan
    ramp_free: TimeOptimalPlan
    ramp_bound_excess: float


def ramp_aware_ceiling_plan(
    planner: TimeOptimal,
    caps: Caps,
    duration_s: float,
    ramp_time_s: float,
    *,
    ramp_free: TimeOptimalPlan | None = None,
    xtol_m: float = 1e-4,
    distance_guess_m: float | None = None,
) -> RampAwarePlan:
    """The farthest rest-to-rest plan in ``duration_s`` under ``caps`` and the env's ramp (see the module).

    Args:
        planner: the planner (the env's circle, model and control step).
        caps: the limits; ``caps.max_path_rate_rad_s`` is the ``max_path_rate`` the ramp scales.
        duration_s: the episode's duration (Seconds).
        ramp_time_s: the env's ``ramp_time`` (Seconds), in (0, duration_s / 2].
        ramp_free: the ramp-free ceiling plan, if already computed (else it is planned; it
            also seeds the distance bracket).
        xtol_m: tolerance on the distance (Metres).
        distance_guess_m: a nearby distance (Metres) to bracket from; ``None``: 0.89 of the
            ramp-free ceiling.

    Raises:
        NmGymError: bad arguments (no ``max_path_rate`` in ``caps``, a ramp that does not
            fit the duration).
    """
    if not isinstance(caps, Caps):
        raise NmGymError(f"caps must be a Caps, got {caps!r}")
    if caps.max_path_rate_rad_s is None:
        raise NmGymError("the ramp scales max_path_rate: caps.max_path_rate_rad_s must be set")
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0.0):
        raise NmGymError(f"duration_s must be a positive finite number, got {duration_s!r}")
    if not (
        isinstance(ramp_time_s, (int, float)) and math.isfinite(ramp_time_s) and 0.0 < 2.0 * ramp_time_s <= duration_s
    ):
        raise NmGymError(f"ramp_time_s must lie in (0, duration_s / 2] = (0, {duration_s / 2}], got {ramp_time_s!r}")
    rate = caps.max_path_rate_rad_s
    base = planner.ceiling_plan(duration_s, caps) if ramp_free is None else ramp_free
    # The ramps cost the ramp-free plan's fast start and stop: about 11 % of TO-3 at the
    # study's settings (a first guess only; the bracket widens as needed).
    plan = planner.ceiling_plan(
        duration_s,
        caps,
        xtol_m=xtol_m,
        rate_bound=ramp_rate_bound(ramp_time_s, rate),
        distance_guess_m=0.89 * base.distance_m if distance_guess_m is None else distance_guess_m,
    )
    return RampAwarePlan(plan, base, ramp_violation(plan, duration_s, ramp_time_s, rate))


def _excess(peaks: Any, caps: Any) -> float | None:
    """``max_i peak_i / cap_i - 1`` (None when there is no cap or no peaks)."""
    if caps is None or peaks is None:
        return None
    return float(np.max(np.asarray(peaks, dtype=np.float64) / np.asarray(caps, dtype=np.float64)) - 1.0)


def _completed(run: dict[str, Any]) -> bool:
    return not any(bool(run.get(flag, False)) for flag in LIMIT_FLAGS)


@dataclass(frozen=True)
class RampAwareCeiling:
    """Both ceilings under one set of caps: ramp-free (TO-3) and ramp-aware (TO-3r), planned and executed.

    Attributes:
        caps: the caps planned for.
        planned: the ramp-aware plan and its iterations.
        executed: the env's last ``info`` of the ramp-aware plan run with the env's ramps
            (:func:`~nm_gym.baselines.time_optimal.policy.run_ramped_plan`), plus
            ``n_steps`` and per-joint peaks. Run with the joint speed and torque limits off
            (the whole run's peaks are measured against the caps, :meth:`excess_of`): in a
            ramped step the env's rate ``rho(t) c(t)`` (``c`` blended linearly) is not
            linear in time, so its ``qddot*`` changes across the step by about ``(rho'' c +
            2 rho' c') dt``, while toppra's model holds it constant over the step; the env
            samples the torque at both ends of every step, so the peak torque moves
            (``torque_cap_excess``) where the command changes fast: +2.7 % at the
            study's settings (15 s ramps), far more with short ramps (+80 % with 5 s ramps
            in a 20 s episode); joint speeds pass their caps by up to about 0.5 % near the
            singularity. The re-planning of ``fitted`` removes both (bounded tries:
            :attr:`fair_keeps_caps` says whether it did).
        executed_ramp_free: the same for the ramp-free plan, run with the ramps off
            (:func:`~nm_gym.baselines.time_optimal.policy.run_plan`), or ``None`` if not run.
        fitted: when asked (``fit_iterations``), the ramp-aware plan re-planned under caps
            (torque and speed) scaled by ``fitted_torque_scale`` < 1 so that its
            *execution* keeps the original caps: ``(plan, executed info)``; ``None`` otherwise.
        fitted_torque_scale: the factor the torque and speed caps were planned with for ``fitted``.
        fit_rtol: the re-plan loop's resolution (relative): its scales are ``(1 + fit_rtol)^-j``.
        keep_excess: the largest excess over the caps (relative, :meth:`excess_of`) a kept
            run may have: ``fit_rtol`` (the study's TO-3r, 0.2 % over accepted) unless given.
        fit_tries: re-plans made (each a ceiling search and an episode).
    """

    caps: Caps
    planned: RampAwarePlan
    executed: dict[str, Any]
    executed_ramp_free: dict[str, Any] | None = None
    fitted: tuple[TimeOptimalPlan, dict[str, Any]] | None = None
    fitted_torque_scale: float = 1.0
    fit_rtol: float = DEFAULT_FIT_RTOL
    keep_excess: float = DEFAULT_FIT_RTOL
    fit_tries: int = 0

    def excess_of(self, executed: dict[str, Any]) -> float | None:
        """An execution's largest peak over its cap, relative, over the torque and speed caps (None: no joint cap)."""
        parts = [
            _excess(executed.get("joint_peak_torques_nm"), self.caps.joint_torque_nm),
            _excess(executed.get("joint_peak_speeds_rad_s"), self.caps.joint_speed_rad_s),
        ]
        known = [x for x in parts if x is not None]
        return max(known) if known else None

    def torque_excess_of(self, executed: dict[str, Any]) -> float | None:
        """An execution's peak torque over the cap, relative, at the tightest joint (None: no torque cap)."""
        return _excess(executed.get("joint_peak_torques_nm"), self.caps.joint_torque_nm)

    def keeps(self, executed: dict[str, Any]) -> bool:
        """The execution completed and its excess over the caps is at most :attr:`keep_excess`."""
        excess = self.excess_of(executed)
        return _completed(executed) and (excess is None or excess <= self.keep_excess)

    @property
    def torque_cap_excess(self) -> float | None:
        """Executed peak torque over the cap, relative (``peak / cap - 1`` at the tightest joint), or None."""
        return self.torque_excess_of(self.executed)

    @property
    def fair(self) -> tuple[TimeOptimalPlan, dict[str, Any]]:
        """The fair ceiling: ``(plan, executed info)`` of the run that keeps the caps (fitted if re-planned)."""
        return self.fitted if self.fitted is not None else (self.planned.plan, self.executed)

    @property
    def fair_keeps_caps(self) -> bool:
        """The fair run completed and kept the caps within :attr:`keep_excess` (see :func:`ramp_aware_ceiling`)."""
        return self.keeps(self.fair[1])

    @property
    def executed_completed(self) -> bool:
        """The executed ramp-aware episode ran its whole duration without crossing a limit."""
        return _completed(self.executed)

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures: planned and executed distance, peaks, iterations."""
        keys = ("distance_m", "peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j")
        out: dict[str, Any] = {
            "ramp_aware": {
                "planned": self.planned.plan.summary(),
                "executed": {k: float(self.executed[k]) for k in keys},
                "completed": self.executed_completed,
                "torque_cap_excess": self.torque_cap_excess,
                "cap_excess": self.excess_of(self.executed),
                "ramp_bound_excess": self.planned.ramp_bound_excess,
            },
            "ramp_free": {"planned": self.planned.ramp_free.summary()},
        }
        if self.executed_ramp_free is not None:
            out["ramp_free"]["executed"] = {k: float(self.executed_ramp_free[k]) for k in keys}
        plan, executed = self.fair
        out["fair"] = {
            "planned_distance_m": plan.distance_m,
            **{k: float(executed[k]) for k in keys},
            "torque_cap_excess": self.torque_excess_of(executed),
            "cap_excess": self.excess_of(executed),
            "completed": _completed(executed),
            "keeps_caps": self.fair_keeps_caps,
            "fit_tries": self.fit_tries,
        }
        if self.fitted is not None:
            plan, executed = self.fitted
            out["ramp_aware_fitted"] = {
                "torque_scale": self.fitted_torque_scale,
                "planned": plan.summary(),
                "executed": {k: float(executed[k]) for k in keys},
                "cap_excess": self.excess_of(executed),
            }
        return out


def _lattice_index(scale: float, step: float) -> int:
    """The index ``j`` of the lattice scale ``(1 + step)^-j`` nearest to ``scale`` (in log)."""
    return round(-math.log(scale) / math.log1p(step))


def _scaled(caps: Caps, scale: float) -> Caps:
    """``caps`` with its torque and speed caps times ``scale`` (the path-rate cap as it is)."""
    torque = None if caps.joint_torque_nm is None else tuple(scale * np.asarray(caps.joint_torque_nm))
    speed = None if caps.joint_speed_rad_s is None else tuple(scale * np.asarray(caps.joint_speed_rad_s))
    return dataclasses.replace(caps, joint_torque_nm=torque, joint_speed_rad_s=speed)


def ramp_aware_ceiling(
    params: EnvParams | None = None,
    caps: Caps | None = None,
    *,
    execute_ramp_free: bool = True,
    ramp_free: TimeOptimalPlan | None = None,
    fit_iterations: int = 6,
    fit_rtol: float = DEFAULT_FIT_RTOL,
    keep_excess: float | None = None,
) -> RampAwareCeiling:
    """The fair ceiling for the env ``params`` describe: planned under its ramp, then run in it.

    Args:
        params: the env's settings (``None``: the study's); must have ``ramp=True`` and
            ``ramp_time > 0``.
        caps: the caps (default :meth:`Caps.from_params`: the env's own limits); e.g.
            ``Caps.from_params(params, joint_torque_nm=cs1_peak_torque)`` for TO-3r.
        execute_ramp_free: also run the ramp-free plan (ramps off), for TO-3's executed figures.
        ramp_free: the ramp-free ceiling plan under ``caps``, if already computed.
        fit_iterations: re-plans at most when the execution passes the caps (torque or
            speed) by more than ``keep_excess``; 0: none. Each plans under the torque and
            speed caps scaled by a factor on the lattice ``(1 + fit_rtol)^-j``: first the
            one nearest ``(1 + aim) / (1 + excess)`` (the excess taken as proportional to
            the scale), then the nearest to a secant step on the
            executed excess against the scale (aiming at ``aim``, 2.5 ``fit_rtol`` below
            ``keep_excess``), kept inside the bracket of the largest scale that kept the caps
            and the smallest that did not (else the bracket's lattice midpoint), until an
            execution keeps the caps within 6 ``fit_rtol`` below ``keep_excess`` or the
            bracket holds no untried lattice scale. The lattice makes the result the same
            plan where a tiny change of the runs (another CPU or MuJoCo build, ~1e-13
            relative; toppra's aligned plans move by ~3e-7 with it) moves the secant's
            proposal: only a proposal at a lattice midpoint can change. :attr:`RampAwareCeiling.fitted`
            is the kept run of the largest scale (or the last run, if none kept the caps:
            :attr:`RampAwareCeiling.fair_keeps_caps` is then False); :attr:`RampAwareCeiling.fair`
            is that run.
        fit_rtol: the lattice's step (relative).
        keep_excess: the largest relative excess over the caps a kept run may have (default
            ``fit_rtol``; 0: none, as a benchmark's ceiling needs).

    Returns:
        Both ceilings, planned and executed. The ramp-free plan runs under
        ``caps.env_limits()`` (an episode over a cap by 2 % ends), as TO-3 does; the
        ramp-aware one with the joint speed and torque limits off, its peaks against the
        caps reported by :meth:`RampAwareCeiling.excess_of` (see there).

    Raises:
        NmGymError: bad params (no ramp), caps or fit settings.
    """
    params = EnvParams() if params is None else params
    if not isinstance(params, EnvParams):
        raise NmGymError(f"params must be an EnvParams, got {params!r}")
    if not params.ramp or params.ramp_time <= 0.0:
        raise NmGymError(
            f"the ramp-aware ceiling needs an env with its ramp (ramp=True, ramp_time > 0), got "
            f"ramp={params.ramp!r}, ramp_time={params.ramp_time!r}"
        )
    caps = Caps.from_params(params) if caps is None else caps
    if not isinstance(caps, Caps):
        raise NmGymError(f"caps must be a Caps, got {caps!r}")
    if isinstance(fit_iterations, bool) or not isinstance(fit_iterations, int) or fit_iterations < 0:
        raise NmGymError(f"fit_iterations must be a non-negative integer, got {fit_iterations!r}")
    if not (isinstance(fit_rtol, (int, float)) and math.isfinite(fit_rtol) and 0.0 < fit_rtol < 0.5):
        raise NmGymError(f"fit_rtol must be a number in (0, 0.5), got {fit_rtol!r}")
    keep = float(fit_rtol if keep_excess is None else keep_excess)
    if not (math.isfinite(keep) and abs(keep) < 0.5):
        raise NmGymError(f"keep_excess must be a finite number in (-0.5, 0.5), got {keep_excess!r}")
    planner = TimeOptimal.from_params(params)
    planned = ramp_aware_ceiling_plan(planner, caps, params.duration, params.ramp_time, ramp_free=ramp_free)
    # The ramp-aware runs measure their whole run's peaks: no joint speed or torque limit ends them.
    run_params = params.replace(joint_speed_limits=None, joint_torque_limits=None)
    executed = run_ramped_plan(planned.plan, run_params)
    free_run = run_plan(planned.ramp_free, params.replace(**caps.env_limits())) if execute_ramp_free else None
    out = RampAwareCeiling(caps, planned, executed, free_run, fit_rtol=float(fit_rtol), keep_excess=keep)
    excess = out.excess_of(executed)
    if fit_iterations == 0 or excess is None or excess <= keep:
        return out

    # Lattice indices j (scale (1 + fit_rtol)^-j): ``kept_j`` the smallest whose run kept the caps,
    # ``bad_j`` the largest whose run did not (0: the unfitted plan).
    target, lowest = keep - 2.5 * fit_rtol, keep - 6.0 * fit_rtol
    history: list[tuple[float, float]] = [(1.0, excess)]
    runs: dict[int, tuple[TimeOptimalPlan, dict[str, Any]]] = {}
    bad_j, kept_j = 0, None
    plan, run, tries = planned.plan, executed, 0
    for _ in range(fit_iterations):
        if len(history) == 1:
            # First: as if the excess were proportional to the scale (the study's TO-3r: one such re-plan).
            proposal = (1.0 + target) / (1.0 + excess)
        else:
            (s_a, e_a), (s_b, e_b) = history[-2], history[-1]
            proposal = s_b + (target - e_b) * (s_b - s_a) / (e_b - e_a) if e_b != e_a else math.nan
        top = math.inf if kept_j is None else kept_j
        j = _lattice_index(proposal, fit_rtol) if math.isfinite(proposal) and proposal > 0.0 else -1
        if not bad_j < j < top or j in runs:
            if kept_j is None:
                j = bad_j + max(1, _lattice_index((1.0 + target) / (1.0 + history[-1][1]), fit_rtol))
            else:
                j = (bad_j + kept_j) // 2
        if not bad_j < j < top or j in runs:
            break  # the bracket holds no untried lattice scale
        scale = (1.0 + fit_rtol) ** (-j)
        # After the first re-plan (bracketed as the first plan was, as the study's TO-3r is),
        # the last re-plan's distance is a close guess: the bracket then takes a solve or two.
        guess = None if tries == 0 else plan.distance_m
        plan = ramp_aware_ceiling_plan(
            planner, _scaled(caps, scale), params.duration, params.ramp_time, ramp_free=planned.ramp_free, distance_guess_m=guess
        ).plan
        run = run_ramped_plan(plan, run_params)
        tries += 1
        runs[j] = (plan, run)
        excess = out.excess_of(run)
        if excess is None:
            break
        history.append((scale, excess))
        if out.keeps(run):
            kept_j = j if kept_j is None else min(kept_j, j)
            if excess >= lowest or kept_j - bad_j <= 1:
                break
        else:
            bad_j = max(bad_j, j)
            if kept_j is not None and kept_j - bad_j <= 1:
                break
    if kept_j is not None:
        j = kept_j
        plan, run = runs[j]
    return dataclasses.replace(out, fitted=(plan, run), fitted_torque_scale=(1.0 + fit_rtol) ** (-j), fit_tries=tries)


def env_ramp_aware_ceiling(
    params: EnvParams,
    caps: Caps | None = None,
    *,
    fit_iterations: int = 6,
    fit_rtol: float = DEFAULT_FIT_RTOL,
    keep_excess: float | None = None,
) -> tuple[TimeOptimal, RampAwareCeiling]:
    """The planner of the env ``params`` describe and its fair ceiling (:func:`ramp_aware_ceiling`).

    The planner is checked to follow the env's own path from the env's start
    (:func:`~nm_gym.baselines.time_optimal.planner.planner_follows_env`); the ramp-free
    plan is not run.

    Args:
        params: the env's settings (with its ramps).
        caps: the caps (default :meth:`Caps.from_params`: the env's own limits).
        fit_iterations, fit_rtol, keep_excess: the re-plan loop's, as :func:`ramp_aware_ceiling`'s.

    Raises:
        NmGymError: the planner's path or start differs from the env's, or no plan is feasible.
    """
    planner = TimeOptimal.from_params(params)
    env = make_env(params)
    try:
        env.reset()
        same = planner_follows_env(planner, env.unwrapped)
    finally:
        env.close()
    if not same:
        raise NmGymError("the planner's path or start differs from the env's")
    ceiling = ramp_aware_ceiling(
        params, caps, execute_ramp_free=False, fit_iterations=fit_iterations, fit_rtol=fit_rtol, keep_excess=keep_excess
    )
    return planner, ceiling
