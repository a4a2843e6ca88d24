"""The env pipeline (nm_gym.train.envs): the training env is the benchmark but for the cost; the faster vec env paths are SB3's bit for bit; auto resolves into the run's config.

The native vector env's path (nm_gym.train.vec_env) against the single envs: tests/test_vec_env.py.
"""

from __future__ import annotations

import copy
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import nm_gym
from nm_gym.benchmarks import MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.errors import NmGymError
from nm_gym.model import JOINT_SPEED_LIMITS_RAD_S
from nm_gym.train.config import make_config
from nm_gym.train.envs import (
    INFO_KEYWORDS,
    AgentEnv,
    RunVecNormalize,
    ShallowInfoDummyVecEnv,
    make_agent_env,
    make_benchmark_env,
    resolve_vec_env,
    training_env_kwargs,
)
from nm_gym.train.lagrangian import PeakTorqueCost
from nm_gym.train.residual import ObservationFeatures, ResidualLaw, resolve_base

SHORT = {"duration": 10.0, "ramp_time": 2.0}


def test_the_training_env_is_the_benchmark_but_for_the_cost() -> None:
    ars = resolve_base(make_config("ars"))
    assert training_env_kwargs(ars) == {
        "limit_mode": "cost",
        "joint_speed_limits": [0.98 * v for v in JOINT_SPEED_LIMITS_RAD_S],
    }
    env = make_agent_env(ars, training=True)
    assert isinstance(env.env, PeakTorqueCost) and env.env.multiplier == 20.0 and env.env.cap_fraction == 0.98
    params, benchmark = env.unwrapped.params, gym.make(MATCHED_TORQUE_ID).unwrapped.params
    changed = {k for k, v in params.to_kwargs().items() if benchmark.to_kwargs()[k] != v}
    assert changed == {
        "limit_mode",
        "joint_speed_limits",
        "score_ceiling_m",
    }  # the cost's settings (the changed task reports no score)
    evaluation = make_agent_env(ars)  # not training: the benchmark itself
    assert evaluation.unwrapped.params == benchmark
    ppo = resolve_base(make_config("ppo"))
    family = make_agent_env(ppo, training=True)
    assert family.env.multiplier == 2.0 and family.observation_space.shape == (22,)
    assert training_env_kwargs(resolve_base(make_config("ppo", {"constraint": "none"}))) == {}
    assert make_agent_env(resolve_base(make_config("sac")), training=True).unwrapped.params.limit_mode == "terminate"
    assert env.observation_space.shape == (13,) and env.action_space.shape == (1,)  # ARS's 13 inputs
    for e in (env, evaluation, family):
        e.close()
    with pytest.raises(NmGymError, match="fields"):
        AgentEnv(make_benchmark_env(PATH_FAMILY_ID), ResidualLaw.from_config(ars), ObservationFeatures(23, [], 1))


def _short_fn(monitor: bool = True) -> Callable[[], gym.Env]:
    config = resolve_base(make_config("ars"))

    def make() -> gym.Env:
        raw = make_benchmark_env(MATCHED_TORQUE_ID, **SHORT)
        env = AgentEnv(
            raw,
            ResidualLaw.from_config(config),
            ObservationFeatures(23, config.drop_obs_fields, config.obs_phase_harmonics),
        )
        return Monitor(env, info_keywords=INFO_KEYWORDS) if monitor else env

    return make


