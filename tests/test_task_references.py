"""Tests of python -m nm_gym.baselines.task_references: the ceiling, NM-p and the cache by parts (CS and NM-3: tests/test_tasks.py)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import pytest

from nm_gym.baselines import task_references as refs
from nm_gym.baselines.policies import NaturalMotionPower
from nm_gym.baselines.rollout import make_env, rollout
from nm_gym.baselines.time_optimal import TimeOptimal
from nm_gym.baselines.time_optimal.planner import planner_follows_env
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.tasks import Task, load_task_set


def _row(nm3_m: float | None, ceiling_m: float | None, keeps: bool = True) -> dict:
    task = {"torque_cap_nm": 0.7, "singular_distance_m": 0.05}
    nm3 = {"b": None} if nm3_m is None else {"b": 10.0, "distance_m": nm3_m}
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
    nm3_m: float | None, nm_power_m: float | None, ceiling_m: float | None = None, limit: str | None = None
) -> dict:
    row = _row(nm3_m, ceiling_m)
    if nm_power_m is None:
        row["nm_power"] = {"p": P, "k": None, "reason": "x"}
    else:
        flags = {flag: flag == limit for flag in refs.LIMIT_FLAGS}
        row["nm_power"] = {
            "p": P,
            "k": 3.0,
            "distance_m": nm_power_m,
            "in_task_env": {"distance_m": nm_power_m, **flags},
        }
    return row


def test_nm_power_statistics_take_the_median_ratio_over_the_calibrated_runs_that_keep_the_limits() -> None:
    rows = [
        _nm_power_row(2.0, 3.0, 6.0),
        _nm_power_row(2.0, 2.0, 5.0),
        _nm_power_row(1.0, 4.0),
        _nm_power_row(2.0, None, 4.0),
        _nm_power_row(2.0, 9.0, 9.0, limit="joint_speed_limit"),
        _nm_power_row(None, 2.0, 3.0),
        _row(2.0, 3.0),
    ]
    # No calibration, or a replay cut short by the task env's limits: no NM-p distance.
    assert [refs.nm_power_distance_m(r) for r in rows] == [3.0, 2.0, 4.0, None, None, 2.0, None]
    stats = refs.nm_power_statistics(rows)
    assert stats["p"] == P and stats["n_tasks"] == 7 and stats["n_with_nm_power"] == 6
    assert (
        stats["n_calibrated"] == 5
        and stats["n_keeps_limits"] == 4
        and stats["limits_crossed"] == {"joint_speed_limit": 1}
    )
    # NM-p / NM-3 over the rows with both that keep the limits: 1.5, 1.0, 4.0; ceiling / NM-p: 2.0, 2.5, 1.5.
    assert stats["n_ratios"] == 3 and stats["median_nm_power_over_nm3"] == 1.5
    assert stats["min_nm_power_over_nm3"] == 1.0 and stats["max_nm_power_over_nm3"] == 4.0
    assert stats["n_ceiling_ratios"] == 3 and stats["median_ceiling_over_nm_power"] == 2.0
    # With the limits off the run over the speed limit counts too: 1.5, 1.0, 4.0, 4.5.
    assert stats["median_nm_power_over_nm3_limits_off"] == 2.75 and stats["max_nm_power_over_nm3_limits_off"] == 4.5
    text = refs.format_summary(rows)
    assert (
        f"NM-p (p = {P}) calibrated in 5/7 tasks, keeps the task env's limits in 4 (crossed: joint_speed_limit 1)"
        in text
    )
    assert "NM-p / NM-3 distance over those: median 1.500" in text and "(limits off): median 2.750" in text
    assert "9.000 (limit)" in text and "ceiling / NM-p: median 2.000" in text
    # Without NM-p entries the statistics say so and the summary has no NM-p line.
    assert refs.nm_power_statistics([_row(2.0, 3.0)])["p"] is None
    assert "NM-p (p" not in refs.format_summary([_row(2.0, 3.0)])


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
    # Settings saved before NM-p existed match no NM-p; a part the run does not ask for is dropped.
    no_p = {k: v for k, v in saved.items() if k != "nm_power_p"}
    assert set(refs.reusable_parts(row, no_p, settings)) == {"cs", "nm3", "ceiling"}
    assert set(refs.reusable_parts(row, saved, refs.ReferenceSettings(ceiling=False))) == {"cs", "nm3"}


def _out(tmp_path: Path, *argv: str) -> dict:
    out = tmp_path / "refs.json"
    assert refs.main(["--set", "validation", "--out", str(out), *argv]) == 0
    return json.loads(out.read_text())


def test_nm_power_entry_keeps_the_cap_in_the_task_env_and_its_k_reproduces_its_torque(tmp_path: Path) -> None:
    doc = _out(tmp_path, "--limit", "1", "--no-ceiling", "--nm-power-p", str(P))
    assert doc["complete"] and doc["settings"]["nm_power_p"] == P
    row = doc["tasks"][0]
    task = Task.from_dict(row["task"])
    assert task == load_task_set("validation")[0]
    nmp = row["nm_power"]
    cap = task.torque_cap_nm
    assert nmp["p"] == P and nmp["target_peak_joint_torque_nm"] == pytest.approx(cap / (1.0 + refs.DEFAULT_TOLERANCE))
    # Calibrated just under the cap (within the tolerance of cap / (1 + tolerance)).
    assert nmp["peak_joint_torque_nm"] <= cap
    assert nmp["peak_joint_torque_nm"] == pytest.approx(nmp["target_peak_joint_torque_nm"], rel=refs.DEFAULT_TOLERANCE)
    # The stored k, run again with the limits off, gives the stored episode.
    env = make_env(refs.reference_kwargs(task))
    try:
        again = rollout(env, NaturalMotionPower.from_env(env, nmp["k"], P)).metrics
    finally:
        env.close()
    assert again.peak_joint_torque_nm == pytest.approx(nmp["peak_joint_torque_nm"], rel=1e-12)
    assert again.distance_m == pytest.approx(nmp["distance_m"], rel=1e-12)
    # In the task's own env (cap and speed limits on) it runs the whole episode.
    replay = nmp["in_task_env"]
    assert not any(replay[flag] for flag in refs.LIMIT_FLAGS) and replay["terminated"]
    assert replay["distance_m"] == pytest.approx(nmp["distance_m"], rel=1e-9) and replay["peak_joint_torque_nm"] <= cap
    assert refs.nm_power_distance_m(row) == nmp["distance_m"]
    # NM-p at p = 0.4 is not NM-3 (p = 0): another gain and distance under the same cap.
    assert nmp["k"] != row["nm3"]["b"] and nmp["distance_m"] != pytest.approx(row["nm3"]["distance_m"], rel=1e-3)
    assert doc["nm_power_statistics"]["n_calibrated"] == 1 and 1 <= nmp["n_runs"] <= 10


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
