"""``PA10CircleTrackingVectorEnv``: ``num_envs`` PA-10 tracking envs stepped together in numpy array form.

A native :class:`gymnasium.vector.VectorEnv` whose every sub-env behaves as one
:class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv` with the same keyword arguments
(the single env's behaviour is the specification): the same action map, command blend and
ramp, tracking loop (:class:`~nm_gym.vector.tracker.BatchTracker`), limits, reward, cost,
observation, info and score. What Gymnasium's ``SyncVectorEnv`` over single envs would
return, this returns from one call over arrays:

* ``step(actions)`` takes (num_envs, 1) actions and returns observations (num_envs, 23)
  float32, rewards (num_envs,) float64, terminations and truncations (num_envs,) bool and the
  infos as a dict of arrays with ``_key`` masks (Gymnasium 1.x's vector form; a key present in
  no sub-env's info is absent, as there).
* Autoreset is Gymnasium 1.x's default, ``AutoresetMode.NEXT_STEP``
  (``metadata["autoreset_mode"]``): the step after a sub-env's episode ended resets it
  (its action is ignored, its reward 0, its info the reset info without the reward terms).
* ``reset(seed=s)`` seeds sub-env ``i`` with ``s + i`` (a list gives each its own seed; None
  keeps each sub-env's generator), ``options={"reset_mask": mask}`` resets only some.

The path and start of every sub-env come from the single env itself (its constructor's IK
and lap check; with ``initial_qpos_noise_deg`` its redraws, from each sub-env's own
generator, given to the single env through Gymnasium's ``np_random``), so they are the single
env's to the last digit. Per-sub-env settings (path, start, duration, ramp time, joint speed
and torque caps, tracking-error limit, score ceiling: :class:`SubEnvTask`) live in arrays,
one column per sub-env: :meth:`PA10CircleTrackingVectorEnv.set_task` changes one sub-env's
task for its next reset without reallocating the batch.

Speed: the default runs on numpy arrays; ``accelerator="numba"`` (a keyword of the
constructor, of :meth:`from_params` and of ``gym.make_vec``) runs the exact law's step and the
per-step bookkeeping as compiled kernels (numba, an optional dependency;
:mod:`nm_gym.vector._numba_kernels`), for the same numbers. The first step of a process
compiles them, or loads them from numba's cache next to the module (``cache=True``): about
20 s the first time on a machine, under a second after. ``nm-gym bench``
(:mod:`nm_gym.benchmark`) measures both against the single env. The vector env does not
render (``render_mode`` must be None).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space
from numpy.typing import ArrayLike, NDArray

from nm_gym.benchmarks import matched_torque_params
from nm_gym.envs.circle_tracking import (
    DET_J_SCALE_M3,
    LIMIT_FLAGS,
    OBS_INDEX,
    OBSERVATION_FIELDS,
    PA10CircleTrackingEnv,
)
from nm_gym.errors import NmGymError, check_int_in
from nm_gym.model import ACTIVE_JOINT_NAMES
from nm_gym.params import EnvParams, rate_map
from nm_gym.path import EllipsePath
from nm_gym.vector.kinematics import BatchKinematics
from nm_gym.vector.tracker import ACCELERATORS, SOLVERS, BatchTracker, quintic_ramp

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

try:  # Gymnasium >= 1.1 names the autoreset mode in the metadata; 1.0's vector envs all reset at the next step
    from gymnasium.vector import AutoresetMode

    _AUTORESET_METADATA: dict[str, Any] = {"autoreset_mode": AutoresetMode.NEXT_STEP}
except ImportError:  # pragma: no cover (gymnasium 1.0, .ci/lowest)
    _AUTORESET_METADATA = {}

# The largest batch (a mistake beyond it; 256 sub-envs take about 10 MB of state).
MAX_NUM_ENVS = 1 << 20
_MM_PER_M = 1000.0
_N_OBS = len(OBSERVATION_FIELDS)
_UNBOUNDED_OBS = np.array([OBS_INDEX[k] for k in ("peak_joint_torque", "tracking_error", "work")])
_JOINT_NAMES = np.array(ACTIVE_JOINT_NAMES, dtype=object)
# The reward terms: in a step's info only (not in a reset's).
REWARD_TERMS: tuple[str, ...] = ("reward_distance", "reward_torque", "reward_work", "reward_speed", "reward_violation")
# The info's float values, in the order of the (17, num_envs) block both step paths fill.
INFO_FLOATS: tuple[str, ...] = (
    "time_s",
    "q_star_rad",
    "path_rate_rad_s",
    "path_speed_m_s",
    "command_rad_s",
    "det_j",
    "distance_m",
    "peak_joint_speed_rad_s",
    "peak_joint_torque_nm",
    "work_j",
    "max_tracking_error_m",
    "min_abs_det_j",
    "wrist_axis_distance_m",
    "min_wrist_axis_distance_m",
    "cost",
    "cost_torque",
    "cost_speed",
)


@dataclass(frozen=True)
class SubEnvTask:
    """What one sub-env's episode is: its path, start and the settings that may differ per sub-env.

    Attributes:
        path: the tip path (base frame).
        start_qpos_rad: (6,) start pose, active joints (Radians), at ``q* = start_phase_rad``.
        start_phase_rad: ``q*`` at the start (Radians).
        duration_s, ramp_time_s: the episode's duration and ramp time (Seconds).
        joint_speed_limits_rad_s, joint_torque_limits_nm: (6,) caps (``inf`` where off).
        max_tracking_error_m: the tracking-error limit (``inf`` when off).
        score_ceiling_m: the distance that scores 1 (``nan``: no score).
    """

    path: EllipsePath
    start_qpos_rad: FloatArray
    start_phase_rad: float
    duration_s: float
    ramp_time_s: float
    joint_speed_limits_rad_s: FloatArray
    joint_torque_limits_nm: FloatArray
    max_tracking_error_m: float
    score_ceiling_m: float

    @classmethod
    def from_env(cls, env: PA10CircleTrackingEnv, start_qpos_rad: FloatArray | None = None) -> SubEnvTask:
        """The task of a single env: its path, its start (nominal unless given) and its settings."""
        p = env.params
        speed, torque = p.joint_speed_limits_rad_s, p.joint_torque_limits_nm
        return cls(
            path=env.path,
            start_qpos_rad=np.array(env.start_qpos_rad if start_qpos_rad is None else start_qpos_rad, dtype=np.float64),
            start_phase_rad=p.start_phase_rad,
            duration_s=p.duration,
            ramp_time_s=p.ramp_time,
            joint_speed_limits_rad_s=np.full(6, np.inf) if speed is None else speed.copy(),
            joint_torque_limits_nm=np.full(6, np.inf) if torque is None else torque.copy(),
            max_tracking_error_m=math.inf if p.max_tracking_error_m is None else p.max_tracking_error_m,
            score_ceiling_m=math.nan if p.score_ceiling_m is None else p.score_ceiling_m,
        )


class PA10CircleTrackingVectorEnv(VectorEnv[NDArray[np.float32], NDArray[np.float32], NDArray[Any]]):
    """``num_envs`` sub-envs of ``PA10CircleTrackingEnv`` (same keyword arguments), stepped as arrays.

    See the module docstring for the API; every sub-env's observations, rewards, terminations
    and info values are those of a single env with the same settings, seed and actions
    (tests/test_vector_env.py holds them together with ``SyncVectorEnv`` over single envs).
    For tests, :meth:`sub_env_snapshot` gives one sub-env's latest sample as the single env
    holds it and :func:`sub_env_info` one sub-env's info as the single env returns it.

    Attributes:
        params: the settings (:class:`~nm_gym.params.EnvParams`).
        single_env: the single env of these settings (it checked the path and draws the
            perturbed starts; not stepped).
        tracker: the :class:`~nm_gym.vector.tracker.BatchTracker` of the batch.

    Args:
        num_envs: number of sub-envs (>= 1).
        accelerator: ``"numpy"`` (the default) or ``"numba"`` (the exact law's step compiled;
            needs numba, ``pip install 'nm-gym[fast]'``); also a keyword of ``gym.make_vec``.
        **env_kwargs: the keyword arguments of
            :class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv`, validated by
            :class:`~nm_gym.params.EnvParams`.

    Raises:
        NmGymError: a bad ``num_envs`` or argument (as the single env refuses it), or
            ``render_mode`` set (the vector env does not render).
    """

    metadata: dict[str, Any] = {"render_modes": [], "render_fps": 20, **_AUTORESET_METADATA}

    def __init__(self, num_envs: int = 1, *, accelerator: str = "numpy", **env_kwargs: Any) -> None:
        self._init(num_envs, EnvParams.from_kwargs(env_kwargs), "auto", accelerator)

    @classmethod
    def from_params(
        cls, num_envs: int, params: EnvParams, *, solver: str = "auto", accelerator: str = "numpy"
    ) -> PA10CircleTrackingVectorEnv:
        """A vector env of ``num_envs`` sub-envs with the settings ``params``.

        Args:
            solver: the exact law's 6x6 solve, ``"auto"`` (the decoupled spherical-wrist
                inverse) or ``"general"`` (batched LU), :class:`~nm_gym.vector.tracker.BatchTracker`.
            accelerator: ``"numpy"`` (the default) or ``"numba"`` (the exact law's step
                compiled; needs numba, ``pip install numba``).
        """
        if not isinstance(params, EnvParams):
            raise NmGymError(f"params must be an EnvParams, got {params!r}")
        env = cls.__new__(cls)
        env._init(num_envs, params, solver, accelerator)
        return env

    def _init(self, num_envs: int, params: EnvParams, solver: str, accelerator: str) -> None:
        n = check_int_in("num_envs", num_envs, 1, MAX_NUM_ENVS)
        if params.render_mode is not None:
            raise NmGymError(f"the vector env does not render; render_mode must be None, got {params.render_mode!r}")
        if params.dynamics != "kinematic":
            raise NmGymError(
                f'the vector env moves the arm as the tracking loop integrates it (dynamics="kinematic"), got '
                f"dynamics={params.dynamics!r}; step single envs (gymnasium.vector.SyncVectorEnv) for the physics modes"
            )
        if solver not in SOLVERS:
            raise NmGymError(f"solver must be one of {list(SOLVERS)}, got {solver!r}")
        if accelerator not in ACCELERATORS:
            raise NmGymError(f"accelerator must be one of {list(ACCELERATORS)}, got {accelerator!r}")
        self.params = p = params
        # The single env of these settings: its constructor checks the path and the start, and
        # with initial_qpos_noise_deg it draws each sub-env's start from that sub-env's generator.
        self.single_env = PA10CircleTrackingEnv.from_params(p)
        self.num_envs = n
        self.render_mode = None
        self.metadata = dict(type(self).metadata)
        self.single_observation_space = self.single_env.observation_space
        self.single_action_space = self.single_env.action_space
        self.observation_space = batch_space(self.single_observation_space, n)
        self.action_space = batch_space(self.single_action_space, n)
        self.kin = BatchKinematics(self.single_env.model)
        self.tracker = BatchTracker(
            self.kin,
            n,
            p.kp,
            p.singular_joint_speed,
            inverse_kinematics=p.inverse_kinematics,
            dls_damping=p.dls_damping,
            dls_threshold_m3=p.dls_threshold_m3,
            solver=solver,
            accelerator=accelerator,
        )
        self._compiled = accelerator == "numba"
        self._dt, self._n_substeps, self._ramp = p.control_dt, p.n_substeps, p.ramp
        self._rate_scale, self._rate_offset = rate_map(p.command_scale, p.signed_rate)
        self._command_scale = p.command_scale
        self._limits_terminate = p.limit_mode == "terminate"
        lows, highs = self.single_env.joint_range_rad.T
        self._joint_low, self._joint_high = lows[:, None].copy(), highs[:, None].copy()
        self._joint_low_flat, self._joint_high_flat = lows.copy(), highs.copy()
        high = cast(spaces.Box, self.single_observation_space).high
        self._obs_high_unbounded = high[_UNBOUNDED_OBS].astype(np.float64)[:, None]
        self._obs_high32 = high[_UNBOUNDED_OBS].copy()
        # Per-sub-env task settings (one column each; SubEnvTask).
        self.start_phase_rad = np.zeros(n)
        self.duration_s = np.zeros(n)
        self.ramp_time_s = np.zeros(n)
        self.max_steps = np.zeros(n, dtype=np.int64)
        self.joint_speed_limits_rad_s = np.zeros((6, n))
        self.joint_torque_limits_nm = np.zeros((6, n))
        self.min_speed_limit_rad_s = np.zeros(n)
        self.min_torque_limit_nm = np.zeros(n)
        self.max_tracking_error_m = np.zeros(n)
        self.score_ceiling_m = np.zeros(n)
        self._start_qpos = np.zeros((6, n))
        nominal = SubEnvTask.from_env(self.single_env)
        for i in range(n):
            self._set_task(i, nominal)
        # Per-sub-env episode state.
        self._command = np.zeros(n)
        self._steps = np.zeros(n, dtype=np.int64)
        self._autoreset = np.zeros(n, dtype=bool)
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._started = False
        self._obs64 = np.zeros((_N_OBS, n))
        self._ramp_now = np.ones(n)  # rho at each sub-env's latest sample time (the observation's ramp factor)

    # -- tasks ------------------------------------------------------------------------------
    def set_task(self, i: int, task: SubEnvTask) -> None:
        """Give sub-env ``i`` another task (path, start, duration, ramp time, caps, limits); its next reset starts it.

        Writes column ``i`` of the per-sub-env arrays and reallocates nothing, so a task family
        can change one sub-env's task at each of its resets. ``SubEnvTask.from_env`` makes the
        task of a single env built with other settings; the settings the batch shares (the
        model, ``kp``, ``control_dt``, ``n_substeps``, the reward weights, ...) stay the
        batch's, and the observation bounds stay :attr:`single_observation_space`'s (a task
        must fit them, as a duration up to about 1500 s does).

        Raises:
            NmGymError: ``i`` is not a sub-env, or the batch draws perturbed starts
                (``initial_qpos_noise_deg`` > 0), whose resets replace the path and start.
        """
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < self.num_envs:
            raise NmGymError(f"sub-env index must be an int in [0, {self.num_envs}), got {i!r}")
        if self.params.initial_qpos_noise_deg > 0.0:
            raise NmGymError(
                "set_task needs initial_qpos_noise_deg = 0: a reset of this batch draws its own perturbed start and path"
            )
        if not isinstance(task, SubEnvTask):
            raise NmGymError(f"task must be a SubEnvTask, got {task!r}")
        self._set_task(int(i), task)

    def _set_task(self, i: int, task: SubEnvTask) -> None:
        """Make sub-env ``i``'s task ``task`` (its next reset starts it); writes column ``i`` only."""
        self.tracker.paths.set(i, task.path)
        self._start_qpos[:, i] = task.start_qpos_rad
        self.start_phase_rad[i] = task.start_phase_rad
        self.duration_s[i], self.ramp_time_s[i] = task.duration_s, task.ramp_time_s
        self.max_steps[i] = round(task.duration_s / self._dt)
        self.joint_speed_limits_rad_s[:, i] = task.joint_speed_limits_rad_s
        self.joint_torque_limits_nm[:, i] = task.joint_torque_limits_nm
        self.min_speed_limit_rad_s[i] = task.joint_speed_limits_rad_s.min()
        self.min_torque_limit_nm[i] = task.joint_torque_limits_nm.min()
        self.max_tracking_error_m[i] = task.max_tracking_error_m
        self.score_ceiling_m[i] = task.score_ceiling_m

    def _draw_start(self, i: int) -> None:
        """Sub-env ``i``'s perturbed start and path, drawn by the single env from sub-env ``i``'s generator."""
        env = self.single_env
        rng = self._rngs[i]
        if rng is None:
            rng = self._rngs[i] = seeding.np_random()[0]
        env.np_random = rng
        try:
            env.reset()
        except NmGymError as exc:
            raise NmGymError(f"sub-env {i}: {exc}") from exc
        self._set_task(i, SubEnvTask.from_env(env, env.tracker.q_rad))

    # -- Gymnasium API ----------------------------------------------------------------------
    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """Reset every sub-env (or those of ``options["reset_mask"]``); returns observations and infos.

        Args:
            seed: None (each sub-env keeps its generator; a new one seeded from the OS the
                first time), an int ``s`` (sub-env ``i`` gets ``s + i``, as ``SyncVectorEnv``)
                or one seed (or None) per sub-env.
            options: ``{"reset_mask": (num_envs,) bool array}`` resets only those sub-envs
                (Gymnasium 1.x); other options are ignored, as by the single env.
        """
        n = self.num_envs
        seeds: list[int | None]
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, (bool, np.bool_, str, bytes)) or not isinstance(seed, (int, np.integer, Sequence)):
            raise NmGymError(f"seed must be None, an int or {n} seeds (one per sub-env), got {seed!r}")
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise NmGymError(f"seed must be None, an int or {n} seeds (one per sub-env), got {len(seeds)} seeds")
        mask = np.ones(n, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = options["reset_mask"]
            if not isinstance(mask, np.ndarray) or mask.shape != (n,) or mask.dtype != np.bool_ or not mask.any():
                raise NmGymError(f"options['reset_mask'] must be a ({n},) bool array with a True value, got {mask!r}")
            if not self._started:
                raise NmGymError("reset with a reset_mask needs a full reset() first")
        rows = np.flatnonzero(mask)
        for i in rows:
            if seeds[i] is not None:
                self._rngs[i] = seeding.np_random(seeds[i])[0]
        self._reset_rows(rows, [seeds[i] for i in rows], options)
        self._started = True
        obs = self._observations()
        no_flags = np.zeros((len(LIMIT_FLAGS), n), dtype=bool)
        return obs, self._assemble_infos(self._info_floats(np.zeros((3, n))), no_flags, mask)

    def _reset_rows(
        self, rows: NDArray[np.int64], seeds: Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> None:
        """Start new episodes of the sub-envs ``rows`` (a reset, or an autoreset with no seeds and no options)."""
        if rows.size == 0:
            return
        self._begin_episodes(rows, seeds, options)
        self.tracker.reset(rows, self._start_qpos[:, rows], self.start_phase_rad[rows])
        ramp_now = self._ramp_now.copy()  # rho(0): 0 under a ramp, as quintic_ramp
        ramp_now[rows] = (
            quintic_ramp(np.zeros(rows.size), self.duration_s[rows], self.ramp_time_s[rows])[0] if self._ramp else 1.0
        )
        self._ramp_now = ramp_now
        self._command[rows] = 0.0
        self._steps[rows] = 0
        self._autoreset[rows] = False

    def _begin_episodes(
        self, rows: NDArray[np.int64], seeds: Sequence[int | None] | None, options: dict[str, Any] | None
    ) -> None:
        """Set the task of each new episode of ``rows`` before their trackers reset: here, a perturbed start where asked.

        ``seeds`` (one per row, already given to the rows' generators) and ``options`` are the
        reset's; a task family's vector env chooses each row's task here.
        """
        if self.params.initial_qpos_noise_deg > 0.0:
            for i in rows:
                self._draw_start(int(i))

    def _actions(self, actions: ArrayLike, stepped: BoolArray) -> FloatArray:
        """The (num_envs,) actions as floats, strictly: shape (num_envs, 1), real numbers, no NaN where stepped."""
        n = self.num_envs
        if isinstance(actions, (str, bytes)):
            raise NmGymError(f"actions must be a ({n}, 1) array of real numbers, got {actions!r}")
        try:
            a = np.asarray(actions)
        except (TypeError, ValueError) as exc:
            raise NmGymError(f"actions must be a ({n}, 1) array of real numbers, got {actions!r}") from exc
        if a.shape != (n, 1):
            raise NmGymError(f"actions must have shape ({n}, 1) (one row per sub-env), got shape {a.shape}")
        if a.dtype.kind not in "iuf":
            raise NmGymError(f"actions must be real numbers, got dtype {a.dtype}")
        x = a[:, 0].astype(np.float64)
        nan = np.isnan(x) & stepped
        if nan.any():
            i = int(np.flatnonzero(nan)[0])
            try:
                self.single_env.action_to_rate(a[i])
            except NmGymError as exc:
                raise NmGymError(f"sub-env {i}: {exc}") from exc
            raise NmGymError(f"sub-env {i}: action is NaN: {a[i]!r}")  # pragma: no cover (the single env refuses NaN)
        return x

    def step(self, actions: ArrayLike) -> tuple[NDArray[np.float32], FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        """Step every sub-env (autoresetting those whose episode ended at the last step).

        Raises:
            NmGymError: before the first :meth:`reset`, on actions of another shape than
                (num_envs, 1) or not real numbers, or a NaN action of a sub-env that steps
                (``"sub-env i: "`` and the single env's message).
        """
        if not self._started:
            raise NmGymError("step() called before reset()")
        n, tr = self.num_envs, self.tracker
        resetting = self._autoreset.copy()
        stepped = ~resetting
        x = self._actions(actions, stepped)
        command = self._rate_offset + self._rate_scale * np.minimum(np.maximum(x, -1.0), 1.0)
        if resetting.any():
            command = np.where(stepped, command, self._command)
        # Copies: the compiled kernel updates the state arrays in place.
        before = (
            tr.q_star_rad.copy(),
            tr.peak_joint_torque_nm.copy(),
            tr.work_j.copy(),
            tr.peak_joint_speed_rad_s.copy(),
        )
        dc = (command - self._command) / self._dt
        tr.start_interval()
        singular, self._ramp_now = tr.advance_blended(
            self._command, dc, self.duration_s, self.ramp_time_s, self._ramp, self._dt, self._n_substeps, stepped
        )
        self._command = command
        self._steps = self._steps + stepped
        if self._compiled:
            return self._finish_compiled(stepped, singular, before)

        flags = self._limit_flags(singular)
        violated = flags["singular"] | flags["joint_position_limit"] | flags["tracking_error_limit"]
        if self._limits_terminate:
            violated = violated | flags["joint_speed_limit"] | flags["joint_torque_limit"]
        terminated = (violated | (self._steps >= self.max_steps)) & stepped
        rewards, terms = self._rewards(before, violated)
        costs = np.array(self._costs())
        bools = np.array(list(flags.values()))
        score = self._score(terminated, bools)
        rows = np.flatnonzero(resetting)
        if rows.size:
            self._reset_rows(rows)
            rewards[rows] = 0.0
            bools[:, rows] = False
            costs[:, rows] = 0.0
        self._autoreset = terminated
        obs = self._observations()
        infos = self._assemble_infos(self._info_floats(costs), bools, np.ones(n, dtype=bool))
        return (
            obs,
            rewards,
            terminated.copy(),
            np.zeros(n, dtype=bool),
            self._step_infos(infos, np.array(terms), stepped, score),
        )

    def _finish_compiled(
        self, stepped: BoolArray, singular: BoolArray, before: tuple[FloatArray, ...]
    ) -> tuple[NDArray[np.float32], FloatArray, BoolArray, BoolArray, dict[str, Any]]:
        """The rest of :meth:`step` by the compiled kernel (``accelerator="numba"``): the same values as the numpy path."""
        n, tr, p = self.num_envs, self.tracker, self.params
        rows = np.flatnonzero(~stepped)
        if rows.size:
            self._reset_rows(rows)
        paths = tr.paths
        flags = np.empty((len(LIMIT_FLAGS), n), dtype=bool)
        terminated = np.empty(n, dtype=bool)
        rewards = np.empty(n)
        terms = np.empty((len(REWARD_TERMS), n))
        floats = np.empty((len(INFO_FLOATS), n))
        obs = np.empty((_N_OBS, n))
        state = (
            tr.time_s,
            tr.q_rad,
            tr.qdot_rad_s,
            tr.q_star_rad,
            tr.q_star_dot_rad_s,
            tr.det_j,
            tr.tracking_error_m,
            tr.wrist_axis_distance_m,
        )
        metrics = (
            tr.peak_joint_speed_rad_s, tr.peak_joint_torque_nm, tr.work_j, tr.max_tracking_error_m, tr.min_abs_det_j,
            tr.min_wrist_axis_distance_m, tr.joint_peak_speeds_rad_s, tr.joint_peak_torques_nm, tr.interval_peak_speeds_rad_s,
            tr.interval_peak_torques_nm,
        )  # fmt: skip
        task = (
            self.start_phase_rad, self.duration_s, self.max_steps, self.joint_speed_limits_rad_s, self.joint_torque_limits_nm,
            self.min_speed_limit_rad_s, self.min_torque_limit_nm, self.max_tracking_error_m,
        )  # fmt: skip
        settings = (
            self._joint_low_flat, self._joint_high_flat, p.position_limits, self._limits_terminate, p.w_distance, p.w_torque,
            p.w_work, p.w_speed, p.violation_penalty, self._command_scale, DET_J_SCALE_M3, _MM_PER_M,
        )  # fmt: skip
        step_inputs = (
            self._steps, self._command, self._ramp_now, paths.distance_between_m(before[0], tr.q_star_rad),
            paths.distance_between_m(self.start_phase_rad, tr.q_star_rad), paths.speed_m_per_rad(tr.q_star_rad),
            before[1], before[2], before[3],
        )  # fmt: skip
        tr._kernels.finish_step(
            stepped,
            singular,
            state,
            metrics,
            task,
            settings,
            step_inputs,
            flags,
            terminated,
            rewards,
            terms,
            floats,
            obs,
        )
        self._autoreset = terminated
        score = self._score(terminated, flags)
        infos = self._assemble_infos(floats, flags, np.ones(n, dtype=bool))
        return (
            self._float32(obs),
            rewards,
            terminated.copy(),
            np.zeros(n, dtype=bool),
            self._step_infos(infos, terms, stepped, score),
        )

    def _score(self, terminated: BoolArray, flags: NDArray[np.bool_]) -> tuple[FloatArray, BoolArray] | None:
        """``(scores, ended)`` where a sub-env's episode ended and its task has a ceiling (the single env's ``info["score"]``)."""
        ended = terminated & (self.score_ceiling_m == self.score_ceiling_m)  # NaN: no ceiling
        if not ended.any():
            return None
        kept = ~flags.any(0)
        distance = self.tracker.paths.distance_between_m(self.start_phase_rad, self.tracker.q_star_rad)
        return np.where(ended & kept, distance / np.where(ended, self.score_ceiling_m, 1.0), 0.0), ended

    def _step_infos(
        self, infos: dict[str, Any], terms: FloatArray, stepped: BoolArray, scored: tuple[FloatArray, BoolArray] | None
    ) -> dict[str, Any]:
        """A step's infos: the reward terms where some sub-env stepped (as SyncVectorEnv) and the scores of ended episodes."""
        if stepped.any():
            terms[:, ~stepped] = 0.0
            term_masks = np.empty((len(REWARD_TERMS), self.num_envs), dtype=bool)
            term_masks[:] = stepped
            for name, value, mask in zip(REWARD_TERMS, terms, term_masks):
                infos[name], infos[f"_{name}"] = value, mask
        if scored is not None:
            infos["score"], infos["_score"] = scored
        return infos

    # -- the step's figures -------------------------------------------------------------------
    def _limit_flags(self, singular: BoolArray) -> dict[str, BoolArray]:
        """The step's limit flags (the single env's ``_exceeds`` and position and error checks)."""
        tr = self.tracker
        q = tr.q_rad
        position = ((q < self._joint_low) | (q > self._joint_high)).any(0)
        if not self.params.position_limits:
            position = np.zeros_like(position)
        return {
            "singular": singular,
            "joint_speed_limit": self._exceeds(
                tr.peak_joint_speed_rad_s,
                tr.joint_peak_speeds_rad_s,
                self.joint_speed_limits_rad_s,
                self.min_speed_limit_rad_s,
            ),
            "joint_torque_limit": self._exceeds(
                tr.peak_joint_torque_nm, tr.joint_peak_torques_nm, self.joint_torque_limits_nm, self.min_torque_limit_nm
            ),
            "joint_position_limit": position,
            "tracking_error_limit": tr.max_tracking_error_m > self.max_tracking_error_m,
        }

    @staticmethod
    def _exceeds(peak: FloatArray, joint_peaks: FloatArray, limits: FloatArray, smallest: FloatArray) -> BoolArray:
        """Whether a per-joint running peak passed its limit; below every limit (the common case) no per-joint check."""
        over = peak > smallest
        if not over.any():
            return over
        return over & (joint_peaks > limits).any(0)

    def _rewards(
        self, before: tuple[FloatArray, ...], violated: BoolArray
    ) -> tuple[FloatArray, tuple[FloatArray, ...]]:
        """Rewards (num_envs,) and their terms, from the increments of the episode quantities (the single env's _get_rew)."""
        p, tr = self.params, self.tracker
        s0, peak_tau0, work0, peak_v0 = before
        distance_reward = p.w_distance * tr.paths.distance_between_m(s0, tr.q_star_rad)
        torque_cost = p.w_torque * (tr.peak_joint_torque_nm - peak_tau0)
        work_cost = p.w_work * (tr.work_j - work0)
        speed_cost = p.w_speed * (tr.peak_joint_speed_rad_s - peak_v0)
        violation_cost = np.where(violated, p.violation_penalty, 0.0)
        reward = distance_reward - torque_cost - work_cost - speed_cost - violation_cost
        return reward, (distance_reward, -torque_cost, -work_cost, -speed_cost, -violation_cost)

    def _costs(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(cost, cost_torque, cost_speed)``: the step's relative excess over the caps (the single env's _interval_excess)."""
        tr = self.tracker
        with np.errstate(invalid="ignore"):
            cost_speed = self._excess(
                tr.peak_joint_speed_rad_s,
                tr.interval_peak_speeds_rad_s,
                self.joint_speed_limits_rad_s,
                self.min_speed_limit_rad_s,
            )
            cost_torque = self._excess(
                tr.peak_joint_torque_nm,
                tr.interval_peak_torques_nm,
                self.joint_torque_limits_nm,
                self.min_torque_limit_nm,
            )
        return cost_torque + cost_speed, cost_torque, cost_speed

    @staticmethod
    def _excess(running: FloatArray, peaks: FloatArray, limits: FloatArray, smallest: FloatArray) -> FloatArray:
        """``max(0, max_i peak_i / limit_i - 1)`` per sub-env; 0 where the running peak is below every limit."""
        over = running > smallest
        if not over.any():
            return np.zeros(running.shape)
        excess = (peaks / limits).max(0) - 1.0
        return np.where(over & (excess > 0.0), excess, 0.0)

    def _observations(self) -> NDArray[np.float32]:
        """The (num_envs, 23) float32 observations (the single env's _get_obs)."""
        tr, n = self.tracker, self.num_envs
        obs = np.empty((_N_OBS, n))
        t, s = tr.time_s, tr.q_star_rad
        obs[0:6] = tr.q_rad
        obs[6:12] = tr.qdot_rad_s
        obs[12] = np.cos(s)
        obs[13] = np.sin(s)
        obs[14] = (s - self.start_phase_rad) / (2.0 * math.pi)
        obs[15] = tr.det_j / DET_J_SCALE_M3
        obs[16] = np.maximum(self.duration_s - t, 0.0) / self.duration_s
        obs[17] = self._ramp_now
        obs[18] = self._command / self._command_scale
        obs[19] = tr.peak_joint_speed_rad_s
        obs[20] = tr.peak_joint_torque_nm
        obs[21] = tr.tracking_error_m * _MM_PER_M
        obs[22] = tr.work_j
        return self._float32(obs)

    def _float32(self, obs: FloatArray) -> NDArray[np.float32]:
        """(23, num_envs) float64 observations to the returned (num_envs, 23) float32 ones; keeps the float64 values.

        As the single env: only the three running quantities can pass their bounds (a diverging
        run); they are clipped into the Box (NaN to 0) in float32.
        """
        self._obs64 = obs
        out = np.ascontiguousarray(obs.T, dtype=np.float32)
        inside = np.abs(obs[_UNBOUNDED_OBS]) <= self._obs_high_unbounded
        if not inside.all():
            rows = np.flatnonzero(~inside.all(0))
            sub = out[np.ix_(rows, _UNBOUNDED_OBS)]
            fix = ~(np.abs(sub) <= self._obs_high32)
            out[np.ix_(rows, _UNBOUNDED_OBS)] = np.where(
                fix, np.clip(np.nan_to_num(sub), -self._obs_high32, self._obs_high32), sub
            )
        return out

    def _info_floats(self, costs: FloatArray) -> FloatArray:
        """The info's float values (17, num_envs) in :data:`INFO_FLOATS` order; ``costs`` is (3, num_envs) ``cost, cost_torque, cost_speed``."""
        tr = self.tracker
        paths = tr.paths
        values = [
            tr.time_s,
            tr.q_star_rad,
            tr.q_star_dot_rad_s,
            paths.speed_m_per_rad(tr.q_star_rad) * tr.q_star_dot_rad_s,
            self._command,
            tr.det_j,
            paths.distance_between_m(self.start_phase_rad, tr.q_star_rad),
            tr.peak_joint_speed_rad_s,
            tr.peak_joint_torque_nm,
            tr.work_j,
            tr.max_tracking_error_m,
            tr.min_abs_det_j,
            tr.wrist_axis_distance_m,
            tr.min_wrist_axis_distance_m,
            *costs,
        ]
        return np.array(values)  # one copy (np.array of the list: cheaper than np.stack here)

    def _assemble_infos(self, floats: FloatArray, flags: NDArray[np.bool_], present: BoolArray) -> dict[str, Any]:
        """The infos in Gymnasium's vector form: every key's (num_envs, ...) values and its ``_key`` mask.

        What ``SyncVectorEnv`` makes of the single envs' infos: float64 and bool arrays, object
        arrays for the joint names, (num_envs, k) arrays for the vectors; a sub-env not in
        ``present`` gets zeros (None for objects) and a False mask.

        Args:
            floats: (17, num_envs) the float values (:data:`INFO_FLOATS`); its rows become the values.
            flags: (5, num_envs) the :data:`LIMIT_FLAGS`; its rows become the values.
            present: (num_envs,) the sub-envs this info is of.
        """
        tr = self.tracker
        every = bool(present.all())
        if not every:
            floats[:, ~present] = 0.0
            flags[:, ~present] = False
        infos: dict[str, Any] = dict(zip(INFO_FLOATS, floats))
        infos.update(zip(LIMIT_FLAGS, flags))
        for name, value in (
            ("tip_position_m", tr.tip_position_m),
            ("joint_speed_rad_s", tr.qdot_rad_s),
            ("joint_torque_nm", tr.tau_nm),
        ):
            infos[name] = value.T.copy()
            if not every:
                infos[name][~present] = 0.0
        for name, joint in (
            ("peak_joint_speed_joint", tr.peak_joint_speed_joint),
            ("peak_joint_torque_joint", tr.peak_joint_torque_joint),
        ):
            infos[name] = _JOINT_NAMES[joint]
            if not every:
                infos[name][~present] = None
        masks = np.empty((len(infos), self.num_envs), dtype=bool)
        masks[:] = present
        for name, mask in zip(list(infos), masks):
            infos[f"_{name}"] = mask
        return infos

    def render(self) -> tuple[Any, ...] | None:
        """The vector env does not render (``render_mode`` is None)."""
        return None

    # -- for tests: one sub-env's data as the single env has it ------------------------------
    def sub_env_snapshot(self, i: int) -> dict[str, Any]:
        """Sub-env ``i``'s latest sample as the single env holds it.

        Returns:
            ``{"observation": (23,) float64 observation before rounding to float32,
            "command_rad_s": float, "steps": int, "tracker": {...}}`` where ``tracker`` has the
            single tracker's attribute and ``TrackingMetrics`` field names
            (:meth:`BatchTracker.sub_env_state`).
        """
        return {
            "observation": self._obs64[:, i].copy(),
            "command_rad_s": float(self._command[i]),
            "steps": int(self._steps[i]),
            "tracker": self.tracker.sub_env_state(i),
        }


def sub_env_info(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env ``i``'s info from a vector info dict, as the single env returns it.

    The keys whose ``_key`` mask holds for ``i``; numpy scalars become Python ``float``,
    ``int``, ``bool`` and ``str`` (arrays stay arrays, copied); a dict of arrays (the family's
    ``task``) becomes the dict it was, NaN in a float array the None it was.
    """
    out: dict[str, Any] = {}
    for name, value in infos.items():
        if name.startswith("_") or not infos[f"_{name}"][i]:
            continue
        if isinstance(value, dict):
            out[name] = {k: (None if isinstance(v, float) and v != v else v) for k, v in sub_env_info(value, i).items()}
            continue
        item = value[i]
        out[name] = (
            item.copy() if isinstance(item, np.ndarray) else (item.item() if isinstance(item, np.generic) else item)
        )
    return out


def make_vector_env(num_envs: int = 1, *, accelerator: str = "numpy", **env_kwargs: Any) -> PA10CircleTrackingVectorEnv:
    """The Gymnasium ``vector_entry_point`` of ``nm_gym/PA10CircleTracking-v1``: ``PA10CircleTrackingVectorEnv(num_envs, **env_kwargs)``.

    ``gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point", **kwargs)`` calls
    this with the registered kwargs and the caller's on top; ``accelerator="numba"`` there
    selects the compiled step.
    """
    return PA10CircleTrackingVectorEnv(num_envs, accelerator=accelerator, **env_kwargs)


def make_matched_torque_vector_env(
    num_envs: int = 1, *, accelerator: str = "numpy", **kwargs: Any
) -> PA10CircleTrackingVectorEnv:
    """The ``vector_entry_point`` of ``nm_gym/PA10MatchedTorque-v1``: ``num_envs`` sub-envs of its single env.

    Every sub-env is what :func:`nm_gym.benchmarks.make_matched_torque` makes of the same
    keyword arguments (``gym.make_vec`` passes the registered ones with the caller's on top):
    the benchmark task, or, when an argument other than rendering changes it, that other
    task without a score (the same warning says so).
    """
    return PA10CircleTrackingVectorEnv.from_params(num_envs, matched_torque_params(**kwargs), accelerator=accelerator)
