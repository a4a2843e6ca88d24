"""Parameter sweeps of a scripted family (CS over its rate, NM over its gain) for the Pareto plot."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from nm_gym.errors import NmGymError
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import EpisodeMetrics, rollout

# rule -> (name of the swept parameter with its unit, policy factory from env and value).
FAMILIES: dict[str, tuple[str, Callable[[gym.Env, float], Any]]] = {
    "cs": ("rate_rad_s", ConstantSpeed.from_env),
    "nm": ("b", NaturalMotion.from_env),
}


@dataclass(frozen=True)
class Sweep:
    """One family's runs, sorted by the swept parameter.

    Attributes:
        rule: ``"cs"`` (parameter: rate, rad/s) or ``"nm"`` (parameter: b, (rad/s)/m^3).
        values: the parameter values, ascending.
        metrics: the episode metrics, one per value.
    """

    rule: str
    values: tuple[float, ...]
    metrics: tuple[EpisodeMetrics, ...]

    @property
    def parameter(self) -> str:
        """Name of the swept parameter (with its unit)."""
        return FAMILIES[self.rule][0]

    def completed(self) -> Sweep:
        """The runs that ran their whole duration (no limit crossed)."""
        keep = [(v, m) for v, m in zip(self.values, self.metrics, strict=True) if m.completed]
        return Sweep(self.rule, tuple(v for v, _ in keep), tuple(m for _, m in keep))

    def merged(self, extra: Mapping[float, EpisodeMetrics]) -> Sweep:
        """This sweep with more (value, metrics) runs added, e.g. the calibrated cases."""
        runs = dict(zip(self.values, self.metrics, strict=True))
        runs.update(extra)
        values = tuple(sorted(runs))
        return Sweep(self.rule, values, tuple(runs[v] for v in values))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (read back by :meth:`from_dict`)."""
        return {
            "rule": self.rule,
            "parameter": self.parameter,
            "values": list(self.values),
            "metrics": [m.to_dict() for m in self.metrics],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Sweep:
        """Inverse of :meth:`to_dict`."""
        return cls(
            str(data["rule"]),
            tuple(float(v) for v in data["values"]),
            tuple(EpisodeMetrics(**m) for m in data["metrics"]),
        )


def run_sweep(
    env: gym.Env,
    rule: str,
    values: Iterable[float],
    progress: Callable[[str], None] | None = None,
) -> Sweep:
    """Run the ``rule`` family at each parameter value (no time series).

    Args:
        env: the benchmark env, reused for every run.
        rule: ``"cs"`` or ``"nm"``.
        values: rates (rad/s) for CS, gains b ((rad/s)/m^3) for NM.
        progress: called with a one-line message after each run, if given.

    Raises:
        NmGymError: unknown rule, or a value the policy rejects.
    """
    if rule not in FAMILIES:
        raise NmGymError(f"rule must be one of {sorted(FAMILIES)}, got {rule!r}")
    parameter, make_policy = FAMILIES[rule]
    runs: dict[float, EpisodeMetrics] = {}
    for value in values:
        m = rollout(env, make_policy(env, float(value))).metrics
        runs[float(value)] = m
        if progress is not None:
            note = "" if m.completed else " (cut short by a limit)"
            progress(
                f"  {rule} {parameter} = {value:.4g}: distance {m.distance_m:.3f} m, peak speed "
                f"{m.peak_joint_speed_rad_s:.3f} rad/s, peak torque {m.peak_joint_torque_nm:.3f} N m{note}"
            )
    ordered = sorted(runs)
    return Sweep(rule, tuple(ordered), tuple(runs[v] for v in ordered))
