"""Tasks: one tip path, start, timing and torque cap of the PA-10 env; a distribution of them; the held-out sets.

A :class:`Task` fixes what varies between episodes of ``nm_gym/PA10PathFamily-v1``:
the path's shape and size (``path_shape``, ``radius_m`` along ``x_a``, ``ellipse_ratio``
of the semi-axis along ``y_a`` to ``radius_m``), its closest approach ``d`` to the shoulder
singularity P (``singular_distance_m``; ``None``: the study's geometry, 0.0702 m), where
on the path the episode starts (``start_phase_rad``, 0 = the point nearest P), the
episode length and its quintic start/stop ramp (``duration_s``, ``ramp_time_s``) and the
torque cap (``torque_cap_nm``, one number for every joint: the env's
``joint_torque_limits``). :meth:`Task.env_kwargs` gives the base env's
(:class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv`) keyword arguments.

A task that cannot be followed is rejected when it is built: ``Task(...)`` validates its
fields, builds the env's :class:`~nm_gym.params.EnvParams` and runs the env's constructor
checks (path out of reach, a singular or out-of-limit start, a joint limit on the path),
raising :class:`~nm_gym.errors.NmGymError` naming the value. Passed tasks are remembered
per process, so building the same task again costs nothing.

:class:`TaskDistribution` documents the ranges tasks are drawn from (uniform unless
stated; ``d`` log-uniform, since the joint rates of constant speed grow like 1/d) and
draws them with a ``numpy.random.Generator``. The committed held-out sets
(``nm_gym/tasks/validation.json``, ``test.json``; see ``nm_gym/tasks/README.md``) were
drawn once with fixed seeds by ``python -m nm_gym.tasks`` and load with
:func:`load_task_set`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from nm_gym.envs.circle_tracking import check_geometry, geometry_path, start_det_sign
from nm_gym.errors import NmGymError, UnreachablePathError, check_finite, check_positive
from nm_gym.model import ACTIVE_JOINT_NAMES, HOME_QPOS_DEG, active_index, with_locked_s3
from nm_gym.outputs import atomic_write_text, check_output_file, refuse_existing
from nm_gym.params import DEFAULT_CONTROL_DT_S, DEFAULT_DURATION_S, DEFAULT_RADIUS_M, DEFAULT_RAMP_TIME_S, EnvParams

PATH_SHAPES: tuple[str, ...] = ("circle", "ellipse")
# The held-out sets: the path family's (nm_gym/PA10PathFamily-v1), then the workspace family's
# (nm_gym/PA10Workspace-v1), each a validation and a test set.
FAMILY_TASK_SETS: tuple[str, ...] = ("validation", "test")
# The workspace's third set, "hidden": 12 tasks of its distribution drawn by a seed fixed before its
# agents were trained and used for nothing else (no choice, no tuning), on which they are reported too.
WORKSPACE_TASK_SETS: tuple[str, ...] = ("workspace_validation", "workspace_test", "workspace_hidden")
TASK_SETS: tuple[str, ...] = (*FAMILY_TASK_SETS, *WORKSPACE_TASK_SETS)
# Format version of the task-set files (bump when a Task field changes meaning).
TASK_SET_FORMAT = 1
# How often TaskDistribution.sample redraws a task the env rejects before it gives up (about half
# of the workspace family's draws are rejected: a pose from which the path needs a joint past its
# limit, mostly E1 folding as the wrist centre nears the S1 axis; 60 draws all fail 1 time in 1e18).
MAX_TASK_DRAWS = 60

# The reward of a task's env (and of nm_gym/PA10MatchedTorque-v1, the study's task): the distance
# alone (1/m), and crossing the cap ends the episode and costs 5 m (about twice CS-1's distance:
# a penalty that provably never pays, the episode's largest distance, taught PPO only to slow down).
TASK_REWARD_KWARGS: dict[str, float] = {
    "w_distance": 1.0,
    "w_torque": 0.0,
    "w_work": 0.0,
    "w_speed": 0.0,
    "violation_penalty": 5.0,
}

# The env kwargs of a task's fields whose study value the base env takes by default;
# left out of env_kwargs() at that value (so a task of the study's geometry runs on an
# env that does not know these arguments).
_STUDY_VALUES: dict[str, Any] = {
    "path_shape": "circle",
    "ellipse_ratio": 1.0,
    "singular_distance_m": None,
    "start_phase_rad": 0.0,
}


# The physics fields of a task and their kinematic defaults: left out of to_dict() (and so of the
# key) at these values, so that the documents and keys of every kinematic task stay as written.
_PHYSICS_DEFAULTS: dict[str, str] = {"dynamics": "kinematic", "torque_measure": "drive"}
PHYSICS_TASK_FIELDS: tuple[str, ...] = tuple(_PHYSICS_DEFAULTS)
# The workspace fields (where the arm starts, how the path's plane is turned) and their defaults,
# the study's home pose and horizontal plane: left out of to_dict() there, for the same reason.
_WORKSPACE_DEFAULTS: dict[str, Any] = {"initial_qpos_deg": None, "plane_tilt_rad": 0.0}
WORKSPACE_TASK_FIELDS: tuple[str, ...] = tuple(_WORKSPACE_DEFAULTS)
_OMITTED_AT_DEFAULT: dict[str, Any] = {**_WORKSPACE_DEFAULTS, **_PHYSICS_DEFAULTS}

_real, _positive = check_finite, check_positive


@dataclass(frozen=True)
class Task:
    """One task of the path-tracking env (frozen; validated against the env on construction).

    Attributes:
        torque_cap_nm: the joint torque cap (N m), one number for every joint (the base
            env's ``joint_torque_limits``); crossing it is what ``limit_mode`` acts on.
        path_shape: ``"circle"`` or ``"ellipse"``.
        radius_m: the path's radius, or its semi-axis along ``x_a`` (towards P) (Metres).
        ellipse_ratio: the semi-axis along ``y_a`` over ``radius_m``; 1 for a circle.
        singular_distance_m: the path's closest approach to P (Metres), >= 0 (0: through
            P); ``None``: the study's geometry (0.0702 m).
        start_phase_rad: where on the path the episode starts (Radians of path
            parameter; 0 is the point nearest P).
        duration_s: episode length (Seconds), a whole number of the env's control steps.
        ramp_time_s: the quintic start/stop blend at each end (Seconds), at most half
            the duration.
        initial_qpos_deg: the arm's reference pose, S1..W2 (Degrees, 7 angles, S3 = 0):
            the path's frame, P and the held tip orientation come from it, and the arm
            starts on its IK branch (:class:`~nm_gym.path.EllipsePath`); ``None``: the
            study's home pose (:data:`nm_gym.model.HOME_QPOS_DEG`; that pose given
            explicitly is stored as ``None``, so equal tasks have equal keys).
        plane_tilt_rad: the path plane's rotation about ``x_a`` (Radians, in [-pi/2,
            pi/2]; 0: the study's horizontal plane). Together with the pose, the path's
            centre (:attr:`path_centre_m`) and plane.
        dynamics: how the arm moves, the env's ``dynamics`` (``"kinematic"``, the default, or
            a physics mode, :mod:`nm_gym.physics`).
        torque_measure: the torque the cap bounds, the env's ``torque_measure`` (``"drive"``
            or ``"gravity_removed"``).

    Raises:
        NmGymError: a bad field, or a task the env rejects (out of reach, singular or
            out-of-limit start, a joint limit on the path), naming the value.
    """

    torque_cap_nm: float
    path_shape: str = "circle"
    radius_m: float = DEFAULT_RADIUS_M
    ellipse_ratio: float = 1.0
    singular_distance_m: float | None = None
    start_phase_rad: float = 0.0
    duration_s: float = DEFAULT_DURATION_S
    ramp_time_s: float = DEFAULT_RAMP_TIME_S
    initial_qpos_deg: tuple[float, ...] | None = None
    plane_tilt_rad: float = 0.0
    dynamics: str = _PHYSICS_DEFAULTS["dynamics"]
    torque_measure: str = _PHYSICS_DEFAULTS["torque_measure"]

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        if self.path_shape not in PATH_SHAPES:
            raise NmGymError(f"path_shape must be one of {list(PATH_SHAPES)}, got {self.path_shape!r}")
        put("torque_cap_nm", _positive("torque_cap_nm", self.torque_cap_nm))
        put("radius_m", _positive("radius_m", self.radius_m))
        put("ellipse_ratio", _positive("ellipse_ratio", self.ellipse_ratio))
        if self.path_shape == "circle" and self.ellipse_ratio != 1.0:
            raise NmGymError(f"a circle has ellipse_ratio 1, got {self.ellipse_ratio!r} (use path_shape='ellipse')")
        if self.singular_distance_m is not None:
            d = _real("singular_distance_m", self.singular_distance_m)
            if d < 0.0:
                raise NmGymError(f"singular_distance_m must be >= 0 m (or None: the study's), got {self.singular_distance_m!r}")
            put("singular_distance_m", d)
        put("start_phase_rad", _real("start_phase_rad", self.start_phase_rad))
        put("duration_s", _positive("duration_s", self.duration_s))
        put("ramp_time_s", _real("ramp_time_s", self.ramp_time_s))
        if self.initial_qpos_deg is not None:
            pose = self.initial_qpos_deg
            if isinstance(pose, (str, bytes, Mapping)) or not isinstance(pose, (Sequence, np.ndarray)) or len(pose) != len(HOME_QPOS_DEG):
                raise NmGymError(f"initial_qpos_deg must hold {len(HOME_QPOS_DEG)} angles (S1..W2, degrees) or be None, got {pose!r}")
            angles = tuple(_real(f"initial_qpos_deg[{i}]", a) for i, a in enumerate(pose))
            put("initial_qpos_deg", None if angles == tuple(HOME_QPOS_DEG) else angles)
        put("plane_tilt_rad", _real("plane_tilt_rad", self.plane_tilt_rad))
        _check_against_env(self)

    # -- the env's view -------------------------------------------------------------------------
    def env_kwargs(self) -> dict[str, Any]:
        """The base env's keyword arguments of this task (JSON-friendly).

        ``radius``, ``duration``, ``ramp_time``, ``joint_torque_limits`` (the cap) and the
        matched-torque reward :data:`TASK_REWARD_KWARGS` always; the path arguments
        ``path_shape``, ``ellipse_ratio``, ``singular_distance_m`` and ``start_phase_rad``
        where they differ from the study's (the env's defaults); ``initial_qpos_deg`` and
        ``plane_tilt_rad`` away from the home pose and the horizontal plane; ``dynamics`` and
        ``torque_measure`` where they differ from the kinematic defaults.
        """
        kwargs: dict[str, Any] = {
            **TASK_REWARD_KWARGS,
            "radius": self.radius_m,
            "duration": self.duration_s,
            "ramp_time": self.ramp_time_s,
            "joint_torque_limits": self.torque_cap_nm,
        }
        own = {
            "path_shape": self.path_shape,
            "ellipse_ratio": self.ellipse_ratio,
            "singular_distance_m": self.singular_distance_m,
            "start_phase_rad": self.start_phase_rad,
        }
        kwargs.update({k: v for k, v in own.items() if v != _STUDY_VALUES[k]})
        if self.initial_qpos_deg is not None:
            kwargs["initial_qpos_deg"] = list(self.initial_qpos_deg)
        if self.plane_tilt_rad != 0.0:
            kwargs["plane_tilt_rad"] = self.plane_tilt_rad
        kwargs.update({k: getattr(self, k) for k, v in _PHYSICS_DEFAULTS.items() if getattr(self, k) != v})
        return kwargs

    @property
    def semi_axes_m(self) -> tuple[float, float]:
        """The path's semi-axes along ``x_a`` and ``y_a`` (Metres); equal for a circle."""
        return self.radius_m, self.radius_m * self.ellipse_ratio

    # -- JSON -----------------------------------------------------------------------------------
    @property
    def active_pose_deg(self) -> tuple[float, ...]:
        """The reference pose's six active joints S1 S2 E1 E2 W1 W2 (Degrees; the home pose for ``None``)."""
        pose = np.asarray(HOME_QPOS_DEG if self.initial_qpos_deg is None else self.initial_qpos_deg)
        return tuple(float(a) for a in pose[active_index()])

    @property
    def start_det_sign(self) -> float:
        """The sign of det J at the task's start (+1.0 or -1.0): the branch its arm starts on (:mod:`nm_gym.policies`)."""
        return start_det_sign(EnvParams.from_kwargs(self.env_kwargs()))

    @property
    def path_centre_m(self) -> tuple[float, float, float]:
        """The path's centre in the base frame (Metres), from the pose's kinematics (the env's path)."""
        centre = geometry_path(EnvParams.from_kwargs(self.env_kwargs())).centre_m
        return float(centre[0]), float(centre[1]), float(centre[2])

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready (read back by :meth:`from_dict`); the workspace and physics fields only away from their defaults."""
        out = dataclasses.asdict(self)
        for name, default in _OMITTED_AT_DEFAULT.items():
            if out[name] == default:
                del out[name]
        if out.get("initial_qpos_deg") is not None:
            out["initial_qpos_deg"] = list(out["initial_qpos_deg"])
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Task:
        """A task from :meth:`to_dict`'s form; unknown keys raise :class:`NmGymError`.

        Raises:
            NmGymError: ``data`` is not a mapping, has unknown or missing keys, or bad values.
        """
        if not isinstance(data, Mapping):
            raise NmGymError(f"a task must be a mapping of its fields, got {data!r}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise NmGymError(f"unknown task fields {unknown}; known: {sorted(names)}")
        if "torque_cap_nm" not in data:
            raise NmGymError(f"a task needs torque_cap_nm (N m), got {dict(data)!r}")
        fields = dict(data)
        if isinstance(fields.get("initial_qpos_deg"), list):
            fields["initial_qpos_deg"] = tuple(fields["initial_qpos_deg"])
        return cls(**fields)

    def key(self) -> str:
        """A canonical JSON string of the fields (equal tasks, equal keys)."""
        return json.dumps(self.to_dict(), sort_keys=True)


# -- validation against the env ------------------------------------------------------------------
def _check_against_env(task: Task) -> None:
    """Run the env's constructor checks of the task's settings (cached per process by the env's module)."""
    try:
        check_geometry(EnvParams.from_kwargs(task.env_kwargs()))
    except NmGymError as exc:
        raise type(exc)(f"task {task.to_dict()} cannot be followed: {exc}") from exc


def _nested(value: Any, kind: type) -> Any:
    """``value`` with its tuples made lists (``kind`` list) or its lists tuples (``kind`` tuple), at every depth."""
    other = tuple if kind is list else list
    return kind(_nested(v, kind) for v in value) if isinstance(value, other) else value


# -- the distribution ----------------------------------------------------------------------------
def _range(name: str, value: object, *, low: float = -math.inf) -> tuple[float, float]:
    if not isinstance(value, (tuple, list, np.ndarray)) or np.ndim(value) != 1 or len(value) != 2:
        raise NmGymError(f"{name} must be a (low, high) pair, got {value!r}")
    lo, hi = (_real(f"{name}[{i}]", v) for i, v in enumerate(value))
    if not low <= lo <= hi:
        raise NmGymError(f"{name} must satisfy {low} <= low <= high, got {value!r}")
    return lo, hi


@dataclass(frozen=True)
class TaskDistribution:
    """The ranges tasks are drawn from (each field a ``(low, high)`` pair, uniform unless stated).

    Defaults (the distribution of ``nm_gym/PA10PathFamily-v1`` and of the held-out sets):

    | field | default | unit | how drawn |
    |---|---|---|---|
    | ellipse_probability | 0.5 | 1 | chance of an ellipse (else a circle) |
    | radius_m | 0.12 - 0.24 | m | uniform; the study's 0.2 lies inside |
    | ellipse_ratio | 0.7 - 1.3 | 1 | uniform, ellipses only |
    | singular_distance_m | 0.005 - 0.10 | m | log-uniform (CS's joint rates grow like 1/d); the study's 0.0702 inside |
    | start_phase_rad | pi/2 - 3 pi/2 | rad | uniform: the half of the path away from P, so the start is well conditioned and every episode meets P's side |
    | duration_s | 40 - 80 | s | uniform, rounded to whole seconds |
    | ramp_time_s | 10 - 20 | s | uniform, rounded to 0.5 s |
    | torque_cap_nm | 0.5 - 1.5 | N m | uniform, absolute (the study's CS-1 peak, 0.725 N m, inside); gravity off, so NM with a small enough gain meets any cap |

    An absolute cap keeps a draw cheap (a cap relative to CS's peak would need a CS run per
    task) and independent of the baselines; the per-task references
    (``nm-gym references``) say how hard each cap is.

    **Over the workspace** (:data:`WORKSPACE_DISTRIBUTION`, the distribution of
    ``nm_gym/PA10Workspace-v1``): ``pose_deg`` draws the arm's reference pose (a task's
    ``initial_qpos_deg``), per active joint S1, S2, E1, E2, W1, W2 a ``(low, high)`` range of
    magnitudes in degrees, and ``pose_sides`` says which of them take a random sign (the
    shoulder's and the wrist's two sides: S2 and W1 with their signs drawn, ``pose_sides``
    ``(False, True, False, False, True, False)``); ``plane_tilt_rad`` draws the path plane's
    rotation about ``x_a``. With both ``None`` (the defaults above) a draw takes the same
    eight numbers from the generator as before, so the family's sets redraw as committed; with
    them, seven more numbers follow (six angles' magnitudes and the tilt) and two signs.

    Raises:
        NmGymError: a range that is not ``(low, high)`` with ``low <= high`` inside its
            field's domain, or a probability outside [0, 1].
    """

    ellipse_probability: float = 0.5
    radius_m: tuple[float, float] = (0.12, 0.24)
    ellipse_ratio: tuple[float, float] = (0.7, 1.3)
    singular_distance_m: tuple[float, float] = (0.005, 0.10)
    start_phase_rad: tuple[float, float] = (0.5 * math.pi, 1.5 * math.pi)
    duration_s: tuple[float, float] = (40.0, 80.0)
    ramp_time_s: tuple[float, float] = (10.0, 20.0)
    torque_cap_nm: tuple[float, float] = (0.5, 1.5)
    pose_deg: tuple[tuple[float, float], ...] | None = None
    pose_sides: tuple[bool, ...] = (False, True, False, False, True, False)
    plane_tilt_rad: tuple[float, float] | None = None
    # Rounding of the drawn duration and ramp (Seconds); the duration's must be a whole
    # number of the env's control step.
    duration_step_s: float = field(default=1.0)
    ramp_step_s: float = field(default=0.5)

    def __post_init__(self) -> None:
        p = _real("ellipse_probability", self.ellipse_probability)
        if not 0.0 <= p <= 1.0:
            raise NmGymError(f"ellipse_probability must lie in [0, 1], got {self.ellipse_probability!r}")
        object.__setattr__(self, "ellipse_probability", p)
        domains = {"radius_m": 1e-9, "ellipse_ratio": 1e-9, "singular_distance_m": 1e-9, "duration_s": 1e-9, "ramp_time_s": 0.0, "torque_cap_nm": 1e-9, "start_phase_rad": -math.inf}
        for name, low in domains.items():
            object.__setattr__(self, name, _range(name, getattr(self, name), low=low))
        for name in ("duration_step_s", "ramp_step_s"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        if self.pose_deg is not None:
            pose = self.pose_deg
            if isinstance(pose, (str, bytes, Mapping)) or not isinstance(pose, (Sequence, np.ndarray)) or len(pose) != len(ACTIVE_JOINT_NAMES):
                raise NmGymError(f"pose_deg must hold {len(ACTIVE_JOINT_NAMES)} (low, high) ranges ({', '.join(ACTIVE_JOINT_NAMES)}, degrees) or be None, got {pose!r}")
            object.__setattr__(self, "pose_deg", tuple(_range(f"pose_deg[{name}]", r, low=-360.0) for name, r in zip(ACTIVE_JOINT_NAMES, pose)))
        sides = self.pose_sides
        if isinstance(sides, (str, bytes)) or not isinstance(sides, (Sequence, np.ndarray)) or len(sides) != len(ACTIVE_JOINT_NAMES) or not all(isinstance(b, (bool, np.bool_)) for b in sides):
            raise NmGymError(f"pose_sides must hold {len(ACTIVE_JOINT_NAMES)} bools ({', '.join(ACTIVE_JOINT_NAMES)}), got {sides!r}")
        object.__setattr__(self, "pose_sides", tuple(bool(b) for b in sides))
        if self.plane_tilt_rad is not None:
            tilt = _range("plane_tilt_rad", self.plane_tilt_rad, low=-0.5 * math.pi)
            if tilt[1] > 0.5 * math.pi:
                raise NmGymError(f"plane_tilt_rad must lie in [-pi/2, pi/2], got {self.plane_tilt_rad!r}")
            object.__setattr__(self, "plane_tilt_rad", tilt)
        steps = self.duration_step_s / DEFAULT_CONTROL_DT_S
        if abs(steps - round(steps)) > 1e-9 * steps:
            raise NmGymError(f"duration_step_s must be a whole number of control steps ({DEFAULT_CONTROL_DT_S} s), got {self.duration_step_s!r}")

    def sample(
        self, rng: np.random.Generator, *, max_draws: int = MAX_TASK_DRAWS, accept: Callable[[Task], None] | None = None
    ) -> Task:
        """One task drawn with ``rng``, redrawn (up to ``max_draws`` times) while the env rejects it.

        ``accept``: a further check of a valid draw (the family env's preview table, which
        follows the lap more finely than the task's own check); an
        :class:`~nm_gym.errors.UnreachablePathError` it raises rejects the draw like the
        task's own checks.

        Raises:
            NmGymError: ``rng`` is not a Generator, or no draw passed (naming the reasons).
        """
        if not isinstance(rng, np.random.Generator):
            raise NmGymError(f"rng must be a numpy.random.Generator, got {rng!r}")
        reasons: list[str] = []
        for _ in range(max_draws):
            fields = self._draw(rng)
            try:
                task = Task(**fields)
            except NmGymError as exc:
                reasons.append(str(exc).split(": ", 1)[-1][:120])
                continue
            if accept is None:
                return task
            try:
                accept(task)
            except UnreachablePathError as exc:
                reasons.append(str(exc).split(": ", 1)[-1][:120])
                continue
            return task
        raise NmGymError(f"no valid task in {max_draws} draws from {self}: {'; '.join(sorted(set(reasons)))}")

    def _draw(self, rng: np.random.Generator) -> dict[str, Any]:
        """The raw fields of one draw (always the same number of rng calls)."""
        u = rng.uniform(size=8)
        lerp = lambda rng_pair, x: rng_pair[0] + x * (rng_pair[1] - rng_pair[0])  # noqa: E731
        workspace: dict[str, Any] = {}
        if self.pose_deg is not None or self.plane_tilt_rad is not None:  # seven more numbers and two signs, always
            w = rng.uniform(size=7)
            signs = rng.integers(0, 2, size=len(ACTIVE_JOINT_NAMES))
            if self.pose_deg is not None:
                active = [
                    (-1.0 if side and sign else 1.0) * lerp(r, x) for r, x, side, sign in zip(self.pose_deg, w[:6], self.pose_sides, signs)
                ]
                workspace["initial_qpos_deg"] = with_locked_s3([round(float(a), 3) for a in active])
            if self.plane_tilt_rad is not None:
                workspace["plane_tilt_rad"] = round(float(lerp(self.plane_tilt_rad, w[6])), 6)
        ellipse = bool(u[0] < self.ellipse_probability)
        d_lo, d_hi = self.singular_distance_m
        duration = max(self.duration_step_s, round(lerp(self.duration_s, u[5]) / self.duration_step_s) * self.duration_step_s)
        ramp = round(lerp(self.ramp_time_s, u[6]) / self.ramp_step_s) * self.ramp_step_s
        return {
            "path_shape": "ellipse" if ellipse else "circle",
            "radius_m": round(float(lerp(self.radius_m, u[1])), 6),
            "ellipse_ratio": round(float(lerp(self.ellipse_ratio, u[2])), 6) if ellipse else 1.0,
            "singular_distance_m": round(float(math.exp(lerp((math.log(d_lo), math.log(d_hi)), u[3]))), 6),
            "start_phase_rad": round(float(lerp(self.start_phase_rad, u[4])), 6),
            "duration_s": float(round(duration, 9)),
            "ramp_time_s": float(round(min(ramp, 0.5 * duration), 9)),
            "torque_cap_nm": round(float(lerp(self.torque_cap_nm, u[7])), 6),
            **workspace,
        }

    def contains(self, task: Task) -> bool:
        """Whether ``task`` lies inside every range (the held-out sets' test)."""
        inside = lambda pair, x: pair[0] - 1e-9 <= x <= pair[1] + 1e-9  # noqa: E731
        d = task.singular_distance_m
        return (
            inside(self.radius_m, task.radius_m)
            and (task.path_shape == "circle" or inside(self.ellipse_ratio, task.ellipse_ratio))
            and d is not None
            and inside(self.singular_distance_m, d)
            and inside(self.start_phase_rad, task.start_phase_rad)
            and inside(self.duration_s, task.duration_s)
            and inside((self.ramp_time_s[0], min(self.ramp_time_s[1], 0.5 * task.duration_s)), task.ramp_time_s)
            and inside(self.torque_cap_nm, task.torque_cap_nm)
            and self._contains_pose(task)
            and (task.plane_tilt_rad == 0.0 if self.plane_tilt_rad is None else inside(self.plane_tilt_rad, task.plane_tilt_rad))
        )

    def _contains_pose(self, task: Task) -> bool:
        """Whether the task's reference pose is one this distribution draws (the home pose without ``pose_deg``)."""
        if self.pose_deg is None:
            return task.initial_qpos_deg is None
        for (lo, hi), side, angle in zip(self.pose_deg, self.pose_sides, task.active_pose_deg):
            magnitude = abs(angle) if side else angle
            if not lo - 1e-9 <= magnitude <= hi + 1e-9:
                return False
        return True

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready (pairs as lists); the workspace fields only where a pose or a tilt is drawn (so the path family's dict is as written)."""
        out = {k: _nested(v, list) for k, v in dataclasses.asdict(self).items()}
        if self.pose_deg is None and self.plane_tilt_rad is None:
            for name in ("pose_deg", "pose_sides", "plane_tilt_rad"):
                del out[name]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TaskDistribution:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`NmGymError`."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise NmGymError(f"unknown TaskDistribution fields {unknown}; known: {sorted(names)}")
        fields: dict[str, Any] = {k: _nested(v, tuple) for k, v in data.items()}
        return cls(**fields)


# The workspace family's distribution (nm_gym/PA10Workspace-v1): the path family's ranges, and the
# arm's reference pose and the path plane's tilt. Magnitudes per active joint (Degrees; S2 and W1
# with a random sign, the shoulder's and the wrist's two sides): S1 -90..90 (the base turns the whole
# task), |S2| 15..60, E1 40..95 (bent: a straighter elbow puts the wrist centre low, and the path's
# approach to the S1 axis then folds E1 past its 137 deg limit), E2 -60..60, |W1| 20..100 (off the
# wrist singularity W1 = 0), W2 -90..90; the tilt -0.5..0.5 rad. The home pose (15, -37, 80, 15,
# -45, -15) lies inside. A draw the env rejects is redrawn (about one in two is).
WORKSPACE_DISTRIBUTION = TaskDistribution(
    pose_deg=((-90.0, 90.0), (15.0, 60.0), (40.0, 95.0), (-60.0, 60.0), (20.0, 100.0), (-90.0, 90.0)),
    plane_tilt_rad=(-0.5, 0.5),
)

# -- held-out sets -------------------------------------------------------------------------------
# The seeds the committed sets were drawn with (python -m nm_gym.tasks --set NAME), and each set's distribution.
TASK_SET_SEEDS: dict[str, int] = {
    "validation": 20_261_213,
    "test": 31_121_962,
    "workspace_validation": 20_261_217,
    "workspace_test": 17_122_026,
    "workspace_hidden": 23_001_217,
}
# The sets' sizes (the hidden set is half: its references cost ~1.5 core-minutes a task).
TASK_SET_SIZES: dict[str, int] = {"workspace_hidden": 12}
TASK_SET_DISTRIBUTIONS: dict[str, TaskDistribution] = {
    "validation": TaskDistribution(),
    "test": TaskDistribution(),
    "workspace_validation": WORKSPACE_DISTRIBUTION,
    "workspace_test": WORKSPACE_DISTRIBUTION,
    "workspace_hidden": WORKSPACE_DISTRIBUTION,
}
TASK_SET_SIZE = 24
# The largest set the command draws (a new task takes ~17 ms to validate).
MAX_TASK_SET_SIZE = 10_000


def draw_task_set(n: int, seed: int, distribution: TaskDistribution | None = None) -> list[Task]:
    """``n`` tasks drawn in order from ``numpy.random.default_rng(seed)``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise NmGymError(f"n must be a positive integer, got {n!r}")
    dist = distribution or TaskDistribution()
    rng = np.random.default_rng(seed)
    return [dist.sample(rng) for _ in range(n)]


def task_set_document(name: str, tasks: Sequence[Task], seed: int, distribution: TaskDistribution) -> dict[str, Any]:
    """The JSON document of a task set (what ``nm_gym/tasks/<name>.json`` holds)."""
    return {
        "format": TASK_SET_FORMAT,
        "name": name,
        "seed": seed,
        "distribution": distribution.to_dict(),
        "tasks": [t.to_dict() for t in tasks],
    }


def load_task_set(name_or_path: str | Path) -> list[Task]:
    """The tasks of a committed set (``"validation"`` or ``"test"``) or of a task-set JSON file.

    Every task is validated against the env as it is built.

    Raises:
        NmGymError: an unknown set name, a missing or malformed file, or a bad task.
    """
    if isinstance(name_or_path, str) and name_or_path in TASK_SETS:
        text = (resources.files("nm_gym") / "tasks" / f"{name_or_path}.json").read_text()
        where = f"nm_gym/tasks/{name_or_path}.json"
    else:
        path = Path(name_or_path)
        if path.suffix != ".json" or not path.is_file():
            raise NmGymError(f"task set must be one of {list(TASK_SETS)} or a JSON file, got {str(name_or_path)!r}")
        text, where = path.read_text(), str(path)
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise NmGymError(f"{where} is not valid JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != TASK_SET_FORMAT or not isinstance(doc.get("tasks"), list):
        raise NmGymError(f"{where} is not a task set of format {TASK_SET_FORMAT} (a 'tasks' list)")
    return [Task.from_dict(t) for t in doc["tasks"]]


def task_set_stats(tasks: Sequence[Task]) -> dict[str, Any]:
    """Counts and the range (min, max) of every numeric field over ``tasks``."""
    if not tasks:
        raise NmGymError("task_set_stats needs at least one task")
    out: dict[str, Any] = {"n_tasks": len(tasks), "n_ellipses": sum(t.path_shape == "ellipse" for t in tasks)}
    for name in ("radius_m", "ellipse_ratio", "singular_distance_m", "start_phase_rad", "duration_s", "ramp_time_s", "torque_cap_nm"):
        chosen = [t for t in tasks if t.path_shape == "ellipse"] if name == "ellipse_ratio" else tasks  # of ellipses only
        values = [getattr(t, name) for t in chosen if getattr(t, name) is not None]
        out[name] = (min(values), max(values)) if values else None
    if any(t.initial_qpos_deg is not None or t.plane_tilt_rad != 0.0 for t in tasks):
        tilts = [t.plane_tilt_rad for t in tasks]
        out["plane_tilt_rad"] = (min(tilts), max(tilts))
        poses = np.array([t.active_pose_deg for t in tasks])
        for j, name in enumerate(ACTIVE_JOINT_NAMES):
            out[f"pose_{name}_deg"] = (float(poses[:, j].min()), float(poses[:, j].max()))
        for name in ("S2", "W1"):  # the shoulder's and the wrist's sides
            out[f"n_negative_{name}"] = int(np.sum(poses[:, ACTIVE_JOINT_NAMES.index(name)] < 0.0))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m nm_gym.tasks --set validation|test (--out FILE [--force] | --stats)``: draw a held-out set with its fixed seed.

    The committed sets are package data: this command never writes into the package unless
    ``--out`` names the file there (``--out nm_gym/tasks/test.json --force`` in a checkout).
    """
    parser = argparse.ArgumentParser(prog="python -m nm_gym.tasks", description="Draw a held-out task set with its fixed seed.")
    parser.add_argument("--set", required=True, choices=TASK_SETS, dest="name")
    parser.add_argument("--n", type=int, default=None, help=f"number of tasks (default the set's: {TASK_SET_SIZE}, the hidden set's 12; at most {MAX_TASK_SET_SIZE})")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--out", default=None, help="the JSON file to write the drawn set to")
    which.add_argument("--stats", action="store_true", help="print the committed set's statistics instead of drawing")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    args = parser.parse_args(argv)
    if args.stats:
        try:
            stats = task_set_stats(load_task_set(args.name))
        except NmGymError as exc:
            parser.error(str(exc))
        for key, value in stats.items():
            shown = value if not isinstance(value, tuple) else f"{value[0]:.6g} .. {value[1]:.6g}"
            print(f"{key:<20} {shown}")
        return 0
    if args.n is None:
        args.n = TASK_SET_SIZES.get(args.name, TASK_SET_SIZE)
    if not 1 <= args.n <= MAX_TASK_SET_SIZE:
        parser.error(f"--n must lie in [1, {MAX_TASK_SET_SIZE}], got {args.n}")
    try:
        out = check_output_file("--out", args.out)
        refuse_existing("--out", out, args.force)
        dist = TASK_SET_DISTRIBUTIONS[args.name]
        seed = TASK_SET_SEEDS[args.name]
        tasks = draw_task_set(args.n, seed, dist)
    except NmGymError as exc:
        parser.error(str(exc))
    atomic_write_text(out, json.dumps(task_set_document(args.name, tasks, seed, dist), indent=1) + "\n")
    print(f"wrote {len(tasks)} tasks to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
