"""Evaluate one scripted speed profile: ``python -m nm_gym.baselines.evaluate``.

Examples::

    python -m nm_gym.baselines.evaluate --policy cs --rate 0.279
    python -m nm_gym.baselines.evaluate --policy nm --b 7.76
    python -m nm_gym.baselines.evaluate --policy nm --match distance --rate 0.279   # NM-1
    python -m nm_gym.baselines.evaluate --policy nmp --k 4.04 --p 0.4
    python -m nm_gym.baselines.evaluate --policy nmp --match peak-torque --rate 0.279 --p 0.4
    python -m nm_gym.baselines.evaluate --policy cs --rate 0.2 --env-kwargs '{"kp": 10}' --json out.json
    python -m nm_gym.baselines.search --out /tmp/search.json   # then its schedule at 95 % of its gain:
    python -m nm_gym.baselines.evaluate --policy search --search-file /tmp/search.json --gain-fraction 0.95

``--match`` calibrates b so that NM's distance, peak joint speed or peak joint torque
equals that of the CS run at ``--rate`` (for ``--policy nmp``, NM-p's k at the given ``--p``:
``qdot* = k sgn(det J) |det J|^(1-p)``). Bad arguments (a bad ``--json`` path included)
exit with code 2 and a message before any run. ``--policy search`` runs the best schedule of
a :mod:`nm_gym.baselines.search` results file (NM-p times its phase harmonics), its ``k``
scaled by ``--gain-fraction`` (1: the schedule as found).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym

from nm_gym.baselines.calibrate import (
    DEFAULT_TOLERANCE,
    MATCH_METRICS,
    Calibration,
    calibrate_nm,
    calibrate_nm_power,
    initial_b_guess,
    initial_k_guess,
)
from nm_gym.baselines.search import best_schedule
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.outputs import check_output_file, refuse_existing, write_results
from nm_gym.policies import ConstantSpeed, NaturalMotion, NaturalMotionPower, PhaseModulatedNMPower
from nm_gym.rollout import EpisodeMetrics, Policy, make_env, parse_env_kwargs, rollout

# Significant digits of the --json file: a single run's figures move by ~1e-12 relative between
# machines (a calibrated gain as much), so 10 digits hold everything the run determines.
JSON_DIGITS = 10


@dataclass
class EvaluateSettings:
    """One evaluation (saved in the ``--json`` output).

    Attributes:
        policy: ``"cs"``, ``"nm"``, ``"nmp"`` (NM-p) or ``"search"`` (a search's best schedule).
        rate_rad_s: CS's rate, or the CS rate NM (NM-p) is calibrated against (``--match``).
        b: NM's gain ((rad/s)/m^3), unless calibrated.
        match: ``"distance"``, ``"peak-speed"`` or ``"peak-torque"`` to calibrate b (NM-p: k).
        k: NM-p's gain ((rad/s)/m^(3(1-p))), unless calibrated.
        p: NM-p's exponent in [0, 1].
        search_file: ``search``: the results JSON of :mod:`nm_gym.baselines.search`.
        gain_fraction: ``search``: the factor on the schedule's ``k`` (> 0).
        env_kwargs: env keyword arguments (empty: the study's settings).
        tolerance: relative tolerance of the calibration.
        json_path: where to write the result, if anywhere.
    """

    policy: str
    rate_rad_s: float | None = None
    b: float | None = None
    match: str | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    tolerance: float = DEFAULT_TOLERANCE
    json_path: Path | None = None
    k: float | None = None
    p: float | None = None
    search_file: Path | None = None
    gain_fraction: float = 1.0

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise NmGymError(f"policy must be one of {list(POLICIES)}, got {self.policy!r}")
        if self.policy == "search":
            if self.search_file is None:
                raise NmGymError("--policy search needs --search-file, a results JSON of nm_gym.baselines.search")
            given = [name for name, v in (("--rate", self.rate_rad_s), ("--b", self.b), ("--k", self.k), ("--p", self.p), ("--match", self.match)) if v is not None]
            if given:
                raise NmGymError(f"--policy search takes its k, p and phase terms from --search-file; got {', '.join(given)}")
            if not (math.isfinite(self.gain_fraction) and self.gain_fraction > 0.0):
                raise NmGymError(f"--gain-fraction must be a positive finite number, got {self.gain_fraction!r}")
            return
        if self.search_file is not None or self.gain_fraction != 1.0:
            raise NmGymError("--search-file and --gain-fraction apply to --policy search only")
        if self.k is not None and not math.isfinite(self.k):
            raise NmGymError(f"--k must be a finite number, got {self.k!r}")
        if self.policy == "nmp":
            self._check_nmp()
            return
        if self.k is not None or self.p is not None:
            raise NmGymError("--k and --p apply to --policy nmp only")
        if self.rate_rad_s is not None and not (math.isfinite(self.rate_rad_s) and self.rate_rad_s >= 0.0):
            raise NmGymError(f"--rate must be a finite path rate >= 0 rad/s, got {self.rate_rad_s!r}")
        if self.b is not None and not math.isfinite(self.b):
            raise NmGymError(f"--b must be a finite number, got {self.b!r}")
        if self.policy == "cs":
            if self.rate_rad_s is None:
                raise NmGymError("--policy cs needs --rate (rad/s)")
            if self.b is not None or self.match is not None:
                raise NmGymError("--b and --match apply to --policy nm only")
        elif self.match is None:
            if self.b is None:
                raise NmGymError("--policy nm needs --b, or --match with --rate")
            if self.rate_rad_s is not None:
                raise NmGymError("--rate applies to --policy nm only with --match (the CS rate to calibrate against)")
        else:
            if self.match not in MATCH_METRICS:
                raise NmGymError(f"--match must be one of {sorted(MATCH_METRICS)}, got {self.match!r}")
            if self.b is not None:
                raise NmGymError("give either --b or --match, not both")
            if self.rate_rad_s is None or self.rate_rad_s <= 0.0:
                raise NmGymError(
                    f"--match needs --rate > 0 (the CS rate to calibrate against), got {self.rate_rad_s!r}"
                )


    def _check_nmp(self) -> None:
        if self.p is None or not (math.isfinite(self.p) and 0.0 <= self.p <= 1.0):
            raise NmGymError(f"--policy nmp needs --p in [0, 1] (0: NM, 1: CS), got {self.p!r}")
        if self.b is not None:
            raise NmGymError("--b applies to --policy nm only (NM-p's gain is --k)")
        if self.rate_rad_s is not None and not (math.isfinite(self.rate_rad_s) and self.rate_rad_s >= 0.0):
            raise NmGymError(f"--rate must be a finite path rate >= 0 rad/s, got {self.rate_rad_s!r}")
        if self.match is None:
            if self.k is None:
                raise NmGymError("--policy nmp needs --k, or --match with --rate")
            if self.rate_rad_s is not None:
                raise NmGymError("--rate applies to --policy nmp only with --match (the CS rate to calibrate against)")
            return
        if self.match not in MATCH_METRICS:
            raise NmGymError(f"--match must be one of {sorted(MATCH_METRICS)}, got {self.match!r}")
        if self.k is not None:
            raise NmGymError("give either --k or --match, not both")
        if self.rate_rad_s is None or self.rate_rad_s <= 0.0:
            raise NmGymError(f"--match needs --rate > 0 (the CS rate to calibrate against), got {self.rate_rad_s!r}")


# --policy choices: CS, NM (eq. 8), NM-p (k sgn(det J) |det J|^(1-p)).
POLICIES: tuple[str, ...] = ("cs", "nm", "nmp", "search")


@dataclass(frozen=True)
class EvaluateResult:
    """An evaluation: the metrics, the rate and gain used (NM's b, NM-p's k), and the calibration if any."""

    settings: EvaluateSettings
    metrics: EpisodeMetrics
    b: float | None
    reference: EpisodeMetrics | None = None  # the CS run calibrated against
    calibration: Calibration | None = None
    k: float | None = None
    schedule: dict[str, Any] | None = None  # search: the schedule run (k = gain_fraction x the file's), p, a, b

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` content: metrics, plus the rule, rate and gain used (``k`` and ``p`` for NM-p)."""
        s = self.settings
        out: dict[str, Any] = {"policy": s.policy, "match": s.match, "rate_rad_s": s.rate_rad_s, "b": self.b}
        if s.policy == "nmp":
            out.update({"k": self.k, "p": s.p})
        if s.policy == "search" and self.schedule is not None:
            out.update({"search_file": str(s.search_file), "gain_fraction": s.gain_fraction, **self.schedule})
        out.update(self.metrics.to_dict())
        out["env_kwargs"] = s.env_kwargs
        if self.calibration is not None and self.reference is not None:
            out["calibration"] = {
                "matched": MATCH_METRICS[self.calibration.match],
                "target": self.calibration.target,
                "achieved": self.calibration.achieved,
                "relative_error": self.calibration.relative_error,
                "n_runs": self.calibration.n_runs,
                "reference_cs": self.reference.to_dict(),
            }
        return out


def _given(name: str, value: float | None) -> float:
    """A setting the checks of :class:`EvaluateSettings` guarantee is set here."""
    if value is None:
        raise NmGymError(f"{name} is needed here")
    return float(value)


def make_policy(settings: EvaluateSettings, env: gym.Env) -> Policy | None:
    """The policy of ``settings`` with ``env``'s action mapping (``None`` when its gain is to be calibrated).

    Raises:
        NmGymError: the rate or b is outside what the env's action range can command.
    """
    if settings.policy == "cs":
        return ConstantSpeed.from_env(env, _given("--rate", settings.rate_rad_s))
    if settings.policy == "search":
        if settings.search_file is None:
            raise NmGymError("--policy search needs --search-file")
        k, p, a, b = best_schedule(settings.search_file)
        return PhaseModulatedNMPower.from_env(env, settings.gain_fraction * k, p, a, b)
    if settings.match is None:
        if settings.policy == "nmp":
            return NaturalMotionPower.from_env(env, _given("--k", settings.k), _given("--p", settings.p))
        return NaturalMotion.from_env(env, _given("--b", settings.b))
    ConstantSpeed.from_env(env, _given("--rate", settings.rate_rad_s))  # check the reference rate
    return None


def evaluate(settings: EvaluateSettings, env: gym.Env, log: Callable[[str], None] | None = None) -> EvaluateResult:
    """Run (and for ``--match``, first calibrate) the policy of ``settings`` on ``env``.

    Raises:
        NmGymError: a bad rate or b; ``CalibrationError`` if ``--match`` cannot be met.
    """
    policy = make_policy(settings, env)
    if isinstance(policy, PhaseModulatedNMPower):
        schedule = {"k": policy.k, "p": policy.p, "a": policy.a.tolist(), "b": policy.b.tolist()}
        return EvaluateResult(settings, rollout(env, policy).metrics, None, k=policy.k, schedule=schedule)
    if policy is not None:
        return EvaluateResult(settings, rollout(env, policy).metrics, settings.b, k=settings.k)
    rate = _given("--rate", settings.rate_rad_s)
    match = settings.match or ""
    reference = rollout(env, ConstantSpeed.from_env(env, rate)).metrics
    target = getattr(reference, MATCH_METRICS[match])
    if settings.policy == "nmp":
        p = _given("--p", settings.p)
        cal = calibrate_nm_power(
            env, p, match, target, k_guess=initial_k_guess(env, rate, p), tolerance=settings.tolerance, progress=log
        )
        return EvaluateResult(settings, cal.metrics, None, reference, cal, k=cal.b)
    cal = calibrate_nm(
        env, match, target, b_guess=initial_b_guess(env, rate), tolerance=settings.tolerance, progress=log
    )
    return EvaluateResult(settings, cal.metrics, cal.b, reference, cal)


def format_result(result: EvaluateResult) -> str:
    """Human-readable lines of a result."""
    s, m = result.settings, result.metrics
    if s.policy == "cs":
        rule = f"CS, qdot* = {s.rate_rad_s} rad/s"
    elif s.policy == "nmp":
        rule = f"NM-p, qdot* = k sgn(det J) |det J|^(1-p), k = {result.k:.6g} (rad/s)/m^(3(1-p)), p = {s.p:g}"
    elif s.policy == "search":
        sch = result.schedule or {}
        rule = (
            f"search schedule of {s.search_file}: NM-p x exp(sum_j a_j cos(j q*) + b_j sin(j q*)), k = {result.k:.6g} "
            f"({s.gain_fraction:g} x the file's), p = {sch.get('p', float('nan')):.4g}, {len(sch.get('a', []))} harmonics"
        )
    else:
        rule = f"NM, qdot* = b det J, b = {result.b:.6g} (rad/s)/m^3"
    lines = [rule]
    if result.calibration is not None:
        cal = result.calibration
        lines.append(
            f"  calibrated: {MATCH_METRICS[cal.match]} = {cal.achieved:.6g} vs CS at {s.rate_rad_s} rad/s: {cal.target:.6g} ({cal.relative_error:+.2e})"
        )
    status = (
        "completed"
        if m.completed
        else "ended on: " + (", ".join(f for f in LIMIT_FLAGS if getattr(m, f)) or "truncated")
    )
    lines += [
        f"  distance            {m.distance_m:.4f} m",
        f"  peak joint speed    {m.peak_joint_speed_rad_s:.4f} rad/s ({m.peak_joint_speed_joint})",
        f"  peak joint torque   {m.peak_joint_torque_nm:.4f} N m ({m.peak_joint_torque_joint})",
        f"  work                {m.work_j:.4f} J",
        f"  max tracking error  {m.max_tracking_error_m:.3e} m",
        f"  min |det J|         {m.min_abs_det_j:.4e} m^3",
        f"  episode             {m.duration_s:.2f} s, {m.n_steps} steps, {status}",
    ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.evaluate",
        description="Evaluate a constant-speed (cs), natural-motion (nm), power-law (nmp) or searched (search) speed profile on nm_gym/PA10CircleTracking-v1.",
    )
    parser.add_argument(
        "--policy",
        required=True,
        choices=POLICIES,
        help="cs: constant path rate; nm: qdot* = b det J; nmp: qdot* = k sgn(det J) |det J|^(1-p); search: a search's best schedule",
    )
    parser.add_argument("--search-file", default=None, help="--policy search: a results JSON of nm_gym.baselines.search")
    parser.add_argument("--gain-fraction", type=float, default=1.0, help="--policy search: factor on the schedule's k (default 1)")
    parser.add_argument(
        "--rate", type=float, default=None, help="CS path rate (rad/s); with --match, the CS run to calibrate against"
    )
    parser.add_argument("--b", type=float, default=None, help="NM gain b ((rad/s)/m^3)")
    parser.add_argument("--k", type=float, default=None, help="NM-p gain k ((rad/s)/m^(3(1-p)))")
    parser.add_argument("--p", type=float, default=None, help="NM-p exponent p in [0, 1] (0: NM, 1: CS)")
    parser.add_argument(
        "--match",
        choices=tuple(MATCH_METRICS),
        default=None,
        help="calibrate b (nmp: k at --p) so that the policy matches the CS run at --rate on this metric",
    )
    parser.add_argument("--env-kwargs", default=None, help="JSON object of env keyword arguments, e.g. '{\"kp\": 10}'")
    parser.add_argument(
        "--json",
        default=None,
        dest="json_path",
        help="write the metrics, rate and b to this JSON file (checked before the run)",
    )
    parser.add_argument("--force", action="store_true", help="replace an existing --json file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit code (2 on bad arguments, via ``parser.error``)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        settings = EvaluateSettings(
            policy=args.policy,
            rate_rad_s=args.rate,
            b=args.b,
            match=args.match,
            k=args.k,
            p=args.p,
            search_file=None if args.search_file is None else Path(args.search_file),
            gain_fraction=args.gain_fraction,
            env_kwargs=parse_env_kwargs(args.env_kwargs),
            json_path=None if args.json_path is None else check_output_file("--json", args.json_path),
        )
        if settings.json_path is not None:
            refuse_existing("--json", settings.json_path, args.force)
        env = make_env(settings.env_kwargs)
    except NmGymError as exc:
        parser.error(str(exc))
    try:
        result = evaluate(settings, env, log=lambda line: print(line, file=sys.stderr, flush=True))
    except NmGymError as exc:
        parser.error(str(exc))
    finally:
        env.close()
    print(format_result(result))
    if settings.json_path is not None:
        try:
            write_results(settings.json_path, result.to_dict(), JSON_DIGITS)
        except OSError as exc:
            parser.error(f"cannot write --json {str(settings.json_path)!r}: {exc}")
        print(f"wrote {settings.json_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
