"""The Gymnasium environment: API conformance, spec vs code, study figures, bad input."""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import pickle
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest

import nm_gym
from nm_gym import references
from nm_gym.benchmarks import DETERMINISTIC_RTOL, matched_torque_cap_nm
from nm_gym.envs.circle_tracking import LIMIT_FLAGS, OBS_INDEX, OBSERVATION_FIELDS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError, UnreachablePathError
from nm_gym.path import joint_path

CS1_RATE_RAD_S = 0.279
METRIC_KEYS = (
    "distance_m",
    "peak_joint_speed_rad_s",
    "peak_joint_torque_nm",
    "work_j",
    "max_tracking_error_m",
    "min_abs_det_j",
)


def run_constant(env: gym.Env, rate_rad_s: float, seed: int | None = 0) -> tuple[list[np.ndarray], list[float], dict]:
    """One episode at a constant command; observations, rewards and the last info."""
    obs, info = env.reset(seed=seed)
    action = env.unwrapped.rate_to_action(rate_rad_s)
    observations, rewards = [obs], []
    while True:
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        if terminated or truncated:
            return observations, rewards, info


@pytest.fixture(scope="module")
def cs1() -> tuple[list[np.ndarray], list[float], dict]:
    return run_constant(gym.make(nm_gym.ENV_ID), CS1_RATE_RAD_S)


# -- registration and API -------------------------------------------------------------------------
def test_make_by_both_ids_and_make_vec() -> None:
    assert isinstance(gym.make("nm_gym/PA10CircleTracking-v1").unwrapped, PA10CircleTrackingEnv)
    assert isinstance(gym.make("nm_gym:nm_gym/PA10CircleTracking-v1").unwrapped, PA10CircleTrackingEnv)
    envs = gym.make_vec(nm_gym.ENV_ID, num_envs=2)
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, len(OBSERVATION_FIELDS))
    obs, reward, terminated, truncated, _ = envs.step(np.zeros((2, 1), dtype=np.float32))
    assert obs.shape == (2, len(OBSERVATION_FIELDS)) and reward.shape == (2,)
    assert not terminated.any() and not truncated.any()
    envs.close()


def test_gymnasium_check_env_without_warnings() -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(PA10CircleTrackingEnv(), skip_render_check=True)


def test_sb3_check_env_without_warnings() -> None:
    env_checker = pytest.importorskip("stable_baselines3.common.env_checker")  # the train extra

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env_checker.check_env(PA10CircleTrackingEnv(), warn=True)


def test_documented_spaces_and_defaults_match_the_code() -> None:
    env = PA10CircleTrackingEnv()
    doc = inspect.getdoc(PA10CircleTrackingEnv) or ""
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
    assert env.observation_space.shape == (len(OBSERVATION_FIELDS),)
    assert f"Box(-high, high, ({len(OBSERVATION_FIELDS)},), float32)" in doc
    # The observation table lists every index once, in order.
    rows = re.findall(r"^\| ([\d, -]+) \|", doc, flags=re.MULTILINE)
    indices: list[int] = []
    for row in rows:
        for part in row.split(","):
            lo, _, hi = part.strip().partition("-")
            indices.extend(range(int(lo), int(hi or lo) + 1))
    assert indices == list(range(len(OBSERVATION_FIELDS)))
    # Every keyword argument has a row in the Arguments table, with the code's default.
    args_section = doc.split("## Arguments", 1)[1].split("\n## ", 1)[0]
    table = {m[0]: m[1].strip() for m in re.findall(r"^\| (\w+) \| ([^|]*)\|", args_section, flags=re.MULTILINE)}
    params = inspect.signature(PA10CircleTrackingEnv).parameters
    assert set(table) - {"argument"} == set(params)
    for name, param in params.items():
        default = param.default
        if name == "initial_qpos_deg":
            assert json.loads(table[name]) == list(default)
        elif isinstance(default, (bool, str)) or default is None:
            assert table[name] == str(default), name
        else:
            assert float(table[name]) == default, name
    assert np.allclose(env.params.initial_qpos_deg, [15, -37, 0, 80, 15, -45, -15])


def test_documented_kinds_and_bounds_match_the_code() -> None:
    from nm_gym import params as P
    from nm_gym import tracking as T

    doc = inspect.getdoc(PA10CircleTrackingEnv) or ""
    args_section = doc.split("## Arguments", 1)[1].split("\n## ", 1)[0]
    kinds = {m[0]: m[1] for m in re.findall(r"^\| (\w+) \| [^|]*\|[^|]*\| (\w+) \|", args_section, flags=re.MULTILINE)}
    kinds.pop("argument", None)
    assert kinds == {f.name: f.metadata["kind"] for f in dataclasses.fields(P.EnvParams)}
    rows = {m[0]: m[1] for m in re.findall(r"^\| (\w+) \|.*\| ([^|]*) \|$", args_section, flags=re.MULTILINE)}
    assert f"below {P.RK4_REAL_STABILITY_LIMIT}" in rows["kp"]
    assert f"at most {P.MAX_INITIAL_QPOS_NOISE_DEG:g}" in rows["initial_qpos_noise_deg"]
    assert f"1 to {P.MAX_N_SUBSTEPS}" in rows["n_substeps"]
    assert f"1 to {P.MAX_RENDER_SIZE_PX}" in rows["width"] and f"1 to {P.MAX_RENDER_SIZE_PX}" in rows["height"]
    assert f"({nm_gym.envs.circle_tracking.MAX_START_DRAWS})" in doc
    assert f"error estimate above {T.STEP_ERROR_LIMIT_RAD:g} rad" in doc
    assert T.STEP_DISPLACEMENT_FACTOR == 2.0 and "farther\nthan twice" in doc
    for flag in LIMIT_FLAGS:
        assert f"``{flag}``" in doc.split("## Episode end", 1)[1].split("\n## ", 1)[0], flag


