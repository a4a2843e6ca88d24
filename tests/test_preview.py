"""nm_gym.preview: the table along one lap against exact IK, its periodicity, its samples and its batched lookup.

The independent source is exact IK at the path position itself (:func:`exact_quantities`:
Newton's solution there, det J, ``J^-1 t*`` and the curvature computed at that pose), and
IK continuation through every sample (:func:`nm_gym.path.joint_path`) for the table's poses.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nm_gym import preview
from nm_gym.envs.path_tracking import PA10PathTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.kinematics import PA10Kinematics, solve_ik
from nm_gym.path import MAX_JOINT_STEP_RAD, PERIOD_RAD, EllipsePath, joint_path
from nm_gym.preview import (
    PREVIEW_QUANTITIES,
    TABLE_ROWS,
    TABLE_SAMPLES,
    PreviewTable,
    build_table,
    interpolate_rows,
    sample_offsets,
)
from nm_gym.tasks import Task, TaskDistribution

SHORT = {"duration_s": 20.0, "ramp_time_s": 5.0}
TASKS = {
    "study": Task(torque_cap_nm=1.0, **SHORT),
    "circle 0.005 m from P": Task(torque_cap_nm=1.0, singular_distance_m=0.005, radius_m=0.24, start_phase_rad=2.0, **SHORT),
    "ellipse 0.005 m from P": Task(
        torque_cap_nm=1.0, path_shape="ellipse", radius_m=0.12, ellipse_ratio=0.7, singular_distance_m=0.005, start_phase_rad=3.0, **SHORT
    ),
    "wide ellipse": Task(
        torque_cap_nm=1.0, path_shape="ellipse", radius_m=0.24, ellipse_ratio=1.3, singular_distance_m=0.1, start_phase_rad=-1.6, **SHORT
    ),
    "drawn": TaskDistribution().sample(np.random.default_rng(7)),
}
# Largest interpolation error, relative to the exact value, of det J, the curvature and the two
# demands (about twice what 33 tasks measured: 0.036 %, 0.22 %, 0.15 %, 0.15 %; module docstring).
ERROR_BOUNDS = {"det_j": 1e-3, "curvature": 5e-3, "demand_inv": 3e-3, "demand_adj": 3e-3}


@pytest.fixture(scope="module")
def env() -> PA10PathTrackingEnv:
    return PA10PathTrackingEnv(task=TASKS["study"])


@pytest.fixture(scope="module")
def kin(env: PA10PathTrackingEnv) -> PA10Kinematics:
    return PA10Kinematics(env.base_env.model)


@pytest.fixture(scope="module")
def tables(env: PA10PathTrackingEnv, kin: PA10Kinematics) -> dict[str, tuple[EllipsePath, np.ndarray, PreviewTable]]:
    """Each task's path, start pose and table (the base env's path and nominal start for the task)."""
    out = {}
    for name, task in TASKS.items():
        env.reset(options={"task": task})
        base = env.base_env
        table = build_table(kin, base.path, base.start_qpos_rad, base.params.start_phase_rad)
        out[name] = (base.path, base.start_qpos_rad, table)
    return out


def exact_quantities(kin: PA10Kinematics, path: EllipsePath, table: PreviewTable, q_star_rad: float) -> np.ndarray:
    """The PREVIEW_QUANTITIES (4,) at ``q_star_rad`` from exact IK: Newton's solution from the table's poses interpolated linearly."""
    u = float(np.mod(q_star_rad - table.start_phase_rad, PERIOD_RAD))
    guess = np.array([np.interp(u, table.offsets_rad, table.joint_rad[:, j]) for j in range(6)])
    solve_ik(kin, path.position(q_star_rad), path.rot_base_tip, guess)
    jac = kin.jacobian()
    det = float(np.linalg.det(jac))
    demand = float(np.max(np.abs(np.linalg.solve(jac, path.t_star(q_star_rad)))))
    t, t_dot = path.tangent(q_star_rad), path.tangent_derivative(q_star_rad)
    curvature = float(np.linalg.norm(np.cross(t, t_dot)) / np.linalg.norm(t) ** 3)
    return np.array([det, curvature, demand, abs(det) * demand])


# -- against exact IK -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(TASKS))
def test_interpolation_errs_within_its_bound_at_random_path_positions(name: str, tables, kin: PA10Kinematics) -> None:
    path, _, table = tables[name]
    rng = np.random.default_rng(len(name))
    # Uniform over the lap (on other laps too) and about P (q* = 0), where the demand peaks.
    q = np.concatenate((rng.uniform(-2.0 * PERIOD_RAD, 2.0 * PERIOD_RAD, 60), rng.normal(0.0, 0.05, 40)))
    estimate = table.at(q)
    exact = np.array([exact_quantities(kin, path, table, float(s)) for s in q])
    error = np.abs(estimate - exact) / np.abs(exact)
    for j, quantity in enumerate(PREVIEW_QUANTITIES):
        assert error[:, j].max() < ERROR_BOUNDS[quantity], (quantity, error[:, j].max())
    assert np.all(np.sign(estimate[:, 0]) == np.sign(exact[:, 0]))


@pytest.mark.parametrize("name", ["study", "ellipse 0.005 m from P"])
def test_the_samples_are_exact_and_their_poses_the_continuations(name: str, tables, kin: PA10Kinematics) -> None:
    """At the samples no interpolation: the values are exact IK's, the poses IK continuation's through every sample."""
    path, q0, table = tables[name]
    q_star = table.start_phase_rad + table.offsets_rad
    continued = joint_path(kin, path, q0, q_star, max_joint_step_rad=MAX_JOINT_STEP_RAD)
    np.testing.assert_allclose(table.joint_rad, continued, rtol=0.0, atol=1e-9)
    at_samples = table.at(q_star)
    exact = np.array([exact_quantities(kin, path, table, float(s)) for s in q_star[::4]])
    np.testing.assert_allclose(at_samples[::4], exact, rtol=1e-9)


def test_the_tabulated_rows_are_det_j_the_curvature_and_adj_j_t_star(tables, kin: PA10Kinematics) -> None:
    path, _, table = tables["circle 0.005 m from P"]
    assert table.values.shape == (TABLE_SAMPLES + 1, len(TABLE_ROWS)) and table.joint_rad.shape == (TABLE_SAMPLES + 1, 6)
    for k in (0, 17, 128, 255):
        s = table.start_phase_rad + table.offsets_rad[k]
        kin.set_qpos(table.joint_rad[k])
        jac = kin.jacobian().copy()
        det = np.linalg.det(jac)
        adj = det * np.linalg.inv(jac)
        np.testing.assert_allclose(adj @ jac, det * np.eye(6), atol=1e-14)  # J adj(J) = det(J) I
        np.testing.assert_allclose(table.values[k, 2:], adj @ path.t_star(s), rtol=1e-9, atol=1e-15)
        assert table.values[k, 0] == pytest.approx(det, rel=1e-12)
        assert table.values[k, 1] == pytest.approx(1.0 / 0.24, rel=1e-12)  # a circle's curvature is 1 / r


# -- one lap, periodic ----------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(TASKS))
def test_the_table_is_periodic_in_q_star(name: str, tables) -> None:
    _, q0, table = tables[name]
    np.testing.assert_array_equal(table.values[-1], table.values[0])
    np.testing.assert_array_equal(table.joint_rad[-1], q0)
    assert table.offsets_rad[0] == 0.0 and table.offsets_rad[-1] == PERIOD_RAD
    rng = np.random.default_rng(0)
    q = rng.uniform(-10.0, 10.0, 50)
    np.testing.assert_allclose(table.at(q + PERIOD_RAD), table.at(q), rtol=1e-12)
    np.testing.assert_allclose(table.at(q - 3.0 * PERIOD_RAD), table.at(q), rtol=1e-11)
    s0 = table.start_phase_rad  # the seam: just before the start is the end of the lap
    np.testing.assert_allclose(table.at([s0 - 1e-9]), table.at([s0 + 1e-9]), rtol=1e-6)


def test_a_lap_whose_joints_do_not_return_is_refused(monkeypatch: pytest.MonkeyPatch, tables, kin: PA10Kinematics) -> None:
    """The check can fail: a continuation that ends a lap off the start pose has no one-lap table.

    A drift of 1e-4 rad (the samples' Newton solutions are IK's and would hide it) is refused, also
    on top of a whole turn; a wrist that winds once (W2 2 pi on) is the same pose, so its table holds.
    """
    path, q0, table = tables["study"]
    for joint, drift, shown in ((0, 1e-4, "0.0001"), (5, PERIOD_RAD + 1e-4, "0.0001"), (5, PERIOD_RAD, None)):

        def drifting(*args, joint=joint, drift=drift, **kwargs):
            rows = joint_path(*args, **kwargs)
            rows[-1, joint] += drift
            return rows

        monkeypatch.setattr(preview, "joint_path", drifting)
        if shown is None:
            wound = build_table(kin, path, q0, table.start_phase_rad)
            np.testing.assert_allclose(wound.values, table.values, rtol=1e-9, atol=1e-12)
            continue
        with pytest.raises(NmGymError, match=f"not periodic: after one lap they are {shown} rad from the start pose"):
            build_table(kin, path, q0, table.start_phase_rad)


def test_a_path_through_p_is_refused(env: PA10PathTrackingEnv, kin: PA10Kinematics) -> None:
    task = Task(torque_cap_nm=1.0, singular_distance_m=0.0, start_phase_rad=math.pi, **SHORT)
    env.reset(options={"task": task})  # the env follows it (the lap check stops short of P); a table cannot
    base = env.base_env
    with pytest.raises(NmGymError, match=r"no preview of a path through P \(closest approach .* m\): det J changes sign at P"):
        build_table(kin, base.path, base.start_qpos_rad, math.pi)


@pytest.mark.parametrize("n", [0, 12, 7.0, True])
def test_a_bad_sample_count_is_refused(n, tables, kin: PA10Kinematics) -> None:
    path, q0, table = tables["study"]
    with pytest.raises(NmGymError, match=f"multiple of 8 samples, got {n!r}"):
        build_table(kin, path, q0, table.start_phase_rad, n)


# -- the samples ----------------------------------------------------------------------------------
@pytest.mark.parametrize("start_phase_rad", [-2.0 * math.pi, -2.0, 0.0, 1.0, math.pi, 5.0, 2.0 * math.pi])
def test_the_samples_cover_one_lap_densest_at_p(start_phase_rad: float, tables) -> None:
    path = tables["circle 0.005 m from P"][0]
    offsets = sample_offsets(path, start_phase_rad)
    steps = np.diff(offsets)
    assert offsets[0] == 0.0 and offsets[-1] == PERIOD_RAD and np.all(steps > 0.0)
    nearest = start_phase_rad + offsets[np.argmin(steps)]
    assert abs(math.remainder(nearest, PERIOD_RAD)) < 0.01  # the densest samples sit at q* = 0, the point nearest P
    # The step there is about delta = d / r of the lap's 2 pi (0.005 / 0.24), the widest ~ 40 times that.
    assert steps.min() < 0.2 * 0.005 / 0.24 and steps.max() > 30 * steps.min()


# -- a batch of tables ----------------------------------------------------------------------------
def test_the_batched_lookup_is_each_tables_own_to_the_bit(tables) -> None:
    chosen = [tables[name][2] for name in ("study", "circle 0.005 m from P", "drawn", "study")]
    rng = np.random.default_rng(3)
    q = rng.uniform(-15.0, 15.0, (len(chosen), 9))
    q[0, 0] = chosen[0].start_phase_rad + chosen[0].offsets_rad[5]  # exactly at a sample
    q[1, 0] = chosen[1].start_phase_rad + PERIOD_RAD  # the end of the lap
    q[2, 0] = chosen[2].start_phase_rad - 1e-18  # rounds to the end of the lap
    batched = interpolate_rows(
        np.array([t.start_phase_rad for t in chosen]),
        np.stack([t.offsets_rad for t in chosen]),
        np.stack([t.values for t in chosen]),
        q,
    )
    assert batched.shape == (4, 9, 4)
    for i, table in enumerate(chosen):
        np.testing.assert_array_equal(batched[i], table.at(q[i]))


def test_the_plain_float_lookup_is_at_to_the_bit(tables) -> None:
    """at_floats (the single env's hot path) does at()'s operations on the same doubles."""
    table = tables["circle 0.005 m from P"][2]
    rng = np.random.default_rng(5)
    deltas = (0.1, 0.25, 0.5, 1.0)
    for q in [*rng.uniform(-15.0, 15.0, 200), *rng.normal(0.0, 0.02, 100), table.start_phase_rad, table.start_phase_rad - 1e-18]:
        floats = table.at_floats(float(q), deltas)
        assert all(type(x) is float for x in floats)
        np.testing.assert_array_equal(np.array(floats).reshape(4, 4), table.at(float(q) + np.array(deltas)))


def test_a_lap_whose_joint_comes_back_a_whole_turn_on_is_periodic() -> None:
    """A drawn workspace task whose E2/W2 turn 2 pi over a lap: the same pose, so a one-lap table holds."""
    from nm_gym.envs.path_tracking import PA10PathTrackingEnv
    from nm_gym.tasks import Task

    task = Task(
        torque_cap_nm=0.926189, path_shape="ellipse", radius_m=0.213923, ellipse_ratio=1.108309, singular_distance_m=0.042448,
        start_phase_rad=4.011652, duration_s=76.0, ramp_time_s=11.0,
        initial_qpos_deg=(-67.965, -42.152, 0.0, 78.669, 13.625, -20.585, -71.724), plane_tilt_rad=-0.197097,
    )  # fmt: skip
    env = PA10PathTrackingEnv(task=task, preview=True)
    obs, _ = env.reset()
    table = env.preview_table
    assert table is not None and np.all(np.isfinite(obs))
    lap = table.at(np.array([1.0, 1.0 + 2.0 * np.pi]) + task.start_phase_rad)
    np.testing.assert_allclose(lap[0], lap[1], rtol=1e-12)  # the next lap reads the same quantities
    env.close()
