"""Tests of the reproduction's report side: output-path checks, the results files, the Pareto style table, the commands' CLIs.

The commands are called in-process through ``main(argv)`` with their computation
replaced by a function that fails the test, so ``--help``, bad paths and bad sizes are
shown to exit before any run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from nm_gym.baselines import evaluate, nm_at_p, references, report, reproduce, search, singular_sweep
from nm_gym.baselines import time_optimal as time_optimal_pkg
from nm_gym.baselines.plots import POINT_STYLES, ParetoPoint
from nm_gym.baselines.results import DIGEST_KEY, ResultSet, figure_digest, png_text, round_keys
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES
from nm_gym.baselines.time_optimal import command as time_optimal_command
from nm_gym.envs.circle_tracking import EPISODE_METRICS
from nm_gym.errors import NmGymError
from nm_gym.outputs import check_output_dir, check_output_file, round_floats

REPO = Path(__file__).resolve().parents[1]


def _no_run(*args: object, **kwargs: object) -> None:
    raise AssertionError("the command computed something")


@pytest.fixture
def no_compute(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every command's computation fails the test if it is reached."""
    monkeypatch.setattr(reproduce, "run_reproduction", _no_run)
    monkeypatch.setattr(reproduce, "make_env", _no_run)
    monkeypatch.setattr(evaluate, "make_env", _no_run)
    monkeypatch.setattr(evaluate, "evaluate", _no_run)
    monkeypatch.setattr(time_optimal_command, "report", _no_run)
    monkeypatch.setattr(search, "run_search", _no_run)
    monkeypatch.setattr(singular_sweep, "resolve_settings", _no_run)
    monkeypatch.setattr(singular_sweep, "run_sweep", _no_run)
    monkeypatch.setattr(nm_at_p, "analyse_all", _no_run)


# -- output paths -------------------------------------------------------------------------------
def test_check_output_dir(tmp_path: Path) -> None:
    assert check_output_dir("--out", tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert check_output_dir("--out", tmp_path) == tmp_path
    a_file = tmp_path / "table1.json"
    a_file.write_text("{}")
    with pytest.raises(NmGymError, match=r"--out .*table1\.json.* not a directory"):
        check_output_dir("--out", a_file)
    with pytest.raises(NmGymError, match=r"--out .*table1\.json.*sub.*cannot be created"):
        check_output_dir("--out", a_file / "sub")
    for empty in ("", "  "):
        with pytest.raises(NmGymError, match="--out must name a directory"):
            check_output_dir("--out", empty)


def test_check_output_file(tmp_path: Path) -> None:
    assert check_output_file("--json", tmp_path / "a" / "b.json") == tmp_path / "a" / "b.json"
    with pytest.raises(NmGymError, match="is a directory"):
        check_output_file("--json", tmp_path)
    with pytest.raises(NmGymError, match="--json must name a file"):
        check_output_file("--json", "")
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    with pytest.raises(NmGymError, match="not a directory"):
        check_output_file("--json", blocker / "x.json")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_check_output_paths_reject_unwritable_directories(tmp_path: Path) -> None:
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(NmGymError, match="not writable"):
            check_output_dir("--out", locked / "results")
        with pytest.raises(NmGymError, match="not writable"):
            check_output_file("--json", locked / "x.json")
    finally:
        locked.chmod(0o700)


# -- the commands -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "module",
    [reproduce, evaluate, time_optimal_pkg, search, singular_sweep, nm_at_p, references],
    ids=["reproduce", "evaluate", "time_optimal", "search", "sweep", "nm_at_p", "references"],
)
def test_help_exits_0_without_computing(module, no_compute, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        module.main(["--help"])
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out


def _exit_code(module, argv: list[str]) -> int:
    with pytest.raises(SystemExit) as exc:
        module.main(argv)
    return int(exc.value.code)


def test_reproduce_rejects_bad_out_before_any_run(
    tmp_path: Path, no_compute, capsys: pytest.CaptureFixture[str]
) -> None:
    a_file = tmp_path / "table1.json"
    a_file.write_text("{}")
    for out in (str(a_file), str(a_file / "sub"), ""):
        assert _exit_code(reproduce, ["--out", out]) == 2, out
        err = capsys.readouterr().err
        assert "--out" in err and "Traceback" not in err
        if out:
            assert str(a_file) in err
    assert a_file.read_text() == "{}"


def test_evaluate_rejects_bad_json_before_any_run(
    tmp_path: Path, no_compute, capsys: pytest.CaptureFixture[str]
) -> None:
    for path in (str(tmp_path), ""):
        assert _exit_code(evaluate, ["--policy", "cs", "--rate", "0.2", "--json", path]) == 2
        assert "--json" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("module", "argv"),
    [
        (reproduce, ["--env-kwargs", '{"gravity": "false"}']),
        (evaluate, ["--policy", "cs", "--rate", "0.2", "--env-kwargs", '{"gravity": "false"}']),
        (time_optimal_pkg, ["--env-kwargs", '{"gravity": "false"}']),
        (time_optimal_pkg, ["--env-kwargs", '{"radiuss": 0.2}']),
    ],
)
def test_commands_reject_bad_env_kwargs(module, argv: list[str], tmp_path: Path, capsys) -> None:
    if module is reproduce:
        argv = [*argv, "--out", str(tmp_path / "out")]
    assert _exit_code(module, argv) == 2
    err = capsys.readouterr().err
    assert "error:" in err and ("gravity" in err or "radiuss" in err)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_time_optimal_runs_as_a_module() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "nm_gym.baselines.time_optimal", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: python -m nm_gym.baselines.time_optimal")
    assert "Warning" not in proc.stderr  # no runpy warning about __main__ imported twice


