"""The singularity sweep command: settings, table, figure, and tiny end-to-end runs (kinematic and servo)."""

from __future__ import annotations

import json
import math

import pytest

pytest.importorskip("matplotlib")

from nm_gym.baselines import singular_sweep as sweep
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams

HAS_PATH_ARGS = {"singular_distance_m", "start_phase_rad"} <= set(EnvParams.field_names())
needs_path_args = pytest.mark.skipif(not HAS_PATH_ARGS, reason="the env has no singular_distance_m/start_phase_rad yet")


def _row(d: float, case: str, speed: float, end: str = "completed") -> dict:
    flags = {f: f in end.split("+") for f in sweep.LIMIT_FLAGS}
    return {
        "d_m": d,
        "case": case,
        "available": True,
        "peak_joint_speed_rad_s": speed,
        "peak_joint_torque_nm": 2.0 * speed,
        "distance_m": 1.0 / (1.0 + speed),
        "max_tracking_error_m": 1e-6,
        **flags,
        "end": end,
    }


ROWS = [
    *(_row(d, "CS", 0.05 / d if d > 0 else 50.0, "completed" if d > 0.002 else "singular") for d in sweep.SWEEP_D_M),
    *(_row(d, "NM-1", 0.27) for d in sweep.SWEEP_D_M),
    {"d_m": 0.0, "case": "TO-3r", "available": False, "reason": "no plan", "end": "-"},
]


def test_the_sweeps_distances_are_the_briefs() -> None:
    assert sweep.SWEEP_D_M == (0.0702, 0.03, 0.01, 0.003, 0.001, 0.0)
    assert sweep.START_PHASE_RAD == math.pi


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"d_m": (0.01, -0.001)}, "d must be"),
        ({"d_m": ()}, "--d"),
        ({"cases": ("CS", "XX")}, "--cases"),
        ({"d_m": (math.nan,)}, "d must be"),
    ],
)
def test_bad_settings_are_named(fields: dict, named: str) -> None:
    with pytest.raises(NmGymError, match=named):
        sweep.SweepSettings(**fields)


def test_end_names_the_flags() -> None:
    assert sweep.end_of({f: False for f in sweep.LIMIT_FLAGS}) == "completed"
    assert sweep.end_of({"singular": True, "tracking_error_limit": True}) == "singular+tracking_error_limit"


def test_table_has_one_line_per_run_and_says_why_one_was_not_run() -> None:
    table = sweep.format_table(ROWS)
    lines = table.splitlines()
    assert len(lines) == 2 + len(ROWS)
    assert "| 0.001 | CS | 50 | 100 |" in table and "| singular | - |" in table
    assert lines[-1].endswith("not run: no plan | - |")


def test_figure_is_written(tmp_path) -> None:
    out = tmp_path / "s.png"
    sweep.plot_sweep(ROWS, out)
    assert out.stat().st_size > 10_000


def test_bad_arguments_exit_2_before_any_run(tmp_path, capsys) -> None:
    (tmp_path / "file").write_text("x")
    for argv in (
        ["--d", "0.1,x"],
        ["--cases", "CS,YY"],
        ["--out-dir", str(tmp_path / "file")],
        ["--dynamics", "computed_torque"],
    ):
        with pytest.raises(SystemExit) as exc:
            sweep.main(argv)
        assert exc.value.code == 2


@needs_path_args
def test_tiny_sweep_end_to_end(tmp_path) -> None:
    argv = [
        "--out-dir",
        str(tmp_path),
        "--d",
        "0.03,0",
        "--cases",
        "CS,NM-1",
        "--b-nm1",
        "8.0",
        "--duration",
        "20",
        "--ramp-time",
        "2.5",
    ]
    assert sweep.main(argv) == 0
    doc = json.loads((tmp_path / "singular_sweep.json").read_text())
    runs = {(r["d_m"], r["case"]): r for r in doc["runs"]}
    assert set(runs) == {(0.03, "CS"), (0.03, "NM-1"), (0.0, "CS"), (0.0, "NM-1")}
    for r in runs.values():
        assert r["available"] and r["end"] == sweep.end_of(r)
    # CS at 0.279 rad/s passes P within 20 s from opposite it (pi rad): at d = 0 it needs
    # faster joints than at d = 0.03 m, or ends singular.
    assert (
        runs[(0.0, "CS")]["end"] != "completed"
        or runs[(0.0, "CS")]["peak_joint_speed_rad_s"] > runs[(0.03, "CS")]["peak_joint_speed_rad_s"]
    )
    assert (tmp_path / "singular_sweep.md").read_text().count("\n| 0") == 4
    assert (tmp_path / "singular_sweep.png").stat().st_size > 10_000
    # A rerun reproduces its files to their precision: nothing is written (no wall time in them).
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    assert sweep.main(argv) == 0
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()} == before
    assert "wall" not in (tmp_path / "singular_sweep.md").read_text() and "wall_time_s" not in doc
    # Other results need --force.
    with pytest.raises(SystemExit) as exc:
        sweep.main([*argv[:-2], "--ramp-time", "3"])
    assert exc.value.code == 2