# -- determinism and pickling ---------------------------------------------------------------------
def test_same_seed_same_episode_and_seed_matters() -> None:
    kwargs = {"initial_qpos_noise_deg": 1.0, "duration": 5.0, "ramp_time": 1.0}

    def episode(seed: int) -> np.ndarray:
        env = PA10CircleTrackingEnv(**kwargs)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for k in range(100):
            obs, *_ = env.step(np.array([-0.85 + 0.05 * math.sin(0.1 * k)], dtype=np.float32))
            out.append(obs)
        return np.array(out)

    a, b, c = episode(3), episode(3), episode(4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_pickle_round_trip_mid_episode() -> None:
    env = PA10CircleTrackingEnv()
    env.reset(seed=0)
    action = env.rate_to_action(0.5)
    for _ in range(50):
        env.step(action)
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(50):
        o1, r1, *_ = env.step(action)
        o2, r2, *_ = clone.step(action)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


# -- reward -----------------------------------------------------------------------------------------
def test_reward_terms_sum_to_reward_and_episode_sum_is_the_formula() -> None:
    w = {"w_distance": 1.3, "w_torque": 0.7, "w_work": 0.2, "w_speed": 0.5}
    env = PA10CircleTrackingEnv(duration=10.0, ramp_time=2.0, **w)
    env.reset(seed=0)
    total = 0.0
    terms = ("reward_distance", "reward_torque", "reward_work", "reward_speed", "reward_violation")
    for k in range(200):
        _, reward, terminated, _, info = env.step(np.array([-0.8 + 0.1 * math.sin(0.2 * k)], dtype=np.float32))
        assert reward == pytest.approx(sum(info[t] for t in terms), abs=1e-12)
        total += reward
        if terminated:
            break
    assert terminated and not any(info[f] for f in LIMIT_FLAGS)
    formula = (
        w["w_distance"] * info["distance_m"]
        - w["w_torque"] * info["peak_joint_torque_nm"]
        - w["w_work"] * info["work_j"]
        - w["w_speed"] * info["peak_joint_speed_rad_s"]
    )
    assert total == pytest.approx(formula, rel=1e-9)


# -- the study's CS-1 ---------------------------------------------------------------------------------
def test_cs1_distance_and_peak_joint_speed(cs1) -> None:
    _, _, info = cs1
    assert info["distance_m"] == pytest.approx(2.51, rel=0.005)
    assert info["peak_joint_speed_rad_s"] == pytest.approx(0.80, rel=0.03)
    assert info["peak_joint_speed_joint"] == "S1"
    for key in METRIC_KEYS:
        assert math.isfinite(info[key])


def test_cs1_observations_stay_in_the_space(cs1) -> None:
    observations, rewards, info = cs1
    space = gym.make(nm_gym.ENV_ID).observation_space
    assert len(observations) == 1201
    assert all(space.contains(o) for o in observations)
    last = observations[-1]
    assert last[OBS_INDEX["time_left_fraction"]] == pytest.approx(0.0, abs=1e-6)
    assert last[OBS_INDEX["peak_joint_torque"]] == pytest.approx(info["peak_joint_torque_nm"], rel=1e-6)
    assert all(math.isfinite(r) for r in rewards)


def test_default_step_is_within_one_percent_of_a_1khz_inner_rate(cs1) -> None:
    _, _, coarse = cs1
    _, _, fine = run_constant(gym.make(nm_gym.ENV_ID, n_substeps=50), CS1_RATE_RAD_S)  # 0.05 s / 50 = 1 ms
    for key in ("distance_m", "peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j"):
        assert coarse[key] == pytest.approx(fine[key], rel=0.01), key


# -- actions -------------------------------------------------------------------------------------------
def test_nan_action_raises_and_out_of_range_is_clipped() -> None:
    env = PA10CircleTrackingEnv(duration=1.0, ramp_time=0.0)
    env.reset(seed=0)
    with pytest.raises(NmGymError, match="NaN"):
        env.step(np.array([np.nan], dtype=np.float32))
    assert env.action_to_rate(np.array([5.0])) == env.action_to_rate(np.array([1.0])) == env.params.max_path_rate
    assert env.action_to_rate(np.array([-7.0])) == 0.0
    signed = PA10CircleTrackingEnv(signed_rate=True)
    assert signed.action_to_rate(np.array([-1.0])) == -signed.params.max_path_rate
    with pytest.raises(NmGymError, match="one number"):
        env.step(np.zeros(2, dtype=np.float32))


def test_step_after_the_end_raises() -> None:
    env = PA10CircleTrackingEnv(duration=0.1, ramp=False)
    env.reset(seed=0)
    slow = env.rate_to_action(0.1)
    _, _, terminated, _, _ = env.step(slow)
    assert not terminated
    _, _, terminated, _, info = env.step(slow)
    assert terminated and all(k in info for k in METRIC_KEYS) and not any(info[f] for f in LIMIT_FLAGS)
    with pytest.raises(NmGymError, match="reset"):
        env.step(slow)


# -- limits and singularities -------------------------------------------------------------------------
def test_speed_and_torque_limits_terminate_with_a_flag() -> None:
    env = PA10CircleTrackingEnv(ramp=False)
    env.reset(seed=0)
    _, _, terminated, _, info = env.step(env.rate_to_action(4.0))
    steps = 1
    while not terminated:
        _, _, terminated, _, info = env.step(env.rate_to_action(4.0))
        steps += 1
    assert info["joint_speed_limit"] and steps < env.params.max_steps
    env = PA10CircleTrackingEnv(joint_torque_limits=0.05, joint_speed_limits=None)
    _, _, info = run_constant(env, CS1_RATE_RAD_S)
    assert info["joint_torque_limit"] and not info["joint_speed_limit"]
    assert info["peak_joint_torque_nm"] > 0.05


def _pose_with_wrist_near_axis(distance_m: float) -> list[float]:
    """The study's pose with E1 changed so the wrist centre is ``distance_m`` from the S1 axis."""
    from scipy.optimize import brentq

    from nm_gym.kinematics import PA10Kinematics
    from nm_gym.model import load_model

    kin = PA10Kinematics(load_model())
    q = np.deg2rad([15.0, -37.0, 80.0, 15.0, -45.0, -15.0])
    kin.set_qpos(q)
    towards = kin.wrist_centre[:2] / np.linalg.norm(kin.wrist_centre[:2])

    def signed_offset(e1: float) -> float:
        kin.set_qpos(np.array([q[0], q[1], e1, *q[3:]]))
        return float(kin.wrist_centre[:2] @ towards) - distance_m

    e1 = brentq(signed_offset, np.deg2rad(60.0), q[2], xtol=1e-14)
    return [15.0, -37.0, 0.0, float(np.rad2deg(e1)), 15.0, -45.0, -15.0]


def test_constant_speed_through_a_near_singular_start_terminates_as_singular() -> None:
    pose = _pose_with_wrist_near_axis(1e-3)
    env = PA10CircleTrackingEnv(initial_qpos_deg=pose, ramp=False, joint_speed_limits=None, duration=5.0)
    obs, _ = env.reset(seed=0)
    assert abs(obs[OBS_INDEX["det_j_scaled"]]) < 0.05 * abs(PA10CircleTrackingEnv().reset(seed=0)[0][OBS_INDEX["det_j_scaled"]])
    terminated = False
    while not terminated:
        obs, reward, terminated, _, info = env.step(env.rate_to_action(1.0))
        assert np.all(np.isfinite(obs)) and math.isfinite(reward)
        assert all(math.isfinite(v) for k, v in info.items() if isinstance(v, float))
    assert info["singular"] and info["time_s"] < 1.0


def test_natural_motion_on_the_same_start_stays_bounded() -> None:
    pose = _pose_with_wrist_near_axis(1e-3)
    env = PA10CircleTrackingEnv(initial_qpos_deg=pose, ramp=False, joint_speed_limits=None, duration=5.0)
    obs, _ = env.reset(seed=0)
    b = 30.0  # (rad/s)/m^3
    terminated = False
    while not terminated:
        rate = b * float(obs[OBS_INDEX["det_j_scaled"]]) * nm_gym.envs.circle_tracking.DET_J_SCALE_M3
        obs, _, terminated, _, info = env.step(env.rate_to_action(rate))
    assert not info["singular"] and info["time_s"] == pytest.approx(5.0)
    assert info["distance_m"] > 0.0 and info["peak_joint_speed_rad_s"] < 5.0


# -- bad input --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "exc", "needle"),
    [
        ({"radius": -0.2}, NmGymError, "-0.2"),
        ({"radius": float("nan")}, NmGymError, "nan"),
        ({"radius": 2.0}, NmGymError, "radius must lie in"),  # past the physical bound: refused before any IK
        ({"radius": 1e20}, NmGymError, "radius must lie in"),
        ({"radius": 1.0}, UnreachablePathError, "1.0"),
        ({"joint_torque_limits": 2e6}, NmGymError, "joint_torque_limits"),
        ({"joint_torque_limits": 5e-324}, NmGymError, "joint_torque_limits"),
        ({"initial_qpos_deg": [15, -37, 0, 80, 15, -45]}, NmGymError, "7 angles"),
        ({"initial_qpos_deg": [15, -37, 0, 80, float("nan"), -45, -15]}, NmGymError, "nan"),
        ({"initial_qpos_deg": [15, -37, 10, 80, 15, -45, -15]}, NmGymError, "S3"),
        ({"initial_qpos_deg": [15, -137, 0, 80, 15, -45, -15]}, NmGymError, "limits"),
        ({"duration": 0.0}, NmGymError, "0.0"),
        ({"duration": 10.0, "ramp_time": 6.0}, NmGymError, "ramp_time"),
        ({"control_dt": 0.07}, NmGymError, "whole number"),
        ({"kp": -1.0}, NmGymError, "kp"),
        ({"n_substeps": 0}, NmGymError, "n_substeps"),
        ({"max_path_rate": 0.0}, NmGymError, "max_path_rate"),
        ({"joint_torque_limits": [1.0, 2.0]}, NmGymError, "joint_torque_limits"),
        ({"joint_speed_limits": "fast"}, NmGymError, "fast"),
        ({"w_torque": float("inf")}, NmGymError, "w_torque"),
        ({"render_mode": "human"}, NmGymError, "human"),
        ({"limit_mode": "soft"}, NmGymError, "soft"),
        ({"path_shape": "square"}, NmGymError, "square"),
        ({"path_shape": "ellipse", "ellipse_ratio": 0.05}, NmGymError, "0.05"),
        ({"ellipse_ratio": 1.2}, NmGymError, "ellipse_ratio"),
        ({"path_shape": "ellipse", "ellipse_ratio": 8.0}, NmGymError, "semi-axis"),
        ({"path_shape": "ellipse", "ellipse_ratio": 6.0}, UnreachablePathError, "ellipse"),
        ({"singular_distance_m": -0.01}, NmGymError, "-0.01"),
        ({"singular_distance_m": 0.6}, UnreachablePathError, "singular_distance_m=0.6"),
        ({"singular_distance_m": 0.0}, NmGymError, "singular"),  # the start would be P itself
        ({"start_phase_rad": 7.0}, NmGymError, "start_phase_rad"),
        ({"start_phase_rad": float("nan")}, NmGymError, "start_phase_rad"),
    ],
)
def test_invalid_arguments_raise_a_clear_error(kwargs: dict, exc: type, needle: str) -> None:
    with pytest.raises(exc, match=re.escape(needle)):
        PA10CircleTrackingEnv(**kwargs)


