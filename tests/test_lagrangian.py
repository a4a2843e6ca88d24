"""PPO-Lagrangian (nm_gym.train.lagrangian): the multiplier's dual step, the cost, a smoke run."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import nm_gym
from nm_gym.errors import NmGymError
from nm_gym.train.config import make_config
from nm_gym.train.core import main, make_agent_env, resolve_config
from nm_gym.train.lagrangian import LagrangeMultiplier, PeakTorqueCost, relative_excess

SHORT_TASK = {"duration": 10.0, "ramp_time": 2.0}


def test_multiplier_rises_above_the_budget_and_falls_to_zero_below() -> None:
    lam = LagrangeMultiplier(value=1.0, lr=10.0, cost_limit=0.02)
    # Fabricated rollouts: episodes 0.1 and 0.3 over the cap -> mean 0.2, 0.18 above the budget.
    assert lam.update([0.1, 0.3]) == pytest.approx(1.0 + 10.0 * 0.18)
    assert lam.update([0.0, 0.0]) == pytest.approx(2.8 - 10.0 * 0.02)
    for _ in range(100):  # under the budget for long: clipped at 0, never negative
        lam.update([0.0])
    assert lam.value == 0.0
    assert lam.update([]) == 0.0 and len(lam.history) == 102  # no episode ended: no step
    capped = LagrangeMultiplier(value=1.0, lr=100.0, cost_limit=0.0, max_value=5.0)
    assert capped.update([1.0]) == 5.0
    for kwargs, name in (({"value": -1.0}, "value"), ({"lr": 0.0}, "lr"), ({"cost_limit": -0.1}, "cost_limit"), ({"max_value": 0.5}, "max_value")):
        with pytest.raises(NmGymError, match=name):
            LagrangeMultiplier(**{"value": 1.0, "lr": 1.0, "cost_limit": 0.0, **kwargs})


def test_cost_is_the_growth_of_the_peak_torque_excess_and_shapes_the_reward() -> None:
    cap_nm = 0.3
    env = PeakTorqueCost(gym.make(nm_gym.ENV_ID, **SHORT_TASK, joint_torque_limits=None), cap_nm, multiplier=2.0)
    _, info = env.reset(seed=0)
    action = env.unwrapped.rate_to_action(0.279)  # CS-1
    total, done = 0.0, False
    while not done:
        _, reward, terminated, truncated, info = env.step(action)
        assert info["cost"] >= 0.0
        assert reward == pytest.approx(info["reward_unconstrained"] - 2.0 * info["cost"])
        total += info["cost"]
        assert info["episode_cost"] == pytest.approx(total)
        done = terminated or truncated
    peak = info["peak_joint_torque_nm"]
    assert peak > cap_nm  # CS-1 passes 0.3 N m: the episode is not cut, it is charged
    assert info["episode_cost"] == pytest.approx(relative_excess(peak, cap_nm)) == pytest.approx(peak / cap_nm - 1.0)
    env.set_multiplier(0.0)
    with pytest.raises(NmGymError, match="multiplier"):
        env.set_multiplier(-1.0)
    with pytest.raises(NmGymError, match="joint_torque_limits"):  # the env's own cap would end the episode first
        PeakTorqueCost(gym.make(nm_gym.ENV_ID, joint_torque_limits=1.0), cap_nm)
    with pytest.raises(NmGymError, match="cap_nm"):
        PeakTorqueCost(gym.make(nm_gym.ENV_ID, joint_torque_limits=None), 0.0)


def test_training_env_has_no_torque_termination_and_evaluation_keeps_it() -> None:
    config = resolve_config(make_config("ppo", {"constraint": "lagrangian", "env_kwargs": SHORT_TASK}))
    cap = config.env_kwargs["joint_torque_limits"]
    train_env, eval_env = make_agent_env(config, training=True), make_agent_env(config)
    assert train_env.unwrapped.torque_limits is None
    assert eval_env.unwrapped.torque_limits is not None and float(np.min(eval_env.unwrapped.torque_limits)) == cap
    cost = train_env.get_wrapper_attr("cap_nm")
    assert cost == pytest.approx(config.cost_cap_fraction * cap)
    assert train_env.get_wrapper_attr("multiplier") == config.lagrangian_init


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"constraint": "barrier"}, "constraint"),
        ({"constraint": "penalty", "cost_penalty": -1.0}, "cost_penalty"),
        ({"constraint": "lagrangian", "setup": "default"}, "setup"),
        ({"constraint": "lagrangian", "cost_limit": -0.1}, "cost_limit"),
        ({"constraint": "lagrangian", "cost_cap_fraction": 1.5}, "cost_cap_fraction"),
        ({"constraint": "lagrangian", "lagrangian_lr": 0.0}, "lagrangian_lr"),
        ({"constraint": "lagrangian", "lagrangian_init": -1.0}, "lagrangian_init"),
        ({"constraint": "lagrangian", "lagrangian_init": 5.0, "lagrangian_max": 1.0}, "lagrangian_max"),
        ({"constraint": "lagrangian", "lagrangian_source": "eval"}, "lagrangian_source"),
    ],
)
def test_bad_constraint_settings_are_refused(overrides: dict, field: str) -> None:
    with pytest.raises(NmGymError, match=field):
        make_config("ppo", overrides)


@pytest.mark.slow
def test_ppo_lagrangian_smoke_run_logs_the_multiplier_and_episode_costs(tmp_path: Path) -> None:
    result = main(
        "ppo",
        [
            *("--constraint", "lagrangian", "--lagrangian-init", "1.0", "--cost-cap-fraction", "0.5"),
            *("--n-steps", "100", "--batch-size", "50", "--n-epochs", "1", "--total-timesteps", "800"),
            *("--eval-freq", "400", "--checkpoint-freq", "0", "--progress-bar", "false", "--net-arch", "[8]"),
            *("--env-kwargs", json.dumps(SHORT_TASK), "--runs-dir", str(tmp_path), "--tensorboard", "false"),
        ],
    )
    log = json.loads((result.run_dir / "lagrangian.json").read_text())
    assert len(log) == 4  # one update per rollout (2 envs x 100 steps)
    finished = [e for e in log if e["episodes"]]
    assert finished and all(e["mean_episode_cost"] > 0 for e in finished)  # half the cap: every episode passes it
    assert log[-1]["multiplier"] > 1.0  # ... so the multiplier rose
    import csv

    with open(result.run_dir / "monitor" / "0.monitor.csv") as f:
        next(f)
        episodes = list(csv.DictReader(f))
    assert episodes and all(float(e["episode_cost"]) > 0 and e["joint_torque_limit"] == "False" for e in episodes)
    assert result.model.get_env().get_attr("multiplier") == [pytest.approx(log[-1]["multiplier"])] * 2


def test_callback_updates_from_the_deterministic_cost_when_given() -> None:
    from nm_gym.train.lagrangian import LagrangianCallback

    class _Envs:
        def env_method(self, name: str, value: float) -> None:
            self.sent = value

    class _Model:
        def __init__(self) -> None:
            self.envs = _Envs()
            self.logger = type("Logger", (), {"record": lambda *a, **k: None})()

        def get_env(self) -> _Envs:
            return self.envs

    model = _Model()

    def make(deterministic_cost):
        cb = LagrangianCallback(LagrangeMultiplier(2.0, 10.0, 0.02, 50.0), None, deterministic_cost)
        cb.model = model
        cb._costs = [0.5, 0.5]  # training episodes far over budget
        cb._on_rollout_end()
        return cb

    seen = []
    det = make(lambda m: seen.append(m) or 0.0)
    assert seen == [model] and det.entries[-1]["deterministic_episode_cost"] == 0.0
    assert model.envs.sent == det.entries[-1]["multiplier"]  # sent to the training envs
    assert det.entries[-1]["multiplier"] == pytest.approx(2.0 + 10.0 * (0.0 - 0.02))  # the deterministic cost, not the training ones
    assert det.entries[-1]["mean_episode_cost"] == 0.5  # still logged
    train = make(None)
    assert train.entries[-1]["multiplier"] == pytest.approx(2.0 + 10.0 * (0.5 - 0.02)) and "deterministic_episode_cost" not in train.entries[-1]


@pytest.mark.slow
def test_deterministic_source_updates_the_multiplier_from_the_deterministic_episode(tmp_path: Path) -> None:
    """With lagrangian_source "deterministic" each update reads one deterministic episode's cost, equal to a rerun of it."""
    from nm_gym.train.agent import load_agent
    from nm_gym.train.lagrangian import deterministic_episode_cost

    result = main(
        "ppo",
        [
            *("--constraint", "lagrangian", "--lagrangian-source", "deterministic", "--cost-cap-fraction", "0.5"),
            *("--n-steps", "100", "--batch-size", "50", "--n-epochs", "1", "--total-timesteps", "400"),
            *("--eval-freq", "0", "--checkpoint-freq", "0", "--progress-bar", "false", "--net-arch", "[8]"),
            *("--env-kwargs", json.dumps(SHORT_TASK), "--runs-dir", str(tmp_path), "--tensorboard", "false"),
        ],
    )
    log = json.loads((result.run_dir / "lagrangian.json").read_text())
    assert len(log) == 2 and all("deterministic_episode_cost" in e for e in log)
    # Half the cap: the deterministic episode passes it, so the multiplier rises from it.
    assert log[0]["deterministic_episode_cost"] > 0.0 and log[-1]["multiplier"] > log[0]["multiplier"] > 2.0
    env = make_agent_env(load_agent(result.run_dir).config, training=True)
    assert deterministic_episode_cost(result.model, env) == deterministic_episode_cost(result.model, env) > 0.0  # deterministic
    with pytest.raises(NmGymError, match="lagrangian_source"):
        make_config("ppo", {"constraint": "lagrangian", "lagrangian_source": "deterministic", "setup": "tasks", "env_id": nm_gym.PATH_TRACKING_ENV_ID})
