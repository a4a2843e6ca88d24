"""Invariants of :mod:`nm_gym.ik`: adjugates and their derivative, DLS, natural motion in adjugate form."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nm_gym.envs.circle_tracking import OBS_INDEX, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.ik import (
    IK_MODES,
    AdjugateTracker,
    DLSTracker,
    adjugate_accel,
    adjugate_derivative_times,
    adjugate_rates,
    adjugates,
    check_mode,
    det_rate,
    dls_accel,
    dls_damping_sq,
    dls_rates,
    jacobian_dot,
    make_tracker,
    reference_twist_rate,
)
from nm_gym.kinematics import PA10Kinematics, det_and_adjugate, orientation_error, solve_ik
from nm_gym.model import HOME_QPOS_DEG, active_index, load_model
from nm_gym.path import CirclePath
from nm_gym.tracking import PathTracker

_RNG = np.random.default_rng(7)
_Q_HOME_RAD = np.deg2rad(HOME_QPOS_DEG)[active_index()]


def _with_rank(n: int, rank: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u, s, vt = np.linalg.svd(rng.normal(size=(n, n)))
    s[rank:] = 0.0
    return (u * s) @ vt


@pytest.fixture(scope="module")
def kin() -> PA10Kinematics:
    return PA10Kinematics(load_model(lock_s3=True))


# -- adjugates ------------------------------------------------------------------------------------
@pytest.mark.parametrize("rank", [6, 5, 4])
def test_adjugates_match_the_single_matrix_form_and_the_defining_identity(rank: int) -> None:
    stack = np.stack([_with_rank(6, rank, seed) for seed in range(5)])
    det, adj = adjugates(stack)
    for a, d, m in zip(stack, det, adj):
        d1, m1 = det_and_adjugate(a)
        assert d == pytest.approx(d1, abs=1e-14)
        np.testing.assert_allclose(m, m1, atol=1e-13)
        np.testing.assert_allclose(a @ m, d * np.eye(6), atol=1e-13)
    if rank == 5:
        assert np.linalg.matrix_rank(adj[0], tol=1e-10) == 1  # rank n-1 gives a rank-1 adjugate
    if rank == 4:
        np.testing.assert_allclose(adj, 0.0, atol=1e-13)


def test_adjugate_derivative_is_exact_at_regular_matrices() -> None:
    # Where J is invertible, D adj[K] = (tr(adj K) I - adj K) J^-1 (differentiate adj = det J^-1).
    for seed in range(5):
        rng = np.random.default_rng(seed)
        jac = rng.normal(size=(6, 6)) + 3.0 * np.eye(6)  # well conditioned
        k, w = rng.normal(size=(6, 6)), rng.normal(size=6)
        _, adj = det_and_adjugate(jac)
        exact = (np.trace(adj @ k) * np.eye(6) - adj @ k) @ np.linalg.inv(jac) @ w
        np.testing.assert_allclose(
            adjugate_derivative_times(jac, k, w), exact, rtol=1e-11, atol=1e-11 * np.abs(exact).max()
        )


@pytest.mark.parametrize("rank", [5, 4])
def test_adjugate_derivative_holds_at_singular_matrices(rank: int) -> None:
    # Against central differences (error ~ h^2 |C3| + eps / h ~ 1e-9 at h = 1e-5).
    jac, k, w = _with_rank(6, rank, 3), _RNG.normal(size=(6, 6)), _RNG.normal(size=6)
    h = 1e-5
    fd = (adjugates(jac + h * k)[1] - adjugates(jac - h * k)[1]) @ w / (2.0 * h)
    got = adjugate_derivative_times(jac, k, w)
    assert np.abs(fd).max() > 0.1  # the derivative is not zero where the adjugate is (rank 4)
    np.testing.assert_allclose(got, fd, atol=1e-7 * np.abs(fd).max())


def test_adjugate_derivative_of_a_still_matrix_is_zero_and_bad_shapes_are_refused() -> None:
    np.testing.assert_array_equal(adjugate_derivative_times(np.eye(6), np.zeros((6, 6)), np.ones(6)), 0.0)
    with pytest.raises(NmGymError, match="shape"):
        adjugate_derivative_times(np.eye(7), np.eye(7), np.ones(7))
    with pytest.raises(NmGymError, match="shape"):
        adjugate_derivative_times(np.ones((6, 5)), np.ones((6, 5)), np.ones(5))


@pytest.mark.parametrize("rank", [6, 5])
def test_det_rate_is_jacobis_formula(rank: int) -> None:
    jac, k = _with_rank(6, rank, 11), _RNG.normal(size=(6, 6))
    h = 1e-6
    fd = (np.linalg.det(jac + h * k) - np.linalg.det(jac - h * k)) / (2.0 * h)
    assert det_rate(det_and_adjugate(jac)[1], k) == pytest.approx(fd, rel=1e-7, abs=1e-9)


def test_check_mode() -> None:
    assert IK_MODES == ("exact", "dls", "adjugate")
    for mode in IK_MODES:
        assert check_mode("inverse_kinematics", mode) == mode
    for bad in ("DLS", "", None, 1):
        with pytest.raises(NmGymError, match=r"inverse_kinematics.*" + repr(bad).replace("(", r"\(")):
            check_mode("inverse_kinematics", bad)


# -- damped least squares -----------------------------------------------------------------------
def test_dls_damping_schedule() -> None:
    assert dls_damping_sq(0.0, 0.1, None) == (pytest.approx(0.01), 0.0)
    assert dls_damping_sq(5.0, 0.1, None) == (pytest.approx(0.01), 0.0)  # constant: any det J
    lam0, w0 = 0.1, 0.002
    assert dls_damping_sq(0.0, lam0, w0) == (pytest.approx(lam0**2), 0.0)
    for det in (w0, -w0, 2 * w0, -1.0):
        assert dls_damping_sq(det, lam0, w0) == (0.0, 0.0)
    assert dls_damping_sq(0.5 * w0, lam0, w0)[0] == pytest.approx(lam0**2 * 0.75**2)
    # d lambda^2 / d det against central differences, both signs of det J
    for det in (-0.7 * w0, -0.2 * w0, 0.3 * w0, 0.9 * w0):
        h = 1e-9
        fd = (dls_damping_sq(det + h, lam0, w0)[0] - dls_damping_sq(det - h, lam0, w0)[0]) / (2 * h)
        assert dls_damping_sq(det, lam0, w0)[1] == pytest.approx(fd, rel=1e-6)
    # continuously differentiable at |det J| = w0
    assert abs(dls_damping_sq(w0 * (1 - 1e-6), lam0, w0)[1]) < 1e-5 * lam0**2 / w0


def test_dls_rates_are_the_damped_pseudo_inverse_and_bounded() -> None:
    v = _RNG.normal(size=6)
    jac = _RNG.normal(size=(6, 6))
    np.testing.assert_allclose(dls_rates(jac, v, 0.0), np.linalg.solve(jac, v), rtol=1e-10)
    lam_sq = 0.04
    dual = jac.T @ np.linalg.solve(jac @ jac.T + lam_sq * np.eye(6), v)  # J^T (J J^T + l^2 I)^-1 v
    np.testing.assert_allclose(dls_rates(jac, v, lam_sq), dual, rtol=1e-10)
    # At a singular J the rates stay below |v| / (2 lambda) (max of s / (s^2 + l^2) over s).
    for rank in (5, 4):
        qdot = dls_rates(_with_rank(6, rank, 5), v, lam_sq)
        assert np.linalg.norm(qdot) <= np.linalg.norm(v) / (2.0 * np.sqrt(lam_sq)) * (1 + 1e-12)


# -- the closed loops on the PA-10 --------------------------------------------------------------
class _Loop:
    """The DLS or adjugate loop along the study's circle, evaluated from scratch at (q, q*, t)."""

    def __init__(self, kin: PA10Kinematics, mode: str) -> None:
        self.kin, self.mode = kin, mode
        self.path = CirclePath.from_joint_angles(kin, _Q_HOME_RAD, 0.2)
        self.kp, self.lam0, self.w0 = 15.0, 0.05, 0.02
        kin.set_qpos(_Q_HOME_RAD)
        self.det_ref = abs(np.linalg.det(kin.jacobian()))

    def _common(self, q: np.ndarray, s: float) -> tuple[np.ndarray, ...]:
        kin, path = self.kin, self.path
        kin.set_qpos(q)
        jac = kin.jacobian().copy()
        err = np.concatenate(
            (path.position(s) - kin.tip_position, orientation_error(kin.tip_rotation, path.rot_base_tip))
        )
        t_star = path.t_star(s)
        t_prime = np.concatenate((path.curvature_term(s), np.zeros(3)))
        return jac, err, t_star, t_prime

    @staticmethod
    def command(t: float) -> tuple[float, float]:
        """Path rate (dls, rad/s) or gain b (adjugate, (rad/s)/m^3) and its rate."""
        return 0.3 + 0.2 * t, 0.2

    def rates(self, q: np.ndarray, s: float, t: float) -> tuple[np.ndarray, float]:
        jac, err, t_star, _ = self._common(q, s)
        c, _ = self.command(t)
        if self.mode == "dls":
            lam_sq, _ = dls_damping_sq(np.linalg.det(jac), self.lam0, self.w0)
            return dls_rates(jac, t_star * c + self.kp * err, lam_sq), c
        st = adjugate_rates(jac, t_star, err, 30 * c, self.kp, self.det_ref)
        return st.qdot, st.q_star_dot

    def accel(self, q: np.ndarray, s: float, t: float) -> tuple[np.ndarray, float]:
        jac, err, t_star, t_prime = self._common(q, s)
        c, c_dot = self.command(t)
        qdot, _ = self.rates(q, s, t)
        self.kin.set_qpos(q)
        jdot = jacobian_dot(self.kin, qdot)
        if self.mode == "dls":
            det = np.linalg.det(jac)
            lam_sq, dlam = dls_damping_sq(det, self.lam0, self.w0)
            v_ref = t_star * c + self.kp * err
            v_dot = reference_twist_rate(t_star, t_prime, c, c_dot, jac, qdot, self.kp)
            ddet = det_rate(det_and_adjugate(jac)[1], jdot)
            return dls_accel(jac, jdot, v_ref, v_dot, qdot, lam_sq, dlam * ddet), c_dot
        st = adjugate_rates(jac, t_star, err, 30 * c, self.kp, self.det_ref)
        return adjugate_accel(st, jac, jdot, t_star, t_prime, err, 30 * c, 30 * c_dot, self.kp, self.det_ref)

    def rk4(self, q: np.ndarray, s: float, t: float, h: float, n: int) -> tuple[np.ndarray, float]:
        def f(x: np.ndarray, tt: float) -> np.ndarray:
            qd, sd = self.rates(x[:6], x[6], tt)
            return np.append(qd, sd)

        x = np.append(q, s)
        for i in range(n):
            tt = t + i * h
            k1 = f(x, tt)
            k2 = f(x + 0.5 * h * k1, tt + 0.5 * h)
            k3 = f(x + 0.5 * h * k2, tt + 0.5 * h)
            k4 = f(x + h * k3, tt + h)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x[:6], float(x[6])


