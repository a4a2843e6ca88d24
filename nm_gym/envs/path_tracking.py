"""``nm_gym/PA10PathFamily-v1``: a new task (path, distance to P, start, timing, torque cap) every episode."""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import time
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from nm_gym import references
from nm_gym.benchmarks import RENDER_ARGUMENTS
from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, PA10CircleTrackingEnv
from nm_gym.envs.circle_tracking import OBSERVATION_FIELDS as BASE_OBSERVATION_FIELDS
from nm_gym.errors import NmGymError, UnreachablePathError, check_bool
from nm_gym.kinematics import PA10Kinematics
from nm_gym.params import EnvParams
from nm_gym.preview import PREVIEW_OFFSETS_RAD, PreviewTable, build_table
from nm_gym.tasks import (
    TASK_SETS,
    WORKSPACE_DISTRIBUTION,
    WORKSPACE_TASK_SETS,
    Task,
    TaskDistribution,
    load_task_set,
)

# (name, unit, bound) of the fields appended to the base env's 23.
TASK_OBSERVATION_FIELDS: tuple[tuple[str, str, float], ...] = (
    ("torque_cap", "N m", 1e6),
    ("peak_torque_over_cap", "1", 1e6),
    ("singular_distance", "m", 10.0),
    ("path_semi_axis_x", "m", 10.0),
    ("path_semi_axis_y", "m", 10.0),
    ("duration", "s", 1e7),
    ("ramp_time", "s", 1e7),
)
OBSERVATION_FIELDS: tuple[tuple[str, str, float], ...] = (*BASE_OBSERVATION_FIELDS, *TASK_OBSERVATION_FIELDS)
OBS_INDEX: dict[str, int] = {name: i for i, (name, _, _) in enumerate(OBSERVATION_FIELDS)}
_RATIO_INDEX = OBS_INDEX["peak_torque_over_cap"]
_RATIO_BOUND = OBSERVATION_FIELDS[_RATIO_INDEX][2]

# (name, unit, bound, divisor) of each previewed quantity (nm_gym.preview.PREVIEW_QUANTITIES, in
# order): the observation holds the quantity over the divisor (det J and adj(J) t* scaled as the
# base env's det_j_scaled).
PREVIEW_QUANTITY_FIELDS: tuple[tuple[str, str, float, float], ...] = (
    ("preview_det_j_scaled", f"det J / {DET_J_SCALE_M3} m^3", 1e4, DET_J_SCALE_M3),
    ("preview_curvature", "1/m", 1e6, 1.0),
    ("preview_demand_inv", "rad/rad", 1e6, 1.0),
    ("preview_demand_adj_scaled", f"{DET_J_SCALE_M3} m^3 rad/rad", 1e4, DET_J_SCALE_M3),
)
# (name, unit, bound) of the fields preview=True appends to the 30: the quantities at each offset
# of PREVIEW_OFFSETS_RAD in turn (suffix 1 .. 4), then the cap's margin now.
PREVIEW_OBSERVATION_FIELDS: tuple[tuple[str, str, float], ...] = (
    *(
        (f"{name}_{k}", unit, bound)
        for k in range(1, len(PREVIEW_OFFSETS_RAD) + 1)
        for name, unit, bound, _ in PREVIEW_QUANTITY_FIELDS
    ),
    ("cap_margin", "1", 1e6),
)
OBSERVATION_FIELDS_WITH_PREVIEW: tuple[tuple[str, str, float], ...] = (*OBSERVATION_FIELDS, *PREVIEW_OBSERVATION_FIELDS)
# (name, unit, bound) of the fields task_pose=True appends last: where the task puts the arm and
# the path (the reference pose's active joints, the plane's tilt), constant within an episode.
POSE_OBSERVATION_FIELDS: tuple[tuple[str, str, float], ...] = (
    *((f"pose_{name}", "deg", 360.0) for name in ("S1", "S2", "E1", "E2", "W1", "W2")),
    ("plane_tilt", "rad", 2.0),
)


def observation_fields(preview: bool, task_pose: bool) -> tuple[tuple[str, str, float], ...]:
    """The family env's observation fields (name, unit, bound), in order: the 30, then the preview's 17, then the pose's 7."""
    return (*OBSERVATION_FIELDS, *(PREVIEW_OBSERVATION_FIELDS if preview else ()), *(POSE_OBSERVATION_FIELDS if task_pose else ()))


