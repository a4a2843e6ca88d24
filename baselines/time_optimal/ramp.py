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
from nm_gym.baselines.time_optimal.planner import TimeOptimal, TimeOptimalPlan
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.ramp import quintic_ramp

# Table of the ramp's travel P(t) for its inverse (samples over one ramp).
_TABLE_SAMPLES = 4001
# The bound's floor, as a fraction of max_path_rate (0: none). A floor lets the plan run
# ahead of the ramp from the start, and everything after is early: keep it at 0.
_FLOOR_FRACTION = 0.0
# The re-plan loop of ramp_aware_ceiling stops at a run this many fit_rtol below the cap (or
# within fit_rtol above it): 1 % of torque below the cap costs about 0.5 % of distance.
_FIT_BELOW_FACTOR = 5.0
# ... aiming at this many fit_rtol (the middle of the band).
_FIT_TARGET_FACTOR = -1.5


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


@dataclass(frozen=True)
class RampAwareCeiling:
    """Both ceilings under one set of caps: ramp-free (TO-3) and ramp-aware (TO-3r), planned and executed.

    Attributes:
        caps: the caps planned for.
        planned: the ramp-aware plan and its iterations.
        executed: the env's last ``info`` of the ramp-aware plan run with the env's ramps
            (:func:`~nm_gym.baselines.time_optimal.policy.run_ramped_plan`), plus
            ``n_steps`` and per-joint peaks. Run without the torque-limit termination: in
            a ramped step the env's rate ``rho(t) c(t)`` (``c`` blended linearly) is not
            linear in time, so its ``qddot*`` changes across the step by about ``(rho'' c +
            2 rho' c') dt``, while toppra's model holds it constant over the step; the env
            samples the torque at both ends of every step, so the peak torque moves
            (``torque_cap_excess``) where the command changes fast: +2.7 % at the
            study's settings (15 s ramps), far more with short ramps (+80 % with 5 s ramps
            in a 20 s episode), which the re-planning of ``fitted`` removes (bounded tries:
            :attr:`fair_keeps_caps` says whether it did).
        executed_ramp_free: the same for the ramp-free plan, run with the ramps off
            (:func:`~nm_gym.baselines.time_optimal.policy.run_plan`), or ``None`` if not run.
        fitted: when asked (``fit_iterations``), the ramp-aware plan re-planned under torque
            caps scaled by ``fitted_torque_scale`` < 1 so that its *execution* keeps the
            original caps: ``(plan, executed info)``; ``None`` otherwise.
        fitted_torque_scale: the factor the torque caps were planned with for ``fitted``.
        fit_rtol: relative excess over the torque cap accepted in execution.
        fit_tries: re-plans made (each a ceiling search and an episode).
    """

    caps: Caps
    planned: RampAwarePlan
    executed: dict[str, Any]
    executed_ramp_free: dict[str, Any] | None = None
    fitted: tuple[TimeOptimalPlan, dict[str, Any]] | None = None
    fitted_torque_scale: float = 1.0
    fit_rtol: float = 0.002
    fit_tries: int = 0

    def excess_of(self, executed: dict[str, Any]) -> float | None:
        """An execution's peak torque over the cap, relative, at the tightest joint (None: no torque cap)."""
        if self.caps.joint_torque_nm is None:
            return None
        peaks = np.asarray(executed["joint_peak_torques_nm"])
        return float(np.max(peaks / np.asarray(self.caps.joint_torque_nm)) - 1.0)

    @property
    def torque_cap_excess(self) -> float | None:
        """Executed peak torque over the cap, relative (``peak / cap - 1`` at the tightest joint), or None."""
        return self.excess_of(self.executed)

    @property
    def fair(self) -> tuple[TimeOptimalPlan, dict[str, Any]]:
        """The fair ceiling: ``(plan, executed info)`` of the run that keeps the caps (fitted if re-planned)."""
        return self.fitted if self.fitted is not None else (self.planned.plan, self.executed)

    @property
    def fair_keeps_caps(self) -> bool:
        """The fair run completed and kept the torque cap within ``fit_rtol`` (see :func:`ramp_aware_ceiling`)."""
        _, executed = self.fair
        excess = self.excess_of(executed)
        done = not any(bool(executed.get(flag, False)) for flag in LIMIT_FLAGS)
        return done and (excess is None or excess <= self.fit_rtol)

    @property
    def executed_completed(self) -> bool:
        """The executed ramp-aware episode ran its whole duration without crossing a limit."""
        return not any(bool(self.executed.get(flag, False)) for flag in LIMIT_FLAGS)

    def summary(self) -> dict[str, Any]:
        """JSON-ready figures: planned and executed distance, peaks, iterations."""
        keys = ("distance_m", "peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j")
        out: dict[str, Any] = {
            "ramp_aware": {
                "planned": self.planned.plan.summary(),
                "executed": {k: float(self.executed[k]) for k in keys},
                "completed": self.executed_completed,
                "torque_cap_excess": self.torque_cap_excess,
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
            "torque_cap_excess": self.excess_of(executed),
            "completed": not any(bool(executed.get(flag, False)) for flag in LIMIT_FLAGS),
            "keeps_caps": self.fair_keeps_caps,
            "fit_tries": self.fit_tries,
        }
        if self.fitted is not None:
            plan, executed = self.fitted
            out["ramp_aware_fitted"] = {
                "torque_scale": self.fitted_torque_scale,
                "planned": plan.summary(),
                "executed": {k: float(executed[k]) for k in keys},
                "torque_cap_excess": self.excess_of(executed),
            }
        return out


def ramp_aware_ceiling(
    params: EnvParams | None = None,
    caps: Caps | None = None,
    *,
    execute_ramp_free: bool = True,
    ramp_free: TimeOptimalPlan | None = None,
    fit_iterations: int = 6,
    fit_rtol: float = 0.002,
) -> RampAwareCeiling:
    """The fair ceiling for the env ``params`` describe: planned under its ramp, then run in it.

    Args:
        params: the env's settings (``None``: the study's); must have ``ramp=True`` and
            ``ramp_time > 0``.
        caps: the caps (default :meth:`Caps.from_params`: the env's own limits); e.g.
            ``Caps.from_params(params, joint_torque_nm=cs1_peak_torque)`` for TO-3r.
        execute_ramp_free: also run the ramp-free plan (ramps off), for TO-3's executed figures.
        ramp_free: the ramp-free ceiling plan under ``caps``, if already computed.
        fit_iterations: re-plans at most when the execution overshoots the torque cap by
            more than ``fit_rtol``; 0: none. Each plans under the torque caps scaled: first
            by ``1 / (1 + excess)``, then by secant steps on the executed excess against
            the scale (kept inside the bracket of the largest scale that kept the cap and
            the smallest that did not, else its geometric midpoint), until an execution is
            within ``fit_rtol`` above the cap or 5 ``fit_rtol`` below it (or the bracket
            is that narrow). :attr:`RampAwareCeiling.fitted` is the
            kept run of the largest scale (or the last run, if none kept the cap:
            :attr:`RampAwareCeiling.fair_keeps_caps` is then False);
            :attr:`RampAwareCeiling.fair` is that run.
        fit_rtol: relative excess over the torque cap accepted in execution.

    Returns:
        Both ceilings, planned and executed. The ramp-free plan runs under
        ``caps.env_limits()`` (an episode over a cap by 2 % ends), as TO-3 does; the
        ramp-aware one under the speed caps alone, its torque against the cap reported by
        :attr:`RampAwareCeiling.torque_cap_excess` (see there).

    Raises:
        NmGymError: bad params (no ramp) or caps.
    """
    from nm_gym.baselines.time_optimal.policy import run_plan, run_ramped_plan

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
    planner = TimeOptimal.from_params(params)
    planned = ramp_aware_ceiling_plan(planner, caps, params.duration, params.ramp_time, ramp_free=ramp_free)
    env_params = params.replace(**caps.env_limits())
    executed = run_ramped_plan(planned.plan, env_params.replace(joint_torque_limits=None))
    free_run = run_plan(planned.ramp_free, env_params) if execute_ramp_free else None
    out = RampAwareCeiling(caps, planned, executed, free_run, fit_rtol=fit_rtol)
    if isinstance(fit_iterations, bool) or not isinstance(fit_iterations, int) or fit_iterations < 0:
        raise NmGymError(f"fit_iterations must be a non-negative integer, got {fit_iterations!r}")
    excess = out.torque_cap_excess
    if fit_iterations == 0 or excess is None or excess <= fit_rtol:
        return out

    def keeps(run: dict[str, Any]) -> bool:
        ex = out.excess_of(run)
        return not any(bool(run.get(flag, False)) for flag in LIMIT_FLAGS) and (ex is None or ex <= fit_rtol)

    # The largest torque scale whose execution keeps the cap: secant steps on the executed
    # excess against the scale (aiming at _FIT_TARGET_FACTOR fit_rtol, inside the accepted
    # band), kept inside the bracket of the largest scale that kept the cap (``kept``) and
    # the smallest that did not (``bad``), else a geometric bisection of it. The excess is not
    # proportional to the scale (with short ramps much of it is the ramps' own deceleration,
    # which a slower plan lessens less than in proportion), so the 1 / (1 + excess) step alone
    # creeps towards the cap from above and may never reach it.
    target = _FIT_TARGET_FACTOR * fit_rtol
    history: list[tuple[float, float]] = [(1.0, excess)]
    bad = 1.0
    kept: tuple[float, TimeOptimalPlan, dict[str, Any]] | None = None
    plan, run, tries = planned.plan, executed, 0
    for _ in range(fit_iterations):
        if len(history) == 1:
            # First: the caps scaled by 1 / (1 + excess) (the study's TO-3r: one such re-plan).
            scale = 1.0 / (1.0 + max(excess, fit_rtol))
        else:
            (s_a, e_a), (s_b, e_b) = history[-2], history[-1]
            scale = s_b + (target - e_b) * (s_b - s_a) / (e_b - e_a) if e_b != e_a else math.nan
        lo = kept[0] if kept is not None else 0.0
        if not lo < scale < bad:
            scale = math.sqrt(lo * bad) if kept is not None else bad / (1.0 + max(history[-1][1], fit_rtol))
        tight = dataclasses.replace(caps, joint_torque_nm=tuple(scale * np.asarray(caps.joint_torque_nm)))
        # After the first re-plan (bracketed as the first plan was, as the study's TO-3r is),
        # the last re-plan's distance is a close guess: the bracket then takes a solve or two.
        guess = None if tries == 0 else plan.distance_m
        plan = ramp_aware_ceiling_plan(
            planner, tight, params.duration, params.ramp_time, ramp_free=planned.ramp_free, distance_guess_m=guess
        ).plan
        run = run_ramped_plan(plan, env_params.replace(joint_torque_limits=None))
        tries += 1
        excess = out.excess_of(run)
        if excess is None:
            break
        history.append((scale, excess))
        if keeps(run):
            if kept is None or scale > kept[0]:
                kept = (scale, plan, run)
            # Within the band [-_FIT_BELOW_FACTOR fit_rtol, fit_rtol] of the cap, or the bracket is that narrow: done.
            if excess >= -_FIT_BELOW_FACTOR * fit_rtol or bad / scale - 1.0 <= fit_rtol:
                break
        else:
            bad = min(bad, scale)
    if kept is not None:
        scale, plan, run = kept
    return dataclasses.replace(out, fitted=(plan, run), fitted_torque_scale=scale, fit_tries=tries)


def env_ramp_aware_ceiling(params: EnvParams, caps: Caps | None = None) -> tuple[TimeOptimal, RampAwareCeiling]:
    """The planner of the env ``params`` describe and its fair ceiling (:func:`ramp_aware_ceiling`).

    The planner is checked to follow the env's own path from the env's start
    (:func:`~nm_gym.baselines.time_optimal.planner.planner_follows_env`); the ramp-free
    plan is not run.

    Args:
        params: the env's settings (with its ramps).
        caps: the caps (default :meth:`Caps.from_params`: the env's own limits).

    Raises:
        NmGymError: the planner's path or start differs from the env's, or no plan is feasible.
    """
    from nm_gym.rollout import make_env
    from nm_gym.baselines.time_optimal.planner import planner_follows_env

    planner = TimeOptimal.from_params(params)
    env = make_env(params)
    try:
        env.reset()
        same = planner_follows_env(planner, env.unwrapped)
    finally:
        env.close()
    if not same:
        raise NmGymError("the planner's path or start differs from the env's")
    return planner, ramp_aware_ceiling(params, caps, execute_ramp_free=False)

