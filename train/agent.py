"""Trained agents: saved and loaded without pickle, acting on the raw benchmark env.

An agent is a directory of three files::

    config.json      the run's resolved config (nm_gym.train.config, strict JSON)
    policy.pt        the policy network's weights: torch.save(state_dict), read with torch.load(weights_only=True)
    obs_stats.npz    the observation normalisation (mean, var, count, clip_obs, epsilon), read with allow_pickle=False

The network is rebuilt from the config (its algorithm's policy class, its sizes) and its
weights loaded into it; nothing in the directory is executed or unpickled, and the
config's ``env_id`` must be one of the project's benchmark ids (never a module path). A
run directory (its final model), a checkpoint (``RUN/checkpoints/STEPS/``) and a shipped
agent (``train/agents/SET/SEED/``) are all agents. A set of shipped agents is a directory
of seed directories with ``default.json`` (``{"seed": s, "rule": ...}``) naming the
default, and ``results.json`` (what ``nm-gym experiment`` wrote).

:func:`load_agent` takes a directory or a shipped name (``matched_torque``,
``family/3``); :meth:`Agent.policy` is an SB3-``predict`` policy on the benchmark's raw
observation (the residual law and the features inside, state per row reset at
``episode_start``), which is what ``nm-gym score --agent`` runs.
"""

from __future__ import annotations

import functools
import json
import math
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from numpy.typing import NDArray
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.running_mean_std import RunningMeanStd
from torch import nn

from nm_gym.benchmarks import FAMILY_IDS
from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.rollout import rollout
from nm_gym.tasks import Task
from nm_gym.train.ars import FeasibleStepARS
from nm_gym.train.config import (
    RUN_NAME_PATTERN,
    SEED_BOUND,
    ARSConfig,
    PPOConfig,
    SB3Config,
    TrainConfig,
    config_from_dict,
    exponent_in_range,
    read_json_file,
)
from nm_gym.train.envs import CLIP_OBS, NORM_EPSILON, make_benchmark_env
from nm_gym.train.residual import ObservationFeatures, ResidualLaw, task_reader

AGENTS_DIR = Path(__file__).resolve().parent / "agents"
# The shipped agent sets (train/agents/NAME/), written by nm-gym experiment --ship NAME.
SHIPPED_SETS: tuple[str, ...] = ("matched_torque", "family", "matched_torque_servo")
CONFIG_FILE, POLICY_FILE, STATS_FILE = "config.json", "policy.pt", "obs_stats.npz"
AGENT_FILES: tuple[str, ...] = (CONFIG_FILE, POLICY_FILE, STATS_FILE)
DEFAULT_FILE, RESULTS_FILE = "default.json", "results.json"
# A policy.pt larger than this is refused before it is read (the family's MLP is ~60 kB).
MAX_POLICY_BYTES = 100_000_000

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "ars": FeasibleStepARS}
ACTIVATION_FNS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


def policy_spec(config: TrainConfig) -> tuple[str, dict[str, Any]]:
    """The SB3 policy name and ``policy_kwargs`` a config trains (and an agent is rebuilt) with."""
    if isinstance(config, ARSConfig):
        return "LinearPolicy", {"with_bias": True}
    if not isinstance(config, SB3Config):
        raise NmGymError(f"no policy for a {type(config).__name__}")
    kwargs: dict[str, Any] = {"activation_fn": ACTIVATION_FNS[config.activation]}
    if isinstance(config, PPOConfig):
        kwargs["net_arch"] = {"pi": list(config.net_arch), "vf": list(config.net_arch)}
        kwargs["log_std_init"] = float(config.log_std_init)
    else:
        kwargs["net_arch"] = list(config.net_arch)
    return "MlpPolicy", kwargs


def build_policy(config: TrainConfig, observation_space: Any, action_space: Any) -> BasePolicy:
    """A fresh policy network of the config's algorithm, as the algorithm builds it (eval mode, CPU)."""
    name, kwargs = policy_spec(config)
    cls = ALGORITHMS[config.algo].policy_aliases[name]
    if config.algo == "ars":
        policy = cls(observation_space, action_space, **kwargs)
    else:
        policy = cls(observation_space, action_space, lambda _: 0.0, use_sde=False, **kwargs)
    policy.set_training_mode(False)
    return policy


