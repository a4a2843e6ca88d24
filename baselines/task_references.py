"""Scripted references per task of a held-out set: ``python -m nm_gym.baselines.task_references``.

Examples::

    python -m nm_gym.baselines.task_references --set validation --out results/task_references_validation.json
    python -m nm_gym.baselines.task_references --set test --out results/task_references_test.json --no-ceiling
    python -m nm_gym.baselines.task_references --set test --out refs.json --nm-power-p none

For every task (:mod:`nm_gym.tasks`) of the set, in the base env of the task
(:meth:`nm_gym.tasks.Task.env_kwargs`):

* **CS**: the study's constant path rate, 0.279 rad/s, with the joint speed and torque
  limits off (so its peaks are measured, not cut off; as :mod:`nm_gym.train.references`).
* **NM-3 of the task**: natural motion ``qdot* = b det J`` with ``b`` calibrated
  (:func:`nm_gym.baselines.calibrate.calibrate_nm`) so that its peak joint torque is the
  task's cap divided by ``1 + tolerance``, the largest NM the calibration tolerance keeps
  under the cap; then replayed in the task's own env (cap and PA-10 speed limits on, as an
  agent meets them): ``in_task_env`` says how that episode ended.
* **NM-p of the task** (``"nm_power"``): the power law ``qdot* = k sgn(det J) |det J|^(1-p)``
  (:class:`nm_gym.policies.NaturalMotionPower`) at a fixed ``p``, by default p*
  of the study's task (:func:`study_nm_power`: NM-p*, the ``p`` that travels farthest under
  CS-1's peak torque there), with ``k_cap`` calibrated to the task's cap as NM-3's ``b``,
  then the largest ``k <= k_cap`` whose run in the task's own env keeps every limit (the
  cap and the PA-10's joint speed and position limits), found by bisection to the
  calibration's tolerance: the scripted rival an agent in that env meets; ``limited_by``
  says whether the cap (``k = k_cap``) or which limit set ``k``. ``--nm-power-p none``
  skips it.
* **The time-optimal ceiling** under the same cap and the same ramps
  (``nm_gym.baselines.time_optimal``'s ramp-aware ceiling on the task env's own path and
  start, run with the ramps and re-planned until the run keeps the cap: ``ceiling.fair``);
  ``--no-ceiling`` skips it. Where the planner fails, the entry says why it is missing.

The JSON's ``ceiling_statistics`` counts the tasks with a ceiling and gives the median
ceiling / NM-3 distance; ``nm3_statistics`` counts the NM-3 runs that keep the task env's
limits; ``nm_power_statistics`` counts the tasks with an NM-p that keeps them and what
limits their ``k``, and gives the median NM-p / NM-3 and ceiling / NM-p distances.

Results are cached in the ``--out`` JSON, written after every task (``complete`` says
whether every task has every part the settings ask for). Each part of a task's entry
depends on some of the settings only (:data:`PART_SETTINGS`): a part already in the file
whose settings are this run's is kept as it is, and only the missing parts are run (so
adding NM-p to a file with ceilings runs NM-p alone); ``--force`` reruns everything.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np

from nm_gym.baselines.calibrate import (
    DEFAULT_TOLERANCE,
    CalibrationError,
    calibrate_nm,
    calibrate_nm_power,
    initial_b_guess,
    initial_k_guess,
)
from nm_gym.baselines.nm_power import NmPowerResult, best_nm_power
from nm_gym.outputs import check_output_file
from nm_gym.policies import ConstantSpeed, NaturalMotion, NaturalMotionPower
from nm_gym.rollout import EpisodeMetrics, Policy, make_env, rollout
from nm_gym.baselines.study import STUDY_CS_RATE_RAD_S
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.tasks import TASK_SETS, Task, load_task_set

# The parts of a task's entry, in the order they are written, and the settings each one's
# result depends on: a cached part is reused when these settings are the run's. NM-3's and
# NM-p's first gain guess starts at CS's rate, so they depend on it too; the ceiling
# depends on the task alone. ``nm_power_version`` is NM-p's method (:data:`NM_POWER_VERSION`).
PART_SETTINGS: dict[str, tuple[str, ...]] = {
    "cs": ("cs_rate_rad_s",),
    "nm3": ("cs_rate_rad_s", "tolerance"),
    "nm_power": ("nm_power_p", "cs_rate_rad_s", "tolerance", "nm_power_version"),
    "ceiling": (),
}

# The study's task for p*: the env's defaults (the study's settings) with the joint speed
# and torque limits off, as every reference here is calibrated (:func:`reference_kwargs`).
STUDY_REFERENCE_KWARGS: dict[str, Any] = {"joint_speed_limits": None, "joint_torque_limits": None}

# NM-p's method, saved with the settings so that a cached NM-p of another method is run
# again. 1: k calibrated to the cap, replayed in the task env; 2: then lowered to the largest
# k whose task-env run keeps every limit (:func:`_nm_power`).
NM_POWER_VERSION = 2

R = TypeVar("R")


def check_nm_power_p(p: Any) -> float | None:
    """``p`` as NM-p's exponent: ``None`` (no NM-p) or a number in [0, 1).

    ``p = 1`` would be CS (a constant path rate), which the entries already hold.

    Raises:
        NmGymError: ``p`` is not a finite number in [0, 1).
    """
    if p is None:
        return None
    if isinstance(p, bool) or not isinstance(p, (int, float, np.floating, np.integer)):
        raise NmGymError(f"nm_power_p must be None or a number in [0, 1), got {p!r}")
    if not (math.isfinite(p) and 0.0 <= p < 1.0):
        raise NmGymError(f"nm_power_p must be None or a finite number in [0, 1), got {p!r}")
    return float(p)


@dataclass(frozen=True)
class ReferenceSettings:
    """The settings of a references run (saved with its results; cached parts must match them).

    Attributes:
        cs_rate_rad_s: CS's path rate (rad/s), the study's.
        tolerance: the NM and NM-p calibrations' relative tolerance.
        ceiling: compute the time-optimal ceiling.
        nm_power_p: NM-p's exponent ``p`` in [0, 1), or ``None``: no NM-p.
        nm_power_version: NM-p's method, :data:`NM_POWER_VERSION` (not an argument).
    """

    cs_rate_rad_s: float = STUDY_CS_RATE_RAD_S
    tolerance: float = DEFAULT_TOLERANCE
    ceiling: bool = True
    nm_power_p: float | None = None
    nm_power_version: int = field(default=NM_POWER_VERSION, init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "nm_power_p", check_nm_power_p(self.nm_power_p))

    def parts(self) -> tuple[str, ...]:
        """The parts of a task's entry these settings ask for (keys of :data:`PART_SETTINGS`)."""
        off = {"nm_power"} if self.nm_power_p is None else set()
        if not self.ceiling:
            off.add("ceiling")
        return tuple(part for part in PART_SETTINGS if part not in off)


