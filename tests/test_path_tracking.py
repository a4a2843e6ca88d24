"""nm_gym/PA10PathFamily-v1: tasks per episode, the appended observation fields against their sources."""

from __future__ import annotations

import math
import pickle
import re

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import nm_gym
from nm_gym.envs.circle_tracking import OBSERVATION_FIELDS as BASE_FIELDS
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.envs.path_tracking import (
    OBS_INDEX,
    OBS_INDEX_WITH_PREVIEW,
    OBSERVATION_FIELDS,
    OBSERVATION_FIELDS_WITH_PREVIEW,
    PREVIEW_OBSERVATION_FIELDS,
    PREVIEW_QUANTITY_FIELDS,
    TASK_ENV_ARGUMENTS,
    TASK_OBSERVATION_FIELDS,
    PA10PathTrackingEnv,
    closest_approach_m,
    preview_floats,
    preview_observation,
)
from nm_gym.errors import NmGymError
from nm_gym.kinematics import PA10Kinematics
from nm_gym.params import EnvParams
from nm_gym.preview import PREVIEW_OFFSETS_RAD, PREVIEW_QUANTITIES
from nm_gym.tasks import TASK_REWARD_KWARGS, Task, TaskDistribution

HAS_PATH_ARGS = {"path_shape", "ellipse_ratio", "singular_distance_m", "start_phase_rad"} <= set(EnvParams.field_names())
needs_path_args = pytest.mark.skipif(not HAS_PATH_ARGS, reason="the env has no singular_distance_m/path_shape/start_phase_rad yet")

CS_RATE_RAD_S = 0.279
SHORT = {"duration_s": 20.0, "ramp_time_s": 5.0}
# The study's wrist-centre distance to the S1 axis at its initial pose (docs/reconstruction.md).
STUDY_D_M = 0.0702


def run(env: gym.Env, rate_rad_s: float, **reset_kwargs) -> tuple[list, list, list]:
    """One episode at a constant command: observations, rewards, infos (reset's first)."""
    obs, info = env.reset(**reset_kwargs)
    action = env.unwrapped.rate_to_action(rate_rad_s)
    observations, rewards, infos = [obs], [], [info]
    while True:
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            return observations, rewards, infos


@pytest.fixture(scope="module")
def short_task() -> Task:
    return Task(torque_cap_nm=0.9, radius_m=0.18, **SHORT)


@pytest.fixture(scope="module")
def episode(short_task: Task) -> tuple[list, list, list]:
    env = gym.make(nm_gym.PATH_FAMILY_ID, task=short_task)
    return run(env, CS_RATE_RAD_S, seed=0)


def test_make_by_id_and_check_env(short_task: Task) -> None:
    env = gym.make(nm_gym.PATH_FAMILY_ID, task=short_task.to_dict())
    assert isinstance(env.unwrapped, PA10PathTrackingEnv)
    check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (len(BASE_FIELDS) + len(TASK_OBSERVATION_FIELDS),) == (30,)


def test_spec_sheet_table_matches_the_fields() -> None:
    doc = PA10PathTrackingEnv.__doc__
    doc = doc[: doc.index("With ``preview=True``")] + doc[doc.index("## Rewards") :]  # the preview's table: below
    rows = re.findall(r"^\s*\| (\d+) \| [^|]+ \| ([^|]+) \|", doc, flags=re.MULTILINE)
    assert [int(i) for i, _ in rows] == list(range(len(BASE_FIELDS), len(OBSERVATION_FIELDS)))
    assert [u.strip() for _, u in rows] == [u for _, u, _ in TASK_OBSERVATION_FIELDS]
    assert f"({len(OBSERVATION_FIELDS)},)" in doc
    for name in TASK_ENV_ARGUMENTS:
        assert f"``{name}``" in doc


