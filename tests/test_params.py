"""The env's parameters object: fields = the env's arguments, kinds, validation, derived facts."""

from __future__ import annotations

import dataclasses
import inspect
import json

import mujoco
import numpy as np
import pytest

from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.model import JOINT_SPEED_LIMITS_RAD_S, JOINT_TORQUE_LIMITS_NM, limits_of
from nm_gym.params import (
    DEFAULT_SERVO_BANDWIDTH_HZ,
    DEFAULT_SERVO_PHYSICS_DT_S,
    DEFAULT_TORQUE_PD_FREQUENCY_HZ,
    DEFAULT_TORQUE_PHYSICS_DT_S,
    DYNAMICS_MODES,
    KINDS,
    RK4_REAL_STABILITY_LIMIT,
    EnvParams,
    actions_to_rates,
    rates_to_actions,
)


def test_fields_are_the_env_arguments_with_the_same_defaults() -> None:
    params = inspect.signature(PA10CircleTrackingEnv.__init__).parameters
    names = [n for n in params if n != "self"]
    assert list(EnvParams.field_names()) == names
    defaults = EnvParams().to_kwargs()
    for name in names:
        d = params[name].default
        assert defaults[name] == (list(d) if isinstance(d, tuple) else d), name


def test_every_field_has_a_kind_and_the_kinds_partition_the_fields() -> None:
    for f in dataclasses.fields(EnvParams):
        assert f.metadata.get("kind") in KINDS, f.name
    together = [n for k in KINDS for n in EnvParams.fields_of_kind(k)]
    assert sorted(together) == sorted(EnvParams.field_names())
    assert set(EnvParams.fields_of_kind("action")) == {"max_path_rate", "signed_rate", "max_nm_gain"}
    assert {"radius", "kp", "gravity", "n_substeps", "initial_qpos_deg"} <= set(EnvParams.fields_of_kind("physics"))
    assert {"path_shape", "ellipse_ratio", "singular_distance_m", "start_phase_rad"} <= set(EnvParams.fields_of_kind("physics"))
    assert "limit_mode" in EnvParams.fields_of_kind("limits")
    with pytest.raises(NmGymError, match="kind"):
        EnvParams.fields_of_kind("dynamics")


def test_from_kwargs_rejects_unknown_names_listing_the_known_ones() -> None:
    with pytest.raises(NmGymError, match="raduis") as exc:
        EnvParams.from_kwargs({"raduis": 0.1})
    assert "radius" in str(exc.value)


def test_to_kwargs_is_json_and_round_trips() -> None:
    p = EnvParams(radius=0.15, joint_speed_limits=[1.0] * 7, initial_qpos_deg=np.array([10, -30, 0, 70, 10, -40, -10]))
    kwargs = json.loads(json.dumps(p.to_kwargs()))
    assert EnvParams.from_kwargs(kwargs) == p
    assert p.initial_qpos_deg == (10.0, -30.0, 0.0, 70.0, 10.0, -40.0, -10.0)
    assert all(type(v) is float for v in p.initial_qpos_deg)


def test_changed_lists_only_non_defaults() -> None:
    assert EnvParams().changed() == {}
    assert EnvParams(kp=10, gravity=True).changed() == {"kp": 10.0, "gravity": True}


def test_replace_validates() -> None:
    p = EnvParams().replace(radius=0.1)
    assert p.radius == 0.1 and p.duration == EnvParams().duration
    with pytest.raises(NmGymError, match="radius"):
        EnvParams().replace(radius=-1.0)


def test_physics_kwargs_are_the_physics_and_action_fields() -> None:
    p = EnvParams(radius=0.1, w_work=3.0, joint_speed_limits=None, signed_rate=True)
    got = p.physics_kwargs()
    assert set(got) == set(EnvParams.fields_of_kind("physics")) | set(EnvParams.fields_of_kind("action"))
    assert got["radius"] == 0.1 and got["signed_rate"] is True and "w_work" not in got


