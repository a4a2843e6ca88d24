"""Training loop shared by ``nm_gym.train.ppo``, ``nm_gym.train.sac`` and ``nm_gym.train.run``.

A run lives in ``<runs_dir>/<env>__<algo>__<seed>__<unix time>/`` (the env id with
``/`` replaced by ``-``)::

    config.json           the resolved TrainConfig (set-up caps included)
    model.zip             final model          vecnormalize.pkl       its VecNormalize stats
    best_model.zip        best eval return     best_vecnormalize.pkl  its stats
    best_safe_model.zip   farthest eval that kept every limit (+ best_safe_vecnormalize.pkl, best_safe.json)
    checkpoints/          model_<n>_steps.zip + model_vecnormalize_<n>_steps.pkl (+ SAC replay buffer)
    monitor/<i>.monitor.csv   training episodes with the episode metrics (Monitor info_keywords)
    eval/evaluations.npz  EvalCallback's log     eval/metrics.json  episode metrics per evaluation
    tb/                   TensorBoard logs     summary.json  wall time, steps, last evaluation
    lagrangian.json       constraint "lagrangian": multiplier and mean episode cost per rollout
"""

from __future__ import annotations

import functools
import json
import re
import time
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecNormalize
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

import nm_gym  # noqa: F401  # registers the env
from nm_gym.envs.circle_tracking import EPISODE_METRICS, LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.model import JOINT_SPEED_LIMITS_RAD_S
from nm_gym.params import EnvParams
from nm_gym.train.config import COST_CONSTRAINTS, TrainConfig, load_config, make_config
from nm_gym.train.random_search import FeasibleStepARS
from nm_gym.train.setups import cap_of, matched_torque_env_kwargs, setup_env_kwargs, tasks_base_kwargs
from nm_gym.train.wrappers import wrap_env

# "ars": sb3-contrib's ARS, with the optional feasibility-checked step (feasible_steps 0: ARS itself).
ALGOS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC, "ars": FeasibleStepARS}

# Episode figures and limit flags the Monitor records (and the callbacks log): env info keys.
INFO_KEYWORDS = (*EPISODE_METRICS, *LIMIT_FLAGS)

# The eval env's seed offset from the run's seed (training env i uses seed + i).
EVAL_SEED_OFFSET = 10_000


def run_dir_name(config: TrainConfig) -> str:
    """``<env>__<algo>__<seed>__<unix time>`` (CleanRL's run name), env id with ``/`` -> ``-``."""
    return f"{config.env_id.replace('/', '-')}__{config.algo}__{config.seed}__{int(time.time())}"


def _new_run_dir(config: TrainConfig) -> Path:
    base = Path(config.runs_dir) / (config.run_name or run_dir_name(config))
    path, i = base, 1
    while path.exists():  # two runs started in the same second
        path = base.with_name(f"{base.name}_{i}")
        i += 1
    path.mkdir(parents=True)
    return path


def resolve_config(config: TrainConfig) -> TrainConfig:
    """A copy of ``config`` whose ``env_kwargs`` are the set-up's, resolved (caps measured).

    ``"nm-residual"`` with ``nm_gain_rad_s_m3`` 0 also gets its gain: ``nm_gain_fraction``
    x NM-3's calibrated ``b`` in the resolved env kwargs (``nm_base="nm-p*"``: x NM-p*'s
    ``k``, and ``nm_power_p`` = ``p*``; ``"nm-p"``: x the ``k`` of NM-p at ``nm_power_p``
    calibrated to the cap; ``"search"``: x the ``k`` of the search's best schedule in
    ``nm_base_file``, with its ``p`` and phase terms). Set-up ``tasks``: the same on the
    study's task (CS-1's cap) in the family's base physics, for the record: each task's
    gain is set on reset.
    """
    env_kwargs = setup_env_kwargs(config.setup, config.env_kwargs)
    overrides: dict[str, Any] = {"env_kwargs": env_kwargs}
    if config.command_mode.startswith("nm-residual") and config.nm_gain_rad_s_m3 <= 0.0:
        from nm_gym.train.references import nm_case, nm_power_gain, nm_power_star

        # Set-up "tasks": the study's task in the family's base physics gives p* and the recorded gain; k per task at reset.
        capped = matched_torque_env_kwargs(tasks_base_kwargs(env_kwargs)) if config.setup == "tasks" else env_kwargs
        if config.nm_base == "search":
            from nm_gym.baselines.search import best_schedule

            k, p, a, b = best_schedule(config.nm_base_file)
            overrides.update(nm_gain_rad_s_m3=config.nm_gain_fraction * k, nm_power_p=p, nm_phase_cos=a, nm_phase_sin=b)
        elif config.nm_base == "nm-p":
            overrides["nm_gain_rad_s_m3"] = config.nm_gain_fraction * nm_power_gain(capped, config.nm_power_p)
        elif config.nm_base == "nm-p*":
            p, k, _ = nm_power_star(capped)
            overrides["nm_power_p"], overrides["nm_gain_rad_s_m3"] = p, config.nm_gain_fraction * k
        else:
            overrides["nm_gain_rad_s_m3"] = config.nm_gain_fraction * nm_case("NM-3", env_kwargs)[0]
    return make_config(config.algo, overrides, base=config)


