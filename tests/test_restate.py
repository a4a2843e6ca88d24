"""nm-gym restate: a results file's statistics recomputed from its rows against the shipped references."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from nm_gym.train.agent import AGENTS_DIR
from nm_gym.train.restate import main, restated

REPS = 200  # the files are restated at a small bootstrap here: the rows, not the CIs' width, are under test


def _copy(tmp_path: Path, name: str = "workspace") -> Path:
    path = tmp_path / "results.json"
    shutil.copy(AGENTS_DIR / name / "results.json", path)
    return path


def test_a_restated_file_restates_to_itself_and_keeps_its_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _copy(tmp_path)
    before = json.loads(path.read_text())
    assert main([str(path), "--reps", str(REPS)]) == 0
    after = json.loads(path.read_text())
    assert after["rows"] == before["rows"] and after["default_seed"] == before["default_seed"]  # nothing run, nothing chosen
    assert after["statistics"]["method"].count(f"{REPS} replications") == 1
    assert "restated" in capsys.readouterr().out
    assert main([str(path), "--reps", str(REPS), "--check"]) == 0
    assert json.loads(path.read_text()) == after
    # A file whose statistics are not its rows' is stale: --check says so (exit 1) and writes nothing.
    after["statistics"]["score"]["iqm"] += 0.1
    path.write_text(json.dumps(after))
    assert main([str(path), "--reps", str(REPS), "--check"]) == 1
    assert json.loads(path.read_text()) == after and "stale" in capsys.readouterr().out


def test_a_file_that_is_no_results_is_refused_by_name_and_nothing_is_written(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = _copy(tmp_path)
    text = good.read_text()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"kind": "nm-gym experiment", "env_id": "nm_gym/PA10CircleTracking-v1", "rows": [{}]}))
    with pytest.raises(SystemExit) as exc:
        main([str(good), str(bad), "--reps", str(REPS)])
    assert exc.value.code == 2 and "bad.json" in capsys.readouterr().err
    assert good.read_text() == text  # the good file, listed first, was not written either
    with pytest.raises(Exception, match="not the results"):
        restated([], "x.json", REPS)