@pytest.mark.parametrize("mode", ["dls", "adjugate"])
def test_closed_loop_acceleration_is_the_time_derivative_of_the_rates(kin: PA10Kinematics, mode: str) -> None:
    loop = _Loop(kin, mode)
    # A state off the path (1 mm, a few mrad) with |det J| < w0, so the DLS damping and its
    # rate are active and the adjugate feedback works; reached by the loop itself.
    q, s = loop.rk4(_Q_HOME_RAD + 0.1 * np.array([0.01, -0.02, 0.015, 0.0, 0.01, -0.01]), 0.1, 0.0, 1e-3, 20)
    # Central differences converge as h^2 (adjugate: 5e-7 relative at 1e-4, 5e-8 at 3e-5); DLS
    # levels off at 8e-7 relative, the size of the small-angle orientation-rate model at these
    # errors (de_o/dt = -omega, exact to O(|e_o|^2)), which the tracker uses as well.
    t, h = 0.02, 3e-5
    q_plus, s_plus = loop.rk4(q, s, t, h, 1)
    q_minus, s_minus = loop.rk4(q, s, t, -h, 1)
    fd_q = (loop.rates(q_plus, s_plus, t + h)[0] - loop.rates(q_minus, s_minus, t - h)[0]) / (2 * h)
    fd_s = (loop.rates(q_plus, s_plus, t + h)[1] - loop.rates(q_minus, s_minus, t - h)[1]) / (2 * h)
    qddot, sdd = loop.accel(q, s, t)
    assert np.abs(qddot).max() > 1e-2  # a real acceleration, not a trivially small one
    np.testing.assert_allclose(qddot, fd_q, atol=3e-6 * np.abs(qddot).max())
    assert sdd == pytest.approx(fd_s, rel=1e-6, abs=1e-12)