def test_task_fields_against_the_task_and_info(short_task: Task, episode) -> None:
    observations, _, infos = episode
    for obs, info in zip(observations, infos, strict=True):
        assert info["task"] == short_task.to_dict()
        assert obs[OBS_INDEX["torque_cap"]] == pytest.approx(short_task.torque_cap_nm, rel=1e-6)
        assert obs[OBS_INDEX["peak_torque_over_cap"]] == pytest.approx(info["peak_joint_torque_nm"] / 0.9, rel=1e-6, abs=1e-9)
        assert obs[OBS_INDEX["path_semi_axis_x"]] == pytest.approx(0.18, rel=1e-6)
        assert obs[OBS_INDEX["path_semi_axis_y"]] == pytest.approx(0.18, rel=1e-6)
        assert obs[OBS_INDEX["duration"]] == 20.0 and obs[OBS_INDEX["ramp_time"]] == 5.0
        # The study's geometry: d measured on the path is the study's 0.0702 m.
        assert obs[OBS_INDEX["singular_distance"]] == pytest.approx(STUDY_D_M, abs=2e-4)
    peaks = [o[OBS_INDEX["peak_torque_over_cap"]] for o in observations]
    assert peaks[-1] > peaks[1] > 0.0  # a running peak, not frozen


def test_base_fields_are_the_base_envs(short_task: Task, episode) -> None:
    observations, rewards, infos = episode
    base = PA10CircleTrackingEnv(**short_task.env_kwargs())
    base_obs, base_rewards, base_infos = run(base, CS_RATE_RAD_S, seed=0)
    np.testing.assert_array_equal(np.array(observations)[:, : len(BASE_FIELDS)], np.array(base_obs))
    assert rewards == base_rewards
    assert infos[-1]["distance_m"] == base_infos[-1]["distance_m"]


def test_reward_is_the_distance_under_the_cap(episode) -> None:
    _, rewards, infos = episode
    last = infos[-1]
    assert not last["joint_torque_limit"] and last["time_s"] == pytest.approx(20.0)
    assert sum(rewards) == pytest.approx(last["distance_m"], rel=1e-9)


def test_crossing_the_cap_ends_the_episode_and_costs_the_penalty() -> None:
    task = Task(torque_cap_nm=0.05, **SHORT)
    env = gym.make(nm_gym.PATH_FAMILY_ID, task=task)
    _, rewards, infos = run(env, 1.0, seed=0)
    assert infos[-1]["joint_torque_limit"] and infos[-1]["time_s"] < 20.0
    assert infos[-1]["reward_violation"] == -TASK_REWARD_KWARGS["violation_penalty"]
    assert sum(rewards) == pytest.approx(infos[-1]["distance_m"] - TASK_REWARD_KWARGS["violation_penalty"], rel=1e-9)


def test_reset_options_pin_a_task_and_bad_ones_raise(short_task: Task) -> None:
    env = PA10PathTrackingEnv(task=short_task)
    other = Task(torque_cap_nm=0.7, radius_m=0.15, **SHORT)
    obs, info = env.reset(options={"task": other.to_dict()})
    assert info["task"] == other.to_dict() and env.params.radius == 0.15
    assert obs[OBS_INDEX["torque_cap"]] == pytest.approx(0.7)
    _, info = env.reset()
    assert info["task"] == short_task.to_dict()  # the env's own task again
    with pytest.raises(NmGymError, match="radius_m"):
        env.reset(options={"task": {"torque_cap_nm": 0.7, "radius_m": -1.0}})
    with pytest.raises(NmGymError, match="unknown reset options"):
        env.reset(options={"tsk": other})


def test_task_arguments_cannot_be_given_directly() -> None:
    with pytest.raises(NmGymError, match="radius"):
        PA10PathTrackingEnv(radius=0.1)
    with pytest.raises(NmGymError, match="unknown env arguments"):
        PA10PathTrackingEnv(colour="red")
    with pytest.raises(NmGymError, match="distribution"):
        PA10PathTrackingEnv(distribution=3)


def test_base_kwargs_pass_through(short_task: Task) -> None:
    env = PA10PathTrackingEnv(task=short_task, kp=10.0, violation_penalty=1.0)
    env.reset()
    assert env.params.kp == 10.0 and env.params.violation_penalty == 1.0


def test_closest_approach_is_measured_on_the_path(short_task: Task) -> None:
    env = PA10PathTrackingEnv(task=short_task)
    path = env.base_env.path
    # At the study's start the nearest point is the start (q* = 0), P beyond it along x_a.
    expected = float(np.linalg.norm((path.singular_point_m - path.position(0.0))[:2]))
    assert closest_approach_m(path) == pytest.approx(expected, rel=1e-6)


