"""The training pipeline on the native vector env (nm_gym.train.vec_env) against SB3's DummyVecEnv of single envs.

The reference is today's path: ``ShallowInfoDummyVecEnv`` (SB3's ``DummyVecEnv``, bit for bit)
of ``Monitor(AgentEnv(PeakTorqueCost(gym.make(id))))``. The same seeds and actions must give
every row the same observations, rewards, dones, infos (keys, types and values), terminal
observations and episode records, episode ends and autoresets included.

Tolerances: the vector env's own against its single envs (``tests/test_vector_env.py``): values
within ``RTOL = 1e-9`` relative, or an absolute floor near 0 (the rounding noise of quantities
that are 0 at rest, measured there); observations within one float32 spacing or the field's
floor; a phase harmonic ``cos(j q*)`` within ``2 j`` float32 spacings of 1 (it is computed from
the float32 ``cos q*, sin q*``, each within one spacing). The pipeline adds: the cost (a peak's
relative excess over ~0.7 N m, floor ``1e-10`` as the env's own cost), the learner's reward
``r - lambda c`` (floor ``2e-11 + lambda 1e-10``) and the Monitor's ``r``, which both round to 6
decimals (one unit of the 6th decimal apart at most).
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.monitor import Monitor

import nm_gym
from nm_gym.benchmarks import CONFIGURABLE_ENV_ID, MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.envs.circle_tracking import OBSERVATION_FIELDS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.train.config import TrainConfig, make_config
from nm_gym.train.envs import (
    ShallowInfoDummyVecEnv,
    make_agent_vec_env,
    make_env_fn,
    record_keywords,
    resolve_vec_env,
)
from nm_gym.train.lagrangian import BatchPeakTorqueCost
from nm_gym.train.residual import N_BASE_FIELDS, ObservationFeatures, ResidualLaw, resolve_base
from nm_gym.train.vec_env import AgentVecEnv, has_native_vector_env, make_native_vector_env, row_infos
from nm_gym.vector import PA10CircleTrackingVectorEnv, SubEnvTask

RTOL = 1e-9
_ANGLE, _RATE, _TORQUE = 1e-13, 1e-12, 1e-11
# The vector env's floors (tests/test_vector_env.py), and the pipeline's own keys.
FLOORS: dict[str, float] = {
    "time_s": 0.0, "q_star_rad": _ANGLE, "path_rate_rad_s": _RATE, "path_speed_m_s": _RATE, "command_rad_s": 0.0,
    "det_j": 1e-15, "tip_position_m": _ANGLE, "joint_speed_rad_s": _RATE, "joint_torque_nm": _TORQUE,
    "distance_m": _ANGLE, "peak_joint_speed_rad_s": _RATE, "peak_joint_torque_nm": _TORQUE, "work_j": _TORQUE,
    "max_tracking_error_m": 1e-14, "min_abs_det_j": 1e-15, "wrist_axis_distance_m": _ANGLE,
    "min_wrist_axis_distance_m": _ANGLE, "cost": 1e-10, "cost_torque": 1e-10, "cost_speed": 1e-10,
    "reward_distance": _ANGLE, "reward_torque": _TORQUE, "reward_work": _TORQUE, "reward_speed": _RATE,
    "reward_violation": 0.0, "score": 1e-12, "reward_unconstrained": 2 * _TORQUE, "episode_cost": 1e-10,
}  # fmt: skip
# Per base observation field, the floor of its source (tests/test_vector_env.py's _OBS_FLOORS); the family's task fields: data, but peak / cap.
_BASE_OBS_FLOORS = (
    [_ANGLE] * 6 + [_RATE] * 6 + [_ANGLE, _ANGLE, _ANGLE, 1e-13, 0.0, 0.0, 0.0, _RATE, _TORQUE, 1e-11, _TORQUE]
)
_TASK_OBS_FLOORS = [0.0, _TORQUE, 0.0, 0.0, 0.0, 0.0, 0.0]
assert len(_BASE_OBS_FLOORS) == len(OBSERVATION_FIELDS)
# A peak's joint is noise below this (a peak of rounding at rest).
_JOINT_NAME_FLOOR = {"peak_joint_speed_joint": ("peak_joint_speed_rad_s", 1e3 * _RATE),
                     "peak_joint_torque_joint": ("peak_joint_torque_nm", 1e3 * _TORQUE)}  # fmt: skip
_EPS32 = float(np.finfo(np.float32).eps)
SHORT = {"duration": 10.0, "ramp_time": 2.0}  # 200-step episodes
HAVE_NUMBA = not nm_gym.missing_modules("fast")


class Mismatch(AssertionError):
    """The adapter and the DummyVecEnv of single envs disagree."""


def _feature_tolerance(features: ObservationFeatures, reference: np.ndarray) -> np.ndarray:
    """Per feature column of ``reference`` (n, f): one float32 spacing or the raw field's floor; ``2 j`` spacings of 1 for harmonic ``j``."""
    floors = np.array(_BASE_OBS_FLOORS + _TASK_OBS_FLOORS)[: features.n_raw]
    tol = np.maximum(np.spacing(np.abs(reference)).astype(np.float64), 0.0)
    k = features.keep.size
    tol[:, :k] = np.maximum(tol[:, :k], RTOL * np.abs(reference[:, :k]) + floors[features.keep])
    for col, j in enumerate(np.repeat(features.powers, 2)):
        tol[:, k + col] = 2 * j * _EPS32
    return tol