def make_agent_env(config: TrainConfig, training: bool = False, safety_margin: float | None = None) -> gym.Env:
    """One env as the agent of ``config`` sees it: the (resolved) env kwargs and its action wrapper.

    Args:
        config: the run's (resolved) config.
        training: build the *training* env. With ``constraint="lagrangian"`` or ``"penalty"``
            that env runs without the torque termination, behind
            :class:`nm_gym.train.lagrangian.PeakTorqueCost` (cost against ``cost_cap_fraction``
            x the set-up's cap; its multiplier ``lagrangian_init``, updated by the callback,
            or the fixed ``cost_penalty``); evaluation envs (``training=False``) always keep
            the set-up's cap as a termination.
        safety_margin: put :class:`nm_gym.train.safety.LimitShield` (the one-step safety
            layer, keeping ``1 - safety_margin`` of the limits) between the env and the
            action wrapper; ``None``: no layer.
    """
    if config.command_mode.startswith("nm-residual") and config.nm_gain_rad_s_m3 <= 0.0:
        raise NmGymError("nm-residual needs a resolved nm_gain_rad_s_m3 (see resolve_config)")
    gain_of_task = None
    if config.setup == "tasks" and config.command_mode.startswith("nm-residual"):
        from nm_gym.train.references import task_base_gain

        gain_of_task = functools.partial(
            task_base_gain, p=config.nm_power_p, fraction=config.nm_gain_fraction, base_kwargs=tasks_base_kwargs(config.env_kwargs)
        )
    constrained = training and config.constraint in COST_CONSTRAINTS
    multiplier = config.lagrangian_init if config.constraint == "lagrangian" else config.cost_penalty
    if constrained and config.setup == "tasks":
        from nm_gym.train.lagrangian import PeakTorqueCost

        # The speed limits are charged against the same fraction as the cap: the env's cost_speed is relative to them.
        raw = EnvParams.from_kwargs(tasks_base_kwargs(config.env_kwargs)).joint_speed_limits  # "pa10", None, a number or 7
        speed_limits = None if raw is None else np.broadcast_to(JOINT_SPEED_LIMITS_RAD_S if raw == "pa10" else np.asarray(raw), (len(JOINT_SPEED_LIMITS_RAD_S),))
        fractional = None if speed_limits is None else [float(v) for v in config.cost_cap_fraction * speed_limits]
        base: gym.Env = PeakTorqueCost(
            gym.make(config.env_id, **{**config.env_kwargs, "limit_mode": "cost", "joint_speed_limits": fractional}),
            None,
            multiplier,
            cap_fraction=config.cost_cap_fraction,
        )
    elif constrained:
        from nm_gym.train.lagrangian import PeakTorqueCost

        cap = cap_of(config.setup, config.env_kwargs)
        if cap is None:
            raise NmGymError(f"constraint {config.constraint} needs a torque cap in env_kwargs, got {config.env_kwargs!r}")
        base = PeakTorqueCost(
            gym.make(config.env_id, **{**config.env_kwargs, "joint_torque_limits": None}),
            cap[1],
            multiplier,
            cap_fraction=config.cost_cap_fraction,
        )
    else:
        base = gym.make(config.env_id, **config.env_kwargs)
    if safety_margin is not None:
        from nm_gym.train.safety import LimitShield

        base = LimitShield(base, margin=safety_margin)
    return wrap_env(
        base,
        config.command_step_rad_s,
        config.drop_obs_fields,
        config.initial_command_rad_s,
        config.command_mode,
        nm_gain_rad_s_m3=config.nm_gain_rad_s_m3,
        log_gain_step=config.log_gain_step,
        log_gain_min=config.log_gain_min,
        log_gain_max=config.log_gain_max,
        log_gain_smoothing=config.log_gain_smoothing,
        observe_log_gain=config.observe_log_gain,
        nm_power_p=config.nm_power_p,
        gain_of_task=gain_of_task,
        nm_phase_cos=config.nm_phase_cos,
        nm_phase_sin=config.nm_phase_sin,
        obs_phase_harmonics=config.obs_phase_harmonics,
    )


