"""Batched kinematics and inverse dynamics (nm_gym.vector.kinematics) against MuJoCo, pose by pose."""

from __future__ import annotations

import numpy as np
import pytest

from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.ik import adjugate_derivative_times as single_adjugate_derivative_times
from nm_gym.ik import adjugates
from nm_gym.kinematics import PA10Kinematics
from nm_gym.model import load_model
from nm_gym.vector.kinematics import BatchKinematics, cross3, cross5, ext5
from nm_gym.vector.tracker import adjugate_derivative_times

# Agreement with MuJoCo, relative to the largest entry of each compared quantity: both evaluate
# the same kinematics in double precision with a different order of operations (MuJoCo composes
# quaternions and com-based frames), so they differ by a few ulp of the largest term (~1e-15).
RTOL = 1e-12
BATCH = 40

MODELS = {
    "default": {},
    "gravity, armature, damping": {"gravity": True, "armature": True, "viscous_friction": True},
}


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference over the largest magnitude of ``b``."""
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / np.max(np.abs(b)))


@pytest.fixture(scope="module", params=list(MODELS))
def kinematics(request) -> tuple[BatchKinematics, PA10Kinematics]:
    env = PA10CircleTrackingEnv(**MODELS[request.param])
    return BatchKinematics(env.model), PA10Kinematics(env.model)


def _states(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random poses (rad), rates (rad/s) and accelerations (rad/s^2), (6, BATCH) each (batch last)."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-2.5, 2.5, (6, BATCH)), rng.uniform(-3.0, 3.0, (6, BATCH)), rng.uniform(-5.0, 5.0, (6, BATCH))


def test_ext5_cross_products_are_numpy_cross() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3, 4, 7)), rng.normal(size=(3, 4, 7))
    expected = np.cross(a, b, axis=0)
    np.testing.assert_allclose(cross3(ext5(a), ext5(b)), expected, rtol=0, atol=1e-15)
    np.testing.assert_allclose(cross5(ext5(a), ext5(b)), ext5(expected), rtol=0, atol=1e-15)


def test_the_model_is_read_from_mujoco(kinematics) -> None:
    batch, single = kinematics
    model = single.model
    assert batch.spherical_wrist  # the PA-10: W1, W2 and E2 meet at the wrist centre
    np.testing.assert_array_equal(batch.armature, model.dof_armature)
    np.testing.assert_array_equal(batch.damping, model.dof_damping)
    gravity_on = single.model.opt.disableflags & 128 == 0  # mjDSBL_GRAVITY
    np.testing.assert_array_equal(batch.gravity_m_s2, model.opt.gravity if gravity_on else np.zeros(3))
    # S3 is gone: link3 rides on S2, so its mass is in S2's composite body.
    np.testing.assert_allclose(batch.mass_kg.sum(), model.body_mass.sum(), rtol=1e-15)


def test_forward_kinematics_and_jacobians_match_mujoco(kinematics) -> None:
    batch, single = kinematics
    q, qdot, _ = _states()
    fk = batch.forward(q)
    jac = batch.jacobian(fk)
    mo = batch.motion(fk, qdot)
    jdq, jdot = batch.jacobian_dot_qdot(mo), batch.jacobian_dot(fk, mo)
    worst = dict.fromkeys(("tip", "rotation", "wrist", "jacobian", "jdot_qdot", "jdot", "jdot_contracted"), 0.0)
    for i in range(BATCH):
        single.set_qpos(q[:, i])
        worst["tip"] = max(worst["tip"], _rel(fk.tip5[:3, i], single.tip_position))
        worst["rotation"] = max(worst["rotation"], _rel(fk.tip_rot[:, :, i], single.tip_rotation))
        worst["wrist"] = max(worst["wrist"], _rel(fk.wrist5[:3, i], single.wrist_centre))
        worst["jacobian"] = max(worst["jacobian"], _rel(jac[:, :, i], single.jacobian()))
        expected_jdq = single.jacobian_dot_qdot(qdot[:, i])  # mj_jacDot times qvel
        worst["jdot_qdot"] = max(worst["jdot_qdot"], _rel(jdq[:, i], expected_jdq))
        worst["jdot"] = max(worst["jdot"], _rel(jdot[:, :, i], single._jdot_full))
        worst["jdot_contracted"] = max(worst["jdot_contracted"], _rel(jdot[:, :, i] @ qdot[:, i], expected_jdq))
    assert max(worst.values()) < RTOL, worst


def test_inverse_dynamics_matches_mujoco_rne_with_armature_and_damping(kinematics) -> None:
    batch, single = kinematics
    q, qdot, qddot = _states(2)
    fk = batch.forward(q)
    dyn, mo = batch.dynamics(fk), batch.motion(fk, qdot)
    tau = batch.inverse_dynamics(dyn, mo, qddot)
    expected = np.empty_like(tau)
    for i in range(BATCH):
        single.set_qpos(q[:, i])
        single.jacobian_dot_qdot(qdot[:, i])  # leaves the velocity stages, as the tracker does
        expected[:, i] = single.inverse_dynamics_at_state(qdot[:, i], qddot[:, i])
    for i in range(BATCH):
        assert _rel(tau[:, i], expected[:, i]) < RTOL
    # Torques are affine in qddot: the acceleration part alone is the difference.
    delta = batch.inverse_dynamics_delta(dyn, qddot)
    np.testing.assert_allclose(
        delta, tau - batch.inverse_dynamics(dyn, mo, np.zeros_like(qddot)), rtol=0, atol=1e-12 * np.abs(tau).max()
    )


def test_a_torque_without_the_armature_term_would_be_caught() -> None:
    """The comparison above can fail: the armature qddot term (0.75 kg m^2 on S1) is far above its tolerance."""
    env = PA10CircleTrackingEnv(armature=True)
    batch, single = BatchKinematics(env.model), PA10Kinematics(env.model)
    q, qdot, qddot = _states(3)
    fk = batch.forward(q)
    batch._armature = None  # the deliberate bug
    tau = batch.inverse_dynamics(batch.dynamics(fk), batch.motion(fk, qdot), qddot)
    single.set_qpos(q[:, 0])
    single.jacobian_dot_qdot(qdot[:, 0])
    assert _rel(tau[:, 0], single.inverse_dynamics_at_state(qdot[:, 0], qddot[:, 0])) > 1e3 * RTOL


@pytest.mark.parametrize("solver", ["decoupled", "general"])
def test_inverse_jacobian_and_det_match_lapack(kinematics, solver: str) -> None:
    batch, _ = kinematics
    q, _, _ = _states(4)
    fk = batch.forward(q)
    jac = batch.jacobian(fk)
    inv, det = batch.inverse_jacobian(fk) if solver == "decoupled" else batch._inverse_general(jac)
    stack = jac.transpose(2, 0, 1)
    cond = np.linalg.cond(stack)
    # Both sides are exact to rounding times the conditioning of J.
    np.testing.assert_array_less(np.abs(det - np.linalg.det(stack)) / np.abs(det), RTOL * cond)
    residual = np.abs(np.einsum("ijb,jkb->bik", jac, inv) - np.eye(6)).max(axis=(1, 2))
    np.testing.assert_array_less(residual, RTOL * cond)


def test_a_model_without_a_spherical_wrist_uses_the_general_solver() -> None:
    model = load_model(scene=True)
    model.body_pos[model.body("link7").id] += (0.02, 0.0, 0.0)  # W2's axis no longer through the wrist centre
    batch, single = BatchKinematics(model), PA10Kinematics(model)
    assert not batch.spherical_wrist
    q, _, _ = _states(5)
    fk = batch.forward(q)
    _, det = batch.inverse_jacobian(fk)
    for i in range(5):
        single.set_qpos(q[:, i])
        jac = single.jacobian()
        assert abs(det[i] - np.linalg.det(jac)) <= 1e-12 * abs(det[i]) * np.linalg.cond(jac)
        np.testing.assert_allclose(batch.jacobian(fk)[:, :, i], jac, rtol=0, atol=RTOL * np.abs(jac).max())


def test_chains_it_cannot_represent_are_refused() -> None:
    with pytest.raises(NmGymError, match="whole model"):
        BatchKinematics(load_model(lock_s3=False))  # 7 joints, 6 active


def test_batched_adjugate_derivative_is_the_single_one() -> None:
    rng = np.random.default_rng(6)
    jac, jac_dot, w = rng.normal(size=(6, 6, 5)), rng.normal(size=(6, 6, 5)), rng.normal(size=(6, 5))
    jac[:, 0, 1] = jac[:, 1, 1]  # a singular matrix too
    jac_dot[:, :, 2] = 0.0  # and one that does not move
    out = adjugate_derivative_times(jac, jac_dot, w)
    for i in range(5):
        expected = single_adjugate_derivative_times(jac[:, :, i], jac_dot[:, :, i], w[:, i])
        np.testing.assert_allclose(out[:, i], expected, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(expected).max()))
    det, adj = adjugates(jac.transpose(2, 0, 1))
    np.testing.assert_allclose(
        np.einsum("bij,bjk->bik", jac.transpose(2, 0, 1), adj), det[:, None, None] * np.eye(6), atol=1e-10
    )
