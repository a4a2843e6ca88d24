"""The tracking loop for a batch of sub-envs: :mod:`nm_gym.tracking` and :mod:`nm_gym.ik` in array form.

:class:`BatchTracker` integrates ``B`` sub-envs at once, each on its own path
(:class:`~nm_gym.vector.paths.BatchPaths`) from its own start, with the single tracker's
three inverse-kinematics laws (``"exact"``: :class:`nm_gym.tracking.PathTracker`,
``"dls"``: :class:`nm_gym.ik.DLSTracker`, ``"adjugate"``: :class:`nm_gym.ik.AdjugateTracker`),
the same order-4 two-derivative Runge-Kutta inner steps, the same between-sample checks,
boundary sample, inverse-dynamics torques and running metrics. Every check is per sub-env: a
sub-env whose inner step fails keeps its last good sample (as the single tracker does when it
raises :class:`~nm_gym.tracking.SingularityError`) while the others go on.

Arrays carry the batch on their last axis; joint vectors are (6, B) in S1 S2 E1 E2 W1 W2
order. After :meth:`BatchTracker.reset` and every :meth:`BatchTracker.advance` the attributes
describe the latest sample of each sub-env, with the names and units of ``PathTracker``'s
attributes and ``TrackingMetrics``' fields.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

import nm_gym
from nm_gym.errors import NmGymError
from nm_gym.ik import _ADJ_STEP_FRACTION, _EXTRAPOLATION_WEIGHTS, adjugates, check_mode
from nm_gym.tracking import STEP_DISPLACEMENT_FACTOR, STEP_ERROR_LIMIT_RAD, SingularityError
from nm_gym.vector.kinematics import BatchKinematics, Dynamics, Frames, Motion
from nm_gym.vector.paths import BatchPaths

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]
# times (K, B) -> (path rate qdot* (K, B) rad/s, qddot* (K, B) rad/s^2); in the adjugate mode (b, bdot).
BatchRateFunction = Callable[[FloatArray], tuple[FloatArray, FloatArray]]

SOLVERS: tuple[str, ...] = ("auto", "general")
# How the exact law's step runs: numpy arrays (the default) or the compiled kernel (needs numba).
ACCELERATORS: tuple[str, ...] = ("numpy", "numba")


def default_accelerator() -> str:
    """What an ``"auto"`` accelerator is here: ``"numba"`` where the ``fast`` extra is installed, else ``"numpy"``."""
    return "numpy" if nm_gym.missing_modules("fast") else "numba"


# The per-sub-env state: the latest sample (PathTracker's attributes) and the running metrics.
_STATE_FIELDS: tuple[str, ...] = (
    "time_s",
    "q_rad",
    "qdot_rad_s",
    "qddot_rad_s2",
    "tau_nm",
    "q_star_rad",
    "q_star_dot_rad_s",
    "q_star_ddot_rad_s2",
    "det_j",
    "tracking_error_m",
    "power_w",
    "tip_position_m",
    "wrist_axis_distance_m",
    "peak_joint_speed_rad_s",
    "peak_joint_speed_joint",
    "peak_joint_torque_nm",
    "peak_joint_torque_joint",
    "work_j",
    "max_tracking_error_m",
    "min_abs_det_j",
    "min_wrist_axis_distance_m",
    "joint_peak_speeds_rad_s",
    "joint_peak_torques_nm",
    "interval_peak_speeds_rad_s",
    "interval_peak_torques_nm",
    "abs_speeds",
    "abs_torques",
    "b",
    "b_dot",
)
_TORQUE_FIELDS: tuple[str, ...] = (
    "peak_joint_torque_nm",
    "peak_joint_torque_joint",
    "joint_peak_torques_nm",
    "interval_peak_torques_nm",
    "abs_torques",
    "power_w",
)
_IDENTITY6 = np.eye(6)
# The inverse-dynamics terms of the latest sample (kinematics.Dynamics' fields), kept for the boundary sample.
_DYNAMICS_KEYS: tuple[str, ...] = Dynamics._fields


def _norm(x: FloatArray) -> FloatArray:
    """Euclidean norm over the first axis (the joints)."""
    return np.sqrt((x * x).sum(0))


def _solve(a: FloatArray, rhs: FloatArray) -> FloatArray:
    """``a^-1 rhs`` for (n, n, B) and (n, B), batch last; an exactly singular matrix gives NaN, not an exception."""
    stack = a.transpose(2, 0, 1)
    try:
        return np.asarray(np.linalg.solve(stack, rhs.T[..., None])[..., 0].T, dtype=np.float64)
    except np.linalg.LinAlgError:
        out = np.full(rhs.T.shape, np.nan)
        for i in range(stack.shape[0]):
            try:
                out[i] = np.linalg.solve(stack[i], rhs[:, i])
            except np.linalg.LinAlgError:
                pass
        return out.T


def _adjugates(jac: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`nm_gym.ik.adjugates` of (..., 6, 6, B) matrices, batch last: ``(det (..., B), adj (..., 6, 6, B))``.

    Non-finite matrices (a sub-env that blew up) get the identity's, so the SVD never fails
    for the whole batch; their rows fail the step's checks anyway.
    """
    stack = np.moveaxis(jac, -1, -3)
    finite = np.asarray(np.isfinite(stack).all(axis=(-2, -1)))
    if not finite.all():
        stack = np.where(finite[..., None, None], stack, _IDENTITY6)
    det, adj = adjugates(stack)
    return det, np.moveaxis(adj, -3, -1)


