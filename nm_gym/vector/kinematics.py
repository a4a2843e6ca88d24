"""Batched kinematics and inverse dynamics of the env's MuJoCo model, in numpy array form.

:class:`BatchKinematics` reads the serial chain of hinge joints (geometry, joint axes,
inertias, armature, damping, gravity) from an ``mujoco.MjModel`` and evaluates, for a batch
of ``B`` poses at once, what :class:`nm_gym.kinematics.PA10Kinematics` gets from MuJoCo one
pose at a time: the tip site's pose, the wrist body's origin, the 6x6 tip Jacobian (as
``mj_jacSite``), ``Jdot`` and ``Jdot qdot`` (as ``mj_jacDot`` times ``qvel``) and the joint
torques of ``mj_rne`` plus armature and damping (``inverse_dynamics_at_state``).

Layout: the batch is the *last* axis of every array (structure of arrays), so each numpy
call works on all ``B`` sub-envs and all six joints together; per-call overhead, not
arithmetic, is what costs at these sizes. 3-vectors are stored *extended* as five rows
``[x, y, z, x, y]`` ("ext5"): then ``a x b = a[1:4] * b[2:5] - a[2:5] * b[1:4]`` is three
numpy calls on views instead of nine on components. Linear operations keep the extension;
only cross products need it rebuilt (:func:`ext5`). Frames: base (= world) frame throughout;
lengths in metres, angles in radians, torques in N m.

The joint frame ``k`` has its origin at joint ``k``'s anchor and its z axis along the joint
axis, so ``R_k = R_{k-1} P_k Rz(q_k)`` and ``o_k = o_{k-1} + R_{k-1} t_k`` with constants
``P_k``, ``t_k`` taken from MuJoCo's own forward kinematics at ``qpos0``.

Inverse dynamics is the recursive Newton-Euler algorithm in world-frame spatial vectors
about the base origin (Featherstone, *Rigid Body Dynamics Algorithms*, 2008, Ch. 2 and 5):
joint motion subspaces ``S_j = [a_j; r_j x a_j]``, body velocities and accelerations by
prefix sums over the chain, body forces ``F = m (a_O + alpha x c) + omega x p``,
``n_O = I_c alpha + omega x (I_c omega) + c x F`` (``p = m v_c``), joint torques
``tau_j = S_j . sum_{k >= j} [n_O; F]_k``; gravity enters as a base acceleration ``-g``.
Rigidly attached bodies (``link3`` on S2 when S3 is locked) are merged into one composite
body per joint frame.
"""

from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np
from numpy.typing import NDArray

from nm_gym.errors import NmGymError
from nm_gym.model import ACTIVE_JOINT_NAMES

FloatArray = NDArray[np.float64]

# Rows of a 3-vector extended to five ([x, y, z, x, y]) for the cross products.
_EXT5 = np.array([0, 1, 2, 0, 1])
# Within each 3x3 block of the decoupled solve: the next and the one-after-next column.
_NEXT_COL = np.array([1, 2, 0, 4, 5, 3])
_NEXT2_COL = np.array([2, 0, 1, 5, 3, 4])
# Orientation error 0.5 vee(M^T - M) of M = R Rd^T: the entries (1,2),(2,0),(0,1) minus their transposes.
_VEE_I, _VEE_J = np.array([1, 2, 0]), np.array([2, 0, 1])
# A point on all three wrist axes within this (Metres) at qpos0 makes the wrist spherical (decoupled solve).
SPHERICAL_WRIST_TOL_M = 1e-12


def ext5(v: FloatArray) -> FloatArray:
    """The extended form (5, ...) of 3-vectors stored along the first axis (3, ...)."""
    return np.concatenate((v, v[:2]))


def cross3(a5: FloatArray, b5: FloatArray) -> FloatArray:
    """``a x b`` along the first axis: (5, ...) ext5 inputs, a plain (3, ...) result."""
    return a5[1:4] * b5[2:5] - a5[2:5] * b5[1:4]


def cross5(a5: FloatArray, b5: FloatArray) -> FloatArray:
    """``a x b`` along the first axis, ext5 in and out."""
    return ext5(cross3(a5, b5))


