"""Resolved-rate path tracking with inverse-dynamics torques (study Sec. 3).

The tip follows ``x_d(q*)`` with the reference twist (study, with the error sign
corrected as docs/reconstruction.md explains)

    v_ref = [t_v*(q*) qdot* + kp (x_d - x);  kp e_o],     e_o: orientation error to R_d,

and the joints move at ``qdot = J^-1 v_ref``. The path rate ``qdot*(t)`` is supplied by
the caller as a function of time (the environment passes its ramped, interpolated
command, so ``qddot*`` is bounded and torques stay free of impulses).

Integration: the closed loop above is the ODE ``qdot = f(q, t)``, and its exact time
derivative ``qddot = g(q, t)`` is known (below, the same quantity the torques need).
Every inner step of ``h`` seconds is an explicit two-derivative Runge-Kutta step of
order 4 (Chan and Tsai, "On explicit two-derivative Runge-Kutta methods", Numer.
Algorithms 53, 2010): ``Y = q + h/2 f + h^2/8 g``, ``q+ = q + h f + h^2/6 (g + 2 g(Y))``;
two evaluations of J per step where classical RK4 needs four, and more accurate on
this problem. ``q*`` takes a Simpson step. After each inner step the tracker *samples*
the motion: joint rates; joint accelerations from the exact time derivative of
``v_ref``, using ``d(x_d - x)/dt = -kp (x_d - x)``,

    qddot = J^-1 (a_ref - Jdot qdot),
    a_ref = [dt_v*/dq* qdot*^2 + t_v* qddot* - kp^2 (x_d - x);  -kp^2 e_o],

(no finite differences); and joint torques from MuJoCo inverse dynamics
(:meth:`nm_gym.kinematics.PA10Kinematics.inverse_dynamics_at_state`: ``mj_rne``'s
``M qddot + c``, plus gravity, armature and damping as the model sets them, i.e. what
``mj_inverse`` returns for this unconstrained arm). Peaks and work are taken over these
samples; work is the trapezoidal integral of ``sum_i |tau_i qdot_i|``.

Samples alone cannot see what happens between them, so every inner step is also checked
(:meth:`PathTracker.advance`): its own error estimate, the joint displacement against
the sampled rates, and the sign of det J at both evaluations. For ``e' = -kp e`` the
step's stability polynomial is RK4's, stable for ``kp h < 2.785``
(:data:`nm_gym.params.RK4_REAL_STABILITY_LIMIT`, checked when the env is built).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from operator import mul, ne

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgesv, dgetrs

from nm_gym.kinematics import PA10Kinematics
from nm_gym.path import TipPath

_mj_kinematics, _mj_com_pos, _mj_jac_site = mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_jacSite
_mj_com_vel, _mj_jac_dot = mujoco.mj_comVel, mujoco.mj_jacDot
# Euclidean distance and norm of plain-float lists: cheaper than numpy or mju_* calls at n = 6.
_dist, _hypot = math.dist, math.hypot
# The running per-joint peaks below are folded as ``[p if p > v else v ...]``: the same
# result as ``list(map(max, values, peaks))`` (NaN included), about twice as fast at n = 6.

# Between-sample checks of every inner step (see PathTracker.advance). Legitimate runs
# (CS and NM at any rate up to 4 rad/s, kp up to 50, perturbed starts) stay below a
# third of the error bound and within 1.1 of the displacement bound.
# The step's error estimate, |q+ - (q + h f + h^2/2 g)| = h^2/3 |g(Y) - g| (Radians),
# beyond which the step did not resolve the motion.
STEP_ERROR_LIMIT_RAD = 1.0
# A step may move the joints by at most this times h times the largest sampled rate.
STEP_DISPLACEMENT_FACTOR = 2.0

# (path rate qdot* [rad/s], path acceleration qddot* [rad/s^2]) at a time [s].
RateFunction = Callable[[float], tuple[float, float]]


class SingularityError(RuntimeError):
    """The commanded path rate needs joint rates beyond the tracker's bound."""


