"""Figures of the reproduction: the study's Fig. 2/3 time series, its Figs. 4-6 in a physics mode, the path, the Pareto plot.

Figures are built on :class:`matplotlib.figure.Figure` directly (no pyplot), so they
render with the Agg canvas whatever backend the caller has and leave no global state.
Every ``plot_*`` takes the PNG ``metadata`` to write (:func:`nm_gym.baselines.results.png_metadata`:
the data digest, no ``Software`` entry); its ``*_data`` twin returns the data it draws, whose
digest decides whether a results figure is redrawn (:class:`nm_gym.baselines.results.ResultSet`).

:func:`plot_pareto` takes any number of extra labelled points (styled by
:data:`POINT_STYLES`), so a learned agent can be drawn on the same figure from a saved
``pareto.json`` with :func:`plot_pareto_from_json` (into a file of its own: the
reproduction's ``pareto.png`` shows the scripted profiles only).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from nm_gym.baselines.sweep import Sweep
from nm_gym.errors import NmGymError
from nm_gym.model import ACTIVE_JOINT_NAMES
from nm_gym.path import EllipsePath
from nm_gym.physics_study import DenseSeries
from nm_gym.rollout import EpisodeMetrics, TimeSeries

_DPI = 150
_FAMILY_STYLE = {"cs": ("CS family (swept rate)", "tab:blue"), "nm": ("NM family (swept b)", "tab:orange")}
# Point label -> (matplotlib marker, colour): the one style table of the Pareto plot's
# labelled points (the study's cases, the time-optimal TO-3 and its ramp-aware TO-3r,
# the best power-law schedule NM-p*, a learned agent).
POINT_STYLES: dict[str, tuple[str, str]] = {
    "CS-1": ("s", "tab:blue"),
    "NM-1": ("o", "tab:red"),
    "NM-2": ("^", "tab:red"),
    "NM-3": ("D", "tab:red"),
    "TO-3": ("*", "tab:green"),
    "TO-3r": ("X", "tab:green"),
    "NM-p*": ("h", "tab:brown"),
    "learned": ("P", "tab:purple"),
}
_POINT_FIGURES = ("distance_m", "peak_joint_speed_rad_s", "peak_joint_torque_nm")


@dataclass(frozen=True)
class ParetoPoint:
    """A labelled point of the Pareto plot.

    Attributes:
        label: legend / annotation text, e.g. ``"CS-1"`` or ``"PPO"``.
        distance_m: distance travelled along the path (Metres).
        peak_joint_speed_rad_s: peak joint speed (rad/s).
        peak_joint_torque_nm: peak joint torque (Newton metres).
        marker: matplotlib marker.
        color: matplotlib colour (``None``: black).
    """

    label: str
    distance_m: float
    peak_joint_speed_rad_s: float
    peak_joint_torque_nm: float
    marker: str = "o"
    color: str | None = None

    @classmethod
    def from_metrics(
        cls, label: str, metrics: EpisodeMetrics, marker: str = "o", color: str | None = None
    ) -> ParetoPoint:
        """A point from an episode's metrics (e.g. a trained agent's rollout)."""
        return cls(
            label, metrics.distance_m, metrics.peak_joint_speed_rad_s, metrics.peak_joint_torque_nm, marker, color
        )

    @classmethod
    def styled(cls, label: str, figures: Mapping[str, Any]) -> ParetoPoint:
        """A point with the style :data:`POINT_STYLES` gives ``label``.

        Args:
            label: a key of :data:`POINT_STYLES` (e.g. ``"NM-3"``, ``"TO-3"``, ``"learned"``).
            figures: ``distance_m``, ``peak_joint_speed_rad_s`` and ``peak_joint_torque_nm``
                (a ``table1.json`` row, ``EpisodeMetrics.to_dict()``, ...).

        Raises:
            NmGymError: ``label`` has no style, or a figure is missing.
        """
        if label not in POINT_STYLES:
            raise NmGymError(f"label must be one of {sorted(POINT_STYLES)}, got {label!r}")
        missing = [k for k in _POINT_FIGURES if k not in figures]
        if missing:
            raise NmGymError(f"figures of {label!r} lack {missing}")
        marker, color = POINT_STYLES[label]
        distance, speed, torque = (float(figures[k]) for k in _POINT_FIGURES)
        return cls(label, distance, speed, torque, marker, color)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def time_series_data(series: TimeSeries, title: str) -> dict[str, Any]:
    """What :func:`plot_time_series` draws (for its digest)."""
    return {
        "title": title,
        "time_s": series.time_s,
        "path_speed_m_s": series.path_speed_m_s,
        "joint_speed_rad_s": series.joint_speed_rad_s,
        "joint_torque_nm": series.joint_torque_nm,
        "det_j_m3": series.det_j_m3,
    }


def plot_time_series(
    series: TimeSeries, title: str, out_path: str | Path, metadata: Mapping[str, str | None] | None = None
) -> Path:
    """The study's Fig. 2/3 layout: (a) tip speed, (b) joint speeds, (c) joint torques, (d) det J.

    Args:
        series: a recorded episode.
        title: figure title, e.g. ``"CS-1: qdot* = 0.279 rad/s"``.
        out_path: PNG file to write (parent directories are created).
        metadata: the PNG's text entries (``None``: matplotlib's, with its ``Software``).

    Returns:
        The written path.
    """
    fig = Figure(figsize=(10, 7), layout="constrained")
    axes = fig.subplots(2, 2, sharex=True)
    t = series.time_s
    (ax_v, ax_qd), (ax_tau, ax_det) = axes
    ax_v.plot(t, series.path_speed_m_s, color="k")
    ax_v.set(title="(a) tip speed along the path", ylabel="tip speed [m/s]")
    panels = (
        (ax_qd, series.joint_speed_rad_s, "(b) joint speeds", "joint speed [rad/s]"),
        (ax_tau, series.joint_torque_nm, "(c) joint torques (inverse dynamics)", "joint torque [N m]"),
    )
    for ax, data, title_text, ylabel in panels:
        _joint_panel(ax, t, data, title_text, ylabel)
    ax_det.plot(t, series.det_j_m3, color="k")
    ax_det.set(title="(d) det J", ylabel="det J [m$^3$]")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(title)
    return _save(fig, out_path, metadata)


def _joint_panel(ax: Any, time_s: NDArray[np.float64], data: NDArray[np.float64], title: str, ylabel: str) -> None:
    """One panel of the study's time-series figures: a line per joint (S1 ... W2) over time."""
    for i, name in enumerate(ACTIVE_JOINT_NAMES):
        ax.plot(time_s, data[:, i], label=name, linewidth=1.2)
    ax.set(title=title, ylabel=ylabel)
    ax.legend(ncol=3, fontsize="small")


