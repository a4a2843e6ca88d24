"""The registered suite: the ids are the tasks, the matched cap, the score in info, the references."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import nm_gym
from nm_gym import benchmarks, references
from nm_gym.benchmarks import (
    BENCHMARK_IDS,
    CONFIGURABLE_ENV_ID,
    DETERMINISTIC_RTOL,
    MATCHED_TORQUE_ID,
    MATCHED_TORQUE_SERVO_ID,
    PATH_FAMILY_ID,
    SERVO_DOCUMENT,
    SERVO_PHYSICS,
    STUDY_CS_RATE_RAD_S,
    WORKSPACE_ID,
    matched_torque_cap_nm,
    round_up,
)
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.envs.path_tracking import PA10PathTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import rollout
from nm_gym.score import normalized_score
from nm_gym.tasks import Task, load_task_set


def test_every_id_is_registered_and_makes_its_class() -> None:
    assert set(BENCHMARK_IDS) == {MATCHED_TORQUE_ID, PATH_FAMILY_ID, MATCHED_TORQUE_SERVO_ID, WORKSPACE_ID} and nm_gym.ENV_ID == CONFIGURABLE_ENV_ID
    assert isinstance(gym.make(CONFIGURABLE_ENV_ID).unwrapped, PA10CircleTrackingEnv)
    assert isinstance(gym.make(MATCHED_TORQUE_ID).unwrapped, PA10CircleTrackingEnv)
    assert isinstance(gym.make(MATCHED_TORQUE_SERVO_ID).unwrapped, PA10CircleTrackingEnv)
    assert isinstance(gym.make(PATH_FAMILY_ID).unwrapped, PA10PathTrackingEnv)
    assert isinstance(gym.make(WORKSPACE_ID).unwrapped, PA10PathTrackingEnv)
    for old in ("nm_gym/PA10CircleTracking-v0", "nm_gym/PA10PathTracking-v0"):
        with pytest.raises(gym.error.Error):
            gym.make(old)


def test_the_matched_torque_id_is_the_study_task_at_the_shipped_cap() -> None:
    """The id's kwargs are the task's (one definition: Task.env_kwargs) with the reference ceiling."""
    entry = benchmarks.matched_torque_entry()
    task = Task.from_dict(entry["task"])
    assert task == Task(torque_cap_nm=task.torque_cap_nm)  # the study's task: every other field at its default
    env = gym.make(MATCHED_TORQUE_ID).unwrapped
    assert env.params == EnvParams.from_kwargs({**task.env_kwargs(), "score_ceiling_m": references.ceiling_m(entry)})
    assert env.params.joint_torque_limits == task.torque_cap_nm and env.params.w_torque == 0.0


def test_the_cap_is_cs1s_peak_rounded_up_and_cs1_keeps_it() -> None:
    peak = benchmarks.cs1_peak_torque_nm()
    shipped = references.load_document("matched_torque")["settings"]["cs1_peak_torque_nm"]
    assert peak == pytest.approx(shipped, rel=DETERMINISTIC_RTOL)
    cap = matched_torque_cap_nm(peak)
    assert cap == benchmarks.matched_torque_entry()["task"]["torque_cap_nm"]
    # Rounded up, with a margin above the cross-machine spread of the peak itself: CS-1 keeps it everywhere.
    assert cap >= peak and (cap - peak) / peak > DETERMINISTIC_RTOL
    env = gym.make(MATCHED_TORQUE_ID)
    metrics = rollout(env, ConstantSpeed.from_env(env, STUDY_CS_RATE_RAD_S), seed=0).metrics
    assert metrics.completed and not metrics.joint_torque_limit


def test_the_servo_id_is_the_study_task_in_the_servo_mode_at_its_own_cap() -> None:
    """Its cap is CS-1's peak torque less gravity there, rounded up; CS-1 keeps it and its episode scores."""
    entry = benchmarks.matched_torque_entry(SERVO_DOCUMENT)
    task = Task.from_dict(entry["task"])
    assert task == Task(torque_cap_nm=task.torque_cap_nm, **SERVO_PHYSICS)
    env = gym.make(MATCHED_TORQUE_SERVO_ID)
    assert env.unwrapped.params == EnvParams.from_kwargs({**task.env_kwargs(), "score_ceiling_m": references.ceiling_m(entry)})
    peak = benchmarks.cs1_peak_torque_nm(dict(SERVO_PHYSICS))
    doc = references.load_document(SERVO_DOCUMENT)
    # Servo episodes moved by 5e-12 relative between MuJoCo 3.3.4 (numpy 1.26) and 4.1.0 (numpy 2.4): within the tolerance.
    assert peak == pytest.approx(doc["settings"]["cs1_peak_torque_nm"], rel=DETERMINISTIC_RTOL)
    assert task.torque_cap_nm == matched_torque_cap_nm(peak) and (task.torque_cap_nm - peak) / peak > DETERMINISTIC_RTOL
    # Far above the kinematic cap: the plant's motor inertias and viscous friction add to the torque less gravity.
    assert task.torque_cap_nm > 1.5 * benchmarks.matched_torque_entry()["task"]["torque_cap_nm"]
    metrics = rollout(env, ConstantSpeed.from_env(env, STUDY_CS_RATE_RAD_S), seed=0).metrics
    assert metrics.completed and not metrics.joint_torque_limit
    assert metrics.score == pytest.approx(entry["cs"]["distance_m"] / references.ceiling_m(entry), rel=1e-9)