class ShallowInfoDummyVecEnv(DummyVecEnv):
    """SB3's :class:`~stable_baselines3.common.vec_env.DummyVecEnv` that copies the list of infos, not the infos.

    ``DummyVecEnv.step_wait`` returns ``deepcopy`` of its info buffer so that a caller's
    changes cannot reach the next step's infos; every env of this package returns a new
    info dict on every step (and its wrappers write only into that dict), so a copy of the
    list is enough. Observations, rewards and dones are unchanged (the same step, bit for
    bit); ``python -m nm_gym.train.throughput --algo ars`` times the vec env's share of a
    step with SB3's class and with this one.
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
    """SB3's :class:`~stable_baselines3.common.vec_env.VecNormalize` that keeps return statistics only when it scales rewards.

    With ``norm_reward`` false SB3 still updates the discounted-return statistics
    (``ret_rms``) on every training step though nothing reads them; here they stay at
    their initial values. Observations and their statistics are unchanged.
    """

    def _update_reward(self, reward: np.ndarray) -> None:
        if self.norm_reward:
            super()._update_reward(reward)


def make_env_fn(config: TrainConfig, monitor_file: str | None, training: bool = False) -> Callable[[], gym.Env]:
    """A thunk that builds one Monitor-wrapped env (episode metrics as ``info_keywords``).

    ``training``: see :func:`make_agent_env`; a constrained training env's Monitor also
    records ``episode_cost``.
    """
    keywords = (*INFO_KEYWORDS, "episode_cost") if training and config.constraint in COST_CONSTRAINTS else INFO_KEYWORDS

    def _init() -> gym.Env:
        return Monitor(make_agent_env(config, training), filename=monitor_file, info_keywords=keywords)

    return _init


def make_vec_env(config: TrainConfig, n_envs: int, monitor_dir: Path | None, prefix: str = "", training: bool = False) -> VecEnv:
    """``n_envs`` Monitor-wrapped envs with the config's (resolved) env kwargs, not yet normalised."""
    if monitor_dir is not None:
        monitor_dir.mkdir(parents=True, exist_ok=True)
    fns = [
        make_env_fn(config, None if monitor_dir is None else str(monitor_dir / f"{prefix}{i}"), training)
        for i in range(n_envs)
    ]
    if config.vec_env == "subproc" and n_envs > 1:
        return SubprocVecEnv(fns)
    return ShallowInfoDummyVecEnv(fns)


def normalize(venv: VecEnv, config: TrainConfig, training: bool, cls: type[VecNormalize] | None = None) -> VecNormalize:
    """Wrap ``venv`` in :class:`RunVecNormalize` (the eval env: frozen stats, raw rewards); ``cls``: another VecNormalize class."""
    return (cls or RunVecNormalize)(
        venv,
        training=training,
        norm_obs=config.norm_obs,
        norm_reward=config.norm_reward and training,
        clip_obs=config.clip_obs,
        clip_reward=config.clip_reward,
        gamma=config.gamma,
    )


