"""The task family and the matched-torque benchmark as vector envs, against SyncVectorEnv over their single envs.

The reference is ``gymnasium.vector.SyncVectorEnv`` over
:class:`~nm_gym.envs.path_tracking.PA10PathTrackingEnv` (or the matched-torque id's single
env): for the same seeds, options and actions every sub-env's observations (30 fields),
rewards, terminations, truncations and info (``task``, ``task_index`` and ``score`` among
them) must agree within the tolerances of tests/test_vector_env.py (:func:`compare`), through
autoresets that change a sub-env's task; with ``preview=True`` the 47 fields.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import SyncVectorEnv
from test_vector_env import ACCELERATORS, Mismatch, compare, smooth

from nm_gym.benchmarks import MATCHED_TORQUE_ID, PATH_FAMILY_ID, make_matched_torque
from nm_gym.envs.path_tracking import OBS_INDEX, OBS_INDEX_WITH_PREVIEW, PA10PathTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.tasks import Task, TaskDistribution, load_task_set
from nm_gym.vector import PA10CircleTrackingVectorEnv, PA10PathFamilyVectorEnv, SubEnvTask

# Short drawn tasks (1 to 2 s, ramps of 0 or 0.5 s): many episodes, so many new tasks, in few steps.
SHORT_TASKS = TaskDistribution(duration_s=(1.0, 2.0), ramp_time_s=(0.0, 0.5), duration_step_s=0.5)


def family(num_envs: int, accelerator: str = "numpy", **kwargs) -> tuple[PA10PathFamilyVectorEnv, SyncVectorEnv]:
    vec = PA10PathFamilyVectorEnv(num_envs, accelerator=accelerator, **kwargs)
    ref = SyncVectorEnv([lambda: PA10PathTrackingEnv(**kwargs) for _ in range(num_envs)])
    return vec, ref


def lockstep(
    vec: gym.vector.VectorEnv,
    ref: SyncVectorEnv,
    actions: Callable[[int, np.ndarray], np.ndarray],
    steps: int,
    **reset_kwargs,
) -> list[dict]:
    """Reset both alike, step both with the same actions comparing every output; the reference's step infos."""
    out_v, out_r = vec.reset(**reset_kwargs), ref.reset(**reset_kwargs)
    compare(-1, out_v, out_r)
    obs, infos = out_r[0], []
    for k in range(steps):
        a = actions(k, obs)
        out_v, out_r = vec.step(a), ref.step(a)
        compare(k, out_v, out_r)
        obs = out_r[0]
        infos.append(out_r[4])
    return infos


def _task_indices(infos: list[dict], i: int) -> list[int]:
    """Sub-env ``i``'s task index at each step, consecutive repeats merged."""
    seen = [int(info["task_index"][i]) for info in infos if info["_task_index"][i]]
    return [t for k, t in enumerate(seen) if k == 0 or t != seen[k - 1]]


# -- equivalence ----------------------------------------------------------------------------------
@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_drawn_tasks_match_through_autoresets_that_change_the_task(accelerator: str) -> None:
    """Every autoreset draws a sub-env's next task from its own generator, as the single env does."""
    vec, ref = family(3, accelerator, distribution=SHORT_TASKS)
    infos = lockstep(vec, ref, smooth(3, start=-0.6), 90, seed=5)
    tasks = [{info["task"]["radius_m"][i] for info in infos} for i in range(3)]
    assert all(len(t) >= 3 for t in tasks)  # at least three tasks met by each sub-env
    assert len(set.union(*tasks)) == sum(map(len, tasks))  # and no two sub-envs drew the same one


def test_perturbed_starts_of_drawn_tasks_come_from_each_sub_envs_generator_as_in_the_single_env() -> None:
    vec, ref = family(2, distribution=SHORT_TASKS, initial_qpos_noise_deg=1.0)
    infos = lockstep(vec, ref, smooth(2, start=-0.6, seed=3), 45, seed=11)
    assert all(len({info["task"]["radius_m"][i] for info in infos}) >= 2 for i in range(2))  # new tasks at autoresets