# The raw observations of the benchmarks by length (each layout's is its own): the base env's 23 and
# the family env's of each preview / task_pose choice (30, 37, 47, 54), as field names; and every
# name of any of them, in first-seen order (what a training config may drop).
OBSERVATION_LAYOUTS: dict[int, tuple[str, ...]] = {
    len(fields): tuple(name for name, _, _ in fields)
    for fields in (BASE_OBSERVATION_FIELDS, *(observation_fields(p, t) for p in (False, True) for t in (False, True)))
}
ALL_OBSERVATION_FIELD_NAMES: tuple[str, ...] = tuple(dict.fromkeys(n for names in OBSERVATION_LAYOUTS.values() for n in names))


def pose_fields(task: Task) -> NDArray[np.float32]:
    """A task's :data:`POSE_OBSERVATION_FIELDS`: its reference pose's active joints (Degrees; the home pose for None) and its plane's tilt (Radians)."""
    return np.array([*task.active_pose_deg, task.plane_tilt_rad], dtype=np.float32)


OBS_INDEX_WITH_PREVIEW: dict[str, int] = {name: i for i, (name, _, _) in enumerate(OBSERVATION_FIELDS_WITH_PREVIEW)}
_PREVIEW_DIVISORS = np.array([divisor for *_, divisor in PREVIEW_QUANTITY_FIELDS])
_PREVIEW_HIGH = np.array([bound for _, _, bound in PREVIEW_OBSERVATION_FIELDS], dtype=np.float32).astype(np.float64)
# Plain-float copies for the single env's preview_floats.
_PREVIEW_DIVISOR_FLOATS = tuple(float(d) for d in _PREVIEW_DIVISORS) * len(PREVIEW_OFFSETS_RAD)
_PREVIEW_HIGH_FLOATS = tuple(_PREVIEW_HIGH.tolist())

# The base env's arguments a task sets; the others pass through this env's keyword arguments.
TASK_ENV_ARGUMENTS: tuple[str, ...] = (
    "radius",
    "duration",
    "ramp_time",
    "joint_torque_limits",
    "path_shape",
    "ellipse_ratio",
    "singular_distance_m",
    "start_phase_rad",
    "initial_qpos_deg",
    "plane_tilt_rad",
)
# Tasks whose observation fields are kept (the geometry of each is cached by the base env's module).
MAX_CACHED_TASKS = 4096
# Tasks whose preview tables are kept (about 30 kB each; a drawn task is seldom met twice, a
# held-out set has 24).
MAX_CACHED_TABLES = 64
# What a reset to a new task may take (Milliseconds); python -m nm_gym.envs.path_tracking says whether it holds.
NEW_TASK_RESET_BUDGET_MS = 50.0
# Samples of one lap for the measured closest approach to P of a task of the study's geometry.
_CLOSEST_APPROACH_SAMPLES = 2001


def preview_observation(quantities: NDArray[np.float64], torque_over_cap: ArrayLike) -> NDArray[np.float64]:
    """The preview fields (..., 17) of :data:`PREVIEW_OBSERVATION_FIELDS`, float64, inside their bounds.

    The vector env's (:mod:`nm_gym.vector.family`); the single env computes it in plain floats
    (:func:`preview_floats`).

    Args:
        quantities: (..., K, 4) the :data:`~nm_gym.preview.PREVIEW_QUANTITIES` at the K
            offsets ahead (:meth:`~nm_gym.preview.PreviewTable.at`).
        torque_over_cap: (...) ``max_j abs(tau_j) / cap`` now.

    Returns:
        For each offset in turn its four quantities (over their divisors), then the cap's
        margin ``1 - torque_over_cap``; clipped into the Box, NaN (a diverging torque) as 0, as
        the base env clips its fields.
    """
    # preview_floats is this in plain floats: change both or neither.
    lead = quantities.shape[:-2]
    out = np.empty((*lead, len(PREVIEW_OBSERVATION_FIELDS)))
    out[..., :-1] = (quantities / _PREVIEW_DIVISORS).reshape(*lead, -1)
    out[..., -1] = np.subtract(1.0, torque_over_cap)
    np.minimum(out, _PREVIEW_HIGH, out=out)
    np.maximum(out, -_PREVIEW_HIGH, out=out)
    if np.isnan(out).any():
        out = np.nan_to_num(out)
    return out


def preview_floats(quantities: Sequence[float], torque_over_cap: float) -> list[float]:
    """:func:`preview_observation` of one env in plain floats: the same operations, the same values to the bit.

    Args:
        quantities: the 16 quantities ahead, offset by offset (:meth:`~nm_gym.preview.PreviewTable.at_floats`).
        torque_over_cap: ``max_j abs(tau_j) / cap`` now.
    """
    out = [x / d for x, d in zip(quantities, _PREVIEW_DIVISOR_FLOATS)]
    out.append(1.0 - torque_over_cap)
    # np.minimum then np.maximum: a value past its bound becomes the bound, NaN 0 (nan_to_num).
    return [x if -h <= x <= h else (0.0 if x != x else math.copysign(h, x)) for x, h in zip(out, _PREVIEW_HIGH_FLOATS)]


