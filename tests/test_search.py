"""Tests of the black-box (CEM) search over the phase-modulated NM-p schedule."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from nm_gym.baselines import search
from nm_gym.baselines.search import SearchSettings, policy_of, run_search, score
from nm_gym.errors import NmGymError
from nm_gym.policies import PhaseModulatedNMPower
from nm_gym.rollout import EpisodeMetrics, make_env, rollout

# A 10 s episode and a handful of episodes: the search's plumbing, not its result.
TINY_ENV = {"duration": 10.0, "ramp_time": 2.5}
# The cap sits near the first mean's peak torque (0.526 N m), so that some draws are feasible and some not.
TINY = SearchSettings(budget=6, population=3, seed=3, n_fourier=1, cap_nm=0.55, env_kwargs=TINY_ENV)


def _metrics(**changes) -> EpisodeMetrics:
    base = dict(
        distance_m=2.0,
        peak_joint_speed_rad_s=0.5,
        peak_joint_speed_joint="S1",
        peak_joint_torque_nm=0.5,
        peak_joint_torque_joint="S2",
        work_j=1.0,
        max_tracking_error_m=1e-7,
        min_abs_det_j=0.01,
        duration_s=60.0,
        n_steps=1200,
        terminated=True,
        truncated=False,
        singular=False,
        joint_speed_limit=False,
        joint_torque_limit=False,
        joint_position_limit=False,
    )
    return EpisodeMetrics(**{**base, **changes})


def test_score_puts_every_infeasible_episode_below_every_feasible_one() -> None:
    cap = 0.6
    assert score(_metrics(), cap) == 2.0
    assert score(_metrics(distance_m=0.0), cap) == 0.0
    over = score(_metrics(distance_m=50.0, peak_joint_torque_nm=0.61), cap)
    far_over = score(_metrics(distance_m=50.0, peak_joint_torque_nm=1.2), cap)
    cut = score(_metrics(distance_m=50.0, singular=True, terminated=True), cap)
    assert far_over < over < 0.0 and cut == -1.0
    assert score(_metrics(peak_joint_torque_nm=cap), cap) == 2.0  # at the cap is feasible


def test_policy_of_maps_theta_to_the_schedule() -> None:
    env = make_env(TINY_ENV)
    try:
        theta = np.array([np.log(2.0), 1.7, 0.1, -0.2, 0.3, 0.0])
        policy = policy_of(theta, env)
    finally:
        env.close()
    assert isinstance(policy, PhaseModulatedNMPower)
    assert policy.k == pytest.approx(2.0) and policy.p == 1.0  # p clipped to [0, 1]
    np.testing.assert_array_equal(policy.a, [0.1, 0.3])
    np.testing.assert_array_equal(policy.b, [-0.2, 0.0])


def test_search_is_deterministic_given_the_seed_and_its_best_replays() -> None:
    first, second = run_search(TINY, progress=False), run_search(TINY, progress=False)
    assert first.n_episodes == second.n_episodes == TINY.budget
    assert first.history == second.history
    assert 0 < first.n_feasible < TINY.budget  # the cap splits the draws
    assert first.best_theta is not None and second.best_theta is not None
    np.testing.assert_array_equal(first.best_theta, second.best_theta)
    env = make_env(TINY_ENV)
    try:
        replay = rollout(env, policy_of(first.best_theta, env)).metrics
    finally:
        env.close()
    assert replay.distance_m == first.best_distance_m
    assert replay.completed and replay.peak_joint_torque_nm <= TINY.cap_nm
    other = run_search(dataclasses.replace(TINY, seed=4), progress=False)
    assert other.history != first.history


def test_search_command_writes_its_result(tmp_path: Path, capsys) -> None:
    out = tmp_path / "search.json"
    argv = ["--budget", "4", "--population", "2", "--seed", "1", "--fourier", "1", "--no-progress"]
    argv += ["--env-kwargs", json.dumps(TINY_ENV), "--cap", "0.55", "--out", str(out)]
    assert search.main(argv) == 0
    data = json.loads(out.read_text())
    assert data["n_episodes"] == 4 and data["settings"]["seed"] == 1 and data["cap_nm"] == 0.55
    assert data["wall_time_s"] > 0.0 and len(data["history"]) == 2
    printed = capsys.readouterr().out
    assert "wall time" in printed or "no feasible episode" in printed
    if data["best"] is not None:
        assert data["best_distance_m"] == data["best"]["distance_m"]
        assert data["best"]["peak_joint_torque_nm"] <= 0.55


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--budget", "1", "--population", "2"], "budget (1) must be at least one generation"),
        (["--population", "1"], "population must be an integer in [2, 10000], got 1"),
        (["--seed", "-1"], "seed must be a non-negative integer"),
        (["--cap", "-0.5"], "cap_nm must be None or a positive"),
        (["--env-kwargs", '{"radiuss": 1}'], "unknown env arguments"),
    ],
)
def test_search_rejects_bad_arguments(argv: list[str], needle: str, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        search.main(argv)
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err


def test_warm_start_draws_the_first_generation_around_the_given_nm_p() -> None:
    from nm_gym.policies import NaturalMotionPower

    warm = dataclasses.replace(TINY, budget=3, initial_k=2.0, initial_p=0.3, initial_std=1e-9, min_std=1e-9, cap_nm=10.0)
    result = run_search(warm, progress=False)
    env = make_env(TINY_ENV)
    try:
        nm_p = rollout(env, NaturalMotionPower.from_env(env, 2.0, 0.3)).metrics
    finally:
        env.close()
    assert result.best_theta[:2] == pytest.approx([np.log(2.0), 0.3], abs=1e-6)
    assert result.best_distance_m == pytest.approx(nm_p.distance_m, rel=1e-6)


def test_settings_reject_bad_values() -> None:
    for field_name, value in (("initial_k", 0.0), ("initial_k", float("nan")), ("initial_p", 1.5)):
        with pytest.raises(NmGymError, match=field_name):
            SearchSettings(**{field_name: value})
    with pytest.raises(NmGymError, match="elite_fraction"):
        SearchSettings(elite_fraction=0.9)
    with pytest.raises(NmGymError, match="initial_std"):
        SearchSettings(initial_std=0.0)