def physics_series_data(series: DenseSeries, title: str) -> dict[str, Any]:
    """What :func:`plot_physics_series` draws (for its digest)."""
    return {
        "title": title,
        "time_s": series.time_s,
        "joint_speed_rad_s": series.joint_speed_rad_s,
        "joint_torque_gravity_removed_nm": series.joint_torque_gravity_removed_nm,
    }


def plot_physics_series(
    series: DenseSeries, title: str, out_path: str | Path, metadata: Mapping[str, str | None] | None = None
) -> Path:
    """The study's Fig. 4/5 (its real-robot runs): (a) joint speeds, (b) joint torques with gravity removed, over time.

    The panels of :func:`plot_time_series` (b) and (c), from a physics mode's samples at every
    physics step (:class:`nm_gym.physics_study.DenseSeries`).

    Args:
        series: a physics-mode episode's dense samples.
        title: figure title.
        out_path: PNG file to write.
        metadata: the PNG's text entries (as :func:`plot_time_series`).

    Returns:
        The written path.
    """
    fig = Figure(figsize=(10, 7), layout="constrained")
    ax_qd, ax_tau = fig.subplots(2, 1, sharex=True)
    t = series.time_s
    _joint_panel(ax_qd, t, series.joint_speed_rad_s, "(a) joint speeds", "joint speed [rad/s]")
    _joint_panel(
        ax_tau, t, series.joint_torque_gravity_removed_nm, "(b) joint torques, gravity removed", "joint torque [N m]"
    )
    for ax in (ax_qd, ax_tau):
        ax.grid(True, alpha=0.3)
    ax_tau.set_xlabel("time [s]")
    fig.suptitle(title)
    return _save(fig, out_path, metadata)


@dataclass(frozen=True)
class Joint1Curve:
    """One case's joint-1 torque for :func:`plot_joint1`.

    Attributes:
        label: the case (``"CS-1"``, ``"NM-1"``: its :data:`POINT_STYLES` colour) and its legend text.
        time_s: (n,) time (Seconds).
        torque_nm: (n,) S1's torque with gravity removed (N m).
        near: (n,) the samples in the near-singularity window
            (:func:`nm_gym.physics_study.near_p_window`).
        legend: the line's legend text (default: ``label``).
    """

    label: str
    time_s: NDArray[np.float64]
    torque_nm: NDArray[np.float64]
    near: NDArray[np.bool_]
    legend: str = ""


