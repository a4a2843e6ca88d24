"""Reproduce the study's Table 1 and Fig. 2/3: ``python -m nm_gym.baselines.reproduce [--out DIR] [--force]``.

Runs CS-1 (``qdot* = 0.279 rad/s``) and calibrates NM-1 (same distance), NM-2 (same
peak joint speed) and NM-3 (same peak joint torque) against it, at the env defaults
(the study's settings, :mod:`nm_gym.baselines.study`); sweeps both families for the
Pareto plot; adds, beyond the study, NM-p* (the best power-law schedule between NM and
CS under CS-1's peak torque, :mod:`nm_gym.baselines.nm_power`), TO-3 (the time-optimal
profile under that cap, ramps off) and TO-3r (the same under the env's ramps, the fair
ceiling; :mod:`nm_gym.baselines.time_optimal`); and the study's experiment: Table 1 in each
dynamics mode and its Figs. 4-6 under velocity servos (:mod:`nm_gym.baselines.physics_modes`).
:mod:`nm_gym.baselines.report` writes the
tables and figures into ``--out`` (default ``results/``), which is checked before any run, at
the precision each figure is deterministic to across machines: a rerun that reproduces them
changes no file, and an existing file that would change is replaced only with ``--force``
(:class:`nm_gym.baselines.results.ResultSet`).

Torque and work depend on the arm's inertia data, which the study does not publish:
they are reported as computed, never tuned.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np

from nm_gym.baselines import physics_modes, report
from nm_gym.baselines.calibrate import (
    DEFAULT_TOLERANCE,
    MATCH_METRICS,
    Calibration,
    CalibrationError,
    calibrate_nm,
    initial_b_guess,
    next_study_b_guess,
)
from nm_gym.baselines.nm_power import best_nm_power
from nm_gym.baselines.plots import ParetoPoint
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES, STUDY_CS_RATE_RAD_S, table1_ratios
from nm_gym.baselines.sweep import Sweep, run_sweep
from nm_gym.baselines.time_optimal import Caps, TimeOptimal, run_plan
from nm_gym.baselines.time_optimal.ramp import ramp_aware_ceiling
from nm_gym.envs.circle_tracking import EPISODE_METRICS, LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.outputs import check_output_dir
from nm_gym.params import EnvParams
from nm_gym.path import EllipsePath
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import Episode, EpisodeMetrics, make_env, parse_env_kwargs, rollout

# --sweep-points' bounds: two runs make a line; 1000 per family is about 5 minutes.
MAX_SWEEP_POINTS = 1000


@dataclass
class ReproduceSettings:
    """Settings of one reproduction (saved as ``reproduce_settings.json`` next to the results).

    Attributes:
        out_dir: where results and figures go.
        env_kwargs: env keyword arguments; empty = the env defaults = the study's settings.
        cs_rate_rad_s: CS-1's path rate (rad/s).
        tolerance: relative tolerance of each NM calibration on its matched metric.
        sweep_points: runs per family for the Pareto plot (the four cases are added), 2 to
            :data:`MAX_SWEEP_POINTS`.
        cs_sweep_rate_factors: the CS sweep spans these multiples of ``cs_rate_rad_s``.
        nm_sweep_b_factors: the NM sweep spans (low x b(NM-1), high x b(NM-2)).
        figures: write the PNG figures.
        time_optimal: add TO-3, the time-optimal profile under CS-1's peak torque (and the
            env's joint speed limits), planned by toppra and measured in the env with
            the ramps off, and TO-3r, the same under the env's start/stop ramps, measured
            in the env with them (:mod:`nm_gym.baselines.time_optimal.ramp`; together
            about 20-30 s).
        nm_power: add NM-p*, the best power-law schedule ``k |det J|^(1-p)`` under
            CS-1's peak torque (:func:`nm_gym.baselines.nm_power.best_nm_power`, about 15 s).
        physics: add Table 1 in each dynamics mode (CS-1 and NM-1..3 calibrated anew in the
            velocity_servo and computed_torque modes), the study's findings checked and its
            Figs. 4-6 in the velocity_servo mode (:mod:`nm_gym.baselines.physics_modes`; needs
            the kinematic mode's env kwargs; about 30 s).
    """

    out_dir: Path = Path("results")
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    cs_rate_rad_s: float = STUDY_CS_RATE_RAD_S
    tolerance: float = DEFAULT_TOLERANCE
    sweep_points: int = 10
    cs_sweep_rate_factors: tuple[float, float] = (0.25, 1.2)
    nm_sweep_b_factors: tuple[float, float] = (0.25, 1.2)
    figures: bool = True
    time_optimal: bool = True
    nm_power: bool = True
    physics: bool = True

    def __post_init__(self) -> None:
        self.out_dir = Path(self.out_dir)
        if self.physics and self.env_kwargs.get("dynamics", "kinematic") != "kinematic":
            raise NmGymError(
                f"the three modes' table takes Table 1's rows as its kinematic ones: env_kwargs must leave dynamics "
                f"kinematic (or skip it with --no-physics), got dynamics={self.env_kwargs['dynamics']!r}"
            )
        if not (math.isfinite(self.cs_rate_rad_s) and self.cs_rate_rad_s > 0.0):
            raise NmGymError(f"cs_rate_rad_s must be a positive number, got {self.cs_rate_rad_s!r}")
        if isinstance(self.sweep_points, bool) or not (
            isinstance(self.sweep_points, int) and 2 <= self.sweep_points <= MAX_SWEEP_POINTS
        ):
            raise NmGymError(f"sweep_points must be an integer in [2, {MAX_SWEEP_POINTS}], got {self.sweep_points!r}")
        for name in ("cs_sweep_rate_factors", "nm_sweep_b_factors"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo < hi:
                raise NmGymError(f"{name} must be (low, high) with 0 < low < high, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        out = asdict(self)
        out["out_dir"] = str(self.out_dir)
        return out


@dataclass(frozen=True)
class CaseResult:
    """One row of Table 1: the rule, its parameter and the episode metrics."""

    name: str
    rule: str
    rate_rad_s: float | None
    b: float | None
    metrics: EpisodeMetrics
    calibration: Calibration | None = None

    def to_dict(self) -> dict[str, Any]:
        """The ``table1.json`` entry: the rule, its parameter, the episode metrics and the peak joints."""
        m = self.metrics
        return {
            "rule": self.rule,
            "rate_rad_s": self.rate_rad_s,
            "b": self.b,
            "distance_m": m.distance_m,
            "peak_joint_speed_rad_s": m.peak_joint_speed_rad_s,
            "peak_joint_speed_joint": m.peak_joint_speed_joint,
            "peak_joint_torque_nm": m.peak_joint_torque_nm,
            "peak_joint_torque_joint": m.peak_joint_torque_joint,
            "work_j": m.work_j,
            "max_tracking_error_m": m.max_tracking_error_m,
            "min_abs_det_j": m.min_abs_det_j,
        }


@dataclass
class Reproduction:
    """Everything one reproduction produced (:mod:`nm_gym.baselines.report` writes it out)."""

    settings: ReproduceSettings
    cases: dict[str, CaseResult]
    sweeps: list[Sweep]
    episodes: dict[str, Episode]  # recorded runs (time series) for the figures
    circle: EllipsePath  # the env's path, for path.png
    extra: dict[str, dict[str, Any]] = field(default_factory=dict)  # TO-3: beyond the study
    modes: physics_modes.ModesReport | None = None  # Table 1 in each dynamics mode
    written: list[Path] = field(default_factory=list)

    def ratios(self) -> dict[str, dict[str, float]]:
        """The ratios the study's conclusions rest on, ours and the study's."""
        ours = table1_ratios({k: c.to_dict() for k, c in self.cases.items()}, work_key="work_j")
        study = table1_ratios(STUDY_CASES, work_key="power_study_unit")
        return {name: {"ours": ours[name], "study": study[name]} for name in ours}

    def table1(self) -> dict[str, Any]:
        """The content of ``table1.json`` (unrounded)."""
        return {
            "cases": {name: c.to_dict() for name, c in self.cases.items()},
            "study": STUDY_CASES,
            "ratios": self.ratios(),
            "calibration": {
                name: {
                    "match": c.calibration.match,
                    "target": c.calibration.target,
                    "achieved": c.calibration.achieved,
                    "relative_error": c.calibration.relative_error,
                    "n_runs": c.calibration.n_runs,
                }
                for name, c in self.cases.items()
                if c.calibration is not None
            },
            "env_kwargs": self.settings.env_kwargs,
            "beyond_the_study": self.extra,
        }

    def pareto_points(self) -> list[ParetoPoint]:
        """The Pareto plot's labelled points: the study's cases and the rows beyond it."""
        points = [ParetoPoint.styled(name, c.metrics.to_dict()) for name, c in self.cases.items()]
        return points + [ParetoPoint.styled(name, row) for name, row in self.extra.items()]


class _Clock:
    """Progress lines with the elapsed wall time."""

    def __init__(self, stream: Any = None) -> None:
        self.start = time.perf_counter()
        self.stream = stream

    @property
    def elapsed_s(self) -> float:
        return time.perf_counter() - self.start

    def __call__(self, message: str) -> None:
        print(f"[{self.elapsed_s:6.1f} s] {message}", file=self.stream or sys.stdout, flush=True)


def run_reproduction(settings: ReproduceSettings, log: Callable[[str], None] = print) -> Reproduction:
    """Run CS-1, calibrate NM-1..3 against it, record the figure runs and sweep both families.

    Args:
        settings: the reproduction settings.
        log: called with one progress line at a time.

    Raises:
        NmGymError: bad settings or env kwargs; ``CalibrationError`` if a case cannot
            be matched.
    """
    env = make_env(settings.env_kwargs)
    try:
        rate = settings.cs_rate_rad_s
        log(f"CS-1: qdot* = {rate} rad/s")
        cs1 = rollout(env, ConstantSpeed.from_env(env, rate), record_tip=True)
        m = cs1.metrics
        log(
            f"  distance {m.distance_m:.4f} m, peak speed {m.peak_joint_speed_rad_s:.4f} rad/s ({m.peak_joint_speed_joint}), peak torque {m.peak_joint_torque_nm:.4f} N m ({m.peak_joint_torque_joint})"
        )
        cases: dict[str, CaseResult] = {"CS-1": CaseResult("CS-1", "cs", rate, None, m)}

        # First guesses: NM starting at CS's rate, then scalings through the runs so far.
        calibrated: dict[str, Calibration] = {}
        for name, match in STUDY_CASE_MATCH.items():
            b_guess = (
                initial_b_guess(env, rate)
                if name == "NM-1"
                else next_study_b_guess(
                    name, m.to_dict(), {k: (c.b, c.metrics.to_dict()) for k, c in calibrated.items()}
                )
            )
            field_name = MATCH_METRICS[match]
            target = getattr(m, field_name)
            log(f"{name}: calibrating b so that {field_name} = {target:.6g} (CS-1), first guess b = {b_guess:.4g}")
            cal = calibrate_nm(env, match, target, b_guess=b_guess, tolerance=settings.tolerance, progress=log)
            log(
                f"  b = {cal.b:.6g} (rad/s)/m^3: {field_name} = {cal.achieved:.6g} ({cal.relative_error:+.2e} relative, {cal.n_runs} runs)"
            )
            cases[name] = CaseResult(name, "nm", None, cal.b, cal.metrics, cal)
            calibrated[name] = cal

        log("NM-1: recording the figure run")
        nm1_run = rollout(env, NaturalMotion.from_env(env, calibrated["NM-1"].b), record_tip=True)
        episodes = {"CS-1": cs1, "NM-1": nm1_run}

        n = settings.sweep_points
        lo, hi = settings.cs_sweep_rate_factors
        log(f"CS family: {n} rates from {lo} to {hi} x {rate} rad/s")
        cs_sweep = run_sweep(env, "cs", np.geomspace(lo * rate, hi * rate, n), progress=log)
        lo, hi = settings.nm_sweep_b_factors
        b_lo, b_hi = lo * calibrated["NM-1"].b, hi * calibrated["NM-2"].b
        log(f"NM family: {n} gains from {b_lo:.4g} to {b_hi:.4g} (rad/s)/m^3")
        nm_sweep = run_sweep(env, "nm", np.geomspace(b_lo, b_hi, n), progress=log)
        sweeps = [
            cs_sweep.merged({rate: m}),
            nm_sweep.merged({c.b: c.metrics for c in calibrated.values()}),
        ]
        for sweep in sweeps:
            dropped = len(sweep.values) - len(sweep.completed().values)
            if dropped:
                log(f"  {sweep.rule} family: {dropped} run(s) cut short by a limit, left out of the Pareto lines")
        extra: dict[str, dict[str, Any]] = {}
        if settings.nm_power:
            # p = 0 is NM-3 and p = 1 is CS-1 itself, both already run under this cap.
            known = {0.0: (calibrated["NM-3"].b, calibrated["NM-3"].metrics), 1.0: (rate, m)}
            extra["NM-p*"] = nm_power_case(settings.env_kwargs, m.peak_joint_torque_nm, settings.tolerance, log, known)
        if settings.time_optimal:
            extra.update(time_optimal_cases(env, m.peak_joint_torque_nm, log))
        rep = Reproduction(settings, cases, sweeps, episodes, cast(PA10CircleTrackingEnv, env.unwrapped).path, extra)
        if settings.physics:
            table1 = rep.table1()
            log("Table 1 in each dynamics mode: the kinematic rows are the above; the physics modes calibrated anew")
            rep.modes = physics_modes.run_modes(
                settings.env_kwargs, table1["cases"], table1["calibration"], tolerance=settings.tolerance, log=log
            )
        return rep
    finally:
        env.close()


def nm_power_case(
    env_kwargs: dict[str, Any],
    torque_cap_nm: float,
    tolerance: float,
    log: Callable[[str], None] = print,
    known: dict[float, tuple[float, EpisodeMetrics]] | None = None,
) -> dict[str, Any]:
    """NM-p*: the power-law schedule ``qdot* = k |det J|^(1-p)`` that travels farthest under CS-1's peak torque.

    :func:`nm_gym.baselines.nm_power.best_nm_power` (grid of p, then bounded Brent; each p
    one calibration of k; ``known``: calibrations already run, e.g. NM-3 and CS-1); returns
    its ``table1.json`` row with ``p``, ``k`` and the trials.
    """
    log(f"NM-p*: best p in [0, 1] for qdot* = k |det J|^(1-p) under a {torque_cap_nm:.4f} N m torque cap")
    result = best_nm_power(env_kwargs, torque_cap_nm, tolerance=tolerance, known=known, progress=log)
    m = result.metrics
    log(
        f"  p* = {result.p:.4f}, k* = {result.k:.6g}: {m.distance_m:.4f} m at {m.peak_joint_torque_nm:.4f} N m "
        f"({len(result.tried)} p values, {result.n_episodes} episodes)"
    )
    row = CaseResult("NM-p*", "nm-power", None, None, m).to_dict()
    row.update(
        {
            "rule": "nm-power",
            "p": result.p,
            "k": result.k,
            "tried": result.to_dict()["tried"],
            "source": "python -m nm_gym.baselines.reproduce (best_nm_power, run in the env)",
        }
    )
    return row


def time_optimal_cases(
    env: gym.Env, torque_cap_nm: float, log: Callable[[str], None] = print
) -> dict[str, dict[str, Any]]:
    """TO-3 and TO-3r: the farthest profiles in the episode's duration under CS-1's peak torque.

    Both planned by :class:`~nm_gym.baselines.time_optimal.TimeOptimal` (toppra) with the
    torque cap on every joint and the env's joint speed limits. TO-3 ignores the env's
    start/stop ramps and is executed with them off; TO-3r is planned under them
    (:func:`~nm_gym.baselines.time_optimal.ramp.ramp_aware_ceiling`) and executed with them
    on, as every policy runs. Executed with the ramps, the plan overshoots the torque cap
    by a few per cent (the env's blend inside a ramped step); TO-3r's row is then the
    execution of the plan re-planned under the caps (torque and speed) scaled down until its
    execution keeps them with no excess, as a benchmark's ceiling (``torque_scale``,
    ``planned_fitted``), with the first plan's figures as ``planned`` and its execution as
    ``executed_unfitted``. Returns the measured figures (``table1.json`` keys) and the
    planned ones of each.
    """
    params = env.unwrapped.params  # type: ignore[attr-defined]
    caps = Caps.from_params(params, joint_torque_nm=torque_cap_nm)
    log(f"TO-3: time-optimal profile under a {torque_cap_nm:.4f} N m torque cap (toppra, ramps off)")
    plan = TimeOptimal.from_params(params).ceiling_plan(params.duration, caps)
    info = run_plan(plan, params.replace(**caps.env_limits()))
    log(
        f"  planned {plan.distance_m:.4f} m; measured {info['distance_m']:.4f} m at {info['peak_joint_torque_nm']:.4f} N m"
    )
    out = {"TO-3": _executed_row(info, "time-optimal", False, plan.summary())}
    if params.ramp and params.ramp_time > 0.0:
        log("TO-3r: the same under the env's start/stop ramps (toppra, ramps on)")
        ceiling = ramp_aware_ceiling(params, caps, execute_ramp_free=False, ramp_free=plan, keep_excess=0.0)
        planned, executed = ceiling.planned.plan, ceiling.executed
        log(
            f"  planned {planned.distance_m:.4f} m; measured {executed['distance_m']:.4f} m at "
            f"{executed['peak_joint_torque_nm']:.4f} N m ({ceiling.excess_of(executed) or 0.0:+.2%} vs the caps)"
        )
        # The row is the execution that keeps the cap: re-planned under scaled caps if needed.
        fitted_plan, fitted_run = ceiling.fitted if ceiling.fitted is not None else (planned, executed)
        if ceiling.fitted is not None:
            log(
                f"  re-planned under {ceiling.fitted_torque_scale:.4f} x the caps: planned {fitted_plan.distance_m:.4f} m; "
                f"measured {fitted_run['distance_m']:.4f} m at {fitted_run['peak_joint_torque_nm']:.4f} N m"
            )
        row = _executed_row(fitted_run, "time-optimal-ramped", True, planned.summary())
        row["cap_excess"] = ceiling.excess_of(fitted_run)
        row["completed"] = not any(bool(fitted_run.get(flag, False)) for flag in LIMIT_FLAGS)
        row["keeps_caps"] = ceiling.fair_keeps_caps
        row["torque_scale"] = ceiling.fitted_torque_scale
        row["fit_tries"] = ceiling.fit_tries
        row["planned_fitted"] = fitted_plan.summary()
        row["executed_unfitted"] = {
            "distance_m": executed["distance_m"],
            "peak_joint_torque_nm": executed["peak_joint_torque_nm"],
            "cap_excess": ceiling.excess_of(executed),
        }
        out["TO-3r"] = row
    return out


def _executed_row(info: dict[str, Any], rule: str, ramp: bool, planned: dict[str, float]) -> dict[str, Any]:
    return {
        "rule": rule,
        "rate_rad_s": None,
        "b": None,
        **{k: info[k] for k in EPISODE_METRICS},
        "peak_joint_speed_joint": info["peak_joint_speed_joint"],
        "peak_joint_torque_joint": info["peak_joint_torque_joint"],
        "ramp": ramp,
        "planned": planned,
        "source": "python -m nm_gym.baselines.reproduce (toppra plan, run in the env)",
    }


def reproduction_results(rep: Reproduction) -> report.ReproductionResults:
    """The reproduction's files (:func:`nm_gym.baselines.report.reproduction_results`, and
    :func:`nm_gym.baselines.physics_modes.add_results` for the three modes), not yet written."""
    series = {name: ep.series for name, ep in rep.episodes.items()}
    errors = {name: ep.metrics.max_tracking_error_m for name, ep in rep.episodes.items()}
    results = report.reproduction_results(
        rep.settings.out_dir,
        table1=rep.table1(),
        settings=rep.settings.to_dict(),
        sweeps=rep.sweeps,
        points=rep.pareto_points(),
        series=series,
        max_tracking_error_m=errors,
        circle=rep.circle,
        figures=rep.settings.figures,
        b_nm1=rep.cases["NM-1"].b,
        cs_rate_rad_s=rep.settings.cs_rate_rad_s,
    )
    if rep.modes is not None:
        results.modes_markdown = physics_modes.add_results(results, rep.modes, figures=rep.settings.figures)
    return results


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.reproduce", description=(__doc__ or "").split("\n\n")[0]
    )
    parser.add_argument("--out", default="results", help="output directory, checked before any run (default: results/)")
    parser.add_argument("--force", action="store_true", help="replace existing results in --out that this run changes")
    parser.add_argument(
        "--env-kwargs", default=None, help="JSON object of env keyword arguments (default: the study's settings)"
    )
    parser.add_argument(
        "--sweep-points",
        type=int,
        default=ReproduceSettings.sweep_points,
        help=f"runs per family for the Pareto plot (2 to {MAX_SWEEP_POINTS}, default %(default)s)",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--no-time-optimal",
        action="store_true",
        help="skip TO-3 and TO-3r, the time-optimal ceilings without and with the ramps (toppra, about 30-60 s)",
    )
    parser.add_argument(
        "--no-nm-power", action="store_true", help="skip NM-p*, the best power-law schedule (about 15 s)"
    )
    parser.add_argument(
        "--no-physics",
        action="store_true",
        help="skip Table 1 in the velocity_servo and computed_torque modes and Figs. 4-6 (about 30 s)",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit code (2 on bad arguments or results that would change without
    ``--force``, 1 on a failed calibration)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    clock = _Clock()
    try:
        out_dir = check_output_dir("--out", args.out)
        env_kwargs = parse_env_kwargs(args.env_kwargs)
        settings = ReproduceSettings(
            out_dir=out_dir,
            env_kwargs=env_kwargs,
            sweep_points=args.sweep_points,
            figures=not args.no_figures,
            time_optimal=not args.no_time_optimal,
            nm_power=not args.no_nm_power,
            physics=not args.no_physics,
        )
        EnvParams.from_kwargs(env_kwargs)  # reject bad env kwargs before any work
    except NmGymError as exc:
        parser.error(str(exc))
    try:
        rep = run_reproduction(settings, log=clock)
    except CalibrationError as exc:
        print(f"{parser.prog}: calibration failed: {exc}", file=sys.stderr)
        return 1
    results = reproduction_results(rep)
    try:
        results.refuse_changes(args.force)
        written = results.write()
    except NmGymError as exc:
        parser.error(str(exc))
    except OSError as exc:
        parser.error(f"cannot write the results into --out {str(out_dir)!r}: {exc}")
    print()
    print(results.table1_markdown)
    if results.modes_markdown:
        print(results.modes_markdown)
    for path in results.paths:
        print(f"{'wrote' if path in written else 'unchanged'} {path}")
    print(f"wall time: {clock.elapsed_s:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
