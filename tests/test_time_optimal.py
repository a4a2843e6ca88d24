"""Tests of the toppra time-optimal baseline (the package baselines/time_optimal/)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import nm_gym
from nm_gym.baselines.time_optimal import Caps, TimeOptimal, TimeOptimalPolicy, run_plan
from nm_gym.baselines.time_optimal.planner import planner_follows_env
from nm_gym.envs.circle_tracking import LIMIT_FLAGS, OBSERVATION_FIELDS
from nm_gym.errors import NmGymError
from nm_gym.kinematics import PA10Kinematics
from nm_gym.model import ACTIVE_JOINT_NAMES, HOME_QPOS_DEG, JOINT_NAMES, load_model
from nm_gym.params import EnvParams
from nm_gym.path import CirclePath, joint_path

RADIUS_M = 0.2
# About the study's CS-1 peak torque in our model (N m).
TORQUE_CAP_NM = 0.73
SPEED_CAP_RAD_S = 1.0


@pytest.fixture(scope="module")
def aligned() -> TimeOptimal:
    """Plans aligned to the env's 0.05 s control step (the default)."""
    return TimeOptimal()


@pytest.fixture(scope="module")
def continuous() -> TimeOptimal:
    """Fine-grid, continuous-time plans."""
    return TimeOptimal(control_dt_s=None)


def _exact_joint_rates_per_path_rate(q_star: np.ndarray) -> np.ndarray:
    """dq/dq* = J^-1 t* (n, 6) along the study's circle, from nm_gym alone (no spline, no toppra)."""
    kin = PA10Kinematics(load_model(gravity=False))
    q0 = np.deg2rad([HOME_QPOS_DEG[JOINT_NAMES.index(n)] for n in ACTIVE_JOINT_NAMES])
    kin.set_qpos(q0)
    path = CirclePath.from_initial_pose(
        kin.tip_position.copy(), kin.wrist_centre.copy(), kin.tip_rotation.copy(), RADIUS_M
    )
    q = joint_path(kin, path, q0, q_star)
    out = np.empty_like(q)
    for i, (qi, si) in enumerate(zip(q, q_star, strict=True)):
        kin.set_qpos(qi)
        out[i] = np.linalg.solve(kin.jacobian(), path.t_star(si))
    return out


def test_speed_cap_alone_gives_cap_over_peak_joint_ratio(continuous: TimeOptimal) -> None:
    """Without acceleration limits the optimum rides the speed bound cap / max_i |dq_i/dq*| everywhere but at the ends."""
    caps = Caps(joint_speed_rad_s=SPEED_CAP_RAD_S, max_path_rate_rad_s=None)
    plan = continuous.plan(2.0 * np.pi * RADIUS_M, caps)  # one lap, through the singular-most point twice
    bound = SPEED_CAP_RAD_S / np.abs(_exact_joint_rates_per_path_rate(plan.q_star_rad)).max(axis=1)
    interior = slice(1, -1)  # rest to rest: only the two end points leave the bound
    np.testing.assert_allclose(plan.path_rate_rad_s[interior], bound[interior], rtol=0.01)
    assert plan.path_rate_rad_s[0] == plan.path_rate_rad_s[-1] == 0.0
    # The bound really varies (the test would be weak on a flat one): slowest near the singularity.
    assert bound.max() > 3.0 * bound.min()
    assert plan.peak_joint_speed_rad_s <= SPEED_CAP_RAD_S * (1.0 + 1e-6)


def test_planned_peaks_respect_caps(aligned: TimeOptimal) -> None:
    caps = Caps(joint_speed_rad_s=SPEED_CAP_RAD_S, joint_torque_nm=TORQUE_CAP_NM)
    plan = aligned.plan(1.0, caps)
    assert plan.peak_joint_speed_rad_s <= SPEED_CAP_RAD_S * (1.0 + 1e-6)
    assert plan.peak_joint_torque_nm <= TORQUE_CAP_NM * (1.0 + 1e-6)
    assert plan.peak_path_rate_rad_s <= 4.0
    assert plan.distance_m == pytest.approx(1.0)
    assert np.all(np.diff(plan.time_s) > 0.0)


def test_inverse_dynamics_matches_the_env(aligned: TimeOptimal) -> None:
    """The planner's torques are the env's: same model, same mj_rne call, same state."""
    env = gym.make(nm_gym.ENV_ID, ramp=False, joint_speed_limits=None, joint_torque_limits=None)
    env.reset()
    action = env.unwrapped.rate_to_action(0.5)
    for _ in range(5):
        *_, info = env.step(action)
    assert not info["singular"]
    tr = env.unwrapped.tracker
    np.testing.assert_allclose(
        aligned.inverse_dynamics(tr.q_rad, tr.qdot_rad_s, tr.qddot_rad_s2), tr.tau_nm, rtol=1e-9, atol=1e-12
    )
    assert np.max(np.abs(tr.tau_nm)) > 1e-3
    env.close()


