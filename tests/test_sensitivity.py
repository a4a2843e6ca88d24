"""The sensitivity of a result (nm_gym.train.sensitivity), and the shipped seeds rerun within it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from nm_gym import references
from nm_gym.benchmarks import (
    FAMILY_IDS,
    MATCHED_TORQUE_ID,
    MATCHED_TORQUE_SERVO_ID,
    PATH_FAMILY_ID,
    WORKSPACE_ID,
    reported_document,
)
from nm_gym.errors import NmGymError
from nm_gym.evaluation import score_policy
from nm_gym.train import sensitivity
from nm_gym.train.agent import AGENTS_DIR, load_agent
from nm_gym.train.sensitivity import load_sensitivity, run_sensitivity, shipped_sets

# The floor of a rerun's tolerance: results files keep 8 significant digits (nm_gym.train.experiment.RESULTS_DIGITS).
RESULTS_RESOLUTION = 1e-7


def test_a_measurement_records_each_runs_spread_and_refuses_to_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "sensitivity.json"
    doc = run_sensitivity(
        [MATCHED_TORQUE_ID], str(out), k=1, noise_deg=1e-9, workers=2, agents_dir=tmp_path / "no_agents"
    )
    written = json.loads(out.read_text())
    assert written["provenance"]["cpu"] and written["precision_significant_digits"] == sensitivity.DIGITS
    names = {row["name"] for row in doc["runs"]}
    assert {"cs", "nm3", "search"} <= names  # every scripted rule the references hold
    for row in doc["runs"]:
        (task,) = row["tasks"]
        assert (
            task["distance_m"] > 2.0 and task["peak_torque_rel_spread"] < 1e-6
        )  # 2e-11 rad moves a scripted rule's peak by ~1e-10
    assert doc["summary"][MATCHED_TORQUE_ID]["rules"]["episodes"] == len(doc["runs"])
    assert load_sensitivity(out) is not None and load_sensitivity(tmp_path / "none.json") is None
    with pytest.raises(NmGymError, match="exists"):
        run_sensitivity([MATCHED_TORQUE_ID], str(out), k=1, noise_deg=1e-9, agents_dir=tmp_path)


def test_an_update_measures_its_benchmarks_anew_and_keeps_the_others(tmp_path: Path) -> None:
    out = tmp_path / "s.json"
    none = tmp_path / "no_agents"
    run_sensitivity([MATCHED_TORQUE_ID], str(out), k=1, noise_deg=1e-9, workers=1, agents_dir=none, command="first")
    with pytest.raises(NmGymError, match="k, noise_deg, max_tasks"):
        run_sensitivity([WORKSPACE_ID], str(out), k=1, noise_deg=1e-9, max_tasks=1, agents_dir=none, update=True)
    assert json.loads(out.read_text())["command"] == "first"  # a refused update leaves the file
    second = run_sensitivity([MATCHED_TORQUE_ID], str(out), k=2, noise_deg=1e-9, workers=1, agents_dir=none, force=True, command="k2")
    updated = run_sensitivity([MATCHED_TORQUE_ID], str(out), k=2, noise_deg=1e-9, workers=1, agents_dir=none, command="again", update=True)
    assert "kept" not in updated and updated["runs"] == second["runs"]  # every benchmark measured anew: nothing kept
    task = {"distance_rel_spread": 1e-9, "peak_torque_rel_spread": 1e-9, "end_changed": 0}
    kept_run = {"env_id": WORKSPACE_ID, "kind": "rule", "name": "cs", "tasks": [task]}
    other = {"kind": "nm-gym sensitivity", "k": 2, "noise_deg": 1e-9, "max_tasks": None, "command": "elsewhere", "runs": [kept_run]}
    (tmp_path / "other.json").write_text(json.dumps(other))
    merged = run_sensitivity([MATCHED_TORQUE_ID], str(tmp_path / "other.json"), k=2, noise_deg=1e-9, workers=1, agents_dir=none, command="new", update=True)
    assert merged["kept"] == {"command": "elsewhere", "benchmarks": [WORKSPACE_ID]}
    assert {r["env_id"] for r in merged["runs"]} == {WORKSPACE_ID, MATCHED_TORQUE_ID}


@pytest.mark.parametrize("env_id", [PATH_FAMILY_ID, WORKSPACE_ID])
def test_a_task_family_is_measured_on_its_own_test_tasks(env_id: str, tmp_path: Path) -> None:
    """Each family's rules run on its reported (test) tasks: task 0's tuned power law travels its references distance."""
    doc = run_sensitivity(
        [env_id], str(tmp_path / "s.json"), k=1, noise_deg=1e-9, max_tasks=1, workers=1, agents_dir=tmp_path / "none"
    )
    (entry,) = references.entries(reported_document(env_id))[:1]
    (row,) = [r for r in doc["runs"] if r["name"] == "power-law"]
    (task,) = row["tasks"]
    assert task["distance_m"] == pytest.approx(entry["power_law"]["distance_m"], rel=1e-9)
    assert doc["family_task_sets"] == {env_id: {PATH_FAMILY_ID: "test", WORKSPACE_ID: "workspace_test"}[env_id]}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--k", "0"], "k must"),
        (["--noise-deg", "1.0"], "noise_deg"),
        (["--noise-deg", "nan"], "noise_deg"),
        (["--max-tasks", "25"], "max_tasks"),
    ],
)
def test_bad_arguments_exit_2(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        sensitivity.main([*argv, "--out", str(tmp_path / "s.json")])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "s.json").exists()


def _shipped(env_id: str) -> list[tuple[str, dict]]:
    return [(name, doc) for name, doc in shipped_sets().items() if doc["env_id"] == env_id]


@pytest.mark.parametrize(
    "env_id",
    [
        MATCHED_TORQUE_ID,
        MATCHED_TORQUE_SERVO_ID,
        pytest.param(PATH_FAMILY_ID, marks=pytest.mark.slow),
        pytest.param(WORKSPACE_ID, marks=pytest.mark.slow),
    ],
)
def test_every_shipped_seed_reruns_to_its_row_within_its_measured_sensitivity(env_id: str) -> None:
    """A shipped seed's rerun on this machine matches its results row within the set's measured spread.

    The tolerance is what ``nm-gym sensitivity`` measured for the set (the largest relative
    change of a seed's distance under start perturbations the size of a rounding
    difference), not a constant: another CPU or MuJoCo build is such a perturbation. Same
    machine and versions: exact. A task family reruns its default seed only (24 tasks).
    """
    sets = _shipped(env_id)
    assert sets, f"no shipped agent set of {env_id} (nm-gym experiment --ship creates it)"
    measured = load_sensitivity()
    assert measured is not None and env_id in measured["summary"], (
        f"no measured sensitivity of {env_id} in {sensitivity.SENSITIVITY_FILE} (nm-gym sensitivity --out it)"
    )
    for name, doc in sets:
        group = measured["summary"][env_id].get(f"agents:{name}")
        assert group is not None, f"the sensitivity file has not measured train/agents/{name}: rerun nm-gym sensitivity"
        tolerance = max(group["distance_rel_spread_max"], RESULTS_RESOLUTION)
        rows = (
            doc["rows"]
            if env_id not in FAMILY_IDS
            else [r for r in doc["rows"] if r["seed"] == doc["default_seed"]["seed"]]
        )
        for row in rows:
            report = score_policy(load_agent(AGENTS_DIR / name / str(row["seed"])).policy(), env_id, row["task_set"])
            for task, expected in zip(report.tasks, row["tasks"], strict=True):
                assert task.distance_m == pytest.approx(expected["distance_m"], rel=tolerance), (
                    name,
                    row["seed"],
                    task.index,
                )
                if not group["end_changed"]:  # an end the perturbations never flipped must not flip here
                    assert task.end == expected["end"], (name, row["seed"], task.index)
