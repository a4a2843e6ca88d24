"""The physics modes (nm_gym.physics): the kinematic mode unchanged, the simulated arm against independent sources, bad input."""

from __future__ import annotations

import inspect
import json
import math
import pickle
import re
import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import nm_gym
from nm_gym.envs.circle_tracking import OBS_INDEX, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.kinematics import PA10Kinematics
from nm_gym.model import JOINT_TORQUE_LIMITS_NM, limits_of, load_model, set_velocity_servo, velocity_servo_gains
from nm_gym.params import (
    SERVO_POSITION_STABILITY_LIMIT,
    TORQUE_PD_STABILITY_LIMIT,
    EnvParams,
)
from nm_gym.physics import PHYSICS_INFO_KEYS, PhysicsTracker, perturbed_model, plant_model
from nm_gym.physics_study import (
    CS1_RATE_RAD_S,
    calibrate_nm_gain,
    case_report,
    main,
    run_case,
    study_env_kwargs,
)
from nm_gym.policies import ConstantSpeed, NaturalMotion

REPO_ROOT = Path(__file__).resolve().parent.parent
# The last commit before the physics modes: the kinematic mode must move exactly as its code did.
KINEMATIC_BASELINE_COMMIT = "23f3abf5b8c419b22660e523cf000384fa374e91"
SERVO = {"dynamics": "velocity_servo"}
TORQUE = {"dynamics": "computed_torque"}
# A short episode of the study's task (5 s, ramps of 1 s): most tests need only a few seconds of motion.
SHORT = {"duration": 5.0, "ramp_time": 1.0}
# Faster than CS-1 the PA-10's speed limits end the episode near P; these tests measure, they do not stop.
NO_CAPS = {"joint_speed_limits": None, "joint_torque_limits": None, "max_tracking_error_m": None}

# CS-1 and NM-3 of the study, episode by episode: every observation, reward and end, and the final figures.
_EPISODES_SCRIPT = textwrap.dedent(
    """
    import hashlib, json, sys
    import numpy as np
    from nm_gym import references
    from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
    from nm_gym.policies import ConstantSpeed, NaturalMotion

    def episode(policy):
        env = PA10CircleTrackingEnv()
        obs, info = env.reset(seed=0)
        digest = hashlib.sha256(obs.tobytes())
        rewards, steps = [], 0
        while True:
            action, _ = policy.predict(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            digest.update(obs.tobytes())
            rewards.append(float(reward).hex())
            steps += 1
            if terminated or truncated:
                break
        keys = ("distance_m", "peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j", "max_tracking_error_m", "min_abs_det_j")
        return {"obs_sha256": digest.hexdigest(), "rewards": rewards, "steps": steps,
                "figures": {k: float(info[k]).hex() for k in keys}, "torque": [float(x).hex() for x in info["joint_torque_nm"]]}

    b = references.entries("matched_torque")[0]["nm3"]["b"]
    print(json.dumps({"cs1": episode(ConstantSpeed(0.279)), "nm3": episode(NaturalMotion(b))}))
    """
)


@pytest.fixture(autouse=True)
def _in_a_scratch_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """MuJoCo logs an unstable step's warning to MUJOCO_LOG.TXT in the working directory: not the checkout's."""
    monkeypatch.chdir(tmp_path)


def _run_episodes(pythonpath: Path | None) -> dict:
    env = None
    if pythonpath is not None:
        env = {"PYTHONPATH": str(pythonpath), "PATH": "/usr/bin:/bin"}
    out = subprocess.run(
        [sys.executable, "-c", _EPISODES_SCRIPT],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
        cwd=pythonpath or REPO_ROOT,
        check=True,
    )
    return json.loads(out.stdout)


def test_the_kinematic_mode_moves_bit_for_bit_as_before_the_physics_modes(tmp_path: Path) -> None:
    """CS-1 and NM-3 in the default (kinematic) mode: the code before the physics modes, exported from git, gives the same bits."""
    git = shutil.which("git")
    if git is None or not (REPO_ROOT / ".git").exists():
        pytest.skip("needs git and the repository's history")
    archive = subprocess.run([git, "archive", KINEMATIC_BASELINE_COMMIT, "nm_gym"], cwd=REPO_ROOT, capture_output=True)
    if archive.returncode != 0:
        pytest.skip(f"commit {KINEMATIC_BASELINE_COMMIT[:10]} is not in this clone")
    subprocess.run(["tar", "-x", "-C", str(tmp_path)], input=archive.stdout, check=True)
    # The baseline reads the same gain b (the references are data, regenerated independently of the motion).
    shutil.copy(
        REPO_ROOT / "nm_gym" / "references" / "matched_torque.json",
        tmp_path / "nm_gym" / "references" / "matched_torque.json",
    )
    before = _run_episodes(tmp_path)
    now = _run_episodes(REPO_ROOT)
    for case in ("cs1", "nm3"):
        assert now[case]["steps"] == before[case]["steps"] == 1200, case
        assert now[case]["figures"] == before[case]["figures"], case
        assert now[case]["torque"] == before[case]["torque"], case
        assert now[case]["rewards"] == before[case]["rewards"], case
        assert now[case]["obs_sha256"] == before[case]["obs_sha256"], case


