"""nm-gym score and score_policy: any policy scored on a benchmark id, with the core install only."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from nm_gym import evaluation, missing_modules, references
from nm_gym.benchmarks import DETERMINISTIC_RTOL, MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.errors import NmGymError
from nm_gym.evaluation import reference_policy, rollout_tasks_batched, score_policy, score_reference
from nm_gym.policies import ConstantSpeed
from nm_gym.rollout import rollout

# The vector env's episodes equal the single env's within this (tests/test_vector_env.py's RTOL).
VECTOR_RTOL = 1e-9


def test_nm3_scores_its_reference_distance_over_the_ceiling() -> None:
    report = score_reference("nm3")
    entry = references.entries("matched_torque")[0]
    (row,) = report.tasks
    assert row.distance_m == pytest.approx(entry["nm3"]["distance_m"], rel=DETERMINISTIC_RTOL)
    assert row.kept_limits and report.under_cap == 1
    assert report.score == pytest.approx(
        entry["nm3"]["distance_m"] / entry["ceiling"]["distance_m"], rel=DETERMINISTIC_RTOL
    )


def test_a_plain_callable_scores_and_a_faster_constant_speed_scores_zero() -> None:
    slow = score_policy(lambda obs: np.array([-0.87]), name="slow")  # 0.26 rad/s, below CS-1's 0.279
    fast = score_policy(lambda obs: np.array([-0.5]), name="fast")  # 1 rad/s: over the cap
    assert slow.tasks[0].kept_limits and slow.score > 0.0
    assert fast.tasks[0].end == "joint_torque_limit" and fast.score == 0.0
    assert "fast on nm_gym/PA10MatchedTorque-v1: score 0.000" in fast.format_table()


def test_the_family_scores_every_test_task_with_its_own_reference_gain() -> None:
    """All 24 test tasks in one vector env (scripted rules act on a batch), against the single env's references."""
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


def test_the_command_prints_writes_and_never_overwrites_without_force(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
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


def _single_episodes(policies: list, task_set: str) -> list:
    env = gym.make(PATH_FAMILY_ID, task_set=task_set)
    return [rollout(env, p, seed=0, options={"task_index": i}).metrics for i, p in enumerate(policies)]


@pytest.mark.parametrize(
    ("rule", "accelerator"),
    [
        ("nm-p*", "numpy"),
        pytest.param("cs", "numba", marks=pytest.mark.skipif(missing_modules("fast"), reason="numba")),
    ],
)
def test_a_batch_of_held_out_tasks_gives_the_single_env_episodes(rule: str, accelerator: str) -> None:
    """The first five validation tasks in one vector env: each task's own policy (nm-p*), or one object for all (cs)."""
    env = gym.make(PATH_FAMILY_ID, task_set="validation")
    policies = [reference_policy(rule, entry, env) for entry in references.entries("validation")[:5]]
    batched = rollout_tasks_batched(PATH_FAMILY_ID, "validation", policies, required=True, accelerator=accelerator)
    assert batched is not None
    for mine, single in zip(batched, _single_episodes(policies, "validation"), strict=True):
        assert (mine.n_steps, mine.terminated, mine.truncated, mine.hit_limit) == (
            single.n_steps,
            single.terminated,
            single.truncated,
            single.hit_limit,
        )
        assert all(
            getattr(mine, f) == getattr(single, f) for f in ("singular", "joint_torque_limit", "joint_speed_limit")
        )
        for field in ("distance_m", "peak_joint_torque_nm", "work_j", "score", "max_tracking_error_m"):
            assert getattr(mine, field) == pytest.approx(getattr(single, field), rel=VECTOR_RTOL, abs=1e-12), field
    assert rule == "cs" or {m.completed for m in batched} == {True}


def test_the_batched_report_equals_the_single_env_report(monkeypatch: pytest.MonkeyPatch) -> None:
    """score_policy's two paths on a three-task set (the validation set cut short), task by task."""
    entries = references.entries("validation")[:3]
    monkeypatch.setattr(references, "entries", lambda name: entries)
    policy = ConstantSpeed(0.2)
    a = score_policy(policy, PATH_FAMILY_ID, "validation", batched=True)
    b = score_policy(policy, PATH_FAMILY_ID, "validation", batched=False)
    assert len(a.tasks) == 3 and [t.end for t in a.tasks] == [t.end for t in b.tasks]
    for x, y in zip(a.tasks, b.tasks, strict=True):
        assert x.task == y.task and x.score == pytest.approx(y.score, rel=VECTOR_RTOL)
        assert x.distance_m == pytest.approx(y.distance_m, rel=VECTOR_RTOL)


class _OneAtATime:
    """An SB3-style policy that acts on one observation only (its predict returns one action for any input)."""

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.array([-0.9], dtype=np.float32), state


def test_policies_that_cannot_act_on_a_batch_fall_back_to_the_single_env() -> None:
    policies = [_OneAtATime()] * 3
    assert rollout_tasks_batched(PATH_FAMILY_ID, "validation", policies) is None
    with pytest.raises(NmGymError, match="cannot act on a batch"):
        rollout_tasks_batched(PATH_FAMILY_ID, "validation", policies, required=True)
    callable_policy = evaluation.as_policy(lambda obs: np.array([-0.9]))
    assert rollout_tasks_batched(PATH_FAMILY_ID, "validation", [callable_policy] * 3) is None
    with pytest.raises(NmGymError, match="plain callable"):
        score_policy(lambda obs: np.array([-0.9]), PATH_FAMILY_ID, batched=True)
