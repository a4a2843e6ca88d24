"""Tasks: validation at construction, the env's kwargs, JSON, the distribution and the held-out sets."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nm_gym import path as path_module
from nm_gym import tasks as tasks_module
from nm_gym.envs import circle_tracking
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.errors import NmGymError, UnreachablePathError
from nm_gym.model import HOME_QPOS_DEG
from nm_gym.params import EnvParams
from nm_gym.tasks import (
    TASK_REWARD_KWARGS,
    TASK_SET_DISTRIBUTIONS,
    TASK_SET_SEEDS,
    TASK_SETS,
    WORKSPACE_DISTRIBUTION,
    Task,
    TaskDistribution,
    draw_task_set,
    load_task_set,
)

# The path engineer's env arguments; tasks off the study's geometry need them.
HAS_PATH_ARGS = {"path_shape", "ellipse_ratio", "singular_distance_m", "start_phase_rad"} <= set(EnvParams.field_names())
needs_path_args = pytest.mark.skipif(not HAS_PATH_ARGS, reason="the env has no singular_distance_m/path_shape/start_phase_rad yet")

SHORT = {"duration_s": 20.0, "ramp_time_s": 5.0}


# -- construction ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"torque_cap_nm": 0.0}, "torque_cap_nm"),
        ({"torque_cap_nm": True}, "torque_cap_nm"),
        ({"torque_cap_nm": "1"}, "torque_cap_nm"),
        ({"torque_cap_nm": math.nan}, "torque_cap_nm"),
        ({"torque_cap_nm": 1.0, "path_shape": "square"}, "'square'"),
        ({"torque_cap_nm": 1.0, "radius_m": -0.1}, "radius_m"),
        ({"torque_cap_nm": 1.0, "ellipse_ratio": 0.8}, "ellipse_ratio"),
        ({"torque_cap_nm": 1.0, "path_shape": "ellipse", "ellipse_ratio": 0.0}, "ellipse_ratio"),
        ({"torque_cap_nm": 1.0, "singular_distance_m": -0.001}, "-0.001"),
        ({"torque_cap_nm": 1.0, "start_phase_rad": math.inf}, "start_phase_rad"),
        ({"torque_cap_nm": 1.0, "duration_s": 20.0, "ramp_time_s": 11.0}, "ramp_time"),
        ({"torque_cap_nm": 1.0, "duration_s": 20.01}, "duration"),
    ],
)
def test_bad_fields_are_rejected_naming_them(fields: dict, named: str) -> None:
    with pytest.raises(NmGymError, match=named.replace("(", r"\(")):
        Task(**fields)


def test_a_path_out_of_reach_is_rejected_at_construction() -> None:
    with pytest.raises(UnreachablePathError, match="cannot be followed"):
        Task(torque_cap_nm=1.0, radius_m=0.9, **SHORT)


def test_env_kwargs_build_the_tasks_env() -> None:
    task = Task(torque_cap_nm=0.8, radius_m=0.15, **SHORT)
    kwargs = task.env_kwargs()
    # The study's path arguments are left to the env's defaults.
    assert set(kwargs) == {"radius", "duration", "ramp_time", "joint_torque_limits", *TASK_REWARD_KWARGS}
    params = EnvParams.from_kwargs(kwargs)
    assert (params.radius, params.duration, params.ramp_time) == (0.15, 20.0, 5.0)
    np.testing.assert_array_equal(params.joint_torque_limits_nm, np.full(6, 0.8))
    assert {k: getattr(params, k) for k in TASK_REWARD_KWARGS} == TASK_REWARD_KWARGS


@needs_path_args
def test_env_kwargs_carry_the_path_arguments() -> None:
    task = Task(torque_cap_nm=0.8, path_shape="ellipse", ellipse_ratio=1.2, singular_distance_m=0.02, start_phase_rad=math.pi, **SHORT)
    kwargs = task.env_kwargs()
    assert kwargs["path_shape"] == "ellipse" and kwargs["ellipse_ratio"] == 1.2
    assert kwargs["singular_distance_m"] == 0.02 and kwargs["start_phase_rad"] == math.pi
    EnvParams.from_kwargs(kwargs)


@needs_path_args
def test_a_singular_start_is_rejected_and_a_path_through_p_accepted() -> None:
    with pytest.raises(NmGymError, match="cannot be followed"):
        Task(torque_cap_nm=1.0, singular_distance_m=0.0, start_phase_rad=0.0, **SHORT)  # starts at P
    Task(torque_cap_nm=1.0, singular_distance_m=0.0, start_phase_rad=math.pi, **SHORT)  # meets P later


def test_json_round_trip_and_bad_dicts() -> None:
    task = Task(torque_cap_nm=0.8, radius_m=0.15, **SHORT)
    again = Task.from_dict(json.loads(json.dumps(task.to_dict())))
    assert again == task and again.key() == task.key()
    with pytest.raises(NmGymError, match="unknown task fields"):
        Task.from_dict({**task.to_dict(), "colour": "red"})
    with pytest.raises(NmGymError, match="torque_cap_nm"):
        Task.from_dict({"radius_m": 0.2})
    with pytest.raises(NmGymError, match="mapping"):
        Task.from_dict([1, 2])


def test_a_task_geometry_is_checked_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Validating a task caches its path and start (what the env's constructor checks); a new cap on the
    same path reuses them, a new path is checked."""
    Task(torque_cap_nm=0.62, **SHORT)
    calls = []
    real = circle_tracking.PA10CircleTrackingEnv._checked_geometry

    def counted(self):  # type: ignore[no-untyped-def]
        calls.append(self.params)
        return real(self)

    monkeypatch.setattr(circle_tracking.PA10CircleTrackingEnv, "_checked_geometry", counted)
    Task(torque_cap_nm=0.62, **SHORT)
    Task(torque_cap_nm=0.63, **SHORT)  # another cap, the same path and start
    assert calls == []
    Task(torque_cap_nm=0.63, radius_m=0.171, **SHORT)  # a new path is checked
    assert len(calls) == 1
    env = PA10CircleTrackingEnv.from_params(EnvParams.from_kwargs(Task(torque_cap_nm=0.64, radius_m=0.171, **SHORT).env_kwargs()))
    assert len(calls) == 1 and env.params.joint_torque_limits == 0.64  # the env reuses the cached geometry


