"""The reproduction's report: Table 1 in markdown, ``table1.json``, the figures, the files written.

:func:`write_results` writes, in the reproduction's ``out_dir``:

* ``table1.json``, ``table1.md``: our figures, the study's, and the ratios its
  conclusions rest on; ``reproduce_settings.json``: the settings of the run;
* ``fig2_cs1.png``, ``fig3_nm1.png``: time series as in the study's Fig. 2 and 3;
* ``path.png``: the circle, P and the actual tip paths (top view);
* ``pareto.png`` (+ ``pareto.json``, to redraw it with more points,
  :func:`nm_gym.baselines.plots.plot_pareto_from_json`): distance against peak joint
  torque and peak joint speed for both families, the study's cases and TO-3, and the
  learned agent's point when ``learned.json`` (``python -m nm_gym.train.evaluate``) in the
  same directory ran in the same physics (so a reproduction redraws the committed figure
  as ``train.evaluate`` left it).
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nm_gym.baselines.calibrate import MATCH_METRICS
from nm_gym.baselines.plots import ParetoPoint, pareto_data, plot_pareto, plot_path, plot_time_series
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES
from nm_gym.envs.circle_tracking import EPISODE_METRICS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams

if TYPE_CHECKING:
    from nm_gym.baselines.reproduce import Reproduction

# The keys every row of table1.json has (its JSON schema): the rule, its parameter, the metrics.
CASE_KEYS: tuple[str, ...] = ("rule", "rate_rad_s", "b", *EPISODE_METRICS)


def table1_data(rep: Reproduction) -> dict[str, Any]:
    """The content of ``table1.json``."""
    return {
        "cases": {name: c.to_dict() for name, c in rep.cases.items()},
        "study": STUDY_CASES,
        "ratios": rep.ratios(),
        "calibration": {
            name: {
                "match": c.calibration.match,
                "target": c.calibration.target,
                "achieved": c.calibration.achieved,
                "relative_error": c.calibration.relative_error,
                "n_runs": c.calibration.n_runs,
            }
            for name, c in rep.cases.items()
            if c.calibration is not None
        },
        "env_kwargs": rep.settings.env_kwargs,
        "beyond_the_study": rep.extra,
    }


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def format_table(rep: Reproduction) -> str:
    """Table 1 (ours next to the study's), the ratios and the calibrations, in markdown."""
    lines = [
        "## Table 1: ours vs the study",
        "",
        "| case | rule | b ours [(rad/s)/m^3] | b study [its unit] | distance [m] ours | study | peak joint speed [rad/s] ours | study | peak joint torque [N m] ours | study | work [J] ours | study 'power' [its unit] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, case in rep.cases.items():
        s, m = STUDY_CASES[name], case.metrics
        rule = (
            f"qdot* = {case.rate_rad_s:g} rad/s"
            if case.rule == "cs"
            else f"qdot* = b det J, {STUDY_CASE_MATCH[name]} as CS-1"
        )
        lines.append(
            f"| {name} | {rule} | {_fmt(case.b, 3)} | {_fmt(s['b'], 2)} | {m.distance_m:.3f} | {s['distance_m']:.2f} | "
            f"{m.peak_joint_speed_rad_s:.3f} ({m.peak_joint_speed_joint}) | {s['peak_joint_speed_rad_s']:.3f} | "
            f"{m.peak_joint_torque_nm:.3f} ({m.peak_joint_torque_joint}) | {s['peak_joint_torque_nm']:.3f} | "
            f"{m.work_j:.3f} | {s['power_study_unit']:.1f} |"
        )
    lines += [
        "",
        "b: the study scaled det J its own way, so only b ratios compare. Torque and work depend on the",
        "arm's inertia data, which the study does not publish: ours are computed, not tuned. The study's",
        "'power' column is in its own unit; ours is total absolute mechanical work in J.",
        "",
        "## Ratios the study's conclusions rest on",
        "",
        "| ratio | ours | study | ours / study |",
        "|---|---|---|---|",
    ]
    for name, r in rep.ratios().items():
        lines.append(f"| {name} | {r['ours']:.3f} | {r['study']:.3f} | {r['ours'] / r['study']:.3f} |")
    lines += [
        "",
        "## Calibrations (NM against CS-1)",
        "",
        "| case | matched | target | achieved | relative error | runs |",
        "|---|---|---|---|---|---|",
    ]
    for name, case in rep.cases.items():
        cal = case.calibration
        if cal is not None:
            lines.append(
                f"| {name} | {MATCH_METRICS[cal.match]} | {cal.target:.6g} | {cal.achieved:.6g} | {cal.relative_error:+.2e} | {cal.n_runs} |"
            )
    if rep.extra:
        nm3 = rep.cases["NM-3"].metrics.distance_m
        lines += [
            "",
            "## Beyond the study: the best power law and the time-optimal ceilings",
            "",
            "| case | rule | distance [m] | vs NM-3 | peak joint speed [rad/s] | peak joint torque [N m] | work [J] | source |",
            "|---|---|---|---|---|---|---|---|",
        ]
        rules = {
            "time-optimal": "toppra, CS-1's peak torque as cap, ramps off",
            "time-optimal-ramped": "toppra, CS-1's peak torque as cap, under the env's ramps, ramps on",
        }
        for name, row in rep.extra.items():
            rule = rules.get(row["rule"], row["rule"])
            if row["rule"] == "nm-power":
                rule = f"qdot* = k det J^(1-p), p* = {row['p']:.3f}, k* = {row['k']:.4g}, CS-1's peak torque as cap"
            speed_joint = f" ({row['peak_joint_speed_joint']})" if "peak_joint_speed_joint" in row else ""
            torque_joint = f" ({row['peak_joint_torque_joint']})" if "peak_joint_torque_joint" in row else ""
            lines.append(
                f"| {name} | {rule} | {row['distance_m']:.3f} | {row['distance_m'] / nm3:.2f} | "
                f"{row['peak_joint_speed_rad_s']:.3f}{speed_joint} | {row['peak_joint_torque_nm']:.3f}{torque_joint} | "
                f"{row['work_j']:.3f} | {row['source']} |"
            )
        for name in ("TO-3", "TO-3r"):
            if name in rep.extra:
                planned = rep.extra[name]["planned"]
                lines.append("")
                lines.append(
                    f"{name} as planned: {planned['distance_m']:.3f} m in {planned['duration_s']:.2f} s, peak torque "
                    f"{planned['peak_joint_torque_nm']:.4f} N m, peak joint speed {planned['peak_joint_speed_rad_s']:.3f} rad/s."
                )
        if "TO-3r" in rep.extra:
            row = rep.extra["TO-3r"]
            first, fitted = row["executed_unfitted"], row["planned_fitted"]
            lines.append(
                f"TO-3r's plan run with the env's ramps: {first['distance_m']:.3f} m at peak torque "
                f"{first['torque_cap_excess']:+.2%} vs the cap (in a ramped step the env's qddot* is not constant, as "
                f"toppra's model has it); re-planned under {row['torque_scale']:.4f} x the cap ({fitted['distance_m']:.3f} m "
                f"planned), its run (the row) is {row['torque_cap_excess']:+.2%} vs the cap, "
                f"{'completed' if row['completed'] else 'ended on a limit'}."
            )
    env_text = json.dumps(rep.settings.env_kwargs) if rep.settings.env_kwargs else "defaults (the study's settings)"
    lines += ["", f"Environment: {env_text}.", ""]
    return "\n".join(lines)


def learned_point(out_dir: Path, env_kwargs: dict[str, Any]) -> ParetoPoint | None:
    """The learned agent's Pareto point from ``out_dir/learned.json``, if it ran in ``env_kwargs``' physics.

    ``learned.json`` is what ``python -m nm_gym.train.evaluate`` writes next to the
    reproduction; a task-family agent's, one from other physics, or none gives ``None``. An
    unreadable file is a warning naming it (the reproduction's own results stand).
    """
    path = out_dir / "learned.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        learned = doc["learned"]
        same_physics = EnvParams.from_kwargs(doc["env_kwargs"]).physics_kwargs() == EnvParams.from_kwargs(env_kwargs).physics_kwargs()
        point = ParetoPoint.styled("learned", learned)
    except (ValueError, KeyError, TypeError, NmGymError) as exc:
        warnings.warn(f"{str(path)!r} is not a learned.json of nm_gym.train.evaluate ({type(exc).__name__}: {exc}); pareto.png drawn without it", stacklevel=2)
        return None
    return point if same_physics and learned.get("setup") != "tasks" else None


def write_results(rep: Reproduction) -> list[Path]:
    """Write ``table1.json``, ``table1.md``, the settings, ``pareto.json`` and (if asked) the figures.

    Returns:
        The written files.
    """
    out = rep.settings.out_dir
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "table1.json", out / "table1.md", out / "reproduce_settings.json", out / "pareto.json"]
    written[0].write_text(json.dumps(table1_data(rep), indent=2) + "\n")
    written[1].write_text(format_table(rep))
    written[2].write_text(json.dumps(rep.settings.to_dict(), indent=2) + "\n")
    # pareto.json keeps the baselines' points (the cases and TO-3), to be redrawn with more.
    points = [ParetoPoint.styled(name, c.metrics.to_dict()) for name, c in rep.cases.items()]
    points += [ParetoPoint.styled(name, row) for name, row in rep.extra.items()]
    written[3].write_text(json.dumps(pareto_data(rep.sweeps, points), indent=2) + "\n")
    if rep.settings.figures:
        cs1, nm1 = rep.episodes["CS-1"].series, rep.episodes["NM-1"].series
        if cs1 is None or nm1 is None:
            raise NmGymError("the CS-1 and NM-1 episodes must be recorded (record_tip=True) to draw the figures")
        b1 = rep.cases["NM-1"].b
        written.append(
            plot_time_series(cs1, f"CS-1: qdot* = {rep.cases['CS-1'].rate_rad_s} rad/s", out / "fig2_cs1.png")
        )
        written.append(
            plot_time_series(
                nm1, f"NM-1: qdot* = b det J, b = {b1:.4g} (rad/s)/m$^3$ (same distance as CS-1)", out / "fig3_nm1.png"
            )
        )
        tips = {
            name: ep.series.tip_position_m
            for name, ep in rep.episodes.items()
            if ep.series is not None and ep.series.tip_position_m is not None
        }
        errors = {name: ep.metrics.max_tracking_error_m for name, ep in rep.episodes.items()}
        written.append(plot_path(rep.circle, tips, out / "path.png", errors))
        learned = learned_point(out, rep.settings.env_kwargs)
        written.append(plot_pareto(rep.sweeps, points, out / "pareto.png", [] if learned is None else [learned]))
    rep.written = written
    return written
