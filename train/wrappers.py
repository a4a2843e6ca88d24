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
exploration noise becomes a random walk of the speed. :class:`NaturalMotionResidual`
goes further: the command is natural motion's ``b det J`` times a rate-limited gain
``e^l`` that the agent steers, so the zero action is NM itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, OBS_INDEX, PA10CircleTrackingEnv
from nm_gym.envs.path_tracking import PA10PathTrackingEnv
from nm_gym.errors import NmGymError

# The action interfaces of wrap_env: IncrementalCommand, RateLimitedTarget and the two
# forms of NaturalMotionResidual (the action changes / picks a target of the log gain).
COMMAND_MODES = ("increment", "target", "nm-residual", "nm-residual-target")

StepResult = tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]


# A task-family env's task of the current episode (its reset/step info key).
TASK_INFO_KEY = "task"


def _base(env: gym.Env) -> PA10CircleTrackingEnv | PA10PathTrackingEnv:
    """The nm_gym env under ``env``'s wrappers (the wrappers need its rate map and range).

    Either env: the task family's observation starts with the base env's 23 fields, and
    its ``rate_to_action``, ``max_path_rate`` and ``signed_rate`` are the base env's.
    """
    base = env.unwrapped
    if not isinstance(base, (PA10CircleTrackingEnv, PA10PathTrackingEnv)):
        raise NmGymError(f"the wrappers of nm_gym.train need a PA10CircleTrackingEnv or PA10PathTrackingEnv, got {type(base).__name__}")
    return base


def _box(env: gym.Env) -> gym.spaces.Box:
    """``env``'s observation space, which must be a 1-D Box."""
    space = env.observation_space
    if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
        raise NmGymError(f"expected a 1-D Box observation space, got {space!r}")
    return space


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
        base = self._tracking_env = _base(env)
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

    def step(self, action: Any) -> StepResult:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise NmGymError(f"action must be one finite number, got {action!r}")
        delta = float(np.clip(a[0], -1.0, 1.0)) * self.command_step_rad_s
        self.command_rad_s = min(max(self.command_rad_s + delta, self._min_rate), self._max_rate)
        return self.env.step(self._tracking_env.rate_to_action(self.command_rad_s))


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
        if self._tracking_env.signed_rate:
            raise NmGymError("RateLimitedTarget needs signed_rate=False (its targets are positive)")
        lo = float(min_rate_rad_s)
        if not (np.isfinite(lo) and 0.0 < lo < self._max_rate):
            raise NmGymError(f"min_rate_rad_s must lie in (0, {self._max_rate}) rad/s, got {min_rate_rad_s!r}")
        self.min_rate_rad_s = lo

    def target_rad_s(self, action: float) -> float:
        """The target command (rad/s) of an action (clipped to [-1, 1])."""
        x = min(max(float(action), -1.0), 1.0)
        return self.min_rate_rad_s * (self._max_rate / self.min_rate_rad_s) ** (0.5 * (x + 1.0))

    def step(self, action: Any) -> StepResult:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise NmGymError(f"action must be one finite number, got {action!r}")
        change = self.target_rad_s(a[0]) - self.command_rad_s
        step = self.command_step_rad_s
        self.command_rad_s = min(max(self.command_rad_s + min(max(change, -step), step), self._min_rate), self._max_rate)
        return self.env.step(self._tracking_env.rate_to_action(self.command_rad_s))