def reusable_parts(
    row: Mapping[str, Any], row_settings: Mapping[str, Any], settings: ReferenceSettings
) -> dict[str, Any]:
    """The parts of a cached entry computed under ``row_settings`` that ``settings`` would compute alike.

    Args:
        row: a task's entry (``"task"`` and its parts).
        row_settings: the settings the entry was computed with (a saved ``asdict``; a
            setting missing from it matches nothing).
        settings: this run's settings.

    Returns:
        ``part -> entry`` for every part of ``settings.parts()`` in ``row`` whose
        :data:`PART_SETTINGS` are equal in both.
    """
    now = asdict(settings)
    missing = object()
    return {
        part: row[part]
        for part in settings.parts()
        if part in row and all(row_settings.get(name, missing) == now[name] for name in PART_SETTINGS[part])
    }


def is_complete(row: Mapping[str, Any], settings: ReferenceSettings) -> bool:
    """``row`` has every part ``settings`` asks for."""
    return all(part in row for part in settings.parts())


def reference_kwargs(task: Task) -> dict[str, Any]:
    """The base env kwargs of ``task`` with its joint speed and torque limits off."""
    return {**task.env_kwargs(), "joint_speed_limits": None, "joint_torque_limits": None}


def _metrics(metrics: Any) -> dict[str, Any]:
    return metrics.to_dict()


def _in_task_env(task: Task, policy_of: Callable[[Any], Policy]) -> dict[str, Any]:
    """The metrics of ``policy_of(env)`` run in the task's own env (its cap and speed limits on, terminate mode)."""
    task_env = make_env(task.env_kwargs())
    try:
        return _metrics(rollout(task_env, policy_of(task_env)).metrics)
    finally:
        task_env.close()


def _target_nm(task: Task, settings: ReferenceSettings) -> float:
    """The calibrations' peak-torque target (N m): the cap over ``1 + tolerance``, so a hit within the tolerance keeps the cap."""
    return task.torque_cap_nm / (1.0 + settings.tolerance)


def _cs(task: Task, settings: ReferenceSettings) -> dict[str, Any]:
    env = make_env(reference_kwargs(task))
    try:
        cs = rollout(env, ConstantSpeed.from_env(env, settings.cs_rate_rad_s)).metrics
    finally:
        env.close()
    return {"rate_rad_s": settings.cs_rate_rad_s, **_metrics(cs)}


