"""Tip paths: the interface the tracker follows, the study's circle, ellipses, and IK along them.

A path (:class:`TipPath`, in the style of mink's ``Task``: the loop asks the object, never
a formula) gives at path parameter ``q*`` (Radians) the desired tip position ``x_d(q*)``
(base frame, Metres), its tangent ``d x_d / d q*`` (m/rad) and the tangent's derivative
(m/rad^2), the held tip orientation, the distance travelled along it from ``q* = 0``
(Metres), whether it is closed (period ``2 pi``) and points for drawing. The fast special
case the tracker needs (plain-float tuples of the desired point's position, velocity and
acceleration, :meth:`TipPath.reference_floats` / :meth:`TipPath.acceleration_floats`)
lives inside each path object.

The study's circle (docs/reconstruction.md, "The circle and P") lies in the horizontal
plane through the initial tip; ``x_a`` is the horizontal unit vector from the initial
wrist centre towards the S1 axis, ``z_a`` is base z, ``y_a = z_a x x_a``; the centre is
``-radius * x_a`` from the initial tip, so the path starts at the tip and its point
nearest the shoulder singularity P is the start point, 0.0702 m from P. The tip
orientation is held at its initial value. :class:`EllipsePath` keeps the frame and the
vertex: semi-axis ``radius`` along ``x_a``, ``ellipse_ratio * radius`` along ``y_a``.
``singular_distance_m`` moves either along ``x_a`` so that its closest approach to P (its
point at ``q* = 0``) is that distance (0: the path passes through P). ``plane_tilt_rad``
rotates the plane about ``x_a`` (the vertex and P stay where they are, and so does the
closest approach): a path that climbs or falls as it leaves P's side.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy.special import ellipe, ellipeinc

from nm_gym.errors import NmGymError, UnreachablePathError
from nm_gym.kinematics import PA10Kinematics, solve_ik

# Below this horizontal distance from the S1 axis (Metres) x_a is undefined.
_MIN_AXIS_DISTANCE_M = 1e-9
# The largest rotation of a path's plane about x_a (Radians): beyond it the plane is a tilted one seen from the other side.
MAX_PLANE_TILT_RAD = 0.5 * math.pi
# The period of a closed path in q* (Radians).
PERIOD_RAD = 2.0 * math.pi
# Shapes of the env's path_shape argument.
PATH_SHAPES: tuple[str, ...] = ("circle", "ellipse")
# A path whose closest approach to P is below this (Metres) passes through P.
THROUGH_P_TOLERANCE_M = 1e-9
# Checks of a path through P stop this far (Metres of path) short of P on either side.
STOP_SHORT_OF_P_M = 1e-5
# IK continuation moves the joints by at most this per internal step (Radians), when asked to.
MAX_JOINT_STEP_RAD = 0.05
# check_lap's coarse pass (a lap in coarse steps; the fine check only where it is needed). Its
# continuation steps move a joint by at most COARSE_CHECK_MAX_JOINT_STEP_RAD (predicted) and the
# tip by at most COARSE_CHECK_P_DISTANCE_FRACTION of its distance to P (three times the fine
# check's, so near P the steps still shrink with the distance). It stands for the fine check
# only on a path that does not pass through P, with every joint COARSE_CHECK_JOINT_MARGIN_RAD
# inside its limits at every step (two steps' motion, so no excursion between steps reaches a
# limit) and, at every sample, abs(det J) over the wrist centre's horizontal distance to the S1
# axis (the shoulder factor of det J, docs/singularity.md) at least
# COARSE_CHECK_MIN_DET_J_OVER_AXIS_DISTANCE_M2 (the study's start has 0.0109 / 0.0702 = 0.155
# m^2), so no elbow or wrist singularity lies near the path, where det J could change sign
# and back between steps unseen.
COARSE_CHECK_MAX_JOINT_STEP_RAD = 0.15
COARSE_CHECK_P_DISTANCE_FRACTION = 0.15
COARSE_CHECK_JOINT_MARGIN_RAD = 2.0 * COARSE_CHECK_MAX_JOINT_STEP_RAD
COARSE_CHECK_MIN_DET_J_OVER_AXIS_DISTANCE_M2 = 0.02
# Its Newton tolerance (Metres and Radians; the fine check's is 1e-12): a pass that only
# screens needs no more, and it saves about one Newton iteration a sample.
COARSE_CHECK_IK_TOL_M = 1e-9
# Internal continuation steps allowed per call before the path is declared unreachable.
_MAX_CONTINUATION_STEPS = 200_000
# The straight move of the tip to a path's start point: steps of at most this (Metres) and
# at most this fraction of the tip's distance to P (where the joints turn fastest).
_START_MOVE_STEP_M = 2e-3
_START_MOVE_FRACTION_OF_P_DISTANCE = 0.05


class TipPath(ABC):
    """A tip path ``x_d(q*)`` in the base frame, with a held tip orientation.

    Implementations provide the attributes ``rot_base_tip`` (held tip orientation, (3, 3))
    and ``singular_point_m`` (P (3,), base frame: the point of the path's plane where the
    wrist centre meets the S1 axis), and the abstract methods. ``q*`` is in Radians.
    """

    rot_base_tip: NDArray[np.float64]
    singular_point_m: NDArray[np.float64]
    #: Periodic in q* with period :data:`PERIOD_RAD`.
    closed: ClassVar[bool] = True

    @abstractmethod
    def position(self, q_star_rad: float) -> NDArray[np.float64]:
        """Desired tip position ``x_d(q*)`` (3,), base frame (Metres)."""

    @abstractmethod
    def tangent(self, q_star_rad: float) -> NDArray[np.float64]:
        """Translational tangent ``t_v* = d x_d / d q*`` (3,) (Metres per radian)."""

    @abstractmethod
    def tangent_derivative(self, q_star_rad: float) -> NDArray[np.float64]:
        """``d t_v* / d q*`` (3,) (Metres per radian squared)."""

    @abstractmethod
    def distance_m(self, q_star_rad: float) -> float:
        """Arc length from ``q* = 0`` to ``q*`` (Metres; negative for ``q* < 0``)."""

    # -- derived, overridable for speed --------------------------------------------------------
    def distance_between_m(self, q_star_from_rad: float, q_star_to_rad: float) -> float:
        """Arc length from one path position to another (Metres, signed)."""
        return self.distance_m(q_star_to_rad) - self.distance_m(q_star_from_rad)

    def speed_m_per_rad(self, q_star_rad: float) -> float:
        """``|d x_d / d q*|`` (m/rad): the tip's speed along the path per unit path rate."""
        return float(np.linalg.norm(self.tangent(q_star_rad)))

    def curvature_term(self, q_star_rad: float) -> NDArray[np.float64]:
        """:meth:`tangent_derivative` (the name the trackers use)."""
        return self.tangent_derivative(q_star_rad)

    def t_star(self, q_star_rad: float) -> NDArray[np.float64]:
        """Full 6-D tangent ``t* = [t_v*; 0]`` (orientation held) used in ``jbar``."""
        return np.concatenate((self.tangent(q_star_rad), np.zeros(3)))

    def reference_floats(self, q_star_rad: float, q_star_dot_rad_s: float) -> tuple[float, ...]:
        """``(x_d, t_v* qdot*)`` as 6 plain floats: the desired point's position (m) and velocity (m/s).

        The tracker's hot path; implementations override it with plain-float arithmetic.
        """
        return (*self.position(q_star_rad).tolist(), *(self.tangent(q_star_rad) * q_star_dot_rad_s).tolist())

    def acceleration_floats(self, q_star_rad: float, q_star_dot_rad_s: float, q_star_ddot_rad_s2: float) -> tuple[float, ...]:
        """``dt_v*/dq* qdot*^2 + t_v* qddot*`` as 3 plain floats: the desired point's acceleration (m/s^2)."""
        a = self.tangent_derivative(q_star_rad) * q_star_dot_rad_s**2 + self.tangent(q_star_rad) * q_star_ddot_rad_s2
        return tuple(a.tolist())

    @property
    def closest_approach_m(self) -> float:
        """Smallest horizontal distance of the path to P (Metres), by sampling one lap."""
        points = self.sample(2001)
        p = self.singular_point_m
        return float(np.min(np.hypot(points[:, 0] - p[0], points[:, 1] - p[1])))

    def sample(self, n: int = 200) -> NDArray[np.float64]:
        """``n`` points (n, 3) of one lap, ``q*`` from 0 to ``2 pi``, for drawing."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise NmGymError(f"need at least 2 points to sample the path, got {n!r}")
        return np.array([self.position(a) for a in np.linspace(0.0, PERIOD_RAD, int(n))])


@dataclass(frozen=True)
class EllipsePath(TipPath):
    """An ellipse ``x_d(q*) = centre + radius (cos q* x_a + ellipse_ratio sin q* y_a)``, base frame.

    Attributes:
        centre_m: centre (3,), base frame (Metres).
        rot_base_circle: columns ``x_a, y_a, z_a`` (3, 3).
        radius_m: semi-axis along ``x_a`` (Metres), towards P.
        rot_base_tip: held tip orientation (3, 3).
        singular_point_m: P (3,), base frame.
        ellipse_ratio: semi-axis along ``y_a`` over ``radius_m`` (1: a circle).

    The point nearest P is ``q* = 0`` (the vertex on ``+x_a``): for a point on the ``x_a``
    axis outside the ellipse the vertex is the global minimum of the distance, whatever
    the ratio. Arc length: ``s(q*) = b E(q* | 1 - a^2/b^2)`` (the incomplete elliptic
    integral of the second kind, ``scipy.special.ellipeinc``; ``a``, ``b`` the semi-axes
    along ``x_a``, ``y_a``), wrapped per lap with the perimeter ``4 b E(1 - a^2/b^2)``.

    Raises:
        NmGymError: a radius or ratio that is not a positive finite number.
    """

    centre_m: NDArray[np.float64]
    rot_base_circle: NDArray[np.float64]
    radius_m: float
    rot_base_tip: NDArray[np.float64]
    singular_point_m: NDArray[np.float64]
    ellipse_ratio: float = 1.0
    # Plain-float copies for the hot path (centre, a x_a, b y_a) and the arc-length constants
    # (b, the parameter m = 1 - a^2/b^2, the perimeter), set by __post_init__.
    _c: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _a: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _b: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _arc: tuple[float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("radius_m", "ellipse_ratio"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not math.isfinite(value) or value <= 0.0:
                raise NmGymError(f"{name} must be a positive finite number, got {value!r}")
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        a_m, b_m = float(self.radius_m), float(self.radius_m) * float(self.ellipse_ratio)
        put("_c", tuple(np.asarray(self.centre_m, dtype=np.float64).tolist()))
        put("_a", tuple((a_m * self.rot_base_circle[:, 0]).tolist()))
        put("_b", tuple((b_m * self.rot_base_circle[:, 1]).tolist()))
        m = 1.0 - (a_m / b_m) ** 2
        put("_arc", (b_m, m, 4.0 * b_m * float(ellipe(m))))

    @property
    def reference_terms_m(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """``(centre, a x_a, b y_a)`` (base frame, Metres): the terms of :meth:`reference_floats` and
        :meth:`acceleration_floats` (``x_d = centre + cos q* a x_a + sin q* b y_a``), for their compiled
        copy (:mod:`nm_gym._physics_kernels`, held to them bit for bit by tests/test_physics.py)."""
        return self._c, self._a, self._b

    @property
    def semi_axes_m(self) -> tuple[float, float]:
        """Semi-axes along ``x_a`` and ``y_a`` (Metres)."""
        return float(self.radius_m), float(self.radius_m) * float(self.ellipse_ratio)

    @property
    def perimeter_m(self) -> float:
        """Length of one lap (Metres)."""
        return self._arc[2]

    @property
    def closest_approach_m(self) -> float:
        """Horizontal distance of the vertex ``x_d(0)`` to P (Metres), exact (class docstring)."""
        d = self.singular_point_m - self.position(0.0)
        return float(math.hypot(d[0], d[1]))

    # -- factories ------------------------------------------------------------------------------
    @classmethod
    def from_initial_pose(
        cls,
        tip_m: NDArray[np.float64],
        wrist_centre_m: NDArray[np.float64],
        rot_base_tip: NDArray[np.float64],
        radius_m: float,
        ellipse_ratio: float = 1.0,
        singular_distance_m: float | None = None,
        plane_tilt_rad: float = 0.0,
    ) -> EllipsePath:
        """The study's path from the initial tip and wrist centre (base frame).

        Args:
            tip_m, wrist_centre_m, rot_base_tip: the initial pose's tip, wrist centre and
                tip orientation (base frame).
            radius_m: semi-axis along ``x_a`` (Metres).
            ellipse_ratio: semi-axis along ``y_a`` over ``radius_m``.
            singular_distance_m: closest approach of the path to P (Metres, >= 0); None:
                the study's, the initial wrist centre's distance to the S1 axis (0.0702 m
                at the study's pose), with the path through the initial tip.
            plane_tilt_rad: the path plane's rotation about ``x_a`` (Radians, in [-pi/2,
                pi/2]; positive lifts ``y_a`` towards base ``+z``): ``y_a = cos t y_h + sin
                t z``, ``z_a = x_a x y_a``, with ``y_h`` the horizontal ``z x x_a``. The
                vertex and P stay on the ``x_a`` line, so the closest approach to P is
                unchanged (the horizontal distance of a point of the tilted path to P only
                grows with its distance along the path from the vertex). 0: the study's
                horizontal plane, its frame exactly as before.

        Raises:
            NmGymError: a bad radius, ratio, distance or tilt, or the wrist centre on the S1
                axis (x_a undefined).
        """
        if isinstance(radius_m, bool) or not isinstance(radius_m, (int, float, np.number)) or not np.isfinite(radius_m) or radius_m <= 0.0:
            raise NmGymError(f"radius must be a positive finite number of metres, got {radius_m!r}")
        if singular_distance_m is not None and not (math.isfinite(singular_distance_m) and singular_distance_m >= 0.0):
            raise NmGymError(f"singular_distance_m must be a finite distance >= 0 m (or None), got {singular_distance_m!r}")
        if isinstance(plane_tilt_rad, bool) or not isinstance(plane_tilt_rad, (int, float, np.number)) or not abs(plane_tilt_rad) <= MAX_PLANE_TILT_RAD:
            raise NmGymError(f"plane_tilt_rad must be a number of radians in [-pi/2, pi/2], got {plane_tilt_rad!r}")
        tip = np.array(tip_m, dtype=np.float64)
        wrist = np.array(wrist_centre_m, dtype=np.float64)
        towards_axis = -wrist[:2]
        dist = float(np.hypot(*towards_axis))
        if dist < _MIN_AXIS_DISTANCE_M:
            raise NmGymError(
                f"the initial wrist centre {wrist.tolist()} is on the S1 axis: the circle's x_a is undefined"
            )
        x_a = np.array([towards_axis[0] / dist, towards_axis[1] / dist, 0.0])
        z_a = np.array([0.0, 0.0, 1.0])
        y_a = np.cross(z_a, x_a)
        if plane_tilt_rad != 0.0:  # rotate the plane about x_a (at 0 the frame is the study's, bit for bit)
            c, s = math.cos(plane_tilt_rad), math.sin(plane_tilt_rad)
            y_a, z_a = c * y_a + s * z_a, c * z_a - s * y_a
        rot = np.column_stack((x_a, y_a, z_a))
        # The wrist centre keeps its offset from the tip (orientation is held), so it meets
        # the S1 axis when the tip is `dist` further along x_a.
        p = tip + dist * x_a
        vertex = tip if singular_distance_m is None else p - float(singular_distance_m) * x_a
        return cls(vertex - radius_m * x_a, rot, float(radius_m), np.array(rot_base_tip, dtype=np.float64), p, float(ellipse_ratio))

    @classmethod
    def from_joint_angles(
        cls,
        kin: PA10Kinematics,
        q_active_rad: NDArray[np.float64],
        radius_m: float,
        ellipse_ratio: float = 1.0,
        singular_distance_m: float | None = None,
        plane_tilt_rad: float = 0.0,
    ) -> EllipsePath:
        """The study's path from a joint pose (active joints, Radians): tip, wrist centre
        and tip orientation by forward kinematics, then :meth:`from_initial_pose`.

        Overwrites the kinematics in ``kin.data``.
        """
        kin.set_qpos(np.asarray(q_active_rad, dtype=np.float64))
        return cls.from_initial_pose(
            kin.tip_position.copy(),
            kin.wrist_centre.copy(),
            kin.tip_rotation.copy(),
            radius_m,
            ellipse_ratio,
            singular_distance_m,
            plane_tilt_rad,
        )

    # -- the interface --------------------------------------------------------------------------
    def position(self, q_star_rad: float) -> NDArray[np.float64]:
        c, s = math.cos(q_star_rad), math.sin(q_star_rad)
        return self.centre_m + np.array(self._a) * c + np.array(self._b) * s

    def tangent(self, q_star_rad: float) -> NDArray[np.float64]:
        c, s = math.cos(q_star_rad), math.sin(q_star_rad)
        return np.array(self._b) * c - np.array(self._a) * s

    def tangent_derivative(self, q_star_rad: float) -> NDArray[np.float64]:
        return self.centre_m - self.position(q_star_rad)

    def distance_m(self, q_star_rad: float) -> float:
        b_m, m, perimeter = self._arc
        laps = math.floor(q_star_rad / PERIOD_RAD)
        return laps * perimeter + b_m * float(ellipeinc(q_star_rad - laps * PERIOD_RAD, m))

    def speed_m_per_rad(self, q_star_rad: float) -> float:
        c, s = math.cos(q_star_rad), math.sin(q_star_rad)
        a_m, b_m = self.semi_axes_m
        return math.hypot(a_m * s, b_m * c)

    def reference_floats(self, q_star_rad: float, q_star_dot_rad_s: float) -> tuple[float, ...]:
        c, s = math.cos(q_star_rad), math.sin(q_star_rad)
        (cx, cy, cz), (ax, ay, az), (bx, by, bz) = self._c, self._a, self._b
        ts, tc = -s * q_star_dot_rad_s, c * q_star_dot_rad_s  # t_v* qdot* = ts a x_a + tc b y_a
        return (
            cx + c * ax + s * bx,
            cy + c * ay + s * by,
            cz + c * az + s * bz,
            ts * ax + tc * bx,
            ts * ay + tc * by,
            ts * az + tc * bz,
        )

    def acceleration_floats(self, q_star_rad: float, q_star_dot_rad_s: float, q_star_ddot_rad_s2: float) -> tuple[float, ...]:
        c, s = math.cos(q_star_rad), math.sin(q_star_rad)
        _, (ax, ay, az), (bx, by, bz) = self._c, self._a, self._b
        # dt_v*/dq* qdot*^2 + t_v* qddot* = ua a x_a + ub b y_a; dt_v*/dq* = -(cos a x_a + sin b y_a).
        sd2 = q_star_dot_rad_s * q_star_dot_rad_s
        ua, ub = -s * q_star_ddot_rad_s2 - c * sd2, c * q_star_ddot_rad_s2 - s * sd2
        return (ua * ax + ub * bx, ua * ay + ub * by, ua * az + ub * bz)


@dataclass(frozen=True)
class CirclePath(EllipsePath):
    """The study's circle ``x_d(q*) = centre + radius (cos q* x_a + sin q* y_a)``, base frame.

    An :class:`EllipsePath` with ``ellipse_ratio = 1`` and the exact arc length
    ``radius * q*``.

    Raises:
        NmGymError: a bad radius, or a ratio other than 1.
    """

    def __post_init__(self) -> None:
        if self.ellipse_ratio != 1.0:
            raise NmGymError(f"a circle has ellipse_ratio 1, got {self.ellipse_ratio!r} (use EllipsePath)")
        super().__post_init__()

    def position(self, q_star_rad: float) -> NDArray[np.float64]:
        c, s = math.cos(q_star_rad), math.sin(q_star_rad)
        return self.centre_m + self.radius_m * (c * self.rot_base_circle[:, 0] + s * self.rot_base_circle[:, 1])

    def tangent(self, q_star_rad: float) -> NDArray[np.float64]:
        c, s = math.cos(q_star_rad), math.sin(q_star_rad)
        return self.radius_m * (-s * self.rot_base_circle[:, 0] + c * self.rot_base_circle[:, 1])

    def distance_m(self, q_star_rad: float) -> float:
        return self.radius_m * q_star_rad

    def distance_between_m(self, q_star_from_rad: float, q_star_to_rad: float) -> float:
        return self.radius_m * (q_star_to_rad - q_star_from_rad)

    def speed_m_per_rad(self, q_star_rad: float) -> float:
        return self.radius_m


def make_path(
    kin: PA10Kinematics,
    q_active_rad: NDArray[np.float64],
    shape: str,
    radius_m: float,
    ellipse_ratio: float = 1.0,
    singular_distance_m: float | None = None,
    plane_tilt_rad: float = 0.0,
) -> EllipsePath:
    """The env's path of a shape (:data:`PATH_SHAPES`) from a joint pose (its frame and P).

    Raises:
        NmGymError: an unknown shape, or the arguments of :meth:`EllipsePath.from_joint_angles`.
    """
    if shape == "circle":
        return CirclePath.from_joint_angles(kin, q_active_rad, radius_m, 1.0, singular_distance_m, plane_tilt_rad)
    if shape == "ellipse":
        return EllipsePath.from_joint_angles(kin, q_active_rad, radius_m, ellipse_ratio, singular_distance_m, plane_tilt_rad)
    raise NmGymError(f"path_shape must be one of {list(PATH_SHAPES)}, got {shape!r}")


def joint_path(
    kin: PA10Kinematics,
    path: TipPath,
    q0_rad: NDArray[np.float64],
    q_star_rad: NDArray[np.float64],
    joint_range_rad: NDArray[np.float64] | None = None,
    *,
    max_joint_step_rad: float | None = None,
    max_p_distance_fraction: float = _START_MOVE_FRACTION_OF_P_DISTANCE,
    ik_tol_m: float = 1e-12,
) -> NDArray[np.float64]:
    """Joint angles (n, 6) along the path, by IK continuation from ``q0_rad`` at ``q_star_rad[0]``.

    This is the joint trajectory the tracking loop follows, as a function of path
    position (any :class:`TipPath`). ``q0_rad`` must be a pose near ``x_d(q_star_rad[0])``
    (the study's circle: the initial pose at ``q* = 0``), and ``q_star_rad`` monotone and
    finely spaced (steps of a few hundredths of a radian) so Newton stays on the initial
    branch. With ``max_joint_step_rad``, each interval is split further wherever the
    first-order predictor would move a joint by more than that or the tip by more than
    ``max_p_distance_fraction`` (5 %) of its horizontal distance to P (near P, where S1
    turns fast), so any spacing works; the returned rows stay those of ``q_star_rad``.
    ``ik_tol_m`` is each Newton solve's tolerance (:func:`nm_gym.kinematics.solve_ik`).

    Raises:
        UnreachablePathError: IK fails, det J changes sign (the path crosses a
            singularity), or a joint leaves ``joint_range_rad`` (n_active, 2).
    """
    q_star = np.asarray(q_star_rad, dtype=np.float64)
    out = np.empty((q_star.size, kin.n))
    q = np.array(q0_rad, dtype=np.float64)
    kin.set_qpos(q)
    jac = kin.jacobian()
    sign0 = np.sign(np.linalg.det(jac))
    budget = _MAX_CONTINUATION_STEPS

    def solve_at(s: float, q_guess: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        q_new = solve_ik(kin, path.position(s), path.rot_base_tip, q_guess, tol_m=ik_tol_m)
        jac_new = kin.jacobian()
        det = np.linalg.det(jac_new)
        if np.sign(det) != sign0:
            raise UnreachablePathError(f"the path crosses a singularity near q* = {s:.6f} rad (det J = {det:.3e} m^3)")
        if joint_range_rad is not None:
            bad = (q_new < joint_range_rad[:, 0]) | (q_new > joint_range_rad[:, 1])
            if np.any(bad):
                raise UnreachablePathError(
                    f"the path needs joints {np.flatnonzero(bad).tolist()} (active-joint indices) "
                    f"outside their limits at q* = {s:.4f} rad: q = {np.round(np.rad2deg(q_new), 3).tolist()} deg"
                )
        return q_new, jac_new

    for i, s in enumerate(q_star):
        if i == 0:
            q, jac = solve_at(float(s), q)
            out[0] = q
            continue
        s_now = float(q_star[i - 1])
        while True:
            # First-order predictor along the path, dq = J^-1 t* dq*: Newton then needs
            # one or two iterations instead of four or five.
            rate = np.linalg.solve(jac, path.t_star(s_now))
            step = float(s) - s_now
            last = True
            if max_joint_step_rad is not None:
                # At most max_joint_step_rad of predicted joint motion, and a tip move of at
                # most 5 % of its distance to P, where the rates grow within a step.
                fastest = float(np.max(np.abs(rate)))
                x, p = path.position(s_now), path.singular_point_m
                to_p_m = math.hypot(x[0] - p[0], x[1] - p[1])
                allowed = min(max_joint_step_rad / fastest, max_p_distance_fraction * to_p_m / path.speed_m_per_rad(s_now))
                if abs(step) > allowed:
                    step, last = math.copysign(allowed, step), False
            s_next = float(s) if last else s_now + step
            q, jac = solve_at(s_next, q + rate * step)
            s_now = s_next
            budget -= 1
            if budget < 0:
                raise UnreachablePathError(
                    f"IK continuation along the path took more than {_MAX_CONTINUATION_STEPS} steps near q* = {s_now:.6f} rad"
                )
            if last:
                break
        out[i] = q
    return out


def move_tip(
    kin: PA10Kinematics,
    q_from_rad: NDArray[np.float64],
    target_m: NDArray[np.float64],
    rotation: NDArray[np.float64],
    singular_point_m: NDArray[np.float64],
    *,
    max_step_m: float = _START_MOVE_STEP_M,
    predict: bool = False,
) -> NDArray[np.float64]:
    """Joint angles with the tip at ``target_m`` (base frame), by IK continuation along the
    straight line from the tip of ``q_from_rad``, on its branch (same sign of det J).

    Steps are at most ``max_step_m`` (2 mm) and at most 5 % of the tip's horizontal
    distance to P (``singular_point_m``), where the joints turn fastest. With ``predict``,
    each Newton solve starts from the first-order predictor ``q + J^-1 [dx; 0]`` (the
    orientation is held), which needs fewer iterations and allows longer steps.

    Raises:
        UnreachablePathError: IK fails or det J changes sign on the way.
    """
    q = np.array(q_from_rad, dtype=np.float64)
    kin.set_qpos(q)
    start = kin.tip_position.copy()
    sign0 = np.sign(np.linalg.det(kin.jacobian()))
    target = np.asarray(target_m, dtype=np.float64)
    length = float(np.linalg.norm(target - start))
    done, steps = 0.0, 0
    twist = np.zeros(6)
    while done < length:
        point = start + (target - start) * (done / length)
        to_p = math.hypot(point[0] - singular_point_m[0], point[1] - singular_point_m[1])
        done = min(length, done + max(min(max_step_m, _START_MOVE_FRACTION_OF_P_DISTANCE * to_p), 1e-9))
        point_next = start + (target - start) * (done / length)
        guess = q
        if predict:  # the Jacobian of the last solved pose (solve_ik leaves kin there)
            twist[:3] = point_next - point
            guess = q + np.linalg.solve(kin.jacobian(), twist)
        q = solve_ik(kin, point_next, rotation, guess)
        det = np.linalg.det(kin.jacobian())
        if np.sign(det) != sign0:
            raise UnreachablePathError(
                f"moving the tip to {np.round(target, 6).tolist()} m crosses a singularity (det J = {det:.3e} m^3)"
            )
        steps += 1
        if steps > _MAX_CONTINUATION_STEPS:
            raise UnreachablePathError(f"moving the tip to {np.round(target, 6).tolist()} m took too many steps")
    return solve_ik(kin, target, rotation, q)


def check_lap(
    kin: PA10Kinematics,
    path: TipPath,
    q_start_rad: NDArray[np.float64],
    q_star0_rad: float,
    joint_range_rad: NDArray[np.float64] | None,
    step_rad: float,
    *,
    coarse_step_rad: float | None = None,
) -> None:
    """Check that one lap from ``q_star0_rad`` is reachable on the start pose's branch.

    IK continuation (:func:`joint_path`, steps of ``step_rad`` refined to at most
    :data:`MAX_JOINT_STEP_RAD` of joint motion) with the sign of det J of the start and
    inside ``joint_range_rad``. A path through P (closest approach below
    :data:`THROUGH_P_TOLERANCE_M`) reaches det J = 0 there: it is checked forwards from the
    start to :data:`STOP_SHORT_OF_P_M` before P and backwards to as far past P, so the
    whole lap but P itself is on the start's branch.

    With ``coarse_step_rad`` (> ``step_rad``), a path not through P is first checked in
    those steps (refined the same way) against the joint range shrunk by
    :data:`COARSE_CHECK_JOINT_MARGIN_RAD`; it passes there if every sample also keeps
    ``abs(det J)`` at least :data:`COARSE_CHECK_MIN_DET_J_OVER_AXIS_DISTANCE_M2` times the
    wrist centre's distance to the S1 axis. Any other outcome (a failure, a sample near a
    limit or an elbow or wrist singularity, a path through P) runs the check in
    ``step_rad`` steps, which gives the verdict and its message.

    Raises:
        UnreachablePathError: a part of the lap is out of reach, crosses a singularity or
            leaves the joint limits.
    """
    if coarse_step_rad is not None and coarse_step_rad > step_rad and _coarse_lap_passes(kin, path, q_start_rad, q_star0_rad, joint_range_rad, coarse_step_rad):
        return

    def run(end: float) -> None:
        n = max(2, math.ceil(abs(end - q_star0_rad) / step_rad) + 1)
        joint_path(kin, path, q_start_rad, np.linspace(q_star0_rad, end, n), joint_range_rad, max_joint_step_rad=MAX_JOINT_STEP_RAD)

    if path.closest_approach_m >= THROUGH_P_TOLERANCE_M:
        run(q_star0_rad + PERIOD_RAD)
        return
    # P is at q* = 0 (mod 2 pi), the point nearest it.
    gap_rad = STOP_SHORT_OF_P_M / path.speed_m_per_rad(0.0)
    p_next = PERIOD_RAD * math.ceil(q_star0_rad / PERIOD_RAD)
    run(p_next - gap_rad)
    run(p_next - PERIOD_RAD + gap_rad)


def _coarse_lap_passes(
    kin: PA10Kinematics,
    path: TipPath,
    q_start_rad: NDArray[np.float64],
    q_star0_rad: float,
    joint_range_rad: NDArray[np.float64] | None,
    step_rad: float,
) -> bool:
    """Whether one lap passes :func:`check_lap`'s coarse check (see there); never raises for the path."""
    if path.closest_approach_m < THROUGH_P_TOLERANCE_M:
        return False
    tight = None
    if joint_range_rad is not None:
        tight = np.asarray(joint_range_rad, dtype=np.float64) + np.array([COARSE_CHECK_JOINT_MARGIN_RAD, -COARSE_CHECK_JOINT_MARGIN_RAD])
    n = max(2, math.ceil(PERIOD_RAD / step_rad) + 1)
    try:
        rows = joint_path(
            kin,
            path,
            q_start_rad,
            np.linspace(q_star0_rad, q_star0_rad + PERIOD_RAD, n),
            tight,
            max_joint_step_rad=COARSE_CHECK_MAX_JOINT_STEP_RAD,
            max_p_distance_fraction=COARSE_CHECK_P_DISTANCE_FRACTION,
            ik_tol_m=COARSE_CHECK_IK_TOL_M,
        )
    except UnreachablePathError:
        return False
    for q in rows:
        kin.set_qpos(q)
        axis_m = math.hypot(kin.wrist_centre[0], kin.wrist_centre[1])
        if not abs(float(np.linalg.det(kin.jacobian()))) >= COARSE_CHECK_MIN_DET_J_OVER_AXIS_DISTANCE_M2 * axis_m:
            return False
    return True
