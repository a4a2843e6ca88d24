"""Tests of the reproduction's report side: output-path checks, the Pareto style table, the commands' CLIs.

The commands are called in-process through ``main(argv)`` with their computation
replaced by a function that fails the test, so ``--help`` and bad paths are shown to
exit before any run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nm_gym.baselines import evaluate, report, reproduce
from nm_gym.baselines import time_optimal as time_optimal_pkg
from nm_gym.outputs import check_output_dir, check_output_file
from nm_gym.baselines.plots import POINT_STYLES, ParetoPoint
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES
from nm_gym.baselines.time_optimal import command as time_optimal_command
from nm_gym.envs.circle_tracking import EPISODE_METRICS
from nm_gym.errors import NmGymError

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
    monkeypatch.setattr(time_optimal_command, "make_env", _no_run)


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
    "module", [reproduce, evaluate, time_optimal_pkg], ids=["reproduce", "evaluate", "time_optimal"]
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


def test_reproductions_pareto_takes_the_learned_point_of_the_same_physics_only(tmp_path: Path) -> None:
    figures = {"distance_m": 5.7, "peak_joint_speed_rad_s": 0.77, "peak_joint_torque_nm": 0.68, "name": "x", "setup": "matched-torque"}
    path = tmp_path / "learned.json"
    assert report.learned_point(tmp_path, {}) is None  # no learned.json
    path.write_text(json.dumps({"learned": figures, "env_kwargs": {"joint_torque_limits": 0.72, "w_work": 0.2}}))
    point = report.learned_point(tmp_path, {})
    assert point == ParetoPoint.styled("learned", figures)  # caps and reward weights are not physics
    assert report.learned_point(tmp_path, {"radius": 0.15}) is None  # the reproduction ran other physics
    path.write_text(json.dumps({"learned": {**figures, "setup": "tasks"}, "env_kwargs": {}}))
    assert report.learned_point(tmp_path, {}) is None  # a task-family agent's
    for text in ("{not json", json.dumps({"learned": {"distance_m": 1.0}, "env_kwargs": {}}), json.dumps({"env_kwargs": {}})):
        path.write_text(text)
        with pytest.warns(UserWarning, match="learned.json"):
            assert report.learned_point(tmp_path, {}) is None
