"""``nm_gym/PA10Workspace-v1``: the task family over the workspace (the arm's pose and the path's plane drawn too)."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import SyncVectorEnv
from test_vector_env import smooth
from test_vector_family import lockstep

import nm_gym  # noqa: F401 (registers the ids)
from nm_gym.benchmarks import BENCHMARK_IDS, FAMILY_IDS, WORKSPACE_ID, held_out_sets, reported_document
from nm_gym.envs.path_tracking import POSE_OBSERVATION_FIELDS, PA10PathTrackingEnv, make_workspace_env
from nm_gym.errors import NmGymError
from nm_gym.tasks import WORKSPACE_DISTRIBUTION, Task, load_task_set
from nm_gym.vector.family import PA10PathFamilyVectorEnv, make_workspace_vector_env

# Short workspace tasks (1 to 2 s): many new poses and planes in few steps.
SHORT_WORKSPACE = dataclasses.replace(WORKSPACE_DISTRIBUTION, duration_s=(1.0, 2.0), ramp_time_s=(0.0, 0.5), duration_step_s=0.5)


def test_the_id_is_a_family_benchmark_with_its_own_held_out_sets() -> None:
    assert WORKSPACE_ID in BENCHMARK_IDS and WORKSPACE_ID in FAMILY_IDS
    assert held_out_sets(WORKSPACE_ID) == ("workspace_validation", "workspace_test")
    with pytest.raises(NmGymError, match="not a task family"):
        held_out_sets("nm_gym/PA10MatchedTorque-v1")
    assert reported_document(WORKSPACE_ID) == "workspace_test"
    with pytest.raises(NmGymError, match="task_set"):
        reported_document(WORKSPACE_ID, "test")  # the path family's set is not this benchmark's
    env = gym.make(WORKSPACE_ID, task_set="test")  # the id's own test set under the short name
    _, info = env.reset(seed=0)
    assert info["task_index"] == 0 and Task.from_dict(info["task"]) == load_task_set("workspace_test")[0]
    env.close()


def test_drawn_tasks_vary_the_pose_and_the_plane() -> None:
    env = make_workspace_env()
    poses, tilts = set(), set()
    for seed in range(4):
        _, info = env.reset(seed=seed)
        poses.add(tuple(info["task"]["initial_qpos_deg"]))
        tilts.add(info["task"]["plane_tilt_rad"])
        assert WORKSPACE_DISTRIBUTION.contains(Task.from_dict(info["task"]))
    assert len(poses) == 4 and len(tilts) == 4
    env.close()


def test_the_pose_is_the_task_s_not_an_env_argument() -> None:
    with pytest.raises(NmGymError, match="set by the task"):
        PA10PathTrackingEnv(initial_qpos_deg=[20.0, -30.0, 0.0, 75.0, -10.0, -50.0, 20.0])
    with pytest.raises(NmGymError, match="set by the task"):
        make_workspace_env(plane_tilt_rad=0.2)


def test_vector_env_matches_single_envs_through_autoresets_to_new_poses() -> None:
    vec = make_workspace_vector_env(3, distribution=SHORT_WORKSPACE)
    ref = SyncVectorEnv([lambda: make_workspace_env(distribution=SHORT_WORKSPACE) for _ in range(3)])
    infos = lockstep(vec, ref, smooth(3, start=-0.6), 80, seed=9)
    poses = [{tuple(info["task"]["initial_qpos_deg"][i]) for info in infos} for i in range(3)]
    assert all(len(p) >= 2 for p in poses)
    vec.close()
    ref.close()


def test_a_batch_of_home_pose_and_workspace_tasks_masks_the_fields_the_home_tasks_lack() -> None:
    home = Task(torque_cap_nm=1.0, duration_s=2.0, ramp_time_s=0.5)
    moved = dataclasses.replace(load_task_set("workspace_test")[0], duration_s=2.0, ramp_time_s=0.5)
    vec = PA10PathFamilyVectorEnv(2)
    singles = [PA10PathTrackingEnv(task=home), PA10PathTrackingEnv(task=moved)]
    obs, info = vec.reset(seed=[1, 2], options={"task": [home, moved]})
    expected = [env.reset(seed=s) for env, s in zip(singles, (1, 2))]
    task = info["task"]
    assert task["_initial_qpos_deg"].tolist() == [False, True] and task["_plane_tilt_rad"].tolist() == [False, True]
    assert list(task["initial_qpos_deg"][1]) == list(moved.initial_qpos_deg) and task["initial_qpos_deg"][0] is None
    assert task["plane_tilt_rad"][1] == moved.plane_tilt_rad
    for k in range(6):
        for i, (o, _) in enumerate(expected):
            np.testing.assert_allclose(obs[i], o, rtol=1e-6, atol=1e-9, err_msg=f"step {k}, sub-env {i}")
        a = np.full((2, 1), -0.95, dtype=np.float32)  # slow: no cap crossed, no autoreset
        obs, _, terminated, *_ = vec.step(a)
        assert not terminated.any()
        expected = [env.step(a[i])[::4] for i, env in enumerate(singles)]
    vec.close()


def test_the_observation_ends_with_the_task_s_pose_and_tilt() -> None:
    env = make_workspace_env(task_set="test")
    obs, info = env.reset(seed=3)
    assert obs.shape == (54,) and env.observation_space.shape == (54,)
    assert [name for name, _, _ in env.observation_fields[-7:]] == [name for name, _, _ in POSE_OBSERVATION_FIELDS]
    task = Task.from_dict(info["task"])
    pose = [a for i, a in enumerate(task.initial_qpos_deg) if i != 2]
    np.testing.assert_array_equal(obs[-7:], np.array([*pose, task.plane_tilt_rad], dtype=np.float32))
    np.testing.assert_array_equal(env.step(np.array([-0.9], dtype=np.float32))[0][-7:], obs[-7:])  # constant in the episode
    assert obs[env.obs_index["preview_det_j_scaled_1"]] != 0.0  # and the preview before them
    home = PA10PathTrackingEnv(task_pose=True)
    np.testing.assert_array_equal(home.reset(seed=0)[0][-7:], np.array([15.0, -37.0, 80.0, 15.0, -45.0, -15.0, 0.0], dtype=np.float32))
    assert PA10PathTrackingEnv().observation_space.shape == (30,)  # the path family's as before
    with pytest.raises(NmGymError, match="task_pose"):
        PA10PathTrackingEnv(task_pose=1)
    env.close()


def test_a_workspace_observation_states_its_task_and_the_features_drop_any_named_field() -> None:
    from nm_gym.train.residual import ObservationFeatures, family_task_of_observation

    env = make_workspace_env(task_set="test")
    tasks = load_task_set("workspace_test")
    for i in (0, 7, 23):
        obs, _ = env.reset(options={"task_index": i})
        assert family_task_of_observation(obs) == tasks[i]  # the pose and tilt read back exactly
    preview = [name for name, _, _ in env.observation_fields if name.startswith("preview_")]
    features = ObservationFeatures(54, ["tracking_error", *preview, "pose_S1"], 1)
    assert features.n_features == 54 - 2 - len(preview) and "cap_margin" in [features.names[i] for i in features.keep]
    with pytest.raises(NmGymError, match="preview_det_j_5"):
        ObservationFeatures(54, ["preview_det_j_5"], 1)
    with pytest.raises(NmGymError, match="got 41"):
        family_task_of_observation(np.zeros(41))
    env.close()


def test_seed_medians_are_each_seed_s_median_over_tasks() -> None:
    from nm_gym.train.experiment import seed_medians

    scores = np.array([[0.5, 0.0, 0.6], [0.4, 0.2, 0.3]])  # 2 seeds x 3 tasks (a 0: over the cap)
    kept = (scores > 0.0).astype(np.float64)
    refs = [{"nm3": 0.25, "strongest": 0.5}, {"nm3": 0.2, "strongest": None}, {"nm3": 0.3, "strongest": 0.6}]
    out = seed_medians(scores, kept, refs, reps=200)
    np.testing.assert_allclose(out["over_nm3"]["per_seed"], [2.0, 1.0])  # medians of (2, 0, 2) and (1.6, 1, 1)
    np.testing.assert_allclose(out["over_strongest"]["per_seed"], [1.0, 0.65])  # the task without a rule left out
    assert out["over_strongest"]["n_tasks"] == 2
    np.testing.assert_allclose(out["over_ceiling"]["per_seed"], [0.5, 0.3])
    assert out["under_cap"] == {"per_seed": [2, 3], "median_seed": 2.5, "n_tasks": 3}


def test_natural_motion_moves_forward_on_either_branch_and_the_study_s_branch_is_as_written() -> None:
    from nm_gym.envs.circle_tracking import OBS_INDEX, PA10CircleTrackingEnv
    from nm_gym.policies import NaturalMotion, NaturalMotionPower

    negative = next(t for t in load_task_set("workspace_test") if t.start_det_sign < 0.0)
    env = PA10CircleTrackingEnv(**negative.env_kwargs())
    obs, _ = env.reset()
    assert obs[OBS_INDEX["det_j_scaled"]] < 0.0 and env.start_det_sign == -1.0  # the wrist's other side: det J < 0
    for policy in (NaturalMotion.from_env(env, 5.0), NaturalMotionPower.from_env(env, 2.0, 0.4)):
        assert policy.direction == -1.0 and policy.commanded_rate(obs[None, :])[0] > 0.0
    study = PA10CircleTrackingEnv()
    obs, _ = study.reset()
    nm = NaturalMotion.from_env(study, 7.76)
    assert nm.direction == 1.0 and nm.commanded_rate(obs[None, :])[0] == 7.76 * NaturalMotion.det_j_m3(obs[None, :])[0]
    with pytest.raises(NmGymError, match="direction"):
        NaturalMotion(1.0, direction=0.5)
    env.close()
    study.close()


def test_a_drawn_task_without_a_preview_is_redrawn_and_a_pinned_one_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    """A draw whose lap the preview's IK cannot follow (seen in training: d = 5 mm) is redrawn; the draws that pass are the same stream."""
    from nm_gym.envs import path_tracking
    from nm_gym.errors import UnreachablePathError

    plain = make_workspace_env()
    plain.reset(seed=11)
    first = plain.task  # the first draw of seed 11, which builds
    real, refused = path_tracking.build_table, []

    def failing_once(kin, path, q0, phase):  # type: ignore[no-untyped-def]
        if not refused:
            refused.append(True)
            raise NmGymError("the path crosses a singularity near q* = 1 rad")
        return real(kin, path, q0, phase)

    env = make_workspace_env()  # its constructor's placeholder task builds as before
    monkeypatch.setattr(path_tracking, "build_table", failing_once)
    env.reset(seed=11)
    assert refused and env.task != first  # the first draw refused, the next one taken
    again = make_workspace_env()
    again.reset(seed=11)
    assert again.task == first  # without a failure the stream is as before (the failing env's cache is its own)
    refused.clear()
    with pytest.raises(UnreachablePathError, match="has no preview"):
        PA10PathTrackingEnv(task=first, preview=True, task_pose=True)
