"""Tests of baselines/physics_modes.py: Table 1 in each dynamics mode, the study's Figs. 4-6 and its findings checked.

The committed results are checked against each other (the three-mode table's kinematic rows
are table1.json's, every calibration hits its matched figure); the machinery runs once on a
short episode (module fixture: a quick reproduction with the physics modes, into a tmp
directory), and a second run must leave every file as it was.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from nm_gym.baselines import physics_modes, reproduce
from nm_gym.baselines.physics_modes import FIGURE_FILES, GRAVITY_REMOVED_KEY, ROW_KEYS, matched_key
from nm_gym.baselines.results import DIGEST_KEY, png_text
from nm_gym.baselines.study import STUDY_CASES
from nm_gym.errors import NmGymError
from nm_gym.params import DYNAMICS_MODES
from nm_gym.physics_study import run_case
from nm_gym.policies import ConstantSpeed

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results"
# A 5 s episode (ramps of 1 s): a mode's twelve or so episodes take a few seconds even at 1 ms physics steps.
SHORT = '{"duration": 5.0, "ramp_time": 1.0}'
QUICK = ["--env-kwargs", SHORT, "--no-time-optimal", "--no-nm-power", "--sweep-points", "2"]
MODE_FILES = ("table1_modes.json", "table1_modes.md", *FIGURE_FILES)


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("results")
    assert reproduce.main(["--out", str(out), *QUICK]) == 0
    return out


def _load(path: Path) -> dict:
    return json.loads(path.read_text())


def _check_kinematic_rows_are_table1_s(table1: dict, modes: dict) -> None:
    kinematic = modes["modes"]["kinematic"]
    assert list(kinematic["cases"]) == list(STUDY_CASES)
    for name, row in table1["cases"].items():
        mine = kinematic["cases"][name]
        shared = [k for k in ROW_KEYS if k in row]
        assert len(shared) == len(ROW_KEYS) - 3  # all but the gravity-removed pair and "completed"
        assert {k: mine[k] for k in shared} == {k: row[k] for k in shared}, name
        # No gravity in the kinematic inverse dynamics: its torque is its gravity-removed torque.
        assert mine[GRAVITY_REMOVED_KEY] == row["peak_joint_torque_nm"]
    for name, cal in table1["calibration"].items():
        assert {k: kinematic["calibration"][name][k] for k in cal} == cal


def _check_calibrations_hit_their_matched_figure(modes: dict) -> None:
    tolerance = modes["tolerance"]
    for mode, m in modes["modes"].items():
        cs1 = m["cases"]["CS-1"]
        for case in ("NM-1", "NM-2", "NM-3"):
            key = matched_key(case, mode)
            assert m["calibration"][case]["metric"] == key
            row = m["cases"][case]
            assert row["completed"] and row["rule"] == "nm" and row["b"] > 0.0
            assert abs(row[key] / cs1[key] - 1.0) <= tolerance, (mode, case)
        if mode != "kinematic":
            # NM-3 matches the gravity-removed peak, not the drives' (which contain gravity: far from CS-1's there).
            assert m["calibration"]["NM-3"]["metric"] == GRAVITY_REMOVED_KEY
            assert cs1["peak_joint_torque_nm"] > 5.0 * cs1[GRAVITY_REMOVED_KEY]


# -- the committed results ------------------------------------------------------------------------
def test_the_committed_three_mode_table_s_kinematic_rows_are_table1_s_to_the_last_digit() -> None:
    _check_kinematic_rows_are_table1_s(_load(RESULTS / "table1.json"), _load(RESULTS / "table1_modes.json"))


def test_the_committed_calibrations_hit_their_matched_figure_in_every_mode() -> None:
    modes = _load(RESULTS / "table1_modes.json")
    assert list(modes["modes"]) == list(DYNAMICS_MODES)
    _check_calibrations_hit_their_matched_figure(modes)


def test_the_committed_markdown_is_the_json_s_and_states_the_gravity_removed_match() -> None:
    modes = _load(RESULTS / "table1_modes.json")
    text = (RESULTS / "table1_modes.md").read_text()
    assert text == physics_modes.format_modes_table(modes)
    assert "NM-3 matches CS-1's peak torque with gravity removed" in text


# -- the machinery, on a short episode ------------------------------------------------------------
def test_a_quick_reproduction_writes_the_modes_table_and_figures(quick: Path) -> None:
    for name in MODE_FILES:
        assert (quick / name).is_file(), name
    for name in FIGURE_FILES:
        assert (quick / name).read_bytes().startswith(b"\x89PNG\r\n\x1a\n") and len(
            png_text(quick / name)[DIGEST_KEY]
        ) == 64
    modes = _load(quick / "table1_modes.json")
    _check_kinematic_rows_are_table1_s(_load(quick / "table1.json"), modes)
    _check_calibrations_hit_their_matched_figure(modes)
    assert (quick / "table1_modes.md").read_text() == physics_modes.format_modes_table(modes)


def test_the_findings_are_the_rows_and_spreads_ratios(quick: Path) -> None:
    modes = _load(quick / "table1_modes.json")
    kinematic = modes["modes"]["kinematic"]["findings"]
    for mode, m in modes["modes"].items():
        f, rows = m["findings"], m["cases"]
        speed = f["peak_joint_speed_ratio_nm1_over_cs1"]
        assert speed == pytest.approx(
            rows["NM-1"]["peak_joint_speed_rad_s"] / rows["CS-1"]["peak_joint_speed_rad_s"], rel=1e-5
        )
        assert f["speed_about_a_third"] == (abs(3.0 * speed - 1.0) <= physics_modes.ABOUT_A_THIRD_RELATIVE)
        torque = f["peak_torque_gravity_removed_ratio_nm1_over_cs1"]
        assert torque == pytest.approx(rows["NM-1"][GRAVITY_REMOVED_KEY] / rows["CS-1"][GRAVITY_REMOVED_KEY], rel=1e-5)
        # The overall peak is the largest joint's: its ratio lies within the per-joint ratios' range.
        per_joint = list(f["peak_torque_gravity_removed_ratio_per_joint"].values())
        assert len(per_joint) == 6 and min(per_joint) <= torque * (1 + 1e-5) and torque <= max(per_joint) * (1 + 1e-5)
        cs, nm = f["joint1_near_p"]["cs1"], f["joint1_near_p"]["nm1"]
        assert cs["samples"] > 0 and nm["samples"] > 0  # the short episode still passes near P at full rate
        assert f["joint1_std_ratio_nm1_over_cs1"] == pytest.approx(nm["std_nm"] / cs["std_nm"], rel=1e-5)
        assert f["joint1_peak_to_peak_ratio_nm1_over_cs1"] == pytest.approx(
            nm["peak_to_peak_nm"] / cs["peak_to_peak_nm"], rel=1e-5
        )
        steadier = f["joint1_std_ratio_nm1_over_cs1"] < 1.0 and f["joint1_peak_to_peak_ratio_nm1_over_cs1"] < 1.0
        assert f["joint1_steadier_under_nm"] == steadier
        if mode == "kinematic":
            assert "differ_less_in_torque_than_kinematic" not in f
        else:
            closer = abs(math.log(torque)) < abs(math.log(kinematic["peak_torque_gravity_removed_ratio_nm1_over_cs1"]))
            assert f["differ_less_in_torque_than_kinematic"] == closer
            # The physics modes' near-P window is taken at every physics step, the kinematic one at the control steps.
            assert nm["samples"] > 4 * kinematic["joint1_near_p"]["nm1"]["samples"]


@pytest.mark.slow  # a second quick reproduction (about 10 s)
def test_a_rerun_changes_no_file_of_the_modes(quick: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = {name: ((quick / name).read_bytes(), (quick / name).stat().st_mtime_ns) for name in MODE_FILES}
    capsys.readouterr()
    assert reproduce.main(["--out", str(quick), *QUICK]) == 0
    out = capsys.readouterr().out
    for name in MODE_FILES:
        assert f"unchanged {quick / name}" in out, name
    assert {name: ((quick / name).read_bytes(), (quick / name).stat().st_mtime_ns) for name in MODE_FILES} == before
    assert "## The study's findings, checked" in out  # the command prints the findings


def test_the_kinematic_rows_must_be_the_kinematic_runs() -> None:
    table1 = _load(RESULTS / "table1.json")  # rounded to six digits: not the runs' figures to the last digit
    with pytest.raises(NmGymError, match=re.escape("the kinematic CS-1 run travels 2.511000")):
        physics_modes.kinematic_mode({}, table1["cases"], table1["calibration"])


def test_matched_keys_and_bad_modes() -> None:
    assert matched_key("NM-1", "velocity_servo") == "distance_m"
    assert matched_key("NM-2", "computed_torque") == "peak_joint_speed_rad_s"
    assert matched_key("NM-3", "kinematic") == "peak_joint_torque_nm"
    assert matched_key("NM-3", "velocity_servo") == GRAVITY_REMOVED_KEY
    with pytest.raises(NmGymError, match="NM-4"):
        matched_key("NM-4", "kinematic")
    with pytest.raises(NmGymError, match="physics mode"):
        physics_modes.physics_mode({}, "kinematic", cs_rate_rad_s=0.279, b_guesses={}, tolerance=0.002)


def test_the_physics_modes_need_the_kinematic_reproduction_or_no_physics() -> None:
    with pytest.raises(NmGymError, match="--no-physics"):
        reproduce.ReproduceSettings(env_kwargs={"dynamics": "velocity_servo"})
    assert not reproduce.ReproduceSettings(env_kwargs={"dynamics": "velocity_servo"}, physics=False).physics
    assert reproduce.build_parser().parse_args(["--no-physics"]).no_physics
    assert reproduce.ReproduceSettings().to_dict()["physics"] is True


def test_peak_per_joint_takes_the_dense_samples() -> None:
    result = run_case(
        {"dynamics": "velocity_servo", "duration": 5.0, "ramp_time": 1.0}, ConstantSpeed(0.279), dense=True
    )
    peaks = physics_modes.peak_gravity_removed_per_joint(result)
    assert result.dense is not None
    assert peaks.max() == result.figures[GRAVITY_REMOVED_KEY]
    assert np.all(peaks >= np.abs(result.series.joint_torque_gravity_removed_nm).max(axis=0))
