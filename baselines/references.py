"""The benchmark tasks' reference results: ``nm-gym references --out DIR`` (``python -m nm_gym.baselines.references``).

Examples::

    nm-gym references --out nm_gym/references --force --jobs 2   # regenerate the shipped references
    nm-gym references --out /tmp/refs --cache /tmp/refs.cache.json --search-budget 400

Writes ``matched_torque.json``, ``validation.json`` and ``test.json`` into ``--out``, in the
format of :mod:`nm_gym.references` (the package reads them from ``nm_gym/references/``). The
tasks: the study's task at the matched-torque cap (``Task(torque_cap_nm=cap)``, the cap CS-1's
peak joint torque rounded up, :func:`nm_gym.benchmarks.matched_torque_cap_nm`) and the 24
held-out tasks of each set (:func:`nm_gym.tasks.load_task_set`).

**Every run is one deterministic episode in the task's own env** (``Task.env_kwargs()``: the
cap on every joint, the PA-10's joint speed and position limits, terminate mode; what
``nm-gym score`` runs), and ``kept_limits`` says whether it ran its whole duration without
crossing any. Every calibrated rule is calibrated so that its run keeps them
(:func:`gain_under_limits`): its gain is first calibrated with the joint speed and torque
limits off so that the peak joint torque is ``cap / (1 + tolerance)`` (the calibration's
tolerance is relative, so its run stays under the cap), then lowered to the largest gain
whose run in the task's env keeps every limit where one binds first (a joint speed limit,
mostly), to the same tolerance. A run counts as keeping them only with a margin of
:data:`KEEP_MARGIN` below every cap, far above the spread of a run across machines, so a
stored gain keeps them on every machine. Per task:

* ``cs``: the study's constant path rate, 0.279 rad/s (not calibrated: it keeps the cap or not);
* ``nm3``: natural motion ``qdot* = b det J`` with ``b`` calibrated to the task's cap;
* ``nm_p_star``: the power law ``qdot* = k sgn(det J) |det J|^(1-p)`` at ``p*``, the
  study's task's tuned ``p`` (its ``power_law``), with ``k`` calibrated to the task's cap;
* ``power_law``: ``p`` and ``k`` tuned for the task (:func:`nm_gym.baselines.nm_power.best_power_law`:
  a grid of ``p`` then bounded Brent, each ``p``'s ``k`` calibrated as above, seeded with
  the task's NM-3 (``p = 0``) and NM-p*, within :attr:`ReferenceSettings.power_law_max_episodes`
  episodes; ``episodes`` counts them). On the study's task this is NM-p*;
* ``ramp_power_law``: the power law with the env's start/stop ramp divided out of its command,
  ``qdot* = k sgn(det J) |det J|^(1-p) / max(rho, f)`` (``rho`` the observed ramp factor, ``f``
  :attr:`ReferenceSettings.ramp_floor`; :class:`~nm_gym.policies.NaturalMotionPower`'s
  ``ramp_floor``), ``p`` and ``k`` tuned per task as ``power_law``'s (seeded with no known
  point: a grid of ``p`` from scratch, the same budget). A rule the ramp scales covers half
  its steady distance over each ramp; the ramp-aware ceiling does not, nor does this;
* ``search``: the black-box CEM search of :mod:`nm_gym.baselines.search` warm-started at
  the task's power law (:attr:`ReferenceSettings.search_budget` episodes), **the
  matched-torque task only** (``null`` on the family's tasks);
* ``ceiling``: the ramp-aware time-optimal ceiling (``nm_gym.baselines.time_optimal``: toppra
  under the task's cap, the PA-10's joint speed limits and the env's ramps, re-planned under
  scaled caps until its run keeps them), run in the task's env; ``null`` where the planner
  fails, with the reason in the entry's ``notes``.

A rule whose gain cannot be found is ``null`` with the reason in ``notes``. The matched-torque
document's ``settings`` hold CS-1's unrounded peak and the cap's rounding. Each document's
``summary`` gives the median distance ratios to NM-3 and every rule's mean normalised score.

Each part of a task's entry is cached as soon as it is computed (``--cache``; by default
``OUT/.references-cache.json``, deleted once the documents are written), with the settings it
depends on (:data:`PART_SETTINGS`): an interrupted run resumes where it stopped, and a part
whose settings changed is computed again. ``--jobs`` runs tasks in parallel processes.
``--reuse`` first takes every part the documents already in ``--out`` hold (the study task's
from ``matched_torque.json``) whose settings and method version are this run's, as the cache
would (documents record ``part_versions``; one without them was written with
:data:`UNRECORDED_PART_VERSIONS`): a new rule is computed without running the others again, and
their entries are written back as they were.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
import os
import statistics
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import gymnasium as gym

from nm_gym.baselines.calibrate import (
    DEFAULT_TOLERANCE,
    CalibrationError,
    calibrate_gain,
    initial_b_guess,
    initial_k_guess,
    largest_gain_within_limits,
)
from nm_gym.baselines.nm_power import DEFAULT_GRID_POINTS, DEFAULT_XATOL, PowerLawPoint, best_power_law
from nm_gym.baselines.search import SearchSettings, run_search
from nm_gym.baselines.time_optimal.policy import run_ramped_plan
from nm_gym.baselines.time_optimal.ramp import DEFAULT_FIT_RTOL, env_ramp_aware_ceiling
from nm_gym.benchmarks import (
    CAP_SIGNIFICANT_DIGITS,
    MATCHED_TORQUE_ID,
    MATCHED_TORQUE_SERVO_ID,
    PATH_FAMILY_ID,
    SERVO_DOCUMENT,
    SERVO_PHYSICS,
    STUDY_CS_RATE_RAD_S,
    WORKSPACE_ID,
    cs1_peak_torque_nm,
    matched_torque_cap_nm,
)
from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError, int_argument
from nm_gym.outputs import (
    atomic_write_text,
    check_output_dir,
    check_output_file,
    provenance,
    refuse_existing,
    write_results,
)
from nm_gym.params import EnvParams
from nm_gym.policies import ConstantSpeed, NaturalMotion, NaturalMotionPower, PhaseModulatedNMPower
from nm_gym.progress import progress_bar
from nm_gym.references import REFERENCES_FORMAT, check_document, load_document
from nm_gym.rollout import EpisodeMetrics, Policy, make_env, rollout
from nm_gym.score import normalized_score
from nm_gym.tasks import WORKSPACE_TASK_SETS, Task, load_task_set

# A run keeps the limits only this far (relative) below every cap and joint speed limit. A
# deterministic episode's peaks move by ~3e-13 relative between machines
# (nm_gym.benchmarks.DETERMINISTIC_RTOL's measurement) and a stored gain, rounded at
# REFERENCES_DIGITS, moves its run by ~1e-12: 1e-9 is 1000x both, and costs no distance one
# could measure (a gain 1e-9 lower).
KEEP_MARGIN = 1e-9
# Significant digits of the documents' floats: a stored gain replays its stored run within
# ~1e-12 relative (below DETERMINISTIC_RTOL), and the ceilings keep the planner's digits.
REFERENCES_DIGITS = 12
# The benchmark each document belongs to.
DOCUMENT_BENCHMARK: dict[str, str] = {
    "matched_torque": MATCHED_TORQUE_ID,
    "validation": PATH_FAMILY_ID,
    "test": PATH_FAMILY_ID,
    SERVO_DOCUMENT: MATCHED_TORQUE_SERVO_ID,
    **{name: WORKSPACE_ID for name in WORKSPACE_TASK_SETS},
}
# The documents the kinematic pipeline writes together (the study's task defines p* for the others).
REFERENCE_SETS: tuple[str, ...] = ("matched_torque", "validation", "test")
# The workspace family's documents (--workspace): their NM-p* takes p* from the study's task's rules, run again.
WORKSPACE_REFERENCE_SETS: tuple[str, ...] = WORKSPACE_TASK_SETS
# --search-budget's bounds: at least one generation; at most ~4 hours of episodes.
MAX_SEARCH_BUDGET = 100_000
CACHE_FORMAT = "nm-gym references cache 1"
DEFAULT_CACHE_NAME = ".references-cache.json"
# Each part's method version, saved with it: a cached part of another version is computed again.
# The rules' version 2: natural motion and its power laws take the start's branch (nm_gym.policies' direction).
PART_VERSIONS: dict[str, int] = {"cs": 1, "nm3": 2, "nm_p_star": 2, "power_law": 2, "search": 2, "ceiling": 1, "ramp_power_law": 1}
# The versions of the documents written before they recorded them (2026-12-18, before ramp_power_law).
UNRECORDED_PART_VERSIONS: dict[str, int] = {"cs": 1, "nm3": 2, "nm_p_star": 2, "power_law": 2, "search": 2, "ceiling": 1}


@dataclass(frozen=True)
class ReferenceSettings:
    """How the references are computed (saved in every document's ``settings``).

    Attributes:
        cs_rate_rad_s: CS's path rate (rad/s), the study's CS-1.
        tolerance: the gain calibrations' relative tolerance (on the peak torque, and on the
            gain where a limit lowers it).
        keep_margin: the relative margin below every cap and speed limit a kept run needs.
        power_law_grid_points: the power-law search's grid of ``p`` (endpoints included).
        power_law_xatol: its bounded Brent's tolerance on ``p``.
        power_law_max_episodes: its budget per task: no new ``p`` once it has run this many
            episodes (a ``p`` costs about 10-25).
        search_budget: the black-box search's episodes (matched-torque task only).
        search_fourier: its Fourier terms of the path phase.
        search_population: its episodes per generation.
        search_initial_std: its first generation's spread (around the task's power law).
        search_seed: its random seed.
        ceiling_fit_iterations: the ceiling's re-plans at most.
        ceiling_fit_rtol: the ceiling's re-plan resolution (its cap scales are ``(1 + rtol)^-j``).
        ramp_floor: ``ramp_power_law``'s ``f`` in (0, 1]: it divides its command by ``max(rho, f)``
            (1/8: the rule reaches its own rate an eighth of the way up the ramp, 3.4 s into a 15 s ramp).
    """

    cs_rate_rad_s: float = STUDY_CS_RATE_RAD_S
    tolerance: float = DEFAULT_TOLERANCE
    keep_margin: float = KEEP_MARGIN
    power_law_grid_points: int = DEFAULT_GRID_POINTS
    power_law_xatol: float = DEFAULT_XATOL
    power_law_max_episodes: int = 400
    search_budget: int = 2000
    search_fourier: int = 4
    search_population: int = 40
    search_initial_std: float = 0.1
    search_seed: int = 0
    ceiling_fit_iterations: int = 8
    ceiling_fit_rtol: float = DEFAULT_FIT_RTOL
    ramp_floor: float = 0.125

    def __post_init__(self) -> None:
        for name in ("cs_rate_rad_s", "tolerance", "keep_margin", "power_law_xatol", "search_initial_std", "ceiling_fit_rtol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise NmGymError(f"{name} must be a positive finite number, got {value!r}")
        for name, low, high in (
            ("power_law_grid_points", 3, 101),
            ("power_law_max_episodes", 1, 100_000),
            ("search_budget", 1, MAX_SEARCH_BUDGET),
            ("search_fourier", 0, 32),
            ("search_population", 2, 10_000),
            ("search_seed", 0, 2**32 - 1),
            ("ceiling_fit_iterations", 0, 50),
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise NmGymError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
        if self.search_budget < self.search_population:
            raise NmGymError(f"search_budget ({self.search_budget}) must be at least one generation ({self.search_population} episodes)")
        if isinstance(self.ramp_floor, bool) or not (isinstance(self.ramp_floor, (int, float)) and 0.0 < self.ramp_floor <= 1.0):
            raise NmGymError(f"ramp_floor must be a number in (0, 1], got {self.ramp_floor!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dataclasses.asdict(self)


# The settings each part's result depends on (besides its method version and, for the parts
# that start from it, p*): a cached part is reused when they are this run's.
PART_SETTINGS: dict[str, tuple[str, ...]] = {
    "cs": ("cs_rate_rad_s",),
    "nm3": ("cs_rate_rad_s", "tolerance", "keep_margin"),
    "nm_p_star": ("cs_rate_rad_s", "tolerance", "keep_margin"),
    "power_law": ("cs_rate_rad_s", "tolerance", "keep_margin", "power_law_grid_points", "power_law_xatol", "power_law_max_episodes"),
    "search": (
        "cs_rate_rad_s", "tolerance", "keep_margin", "power_law_grid_points", "power_law_xatol", "power_law_max_episodes",
        "search_budget", "search_fourier", "search_population", "search_initial_std", "search_seed",
    ),
    "ceiling": ("ceiling_fit_iterations", "ceiling_fit_rtol"),
    "ramp_power_law": (
        "cs_rate_rad_s", "tolerance", "keep_margin", "power_law_grid_points", "power_law_xatol", "power_law_max_episodes", "ramp_floor",
    ),
}
PARTS: tuple[str, ...] = tuple(PART_SETTINGS)
# The parts that depend on p* (nm_p_star is the power law at it; the power law and the search start from it).
P_STAR_PARTS = frozenset({"nm_p_star", "power_law", "search"})


def part_key(part: str, settings: ReferenceSettings, p_star: float | None) -> dict[str, Any]:
    """What a cached ``part`` must have been computed with to be reused: its settings, version and p*."""
    values = settings.to_dict()
    key: dict[str, Any] = {name: values[name] for name in PART_SETTINGS[part]}
    key["version"] = PART_VERSIONS[part]
    if part in P_STAR_PARTS:
        key["p_star"] = p_star
    return key


# -- one task's runs -----------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskRun:
    """One episode in a task's env: its metrics and per-joint peaks (S1 S2 E1 E2 W1 W2)."""

    metrics: EpisodeMetrics
    joint_peak_speeds_rad_s: tuple[float, ...]
    joint_peak_torques_nm: tuple[float, ...]