@pytest.mark.parametrize(
    ("caps", "distance_m"),
    [
        (Caps(joint_speed_rad_s=SPEED_CAP_RAD_S), 1.5),
        (Caps(joint_torque_nm=TORQUE_CAP_NM), 1.0),
    ],
    ids=["speed_cap", "torque_cap"],
)
def test_executed_profile_stays_within_caps(aligned: TimeOptimal, caps: Caps, distance_m: float) -> None:
    plan = aligned.plan(distance_m, caps)
    duration = float(np.ceil(plan.duration_s) + 1.0)
    info = run_plan(plan, {**caps.env_limits(0.02), "duration": duration})
    assert not any(info[f] for f in LIMIT_FLAGS)
    assert info["n_steps"] == round(duration / 0.05)
    assert info["distance_m"] == pytest.approx(distance_m, rel=0.005)
    if caps.joint_speed_rad_s is not None:
        assert max(info["joint_peak_speeds_rad_s"]) <= SPEED_CAP_RAD_S * 1.02
        assert info["peak_joint_speed_rad_s"] >= 0.98 * SPEED_CAP_RAD_S  # the cap is used, not just respected
    if caps.joint_torque_nm is not None:
        assert info["peak_joint_torque_nm"] <= TORQUE_CAP_NM * 1.02
        assert info["peak_joint_torque_nm"] >= 0.98 * TORQUE_CAP_NM


def test_min_time_is_increasing_in_distance(aligned: TimeOptimal) -> None:
    caps = Caps(joint_speed_rad_s=SPEED_CAP_RAD_S, joint_torque_nm=TORQUE_CAP_NM)
    distances = [0.0, 0.1, 0.3, 0.6, 1.2]
    times = [aligned.min_time(d, caps) for d in distances]
    assert times[0] == 0.0
    assert np.all(np.diff(times) > 0.0), times


def test_ceiling_inverts_min_time(continuous: TimeOptimal) -> None:
    caps = Caps(joint_torque_nm=TORQUE_CAP_NM)
    budget_s = 4.0
    d = continuous.ceiling(budget_s, caps)
    assert continuous.min_time(d, caps) == pytest.approx(budget_s, abs=1e-3)
    assert continuous.min_time(d, caps) <= budget_s
    assert continuous.min_time(1.01 * d, caps) > budget_s


def test_policy_predict_shapes_and_env_checks(aligned: TimeOptimal) -> None:
    plan = aligned.plan(0.5, Caps(joint_torque_nm=TORQUE_CAP_NM))
    env = gym.make(nm_gym.ENV_ID, ramp=False)
    policy = TimeOptimalPolicy.from_env(plan, env)
    obs, _ = env.reset()
    action, state = policy.predict(obs)
    assert action.shape == (1,) and action.dtype == np.float32 and state is None
    assert action[0] > -1.0  # from rest it starts moving (a pure path lookup would not)
    batch, _ = policy.predict(np.stack([obs, obs, obs]))
    assert batch.shape == (3, 1)
    np.testing.assert_array_equal(batch[:, 0], action[0])
    with pytest.raises(NmGymError):
        policy.predict(np.zeros(len(OBSERVATION_FIELDS) + 1))
    env.close()
    with pytest.raises(NmGymError, match="ramp=False"):
        TimeOptimalPolicy.from_env(plan, gym.make(nm_gym.ENV_ID))
    with pytest.raises(NmGymError, match="lookahead"):
        TimeOptimalPolicy(plan, lookahead="none")


def test_caps_forms_and_validation() -> None:
    pa10 = Caps.pa10()
    assert len(pa10.joint_speed_rad_s) == 6 and len(pa10.joint_torque_nm) == 6
    seven = [1.0, 2.0, 99.0, 3.0, 4.0, 5.0, 6.0]  # S1..W2: S3's value is dropped
    assert Caps(joint_speed_rad_s=seven).joint_speed_rad_s == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert Caps(joint_torque_nm=2.0).joint_torque_nm == (2.0,) * 6
    limits = Caps(joint_torque_nm=1.0).env_limits(0.02)
    assert limits["joint_speed_limits"] is None
    assert limits["joint_torque_limits"] == pytest.approx([1.02] * 7)
    for bad in (dict(joint_speed_rad_s=-1.0), dict(joint_torque_nm=[1.0, 2.0]), dict(max_path_rate_rad_s=float("nan"))):
        with pytest.raises(NmGymError):
            Caps(**bad)
    with pytest.raises(NmGymError, match="at least one cap"):
        Caps(max_path_rate_rad_s=None)