# -- the study, the table schema, the Pareto styles ---------------------------------------------
def test_case_keys_are_the_rule_and_the_episode_metrics() -> None:
    assert report.CASE_KEYS == ("rule", "rate_rad_s", "b", *EPISODE_METRICS)
    assert set(STUDY_CASE_MATCH) == set(STUDY_CASES) - {"CS-1"}


def test_pareto_point_styles() -> None:
    figures = {"distance_m": 4.2, "peak_joint_speed_rad_s": 0.46, "peak_joint_torque_nm": 0.75, "work_j": 9.0}
    for label, (marker, color) in POINT_STYLES.items():
        point = ParetoPoint.styled(label, figures)
        assert (point.label, point.marker, point.color) == (label, marker, color)
        assert (point.distance_m, point.peak_joint_speed_rad_s, point.peak_joint_torque_nm) == (4.2, 0.46, 0.75)
    assert {"CS-1", "NM-1", "NM-2", "NM-3", "TO-3", "learned"} <= set(POINT_STYLES)
    assert len({POINT_STYLES[k] for k in ("NM-1", "NM-2", "NM-3")}) == 3  # the NM cases are told apart
    with pytest.raises(NmGymError, match="label"):
        ParetoPoint.styled("PPO-7", figures)
    with pytest.raises(NmGymError, match="peak_joint_torque_nm"):
        ParetoPoint.styled("learned", {"distance_m": 1.0, "peak_joint_speed_rad_s": 0.5})
    # JSON round trip of a styled point, as pareto.json holds it.
    assert ParetoPoint(**json.loads(json.dumps(ParetoPoint.styled("TO-3", figures).to_dict()))).marker == "*"


@pytest.mark.parametrize(
    ("module", "argv", "needle"),
    [
        (reproduce, ["--sweep-points", "1000000000"], "sweep_points"),
        (reproduce, ["--sweep-points", "1"], "sweep_points"),
        (search, ["--budget", "1000000000"], "budget"),
        (search, ["--population", "100000", "--budget", "200000"], "population"),
        (search, ["--fourier", "100000"], "n_fourier"),
        (singular_sweep, ["--d", ",".join(["0.01"] * 51)], "--d"),
    ],
)
def test_sizes_are_bounded_and_refused_at_once(module, argv: list[str], needle: str, tmp_path: Path, no_compute, capsys) -> None:
    if module is not search:
        argv = [*argv, "--out-dir" if module is singular_sweep else "--out", str(tmp_path / "out")]
    assert _exit_code(module, argv) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("module", "option"), [(evaluate, "--json"), (search, "--out")])
def test_an_existing_output_file_is_replaced_only_with_force(module, option: str, tmp_path: Path, no_compute, capsys) -> None:
    existing = tmp_path / "out.json"
    existing.write_text("{}")
    argv = ["--policy", "cs", "--rate", "0.2"] if module is evaluate else []
    assert _exit_code(module, [*argv, option, str(existing)]) == 2
    assert "--force" in capsys.readouterr().err and existing.read_text() == "{}"


