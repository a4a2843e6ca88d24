"""The one env pipeline: a benchmark id -> (the cap as a cost) -> the residual action and the agent's observation.

* :func:`make_benchmark_env`: ``gym.make`` of a benchmark id; for training under a cost
  constraint, ``limit_mode="cost"`` with the joint speed limits at ``cost_cap_fraction`` x
  the PA-10's (the cost charges both; no other setting differs from the benchmark).
* :class:`~nm_gym.train.lagrangian.PeakTorqueCost` on top when training charges the cap.
* :class:`AgentEnv`: the agent's action through :class:`~nm_gym.train.residual.ResidualLaw`
  and its observation through :class:`~nm_gym.train.residual.ObservationFeatures`.
* :func:`make_vec_env`: the training envs, by the config's ``vec_env``: ``native``, one
  batched vector env of the id behind :class:`~nm_gym.train.vec_env.AgentVecEnv` (the same
  pipeline on every row at once), or ``dummy``, Monitor-wrapped single envs in
  :class:`ShallowInfoDummyVecEnv`; then :func:`normalize` (:class:`RunVecNormalize`).
  :func:`resolve_vec_env` writes the ``auto`` choices into a run's config.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

import nm_gym  # registers the benchmark ids
from nm_gym.envs.circle_tracking import EPISODE_METRICS, LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.model import JOINT_SPEED_LIMITS_RAD_S
from nm_gym.train.config import TrainConfig
from nm_gym.train.lagrangian import BatchPeakTorqueCost, PeakTorqueCost
from nm_gym.train.residual import ObservationFeatures, ResidualLaw
from nm_gym.train.vec_env import NOT_THE_BENCHMARK, AgentVecEnv, has_native_vector_env, make_native_vector_env
from nm_gym.vector import default_accelerator

# Episode figures and limit flags the Monitor records (env info keys).
INFO_KEYWORDS: tuple[str, ...] = (*EPISODE_METRICS, *LIMIT_FLAGS)
# VecNormalize's clip of the normalised observation and reward, and its epsilon (SB3's defaults).
CLIP_OBS = 10.0
CLIP_REWARD = 10.0
NORM_EPSILON = 1e-8


def training_env_kwargs(config: TrainConfig) -> dict[str, Any]:
    """The settings a training env changes on its benchmark id: under a cost constraint, the cost mode and the speed limits at ``cost_cap_fraction`` x the PA-10's."""
    if not config.uses_cost:
        return {}
    return {
        "limit_mode": "cost",
        "joint_speed_limits": [float(config.cost_cap_fraction * v) for v in JOINT_SPEED_LIMITS_RAD_S],
    }


def resolve_vec_env(config: TrainConfig) -> TrainConfig:
    """``config`` with ``vec_env`` and ``accelerator`` ``auto`` written in (native where the benchmark has a vector env; numba where installed).

    Raises:
        NmGymError: ``vec_env`` native on a benchmark without a vector env, or ``accelerator``
            numba without the ``fast`` extra.
    """
    changes: dict[str, str] = {}
    if config.vec_env == "auto":
        changes["vec_env"] = "native" if has_native_vector_env(config.env_id) else "dummy"
    elif config.vec_env == "native" and not has_native_vector_env(config.env_id):
        raise NmGymError(f"vec_env native: {config.env_id} has no native vector env here; use vec_env dummy (or auto)")
    if config.accelerator == "auto":
        changes["accelerator"] = default_accelerator()
    elif config.accelerator == "numba" and nm_gym.missing_modules("fast"):
        raise NmGymError(
            f"accelerator numba needs the 'fast' extra: pip install 'nm-gym[fast]' (missing: {', '.join(nm_gym.missing_modules('fast'))})"
        )
    return config.replace(**changes) if changes else config


def initial_multiplier(config: TrainConfig) -> float:
    """The cost's ``lambda`` at the start of training: ``lagrangian_init`` (PPO-Lagrangian) or the fixed ``cost_penalty``."""
    return config.lagrangian_init if config.constraint == "lagrangian" else config.cost_penalty


def make_benchmark_env(env_id: str, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, **kwargs)`` of a benchmark id, without the warning that other settings are not the benchmark (training's are)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=NOT_THE_BENCHMARK)
        return gym.make(env_id, **kwargs)


class AgentEnv(gym.Wrapper):
    """The env as the agent sees it: its action steers the residual law, its observation is the features.

    The wrapped env is a benchmark (possibly under :class:`PeakTorqueCost`); ``step``
    gives it ``law.act(latest raw observation, action)``, and both ``reset`` and ``step``
    return ``features(raw observation)``. The raw observation is :attr:`raw_observation`.
    """

    def __init__(self, env: gym.Env, law: ResidualLaw, features: ObservationFeatures) -> None:
        super().__init__(env)
        raw = env.observation_space
        if not isinstance(raw, spaces.Box) or raw.shape != (features.n_raw,):
            raise NmGymError(f"the features expect a raw observation of {features.n_raw} fields, the env gives {raw}")
        self.law, self.features = law, features
        self.observation_space = features.space(raw)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(law.n_actions,), dtype=np.float32)
        self.raw_observation = np.zeros(features.n_raw, dtype=np.float32)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.raw_observation = obs
        self.law.reset(obs[None, :])
        return self.features.row(obs), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        env_action = self.law.act(self.raw_observation[None, :], action)[0]
        obs, reward, terminated, truncated, info = self.env.step(env_action)
        self.raw_observation = obs
        return self.features.row(obs), reward, terminated, truncated, info