# -- the fast construction checks (check_lap's coarse pass, the predicted start move) ------------
def _coarse_rows(env: PA10CircleTrackingEnv) -> tuple[np.ndarray, np.ndarray]:
    """q* (rad) of the coarse pass's samples over one lap from the start, and its joint rows there."""
    n = math.ceil(2.0 * math.pi / circle_tracking._COARSE_CHECK_STEP_RAD) + 1
    grid = np.linspace(env.params.start_phase_rad, env.params.start_phase_rad + 2.0 * math.pi, n)
    rows = path_module.joint_path(
        env.kin,
        env.path,
        env.start_qpos_rad,
        grid,
        None,
        max_joint_step_rad=path_module.COARSE_CHECK_MAX_JOINT_STEP_RAD,
        max_p_distance_fraction=path_module.COARSE_CHECK_P_DISTANCE_FRACTION,
        ik_tol_m=path_module.COARSE_CHECK_IK_TOL_M,
    )
    return grid, rows


@needs_path_args
@pytest.mark.parametrize("d_m", [None, 0.005, 5e-4])
def test_the_coarse_lap_is_the_fine_joint_path_near_and_far_from_p(d_m: float | None) -> None:
    env = PA10CircleTrackingEnv(singular_distance_m=d_m, start_phase_rad=math.pi)
    grid, coarse = _coarse_rows(env)
    fine_grid = np.union1d(np.linspace(math.pi, 3.0 * math.pi, 721), grid)  # the fine check's 0.5 deg steps
    fine = path_module.joint_path(env.kin, env.path, env.start_qpos_rad, fine_grid, None, max_joint_step_rad=path_module.MAX_JOINT_STEP_RAD)
    # The coarse pass solves IK to 1e-9 (COARSE_CHECK_IK_TOL_M): its rows are ~7e-9 rad off the fine ones, on the same branch.
    np.testing.assert_allclose(coarse, fine[np.searchsorted(fine_grid, grid)], rtol=0.0, atol=1e-7)
    assert path_module._coarse_lap_passes(env.kin, env.path, env.start_qpos_rad, math.pi, env.joint_range_rad, circle_tracking._COARSE_CHECK_STEP_RAD)