def _nm3(task: Task, settings: ReferenceSettings) -> dict[str, Any]:
    target = _target_nm(task, settings)
    env = make_env(reference_kwargs(task))
    try:
        b_guess = initial_b_guess(env, settings.cs_rate_rad_s)
        cal = calibrate_nm(env, "peak-torque", target, b_guess=b_guess, tolerance=settings.tolerance)
    except CalibrationError as exc:
        return {"b": None, "reason": str(exc)}
    finally:
        env.close()
    replay = _in_task_env(task, lambda e: NaturalMotion.from_env(e, cal.b))
    return {
        "b": cal.b,
        "target_peak_joint_torque_nm": target,
        "n_runs": cal.n_runs,
        **_metrics(cal.metrics),
        "in_task_env": replay,
    }


def limit_flag(metrics: EpisodeMetrics, cap_nm: float) -> str | None:
    """The limit ``metrics``' episode ended on (the first of :data:`LIMIT_FLAGS` set), or ``None``.

    A peak joint torque above ``cap_nm`` (N m) without a flag counts as
    ``"joint_torque_limit"`` (an env without the cap would not flag it).
    """
    for flag in LIMIT_FLAGS:
        if getattr(metrics, flag):
            return flag
    return "joint_torque_limit" if metrics.peak_joint_torque_nm > cap_nm else None


@dataclass(frozen=True)
class GainSearch(Generic[R]):
    """Result of :func:`largest_gain_within_limits`.

    Attributes:
        k: the largest gain found whose run keeps every limit.
        result: that run's result.
        k_limit: the smallest gain run that ends on a limit, ``k < k_limit <= k (1 + tolerance)``.
        limit_result: that run's result.
        n_runs: runs made by the search (the given failing run not counted).
    """

    k: float
    result: R
    k_limit: float
    limit_result: R
    n_runs: int


def largest_gain_within_limits(
    run: Callable[[float], R],
    keeps: Callable[[R], bool],
    k_fails: float,
    fails_result: R,
    k_guess: float,
    tolerance: float = DEFAULT_TOLERANCE,
    k_min: float | None = None,
    max_runs: int = 60,
) -> GainSearch[R]:
    """The largest gain below ``k_fails`` whose ``run`` keeps every limit, to a relative ``tolerance``.

    Assumes one crossing: runs keep the limits up to some gain and cross one above it (a
    policy whose every rate scales with the gain goes faster and farther with it). The
    first run is at ``k_guess`` (at most ``k_fails / (1 + tolerance)``); when it keeps the
    limits, the next is ``(1 + tolerance)`` above it (a guess from a linear scaling of the
    joint speeds is often that close), when it does not the gain falls by factors that
    square at every failure until a run keeps them. Then geometric bisection until the
    bracket's ratio is at most ``1 + tolerance``. Both ends of the result are runs made.

    Args:
        run: the run at a gain (> 0).
        keeps: whether a run's result keeps every limit.
        k_fails: a gain whose run ends on a limit (> 0).
        fails_result: that run's result.
        k_guess: the first gain to try (> 0).
        tolerance: the bracket's relative width at the end (> 0).
        k_min: give up below this gain (default ``k_fails * 1e-3``).
        max_runs: give up after this many runs.

    Returns:
        The :class:`GainSearch`.

    Raises:
        NmGymError: a gain or the tolerance is not a positive number.
        CalibrationError: no run down to ``k_min`` keeps the limits, or ``max_runs`` ran out.
    """
    for name, value in (("k_fails", k_fails), ("k_guess", k_guess), ("tolerance", tolerance)):
        if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
            raise NmGymError(f"{name} must be a finite number > 0, got {value!r}")
    ratio = 1.0 + tolerance
    k_min = k_fails * 1e-3 if k_min is None else k_min
    lo: float | None = None
    lo_result: R | None = None
    hi, hi_result = float(k_fails), fails_result
    k, step, first = min(float(k_guess), hi / ratio), ratio, True
    for n in range(1, max_runs + 1):
        result = run(k)
        if keeps(result):
            lo, lo_result = k, result
        else:
            hi, hi_result = k, result
        if lo is not None and lo_result is not None and hi <= lo * ratio * (1.0 + 1e-12):
            return GainSearch(lo, lo_result, hi, hi_result, n)
        if lo is None:
            if k <= k_min:
                raise CalibrationError(
                    f"no gain down to k_min = {k_min:.6g} keeps the limits (k_fails = {k_fails:.6g})"
                )
            step *= step
            k = max(hi / step, k_min)
        elif first:  # the guess kept the limits: try just above it
            k = min(lo * ratio, math.sqrt(lo * hi))
        else:
            k = math.sqrt(lo * hi)
        first = False
    raise CalibrationError(
        f"no bracket of ratio {ratio!r} in max_runs = {max_runs} runs (last [{lo!r}, {hi!r}], k_fails = {k_fails!r})"
    )


