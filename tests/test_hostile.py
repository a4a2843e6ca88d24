"""Hostile command lines: every ``nm-gym`` command refuses bad input with exit 2, a message naming the value, no traceback, no file left behind, fast.

Each case runs the command in-process (``nm_gym.cli.main``) from an empty working
directory. A refusal must come before any work: within :data:`REFUSAL_BUDGET_S` (the
checks run before any episode; the budget is generous for a busy CI machine, a refusal
takes milliseconds), and leaving the directory empty (no run directory, no half-written
results). Every command of :data:`nm_gym.cli.COMMANDS` must have cases here.
"""

from __future__ import annotations

import importlib
import json
import time
from pathlib import Path

import pytest

import nm_gym
from nm_gym import cli

REFUSAL_BUDGET_S = 5.0
DEEP_JSON = "[" * 100_000
HUGE = str(10**12)

# command -> [(argv, a text the message must contain)]. "{tmp}" is the case's working directory.
CASES: dict[str, list[tuple[list[str], str]]] = {
    "score": [
        (["--policy", "nm4"], "nm4"),
        (["--policy", "nm3", "--env", "nm_gym/PA10CircleTracking-v1"], "PA10CircleTracking-v1"),
        (["--policy", "nm3", "--env", "module:Env"], "module:Env"),
        (["--policy", "nm3", "--task-set", "test"], "task_set"),
        (["--policy", "nm3", "--env", nm_gym.PATH_FAMILY_ID, "--task-set", "workspace_test"], "workspace_test"),
        (["--policy", "search", "--env", nm_gym.PATH_FAMILY_ID], "search"),
        (["--policy", "nm3", "--json", "/proc/no/such.json"], "/proc/no/such.json"),
        (["--policy", "nm3", "--json", "{tmp}"], "is a directory"),
        (["--policy"], "--policy"),
        (["--policy", "nm3", "--bogus"], "--bogus"),
    ],
    "soak": [
        (["--episodes", "-3"], "-3"),
        (["--episodes", HUGE], HUGE),
        (["--episodes", "1.5"], "1.5"),
        (["--seed", "-1"], "-1"),
        (["--seed", str(2**40)], str(2**40)),
        (["--out", "/proc/no/such.json"], "/proc/no/such.json"),
    ],
    "reproduce": [
        (["--out", "/proc/no/such"], "/proc/no/such"),
        (["--sweep-points", HUGE], HUGE),
        (["--sweep-points", "0"], "0"),
        (["--env-kwargs", DEEP_JSON], "not valid JSON"),
        (["--env-kwargs", '{"radius": 1e20}'], "1e+20"),
        (["--env-kwargs", '{"no_such": 1}'], "no_such"),
    ],
    "references": [
        (["--out", "/proc/no/such"], "/proc/no/such"),
        (["--out", "{tmp}/r", "--jobs", "0"], "--jobs"),
        (["--out", "{tmp}/r", "--search-budget", HUGE], HUGE),
        (["--out", "{tmp}/r", "--search-budget", "lots"], "'lots'"),
        (["--out", "{tmp}/r", "--servo", "--workspace"], "--workspace"),
    ],
    "evaluate": [
        (["--policy", "nm", "--b", "nan"], "nan"),
        (["--policy", "nm", "--b", "-1"], "-1"),
        (["--policy", "nmp", "--k", "1", "--p", "2"], "2"),
        (["--policy", "cs", "--rate", "1e300"], "1e+300"),
        (["--policy", "cs", "--rate", "0.279", "--env-kwargs", '{"duration": -5}'], "-5"),
        (["--policy", "search", "--search-file", "{tmp}/none.json"], "none.json"),
        (["--policy", "nm", "--json", "/proc/no/such.json"], "/proc/no/such.json"),
    ],
    "search": [
        (["--budget", HUGE], HUGE),
        (["--budget", "-1"], "-1"),
        (["--seed", "-1"], "-1"),
        (["--fourier", "1000"], "1000"),
        (["--cap", "-0.5"], "-0.5"),
        (["--out", "/proc/no/such.json"], "/proc/no/such.json"),
    ],
    "time-optimal": [
        (["--env-kwargs", DEEP_JSON], "not valid JSON"),
        (["--env-kwargs", '{"radius": "big"}'], "big"),
        (["--env-kwargs", "[1, 2]"], "[1, 2]"),
    ],
    "sweep": [
        (["--d", "0.1,-0.2"], "-0.2"),
        (["--d", ",".join(["0.01"] * 1000)], "--d"),
        (["--cases", "CS,XX"], "XX"),
        (["--duration", "1e12"], "1000000000000.0"),
        (["--out-dir", "/proc/no/such"], "/proc/no/such"),
    ],
    "nm-at-p": [
        (["--b", "inf"], "inf"),
        (["--duration", "-1"], "-1"),
        (["--out", "/proc/no/such"], "/proc/no/such"),
    ],
    "bench": [
        (["--steps", HUGE], HUGE),
        (["--sizes", "0"], "0"),
        (["--sizes", "100000"], "100000"),
        (["--rounds", "-2"], "-2"),
        (["--json", "/proc/no/such.json"], "/proc/no/such.json"),
    ],
    "train": [
        (["--algo", "dqn"], "dqn"),
        (["--algo", "ars", "--seed", "-1"], "-1"),
        (["--algo", "ars", "--seed", "3.5"], "3.5"),
        (["--algo", "ars", "--total-timesteps", HUGE], HUGE),
        (["--algo", "ars", "--run-name", "../../x"], "../../x"),
        (["--algo", "ars", "--drop-obs-fields", '"det_j_scaled"'], "det_j_scaled"),
        (["--algo", "ars", "--tensorboard", "maybe"], "maybe"),
        (["--algo", "ppo", "--ramp-floor", "1.5"], "ramp_floor"),
        (["--algo", "ppo", "--ramp-floor", "nan"], "ramp_floor"),
        (["--algo", "ppo", "--exponent-offset-max", "0.9"], "exponent_offset_max"),  # p 0.2 + 0.9 >= 1
        (["--algo", "ppo", "--exponent-offset-min", "0.1"], "exponent_offset_min"),
        (["--algo", "ars", "--exponent-offset-max", "0.3"], "nm_power_p"),  # NM-p*'s p is the references'
        (["--algo", "ars", "--runs-dir", "/proc/no/such"], "/proc/no/such"),
        (["--resume"], "--resume"),
        (["--resume", "{tmp}/no_run"], "no_run"),
    ],
    "experiment": [
        (["--algo", "ars", "--seeds", "0-100000000"], "0-100000000"),
        (["--algo", "ars", "--seeds", "-1"], "-1"),
        (["--algo", "ars", "--seeds", "3,3"], "3"),
        (["--algo", "ars", "--config", DEEP_JSON], "--config"),
        (["--algo", "ars", "--config", '{"use_sde": "false"}'], "use_sde"),
        (["--algo", "ars", "--config", "@{tmp}/none.json"], "none.json"),
        (["--algo", "ars", "--seeds", "0-1", "--workers", "0"], "workers must be"),
        (["--algo", "ars", "--seeds", "0-1", "--out", "/proc/no/such"], "/proc/no/such"),
        (["--algo", "ars", "--seeds", "0-1", "--ship", "../x"], "../x"),
    ],
    "leaderboard": [
        (["--env", "nm_gym/PA10CircleTracking-v1"], "PA10CircleTracking-v1"),
        (["--bogus"], "--bogus"),
    ],
    "sensitivity": [
        (["--out", "{tmp}/s.json", "--k", "0"], "k must be"),
        (["--out", "{tmp}/s.json", "--k", HUGE], HUGE),
        (["--out", "{tmp}/s.json", "--noise-deg", "-1"], "-1"),
        (["--out", "{tmp}/s.json", "--noise-deg", "nan"], "nan"),
        (["--out", "{tmp}/s.json", "--workers", "0"], "workers must be"),
        (["--out", "/proc/no/such.json"], "/proc/no/such.json"),
        (["--out", "{tmp}/s.json", "--env", "nm_gym/PA10CircleTracking-v1"], "PA10CircleTracking-v1"),
        (["--out", "{tmp}/s.json", "--update"], "s.json"),
    ],
    "modes": [
        (["--out", "/proc/no/such"], "/proc/no/such"),
        (["--bogus"], "--bogus"),
    ],
    "restate": [
        (["{tmp}/none.json"], "none.json"),
        (["/proc/version"], "/proc/version"),
        (["/proc/version", "--reps", "0"], "--reps"),
    ],
    "transfer": [
        (["--set", "nope", "--env", "nm_gym/PA10MatchedTorqueServo-v1", "--out", "{tmp}/t.json"], "nope"),
        (["--set", "matched_torque", "--env", "nm_gym/PA10CircleTracking-v1"], "PA10CircleTracking-v1"),
        (["--set", "matched_torque", "--env", "nm_gym/PA10MatchedTorque-v1", "--out", "{tmp}/t.json"], "was trained on"),
        (["--set", "matched_torque", "--env", "nm_gym/PA10MatchedTorqueServo-v1", "--out", "/proc/no/such.json"], "/proc/no/such.json"),
        (["--set", "matched_torque", "--env", "nm_gym/PA10MatchedTorqueServo-v1", "--reps", "0"], "--reps"),
        (["--set", "family", "--env", nm_gym.PATH_FAMILY_ID, "--task-set", "test", "--out", "{tmp}/t.json"], "'test'"),
        (["--set", "family", "--env", nm_gym.PATH_FAMILY_ID, "--task-set", "workspace_hidden", "--out", "{tmp}/t.json"], "workspace_hidden"),
        (["--set", "matched_torque", "--env", "nm_gym/PA10MatchedTorqueServo-v1", "--task-set", "test", "--out", "{tmp}/t.json"], "--task-set"),
        (["--set", "workspace", "--env", nm_gym.WORKSPACE_ID, "--calibrate", "11", "--out", "{tmp}/t.json"], "--calibrate"),
        (["--set", "workspace", "--env", nm_gym.WORKSPACE_ID, "--calibrate", "2", "--calibrate-exponents", "0,abc"], "0,abc"),
        (["--set", "workspace", "--env", nm_gym.WORKSPACE_ID, "--calibrate", "2", "--calibrate-exponents", "0,nan"], "0,nan"),
        (["--set", "workspace", "--env", nm_gym.WORKSPACE_ID, "--calibrate-exponents", "0,0.3", "--out", "{tmp}/t.json"], "needs --calibrate"),
        (["--set", "workspace", "--env", nm_gym.WORKSPACE_ID, "--calibrate", "2", "--calibrate-exponents", "0,0.9", "--out", "{tmp}/t.json"], "exponent biases"),
        (["--set", "workspace", "--env", nm_gym.WORKSPACE_ID, "--calibrate", "x", "--out", "{tmp}/t.json"], "'x'"),
        (["--set", "matched_torque", "--env", "nm_gym/PA10MatchedTorqueServo-v1", "--calibrate", "2", "--out", "{tmp}/t.json"], "--calibrate"),
        (["--set", "workspace", "--env", nm_gym.WORKSPACE_ID, "--calibrate", "2", "--task-set", "workspace_validation", "--out", "{tmp}/t.json"], "chosen on"),
    ],
}