@dataclass
class TrackingMetrics:
    """Running episode metrics over the active joints and all samples so far.

    Joint indices are positions in the active-joint tuple (S1 S2 E1 E2 W1 W2).
    """

    peak_joint_speed_rad_s: float = 0.0
    peak_joint_speed_joint: int = 0
    peak_joint_torque_nm: float = 0.0
    peak_joint_torque_joint: int = 0
    work_j: float = 0.0
    max_tracking_error_m: float = 0.0
    min_abs_det_j: float = math.inf
    # Running minimum horizontal distance of the wrist centre to the S1 axis (Metres).
    min_wrist_axis_distance_m: float = math.inf
    # Per active joint, for limit checks.
    joint_peak_speeds_rad_s: list[float] = field(default_factory=list)
    joint_peak_torques_nm: list[float] = field(default_factory=list)
    # Per active joint, over the samples since the last PathTracker.start_interval() (the
    # sample it started from included): one env step's own peaks, for its cost.
    interval_peak_speeds_rad_s: list[float] = field(default_factory=list)
    interval_peak_torques_nm: list[float] = field(default_factory=list)


class PathTracker:
    """Integrates the joints along a :class:`nm_gym.path.TipPath` and samples rates and torques.

    The path is read only through its interface: ``reference_floats`` (desired position
    and velocity) and ``acceleration_floats`` on the hot path, ``rot_base_tip`` once.

    After :meth:`reset` and every :meth:`advance`, the attributes describe the latest
    sample: ``time_s``, ``q_rad``, ``qdot_rad_s``, ``qddot_rad_s2``, ``tau_nm`` (active
    joints), ``q_star_rad``, ``q_star_dot_rad_s``, ``det_j`` (m^3, the 6x6 Jacobian's
    determinant), ``tracking_error_m``, ``power_w``, ``wrist_axis_distance_m`` (horizontal
    distance of the wrist centre to the S1 axis, m) and the running ``metrics``.

    Args:
        kin: kinematics of the model used for both Jacobians and inverse dynamics.
        path: the tip path (base frame).
        kp_1_s: position/orientation feedback gain (1/s).
        singular_joint_speed_rad_s: a joint rate above this, or a singular J, raises
            :class:`SingularityError` instead of diverging.
        check_det_sign: treat a change of sign of det J between the evaluations of an
            inner step as singular. A tracker that integrates natural motion in
            adjugate form, which passes det J = 0 legitimately, sets this False.
    """

    def __init__(
        self,
        kin: PA10Kinematics,
        path: TipPath,
        kp_1_s: float,
        singular_joint_speed_rad_s: float,
        *,
        check_det_sign: bool = True,
    ) -> None:
        self.kin = kin
        self.path = path
        self.kp = float(kp_1_s)
        self.singular_speed = float(singular_joint_speed_rad_s)
        self.check_det_sign = bool(check_det_sign)
        # The path's plain-float methods (bound once); the rows of R_d.
        self._reference, self._acceleration = path.reference_floats, path.acceleration_floats
        self._rd = tuple(tuple(row) for row in path.rot_base_tip.tolist())
        # Latest evaluation of `_rates`: LU of J and the errors there.
        self._lu = np.eye(kin.n)
        self._piv = np.zeros(kin.n, dtype=np.int32)
        # The last pivots seen by `_det_from_lu` and their parity's sign: along a path they
        # rarely change, and comparing lists is cheaper than counting the swaps again.
        self._det_piv, self._det_piv_sign = list(range(kin.n)), 1.0
        self._err = (0.0,) * 6  # position (m) and orientation (rad) error, base frame
        self._fast = isinstance(kin.active, slice)
        self.metrics = TrackingMetrics()
        self.time_s = 0.0
        self.q_rad = np.zeros(kin.n)
        self.qdot_rad_s = np.zeros(kin.n)
        self.qddot_rad_s2 = np.zeros(kin.n)
        self.tau_nm = np.zeros(kin.n)
        self.q_star_rad = 0.0
        self.q_star_dot_rad_s = 0.0
        self.q_star_ddot_rad_s2 = 0.0
        self.det_j = 0.0
        self.tracking_error_m = 0.0
        self.power_w = 0.0
        self.tip_position_m = (0.0, 0.0, 0.0)  # base frame, at the latest sample
        # abs(qdot) and abs(tau) (lists, never mutated) of the latest sample and torque fold.
        self._abs_speeds, self._abs_torques = [0.0] * kin.n, [0.0] * kin.n
        self._tip = self.tip_position_m  # at the latest `_rates` evaluation
        self._desired: tuple[float, ...] = (0.0,) * 6  # the path's x_d and t_v* qdot* there (reference_floats)
        # Horizontal distance of the wrist centre to the S1 axis at the latest sample (Metres).
        self.wrist_axis_distance_m = math.inf

    # -- the closed loop ------------------------------------------------------------------------
    # The 3-vector algebra below is in plain floats: at this size it is several times
    # faster than numpy calls, and this runs five times per environment step.
    def _rates(self, q: NDArray[np.float64], q_star: float, q_star_dot: float) -> NDArray[np.float64]:
        """Joint rates ``J^-1 v_ref`` at ``q``; keeps the LU of J and the errors."""
        kin = self.kin
        if self._fast:  # the 6R: PA10Kinematics.set_qpos + jacobian, inlined
            kin._qpos[:] = q
            m, d = kin.model, kin.data
            _mj_kinematics(m, d)
            _mj_com_pos(m, d)
            _mj_jac_site(m, d, kin._jacp, kin._jacr, kin.site_id)
            jac = kin._jac
        else:
            kin.set_qpos(q)
            jac = kin.jacobian()
        # x_d and t_v* qdot*, kept as the latest evaluation's (a physics mode reads its x_d).
        self._desired = xd, yd, zd, vx, vy, vz = self._reference(q_star, q_star_dot)
        self._tip = x, y, z = kin._xpos.tolist()
        ex, ey, ez = xd - x, yd - y, zd - z
        # Orientation error, base frame: 0.5 sum_i r_i x rd_i = 0.5 vee(M^T - M), M = R Rd^T
        # (small-angle form: exact axis, magnitude sin(angle)).
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = kin._xmat.tolist()
        (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = self._rd
        m01 = r00 * d10 + r01 * d11 + r02 * d12
        m02 = r00 * d20 + r01 * d21 + r02 * d22
        m10 = r10 * d00 + r11 * d01 + r12 * d02
        m12 = r10 * d20 + r11 * d21 + r12 * d22
        m20 = r20 * d00 + r21 * d01 + r22 * d02
        m21 = r20 * d10 + r21 * d11 + r22 * d12
        ox, oy, oz = 0.5 * (m12 - m21), 0.5 * (m20 - m02), 0.5 * (m01 - m10)
        self._err = (ex, ey, ez, ox, oy, oz)
        kp = self.kp
        v_ref = (
            vx + kp * ex,
            vy + kp * ey,
            vz + kp * ez,
            kp * ox,
            kp * oy,
            kp * oz,
        )
        # dgesv: dgetrf and dgetrs in one call (the same factors and solution, one binding call less).
        lu, piv, qdot, info = dgesv(jac, v_ref)
        if info != 0:
            raise SingularityError(f"J is singular at q = {np.round(q, 6).tolist()} rad")
        self._lu, self._piv = lu, piv
        return qdot

    def _det_from_lu(self) -> float:
        """det J from the latest LU factors (product of U's diagonal, sign of the pivots)."""
        piv = self._piv.tolist()
        if piv != self._det_piv:
            self._det_piv = piv
            self._det_piv_sign = -1.0 if sum(map(ne, range(self.kin.n), piv)) % 2 else 1.0
        det = math.prod(self._lu.diagonal().tolist())
        return -det if self._det_piv_sign < 0.0 else det

    def _accel(self, qdot: NDArray[np.float64], q_star: float, q_star_dot: float, q_star_ddot: float) -> NDArray[np.float64]:
        """Joint accelerations ``J^-1 (a_ref - Jdot qdot)`` at the pose `_rates` was last called at.

        Also leaves ``qdot`` and the velocity stages in ``kin.data`` for inverse dynamics.
        """
        kp2 = self.kp * self.kp
        ex, ey, ez, ox, oy, oz = self._err
        # dt_v*/dq* qdot*^2 + t_v* qddot*: the desired point's acceleration.
        ax, ay, az = self._acceleration(q_star, q_star_dot, q_star_ddot)
        kin = self.kin
        if self._fast:  # the 6R: PA10Kinematics.jacobian_dot_qdot, inlined as in `_rates`
            kin._qvel[:] = qdot
            m, d = kin.model, kin.data
            _mj_com_vel(m, d)
            _mj_jac_dot(m, d, kin._jdotp, kin._jdotr, kin._xpos, kin.body_id)
            jdq = kin._jdot_full.dot(kin._qvel)
        else:
            jdq = kin.jacobian_dot_qdot(qdot)
        # a_ref - Jdot qdot in plain floats (cheaper than filling and subtracting an array).
        j0, j1, j2, j3, j4, j5 = jdq.tolist()
        rhs = (
            ax - kp2 * ex - j0,
            ay - kp2 * ey - j1,
            az - kp2 * ez - j2,
            -kp2 * ox - j3,
            -kp2 * oy - j4,
            -kp2 * oz - j5,
        )
        return dgetrs(self._lu, self._piv, rhs)[0]

    def _sample(
        self,
        time_s: float,
        q: NDArray[np.float64],
        qdot: NDArray[np.float64],
        q_star: float,
        q_star_dot: float,
        q_star_ddot: float,
        det_j: float | None = None,
        qdot_l: list[float] | None = None,
    ) -> None:
        """Accelerations, torques, errors and metrics at the pose `_rates` was last called at.

        ``det_j`` and ``qdot_l`` (``qdot.tolist()``), when given, save recomputing them.

        Raises:
            SingularityError: ``qdot`` is unbounded or non-finite (a blow-up in an
                integration stage shows here too); nothing is recorded then.
        """
        if qdot_l is None:
            qdot_l = qdot.tolist()
        speeds = list(map(abs, qdot_l))
        peak = max(speeds)
        if not peak <= self.singular_speed:  # also catches NaN
            raise SingularityError(
                f"path rate {q_star_dot:.6g} rad/s needs a joint speed of {peak:.6g} rad/s near "
                f"det J = {self._det_from_lu():.3e} m^3 (bound {self.singular_speed} rad/s)"
            )
        qddot = self._accel(qdot, q_star, q_star_dot, q_star_ddot)
        ex, ey, ez = self._err[:3]
        tau = self.kin.inverse_dynamics_at_state(qdot, qddot)
        tau_l = tau.tolist()
        power = sum(map(abs, map(mul, tau_l, qdot_l)))
        err = math.sqrt(ex * ex + ey * ey + ez * ez)
        if det_j is None:
            det_j = self._det_from_lu()

        m = self.metrics
        m.work_j += 0.5 * (time_s - self.time_s) * (power + self.power_w)
        if peak > m.peak_joint_speed_rad_s:
            m.peak_joint_speed_rad_s, m.peak_joint_speed_joint = peak, speeds.index(peak)
        m.joint_peak_speeds_rad_s = [p if p > v else v for v, p in zip(speeds, m.joint_peak_speeds_rad_s)]
        m.interval_peak_speeds_rad_s = [p if p > v else v for v, p in zip(speeds, m.interval_peak_speeds_rad_s)]
        self._abs_speeds = speeds
        self._fold_torque(tau_l)
        if err > m.max_tracking_error_m:
            m.max_tracking_error_m = err
        if abs(det_j) < m.min_abs_det_j:
            m.min_abs_det_j = abs(det_j)
        wx, wy, _ = self.kin._wrist_xpos.tolist()  # kin holds this sample's pose (see callers)
        wrist_axis_m = _hypot(wx, wy)
        if wrist_axis_m < m.min_wrist_axis_distance_m:
            m.min_wrist_axis_distance_m = wrist_axis_m
        self.wrist_axis_distance_m = wrist_axis_m

        self.time_s, self.q_rad, self.qdot_rad_s, self.qddot_rad_s2, self.tau_nm = time_s, q, qdot, qddot, tau
        self.q_star_rad, self.q_star_dot_rad_s, self.q_star_ddot_rad_s2 = q_star, q_star_dot, q_star_ddot
        self.det_j, self.tracking_error_m, self.power_w = det_j, err, power
        self.tip_position_m = self._tip

    def _fold_torque(self, tau_l: list[float]) -> None:
        m = self.metrics
        torques = list(map(abs, tau_l))
        peak = max(torques)
        if peak > m.peak_joint_torque_nm:
            m.peak_joint_torque_nm, m.peak_joint_torque_joint = peak, torques.index(peak)
        m.joint_peak_torques_nm = [p if p > v else v for v, p in zip(torques, m.joint_peak_torques_nm)]
        m.interval_peak_torques_nm = [p if p > v else v for v, p in zip(torques, m.interval_peak_torques_nm)]
        self._abs_torques = torques

    def _boundary_sample(self, q_star_ddot: float) -> NDArray[np.float64]:
        """Torques just after a control-step boundary, where the caller's qddot* may jump.

        q, qdot and qdot* are continuous there; only ``t_v* qddot*`` in ``a_ref`` changes,
        so ``qddot`` moves by ``J^-1 [t_v*; 0] (qddot*+ - qddot*-)``, reusing the last LU.
        The torque peak sees this sample and the next work interval starts from its power.

        Returns:
            ``qddot`` just after the boundary (rad/s^2).
        """
        jump = q_star_ddot - self.q_star_ddot_rad_s2
        if jump == 0.0:
            return self.qddot_rad_s2
        dx, dy, dz = self._acceleration(self.q_star_rad, 0.0, jump)  # t_v* times the jump
        dq, _ = dgetrs(self._lu, self._piv, (dx, dy, dz, 0.0, 0.0, 0.0))
        qddot = self.qddot_rad_s2 + dq
        tau_l = self.kin.inverse_dynamics_at_state(self.qdot_rad_s, qddot).tolist()
        self.power_w = sum(map(abs, map(mul, tau_l, self.qdot_rad_s.tolist())))
        self._fold_torque(tau_l)
        return qddot

    # -- public -------------------------------------------------------------------------------
    def reset(self, q0_rad: NDArray[np.float64], q_star0_rad: float = 0.0) -> None:
        """Start at rest at ``q0_rad`` (active joints, Radians), path position ``q_star0_rad``."""
        q0 = np.array(q0_rad, dtype=np.float64)
        self.metrics = TrackingMetrics(joint_peak_speeds_rad_s=[0.0] * self.kin.n, joint_peak_torques_nm=[0.0] * self.kin.n)
        self.time_s, self.power_w = 0.0, 0.0
        qdot = self._rates(q0, q_star0_rad, 0.0)
        self._sample(0.0, q0, qdot, q_star0_rad, 0.0, 0.0)

    def start_interval(self) -> None:
        """Start new interval peaks (``metrics.interval_peak_*``) from the latest sample.

        The env calls this before each step, so the interval peaks are that step's own
        (its start sample included), whatever tracker subclass advances it.
        """
        m = self.metrics
        m.interval_peak_speeds_rad_s, m.interval_peak_torques_nm = self._abs_speeds, self._abs_torques

    def advance(self, rate: RateFunction, duration_s: float, n_substeps: int) -> None:
        """Integrate for ``duration_s`` seconds in ``n_substeps`` equal inner steps.

        Args:
            rate: ``t -> (qdot*, qddot*)`` over the interval; ``qdot*`` continuous with the
                previous interval, ``qddot*`` may jump at its start (sampled on both sides).
            duration_s: length of the interval (Seconds).
            n_substeps: number of inner steps, each sampled at its end.

        Every inner step is checked between its samples too, since a step can jump to
        another branch of the inverse kinematics while the rates at both ends look
        bounded. It fails when the step's error estimate ``h^2/3 |g(Y) - g|`` passes
        :data:`STEP_ERROR_LIMIT_RAD`, when the joints move farther than
        :data:`STEP_DISPLACEMENT_FACTOR` ``* h *`` the largest of the step's sampled rates,
        or farther than ``h * singular_joint_speed_rad_s`` (a mean rate above the bound;
        Euclidean norms, so no joint moves farther than that in a step that passes), or
        (``check_det_sign``) when det J at ``Y`` or at the end has the other sign than at
        the start.

        Raises:
            SingularityError: the joint rates became unbounded, or an inner step failed
                its checks; the attributes keep the last good sample.
        """
        # nm_gym._physics_kernels.reference_step is a compiled copy of this loop for the physics modes'
        # reference (tests/test_physics.py holds the two to the bit): a change here is a change there.
        h = duration_s / n_substeps
        t0 = self.time_s
        g1 = self._boundary_sample(rate(t0)[1])
        q, s, sd = self.q_rad, self.q_star_rad, self.q_star_dot_rad_s
        det0, check_det, bound = self.det_j, self.check_det_sign, self.singular_speed
        # The joint vectors as plain-float lists (q, f = qdot, g = qddot), each made once and
        # used by both the stages and the checks.
        q_l, f1_l, g1_l = q.tolist(), self.qdot_rad_s.tolist(), g1.tolist()
        rate_start = _hypot(*f1_l)  # rad/s, Euclidean norm of the joint rates
        half_h, h2_8, h2_6, h2_3 = 0.5 * h, 0.125 * h * h, h * h / 6.0, h * h / 3.0  # s, s^2
        for k in range(1, n_substeps + 1):
            t_end = t0 + k * h
            sd_mid, sdd_mid = rate(t_end - 0.5 * h)
            sd_end, sdd_end = rate(t_end)
            s_mid = s + 0.25 * h * (sd + sd_mid)  # trapezoid over the first half-step
            s_end = s + h / 6.0 * (sd + 4.0 * sd_mid + sd_end)  # Simpson
            # Two-derivative RK, order 4: f = qdot and g = qddot at the start and at
            # Y = q + h/2 f + h^2/8 g; then q + h f + h^2/6 (g + 2 g(Y)). In plain floats, in
            # the order mju_addScl (a + scale * b) took them: at n = 6 a list comprehension
            # is cheaper than numpy or mju_* calls (about 1 us each through the bindings).
            y = np.array([qi + fi * half_h + gi * h2_8 for qi, fi, gi in zip(q_l, f1_l, g1_l)])
            f_mid = self._rates(y, s_mid, sd_mid)
            det_mid = self._det_from_lu() if check_det else det0
            g_mid_l = self._accel(f_mid, s_mid, sd_mid, sdd_mid).tolist()
            error_rad = h2_3 * _dist(g_mid_l, g1_l)
            q_next_l = [qi + fi * h + (gi + gmi * 2.0) * h2_6 for qi, fi, gi, gmi in zip(q_l, f1_l, g1_l, g_mid_l)]
            q_next = np.array(q_next_l)
            f_end = self._rates(q_next, s_end, sd_end)
            det_end = self._det_from_lu()
            f_end_l = f_end.tolist()
            moved_rad = _dist(q_next_l, q_l)
            rate_end = _hypot(*f_end_l)
            allowed_rad = h * min(STEP_DISPLACEMENT_FACTOR * max(rate_start, _hypot(*f_mid.tolist()), rate_end), bound)
            if not (error_rad <= STEP_ERROR_LIMIT_RAD and moved_rad <= allowed_rad) or (
                check_det and (det_mid * det0 <= 0.0 or det_end * det0 <= 0.0)
            ):
                raise SingularityError(
                    f"the inner step to t = {t_end:.6g} s did not resolve the motion: error estimate "
                    f"{error_rad:.3g} rad (limit {STEP_ERROR_LIMIT_RAD}), joints moved {moved_rad:.3g} rad "
                    f"where the rates allow {allowed_rad:.3g} rad, det J {det0:.3e} -> {det_mid:.3e} -> "
                    f"{det_end:.3e} m^3"
                )
            q_l, f1_l = q_next_l, f_end_l
            s, sd = s_end, sd_end
            self._sample(t_end, q_next, f_end, s, sd, sdd_end, det_end, f_end_l)
            det0, rate_start = det_end, rate_end
            if k < n_substeps:
                g1_l = self.qddot_rad_s2.tolist()