@pytest.mark.parametrize("dynamics", ["kinematic", "velocity_servo"])
@pytest.mark.parametrize("change", [{"radius": 1.0}, {"singular_distance_m": 0.6}])
def test_a_refused_configure_leaves_the_env_and_its_episode_as_they_were(dynamics: str, change: dict) -> None:
    """configure() refuses a path the arm cannot follow after its checks moved the arm: the episode goes on bit for bit."""
    kwargs = {"duration": 3.0, "ramp": False, "dynamics": dynamics}
    env, twin = PA10CircleTrackingEnv(**kwargs), PA10CircleTrackingEnv(**kwargs)
    action = np.array([-0.95], dtype=np.float32)  # a slow constant rate: the episode runs to its end
    for e in (env, twin):
        e.reset(seed=0)
        for _ in range(10):
            e.step(action)
    params = env.params
    with pytest.raises(UnreachablePathError):
        env.configure(params.replace(**change))
    assert env.params is params
    while True:
        obs, reward, terminated, truncated, info = env.step(action)
        obs_t, reward_t, terminated_t, truncated_t, info_t = twin.step(action)
        assert obs.tobytes() == obs_t.tobytes() and reward == reward_t and (terminated, truncated) == (terminated_t, truncated_t)
        assert info["distance_m"] == info_t["distance_m"] and info["peak_joint_torque_nm"] == info_t["peak_joint_torque_nm"]
        if terminated or truncated:
            break


