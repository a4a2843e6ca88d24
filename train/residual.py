"""The agent's action and observation, written once: the NM-p residual law and the observation features.

The action steers a log gain ``l`` on a scripted base command, natural motion to a power
(:class:`nm_gym.policies.NaturalMotionPower`; ``p = 0`` is the study's eq. 8)::

    c = f k sgn(det J) |det J|^(1-p) exp(l)          (rad/s of path angle, before the env's ramp)

``f`` is ``nm_gain_fraction``, ``k`` the base's gain ((rad/s)/m^(3(1-p))). The action
``a`` in [-1, 1] picks a *target* of ``l`` (``a log_gain_max`` for ``a >= 0``, ``|a|
log_gain_min`` below); ``l`` moves by ``log_gain_smoothing`` x its distance to the target
per control step, by at most ``log_gain_step``, and stays in ``[log_gain_min,
log_gain_max]``. ``l = 0`` at every episode's start, so the zero action is the base, and
the command stays smooth (det J is smooth and ``l`` rate-limited). det J comes from the
latest raw observation (``det_j_scaled * DET_J_SCALE_M3``). With ``ramp_floor`` > 0 the
command is divided by ``max(rho, ramp_floor)``, ``rho`` the observation's ramp factor: the env
runs ``qdot* = rho c``, so its start/stop ramp no longer slows the base where ``rho >=
ramp_floor`` (the ramp-aware ceiling runs at full speed inside the ramps too; a rule scaled
by the ramp covers half its steady distance there).

With an exponent offset (``exponent_offset_min`` or ``exponent_offset_max`` nonzero) the
agent has a second action, which steers ``e`` as the first steers ``l`` (the same low pass,
its own rate limit ``exponent_offset_step`` and range), and the base becomes::

    c = f k sgn(det J) |det J|^(1-p) (|det J| / |det J_0|)^(-e) exp(l)

``det J_0`` the episode's first: the power law at ``p + e`` with the start's command. The
tuned power laws' ``p`` ranges from 0 to 0.8 over the workspace's tasks, and a slow log gain
cannot follow the fast change of ``|det J|^(-e)`` near P that a per-task ``p`` makes; the
offset gives the policy that choice in one slowly varying number.

:class:`ResidualLaw` is that state machine for a batch of rows (one per env or episode,
each reset on its own). The training env (:class:`nm_gym.train.envs.AgentEnv`) and a
loaded agent's policy (:class:`nm_gym.train.agent.AgentPolicy`) both run it, so an agent
acts on the raw benchmark env exactly as it trained. :class:`ObservationFeatures` is what
the agent's network sees of a raw observation (fields dropped, phase harmonics added),
shared the same way.

The base's ``k``: a number (``nm_power_k``; the matched-torque recipe's is NM-p*'s, from
:mod:`nm_gym.references`, written into the run's config by :func:`resolve_base`), or per
task, by probe runs (:func:`task_nm_power_gain`) on the task the episode's first
observation states (:func:`family_task_of_observation`: the family's observation carries
its task's cap, geometry and timing), so the policy needs nothing but observations.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from nm_gym.baselines.calibrate import initial_k_guess
from nm_gym.benchmarks import (
    BENCHMARK_IDS,
    FAMILY_IDS,
    STUDY_CS_RATE_RAD_S,
    matched_torque_entry,
    reported_document,
)
from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, OBS_INDEX
from nm_gym.envs.path_tracking import ALL_OBSERVATION_FIELD_NAMES, OBSERVATION_LAYOUTS, POSE_OBSERVATION_FIELDS
from nm_gym.envs.path_tracking import OBS_INDEX as FAMILY_OBS_INDEX
from nm_gym.errors import NmGymError
from nm_gym.model import with_locked_s3
from nm_gym.params import EnvParams, rate_map
from nm_gym.policies import NaturalMotionPower, check_ramp_floor, ramp_divided
from nm_gym.rollout import make_env, rollout
from nm_gym.tasks import Task
from nm_gym.train.config import TrainConfig, exponent_in_range, residual_actions

N_BASE_FIELDS = len(OBS_INDEX)
_DET_J = OBS_INDEX["det_j_scaled"]
_COS, _SIN = OBS_INDEX["cos_q_star"], OBS_INDEX["sin_q_star"]
_RAMP_FACTOR = OBS_INDEX["ramp_factor"]

def raw_field_names(n_raw: int) -> tuple[str, ...]:
    """The field names of a raw benchmark observation of ``n_raw`` fields (:data:`OBSERVATION_LAYOUTS`).

    Raises:
        NmGymError: no benchmark observation has that length.
    """
    names = OBSERVATION_LAYOUTS.get(int(n_raw))
    if names is None:
        raise NmGymError(f"no benchmark observation has {n_raw} fields; known lengths: {sorted(OBSERVATION_LAYOUTS)}")
    return names


# -- observation features --------------------------------------------------------------------------
class ObservationFeatures:
    """What the agent's network sees of a raw observation (rows of a batch, float32).

    The raw fields not dropped (in the env's order: the base 23, then the family's task
    fields, the preview's and the pose's where the layout has them), then ``cos(j q*), sin(j
    q*)`` for ``j = 2..J`` (the powers ``(cos q* + i sin q*)^j``, de Moivre, as
    :func:`nm_gym.policies.phase_modulation`).

    Args:
        n_raw: the raw observation's length (:data:`OBSERVATION_LAYOUTS`: 23 matched torque, 30 the
            family, 54 the workspace).
        drop_obs_fields: field names the agent does not see: any of :data:`ALL_OBSERVATION_FIELD_NAMES`;
            a name the layout lacks (a family field on a one-task benchmark) drops nothing.
        harmonics: ``J`` (>= 1; 1 adds nothing).

    Raises:
        NmGymError: an unknown field or a bad size.
    """

    def __init__(self, n_raw: int, drop_obs_fields: Sequence[str], harmonics: int) -> None:
        unknown = sorted(set(drop_obs_fields) - set(ALL_OBSERVATION_FIELD_NAMES))
        if unknown:
            raise NmGymError(f"unknown observation field(s) {unknown}; known: {list(ALL_OBSERVATION_FIELD_NAMES)}")
        if n_raw < N_BASE_FIELDS:
            raise NmGymError(
                f"the raw observation must start with the base env's {N_BASE_FIELDS} fields, got length {n_raw}"
            )
        if harmonics < 1:
            raise NmGymError(f"harmonics must be >= 1, got {harmonics!r}")
        dropped = set(drop_obs_fields)
        self.n_raw = n_raw
        self.names = raw_field_names(n_raw)
        self.keep = np.array([i for i, name in enumerate(self.names) if name not in dropped], dtype=np.intp)
        self.powers = np.arange(2, harmonics + 1)
        self.n_features = int(self.keep.size + 2 * self.powers.size)

    def __call__(self, observations: NDArray[np.float32]) -> NDArray[np.float32]:
        """Features (n, n_features) of raw observations (n, n_raw), all rows at once (a row's features do not depend on the batch)."""
        obs = np.asarray(observations, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != self.n_raw:
            raise NmGymError(f"observations must have shape (n, {self.n_raw}), got {obs.shape}")
        if not self.powers.size:
            return obs[:, self.keep]
        z = np.empty(obs.shape[0], dtype=np.complex128)
        z.real, z.imag = obs[:, _COS], obs[:, _SIN]
        # exp(i j q*) for j = 2..J: numpy's complex power, element by element (a row's numbers are its own).
        zj = np.power(z[:, None], self.powers[None, :])
        extra = np.empty((obs.shape[0], 2 * self.powers.size), dtype=np.float64)
        extra[:, 0::2], extra[:, 1::2] = zj.real, zj.imag  # cos 2q*, sin 2q*, cos 3q*, ...
        return np.concatenate([obs[:, self.keep], extra.astype(np.float32)], axis=1)

    def row(self, observation: NDArray[np.float32]) -> NDArray[np.float32]:
        """The features (n_features,) of one raw observation (n_raw,) float32."""
        return self(np.asarray(observation, dtype=np.float32).reshape(1, -1))[0]

    def space(self, raw: spaces.Box) -> spaces.Box:
        """The features' Box from the raw observation's (the harmonics lie in [-1, 1])."""
        n = 2 * self.powers.size
        low = np.concatenate([raw.low[self.keep], -np.ones(n, np.float32)]).astype(np.float32)
        high = np.concatenate([raw.high[self.keep], np.ones(n, np.float32)]).astype(np.float32)
        return spaces.Box(low, high, dtype=np.float32)


# -- the base's gain per task ----------------------------------------------------------------------
# Probe runs of task_nm_power_gain at most, and the relative change of k that ends them.
TASK_GAIN_MAX_PROBES = 3
TASK_GAIN_RTOL = 0.02


@functools.lru_cache(maxsize=4096)
def _task_gain(task_key: str, p: float) -> float:
    task = Task.from_dict(json.loads(task_key))
    kwargs = task.env_kwargs()
    params = EnvParams.from_kwargs(kwargs)
    speed_limits = params.joint_speed_limits_rad_s
    # The probe runs with the limits off, so its peaks are measured, not cut off.
    env = make_env(
        {**params.physics_kwargs(), "signed_rate": False, "joint_speed_limits": None, "joint_torque_limits": None}
    )
    try:
        k = initial_k_guess(env, STUDY_CS_RATE_RAD_S, p)
        for _ in range(TASK_GAIN_MAX_PROBES):
            episode = rollout(
                env, NaturalMotionPower.from_env(env, k, p), seed=0, record_series=speed_limits is not None
            )
            peak = episode.metrics.peak_joint_torque_nm
            if not peak > 0.0:
                raise NmGymError(f"NM-p probe of k = {k!r} moved no joint (peak torque {peak!r} N m)")
            scale = (task.torque_cap_nm / peak) ** 0.5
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


def task_nm_power_gain(task: Task, p: float) -> float:
    """NM-p's ``k`` ((rad/s)/m^(3(1-p))) whose peak joint torque is about the task's cap and whose joint speeds keep their limits, from probe runs.

    With gravity off the inverse-dynamics torque is quadratic in the path rate and the
    joint speeds linear, so a run at ``k_0`` with peak torque ``tau_0`` and peak joint
    speeds ``w_i`` gives ``k_1 = k_0 min(sqrt(cap / tau_0), min_i(limit_i / w_i))`` (the
    PA-10's speed limits). From NM-p starting at CS-1's rate
    (:func:`nm_gym.baselines.calibrate.initial_k_guess`), probes run until ``k`` changes by
    less than :data:`TASK_GAIN_RTOL` (at most :data:`TASK_GAIN_MAX_PROBES`, about a second
    per new task); cached per process. The benchmark's reference NM-p* runs use the
    bracketing calibration instead (:func:`nm_gym.baselines.calibrate.calibrate_nm_power`).

    Raises:
        NmGymError: ``p`` outside [0, 1).
    """
    if not (isinstance(p, (int, float)) and not isinstance(p, bool) and 0.0 <= p < 1.0):
        raise NmGymError(f"p must lie in [0, 1), got {p!r}")
    return _task_gain(task.key(), float(p))


# Family observation fields that state the episode's task (nm_gym.envs.path_tracking).
_CAP, _D = FAMILY_OBS_INDEX["torque_cap"], FAMILY_OBS_INDEX["singular_distance"]
_AX, _AY = FAMILY_OBS_INDEX["path_semi_axis_x"], FAMILY_OBS_INDEX["path_semi_axis_y"]
_DUR, _RAMP = FAMILY_OBS_INDEX["duration"], FAMILY_OBS_INDEX["ramp_time"]
# The task family's resolution: its draws are rounded to 1e-6 (nm_gym.tasks.TaskDistribution), the
# workspace's poses to 1e-3 deg.
TASK_DECIMALS = 6
POSE_DECIMALS = 3
_N_POSE = len(POSE_OBSERVATION_FIELDS)


def family_task_of_observation(observation: ArrayLike) -> Task:
    """The task an episode's first observation of a task family (``nm_gym/PA10PathFamily-v1``, ``nm_gym/PA10Workspace-v1``) states.

    Cap, closest approach to P, semi-axes, duration and ramp are fields 23-29; the start
    phase is ``atan2(sin q*, cos q*)`` at reset (taken in [-pi/2, 3pi/2)). The fields are
    float32, within 1e-7 of the task's numbers: rounded to the family's 1e-6 resolution
    they give the drawn task exactly (every held-out task and every draw of the
    distribution); a task pinned at a finer resolution is read to 1e-6. An observation with
    the task's pose (``task_pose``, the last 7 fields) adds it: the angles rounded to the
    workspace's 1e-3 deg, the tilt to 1e-6 rad.

    Raises:
        NmGymError: not a family observation, or the fields make no valid task.
    """
    obs = np.asarray(observation, dtype=np.float64).reshape(-1)
    names = OBSERVATION_LAYOUTS.get(obs.size)
    if names is None or obs.size == N_BASE_FIELDS:
        family = sorted(n for n in OBSERVATION_LAYOUTS if n != N_BASE_FIELDS)
        raise NmGymError(f"a family observation has {' or '.join(map(str, family))} fields, got {obs.size}")
    r = round(float(obs[_AX]), TASK_DECIMALS)
    ratio = round(float(obs[_AY]) / float(obs[_AX]), TASK_DECIMALS) if obs[_AX] > 0.0 else 1.0
    phase = math.atan2(float(obs[_SIN]), float(obs[_COS]))
    if phase < -0.5 * math.pi:
        phase += 2.0 * math.pi
    fields: dict[str, Any] = {
        "torque_cap_nm": round(float(obs[_CAP]), TASK_DECIMALS),
        "path_shape": "circle" if ratio == 1.0 else "ellipse",
        "radius_m": r,
        "ellipse_ratio": ratio,
        "singular_distance_m": round(float(obs[_D]), TASK_DECIMALS),
        "start_phase_rad": round(phase, TASK_DECIMALS),
        "duration_s": round(float(obs[_DUR]), TASK_DECIMALS),
        "ramp_time_s": round(float(obs[_RAMP]), TASK_DECIMALS),
    }
    if names[-1] == POSE_OBSERVATION_FIELDS[-1][0]:  # the pose's fields, last
        fields["initial_qpos_deg"] = with_locked_s3([round(float(a), POSE_DECIMALS) for a in obs[-_N_POSE:-1]])
        fields["plane_tilt_rad"] = round(float(obs[-1]), TASK_DECIMALS)
    try:
        return Task(**fields)  # type: ignore[arg-type]
    except NmGymError as exc:
        raise NmGymError(f"the observation states no valid task ({fields}): {exc}") from None


@functools.cache
def matched_torque_task(env_id: str) -> Task:
    """A matched-torque benchmark's one task (its shipped references entry)."""
    return Task.from_dict(matched_torque_entry(_document(env_id))["task"])


def task_reader(env_id: str) -> Callable[[NDArray[np.float32]], Task]:
    """The task an episode's first observation states on a benchmark id: a family's from its fields (:func:`family_task_of_observation`), a one-task benchmark's own (:func:`matched_torque_task`)."""
    if env_id in FAMILY_IDS:
        return family_task_of_observation
    return lambda observation: matched_torque_task(env_id)


def _document(env_id: str) -> str:
    """The references document of a one-task benchmark id."""
    if env_id in FAMILY_IDS:
        raise NmGymError(f"env_id must be a one-task benchmark id, got {env_id!r}")
    return reported_document(env_id)


def resolve_base(config: TrainConfig) -> TrainConfig:
    """``config`` with the base's numbers written in: ``nm_power_p`` none becomes NM-p*'s ``(p, k)`` from the references.

    The run's ``config.json`` then holds the numbers the agent acts with, so a later
    regeneration of the references does not change a trained agent.
    """
    if config.nm_power_p is not None:
        return config
    run = matched_torque_entry(_document(config.env_id))["nm_p_star"]
    return config.replace(nm_power_p=float(run["p"]), nm_power_k=float(run["k"]))


def action_map_rad_s(env_id: str) -> float:
    """The path rate (rad/s) the action +1 commands on a benchmark id (its registered ``max_path_rate``)."""
    if env_id not in BENCHMARK_IDS:
        raise NmGymError(f"env_id must be a benchmark id, got {env_id!r}")
    kwargs = gym.spec(env_id).kwargs or {}
    return float(kwargs.get("max_path_rate", EnvParams().max_path_rate))


# -- the law ----------------------------------------------------------------------------------------
class ResidualLaw:
    """The residual's state machine, one row per env or episode: observation and action -> the env's action.

    Args:
        p: the base's exponent in [0, 1).
        k: the base's gain ((rad/s)/m^(3(1-p))) before ``fraction``; ``None``: per task,
            :func:`task_nm_power_gain` of ``task_of_observation(first observation)``.
        fraction: ``nm_gain_fraction`` (> 0).
        ramp_floor: ``ramp_floor`` in [0, 1]: the command is divided by ``max(rho, ramp_floor)``,
            ``rho`` the observation's ramp factor; 0: not divided.
        exponent_offset_min, exponent_offset_max, exponent_offset_step: the exponent offset
            ``e``'s range (``min <= 0 <= max``, ``p + e`` in [0, 1)) and rate limit; both bounds 0:
            one action (the log gain), else two (the second steers ``e``, low-passed as ``l``).
        log_gain_step, log_gain_min, log_gain_max, smoothing: the log gain's rate limit,
            range and low pass (module docstring).
        task_of_observation: the task of an episode's first observation (needed when ``k`` is ``None``).
        max_path_rate_rad_s: the env's action map (action +1 commands this rate).

    Raises:
        NmGymError: a bad argument.
    """

    def __init__(
        self,
        *,
        p: float,
        k: float | None,
        fraction: float,
        log_gain_step: float,
        log_gain_min: float,
        log_gain_max: float,
        smoothing: float,
        ramp_floor: float = 0.0,
        exponent_offset_min: float = 0.0,
        exponent_offset_max: float = 0.0,
        exponent_offset_step: float = 0.01,
        task_of_observation: Callable[[NDArray[np.float32]], Task] | None = None,
        max_path_rate_rad_s: float = EnvParams().max_path_rate,
    ) -> None:
        if not 0.0 <= p < 1.0:
            raise NmGymError(f"p must lie in [0, 1), got {p!r}")
        if k is None and task_of_observation is None:
            raise NmGymError("a per-task gain (k None) needs task_of_observation")
        if k is not None and not (math.isfinite(k) and k > 0.0):
            raise NmGymError(f"k must be positive and finite, got {k!r}")
        if not (
            fraction > 0.0 and log_gain_step > 0.0 and log_gain_min <= 0.0 <= log_gain_max and 0.0 < smoothing <= 1.0
        ):
            raise NmGymError(
                f"need fraction > 0, log_gain_step > 0, log_gain_min <= 0 <= log_gain_max, 0 < smoothing <= 1; got "
                f"{fraction!r}, {log_gain_step!r}, {log_gain_min!r}, {log_gain_max!r}, {smoothing!r}"
            )
        if not (exponent_offset_min <= 0.0 <= exponent_offset_max and exponent_offset_step > 0.0):
            raise NmGymError(
                f"need exponent_offset_min <= 0 <= exponent_offset_max and exponent_offset_step > 0; got "
                f"{exponent_offset_min!r}, {exponent_offset_max!r}, {exponent_offset_step!r}"
            )
        if not exponent_in_range(p, exponent_offset_min, exponent_offset_max):
            raise NmGymError(
                f"the exponent p + e must stay in [0, 1): p {p!r}, e in [{exponent_offset_min!r}, {exponent_offset_max!r}]"
            )
        self.p, self.k, self.fraction = float(p), k, float(fraction)
        self.exponent_offset_min, self.exponent_offset_max = float(exponent_offset_min), float(exponent_offset_max)
        self.exponent_offset_step = float(exponent_offset_step)
        self.n_actions = residual_actions(self.exponent_offset_min, self.exponent_offset_max)
        self.log_gain_step, self.log_gain_min, self.log_gain_max = (
            float(log_gain_step),
            float(log_gain_min),
            float(log_gain_max),
        )
        self.smoothing = float(smoothing)
        self.ramp_floor = check_ramp_floor(ramp_floor)
        self.task_of_observation = task_of_observation
        self.max_path_rate_rad_s = float(max_path_rate_rad_s)
        self._scale, self._offset = rate_map(self.max_path_rate_rad_s, False)
        # The state, one entry per row: l, the base's gain f k and the latest command (rad/s); with
        # two actions the exponent offset e and |det J_0| (m^3), det J at the episode's start.
        self.log_gain: NDArray[np.float64] = np.zeros(0)
        self.exponent_offset: NDArray[np.float64] = np.zeros(0)
        self.abs_det_j_start_m3: NDArray[np.float64] = np.zeros(0)
        # A fixed offset per row added to e (a calibration's, :meth:`set_exponent_bias`; 0 after a reset).
        self.exponent_bias: NDArray[np.float64] = np.zeros(0)
        self.gain: NDArray[np.float64] = np.zeros(0)
        self.command_rad_s: NDArray[np.float64] = np.zeros(0)

    @classmethod
    def from_config(cls, config: TrainConfig) -> ResidualLaw:
        """The law of a resolved config (:func:`resolve_base`: ``nm_power_p`` set)."""
        if config.nm_power_p is None:
            raise NmGymError("the config's base is not resolved (nm_power_p none): resolve_base(config) first")
        task_of = task_reader(config.env_id) if config.nm_power_k is None else None
        return cls(
            p=config.nm_power_p,
            k=config.nm_power_k,
            fraction=config.nm_gain_fraction,
            log_gain_step=config.log_gain_step,
            log_gain_min=config.log_gain_min,
            log_gain_max=config.log_gain_max,
            smoothing=config.log_gain_smoothing,
            ramp_floor=config.ramp_floor,
            exponent_offset_min=config.exponent_offset_min,
            exponent_offset_max=config.exponent_offset_max,
            exponent_offset_step=config.exponent_offset_step,
            task_of_observation=task_of,
            max_path_rate_rad_s=action_map_rad_s(config.env_id),
        )

    @property
    def n_rows(self) -> int:
        """Rows the law holds state for."""
        return len(self.log_gain)

    def reset(self, observations: NDArray[np.float32], mask: ArrayLike | None = None) -> None:
        """Start new episodes in the rows of ``mask`` (``None``: every row) from their first observations (n, d).

        A batch of another size than the state's starts over (every row must be a new episode).

        Raises:
            NmGymError: a batch of a new size with a row that is not an episode start.
        """
        obs = np.asarray(observations)
        n = obs.shape[0]
        starts = np.ones(n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        if starts.size != n:
            raise NmGymError(f"episode_start has {starts.size} entries for {n} observations")
        if n != self.n_rows:
            if not starts.all():
                raise NmGymError(f"a batch of {n} observations after {self.n_rows}: every row must start an episode")
            self.log_gain, self.gain, self.command_rad_s = np.zeros(n), np.zeros(n), np.zeros(n)
            self.exponent_offset, self.abs_det_j_start_m3, self.exponent_bias = np.zeros(n), np.ones(n), np.zeros(n)
        rows = np.flatnonzero(starts)
        self.log_gain[rows] = 0.0
        self.exponent_offset[rows] = 0.0
        self.exponent_bias[rows] = 0.0
        # |det J_0|, the exponent offset's reference (a start on P, det J = 0, would make every later
        # ratio infinite: floored at the float32 observation's smallest normal).
        self.abs_det_j_start_m3[rows] = np.maximum(
            np.abs(obs[rows, _DET_J].astype(np.float64)) * DET_J_SCALE_M3, float(np.finfo(np.float32).tiny)
        )
        self.command_rad_s[rows] = 0.0
        # The start's branch: det J's sign at the episode's first observation (kept along a path off P;
        # nm_gym.policies), 1.0 on the study's pose, so the gain there is fraction x k exactly.
        direction = np.where(obs[rows, _DET_J] < 0.0, -1.0, 1.0)
        if self.k is not None:
            self.gain[rows] = self.fraction * self.k * direction
        elif self.task_of_observation is not None:  # __init__ ensures one of the two
            for i, s in zip(rows, direction):
                self.gain[i] = self.fraction * task_nm_power_gain(self.task_of_observation(obs[i]), self.p) * s

    def set_exponent_bias(self, row: int, bias: float) -> None:
        """Add ``bias`` to row ``row``'s exponent offset for the rest of its episode (a calibration's per-task exponent; 0 at reset).

        The base is then the power law at ``p + e + bias`` with the start's command (the module docstring).

        Raises:
            NmGymError: ``p + bias`` plus the offset's range leaves [0, 1), or a non-finite bias.
        """
        if not (math.isfinite(bias) and exponent_in_range(self.p + bias, self.exponent_offset_min, self.exponent_offset_max)):
            raise NmGymError(
                f"the exponent p + e + bias must stay in [0, 1): p {self.p!r}, e in [{self.exponent_offset_min!r}, "
                f"{self.exponent_offset_max!r}], bias {bias!r}"
            )
        self.exponent_bias[row] = float(bias)

    def target_log_gain(self, actions: ArrayLike) -> NDArray[np.float64]:
        """The targets of ``l`` of actions in [-1, 1], element by element (``a log_gain_max`` for ``a >= 0``, else ``|a| log_gain_min``)."""
        a = np.asarray(actions, dtype=np.float64)
        return np.where(a >= 0.0, a * self.log_gain_max, -a * self.log_gain_min)

    def target_exponent_offset(self, actions: ArrayLike) -> NDArray[np.float64]:
        """The targets of ``e`` of second actions in [-1, 1] (``a exponent_offset_max`` for ``a >= 0``, else ``|a| exponent_offset_min``)."""
        a = np.asarray(actions, dtype=np.float64)
        return np.where(a >= 0.0, a * self.exponent_offset_max, -a * self.exponent_offset_min)

    def _low_pass(
        self, state: NDArray[np.float64], target: NDArray[np.float64], step: float, low: float, high: float
    ) -> NDArray[np.float64]:
        """``state`` moved towards ``target`` by ``smoothing`` x the distance, at most ``step``, kept in [low, high]."""
        x = np.minimum(np.maximum(self.smoothing * (target - state) / step, -1.0), 1.0)
        return np.minimum(np.maximum(state + step * x, low), high)

    def act(self, observations: NDArray[np.float32], actions: ArrayLike) -> NDArray[np.float32]:
        """The env actions (n, 1) float32 of the agent's actions (n, n_actions) at observations (n, d); advances ``l`` (and ``e``).

        Raises:
            NmGymError: shapes that do not match the state, or a non-finite action.
        """
        obs = np.asarray(observations)
        n = obs.shape[0]
        a = np.asarray(actions, dtype=np.float64)
        if n != self.n_rows or a.size != n * self.n_actions:
            raise NmGymError(
                f"act needs {self.n_actions} action(s) per row of the {self.n_rows} reset rows, got actions "
                f"{np.shape(actions)} for observations {obs.shape}"
            )
        a = a.reshape(n, self.n_actions)
        if not np.isfinite(a).all():
            raise NmGymError(f"actions must be finite, got {actions!r}")
        x = np.minimum(np.maximum(a, -1.0), 1.0)
        log_gain = self._low_pass(
            self.log_gain, self.target_log_gain(x[:, 0]), self.log_gain_step, self.log_gain_min, self.log_gain_max
        )
        det_j = obs[:, _DET_J].astype(np.float64) * DET_J_SCALE_M3
        # exp and the power by libm, row by row (Python's math, as the scalar law): numpy's SIMD
        # loops may round them otherwise on some CPUs, and an agent must act as it trained.
        exp_l = np.fromiter(map(math.exp, log_gain.tolist()), np.float64, n)
        if self.p == 0.0:
            base = det_j
        else:
            powers = map(math.pow, np.abs(det_j).tolist(), itertools.repeat(1.0 - self.p))
            base = np.copysign(np.fromiter(powers, np.float64, n), det_j)
        if self.n_actions > 1 or self.exponent_bias.any():  # the exponent p + e: the base times (|det J| / |det J_0|)^(-e)
            e = self.exponent_offset
            if self.n_actions > 1:
                e = self._low_pass(
                    e,
                    self.target_exponent_offset(x[:, 1]),
                    self.exponent_offset_step,
                    self.exponent_offset_min,
                    self.exponent_offset_max,
                )
            ratio = np.maximum(np.abs(det_j), float(np.finfo(np.float32).tiny)) / self.abs_det_j_start_m3
            total = (e + self.exponent_bias).tolist()
            base = base * np.fromiter(map(math.pow, ratio.tolist(), [-t for t in total]), np.float64, n)
            self.exponent_offset = e
        if self.ramp_floor > 0.0:  # the env runs qdot* = rho c: the base as NM-p's with its ramp divided out
            base = ramp_divided(base, obs[:, _RAMP_FACTOR], self.ramp_floor)
        self.log_gain = log_gain
        self.command_rad_s = self.gain * base * exp_l
        # nm_gym.params.rates_to_actions: (c - offset) / scale clipped to [-1, 1], then float32.
        u = np.minimum(np.maximum((self.command_rad_s - self._offset) / self._scale, -1.0), 1.0)
        return u.astype(np.float32).reshape(-1, 1)
