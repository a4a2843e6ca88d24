"""Run one episode of any policy with SB3's ``predict`` and collect the study's metrics.

The metrics are the env's own episode figures from the last ``info`` (peaks over
joints and samples, work = integral of sum_i |tau_i qdot_i|); the optional time series
come from ``info`` at reset and after every step, which is what the figures plot.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from nm_gym.benchmarks import CONFIGURABLE_ENV_ID
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams


class Policy(Protocol):
    """Anything with Stable-Baselines3's ``predict`` (a trained agent or a scripted policy)."""

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[Any, Any]: ...


def make_env(env_kwargs: Mapping[str, Any] | EnvParams | None = None) -> gym.Env:
    """``gym.make`` the benchmark env, its settings checked by :class:`~nm_gym.params.EnvParams` first.

    Args:
        env_kwargs: keyword arguments of ``PA10CircleTrackingEnv``, or an ``EnvParams``
            (``None``: the study's defaults). The env's ``spec.kwargs`` are the settings
            given (for an ``EnvParams``, the ones that differ from the defaults).

    Raises:
        NmGymError: ``env_kwargs`` is not a mapping, holds an unknown keyword, or holds an
            invalid value.
    """
    if isinstance(env_kwargs, EnvParams):
        kwargs = env_kwargs.changed()
    elif env_kwargs is None or isinstance(env_kwargs, Mapping):
        kwargs = dict(env_kwargs or {})
        EnvParams.from_kwargs(kwargs)  # names the unknown or invalid argument before gym.make
    else:
        raise NmGymError(f"env_kwargs must be a mapping of keyword arguments or an EnvParams, got {env_kwargs!r}")
    return gym.make(CONFIGURABLE_ENV_ID, **kwargs)


# The longest JSON argument a command line takes (a config is a few hundred characters).
MAX_JSON_ARGUMENT_CHARS = 100_000


def parse_env_kwargs(text: str | None) -> dict[str, Any]:
    """Env keyword arguments from a JSON object (``None`` or empty: ``{}``).

    Only the JSON is checked here; :func:`make_env` checks names and values.

    Raises:
        NmGymError: not valid JSON, or not a JSON object.
    """
    if text is None or not text.strip():
        return {}
    if len(text) > MAX_JSON_ARGUMENT_CHARS:
        raise NmGymError(f"env kwargs are {len(text)} characters of JSON; at most {MAX_JSON_ARGUMENT_CHARS}")
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:  # RecursionError: JSON nested too deeply
        raise NmGymError(f"env kwargs are not valid JSON ({type(exc).__name__}: {exc}): {text[:200]!r}") from exc
    if not isinstance(value, dict):
        raise NmGymError(f"env kwargs must be a JSON object of keyword arguments, got {text!r}")
    return value


@dataclass(frozen=True)
class EpisodeMetrics:
    """The study's figures for one episode (Table 1 columns and more).

    Attributes:
        distance_m: radius * final q* (Metres along the path).
        peak_joint_speed_rad_s: max over joints and samples of |qdot_i|.
        peak_joint_speed_joint: the joint where that peak occurred (S1 ... W2).
        peak_joint_torque_nm: max over joints and samples of |tau_i| (Newton metres).
        peak_joint_torque_joint: the joint where that peak occurred.
        work_j: total absolute mechanical work, integral of sum_i |tau_i qdot_i| (Joules).
        max_tracking_error_m: largest tip position error (Metres).
        min_abs_det_j: smallest |det J| met (m^3).
        duration_s: simulated time when the episode ended (Seconds).
        n_steps: control steps taken.
        terminated: the env's ``terminated`` on the last step.
        truncated: the env's (or a wrapper's) ``truncated`` on the last step.
        singular: ended because the command needed unbounded joint rates.
        joint_speed_limit: ended on a joint speed limit.
        joint_torque_limit: ended on a joint torque limit.
        joint_position_limit: ended on a joint position limit.
        tracking_error_limit: ended because the tip position error passed the env's
            ``max_tracking_error_m``.
        score: the normalised score (:mod:`nm_gym.score`) of a benchmark task's episode,
            from the last ``info``; ``None`` where the env reports none.
    """

    distance_m: float
    peak_joint_speed_rad_s: float
    peak_joint_speed_joint: str
    peak_joint_torque_nm: float
    peak_joint_torque_joint: str
    work_j: float
    max_tracking_error_m: float
    min_abs_det_j: float
    duration_s: float
    n_steps: int
    terminated: bool
    truncated: bool
    singular: bool
    joint_speed_limit: bool
    joint_torque_limit: bool
    joint_position_limit: bool
    tracking_error_limit: bool = False
    score: float | None = None

    @property
    def hit_limit(self) -> bool:
        """The episode was cut short by a limit flag (``LIMIT_FLAGS``)."""
        return any(getattr(self, flag) for flag in LIMIT_FLAGS)

    @property
    def completed(self) -> bool:
        """The episode ran its whole duration without crossing a limit."""
        return self.terminated and not self.truncated and not self.hit_limit

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python dict (JSON-ready)."""
        return asdict(self)

    @classmethod
    def from_info(cls, info: Mapping[str, Any], n_steps: int, terminated: bool, truncated: bool) -> EpisodeMetrics:
        """Metrics from the env's last ``info``."""
        return cls(
            distance_m=float(info["distance_m"]),
            peak_joint_speed_rad_s=float(info["peak_joint_speed_rad_s"]),
            peak_joint_speed_joint=str(info["peak_joint_speed_joint"]),
            peak_joint_torque_nm=float(info["peak_joint_torque_nm"]),
            peak_joint_torque_joint=str(info["peak_joint_torque_joint"]),
            work_j=float(info["work_j"]),
            max_tracking_error_m=float(info["max_tracking_error_m"]),
            min_abs_det_j=float(info["min_abs_det_j"]),
            duration_s=float(info["time_s"]),
            n_steps=int(n_steps),
            terminated=bool(terminated),
            truncated=bool(truncated),
            **{flag: bool(info.get(flag, False)) for flag in LIMIT_FLAGS},
            score=None if info.get("score") is None else float(info["score"]),
        )


