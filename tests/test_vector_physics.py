"""The physics vector env (nm_gym.vector.physics): single envs in turn, what the training pipeline reads of a vector env."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from nm_gym.benchmarks import MATCHED_TORQUE_SERVO_ID
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.vector.physics import PhysicsVectorEnv

pytestmark = pytest.mark.skipif(not hasattr(gym.vector, "AutoresetMode"), reason="needs Gymnasium 1.1's reset_mask")
SHORT_SERVO = {"dynamics": "velocity_servo", "duration": 2.0, "ramp_time": 0.5, "torque_measure": "gravity_removed"}


def test_each_row_is_the_single_env_and_a_masked_reset_restarts_only_its_rows() -> None:
    params = EnvParams.from_kwargs({**SHORT_SERVO, "joint_torque_limits": 30.0})
    vec = PhysicsVectorEnv(2, params)
    single = PA10CircleTrackingEnv.from_params(params)
    obs, _ = vec.reset(seed=5)
    start = obs.copy()
    one, _ = single.reset(seed=5)
    np.testing.assert_array_equal(obs[0], one)
    actions = np.array([single.rate_to_action(0.1), single.rate_to_action(0.3)], dtype=np.float32)  # 0.1, 0.3 rad/s
    for _ in range(10):
        obs, rewards, _, _, infos = vec.step(actions)
        one, reward, *_ = single.step(actions[0])
    np.testing.assert_array_equal(obs[0], one)
    assert rewards[0] == reward and infos["distance_m"][1] > infos["distance_m"][0]
    assert vec.joint_torque_limits_nm.shape == (6, 2) and np.all(vec.joint_torque_limits_nm == 30.0)
    restarted, _ = vec.reset(options={"reset_mask": np.array([False, True])})
    np.testing.assert_array_equal(restarted[0], obs[0])  # row 0 kept its state
    np.testing.assert_array_equal(restarted[1], start[1])  # row 1 is at the (noise-free) start again
    vec.close()


def test_the_servo_id_makes_it_with_its_cap_and_no_cap_is_inf() -> None:
    vec = gym.make_vec(MATCHED_TORQUE_SERVO_ID, num_envs=2, vectorization_mode="vector_entry_point", accelerator="numba")
    cap = vec.unwrapped.params.joint_torque_limits_nm
    np.testing.assert_array_equal(vec.unwrapped.joint_torque_limits_nm, np.column_stack([cap, cap]))
    vec.close()
    free = PhysicsVectorEnv(1, EnvParams.from_kwargs({**SHORT_SERVO, "joint_torque_limits": None}))
    assert np.all(free.joint_torque_limits_nm == math.inf)


@pytest.mark.parametrize("n", [0, -1, 1.5, True])
def test_a_bad_size_is_refused_by_value(n: object) -> None:
    with pytest.raises(NmGymError, match="num_envs must be a positive integer"):
        PhysicsVectorEnv(n, EnvParams.from_kwargs(SHORT_SERVO))  # type: ignore[arg-type]
