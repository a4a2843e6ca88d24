"""Invariants of the PA-10 MJCF and :func:`nm_gym.model.load_model`.

The reference kinematics here is an independent numpy standard-DH chain (set B of
docs/model.md); the reference inertias are the solid cylinders documented in
``nm_gym/assets/pa10/README.md``.
"""

from __future__ import annotations

import itertools
import re

import mujoco
import numpy as np
import pytest

from nm_gym.model import (
    ACTIVE_JOINT_NAMES,
    ACTUATOR_NAMES,
    ASSETS_DIR,
    HOME_QPOS_DEG,
    JOINT_NAMES,
    JOINT_TORQUE_LIMITS_NM,
    MODEL_XML,
    MOTOR_ARMATURE_KG_M2,
    SCENE_XML,
    VISCOUS_FRICTION_NM_S_RAD,
    active_index,
    link_referred_inertia_kg_m2,
    load_model,
    model_joint_names,
    set_velocity_servo,
    velocity_servo_gains,
)

# Standard DH, set B (docs/model.md), written out again so the test does not
# share constants with the code under test.
_ALPHA_RAD = np.deg2rad([-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, 0.0])
_D_M = np.array([0.315, 0.0, 0.45, 0.0, 0.50, 0.0, 0.08])
_HOME_DEG = np.array([15.0, -37.0, 0.0, 80.0, 15.0, -45.0, -15.0])

# Manufacturer link masses (Kilograms), links 1..7 (Choreonoid PA10.body / NUS page).
_MASS_KG = np.array([9.78, 8.41, 3.51, 4.31, 3.45, 1.46, 0.24])
# NUS COM offsets in DH frame i (Metres); link 1 is our mid-height assumption, in body frame.
_COM_DH_M = {
    2: (0.0, 0.0, 0.06325),
    3: (0.0, 0.08944, 0.0),
    4: (0.0, 0.0, 0.04609),
    5: (0.0, 0.1647, 0.0),
    6: (0.0, 0.0, -0.03),
    7: (0.0, 0.0, -0.029),
}
# Outline cylinders (radius, length) (Metres) and their axis in the body frame (README table).
_CYLINDER_M = {
    1: (0.09, 0.315, 2),
    2: (0.08, 0.20, 1),
    3: (0.07, 0.25, 2),
    4: (0.07, 0.15, 1),
    5: (0.06, 0.30, 2),
    6: (0.05, 0.10, 1),
    7: (0.04, 0.04, 2),
}
# Every load_model option combination (lock_s3, armature, viscous_friction, gravity, scene).
_OPTION_NAMES = ("lock_s3", "armature", "viscous_friction", "gravity", "scene")
_ALL_OPTIONS = [dict(zip(_OPTION_NAMES, flags, strict=True)) for flags in itertools.product((False, True), repeat=5)]
_N_STEPS = 200


def _rot_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _homogeneous(rot: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = pos_m
    return t


def _dh_transform(q_rad: float, i: int) -> np.ndarray:
    """Standard-DH T_i (4, 4) of joint ``i`` (0-based): Rz(q_i) Tz(d_i) Rx(alpha_i)."""
    c, s = np.cos(q_rad), np.sin(q_rad)
    rz = _homogeneous(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3))
    return (
        rz @ _homogeneous(np.eye(3), np.array([0.0, 0.0, _D_M[i]])) @ _homogeneous(_rot_x(_ALPHA_RAD[i]), np.zeros(3))
    )


def _dh_chain(q_rad: np.ndarray) -> np.ndarray:
    """T_base_frame_k (4, 4) for k = len(q_rad): the product of the first k DH transforms."""
    t = np.eye(4)
    for i, q in enumerate(q_rad):
        t = t @ _dh_transform(q, i)
    return t


def _id(options: dict[str, bool]) -> str:
    return "-".join(name for name, on in options.items() if on) or "none"


def _warning_counts(data: mujoco.MjData) -> list[int]:
    return [int(w.number) for w in data.warning]