@dataclass(frozen=True)
class TimeSeries:
    """Samples at reset and after every control step (n = steps + 1 rows).

    Attributes:
        time_s: (n,) simulated time (Seconds).
        path_speed_m_s: (n,) tip speed along the path, radius * qdot* (Metres per second).
        path_rate_rad_s: (n,) qdot* (rad/s of path angle).
        joint_speed_rad_s: (n, 6) joint rates S1 S2 E1 E2 W1 W2.
        joint_torque_nm: (n, 6) inverse-dynamics joint torques (Newton metres).
        det_j_m3: (n,) det J of the 6x6 tip Jacobian (m^3).
        tip_position_m: (n, 3) actual tip position, base frame (Metres), when recorded.
    """

    time_s: NDArray[np.float64]
    path_speed_m_s: NDArray[np.float64]
    path_rate_rad_s: NDArray[np.float64]
    joint_speed_rad_s: NDArray[np.float64]
    joint_torque_nm: NDArray[np.float64]
    det_j_m3: NDArray[np.float64]
    tip_position_m: NDArray[np.float64] | None = None


@dataclass(frozen=True)
class Episode:
    """One rollout: its metrics and, if recorded, its time series."""

    metrics: EpisodeMetrics
    series: TimeSeries | None = None


class _Recorder:
    def __init__(self, tip: bool) -> None:
        self.tip = tip
        self.rows: list[tuple[float, float, float, NDArray[np.float64], NDArray[np.float64], float]] = []
        self.tips: list[NDArray[np.float64]] = []

    def add(self, info: Mapping[str, Any]) -> None:
        self.rows.append(
            (
                float(info["time_s"]),
                float(info["path_speed_m_s"]),
                float(info["path_rate_rad_s"]),
                np.array(info["joint_speed_rad_s"], dtype=np.float64),
                np.array(info["joint_torque_nm"], dtype=np.float64),
                float(info["det_j"]),
            )
        )
        if self.tip:
            self.tips.append(np.array(info["tip_position_m"], dtype=np.float64))

    def series(self) -> TimeSeries:
        t, v, rate, qdot, tau, det = zip(*self.rows, strict=True)
        return TimeSeries(
            time_s=np.array(t),
            path_speed_m_s=np.array(v),
            path_rate_rad_s=np.array(rate),
            joint_speed_rad_s=np.array(qdot),
            joint_torque_nm=np.array(tau),
            det_j_m3=np.array(det),
            tip_position_m=np.array(self.tips) if self.tip else None,
        )


def rollout(
    env: gym.Env,
    policy: Policy,
    *,
    record_series: bool = False,
    record_tip: bool = False,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    on_info: Callable[[dict[str, Any]], None] | None = None,
) -> Episode:
    """Run one episode of ``policy`` (deterministic actions) from ``env.reset(seed=seed, options=options)``.

    The policy is called as SB3 calls a model, ``predict(obs, state, episode_start,
    deterministic=True)``: ``episode_start`` is ``[True]`` on the first step and ``[False]``
    after (a stateful policy resets there), ``state`` is passed back as returned.

    Args:
        env: the benchmark env (wrapped or not), single, not vectorised.
        policy: any object with SB3's ``predict``.
        record_series: keep the time series the figures need (slower; off for
            calibration runs).
        record_tip: also record the actual tip position (``env.unwrapped.kin``), for the
            path figure; implies ``record_series``.
        seed: passed to ``env.reset``.
        options: passed to ``env.reset`` (e.g. ``{"task_index": i}`` of the task family).
        on_info: called with the reset's info and every step's, in order (what a caller
            records beyond the time series; the env's state is that info's moment).

    Returns:
        The episode's metrics and, if asked, its time series.
    """
    record_series = record_series or record_tip
    recorder = _Recorder(record_tip) if record_series else None
    obs, info = env.reset(seed=seed, options=options)
    if recorder is not None:
        recorder.add(info)
    if on_info is not None:
        on_info(info)
    n_steps, terminated, truncated = 0, False, False
    state: Any = None
    while not (terminated or truncated):
        action, state = policy.predict(obs, state, np.array([n_steps == 0]), deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        n_steps += 1
        if recorder is not None:
            recorder.add(info)
        if on_info is not None:
            on_info(info)
    metrics = EpisodeMetrics.from_info(info, n_steps, terminated, truncated)
    return Episode(metrics, recorder.series() if recorder is not None else None)