# Rendering tests (the only ones that need an OpenGL backend) are in tests/test_render.py.
def test_documented_info_keys_match_the_code() -> None:
    doc = inspect.getdoc(PA10CircleTrackingEnv) or ""
    section = doc.split("## Info", 1)[1].split("\n## ", 1)[0]
    documented = set(re.findall(r"``(reward_\w+)``", section.split("| key |")[0]))
    for row in re.findall(r"^\| ([\w, ]+) \|", section, flags=re.MULTILINE):
        documented.update(k.strip() for k in row.split(",") if k.strip() != "key")
    env = PA10CircleTrackingEnv(duration=1.0, ramp=False)
    _, reset_info = env.reset(seed=0)
    _, _, _, _, step_info = env.step(env.rate_to_action(0.1))
    assert set(step_info) == documented
    assert set(reset_info) == documented - {k for k in documented if k.startswith("reward_")}


# -- limits, inputs and starts ---------------------------------------------------------------------
def test_losing_the_path_ends_the_episode_with_its_own_flag() -> None:
    # CS-1's tip stays within 1.1e-7 m of the path; a 2e-8 m bound is passed early.
    env = PA10CircleTrackingEnv(max_tracking_error_m=2e-8)
    _, _, info = run_constant(env, CS1_RATE_RAD_S)
    assert info["tracking_error_limit"] and not any(info[f] for f in LIMIT_FLAGS if f != "tracking_error_limit")
    assert info["max_tracking_error_m"] > 2e-8 and info["time_s"] < 60.0
    _, _, info = run_constant(PA10CircleTrackingEnv(duration=5.0, ramp_time=1.0, max_tracking_error_m=None), CS1_RATE_RAD_S)
    assert not info["tracking_error_limit"] and info["time_s"] == pytest.approx(5.0)


def test_default_tracking_error_bound_is_documented_and_far_from_cs1(cs1) -> None:
    assert PA10CircleTrackingEnv().params.max_tracking_error_m == 0.01
    assert cs1[2]["max_tracking_error_m"] < 1e-3 * 0.01


def test_an_unstable_gain_is_refused_at_construction_naming_n_substeps() -> None:
    with pytest.raises(NmGymError, match=r"kp.*control_dt.*n_substeps >= 2"):
        PA10CircleTrackingEnv(kp=60.0)
    with pytest.raises(NmGymError, match=r"n_substeps >= 2"):
        PA10CircleTrackingEnv(kp=100.0)
    _, _, info = run_constant(PA10CircleTrackingEnv(kp=60.0, n_substeps=4), CS1_RATE_RAD_S)
    assert not any(info[f] for f in LIMIT_FLAGS) and info["time_s"] == pytest.approx(60.0)
    assert info["max_tracking_error_m"] < 1e-8


@pytest.mark.parametrize("action", ["0.5", "abc", b"1", ["0.5"], [[0.1, 0.2]], None, {"a": 1}, np.array(["1"])])
def test_non_numeric_actions_are_rejected_naming_action(action: object) -> None:
    env = PA10CircleTrackingEnv(duration=1.0, ramp_time=0.25)
    env.reset(seed=0)
    with pytest.raises(NmGymError, match="action"):
        env.step(action)


@pytest.mark.parametrize("action", [0.5, np.float64(0.5), [0.5], np.array([0.5]), np.array([[0.5]], dtype=np.float32), 1])
def test_numeric_actions_of_any_shape_with_one_element_are_accepted(action: object) -> None:
    env = PA10CircleTrackingEnv(duration=1.0, ramp_time=0.25)
    env.reset(seed=0)
    env.step(action)
    assert env.tracker.time_s == pytest.approx(0.05)
    assert env._command == pytest.approx(env.action_to_rate(np.array([float(np.asarray(action).reshape(-1)[0])], dtype=np.float32)))


def test_noisy_starts_are_checked_like_the_nominal_one() -> None:
    env = PA10CircleTrackingEnv(initial_qpos_noise_deg=10.0, duration=1.0, ramp_time=0.25)
    nominal_sign = np.sign(PA10CircleTrackingEnv().reset(seed=0)[1]["det_j"])
    lo, hi = env.joint_range_rad[:, 0], env.joint_range_rad[:, 1]
    starts = []
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        q = obs[:6].astype(np.float64)
        assert np.all(q >= lo) and np.all(q <= hi)
        assert np.sign(info["det_j"]) == nominal_sign
        starts.append(q)
    assert np.ptp(np.array(starts), axis=0).min() > np.deg2rad(2.0)  # the noise is there
    # Seed 16 drew a start with det J of the other sign; it is redrawn.
    obs, info = env.reset(seed=16)
    assert np.sign(info["det_j"]) == nominal_sign