def _close(name: str, value: Any, ref: Any, floor: float) -> None:
    a, b = np.asarray(value, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    scale = np.max(np.abs(b)) if b.ndim else abs(float(b))  # a vector relative to its largest component
    if not np.all((np.abs(a - b) <= RTOL * scale + floor) | (a == b)):
        raise Mismatch(f"{name}: {value!r} against {ref!r}")


def compare_infos(
    step: int, i: int, mine: dict[str, Any], ref: dict[str, Any], features: ObservationFeatures, penalty: float
) -> None:
    """Row ``i``'s info of the adapter against the single env's, key by key."""
    where = f"step {step} row {i}"
    if set(mine) != set(ref):
        raise Mismatch(f"{where}: info keys differ: {sorted(set(mine) ^ set(ref))}")
    for key, value in ref.items():
        got = mine[key]
        if key == "episode":
            compare_record(where, got, value, penalty)
        elif key == "terminal_observation":
            tol = _feature_tolerance(features, value[None, :])[0]
            if got.dtype != value.dtype or not np.all(np.abs(got.astype(np.float64) - value) <= tol):
                raise Mismatch(f"{where}: terminal observation {got} against {value}")
        elif key in _JOINT_NAME_FLOOR:
            peak, floor = _JOINT_NAME_FLOOR[key]
            if ref[peak] > floor and got != value:
                raise Mismatch(f"{where}: {key} {got!r} against {value!r}")
        elif isinstance(value, dict):  # the family's task
            if got.keys() != value.keys():
                raise Mismatch(f"{where}: {key} keys {sorted(got)} against {sorted(value)}")
            for name, v in value.items():
                g = got[name]
                if not (
                    g == v or (v is None and isinstance(g, float) and math.isnan(g))
                ):  # SyncVectorEnv's form: None as NaN
                    raise Mismatch(f"{where}: {key}[{name!r}] {g!r} against {v!r}")
        elif isinstance(value, (float, np.ndarray)) and not isinstance(value, bool):
            if type(got) is not type(value) or (
                isinstance(value, np.ndarray) and (got.dtype, got.shape) != (value.dtype, value.shape)
            ):
                raise Mismatch(f"{where}: {key} is {got!r}, the single env's {value!r}")
            _close(f"{where}: {key}", got, value, FLOORS[key])
        elif type(got) is not type(value) or got != value:
            raise Mismatch(f"{where}: {key} is {got!r}, the single env's {value!r}")


def compare_record(where: str, got: dict[str, Any], ref: dict[str, Any], penalty: float) -> None:
    """An episode record against the Monitor's (its wall time ``t`` aside)."""
    if set(got) != set(ref) or got["l"] != ref["l"]:
        raise Mismatch(f"{where}: episode {got} against {ref}")
    if not abs(got["r"] - ref["r"]) <= 1e-6 + RTOL * abs(ref["r"]) + 1e-4 * penalty * 1e-10:
        raise Mismatch(f"{where}: episode return {got['r']!r} against {ref['r']!r}")
    for key, value in ref.items():
        if key in ("r", "l", "t"):
            continue
        if isinstance(value, float):
            _close(f"{where}: episode {key}", got[key], value, FLOORS.get(key, FLOORS["episode_cost"]))
        elif got[key] != value:
            raise Mismatch(f"{where}: episode {key} {got[key]!r} against {value!r}")


def run_both(
    config: TrainConfig,
    steps: int,
    seed: int = 3,
    env_kwargs: dict[str, Any] | None = None,
    spoil: Callable[[AgentVecEnv], None] | None = None,
    monitor: Path | None = None,
) -> int:
    """Step the adapter and the DummyVecEnv with the same smooth random actions; returns the episode ends seen."""
    kwargs = SHORT if env_kwargs is None else env_kwargs
    vec = make_agent_vec_env(config, None if monitor is None else monitor / "vec", **kwargs)
    n = vec.num_envs
    files = [None if monitor is None else str(monitor / "dummy" / str(i)) for i in range(n)]
    if monitor is not None:
        (monitor / "dummy").mkdir(parents=True)
    dummy = ShallowInfoDummyVecEnv([make_env_fn(config, f, **kwargs) for f in files])
    if spoil is not None:
        spoil(vec)
    penalty = float(vec.cost.multiplier.max()) if vec.cost is not None else 0.0
    vec.seed(seed)
    dummy.seed(seed)
    obs_v, obs_d = vec.reset(), dummy.reset()
    _compare_obs(0, vec.features, obs_v, obs_d)
    rng = np.random.default_rng(seed)
    walk, ends = np.zeros((n, int(vec.action_space.shape[0]))), 0
    try:
        for step in range(1, steps + 1):
            walk = np.clip(walk + rng.normal(scale=0.3, size=walk.shape), -1.2, 1.2)  # past the cap now and then
            actions = walk.astype(np.float32)
            obs_v, rew_v, done_v, infos_v = vec.step(actions)
            obs_d, rew_d, done_d, infos_d = dummy.step(actions)
            _compare_obs(step, vec.features, obs_v, obs_d)
            if rew_v.dtype != rew_d.dtype or not np.array_equal(done_v, done_d):
                raise Mismatch(f"step {step}: rewards {rew_v.dtype} / {rew_d.dtype}, dones {done_v} / {done_d}")
            floor = 2 * _TORQUE + penalty * 1e-10
            if not np.all(np.abs(rew_v.astype(np.float64) - rew_d) <= np.spacing(np.abs(rew_d)) + floor):
                raise Mismatch(f"step {step}: rewards {rew_v} against {rew_d}")
            for i in range(n):
                compare_infos(step, i, infos_v[i], infos_d[i], vec.features, penalty)
            ends += int(done_d.sum())
    finally:
        vec.close()
        dummy.close()
    return ends


def _compare_obs(step: int, features: ObservationFeatures, mine: np.ndarray, ref: np.ndarray) -> None:
    if mine.dtype != ref.dtype or mine.shape != ref.shape:
        raise Mismatch(f"step {step}: observations {mine.dtype} {mine.shape} against {ref.dtype} {ref.shape}")
    bad = ~(np.abs(mine.astype(np.float64) - ref) <= _feature_tolerance(features, ref))
    if bad.any():
        rows, cols = np.nonzero(bad)
        raise Mismatch(f"step {step}: features {cols[:4]} of rows {rows[:4]}: {mine[bad][:4]} against {ref[bad][:4]}")


def _config(algo: str, accelerator: str, **fields: Any) -> TrainConfig:
    return resolve_vec_env(resolve_base(make_config(algo, {"accelerator": accelerator, **fields})))


MATCHED = {"env_id": MATCHED_TORQUE_ID, "nm_power_p": None}
EXPONENT = {
    "env_id": MATCHED_TORQUE_ID, "nm_power_p": 0.4, "nm_power_k": 4.5, "exponent_offset_min": -0.1, "exponent_offset_max": 0.5
}  # fmt: skip


@pytest.mark.parametrize(
    ("algo", "fields", "accelerator"),
    [
        ("ars", {"n_delta": 1, "n_top": 1, "feasible_steps": 2}, "numpy"),  # penalty: cost mode, 13 features, harmonics
        pytest.param(
            "ars", {"n_delta": 1, "n_top": 1, "feasible_steps": 2}, "numba",
            marks=pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed (the 'fast' extra)"),
        ),
        ("ppo", {**MATCHED, "n_envs": 2}, "numpy"),  # lagrangian at lambda 2, 15 features
        ("sac", {**MATCHED, "n_envs": 2}, "numpy"),  # constraint none: the cap ends the episode and costs 5 m
        ("ppo", {**EXPONENT, "n_envs": 2}, "numpy"),  # two actions: the log gain and the exponent offset
    ],
)  # fmt: skip
def test_the_adapter_gives_the_dummy_vec_envs_transitions(algo: str, fields: dict, accelerator: str) -> None:
    config = _config(algo, accelerator, **fields)
    assert config.vec_env == "native" and config.accelerator == accelerator
    assert run_both(config, 420) >= 3  # past two 200-step episodes of each row, or earlier ends at the cap


def test_the_comparison_catches_a_wrong_penalty_and_a_frozen_feature() -> None:
    config = _config("ars", "numpy", n_delta=1, n_top=1, feasible_steps=0)
    with pytest.raises(Mismatch, match="reward"):
        run_both(config, 200, spoil=lambda vec: vec.cost.set_multiplier(21.0))  # the penalty is 20
    frozen = ObservationFeatures(23, config.drop_obs_fields, config.obs_phase_harmonics)
    real = frozen.__call__

    def stale(observations: np.ndarray) -> np.ndarray:
        out = real(observations)
        out[:, 0] = 1.0  # det J held at one value
        return out

    def spoil(vec: AgentVecEnv) -> None:
        vec.features = type(
            "Stale", (), {"__call__": staticmethod(stale), "keep": frozen.keep, "powers": frozen.powers, "n_raw": 23}
        )()  # type: ignore[assignment]

    with pytest.raises(Mismatch, match=r"features|observation"):
        run_both(config, 20, spoil=spoil)


def test_the_records_are_the_monitors_row_by_row(tmp_path: Path) -> None:
    config = _config("ars", "numpy", n_delta=1, n_top=1, feasible_steps=0)
    assert run_both(config, 420, monitor=tmp_path) == 4
    for i in range(2):
        mine, ref = (_read_monitor(tmp_path / side / f"{i}.monitor.csv") for side in ("vec", "dummy"))
        assert mine[0].keys() == ref[0].keys() and [r["l"] for r in mine] == [r["l"] for r in ref] == ["200", "200"]
        for a, b in zip(mine, ref):
            for key in b:
                if key == "t":
                    continue
                tol = (
                    1e-6 if key == "r" else RTOL * abs(float(b[key])) + 1e-10 if b[key] not in ("True", "False") else 0
                )
                assert b[key] == a[key] or abs(float(a[key]) - float(b[key])) <= tol, (key, a[key], b[key])
    assert set(record_keywords(config)) <= set(mine[0])


def _read_monitor(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        header = next(f)
        assert header.startswith("#") and MATCHED_TORQUE_ID in header
        return list(csv.DictReader(f))


def test_sb3_vec_env_semantics() -> None:
    config = _config("ppo", "numpy", **MATCHED, n_envs=2)
    vec = make_agent_vec_env(config, None, **SHORT)
    try:
        assert vec.seed(7) == [7, 8]
        first = vec.reset()
        assert isinstance(first, np.ndarray) and first.shape == (2, 15) and first.dtype == np.float32
        again = make_agent_vec_env(config, None, **SHORT)
        again.seed(7)
        np.testing.assert_array_equal(again.reset(), first)
        again.close()
        assert vec.get_attr("render_mode") == [None, None] and vec.env_is_wrapped(Monitor) == [True, True]
        assert vec.env_is_wrapped(gym.Wrapper) == [True, True] and vec.env_is_wrapped(gym.ObservationWrapper) == [
            False,
            False,
        ]
        assert vec.get_attr("multiplier") == [2.0, 2.0]  # lagrangian_init
        vec.env_method("set_multiplier", 5.0, indices=[1])
        assert vec.get_attr("multiplier") == [2.0, 5.0]
        vec.set_attr("multiplier", 3.0)
        assert vec.get_attr("multiplier") == [3.0, 3.0] and vec.has_attr("multiplier") and not vec.has_attr("nothing")
        with pytest.raises(AttributeError, match="reset"):
            vec.env_method("reset")
        np.testing.assert_array_equal(vec.get_attr("raw_observation", indices=0)[0], vec.raw_observations[0])
        actions = np.full((2, 1), 0.3, np.float32)
        for _ in range(199):
            _, rewards, dones, infos = vec.step(actions)
            assert rewards.dtype == np.float32 and not dones.any() and "terminal_observation" not in infos[0]
        last_raw = vec.raw_observations.copy()
        obs, _, dones, infos = vec.step(actions)  # the 200th step ends both episodes
        assert dones.all() and all(info["TimeLimit.truncated"] is False for info in infos)
        assert infos[0]["episode"]["l"] == 200 and "episode_cost" in infos[0]["episode"]
        np.testing.assert_array_equal(obs, first)  # the same step's reset: the new episode's first observation
        terminal = infos[0]["terminal_observation"]
        assert terminal.shape == (15,) and not np.array_equal(terminal, first[0])
        assert not np.array_equal(last_raw, vec.raw_observations) and vec.law.log_gain.tolist() == [0.0, 0.0]
        assert vec.reset_infos[0]["distance_m"] == 0.0
        vec.set_options({"task": None})
        with pytest.raises(NmGymError, match="options"):
            vec.reset()
    finally:
        vec.close()


def test_each_row_starts_with_its_own_subenvs_cap_and_task() -> None:
    """The seam of a task per sub-env: at an autoreset a row's cost reads its sub-env's new cap, its law its new first observation."""
    params = EnvParams.from_kwargs({**SHORT, "limit_mode": "cost", "joint_torque_limits": 0.8})
    vector_env = PA10CircleTrackingVectorEnv.from_params(2, params)
    config = _config("ars", "numpy", n_delta=1, n_top=1, feasible_steps=0)
    law = ResidualLaw.from_config(config)
    k = law.k
    features = ObservationFeatures(N_BASE_FIELDS, config.drop_obs_fields, config.obs_phase_harmonics)
    vec = AgentVecEnv(vector_env, law, features, BatchPeakTorqueCost(2, 20.0, 0.98), record_keywords(config))
    vec.reset()
    assert vec.cost.cap_nm.tolist() == [0.98 * 0.8, 0.98 * 0.8]
    other = gym.make(
        CONFIGURABLE_ENV_ID, **{**SHORT, "limit_mode": "cost", "joint_torque_limits": 0.5, "start_phase_rad": 1.0}
    )
    vector_env.set_task(1, SubEnvTask.from_env(other.unwrapped))
    other.close()
    actions = np.zeros((2, 1), np.float32)
    for _ in range(200):
        _, _, dones, _ = vec.step(actions)
    assert dones.all() and vec.cost.cap_nm.tolist() == [0.98 * 0.8, 0.98 * 0.5]  # row 1's new task, row 0's old one
    phase = np.arctan2(vec.raw_observations[:, 13], vec.raw_observations[:, 12])
    assert phase[0] == pytest.approx(0.0, abs=1e-6) and phase[1] == pytest.approx(1.0, abs=1e-6)
    assert vec.law.gain.tolist() == [0.95 * k, 0.95 * k]
    vec.close()


@pytest.mark.skipif(
    not has_native_vector_env(PATH_FAMILY_ID), reason="the task family's vector env is not registered here"
)
def test_the_family_recipe_on_the_family_vector_env_matches_and_calibrates_each_rows_task() -> None:
    config = _config("ppo", "numba" if HAVE_NUMBA else "numpy", n_envs=2, cost_cap_fraction=0.5)  # the cap's cost early
    assert config.vec_env == "native"
    assert run_both(config, 300, seed=5, env_kwargs={}) >= 0
    vec = make_agent_vec_env(config, None)
    vec.seed(5)
    vec.reset()
    assert vec.law.gain[0] != vec.law.gain[1]  # two tasks, two probe-calibrated gains
    assert vec.cost.cap_nm == pytest.approx(
        0.5 * vec.raw_observations[:, 23], rel=1e-7
    )  # the task's cap (float32 in the observation)
    vec.close()


def test_row_infos_is_the_single_envs_info_per_row() -> None:
    infos = {
        "a": np.array([1.5, 2.5]), "_a": np.array([True, True]),
        "b": np.array([True, False]), "_b": np.array([False, True]),
        "v": np.arange(6.0).reshape(2, 3), "_v": np.array([True, True]),
        "task": {"x": np.array([0.1, 0.2]), "_x": np.array([True, True])}, "_task": np.array([True, False]),
    }  # fmt: skip
    rows = row_infos(infos, 2)
    assert rows[0].keys() == {"a", "v", "task"} and rows[1].keys() == {"a", "b", "v"}
    assert type(rows[0]["a"]) is float and rows[1]["b"] is False and rows[0]["task"] == {"x": 0.1}
    rows[0]["v"][0] = 99.0
    assert infos["v"][0, 0] == 0.0  # the rows' vectors are copies


def test_bad_set_ups_are_refused() -> None:
    config = _config("ars", "numpy", n_delta=1, n_top=1, feasible_steps=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        terminate = make_native_vector_env(MATCHED_TORQUE_ID, 2, "numpy")
    law, features = ResidualLaw.from_config(config), ObservationFeatures(23, config.drop_obs_fields, 4)
    with pytest.raises(NmGymError, match="limit_mode"):
        AgentVecEnv(terminate, law, features, BatchPeakTorqueCost(2, 1.0, 0.9), ())
    with pytest.raises(NmGymError, match="fields"):
        AgentVecEnv(terminate, law, ObservationFeatures(30, [], 1), None, ())
    with pytest.raises(NmGymError, match="rows"):
        AgentVecEnv(
            make_native_vector_env(MATCHED_TORQUE_ID, 2, "numpy", limit_mode="cost"),
            law,
            features,
            BatchPeakTorqueCost(3, 1.0, 0.9),
            (),
        )