def _step_from_home(model: mujoco.MjModel) -> mujoco.MjData:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    for _ in range(_N_STEPS):
        mujoco.mj_step(model, data)
    return data


@pytest.mark.parametrize("options", _ALL_OPTIONS, ids=_id)
def test_every_option_combination_loads_and_steps_without_warnings(options: dict[str, bool]) -> None:
    model = load_model(**options)
    data = _step_from_home(model)
    assert _warning_counts(data) == [0] * len(data.warning)
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    assert model.nq == model.nv == (6 if options["lock_s3"] else 7)


@pytest.mark.parametrize("xml", [MODEL_XML, SCENE_XML], ids=lambda p: p.name)
def test_every_model_file_loads_and_steps_without_warnings(xml) -> None:
    model = mujoco.MjModel.from_xml_path(str(xml))
    data = _step_from_home(model)
    assert _warning_counts(data) == [0] * len(data.warning)
    assert model_joint_names(model) == JOINT_NAMES
    # The file's own soft S3_lock holds S3 near 0 even under gravity.
    assert abs(data.qpos[JOINT_NAMES.index("S3")]) < 1e-3


def test_joint_site_and_keyframe_names() -> None:
    assert model_joint_names(load_model(lock_s3=False)) == ("S1", "S2", "S3", "E1", "E2", "W1", "W2")
    assert model_joint_names(load_model(lock_s3=True)) == ("S1", "S2", "E1", "E2", "W1", "W2")
    assert ACTIVE_JOINT_NAMES == ("S1", "S2", "E1", "E2", "W1", "W2")
    for scene in (False, True):
        model = load_model(scene=scene)
        model.site("tip")
        model.key("home")
        model.body("link6")


@pytest.mark.parametrize("lock_s3", [False, True], ids=["7dof", "6R"])
def test_tip_site_matches_independent_dh(lock_s3: bool) -> None:
    model = load_model(lock_s3=lock_s3)
    data = mujoco.MjData(model)
    tip = model.site("tip").id
    rng = np.random.default_rng(20240601)
    for _ in range(50):
        q7 = rng.uniform(-np.pi, np.pi, 7)
        if lock_s3:
            q7[2] = 0.0
            data.qpos[:] = q7[active_index()]
        else:
            data.qpos[:] = q7
        mujoco.mj_kinematics(model, data)
        expected = _dh_chain(q7)
        np.testing.assert_allclose(data.site_xpos[tip], expected[:3, 3], rtol=0, atol=1e-9)
        np.testing.assert_allclose(data.site_xmat[tip].reshape(3, 3), expected[:3, :3], rtol=0, atol=1e-9)


def test_home_wrist_centre_is_0p0702_m_from_s1_axis() -> None:
    model = load_model()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_kinematics(model, data)
    wrist_m = data.xpos[model.body("link6").id]
    assert np.hypot(wrist_m[0], wrist_m[1]) == pytest.approx(0.0702, abs=5e-4)
    # It is the DH chain's frame 5 origin.
    np.testing.assert_allclose(wrist_m, _dh_chain(np.deg2rad(_HOME_DEG[:5]))[:3, 3], rtol=0, atol=1e-12)


@pytest.mark.parametrize("lock_s3", [False, True], ids=["7dof", "6R"])
def test_inertials_match_documented_sources_and_cylinders(lock_s3: bool) -> None:
    model = load_model(lock_s3=lock_s3)
    for link in range(1, 8):
        body = model.body(f"link{link}").id
        mass = _MASS_KG[link - 1]
        assert model.body_mass[body] == pytest.approx(mass, rel=1e-12)
        # Principal axes are the body axes, so body_inertia is the tensor in the body frame.
        np.testing.assert_allclose(model.body_iquat[body], [1.0, 0.0, 0.0, 0.0], atol=1e-12)
        radius, length, axis = _CYLINDER_M[link]
        expected = np.full(3, mass * (3.0 * radius**2 + length**2) / 12.0)
        expected[axis] = mass * radius**2 / 2.0
        # The XML carries 6 significant figures.
        np.testing.assert_allclose(model.body_inertia[body], expected, rtol=2e-6)
        if link == 1:
            com_body_m = np.array([0.0, 0.0, _D_M[0] / 2.0])
        else:
            # NUS offset r_i is in DH frame i = body frame * Tz(d_i) Rx(alpha_i).
            com_body_m = np.array([0.0, 0.0, _D_M[link - 1]]) + _rot_x(_ALPHA_RAD[link - 1]) @ _COM_DH_M[link]
        np.testing.assert_allclose(model.body_ipos[body], com_body_m, rtol=0, atol=1e-12)
    # The base and visual geoms carry no mass: the arm's mass is the seven links'.
    assert model.body_mass[model.body("base").id] == 0.0
    assert model.body_subtreemass[model.body("base").id] == pytest.approx(_MASS_KG.sum(), rel=1e-12)