def test_adjugate_error_dynamics(kin: PA10Kinematics) -> None:
    # J qdot = det J (b t* + f), so de/dt = t* qdot* - J qdot = -kp x^2 / (1 + x^2) e exactly, x = det J / w0.
    loop = _Loop(kin, "adjugate")
    q = _Q_HOME_RAD + np.array([0.01, -0.02, 0.015, 0.0, 0.01, -0.01])
    jac, err, t_star, _ = loop._common(q, 0.1)
    st = adjugate_rates(jac, t_star, err, 9.0, loop.kp, 0.004)
    assert st.q_star_dot == pytest.approx(9.0 * np.linalg.det(jac))
    e_dot = t_star * st.q_star_dot - jac @ st.qdot
    x = st.det_j / 0.004
    assert x > 1.0  # det J of the study's pose, 0.011 m^3: the rate near its bound kp
    np.testing.assert_allclose(e_dot, -loop.kp * x**2 / (1.0 + x**2) * err, atol=1e-12)
    assert np.linalg.norm(err) > 1e-3


def test_adjugate_rates_are_finite_and_nonzero_at_a_singular_pose(kin: PA10Kinematics) -> None:
    # At a singular J with t* outside its range, n_bar = [adj(J) t*; det J] is finite and
    # non-zero: the joints move while the path rate is zero.
    jac = _with_rank(6, 5, 9)
    t_star = _RNG.normal(size=6)
    st = adjugate_rates(jac, t_star, np.zeros(6), 2.0, 15.0, 0.01)
    assert st.det_j == pytest.approx(0.0, abs=1e-14) and st.q_star_dot == pytest.approx(0.0, abs=1e-13)
    assert np.linalg.norm(st.qdot) > 1e-3
    np.testing.assert_allclose(jac @ st.qdot, 0.0, atol=1e-12)  # the tip does not move


