"""The experiment runner (nm_gym.train.experiment): both protocols end to end, rliable's statistics, atomic shipping, a pool that dies with the run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.stats

from nm_gym.benchmarks import MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.errors import NmGymError
from nm_gym.evaluation import score_policy
from nm_gym.train import experiment
from nm_gym.train.agent import load_agent
from nm_gym.train.experiment import (
    ExperimentSettings,
    cap_use,
    choose_checkpoint,
    default_seed,
    interval,
    parse_seeds,
    run_experiment,
    statistics,
)
from nm_gym.train.leaderboard import leaderboard

ARS_TINY = {"n_delta": 1, "n_top": 1, "total_timesteps": 4000, "checkpoint_freq": 3000}
PPO_TINY = {"n_envs": 2, "n_steps": 64, "batch_size": 64, "n_epochs": 2, "total_timesteps": 256, "checkpoint_freq": 128}


def test_the_checkpoint_is_chosen_feasible_first() -> None:
    curve = [
        {"timesteps": 100, "score": 0.9, "under_cap": 22},
        {"timesteps": 200, "score": 0.6, "under_cap": 24},
        {"timesteps": 300, "score": 0.6, "under_cap": 24},
        {"timesteps": 400, "score": 0.5, "under_cap": 24},
    ]
    assert choose_checkpoint(curve)["timesteps"] == 300  # the most tasks kept, then the score, then the later one
    with pytest.raises(NmGymError, match="no checkpoint"):
        choose_checkpoint([])


def test_the_default_seed_is_the_lower_median_of_the_criterion() -> None:
    rows = [{"seed": s, "selection": {"criterion": c}} for s, c in ((0, 0.5), (1, 0.7), (2, 0.6), (3, 0.9))]
    assert default_seed(rows) == 2  # ascending 0.5, 0.6, 0.7, 0.9: rank (4 - 1) // 2 = 1


def test_statistics_are_rlibles_iqm_with_stratified_bootstrap_intervals() -> None:
    rng = np.random.default_rng(0)
    scores = rng.uniform(0.3, 0.8, (8, 5))
    result = interval(scores, "iqm", 2000)
    assert result["iqm"] == pytest.approx(scipy.stats.trim_mean(scores.ravel(), 0.25))
    assert result["ci"][0] < result["iqm"] < result["ci"][1]
    assert interval(scores, "iqm", 2000) == result  # a fixed bootstrap seed: the same interval every run
    flat = interval(np.full((3, 1), 0.4), "mean", 2000)
    assert (
        flat["mean"] == pytest.approx(0.4) and flat["ci"] == [flat["mean"]] * 2
    )  # no spread: the interval is the point
    rows = [
        {
            "seed": s,
            "task_set": None,
            "mean_distance_m": 5.0 + s,
            "tasks": [{"index": 0, "score": 0.6 + 0.01 * s, "end": "completed"}],
        }
        for s in range(4)
    ]
    stats = statistics(rows, MATCHED_TORQUE_ID, 1000)
    refs = experiment.reference_scores(MATCHED_TORQUE_ID, None)[0]
    assert stats["vs_nm3"]["iqm"] == pytest.approx(
        scipy.stats.trim_mean([r["tasks"][0]["score"] / refs["nm3"] for r in rows], 0.25)
    )
    assert stats["under_cap_share"] == {"mean": 1.0, "ci": [1.0, 1.0]} and stats["n_seeds"] == 4


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("0-100000000", "2 to 64"),
        ("3-1", "increasing"),
        ("a", "look like"),
        ("-1", "look like"),
        ("0,,1", "look like"),
        ("1" * 12, "look like"),
    ],
)
def test_seeds_are_parsed_and_bounded_before_any_range_is_expanded(text: str, message: str) -> None:
    assert parse_seeds("0-3,8") == (0, 1, 2, 3, 8)
    start = time.perf_counter()
    with pytest.raises(NmGymError, match=message):
        parse_seeds(text)
    assert time.perf_counter() - start < 0.1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--algo", "ppo", "--config", "{not json"], "--config"),
        (["--algo", "ppo", "--config", '{"seed": 3}'], "seed"),
        (["--algo", "ppo", "--config", '{"env_id": "os:system"}'], "env_id"),
        (["--algo", "ppo", "--config", '{"total_timesteps": "1e6"}'], "total_timesteps"),
        (["--algo", "ppo", "--seeds", "0"], "seeds"),
        (["--algo", "ppo", "--workers", "0"], "workers"),
        (["--algo", "ppo", "--ship", "../escape"], "ship"),
        (["--algo", "ppo", "--max-tasks", "99"], "max_tasks"),
        (["--algo", "dqn"], "algo"),
    ],
)
def test_bad_arguments_exit_2_before_any_training(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        experiment.main([*argv, "--out", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_existing_outputs_are_refused_unless_forced(tmp_path: Path) -> None:
    (tmp_path / "out").mkdir()
    (tmp_path / "agents" / "taken").mkdir(parents=True)
    base = {"algo": "ars", "seeds": (0, 1), "config": {}, "agents_dir": str(tmp_path / "agents")}
    with pytest.raises(NmGymError, match="--out"):
        ExperimentSettings(**base, out=str(tmp_path / "out")).validate()
    with pytest.raises(NmGymError, match="--ship"):
        ExperimentSettings(**base, out=str(tmp_path / "new"), ship="taken").validate()
    ExperimentSettings(**base, out=str(tmp_path / "out"), ship="taken", force=True).validate()


def _run(tmp_path: Path, algo: str, config: dict[str, Any], **extra: Any) -> dict[str, Any]:
    settings = ExperimentSettings(
        algo=algo,
        seeds=(0, 1),
        config=config,
        out=str(tmp_path / f"{algo}_out"),
        reps=200,
        agents_dir=str(tmp_path / "agents"),
        command=f"nm-gym experiment --algo {algo} (test)",
        **extra,
    )
    return run_experiment(settings, progress=lambda line: None)


@pytest.mark.slow
def test_the_matched_torque_protocol_reports_each_final_model_and_ships_it(tmp_path: Path) -> None:
    doc = _run(tmp_path, "ars", ARS_TINY, ship="matched_torque")
    out, shipped = tmp_path / "ars_out", tmp_path / "agents" / "matched_torque"
    written = json.loads((out / "results.json").read_text())
    assert (
        written["provenance"]["versions"]["mujoco"]
        and written["precision_significant_digits"] == experiment.RESULTS_DIGITS
    )
    assert (out / "results.png").stat().st_size > 10_000
    for row in doc["rows"]:
        assert (
            row["agent"] == f"runs/seed_{row['seed']}" and row["reported_timesteps"] == row["curve"][-1]["timesteps"]
        )  # the final model
        assert row["curve"][0]["timesteps"] >= 3000  # a checkpoint, drawn as the curve, not chosen
        agent = load_agent(shipped / str(row["seed"]))
        report = score_policy(agent.policy(), MATCHED_TORQUE_ID)
        assert (
            report.tasks[0].distance_m == row["tasks"][0]["distance_m"]
        )  # the shipped agent is the reported one (same process: exact)
        assert (
            json.loads((shipped / str(row["seed"]) / "config.json").read_text())["runs_dir"] == "runs"
        )  # no machine path shipped
    assert load_agent(shipped).path.name == str(doc["default_seed"]["seed"])
    stats = doc["statistics"]
    assert (
        stats["score"]["ci"][0] <= stats["score"]["iqm"] <= stats["score"]["ci"][1] and stats["vs_strongest"]["rules"]
    )
    table = leaderboard([MATCHED_TORQUE_ID], agents_dir=tmp_path / "agents")
    assert "learned: ARS (train/agents/matched_torque)" in table and "nm-gym experiment --algo ars (test)" in table
    assert "learned rows: missing" not in table
    # Shipping is all or nothing: an existing set is refused, and replaced only with force.
    with pytest.raises(NmGymError, match="exists"):
        experiment.ship(doc, out, "matched_torque", False, tmp_path / "agents")
    before = sorted(p.name for p in shipped.iterdir())
    (out / "runs" / "seed_1" / "policy.pt").unlink()  # a file missing half way: the old set stays as it was
    with pytest.raises(FileNotFoundError):
        experiment.ship(doc, out, "matched_torque", True, tmp_path / "agents")
    assert sorted(p.name for p in shipped.iterdir()) == before and not list((tmp_path / "agents").glob(".*"))


@pytest.mark.slow
def test_the_family_protocol_chooses_on_validation_and_reports_test(tmp_path: Path) -> None:
    doc = _run(tmp_path, "ppo", PPO_TINY, max_tasks=1)
    assert doc["env_id"] == PATH_FAMILY_ID and doc["smoke_max_tasks"] == 1
    for row in doc["rows"]:
        assert row["task_set"] == "test" and row["n_tasks"] == 1
        assert [c["timesteps"] for c in row["curve"]] == [
            128,
            256,
        ]  # the checkpoint and the final model, scored on validation
        chosen = choose_checkpoint(row["curve"])
        assert (
            row["reported_timesteps"] == chosen["timesteps"] and row["selection"]["validation_score"] == chosen["score"]
        )
    assert doc["default_seed"]["seed"] in (0, 1) and doc["statistics"]["n_tasks"] == 1


_SLEEPER = """
import os, time
def sleeper(payload, seed):
    open(os.path.join(payload["dir"], f"{os.getpid()}.pid"), "w").close()
    time.sleep(120)
    return {"seed": seed}