def test_derived_facts() -> None:
    p = EnvParams()
    assert p.max_steps == 1200
    np.testing.assert_array_equal(p.joint_speed_limits_rad_s, limits_of(JOINT_SPEED_LIMITS_RAD_S))
    np.testing.assert_array_equal(p.joint_torque_limits_nm, limits_of(JOINT_TORQUE_LIMITS_NM))
    assert p.joint_speed_limits_rad_s.shape == (6,)
    assert EnvParams(joint_torque_limits=None).joint_torque_limits_nm is None
    np.testing.assert_array_equal(EnvParams(joint_speed_limits=2).joint_speed_limits_rad_s, np.full(6, 2.0))
    seven = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]  # S3's (3.0) is dropped
    np.testing.assert_array_equal(EnvParams(joint_speed_limits=seven).joint_speed_limits_rad_s, [1, 2, 4, 5, 6, 7])
    assert p.max_distance_bound_m == pytest.approx(0.2 * 4.0 * 45.0)
    assert EnvParams(ramp=False).max_distance_bound_m == pytest.approx(0.2 * 4.0 * 60.0)
    assert EnvParams(path_shape="ellipse", ellipse_ratio=1.3).max_distance_bound_m == pytest.approx(1.3 * 0.2 * 4.0 * 45.0)
    assert EnvParams(path_shape="ellipse", ellipse_ratio=0.7).max_distance_bound_m == pytest.approx(0.2 * 4.0 * 45.0)


def test_no_episode_travels_farther_than_the_distance_bound() -> None:
    """Full rate for a whole short episode ends within (and near) max_distance_bound_m."""
    env = PA10CircleTrackingEnv(duration=2.0, ramp_time=0.5, radius=0.1, max_path_rate=1.0, joint_speed_limits=None,
                                joint_torque_limits=None)
    env.reset(seed=0)
    while True:
        _, _, terminated, _, info = env.step(np.array([1.0], dtype=np.float32))
        if terminated:
            break
    assert not info["singular"]
    bound = env.params.max_distance_bound_m
    # The command blends from 0 to full rate over the first step: a little short of the bound.
    assert bound - 0.1 * 1.0 * 0.05 <= info["distance_m"] <= bound + 1e-9


@pytest.mark.parametrize("signed", [False, True])
def test_rate_action_mapping_round_trips_and_matches_the_env(signed: bool) -> None:
    actions = np.linspace(-1.0, 1.0, 11)
    rates = actions_to_rates(actions, 4.0, signed)
    np.testing.assert_allclose(rates_to_actions(rates, 4.0, signed), actions, atol=1e-15)
    assert rates[0] == (-4.0 if signed else 0.0) and rates[-1] == 4.0
    env = PA10CircleTrackingEnv(signed_rate=signed, duration=1.0, ramp_time=0.25)
    for a, r in zip(actions, rates):
        assert env.action_to_rate(np.array([a], dtype=np.float32)) == pytest.approx(r, abs=1e-6)
    np.testing.assert_array_equal(actions_to_rates([5.0, -5.0], 4.0, signed), [4.0, -4.0 if signed else 0.0])


def test_env_reads_its_settings_from_params() -> None:
    env = PA10CircleTrackingEnv(radius=0.15, kp=12.0, gravity=True)
    assert env.params == EnvParams(radius=0.15, kp=12.0, gravity=True)
    assert (env.params.radius, env.params.kp, env.params.gravity) == (0.15, 12.0, True)
    again = PA10CircleTrackingEnv.from_params(env.params)
    assert again.params == env.params and again.params.radius == 0.15
    assert not again.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    assert PA10CircleTrackingEnv().model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY
    with pytest.raises(NmGymError, match="params"):
        PA10CircleTrackingEnv.from_params({"radius": 0.1})  # type: ignore[arg-type]


