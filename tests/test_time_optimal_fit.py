"""The re-plan loop of the ramp-aware ceiling (baselines/time_optimal/ramp.py), on a model of its execution.

The planner and the episodes are replaced by a model whose executed peak torque is not
proportional to the torque scale (most of the overshoot does not shrink with the plan, as
with short ramps): the loop must still find the largest scale whose run keeps the cap.
"""

from __future__ import annotations

import math
import types
from typing import Any

import pytest

import nm_gym.baselines.time_optimal.planner as planner_module
import nm_gym.baselines.time_optimal.ramp as ramp_module
from nm_gym.baselines.time_optimal import Caps
from nm_gym.baselines.time_optimal.ramp import RampAwarePlan, ramp_aware_ceiling
from nm_gym.params import EnvParams

CAP_NM = 0.3
SHORT = EnvParams(duration=20.0, ramp_time=5.0)


def _model(monkeypatch: pytest.MonkeyPatch, executed_peak: Any, executed_speed: Any = None) -> list[float]:
    """Replace planning and execution: a plan remembers its caps' scale; a run's peak torque is
    ``executed_peak(scale)`` (and its peak joint speed ``executed_speed(scale)``, if given)."""
    scales: list[float] = []

    def fake_plan(planner: Any, caps: Caps, *args: Any, **kwargs: Any) -> RampAwarePlan:
        scale = caps.joint_torque_nm[0] / CAP_NM
        plan = types.SimpleNamespace(distance_m=2.0 * scale, scale=scale, summary=lambda: {"distance_m": 2.0 * scale})
        return RampAwarePlan(plan, plan, 0.0)  # type: ignore[arg-type]

    def fake_run(plan: Any, params: Any, **kwargs: Any) -> dict[str, Any]:
        scales.append(plan.scale)
        peak = executed_peak(plan.scale)
        speed = 1.0 if executed_speed is None else executed_speed(plan.scale)
        return {
            "distance_m": plan.distance_m,
            "joint_peak_torques_nm": [peak] * 6,
            "joint_peak_speeds_rad_s": [speed] * 6,
            "peak_joint_torque_nm": peak,
            "peak_joint_speed_rad_s": speed,
            "work_j": 1.0,
        }

    monkeypatch.setattr(planner_module.TimeOptimal, "from_params", classmethod(lambda cls, params: None))
    monkeypatch.setattr(ramp_module, "ramp_aware_ceiling_plan", fake_plan)
    monkeypatch.setattr(ramp_module, "run_ramped_plan", fake_run)
    return scales


CAPS = Caps(joint_speed_rad_s=None, joint_torque_nm=CAP_NM, max_path_rate_rad_s=4.0)


@pytest.mark.parametrize(
    "executed_peak",
    [
        lambda s: CAP_NM * (0.5 + 1.3 * s),  # +80 % at scale 1, little of it proportional
        lambda s: CAP_NM * (0.2 + 1.6 * s**2),  # +80 %, curved
        lambda s: CAP_NM * 1.03 * s,  # proportional, +3 % (the study's settings)
    ],
)
def test_the_fit_converges_to_the_largest_scale_that_keeps_the_cap(monkeypatch: pytest.MonkeyPatch, executed_peak: Any) -> None:
    scales = _model(monkeypatch, executed_peak)
    result = ramp_aware_ceiling(SHORT, CAPS, execute_ramp_free=False)
    # The largest scale keeping the cap (within fit_rtol), by bisection on the model.
    lo, hi = 0.0, 1.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if executed_peak(mid) <= CAP_NM * (1.0 + result.fit_rtol) else (lo, mid)
    assert result.fair_keeps_caps
    assert result.summary()["fair"]["keeps_caps"] is True
    assert result.fitted_torque_scale <= lo
    # Within the accepted band below the cap (5 fit_rtol of torque): not an over-shrunk plan.
    assert result.excess_of(result.fair[1]) >= -5.0 * result.fit_rtol - 1e-12
    assert 1 <= result.fit_tries <= 6 and result.fit_tries == len(scales) - 1  # scales[0]: the unfitted run


def test_the_fit_reports_a_run_that_does_not_keep_the_cap(monkeypatch: pytest.MonkeyPatch) -> None:
    _model(monkeypatch, lambda s: CAP_NM * 1.5)  # no scale helps
    result = ramp_aware_ceiling(SHORT, CAPS, execute_ramp_free=False, fit_iterations=3)
    assert result.fit_tries == 3
    assert not result.fair_keeps_caps and result.summary()["fair"]["keeps_caps"] is False


def test_no_fit_when_the_run_keeps_the_cap(monkeypatch: pytest.MonkeyPatch) -> None:
    scales = _model(monkeypatch, lambda s: CAP_NM * 0.99 * s)
    result = ramp_aware_ceiling(SHORT, CAPS, execute_ramp_free=False)
    assert result.fitted is None and result.fit_tries == 0 and scales == [1.0]
    assert result.fair_keeps_caps


SPEED_CAP = 1.0
CAPS_WITH_SPEED = Caps(joint_speed_rad_s=SPEED_CAP, joint_torque_nm=CAP_NM, max_path_rate_rad_s=4.0)


def test_the_fit_holds_the_speed_caps_too(monkeypatch: pytest.MonkeyPatch) -> None:
    # The torque keeps its cap at once; the joint speeds pass theirs by 0.5 % (as near P in execution).
    _model(monkeypatch, lambda s: CAP_NM * 0.9 * s, lambda s: SPEED_CAP * 1.005 * s)
    result = ramp_aware_ceiling(SHORT, CAPS_WITH_SPEED, execute_ramp_free=False, keep_excess=0.0)
    assert result.fitted is not None and result.fair_keeps_caps
    _, run = result.fair
    assert max(run["joint_peak_speeds_rad_s"]) <= SPEED_CAP and result.excess_of(run) <= 0.0
    assert result.fitted_torque_scale <= 1.0 / 1.005


def test_keep_excess_zero_keeps_every_cap_and_the_default_allows_fit_rtol(monkeypatch: pytest.MonkeyPatch) -> None:
    _model(monkeypatch, lambda s: CAP_NM * 1.03 * s)
    strict = ramp_aware_ceiling(SHORT, CAPS, execute_ramp_free=False, keep_excess=0.0)
    assert strict.fair_keeps_caps and strict.excess_of(strict.fair[1]) <= 0.0
    # The study's TO-3r default accepts up to fit_rtol over the cap.
    assert ramp_aware_ceiling(SHORT, CAPS, execute_ramp_free=False).keep_excess == strict.fit_rtol


def test_the_scales_lie_on_a_lattice_so_a_tiny_change_of_the_runs_picks_the_same_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    # Another CPU moves a run's peaks by ~1e-13 (toppra's plans by ~3e-7): the fitted scale must not move.
    chosen = []
    for wobble in (0.0, 3e-7, -3e-7):
        _model(monkeypatch, lambda s, w=wobble: CAP_NM * (0.5 + 1.3 * s) * (1.0 + w))
        result = ramp_aware_ceiling(SHORT, CAPS, execute_ramp_free=False, keep_excess=0.0)
        j = -math.log(result.fitted_torque_scale) / math.log1p(result.fit_rtol)
        assert j == pytest.approx(round(j), abs=1e-9)  # (1 + fit_rtol)^-j, j an integer
        chosen.append((result.fitted_torque_scale, result.fit_tries))
    assert chosen[1] == chosen[0] and chosen[2] == chosen[0]