def test_pickle_round_trip(short_task: Task) -> None:
    env = PA10PathTrackingEnv(task=short_task)
    env.reset(seed=1)
    clone = pickle.loads(pickle.dumps(env))
    a = env.step(env.rate_to_action(0.2))[0]
    b = clone.step(clone.rate_to_action(0.2))[0]
    np.testing.assert_array_equal(a, b)


@needs_path_args
def test_drawn_tasks_follow_the_seed() -> None:
    env = PA10PathTrackingEnv(distribution=TaskDistribution(duration_s=(20.0, 20.0), ramp_time_s=(5.0, 5.0)))
    _, a = env.reset(seed=11)
    _, b = env.reset(seed=11)
    _, c = env.reset(seed=12)
    assert a["task"] == b["task"] != c["task"]


@needs_path_args
def test_d_in_the_observation_is_the_paths() -> None:
    task = Task(torque_cap_nm=0.9, singular_distance_m=0.02, start_phase_rad=math.pi, **SHORT)
    env = PA10PathTrackingEnv(task=task)
    obs, _ = env.reset()
    assert obs[OBS_INDEX["singular_distance"]] == pytest.approx(0.02)
    assert closest_approach_m(env.base_env.path) == pytest.approx(0.02, abs=1e-4)


@pytest.mark.skipif("limit_mode" not in EnvParams.field_names(), reason="the env has no limit_mode yet")
def test_limit_mode_cost_passes_through() -> None:
    task = Task(torque_cap_nm=0.05, **SHORT)
    env = PA10PathTrackingEnv(task=task, limit_mode="cost")
    _, rewards, infos = run(env, 1.0, seed=0)
    last = infos[-1]
    # The cap is crossed, reported as a cost, and the episode still runs its duration unpenalised.
    assert last["joint_torque_limit"] and last["time_s"] == pytest.approx(20.0)
    assert sum(i["cost"] for i in infos[1:]) > 0.0 and all(i["reward_violation"] == 0.0 for i in infos[1:])
    assert sum(rewards) == pytest.approx(last["distance_m"], rel=1e-9)


def test_make_vec_steps(short_task: Task) -> None:
    envs = gym.make_vec(nm_gym.PATH_FAMILY_ID, num_envs=2, task=short_task.to_dict())
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, len(OBSERVATION_FIELDS))
    obs, reward, _, _, infos = envs.step(np.zeros((2, 1), dtype=np.float32))
    assert reward.shape == (2,) and infos["task"]["torque_cap_nm"].tolist() == [0.9, 0.9]
    assert obs.shape == (2, len(OBSERVATION_FIELDS)) and np.all(obs[:, OBS_INDEX["torque_cap"]] == np.float32(0.9))
    envs.close()


@needs_path_args
def test_reset_timing_command(capsys: pytest.CaptureFixture[str]) -> None:
    from nm_gym.envs import path_tracking

    for extra in ([], ["--preview"]):  # --preview: an env made with preview=True (each new task builds its table)
        assert path_tracking.main(["--n", "2", *extra]) == 0
        out = capsys.readouterr().out
        assert "new task" in out and "cached" in out and out.count("over 2 resets") == 3 and "CPU time" in out
        slowest = float(re.search(r"new task.*max ([0-9.]+) ms", out).group(1))
        verdict = "met" if slowest <= path_tracking.NEW_TASK_RESET_BUDGET_MS else "NOT met"
        assert f"budget 50 ms per new-task reset: {verdict} (slowest {slowest:.1f} ms)" in out
    with pytest.raises(SystemExit):
        path_tracking.main(["--n", "0"])


def test_base_envs_own_their_models_compiled_once() -> None:
    """The compiled model is reused across tasks, but each base env gets its own copy."""
    from nm_gym.model import load_model

    a = PA10CircleTrackingEnv(radius=0.15, gravity=False, viscous_friction=True)
    b = PA10CircleTrackingEnv(radius=0.16, gravity=False, viscous_friction=True)
    fresh = load_model(gravity=False, viscous_friction=True, scene=True)
    assert a.model is not b.model
    for name in ("dof_damping", "dof_armature", "body_mass", "body_inertia", "jnt_range"):
        np.testing.assert_array_equal(getattr(a.model, name), getattr(fresh, name))
    assert a.model.opt.disableflags == fresh.opt.disableflags
    a.model.dof_damping[:] = 123.0  # nothing one env changes reaches another's
    np.testing.assert_array_equal(b.model.dof_damping, fresh.dof_damping)
    assert not np.array_equal(PA10CircleTrackingEnv(gravity=True).model.dof_damping, fresh.dof_damping)