# -- strict validation ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("radius", "0.2"),
        ("radius", True),
        ("radius", float("nan")),
        ("radius", 0.0),
        ("duration", None),
        ("kp", -1.0),
        ("gravity", "false"),
        ("gravity", 1),
        ("ramp", "yes"),
        ("signed_rate", 0),
        ("position_limits", None),
        ("n_substeps", 0),
        ("n_substeps", 2.0),
        ("n_substeps", True),
        ("n_substeps", 100_000),
        ("width", 0),
        ("height", 9000),
        ("width", "640"),
        ("w_work", "0.1"),
        ("w_speed", float("inf")),
        ("joint_speed_limits", "ur5"),
        ("joint_speed_limits", -1.0),
        ("joint_torque_limits", [1.0, 2.0]),
        ("joint_torque_limits", ["1"] * 7),
        ("initial_qpos_deg", "15 -37 0 80 15 -45 -15"),
        ("initial_qpos_deg", [0.0] * 6),
        ("initial_qpos_deg", [15.0, -37.0, 5.0, 80.0, 15.0, -45.0, -15.0]),
        ("initial_qpos_noise_deg", 1e3),
        ("max_tracking_error_m", 0.0),
        ("max_tracking_error_m", "0.01"),
        ("render_mode", "human"),
        ("singular_joint_speed", 0.0),
        ("singular_joint_speed", 1e-291),
        ("w_torque", 2e306),
    ],
)
def test_bad_values_raise_naming_the_argument(name: str, value: object) -> None:
    with pytest.raises(NmGymError, match=name):
        EnvParams(**{name: value})
    with pytest.raises(NmGymError, match=name):
        PA10CircleTrackingEnv(**{name: value})


def test_per_joint_limits_accept_arrays_and_numpy_scalars() -> None:
    assert EnvParams(joint_speed_limits=np.full(7, 2.0)).joint_speed_limits == (2.0,) * 7
    assert EnvParams(joint_torque_limits=np.float32(3.0)).joint_torque_limits == 3.0
    assert EnvParams(joint_torque_limits=np.array(3.0)).joint_torque_limits == 3.0
    with pytest.raises(NmGymError, match="joint_speed_limits"):
        EnvParams(joint_speed_limits=np.full(7, -2.0))


def test_numpy_scalars_and_bools_are_accepted() -> None:
    p = EnvParams(radius=np.float32(0.2), n_substeps=np.int64(2), gravity=np.bool_(True), width=np.int32(64))
    assert type(p.radius) is float and type(p.n_substeps) is int and p.gravity is True and type(p.width) is int


def test_kp_beyond_the_integrators_stability_interval_names_the_smallest_n_substeps() -> None:
    # kp * h = 3.0 > 2.785 at one substep; 60 * 0.05 / 2 = 1.5 is inside.
    with pytest.raises(NmGymError, match=r"kp.*control_dt.*n_substeps.*n_substeps >= 2"):
        EnvParams(kp=60.0)
    assert EnvParams(kp=60.0, n_substeps=2).kp == 60.0
    with pytest.raises(NmGymError, match="n_substeps >= 36"):
        EnvParams(kp=2000.0)
    assert EnvParams(kp=2000.0, n_substeps=36).n_substeps == 36
    kp_edge = RK4_REAL_STABILITY_LIMIT / 0.05
    assert EnvParams(kp=kp_edge * 0.999).kp < kp_edge


def test_the_stability_limit_is_the_rk4_polynomials() -> None:
    """|1 + z + z^2/2 + z^3/6 + z^4/24| crosses 1 at z = -2.785...: inside below it, outside above it."""
    r = lambda z: abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)  # noqa: E731
    assert r(-RK4_REAL_STABILITY_LIMIT) <= 1.0 < r(-RK4_REAL_STABILITY_LIMIT - 0.001)


@pytest.mark.parametrize("value", ["0.5", True, np.bool_(False), None, [0.5], np.array([0.5]), 1j, float("nan")])
def test_check_finite_refuses_what_is_not_one_real_number(value: object) -> None:
    from nm_gym.errors import check_finite

    with pytest.raises(NmGymError, match="gain_x"):
        check_finite("gain_x", value)


