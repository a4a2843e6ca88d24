"""Scripted speed profiles of the study (CS, NM), their evaluation, the Table 1 reproduction and the references.

``ConstantSpeed`` and ``NaturalMotion`` (:mod:`nm_gym.policies`) have Stable-Baselines3's
``predict``, so :func:`rollout` runs them and trained agents alike. :mod:`.study` holds the
study's published numbers, :mod:`.reproduce` runs and calibrates its cases (and, by
:mod:`.physics_modes`, in each dynamics mode), :mod:`.report` writes the tables and figures, :mod:`.time_optimal` plans the toppra ceiling,
:mod:`.references` writes the benchmark's reference documents. Command lines:
``python -m nm_gym.baselines.evaluate`` (one profile), ``python -m nm_gym.baselines.reproduce``
(Table 1, Fig. 2/3, path and Pareto figures; Table 1 in each dynamics mode and Figs. 4-6), ``python -m nm_gym.baselines.references`` and
``python -m nm_gym.baselines.time_optimal``. The figures are :mod:`.plots`' (it imports
matplotlib, which code that only runs episodes does not need).
"""

from __future__ import annotations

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
from nm_gym.baselines.study import STUDY_CASE_MATCH, STUDY_CASES, STUDY_CS_RATE_RAD_S
from nm_gym.baselines.sweep import Sweep, run_sweep
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import Episode, EpisodeMetrics, Policy, TimeSeries, make_env, parse_env_kwargs, rollout

__all__ = [
    "MATCH_METRICS",
    "STUDY_CASES",
    "STUDY_CASE_MATCH",
    "STUDY_CS_RATE_RAD_S",
    "Calibration",
    "CalibrationError",
    "ConstantSpeed",
    "Episode",
    "EpisodeMetrics",
    "NaturalMotion",
    "Policy",
    "Sweep",
    "TimeSeries",
    "calibrate_nm",
    "calibrate_nm_gain",
    "initial_b_guess",
    "make_env",
    "parse_env_kwargs",
    "rollout",
    "run_sweep",
]
