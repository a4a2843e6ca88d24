"""The cap as a cost and PPO-Lagrangian (nm_gym.train.lagrangian): the dual step, the cost, the shaped reward, the saved state."""

from __future__ import annotations

import numpy as np
import pytest

from nm_gym.benchmarks import MATCHED_TORQUE_ID
from nm_gym.errors import NmGymError
from nm_gym.model import JOINT_SPEED_LIMITS_RAD_S
from nm_gym.train.envs import make_benchmark_env
from nm_gym.train.lagrangian import BatchPeakTorqueCost, LagrangeMultiplier, PeakTorqueCost, relative_excess

SHORT = {"duration": 10.0, "ramp_time": 2.0}  # a 200-step episode of the matched-torque physics


def test_multiplier_rises_above_the_budget_and_falls_to_zero_below() -> None:
    lam = LagrangeMultiplier(value=1.0, lr=10.0, cost_limit=0.02)
    assert lam.update([0.1, 0.3]) == pytest.approx(1.0 + 10.0 * 0.18)  # mean 0.2, 0.18 above the budget
    assert lam.update([0.0, 0.0]) == pytest.approx(2.8 - 10.0 * 0.02)
    for _ in range(100):
        lam.update([0.0])
    assert lam.value == 0.0  # clipped at 0, never negative
    assert lam.update([]) == 0.0 and len(lam.history) == 102  # no episode ended: no step
    assert LagrangeMultiplier(value=1.0, lr=100.0, cost_limit=0.0, max_value=5.0).update([1.0]) == 5.0
    for kwargs, name in (
        ({"value": -1.0}, "value"),
        ({"lr": 0.0}, "lr"),
        ({"cost_limit": -0.1}, "cost_limit"),
        ({"max_value": 0.5}, "max_value"),
    ):
        with pytest.raises(NmGymError, match=name):
            LagrangeMultiplier(**{"value": 1.0, "lr": 1.0, "cost_limit": 0.0, **kwargs})


def test_the_multipliers_state_round_trips_and_a_bad_one_is_named() -> None:
    lam = LagrangeMultiplier(value=2.0, lr=10.0, cost_limit=0.02, max_value=50.0)
    lam.update([0.3])
    other = LagrangeMultiplier(value=2.0, lr=10.0, cost_limit=0.02, max_value=50.0)
    other.restore(lam.state(), "here")
    assert (other.value, other.history) == (lam.value, lam.history)
    for bad in (
        {"value": -1, "history": []},
        {"value": 1e9, "history": []},
        {"value": 1.0},
        {"value": 1.0, "history": [["x", 1]]},
        [1.0],
    ):
        with pytest.raises(NmGymError, match="here"):
            other.restore(bad, "here")


def _cost_env(fraction: float, multiplier: float) -> PeakTorqueCost:
    speeds = [float(fraction * v) for v in JOINT_SPEED_LIMITS_RAD_S]
    return PeakTorqueCost(
        make_benchmark_env(MATCHED_TORQUE_ID, **SHORT, limit_mode="cost", joint_speed_limits=speeds),
        multiplier,
        fraction,
    )


def test_the_cost_is_the_growth_of_the_peaks_excess_and_shapes_the_reward() -> None:
    env = _cost_env(0.5, 2.0)
    env.reset(seed=0)
    cap = 0.5 * float(np.min(env.unwrapped.params.joint_torque_limits_nm))
    assert env.cap_nm == cap  # read from the benchmark's own cap
    action = env.unwrapped.rate_to_action(0.6)  # fast enough to pass half the cap
    total, done, speed_peak = 0.0, False, 0.0
    while not done:
        _, reward, terminated, truncated, info = env.step(action)
        assert info["cost"] >= 0.0
        assert reward == pytest.approx(info["reward_unconstrained"] - 2.0 * info["cost"])
        total += info["cost"]
        speed_peak = max(speed_peak, info["cost_speed"])
        done = terminated or truncated
    assert info["episode_cost"] == pytest.approx(total)
    assert info["peak_joint_torque_nm"] > cap  # not cut at the cap: charged
    assert info["episode_cost"] == pytest.approx(relative_excess(info["peak_joint_torque_nm"], cap) + speed_peak)
    assert speed_peak > 0.0  # half the speed limits are passed too, and charged as a running peak
    with pytest.raises(NmGymError, match="multiplier"):
        env.set_multiplier(-1.0)
    with pytest.raises(NmGymError, match="limit_mode"):  # in terminate mode the cap would end the episode first
        PeakTorqueCost(make_benchmark_env(MATCHED_TORQUE_ID), 1.0, 0.9)
    with pytest.raises(NmGymError, match="cap_fraction"):
        _cost_env(1.5, 1.0)


