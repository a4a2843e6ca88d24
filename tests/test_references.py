"""Tests of ``nm-gym references`` (nm_gym.baselines.references) and of the documents it shipped.

Tolerances, and why:

* a deterministic episode's figures (distance, peaks) move between machines by ~3e-13
  relative (``nm_gym.benchmarks.DETERMINISTIC_RTOL``'s measurement, which it covers 300x), and
  the documents store 12 significant digits (5e-13): a shipped gain replayed gives its
  shipped run within ``DETERMINISTIC_RTOL``;
* a regenerated gain matches the shipped one to ~1e-12 on one machine, and anywhere within
  its calibration's tolerance (``ReferenceSettings.tolerance``, 0.2 %: the root finder's
  bracket on the peak torque, or the bisection's on the gain where a limit lowers it),
  which a different bracketing decision on another CPU can use up.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest

from nm_gym import references as shipped
from nm_gym.baselines import references as refs
from nm_gym.baselines.calibrate import CalibrationError, largest_gain_within_limits
from nm_gym.benchmarks import (
    CAP_SIGNIFICANT_DIGITS,
    DETERMINISTIC_RTOL,
    MATCHED_TORQUE_ID,
    MATCHED_TORQUE_SERVO_ID,
    PATH_FAMILY_ID,
    cs1_peak_torque_nm,
)
from nm_gym.errors import NmGymError
from nm_gym.evaluation import reference_policy
from nm_gym.outputs import write_results
from nm_gym.policies import ConstantSpeed, NaturalMotion, NaturalMotionPower
from nm_gym.rollout import EpisodeMetrics, rollout
from nm_gym.tasks import Task, load_task_set

SETTINGS = refs.ReferenceSettings()
TOL = SETTINGS.tolerance
# A 20 s task with 5 s ramps: the same physics, a third of the episode.
SHORT_STUDY = Task(torque_cap_nm=0.3, duration_s=20.0, ramp_time_s=5.0)


def _family_task(name: str, index: int) -> tuple[Task, dict[str, Any]]:
    return load_task_set(name)[index], shipped.entries(name)[index]


def _speed_limited_index(name: str) -> int:
    """The first task of a set whose shipped NM-p* gain was lowered by a limit (not set by the cap)."""
    for i, entry in enumerate(shipped.entries(name)):
        if entry["nm_p_star"] is not None and entry["nm_p_star"]["limited_by"] != "cap":
            return i
    raise AssertionError(f"no task of {name} has a limit-lowered NM-p*")


# -- the shipped documents ---------------------------------------------------------------------
def test_the_documents_hold_the_benchmark_tasks_in_order() -> None:
    (study,) = shipped.entries("matched_torque")
    assert Task.from_dict(study["task"]) == Task(torque_cap_nm=study["task"]["torque_cap_nm"])
    for name in ("validation", "test"):
        entries = shipped.entries(name)
        assert [Task.from_dict(e["task"]) for e in entries] == load_task_set(name)
        assert all(e["key"] == Task.from_dict(e["task"]).key() for e in entries)
        assert all(e["search"] is None for e in entries)  # the search runs on the matched-torque task only
        doc = shipped.load_document(name)
        assert doc["benchmark"] == PATH_FAMILY_ID and doc["settings"]["p_star"] == study["power_law"]["p"]
    assert shipped.load_document("matched_torque")["benchmark"] == MATCHED_TORQUE_ID
    (servo,) = shipped.entries("matched_torque_servo")
    assert Task.from_dict(servo["task"]) == refs.servo_task()[0]  # CS-1's servo peak, rounded up, as it measures here
    assert shipped.load_document("matched_torque_servo")["settings"]["p_star"] == study["power_law"]["p"]
    assert servo["search"] is not None and servo["ceiling"] is not None
    assert study["search"] is not None and study["search"]["episodes"] == SETTINGS.search_budget


def test_every_calibrated_rule_keeps_its_limits_and_the_power_law_is_the_best_of_them() -> None:
    for name in shipped.REFERENCE_SETS:
        for i, entry in enumerate(shipped.entries(name)):
            for rule in ("nm3", "nm_p_star", "power_law"):
                run = entry[rule]
                assert run is not None and run["kept_limits"], (name, i, rule)
                assert run["peak_joint_torque_nm"] < entry["task"]["torque_cap_nm"], (name, i, rule)
            # The tuned law is seeded with NM-3 and NM-p*: it never travels less (the same runs, 12 digits).
            best = entry["power_law"]["distance_m"]
            assert best >= max(entry["nm3"]["distance_m"], entry["nm_p_star"]["distance_m"]) * (1 - 1e-12), (name, i)
            # The budget stops new p; the last p's calibration may pass it, and NM-3's and NM-p*'s
            # episodes (the search's seeds) count too: each gain takes some 10-40 episodes.
            assert 0 < entry["power_law"]["episodes"] <= SETTINGS.power_law_max_episodes + 3 * 40
            if entry["ceiling"] is not None:
                assert entry["ceiling"]["kept_limits"] and entry["ceiling"]["distance_m"] > 0.0
            else:
                assert entry["notes"]["ceiling"]


def test_the_cap_is_cs1s_peak_rounded_up() -> None:
    peak = cs1_peak_torque_nm()
    doc = shipped.load_document("matched_torque")
    assert doc["settings"]["cs1_peak_torque_nm"] == pytest.approx(peak, rel=DETERMINISTIC_RTOL)
    cap = shipped.entries("matched_torque")[0]["task"]["torque_cap_nm"]
    # Rounded up at the 9th significant digit: above the peak by less than one unit of that digit.
    unit = 10.0 ** (math.floor(math.log10(peak)) - CAP_SIGNIFICANT_DIGITS + 1)
    assert 0.0 < cap - peak <= unit
    assert float(f"{cap:.{CAP_SIGNIFICANT_DIGITS}g}") == cap


def _replay(task: Task, policy_of: Any) -> EpisodeMetrics:
    envs = refs.TaskEnvs(task, SETTINGS)
    try:
        return rollout(envs.task_env, policy_of(envs.task_env)).metrics
    finally:
        envs.close()


CHECKED_TASKS = [("matched_torque", 0), ("validation", 0), ("test", "speed-limited"), ("matched_torque_servo", 0)]


def _checked(name: str, which: int | str) -> tuple[Task, dict[str, Any]]:
    index = _speed_limited_index(name) if which == "speed-limited" else int(which)
    entry = shipped.entries(name)[index]
    return Task.from_dict(entry["task"]), entry


@pytest.mark.parametrize(("name", "which"), CHECKED_TASKS)
def test_the_shipped_gains_replay_their_shipped_runs(name: str, which: int | str) -> None:
    task, entry = _checked(name, which)
    rules = {
        "cs": lambda env: ConstantSpeed.from_env(env, entry["cs"]["rate_rad_s"]),
        "nm3": lambda env: NaturalMotion.from_env(env, entry["nm3"]["b"]),
        "nm_p_star": lambda env: NaturalMotionPower.from_env(env, entry["nm_p_star"]["k"], entry["nm_p_star"]["p"]),
    }
    for rule, policy_of in rules.items():
        m = _replay(task, policy_of)
        assert m.distance_m == pytest.approx(entry[rule]["distance_m"], rel=DETERMINISTIC_RTOL), rule
        assert m.peak_joint_torque_nm == pytest.approx(entry[rule]["peak_joint_torque_nm"], rel=DETERMINISTIC_RTOL), rule
        assert m.completed == entry[rule]["kept_limits"], rule


@pytest.mark.parametrize(("name", "which"), CHECKED_TASKS)
def test_regenerated_gains_agree_with_the_shipped_ones(name: str, which: int | str) -> None:
    task, entry = _checked(name, which)
    with refs.TaskEnvs(task, SETTINGS) as envs:
        nm3 = envs.nm3()
        star = envs.nm_power(entry["nm_p_star"]["p"])
    assert nm3.k == pytest.approx(entry["nm3"]["b"], rel=TOL) and nm3.limited_by == entry["nm3"]["limited_by"]
    assert star.k == pytest.approx(entry["nm_p_star"]["k"], rel=TOL) and star.limited_by == entry["nm_p_star"]["limited_by"]
    assert nm3.run is not None and nm3.run.metrics.completed


def test_nm_gym_score_runs_the_episodes_the_references_ran() -> None:
    """The benchmark ids (what ``nm-gym score`` makes) run each rule exactly as the task's env did."""
    for env_id, name, index, kwargs in (
        (MATCHED_TORQUE_ID, "matched_torque", 0, {}),
        (PATH_FAMILY_ID, "validation", 3, {"task_set": "validation"}),
        (MATCHED_TORQUE_SERVO_ID, "matched_torque_servo", 0, {}),
    ):
        entry = shipped.entries(name)[index]
        env = gym.make(env_id, **kwargs)
        try:
            for rule, key in (("nm3", "nm3"), ("nm-p*", "nm_p_star"), ("power-law", "power_law")):
                options = {"task_index": index} if kwargs else None
                m = rollout(env, reference_policy(rule, entry, env), seed=0, options=options).metrics
                assert m.distance_m == pytest.approx(entry[key]["distance_m"], rel=DETERMINISTIC_RTOL), (name, rule)
                assert m.score == pytest.approx(entry[key]["distance_m"] / entry["ceiling"]["distance_m"], rel=DETERMINISTIC_RTOL)
        finally:
            env.close()


