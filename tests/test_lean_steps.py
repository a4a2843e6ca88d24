"""The training loop's shorter paths (ARS's predict, the vec env's info copy, VecNormalize's return stats) give SB3's numbers."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib.ars.policies import ARSLinearPolicy
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from nm_gym.train.config import TrainConfig, make_config
from nm_gym.train.core import RunVecNormalize, ShallowInfoDummyVecEnv, make_env_fn, resolve_config
from nm_gym.train.random_search import FeasibleStepARS, LeanLinearPolicy

SHORT_TASK = {"duration": 10.0, "ramp_time": 2.0}


def _policies(with_bias: bool) -> tuple[ARSLinearPolicy, LeanLinearPolicy]:
    obs_space = spaces.Box(-10.0, 10.0, (5,), np.float32)
    action_space = spaces.Box(-0.5, 0.5, (1,), np.float32)
    sb3 = ARSLinearPolicy(obs_space, action_space, with_bias=with_bias)
    lean = LeanLinearPolicy(obs_space, action_space, with_bias=with_bias)
    th.manual_seed(0)
    for p in sb3.parameters():
        th.nn.init.normal_(p, std=0.3)
    lean.load_state_dict(sb3.state_dict())
    return sb3, lean


@pytest.mark.parametrize("with_bias", [True, False])
def test_lean_linear_policy_predicts_sb3s_actions_bit_for_bit(with_bias: bool) -> None:
    sb3, lean = _policies(with_bias)
    rng = np.random.default_rng(0)
    for batch in (1, 3):
        obs = rng.normal(scale=3.0, size=(batch, 5)).astype(np.float32)
        expected, _ = sb3.predict(obs, deterministic=True)
        actions, state = lean.predict(obs, deterministic=True)
        assert actions.dtype == expected.dtype and actions.shape == expected.shape == (batch, 1)
        np.testing.assert_array_equal(actions, expected)
        assert state is None
    big = np.array([[50.0] * 5, [-50.0] * 5], np.float32)  # far out: the actions are clipped, like SB3's
    np.testing.assert_array_equal(lean.predict(big)[0], sb3.predict(big)[0])
    assert np.all(np.abs(lean.predict(big)[0]) == 0.5)
    # float64 observations and an unbatched one (SB3's own path) agree too.
    obs64 = rng.normal(size=(2, 5))
    np.testing.assert_array_equal(lean.predict(obs64)[0], sb3.predict(obs64)[0])
    one = rng.normal(size=5).astype(np.float32)
    np.testing.assert_array_equal(lean.predict(one)[0], sb3.predict(one)[0])
    assert lean.predict(one)[0].shape == (1,)
    # After a move the policy reads the parameters' device again.
    lean.to("cpu")
    assert lean._device == th.device("cpu")


def test_feasible_step_ars_builds_the_lean_linear_policy_and_reloads_it(tmp_path) -> None:
    config = resolve_config(make_config("ars", {"nm_base": "nm-3", "env_kwargs": SHORT_TASK}))
    venv = RunVecNormalize(ShallowInfoDummyVecEnv([make_env_fn(config, None, training=True)]), norm_reward=False)
    model = FeasibleStepARS("LinearPolicy", venv, policy_kwargs=config.policy_kwargs(), seed=0, n_delta=2, n_top=1)
    assert type(model.policy) is LeanLinearPolicy
    model.save(tmp_path / "model.zip")
    loaded = FeasibleStepARS.load(tmp_path / "model.zip")
    assert type(loaded.policy) is LeanLinearPolicy


def _vec_envs(config: TrainConfig) -> tuple[DummyVecEnv, ShallowInfoDummyVecEnv]:
    return DummyVecEnv([make_env_fn(config, None, training=True)]), ShallowInfoDummyVecEnv(
        [make_env_fn(config, None, training=True)]
    )


def test_shallow_info_dummy_vec_env_steps_like_dummy_vec_env() -> None:
    config = resolve_config(make_config("ars", {"nm_base": "nm-3", "env_kwargs": SHORT_TASK}))
    sb3, lean = _vec_envs(config)
    sb3.seed(3)
    lean.seed(3)
    np.testing.assert_array_equal(sb3.reset(), lean.reset())
    rng = np.random.default_rng(1)
    ends, previous = 0, None
    for _ in range(1500):  # past the end of the first 10 s episode (auto reset)
        action = rng.uniform(-0.05, 0.05, size=(1, *sb3.action_space.shape)).astype(np.float32)
        obs_a, rew_a, done_a, infos_a = sb3.step(action)
        obs_b, rew_b, done_b, infos_b = lean.step(action)
        np.testing.assert_array_equal(obs_a, obs_b)
        np.testing.assert_array_equal(rew_a, rew_b)
        np.testing.assert_array_equal(done_a, done_b)
        assert infos_a[0].keys() == infos_b[0].keys()
        for key, value in infos_a[0].items():
            if key == "episode":  # Monitor's episode summary: all but its wall-clock time "t"
                value, other = ({k: v for k, v in d.items() if k != "t"} for d in (value, infos_b[0][key]))
                assert value == other
                continue
            np.testing.assert_array_equal(value, infos_b[0][key], err_msg=key)
        # Every step's info is a dict of its own (the shallow copy relies on it).
        assert infos_b[0] is not previous
        previous = infos_b[0]
        if done_b[0]:
            assert "terminal_observation" in infos_b[0]  # compared above, key by key
            ends += 1
    assert ends >= 1


@pytest.mark.parametrize("norm_reward", [False, True])
def test_run_vec_normalize_matches_vec_normalize_and_skips_unused_return_stats(norm_reward: bool) -> None:
    config = resolve_config(make_config("ars", {"nm_base": "nm-3", "env_kwargs": SHORT_TASK}))
    a, b = _vec_envs(config)
    sb3 = VecNormalize(a, norm_reward=norm_reward)
    lean = RunVecNormalize(b, norm_reward=norm_reward)
    initial_ret = copy.deepcopy(lean.ret_rms)
    np.testing.assert_array_equal(sb3.reset(), lean.reset())
    action = np.full((1, *a.action_space.shape), 0.02, np.float32)
    for _ in range(200):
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
