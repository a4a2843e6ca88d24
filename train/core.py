"""Training: ``nm-gym train --algo ppo|sac|ars [--option value ...]`` and ``nm-gym train --resume CHECKPOINT``.

The one way to start training. The options are the fields of the algorithm's config
(:mod:`nm_gym.train.config`, ``nm-gym train --algo ars --help`` lists them with their
help); the defaults are the shipped recipes. Everything is validated before the run
directory is created, and a failure while the run is set up removes it again.

A run lives in ``RUNS_DIR/RUN_NAME/``::

    config.json                  the resolved config (the base's numbers and the training envs' path written in)
    policy.pt, obs_stats.npz     the final model, an agent (nm_gym.train.agent)
    learner.pt, learner.json     the final learner state (optimisers, step count, multiplier, ...)
    checkpoints/STEPS/           the same five files at a rollout boundary (every checkpoint_freq steps)
    monitor/I.monitor.csv        the training episodes of env I (episode metrics, limit flags, episode cost)
    lagrangian.json              constraint lagrangian: the multiplier and the mean episode cost per rollout
    summary.json                 wall time, steps, steps/s
    tb/                          TensorBoard logs (--tensorboard true)

A checkpoint holds the whole learner state, none of it pickled: the policy's and the
optimisers' state dicts (``torch.load(weights_only=True)``), the observation and return
statistics (``.npz``), the step and update counts and the Lagrange multiplier (JSON),
SAC's replay buffer (``.npz``). ``--resume`` rebuilds the model from the checkpoint's config
and loads that state into it, in a new run directory; the step count carries on, so
``--total-timesteps`` is the total including the checkpoint's steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import VecNormalize

from nm_gym import missing_modules
from nm_gym.envs.circle_tracking import EPISODE_METRICS, LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.outputs import atomic_write_text, check_output_dir
from nm_gym.train.agent import (
    AGENT_FILES,
    CONFIG_FILE,
    POLICY_FILE,
    STATS_FILE,
    ObsStats,
    agent_spaces,
    policy_spec,
    read_weights,
    save_agent,
)
from nm_gym.train.ars import FeasibleStepARS
from nm_gym.train.config import (
    CONFIG_CLASSES,
    ARSConfig,
    PPOConfig,
    SACConfig,
    TrainConfig,
    add_config_options,
    config_from_dict,
    config_from_namespace,
    load_config,
    read_json_file,
)
from nm_gym.train.envs import make_vec_env, normalize, resolve_vec_env
from nm_gym.train.lagrangian import LagrangeMultiplier, LagrangianCallback
from nm_gym.train.residual import resolve_base

LEARNER_WEIGHTS, LEARNER_FILE, REPLAY_FILE = "learner.pt", "learner.json", "replay_buffer.npz"
CHECKPOINTS_DIR = "checkpoints"
LEARNER_FORMAT = 1
# What --resume may change: bookkeeping, never the task or the recipe.
RESUMABLE_FIELDS: tuple[str, ...] = (
    "total_timesteps",
    "runs_dir",
    "run_name",
    "checkpoint_freq",
    "accelerator",
    "device",
    "torch_threads",
    "tensorboard",
    "progress_bar",
    "verbose",
)
# SAC's replay buffer arrays (stable_baselines3.common.buffers.ReplayBuffer).
_REPLAY_ARRAYS: tuple[str, ...] = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def run_dir_name(config: TrainConfig) -> str:
    """``BENCHMARK__ALGO__SEED__UNIXTIME`` (CleanRL's run name), the id's ``/`` as ``-``."""
    return f"{config.env_id.replace('/', '-')}__{config.algo}__{config.seed}__{int(time.time())}"


def new_run_dir(config: TrainConfig) -> Path:
    """Create the run's directory: ``runs_dir/run_name`` (refused if it exists), or a generated name (a suffix if taken).

    Raises:
        NmGymError: a named run directory that exists, or a runs folder that cannot be written.
    """
    check_output_dir("runs_dir", config.runs_dir)
    root = Path(config.runs_dir)
    if config.run_name:
        path = root / config.run_name
        if path.exists():
            raise NmGymError(f"run directory {str(path)!r} exists; choose another --run-name")
    else:
        base = root / run_dir_name(config)
        path, i = base, 1
        while path.exists():  # two runs started in the same second
            path, i = base.with_name(f"{base.name}_{i}"), i + 1
    path.mkdir(parents=True)
    return path


def build_model(config: TrainConfig, venv: VecNormalize, run_dir: Path | None) -> BaseAlgorithm:
    """The config's learner on ``venv``, as the shipped recipes build it."""
    name, policy_kwargs = policy_spec(config)
    common: dict[str, Any] = {
        "policy_kwargs": policy_kwargs,
        "seed": config.seed,
        "device": config.device,
        "verbose": config.verbose,
        "tensorboard_log": str(run_dir / "tb") if config.tensorboard and run_dir is not None else None,
    }
    if isinstance(config, PPOConfig):
        return PPO(
            name, venv, learning_rate=config.learning_rate, n_steps=config.n_steps, batch_size=config.batch_size,
            n_epochs=config.n_epochs, gamma=config.gamma, gae_lambda=config.gae_lambda, clip_range=config.clip_range,
            ent_coef=config.ent_coef, vf_coef=config.vf_coef, max_grad_norm=config.max_grad_norm, **common,
        )  # fmt: skip
    if isinstance(config, SACConfig):
        return SAC(
            name, venv, learning_rate=config.learning_rate, buffer_size=config.buffer_size, learning_starts=config.learning_starts,
            batch_size=config.batch_size, tau=config.tau, gamma=config.gamma, train_freq=config.train_freq,
            gradient_steps=config.gradient_steps, **common,
        )  # fmt: skip
    if isinstance(config, ARSConfig):
        return FeasibleStepARS(
            name, venv, n_delta=config.n_delta, n_top=config.n_top, delta_std=config.delta_std, learning_rate=config.learning_rate,
            zero_policy=True, feasible_steps=config.feasible_steps, common_tasks=config.common_tasks, **common,
        )  # fmt: skip
    raise NmGymError(f"no learner for a {type(config).__name__}")


# -- the learner state -------------------------------------------------------------------------------
def save_state(
    directory: Path, model: BaseAlgorithm, config: TrainConfig, lagrangian: LagrangianCallback | None
) -> None:
    """Write an agent and the learner state of ``model`` into ``directory`` (existing): everything ``--resume`` needs."""
    venv = model.get_vec_normalize_env()
    if venv is None:
        raise NmGymError("the model has no VecNormalize: its observation statistics cannot be saved")
    if not isinstance(venv.obs_rms, RunningMeanStd):
        raise NmGymError("the training env's observation statistics are not one array's")
    save_agent(directory, config, model.policy, ObsStats.of(venv.obs_rms, venv.clip_obs, venv.epsilon))
    names, variables = model._get_torch_save_params()
    params = model.get_parameters()
    weights = {
        "optimizers": {name: params[name] for name in names if name != "policy"},
        "variables": {name: getattr(model, name).detach().cpu().clone() for name in variables},
    }
    torch.save(weights, directory / LEARNER_WEIGHTS)
    if isinstance(model, SAC) and model.replay_buffer is not None:
        buffer = model.replay_buffer
        with (directory / REPLAY_FILE).open("wb") as f:
            np.savez(
                f,
                pos=np.int64(buffer.pos),
                full=np.bool_(buffer.full),
                **{k: getattr(buffer, k) for k in _REPLAY_ARRAYS if getattr(buffer, k, None) is not None},
            )
    ret = venv.ret_rms
    learner = {
        "format": LEARNER_FORMAT,
        "algo": config.algo,
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(getattr(model, "_n_updates", 0)),
        "return_stats": {
            "mean": float(np.asarray(ret.mean)),
            "var": float(np.asarray(ret.var)),
            "count": float(ret.count),
        },
        "multiplier": None if lagrangian is None else lagrangian.multiplier.state(),
        "lagrangian_log": [] if lagrangian is None else lagrangian.entries,
    }
    atomic_write_text(directory / LEARNER_FILE, json.dumps(learner) + "\n")  # written last: the state is complete


def save_checkpoint(
    root: Path, model: BaseAlgorithm, config: TrainConfig, lagrangian: LagrangianCallback | None
) -> Path:
    """``root/STEPS/``: the state, built in a temporary directory and renamed (a kill leaves no half checkpoint)."""
    root.mkdir(parents=True, exist_ok=True)
    final = root / str(int(model.num_timesteps))
    tmp = root / f".{final.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        save_state(tmp, model, config, lagrangian)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


@dataclass(frozen=True)
class LearnerState:
    """A checkpoint read for ``--resume``: its files checked, nothing run from them."""

    config: TrainConfig
    policy: dict[str, Any]
    optimizers: dict[str, Any]
    variables: dict[str, Any]
    obs_stats: ObsStats
    learner: dict[str, Any]
    replay: dict[str, np.ndarray] | None
    path: Path


def read_state(path: str | Path) -> LearnerState:
    """Read a checkpoint (or a finished run) for ``--resume``, each file checked.

    Raises:
        NmGymError: a missing or malformed file, naming it.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise NmGymError(
            f"--resume needs a checkpoint directory (RUN/checkpoints/STEPS or a finished RUN), got {str(folder)!r}"
        )
    for name in (*AGENT_FILES, LEARNER_WEIGHTS, LEARNER_FILE):
        if not (folder / name).is_file():
            extra = (
                " (an SB3 .zip is not loaded: it can hold pickled code)"
                if str(folder).endswith(".zip") or (folder / "model.zip").exists()
                else ""
            )
            raise NmGymError(f"checkpoint file {str(folder / name)!r} is missing{extra}")
    config = load_config(folder / CONFIG_FILE)
    learner = read_json_file(folder / LEARNER_FILE, "learner state")
    where = str(folder / LEARNER_FILE)
    if not isinstance(learner, dict) or learner.get("format") != LEARNER_FORMAT or learner.get("algo") != config.algo:
        raise NmGymError(f"{where} is not a learner state of format {LEARNER_FORMAT} for algo {config.algo!r}")
    steps = learner.get("num_timesteps")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise NmGymError(f"{where}: num_timesteps must be an integer >= 0, got {steps!r}")
    stats = learner.get("return_stats")
    if not (
        isinstance(stats, dict)
        and all(isinstance(stats.get(k), (int, float)) and np.isfinite(stats[k]) for k in ("mean", "var", "count"))
    ):
        raise NmGymError(f"{where}: return_stats must hold finite mean, var and count, got {stats!r}"[:300])
    policy = read_weights(folder / POLICY_FILE)
    weights = read_weights(folder / LEARNER_WEIGHTS)
    if set(weights) != {"optimizers", "variables"} or not all(isinstance(weights[k], dict) for k in weights):
        raise NmGymError(f"{str(folder / LEARNER_WEIGHTS)!r} must hold {{'optimizers': {{...}}, 'variables': {{...}}}}")
    obs_stats = ObsStats.load(folder / STATS_FILE, agent_spaces(config)[2].n_features)
    replay = None
    if config.algo == "sac":
        replay = _read_replay(folder / REPLAY_FILE)
    return LearnerState(config, policy, weights["optimizers"], weights["variables"], obs_stats, learner, replay, folder)


def _read_replay(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise NmGymError(f"checkpoint file {str(path)!r} is missing (SAC's replay buffer)")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, EOFError) as exc:
        raise NmGymError(
            f"{str(path)!r} is not a replay buffer of plain arrays: {type(exc).__name__}: {str(exc)[:200]}"
        ) from None


def restore(model: BaseAlgorithm, venv: VecNormalize, state: LearnerState) -> None:
    """Load a checkpoint's learner state into a model built from its config (and its VecNormalize).

    Raises:
        NmGymError: a state that does not fit the model, naming the checkpoint.
    """
    where = str(state.path)
    try:
        params: dict[str, Any] = {"policy": state.policy, **state.optimizers}
        model.set_parameters(params, exact_match=True, device="cpu")
        for name, value in state.variables.items():
            if name not in model._get_torch_save_params()[1] or not isinstance(value, torch.Tensor):
                raise NmGymError(f"{where}: unknown learner variable {name!r}")
            getattr(model, name).data.copy_(value)
    except (RuntimeError, ValueError, KeyError, TypeError) as exc:
        raise NmGymError(f"{where}: the saved state does not fit the model of its config: {str(exc)[:300]}") from None
    model.num_timesteps = int(state.learner["num_timesteps"])
    model._n_updates = int(state.learner.get("n_updates", 0))  # type: ignore[attr-defined]
    if isinstance(model, FeasibleStepARS):
        model.weights = torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach().clone()  # type: ignore[assignment]
    obs_rms = venv.obs_rms
    if not isinstance(obs_rms, RunningMeanStd):
        raise NmGymError(f"{where}: the training env's observation statistics are not one array's")
    obs_rms.mean, obs_rms.var, obs_rms.count = (
        state.obs_stats.mean.copy(),
        state.obs_stats.var.copy(),
        state.obs_stats.count,
    )
    ret = state.learner["return_stats"]
    venv.ret_rms.mean, venv.ret_rms.var, venv.ret_rms.count = (
        np.array(float(ret["mean"])),
        np.array(float(ret["var"])),
        float(ret["count"]),
    )
    if isinstance(model, SAC) and state.replay is not None and model.replay_buffer is not None:
        buffer = model.replay_buffer
        for key in _REPLAY_ARRAYS:
            old = getattr(buffer, key, None)
            if old is None:
                continue
            new = state.replay.get(key)
            if new is None or new.shape != old.shape or new.dtype != old.dtype:
                raise NmGymError(f"{where}: replay buffer {key} must be {old.dtype} {old.shape}")
            setattr(buffer, key, new.copy())
        buffer.pos, buffer.full = int(state.replay["pos"]), bool(state.replay["full"])


# -- callbacks -----------------------------------------------------------------------------------------
class EpisodeMetricsCallback(BaseCallback):
    """Log the training episodes' metrics (``rollout/ep_distance_m`` ...) and limit hits to the logger."""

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


class CheckpointCallback(BaseCallback):
    """Save the learner state at the first rollout (ARS: update) boundary past each multiple of ``freq`` env steps.

    At a rollout's start the previous update is complete (PPO's gradient steps, ARS's
    step and its feasibility check, the multiplier's dual step): the state is consistent.
    """

    def __init__(
        self, root: Path, config: TrainConfig, freq: int, lagrangian: LagrangianCallback | None, start_steps: int = 0
    ) -> None:
        super().__init__()
        self.root, self.config, self.freq, self.lagrangian = root, config, freq, lagrangian
        self.next_steps = (start_steps // freq + 1) * freq

    def _on_rollout_start(self) -> None:
        if self.num_timesteps >= self.next_steps:
            save_checkpoint(self.root, self.model, self.config, self.lagrangian)
            self.next_steps = (self.num_timesteps // self.freq + 1) * self.freq

    def _on_step(self) -> bool:
        return True


@dataclass
class RunResult:
    """A finished run: its directory, model, wall time of ``learn`` (Seconds), steps and steps per second."""

    run_dir: Path
    model: BaseAlgorithm
    wall_time_s: float
    timesteps: int
    steps_per_s: float


def _learn(
    config: TrainConfig,
    run_dir: Path,
    model: BaseAlgorithm,
    lagrangian: LagrangianCallback | None,
    resumed_from: str = "",
) -> RunResult:
    start_steps = int(model.num_timesteps)
    callbacks: list[BaseCallback] = [EpisodeMetricsCallback()]
    if lagrangian is not None:
        callbacks.append(lagrangian)
    if config.checkpoint_freq > 0:
        callbacks.append(
            CheckpointCallback(run_dir / CHECKPOINTS_DIR, config, config.checkpoint_freq, lagrangian, start_steps)
        )
    t0 = time.perf_counter()
    if config.total_timesteps > start_steps:
        model.learn(
            total_timesteps=config.total_timesteps - start_steps,
            callback=CallbackList(callbacks),
            progress_bar=config.progress_bar,
            reset_num_timesteps=start_steps == 0,
            tb_log_name=config.algo,
        )
    wall_time_s = time.perf_counter() - t0
    save_state(run_dir, model, config, lagrangian)
    steps = int(model.num_timesteps)
    result = RunResult(run_dir, model, wall_time_s, steps, (steps - start_steps) / max(wall_time_s, 1e-9))
    summary = {
        "wall_time_s": wall_time_s,
        "timesteps": steps,
        "timesteps_this_run": steps - start_steps,
        "steps_per_s": result.steps_per_s,
        "resumed_from": resumed_from,
    }
    atomic_write_text(run_dir / "summary.json", json.dumps(summary, indent=1) + "\n")
    env = model.get_env()
    if env is not None:
        env.close()
    return result


def _lagrangian(config: TrainConfig, run_dir: Path) -> LagrangianCallback | None:
    if config.constraint != "lagrangian":
        return None
    multiplier = LagrangeMultiplier(
        config.lagrangian_init, config.lagrangian_lr, config.cost_limit, config.lagrangian_max
    )
    return LagrangianCallback(multiplier, run_dir / "lagrangian.json")


def _setup(config: TrainConfig) -> tuple[Path, BaseAlgorithm, VecNormalize]:
    """Create the run directory, then the envs and the model in it; a failure removes the directory again."""
    run_dir = new_run_dir(config)
    try:
        atomic_write_text(run_dir / CONFIG_FILE, json.dumps(config.to_dict(), indent=1) + "\n")
        torch.set_num_threads(config.torch_threads)
        set_random_seed(config.seed)
        venv = normalize(make_vec_env(config, run_dir / "monitor"), config)
        model = build_model(config, venv, run_dir)
    except BaseException:
        shutil.rmtree(run_dir, ignore_errors=True)
        raise
    return run_dir, model, venv


def train(config: TrainConfig) -> RunResult:
    """Train a new model as ``config`` says (validated and resolved first); returns when done.

    Raises:
        NmGymError: a bad setting (before any directory is created).
    """
    config = resolve_vec_env(
        resolve_base(config.replace())
    )  # a validated copy with the base's numbers and the env's path
    run_dir, model, _ = _setup(config)
    return _learn(config, run_dir, model, _lagrangian(config, run_dir))


def resume(checkpoint: str | Path, overrides: dict[str, Any] | None = None) -> RunResult:
    """Continue a checkpoint's training in a new run directory (the step count carries on).

    Args:
        checkpoint: ``RUN/checkpoints/STEPS/`` or a finished ``RUN/``.
        overrides: fields of :data:`RESUMABLE_FIELDS` to change (e.g. a larger ``total_timesteps``).

    Raises:
        NmGymError: a malformed checkpoint, an override of the task or recipe, or a
            ``total_timesteps`` the checkpoint has reached (all before any directory is created).
    """
    state = read_state(checkpoint)
    changes = dict(overrides or {})
    fixed = sorted(k for k in changes if k not in RESUMABLE_FIELDS and changes[k] != getattr(state.config, k, None))
    if fixed:
        raise NmGymError(
            f"--resume continues the checkpoint's recipe; it cannot change {fixed} (only {list(RESUMABLE_FIELDS)})"
        )
    changes.setdefault("run_name", "")
    config = resolve_vec_env(state.config.replace(**changes))
    steps = int(state.learner["num_timesteps"])
    if config.total_timesteps <= steps:
        raise NmGymError(
            f"total_timesteps ({config.total_timesteps}) must exceed the checkpoint's {steps} steps (it counts them): give a larger --total-timesteps"
        )
    run_dir, model, venv = _setup(config)
    try:
        restore(model, venv, state)
        model.set_random_seed(config.seed + steps)  # fresh noise, reproducible
        lagrangian = _lagrangian(config, run_dir)
        if lagrangian is not None:
            saved = state.learner.get("multiplier")
            if saved is None:
                raise NmGymError(f"{str(state.path / LEARNER_FILE)!r} holds no multiplier for constraint lagrangian")
            lagrangian.multiplier.restore(saved, str(state.path / LEARNER_FILE))
            log = state.learner.get("lagrangian_log", [])
            lagrangian.entries = list(log) if isinstance(log, list) else []
    except BaseException:
        shutil.rmtree(run_dir, ignore_errors=True)
        raise
    return _learn(config, run_dir, model, lagrangian, resumed_from=str(state.path))


# -- the speed of a training step (nm-gym bench) ------------------------------------------------------------
class ARSTrainingWorkload:
    """The ARS recipe's training (default the shipped one's) on one path, one update per call: returns the env steps the update counted.

    Everything an update does, as ``nm-gym train`` runs it: the ``2 n_delta`` candidates'
    episodes, the feasibility check's, the policy, the observation statistics, the
    records, sb3-contrib's update. ``vec_env`` ``"dummy"`` is the old path (one env, the
    episodes one after another), ``"native"`` the batched one (``accelerator`` numpy, numba
    or auto; :attr:`config` says what ran). Nothing is written. A workload of
    ``nm_gym.benchmark.register_workload`` (``nm-gym bench``'s training rows, timed as every row is).

    Raises:
        NmGymError: a bad path or accelerator.
    """

    def __init__(
        self, vec_env: str = "native", accelerator: str = "auto", seed: int = 0, config: ARSConfig | None = None
    ) -> None:
        base = config if config is not None else ARSConfig()
        self.config = resolve_vec_env(
            resolve_base(base.replace(vec_env=vec_env, accelerator=accelerator, seed=seed, checkpoint_freq=0))
        )
        torch.set_num_threads(self.config.torch_threads)
        set_random_seed(self.config.seed)
        self.model = build_model(self.config, normalize(make_vec_env(self.config, None), self.config), None)

    def __call__(self) -> int:
        before = int(self.model.num_timesteps)
        self.model.learn(total_timesteps=1, reset_num_timesteps=False)  # learn runs until it has passed one more step
        return int(self.model.num_timesteps) - before

    def close(self) -> None:
        """Close the training env."""
        env = self.model.get_env()
        if env is not None:
            env.close()


# -- the command line ------------------------------------------------------------------------------------
def build_parser(cls: type[TrainConfig] | None, resumable_only: bool = False) -> argparse.ArgumentParser:
    """``nm-gym train``'s parser: ``--algo``, ``--resume`` and (with ``cls``) one option per config field."""
    parser = argparse.ArgumentParser(
        prog="nm-gym train",
        description="Train an agent on a benchmark id. The defaults are the shipped recipes: --algo ars the matched-torque agents, --algo ppo the family agents.",
        epilog="nm-gym train --algo ppo --help lists PPO's options (likewise sac, ars). A run goes to RUNS_DIR/RUN_NAME/.",
    )
    parser.add_argument(
        "--algo", choices=sorted(CONFIG_CLASSES), help="the algorithm (its config's defaults are its recipe)"
    )
    parser.add_argument(
        "--resume",
        metavar="CHECKPOINT",
        help="continue RUN/checkpoints/STEPS (or a finished RUN) in a new run directory",
    )
    if cls is not None:
        skip = [f.name for f in dataclasses.fields(cls) if f.name not in RESUMABLE_FIELDS] if resumable_only else []
        add_config_options(parser, cls, skip)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym train``: exit 0 when the run finished, 2 on a bad option (with its message, no traceback)."""
    args = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(prog="nm-gym train", add_help=False)
    pre.add_argument("--algo", default=None)
    pre.add_argument("--resume", default=None)
    known, _ = pre.parse_known_args(args)
    full = build_parser(None)
    try:
        if known.resume is not None:
            saved = load_config(Path(known.resume) / CONFIG_FILE)
            if known.algo is not None and known.algo != saved.algo:
                full.error(f"--algo {known.algo} cannot resume {known.resume!r}: it is a {saved.algo} checkpoint")
            parser = build_parser(type(saved), resumable_only=True)
            ns = vars(parser.parse_args(args))
            result = resume(known.resume, config_from_namespace(type(saved), ns))
        else:
            if known.algo not in CONFIG_CLASSES:
                if "-h" in args or "--help" in args:
                    full.print_help()
                    return 0
                if known.algo is not None:
                    full.error(f"--algo must be one of {sorted(CONFIG_CLASSES)}, got {known.algo!r}")
                full.error("--algo ppo|sac|ars is required (or --resume CHECKPOINT)")
            cls = CONFIG_CLASSES[known.algo]
            ns = vars(build_parser(cls).parse_args(args))
            result = train(config_from_dict({"algo": known.algo, **config_from_namespace(cls, ns)}, "the options"))
    except NmGymError as exc:
        full.error(str(exc))
    print(
        f"run {result.run_dir}: {result.timesteps} steps, {result.wall_time_s:.1f} s ({result.steps_per_s:.0f} steps/s)"
    )
    return 0


def register_bench_workloads(register: Callable[..., None]) -> None:
    """``nm-gym bench``'s training rows (the ``nm_gym.bench`` entry point): the shipped ARS recipe's update on the old path and the batched one.

    ``register`` is :func:`nm_gym.benchmark.register_workload`. One workload call is one
    ARS update (16 candidate episodes and the feasibility check); numba's row only where
    the ``fast`` extra is installed.
    """
    register("ARS training, old (one env)", lambda: ARSTrainingWorkload("dummy"), 1)
    register("ARS training, vector (numpy)", lambda: ARSTrainingWorkload("native", "numpy"), 16)
    if not missing_modules("fast"):
        register("ARS training, vector (numba)", lambda: ARSTrainingWorkload("native", "numba"), 16)


if __name__ == "__main__":
    raise SystemExit(main())
