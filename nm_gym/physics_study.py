"""The study's cases in the physics modes: time series, the findings' figures, NM-1's calibration and the speed check.

The study (docs/study.md) ran CS-1 and NM-1 on the real PA-10 under velocity control and
reported joint rates and joint torques with the gravity term removed over time (Figs. 4
and 5) and joint 1's torque for both (Fig. 6): NM-1's peak joint speed about a third of
CS-1's, and joint 1's torque steadier under NM near the singularity. This module runs
those cases in every ``dynamics`` mode of the env (:mod:`nm_gym.physics`) and measures
the same quantities; it does not tune anything to the study's numbers.

* :func:`run_case`: one episode of a policy, its time series (at the control steps, and
  with ``dense=True`` at every physics step) and its figures.
* :func:`calibrate_nm_gain`: NM-1's gain ``b`` in a mode, the one whose distance is CS-1's
  there (Brent's method).
* :func:`case_report`: CS-1 and NM-1 in a mode, their figures and the comparisons.
* :func:`servo_workload` and :func:`bench`: the servo env's steps per second next to
  Gymnasium's Pusher-v5 in one process.

Command line (figures to stdout; ``--json FILE`` writes them)::

    python -m nm_gym.physics_study --dynamics velocity_servo           # CS-1 and NM-1
    python -m nm_gym.physics_study --dynamics kinematic velocity_servo computed_torque
    python -m nm_gym.physics_study --dynamics computed_torque --env-kwargs '{"model_error": 0.1}'
    python -m nm_gym.physics_study --bench                             # servo env vs Pusher-v5
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.model import ACTIVE_JOINT_NAMES
from nm_gym.outputs import check_output_file, refuse_existing, write_results
from nm_gym.params import DYNAMICS_MODES, EnvParams
from nm_gym.physics import PhysicsTracker
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import Policy, parse_env_kwargs, rollout
from nm_gym.timing import ACTION_STEPS, median_rates, single_env_workload, smooth_actions

# CS-1's constant path rate (rad/s), the study's Table 1 (nm_gym.benchmarks.STUDY_CS_RATE_RAD_S).
CS1_RATE_RAD_S = 0.279
# NM-1's gain is calibrated within this bracket ((rad/s)/m^3; the kinematic mode's is about 7.76).
NM_GAIN_BRACKET = (1.0, 40.0)
# The distance calibration's tolerance on b ((rad/s)/m^3): far below what moves the figures.
NM_GAIN_XTOL = 1e-9
# "Near the singularity" for the joint-1 comparison: the wrist centre within this distance of
# the S1 axis (Metres; the study's circle comes to 0.0702 m of it), while the ramp is at full rate.
NEAR_P_WRIST_DISTANCE_M = 0.12
# Significant digits of the --json file's floats.
STUDY_FILE_DIGITS = 6
PUSHER_ID = "Pusher-v5"


@dataclass(frozen=True)
class CaseSeries:
    """Samples of one episode at reset and after every control step (n = steps + 1 rows).

    Attributes:
        time_s: (n,) time (Seconds).
        q_star_rad, path_rate_rad_s: (n,) the path parameter and its rate.
        joint_speed_rad_s: (n, 6) joint rates S1 S2 E1 E2 W1 W2.
        joint_torque_nm: (n, 6) joint torques: the drives' in the physics modes, inverse
            dynamics in the kinematic mode.
        joint_torque_gravity_removed_nm: (n, 6) the torques less the model's gravity term at
            the pose (the study's measured quantity); in the kinematic mode the torques
            themselves when its inverse dynamics has no gravity (the default), else NaN.
        tracking_error_m: (n,) the tip's distance to the path point ``x_d(q*)``.
        det_j_m3: (n,) det J.
        wrist_axis_distance_m: (n,) the wrist centre's distance to the S1 axis.
    """

    time_s: NDArray[np.float64]
    q_star_rad: NDArray[np.float64]
    path_rate_rad_s: NDArray[np.float64]
    joint_speed_rad_s: NDArray[np.float64]
    joint_torque_nm: NDArray[np.float64]
    joint_torque_gravity_removed_nm: NDArray[np.float64]
    tracking_error_m: NDArray[np.float64]
    det_j_m3: NDArray[np.float64]
    wrist_axis_distance_m: NDArray[np.float64]


@dataclass(frozen=True)
class DenseSeries:
    """A physics mode's samples at every physics step (each control step's start sample once).

    Attributes:
        time_s: (m,) time (Seconds).
        joint_speed_rad_s, joint_torque_nm, joint_torque_gravity_removed_nm: (m, 6).
        tracking_error_m: (m,).
    """

    time_s: NDArray[np.float64]
    joint_speed_rad_s: NDArray[np.float64]
    joint_torque_nm: NDArray[np.float64]
    joint_torque_gravity_removed_nm: NDArray[np.float64]
    tracking_error_m: NDArray[np.float64]


@dataclass(frozen=True)
class CaseResult:
    """One episode: its settings, its figures (the last info's episode quantities) and its series.

    Attributes:
        dynamics: the env's ``dynamics``.
        figures: ``distance_m``, ``peak_joint_speed_rad_s`` (and ``_joint``),
            ``peak_joint_torque_nm`` (and ``_joint``), ``work_j``, ``max_tracking_error_m``,
            ``steps``, ``completed`` and the end flags; in the physics modes also
            ``saturated_time_s``, ``physics_unstable`` and ``peak_joint_torque_gravity_removed_nm``
            (and ``_joint``: over every physics step, as the drives' peak).
        series: at the control steps.
        dense: at every physics step (``run_case(dense=True)`` in a physics mode), else None.
    """

    dynamics: str
    figures: dict[str, Any]
    series: CaseSeries
    dense: DenseSeries | None = None


def _gravity_removed(info: Mapping[str, Any], params: EnvParams) -> NDArray[np.float64]:
    """The torque less gravity (6,): the physics modes' info; the kinematic mode's torque when it has no gravity, else NaN."""
    if "joint_torque_gravity_removed_nm" in info:
        return np.array(info["joint_torque_gravity_removed_nm"], dtype=np.float64)
    if params.gravity:
        return np.full(6, math.nan)
    return np.array(info["joint_torque_nm"], dtype=np.float64)


def run_case(
    env_kwargs: Mapping[str, Any] | EnvParams | None, policy: Policy, *, dense: bool = False, seed: int = 0
) -> CaseResult:
    """Run one episode of ``policy`` and collect what the study's figures plot.

    Args:
        env_kwargs: keyword arguments of :class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv`
            (``dynamics`` among them), or an :class:`~nm_gym.params.EnvParams`.
        policy: anything with SB3's ``predict`` (:class:`~nm_gym.policies.ConstantSpeed`,
            :class:`~nm_gym.policies.NaturalMotion`, a trained agent).
        dense: in a physics mode, also keep every physics step's sample.
        seed: ``reset(seed=...)``.

    Raises:
        NmGymError: invalid settings (the env's checks).
    """
    params = env_kwargs if isinstance(env_kwargs, EnvParams) else EnvParams.from_kwargs(dict(env_kwargs or {}))
    env = PA10CircleTrackingEnv.from_params(params)
    rows: list[dict[str, Any]] = []
    chunks: list[tuple[NDArray[np.float64], ...]] = []
    physics = params.dynamics != "kinematic"

    # The gravity-removed torque's peak over every physics step (as the drives' peak in info is), kept in any case.
    peak_gravity_removed = np.zeros(6)

    def record(info: dict[str, Any]) -> None:
        rows.append(info)
        tracker = env.tracker  # the reset's (a physics mode's PhysicsTracker)
        if not (isinstance(tracker, PhysicsTracker) and len(rows) > 1):
            return
        samples = tracker.interval_samples()
        if samples is None:
            return
        gravity = tracker.interval_gravity_nm()
        np.maximum(peak_gravity_removed, np.abs(samples.tau_nm[1:] - gravity).max(axis=0), out=peak_gravity_removed)
        if dense:
            chunks.append(
                (samples.time_s[1:], samples.qdot_rad_s[1:], samples.tau_nm[1:], gravity, samples.tracking_error_m[1:])
            )

    episode = rollout(env, policy, seed=seed, on_info=record)
    info, steps, terminated = rows[-1], episode.metrics.n_steps, episode.metrics.terminated
    env.close()
    series = CaseSeries(
        time_s=np.array([r["time_s"] for r in rows]),
        q_star_rad=np.array([r["q_star_rad"] for r in rows]),
        path_rate_rad_s=np.array([r["path_rate_rad_s"] for r in rows]),
        joint_speed_rad_s=np.array([r["joint_speed_rad_s"] for r in rows], dtype=np.float64),
        joint_torque_nm=np.array([r["joint_torque_nm"] for r in rows], dtype=np.float64),
        joint_torque_gravity_removed_nm=np.array([_gravity_removed(r, params) for r in rows]),
        tracking_error_m=np.array(
            [np.linalg.norm(r["tip_position_m"] - env.path.position(r["q_star_rad"])) for r in rows]
        ),
        det_j_m3=np.array([r["det_j"] for r in rows]),
        wrist_axis_distance_m=np.array([r["wrist_axis_distance_m"] for r in rows]),
    )
    figures: dict[str, Any] = {
        "distance_m": float(info["distance_m"]),
        "peak_joint_speed_rad_s": float(info["peak_joint_speed_rad_s"]),
        "peak_joint_speed_joint": info["peak_joint_speed_joint"],
        "peak_joint_torque_nm": float(info["peak_joint_torque_nm"]),
        "peak_joint_torque_joint": info["peak_joint_torque_joint"],
        "work_j": float(info["work_j"]),
        "max_tracking_error_m": float(info["max_tracking_error_m"]),
        "steps": steps,
        "completed": bool(terminated and not any(info.get(k, False) for k in _END_FLAGS)),
        **{k: bool(info.get(k, False)) for k in _END_FLAGS},
    }
    if physics:
        figures["saturated_time_s"] = float(info["saturated_time_s"])
        # The reset's sample (no step's) and every physics step's.
        peaks = np.maximum(np.abs(series.joint_torque_gravity_removed_nm[0]), peak_gravity_removed)
        figures["peak_joint_torque_gravity_removed_nm"] = float(peaks.max())
        figures["peak_joint_torque_gravity_removed_joint"] = ACTIVE_JOINT_NAMES[int(np.argmax(peaks))]
    dense_series = None
    if chunks:
        t, qdot, tau, gravity, error = (np.concatenate(parts) for parts in zip(*chunks, strict=True))
        dense_series = DenseSeries(t, qdot, tau, tau - gravity, error)
    return CaseResult(params.dynamics, figures, series, dense_series)


# The ends of an episode before its duration: the env's limit flags and the physics modes' instability.
_END_FLAGS = (*LIMIT_FLAGS, "physics_unstable")


def study_env_kwargs(dynamics: str, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The study's task in ``dynamics`` with the caps off (Table 1 measures, it does not stop at the PA-10's limits)."""
    return {
        "dynamics": dynamics,
        "joint_speed_limits": None,
        "joint_torque_limits": None,
        "max_tracking_error_m": None,
        **(extra or {}),
    }


def calibrate_nm_gain(
    env_kwargs: Mapping[str, Any], target_distance_m: float, bracket: tuple[float, float] = NM_GAIN_BRACKET
) -> float:
    """The natural-motion gain ``b`` ((rad/s)/m^3) whose episode travels ``target_distance_m`` (Brent's method).

    NM-1 is natural motion at CS-1's distance; the distance grows with ``b``, so the root
    is unique in the bracket.

    Raises:
        NmGymError: the bracket does not contain the target.
    """

    def excess(b: float) -> float:
        return run_case(env_kwargs, NaturalMotion(b)).figures["distance_m"] - target_distance_m

    lo, hi = bracket
    f_lo, f_hi = excess(lo), excess(hi)
    if f_lo * f_hi > 0.0:
        raise NmGymError(
            f"NM's distance at b = {lo} and {hi} does not bracket {target_distance_m} m ({f_lo:+.4g}, {f_hi:+.4g} m off)"
        )
    return float(brentq(excess, lo, hi, xtol=NM_GAIN_XTOL))


def near_p_window(
    result: CaseResult, ramp_time_s: float, duration_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Joint 1's (S1's) gravity-removed torque over time and the mask of the near-singularity window.

    The window: the wrist centre within :data:`NEAR_P_WRIST_DISTANCE_M` of the S1 axis while
    ``ramp_time_s <= t <= duration_s - ramp_time_s`` (the ramp at full rate). At every physics
    step where the dense samples are recorded (the wrist distance interpolated in time from
    the control steps), else at the control steps.

    Returns:
        ``(time_s, torque_nm, near)``, each (n,).
    """
    s = result.series
    t, torque, wrist = s.time_s, s.joint_torque_gravity_removed_nm[:, 0], s.wrist_axis_distance_m
    if result.dense is not None:
        t, torque = result.dense.time_s, result.dense.joint_torque_gravity_removed_nm[:, 0]
        wrist = np.interp(t, s.time_s, s.wrist_axis_distance_m)
    near = (wrist <= NEAR_P_WRIST_DISTANCE_M) & (t >= ramp_time_s) & (t <= duration_s - ramp_time_s)
    return t, torque, near


def joint1_spread_near_p(result: CaseResult, ramp_time_s: float, duration_s: float) -> dict[str, float]:
    """Joint 1's (S1's) gravity-removed torque near the singularity, at full rate: its spread (N m).

    The window of :func:`near_p_window` (dense samples where recorded).

    Returns:
        ``std_nm``, ``peak_to_peak_nm``, ``peak_abs_nm`` and ``samples`` of the window, and the
        whole episode's ``std_all_nm`` (at the control steps) for scale.
    """
    _, torque, near = near_p_window(result, ramp_time_s, duration_s)
    window = torque[near]
    std_all = float(np.std(result.series.joint_torque_gravity_removed_nm[:, 0]))
    if window.size == 0:
        return {
            "std_nm": math.nan,
            "peak_to_peak_nm": math.nan,
            "peak_abs_nm": math.nan,
            "samples": 0,
            "std_all_nm": std_all,
        }
    return {
        "std_nm": float(np.std(window)),
        "peak_to_peak_nm": float(np.ptp(window)),
        "peak_abs_nm": float(np.abs(window).max()),
        "samples": int(window.size),
        "std_all_nm": std_all,
    }


def case_report(
    dynamics: str, extra: Mapping[str, Any] | None = None, *, nm_gain: float | None = None, dense: bool = True
) -> dict[str, Any]:
    """CS-1 and NM-1 in ``dynamics``: their figures, NM-1's calibrated gain and the study's comparisons.

    Args:
        dynamics: one of :data:`nm_gym.params.DYNAMICS_MODES`.
        extra: more env keyword arguments (e.g. ``servo_bandwidth_hz``, ``model_error``).
        nm_gain: NM-1's ``b``; None calibrates it to CS-1's distance in this mode.
        dense: take joint 1's spread over every physics step (the physics modes).
    """
    kwargs = study_env_kwargs(dynamics, extra)
    params = EnvParams.from_kwargs(kwargs)
    cs1 = run_case(kwargs, ConstantSpeed(CS1_RATE_RAD_S), dense=dense)
    b = calibrate_nm_gain(kwargs, cs1.figures["distance_m"]) if nm_gain is None else float(nm_gain)
    nm1 = run_case(kwargs, NaturalMotion(b), dense=dense)
    ramp = params.ramp_time if params.ramp else 0.0
    spreads = {name: joint1_spread_near_p(r, ramp, params.duration) for name, r in (("cs1", cs1), ("nm1", nm1))}
    per_joint = {
        name: np.abs(r.series.joint_speed_rad_s).max(axis=0).tolist() for name, r in (("cs1", cs1), ("nm1", nm1))
    }
    return {
        "dynamics": dynamics,
        "env_kwargs": {k: v for k, v in kwargs.items() if k != "dynamics"},
        "nm1_gain": b,
        "cs1": cs1.figures,
        "nm1": nm1.figures,
        "peak_joint_speed_ratio_nm1_over_cs1": nm1.figures["peak_joint_speed_rad_s"]
        / cs1.figures["peak_joint_speed_rad_s"],
        "peak_joint_speeds_per_joint_rad_s": per_joint,
        "joint1_torque_near_p": spreads,
        "joint1_spread_ratio_nm1_over_cs1": spreads["nm1"]["std_nm"] / spreads["cs1"]["std_nm"],
    }


def format_report(report: Mapping[str, Any]) -> str:
    """The report of :func:`case_report` as lines of text."""
    lines = [
        f"dynamics={report['dynamics']}  {json.dumps(report['env_kwargs'])}  NM-1 b = {report['nm1_gain']:.6g} (rad/s)/m^3"
    ]
    head = f"{'case':5} {'distance m':>10} {'peak qdot rad/s':>16} {'peak tau N m':>13} {'peak tau-g N m':>15} {'work J':>9} {'peak error mm':>14}"
    lines.append(head)
    for name in ("cs1", "nm1"):
        f = report[name]
        gravity_removed = f.get("peak_joint_torque_gravity_removed_nm", f["peak_joint_torque_nm"])
        lines.append(
            f"{name.upper():5} {f['distance_m']:10.4f} {f['peak_joint_speed_rad_s']:11.4f} ({f['peak_joint_speed_joint']}) "
            f"{f['peak_joint_torque_nm']:8.3f} ({f['peak_joint_torque_joint']}) {gravity_removed:15.3f} {f['work_j']:9.3f} "
            f"{1e3 * f['max_tracking_error_m']:14.4f}"
        )
    lines.append(
        f"NM-1 / CS-1 peak joint speed: {report['peak_joint_speed_ratio_nm1_over_cs1']:.3f} (the study: about 1/3)"
    )
    spreads = report["joint1_torque_near_p"]
    lines.append(
        f"S1 torque (gravity removed) near P at full rate: CS-1 std {spreads['cs1']['std_nm']:.4f} N m, p-p {spreads['cs1']['peak_to_peak_nm']:.4f} N m; "
        f"NM-1 std {spreads['nm1']['std_nm']:.4f} N m, p-p {spreads['nm1']['peak_to_peak_nm']:.4f} N m; "
        f"NM-1 / CS-1 std {report['joint1_spread_ratio_nm1_over_cs1']:.3f} (the study: NM's steadier)"
    )
    return "\n".join(lines)


# -- the speed check -------------------------------------------------------------------------------
def servo_workload(**env_kwargs: Any) -> Callable[[], int]:
    """One step of the servo env per call (``gym.make`` of the configurable id, ``dynamics="velocity_servo"``).

    The factory :func:`nm_gym.benchmark.register_workload` takes, so ``nm-gym bench`` prints
    the servo env next to Pusher-v5::

        python -c "import sys; from nm_gym import benchmark, physics_study as s; \\
            benchmark.register_workload('velocity_servo', s.servo_workload); \\
            sys.exit(benchmark.main(['--sizes', '1', '--memory', '0', '--no-plugins']))"
    """
    env = gym.make("nm_gym/PA10CircleTracking-v1", **{"dynamics": "velocity_servo", **env_kwargs})
    return single_env_workload(env, smooth_actions(1)[:, 0])


def bench(steps: int = 2000, rounds: int = 7, env_kwargs: Mapping[str, Any] | None = None) -> dict[str, float]:
    """Steps per CPU second of the servo env, the kinematic env and Pusher-v5, in interleaved rounds (medians).

    Returns:
        ``velocity_servo``, ``kinematic``, ``pusher`` (steps/s) and ``servo_over_pusher``.

    Raises:
        NmGymError: Gymnasium's MuJoCo envs are missing (the ``bench`` extra).
    """
    try:
        pusher = gym.make(PUSHER_ID)
    except (gym.error.DependencyNotInstalled, ModuleNotFoundError) as exc:
        raise NmGymError(f"the speed check steps {PUSHER_ID}: pip install 'nm-gym[bench]' ({exc})") from exc
    workloads = {
        "velocity_servo": servo_workload(**dict(env_kwargs or {})),
        "kinematic": single_env_workload(gym.make("nm_gym/PA10CircleTracking-v1"), smooth_actions(1)[:, 0]),
        "pusher": single_env_workload(
            pusher, np.random.default_rng(0).uniform(-2.0, 2.0, size=(ACTION_STEPS, 7)).astype(np.float32)
        ),
    }
    for work in workloads.values():
        work()  # warm up
    out = median_rates(workloads, steps=steps, rounds=rounds)
    out["servo_over_pusher"] = out["velocity_servo"] / out["pusher"]
    return out


# -- command line ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m nm_gym.physics_study", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--dynamics",
        nargs="+",
        choices=DYNAMICS_MODES,
        default=["velocity_servo"],
        help="the modes to run CS-1 and NM-1 in",
    )
    parser.add_argument(
        "--env-kwargs",
        default="",
        help="more env keyword arguments, a JSON object (e.g. '{\"servo_bandwidth_hz\": 100}')",
    )
    parser.add_argument(
        "--nm-gain",
        type=float,
        default=None,
        help="NM-1's b ((rad/s)/m^3); default: calibrated to CS-1's distance in each mode",
    )
    parser.add_argument("--json", default="", help="also write the reports to this JSON file")
    parser.add_argument("--force", action="store_true", help="replace an existing --json file")
    parser.add_argument("--bench", action="store_true", help="time the servo env against Pusher-v5 instead")
    parser.add_argument("--bench-steps", type=int, default=2000, help="steps per configuration per round (--bench)")
    parser.add_argument("--bench-rounds", type=int, default=7, help="interleaved rounds, the median reported (--bench)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Print the reports (or the speed check); exit 2 on bad input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        extra = parse_env_kwargs(args.env_kwargs)
        if args.json:
            check_output_file("--json", args.json)
            refuse_existing("--json", args.json, args.force)
        if args.bench:
            if not (1 <= args.bench_steps <= 1_000_000 and 1 <= args.bench_rounds <= 100):
                raise NmGymError(
                    f"--bench-steps must lie in [1, 1e6] and --bench-rounds in [1, 100], got {args.bench_steps}, {args.bench_rounds}"
                )
            rates = bench(args.bench_steps, args.bench_rounds, extra)
            print(
                f"steps per CPU second (median of {args.bench_rounds} interleaved rounds x {args.bench_steps} steps): "
                f"velocity_servo {rates['velocity_servo']:.0f}, kinematic {rates['kinematic']:.0f}, {PUSHER_ID} {rates['pusher']:.0f}; "
                f"servo / Pusher {rates['servo_over_pusher']:.2f} (target 0.5)"
            )
            if args.json:
                write_results(args.json, {"bench": rates}, STUDY_FILE_DIGITS)
            return 0
        reports = []
        for dynamics in args.dynamics:
            report = case_report(dynamics, extra, nm_gain=args.nm_gain)
            reports.append(report)
            print(format_report(report))
            print()
    except NmGymError as exc:
        parser.error(str(exc))
    if args.json:
        write_results(args.json, {"reports": reports}, STUDY_FILE_DIGITS)
    return 0


if __name__ == "__main__":
    sys.exit(main())
