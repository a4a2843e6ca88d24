"""Action wrappers for training (the env itself is unchanged).

Why: in the matched-torque task the peak-torque cap (CS-1's, 0.73 N m) is met at the
singular point P, where the path acceleration ``qddot*`` dominates the inverse-dynamics
torque. The env blends a new command in over one control step, so a change of ``dc``
gives ``qddot* = dc / control_dt``. Measured on CS-1 (0.279 rad/s, max_path_rate 2):
Gaussian action noise of std 0.05 alone raises the peak torque from 0.73 to 5.8 N m.
Step-wise independent exploration noise therefore breaks the cap within a few steps,
and a policy whose output jitters by 1e-3 costs a large share of the torque budget.
:class:`IncrementalCommand` makes the action a bounded *change* of the command, so the
path acceleration (and the torque it causes) is bounded by construction and
exploration noise becomes a random walk of the speed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from nm_gym.envs.circle_tracking import OBS_INDEX
from nm_gym.errors import NmGymError


class IncrementalCommand(gym.Wrapper):
    """Action ``a`` in [-1, 1] changes the path-rate command by ``a * command_step_rad_s``.

    The command ``c`` (rad/s, before the env's start/stop ramp) starts at
    ``initial_command_rad_s`` on reset (the env's ramp still starts the motion from rest)
    and is kept in [0, max_path_rate] (the env's range; ``signed_rate`` envs: [-max, max]).
    The env already observes ``c / max_path_rate`` (``last_command``), so the policy sees
    the state it integrates. The path acceleration from a command change is at most
    ``command_step_rad_s / control_dt``.

    Args:
        env: the nm_gym env (possibly wrapped).
        command_step_rad_s: the largest change of the command per control step (rad/s).
        initial_command_rad_s: the command after reset (rad/s). With CS-1's 0.279, the
            zero action *is* CS-1, a safe start: exploration only has to find where
            to speed up and where to slow down, and the command cannot get stuck at 0
            (where the clip makes negative actions do nothing).

    Raises:
        NmGymError: ``command_step_rad_s`` not positive and finite, or the initial
            command outside the env's range.
    """

    def __init__(self, env: gym.Env, command_step_rad_s: float = 0.02, initial_command_rad_s: float = 0.0) -> None:
        super().__init__(env)
        step = float(command_step_rad_s)
        if not (np.isfinite(step) and step > 0.0):
            raise NmGymError(f"command_step_rad_s must be positive and finite, got {command_step_rad_s!r}")
        self.command_step_rad_s = step
        base = env.unwrapped
        self._max_rate = float(base.max_path_rate)
        self._min_rate = -self._max_rate if base.signed_rate else 0.0
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        c0 = float(initial_command_rad_s)
        if not (np.isfinite(c0) and self._min_rate <= c0 <= self._max_rate):
            raise NmGymError(f"initial_command_rad_s must lie in [{self._min_rate}, {self._max_rate}] rad/s, got {initial_command_rad_s!r}")
        self.initial_command_rad_s = c0
        self.command_rad_s = c0

    def reset(self, **kwargs: Any) -> tuple[NDArray[np.float32], dict[str, Any]]:
        self.command_rad_s = self.initial_command_rad_s
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise NmGymError(f"action must be one finite number, got {action!r}")
        delta = float(np.clip(a[0], -1.0, 1.0)) * self.command_step_rad_s
        self.command_rad_s = min(max(self.command_rad_s + delta, self._min_rate), self._max_rate)
        return self.env.step(self.env.unwrapped.rate_to_action(self.command_rad_s))


class RateLimitedTarget(IncrementalCommand):
    """Action ``a`` in [-1, 1] picks a target command on a log scale; the command follows at a bounded rate.

    ``target = min_rate * (max_path_rate / min_rate) ** ((a + 1) / 2)`` (rad/s), so
    ``a = 0`` is the geometric mean (0.2 rad/s for 0.01 and 4), and the command moves
    towards it by at most ``command_step_rad_s`` per control step. Unlike
    :class:`IncrementalCommand`, a constant action is a constant speed (no integrator
    for the policy to stabilise, no dither at the fixed point), while the path
    acceleration stays bounded by ``command_step_rad_s / control_dt``.

    Args:
        env: the nm_gym env (possibly wrapped); ``signed_rate`` must be False.
        command_step_rad_s: the largest change of the command per control step (rad/s).
        initial_command_rad_s: the command after reset (rad/s).
        min_rate_rad_s: the target of ``a = -1`` (rad/s, > 0).

    Raises:
        NmGymError: bad arguments, or a signed-rate env.
    """

    def __init__(
        self, env: gym.Env, command_step_rad_s: float = 0.02, initial_command_rad_s: float = 0.0, min_rate_rad_s: float = 0.01
    ) -> None:
        super().__init__(env, command_step_rad_s, initial_command_rad_s)
        if env.unwrapped.signed_rate:
            raise NmGymError("RateLimitedTarget needs signed_rate=False (its targets are positive)")
        lo = float(min_rate_rad_s)
        if not (np.isfinite(lo) and 0.0 < lo < self._max_rate):
            raise NmGymError(f"min_rate_rad_s must lie in (0, {self._max_rate}) rad/s, got {min_rate_rad_s!r}")
        self.min_rate_rad_s = lo

    def target_rad_s(self, action: float) -> float:
        """The target command (rad/s) of an action (clipped to [-1, 1])."""
        x = min(max(float(action), -1.0), 1.0)
        return self.min_rate_rad_s * (self._max_rate / self.min_rate_rad_s) ** (0.5 * (x + 1.0))

    def step(self, action: Any) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise NmGymError(f"action must be one finite number, got {action!r}")
        change = self.target_rad_s(a[0]) - self.command_rad_s
        step = self.command_step_rad_s
        self.command_rad_s = min(max(self.command_rad_s + min(max(change, -step), step), self._min_rate), self._max_rate)
        return self.env.step(self.env.unwrapped.rate_to_action(self.command_rad_s))


class DropObservationFields(gym.ObservationWrapper):
    """Remove named fields (:data:`OBSERVATION_FIELDS` names) from the observation.

    Why: ``tracking_error`` (index 21) is a numerical by-product, ~1e-3 mm, whose size
    depends on the integrator: when the tracker's integrator changed it fell by ~2
    orders of magnitude, a shift of -1.4 standard deviations after VecNormalize, and an
    agent trained before the change broke the cap after it. A policy should not lean
    on it.

    Args:
        env: the nm_gym env (possibly wrapped), with the 23-field observation.
        names: fields to drop.

    Raises:
        NmGymError: an unknown field name.
    """

    def __init__(self, env: gym.Env, names: Sequence[str]) -> None:
        super().__init__(env)
        unknown = sorted(set(names) - set(OBS_INDEX))
        if unknown:
            raise NmGymError(f"unknown observation field(s) {unknown}; known: {list(OBS_INDEX)}")
        self.keep = np.array([i for name, i in OBS_INDEX.items() if name not in set(names)], dtype=np.intp)
        space = env.observation_space
        self.observation_space = gym.spaces.Box(space.low[self.keep], space.high[self.keep], dtype=space.dtype)

    def observation(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        return observation[self.keep]


def wrap_env(
    env: gym.Env,
    command_step_rad_s: float,
    drop_obs_fields: Sequence[str] = (),
    initial_command_rad_s: float = 0.0,
    command_mode: str = "increment",
) -> gym.Env:
    """``env`` with the training interface.

    Args:
        env: the nm_gym env.
        command_step_rad_s: > 0: :class:`IncrementalCommand` with this step; 0: the env's action.
        drop_obs_fields: observation fields removed by :class:`DropObservationFields`.
        initial_command_rad_s: the command after reset.
        command_mode: ``"increment"`` (:class:`IncrementalCommand`) or ``"target"``
            (:class:`RateLimitedTarget`), when ``command_step_rad_s`` > 0.
    """
    if drop_obs_fields:
        env = DropObservationFields(env, drop_obs_fields)
    if command_step_rad_s > 0.0:
        cls = {"increment": IncrementalCommand, "target": RateLimitedTarget}.get(command_mode)
        if cls is None:
            raise NmGymError(f'command_mode must be "increment" or "target", got {command_mode!r}')
        env = cls(env, command_step_rad_s, initial_command_rad_s)
    return env