# -- the trackers ---------------------------------------------------------------------------------
def _shifted_circle(path: CirclePath, towards_p_m: float) -> CirclePath:
    """The circle moved ``towards_p_m`` along x_a (its start that much closer to P)."""
    x_a = path.rot_base_circle[:, 0]
    return CirclePath(
        path.centre_m + towards_p_m * x_a, path.rot_base_circle, path.radius_m, path.rot_base_tip, path.singular_point_m
    )


def _ramped(value: float, ramp_s: float):  # type: ignore[no-untyped-def]
    """``t -> (value * min(t / ramp_s, 1), its rate)``: a linear start (a jump of the rate at ramp_s)."""
    return lambda t: (value * min(t / ramp_s, 1.0), value / ramp_s if t < ramp_s else 0.0)


def _run(tracker, q0: np.ndarray, rate, steps: int, n_substeps: int, dt: float = 0.05):  # type: ignore[no-untyped-def]
    tracker.reset(q0)
    for _ in range(steps):
        tracker.advance(rate, dt, n_substeps)
    return tracker


@pytest.fixture(scope="module")
def kin_nograv() -> PA10Kinematics:
    return PA10Kinematics(load_model(lock_s3=True, gravity=False))


def test_make_tracker_modes(kin_nograv: PA10Kinematics) -> None:
    path = CirclePath.from_joint_angles(kin_nograv, _Q_HOME_RAD, 0.2)
    assert type(make_tracker(kin_nograv, path, 15.0, 50.0)) is PathTracker
    assert type(make_tracker(kin_nograv, path, 15.0, 50.0, inverse_kinematics="dls", dls_damping=0.01)) is DLSTracker
    tr = make_tracker(kin_nograv, path, 15.0, 50.0, inverse_kinematics="adjugate")
    assert type(tr) is AdjugateTracker and not tr.check_det_sign
    with pytest.raises(NmGymError, match=r"inverse_kinematics.*'pinv'"):
        make_tracker(kin_nograv, path, 15.0, 50.0, inverse_kinematics="pinv")