@pytest.mark.parametrize("value", [0.7251245405337641, 0.725124541, 1.0, 123.456789, 5e-7, 0.9999999999])
def test_round_up_never_lowers_a_value_and_keeps_the_digits(value: float) -> None:
    out = round_up(value, 9)
    assert out >= value and (out - value) <= 10.0 ** (math.floor(math.log10(value)) - 8) * 1.000001
    assert float(f"{out:.9g}") == out
    with pytest.raises(NmGymError, match="positive"):
        round_up(-1.0, 9)


def test_score_is_in_the_last_info_only_and_is_the_formula() -> None:
    env = gym.make(MATCHED_TORQUE_ID)
    entry = benchmarks.matched_torque_entry()
    obs, info = env.reset(seed=0)
    assert "score" not in info
    policy = NaturalMotion.from_env(env, entry["nm3"]["b"])
    done, infos = False, []
    while not done:
        obs, _, done, _, info = env.step(policy.predict(obs)[0])
        infos.append(info)
    assert all("score" not in i for i in infos[:-1])
    ceiling = references.ceiling_m(entry)
    assert ceiling is not None
    assert infos[-1]["score"] == normalized_score(infos[-1]["distance_m"], ceiling, True)
    assert infos[-1]["score"] == pytest.approx(entry["nm3"]["distance_m"] / ceiling, rel=1e-9)


def test_an_episode_over_the_cap_scores_zero() -> None:
    env = gym.make(MATCHED_TORQUE_ID)
    metrics = rollout(env, ConstantSpeed.from_env(env, 0.5), seed=0).metrics  # far faster than CS-1
    assert metrics.joint_torque_limit and metrics.score == 0.0 and metrics.distance_m > 0.0


def test_another_task_through_the_benchmark_id_warns_and_reports_no_score() -> None:
    with pytest.warns(UserWarning, match="not the benchmark task"):
        env = gym.make(MATCHED_TORQUE_ID, kp=10.0)
    assert env.unwrapped.params.score_ceiling_m is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rendered = gym.make(MATCHED_TORQUE_ID, render_mode="rgb_array", width=32, height=24)
    assert rendered.unwrapped.params.score_ceiling_m is not None  # rendering does not change the task