class SaveVecNormalizeCallback(BaseCallback):
    """Save the training VecNormalize stats to ``path`` (as ``callback_on_new_best``)."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path

    def _on_step(self) -> bool:
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None:
            vec_normalize.save(str(self.path))
        return True


class MetricsEvalCallback(EvalCallback):
    """EvalCallback that also logs the episode metrics (``eval/distance_m`` ...) and saves them.

    The metrics come from the Monitor's episode info of each eval episode and go to the
    logger (TensorBoard) and to ``metrics_path`` (JSON list, one entry per evaluation).
    """

    def __init__(self, *args: Any, metrics_path: Path | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.metrics_path = metrics_path
        self.evaluations_metrics: list[dict[str, Any]] = []
        self._episodes: list[dict[str, Any]] = []
        self.best_safe_distance_m = -np.inf

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        info = locals_["info"]
        if locals_["done"] and "episode" in info:
            episode = info["episode"]
            self._episodes.append({k: float(episode[k]) for k in INFO_KEYWORDS if k in episode})
            for key in EPISODE_METRICS:
                if key in episode:
                    self.logger.record_mean(f"eval/{key}", float(episode[key]))

    def _on_step(self) -> bool:
        self._episodes = []
        result = super()._on_step()
        if self._episodes:
            entry = {"timesteps": int(self.num_timesteps), "episodes": self._episodes}
            self.evaluations_metrics.append(entry)
            if self.metrics_path is not None:
                self.metrics_path.write_text(json.dumps(self.evaluations_metrics, indent=1) + "\n")
            self._maybe_save_safe()
        return result

    def _maybe_save_safe(self) -> None:
        """Keep the farthest evaluation in which no episode hit a limit (``best_safe_model.zip``).

        The best *reward* can belong to an episode cut by the cap when the penalty is
        small; the shipped agent must keep the cap, so it is chosen by this criterion.
        """
        if self.best_model_save_path is None or any(any(ep.get(f, 0.0) for f in LIMIT_FLAGS) for ep in self._episodes):
            return
        distance = float(np.mean([ep["distance_m"] for ep in self._episodes]))
        if distance <= self.best_safe_distance_m:
            return
        self.best_safe_distance_m = distance
        folder = Path(self.best_model_save_path)
        self.model.save(str(folder / "best_safe_model.zip"))
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None:
            vec_normalize.save(str(folder / "best_safe_vecnormalize.pkl"))
        (folder / "best_safe.json").write_text(json.dumps({"timesteps": int(self.num_timesteps), "episodes": self._episodes}, indent=1) + "\n")


class EpisodeMetricsCallback(BaseCallback):
    """Log the training episodes' metrics (``rollout/ep_distance_m`` ...) to the logger."""

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", ()):
            episode = info.get("episode")
            if episode is None:
                continue
            for key in EPISODE_METRICS:
                if key in episode:
                    self.logger.record_mean(f"rollout/ep_{key}", float(episode[key]))
            self.logger.record_mean("rollout/ep_limit_hit", float(any(episode.get(f, False) for f in LIMIT_FLAGS)))
        return True


@dataclass
class RunResult:
    """What a finished run reports.

    Attributes:
        run_dir: the run directory.
        model: the trained model (its env is the training VecNormalize).
        wall_time_s: wall time of ``learn`` (Seconds).
        timesteps: env steps the model has seen (including a checkpoint's).
        steps_per_s: env steps per second of wall time in this run.
        last_eval: metrics of the last evaluation episode (empty if none ran).
    """

    run_dir: Path
    model: BaseAlgorithm
    wall_time_s: float
    timesteps: int
    steps_per_s: float
    last_eval: dict[str, Any]


