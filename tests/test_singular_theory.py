"""Natural motion at the shoulder singularity P against the theory (docs/singularity.md).

Nenchev, Tsumaki and Uchiyama (IJRR 19(2), 2000): at a singular pose, natural motion
``qbar_dot = b [adj(J) t*; det J]`` has a critical point (an equilibrium) when ``adj(J) t* = 0``
and passes a non-critical one (``adj(J) t* != 0``) with det J changing sign and the path rate
reversing.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from nm_gym.baselines import nm_at_p
from nm_gym.baselines.nm_at_p import (
    APPROACH_DISTANCES_M,
    analyse_approach,
    approaches,
    move_tip,
    pose_at_p_with_s1,
    study_setup,
)
from nm_gym.baselines.results import png_text
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.ik import adjugate_rates, singular_point_kind
from nm_gym.kinematics import orientation_error, solve_ik


@pytest.fixture(scope="module")
def setup():  # type: ignore[no-untyped-def]
    return study_setup()


@pytest.fixture(scope="module")
def results(setup):  # type: ignore[no-untyped-def]
    kin, path, q0 = setup
    return {a.name: analyse_approach(kin, path, q0, a) for a in approaches(path)}


def test_every_arrival_at_p_is_a_critical_point(results) -> None:  # type: ignore[no-untyped-def]
    # With the tip orientation held the wrist centre reaches the S1 axis along the path's
    # tangent, and S1 turns the arm's plane onto it: the tangent lies in range(J) at P.
    assert set(results) == {"circle", "ellipse 0.7", "ellipse 1.3", "line along x_a", "line along y_a"}
    for r in results.values():
        assert r.kind_at_p == "critical", r
        assert r.alignment_at_p < 1e-5
        # adj(J) t* and det J vanish linearly with the distance to P (one decade each).
        for values in (r.adj_t_star_norm, r.det_j_m3):
            ratios = np.array(values[:-1]) / np.array(values[1:])
            ratio_of_distances = APPROACH_DISTANCES_M[0] / APPROACH_DISTANCES_M[1]
            np.testing.assert_allclose(ratios, ratio_of_distances, rtol=0.05)
        assert all(d > 0.0 for d in r.det_j_m3)  # the study's sign, all the way in


def test_the_arrival_branch_sets_s1_by_the_direction_of_approach(results, setup) -> None:  # type: ignore[no-untyped-def]
    q0 = setup[2]
    # Arriving along y_a (circle, ellipses, line) the arm's plane holds y_a: S1 is the
    # study's S1 plus 90 deg; along x_a it keeps the study's S1 (x_a lies in its plane).
    for name in ("circle", "ellipse 0.7", "ellipse 1.3", "line along y_a"):
        assert results[name].s1_at_p_deg == pytest.approx(math.degrees(q0[0]) + 90.0, abs=1e-3)
    assert results["line along x_a"].s1_at_p_deg == pytest.approx(math.degrees(q0[0]), abs=1e-3)


def test_the_same_p_with_s1_turned_is_non_critical(results) -> None:  # type: ignore[no-untyped-def]
    for r in results.values():
        assert r.turned_kind == "non-critical"
        assert r.turned_alignment > 0.9  # the tangent is (almost) the lost direction
        assert r.turned_adj_t_star_norm > 1e3 * r.adj_t_star_norm_at_p


def test_a_regular_pose_is_regular(setup) -> None:  # type: ignore[no-untyped-def]
    kin, path, q0 = setup
    kin.set_qpos(q0)
    point = singular_point_kind(kin.jacobian(), path.t_star(0.0))
    assert point.kind == "regular" and point.det_j == pytest.approx(0.011, abs=5e-4)


def _nm_flow(setup, q: np.ndarray, s: float, duration_s: float, n: int, b: float):  # type: ignore[no-untyped-def]
    """Natural motion in adjugate form along the circle through P, classical RK4 (rates only)."""
    kin, path, _ = setup
    circle = approaches(path)[0]
    kp, det_ref = 15.0, 0.011

    def f(x: np.ndarray) -> np.ndarray:
        kin.set_qpos(x[:6])
        err = np.concatenate(
            (circle.position(x[6]) - kin.tip_position, orientation_error(kin.tip_rotation, path.rot_base_tip))
        )
        st = adjugate_rates(kin.jacobian(), circle.tangent(x[6]), err, b, kp, det_ref)
        return np.append(st.qdot, st.q_star_dot)

    h = duration_s / n
    x = np.append(q, s)
    out = [x]
    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(x)
    return np.array(out)


def test_natural_motion_from_a_non_critical_pose_at_p_turns_s1_to_a_critical_one(setup) -> None:  # type: ignore[no-untyped-def]
    # At P every S1 gives the same tip pose, and det J does not depend on S1 (its shoulder
    # factor is the wrist centre's reach in the arm's plane, set by S2 and E1): the turned,
    # non-critical pose lies on a circle of singular poses. adj(J) t* is tangent to that
    # circle, so natural motion does not cross det J = 0 there: the tip and q* stay put, det J
    # stays 0 and S1 turns until the arm's plane holds the tangent again, forwards in time to
    # the arrival branch's S1 + 180 deg (285 deg), backwards to the arrival branch's (105 deg).
    kin, path, q0 = setup
    circle = approaches(path)[0]
    q_p = pose_at_p_with_s1(kin, circle.position(0.0), path.rot_base_tip, q0, math.radians(195.0))
    kin.set_qpos(q_p)
    assert singular_point_kind(kin.jacobian(), circle.tangent(0.0)).kind == "non-critical"
    b = 20.0  # (rad/s)/m^3
    for duration_s, s1_limit_deg in ((4.0, 285.0), (-4.0, 105.0)):
        run = _nm_flow(setup, q_p, 0.0, duration_s, 200, b)
        s1 = np.rad2deg(run[:, 0])
        assert np.all(np.diff(s1) * np.sign(s1_limit_deg - 195.0) > 0.0)  # monotone towards the limit
        assert abs(s1[-1] - s1_limit_deg) < 0.5 * abs(s1[0] - s1_limit_deg)
        np.testing.assert_allclose(run[:, 1:3] - q_p[1:3], 0.0, atol=1e-9)  # S2, E1 still: the reach stays 0
        np.testing.assert_allclose(run[:, 6], 0.0, atol=1e-12)  # q* does not move
        for x in run[::50]:
            kin.set_qpos(x[:6])
            assert abs(np.linalg.det(kin.jacobian())) < 1e-12
            assert np.linalg.norm(circle.position(0.0) - kin.tip_position) < 1e-9


def test_natural_motion_stops_at_a_critical_point(setup) -> None:  # type: ignore[no-untyped-def]
    # Along the circle's arrival branch, n_bar -> 0 at P: q* approaches 0 like exp(-b k t)
    # (k = d det J / d(-q*) at P) and never passes it.
    kin, path, q0 = setup
    circle = approaches(path)[0]
    r = analyse_approach(kin, path, q0, circle)
    s0 = -0.05
    q = move_tip(kin, q0, path.position(0.0), circle.position(circle.s_start), path.rot_base_tip)
    for s in np.linspace(circle.s_start, s0, 300)[1:]:
        q = solve_ik(kin, circle.position(float(s)), path.rot_base_tip, q)
    b = 20.0
    run = _nm_flow(setup, q, s0, 6.0, 600, b)
    s = run[:, 6]
    assert np.all(np.diff(s) > 0.0) and s[-1] < 0.0  # monotone towards P, never past it
    # exponential approach: the rate constant b * d det J / d(-q*) at P (from the approach's numbers)
    k = r.det_j_m3[-1] / (APPROACH_DISTANCES_M[-1] / path.radius_m)
    expected = s0 * math.exp(-b * k * 6.0)
    assert s[-1] == pytest.approx(expected, rel=0.1)


def test_det_j_does_not_depend_on_s1(setup) -> None:  # type: ignore[no-untyped-def]
    # S1 turns the arm rigidly about base z: J(S1 + delta) = diag(Rz, Rz) J(S1).
    kin, _, q0 = setup
    rng = np.random.default_rng(3)
    for q in q0 + rng.uniform(-0.5, 0.5, (5, 6)):
        kin.set_qpos(q)
        det = np.linalg.det(kin.jacobian())
        for delta in (0.3, 2.0, -1.1):
            kin.set_qpos(q + np.array([delta, 0, 0, 0, 0, 0]))
            assert np.linalg.det(kin.jacobian()) == pytest.approx(det, rel=1e-10, abs=1e-15)


# -- the env at P ------------------------------------------------------------------------------------
# The tip starts 1.2 rad of path before P (the circle through P meets it at q* = 2 pi) and
# heads for it; the study's ramp is shortened so that the runs stay short.
_START_PHASE_RAD = 2.0 * math.pi - 1.2
_B = 20.0  # (rad/s)/m^3


def _env_run(**kwargs):  # type: ignore[no-untyped-def]
    env = PA10CircleTrackingEnv(
        start_phase_rad=_START_PHASE_RAD,
        duration=20.0,
        ramp_time=2.0,
        joint_speed_limits=None,
        joint_torque_limits=None,
        **kwargs,
    )
    env.reset()
    rows, done = [], False
    action = env.rate_to_action(_B) if env.params.inverse_kinematics == "adjugate" else None
    while not done:
        a = action if action is not None else env.rate_to_action(_B * env.tracker.det_j)
        _, _, done, _, info = env.step(a)
        rows.append(info)
    return env, rows


@pytest.mark.parametrize(("shape", "ratio", "approach"), [("circle", 1.0, "circle"), ("ellipse", 0.7, "ellipse 0.7")])
def test_env_path_through_p_is_the_theorys_approach(results, shape: str, ratio: float, approach: str) -> None:  # type: ignore[no-untyped-def]
    env = PA10CircleTrackingEnv(
        singular_distance_m=0.0, path_shape=shape, ellipse_ratio=ratio, start_phase_rad=_START_PHASE_RAD
    )
    theory = {a.name: a for a in approaches(study_setup()[1])}[approach]
    for s in (-1.0, -0.3, -1e-3, 0.0):
        np.testing.assert_allclose(env.path.position(2.0 * math.pi + s), theory.position(s), atol=1e-12)
    np.testing.assert_allclose(env.path.position(0.0), env.path.singular_point_m, atol=1e-12)


@pytest.mark.parametrize(("shape", "ratio", "approach"), [("circle", 1.0, "circle"), ("ellipse", 0.7, "ellipse 0.7")])
def test_env_natural_motion_in_adjugate_form_stops_at_p_a_critical_point(
    results, shape: str, ratio: float, approach: str
) -> None:  # type: ignore[no-untyped-def]
    _, rows = _env_run(
        singular_distance_m=0.0,
        path_shape=shape,
        ellipse_ratio=ratio,
        inverse_kinematics="adjugate",
        max_nm_gain=2 * _B,
    )
    assert len(rows) == 400 and not any(
        rows[-1][f] for f in ("singular", "tracking_error_limit", "joint_position_limit")
    )
    q_star = np.array([r["q_star_rad"] for r in rows])
    det = np.array([r["det_j"] for r in rows])
    t = np.array([r["time_s"] for r in rows])
    left = 2.0 * math.pi - q_star  # path angle left to P
    assert np.all(np.diff(q_star) >= 0.0) and np.all(left > 0.0)  # towards P, never past it
    assert np.all(det > 0.0)  # det J keeps its sign: no crossing
    assert left[-1] < 1e-3 * left[0]  # it does get there ...
    # ... exponentially, at the rate b k of the kinematic analysis (k = d det J / d(-q*) at P,
    # from det J 0.1 mm of path before P on the theory's own approach), once the ramp is over
    # and the tip is within 0.1 rad of P
    arrival = results[approach]
    speed_m_per_rad = {a.name: a for a in approaches(study_setup()[1])}[approach].speed_at_p_m
    k = arrival.det_j_m3[-1] / (arrival.distances_m[-1] / speed_m_per_rad)
    near = (left < 0.1) & (t > 2.0)
    slope = np.polyfit(t[near], np.log(left[near]), 1)[0]
    assert slope == pytest.approx(-_B * k, rel=0.05)
    assert max(np.abs(r["joint_speed_rad_s"]).max() for r in rows[-20:]) < 1e-3  # the joints come to rest
    assert rows[-1]["max_tracking_error_m"] < 1e-6


def test_env_natural_motion_stays_bounded_as_d_goes_to_zero() -> None:
    # Same b and start relative to P; the adjugate mode carries NM at every d (the exact
    # loop too, but only the adjugate form is exact at det J = 0).
    peaks = {}
    for d in (0.0702, 0.001, 0.0):
        _, rows = _env_run(singular_distance_m=d, inverse_kinematics="adjugate", max_nm_gain=2 * _B)
        assert not rows[-1]["singular"]
        peaks[d] = rows[-1]["peak_joint_speed_rad_s"]
    for d in (0.001, 0.0):
        assert peaks[0.0702] / 3.0 < peaks[d] < 3.0 * peaks[0.0702], peaks


# -- the command ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_nm_at_p_command_writes_its_files(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "out"
    assert nm_at_p.main(["--out", str(out), "--b", "20", "--duration", "4", "--ramp-time", "1"]) == 0
    doc = json.loads((out / "nm_at_p.json").read_text())
    assert [a["name"] for a in doc["approaches"]] == [a.name for a in approaches(study_setup()[1])]
    assert {r["kind_at_p"] for r in doc["approaches"]} == {"critical"}
    runs = {(r["run"], r["d_m"]): r for r in doc["runs"]}
    assert set(runs) == {(label, d) for label, _, _ in nm_at_p.RUNS for d in nm_at_p.RUN_D_M}
    assert runs[("NM (adjugate)", 0.0)]["env_kwargs"]["inverse_kinematics"] == "adjugate"
    assert runs[("CS (dls)", 0.0)]["env_kwargs"]["inverse_kinematics"] == "dls"
    assert (out / "nm_at_p.png").stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "| circle |" in printed and "| NM (adjugate) | 0 |" in printed
    assert doc["precision_significant_digits"] == nm_at_p.NM_AT_P_DIGITS and "Software" not in png_text(out / "nm_at_p.png")
    # A rerun reproduces both files: nothing is written; other results need --force.
    stamps = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert nm_at_p.main(["--out", str(out), "--b", "20", "--duration", "4", "--ramp-time", "1"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == stamps
    with pytest.raises(SystemExit) as exc:
        nm_at_p.main(["--out", str(out), "--b", "21", "--duration", "4", "--ramp-time", "1"])
    assert exc.value.code == 2 and {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == stamps


def test_nm_at_p_command_refuses_bad_arguments(tmp_path) -> None:  # type: ignore[no-untyped-def]
    a_file = tmp_path / "file"
    a_file.write_text("")
    for argv in (["--b", "-1"], ["--b", "nan"], ["--out", str(a_file)], ["--duration", "0"]):
        with pytest.raises(SystemExit) as exc:
            nm_at_p.main(["--out", str(tmp_path / "x"), *argv] if argv[0] != "--out" else argv)
        assert exc.value.code == 2, argv
