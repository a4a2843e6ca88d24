"""The one-step safety layer (nm_gym.train.safety.LimitShield)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import nm_gym
from nm_gym.errors import NmGymError
from nm_gym.train.safety import LimitShield, layer_alone, restore, snapshot

SHORT = {"duration": 10.0, "ramp_time": 2.0}


def test_a_trial_step_that_is_undone_leaves_the_episode_as_if_never_tried() -> None:
    env = gym.make(nm_gym.ENV_ID, **SHORT).unwrapped
    ref = gym.make(nm_gym.ENV_ID, **SHORT).unwrapped
    env.reset(seed=0)
    ref.reset(seed=0)
    action = ref.rate_to_action(0.2)
    for _ in range(150):
        saved = snapshot(env)
        env.step(env.rate_to_action(0.35))  # a trial, then undone
        restore(env, saved)
        obs, reward, *_, info = env.step(action)
        ref_obs, ref_reward, *_, ref_info = ref.step(action)
        # The kinematics' scratch state is the trial's: the next step agrees to rounding, not bit for bit.
        assert np.array_equal(obs, ref_obs) and reward == pytest.approx(ref_reward, rel=1e-12, abs=1e-15)
        for key in ("peak_joint_torque_nm", "work_j", "distance_m"):
            assert info[key] == pytest.approx(ref_info[key], rel=1e-12)


def test_the_layer_passes_steps_that_keep_the_limits_and_projects_a_jump_that_does_not() -> None:
    cap = 0.3
    shielded = LimitShield(gym.make(nm_gym.ENV_ID, **SHORT, joint_torque_limits=cap))
    plain = gym.make(nm_gym.ENV_ID, **SHORT, joint_torque_limits=cap)
    shielded.reset(seed=0)
    plain.reset(seed=0)
    slow = plain.unwrapped.rate_to_action(0.05)
    for _ in range(60):  # far under the cap: the layer changes nothing
        a, b = shielded.step(slow), plain.step(slow)
        assert np.array_equal(a[0], b[0]) and not a[4]["shield_active"] and a[4]["shield_trials"] == 1
    jump = plain.unwrapped.rate_to_action(3.0)  # a command jump: its acceleration breaks the cap at once
    _, _, terminated, _, info = plain.step(jump)
    assert terminated and info["joint_torque_limit"]
    _, _, terminated, _, info = shielded.step(jump)
    assert info["shield_active"] and not terminated and not info["joint_torque_limit"]
    assert 0.05 < info["shield_command_rad_s"] < 3.0
    assert max(shielded.unwrapped.tracker.metrics.interval_peak_torques_nm) <= cap


def test_the_layer_alone_at_full_speed_cannot_brake_in_time() -> None:
    # One step of look-ahead: a speed already too high for the cap near P is not saved.
    m = layer_alone()
    assert m["joint_torque_limit"] and m["duration_s"] < 10.0 and m["shield_steps"] >= 1


@pytest.mark.parametrize(("kwargs", "name"), [({"margin": 0.6}, "margin"), ({"bisections": 0}, "bisections"), ({"torque_cap_nm": -1.0}, "torque_cap_nm")])
def test_bad_arguments_are_named(kwargs: dict, name: str) -> None:
    with pytest.raises(NmGymError, match=name):
        LimitShield(gym.make(nm_gym.ENV_ID), **kwargs)