def closest_approach_m(path: Any, n: int = _CLOSEST_APPROACH_SAMPLES) -> float:
    """Smallest horizontal distance (Metres) of one lap of ``path`` to its singular point P.

    The tip orientation is held and the path is horizontal, so this is also the closest
    approach of the wrist centre to the S1 axis.
    """
    points = path.sample(n)
    p = np.asarray(path.singular_point_m, dtype=np.float64)
    return float(np.min(np.hypot(points[:, 0] - p[0], points[:, 1] - p[1])))


class PA10PathTrackingEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """The PA-10's tip tracks a path near its shoulder singularity; every episode is a new task.

    Registered as the benchmark ``nm_gym/PA10PathFamily-v1`` (its defaults are the benchmark).

    ## Description
    The base env, :class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv`
    (``nm_gym/PA10CircleTracking-v1``), with its path, start, timing and torque cap set per
    episode: a :class:`~nm_gym.tasks.Task` (shape circle or ellipse and its size, the
    closest approach ``d`` to the singular point P, the start phase, duration and ramp,
    the torque cap) drawn from a :class:`~nm_gym.tasks.TaskDistribution` with
    ``self.np_random``, or taken in order from a held-out set (``task_set``). A new task
    is set on the same physics (:meth:`PA10CircleTrackingEnv.configure`), so memory stays
    flat however many tasks an env meets. The agent still sets the path rate; it sees the
    task in the observation.

    ## Action space
    The base env's: ``Box(-1, 1, (1,), float32)``, the commanded path rate (rad/s) before
    the env's ramp and blend.

    ## Observation space
    ``Box(-high, high, (30,), float32)``: the base env's 23 fields (its table, indices
    0-22), then:

    | index | field | unit | source |
    |---|---|---|---|
    | 23 | torque cap | N m | ``task.torque_cap_nm`` (the base env's ``joint_torque_limits``) |
    | 24 | running peak joint torque / cap | 1 | ``info["peak_joint_torque_nm"] / task.torque_cap_nm`` |
    | 25 | closest approach of the path to P, d | m | ``task.singular_distance_m``; for ``None`` (the study's geometry) measured on the path |
    | 26 | semi-axis along x_a (towards P) | m | ``task.radius_m`` |
    | 27 | semi-axis along y_a | m | ``task.radius_m * task.ellipse_ratio`` |
    | 28 | episode duration | s | ``task.duration_s`` |
    | 29 | ramp time | s | ``task.ramp_time_s`` |

    With ``task_pose=True`` the 7 fields of :data:`POSE_OBSERVATION_FIELDS` come last (after the
    preview's, if any): ``pose_S1`` .. ``pose_W2``, the task's reference pose (its
    ``initial_qpos_deg`` without the locked S3; the home pose for None; Degrees), and
    ``plane_tilt``, its ``plane_tilt_rad`` (Radians), constant within an episode.
    ``nm_gym/PA10Workspace-v1`` has both (``Box(54,)``).

    Fields 23 and 25-29 are constant within an episode. The base env's bounds hold for
    0-22 (its ``laps`` bound raised to the longest duration the distribution draws).

    With ``preview=True``, ``Box(-high, high, (47,), float32)``: the 30 fields, then what a
    planner uses, previewed ahead (:mod:`nm_gym.preview`): for each offset ``delta_k`` of
    :data:`~nm_gym.preview.PREVIEW_OFFSETS_RAD` in turn (0.1, 0.25, 0.5, 1.0 rad of path angle,
    ``k = 1 .. 4``; ahead means towards larger ``q*``) the task's quantities at ``q* + delta_k``,
    then the cap's margin now. Names, units and bounds: :data:`PREVIEW_OBSERVATION_FIELDS`
    (indices by name: :data:`OBS_INDEX_WITH_PREVIEW`, or the env's ``obs_index``):

    | indices | field | unit | source |
    |---|---|---|---|
    | 30, 34, 38, 42 | ``preview_det_j_scaled_k``: det J at ``q* + delta_k`` / DET_J_SCALE_M3 (signed) | det J / 0.01 m^3 | ``env.preview_table.at(q* + delta_k)[:, 0]`` |
    | 31, 35, 39, 43 | ``preview_curvature_k``: the path's curvature there | 1/m | ``[:, 1]`` |
    | 32, 36, 40, 44 | ``preview_demand_inv_k``: ``max_j abs((J^-1 t*)_j)``, joint rate per unit path rate | rad/rad | ``[:, 2]`` |
    | 33, 37, 41, 45 | ``preview_demand_adj_scaled_k``: ``max_j abs((adj(J) t*)_j)`` / DET_J_SCALE_M3, natural motion's joint rate per unit gain | 0.01 m^3 rad/rad | ``[:, 3]`` |
    | 46 | ``cap_margin``: ``1 - max_j abs(tau_j) / cap``, tau the torque now | 1 | ``1 - max(abs(info["joint_torque_nm"])) / task.torque_cap_nm`` |

    The quantities come from the task's table along one lap of its path (joint poses by IK
    continuation from the episode's start, interpolated linearly between 257 samples, at most
    0.15 % off exact IK on the drawn tasks), built once per task and cached (with
    ``initial_qpos_noise_deg`` once per reset, since each perturbed start has a path of its
    own). ``cap_margin`` is the instantaneous counterpart of field 24 (the running peak): the
    torque of the latest sample, the one the cap bounds (with ``torque_measure=
    "gravity_removed"`` in the physics modes, ``info["joint_torque_gravity_removed_nm"]``);
    below 0 past the cap. A task through P (``singular_distance_m=0``) has no table: det J
    changes sign at P, so ``reset`` refuses it with ``NmGymError`` naming the task. Every
    field is clipped into its bound (NaN as 0), so no observation holds inf or NaN.

    ## Rewards
    The base env's reward with a task's matched-torque weights (:data:`nm_gym.tasks.TASK_REWARD_KWARGS`):
    the distance travelled (1 per metre), and crossing the cap ends the episode and costs
    ``violation_penalty`` (5 m) once. Keyword arguments of the base env (e.g.
    ``violation_penalty``, ``limit_mode``) pass through and override them: with
    ``limit_mode="cost"`` crossing the cap does not end the episode and is charged
    through the base env's ``info["cost"]`` instead (Safety-Gymnasium's convention).

    ## Score
    A task with shipped references (every held-out task, and the study's task at the
    matched cap; :mod:`nm_gym.references`) reports the normalised score in the ``info`` of
    the episode's last step (``info["score"]``, :mod:`nm_gym.score`), unless a base env
    argument other than rendering changes the task.

    ## Info
    The base env's info (every key, with the reward terms on ``step``), plus ``task``: the
    episode's task as a dict (:meth:`nm_gym.tasks.Task.to_dict`), and with a ``task_set``
    ``task_index``, the task's index in the set.

    ## Starting state
    ``reset(options={"task": task})`` (a :class:`~nm_gym.tasks.Task` or its dict) pins the
    episode's task, ``reset(options={"task_index": i})`` the set's task ``i``; else the
    env's ``task`` argument if given; else, with a ``task_set``, its tasks in order
    (``reset(seed=s)`` restarts the order at task ``s mod n``, so sub-env ``i`` of a vector
    env seeded ``s`` starts with task ``s + i``); else a draw from the distribution with
    ``self.np_random`` (seeded through ``reset(seed=...)``). Then the base env's starting
    state for that task. A task is validated when it is built
    (:class:`~nm_gym.tasks.Task`), so a bad pinned task raises ``NmGymError`` in ``reset``
    before any step. A reset to a new task costs about 17 ms (the IK to its start and the
    lap check; ``python -m nm_gym.envs.path_tracking`` times it), a task met before 0.2 ms;
    ``preview=True`` adds its table, about 10 ms (``--preview`` times it).

    ## Episode end
    The base env's (duration, or a limit flagged in ``info``); ``truncated`` is never set.

    ## Arguments
    | argument | default | meaning |
    |---|---|---|
    | distribution | ``TaskDistribution()`` | the ranges tasks are drawn from (a ``TaskDistribution`` or its dict) |
    | task | None | a task (or its dict) used by every reset without options |
    | task_set | None | ``"validation"`` or ``"test"``: the held-out tasks (:mod:`nm_gym.tasks`), in order |
    | preview | False | a bool: append the preview of the path ahead and the cap's margin (47 fields, Observation space); False: the 30 fields |
    | task_pose | False | a bool: append the task's reference pose and plane tilt last (7 fields, Observation space) |
    | ``**base_kwargs`` | | keyword arguments of the base env except the task's own (``radius``, ``duration``, ``ramp_time``, ``joint_torque_limits``, ``path_shape``, ``ellipse_ratio``, ``singular_distance_m``, ``start_phase_rad``, ``initial_qpos_deg``, ``plane_tilt_rad``: rejected) |

    ## Version history
    * v1, later: a task's ``initial_qpos_deg`` (the arm's reference pose) and ``plane_tilt_rad``
      (the path plane turned about x_a) are task fields, so a base argument no longer; the
      workspace family ``nm_gym/PA10Workspace-v1`` (:func:`make_workspace_env`) draws them.
      A task of the home pose and the horizontal plane runs as before.
    * v1: ``nm_gym/PA10PathFamily-v1``: ``task_set``, ``reset(options={"task_index": i})``,
      ``info["task_index"]`` and ``info["score"]``; a new task is set on the same physics
      (v0 built a base env per task). Episodes are v0's for the same task. Later the
      ``preview`` argument (the 47-field observation with the path ahead and the cap's margin);
      the registered id keeps ``preview=False``, whose observations are the 30 fields as before,
      bit for bit.
    * v0: ``nm_gym/PA10PathTracking-v0``, initial release.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        *,
        distribution: TaskDistribution | Mapping[str, Any] | None = None,
        task: Task | Mapping[str, Any] | None = None,
        task_set: str | None = None,
        preview: bool = False,
        task_pose: bool = False,
        **base_kwargs: Any,
    ) -> None:
        self.preview = check_bool("preview", preview)
        self.task_pose = check_bool("task_pose", task_pose)
        if task_set is not None and (distribution is not None or task is not None):
            raise NmGymError(f"task_set {task_set!r} runs the held-out tasks; give it without a distribution or a task")
        if task_set is not None and task_set not in TASK_SETS:
            raise NmGymError(f"task_set must be None or one of {list(TASK_SETS)}, got {task_set!r}")
        if distribution is None:
            distribution = TaskDistribution()
        elif isinstance(distribution, Mapping):
            distribution = TaskDistribution.from_dict(distribution)
        elif not isinstance(distribution, TaskDistribution):
            raise NmGymError(f"distribution must be a TaskDistribution or its dict, got {distribution!r}")
        self.distribution = distribution
        owned = sorted(set(base_kwargs) & set(TASK_ENV_ARGUMENTS))
        if owned:
            raise NmGymError(f"{owned} are set by the task; give a task (or a distribution) instead")
        unknown = sorted(set(base_kwargs) - set(EnvParams.field_names()))
        if unknown:
            raise NmGymError(f"unknown env arguments {unknown}; known: {sorted(set(EnvParams.field_names()) - set(TASK_ENV_ARGUMENTS))}")
        if "score_ceiling_m" in base_kwargs:
            raise NmGymError("score_ceiling_m is each task's reference ceiling (nm_gym.references); it is not an argument here")
        self.base_kwargs = dict(base_kwargs)
        # The score applies to a task as the references ran it: no base argument but rendering changed.
        self._scored = not (set(base_kwargs) - RENDER_ARGUMENTS)
        self.pinned_task = None if task is None else _as_task(task)
        self.task_set = task_set
        self.set_tasks: tuple[Task, ...] = tuple(load_task_set(task_set)) if task_set is not None else ()
        self._next_index = 0
        self.task_index: int | None = None
        self.render_mode = base_kwargs.get("render_mode")

        # task key -> the task's observation fields 23-29 (small arrays; most recent last).
        self._task_fields: OrderedDict[str, NDArray[np.float32]] = OrderedDict()
        # task key -> the task's preview table (preview=True; most recent last), and the episode's.
        self._tables: OrderedDict[str, PreviewTable] = OrderedDict()
        self._table: PreviewTable | None = None
        first = self.pinned_task or (self.set_tasks[0] if self.set_tasks else Task(torque_cap_nm=1.0))
        self.base_env = PA10CircleTrackingEnv.from_params(self._params_of(first))
        # The preview's IK runs on kinematics of its own (the base env's hold its episode's pose).
        self._preview_kin = PA10Kinematics(self.base_env.model) if self.preview else None
        self._set_task(first)
        base_high = cast(spaces.Box, self.base_env.observation_space).high.astype(np.float64)
        params = self.base_env.params
        durations = [t.duration_s for t in self.set_tasks] or [distribution.duration_s[1], first.duration_s]
        i = OBS_INDEX["laps"]
        base_high[i] = max(base_high[i], params.max_path_rate * max(durations) / (2.0 * math.pi) + 1.0)
        #: The observation's fields (name, unit, bound), in order, and their indices by name.
        self.observation_fields = observation_fields(self.preview, self.task_pose)
        self.obs_index = {name: i for i, (name, _, _) in enumerate(self.observation_fields)}
        high = np.concatenate((base_high, [b for _, _, b in self.observation_fields[len(base_high) :]])).astype(np.float32)
        self._obs_high = high
        self.observation_space = spaces.Box(-high, high, dtype=np.float32)
        self._n_obs, self._n_base, self._n_task = len(self.observation_fields), len(BASE_OBSERVATION_FIELDS), len(OBSERVATION_FIELDS)
        # The preview's fields end where the pose's begin (task_pose=True: the last 7).
        self._n_preview_end = self._n_task + (len(PREVIEW_OBSERVATION_FIELDS) if self.preview else 0)
        # The torque the cap bounds, in info (the physics modes' torque_measure="gravity_removed": less gravity).
        params = self.base_env.params
        gravity_removed = params.dynamics != "kinematic" and params.torque_measure == "gravity_removed"
        self._torque_key = "joint_torque_gravity_removed_nm" if gravity_removed else "joint_torque_nm"
        self.action_space = self.base_env.action_space

    # -- tasks ------------------------------------------------------------------------------------
    def base_env_kwargs(self, task: Task) -> dict[str, Any]:
        """The base env's keyword arguments for ``task``: the task's, then this env's ``base_kwargs``."""
        return {**task.env_kwargs(), **self.base_kwargs}

    def _params_of(self, task: Task) -> EnvParams:
        kwargs = self.base_env_kwargs(task)
        if self._scored:
            entry = references.entry_for_key(task.key())
            kwargs["score_ceiling_m"] = None if entry is None else references.ceiling_m(entry)
        try:
            return EnvParams.from_kwargs(kwargs)
        except NmGymError as exc:
            raise type(exc)(f"task {task.to_dict()} with {self.base_kwargs}: {exc}") from exc

    def _fields_of(self, task: Task) -> NDArray[np.float32]:
        """The task's observation fields 23-29 (cached per task)."""
        key = task.key()
        cached = self._task_fields.get(key)
        if cached is not None:
            self._task_fields.move_to_end(key)
            return cached
        d = task.singular_distance_m
        if d is None:  # the study's geometry: measured on the path (the path's own figure where it has one)
            exact = getattr(self.base_env.path, "closest_approach_m", None)
            d = float(exact()) if callable(exact) else closest_approach_m(self.base_env.path)
        ax, ay = task.semi_axes_m
        fields = np.array([task.torque_cap_nm, 0.0, d, ax, ay, task.duration_s, task.ramp_time_s], dtype=np.float32)
        self._task_fields[key] = fields
        if len(self._task_fields) > MAX_CACHED_TASKS:
            self._task_fields.popitem(last=False)
        return fields

    def _table_of(self, task: Task) -> PreviewTable:
        """The task's preview table from its nominal start (cached per task)."""
        key = task.key()
        cached = self._tables.get(key)
        if cached is not None:
            self._tables.move_to_end(key)
            return cached
        table = self._build_table(task, self.base_env.start_qpos_rad)
        self._tables[key] = table
        if len(self._tables) > MAX_CACHED_TABLES:
            self._tables.popitem(last=False)
        return table

    def _build_table(self, task: Task, start_qpos_rad: NDArray[np.float64]) -> PreviewTable:
        base = self.base_env
        kin = cast(PA10Kinematics, self._preview_kin)  # preview=True: set in __init__
        try:
            return build_table(kin, base.path, start_qpos_rad, base.params.start_phase_rad)
        except NmGymError as exc:
            raise UnreachablePathError(f"task {task.to_dict()} has no preview (preview=True): {exc}") from exc

    def _set_task(self, task: Task) -> None:
        if getattr(self, "task", None) == task:
            return  # the base env already holds this task (its episode ends at the next reset)
        try:
            self.base_env.configure(self._params_of(task))
        except NmGymError as exc:
            raise type(exc)(f"task {task.to_dict()} with {self.base_kwargs}: {exc}") from exc
        self.task = None  # until the task is set in full: a refused preview leaves none set
        if self.preview and self.base_env.params.initial_qpos_noise_deg == 0.0:
            self._table = self._table_of(task)
        self.task = task
        self._task_dict = task.to_dict()
        self._task_obs = self._fields_of(task)
        self._pose_obs = pose_fields(task)
        self._inv_cap = 1.0 / task.torque_cap_nm

    @property
    def preview_table(self) -> PreviewTable | None:
        """The episode's preview table (:mod:`nm_gym.preview`); None without ``preview``."""
        return self._table

    @property
    def params(self) -> EnvParams:
        """The current task's base env settings."""
        return self.base_env.params

    @property
    def start_det_sign(self) -> float:
        """The sign of det J at the current task's nominal start (its base env's)."""
        return self.base_env.start_det_sign

    @property
    def next_task_index(self) -> int:
        """With a ``task_set``: the index of the task the next reset without options takes."""
        return self._next_index

    @next_task_index.setter
    def next_task_index(self, index: int) -> None:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < max(1, len(self.set_tasks)):
            raise NmGymError(f"next_task_index must be an integer in [0, {max(1, len(self.set_tasks)) - 1}], got {index!r}")
        self._next_index = int(index)

    # -- observation ------------------------------------------------------------------------------
    def _obs(self, base_obs: NDArray[np.float32], info: Mapping[str, Any]) -> NDArray[np.float32]:
        # The base env keeps its fields inside its bounds (ours are the same or wider); of the
        # task's fields only the running ratio can grow, and only a diverging run past 1e6.
        obs = np.empty(self._n_obs, dtype=np.float32)
        obs[: self._n_base] = base_obs
        obs[self._n_base : self._n_task] = self._task_obs
        obs[_RATIO_INDEX] = min(info["peak_joint_torque_nm"] * self._inv_cap, _RATIO_BOUND)
        if self._table is not None:  # plain floats: the vector env's preview_observation to the bit, cheaper for one env
            ahead = self._table.at_floats(info["q_star_rad"], PREVIEW_OFFSETS_RAD)
            torque_over_cap = float(np.abs(info[self._torque_key]).max()) * self._inv_cap  # NaN if any is (as the vector env's)
            obs[self._n_task : self._n_preview_end] = preview_floats(ahead, torque_over_cap)
        if self.task_pose:
            obs[self._n_preview_end :] = self._pose_obs
        return obs

    def _annotate(self, info: dict[str, Any]) -> dict[str, Any]:
        info["task"] = dict(self._task_dict)
        if self.task_index is not None:
            info["task_index"] = self.task_index
        return info

    # -- Gymnasium API ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"task", "task_index"})
        if unknown:
            raise NmGymError(f"unknown reset options {unknown}; known: ['task', 'task_index']")
        if options.get("task") is not None and options.get("task_index") is not None:
            raise NmGymError("reset options: give 'task' or 'task_index', not both")
        self.task_index = None
        if options.get("task") is not None:
            task = _as_task(options["task"])
        elif options.get("task_index") is not None:
            index = options["task_index"]
            if not self.set_tasks:
                raise NmGymError("reset option 'task_index' needs an env made with task_set='validation' or 'test'")
            if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < len(self.set_tasks):
                raise NmGymError(f"task_index must be an integer in [0, {len(self.set_tasks) - 1}], got {index!r}")
            self.task_index = int(index)
            task = self.set_tasks[self.task_index]
        elif self.pinned_task is not None:
            task = self.pinned_task
        elif self.set_tasks:
            if seed is not None:
                self._next_index = seed % len(self.set_tasks)
            self.task_index = self._next_index
            self._next_index = (self._next_index + 1) % len(self.set_tasks)
            task = self.set_tasks[self.task_index]
        else:
            # preview=True: a draw whose lap the preview's IK cannot follow (finer than the task's own check) is redrawn too.
            task = self.distribution.sample(self.np_random, accept=self._set_task if self.preview else None)
        self._set_task(task)
        # The base env's own generator drives its start noise: seed it from ours.
        base_seed = int(self.np_random.integers(2**31 - 1))
        obs, info = self.base_env.reset(seed=base_seed)
        if self.preview and self.base_env.params.initial_qpos_noise_deg > 0.0:
            # A perturbed start has a path of its own: its table is the episode's (the reference's start in the physics modes).
            self._table = self._build_table(task, info.get("reference_q_rad", self.base_env.tracker.q_rad))
        return self._obs(obs, info), self._annotate(info)

    def step(self, action: ArrayLike) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.base_env.step(action)
        return self._obs(obs, info), reward, terminated, truncated, self._annotate(info)

    def action_to_rate(self, action: ArrayLike) -> float:
        """The base env's :meth:`~PA10CircleTrackingEnv.action_to_rate` (rad/s)."""
        return self.base_env.action_to_rate(action)

    def rate_to_action(self, rate_rad_s: float) -> NDArray[np.float32]:
        """The base env's :meth:`~PA10CircleTrackingEnv.rate_to_action`."""
        return self.base_env.rate_to_action(rate_rad_s)

    def render(self) -> NDArray[np.uint8] | None:
        return self.base_env.render()

    def close(self) -> None:
        self.base_env.close()