def test_readme_inertia_table_is_the_one_tested() -> None:
    """The README's cylinder table (mass, r, L, axis, both moments) is the test's and the formulas'."""
    text = (ASSETS_DIR / "README.md").read_text()
    section = text.split("### Inertia tensors", 1)[1].split("###", 1)[0]
    rows = [line.strip("|").split("|") for line in section.splitlines() if re.match(r"\|\s*\d\s*\|", line)]
    assert len(rows) == 7
    for cells in rows:
        link, mass, radius, length, axis, axial, transverse = (c.strip() for c in cells)
        r_m, l_m, axis_index = _CYLINDER_M[int(link)]
        assert float(mass) == _MASS_KG[int(link) - 1]
        assert (float(radius), float(length), "xyz".index(axis)) == (r_m, l_m, axis_index)
        assert float(axial) == pytest.approx(float(mass) * r_m**2 / 2.0, rel=2e-6)
        assert float(transverse) == pytest.approx(float(mass) * (3.0 * r_m**2 + l_m**2) / 12.0, rel=2e-6)


@pytest.mark.parametrize("lock_s3", [False, True], ids=["7dof", "6R"])
def test_armature_option_sets_dof_armature_and_mass_matrix(lock_s3: bool) -> None:
    names = model_joint_names(load_model(lock_s3=lock_s3))
    expected = MOTOR_ARMATURE_KG_M2[[JOINT_NAMES.index(n) for n in names]]
    plain, with_armature = load_model(lock_s3=lock_s3), load_model(lock_s3=lock_s3, armature=True)
    np.testing.assert_array_equal(plain.dof_armature, 0.0)
    np.testing.assert_array_equal(with_armature.dof_armature, expected)
    if lock_s3:
        np.testing.assert_array_equal(expected, [0.75, 0.75, 0.2125, 0.00575, 0.00575, 0.00575])
    # Armature must reach the dynamics: M grows by exactly diag(armature).
    masses = []
    for model in (plain, with_armature):
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        mujoco.mj_forward(model, data)
        # Column by column with mj_mulM, whose signature MuJoCo 3 and 4 share (mj_fullM's differs).
        m_full = np.zeros((model.nv, model.nv))
        for k, unit in enumerate(np.eye(model.nv)):
            mujoco.mj_mulM(model, data, m_full[k], unit)  # row k = column k: M is symmetric
        masses.append(m_full)
    np.testing.assert_allclose(masses[1] - masses[0], np.diag(expected), rtol=0, atol=1e-12)


@pytest.mark.parametrize("lock_s3", [False, True], ids=["7dof", "6R"])
def test_viscous_friction_option_sets_dof_damping(lock_s3: bool) -> None:
    plain, damped = load_model(lock_s3=lock_s3), load_model(lock_s3=lock_s3, viscous_friction=True)
    np.testing.assert_array_equal(plain.dof_damping, 0.0)
    np.testing.assert_array_equal(damped.dof_damping, VISCOUS_FRICTION_NM_S_RAD)
    assert VISCOUS_FRICTION_NM_S_RAD == 1.0
    data = mujoco.MjData(damped)
    data.qvel[:] = np.linspace(-1.0, 1.0, damped.nv)
    mujoco.mj_forward(damped, data)
    np.testing.assert_allclose(data.qfrc_damper, -VISCOUS_FRICTION_NM_S_RAD * data.qvel, atol=1e-12)