def _speed_scaled_k(k: float, joint_peak_speeds_rad_s: Sequence[float], limits_rad_s: Sequence[float] | None) -> float:
    """``k / max_i(peak_i / limit_i)``: the gain at which joint speeds linear in ``k`` just reach their limits.

    ``k`` itself when no joint passes its limit (or the speed limits are off).
    """
    if limits_rad_s is None:
        return k
    worst = max(peak / limit for peak, limit in zip(joint_peak_speeds_rad_s, limits_rad_s, strict=True))
    return k / worst if worst > 1.0 else k


def _nm_power(task: Task, settings: ReferenceSettings) -> dict[str, Any]:
    """NM-p at ``settings.nm_power_p`` with the largest ``k`` whose run in the task env keeps every limit.

    ``k_cap`` is calibrated to the task's cap with the joint speed and torque limits off
    (``cap_calibration``: that run's metrics). The first guess of ``k_cap`` comes from one
    probe run at the ``k`` whose NM-p starts at CS's rate (:func:`initial_k_guess`): with
    gravity and friction off (the env's defaults) every torque term is quadratic in the
    path rate but for the ramps' share, so ``k0 sqrt(target / peak torque at k0)`` lands
    within a fraction of a per cent.

    Then ``k_cap`` is run in the task's own env (the cap, the PA-10's joint speed and
    position limits; terminate mode). If that run keeps every limit, ``k = k_cap`` and
    ``limited_by = "cap"``; otherwise :func:`largest_gain_within_limits` finds the largest
    ``k`` below it whose task-env run keeps every limit (peak torque at most the cap
    included), to the settings' tolerance: ``k_limit`` is the smallest ``k`` run that ends on
    a limit and ``limited_by`` that limit's flag. Its first guess scales ``k_cap`` by the
    worst joint's peak speed over its limit in ``k_cap``'s run with the limits off (joint
    speeds are linear in ``k`` but for a shorter path at a smaller ``k``).
    ``in_task_env`` holds the task-env metrics at ``k``; ``n_runs`` counts every episode.
    """
    p = settings.nm_power_p
    if p is None:
        raise NmGymError("nm_power_p is None: these settings ask for no NM-p")
    target = _target_nm(task, settings)
    cap = task.torque_cap_nm
    env = make_env(reference_kwargs(task))
    task_env = make_env(task.env_kwargs())
    n_runs = 0

    def in_task_env(k: float) -> EpisodeMetrics:
        nonlocal n_runs
        n_runs += 1
        return rollout(task_env, NaturalMotionPower.from_env(task_env, k, p)).metrics

    try:
        try:
            k0 = initial_k_guess(env, settings.cs_rate_rad_s, p)
            probe = rollout(env, NaturalMotionPower.from_env(env, k0, p)).metrics
            peak = probe.peak_joint_torque_nm
            ok = not probe.hit_limit and math.isfinite(peak) and peak > 0.0
            k_guess = k0 * math.sqrt(target / peak) if ok else k0
            cal = calibrate_nm_power(env, p, "peak-torque", target, k_guess=k_guess, tolerance=settings.tolerance)
        except CalibrationError as exc:
            return {"p": p, "k": None, "k_cap": None, "reason": str(exc)}
        k_cap = cal.b
        n_runs += cal.n_runs + 1
        out: dict[str, Any] = {"p": p, "k_cap": k_cap, "target_peak_joint_torque_nm": target}
        at_cap = in_task_env(k_cap)
        flag = limit_flag(at_cap, cap)
        limited_by: str
        k_limit: float | None
        if flag is None:
            k, replay, limited_by, k_limit = k_cap, at_cap, "cap", None
        else:
            rollout(env, NaturalMotionPower.from_env(env, k_cap, p))
            n_runs += 1
            peaks = env.unwrapped.tracker.metrics.joint_peak_speeds_rad_s
            limits = EnvParams.from_kwargs(task.env_kwargs()).joint_speed_limits_rad_s
            guess = _speed_scaled_k(k_cap, peaks, None if limits is None else limits.tolist())
            try:
                search = largest_gain_within_limits(
                    in_task_env,
                    lambda m: limit_flag(m, cap) is None,
                    k_cap,
                    at_cap,
                    guess,
                    tolerance=settings.tolerance,
                )
            except CalibrationError as exc:
                return {**out, "k": None, "limited_by": flag, "reason": str(exc), "n_runs": n_runs}
            k, replay, k_limit = search.k, search.result, search.k_limit
            # A run that fails ``keeps`` has a flag (or a torque over the cap): never None.
            limited_by = limit_flag(search.limit_result, cap) or flag
    finally:
        env.close()
        task_env.close()
    return {
        **out,
        "k": k,
        "limited_by": limited_by,
        "k_limit": k_limit,
        "n_runs": n_runs,
        "cap_calibration": _metrics(cal.metrics),
        "in_task_env": _metrics(replay),
    }


