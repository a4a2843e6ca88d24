"""nm-gym transfer: a shipped set run unchanged on another one-task benchmark, as score_policy runs each seed."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from nm_gym.benchmarks import MATCHED_TORQUE_ID, MATCHED_TORQUE_SERVO_ID, PATH_FAMILY_ID, WORKSPACE_ID
from nm_gym.errors import NmGymError
from nm_gym.evaluation import score_policy
from nm_gym.rollout import rollout
from nm_gym.train.agent import AGENTS_DIR, CalibratedAgentPolicy, TrimmedAgentPolicy, load_agent, torque_trim
from nm_gym.train.experiment import score_agent
from nm_gym.train.sensitivity import load_sensitivity
from nm_gym.train.transfer import format_summary, main, shipped_calibrations, shipped_transfers, transfer, transfer_file


@pytest.fixture(scope="module")
def servo_transfer() -> dict:
    return transfer("matched_torque", MATCHED_TORQUE_SERVO_ID, reps=200, progress=False)


def test_every_seed_runs_as_score_policy_runs_it(servo_transfer: dict) -> None:
    doc = servo_transfer
    assert doc["trained_on"] == MATCHED_TORQUE_ID and doc["env_id"] == MATCHED_TORQUE_SERVO_ID
    seeds = json.loads((AGENTS_DIR / "matched_torque" / "results.json").read_text())["rows"]
    assert [r["seed"] for r in doc["rows"]] == [r["seed"] for r in seeds]
    row = doc["rows"][0]
    report = score_policy(load_agent(AGENTS_DIR / "matched_torque" / row["agent"]).policy(), MATCHED_TORQUE_SERVO_ID)
    assert row["score"] == report.score and row["mean_distance_m"] == report.mean_distance_m
    assert doc["statistics"]["n_seeds"] == len(seeds) and doc["statistics"]["n_tasks"] == 1
    lo, hi = doc["statistics"]["score"]["ci"]
    assert lo <= doc["statistics"]["score"]["iqm"] <= hi


@pytest.mark.parametrize(
    ("set_name", "env_id", "needle"),
    [
        ("nope", MATCHED_TORQUE_SERVO_ID, "--set must be a shipped agent set"),
        ("matched_torque", MATCHED_TORQUE_ID, "was trained on"),
        ("matched_torque", PATH_FAMILY_ID, "one-task benchmarks"),
        ("family", MATCHED_TORQUE_SERVO_ID, "one-task benchmarks"),
        ("matched_torque", "nm_gym/Nope-v1", "--env must be a benchmark id"),
    ],
)
def test_bad_transfers_are_refused_by_name(set_name: str, env_id: str, needle: str) -> None:
    with pytest.raises(NmGymError, match=needle):
        transfer(set_name, env_id, reps=200, progress=False)


def test_the_command_writes_the_document_and_refuses_to_replace_another(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.json"
    args = ["--set", "matched_torque", "--env", MATCHED_TORQUE_SERVO_ID, "--out", str(out), "--reps", "200", "--no-progress"]
    assert main(args) == 0
    assert "unchanged" in capsys.readouterr().out and json.loads(out.read_text())["kind"] == "nm-gym transfer"
    before = out.read_text()
    assert main(args) == 0 and out.read_text() == before  # the same results: the file is left as it was
    doc = json.loads(before)
    doc["rows"][0]["score"] = 0.0
    out.write_text(json.dumps(doc))
    with pytest.raises(SystemExit) as exit_info:
        main(args)  # other results in the file: refused without --force
    assert exit_info.value.code == 2 and json.loads(out.read_text())["rows"][0]["score"] == 0.0


def test_the_shipped_transfer_is_what_the_command_computes(servo_transfer: dict) -> None:
    """The leaderboard's transfer row is reproducible: the shipped file holds this run's results."""
    path = transfer_file("matched_torque", MATCHED_TORQUE_SERVO_ID)
    shipped = shipped_transfers(MATCHED_TORQUE_SERVO_ID)
    assert path.is_file() and set(shipped) == {"matched_torque"}
    rows = shipped["matched_torque"]["rows"]
    # A learned policy feeds its running peaks back: its episodes move more across machines than a rule's (nm-gym sensitivity).
    assert [r["score"] for r in rows] == pytest.approx([r["score"] for r in servo_transfer["rows"]], rel=1e-6)


def test_a_calibrated_agent_runs_its_best_kept_probe_and_reaches_nearer_the_cap() -> None:
    """On a validation task: the calibrated episode is the probe of the trim it chose (bit for bit), kept the cap, and peaks nearer it."""
    agent_dir = AGENTS_DIR / "workspace" / "41"
    report = score_agent(agent_dir, WORKSPACE_ID, "workspace_validation", max_tasks=1, calibration_probes=3)
    plain = score_agent(agent_dir, WORKSPACE_ID, "workspace_validation", max_tasks=1)
    (task,), (before,) = report["tasks"], plain["tasks"]
    assert report["calibration_probe_episodes"] == 3 and task["trim"] > 1.0  # the agent left speed unused here
    assert task["end"] == before["end"] == "completed"
    assert before["peak_joint_torque_nm"] < task["peak_joint_torque_nm"] <= task["cap_nm"]
    assert task["distance_m"] > before["distance_m"]
    bench = gym.make(WORKSPACE_ID, task_set="workspace_validation")
    trimmed = TrimmedAgentPolicy(load_agent(agent_dir), task["trim"])
    assert rollout(bench, trimmed, seed=0, options={"task_index": 0}).metrics.distance_m == task["distance_m"]
    with pytest.raises(NmGymError, match="calibration probes"):
        CalibratedAgentPolicy(load_agent(agent_dir), 0)


def test_a_calibration_over_exponent_biases_runs_the_furthest_kept_probe_of_them() -> None:
    """Each bias gets the same trim probes as a calibration at that bias alone; the furthest kept run is the episode, bit for bit."""
    agent_dir = AGENTS_DIR / "workspace" / "41"
    single = score_agent(agent_dir, WORKSPACE_ID, "workspace_validation", max_tasks=1, calibration_probes=2)
    both = score_agent(
        agent_dir, WORKSPACE_ID, "workspace_validation", max_tasks=1, calibration_probes=2, exponent_biases=(0.0, 0.3)
    )
    (one,), (task,) = single["tasks"], both["tasks"]
    assert both["calibration_probe_episodes"] == 4 and "exponent_bias" not in one
    assert task["exponent_bias"] in (0.0, 0.3) and task["end"] == "completed"
    assert task["distance_m"] >= one["distance_m"]  # the bias 0's probes are the single calibration's
    if task["exponent_bias"] == 0.0:
        assert task["distance_m"] == one["distance_m"] and task["trim"] == one["trim"]
    bench = gym.make(WORKSPACE_ID, task_set="workspace_validation")
    replay = TrimmedAgentPolicy(load_agent(agent_dir), task["trim"], task["exponent_bias"])
    assert rollout(bench, replay, seed=0, options={"task_index": 0}).metrics.distance_m == task["distance_m"]
    agent = load_agent(agent_dir)  # p = 0.2: p + b must stay in [0, 1)
    for bad in ((0.0, 0.8), (0.0, -0.3), (0.0, 0.0), (), (0.0, float("nan"))):
        with pytest.raises(NmGymError, match="exponent biases"):
            CalibratedAgentPolicy(agent, 2, bad)
    with pytest.raises(NmGymError, match="calibration_probes"):
        agent.policy(0, (0.0, 0.3))


def test_the_calibrated_summary_counts_the_exponent_offsets_each_seed_chose() -> None:
    doc = json.loads(transfer_file("workspace", WORKSPACE_ID, task_set="workspace_test", calibrated=True).read_text())
    biases = doc["calibration_exponent_biases"]
    lines = [line for line in format_summary(doc).splitlines() if line.startswith("  seed ")]
    assert len(lines) == len(doc["rows"]) and "at each of the base's exponent offsets" in format_summary(doc)
    for line, row in zip(lines, doc["rows"], strict=True):
        counts = line.split("exponent offsets chosen (tasks) ")[1]
        chosen = [t["exponent_bias"] for t in row["tasks"]]
        assert counts == ", ".join(f"{b:g}: {chosen.count(b)}" for b in biases)
        assert sum(chosen.count(b) for b in biases) == row["n_tasks"]  # every task chose one of the offsets


def test_the_torque_trim_steps_up_by_the_square_root_and_down_by_the_ratio_of_the_worst_joint() -> None:
    assert torque_trim(np.array([4.0, 9.0, 1.0 + 3e-16])) == 1.0  # the worst joint's: sqrt(1) = 1
    assert torque_trim(np.array([4.0, 9.0])) == 2.0
    assert torque_trim(np.array([0.81, 4.0])) == 0.81  # over the target: the ratio, not its root 0.9


@given(
    exponent=st.floats(1.0, 2.0),
    trim=st.floats(0.05, 20.0),
    scale=st.floats(0.01, 100.0),
)
def test_a_torque_trim_step_never_overshoots_a_peak_that_grows_as_a_power_between_one_and_two(
    exponent: float, trim: float, scale: float
) -> None:
    """With a peak ``c t^a``, ``a`` in [1, 2] (a scripted rule's quadratic torque and slower growth), the next probe lands at or under the target."""
    target = 1.0
    peak = scale * trim**exponent
    stepped = trim * torque_trim(np.array([target / peak]))
    assert scale * stepped**exponent <= target * (1.0 + 1e-9)


@pytest.mark.parametrize(
    ("set_name", "env_id", "task_set", "needle"),
    [
        ("matched_torque", MATCHED_TORQUE_SERVO_ID, None, "--calibrate runs a family's set on its own tasks"),
        ("family", PATH_FAMILY_ID, "validation", "chosen on"),
    ],
)
def test_bad_calibrated_runs_are_refused_by_name(set_name: str, env_id: str, task_set: str | None, needle: str) -> None:
    with pytest.raises(NmGymError, match=needle):
        transfer(set_name, env_id, reps=200, task_set=task_set, calibration_probes=2, progress=False)


def test_shipped_calibrations_are_read_for_a_family_only_and_a_bad_file_is_named(tmp_path: Path) -> None:
    assert shipped_calibrations(MATCHED_TORQUE_ID) == {}
    shipped = tmp_path / "workspace"
    shipped.mkdir()
    (shipped / "results.json").write_text((AGENTS_DIR / "workspace" / "results.json").read_text())
    assert shipped_calibrations(WORKSPACE_ID, tmp_path) == {}  # nothing calibrated shipped
    bad = transfer_file("workspace", WORKSPACE_ID, tmp_path, task_set="workspace_test", calibrated=True)
    assert bad.name == "calibrated_PA10Workspace-v1_workspace_test.json"
    bad.write_text(json.dumps({"kind": "nm-gym transfer", "env_id": WORKSPACE_ID, "statistics": {}}))
    with pytest.raises(NmGymError, match=r"calibrated_PA10Workspace-v1_workspace_test\.json"):
        shipped_calibrations(WORKSPACE_ID, tmp_path)


@pytest.mark.parametrize("task_set", ["workspace_test", "workspace_hidden"])
def test_the_shipped_calibrated_runs_rerun_to_their_rows(task_set: str) -> None:
    """The default seed's calibrated run on a shipped set's first two tasks reruns to its rows: trims, distances, ends.

    Same machine and versions: exact; elsewhere within the set's measured sensitivity (a
    trim follows its probes' peaks, which move as a distance does), floored at the results'
    8 significant digits.
    """
    path = transfer_file("workspace", WORKSPACE_ID, task_set=task_set, calibrated=True)
    doc = json.loads(path.read_text())
    default = json.loads((AGENTS_DIR / "workspace" / "default.json").read_text())["seed"]
    (row,) = [r for r in doc["rows"] if r["seed"] == default]
    measured = load_sensitivity()
    group = (measured or {}).get("summary", {}).get(WORKSPACE_ID, {}).get("agents:workspace")
    tolerance = max(group["distance_rel_spread_max"] if group else 0.0, 1e-7)
    biases = tuple(doc.get("calibration_exponent_biases", [0.0]))
    report = score_agent(
        AGENTS_DIR / "workspace" / row["agent"], WORKSPACE_ID, task_set, max_tasks=2,
        calibration_probes=doc["calibration_probes"], exponent_biases=biases,
    )  # fmt: skip
    for task, expected in zip(report["tasks"], row["tasks"][:2], strict=True):
        assert task.get("exponent_bias") == expected.get("exponent_bias")  # the same bias chosen
        assert task["trim"] == pytest.approx(expected["trim"], rel=max(tolerance, 1e-7))
        assert task["distance_m"] == pytest.approx(expected["distance_m"], rel=tolerance)
        assert task["end"] == expected["end"]
