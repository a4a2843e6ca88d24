"""The benchmark suite: registered ids whose defaults are the benchmark tasks (Gymnasium's convention).

| id | what | observation |
|---|---|---|
| ``nm_gym/PA10CircleTracking-v1`` | the configurable env (:class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv`); its defaults are the study's circle with a reward on distance, torque and work | (23,) |
| ``nm_gym/PA10MatchedTorque-v1`` | **benchmark**: the study's circle under CS-1's peak joint torque (the NM-3 comparison); reward = distance, crossing the cap ends the episode and costs 5 m | (23,) |
| ``nm_gym/PA10MatchedTorqueServo-v1`` | **benchmark**: the same task with the arm simulated under its velocity servos (``dynamics="velocity_servo"``, the study's real-robot runs), the cap CS-1's peak *gravity-removed* torque there; scored against a time-optimal plan fitted to the servo run (its references document says how; not a bound) | (23,) |
| ``nm_gym/PA10PathFamily-v1`` | **benchmark**: a new task (path, distance to P, start, timing, cap) every episode, :mod:`nm_gym.tasks`; ``task_set="validation"`` or ``"test"`` runs the held-out tasks in order | (30,) |

Both benchmarks report the normalised score (:mod:`nm_gym.score`) in the ``info`` of an
episode's last step, when their task has a shipped reference ceiling
(:mod:`nm_gym.references`; the study's task and every held-out task do) and no keyword
argument other than rendering changes the task. :func:`episode_score` computes the same
number from the Python API.

The matched-torque cap is CS-1's peak joint torque (the study's constant path rate,
:data:`STUDY_CS_RATE_RAD_S`, in the default physics with the limits off), measured by
:func:`cs1_peak_torque_nm` and rounded *up* at :data:`CAP_SIGNIFICANT_DIGITS` significant
digits: CS-1's peak differs across CPUs and MuJoCo builds by about 3e-13 relative, and
rounding up keeps CS-1 itself under the cap on every machine. The rounded cap is data
(``nm_gym/references/matched_torque.json``, written by ``nm-gym references``), so the
benchmark is the same number everywhere.

The servo benchmark's cap is measured the same way in its own physics
(:data:`SERVO_PHYSICS`: CS-1 under the velocity servos, its peak torque less gravity over
every physics sample; ``matched_torque_servo.json``, ``nm-gym references --servo``). Its
episodes moved by 5e-12 relative between MuJoCo 3.3.4 with numpy 1.26 and MuJoCo 4.1.0
with numpy 2.4 (CS-1's peak 1.369693920863213 and 1.3696939208563248 N m): 20 times the
kinematic spread, still 20 times below :data:`DETERMINISTIC_RTOL`.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

from nm_gym import references
from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.score import normalized_score
from nm_gym.tasks import PHYSICS_TASK_FIELDS, TASK_REWARD_KWARGS

CONFIGURABLE_ENV_ID = "nm_gym/PA10CircleTracking-v1"
MATCHED_TORQUE_ID = "nm_gym/PA10MatchedTorque-v1"
PATH_FAMILY_ID = "nm_gym/PA10PathFamily-v1"
MATCHED_TORQUE_SERVO_ID = "nm_gym/PA10MatchedTorqueServo-v1"
WORKSPACE_ID = "nm_gym/PA10Workspace-v1"
BENCHMARK_IDS: tuple[str, ...] = (MATCHED_TORQUE_ID, PATH_FAMILY_ID, MATCHED_TORQUE_SERVO_ID, WORKSPACE_ID)
# The ids that draw a new task every episode (their held-out sets: validation, then test).
FAMILY_IDS: tuple[str, ...] = (PATH_FAMILY_ID, WORKSPACE_ID)
# The references document of each benchmark's reported tasks (a family's: validation, then test).
BENCHMARK_REFERENCES: dict[str, tuple[str, ...]] = {
    MATCHED_TORQUE_ID: ("matched_torque",),
    PATH_FAMILY_ID: ("validation", "test"),
    MATCHED_TORQUE_SERVO_ID: ("matched_torque_servo",),
    WORKSPACE_ID: ("workspace_validation", "workspace_test", "workspace_hidden"),
}
# The servo benchmark's physics: the velocity servos of the study's real-robot runs, the cap on the
# drives' torque less gravity (the study's measured torque, and the kinematic cap's quantity).
SERVO_PHYSICS: dict[str, Any] = {"dynamics": "velocity_servo", "torque_measure": "gravity_removed"}
SERVO_DOCUMENT = "matched_torque_servo"

# CS-1's constant path rate (rad/s), the study's Table 1.
STUDY_CS_RATE_RAD_S = 0.279
# The matched-torque cap: CS-1's peak torque rounded up at this significant digit (module docstring).
CAP_SIGNIFICANT_DIGITS = 9
# How far a deterministic episode's figures (distance, peaks, work) may move between machines:
# CS-1's peak torque measured 0.7251245405335762 (the pre-v1 results' build),
# 0.7251245405337641 (mujoco 4.0.1 and 4.1.0, AMD EPYC without AVX-512) and 0.7251245405335551
# (mujoco 3.17.0): a spread of 2.9e-13 relative. 1e-10 leaves a 300x margin and is still far
# below what any change of the physics moves them (> 1e-6). Learned agents are more sensitive
# (their observation feeds back the running peak): nm-gym sensitivity measures theirs.
DETERMINISTIC_RTOL = 1e-10
# Keyword arguments that only change rendering: a benchmark env made with others is no longer its task, so it reports no score.
RENDER_ARGUMENTS = frozenset(EnvParams.fields_of_kind("render"))


def round_up(value: float, significant_digits: int) -> float:
    """``value`` (> 0) rounded up at its ``significant_digits``-th significant digit (never below ``value``)."""
    if not (math.isfinite(value) and value > 0.0):
        raise NmGymError(f"round_up needs a positive finite value, got {value!r}")
    scale = 10.0 ** (significant_digits - 1 - math.floor(math.log10(value)))
    out = math.ceil(value * scale) / scale
    return out if out >= value else math.nextafter(out, math.inf)


def cs1_peak_torque_nm(env_kwargs: dict[str, Any] | None = None) -> float:
    """CS-1's peak joint torque (N m): the study's constant path rate in the physics of ``env_kwargs``, limits off.

    The matched-torque cap before rounding (:func:`matched_torque_cap_nm`).
    """
    kwargs = {**(env_kwargs or {}), "joint_speed_limits": None, "joint_torque_limits": None}
    env = PA10CircleTrackingEnv.from_params(EnvParams.from_kwargs(kwargs))
    action = env.rate_to_action(STUDY_CS_RATE_RAD_S)
    _, info = env.reset(seed=0)
    terminated = False
    while not terminated:
        _, _, terminated, _, info = env.step(action)
    env.close()
    return float(info["peak_joint_torque_nm"])


def matched_torque_cap_nm(peak_torque_nm: float) -> float:
    """The matched-torque cap of a CS-1 peak torque: rounded up at :data:`CAP_SIGNIFICANT_DIGITS` digits (N m)."""
    return round_up(peak_torque_nm, CAP_SIGNIFICANT_DIGITS)


def held_out_sets(env_id: str) -> tuple[str, str]:
    """A family id's held-out sets: validation (checkpoints and tuning are chosen on it), then test (its reported results).

    Raises:
        NmGymError: ``env_id`` is not a task family.
    """
    if env_id not in FAMILY_IDS:
        raise NmGymError(f"{env_id!r} is not a task family {list(FAMILY_IDS)}: it has no held-out sets")
    validation, test = BENCHMARK_REFERENCES[env_id][:2]  # the workspace's hidden set is reported, never chosen on
    return validation, test


def reported_document(env_id: str, task_set: str | None = None) -> str:
    """The references document of a benchmark's reported tasks: a one-task id's own, or the family's
    ``task_set`` (default its test set, :func:`held_out_sets`).

    Raises:
        NmGymError: not a benchmark id, a task set the id does not have, or a task set for a one-task id.
    """
    if env_id not in BENCHMARK_REFERENCES:
        raise NmGymError(f"env_id must be a benchmark id {list(BENCHMARK_IDS)}, got {env_id!r}")
    documents = BENCHMARK_REFERENCES[env_id]
    if len(documents) == 1:
        if task_set is not None:
            raise NmGymError(f"{env_id} is one task; task_set is the family's, got {task_set!r}")
        return documents[0]
    chosen = documents[1] if task_set is None else task_set
    if chosen not in documents:
        raise NmGymError(f"task_set must be one of {list(documents)}, got {task_set!r}")
    return chosen


def matched_torque_entry(document: str = "matched_torque") -> dict[str, Any]:
    """The shipped references entry of a matched-torque task (its ``task`` holds the cap): ``document``
    ``"matched_torque"`` or :data:`SERVO_DOCUMENT`."""
    (entry,) = references.entries(document)
    return entry


def matched_torque_kwargs(document: str = "matched_torque") -> dict[str, Any]:
    """The keyword arguments of ``nm_gym/PA10MatchedTorque-v1`` (the base env's): the study's task at the shipped cap.

    The distance-only reward with the 5 m penalty (:data:`nm_gym.tasks.TASK_REWARD_KWARGS`),
    ``joint_torque_limits`` = the cap on every joint (the PA-10's speed limits stay), and
    ``score_ceiling_m`` = the task's reference ceiling (where it has one). ``document``
    :data:`SERVO_DOCUMENT`: ``nm_gym/PA10MatchedTorqueServo-v1``'s (its task's physics too).
    """
    entry = matched_torque_entry(document)
    task = entry["task"]
    kwargs: dict[str, Any] = {**TASK_REWARD_KWARGS, "joint_torque_limits": float(task["torque_cap_nm"])}
    kwargs.update({k: task[k] for k in PHYSICS_TASK_FIELDS if k in task})  # a physics task's (to_dict has them there only)
    ceiling = references.ceiling_m(entry)
    if ceiling is not None:
        kwargs["score_ceiling_m"] = ceiling
    return kwargs


def make_matched_torque_servo(**kwargs: Any) -> PA10CircleTrackingEnv:
    """The entry point of ``nm_gym/PA10MatchedTorqueServo-v1`` (:func:`make_matched_torque`'s, in the servo mode)."""
    return PA10CircleTrackingEnv.from_params(matched_torque_params(document=SERVO_DOCUMENT, **kwargs))


def make_matched_torque(**kwargs: Any) -> PA10CircleTrackingEnv:
    """The entry point of ``nm_gym/PA10MatchedTorque-v1``: the configurable env with the benchmark's kwargs.

    ``gym.make`` passes the registered kwargs (:func:`matched_torque_kwargs`) with the
    caller's on top. Any change other than rendering makes it another task: the env is
    built as asked, without a score (a warning says so; :func:`matched_torque_params`).
    """
    return PA10CircleTrackingEnv.from_params(matched_torque_params(**kwargs))


def matched_torque_params(document: str = "matched_torque", **kwargs: Any) -> EnvParams:
    """The settings ``nm_gym/PA10MatchedTorque-v1`` makes of its keyword arguments (the registered ones and the caller's).

    A change other than rendering is another task: its settings have no score ceiling, and
    a warning says so. The single env's and the vector env's entry points both build from these.
    ``document`` :data:`SERVO_DOCUMENT`: ``nm_gym/PA10MatchedTorqueServo-v1``'s.
    """
    benchmark = matched_torque_kwargs(document)
    (env_id,) = (i for i, documents in BENCHMARK_REFERENCES.items() if documents == (document,))
    changed = sorted(k for k, v in kwargs.items() if k not in RENDER_ARGUMENTS and benchmark.get(k, _DEFAULTS.get(k)) != v)
    if changed and "score_ceiling_m" not in changed:
        warnings.warn(f"{env_id} with {changed} changed is not the benchmark task: no score is reported", stacklevel=3)
        kwargs = {**kwargs, "score_ceiling_m": None}
    return EnvParams.from_kwargs(kwargs)


_DEFAULTS = EnvParams().to_kwargs()


def episode_score(info: dict[str, Any], ceiling_m: float) -> float:
    """The normalised score of an episode from its last ``info`` and its task's ceiling (Metres).

    The episode kept its limits when no limit flag is set (:data:`LIMIT_FLAGS`).
    """
    kept = not any(bool(info.get(flag, False)) for flag in LIMIT_FLAGS)
    return normalized_score(float(info["distance_m"]), ceiling_m, kept)


def registrations() -> list[dict[str, Any]]:
    """The ``gymnasium.register`` arguments of the suite (what ``import nm_gym`` registers).

    Every id has a ``vector_entry_point`` (:mod:`nm_gym.vector`; the servo id's steps its
    single envs in turn, :class:`nm_gym.vector.physics.PhysicsVectorEnv`): ``gym.make_vec(id,
    num_envs=N, vectorization_mode="vector_entry_point", **kwargs)`` steps N sub-envs of
    ``gym.make(id, **kwargs)`` in one call (``accelerator="numba"`` among the kwargs: the
    compiled step).
    """
    return [
        {
            "id": CONFIGURABLE_ENV_ID,
            "entry_point": "nm_gym.envs.circle_tracking:PA10CircleTrackingEnv",
            "vector_entry_point": "nm_gym.vector:make_vector_env",
        },
        {
            "id": MATCHED_TORQUE_ID,
            "entry_point": "nm_gym.benchmarks:make_matched_torque",
            "vector_entry_point": "nm_gym.vector:make_matched_torque_vector_env",
            "kwargs": matched_torque_kwargs(),
        },
        {
            "id": MATCHED_TORQUE_SERVO_ID,
            "entry_point": "nm_gym.benchmarks:make_matched_torque_servo",
            "vector_entry_point": "nm_gym.vector.physics:make_matched_torque_servo_vector_env",
            "kwargs": matched_torque_kwargs(SERVO_DOCUMENT),
        },
        {
            "id": PATH_FAMILY_ID,
            "entry_point": "nm_gym.envs.path_tracking:PA10PathTrackingEnv",
            "vector_entry_point": "nm_gym.vector:make_path_family_vector_env",
        },
        {
            "id": WORKSPACE_ID,
            "entry_point": "nm_gym.envs.path_tracking:make_workspace_env",
            "vector_entry_point": "nm_gym.vector.family:make_workspace_vector_env",
        },
    ]