def adjugate_derivative_times(jac: FloatArray, jac_dot: FloatArray, w: FloatArray) -> FloatArray:
    """:func:`nm_gym.ik.adjugate_derivative_times` for (6, 6, B), (6, 6, B), (6, B), batch last: ``D adj(J)[Jdot] w`` (6, B)."""
    k_norm = np.sqrt((jac_dot * jac_dot).sum((0, 1)))
    j_norm = np.sqrt((jac * jac).sum((0, 1)))
    moving = k_norm != 0.0
    h = _ADJ_STEP_FRACTION * np.maximum(j_norm, 1e-300) / np.where(moving, k_norm, 1.0)
    eps = h * np.array([1.0, -1.0, 2.0, -2.0, 3.0, -3.0])[:, None]  # (6, B)
    _, adj = _adjugates(jac[None] + eps[:, None, None] * jac_dot[None])
    p = np.einsum("eijb,jb->eib", adj, w)
    d1, d2, d3 = ((p[2 * i] - p[2 * i + 1]) / (2.0 * (i + 1) * h) for i in range(3))
    a1, a2, a3 = _EXTRAPOLATION_WEIGHTS
    return np.where(moving, a1 * d1 + a2 * d2 + a3 * d3, 0.0)


def _mat_vec(mat: FloatArray, vec: FloatArray) -> FloatArray:
    """``mat @ vec`` for (n, m, B) and (m, B)."""
    return (mat * vec[None]).sum(1)


def _mat_t_vec(mat: FloatArray, vec: FloatArray) -> FloatArray:
    """``mat^T @ vec`` for (n, m, B) and (n, B)."""
    return (mat * vec[:, None]).sum(0)


