"""What lies ahead on a task's path: det J, curvature and joint-rate demand, tabulated along one lap.

A time-optimal speed profile slows down before the shoulder singularity P and speeds up after
it; a policy that sees only the present cannot anticipate P. :class:`PreviewTable` gives a
task's planner quantities at any path parameter ``q*`` (Radians, any lap), from a table of one
lap built once per task (:func:`build_table`) and interpolated linearly, periodic in ``q*``
(:meth:`PreviewTable.at`; :meth:`PreviewTable.at_floats` the same in plain floats for a few
points, :func:`interpolate_rows` for a batch of tables, all three to the bit alike):

| quantity | unit | meaning |
|---|---|---|
| ``det_j`` | m^3 | det J, the 6x6 tip Jacobian of the active joints (:class:`~nm_gym.kinematics.PA10Kinematics`), signed |
| ``curvature`` | 1/m | the path's geometric curvature ``kappa = abs(t x t') / abs(t)^3``, ``t = d x_d / d q*``, ``t' = d t / d q*`` |
| ``demand_inv`` | rad/rad | ``max_j abs((J^-1 t*)_j)``: the fastest joint's rate per unit path rate (``t* = [t; 0]``, orientation held) |
| ``demand_adj`` | m^3 rad/rad | ``max_j abs((adj(J) t*)_j)``, ``adj(J) = det J J^-1``: natural motion's joint rates per unit gain ``b`` |

The table (:data:`TABLE_ROWS`) holds det J, the curvature and the six components of
``adj(J) t*``, each smooth along a path that keeps away from P; the demands are taken of the
interpolated components (``demand_adj = max_j abs(adj_j)``, ``demand_inv = demand_adj /
abs(det J)``), so where the fastest joint changes the interpolation keeps the kink of the
max instead of cutting it (which cost 5 % there).

The joint poses are those of IK continuation along the path from the episode's start pose
(:func:`nm_gym.path.joint_path`, on the start's branch), so they are the poses the tracking
loop follows: the continuation runs through every :data:`COARSE_STRIDE`-th sample; the
samples between start from the cubic Hermite interpolation of its poses and rates
(``dq/dq* = J^-1 t*``) and are solved by Newton's method together (a stack of 6x6 solves), then
checked to have stayed on the branch: det J of the start's sign and no sample more than
:data:`MAX_POLISH_MOVE_RAD` from its interpolated start (else the continuation runs through
every sample, about five times slower).

The samples are denser near P, where the demand peaks like ``1 / dist`` (``dist`` the tip's
horizontal distance to P): their density in ``q*`` is ``1 / sqrt(delta^2 + 4 (1 + delta)
sin^2(q*/2))``, which is ``r / dist`` on a circle of radius ``r`` (``delta = d / r``); a path
of another shape takes ``delta`` = its closest approach ``d`` over its speed at ``q* = 0``,
the point nearest P of every path of :mod:`nm_gym.path` (``delta`` at least
:data:`MIN_DELTA`). The samples are placed in closed form by the incomplete elliptic integral
of the first kind and its inverse, the Jacobi amplitude (:func:`sample_offsets`), and linear
interpolation errs about equally, relatively, along the lap.

The table is one lap only if the joint poses are periodic: after one lap the continuation
must be back at the start pose, each joint modulo a whole turn (a joint of more than 360
degrees' range, E2 or W2, can come back a turn on: the Jacobian, and every tabulated
quantity, is that of the same pose) (within :data:`PERIODIC_TOL_RAD`), which every task tried
that keeps away from P is (its lap does not wind around P, so no joint turns a full turn).
A path through P (closest approach 0) is not: det J changes sign at P, where the start's
branch ends; :func:`build_table` refuses it with :class:`~nm_gym.errors.NmGymError`, as it
refuses a lap that does not return (no table of several laps is built).

Measured (tests/test_preview.py holds the bounds at twice these): with :data:`TABLE_SAMPLES` =
256 a table costs about 9 ms of CPU per task (median over 33 tasks on a shared two-core machine
under load; the continuation through 33 samples is about half of it, the three Newton passes
over 257 poses most of the rest); against exact IK at random ``q*`` (uniform over the lap, and
normal with 0.05 rad about P) on 30 drawn tasks, the study's and two 0.005 m from P,
interpolation errs at most 0.15 % of the quantity's own value for either demand, 0.04 % for
det J and 0.22 % for the curvature (an ellipse's, between sparse samples far from P), 0.01 %
on average.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import ellipj, ellipk, ellipkinc

from nm_gym.errors import NmGymError, UnreachablePathError
from nm_gym.kinematics import PA10Kinematics, orientation_error
from nm_gym.path import (
    COARSE_CHECK_MAX_JOINT_STEP_RAD,
    COARSE_CHECK_P_DISTANCE_FRACTION,
    PERIOD_RAD,
    THROUGH_P_TOLERANCE_M,
    TipPath,
    joint_path,
)

FloatArray = NDArray[np.float64]

# Path angle ahead of the current q* (Radians) at which the env's observation previews the path.
PREVIEW_OFFSETS_RAD: tuple[float, ...] = (0.1, 0.25, 0.5, 1.0)
# The quantities PreviewTable.at returns, in order (units: module docstring).
PREVIEW_QUANTITIES: tuple[str, ...] = ("det_j", "curvature", "demand_inv", "demand_adj")
# The table's rows: det J (m^3), the curvature (1/m), the components of adj(J) t* (m^3 rad/rad).
TABLE_ROWS: tuple[str, ...] = ("det_j", "curvature", *(f"adj_t_star_{j}" for j in range(6)))
# Samples of one lap (intervals; a table holds TABLE_SAMPLES + 1 points, the last the first again).
TABLE_SAMPLES = 256
# interpolate_rows searches every row at once, row i moved up by i times this (Radians, > 2 pi).
_ROW_SPACING = 8.0
# The IK continuation runs through every COARSE_STRIDE-th sample (33 of the 257).
COARSE_STRIDE = 8
# Its Newton tolerance (Metres and Radians): the samples are all solved to POLISH_TOL after it.
_COARSE_IK_TOL_M = 1e-9
# The sample density's delta (closest approach over the speed at q* = 0) is at least this:
# nearer P the demand's peak is narrower than the table resolves.
MIN_DELTA = 1e-3
# After one lap the continuation's joints must be back at the start pose within this (Radians):
# its Newton tolerance (1e-9 m) times J^-1 near P leaves a few 1e-9 rad; a lap that does not
# return is off by a large angle (another branch, or a joint a full turn on).
PERIODIC_TOL_RAD = 1e-6
# Newton's method on all the samples at once: the tolerance on the tip's position (Metres) and
# orientation (Radians) error, the iterations allowed, and how far a sample may move from its
# interpolated start (Radians) before it counts as another branch: the start is within 5e-4 rad
# of it on drawn tasks 0.005 m from P, another branch's pose differs by a large angle (pi in S1
# across P, the sign of E1 or W1 across the elbow or wrist).
POLISH_TOL = 1e-12
MAX_POLISH_ITERATIONS = 6
MAX_POLISH_MOVE_RAD = 0.02


@dataclass(frozen=True)
class PreviewTable:
    """One lap of a task's planner quantities, sampled from the start phase on.

    Attributes:
        start_phase_rad: ``q*`` of the first sample (the episode's start phase, Radians).
        offsets_rad: (M,) ``q* - start_phase_rad`` of the samples, increasing from 0 to
            ``2 pi`` (Radians); ``M = TABLE_SAMPLES + 1``.
        values: (M, len(TABLE_ROWS)) the :data:`TABLE_ROWS` at the samples; the last sample
            is the first (periodic).
        joint_rad: (M, 6) the joint poses of the samples (active joints S1 .. W2, Radians).
    """

    start_phase_rad: float
    offsets_rad: FloatArray
    values: FloatArray
    joint_rad: FloatArray
    # Plain-float copies of the samples for at_floats (the single env's hot path), set by __post_init__.
    _offsets: list[float] = field(init=False, repr=False, compare=False)
    _rows: list[tuple[float, ...]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_offsets", self.offsets_rad.tolist())
        object.__setattr__(self, "_rows", [tuple(row) for row in self.values.tolist()])

    def at_floats(self, q_star_rad: float, offsets_rad: Sequence[float]) -> list[float]:
        """:meth:`at` at ``q_star_rad + delta`` for each ``delta`` of ``offsets_rad``, in plain floats.

        The same operations on the same doubles as :meth:`at` (so the same values, to the bit),
        without numpy's per-call cost on four points: the quantities of each offset in turn (4 K).
        """
        offsets, rows, last = self._offsets, self._rows, len(self._offsets) - 2
        out: list[float] = []
        for delta in offsets_rad:
            u = (q_star_rad + delta - self.start_phase_rad) % PERIOD_RAD  # Python's float % is np.mod
            k = min(bisect_right(offsets, u) - 1, last)
            o0 = offsets[k]
            w = (u - o0) / (offsets[k + 1] - o0)
            row = [a + w * (b - a) for a, b in zip(rows[k], rows[k + 1])]
            adj = max(map(abs, row[2:]))
            out += (row[0], row[1], adj / abs(row[0]), adj)
        return out

    def at(self, q_star_rad: ArrayLike) -> FloatArray:
        """The :data:`PREVIEW_QUANTITIES` (K, 4) at the ``K`` path positions ``q_star_rad`` (Radians, any lap)."""
        u = np.mod(np.asarray(q_star_rad, dtype=np.float64).reshape(-1) - self.start_phase_rad, PERIOD_RAD)
        # u >= 0 = offsets[0], so k >= 0; u may round up to 2 pi, the last sample: its interval is the last.
        k = np.minimum(np.searchsorted(self.offsets_rad, u, side="right") - 1, self.offsets_rad.size - 2)
        o, f = self.offsets_rad, self.values
        return quantities(_lerp(o[k], o[k + 1], f[k], f[k + 1], u))


def interpolate_rows(
    start_phase_rad: FloatArray, offsets_rad: FloatArray, values: FloatArray, q_star_rad: FloatArray
) -> FloatArray:
    """:meth:`PreviewTable.at` for a batch of tables, one per row.

    Args:
        start_phase_rad: (B,) the tables' start phases (Radians).
        offsets_rad: (B, M) their sample offsets.
        values: (B, M, len(TABLE_ROWS)) their values.
        q_star_rad: (B, K) each row's path positions (Radians).

    Returns:
        (B, K, 4) the quantities: row ``i`` is exactly what table ``i``'s :meth:`~PreviewTable.at`
        gives (the same interval and the same arithmetic).
    """
    u = np.mod(q_star_rad - start_phase_rad[:, None], PERIOD_RAD)
    b, m = offsets_rad.shape
    flat_offsets = offsets_rad.reshape(-1)
    row_start = (np.arange(b) * m)[:, None]  # each row's first sample in the flat arrays
    # One search over every row at once: row i's samples and queries moved up by i * _ROW_SPACING (> 2 pi)
    # sort after row i - 1's. The move rounds them to the spacing of doubles there, which can put u on
    # the wrong side of a sample within that spacing (1e-12 at 1000 rows, 2e-9 at 2^20; samples are
    # at least 7e-5 apart, MIN_DELTA's peak): then one step down or up, compared unmoved, gives the
    # interval at()'s np.searchsorted finds.
    shift = np.arange(b)[:, None] * _ROW_SPACING
    k = np.searchsorted((offsets_rad + shift).reshape(-1), u + shift, side="right") - 1 - row_start
    k = np.clip(k, 0, m - 2)
    k = k - (flat_offsets[row_start + k] > u)
    k = k + ((flat_offsets[row_start + k + 1] <= u) & (k < m - 2))
    flat = row_start + k
    flat_values = values.reshape(b * m, -1)
    return quantities(_lerp(flat_offsets[flat], flat_offsets[flat + 1], flat_values[flat], flat_values[flat + 1], u))


def _lerp(o0: FloatArray, o1: FloatArray, f0: FloatArray, f1: FloatArray, u: FloatArray) -> FloatArray:
    """The rows (..., K, R) between samples ``(o0, f0)`` and ``(o1, f1)`` at ``u`` (..., K): the one formula of both lookups."""
    w = (u - o0) / (o1 - o0)
    return f0 + w[..., None] * (f1 - f0)


def quantities(rows: FloatArray) -> FloatArray:
    """The :data:`PREVIEW_QUANTITIES` (..., K, 4) of interpolated :data:`TABLE_ROWS` (..., K, len(TABLE_ROWS))."""
    out = np.empty((*rows.shape[:-1], len(PREVIEW_QUANTITIES)))
    out[..., :2] = rows[..., :2]
    size = np.abs(rows)
    adj = size[..., 2:].max(axis=-1)
    out[..., 3] = adj
    np.divide(adj, size[..., 0], out=out[..., 2])
    return out


def sample_offsets(path: TipPath, start_phase_rad: float, n: int = TABLE_SAMPLES) -> FloatArray:
    """The ``n + 1`` sample offsets from ``start_phase_rad`` (Radians, 0 to ``2 pi``), denser near P.

    Equal steps of ``G(q*) = int dq* / sqrt(A + B sin^2(q*/2))``, ``A = delta^2``,
    ``B = 4 (1 + delta)`` (module docstring): ``G = c (K(m) - F(pi/2 - q*/2 | m))`` with
    ``m = B / (A + B)``, ``c = 2 / sqrt(A + B)``, inverted by the Jacobi amplitude.
    """
    delta = max(path.closest_approach_m / path.speed_m_per_rad(0.0), MIN_DELTA)
    a, b = delta * delta, 4.0 * (1.0 + delta)
    m, c = b / (a + b), 2.0 / math.sqrt(a + b)
    big_k = float(ellipk(m))
    g0 = c * (big_k - float(ellipkinc(0.5 * math.pi - 0.5 * start_phase_rad, m)))
    # One lap of q* turns the amplitude by pi: G grows by 2 c K.
    g = g0 + np.arange(n + 1) * (2.0 * c * big_k / n)
    offsets = math.pi - 2.0 * ellipj(big_k - g / c, m)[3] - start_phase_rad
    offsets[0], offsets[-1] = 0.0, PERIOD_RAD
    return offsets


def build_table(
    kin: PA10Kinematics,
    path: TipPath,
    start_qpos_rad: ArrayLike,
    start_phase_rad: float,
    n: int = TABLE_SAMPLES,
) -> PreviewTable:
    """The preview table of one lap of ``path`` from the start pose ``start_qpos_rad`` at ``q* = start_phase_rad``.

    Args:
        kin: kinematics of the env's model (its data is overwritten: give the table its own).
        path: the task's path (base frame).
        start_qpos_rad: (6,) the episode's start pose (active joints, Radians), on the path.
        start_phase_rad: ``q*`` of the start (Radians).
        n: samples of the lap, a positive multiple of :data:`COARSE_STRIDE`.

    Raises:
        NmGymError: a path through P (closest approach below
            :data:`nm_gym.path.THROUGH_P_TOLERANCE_M`: det J changes sign at P), a lap the
            continuation cannot follow, or joint poses that are not periodic after one lap.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < COARSE_STRIDE or n % COARSE_STRIDE:
        raise NmGymError(f"a preview table needs a positive multiple of {COARSE_STRIDE} samples, got {n!r}")
    closest_m = path.closest_approach_m
    if closest_m < THROUGH_P_TOLERANCE_M:
        raise NmGymError(
            f"no preview of a path through P (closest approach {closest_m:.3g} m): det J changes sign at P, "
            "where the start's branch of the joint path ends, so no one-lap table covers the path"
        )
    q0 = np.array(start_qpos_rad, dtype=np.float64)
    offsets = sample_offsets(path, start_phase_rad, int(n))
    q_star = (start_phase_rad + offsets).tolist()
    # The path's fast plain-float forms: x_d and t (qdot* = 1), dt/dq* (qdot* = 1, qddot* = 0).
    reference = np.array([path.reference_floats(s, 1.0) for s in q_star])
    x_d, t_star = reference[:, :3], np.zeros((len(q_star), 6))
    t_star[:, :3] = reference[:, 3:]
    t_dot = np.array([path.acceleration_floats(s, 1.0, 0.0) for s in q_star])
    kin.set_qpos(q0)
    sign0 = math.copysign(1.0, float(np.linalg.det(kin.jacobian())))
    try:
        q, jac, q_end = _poses_between_continuation_points(kin, path, q0, np.array(q_star), offsets, x_d, t_star, sign0)
    except (NmGymError, UnreachablePathError):
        q, jac, q_end = _continued_poses(kin, path, q0, np.array(q_star))
    # Where the continuation ends after the lap (the samples' Newton solutions are IK's, whatever the branch did).
    # A joint may come back a whole turn on (E2, W2 turn past 360 degrees): the same pose, the same
    # Jacobian and demands, so the lap's quantities repeat; the difference is taken modulo 2 pi.
    turns = np.remainder(q_end - q0 + math.pi, 2.0 * math.pi) - math.pi
    moved = float(np.max(np.abs(turns)))
    if not moved <= PERIODIC_TOL_RAD:
        raise NmGymError(
            f"the joint poses are not periodic: after one lap they are {moved:.3g} rad from the start pose "
            f"(more than {PERIODIC_TOL_RAD} rad), so a one-lap table does not describe the next lap"
        )
    det = np.linalg.det(jac)
    values = np.empty((len(q_star), len(TABLE_ROWS)))
    values[:, 0] = det
    t = t_star[:, :3]
    values[:, 1] = np.linalg.norm(np.cross(t, t_dot), axis=1) / np.linalg.norm(t, axis=1) ** 3
    # adj(J) t* = det J J^-1 t* (J is regular on every sample: the path keeps away from P).
    values[:, 2:] = det[:, None] * np.linalg.solve(jac, t_star[:, :, None])[:, :, 0]
    values[-1] = values[0]  # periodic: the last sample's pose is the first's within PERIODIC_TOL_RAD
    q[-1] = q0
    for array in (offsets, values, q):
        array.setflags(write=False)  # shared through the env's cache
    return PreviewTable(float(start_phase_rad), offsets, values, q)


def _poses_between_continuation_points(
    kin: PA10Kinematics,
    path: TipPath,
    q0: FloatArray,
    q_star: FloatArray,
    offsets: FloatArray,
    x_d: FloatArray,
    t_star: FloatArray,
    sign0: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The samples' poses and Jacobians, and the continuation's pose after the lap: continuation through
    every COARSE_STRIDE-th sample, Newton on all from the interpolation between.

    Raises:
        UnreachablePathError: the continuation failed.
        NmGymError: Newton did not converge, or a sample left the branch (the caller then continues through every sample).
    """
    coarse = np.arange(0, q_star.size, COARSE_STRIDE)
    q_coarse = joint_path(kin, path, q0, q_star[coarse], ik_tol_m=_COARSE_IK_TOL_M)
    rates = np.asarray(np.linalg.solve(_poses(kin, q_coarse)[2], t_star[coarse][:, :, None])[:, :, 0], dtype=np.float64)
    start = _hermite(offsets[coarse], q_coarse, rates, offsets)
    q, jac = _newton(kin, start, x_d, path.rot_base_tip)
    if not np.all(np.linalg.det(jac) * sign0 > 0.0):
        raise NmGymError("a sample's Newton solution has det J of the other sign")
    if not float(np.max(np.abs(q - start))) <= MAX_POLISH_MOVE_RAD:
        raise NmGymError("a sample's Newton solution moved away from the continuation's interpolation")
    return q, jac, q_coarse[-1]


def _continued_poses(
    kin: PA10Kinematics, path: TipPath, q0: FloatArray, q_star: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The samples' poses and Jacobians, and the pose after the lap, by IK continuation through every sample (refined near P)."""
    try:
        q = joint_path(
            kin,
            path,
            q0,
            q_star,
            max_joint_step_rad=COARSE_CHECK_MAX_JOINT_STEP_RAD,
            max_p_distance_fraction=COARSE_CHECK_P_DISTANCE_FRACTION,
        )
    except UnreachablePathError as exc:
        raise NmGymError(f"the IK continuation along the lap failed: {exc}") from exc
    return q, _poses(kin, q)[2], q[-1].copy()


def _poses(kin: PA10Kinematics, q_rad: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Tip positions (B, 3), orientations (B, 3, 3) and Jacobians (B, 6, 6) of the poses ``q_rad`` (B, 6)."""
    b = q_rad.shape[0]
    tip, rot, jac = np.empty((b, 3)), np.empty((b, 3, 3)), np.empty((b, 6, 6))
    for i in range(b):
        kin.set_qpos(q_rad[i])
        tip[i] = kin.tip_position
        rot[i] = kin.tip_rotation
        jac[i] = kin.jacobian()
    return tip, rot, jac


def _newton(kin: PA10Kinematics, q_rad: FloatArray, x_d_m: FloatArray, rot_desired: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Newton's method (:func:`nm_gym.kinematics.solve_ik`'s step) on every pose at once: the poses (B, 6) and their Jacobians.

    Raises:
        NmGymError: no convergence to :data:`POLISH_TOL` in :data:`MAX_POLISH_ITERATIONS`.
    """
    q = q_rad.copy()
    err = np.empty((q.shape[0], 6))
    for _ in range(MAX_POLISH_ITERATIONS + 1):
        tip, rot, jac = _poses(kin, q)
        err[:, :3] = x_d_m - tip
        err[:, 3:] = orientation_error(rot, rot_desired).T
        worst = float(np.abs(err).max())
        if worst < POLISH_TOL:
            return q, jac
        q += np.linalg.solve(jac, err[:, :, None])[:, :, 0]
    raise NmGymError(f"Newton's method on the samples did not converge (error {worst:.3g} after {MAX_POLISH_ITERATIONS} iterations)")


def _hermite(s_nodes: FloatArray, q_nodes: FloatArray, rates: FloatArray, s: FloatArray) -> FloatArray:
    """Cubic Hermite interpolation (len(s), 6) of values ``q_nodes`` with slopes ``rates`` (K, 6) at nodes ``s_nodes`` (K,)."""
    k = np.clip(np.searchsorted(s_nodes, s, side="right") - 1, 0, s_nodes.size - 2)
    h = (s_nodes[k + 1] - s_nodes[k])[:, None]
    x = (s[:, None] - s_nodes[k][:, None]) / h
    h00, h10 = (1.0 + 2.0 * x) * (1.0 - x) ** 2, x * (1.0 - x) ** 2
    h01, h11 = x * x * (3.0 - 2.0 * x), x * x * (x - 1.0)
    return h00 * q_nodes[k] + h10 * h * rates[k] + h01 * q_nodes[k + 1] + h11 * h * rates[k + 1]