def test_shallow_info_dummy_vec_env_steps_like_dummy_vec_env() -> None:
    sb3, lean = DummyVecEnv([_short_fn()]), ShallowInfoDummyVecEnv([_short_fn()])
    sb3.seed(3)
    lean.seed(3)
    np.testing.assert_array_equal(sb3.reset(), lean.reset())
    rng = np.random.default_rng(1)
    ends, previous = 0, None
    for _ in range(450):  # past the end of two 200-step episodes (auto reset)
        action = rng.uniform(-0.5, 0.5, size=(1, 1)).astype(np.float32)
        obs_a, rew_a, done_a, infos_a = sb3.step(action)
        obs_b, rew_b, done_b, infos_b = lean.step(action)
        np.testing.assert_array_equal(obs_a, obs_b)
        np.testing.assert_array_equal(rew_a, rew_b)
        np.testing.assert_array_equal(done_a, done_b)
        assert infos_a[0].keys() == infos_b[0].keys()
        for key, value in infos_a[0].items():
            if key == "episode":  # Monitor's summary: all but its wall-clock time "t"
                assert {k: v for k, v in value.items() if k != "t"} == {
                    k: v for k, v in infos_b[0][key].items() if k != "t"
                }
                continue
            np.testing.assert_array_equal(value, infos_b[0][key], err_msg=key)
        assert infos_b[0] is not previous  # every step's info is a dict of its own (what the shallow copy relies on)
        previous = infos_b[0]
        ends += int(done_b[0])
    assert ends >= 2  # an episode ends at its duration or earlier at a limit


@pytest.mark.parametrize("norm_reward", [False, True])
def test_run_vec_normalize_matches_vec_normalize_and_skips_unused_return_stats(norm_reward: bool) -> None:
    sb3 = VecNormalize(DummyVecEnv([_short_fn(False)]), norm_reward=norm_reward)
    lean = RunVecNormalize(ShallowInfoDummyVecEnv([_short_fn(False)]), norm_reward=norm_reward)
    initial_ret = copy.deepcopy(lean.ret_rms)
    np.testing.assert_array_equal(sb3.reset(), lean.reset())
    action = np.full((1, 1), 0.2, np.float32)
    for _ in range(150):
        obs_a, rew_a, _, _ = sb3.step(action)
        obs_b, rew_b, _, _ = lean.step(action)
        np.testing.assert_array_equal(obs_a, obs_b)
        np.testing.assert_array_equal(rew_a, rew_b)
    np.testing.assert_array_equal(sb3.obs_rms.mean, lean.obs_rms.mean)
    np.testing.assert_array_equal(sb3.obs_rms.var, lean.obs_rms.var)
    if norm_reward:
        assert lean.ret_rms.count == sb3.ret_rms.count and lean.ret_rms.var == sb3.ret_rms.var
    else:
        assert lean.ret_rms.count == initial_ret.count and sb3.ret_rms.count > initial_ret.count


def test_auto_is_resolved_into_the_runs_config(monkeypatch: pytest.MonkeyPatch) -> None:
    ars = resolve_vec_env(resolve_base(make_config("ars")))
    assert ars.vec_env == "native" and ars.accelerator == ("numpy" if nm_gym.missing_modules("fast") else "numba")
    assert ars.n_training_envs == 16  # one row per candidate (2 n_delta), at least feasible_steps + 1
    assert resolve_vec_env(ars) is ars  # nothing left to resolve
    assert resolve_vec_env(ars.replace(vec_env="dummy")).n_training_envs == 1
    assert resolve_vec_env(resolve_base(make_config("ars", {"n_delta": 1, "n_top": 1}))).n_training_envs == 4
    monkeypatch.setattr(nm_gym, "missing_modules", lambda extra: ["numba"])  # as without the 'fast' extra
    assert resolve_vec_env(resolve_base(make_config("ars"))).accelerator == "numpy"
    with pytest.raises(NmGymError, match="fast"):
        resolve_vec_env(resolve_base(make_config("ars", {"accelerator": "numba"})))
    monkeypatch.setattr(gym.spec(PATH_FAMILY_ID), "vector_entry_point", None)  # a benchmark without a vector env
    ppo = resolve_base(make_config("ppo"))
    assert resolve_vec_env(ppo).vec_env == "dummy"
    with pytest.raises(NmGymError, match="no native vector env"):
        resolve_vec_env(ppo.replace(vec_env="native"))