@functools.cache
def _raw_spaces(env_id: str) -> tuple[Any, Any]:
    env = make_benchmark_env(env_id)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def agent_spaces(config: TrainConfig) -> tuple[Any, Any, ObservationFeatures]:
    """The network's observation and action spaces and the features of a config's agent."""
    raw, _ = _raw_spaces(config.env_id)
    features = ObservationFeatures(int(raw.shape[0]), config.drop_obs_fields, config.obs_phase_harmonics)
    return features.space(raw), spaces.Box(-1.0, 1.0, shape=(config.n_actions,), dtype=np.float32), features


# -- observation statistics --------------------------------------------------------------------------
@dataclass(frozen=True)
class ObsStats:
    """The observation normalisation of an agent: ``clip((x - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`` as float32 (SB3's VecNormalize)."""

    mean: NDArray[np.float64]
    var: NDArray[np.float64]
    count: float
    clip_obs: float = CLIP_OBS
    epsilon: float = NORM_EPSILON

    @classmethod
    def of(cls, rms: RunningMeanStd, clip_obs: float = CLIP_OBS, epsilon: float = NORM_EPSILON) -> ObsStats:
        """The statistics of a VecNormalize's ``obs_rms``."""
        return cls(
            np.array(rms.mean, dtype=np.float64),
            np.array(rms.var, dtype=np.float64),
            float(rms.count),
            clip_obs,
            epsilon,
        )

    def normalize(self, features: NDArray[np.float32]) -> NDArray[np.float32]:
        """Normalised features, as ``VecNormalize.normalize_obs`` computes them."""
        return np.clip((features - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs).astype(
            np.float32
        )

    def save(self, path: Path) -> None:
        """Write the ``.npz`` (plain float arrays, no objects)."""
        with path.open("wb") as f:
            np.savez(
                f,
                mean=self.mean,
                var=self.var,
                count=np.float64(self.count),
                clip_obs=np.float64(self.clip_obs),
                epsilon=np.float64(self.epsilon),
            )

    @classmethod
    def load(cls, path: Path, n_features: int) -> ObsStats:
        """Read an ``.npz`` written by :meth:`save` with ``allow_pickle=False``, checking every array.

        Raises:
            NmGymError: unreadable, object arrays, missing or malformed entries, naming the file.
        """
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {key: np.asarray(data[key]) for key in ("mean", "var", "count", "clip_obs", "epsilon")}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
            raise NmGymError(
                f"{str(path)!r} is not observation statistics (mean, var, count, clip_obs, epsilon; no pickled objects): {type(exc).__name__}: {str(exc)[:200]}"
            ) from None
        for key, shape in (
            ("mean", (n_features,)),
            ("var", (n_features,)),
            ("count", ()),
            ("clip_obs", ()),
            ("epsilon", ()),
        ):
            a = arrays[key]
            if a.dtype.kind != "f" or a.shape != shape or not np.all(np.isfinite(a)):
                raise NmGymError(
                    f"{str(path)!r}: {key} must be finite floats of shape {shape}, got {a.dtype} {a.shape}"
                )
        if np.any(arrays["var"] < 0.0) or not arrays["clip_obs"] > 0.0 or not arrays["epsilon"] >= 0.0:
            raise NmGymError(f"{str(path)!r}: var must be >= 0, clip_obs > 0 and epsilon >= 0")
        return cls(
            arrays["mean"].astype(np.float64),
            arrays["var"].astype(np.float64),
            float(arrays["count"]),
            float(arrays["clip_obs"]),
            float(arrays["epsilon"]),
        )


# -- saving ---------------------------------------------------------------------------------------------
def save_agent(directory: Path, config: TrainConfig, policy: BasePolicy, stats: ObsStats) -> None:
    """Write an agent's three files into ``directory`` (which must exist): config, weights, statistics."""
    (directory / CONFIG_FILE).write_text(_config_text(config))
    torch.save({k: v.detach().cpu().clone() for k, v in policy.state_dict().items()}, directory / POLICY_FILE)
    stats.save(directory / STATS_FILE)


def _config_text(config: TrainConfig) -> str:
    return json.dumps(config.to_dict(), indent=1) + "\n"


def read_weights(path: Path) -> dict[str, Any]:
    """A ``policy.pt`` (or a checkpoint's ``learner.pt``) read with ``torch.load(weights_only=True)``: tensors and plain containers only.

    Raises:
        NmGymError: missing, too large, or holding anything ``weights_only`` refuses (pickled code), naming the file.
    """
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise NmGymError(f"{str(path)!r} cannot be read: {exc}") from None
    if size > MAX_POLICY_BYTES:
        raise NmGymError(f"{str(path)!r} is larger than {MAX_POLICY_BYTES} bytes")
    try:
        value = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises UnpicklingError, RuntimeError, EOFError, zipfile errors ... for a bad file
        raise NmGymError(
            f"{str(path)!r} is not plain tensors (torch.load with weights_only=True refused it): {type(exc).__name__}: {str(exc)[:200]}"
        ) from None
    if not isinstance(value, dict):
        raise NmGymError(f"{str(path)!r} must hold a dict, got {type(value).__name__}")
    return value


# -- loading ----------------------------------------------------------------------------------------------
def resolve_agent_dir(name_or_path: str | Path) -> Path:
    """An agent directory from a path or a shipped name (``SET`` or ``SET/SEED`` under :data:`AGENTS_DIR`).

    An existing directory wins over a shipped name. A set (``default.json`` and seed
    directories) resolves to its default seed.

    Raises:
        NmGymError: no such directory, or a malformed ``default.json`` (named).
    """
    text = str(name_or_path)
    path = Path(text)
    if not path.is_dir():
        parts = text.split("/")
        if not (1 <= len(parts) <= 2 and RUN_NAME_PATTERN.match(parts[0]) and (len(parts) == 1 or parts[1].isdigit())):
            raise NmGymError(
                f"no agent directory {text!r}, and not a shipped agent's name ({', '.join(SHIPPED_SETS)}, or NAME/SEED)"
            )
        path = AGENTS_DIR.joinpath(*parts)
        if not path.is_dir():
            raise NmGymError(
                f"the shipped agent {text!r} is not in this install ({str(path)!r}); nm-gym experiment --ship {parts[0]} creates it"
            )
    if (path / CONFIG_FILE).is_file():
        return path
    default = path / DEFAULT_FILE
    if not default.is_file():
        raise NmGymError(f"{str(path)!r} is neither an agent ({CONFIG_FILE}) nor a set of agents ({DEFAULT_FILE})")
    data = read_json_file(default, "default seed file")
    seed = data.get("seed") if isinstance(data, dict) else None
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < SEED_BOUND:
        raise NmGymError(f"{str(default)!r}: 'seed' must be an integer in [0, 2**32), got {seed!r}")
    seed_dir = path / str(seed)
    if not (seed_dir / CONFIG_FILE).is_file():
        raise NmGymError(f"{str(default)!r} names seed {seed}, but {str(seed_dir)!r} holds no agent")
    return seed_dir


@dataclass
class Agent:
    """A loaded agent: its config, network, features and observation statistics.

    Attributes:
        config: the resolved config it trained with.
        network: the policy network (eval mode, CPU).
        features: what the network sees of a raw observation.
        stats: the observation normalisation.
        path: the directory it was loaded from.
    """

    config: TrainConfig
    network: BasePolicy
    features: ObservationFeatures
    stats: ObsStats
    path: Path

    @property
    def env_id(self) -> str:
        """The benchmark id the agent was trained on."""
        return self.config.env_id

    def policy(self, calibration_probes: int = 0, exponent_biases: Sequence[float] = (0.0,)) -> AgentPolicy:
        """A new policy on the benchmark env's raw observation (SB3's ``predict``; its own per-row state).

        ``calibration_probes`` > 0: :class:`CalibratedAgentPolicy`, the agent's gain trimmed
        to each task by that many probe episodes at most for each of ``exponent_biases`` (its
        base's exponent offsets; the best run of them taken).
        """
        if calibration_probes:
            return CalibratedAgentPolicy(self, calibration_probes, exponent_biases)
        if tuple(exponent_biases) != (0.0,):
            raise NmGymError(f"exponent_biases {tuple(exponent_biases)!r} are a calibration's: give calibration_probes")
        return AgentPolicy(self)

    def actions(self, raw_observations: NDArray[np.float32]) -> NDArray[np.float32]:
        """The network's deterministic actions (n, n_actions) in [-1, 1] at raw observations (n, d): features, normalisation, network."""
        x = self.stats.normalize(self.features(raw_observations))
        actions, _ = self.network.predict(x, deterministic=True)
        return np.asarray(actions, dtype=np.float32).reshape(-1, self.config.n_actions)


def load_agent(name_or_path: str | Path) -> Agent:
    """Load an agent directory (or a shipped name, :func:`resolve_agent_dir`) without running anything from it.

    Raises:
        NmGymError: a missing or malformed file (named): the config (strict), the weights
            (plain tensors that fit the config's network), the statistics (plain arrays of
            the features' size).
    """
    folder = resolve_agent_dir(name_or_path)
    config = config_from_dict(read_json_file(folder / CONFIG_FILE, "config"), str(folder / CONFIG_FILE))
    if config.nm_power_p is None:
        raise NmGymError(
            f"{str(folder / CONFIG_FILE)!r}: a trained agent's config holds its base's p (nm_power_p is none)"
        )
    obs_space, action_space, features = agent_spaces(config)
    if not (folder / POLICY_FILE).is_file():
        extra = (
            " (model.zip is an SB3 archive, which this project does not load: it can hold pickled code)"
            if (folder / "model.zip").exists()
            else ""
        )
        raise NmGymError(f"agent file {str(folder / POLICY_FILE)!r} is missing{extra}")
    state = read_weights(folder / POLICY_FILE)
    network = build_policy(config, obs_space, action_space)
    try:
        network.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise NmGymError(
            f"{str(folder / POLICY_FILE)!r} does not fit the network of its config.json: {str(exc)[:300]}"
        ) from None
    if not (folder / STATS_FILE).is_file():
        raise NmGymError(f"agent file {str(folder / STATS_FILE)!r} is missing")
    stats = ObsStats.load(folder / STATS_FILE, features.n_features)
    return Agent(config, network, features, stats, folder)


class AgentPolicy:
    """An agent as an SB3-``predict`` policy on the benchmark env's raw observation.

    One observation (d,) or a batch (n, d); each row has its own residual state, reset
    where ``episode_start`` is True (``None``: a new batch size starts every row, the same
    size continues). Actions are the env's: (1,) or (n, 1) float32 in [-1, 1].
    """

    def __init__(self, agent: Agent) -> None:
        self.agent = agent
        self.law = ResidualLaw.from_config(agent.config)

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3's ``predict``: ``(actions, state)``; ``state`` is returned as given (the policy keeps its own).

        Raises:
            NmGymError: an observation of another shape than the benchmark's.
        """
        obs = np.asarray(observation, dtype=np.float32)
        single = obs.ndim == 1
        batch = obs.reshape(1, -1) if single else obs
        n_raw = self.agent.features.n_raw
        if batch.ndim != 2 or batch.shape[1] != n_raw:
            raise NmGymError(
                f"{self.agent.env_id} observations have {n_raw} fields: shape ({n_raw},) or (n, {n_raw}), got {obs.shape}"
            )
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.any() or batch.shape[0] != self.law.n_rows:
                self._start(batch, starts)
        elif batch.shape[0] != self.law.n_rows:
            self._start(batch, None)
        env_actions = self.law.act(batch, self.agent.actions(batch))
        return (env_actions[0] if single else env_actions), state

    def _start(self, batch: NDArray[np.float32], starts: NDArray[np.bool_] | None) -> None:
        """New episodes in the rows ``starts`` (``None``: every row) of ``batch``: the law starts them over."""
        self.law.reset(batch, starts)


# The fraction of the cap and of the joint speed limits a calibration probe aims at (the torque
# about quadratic in the path rate, the speeds linear; the agent's reaction to its own speed is
# what the next probe measures), and the most probes a task may take.
CALIBRATION_TARGET = 0.995
MAX_CALIBRATION_PROBES = 10
# The most exponent biases a calibration may try (each takes up to its probes).
MAX_EXPONENT_BIASES = 8


def check_exponent_biases(config: TrainConfig, biases: Sequence[float]) -> None:
    """Refuse exponent biases that are not 1 to :data:`MAX_EXPONENT_BIASES` distinct finite numbers keeping ``p + e + b`` in [0, 1) for the agent's base.

    Raises:
        NmGymError: naming the biases and the agent's ``p``.
    """
    p = config.nm_power_p
    ok = (
        p is not None
        and 1 <= len(biases) <= MAX_EXPONENT_BIASES
        and len(set(biases)) == len(biases)
        and all(
            isinstance(b, (int, float))
            and not isinstance(b, bool)
            and math.isfinite(b)
            and exponent_in_range(p + b, config.exponent_offset_min, config.exponent_offset_max)
            for b in biases
        )
    )
    if not ok:
        raise NmGymError(
            f"exponent biases must be 1 to {MAX_EXPONENT_BIASES} distinct numbers b keeping the base's exponent "
            f"p + e + b in [0, 1) (p = {p!r}, e in [{config.exponent_offset_min!r}, {config.exponent_offset_max!r}]), "
            f"got {tuple(biases)!r}"
        )


def torque_trim(ratios: NDArray[np.float64]) -> float:
    """The trim factor of a probe whose joints' torque limits over their peaks (times the target) are ``ratios`` (6,).

    ``min_j f(r_j)``, ``f(r) = sqrt(r)`` for ``r >= 1`` and ``r`` below. With gravity off the
    torque of a scripted rule is about quadratic in its gain, but a learned profile reacts to
    its own torque (it observes the running peak and the cap's margin), so its peak can move
    far less than the trim: on a workspace test task the square-root steps down went 0.917 ->
    0.912 -> 0.908 while the peak stayed at 0.5518, 0.5517, 0.5515 N m, over the 0.549 N m cap,
    for all four probes. Stepping down by the ratio itself reached under it; stepping up by its
    square root keeps the next probe at or under the target for any peak growing as ``t^a``,
    ``a`` in [1, 2], and either step does for the quadratic rule.
    """
    r = np.asarray(ratios, dtype=np.float64)
    return float(np.min(np.where(r >= 1.0, np.sqrt(r), r)))


class TrimmedAgentPolicy(AgentPolicy):
    """The agent with every episode's residual gain multiplied by a trim and its base's exponent offset by a bias.

    ``trim`` and ``exponent_bias`` (a calibration probe's), or each task's (:meth:`calibration_of`);
    the bias makes the base the power law at ``p + bias`` with the start's command
    (:meth:`~nm_gym.train.residual.ResidualLaw.set_exponent_bias`).
    """

    def __init__(self, agent: Agent, trim: float = 1.0, exponent_bias: float = 0.0) -> None:
        super().__init__(agent)
        self.trim_factor, self.exponent_bias = float(trim), float(exponent_bias)

    def calibration_of(self, observation: NDArray[np.float32]) -> tuple[float, float]:
        """The trim and the exponent bias of the episode whose first observation this is."""
        return self.trim_factor, self.exponent_bias

    def _start(self, batch: NDArray[np.float32], starts: NDArray[np.bool_] | None) -> None:
        super()._start(batch, starts)
        rows = np.arange(batch.shape[0]) if starts is None else np.flatnonzero(starts)
        for i in rows:
            trim, bias = self.calibration_of(batch[i])
            self.law.gain[i] *= trim
            if bias:
                self.law.set_exponent_bias(int(i), bias)


class CalibratedAgentPolicy(TrimmedAgentPolicy):
    """The agent with its base's gain trimmed per task, so that its run peaks just under the task's cap and speed limits, and its base's exponent chosen per task.

    The scripted rivals are calibrated per task by runs of the rule on it (NM-3's ``b``, the
    power law's ``p`` and ``k``); this does the same for the learned profile. Before the first episode
    of a task (the task its first observation states, as the residual's base reads it),
    probe episodes of the agent in the benchmark env pinned to that task (limits measured,
    not enforced) scale the trim ``t`` of the residual's gain, from ``t = 1`` (the agent as
    trained): ``t <- t min(torque_trim(target limit_tau / peak_tau), min_j target limit_w_j /
    peak_w_j)``, ``target`` :data:`CALIBRATION_TARGET` (:func:`torque_trim`: the square root of
    the worst joint's ratio up, the ratio itself down). The largest ``t`` whose probe kept
    every limit is used (the episode the policy then runs from the same start is that
    probe's); where none did, the smallest tried. With several ``exponent_biases`` (each
    an offset ``b`` of the base's exponent, :class:`TrimmedAgentPolicy`) the trim is probed so
    for each in turn, and the kept probe that travelled furthest gives the task's trim and
    bias (none kept: the first bias's smallest trim). Calibrations are cached per task and
    policy; each probe is one episode of the task, at most ``probes`` x the biases.

    Raises:
        NmGymError: ``probes`` not an integer in [1, :data:`MAX_CALIBRATION_PROBES`], or
            ``exponent_biases`` not 1 to :data:`MAX_EXPONENT_BIASES` distinct numbers that keep
            the base's exponent in [0, 1).
    """

    def __init__(self, agent: Agent, probes: int, exponent_biases: Sequence[float] = (0.0,)) -> None:
        if isinstance(probes, bool) or not isinstance(probes, int) or not 1 <= probes <= MAX_CALIBRATION_PROBES:
            raise NmGymError(f"calibration probes must be an integer in [1, {MAX_CALIBRATION_PROBES}], got {probes!r}")
        biases = tuple(exponent_biases)
        check_exponent_biases(agent.config, biases)
        super().__init__(agent)
        self.probes, self.exponent_biases = probes, tuple(float(b) for b in biases)
        self.trims: dict[str, float] = {}  # task key -> trim
        self.biases: dict[str, float] = {}  # task key -> exponent bias
        self.probe_episodes = 0
        self.task_of = task_reader(agent.config.env_id)  # the task an episode's first observation states

    def calibration_of(self, observation: NDArray[np.float32]) -> tuple[float, float]:
        """The trim and bias of the task ``observation`` (an episode's first) states: cached, else calibrated by probes."""
        task = self.task_of(observation)
        key = task.key()
        if key not in self.trims:
            runs = [(bias, *self._calibrate(task, bias)) for bias in self.exponent_biases]  # (bias, trim, distance)
            kept = [(b, t, d) for b, t, d in runs if d is not None]
            # The furthest kept run (the first of equals), else the first bias's smallest trim.
            bias, trim = max(kept, key=lambda run: run[2])[:2] if kept else runs[0][:2]
            self.trims[key], self.biases[key] = trim, bias
        return self.trims[key], self.biases[key]

    def _calibrate(self, task: Task, bias: float = 0.0) -> tuple[float, float | None]:
        """The trim of ``task`` at exponent bias ``bias`` by probes, and its kept probe's distance (m; None: no probe kept the limits)."""
        env_id = self.agent.config.env_id
        kwargs: dict[str, Any] = {"task": task.to_dict()} if env_id in FAMILY_IDS else {}
        env = make_benchmark_env(env_id, limit_mode="cost", **kwargs)
        # The task's base env (a family env's, or the one-task benchmark's own): its settings and its tracker's per-joint peaks.
        unwrapped: Any = env.unwrapped
        base: PA10CircleTrackingEnv = getattr(unwrapped, "base_env", unwrapped)
        try:
            params = base.params
            torque_limits, speed_limits = params.joint_torque_limits_nm, params.joint_speed_limits_rad_s
            trim, best, smallest, best_distance = 1.0, None, 1.0, None
            for _ in range(self.probes):
                probe = TrimmedAgentPolicy(self.agent, trim, bias)
                last: dict[str, Any] = {}
                episode = rollout(env, probe, seed=0, on_info=last.update)  # the last step's info: its limit flags
                self.probe_episodes += 1
                metrics = base.tracker.metrics
                tau = np.asarray(metrics.joint_peak_torques_nm, dtype=np.float64)
                speeds = np.asarray(metrics.joint_peak_speeds_rad_s, dtype=np.float64)
                kept = not any(bool(last.get(flag, False)) for flag in LIMIT_FLAGS)
                if kept and (best is None or trim > best):
                    best, best_distance = trim, float(episode.metrics.distance_m)
                smallest = min(smallest, trim)
                scale = np.inf
                if torque_limits is not None:
                    scale = min(scale, torque_trim(CALIBRATION_TARGET * torque_limits / np.maximum(tau, 1e-12)))
                if speed_limits is not None:
                    scale = min(scale, float(np.min(CALIBRATION_TARGET * speed_limits / np.maximum(speeds, 1e-12))))
                if not math.isfinite(scale):
                    break
                trim *= scale
            return (best, best_distance) if best is not None else (smallest, None)
        finally:
            env.close()
