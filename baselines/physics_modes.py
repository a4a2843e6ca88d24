"""Table 1 in each dynamics mode and the study's real-robot figures (Figs. 4-6): its experiment reproduced.

The study ran CS-1 and NM-1 on the real PA-10 under velocity control and plotted joint
rates and joint torques with gravity removed (Figs. 4 and 5) and joint 1's torque for both
(Fig. 6). :func:`run_modes` runs Table 1 in every ``dynamics`` mode of the env
(:data:`nm_gym.params.DYNAMICS_MODES`), each at the reproduction's other settings:

* ``kinematic`` (the study's simulation): Table 1's rows as the reproduction calibrated
  them (``table1.json``'s, to the last digit), and CS-1 and NM-1 run once more for their
  series;
* ``velocity_servo`` (the real robot's drives) and ``computed_torque``: CS-1, then NM-1,
  NM-2 and NM-3 calibrated anew against that mode's CS-1 by Table 1's routine
  (:func:`nm_gym.baselines.calibrate.match_gain`, the same tolerance), the kinematic mode's
  gains as first guesses where the case matches the same figure (NM-1, NM-2). The drives'
  torque there contains gravity (about 25 N m at S2 for either profile), which no speed
  profile changes: NM-3 matches CS-1's peak torque with gravity removed
  (:data:`GRAVITY_REMOVED_KEY`, over every physics step), the study's measured quantity.

Then the study's findings, measured, not assumed (:func:`findings`): NM-1's peak joint
speed against CS-1's (the study: about a third); the overall peak gravity-removed torque
ratio NM-1 / CS-1 against the kinematic mode's ("under velocity control the methods differ
less in torque"); S1's gravity-removed torque near the singularity (std and peak to peak,
:func:`nm_gym.physics_study.joint1_spread_near_p`; the study: steadier under NM). Nothing is
tuned to the study's numbers.

:func:`add_results` puts ``table1_modes.json`` and ``table1_modes.md`` and, in
:data:`FIGURE_MODE`, ``fig4_cs1_servo.png``, ``fig5_nm1_servo.png`` and
``fig6_joint1_servo.png`` into the reproduction's :class:`~nm_gym.baselines.results.ResultSet`.

Precision (measured as :mod:`nm_gym.baselines.report`'s, with ``kp`` one ulp off): at a fixed
gain the physics modes' figures moved by up to 4e-11 relative (the gravity-removed peaks; the
distances not at all), their dense series by up to 4e-11 of their range and the tracking errors
by 1e-10; rerun so, the whole reproduction wrote the same ``table1_modes.json`` (calibrations
included) and the same figure digests. The reproduction's digits
(:data:`~nm_gym.baselines.report.TABLE1_DIGITS`, :data:`~nm_gym.baselines.report.NOISY_KEYS`)
hold them, as they hold the kinematic rows, which are therefore ``table1.json``'s to the digit.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nm_gym.baselines.calibrate import MATCH_METRICS, match_gain, next_study_b_guess
from nm_gym.baselines.plots import Joint1Curve, joint1_data, physics_series_data, plot_joint1, plot_physics_series
from nm_gym.baselines.report import NOISY_KEYS, TABLE1_DIGITS
from nm_gym.baselines.results import ResultSet, round_keys
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES
from nm_gym.errors import NmGymError
from nm_gym.model import ACTIVE_JOINT_NAMES
from nm_gym.params import DYNAMICS_MODES, EnvParams
from nm_gym.physics_study import NEAR_P_WRIST_DISTANCE_M, CaseResult, joint1_spread_near_p, near_p_window, run_case
from nm_gym.policies import ConstantSpeed, NaturalMotion

# The mode whose CS-1 and NM-1 are drawn as the study's Figs. 4-6 (its real-robot runs: velocity control).
FIGURE_MODE = "velocity_servo"
FIGURE_FILES: tuple[str, ...] = ("fig4_cs1_servo.png", "fig5_nm1_servo.png", "fig6_joint1_servo.png")
# The peak torque with gravity removed (N m), over every physics step: what NM-3 matches in a physics mode.
GRAVITY_REMOVED_KEY = "peak_joint_torque_gravity_removed_nm"
# The first guesses lie within about 2 % of the gains (the kinematic mode's NM-1 and NM-2 within
# 0.5 %, NM-3's power law within 2 %): the first bracket grows by this factor (Table 1's 1.5,
# from a first guess far off, would cost two or three more episodes of 1-3 s each).
GUESS_GROWTH = 1.03
# The keys of every row of table1_modes.json.
ROW_KEYS: tuple[str, ...] = (
    "rule",
    "rate_rad_s",
    "b",
    "distance_m",
    "peak_joint_speed_rad_s",
    "peak_joint_speed_joint",
    "peak_joint_torque_nm",
    "peak_joint_torque_joint",
    GRAVITY_REMOVED_KEY,
    "peak_joint_torque_gravity_removed_joint",
    "work_j",
    "max_tracking_error_m",
    "completed",
)
# The study's simulated NM-1 / CS-1 peak joint speed (Table 1); its robot runs: "about a third".
STUDY_SPEED_RATIO = STUDY_CASES["NM-1"]["peak_joint_speed_rad_s"] / STUDY_CASES["CS-1"]["peak_joint_speed_rad_s"]
# "About a third" read as within this fraction of 1/3 (the only threshold of the findings; the others compare).
ABOUT_A_THIRD_RELATIVE = 0.25


def matched_key(case: str, dynamics: str) -> str:
    """The figure NM case ``case`` matches to CS-1's in ``dynamics`` (a ``table1_modes.json`` row key).

    Raises:
        NmGymError: an unknown case or mode.
    """
    if case not in STUDY_CASE_MATCH or dynamics not in DYNAMICS_MODES:
        raise NmGymError(f"no matched figure for case {case!r} in mode {dynamics!r}")
    match = STUDY_CASE_MATCH[case]
    return GRAVITY_REMOVED_KEY if match == "peak-torque" and dynamics != "kinematic" else MATCH_METRICS[match]


@dataclass
class ModeRun:
    """Table 1 in one mode and the runs behind its findings.

    Attributes:
        dynamics: the mode.
        rows: ``"CS-1"`` ... ``"NM-3"`` -> their figures (:data:`ROW_KEYS`).
        calibration: NM case -> ``match``, ``metric``, ``target``, ``achieved``,
            ``relative_error``, ``n_runs``.
        cs1, nm1: CS-1's and NM-1's runs (dense in a physics mode).
        params: the mode's env settings.
    """

    dynamics: str
    rows: dict[str, dict[str, Any]]
    calibration: dict[str, dict[str, Any]]
    cs1: CaseResult
    nm1: CaseResult
    params: EnvParams

    def findings(self) -> dict[str, Any]:
        """:func:`findings` of this mode's CS-1 and NM-1."""
        return findings(self.rows, self.cs1, self.nm1, self.params)