def test_the_family_runs_the_held_out_tasks_in_order_and_scores_them() -> None:
    env = gym.make(PATH_FAMILY_ID, task_set="test")
    tasks = load_task_set("test")
    obs, info = env.reset(seed=0)
    assert info["task_index"] == 0 and info["task"] == tasks[0].to_dict() and obs.shape == (30,)
    _, info = env.reset()
    assert info["task_index"] == 1 and info["task"] == tasks[1].to_dict()
    _, info = env.reset(seed=len(tasks) + 5)  # a seed restarts the order at seed mod n
    assert info["task_index"] == 5
    _, info = env.reset(options={"task_index": 23})
    assert info["task_index"] == 23 and env.unwrapped.params.score_ceiling_m == references.ceiling_m(references.entries("test")[23])
    for bad in (24, -1, 1.0, True, "3"):
        with pytest.raises(NmGymError, match="task_index"):
            env.reset(options={"task_index": bad})
    with pytest.raises(NmGymError, match="task_set"):
        gym.make(PATH_FAMILY_ID, task_set="train")
    with pytest.raises(NmGymError, match="without a distribution"):
        gym.make(PATH_FAMILY_ID, task_set="test", task={"torque_cap_nm": 1.0})
    drawn = gym.make(PATH_FAMILY_ID)
    with pytest.raises(NmGymError, match="task_set"):
        drawn.reset(options={"task_index": 0})


def test_a_drawn_task_has_no_score_and_a_held_out_task_pinned_by_value_has_its_own() -> None:
    env = gym.make(PATH_FAMILY_ID)
    env.reset(seed=3)
    assert env.unwrapped.params.score_ceiling_m is None
    task = load_task_set("validation")[4]
    env.reset(options={"task": task})
    assert env.unwrapped.params.score_ceiling_m == references.ceiling_m(references.entries("validation")[4])
    cost = gym.make(PATH_FAMILY_ID, limit_mode="cost")  # another task: no score
    cost.reset(options={"task": task})
    assert cost.unwrapped.params.score_ceiling_m is None


def test_benchmark_ids_pass_gymnasiums_env_checker() -> None:
    for env_id in (MATCHED_TORQUE_ID, PATH_FAMILY_ID):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(gym.make(env_id, **({"task_set": "validation"} if env_id == PATH_FAMILY_ID else {})).unwrapped, skip_render_check=True)


def test_shipped_references_match_their_task_sets() -> None:
    for name in ("validation", "test"):
        entries, tasks = references.entries(name), load_task_set(name)
        assert [e["task"] for e in entries] == [t.to_dict() for t in tasks]
        assert [e["key"] for e in entries] == [t.key() for t in tasks]
        assert all(references.ceiling_m(e) is not None and references.ceiling_m(e) > 0 for e in entries)  # type: ignore[operator]
    with pytest.raises(NmGymError, match="references must be one of"):
        references.load_document("train")
    with pytest.raises(NmGymError, match="not a references document"):
        references.check_document({"format": 0}, "x.json")


def test_a_new_task_reuses_the_physics_and_memory_stays_flat() -> None:
    """Issue: 1,000-3,000 resets to new tasks grew the family env to ~1.1 GB (a base env per task).
    Now a task is set on the same physics; growth is the bounded geometry cache (~3 KB a task)."""
    env = PA10PathTrackingEnv()
    env.reset(seed=0)
    model = env.base_env.model
    for k in range(1, 60):
        env.reset(seed=k)
    assert env.base_env.model is model  # one MjModel, one MjData for every task
    resident = nm_gym.envs.path_tracking.resident_mb
    before = resident()
    for k in range(60, 360):
        env.reset(seed=k)
    assert resident() - before < 8.0, "300 new tasks should cost about 1 MiB"


def test_configure_refuses_a_model_change_and_ends_the_episode() -> None:
    env = PA10CircleTrackingEnv(duration=2.0, ramp=False)
    env.reset(seed=0)
    with pytest.raises(NmGymError, match="gravity"):
        env.configure(env.params.replace(gravity=True))
    env.configure(env.params.replace(radius=0.15))
    with pytest.raises(NmGymError, match="reset"):
        env.step(np.zeros(1, dtype=np.float32))
    env.reset(seed=0)
    assert env.path.semi_axes_m == (0.15, 0.15)
