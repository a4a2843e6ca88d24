"""The time-optimal planner: toppra on the env's joint path, and the plans it returns.

TOPP-RA (Pham & Pham 2018, via ``toppra``) finds the fastest rest-to-rest speed profile
``qdot*(q*)`` along the joint path ``q(q*)`` under the :class:`~nm_gym.baselines.time_optimal.Caps`.
toppra's path parameter is the path angle travelled from the env's start,
``q* - start_phase_rad`` (Radians; what the env's ``laps`` observation counts), so its ``sd``
is the env's path rate ``qdot*``; the distance is the path's own arc length
(:meth:`nm_gym.path.TipPath.distance_between_m`), ``radius * q*`` on a circle.

The joint path is one lap of IK continuation (:func:`nm_gym.path.joint_path`) from the
env's start pose along the env's path (any shape, closest approach ``d`` and start phase),
a periodic cubic spline for a lap that closes. Its samples are at most 0.005 rad apart and
at most 5 % of the tip's distance to P (over the path's speed) apart, where the joints turn
fastest. A path through P (``d = 0``) reaches det J = 0 there, where ``dq/dq*`` is
unbounded: its joint path stops :data:`nm_gym.path.STOP_SHORT_OF_P_M` of path before P
(a not-a-knot spline on ``[0, q*_P - gap]``, :attr:`TimeOptimal.max_end_rad`), so a plan
can reach P but not pass it; the ceiling is then at most the rest-to-rest plan that stops there. Torques are MuJoCo inverse
dynamics of the env's model, ``tau = M(q) qddot + c(q, qdot)`` (+ gravity and armature
when the env has them), with ``qdot = q' qdot*`` and ``qddot = q' qddot* + q'' qdot*^2``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline
from scipy.optimize import brentq

from nm_gym.baselines.time_optimal.caps import Caps
from nm_gym.baselines.time_optimal.constraints import (
    IntervalJointVelocityConstraint,
    IntervalPathRateConstraint,
    PathRateConstraint,
    RateBound,
)
from nm_gym.baselines.time_optimal.joint_path import PeriodicJointPath
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.kinematics import PA10Kinematics
from nm_gym.model import ACTIVE_JOINT_NAMES, JOINT_NAMES, limits_of, load_model
from nm_gym.params import EnvParams
from nm_gym.path import (
    PERIOD_RAD,
    STOP_SHORT_OF_P_M,
    THROUGH_P_TOLERANCE_M,
    CirclePath,
    TipPath,
    joint_path,
)

# IK samples per lap for the joint path (a step of 0.005 rad: Newton stays on its branch,
# and the periodic cubic spline's q'' is accurate to ~1e-5 relative).
DEFAULT_LAP_SAMPLES = 1257
DEFAULT_ALIGN_ITERATIONS = 3
# Grid step of the solve that seeds the alignment (Radians).
_ALIGN_SEED_STEP_RAD = 0.01
_ALIGN_SEED_MAX_INTERVALS = 2000
# toppra grid step along q* (Radians); 0.0025 rad of path angle is 0.5 mm of tip travel at r = 0.2 m.
DEFAULT_GRID_STEP_RAD = 0.0025
# |q(2 pi) - q(0)| above this (Radians) means the joint path is not periodic.
_PERIOD_TOL_RAD = 1e-6
# IK samples of the joint path are at most this fraction of the tip's horizontal distance to P
# apart (in path length), where the joints turn fastest (as nm_gym.path's continuation).
_SAMPLE_FRACTION_OF_P_DISTANCE = 0.05

# Interior points per interval (+1) at which a position-dependent rate bound is held.
_RATE_BOUND_SAMPLES = 9
# ... where it is at least this fraction of max_path_rate (toppra's solver fails on smaller).
_RATE_BOUND_MIN_FRACTION = 1e-3

_N_ACTIVE = len(ACTIVE_JOINT_NAMES)
_DEFAULTS = EnvParams()  # the env's defaults (the study's settings)


@dataclass(frozen=True)
class TimeOptimalPlan:
    """A time-optimal rest-to-rest profile on the grid ``q*_0 = 0 < ... < q*_N = end``.

    Between grid points the path acceleration is constant (toppra's model), so
    ``qdot*^2`` is linear in ``q*`` and ``qdot*`` linear in time.

    Attributes:
        q_star_rad: (N+1,) grid (Radians of path angle).
        path_rate_rad_s: (N+1,) ``qdot*`` at the grid points (rad/s); 0 at both ends.
        path_accel_rad_s2: (N,) ``qddot*`` on each interval (rad/s^2).
        time_s: (N+1,) time at the grid points (Seconds), from 0.
        radius_m: circle radius (Metres).
        caps: the caps it was planned for.
        joint_peak_speeds_rad_s: (6,) planned peak ``|qdot_i|`` per joint, S1 S2 E1 E2 W1 W2.
        joint_peak_torques_nm: (6,) planned peak ``|tau_i|`` per joint (N m), at both
            ends of every interval with that interval's acceleration.
        work_j: planned integral of ``sum_i |tau_i qdot_i|`` (Joules), trapezoidal per interval.
        end_distance_m: the path's arc length from the start to the end (Metres); ``None``:
            ``radius_m * end`` (a circle).
    """

    q_star_rad: NDArray[np.float64]
    path_rate_rad_s: NDArray[np.float64]
    path_accel_rad_s2: NDArray[np.float64]
    time_s: NDArray[np.float64]
    radius_m: float
    caps: Caps
    joint_peak_speeds_rad_s: NDArray[np.float64]
    joint_peak_torques_nm: NDArray[np.float64]
    work_j: float
    end_distance_m: float | None = None

    @property
    def duration_s(self) -> float:
        """Planned time from rest to rest (Seconds)."""
        return float(self.time_s[-1])

    @property
    def end_rad(self) -> float:
        """Planned final ``q*`` (Radians)."""
        return float(self.q_star_rad[-1])

    @property
    def distance_m(self) -> float:
        """Planned distance along the path (Metres): its arc length to the final q* (radius * q* on a circle)."""
        return self.radius_m * self.end_rad if self.end_distance_m is None else float(self.end_distance_m)

    @property
    def peak_path_rate_rad_s(self) -> float:
        """Largest planned ``qdot*`` (rad/s)."""
        return float(self.path_rate_rad_s.max())

    @property
    def peak_joint_speed_rad_s(self) -> float:
        """Planned peak over joints of ``|qdot_i|`` (rad/s)."""
        return float(self.joint_peak_speeds_rad_s.max())

    @property
    def peak_joint_torque_nm(self) -> float:
        """Planned peak over joints of ``|tau_i|`` (N m)."""
        return float(self.joint_peak_torques_nm.max())

    def path_rate_at(self, q_star_rad: ArrayLike) -> NDArray[np.float64]:
        """Planned ``qdot*`` (rad/s) at path positions (Radians); 0 outside ``[0, end]``."""
        s = np.asarray(q_star_rad, dtype=np.float64)
        x = np.interp(s, self.q_star_rad, self.path_rate_rad_s**2, left=0.0, right=0.0)  # qdot*^2 is piecewise linear
        return np.sqrt(np.maximum(x, 0.0))

    def time_at(self, q_star_rad: ArrayLike) -> NDArray[np.float64]:
        """Planned time (Seconds) at which the path position ``q_star_rad`` is reached (clipped to the plan)."""
        s = np.clip(np.asarray(q_star_rad, dtype=np.float64), 0.0, self.end_rad)
        k = np.clip(np.searchsorted(self.q_star_rad, s, side="right") - 1, 0, self.q_star_rad.size - 2)
        sd0 = self.path_rate_rad_s[k]
        sd = np.sqrt(np.maximum(np.interp(s, self.q_star_rad, self.path_rate_rad_s**2), 0.0))
        denom = sd0 + sd
        # Constant acceleration: dt = 2 ds / (qdot*_0 + qdot*_1); 0/0 only at q* = 0 from rest.
        dt = np.divide(2.0 * (s - self.q_star_rad[k]), denom, out=np.zeros_like(s), where=denom > 0.0)
        return self.time_s[k] + dt

    def state_at_time(self, time_s: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Planned ``(q*, qdot*)`` (Radians, rad/s) at times (Seconds); at rest after the end."""
        t = np.clip(np.asarray(time_s, dtype=np.float64), 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self.time_s, t, side="right") - 1, 0, self.time_s.size - 2)
        tau = t - self.time_s[k]
        sd0, u = self.path_rate_rad_s[k], self.path_accel_rad_s2[k]
        s = np.minimum(self.q_star_rad[k] + sd0 * tau + 0.5 * u * tau * tau, self.end_rad)
        sd = np.maximum(sd0 + u * tau, 0.0)
        return s, sd

    def summary(self) -> dict[str, float]:
        """The planned figures, plain floats (JSON-ready)."""
        return {
            "duration_s": self.duration_s,
            "distance_m": self.distance_m,
            "peak_path_rate_rad_s": self.peak_path_rate_rad_s,
            "peak_joint_speed_rad_s": self.peak_joint_speed_rad_s,
            "peak_joint_torque_nm": self.peak_joint_torque_nm,
            "work_j": float(self.work_j),
        }


