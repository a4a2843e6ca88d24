"""The study's numbers: its Table 1 as published, its cases and what each NM case matches.

Handa, Kanamiya, Sato, "Path Tracking Efficiency Under Natural Motion", Tokyo City
University (see ``docs/study.md``). CS-1 runs at a constant path rate; NM-1, NM-2 and
NM-3 run natural motion ``qdot* = b det J`` (eq. 8) with ``b`` chosen so that one CS-1
figure is matched. The study's ``b`` is in its own det J scaling and its last column
("total mechanical power") in its own unit: only ratios compare with ours.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from nm_gym.benchmarks import STUDY_CS_RATE_RAD_S  # CS-1's constant path rate (rad/s), one definition

# The study's NM cases -> the CS-1 metric each matches (a key of calibrate.MATCH_METRICS).
STUDY_CASE_MATCH: dict[str, str] = {"NM-1": "distance", "NM-2": "peak-speed", "NM-3": "peak-torque"}

# Table 1 as published ("b" in the study's det J scaling, "power_study_unit" in its unit).
STUDY_CASES: dict[str, dict[str, Any]] = {
    "CS-1": {
        "rule": "cs",
        "rate_rad_s": STUDY_CS_RATE_RAD_S,
        "b": None,
        "distance_m": 2.51,
        "peak_joint_speed_rad_s": 0.803,
        "peak_joint_torque_nm": 0.750,
        "power_study_unit": 486.7,
    },
    "NM-1": {
        "rule": "nm",
        "rate_rad_s": None,
        "b": 1.36,
        "distance_m": 2.51,
        "peak_joint_speed_rad_s": 0.268,
        "peak_joint_torque_nm": 0.258,
        "power_study_unit": 222.8,
    },
    "NM-2": {
        "rule": "nm",
        "rate_rad_s": None,
        "b": 4.11,
        "distance_m": 7.63,
        "peak_joint_speed_rad_s": 0.803,
        "peak_joint_torque_nm": 2.269,
        "power_study_unit": 5939.3,
    },
    "NM-3": {
        "rule": "nm",
        "rate_rad_s": None,
        "b": 2.33,
        "distance_m": 4.18,
        "peak_joint_speed_rad_s": 0.460,
        "peak_joint_torque_nm": 0.750,
        "power_study_unit": 1100.2,
    },
}


def table1_ratios(cases: Mapping[str, Mapping[str, Any]], work_key: str) -> dict[str, float]:
    """The NM/CS ratios the study's conclusions rest on, from case dicts (``table1.json`` layout).

    Args:
        cases: ``"CS-1"``, ``"NM-1"``, ``"NM-2"``, ``"NM-3"`` -> their figures.
        work_key: the work column's key (``"work_j"`` ours, ``"power_study_unit"`` the study's).
    """
    cs, nm1, nm2, nm3 = (cases[k] for k in ("CS-1", "NM-1", "NM-2", "NM-3"))
    return {
        "NM-1/CS-1 peak joint speed": nm1["peak_joint_speed_rad_s"] / cs["peak_joint_speed_rad_s"],
        "NM-1/CS-1 peak joint torque": nm1["peak_joint_torque_nm"] / cs["peak_joint_torque_nm"],
        "NM-1/CS-1 work": nm1[work_key] / cs[work_key],
        "NM-2/CS-1 distance": nm2["distance_m"] / cs["distance_m"],
        "NM-3/CS-1 distance": nm3["distance_m"] / cs["distance_m"],
        "b(NM-2)/b(NM-1)": nm2["b"] / nm1["b"],
        "b(NM-3)/b(NM-1)": nm3["b"] / nm1["b"],
    }