# -- the pieces --------------------------------------------------------------------------------
def _metrics(**changes: Any) -> EpisodeMetrics:
    base = dict(
        distance_m=2.0, peak_joint_speed_rad_s=0.5, peak_joint_speed_joint="S1", peak_joint_torque_nm=0.5,
        peak_joint_torque_joint="S2", work_j=1.0, max_tracking_error_m=1e-7, min_abs_det_j=0.01, duration_s=20.0,
        n_steps=400, terminated=True, truncated=False, singular=False, joint_speed_limit=False,
        joint_torque_limit=False, joint_position_limit=False,
    )
    return EpisodeMetrics(**{**base, **changes})


def test_a_run_keeps_the_limits_only_with_the_margin() -> None:
    limits = refs.TaskLimits(torque_nm=(1.0,) * 6, speed_rad_s=(1.0,) * 6, margin=1e-9)
    speeds, torques = (0.5,) * 6, (0.5,) * 6
    assert limits.crossed(refs.TaskRun(_metrics(), speeds, torques)) is None
    # Within the margin of a cap is not kept (another machine could cross it).
    near = (0.5, 1.0 - 1e-10, 0.5, 0.5, 0.5, 0.5)
    assert limits.crossed(refs.TaskRun(_metrics(), speeds, near)) == "joint_torque_limit"
    assert limits.crossed(refs.TaskRun(_metrics(), near, torques)) == "joint_speed_limit"
    assert limits.crossed(refs.TaskRun(_metrics(), (0.5,) * 5 + (1.0 - 2e-9,), torques)) is None
    # A flag of the env names itself first; an episode cut short without one is no kept run either.
    assert limits.crossed(refs.TaskRun(_metrics(joint_position_limit=True), speeds, torques)) == "joint_position_limit"
    assert limits.crossed(refs.TaskRun(_metrics(truncated=True), speeds, torques)) == "truncated"
    off = refs.TaskLimits(torque_nm=(1.0,) * 6, speed_rad_s=None, margin=1e-9)
    assert off.keeps(refs.TaskRun(_metrics(), (50.0,) * 6, torques))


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
    search = largest_gain_within_limits(run, lambda r: r[1], 5.0, (5.0, False), k_guess, tolerance=tol)
    # Both ends are runs made: the lower keeps the limits, the upper does not, within the tolerance.
    assert search.k <= 3.7 < search.k_limit <= search.k * (1.0 + tol) * (1.0 + 1e-12)
    assert search.result == (search.k, True) and search.limit_result == (search.k_limit, False)
    assert search.n_runs == len(run.gains) and search.k in run.gains and search.k_limit in run.gains
    assert run.gains[0] == pytest.approx(min(k_guess, 5.0 / (1.0 + tol)))  # the guess runs first, below k_fails


