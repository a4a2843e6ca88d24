"""Scripted speed profiles of the study (CS, NM), their evaluation, and the Table 1 reproduction.

``ConstantSpeed`` and ``NaturalMotion`` have Stable-Baselines3's ``predict``, so
:func:`rollout` runs them and trained agents alike. :mod:`.study` holds the study's
published numbers, :mod:`.reproduce` runs and calibrates its cases, :mod:`.report`
writes the tables and figures, :mod:`.time_optimal` plans the toppra ceiling. Command
lines: ``python -m nm_gym.baselines.evaluate`` (one profile),
``python -m nm_gym.baselines.reproduce`` (Table 1, Fig. 2/3, path and Pareto figures) and
``python -m nm_gym.baselines.time_optimal``.

The plotting names are imported on first use (PEP 562), so code that only runs
episodes (the evaluate command line, training) does not load matplotlib.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import nm_gym

nm_gym.require_extra("baselines", __name__)

from nm_gym.baselines.calibrate import (
    MATCH_METRICS,
    Calibration,
    CalibrationError,
    calibrate_nm,
    calibrate_nm_gain,
    initial_b_guess,
)
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import Episode, EpisodeMetrics, Policy, TimeSeries, make_env, parse_env_kwargs, rollout
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES, STUDY_CS_RATE_RAD_S
from nm_gym.baselines.sweep import Sweep, run_sweep

if TYPE_CHECKING:
    from nm_gym.baselines.plots import (
        POINT_STYLES,
        ParetoPoint,
        plot_pareto,
        plot_pareto_from_json,
        plot_path,
        plot_time_series,
    )

_LAZY_PLOTS = ("POINT_STYLES", "ParetoPoint", "plot_pareto", "plot_pareto_from_json", "plot_path", "plot_time_series")

__all__ = [
    "MATCH_METRICS",
    "POINT_STYLES",
    "STUDY_CASES",
    "STUDY_CASE_MATCH",
    "STUDY_CS_RATE_RAD_S",
    "Calibration",
    "CalibrationError",
    "ConstantSpeed",
    "Episode",
    "EpisodeMetrics",
    "NaturalMotion",
    "ParetoPoint",
    "Policy",
    "Sweep",
    "TimeSeries",
    "calibrate_nm",
    "calibrate_nm_gain",
    "initial_b_guess",
    "make_env",
    "parse_env_kwargs",
    "plot_pareto",
    "plot_pareto_from_json",
    "plot_path",
    "plot_time_series",
    "rollout",
    "run_sweep",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY_PLOTS:
        value = getattr(importlib.import_module("nm_gym.baselines.plots"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'nm_gym.baselines' has no attribute {name!r}")