def _ceiling(task: Task) -> dict[str, Any]:
    """The ramp-aware time-optimal ceiling of ``task`` under its env's limits, or why it is missing.

    The caps are the task env's own (:meth:`Caps.from_params`: the cap on every joint's
    torque, the PA-10's joint speed limits, ``max_path_rate``); the plan follows the task
    env's path from its start (``TimeOptimal.from_params``), is executed with the env's
    ramps (``ramp_aware_ceiling``) and re-planned under a scaled torque cap until its
    execution keeps the cap (``fair``, ``fair.keeps_caps``); the ramp-free plan is not run.
    """
    from nm_gym.baselines.time_optimal.ramp import env_ramp_aware_ceiling

    params = EnvParams.from_kwargs(task.env_kwargs())
    try:
        _, result = env_ramp_aware_ceiling(params)
    except NmGymError as exc:
        return {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
    _, fair = result.fair
    flags = {flag: bool(fair.get(flag, False)) for flag in LIMIT_FLAGS}
    return {"available": True, **_jsonable(result.summary()), "executed_flags": flags}


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if hasattr(value, "to_dict"):
        return _jsonable(value.to_dict())
    if hasattr(value, "summary"):
        return _jsonable(value.summary())
    return value


def _part(part: str, task: Task, settings: ReferenceSettings) -> dict[str, Any]:
    # Looked up at call time, so each part's function is the module's (tests replace them).
    if part == "cs":
        return _cs(task, settings)
    if part == "nm3":
        return _nm3(task, settings)
    if part == "nm_power":
        return _nm_power(task, settings)
    if part == "ceiling":
        return _ceiling(task)
    raise NmGymError(f"part must be one of {sorted(PART_SETTINGS)}, got {part!r}")


def task_references(task: Task, settings: ReferenceSettings, known: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """CS, NM-3 of the task and (if asked) NM-p and the ceiling for one task, JSON-ready.

    Args:
        task: the task.
        settings: what to compute (:meth:`ReferenceSettings.parts`) and how.
        known: parts already computed under ``settings`` (e.g. a cached entry, see
            :func:`reusable_parts`): kept as they are; only the other parts are run.
    """
    known = known or {}
    out: dict[str, Any] = {"task": task.to_dict()}
    for part in settings.parts():
        out[part] = known[part] if part in known else _part(part, task, settings)
    return out


def run_references(
    tasks: Sequence[Task],
    settings: ReferenceSettings,
    cached: Mapping[str, Mapping[str, Any]] | None = None,
    progress: Callable[[Iterable[Task]], Iterable[Task]] | None = None,
    on_row: Callable[[list[dict[str, Any]]], object] | None = None,
) -> list[dict[str, Any]]:
    """References for every task, reusing ``cached`` entries (task key -> entry).

    A cached entry holds parts valid under ``settings`` (:func:`reusable_parts`): one with
    every part of ``settings`` is taken as it is; one missing some gets only those run.
    ``on_row`` is called after each task that was run with the rows to save: the tasks done
    so far and the cached entries of those still to come, in the tasks' order (an
    interrupted run then keeps what it did and what it had as its cache).
    """
    entries: dict[str, dict[str, Any]] = {key: dict(entry) for key, entry in (cached or {}).items()}
    done: dict[str, dict[str, Any]] = {}

    def rows_now() -> list[dict[str, Any]]:
        keys = (task.key() for task in tasks)
        return [done[key] if key in done else entries[key] for key in keys if key in done or key in entries]

    for task in (progress or (lambda x: x))(tasks):
        key = task.key()
        entry = entries.get(key)
        if entry is not None and is_complete(entry, settings):
            done[key] = entry
            continue
        done[key] = task_references(task, settings, known=entry)
        if on_row is not None:
            on_row(rows_now())
    return [done[task.key()] for task in tasks]


def _progress(total: int) -> Callable[[Iterable[Task]], Iterable[Task]]:
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm comes with the train extra; plain lines otherwise

        def plain(items: Iterable[Task]) -> Iterable[Task]:
            for i, item in enumerate(items, 1):
                print(f"task {i}/{total}", flush=True)
                yield item

        return plain
    return lambda items: tqdm(items, total=total, desc="tasks", unit="task")


def _load_cache(path: Path, settings: ReferenceSettings) -> dict[str, dict[str, Any]]:
    """Task key -> the entry's parts in ``path`` that ``settings`` would compute alike (entries with none are left out)."""
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}
    row_settings = doc.get("settings") or {}
    cache = {}
    for row in doc.get("tasks", []):
        parts = reusable_parts(row, row_settings, settings)
        if parts:
            cache[Task.from_dict(row["task"]).key()] = {"task": row["task"], **parts}
    return cache


def study_nm_power(
    tolerance: float = DEFAULT_TOLERANCE, progress: Callable[[str], None] | None = None
) -> NmPowerResult:
    """NM-p* of the study's task: :func:`nm_gym.baselines.nm_power.best_nm_power` under CS-1's peak torque.

    In :data:`STUDY_REFERENCE_KWARGS` (the study's env, limits off), with the cap CS-1's
    peak joint torque there (N m): the p* the learned agents' NM-p* uses. About 80
    episodes.

    Returns:
        The :class:`nm_gym.baselines.nm_power.NmPowerResult` (``p``, ``k``, ``cap``, ...).

    Raises:
        CalibrationError: a calibration of the search failed.
    """
    return best_nm_power(STUDY_REFERENCE_KWARGS, cap=None, tolerance=tolerance, progress=progress)


def _parse_nm_power_p(text: str) -> float | None:
    """``--nm-power-p``'s value: ``"none"`` -> ``None`` (no NM-p), else the number in [0, 1)."""
    if text.strip().lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError as exc:
        raise NmGymError(f"--nm-power-p must be a number in [0, 1) or 'none', got {text!r}") from exc
    try:
        return check_nm_power_p(value)
    except NmGymError as exc:
        raise NmGymError(f"--nm-power-p must be a number in [0, 1) or 'none', got {text!r}") from exc


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.task_references",
        description="CS, NM and NM-p calibrated to each task's cap and the time-optimal ceiling, per task.",
    )
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--set", choices=TASK_SETS, dest="name", help="a committed held-out set")
    which.add_argument("--tasks", default=None, help="a task-set JSON file instead")
    parser.add_argument("--out", required=True, help="output JSON (checked before any run; also the cache)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N tasks")
    parser.add_argument("--no-ceiling", action="store_true", help="skip the time-optimal ceiling")
    parser.add_argument(
        "--nm-power-p",
        default=None,
        metavar="P",
        help="NM-p's exponent in [0, 1) (default: p* of the study's task, found at the start; 'none': no NM-p)",
    )
    parser.add_argument("--force", action="store_true", help="rerun tasks already in --out")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit code (2 on bad arguments)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        out = check_output_file("--out", args.out)
        if args.limit is not None and args.limit < 1:
            raise NmGymError(f"--limit must be a positive integer, got {args.limit!r}")
        nm_power_p = None if args.nm_power_p is None else _parse_nm_power_p(args.nm_power_p)
        tasks = load_task_set(args.name if args.name is not None else Path(args.tasks))
    except NmGymError as exc:
        parser.error(str(exc))
    tasks = tasks[: args.limit] if args.limit is not None else tasks
    start = time.perf_counter()
    if args.nm_power_p is None:  # the default: p* of the study's task
        star = study_nm_power(DEFAULT_TOLERANCE)
        nm_power_p = star.p
        print(
            f"NM-p* of the study's task: p* = {star.p!r}, k* = {star.k:.6g} under {star.cap:.6g} N m "
            f"({star.metrics.distance_m:.4f} m; {star.n_episodes} episodes, {time.perf_counter() - start:.1f} s)",
            flush=True,
        )
    settings = ReferenceSettings(ceiling=not args.no_ceiling, nm_power_p=nm_power_p)
    cached = {} if args.force else _load_cache(out, settings)
    out.parent.mkdir(parents=True, exist_ok=True)

    def save(rows: list[dict[str, Any]]) -> dict[str, Any]:
        # The wall time is this run's (cached parts cost nothing).
        doc = {
            "set": args.name if args.name is not None else str(args.tasks),
            "settings": asdict(settings),
            "n_tasks": len(rows),
            "complete": len(rows) == len(tasks) and all(is_complete(row, settings) for row in rows),
            "wall_time_s": time.perf_counter() - start,
            "ceiling_statistics": ceiling_statistics(rows),
            "nm3_statistics": nm3_statistics(rows),
            "nm_power_statistics": nm_power_statistics(rows),
            "tasks": rows,
        }
        out.write_text(json.dumps(_jsonable(doc), indent=1) + "\n")
        return doc

    rows = run_references(tasks, settings, cached, _progress(len(tasks)), on_row=save)
    doc = save(rows)
    print(format_summary(rows))
    print(f"wrote {out} ({doc['wall_time_s']:.1f} s)")
    return 0


