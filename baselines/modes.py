"""The matched-torque task's scripted profiles in every physics mode: ``nm-gym modes [--out DIR] [--force]``.

Each profile of the kinematic matched-torque task (``nm_gym/PA10MatchedTorque-v1``) runs
**unchanged**, with the shipped numbers of its references (CS-1's rate, NM-3's ``b``, NM-p*'s
and the tuned power law's ``k`` and ``p``, the search's schedule) and the ramp-aware
time-optimal plan (TO-3r, replanned here as ``nm-gym references`` plans it), in each
``dynamics`` mode of the env, the torque read less gravity (``torque_measure=
"gravity_removed"``: the kinematic cap's quantity and the study's measured torque). The
plans are kinematic: in the physics modes the arm follows them through its drives, whose
motor inertias, viscous friction and lag the plan never saw. Per profile and mode:

* with the limits off, the distance, the peak joint speed, the peak torque less gravity and
  the peak tracking error (what the drives make of the plan);
* in the task's env under the kinematic cap (0.725 N m) and under the servo benchmark's cap
  (CS-1's peak torque less gravity under the servos, ``nm_gym/PA10MatchedTorqueServo-v1``),
  each with the PA-10's limits in terminate mode: the distance the run keeps before it
  crosses a limit and how it ends (how much of the profile survives the drives and the cap).

Writes ``modes.json`` and ``modes.md`` into ``--out`` (default ``results/``), at
:data:`MODES_DIGITS` significant digits (a rerun that reproduces them changes no file).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym

from nm_gym import references
from nm_gym.baselines.time_optimal.policy import RampedTimeOptimalPolicy
from nm_gym.baselines.time_optimal.ramp import env_ramp_aware_ceiling
from nm_gym.benchmarks import SERVO_DOCUMENT, matched_torque_entry
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.evaluation import reference_policy
from nm_gym.outputs import check_output_dir, refuse_existing, results_unchanged, write_results
from nm_gym.params import DYNAMICS_MODES, EnvParams
from nm_gym.progress import progress_bar
from nm_gym.rollout import Policy, make_env, rollout
from nm_gym.tasks import Task

# Written precision: the physics modes' episodes agree across MuJoCo builds to ~5e-12 (nm_gym.benchmarks).
MODES_DIGITS = 6
OUTPUT_NAMES = ("modes.json", "modes.md")
# The profiles: (name, nm-gym score's rule or "to3r" for the plan).
PROFILES: tuple[tuple[str, str], ...] = (
    ("CS-1", "cs"),
    ("NM-3", "nm3"),
    ("NM-p*", "nm-p*"),
    ("search", "search"),
    ("TO-3r", "to3r"),
)
# The physics the profiles run in: each mode, the torque read less gravity.
MEASURE = {"torque_measure": "gravity_removed"}
CAPS = ("kinematic_cap", "servo_cap")


def _end(info: Mapping[str, Any]) -> str:
    return next((flag for flag in (*LIMIT_FLAGS, "physics_unstable") if info.get(flag)), "completed")


def _run(env_kwargs: Mapping[str, Any], policy_of: Callable[[gym.Env], Policy]) -> dict[str, Any]:
    """One deterministic episode; its figures and how it ended."""
    env = make_env(dict(env_kwargs))
    infos: list[dict[str, Any]] = []
    try:
        rollout(env, policy_of(env), seed=0, on_info=infos.append)
    finally:
        env.close()
    info = infos[-1]
    return {
        "distance_m": float(info["distance_m"]),
        "peak_joint_speed_rad_s": float(info["peak_joint_speed_rad_s"]),
        "peak_joint_torque_nm": float(info["peak_joint_torque_nm"]),
        "peak_joint_torque_joint": str(info["peak_joint_torque_joint"]),
        "max_tracking_error_m": float(info["max_tracking_error_m"]),
        "saturated_time_s": float(info.get("saturated_time_s", 0.0)),
        "end": _end(info),
    }


def mode_table(progress: bool = True) -> dict[str, Any]:
    """Every profile in every mode: free (limits off) and under each cap (JSON-ready)."""
    entry = matched_torque_entry()
    task = Task.from_dict(entry["task"])
    caps = {"kinematic_cap": task.torque_cap_nm, "servo_cap": float(matched_torque_entry(SERVO_DOCUMENT)["task"]["torque_cap_nm"])}
    # The plan nm-gym references measured TO-3r with: the task's ramp-aware ceiling, fitted in its kinematic env.
    settings = references.load_document("matched_torque")["settings"]
    _, ceiling = env_ramp_aware_ceiling(
        EnvParams.from_kwargs(task.env_kwargs()),
        fit_iterations=int(settings["ceiling_fit_iterations"]),
        fit_rtol=float(settings["ceiling_fit_rtol"]),
        keep_excess=0.0,
    )
    plan = ceiling.fair[0]

    def policy_of(rule: str) -> Callable[[gym.Env], Policy]:
        if rule == "to3r":
            return lambda env: RampedTimeOptimalPolicy.from_env(plan, env)
        return lambda env: reference_policy(rule, entry, env)

    rows = []
    with progress_bar(total=len(PROFILES) * len(DYNAMICS_MODES), desc="profiles x modes", unit="mode", enabled=progress) as bar:
        for name, rule in PROFILES:
            for dynamics in DYNAMICS_MODES:
                physics = {"dynamics": dynamics, **MEASURE}
                free = {**task.env_kwargs(), **physics, "joint_speed_limits": None, "joint_torque_limits": None}
                row: dict[str, Any] = {"profile": name, "dynamics": dynamics, "free": _run(free, policy_of(rule))}
                for cap_name, cap in caps.items():
                    row[cap_name] = _run({**task.env_kwargs(), **physics, "joint_torque_limits": cap}, policy_of(rule))
                rows.append(row)
                bar.update(1)
    return {
        "task": task.to_dict(),
        "caps_nm": caps,
        "physics": dict(MEASURE),
        "to3r_planned_distance_m": plan.distance_m,
        "rows": rows,
    }


def format_markdown(doc: Mapping[str, Any]) -> str:
    """The table as Markdown, with what it shows."""
    caps = doc["caps_nm"]
    lines = [
        "# The matched-torque task's profiles in every physics mode",
        "",
        "Written by `nm-gym modes` (nm_gym.baselines.modes). Each profile runs unchanged, with the kinematic task's shipped",
        "numbers, in each `dynamics` mode, its torque read less gravity. *Free*: limits off. *Under a cap*: the task's env",
        f"(the PA-10's limits, terminate mode) with the kinematic cap ({caps['kinematic_cap']:.9g} N m) or the servo",
        f"benchmark's ({caps['servo_cap']:.9g} N m): the distance the run keeps and how it ends.",
        "",
        "| profile | dynamics | distance free [m] | peak qdot [rad/s] | peak tau-g [N m] | peak error [mm] | saturated [s] | under the kinematic cap [m] | end | under the servo cap [m] | end |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        f, k, s = r["free"], r["kinematic_cap"], r["servo_cap"]
        lines.append(
            f"| {r['profile']} | {r['dynamics']} | {f['distance_m']:.4f} | {f['peak_joint_speed_rad_s']:.4f} | "
            f"{f['peak_joint_torque_nm']:.4f} ({f['peak_joint_torque_joint']}) | {1e3 * f['max_tracking_error_m']:.3f} | "
            f"{f['saturated_time_s']:.2f} | {k['distance_m']:.4f} | {k['end']} | {s['distance_m']:.4f} | {s['end']} |"
        )
    lines += ["", f"TO-3r's plan: {doc['to3r_planned_distance_m']:.4f} m planned (kinematic, the task's ramp-aware ceiling).", ""]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym modes``: run the table, write ``modes.json`` and ``modes.md``; 2 on bad input."""
    parser = argparse.ArgumentParser(prog="nm-gym modes", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results", help="output directory (default results/)")
    parser.add_argument("--force", action="store_true", help="replace files whose results differ")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        out = check_output_dir("--out", args.out)
    except NmGymError as exc:
        parser.error(str(exc))
    start = time.perf_counter()
    doc = mode_table(progress=not args.no_progress)
    json_path, md_path = (out / name for name in OUTPUT_NAMES)
    try:
        if json_path.exists() and not results_unchanged(json_path, doc, MODES_DIGITS):
            refuse_existing("--out", json_path, args.force)
    except NmGymError as exc:
        parser.error(str(exc))
    write_results(json_path, doc, MODES_DIGITS)
    markdown = format_markdown(json.loads(json_path.read_text()))  # from the written digits: the same on every machine
    if not md_path.exists() or md_path.read_text() != markdown:
        md_path.write_text(markdown)
    print(markdown)
    print(f"wrote {json_path}, {md_path} ({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