def _count_joint_paths(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []
    real = path_module.joint_path
    monkeypatch.setattr(path_module, "joint_path", lambda *a, **k: calls.append(len(a[3])) or real(*a, **k))
    return calls


def _lap_check(env: PA10CircleTrackingEnv, joint_range_rad: np.ndarray) -> None:
    path_module.check_lap(
        env.kin,
        env.path,
        env.start_qpos_rad,
        env.params.start_phase_rad,
        joint_range_rad,
        circle_tracking._NOMINAL_CHECK_STEP_RAD,
        coarse_step_rad=circle_tracking._COARSE_CHECK_STEP_RAD,
    )


def test_near_a_joint_limit_the_fine_check_decides(monkeypatch: pytest.MonkeyPatch) -> None:
    env = PA10CircleTrackingEnv()
    _, rows = _coarse_rows(env)
    lo, hi = rows.min(axis=0), rows.max(axis=0)
    calls = _count_joint_paths(monkeypatch)
    _lap_check(env, np.column_stack((lo - 1.0, hi + 1.0)))  # far inside: the coarse pass alone
    assert calls == [46]
    calls.clear()
    _lap_check(env, np.column_stack((lo - 0.05, hi + 0.05)))  # inside, but within the margin: the fine check passes it
    assert calls == [46, 721]
    calls.clear()
    with pytest.raises(UnreachablePathError, match="outside their limits"):
        _lap_check(env, np.column_stack((lo - 1.0, hi - 1e-3)))  # a joint past its limit: rejected by the fine check
    assert calls == [46, 721]


def test_near_an_elbow_or_wrist_singularity_the_fine_check_decides(monkeypatch: pytest.MonkeyPatch) -> None:
    env = PA10CircleTrackingEnv()
    monkeypatch.setattr(path_module, "COARSE_CHECK_MIN_DET_J_OVER_AXIS_DISTANCE_M2", 0.16)  # above the study's start's 0.155 m^2
    calls = _count_joint_paths(monkeypatch)
    _lap_check(env, env.joint_range_rad)
    assert calls == [46, 721]


@needs_path_args
def test_a_path_through_p_is_checked_finely(monkeypatch: pytest.MonkeyPatch) -> None:
    env = PA10CircleTrackingEnv(singular_distance_m=0.0, start_phase_rad=math.pi)
    calls = _count_joint_paths(monkeypatch)
    _lap_check(env, env.joint_range_rad)
    assert len(calls) == 2 and 46 not in calls  # the two fine runs either side of P, no coarse pass


@needs_path_args
@pytest.mark.parametrize(("d_m", "phase_rad"), [(0.005, math.pi), (0.08, 2.0), (None, 4.5)])
def test_the_predicted_start_move_is_the_fine_one(d_m: float | None, phase_rad: float) -> None:
    env = PA10CircleTrackingEnv(singular_distance_m=d_m, start_phase_rad=phase_rad)
    path = env.path
    fine = path_module.move_tip(env.kin, env._q0_nominal, path.position(phase_rad), path.rot_base_tip, path.singular_point_m)
    np.testing.assert_allclose(env.start_qpos_rad, fine, rtol=0.0, atol=1e-9)


# -- the distribution -----------------------------------------------------------------------------
def test_draws_lie_in_the_documented_ranges() -> None:
    dist = TaskDistribution()
    rng = np.random.default_rng(0)
    draws = [dist._draw(rng) for _ in range(400)]
    for name in ("radius_m", "start_phase_rad", "duration_s", "ramp_time_s", "torque_cap_nm", "singular_distance_m"):
        lo, hi = getattr(dist, name)
        values = np.array([d[name] for d in draws])
        assert lo - 1e-9 <= values.min() and values.max() <= hi + 1e-9, name
        assert values.max() - values.min() > 0.5 * (hi - lo), name  # the range is used, not one value
    ellipses = [d for d in draws if d["path_shape"] == "ellipse"]
    assert 0.4 < len(ellipses) / len(draws) < 0.6
    assert all(0.7 <= d["ellipse_ratio"] <= 1.3 for d in ellipses)
    assert all(d["ellipse_ratio"] == 1.0 for d in draws if d["path_shape"] == "circle")
    # d is log-uniform: its log's median is the middle of the log range.
    logs = np.log([d["singular_distance_m"] for d in draws])
    assert abs(np.median(logs) - 0.5 * (math.log(0.005) + math.log(0.10))) < 0.3
    # Durations are whole seconds, ramps at most half of them.
    assert all(d["duration_s"] == round(d["duration_s"]) and d["ramp_time_s"] <= 0.5 * d["duration_s"] for d in draws)


def test_draws_are_reproducible_from_the_seed() -> None:
    dist = TaskDistribution()
    a = [dist._draw(np.random.default_rng(7)) for _ in range(3)]
    b = [dist._draw(np.random.default_rng(7)) for _ in range(3)]
    c = dist._draw(np.random.default_rng(8))
    assert a == b and c != a[0]


def test_sample_gives_up_naming_the_reason() -> None:
    dist = TaskDistribution(radius_m=(0.9, 1.0), ellipse_probability=0.0, singular_distance_m=(0.07, 0.0702))
    with pytest.raises(NmGymError, match="no valid task in 2 draws"):
        dist.sample(np.random.default_rng(0), max_draws=2)
    with pytest.raises(NmGymError, match="Generator"):
        dist.sample(0)


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"radius_m": (0.2, 0.1)}, "radius_m"),
        ({"radius_m": (0.0, 0.1)}, "radius_m"),
        ({"torque_cap_nm": 1.0}, "torque_cap_nm"),
        ({"ellipse_probability": 1.5}, "ellipse_probability"),
        ({"duration_step_s": 0.03}, "duration_step_s"),
        ({"ramp_time_s": (-1.0, 2.0)}, "ramp_time_s"),
    ],
)
def test_bad_distributions_are_rejected(fields: dict, named: str) -> None:
    with pytest.raises(NmGymError, match=named):
        TaskDistribution(**fields)