def ceiling_distance_m(row: Mapping[str, Any]) -> float | None:
    """The task's ceiling (Metres): the executed distance of its fair run, if it has one that keeps the caps."""
    ceiling = row.get("ceiling", {})
    if not ceiling.get("available") or not ceiling["fair"]["keeps_caps"]:
        return None
    return float(ceiling["fair"]["distance_m"])


def nm3_distance_m(row: Mapping[str, Any]) -> float | None:
    """The distance (Metres) of the task's NM-3, if it was calibrated."""
    nm = row.get("nm3", {})
    return None if nm.get("b") is None else float(nm["distance_m"])


def nm_power_distance_m(row: Mapping[str, Any]) -> float | None:
    """The distance (Metres) of the task's NM-p in the task's own env, at the largest ``k`` that keeps its limits.

    ``None`` when the entry has no NM-p, no ``k`` was found (``k`` is ``None``) or its
    task-env run ended on a limit (then it is no reference under them).
    """
    nm = row.get("nm_power", {})
    if nm.get("k") is None or any(nm["in_task_env"].get(flag, False) for flag in LIMIT_FLAGS):
        return None
    return float(nm["in_task_env"]["distance_m"])


def nm3_statistics(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """How many tasks have a calibrated NM-3 whose run in the task's own env keeps every limit.

    ``limits_crossed`` counts by flag the calibrated NM-3 whose task-env run ended on a
    limit (their distance with the limits off is still NM-3's, :func:`nm3_distance_m`).
    """
    crossed: dict[str, int] = {}
    n_calibrated = n_keeps = 0
    for row in rows:
        nm = row.get("nm3", {})
        if nm.get("b") is None:
            continue
        n_calibrated += 1
        flags = [flag for flag in LIMIT_FLAGS if nm["in_task_env"].get(flag, False)]
        n_keeps += not flags
        for flag in flags:
            crossed[flag] = crossed.get(flag, 0) + 1
    return {"n_tasks": len(rows), "n_calibrated": n_calibrated, "n_keeps_limits": n_keeps, "limits_crossed": crossed}


def _ratio_stats(name: str, ratios: Sequence[float]) -> dict[str, float]:
    if not ratios:
        return {}
    return {f"median_{name}": float(np.median(ratios)), f"min_{name}": min(ratios), f"max_{name}": max(ratios)}


def ceiling_statistics(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """How many tasks have a ceiling, and the median (min, max) of ceiling / NM-3 distance over them."""
    ratios = []
    n = 0
    for row in rows:
        ceil = ceiling_distance_m(row)
        if ceil is None:
            continue
        n += 1
        nm = nm3_distance_m(row)
        if nm is not None and nm > 0.0:
            ratios.append(ceil / nm)
    return {
        "n_tasks": len(rows),
        "n_with_ceiling": n,
        "n_ratios": len(ratios),
        **_ratio_stats("ceiling_over_nm3", ratios),
    }


def nm_power_statistics(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """How many tasks have an NM-p that keeps the task env's limits, what limits its ``k``, and its distance ratios.

    ``n_calibrated`` counts the entries with a ``k_cap``; ``n_keeps_limits`` those with a
    ``k`` whose task-env run keeps every limit (:func:`nm_power_distance_m`) and
    ``limited_by`` what set their ``k`` (``"cap"``: ``k = k_cap``; else the flag of the
    limit just above it). The median (min, max) of NM-p / NM-3 and of ceiling / NM-p
    distance are over those runs; ``*_nm_power_over_nm3_limits_off`` over every calibrated
    run at ``k_cap`` with the joint speed and torque limits off. ``p`` is ``None`` when no
    task has NM-p and a list when the entries differ.
    """
    ps = sorted({row["nm_power"]["p"] for row in rows if "nm_power" in row})
    over_nm3, over_nm3_limits_off, ceiling_over = [], [], []
    limited_by: dict[str, int] = {}
    n_calibrated = n_keeps = 0
    for row in rows:
        entry = row.get("nm_power", {})
        if entry.get("k_cap") is None:
            continue
        n_calibrated += 1
        nm3 = nm3_distance_m(row)
        if nm3 is not None and nm3 > 0.0 and "cap_calibration" in entry:
            over_nm3_limits_off.append(float(entry["cap_calibration"]["distance_m"]) / nm3)
        nmp = nm_power_distance_m(row)
        if nmp is None:
            continue
        n_keeps += 1
        limited_by[entry["limited_by"]] = limited_by.get(entry["limited_by"], 0) + 1
        ceil = ceiling_distance_m(row)
        if nm3 is not None and nm3 > 0.0:
            over_nm3.append(nmp / nm3)
        if ceil is not None and nmp > 0.0:
            ceiling_over.append(ceil / nmp)
    return {
        "p": (ps[0] if len(ps) == 1 else ps) if ps else None,
        "n_tasks": len(rows),
        "n_with_nm_power": sum("nm_power" in row for row in rows),
        "n_calibrated": n_calibrated,
        "n_keeps_limits": n_keeps,
        "limited_by": limited_by,
        "n_ratios": len(over_nm3),
        **_ratio_stats("nm_power_over_nm3", over_nm3),
        "n_ceiling_ratios": len(ceiling_over),
        **_ratio_stats("ceiling_over_nm_power", ceiling_over),
        **_ratio_stats("nm_power_over_nm3_limits_off", over_nm3_limits_off),
    }


def format_summary(rows: Sequence[Mapping[str, Any]]) -> str:
    """One line per task: its cap and d, CS's, NM-3's and NM-p's distance, the ceiling (fair run); then the statistics.

    NM-p's ``k`` and distance are those in the task env, with what limits ``k`` (``cap`` or
    the limit flag without ``_limit``).
    """
    lines = [
        "task  cap[N m]  d[m]     CS dist[m] CS peak tau[N m]  NM-3 b      NM-3 dist[m]  NM-p k      "
        "NM-p by      NM-p dist[m]  ceiling[m]"
    ]
    for i, row in enumerate(rows):
        t, cs = row["task"], row["cs"]
        d = t["singular_distance_m"]
        ceiling = row.get("ceiling", {})
        if not ceiling.get("available"):
            ceil = "-"
        else:
            ceil = f"{ceiling['fair']['distance_m']:.3f}" + ("" if ceiling["fair"]["keeps_caps"] else " (over the cap)")
        nm = row.get("nm3", {})
        nm_b = f"{nm['b']:.4g}" if nm.get("b") is not None else "-"
        nm_d = f"{nm['distance_m']:.3f}" if nm.get("b") is not None else "-"
        nmp = row.get("nm_power", {})
        nmp_k = f"{nmp['k']:.4g}" if nmp.get("k") is not None else "-"
        nmp_by = str(nmp.get("limited_by") or "-").removesuffix("_limit")
        nmp_d = f"{nmp['in_task_env']['distance_m']:.3f}" if nmp.get("k") is not None else "-"
        if nmp.get("k") is not None and nm_power_distance_m(row) is None:
            nmp_d += " (limit)"
        lines.append(
            f"{i:>4}  {t['torque_cap_nm']:<8.3f}  {('study' if d is None else f'{d:.4f}'):<7}  {cs['distance_m']:<10.3f} "
            f"{cs['peak_joint_torque_nm']:<16.4g}  {nm_b:<10}  {nm_d:<12}  {nmp_k:<10}  {nmp_by:<11}  {nmp_d:<12}  {ceil}"
        )
    stats = ceiling_statistics(rows)
    line = f"ceiling in {stats['n_with_ceiling']}/{stats['n_tasks']} tasks"
    if "median_ceiling_over_nm3" in stats:
        line += (
            f"; ceiling / NM-3 distance: median {stats['median_ceiling_over_nm3']:.3f} "
            f"(min {stats['min_ceiling_over_nm3']:.3f}, max {stats['max_ceiling_over_nm3']:.3f})"
        )
    lines.append(line)
    n3 = nm3_statistics(rows)
    crossed = ", ".join(f"{flag} {n}" for flag, n in sorted(n3["limits_crossed"].items()))
    lines.append(
        f"NM-3 calibrated in {n3['n_calibrated']}/{n3['n_tasks']} tasks, keeps the task env's limits in "
        f"{n3['n_keeps_limits']}" + (f" (crossed: {crossed})" if crossed else "")
    )
    nstats = nm_power_statistics(rows)
    if nstats["n_with_nm_power"]:
        by = ", ".join(f"{flag} {n}" for flag, n in sorted(nstats["limited_by"].items()))
        line = (
            f"NM-p (p = {nstats['p']}) calibrated in {nstats['n_calibrated']}/{nstats['n_tasks']} tasks, "
            f"keeps the task env's limits in {nstats['n_keeps_limits']}" + (f" (k limited by: {by})" if by else "")
        )
        if "median_nm_power_over_nm3" in nstats:
            line += (
                f"; NM-p / NM-3 distance over those: median {nstats['median_nm_power_over_nm3']:.3f} "
                f"(min {nstats['min_nm_power_over_nm3']:.3f}, max {nstats['max_nm_power_over_nm3']:.3f})"
            )
        if "median_nm_power_over_nm3_limits_off" in nstats:
            line += f", at k_cap (limits off): median {nstats['median_nm_power_over_nm3_limits_off']:.3f}"
        if "median_ceiling_over_nm_power" in nstats:
            line += f"; ceiling / NM-p: median {nstats['median_ceiling_over_nm_power']:.3f}"
        lines.append(line)
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
