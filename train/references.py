"""Scripted reference runs the learned agent is measured against (CS-1, NM-1/2/3).

CS-1 is the study's constant path rate, 0.279 rad/s; the NM cases use ``qdot* = b det J``
with ``b`` calibrated so that one figure matches CS-1's (NM-1: distance, NM-2: peak
joint speed, NM-3: peak joint torque). The runs use the baselines' policies and rollout
(:mod:`nm_gym.policies`, :mod:`nm_gym.rollout`) in the env built from the
*physics* of the given env kwargs, with the joint speed and torque limits off, so a reference is never cut
short by the very cap it defines. The NM gains come from
:func:`nm_gym.baselines.calibrate.calibrate_nm_gain`.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping
from typing import Any

import numpy as np

from nm_gym.baselines.calibrate import MATCH_METRICS, calibrate_nm_gain
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import EpisodeMetrics, make_env, rollout
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CS_RATE_RAD_S
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams

# Which episode figure each NM case matches to CS-1's (the study's cases).
NM_CASES: dict[str, str] = {case: MATCH_METRICS[match] for case, match in STUDY_CASE_MATCH.items()}

def reference_env_kwargs(env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Env kwargs of a reference run: the physics and action range of ``env_kwargs``, no caps.

    The physics and action fields of :meth:`nm_gym.params.EnvParams.physics_kwargs` (all
    of them, so a new physics kwarg cannot be left out), with the joint speed and torque
    limits off and the reward, the other limits and rendering at the env's defaults. The
    action range (``max_path_rate``) is kept because actions are float32: CS-1's action,
    and so its peak torque, differs in the 7th digit between ranges, and a cap measured
    in another range could reject CS-1 itself. Only the signed range is dropped (NM
    commands are positive along the circle).

    Raises:
        NmGymError: an unknown or invalid env kwarg.
    """
    kwargs = EnvParams.from_kwargs(env_kwargs or {}).physics_kwargs()
    kwargs.update(signed_rate=False, joint_speed_limits=None, joint_torque_limits=None)
    return kwargs


def _key(env_kwargs: Mapping[str, Any] | None) -> str:
    return json.dumps(reference_env_kwargs(env_kwargs), sort_keys=True)


# The caches hold the runs of this process, keyed by the reference env's kwargs.
@functools.lru_cache(maxsize=32)
def _cs_metrics(key: str, rate_rad_s: float) -> EpisodeMetrics:
    env = make_env(json.loads(key))
    try:
        return rollout(env, ConstantSpeed.from_env(env, rate_rad_s), seed=0).metrics
    finally:
        env.close()


@functools.lru_cache(maxsize=256)
def _nm_metrics(key: str, b: float) -> EpisodeMetrics:
    env = make_env(json.loads(key))
    try:
        return rollout(env, NaturalMotion.from_env(env, b), seed=0).metrics
    finally:
        env.close()


@functools.lru_cache(maxsize=64)
def _nm_gain(key: str, case: str) -> float:
    return calibrate_nm_gain(case, env_kwargs=json.loads(key))


def cs_metrics(env_kwargs: Mapping[str, Any] | None = None, rate_rad_s: float = STUDY_CS_RATE_RAD_S) -> EpisodeMetrics:
    """Metrics of a constant-speed run (default: CS-1) with the physics of ``env_kwargs``."""
    return _cs_metrics(_key(env_kwargs), float(rate_rad_s))


def nm_metrics(b: float, env_kwargs: Mapping[str, Any] | None = None) -> EpisodeMetrics:
    """Metrics of a natural-motion run, ``qdot* = b det J`` (b in (rad/s)/m^3)."""
    return _nm_metrics(_key(env_kwargs), float(b))


def nm_case(case: str, env_kwargs: Mapping[str, Any] | None = None) -> tuple[float, EpisodeMetrics]:
    """``(b, metrics)`` of the study's NM case ``"NM-1"``, ``"NM-2"`` or ``"NM-3"``.

    ``b`` ((rad/s)/m^3) is calibrated once per physics in this process.

    Raises:
        NmGymError: unknown case.
    """
    if case not in NM_CASES:
        raise NmGymError(f"case must be one of {sorted(NM_CASES)}, got {case!r}")
    key = _key(env_kwargs)
    b = _nm_gain(key, case)
    return b, _nm_metrics(key, b)


@functools.lru_cache(maxsize=16)
def _nm_power_star(key: str, cap: float) -> tuple[float, float, EpisodeMetrics]:
    from nm_gym.baselines.nm_power import best_nm_power

    best = best_nm_power(json.loads(key), cap=cap)
    return float(best.p), float(best.k), best.metrics


@functools.lru_cache(maxsize=16)
def _nm_power_gain(key: str, p: float, cap: float) -> float:
    from nm_gym.baselines.calibrate import DEFAULT_TOLERANCE, calibrate_nm_power

    env = make_env(json.loads(key))
    try:
        return float(calibrate_nm_power(env, p, "peak-torque", cap / (1.0 + DEFAULT_TOLERANCE)).b)
    finally:
        env.close()