def test_dls_tracker_is_the_exact_tracker_where_the_damping_is_off(kin_nograv: PA10Kinematics) -> None:
    # w0 below the circle's smallest |det J| (0.0109 m^3): lambda = 0 all the way.
    path = CirclePath.from_joint_angles(kin_nograv, _Q_HOME_RAD, 0.2)
    rate = _ramped(0.5, 1.0)
    exact = _run(make_tracker(kin_nograv, path, 15.0, 50.0), _Q_HOME_RAD, rate, 40, 1)
    dls = _run(
        make_tracker(kin_nograv, path, 15.0, 50.0, inverse_kinematics="dls", dls_damping=0.05, dls_threshold_m3=0.005),
        _Q_HOME_RAD,
        rate,
        40,
        1,
    )
    np.testing.assert_allclose(dls.q_rad, exact.q_rad, atol=1e-12)
    for name in ("peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j"):
        assert getattr(dls.metrics, name) == pytest.approx(getattr(exact.metrics, name), rel=1e-10)


@pytest.mark.parametrize("mode", ["dls", "adjugate"])
def test_tracker_modes_converge_to_the_fine_step_run_near_p(kin_nograv: PA10Kinematics, mode: str) -> None:
    # The circle moved to pass 5 mm from P (|det J| down to ~8e-4 m^3): the damping and the
    # adjugate's fading feedback both act. One inner step per 50 ms against twenty.
    path = _shifted_circle(CirclePath.from_joint_angles(kin_nograv, _Q_HOME_RAD, 0.2), 0.0652)
    q = _Q_HOME_RAD.copy()
    start = CirclePath.from_joint_angles(kin_nograv, _Q_HOME_RAD, 0.2).position(0.0)
    for u in np.linspace(0.0, 1.0, 101)[1:]:  # the tip moved from the study's start to this circle's
        q = solve_ik(kin_nograv, start + u * (path.position(0.0) - start), path.rot_base_tip, q)
    kw = {"dls_damping": 0.02, "dls_threshold_m3": 0.005} if mode == "dls" else {}
    rate = _ramped(0.4, 1.0) if mode == "dls" else _ramped(30.0, 1.0)
    runs = [
        _run(make_tracker(kin_nograv, path, 15.0, 50.0, inverse_kinematics=mode, **kw), q, rate, 30, n) for n in (1, 20)
    ]
    coarse, fine = (r.metrics for r in runs)
    assert fine.min_abs_det_j < 2e-3  # near P
    names = ["peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j"]
    if mode == "dls":
        assert fine.max_tracking_error_m > 1e-5  # the damping's price shows ...
        names.append("max_tracking_error_m")  # ... and is resolved by one inner step
    else:
        assert max(coarse.max_tracking_error_m, fine.max_tracking_error_m) < 1e-7  # integration error only
    for name in names:
        assert getattr(coarse, name) == pytest.approx(getattr(fine, name), rel=0.02), name
    assert runs[0].q_star_rad == pytest.approx(runs[1].q_star_rad, rel=1e-4)


# -- the env's inverse-kinematics modes ---------------------------------------------------------
_SHORT = {"duration": 6.0, "ramp_time": 2.0}


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"inverse_kinematics": "pinv"}, "inverse_kinematics"),
        ({"inverse_kinematics": None}, "inverse_kinematics"),
        ({"dls_damping": 0.0}, "dls_damping"),
        ({"dls_damping": -0.1}, "dls_damping"),
        ({"dls_damping": float("nan")}, "dls_damping"),
        ({"dls_threshold_m3": 0.0}, "dls_threshold_m3"),
        ({"dls_threshold_m3": "big"}, "dls_threshold_m3"),
        ({"max_nm_gain": 0.0}, "max_nm_gain"),
        ({"max_nm_gain": True}, "max_nm_gain"),
    ],
)
def test_env_refuses_bad_inverse_kinematics_settings(kwargs: dict, name: str) -> None:
    with pytest.raises(NmGymError, match=name):
        PA10CircleTrackingEnv(**kwargs)


def _run_env(env: PA10CircleTrackingEnv, rate_rad_s: float) -> list[dict]:
    env.reset()
    infos, done = [], False
    while not done:
        _, _, done, _, info = env.step(env.rate_to_action(rate_rad_s))
        infos.append(info)
    return infos


