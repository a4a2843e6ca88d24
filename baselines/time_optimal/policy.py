"""Playing a time-optimal plan in the env: a policy with SB3's ``predict``, and one episode of it."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, cast

import gymnasium as gym
import numpy as np
from numpy.typing import ArrayLike, NDArray

from nm_gym.baselines.time_optimal.planner import TimeOptimalPlan
from nm_gym.envs.circle_tracking import OBS_INDEX, OBSERVATION_FIELDS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams, rates_to_actions
from nm_gym.ramp import quintic_ramp
from nm_gym.rollout import make_env

# Bisection tolerance of the policy's path rate (rad/s).
_RATE_TOL_RAD_S = 1e-9

_OBS_DIM = len(OBSERVATION_FIELDS)
_LAPS_INDEX = OBS_INDEX["laps"]
_LAST_COMMAND_INDEX = OBS_INDEX["last_command"]
_TIME_LEFT_INDEX = OBS_INDEX["time_left_fraction"]

_DEFAULTS = EnvParams()  # the env's default action mapping and control step
LOOKAHEADS = ("position", "time")


class TimeOptimalPolicy:
    """Plays a :class:`TimeOptimalPlan` in the env, SB3-style, from the path position alone.

    The env blends each command linearly from the previous one over the control step, so
    the path rate it *reaches* at the end of the step is the command; a command read off
    the plan at the current position would lag. Two ways to read the plan at path
    position ``q*`` (the observation's ``laps * 2 pi``):

    * ``"position"`` (default): the plan's rate where the step will end,
      ``c = qdot*_plan(q* + dt (c0 + c) / 2)`` with ``c0`` the previous command (the
      observation's ``last_command``), solved by bisection for its largest root. Every
      sample the env takes (at step ends) then has the plan's rate at its own position,
      so the plan's speed caps hold there.
    * ``"time"``: the plan's rate ``dt`` ahead in plan time, ``qdot*_plan(t(q*) + dt)``;
      exact where the plan is linear in time over the step.

    (A pure path-indexed lookup ``qdot*_plan(q*)`` would never start: the plan's rate is 0
    at ``q* = 0``.)

    ``dt`` is ``lookahead_s`` (the env's ``control_dt``). Past the plan's end the command is
    0, so the arm stops at the planned distance. Use an env with ``ramp=False`` (else it
    rescales every command) and the plan's radius; :meth:`from_env` checks both.

    Args:
        plan: the profile to play.
        max_path_rate: the env's ``max_path_rate`` (rad/s).
        signed_rate: the env's ``signed_rate``.
        lookahead_s: the env's control step (Seconds), > 0.
        lookahead: one of :data:`LOOKAHEADS`.

    Raises:
        NmGymError: bad arguments, or a plan faster than ``max_path_rate``.
    """

    def __init__(
        self,
        plan: TimeOptimalPlan,
        *,
        max_path_rate: float = _DEFAULTS.max_path_rate,
        signed_rate: bool = _DEFAULTS.signed_rate,
        lookahead_s: float = _DEFAULTS.control_dt,
        lookahead: str = "position",
    ) -> None:
        if not isinstance(plan, TimeOptimalPlan):
            raise NmGymError(f"plan must be a TimeOptimalPlan, got {type(plan).__name__}")
        if not math.isfinite(max_path_rate) or max_path_rate <= 0.0:
            raise NmGymError(f"max_path_rate must be a positive finite number, got {max_path_rate!r}")
        if not math.isfinite(lookahead_s) or lookahead_s <= 0.0:
            raise NmGymError(f"lookahead_s must be a positive finite number of seconds, got {lookahead_s!r}")
        if lookahead not in LOOKAHEADS:
            raise NmGymError(f"lookahead must be one of {LOOKAHEADS}, got {lookahead!r}")
        if plan.peak_path_rate_rad_s > max_path_rate * (1.0 + 1e-9):
            raise NmGymError(
                f"the plan needs qdot* = {plan.peak_path_rate_rad_s:.6g} rad/s, above max_path_rate = {max_path_rate} rad/s"
            )
        self.plan = plan
        self.max_path_rate = float(max_path_rate)
        self.signed_rate = bool(signed_rate)
        self.lookahead_s = float(lookahead_s)
        self.lookahead = lookahead

    @classmethod
    def from_env(cls, plan: TimeOptimalPlan, env: gym.Env, lookahead: str = "position") -> TimeOptimalPolicy:
        """A policy with ``env``'s action mapping and control step (``env`` may be wrapped).

        Raises:
            NmGymError: the env's ramp setting does not suit the policy (:meth:`_check_ramp`),
                or its radius differs from the plan's.
        """
        params = env.unwrapped.params  # type: ignore[attr-defined]
        cls._check_ramp(params)
        if not math.isclose(params.radius, plan.radius_m, rel_tol=1e-12):
            raise NmGymError(f"the env's radius {params.radius} m differs from the plan's {plan.radius_m} m")
        return cls(
            plan,
            max_path_rate=params.max_path_rate,
            signed_rate=params.signed_rate,
            lookahead_s=params.control_dt,
            lookahead=lookahead,
            **cls._ramp_kwargs(params),
        )

    @staticmethod
    def _check_ramp(params: EnvParams) -> None:
        if params.ramp:
            raise NmGymError("TimeOptimalPolicy needs an env made with ramp=False (the ramp rescales the commands)")

    @staticmethod
    def _ramp_kwargs(params: EnvParams) -> dict[str, float]:
        return {}

    def commanded_rate(self, observation: ArrayLike) -> NDArray[np.float64]:
        """Commanded ``qdot*`` (n,) (rad/s) for observations (n, 23)."""
        obs = np.asarray(observation, dtype=np.float64).reshape(-1, _OBS_DIM)
        s = obs[:, _LAPS_INDEX] * (2.0 * np.pi)
        if self.lookahead == "position":
            rate = self._rate_at_step_end(s, obs[:, _LAST_COMMAND_INDEX] * self.max_path_rate)
        else:
            _, rate = self.plan.state_at_time(self.plan.time_at(s) + self.lookahead_s)
        # Stop at the planned end, whatever the remaining time.
        return np.where(s >= self.plan.end_rad, 0.0, rate)

    def _rate_at_step_end(self, s: NDArray[np.float64], c0: NDArray[np.float64]) -> NDArray[np.float64]:
        """Largest root ``c`` of ``c = qdot*_plan(s + dt (c0 + c) / 2)`` (rad/s), by bisection."""
        half_dt = 0.5 * self.lookahead_s

        def excess(c: NDArray[np.float64]) -> NDArray[np.float64]:
            return self.plan.path_rate_at(s + half_dt * (c0 + c)) - c

        # From rest at q* = 0, c = 0 is a spurious root: bracket above it when possible.
        lo = np.where(excess(np.full_like(s, _RATE_TOL_RAD_S)) > 0.0, _RATE_TOL_RAD_S, 0.0)
        hi = np.full_like(s, self.max_path_rate)  # excess(max) <= 0: the plan never exceeds it
        while np.any(hi - lo > _RATE_TOL_RAD_S):
            mid = 0.5 * (lo + hi)
            above = excess(mid) > 0.0
            lo, hi = np.where(above, mid, lo), np.where(above, hi, mid)
        return lo

    def predict(
        self,
        observation: ArrayLike,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3-style action for one observation (23,) or a batch (n, 23).

        Args:
            observation: the env's observation(s).
            state: unused (memoryless), returned as is.
            episode_start: unused.
            deterministic: unused (deterministic).

        Returns:
            ``(action, state)``: float32 action (1,) for one observation, (n, 1) for a batch.

        Raises:
            NmGymError: the observation does not have 23 entries per row.
        """
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        if obs.shape[-1:] != (_OBS_DIM,) or obs.ndim > 2:
            raise NmGymError(f"observation must have shape ({_OBS_DIM},) or (n, {_OBS_DIM}), got {obs.shape}")
        rate = self.commanded_rate(obs)
        actions = rates_to_actions(rate, self.max_path_rate, self.signed_rate).astype(np.float32).reshape(-1, 1)
        return (actions[0] if single else actions), state


class RampedTimeOptimalPolicy(TimeOptimalPolicy):
    """Plays a plan in an env *with* its start/stop ramp: commands ``c = qdot*_plan / rho(t)``.

    The env's path rate is ``rho(t) c``, so to reach the plan's rate ``v`` at the end of
    the step it commands ``c = v / rho(t + dt)`` (``rho`` of :func:`nm_gym.ramp.quintic_ramp`
    with the env's ``duration`` and ``ramp_time``; ``t`` from the observation's
    ``time_left_fraction``). ``v`` is found as by :class:`TimeOptimalPolicy` with the path
    rate now, ``rho(t) c0``, in place of ``c0``. Where ``v / rho`` exceeds ``max_path_rate``
    the command saturates (the env's ramp then sets the pace): a plan made under the ramp
    (:mod:`nm_gym.baselines.time_optimal.ramp`) asks for that only where it rides the bound.

    Args:
        plan: the profile to play.
        duration_s: the env's ``duration`` (Seconds).
        ramp_time_s: the env's ``ramp_time`` (Seconds), > 0.
        max_path_rate: the env's ``max_path_rate`` (rad/s).
        signed_rate: the env's ``signed_rate``.
        lookahead_s: the env's control step (Seconds).
        lookahead: one of :data:`LOOKAHEADS`.

    Raises:
        NmGymError: as :class:`TimeOptimalPolicy`, or a bad duration or ramp time.
    """

    def __init__(
        self,
        plan: TimeOptimalPlan,
        *,
        duration_s: float = _DEFAULTS.duration,
        ramp_time_s: float = _DEFAULTS.ramp_time,
        max_path_rate: float = _DEFAULTS.max_path_rate,
        signed_rate: bool = _DEFAULTS.signed_rate,
        lookahead_s: float = _DEFAULTS.control_dt,
        lookahead: str = "position",
    ) -> None:
        super().__init__(
            plan, max_path_rate=max_path_rate, signed_rate=signed_rate, lookahead_s=lookahead_s, lookahead=lookahead
        )
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise NmGymError(f"duration_s must be a positive finite number of seconds, got {duration_s!r}")
        if not (math.isfinite(ramp_time_s) and 0.0 < ramp_time_s <= 0.5 * duration_s):
            raise NmGymError(f"ramp_time_s must lie in (0, duration_s / 2] s, got {ramp_time_s!r}")
        self.duration_s, self.ramp_time_s = float(duration_s), float(ramp_time_s)

    @staticmethod
    def _check_ramp(params: EnvParams) -> None:
        if not params.ramp or params.ramp_time <= 0.0:
            raise NmGymError("RampedTimeOptimalPolicy needs an env with ramp=True and ramp_time > 0")

    @staticmethod
    def _ramp_kwargs(params: EnvParams) -> dict[str, float]:
        return {"duration_s": params.duration, "ramp_time_s": params.ramp_time}

    def commanded_rate(self, observation: ArrayLike) -> NDArray[np.float64]:
        """Commanded ``c`` (n,) (rad/s, before the ramp) for observations (n, 23)."""
        obs = np.asarray(observation, dtype=np.float64).reshape(-1, _OBS_DIM)
        s = obs[:, _LAPS_INDEX] * (2.0 * np.pi)
        t0 = self.duration_s * (1.0 - obs[:, _TIME_LEFT_INDEX])
        rho0 = np.array([quintic_ramp(t, self.duration_s, self.ramp_time_s)[0] for t in t0])
        rho1 = np.array([quintic_ramp(t + self.lookahead_s, self.duration_s, self.ramp_time_s)[0] for t in t0])
        v0 = rho0 * obs[:, _LAST_COMMAND_INDEX] * self.max_path_rate  # the path rate now
        if self.lookahead == "position":
            v = self._rate_at_step_end(s, v0)
        else:
            _, v = self.plan.state_at_time(self.plan.time_at(s) + self.lookahead_s)
        c = np.divide(v, rho1, out=np.zeros_like(v), where=rho1 > 0.0)
        return np.where(s >= self.plan.end_rad, 0.0, np.minimum(c, self.max_path_rate))


def run_ramped_plan(
    plan: TimeOptimalPlan,
    env_kwargs: Mapping[str, Any] | EnvParams | None = None,
    *,
    lookahead: str = "position",
) -> dict[str, Any]:
    """Play ``plan`` for one episode in the env *with* its ramp (:class:`RampedTimeOptimalPolicy`).

    Args:
        plan: the profile (e.g. a ramp-aware ceiling plan).
        env_kwargs: the env's settings, as kwargs or an ``EnvParams``; ``ramp`` must be on.
        lookahead: see :class:`TimeOptimalPolicy`.

    Returns:
        As :func:`run_plan`: the last ``info`` plus ``n_steps`` and per-joint peaks.
    """
    return _run(plan, env_kwargs, lookahead, ramped=True)


def run_plan(
    plan: TimeOptimalPlan,
    env_kwargs: Mapping[str, Any] | EnvParams | None = None,
    *,
    lookahead: str = "position",
) -> dict[str, Any]:
    """Play ``plan`` for one episode in ``gym.make(ENV_ID, ramp=False, **env_kwargs)``.

    Args:
        plan: the profile.
        env_kwargs: the env's settings, as kwargs (e.g. ``caps.env_limits()``) or an
            ``EnvParams``; ``ramp`` is forced off.
        lookahead: see :class:`TimeOptimalPolicy`.

    Returns:
        The env's ``info`` after the last step (``distance_m``, ``peak_joint_speed_rad_s``,
        ``peak_joint_torque_nm``, ``work_j``, the limit flags, ...), plus ``n_steps`` and
        the per-joint peaks ``joint_peak_speeds_rad_s``, ``joint_peak_torques_nm`` (6 each,
        S1 S2 E1 E2 W1 W2).
    """
    return _run(plan, env_kwargs, lookahead, ramped=False)


def _run(
    plan: TimeOptimalPlan, env_kwargs: Mapping[str, Any] | EnvParams | None, lookahead: str, *, ramped: bool
) -> dict[str, Any]:
    kwargs = env_kwargs.changed() if isinstance(env_kwargs, EnvParams) else dict(env_kwargs or {})
    env = make_env(kwargs if ramped else {**kwargs, "ramp": False})
    try:
        cls = RampedTimeOptimalPolicy if ramped else TimeOptimalPolicy
        policy = cls.from_env(plan, env, lookahead)
        obs, info = env.reset()
        n_steps, done = 0, False
        while not done:
            action, _ = policy.predict(obs)
            obs, _, terminated, truncated, info = env.step(action)
            n_steps += 1
            done = terminated or truncated
        metrics = cast(PA10CircleTrackingEnv, env.unwrapped).tracker.metrics
        joints = {
            "joint_peak_speeds_rad_s": list(metrics.joint_peak_speeds_rad_s),
            "joint_peak_torques_nm": list(metrics.joint_peak_torques_nm),
        }
    finally:
        env.close()
    return {**info, **joints, "n_steps": n_steps}
