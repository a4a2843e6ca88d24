"""The residual law and the observation features (nm_gym.train.residual), against their independent sources."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import nm_gym
from nm_gym import references
from nm_gym.benchmarks import MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, OBS_INDEX
from nm_gym.errors import NmGymError
from nm_gym.model import JOINT_SPEED_LIMITS_RAD_S
from nm_gym.policies import NaturalMotionPower
from nm_gym.rollout import make_env, rollout
from nm_gym.tasks import Task, TaskDistribution
from nm_gym.train.config import make_config
from nm_gym.train.envs import make_agent_env
from nm_gym.train.residual import (
    ObservationFeatures,
    ResidualLaw,
    family_task_of_observation,
    resolve_base,
    task_nm_power_gain,
)


def _law(**overrides: object) -> ResidualLaw:
    kwargs: dict = {
        "p": 0.3,
        "k": 4.0,
        "fraction": 0.95,
        "log_gain_step": 0.02,
        "log_gain_min": math.log(0.25),
        "log_gain_max": math.log(8.0),
        "smoothing": 0.2,
    }
    return ResidualLaw(**{**kwargs, **overrides})


def test_the_zero_action_is_the_base_nm_p_schedule_step_for_step() -> None:
    config = resolve_base(make_config("ars"))
    entry = references.entries("matched_torque")[0]["nm_p_star"]
    assert (config.nm_power_p, config.nm_power_k) == (
        entry["p"],
        entry["k"],
    )  # the references' NM-p*, written into the config
    env = make_agent_env(config)
    base = NaturalMotionPower(config.nm_gain_fraction * entry["k"], entry["p"])
    env.reset(seed=0)
    for _ in range(300):
        expected = base.predict(env.raw_observation)[0]
        _, _, _, _, info = env.step(np.zeros(1, np.float32))
        assert info["command_rad_s"] == env.unwrapped.action_to_rate(expected)  # the env received NM-p's action
    env.close()


def test_with_a_ramp_floor_the_zero_action_is_the_power_law_with_its_ramp_divided_out() -> None:
    config = resolve_base(make_config("ars", {"ramp_floor": 0.125}))
    env = make_agent_env(config)
    base = NaturalMotionPower(config.nm_gain_fraction * config.nm_power_k, config.nm_power_p, ramp_floor=0.125)
    env.reset(seed=0)
    rates = []
    for _ in range(300):  # 15 s: the whole start ramp, through rho = 1/8 at 3.4 s
        expected = base.predict(env.raw_observation)[0]
        _, _, _, _, info = env.step(np.zeros(1, np.float32))
        assert info["command_rad_s"] == env.unwrapped.action_to_rate(expected)
        rates.append(info["command_rad_s"])
    assert max(rates) > 7.0 * rates[-1] > 0.0  # the command was up to 8x the base's at the ramp's start
    env.close()


def test_the_log_gain_follows_the_target_low_passed_and_rate_limited() -> None:
    law = _law()
    obs = np.zeros((1, 23), np.float32)
    obs[0, OBS_INDEX["det_j_scaled"]] = 1.1  # det J = 0.011 m^3
    law.reset(obs)
    target = math.log(8.0)
    for _ in range(400):
        before = law.log_gain[0]
        law.act(obs, [[1.0]])
        change = law.log_gain[0] - before
        assert change == pytest.approx(min(0.2 * (target - before), 0.02))  # the low pass, then the rate limit
    assert law.log_gain[0] == pytest.approx(target, abs=1e-6)
    det_j = 0.011
    assert law.command_rad_s[0] == pytest.approx(0.95 * 4.0 * det_j**0.7 * math.exp(law.log_gain[0]))
    for _ in range(400):  # the action -1 targets log_gain_min; l never leaves its range
        law.act(obs, [[-5.0]])
    assert law.log_gain[0] == pytest.approx(math.log(0.25), abs=1e-6) and law.log_gain[0] >= math.log(0.25)
    with pytest.raises(NmGymError, match="finite"):
        law.act(obs, [[math.nan]])


def test_the_ramp_floor_divides_the_ramp_out_of_the_command_and_zero_leaves_it() -> None:
    obs = np.zeros((4, 23), np.float32)
    obs[:, OBS_INDEX["det_j_scaled"]] = 1.1  # det J = 0.011 m^3
    rho = np.array([0.0, 0.05, 0.5, 1.0], np.float32)
    obs[:, OBS_INDEX["ramp_factor"]] = rho
    plain, divided = _law(), _law(ramp_floor=0.1)
    for law in (plain, divided):
        law.reset(obs)
        law.act(obs, np.zeros((4, 1)))
    base = 0.95 * 4.0 * 0.011**0.7
    np.testing.assert_allclose(plain.command_rad_s, base, rtol=1e-6)  # the ramp is the env's, not the law's
    floor_or_rho = np.maximum(rho.astype(np.float64), 0.1)
    np.testing.assert_allclose(divided.command_rad_s, base / floor_or_rho, rtol=1e-6)
    # The env runs qdot* = rho c: the base's own rate from rho = floor on, rest at rho = 0.
    np.testing.assert_allclose(rho * divided.command_rad_s, base * np.array([0.0, 0.5, 1.0, 1.0]), rtol=1e-6)
    for bad in (-0.1, 1.5, math.nan):
        with pytest.raises(NmGymError, match="ramp_floor"):
            _law(ramp_floor=bad)


def test_the_exponent_offset_turns_the_base_into_the_power_law_at_p_plus_e_with_the_start_s_command() -> None:
    law = _law(exponent_offset_min=-0.2, exponent_offset_max=0.6, exponent_offset_step=0.01)
    assert law.n_actions == 2
    obs = np.zeros((1, 23), np.float32)
    obs[0, OBS_INDEX["det_j_scaled"]] = 2.0  # det J_0 = 0.02 m^3
    law.reset(obs)
    law.act(obs, [[0.0, 1.0]])
    assert law.exponent_offset[0] == pytest.approx(0.01)  # 0.2 x 0.6 = 0.12, then the rate limit 0.01
    for _ in range(400):
        law.act(obs, [[0.0, 1.0]])
    assert law.exponent_offset[0] == pytest.approx(0.6, abs=1e-9)
    det_j_0 = float(np.float32(2.0)) * DET_J_SCALE_M3
    # At the start's det J the offset changes nothing.
    assert law.command_rad_s[0] == pytest.approx(0.95 * 4.0 * det_j_0**0.7)
    near_p = obs.copy()
    near_p[0, OBS_INDEX["det_j_scaled"]] = -0.05  # det J = -5e-4 m^3, past P
    law.act(near_p, [[0.0, 1.0]])
    det_j = float(np.float32(-0.05)) * DET_J_SCALE_M3
    expected = 0.95 * 4.0 * -(abs(det_j) ** 0.7) * (abs(det_j) / det_j_0) ** -0.6
    assert law.command_rad_s[0] == pytest.approx(expected)
    # which is NM-p at p + e = 0.9 with the gain that gives the start's command.
    assert law.command_rad_s[0] == pytest.approx(-0.95 * 4.0 * det_j_0**0.6 * abs(det_j) ** 0.1)
    for _ in range(400):  # the action -1 targets exponent_offset_min
        law.act(obs, [[0.0, -3.0]])
    assert law.exponent_offset[0] == pytest.approx(-0.2, abs=1e-9)
    with pytest.raises(NmGymError, match="2 action"):
        law.act(obs, [[0.0]])


def test_an_exponent_bias_makes_a_one_action_law_the_power_law_at_p_plus_b_until_the_next_reset() -> None:
    law = _law()  # p = 0.3, one action
    obs = np.zeros((2, 23), np.float32)
    obs[:, OBS_INDEX["det_j_scaled"]] = 2.0
    law.reset(obs)
    law.set_exponent_bias(1, 0.4)
    later = obs.copy()
    later[:, OBS_INDEX["det_j_scaled"]] = 0.1
    law.act(later, np.zeros((2, 1)))
    det_j_0, det_j = (float(np.float32(x)) * DET_J_SCALE_M3 for x in (2.0, 0.1))
    plain = 0.95 * 4.0 * det_j**0.7
    assert law.command_rad_s[0] == plain  # row 0 has no bias: the base bit for bit
    assert law.command_rad_s[1] == pytest.approx(0.95 * 4.0 * det_j_0**0.4 * det_j**0.3)  # p + b = 0.7
    law.reset(obs, [False, True])
    law.act(later, np.zeros((2, 1)))
    assert law.command_rad_s[1] == plain  # a reset clears the bias
    for bad in (0.7, -0.31, math.nan):
        with pytest.raises(NmGymError, match="bias"):
            law.set_exponent_bias(0, bad)


def test_with_no_exponent_offset_the_law_has_one_action_and_bad_offsets_are_refused() -> None:
    assert _law().n_actions == 1
    with pytest.raises(NmGymError, match="1 action"):
        _law().act(np.zeros((1, 23), np.float32), [[0.0, 0.0]])
    for bad in ({"exponent_offset_min": 0.1}, {"exponent_offset_max": -0.1}, {"exponent_offset_step": 0.0}):
        with pytest.raises(NmGymError, match="exponent_offset"):
            _law(**bad)
    with pytest.raises(NmGymError, match=r"p \+ e"):
        _law(exponent_offset_max=0.7)  # p = 0.3: p + e would reach 1
    with pytest.raises(NmGymError, match=r"p \+ e"):
        _law(exponent_offset_min=-0.4)
    with pytest.raises(NmGymError, match=r"p \+ e"):
        make_config("ppo", {"nm_power_p": 0.2, "exponent_offset_min": -0.3})
    config = make_config("ppo", {"exponent_offset_min": -0.2, "exponent_offset_max": 0.6})
    assert config.n_actions == 2 and make_config("ppo").n_actions == 1


def test_a_two_action_agent_env_steers_the_exponent_and_its_zero_action_is_the_base() -> None:
    base = resolve_base(make_config("ars"))  # NM-p* (p = 0.404) from the references
    config = base.replace(exponent_offset_min=-0.1, exponent_offset_max=0.5)
    one = make_agent_env(base)
    two = make_agent_env(config)
    assert two.action_space.shape == (2,) and one.action_space.shape == (1,)
    one.reset(seed=0)
    two.reset(seed=0)
    for _ in range(200):  # the zero action: e stays 0, the same commands bit for bit
        _, _, _, _, info_one = one.step(np.zeros(1, np.float32))
        _, _, _, _, info_two = two.step(np.zeros(2, np.float32))
        assert info_two["command_rad_s"] == info_one["command_rad_s"]
    one.close()
    two.close()


def test_rows_of_a_batch_are_independent_episodes() -> None:
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1.0, 1.0, (3, 23)).astype(np.float32)
    obs[:, OBS_INDEX["det_j_scaled"]] = [1.0, 0.5, 2.0]
    batch, singles = _law(), [_law() for _ in range(3)]
    batch.reset(obs)
    for i, law in enumerate(singles):
        law.reset(obs[i : i + 1])
    for t in range(50):
        actions = rng.uniform(-1.0, 1.0, (3, 1))
        if t == 20:  # row 1 starts a new episode, the others carry on
            batch.reset(obs, [False, True, False])
            singles[1].reset(obs[1:2])
        out = batch.act(obs, actions)
        expected = np.concatenate([law.act(obs[i : i + 1], actions[i : i + 1]) for i, law in enumerate(singles)])
        np.testing.assert_array_equal(out, expected)
    with pytest.raises(NmGymError, match="every row"):
        batch.reset(obs[:2], [True, False])


def test_features_drop_fields_and_add_the_phase_harmonics() -> None:
    features = ObservationFeatures(30, ["tracking_error", "work"], 3)
    rng = np.random.default_rng(1)
    obs = rng.uniform(-1.0, 1.0, (4, 30)).astype(np.float32)
    q = rng.uniform(-math.pi, math.pi, 4)
    obs[:, OBS_INDEX["cos_q_star"]], obs[:, OBS_INDEX["sin_q_star"]] = np.cos(q), np.sin(q)
    out = features(obs)
    assert out.shape == (4, 23 - 2 + 7 + 4) and out.dtype == np.float32
    kept = [i for name, i in OBS_INDEX.items() if name not in ("tracking_error", "work")]
    np.testing.assert_array_equal(out[:, : len(kept)], obs[:, kept])
    np.testing.assert_array_equal(out[:, len(kept) : len(kept) + 7], obs[:, 23:])  # the family's task fields stay
    c, s = obs[:, OBS_INDEX["cos_q_star"]].astype(float), obs[:, OBS_INDEX["sin_q_star"]].astype(float)
    np.testing.assert_allclose(
        out[:, -4:], np.column_stack([c * c - s * s, 2 * s * c, 4 * c**3 - 3 * c, 3 * s - 4 * s**3]), atol=1e-6
    )
    np.testing.assert_array_equal(out, np.stack([features.row(r) for r in obs]))  # a row does not depend on its batch
    with pytest.raises(NmGymError, match="unknown"):
        ObservationFeatures(23, ["no_such"], 1)


def test_the_family_observation_states_its_task_exactly() -> None:
    env = gym.make(PATH_FAMILY_ID, task_set="validation")
    for index in range(0, 24, 3):
        obs, info = env.reset(options={"task_index": index})
        assert family_task_of_observation(obs) == Task.from_dict(info["task"])
    rng = np.random.default_rng(5)
    drawn = TaskDistribution().sample(rng)
    obs, info = env.reset(options={"task": drawn})
    assert family_task_of_observation(obs) == drawn
    env.close()
    with pytest.raises(NmGymError, match="fields"):
        family_task_of_observation(np.zeros(23))


def test_the_probe_gain_puts_nm_p_at_the_cap_or_a_speed_limit() -> None:
    task = Task.from_dict(references.entries("validation")[1]["task"])
    k = task_nm_power_gain(task, 0.2)
    env = make_env({**task.env_kwargs(), "joint_torque_limits": None, "joint_speed_limits": None})
    series = rollout(env, NaturalMotionPower.from_env(env, k, 0.2), seed=0, record_series=True)
    torque = series.metrics.peak_joint_torque_nm / task.torque_cap_nm
    assert series.series is not None
    speed = float(np.max(np.max(np.abs(series.series.joint_speed_rad_s), axis=0) / JOINT_SPEED_LIMITS_RAD_S[:6]))
    assert max(torque, speed) == pytest.approx(1.0, abs=0.05)  # the probe rule's tolerance: 2 % per probe, 3 probes
    assert task_nm_power_gain(task, 0.2) == k  # cached, the same number
    with pytest.raises(NmGymError, match="p must"):
        task_nm_power_gain(task, 1.0)


def test_the_matched_torque_base_needs_no_probe_and_the_family_law_needs_a_task() -> None:
    assert resolve_base(make_config("ppo")).nm_power_p == 0.2  # p given: nothing resolved, k per task
    assert ResidualLaw.from_config(resolve_base(make_config("ars"))).k is not None
    assert nm_gym.MATCHED_TORQUE_ID == MATCHED_TORQUE_ID
    with pytest.raises(NmGymError, match="task_of_observation"):
        _law(k=None)
    with pytest.raises(NmGymError, match="resolve_base"):
        ResidualLaw.from_config(make_config("ars"))


def _scalar_law_step(law: ResidualLaw, state: list[float], action: float, det_j_scaled: float) -> np.float32:
    """One row of the law as it was written before the batch form (Python floats, libm), the reference of its numbers."""
    x = min(max(action, -1.0), 1.0)
    target = x * law.log_gain_max if x >= 0.0 else -x * law.log_gain_min
    x = min(max(law.smoothing * (target - state[0]) / law.log_gain_step, -1.0), 1.0)
    state[0] = min(max(state[0] + law.log_gain_step * x, law.log_gain_min), law.log_gain_max)
    det_j = det_j_scaled * DET_J_SCALE_M3
    base = det_j if law.p == 0.0 else math.copysign(abs(det_j) ** (1.0 - law.p), det_j)
    command = state[1] * base * math.exp(state[0])
    return np.float32(min(max((command - law._offset) / law._scale, -1.0), 1.0))


@pytest.mark.parametrize("p", [0.0, 0.3])
def test_the_batch_law_is_the_scalar_law_bit_for_bit_and_a_row_does_not_depend_on_its_batch(p: float) -> None:
    rng = np.random.default_rng(2)
    law, one = _law(p=p), _law(p=p)
    obs = rng.normal(size=(16, 23)).astype(np.float32)
    law.reset(obs)
    one.reset(obs[5:6])
    # The gain takes the start's branch: the sign of det J at each row's first observation.
    branch = lambda row: -1.0 if row[OBS_INDEX["det_j_scaled"]] < 0.0 else 1.0  # noqa: E731
    states = [[0.0, 0.95 * 4.0 * branch(obs[i])] for i in range(16)]
    assert {s[1] > 0.0 for s in states} == {True, False}  # both branches in the batch
    for t in range(600):
        obs = rng.normal(size=(16, 23)).astype(np.float32)
        actions = rng.uniform(-1.5, 1.5, (16, 1))
        if t % 97 == 13:
            starts = rng.random(16) < 0.4
            law.reset(obs, starts)
            for i in np.flatnonzero(starts):
                states[i][0], states[i][1] = 0.0, 0.95 * 4.0 * branch(obs[i])
            if starts[5]:
                one.reset(obs[5:6])
        out = law.act(obs, actions)
        expected = [
            _scalar_law_step(law, states[i], float(actions[i, 0]), float(obs[i, OBS_INDEX["det_j_scaled"]]))
            for i in range(16)
        ]
        np.testing.assert_array_equal(out[:, 0], np.array(expected, dtype=np.float32))
        np.testing.assert_array_equal(one.act(obs[5:6], actions[5:6]), out[5:6])
    assert law.log_gain.tolist() == [s[0] for s in states]