class _CountingRng:
    """A generator that counts its uniform draws."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng, self.draws = rng, 0

    def uniform(self, *args, **kwargs):
        self.draws += 1
        return self.rng.uniform(*args, **kwargs)


def test_a_noisy_start_that_never_passes_raises_after_bounded_draws() -> None:
    env = PA10CircleTrackingEnv(initial_qpos_noise_deg=1.0)
    env._det_sign0 = -env._det_sign0  # no draw can have the "nominal" sign now
    env.np_random = counting = _CountingRng(np.random.default_rng(0))  # type: ignore[assignment]
    with pytest.raises(NmGymError, match=r"initial_qpos_noise_deg.*det J"):
        env.reset()
    assert counting.draws == nm_gym.envs.circle_tracking.MAX_START_DRAWS


def _seed16_start_deg() -> list[float]:
    """The start seed 16 drew at 10 degrees of noise (S1..W2, degrees): det J of the other sign."""
    from gymnasium.utils import seeding

    rng, _ = seeding.np_random(16)
    q = np.rad2deg(PA10CircleTrackingEnv()._q0_nominal + rng.uniform(-np.deg2rad(10.0), np.deg2rad(10.0), size=6))
    return [q[0], q[1], 0.0, *q[2:]]


def test_a_joint_jump_between_samples_ends_as_singular_not_silently() -> None:
    """From this start, a 0.05 s step once moved S1 by 436 rad with both ends' rates < 50 rad/s, unflagged."""
    env = PA10CircleTrackingEnv(
        initial_qpos_deg=_seed16_start_deg(), ramp=False, joint_speed_limits=None, joint_torque_limits=None,
        position_limits=False, max_tracking_error_m=None, duration=10.0,
    )
    obs, _ = env.reset(seed=0)
    for _ in range(env.params.max_steps):
        prev = obs
        obs, _, terminated, _, info = env.step(np.array([0.0], dtype=np.float32))
        assert env.observation_space.contains(obs)
        assert np.abs(obs[:6] - prev[:6]).max() <= env.params.control_dt * env.params.singular_joint_speed * (1 + 1e-6)
        if terminated:
            break
    assert info["singular"]


def test_tip_position_after_a_singular_end_is_that_of_the_observed_joints() -> None:
    env = PA10CircleTrackingEnv(joint_speed_limits=None, joint_torque_limits=None, singular_joint_speed=1.5, ramp=False)
    observations, _, info = run_constant(env, 4.0)
    assert info["singular"]
    obs = observations[-1]
    env.kin.set_qpos(obs[:6].astype(np.float64))
    np.testing.assert_allclose(info["tip_position_m"], env.kin.tip_position, atol=1e-5)
    error_mm = 1000.0 * np.linalg.norm(info["tip_position_m"] - env.path.position(info["q_star_rad"]))
    assert obs[OBS_INDEX["tracking_error"]] == pytest.approx(error_mm, rel=1e-5, abs=1e-6)


