"""Load a trained agent (model + VecNormalize stats + config) and act with SB3's ``predict``.

A saved agent is a directory (a run directory, or a shipped one under ``train/agents/``)
holding ``model.zip``, ``vecnormalize.pkl`` and ``config.json``; the env it acts in is
the config's env (resolved kwargs) behind the config's action wrapper. The observation
normalisation is applied inside :meth:`LoadedAgent.predict`, so a :class:`LoadedAgent`
plugs into :func:`nm_gym.rollout.rollout` like a scripted policy.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecNormalize

from nm_gym.rollout import EpisodeMetrics, rollout
from nm_gym.errors import NmGymError
from nm_gym.train.config import TrainConfig, load_config
from nm_gym.train.core import ALGOS, checkpoint_algo, checkpoint_data, make_agent_env

AGENTS_DIR = Path(__file__).resolve().parent / "agents"
# The agent shipped for the matched-torque comparison: a seed protocol's directory, which
# resolves to its default seed (default.json; nm_gym.train.protocol). The feasibility-checked
# ARS protocol at 1.6M steps: every seed under the cap, learned/NM-p* IQM 1.107 (README.md,
# "Learned speed profiles"); the other protocols' agents stay beside it (protocol,
# protocol_ars, protocol_ars_feasible).
SHIPPED_AGENT = "protocol_ars_1600k"


@dataclass
class LoadedAgent:
    """A trained model with its observation normalisation and config.

    Attributes:
        model: the SB3 model.
        vec_normalize: the VecNormalize stats it was trained with (``None``: none).
        config: the run's config (resolved env kwargs, action wrapper).
        path: the directory it was loaded from.
    """

    model: BaseAlgorithm
    vec_normalize: VecNormalize | None
    config: TrainConfig
    path: Path

    def normalize_obs(self, observation: Any) -> np.ndarray:
        """The observation as the policy sees it (normalised and clipped as in training)."""
        obs = np.asarray(observation, dtype=np.float32)
        if self.vec_normalize is None:
            return obs
        normalized = self.vec_normalize.normalize_obs(obs)
        if not isinstance(normalized, np.ndarray):
            raise NmGymError(f"agent {str(self.path)!r} has dict observation statistics; this env's observation is an array")
        return normalized

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3 ``predict`` on the raw env observation (one (23,) or a batch (n, 23))."""
        return self.model.predict(self.normalize_obs(observation), state, episode_start, deterministic)

    def make_env(self, safety_margin: float | None = None, **env_kwargs: Any) -> gym.Env:
        """The env the agent acts in: its config's env kwargs (``env_kwargs`` on top) and wrapper.

        ``safety_margin``: with the one-step safety layer under the wrapper
        (:class:`nm_gym.train.safety.LimitShield`); ``None``: without.
        """
        config = self.config
        if env_kwargs:
            config = type(config)(**{**config.to_dict(), "env_kwargs": {**config.env_kwargs, **env_kwargs}})
        return make_agent_env(config, safety_margin=safety_margin)

    def evaluate(self, seed: int = 0, **env_kwargs: Any) -> EpisodeMetrics:
        """Metrics of one deterministic episode in :meth:`make_env`."""
        env = self.make_env(**env_kwargs)
        try:
            return rollout(env, self, seed=seed).metrics
        finally:
            env.close()


def load_vec_normalize(path: str | Path) -> VecNormalize:
    """VecNormalize stats saved by ``VecNormalize.save``, frozen for inference (no env attached)."""
    with open(path, "rb") as f:
        vec_normalize = pickle.load(f)
    if not isinstance(vec_normalize, VecNormalize):
        raise NmGymError(f"{str(path)!r} does not hold VecNormalize stats (got {type(vec_normalize).__name__})")
    vec_normalize.training = False
    vec_normalize.norm_reward = False
    return vec_normalize