@pytest.mark.parametrize("ik", ["exact", "dls"])
def test_the_physics_modes_reference_is_the_kinematic_mode_s_motion_to_the_bit(ik: str) -> None:
    """The servo's reference (its lean tracker for the exact loop) moves as the kinematic env under the same actions."""
    settings = {"inverse_kinematics": ik, **NO_CAPS}
    kinematic, servo = PA10CircleTrackingEnv(**settings), PA10CircleTrackingEnv(**SERVO, **settings)
    kinematic.reset(seed=0)
    _, info = servo.reset(seed=0)
    np.testing.assert_array_equal(info["reference_q_rad"], kinematic.tracker.q_rad)
    actions = np.clip(np.cumsum(np.random.default_rng(5).normal(0.0, 0.1, size=300)) - 0.5, -1.0, 1.0)
    for a in actions:
        action = np.array([a], dtype=np.float32)
        _, _, done_k, _, info_k = kinematic.step(action)
        _, _, done_s, _, info_s = servo.step(action)
        np.testing.assert_array_equal(info_s["reference_q_rad"], kinematic.tracker.q_rad)
        assert info_s["q_star_rad"] == info_k["q_star_rad"] and info_s["path_rate_rad_s"] == info_k["path_rate_rad_s"]
        assert done_k == done_s
        if done_k:
            break


# -- the plant --------------------------------------------------------------------------------------
def _mass_matrix_by_rne(model: mujoco.MjModel, q: np.ndarray) -> np.ndarray:
    """M(q) column by column from inverse dynamics (gravity off, at rest): an independent route to M."""
    data = mujoco.MjData(model)
    data.qpos[:] = q
    gravity_off = model.opt.disableflags
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    try:
        columns = []
        for unit in np.eye(model.nv):
            data.qacc[:] = unit
            mujoco.mj_inverse(model, data)  # at rest: M qacc alone (no damping, no bias)
            columns.append(data.qfrc_inverse.copy())
    finally:
        model.opt.disableflags = gravity_off
    return np.column_stack(columns)


def test_plant_is_the_arm_with_its_drives_gravity_armature_and_friction() -> None:
    p = EnvParams(**SERVO)
    plant = plant_model(p)
    assert plant.opt.timestep == p.physics_step_s == 0.01
    assert not plant.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    np.testing.assert_array_equal(plant.dof_armature, [0.75, 0.75, 0.2125, 0.00575, 0.00575, 0.00575])
    np.testing.assert_array_equal(plant.dof_damping, 1.0)
    np.testing.assert_array_equal(plant.actuator_forcerange[:, 1], limits_of(JOINT_TORQUE_LIMITS_NM))
    # The servo's gains: kv = 2 pi f J_eff, J_eff the diagonal of M at home (armature in), by another route.
    home = plant.key("home").qpos
    j_eff = np.diag(_mass_matrix_by_rne(plant, home))
    np.testing.assert_allclose(plant.actuator_gainprm[:, 0], 2 * np.pi * p.servo_bandwidth_hz * j_eff, rtol=1e-12)
    np.testing.assert_allclose(plant.actuator_biasprm[:, 1], -plant.actuator_gainprm[:, 0] * p.kp, rtol=1e-15)
    np.testing.assert_allclose(plant.actuator_biasprm[:, 2], -plant.actuator_gainprm[:, 0], rtol=1e-15)
    torque = plant_model(EnvParams(**TORQUE))
    assert np.all(torque.actuator_gaintype == mujoco.mjtGain.mjGAIN_FIXED) and np.all(
        torque.actuator_gainprm[:, 0] == 1.0
    )
    assert np.all(torque.actuator_biastype == mujoco.mjtBias.mjBIAS_NONE)
    with pytest.raises(NmGymError, match="no plant"):
        plant_model(EnvParams())


def test_the_velocity_loop_has_the_stated_bandwidth() -> None:
    """A velocity step on W2 (the lightest, nearly decoupled joint), gravity and position correction off:
    the rate rises as 1 - exp(-t / tau) with 1 / tau = (kv + b) / J_eff (kv = 2 pi f J_eff)."""
    f_hz = 20.0
    model = load_model(armature=True, viscous_friction=True, gravity=False)
    model.opt.timestep = 1e-5
    kv = velocity_servo_gains(model, f_hz)
    set_velocity_servo(model, kv, 0.0)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.ctrl[:] = data.qvel  # hold the others at rest
    data.ctrl[5] = 0.1  # rad/s on W2
    j_eff = _mass_matrix_by_rne(model, data.qpos)[5, 5]
    tau_s = j_eff / (kv[5] + model.dof_damping[5])
    steps = round(tau_s / model.opt.timestep)
    mujoco.mj_step(model, data, nstep=steps)
    # After one time constant the rate is 1 - 1/e of its final kv / (kv + b) share of the command.
    final = 0.1 * kv[5] / (kv[5] + model.dof_damping[5])
    assert data.qvel[5] == pytest.approx(final * (1.0 - math.exp(-1.0)), rel=0.02)