def test_bad_distance_and_infeasible_caps(aligned: TimeOptimal) -> None:
    with pytest.raises(NmGymError):
        aligned.plan(-1.0, Caps.pa10())
    with pytest.raises(NmGymError):
        aligned.min_time(float("inf"), Caps.pa10())
    # With gravity on, a sub-newton-metre cap cannot even hold the arm at rest.
    with pytest.raises(NmGymError, match="no feasible profile"):
        TimeOptimal(gravity=True, control_dt_s=None).plan(0.1, Caps(joint_torque_nm=TORQUE_CAP_NM))


def test_from_env_uses_the_env_circle_and_model() -> None:
    env = gym.make(nm_gym.ENV_ID, ramp=False, radius=0.15, control_dt=0.1, duration=6.0)
    planner = TimeOptimal.from_env(env, lap_samples=629)
    base = env.unwrapped
    assert planner.radius_m == 0.15 and planner.control_dt_s == 0.1
    np.testing.assert_allclose(planner.path.centre_m, base.path.centre_m, atol=1e-12)
    np.testing.assert_allclose(planner.spline(0.0), planner.q0_rad, atol=1e-12)
    obs, _ = env.reset()
    np.testing.assert_allclose(planner.spline(0.0), obs[:6], atol=1e-6)  # float32 observation
    np.testing.assert_allclose(planner.spline(2.0 * np.pi), planner.spline(0.0), atol=1e-12)  # periodic
    with pytest.raises(NmGymError, match="viscous friction"):
        TimeOptimal.from_env(gym.make(nm_gym.ENV_ID, viscous_friction=True))
    env.close()


def test_from_params_takes_every_setting_from_the_params() -> None:
    params = EnvParams(radius=0.15, control_dt=0.1, duration=6.0, gravity=True, ramp=False)
    planner = TimeOptimal.from_params(params, lap_samples=629)
    assert (planner.radius_m, planner.control_dt_s, planner.gravity, planner.armature) == (0.15, 0.1, True, False)
    env = gym.make(nm_gym.ENV_ID, **params.changed())
    np.testing.assert_allclose(planner.path.centre_m, env.unwrapped.path.centre_m, atol=1e-12)
    assert TimeOptimal.from_params(params, control_dt_s=None, lap_samples=629).control_dt_s is None
    # Played in the env the params describe (an EnvParams is accepted as the env's settings).
    plan = planner.plan(0.3, Caps.from_params(params))
    info = run_plan(plan, params)
    assert info["n_steps"] == params.max_steps and info["time_s"] == pytest.approx(params.duration)
    assert info["distance_m"] == pytest.approx(0.3, rel=0.01)  # 0.1 s steps: coarser than the default's 0.05 s
    env.close()
    with pytest.raises(NmGymError, match="EnvParams"):
        TimeOptimal.from_params({"radius": 0.15})


def test_caps_from_params_are_the_env_limits() -> None:
    assert Caps.from_params(EnvParams()) == Caps.pa10()
    caps = Caps.from_params(EnvParams(joint_speed_limits=None, max_path_rate=2.0), joint_torque_nm=0.7)
    assert caps.joint_speed_rad_s is None and caps.joint_torque_nm == (0.7,) * 6 and caps.max_path_rate_rad_s == 2.0
    seven = (1.0, 2.0, 9.0, 3.0, 4.0, 5.0, 6.0)  # S1..W2: S3's value is dropped
    assert Caps.from_params(EnvParams(joint_torque_limits=seven)).joint_torque_nm == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    with pytest.raises(NmGymError, match="joint_torque"):
        Caps.from_params(EnvParams(), joint_torque=1.0)
    with pytest.raises(NmGymError, match="EnvParams"):
        Caps.from_params({"max_path_rate": 2.0})


def test_the_default_task_keeps_the_study_circle_joint_path_exactly() -> None:
    """from_params on the study's task builds the very spline of the study's circle from its initial pose."""
    study, env_built = TimeOptimal(), TimeOptimal.from_params(EnvParams())
    np.testing.assert_array_equal(env_built.spline.x, study.spline.x)
    np.testing.assert_array_equal(env_built.spline.c, study.spline.c)
    assert env_built.max_distance_m == np.inf and not env_built.through_p
    assert env_built.end_of(1.3) == 1.3 / RADIUS_M and env_built.distance_at(2.0) == 2.0 * RADIUS_M