@pytest.mark.parametrize("value", [0.5, 2, np.float32(0.5), np.int64(3), np.array(0.25)])
def test_check_finite_accepts_real_numbers(value: object) -> None:
    from nm_gym.errors import check_finite

    assert check_finite("gain_x", value) == float(value)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"singular_distance_m": -1e-9}, "singular_distance_m"),
        ({"singular_distance_m": True}, "singular_distance_m"),
        ({"singular_distance_m": "0.01"}, "singular_distance_m"),
        ({"start_phase_rad": 6.3}, "start_phase_rad"),
        ({"start_phase_rad": None}, "start_phase_rad"),
        ({"path_shape": None}, "path_shape"),
        ({"path_shape": "ellipse", "ellipse_ratio": 10.5}, "ellipse_ratio"),
        ({"limit_mode": ["cost"]}, "limit_mode"),
    ],
)
def test_path_and_limit_arguments_are_validated_by_name(kwargs: dict, needle: str) -> None:
    with pytest.raises(NmGymError, match=needle):
        EnvParams(**kwargs)


def test_path_arguments_are_normalised() -> None:
    p = EnvParams(singular_distance_m=np.float32(0.25), start_phase_rad=np.int64(-2), path_shape="ellipse", ellipse_ratio=2)
    assert type(p.singular_distance_m) is float and p.singular_distance_m == 0.25
    assert type(p.start_phase_rad) is float and p.start_phase_rad == -2.0 and type(p.ellipse_ratio) is float
    assert EnvParams(singular_distance_m=0).singular_distance_m == 0.0
    assert EnvParams().singular_distance_m is None and EnvParams(limit_mode="cost").limit_mode == "cost"


# -- the physics modes' settings ----------------------------------------------------------------------
def test_the_physics_fields_are_physics_settings_with_the_kinematic_mode_as_default() -> None:
    physics = set(EnvParams.fields_of_kind("physics"))
    new = {"dynamics", "physics_dt", "servo_bandwidth_hz", "torque_pd_frequency_hz", "model_error", "model_error_seed"}
    assert new <= physics
    default = EnvParams()
    assert default.dynamics == "kinematic" and DYNAMICS_MODES == ("kinematic", "velocity_servo", "computed_torque")
    assert default.physics_dt is None and default.model_error == 0.0
    assert default.servo_bandwidth_hz == DEFAULT_SERVO_BANDWIDTH_HZ == 50.0
    assert default.torque_pd_frequency_hz == DEFAULT_TORQUE_PD_FREQUENCY_HZ == 10.0
    # A reference run of the same motion needs them (physics_kwargs), and the kinematic defaults change nothing else.
    assert new <= set(default.physics_kwargs())
    assert EnvParams(dynamics="kinematic", servo_bandwidth_hz=20.0).changed() == {"servo_bandwidth_hz": 20.0}


def test_the_physics_step_defaults_per_mode_and_divides_the_control_step() -> None:
    servo, torque = EnvParams(dynamics="velocity_servo"), EnvParams(dynamics="computed_torque")
    assert servo.physics_step_s == DEFAULT_SERVO_PHYSICS_DT_S == 0.01 and servo.physics_steps == 5
    assert torque.physics_step_s == DEFAULT_TORQUE_PHYSICS_DT_S == 0.001 and torque.physics_steps == 50
    assert EnvParams(dynamics="velocity_servo", physics_dt=0.002).physics_steps == 25
    assert EnvParams(dynamics="computed_torque", control_dt=0.02, duration=60.0).physics_steps == 20
    # The kinematic mode ignores the physics settings (as the DLS settings are ignored by the exact loop).
    EnvParams(physics_dt=0.003)
    with pytest.raises(NmGymError, match=r"whole number of physics_dt \(0\.003 s\)"):
        EnvParams(dynamics="velocity_servo", physics_dt=0.003)
    with pytest.raises(NmGymError, match="exceeds 10000"):
        EnvParams(dynamics="velocity_servo", physics_dt=1e-5, control_dt=0.2, n_substeps=2)