def run_episode(env: gym.Env, policy: Policy) -> TaskRun:
    """One deterministic episode of ``policy`` in ``env`` with its per-joint peaks."""
    metrics = rollout(env, policy).metrics
    peaks = cast(PA10CircleTrackingEnv, env.unwrapped).tracker.metrics
    return TaskRun(metrics, tuple(peaks.joint_peak_speeds_rad_s), tuple(peaks.joint_peak_torques_nm))


@dataclass(frozen=True)
class TaskLimits:
    """What a kept run stays under in a task's env.

    Attributes:
        torque_nm: per-joint torque limits (6,) (N m): the cap, or a lower PA-10 limit.
        speed_rad_s: per-joint speed limits (6,) (rad/s), or ``None`` (off).
        margin: the relative margin a kept run keeps below each (:data:`KEEP_MARGIN`).
    """

    torque_nm: tuple[float, ...]
    speed_rad_s: tuple[float, ...] | None
    margin: float

    @classmethod
    def of(cls, params: EnvParams, margin: float) -> TaskLimits:
        """The limits of the env ``params`` describe (its torque limits must be on)."""
        torque = params.joint_torque_limits_nm
        if torque is None:
            raise NmGymError("a task's env has its torque cap on; got joint_torque_limits=None")
        speed = params.joint_speed_limits_rad_s
        return cls(tuple(torque.tolist()), None if speed is None else tuple(speed.tolist()), float(margin))

    def crossed(self, run: TaskRun) -> str | None:
        """The limit ``run`` did not keep: the first limit flag of its episode, or a peak within the margin of its limit (named as that limit's flag); ``None`` if it kept them all."""
        for flag in LIMIT_FLAGS:
            if getattr(run.metrics, flag):
                return flag
        if not run.metrics.completed:
            return "truncated"
        if _over(run.joint_peak_torques_nm, self.torque_nm, self.margin):
            return "joint_torque_limit"
        if self.speed_rad_s is not None and _over(run.joint_peak_speeds_rad_s, self.speed_rad_s, self.margin):
            return "joint_speed_limit"
        return None

    def keeps(self, run: TaskRun) -> bool:
        """``run`` ran its whole duration and kept every limit with the margin."""
        return self.crossed(run) is None