@dataclass
class ModesReport:
    """:func:`run_modes`' result: one :class:`ModeRun` per mode, in :data:`DYNAMICS_MODES` order."""

    modes: dict[str, ModeRun]
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    tolerance: float = 0.0

    def to_doc(self) -> dict[str, Any]:
        """The content of ``table1_modes.json`` (unrounded)."""
        found = {name: run.findings() for name, run in self.modes.items()}
        kinematic = found.get("kinematic")
        for name, f in found.items():
            if kinematic is not None and name != "kinematic":
                f["differ_less_in_torque_than_kinematic"] = _closer_to_one(
                    f["peak_torque_gravity_removed_ratio_nm1_over_cs1"],
                    kinematic["peak_torque_gravity_removed_ratio_nm1_over_cs1"],
                )
        return {
            "modes": {
                name: {"cases": run.rows, "calibration": run.calibration, "findings": found[name]}
                for name, run in self.modes.items()
            },
            "figure_mode": FIGURE_MODE,
            "near_p_wrist_distance_m": NEAR_P_WRIST_DISTANCE_M,
            "study_speed_ratio_nm1_over_cs1": STUDY_SPEED_RATIO,
            "tolerance": self.tolerance,
            "env_kwargs": self.env_kwargs,
        }


def _finite(value: float) -> float | None:
    """``value``, or None where it is not finite (a window without samples): JSON has no NaN that compares equal."""
    return float(value) if math.isfinite(value) else None


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b == 0.0 else a / b


