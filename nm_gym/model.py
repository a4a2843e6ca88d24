"""The PA-10 MuJoCo model: loading, joint names, limits, drives and the study's initial pose.

The MJCF lives in ``nm_gym/assets/pa10/`` (see the README there for every number's
source). The arm is the study's 6R: S3 is held at 0 by the equality ``S3_lock``. Each
joint has a torque drive (an actuator of the joint's name, saturated at the joint's
torque limit); :func:`set_velocity_servo` makes the drives velocity servos.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import NDArray

from nm_gym.errors import NmGymError

ASSETS_DIR = Path(__file__).resolve().parent / "assets" / "pa10"
MODEL_XML = ASSETS_DIR / "pa10.xml"
SCENE_XML = ASSETS_DIR / "scene.xml"

JOINT_NAMES: tuple[str, ...] = ("S1", "S2", "S3", "E1", "E2", "W1", "W2")
# One drive per joint, named as its joint (pa10.xml's <actuator>), in the same order.
ACTUATOR_NAMES: tuple[str, ...] = JOINT_NAMES
# The study locks S3; these six drive the tip (study Sec. 3).
ACTIVE_JOINT_NAMES: tuple[str, ...] = ("S1", "S2", "E1", "E2", "W1", "W2")

# Study's initial pose [S1 S2 S3 E1 E2 W1 W2] (Degrees).
HOME_QPOS_DEG: tuple[float, ...] = (15.0, -37.0, 0.0, 80.0, 15.0, -45.0, -15.0)

# Standard DH table, set B (manufacturer), all a_i = 0 (sources: docs/model.md).
DH_ALPHA_DEG: tuple[float, ...] = (-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, 0.0)
DH_D_M: tuple[float, ...] = (0.315, 0.0, 0.45, 0.0, 0.50, 0.0, 0.08)

# Saturation values, S1..W2 (siconos HuMAnS `modele.sci`: qdotmax, tormax).
JOINT_SPEED_LIMITS_RAD_S: NDArray[np.float64] = np.deg2rad([57.0, 57.0, 114.0, 114.0, 360.0, 360.0, 360.0])
JOINT_TORQUE_LIMITS_NM: NDArray[np.float64] = np.array([158.0, 158.0, 68.0, 68.0, 17.0, 17.0, 17.0])

# Link-referred motor inertia (rotor inertia x gear ratio 50 squared), S1..W2 (Kilogram metre^2);
# NUS PA-10 data set, quoted in MBDyn tests/invdyn/pa10 and siconos pa10-old/robotmodel.h.
MOTOR_ARMATURE_KG_M2: NDArray[np.float64] = np.array([0.75, 0.75, 0.2125, 0.2125, 0.00575, 0.00575, 0.00575])
# Viscous friction coefficient of the same data set, every joint (Newton metre second / radian).
VISCOUS_FRICTION_NM_S_RAD = 1.0
# Coulomb (dry) friction, every joint (Newton metres): no public values. van der Aalst's PA-10
# identification (TU/e report DCT 2008.050, with NUS and SIMTech) finds it significant but
# its numbers are not public to us; the model assumes none (MJCF frictionloss 0).
COULOMB_FRICTION_NM = 0.0


def active_index(names: tuple[str, ...] = ACTIVE_JOINT_NAMES) -> NDArray[np.int64]:
    """Indices of ``names`` in :data:`JOINT_NAMES` (qpos and dof order of the model)."""
    return np.array([JOINT_NAMES.index(n) for n in names], dtype=np.int64)


def with_locked_s3(active: Sequence[float]) -> tuple[float, ...]:
    """The 7 angles S1..W2 of the 6 active ones (S1 S2 E1 E2 W1 W2), S3 at its locked 0 (any unit)."""
    if len(active) != len(ACTIVE_JOINT_NAMES):
        raise NmGymError(f"expected {len(ACTIVE_JOINT_NAMES)} active joint angles ({', '.join(ACTIVE_JOINT_NAMES)}), got {len(active)}")
    by_name = dict(zip(ACTIVE_JOINT_NAMES, (float(a) for a in active)))
    return tuple(by_name.get(name, 0.0) for name in JOINT_NAMES)


def load_model(
    *,
    lock_s3: bool = True,
    armature: bool = False,
    viscous_friction: bool = False,
    gravity: bool = True,
    scene: bool = False,
) -> mujoco.MjModel:
    """Load the PA-10.

    Args:
        lock_s3: the study's 6R: S3 is fixed at 0 by removing its joint (the XML's
            ``S3_lock`` equality does the same, softly, for anyone loading the file
            directly). ``False`` gives the 7-DOF arm with S3 free.
        armature: add the link-referred motor inertias :data:`MOTOR_ARMATURE_KG_M2`
            as joint armature (off in the study's reproduction).
        viscous_friction: add :data:`VISCOUS_FRICTION_NM_S_RAD` as joint damping.
        gravity: keep gravity (-9.81 m/s^2 along base z); ``False`` disables it.
        scene: load ``scene.xml`` (floor, light, camera) instead of the bare arm.

    Returns:
        A fresh ``MjModel``; the ``home`` keyframe is the study's initial pose. Its
        actuators are the joints' torque drives (ctrl in N m, saturated at
        :data:`JOINT_TORQUE_LIMITS_NM`), one per joint in joint order.
    """
    spec = mujoco.MjSpec.from_file(str(SCENE_XML if scene else MODEL_XML))
    if lock_s3:
        # A rigid lock: S3 is removed, so the 6R has nq = nv = 6 in ACTIVE_JOINT_NAMES order.
        spec.delete(spec.equality("S3_lock"))
        for sensor in ("S3_vel", "S3_torque"):  # its drive and sensors go with the joint
            spec.delete(spec.sensor(sensor))
        spec.delete(spec.actuator("S3"))
        spec.delete(spec.joint("S3"))
        home = spec.key("home")
        home.qpos = [home.qpos[i] for i in active_index()]
    else:
        spec.equality("S3_lock").active = False
    model = spec.compile()
    names = model_joint_names(model)
    if armature:
        model.dof_armature[:] = MOTOR_ARMATURE_KG_M2[[JOINT_NAMES.index(n) for n in names]]
    if viscous_friction:
        model.dof_damping[:] = VISCOUS_FRICTION_NM_S_RAD
    if not gravity:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    return model


def model_joint_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """Names of the model's joints in qpos order (six or seven of :data:`JOINT_NAMES`)."""
    return tuple(model.joint(i).name for i in range(model.njnt))