def _over(peaks: Sequence[float], limits: Sequence[float], margin: float) -> bool:
    return any(peak > limit * (1.0 - margin) for peak, limit in zip(peaks, limits, strict=True))


@dataclass(frozen=True)
class GainUnderLimits:
    """Result of :func:`gain_under_limits`.

    Attributes:
        k: the gain (the policy's ``b`` or ``k``), or ``None`` (no gain found: ``reason``).
        run: its episode in the task's env (``None`` without a gain).
        limited_by: ``"cap"`` (the calibration to the cap set ``k``) or the flag of the limit
            that lowered it.
        n_episodes: episodes run.
        reason: why there is no gain.
    """

    k: float | None
    run: TaskRun | None
    limited_by: str | None
    n_episodes: int
    reason: str | None = None


def _speed_scaled_k(k: float, joint_peak_speeds_rad_s: Sequence[float], limits_rad_s: Sequence[float] | None) -> float:
    """``k / max_i(peak_i / limit_i)``: the gain at which joint speeds linear in ``k`` just reach their limits.

    ``k`` itself when no joint passes its limit (or the speed limits are off).
    """
    if limits_rad_s is None:
        return k
    worst = max(peak / limit for peak, limit in zip(joint_peak_speeds_rad_s, limits_rad_s, strict=True))
    return k / worst if worst > 1.0 else k


def gain_under_limits(
    policy_of: Callable[[gym.Env, float], Policy],
    free_env: gym.Env,
    task_env: gym.Env,
    limits: TaskLimits,
    cap_nm: float,
    k_guess: float,
    tolerance: float,
) -> GainUnderLimits:
    """The largest gain of a one-gain rule whose run in the task's env keeps the cap and every limit.

    The rule's every rate scales with its gain (NM's ``b``, NM-p's ``k`` at a fixed ``p``), so
    its peaks grow with it. First a probe at ``k_guess`` in ``free_env`` (the task's env with
    the joint speed and torque limits off): with gravity and friction off every torque term
    is quadratic in the path rate but for the ramps' share, so ``k sqrt(target / peak)``
    lands within a fraction of a per cent of the gain whose peak torque is ``target = cap /
    (1 + tolerance)``; :func:`~nm_gym.baselines.calibrate.calibrate_gain` then finds it
    (``k_cap``) within ``tolerance``. If ``k_cap``'s run in ``task_env`` keeps every limit
    (:meth:`TaskLimits.keeps`) it is the gain (``limited_by = "cap"``); otherwise
    :func:`~nm_gym.baselines.calibrate.largest_gain_within_limits` finds the largest gain
    below it that does, to ``tolerance``, from a first guess that scales ``k_cap`` by the
    worst joint's peak speed over its limit in ``k_cap``'s free run.

    Args:
        policy_of: the rule at a gain, in an env (``NaturalMotion.from_env``, ...).
        free_env: the task's env with the joint speed and torque limits off.
        task_env: the task's own env.
        limits: ``task_env``'s limits.
        cap_nm: the task's torque cap (N m).
        k_guess: a first gain (> 0).
        tolerance: the calibrations' relative tolerance.
    """
    target = cap_nm / (1.0 + tolerance)
    n = 0

    def in_task_env(k: float) -> TaskRun:
        nonlocal n
        n += 1
        return run_episode(task_env, policy_of(task_env, k))

    try:
        probe = rollout(free_env, policy_of(free_env, k_guess)).metrics
        n += 1
        peak = probe.peak_joint_torque_nm
        k_first = k_guess * math.sqrt(target / peak) if probe.completed and math.isfinite(peak) and peak > 0.0 else k_guess
        cal = calibrate_gain(
            free_env, lambda k: policy_of(free_env, k), "peak-torque", target, gain_guess=k_first, tolerance=tolerance, gain_name="k"
        )
        n += cal.n_runs
        k_cap = cal.b
        at_cap = in_task_env(k_cap)
        crossed = limits.crossed(at_cap)
        if crossed is None:
            return GainUnderLimits(k_cap, at_cap, "cap", n)
        free = run_episode(free_env, policy_of(free_env, k_cap))
        n += 1
        guess = _speed_scaled_k(k_cap, free.joint_peak_speeds_rad_s, limits.speed_rad_s)
        search = largest_gain_within_limits(in_task_env, limits.keeps, k_cap, at_cap, guess, tolerance=tolerance)
    except CalibrationError as exc:
        return GainUnderLimits(None, None, None, n, f"{type(exc).__name__}: {exc}")
    return GainUnderLimits(search.k, search.result, limits.crossed(search.limit_result) or crossed, n)


