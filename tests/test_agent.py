"""Agents (nm_gym.train.agent): saved without pickle, loaded without running anything, acting on the raw benchmark as they trained."""

from __future__ import annotations

import base64
import io
import json
import pickle
import shutil
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from nm_gym import evaluation
from nm_gym.benchmarks import MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.errors import NmGymError
from nm_gym.train.agent import load_agent, resolve_agent_dir
from nm_gym.train.config import make_config
from nm_gym.train.core import RunResult, train
from nm_gym.train.envs import make_agent_env, make_benchmark_env


class Payload:
    """Unpickling it creates a file: the proof that a loader ran code from a file."""

    marker = ""

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return open, (self.marker, "w")


def payload(marker: Path) -> Payload:
    p = Payload()
    p.marker = str(marker)
    return p


@pytest.fixture(scope="module")
def ars_run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    runs = tmp_path_factory.mktemp("runs")
    return train(
        make_config(
            "ars",
            {
                "n_delta": 1,
                "n_top": 1,
                "total_timesteps": 3000,
                "checkpoint_freq": 0,
                "runs_dir": str(runs),
                "run_name": "ars",
            },
        )
    )


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory: pytest.TempPathFactory) -> RunResult:
    runs = tmp_path_factory.mktemp("runs")
    fields = {
        "n_envs": 2,
        "n_steps": 64,
        "batch_size": 64,
        "n_epochs": 2,
        "total_timesteps": 128,
        "checkpoint_freq": 0,
        "runs_dir": str(runs),
        "run_name": "ppo",
    }
    return train(make_config("ppo", fields))


@pytest.mark.parametrize("which", ["ars_run", "ppo_run"])
def test_a_loaded_agent_acts_on_the_raw_benchmark_as_it_trained(which: str, request: pytest.FixtureRequest) -> None:
    run: RunResult = request.getfixturevalue(which)
    agent = load_agent(run.run_dir)
    normalizer = run.model.get_vec_normalize_env()
    assert normalizer is not None
    trained = make_agent_env(agent.config)  # the training pipeline on the benchmark itself
    raw = make_benchmark_env(agent.env_id)
    policy = agent.policy()
    obs, _ = trained.reset(seed=3)
    raw_obs, _ = raw.reset(seed=3)
    for step in range(400):
        np.testing.assert_array_equal(trained.raw_observation, raw_obs)  # the same episode, step for step
        action, _ = run.model.predict(normalizer.normalize_obs(obs[None, :]), deterministic=True)
        env_action, _ = policy.predict(raw_obs, None, np.array([step == 0]), deterministic=True)
        obs, _, done, _, _ = trained.step(action[0])
        raw_obs, _, raw_done, _, _ = raw.step(env_action)
        assert done == raw_done
        if done:
            break
    trained.close()
    raw.close()


def test_the_policy_takes_a_batch_with_its_own_state_per_row(ars_run: RunResult) -> None:
    agent = load_agent(ars_run.run_dir)
    envs = [make_benchmark_env(MATCHED_TORQUE_ID) for _ in range(2)]
    batch, singles = agent.policy(), [agent.policy(), agent.policy()]
    obs = [env.reset(seed=0)[0] for env in envs]
    starts = np.array([True, True])
    for t in range(60):
        if t == 15:  # row 1 starts a new episode; row 0 carries on
            obs[1] = envs[1].reset(seed=0)[0]
            starts = np.array([False, True])
        actions, _ = batch.predict(np.stack(obs), None, starts)
        expected = [singles[i].predict(obs[i], None, starts[i : i + 1])[0] for i in range(2)]
        np.testing.assert_array_equal(actions, np.stack(expected))
        obs = [envs[i].step(actions[i])[0] for i in range(2)]
        starts = np.array([False, False])
    with pytest.raises(NmGymError, match="23 fields"):
        batch.predict(np.zeros((2, 30), np.float32))


def test_nm_gym_score_runs_an_agent_directory(ars_run: RunResult, capsys: pytest.CaptureFixture[str]) -> None:
    assert evaluation.main(["--agent", str(ars_run.run_dir)]) == 0
    out = capsys.readouterr().out
    assert f"on {MATCHED_TORQUE_ID}: score" in out
    report = evaluation.score_policy(load_agent(ars_run.run_dir).policy(), MATCHED_TORQUE_ID)
    assert f"score {report.score:.3f}" in out  # the same episode through the command


