"""Tests of NM-p (the power-law family between NM and CS), its calibration and the search for p*."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from nm_gym.baselines import evaluate
from nm_gym.baselines.calibrate import calibrate_gain, calibrate_nm, calibrate_nm_power, initial_k_guess
from nm_gym.baselines.nm_power import NmPowerResult, PowerLawPoint, best_nm_power, best_power_law
from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, OBS_INDEX, OBSERVATION_FIELDS
from nm_gym.errors import NmGymError
from nm_gym.policies import ConstantSpeed, NaturalMotion, NaturalMotionPower, PhaseModulatedNMPower
from nm_gym.rollout import EpisodeMetrics, make_env, rollout

# A 20 s episode keeps these quick; the physics is the same.
SHORT_ENV = {"duration": 20.0, "ramp_time": 5.0}
TEN_S_ENV = {"duration": 10.0, "ramp_time": 2.5}


@pytest.fixture(scope="module")
def short_env():
    env = make_env(SHORT_ENV)
    yield env
    env.close()


def _obs(det_j_m3: np.ndarray, q_star: np.ndarray | None = None) -> np.ndarray:
    obs = np.zeros((det_j_m3.size, len(OBSERVATION_FIELDS)), dtype=np.float32)
    obs[:, OBS_INDEX["det_j_scaled"]] = det_j_m3 / DET_J_SCALE_M3
    q = np.zeros(det_j_m3.size) if q_star is None else q_star
    obs[:, OBS_INDEX["cos_q_star"]] = np.cos(q)
    obs[:, OBS_INDEX["sin_q_star"]] = np.sin(q)
    return obs


def _det(obs: np.ndarray) -> np.ndarray:
    return obs[:, OBS_INDEX["det_j_scaled"]].astype(np.float64) * DET_J_SCALE_M3


# -- the policy ---------------------------------------------------------------------------------
def test_nm_power_at_p0_is_nm_and_at_p1_is_cs_for_positive_det_j() -> None:
    obs = _obs(np.array([0.004, 0.011, 0.03, 0.07]))
    k = 9.0
    np.testing.assert_allclose(NaturalMotionPower(k, 0.0).commanded_rate(obs), NaturalMotion(k).commanded_rate(obs))
    np.testing.assert_array_equal(NaturalMotionPower(k, 0.0).predict(obs)[0], NaturalMotion(k).predict(obs)[0])
    np.testing.assert_allclose(NaturalMotionPower(0.3, 1.0).commanded_rate(obs), ConstantSpeed(0.3).commanded_rate(obs))


@pytest.mark.parametrize("p", [0.25, 0.5, 0.8])
def test_nm_power_is_k_times_det_j_to_the_one_minus_p(p: float) -> None:
    obs = _obs(np.array([-0.02, 0.002, 0.011, 0.05]))
    det = _det(obs)
    k = 2.5
    expected = k * np.sign(det) * np.abs(det) ** (1.0 - p)
    np.testing.assert_allclose(NaturalMotionPower(k, p).commanded_rate(obs), expected, rtol=1e-12)
    # The action: the env's one mapping, negative rates clipped to 0 (signed_rate=False).
    actions = NaturalMotionPower(k, p).predict(obs)[0][:, 0]
    np.testing.assert_allclose(actions, np.clip(expected / 2.0 - 1.0, -1.0, 1.0), atol=1e-6)  # max_path_rate 4
    # Halving |det J| scales the command by 2^-(1-p): the slow-down near P is milder for larger p.
    half = _obs(det / 2.0)
    ratio = NaturalMotionPower(k, p).commanded_rate(half) / NaturalMotionPower(k, p).commanded_rate(obs)
    np.testing.assert_allclose(ratio, 2.0 ** -(1.0 - p), rtol=1e-5)


def test_nm_power_rejects_bad_parameters() -> None:
    for k, p, needle in ((1.0, -0.1, "p must lie in"), (1.0, 1.5, "p must lie in"), (-1.0, 0.5, "k must be >= 0")):
        with pytest.raises(NmGymError, match=needle):
            NaturalMotionPower(k, p)
    with pytest.raises(NmGymError, match="p must be finite"):
        NaturalMotionPower(1.0, float("nan"))
    NaturalMotionPower(-1.0, 0.5, signed_rate=True)  # backward motion allowed when signed


def test_phase_modulation_is_exp_of_the_fourier_series_in_q_star() -> None:
    q = np.linspace(0.0, 2.0 * np.pi, 9)
    obs = _obs(np.full(q.size, 0.02), q)
    a, b = np.array([0.3, -0.1]), np.array([0.2, 0.05])
    policy = PhaseModulatedNMPower(3.0, 0.4, a, b)
    base = NaturalMotionPower(3.0, 0.4).commanded_rate(obs)
    qf = np.arctan2(obs[:, OBS_INDEX["sin_q_star"]], obs[:, OBS_INDEX["cos_q_star"]]).astype(np.float64)
    series = sum(a[j] * np.cos((j + 1) * qf) + b[j] * np.sin((j + 1) * qf) for j in range(2))
    np.testing.assert_allclose(policy.commanded_rate(obs), base * np.exp(series), rtol=1e-5)
    np.testing.assert_allclose(PhaseModulatedNMPower(3.0, 0.4).commanded_rate(obs), base)  # no terms: NM-p
    with pytest.raises(NmGymError, match="one length"):
        PhaseModulatedNMPower(3.0, 0.4, [0.1, 0.2], [0.1])


# -- calibration --------------------------------------------------------------------------------
def test_calibrate_gain_is_calibrate_nm_for_nm(short_env) -> None:
    target = 0.5
    nm = calibrate_nm(short_env, "distance", target, b_guess=5.0)
    gain = calibrate_gain(short_env, lambda b: NaturalMotion.from_env(short_env, b), "distance", target, gain_guess=5.0)
    assert gain.b == nm.b and gain.n_runs == nm.n_runs


@pytest.mark.parametrize("p", [0.0, 0.4, 1.0])
def test_nm_power_calibration_hits_the_cap(short_env, p: float) -> None:
    cap = 0.2  # N m, reachable on the 20 s episode
    cal = calibrate_nm_power(short_env, p, "peak-torque", cap)
    assert abs(cal.relative_error) <= 0.002 and cal.metrics.completed
    again = rollout(short_env, NaturalMotionPower.from_env(short_env, cal.b, p)).metrics
    assert again.peak_joint_torque_nm == pytest.approx(cal.achieved, rel=1e-12)
    if p == 1.0:  # NM-p at p = 1 is CS: calibrating k is calibrating CS's rate
        cs = rollout(short_env, ConstantSpeed.from_env(short_env, cal.b)).metrics
        assert cs.peak_joint_torque_nm == pytest.approx(cal.achieved, rel=1e-9)


def test_initial_k_guess_starts_at_the_cs_rate(short_env) -> None:
    obs, _ = short_env.reset()
    det = float(NaturalMotion.det_j_m3(obs)[0])
    for p in (0.0, 0.3, 1.0):
        k = initial_k_guess(short_env, 0.279, p)
        assert float(NaturalMotionPower(k, p).commanded_rate(obs)[0]) == pytest.approx(0.279, rel=1e-6), (p, det)
    with pytest.raises(NmGymError, match="p must lie in"):
        initial_k_guess(short_env, 0.279, 2.0)


# -- the search for p* --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def best_short() -> NmPowerResult:
    return best_nm_power(SHORT_ENV, 0.2, grid_points=3, xatol=0.05)


@pytest.mark.slow  # about 8 s: some 8 calibrations
def test_best_nm_power_beats_both_ends_under_the_cap(best_short: NmPowerResult) -> None:
    r = best_short
    assert 0.0 <= r.p <= 1.0 and r.match == "peak-torque" and r.cap == 0.2
    assert {0.0, 0.5, 1.0} <= set(r.tried)
    # The best is the farthest of every p tried, and it is an interior p (NM and CS are both beaten).
    assert r.metrics.distance_m == max(d for _, d in r.tried.values())
    assert r.metrics.distance_m > max(r.tried[0.0][1], r.tried[1.0][1])
    assert 0.0 < r.p < 1.0
    assert r.metrics.peak_joint_torque_nm == pytest.approx(0.2, rel=0.002)
    assert r.k == r.tried[r.p][0]
    # Replayed: the same episode.
    env = make_env(SHORT_ENV)
    try:
        replay = rollout(env, NaturalMotionPower.from_env(env, r.k, r.p)).metrics
    finally:
        env.close()
    assert replay.distance_m == r.metrics.distance_m
    assert json.loads(json.dumps(r.to_dict()))["p"] == r.p
    assert r.n_episodes >= len(r.tried)


def test_best_nm_power_rejects_bad_arguments() -> None:
    with pytest.raises(NmGymError, match="match must be one of"):
        best_nm_power(SHORT_ENV, 0.2, match="distance")
    with pytest.raises(NmGymError, match="grid_points"):
        best_nm_power(SHORT_ENV, 0.2, grid_points=2)
    with pytest.raises(NmGymError, match="cap must be a positive"):
        best_nm_power(SHORT_ENV, -1.0)
    with pytest.raises(NmGymError, match="unknown env arguments"):
        best_nm_power({"radiuss": 0.2}, 0.2)


# -- the command line ---------------------------------------------------------------------------
def test_evaluate_nmp_runs_and_calibrates(tmp_path: Path, capsys) -> None:
    env_kwargs = json.dumps(SHORT_ENV)
    assert evaluate.main(["--policy", "nmp", "--k", "2.0", "--p", "0.5", "--env-kwargs", env_kwargs]) == 0
    assert "NM-p, qdot* = k sgn(det J) |det J|^(1-p), k = 2" in capsys.readouterr().out
    out = tmp_path / "nmp.json"
    args = ["--policy", "nmp", "--match", "peak-torque", "--rate", "0.2", "--p", "0.5", "--env-kwargs", env_kwargs]
    assert evaluate.main([*args, "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["policy"] == "nmp" and data["p"] == 0.5 and data["b"] is None
    assert abs(data["calibration"]["relative_error"]) <= 0.002
    cs = data["calibration"]["reference_cs"]
    assert data["peak_joint_torque_nm"] == pytest.approx(cs["peak_joint_torque_nm"], rel=0.002)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--policy", "nmp", "--k", "1"], "needs --p in [0, 1]"),
        (["--policy", "nmp", "--p", "0.5"], "needs --k, or --match"),
        (["--policy", "nmp", "--p", "0.5", "--k", "1", "--b", "2"], "--b applies to --policy nm only"),
        (["--policy", "nmp", "--p", "0.5", "--k", "1", "--match", "distance", "--rate", "0.2"], "either --k or --match"),
        (["--policy", "nm", "--b", "1", "--p", "0.5"], "--k and --p apply to --policy nmp only"),
        (["--policy", "nmp", "--p", "0.5", "--match", "distance"], "--match needs --rate > 0"),
    ],
)
def test_evaluate_nmp_rejects_bad_arguments(args: list[str], needle: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        evaluate.main(args)
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err


def test_best_nm_power_uses_known_calibrations_instead_of_running_them() -> None:
    env = make_env(TEN_S_ENV)
    try:
        fake = rollout(env, NaturalMotionPower.from_env(env, 1.0, 0.0)).metrics
    finally:
        env.close()
    far = dataclasses.replace(fake, distance_m=100.0)  # no schedule goes this far in 10 s
    r = best_nm_power(TEN_S_ENV, 0.2, grid_points=3, xatol=0.3, known={0.0: (1.0, far), 1.0: (0.3, fake)})
    assert r.p == 0.0 and r.k == 1.0 and r.metrics is far  # the known best wins, never re-run
    assert r.tried[1.0] == (0.3, fake.distance_m)
    assert 0.5 in r.tried and r.n_episodes > 0
    with pytest.raises(NmGymError, match="known must map"):
        best_nm_power(TEN_S_ENV, 0.2, known={2.0: (1.0, fake)})


# -- the search over p, on a model of D(p) --------------------------------------------------------
def _distance_point(distance_m: float, n_episodes: int = 7) -> PowerLawPoint:
    fields = dict.fromkeys(("peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j", "max_tracking_error_m", "min_abs_det_j"), 1.0)
    metrics = EpisodeMetrics(
        distance_m=distance_m, peak_joint_speed_joint="S1", peak_joint_torque_joint="S2", duration_s=60.0, n_steps=1200,
        terminated=True, truncated=False, singular=False, joint_speed_limit=False, joint_torque_limit=False,
        joint_position_limit=False, **fields,
    )
    return PowerLawPoint(1.0, metrics, n_episodes)


def test_best_power_law_takes_the_grid_then_brent_to_the_peak() -> None:
    calls: list[float] = []

    def evaluate(p: float) -> PowerLawPoint:
        calls.append(p)
        return _distance_point(5.0 - (p - 0.37) ** 2)

    r = best_power_law(evaluate, grid_points=5, xatol=0.01)
    assert calls[:5] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert all(0.0 <= p <= 0.5 for p in calls[5:])  # Brent between the best grid point's (0.25) neighbours
    assert r.p == pytest.approx(0.37, abs=0.01) and not r.budget_spent
    assert r.n_episodes == 7 * len(calls) and set(r.tried) == set(calls)


def test_best_power_law_stops_at_its_budget_and_keeps_the_known_points() -> None:
    calls: list[float] = []

    def evaluate(p: float) -> PowerLawPoint:
        calls.append(p)
        return _distance_point(1.0 + p)

    # 7 episodes per p: after 3 p (21 episodes) the budget of 20 is spent.
    r = best_power_law(evaluate, grid_points=5, max_episodes=20, known={0.25: _distance_point(9.0, 100)})
    assert calls == [0.0, 0.5, 0.75] and r.budget_spent and r.n_episodes == 21
    assert r.p == 0.25 and r.best.distance_m == 9.0  # the known point is never re-run and can win


def test_a_p_without_a_gain_never_wins_and_all_without_one_give_none() -> None:
    def evaluate(p: float) -> PowerLawPoint:
        return _distance_point(2.0) if p == 0.5 else PowerLawPoint(None, None, 3)

    assert best_power_law(evaluate, grid_points=3, xatol=0.1).p == 0.5
    none = best_power_law(lambda p: PowerLawPoint(None, None, 3), grid_points=3, xatol=0.1)
    assert math.isnan(none.p) and none.best.metrics is None
    for bad in ({"grid_points": 2}, {"xatol": 0.0}, {"max_episodes": 0}):
        with pytest.raises(NmGymError):
            best_power_law(evaluate, **bad)  # type: ignore[arg-type]
