"""The singularity sweep command: settings, table, figure, and a tiny end-to-end run."""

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
    for argv in (["--d", "0.1,x"], ["--cases", "CS,YY"], ["--out-dir", str(tmp_path / "file")]):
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