def joint1_data(curves: Sequence[Joint1Curve], title: str) -> dict[str, Any]:
    """What :func:`plot_joint1` draws (for its digest)."""
    return {
        "title": title,
        "curves": [
            {
                "label": c.label,
                "legend": c.legend,
                "time_s": c.time_s,
                "torque_nm": c.torque_nm,
                "near": c.near.astype(float),
            }
            for c in curves
        ],
    }


def plot_joint1(
    curves: Sequence[Joint1Curve], title: str, out_path: str | Path, metadata: Mapping[str, str | None] | None = None
) -> Path:
    """The study's Fig. 6: joint 1's (S1's) torque with gravity removed over time, the cases overlaid.

    Each case's near-singularity window is shaded in its colour (its spans of ``near``).

    Args:
        curves: the cases.
        title: figure title.
        out_path: PNG file to write.
        metadata: the PNG's text entries (as :func:`plot_time_series`).

    Returns:
        The written path.
    """
    fig = Figure(figsize=(10, 4.5), layout="constrained")
    ax = fig.subplots()
    for c in curves:
        color = POINT_STYLES.get(c.label, ("o", None))[1]
        ax.plot(c.time_s, c.torque_nm, color=color, linewidth=1.2, label=c.legend or c.label)
        # Contiguous runs of the window: a change of ``near`` starts or ends one.
        edges = np.flatnonzero(np.diff(np.concatenate(([0], c.near.astype(np.int8), [0]))))
        for k, (i, j) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
            label = f"{c.label} near P" if k == 0 else None
            ax.axvspan(c.time_s[i], c.time_s[j - 1], color=color, alpha=0.12, label=label)
    ax.set(xlabel="time [s]", ylabel="S1 torque, gravity removed [N m]", title=title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    return _save(fig, out_path, metadata)


def _tip_label(label: str, max_tracking_error_m: Mapping[str, float] | None) -> str:
    err = (max_tracking_error_m or {}).get(label)
    return label if err is None else f"{label} tip (max error {err * 1e6:.2g} µm)"


def path_data(
    path: EllipsePath,
    tips_m: Mapping[str, NDArray[np.float64]],
    max_tracking_error_m: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """What :func:`plot_path` draws (for its digest)."""
    return {
        "circle": path.sample(361),
        "radius_m": path.radius_m,
        "centre_m": path.centre_m,
        "start_m": path.position(0.0),
        "singular_point_m": path.singular_point_m,
        "tips": {_tip_label(label, max_tracking_error_m): tip for label, tip in tips_m.items()},
    }


def plot_path(
    path: EllipsePath,
    tips_m: Mapping[str, NDArray[np.float64]],
    out_path: str | Path,
    max_tracking_error_m: Mapping[str, float] | None = None,
    metadata: Mapping[str, str | None] | None = None,
) -> Path:
    """Top view (base x-y) of the desired circle, its centre, the singular point P and actual tip paths.

    Args:
        path: the env's circle (``env.unwrapped.path``).
        tips_m: label -> recorded tip positions (n, 3), base frame (Metres).
        out_path: PNG file to write.
        max_tracking_error_m: label -> the run's largest tip error (Metres), shown in
            the legend (the paths are indistinguishable from the circle at this scale).
        metadata: the PNG's text entries (as :func:`plot_time_series`).

    Returns:
        The written path.
    """
    fig = Figure(figsize=(6.5, 7.5), layout="constrained")
    ax = fig.subplots()
    circle = path.sample(361)
    ax.plot(
        circle[:, 0], circle[:, 1], color="0.6", linewidth=5, alpha=0.5, label=f"desired circle (r = {path.radius_m} m)"
    )
    styles = iter(("--", ":", "-."))
    for label, tip in tips_m.items():
        ax.plot(tip[:, 0], tip[:, 1], next(styles, "--"), linewidth=1.5, label=_tip_label(label, max_tracking_error_m))
    start = path.position(0.0)
    p, c = path.singular_point_m, path.centre_m
    ax.plot(*c[:2], "k+", markersize=10, mew=2, label="centre")
    ax.plot(*start[:2], "go", label="start (q* = 0)")
    ax.plot(
        *p[:2], "rx", markersize=10, mew=2, label=f"P, singular point ({np.linalg.norm(p - start):.3f} m from start)"
    )
    ax.plot(0.0, 0.0, "k.", label="S1 axis")
    ax.set(xlabel="x [m] (base frame)", ylabel="y [m] (base frame)", title="Tip path, top view")
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    # Below the axes: inside, it would hide the centre marker.
    fig.legend(*ax.get_legend_handles_labels(), loc="outside lower center", ncol=2, fontsize="small")
    return _save(fig, out_path, metadata)


def plot_pareto(
    sweeps: Sequence[Sweep],
    points: Sequence[ParetoPoint],
    out_path: str | Path,
    extra_points: Sequence[ParetoPoint] = (),
    metadata: Mapping[str, str | None] | None = None,
) -> Path:
    """Distance against peak joint torque (left) and against peak joint speed (right).

    Args:
        sweeps: family sweeps drawn as lines (runs cut short by a limit are left out).
        points: labelled points, e.g. CS-1 and NM-1..3.
        out_path: PNG file to write.
        extra_points: more labelled points (learned agent, time-optimal, ...).
        metadata: the PNG's text entries (as :func:`plot_time_series`).

    Returns:
        The written path.
    """
    fig = Figure(figsize=(12, 5), layout="constrained")
    ax_tau, ax_qd = fig.subplots(1, 2, sharey=True)
    for sweep in sweeps:
        done = sweep.completed()
        label, color = _FAMILY_STYLE.get(sweep.rule, (sweep.rule, None))
        dist = [m.distance_m for m in done.metrics]
        for ax, xs in (
            (ax_tau, [m.peak_joint_torque_nm for m in done.metrics]),
            (ax_qd, [m.peak_joint_speed_rad_s for m in done.metrics]),
        ):
            ax.plot(xs, dist, ".-", color=color, label=label, alpha=0.8)
    for pt in (*points, *extra_points):
        for ax, x in ((ax_tau, pt.peak_joint_torque_nm), (ax_qd, pt.peak_joint_speed_rad_s)):
            ax.plot(x, pt.distance_m, pt.marker, color=pt.color or "k", markersize=8, zorder=3)
            ax.annotate(pt.label, (x, pt.distance_m), textcoords="offset points", xytext=(6, -10), fontsize="small")
    ax_tau.set(
        xlabel="peak joint torque [N m]", ylabel="distance along the path [m]", title="distance vs peak joint torque"
    )
    ax_qd.set(xlabel="peak joint speed [rad/s]", title="distance vs peak joint speed")
    for ax in (ax_tau, ax_qd):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="small", loc="lower right")
    return _save(fig, out_path, metadata)


def pareto_data(sweeps: Sequence[Sweep], points: Sequence[ParetoPoint]) -> dict[str, Any]:
    """JSON-ready data of a Pareto plot (read back by :func:`plot_pareto_from_json`)."""
    return {"sweeps": [s.to_dict() for s in sweeps], "points": [p.to_dict() for p in points]}


def pareto_figure_data(sweeps: Sequence[Sweep], points: Sequence[ParetoPoint]) -> dict[str, Any]:
    """What :func:`plot_pareto` draws (for its digest): the completed runs' figures and the points."""
    lines = {}
    for sweep in sweeps:
        done = sweep.completed().metrics
        lines[sweep.rule] = {
            "distance_m": [m.distance_m for m in done],
            "peak_joint_torque_nm": [m.peak_joint_torque_nm for m in done],
            "peak_joint_speed_rad_s": [m.peak_joint_speed_rad_s for m in done],
        }
    return {"sweeps": lines, "points": [p.to_dict() for p in points]}


def plot_pareto_from_json(
    json_path: str | Path, out_path: str | Path, extra_points: Sequence[ParetoPoint] = ()
) -> Path:
    """Redraw a saved Pareto plot (``results/pareto.json``) with extra points, without rerunning.

    Args:
        json_path: the sweeps and points, as :func:`pareto_data` gives them.
        out_path: PNG file to write.
        extra_points: more labelled points, e.g. ``ParetoPoint.styled("learned", row)``.

    Returns:
        The written path.
    """
    data = json.loads(Path(json_path).read_text())
    sweeps = [Sweep.from_dict(s) for s in data["sweeps"]]
    points = [ParetoPoint(**p) for p in data["points"]]
    return plot_pareto(sweeps, points, out_path, extra_points)


def _save(fig: Figure, out_path: str | Path, metadata: Mapping[str, str | None] | None = None) -> Path:
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=_DPI, format="png", metadata=None if metadata is None else dict(metadata))
    return out