def make_agent_env(config: TrainConfig, training: bool = False, **env_kwargs: Any) -> AgentEnv:
    """One env of ``config`` as its agent sees it (a resolved config: :func:`~nm_gym.train.residual.resolve_base`).

    Args:
        config: the run's config.
        training: the training env (under a cost constraint: cost mode and :class:`PeakTorqueCost`
            at ``lagrangian_init`` or the fixed ``cost_penalty``); else the benchmark itself.
        **env_kwargs: env settings on top (tests shorten episodes); none in training.
    """
    env = make_benchmark_env(config.env_id, **{**(training_env_kwargs(config) if training else {}), **env_kwargs})
    if training and config.uses_cost:
        env = PeakTorqueCost(env, initial_multiplier(config), config.cost_cap_fraction)
    raw = env.observation_space
    if not isinstance(raw, spaces.Box) or raw.shape is None:
        raise NmGymError(f"{config.env_id} has no Box observation")
    features = ObservationFeatures(int(raw.shape[0]), config.drop_obs_fields, config.obs_phase_harmonics)
    return AgentEnv(env, ResidualLaw.from_config(config), features)


class ShallowInfoDummyVecEnv(DummyVecEnv):
    """SB3's :class:`~stable_baselines3.common.vec_env.DummyVecEnv` that copies the list of infos, not the infos.

    ``DummyVecEnv.step_wait`` returns a ``deepcopy`` of its info buffer so that a caller's
    changes cannot reach the next step's infos; every env here returns a new info dict on
    every step (and its wrappers write only into that dict), so a copy of the list is
    enough. Observations, rewards and dones are unchanged (bit for bit; a test holds it).
    """

    def step_wait(self) -> VecEnvStepReturn:
        for env_idx in range(self.num_envs):
            obs, self.buf_rews[env_idx], terminated, truncated, self.buf_infos[env_idx] = self.envs[env_idx].step(  # type: ignore[assignment]
                self.actions[env_idx]
            )
            self.buf_dones[env_idx] = terminated or truncated
            self.buf_infos[env_idx]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[env_idx]:
                self.buf_infos[env_idx]["terminal_observation"] = obs
                obs, self.reset_infos[env_idx] = self.envs[env_idx].reset()
            self._save_obs(env_idx, obs)
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), list(self.buf_infos)


class RunVecNormalize(VecNormalize):
    """SB3's VecNormalize that keeps return statistics only when it scales rewards (observations unchanged, bit for bit)."""

    def _update_reward(self, reward: np.ndarray) -> None:
        if self.norm_reward:
            super()._update_reward(reward)


def record_keywords(config: TrainConfig) -> tuple[str, ...]:
    """The info keys a training episode's record keeps: the episode metrics, the limit flags and, under a cost, the episode cost."""
    return (*INFO_KEYWORDS, "episode_cost") if config.uses_cost else INFO_KEYWORDS


def make_env_fn(config: TrainConfig, monitor_file: str | None, **env_kwargs: Any) -> Callable[[], gym.Env]:
    """A thunk building one Monitor-wrapped training env (the records' keywords, :func:`record_keywords`; ``env_kwargs`` on top)."""
    keywords = record_keywords(config)

    def _init() -> gym.Env:
        env = make_agent_env(config, training=True, **env_kwargs)
        return Monitor(env, filename=monitor_file, info_keywords=keywords)

    return _init


def make_vec_env(config: TrainConfig, monitor_dir: Path | None) -> VecEnv:
    """The config's training envs (``n_training_envs`` of them; ``vec_env`` resolved here if ``auto``), recorded, not yet normalised."""
    config = resolve_vec_env(config)
    if monitor_dir is not None:
        monitor_dir.mkdir(parents=True, exist_ok=True)
    if config.vec_env == "native":
        return make_agent_vec_env(config, monitor_dir)
    fns = [
        make_env_fn(config, None if monitor_dir is None else str(monitor_dir / str(i)))
        for i in range(config.n_training_envs)
    ]
    return ShallowInfoDummyVecEnv(fns)


def make_agent_vec_env(config: TrainConfig, monitor_dir: Path | None, **env_kwargs: Any) -> AgentVecEnv:
    """The training envs of a resolved config on the native vector env: :class:`~nm_gym.train.vec_env.AgentVecEnv`.

    Row for row what :func:`make_env_fn`'s envs are in a ``DummyVecEnv``: the training env
    kwargs (:func:`training_env_kwargs`, with ``env_kwargs`` on top: tests shorten episodes),
    the cost at ``lagrangian_init`` or ``cost_penalty``, the law and the features of the config.
    """
    n = config.n_training_envs
    vector_env = make_native_vector_env(
        config.env_id, n, config.accelerator, **{**training_env_kwargs(config), **env_kwargs}
    )
    raw = vector_env.single_observation_space
    if not isinstance(raw, spaces.Box) or raw.shape is None:
        raise NmGymError(f"{config.env_id} has no Box observation")
    features = ObservationFeatures(int(raw.shape[0]), config.drop_obs_fields, config.obs_phase_harmonics)
    cost = None
    if config.uses_cost:
        cost = BatchPeakTorqueCost(n, initial_multiplier(config), config.cost_cap_fraction)
    return AgentVecEnv(
        vector_env,
        ResidualLaw.from_config(config),
        features,
        cost,
        record_keywords(config),
        monitor_dir,
        config.env_id,
    )


def normalize(venv: VecEnv, config: TrainConfig) -> RunVecNormalize:
    """``venv`` behind the running observation (and, where the config asks, reward) normalisation."""
    norm_reward = bool(getattr(config, "norm_reward", False))
    gamma = float(getattr(config, "gamma", 0.99))
    return RunVecNormalize(
        venv,
        training=True,
        norm_obs=True,
        norm_reward=norm_reward,
        clip_obs=CLIP_OBS,
        clip_reward=CLIP_REWARD,
        gamma=gamma,
        epsilon=NORM_EPSILON,
    )