def test_largest_gain_within_limits_gives_up_and_checks_its_arguments() -> None:
    with pytest.raises(CalibrationError, match="k_min"):
        largest_gain_within_limits(_Run(0.0), lambda r: r[1], 5.0, (5.0, False), 4.0)
    for name, k_fails, k_guess, tol, bad in (("k_fails", 0.0, 1.0, 0.002, 0.0), ("k_guess", 5.0, math.nan, 0.002, math.nan), ("tolerance", 5.0, 1.0, -0.1, -0.1)):
        with pytest.raises(NmGymError, match=f"{name} must be .*got {bad!r}"):
            largest_gain_within_limits(_Run(1.0), lambda r: r[1], k_fails, (k_fails, False), k_guess, tol)


def test_a_gain_lowered_by_a_speed_limit_is_the_largest_that_keeps_it() -> None:
    """On a short study task with a tight speed limit, NM-3's gain is set by the limit and bracketed to the tolerance."""
    task = SHORT_STUDY
    with refs.TaskEnvs(task, SETTINGS) as envs:
        free = envs.gain(lambda env, b: NaturalMotion.from_env(env, b), 5.0)
        assert free.limited_by == "cap" and free.run is not None
        peak = max(free.run.joint_peak_speeds_rad_s)
        tight = refs.TaskLimits(envs.limits.torque_nm, (0.9 * peak,) * 6, SETTINGS.keep_margin)
        envs.limits = tight
        lowered = envs.gain(lambda env, b: NaturalMotion.from_env(env, b), 5.0)
    assert lowered.limited_by == "joint_speed_limit" and lowered.run is not None and lowered.k is not None and free.k is not None
    assert lowered.k < free.k and max(lowered.run.joint_peak_speeds_rad_s) <= 0.9 * peak
    # Speeds are about linear in the gain: within the tolerance (and the margin) of 0.9 of the free gain.
    assert lowered.k == pytest.approx(0.9 * free.k, rel=0.05)