class NaturalMotionResidual(gym.Wrapper):
    """The agent learns a correction of natural motion's speed profile: ``c = b det J e^l``.

    The wrapper keeps a log gain ``l`` (0 on reset). Action ``a`` in [-1, 1] changes it,
    ``l <- clip(l + log_step * a, log_min, log_max)``, and the path-rate command sent to
    the env (before its start/stop ramp) is ``c = b * det J * exp(l)``, with det J from
    the latest observation (``det_j_scaled * DET_J_SCALE_M3``, m^3), mapped by the env's
    ``rate_to_action`` (so a negative det J commands 0, as NM does with
    ``signed_rate=False``). The zero action is therefore natural motion with gain ``b``
    exactly (:class:`nm_gym.policies.NaturalMotion`), a safe start when ``b`` is a
    little below NM-3's calibrated gain, and the command stays smooth: det J is smooth
    along the path and ``l`` moves by at most ``log_step`` per control step.

    With ``target=True`` the action picks a target log gain instead, ``a * log_max``
    for ``a >= 0`` and ``|a| * log_min`` below, and ``l`` moves towards it by at most
    ``log_step`` per step (as :class:`RateLimitedTarget` does for the command): a
    constant action is a constant gain, so a policy can express the correction as a
    direct function of the state (e.g. of det J) instead of stabilising an integrator.
    The zero action is NM in both forms.

    The observation is the env's with ``l`` and ``exp(l)`` appended (the policy sees the
    state it integrates); the env's own observation must start with the full 23-field one
    (the task family's 30 fields do; wrap this wrapper, not the other way round, in
    :class:`DropObservationFields`).

    **Per task** (``gain_of_task``, the task family ``nm_gym/PA10PathTracking-v0``): each
    reset sets ``b`` to ``gain_of_task(info["task"])``, the gain of the episode's task
    (e.g. :func:`nm_gym.train.references.task_nm_power_gain`, NM-p calibrated to the
    task's cap), so the zero action is that task's base schedule.

    Args:
        env: the nm_gym env (possibly wrapped, observation starting with the 23 base
            fields), ``signed_rate`` False.
        b_rad_s_m3: the natural-motion gain ``b`` ((rad/s)/m^3, > 0); with
            ``gain_of_task``, the gain until the first reset.
        log_step: the largest change of ``l`` per control step.
        log_min, log_max: the range of ``l`` (``log_min <= 0 <= log_max``).
        target: the action is a target of ``l`` (rate-limited), not its change.
        smoothing: ``target=True``: ``l`` moves by ``smoothing * (target - l)`` per step
            (a first-order low-pass, then the ``log_step`` limit); 1 (the default) is
            the plain rate limit. Below 1, per-step exploration noise of the target
            averages out within ~1/smoothing steps instead of accumulating in ``l``
            as a random walk.
        observe: append ``l`` and ``exp(l)`` to the observation. The target form does
            not need them (the policy can be a feedforward profile of pose, det J and
            time), and observing its own state is a feedback loop that makes policies
            dither (see train/README.md, "What we learnt").
        power_p: the exponent ``p`` of NM-p (in [0, 1)): the command is
            ``c = b sgn(det J) |det J|^(1-p) e^l`` (:class:`nm_gym.policies.NaturalMotionPower`
            with ``k = b``); 0 (the default) is NM, ``b det J e^l``.
        gain_of_task: called on every reset with the task of ``info["task"]`` (a
            :meth:`nm_gym.tasks.Task.to_dict`); returns that task's ``b`` (> 0, unit as
            ``b_rad_s_m3``). ``None``: ``b_rad_s_m3`` always.
        phase_cos, phase_sin: ``(J,)`` Fourier coefficients of the path phase ``q*``
            (dimensionless; empty: none): the base is multiplied by ``exp(sum_j
            phase_cos[j-1] cos(j q*) + phase_sin[j-1] sin(j q*))``, so the zero action is
            :class:`nm_gym.policies.PhaseModulatedNMPower` (e.g. the black-box
            search's best schedule, :mod:`nm_gym.baselines.search`).

    Raises:
        NmGymError: bad arguments, a signed-rate env, a non-finite action, or (with
            ``gain_of_task``) a reset without a task in its info or a bad gain.
    """

    def __init__(
        self,
        env: gym.Env,
        b_rad_s_m3: float,
        log_step: float = 0.02,
        log_min: float = math.log(0.25),
        log_max: float = math.log(8.0),
        target: bool = False,
        smoothing: float = 1.0,
        observe: bool = True,
        power_p: float = 0.0,
        gain_of_task: Callable[[Mapping[str, Any]], float] | None = None,
        phase_cos: Sequence[float] = (),
        phase_sin: Sequence[float] = (),
    ) -> None:
        super().__init__(env)
        ca, cb = np.asarray(phase_cos, dtype=np.float64), np.asarray(phase_sin, dtype=np.float64)
        if ca.ndim != 1 or ca.shape != cb.shape or not (np.all(np.isfinite(ca)) and np.all(np.isfinite(cb))):
            raise NmGymError(f"phase_cos and phase_sin must be finite 1-D sequences of one length, got {phase_cos!r}, {phase_sin!r}")
        self.phase_cos, self.phase_sin = ca, cb
        self._phase = 1.0 + 0.0j
        self._modulation = None  # the phase modulation, resolved once when there are terms
        if ca.size:
            from nm_gym.policies import phase_modulation

            self._modulation = phase_modulation
        self.gain_of_task = gain_of_task
        self.observe = bool(observe)
        self.power_p = float(power_p)
        if not 0.0 <= self.power_p < 1.0:
            raise NmGymError(f"power_p must lie in [0, 1), got {power_p!r}")
        self.target = bool(target)
        self.smoothing = float(smoothing)
        if not 0.0 < self.smoothing <= 1.0:
            raise NmGymError(f"smoothing must lie in (0, 1], got {smoothing!r}")
        self._tracking_env = _base(env)
        if self._tracking_env.signed_rate:
            raise NmGymError("NaturalMotionResidual needs signed_rate=False")
        b, step, lo, hi = float(b_rad_s_m3), float(log_step), float(log_min), float(log_max)
        if not (np.isfinite(b) and b > 0.0):
            raise NmGymError(f"b_rad_s_m3 must be positive and finite, got {b_rad_s_m3!r}")
        if not (np.isfinite(step) and step > 0.0):
            raise NmGymError(f"log_step must be positive and finite, got {log_step!r}")
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= 0.0 <= hi):
            raise NmGymError(f"need finite log_min <= 0 <= log_max, got {log_min!r}, {log_max!r}")
        space = _box(env)
        if space.shape[0] < len(OBS_INDEX):
            raise NmGymError(f"NaturalMotionResidual needs the env's {len(OBS_INDEX)} base observation fields first, got shape {space.shape}")
        self.b_rad_s_m3, self.log_step, self.log_min, self.log_max = b, step, lo, hi
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        extra_lo = np.array([lo, math.exp(lo)], dtype=np.float32)
        extra_hi = np.array([hi, math.exp(hi)], dtype=np.float32)
        if self.observe:
            self.observation_space = gym.spaces.Box(
                np.concatenate([space.low, extra_lo]), np.concatenate([space.high, extra_hi]), dtype=space.dtype
            )
        self.log_gain = 0.0
        self.command_rad_s = 0.0
        self._det_j_m3 = 0.0

    def _observation(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        self._det_j_m3 = float(np.float64(observation[OBS_INDEX["det_j_scaled"]]) * DET_J_SCALE_M3)
        if self._modulation is not None:
            self._phase = complex(float(observation[OBS_INDEX["cos_q_star"]]), float(observation[OBS_INDEX["sin_q_star"]]))
        if not self.observe:
            return observation
        extra = np.array([self.log_gain, math.exp(self.log_gain)], dtype=np.float32)
        return np.concatenate([np.asarray(observation, dtype=np.float32), extra])

    def reset(self, **kwargs: Any) -> tuple[NDArray[np.float32], dict[str, Any]]:
        self.log_gain = 0.0
        self.command_rad_s = 0.0
        obs, info = self.env.reset(**kwargs)
        if self.gain_of_task is not None:
            task = info.get(TASK_INFO_KEY)
            if task is None:
                raise NmGymError("NaturalMotionResidual with gain_of_task needs a task-family env (info['task'] on reset)")
            b = self.gain_of_task(task)
            if not (isinstance(b, (int, float)) and math.isfinite(b) and b > 0.0):
                raise NmGymError(f"gain_of_task must return a positive finite gain, got {b!r} for task {task!r}")
            self.b_rad_s_m3 = float(b)
        return self._observation(obs), info

    def phase_factor(self) -> float:
        """The base's phase modulation ``exp(sum_j a_j cos(j q*) + b_j sin(j q*))`` at the latest observation (1 without terms)."""
        if self._modulation is None:
            return 1.0
        return float(self._modulation([self._phase.real], [self._phase.imag], self.phase_cos, self.phase_sin)[0])

    def nm_action(self) -> NDArray[np.float32]:
        """The env action of the current command ``b det J e^l`` (det J of the latest observation)."""
        det_j = self._det_j_m3 if self.power_p == 0.0 else math.copysign(abs(self._det_j_m3) ** (1.0 - self.power_p), self._det_j_m3)
        self.command_rad_s = self.b_rad_s_m3 * det_j * self.phase_factor() * math.exp(self.log_gain)
        return self._tracking_env.rate_to_action(self.command_rad_s)

    def target_log_gain(self, action: float) -> float:
        """``target=True``: the target of ``l`` of an action in [-1, 1] (``a log_max`` / ``|a| log_min``)."""
        return action * self.log_max if action >= 0.0 else -action * self.log_min

    def step(self, action: Any) -> StepResult:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.size != 1 or not np.isfinite(a[0]):
            raise NmGymError(f"action must be one finite number, got {action!r}")
        x = float(np.clip(a[0], -1.0, 1.0))
        if self.target:
            change = self.smoothing * (self.target_log_gain(x) - self.log_gain)
            x = min(max(change / self.log_step, -1.0), 1.0)
        self.log_gain = min(max(self.log_gain + self.log_step * x, self.log_min), self.log_max)
        obs, reward, terminated, truncated, info = self.env.step(self.nm_action())
        return self._observation(obs), reward, terminated, truncated, info


class DropObservationFields(gym.ObservationWrapper):
    """Remove named fields (:data:`OBSERVATION_FIELDS` names) from the observation.

    Why: ``tracking_error`` (index 21) is a numerical by-product, ~1e-3 mm, whose size
    depends on the integrator: another integrator moves it by ~2 orders of magnitude,
    -1.4 standard deviations after VecNormalize, enough for an agent trained with one
    to break the cap with the other. A policy should not lean on it.

    Fields appended after the env's 23 (e.g. :class:`NaturalMotionResidual`'s log gain)
    are kept.

    Args:
        env: the nm_gym env (possibly wrapped), with the 23-field observation first.
        names: fields to drop.

    Raises:
        NmGymError: an unknown field name.
    """

    def __init__(self, env: gym.Env, names: Sequence[str]) -> None:
        super().__init__(env)
        unknown = sorted(set(names) - set(OBS_INDEX))
        if unknown:
            raise NmGymError(f"unknown observation field(s) {unknown}; known: {list(OBS_INDEX)}")
        space = _box(env)
        extra = list(range(len(OBS_INDEX), space.shape[0]))
        self.keep = np.array([i for name, i in OBS_INDEX.items() if name not in set(names)] + extra, dtype=np.intp)
        self.observation_space = gym.spaces.Box(space.low[self.keep], space.high[self.keep], dtype=space.dtype)

    def observation(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        return observation[self.keep]


class PhaseHarmonics(gym.ObservationWrapper):
    """Append the path phase's harmonics ``cos(j q*)``, ``sin(j q*)``, ``j = 2..J``, to the observation.

    The env observes ``cos q*`` and ``sin q*`` (``j = 1``); the higher harmonics are their
    complex powers ``(cos q* + i sin q*)^j`` (de Moivre, as
    :func:`nm_gym.policies.phase_modulation`). With them a policy that is
    linear in its observation can shape its log gain like the black-box search's
    schedule, ``sum_j a_j cos(j q*) + b_j sin(j q*)``.

    Args:
        env: the nm_gym env (possibly wrapped), with the 23-field observation first.
        harmonics: ``J`` (>= 2).

    Raises:
        NmGymError: ``harmonics`` is not an integer >= 2.
    """

    def __init__(self, env: gym.Env, harmonics: int) -> None:
        super().__init__(env)
        if isinstance(harmonics, bool) or not isinstance(harmonics, int) or harmonics < 2:
            raise NmGymError(f"harmonics must be an integer >= 2 (1 is the env's own cos q*, sin q*), got {harmonics!r}")
        self.harmonics = harmonics
        space = _box(env)
        n = 2 * (harmonics - 1)
        self._powers = np.arange(2, harmonics + 1)
        self.observation_space = gym.spaces.Box(
            np.concatenate([space.low, -np.ones(n, space.dtype)]), np.concatenate([space.high, np.ones(n, space.dtype)]), dtype=space.dtype
        )

    def observation(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        z = complex(float(observation[OBS_INDEX["cos_q_star"]]), float(observation[OBS_INDEX["sin_q_star"]])) ** self._powers
        extra = np.column_stack([z.real, z.imag]).ravel()  # cos 2q*, sin 2q*, cos 3q*, ...
        return np.concatenate([observation, extra.astype(observation.dtype)])


def wrap_env(
    env: gym.Env,
    command_step_rad_s: float,
    drop_obs_fields: Sequence[str] = (),
    initial_command_rad_s: float = 0.0,
    command_mode: str = "increment",
    nm_gain_rad_s_m3: float = 0.0,
    log_gain_step: float = 0.02,
    log_gain_min: float = math.log(0.25),
    log_gain_max: float = math.log(8.0),
    log_gain_smoothing: float = 1.0,
    observe_log_gain: bool = True,
    nm_power_p: float = 0.0,
    gain_of_task: Callable[[Mapping[str, Any]], float] | None = None,
    nm_phase_cos: Sequence[float] = (),
    nm_phase_sin: Sequence[float] = (),
    obs_phase_harmonics: int = 1,
) -> gym.Env:
    """``env`` with the training interface.

    Args:
        env: the nm_gym env.
        command_step_rad_s: > 0: :class:`IncrementalCommand` with this step; 0: the env's
            action (ignored by ``"nm-residual"``).
        drop_obs_fields: observation fields removed by :class:`DropObservationFields`.
        initial_command_rad_s: the command after reset (``"increment"`` / ``"target"``).
        command_mode: ``"increment"`` (:class:`IncrementalCommand`), ``"target"``
            (:class:`RateLimitedTarget`), when ``command_step_rad_s`` > 0; or
            ``"nm-residual"`` / ``"nm-residual-target"`` (:class:`NaturalMotionResidual`,
            the action the change / the rate-limited target of the log gain).
        nm_gain_rad_s_m3, log_gain_step, log_gain_min, log_gain_max, log_gain_smoothing:
            ``b``, ``log_step``, ``log_min``, ``log_max``, ``smoothing`` of
            :class:`NaturalMotionResidual`; ``observe_log_gain`` its ``observe``,
            ``nm_power_p`` its ``power_p``, ``gain_of_task`` its ``gain_of_task``,
            ``nm_phase_cos`` / ``nm_phase_sin`` its ``phase_cos`` / ``phase_sin``.
        obs_phase_harmonics: ``J`` > 1: :class:`PhaseHarmonics` appends the phase's
            harmonics 2..J (before the dropped fields go, so they stay).
    """
    if command_mode not in COMMAND_MODES:
        raise NmGymError(f"command_mode must be one of {COMMAND_MODES}, got {command_mode!r}")
    if command_mode.startswith("nm-residual"):
        target = command_mode == "nm-residual-target"
        env = NaturalMotionResidual(env, nm_gain_rad_s_m3, log_gain_step, log_gain_min, log_gain_max, target=target, smoothing=log_gain_smoothing, observe=observe_log_gain, power_p=nm_power_p, gain_of_task=gain_of_task, phase_cos=nm_phase_cos, phase_sin=nm_phase_sin)
        if obs_phase_harmonics > 1:
            env = PhaseHarmonics(env, obs_phase_harmonics)
        return DropObservationFields(env, drop_obs_fields) if drop_obs_fields else env
    if obs_phase_harmonics > 1:
        env = PhaseHarmonics(env, obs_phase_harmonics)
    if drop_obs_fields:
        env = DropObservationFields(env, drop_obs_fields)
    if command_step_rad_s > 0.0:
        cls = {"increment": IncrementalCommand, "target": RateLimitedTarget}[command_mode]
        env = cls(env, command_step_rad_s, initial_command_rad_s)
    return env