def _closer_to_one(ratio: float | None, reference: float | None) -> bool | None:
    """Whether NM-1 and CS-1 differ less at ``ratio`` than at ``reference`` (both NM-1 / CS-1)."""
    if ratio is None or reference is None or ratio <= 0.0 or reference <= 0.0:
        return None
    return abs(math.log(ratio)) < abs(math.log(reference))


def peak_gravity_removed_per_joint(result: CaseResult) -> NDArray[np.float64]:
    """The peak |torque with gravity removed| (6,) of each joint (N m), over every physics step where recorded."""
    peaks = np.abs(result.series.joint_torque_gravity_removed_nm).max(axis=0)
    if result.dense is not None:
        peaks = np.maximum(peaks, np.abs(result.dense.joint_torque_gravity_removed_nm).max(axis=0))
    return peaks


def findings(
    rows: Mapping[str, Mapping[str, Any]], cs1: CaseResult, nm1: CaseResult, params: EnvParams
) -> dict[str, Any]:
    """The study's findings in one mode, measured (module docstring).

    Args:
        rows: the mode's Table 1 rows (``"CS-1"`` ... ``"NM-3"``).
        cs1, nm1: CS-1's and NM-1's runs (dense in a physics mode: joint 1's window at every physics step).
        params: the mode's env settings (its ramps bound the window).

    Returns:
        The ratios NM-1 / CS-1 (peak joint speed, peak gravity-removed torque overall and per
        joint), NM-2 / CS-1 and NM-3 / CS-1 distance, joint 1's spread near P for both and
        its ratios, and the verdicts ``speed_about_a_third`` and ``joint1_steadier_under_nm``
        (None where a window has no samples).
    """
    c, n = rows["CS-1"], rows["NM-1"]
    ramp = params.ramp_time if params.ramp else 0.0
    spreads = {
        name: {
            k: _finite(v) if isinstance(v, float) else v
            for k, v in joint1_spread_near_p(r, ramp, params.duration).items()
        }
        for name, r in (("cs1", cs1), ("nm1", nm1))
    }
    speed = n["peak_joint_speed_rad_s"] / c["peak_joint_speed_rad_s"]
    per_joint = peak_gravity_removed_per_joint(nm1) / peak_gravity_removed_per_joint(cs1)
    std_ratio = _ratio(spreads["nm1"]["std_nm"], spreads["cs1"]["std_nm"])
    ptp_ratio = _ratio(spreads["nm1"]["peak_to_peak_nm"], spreads["cs1"]["peak_to_peak_nm"])
    return {
        "nm1_b": n["b"],
        "peak_joint_speed_ratio_nm1_over_cs1": speed,
        "speed_about_a_third": abs(3.0 * speed - 1.0) <= ABOUT_A_THIRD_RELATIVE,
        "peak_torque_gravity_removed_ratio_nm1_over_cs1": _ratio(n[GRAVITY_REMOVED_KEY], c[GRAVITY_REMOVED_KEY]),
        "peak_torque_gravity_removed_ratio_per_joint": dict(zip(ACTIVE_JOINT_NAMES, per_joint.tolist(), strict=True)),
        "distance_ratio_nm2_over_cs1": rows["NM-2"]["distance_m"] / c["distance_m"],
        "distance_ratio_nm3_over_cs1": rows["NM-3"]["distance_m"] / c["distance_m"],
        "joint1_near_p": spreads,
        "joint1_std_ratio_nm1_over_cs1": std_ratio,
        "joint1_peak_to_peak_ratio_nm1_over_cs1": ptp_ratio,
        "joint1_steadier_under_nm": None
        if std_ratio is None or ptp_ratio is None
        else std_ratio < 1.0 and ptp_ratio < 1.0,
    }