class TaskEnvs:
    """A task's own env, the same with its joint speed and torque limits off, and its limits."""

    def __init__(self, task: Task, settings: ReferenceSettings) -> None:
        self.task = task
        self.settings = settings
        self.params = EnvParams.from_kwargs(task.env_kwargs())
        self.limits = TaskLimits.of(self.params, settings.keep_margin)
        self.task_env = make_env(self.params)
        self.free_env = make_env(self.params.replace(joint_speed_limits=None, joint_torque_limits=None))

    def close(self) -> None:
        self.task_env.close()
        self.free_env.close()

    def __enter__(self) -> TaskEnvs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def gain(self, policy_of: Callable[[gym.Env, float], Policy], k_guess: float) -> GainUnderLimits:
        """:func:`gain_under_limits` of a rule in this task."""
        return gain_under_limits(
            policy_of, self.free_env, self.task_env, self.limits, self.task.torque_cap_nm, k_guess, self.settings.tolerance
        )

    def nm3(self) -> GainUnderLimits:
        """NM with ``b`` under the task's cap and limits (first guess: NM starting at CS's rate)."""
        guess = initial_b_guess(self.free_env, self.settings.cs_rate_rad_s)
        return self.gain(lambda env, b: NaturalMotion.from_env(env, b), guess)

    def nm_power(self, p: float, k_guess: float | None = None, ramp_floor: float = 0.0) -> GainUnderLimits:
        """NM-p at ``p`` (``ramp_floor``: its ramp divided out) with its gain under the task's cap and limits (first guess: NM-p starting at CS's rate)."""
        guess = initial_k_guess(self.free_env, self.settings.cs_rate_rad_s, p) if k_guess is None else k_guess
        return self.gain(lambda env, k: NaturalMotionPower.from_env(env, k, p, ramp_floor=ramp_floor), guess)


def _run_entry(run: TaskRun) -> dict[str, Any]:
    m = run.metrics
    return {"distance_m": m.distance_m, "peak_joint_torque_nm": m.peak_joint_torque_nm, "kept_limits": m.completed}


def _gain_entry(gain: GainUnderLimits, gain_name: str, **fixed: float) -> dict[str, Any]:
    """A calibrated rule's part: its fixed numbers (NM-p's ``p``), its gain under ``gain_name``, its run."""
    if gain.run is None or gain.k is None:
        return {"entry": None, "note": gain.reason}
    return {"entry": {**fixed, gain_name: gain.k, **_run_entry(gain.run), "limited_by": gain.limited_by}}


def cs_part(envs: TaskEnvs) -> dict[str, Any]:
    """CS at the study's rate in the task's env (the rate is not calibrated: the run keeps the limits or not)."""
    rate = envs.settings.cs_rate_rad_s
    run = run_episode(envs.task_env, ConstantSpeed.from_env(envs.task_env, rate))
    return {"entry": {"rate_rad_s": rate, **_run_entry(run)}}


def _point(gain: GainUnderLimits) -> PowerLawPoint:
    if gain.k is None or gain.run is None:
        return PowerLawPoint(None, None, gain.n_episodes, {"reason": gain.reason})
    return PowerLawPoint(gain.k, gain.run.metrics, gain.n_episodes, {"gain": gain})


def power_law_search(
    envs: TaskEnvs, known: Mapping[float, GainUnderLimits], ramp_floor: float = 0.0
) -> tuple[float, GainUnderLimits | None, int, dict[str, Any]]:
    """The task's power law: ``p`` and ``k`` tuned under its cap and limits (:func:`best_power_law`).

    Each ``p``'s ``k`` starts from the nearest ``p`` evaluated so far, rescaled to the same
    start rate. ``known``: points already run (NM-3 at ``p = 0``, NM-p* at ``p*``), of the same
    rule. ``ramp_floor`` > 0: the power law with its ramp divided out (``ramp_power_law``).

    Returns:
        ``(p, its gain or None, episodes run, the search's record)``.
    """
    s = envs.settings
    done: dict[float, GainUnderLimits] = {p: g for p, g in known.items() if g.k is not None}

    def evaluate(p: float) -> PowerLawPoint:
        guess = None
        if done:
            near = min(done, key=lambda q: abs(q - p))
            k_near = cast(float, done[near].k)
            guess = initial_k_guess(envs.free_env, s.cs_rate_rad_s, p) * k_near / initial_k_guess(envs.free_env, s.cs_rate_rad_s, near)
        gain = envs.nm_power(p, guess, ramp_floor)
        if gain.k is not None:
            done[p] = gain
        return _point(gain)

    search = best_power_law(
        evaluate,
        grid_points=s.power_law_grid_points,
        xatol=s.power_law_xatol,
        max_episodes=s.power_law_max_episodes,
        known={p: _point(g) for p, g in known.items()},
    )
    record = {
        "tried": [{"p": p, "k": pt.k, "distance_m": None if pt.metrics is None else pt.distance_m} for p, pt in sorted(search.tried.items())],
        "budget_spent": search.budget_spent,
    }
    best = search.best.info.get("gain") if search.best.metrics is not None else None
    return search.p, best, search.n_episodes, record


def rules_part(envs: TaskEnvs, p_star: float | None, is_study: bool) -> dict[str, dict[str, Any]]:
    """``cs``, ``nm3``, ``nm_p_star`` and ``power_law`` of one task.

    ``p_star`` is the study's task's tuned ``p`` (``None``: it has none). On the study's task
    itself (``is_study``) its power law defines p*, and its NM-p* is its power law.
    """
    out: dict[str, dict[str, Any]] = {"cs": cs_part(envs)}
    nm3 = envs.nm3()
    out["nm3"] = _gain_entry(nm3, "b")
    known = {0.0: nm3}
    star: GainUnderLimits | None = None
    if not is_study and p_star is None:
        out["nm_p_star"] = {"entry": None, "note": "the study's task has no power law, so no p*"}
    elif not is_study and p_star is not None:
        star = envs.nm_power(p_star)
        known[p_star] = star
        out["nm_p_star"] = _gain_entry(star, "k", p=p_star)
    p, best, n, record = power_law_search(envs, known)
    episodes = n + nm3.n_episodes + (0 if star is None else star.n_episodes)
    if best is None or best.run is None:
        out["power_law"] = {"entry": None, "note": "no p has a gain that keeps the task's limits", "record": record}
    else:
        out["power_law"] = {"entry": {"p": p, "k": best.k, **_run_entry(best.run), "limited_by": best.limited_by, "episodes": episodes}, "record": record}
    if is_study:  # NM-p* is its power law
        entry = out["power_law"]["entry"]
        out["nm_p_star"] = {"entry": None if entry is None else {k: v for k, v in entry.items() if k != "episodes"}}
    return out


def ramp_power_law_part(envs: TaskEnvs) -> dict[str, Any]:
    """``ramp_power_law`` of one task: the power law with its ramp divided out, ``p`` and ``k`` tuned from scratch."""
    floor = envs.settings.ramp_floor
    p, best, n, record = power_law_search(envs, {}, ramp_floor=floor)
    if best is None or best.run is None:
        return {"entry": None, "note": "no p has a gain that keeps the task's limits", "record": record}
    entry = {"p": p, "k": best.k, "ramp_floor": floor, **_run_entry(best.run), "limited_by": best.limited_by, "episodes": n}
    return {"entry": entry, "record": record}