def limits_of(values: NDArray[np.float64], names: tuple[str, ...] = ACTIVE_JOINT_NAMES) -> NDArray[np.float64]:
    """Pick per-joint values given in :data:`JOINT_NAMES` order for ``names``."""
    return np.asarray(values, dtype=np.float64)[[JOINT_NAMES.index(n) for n in names]]


def link_referred_inertia_kg_m2(model: mujoco.MjModel, qpos: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """The inertia each joint's drive moves (nv,) (kg m^2): the diagonal of the mass matrix at a pose.

    ``M_ii`` is the inertia of everything outboard of joint i about its axis, with the
    other joints held, plus the joint's armature (the link-referred motor inertia, when
    the model has it). That is the load of joint i's drive for small motions about the pose.

    Args:
        model: a PA-10 model (:func:`load_model`).
        qpos: the pose (nq,) (Radians); None: the ``home`` keyframe (the study's initial pose).
    """
    data = mujoco.MjData(model)
    if qpos is None:
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    else:
        data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    diagonal = np.zeros(model.nv)
    column = np.zeros(model.nv)
    for i, unit in enumerate(np.eye(model.nv)):
        mujoco.mj_mulM(model, data, column, unit)  # mj_mulM's signature is MuJoCo 3's and 4's (mj_fullM's differs)
        diagonal[i] = column[i]
    return diagonal


def velocity_servo_gains(model: mujoco.MjModel, bandwidth_hz: float) -> NDArray[np.float64]:
    """Velocity-loop gains ``kv = 2 pi f J_eff`` (nu,) (N m s/rad) of a first-order loop of bandwidth ``f``.

    Per joint, for small motions with the other joints held, the drive sees
    ``J_eff qddot = tau - b qdot + (gravity, coupling)``; the loop ``tau = kv (u - qdot)``
    then gives ``qdot / u = kv / (J_eff s + kv + b)``, a first-order lag of bandwidth
    ``(kv + b) / J_eff``. ``kv = 2 pi f J_eff`` sets it to ``f`` (plus ``b / (2 pi J_eff)``,
    which viscous friction adds). ``J_eff`` is :func:`link_referred_inertia_kg_m2` at the
    ``home`` pose (armature included when the model has it): fixed gains, as a drive has.

    Args:
        model: a PA-10 model whose actuators are its joints' drives, in joint order.
        bandwidth_hz: the loop's bandwidth ``f`` (> 0, Hertz).
    """
    dofs = model.jnt_dofadr[model.actuator_trnid[:, 0]]
    return 2.0 * np.pi * float(bandwidth_hz) * link_referred_inertia_kg_m2(model)[dofs]


def set_velocity_servo(model: mujoco.MjModel, kv_nm_s_rad: NDArray[np.float64], position_gain_1_s: float = 0.0) -> None:
    """Make the drives velocity servos: ``tau = sat(kv (ctrl - position_gain q - qdot))``, in place.

    With ``position_gain_1_s = 0`` this is MuJoCo's ``<velocity kv=...>`` actuator (ctrl a
    joint rate, rad/s). With a position gain ``kp`` the drive's velocity command
    ``u = qdot_ref + kp (q_ref - q)`` is split into the part known in advance,
    ``ctrl = qdot_ref + kp q_ref``, and ``-kp q``, which MuJoCo evaluates at every step
    from the simulated angle (the actuator's affine bias; ``implicitfast`` integrates its
    velocity term implicitly). The force stays saturated at the drive's ``forcerange``;
    ctrl is no longer limited (it is a rate, not a torque).

    Args:
        model: a PA-10 model (:func:`load_model`), its actuators the joints' drives.
        kv_nm_s_rad: velocity gains (nu,) (N m s/rad), e.g. :func:`velocity_servo_gains`.
        position_gain_1_s: ``kp`` (1/s) of the command's position correction.
    """
    kv = np.asarray(kv_nm_s_rad, dtype=np.float64)
    model.actuator_gaintype[:] = mujoco.mjtGain.mjGAIN_FIXED
    model.actuator_biastype[:] = mujoco.mjtBias.mjBIAS_AFFINE
    model.actuator_gainprm[:] = 0.0
    model.actuator_biasprm[:] = 0.0
    model.actuator_gainprm[:, 0] = kv
    model.actuator_biasprm[:, 1] = -kv * float(position_gain_1_s)
    model.actuator_biasprm[:, 2] = -kv
    model.actuator_ctrllimited[:] = 0