class Frames(NamedTuple):
    """Forward kinematics of a batch (batch last; base frame, Metres).

    Attributes:
        rot5: (n, 5, 3, B) joint frame orientations ``R_k`` (rows ext5): column 2 is joint ``k``'s axis.
        axes5: (5, n, B) joint axes, ext5.
        anchors5: (5, n, B) joint anchors (the frames' origins), ext5.
        tip5: (5, B) tip site position, ext5.
        tip_rot: (3, 3, B) tip site orientation ``R_base_tip`` (rows, columns, batch).
        wrist5: (5, B) origin of the wrist body, ext5.
    """

    rot5: FloatArray
    axes5: FloatArray
    anchors5: FloatArray
    tip5: FloatArray
    tip_rot: FloatArray
    wrist5: FloatArray


class Motion(NamedTuple):
    """Velocity terms of a batch moving at ``qdot`` (batch last; rad/s, m/s, base frame).

    Attributes:
        qdot: (n, B) joint rates.
        u5: (5, n, B) ``qdot_j a_j``.
        omega5: (5, n, B) angular velocity of each joint frame's body.
        omega_excl5: (5, n, B) angular velocity of the body before joint ``j`` (``omega - u``).
        edot5: (5, n, B) ``qdot_j da_j/dt = omega_excl_j x u_j`` (rad/s^2).
        rho5: (5, n, B) tip minus anchor ``p - r_j`` (Metres).
        tip_sum5: (5, n, B) ``S_j = sum_{i >= j} u_i x rho_i``: the tip's velocity relative to anchor ``j``'s body point.
    """

    qdot: FloatArray
    u5: FloatArray
    omega5: FloatArray
    omega_excl5: FloatArray
    edot5: FloatArray
    rho5: FloatArray
    tip_sum5: FloatArray


class Dynamics(NamedTuple):
    """The configuration-dependent terms of inverse dynamics at a batch of poses.

    Attributes:
        axes5: (5, n, B) joint axes, ext5.
        com5: (5, n, B) centre of mass of each composite body, ext5 (Metres).
        inertia5: (5, 3, n, B) rotational inertia about the COM in the base frame, rows ext5 (kg m^2).
        subspace: (6, n, B) joint motion subspaces ``[a_j; r_j x a_j]`` about the base origin.
        sl5: (5, n, B) ``r_j x a_j``, ext5 (Metres).
    """

    axes5: FloatArray
    com5: FloatArray
    inertia5: FloatArray
    subspace: FloatArray
    sl5: FloatArray


def _quat_mat(quat: FloatArray) -> FloatArray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, dtype=np.float64))
    return out.reshape(3, 3)


def _z_to(axis: FloatArray) -> FloatArray:
    """A rotation whose third column is the unit vector ``axis`` (its z axis along it)."""
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack((x, np.cross(z, x), z))