class BatchTracker:
    """Integrates ``B`` sub-envs along their paths and samples rates and torques (module docstring).

    Args:
        kin: batched kinematics of the env's model.
        n_envs: the batch size ``B``.
        kp_1_s: position/orientation feedback gain (1/s).
        singular_joint_speed_rad_s: a sampled joint rate above this ends the sub-env's step (singular).
        inverse_kinematics: ``"exact"``, ``"dls"`` or ``"adjugate"`` (:data:`nm_gym.params.IK_MODES`).
        dls_damping: ``lambda0`` of the DLS law (m/rad).
        dls_threshold_m3: ``w0`` of the DLS schedule (m^3), or None for a constant ``lambda0``.
        solver: ``"auto"`` (the decoupled spherical-wrist inverse where the model has one) or
            ``"general"`` (batched LU), for the exact law.
        accelerator: ``"numpy"`` (the default) or ``"numba"``: the exact law's step as one
            compiled kernel (:mod:`nm_gym.vector._numba_kernels`; needs numba, the decoupled
            solver and the exact law).

    Attributes:
        paths: the sub-envs' paths; set a column (:meth:`BatchPaths.set`) before resetting that sub-env.
    """

    def __init__(
        self,
        kin: BatchKinematics,
        n_envs: int,
        kp_1_s: float,
        singular_joint_speed_rad_s: float,
        *,
        inverse_kinematics: str = "exact",
        dls_damping: float = 0.0,
        dls_threshold_m3: float | None = None,
        solver: str = "auto",
        accelerator: str = "numpy",
    ) -> None:
        self.mode = check_mode("inverse_kinematics", inverse_kinematics)
        if solver not in SOLVERS:
            raise NmGymError(f"solver must be one of {list(SOLVERS)}, got {solver!r}")
        if accelerator not in ACCELERATORS:
            raise NmGymError(f"accelerator must be one of {list(ACCELERATORS)}, got {accelerator!r}")
        self.kin = kin
        self.n = n_envs
        self.kp = float(kp_1_s)
        self.singular_speed = float(singular_joint_speed_rad_s)
        self.damping, self.threshold_m3 = float(dls_damping), dls_threshold_m3
        self.check_det_sign = self.mode == "exact"
        self._general = solver == "general" or not kin.spherical_wrist
        self.paths = BatchPaths(n_envs)
        n, j = n_envs, kin.n
        zeros = lambda *shape: np.zeros((*shape, n))  # noqa: E731
        self.time_s, self.q_rad, self.qdot_rad_s, self.qddot_rad_s2, self.tau_nm = (
            zeros(),
            zeros(j),
            zeros(j),
            zeros(j),
            zeros(j),
        )
        self.q_star_rad, self.q_star_dot_rad_s, self.q_star_ddot_rad_s2 = zeros(), zeros(), zeros()
        self.det_j, self.tracking_error_m, self.power_w = zeros(), zeros(), zeros()
        self.tip_position_m, self.wrist_axis_distance_m = zeros(3), np.full(n, np.inf)
        self.peak_joint_speed_rad_s, self.peak_joint_torque_nm = zeros(), zeros()
        self.peak_joint_speed_joint = np.zeros(n, dtype=np.int64)
        self.peak_joint_torque_joint = np.zeros(n, dtype=np.int64)
        self.work_j, self.max_tracking_error_m = zeros(), zeros()
        self.min_abs_det_j, self.min_wrist_axis_distance_m = np.full(n, np.inf), np.full(n, np.inf)
        self.joint_peak_speeds_rad_s, self.joint_peak_torques_nm = zeros(j), zeros(j)
        self.interval_peak_speeds_rad_s, self.interval_peak_torques_nm = zeros(j), zeros(j)
        self.abs_speeds, self.abs_torques = zeros(j), zeros(j)
        # Adjugate mode: the latest sample's signed gain s0 b and its rate, w0 and s0 per sub-env.
        self.b, self.b_dot = zeros(), zeros()
        self.det_ref_m3, self.det_sign0 = np.ones(n), np.ones(n)
        # What the boundary sample needs of the latest sample's evaluation (mode-specific), batch last.
        self._cache: dict[str, FloatArray] = {}
        self.accelerator = accelerator
        self._kernels: Any = None
        if accelerator == "numba":
            if self.mode != "exact" or self._general or kin.has_joint_offsets:
                raise NmGymError(
                    f"accelerator='numba' runs the exact law with the decoupled solver; got inverse_kinematics={self.mode!r}, "
                    f"solver={solver!r} (spherical wrist: {kin.spherical_wrist})"
                )
            self._kernels = _load_kernels()
            self._constants = kin.constants()

    # -- evaluations of the closed loop -----------------------------------------------------
    def _errors(self, fk: Frames, paths: BatchPaths, cq: FloatArray, sq: FloatArray) -> FloatArray:
        """``e = [x_d - x; e_o]`` (6, B): position (m) and small-angle orientation (rad) errors, base frame."""
        ex = paths.position(cq, sq) - fk.tip5[:3]
        return np.concatenate((ex, self.kin.orientation_error(fk, paths.rot_base_tip)))

    def _rates_exact(self, q: FloatArray, s: FloatArray, sd: FloatArray, paths: BatchPaths) -> dict[str, Any]:
        """``qdot = J^-1 v_ref`` (PathTracker._rates) with J^-1, det J and the errors there."""
        fk = self.kin.forward(q)
        cq, sq = np.cos(s), np.sin(s)
        err = self._errors(fk, paths, cq, sq)
        v_ref = self.kp * err
        v_ref[:3] += paths.velocity(cq, sq, sd)
        if self._general:
            jinv, det = self.kin._inverse_general(self.kin.jacobian(fk))
        else:
            jinv, det = self.kin.inverse_jacobian(fk)
        return {"fk": fk, "cq": cq, "sq": sq, "err": err, "jinv": jinv, "det": det, "qdot": _mat_vec(jinv, v_ref)}

    def _accel_exact(
        self, ev: dict[str, Any], sd: FloatArray, sdd: FloatArray, paths: BatchPaths
    ) -> tuple[FloatArray, Motion]:
        """``qddot = J^-1 (a_ref - Jdot qdot)`` at the evaluation ``ev`` (PathTracker._accel)."""
        kp2 = self.kp * self.kp
        mo = self.kin.motion(ev["fk"], ev["qdot"])
        err = ev["err"]
        a_d = paths.acceleration(ev["cq"], ev["sq"], sd, sdd)
        rhs = np.concatenate((a_d - kp2 * err[:3], -kp2 * err[3:])) - self.kin.jacobian_dot_qdot(mo)
        return _mat_vec(ev["jinv"], rhs), mo

    def _dls_damping_sq(self, det: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:func:`nm_gym.ik.dls_damping_sq` per sub-env: ``(lambda^2, d lambda^2 / d det J)``."""
        lam0_sq = self.damping * self.damping
        if self.threshold_m3 is None:
            return np.full_like(det, lam0_sq), np.zeros_like(det)
        x = det / self.threshold_m3
        inside = np.abs(x) < 1.0
        one_minus = 1.0 - x * x
        return (
            np.where(inside, lam0_sq * one_minus * one_minus, 0.0),
            np.where(inside, -4.0 * lam0_sq * one_minus * x / self.threshold_m3, 0.0),
        )

    def _common(self, q: FloatArray, s: FloatArray, paths: BatchPaths) -> dict[str, Any]:
        """J, the errors and ``t*`` at ``(q, q*)`` (DLSTracker._eval_common)."""
        fk = self.kin.forward(q)
        cq, sq = np.cos(s), np.sin(s)
        t_star = np.concatenate((paths.tangent(cq, sq), np.zeros((3, q.shape[-1]))))
        return {
            "fk": fk,
            "cq": cq,
            "sq": sq,
            "jac": self.kin.jacobian(fk),
            "err": self._errors(fk, paths, cq, sq),
            "t_star": t_star,
        }

    def _rates_dls(self, q: FloatArray, s: FloatArray, sd: FloatArray, paths: BatchPaths) -> dict[str, Any]:
        """Damped least-squares rates ``(J^T J + lambda^2 I)^-1 J^T v_ref`` (DLSTracker._rates)."""
        ev = self._common(q, s, paths)
        jac = ev["jac"]
        det = np.linalg.det(jac.transpose(2, 0, 1))
        lam_sq, dlam_ddet = self._dls_damping_sq(det)
        v_ref = ev["t_star"] * sd + self.kp * ev["err"]
        a = np.einsum("kib,kjb->ijb", jac, jac)
        a[np.arange(6), np.arange(6)] += lam_sq
        ev.update(det=det, lam_sq=lam_sq, dlam=dlam_ddet, v_ref=v_ref, a=a, qdot=_solve(a, _mat_t_vec(jac, v_ref)))
        return ev

    def _accel_dls(
        self, ev: dict[str, Any], sd: FloatArray, sdd: FloatArray, paths: BatchPaths
    ) -> tuple[FloatArray, Motion]:
        """The exact ``qddot`` of the DLS law (DLSTracker._accel, :func:`nm_gym.ik.dls_accel`)."""
        fk, jac, t_star, v_ref, qdot = ev["fk"], ev["jac"], ev["t_star"], ev["v_ref"], ev["qdot"]
        mo = self.kin.motion(fk, qdot)
        jdot = self.kin.jacobian_dot(fk, mo)
        t_prime = np.concatenate((paths.tangent_derivative(ev["cq"], ev["sq"]), np.zeros((3, qdot.shape[-1]))))
        j_qdot = _mat_vec(jac, qdot)
        v_dot = t_prime * (sd * sd) + t_star * sdd + self.kp * (t_star * sd - j_qdot)
        dlam = ev["dlam"]
        lam_sq_dot = np.zeros_like(dlam)
        scheduled = np.flatnonzero(dlam != 0.0)
        if scheduled.size:
            _, adj = _adjugates(jac[..., scheduled])
            lam_sq_dot[scheduled] = dlam[scheduled] * np.einsum("ijb,jib->b", adj, jdot[..., scheduled])
        rhs = (
            _mat_t_vec(jdot, v_ref)
            + _mat_t_vec(jac, v_dot)
            - _mat_t_vec(jdot, j_qdot)
            - _mat_t_vec(jac, _mat_vec(jdot, qdot))
            - lam_sq_dot * qdot
        )
        return _solve(ev["a"], rhs), mo

    def _eval_adjugate(
        self, q: FloatArray, s: FloatArray, b: FloatArray, b_dot: FloatArray, paths: BatchPaths, det_ref: FloatArray
    ) -> dict[str, Any]:
        """Natural motion in adjugate form at ``(q, q*)`` for the signed gain ``b`` and its rate (AdjugateTracker._eval)."""
        kp = self.kp
        ev = self._common(q, s, paths)
        jac, err, t_star = ev["jac"], ev["err"], ev["t_star"]
        det, adj = _adjugates(jac)
        w0_sq, det_sq = det_ref * det_ref, det * det
        w = b * t_star + (kp * det / (w0_sq + det_sq)) * err
        qdot = _mat_vec(adj, w)
        sd = b * det
        mo = self.kin.motion(ev["fk"], qdot)
        jdot = self.kin.jacobian_dot(ev["fk"], mo)
        t_prime = np.concatenate((paths.tangent_derivative(ev["cq"], ev["sq"]), np.zeros((3, q.shape[-1]))))
        ddet = np.einsum("ijb,jib->b", adj, jdot)
        e_dot = t_star * sd - _mat_vec(jac, qdot)
        g = det / (w0_sq + det_sq)
        g_prime = (w0_sq - det_sq) / ((w0_sq + det_sq) * (w0_sq + det_sq))
        w_dot = b_dot * t_star + (b * sd) * t_prime + kp * (g_prime * ddet * err + g * e_dot)
        qddot = adjugate_derivative_times(jac, jdot, w) + _mat_vec(adj, w_dot)
        ev.update(det=det, adj=adj, qdot=qdot, sd=sd, qddot=qddot, sdd=b_dot * det + b * ddet, motion=mo)
        return ev

    # -- samples ----------------------------------------------------------------------------
    def _sample(
        self,
        time_s: FloatArray,
        q: FloatArray,
        qdot: FloatArray,
        q_star: FloatArray,
        q_star_dot: FloatArray,
        q_star_ddot: FloatArray,
        det: FloatArray,
        qddot: FloatArray,
        ev: dict[str, Any],
        mo: Motion,
        state: dict[str, FloatArray],
    ) -> tuple[dict[str, FloatArray], dict[str, FloatArray]]:
        """The sample at ``(q, qdot)`` (PathTracker._sample): the new state and cache of every sub-env, uncommitted."""
        kin, fk = self.kin, ev["fk"]
        dyn = kin.dynamics(fk)
        tau = kin.inverse_dynamics(dyn, mo, qddot)
        speeds = np.abs(qdot)
        peak = speeds.max(0)
        power = np.abs(tau * qdot).sum(0)
        err3 = ev["err"][:3]
        error = np.sqrt((err3 * err3).sum(0))
        new = {
            "time_s": time_s,
            "q_rad": q,
            "qdot_rad_s": qdot,
            "qddot_rad_s2": qddot,
            "tau_nm": tau,
            "q_star_rad": q_star,
            "q_star_dot_rad_s": q_star_dot,
            "q_star_ddot_rad_s2": q_star_ddot,
            "det_j": det,
            "tracking_error_m": error,
            "power_w": power,
            "tip_position_m": fk.tip5[:3],
            "work_j": state["work_j"] + 0.5 * (time_s - state["time_s"]) * (power + state["power_w"]),
            "abs_speeds": speeds,
            "joint_peak_speeds_rad_s": _fold(state["joint_peak_speeds_rad_s"], speeds),
            "interval_peak_speeds_rad_s": _fold(state["interval_peak_speeds_rad_s"], speeds),
        }
        # The running maxima and minima of PathTracker._sample; fmax/fmin keep the old value where the
        # new one is NaN, as "if new > old" does (speeds are never NaN here: the step checked them).
        new["peak_joint_speed_rad_s"] = np.maximum(peak, state["peak_joint_speed_rad_s"])
        new["peak_joint_speed_joint"] = np.where(
            peak > state["peak_joint_speed_rad_s"], speeds.argmax(0), state["peak_joint_speed_joint"]
        )
        new.update(_fold_torque(state, tau))
        new["max_tracking_error_m"] = np.fmax(error, state["max_tracking_error_m"])
        new["min_abs_det_j"] = np.fmin(np.abs(det), state["min_abs_det_j"])
        wrist = np.hypot(fk.wrist5[0], fk.wrist5[1])
        new["wrist_axis_distance_m"] = wrist
        new["min_wrist_axis_distance_m"] = np.fmin(wrist, state["min_wrist_axis_distance_m"])
        cache = dict(zip(_DYNAMICS_KEYS, dyn))
        if self.mode == "exact":
            cache.update(jinv3=ev["jinv"][:, :3], cq=ev["cq"], sq=ev["sq"])
        elif self.mode == "dls":
            cache.update(a=ev["a"], jac=ev["jac"], t_star=ev["t_star"])
        else:
            cache.update(adj=ev["adj"], t_star=ev["t_star"])
        return new, cache

    def _state(self) -> dict[str, FloatArray]:
        return {name: getattr(self, name) for name in _STATE_FIELDS}

    def _commit(self, new: dict[str, FloatArray], cache: dict[str, FloatArray] | None, ok: BoolArray) -> None:
        """Write the rows ``ok`` of ``new`` (and the evaluation ``cache``) into the state; the others keep theirs."""
        if ok.all():
            for name, value in new.items():
                setattr(self, name, value)
            if cache is not None:
                self._cache.update(cache)
            return
        if not ok.any():
            return
        for name, value in new.items():
            setattr(self, name, np.where(ok, value, getattr(self, name)))
        if cache is not None:
            for name, value in cache.items():
                self._cache[name] = np.where(ok, value, self._cache[name])

    def _boundary_dq(self, jump: FloatArray) -> FloatArray:
        """The change of ``qddot`` (6, B) when ``qddot*`` (``bdot``) jumps by ``jump`` (B,) at the latest sample."""
        cache = self._cache
        if self.mode == "exact":
            dx = self.paths.acceleration(cache["cq"], cache["sq"], np.zeros_like(jump), jump)
            return _mat_vec(cache["jinv3"], dx)
        t_jump = cache["t_star"] * jump
        if self.mode == "dls":
            return _solve(cache["a"], _mat_t_vec(cache["jac"], t_jump))
        return _mat_vec(cache["adj"], t_jump)

    def _boundary_sample(self, q_star_ddot: FloatArray, active: BoolArray) -> FloatArray:
        """Torques just after the step boundary where ``qddot*`` (``bdot`` in the adjugate mode) may jump.

        As ``PathTracker._boundary_sample``: where the jump is non-zero, ``qddot`` moves by
        ``J^-1 [t_v*; 0] jump`` (the law's own map in the other modes), the torques there
        (affine in ``qddot`` at the sample's pose and rates) are folded into the peaks and
        the next work interval starts from their power. Elsewhere nothing changes.

        Returns:
            ``qddot`` (6, B) just after the boundary (rad/s^2).
        """
        previous = self.b_dot if self.mode == "adjugate" else self.q_star_ddot_rad_s2
        jumped = (q_star_ddot != previous) & active
        if not jumped.any():
            return self.qddot_rad_s2
        jump = np.where(jumped, q_star_ddot - previous, 0.0)
        with np.errstate(all="ignore"):
            dq = self._boundary_dq(jump)
            dyn = Dynamics(*(self._cache[k] for k in _DYNAMICS_KEYS))
            tau = self.tau_nm + self.kin.inverse_dynamics_delta(dyn, dq)
        new = _fold_torque({name: getattr(self, name) for name in _TORQUE_FIELDS}, tau)
        new["power_w"] = np.abs(tau * self.qdot_rad_s).sum(0)
        if self.mode == "adjugate":
            new["q_star_ddot_rad_s2"] = self.q_star_ddot_rad_s2 + jump * self.det_j
        qddot = self.qddot_rad_s2 + dq
        if not jumped.all():
            qddot = np.where(jumped, qddot, self.qddot_rad_s2)
            new = {name: np.where(jumped, value, getattr(self, name)) for name, value in new.items()}
        for name, value in new.items():
            setattr(self, name, value)
        return qddot

    # -- public -------------------------------------------------------------------------------
    def reset(self, rows: IntArray, q0_rad: FloatArray, q_star0_rad: FloatArray) -> None:
        """Start the sub-envs ``rows`` at rest at ``q0_rad`` (6, len(rows)), path positions ``q_star0_rad``.

        Their paths must be set in :attr:`paths` first. As ``PathTracker.reset`` (the adjugate
        mode also takes ``w0 = |det J|`` and ``s0 = sign(det J)`` there).

        Raises:
            SingularityError: the adjugate mode at a start with ``det J = 0``.
        """
        rows = np.asarray(rows, dtype=np.int64)
        m, j = rows.size, self.kin.n
        q0 = np.array(q0_rad, dtype=np.float64).reshape(j, m)
        s0 = np.array(q_star0_rad, dtype=np.float64).reshape(m)
        paths = self.paths.subset(rows)
        zeros = np.zeros(m)
        state = {
            name: np.zeros((j, m)) if getattr(self, name).ndim == 2 else np.zeros(m, dtype=getattr(self, name).dtype)
            for name in _STATE_FIELDS
        }
        state["tip_position_m"] = np.zeros((3, m))
        for name in ("min_abs_det_j", "min_wrist_axis_distance_m", "wrist_axis_distance_m"):
            state[name] = np.full(m, np.inf)
        if self.mode == "adjugate":
            det0 = np.linalg.det(self.kin.jacobian(self.kin.forward(q0)).transpose(2, 0, 1))
            if np.any(det0 == 0.0):
                bad = int(np.flatnonzero(det0 == 0.0)[0])
                raise SingularityError(
                    f"natural motion in adjugate form needs a non-singular start, det J = 0 at {q0[:, bad].tolist()}"
                )
            det_ref, sign0 = np.abs(det0), np.copysign(1.0, det0)
            ev = self._eval_adjugate(q0, s0, zeros, zeros, paths, det_ref)
            qdot, qddot, mo, det = ev["qdot"], ev["qddot"], ev["motion"], ev["det"]
        else:
            ev = (self._rates_exact if self.mode == "exact" else self._rates_dls)(q0, s0, zeros, paths)
            qdot, det = ev["qdot"], ev["det"]
            qddot, mo = (self._accel_exact if self.mode == "exact" else self._accel_dls)(ev, zeros, zeros, paths)
        new, cache = self._sample(zeros, q0, qdot, s0.copy(), zeros, zeros, det, qddot, ev, mo, state)
        new["interval_peak_speeds_rad_s"], new["interval_peak_torques_nm"] = new["abs_speeds"], new["abs_torques"]
        for name in _STATE_FIELDS:
            value = new.get(name, state[name])
            full = getattr(self, name).copy()
            full[..., rows] = value
            setattr(self, name, full)
        if self.mode == "adjugate":
            self.det_ref_m3 = self.det_ref_m3.copy()
            self.det_ref_m3[rows] = det_ref
            self.det_sign0 = self.det_sign0.copy()
            self.det_sign0[rows] = sign0
        for name, value in cache.items():
            full = self._cache.get(name)
            if full is None or full.shape[:-1] != value.shape[:-1]:
                full = np.full((*value.shape[:-1], self.n), np.nan)
            else:
                full = full.copy()
            full[..., rows] = value
            self._cache[name] = full

    def start_interval(self) -> None:
        """Start new interval peaks from the latest sample (PathTracker.start_interval)."""
        self.interval_peak_speeds_rad_s, self.interval_peak_torques_nm = self.abs_speeds.copy(), self.abs_torques.copy()

    def advance_blended(
        self,
        command0: FloatArray,
        command_rate: FloatArray,
        duration_s: FloatArray,
        ramp_time_s: FloatArray,
        ramp: bool,
        step_s: float,
        n_substeps: int,
        active: BoolArray,
    ) -> tuple[BoolArray, FloatArray]:
        """:meth:`advance` under the env's command: blended linearly over the step, times the quintic ramp.

        The path rate at time ``t`` is ``rho(t) (c0 + cdot (t - t0))`` with ``t0`` the latest
        sample's time and ``rho`` :func:`nm_gym.ramp.quintic_ramp` of the episode's duration and
        ramp time (1 without the ramp), as ``PA10CircleTrackingEnv.step``'s ``rate``.

        Args:
            command0, command_rate: (B,) the command at the step's start and its rate (the
                command's unit per second).
            duration_s, ramp_time_s: (B,) each sub-env's episode duration and ramp time (Seconds).
            ramp: whether the ramp applies.
            step_s, n_substeps: the control step (Seconds) and its inner steps.
            active: (B,) the sub-envs to step.

        Returns:
            ``(failed (B,), ramp factor rho (B,) at each active sub-env's latest sample time)``.
        """
        t0 = self.time_s
        if self._kernels is not None:
            return self._advance_compiled(
                command0, command_rate, duration_s, ramp_time_s, ramp, step_s, n_substeps, active
            )
        last: list[FloatArray] = []

        def rate(t: FloatArray) -> tuple[FloatArray, FloatArray]:
            c = command0 + command_rate * (t - t0)
            if not ramp:
                return c, np.broadcast_to(command_rate, t.shape)
            rho, rho_dot = quintic_ramp(t, duration_s, ramp_time_s)
            last[:] = [t[-1], rho[-1]]
            return rho * c, rho_dot * c + rho * command_rate

        failed = self.advance(rate, step_s, n_substeps, active)
        if not ramp:
            return failed, np.ones(self.n)
        t_end, rho_end = last
        if np.array_equal(t_end, self.time_s):  # every sub-env ended its step: computed already
            return failed, rho_end
        return failed, quintic_ramp(self.time_s, duration_s, ramp_time_s)[0]

    def _advance_compiled(
        self,
        command0: FloatArray,
        command_rate: FloatArray,
        duration_s: FloatArray,
        ramp_time_s: FloatArray,
        ramp: bool,
        step_s: float,
        n_substeps: int,
        active: BoolArray,
    ) -> tuple[BoolArray, FloatArray]:
        """:meth:`advance_blended` by the numba kernel (the state arrays are updated in place)."""
        paths = self.paths
        state = (
            self.time_s, self.q_rad, self.qdot_rad_s, self.qddot_rad_s2, self.tau_nm, self.q_star_rad, self.q_star_dot_rad_s,
            self.q_star_ddot_rad_s2, self.det_j, self.tracking_error_m, self.power_w, self.tip_position_m, self.wrist_axis_distance_m,
        )  # fmt: skip
        metrics = (
            self.peak_joint_speed_rad_s, self.peak_joint_speed_joint, self.peak_joint_torque_nm, self.peak_joint_torque_joint,
            self.work_j, self.max_tracking_error_m, self.min_abs_det_j, self.min_wrist_axis_distance_m, self.joint_peak_speeds_rad_s,
            self.joint_peak_torques_nm, self.interval_peak_speeds_rad_s, self.interval_peak_torques_nm, self.abs_speeds, self.abs_torques,
        )  # fmt: skip
        failed = np.zeros(self.n, dtype=bool)
        ramp_now = np.ones(self.n)
        rate_args = (self.time_s.copy(), command0, command_rate, duration_s, ramp_time_s, bool(ramp))
        self._kernels.advance_exact(
            self._constants,
            (paths.centre_m, paths.a_vec_m, paths.b_vec_m, paths.rot_base_tip),
            rate_args,
            step_s / n_substeps,
            n_substeps,
            self.kp,
            self.singular_speed,
            STEP_ERROR_LIMIT_RAD,
            STEP_DISPLACEMENT_FACTOR,
            active,
            state,
            metrics,
            failed,
            ramp_now,
        )
        return failed, ramp_now

    def advance(
        self, rate: BatchRateFunction, duration_s: float, n_substeps: int, active: BoolArray | None = None
    ) -> BoolArray:
        """Integrate the sub-envs ``active`` (all by default) for ``duration_s`` in ``n_substeps`` inner steps.

        As ``PathTracker.advance`` (``AdjugateTracker.advance`` in the adjugate mode), per
        sub-env: ``rate`` maps times (K, B) (Seconds) to the path rate and its derivative
        (the gain and its rate in the adjugate mode). Sub-envs not ``active`` are left as they are.

        Returns:
            (B,) bool: the active sub-envs whose step failed (unbounded rates or an inner step
            that failed its checks); they keep their last good sample.
        """
        if active is None:
            active = np.ones(self.n, dtype=bool)
        h = duration_s / n_substeps
        t0 = self.time_s
        times = np.empty((2 * n_substeps + 1, self.n))
        times[0] = t0
        for k in range(1, n_substeps + 1):
            t_end = t0 + k * h
            times[2 * k - 1] = t_end - 0.5 * h
            times[2 * k] = t_end
        rates, rate_dots = rate(times)
        if self.mode == "adjugate":
            return self._advance_adjugate(times, rates, rate_dots, h, n_substeps, active)
        return self._advance_rates(times, rates, rate_dots, h, n_substeps, active)

    def _advance_rates(
        self, times: FloatArray, sds: FloatArray, sdds: FloatArray, h: float, n_substeps: int, active: BoolArray
    ) -> BoolArray:
        """PathTracker.advance (exact and DLS laws) for the batch."""
        rates_fn = self._rates_exact if self.mode == "exact" else self._rates_dls
        accel_fn = self._accel_exact if self.mode == "exact" else self._accel_dls
        paths = self.paths
        g1 = self._boundary_sample(sdds[0], active)
        q, s, sd = self.q_rad, self.q_star_rad, self.q_star_dot_rad_s
        det0, f1, bound = self.det_j, self.qdot_rad_s, self.singular_speed
        rate_start = _norm(f1)
        half_h, h2_8, h2_6, h2_3 = 0.5 * h, 0.125 * h * h, h * h / 6.0, h * h / 3.0
        alive = active.copy()
        failed = np.zeros(self.n, dtype=bool)
        with np.errstate(all="ignore"):
            for k in range(1, n_substeps + 1):
                sd_mid, sdd_mid, sd_end, sdd_end = sds[2 * k - 1], sdds[2 * k - 1], sds[2 * k], sdds[2 * k]
                s_mid = s + 0.25 * h * (sd + sd_mid)
                s_end = s + h / 6.0 * (sd + 4.0 * sd_mid + sd_end)
                y = q + f1 * half_h + g1 * h2_8
                ev_mid = rates_fn(y, s_mid, sd_mid, paths)
                det_mid = ev_mid["det"] if self.check_det_sign else det0
                g_mid, _ = accel_fn(ev_mid, sd_mid, sdd_mid, paths)
                error_rad = h2_3 * _norm(g_mid - g1)
                q_next = q + f1 * h + (g1 + g_mid * 2.0) * h2_6
                ev_end = rates_fn(q_next, s_end, sd_end, paths)
                f_end, det_end = ev_end["qdot"], ev_end["det"]
                moved_rad = _norm(q_next - q)
                rate_end = _norm(f_end)
                largest = np.maximum(np.maximum(rate_start, _norm(ev_mid["qdot"])), rate_end)
                allowed_rad = h * np.minimum(STEP_DISPLACEMENT_FACTOR * largest, bound)
                bad = ~((error_rad <= STEP_ERROR_LIMIT_RAD) & (moved_rad <= allowed_rad))
                if self.check_det_sign:
                    bad |= (det_mid * det0 <= 0.0) | (det_end * det0 <= 0.0)
                bad |= ~(np.abs(f_end).max(0) <= bound)  # the sample's own check (also catches NaN)
                ok = alive & ~bad
                failed |= alive & bad
                alive = ok
                if not ok.any():
                    break
                g_end, mo = accel_fn(ev_end, sd_end, sdd_end, paths)
                new, cache = self._sample(
                    times[2 * k], q_next, f_end, s_end, sd_end, sdd_end, det_end, g_end, ev_end, mo, self._state()
                )
                self._commit(new, cache, ok)
                q, s, sd, f1 = q_next, s_end, sd_end, f_end
                det0, rate_start = det_end, rate_end
                g1 = self.qddot_rad_s2
        return failed

    def _advance_adjugate(
        self, times: FloatArray, bs: FloatArray, b_dots: FloatArray, h: float, n_substeps: int, active: BoolArray
    ) -> BoolArray:
        """AdjugateTracker.advance for the batch: RK on ``qbar = [q; q*]``, no det J sign check."""
        paths, s0, det_ref, bound = self.paths, self.det_sign0, self.det_ref_m3, self.singular_speed
        b_dot_start = s0 * b_dots[0]
        g1 = self._boundary_sample(b_dot_start, active)
        self.b_dot = np.where(active, b_dot_start, self.b_dot)
        q, s, f1, sd, sdd = self.q_rad, self.q_star_rad, self.qdot_rad_s, self.q_star_dot_rad_s, self.q_star_ddot_rad_s2
        alive = active.copy()
        failed = np.zeros(self.n, dtype=bool)
        c_half, c_eighth, c_third, c_sixth = 0.5 * h, 0.125 * h * h, h * h / 3.0, h * h / 6.0
        with np.errstate(all="ignore"):
            for k in range(1, n_substeps + 1):
                b_mid, bd_mid, b_end, bd_end = bs[2 * k - 1], b_dots[2 * k - 1], bs[2 * k], b_dots[2 * k]
                y = q + c_half * f1 + c_eighth * g1
                y_s = s + c_half * sd + c_eighth * sdd
                ev_mid = self._eval_adjugate(y, y_s, s0 * b_mid, s0 * bd_mid, paths, det_ref)
                f_mid, g_mid, sdd_mid = ev_mid["qdot"], ev_mid["qddot"], ev_mid["sdd"]
                error_rad = c_third * _norm(g_mid - g1)
                q_next = q + h * f1 + c_sixth * (g1 + 2.0 * g_mid)
                s_next = s + h * sd + c_sixth * (sdd + 2.0 * sdd_mid)
                ev_end = self._eval_adjugate(q_next, s_next, s0 * b_end, s0 * bd_end, paths, det_ref)
                f_end, sd_end, g_end, sdd_end = ev_end["qdot"], ev_end["sd"], ev_end["qddot"], ev_end["sdd"]
                moved_rad = _norm(q_next - q)
                largest = np.maximum(np.maximum(_norm(f1), _norm(f_mid)), _norm(f_end))
                allowed_rad = h * np.minimum(STEP_DISPLACEMENT_FACTOR * largest, bound)
                bad = ~((error_rad <= STEP_ERROR_LIMIT_RAD) & (moved_rad <= allowed_rad))
                bad |= ~(np.abs(f_end).max(0) <= bound)
                ok = alive & ~bad
                failed |= alive & bad
                alive = ok
                if not ok.any():
                    break
                new, cache = self._sample(
                    times[2 * k],
                    q_next,
                    f_end,
                    s_next,
                    sd_end,
                    sdd_end,
                    ev_end["det"],
                    g_end,
                    ev_end,
                    ev_end["motion"],
                    self._state(),
                )
                new["b"], new["b_dot"] = s0 * b_end, s0 * bd_end
                self._commit(new, cache, ok)
                q, s, f1, sd, sdd, g1 = q_next, s_next, f_end, sd_end, sdd_end, g_end
        return failed

    def sub_env_state(self, i: int) -> dict[str, object]:
        """Sub-env ``i``'s latest sample and metrics as plain Python values (PathTracker's attribute names)."""
        out: dict[str, object] = {}
        for name in _STATE_FIELDS:
            value = getattr(self, name)[..., i]
            out[name] = value.copy() if value.ndim else value.item()
        return out


def quintic_ramp(t: FloatArray, duration_s: FloatArray, ramp_time_s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`nm_gym.ramp.quintic_ramp` elementwise (the same operations in the same order): ``(rho, d rho / dt (1/s))``."""
    ramped = ramp_time_s > 0.0
    rt = np.where(ramped, ramp_time_s, 1.0)
    up = t < ramp_time_s
    down = t > duration_s - ramp_time_s
    u = np.where(up, np.maximum(t, 0.0), np.maximum(duration_s - t, 0.0)) / rt
    u2 = u * u
    rho = u2 * u * (10.0 - 15.0 * u + 6.0 * u2)
    rho_dot = np.where(up, 30.0, -30.0) * u2 * (1.0 - u) * (1.0 - u) / rt
    inside = ramped & (up | down)
    return np.where(inside, rho, 1.0), np.where(inside, rho_dot, 0.0)


def _load_kernels() -> Any:
    """The numba kernels (the optional accelerator; numba is not a dependency of nm_gym)."""
    try:
        from nm_gym.vector import _numba_kernels
    except ModuleNotFoundError as exc:
        raise NmGymError("accelerator='numba' needs numba: pip install numba") from exc
    return _numba_kernels


def _fold(peaks: FloatArray, values: FloatArray) -> FloatArray:
    """Running per-joint peaks ``p if p > v else v`` (PathTracker's fold; a NaN value gives NaN, as there)."""
    return np.maximum(peaks, values)


def _fold_torque(state: dict[str, FloatArray], tau: FloatArray) -> dict[str, FloatArray]:
    """PathTracker._fold_torque for the batch: the new torque peaks of ``state`` after the torques ``tau``."""
    torques = np.abs(tau)
    peak = torques.max(0)
    up = peak > state["peak_joint_torque_nm"]
    return {
        "peak_joint_torque_nm": np.fmax(peak, state["peak_joint_torque_nm"]),  # "if peak > old" (a NaN peak: keep)
        "peak_joint_torque_joint": np.where(up, torques.argmax(0), state["peak_joint_torque_joint"]),
        "joint_peak_torques_nm": _fold(state["joint_peak_torques_nm"], torques),
        "interval_peak_torques_nm": _fold(state["interval_peak_torques_nm"], torques),
        "abs_torques": torques,
    }