# -- preview=True: the path ahead and the cap's margin --------------------------------------------
# 0.005 m from P (the distribution's nearest), starting 0.8 rad before it.
NEAR_P = Task(torque_cap_nm=1.5, singular_distance_m=0.005, radius_m=0.2, start_phase_rad=-0.8, **SHORT)
N_PREVIEW = len(PREVIEW_OBSERVATION_FIELDS)


def random_episode(env: gym.Env, seed: int, walk: float = 0.1, start: float = -0.5) -> tuple[list, list]:
    """One episode of a smooth random walk of actions from ``start`` and ``seed``: observations and infos (reset's first)."""
    rng = np.random.default_rng(seed)
    obs, info = env.reset(seed=seed)
    observations, infos, a = [obs], [info], start
    while True:
        a = float(np.clip(a + rng.normal(0.0, walk), -1.0, 1.0))
        obs, _, terminated, truncated, info = env.step(np.array([a], np.float32))
        observations.append(obs)
        infos.append(info)
        if terminated or truncated:
            return observations, infos


def test_the_preview_fields_are_named_and_indexed_after_the_thirty() -> None:
    env = PA10PathTrackingEnv(task=NEAR_P, preview=True)
    assert env.observation_space.shape == (47,) == (len(OBSERVATION_FIELDS) + 4 * len(PREVIEW_OFFSETS_RAD) + 1,)
    assert env.observation_fields == OBSERVATION_FIELDS_WITH_PREVIEW and env.obs_index == OBS_INDEX_WITH_PREVIEW
    assert OBSERVATION_FIELDS_WITH_PREVIEW[:30] == OBSERVATION_FIELDS and len(OBS_INDEX) == 30  # the 30 keep their places
    assert [name for name, *_ in PREVIEW_QUANTITY_FIELDS] == [f"preview_{q}" + ("_scaled" if "det" in q or "adj" in q else "") for q in PREVIEW_QUANTITIES]
    for k in range(1, 5):
        for j, name in enumerate(("preview_det_j_scaled", "preview_curvature", "preview_demand_inv", "preview_demand_adj_scaled")):
            assert OBS_INDEX_WITH_PREVIEW[f"{name}_{k}"] == 30 + 4 * (k - 1) + j
    assert OBS_INDEX_WITH_PREVIEW["cap_margin"] == 46
    high = env.observation_space.high
    assert np.all(np.isfinite(high)) and np.all(high[30:] == [b for _, _, b in PREVIEW_OBSERVATION_FIELDS])
    np.testing.assert_array_equal(high[:30], PA10PathTrackingEnv(task=NEAR_P).observation_space.high)
    plain = PA10PathTrackingEnv(task=NEAR_P, preview=False)
    assert plain.obs_index == OBS_INDEX and plain.observation_space.shape == (30,)


def test_spec_sheet_table_of_the_preview_matches_the_fields() -> None:
    doc = PA10PathTrackingEnv.__doc__
    part = doc[doc.index("With ``preview=True``") : doc.index("## Rewards")]
    assert "``Box(-high, high, (47,), float32)``" in part and "| preview | False |" in doc
    rows = re.findall(r"^\s*\| ([\d, ]+) \| ``(\w+)``[^|]*\| ([^|]+) \|", part, flags=re.MULTILINE)
    seen = []
    for indices, name, unit in rows:
        for k, index in enumerate(indices.split(", "), start=1):
            field = name[:-2] + f"_{k}" if name.endswith("_k") else name
            assert OBS_INDEX_WITH_PREVIEW[field] == int(index)
            assert OBSERVATION_FIELDS_WITH_PREVIEW[int(index)][1] == unit.strip(), field
            seen.append(int(index))
    assert sorted(seen) == list(range(30, 47))


def test_preview_false_is_the_observation_of_an_env_made_without_it_bit_for_bit() -> None:
    """preview=False (the registered id's) is today's env; preview=True appends and changes nothing before."""
    runs = [random_episode(PA10PathTrackingEnv(task=NEAR_P, **kwargs), seed=4) for kwargs in ({}, {"preview": False}, {"preview": True})]
    (obs_a, infos_a), (obs_b, _), (obs_c, infos_c) = runs
    assert len(obs_a) > 20 and np.array(obs_a).shape[1] == 30
    np.testing.assert_array_equal(np.array(obs_a), np.array(obs_b))
    np.testing.assert_array_equal(np.array(obs_a), np.array(obs_c)[:, :30])
    assert [i["distance_m"] for i in infos_a] == [i["distance_m"] for i in infos_c]
    registered = gym.make(nm_gym.PATH_FAMILY_ID).unwrapped
    assert not registered.preview and registered.observation_space.shape == (30,)


