"""Natural-motion kinematics of the PA-10: Jacobian, det J, adjugate, null space of Jbar.

Notation follows the study (Eq. 5-8; docs/study.md): ``J`` is the 6x6 geometric Jacobian of
the active joints at the tip, rows ``[linear (m/rad); angular (rad/rad)]``, in the base
(= world) frame; ``t_star`` is the path tangent; ``jbar = [J, -t_star]`` (6x7) is the
column-augmented Jacobian and ``n_bar = [adj(J) t_star; det J]`` spans its kernel.
"""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import NDArray

from nm_gym.errors import NmGymError, UnreachablePathError
from nm_gym.model import ACTIVE_JOINT_NAMES, model_joint_names


def det_and_adjugate(jac: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
    """Determinant and adjugate of a square matrix, exact at singular matrices.

    Uses the SVD ``A = U S V^T``: ``adj(A) = det(U) det(V) V adj(S) U^T`` with
    ``adj(S) = diag(prod_{j != i} s_j)``. Unlike ``det(A) * inv(A)`` this never divides
    by a small number, so it stays accurate where ``det A = 0`` (rank n-1 gives a
    rank-1 adjugate, rank <= n-2 a zero one).

    Args:
        jac: (n, n) matrix.

    Returns:
        ``(det A, adj A)`` with ``A adj(A) = det(A) I``.
    """
    a = np.asarray(jac, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise NmGymError(f"det_and_adjugate needs a square matrix, got shape {a.shape}")
    u, s, vt = np.linalg.svd(a)
    sign = np.linalg.det(u) * np.linalg.det(vt)  # each is +-1
    # prod_{j != i} s_j without dividing: prefix and suffix products.
    prefix = np.concatenate(([1.0], np.cumprod(s[:-1])))
    suffix = np.concatenate((np.cumprod(s[::-1][:-1])[::-1], [1.0]))
    adj_s = prefix * suffix
    det = float(sign * np.prod(s))
    adj = sign * (vt.T * adj_s) @ u.T
    return det, adj


def augmented_jacobian(jac: NDArray[np.float64], t_star: NDArray[np.float64]) -> NDArray[np.float64]:
    """Column-augmented Jacobian ``jbar = [J, -t_star]`` (study Eq. 5), shape (6, 7)."""
    return np.hstack((jac, -np.asarray(t_star, dtype=np.float64).reshape(-1, 1)))


def n_bar(jac: NDArray[np.float64], t_star: NDArray[np.float64]) -> NDArray[np.float64]:
    """Natural-motion direction ``n_bar = [adj(J) t_star; det J]`` (study Eq. 6-8).

    ``jbar @ n_bar = 0``; joint rates ``qdot = b adj(J) t_star`` and path rate
    ``qdot_star = b det J`` for a scalar ``b`` (Eq. 7, 8). Finite and, wherever J has
    rank >= 5 and t_star is not in a degenerate direction, non-zero at singular poses.

    Args:
        jac: (6, 6) Jacobian of the active joints.
        t_star: (6,) path tangent ``d x_d / d q_star``.

    Returns:
        (7,) vector: six joint components then the path component.
    """
    det, adj = det_and_adjugate(jac)
    return np.concatenate((adj @ np.asarray(t_star, dtype=np.float64), [det]))


class PA10Kinematics:
    """Tip pose and Jacobians of the active joints, computed by MuJoCo.

    Owns an ``MjData``; :meth:`set_qpos` writes the active joints (a free S3 of the
    7-DOF model stays at its ``qpos0`` value 0) and runs the position stages MuJoCo
    needs for Jacobians and inverse dynamics.

    Args:
        model: the PA-10 model (:func:`nm_gym.model.load_model`).
        active_joints: names of the joints that move, in Jacobian column order.
        site: name of the tip site.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        active_joints: tuple[str, ...] = ACTIVE_JOINT_NAMES,
        site: str = "tip",
    ) -> None:
        names = model_joint_names(model)
        unknown = [n for n in active_joints if n not in names]
        if unknown:
            raise NmGymError(f"joints {unknown} are not in the model, which has {names}")
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = model.site(site).id
        self.body_id = int(model.site_bodyid[self.site_id])
        self.wrist_body_id = model.body("link6").id  # DH frame 5 origin: the wrist centre
        self.n = len(active_joints)
        dofs = [int(model.joint(n).dofadr[0]) for n in active_joints]
        # A slice when the active joints are the whole model (the 6R): no gather/scatter.
        self.active: slice | NDArray[np.int64] = (
            slice(None) if dofs == list(range(model.nv)) else np.array(dofs, dtype=np.int64)
        )
        self._full = isinstance(self.active, slice)
        self._jac = np.zeros((6, self.n))
        self._jac_full = self._jac if self._full else np.zeros((6, model.nv))
        self._jdot_full = np.zeros((6, model.nv))
        self._rne = np.zeros(model.nv)
        armature = model.dof_armature[self.active]
        damping = model.dof_damping[self.active]
        # None when zero: the common model has neither, and skipping them is cheaper.
        self._armature = armature.copy() if np.any(armature) else None
        self._damping = damping.copy() if np.any(damping) else None
        self._bind_views()

    def _bind_views(self) -> None:
        # Views into MjData's buffers, bound once: each ``data.x`` access builds a new
        # array object, which costs more than the arithmetic on the step path.
        d = self.data
        self._qpos, self._qvel, self._qacc = d.qpos, d.qvel, d.qacc
        self._xpos = d.site_xpos[self.site_id]
        self._xmat = d.site_xmat[self.site_id].reshape(3, 3)
        self._wrist_xpos = d.xpos[self.wrist_body_id]
        self._jacp, self._jacr = self._jac_full[:3], self._jac_full[3:]
        self._jdotp, self._jdotr = self._jdot_full[:3], self._jdot_full[3:]

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in ("_qpos", "_qvel", "_qacc", "_xpos", "_xmat", "_wrist_xpos", "_jacp", "_jacr", "_jdotp", "_jdotr"):
            del state[key]  # views would unpickle as copies
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()

    def set_qpos(self, q_active_rad: NDArray[np.float64]) -> None:
        """Set the active joint angles (Radians) and update kinematics."""
        self._qpos[self.active] = q_active_rad
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)

    @property
    def tip_position(self) -> NDArray[np.float64]:
        """Tip (flange centre) position in the base frame (Metres); a view, copy to keep."""
        return self._xpos

    @property
    def tip_rotation(self) -> NDArray[np.float64]:
        """Tip frame orientation ``R_base_tip`` (3, 3); a view."""
        return self._xmat

    @property
    def wrist_centre(self) -> NDArray[np.float64]:
        """Wrist centre (intersection of the W1 and W2 axes) in the base frame (Metres)."""
        return self._wrist_xpos

    def jacobian(self) -> NDArray[np.float64]:
        """Geometric Jacobian (6, n) at the tip, base frame, rows [linear; angular].

        Returns an internal buffer, overwritten by the next call; copy it to keep it.
        """
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.site_id)
        if not self._full:
            self._jac[:] = self._jac_full[:, self.active]
        return self._jac

    def jacobian_dot_qdot(self, qdot_active_rad_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Tip acceleration bias ``Jdot qdot`` (6,), rows [linear; angular], base frame.

        Writes the rates into ``data.qvel`` and computes the velocity stages, so
        inverse dynamics can follow.
        """
        self._qvel[self.active] = qdot_active_rad_s
        mujoco.mj_comVel(self.model, self.data)
        mujoco.mj_jacDot(self.model, self.data, self._jdotp, self._jdotr, self._xpos, self.body_id)
        return self._jdot_full.dot(self._qvel)  # .dot: less call overhead than @ at this size

    def inverse_dynamics(
        self, q_rad: NDArray[np.float64], qdot_rad_s: NDArray[np.float64], qddot_rad_s2: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Joint torques (n,) (N m) that give ``qddot`` at ``(q, qdot)``, active joints.

        What ``mj_inverse`` returns for this unconstrained arm: ``M qddot + c`` (+ gravity
        unless the model disables it) from ``mj_rne``, plus armature ``qddot`` and
        viscous friction (damping) ``qdot``. Overwrites the kinematics in ``data``.
        """
        self.set_qpos(q_rad)
        self._qvel[self.active] = qdot_rad_s
        mujoco.mj_comVel(self.model, self.data)
        return self.inverse_dynamics_at_state(qdot_rad_s, qddot_rad_s2)

    def inverse_dynamics_at_state(
        self, qdot_rad_s: NDArray[np.float64], qddot_rad_s2: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """:meth:`inverse_dynamics` at the pose and rates already in ``data`` (N m).

        For callers that have just run :meth:`set_qpos` and :meth:`jacobian_dot_qdot`
        (which leaves ``qdot`` and the velocity stages there), as the tracker does.
        ``qdot_rad_s`` must be the rates in ``data``; it is used for the damping term.
        """
        self._qacc[self.active] = qddot_rad_s2
        mujoco.mj_rne(self.model, self.data, 1, self._rne)
        # A new array either way (the gather copies); .copy() is cheaper than np.array(view).
        tau = self._rne.copy() if self._full else self._rne[self.active]
        if self._armature is not None:
            tau += self._armature * qddot_rad_s2
        if self._damping is not None:
            tau += self._damping * qdot_rad_s
        return tau


def orientation_error(rot_base_tip: NDArray[np.float64], rot_desired: NDArray[np.float64]) -> NDArray[np.float64]:
    """``0.5 sum_i r_i x rd_i`` (3,), base frame: small-angle error from R to R_d (Radians).

    ``rot_base_tip`` may be a stack (B, 3, 3): the errors are then (3, B).
    """
    # sum_i r_i x rd_i = vee(X^T - X) with X = R Rd^T; cheaper than np.cross on the IK path.
    x = rot_base_tip @ rot_desired.T
    return 0.5 * np.array((x[..., 1, 2] - x[..., 2, 1], x[..., 2, 0] - x[..., 0, 2], x[..., 0, 1] - x[..., 1, 0]))


def solve_ik(
    kin: PA10Kinematics,
    position_m: NDArray[np.float64],
    rotation: NDArray[np.float64],
    q_init_rad: NDArray[np.float64],
    *,
    tol_m: float = 1e-12,
    max_iter: int = 100,
    max_step_rad: float = 0.2,
) -> NDArray[np.float64]:
    """Newton's method for the active joints that put the tip at a pose (base frame).

    Args:
        kin: kinematics (its data is overwritten).
        position_m: tip position (3,) (Metres).
        rotation: tip orientation (3, 3).
        q_init_rad: starting guess; Newton stays on its branch when it is close.
        tol_m: stop when the position and orientation errors are below this.
        max_iter: give up after this many iterations.
        max_step_rad: largest joint change per iteration (longer Newton steps are scaled
            down), which keeps Newton on its branch near singular poses.

    Raises:
        UnreachablePathError: no convergence, or a singular Jacobian on the way.
    """
    q = np.array(q_init_rad, dtype=np.float64)
    for _ in range(max_iter):
        kin.set_qpos(q)
        err = np.concatenate((position_m - kin.tip_position, orientation_error(kin.tip_rotation, rotation)))
        if np.max(np.abs(err)) < tol_m:
            return q
        try:
            dq = np.linalg.solve(kin.jacobian(), err)
        except np.linalg.LinAlgError as exc:
            raise UnreachablePathError(f"singular Jacobian while solving IK for {np.round(position_m, 6).tolist()} m") from exc
        longest = float(np.max(np.abs(dq)))
        q = q + (dq if longest <= max_step_rad else dq * (max_step_rad / longest))
    raise UnreachablePathError(
        f"IK did not converge for tip position {np.round(position_m, 6).tolist()} m "
        f"(error {np.max(np.abs(err)):.3e} after {max_iter} iterations)"
    )