# -- the runs -----------------------------------------------------------------------------------------
def _policies(params: EnvParams) -> tuple[Callable[[float], ConstantSpeed], Callable[[float], NaturalMotion]]:
    """CS and NM with the env's action mapping (``from_env``'s, for an env that :func:`run_case` builds)."""
    rate, signed = params.max_path_rate, params.signed_rate
    return (
        functools.partial(ConstantSpeed, max_path_rate=rate, signed_rate=signed),
        functools.partial(NaturalMotion, max_path_rate=rate, signed_rate=signed),
    )


def _row(rule: str, rate: float | None, b: float | None, figures: Mapping[str, Any]) -> dict[str, Any]:
    """A physics mode's row (:data:`ROW_KEYS`) from :func:`run_case`'s figures."""
    return {"rule": rule, "rate_rad_s": rate, "b": b, **{k: figures[k] for k in ROW_KEYS[3:]}}


def kinematic_row(table1_row: Mapping[str, Any], params: EnvParams) -> dict[str, Any]:
    """A kinematic-mode row (:data:`ROW_KEYS`) from a ``table1.json`` row: its values as they are.

    The kinematic inverse dynamics has no gravity by default (env ``gravity=False``): its
    torque is then the torque with gravity removed; with gravity on, that column is None.
    """
    row = {k: table1_row[k] for k in ROW_KEYS if k in table1_row}
    removed = not params.gravity
    row[GRAVITY_REMOVED_KEY] = table1_row["peak_joint_torque_nm"] if removed else None
    row["peak_joint_torque_gravity_removed_joint"] = table1_row["peak_joint_torque_joint"] if removed else None
    # table1.json keeps the rows of completed episodes only (a limit fails the calibration).
    row["completed"] = True
    return {k: row[k] for k in ROW_KEYS}


def kinematic_mode(
    env_kwargs: Mapping[str, Any],
    cases: Mapping[str, Mapping[str, Any]],
    calibration: Mapping[str, Mapping[str, Any]],
) -> ModeRun:
    """The kinematic mode's :class:`ModeRun`: Table 1's rows and calibrations, CS-1 and NM-1 run again for their series.

    Args:
        env_kwargs: the reproduction's env keyword arguments (kinematic).
        cases: ``table1.json``'s ``cases`` (unrounded).
        calibration: ``table1.json``'s ``calibration``.

    Raises:
        NmGymError: the runs do not give Table 1's distances (the env is not the reproduction's).
    """
    params = EnvParams.from_kwargs({**env_kwargs, "dynamics": "kinematic"})
    cs_of, nm_of = _policies(params)
    cs1 = run_case(params, cs_of(cases["CS-1"]["rate_rad_s"]))
    nm1 = run_case(params, nm_of(cases["NM-1"]["b"]))
    for name, run in (("CS-1", cs1), ("NM-1", nm1)):
        if run.figures["distance_m"] != cases[name]["distance_m"]:
            raise NmGymError(
                f"the kinematic {name} run travels {run.figures['distance_m']!r} m, Table 1's {cases[name]['distance_m']!r} m"
            )
    rows = {name: kinematic_row(row, params) for name, row in cases.items()}
    cal = {name: {**c, "metric": MATCH_METRICS[c["match"]]} for name, c in calibration.items()}
    return ModeRun("kinematic", rows, cal, cs1, nm1, params)


