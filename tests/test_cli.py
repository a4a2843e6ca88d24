"""The ``nm-gym`` command: every command's ``--help`` and exit codes (the benchmark's smoke run: tests/test_benchmark.py)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

import nm_gym
from nm_gym import cli


def _run(argv: list[str]) -> int:
    """``cli.main(argv)``'s exit code, whether it returns it or a command exits (argparse's ``--help``)."""
    try:
        return cli.main(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_command_has_help(command: str, capsys, monkeypatch, tmp_path: Path) -> None:
    monkeypatch.chdir(tmp_path)  # a command that ignored --help would write here, not into the checkout
    monkeypatch.setattr(sys, "argv", ["nm-gym", command, "--help"])
    code = _run([command, "--help"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert out.lstrip().lower().startswith("usage:"), out[:500]
    assert list(tmp_path.iterdir()) == []


def test_command_table_modules_exist_and_have_main() -> None:
    import importlib

    for name, (module_name, extra, _) in cli.COMMANDS.items():
        assert extra is None or extra in nm_gym.EXTRAS, name
        module = importlib.import_module(module_name)
        assert callable(getattr(module, "main", None)), f"{module_name} has no main(argv)"


def test_top_level_help_lists_every_command(capsys) -> None:
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in cli.COMMANDS:
        assert re.search(rf"^  {re.escape(name)} ", out, flags=re.MULTILINE), name


@pytest.mark.parametrize("argv", [["no-such-command"], [], ["--no-such-option"]])
def test_unknown_or_missing_command_exits_2(argv: list[str], capsys) -> None:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "usage: nm-gym <command>" in err
    if argv:
        assert repr(argv[0]) in err


def test_version(capsys) -> None:
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"nm-gym {nm_gym.__version__}"


def test_console_script_and_python_m_agree() -> None:
    runs = [[sys.executable, "-m", "nm_gym.cli", "nope"]]
    script = Path(sys.executable).parent / "nm-gym"
    if script.exists():
        runs.append([str(script), "nope"])
    for argv in runs:
        proc = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, argv
        assert "unknown command 'nope'" in proc.stderr