@needs_path_args
@pytest.mark.slow  # a ramp-aware ceiling and its runs (about 10-30 s)
def test_the_ceiling_through_p_stops_at_p_and_keeps_the_cap() -> None:
    settings = sweep.SweepSettings(d_m=(0.0,), cases=("TO-3r",), duration_s=20.0, ramp_time_s=8.0, torque_cap_nm=0.725)
    out = sweep.run_case(settings, "TO-3r", 0.0)
    assert out["available"], out.get("reason")
    # From opposite P (start phase pi) P is half a lap away: the plan stops 1e-5 m of path before it.
    assert out["stops_at_p"] and out["planned_distance_m"] == pytest.approx(math.pi * 0.2 - 1e-5, rel=1e-9)
    assert out["distance_m"] == pytest.approx(out["planned_distance_m"], rel=2e-3)
    assert out["keeps_caps"] and out["peak_joint_torque_nm"] <= 0.725 * 1.002
    assert sweep.end_of(out) == "completed"


# The kinematic sweep's settings as singular_sweep.json holds them (the file predates --dynamics).
KINEMATIC_SETTINGS_KEYS = {
    "d_m",
    "cases",
    "duration_s",
    "ramp_time_s",
    "cs_rate_rad_s",
    "b_nm1",
    "b_nm3",
    "torque_cap_nm",
    "notes",
}


def _servo_row(d: float, case: str, removed_nm: float, saturated_s: float, error_m: float, end: str) -> dict:
    return {
        **_row(d, case, 1.0, end),
        "peak_joint_torque_gravity_removed_nm": removed_nm,
        "peak_tracking_error_m": error_m,
        "saturated_time_s": saturated_s,
        "physics_unstable": "physics_unstable" in end,
        "min_wrist_axis_distance_m": d,
        "duration_s": 60.0 if end == "completed" else 18.8,
    }


SERVO_ROWS = [
    _servo_row(0.003, "CS", 158.0, 0.15, 0.0187, "tracking_error_limit"),
    _servo_row(0.003, "NM-1", 0.25, 0.0, 0.00266, "completed"),
    _servo_row(0.0, "NM-1", 0.23, 0.0, 0.00264, "singular"),
    _servo_row(0.0, "CS", 1.0, 0.0, 0.003, "physics_unstable"),
]


def test_the_kinematic_document_is_the_one_before_the_servo_mode() -> None:
    kinematic = sweep.sweep_document(sweep.SweepSettings(d_m=(0.0,)), ROWS)
    assert (
        set(kinematic) == {"settings", "start_phase_rad", "runs"}
        and set(kinematic["settings"]) == KINEMATIC_SETTINGS_KEYS
    )
    servo = sweep.sweep_document(sweep.SweepSettings(d_m=(0.0,), dynamics="velocity_servo"), SERVO_ROWS)
    assert servo["settings"]["dynamics"] == "velocity_servo"
    assert servo["physics"]["drive_torque_limits_nm"] == [158.0, 158.0, 68.0, 17.0, 17.0, 17.0]
    assert sweep.OUTPUT_NAMES_BY_DYNAMICS["kinematic"] == (
        "singular_sweep.json",
        "singular_sweep.md",
        "singular_sweep.png",
    )
    assert set(sweep.OUTPUT_NAMES_BY_DYNAMICS["velocity_servo"]).isdisjoint(sweep.OUTPUT_NAMES)


