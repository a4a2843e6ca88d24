"""The benchmark tasks' reference results, shipped as package data (D4RL's reference scores).

One JSON document per set: ``matched_torque.json`` (the study's task under CS-1's peak
torque, ``nm_gym/PA10MatchedTorque-v1``), ``validation.json`` and ``test.json`` (the
held-out tasks of ``nm_gym/PA10PathFamily-v1``, ``nm_gym/tasks/``) and
``matched_torque_servo.json`` (the study's task simulated under velocity servos, at CS-1's
peak gravity-removed torque there, ``nm_gym/PA10MatchedTorqueServo-v1``), and
``workspace_validation.json`` and ``workspace_test.json`` (the held-out tasks of
``nm_gym/PA10Workspace-v1``). They are written by
``nm-gym references`` (``--servo`` for the servo document, ``--workspace`` for the workspace's) (``nm_gym.baselines.references``, which needs the ``baselines``
extra) and read here with the standard library only, so registering the benchmark ids
costs no simulation. A document::

    {"format": 1, "name": "...", "benchmark": "<env id>", "command": "<what wrote it>",
     "provenance": {versions, CPU}, "settings": {...},
     "tasks": [ENTRY, ...]}

and an ``ENTRY`` (distances in m, torques in N m, gains in the policies' units)::

    {"task": Task.to_dict(), "key": Task.key(),
     "cs":        {"rate_rad_s", "distance_m", "peak_joint_torque_nm", "kept_limits"},
     "nm3":       {"b", "distance_m", "peak_joint_torque_nm", "kept_limits"},
     "nm_p_star": {"p", "k", "distance_m", "peak_joint_torque_nm", "kept_limits"},
     "power_law": {"p", "k", "distance_m", "peak_joint_torque_nm", "kept_limits", "episodes"},
     "search":    {"k", "p", "a", "b", "distance_m", "peak_joint_torque_nm", "kept_limits", "episodes"} or null,
     "ceiling":   {"distance_m"} or null,
     "ramp_power_law": {"p", "k", "ramp_floor", "distance_m", "peak_joint_torque_nm", "kept_limits", "episodes"} or null}

``ramp_power_law`` (the power law with the env's ramp divided out of its command) is in the
documents written since it was added (the workspace's); an entry without it has not run it.

Every run is one deterministic episode in the task's own env (cap and PA-10 limits on):
``kept_limits`` says it ran its whole duration without crossing them. ``ceiling`` is the
ramp-aware time-optimal ceiling, the distance that scores 1 (:mod:`nm_gym.score`).
"""

from __future__ import annotations

import functools
import json
from importlib import resources
from typing import Any

from nm_gym.errors import NmGymError

REFERENCE_SETS: tuple[str, ...] = (
    "matched_torque",
    "validation",
    "test",
    "matched_torque_servo",
    "workspace_validation",
    "workspace_test",
    "workspace_hidden",
)
REFERENCES_FORMAT = 1
# The runs every entry holds (the baselines a learned profile is measured against).
ENTRY_RUNS: tuple[str, ...] = ("cs", "nm3", "nm_p_star", "power_law", "search", "ceiling")
# Runs an entry may hold: added after some documents were written.
OPTIONAL_ENTRY_RUNS: tuple[str, ...] = ("ramp_power_law",)


@functools.cache
def load_document(name: str) -> dict[str, Any]:
    """The shipped references document ``name`` (one of :data:`REFERENCE_SETS`).

    Raises:
        NmGymError: an unknown name, or a missing or malformed file (named).
    """
    if name not in REFERENCE_SETS:
        raise NmGymError(f"references must be one of {list(REFERENCE_SETS)}, got {name!r}")
    where = f"nm_gym/references/{name}.json"
    try:
        text = (resources.files(__name__) / f"{name}.json").read_text()
        doc = json.loads(text)
    except (OSError, json.JSONDecodeError) as exc:
        raise NmGymError(f"{where} cannot be read: {exc}") from exc
    return check_document(doc, where)


def check_document(doc: Any, where: str) -> dict[str, Any]:
    """``doc`` if it is a references document of :data:`REFERENCES_FORMAT`, else :class:`NmGymError` naming ``where``."""
    if not isinstance(doc, dict) or doc.get("format") != REFERENCES_FORMAT or not isinstance(doc.get("tasks"), list):
        raise NmGymError(f"{where} is not a references document of format {REFERENCES_FORMAT} (a 'tasks' list)")
    for i, entry in enumerate(doc["tasks"]):
        if not isinstance(entry, dict) or not isinstance(entry.get("task"), dict) or not isinstance(entry.get("key"), str):
            raise NmGymError(f"{where}: entry {i} has no 'task' and 'key'")
        missing = [run for run in ENTRY_RUNS if run not in entry]
        if missing:
            raise NmGymError(f"{where}: entry {i} lacks {missing}")
    return doc


def entries(name: str) -> list[dict[str, Any]]:
    """The entries of references document ``name``, one per task, in the set's order."""
    return list(load_document(name)["tasks"])


@functools.cache
def _by_key() -> dict[str, dict[str, Any]]:
    return {entry["key"]: entry for name in REFERENCE_SETS for entry in load_document(name)["tasks"]}


def entry_for_key(task_key: str) -> dict[str, Any] | None:
    """The shipped entry of the task with this :meth:`nm_gym.tasks.Task.key`, or ``None`` (no references)."""
    return _by_key().get(task_key)


def ceiling_m(entry: dict[str, Any]) -> float | None:
    """An entry's ramp-aware time-optimal ceiling (Metres), or ``None`` where the planner gave none."""
    ceiling = entry.get("ceiling")
    return None if ceiling is None else float(ceiling["distance_m"])