# -- the results files --------------------------------------------------------------------------
def test_a_json_result_is_written_once_and_a_change_is_refused_without_force(tmp_path: Path) -> None:
    doc = {"a": 1.234567890123, "nested": {"b": [2.0, 3.000000001]}}
    first = ResultSet(tmp_path)
    shown = first.json("r.json", doc, 7)
    assert shown == {"a": 1.234568, "nested": {"b": [2.0, 3.0]}, "precision_significant_digits": 7}
    assert first.changed() == [] and first.write() == [tmp_path / "r.json"]
    stamp = (tmp_path / "r.json").stat().st_mtime_ns
    # The same results at the precision (a last-digit wobble below it): nothing to change, nothing written.
    again = ResultSet(tmp_path)
    again.json("r.json", {**doc, "a": 1.2345678901}, 7)
    assert again.changed() == [] and again.write() == [] and (tmp_path / "r.json").stat().st_mtime_ns == stamp
    other = ResultSet(tmp_path)
    other.json("r.json", {**doc, "a": 1.5}, 7)
    assert other.changed() == [tmp_path / "r.json"]
    with pytest.raises(NmGymError, match=r"r\.json.*--force"):
        other.refuse_changes(force=False)
    other.refuse_changes(force=True)
    assert other.write() == [tmp_path / "r.json"] and json.loads((tmp_path / "r.json").read_text())["a"] == 1.5


def test_a_figure_carries_its_data_digest_and_no_software_entry_and_is_redrawn_only_when_its_data_changes(tmp_path: Path) -> None:
    drawn = []

    def draw(path: Path, metadata: dict) -> None:
        fig = Figure(figsize=(2, 2))
        fig.subplots().plot([0, 1], [0, 1])
        fig.savefig(path, format="png", metadata=metadata)
        drawn.append(path)

    data = {"x": np.linspace(0.0, 1.0, 50), "title": "t"}
    first = ResultSet(tmp_path)
    first.figure("f.png", data, draw)
    assert first.write() == [tmp_path / "f.png"] and len(drawn) == 1
    text = png_text(tmp_path / "f.png")
    assert "Software" not in text and text[DIGEST_KEY] == figure_digest(data)
    # A change far below what the figure resolves (1e-9 of the data's range) keeps the digest: not redrawn.
    again = ResultSet(tmp_path)
    again.figure("f.png", {**data, "x": data["x"] * (1 + 1e-9)}, draw)
    assert again.changed() == [] and again.write() == [] and len(drawn) == 1
    moved = ResultSet(tmp_path)
    moved.figure("f.png", {**data, "x": data["x"] * 1.01}, draw)
    assert moved.changed() == [tmp_path / "f.png"] and moved.write() == [tmp_path / "f.png"] and len(drawn) == 2
    # Values near zero in an array are compared at its range, not at their own digits.
    assert figure_digest({"y": [1.0, 1e-17]}) == figure_digest({"y": [1.0, -3e-17]})
    assert figure_digest({"y": [1.0, 0.5]}) != figure_digest({"y": [1.0, 0.51]})


def test_noisy_keys_are_rounded_coarser_wherever_they_are() -> None:
    doc = {"max_tracking_error_m": 1.0904253567987585e-07, "rows": [{"max_tracking_error_m": 3.1e-7 + 1e-15, "d": 1.23456789}]}
    out = round_keys(doc, {"max_tracking_error_m": 3})
    assert out == {"max_tracking_error_m": 1.09e-07, "rows": [{"max_tracking_error_m": 3.1e-07, "d": 1.23456789}]}


def test_the_markdown_table_is_rendered_from_the_rounded_document() -> None:
    metrics = {k: 1.0 for k in EPISODE_METRICS} | {"peak_joint_speed_joint": "S1", "peak_joint_torque_joint": "S2"}
    cases = {
        "CS-1": {"rule": "cs", "rate_rad_s": 0.279, "b": None, **metrics},
        **{name: {"rule": "nm", "rate_rad_s": None, "b": 2.0, **metrics, "distance_m": 1.00149996} for name in ("NM-1", "NM-2", "NM-3")},
    }
    table = {
        "cases": cases,
        "ratios": {"x": {"ours": 1.0, "study": 2.0}},
        "calibration": {"NM-1": {"match": "distance", "target": 1.0, "achieved": 1.0, "relative_error": 1e-7, "n_runs": 3}},
        "env_kwargs": {},
    }
    text = report.format_table(table)
    assert "| NM-3 | qdot* = b det J, peak-torque as CS-1 | 2.000 | 2.33 | 1.001 |" in text
    assert "Beyond the study" not in text and "Environment: defaults" in text
    # Rendered from the rounded document the same distance shows its rounding: 1.00149996 -> 1.0015 (7 digits) -> 1.002.
    shown = report.format_table(round_floats(table, report.TABLE1_DIGITS))
    assert "| NM-3 | qdot* = b det J, peak-torque as CS-1 | 2.000 | 2.33 | 1.002 |" in shown