def test_dls_env_with_the_default_threshold_is_the_exact_env_on_the_study_circle() -> None:
    # |det J| >= 0.0109 m^3 on the study's circle, above the default w0 = 0.005 m^3: no damping.
    exact = _run_env(PA10CircleTrackingEnv(**_SHORT), 0.279)
    dls = _run_env(PA10CircleTrackingEnv(inverse_kinematics="dls", **_SHORT), 0.279)
    assert len(exact) == len(dls) == 120
    for key in ("distance_m", "peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j"):
        assert dls[-1][key] == pytest.approx(exact[-1][key], rel=1e-9), key
    # constant damping everywhere: a different motion, the price in tracking error
    damped = _run_env(
        PA10CircleTrackingEnv(inverse_kinematics="dls", dls_threshold_m3=None, dls_damping=0.05, **_SHORT), 0.279
    )
    assert damped[-1]["max_tracking_error_m"] > 10.0 * exact[-1]["max_tracking_error_m"]


def test_adjugate_env_action_sets_the_gain_and_the_path_rate_is_b_det_j() -> None:
    env = PA10CircleTrackingEnv(inverse_kinematics="adjugate", max_nm_gain=40.0, ramp=False, duration=2.0)
    assert env.params.command_scale == 40.0
    np.testing.assert_allclose(env.rate_to_action(10.0), [-0.5])  # (a + 1) / 2 * 40 = 10
    obs, _ = env.reset()
    for _ in range(10):
        obs, _, done, _, info = env.step(env.rate_to_action(10.0))
    assert not done
    assert info["command_rad_s"] == pytest.approx(10.0)  # the command is b here, (rad/s)/m^3
    assert info["path_rate_rad_s"] == pytest.approx(10.0 * info["det_j"], rel=1e-12)
    assert obs[OBS_INDEX["last_command"]] == pytest.approx(10.0 / 40.0)
    assert info["max_tracking_error_m"] < 1e-7
    # the study's NM with b = 10 in the exact loop moves the same way
    exact = PA10CircleTrackingEnv(ramp=False, duration=2.0)
    exact.reset()
    for _ in range(10):
        _, _, _, _, info_exact = exact.step(exact.rate_to_action(10.0 * exact.tracker.det_j))
    assert info_exact["q_star_rad"] == pytest.approx(info["q_star_rad"], rel=2e-3)


def test_evaluate_runs_cs_with_dls(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    evaluate = pytest.importorskip("nm_gym.baselines.evaluate", exc_type=ImportError)  # the baselines extra
    out = tmp_path / "dls.json"
    kwargs = '{"inverse_kinematics": "dls", "dls_damping": 0.03, "duration": 6, "ramp_time": 2}'
    assert evaluate.main(["--policy", "cs", "--rate", "0.279", "--env-kwargs", kwargs, "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["env_kwargs"]["inverse_kinematics"] == "dls" and doc["n_steps"] == 120 and not doc["singular"]
    assert doc["distance_m"] == pytest.approx(0.279 * (6.0 - 2.0) * 0.2, rel=1e-6)
    assert "completed" in capsys.readouterr().out


def test_dls_env_passing_1mm_from_p_matches_the_fine_step_run() -> None:
    # CS at the study's rate with DLS's defaults, the tip passing 1 mm from P: one inner step
    # per 50 ms against ten. The peak joint speed is a sharp S1 spike near P, so its samples
    # (every 50 ms against every 5 ms) differ by 2 %; q*, torque and tracking error agree closely.
    infos = []
    for n in (1, 10):
        env = PA10CircleTrackingEnv(
            singular_distance_m=0.001,
            start_phase_rad=2.0 * np.pi - 1.2,
            duration=12.0,
            ramp_time=2.0,
            joint_speed_limits=None,
            joint_torque_limits=None,
            inverse_kinematics="dls",
            n_substeps=n,
        )
        infos.append(_run_env(env, 0.279)[-1])
    coarse, fine = infos
    assert not any(fine[f] or coarse[f] for f in ("singular", "tracking_error_limit", "joint_position_limit"))
    assert fine["min_abs_det_j"] < 1e-4 and fine["max_tracking_error_m"] > 1e-3  # near P, the damping's price
    assert coarse["q_star_rad"] == pytest.approx(fine["q_star_rad"], rel=1e-6)
    for key, rel in (
        ("peak_joint_torque_nm", 5e-3),
        ("max_tracking_error_m", 5e-3),
        ("work_j", 0.03),
        ("peak_joint_speed_rad_s", 0.05),
    ):
        assert coarse[key] == pytest.approx(fine[key], rel=rel), key
