"""nm-gym modes: the matched-torque task's profiles in every physics mode, against the references and single runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nm_gym import references
from nm_gym.baselines import modes
from nm_gym.benchmarks import DETERMINISTIC_RTOL, SERVO_DOCUMENT, matched_torque_entry
from nm_gym.evaluation import reference_policy
from nm_gym.tasks import Task

REPO_ROOT = Path(__file__).resolve().parent.parent
SHIPPED = REPO_ROOT / "results" / "modes.json"
# The written precision (modes.MODES_DIGITS significant digits): what a rerun is compared at.
WRITTEN_RTOL = 10.0 ** (1 - modes.MODES_DIGITS)


@pytest.fixture(scope="module")
def table() -> dict:
    return json.loads(SHIPPED.read_text())


def _row(table: dict, profile: str, dynamics: str) -> dict:
    (row,) = [r for r in table["rows"] if r["profile"] == profile and r["dynamics"] == dynamics]
    return row


def test_every_profile_runs_in_every_mode_under_both_caps(table: dict) -> None:
    assert {(r["profile"], r["dynamics"]) for r in table["rows"]} == {
        (name, d) for name, _ in modes.PROFILES for d in ("kinematic", "velocity_servo", "computed_torque")
    }
    assert table["caps_nm"]["servo_cap"] == pytest.approx(matched_torque_entry(SERVO_DOCUMENT)["task"]["torque_cap_nm"], rel=WRITTEN_RTOL)
    for r in table["rows"]:
        for cap in modes.CAPS:
            # A run under a cap travels no farther than the free run; where it completed, exactly as far.
            assert r[cap]["distance_m"] <= r["free"]["distance_m"] * (1 + WRITTEN_RTOL)
            if r[cap]["end"] == "completed":
                assert r[cap]["distance_m"] == pytest.approx(r["free"]["distance_m"], rel=WRITTEN_RTOL)


def test_the_kinematic_rows_are_the_references_runs(table: dict) -> None:
    entry = matched_torque_entry()
    for name, key in (("CS-1", "cs"), ("NM-3", "nm3"), ("NM-p*", "nm_p_star"), ("search", "search"), ("TO-3r", "ceiling")):
        row = _row(table, name, "kinematic")
        assert row["kinematic_cap"]["end"] == "completed", name
        assert row["kinematic_cap"]["distance_m"] == pytest.approx(entry[key]["distance_m"], rel=WRITTEN_RTOL), name
    assert references.load_document("matched_torque")["tasks"][0]["ceiling"]["planned_distance_m"] == pytest.approx(
        table["to3r_planned_distance_m"], rel=WRITTEN_RTOL
    )


def test_a_servo_row_is_the_episode_the_servo_benchmark_runs(table: dict) -> None:
    """CS-1 under the servo cap is the servo references' CS run (its own benchmark's env, rerun here)."""
    servo = matched_torque_entry(SERVO_DOCUMENT)
    row = _row(table, "CS-1", "velocity_servo")["servo_cap"]
    assert row["end"] == "completed"
    assert row["distance_m"] == pytest.approx(servo["cs"]["distance_m"], rel=WRITTEN_RTOL)
    task = Task.from_dict(matched_torque_entry()["task"])
    kwargs = {**task.env_kwargs(), "dynamics": "velocity_servo", **modes.MEASURE, "joint_torque_limits": None, "joint_speed_limits": None}
    rerun = modes._run(kwargs, lambda env: reference_policy("nm3", matched_torque_entry(), env))
    shipped = _row(table, "NM-3", "velocity_servo")["free"]
    for key in ("distance_m", "peak_joint_torque_nm", "max_tracking_error_m"):
        assert rerun[key] == pytest.approx(shipped[key], rel=max(WRITTEN_RTOL, DETERMINISTIC_RTOL)), key


def test_the_markdown_holds_every_row(table: dict) -> None:
    text = modes.format_markdown(table)
    assert text == (REPO_ROOT / "results" / "modes.md").read_text()
    assert sum(line.startswith("| ") and "---" not in line for line in text.splitlines()) == len(table["rows"]) + 1