# -- preview=True: each sub-env's table, interpolated for the batch at once -------------------------
@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_the_preview_matches_the_single_env_through_autoresets_that_change_the_task(accelerator: str) -> None:
    vec, ref = family(3, accelerator, distribution=SHORT_TASKS, preview=True)
    assert vec.single_observation_space == ref.single_observation_space and vec.observation_space.shape == (3, 47)
    infos = lockstep(vec, ref, smooth(3, start=-0.6), 90, seed=5)
    assert all(len({info["task"]["radius_m"][i] for info in infos}) >= 3 for i in range(3))
    obs_v, *_ = vec.step(np.zeros((3, 1), np.float32))
    obs_r, *_ = ref.step(np.zeros((3, 1), np.float32))
    np.testing.assert_array_equal(obs_v, obs_r)  # the same table and q*: the same float32, here to the bit
    for i, env in enumerate(ref.envs):  # and each row's table is its twin's
        np.testing.assert_array_equal(vec._preview_values[i], env.unwrapped.preview_table.values)


def test_the_preview_of_a_held_out_set_and_of_perturbed_starts_matches_the_single_env() -> None:
    """Set tasks met again take their cached table; a perturbed start builds its own at every reset."""
    vec, ref = family(2, task_set="validation", preview=True)
    fast = np.ones((2, 1), np.float32)  # tasks 23 and 0 cross their caps by step 106: the next task follows
    infos = lockstep(vec, ref, lambda k, obs: fast, 110, seed=len(load_task_set("validation")) - 1)
    assert [len(set(info["task_index"][i] for info in infos)) for i in range(2)] == [2, 2]
    vec, ref = family(2, distribution=SHORT_TASKS, initial_qpos_noise_deg=1.0, preview=True)
    lockstep(vec, ref, smooth(2, start=-0.6, seed=3), 45, seed=11)


def test_the_comparison_catches_a_wrong_preview_field(monkeypatch: pytest.MonkeyPatch) -> None:
    vec, ref = family(2, task_set="test", preview=True)
    begin = vec._begin_episodes

    def wrong_curvature(*args) -> None:  # the deliberate bug: sub-env 1's tabulated curvature, 1 % off
        begin(*args)
        vec._preview_values[1, :, 1] *= 1.01

    monkeypatch.setattr(vec, "_begin_episodes", wrong_curvature)
    with pytest.raises(Mismatch, match="preview_curvature_1"):
        lockstep(vec, ref, lambda k, obs: np.zeros((2, 1), np.float32), 2, seed=0)


def test_make_vec_passes_preview_and_a_task_through_p_is_refused_naming_the_sub_env() -> None:
    envs = gym.make_vec(PATH_FAMILY_ID, num_envs=2, vectorization_mode="vector_entry_point", task_set="test", preview=True)
    assert envs.single_observation_space == PA10PathTrackingEnv(task_set="test", preview=True).observation_space
    obs, _ = envs.reset(seed=0)
    assert obs.shape == (2, 47) and np.all(obs[:, OBS_INDEX_WITH_PREVIEW["cap_margin"]] == 1.0)  # at rest
    through_p = Task(torque_cap_nm=1.0, singular_distance_m=0.0, start_phase_rad=3.0, duration_s=2.0, ramp_time_s=0.5)
    with pytest.raises(NmGymError, match=r"sub-env 1: task .* has no preview \(preview=True\): no preview of a path through P"):
        envs.reset(options={"task": [None, through_p]})


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_a_held_out_set_runs_in_order_from_the_seed_rule_and_on_at_autoresets(accelerator: str) -> None:
    """Seed s: sub-env i starts at task (s + i) mod n; the fast rate crosses each cap, so episodes end and the next task follows."""
    vec, ref = family(2, accelerator, task_set="validation")
    n = len(load_task_set("validation"))
    fast = np.ones((2, 1), np.float32)  # tasks 23 and 0 cross their caps by step 106
    infos = lockstep(vec, ref, lambda k, obs: fast, 110, seed=n - 1)
    assert [_task_indices(infos, i) for i in range(2)] == [[n - 1, 0], [0, 1]]
    assert any("score" in info for info in infos)  # the held-out tasks have references: ended episodes score (0 here)
    assert all(info["score"][info["_score"]].max() == 0.0 for info in infos if "score" in info)


