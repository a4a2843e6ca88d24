"""``nm-gym bench`` (nm_gym.benchmark): a tiny run of every row, the targets' ratios, the memory probe, --json, bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

pytest.importorskip("imageio")  # the bench extra (Gymnasium's MuJoCo envs)

import nm_gym
from nm_gym import benchmark, cli

_ROW = re.compile(
    r"^\| (?P<name>[^|]+?) \| (?P<n>\d+) \| (?P<rate>[\d,]+) \| (?P<us>[\d.]+) \| (?P<x>[\d.]+) \|$", re.MULTILINE
)


def _rows(out: str) -> dict[tuple[str, int], float]:
    return {(m["name"], int(m["n"])): float(m["rate"].replace(",", "")) for m in _ROW.finditer(out)}


def test_a_tiny_run_prints_every_row_and_the_targets_ratios(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out_file = tmp_path / "bench.json"
    argv = ["bench", "--steps", "8", "--rounds", "1", "--sizes", "1", "2", "--accelerators", "numpy", "--memory", "0", "--no-plugins"]
    assert cli.main([*argv, "--json", str(out_file)]) == 0
    out = capsys.readouterr().out
    rows = _rows(out)
    expected = [("PA10CircleTracking-v1", 1), ("Pusher-v5", 1), ("Reacher-v5", 1)]
    expected += [(f"{name}", n) for name in ("vector (numpy)", "Pusher-v5 sync", "Reacher-v5 sync") for n in (1, 2)]
    assert sorted(rows) == sorted(expected) and all(rate > 0 for rate in rows.values()), out
    assert "median of 1 rounds x 8 sub-env steps" in out
    assert "N = 64" not in out  # the targets' ratios are at N = 64, not measured here
    doc = json.loads(out_file.read_text())
    assert len(doc["rows"]) == len(expected) and doc["settings"]["sizes"] == [1, 2] and "provenance" in doc


def test_the_ratios_name_the_targets() -> None:
    rows = [
        benchmark.Row("PA10CircleTracking-v1", 1, 1000.0, 1000.0, 1.0),
        benchmark.Row("vector (numpy)", 64, 12000.0, 83.3, 12.0),
        benchmark.Row("Pusher-v5 sync", 64, 1500.0, 666.7, 1.5),
    ]
    assert benchmark.ratios(rows) == {
        "vector (numpy), N = 64 / single env": 12.0,
        "vector (numpy), N = 64 / Pusher-v5 sync, N = 64": 8.0,
    }


def test_a_registered_workload_is_timed_in_the_same_table(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The hook for the training step: a factory of a callable that does some work and returns its env steps."""
    monkeypatch.setattr(benchmark, "_WORKLOADS", {})
    calls = []

    def factory():
        def work() -> int:
            calls.append(1)
            sum(range(1000))
            return 5

        return work

    benchmark.register_workload("training step (test)", factory, num_envs=5)
    with pytest.raises(Exception, match="new non-empty name"):
        benchmark.register_workload("training step (test)", factory)
    assert (
        benchmark.main(["--steps", "10", "--rounds", "2", "--sizes", "1", "--accelerators", "numpy", "--memory", "0", "--no-plugins"])
        == 0
    )
    assert ("training step (test)", 5) in _rows(capsys.readouterr().out)
    assert len(calls) == 1 + 2 * 2  # the warm-up, then two calls (10 steps) per round


def test_the_memory_probe_reports_a_fresh_interpreter() -> None:
    probe = benchmark.memory_probe(4, "numpy")
    assert probe["num_envs"] == 4 and 0 < probe["imports_mb"] <= probe["peak_mb"] < 2000 and probe["first_step_s"] > 0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--steps", "0"], "--steps must lie in"),
        (["--rounds", "0"], "--rounds must lie in"),
        (["--rounds", "x"], "--rounds must be an integer"),
        (["--sizes", "0"], "--sizes must lie in"),
        (["--sizes", "100000"], "--sizes must lie in"),
        (["--sizes", *map(str, range(1, 11))], "at most 8 batch sizes"),
        (["--memory", "-1"], "--memory must lie in"),
        (["--accelerators", "cuda"], "invalid choice"),
        (["--json", "/proc/nope/bench.json"], "--json"),
    ],
)
def test_bad_input_exits_2_naming_the_option(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        benchmark.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_an_existing_json_file_is_refused_without_force(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_file = tmp_path / "bench.json"
    out_file.write_text("{}")
    with pytest.raises(SystemExit) as exc:
        benchmark.main(["--json", str(out_file)])  # refused before anything is measured
    assert exc.value.code == 2 and "--force" in capsys.readouterr().err and out_file.read_text() == "{}"


def test_the_training_rows_come_from_the_train_package_entry_point(monkeypatch: pytest.MonkeyPatch) -> None:
    """nm_gym.train adds the ARS recipe's training step to nm-gym bench through an entry point (the core names no higher layer)."""
    if nm_gym.missing_modules("train"):
        pytest.skip("the train extra is not installed")
    monkeypatch.setattr(benchmark, "_WORKLOADS", {})
    assert "ars-training" in benchmark.load_plugins()
    names = set(benchmark._WORKLOADS)
    assert {"ARS training, old (one env)", "ARS training, vector (numpy)"} <= names
    assert benchmark._WORKLOADS["ARS training, vector (numpy)"][0] == 16  # the recipe's 2 n_delta candidates