def physics_mode(
    env_kwargs: Mapping[str, Any],
    dynamics: str,
    *,
    cs_rate_rad_s: float,
    b_guesses: Mapping[str, float],
    tolerance: float,
    log: Callable[[str], None] = print,
) -> ModeRun:
    """A physics mode's :class:`ModeRun`: CS-1, and NM-1..3 calibrated against it in that mode.

    Args:
        env_kwargs: the reproduction's env keyword arguments (``dynamics`` is set here).
        dynamics: ``"velocity_servo"`` or ``"computed_torque"``.
        cs_rate_rad_s: CS-1's path rate (rad/s).
        b_guesses: first guesses ((rad/s)/m^3) of the cases that match the same figure as in
            the kinematic mode (NM-1, NM-2: its gains); NM-3's is the power law through this
            mode's NM-1 and NM-2 (:func:`~nm_gym.baselines.calibrate.next_study_b_guess`).
        tolerance: relative tolerance of each calibration on its matched figure.
        log: called with one progress line at a time.

    Raises:
        NmGymError: a bad mode or settings; ``CalibrationError`` if a case cannot be matched.
    """
    if dynamics == "kinematic" or dynamics not in DYNAMICS_MODES:
        raise NmGymError(f"dynamics must be a physics mode, one of {DYNAMICS_MODES[1:]}, got {dynamics!r}")
    params = EnvParams.from_kwargs({**env_kwargs, "dynamics": dynamics})
    cs_of, nm_of = _policies(params)
    log(f"{dynamics}: CS-1 at qdot* = {cs_rate_rad_s} rad/s")
    cs1 = run_case(params, cs_of(cs_rate_rad_s), dense=True)
    reference = cs1.figures
    rows = {"CS-1": _row("cs", cs_rate_rad_s, None, reference)}
    calibration: dict[str, dict[str, Any]] = {}
    calibrated: dict[str, tuple[float, Mapping[str, Any]]] = {}
    results: dict[str, CaseResult] = {}
    for case, match in STUDY_CASE_MATCH.items():
        key = matched_key(case, dynamics)
        guess = (
            b_guesses[case]
            if case in b_guesses
            else next_study_b_guess(case, reference, calibrated, torque_key=GRAVITY_REMOVED_KEY)
        )
        log(
            f"{dynamics} {case}: calibrating b so that {key} = {reference[key]:.6g} (CS-1), first guess b = {guess:.4g}"
        )

        # NM-1's runs keep their dense samples: its calibrated run is the figures' (no run more at 1-3 s).
        def measure(b: float, key: str = key, dense: bool = case == "NM-1") -> tuple[float, bool, CaseResult]:
            r = run_case(params, nm_of(b), dense=dense)
            return float(r.figures[key]), not r.figures["completed"], r

        found = match_gain(
            measure, reference[key], key, gain_guess=guess, tolerance=tolerance, growth=GUESS_GROWTH, progress=log
        )
        log(
            f"  b = {found.gain:.6g} (rad/s)/m^3 ({found.value / reference[key] - 1.0:+.2e} relative, {found.n_runs} runs)"
        )
        rows[case] = _row("nm", None, found.gain, found.result.figures)
        calibrated[case] = (found.gain, found.result.figures)
        results[case] = found.result
        calibration[case] = {
            "match": match,
            "metric": key,
            "target": reference[key],
            "achieved": found.value,
            "relative_error": found.value / reference[key] - 1.0,
            "n_runs": found.n_runs,
        }
    return ModeRun(dynamics, rows, calibration, cs1, results["NM-1"], params)