def resolve_agent_dir(name_or_path: str | Path) -> Path:
    """A directory from a path, or the name of a shipped agent under :data:`AGENTS_DIR`.

    A seed protocol's directory (``default.json`` and one sub-directory per seed, written
    by :mod:`nm_gym.train.protocol`) resolves to its default seed's sub-directory.
    """
    path = Path(name_or_path)
    if not path.is_dir():
        path = AGENTS_DIR / str(name_or_path)
        if not path.is_dir():
            raise NmGymError(f"no agent directory {str(name_or_path)!r} (nor {str(path)!r})")
    default = path / "default.json"
    if default.is_file() and not (path / "config.json").is_file():
        seed_dir = path / str(json.loads(default.read_text())["seed"])
        if not seed_dir.is_dir():
            raise NmGymError(f"{str(default)!r} names seed directory {str(seed_dir)!r}, which does not exist")
        return seed_dir
    return path


def load_agent(name_or_path: str | Path = SHIPPED_AGENT, model_file: str = "model.zip", stats_file: str | None = None) -> LoadedAgent:
    """Load ``model_file``, its VecNormalize stats and ``config.json``.

    The stats of ``model.zip`` are ``vecnormalize.pkl``; of ``<x>_model.zip``,
    ``<x>_vecnormalize.pkl`` (``best_model.zip`` -> ``best_vecnormalize.pkl``).

    Args:
        name_or_path: an agent or run directory, or a shipped agent's name.
        model_file: the model zip inside it.
        stats_file: its VecNormalize stats inside it, if not named by the rule above
            (e.g. :func:`checkpoint_files`' of a checkpoint).

    Raises:
        NmGymError: a file is missing.
    """
    folder = resolve_agent_dir(name_or_path)
    zip_path = folder / model_file
    config_path = folder / "config.json"
    for p in (zip_path, config_path):
        if not p.is_file():
            raise NmGymError(f"agent file {str(p)!r} is missing")
    config = load_config(config_path)
    model_algo = checkpoint_algo(checkpoint_data(zip_path))
    if model_algo is not None and model_algo != config.algo:
        raise NmGymError(f"{str(zip_path)!r} holds a {model_algo} model but {str(config_path)!r} says algo {config.algo!r}")
    if stats_file is not None:
        stats_path = folder / stats_file
    else:
        stats_path = folder / (model_file.replace("model.zip", "vecnormalize.pkl") if model_file.endswith("_model.zip") else "vecnormalize.pkl")
    vec_normalize = load_vec_normalize(stats_path) if stats_path.is_file() else None
    if vec_normalize is None and config.norm_obs:
        raise NmGymError(f"agent {str(folder)!r} was trained with norm_obs but {stats_path.name} is missing")
    model = ALGOS[config.algo].load(str(zip_path), device="cpu")
    agent = LoadedAgent(model, vec_normalize, config, folder)
    check_spaces(agent)
    return agent


def check_spaces(agent: LoadedAgent) -> None:
    """Refuse a model whose observation or action space is not that of the env its config builds.

    Raises:
        NmGymError: the shapes differ (the model was trained with another action
            interface or observation), naming both.
    """
    env = agent.make_env()
    try:
        want = {"observation": env.observation_space.shape, "action": env.action_space.shape}
    finally:
        env.close()
    have = {"observation": agent.model.observation_space.shape, "action": agent.model.action_space.shape}
    stats = None if agent.vec_normalize is None or not agent.vec_normalize.norm_obs else agent.vec_normalize.obs_rms
    if stats is not None:
        have["VecNormalize observation"] = stats.mean.shape if isinstance(stats, RunningMeanStd) else None
        want["VecNormalize observation"] = want["observation"]
    for name, shape in have.items():
        if shape != want[name]:
            raise NmGymError(
                f"the model of {str(agent.path)!r} does not fit its config.json: {name} space {shape}, "
                f"the config's env gives {want[name]}"
            )
