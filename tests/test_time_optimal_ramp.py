"""Tests of the ramp-aware time-optimal ceiling (baselines/time_optimal/ramp.py) and its ramped policy."""

from __future__ import annotations

import numpy as np
import pytest

from nm_gym.baselines.time_optimal import Caps, TimeOptimal, TimeOptimalPolicy
from nm_gym.baselines.time_optimal.constraints import IntervalPathRateConstraint, PathRateConstraint
from nm_gym.baselines.time_optimal.policy import RampedTimeOptimalPolicy, run_ramped_plan
from nm_gym.baselines.time_optimal.ramp import (
    ramp_aware_ceiling,
    ramp_aware_ceiling_plan,
    ramp_factor,
    ramp_rate_bound,
    ramp_travel_s,
    ramp_violation,
    rho_up,
)
from nm_gym.envs.circle_tracking import OBS_INDEX, OBSERVATION_FIELDS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.ramp import quintic_ramp
from nm_gym.rollout import make_env

RAMP_S, RATE = 5.0, 4.0
SHORT = EnvParams(duration=20.0, ramp_time=RAMP_S)


def test_ramp_travel_is_the_integral_of_the_ramp() -> None:
    t = np.linspace(0.0, 8.0, 16001)
    rho = rho_up(t, RAMP_S)
    numeric = np.concatenate(([0.0], np.cumsum(0.5 * (rho[1:] + rho[:-1]) * np.diff(t))))
    np.testing.assert_allclose(ramp_travel_s(t, RAMP_S), numeric, atol=1e-7)
    assert float(ramp_travel_s(RAMP_S, RAMP_S)) == pytest.approx(RAMP_S / 2.0)  # half the full-speed distance
    np.testing.assert_allclose(rho_up(t, RAMP_S), [quintic_ramp(x, 2 * RAMP_S, RAMP_S)[0] if x <= RAMP_S else 1.0 for x in t])


def test_ramp_bound_is_the_ramp_itself_along_the_fastest_start_and_stop() -> None:
    bound = ramp_rate_bound(RAMP_S, RATE)
    t = np.linspace(0.2, RAMP_S, 25)
    riding = RATE * ramp_travel_s(t, RAMP_S)  # q*(t) when c = max_path_rate from rest
    end = 50.0
    np.testing.assert_allclose(bound(riding, end), RATE * rho_up(t, RAMP_S), rtol=1e-4)
    # The stop mirrors the start in the distance to go.
    np.testing.assert_allclose(bound(end - riding, end), RATE * rho_up(t, RAMP_S), rtol=1e-4)
    assert float(bound(np.array([25.0]), end)[0]) == RATE  # mid-path: the command range alone
    with pytest.raises(NmGymError, match="ramp_time_s must be a positive"):
        ramp_rate_bound(0.0, RATE)


def test_path_rate_constraints_hold_the_bound_at_and_between_grid_points() -> None:
    cap = lambda s, end: 0.1 + s  # noqa: E731 (rad/s)
    grid = np.array([0.0, 0.5, 1.0])
    *_, xbound = PathRateConstraint(4.0, cap).compute_constraint_params(None, grid)
    np.testing.assert_allclose(xbound[:, 1], (0.1 + grid) ** 2)
    a, b, c, F, g, *_ = IntervalPathRateConstraint(cap, 3).compute_constraint_params(None, grid)
    # Row j of interval k: 2 (sigma - s_k) u + x - cap(sigma)^2 <= 0 at sigma = s_k + ds j / 3.
    sigma = np.array([[0.5 / 3, 1.0 / 3], [0.5 + 0.5 / 3, 0.5 + 1.0 / 3]])
    np.testing.assert_allclose(a[:2], 2.0 * (sigma - grid[:2, None]))
    np.testing.assert_allclose(b[:2], 1.0)
    np.testing.assert_allclose(c[:2], -((0.1 + sigma) ** 2))
    assert np.all(a[2] == 0.0) and np.all(c[2] == 0.0)
    np.testing.assert_array_equal(F, np.eye(2))
    np.testing.assert_array_equal(g, 0.0)


def _obs(time_s: float, laps: float, last_command: float) -> np.ndarray:
    obs = np.zeros(len(OBSERVATION_FIELDS), dtype=np.float32)
    obs[OBS_INDEX["time_left_fraction"]] = (SHORT.duration - time_s) / SHORT.duration
    obs[OBS_INDEX["laps"]] = laps
    obs[OBS_INDEX["last_command"]] = last_command
    return obs


@pytest.fixture(scope="module")
def planner() -> TimeOptimal:
    return TimeOptimal.from_params(SHORT)


@pytest.fixture(scope="module")
def caps() -> Caps:
    return Caps.from_params(SHORT, joint_torque_nm=0.3)


@pytest.fixture(scope="module")
def ramped_plan(planner: TimeOptimal, caps: Caps):
    return planner.plan(1.5, caps, rate_bound=ramp_rate_bound(RAMP_S, RATE))