def search_part(task: Task, settings: ReferenceSettings, power_law: Mapping[str, Any]) -> dict[str, Any]:
    """The CEM search warm-started at the task's power law, in the task's env; its best replayed there."""
    search = SearchSettings(
        budget=settings.search_budget,
        seed=settings.search_seed,
        n_fourier=settings.search_fourier,
        population=settings.search_population,
        initial_std=settings.search_initial_std,
        initial_k=float(power_law["k"]),
        initial_p=float(power_law["p"]),
        cap_nm=task.torque_cap_nm,
        env_kwargs=task.env_kwargs(),
    )
    result = run_search(search, progress=False)
    if result.best_theta is None:
        return {"entry": None, "note": f"no feasible episode in {result.n_episodes} episodes"}
    best = result.to_dict()["best"]
    with TaskEnvs(task, settings) as envs:
        run = run_episode(envs.task_env, PhaseModulatedNMPower.from_env(envs.task_env, best["k"], best["p"], best["a"], best["b"]))
        crossed = envs.limits.crossed(run)
    entry = {"k": best["k"], "p": best["p"], "a": best["a"], "b": best["b"], **_run_entry(run), "episodes": result.n_episodes}
    out: dict[str, Any] = {"entry": entry}
    if crossed is not None:
        out["note"] = f"the search's best run is within the margin of (or over) {crossed}"
    return out


# What a physics-mode task's ceiling is.
SERVO_CEILING_NOTE = (
    "ramp-aware time-optimal plan (toppra) of the kinematic model with the plant's motor inertias, without gravity "
    "(the cap bounds the torque less gravity), under the cap and the PA-10's joint speed limits scaled by the re-plan "
    "loop until its run in the servo mode keeps them, replayed in the task's env: the planner holds neither the plant's "
    "viscous friction (linear in qdot*) nor the servos' lag, so this is a fitted plan, not a bound"
)


def ceiling_part(task: Task, settings: ReferenceSettings) -> dict[str, Any]:
    """The ramp-aware time-optimal ceiling under the task's cap and speed limits, run in the task's env.

    Re-planned under scaled caps until its run (joint limits off, peaks measured) keeps every
    cap with no excess, then replayed in the task's own env (terminate mode): that replay's
    distance is the ceiling. ``None`` with the reason where the planner fails or no re-plan
    keeps the caps.
    """
    params = EnvParams.from_kwargs(task.env_kwargs())
    try:
        _, result = env_ramp_aware_ceiling(
            params, fit_iterations=settings.ceiling_fit_iterations, fit_rtol=settings.ceiling_fit_rtol, keep_excess=0.0
        )
    except NmGymError as exc:
        return {"entry": None, "note": f"the planner failed: {type(exc).__name__}: {exc}"}
    plan, fair = result.fair
    if not result.fair_keeps_caps:
        return {"entry": None, "note": f"no re-plan in {result.fit_tries} kept the caps (excess {result.excess_of(fair)!r})"}
    replay = run_ramped_plan(plan, params)
    kept = not any(bool(replay.get(flag, False)) for flag in LIMIT_FLAGS)
    if not kept:
        flags = [flag for flag in LIMIT_FLAGS if replay.get(flag)]
        return {"entry": None, "note": f"the fitted plan's run in the task's env ended on {flags}"}
    return {
        "entry": {
            "distance_m": float(replay["distance_m"]),
            "planned_distance_m": plan.distance_m,
            "peak_joint_torque_nm": float(replay["peak_joint_torque_nm"]),
            "peak_joint_speed_rad_s": float(replay["peak_joint_speed_rad_s"]),
            "cap_scale": result.fitted_torque_scale,
            "fit_tries": result.fit_tries,
            "kept_limits": kept,
        }
    }


# -- jobs ----------------------------------------------------------------------------------------
# The parts of a "rules" job (the study task's define p*).
RULES_PARTS: tuple[str, ...] = ("cs", "nm3", "nm_p_star", "power_law")


@dataclass(frozen=True)
class Job:
    """One unit of work: ``kind`` ``"rules"``, ``"ramp"``, ``"search"`` or ``"ceiling"`` of a task.

    ``is_study``: the task is the study's (its rules define p*); ``name`` labels the progress bar.
    """

    kind: str
    task: Task
    name: str
    is_study: bool = False

    @property
    def parts(self) -> tuple[str, ...]:
        return {
            "rules": RULES_PARTS,
            "ramp": ("ramp_power_law",),
            "search": ("search",),
            "ceiling": ("ceiling",),
        }[self.kind]


def run_job(job: Job, settings: ReferenceSettings, p_star: float | None, power_law: Mapping[str, Any] | None) -> dict[str, dict[str, Any]]:
    """Run ``job`` (in this process or a worker): its parts' results, ``part -> {"entry", "note"?, ...}``."""
    if job.kind == "ceiling":
        return {"ceiling": ceiling_part(job.task, settings)}
    if job.kind == "search":
        if power_law is None:
            return {"search": {"entry": None, "note": "the task has no power law to start from"}}
        return {"search": search_part(job.task, settings, power_law)}
    if job.kind == "ramp":
        with TaskEnvs(job.task, settings) as envs:
            return {"ramp_power_law": ramp_power_law_part(envs)}
    with TaskEnvs(job.task, settings) as envs:
        return rules_part(envs, p_star, job.is_study)


# -- the cache -----------------------------------------------------------------------------------
class PartCache:
    """Parts computed so far, per task key, each with what it was computed with (:func:`part_key`).

    Written atomically after every job; a missing or unreadable file is an empty cache.
    """

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.parts: dict[str, dict[str, dict[str, Any]]] = {}
        if path is not None and path.is_file():
            try:
                doc = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError):
                doc = None
            if isinstance(doc, dict) and doc.get("format") == CACHE_FORMAT and isinstance(doc.get("parts"), dict):
                self.parts = doc["parts"]

    def get(self, task: Task, part: str, key: Mapping[str, Any]) -> dict[str, Any] | None:
        """The cached result of ``part`` of ``task`` if it was computed with ``key``."""
        cached = self.parts.get(task.key(), {}).get(part)
        if isinstance(cached, dict) and cached.get("key") == dict(key) and isinstance(cached.get("result"), dict):
            return cached["result"]
        return None

    def put(self, task: Task, part: str, key: Mapping[str, Any], result: Mapping[str, Any]) -> None:
        self.parts.setdefault(task.key(), {})[part] = {"key": dict(key), "result": dict(result)}

    def save(self) -> None:
        if self.path is not None:
            atomic_write_text(self.path, json.dumps({"format": CACHE_FORMAT, "parts": self.parts}) + "\n")


