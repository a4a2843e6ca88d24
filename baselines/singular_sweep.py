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
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure
from matplotlib.ticker import NullLocator

from nm_gym.baselines.calibrate import calibrate_nm_gain
from nm_gym.baselines.results import ResultSet, round_keys
from nm_gym.baselines.time_optimal import Caps
from nm_gym.baselines.time_optimal.ramp import env_ramp_aware_ceiling
from nm_gym.benchmarks import STUDY_CS_RATE_RAD_S, cs1_peak_torque_nm
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.outputs import check_output_dir
from nm_gym.params import EnvParams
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
OUTPUT_NAMES = ("singular_sweep.json", "singular_sweep.md", "singular_sweep.png")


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
        torque_cap_nm: TO-3r's cap (N m); ``None``: CS-1's peak torque on the study's task.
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

    def __post_init__(self) -> None:
        if not self.d_m:
            raise NmGymError("--d needs at least one distance")
        for d in self.d_m:
            if not (math.isfinite(d) and d >= 0.0):
                raise NmGymError(f"every d must be a finite distance >= 0 m, got {d!r}")
        unknown = sorted(set(self.cases) - set(CASES))
        if unknown or not self.cases:
            raise NmGymError(f"--cases must be a non-empty subset of {list(CASES)}, got {list(self.cases)}")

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
            **extra,
        }
        EnvParams.from_kwargs(kwargs)
        return kwargs


def end_of(metrics: dict[str, Any]) -> str:
    """How an episode ended: ``"completed"`` or its limit flags joined by ``+``."""
    flags = [f for f in LIMIT_FLAGS if metrics.get(f)]
    return "+".join(flags) if flags else "completed"


# Info keys recorded besides the episode metrics, where the env reports them.
EXTRA_INFO_KEYS = ("min_wrist_axis_distance_m",)


def _episode(kwargs: dict[str, Any], make_policy: Callable[[Any], Policy]) -> dict[str, Any]:
    """One episode's metrics (:class:`EpisodeMetrics`) and :data:`EXTRA_INFO_KEYS` from its last info."""
    env = make_env(kwargs)
    try:
        policy = make_policy(env)
        obs, info = env.reset()
        n_steps, terminated, truncated = 0, False, False
        while not (terminated or truncated):
            action, _ = policy.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            n_steps += 1
    finally:
        env.close()
    out = EpisodeMetrics.from_info(info, n_steps, terminated, truncated).to_dict()
    out.update({k: float(info[k]) for k in EXTRA_INFO_KEYS if k in info})
    return out


