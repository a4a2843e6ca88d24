"""Training (nm_gym.train.core): every algorithm trains and writes its run; --resume restores every learner state, the multiplier too."""

from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from nm_gym.benchmarks import PATH_FAMILY_ID
from nm_gym.errors import NmGymError
from nm_gym.train import core
from nm_gym.train.agent import load_agent
from nm_gym.train.config import make_config
from nm_gym.train.core import read_state, resume, train

# PPO-Lagrangian on the matched-torque task, small: 2 envs x 600 steps per rollout, so each env ends a 1200-step episode every 2 rollouts.
PPO_SMALL = {
    "env_id": "nm_gym/PA10MatchedTorque-v1",
    "nm_power_p": None,
    "n_envs": 2,
    "n_steps": 600,
    "batch_size": 200,
    "n_epochs": 1,
}


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory: pytest.TempPathFactory) -> core.RunResult:
    runs = tmp_path_factory.mktemp("runs")
    return train(
        make_config(
            "ppo",
            {**PPO_SMALL, "total_timesteps": 4800, "checkpoint_freq": 2400, "runs_dir": str(runs), "run_name": "ppo"},
        )
    )


def test_a_run_writes_its_agent_learner_state_checkpoints_and_logs(ppo_run: core.RunResult) -> None:
    run = ppo_run.run_dir
    assert ppo_run.timesteps == 4800
    for name in (
        "config.json",
        "policy.pt",
        "obs_stats.npz",
        "learner.pt",
        "learner.json",
        "lagrangian.json",
        "summary.json",
        "monitor/0.monitor.csv",
    ):
        assert (run / name).is_file(), name
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["2400"]  # the rollout boundary past 2400 steps
    config = json.loads((run / "config.json").read_text())
    assert config["nm_power_p"] is not None and config["nm_power_k"] is not None  # the base's numbers written in
    assert config["vec_env"] == "native" and config["accelerator"] in (
        "numpy",
        "numba",
    )  # the path that ran, written in
    assert (run / "monitor" / "1.monitor.csv").is_file()  # one record file per row of the vector env
    learner = json.loads((run / "learner.json").read_text())
    log = json.loads((run / "lagrangian.json").read_text())
    assert learner["num_timesteps"] == 4800 and learner["multiplier"]["value"] == log[-1]["multiplier"]
    assert any(entry["episodes"] for entry in log)  # the multiplier was updated from finished episodes
    load_agent(run / "checkpoints" / "2400")  # a checkpoint is an agent


@pytest.mark.parametrize("algo", ["sac", "ars"])
def test_every_algorithm_trains_and_its_final_model_loads(algo: str, tmp_path: Path) -> None:
    fields = {
        "sac": {
            "env_id": "nm_gym/PA10MatchedTorque-v1",
            "nm_power_p": None,
            "learning_starts": 100,
            "total_timesteps": 300,
            "checkpoint_freq": 200,
        },
        "ars": {"n_delta": 1, "n_top": 1, "total_timesteps": 1, "checkpoint_freq": 0},
    }[algo]
    result = train(make_config(algo, {**fields, "runs_dir": str(tmp_path)}))
    agent = load_agent(result.run_dir)
    assert agent.config.algo == algo and result.timesteps >= 300
    if algo == "sac":
        state = read_state(next((result.run_dir / "checkpoints").iterdir()))
        assert state.replay is not None and int(state.replay["pos"]) > 0  # the replay buffer is part of the state
        resumed = resume(result.run_dir, {"total_timesteps": 400, "runs_dir": str(tmp_path)})
        assert resumed.timesteps == 400 and resumed.model.replay_buffer.size() > 300