def _as_task(task: Task | Mapping[str, Any]) -> Task:
    if isinstance(task, Task):
        return task
    if isinstance(task, Mapping):
        return Task.from_dict(task)
    raise NmGymError(f"task must be a Task or its dict, got {task!r}")


def reset_times_s(env: PA10PathTrackingEnv, n: int, seed: int = 0) -> tuple[list[float], list[float], list[float]]:
    """Times (Seconds) of ``n`` resets to newly drawn tasks (seeds ``seed`` ..), each followed by a reset to the same task again (cached).

    Returns:
        The new-task resets' wall times, their CPU times (this process; what a loaded
        machine does not inflate) and the cached resets' wall times.
    """
    new, new_cpu, cached = [], [], []
    for k in range(n):
        start, start_cpu = time.perf_counter(), time.process_time()
        _, info = env.reset(seed=seed + k)
        new.append(time.perf_counter() - start)
        new_cpu.append(time.process_time() - start_cpu)
        start = time.perf_counter()
        env.reset(options={"task": info["task"]})
        cached.append(time.perf_counter() - start)
    return new, new_cpu, cached


def resident_mb() -> float:
    """This process's resident memory (MiB), from ``/proc/self/status`` (Linux; the peak RSS elsewhere)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# Largest --n / --memory: a bound on the command's run time (a new-task reset takes ~17 ms).
MAX_RESETS = 100_000


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nm_gym.envs.path_tracking [--n N] [--seed S] [--memory M] [--preview]``: print the median and max
    reset times and whether the slowest new-task reset kept to :data:`NEW_TASK_RESET_BUDGET_MS`;
    with ``--memory M``, the resident memory over ``M`` resets to new tasks; with ``--preview``, of an
    env made with ``preview=True`` (each new task builds its preview table)."""
    parser = argparse.ArgumentParser(prog="python -m nm_gym.envs.path_tracking", description="Time resets of nm_gym/PA10PathFamily-v1.")
    parser.add_argument("--n", type=int, default=20, help=f"resets of each kind (default 20, at most {MAX_RESETS})")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first drawn task (default 0)")
    parser.add_argument("--memory", type=int, default=0, help=f"also measure the resident memory over this many new-task resets (at most {MAX_RESETS})")
    parser.add_argument("--preview", action="store_true", help="time an env made with preview=True (the observation's preview of the path ahead)")
    args = parser.parse_args(argv)
    if not 1 <= args.n <= MAX_RESETS:
        parser.error(f"--n must lie in [1, {MAX_RESETS}], got {args.n}")
    if not 0 <= args.memory <= MAX_RESETS:
        parser.error(f"--memory must lie in [0, {MAX_RESETS}], got {args.memory}")
    if not 0 <= args.seed < 2**32:
        parser.error(f"--seed must lie in [0, 2**32), got {args.seed}")
    env = PA10PathTrackingEnv(preview=args.preview)
    new, new_cpu, cached = reset_times_s(env, args.n, args.seed)
    kinds = (
        ("new task (drawn, validated, set on the physics)", new),
        ("new task, CPU time of this process", new_cpu),
        ("same task again (cached)", cached),
    )
    for name, times in kinds:
        print(f"{name}: median {1e3 * statistics.median(times):.1f} ms, max {1e3 * max(times):.1f} ms over {len(times)} resets")
    slowest_ms = 1e3 * max(new)
    verdict = "met" if slowest_ms <= NEW_TASK_RESET_BUDGET_MS else "NOT met"
    print(f"budget {NEW_TASK_RESET_BUDGET_MS:g} ms per new-task reset: {verdict} (slowest {slowest_ms:.1f} ms)")
    if args.memory:
        marks = sorted({min(args.memory, m) for m in (1, args.memory // 4, args.memory // 2, 3 * args.memory // 4, args.memory)} - {0})
        start_mb, done = resident_mb(), 0
        for mark in marks:
            for k in range(done, mark):
                env.reset(seed=args.seed + args.n + k)
            done = mark
            print(f"resident memory after {mark} new-task resets: {resident_mb():.1f} MiB (started at {start_mb:.1f} MiB)")
    env.close()
    return 0


def workspace_kwargs(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """``nm_gym/PA10Workspace-v1``'s family env arguments of a caller's: the workspace distribution
    unless a ``task``, a ``task_set`` or another ``distribution`` is given, its own held-out
    sets for ``task_set="validation"``, ``"test"`` or ``"hidden"`` (``"workspace_validation"``,
    ``"workspace_test"``, ``"workspace_hidden"``),
    and the 54-field observation (``preview`` and ``task_pose`` True unless given).
    """
    out = dict(kwargs)
    aliases = dict(zip(("validation", "test", "hidden"), WORKSPACE_TASK_SETS))
    if out.get("task_set") in aliases:
        out["task_set"] = aliases[out["task_set"]]
    if out.get("task_set") is None and out.get("task") is None and out.get("distribution") is None:
        out["distribution"] = WORKSPACE_DISTRIBUTION
    out.setdefault("preview", True)
    out.setdefault("task_pose", True)
    return out


def make_workspace_env(**kwargs: Any) -> PA10PathTrackingEnv:
    """The entry point of ``nm_gym/PA10Workspace-v1``: the family env over the workspace (:func:`workspace_kwargs`)."""
    return PA10PathTrackingEnv(**workspace_kwargs(kwargs))


if __name__ == "__main__":
    raise SystemExit(main())
