"""The reproduction's report: Table 1 in Markdown and JSON, the Pareto data, the settings, the figures.

:func:`reproduction_results` collects, for the reproduction's ``out_dir``
(:class:`nm_gym.baselines.results.ResultSet`, written by :mod:`nm_gym.baselines.reproduce`):

* ``table1.json``, ``table1.md``: our figures, the study's, and the ratios its conclusions
  rest on; ``reproduce_settings.json``: the settings of the run;
* ``fig2_cs1.png``, ``fig3_nm1.png``: time series as in the study's Fig. 2 and 3;
* ``path.png``: the circle, P and the actual tip paths (top view);
* ``pareto.png`` (+ ``pareto.json``, to redraw it with more points,
  :func:`nm_gym.baselines.plots.plot_pareto_from_json`): distance against peak joint
  torque and peak joint speed for both families, the study's cases, NM-p*, TO-3 and TO-3r.
  The reproduction reads no other command's files (learned agents are on their leaderboard).
* and, added by :func:`nm_gym.baselines.physics_modes.add_results`, ``table1_modes.json``,
  ``table1_modes.md`` and the study's Figs. 4-6 under velocity servos.

Precision (measured by rerunning with ``kp`` one ulp off and the cap 1e-13 relative off, which
moves every run as another CPU or MuJoCo build does, ~1e-13 relative). A value whose spread
across machines is ``s`` (relative) flips its last kept digit with a chance of about ``s /
unit``, so a file of ``n`` values stays unchanged only if ``n s / unit`` is small: it is the
number of digits that must follow from the spread, not the other way round. The scripted runs
and the calibrations move by <= 3e-12 relative: :data:`TABLE1_DIGITS` significant digits
(``unit`` >= 1e-6: about 400 values in table1.json and pareto.json, a flip somewhere with a
chance of ~1e-3; 10 digits would flip one almost surely). The tracking errors (integrator
noise, 2e-8 relative) and the calibrations' relative errors (a difference, 6e-7 relative) are
kept at :data:`NOISY_KEYS`' digits; the toppra rows (TO-3, TO-3r) at :data:`TOPPRA_DIGITS`:
toppra's control-aligned plans move by up to ~3e-7 with such a change (a plan's grid depends on
its own previous solve) and TO-3's run's peak torque by 1.2e-6 (some 20 such values: 4 digits
would flip one with a chance of ~3 %, 3 digits ~0.3 %); TO-3r's re-plan picks its caps' scale
on a lattice, so its fitted run did not move at all. TO-3r's excesses over the caps at absolute decimals
(:data:`TOPPRA_EXCESS_DECIMALS`; its first plan's run, :data:`UNFITTED_EXCESS_DECIMALS`: that
plan's distance is bracketed to 1e-4 m only, and its excess moved by 8e-5).
The Markdown table is rendered from the rounded document, so it changes only with it.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from nm_gym.baselines.plots import (
    ParetoPoint,
    pareto_data,
    pareto_figure_data,
    path_data,
    plot_pareto,
    plot_path,
    plot_time_series,
    time_series_data,
)
from nm_gym.baselines.results import ResultSet, round_keys
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES
from nm_gym.baselines.sweep import Sweep
from nm_gym.envs.circle_tracking import EPISODE_METRICS
from nm_gym.errors import NmGymError
from nm_gym.outputs import round_floats
from nm_gym.path import EllipsePath
from nm_gym.rollout import TimeSeries

# The keys every row of table1.json has (its JSON schema): the rule, its parameter, the metrics.
CASE_KEYS: tuple[str, ...] = ("rule", "rate_rad_s", "b", *EPISODE_METRICS)
# Significant digits of the reproduction's JSON files (module docstring).
TABLE1_DIGITS = 6
NOISY_KEYS: dict[str, int] = {"max_tracking_error_m": 3, "relative_error": 3}
TOPPRA_DIGITS = 3
TOPPRA_EXCESS_DECIMALS, UNFITTED_EXCESS_DECIMALS = 3, 2
# The rows (and Pareto points) planned by toppra.
TOPPRA_ROWS: tuple[str, ...] = ("TO-3", "TO-3r")
# What the Markdown's rule column says of the rows beyond the study.
_RULES = {
    "time-optimal": "toppra, CS-1's peak torque as cap, ramps off",
    "time-optimal-ramped": "toppra, CS-1's peak torque as cap, under the env's ramps, ramps on",
}


def rounded(doc: Mapping[str, Any]) -> dict[str, Any]:
    """``doc`` (a ``table1.json`` or ``pareto.json`` content) with its noisy keys and toppra rows rounded first (module docstring)."""
    out = round_keys(doc, NOISY_KEYS)
    extra = out.get("beyond_the_study")
    if isinstance(extra, dict):
        out["beyond_the_study"] = {
            k: round_floats(v, TOPPRA_DIGITS) if k in TOPPRA_ROWS else v for k, v in extra.items()
        }
        row = out["beyond_the_study"].get("TO-3r")
        if isinstance(row, dict):
            # Excesses over the caps are differences: absolute decimals. The fitted run's moves by
            # ~1e-6 (its plan's 3e-7), the first plan's run's by 8e-5 (that plan's bracket is 1e-4 m).
            for part, decimals in (
                (row, TOPPRA_EXCESS_DECIMALS),
                (row.get("executed_unfitted"), UNFITTED_EXCESS_DECIMALS),
            ):
                if isinstance(part, dict) and isinstance(part.get("cap_excess"), float):
                    part["cap_excess"] = round(part["cap_excess"], decimals)
    points = out.get("points")
    if isinstance(points, list):
        out["points"] = [round_floats(p, TOPPRA_DIGITS) if p.get("label") in TOPPRA_ROWS else p for p in points]
    return out


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _dec(value: float) -> str:
    return f"{value:.3f}"


def _sig(value: float) -> str:
    """A toppra figure at the significant digits it is known to (:data:`TOPPRA_DIGITS`)."""
    return f"{value:.{TOPPRA_DIGITS}g}"


def format_table(table1: Mapping[str, Any]) -> str:
    """Table 1 (ours next to the study's), the ratios and the calibrations, in Markdown, from a ``table1.json`` content."""
    cases, extra, calibration = table1["cases"], table1.get("beyond_the_study") or {}, table1["calibration"]
    lines = [
        "## Table 1: ours vs the study",
        "",
        "| case | rule | b ours [(rad/s)/m^3] | b study [its unit] | distance [m] ours | study | peak joint speed [rad/s] ours | study | peak joint torque [N m] ours | study | work [J] ours | study 'power' [its unit] |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, c in cases.items():
        s = STUDY_CASES[name]
        rule = (
            f"qdot* = {c['rate_rad_s']:g} rad/s"
            if c["rule"] == "cs"
            else f"qdot* = b det J, {STUDY_CASE_MATCH[name]} as CS-1"
        )
        lines.append(
            f"| {name} | {rule} | {_fmt(c['b'], 3)} | {_fmt(s['b'], 2)} | {c['distance_m']:.3f} | {s['distance_m']:.2f} | "
            f"{c['peak_joint_speed_rad_s']:.3f} ({c['peak_joint_speed_joint']}) | {s['peak_joint_speed_rad_s']:.3f} | "
            f"{c['peak_joint_torque_nm']:.3f} ({c['peak_joint_torque_joint']}) | {s['peak_joint_torque_nm']:.3f} | "
            f"{c['work_j']:.3f} | {s['power_study_unit']:.1f} |"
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
    for name, r in table1["ratios"].items():
        lines.append(f"| {name} | {r['ours']:.3f} | {r['study']:.3f} | {r['ours'] / r['study']:.3f} |")
    lines += [
        "",
        "## Calibrations (NM against CS-1)",
        "",
        "| case | matched | target | achieved | relative error | runs |",
        "|---|---|---|---|---|---|",
    ]
    for name, cal in calibration.items():
        lines.append(
            f"| {name} | {cal['match']} | {cal['target']:.6g} | {cal['achieved']:.6g} | {cal['relative_error']:+.2e} | {cal['n_runs']} |"
        )
    if extra:
        nm3 = cases["NM-3"]["distance_m"]
        lines += [
            "",
            "## Beyond the study: the best power law and the time-optimal ceilings",
            "",
            "| case | rule | distance [m] | vs NM-3 | peak joint speed [rad/s] | peak joint torque [N m] | work [J] | source |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, row in extra.items():
            rule = _RULES.get(row["rule"], row["rule"])
            if row["rule"] == "nm-power":
                rule = f"qdot* = k det J^(1-p), p* = {row['p']:.3f}, k* = {row['k']:.4g}, CS-1's peak torque as cap"
            # toppra's rows are known to TOPPRA_DIGITS significant digits: shown so.
            num = _sig if name in TOPPRA_ROWS else _dec
            lines.append(
                f"| {name} | {rule} | {num(row['distance_m'])} | {row['distance_m'] / nm3:.2f} | "
                f"{num(row['peak_joint_speed_rad_s'])} ({row['peak_joint_speed_joint']}) | "
                f"{num(row['peak_joint_torque_nm'])} ({row['peak_joint_torque_joint']}) | {num(row['work_j'])} | {row['source']} |"
            )
        for name in TOPPRA_ROWS:
            if name in extra:
                planned = extra[name]["planned"]
                lines.append("")
                lines.append(
                    f"{name} as planned: {_sig(planned['distance_m'])} m in {_sig(planned['duration_s'])} s, peak torque "
                    f"{_sig(planned['peak_joint_torque_nm'])} N m, peak joint speed {_sig(planned['peak_joint_speed_rad_s'])} rad/s."
                )
        if "TO-3r" in extra:
            row = extra["TO-3r"]
            first, fitted = row["executed_unfitted"], row["planned_fitted"]
            lines.append(
                f"TO-3r's plan run with the env's ramps: {_sig(first['distance_m'])} m at {first['cap_excess']:+.0%} vs the caps "
                f"(in a ramped step the env's qddot* is not constant, as toppra's model has it); re-planned under "
                f"{row['torque_scale']:.3f} x the caps ({_sig(fitted['distance_m'])} m planned, {row['fit_tries']} re-plans), its run "
                f"(the row) is {row['cap_excess']:+.1%} vs the caps, {'completed' if row['completed'] else 'ended on a limit'}."
            )
    env_kwargs = table1.get("env_kwargs") or {}
    env_text = json.dumps(env_kwargs) if env_kwargs else "defaults (the study's settings)"
    lines += ["", f"Environment: {env_text}.", ""]
    return "\n".join(lines)


class ReproductionResults(ResultSet):
    """The reproduction's :class:`ResultSet` and its ``table1.md`` and ``table1_modes.md`` texts (printed by the command)."""

    table1_markdown: str = ""
    modes_markdown: str = ""


def reproduction_results(
    out_dir: str | Path,
    *,
    table1: Mapping[str, Any],
    settings: Mapping[str, Any],
    sweeps: Sequence[Sweep],
    points: Sequence[ParetoPoint],
    series: Mapping[str, TimeSeries | None],
    max_tracking_error_m: Mapping[str, float],
    circle: EllipsePath,
    figures: bool,
    b_nm1: float | None,
    cs_rate_rad_s: float,
) -> ReproductionResults:
    """Every file of the reproduction (module docstring), not yet written.

    Args:
        out_dir: the results directory.
        table1: ``table1.json``'s content, unrounded.
        settings: ``reproduce_settings.json``'s.
        sweeps: the families' sweeps (``pareto.json``, ``pareto.png``).
        points: the labelled points of the Pareto plot.
        series: the recorded CS-1 and NM-1 runs (with tip positions) for the figures.
        max_tracking_error_m: their largest tip errors (Metres), for the path figure's legend.
        circle: the env's path.
        figures: add the PNG figures.
        b_nm1: NM-1's gain, for its figure's title.
        cs_rate_rad_s: CS-1's rate, for its figure's title.

    Raises:
        NmGymError: ``figures`` without the recorded CS-1 and NM-1 series.
    """
    out = ReproductionResults(out_dir)
    table = out.json("table1.json", rounded(table1), TABLE1_DIGITS)
    out.table1_markdown = format_table(table)
    out.text("table1.md", out.table1_markdown)
    out.json("reproduce_settings.json", settings, TABLE1_DIGITS)
    pareto = rounded(pareto_data(sweeps, points))
    out.json("pareto.json", pareto, TABLE1_DIGITS)
    if not figures:
        return out
    cs1, nm1 = series.get("CS-1"), series.get("NM-1")
    if cs1 is None or nm1 is None or cs1.tip_position_m is None or nm1.tip_position_m is None:
        raise NmGymError("the CS-1 and NM-1 episodes must be recorded (record_tip=True) to draw the figures")
    shown_points = [ParetoPoint(**p) for p in pareto["points"]]  # as pareto.json holds them
    titles = {
        "fig2_cs1.png": (cs1, f"CS-1: qdot* = {cs_rate_rad_s:g} rad/s"),
        "fig3_nm1.png": (nm1, f"NM-1: qdot* = b det J, b = {b_nm1:.4g} (rad/s)/m$^3$ (same distance as CS-1)"),
    }
    for name, (ts, title) in titles.items():
        out.figure(name, time_series_data(ts, title), functools.partial(_draw_time_series, ts, title))
    tips = {label: ts.tip_position_m for label, ts in (("CS-1", cs1), ("NM-1", nm1)) if ts.tip_position_m is not None}
    errors = dict(max_tracking_error_m)
    out.figure(
        "path.png",
        path_data(circle, tips, errors),
        lambda path, meta: _drawn(plot_path(circle, tips, path, errors, meta)),
    )
    out.figure(
        "pareto.png",
        pareto_figure_data(sweeps, shown_points),
        lambda path, meta: _drawn(plot_pareto(sweeps, shown_points, path, metadata=meta)),
    )
    return out


def _draw_time_series(ts: TimeSeries, title: str, path: Path, meta: Mapping[str, str]) -> None:
    """Draw Fig. 2 or 3 (:func:`plot_time_series`) into ``path`` with the PNG metadata ``meta``."""
    plot_time_series(ts, title, path, meta)


def _drawn(path: Path) -> None:
    """A drawing function's result, dropped (:meth:`ResultSet.figure` takes functions returning nothing)."""
    del path