def test_gravity_option() -> None:
    def gravity_torque(model: mujoco.MjModel) -> np.ndarray:
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        mujoco.mj_forward(model, data)  # qvel = 0, so qfrc_bias is the gravity torque alone
        return data.qfrc_bias.copy()

    np.testing.assert_allclose(load_model().opt.gravity, [0.0, 0.0, -9.81])
    # S2 carries the whole outstretched arm at the home pose.
    assert np.abs(gravity_torque(load_model())).max() > 1.0
    np.testing.assert_array_equal(gravity_torque(load_model(gravity=False)), 0.0)
    assert load_model(gravity=False).opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY


@pytest.mark.parametrize("scene", [False, True], ids=["arm", "scene"])
def test_home_keyframe_is_study_initial_pose(scene: bool) -> None:
    np.testing.assert_array_equal(HOME_QPOS_DEG, _HOME_DEG)
    seven = load_model(lock_s3=False, scene=scene)
    np.testing.assert_allclose(seven.key("home").qpos, np.deg2rad(HOME_QPOS_DEG), rtol=0, atol=1e-15)
    six = load_model(lock_s3=True, scene=scene)
    np.testing.assert_allclose(six.key("home").qpos, np.deg2rad(HOME_QPOS_DEG)[active_index()], rtol=0, atol=1e-15)
    raw = mujoco.MjModel.from_xml_path(str(SCENE_XML if scene else MODEL_XML))
    np.testing.assert_allclose(raw.key("home").qpos, np.deg2rad(HOME_QPOS_DEG), rtol=0, atol=1e-15)


def test_s3_lock_equality_in_file_and_removed_by_load_model() -> None:
    raw = mujoco.MjModel.from_xml_path(str(MODEL_XML))
    assert raw.neq == 1 and raw.eq_active0[0]
    assert raw.eq_obj1id[0] == raw.joint("S3").id and raw.eq_obj2id[0] == -1
    np.testing.assert_array_equal(raw.eq_data[0, :5], 0.0)
    assert load_model(lock_s3=True).neq == 0
    free = load_model(lock_s3=False)
    assert free.neq == 1 and not free.eq_active0[0]


# -- drives and sensors ----------------------------------------------------------------------------
# The PA-10's joint torque limits S1..W2 (N m; siconos HuMAnS modele.sci, tormax), written out again.
_TORQUE_LIMIT_NM = np.array([158.0, 158.0, 68.0, 68.0, 17.0, 17.0, 17.0])


@pytest.mark.parametrize("lock_s3", [False, True], ids=["7dof", "6R"])
def test_every_joint_has_a_torque_drive_at_its_limit_and_its_sensors(lock_s3: bool) -> None:
    model = load_model(lock_s3=lock_s3)
    names = model_joint_names(model)
    limits = _TORQUE_LIMIT_NM[[JOINT_NAMES.index(n) for n in names]]
    assert model.nu == len(names)
    assert tuple(model.actuator(i).name for i in range(model.nu)) == names
    assert set(names) <= set(ACTUATOR_NAMES)
    for i, name in enumerate(names):
        assert model.actuator(name).id == i and model.actuator_trnid[i, 0] == model.joint(name).id
    np.testing.assert_array_equal(model.actuator_forcerange, np.column_stack((-limits, limits)))
    np.testing.assert_array_equal(model.actuator_ctrlrange, np.column_stack((-limits, limits)))
    assert np.all(model.actuator_forcelimited) and np.all(model.actuator_ctrllimited)
    np.testing.assert_array_equal(limits, JOINT_TORQUE_LIMITS_NM[[JOINT_NAMES.index(n) for n in names]])
    expected_sensors = ("tip_pos", *(f"{n}_vel" for n in names), *(f"{n}_torque" for n in names))
    assert tuple(model.sensor(i).name for i in range(model.nsensor)) == expected_sensors
    # A torque command is the joint torque, saturated at the limit; the sensors read the state and the drives.
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.qvel[:] = np.linspace(-0.5, 0.5, model.nv)
    data.ctrl[:] = 2.0 * limits * np.linspace(-1.0, 1.0, model.nu)
    mujoco.mj_forward(model, data)
    np.testing.assert_array_equal(data.actuator_force, np.clip(data.ctrl, -limits, limits))
    np.testing.assert_array_equal(data.qfrc_actuator, data.actuator_force)
    np.testing.assert_allclose(data.sensordata[:3], data.site_xpos[model.site("tip").id], rtol=0, atol=0)
    np.testing.assert_array_equal(data.sensordata[3 : 3 + model.nv], data.qvel)
    np.testing.assert_array_equal(data.sensordata[3 + model.nv :], data.actuator_force)