def test_under_the_cost_fraction_nothing_is_charged() -> None:
    env = _cost_env(0.99, 20.0)
    env.reset(seed=0)
    action = env.unwrapped.rate_to_action(0.15)  # slow: far under the cap and the speed limits
    done = False
    while not done:
        _, reward, terminated, truncated, info = env.step(action)
        assert info["cost"] == 0.0 and reward == info["reward_unconstrained"]
        done = terminated or truncated
    assert info["episode_cost"] == 0.0


def test_the_batched_cost_is_the_wrappers_row_by_row_to_the_bit() -> None:
    """BatchPeakTorqueCost on peaks and speed excesses of three rows, each against its own PeakTorqueCost (the same info stream)."""
    rng = np.random.default_rng(4)
    caps = np.array([0.7, 0.5, 0.9])
    batch = BatchPeakTorqueCost(3, 20.0, 0.98)
    singles = []
    for cap in caps:
        single = PeakTorqueCost.__new__(PeakTorqueCost)  # the wrapper's arithmetic on a scripted info stream
        single.cap_fraction, single.multiplier = 0.98, 20.0
        single.cap_nm = 0.98 * float(cap)
        singles.append(single)
    peaks, speed = rng.uniform(0.3, 0.6, 3), np.zeros(3)
    batch.reset(np.arange(3), caps, peaks)
    for single, peak in zip(singles, peaks):
        single._excess, single._speed_excess, single._episode_cost = (
            relative_excess(float(peak), single.cap_nm),
            0.0,
            0.0,
        )
    for t in range(300):
        peaks = peaks + rng.exponential(0.002, 3) * (rng.random(3) < 0.3)  # running peaks: never fall
        speed = rng.exponential(0.01, 3) * (rng.random(3) < 0.2)
        rewards = rng.normal(0.01, 0.001, 3)
        cost = batch.step(peaks, speed)
        shaped = batch.penalised(rewards, cost)
        for i, single in enumerate(singles):
            excess = relative_excess(float(peaks[i]), single.cap_nm)
            speed_excess = max(single._speed_excess, float(speed[i]))
            c = (excess - single._excess) + (speed_excess - single._speed_excess)
            single._excess, single._speed_excess = excess, speed_excess
            single._episode_cost += c
            assert cost[i] == c and batch.episode_cost[i] == single._episode_cost
            assert shaped[i] == float(rewards[i]) - single.multiplier * c
        if t == 150:  # row 1 starts over
            batch.reset(np.array([1]), caps, peaks)
            singles[1]._excess, singles[1]._speed_excess, singles[1]._episode_cost = (
                relative_excess(float(peaks[1]), singles[1].cap_nm),
                0.0,
                0.0,
            )
    assert batch.episode_cost.min() > 0.0  # the stream passed every cap
    batch.set_multiplier(3.0, [2])
    assert batch.multiplier.tolist() == [20.0, 20.0, 3.0]
    with pytest.raises(NmGymError, match="cap"):
        batch.reset(np.array([0]), np.array([np.inf, 1.0, 1.0]), peaks)
    with pytest.raises(NmGymError, match="cap_fraction"):
        BatchPeakTorqueCost(2, 1.0, 0.0)
    with pytest.raises(NmGymError, match="multiplier"):
        batch.set_multiplier(-1.0)