def nm_power_gain(env_kwargs: Mapping[str, Any], p: float) -> float:
    """``k`` of NM-p at a fixed ``p`` whose peak joint torque is the cap of ``env_kwargs`` (bracketing calibration, cached).

    :func:`nm_gym.baselines.calibrate.calibrate_nm_power` in the reference physics of
    ``env_kwargs`` to ``cap / (1 + tolerance)``, the cap being the smallest per-joint
    ``joint_torque_limits`` (N m).

    Raises:
        NmGymError: no torque cap, or ``p`` outside [0, 1).
    """
    if not (isinstance(p, (int, float)) and 0.0 <= p < 1.0):
        raise NmGymError(f"p must lie in [0, 1), got {p!r}")
    limits = EnvParams.from_kwargs(env_kwargs).joint_torque_limits_nm
    if limits is None:
        raise NmGymError(f"NM-p needs a torque cap (joint_torque_limits) in env_kwargs, got {dict(env_kwargs)!r}")
    return _nm_power_gain(_key(env_kwargs), float(p), float(limits.min()))


def nm_power_star(env_kwargs: Mapping[str, Any]) -> tuple[float, float, EpisodeMetrics]:
    """``(p*, k*, metrics)`` of NM-p*, the best power law ``k sgn(det J) |det J|^(1-p)`` under the torque cap.

    :func:`nm_gym.baselines.nm_power.best_nm_power` in the reference physics of ``env_kwargs``
    with the cap ``joint_torque_limits`` of ``env_kwargs`` (its smallest per-joint value,
    N m); cached in-process.

    Raises:
        NmGymError: ``env_kwargs`` has no torque cap.
    """
    limits = EnvParams.from_kwargs(env_kwargs).joint_torque_limits_nm
    if limits is None:
        raise NmGymError(f"NM-p* needs a torque cap (joint_torque_limits) in env_kwargs, got {dict(env_kwargs)!r}")
    return _nm_power_star(_key(env_kwargs), float(limits.min()))


# Probe runs of task_nm_power_gain at most, and the relative change of k that ends them.
TASK_GAIN_MAX_PROBES = 3
TASK_GAIN_RTOL = 0.02


@functools.lru_cache(maxsize=4096)
def _task_nm_power_gain(key: str, speed_key: str, p: float, cap_nm: float) -> float:
    from nm_gym.baselines.calibrate import initial_k_guess
    from nm_gym.policies import NaturalMotionPower

    env = make_env(json.loads(key))
    try:
        speed_limits = EnvParams.from_kwargs(json.loads(speed_key)).joint_speed_limits_rad_s
        k = initial_k_guess(env, STUDY_CS_RATE_RAD_S, p)
        for _ in range(TASK_GAIN_MAX_PROBES):
            episode = rollout(env, NaturalMotionPower.from_env(env, k, p), seed=0, record_series=speed_limits is not None)
            peak = episode.metrics.peak_joint_torque_nm
            if not peak > 0.0:
                raise NmGymError(f"NM-p probe of k = {k!r} moved no joint (peak torque {peak!r} N m)")
            scale = (cap_nm / peak) ** 0.5
            if speed_limits is not None and episode.series is not None:
                speeds = np.max(np.abs(episode.series.joint_speed_rad_s), axis=0)  # per joint, over the sampled steps
                scale = min(scale, float(np.min(speed_limits[: speeds.size] / np.maximum(speeds, 1e-12))))
            new_k = k * scale
            done = abs(new_k / k - 1.0) < TASK_GAIN_RTOL
            k = new_k
            if done:
                break
        return float(k)
    finally:
        env.close()


def task_nm_power_gain(task: Mapping[str, Any], p: float, base_kwargs: Mapping[str, Any] | None = None) -> float:
    """NM-p's ``k`` ((rad/s)/m^(3(1-p))) whose peak joint torque is about the task's cap (and joint speeds within their limits), from probe runs.

    A quick calibration for training on the task family (one per new task, cached
    in-process): with gravity off the inverse-dynamics torque is quadratic in the path
    rate and the joint speeds linear, so a run at ``k_0`` with peak torque ``tau_0`` and
    peak joint speeds ``w_i`` gives ``k_1 = k_0 min(sqrt(cap / tau_0), min_i(limit_i / w_i))``
    (the env's joint speed limits, ``base_kwargs``' or the PA-10's). From NM-p starting at CS-1's rate (:func:`nm_gym.baselines.calibrate.initial_k_guess`),
    probes run until ``k`` changes by less than :data:`TASK_GAIN_RTOL` (at most
    :data:`TASK_GAIN_MAX_PROBES`); a test holds the result's run at the cap or a speed
    limit within 5 %. The reported per-task NM-p* references use the bracketing
    calibration (:func:`nm_gym.baselines.calibrate.calibrate_nm_power`), not this.

    Args:
        task: a :meth:`nm_gym.tasks.Task.to_dict` (``info["task"]`` of the task family).
        p: NM-p's exponent in [0, 1).
        base_kwargs: the task family env's other base env arguments (e.g. ``max_path_rate``).

    Raises:
        NmGymError: a bad task, ``p`` or kwargs.
    """
    from nm_gym.tasks import Task

    if not (isinstance(p, (int, float)) and 0.0 <= p < 1.0):
        raise NmGymError(f"p must lie in [0, 1), got {p!r}")
    t = Task.from_dict(task)
    kwargs = {**t.env_kwargs(), **(base_kwargs or {})}
    speed_key = json.dumps({"joint_speed_limits": EnvParams.from_kwargs(kwargs).joint_speed_limits}, sort_keys=True, default=list)
    return _task_nm_power_gain(_key(kwargs), speed_key, float(p), t.torque_cap_nm)


def task_base_gain(task: Mapping[str, Any], p: float, fraction: float, base_kwargs: Mapping[str, Any] | None = None) -> float:
    """The residual's base gain on a task: ``fraction`` x :func:`task_nm_power_gain` (NM-p's ``k`` at the task's cap)."""
    return fraction * task_nm_power_gain(task, p, base_kwargs)