def test_a_perturbed_controller_model_is_seeded_bounded_and_exact_at_zero() -> None:
    plant = plant_model(EnvParams(**TORQUE))
    exact = perturbed_model(plant, 0.0, 7)
    np.testing.assert_array_equal(exact.body_mass, plant.body_mass)
    a, b, c = perturbed_model(plant, 0.1, 3), perturbed_model(plant, 0.1, 3), perturbed_model(plant, 0.1, 4)
    np.testing.assert_array_equal(a.body_mass, b.body_mass)
    np.testing.assert_array_equal(a.body_inertia, b.body_inertia)
    assert not np.array_equal(a.body_mass, c.body_mass)
    moving = plant.body_mass > 0
    ratio = a.body_mass[moving] / plant.body_mass[moving]
    assert np.all(np.abs(ratio - 1.0) <= 0.1) and np.any(np.abs(ratio - 1.0) > 0.01)
    inertia_ratio = a.body_inertia[moving] / plant.body_inertia[moving]
    np.testing.assert_allclose(inertia_ratio, inertia_ratio[:, :1] * np.ones(3), rtol=1e-12)  # one factor per body
    np.testing.assert_array_equal(a.body_ipos, plant.body_ipos)
    np.testing.assert_array_equal(a.dof_armature, plant.dof_armature)


# -- the env in the physics modes ---------------------------------------------------------------------
def _episode(
    kwargs: dict, rate_rad_s: float = CS1_RATE_RAD_S, seed: int = 0
) -> tuple[PA10CircleTrackingEnv, list, list]:
    env = PA10CircleTrackingEnv(**kwargs)
    obs, info = env.reset(seed=seed)
    action = env.rate_to_action(rate_rad_s)
    observations, infos = [obs], [info]
    while True:
        obs, _, terminated, truncated, info = env.step(action)
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            return env, observations, infos


@pytest.fixture(scope="module")
def servo_cs1() -> tuple[PA10CircleTrackingEnv, list, list]:
    return _episode({**SERVO, "joint_speed_limits": None, "joint_torque_limits": None, "max_tracking_error_m": None})


def test_check_env_is_clean_in_both_physics_modes() -> None:
    for kwargs in (SERVO, TORQUE):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(PA10CircleTrackingEnv(**kwargs, **SHORT), skip_render_check=True)


def test_documented_physics_info_keys_match_the_code() -> None:
    doc = inspect.getdoc(PA10CircleTrackingEnv) or ""
    section = doc.split("## Physics modes", 1)[1].split("\n## ", 1)[0]
    documented = {row for row in re.findall(r"^\| (\w+) \|", section, flags=re.MULTILINE)} - {"key"}
    assert documented == set(PHYSICS_INFO_KEYS)
    kinematic = PA10CircleTrackingEnv(**SHORT)
    _, kinematic_info = kinematic.reset(seed=0)
    for kwargs in (SERVO, TORQUE):
        env = PA10CircleTrackingEnv(**kwargs, **SHORT)
        _, info = env.reset(seed=0)
        assert set(info) == set(kinematic_info) | documented
        _, _, _, _, step_info = env.step(env.rate_to_action(0.1))
        assert set(step_info) == set(kinematic.step(kinematic.rate_to_action(0.1))[4]) | documented
    assert not set(PHYSICS_INFO_KEYS) & set(kinematic_info)  # the kinematic mode's info is unchanged


def test_servo_cs1_tracks_the_circle_with_the_study_s_distance_and_speed(servo_cs1) -> None:
    env, observations, infos = servo_cs1
    last = infos[-1]
    assert len(infos) == 1201 and not any(last[k] for k in ("singular", "physics_unstable", "tracking_error_limit"))
    # q* advances with the commanded rate: the kinematic mode's distance to the bit (and the study's 2.51 m).
    assert last["distance_m"] == _episode({})[2][-1]["distance_m"]
    assert last["distance_m"] == pytest.approx(0.2 * 0.279 * 45.0, rel=1e-6)
    assert last["peak_joint_speed_rad_s"] == pytest.approx(0.795, abs=0.005) and last["peak_joint_speed_joint"] == "S1"
    assert not last["torque_saturated"] and last["saturated_time_s"] == 0.0
    assert all(env.observation_space.contains(o) for o in observations)


def test_servo_observation_fields_match_their_independent_sources(servo_cs1) -> None:
    env, observations, infos = servo_cs1
    kin = PA10Kinematics(load_model(scene=True))
    for k in (0, 300, 600, 1200):
        obs, info = observations[k], infos[k]
        q = obs[: OBS_INDEX["q_W2"] + 1].astype(np.float64)
        kin.set_qpos(q)
        assert obs[OBS_INDEX["det_j_scaled"]] * 0.01 == pytest.approx(np.linalg.det(kin.jacobian()), rel=1e-5, abs=1e-9)
        desired = env.path.position(info["q_star_rad"])
        assert info["tracking_error_m"] == pytest.approx(np.linalg.norm(kin.tip_position - desired), rel=1e-4, abs=1e-8)
        assert obs[OBS_INDEX["tracking_error"]] == pytest.approx(1e3 * info["tracking_error_m"], rel=1e-5)
        np.testing.assert_allclose(info["tip_position_m"], kin.tip_position, atol=1e-6)
        np.testing.assert_allclose(
            obs[OBS_INDEX["qdot_S1"] : OBS_INDEX["qdot_W2"] + 1], info["joint_speed_rad_s"], rtol=1e-6, atol=1e-9
        )
    # The simulated arm lags its reference (it does not copy it): by the static lag against gravity at rest
    # (E1, 3 mrad), by more where the weak wrist drives (kv 2 to 5 N m s/rad) fight their 1 N m s/rad friction.
    lag = [np.abs(i["reference_q_rad"] - o[:6]).max() for i, o in zip(infos, observations)]
    assert lag[0] == pytest.approx(0.003, rel=0.05) and max(lag) < 0.05


