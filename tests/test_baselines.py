"""Tests of baselines/: scripted policies, rollout, calibration, the evaluate CLI and the reproduction.

The reproduction runs once (module fixture, into a tmp directory); its figures are
checked against the study's Table 1 within the tolerances set in each test. Unit tests of
the calibration and rollout use a short episode so they stay fast.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nm_gym import baselines
from nm_gym.baselines import (
    CalibrationError,
    ConstantSpeed,
    EpisodeMetrics,
    NaturalMotion,
    calibrate_nm,
    calibrate_nm_gain,
    evaluate,
    make_env,
    parse_env_kwargs,
    report,
    reproduce,
    rollout,
)
from nm_gym.baselines.calibrate import MATCH_METRICS
from nm_gym.baselines.plots import ParetoPoint, plot_pareto_from_json
from nm_gym.baselines.results import DIGEST_KEY, png_text
from nm_gym.baselines.study import STUDY_CASES
from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, EPISODE_METRICS, LIMIT_FLAGS, OBS_INDEX, OBSERVATION_FIELDS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.policies import PhaseModulatedNMPower

REPO = Path(__file__).resolve().parents[1]
# A 20 s episode (400 steps) keeps unit tests quick; the physics is the same.
SHORT_ENV = {"duration": 20.0, "ramp_time": 5.0}
TOLERANCE = 0.002
FIGURES = ("fig2_cs1.png", "fig3_nm1.png", "path.png", "pareto.png")


@pytest.fixture(scope="module")
def reproduction(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("results")
    # 4 runs per family (not 10) for the Pareto lines: the cases checked here are the same; about 55 s of CPU.
    # The physics modes' table has its own tests (tests/test_physics_modes.py).
    assert reproduce.main(["--out", str(out), "--sweep-points", "4", "--no-physics"]) == 0
    return out, json.loads((out / "table1.json").read_text())


@pytest.fixture(scope="module")
def short_env():
    env = make_env(SHORT_ENV)
    yield env
    env.close()


def _random_obs(rng: np.random.Generator, n: int) -> np.ndarray:
    obs = rng.uniform(-1.0, 1.0, size=(n, len(OBSERVATION_FIELDS))).astype(np.float32)
    obs[:, OBS_INDEX["det_j_scaled"]] = rng.uniform(-3.0, 8.0, size=n)  # det J in [-0.03, 0.08] m^3
    return obs


# -- policies -----------------------------------------------------------------------------------
@pytest.mark.parametrize("signed_rate", [False, True])
def test_nm_policy_is_b_det_j_from_the_observation(signed_rate: bool) -> None:
    env = make_env({"signed_rate": signed_rate, "max_path_rate": 2.0})
    base = env.unwrapped
    b = 7.5
    policy = NaturalMotion.from_env(env, b)
    assert (policy.max_path_rate, policy.signed_rate) == (2.0, signed_rate)
    obs = _random_obs(np.random.default_rng(0), 16)
    det_j = obs[:, OBS_INDEX["det_j_scaled"]].astype(np.float64) * DET_J_SCALE_M3
    actions, state = policy.predict(obs, state=None, episode_start=np.ones(16, bool), deterministic=True)
    assert state is None
    assert actions.shape == (16, 1) and actions.dtype == np.float32
    expected = np.array([base.rate_to_action(b * d) for d in det_j])
    np.testing.assert_allclose(actions, expected, atol=1e-6)
    # Inside the commandable range the env maps the action back to b det J.
    lo = -base.params.max_path_rate if signed_rate else 0.0
    inside = (b * det_j > lo) & (b * det_j < base.params.max_path_rate)
    assert inside.sum() >= 8
    rates = np.array([base.action_to_rate(a) for a in actions])
    np.testing.assert_allclose(rates[inside], b * det_j[inside], rtol=1e-5, atol=1e-6)
    if not signed_rate:  # past the singularity (det J < 0) the unsigned rate stops at 0
        np.testing.assert_array_equal(rates[det_j < 0], 0.0)
    # Single observation: shape (1,), same value as in the batch.
    single, _ = policy.predict(obs[3])
    assert single.shape == (1,)
    np.testing.assert_array_equal(single, actions[3])
    env.close()


def test_cs_policy_is_constant_and_matches_env_mapping() -> None:
    env = make_env()
    policy = ConstantSpeed.from_env(env, 0.279)
    obs = _random_obs(np.random.default_rng(1), 5)
    actions, _ = policy.predict(obs)
    assert actions.shape == (5, 1)
    np.testing.assert_array_equal(actions, np.repeat(env.unwrapped.rate_to_action(0.279)[None], 5, axis=0))
    assert env.unwrapped.action_to_rate(policy(obs[0])) == pytest.approx(0.279, rel=1e-6)
    env.close()


@pytest.mark.parametrize(
    "make",
    [
        lambda: ConstantSpeed(-0.1),
        lambda: ConstantSpeed(5.0),  # above max_path_rate 4
        lambda: ConstantSpeed(float("nan")),
        lambda: NaturalMotion(-1.0),  # unsigned rates cannot go backwards
        lambda: NaturalMotion(1.0, max_path_rate=0.0),
    ],
)
def test_policies_reject_bad_parameters(make) -> None:
    with pytest.raises(NmGymError):
        make()


def test_policies_reject_bad_observation_shape() -> None:
    with pytest.raises(NmGymError, match="shape"):
        NaturalMotion(1.0).predict(np.zeros(22))


def test_rate_policies_refuse_the_adjugate_mode_whose_action_is_a_gain() -> None:
    env = make_env({"inverse_kinematics": "adjugate", "duration": 5.0, "ramp_time": 1.0})
    try:
        for make in (lambda: ConstantSpeed.from_env(env, 0.3), lambda: NaturalMotion.from_env(env, 12.0)):
            with pytest.raises(NmGymError, match="adjugate"):
                make()
    finally:
        env.close()


# -- rollout ------------------------------------------------------------------------------------
def test_rollout_series_start_at_reset_and_match_metrics(short_env) -> None:
    ep = rollout(short_env, ConstantSpeed.from_env(short_env, 0.3), record_tip=True)
    m, s = ep.metrics, ep.series
    assert s is not None and m.completed
    n = m.n_steps + 1
    assert s.time_s.shape == (n,) and s.time_s[0] == 0.0 and s.time_s[-1] == pytest.approx(20.0)
    assert s.joint_speed_rad_s.shape == (n, 6) and s.joint_torque_nm.shape == (n, 6)
    assert s.det_j_m3.shape == (n,) and s.tip_position_m.shape == (n, 3)
    assert np.max(np.abs(s.joint_speed_rad_s)) == pytest.approx(m.peak_joint_speed_rad_s)
    assert np.max(np.abs(s.joint_torque_nm)) == pytest.approx(m.peak_joint_torque_nm)
    assert np.min(np.abs(s.det_j_m3)) == pytest.approx(m.min_abs_det_j)
    # Distance = integral of the path speed (trapezoid, 20 Hz samples).
    assert np.trapezoid(s.path_speed_m_s, s.time_s) == pytest.approx(m.distance_m, rel=1e-3)
    # The recorded tip stays on the circle (radius 0.2 m about the centre, in its plane).
    centre = short_env.unwrapped.path.centre_m
    np.testing.assert_allclose(np.linalg.norm(s.tip_position_m - centre, axis=1), 0.2, atol=1e-4)
    # Without the flag, no series and the same metrics (deterministic env).
    again = rollout(short_env, ConstantSpeed.from_env(short_env, 0.3))
    assert again.series is None and again.metrics == m


def test_make_env_rejects_unknown_and_invalid_kwargs() -> None:
    with pytest.raises(NmGymError, match=r"unknown env argument.*radiuss"):
        make_env({"radiuss": 0.2})
    with pytest.raises(NmGymError, match="radius"):
        make_env({"radius": -1.0})
    with pytest.raises(NmGymError, match=r"gravity.*'false'"):
        make_env({"gravity": "false"})  # a JSON string is not a bool
    with pytest.raises(NmGymError, match="env_kwargs"):
        make_env([("radius", 0.2)])
    params = EnvParams(radius=0.15, max_path_rate=2.0)
    env = make_env(params)
    assert env.unwrapped.params == params and env.spec.kwargs == {"radius": 0.15, "max_path_rate": 2.0}
    env.close()
    with pytest.raises(NmGymError, match="JSON"):
        parse_env_kwargs("{radius: 1")
    with pytest.raises(NmGymError, match="object"):
        parse_env_kwargs("[1, 2]")


# -- calibration --------------------------------------------------------------------------------
@pytest.mark.parametrize("match", ["distance", "peak-torque"])
def test_calibration_hits_target_from_a_far_guess(short_env, match: str) -> None:
    target = getattr(rollout(short_env, ConstantSpeed.from_env(short_env, 0.3)).metrics, MATCH_METRICS[match])
    cal = calibrate_nm(short_env, match, target, b_guess=0.5, tolerance=TOLERANCE)  # far below: the bracket must grow
    assert abs(cal.relative_error) <= TOLERANCE
    # The reported metrics are those of a fresh NM run at the calibrated b.
    check = rollout(short_env, NaturalMotion.from_env(short_env, cal.b)).metrics
    assert abs(getattr(check, MATCH_METRICS[match]) / target - 1.0) <= TOLERANCE


def test_calibration_rejects_bad_arguments(short_env) -> None:
    with pytest.raises(NmGymError, match="match"):
        calibrate_nm(short_env, "work", 1.0)
    with pytest.raises(NmGymError, match="target"):
        calibrate_nm(short_env, "distance", -1.0)


def test_calibration_error_when_target_cannot_be_bracketed(short_env) -> None:
    with pytest.raises(CalibrationError, match="could not bracket"):
        calibrate_nm(short_env, "distance", 1e4, b_guess=1.0, growth=2.0, max_expansions=3)


def test_calibrate_nm_gain_for_a_study_case(short_env) -> None:
    b = calibrate_nm_gain("NM-1", SHORT_ENV, cs_rate_rad_s=0.3)
    reference = rollout(short_env, ConstantSpeed.from_env(short_env, 0.3)).metrics
    nm = rollout(short_env, NaturalMotion.from_env(short_env, b)).metrics
    assert abs(nm.distance_m / reference.distance_m - 1.0) <= TOLERANCE
    with pytest.raises(NmGymError, match="case"):
        calibrate_nm_gain("NM-4")


def test_package_exports_resolve() -> None:
    for name in baselines.__all__:
        assert getattr(baselines, name) is not None, name
    assert callable(baselines.rollout) and callable(baselines.run_sweep)


# -- the reproduction ---------------------------------------------------------------------------
@pytest.mark.slow
def test_table1_json_schema(reproduction) -> None:
    _, data = reproduction
    assert {"cases", "study"} <= set(data)
    assert set(data["cases"]) == {"CS-1", "NM-1", "NM-2", "NM-3"}
    for name, case in data["cases"].items():
        assert set(report.CASE_KEYS) <= set(case), name
        for key in EPISODE_METRICS:
            assert isinstance(case[key], float) and math.isfinite(case[key]), (name, key)
        if name == "CS-1":
            assert case["rule"] == "cs" and case["rate_rad_s"] == 0.279 and case["b"] is None
        else:
            assert case["rule"] == "nm" and case["rate_rad_s"] is None and case["b"] > 0.0
    assert data["study"] == json.loads(json.dumps(STUDY_CASES))
    assert data["study"]["NM-2"]["b"] == 4.11 and data["study"]["CS-1"]["power_study_unit"] == 486.7
    for ratio in data["ratios"].values():
        assert set(ratio) == {"ours", "study"}
    assert (reproduction[0] / "table1.md").read_text().startswith("## Table 1")


@pytest.mark.slow
def test_reproduction_calibrations_hit_cs1(reproduction) -> None:
    cases = reproduction[1]["cases"]
    cs = cases["CS-1"]
    for name, key in (("NM-1", "distance_m"), ("NM-2", "peak_joint_speed_rad_s"), ("NM-3", "peak_joint_torque_nm")):
        assert abs(cases[name][key] / cs[key] - 1.0) <= TOLERANCE, name


@pytest.mark.slow
def test_cs1_kinematics_match_the_study(reproduction) -> None:
    cs = reproduction[1]["cases"]["CS-1"]
    assert cs["distance_m"] == pytest.approx(2.51, rel=0.005)
    assert cs["peak_joint_speed_rad_s"] == pytest.approx(0.803, rel=0.03)
    assert cs["peak_joint_speed_joint"] == "S1"


@pytest.mark.slow
def test_nm_ratios_match_the_study(reproduction) -> None:
    cases = reproduction[1]["cases"]
    cs = cases["CS-1"]
    assert cases["NM-1"]["peak_joint_speed_rad_s"] / cs["peak_joint_speed_rad_s"] == pytest.approx(0.33, rel=0.15)
    assert cases["NM-2"]["distance_m"] / cs["distance_m"] == pytest.approx(3.04, rel=0.10)


@pytest.mark.slow
def test_time_optimal_row_beats_nm3_within_the_cap(reproduction) -> None:
    data = reproduction[1]
    to3, cases = data["beyond_the_study"]["TO-3"], data["cases"]
    assert set(report.CASE_KEYS) <= set(to3)
    assert to3["distance_m"] > cases["NM-3"]["distance_m"]
    assert to3["peak_joint_torque_nm"] <= 1.02 * cases["CS-1"]["peak_joint_torque_nm"]
    assert to3["distance_m"] == pytest.approx(to3["planned"]["distance_m"], rel=0.01)
    assert "learned" not in data["beyond_the_study"]


@pytest.mark.slow
def test_nm_power_row_beats_nm3_under_the_cap(reproduction) -> None:
    data = reproduction[1]
    row, cases = data["beyond_the_study"]["NM-p*"], data["cases"]
    assert set(report.CASE_KEYS) <= set(row)
    assert 0.0 < row["p"] < 1.0 and row["k"] > 0.0
    # p = 0 is NM-3 and p = 1 is CS-1, both calibrated to the same cap: NM-p* is at least as far.
    tried = {t["p"]: t["distance_m"] for t in row["tried"]}
    assert tried[0.0] == pytest.approx(cases["NM-3"]["distance_m"], rel=0.002)
    assert tried[1.0] == pytest.approx(cases["CS-1"]["distance_m"], rel=0.002)
    assert row["distance_m"] == max(tried.values()) > cases["NM-3"]["distance_m"]
    assert row["peak_joint_torque_nm"] == pytest.approx(cases["CS-1"]["peak_joint_torque_nm"], rel=0.002)


@pytest.mark.slow
def test_ramp_aware_ceiling_row_is_between_nm_power_and_to3(reproduction) -> None:
    data = reproduction[1]
    extra = data["beyond_the_study"]
    row = extra["TO-3r"]
    assert set(report.CASE_KEYS) <= set(row) and row["ramp"] is True
    assert extra["NM-p*"]["distance_m"] < row["distance_m"] < extra["TO-3"]["distance_m"]
    assert row["planned"]["distance_m"] < extra["TO-3"]["planned"]["distance_m"]
    # The row's run keeps every cap with no excess (re-planned under scaled caps when the first run did not).
    assert row["completed"] and row["keeps_caps"] and row["cap_excess"] <= 0.0
    assert row["executed_unfitted"]["cap_excess"] > 0.0 and 0.9 < row["torque_scale"] < 1.0
    assert row["distance_m"] == pytest.approx(row["planned_fitted"]["distance_m"], rel=0.005)
    md = (reproduction[0] / "table1.md").read_text()
    assert "| TO-3r |" in md and "| NM-p* |" in md


@pytest.mark.slow  # the reproduction fixture (about 55 s of CPU: NM-p* and TO-3r included)
def test_figures_are_written(reproduction, tmp_path: Path) -> None:
    out, _ = reproduction
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert len(data) > 10_000 and data.startswith(b"\x89PNG\r\n\x1a\n"), name
        # No matplotlib version in the file; the digest of the data it shows instead.
        text = png_text(out / name)
        assert "Software" not in text and len(text[DIGEST_KEY]) == 64, name
    # Callers (nm_gym.train.evaluate) add labelled points to the Pareto plot from the saved data.
    extra = ParetoPoint("agent", 3.0, 0.5, 0.6, marker="*", color="tab:green")
    redrawn = plot_pareto_from_json(out / "pareto.json", tmp_path / "pareto_extra.png", [extra])
    assert redrawn.stat().st_size > 10_000


# -- the evaluate command line ------------------------------------------------------------------
def _evaluate(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "nm_gym.baselines.evaluate", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--policy", "pid"], "invalid choice"),
        (["--policy", "cs"], "--rate"),
        (["--policy", "nm"], "--b"),
        (["--policy", "nm", "--match", "distance"], "--rate"),
        (["--policy", "cs", "--rate", "-0.1"], "--rate"),
        (["--policy", "cs", "--rate", "0.2", "--env-kwargs", "{radius: 1"], "JSON"),
        (["--policy", "cs", "--rate", "0.2", "--env-kwargs", '{"radiuss": 0.2}'], "radiuss"),
        (["--policy", "cs", "--rate", "0.2", "--env-kwargs", '{"radius": -1}'], "radius"),
        (["--policy", "search"], "--search-file"),
        (["--policy", "search", "--search-file", "/nonexistent/s.json"], "/nonexistent/s.json"),
        (["--policy", "search", "--search-file", "results/search_warm_0.json", "--k", "2"], "--k"),
        (["--policy", "search", "--search-file", "results/search_warm_0.json", "--gain-fraction", "0"], "--gain-fraction"),
        (["--policy", "nm", "--b", "3", "--gain-fraction", "0.9"], "--gain-fraction"),
    ],
)
def test_evaluate_rejects_bad_arguments(args: list[str], needle: str, capsys) -> None:
    # In-process (the module's main): any exception other than argparse's exit fails the test.
    with pytest.raises(SystemExit) as exc:
        evaluate.main(args)
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "error:" in err and needle in err


def test_evaluate_match_writes_json(tmp_path: Path) -> None:
    path = tmp_path / "nm.json"
    proc = _evaluate(
        "--policy",
        "nm",
        "--match",
        "distance",
        "--rate",
        "0.3",
        "--env-kwargs",
        json.dumps(SHORT_ENV),
        "--json",
        str(path),
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(path.read_text())
    assert data["policy"] == "nm" and data["rate_rad_s"] == 0.3 and data["b"] > 0.0
    assert data["env_kwargs"] == SHORT_ENV
    reference = data["calibration"]["reference_cs"]["distance_m"]
    assert abs(data["distance_m"] / reference - 1.0) <= TOLERANCE


def test_evaluate_runs_a_search_schedule_scaled_by_the_gain_fraction(tmp_path: Path) -> None:
    schedule = {"k": 2.0, "p": 0.4, "a": [0.1, -0.05], "b": [0.02, 0.0]}
    search_file = tmp_path / "search.json"
    search_file.write_text(json.dumps({"best": {**schedule, "distance_m": 99.0}}))
    path = tmp_path / "out.json"
    proc = _evaluate("--policy", "search", "--search-file", str(search_file), "--gain-fraction", "0.9", "--env-kwargs", json.dumps(SHORT_ENV), "--json", str(path))
    assert proc.returncode == 0, proc.stderr
    data = json.loads(path.read_text())
    env = make_env(SHORT_ENV)
    try:
        want = rollout(env, PhaseModulatedNMPower.from_env(env, 0.9 * 2.0, 0.4, schedule["a"], schedule["b"])).metrics
    finally:
        env.close()
    assert data["k"] == pytest.approx(1.8) and data["gain_fraction"] == 0.9 and data["a"] == schedule["a"]
    assert data["distance_m"] == pytest.approx(want.distance_m) and data["distance_m"] != 99.0


@pytest.mark.parametrize("flag", LIMIT_FLAGS)
def test_evaluate_names_every_limit_flag_that_ended_the_episode(flag: str) -> None:
    values = dict.fromkeys(EPISODE_METRICS, 1.0) | {"peak_joint_speed_joint": "S1", "peak_joint_torque_joint": "S2"}
    flags = dict.fromkeys(LIMIT_FLAGS, False) | {flag: True}
    metrics = EpisodeMetrics(**values, duration_s=3.0, n_steps=60, terminated=True, truncated=False, **flags)
    text = evaluate.format_result(
        evaluate.EvaluateResult(evaluate.EvaluateSettings("cs", rate_rad_s=0.2), metrics, None)
    )
    assert f"ended on: {flag}" in text


# -- a rerun changes nothing ----------------------------------------------------------------------
QUICK_REPRODUCTION = ["--no-time-optimal", "--no-nm-power", "--no-physics", "--sweep-points", "2"]


@pytest.mark.slow  # four quick reproductions (about 30 s)
def test_a_rerun_of_the_reproduction_changes_no_file_and_a_change_needs_force(tmp_path: Path, capsys) -> None:
    out = tmp_path / "results"
    assert reproduce.main(["--out", str(out), *QUICK_REPRODUCTION]) == 0
    files = sorted(out.iterdir())
    assert {p.name for p in files} == {"table1.json", "table1.md", "reproduce_settings.json", "pareto.json", *FIGURES}
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in files}
    capsys.readouterr()
    assert reproduce.main(["--out", str(out), *QUICK_REPRODUCTION]) == 0
    assert all(line.startswith("unchanged ") for line in capsys.readouterr().out.splitlines() if line.startswith(("wrote", "unchanged")))
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(out.iterdir())} == before
    # The results would change (another sweep): refused without --force, nothing written; replaced with it.
    with pytest.raises(SystemExit) as exc:
        reproduce.main(["--out", str(out), *QUICK_REPRODUCTION[:-1], "3"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "pareto.json" in err and "--force" in err and "table1.json" not in err
    assert {p.name: p.read_bytes() for p in sorted(out.iterdir())} == {k: v[0] for k, v in before.items()}
    assert reproduce.main(["--out", str(out), *QUICK_REPRODUCTION[:-1], "3", "--force"]) == 0
    assert (out / "pareto.json").read_bytes() != before["pareto.json"][0]
    assert (out / "fig2_cs1.png").read_bytes() == before["fig2_cs1.png"][0]  # its data did not change: not redrawn
    table = json.loads((out / "table1.json").read_text())
    assert table["precision_significant_digits"] == report.TABLE1_DIGITS and "provenance" in table
    assert (out / "table1.md").read_text() == report.format_table(table)  # the Markdown is the rounded document's
