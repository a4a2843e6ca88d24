"""nm-gym score and score_policy: any policy scored on a benchmark id, with the core install only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from nm_gym import evaluation, references
from nm_gym.benchmarks import DETERMINISTIC_RTOL, MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.errors import NmGymError
from nm_gym.evaluation import score_policy, score_reference


def test_nm3_scores_its_reference_distance_over_the_ceiling() -> None:
    report = score_reference("nm3")
    entry = references.entries("matched_torque")[0]
    (row,) = report.tasks
    assert row.distance_m == pytest.approx(entry["nm3"]["distance_m"], rel=DETERMINISTIC_RTOL)
    assert row.kept_limits and report.under_cap == 1
    assert report.score == pytest.approx(entry["nm3"]["distance_m"] / entry["ceiling"]["distance_m"], rel=DETERMINISTIC_RTOL)


def test_a_plain_callable_scores_and_a_faster_constant_speed_scores_zero() -> None:
    slow = score_policy(lambda obs: np.array([-0.87]), name="slow")  # 0.26 rad/s, below CS-1's 0.279
    fast = score_policy(lambda obs: np.array([-0.5]), name="fast")  # 1 rad/s: over the cap
    assert slow.tasks[0].kept_limits and slow.score > 0.0
    assert fast.tasks[0].end == "joint_torque_limit" and fast.score == 0.0
    assert "fast on nm_gym/PA10MatchedTorque-v1: score 0.000" in fast.format_table()


def test_the_family_scores_every_test_task_with_its_own_reference_gain() -> None:
    report = score_reference("nm3", PATH_FAMILY_ID)
    entries = references.entries("test")
    assert report.task_set == "test" and len(report.tasks) == len(entries) == 24
    for row, entry in zip(report.tasks, entries, strict=True):
        assert row.task == entry["task"]
        assert row.distance_m == pytest.approx(entry["nm3"]["distance_m"], rel=DETERMINISTIC_RTOL)
    assert report.score == pytest.approx(np.mean([t.score for t in report.tasks]))


def test_bad_arguments_are_refused_by_name() -> None:
    with pytest.raises(NmGymError, match="benchmark id"):
        score_policy(lambda obs: obs[:1], "nm_gym/PA10CircleTracking-v1")
    with pytest.raises(NmGymError, match="one task"):
        score_policy(lambda obs: obs[:1], MATCHED_TORQUE_ID, task_set="test")
    with pytest.raises(NmGymError, match="callable"):
        score_policy(42)  # type: ignore[arg-type]
    with pytest.raises(NmGymError, match="no 'search' rule"):
        score_reference("search", PATH_FAMILY_ID, "validation")


def test_the_command_prints_writes_and_never_overwrites_without_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "nm3.json"
    assert evaluation.main(["--policy", "nm3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert f"score {doc['score']:.3f}" in printed and doc["under_cap"] == 1 and "provenance" in doc
    before = out.read_text()
    with pytest.raises(SystemExit) as exit_info:
        evaluation.main(["--policy", "cs", "--json", str(out)])
    assert exit_info.value.code == 2 and "--force" in capsys.readouterr().err and out.read_text() == before
    assert evaluation.main(["--policy", "cs", "--json", str(out), "--force"]) == 0
    assert json.loads(out.read_text())["policy"] == "cs"


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["--policy", "nm4"],
        ["--policy", "nm3", "--agent", "x"],
        ["--policy", "nm3", "--env", "nm_gym/PA10CircleTracking-v1"],
        ["--policy", "nm3", "--task-set", "test"],
        ["--policy", "nm3", "--json", "/proc/nope/out.json"],
    ],
)
def test_the_command_refuses_bad_input_with_exit_2(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        evaluation.main(argv)
    assert exit_info.value.code == 2
    assert "Traceback" not in capsys.readouterr().err