def test_readme_drive_limits_are_the_model_s() -> None:
    text = (ASSETS_DIR / "README.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| drive `forcerange`"))
    values = [float(v) for v in re.findall(r"\+-(\d+)", row)]
    np.testing.assert_array_equal(values, _TORQUE_LIMIT_NM)
    raw = mujoco.MjModel.from_xml_path(str(MODEL_XML))
    np.testing.assert_array_equal(raw.actuator_forcerange[:, 1], _TORQUE_LIMIT_NM)


def test_link_referred_inertia_is_the_mass_matrix_diagonal_and_the_servo_gains_follow() -> None:
    model = load_model(armature=True, viscous_friction=True)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    mujoco.mj_forward(model, data)
    # M's diagonal by inverse dynamics at rest without gravity: M e_i = qfrc_inverse(qacc = e_i).
    flags = model.opt.disableflags
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    diagonal = []
    for i, unit in enumerate(np.eye(model.nv)):
        data.qacc[:] = unit
        mujoco.mj_inverse(model, data)
        diagonal.append(data.qfrc_inverse[i])
    model.opt.disableflags = flags
    np.testing.assert_allclose(link_referred_inertia_kg_m2(model), diagonal, rtol=1e-12)
    # The README's numbers (4 significant figures) and gains at 50 Hz.
    np.testing.assert_allclose(diagonal, [1.305, 4.388, 1.059, 0.01507, 0.00995, 0.00594], rtol=6e-4)
    np.testing.assert_allclose(velocity_servo_gains(model, 50.0), 2 * np.pi * 50.0 * np.array(diagonal), rtol=1e-12)
    np.testing.assert_allclose(velocity_servo_gains(model, 50.0), [410, 1379, 333, 4.73, 3.12, 1.87], rtol=2e-3)
    # Away from home the diagonal moves; the gains are the home pose's (fixed, as a drive's are).
    q = data.qpos + 0.3
    assert not np.allclose(link_referred_inertia_kg_m2(model, q), diagonal, rtol=1e-3)


def test_a_velocity_servo_is_mujocos_affine_actuator_saturated_at_the_drive_s_limit() -> None:
    model = load_model(armature=True, viscous_friction=True)
    kv = velocity_servo_gains(model, 30.0)
    set_velocity_servo(model, kv, 15.0)
    assert not np.any(model.actuator_ctrllimited) and np.all(model.actuator_forcelimited)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.qvel[:] = np.linspace(-0.4, 0.4, model.nv)
    data.ctrl[:] = 15.0 * data.qpos + np.linspace(0.2, -0.2, model.nv)
    mujoco.mj_forward(model, data)
    limits = model.actuator_forcerange[:, 1]
    expected = np.clip(kv * (data.ctrl - 15.0 * data.qpos - data.qvel), -limits, limits)
    np.testing.assert_allclose(data.actuator_force, expected, rtol=1e-12, atol=1e-12)
    # With no position gain it is MuJoCo's <velocity kv=...>.
    set_velocity_servo(model, kv)
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.actuator_force, np.clip(kv * (data.ctrl - data.qvel), -limits, limits), rtol=1e-12)
