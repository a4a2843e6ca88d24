"""``PA10PathFamilyVectorEnv``: ``num_envs`` sub-envs of the task family ``nm_gym/PA10PathFamily-v1``, stepped as arrays.

Every sub-env behaves as one :class:`~nm_gym.envs.path_tracking.PA10PathTrackingEnv` with the
same keyword arguments (``distribution``, ``task``, ``task_set``, ``preview`` and the base env's
own): the 30-field observation (47 with ``preview=True``), ``info["task"]`` and
``info["task_index"]``, the score of a task with references, and a new task on every reset,
(auto)resets included. It is the batched
:class:`~nm_gym.vector.env.PA10CircleTrackingVectorEnv` with each sub-env's path, start,
timing, cap and score ceiling set per episode (one column of its arrays each).

Each sub-env's task is chosen by the single family env itself: one *template* env of this
batch's keyword arguments (never stepped) is reset for the sub-env with the sub-env's own
generator and its place in a held-out set, so the choice (``options``, the pinned ``task``,
a ``task_set`` in order with its seed rule, a draw from the distribution), the validation of
a drawn task, its geometry (``nm_gym.envs.circle_tracking``'s per-process cache), a perturbed
start, the preview table (``preview=True``: copied into the sub-env's row of the batch's
tables, :func:`nm_gym.preview.interpolate_rows` reads them all at once) and the generator's
stream are the single env's own, and a new task costs a sub-env what it costs the single env
(about 17 ms the first time a process meets it, 0.2 ms after; the preview's table about 10 ms
more).

Reset options, per sub-env (``options`` as in ``reset(seed=..., options=...)``):

* ``{"task_index": i}`` (an int) resets every sub-env reset to set task ``i``, as
  ``SyncVectorEnv`` passes the same options to each; a sequence of ``num_envs`` entries
  gives each sub-env its own, an int or None (None: the sub-env's task as without the
  option). Needs a ``task_set``.
* ``{"task": t}`` (a :class:`~nm_gym.tasks.Task` or its dict) pins every reset sub-env to
  ``t``; a list or tuple of ``num_envs`` tasks (or None) gives each its own.
* ``{"reset_mask": mask}`` (Gymnasium 1.x) resets only those sub-envs; the entries of the
  others are ignored.

A held-out set in order: ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i``, so it starts
with task ``(s + i) mod n`` and goes on in order at its autoresets (the single env's seed
rule). ``seed=[0] * n`` with ``options={"task_index": range(n)}`` runs task ``i`` in
sub-env ``i`` from the seed the single env's evaluation uses (:mod:`nm_gym.evaluation`).

``info["task"]`` is what ``SyncVectorEnv`` makes of the single envs' task dicts: a dict of
arrays with their ``_field`` masks, float64 but ``path_shape`` (an object array of str);
``singular_distance_m`` is None in a task of the study's geometry, so, as there, it is
float64 with NaN for None, or an object array when the first sub-env's is None.
``info["task_index"]`` is an int64 array, present where a sub-env runs a set task.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector.utils import batch_space
from numpy.typing import NDArray

from nm_gym.envs.path_tracking import OBS_INDEX as FAMILY_OBS_INDEX
from nm_gym.envs.path_tracking import OBSERVATION_FIELDS as FAMILY_OBSERVATION_FIELDS
from nm_gym.envs.path_tracking import (
    POSE_OBSERVATION_FIELDS,
    PREVIEW_OBSERVATION_FIELDS,
    TASK_OBSERVATION_FIELDS,
    PA10PathTrackingEnv,
    preview_observation,
    workspace_kwargs,
)
from nm_gym.errors import NmGymError
from nm_gym.preview import PREVIEW_OFFSETS_RAD, TABLE_ROWS, TABLE_SAMPLES, PreviewTable, interpolate_rows
from nm_gym.tasks import PHYSICS_TASK_FIELDS, WORKSPACE_TASK_FIELDS, Task, TaskDistribution
from nm_gym.vector.env import PA10CircleTrackingVectorEnv, SubEnvTask

FloatArray = NDArray[np.float64]

_N_FAMILY_OBS = len(FAMILY_OBSERVATION_FIELDS)
_N_BASE_OBS = _N_FAMILY_OBS - len(TASK_OBSERVATION_FIELDS)
_PREVIEW_OFFSETS = np.array(PREVIEW_OFFSETS_RAD)
_RATIO_COLUMN = FAMILY_OBS_INDEX["peak_torque_over_cap"]
_RATIO_BOUND = FAMILY_OBSERVATION_FIELDS[_RATIO_COLUMN][2]
# The fields of info["task"] (nm_gym.tasks.Task.to_dict), and those that are numbers.
# The family's task fields (a task's info holds them; the physics fields stay at their kinematic
# defaults in the vector env, which runs the kinematic mode only, and Task.to_dict leaves them out there).
TASK_FIELDS: tuple[str, ...] = tuple(f for f in Task.__dataclass_fields__ if f not in (*PHYSICS_TASK_FIELDS, *WORKSPACE_TASK_FIELDS))
# The workspace fields are in a task's dict only away from their defaults (the home pose, the
# horizontal plane): in info["task"] where a sub-env's task has them, masked False elsewhere, as
# SyncVectorEnv batches a key some sub-envs lack (the pose a list: an object array).
_STR_FIELDS = frozenset({"path_shape"})
_OPTIONAL_FIELDS = frozenset({"singular_distance_m"})  # None: the study's geometry
_NO_TASK_INDEX = -1


class PA10PathFamilyVectorEnv(PA10CircleTrackingVectorEnv):
    """``num_envs`` sub-envs of ``PA10PathTrackingEnv`` (same keyword arguments), each with its own task per episode.

    See the module docstring for the API; every sub-env's observations, rewards,
    terminations and info values are those of a single family env with the same keyword
    arguments, seed, options and actions (tests/test_vector_family.py holds them together
    with ``SyncVectorEnv`` over single family envs).

    Attributes:
        template: the single family env that chooses and checks each sub-env's task (not stepped).
        task_index: (num_envs,) each sub-env's task's index in the set, -1 where none.

    Args:
        num_envs: number of sub-envs (>= 1).
        distribution, task, task_set, preview, **base_kwargs: as :class:`~nm_gym.envs.path_tracking.PA10PathTrackingEnv`
            (``preview=True``: the 47-field observation, each sub-env's preview table taken from the
            template at its resets and interpolated for every sub-env at once,
            :func:`nm_gym.preview.interpolate_rows`).
        accelerator: ``"numpy"`` (the default) or ``"numba"`` (the compiled step).

    Raises:
        NmGymError: what the single family env refuses (its message), a bad ``num_envs``, or rendering.
    """

    def __init__(
        self,
        num_envs: int = 1,
        *,
        distribution: TaskDistribution | Mapping[str, Any] | None = None,
        task: Task | Mapping[str, Any] | None = None,
        task_set: str | None = None,
        preview: bool = False,
        accelerator: str = "numpy",
        **base_kwargs: Any,
    ) -> None:
        self.template = PA10PathTrackingEnv(distribution=distribution, task=task, task_set=task_set, preview=preview, **base_kwargs)
        # The settings the batch shares are the template's base env's (a task changes only SubEnvTask's fields).
        self._init(num_envs, self.template.base_env.params, "auto", accelerator)
        n = self.num_envs
        self.single_observation_space = self.template.observation_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.n_tasks = len(self.template.set_tasks)
        self.task_index = np.full(n, _NO_TASK_INDEX, dtype=np.int64)
        self._next_task_index = np.zeros(n, dtype=np.int64)  # each sub-env's place in the set
        self._task_obs = np.zeros((n, len(TASK_OBSERVATION_FIELDS)), dtype=np.float32)
        self._inv_cap_nm = np.ones(n)
        # info["task"], column by column (a sub-env's column changes at its resets only).
        self._task_numbers = {name: np.zeros(n) for name in TASK_FIELDS if name not in _STR_FIELDS}
        self._task_objects = {name: np.full(n, None, dtype=object) for name in (*_STR_FIELDS, *_OPTIONAL_FIELDS)}
        self._task_missing = np.zeros(n, dtype=bool)  # singular_distance_m is None
        # The workspace fields, column by column as SyncVectorEnv batches them (the pose a list: objects, None where
        # absent; the tilt a float: 0 where absent), and which sub-env's task has each (set at its resets).
        self._task_workspace: dict[str, NDArray[Any]] = {
            name: np.full(n, None, dtype=object) if name == "initial_qpos_deg" else np.zeros(n) for name in WORKSPACE_TASK_FIELDS
        }
        self._task_has_workspace = {name: np.zeros(n, dtype=bool) for name in WORKSPACE_TASK_FIELDS}
        # preview=True: each sub-env's preview table (nm_gym.preview.PreviewTable's arrays, one row each).
        self.preview = self.template.preview
        self._n_obs = len(self.template.observation_fields)
        self.task_pose = self.template.task_pose
        self._n_preview_end = _N_FAMILY_OBS + (len(PREVIEW_OBSERVATION_FIELDS) if self.preview else 0)
        self._pose_obs = np.zeros((n, len(POSE_OBSERVATION_FIELDS) if self.task_pose else 0), dtype=np.float32)
        self._preview_start = np.zeros(n)
        self._preview_offsets = np.zeros((n, TABLE_SAMPLES + 1) if self.preview else (n, 0))
        self._preview_values = np.zeros((n, TABLE_SAMPLES + 1, len(TABLE_ROWS)) if self.preview else (n, 0, 0))

    def set_task(self, i: int, task: SubEnvTask) -> None:
        """Refused: the family sets every sub-env's task at its resets (``reset(options={"task": ...})`` pins one)."""
        raise NmGymError(
            "a task family's vector env chooses each sub-env's task at its resets; "
            "pin one with reset(options={'task': task}) or make the env with task=..."
        )

    # -- tasks --------------------------------------------------------------------------------
    def _row_options(self, options: dict[str, Any] | None, rows: NDArray[np.int64]) -> list[dict[str, Any]]:
        """Each reset row's single-env options from the vector options (module docstring)."""
        if not options:
            return [{} for _ in rows]
        n = self.num_envs
        per_row: list[dict[str, Any]] = [{} for _ in rows]
        for key, value in options.items():
            if key == "reset_mask":
                continue
            if value is None:
                continue
            if key == "task_index" and not isinstance(value, (bool, np.bool_, int, np.integer)):
                values = _per_sub_env("task_index", value, n)
            elif key == "task" and isinstance(value, (list, tuple)):
                values = _per_sub_env("task", value, n)
            else:  # one value for every sub-env (an unknown key: the single env names it)
                values = [value] * n
            for k, i in enumerate(rows):
                if values[i] is not None:
                    per_row[k][key] = values[i]
        return per_row

    def _begin_episodes(
        self, rows: NDArray[np.int64], seeds: Sequence[int | None] | None, options: dict[str, Any] | None
    ) -> None:
        """Each row's task for its new episode, chosen by the template as the single env chooses it."""
        template = self.template
        row_options = self._row_options(options, rows)
        noise = self.params.initial_qpos_noise_deg > 0.0
        chosen: list[tuple[int, SubEnvTask, NDArray[np.float32], NDArray[np.float32], dict[str, Any], PreviewTable | None]] = []
        for k, i in enumerate(rows.tolist()):
            seed = None if seeds is None else seeds[k]
            rng = self._rngs[i]
            template.np_random = rng if rng is not None else seeding.np_random()[0]
            template.next_task_index = int(self._next_task_index[i])  # the sub-env's place in the set
            try:
                obs, info = template.reset(seed=seed, options=row_options[k] or None)
            except NmGymError as exc:
                raise NmGymError(f"sub-env {i}: {exc}") from exc
            self._rngs[i] = template.np_random
            self._next_task_index[i] = template.next_task_index
            base = template.base_env
            task = SubEnvTask.from_env(base, base.tracker.q_rad if noise else None)
            chosen.append((i, task, obs[_N_BASE_OBS:_N_FAMILY_OBS].copy(), obs[self._n_preview_end :].copy(), info, template.preview_table))
        # Written once every row's task is known, so a refused option changes no sub-env's task.
        for i, task, task_obs, pose_obs, info, table in chosen:
            self._set_task(i, task)
            self._task_obs[i] = task_obs
            self._pose_obs[i] = pose_obs  # the template's own (none without task_pose)
            if table is not None:
                self._preview_start[i] = table.start_phase_rad
                self._preview_offsets[i] = table.offsets_rad
                self._preview_values[i] = table.values
            fields = info["task"]
            self._inv_cap_nm[i] = 1.0 / fields["torque_cap_nm"]
            self.task_index[i] = info.get("task_index", _NO_TASK_INDEX)
            for name, column in self._task_numbers.items():
                value = fields[name]
                column[i] = np.nan if value is None else value
            for name, column in self._task_objects.items():
                column[i] = fields[name]
            self._task_missing[i] = fields["singular_distance_m"] is None
            for name, column in self._task_workspace.items():
                has = name in fields
                self._task_has_workspace[name][i] = has
                column[i] = fields[name] if has else (None if column.dtype == object else 0.0)

    # -- observation and info -------------------------------------------------------------------
    def _float32(self, obs: FloatArray) -> NDArray[np.float32]:
        """The (num_envs, 30) float32 observations: the base env's 23 fields, then the task's 7 (and the preview's 17: 47)."""
        base = super()._float32(obs)
        tr = self.tracker
        out = np.empty((self.num_envs, self._n_obs), dtype=np.float32)
        out[:, :_N_BASE_OBS] = base
        out[:, _N_BASE_OBS:_N_FAMILY_OBS] = self._task_obs
        out[:, _RATIO_COLUMN] = np.minimum(tr.peak_joint_torque_nm * self._inv_cap_nm, _RATIO_BOUND)
        if self.preview:
            ahead = interpolate_rows(
                self._preview_start, self._preview_offsets, self._preview_values, tr.q_star_rad[:, None] + _PREVIEW_OFFSETS
            )
            out[:, _N_FAMILY_OBS : self._n_preview_end] = preview_observation(ahead, np.abs(tr.tau_nm).max(0) * self._inv_cap_nm)
        if self.task_pose:
            out[:, self._n_preview_end :] = self._pose_obs
        return out

    def _assemble_infos(
        self, floats: FloatArray, flags: NDArray[np.bool_], present: NDArray[np.bool_]
    ) -> dict[str, Any]:
        infos = super()._assemble_infos(floats, flags, present)
        every = bool(present.all())
        task: dict[str, Any] = {}
        first = int(np.argmax(present))  # SyncVectorEnv types a key by the first sub-env that has it
        for name in TASK_FIELDS:
            if name in _STR_FIELDS or (name in _OPTIONAL_FIELDS and self._task_missing[first]):
                value = self._task_objects[name].copy()
                if not every:
                    value[~present] = None
            else:
                value = self._task_numbers[name].copy()
                if not every:
                    value[~present] = 0.0
            task[name], task[f"_{name}"] = value, present.copy()
        for name, column in self._task_workspace.items():
            has = present & self._task_has_workspace[name]
            if has.any():
                value = column.copy()
                if not has.all():
                    value[~has] = None if column.dtype == object else 0.0
                task[name], task[f"_{name}"] = value, has
        infos["task"], infos["_task"] = task, present.copy()
        indexed = present & (self.task_index != _NO_TASK_INDEX)
        if indexed.any():
            infos["task_index"] = np.where(indexed, self.task_index, 0)
            infos["_task_index"] = indexed
        return infos

    def close(self, **kwargs: Any) -> None:
        self.template.close()
        super().close(**kwargs)