def test_the_preview_is_the_table_ahead_and_the_margin_the_torque_now() -> None:
    from test_preview import exact_quantities

    env = PA10PathTrackingEnv(task=NEAR_P, preview=True)
    observations, infos = random_episode(env, seed=2)
    table = env.preview_table
    divisors = np.array([d for *_, d in PREVIEW_QUANTITY_FIELDS])
    kin = PA10Kinematics(env.base_env.model)
    margins, peaks = [], []
    for k, (obs, info) in enumerate(zip(observations, infos, strict=True)):
        ahead = info["q_star_rad"] + np.array(PREVIEW_OFFSETS_RAD)
        expected = (table.at(ahead) / divisors).ravel()
        np.testing.assert_array_equal(obs[30:46], expected.astype(np.float32))
        margin = 1.0 - np.max(np.abs(info["joint_torque_nm"])) / NEAR_P.torque_cap_nm
        assert obs[46] == np.float32(margin)
        # The instantaneous torque is at most the running peak: its margin at least 1 - field 24.
        assert obs[46] >= 1.0 - obs[OBS_INDEX["peak_torque_over_cap"]] - 1e-6
        margins.append(obs[46])
        peaks.append(obs[OBS_INDEX["peak_torque_over_cap"]])
        if k % 40 == 0:  # against exact IK at the offsets ahead (the table's own test: tests/test_preview.py)
            exact = np.array([exact_quantities(kin, env.base_env.path, table, float(s)) for s in ahead]) / divisors
            np.testing.assert_allclose(obs[30:46].reshape(4, 4), exact, rtol=3e-3)
    assert observations[0][46] == 1.0 and min(margins) < 0.9 and len(set(margins)) > 10  # at rest 1, then it moves
    assert max(peaks) > 1.0 - min(margins) - 1e-6


def test_the_single_envs_plain_float_fields_are_the_vector_envs_to_the_bit() -> None:
    """preview_floats (one env) and preview_observation (a batch): the same values, clipping and NaN included."""
    rng = np.random.default_rng(0)
    quantities = rng.normal(0.0, 1.0, (50, 4, 4)) * 10.0 ** rng.integers(-3, 8, (50, 4, 4))  # some past their bounds
    ratios = np.concatenate((rng.uniform(0.0, 3.0, 46), [np.nan, np.inf, 2e6, 0.0]))
    batch = preview_observation(quantities, ratios)
    assert batch.shape == (50, N_PREVIEW) and np.all(np.isfinite(batch))
    for i in range(50):
        np.testing.assert_array_equal(preview_floats(quantities[i].ravel().tolist(), float(ratios[i])), batch[i])
    assert batch[46, -1] == 0.0 and batch[47, -1] == batch[48, -1] == -1e6 and batch[49, -1] == 1.0  # NaN, inf, past the bound
    high = np.array([b for _, _, b in PREVIEW_OBSERVATION_FIELDS])
    assert np.all(np.abs(batch) <= high) and np.any(np.abs(batch[:, :16]) == high[:16])


@pytest.mark.parametrize("value", [1, 0, 1.0, "yes", None, [True]])
def test_a_preview_that_is_not_a_bool_is_refused_naming_the_value(value) -> None:
    with pytest.raises(NmGymError, match=re.escape(f"preview must be a bool, got {value!r}")):
        PA10PathTrackingEnv(task=NEAR_P, preview=value)