@pytest.mark.parametrize(
    ("kwargs", "shift"),
    [(SERVO, 1), (TORQUE, 0), ({**SERVO, "ramp": False}, 1), ({**TORQUE, "ramp": False}, 0)],
    ids=["servo", "torque", "servo-saturating", "torque-saturating"],
)
def test_the_drives_torques_are_the_inverse_dynamics_of_the_simulated_motion(kwargs: dict, shift: int) -> None:
    """Over every physics step, the drives' torque equals M qddot + c + g + b qdot of the motion MuJoCo integrated
    (mj_inverse on the plant at the step's start, qddot from the step's change of rate; implicitfast takes the
    damping at the step's end): the torque reported is what moved the arm, saturated drives included (without the
    ramp, the largest command and its reversal saturate them). The servo's sample j + 1 holds step j's torque (it
    depends on the rate at the step's end), computed torque's sample j (decided at t_j, then held)."""
    env = PA10CircleTrackingEnv(**kwargs, **SHORT, **NO_CAPS)
    env.reset(seed=0)
    tr = env.tracker
    assert isinstance(tr, PhysicsTracker)
    model, data = tr.model, mujoco.MjData(tr.model)
    h = model.opt.timestep
    worst, saturated = 0.0, 0
    aggressive = not kwargs.get("ramp", True)
    for k in range(20):
        action = np.array([1.0 if k < 10 else -1.0], dtype=np.float32) if aggressive else env.rate_to_action(0.8)
        saturated += env.step(action)[4]["torque_saturated"]
        s = tr.interval_samples()
        assert s is not None
        for j in range(len(s.time_s) - 1):
            data.qpos[:], data.qvel[:] = s.q_rad[j], s.qdot_rad_s[j]
            data.qacc[:] = (s.qdot_rad_s[j + 1] - s.qdot_rad_s[j]) / h
            mujoco.mj_inverse(model, data)
            expected = data.qfrc_inverse + model.dof_damping * (s.qdot_rad_s[j + 1] - s.qdot_rad_s[j])
            reported, limits = s.tau_nm[j + shift], model.actuator_forcerange[:, 1]
            at_limit = np.abs(reported) >= limits
            # MuJoCo 3's implicit step can push a saturated servo past its limit; the drive reports its limit.
            inside = ~at_limit | (np.abs(expected) <= limits + 1e-9)
            worst = max(worst, float(np.abs(reported - expected)[inside].max(initial=0.0)))
            assert np.all(np.abs(reported) <= limits)
    # To rounding (the torques are ~20 N m).
    assert worst < 1e-8
    assert (saturated > 0) == aggressive


