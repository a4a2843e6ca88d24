"""The vector env (nm_gym.vector) against Gymnasium's SyncVectorEnv over single envs, step by step.

``gymnasium.vector.SyncVectorEnv`` over ``PA10CircleTrackingEnv`` instances is the reference:
the same seeds and actions must give every sub-env the same observations, rewards,
terminations, truncations and info values (and the same info keys, dtypes and ``_key`` masks,
autoresets included) as that sub-env's single-env twin.

Tolerances. Values agree within ``RTOL = 1e-9`` relative (a joint or tip vector relative to its
largest component, since each component's rounding is of the vector's size), or within an
absolute floor for values near 0 (:data:`FLOORS`). The two implementations evaluate the same formulas in double
precision in a different order (MuJoCo's com-based kinematics and LAPACK against numpy
arrays), so positions differ by ~1e-16 m. The closed loop feeds position errors back at
``kp`` (15 1/s) and ``kp^2`` into the rates and accelerations, so quantities that start at 0
at rest carry an absolute noise of that rounding times ``kp^k / |J|``: measured at most
7e-14 rad/s in joint rates, 1e-12 rad/s^2 in accelerations, 1.1e-12 N m in torques, 4e-16 m
in the tracking error over the scenarios below. The floors are about ten times those. Near P
the values are large and the relative agreement stays ~1e-13. Observations are float32: a
float64 difference of 1e-9 relative rounds to the same float32 or to its neighbour, so they
are compared within one float32 spacing (or the field's floor); their float64 sources are
compared through the infos and the tracker.

Near det J = 0 the problem itself is ill-conditioned: on a path through P the last samples
before the end differ like 1e-12 (w / det J)^2 with w ~ 0.01 m^3 (the vector env's own two
solvers, the decoupled inverse and LU, differ by as much: 1.5e-7 at det J = 1.2e-5 m^3). The
scenarios that reach det J = 0 compare with the relative tolerance and the floors scaled by
max(1, (DET_J_SCALE_M3 / det J)^2), i.e. as everywhere else wherever abs(det J) >= 0.01 m^3.
"""

from __future__ import annotations

import importlib.util
import math
import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.registration import registry
from gymnasium.utils.env_checker import data_equivalence
from gymnasium.vector import SyncVectorEnv
from gymnasium.vector.utils import batch_space

from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, LIMIT_FLAGS, OBSERVATION_FIELDS, PA10CircleTrackingEnv
from nm_gym.envs.path_tracking import OBSERVATION_FIELDS_WITH_PREVIEW, POSE_OBSERVATION_FIELDS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.vector import PA10CircleTrackingVectorEnv, SubEnvTask, make_vector_env, sub_env_info

try:  # Gymnasium >= 1.1 names the autoreset mode in the vector env's metadata
    from gymnasium.vector import AutoresetMode
except ImportError:  # Gymnasium 1.0
    AutoresetMode = None

RTOL = 1e-9
# Absolute floors (module docstring), by the quantity's unit.
_ANGLE, _RATE, _ACCEL, _TORQUE = 1e-13, 1e-12, 1e-11, 1e-11
FLOORS: dict[str, float] = {
    "time_s": 0.0,
    "q_star_rad": _ANGLE,
    "path_rate_rad_s": _RATE,
    "path_speed_m_s": _RATE,
    "command_rad_s": 0.0,
    "det_j": 1e-15,
    "tip_position_m": _ANGLE,
    "joint_speed_rad_s": _RATE,
    "joint_torque_nm": _TORQUE,
    "distance_m": _ANGLE,
    "peak_joint_speed_rad_s": _RATE,
    "peak_joint_torque_nm": _TORQUE,
    "work_j": _TORQUE,
    "max_tracking_error_m": 1e-14,
    "min_abs_det_j": 1e-15,
    "wrist_axis_distance_m": _ANGLE,
    "min_wrist_axis_distance_m": _ANGLE,
    "cost": 1e-10,  # a peak's floor over a cap of ~0.1 N m or rad/s
    "cost_torque": 1e-10,
    "cost_speed": 1e-10,
    "reward_distance": _ANGLE,
    "reward_torque": _TORQUE,
    "reward_work": _TORQUE,
    "reward_speed": _RATE,
    "reward_violation": 0.0,
    "score": 1e-12,
    "reward": 2 * _TORQUE,
}
# Per observation field (float32 comparison): the floor of its source, in the field's unit.
_OBS_FLOORS = np.array(
    [_ANGLE] * 6 + [_RATE] * 6 + [_ANGLE, _ANGLE, _ANGLE, 1e-13, 0.0, 0.0, 0.0, _RATE, _TORQUE, 1e-11, _TORQUE],
    dtype=np.float64,
)
assert len(_OBS_FLOORS) == len(OBSERVATION_FIELDS)
# The task family's seven task fields (nm_gym.envs.path_tracking): data, but the running peak torque over the cap.
_FAMILY_OBS_FLOORS = np.array([0.0, _TORQUE, 0.0, 0.0, 0.0, 0.0, 0.0])
# Its preview's seventeen (preview=True): the table at q* ahead (q* within _ANGLE, times slopes of
# at most ~1e3 per rad), and the cap's margin now (a torque's floor over a cap of ~0.1 N m).
_PREVIEW_OBS_FLOORS = np.array([1e-10] * 16 + [1e-10])
# The base env's 23 first, then the family's 7, the preview's 17 and the workspace's pose 7.
_FIELD_NAMES = [name for name, _, _ in (*OBSERVATION_FIELDS_WITH_PREVIEW, *POSE_OBSERVATION_FIELDS)]
_FLOORS_BY_WIDTH = {
    len(_OBS_FLOORS): _OBS_FLOORS,
    len(_OBS_FLOORS) + len(_FAMILY_OBS_FLOORS): np.concatenate((_OBS_FLOORS, _FAMILY_OBS_FLOORS)),
    len(_FIELD_NAMES) - 7: np.concatenate((_OBS_FLOORS, _FAMILY_OBS_FLOORS, _PREVIEW_OBS_FLOORS)),
    # The workspace's (preview and the task's pose and tilt, data: exact).
    len(_FIELD_NAMES): np.concatenate((_OBS_FLOORS, _FAMILY_OBS_FLOORS, _PREVIEW_OBS_FLOORS, np.zeros(7))),
}
# The joint of a running peak is noise below this (a peak of rounding at rest).
_JOINT_NAME_FLOOR = {
    "peak_joint_speed_joint": ("peak_joint_speed_rad_s", 1e3 * _RATE),
    "peak_joint_torque_joint": ("peak_joint_torque_nm", 1e3 * _TORQUE),
}

