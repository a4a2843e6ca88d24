"""Per-sub-env ellipse paths as arrays: the batched form of :class:`nm_gym.path.EllipsePath`.

Every sub-env has its own path (centre, frame, semi-axes, held tip orientation), stored
column-wise with the batch on the last axis, so setting one sub-env's path (a reset to a new
task) writes one column and reallocates nothing. The formulas are the path object's own
hot-path forms (``EllipsePath.reference_floats`` / ``acceleration_floats``: ``x_d = c + cos q*
a x_a + sin q* b y_a``), and the arc length is the object's (``radius * q*`` on a circle, the
incomplete elliptic integral on an ellipse). Base frame, Metres, Radians of ``q*``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.special import ellipe, ellipeinc

from nm_gym.errors import NmGymError
from nm_gym.path import PERIOD_RAD, CirclePath, EllipsePath

FloatArray = NDArray[np.float64]


class BatchPaths:
    """Ellipse (or circle) paths, one per sub-env, as arrays with the batch last.

    Attributes:
        centre_m: (3, B) centres.
        a_vec_m: (3, B) ``a x_a`` (the semi-axis towards P times its direction).
        b_vec_m: (3, B) ``b y_a``.
        rot_base_tip: (3, 3, B) held tip orientations.
        radius_m: (B,) ``a``; ``semi_b_m`` (B,) ``b = a * ellipse_ratio``.
        is_circle: (B,) whether the sub-env's path is a :class:`~nm_gym.path.CirclePath`
            (arc length ``radius * q*``) rather than an ellipse (elliptic integral).

    Args:
        n: number of sub-envs; every column starts unset (NaN) until :meth:`set`.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.centre_m = np.full((3, n), np.nan)
        self.a_vec_m = np.full((3, n), np.nan)
        self.b_vec_m = np.full((3, n), np.nan)
        self.rot_base_tip = np.full((3, 3, n), np.nan)
        self.radius_m = np.full(n, np.nan)
        self.semi_b_m = np.full(n, np.nan)
        # Arc length of the ellipse: b E(q* | m) with m = 1 - a^2/b^2, wrapped per lap by the perimeter.
        self.arc_m = np.zeros(n)
        self.perimeter_m = np.full(n, np.nan)
        self.is_circle = np.ones(n, dtype=bool)
        self.objects: list[EllipsePath | None] = [None] * n
        self._all_circles = True

    def set(self, i: int, path: EllipsePath) -> None:
        """Make sub-env ``i``'s path ``path`` (an :class:`~nm_gym.path.EllipsePath` or ``CirclePath``)."""
        if not isinstance(path, EllipsePath):
            raise NmGymError(f"the batched tracker follows EllipsePath / CirclePath paths, got {type(path).__name__}")
        a_m, b_m = path.semi_axes_m
        frame = np.asarray(path.rot_base_circle, dtype=np.float64)
        self.centre_m[:, i] = path.centre_m
        self.a_vec_m[:, i] = a_m * frame[:, 0]
        self.b_vec_m[:, i] = b_m * frame[:, 1]
        self.rot_base_tip[:, :, i] = path.rot_base_tip
        self.radius_m[i], self.semi_b_m[i] = a_m, b_m
        self.is_circle[i] = isinstance(path, CirclePath)
        self.arc_m[i] = 1.0 - (a_m / b_m) ** 2
        self.perimeter_m[i] = 4.0 * b_m * float(ellipe(self.arc_m[i]))
        self.objects[i] = path
        self._all_circles = bool(self.is_circle.all())

    def subset(self, idx: NDArray[np.int64]) -> BatchPaths:
        """A new :class:`BatchPaths` of the sub-envs ``idx`` (copies)."""
        out = BatchPaths.__new__(BatchPaths)
        out.n = len(idx)
        for name in (
            "centre_m",
            "a_vec_m",
            "b_vec_m",
            "rot_base_tip",
            "radius_m",
            "semi_b_m",
            "arc_m",
            "perimeter_m",
            "is_circle",
        ):
            setattr(out, name, getattr(self, name)[..., idx])
        out.objects = [self.objects[i] for i in idx]
        out._all_circles = bool(out.is_circle.all())
        return out

    # -- the path at q* (cos and sin of q* given: the tracker computes them once per evaluation) --
    def position(self, cq: FloatArray, sq: FloatArray) -> FloatArray:
        """``x_d`` (3, B) (Metres)."""
        return self.centre_m + cq * self.a_vec_m + sq * self.b_vec_m

    def velocity(self, cq: FloatArray, sq: FloatArray, q_star_dot: FloatArray) -> FloatArray:
        """``t_v* qdot*`` (3, B) (m/s), as ``EllipsePath.reference_floats``."""
        return (-sq * q_star_dot) * self.a_vec_m + (cq * q_star_dot) * self.b_vec_m

    def tangent(self, cq: FloatArray, sq: FloatArray) -> FloatArray:
        """``t_v* = d x_d / d q*`` (3, B) (m/rad)."""
        return self.b_vec_m * cq - self.a_vec_m * sq

    def tangent_derivative(self, cq: FloatArray, sq: FloatArray) -> FloatArray:
        """``d t_v* / d q*`` (3, B) (m/rad^2): the centre minus the point."""
        return self.centre_m - self.position(cq, sq)

    def acceleration(
        self, cq: FloatArray, sq: FloatArray, q_star_dot: FloatArray, q_star_ddot: FloatArray
    ) -> FloatArray:
        """``dt_v*/dq* qdot*^2 + t_v* qddot*`` (3, B) (m/s^2), as ``EllipsePath.acceleration_floats``."""
        sd2 = q_star_dot * q_star_dot
        ua = -sq * q_star_ddot - cq * sd2
        ub = cq * q_star_ddot - sq * sd2
        return ua * self.a_vec_m + ub * self.b_vec_m

    def speed_m_per_rad(self, q_star_rad: FloatArray) -> FloatArray:
        """``|d x_d / d q*|`` (B,) (m/rad)."""
        if self._all_circles:
            return self.radius_m.copy()
        ellipse = np.hypot(self.radius_m * np.sin(q_star_rad), self.semi_b_m * np.cos(q_star_rad))
        return np.where(self.is_circle, self.radius_m, ellipse)

    def distance_between_m(self, q_star_from_rad: FloatArray, q_star_to_rad: FloatArray) -> FloatArray:
        """Arc length (B,) from one path position to another (Metres, signed)."""
        circle = self.radius_m * (q_star_to_rad - q_star_from_rad)
        if self._all_circles:
            return circle
        ellipse = self._distance_m(q_star_to_rad) - self._distance_m(q_star_from_rad)
        return np.where(self.is_circle, circle, ellipse)

    def _distance_m(self, q_star_rad: FloatArray) -> FloatArray:
        laps = np.floor(q_star_rad / PERIOD_RAD)
        return laps * self.perimeter_m + self.semi_b_m * ellipeinc(q_star_rad - laps * PERIOD_RAD, self.arc_m)