# -- every observation field against its own source ------------------------------------------------
def _quintic(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return 10.0 * u**3 - 15.0 * u**4 + 6.0 * u**5


def test_every_observation_field_matches_its_independent_source() -> None:
    duration, ramp_time, dt = 3.0, 1.0, 0.05
    env = PA10CircleTrackingEnv(
        duration=duration, ramp_time=ramp_time, max_path_rate=2.0, joint_speed_limits=None, joint_torque_limits=None
    )
    obs, info = env.reset(seed=0)
    rng = np.random.default_rng(3)
    peak_speed, peak_torque_seen, work_before = 0.0, 0.0, 0.0
    for k in range(1, env.params.max_steps + 1):
        action = rng.uniform(-1.0, 1.0, size=1).astype(np.float32)
        obs, _, terminated, _, info = env.step(action)
        o = {name: float(obs[i]) for name, i in OBS_INDEX.items()}
        q = obs[:6].astype(np.float64)
        t = k * dt
        # Joint angles: forward kinematics of the observed angles is the tip in info.
        env.kin.set_qpos(q)
        np.testing.assert_allclose(env.kin.tip_position, info["tip_position_m"], atol=2e-6)
        # Rates, path phase, laps, det J: info, and det J also from the model at the observed angles.
        np.testing.assert_allclose(obs[6:12], info["joint_speed_rad_s"], rtol=1e-6, atol=1e-6)
        assert o["cos_q_star"] == pytest.approx(math.cos(info["q_star_rad"]), abs=1e-6)
        assert o["sin_q_star"] == pytest.approx(math.sin(info["q_star_rad"]), abs=1e-6)
        assert o["laps"] == pytest.approx(info["distance_m"] / env.params.radius / (2.0 * math.pi), abs=1e-6)
        det_model = float(np.linalg.det(env.kin.jacobian()))
        assert o["det_j_scaled"] == pytest.approx(det_model / 0.01, rel=1e-4)
        assert o["det_j_scaled"] == pytest.approx(info["det_j"] / 0.01, rel=1e-6)
        # Time, ramp and command: from the step count, the quintic and the action given.
        assert o["time_left_fraction"] == pytest.approx((duration - t) / duration, abs=1e-6)
        rho = _quintic(t / ramp_time) if t < duration - ramp_time else _quintic((duration - t) / ramp_time)
        assert o["ramp_factor"] == pytest.approx(rho, abs=1e-6)
        assert info["path_rate_rad_s"] == pytest.approx(rho * info["command_rad_s"], rel=1e-9, abs=1e-12)
        assert o["last_command"] == pytest.approx((float(action[0]) + 1.0) / 2.0, abs=1e-6)
        # Running figures: from the observed samples (one sample per step at n_substeps = 1).
        speeds = np.abs(info["joint_speed_rad_s"])
        peak_speed = max(peak_speed, float(speeds.max()))
        peak_torque_seen = max(peak_torque_seen, float(np.abs(info["joint_torque_nm"]).max()))
        assert o["peak_joint_speed"] == pytest.approx(peak_speed, rel=1e-6)
        assert o["peak_joint_torque"] >= peak_torque_seen * (1.0 - 1e-6)
        assert o["peak_joint_torque"] == pytest.approx(info["peak_joint_torque_nm"], rel=1e-6)
        error_mm = 1000.0 * float(np.linalg.norm(np.asarray(info["tip_position_m"]) - env.path.position(info["q_star_rad"])))
        assert o["tracking_error"] == pytest.approx(error_mm, rel=1e-4, abs=1e-7)
        # Work: info's, never decreasing (its quadrature is tested in tests/test_tracking.py).
        assert o["work"] == pytest.approx(info["work_j"], rel=1e-6)
        assert info["work_j"] >= work_before
        work_before = info["work_j"]
        if terminated:
            break
    assert k == env.params.max_steps and not any(info[f] for f in LIMIT_FLAGS)


# -- the caps as a constraint cost (limit_mode) ----------------------------------------------------
@pytest.fixture(scope="module")
def cs1_peaks(cs1) -> tuple[float, float]:
    """CS-1's peak joint torque (N m) and speed (rad/s) in this process (the caps below are set from them)."""
    _, _, info = cs1
    return info["peak_joint_torque_nm"], info["peak_joint_speed_rad_s"]


def _excess(values: np.ndarray, cap: float) -> float:
    return max(0.0, float(np.max(np.abs(values))) / cap - 1.0)


def run_with_costs(env: gym.Env, rate_rad_s: float) -> tuple[list[dict], float]:
    """One constant-command episode: every step's info and the reward sum."""
    _, info = env.reset(seed=0)
    assert info["cost"] == info["cost_torque"] == info["cost_speed"] == 0.0
    infos, total = [], 0.0
    action = env.unwrapped.rate_to_action(rate_rad_s)
    while True:
        _, reward, terminated, _, info = env.step(action)
        infos.append(info)
        total += reward
        if terminated:
            return infos, total


def test_the_default_task_is_the_shipped_references(cs1) -> None:
    """CS-1 in the default env is the run the references were computed from (another machine: within DETERMINISTIC_RTOL)."""
    _, _, info = cs1
    entry = references.entries("matched_torque")[0]
    shipped = references.load_document("matched_torque")["settings"]["cs1_peak_torque_nm"]
    assert info["peak_joint_torque_nm"] == pytest.approx(shipped, rel=DETERMINISTIC_RTOL)
    assert info["distance_m"] == pytest.approx(entry["cs"]["distance_m"], rel=DETERMINISTIC_RTOL)
    assert matched_torque_cap_nm(info["peak_joint_torque_nm"]) == entry["task"]["torque_cap_nm"]


def test_cs1_costs_nothing_under_its_own_peaks_plus_a_margin(cs1_peaks) -> None:
    CS1_PEAK_TORQUE_NM, CS1_PEAK_SPEED_RAD_S = cs1_peaks
    env = PA10CircleTrackingEnv(joint_torque_limits=1.001 * CS1_PEAK_TORQUE_NM, joint_speed_limits=1.001 * CS1_PEAK_SPEED_RAD_S)
    infos, _ = run_with_costs(env, CS1_RATE_RAD_S)
    assert len(infos) == env.params.max_steps and not any(i[f] for i in infos for f in LIMIT_FLAGS)
    assert all(i["cost"] == 0.0 for i in infos)


def test_a_lower_cap_costs_its_relative_excess_and_terminates_in_terminate_mode(cs1_peaks) -> None:
    cap = 0.9 * cs1_peaks[0]
    infos, _ = run_with_costs(PA10CircleTrackingEnv(joint_torque_limits=cap, joint_speed_limits=None), CS1_RATE_RAD_S)
    last = infos[-1]
    assert last["joint_torque_limit"] and last["time_s"] < 60.0
    assert all(i["cost"] == 0.0 for i in infos[:-1]) and last["cost_torque"] > 0.0
    # The crossing step's cost is that step's excess: the running peak is first passed in it.
    assert last["cost_torque"] == pytest.approx(last["peak_joint_torque_nm"] / cap - 1.0, rel=1e-12)
    assert last["cost_speed"] == 0.0 and last["cost"] == last["cost_torque"]


def test_cost_mode_runs_the_full_episode_and_costs_every_step_over_the_cap(cs1_peaks) -> None:
    CS1_PEAK_TORQUE_NM, CS1_PEAK_SPEED_RAD_S = cs1_peaks
    torque_cap, speed_cap = 0.9 * CS1_PEAK_TORQUE_NM, 0.95 * CS1_PEAK_SPEED_RAD_S
    kwargs = {"joint_torque_limits": torque_cap, "joint_speed_limits": [speed_cap] * 7}
    env = PA10CircleTrackingEnv(limit_mode="cost", violation_penalty=5.0, **kwargs)
    infos, total = run_with_costs(env, CS1_RATE_RAD_S)
    last = infos[-1]
    # Same motion as with no limits at all: the caps end nothing and charge no penalty.
    assert len(infos) == env.params.max_steps and last["time_s"] == pytest.approx(60.0)
    assert last["peak_joint_torque_nm"] == CS1_PEAK_TORQUE_NM and last["distance_m"] == pytest.approx(2.511, abs=1e-3)
    assert all(i["reward_violation"] == 0.0 for i in infos)
    formula = last["distance_m"] - last["peak_joint_torque_nm"] - 0.1 * last["work_j"]
    assert total == pytest.approx(formula, rel=1e-9)
    assert last["joint_torque_limit"] and last["joint_speed_limit"] and not last["singular"]
    prev_tau, prev_speed = np.zeros(6), np.zeros(6)
    torque_sum = speed_sum = 0.0
    for info in infos:
        tau, speed = info["joint_torque_nm"], info["joint_speed_rad_s"]
        # A step's samples include its start (the previous end) and its end; nothing above its running peak.
        assert info["cost_torque"] >= max(_excess(tau, torque_cap), _excess(prev_tau, torque_cap)) - 1e-12
        assert info["cost_speed"] >= max(_excess(speed, speed_cap), _excess(prev_speed, speed_cap)) - 1e-12
        assert info["cost_torque"] <= info["peak_joint_torque_nm"] / torque_cap - 1.0 + 1e-12 or info["cost_torque"] == 0.0
        assert info["cost"] == info["cost_torque"] + info["cost_speed"]
        torque_sum += info["cost_torque"]
        speed_sum += info["cost_speed"]
        # The flags say "crossed at least once so far": exactly when some cost has been charged.
        assert info["joint_torque_limit"] == (torque_sum > 0.0)
        assert info["joint_speed_limit"] == (speed_sum > 0.0)
        prev_tau, prev_speed = tau, speed
    assert max(i["cost_torque"] for i in infos) == pytest.approx(CS1_PEAK_TORQUE_NM / torque_cap - 1.0, rel=1e-12)
    assert 1 < sum(i["cost_torque"] > 0.0 for i in infos) < env.params.max_steps  # several steps over the cap, not all


def test_cost_mode_still_ends_at_a_singularity_and_limits_off_cost_nothing() -> None:
    # A 0.5 rad/s speed cap is crossed first and only costs; the 1.2 rad/s bound then ends it as singular.
    env = PA10CircleTrackingEnv(singular_joint_speed=1.2, limit_mode="cost", joint_speed_limits=0.5,
                                joint_torque_limits=None, violation_penalty=2.0)
    infos, _ = run_with_costs(env, 0.5)
    crossed = [k for k, i in enumerate(infos) if i["joint_speed_limit"]]
    assert infos[-1]["singular"] and infos[-1]["reward_violation"] == -2.0
    assert crossed and crossed[0] < len(infos) - 1 and infos[crossed[0]]["cost_speed"] > 0.0
    assert not any(i["singular"] for i in infos[:-1]) and all(i["reward_violation"] == 0.0 for i in infos[:-1])
    assert all(i["cost_torque"] == 0.0 for i in infos)


# -- other path shapes --------------------------------------------------------------------------------
def test_an_ellipse_episode_measures_distance_along_the_ellipse() -> None:
    env = PA10CircleTrackingEnv(path_shape="ellipse", ellipse_ratio=1.3, duration=10.0, ramp_time=2.0, w_torque=0.0, w_work=0.0)
    obs, _ = env.reset(seed=0)
    action = env.rate_to_action(0.5)
    total = 0.0
    for _ in range(env.params.max_steps):
        obs, reward, terminated, _, info = env.step(action)
        assert env.observation_space.contains(obs)
        total += reward
        assert info["path_speed_m_s"] == pytest.approx(env.path.speed_m_per_rad(info["q_star_rad"]) * info["path_rate_rad_s"], rel=1e-12)
        if terminated:
            break
    assert not any(info[f] for f in LIMIT_FLAGS) and info["time_s"] == pytest.approx(10.0)
    q_star = info["q_star_rad"]
    assert q_star == pytest.approx(0.5 * 8.0, rel=1e-6)  # the ramps cover half their time
    assert info["distance_m"] == pytest.approx(env.path.distance_m(q_star), rel=1e-12)
    assert info["distance_m"] > 1.1 * env.params.radius * q_star  # longer than the circle's arc: not radius * q*
    assert total == pytest.approx(info["distance_m"], rel=1e-9)
    env.kin.set_qpos(obs[:6].astype(np.float64))
    np.testing.assert_allclose(env.kin.tip_position, env.path.position(q_star), atol=1e-5)


# -- the distance to P and the start phase ------------------------------------------------------------
# Short runs that meet P early: 20 s, 5 s ramps, starting 1.5 rad before P (reached at about 8 s).
NEAR_P = {"duration": 20.0, "ramp_time": 5.0, "start_phase_rad": -1.5, "joint_speed_limits": None,
          "joint_torque_limits": None, "n_substeps": 10}


def test_the_default_path_starts_at_its_point_nearest_p_0p0702_m_away(cs1) -> None:
    env = PA10CircleTrackingEnv()
    _, info = env.reset(seed=0)
    assert info["wrist_axis_distance_m"] == pytest.approx(0.0702, abs=5e-4)
    assert info["wrist_axis_distance_m"] == pytest.approx(env.path.closest_approach_m, abs=1e-12)
    assert cs1[2]["min_wrist_axis_distance_m"] == pytest.approx(env.path.closest_approach_m, abs=1e-12)
    assert cs1[2]["wrist_axis_distance_m"] == pytest.approx(env.path.closest_approach_m, abs=1e-4)  # near the start again


def test_singular_distance_and_start_phase_set_the_path_and_the_start_pose() -> None:
    study = PA10CircleTrackingEnv()
    for kwargs in ({"singular_distance_m": 0.01, "start_phase_rad": -1.5}, {"start_phase_rad": math.pi},
                   {"singular_distance_m": 0.0, "start_phase_rad": 2.0, "path_shape": "ellipse", "ellipse_ratio": 1.3}):
        env = PA10CircleTrackingEnv(**kwargs)
        path, phase = env.path, kwargs["start_phase_rad"]
        d = kwargs.get("singular_distance_m", study.path.closest_approach_m)
        assert path.closest_approach_m == pytest.approx(d, abs=1e-12)
        np.testing.assert_array_equal(path.singular_point_m, study.path.singular_point_m)
        obs, info = env.reset(seed=0)
        # The start pose puts the tip at x_d(start phase) with the held orientation, on the study pose's branch.
        np.testing.assert_array_equal(env.tracker.q_rad, env.start_qpos_rad)
        env.kin.set_qpos(env.start_qpos_rad)  # the observation holds it in float32
        np.testing.assert_allclose(env.kin.tip_position, path.position(phase), rtol=0, atol=1e-9)
        joints = joint_path(env.kin, path, env.start_qpos_rad, np.linspace(phase, phase + 0.5, 51))  # the planner's use
        np.testing.assert_allclose(joints[0], env.start_qpos_rad, rtol=0, atol=1e-9)
        np.testing.assert_allclose(env.kin.tip_rotation, path.rot_base_tip, rtol=0, atol=1e-9)
        assert np.sign(info["det_j"]) == np.sign(study.reset(seed=0)[1]["det_j"])
        assert info["q_star_rad"] == phase and info["distance_m"] == 0.0 and obs[OBS_INDEX["laps"]] == 0.0
        assert obs[OBS_INDEX["cos_q_star"]] == pytest.approx(math.cos(phase), abs=1e-7)
        assert info["wrist_axis_distance_m"] > d
        for _ in range(20):
            obs, _, _, _, info = env.step(env.rate_to_action(2.0))
        assert info["distance_m"] == pytest.approx(path.distance_between_m(phase, info["q_star_rad"]), rel=1e-12)
        assert obs[OBS_INDEX["laps"]] == pytest.approx((info["q_star_rad"] - phase) / (2.0 * math.pi), abs=1e-7)


def _cs_near_p(d: float, rate: float = CS1_RATE_RAD_S, **kwargs) -> tuple[list[np.ndarray], list[float], dict]:
    return run_constant(PA10CircleTrackingEnv(singular_distance_m=d, **{**NEAR_P, **kwargs}), rate)


def test_cs_peak_joint_speed_grows_like_one_over_the_distance_to_p() -> None:
    """Constant tip speed v past the S1 axis at distance d turns S1 at up to v / d."""
    distances = np.array([0.03, 0.01, 0.003])
    peaks = []
    for d in distances:
        _, _, info = _cs_near_p(float(d))
        assert not any(info[f] for f in LIMIT_FLAGS) and info["time_s"] == pytest.approx(20.0)
        assert info["peak_joint_speed_joint"] == "S1"
        assert info["min_wrist_axis_distance_m"] == pytest.approx(d, rel=0.02)  # the episode passed P at d
        peaks.append(info["peak_joint_speed_rad_s"])
    slope = np.polyfit(np.log(distances), np.log(peaks), 1)[0]
    assert -1.3 < slope < -0.7
    v_m_s = CS1_RATE_RAD_S * 0.2
    assert peaks[-1] == pytest.approx(v_m_s / distances[-1], rel=0.2)


def test_past_the_trackers_bound_the_episode_ends_singular_at_the_last_good_sample() -> None:
    observations, rewards, info = _cs_near_p(0.0005)  # v / d = 112 rad/s > 50 rad/s
    assert info["singular"] and info["time_s"] < 20.0
    assert all(np.all(np.isfinite(o)) for o in observations) and all(math.isfinite(r) for r in rewards)
    assert all(math.isfinite(v) for v in info.values() if isinstance(v, float))
    assert info["peak_joint_speed_rad_s"] <= 50.0 and info["min_wrist_axis_distance_m"] < 0.01
    env_kin = PA10CircleTrackingEnv().kin
    env_kin.set_qpos(observations[-1][:6].astype(np.float64))
    np.testing.assert_allclose(info["tip_position_m"], env_kin.tip_position, atol=1e-5)


def test_cs_through_p_arrives_with_bounded_joint_speeds_and_ends_singular_where_det_j_changes_sign() -> None:
    """d = 0: every arrival at P is a critical point (docs/singularity.md), so CS reaches P with
    finite joint rates; the start's branch ends there, and the step whose det J changes sign is flagged."""
    env = PA10CircleTrackingEnv(singular_distance_m=0.0, **NEAR_P)  # accepted: the path reaches det J = 0 at P
    _, start = env.reset(seed=0)
    observations, _, info = run_constant(env, CS1_RATE_RAD_S)
    assert info["singular"] and not any(info[f] for f in LIMIT_FLAGS if f != "singular")
    assert info["q_star_rad"] == pytest.approx(0.0, abs=2e-3)  # stopped just short of P ...
    assert info["min_wrist_axis_distance_m"] < 1e-3
    assert info["peak_joint_speed_rad_s"] < 1.0  # ... with bounded joint rates (S1 about 0.14 rad/s)
    assert np.sign(info["det_j"]) == np.sign(start["det_j"])  # the last good sample is on the start's branch
    assert all(np.all(np.isfinite(o)) for o in observations)


def test_noisy_starts_keep_the_distance_to_p_and_the_start_phase() -> None:
    env = PA10CircleTrackingEnv(singular_distance_m=0.01, start_phase_rad=2.5, initial_qpos_noise_deg=2.0, duration=1.0, ramp_time=0.25)
    seen = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        assert env.path.closest_approach_m == pytest.approx(0.01, abs=1e-12)
        env.kin.set_qpos(env.tracker.q_rad)
        np.testing.assert_allclose(env.kin.tip_position, env.path.position(2.5), rtol=0, atol=1e-9)
        np.testing.assert_allclose(obs[:6], env.tracker.q_rad, rtol=0, atol=1e-6)
        seen.append(env.path.centre_m.copy())
    assert np.ptp(np.array(seen), axis=0).max() > 1e-3  # the noise moved the path's frame