def run_modes(
    env_kwargs: Mapping[str, Any],
    cases: Mapping[str, Mapping[str, Any]],
    calibration: Mapping[str, Mapping[str, Any]],
    *,
    tolerance: float,
    log: Callable[[str], None] = print,
) -> ModesReport:
    """Table 1 in every mode of :data:`DYNAMICS_MODES` (module docstring).

    Args:
        env_kwargs: the reproduction's env keyword arguments (its ``dynamics`` kinematic).
        cases: the reproduction's ``table1.json`` ``cases`` (unrounded): the kinematic rows.
        calibration: its ``calibration``.
        tolerance: the calibrations' relative tolerance (the reproduction's).
        log: called with one progress line at a time.

    Raises:
        NmGymError: ``env_kwargs`` set a physics mode; ``CalibrationError`` on a miss.
    """
    if env_kwargs.get("dynamics", "kinematic") != "kinematic":
        raise NmGymError(
            f"the kinematic rows are Table 1's: its env must be kinematic, got dynamics={env_kwargs['dynamics']!r}"
        )
    modes = {"kinematic": kinematic_mode(env_kwargs, cases, calibration)}
    # NM-1 and NM-2 match the same figures in every mode: the kinematic gains are their first guesses.
    guesses = {case: cases[case]["b"] for case in ("NM-1", "NM-2")}
    for dynamics in DYNAMICS_MODES[1:]:
        modes[dynamics] = physics_mode(
            env_kwargs,
            dynamics,
            cs_rate_rad_s=cases["CS-1"]["rate_rad_s"],
            b_guesses=guesses,
            tolerance=tolerance,
            log=log,
        )
    return ModesReport(modes, dict(env_kwargs), tolerance)


# -- the files ----------------------------------------------------------------------------------------
def rounded(doc: Mapping[str, Any]) -> dict[str, Any]:
    """``table1_modes.json``'s content with its noisy keys rounded first, as ``table1.json``'s are."""
    return dict(round_keys(doc, NOISY_KEYS))


