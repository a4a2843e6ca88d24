"""Property-based tests: any argument value builds a sound env or raises NmGymError naming it.

Each example changes one constructor argument from a short-episode base (or one action), so
an error must name that argument. Few examples and short episodes keep this fast.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams

BASE = {"duration": 0.5, "ramp_time": 0.1}
_STEPS = 10

_junk = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=5),
    st.just("pa10"),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=8),
    st.lists(st.floats(-1e3, 1e3), max_size=8).map(np.array),
    st.floats(allow_nan=True, allow_infinity=True).map(np.float64),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**6), max_value=10**6),
)
_reasonable = {
    "radius": st.floats(0.01, 0.4),
    "duration": st.sampled_from([0.2, 0.25, 0.5, 1.0]),
    "ramp_time": st.floats(0.0, 0.3),
    "kp": st.floats(0.0, 80.0),
    "initial_qpos_deg": st.lists(st.floats(-90.0, 90.0), min_size=7, max_size=7).map(lambda q: [*q[:2], 0.0, *q[3:]]),
    "initial_qpos_noise_deg": st.floats(0.0, 12.0),
    "control_dt": st.sampled_from([0.01, 0.025, 0.05, 0.1, 0.03]),
    "n_substeps": st.integers(-1, 5),
    "max_path_rate": st.floats(0.0, 10.0),
    "singular_joint_speed": st.floats(0.0, 200.0),
    "max_tracking_error_m": st.one_of(st.none(), st.floats(0.0, 0.1)),
    "joint_speed_limits": st.one_of(st.just("pa10"), st.none(), st.floats(0.0, 10.0)),
    "joint_torque_limits": st.one_of(st.just("pa10"), st.none(), st.floats(0.0, 200.0)),
    "path_shape": st.sampled_from(["circle", "ellipse", "oval"]),
    "ellipse_ratio": st.floats(0.05, 12.0),
    "singular_distance_m": st.one_of(st.none(), st.floats(-0.01, 0.3)),
    "start_phase_rad": st.floats(-7.0, 7.0),
    "limit_mode": st.sampled_from(["terminate", "cost", "soft"]),
    "width": st.integers(-5, 10_000),
    "height": st.integers(-5, 10_000),
}


@st.composite
def one_argument(draw: st.DrawFn) -> tuple[str, object]:
    name = draw(st.sampled_from(EnvParams.field_names()))
    value = draw(_reasonable[name] | _junk) if name in _reasonable else draw(_junk)
    return name, value


def _check_episode(env: PA10CircleTrackingEnv, actions: list[float]) -> None:
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(np.array([a], dtype=np.float32))
        assert env.observation_space.contains(obs), obs
        assert math.isfinite(reward) and not truncated
        assert all(math.isfinite(v) for v in info.values() if isinstance(v, float))
        if terminated:
            assert info["time_s"] <= env.params.duration + 1e-9
            break
    assert all(isinstance(info[f], bool) for f in LIMIT_FLAGS)


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(one_argument(), st.lists(st.floats(-1.5, 1.5), min_size=_STEPS, max_size=_STEPS))
def test_any_argument_builds_a_sound_env_or_is_refused_by_name(arg: tuple[str, object], actions: list[float]) -> None:
    name, value = arg
    kwargs = {**BASE, name: value}
    try:
        env = PA10CircleTrackingEnv(**kwargs)
    except NmGymError as exc:
        assert name in str(exc), (name, value, str(exc))
        return
    except Exception as exc:  # anything else is a bug
        pytest.fail(f"{name}={value!r} raised {type(exc).__name__}: {exc}")
    try:
        _check_episode(env, actions)
    except NmGymError as exc:  # only a noisy start that never passes may refuse to reset
        assert name == "initial_qpos_noise_deg" and name in str(exc), (name, value, str(exc))


_ACTIONS = st.one_of(
    _junk,
    st.floats(-3.0, 3.0),
    st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=1),
    st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=1).map(np.array),
    st.lists(st.floats(allow_nan=True, width=32), min_size=0, max_size=3).map(lambda v: np.array(v, dtype=np.float32)),
    st.text(max_size=4).map(lambda s: np.array([s])),
)


@settings(max_examples=60, deadline=None)
@given(st.lists(_ACTIONS, min_size=1, max_size=4))
def test_any_action_steps_soundly_or_is_refused_naming_action(actions: list[object]) -> None:
    env = _ACTION_ENV
    env.reset(seed=0)
    for action in actions:
        try:
            obs, reward, terminated, _, _info = env.step(action)
        except NmGymError as exc:
            assert "action" in str(exc) or "reset" in str(exc), str(exc)
            continue
        except Exception as exc:
            pytest.fail(f"step({action!r}) raised {type(exc).__name__}: {exc}")
        assert env.observation_space.contains(obs) and math.isfinite(reward)
        if terminated:
            env.reset(seed=0)


_ACTION_ENV = PA10CircleTrackingEnv(duration=0.5, ramp_time=0.1)