def test_a_killed_run_resumes_with_every_learner_state_the_multiplier_too(tmp_path: Path) -> None:
    """Kill a PPO-Lagrangian run after its first checkpoint, resume it: the same lambda, optimiser, statistics and step count."""
    argv = ["--algo", "ppo", *[f"--{k.replace('_', '-')}={'none' if v is None else v}" for k, v in PPO_SMALL.items()],
            "--total-timesteps=1000000", "--checkpoint-freq=2400", f"--runs-dir={tmp_path}", "--run-name=killed"]  # fmt: skip
    proc = subprocess.Popen(
        [sys.executable, "-m", "nm_gym.train.core", *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    checkpoint = tmp_path / "killed" / "checkpoints" / "2400"
    try:
        deadline = time.monotonic() + 120
        while not (checkpoint / "learner.json").is_file() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert (checkpoint / "learner.json").is_file(), (
            proc.stderr.read().decode() if proc.poll() is not None else "no checkpoint in 120 s"
        )
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    saved = read_state(checkpoint)
    lam = saved.learner["multiplier"]["value"]
    assert lam != 2.0  # the multiplier moved from its initial value before the kill
    result = resume(checkpoint, {"total_timesteps": 3600, "runs_dir": str(tmp_path)})
    model = result.model
    log = json.loads((result.run_dir / "lagrangian.json").read_text())
    history = saved.learner["lagrangian_log"]
    assert log[: len(history)] == history  # the log carries on
    first = log[len(history)]
    expected = lam if not first["episodes"] else min(max(lam + 10.0 * (first["mean_episode_cost"] - 0.02), 0.0), 50.0)
    assert first["multiplier"] == pytest.approx(
        expected, rel=1e-12
    )  # the first update started from the checkpoint's lambda, not 2.0
    assert model.num_timesteps == 3600 and json.loads((result.run_dir / "summary.json").read_text())[
        "resumed_from"
    ] == str(checkpoint)
    # The restored parts, checked in a model built from the checkpoint alone (the resumed run has moved on since).
    fresh = core._setup(saved.config.replace(runs_dir=str(tmp_path), run_name="restored"))
    core.restore(fresh[1], fresh[2], saved)
    for key, value in fresh[1].policy.state_dict().items():
        torch.testing.assert_close(value, saved.policy[key])
    assert (
        fresh[1].policy.optimizer.state_dict()["state"].keys() == saved.optimizers["policy.optimizer"]["state"].keys()
    )
    np.testing.assert_array_equal(fresh[2].obs_rms.mean, saved.obs_stats.mean)
    assert fresh[1].num_timesteps == 2400


def test_resume_refuses_another_recipe_a_reached_target_and_crafted_files(
    ppo_run: core.RunResult, tmp_path: Path
) -> None:
    checkpoint = ppo_run.run_dir / "checkpoints" / "2400"
    for overrides, name in (
        ({"cost_cap_fraction": 0.5, "total_timesteps": 9600}, "cost_cap_fraction"),
        ({"total_timesteps": 2400}, "total_timesteps"),
    ):
        with pytest.raises(NmGymError, match=name):
            resume(checkpoint, {**overrides, "runs_dir": str(tmp_path / "runs")})
    marker = tmp_path / "payload_ran"

    class Payload:
        def __reduce__(self) -> tuple[object, tuple[str, str]]:
            return open, (str(marker), "w")

    for name in ("obs_stats.npz", "learner.pt", "learner.json"):
        crafted = tmp_path / f"crafted_{name}"
        shutil.copytree(checkpoint, crafted)
        if name == "obs_stats.npz":
            with (crafted / name).open("wb") as f:
                np.savez(f, mean=np.array([Payload()], dtype=object))
        elif name == "learner.pt":
            buffer = io.BytesIO()
            torch.save({"optimizers": Payload(), "variables": {}}, buffer)
            (crafted / name).write_bytes(buffer.getvalue())
        else:
            (crafted / name).write_text(json.dumps({"format": 1, "algo": "ppo", "num_timesteps": "2400"}))
        with pytest.raises(NmGymError, match=name):
            resume(crafted, {"total_timesteps": 9600, "runs_dir": str(tmp_path / "runs")})
        with pytest.raises(SystemExit) as exit_info:
            core.main(["--resume", str(crafted), "--total-timesteps", "9600", "--runs-dir", str(tmp_path / "runs")])
        assert exit_info.value.code == 2
    assert not marker.exists() and not (tmp_path / "runs").exists()  # nothing ran, no run directory was made
    (tmp_path / "model.zip").write_bytes(b"PK")
    with pytest.raises(NmGymError, match="checkpoint directory"):
        resume(tmp_path / "model.zip", {})


def test_a_named_run_directory_is_never_overwritten(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    with pytest.raises(NmGymError, match="exists"):
        train(make_config("ars", {"runs_dir": str(tmp_path), "run_name": "taken"}))
    assert os.listdir(tmp_path / "taken") == []
    with pytest.raises(SystemExit) as exit_info:
        core.main(["--algo", "ars", "--runs-dir", str(tmp_path), "--run-name", "taken"])
    assert exit_info.value.code == 2


@pytest.mark.parametrize("vec_env", ["native", "dummy"])
def test_the_bench_rows_ars_update_counts_its_episodes_on_either_path(vec_env: str) -> None:
    """One call of nm-gym bench's training workload is one ARS update; it returns the env steps that update counted."""
    work = core.ARSTrainingWorkload(
        vec_env, "numpy", config=make_config("ars", {"n_delta": 1, "n_top": 1, "feasible_steps": 0})
    )
    try:
        assert (work.config.vec_env, work.config.accelerator) == (vec_env, "numpy")
        assert work() == 2 * 1200  # two candidates' episodes
    finally:
        work.close()


@pytest.mark.slow
@pytest.mark.skipif(
    gym.spec(PATH_FAMILY_ID).vector_entry_point is None, reason="the task family's vector env is not registered here"
)
def test_the_family_recipe_trains_on_the_family_vector_env(tmp_path: Path) -> None:
    """PPO's shipped recipe (8 envs, a task per env, each its probe-calibrated base gain) on the native vector env, tiny."""
    fields = {"n_steps": 16, "batch_size": 64, "n_epochs": 1, "total_timesteps": 128, "checkpoint_freq": 0}
    result = train(make_config("ppo", {**fields, "runs_dir": str(tmp_path)}))
    config = json.loads((result.run_dir / "config.json").read_text())
    assert config["vec_env"] == "native" and config["n_envs"] == 8 and result.timesteps == 128
    assert len(list((result.run_dir / "monitor").glob("*.monitor.csv"))) == 8
    load_agent(result.run_dir)
