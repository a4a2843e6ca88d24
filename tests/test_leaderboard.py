"""The leaderboard (nm_gym.train.leaderboard): both tables from shipped data only, the README's section equal to them."""

from __future__ import annotations

import json
import re
import statistics
from pathlib import Path

import pytest

from nm_gym import references
from nm_gym.benchmarks import BENCHMARK_IDS, MATCHED_TORQUE_ID, PATH_FAMILY_ID, WORKSPACE_ID
from nm_gym.train import leaderboard as board
from nm_gym.train.sensitivity import SENSITIVITY_FILE, shipped_sets

README = Path(__file__).resolve().parent.parent / "README.md"
# The README's leaderboard is pasted between these lines (the output of nm-gym leaderboard, unchanged).
START, END = "<!-- nm-gym leaderboard: start -->", "<!-- nm-gym leaderboard: end -->"


def test_it_prints_both_tables_from_the_shipped_data(capsys: pytest.CaptureFixture[str]) -> None:
    assert board.main([]) == 0
    out = capsys.readouterr().out
    for env_id in BENCHMARK_IDS:
        assert f"### {env_id}" in out
    shipped = {doc["env_id"] for doc in shipped_sets().values()}
    for env_id, (name, command) in board.EXPECTED_SETS.items():
        if env_id in shipped:
            assert f"train/agents/{name})" in out
        else:  # until the lead runs the protocols: the table says so
            assert f"no shipped train/agents/{name}/results.json; `{command}` creates it" in out
    assert "Resolution:" in out and out.count("| time-optimal ceiling") == 3  # the kinematic ids (the servo id's is a fitted plan)
    assert board.leaderboard() == out  # the same text every time: computed from JSON, formatted the same way


def test_scripted_rows_are_the_references_scores() -> None:
    text = board.table(MATCHED_TORQUE_ID, agents_dir=Path("/nonexistent"))
    (entry,) = references.entries("matched_torque")
    ceiling = entry["ceiling"]["distance_m"]
    nm3 = entry["nm3"]["distance_m"] / ceiling
    assert f"| NM-3 (natural motion, b at the cap) | {nm3:.3f} | {entry['nm3']['distance_m']:.3f} | 1/1 |" in text
    family = board.table(PATH_FAMILY_ID, agents_dir=Path("/nonexistent"))
    entries = references.entries("test")
    scores = [e["nm3"]["distance_m"] / e["ceiling"]["distance_m"] if e["nm3"]["kept_limits"] else 0.0 for e in entries]
    assert f"| NM-3 (natural motion, b at the cap) | {statistics.fmean(scores):.3f} |" in family
    assert "search" not in family.split("Learned rows")[0]  # the search is the matched-torque task's only
    rows = [line for line in family.splitlines() if line.startswith("| ") and "method" not in line]
    values = [float(line.split("|")[2].split()[0]) for line in rows]
    assert values == sorted(values, reverse=True)  # the standing: best first


def test_a_learned_row_is_its_results_statistics_and_a_ratio_to_the_strongest_row(tmp_path: Path) -> None:
    doc = {
        "kind": "nm-gym experiment", "env_id": MATCHED_TORQUE_ID, "algo": "ars", "command": "nm-gym experiment --algo ars --ship matched_torque",
        "rows": [{"seed": s, "under_cap": 1} for s in range(8)], "smoke_max_tasks": None,
        "statistics": {"n_seeds": 8, "n_tasks": 1, "score": {"iqm": 0.7, "ci": [0.68, 0.72]}, "mean_distance_m": {"iqm": 5.7, "ci": [5.6, 5.8]}},
    }  # fmt: skip
    (tmp_path / "matched_torque").mkdir()
    (tmp_path / "matched_torque" / "results.json").write_text(json.dumps(doc))
    (tmp_path / "smoke").mkdir()
    (tmp_path / "smoke" / "results.json").write_text(json.dumps({**doc, "smoke_max_tasks": 1, "algo": "ppo"}))
    text = board.table(MATCHED_TORQUE_ID, agents_dir=tmp_path)
    _, best, _ = board.scripted_rows(MATCHED_TORQUE_ID)
    assert best is not None
    line = next(x for x in text.splitlines() if "learned: ARS (train/agents/matched_torque)" in x)
    assert (
        f"| 0.700 [0.680, 0.720] | 5.700 [5.600, 5.800] | 8/8 | 8 | {0.7 / best:.3f} [{0.68 / best:.3f}, {0.72 / best:.3f}] |"
        in line
    )
    assert "`nm-gym experiment --algo ars --ship matched_torque`" in line
    assert "PPO" not in text and "learned rows: missing" not in text  # a smoke run is not a result
    sensitivity = {"format": 1, "noise_deg": 1e-9, "k": 8, "command": "nm-gym sensitivity --out train/agents/sensitivity.json",
                   "summary": {MATCHED_TORQUE_ID: {"rules": {"distance_rel_spread_max": 1e-15, "peak_torque_rel_spread_max": 1e-10, "end_changed": 0, "episodes": 5},
                                                   "agents:matched_torque": {"distance_rel_spread_max": 2.5e-3, "peak_torque_rel_spread_max": 1e-4, "end_changed": 1, "episodes": 8}}}}  # fmt: skip
    (tmp_path / "sensitivity.json").write_text(json.dumps(sensitivity))
    resolution = board.resolution(MATCHED_TORQUE_ID, tmp_path / "sensitivity.json")
    assert "up to 2.5e-03" in resolution and "1 perturbed episode(s) changed their end" in resolution
    assert "not measured yet" in board.resolution(MATCHED_TORQUE_ID, tmp_path / "missing.json")


def test_a_learned_rows_command_is_shown_without_its_run_directory() -> None:
    recorded = "nm-gym experiment --algo ars --seeds 32-39 --out /some/machine/runs --ship matched_torque"
    assert board.shown_command(recorded) == "nm-gym experiment --algo ars --seeds 32-39 --ship matched_torque"
    assert board.shown_command("nm-gym experiment --algo ppo --out=/x/y --seeds 0-1") == "nm-gym experiment --algo ppo --seeds 0-1"
    assert board.shown_command("nm-gym experiment --algo ppo --seeds 0-1") == "nm-gym experiment --algo ppo --seeds 0-1"


def test_the_readme_leaderboard_is_the_commands_output() -> None:
    """The README's section is pasted from ``nm-gym leaderboard``; both come from the same shipped JSON, so they agree to the character."""
    text = README.read_text()
    assert START in text and END in text, f"README.md's leaderboard goes between {START!r} and {END!r}"
    section = text.split(START, 1)[1].split(END, 1)[0]
    section = re.sub(r"^```[a-z]*\n|```\n?$", "", section.strip() + "\n", flags=re.MULTILINE)
    assert section.strip() == board.leaderboard().strip()
    assert SENSITIVITY_FILE.name == "sensitivity.json"


def test_a_family_sets_cap_use_note_is_its_seeds_median_peak_over_cap() -> None:
    """The note's per-seed figures are the test rows' median peak/cap over the tasks kept; one-task sets have none."""
    for name, doc in shipped_sets().items():
        (note,) = board.cap_use_note(f"train/agents/{name}", doc) or [None]
        if doc["env_id"] not in (PATH_FAMILY_ID, WORKSPACE_ID):
            assert note is None
            continue
        for row in doc["rows"]:
            used = [t["peak_joint_torque_nm"] / t["cap_nm"] for t in row["tasks"] if t["end"] == "completed"]
            assert f"{statistics.median(used):.3f}" in note
        assert "tuned power law's, calibrated to it, 0.99" in note  # the references' calibration reaches the cap
