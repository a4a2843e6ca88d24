"""Training set-ups: the env kwargs each one trains (and is evaluated) with.

* ``default``: the env's own reward (distance minus torque, work and speed costs).
* ``matched-torque``: maximise distance under a peak-joint-torque cap equal to CS-1's
  peak torque, measured by a CS-1 run (the NM-3 comparison).
* ``matched-speed``: the same under a peak-joint-speed cap equal to CS-1's peak joint
  speed (the NM-2 comparison).
* ``tasks``: the task family ``nm_gym/PA10PathTracking-v0``, every episode a new task with
  its own torque cap and the matched-torque reward (:data:`nm_gym.tasks.TASK_REWARD_KWARGS`);
  the env kwargs are the family env's (``distribution``, ``task``, base env arguments).

In the matched set-ups the reward is the distance alone (``w_distance=1``, other weights
0); crossing the cap ends the episode and charges ``violation_penalty``
(:data:`MATCHED_VIOLATION_PENALTY_M` unless given). The penalty that provably never pays,
:attr:`nm_gym.params.EnvParams.max_distance_bound_m` (36 m in the study's task), taught
PPO only to slow down; see ``train/README.md``, "What we learnt".
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.train.config import SETUP_NAMES
from nm_gym.train.references import cs_metrics

# Penalty (reward units: Metres of distance) for an episode of a matched set-up that
# breaks the cap: 5 m, about 2 x CS-1's distance.
MATCHED_VIOLATION_PENALTY_M = 5.0

# The cap kwarg and the CS-1 figure it takes, per matched set-up.
_CAPS: dict[str, tuple[str, str]] = {
    "matched-torque": ("joint_torque_limits", "peak_joint_torque_nm"),
    "matched-speed": ("joint_speed_limits", "peak_joint_speed_rad_s"),
}


def _matched(setup: str, env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    limit_kwarg, metric = _CAPS[setup]
    kwargs: dict[str, Any] = {"w_distance": 1.0, "w_torque": 0.0, "w_work": 0.0, "w_speed": 0.0}
    kwargs.update(env_kwargs)
    EnvParams.from_kwargs(kwargs)  # names the bad argument before any rollout
    if limit_kwarg not in env_kwargs:
        kwargs[limit_kwarg] = float(getattr(cs_metrics(kwargs), metric))
    kwargs.setdefault("violation_penalty", MATCHED_VIOLATION_PENALTY_M)
    return kwargs


def matched_torque_env_kwargs(env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Env kwargs of the matched-torque set-up (explicit ``env_kwargs`` win).

    The cap, ``joint_torque_limits``, is CS-1's peak joint torque (N m, all joints) in
    the physics of ``env_kwargs``, measured by :func:`nm_gym.train.references.cs_metrics`.
    """
    return _matched("matched-torque", dict(env_kwargs or {}))


def matched_speed_env_kwargs(env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Env kwargs of the matched-speed set-up: cap ``joint_speed_limits`` = CS-1's peak joint speed (rad/s)."""
    return _matched("matched-speed", dict(env_kwargs or {}))


def check_tasks_env_kwargs(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The ``tasks`` set-up's env kwargs, validated: arguments of ``nm_gym/PA10PathTracking-v0``.

    ``distribution`` (a :class:`nm_gym.tasks.TaskDistribution` dict), ``task`` (a task dict
    every reset uses) and base env arguments other than the task's own
    (:data:`nm_gym.envs.path_tracking.TASK_ENV_ARGUMENTS`). The reward and the cap are each
    task's (:data:`nm_gym.tasks.TASK_REWARD_KWARGS`, ``task.torque_cap_nm``).

    Raises:
        NmGymError: a task argument, an unknown argument or a bad value, named.
    """
    from nm_gym.envs.path_tracking import TASK_ENV_ARGUMENTS
    from nm_gym.tasks import Task, TaskDistribution

    kwargs = dict(env_kwargs)
    owned = sorted(set(kwargs) & set(TASK_ENV_ARGUMENTS))
    if owned:
        raise NmGymError(f'setup "tasks": env_kwargs {owned} are set by each task; give "distribution" or "task" instead')
    if kwargs.get("distribution") is not None:
        TaskDistribution.from_dict(kwargs["distribution"])
    if kwargs.get("task") is not None:
        Task.from_dict(kwargs["task"])
    EnvParams.from_kwargs({k: v for k, v in kwargs.items() if k not in ("distribution", "task")})
    return kwargs


def tasks_base_kwargs(env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The base env arguments of a ``tasks`` set-up's env kwargs (without ``distribution`` and ``task``)."""
    return {k: v for k, v in env_kwargs.items() if k not in ("distribution", "task")}


def setup_env_kwargs(setup: str, env_kwargs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Resolved env kwargs of a set-up, with ``env_kwargs`` on top.

    Raises:
        NmGymError: unknown set-up, or an invalid env kwarg.
    """
    if setup == "default":
        kwargs = dict(env_kwargs or {})
        EnvParams.from_kwargs(kwargs)
        return kwargs
    if setup in _CAPS:
        return _matched(setup, dict(env_kwargs or {}))
    if setup == "tasks":
        return check_tasks_env_kwargs(env_kwargs or {})
    raise NmGymError(f"setup must be one of {SETUP_NAMES}, got {setup!r}")


def cap_of(setup: str, env_kwargs: Mapping[str, Any]) -> tuple[str, float] | None:
    """``(metric, cap)`` a matched set-up's resolved env kwargs hold (``None`` for ``default``).

    The cap is the smallest of the per-joint limits of :class:`nm_gym.params.EnvParams`
    (N m or rad/s); ``None`` also when that limit is off.
    """
    if setup not in _CAPS:
        return None
    params = EnvParams.from_kwargs(env_kwargs)
    limits = params.joint_torque_limits_nm if setup == "matched-torque" else params.joint_speed_limits_rad_s
    return (_CAPS[setup][1], float(limits.min())) if limits is not None else None
