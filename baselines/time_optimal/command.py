"""``python -m nm_gym.baselines.time_optimal``: planned against executed ceilings in one episode.

For the PA-10's joint limits and for CS-1's peak joint torque as the cap, plans the
farthest rest-to-rest profile in the episode's duration (continuous and aligned to the
control step) and plays each in the env without its limits, to show by how much the
execution meets or misses the caps.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from nm_gym.baselines.time_optimal.caps import Caps
from nm_gym.baselines.time_optimal.planner import TimeOptimal
from nm_gym.baselines.time_optimal.policy import run_plan
from nm_gym.benchmarks import STUDY_CS_RATE_RAD_S, cs1_peak_torque_nm
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.rollout import parse_env_kwargs


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.time_optimal", description=(__doc__ or "").split("\n\n")[0]
    )
    parser.add_argument(
        "--env-kwargs",
        default=None,
        help="JSON object of env keyword arguments (default: the study's settings); the plans run with ramp off",
    )
    return parser


def report(env_kwargs: Mapping[str, Any]) -> None:
    """Print the planned and executed ceilings for the env built from ``env_kwargs``."""
    cs1 = cs1_peak_torque_nm(dict(env_kwargs))
    print(f"CS-1 peak joint torque in the env (qdot* = {STUDY_CS_RATE_RAD_S} rad/s): {cs1:.4f} N m")
    params = EnvParams.from_kwargs(env_kwargs)
    planners = {"continuous": TimeOptimal.from_params(params, control_dt_s=None)}
    planners[f"aligned to {params.control_dt} s"] = TimeOptimal.from_params(params)
    duration_s, max_rate = params.duration, params.max_path_rate
    # Without the env's limits, to see by how much the execution meets or misses the caps.
    no_limits = {**env_kwargs, "joint_speed_limits": None, "joint_torque_limits": None}
    for label, caps in (
        ("PA-10 limits", Caps.pa10(max_rate)),
        (f"CS-1 torque cap {cs1:.4f} N m", Caps(joint_torque_nm=cs1, max_path_rate_rad_s=max_rate)),
    ):
        for kind, planner in planners.items():
            plan = planner.ceiling_plan(duration_s, caps)
            print(f"{label}, {kind}: planned " + ", ".join(f"{k} {v:.4g}" for k, v in plan.summary().items()))
            info = run_plan(plan, no_limits)
            ratios = []
            for name, cap, peaks in (
                ("speed", caps.joint_speed_rad_s, info["joint_peak_speeds_rad_s"]),
                ("torque", caps.joint_torque_nm, info["joint_peak_torques_nm"]),
            ):
                if cap is not None:
                    caps_of_joints = np.asarray(cap, dtype=float).tolist()
                    ratios.append(f"max {name}/cap {max(p / c for p, c in zip(peaks, caps_of_joints, strict=True)):.4f}")
            print(
                f"    executed: distance_m {info['distance_m']:.4g}, peak_joint_speed_rad_s "
                f"{info['peak_joint_speed_rad_s']:.4g} ({info['peak_joint_speed_joint']}), peak_joint_torque_nm "
                f"{info['peak_joint_torque_nm']:.4g} ({info['peak_joint_torque_joint']}), work_j {info['work_j']:.4g}; "
                + ", ".join(ratios)
            )


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit code (2 on bad arguments)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        env_kwargs = parse_env_kwargs(args.env_kwargs)
        EnvParams.from_kwargs(env_kwargs)  # reject bad env kwargs before any work
    except NmGymError as exc:
        parser.error(str(exc))
    try:
        report(env_kwargs)
    except NmGymError as exc:
        parser.error(str(exc))
    return 0