def _callbacks(config: TrainConfig, run_dir: Path, eval_env: VecEnv | None) -> tuple[list[BaseCallback], MetricsEvalCallback | None]:
    callbacks: list[BaseCallback] = [EpisodeMetricsCallback()]
    if config.constraint == "lagrangian":
        from nm_gym.train.lagrangian import LagrangeMultiplier, LagrangianCallback

        multiplier = LagrangeMultiplier(config.lagrangian_init, config.lagrangian_lr, config.cost_limit, config.lagrangian_max)
        deterministic_cost = None
        if config.lagrangian_source == "deterministic":
            from nm_gym.train.lagrangian import deterministic_episode_cost

            # The deterministic episode runs in an env like a training env (cost, no termination at the cap).
            deterministic_cost = functools.partial(deterministic_episode_cost, env=make_agent_env(config, training=True))
        callbacks.append(LagrangianCallback(multiplier, run_dir / "lagrangian.json", deterministic_cost))
    if config.checkpoint_freq > 0:
        callbacks.append(
            CheckpointCallback(
                save_freq=max(config.checkpoint_freq // config.n_envs, 1),
                save_path=str(run_dir / "checkpoints"),
                name_prefix="model",
                save_vecnormalize=True,
                save_replay_buffer=bool(getattr(config, "save_replay_buffer", False)),
            )
        )
    eval_cb = None
    if eval_env is not None:
        (run_dir / "eval").mkdir(exist_ok=True)
        eval_cb = MetricsEvalCallback(
            eval_env,
            callback_on_new_best=SaveVecNormalizeCallback(run_dir / "best_vecnormalize.pkl"),
            n_eval_episodes=config.n_eval_episodes,
            eval_freq=max(config.eval_freq // config.n_envs, 1),
            log_path=str(run_dir / "eval"),
            best_model_save_path=str(run_dir),
            deterministic=True,
            verbose=config.verbose,
            metrics_path=run_dir / "eval" / "metrics.json",
        )
        callbacks.append(eval_cb)
    return callbacks, eval_cb


def _learn(
    config: TrainConfig,
    run_dir: Path,
    model: BaseAlgorithm,
    venv: VecNormalize,
    reset_num_timesteps: bool,
) -> RunResult:
    eval_env = None
    if config.eval_freq > 0:
        eval_env = normalize(make_vec_env(config, 1, run_dir / "eval", prefix="monitor_"), config, training=False)
        eval_env.seed(config.seed + EVAL_SEED_OFFSET)
    callbacks, eval_cb = _callbacks(config, run_dir, eval_env)
    remaining = config.total_timesteps - (0 if reset_num_timesteps else model.num_timesteps)
    start_steps = 0 if reset_num_timesteps else model.num_timesteps
    t0 = time.perf_counter()
    if remaining > 0:
        model.learn(
            total_timesteps=remaining,
            callback=CallbackList(callbacks),
            progress_bar=config.progress_bar,
            reset_num_timesteps=reset_num_timesteps,
            tb_log_name=config.algo,
        )
    wall_time_s = time.perf_counter() - t0
    model.save(str(run_dir / "model.zip"))
    venv.save(str(run_dir / "vecnormalize.pkl"))
    last_eval: dict[str, Any] = {}
    if eval_cb is not None and eval_cb.evaluations_metrics:
        last_eval = eval_cb.evaluations_metrics[-1]["episodes"][-1]
    steps = int(model.num_timesteps)
    result = RunResult(run_dir, model, wall_time_s, steps, (steps - start_steps) / max(wall_time_s, 1e-9), last_eval)
    summary = {
        "wall_time_s": wall_time_s,
        "timesteps": steps,
        "timesteps_this_run": steps - start_steps,
        "steps_per_s": result.steps_per_s,
        "last_eval": last_eval,
        "best_mean_reward": None if eval_cb is None else float(eval_cb.best_mean_reward),
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    venv.close()
    if eval_env is not None:
        eval_env.close()
    print(
        f"run {run_dir}: {steps - start_steps} steps in {wall_time_s:.1f} s wall time "
        f"({result.steps_per_s:.0f} steps/s; model at {steps} steps)"
    )
    if last_eval:
        print("last evaluation: " + ", ".join(f"{k}={v:.4g}" for k, v in last_eval.items()))
    return result


def train(config: TrainConfig) -> RunResult:
    """Train a new model as ``config`` says; returns when done (files in the run dir).

    Args:
        config: the run's settings (its set-up's env kwargs are resolved here).

    Returns:
        The run's directory, model and timings.
    """
    config.validate()
    config = resolve_config(config)
    run_dir = _new_run_dir(config)
    config.save(run_dir / "config.json")
    torch.set_num_threads(config.torch_threads)
    set_random_seed(config.seed)
    venv = normalize(make_vec_env(config, config.n_envs, run_dir / "monitor", training=True), config, training=True)
    algo_cls = ALGOS[config.algo]
    model = algo_cls(
        config.policy_name(),
        venv,
        policy_kwargs=config.policy_kwargs(),
        seed=config.seed,
        device=config.device,
        verbose=config.verbose,
        tensorboard_log=str(run_dir / "tb") if config.tensorboard else None,
        **config.algo_kwargs(),
    )
    return _learn(config, run_dir, model, venv, reset_num_timesteps=True)


_CHECKPOINT_RE = re.compile(r"^(?P<prefix>.+)_(?P<steps>\d+)_steps\.zip$")


def checkpoint_files(checkpoint: str | Path) -> tuple[Path, Path, Path | None, Path]:
    """``(model zip, vecnormalize pkl, replay buffer pkl or None, config.json)`` of a checkpoint.

    Accepts a CheckpointCallback file (``checkpoints/model_<n>_steps.zip``), a run's
    ``model.zip`` or ``best_model.zip``, or a shipped agent's ``model.zip``.

    Raises:
        NmGymError: a file is missing.
    """
    zip_path = Path(checkpoint)
    if not zip_path.is_file():
        raise NmGymError(f"checkpoint {str(checkpoint)!r} does not exist")
    folder = zip_path.parent
    match = _CHECKPOINT_RE.match(zip_path.name)
    replay: Path | None = None
    if match:
        prefix, steps = match["prefix"], match["steps"]
        vecnorm = folder / f"{prefix}_vecnormalize_{steps}_steps.pkl"
        replay = folder / f"{prefix}_replay_buffer_{steps}_steps.pkl"
    elif zip_path.name in ("best_model.zip", "best_safe_model.zip"):
        vecnorm = folder / zip_path.name.replace("model.zip", "vecnormalize.pkl")
    else:
        vecnorm = folder / "vecnormalize.pkl"
    if not vecnorm.is_file():
        raise NmGymError(f"no VecNormalize stats next to {str(zip_path)!r} (looked for {vecnorm.name})")
    config_path = next((p for p in (folder / "config.json", folder.parent / "config.json") if p.is_file()), None)
    if config_path is None:
        raise NmGymError(f"no config.json in {str(folder)!r} or its parent")
    return zip_path, vecnorm, (replay if replay is not None and replay.is_file() else None), config_path


def checkpoint_data(checkpoint: str | Path) -> dict[str, Any]:
    """The JSON ``data`` entry of an SB3 model zip (step count, hyperparameters), without loading it.

    Raises:
        NmGymError: the file is not an SB3 model zip.
    """
    try:
        with zipfile.ZipFile(checkpoint) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise NmGymError(f"{str(checkpoint)!r} is not a Stable-Baselines3 model zip: {exc}") from exc
    if not isinstance(data, dict) or "num_timesteps" not in data:
        raise NmGymError(f"{str(checkpoint)!r} is not a Stable-Baselines3 model zip (no num_timesteps)")
    return data


def checkpoint_algo(data: dict[str, Any]) -> str | None:
    """``"ppo"`` / ``"sac"`` / ``"ars"`` from a model zip's :func:`checkpoint_data` (their own hyperparameters), else ``None``."""
    if "n_epochs" in data and "gae_lambda" in data:
        return "ppo"
    if "learning_starts" in data and "tau" in data:
        return "sac"
    if "n_delta" in data and "delta_std_schedule" in data:
        return "ars"
    return None


def resume(checkpoint: str | Path, overrides: dict[str, Any] | None = None, algo: str | None = None) -> RunResult:
    """Continue training from a checkpoint in a new run directory.

    The saved config (with ``overrides`` applied, e.g. a larger ``total_timesteps``)
    is used; the model, its VecNormalize stats and (SAC) replay buffer are loaded, and
    the step count carries on, so ``total_timesteps`` counts the checkpoint's steps.
    Everything is checked before the run directory is created.

    Args:
        checkpoint: see :func:`checkpoint_files`.
        overrides: config fields to change (``env_kwargs``, ``setup``, ``env_id`` and ``algo`` cannot).
        algo: the algorithm the caller means to train (``None``: the checkpoint's).

    Raises:
        NmGymError: missing files, an override that would change the task, a checkpoint
            of another algorithm than ``algo``, or ``total_timesteps`` not above the
            checkpoint's step count.
    """
    zip_path, vecnorm_path, replay_path, config_path = checkpoint_files(checkpoint)
    saved = load_config(config_path)
    data = checkpoint_data(zip_path)
    model_algo = checkpoint_algo(data) or saved.algo
    if model_algo != saved.algo:
        raise NmGymError(f"checkpoint {str(zip_path)!r} holds a {model_algo} model but its config.json says algo {saved.algo!r}")
    if algo is not None and algo != saved.algo:
        raise NmGymError(f"cannot resume {algo} from {str(zip_path)!r}: it is a {saved.algo} checkpoint")
    overrides = dict(overrides or {})
    for name in ("algo", "env_kwargs", "setup", "env_id"):
        if name in overrides and overrides[name] != getattr(saved, name):
            raise NmGymError(f"cannot change {name} when resuming ({getattr(saved, name)!r} -> {overrides[name]!r})")
    overrides["resume_from"] = str(zip_path)
    overrides.setdefault("run_name", "")
    config = make_config(saved.algo, overrides, base=saved)
    steps = int(data["num_timesteps"])
    if steps >= config.total_timesteps:
        raise NmGymError(
            f"total_timesteps ({config.total_timesteps}) must exceed the {steps} steps of checkpoint "
            f"{str(zip_path)!r} (it counts them); give a larger --total-timesteps"
        )
    run_dir = _new_run_dir(config)
    config.save(run_dir / "config.json")
    torch.set_num_threads(config.torch_threads)
    set_random_seed(config.seed)
    venv = VecNormalize.load(str(vecnorm_path), make_vec_env(config, config.n_envs, run_dir / "monitor", training=True))
    venv.training, venv.norm_reward = True, config.norm_reward
    model = ALGOS[config.algo].load(
        str(zip_path),
        env=venv,
        device=config.device,
        tensorboard_log=str(run_dir / "tb") if config.tensorboard else None,
        verbose=config.verbose,
    )
    model.set_random_seed(config.seed + int(model.num_timesteps))  # fresh noise, reproducible
    if replay_path is not None and hasattr(model, "load_replay_buffer"):
        model.load_replay_buffer(str(replay_path))
    return _learn(config, run_dir, model, venv, reset_num_timesteps=False)


def run_cli(algo: str | None, argv: list[str] | None = None) -> int:
    """``python -m nm_gym.train.ppo|sac|ars|run``: :func:`main`; a bad option exits 2 with its message.

    Returns:
        0 when the run finished.
    """
    import sys

    try:
        main(algo, argv)
    except NmGymError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return 0


def main(algo: str | None, argv: list[str] | None = None) -> RunResult:
    """Command-line entry: parse ``argv`` into a config of ``algo`` and train or resume.

    Args:
        algo: ``"ppo"`` / ``"sac"``, or ``None`` to read ``--algo`` from ``argv``.
        argv: arguments (``None``: ``sys.argv[1:]``).
    """
    import argparse
    import sys

    from nm_gym.train.config import parse_overrides

    args = list(sys.argv[1:] if argv is None else argv)
    if algo is None:
        pre = argparse.ArgumentParser(add_help=False)
        pre.add_argument("--algo", choices=sorted(ALGOS), default=None)
        known, args = pre.parse_known_args(args)
        if known.algo is None:
            if "--resume" in args:
                # the checkpoint's config names the algorithm
                path = args[args.index("--resume") + 1]
                known.algo = load_config(checkpoint_files(path)[3]).algo
            elif "-h" in args or "--help" in args:
                print("usage: python -m nm_gym.train.run --algo ppo|sac|ars [options]  (--algo ppo --help lists the options)")
                raise SystemExit(0)
            else:
                pre.error("--algo ppo|sac|ars is required")
        algo = known.algo
    overrides, resume_path = parse_overrides(algo, args)
    if resume_path is not None:
        return resume(resume_path, overrides, algo)
    return train(make_config(algo, overrides))