def test_per_sub_env_task_options_and_a_reset_mask_match_the_single_env_reset_one_by_one() -> None:
    vec, ref = family(3, task_set="test")
    compare(
        -1, vec.reset(seed=[0, 0, 0], options={"task_index": [4, None, 7]}), _reset_each(ref, [0, 0, 0], [4, None, 7])
    )
    assert vec.task_index.tolist() == [4, 0, 7]  # None: the seed rule's task (0 mod 24)
    for k in range(3):
        a = np.full((3, 1), -0.5, np.float32)
        compare(k, vec.step(a), ref.step(a))
    mask = np.array([False, True, False])
    pinned = Task(torque_cap_nm=0.9, duration_s=3.0, ramp_time_s=1.0)  # the study's geometry (d None)
    out_v = vec.reset(options={"reset_mask": mask, "task": [None, pinned, None]})
    out_r = ref.reset(options={"reset_mask": mask.copy(), "task": pinned})
    compare(3, out_v, out_r)
    assert out_v[1]["task"]["singular_distance_m"].dtype == object  # None: the study's geometry
    assert "task_index" not in out_v[1]  # a pinned task has no index (and sub-env 1 is the only one reset)
    a = np.full((3, 1), -0.5, np.float32)
    out_v, out_r = vec.step(a), ref.step(a)
    compare(4, out_v, out_r)
    assert out_v[4]["_task_index"].tolist() == [True, False, True]
    assert out_v[0][1, OBS_INDEX["duration"]] == 3.0


def _reset_each(ref: SyncVectorEnv, seeds: list[int], indices: list[int | None]) -> tuple:
    """SyncVectorEnv's reset with each sub-env's own task_index option (it passes one options dict to all)."""
    infos: dict = {}
    obs = []
    for i, (env, seed, index) in enumerate(zip(ref.envs, seeds, indices)):
        o, info = env.reset(seed=seed, options=None if index is None else {"task_index": index})
        obs.append(o)
        infos = ref._add_info(infos, info, i)
    ref._observations = np.stack(obs)
    ref._autoreset_envs[:] = False
    return np.stack(obs), infos


def test_the_observation_holds_the_task_and_the_running_peak_over_the_cap() -> None:
    vec = PA10PathFamilyVectorEnv(2, task_set="test")
    vec.reset(seed=3)
    obs, _, _, _, info = vec.step(np.full((2, 1), 0.2, np.float32))
    for i, task in enumerate(load_task_set("test")[3:5]):
        expected = {
            "torque_cap": task.torque_cap_nm,
            "singular_distance": task.singular_distance_m,
            "path_semi_axis_x": task.semi_axes_m[0],
            "path_semi_axis_y": task.semi_axes_m[1],
            "duration": task.duration_s,
            "ramp_time": task.ramp_time_s,
            "peak_torque_over_cap": info["peak_joint_torque_nm"][i] / task.torque_cap_nm,
        }
        for name, value in expected.items():
            assert obs[i, OBS_INDEX[name]] == np.float32(value), name
        assert info["task"]["torque_cap_nm"][i] == task.torque_cap_nm and info["task_index"][i] == 3 + i


def test_a_sub_env_at_a_cap_ends_alone_and_its_new_task_leaves_the_others_alone() -> None:
    """Sub-env 1 runs fast into its cap; sub-envs 0 and 2 (slow) run on as a batch of their own would."""
    tasks = load_task_set("validation")[:3]
    vec = PA10PathFamilyVectorEnv(3, task_set="validation")
    alone = PA10PathFamilyVectorEnv(2, task_set="validation")
    vec.reset(seed=[0, 0, 0], options={"task_index": [0, 1, 2]})
    alone.reset(seed=[0, 0], options={"task_index": [0, 2]})
    ended = False
    for _ in range(110):  # task 1 at the fast rate crosses its cap at step 106
        obs, _, term, _, info = vec.step(np.array([[-0.9], [1.0], [-0.9]], np.float32))
        obs_alone, _, term_alone, _, _ = alone.step(np.full((2, 1), -0.9, np.float32))
        ended |= bool(term[1])
        np.testing.assert_array_equal(obs[[0, 2]], obs_alone)
        assert not term[[0, 2]].any() and not term_alone.any()
    # Its next task is the set's next from its own place (0: a pinned task_index does not move it, as in the single env).
    assert ended and info["task_index"][1] == 0 and tasks[1].torque_cap_nm != tasks[0].torque_cap_nm


def test_the_comparison_catches_a_wrong_task_field(monkeypatch: pytest.MonkeyPatch) -> None:
    vec, ref = family(2, task_set="test")
    begin = vec._begin_episodes

    def wrong_semi_axis(*args) -> None:  # the deliberate bug: sub-env 1's semi-axis field, 1 % off
        begin(*args)
        vec._task_obs[1, OBS_INDEX["path_semi_axis_x"] - 23] *= 1.01

    monkeypatch.setattr(vec, "_begin_episodes", wrong_semi_axis)
    with pytest.raises(Mismatch, match="path_semi_axis_x"):
        lockstep(vec, ref, lambda k, obs: np.zeros((2, 1), np.float32), 2, seed=0)


