"""The torque cap as a constraint: PPO-Lagrangian on top of Stable-Baselines3.

The matched-torque task asks for the farthest episode whose peak joint torque stays
under a cap (CS-1's). The recipe of ``train/agents`` makes the cap a termination plus a
hand-tuned penalty; here it is a constraint of a constrained MDP (Altman 1999), solved
by the Lagrangian relaxation of PPO ("PPO-Lagrangian", Ray, Achiam & Amodei 2019,
*Benchmarking Safe Exploration in Deep RL*, the Safety-Gym baselines; OmniSafe's
``PPOLag``):

    max_pi min_{lambda >= 0}  J_r(pi) - lambda (J_c(pi) - d)

* **Cost** (:class:`PeakTorqueCost`): the training env runs with the torque limit off
  (no termination), and each step costs the growth of the episode's *relative excess*
  of its running peak joint torque over the cap,
  ``c_t = max(u_t, 1) - max(u_{t-1}, 1)`` with ``u_t = peak_t / (f cap)`` (``f`` =
  ``cost_cap_fraction``, a margin below the cap). An episode's cost is therefore
  ``J_c = max(0, peak / (f cap) - 1)`` (dimensionless: the fraction by which the
  episode's peak passes ``f cap``), zero exactly when the episode keeps ``f cap``.
* **Reward seen by PPO**: ``r_t - lambda c_t`` (the wrapper applies the current
  multiplier; the env's own reward is kept in ``info["reward_unconstrained"]``).
* **Multiplier** (:class:`LagrangeMultiplier`): after every rollout, projected gradient
  ascent on the dual, ``lambda <- clip(lambda + lr (mean J_c - d), 0, lambda_max)``,
  over the episodes that ended in that rollout (Ray et al. 2019, eq. of the
  Lagrangian baselines; OmniSafe's ``Lagrange.update_lagrange_multiplier`` uses Adam on
  the same objective and the same clip at 0). ``d`` is ``cost_limit``, in the unit of
  ``J_c``. The new value applies from the next rollout on.
* **Logged** (:class:`LagrangianCallback`): ``lagrangian/multiplier``,
  ``lagrangian/mean_episode_cost``, ``lagrangian/episodes_over_cap`` to the SB3 logger
  (TensorBoard), and one entry per update in ``<run>/lagrangian.json``.

Evaluation keeps the env's termination (the cap as in every other comparison): a model
is under the cap when its deterministic episode in the terminate-mode env ends without
a limit flag and its peak joint torque is ``<= cap``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from nm_gym.errors import NmGymError
from nm_gym.train.config import CONSTRAINTS

__all__ = ["CONSTRAINTS", "LagrangeMultiplier", "LagrangianCallback", "PeakTorqueCost", "relative_excess"]


def relative_excess(peak_nm: float, cap_nm: float) -> float:
    """``max(0, peak / cap - 1)``: by what fraction a peak passes the cap (dimensionless)."""
    return max(peak_nm / cap_nm - 1.0, 0.0)


@dataclass
class LagrangeMultiplier:
    """The Lagrange multiplier of the cost constraint, updated by projected dual ascent.

    Attributes:
        value: current multiplier ``lambda`` (reward units per unit of episode cost).
        lr: step size of the update (``lambda`` per unit of episode cost above the budget).
        cost_limit: the budget ``d`` of the mean episode cost (unit of :func:`relative_excess`).
        max_value: upper clip of ``lambda`` (keeps the shaped reward bounded).
        history: ``(mean episode cost, lambda after the update)`` of every update.
    """

    value: float
    lr: float
    cost_limit: float
    max_value: float = math.inf
    history: list[tuple[float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name, ok, want in (
            ("value", self.value >= 0.0, ">= 0"),
            ("lr", self.lr > 0.0, "> 0"),
            ("cost_limit", self.cost_limit >= 0.0, ">= 0"),
            ("max_value", self.max_value >= self.value, ">= value"),
        ):
            number = getattr(self, name)
            if not isinstance(number, (int, float)) or math.isnan(number) or not ok:
                raise NmGymError(f"LagrangeMultiplier {name} must be {want}, got {number!r}")

    def update(self, episode_costs: Sequence[float]) -> float:
        """One dual step on the episodes of a rollout; returns the new ``lambda``.

        ``lambda <- clip(lambda + lr (mean(episode_costs) - cost_limit), 0, max_value)``;
        no episodes: unchanged.
        """
        if len(episode_costs) == 0:
            return self.value
        mean_cost = float(np.mean(episode_costs))
        self.value = float(min(max(self.value + self.lr * (mean_cost - self.cost_limit), 0.0), self.max_value))
        self.history.append((mean_cost, self.value))
        return self.value


class PeakTorqueCost(gym.Wrapper):
    """The torque cap as a per-step cost, and the reward ``r - lambda c`` PPO sees.

    The wrapped env must not end an episode at the cap (the cap would end the episode
    first): the study's env runs with its torque limit off (``joint_torque_limits=None``),
    the task family (``nm_gym/PA10PathTracking-v0``, whose every task sets its own cap)
    with ``limit_mode="cost"``; :func:`nm_gym.train.core.make_agent_env` builds them so for
    training. Each step adds ``info["cost"]`` (the growth of :func:`relative_excess` of
    the episode's running peak joint torque, ``info["peak_joint_torque_nm"]``, over
    ``cap_fraction`` x the cap), ``info["episode_cost"]`` (its sum so far) and
    ``info["reward_unconstrained"]``. Under ``limit_mode="cost"`` the joint speed limits
    do not end the episode either, so the speed excess is charged the same way: the step's
    relative excess of its joint speeds over their limits the env reports,
    ``info["cost_speed"]`` (dimensionless, :class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv`'s
    Cost), is tracked as a running maximum, and its growth is added to the step's cost
    (an episode's speed cost is its peak relative speed excess).

    Args:
        env: the nm_gym env (torque limit off, or ``limit_mode="cost"``).
        cap_nm: the cap (N m, > 0); ``None``: each episode's task's cap,
            ``info["task"]["torque_cap_nm"]`` on reset (the task family).
        multiplier: the initial ``lambda`` (>= 0).
        cap_fraction: the cost is measured against this fraction of the cap (in (0, 1]).
    """

    def __init__(self, env: gym.Env, cap_nm: float | None, multiplier: float = 0.0, cap_fraction: float = 1.0) -> None:
        super().__init__(env)
        if cap_nm is not None and not (isinstance(cap_nm, (int, float)) and math.isfinite(cap_nm) and cap_nm > 0.0):
            raise NmGymError(f"cap_nm must be a finite torque > 0 (N m) or None (each task's), got {cap_nm!r}")
        if not (isinstance(cap_fraction, (int, float)) and 0.0 < cap_fraction <= 1.0):
            raise NmGymError(f"cap_fraction must lie in (0, 1], got {cap_fraction!r}")
        params = env.unwrapped.params  # both nm_gym envs (the family's: the current task's base env)
        self._cost_mode = params.limit_mode == "cost"
        if not self._cost_mode and params.joint_torque_limits_nm is not None:
            raise NmGymError('PeakTorqueCost needs the env\'s joint_torque_limits off (None) or limit_mode="cost": the cap is the cost\'s')
        self.fixed_cap_nm = None if cap_nm is None else float(cap_nm)
        self.cap_fraction = float(cap_fraction)
        self.cap_nm = 0.0 if cap_nm is None else self.cap_fraction * float(cap_nm)
        self.set_multiplier(multiplier)
        self._excess = 0.0
        self._speed_excess = 0.0
        self._episode_cost = 0.0

    def set_multiplier(self, value: float) -> None:
        """Use ``value`` as ``lambda`` from the next step on (the callback calls it)."""
        if not (math.isfinite(value) and value >= 0.0):
            raise NmGymError(f"multiplier must be finite and >= 0, got {value!r}")
        self.multiplier = float(value)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        if self.fixed_cap_nm is None:
            task = info.get("task")
            if task is None:
                raise NmGymError("PeakTorqueCost with cap_nm None needs a task-family env (info['task'] on reset)")
            self.cap_nm = self.cap_fraction * float(task["torque_cap_nm"])
        self._excess = relative_excess(float(info["peak_joint_torque_nm"]), self.cap_nm)
        self._speed_excess = 0.0
        self._episode_cost = 0.0
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        excess = relative_excess(float(info["peak_joint_torque_nm"]), self.cap_nm)
        cost = excess - self._excess  # the running peak never falls: cost >= 0
        self._excess = excess
        if self._cost_mode:
            speed_excess = max(self._speed_excess, float(info["cost_speed"]))
            cost += speed_excess - self._speed_excess
            self._speed_excess = speed_excess
        self._episode_cost += cost
        info["cost"] = cost
        info["episode_cost"] = self._episode_cost
        info["reward_unconstrained"] = float(reward)
        return obs, float(reward) - self.multiplier * cost, terminated, truncated, info


class LagrangianCallback(BaseCallback):
    """Update the multiplier after each rollout from the episodes that ended in it.

    Reads ``info["episode_cost"]`` of every finished training episode, calls
    :meth:`LagrangeMultiplier.update` at the end of the rollout, sends the new value to
    every training env (``set_multiplier``) and logs it.

    With ``deterministic_cost`` the update reads instead the cost of one episode of the
    *deterministic* policy, run at the end of each rollout (``deterministic_cost(model)``):
    the constraint is then held by the policy that is evaluated and reported, not by its
    noisy training episodes (which still pay ``lambda c`` in their reward).

    Args:
        multiplier: the multiplier (its ``value`` is the one the envs start with).
        log_path: JSON file with one entry per update (``None``: none).
        deterministic_cost: ``model -> episode cost`` of a deterministic episode
            (:func:`deterministic_episode_cost`); ``None``: the training episodes' costs.
    """

    def __init__(
        self,
        multiplier: LagrangeMultiplier,
        log_path: Path | None = None,
        deterministic_cost: Callable[[Any], float] | None = None,
    ) -> None:
        super().__init__()
        self.multiplier = multiplier
        self.log_path = log_path
        self.deterministic_cost = deterministic_cost
        self.entries: list[dict[str, Any]] = []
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
        deterministic = None if self.deterministic_cost is None else float(self.deterministic_cost(self.model))
        value = self.multiplier.update(costs if deterministic is None else [deterministic])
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
                **({} if deterministic is None else {"deterministic_episode_cost": deterministic}),
                "multiplier": value,
            }
        )
        if self.log_path is not None:
            self.log_path.write_text(json.dumps(self.entries, indent=1) + "\n")


def deterministic_episode_cost(model: Any, env: gym.Env) -> float:
    """The episode cost of one deterministic episode of ``model`` in ``env`` (a :class:`PeakTorqueCost`-wrapped agent env).

    Observations are normalised with the model's VecNormalize statistics (not updated),
    as in its training envs; the env is reset with seed 0 (the study's task is
    deterministic).
    """
    vec_normalize = model.get_vec_normalize_env()
    obs, _ = env.reset(seed=0)
    info: dict[str, Any] = {}
    done = False
    while not done:
        x = vec_normalize.normalize_obs(obs[None, :]) if vec_normalize is not None else obs[None, :]
        action, _ = model.predict(x, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action[0])
        done = terminated or truncated
    return float(info["episode_cost"])