def test_a_cached_part_is_reused_only_with_its_settings_version_and_p_star(tmp_path: Path) -> None:
    cache = refs.PartCache(tmp_path / "c.json")
    key = refs.part_key("nm_p_star", SETTINGS, 0.4)
    cache.put(SHORT_STUDY, "nm_p_star", key, {"entry": {"k": 1.0}})
    cache.save()
    again = refs.PartCache(tmp_path / "c.json")
    assert again.get(SHORT_STUDY, "nm_p_star", key) == {"entry": {"k": 1.0}}
    assert again.get(SHORT_STUDY, "nm_p_star", refs.part_key("nm_p_star", SETTINGS, 0.41)) is None
    other = refs.ReferenceSettings(tolerance=0.001)
    assert again.get(SHORT_STUDY, "nm_p_star", refs.part_key("nm_p_star", other, 0.4)) is None
    # A setting a part does not depend on leaves it valid: the ceiling ignores the tolerance, CS the search.
    assert refs.part_key("ceiling", SETTINGS, None) == refs.part_key("ceiling", other, 0.7)
    assert refs.part_key("cs", SETTINGS, None) == refs.part_key("cs", refs.ReferenceSettings(search_budget=100), None)
    (tmp_path / "bad.json").write_text("{not json")
    assert refs.PartCache(tmp_path / "bad.json").parts == {}


def _entry(nm3: float, power: float, ceiling: float | None, kept: bool = True) -> dict[str, Any]:
    run = lambda d, k=True: {"distance_m": d, "peak_joint_torque_nm": 0.5, "kept_limits": k}  # noqa: E731
    return {
        "cs": run(1.0, kept), "nm3": run(nm3), "nm_p_star": run(nm3 * 1.1), "power_law": run(power),
        "search": None, "ceiling": None if ceiling is None else {"distance_m": ceiling},
    }