# -- the registered ids ---------------------------------------------------------------------------
def test_make_vec_reaches_the_family_and_matched_torque_vector_envs() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        envs = gym.make_vec(PATH_FAMILY_ID, num_envs=2, vectorization_mode="vector_entry_point", task_set="test")
        matched = gym.make_vec(MATCHED_TORQUE_ID, num_envs=3, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, PA10PathFamilyVectorEnv) and envs.num_envs == 2
    assert envs.single_observation_space == PA10PathTrackingEnv(task_set="test").observation_space
    assert type(matched.unwrapped) is PA10CircleTrackingVectorEnv and matched.num_envs == 3
    assert matched.unwrapped.params == make_matched_torque(**gym.spec(MATCHED_TORQUE_ID).kwargs).params


def test_the_matched_torque_vector_env_ends_and_scores_as_its_single_env() -> None:
    single = lambda: gym.make(MATCHED_TORQUE_ID).unwrapped  # noqa: E731
    vec = gym.make_vec(MATCHED_TORQUE_ID, num_envs=2, vectorization_mode="vector_entry_point")
    rates = np.array([single().rate_to_action(0.279), single().rate_to_action(4.0)], np.float32)
    infos = lockstep(vec, SyncVectorEnv([single, single]), lambda k, obs: rates, 120, seed=0)
    ends = [info for info in infos if "score" in info]
    # 4 rad/s crosses the cap (at step 117): that episode ends and scores 0
    assert len(ends) == 1 and ends[0]["joint_torque_limit"][1] and ends[0]["score"][1] == 0.0
    assert ends[0]["_score"].tolist() == [False, True]


def test_a_matched_torque_vector_env_of_another_task_warns_and_reports_no_score() -> None:
    with pytest.warns(UserWarning, match="not the benchmark task"):
        vec = gym.make_vec(
            MATCHED_TORQUE_ID, num_envs=2, vectorization_mode="vector_entry_point", duration=2.0, ramp_time=0.5
        )
    assert vec.unwrapped.params.score_ceiling_m is None and vec.unwrapped.params.duration == 2.0
    vec.reset(seed=0)
    term = np.zeros(2, bool)
    while not term.all():
        _, _, term, _, info = vec.step(np.full((2, 1), -1.0, np.float32))  # at rest: the episode runs to its end
    assert info["time_s"][0] == pytest.approx(2.0) and "score" not in info


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_the_accelerator_is_a_make_vec_keyword(accelerator: str) -> None:
    envs = gym.make_vec(PATH_FAMILY_ID, num_envs=2, vectorization_mode="vector_entry_point", accelerator=accelerator)
    assert envs.unwrapped.tracker.accelerator == accelerator


# -- bad input ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs",
    [{"task_set": "train"}, {"task_set": "test", "task": {"torque_cap_nm": 1.0}}, {"radius": 0.1}, {"score_ceiling_m": 1.0},
     {"no_such": 1}, {"distribution": {"duration_s": (3.0, 1.0)}}, {"preview": 1}, {"preview": "yes"}],
)  # fmt: skip
def test_what_the_single_family_env_refuses_the_vector_env_refuses_with_its_message(kwargs: dict) -> None:
    with pytest.raises(NmGymError) as single:
        PA10PathTrackingEnv(**kwargs)
    with pytest.raises(NmGymError) as vector:
        PA10PathFamilyVectorEnv(2, **kwargs)
    assert str(vector.value) == str(single.value)


def test_bad_reset_options_name_the_sub_env_and_change_no_task() -> None:
    vec = PA10PathFamilyVectorEnv(3, task_set="test")
    vec.reset(seed=0)
    before = vec.task_index.copy()
    with pytest.raises(NmGymError) as single:
        PA10PathTrackingEnv(task_set="test").reset(options={"task_index": 99})
    with pytest.raises(NmGymError) as vector:
        vec.reset(options={"task_index": [1, 2, 99]})
    assert str(vector.value) == f"sub-env 2: {single.value}"
    np.testing.assert_array_equal(vec.task_index, before)
    with pytest.raises(NmGymError, match="3 values"):
        vec.reset(options={"task_index": [1, 2]})
    with pytest.raises(NmGymError, match="sub-env 0: unknown reset options"):
        vec.reset(options={"tasks": 1})
    with pytest.raises(NmGymError, match="sub-env 0: reset option 'task_index' needs"):
        PA10PathFamilyVectorEnv(1).reset(options={"task_index": 0})
    with pytest.raises(NmGymError, match="chooses each sub-env's task"):
        vec.set_task(0, SubEnvTask.from_env(vec.single_env))