def test_distribution_dict_round_trip() -> None:
    dist = TaskDistribution(radius_m=(0.15, 0.2), ellipse_probability=0.25)
    assert TaskDistribution.from_dict(json.loads(json.dumps(dist.to_dict()))) == dist
    with pytest.raises(NmGymError, match="unknown TaskDistribution fields"):
        TaskDistribution.from_dict({"colour": (0, 1)})


@needs_path_args
def test_sampled_tasks_pass_and_lie_inside() -> None:
    dist = TaskDistribution()
    rng = np.random.default_rng(3)
    for _ in range(2):
        task = dist.sample(rng)
        assert dist.contains(task)


# -- held-out sets --------------------------------------------------------------------------------
def test_unknown_task_set_is_rejected(tmp_path) -> None:
    with pytest.raises(NmGymError, match="validation"):
        load_task_set("training")
    bad = tmp_path / "x.json"
    bad.write_text('{"format": 99, "tasks": []}')
    with pytest.raises(NmGymError, match="format"):
        load_task_set(bad)


@needs_path_args
@pytest.mark.slow
def test_held_out_sets_are_the_seeded_draws_inside_the_distribution() -> None:
    loaded = {name: load_task_set(name) for name in TASK_SETS}
    for name, tasks in loaded.items():
        dist = TASK_SET_DISTRIBUTIONS[name]
        assert len(tasks) == tasks_module.TASK_SET_SIZES.get(name, tasks_module.TASK_SET_SIZE)
        assert all(dist.contains(t) for t in tasks)
        assert tasks == draw_task_set(len(tasks), TASK_SET_SEEDS[name], dist)
    keys = [{t.key() for t in tasks} for tasks in loaded.values()]
    assert all(not a & b for i, a in enumerate(keys) for b in keys[i + 1 :])  # no task in two sets