class TimeOptimal:
    """Time-optimal speed profiles along the env's path from its start, on the env's MuJoCo model.

    Build it from the env's settings with :meth:`from_params` (or :meth:`from_env`): the
    env's own path object and start pose (any shape, closest approach and start phase).
    The defaults below are the env's; without ``path`` the study's circle is built from
    ``initial_qpos_deg`` as the env does.

    Args:
        radius_m: circle radius (Metres), the env's ``radius`` (the semi-axis towards P of
            an ellipse; the plans carry it for the policies' check).
        initial_qpos_deg: initial pose, 7 values S1..W2 (Degrees; S3 = 0), the env's
            ``initial_qpos_deg``; without ``path`` the circle is built from it as the env
            does and the start pose is this pose.
        path: the env's path (``env.path``), or ``None`` for the study's circle.
        start_qpos_rad: with ``path``: the env's start pose (6,) (``env.start_qpos_rad``,
            active joints, Radians) at ``q* = start_phase_rad``.
        start_phase_rad: with ``path``: the env's ``start_phase_rad``; the plans' path
            parameter is ``q* - start_phase_rad``.
        gravity: the env's ``gravity`` (default off, as in the study).
        armature: the env's ``armature`` (motor inertia added to the joint inertia).
        lap_samples: IK samples over one lap for the joint path spline.
        grid_step_rad: toppra grid step along ``q*`` (Radians) of the first solve.
        control_dt_s: the env's ``control_dt`` (Seconds): align plans to it (see
            :meth:`plan`); ``None`` keeps the fine-grid, continuous-time plan.
        align_iterations: re-solves on the control-instant grid. Where torque caps
            bind, the grid's times settle to within about 1e-5 s of ``k control_dt_s``
            in 3; where speed caps bind near the singularity they keep moving by a few
            hundredths of a second between re-solves (the plan stays valid; its steps
            are then only roughly one control step long).

    Raises:
        NmGymError: bad arguments, or the joint path of a path that misses P is not
            periodic over one lap.
        UnreachablePathError: the arm cannot follow the path (from ``joint_path``).
    """

    def __init__(
        self,
        *,
        radius_m: float = _DEFAULTS.radius,
        initial_qpos_deg: ArrayLike = _DEFAULTS.initial_qpos_deg,
        gravity: bool = _DEFAULTS.gravity,
        armature: bool = _DEFAULTS.armature,
        lap_samples: int = DEFAULT_LAP_SAMPLES,
        grid_step_rad: float = DEFAULT_GRID_STEP_RAD,
        control_dt_s: float | None = _DEFAULTS.control_dt,
        align_iterations: int = DEFAULT_ALIGN_ITERATIONS,
        path: TipPath | None = None,
        start_qpos_rad: ArrayLike | None = None,
        start_phase_rad: float = 0.0,
    ) -> None:
        if not math.isfinite(radius_m) or radius_m <= 0.0:
            raise NmGymError(f"radius_m must be a positive finite number, got {radius_m!r}")
        if not math.isfinite(grid_step_rad) or not 0.0 < grid_step_rad <= 0.1:
            raise NmGymError(f"grid_step_rad must lie in (0, 0.1] rad, got {grid_step_rad!r}")
        if control_dt_s is not None and (not math.isfinite(control_dt_s) or control_dt_s <= 0.0):
            raise NmGymError(f"control_dt_s must be None or a positive finite number of seconds, got {control_dt_s!r}")
        if (
            isinstance(align_iterations, bool)
            or not isinstance(align_iterations, (int, np.integer))
            or align_iterations < 1
        ):
            raise NmGymError(f"align_iterations must be a positive integer, got {align_iterations!r}")
        if isinstance(lap_samples, bool) or not isinstance(lap_samples, (int, np.integer)) or lap_samples < 64:
            raise NmGymError(f"lap_samples must be an integer >= 64, got {lap_samples!r}")
        q_deg = np.asarray(initial_qpos_deg, dtype=np.float64)
        if (
            q_deg.shape != (len(JOINT_NAMES),)
            or not np.all(np.isfinite(q_deg))
            or q_deg[JOINT_NAMES.index("S3")] != 0.0
        ):
            raise NmGymError(
                f"initial_qpos_deg must hold 7 finite angles S1..W2 (Degrees) with S3 = 0, got {initial_qpos_deg!r}"
            )
        self.radius_m = float(radius_m)
        self.grid_step_rad = float(grid_step_rad)
        self.control_dt_s = None if control_dt_s is None else float(control_dt_s)
        self.align_iterations = int(align_iterations)
        self.gravity, self.armature = bool(gravity), bool(armature)
        # The env's model (scene=True as in the env; the floor does not enter inverse dynamics).
        self.model = load_model(gravity=self.gravity, armature=self.armature, scene=True)
        self.kin = PA10Kinematics(self.model)
        if path is None:
            if start_qpos_rad is not None or start_phase_rad != 0.0:
                raise NmGymError("start_qpos_rad and start_phase_rad need the path they start on (path=...)")
            q0 = np.deg2rad(limits_of(q_deg))
            path = CirclePath.from_joint_angles(self.kin, q0, self.radius_m)
        else:
            if not isinstance(path, TipPath):
                raise NmGymError(f"path must be a nm_gym.path.TipPath, got {path!r}")
            if start_qpos_rad is None:
                raise NmGymError("a path needs its start pose: start_qpos_rad (6 active-joint angles, Radians)")
            q0 = np.array(start_qpos_rad, dtype=np.float64)
            if q0.shape != (_N_ACTIVE,) or not np.all(np.isfinite(q0)):
                raise NmGymError(f"start_qpos_rad must hold 6 finite angles S1..W2 (Radians), got {start_qpos_rad!r}")
            if isinstance(start_phase_rad, bool) or not isinstance(start_phase_rad, (int, float, np.floating)) or not math.isfinite(start_phase_rad):
                raise NmGymError(f"start_phase_rad must be a finite number of radians, got {start_phase_rad!r}")
        self.path = path
        self.start_phase_rad = float(start_phase_rad)
        self.q0_rad = q0
        # A path through P ends STOP_SHORT_OF_P_M before the next P (q* = 0 mod 2 pi there);
        # one that misses it is a closed lap.
        self.through_p = path.closest_approach_m < THROUGH_P_TOLERANCE_M
        if self.through_p:
            p_next = PERIOD_RAD * math.ceil(self.start_phase_rad / PERIOD_RAD)
            if p_next <= self.start_phase_rad:
                p_next += PERIOD_RAD
            self.max_end_rad = p_next - STOP_SHORT_OF_P_M / path.speed_m_per_rad(0.0) - self.start_phase_rad
        else:
            self.max_end_rad = math.inf
        span = PERIOD_RAD if not self.through_p else self.max_end_rad
        lap = self._sample_grid(span, int(lap_samples))
        q_lap = joint_path(self.kin, path, q0, self.start_phase_rad + lap)
        if self.through_p:
            self.spline = CubicSpline(lap, q_lap, bc_type="not-a-knot")
        else:
            gap = float(np.max(np.abs(q_lap[-1] - q_lap[0])))
            if gap > _PERIOD_TOL_RAD:
                raise NmGymError(f"the joint path does not close after one lap (|q(2 pi) - q(0)| = {gap:.3e} rad)")
            q_lap[-1] = q_lap[0]  # exact closure for the periodic spline
            self.spline = CubicSpline(lap, q_lap, bc_type="periodic")

    def _sample_grid(self, span_rad: float, lap_samples: int) -> NDArray[np.float64]:
        """IK sample positions on ``[0, span_rad]`` (path angle from the start, Radians).

        The uniform grid of ``lap_samples`` per lap, each step split where it is longer than
        :data:`_SAMPLE_FRACTION_OF_P_DISTANCE` of the tip's horizontal distance to P (in path
        length) at the current sample (approaching P the distance then shrinks by at most 5 %
        per sample); far from P (the study's task) the uniform grid itself.
        """
        n = max(math.ceil((lap_samples - 1) * span_rad / PERIOD_RAD), 4)
        base = np.linspace(0.0, span_rad, n + 1)
        p = self.path.singular_point_m
        out = [base[:1]]
        for a, b in itertools.pairwise(base):
            pieces = [float(a)]
            while True:
                s = self.start_phase_rad + pieces[-1]
                x = self.path.position(s)
                allowed = _SAMPLE_FRACTION_OF_P_DISTANCE * math.hypot(x[0] - p[0], x[1] - p[1]) / self.path.speed_m_per_rad(s)
                if pieces[-1] + allowed >= b:
                    break
                pieces.append(pieces[-1] + max(allowed, 1e-9))
            out.append(np.array([*pieces[1:], float(b)]))
        return np.concatenate(out)

    # -- distance along the path ---------------------------------------------------------------
    def distance_at(self, end_rad: float) -> float:
        """Arc length (Metres) from the start to path angle ``end_rad`` past it (Radians)."""
        if isinstance(self.path, CirclePath):
            return self.path.radius_m * float(end_rad)
        return float(self.path.distance_between_m(self.start_phase_rad, self.start_phase_rad + float(end_rad)))

    def end_of(self, distance_m: float) -> float:
        """The path angle past the start (Radians) at which ``distance_m`` (Metres, >= 0) is travelled."""
        if isinstance(self.path, CirclePath):
            return float(distance_m) / self.path.radius_m  # exactly the study's q* = d / r
        if distance_m <= 0.0:
            return 0.0
        lap_m = self.distance_at(PERIOD_RAD)
        laps = math.floor(distance_m / lap_m)
        rest = distance_m - laps * lap_m
        if rest <= 0.0:
            return laps * PERIOD_RAD
        return laps * PERIOD_RAD + float(brentq(lambda u: self.distance_at(u) - rest, 0.0, PERIOD_RAD, xtol=1e-13))

    def _end_rad(self, distance_m: float) -> float:
        """:meth:`end_of`, clipped to :attr:`max_end_rad`."""
        return min(self.end_of(distance_m), self.max_end_rad)

    @property
    def max_distance_m(self) -> float:
        """The farthest a plan can go (Metres): to just short of P on a path through P, else unbounded."""
        return self.distance_at(self.max_end_rad) if math.isfinite(self.max_end_rad) else math.inf

    @classmethod
    def from_params(cls, params: EnvParams, **kwargs: Any) -> TimeOptimal:
        """A planner for the path, start, model and control step of the env ``params`` describe.

        The path and start pose are the env's own (``env.path``, ``env.start_qpos_rad`` of
        the env built from ``params``): any ``path_shape``, ``ellipse_ratio``,
        ``singular_distance_m`` and ``start_phase_rad``.

        Args:
            params: the env's settings; its nominal start pose is used (a plan is not
                valid for ``initial_qpos_noise_deg > 0``).
            **kwargs: ``lap_samples``, ``grid_step_rad``, ``align_iterations``, or
                ``control_dt_s=None`` for continuous plans.

        Raises:
            NmGymError: ``params`` is not an ``EnvParams``, or has viscous friction (torque
                linear in ``qdot*``, which toppra's torque model ``a qddot* + b qdot*^2 + c``
                cannot hold), or the env rejects it.
        """
        if not isinstance(params, EnvParams):
            raise NmGymError(f"params must be an EnvParams, got {params!r}")
        if params.viscous_friction:
            raise NmGymError(
                "TimeOptimal cannot model viscous friction (torque linear in qdot*); use viscous_friction=False"
            )
        kwargs.setdefault("control_dt_s", params.control_dt)
        # The env itself builds its path and start pose (one source for both).
        env = PA10CircleTrackingEnv.from_params(params.replace(render_mode=None))
        try:
            path, q_start = env.path, env.start_qpos_rad
        finally:
            env.close()
        return cls(
            radius_m=params.radius,
            initial_qpos_deg=params.initial_qpos_deg,
            gravity=params.gravity,
            # The physics modes' plant has the motor inertias (nm_gym.physics.plant_model).
            armature=params.armature or params.dynamics != "kinematic",
            path=path,
            start_qpos_rad=q_start,
            start_phase_rad=params.start_phase_rad,
            **kwargs,
        )

    @classmethod
    def from_env(cls, env: gym.Env, **kwargs: Any) -> TimeOptimal:
        """:meth:`from_params` with ``env``'s settings (``env`` may be wrapped)."""
        return cls.from_params(env.unwrapped.params, **kwargs)  # type: ignore[attr-defined]

    # -- dynamics and path ---------------------------------------------------------------------
    def inverse_dynamics(
        self, q_rad: NDArray[np.float64], qdot_rad_s: NDArray[np.float64], qddot_rad_s2: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Joint torques (6,) (N m) ``M qddot + c (+ gravity) (+ armature qddot)``.

        :meth:`nm_gym.kinematics.PA10Kinematics.inverse_dynamics`, the env's tracker's own.
        """
        return self.kin.inverse_dynamics(q_rad, qdot_rad_s, qddot_rad_s2)

    def geometric_path(self, end_rad: float) -> PeriodicJointPath:
        """The joint path for ``0 <= q* <= end_rad`` (toppra's geometric path)."""
        return PeriodicJointPath(self.spline, end_rad)

    def _constraints(
        self, caps: Caps, grid: NDArray[np.float64], rate_bound: RateBound | None = None
    ) -> list[toppra.constraint.Constraint]:
        out: list[toppra.constraint.Constraint] = []
        if caps.joint_speed_rad_s is not None:
            vlim = np.array(caps.joint_speed_rad_s)
            out.append(toppra.constraint.JointVelocityConstraint(vlim))
            # Inside intervals: about every half fine-grid step on the longest interval.
            longest = float(np.max(np.diff(grid)))
            out.append(
                IntervalJointVelocityConstraint(vlim, min(max(math.ceil(2.0 * longest / self.grid_step_rad), 2), 64))
            )
        if caps.joint_torque_nm is not None:
            tau = np.array(caps.joint_torque_nm)
            out.append(
                toppra.constraint.JointTorqueConstraint(
                    self.inverse_dynamics,
                    np.column_stack((-tau, tau)),
                    np.zeros(_N_ACTIVE),
                    # Interpolation also holds the caps at the far end of each interval.
                    discretization_scheme=toppra.constraint.DiscretizationType.Interpolation,
                )
            )
        if caps.max_path_rate_rad_s is not None or rate_bound is not None:
            top = math.inf if caps.max_path_rate_rad_s is None else caps.max_path_rate_rad_s
            out.append(PathRateConstraint(top, rate_bound))
        if rate_bound is not None:
            floor = _RATE_BOUND_MIN_FRACTION * (caps.max_path_rate_rad_s or 1.0)
            out.append(IntervalPathRateConstraint(rate_bound, _RATE_BOUND_SAMPLES, floor))
        return out

    # -- planning ------------------------------------------------------------------------------
    def plan(self, distance_m: float, caps: Caps, *, rate_bound: RateBound | None = None) -> TimeOptimalPlan:
        """The time-optimal rest-to-rest profile over ``distance_m`` along the circle.

        First on a uniform grid of at most ``grid_step_rad``. With ``control_dt_s`` set,
        the plan is then re-solved on the grid of its own positions at the control
        instants ``k control_dt_s`` (repeated ``align_iterations`` times, so that each
        interval takes about one control step): its path acceleration is then constant
        over each control step, as the env's linear command blend makes it, and toppra's
        interpolation scheme holds the torque caps at the end of each step with that
        step's acceleration, where the env samples them. On the fine grid the
        acceleration varies inside a step, and the blend (which applies its average)
        overshoots torque caps by a few per cent where ``qddot*`` changes fast.

        Args:
            distance_m: tip travel along the path (Metres), > 0, at most :attr:`max_distance_m`;
                its end is :meth:`end_of` (``distance / radius`` on a circle).
            caps: the limits to respect.
            rate_bound: an extra position-dependent cap on ``qdot*`` (rad/s) of the grid
                (:data:`~nm_gym.baselines.time_optimal.constraints.RateBound`), e.g. the env's ramp.

        Returns:
            The plan.

        Raises:
            NmGymError: bad distance, or toppra finds no feasible profile (e.g. a torque
                cap below the gravity torque).
        """
        if not isinstance(caps, Caps):
            raise NmGymError(f"caps must be a Caps, got {caps!r}")
        if not math.isfinite(distance_m) or distance_m <= 0.0:
            raise NmGymError(f"distance_m must be a positive finite number, got {distance_m!r}")
        if distance_m > self.max_distance_m:
            raise NmGymError(
                f"distance_m = {distance_m!r} m passes P (the path goes through it); at most {self.max_distance_m:.6g} m"
            )
        return self._with_figures(self._profile(self._end_rad(distance_m), caps, rate_bound))

    def _profile(self, end_rad: float, caps: Caps, rate_bound: RateBound | None = None) -> TimeOptimalPlan:
        """The plan of :meth:`plan` without its planned figures (peaks and work are NaN)."""
        if self.control_dt_s is None:
            step = self.grid_step_rad
        else:
            # The first solve only seeds the control-instant grid: a coarser grid will do.
            step = max(self.grid_step_rad, _ALIGN_SEED_STEP_RAD, end_rad / _ALIGN_SEED_MAX_INTERVALS)
        n = max(math.ceil(end_rad / step), 4)
        plan = self._solve(np.linspace(0.0, end_rad, n + 1), caps, rate_bound)
        if self.control_dt_s is not None:
            for _ in range(self.align_iterations):
                plan = self._solve(self._control_grid(plan, self.control_dt_s), caps, rate_bound)
        return plan

    @staticmethod
    def _control_grid(plan: TimeOptimalPlan, dt_s: float) -> NDArray[np.float64]:
        """The plan's positions at ``0, dt, 2 dt, ...`` and its end (strictly increasing)."""
        n = math.floor(plan.duration_s / dt_s)
        s, _ = plan.state_at_time(dt_s * np.arange(n + 1))
        grid = list(np.maximum.accumulate(s))
        # A final remainder shorter than a third of a step joins the last step.
        if len(grid) > 2 and plan.end_rad - grid[-1] < (grid[-1] - grid[-2]) / 3.0:
            grid[-1] = plan.end_rad
        else:
            grid.append(plan.end_rad)
        out = np.array(grid)
        keep = np.concatenate(([True], np.diff(out) > 1e-12 * max(plan.end_rad, 1.0)))
        out = out[keep]
        out[-1] = plan.end_rad
        if out.size < 5:  # too short for a control step: keep a fine grid
            return np.linspace(0.0, plan.end_rad, 5)
        return out

    def _solve(
        self, grid: NDArray[np.float64], caps: Caps, rate_bound: RateBound | None = None
    ) -> TimeOptimalPlan:
        """toppra on ``grid`` (Radians), rest to rest."""
        end = float(grid[-1])
        instance = toppra.algorithm.TOPPRA(
            self._constraints(caps, grid, rate_bound), self.geometric_path(end), gridpoints=grid, solver_wrapper="seidel"
        )
        _, sd, _ = instance.compute_parameterization(0.0, 0.0)
        if sd is None or not np.all(np.isfinite(sd)):
            raise NmGymError(
                f"toppra found no feasible profile for {self.distance_at(end)} m under {caps} "
                f"({instance.problem_data.return_code})"
            )
        sd = np.maximum(np.asarray(sd, dtype=np.float64), 0.0)
        sd[0] = sd[-1] = 0.0
        x = sd * sd
        ds = np.diff(grid)
        # Accelerations consistent with the returned speeds (toppra trims x after each step).
        u = np.diff(x) / (2.0 * ds)
        dt = 2.0 * ds / (sd[:-1] + sd[1:])
        time = np.concatenate(([0.0], np.cumsum(dt)))
        nan = np.full(_N_ACTIVE, np.nan)
        end_distance = None if isinstance(self.path, CirclePath) else self.distance_at(end)
        return TimeOptimalPlan(grid, sd, u, time, self.radius_m, caps, nan, nan, math.nan, end_distance)

    def _with_figures(self, plan: TimeOptimalPlan) -> TimeOptimalPlan:
        """``plan`` with its planned per-joint peak speeds, peak torques and work."""
        grid, sd, u, dt = plan.q_star_rad, plan.path_rate_rad_s, plan.path_accel_rad_s2, np.diff(plan.time_s)
        q, qs, qss = self.spline(grid), self.spline(grid, 1), self.spline(grid, 2)
        qdot = qs * sd[:, None]
        peaks_v = np.abs(qdot).max(axis=0)
        peaks_tau = np.zeros(_N_ACTIVE)
        work = 0.0
        for k in range(grid.size - 1):
            power = []
            for i in (k, k + 1):  # both ends of interval k, with its acceleration u[k]
                tau = self.inverse_dynamics(q[i], qdot[i], qs[i] * u[k] + qss[i] * sd[i] ** 2)
                np.maximum(peaks_tau, np.abs(tau), out=peaks_tau)
                power.append(float(np.abs(tau * qdot[i]).sum()))
            work += 0.5 * dt[k] * (power[0] + power[1])
        return dataclasses.replace(plan, joint_peak_speeds_rad_s=peaks_v, joint_peak_torques_nm=peaks_tau, work_j=work)

    def min_time(self, distance_m: float, caps: Caps, *, rate_bound: RateBound | None = None) -> float:
        """Shortest rest-to-rest time (Seconds) to travel ``distance_m`` (Metres, >= 0) under ``caps``.

        ``rate_bound``: an extra position-dependent cap on ``qdot*``, as in :meth:`plan`.
        """
        if math.isfinite(distance_m) and distance_m == 0.0:
            return 0.0
        if not isinstance(caps, Caps):
            raise NmGymError(f"caps must be a Caps, got {caps!r}")
        if not math.isfinite(distance_m) or distance_m < 0.0:
            raise NmGymError(f"distance_m must be a non-negative finite number, got {distance_m!r}")
        if distance_m > self.max_distance_m:
            return math.inf  # past P on a path through it: not reachable
        return self._profile(self._end_rad(distance_m), caps, rate_bound).duration_s

    def ceiling(
        self, duration_s: float = _DEFAULTS.duration, caps: Caps | None = None, *, xtol_m: float = 1e-5
    ) -> float:
        """Largest distance (Metres) reachable from rest to rest within ``duration_s`` under ``caps``.

        Solves ``min_time(d) = duration_s`` for ``d`` (Brent's method; ``min_time`` is
        increasing in ``d``).

        Args:
            duration_s: time budget (Seconds), the env's ``duration``.
            caps: the limits (default: :meth:`Caps.pa10`).
            xtol_m: tolerance on the distance (Metres).
        """
        return self.ceiling_plan(duration_s, caps, xtol_m=xtol_m).distance_m

    def ceiling_plan(
        self,
        duration_s: float = _DEFAULTS.duration,
        caps: Caps | None = None,
        *,
        xtol_m: float = 1e-5,
        rate_bound: RateBound | None = None,
        distance_guess_m: float | None = None,
    ) -> TimeOptimalPlan:
        """The plan of :meth:`ceiling`: the farthest rest-to-rest plan that fits in ``duration_s``.

        Args:
            duration_s: time budget (Seconds).
            caps: the limits (default: :meth:`Caps.pa10`).
            xtol_m: tolerance on the distance (Metres).
            rate_bound: an extra position-dependent cap on ``qdot*``, as in :meth:`plan`.
            distance_guess_m: a nearby distance (Metres) to bracket from (saves solves), or
                ``None`` to bracket from one lap.
        """
        caps = Caps.pa10() if caps is None else caps
        if not math.isfinite(duration_s) or duration_s <= 0.0:
            raise NmGymError(f"duration_s must be a positive finite number, got {duration_s!r}")

        def min_time(dist: float) -> float:
            return self.min_time(dist, caps, rate_bound=rate_bound)

        if math.isfinite(self.max_distance_m) and min_time(self.max_distance_m) <= duration_s:
            # A path through P: the plan that stops at P fits the budget, and none goes past P.
            return self._with_figures(self._profile(self.max_end_rad, caps, rate_bound))
        if distance_guess_m is not None and math.isfinite(distance_guess_m) and distance_guess_m > 0.0:
            distance_guess_m = min(distance_guess_m, 0.98 * self.max_distance_m)
            # Bracket around the guess, widening by 2 % steps.
            lo, hi = 0.99 * distance_guess_m, 1.01 * distance_guess_m
            while min_time(hi) <= duration_s:
                lo, hi = hi, min(hi * 1.02, self.max_distance_m)
            while lo > 0.0 and min_time(lo) > duration_s:
                lo, hi = lo / 1.02, lo
        else:
            # Bracket: one lap's rest-to-rest time gives a first guess; grow until too long.
            lap_m = min(self.distance_at(PERIOD_RAD), 0.5 * self.max_distance_m)
            hi = min(lap_m * max(duration_s / min_time(lap_m), 1e-3) * 1.5, self.max_distance_m)
            while min_time(hi) <= duration_s:
                hi *= 2.0  # never past max_distance_m: min_time is inf there
            lo = 0.0
        d = brentq(lambda dist: min_time(dist) - duration_s, lo, hi, xtol=xtol_m)
        plan = self._profile(self._end_rad(d), caps, rate_bound)
        # Brent returns a point within xtol of the root, possibly just past it (or past a
        # small jump of an aligned min_time): back off until the plan fits the budget.
        back_off = xtol_m
        while plan.duration_s > duration_s:
            plan = self._profile(self._end_rad(max(d - back_off, 0.5 * d)), caps, rate_bound)
            back_off *= 2.0
        return self._with_figures(plan)


# Positions of the planner's and the env's paths agree to this (Metres) where they are the same path.
_SAME_PATH_TOL_M = 1e-9


def planner_follows_env(planner: TimeOptimal, env: Any) -> bool:
    """Whether ``planner`` follows the path of ``env`` (unwrapped, after ``reset``) from the env's start.

    Compares the two paths' positions at 13 points of a lap, the start pose and the start phase.
    """
    ours, theirs = planner.path, env.path
    for s in np.linspace(0.0, 2.0 * math.pi, 13):
        if np.linalg.norm(np.asarray(ours.position(s)) - np.asarray(theirs.position(s))) > _SAME_PATH_TOL_M:
            return False
    # A physics mode's tracker is the simulated arm (sagging under gravity): the plan follows its reference.
    tracker = getattr(env.tracker, "reference", None) or env.tracker
    start = np.asarray(getattr(tracker, "q_rad", planner.q0_rad))
    phase = float(getattr(planner, "start_phase_rad", 0.0))
    return bool(np.allclose(planner.q0_rad, start, atol=1e-9)) and math.isclose(tracker.q_star_rad, phase, abs_tol=1e-12)