def test_a_shipped_set_resolves_to_its_default_seed_and_a_bad_one_is_named(ars_run: RunResult, tmp_path: Path) -> None:
    root = tmp_path / "set"
    shutil.copytree(ars_run.run_dir, root / "7", ignore=shutil.ignore_patterns("monitor", "checkpoints"))
    (root / "default.json").write_text(json.dumps({"seed": 7, "rule": "test"}))
    assert resolve_agent_dir(root) == root / "7" and load_agent(root).path == root / "7"
    for seed in ("../elsewhere", -1, 1.5, 3):
        (root / "default.json").write_text(json.dumps({"seed": seed}))
        with pytest.raises(NmGymError, match=r"default\.json"):
            resolve_agent_dir(root)
    with pytest.raises(NmGymError, match=r"not in this install|shipped"):
        load_agent("no_such_set_xyz")
    with pytest.raises(NmGymError, match="no agent directory"):
        load_agent("../no/such/agent_xyz")  # a name is one folder under train/agents, never a path out of it


def test_the_payload_runs_when_unpickled(tmp_path: Path) -> None:
    """The control of the crafted-agent tests: their payload does create its file when a loader unpickles it."""
    pickle.loads(pickle.dumps(payload(tmp_path / "ran")))
    assert (tmp_path / "ran").exists()


def _agent_copy(run: RunResult, dest: Path) -> Path:
    shutil.copytree(run.run_dir, dest, ignore=shutil.ignore_patterns("monitor", "checkpoints", "learner.*"))
    return dest


def _serialized_model_zip(path: Path, marker: Path) -> None:
    data = {
        "policy_class": {":serialized:": base64.b64encode(pickle.dumps(payload(marker))).decode()},
        "num_timesteps": 10,
    }
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("data", json.dumps(data))


@pytest.mark.parametrize(
    "craft", ["vecnormalize_pkl", "stats_npz", "policy_pt", "model_zip", "env_id_module", "deep_config"]
)
def test_a_crafted_agent_runs_nothing_and_names_its_file(craft: str, ars_run: RunResult, tmp_path: Path) -> None:
    folder = _agent_copy(ars_run, tmp_path / "agent")
    marker = tmp_path / "payload_ran"
    named = None
    if craft == "vecnormalize_pkl":  # the old format's statistics: never opened
        (folder / "vecnormalize.pkl").write_bytes(pickle.dumps(payload(marker)))
        load_agent(folder)
        (folder / "policy.pt").unlink()
        named = "policy.pt"
    elif craft == "stats_npz":
        with (folder / "obs_stats.npz").open("wb") as f:
            np.savez(
                f,
                mean=np.array([payload(marker)], dtype=object),
                var=np.ones(1),
                count=np.ones(()),
                clip_obs=np.ones(()),
                epsilon=np.ones(()),
            )
        named = "obs_stats.npz"
    elif craft == "policy_pt":
        buffer = io.BytesIO()
        torch.save({"action_net.0.weight": payload(marker)}, buffer)
        (folder / "policy.pt").write_bytes(buffer.getvalue())
        named = "policy.pt"
    elif craft == "model_zip":  # an SB3 archive with a cloudpickled entry, in place of the weights
        (folder / "policy.pt").unlink()
        _serialized_model_zip(folder / "model.zip", marker)
        named = "policy.pt"
    elif craft == "env_id_module":  # gym.make("evil_agent_mod:Env") would import the module from the agent's folder
        (folder / "evil_agent_mod.py").write_text(f"open({str(marker)!r}, 'w').close()\nclass Env: pass\n")
        config = json.loads((folder / "config.json").read_text())
        config["env_id"] = "evil_agent_mod:Env"
        (folder / "config.json").write_text(json.dumps(config))
        sys.path.insert(0, str(folder))
        named = "config.json"
    else:
        (folder / "config.json").write_text("[" * 200_000)
        named = "config.json"
    try:
        with pytest.raises(NmGymError) as info:
            load_agent(folder)
        assert named in str(info.value)
        with pytest.raises(SystemExit) as exit_info:  # nm-gym score --agent: exit 2, no traceback
            evaluation.main(["--agent", str(folder)])
        assert exit_info.value.code == 2
    finally:
        if str(folder) in sys.path:
            sys.path.remove(str(folder))
    assert not marker.exists() and "evil_agent_mod" not in sys.modules


def test_a_weights_file_that_does_not_fit_the_config_is_refused(
    ppo_run: RunResult, ars_run: RunResult, tmp_path: Path
) -> None:
    folder = _agent_copy(ars_run, tmp_path / "agent")
    shutil.copyfile(ppo_run.run_dir / "policy.pt", folder / "policy.pt")
    with pytest.raises(NmGymError, match="does not fit"):
        load_agent(folder)
    assert load_agent(ppo_run.run_dir).env_id == PATH_FAMILY_ID
