"""ARS (sb3-contrib) as a training algorithm: its config, the fixed-penalty constraint, the phase harmonics, a smoke run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import nm_gym
from nm_gym.envs.circle_tracking import OBS_INDEX
from nm_gym.errors import NmGymError
from nm_gym.train import protocol
from nm_gym.train.config import ARSConfig, PPOConfig, make_config
from nm_gym.train.core import checkpoint_algo, checkpoint_data, main, make_agent_env
from nm_gym.train.lagrangian import PeakTorqueCost
from nm_gym.train.protocol import ProtocolSettings
from nm_gym.train.setups import matched_torque_env_kwargs
from nm_gym.train.wrappers import PhaseHarmonics

SHORT_TASK = {"duration": 10.0, "ramp_time": 2.0}
# NM-3 as the base: resolving it is one calibration (NM-p*, the ARS default, is a search over p).
_TINY = [
    *("--nm-base", "nm-3", "--n-delta", "2", "--n-top", "1", "--total-timesteps", "1600"),
    *("--eval-freq", "800", "--checkpoint-freq", "800", "--progress-bar", "false", "--tensorboard", "false"),
    *("--env-kwargs", json.dumps(SHORT_TASK)),
]


def _wrapper(env: gym.Env, cls: type) -> gym.Env:
    while not isinstance(env, cls):
        env = env.env
    return env


def _has(env: gym.Env, cls: type) -> bool:
    while not isinstance(env, cls):
        if not hasattr(env, "env"):
            return False
        env = env.env
    return True


def test_ars_config_refuses_what_ars_cannot_use() -> None:
    config = make_config("ars", {})
    assert isinstance(config, ARSConfig) and config.policy_name() == "LinearPolicy"
    assert config.constraint == "penalty" and config.n_envs == 1 and not config.norm_reward
    assert make_config("ars", {"policy": "mlp", "net_arch": [8]}).policy_kwargs()["net_arch"] == [8]
    for overrides, name in (
        ({"norm_reward": True}, "norm_reward"),
        ({"n_envs": 2}, "n_envs"),
        ({"constraint": "lagrangian"}, "lagrangian"),
        ({"n_top": 9}, "n_top"),
        ({"n_delta": 0}, "n_delta"),
        ({"delta_std": 0.0}, "delta_std"),
        ({"delta_std": math.nan}, "delta_std"),
        ({"policy": "cnn"}, "policy"),
        ({"use_sde": True}, "use_sde"),
        ({"cost_penalty": -1.0}, "cost_penalty"),
        ({"obs_phase_harmonics": 0}, "obs_phase_harmonics"),
    ):
        with pytest.raises(NmGymError, match=name):
            make_config("ars", overrides)
    with pytest.raises(NmGymError, match="torque cap"):  # the penalty charges a cap
        make_config("ppo", {"constraint": "penalty", "setup": "default", "nm_base": "nm-3"})


def test_penalty_constraint_charges_the_cap_with_a_fixed_multiplier_in_training_only() -> None:
    kwargs = matched_torque_env_kwargs(SHORT_TASK)
    config = make_config("ppo", {"constraint": "penalty", "cost_penalty": 7.5, "cost_cap_fraction": 0.9, "env_kwargs": kwargs, "nm_base": "nm-3", "nm_gain_rad_s_m3": 9.0})
    train_env = make_agent_env(config, training=True)
    cost = _wrapper(train_env, PeakTorqueCost)
    assert cost.multiplier == 7.5 and cost.cap_nm == pytest.approx(0.9 * kwargs["joint_torque_limits"])
    assert train_env.unwrapped.params.joint_torque_limits_nm is None  # no termination at the cap
    # Fast enough to pass the cap: the training episode goes on and is charged 7.5 m per unit of excess.
    train_env.reset(seed=0)
    total = unconstrained = 0.0
    done = False
    while not done:
        _, r, term, trunc, info = train_env.step(np.array([1.0], dtype=np.float32))
        total, unconstrained, done = total + float(r), unconstrained + info["reward_unconstrained"], term or trunc
    assert info["episode_cost"] > 0.0 and not info["joint_torque_limit"]
    assert total == pytest.approx(unconstrained - 7.5 * info["episode_cost"], abs=1e-6)
    # Evaluation keeps the cap as a termination, as for every other constraint.
    eval_env = make_agent_env(config)
    assert eval_env.unwrapped.params.joint_torque_limits_nm is not None and not _has(eval_env, PeakTorqueCost)


def test_phase_harmonics_append_the_phase_powers() -> None:
    base = gym.make(nm_gym.ENV_ID)
    env = PhaseHarmonics(base, 3)
    assert env.observation_space.shape == (base.observation_space.shape[0] + 4,)
    obs, _ = env.reset(seed=0)
    for _ in range(40):
        obs, *_ = env.step(np.array([0.3], dtype=np.float32))
    q = math.atan2(obs[OBS_INDEX["sin_q_star"]], obs[OBS_INDEX["cos_q_star"]])
    np.testing.assert_allclose(obs[-4:], [math.cos(2 * q), math.sin(2 * q), math.cos(3 * q), math.sin(3 * q)], atol=1e-6)
    assert env.observation_space.contains(obs)
    for bad in (1, 2.5, True):
        with pytest.raises(NmGymError, match="harmonics"):
            PhaseHarmonics(base, bad)
    # Through the config: the harmonics survive the dropped fields.
    config = make_config("ppo", {"obs_phase_harmonics": 4, "nm_base": "nm-3", "nm_gain_rad_s_m3": 1.0, "constraint": "none"})
    plain = make_config("ppo", {"nm_base": "nm-3", "nm_gain_rad_s_m3": 1.0, "constraint": "none"})
    assert make_agent_env(config).observation_space.shape[0] == make_agent_env(plain).observation_space.shape[0] + 6


@pytest.fixture(scope="module")
def ars_run(tmp_path_factory: pytest.TempPathFactory):
    return main("ars", [*_TINY, "--runs-dir", str(tmp_path_factory.mktemp("runs"))])


def test_ars_trains_saves_and_reloads_as_its_algorithm(ars_run) -> None:
    from nm_gym.train.agent import load_agent

    run_dir = ars_run.run_dir
    assert ars_run.timesteps >= 1600
    for name in ("config.json", "model.zip", "vecnormalize.pkl", "summary.json", "eval/metrics.json", "monitor/0.monitor.csv"):
        assert (run_dir / name).is_file(), name
    config = json.loads((run_dir / "config.json").read_text())
    assert config["algo"] == "ars" and config["obs_phase_harmonics"] == 4 and config["nm_gain_rad_s_m3"] > 0
    assert checkpoint_algo(checkpoint_data(run_dir / "model.zip")) == "ars"
    # The training episodes are cost-mode episodes: the Monitor records their cost.
    assert "episode_cost" in (run_dir / "monitor" / "0.monitor.csv").read_text().splitlines()[1]
    agent = load_agent(run_dir)
    obs, _ = make_agent_env(agent.config).reset(seed=0)
    action, _ = agent.predict(obs)
    np.testing.assert_array_equal(action, agent.predict(obs)[0])  # deterministic
    assert agent.evaluate(seed=0).distance_m > 0.0
    # ARS's linear policy is what was trained: the model's parameters changed from the zero start.
    import torch

    assert any(torch.count_nonzero(p) > 0 for p in agent.model.policy.parameters())


def test_an_ars_checkpoint_resumes_as_ars_only(ars_run, tmp_path: Path) -> None:
    from nm_gym.train.core import resume

    checkpoint = ars_run.run_dir / "checkpoints" / "model_800_steps.zip"
    with pytest.raises(NmGymError, match="ars"):
        resume(checkpoint, algo="ppo")
    result = resume(checkpoint, {"total_timesteps": 2400, "runs_dir": str(tmp_path)})
    assert result.timesteps >= 2400 and json.loads((result.run_dir / "config.json").read_text())["resume_from"] == str(checkpoint)


def test_protocol_takes_the_algorithm_and_its_default_budget(tmp_path: Path) -> None:
    assert ProtocolSettings(algo="ars").steps_per_seed() == ARSConfig().total_timesteps
    assert ProtocolSettings().steps_per_seed() == PPOConfig().total_timesteps
    assert ProtocolSettings(algo="ars", total_timesteps=5).steps_per_seed() == 5
    for kwargs, name in (({"algo": "dqn"}, "algo"), ({"total_timesteps": -1}, "total_timesteps"), ({"algo": "ars", "config": {"n_envs": 2}}, "n_envs")):
        with pytest.raises(NmGymError, match=name):
            ProtocolSettings(**kwargs).validate()
    with pytest.raises(SystemExit) as exit_info:
        protocol.main(["--algo", "ars", "--config", '{"norm_reward": true}', "--out", str(tmp_path / "p.json")])
    assert exit_info.value.code == 2 and not (tmp_path / "p.json").exists()


@pytest.mark.slow
def test_tiny_ars_protocol_evaluates_final_models(tmp_path: Path) -> None:
    from nm_gym.train.agent import load_agent

    settings = ProtocolSettings(
        seeds=[0, 1],
        algo="ars",
        total_timesteps=800,
        config={"env_kwargs": SHORT_TASK, "nm_base": "nm-3", "n_delta": 2, "n_top": 1, "eval_freq": 400, "checkpoint_freq": 0, "tensorboard": False},
        runs_dir=str(tmp_path / "runs"),
        out=str(tmp_path / "rl_protocol.json"),
        figure="",
        agents_dir=str(tmp_path / "agents"),
        n_resamples=200,
        ceiling=False,
        nm_power=False,
    )
    doc = protocol.run_protocol(settings, show_progress=False)
    assert doc["settings"]["algo"] == "ars" and doc["config"]["algo"] == "ars"
    for row in doc["rows"]:
        assert row["steps"] >= 800 and row["violations"]["training_episodes"] >= 4
        assert load_agent(tmp_path / "agents" / str(row["seed"])).evaluate(seed=0).distance_m == row["distance_m"]


def test_feasible_step_ars_halves_a_step_whose_policy_breaks_the_constraint_then_drops_it(tmp_path: Path) -> None:
    import torch
    from stable_baselines3.common.callbacks import CallbackList

    from nm_gym.train.config import load_config
    from nm_gym.train.core import make_vec_env, normalize, train
    from nm_gym.train.random_search import FeasibleStepARS

    overrides = {"nm_base": "nm-3", "env_kwargs": SHORT_TASK, "n_delta": 2, "n_top": 2, "feasible_steps": 2, "total_timesteps": 800}
    bookkeeping = {"eval_freq": 0, "checkpoint_freq": 0, "tensorboard": False, "progress_bar": False, "runs_dir": str(tmp_path)}
    result = train(make_config("ars", {**overrides, **bookkeeping}))
    model = result.model
    assert isinstance(model, FeasibleStepARS) and len(model.feasibility_log) == model._n_updates == 1
    assert result.timesteps == 2 * 2 * 200 + 200  # the candidates' episodes and the check's
    config = load_config(result.run_dir / "config.json")
    model.set_env(normalize(make_vec_env(config, 1, None, training=True), config, training=True))
    callback = CallbackList([])
    callback.init_callback(model)
    # The check itself: the zero policy (the residual's base, 0.95 x NM-3's gain) keeps the cap; full speed does not.
    model.weights = torch.zeros_like(model.weights)
    model.policy.load_from_vector(model.weights)
    assert model._central_episode_feasible(callback)
    bias = torch.zeros_like(model.weights)
    bias[-1] = 5.0  # the linear policy's bias: the action clipped at +1, log gain ln 8
    model.policy.load_from_vector(bias)
    assert not model._central_episode_feasible(callback)
    # Halving: infeasible, infeasible, feasible -> a quarter of the step is kept.
    for answers, kept, fraction in (((False, False, True), True, 0.25), ((False, False, False), False, 0.0)):
        start = torch.full_like(model.weights, 0.01)
        model.weights = start.clone()
        model.policy.load_from_vector(model.weights)
        replies = iter(answers)
        steps: list[torch.Tensor] = []
        model._central_episode_feasible = lambda cb, replies=replies, steps=steps: (steps.append(model.weights.clone()), next(replies))[1]
        model._do_one_update(callback, None)
        full = steps[0] - start
        assert model.feasibility_log[-1][1:] == (2 if kept else 3, kept)
        torch.testing.assert_close(model.weights, start + fraction * full)
        torch.testing.assert_close(steps[1] - start, full / 2)
        torch.testing.assert_close(steps[2] - start, full / 4)
        del model._central_episode_feasible
    with pytest.raises(NmGymError, match="feasible_steps"):
        make_config("ars", {"feasible_steps": -1})
    with pytest.raises(NmGymError, match="feasible_steps"):
        FeasibleStepARS("LinearPolicy", model.env, feasible_steps=1.5)
