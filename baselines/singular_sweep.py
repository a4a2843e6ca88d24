"""The singularity sweep: ``python -m nm_gym.baselines.singular_sweep``.

How do the scripted profiles fare as the path's closest approach ``d`` to the shoulder
singularity P shrinks from the study's 0.0702 m to 0 (the path through P)? For each
``d`` in :data:`SWEEP_D_M` and each case:

* **CS**: the study's constant path rate, 0.279 rad/s, exact resolved rate (``J^-1``);
* **CS-DLS**: the same rate with damped least squares (``inverse_kinematics="dls"``,
  the env's default damping), when the env has it;
* **NM-1**: natural motion with NM-1's ``b`` (calibrated on the study's task, distance
  matched to CS-1);
* **NM-3**: natural motion with NM-3's ``b`` (peak torque matched to CS-1's: the study's
  torque cap);
* **TO-3r**: the time-optimal profile under that cap (the study's torque cap; joint speeds
  free, as for the others) and the env's ramps
  (``nm_gym.baselines.time_optimal.ramp.ramp_aware_ceiling`` on the env's own path and
  start), run with the ramps and re-planned under a scaled cap until the run keeps the
  cap (its ``keeps_caps``). On the path through P (``d = 0``) no plan passes P (its joint
  path has det J = 0 there): the ceiling is then the plan that stops just short of P
  (``stops_at_p``) if that fits the episode.

Every run starts opposite P (``start_phase_rad = pi``) so that it heads towards P and
meets it within the episode; the study's duration and ramps; the joint speed and torque
limits off (the peaks are what is measured), the singular, position and tracking-error
ends on. Writes ``singular_sweep.json`` (every run's metrics and how it ended),
``singular_sweep.md`` (the table) and ``singular_sweep.png`` (peak joint speed and
distance against ``d``, log axes, ``d = 0`` in its own marked column) into ``--out-dir``.

``--dynamics velocity_servo`` runs the same cases with MuJoCo integrating the arm under the
velocity servos (:mod:`nm_gym.physics`; the env's servo defaults), whose torques saturate at
the PA-10's drive limits, and writes ``singular_sweep_servo.{json,md,png}``. Each run then
also reports, over every physics step, the peak torque with gravity removed (the drives'
torque less the model's gravity term at the simulated pose: the study's measured quantity)
against the cap (CS-1's peak torque in the kinematic mode), the peak tracking error of the
simulated tip, the time the drives spent saturated and whether MuJoCo found the simulation
unstable (``physics_unstable``, an end of its own). NM-1's and NM-3's ``b`` are the kinematic
calibrations, as above; NM reads det J at the simulated pose (the observation's). TO-3r is
planned and fitted kinematically, exactly as above (its plan needs the arm to move exactly
along its joint path), and the plan is replayed under the servos (``distance_kept``: the
replay's distance over the kinematic run's). ``distance_m`` is the path's in both modes:
the radius times the reference's ``q*``; the simulated tip follows it at the tracking error.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import NullLocator

from nm_gym.baselines.calibrate import calibrate_nm_gain
from nm_gym.baselines.results import ResultSet, round_keys
from nm_gym.baselines.time_optimal import Caps, TimeOptimalPlan
from nm_gym.baselines.time_optimal.policy import RampedTimeOptimalPolicy
from nm_gym.baselines.time_optimal.ramp import env_ramp_aware_ceiling
from nm_gym.benchmarks import STUDY_CS_RATE_RAD_S, cs1_peak_torque_nm
from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.outputs import check_output_dir
from nm_gym.params import EnvParams
from nm_gym.physics import PhysicsTracker, plant_model
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.progress import progress_iter
from nm_gym.rollout import EpisodeMetrics, Policy, make_env

# The study's closest approach (the wrist centre's distance to the S1 axis at its pose,
# docs/reconstruction.md), then towards and onto P (Metres).
STUDY_D_M = 0.0702
SWEEP_D_M: tuple[float, ...] = (STUDY_D_M, 0.03, 0.01, 0.003, 0.001, 0.0)
CASES: tuple[str, ...] = ("CS", "CS-DLS", "NM-1", "NM-3", "TO-3r")
# Opposite P: the start is well conditioned and the tip heads for P.
START_PHASE_RAD = math.pi
# The modes the sweep runs in (nm_gym.params.DYNAMICS_MODES; computed torque has no shipped sweep) and their files.
DYNAMICS: tuple[str, ...] = ("kinematic", "velocity_servo")
OUTPUT_NAMES_BY_DYNAMICS: dict[str, tuple[str, str, str]] = {
    "kinematic": ("singular_sweep.json", "singular_sweep.md", "singular_sweep.png"),
    "velocity_servo": ("singular_sweep_servo.json", "singular_sweep_servo.md", "singular_sweep_servo.png"),
}
OUTPUT_NAMES = OUTPUT_NAMES_BY_DYNAMICS["kinematic"]


@dataclass
class SweepSettings:
    """One sweep (saved in the JSON).

    Attributes:
        d_m: closest approaches to P (Metres), each >= 0.
        cases: a subset of :data:`CASES`.
        duration_s: episode length (Seconds).
        ramp_time_s: the quintic ramp at each end (Seconds).
        cs_rate_rad_s: CS's path rate (rad/s).
        b_nm1: NM-1's gain ((rad/s)/m^3); ``None``: calibrated on the study's task.
        b_nm3: NM-3's gain; ``None``: calibrated on the study's task.
        torque_cap_nm: TO-3r's cap (N m); ``None``: CS-1's peak torque on the study's task (in the
            kinematic mode). In the servo mode also the cap each run's gravity-removed torque is
            compared against.
        dynamics: the env's ``dynamics``, one of :data:`DYNAMICS` (TO-3r is planned kinematically in both).
    """

    d_m: tuple[float, ...] = SWEEP_D_M
    cases: tuple[str, ...] = CASES
    duration_s: float = EnvParams().duration
    ramp_time_s: float = EnvParams().ramp_time
    cs_rate_rad_s: float = STUDY_CS_RATE_RAD_S
    b_nm1: float | None = None
    b_nm3: float | None = None
    torque_cap_nm: float | None = None
    notes: dict[str, str] = field(default_factory=dict)
    dynamics: str = "kinematic"

    def __post_init__(self) -> None:
        if not self.d_m:
            raise NmGymError("--d needs at least one distance")
        for d in self.d_m:
            if not (math.isfinite(d) and d >= 0.0):
                raise NmGymError(f"every d must be a finite distance >= 0 m, got {d!r}")
        unknown = sorted(set(self.cases) - set(CASES))
        if unknown or not self.cases:
            raise NmGymError(f"--cases must be a non-empty subset of {list(CASES)}, got {list(self.cases)}")
        if self.dynamics not in DYNAMICS:
            raise NmGymError(f"--dynamics must be one of {list(DYNAMICS)}, got {self.dynamics!r}")

    @property
    def physics(self) -> bool:
        """MuJoCo simulates the arm (the servo mode)."""
        return self.dynamics != "kinematic"

    def env_kwargs(self, d_m: float, **extra: Any) -> dict[str, Any]:
        """The base env's kwargs of one run at closest approach ``d_m``.

        Raises:
            NmGymError: the env has no ``singular_distance_m``/``start_phase_rad``, or a bad value.
        """
        missing = sorted({"singular_distance_m", "start_phase_rad"} - set(EnvParams.field_names()))
        if missing:
            raise NmGymError(f"the env has no {missing} argument(s): the sweep needs them")
        kwargs = {
            "singular_distance_m": d_m,
            "start_phase_rad": START_PHASE_RAD,
            "duration": self.duration_s,
            "ramp_time": self.ramp_time_s,
            "joint_speed_limits": None,
            "joint_torque_limits": None,
            "dynamics": self.dynamics,
            **extra,
        }
        EnvParams.from_kwargs(kwargs)
        return kwargs


# The ends of an episode before its duration: the env's limit flags, and in the servo mode the simulation's instability.
END_FLAGS: tuple[str, ...] = (*LIMIT_FLAGS, "physics_unstable")


def end_of(metrics: dict[str, Any]) -> str:
    """How an episode ended: ``"completed"`` or its end flags (:data:`END_FLAGS`) joined by ``+``."""
    flags = [f for f in END_FLAGS if metrics.get(f)]
    return "+".join(flags) if flags else "completed"


# Info keys recorded besides the episode metrics, where the env reports them.
EXTRA_INFO_KEYS = ("min_wrist_axis_distance_m",)


class _PhysicsPeaks:
    """A physics mode's peaks over every physics sample: the gravity-removed torque and the tip's tracking error.

    The env's info has them at the control steps only; :meth:`PhysicsTracker.interval_samples`
    has each step's physics samples (as the env's own peak torque reads them).
    """

    def __init__(self, tracker: PhysicsTracker, reset_info: dict[str, Any]) -> None:
        self.tracker = tracker
        self.torque_nm = float(np.abs(reset_info["joint_torque_gravity_removed_nm"]).max())
        self.error_m = float(reset_info["tracking_error_m"])

    def fold(self, info: dict[str, Any]) -> None:
        """Fold the step just taken (none when it ended unstable: its samples are the failed step's)."""
        tracker = self.tracker
        samples = tracker.interval_samples()
        if samples is None or info["physics_unstable"]:
            return
        # Sample 0 is the previous step's last (folded then, or the reset's).
        gravity = tracker.interval_gravity_nm()
        self.torque_nm = max(self.torque_nm, float(np.abs(samples.tau_nm[1:] - gravity).max()))
        self.error_m = max(self.error_m, float(samples.tracking_error_m[1:].max()))


def _episode(kwargs: dict[str, Any], make_policy: Callable[[Any], Policy]) -> dict[str, Any]:
    """One episode's metrics (:class:`EpisodeMetrics`) and :data:`EXTRA_INFO_KEYS` from its last info.

    In a physics mode also ``physics_unstable`` and ``saturated_time_s`` (the last info's) and,
    over every physics sample, ``peak_joint_torque_gravity_removed_nm`` (N m) and
    ``peak_tracking_error_m`` (the simulated tip's distance to ``x_d(q*)``).
    """
    env = make_env(kwargs)
    try:
        policy = make_policy(env)
        obs, info = env.reset()
        tracker = cast(PA10CircleTrackingEnv, env.unwrapped).tracker
        peaks = _PhysicsPeaks(tracker, info) if isinstance(tracker, PhysicsTracker) else None
        n_steps, terminated, truncated = 0, False, False
        while not (terminated or truncated):
            action, _ = policy.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            n_steps += 1
            if peaks is not None:
                peaks.fold(info)
    finally:
        env.close()
    out = EpisodeMetrics.from_info(info, n_steps, terminated, truncated).to_dict()
    out.update({k: float(info[k]) for k in EXTRA_INFO_KEYS if k in info})
    if peaks is not None:
        out.update(
            physics_unstable=bool(info["physics_unstable"]),
            saturated_time_s=float(info["saturated_time_s"]),
            peak_joint_torque_gravity_removed_nm=peaks.torque_nm,
            peak_tracking_error_m=peaks.error_m,
        )
    return out


def _ceiling_run(settings: SweepSettings, d_m: float) -> tuple[TimeOptimalPlan | None, dict[str, Any]]:
    """TO-3r at ``d_m``, planned and run in the kinematic mode: the plan (None if there is none) and its run."""
    params = EnvParams.from_kwargs(settings.env_kwargs(d_m, dynamics="kinematic"))
    try:
        caps = Caps.from_params(params, joint_speed_rad_s=None, joint_torque_nm=settings.torque_cap_nm)
        planner, result = env_ramp_aware_ceiling(params, caps, keep_excess=0.0)
    except NmGymError as exc:
        return None, {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
    plan, info = result.fair  # the run that keeps the cap (re-planned under a scaled cap if needed)
    out = {
        k: float(info[k])
        for k in ("distance_m", "peak_joint_speed_rad_s", "peak_joint_torque_nm", "work_j", "max_tracking_error_m")
    }
    out.update({k: float(info[k]) for k in EXTRA_INFO_KEYS if k in info})
    out.update({flag: bool(info.get(flag, False)) for flag in LIMIT_FLAGS})
    out["duration_s"] = float(info["time_s"])
    out.update(
        planned_distance_m=plan.distance_m,
        keeps_caps=result.fair_keeps_caps,
        torque_scale=result.fitted_torque_scale,
        fit_tries=result.fit_tries,
        stops_at_p=planner.through_p and plan.end_rad >= planner.max_end_rad * (1.0 - 1e-9),
    )
    out["available"] = True
    return plan, out


def _ceiling_replay(settings: SweepSettings, d_m: float) -> dict[str, Any]:
    """TO-3r in a physics mode: the kinematic ceiling's plan replayed under the drives.

    The plan is kinematic (toppra on the inverse dynamics of the arm moving exactly along
    its joint path); the replay commands the same path rates, read off the plan at the
    reference's ``q*``. Besides the replay's figures: ``kinematic_distance_m`` (the kinematic
    run's), ``distance_kept`` (the replay's distance over it) and the plan's own figures.
    """
    plan, kinematic = _ceiling_run(settings, d_m)
    if plan is None:
        return kinematic
    out = _episode(settings.env_kwargs(d_m), lambda env: RampedTimeOptimalPolicy.from_env(plan, env))
    out.update(
        {k: kinematic[k] for k in ("planned_distance_m", "keeps_caps", "torque_scale", "fit_tries", "stops_at_p")}
    )
    out.update(kinematic_distance_m=kinematic["distance_m"], distance_kept=out["distance_m"] / kinematic["distance_m"])
    out["available"] = True
    return out


def resolve_settings(settings: SweepSettings, log: Callable[[str], None] = print) -> SweepSettings:
    """Fill in the study's gains and cap where not given (calibrated on the study's task)."""
    if settings.b_nm1 is None and "NM-1" in settings.cases:
        settings.b_nm1 = calibrate_nm_gain("NM-1")
        log(f"NM-1's b = {settings.b_nm1:.6g} (rad/s)/m^3 (calibrated on the study's task)")
    if settings.b_nm3 is None and "NM-3" in settings.cases:
        settings.b_nm3 = calibrate_nm_gain("NM-3")
        log(f"NM-3's b = {settings.b_nm3:.6g} (rad/s)/m^3 (calibrated on the study's task)")
    if settings.torque_cap_nm is None and ("TO-3r" in settings.cases or settings.physics):
        settings.torque_cap_nm = cs1_peak_torque_nm()
        log(f"the cap = CS-1's peak torque (kinematic) = {settings.torque_cap_nm:.6g} N m")
    if "CS-DLS" in settings.cases and "inverse_kinematics" not in EnvParams.field_names():
        settings.notes["CS-DLS"] = "the env has no inverse_kinematics argument yet"
    return settings


def run_case(settings: SweepSettings, case: str, d_m: float) -> dict[str, Any]:
    """One run: the case at closest approach ``d_m``; the metrics and how it ended."""
    rate = settings.cs_rate_rad_s
    if case in settings.notes:
        return {"available": False, "reason": settings.notes[case]}
    if case == "CS":
        out = _episode(settings.env_kwargs(d_m), lambda env: ConstantSpeed.from_env(env, rate))
    elif case == "CS-DLS":
        out = _episode(
            settings.env_kwargs(d_m, inverse_kinematics="dls"), lambda env: ConstantSpeed.from_env(env, rate)
        )
    elif case in ("NM-1", "NM-3"):
        b = settings.b_nm1 if case == "NM-1" else settings.b_nm3
        if b is None:
            raise NmGymError(f"{case}'s b is not set (resolve_settings calibrates it)")
        out = _episode(settings.env_kwargs(d_m), lambda env: NaturalMotion.from_env(env, b))
    else:
        out = _ceiling_replay(settings, d_m) if settings.physics else _ceiling_run(settings, d_m)[1]
        if not out["available"]:
            return out
    out["available"] = True
    return out


def run_sweep(settings: SweepSettings, progress: Callable[[Any], Any] | None = None) -> list[dict[str, Any]]:
    """Every (d, case) run, in order of d then case."""
    pairs = [(d, case) for d in settings.d_m for case in settings.cases]
    rows = []
    for d, case in (progress or (lambda x: x))(pairs):
        try:
            result = run_case(settings, case, d)
        except NmGymError as exc:  # a path the env rejects at this d: reported, not fatal
            result = {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
        rows.append({"d_m": d, "case": case, **result, "end": end_of(result) if result.get("available") else "-"})
    return rows


# -- outputs --------------------------------------------------------------------------------------
def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """The sweep as a Markdown table."""
    lines = [
        "| d [m] | case | peak joint speed [rad/s] | peak joint torque [N m] | distance [m] | max tracking error [m] "
        "| closest wrist-axis distance [m] | end | at [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not r.get("available"):
            lines.append(f"| {r['d_m']:g} | {r['case']} | - | - | - | - | - | not run: {r.get('reason', '')} | - |")
            continue
        closest = r.get("min_wrist_axis_distance_m")
        at = r.get("duration_s")
        lines.append(
            f"| {r['d_m']:g} | {r['case']} | {r['peak_joint_speed_rad_s']:.4g} | {r['peak_joint_torque_nm']:.4g} | "
            f"{r['distance_m']:.4g} | {r['max_tracking_error_m']:.3g} | {'-' if closest is None else f'{closest:.3g}'} | "
            f"{r['end']} | {'-' if at is None else f'{at:.2f}'} |"
        )
    return "\n".join(lines)


MM_PER_M = 1e3


def _at(r: dict[str, Any]) -> str:
    at = r.get("duration_s")
    return "-" if at is None else f"{at:.2f}"


def format_servo_table(rows: Sequence[dict[str, Any]], cap_nm: float) -> str:
    """The servo sweep as a Markdown table: the kinematic sweep's columns and the drives' (the module docstring)."""
    lines = [
        "| d [m] | case | peak joint speed [rad/s] | peak joint torque [N m] | peak torque, gravity removed [N m] "
        "| / cap | distance [m] | peak tracking error [mm] | drives saturated [s] | unstable "
        "| closest wrist-axis distance [m] | end | at [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if not r.get("available"):
            reason = r.get("reason", "")
            lines.append(f"| {r['d_m']:g} | {r['case']} | - | - | - | - | - | - | - | - | - | not run: {reason} | - |")
            continue
        removed = r["peak_joint_torque_gravity_removed_nm"]
        lines.append(
            f"| {r['d_m']:g} | {r['case']} | {r['peak_joint_speed_rad_s']:.4g} | {r['peak_joint_torque_nm']:.4g} | "
            f"{removed:.3g} | {removed / cap_nm:.2f} | {r['distance_m']:.4g} | "
            f"{MM_PER_M * r['peak_tracking_error_m']:.3g} | {r['saturated_time_s']:.2f} | "
            f"{'yes' if r['physics_unstable'] else 'no'} | {r['min_wrist_axis_distance_m']:.3g} | {r['end']} | {_at(r)} |"
        )
    return "\n".join(lines)


def format_replay_table(rows: Sequence[dict[str, Any]]) -> str:
    """TO-3r's kinematic plans replayed in the servo mode: the distance kept (Markdown; empty without TO-3r runs)."""
    runs = [r for r in rows if r["case"] == "TO-3r" and r.get("available")]
    if not runs:
        return ""
    lines = [
        "| d [m] | kinematic distance [m] | servo distance [m] | kept | end | at [s] |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(
            f"| {r['d_m']:g} | {r['kinematic_distance_m']:.4g} | {r['distance_m']:.4g} | {r['distance_kept']:.3f} | "
            f"{r['end']} | {_at(r)} |"
        )
    return "\n".join(lines)


def _ds(values: Sequence[tuple[float, str]]) -> str:
    return ", ".join(f"{d:g}{note}" for d, note in values) if values else "none"


def format_servo_summary(rows: Sequence[dict[str, Any]], cap_nm: float) -> str:
    """Per case, over the distances: where the drives saturated, the worst tracking, the cap, the early ends (Markdown)."""
    lines = [
        "| case | drives saturated at d [m] (for [s]) | largest peak tracking error [mm] (at d [m]) "
        "| peak torque, gravity removed / cap | unstable at d [m] | ended early at d [m] (how) |",
        "|---|---|---|---|---|---|",
    ]
    for case in dict.fromkeys(r["case"] for r in rows):
        runs = [r for r in rows if r["case"] == case and r.get("available")]
        if not runs:
            continue
        worst = max(runs, key=lambda r: r["peak_tracking_error_m"])
        ratios = [r["peak_joint_torque_gravity_removed_nm"] / cap_nm for r in runs]
        saturated = [(r["d_m"], f" ({r['saturated_time_s']:.2f})") for r in runs if r["saturated_time_s"] > 0.0]
        unstable = [(r["d_m"], "") for r in runs if r["physics_unstable"]]
        early = [(r["d_m"], f" ({r['end']})") for r in runs if r["end"] != "completed"]
        lines.append(
            f"| {case} | {_ds(saturated)} | {MM_PER_M * worst['peak_tracking_error_m']:.3g} ({worst['d_m']:g}) | "
            f"{min(ratios):.2f} to {max(ratios):.2f} | {_ds(unstable)} | {_ds(early)} |"
        )
    return "\n".join(lines)


# The figure's panels, top to bottom: (run key, axis label, scale of the key's unit to the axis's).
Panel = tuple[str, str, float]
KINEMATIC_PANELS: tuple[Panel, ...] = (
    ("peak_joint_speed_rad_s", "peak joint speed [rad/s]", 1.0),
    ("distance_m", "distance [m]", 1.0),
)
SERVO_PANELS: tuple[Panel, ...] = (
    ("peak_joint_speed_rad_s", "peak joint speed [rad/s]", 1.0),
    ("peak_joint_torque_gravity_removed_nm", "peak torque,\ngravity removed [N m]", 1.0),
    ("peak_tracking_error_m", "peak tracking error [mm]", MM_PER_M),
    ("distance_m", "distance [m]", 1.0),
)
# The panel the cap is drawn in (the servo figure).
CAP_KEY = "peak_joint_torque_gravity_removed_nm"


def sweep_figure_data(
    rows: Sequence[dict[str, Any]], panels: Sequence[Panel] = KINEMATIC_PANELS
) -> list[dict[str, Any]]:
    """What :func:`plot_sweep` draws (for its digest): each run's d, case, panels' values and how it ended."""
    keys = ("d_m", "case", "available", "end", *(key for key, _, _ in panels))
    return [{k: r.get(k) for k in keys} for r in rows]


def plot_sweep(
    rows: Sequence[dict[str, Any]],
    path: Path,
    metadata: dict[str, str | None] | None = None,
    panels: Sequence[Panel] = KINEMATIC_PANELS,
    cap_nm: float | None = None,
) -> None:
    """The panels' values against d (log axes); d = 0 in a separate, marked column.

    ``metadata``: the PNG's text entries (:func:`nm_gym.baselines.results.png_metadata`);
    ``cap_nm``: drawn as a dashed line in the :data:`CAP_KEY` panel, if there is one.
    """
    cases = list(dict.fromkeys(r["case"] for r in rows if r.get("available")))  # cases not run stay out of the legend
    d_ticks = sorted({r["d_m"] for r in rows if r["d_m"] > 0.0}, reverse=True)
    fig = Figure(figsize=(8.0, 0.5 + 3.0 * len(panels)))
    axes = fig.subplots(
        len(panels), 2, gridspec_kw={"width_ratios": [6, 1], "wspace": 0.05}, sharey="row", squeeze=False
    )
    for row_axes, (key, label, scale) in zip(axes, panels, strict=True):
        log_ax, zero_ax = row_axes
        for case in cases:
            runs = [r for r in rows if r["case"] == case and r.get("available")]
            pos = [(r["d_m"], scale * r[key], r["end"] == "completed") for r in runs if r["d_m"] > 0.0]
            (line,) = log_ax.plot([p[0] for p in pos], [p[1] for p in pos], "-", label=case)
            colour = line.get_color()
            for d, v, ok in pos:
                log_ax.plot(d, v, "o" if ok else "x", color=colour, markerfacecolor=colour if ok else "none")
            for r in runs:
                if r["d_m"] == 0.0:
                    ok = r["end"] == "completed"
                    zero_ax.plot(0.0, scale * r[key], "o" if ok else "x", color=colour)
        if key == CAP_KEY and cap_nm is not None:
            for ax in row_axes:
                ax.axhline(cap_nm, color="k", ls="--", lw=1.0)
            log_ax.text(d_ticks[0] if d_ticks else 1.0, cap_nm, " the cap", va="bottom", fontsize=8)
        log_ax.set_xscale("log")
        log_ax.set_yscale("log")
        log_ax.set_ylabel(label)
        log_ax.set_xticks(d_ticks)
        log_ax.set_xticklabels([f"{d:g}" for d in d_ticks])
        log_ax.xaxis.set_minor_locator(NullLocator())
        log_ax.invert_xaxis()  # towards P, left to right
        log_ax.grid(True, which="both", alpha=0.3)
        zero_ax.set_xticks([0.0])
        zero_ax.set_xticklabels(["0"])
        zero_ax.set_xlim(-1.0, 1.0)
        zero_ax.grid(True, which="both", alpha=0.3)
        # The break between the log axis and d = 0.
        for ax, x in ((log_ax, 1.0), (zero_ax, 0.0)):
            kw = {"transform": ax.transAxes, "color": "k", "clip_on": False, "lw": 1.0}
            ax.plot([x - 0.015, x + 0.015], [-0.02, 0.02], **kw)
            ax.plot([x - 0.015, x + 0.015], [0.98, 1.02], **kw)
        log_ax.spines["right"].set_visible(False)
        zero_ax.spines["left"].set_visible(False)
        zero_ax.tick_params(left=False)
    axes[-1][0].set_xlabel("closest approach of the path to P, d [m]")
    axes[-1][1].set_xlabel("d = 0\n(through P)")
    axes[0][0].legend(fontsize=8, loc="upper left")
    axes[0][0].set_title("o: ran its duration; x: ended on a limit flag", fontsize=9)
    fig.savefig(path, dpi=120, bbox_inches="tight", format="png", metadata=metadata)


def _dls_defaults() -> dict[str, Any]:
    """The env's default DLS settings (empty where the env has none)."""
    defaults = EnvParams().to_kwargs()
    return {k: defaults[k] for k in ("dls_damping", "dls_threshold_m3") if k in defaults}


def _floats(name: str, text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError as exc:
        raise NmGymError(f"{name} must be comma-separated numbers, got {text!r}") from exc
    if len(values) > MAX_DISTANCES:
        raise NmGymError(f"{name} takes at most {MAX_DISTANCES} distances, got {len(values)}")
    return values


# Precision of singular_sweep.json (measured by rerunning with kp one ulp off and the gains and
# the cap 1e-13 relative off, as nm_gym.baselines.report): the episodes move by ~1e-12
# relative, so 6 significant digits; their tracking errors (integrator noise, ~1e-7 relative)
# and smallest |det J| (near P a small difference of large terms) at NOISY_KEYS' digits; the
# closest approach of the wrist centre to the S1 axis, ~1e-8 m on a path through P, to the
# nanometre (ZERO_KEYS: absolute decimals). The ceilings (TO-3r) at CEILING_DIGITS: toppra's
# plans move by ~3e-7, and near P (d <= 0.001 m) the re-plan loop's path to its caps' scale
# changes with such a change (TO-3r at d = 0.001 m moved by 0.35 %, its loop having used all
# its re-plans): those rows can differ on another machine.
SWEEP_DIGITS = 6
NOISY_KEYS: dict[str, int] = {"max_tracking_error_m": 3, "min_abs_det_j": 3}
ZERO_KEYS: dict[str, int] = {"min_wrist_axis_distance_m": 9}
CEILING_DIGITS = 3
# The servo sweep (singular_sweep_servo.json), measured the same way: every figure moves by
# <= 1e-11 relative, so 6 digits as above. A command one float32 step off (1e-7 relative, a
# rounding of the action another machine can flip) moves the peaks and distances by <= 3e-7,
# the gravity-removed peak by up to 1e-4 (NM-1 at d = 0.003 m: the difference of the drives'
# ~27 N m and the gravity term's): at 3 digits.
SERVO_NOISY_KEYS: dict[str, int] = {**NOISY_KEYS, "peak_joint_torque_gravity_removed_nm": 3}
# --d's bound: each distance is a ceiling search and four episodes (about a minute).
MAX_DISTANCES = 50


def physics_settings(settings: SweepSettings) -> dict[str, Any]:
    """The servo's settings the sweep ran with (the env's defaults) and the drives' torque limits (N m, S1 ... W2)."""
    params = EnvParams.from_kwargs(settings.env_kwargs(settings.d_m[0]))
    return {
        "servo_bandwidth_hz": params.servo_bandwidth_hz,
        "physics_dt_s": params.physics_step_s,
        "kp": params.kp,
        "max_tracking_error_m": params.max_tracking_error_m,
        "drive_torque_limits_nm": plant_model(params).actuator_forcerange[:, 1].tolist(),
    }


def sweep_document(settings: SweepSettings, rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The JSON file's content, its noisy values rounded first (:data:`NOISY_KEYS`, :data:`CEILING_DIGITS`)."""
    noisy = SERVO_NOISY_KEYS if settings.physics else NOISY_KEYS
    runs = [round_keys(r, noisy, ZERO_KEYS) for r in rows]
    runs = [round_keys(r, {k: CEILING_DIGITS for k in r}) if r["case"] == "TO-3r" else r for r in runs]
    saved = asdict(settings)
    if not settings.physics:
        del saved["dynamics"]  # singular_sweep.json predates the option: the kinematic file stays as it was
        return {"settings": saved, "start_phase_rad": START_PHASE_RAD, "runs": runs}
    return {"settings": saved, "start_phase_rad": START_PHASE_RAD, "physics": physics_settings(settings), "runs": runs}


def sweep_markdown(doc: dict[str, Any]) -> str:
    """``singular_sweep.md``, from the rounded document."""
    s = doc["settings"]
    return (
        "# The singularity sweep\n\n`python -m nm_gym.baselines.singular_sweep` "
        f"(start phase pi, {s['duration_s']:g} s, ramps {s['ramp_time_s']:g} s, joint speed and torque limits off; "
        f"NM-1 b = {s['b_nm1']}, NM-3 b = {s['b_nm3']} (rad/s)/m^3, TO-3r cap {s['torque_cap_nm']} N m; "
        f"CS-DLS with the env's DLS defaults {_dls_defaults()}).\n\n{format_table(doc['runs'])}\n"
    )


def servo_markdown(doc: dict[str, Any]) -> str:
    """``singular_sweep_servo.md``, from the rounded document."""
    s, ph = doc["settings"], doc["physics"]
    cap = s["torque_cap_nm"]
    limits = " ".join(f"{x:g}" for x in ph["drive_torque_limits_nm"])
    replay = format_replay_table(doc["runs"])
    replay_part = (
        "\n\n## TO-3r: the kinematic plan under the servos\n\nTO-3r is planned kinematically (toppra on the "
        "inverse dynamics of the arm moving exactly along its joint path, re-planned until its kinematic run keeps "
        "the cap, as in the kinematic sweep); here that plan is replayed under the servos, its path rate read off "
        "the plan at the reference's q*. How much of the kinematic run's distance the replay keeps:\n\n" + replay
        if replay
        else ""
    )
    return (
        "# The singularity sweep in the servo mode\n\n"
        "`python -m nm_gym.baselines.singular_sweep --dynamics velocity_servo` "
        f"(start phase pi, {s['duration_s']:g} s, ramps {s['ramp_time_s']:g} s; MuJoCo integrates the arm under "
        f"velocity servos of {ph['servo_bandwidth_hz']:g} Hz (kp {ph['kp']:g}/s, physics step {ph['physics_dt_s']:g} s) "
        f"whose torques saturate at the PA-10's drive limits ({limits} N m, S1 ... W2); the env's joint speed and "
        f"torque limits off, the singular, position and tracking-error ({ph['max_tracking_error_m']:g} m) ends on; "
        f"NM-1 b = {s['b_nm1']}, NM-3 b = {s['b_nm3']} (rad/s)/m^3 (calibrated in the kinematic mode, as in "
        f"the kinematic sweep); the cap {cap} N m (CS-1's peak torque in the kinematic mode); "
        f"CS-DLS with the env's DLS defaults {_dls_defaults()}).\n\n"
        "Peak joint torque: the drives' torques, gravity included. Peak torque, gravity removed: the drives' "
        "torques less the model's gravity term at the simulated pose (the study's measured quantity), and its "
        "ratio to the cap. Both peaks, and the peak tracking error (the simulated tip's distance to the path "
        "point x_d(q*)), are over every physics step. Distance: the path's, radius times the reference's q*. "
        "Drives saturated: the time a drive's torque command was past its limit. Unstable: MuJoCo found the "
        "simulation unstable (the env's physics_unstable). End: as in the kinematic sweep; `singular` is the "
        "reference's (the exact tracking loop the servos follow).\n\n"
        f"{format_servo_table(doc['runs'], cap)}\n\n## Per case, over the distances\n\n"
        f"{format_servo_summary(doc['runs'], cap)}{replay_part}\n"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.singular_sweep",
        description="CS, CS with DLS, NM-1, NM-3 and the ramp-aware time-optimal profile as the path's closest approach to P shrinks to 0.",
    )
    parser.add_argument(
        "--out-dir",
        default="results",
        help="directory for singular_sweep.{json,md,png}, singular_sweep_servo.* with --dynamics velocity_servo (default results)",
    )
    parser.add_argument(
        "--dynamics",
        choices=DYNAMICS,
        default="kinematic",
        help="the env's dynamics: the kinematic loop, or MuJoCo's arm under velocity servos (TO-3r planned kinematically, replayed)",
    )
    parser.add_argument(
        "--d",
        default=",".join(f"{d:g}" for d in SWEEP_D_M),
        help=f"closest approaches to P (m), comma-separated (at most {MAX_DISTANCES})",
    )
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated subset of {','.join(CASES)}")
    parser.add_argument("--duration", type=float, default=EnvParams().duration, help="episode length (s)")
    parser.add_argument("--ramp-time", type=float, default=EnvParams().ramp_time, help="ramp at each end (s)")
    parser.add_argument("--b-nm1", type=float, default=None, help="NM-1's b ((rad/s)/m^3; default: calibrated)")
    parser.add_argument("--b-nm3", type=float, default=None, help="NM-3's b ((rad/s)/m^3; default: calibrated)")
    parser.add_argument(
        "--cap",
        type=float,
        default=None,
        help="TO-3r's torque cap, in the servo mode also the gravity-removed torque's (N m; default: CS-1's peak)",
    )
    parser.add_argument(
        "--force", action="store_true", help="replace existing results in --out-dir that this run changes"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit code (2 on bad arguments or results that would change without ``--force``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        out_dir = check_output_dir("--out-dir", args.out_dir)
        settings = SweepSettings(
            d_m=_floats("--d", args.d),
            cases=tuple(c.strip() for c in args.cases.split(",") if c.strip()),
            duration_s=args.duration,
            ramp_time_s=args.ramp_time,
            b_nm1=args.b_nm1,
            b_nm3=args.b_nm3,
            torque_cap_nm=args.cap,
            dynamics=args.dynamics,
        )
        for d in settings.d_m:
            settings.env_kwargs(d)  # names a bad duration or ramp before any run
    except NmGymError as exc:
        parser.error(str(exc))
    start = time.perf_counter()
    resolve_settings(settings)
    n_runs = len(settings.d_m) * len(settings.cases)
    rows = run_sweep(settings, lambda pairs: progress_iter(pairs, total=n_runs, desc="sweep", unit="run"))
    names = OUTPUT_NAMES_BY_DYNAMICS[settings.dynamics]
    results = ResultSet(out_dir)
    doc = results.json(names[0], sweep_document(settings, rows), SWEEP_DIGITS)
    if settings.physics:
        cap = doc["settings"]["torque_cap_nm"]
        results.text(names[1], servo_markdown(doc))
        data = {"runs": sweep_figure_data(doc["runs"], SERVO_PANELS), "cap_nm": cap}
        results.figure(names[2], data, lambda path, meta: plot_sweep(doc["runs"], path, meta, SERVO_PANELS, cap))
        table = format_servo_table(doc["runs"], cap)
    else:
        results.text(names[1], sweep_markdown(doc))
        results.figure(names[2], sweep_figure_data(doc["runs"]), lambda path, meta: plot_sweep(doc["runs"], path, meta))
        table = format_table(doc["runs"])
    try:
        results.refuse_changes(args.force)
        written = results.write()
    except NmGymError as exc:
        parser.error(str(exc))
    print(table)
    for path in results.paths:
        print(f"{'wrote' if path in written else 'unchanged'} {path}")
    print(f"wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