def test_ramped_plan_keeps_the_bound_inside_intervals(ramped_plan) -> None:
    plan = ramped_plan
    bound = ramp_rate_bound(RAMP_S, RATE)
    mid = 0.5 * (plan.q_star_rad[1:] + plan.q_star_rad[:-1])
    cap = bound(mid, plan.end_rad)
    on = cap > 1e-3 * RATE
    assert np.all(plan.path_rate_at(mid)[on] <= cap[on] * (1.0 + 1e-6))
    assert np.all(plan.path_rate_rad_s <= bound(plan.q_star_rad, plan.end_rad) * (1.0 + 1e-9) + 1e-12)
    assert plan.duration_s <= SHORT.duration + 1.0


def test_ramped_policy_commands_plan_rate_over_rho(ramped_plan) -> None:
    policy = RampedTimeOptimalPolicy(ramped_plan, duration_s=SHORT.duration, ramp_time_s=RAMP_S)
    t, laps = 8.0, 0.6  # mid-path, after the rise: rho = 1
    plain = TimeOptimalPolicy(ramped_plan)
    assert float(policy.commanded_rate(_obs(t, laps, 0.1))[0]) == pytest.approx(
        float(plain.commanded_rate(_obs(t, laps, 0.1))[0]), rel=1e-9
    )
    t = 2.0  # on the rise: c = v / rho(t + dt), v from the path rate now rho(t) c0
    rho0, rho1 = quintic_ramp(t, SHORT.duration, RAMP_S)[0], quintic_ramp(t + 0.05, SHORT.duration, RAMP_S)[0]
    s = float(ramped_plan.q_star_rad[len(ramped_plan.q_star_rad) // 10])
    c0 = 0.05
    v = plain._rate_at_step_end(np.array([s]), np.array([rho0 * c0 * RATE]))
    got = policy.commanded_rate(_obs(t, s / (2 * np.pi), c0))
    assert float(got[0]) == pytest.approx(min(float(v[0]) / rho1, RATE), rel=1e-4)
    with pytest.raises(NmGymError, match="ramp=True"):
        env = make_env({"duration": 20.0, "ramp_time": RAMP_S, "ramp": False})
        try:
            RampedTimeOptimalPolicy.from_env(ramped_plan, env)
        finally:
            env.close()


def test_ramped_plan_runs_in_the_ramped_env_as_planned(ramped_plan) -> None:
    info = run_ramped_plan(ramped_plan, SHORT.replace(joint_torque_limits=None))
    assert info["distance_m"] == pytest.approx(ramped_plan.distance_m, rel=2e-3)
    assert not info["singular"] and not info["joint_speed_limit"]


@pytest.mark.slow  # two ceiling searches (about 10-20 s)
def test_ramp_aware_ceiling_is_below_the_ramp_free_one_and_fits_the_cap(planner: TimeOptimal, caps: Caps) -> None:
    result = ramp_aware_ceiling(SHORT, caps, fit_iterations=1)
    planned, free = result.planned.plan, result.planned.ramp_free
    assert planned.distance_m < free.distance_m
    assert planned.duration_s <= SHORT.duration
    # Under the ramps nothing beats the bound-riding start: at most R * (T - T_r) of travel.
    assert planned.distance_m <= SHORT.max_distance_bound_m
    assert result.executed["distance_m"] == pytest.approx(planned.distance_m, rel=5e-3)
    summary = result.summary()
    assert summary["ramp_aware"]["executed"]["distance_m"] == result.executed["distance_m"]
    assert summary["fair"]["distance_m"] == result.fair[1]["distance_m"]
    if result.fitted is not None:  # re-planned under scaled caps: less excess in execution
        assert result.fitted_torque_scale < 1.0
        assert result.excess_of(result.fitted[1]) < result.torque_cap_excess


def test_ramp_aware_arguments_are_checked(planner: TimeOptimal, caps: Caps) -> None:
    with pytest.raises(NmGymError, match="ramp_time_s must lie in"):
        ramp_aware_ceiling_plan(planner, caps, 20.0, 15.0)
    with pytest.raises(NmGymError, match="max_path_rate_rad_s must be set"):
        ramp_aware_ceiling_plan(planner, Caps(joint_torque_nm=0.3, max_path_rate_rad_s=None), 20.0, RAMP_S)
    with pytest.raises(NmGymError, match="needs an env with its ramp"):
        ramp_aware_ceiling(SHORT.replace(ramp=False), caps)


def test_ramp_violation_measures_the_excess_over_rho_r(ramped_plan) -> None:
    assert ramp_violation(ramped_plan, SHORT.duration, RAMP_S, 100.0) == 0.0  # a far looser bound
    # The same profile against a ramp twice as long starts far too fast for it.
    assert ramp_violation(ramped_plan, SHORT.duration, 2 * RAMP_S, RATE) > 0.5
    t = np.array([0.0, 2.5, 5.0, 10.0, 17.5, 20.0])
    np.testing.assert_allclose(ramp_factor(t, 20.0, 5.0), [quintic_ramp(x, 20.0, 5.0)[0] for x in t])