def reuse_documents(cache: PartCache, out: Path, names: Sequence[str], settings: ReferenceSettings) -> int:
    """Put into ``cache`` every part the documents ``names`` in ``out`` hold that this run would compute alike; the parts put.

    A part is taken when the document's settings hold this run's values of the part's
    :data:`PART_SETTINGS` and its method version (``settings["part_versions"]``, else
    :data:`UNRECORDED_PART_VERSIONS`) is :data:`PART_VERSIONS`'. A missing document is skipped;
    a malformed one is refused (:func:`nm_gym.references.check_document`). The parts that start
    from p* are keyed by the document's p*, the study task's own rules (``matched_torque``) by
    none, as :func:`compute_parts` looks them up; an entry is put as ``{"entry", "note"}``, what
    :func:`task_entry` writes back.
    """
    ours = settings.to_dict()
    put = 0
    for name in names:
        path = out / f"{name}.json"
        if not path.is_file():
            continue
        try:
            doc = check_document(json.loads(path.read_text()), str(path))
        except (OSError, json.JSONDecodeError) as exc:
            raise NmGymError(f"--reuse: {path} cannot be read: {exc}") from exc
        theirs = doc.get("settings", {})
        versions = theirs.get("part_versions", UNRECORDED_PART_VERSIONS)
        # compute_parts looks up the study task's rules before p* is known (they define it), every other part after.
        study_rules = name == "matched_torque"
        same = [
            part
            for part in PARTS
            if versions.get(part) == PART_VERSIONS[part] and all(theirs.get(k) == ours[k] for k in PART_SETTINGS[part])
        ]
        for entry in doc["tasks"]:
            task = Task.from_dict(entry["task"])
            if task.key() != entry["key"]:
                raise NmGymError(f"--reuse: {path} has an entry whose key is not its task's: {entry['key']!r}")
            notes = entry.get("notes", {})
            for part in same:
                if part not in entry:
                    continue
                result = {"entry": entry[part], **({"note": notes[part]} if part in notes else {})}
                p_star = None if study_rules and part in RULES_PARTS else theirs.get("p_star")
                cache.put(task, part, part_key(part, settings, p_star), result)
                put += 1
    return put


# -- the documents -------------------------------------------------------------------------------
@dataclass(frozen=True)
class TaskSets:
    """The tasks of each document: the matched-torque task (always: its rules define p*) and the held-out sets.

    ``written``: the documents to write (``"matched_torque"`` among them or not: a workspace run
    takes only the study task's p*).
    """

    cs1_peak_torque_nm: float
    tasks: dict[str, tuple[Task, ...]]
    written: tuple[str, ...] = REFERENCE_SETS

    @classmethod
    def benchmark(cls, sets: Sequence[str] = REFERENCE_SETS) -> TaskSets:
        """The documents ``sets``' tasks: CS-1's peak measured here (one episode), the study's task and the held-out sets loaded."""
        peak = cs1_peak_torque_nm()
        tasks: dict[str, tuple[Task, ...]] = {"matched_torque": (Task(torque_cap_nm=matched_torque_cap_nm(peak)),)}
        tasks.update({name: tuple(load_task_set(name)) for name in sets if name != "matched_torque"})
        return cls(peak, tasks, tuple(sets))

    @property
    def study_task(self) -> Task:
        return self.tasks["matched_torque"][0]


def compute_parts(
    task_sets: TaskSets,
    settings: ReferenceSettings,
    cache: PartCache,
    *,
    jobs: int = 1,
    progress: bool = True,
) -> dict[str, dict[str, dict[str, Any]]]:
    """Every part of every task (task key -> part -> result), from the cache where it holds them.

    The study's task's rules come first (its power law's ``p`` is p*, which the other tasks'
    NM-p* and power laws start from), then its search and every other task's rules, and the
    ceilings (long and independent) last; with ``jobs > 1`` in that many worker processes.
    """
    study = task_sets.study_task
    written = task_sets.written
    with_study = "matched_torque" in written  # else the study's rules run for p* only
    unique = list({t.key(): t for name in written for t in task_sets.tasks[name]}.values())
    results: dict[str, dict[str, dict[str, Any]]] = {t.key(): {} for t in [study, *unique]}
    state: dict[str, Any] = {"study_done": False, "p_star": None, "power_law": None}
    names = {t.key(): f"{name} {i}" for name in task_sets.tasks for i, t in enumerate(task_sets.tasks[name])}

    def cached(job: Job) -> dict[str, dict[str, Any]] | None:
        out = {}
        for part in job.parts:
            hit = cache.get(job.task, part, part_key(part, settings, state["p_star"]))
            if hit is None:
                return None
            out[part] = hit
        return out

    def record(job: Job, parts: Mapping[str, dict[str, Any]], store: bool) -> None:
        results[job.task.key()].update(parts)
        if store:
            for part, result in parts.items():
                cache.put(job.task, part, part_key(part, settings, state["p_star"]), result)
            cache.save()
        if job.kind == "rules" and job.is_study:
            entry = parts["power_law"]["entry"]
            state.update(study_done=True, power_law=entry, p_star=None if entry is None else float(entry["p"]))

    study_rules = Job("rules", study, f"{names[study.key()]} rules", is_study=True)
    waiting = [Job("search", study, f"{names[study.key()]} search")] if with_study else []  # these need p* first
    waiting += [Job("rules", t, f"{names[t.key()]} rules") for t in unique if t != study]
    ramps = [Job("ramp", t, f"{names[t.key()]} ramp power law") for t in unique]
    ceilings = [Job("ceiling", t, f"{names[t.key()]} ceiling") for t in unique]
    pending: list[Job] = []
    with progress_bar(total=1 + len(waiting) + len(ramps) + len(ceilings), desc="references", unit="job", enabled=progress) as bar:

        def take(new: list[Job]) -> None:
            for job in new:
                hit = cached(job)
                if hit is None:
                    pending.append(job)
                else:
                    record(job, hit, store=False)
                    bar.update(1)

        def release() -> None:
            if state["study_done"] and waiting:
                ready = list(waiting)
                waiting.clear()
                before = [j for j in pending if j.kind != "ceiling"]
                after = [j for j in pending if j.kind == "ceiling"]
                pending[:] = before
                take(ready)
                pending.extend(after)

        def finish(job: Job, parts: Mapping[str, dict[str, Any]]) -> None:
            record(job, parts, store=True)
            bar.set_postfix_str(job.name)
            bar.update(1)
            release()

        take([study_rules, *ramps, *ceilings])
        release()
        if jobs <= 1:
            while pending:
                job = pending.pop(0)
                finish(job, run_job(job, settings, state["p_star"], state["power_law"]))
        else:
            context = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
                running: dict[Future[dict[str, dict[str, Any]]], Job] = {}
                try:
                    while pending or running:
                        while pending and len(running) < jobs:
                            # The search and the other rules wait for p*: hold them until the study's rules are done.
                            job = pending.pop(0)
                            running[pool.submit(run_job, job, settings, state["p_star"], state["power_law"])] = job
                        done, _ = wait(running, return_when=FIRST_COMPLETED)
                        for future in done:
                            finish(running.pop(future), future.result())
                except BaseException:
                    pool.shutdown(wait=False, cancel_futures=True)
                    raise
    missing = [j.name for j in waiting]
    if missing:
        raise NmGymError(f"not computed: {missing}")  # never: the study's rules release them
    return results