def test_the_summary_takes_medians_over_kept_runs_and_scores_a_crossed_run_zero() -> None:
    entries = [_entry(2.0, 3.0, 6.0), _entry(2.0, 4.0, 4.0, kept=False), _entry(1.0, 1.5, None)]
    s = refs.summary(entries)
    assert s["n_tasks"] == 3 and s["n_with_ceiling"] == 2
    ratios = s["median_distance_over_nm3"]
    assert ratios["power_law/nm3"] == 1.5 and ratios["nm_p_star/nm3"] == pytest.approx(1.1) and ratios["ceiling/nm3"] == 2.5
    assert ratios["cs/nm3"] == 0.75  # the two CS runs that kept the limits: 0.5 and 1.0
    rules = s["rules"]
    assert rules["cs"]["n_kept_limits"] == 2 and rules["cs"]["mean_score"] == pytest.approx((1.0 / 6.0 + 0.0) / 2)
    assert rules["power_law"]["mean_score"] == pytest.approx((0.5 + 1.0) / 2) and "search" not in rules
    assert "power_law/nm3 1.500" in refs.format_summary({"x": {"summary": s, "tasks": []}})


def test_the_jobs_run_in_order_p_star_flows_and_an_interrupted_run_resumes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    study, other = SHORT_STUDY, Task(torque_cap_nm=0.4, duration_s=20.0, ramp_time_s=5.0)
    task_sets = refs.TaskSets(0.29, {"matched_torque": (study,), "validation": (other,), "test": (other,)})
    calls: list[tuple[str, float, float | None]] = []

    def fake_job(job: refs.Job, settings: refs.ReferenceSettings, p_star: float | None, power_law: Any) -> dict:
        calls.append((job.kind, job.task.torque_cap_nm, p_star))
        if job.kind == "ceiling":
            if job.task == other and len([c for c in calls if c[0] == "ceiling"]) == 2:
                raise KeyboardInterrupt  # the second ceiling is interrupted
            return {"ceiling": {"entry": {"distance_m": 9.0, "kept_limits": True}}}
        if job.kind == "search":
            return {"search": {"entry": {"k": power_law["k"], "distance_m": 5.0, "peak_joint_torque_nm": 0.2, "kept_limits": True}}}
        run = {"distance_m": 2.0, "peak_joint_torque_nm": 0.2, "kept_limits": True}
        if job.kind == "ramp":
            return {"ramp_power_law": {"entry": {"p": 0.5, "k": 2.0, "ramp_floor": settings.ramp_floor, **run, "episodes": 1}}}
        law = {"p": 0.4 if job.is_study else p_star, "k": 3.0, **run}
        return {"cs": {"entry": run}, "nm3": {"entry": {"b": 1.0, **run}}, "nm_p_star": {"entry": law}, "power_law": {"entry": {**law, "episodes": 1}}}

    monkeypatch.setattr(refs, "run_job", fake_job)
    cache = refs.PartCache(tmp_path / "cache.json")
    with pytest.raises(KeyboardInterrupt):
        refs.compute_parts(task_sets, SETTINGS, cache, progress=False)
    # The study's rules first, the ramp power laws (no p*), then (p* known) its search and the other rules, the ceilings last.
    assert [c[0] for c in calls] == ["rules", "ramp", "ramp", "search", "rules", "ceiling", "ceiling"]
    assert calls[4] == ("rules", 0.4, 0.4)
    calls.clear()
    parts = refs.compute_parts(task_sets, SETTINGS, refs.PartCache(tmp_path / "cache.json"), progress=False)
    assert calls == [("ceiling", 0.4, 0.4)]  # only what the interruption lost
    docs = refs.build_documents(task_sets, SETTINGS, parts, "test")
    assert docs["validation"]["settings"]["p_star"] == 0.4 and docs["matched_torque"]["tasks"][0]["search"]["k"] == 3.0
    assert docs["matched_torque"]["settings"]["cs1_peak_torque_nm"] == 0.29 and docs["test"]["tasks"][0]["search"] is None
    assert docs["test"]["tasks"][0]["ramp_power_law"]["p"] == 0.5 and docs["test"]["settings"]["part_versions"] == refs.PART_VERSIONS

    # --reuse: the documents written give every part back; a changed setting recomputes only the parts that depend on it.
    out = tmp_path / "docs"
    out.mkdir()
    for name, doc in docs.items():
        write_results(out / f"{name}.json", doc, refs.REFERENCES_DIGITS)
    monkeypatch.setattr(refs, "run_job", _no_run)
    fresh = refs.PartCache(None)
    assert refs.reuse_documents(fresh, out, ("matched_torque", "validation", "test"), SETTINGS) == 3 * len(refs.PARTS)
    again = refs.build_documents(task_sets, SETTINGS, refs.compute_parts(task_sets, SETTINGS, fresh, progress=False), "test")
    assert all(again[name]["tasks"] == json.loads(json.dumps(docs[name]["tasks"])) for name in docs)  # entries written back as they were
    monkeypatch.setattr(refs, "run_job", fake_job)
    calls.clear()
    floor = refs.ReferenceSettings(ramp_floor=0.25)
    refs.reuse_documents(some := refs.PartCache(None), out, ("matched_torque", "validation", "test"), floor)
    refs.compute_parts(task_sets, floor, some, progress=False)
    assert sorted(c[0] for c in calls) == ["ramp", "ramp"]
    # A document of another method version (or one of before the versions were recorded, at UNRECORDED_PART_VERSIONS) gives back only what matches.
    doc = json.loads((out / "test.json").read_text())
    doc["settings"]["part_versions"] = {**refs.PART_VERSIONS, "power_law": 1}
    (out / "test.json").write_text(json.dumps(doc))
    other_only = refs.PartCache(None)
    refs.reuse_documents(other_only, out, ("test",), SETTINGS)
    assert set(other_only.parts[other.key()]) == set(refs.PARTS) - {"power_law"}
    del doc["settings"]["part_versions"]
    (out / "test.json").write_text(json.dumps(doc))
    before = refs.PartCache(None)
    refs.reuse_documents(before, out, ("test",), SETTINGS)
    assert set(before.parts[other.key()]) == set(refs.UNRECORDED_PART_VERSIONS)  # the new rule is computed
    (out / "test.json").write_text("{not json")
    with pytest.raises(NmGymError, match=r"test\.json"):
        refs.reuse_documents(refs.PartCache(None), out, ("test",), SETTINGS)