"""


def test_a_terminated_run_leaves_no_worker_running(tmp_path: Path) -> None:
    """SIGTERM to a run stops its pool: no worker goes on with queued seeds."""
    (tmp_path / "sleeper_mod.py").write_text(_SLEEPER)
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]); import sleeper_mod; from nm_gym.train.pool import run_pool; "
        "run_pool(sleeper_mod.sleeper, {'dir': sys.argv[1]}, [0, 1, 2, 3], 2, lambda row: None)"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    parent = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], env=env)
    try:
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        workers = [int(p.stem) for p in tmp_path.glob("*.pid")]
        assert len(workers) == 2
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=30) != 0
    finally:
        if parent.poll() is None:
            parent.kill()

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(pid) for pid in workers)
    time.sleep(1.0)
    assert len(list(tmp_path.glob("*.pid"))) == 2  # no queued item started after the signal


def test_cap_use_is_the_median_peak_over_the_cap_of_the_tasks_that_kept_it() -> None:
    def task(peak: float, cap: float, end: str = "completed") -> dict:
        return {"peak_joint_torque_nm": peak, "cap_nm": cap, "end": end}

    assert cap_use({"tasks": [task(0.5, 1.0), task(0.9, 1.0), task(0.8, 2.0), task(2.0, 1.0, "joint_torque_limit")]}) == 0.5
    assert cap_use({"tasks": [task(2.0, 1.0, "joint_torque_limit")]}) is None
    assert cap_use({"tasks": [{"peak_joint_torque_nm": 0.5, "end": "completed"}]}) is None  # no cap recorded
