"""Natural motion at the shoulder singularity P: which kind of point P is, and what the arm does there.

``python -m nm_gym.baselines.nm_at_p --out results/`` writes ``nm_at_p.json`` (the numbers of
docs/singularity.md) and ``nm_at_p.png`` (det J, path rate and joint speeds against time near
P) and prints a table.

Theory (Nenchev, Tsumaki and Uchiyama, IJRR 19(2), 2000; docs/singularity.md): natural motion
``qbar_dot = b n_bar``, ``n_bar = [adj(J) t*; det J]``, has an equilibrium where ``n_bar = 0``.
At a singular pose that is the case exactly when ``adj(J) t* = 0``, i.e. when the tangent lies
in the range of J (a *critical* point); otherwise (``adj(J) t* != 0``, a *non-critical* point)
the joints pass through, det J changes sign and the path rate ``b det J`` reverses. For each
approach below the command follows the path by IK continuation (tip orientation held) to
just before P, evaluates ``adj(J) t*`` there, finds the singular pose at P on the arrival
branch (S1 extrapolated from the approach, the other joints by Gauss-Newton) and classifies
it with :func:`nm_gym.ik.singular_point_kind`; and, for contrast, the pose at P with S1 turned
by 90 degrees (the same tip pose: at P, S1 turns the wrist centre about itself).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, cast

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from nm_gym.baselines.calibrate import calibrate_nm_gain
from nm_gym.baselines.results import ResultSet, round_keys
from nm_gym.benchmarks import STUDY_CS_RATE_RAD_S
from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError, UnreachablePathError
from nm_gym.ik import singular_point_kind
from nm_gym.kinematics import PA10Kinematics, orientation_error, solve_ik
from nm_gym.model import ACTIVE_JOINT_NAMES, HOME_QPOS_DEG, active_index, load_model
from nm_gym.outputs import check_output_dir
from nm_gym.params import DEFAULT_RADIUS_M, EnvParams
from nm_gym.path import CirclePath, EllipsePath
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.progress import progress_iter
from nm_gym.rollout import Policy, TimeSeries, make_env, rollout

# Path distances before P (Metres) at which adj(J) t* is reported.
APPROACH_DISTANCES_M = (1e-2, 1e-3, 1e-4)
# IK continuation: at most this much path (Metres) per Newton solve.
_CONTINUATION_STEP_M = 5e-4
# The approaches start this far along the path from P (Metres) ...
_APPROACH_LENGTH_M = 0.12
# ... and the ellipses' ratios (semi-axis along y_a over the radius along x_a).
ELLIPSE_RATIOS = (0.7, 1.3)
# S1 offset (rad) of the contrasting pose at P.
_TURNED_S1_RAD = math.pi / 2


@dataclass(frozen=True)
class Approach:
    """A path that reaches P at ``s = 0`` from ``s < 0``, in the study's circle frame.

    Attributes:
        name: label.
        position: ``s -> x_d(s)`` (3,), base frame (Metres).
        tangent: ``s -> t*(s) = [d x_d / ds; 0]`` (6,).
        speed_at_p_m: ``|d x_d / ds|`` at P (Metres per unit of s), to turn distances into s.
        s_start: where the approach begins (``s_start < 0``).
    """

    name: str
    position: Callable[[float], NDArray[np.float64]]
    tangent: Callable[[float], NDArray[np.float64]]
    speed_at_p_m: float
    s_start: float


def approaches(path: EllipsePath) -> list[Approach]:
    """The circle and ellipses through P (tangent ``y_a`` there) and straight lines along ``x_a``, ``y_a``.

    The curved paths are the study's circle moved along ``x_a`` until it passes through P
    (``singular_distance_m = 0``), ``x_d(s) = P + r ((cos s - 1) x_a + k sin s y_a)`` with
    ``k = 1`` (circle) or an ellipse ratio; they arrive from ``s < 0``, the side the study's
    circle starts towards.
    """
    p, (x_a, y_a) = path.singular_point_m, (path.rot_base_circle[:, 0], path.rot_base_circle[:, 1])
    r = path.radius_m
    zero3 = np.zeros(3)

    def curve(k: float) -> tuple[Callable[[float], NDArray[np.float64]], Callable[[float], NDArray[np.float64]]]:
        return (
            lambda s: p + r * ((math.cos(s) - 1.0) * x_a + k * math.sin(s) * y_a),
            lambda s: np.concatenate((r * (-math.sin(s) * x_a + k * math.cos(s) * y_a), zero3)),
        )

    def line(
        e: NDArray[np.float64],
    ) -> tuple[Callable[[float], NDArray[np.float64]], Callable[[float], NDArray[np.float64]]]:
        return (lambda s: p + s * e, lambda s: np.concatenate((e, zero3)))

    out = [Approach("circle", *curve(1.0), r, -_APPROACH_LENGTH_M / r)]
    out += [Approach(f"ellipse {k:g}", *curve(k), k * r, -_APPROACH_LENGTH_M / (k * r)) for k in ELLIPSE_RATIOS]
    out += [
        Approach("line along x_a", *line(x_a), 1.0, -_APPROACH_LENGTH_M),
        Approach("line along y_a", *line(y_a), 1.0, -_APPROACH_LENGTH_M),
    ]
    return out


def move_tip(
    kin: PA10Kinematics,
    q: NDArray[np.float64],
    start: NDArray[np.float64],
    end: NDArray[np.float64],
    rot: NDArray[np.float64],
) -> NDArray[np.float64]:
    """IK continuation of the tip along the segment ``start -> end`` (base frame, Metres), orientation ``rot``."""
    n = max(1, math.ceil(float(np.linalg.norm(end - start)) / _CONTINUATION_STEP_M))
    for u in np.linspace(0.0, 1.0, n + 1)[1:]:
        q = solve_ik(kin, (1.0 - u) * start + u * end, rot, q)
    return q


def pose_at_p_with_s1(
    kin: PA10Kinematics, p: NDArray[np.float64], rot: NDArray[np.float64], q_near: NDArray[np.float64], s1_rad: float
) -> NDArray[np.float64]:
    """The pose with the tip at P (orientation ``rot``) and S1 fixed: Gauss-Newton on the other five joints.

    At P the wrist centre is on the S1 axis, so every S1 has such a pose (the wrist undoes
    the turn); the six equations in five unknowns are consistent there.

    Raises:
        UnreachablePathError: no convergence to 1e-12 in 50 iterations.
    """
    q = np.array(q_near, dtype=np.float64)
    q[0] = s1_rad
    for _ in range(50):
        kin.set_qpos(q)
        err = np.concatenate((p - kin.tip_position, orientation_error(kin.tip_rotation, rot)))
        if np.max(np.abs(err)) < 1e-12:
            return q
        q[1:] += np.linalg.lstsq(kin.jacobian()[:, 1:], err, rcond=None)[0]
    raise UnreachablePathError(
        f"no pose at P with S1 = {math.degrees(s1_rad):.3f} deg (error {np.max(np.abs(err)):.2e})"
    )


@dataclass(frozen=True)
class ApproachResult:
    """Natural motion's view of P along one approach (docs/singularity.md, table).

    Attributes:
        name: the approach.
        distances_m: path distances before P (Metres).
        det_j_m3: det J at those distances (m^3).
        adj_t_star_norm: ``|adj(J) t*|`` there, with ``t*`` per metre of path (m^3 rad^-1 ... the
            joint rates per unit b per m/s of tip speed: (rad/s)/((rad/s)/m^3)/(m/s)).
        alignment: :attr:`nm_gym.ik.SingularPoint.alignment` there.
        s1_at_p_deg: S1 of the arrival branch at P (Degrees).
        kind_at_p: the kind of P on the arrival branch.
        alignment_at_p: its alignment (0 at a critical point, to the extrapolation's accuracy).
        adj_t_star_norm_at_p: ``|adj(J) t*|`` at P on the arrival branch.
        turned_kind, turned_alignment, turned_adj_t_star_norm: the same at P with S1 turned by 90 deg.
    """

    name: str
    distances_m: list[float]
    det_j_m3: list[float]
    adj_t_star_norm: list[float]
    alignment: list[float]
    s1_at_p_deg: float
    kind_at_p: str
    alignment_at_p: float
    adj_t_star_norm_at_p: float
    turned_kind: str
    turned_alignment: float
    turned_adj_t_star_norm: float


def analyse_approach(
    kin: PA10Kinematics, path: EllipsePath, q0_rad: NDArray[np.float64], approach: Approach
) -> ApproachResult:
    """Follow ``approach`` to P from the study's pose ``q0_rad`` and classify P (module docstring)."""
    rot = path.rot_base_tip
    q = move_tip(kin, np.array(q0_rad, dtype=np.float64), path.position(0.0), approach.position(approach.s_start), rot)
    s_now = approach.s_start
    # Distances in decreasing order, then two close points for extrapolating S1 to P.
    fine = (2e-6, 1e-6)
    stops = [-d / approach.speed_at_p_m for d in (*APPROACH_DISTANCES_M, *fine)]
    dets, norms, aligns, s1 = [], [], [], []
    for s_stop in stops:
        n = max(1, math.ceil((s_stop - s_now) * approach.speed_at_p_m / _CONTINUATION_STEP_M))
        for s in np.linspace(s_now, s_stop, n + 1)[1:]:
            q = solve_ik(kin, approach.position(float(s)), rot, q)
        s_now = s_stop
        kin.set_qpos(q)
        point = singular_point_kind(kin.jacobian(), approach.tangent(s_stop) / approach.speed_at_p_m)
        dets.append(point.det_j)
        norms.append(float(np.linalg.norm(point.adj_t_star)))
        aligns.append(point.alignment)
        s1.append(float(q[0]))
    # S1 is smooth in the distance along the arrival branch: linear extrapolation to 0.
    s1_p = 2.0 * s1[-1] - s1[-2]
    t_p = approach.tangent(0.0) / approach.speed_at_p_m
    p = approach.position(0.0)
    q_p = pose_at_p_with_s1(kin, p, rot, q, s1_p)
    kin.set_qpos(q_p)
    at_p = singular_point_kind(kin.jacobian(), t_p)
    q_t = pose_at_p_with_s1(kin, p, rot, q_p, s1_p + _TURNED_S1_RAD)
    kin.set_qpos(q_t)
    turned = singular_point_kind(kin.jacobian(), t_p)
    k = len(APPROACH_DISTANCES_M)
    return ApproachResult(
        approach.name,
        list(APPROACH_DISTANCES_M),
        dets[:k],
        norms[:k],
        aligns[:k],
        math.degrees(s1_p),
        at_p.kind,
        at_p.alignment,
        float(np.linalg.norm(at_p.adj_t_star)),
        turned.kind,
        turned.alignment,
        float(np.linalg.norm(turned.adj_t_star)),
    )


def study_setup() -> tuple[PA10Kinematics, EllipsePath, NDArray[np.float64]]:
    """The 6R kinematics, the study's circle and its initial pose (active joints, Radians)."""
    kin = PA10Kinematics(load_model(lock_s3=True))
    q0 = np.deg2rad(np.array(HOME_QPOS_DEG, dtype=np.float64))[active_index()]
    return kin, CirclePath.from_joint_angles(kin, q0, DEFAULT_RADIUS_M), np.asarray(q0, dtype=np.float64)


def analyse_all() -> list[ApproachResult]:
    """:func:`analyse_approach` for every one of :func:`approaches`."""
    kin, path, q0 = study_setup()
    return [analyse_approach(kin, path, q0, a) for a in approaches(path)]


# -- the env near P ---------------------------------------------------------------------------------
# The runs: (label, inverse_kinematics, policy "cs" (a path rate) | "nm" (b det J from the
# observation) | "gain" (a constant b, the adjugate mode's action)).
RUNS: tuple[tuple[str, str, str], ...] = (
    ("NM (adjugate)", "adjugate", "gain"),
    ("NM (exact)", "exact", "nm"),
    ("CS (exact)", "exact", "cs"),
    ("CS (dls)", "dls", "cs"),
)
# Closest approaches (Metres); None is the study's circle (the env's default).
RUN_D_M: tuple[float | None, ...] = (None, 1e-3, 0.0)
# Every run starts opposite P and heads for it (as nm_gym.baselines.singular_sweep).
START_PHASE_RAD = math.pi
OUTPUT_NAMES = ("nm_at_p.json", "nm_at_p.png")
REQUIRED_ENV_ARGS = ("inverse_kinematics", "singular_distance_m", "start_phase_rad", "max_nm_gain")


class ConstantGain:
    """A constant action: ``b`` ((rad/s)/m^3) in the adjugate mode, via the env's own map."""

    def __init__(self, env: Any, gain: float) -> None:
        self.action = np.asarray(getattr(env, "unwrapped", env).rate_to_action(gain), dtype=np.float32)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[NDArray[np.float32], None]:
        return self.action.copy(), None


def env_kwargs(
    d_m: float | None, inverse_kinematics: str, *, b: float, duration_s: float, ramp_time_s: float
) -> dict[str, Any]:
    """The env of one run: speed and torque limits off (peaks are what is measured), the
    singular, position and tracking-error ends on; ``max_nm_gain = 2 b`` (action 0 is ``b``)."""
    kw: dict[str, Any] = {
        "inverse_kinematics": inverse_kinematics,
        "start_phase_rad": START_PHASE_RAD,
        "duration": duration_s,
        "ramp_time": ramp_time_s,
        "joint_speed_limits": None,
        "joint_torque_limits": None,
        "max_nm_gain": 2.0 * b,
    }
    if d_m is not None:
        kw["singular_distance_m"] = d_m
    return kw


def run_episode(kwargs: Mapping[str, Any], policy_kind: str, value: float) -> tuple[dict[str, Any], Any]:
    """One episode; its metrics, how it ended, and its time series."""
    env = make_env(kwargs)
    try:
        if policy_kind == "cs":
            policy: Policy = ConstantSpeed.from_env(env, value)
        elif policy_kind == "nm":
            policy = NaturalMotion.from_env(env, value)
        else:
            policy = ConstantGain(env, value)
        episode = rollout(env, policy, record_series=True)
        base = cast(PA10CircleTrackingEnv, env.unwrapped)
        q_star_end = float(base.tracker.q_star_rad)
        q_end, limits = base.tracker.q_rad, base.joint_range_rad
        outside = [ACTIVE_JOINT_NAMES[i] for i in range(len(q_end)) if not limits[i, 0] <= q_end[i] <= limits[i, 1]]
        path_distance = float(base.path.distance_m(2.0 * math.pi)) if hasattr(base.path, "distance_m") else None
    finally:
        env.close()
    m = episode.metrics
    row: dict[str, Any] = {k: v for k, v in asdict(m).items() if isinstance(v, (int, float, bool, str)) or v is None}
    row["ended"] = next((flag for flag in LIMIT_FLAGS if getattr(m, flag, False)), "duration")
    row["lap_m"] = path_distance
    # Where the run ended on the path; P is at q* = 2 pi on the paths through or near it.
    row["q_star_end_rad"] = q_star_end
    row["path_angle_to_p_rad"] = 2.0 * math.pi - q_star_end
    row["joints_outside_limits"] = outside
    return row, episode.series


@dataclass
class NmAtPSettings:
    """One run of the command (saved in the JSON).

    Attributes:
        b: NM's gain ((rad/s)/m^3); None: NM-1's, calibrated on the study's task.
        cs_rate_rad_s: CS's path rate (rad/s): the study's CS-1.
        duration_s, ramp_time_s: episode length and ramps (Seconds).
        d_m: closest approaches of the runs (Metres; None: the study's circle).
    """

    b: float | None = None
    cs_rate_rad_s: float = STUDY_CS_RATE_RAD_S
    duration_s: float = EnvParams().duration
    ramp_time_s: float = EnvParams().ramp_time
    d_m: tuple[float | None, ...] = RUN_D_M


def run_all(
    settings: NmAtPSettings, progress: Callable[[Any], Any] = lambda x: x
) -> tuple[list[dict[str, Any]], dict[tuple[str, float | None], Any]]:
    """Every run of :data:`RUNS` at every ``d``; rows and the time series by (label, d)."""
    if settings.b is None:
        settings.b = calibrate_nm_gain("NM-1")
    rows, series = [], {}
    jobs = [(label, ik, kind, d) for d in settings.d_m for label, ik, kind in RUNS]
    for label, ik, kind, d in progress(jobs):
        kw = env_kwargs(d, ik, b=settings.b, duration_s=settings.duration_s, ramp_time_s=settings.ramp_time_s)
        value = settings.cs_rate_rad_s if kind == "cs" else settings.b
        row, ts = run_episode(kw, kind, value)
        rows.append({"run": label, "inverse_kinematics": ik, "d_m": d, "env_kwargs": kw, **row})
        series[(label, d)] = ts
    return rows, series


def plot_near_p(series: Mapping[str, Any], title: str) -> Figure:
    """|det J| (log axis, sign by colour), path rate and joint speeds against time, one column per run.

    Args:
        series: run label -> :class:`nm_gym.rollout.TimeSeries`.
        title: the figure's title.
    """
    fig = Figure(figsize=(4.2 * len(series), 7.5), layout="constrained")
    axes = fig.subplots(3, len(series), sharex="col", squeeze=False)
    for col, (label, ts) in enumerate(series.items()):
        ax_det, ax_rate, ax_speed = axes[:, col]
        # |det J| on a log axis: natural motion's exponential approach to P is a straight line,
        # a crossing of det J = 0 a dip (the sign is marked by the colour).
        det = np.asarray(ts.det_j_m3)
        ax_det.semilogy(ts.time_s, np.where(det > 0.0, det, np.nan), color="k", label="det J > 0")
        ax_det.semilogy(ts.time_s, np.where(det < 0.0, -det, np.nan), color="tab:red", label="det J < 0")
        ax_det.set_title(label)
        ax_rate.plot(ts.time_s, ts.path_rate_rad_s, color="tab:blue")
        ax_rate.axhline(0.0, color="0.6", lw=0.8)
        for j, name in enumerate(ACTIVE_JOINT_NAMES):
            ax_speed.plot(ts.time_s, np.abs(ts.joint_speed_rad_s[:, j]), label=name, lw=1.0)
        ax_speed.set_xlabel("time [s]")
        if col == 0:
            ax_det.set_ylabel("|det J| [m$^3$]")
            ax_det.legend(fontsize="small")
            ax_rate.set_ylabel("path rate $\\dot q^*$ [rad/s]")
            ax_speed.set_ylabel("|joint speed| [rad/s]")
            ax_speed.legend(fontsize="small", ncol=2)
    fig.suptitle(title)
    return fig


def theory_table(results: Sequence[ApproachResult]) -> str:
    """The approach table of docs/singularity.md (Markdown)."""
    head = "| approach | " + " | ".join(f"adj(J) t* at {d * 1e3:g} mm" for d in APPROACH_DISTANCES_M)
    head += " | J^-1 t* at 0.1 mm [rad/m] | S1 at P [deg] | P on the arrival branch (alignment) | P with S1 + 90 deg (alignment, adj(J) t*) |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in results:
        cells = [f"{v:.3g}" for v in r.adj_t_star_norm]
        cells.append(f"{r.adj_t_star_norm[-1] / abs(r.det_j_m3[-1]):.3g}")
        cells += [
            f"{r.s1_at_p_deg:.3f}",
            f"{r.kind_at_p} ({r.alignment_at_p:.1e})",
            f"{r.turned_kind} ({r.turned_alignment:.3f}, {r.turned_adj_t_star_norm:.3g})",
        ]
        lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def runs_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The runs (Markdown): peaks, tracking error and how each ended."""
    lines = [
        "| run | d [m] | distance [m] | 2 pi - q* at the end (P at 2 pi) [rad] | peak joint speed [rad/s] | peak joint torque [N m] | max tracking error [m] | min abs(det J) [m^3] | ended (at [s]) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        d = "study" if r["d_m"] is None else f"{r['d_m']:g}"
        lines.append(
            f"| {r['run']} | {d} | {r['distance_m']:.4g} | {r['path_angle_to_p_rad']:.3g} | {r['peak_joint_speed_rad_s']:.4g} | "
            f"{r['peak_joint_torque_nm']:.4g} | {r['max_tracking_error_m']:.3g} | {r['min_abs_det_j']:.3g} | {r['ended']}{' ' + ','.join(r['joints_outside_limits']) if r['joints_outside_limits'] else ''} ({r['duration_s']:.2f}) |"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.nm_at_p",
        description="Which kind of point the shoulder singularity P is for natural motion, and what NM, CS and DLS do there.",
    )
    parser.add_argument("--out", default="results", help="directory for nm_at_p.json and nm_at_p.png (default results)")
    parser.add_argument("--b", type=float, default=None, help="NM's gain ((rad/s)/m^3; default: NM-1's, calibrated)")
    parser.add_argument("--duration", type=float, default=EnvParams().duration, help="episode length (s)")
    parser.add_argument("--ramp-time", type=float, default=EnvParams().ramp_time, help="ramp at each end (s)")
    parser.add_argument(
        "--theory-only", action="store_true", help="only the approach analysis (no env runs, no figure)"
    )
    parser.add_argument("--force", action="store_true", help="replace existing results in --out that this run changes")
    return parser


# Precision of nm_at_p.json, measured by rerunning the runs with kp one ulp off and NM's b
# 1e-13 relative off, and the approach analysis from a start pose 1e-13 relative off (as
# another CPU or MuJoCo build moves them): distances, peaks and the turned pose's figures move
# by <= 2.5e-11 relative, so 6 significant digits (about 100 of them: a flip somewhere with a
# chance of ~3e-3, nm_gym.baselines.report); NOISY_KEYS' moved more (the tracking error
# 1.4e-7, adj(J) t* and the alignment on the approach 1e-8, S1 at P 1e-10, the angle left to
# P 1e-10, min |det J| 6e-11, the work 2e-11) and are kept at fewer; ZERO_KEYS are zero to
# within their noise (adj(J) t* and the alignment at a critical point: 1e-13 to 1e-10) and are
# kept at absolute decimals.
NM_AT_P_DIGITS = 6
NOISY_KEYS: dict[str, int] = {
    "max_tracking_error_m": 3,
    "adj_t_star_norm": 4,
    "alignment": 4,
    "s1_at_p_deg": 6,
    "path_angle_to_p_rad": 5,
    "min_abs_det_j": 3,
    "work_j": 6,
}
ZERO_KEYS: dict[str, int] = {"adj_t_star_norm_at_p": 6, "alignment_at_p": 6}


def near_p_figure(series: Mapping[str, TimeSeries], b: float) -> tuple[dict[str, Any], Callable[[Any, dict[str, str | None]], None]]:
    """The figure of the runs through P: its data (for its digest) and the function that draws it."""
    title = f"The path through P (d = 0), from the opposite side; NM's b = {b:.4g} (rad/s)/m$^3$"
    data = {
        "title": title,
        "runs": {label: {"time_s": ts.time_s, "det_j_m3": ts.det_j_m3, "path_rate_rad_s": ts.path_rate_rad_s, "joint_speed_rad_s": ts.joint_speed_rad_s} for label, ts in series.items()},
    }

    def draw(path: Any, metadata: dict[str, str | None]) -> None:
        plot_near_p(series, title).savefig(path, dpi=120, format="png", metadata=metadata)

    return data, draw


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit code (2 on bad arguments or results that would change without ``--force``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        out_dir = check_output_dir("--out", args.out)
        settings = NmAtPSettings(b=args.b, duration_s=args.duration, ramp_time_s=args.ramp_time)
        if settings.b is not None and not (math.isfinite(settings.b) and settings.b > 0.0):
            raise NmGymError(f"--b must be a positive number of (rad/s)/m^3, got {settings.b!r}")
        missing = [k for k in REQUIRED_ENV_ARGS if k not in EnvParams.field_names()]
        if missing and not args.theory_only:
            raise NmGymError(f"the env lacks the arguments {missing}; use --theory-only")
        if not args.theory_only:
            EnvParams.from_kwargs(
                env_kwargs(0.0, "adjugate", b=settings.b or 1.0, duration_s=settings.duration_s, ramp_time_s=settings.ramp_time_s)
            )
    except NmGymError as exc:
        parser.error(str(exc))
    theory = analyse_all()
    print(theory_table(theory))
    doc: dict[str, Any] = {"approaches": [asdict(r) for r in theory]}
    results = ResultSet(out_dir)
    if not args.theory_only:
        n_runs = len(settings.d_m) * len(RUNS)
        rows, series = run_all(settings, lambda jobs: progress_iter(jobs, total=n_runs, desc="nm_at_p", unit="run"))
        print(runs_table(rows))
        doc["settings"] = asdict(settings)
        doc["runs"] = rows
    written_doc = results.json(OUTPUT_NAMES[0], round_keys(doc, NOISY_KEYS, ZERO_KEYS), NM_AT_P_DIGITS)
    if not args.theory_only:
        shown = {label: series[(label, 0.0)] for label, _, _ in RUNS if (label, 0.0) in series}
        data, draw = near_p_figure(shown, written_doc["settings"]["b"])
        results.figure(OUTPUT_NAMES[1], data, draw)
    try:
        results.refuse_changes(args.force)
        written = results.write()
    except NmGymError as exc:
        parser.error(str(exc))
    for path in results.paths:
        print(f"{'wrote' if path in written else 'unchanged'} {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