def _ceiling_run(settings: SweepSettings, d_m: float) -> dict[str, Any]:
    params = EnvParams.from_kwargs(settings.env_kwargs(d_m))
    try:
        caps = Caps.from_params(params, joint_speed_rad_s=None, joint_torque_nm=settings.torque_cap_nm)
        planner, result = env_ramp_aware_ceiling(params, caps, keep_excess=0.0)
    except NmGymError as exc:
        return {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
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
    return out


def resolve_settings(settings: SweepSettings, log: Callable[[str], None] = print) -> SweepSettings:
    """Fill in the study's gains and cap where not given (calibrated on the study's task)."""
    if settings.b_nm1 is None and "NM-1" in settings.cases:
        settings.b_nm1 = calibrate_nm_gain("NM-1")
        log(f"NM-1's b = {settings.b_nm1:.6g} (rad/s)/m^3 (calibrated on the study's task)")
    if settings.b_nm3 is None and "NM-3" in settings.cases:
        settings.b_nm3 = calibrate_nm_gain("NM-3")
        log(f"NM-3's b = {settings.b_nm3:.6g} (rad/s)/m^3 (calibrated on the study's task)")
    if settings.torque_cap_nm is None and "TO-3r" in settings.cases:
        settings.torque_cap_nm = cs1_peak_torque_nm()
        log(f"TO-3r's cap = CS-1's peak torque = {settings.torque_cap_nm:.6g} N m")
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
        out = _ceiling_run(settings, d_m)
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


def sweep_figure_data(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """What :func:`plot_sweep` draws (for its digest): each run's d, case, peaks, distance and how it ended."""
    keys = ("d_m", "case", "available", "end", "peak_joint_speed_rad_s", "distance_m")
    return [{k: r.get(k) for k in keys} for r in rows]


def plot_sweep(rows: Sequence[dict[str, Any]], path: Path, metadata: dict[str, str | None] | None = None) -> None:
    """Peak joint speed and distance against d (log axes); d = 0 in a separate, marked column.

    ``metadata``: the PNG's text entries (:func:`nm_gym.baselines.results.png_metadata`).
    """
    cases = list(dict.fromkeys(r["case"] for r in rows if r.get("available")))  # cases not run stay out of the legend
    d_ticks = sorted({r["d_m"] for r in rows if r["d_m"] > 0.0}, reverse=True)
    fig = Figure(figsize=(8.0, 6.5))
    axes = fig.subplots(2, 2, gridspec_kw={"width_ratios": [6, 1], "wspace": 0.05}, sharey="row")
    panels = (("peak_joint_speed_rad_s", "peak joint speed [rad/s]"), ("distance_m", "distance [m]"))
    for row_axes, (key, label) in zip(axes, panels, strict=True):
        log_ax, zero_ax = row_axes
        for case in cases:
            runs = [r for r in rows if r["case"] == case and r.get("available")]
            pos = [(r["d_m"], r[key], r["end"] == "completed") for r in runs if r["d_m"] > 0.0]
            (line,) = log_ax.plot([p[0] for p in pos], [p[1] for p in pos], "-", label=case)
            colour = line.get_color()
            for d, v, ok in pos:
                log_ax.plot(d, v, "o" if ok else "x", color=colour, markerfacecolor=colour if ok else "none")
            for r in runs:
                if r["d_m"] == 0.0:
                    ok = r["end"] == "completed"
                    zero_ax.plot(0.0, r[key], "o" if ok else "x", color=colour)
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
    axes[1][0].set_xlabel("closest approach of the path to P, d [m]")
    axes[1][1].set_xlabel("d = 0\n(through P)")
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
# --d's bound: each distance is a ceiling search and four episodes (about a minute).
MAX_DISTANCES = 50


def sweep_document(settings: SweepSettings, rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """``singular_sweep.json``'s content, its noisy values rounded first (:data:`NOISY_KEYS`, :data:`CEILING_DIGITS`)."""
    runs = [round_keys(r, NOISY_KEYS, ZERO_KEYS) for r in rows]
    runs = [round_keys(r, {k: CEILING_DIGITS for k in r}) if r["case"] == "TO-3r" else r for r in runs]
    return {"settings": asdict(settings), "start_phase_rad": START_PHASE_RAD, "runs": runs}


def sweep_markdown(doc: dict[str, Any]) -> str:
    """``singular_sweep.md``, from the rounded document."""
    s = doc["settings"]
    return (
        "# The singularity sweep\n\n`python -m nm_gym.baselines.singular_sweep` "
        f"(start phase pi, {s['duration_s']:g} s, ramps {s['ramp_time_s']:g} s, joint speed and torque limits off; "
        f"NM-1 b = {s['b_nm1']}, NM-3 b = {s['b_nm3']} (rad/s)/m^3, TO-3r cap {s['torque_cap_nm']} N m; "
        f"CS-DLS with the env's DLS defaults {_dls_defaults()}).\n\n{format_table(doc['runs'])}\n"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.singular_sweep",
        description="CS, CS with DLS, NM-1, NM-3 and the ramp-aware time-optimal profile as the path's closest approach to P shrinks to 0.",
    )
    parser.add_argument(
        "--out-dir", default="results", help="directory for singular_sweep.{json,md,png} (default results)"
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
    parser.add_argument("--cap", type=float, default=None, help="TO-3r's torque cap (N m; default: CS-1's peak)")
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
        )
        for d in settings.d_m:
            settings.env_kwargs(d)  # names a bad duration or ramp before any run
    except NmGymError as exc:
        parser.error(str(exc))
    start = time.perf_counter()
    resolve_settings(settings)
    n_runs = len(settings.d_m) * len(settings.cases)
    rows = run_sweep(settings, lambda pairs: progress_iter(pairs, total=n_runs, desc="sweep", unit="run"))
    results = ResultSet(out_dir)
    doc = results.json(OUTPUT_NAMES[0], sweep_document(settings, rows), SWEEP_DIGITS)
    results.text(OUTPUT_NAMES[1], sweep_markdown(doc))
    results.figure(
        OUTPUT_NAMES[2], sweep_figure_data(doc["runs"]), lambda path, meta: plot_sweep(doc["runs"], path, meta)
    )
    try:
        results.refuse_changes(args.force)
        written = results.write()
    except NmGymError as exc:
        parser.error(str(exc))
    print(format_table(doc["runs"]))
    for path in results.paths:
        print(f"{'wrote' if path in written else 'unchanged'} {path}")
    print(f"wall time {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