def _run(command: str, argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        code = cli.main([command, *argv])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    return code, capsys.readouterr().err


def _installed(command: str) -> bool:
    extra = cli.COMMANDS[command][1]
    return extra is None or not nm_gym.missing_modules(extra)


def test_every_command_has_hostile_cases() -> None:
    assert set(CASES) == set(cli.COMMANDS), sorted(set(cli.COMMANDS) ^ set(CASES))


@pytest.mark.parametrize(("command", "argv", "needle"), [(c, a, n) for c, cases in CASES.items() for a, n in cases])
def test_hostile_arguments_are_refused_cleanly(
    command: str, argv: list[str], needle: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    if not _installed(command):
        pytest.skip(f"{command} needs the {cli.COMMANDS[command][1]} extra")
    monkeypatch.chdir(tmp_path)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    importlib.import_module(cli.COMMANDS[command][0])  # the budget is the refusal's, not the first import's (torch)
    start = time.perf_counter()
    code, err = _run(command, argv, capsys)
    elapsed = time.perf_counter() - start
    assert code == 2, err
    # The message itself (argparse's "error: ..." line, not the usage above it) names the value.
    message = err.rsplit("error: ", 1)[-1]
    assert needle.replace("{tmp}", str(tmp_path)) in message, err
    assert "Traceback" not in err
    assert elapsed < REFUSAL_BUDGET_S, f"refused after {elapsed:.1f} s"
    assert list(tmp_path.iterdir()) == [], "a refused command left files behind"


def test_an_existing_output_is_kept_without_force(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "counts.json"
    out.write_text(json.dumps({"mine": 1}))
    code, err = _run("soak", ["--episodes", "1", "--no-progress", "--out", str(out)], capsys)
    assert code == 2 and "--force" in err and json.loads(out.read_text()) == {"mine": 1}


def test_the_command_modules_import_without_side_effects(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Importing a command writes nothing (a command acts only in main)."""
    monkeypatch.chdir(tmp_path)
    for command, (module, _, _) in cli.COMMANDS.items():
        if _installed(command):
            importlib.import_module(module)
    assert list(tmp_path.iterdir()) == []