def test_servo_table_reports_the_drives_and_the_summary_names_where_they_saturated() -> None:
    table = sweep.format_servo_table(SERVO_ROWS, cap_nm=0.5)
    # gravity-removed peak, its ratio to the cap, the tip's error in mm, saturated time, unstable.
    assert (
        "| 0.003 | CS | 1 | 2 | 158 | 316.00 | 0.5 | 18.7 | 0.15 | no | 0.003 | tracking_error_limit | 18.80 |" in table
    )
    assert "| 0 | CS | 1 | 2 | 1 | 2.00 | 0.5 | 3 | 0.00 | yes | 0 | physics_unstable | 18.80 |" in table
    summary = sweep.format_servo_summary(SERVO_ROWS, cap_nm=0.5)
    assert (
        "| CS | 0.003 (0.15) | 18.7 (0.003) | 2.00 to 316.00 | 0 | 0.003 (tracking_error_limit), 0 (physics_unstable) |"
        in summary
    )
    assert "| NM-1 | none | 2.66 (0.003) | 0.46 to 0.50 | none | 0 (singular) |" in summary
    assert sweep.end_of({"physics_unstable": True}) == "physics_unstable"


@needs_path_args
def test_tiny_servo_sweep_cs_saturates_near_p_and_nm_does_not(tmp_path) -> None:
    argv = ["--dynamics", "velocity_servo", "--out-dir", str(tmp_path), "--d", "0.003", "--cases", "CS,NM-1"]
    argv += ["--b-nm1", "8.0", "--cap", "0.725", "--duration", "20", "--ramp-time", "5"]
    assert sweep.main(argv) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(sweep.OUTPUT_NAMES_BY_DYNAMICS["velocity_servo"])
    runs = {r["case"]: r for r in json.loads((tmp_path / "singular_sweep_servo.json").read_text())["runs"]}
    cs, nm = runs["CS"], runs["NM-1"]
    # Measured: CS 3 mm from P asks S1 for 17 rad/s; its drive saturates at 158 N m for 0.15 s, the tip
    # falls 18.7 mm behind and the run ends on the 1 cm tracking-error bound. NM-1 keeps its drives
    # far from their limits and the tip within the servo's gravity lag (2.7 mm).
    assert cs["saturated_time_s"] > 0.0 and cs["peak_joint_torque_nm"] == pytest.approx(158.0)
    assert cs["end"] == "tracking_error_limit" and cs["peak_tracking_error_m"] > 0.01
    assert nm["saturated_time_s"] == 0.0 and nm["end"] == "completed" and nm["peak_tracking_error_m"] < 0.005
    assert nm["peak_joint_torque_gravity_removed_nm"] < 0.725 < cs["peak_joint_torque_gravity_removed_nm"]
    assert not cs["physics_unstable"] and not nm["physics_unstable"]
    md = (tmp_path / "singular_sweep_servo.md").read_text()
    assert md.count("\n| 0.003 |") == 2 and "| CS | 0.003 (0.15) |" in md
    # A rerun reproduces its files: nothing is written.
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    assert sweep.main(argv) == 0
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()} == before


@needs_path_args
def test_nm_through_p_stops_short_kinematically_and_ends_singular_under_the_servos() -> None:
    # Natural motion stops short of P in the kinematic mode (a critical point). Under the servos it reads
    # det J at the simulated pose, which the gravity lag keeps off P: the command stays positive as the
    # reference reaches P, and the reference's exact loop ends singular there (measured at 15.1 s).
    ends = {}
    for dynamics in sweep.DYNAMICS:
        settings = sweep.SweepSettings(b_nm1=20.0, duration_s=20.0, ramp_time_s=5.0, dynamics=dynamics)
        out = sweep.run_case(settings, "NM-1", 0.0)
        ends[dynamics] = (sweep.end_of(out), out["duration_s"], out["peak_joint_speed_rad_s"])
    assert ends["kinematic"][:2] == ("completed", pytest.approx(20.0))
    assert ends["velocity_servo"][0] == "singular" and 10.0 < ends["velocity_servo"][1] < 19.0
    # Its joint rates stay bounded all the same: as the kinematic run's.
    assert ends["velocity_servo"][2] == pytest.approx(ends["kinematic"][2], rel=0.05)
