"""Tests of python -m nm_gym.baselines.task_references: the ceiling, NM-p and the cache by parts (CS and NM-3: tests/test_tasks.py)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import pytest

from nm_gym.baselines import task_references as refs
from nm_gym.policies import NaturalMotionPower
from nm_gym.rollout import EpisodeMetrics, make_env, rollout
from nm_gym.baselines.time_optimal import TimeOptimal
from nm_gym.baselines.time_optimal.planner import planner_follows_env
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.tasks import Task, load_task_set


def _row(nm3_m: float | None, ceiling_m: float | None, keeps: bool = True) -> dict:
    task = {"torque_cap_nm": 0.7, "singular_distance_m": 0.05}
    no_flags = {flag: False for flag in refs.LIMIT_FLAGS}
    nm3 = {"b": None} if nm3_m is None else {"b": 10.0, "distance_m": nm3_m, "in_task_env": no_flags}
    ceiling = (
        {"available": False, "reason": "x"}
        if ceiling_m is None
        else {"available": True, "fair": {"distance_m": ceiling_m, "keeps_caps": keeps}}
    )
    return {"task": task, "cs": {"distance_m": 1.0, "peak_joint_torque_nm": 0.3}, "nm3": nm3, "ceiling": ceiling}


def test_ceiling_statistics_count_tasks_with_a_ceiling_and_take_the_median_ratio() -> None:
    rows = [
        _row(2.0, 4.0),
        _row(2.0, 3.0),
        _row(1.0, 5.0),
        _row(2.0, None),
        _row(2.0, 9.0, keeps=False),
        _row(None, 2.0),
    ]
    stats = refs.ceiling_statistics(rows)
    # The run over the cap is no ceiling; a task without NM-3 has a ceiling but no ratio.
    assert stats["n_tasks"] == 6 and stats["n_with_ceiling"] == 4 and stats["n_ratios"] == 3
    assert (
        stats["median_ceiling_over_nm3"] == 2.0
        and stats["min_ceiling_over_nm3"] == 1.5
        and stats["max_ceiling_over_nm3"] == 5.0
    )
    text = refs.format_summary(rows)
    assert "ceiling in 4/6 tasks" in text and "median 2.000" in text and "(over the cap)" in text
    assert refs.ceiling_distance_m(rows[3]) is None and refs.ceiling_distance_m(rows[0]) == 4.0


def test_same_path_holds_the_start_phase_and_pose() -> None:
    params = EnvParams(singular_distance_m=0.05, start_phase_rad=2.0)
    planner = TimeOptimal.from_params(params)
    env = make_env(params)
    try:
        env.reset()
        assert planner_follows_env(planner, env.unwrapped)
        # A planner from phase 0 on the same path is not the env's start.
        other = TimeOptimal(path=planner.path, start_qpos_rad=planner.spline(-2.0), start_phase_rad=0.0)
        assert not planner_follows_env(other, env.unwrapped)
    finally:
        env.close()
    assert math.isclose(planner.start_phase_rad, 2.0)


def test_planner_arguments_are_checked() -> None:
    from nm_gym.errors import NmGymError

    with pytest.raises(NmGymError, match="start_qpos_rad"):
        TimeOptimal(path=TimeOptimal().path)
    with pytest.raises(NmGymError, match="need the path"):
        TimeOptimal(start_phase_rad=1.0)
    with pytest.raises(NmGymError, match="TipPath"):
        TimeOptimal(path="circle", start_qpos_rad=[0.0] * 6)  # type: ignore[arg-type]


@pytest.mark.slow
def test_a_held_out_task_has_a_ramp_aware_ceiling_that_keeps_its_cap() -> None:
    from nm_gym.tasks import load_task_set

    task = load_task_set("test")[0]
    ceiling = refs._ceiling(task)
    assert ceiling["available"], ceiling.get("reason")
    fair = ceiling["fair"]
    assert fair["keeps_caps"] and fair["distance_m"] > 0.0
    assert not any(ceiling["executed_flags"].values())


# -- NM-p ---------------------------------------------------------------------------------------
P = 0.4


def _nm_power_row(
    nm3_m: float | None,
    nm_power_m: float | None,
    ceiling_m: float | None = None,
    limited_by: str = "cap",
    k_cap_m: float | None = None,
    calibrated: bool = True,
) -> dict:
    """A row with NM-p: ``nm_power_m`` its task-env distance (None: no k), ``k_cap_m`` its distance at k_cap, limits off."""
    row = _row(nm3_m, ceiling_m)
    if not calibrated:
        row["nm_power"] = {"p": P, "k": None, "k_cap": None, "reason": "x"}
        return row
    k_cap_m = nm_power_m if k_cap_m is None else k_cap_m
    row["nm_power"] = {"p": P, "k_cap": 3.0, "limited_by": limited_by, "cap_calibration": {"distance_m": k_cap_m}}
    if nm_power_m is None:
        row["nm_power"].update(k=None, reason="x")
    else:
        flags = {flag: False for flag in refs.LIMIT_FLAGS}
        row["nm_power"].update(k=2.5, in_task_env={"distance_m": nm_power_m, **flags})
    return row


def test_nm_power_statistics_take_the_median_ratio_over_the_runs_that_keep_the_limits() -> None:
    rows = [
        _nm_power_row(2.0, 3.0, 6.0),
        _nm_power_row(2.0, 2.0, 5.0, limited_by="joint_speed_limit", k_cap_m=2.4),
        _nm_power_row(1.0, 4.0, limited_by="joint_speed_limit", k_cap_m=5.0),
        _nm_power_row(2.0, None, 4.0, calibrated=False),
        _nm_power_row(2.0, None, 9.0, limited_by="joint_speed_limit", k_cap_m=9.0),
        _nm_power_row(None, 2.0, 3.0),
        _row(2.0, 3.0),
    ]
    # A task-env run that ends on a limit is no reference: not counted, whatever its k.
    flagged = _nm_power_row(2.0, 7.0, 1.0)
    flagged["nm_power"]["in_task_env"]["joint_speed_limit"] = True
    rows.append(flagged)
    # The distance is the task-env run's at k, not k_cap's with the limits off.
    assert [refs.nm_power_distance_m(r) for r in rows] == [3.0, 2.0, 4.0, None, None, 2.0, None, None]
    stats = refs.nm_power_statistics(rows)
    assert stats["p"] == P and stats["n_tasks"] == 8 and stats["n_with_nm_power"] == 7
    assert stats["n_calibrated"] == 6 and stats["n_keeps_limits"] == 4
    assert stats["limited_by"] == {"cap": 2, "joint_speed_limit": 2}
    # NM-p / NM-3 over the rows with both that keep the limits: 1.5, 1.0, 4.0; ceiling / NM-p: 2.0, 2.5, 1.5.
    assert stats["n_ratios"] == 3 and stats["median_nm_power_over_nm3"] == 1.5
    assert stats["min_nm_power_over_nm3"] == 1.0 and stats["max_nm_power_over_nm3"] == 4.0
    assert stats["n_ceiling_ratios"] == 3 and stats["median_ceiling_over_nm_power"] == 2.0
    # At k_cap with the limits off every calibrated row with NM-3 counts: 1.5, 1.2, 5.0, 4.5, 3.5.
    assert stats["median_nm_power_over_nm3_limits_off"] == 3.5 and stats["max_nm_power_over_nm3_limits_off"] == 5.0
    text = refs.format_summary(rows)
    assert (
        f"NM-p (p = {P}) calibrated in 6/8 tasks, keeps the task env's limits in 4 "
        "(k limited by: cap 2, joint_speed_limit 2)" in text
    )
    assert "NM-p / NM-3 distance over those: median 1.500" in text and "(limits off): median 3.500" in text
    assert "7.000 (limit)" in text and "ceiling / NM-p: median 2.000" in text
    assert " joint_speed " in text.splitlines()[2]
    # Without NM-p entries the statistics say so and the summary has no NM-p line.
    assert refs.nm_power_statistics([_row(2.0, 3.0)])["p"] is None
    assert "NM-p (p" not in refs.format_summary([_row(2.0, 3.0)])


def test_nm3_statistics_count_the_task_env_runs_that_keep_every_limit() -> None:
    rows = [_row(2.0, None), _row(2.0, None), _row(2.0, None), _row(None, None)]
    rows[1]["nm3"]["in_task_env"] = {**rows[1]["nm3"]["in_task_env"], "joint_speed_limit": True}
    stats = refs.nm3_statistics(rows)
    assert stats == {"n_tasks": 4, "n_calibrated": 3, "n_keeps_limits": 2, "limits_crossed": {"joint_speed_limit": 1}}
    assert "NM-3 calibrated in 3/4 tasks, keeps the task env's limits in 2 (crossed: joint_speed_limit 1)" in (
        refs.format_summary(rows)
    )


class _Run:
    """A fake run: it keeps the limits up to ``k_star``; records the gains run."""

    def __init__(self, k_star: float) -> None:
        self.k_star = k_star
        self.gains: list[float] = []

    def __call__(self, k: float) -> tuple[float, bool]:
        self.gains.append(k)
        return k, k <= self.k_star


@pytest.mark.parametrize("k_guess", [1.0, 2.9, 3.7, 3.7005, 3.8, 5.0])
def test_largest_gain_within_limits_brackets_the_crossing_to_the_tolerance(k_guess: float) -> None:
    run, tol = _Run(3.7), 0.002
    search = refs.largest_gain_within_limits(run, lambda r: r[1], 5.0, (5.0, False), k_guess, tolerance=tol)
    # Both ends are runs made: the lower keeps the limits, the upper does not, within the tolerance.
    assert search.k <= 3.7 < search.k_limit <= search.k * (1.0 + tol) * (1.0 + 1e-12)
    assert search.result == (search.k, True) and search.limit_result == (search.k_limit, False)
    assert search.n_runs == len(run.gains) and search.k in run.gains and search.k_limit in run.gains
    # The guess runs first (below k_fails by the tolerance at least).
    assert run.gains[0] == pytest.approx(min(k_guess, 5.0 / (1.0 + tol)))


def test_largest_gain_within_limits_needs_two_runs_from_a_guess_just_below_the_crossing() -> None:
    run = _Run(3.7)
    search = refs.largest_gain_within_limits(run, lambda r: r[1], 5.0, (5.0, False), 3.699, tolerance=0.002)
    assert search.n_runs == 2 and search.k == 3.699 and run.gains[1] == pytest.approx(3.699 * 1.002)


def test_largest_gain_within_limits_gives_up_and_checks_its_arguments() -> None:
    with pytest.raises(refs.CalibrationError, match="k_min"):
        refs.largest_gain_within_limits(_Run(0.0), lambda r: r[1], 5.0, (5.0, False), 4.0)
    for name, k_fails, k_guess, tol, bad in (
        ("k_fails", 0.0, 1.0, 0.002, 0.0),
        ("k_guess", 5.0, math.nan, 0.002, math.nan),
        ("tolerance", 5.0, 1.0, -0.1, -0.1),
    ):
        with pytest.raises(NmGymError, match=f"{name} must be .*got {bad!r}"):
            refs.largest_gain_within_limits(_Run(1.0), lambda r: r[1], k_fails, (k_fails, False), k_guess, tol)


def test_settings_check_p_and_name_the_parts_they_ask_for() -> None:
    assert refs.ReferenceSettings().parts() == ("cs", "nm3", "ceiling")
    assert refs.ReferenceSettings(ceiling=False, nm_power_p=0).parts() == ("cs", "nm3", "nm_power")
    assert refs.ReferenceSettings(nm_power_p=0).nm_power_p == 0.0
    for bad in (-0.1, 1.0, 1.5, math.nan, "0.4", True):
        with pytest.raises(NmGymError, match=f"nm_power_p .*got {bad!r}"):
            refs.ReferenceSettings(nm_power_p=bad)  # type: ignore[arg-type]


def test_a_cached_part_is_reused_only_under_the_settings_it_depends_on() -> None:
    settings = refs.ReferenceSettings(nm_power_p=P)
    row = {"task": {}, "cs": {"c": 1}, "nm3": {"n": 1}, "nm_power": {"p": P}, "ceiling": {"x": 1}}
    saved = asdict(settings)
    assert refs.reusable_parts(row, saved, settings) == {k: v for k, v in row.items() if k != "task"}
    # Another CS rate changes CS and both calibrations' first guesses; the ceiling does not depend on it.
    assert set(refs.reusable_parts(row, {**saved, "cs_rate_rad_s": 0.3}, settings)) == {"ceiling"}
    assert set(refs.reusable_parts(row, {**saved, "tolerance": 0.01}, settings)) == {"cs", "ceiling"}
    other_p = {**saved, "nm_power_p": 0.5}
    assert set(refs.reusable_parts(row, other_p, settings)) == {"cs", "nm3", "ceiling"}
    # An NM-p of another method (or saved before methods had a version) is run again, alone.
    assert saved["nm_power_version"] == refs.NM_POWER_VERSION
    old_method = {k: v for k, v in saved.items() if k != "nm_power_version"}
    assert set(refs.reusable_parts(row, old_method, settings)) == {"cs", "nm3", "ceiling"}
    assert set(refs.reusable_parts(row, {**saved, "nm_power_version": 1}, settings)) == {"cs", "nm3", "ceiling"}
    # Settings saved before NM-p existed match no NM-p; a part the run does not ask for is dropped.
    no_p = {k: v for k, v in saved.items() if k != "nm_power_p"}
    assert set(refs.reusable_parts(row, no_p, settings)) == {"cs", "nm3", "ceiling"}
    assert set(refs.reusable_parts(row, saved, refs.ReferenceSettings(ceiling=False))) == {"cs", "nm3"}


def _out(tmp_path: Path, *argv: str) -> dict:
    out = tmp_path / "refs.json"
    assert refs.main(["--set", "validation", "--out", str(out), *argv]) == 0
    return json.loads(out.read_text())


def _task_env_run(task: Task, k: float) -> EpisodeMetrics:
    env = make_env(task.env_kwargs())
    try:
        return rollout(env, NaturalMotionPower.from_env(env, k, P)).metrics
    finally:
        env.close()


def test_nm_power_entry_limited_by_the_cap_runs_k_cap_in_the_task_env(tmp_path: Path) -> None:
    doc = _out(tmp_path, "--limit", "1", "--no-ceiling", "--nm-power-p", str(P))
    assert doc["complete"] and doc["settings"]["nm_power_p"] == P
    row = doc["tasks"][0]
    task = Task.from_dict(row["task"])
    assert task == load_task_set("validation")[0]
    nmp = row["nm_power"]
    cap = task.torque_cap_nm
    assert nmp["p"] == P and nmp["target_peak_joint_torque_nm"] == pytest.approx(cap / (1.0 + refs.DEFAULT_TOLERANCE))
    # Calibrated just under the cap (within the tolerance of cap / (1 + tolerance)).
    calibrated = nmp["cap_calibration"]
    assert calibrated["peak_joint_torque_nm"] <= cap
    assert calibrated["peak_joint_torque_nm"] == pytest.approx(
        nmp["target_peak_joint_torque_nm"], rel=refs.DEFAULT_TOLERANCE
    )
    # The stored k_cap, run again with the limits off, gives the stored episode.
    env = make_env(refs.reference_kwargs(task))
    try:
        again = rollout(env, NaturalMotionPower.from_env(env, nmp["k_cap"], P)).metrics
    finally:
        env.close()
    assert again.peak_joint_torque_nm == pytest.approx(calibrated["peak_joint_torque_nm"], rel=1e-12)
    assert again.distance_m == pytest.approx(calibrated["distance_m"], rel=1e-12)
    # This task's k_cap keeps every limit in its own env: the cap sets k.
    assert nmp["limited_by"] == "cap" and nmp["k"] == nmp["k_cap"] and nmp["k_limit"] is None
    replay = nmp["in_task_env"]
    assert not any(replay[flag] for flag in refs.LIMIT_FLAGS) and replay["terminated"]
    assert replay["distance_m"] == pytest.approx(calibrated["distance_m"], rel=1e-9)
    assert replay["peak_joint_torque_nm"] <= cap
    assert refs.nm_power_distance_m(row) == replay["distance_m"]
    # NM-p at p = 0.4 is not NM-3 (p = 0): another gain and distance under the same cap.
    assert nmp["k"] != row["nm3"]["b"] and replay["distance_m"] != pytest.approx(row["nm3"]["distance_m"], rel=1e-3)
    # The probe, the calibration's runs and the task-env run.
    assert doc["nm_power_statistics"]["n_calibrated"] == 1 and 2 <= nmp["n_runs"] <= 11


def test_nm_power_over_a_speed_limit_gets_the_largest_k_that_keeps_every_limit() -> None:
    task = load_task_set("test")[0]
    nmp = refs._nm_power(task, refs.ReferenceSettings(ceiling=False, nm_power_p=P))
    cap, tol = task.torque_cap_nm, refs.DEFAULT_TOLERANCE
    # At k_cap this task's NM-p crosses S1's speed limit in its own env.
    assert _task_env_run(task, nmp["k_cap"]).joint_speed_limit
    assert nmp["limited_by"] == "joint_speed_limit" and nmp["k"] < nmp["k_cap"]
    # The run at k keeps every limit (the cap included) and is the stored one.
    at_k = _task_env_run(task, nmp["k"])
    assert not at_k.hit_limit and at_k.peak_joint_torque_nm <= cap and at_k.to_dict() == nmp["in_task_env"]
    assert refs.nm_power_distance_m({"nm_power": nmp}) == at_k.distance_m
    # The bracket is tight: k_limit, within the tolerance above k, and 1 % above k cross the speed limit.
    assert nmp["k"] < nmp["k_limit"] <= nmp["k"] * (1.0 + tol) * (1.0 + 1e-12)
    for k in (nmp["k_limit"], 1.01 * nmp["k"]):
        over = _task_env_run(task, k)
        assert over.joint_speed_limit and over.distance_m < at_k.distance_m
    # The calibration (at most 10 runs), k_cap's two runs and a few of the search.
    assert 4 <= nmp["n_runs"] <= 16


def test_a_file_without_nm_power_gets_only_nm_power_computed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    doc = _out(tmp_path, "--limit", "2", "--no-ceiling", "--nm-power-p", "none")
    assert doc["complete"] and "nm_power" not in doc["tasks"][0]
    # As the files saved before NM-p: ceilings on, no nm_power_p in the settings.
    del doc["settings"]["nm_power_p"]
    doc["settings"]["ceiling"] = True
    for i, row in enumerate(doc["tasks"]):
        row["ceiling"] = {"available": False, "reason": f"kept {i}"}
    (tmp_path / "refs.json").write_text(json.dumps(doc))

    def no_run(*args: object) -> None:
        raise AssertionError("a cached part was run again")

    for name in ("_cs", "_nm3", "_ceiling"):
        monkeypatch.setattr(refs, name, no_run)
    new = _out(tmp_path, "--limit", "2", "--nm-power-p", str(P))
    assert new["complete"] and new["settings"] == {**doc["settings"], "nm_power_p": P}
    for old, row in zip(doc["tasks"], new["tasks"], strict=True):
        assert {k: row[k] for k in old} == old and row["nm_power"]["p"] == P and row["nm_power"]["k"] > 0.0
    # Now complete: a rerun runs nothing at all.
    monkeypatch.setattr(refs, "_nm_power", no_run)
    assert _out(tmp_path, "--limit", "2", "--nm-power-p", str(P))["tasks"] == new["tasks"]
    # An NM-p of an older method is run again, and only it.
    new["settings"]["nm_power_version"] = refs.NM_POWER_VERSION - 1
    (tmp_path / "refs.json").write_text(json.dumps(new))
    monkeypatch.setattr(refs, "_nm_power", lambda task, settings: {"p": P, "k": None, "k_cap": None, "reason": "new"})
    again = _out(tmp_path, "--limit", "2", "--nm-power-p", str(P))
    assert again["settings"]["nm_power_version"] == refs.NM_POWER_VERSION
    for old, row in zip(new["tasks"], again["tasks"], strict=True):
        assert row["nm_power"]["reason"] == "new" and {k: row[k] for k in ("cs", "nm3", "ceiling")} == {
            k: old[k] for k in ("cs", "nm3", "ceiling")
        }


def test_an_interrupted_fill_keeps_the_cached_parts_of_the_tasks_still_to_come(monkeypatch: pytest.MonkeyPatch) -> None:
    tasks = load_task_set("validation")[:3]
    cached = {t.key(): {"task": t.to_dict(), "cs": {"i": i}, "nm3": {"i": i}} for i, t in enumerate(tasks)}
    calls = []

    def fake_nm_power(task: Task, settings: refs.ReferenceSettings) -> dict:
        if len(calls) == 1:
            raise KeyboardInterrupt
        calls.append(task)
        return {"p": settings.nm_power_p, "k": 1.0}

    monkeypatch.setattr(refs, "_nm_power", fake_nm_power)
    saved = []
    with pytest.raises(KeyboardInterrupt):
        refs.run_references(tasks, refs.ReferenceSettings(ceiling=False, nm_power_p=P), cached, on_row=saved.append)
    # After the first task: it with NM-p, the other two as cached (the file keeps them).
    assert len(saved) == 1 and [r["cs"]["i"] for r in saved[0]] == [0, 1, 2]
    assert "nm_power" in saved[0][0] and "nm_power" not in saved[0][1] and "nm_power" not in saved[0][2]


def test_bad_nm_power_p_exits_2_naming_the_value(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for bad in ("-0.1", "1", "1.5", "abc", "nan"):
        with pytest.raises(SystemExit) as exc:
            refs.main(["--set", "validation", "--out", str(tmp_path / "o.json"), "--nm-power-p", bad])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "--nm-power-p" in err and repr(bad) in err
    assert not (tmp_path / "o.json").exists()


@pytest.mark.slow
def test_the_default_p_is_the_learned_agents_nm_p_star() -> None:
    from nm_gym.train.references import nm_power_star
    from nm_gym.train.setups import matched_torque_env_kwargs

    p_star, k_star, _ = nm_power_star(matched_torque_env_kwargs({"max_path_rate": 4.0}))
    star = refs.study_nm_power()
    assert star.p == p_star and star.k == pytest.approx(k_star, rel=1e-12)