CS1 = 0.279  # rad/s, the study's constant path rate
HAVE_NUMBA = importlib.util.find_spec("numba") is not None
# The equivalence tests run on both of the exact law's paths: numpy arrays and the compiled kernel (numba, optional).
ACCELERATORS = [
    pytest.param("numpy"),
    pytest.param(
        "numba", marks=pytest.mark.skipif(not HAVE_NUMBA, reason="numba is not installed (the optional accelerator)")
    ),
]
# Shorter episodes (the ramps scaled with the duration).
SHORT = {"duration": 5.0, "ramp_time": 1.0}


class Mismatch(AssertionError):
    """The vector env and its single-env twins disagree."""


def _close(
    name: str,
    step: int,
    a: np.ndarray,
    b: np.ndarray,
    floor: float,
    rtol: np.ndarray | float = RTOL,
    *,
    vectors: bool = False,
) -> None:
    """``|a - b| <= rtol |b| + floor`` elementwise; with ``vectors``, ``|b|`` is each row's largest magnitude (a joint vector's scale)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    rtol = np.asarray(rtol).reshape(-1, *([1] * (b.ndim - 1))) if np.ndim(rtol) else rtol
    scale = np.abs(b).max(axis=-1, keepdims=True) if vectors and b.ndim and b.size else np.abs(b)
    both_inf = np.isinf(a) & np.isinf(b) & (np.sign(a) == np.sign(b))
    # The floor grows with the conditioning as the relative tolerance does (rtol / RTOL is 1 away from det J = 0).
    bad = ~(np.abs(a - b) <= rtol * (scale + floor / RTOL)) & ~both_inf
    if bad.any():
        raise Mismatch(
            f"step {step}: {name} differs: vector {a[bad][:4]} single {b[bad][:4]} (|d| {np.abs(a - b)[bad][:4]})"
        )


def compare(step: int, vec: tuple, ref: tuple, conditioned: bool = False) -> None:
    """One step's (or a reset's) outputs of the vector env against SyncVectorEnv's.

    ``conditioned``: scale each sub-env's relative tolerance by its conditioning near det J = 0 (module docstring).
    """
    info_ref = ref[-1]
    rtol = (
        RTOL * np.maximum(1.0, (DET_J_SCALE_M3 / np.abs(info_ref["det_j"])) ** 2)
        if conditioned
        else np.full(len(info_ref["det_j"]), RTOL)
    )
    if len(vec) == 2:  # reset
        (obs_v, info_v), (obs_r, info_r) = vec, ref
    else:
        obs_v, rew_v, term_v, trunc_v, info_v = vec
        obs_r, rew_r, term_r, trunc_r, info_r = ref
        if not (np.array_equal(term_v, term_r) and np.array_equal(trunc_v, trunc_r)):
            raise Mismatch(f"step {step}: terminations {term_v} / {term_r}, truncations {trunc_v} / {trunc_r}")
        assert rew_v.dtype == rew_r.dtype and term_v.dtype == term_r.dtype == trunc_v.dtype
        _close("reward", step, rew_v, rew_r, FLOORS["reward"], rtol)
    assert obs_v.dtype == obs_r.dtype == np.float32 and obs_v.shape == obs_r.shape
    scale = np.abs(obs_r).astype(np.float64)
    for joints in (slice(0, 6), slice(6, 12)):  # the joint angle and rate vectors: relative to their magnitude
        scale[:, joints] = scale[:, joints].max(axis=1, keepdims=True)
    floors = _FLOORS_BY_WIDTH[obs_r.shape[1]]
    tol = np.maximum(np.spacing(np.abs(obs_r)).astype(np.float64), rtol[:, None] * (scale + floors / RTOL))
    bad = ~(np.abs(obs_v.astype(np.float64) - obs_r) <= tol)
    if bad.any():
        rows, cols = np.nonzero(bad)
        raise Mismatch(
            f"step {step}: observation fields {[_FIELD_NAMES[c] for c in cols[:4]]} of sub-envs {rows[:4]}: {obs_v[bad][:4]} / {obs_r[bad][:4]}"
        )
    if set(info_v) != set(info_r):
        raise Mismatch(f"step {step}: info keys differ: {sorted(set(info_v) ^ set(info_r))}")
    for key, ref_value in info_r.items():
        value = info_v[key]
        if isinstance(ref_value, dict):  # the task family's info["task"]: data, equal to the bit
            _exactly_equal(step, key, value, ref_value)
            continue
        if value.dtype != ref_value.dtype or value.shape != ref_value.shape:
            raise Mismatch(
                f"step {step}: info {key!r} is {value.dtype} {value.shape}, SyncVectorEnv's {ref_value.dtype} {ref_value.shape}"
            )
        if key.startswith("_") or value.dtype == bool or value.dtype.kind == "i":
            if not np.array_equal(value, ref_value):
                raise Mismatch(f"step {step}: info {key!r} is {value}, SyncVectorEnv's {ref_value}")
            continue
        mask = info_r[f"_{key}"]
        if value.dtype == object:
            peak_key, floor = _JOINT_NAME_FLOOR[key]
            significant = mask & (info_r[peak_key] > floor)
            if not np.array_equal(value[significant], ref_value[significant]):
                raise Mismatch(f"step {step}: info {key!r} is {value}, SyncVectorEnv's {ref_value}")
            continue
        _close(key, step, value[mask], ref_value[mask], FLOORS[key], rtol[mask], vectors=value.ndim == 2)


def _exactly_equal(step: int, key: str, value: object, ref_value: dict) -> None:
    """A nested info dict (SyncVectorEnv's form of a dict-valued info) equal key by key, dtype by dtype, value by value."""
    if not isinstance(value, dict) or set(value) != set(ref_value):
        raise Mismatch(f"step {step}: info {key!r} is {value!r}, SyncVectorEnv's {ref_value!r}")
    for name, ref in ref_value.items():
        mine = value[name]
        same = np.array_equal(mine, ref, equal_nan=ref.dtype.kind == "f")  # NaN: a None of SyncVectorEnv's float array
        if mine.dtype != ref.dtype or mine.shape != ref.shape or not same:
            raise Mismatch(f"step {step}: info {key!r}[{name!r}] is {mine!r}, SyncVectorEnv's {ref!r}")


def sync_env(num_envs: int, **kwargs) -> SyncVectorEnv:
    return SyncVectorEnv([lambda: PA10CircleTrackingEnv(**kwargs) for _ in range(num_envs)])


def run_lockstep(
    kwargs: dict,
    actions: Callable[[int, np.ndarray], np.ndarray],
    num_envs: int,
    steps: int,
    *,
    seed: int = 0,
    vector: PA10CircleTrackingVectorEnv | None = None,
    accelerator: str = "numpy",
    conditioned: bool = False,
) -> tuple[PA10CircleTrackingVectorEnv, SyncVectorEnv, list[dict]]:
    """Step the vector env and SyncVectorEnv side by side, comparing every output; returns both and the infos.

    ``actions(k, obs)`` gives the (num_envs, 1) actions of step ``k`` from the observations.
    """
    vec = vector or PA10CircleTrackingVectorEnv.from_params(
        num_envs, EnvParams.from_kwargs(kwargs), accelerator=accelerator
    )
    ref = sync_env(num_envs, **kwargs)
    out_v, out_r = vec.reset(seed=seed), ref.reset(seed=seed)
    compare(-1, out_v, out_r)
    obs, infos = out_r[0], []
    for k in range(steps):
        a = actions(k, obs)
        out_v, out_r = vec.step(a), ref.step(a)
        compare(k, out_v, out_r, conditioned)
        for i in range(num_envs):
            _compare_tracker(
                k,
                vec,
                ref,
                i,
                RTOL * max(1.0, (DET_J_SCALE_M3 / abs(ref.envs[i].unwrapped.tracker.det_j)) ** 2)
                if conditioned
                else RTOL,
            )
        obs = out_r[0]
        infos.append(out_r[4])
    return vec, ref, infos


def _compare_tracker(
    step: int, vec: PA10CircleTrackingVectorEnv, ref: SyncVectorEnv, i: int, rtol: float = RTOL
) -> None:
    """The float64 sources of sub-env ``i``'s observation (the tracker's latest sample) against its twin's."""
    mine = vec.sub_env_snapshot(i)["tracker"]
    tr = ref.envs[i].unwrapped.tracker
    for name, floor in (
        ("q_rad", _ANGLE),
        ("qdot_rad_s", _RATE),
        ("qddot_rad_s2", _ACCEL),
        ("tracking_error_m", 1e-14),
        ("time_s", 0.0),
    ):
        mine_value, twin_value = np.atleast_1d(mine[name])[None], np.atleast_1d(getattr(tr, name))[None]
        _close(f"sub-env {i} tracker.{name}", step, mine_value, twin_value, floor, rtol, vectors=True)


def constant(rate_rad_s: float, num_envs: int, **kwargs) -> Callable[[int, np.ndarray], np.ndarray]:
    action = PA10CircleTrackingEnv(**kwargs).rate_to_action(rate_rad_s)
    return lambda k, obs: np.tile(action, (num_envs, 1))


def smooth(
    num_envs: int, seed: int = 0, start: float = -0.8, walk: float = 0.05
) -> Callable[[int, np.ndarray], np.ndarray]:
    rng = np.random.default_rng(seed)
    state = np.full((num_envs, 1), start)

    def act(k: int, obs: np.ndarray) -> np.ndarray:
        state[:] = np.clip(state + rng.normal(0.0, walk, state.shape), -1.0, 1.0)
        return state.astype(np.float32)

    return act


# -- equivalence ----------------------------------------------------------------------------------
@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_a_full_default_episode_at_cs1_matches_the_single_env(accelerator: str) -> None:
    # One sub-env: the batch's own behaviour is tested elsewhere.
    _, _, infos = run_lockstep({}, constant(CS1, 1), 1, 1200, accelerator=accelerator)
    last = infos[-1]
    assert last["_time_s"].all() and np.allclose(last["time_s"], 60.0) and not any(last[f].any() for f in LIMIT_FLAGS)
    assert last["peak_joint_torque_nm"][0] == pytest.approx(
        0.7251245405335762, rel=1e-9
    )  # the study's CS-1 (results/table1.json)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_random_smooth_actions_match_per_sub_env(accelerator: str) -> None:
    run_lockstep({"duration": 10.0, "ramp_time": 2.0}, smooth(3), 3, 200, accelerator=accelerator)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_a_singular_end_matches(accelerator: str) -> None:
    kwargs = {
        "singular_distance_m": 0.001,
        "start_phase_rad": 3.14159,
        "joint_speed_limits": None,
        "joint_torque_limits": None,
        "duration": 20.0,
        "ramp_time": 2.0,
    }
    _, _, infos = run_lockstep(kwargs, constant(1.0, 2, **kwargs), 2, 90, accelerator=accelerator)
    assert any(info["singular"].all() for info in infos)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_a_path_through_p_ends_where_det_j_changes_sign_as_the_single_env(accelerator: str) -> None:
    """d = 0: CS reaches P, det J -> 0 and the step whose det J changes sign ends singular (test_env's case, 10 inner steps)."""
    kwargs = {"singular_distance_m": 0.0, "duration": 20.0, "ramp_time": 5.0, "start_phase_rad": -1.5, "joint_speed_limits": None,
              "joint_torque_limits": None, "n_substeps": 10}  # fmt: skip
    _, _, infos = run_lockstep(kwargs, constant(CS1, 1, **kwargs), 1, 160, accelerator=accelerator, conditioned=True)
    ends = [k for k, info in enumerate(infos) if info["singular"].all()]
    assert ends and infos[ends[0]]["min_abs_det_j"][0] < 1e-4


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_speed_and_torque_limit_ends_match_in_terminate_mode(accelerator: str) -> None:
    _, _, infos = run_lockstep(
        {"ramp": False, "duration": 10.0}, constant(4.0, 2, ramp=False), 2, 60, accelerator=accelerator
    )
    assert any(i["joint_speed_limit"].all() for i in infos)
    kwargs = {"joint_torque_limits": 0.05, "joint_speed_limits": None, **SHORT}
    _, _, infos = run_lockstep(kwargs, constant(1.5, 2, **kwargs), 2, 100, accelerator=accelerator)
    assert any(i["joint_torque_limit"].all() for i in infos)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_cost_mode_matches_over_and_under_the_caps(accelerator: str) -> None:
    kwargs = {
        "limit_mode": "cost",
        "violation_penalty": 5.0,
        "joint_torque_limits": 0.05,
        "joint_speed_limits": [0.2] * 7,
        **SHORT,
    }
    _, _, infos = run_lockstep(kwargs, smooth(2, start=0.0), 2, 100, accelerator=accelerator)
    assert sum(i["cost_torque"].sum() > 0 for i in infos) > 10 and not any(i["singular"].any() for i in infos)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_autoreset_across_episode_ends_with_perturbed_starts_matches(accelerator: str) -> None:
    """NEXT_STEP autoreset: the step after an end resets (reset info, reward 0); the starts come from each sub-env's generator."""
    kwargs = {"duration": 1.0, "ramp_time": 0.25, "initial_qpos_noise_deg": 2.0}
    vec, _, infos = run_lockstep(kwargs, smooth(3, seed=1), 3, 65, seed=7, accelerator=accelerator)
    # A sub-env resetting at a step has no reward terms there (no key at all when every sub-env resets).
    resets = np.array([~info["_reward_distance"] if "reward_distance" in info else np.ones(3, bool) for info in infos])
    assert (resets.sum(0) >= 2).all()  # every sub-env ran at least three episodes
    assert any(0 < r.sum() < 3 for r in resets)  # and some resets came while other sub-envs stepped on
    if AutoresetMode is None:  # Gymnasium 1.0 (.ci/lowest) has this mode only, and no name for it
        assert "autoreset_mode" not in vec.metadata
    else:
        assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP


@pytest.mark.parametrize(("mode", "command"), [("dls", 0.3), ("adjugate", 30.0)])
def test_the_other_inverse_kinematics_modes_match_past_p(mode: str, command: float) -> None:
    """DLS damps where abs(det J) < 0.005 m^3 (reached: min 1.7e-4); the adjugate mode's command is the gain b."""
    kwargs = {
        "inverse_kinematics": mode,
        "singular_distance_m": 0.003,
        "start_phase_rad": -0.5,
        "joint_speed_limits": None,
        "joint_torque_limits": None,
        **SHORT,
    }
    _, _, infos = run_lockstep(kwargs, constant(command, 2, **kwargs), 2, 100)
    assert infos[-1]["time_s"][0] == pytest.approx(5.0) and not any(infos[-1][f].any() for f in LIMIT_FLAGS)
    assert infos[-1]["min_abs_det_j"][0] < 0.005


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_substeps_with_gravity_armature_and_damping_on_an_ellipse_match(accelerator: str) -> None:
    kwargs = {
        "n_substeps": 3,
        "gravity": True,
        "armature": True,
        "viscous_friction": True,
        "path_shape": "ellipse",
        "ellipse_ratio": 1.3,
        **SHORT,
    }
    _, _, infos = run_lockstep(kwargs, smooth(2, start=-0.5), 2, 100, accelerator=accelerator)
    assert infos[-1]["distance_m"][0] > 0.0


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_one_sub_env_ends_singular_while_the_others_run_on(accelerator: str) -> None:
    """Sub-env 1 runs at 4 rad/s into P (singular); 0 and 2 at 0.05 rad/s are undisturbed, before and after its autoresets."""
    kwargs = {
        "singular_distance_m": 0.001,
        "start_phase_rad": -0.3,
        "joint_speed_limits": None,
        "joint_torque_limits": None,
        **SHORT,
    }
    env = PA10CircleTrackingEnv(**kwargs)
    actions = np.stack(
        [env.rate_to_action(0.05), env.rate_to_action(4.0), env.rate_to_action(0.05)]
    )  # 0 and 2 stay short of P
    _, _, infos = run_lockstep(kwargs, lambda k, obs: actions, 3, 100, accelerator=accelerator)
    ends = [k for k, info in enumerate(infos) if info["singular"][1]]
    assert ends and all(not info["singular"][[0, 2]].any() for info in infos)
    assert infos[-1]["time_s"][0] == infos[-1]["time_s"][2] == pytest.approx(5.0)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_sub_envs_with_their_own_paths_starts_durations_and_caps_match_their_twins(accelerator: str) -> None:
    """A heterogeneous batch: sub-env 1 follows an ellipse 1 cm from P from another phase, with its own
    duration, ramp, torque cap and score ceiling; each sub-env equals a single env built with its settings."""
    shared = {"w_speed": 0.5}
    own = {**shared, "path_shape": "ellipse", "ellipse_ratio": 0.8, "singular_distance_m": 0.01, "start_phase_rad": -1.0,
           "duration": 3.0, "ramp_time": 0.5, "joint_torque_limits": 0.3, "score_ceiling_m": 0.2}  # fmt: skip
    vec = PA10CircleTrackingVectorEnv.from_params(3, EnvParams(**shared, **SHORT), accelerator=accelerator)
    vec.set_task(1, SubEnvTask.from_env(PA10CircleTrackingEnv(**own)))
    ref = SyncVectorEnv(
        [lambda kw=kw: PA10CircleTrackingEnv(**kw) for kw in ({**shared, **SHORT}, own, {**shared, **SHORT})]
    )
    compare(-1, vec.reset(seed=0), ref.reset(seed=0))
    actions = smooth(3, start=-0.3)
    ends = 0
    for k in range(130):
        a = actions(k, None)
        out_v, out_r = vec.step(a), ref.step(a)
        compare(k, out_v, out_r)
        ends += int(out_r[2][1])
    assert ends >= 2  # sub-env 1's shorter episodes, autoreset into its own task again


def test_set_task_is_refused_where_it_cannot_hold() -> None:
    task = SubEnvTask.from_env(PA10CircleTrackingEnv())
    with pytest.raises(NmGymError, match="sub-env index"):
        PA10CircleTrackingVectorEnv(2).set_task(2, task)
    with pytest.raises(NmGymError, match="initial_qpos_noise_deg"):
        PA10CircleTrackingVectorEnv(2, initial_qpos_noise_deg=1.0).set_task(0, task)
    with pytest.raises(NmGymError, match="SubEnvTask"):
        PA10CircleTrackingVectorEnv(2).set_task(0, {"duration": 3.0})  # type: ignore[arg-type]


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_the_score_is_reported_at_episode_ends_as_the_single_env_does(accelerator: str) -> None:
    kwargs = {"score_ceiling_m": 0.05, "duration": 1.0, "ramp_time": 0.25}
    env = PA10CircleTrackingEnv(**kwargs)
    actions = np.stack([env.rate_to_action(CS1), env.rate_to_action(4.0)])  # 4 rad/s crosses a speed limit: scores 0
    _, _, infos = run_lockstep(kwargs, lambda k, obs: actions, 2, 25, accelerator=accelerator)
    ends = [k for k, info in enumerate(infos) if "score" in info]
    assert ends and all(infos[k]["_score"].any() for k in ends)
    scored = [(infos[k]["score"][0], infos[k]["distance_m"][0]) for k in ends if infos[k]["_score"][0]]
    assert scored and scored[0][0] == pytest.approx(scored[0][1] / 0.05) and scored[0][0] > 0.0
    assert all(infos[k]["score"][1] == 0.0 for k in ends if infos[k]["_score"][1])


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_the_comparison_catches_a_wrong_torque(accelerator: str) -> None:
    """A vector env whose torques drop the armature term fails the lockstep comparison at once."""
    kwargs = {"armature": True, **SHORT}
    broken = PA10CircleTrackingVectorEnv.from_params(2, EnvParams(**kwargs), accelerator=accelerator)
    broken.kin._armature = None  # the deliberate bug, in the numpy path
    if accelerator == "numba":  # and in the kernel's constants (armature is their 14th entry)
        constants = list(broken.tracker._constants)
        constants[13] = np.zeros(6)
        broken.tracker._constants = tuple(constants)
    with pytest.raises(Mismatch, match="step 0: reward"):  # the torque peak enters the first reward
        run_lockstep(kwargs, constant(CS1, 2), 2, 30, vector=broken)


def test_the_comparison_catches_a_doubled_work_integral() -> None:
    vec = PA10CircleTrackingVectorEnv(2, **SHORT)
    original = vec._observations

    def doubled() -> np.ndarray:
        vec.tracker.work_j = 2.0 * vec.tracker.work_j
        return original()

    vec._observations = doubled  # type: ignore[method-assign]
    with pytest.raises(Mismatch, match="work"):
        run_lockstep(SHORT, constant(CS1, 2), 2, 30, vector=vec)


def test_the_general_lu_solver_gives_the_same_episode() -> None:
    vec = PA10CircleTrackingVectorEnv.from_params(2, EnvParams(**SHORT), solver="general")
    run_lockstep(SHORT, smooth(2), 2, 100, vector=vec)


# -- the vector API ---------------------------------------------------------------------------------
def test_spaces_dtypes_and_shapes() -> None:
    vec, single = PA10CircleTrackingVectorEnv(4), PA10CircleTrackingEnv()
    assert vec.single_observation_space == single.observation_space
    assert vec.single_action_space == single.action_space
    assert vec.observation_space == batch_space(single.observation_space, 4)
    assert vec.action_space == batch_space(single.action_space, 4)
    obs, info = vec.reset(seed=3)
    assert obs.shape == (4, len(OBSERVATION_FIELDS)) and obs.dtype == np.float32 and obs.flags.c_contiguous
    assert vec.observation_space.contains(obs)
    assert all(v.shape[0] == 4 for v in info.values())
    vec.action_space.seed(0)
    obs, rew, term, trunc, info = vec.step(vec.action_space.sample())
    assert vec.observation_space.contains(obs)
    assert (
        rew.shape == term.shape == trunc.shape == (4,) and rew.dtype == np.float64 and term.dtype == trunc.dtype == bool
    )


def test_seeding_is_deterministic_per_sub_env() -> None:
    kwargs = {"initial_qpos_noise_deg": 3.0, **SHORT}

    def run(seed: object) -> list:
        vec = PA10CircleTrackingVectorEnv(3, **kwargs)
        out = [vec.reset(seed=seed)]
        actions = smooth(3)
        out += [vec.step(actions(k, None)) for k in range(5)]
        return out

    a, b = run(11), run(11)
    assert data_equivalence(a, b, exact=True)
    assert data_equivalence(run([11, 12, 13]), a, exact=True)  # an int s gives sub-env i the seed s + i
    starts = a[0][0][:, :6]
    assert not np.array_equal(starts[0], starts[1])  # each sub-env its own draw
    single = PA10CircleTrackingEnv(**kwargs)
    np.testing.assert_array_equal(single.reset(seed=12)[0][:6], starts[1])
    assert not data_equivalence(run(None), run(None), exact=True)


def test_returned_data_is_not_reused() -> None:
    vec = PA10CircleTrackingVectorEnv(2, **SHORT)
    obs0, info0 = vec.reset(seed=0)
    keep = (obs0.copy(), {k: v.copy() for k, v in info0.items()})
    obs1, _, _, _, info1 = vec.step(np.zeros((2, 1), dtype=np.float32))
    assert obs1 is not obs0 and data_equivalence((obs0, info0), keep, exact=True)
    obs1[:] = 0.0
    info1["time_s"][:] = -1.0
    info1["joint_torque_nm"][:] = -1.0
    obs2, _, _, _, _ = vec.step(np.zeros((2, 1), dtype=np.float32))
    assert obs2[0, 0] != 0.0 and vec.sub_env_snapshot(0)["tracker"]["time_s"] == pytest.approx(0.1)


@pytest.mark.skipif(AutoresetMode is None, reason="Gymnasium 1.0's SyncVectorEnv (the reference) has no reset_mask: it resets every sub-env")
def test_reset_mask_resets_only_those_sub_envs() -> None:
    vec, ref = PA10CircleTrackingVectorEnv(3, **SHORT), sync_env(3, **SHORT)
    compare(-1, vec.reset(seed=0), ref.reset(seed=0))
    for k in range(5):
        a = np.full((3, 1), -0.5, dtype=np.float32)
        compare(k, vec.step(a), ref.step(a))
    mask = np.array([False, True, False])
    compare(5, vec.reset(options={"reset_mask": mask}), ref.reset(options={"reset_mask": mask.copy()}))
    a = np.full((3, 1), -0.5, dtype=np.float32)
    compare(6, vec.step(a), ref.step(a))


def test_make_vec_through_a_vector_entry_point() -> None:
    env_id = "nm_gym_test/VectorEntryPoint-v1"
    gym.register(
        id=env_id,
        entry_point="nm_gym.envs.circle_tracking:PA10CircleTrackingEnv",
        vector_entry_point="nm_gym.vector:make_vector_env",
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            envs = gym.make_vec(
                env_id, num_envs=3, vectorization_mode="vector_entry_point", duration=2.0, ramp_time=0.5
            )
        assert isinstance(envs.unwrapped, PA10CircleTrackingVectorEnv) and envs.num_envs == 3
        assert envs.unwrapped.params.duration == 2.0
        obs, _ = envs.reset(seed=0)
        obs, *_ = envs.step(np.zeros((3, 1), dtype=np.float32))
        assert obs.shape == (3, len(OBSERVATION_FIELDS))
        assert isinstance(make_vector_env(2), PA10CircleTrackingVectorEnv)
    finally:
        del registry[env_id]


def test_sub_env_info_is_the_single_env_info() -> None:
    vec, single = PA10CircleTrackingVectorEnv(2, **SHORT), PA10CircleTrackingEnv(**SHORT)
    vec.reset(seed=0)
    single.reset(seed=1)
    a = single.rate_to_action(1.0)
    _, _, _, _, infos = vec.step(np.stack([a, a]))
    _, _, _, _, info = single.step(a)
    mine = sub_env_info(infos, 1)
    assert mine.keys() == info.keys()
    assert all(type(mine[k]) is type(v) for k, v in info.items() if not isinstance(v, np.ndarray))
    assert mine["time_s"] == info["time_s"] and mine["peak_joint_speed_joint"] == info["peak_joint_speed_joint"]


# -- bad input --------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs",
    [
        {"kp": -1.0},
        {"n_substeps": 0},
        {"limit_mode": "soft"},
        {"radius": "0.2"},
        {"no_such_argument": 1},
        {"singular_distance_m": 0.0},
    ],
)
def test_the_arguments_the_single_env_refuses_are_refused_with_its_message(kwargs: dict) -> None:
    with pytest.raises(NmGymError) as single:
        PA10CircleTrackingEnv.from_params(EnvParams.from_kwargs(kwargs))
    with pytest.raises(NmGymError) as vector:
        PA10CircleTrackingVectorEnv(2, **kwargs)
    assert str(vector.value) == str(single.value)


@pytest.mark.parametrize("num_envs", [0, -1, 1.5, True, "2", None])
def test_a_bad_num_envs_is_refused(num_envs: object) -> None:
    with pytest.raises(NmGymError, match="num_envs"):
        PA10CircleTrackingVectorEnv(num_envs)  # type: ignore[arg-type]


def test_accelerator_settings_it_cannot_run_are_refused() -> None:
    with pytest.raises(NmGymError, match="accelerator must be one of"):
        PA10CircleTrackingVectorEnv.from_params(2, EnvParams(), accelerator="cuda")
    if HAVE_NUMBA:
        with pytest.raises(NmGymError, match="exact law"):
            PA10CircleTrackingVectorEnv.from_params(2, EnvParams(inverse_kinematics="dls"), accelerator="numba")
        with pytest.raises(NmGymError, match="exact law"):
            PA10CircleTrackingVectorEnv.from_params(2, EnvParams(), solver="general", accelerator="numba")


def test_the_numba_accelerator_without_numba_says_how_to_get_it(run_hidden) -> None:
    code = (
        "from nm_gym.params import EnvParams\n"
        "from nm_gym.vector import PA10CircleTrackingVectorEnv\n"
        "from nm_gym.errors import NmGymError\n"
        "PA10CircleTrackingVectorEnv.from_params(2, EnvParams())\n"  # the default needs no numba
        "try:\n"
        "    PA10CircleTrackingVectorEnv.from_params(2, EnvParams(), accelerator='numba')\n"
        "except NmGymError as exc:\n"
        "    print(exc)\n"
    )
    out = run_hidden(["-c", code], modules=["numba"], timeout_s=120)
    assert out.returncode == 0, out.stderr
    assert "pip install numba" in out.stdout


def test_render_mode_is_refused() -> None:
    with pytest.raises(NmGymError, match="render"):
        PA10CircleTrackingVectorEnv(2, render_mode="rgb_array")


@pytest.mark.parametrize(
    "actions",
    [
        np.zeros(4, dtype=np.float32),
        np.zeros((3, 1), dtype=np.float32),
        np.zeros((4, 2), dtype=np.float32),
        np.zeros((1, 1)),
        0.5,
        [["a"]] * 4,
        np.array([[True]] * 4),
        np.zeros((4, 1), dtype=complex),
        "0.5",
        None,
        np.zeros((4, 1), dtype=object),
    ],
    ids=["(N,)", "(N-1,1)", "(N,2)", "(1,1)", "scalar", "strings", "bools", "complex", "str", "None", "objects"],
)
def test_actions_of_the_wrong_shape_or_dtype_are_refused_not_broadcast(actions: object) -> None:
    vec = PA10CircleTrackingVectorEnv(4)
    vec.reset(seed=0)
    with pytest.raises(NmGymError, match="actions"):
        vec.step(actions)  # type: ignore[arg-type]


def test_a_nan_action_names_its_sub_env_with_the_single_env_message() -> None:
    vec, single = PA10CircleTrackingVectorEnv(5), PA10CircleTrackingEnv()
    vec.reset(seed=0)
    single.reset(seed=0)
    actions = np.zeros((5, 1), dtype=np.float32)
    actions[3] = np.nan
    with pytest.raises(NmGymError) as single_error:
        single.step(actions[3])
    with pytest.raises(NmGymError) as vector_error:
        vec.step(actions)
    assert (
        str(vector_error.value)
        == f"sub-env 3: {single_error.value}"
        == "sub-env 3: action is NaN: array([nan], dtype=float32)"
    )
    assert vec.sub_env_snapshot(0)["steps"] == 0  # nothing stepped


def test_stepping_after_an_end_autoresets_and_a_nan_there_is_ignored() -> None:
    vec = PA10CircleTrackingVectorEnv(2, duration=0.1, ramp_time=0.0)
    vec.reset(seed=0)
    a = np.full((2, 1), -1.0, dtype=np.float32)  # at rest: the two steps of the episode
    vec.step(a)
    _, _, term, _, _ = vec.step(a)
    assert term.all()
    a[1] = np.nan  # ignored: sub-env 1 resets at this step (SyncVectorEnv does not step it either)
    _, rew, term, _, info = vec.step(a)
    assert not term.any() and np.all(rew == 0.0) and "reward_distance" not in info and np.all(info["time_s"] == 0.0)


def test_step_before_reset_and_bad_reset_arguments_are_refused() -> None:
    vec = PA10CircleTrackingVectorEnv(2)
    with pytest.raises(NmGymError, match="before reset"):
        vec.step(np.zeros((2, 1), dtype=np.float32))
    with pytest.raises(NmGymError, match="seeds"):
        vec.reset(seed=[1, 2, 3])
    for seed in (True, "12", 1.5):
        with pytest.raises(NmGymError, match="seed"):
            vec.reset(seed=seed)  # type: ignore[arg-type]
    with pytest.raises(NmGymError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.array([True, False])})  # before a full reset
    vec.reset(seed=0)
    for mask in (np.array([True]), np.array([1, 0]), np.array([False, False]), [True, False]):
        with pytest.raises(NmGymError, match="reset_mask"):
            vec.reset(options={"reset_mask": mask})


def test_observation_clipping_of_a_diverging_run_is_the_single_envs() -> None:
    vec = PA10CircleTrackingVectorEnv(2, **SHORT)
    vec.reset(seed=0)
    vec.tracker.work_j = np.array([math.inf, 2e9])
    vec.tracker.peak_joint_torque_nm = np.array([math.nan, 3.0])
    obs = vec._observations()
    high = vec.single_observation_space.high
    assert obs[0, 22] == high[22] and obs[1, 22] == high[22] and obs[0, 20] == 0.0 and obs[1, 20] == 3.0