def _num(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _with_joint(value: float | None, joint: str | None) -> str:
    return "-" if value is None else f"{value:.3f} ({joint})"


def _yes(value: bool | None, yes: str, no: str) -> str:
    return "no samples in the window" if value is None else (yes if value else no)


def format_modes_table(doc: Mapping[str, Any]) -> str:
    """``table1_modes.md``: Table 1 in each mode, the calibrations and the findings, from a rounded ``table1_modes.json`` content."""
    modes = doc["modes"]
    lines = [
        "## Table 1 in each dynamics mode",
        "",
        "| case | mode | b [(rad/s)/m^3] | distance [m] | peak joint speed [rad/s] | peak joint torque [N m] | peak torque, gravity removed [N m] | work [J] | peak tracking error [mm] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for case in STUDY_CASES:
        for mode, m in modes.items():
            r = m["cases"][case]
            end = "" if r["completed"] else " (ended early)"
            lines.append(
                f"| {case} | {mode}{end} | {_num(r['b'])} | {r['distance_m']:.3f} | "
                f"{_with_joint(r['peak_joint_speed_rad_s'], r['peak_joint_speed_joint'])} | "
                f"{_with_joint(r['peak_joint_torque_nm'], r['peak_joint_torque_joint'])} | "
                f"{_with_joint(r[GRAVITY_REMOVED_KEY], r['peak_joint_torque_gravity_removed_joint'])} | "
                f"{r['work_j']:.3f} | {1e3 * r['max_tracking_error_m']:.3g} |"
            )
    physics = [mode for mode in modes if mode != "kinematic"]
    gravity = ", ".join(
        f"{mode} {modes[mode]['cases']['CS-1']['peak_joint_torque_nm']:.1f} N m ({modes[mode]['cases']['CS-1']['peak_joint_torque_joint']})"
        for mode in physics
    )
    lines += [
        "",
        "CS-1 runs at the study's rate in every mode; NM-1, NM-2 and NM-3 are calibrated anew in each mode",
        f"against that mode's CS-1 (distance, peak joint speed, peak torque; within {doc['tolerance']:.1%}, Table 1's",
        "routine). The kinematic rows are Table 1's (`table1.md`). In the physics modes the drives' torque",
        f"contains gravity, which no speed profile changes (CS-1's peak: {gravity}):",
        "there NM-3 matches CS-1's peak torque with gravity removed, the study's measured quantity, and the",
        "work is the drives' (gravity included). The physics modes' arm has motor inertia and viscous friction",
        "(docs/model.md), which the gravity-removed torque contains, as a measured one would; the kinematic",
        "inverse dynamics has neither, nor gravity (its torque is its gravity-removed torque).",
        "Peaks are over every physics step.",
        "",
        "## Calibrations (NM against CS-1, in each mode)",
        "",
        "| mode | case | matched | target | achieved | relative error | runs |",
        "|---|---|---|---|---|---|---|",
    ]
    for mode, m in modes.items():
        for case, c in m["calibration"].items():
            lines.append(
                f"| {mode} | {case} | {c['metric']} | {c['target']:.6g} | {c['achieved']:.6g} | {c['relative_error']:+.2e} | {c['n_runs']} |"
            )
    lines += [
        "",
        "## The study's findings, checked",
        "",
        "| mode | NM-1/CS-1 peak joint speed | NM-1/CS-1 peak torque, gravity removed | NM-2/CS-1 distance | NM-3/CS-1 distance | S1 near P, CS-1: std / p-p [N m] | NM-1: std / p-p [N m] | NM-1/CS-1 std | NM-1/CS-1 p-p |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, m in modes.items():
        f = m["findings"]
        cs, nm = f["joint1_near_p"]["cs1"], f["joint1_near_p"]["nm1"]
        lines.append(
            f"| {mode} | {f['peak_joint_speed_ratio_nm1_over_cs1']:.3f} | {_num(f['peak_torque_gravity_removed_ratio_nm1_over_cs1'])} | "
            f"{f['distance_ratio_nm2_over_cs1']:.3f} | {f['distance_ratio_nm3_over_cs1']:.3f} | "
            f"{_num(cs['std_nm'])} / {_num(cs['peak_to_peak_nm'])} | {_num(nm['std_nm'])} / {_num(nm['peak_to_peak_nm'])} | "
            f"{_num(f['joint1_std_ratio_nm1_over_cs1'])} | {_num(f['joint1_peak_to_peak_ratio_nm1_over_cs1'])} |"
        )
    lines += [
        "",
        "Per joint, NM-1/CS-1 peak torque with gravity removed:",
        "",
    ]
    for mode, m in modes.items():
        per_joint = ", ".join(
            f"{j} {v:.3f}" for j, v in m["findings"]["peak_torque_gravity_removed_ratio_per_joint"].items()
        )
        lines.append(f"* {mode}: {per_joint}")
    kinematic = modes.get("kinematic", {}).get("findings", {})
    lines += [
        "",
        f"S1 near P: the wrist centre within {doc['near_p_wrist_distance_m']} m of the S1 axis (the circle passes 0.0702 m from it)",
        "while the ramps are at full rate, at every physics step (the kinematic mode: every control step).",
        f"The study: NM-1's peak joint speed about 1/3 of CS-1's (its simulation {doc['study_speed_ratio_nm1_over_cs1']:.3f}; read here as",
        f"within {ABOUT_A_THIRD_RELATIVE:.0%} of 1/3); under velocity control the methods differ less in torque overall, except",
        "joint 1 near the singularity, where NM's torque is steadier. Ours:",
        "",
    ]
    for mode, m in modes.items():
        f = m["findings"]
        speed = f["peak_joint_speed_ratio_nm1_over_cs1"]
        torque = f["peak_torque_gravity_removed_ratio_nm1_over_cs1"]
        parts = [
            f"peak joint speed {speed:.3f} of CS-1's: {_yes(f['speed_about_a_third'], 'about 1/3, agrees', 'not about 1/3, disagrees')}",
            f"S1 near P std {_num(f['joint1_std_ratio_nm1_over_cs1'])}, p-p {_num(f['joint1_peak_to_peak_ratio_nm1_over_cs1'])} of CS-1's: "
            + _yes(f["joint1_steadier_under_nm"], "steadier under NM, agrees", "not steadier under NM, disagrees"),
        ]
        if "differ_less_in_torque_than_kinematic" in f:
            differ = f["differ_less_in_torque_than_kinematic"]
            verdict = _yes(
                differ,
                "the methods differ less than in the kinematic mode, agrees",
                "the methods differ more than in the kinematic mode, disagrees",
            )
            parts.append(
                f"peak torque with gravity removed {_num(torque)} of CS-1's against the kinematic mode's "
                f"{_num(kinematic.get('peak_torque_gravity_removed_ratio_nm1_over_cs1'))}: {verdict}"
            )
        lines.append(f"* {mode}: " + "; ".join(parts) + ".")
    if FIGURE_MODE in modes:
        lines += ["", f"Figures of the {FIGURE_MODE} mode: " + ", ".join(f"`{name}`" for name in FIGURE_FILES) + "."]
    env_kwargs = doc.get("env_kwargs") or {}
    env_text = json.dumps(env_kwargs) if env_kwargs else "defaults (the study's settings)"
    lines += ["", f"Environment: {env_text}, in each mode.", ""]
    return "\n".join(lines)


def add_results(out: ResultSet, report: ModesReport, *, figures: bool) -> str:
    """Add ``table1_modes.json``, ``table1_modes.md`` and (``figures``) Figs. 4-6 of :data:`FIGURE_MODE` to ``out``.

    Returns:
        ``table1_modes.md``'s text (the command prints it).

    Raises:
        NmGymError: ``figures`` without :data:`FIGURE_MODE`'s dense runs.
    """
    doc = out.json("table1_modes.json", rounded(report.to_doc()), TABLE1_DIGITS)
    text = format_modes_table(doc)
    out.text("table1_modes.md", text)
    if not figures:
        return text
    run = report.modes.get(FIGURE_MODE)
    if run is None or run.cs1.dense is None or run.nm1.dense is None:
        raise NmGymError(f"the figures need the {FIGURE_MODE} mode's CS-1 and NM-1 with their dense samples")
    fig4, fig5, fig6 = FIGURE_FILES
    b = run.rows["NM-1"]["b"]
    rate = run.rows["CS-1"]["rate_rad_s"]
    titles = {
        fig4: (run.cs1.dense, f"CS-1 under velocity servos: qdot* = {rate:g} rad/s"),
        fig5: (
            run.nm1.dense,
            f"NM-1 under velocity servos: qdot* = b det J, b = {b:.4g} (rad/s)/m$^3$ (CS-1's distance)",
        ),
    }
    for name, (series, title) in titles.items():
        out.figure(name, physics_series_data(series, title), functools.partial(_draw_physics, series, title))
    params = run.params
    ramp = params.ramp_time if params.ramp else 0.0
    found = doc["modes"][FIGURE_MODE]["findings"]["joint1_near_p"]
    curves = []
    for label, key, result in (("CS-1", "cs1", run.cs1), ("NM-1", "nm1", run.nm1)):
        t, torque, near = near_p_window(result, ramp, params.duration)
        s = found[key]
        legend = f"{label} (near P: std {_num(s['std_nm'])} N m, p-p {_num(s['peak_to_peak_nm'])} N m)"
        curves.append(Joint1Curve(label, t, torque, near, legend))
    title6 = f"S1 torque with gravity removed under velocity servos (near P: wrist within {NEAR_P_WRIST_DISTANCE_M} m of the S1 axis)"
    out.figure(fig6, joint1_data(curves, title6), functools.partial(_draw_joint1, curves, title6))
    return text


def _draw_physics(series: Any, title: str, path: Path, meta: Mapping[str, str | None]) -> None:
    plot_physics_series(series, title, path, meta)


def _draw_joint1(curves: list[Joint1Curve], title: str, path: Path, meta: Mapping[str, str | None]) -> None:
    plot_joint1(curves, title, path, meta)