def task_entry(task: Task, parts: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """A task's entry in the format of :mod:`nm_gym.references` (``notes`` says why a run is ``null``)."""
    entry: dict[str, Any] = {"task": task.to_dict(), "key": task.key()}
    notes = {}
    for part in PARTS:
        result = parts.get(part)
        if result is None:  # the family's tasks have no search
            entry[part] = None
            continue
        entry[part] = result["entry"]
        if result.get("note"):
            notes[part] = result["note"]
    if notes:
        entry["notes"] = notes
    return entry


def task_score(entry: Mapping[str, Any], rule: str) -> float | None:
    """The normalised score of an entry's ``rule`` (:func:`nm_gym.score.normalized_score`), or ``None`` (no ceiling or no run)."""
    ceiling, run = entry.get("ceiling"), entry.get(rule)
    if ceiling is None or run is None:
        return None
    return normalized_score(float(run["distance_m"]), float(ceiling["distance_m"]), bool(run["kept_limits"]))


SUMMARY_RULES: tuple[str, ...] = ("cs", "nm3", "nm_p_star", "power_law", "ramp_power_law", "search")


def summary(entries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The tasks with a ceiling; per rule its runs, those that kept the limits and its mean score over
    the tasks with a ceiling (a rule without a run there scores 0); the median distance ratios to NM-3
    over the tasks where both ran and kept the limits."""
    scored = [e for e in entries if e.get("ceiling") is not None]
    out: dict[str, Any] = {"n_tasks": len(entries), "n_with_ceiling": len(scored), "rules": {}}
    for rule in SUMMARY_RULES:
        present = [e[rule] for e in entries if e.get(rule) is not None]
        if not present:
            continue
        scores = [task_score(e, rule) or 0.0 for e in scored]
        out["rules"][rule] = {
            "n_runs": len(present),
            "n_kept_limits": sum(bool(r["kept_limits"]) for r in present),
            "mean_score": statistics.fmean(scores) if scores else None,
        }
    ratios: dict[str, float] = {}
    for rule in ("cs", "nm_p_star", "power_law", "ramp_power_law", "search", "ceiling"):
        values = []
        for e in entries:
            run, nm3 = e.get(rule), e.get("nm3")
            if run is None or nm3 is None or not nm3["kept_limits"] or not run.get("kept_limits", True):
                continue
            values.append(float(run["distance_m"]) / float(nm3["distance_m"]))
        if values:
            ratios[f"{rule}/nm3"] = statistics.median(values)
    out["median_distance_over_nm3"] = ratios
    return out


def build_documents(
    task_sets: TaskSets, settings: ReferenceSettings, parts: Mapping[str, Mapping[str, Mapping[str, Any]]], command: str
) -> dict[str, dict[str, Any]]:
    """The three documents (name -> document), checked against :func:`nm_gym.references.check_document`."""
    study = parts[task_sets.study_task.key()]
    p_star_entry = study.get("power_law", {}).get("entry")
    common = {
        **settings.to_dict(),
        "p_star": None if p_star_entry is None else p_star_entry["p"],
        "runs": "one deterministic episode per rule in the task's own env (Task.env_kwargs(): the cap on every joint, the PA-10's joint speed and position limits, terminate mode)",
        "calibration": "gain calibrated with the joint speed and torque limits off to a peak torque of cap / (1 + tolerance), then lowered to the largest gain whose task-env run keeps every limit with keep_margin, to tolerance",
        "power_law": f"grid of {settings.power_law_grid_points} p then bounded Brent (xatol {settings.power_law_xatol}), each p's k calibrated as above, seeded with NM-3 and NM-p*; at most {settings.power_law_max_episodes} episodes per task",
        "ceiling": "ramp-aware time-optimal plan (toppra) under the cap, the PA-10's joint speed limits and the ramps, re-planned under caps scaled by (1 + ceiling_fit_rtol)^-j until its run keeps them, replayed in the task's env",
        "ramp_power_law": f"the power law with the ramp divided out of its command (qdot* = k sgn(det J) |det J|^(1-p) / max(rho, {settings.ramp_floor})), p and k tuned as power_law's from no known point, at most {settings.power_law_max_episodes} episodes per task",
        "part_versions": dict(PART_VERSIONS),
    }
    docs: dict[str, dict[str, Any]] = {}
    for name in task_sets.written:
        entries = [task_entry(t, parts[t.key()]) for t in task_sets.tasks[name]]
        doc_settings = dict(common)
        if name == "matched_torque":
            doc_settings.update(
                cs1_peak_torque_nm=task_sets.cs1_peak_torque_nm,
                cap_rounding=f"CS-1's peak torque rounded up at {CAP_SIGNIFICANT_DIGITS} significant digits (nm_gym.benchmarks.matched_torque_cap_nm)",
                search=f"CEM over PhaseModulatedNMPower warm-started at the task's power law, {settings.search_fourier} Fourier terms, {settings.search_budget} episodes, in the task's env",
            )
        else:
            doc_settings["search"] = "null: the black-box search runs on the matched-torque task only (about 5 minutes per task)"
        docs[name] = make_document(name, command, doc_settings, entries)
    return docs


def make_document(name: str, command: str, settings: Mapping[str, Any], entries: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """A references document of its entries (JSON-ready), checked against :func:`nm_gym.references.check_document`."""
    doc = {
        "format": REFERENCES_FORMAT,
        "name": name,
        "benchmark": DOCUMENT_BENCHMARK[name],
        "command": command,
        "provenance": provenance(),
        "settings": dict(settings),
        "summary": summary(entries),
        "tasks": list(entries),
    }
    return check_document(json.loads(json.dumps(doc)), f"the {name} document")


def format_summary(docs: Mapping[str, Mapping[str, Any]]) -> str:
    """A few lines per document: the median ratios to NM-3 and each rule's kept runs and mean score."""
    lines = []
    for name, doc in docs.items():
        s = doc["summary"]
        ratios = ", ".join(f"{k} {v:.3f}" for k, v in s["median_distance_over_nm3"].items())
        lines.append(f"{name} ({s['n_tasks']} task(s), {s['n_with_ceiling']} with a ceiling): median distance over NM-3: {ratios}")
        for rule, r in s["rules"].items():
            score = "-" if r["mean_score"] is None else f"{r['mean_score']:.3f}"
            lines.append(f"  {rule:<10} kept the limits in {r['n_kept_limits']}/{r['n_runs']}, mean score {score}")
        notes = [(i, part, note) for i, e in enumerate(doc["tasks"]) for part, note in e.get("notes", {}).items()]
        for i, part, note in notes:
            lines.append(f"  task {i} {part}: {note}")
    return "\n".join(lines)


# -- the servo benchmark's document -------------------------------------------------------------
def servo_task() -> tuple[Task, float]:
    """``nm_gym/PA10MatchedTorqueServo-v1``'s task and CS-1's unrounded peak gravity-removed torque there (N m).

    CS-1 (the study's rate) in the servo mode with the limits off, its peak torque less gravity
    over every physics sample (:data:`nm_gym.benchmarks.SERVO_PHYSICS`), rounded up as the
    kinematic cap is.
    """
    peak = cs1_peak_torque_nm(dict(SERVO_PHYSICS))
    return Task(torque_cap_nm=matched_torque_cap_nm(peak), **SERVO_PHYSICS), peak


def servo_document(settings: ReferenceSettings, command: str, *, progress: bool = True) -> dict[str, Any]:
    """The :data:`~nm_gym.benchmarks.SERVO_DOCUMENT` document: the servo task's rules, search and (no) ceiling.

    NM-p* keeps the kinematic study task's p* (the shipped ``matched_torque`` document's);
    the power law, NM-3 and the search are tuned in the servo mode, as the kinematic
    pipeline tunes them in the kinematic one.
    """
    p_star = float(load_document("matched_torque")["settings"]["p_star"])
    task, peak = servo_task()
    with progress_bar(total=3, desc="servo references", unit="part", enabled=progress) as bar:
        with TaskEnvs(task, settings) as envs:
            parts = rules_part(envs, p_star, is_study=False)
        bar.update(1)
        power_law = parts["power_law"]["entry"]
        parts["search"] = (
            search_part(task, settings, power_law)
            if power_law is not None
            else {"entry": None, "note": "the task has no power law to start from"}
        )
        bar.update(1)
        parts["ceiling"] = ceiling_part(task, settings)
        bar.update(1)
    entries = [task_entry(task, parts)]
    doc_settings = {
        **settings.to_dict(),
        "p_star": p_star,
        "physics": dict(SERVO_PHYSICS),
        "runs": "one deterministic episode per rule in the task's own env (Task.env_kwargs(): the servo mode, the cap on every joint's gravity-removed torque, the PA-10's joint speed and position limits, terminate mode)",
        "calibration": "as the kinematic documents' (gain calibrated with the limits off to cap / (1 + tolerance), then lowered until the task-env run keeps every limit with keep_margin)",
        "power_law": f"grid of {settings.power_law_grid_points} p then bounded Brent (xatol {settings.power_law_xatol}), seeded with NM-3 and NM-p* (the kinematic study task's p*); at most {settings.power_law_max_episodes} episodes",
        "ceiling": SERVO_CEILING_NOTE,
        "cs1_peak_torque_nm": peak,
        "cap_rounding": f"CS-1's peak gravity-removed torque in the servo mode rounded up at {CAP_SIGNIFICANT_DIGITS} significant digits (nm_gym.benchmarks.matched_torque_cap_nm)",
        "search": f"CEM over PhaseModulatedNMPower warm-started at the task's power law, {settings.search_fourier} Fourier terms, {settings.search_budget} episodes, in the task's env",
    }
    return make_document(SERVO_DOCUMENT, command, doc_settings, entries)


# -- the command line ----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    d = ReferenceSettings()
    cpus = os.cpu_count() or 1
    parser = argparse.ArgumentParser(
        prog="nm-gym references",
        description="Write the benchmark's reference documents (matched_torque.json, validation.json, test.json) into --out.",
    )
    parser.add_argument("--out", required=True, help="output directory (e.g. nm_gym/references; checked before any run)")
    parser.add_argument("--force", action="store_true", help="replace existing documents in --out")
    parser.add_argument(
        "--cache",
        default=None,
        help=f"resume cache of the computed parts (default: OUT/{DEFAULT_CACHE_NAME}, deleted once the documents are written; a named one is kept)",
    )
    parser.add_argument("--jobs", type=int_argument("--jobs", 1, cpus), default=1, help=f"worker processes (1 to {cpus}, default 1)")
    parser.add_argument(
        "--search-budget",
        type=int_argument("--search-budget", d.search_population, MAX_SEARCH_BUDGET),
        default=d.search_budget,
        help=f"the matched-torque task's black-box search's episodes ({d.search_population} to {MAX_SEARCH_BUDGET}, default {d.search_budget}: about 5 minutes)",
    )
    parser.add_argument(
        "--servo",
        action="store_true",
        help=f"write {SERVO_DOCUMENT}.json only (the servo benchmark's task, {MATCHED_TORQUE_SERVO_ID}; 27 minutes on a shared 2-core machine, most of it the search)",
    )
    parser.add_argument(
        "--workspace",
        action="store_true",
        help=f"write {', '.join(f'{n}.json' for n in WORKSPACE_REFERENCE_SETS)} only (the held-out tasks of {WORKSPACE_ID}; the study task's rules run again for p*)",
    )
    parser.add_argument(
        "--reuse",
        action="store_true",
        help="first take every part the documents already in --out hold whose settings and method version are this run's "
        "(the study task's from matched_torque.json): a new rule is computed without running the others again",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym references``: compute and write the three documents; exit 2 on a bad argument or an existing output."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.servo and args.workspace:
        parser.error("give --servo or --workspace, not both")
    if args.servo and args.reuse:
        parser.error("--reuse takes the kinematic documents' parts; the servo document is computed as a whole")
    written = (SERVO_DOCUMENT,) if args.servo else WORKSPACE_REFERENCE_SETS if args.workspace else REFERENCE_SETS
    try:
        out = check_output_dir("--out", args.out)
        for name in written:
            refuse_existing("--out", out / f"{name}.json", args.force)
        cache_path = check_output_file("--cache", args.cache) if args.cache is not None else out / DEFAULT_CACHE_NAME
        settings = ReferenceSettings(search_budget=args.search_budget)
    except NmGymError as exc:
        parser.error(str(exc))
    start = time.perf_counter()
    if args.servo:
        doc = servo_document(settings, f"nm-gym references --servo --search-budget {settings.search_budget}", progress=not args.no_progress)
        write_results(out / f"{SERVO_DOCUMENT}.json", doc, REFERENCES_DIGITS)
        print(format_summary({SERVO_DOCUMENT: doc}))
        print(f"wrote {out / f'{SERVO_DOCUMENT}.json'} ({time.perf_counter() - start:.0f} s)")
        return 0
    task_sets = TaskSets.benchmark(written)
    cache = PartCache(cache_path)
    if args.reuse:
        try:
            n = reuse_documents(cache, out, tuple(dict.fromkeys(("matched_torque", *written))), settings)
        except NmGymError as exc:
            parser.error(str(exc))
        print(f"--reuse: {n} part(s) taken from the documents in {out}")
    parts = compute_parts(task_sets, settings, cache, jobs=args.jobs, progress=not args.no_progress)
    command = "nm-gym references --workspace" if args.workspace else f"nm-gym references --search-budget {settings.search_budget}"
    docs = build_documents(task_sets, settings, parts, command)
    for name, doc in docs.items():
        write_results(out / f"{name}.json", doc, REFERENCES_DIGITS)
    if args.cache is None:
        cache_path.unlink(missing_ok=True)
    print(format_summary(docs))
    print(f"wrote {', '.join(str(out / f'{name}.json') for name in docs)} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