def _per_sub_env(name: str, value: Any, n: int) -> list[Any]:
    """The ``n`` per-sub-env entries of a reset option, or :class:`NmGymError`."""
    if isinstance(value, (str, bytes, Mapping)) or not isinstance(value, (Sequence, np.ndarray)):
        raise NmGymError(
            f"reset option {name!r} must be one value or a sequence of {n} (one per sub-env), got {value!r}"
        )
    values = list(value)
    if len(values) != n:
        raise NmGymError(f"reset option {name!r} must be one value or {n} values (one per sub-env), got {len(values)}")
    return values


def make_path_family_vector_env(num_envs: int = 1, **kwargs: Any) -> PA10PathFamilyVectorEnv:
    """The Gymnasium ``vector_entry_point`` of ``nm_gym/PA10PathFamily-v1``: ``PA10PathFamilyVectorEnv(num_envs, **kwargs)``.

    ``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point", **kwargs)`` calls
    this with the caller's keyword arguments (``task_set``, ``accelerator``, the base env's ...).
    """
    return PA10PathFamilyVectorEnv(num_envs, **kwargs)


def make_workspace_vector_env(num_envs: int = 1, **kwargs: Any) -> PA10PathFamilyVectorEnv:
    """The ``vector_entry_point`` of ``nm_gym/PA10Workspace-v1``: the family's vector env with the workspace's arguments (:func:`~nm_gym.envs.path_tracking.workspace_kwargs`)."""
    return PA10PathFamilyVectorEnv(num_envs, **workspace_kwargs(kwargs))