def _tip_along(planner: TimeOptimal, u: np.ndarray) -> np.ndarray:
    kin = planner.kin
    out = []
    for q in planner.spline(u):
        kin.set_qpos(q)
        out.append(kin.tip_position.copy())
    return np.array(out)


def test_the_planner_follows_the_env_path_from_its_start_phase_on_an_ellipse() -> None:
    params = EnvParams(path_shape="ellipse", ellipse_ratio=0.7, singular_distance_m=0.04, start_phase_rad=1.0)
    planner = TimeOptimal.from_params(params)
    env = gym.make(nm_gym.ENV_ID, **params.changed())
    base = env.unwrapped
    np.testing.assert_allclose(planner.spline(0.0), base.start_qpos_rad, atol=1e-12)
    # The joint path's tip is the env's path from the start phase (u = q* - start_phase_rad).
    u = np.linspace(0.0, 2.0 * np.pi, 9)
    want = np.array([base.path.position(params.start_phase_rad + x) for x in u])
    np.testing.assert_allclose(_tip_along(planner, u), want, atol=1e-6)  # spline between IK samples
    np.testing.assert_allclose(planner.spline(2.0 * np.pi), planner.spline(0.0), atol=1e-12)  # periodic
    # Distances are the ellipse's arc length from the start, not radius * q*.
    assert planner.distance_at(1.5) == pytest.approx(base.path.distance_between_m(1.0, 2.5), rel=1e-12)
    assert planner.distance_at(1.5) != pytest.approx(1.5 * params.radius, rel=1e-3)
    assert planner.end_of(planner.distance_at(7.5)) == pytest.approx(7.5, abs=1e-9)  # more than a lap
    plan = planner.plan(0.5, Caps.from_params(params, joint_torque_nm=TORQUE_CAP_NM))
    assert plan.distance_m == pytest.approx(0.5, rel=1e-9)
    obs, _ = env.reset()
    np.testing.assert_allclose(planner.spline(0.0), obs[:6], atol=1e-6)
    env.close()


def test_a_path_through_p_is_planned_up_to_p_and_no_further() -> None:
    params = EnvParams(singular_distance_m=0.0, start_phase_rad=np.pi, joint_speed_limits=None)
    planner = TimeOptimal.from_params(params)
    assert planner.through_p
    # P is half a lap from the start: the plan stops STOP_SHORT_OF_P_M (1e-5 m) of path before it.
    assert planner.max_distance_m == pytest.approx(np.pi * RADIUS_M - 1e-5, abs=1e-12)
    caps = Caps.from_params(params, joint_speed_rad_s=None, joint_torque_nm=TORQUE_CAP_NM)
    with pytest.raises(NmGymError, match="passes P"):
        planner.plan(np.pi * RADIUS_M + 0.01, caps)
    assert planner.min_time(np.pi * RADIUS_M + 0.01, caps) == np.inf
    plan = planner.ceiling_plan(params.duration, caps)
    assert plan.end_rad == pytest.approx(planner.max_end_rad, rel=1e-12) and plan.duration_s <= params.duration
    assert plan.peak_joint_torque_nm <= TORQUE_CAP_NM * (1.0 + 1e-6)
    # The tip arrives at P's side: the last sample is within 1e-5 m (+ spline error) of the point nearest P.
    end_tip = _tip_along(planner, np.array([planner.max_end_rad]))[0]
    assert np.linalg.norm(end_tip - planner.path.position(2.0 * np.pi)) == pytest.approx(1e-5, abs=2e-6)


def test_planner_follows_env_holds_the_start_phase_and_pose() -> None:
    params = EnvParams(singular_distance_m=0.05, start_phase_rad=2.0)
    planner = TimeOptimal.from_params(params)
    env = gym.make(nm_gym.ENV_ID, **params.changed())
    try:
        env.reset()
        assert planner_follows_env(planner, env.unwrapped)
        # A planner from phase 0 on the same path is not the env's start.
        other = TimeOptimal(path=planner.path, start_qpos_rad=planner.spline(-2.0), start_phase_rad=0.0)
        assert not planner_follows_env(other, env.unwrapped)
    finally:
        env.close()
    assert planner.start_phase_rad == pytest.approx(2.0, abs=1e-15)


def test_planner_arguments_are_checked() -> None:
    with pytest.raises(NmGymError, match="start_qpos_rad"):
        TimeOptimal(path=TimeOptimal().path)
    with pytest.raises(NmGymError, match="need the path"):
        TimeOptimal(start_phase_rad=1.0)
    with pytest.raises(NmGymError, match="TipPath"):
        TimeOptimal(path="circle", start_qpos_rad=[0.0] * 6)  # type: ignore[arg-type]