@needs_path_args
def test_workspace_sets_vary_the_pose_and_plane_and_the_family_draws_neither() -> None:
    workspace = load_task_set("workspace_test")
    assert all(t.initial_qpos_deg is not None for t in workspace)
    assert len({t.initial_qpos_deg for t in workspace}) == len(workspace)
    assert min(t.plane_tilt_rad for t in workspace) < -0.2 and max(t.plane_tilt_rad for t in workspace) > 0.2
    assert {a[5] < 0.0 for a in (t.initial_qpos_deg for t in workspace)} == {True, False}  # both wrist sides
    assert {a[1] < 0.0 for a in (t.initial_qpos_deg for t in workspace)} == {True, False}  # both shoulder sides
    assert all(WORKSPACE_DISTRIBUTION.contains(t) for t in load_task_set("test"))  # the home pose and the plane lie inside its ranges
    assert not any(TaskDistribution().contains(t) for t in workspace)
    for t in workspace[:3]:  # the path lies where the pose puts it: its closest approach is the task's
        env = PA10CircleTrackingEnv(**t.env_kwargs())
        assert env.path.closest_approach_m == pytest.approx(t.singular_distance_m, abs=1e-12)
        assert tuple(env.path.centre_m) == pytest.approx(t.path_centre_m, abs=1e-15)
        env.close()


def test_workspace_fields_are_validated_and_left_out_at_their_defaults() -> None:
    home = Task(torque_cap_nm=1.0, initial_qpos_deg=HOME_QPOS_DEG)
    assert home.initial_qpos_deg is None and home == Task(torque_cap_nm=1.0)  # the home pose is stored as None
    assert "initial_qpos_deg" not in home.to_dict() and "plane_tilt_rad" not in home.to_dict()
    tilted = Task(torque_cap_nm=1.0, plane_tilt_rad=0.3)
    assert tilted.env_kwargs()["plane_tilt_rad"] == 0.3 and Task.from_dict(tilted.to_dict()) == tilted
    for bad in ((1.0, 2.0), "abc", (0.0,) * 6 + (float("nan"),)):
        with pytest.raises(NmGymError, match="initial_qpos_deg"):
            Task(torque_cap_nm=1.0, initial_qpos_deg=bad)
    with pytest.raises(NmGymError, match="plane_tilt_rad"):
        Task(torque_cap_nm=1.0, plane_tilt_rad=2.0)
    with pytest.raises(NmGymError, match="S3"):
        Task(torque_cap_nm=1.0, initial_qpos_deg=(15.0, -37.0, 5.0, 80.0, 15.0, -45.0, -15.0))
    for bad_dist in ({"pose_deg": ((0, 1),) * 5}, {"pose_sides": (True,) * 5}, {"plane_tilt_rad": (-2.0, 0.0)}, {"pose_deg": ((2, 1),) * 6}):
        with pytest.raises(NmGymError):
            TaskDistribution(**bad_dist)
    assert TaskDistribution.from_dict(WORKSPACE_DISTRIBUTION.to_dict()) == WORKSPACE_DISTRIBUTION
    assert "pose_deg" not in TaskDistribution().to_dict()  # the family's dict is as its sets wrote it


def test_a_workspace_draw_takes_the_family_draw_s_numbers_first() -> None:
    family = TaskDistribution()._draw(np.random.default_rng(5))
    workspace = WORKSPACE_DISTRIBUTION._draw(np.random.default_rng(5))
    assert {k: workspace[k] for k in family} == family
    assert set(workspace) - set(family) == {"initial_qpos_deg", "plane_tilt_rad"}
    assert workspace["initial_qpos_deg"][2] == 0.0


@needs_path_args
def test_draw_command_writes_a_loadable_set(tmp_path) -> None:
    out = tmp_path / "v.json"
    assert tasks_module.main(["--set", "validation", "--n", "2", "--out", str(out)]) == 0
    tasks = load_task_set(out)
    assert tasks == draw_task_set(2, TASK_SET_SEEDS["validation"])
    before = out.read_text()
    with pytest.raises(SystemExit) as refused:  # an existing file needs --force
        tasks_module.main(["--set", "validation", "--n", "1", "--out", str(out)])
    assert refused.value.code == 2 and out.read_text() == before
    assert tasks_module.main(["--set", "validation", "--n", "1", "--out", str(out), "--force"]) == 0
    assert len(load_task_set(out)) == 1
    for argv in (["--set", "validation"], ["--set", "test", "--n", "0", "--out", str(tmp_path / "x.json")]):
        with pytest.raises(SystemExit) as bad:  # no default into the package; sizes bounded
            tasks_module.main(argv)
        assert bad.value.code == 2