def test_the_gravity_removed_torque_is_the_torque_less_mujoco_s_gravity_term(servo_cs1) -> None:
    _, observations, infos = servo_cs1
    plant = load_model(armature=True, viscous_friction=True, gravity=True)
    data = mujoco.MjData(plant)
    for k in (0, 450, 900):
        data.qpos[:] = observations[k][:6]
        mujoco.mj_forward(plant, data)  # at rest: qfrc_bias is gravity alone
        np.testing.assert_allclose(infos[k]["gravity_torque_nm"], data.qfrc_bias, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(
            infos[k]["joint_torque_gravity_removed_nm"], infos[k]["joint_torque_nm"] - data.qfrc_bias, atol=1e-4
        )


def test_the_servo_starts_held_by_its_drives_at_the_static_lag() -> None:
    env = PA10CircleTrackingEnv(**SERVO)
    obs, info = env.reset(seed=0)
    tr = env.tracker
    assert isinstance(tr, PhysicsTracker)
    q0 = env.start_qpos_rad
    kv = tr.model.actuator_gainprm[:, 0]
    # Static balance: kv kp (q0 - q) = g(q), gravity from MuJoCo at the settled pose.
    np.testing.assert_allclose(kv * env.params.kp * (q0 - tr.q_rad), info["gravity_torque_nm"], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(info["joint_torque_nm"], info["gravity_torque_nm"], rtol=1e-9, atol=1e-9)
    # It stays there while the path rate is zero: a step of rest moves nothing.
    obs1, *_ = env.step(env.rate_to_action(0.0))
    np.testing.assert_allclose(obs1[:12], obs[:12], atol=1e-6)
    # The lag is about 53 mm Hz / f at the study's start (docs/model.md).
    assert info["tracking_error_m"] * env.params.servo_bandwidth_hz == pytest.approx(0.053, rel=0.05)


def test_the_default_physics_step_is_within_one_percent_of_a_1_ms_step() -> None:
    """The figures of CS-1 at the default physics_dt against 1 ms (the test that justifies the default step)."""
    base = {**SERVO, "joint_speed_limits": None, "joint_torque_limits": None, "max_tracking_error_m": None}
    coarse, fine = _episode(base)[2][-1], _episode({**base, "physics_dt": 0.001})[2][-1]
    for key in ("peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j", "max_tracking_error_m", "distance_m"):
        assert coarse[key] == pytest.approx(fine[key], rel=0.01), key
    assert np.abs(coarse["joint_torque_nm"] - fine["joint_torque_nm"]).max() < 0.01


def test_computed_torque_tracks_closely_and_model_error_shows() -> None:
    exact = _episode({**TORQUE, **SHORT, **NO_CAPS}, rate_rad_s=1.0)[2][-1]
    wrong = _episode({**TORQUE, **SHORT, **NO_CAPS, "model_error": 0.2, "model_error_seed": 1}, rate_rad_s=1.0)[2][-1]
    assert exact["time_s"] == pytest.approx(5.0) and wrong["time_s"] == pytest.approx(5.0)  # whole episodes
    assert exact["max_tracking_error_m"] < 3e-5  # the 1 kHz loop; 0.1 mm held over 10 ms steps
    assert wrong["max_tracking_error_m"] > 3.0 * exact["max_tracking_error_m"]
    assert wrong["max_tracking_error_m"] < 1e-3
    assert exact["distance_m"] == wrong["distance_m"]  # the path advances with the command either way


def _physics_run(compiled: bool, **kwargs: object) -> tuple[PA10CircleTrackingEnv, list[tuple]]:
    """An episode without the ramp: the largest command, its reversal (the drives saturate), then a slow walk."""
    env = PA10CircleTrackingEnv(**SHORT, **NO_CAPS, ramp=False, **kwargs)
    tracker = env.tracker
    assert isinstance(tracker, PhysicsTracker)
    if not compiled:  # the Python and numpy path
        tracker.reference._compiled = None
        if hasattr(tracker, "_kernel"):
            tracker._kernel = None
    steps = [env.reset(seed=0)]
    actions = [1.0] * 10 + [-1.0] * 10 + [0.2 * math.sin(0.3 * k) for k in range(40)]
    for a in actions:
        steps.append(env.step(np.array([a], dtype=np.float32)))
        if steps[-1][2]:
            break
    return env, steps


def _same_to_the_bit(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same_to_the_bit(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(_same_to_the_bit(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and (a == b or (a != a and b != b))  # NaN is NaN


@pytest.mark.skipif(bool(nm_gym.missing_modules("fast")), reason="numba is not installed (the 'fast' extra)")
@pytest.mark.parametrize(
    "kwargs",
    [
        {**SERVO, "torque_measure": "drive"},
        {**SERVO, "torque_measure": "gravity_removed", "n_substeps": 2},
        TORQUE,
        {**SERVO, "singular_joint_speed": 1.5},  # the reference's step fails: the Python path raises as before
    ],
    ids=["servo", "servo-gravity-removed-2-substeps", "torque", "servo-singular"],
)
def test_the_physics_modes_compiled_steps_give_the_python_path_s_numbers_to_the_bit(kwargs: dict) -> None:
    """Where numba is installed the reference's control step and the servo's bookkeeping run compiled
    (nm_gym._physics_kernels): every observation, reward and info of a run whose drives saturate is the
    Python path's, bit for bit, and so is where the step fails."""
    env, compiled = _physics_run(True, **kwargs)
    assert env.tracker.reference._compiled is not None  # it ran compiled
    _, python_path = _physics_run(False, **kwargs)
    if kwargs.get("singular_joint_speed"):
        assert compiled[-1][4]["singular"]
    else:
        assert sum(info["torque_saturated"] for *_, info in compiled[1:]) > 0  # the saturated samples' path ran too
    assert len(compiled) == len(python_path)
    for k, (mine, theirs) in enumerate(zip(compiled, python_path)):
        assert _same_to_the_bit(mine, theirs), f"step {k}"


def test_the_physics_modes_run_without_numba_on_the_python_path(run_hidden) -> None:
    code = (
        "import numpy as np\n"
        "from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv\n"
        "env = PA10CircleTrackingEnv(dynamics='velocity_servo')\n"
        "env.reset(seed=0)\n"
        "for _ in range(5):\n"
        "    obs, *_ = env.step(np.array([-0.8], dtype=np.float32))\n"
        "print(env.tracker._kernel, env.tracker.reference._compiled, bool(np.isfinite(obs).all()))\n"
    )
    out = run_hidden(["-c", code], modules=["numba"], timeout_s=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["None", "None", "True"]


def test_a_torque_command_past_a_drive_s_limit_saturates_and_is_flagged() -> None:
    # No ramp and the largest command: the path accelerates within one control step, past what the drives give.
    env = PA10CircleTrackingEnv(**SERVO, **SHORT, ramp=False, joint_speed_limits=None, max_tracking_error_m=None)
    env.reset(seed=0)
    _, _, terminated, _, info = env.step(np.array([1.0], dtype=np.float32))
    assert info["torque_saturated"] and info["saturated_time_s"] > 0.0
    limits = limits_of(JOINT_TORQUE_LIMITS_NM)
    assert np.all(np.abs(info["joint_torque_nm"]) <= limits)
    peaks = np.array(env.tracker.metrics.joint_peak_torques_nm)
    assert np.all(peaks <= limits)  # a saturated drive applies at most its limit (MuJoCo 4: exactly it)
    assert not terminated and not info["joint_torque_limit"]  # the drives' own limits: saturation, not an end
    _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
    assert info["saturated_time_s"] > 0.0


@pytest.mark.parametrize("kwargs", [SERVO, TORQUE], ids=["servo", "torque"])
def test_an_unstable_simulation_ends_the_episode_with_a_flag_never_a_nan(kwargs: dict) -> None:
    env = PA10CircleTrackingEnv(**kwargs, **SHORT)
    obs0, _ = env.reset(seed=0)
    env.step(env.rate_to_action(0.5))
    tr = env.tracker
    assert isinstance(tr, PhysicsTracker)
    # Break the simulated arm: a NaN rate where the next step starts (MuJoCo warns, resets its state).
    tr.data.qvel[:] = np.nan
    tr._state[tr._qvel_cols] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        obs, reward, terminated, _, info = env.step(env.rate_to_action(0.5))
    assert terminated and info["physics_unstable"] and not info["singular"]
    assert np.all(np.isfinite(obs)) and math.isfinite(reward)
    assert all(
        np.all(np.isfinite(np.asarray(v, dtype=float))) for v in info.values() if isinstance(v, (float, np.ndarray))
    )
    assert env.observation_space.contains(obs)
    with pytest.raises(NmGymError, match="finished episode"):
        env.step(env.rate_to_action(0.5))
    assert obs0.shape == obs.shape


@pytest.mark.parametrize("kwargs", [SERVO, TORQUE], ids=["servo", "torque"])
def test_same_seed_same_episode_and_pickling_mid_episode(kwargs: dict) -> None:
    settings = {**kwargs, **SHORT, **NO_CAPS, "initial_qpos_noise_deg": 1.0}
    a, b = PA10CircleTrackingEnv(**settings), PA10CircleTrackingEnv(**settings)
    obs_a, _ = a.reset(seed=3)
    obs_b, _ = b.reset(seed=3)
    np.testing.assert_array_equal(obs_a, obs_b)
    action = a.rate_to_action(0.6)
    for _ in range(10):
        obs_a = a.step(action)[0]
        obs_b = b.step(action)[0]
    np.testing.assert_array_equal(obs_a, obs_b)
    c = pickle.loads(pickle.dumps(a))
    for _ in range(10):
        obs_a, reward_a, *_ = a.step(action)
        obs_c, reward_c, *_ = c.step(action)
        np.testing.assert_array_equal(obs_a, obs_c)
        assert reward_a == reward_c


def test_configure_keeps_the_plant_and_refuses_another() -> None:
    env = PA10CircleTrackingEnv(**SERVO, **SHORT)
    plant = env.tracker.model  # type: ignore[union-attr]
    env.configure(env.params.replace(radius=0.15, kp=10.0))
    env.reset(seed=0)
    assert env.tracker.model is plant  # type: ignore[union-attr]
    np.testing.assert_allclose(plant.actuator_biasprm[:, 1], -10.0 * plant.actuator_gainprm[:, 0])  # the new kp
    _, _, _, _, info = env.step(env.rate_to_action(0.5))
    assert info["tracking_error_m"] < 5e-3
    for change in ({"servo_bandwidth_hz": 20.0}, {"dynamics": "computed_torque"}, {"physics_dt": 0.005}):
        with pytest.raises(NmGymError, match="keeps the model"):
            env.configure(env.params.replace(**change))


def test_the_vector_env_refuses_the_physics_modes() -> None:
    for kwargs in (SERVO, TORQUE):
        with pytest.raises(NmGymError, match="kinematic"):
            gym.make_vec("nm_gym/PA10CircleTracking-v1", num_envs=2, vectorization_mode="vector_entry_point", **kwargs)


# -- bad input ----------------------------------------------------------------------------------------
def test_an_unstable_servo_position_gain_is_refused_with_the_step_that_would_do() -> None:
    with pytest.raises(NmGymError, match=r"use physics_dt < 0\.01 s") as exc:
        EnvParams(**SERVO, kp=200.0, physics_dt=0.01, control_dt=0.05, n_substeps=5)
    assert "kp * physics_dt = 200.0 * 0.01 = 2" in str(exc.value)
    EnvParams(**SERVO, kp=200.0, physics_dt=0.005, control_dt=0.05, n_substeps=5)  # the step it names does


def test_an_unstable_computed_torque_gain_is_refused_with_the_step_that_would_do() -> None:
    with pytest.raises(NmGymError, match=r"use physics_dt < (\S+) s") as exc:
        EnvParams(**TORQUE, torque_pd_frequency_hz=20.0, physics_dt=0.01)
    named = float(re.search(r"use physics_dt < (\S+) s", str(exc.value)).group(1))  # type: ignore[union-attr]
    assert 2 * math.pi * 20.0 * named == pytest.approx(TORQUE_PD_STABILITY_LIMIT, rel=1e-3)
    EnvParams(**TORQUE, torque_pd_frequency_hz=20.0, physics_dt=0.005)


def test_the_stability_limits_are_those_of_the_sampled_loops() -> None:
    """The physics modes' step limits are where the sampled error dynamics' spectral radius reaches 1."""

    def torque_pd(z: float) -> float:  # critically damped PD held over a semi-implicit Euler step, z = w h
        a = np.array([[1 - z * z, 1 - 2 * z], [-z * z, 1 - 2 * z]])
        return float(np.abs(np.linalg.eigvals(a)).max())

    assert torque_pd(TORQUE_PD_STABILITY_LIMIT * 0.999) < 1.0 < torque_pd(TORQUE_PD_STABILITY_LIMIT * 1.001)

    def servo(a: float, c: float) -> float:  # implicit velocity loop a = 2 pi f h, explicit position term c = kp h
        d = 1 + a
        m = np.array([[1 - a * c / d, 1 / d], [-a * c / d, 1 / d]])
        return float(np.abs(np.linalg.eigvals(m)).max())

    bandwidths = np.geomspace(1e-3, 1e4, 200)
    assert max(servo(a, SERVO_POSITION_STABILITY_LIMIT * 0.999) for a in bandwidths) < 1.0
    assert servo(1e4, SERVO_POSITION_STABILITY_LIMIT * 1.01) > 1.0


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"dynamics": "servo"}, "dynamics must be one of"),
        ({"dynamics": 1}, "dynamics must be one of"),
        ({"physics_dt": 0.0}, "physics_dt must be > 0"),
        ({"physics_dt": 0.02}, "physics_dt must lie in [1e-05, 0.01] s"),
        ({"physics_dt": True}, "physics_dt must be a real number"),
        ({"servo_bandwidth_hz": 2000.0}, "servo_bandwidth_hz must lie in [0, 1000] Hz"),
        ({"servo_bandwidth_hz": math.nan}, "servo_bandwidth_hz must be finite"),
        ({"torque_pd_frequency_hz": -1.0}, "torque_pd_frequency_hz must be > 0"),
        ({"model_error": 0.6}, "model_error must lie in [0, 0.5]"),
        ({"model_error": -0.1}, "model_error must be >= 0"),
        ({"model_error_seed": 1.5}, "model_error_seed must be an integer"),
        ({**SERVO, "physics_dt": 0.003}, "control_dt (0.05 s) must be a whole number of physics_dt (0.003 s)"),
        ({**SERVO, "gravity": True}, "['gravity'] are the kinematic mode's inverse-dynamics options"),
        ({**TORQUE, "armature": True, "viscous_friction": True}, "['viscous_friction', 'armature']"),
        (
            {**SERVO, "torque_measure": "gravity"},
            "torque_measure must be one of ['drive', 'gravity_removed'], got 'gravity'",
        ),
        (
            {"torque_measure": "gravity_removed", "gravity": True},
            'torque_measure="gravity_removed" in the kinematic mode',
        ),
    ],
)
def test_bad_physics_settings_are_refused_by_name(kwargs: dict, needle: str) -> None:
    with pytest.raises(NmGymError, match=re.escape(needle)):
        PA10CircleTrackingEnv(**kwargs)


# -- what the peaks, the cap and the cost read ---------------------------------------------------------
def _episode_with_samples(kwargs: dict) -> tuple[dict, list]:
    """CS-1 over a short episode; the last info and every step's physics samples with their gravity terms."""
    env = PA10CircleTrackingEnv(**{**SHORT, **NO_CAPS, **kwargs})
    _, info = env.reset(seed=0)
    action = env.rate_to_action(CS1_RATE_RAD_S)
    tracker = env.tracker
    assert isinstance(tracker, PhysicsTracker)
    removed = [np.abs(info["joint_torque_gravity_removed_nm"])]
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(action)
        samples = tracker.interval_samples()
        gravity = np.array([tracker.gravity_torque_nm(q) for q in samples.q_rad])
        removed.append(np.abs(samples.tau_nm - gravity))
    return info, removed


@pytest.mark.parametrize("kwargs", [SERVO, TORQUE], ids=["servo", "torque"])
def test_the_gravity_removed_measure_is_the_peak_of_torque_less_gravity_over_every_sample(kwargs: dict) -> None:
    drive, _ = _episode_with_samples(kwargs)
    info, removed = _episode_with_samples({**kwargs, "torque_measure": "gravity_removed"})
    peaks = np.max(np.vstack(removed), axis=0)
    # The same motion (the measure changes no torque the drives apply): distance and work are the drive run's.
    assert info["distance_m"] == drive["distance_m"] and info["work_j"] == drive["work_j"]
    assert info["peak_joint_torque_nm"] == pytest.approx(peaks.max(), rel=1e-12)
    assert info["peak_joint_torque_joint"] == ["S1", "S2", "E1", "E2", "W1", "W2"][int(np.argmax(peaks))]
    # Gravity dominates the drives' torque (S2 holds the arm), not the torque less gravity.
    assert drive["peak_joint_torque_nm"] > 5.0 * info["peak_joint_torque_nm"]


def test_the_cap_bounds_the_measured_torque() -> None:
    """A cap between the two measures' peaks: it ends the drive-measured episode and not the gravity-removed one."""
    cap = 5.0  # N m: CS-1's drive torque passes it at once (gravity, some 20 N m), its torque less gravity stays below 2.5
    kwargs = {**SERVO, **SHORT, "joint_torque_limits": cap}
    _, drive = rollout_cs1(kwargs)
    _, removed = rollout_cs1({**kwargs, "torque_measure": "gravity_removed"})
    assert drive["joint_torque_limit"] and drive["time_s"] <= 0.05
    assert not removed["joint_torque_limit"] and removed["peak_joint_torque_nm"] < cap


def rollout_cs1(kwargs: dict) -> tuple[int, dict]:
    env = PA10CircleTrackingEnv(**kwargs)
    _, info = env.reset(seed=0)
    action, steps = env.rate_to_action(CS1_RATE_RAD_S), 0
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(action)
        steps += 1
    return steps, info


def test_the_kinematic_mode_s_gravity_removed_measure_changes_nothing() -> None:
    steps, info = rollout_cs1(SHORT)
    steps_removed, removed = rollout_cs1({**SHORT, "torque_measure": "gravity_removed"})
    assert steps == steps_removed
    for key in ("distance_m", "peak_joint_torque_nm", "work_j", "peak_joint_speed_rad_s"):
        assert removed[key] == info[key]


# -- the study's cases ---------------------------------------------------------------------------------
def test_run_case_series_agree_with_the_episode_figures() -> None:
    result = run_case({**SERVO, **SHORT, **NO_CAPS}, ConstantSpeed(0.5), dense=True)
    s, f = result.series, result.figures
    assert len(s.time_s) == f["steps"] + 1 == 101
    assert result.dense is not None and len(result.dense.time_s) == 100 * 5
    dense_peak = max(np.abs(result.dense.joint_torque_nm).max(), np.abs(s.joint_torque_nm).max())
    assert f["peak_joint_torque_nm"] == pytest.approx(dense_peak, rel=1e-12)
    assert f["peak_joint_speed_rad_s"] == pytest.approx(
        max(np.abs(result.dense.joint_speed_rad_s).max(), np.abs(s.joint_speed_rad_s).max())
    )
    np.testing.assert_allclose(result.dense.time_s[4::5], s.time_s[1:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.dense.joint_torque_nm[4::5], s.joint_torque_nm[1:], rtol=0, atol=1e-12)
    np.testing.assert_allclose(result.dense.tracking_error_m[4::5], s.tracking_error_m[1:], rtol=1e-6, atol=1e-9)
    assert f["max_tracking_error_m"] == pytest.approx(s.tracking_error_m.max(), rel=1e-9)


def test_the_gravity_removed_peak_is_over_every_physics_step_kept_or_not() -> None:
    kwargs = {**SERVO, **SHORT, **NO_CAPS}
    kept, not_kept = run_case(kwargs, ConstantSpeed(0.5), dense=True), run_case(kwargs, ConstantSpeed(0.5))
    assert kept.dense is not None and not_kept.dense is None
    per_joint = np.maximum(np.abs(kept.dense.joint_torque_gravity_removed_nm).max(axis=0), np.abs(kept.series.joint_torque_gravity_removed_nm[0]))
    for r in (kept, not_kept):
        assert r.figures["peak_joint_torque_gravity_removed_nm"] == per_joint.max()
        assert r.figures["peak_joint_torque_gravity_removed_joint"] == ("S1", "S2", "E1", "E2", "W1", "W2")[int(np.argmax(per_joint))]
    # The control steps alone miss the peak between them: the physics steps' is what the drives' peak is taken over.
    assert np.abs(kept.series.joint_torque_gravity_removed_nm).max() < per_joint.max()


@pytest.mark.slow
def test_nm1_in_the_kinematic_mode_is_the_calibrated_gain_and_a_third_of_cs1_s_peak_speed() -> None:
    kwargs = study_env_kwargs("kinematic")
    cs1 = run_case(kwargs, ConstantSpeed(CS1_RATE_RAD_S))
    b = calibrate_nm_gain(kwargs, cs1.figures["distance_m"])
    assert b == pytest.approx(7.760, abs=1e-3)
    nm1 = run_case(kwargs, NaturalMotion(b))
    assert nm1.figures["distance_m"] == pytest.approx(cs1.figures["distance_m"], abs=1e-7)
    assert 0.25 < nm1.figures["peak_joint_speed_rad_s"] / cs1.figures["peak_joint_speed_rad_s"] < 0.4


@pytest.mark.slow
def test_the_servo_report_checks_the_study_s_findings() -> None:
    report = case_report("velocity_servo", nm_gain=7.72, dense=False)  # NM-1's gain there (calibrated: 7.7188)
    assert report["nm1"]["distance_m"] == pytest.approx(report["cs1"]["distance_m"], rel=1e-3)
    assert 0.25 < report["peak_joint_speed_ratio_nm1_over_cs1"] < 0.4
    assert report["joint1_spread_ratio_nm1_over_cs1"] < 0.5  # joint 1 steadier under NM near P
    assert (
        report["joint1_torque_near_p"]["cs1"]["samples"] > 10 and report["joint1_torque_near_p"]["nm1"]["samples"] > 10
    )


def test_the_command_line_writes_its_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "servo.json"
    assert (
        main(
            ["--dynamics", "velocity_servo", "--nm-gain", "7.72", "--env-kwargs", json.dumps(SHORT), "--json", str(out)]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "NM-1 / CS-1 peak joint speed" in text and "dynamics=velocity_servo" in text
    doc = json.loads(out.read_text())
    assert doc["reports"][0]["dynamics"] == "velocity_servo" and doc["reports"][0]["nm1_gain"] == 7.72
    with pytest.raises(SystemExit):
        main(["--dynamics", "velocity_servo", "--json", str(out)])  # exists, no --force
    with pytest.raises(SystemExit):
        main(["--env-kwargs", '{"servo_bandwidth_hz": -1}'])
