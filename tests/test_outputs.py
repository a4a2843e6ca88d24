"""Output paths and results files: checked before work, never overwritten silently, written atomically, no churn."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from nm_gym.errors import NmGymError
from nm_gym.outputs import (
    atomic_write_text,
    check_output_dir,
    check_output_file,
    provenance,
    refuse_existing,
    round_floats,
    write_results,
)


def test_output_checks_name_the_option_and_the_reason(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(NmGymError, match="--out must name a file"):
        check_output_file("--out", "  ")
    with pytest.raises(NmGymError, match="is a directory"):
        check_output_file("--out", tmp_path)
    with pytest.raises(NmGymError, match="is not a directory"):
        check_output_file("--out", tmp_path / "file" / "below.json")
    with pytest.raises(NmGymError, match="exists and is not a directory"):
        check_output_dir("--dir", tmp_path / "file")
    with pytest.raises(NmGymError, match="cannot be written"):
        check_output_file("--out", "/proc/no_such_dir/out.json")  # os.access says yes to root here
    assert check_output_file("--out", tmp_path / "new" / "deeper" / "out.json") == tmp_path / "new" / "deeper" / "out.json"
    assert not (tmp_path / "new").exists()  # a check creates nothing


def test_existing_outputs_need_force(tmp_path: Path) -> None:
    target = tmp_path / "results.json"
    refuse_existing("--out", target, force=False)  # absent: fine
    target.write_text("{}")
    with pytest.raises(NmGymError, match="pass --force"):
        refuse_existing("--out", target, force=False)
    refuse_existing("--out", target, force=True)


def test_atomic_write_leaves_the_old_file_when_interrupted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "a.json"
    atomic_write_text(target, "old")

    def fail(*args: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(target, "new")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_an_atomic_write_has_the_mode_open_would_give(tmp_path: Path) -> None:
    """mkstemp's private 0600 is not kept: a results file is readable as the umask allows."""
    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.json", "{}")
        os.umask(0o077)
        atomic_write_text(tmp_path / "b.json", "{}")
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o600


def test_round_floats_walks_containers_and_keeps_special_values() -> None:
    doc = {"a": 0.123456789123, "b": [1.0000000001, {"c": 2}], "d": float("inf"), "e": 0.0, "f": "text", "g": True}
    assert round_floats(doc, 6) == {"a": 0.123457, "b": [1.0, {"c": 2}], "d": float("inf"), "e": 0.0, "f": "text", "g": True}


def test_results_that_reproduce_leave_the_file_untouched(tmp_path: Path) -> None:
    target = tmp_path / "r.json"
    assert write_results(target, {"x": 0.7251245405335762, "n": 3}, 10)
    first = target.read_text()
    doc = json.loads(first)
    assert doc["x"] == 0.7251245405 and doc["precision_significant_digits"] == 10 and doc["provenance"] == provenance()
    # Another machine: the same result to 1e-13 relative, another CPU: nothing is written.
    assert not write_results(target, {"x": 0.7251245405337641, "n": 3, "provenance": {"cpu": "elsewhere"}}, 10)
    assert target.read_text() == first
    assert write_results(target, {"x": 0.7252, "n": 3}, 10)  # a real change is written
    assert json.loads(target.read_text())["x"] == 0.7252


def test_provenance_names_the_versions_and_the_cpu() -> None:
    info = provenance()
    assert info["cpu"] and info["python"]
    assert {"mujoco", "numpy", "gymnasium", "stable-baselines3", "torch"} <= set(info["versions"])
    assert info["versions"]["mujoco"] is not None