class BatchKinematics:
    """Forward kinematics, Jacobians and inverse dynamics of a hinge chain, for a batch of poses.

    Reads everything from ``model`` (the env's own ``mujoco.MjModel``): body poses, joint
    axes, anchors and ``qpos0``, the site, masses and inertias, ``dof_armature``,
    ``dof_damping`` and gravity (off when the model disables it). Arrays carry the batch on
    their last axis (module docstring).

    Args:
        model: the model; its active joints must be hinges, one per body, forming one chain.
        active_joints: the joints in Jacobian column order (the model's qpos order).
        site: the tip site.
        wrist_body: the body whose origin is the wrist centre (DH frame 5 of the PA-10).

    Raises:
        NmGymError: the model is not such a chain.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        active_joints: tuple[str, ...] = ACTIVE_JOINT_NAMES,
        site: str = "tip",
        wrist_body: str = "link6",
    ) -> None:
        joint_ids = [model.joint(name).id for name in active_joints]
        n = len(joint_ids)
        if model.nq != n or model.nv != n:
            raise NmGymError(
                f"BatchKinematics needs the active joints to be the whole model, got nq={model.nq} for {n} joints"
            )
        if any(int(model.jnt_type[j]) != mujoco.mjtJoint.mjJNT_HINGE for j in joint_ids):
            raise NmGymError("BatchKinematics handles hinge joints only")
        if [int(model.jnt_qposadr[j]) for j in joint_ids] != list(range(n)):
            raise NmGymError(f"the joints {active_joints} must be in the model's qpos order")
        self.model = model
        self.n = n
        joint_body = [int(model.jnt_bodyid[j]) for j in joint_ids]
        if len(set(joint_body)) != n:
            raise NmGymError("BatchKinematics needs one joint per body")
        # The joint frame that moves each body: its nearest jointed ancestor (or itself); -1 for the world.
        driver = np.full(model.nbody, -1, dtype=np.int64)
        for b in range(1, model.nbody):
            parent = int(model.body_parentid[b])
            driver[b] = joint_body.index(b) if b in joint_body else driver[parent]
        for k, b in enumerate(joint_body):
            if driver[int(model.body_parentid[b])] != k - 1:
                raise NmGymError(f"joint {active_joints[k]} does not follow joint {k - 1} in one chain")

        data = mujoco.MjData(model)
        data.qpos[:] = model.qpos0
        mujoco.mj_kinematics(model, data)
        # Joint frames at qpos0 (where every joint rotation is the identity).
        rot0 = np.empty((n, 3, 3))
        org0 = np.empty((n, 3))
        for k, (j, b) in enumerate(zip(joint_ids, joint_body)):
            rot0[k] = data.xmat[b].reshape(3, 3) @ _z_to(model.jnt_axis[j])
            org0[k] = data.xanchor[j]
        self._qpos0 = model.qpos0.copy() if np.any(model.qpos0) else None
        # Constants of R_k = R_{k-1} P_k Rz(q_k), o_k = o_{k-1} + R_{k-1} t_k (R_{-1} = I, o_{-1} = 0).
        prev_rot, prev_org = np.eye(3), np.zeros(3)
        p_const, t_const = np.empty((n, 3, 3)), np.empty((n, 3))
        for k in range(n):
            p_const[k] = prev_rot.T @ rot0[k]
            t_const[k] = prev_rot.T @ (org0[k] - prev_org)
            prev_rot, prev_org = rot0[k], org0[k]
        # Per joint (n, 3, 1): columns 0 and 1 of P_k (turned by q_k); (n, 2, 3, 1): column 2 (the axis) and t_k.
        self._p0 = p_const[:, :, 0, None].copy()
        self._p1 = p_const[:, :, 1, None].copy()
        self._const_cols = np.stack((p_const[:, :, 2], t_const), axis=1)[..., None].copy()

        def local(b_or_k: int, rot: FloatArray, pos: FloatArray) -> tuple[FloatArray, FloatArray]:
            r0 = rot0[b_or_k]
            return r0.T @ rot, r0.T @ (pos - org0[b_or_k])

        site_id = model.site(site).id
        site_body = int(model.site_bodyid[site_id])
        self._site_joint = int(driver[site_body])
        if self._site_joint < 0:
            raise NmGymError(f"site {site!r} does not move with the joints")
        site_rot, site_pos = local(self._site_joint, data.site_xmat[site_id].reshape(3, 3), data.site_xpos[site_id])
        self._site_const = np.column_stack((site_rot, site_pos))  # (3, 4)
        wrist_id = model.body(wrist_body).id
        self._wrist_joint = int(driver[wrist_id])
        _, wrist_pos = local(self._wrist_joint, np.eye(3), data.xpos[wrist_id])
        self._wrist_offset = wrist_pos if np.any(np.abs(wrist_pos) > 0.0) else None

        # Composite rigid bodies, one per joint frame, in that frame (mass kg, COM m, inertia kg m^2).
        parts: list[list[tuple[float, FloatArray, FloatArray]]] = [[] for _ in range(n)]
        for b in range(1, model.nbody):
            k, m = int(driver[b]), float(model.body_mass[b])
            if k < 0 or m == 0.0:  # fixed to the world, or massless
                continue
            rot_i = data.ximat[b].reshape(3, 3)
            inertia_world = rot_i @ np.diag(model.body_inertia[b]) @ rot_i.T
            r0 = rot0[k]
            parts[k].append((m, r0.T @ (data.xipos[b] - org0[k]), r0.T @ inertia_world @ r0))
        mass = np.zeros(n)
        com_local = np.zeros((n, 3))
        inertia_local = np.zeros((n, 3, 3))
        for k in range(n):
            if not parts[k]:
                continue
            mass[k] = sum(m for m, _, _ in parts[k])
            com_local[k] = sum(m * c for m, c, _ in parts[k]) / mass[k]
            for m, c, inertia in parts[k]:  # the parallel-axis theorem, to the composite COM
                d = c - com_local[k]
                inertia_local[k] += inertia + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
        self.mass_kg = mass
        self._mass = mass[:, None]
        self._com_local = com_local.T.copy()  # (3, n)
        self._inertia_local = inertia_local.transpose(1, 2, 0).copy()  # (3, 3, n)

        gravity_on = not (int(model.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY))
        self.gravity_m_s2 = model.opt.gravity.copy() if gravity_on else np.zeros(3)
        # The base's spatial acceleration -g (the gravity trick), as a column for the linear rows.
        self._minus_g = (-self.gravity_m_s2)[:, None, None]
        dofs = [int(model.jnt_dofadr[j]) for j in joint_ids]
        armature, damping = model.dof_armature[dofs], model.dof_damping[dofs]
        self.armature = armature.copy()
        self.damping = damping.copy()
        self._armature = armature[:, None].copy() if np.any(armature) else None
        self._damping = damping[:, None].copy() if np.any(damping) else None
        # Prefix (lower) and suffix (upper) sums over the chain as matrix products.
        self._lower = np.tril(np.ones((n, n)))
        self._upper = np.triu(np.ones((n, n)))
        self.spherical_wrist = n == 6 and self._is_spherical_wrist(data, joint_ids, wrist_id)

    def constants(self) -> tuple:
        """The model's constants in plain per-joint arrays, for compiled kernels (``nm_gym.vector._numba_kernels``).

        Returns:
            ``(p0, p1, p2, t, site_rot, site_pos, site_joint, wrist_joint, wrist_offset, mass,
            com_local, inertia_local, minus_g, armature, damping)``: the columns of ``P_k`` and
            ``t_k`` (n, 3) each, the site's pose in its joint frame, the wrist body's joint and
            offset, and the composite bodies (n,), (n, 3), (n, 3, 3) in their joint frames;
            ``minus_g`` is the base acceleration ``-g`` (m/s^2).
        """
        c = np.ascontiguousarray
        return (
            c(self._p0[:, :, 0]),
            c(self._p1[:, :, 0]),
            c(self._const_cols[:, 0, :, 0]),
            c(self._const_cols[:, 1, :, 0]),
            c(self._site_const[:, :3]),
            c(self._site_const[:, 3]),
            self._site_joint,
            self._wrist_joint,
            np.zeros(3) if self._wrist_offset is None else c(self._wrist_offset),
            c(self.mass_kg),
            c(self._com_local.T),
            c(self._inertia_local.transpose(2, 0, 1)),
            c(-self.gravity_m_s2),
            c(self.armature),
            c(self.damping),
        )

    @property
    def has_joint_offsets(self) -> bool:
        """Whether a joint's zero angle is not ``qpos0 = 0`` (compiled kernels assume it is)."""
        return self._qpos0 is not None

    @staticmethod
    def _is_spherical_wrist(data: mujoco.MjData, joint_ids: list[int], wrist_id: int) -> bool:
        """Whether the wrist body's origin lies on the last three joint axes (at qpos0, so everywhere)."""
        point = data.xpos[wrist_id]
        for j in joint_ids[3:]:
            offset = point - data.xanchor[j]
            if np.linalg.norm(np.cross(data.xaxis[j], offset)) > SPHERICAL_WRIST_TOL_M:
                return False
        return True

    # -- forward kinematics ------------------------------------------------------------------
    def forward(self, q_rad: FloatArray) -> Frames:
        """Joint frames, tip pose and wrist centre at joint angles ``q_rad`` (n, B) (Radians)."""
        angle = q_rad if self._qpos0 is None else q_rad - self._qpos0[:, None]
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        n, batch = self.n, q_rad.shape[-1]
        # [P_k Rz(q_k) | t_k] per joint, stored (joint, column, row, batch).
        local = np.empty((n, 4, 3, batch))
        np.multiply(self._p0, c, out=local[:, 0])
        local[:, 0] += self._p1 * s
        np.multiply(self._p1, c, out=local[:, 1])
        local[:, 1] -= self._p0 * s
        local[:, 2:] = self._const_cols
        frames = np.empty((n, 5, 4, batch))  # [R_k | o_k], rows ext5
        frames[0] = local[0].transpose(1, 0, 2)[_EXT5]
        for k in range(1, n):
            np.einsum("ilb,jlb->ijb", frames[k - 1, :, :3], local[k], out=frames[k])
            frames[k, :, 3] += frames[k - 1, :, 3]
        ks = self._site_joint
        site = np.einsum("ilb,lj->ijb", frames[ks, :, :3], self._site_const)
        tip5 = site[:, 3] + frames[ks, :, 3]
        kw = self._wrist_joint
        wrist5 = frames[kw, :, 3].copy()
        if self._wrist_offset is not None:
            wrist5 += np.einsum("ilb,l->ib", frames[kw, :, :3], self._wrist_offset)
        by_joint = frames.transpose(1, 2, 0, 3)  # (5, 4, n, B)
        return Frames(
            frames[:, :, :3],
            np.ascontiguousarray(by_joint[:, 2]),
            np.ascontiguousarray(by_joint[:, 3]),
            tip5,
            site[:3, :3],
            wrist5,
        )

    def jacobian(self, fk: Frames) -> FloatArray:
        """The tip Jacobian (6, n, B), rows [linear (m/rad); angular (rad/rad)], base frame (``mj_jacSite``)."""
        rho5 = fk.tip5[:, None] - fk.anchors5
        return np.concatenate((cross3(fk.axes5, rho5), fk.axes5[:3]))

    def orientation_error(self, fk: Frames, rot_desired: FloatArray) -> FloatArray:
        """``0.5 vee(M^T - M)``, ``M = R Rd^T`` (3, B): the small-angle error from R to R_d (Radians).

        ``rot_desired`` is (3, 3, B) (or broadcastable), as :func:`nm_gym.kinematics.orientation_error`.
        """
        m = np.einsum("ikb,jkb->ijb", fk.tip_rot, rot_desired)
        return 0.5 * (m[_VEE_I, _VEE_J] - m[_VEE_J, _VEE_I])

    # -- the decoupled inverse of a spherical-wrist arm --------------------------------------
    def inverse_jacobian(self, fk: Frames) -> tuple[FloatArray, FloatArray]:
        """``(J^-1 (n, n, B), det J (B,))`` of the tip Jacobian.

        With a spherical wrist (the PA-10's; checked at construction), ``J = [[I, -[d]x], [0, I]]
        [[A, 0], [C, D]]`` with ``d`` the tip minus the wrist centre, ``A`` the wrist centre's
        linear Jacobian of the first three joints, ``C`` and ``D`` the angular rows: so
        ``det J = det A det D`` and the inverse is two 3x3 adjugates (cofactors by cross
        products), no pivoting. Otherwise a batched LU (``numpy.linalg``). Singular blocks give
        non-finite entries (the caller treats them as a singular step), never an exception.
        """
        if not self.spherical_wrist:
            return self._inverse_general(self.jacobian(fk))
        axes5, anchors5 = fk.axes5, fk.anchors5
        arm = cross3(axes5[:, :3], fk.wrist5[:, None] - anchors5[:, :3])  # (3, 3, B): A's columns
        blocks3 = np.concatenate((arm, axes5[:3, 3:]), axis=1)  # columns of A then D
        blocks5 = ext5(blocks3)
        cof = cross3(blocks5[:, _NEXT_COL], blocks5[:, _NEXT2_COL])  # (3, 6, B): rows of adj(A), adj(D)
        dets = (blocks3[:, ::3] * cof[:, ::3]).sum(0)  # (2, B): det A, det D
        with np.errstate(divide="ignore", invalid="ignore"):
            rows = cof / dets[[0, 0, 0, 1, 1, 1]]  # rows of A^-1 and D^-1, as vectors over the columns of J
        a_inv_rows5 = ext5(rows[:, :3])
        d5 = fk.tip5 - fk.wrist5
        # A^-1 [d]x has the rows (A^-1 row) x d.
        top = np.concatenate((rows[:, :3], cross3(a_inv_rows5, d5[:, None]))).transpose(1, 0, 2)  # (3, 6, B)
        dc = np.einsum("cjb,cmb->jmb", rows[:, 3:], axes5[:3, :3])  # D^-1 C
        bottom = -np.einsum("jmb,mkb->jkb", dc, top)
        bottom[:, 3:] += rows[:, 3:].transpose(1, 0, 2)
        return np.concatenate((top, bottom)), dets[0] * dets[1]

    @staticmethod
    def _inverse_general(jac: FloatArray) -> tuple[FloatArray, FloatArray]:
        stack = jac.transpose(2, 0, 1)
        det = np.linalg.det(stack)
        try:
            inv = np.linalg.inv(stack)
        except np.linalg.LinAlgError:  # one matrix exactly singular: the others still get their inverse
            inv = np.full_like(stack, np.nan)
            for i, mat in enumerate(stack):
                if det[i] != 0.0:
                    try:
                        inv[i] = np.linalg.inv(mat)
                    except np.linalg.LinAlgError:
                        pass
        return np.asarray(inv, dtype=np.float64).transpose(1, 2, 0), np.asarray(det, dtype=np.float64)

    # -- velocity terms and Jdot ------------------------------------------------------------
    def motion(self, fk: Frames, qdot_rad_s: FloatArray) -> Motion:
        """The velocity terms of the batch at ``fk`` moving at ``qdot_rad_s`` (n, B)."""
        u5 = fk.axes5 * qdot_rad_s
        omega5 = np.matmul(self._lower, u5)
        omega_excl5 = omega5 - u5
        edot5 = cross5(omega_excl5, u5)
        rho5 = fk.tip5[:, None] - fk.anchors5
        tip_sum5 = ext5(np.matmul(self._upper, cross3(u5, rho5)))
        return Motion(qdot_rad_s, u5, omega5, omega_excl5, edot5, rho5, tip_sum5)

    def jacobian_dot_qdot(self, mo: Motion) -> FloatArray:
        """``Jdot qdot`` (6, B) at the tip, rows [linear (m/s^2); angular (rad/s^2)], base frame.

        ``Jdot_j qdot_j = [u_j (omega_excl_j . rho_j) - rho_j (u_j . omega_excl_j) + u_j x S_j;
        omega_excl_j x u_j]`` (the axis turns with the body before it; ``rho_j`` changes at the
        tip's velocity relative to the anchor, :class:`Motion`).
        """
        u3, w3, rho3 = mo.u5[:3], mo.omega_excl5[:3], mo.rho5[:3]
        lin = u3 * (w3 * rho3).sum(0) - rho3 * (u3 * w3).sum(0) + cross3(mo.u5, mo.tip_sum5)
        return np.concatenate((lin.sum(1), mo.edot5[:3].sum(1)))

    def jacobian_dot(self, fk: Frames, mo: Motion) -> FloatArray:
        """``Jdot`` (6, n, B) of the tip Jacobian for the batch moving as ``mo`` (``mj_jacDot``), per second."""
        a5 = fk.axes5
        a3, w3, rho3 = a5[:3], mo.omega_excl5[:3], mo.rho5[:3]
        lin = a3 * (w3 * rho3).sum(0) - rho3 * (a3 * w3).sum(0) + cross3(a5, mo.tip_sum5)
        return np.concatenate((lin, cross3(mo.omega_excl5, a5)))

    # -- inverse dynamics -------------------------------------------------------------------
    def dynamics(self, fk: Frames) -> Dynamics:
        """The configuration-dependent terms of :meth:`inverse_dynamics` at ``fk``."""
        rot5 = fk.rot5
        com5 = fk.anchors5 + np.einsum("kilb,lk->ikb", rot5, self._com_local)
        inertia5 = np.einsum("kimb,kjmb->ijkb", np.einsum("kilb,lmk->kimb", rot5, self._inertia_local), rot5[:, :3])
        sl5 = cross5(fk.anchors5, fk.axes5)
        return Dynamics(fk.axes5, com5, inertia5, np.concatenate((fk.axes5[:3], sl5[:3])), sl5)

    def inverse_dynamics(self, dyn: Dynamics, mo: Motion, qddot_rad_s2: FloatArray) -> FloatArray:
        """Joint torques (n, B) (N m) for ``qddot_rad_s2`` at the poses of ``dyn`` and the rates of ``mo``.

        ``mj_rne``'s ``M qddot + c`` (with gravity unless the model disables it) plus
        ``armature qddot + damping qdot``, as
        :meth:`nm_gym.kinematics.PA10Kinematics.inverse_dynamics_at_state`.
        """
        qdot = mo.qdot
        w5 = dyn.sl5 * qdot  # linear part of S_j qdot_j about the origin
        v5 = np.matmul(self._lower, w5)  # body velocities at the origin (linear part)
        # Sdot_j qdot_j = V_excl_j xm S_j qdot_j: angular edot, linear omega_excl x w + v_excl x u.
        sdot_lin = cross3(mo.omega_excl5, w5) + cross3(v5 - w5, mo.u5)
        alpha5 = np.matmul(self._lower, dyn.axes5 * qddot_rad_s2 + mo.edot5)
        acc_o = np.matmul(self._lower, dyn.sl5[:3] * qddot_rad_s2 + sdot_lin) + self._minus_g
        com5, omega5 = dyn.com5, mo.omega5
        p5 = ext5(self._mass * (v5[:3] + cross3(omega5, com5)))  # linear momentum (kg m/s)
        force5 = ext5(self._mass * (acc_o + cross3(alpha5, com5)) + cross3(omega5, p5))
        spin5 = np.einsum("ijkb,jkb->ikb", dyn.inertia5, omega5[:3])
        moment = np.einsum("ijkb,jkb->ikb", dyn.inertia5[:3], alpha5[:3]) + cross3(omega5, spin5) + cross3(com5, force5)
        return self._joint_torques(dyn, moment, force5[:3], qddot_rad_s2, qdot)

    def inverse_dynamics_delta(self, dyn: Dynamics, dqddot_rad_s2: FloatArray) -> FloatArray:
        """The change of :meth:`inverse_dynamics` (n, B) (N m) when ``qddot`` changes by ``dqddot`` at fixed pose and rates.

        ``M dqddot`` plus armature: the acceleration terms alone (torques are affine in ``qddot``).
        """
        alpha5 = np.matmul(self._lower, dyn.axes5 * dqddot_rad_s2)
        acc_o = np.matmul(self._lower, dyn.sl5[:3] * dqddot_rad_s2)
        force5 = ext5(self._mass * (acc_o + cross3(alpha5, dyn.com5)))
        moment = np.einsum("ijkb,jkb->ikb", dyn.inertia5[:3], alpha5[:3]) + cross3(dyn.com5, force5)
        tau = (dyn.subspace * np.matmul(self._upper, np.concatenate((moment, force5[:3])))).sum(0)
        if self._armature is not None:
            tau += self._armature * dqddot_rad_s2
        return tau

    def _joint_torques(
        self, dyn: Dynamics, moment: FloatArray, force: FloatArray, qddot: FloatArray, qdot: FloatArray
    ) -> FloatArray:
        tau = (dyn.subspace * np.matmul(self._upper, np.concatenate((moment, force)))).sum(0)
        if self._armature is not None:
            tau += self._armature * qddot
        if self._damping is not None:
            tau += self._damping * qdot
        return tau
