"""The cap as a cost, and PPO-Lagrangian on top of Stable-Baselines3.

A benchmark asks for the farthest episode whose peak joint torque stays under the
task's cap. Trained as a constrained MDP (Altman 1999) and solved by the Lagrangian
relaxation of PPO (PPO-Lagrangian: Ray, Achiam & Amodei 2019, the Safety-Gym baselines;
OmniSafe's ``PPOLag``)::

    max_pi min_{lambda >= 0}  J_r(pi) - lambda (J_c(pi) - d)

* **Cost** (:class:`PeakTorqueCost`): the training env runs in ``limit_mode="cost"`` (the
  cap and the joint speed limits no longer end the episode), and each step costs the
  growth of the episode's running *relative excess*, ``c_t = max(u_t, 1) - max(u_{t-1},
  1)`` with ``u_t = peak_t / (f cap)`` (``f`` the config's ``cost_cap_fraction``), plus the
  growth of the running peak of the env's ``cost_speed`` (the joint speeds' relative
  excess over their limits, which the training env sets at ``f`` x the PA-10's). An
  episode's cost is therefore ``J_c = max(0, peak / (f cap) - 1)`` plus its peak relative
  speed excess (dimensionless), zero exactly when it keeps ``f`` x the cap and the limits.
* **Reward seen by the learner**: ``r_t - lambda c_t`` (the env's own reward is kept in
  ``info["reward_unconstrained"]``). ``constraint="penalty"`` keeps ``lambda`` fixed
  (``cost_penalty``: an exact penalty, what ARS's deterministic episodes need).
* **Multiplier** (:class:`LagrangeMultiplier`): after every rollout, projected gradient
  ascent on the dual, ``lambda <- clip(lambda + lr (mean J_c - d), 0, lambda_max)``, over the
  episodes that ended in it; the new value applies from the next rollout on. It is part of
  the learner state: checkpoints save it and ``--resume`` restores it.
* **Logged** (:class:`LagrangianCallback`): ``lagrangian/multiplier``,
  ``lagrangian/mean_episode_cost``, ``lagrangian/episodes_over_cap`` to the SB3 logger and
  one entry per update in ``RUN/lagrangian.json``.

Evaluation is always the benchmark id itself (the cap ends the episode, the score says
whether it was kept).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from nm_gym.errors import NmGymError
from nm_gym.outputs import atomic_write_text


def relative_excess(peak: float, cap: float) -> float:
    """``max(0, peak / cap - 1)``: by what fraction a peak passes its cap (dimensionless)."""
    return max(peak / cap - 1.0, 0.0)


@dataclass
class LagrangeMultiplier:
    """The Lagrange multiplier of the cost constraint, updated by projected dual ascent.

    Attributes:
        value: the current ``lambda`` (metres of distance per unit of episode cost, >= 0).
        lr: step size (``lambda`` per unit of mean episode cost above the budget, > 0).
        cost_limit: the budget ``d`` of the mean episode cost (>= 0).
        max_value: upper clip of ``lambda`` (>= ``value``).
        history: ``(mean episode cost, lambda after the update)`` of every update.
    """

    value: float
    lr: float
    cost_limit: float
    max_value: float = math.inf
    history: list[tuple[float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        checks = (
            ("value", self.value >= 0.0, ">= 0"),
            ("lr", self.lr > 0.0, "> 0"),
            ("cost_limit", self.cost_limit >= 0.0, ">= 0"),
            ("max_value", self.max_value >= self.value, ">= value"),
        )
        for name, ok, want in checks:
            number = getattr(self, name)
            if not isinstance(number, (int, float)) or isinstance(number, bool) or math.isnan(number) or not ok:
                raise NmGymError(f"LagrangeMultiplier {name} must be {want}, got {number!r}")

    def update(self, episode_costs: Sequence[float]) -> float:
        """One dual step on the episodes of a rollout; returns the new ``lambda`` (no episodes: unchanged)."""
        if len(episode_costs) == 0:
            return self.value
        mean_cost = float(np.mean(episode_costs))
        self.value = float(min(max(self.value + self.lr * (mean_cost - self.cost_limit), 0.0), self.max_value))
        self.history.append((mean_cost, self.value))
        return self.value

    def state(self) -> dict[str, Any]:
        """The learner state a checkpoint keeps: ``value`` and ``history`` (JSON-ready)."""
        return {"value": self.value, "history": [list(h) for h in self.history]}

    def restore(self, state: Any, where: str) -> None:
        """Take ``value`` and ``history`` from :meth:`state`'s form (read from ``where``).

        Raises:
            NmGymError: a malformed state, naming ``where``.
        """
        ok = isinstance(state, dict) and set(state) == {"value", "history"} and isinstance(state["history"], list)
        value = state.get("value") if isinstance(state, dict) else None
        if (
            not ok
            or not isinstance(value, (int, float))
            or isinstance(value, bool)
            or not 0.0 <= value <= self.max_value
        ):
            raise NmGymError(
                f"{where}: the multiplier state must be {{'value': 0 <= x <= {self.max_value}, 'history': [...]}}, got {state!r}"[
                    :300
                ]
            )
        history = []
        for entry in state["history"]:
            if not (
                isinstance(entry, list)
                and len(entry) == 2
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in entry)
            ):
                raise NmGymError(
                    f"{where}: a multiplier history entry must be [mean cost, lambda], got {entry!r}"[:300]
                )
            history.append((float(entry[0]), float(entry[1])))
        self.value, self.history = float(value), history


class PeakTorqueCost(gym.Wrapper):
    """The cap as a per-step cost, and the reward ``r - lambda c`` the learner sees.

    The wrapped env is a benchmark in ``limit_mode="cost"`` (:func:`nm_gym.train.envs.make_benchmark_env`
    builds it so for training): the cap is read from its settings on every reset (the
    family's: the episode's task's), and its ``info["cost_speed"]`` measures the joint
    speeds against the limits it was given. Each step adds ``info["cost"]`` (this step's
    growth of the episode cost, module docstring), ``info["episode_cost"]`` (the sum so
    far) and ``info["reward_unconstrained"]``.

    Args:
        env: the benchmark env in ``limit_mode="cost"``.
        multiplier: the initial ``lambda`` (>= 0).
        cap_fraction: the cost charges the peak above this fraction of the cap (in (0, 1]).

    Raises:
        NmGymError: an env not in cost mode or without a cap, or a bad argument.
    """

    def __init__(self, env: gym.Env, multiplier: float, cap_fraction: float) -> None:
        super().__init__(env)
        if not (isinstance(cap_fraction, (int, float)) and 0.0 < cap_fraction <= 1.0):
            raise NmGymError(f"cap_fraction must lie in (0, 1], got {cap_fraction!r}")
        if env.unwrapped.params.limit_mode != "cost":  # type: ignore[attr-defined]
            raise NmGymError('PeakTorqueCost needs the env in limit_mode="cost": the cap is the cost\'s, not an end')
        self.cap_fraction = float(cap_fraction)
        self.cap_nm = 0.0
        self.set_multiplier(multiplier)
        self._excess = self._speed_excess = self._episode_cost = 0.0

    def set_multiplier(self, value: float) -> None:
        """Use ``value`` as ``lambda`` from the next step on (the callback calls it)."""
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
            raise NmGymError(f"multiplier must be finite and >= 0, got {value!r}")
        self.multiplier = float(value)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        limits = self.env.unwrapped.params.joint_torque_limits_nm  # type: ignore[attr-defined]
        if limits is None:
            raise NmGymError("PeakTorqueCost needs a torque cap (joint_torque_limits) in the env")
        self.cap_nm = self.cap_fraction * float(np.min(limits))
        self._excess = relative_excess(float(info["peak_joint_torque_nm"]), self.cap_nm)
        self._speed_excess = self._episode_cost = 0.0
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        excess = relative_excess(float(info["peak_joint_torque_nm"]), self.cap_nm)
        speed_excess = max(self._speed_excess, float(info["cost_speed"]))
        cost = (excess - self._excess) + (speed_excess - self._speed_excess)  # running peaks never fall: cost >= 0
        self._excess, self._speed_excess = excess, speed_excess
        self._episode_cost += cost
        info["cost"] = cost
        info["episode_cost"] = self._episode_cost
        info["reward_unconstrained"] = float(reward)
        return obs, float(reward) - self.multiplier * cost, terminated, truncated, info


class BatchPeakTorqueCost:
    """:class:`PeakTorqueCost` for a batch of rows (the sub-envs of a vector env): the same numbers, row by row.

    The training vector env (:class:`nm_gym.train.vec_env.AgentVecEnv`) calls :meth:`reset` for
    the rows that start an episode, with each row's cap (its task's: a task family sets one
    per sub-env and episode) and running peak at the reset, and :meth:`step` with the step's
    running peaks and ``cost_speed``. The arithmetic is :class:`PeakTorqueCost`'s, element by
    element (Python's ``max(a, b)`` as ``where(b > a, b, a)``), so each row's cost, episode
    cost and reward are the single wrapper's to the bit.

    Args:
        num_envs: rows.
        multiplier: the initial ``lambda`` of every row (>= 0).
        cap_fraction: the cost charges the peak above this fraction of the cap (in (0, 1]).

    Raises:
        NmGymError: a bad argument.
    """

    def __init__(self, num_envs: int, multiplier: float, cap_fraction: float) -> None:
        if not (isinstance(cap_fraction, (int, float)) and 0.0 < cap_fraction <= 1.0):
            raise NmGymError(f"cap_fraction must lie in (0, 1], got {cap_fraction!r}")
        self.cap_fraction = float(cap_fraction)
        self.multiplier = np.zeros(num_envs)
        self.set_multiplier(multiplier)
        self.cap_nm = np.zeros(num_envs)
        self.episode_cost = np.zeros(num_envs)
        self._excess = np.zeros(num_envs)
        self._speed_excess = np.zeros(num_envs)

    def set_multiplier(self, value: float, rows: Sequence[int] | None = None) -> None:
        """Use ``value`` as ``lambda`` of ``rows`` (``None``: every row) from the next step on."""
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
            raise NmGymError(f"multiplier must be finite and >= 0, got {value!r}")
        self.multiplier[slice(None) if rows is None else list(rows)] = float(value)

    def reset(self, rows: np.ndarray, caps_nm: np.ndarray, peaks_nm: np.ndarray) -> None:
        """Start the episodes of ``rows`` (indices) with their caps (N m, the smallest joint's) and running peaks at the reset (N m).

        Raises:
            NmGymError: a row without a finite cap.
        """
        caps = np.asarray(caps_nm, dtype=np.float64)[rows]
        if not np.all(np.isfinite(caps)):
            raise NmGymError(
                f"BatchPeakTorqueCost needs a torque cap (joint_torque_limits) in every sub-env, got {caps}"
            )
        self.cap_nm[rows] = self.cap_fraction * caps
        self._excess[rows] = _relative_excess(np.asarray(peaks_nm, dtype=np.float64)[rows], self.cap_nm[rows])
        self._speed_excess[rows] = 0.0
        self.episode_cost[rows] = 0.0

    def step(self, peaks_nm: np.ndarray, cost_speed: np.ndarray) -> np.ndarray:
        """This step's cost (n,) of every row from its running peak torque (N m) and ``cost_speed``; adds it to :attr:`episode_cost`."""
        excess = _relative_excess(np.asarray(peaks_nm, dtype=np.float64), self.cap_nm)
        speed = np.asarray(cost_speed, dtype=np.float64)
        speed_excess = np.where(speed > self._speed_excess, speed, self._speed_excess)
        cost = (excess - self._excess) + (speed_excess - self._speed_excess)  # running peaks never fall: cost >= 0
        self._excess, self._speed_excess = excess, speed_excess
        self.episode_cost = self.episode_cost + cost
        return cost

    def penalised(self, rewards: np.ndarray, cost: np.ndarray) -> np.ndarray:
        """The rewards the learner sees, ``r - lambda c`` per row."""
        return np.asarray(rewards, dtype=np.float64) - self.multiplier * cost


def _relative_excess(peak: np.ndarray, cap: np.ndarray) -> np.ndarray:
    """:func:`relative_excess` element by element (``max(x, 0)`` as Python's ``max``: NaN stays NaN)."""
    x = peak / cap - 1.0
    return np.where(0.0 > x, 0.0, x)


class LagrangianCallback(BaseCallback):
    """Update the multiplier after each rollout from the training episodes that ended in it.

    Reads ``info["episode_cost"]`` of every finished episode, calls
    :meth:`LagrangeMultiplier.update` at the end of the rollout, sends the new value to
    every training env (``set_multiplier``) and logs it.

    Args:
        multiplier: the multiplier (its ``value`` is the one the envs start with).
        log_path: JSON file with one entry per update (``None``: none).
        entries: the entries of a resumed run's log, continued.
    """

    def __init__(
        self, multiplier: LagrangeMultiplier, log_path: Path | None = None, entries: Sequence[dict[str, Any]] = ()
    ) -> None:
        super().__init__()
        self.multiplier = multiplier
        self.log_path = log_path
        self.entries: list[dict[str, Any]] = list(entries)
        self._costs: list[float] = []

    def _on_training_start(self) -> None:
        self.training_env.env_method("set_multiplier", self.multiplier.value)

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if done and "episode_cost" in info:
                self._costs.append(float(info["episode_cost"]))
        return True

    def _on_rollout_end(self) -> None:
        costs, self._costs = self._costs, []
        value = self.multiplier.update(costs)
        self.training_env.env_method("set_multiplier", value)
        self.logger.record("lagrangian/multiplier", value)
        if costs:
            self.logger.record("lagrangian/mean_episode_cost", float(np.mean(costs)))
            self.logger.record("lagrangian/episodes_over_cap", float(np.mean([c > 0.0 for c in costs])))
        self.entries.append(
            {
                "timesteps": int(self.num_timesteps),
                "episodes": len(costs),
                "mean_episode_cost": float(np.mean(costs)) if costs else None,
                "episodes_over_cap": int(sum(c > 0.0 for c in costs)),
                "multiplier": value,
            }
        )
        if self.log_path is not None:
            atomic_write_text(self.log_path, json.dumps(self.entries, indent=1) + "\n")