# -- the command line --------------------------------------------------------------------------
def _no_run(*args: object, **kwargs: object) -> None:
    raise AssertionError("the command computed something")


def test_existing_documents_are_refused_before_any_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(refs, "compute_parts", _no_run)
    monkeypatch.setattr(refs.TaskSets, "benchmark", classmethod(_no_run))
    (tmp_path / "test.json").write_text("{}")
    with pytest.raises(SystemExit) as exc:
        refs.main(["--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "test.json" in err and "--force" in err and "Traceback" not in err
    assert (tmp_path / "test.json").read_text() == "{}"


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--search-budget", "1000000000"], "--search-budget"),
        (["--search-budget", "5"], "--search-budget"),
        (["--jobs", "0"], "--jobs"),
        (["--jobs", "100000"], "--jobs"),
        (["--search-budget", "many"], "'many'"),
        (["--servo", "--reuse"], "--reuse"),
    ],
)
def test_bad_arguments_exit_2_naming_the_value(argv: list[str], needle: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(refs, "compute_parts", _no_run)
    with pytest.raises(SystemExit) as exc:
        refs.main(["--out", str(tmp_path / "out"), *argv])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_the_settings_are_bounded() -> None:
    for fields in (
        {"search_budget": 10**9}, {"power_law_grid_points": 2}, {"keep_margin": 0.0}, {"search_budget": 10, "search_population": 40},
        {"ramp_floor": 0.0}, {"ramp_floor": 1.5}, {"ramp_floor": True},
    ):
        with pytest.raises(NmGymError):
            refs.ReferenceSettings(**fields)  # type: ignore[arg-type]


# -- the slow parts, at tiny budgets -----------------------------------------------------------
@pytest.mark.slow  # a ramp-aware ceiling with its re-plans (about 20-40 s)
def test_a_ceiling_keeps_every_limit_in_the_tasks_env_and_beats_the_rules() -> None:
    task = Task(torque_cap_nm=0.5, duration_s=30.0, ramp_time_s=10.0)
    ceiling = refs.ceiling_part(task, SETTINGS)
    entry = ceiling["entry"]
    assert entry is not None, ceiling.get("note")
    assert entry["kept_limits"] and entry["peak_joint_torque_nm"] <= task.torque_cap_nm
    assert entry["distance_m"] == pytest.approx(entry["planned_distance_m"], rel=0.01)  # the plan runs as planned
    with refs.TaskEnvs(task, SETTINGS) as envs:
        nm3 = envs.gain(lambda env, b: NaturalMotion.from_env(env, b), 5.0)
    assert nm3.run is not None and entry["distance_m"] > nm3.run.metrics.distance_m


@pytest.mark.slow  # some 60 episodes of a 20 s task
def test_a_power_law_search_at_a_tiny_budget_beats_nm3_and_keeps_the_limits() -> None:
    settings = refs.ReferenceSettings(power_law_grid_points=3, power_law_max_episodes=40)
    with refs.TaskEnvs(SHORT_STUDY, settings) as envs:
        parts = refs.rules_part(envs, None, is_study=True)
    law, nm3 = parts["power_law"]["entry"], parts["nm3"]["entry"]
    assert law["kept_limits"] and law["distance_m"] >= nm3["distance_m"]
    assert 0.0 <= law["p"] <= 1.0 and law["episodes"] <= 40 + 2 * 40  # the budget, the last p past it, NM-3's seed
    assert parts["nm_p_star"]["entry"] == {k: v for k, v in law.items() if k != "episodes"}  # the study's NM-p* is its law
    tried = parts["power_law"]["record"]["tried"]
    assert {0.0, 0.5, 1.0} <= {t["p"] for t in tried}
    assert json.loads(json.dumps(parts))  # JSON-ready


@pytest.mark.slow  # some 100 episodes of a 30 s task
def test_the_power_law_with_its_ramp_divided_out_goes_further_and_keeps_the_limits() -> None:
    """On long ramps (12 s at each end of 30 s, as the workspace's tasks) the division pays (1.52x here).

    On short ones it need not: at this test's search budget, on a 20 s task with 5 s ramps at a
    cap of 0.3 N m, it travelled 0.82 m against the power law's 1.26 m (its path rate rises
    within the first 1.2 s of the ramp), which is why the rule is a candidate beside the power
    law, not in its place.
    """
    task = Task(torque_cap_nm=0.5, duration_s=30.0, ramp_time_s=12.0)
    settings = refs.ReferenceSettings(power_law_grid_points=3, power_law_max_episodes=40)
    with refs.TaskEnvs(task, settings) as envs:
        plain = refs.rules_part(envs, None, is_study=True)["power_law"]["entry"]
        part = refs.ramp_power_law_part(envs)
    law = part["entry"]
    assert law["kept_limits"] and law["ramp_floor"] == settings.ramp_floor and 0.0 <= law["p"] <= 1.0
    assert law["distance_m"] > 1.3 * plain["distance_m"]  # the ramps no longer halve its distance there
    replay = _replay(task, lambda env: NaturalMotionPower.from_env(env, law["k"], law["p"], ramp_floor=law["ramp_floor"]))
    assert replay.distance_m == pytest.approx(law["distance_m"], rel=1e-9) and replay.completed