def test_a_task_through_p_has_no_preview_and_says_so_naming_the_task() -> None:
    through_p = Task(torque_cap_nm=1.0, singular_distance_m=0.0, start_phase_rad=math.pi, **SHORT)
    message = re.escape(f"task {through_p.to_dict()} has no preview (preview=True): no preview of a path through P")
    with pytest.raises(NmGymError, match=message):
        PA10PathTrackingEnv(task=through_p, preview=True)
    env = PA10PathTrackingEnv(task=NEAR_P, preview=True)
    with pytest.raises(NmGymError, match=message + r".*det J changes sign at P"):
        env.reset(options={"task": through_p})
    # The refused reset left no half-set task: the next reset runs its own task as a new env does.
    obs, info = env.reset(seed=0)
    fresh, _ = PA10PathTrackingEnv(task=NEAR_P, preview=True).reset(seed=0)
    assert info["task"] == NEAR_P.to_dict()
    np.testing.assert_array_equal(obs, fresh)
    PA10PathTrackingEnv(task=through_p).reset()  # without the preview the env follows it (to P)


@pytest.mark.parametrize(
    ("kwargs", "start", "walk", "nearest_m"),
    [
        ({}, -0.5, 0.3, 0.2),  # fast: the cap ends it on the way to P
        ({"limit_mode": "cost", "joint_speed_limits": None}, -0.5, 0.3, 0.015),  # fast, no speed cap: singular ends near P
        ({"limit_mode": "cost", "joint_speed_limits": None}, -0.95, 0.02, 0.0051),  # slow: past P, 0.005 m from it
    ],
)
def test_no_nan_or_inf_in_a_random_action_episode_005_m_from_p(kwargs: dict, start: float, walk: float, nearest_m: float) -> None:
    env = PA10PathTrackingEnv(task=NEAR_P, preview=True, **kwargs)
    for seed in (0, 1):
        observations, infos = random_episode(env, seed=seed, walk=walk, start=start)
        stacked = np.array(observations)
        assert np.all(np.isfinite(stacked)) and all(env.observation_space.contains(o) for o in observations)
        assert infos[-1]["min_wrist_axis_distance_m"] < nearest_m


def test_check_env_and_pickle_with_preview() -> None:
    env = PA10PathTrackingEnv(task=NEAR_P, preview=True)
    check_env(env, skip_render_check=True)
    env.reset(seed=1)
    clone = pickle.loads(pickle.dumps(env))
    a = env.step(env.rate_to_action(0.5))[0]
    b = clone.step(clone.rate_to_action(0.5))[0]
    np.testing.assert_array_equal(a, b)


def test_each_task_s_table_is_built_once_and_a_perturbed_start_builds_its_own() -> None:
    env = PA10PathTrackingEnv(task_set="test", preview=True)
    env.reset(options={"task_index": 3})
    table = env.preview_table
    np.testing.assert_allclose(table.joint_rad[0], env.base_env.start_qpos_rad, atol=1e-12)
    env.reset(options={"task_index": 4})
    assert env.preview_table is not table
    env.reset(options={"task_index": 3})
    assert env.preview_table is table  # cached
    noisy = PA10PathTrackingEnv(task=NEAR_P, preview=True, initial_qpos_noise_deg=1.0)
    tables = []
    for seed in (0, 1):
        obs, info = noisy.reset(seed=seed)
        tables.append(noisy.preview_table)
        start = noisy.base_env.tracker.q_rad
        np.testing.assert_allclose(tables[-1].joint_rad[0], start, rtol=0.0, atol=1e-12)  # the perturbed start's own path
        ahead = (tables[-1].at(info["q_star_rad"] + np.array(PREVIEW_OFFSETS_RAD)) / [d for *_, d in PREVIEW_QUANTITY_FIELDS]).ravel()
        np.testing.assert_array_equal(obs[30:46], ahead.astype(np.float32))
    assert not np.array_equal(tables[0].values, tables[1].values)


def test_in_a_physics_mode_the_margin_reads_the_torque_the_cap_bounds() -> None:
    """torque_measure="gravity_removed": the cap bounds the drives' torque less gravity, and so does the margin."""
    task = Task(torque_cap_nm=20.0, duration_s=2.0, ramp_time_s=0.5, dynamics="velocity_servo", torque_measure="gravity_removed")
    env = PA10PathTrackingEnv(task=task, preview=True)
    obs, info = env.reset(seed=0)
    for _ in range(3):
        removed = info["joint_torque_gravity_removed_nm"]
        assert obs[46] == np.float32(1.0 - np.max(np.abs(removed)) / 20.0)
        assert obs[46] != np.float32(1.0 - np.max(np.abs(info["joint_torque_nm"])) / 20.0)  # the drives' own differ (gravity)
        obs, _, _, _, info = env.step(np.array([-0.5], np.float32))
