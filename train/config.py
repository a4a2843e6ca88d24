"""One dataclass per training run (CleanRL's ``Args``), saved as ``config.json`` with the run.

:class:`PPOConfig`, :class:`SACConfig` and :class:`ARSConfig` share :class:`TrainConfig`'s
fields (run, env, normalisation, callbacks) and add their algorithm's hyperparameters.
The defaults are the recipes of the seed protocols' agents (``train/agents/protocol``:
PPO's; ``protocol_ars*``: ARS's, the shipped ``protocol_ars_1600k`` with ``feasible_steps``
3 and 1.6M steps on top; why each choice, see ``train/README.md``, "What we learnt"). :func:`parse_overrides` and :func:`make_config`
turn ``--field-name value`` command-line arguments into a validated config: every
dataclass field is an option, dicts and lists are given as JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import nm_gym
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.train.wrappers import COMMAND_MODES

SETUP_NAMES = ("default", "matched-torque", "matched-speed", "tasks")
# The set-ups with a torque cap: the constraint and the NM-p* base need one (``tasks``:
# each task's own cap, on the task family env).
TORQUE_CAP_SETUPS = ("matched-torque", "tasks")
# The env id the ``tasks`` set-up trains on (and the only set-up it allows).
TASKS_ENV_ID = nm_gym.PATH_TRACKING_ENV_ID
# The speed profiles a natural-motion residual can correct (TrainConfig.nm_base).
NM_BASES = ("nm-3", "nm-p*", "nm-p", "search")
# How the set-up's cap is handled (TrainConfig.constraint; nm_gym.train.lagrangian).
CONSTRAINTS = ("none", "lagrangian", "penalty")
# The constraints whose training env charges the cap as a cost instead of ending the episode.
COST_CONSTRAINTS = ("lagrangian", "penalty")
# ARS's policies (ARSConfig.policy): sb3-contrib's policy names.
ARS_POLICIES = {"linear": "LinearPolicy", "mlp": "MlpPolicy"}
# ARS's step-size schedules (ARSConfig.lr_schedule).
LR_SCHEDULES = ("constant", "linear")
# What the multiplier's update reads (TrainConfig.lagrangian_source).
LAGRANGIAN_SOURCES = ("training", "deterministic")

# Observation fields the agent does not see by default: the joint rates and the last
# command respond to the agent's own command within the step (an algebraic feedback
# loop that made policies dither), and the tracking error is an integrator by-product.
DEFAULT_DROP_OBS_FIELDS = (
    "tracking_error",
    *(f"qdot_{n}" for n in ("S1", "S2", "E1", "E2", "W1", "W2")),
    "last_command",
)

# What ARS's linear policy does not see on top of the default: the joint angles (functions of
# the path phase on a fixed path), the work and the peak joint speed. Random search's
# gradient estimate degrades with the number of parameters (Mania et al. 2018); on pilot
# seed 100 the reduced observation learnt faster (train/README.md, "ARS").
ARS_DROP_OBS_FIELDS = (
    *DEFAULT_DROP_OBS_FIELDS,
    *(f"q_{n}" for n in ("S1", "S2", "E1", "E2", "W1", "W2")),
    "work",
    "peak_joint_speed",
)


@dataclass
class TrainConfig:
    """Settings shared by every algorithm.

    Attributes:
        algo: ``"ppo"``, ``"sac"`` or ``"ars"`` (set by the subclass).
        setup: training set-up (:data:`SETUP_NAMES`, :func:`nm_gym.train.setups.setup_env_kwargs`);
            ``"tasks"`` goes with ``env_id`` :data:`TASKS_ENV_ID` (the task family) and only with it.
        env_id: Gymnasium id of the env.
        env_kwargs: env kwargs on top of the set-up's (``config.json`` stores the resolved ones).
        command_step_rad_s: ``increment``/``target``: largest command change per control step (rad/s); 0: the env's action.
        command_mode: the action interface, one of :data:`nm_gym.train.wrappers.COMMAND_MODES`.
        initial_command_rad_s: ``increment``/``target``: the command after reset (rad/s).
        nm_gain_rad_s_m3: ``nm-residual*``: NM's gain ``b`` ((rad/s)/m^3); 0: ``nm_gain_fraction`` x NM-3's.
        nm_gain_fraction: ``nm-residual*``: fraction of the base's calibrated gain used when ``nm_gain_rad_s_m3`` is 0.
        nm_base: ``nm-residual*``: the speed profile the residual corrects, ``"nm-3"`` (NM,
            ``b det J``, ``b`` from NM-3) or ``"nm-p*"`` (NM-p*, ``k sgn(det J) |det J|^(1-p)``, the best
            power law under the set-up's torque cap, :func:`nm_gym.train.references.nm_power_star`;
            then ``nm_gain_rad_s_m3`` holds ``k`` in (rad/s)/m^(3(1-p))) or ``"nm-p"`` (NM-p at the
            given ``nm_power_p``, ``k`` calibrated to the set-up's torque cap). Set-up ``tasks``:
            ``k`` is recalibrated to each task's cap on reset
            (:func:`nm_gym.train.references.task_nm_power_gain`) and ``nm_gain_rad_s_m3`` records
            the gain on the study's task. ``"search"``: the black-box search's best schedule
            (``nm_base_file``, a results JSON of :mod:`nm_gym.baselines.search`): its ``k``, ``p``
            and phase terms, resolved into ``nm_gain_rad_s_m3`` (x ``nm_gain_fraction``),
            ``nm_power_p``, ``nm_phase_cos`` and ``nm_phase_sin``; not with set-up ``tasks``.
        nm_base_file: ``nm_base="search"``: the search's results JSON (read when the config is resolved).
        nm_phase_cos: ``nm-residual*``: cosine coefficients of the base's phase modulation
            (:class:`nm_gym.train.wrappers.NaturalMotionResidual`'s ``phase_cos``; empty: none).
        nm_phase_sin: ``nm-residual*``: the sine coefficients, as many as ``nm_phase_cos``.
        nm_power_p: ``nm-residual*``: the exponent ``p`` of the base (0: NM; ``nm-p*``: resolved; ``nm-p``: as given).
        log_gain_step: ``nm-residual*``: largest change of the log gain ``l`` per control step.
        log_gain_min: ``nm-residual*``: lower bound of ``l``.
        log_gain_max: ``nm-residual*``: upper bound of ``l``.
        log_gain_smoothing: ``nm-residual-target``: fraction of the distance to the target ``l`` moves per step.
        observe_log_gain: ``nm-residual*``: append ``l`` and ``exp(l)`` to the observation.
        drop_obs_fields: observation fields the agent does not see (:class:`nm_gym.train.wrappers.DropObservationFields`).
        obs_phase_harmonics: ``J``: the observation carries the path phase's harmonics
            ``cos(j q*)``, ``sin(j q*)`` for ``j = 1..J`` (the env's own ``cos q*``, ``sin q*``
            are ``j = 1``; ``J > 1`` appends ``j = 2..J``, :class:`nm_gym.train.wrappers.PhaseHarmonics`),
            the features of the search's schedule for a policy that is linear in its observation.
        seed: seed of torch/numpy/random and of the envs (env ``i``: ``seed + i``; eval env: ``seed + 10_000``).
        total_timesteps: env steps to train for, over all envs (a resumed run counts the checkpoint's).
        n_envs: parallel training envs.
        vec_env: ``"dummy"`` (same process) or ``"subproc"``.
        norm_obs: VecNormalize observation normalisation.
        norm_reward: VecNormalize reward normalisation (by the std of the discounted return).
        clip_obs: VecNormalize clip of the normalised observation (> 0).
        clip_reward: VecNormalize clip of the normalised reward (> 0).
        eval_freq: env steps (over all envs) between deterministic evaluations; 0: none.
        n_eval_episodes: episodes per evaluation.
        checkpoint_freq: env steps (over all envs) between checkpoints; 0: none.
        runs_dir: parent directory of the run directories.
        run_name: run directory name; empty: ``<env>__<algo>__<seed>__<unix time>``.
        progress_bar: show SB3's progress bar.
        tensorboard: write TensorBoard logs to ``<run>/tb``.
        device: torch device (``"cpu"``, ``"cuda"``, ``"cuda:<i>"``, ``"mps"`` or ``"auto"``).
        torch_threads: torch intra-op threads.
        verbose: SB3 verbosity.
        learning_rate: optimiser step size (> 0).
        gamma: discount factor (also VecNormalize's return discount).
        batch_size: minibatch size.
        net_arch: hidden layer sizes of actor and critic.
        activation: ``"tanh"`` or ``"relu"``.
        log_std_init: initial log standard deviation of the Gaussian policy.
        use_sde: generalised state-dependent exploration.
        sde_sample_freq: resample the gSDE noise every n steps (-1: once per rollout).
        resume_from: checkpoint this run continued from (set by ``--resume``).
        constraint: ``"none"`` (the set-up's cap ends the episode and charges its penalty),
            ``"lagrangian"`` (PPO-Lagrangian, :mod:`nm_gym.train.lagrangian`: the training env
            runs without the torque termination and PPO sees ``r - lambda c``, ``lambda``
            updated per rollout) or ``"penalty"`` (the same cost-mode training env with a
            fixed ``lambda = cost_penalty``: an exact penalty, for ARS's deterministic episodes).
        cost_limit: ``lagrangian``: budget ``d`` of the mean training episode cost, the
            fraction by which an episode's peak joint torque passes ``cost_cap_fraction x cap``
            (dimensionless, >= 0).
        cost_cap_fraction: ``lagrangian``/``penalty``: the cost is measured against this fraction of the cap (in (0, 1]).
        cost_penalty: ``penalty``: the fixed multiplier (Metres of distance per unit of episode
            cost, >= 0; a 1 % excess over ``cost_cap_fraction`` x cap costs ``0.01 cost_penalty`` m).
        lagrangian_init: ``lagrangian``: initial multiplier ``lambda`` (Metres of distance per unit of episode cost, >= 0).
        lagrangian_lr: ``lagrangian``: step of ``lambda`` per unit of mean episode cost above the budget, per rollout (> 0).
        lagrangian_max: ``lagrangian``: upper clip of ``lambda`` (>= ``lagrangian_init``).
        lagrangian_source: ``lagrangian``: what the multiplier's update reads, one of
            :data:`LAGRANGIAN_SOURCES`: ``"training"`` (the rollout's finished training
            episodes' mean cost) or ``"deterministic"`` (one episode of the deterministic
            policy per rollout, :func:`nm_gym.train.lagrangian.deterministic_episode_cost`;
            matched-torque only).
    """

    algo: str = ""
    setup: str = "matched-torque"
    env_id: str = nm_gym.ENV_ID
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    command_step_rad_s: float = 0.01
    command_mode: str = "nm-residual-target"
    initial_command_rad_s: float = 0.15
    nm_gain_rad_s_m3: float = 0.0
    nm_gain_fraction: float = 0.9
    nm_base: str = "nm-3"
    nm_power_p: float = 0.0
    nm_base_file: str = ""
    nm_phase_cos: list[float] = field(default_factory=list)
    nm_phase_sin: list[float] = field(default_factory=list)
    log_gain_step: float = 0.02
    log_gain_min: float = math.log(0.25)
    log_gain_max: float = math.log(8.0)
    log_gain_smoothing: float = 0.05
    observe_log_gain: bool = False
    drop_obs_fields: list[str] = field(default_factory=lambda: list(DEFAULT_DROP_OBS_FIELDS))
    obs_phase_harmonics: int = 1
    seed: int = 0
    total_timesteps: int = 300_000
    n_envs: int = 2
    vec_env: str = "dummy"
    norm_obs: bool = True
    norm_reward: bool = True
    clip_obs: float = 10.0
    clip_reward: float = 10.0
    eval_freq: int = 12_000
    n_eval_episodes: int = 1
    checkpoint_freq: int = 50_000
    runs_dir: str = "runs"
    run_name: str = ""
    progress_bar: bool = True
    tensorboard: bool = True
    device: str = "cpu"
    torch_threads: int = 1
    verbose: int = 0
    learning_rate: float = 3e-4
    gamma: float = 0.99
    batch_size: int = 256
    net_arch: list[int] = field(default_factory=lambda: [64, 64])
    activation: str = "tanh"
    log_std_init: float = 0.0
    use_sde: bool = False
    sde_sample_freq: int = -1
    resume_from: str = ""
    constraint: str = "none"
    cost_limit: float = 0.02
    cost_cap_fraction: float = 0.97
    cost_penalty: float = 20.0
    lagrangian_init: float = 2.0
    lagrangian_lr: float = 10.0
    lagrangian_max: float = 50.0
    lagrangian_source: str = "training"

    def validate(self) -> None:
        """Raise :class:`NmGymError` on an inconsistent setting, naming it."""
        if self.constraint not in CONSTRAINTS:
            raise NmGymError(f"constraint must be one of {CONSTRAINTS}, got {self.constraint!r}")
        if self.constraint in COST_CONSTRAINTS:
            if self.setup not in TORQUE_CAP_SETUPS:
                raise NmGymError(f'constraint {self.constraint!r} needs a setup with a torque cap {TORQUE_CAP_SETUPS}, got {self.setup!r}')
            _check(self, "cost_cap_fraction", lambda v: 0.0 < v <= 1.0, "in (0, 1]")
        if self.constraint == "penalty":
            _check(self, "cost_penalty", lambda v: v >= 0.0, ">= 0")
        if self.constraint == "lagrangian":
            _check(self, "cost_limit", lambda v: v >= 0.0, ">= 0")
            _check(self, "lagrangian_init", lambda v: v >= 0.0, ">= 0")
            _check(self, "lagrangian_lr", lambda v: v > 0.0, "> 0")
            _check(self, "lagrangian_max", lambda v: v >= self.lagrangian_init, f">= lagrangian_init ({self.lagrangian_init})")
            if self.lagrangian_source not in LAGRANGIAN_SOURCES:
                raise NmGymError(f"lagrangian_source must be one of {LAGRANGIAN_SOURCES}, got {self.lagrangian_source!r}")
            if self.lagrangian_source == "deterministic" and self.setup == "tasks":
                raise NmGymError('lagrangian_source "deterministic" runs one task\'s episode; setup "tasks" draws a task per episode')
        if self.setup not in SETUP_NAMES:
            raise NmGymError(f"setup must be one of {SETUP_NAMES}, got {self.setup!r}")
        if self.command_mode not in COMMAND_MODES:
            raise NmGymError(f"command_mode must be one of {COMMAND_MODES}, got {self.command_mode!r}")
        if not isinstance(self.env_kwargs, dict):
            raise NmGymError(f"env_kwargs must be a JSON object of env keyword arguments, got {self.env_kwargs!r}")
        if (self.setup == "tasks") != (self.env_id == TASKS_ENV_ID):
            raise NmGymError(f'setup "tasks" and env_id {TASKS_ENV_ID!r} go together, got setup {self.setup!r} with env_id {self.env_id!r}')
        if self.setup == "tasks":
            from nm_gym.train.setups import check_tasks_env_kwargs

            check_tasks_env_kwargs(self.env_kwargs)
        else:
            EnvParams.from_kwargs(self.env_kwargs)
        if self.command_mode.startswith("nm-residual"):
            _check(self, "nm_gain_rad_s_m3", lambda v: v >= 0.0, ">= 0")
            _check(self, "nm_gain_fraction", lambda v: v > 0.0, "> 0")
            if self.nm_base not in NM_BASES:
                raise NmGymError(f"nm_base must be one of {NM_BASES}, got {self.nm_base!r}")
            if self.nm_base == "search" and self.setup == "tasks":
                raise NmGymError('nm_base "search" is one task\'s schedule; setup "tasks" recalibrates the base per task ("nm-p")')
            if self.nm_base == "search" and self.nm_gain_rad_s_m3 <= 0.0 and not self.nm_base_file:
                raise NmGymError('nm_base "search" needs nm_base_file, a results JSON of nm_gym.baselines.search')
            if self.nm_base != "search" and self.nm_base_file:
                raise NmGymError(f'nm_base_file is read by nm_base "search" only, got nm_base {self.nm_base!r}')
            phase = (self.nm_phase_cos, self.nm_phase_sin)
            if not all(isinstance(v, list) and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v) for v in phase) or len(phase[0]) != len(phase[1]):
                raise NmGymError(f"nm_phase_cos and nm_phase_sin must be lists of finite numbers of one length, got {self.nm_phase_cos!r}, {self.nm_phase_sin!r}")
            if self.nm_phase_cos and self.setup == "tasks":
                raise NmGymError("nm_phase_cos / nm_phase_sin shape one task's schedule; not with setup \"tasks\"")
            if self.nm_base in ("nm-p*", "nm-p", "search") and self.setup not in TORQUE_CAP_SETUPS:
                raise NmGymError(f'nm_base {self.nm_base!r} needs a setup with a torque cap {TORQUE_CAP_SETUPS}, got {self.setup!r}')
            if self.setup == "tasks" and self.nm_base == "nm-3":
                raise NmGymError('setup "tasks" recalibrates the base per task, which nm_base "nm-p*" and "nm-p" do (NM itself: "nm-p" with nm_power_p 0); got nm_base \'nm-3\'')
            _check(self, "nm_power_p", lambda v: 0.0 <= v < 1.0, "in [0, 1)")
            _check(self, "log_gain_step", lambda v: v > 0.0, "> 0")
            _check(self, "log_gain_smoothing", lambda v: 0.0 < v <= 1.0, "in (0, 1]")
            _check(self, "log_gain_min", lambda v: v <= 0.0, "<= 0")
            _check(self, "log_gain_max", lambda v: v >= 0.0, ">= 0")
        if self.vec_env not in ("dummy", "subproc"):
            raise NmGymError(f'vec_env must be "dummy" or "subproc", got {self.vec_env!r}')
        if self.activation not in ("tanh", "relu"):
            raise NmGymError(f'activation must be "tanh" or "relu", got {self.activation!r}')
        for name in ("total_timesteps", "n_envs", "batch_size", "n_eval_episodes", "torch_threads", "obs_phase_harmonics"):
            _check(self, name, lambda v: v >= 1, ">= 1")
        for name in ("eval_freq", "checkpoint_freq"):
            _check(self, name, lambda v: v >= 0, ">= 0")
        for name in ("learning_rate", "clip_obs", "clip_reward"):
            _check(self, name, lambda v: v > 0.0, "> 0")
        _check(self, "command_step_rad_s", lambda v: v >= 0.0, ">= 0")
        _check(self, "gamma", lambda v: 0.0 < v <= 1.0, "in (0, 1]")
        if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in self.net_arch):
            raise NmGymError(f"net_arch must be a list of positive layer sizes, got {self.net_arch!r}")
        check_device(self.device)

    def policy_name(self) -> str:
        """The SB3 policy the model is built with."""
        return "MlpPolicy"

    def policy_kwargs(self) -> dict[str, Any]:
        """``policy_kwargs`` of the SB3 model."""
        import torch.nn as nn

        return {
            "net_arch": list(self.net_arch),
            "activation_fn": {"tanh": nn.Tanh, "relu": nn.ReLU}[self.activation],
            "log_std_init": self.log_std_init,
        }

    def algo_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of the SB3 algorithm's constructor (no env, policy, seed)."""
        return {"learning_rate": self.learning_rate, "gamma": self.gamma, "batch_size": self.batch_size}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of all fields."""
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        """Write the config as JSON (indented, keys in field order)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


@dataclass
class PPOConfig(TrainConfig):
    """PPO run; the extra fields are SB3 PPO's arguments of the same name.

    Attributes:
        n_steps: steps per env per rollout (the update sees ``n_steps * n_envs``).
        n_epochs: passes over each rollout.
        gae_lambda: GAE's lambda.
        clip_range: PPO's ratio clip.
        ent_coef: entropy bonus weight.
        vf_coef: value loss weight.
        max_grad_norm: gradient clip.
        target_kl: early stop of the epochs at this KL (0: off).
    """

    algo: str = "ppo"
    # The PPO protocol's recipe (train/agents/protocol): PPO-Lagrangian on the NM-p* residual, 100k steps.
    constraint: str = "lagrangian"
    nm_base: str = "nm-p*"
    total_timesteps: int = 100_000
    gamma: float = 0.995
    batch_size: int = 400
    log_std_init: float = -2.0
    n_steps: int = 1200
    n_epochs: int = 10
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float = 0.0

    def validate(self) -> None:
        super().validate()
        for name in ("n_steps", "n_epochs"):
            _check(self, name, lambda v: v >= 1, ">= 1")
        _check(self, "gae_lambda", lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
        for name in ("clip_range", "max_grad_norm"):
            _check(self, name, lambda v: v > 0.0, "> 0")
        for name in ("ent_coef", "vf_coef", "target_kl"):
            _check(self, name, lambda v: v >= 0.0, ">= 0")

    def policy_kwargs(self) -> dict[str, Any]:
        kwargs = super().policy_kwargs()
        kwargs["net_arch"] = {"pi": list(self.net_arch), "vf": list(self.net_arch)}
        return kwargs

    def algo_kwargs(self) -> dict[str, Any]:
        return {
            **super().algo_kwargs(),
            "n_steps": self.n_steps,
            "n_epochs": self.n_epochs,
            "gae_lambda": self.gae_lambda,
            "clip_range": self.clip_range,
            "ent_coef": self.ent_coef,
            "vf_coef": self.vf_coef,
            "max_grad_norm": self.max_grad_norm,
            "target_kl": self.target_kl if self.target_kl > 0 else None,
            "use_sde": self.use_sde,
            "sde_sample_freq": self.sde_sample_freq,
        }


@dataclass
class SACConfig(TrainConfig):
    """SAC run; the extra fields are SB3 SAC's arguments of the same name.

    Attributes:
        buffer_size: replay buffer capacity (transitions).
        learning_starts: random steps before the first update.
        tau: target network soft-update rate.
        train_freq: env steps (per env) between updates.
        gradient_steps: gradient steps per update (-1: as many as env steps).
        ent_coef: entropy coefficient, a number or ``"auto"`` / ``"auto_<init>"``.
        target_entropy: ``"auto"`` or a number.
        save_replay_buffer: checkpoints include the replay buffer (so a resume keeps it).
    """

    algo: str = "sac"
    total_timesteps: int = 100_000
    eval_freq: int = 6_000
    log_std_init: float = -3.0
    learning_rate: float = 7.3e-4
    buffer_size: int = 300_000
    learning_starts: int = 2_000
    tau: float = 0.02
    train_freq: int = 8
    gradient_steps: int = 8
    ent_coef: str = "auto"
    target_entropy: str = "auto"
    save_replay_buffer: bool = True

    def validate(self) -> None:
        super().validate()
        _check(self, "buffer_size", lambda v: v >= 1, ">= 1")
        _check(self, "learning_starts", lambda v: v >= 0, ">= 0")
        _check(self, "tau", lambda v: 0.0 < v <= 1.0, "in (0, 1]")
        _check(self, "train_freq", lambda v: v >= 1, ">= 1")
        _check(self, "gradient_steps", lambda v: v == -1 or v >= 1, "-1 or >= 1")
        if not self.ent_coef.startswith("auto") and not _is_number(self.ent_coef):
            raise NmGymError(f'ent_coef must be a number, "auto" or "auto_<initial value>", got {self.ent_coef!r}')
        if self.target_entropy != "auto" and not _is_number(self.target_entropy):
            raise NmGymError(f'target_entropy must be a number or "auto", got {self.target_entropy!r}')

    def policy_kwargs(self) -> dict[str, Any]:
        kwargs = super().policy_kwargs()
        if not self.use_sde:
            kwargs.pop("log_std_init")  # SAC's squashed Gaussian only takes it with gSDE
        return kwargs

    def algo_kwargs(self) -> dict[str, Any]:
        return {
            **super().algo_kwargs(),
            "buffer_size": self.buffer_size,
            "learning_starts": self.learning_starts,
            "tau": self.tau,
            "train_freq": self.train_freq,
            "gradient_steps": self.gradient_steps,
            "ent_coef": self.ent_coef if self.ent_coef.startswith("auto") else float(self.ent_coef),
            "target_entropy": self.target_entropy if self.target_entropy == "auto" else float(self.target_entropy),
            "use_sde": self.use_sde,
            "sde_sample_freq": self.sde_sample_freq,
        }


@dataclass
class ARSConfig(TrainConfig):
    """ARS run (Augmented Random Search, Mania, Guy & Recht 2018; sb3-contrib's ``ARS``).

    ARS perturbs the policy's parameters ``theta`` along ``n_delta`` random directions
    ``delta_i``, runs one *deterministic* episode of each ``theta +- delta_std delta_i``, and
    steps along the ``n_top`` best directions' return differences, scaled by their return
    std. No action noise: the episodes it learns from are those of the policies it
    evaluates, so a constraint needs no margin for exploration noise. The env is
    deterministic, so one episode per candidate is its exact return (``n_envs`` 1).

    The extra fields are sb3-contrib ARS's arguments of the same name; ``learning_rate``
    is its step size.

    Attributes:
        policy: ``"linear"`` (a linear map of the normalised observation, ARS's own) or
            ``"mlp"`` (``net_arch`` / ``activation``), :data:`ARS_POLICIES`.
        with_bias: the policy has a bias (the linear policy's constant action).
        n_delta: random directions per update (the update runs ``2 n_delta`` episodes).
        n_top: best directions used in the update (<= ``n_delta``).
        delta_std: the perturbation's scale (parameter units, > 0).
        zero_policy: start from all-zero parameters (the residual's base).
        lr_schedule: ``"constant"`` or ``"linear"`` (the step size falls linearly from
            ``learning_rate`` to 0 over ``total_timesteps``, so the last updates barely move
            the final policy), :data:`LR_SCHEDULES`.
        feasible_steps: > 0: after each update the new policy's own deterministic training
            episode must keep the constraint (no episode cost, no limit end), else the step
            is halved, up to this many times, then dropped
            (:class:`nm_gym.train.random_search.FeasibleStepARS`); 0: sb3-contrib's ARS.
    """

    algo: str = "ars"
    constraint: str = "penalty"
    nm_base: str = "nm-p*"
    nm_gain_fraction: float = 0.95
    cost_cap_fraction: float = 0.98
    log_gain_smoothing: float = 0.2
    obs_phase_harmonics: int = 4
    drop_obs_fields: list[str] = field(default_factory=lambda: list(ARS_DROP_OBS_FIELDS))
    n_envs: int = 1
    norm_reward: bool = False
    total_timesteps: int = 1_200_000
    eval_freq: int = 24_000
    checkpoint_freq: int = 200_000
    learning_rate: float = 0.01
    policy: str = "linear"
    with_bias: bool = True
    n_delta: int = 8
    n_top: int = 8
    delta_std: float = 0.005
    zero_policy: bool = True
    lr_schedule: str = "constant"
    feasible_steps: int = 0

    def validate(self) -> None:
        super().validate()
        if self.policy not in ARS_POLICIES:
            raise NmGymError(f"policy must be one of {tuple(ARS_POLICIES)}, got {self.policy!r}")
        if self.constraint == "lagrangian":
            raise NmGymError('ARS takes constraint "none" or "penalty" (a fixed multiplier); "lagrangian" updates it from stochastic rollouts ARS does not have')
        if self.norm_reward:
            raise NmGymError("norm_reward must be false for ARS: it ranks raw episode returns (a running reward scale would change them between candidates)")
        if self.n_envs != 1:
            raise NmGymError(f"n_envs must be 1 for ARS (one deterministic episode per candidate), got {self.n_envs!r}")
        if self.use_sde:
            raise NmGymError("use_sde is a stochastic policy's exploration; ARS explores in parameter space")
        for name in ("n_delta", "n_top"):
            _check(self, name, lambda v: v >= 1, ">= 1")
        _check(self, "n_top", lambda v: v <= self.n_delta, f"<= n_delta ({self.n_delta})")
        _check(self, "delta_std", lambda v: v > 0.0, "> 0")
        if isinstance(self.feasible_steps, bool) or not isinstance(self.feasible_steps, int) or self.feasible_steps < 0:
            raise NmGymError(f"feasible_steps must be an integer >= 0, got {self.feasible_steps!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise NmGymError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")

    def policy_name(self) -> str:
        return ARS_POLICIES[self.policy]

    def policy_kwargs(self) -> dict[str, Any]:
        if self.policy == "linear":
            return {"with_bias": self.with_bias}
        kwargs = super().policy_kwargs()
        kwargs.pop("log_std_init")  # a deterministic policy: no action noise
        return {**kwargs, "with_bias": self.with_bias}

    def algo_kwargs(self) -> dict[str, Any]:
        from stable_baselines3.common.utils import LinearSchedule

        return {
            "learning_rate": LinearSchedule(self.learning_rate, 0.0, 1.0) if self.lr_schedule == "linear" else self.learning_rate,
            "n_delta": self.n_delta,
            "n_top": self.n_top,
            "delta_std": self.delta_std,
            "zero_policy": self.zero_policy,
            "feasible_steps": self.feasible_steps,
        }


def _check(config: TrainConfig, name: str, ok: typing.Callable[[float], bool], want: str) -> None:
    """Raise :class:`NmGymError` unless field ``name`` is a finite number with ``ok(value)``."""
    value = getattr(config, name)
    number = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not number or not ok(value):
        raise NmGymError(f"{name} must be {want}, got {value!r}")


def _is_number(text: str) -> bool:
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def check_device(device: str) -> str:
    """``device`` if torch knows it (``"auto"`` too), else :class:`NmGymError` naming it."""
    if device == "auto":
        return device
    import torch

    try:
        torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise NmGymError(f'device must be a torch device such as "cpu", "cuda", "cuda:0" or "auto", got {device!r}') from exc
    return device


CONFIG_CLASSES: dict[str, type[TrainConfig]] = {"ppo": PPOConfig, "sac": SACConfig, "ars": ARSConfig}


def config_class(algo: str) -> type[TrainConfig]:
    """The config dataclass of ``algo`` (``"ppo"``, ``"sac"`` or ``"ars"``)."""
    try:
        return CONFIG_CLASSES[algo]
    except KeyError:
        raise NmGymError(f"algo must be one of {sorted(CONFIG_CLASSES)}, got {algo!r}") from None


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """Rebuild a config from :meth:`TrainConfig.to_dict` output (e.g. a run's ``config.json``).

    Raises:
        NmGymError: unknown algo or unknown field.
    """
    cls = config_class(str(data.get("algo", "")))
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise NmGymError(f"unknown {cls.__name__} field(s) {unknown}")
    return cls(**data)


def load_config(path: str | Path) -> TrainConfig:
    """Read a ``config.json`` written by :meth:`TrainConfig.save`."""
    return config_from_dict(json.loads(Path(path).read_text()))


def _parse_bool(text: str) -> bool:
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def _parse_json(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"expected JSON, got {text!r}: {exc}") from exc


def _arg_type(hint: Any) -> Any:
    origin = typing.get_origin(hint) or hint
    if origin is bool:
        return _parse_bool
    if origin in (dict, list, tuple):
        return _parse_json
    return origin


def build_parser(cls: type[TrainConfig], description: str = "") -> argparse.ArgumentParser:
    """An argparse parser with one ``--field-name`` option per field of ``cls``.

    Defaults are left unset (``argparse.SUPPRESS``), so the parsed namespace holds only
    the options given on the command line. ``--resume PATH`` is added as well.
    """
    parser = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    hints = typing.get_type_hints(cls)
    defaults = cls()
    for f in dataclasses.fields(cls):
        if f.name in ("algo", "resume_from"):
            continue
        hint = hints[f.name]
        default = getattr(defaults, f.name)
        parser.add_argument(
            f"--{f.name.replace('_', '-')}",
            dest=f.name,
            type=_arg_type(hint),
            default=argparse.SUPPRESS,
            help=f"(default: {json.dumps(default)})",
        )
    parser.add_argument(
        "--resume",
        dest="resume",
        default=argparse.SUPPRESS,
        help="continue training from this checkpoint .zip (its run's config.json and VecNormalize stats)",
    )
    return parser


def parse_overrides(algo: str, argv: Sequence[str] | None = None) -> tuple[dict[str, Any], str | None]:
    """The config fields given on the command line, and the ``--resume`` checkpoint.

    Args:
        algo: ``"ppo"`` or ``"sac"`` (picks the fields that are options).
        argv: the arguments (``None``: ``sys.argv[1:]``).

    Returns:
        ``(overrides, resume)``: ``{field: value}`` for the options given, and the path
        of ``--resume`` (``None`` if not given).
    """
    cls = config_class(algo)
    ns = vars(build_parser(cls, f"Train {algo.upper()} on {nm_gym.ENV_ID}").parse_args(argv))
    resume = ns.pop("resume", None)
    return ns, resume


def make_config(algo: str, overrides: dict[str, Any] | None = None, base: TrainConfig | None = None) -> TrainConfig:
    """A validated config of ``algo``: ``base`` (or the defaults) with ``overrides`` applied.

    Raises:
        NmGymError: unknown field or invalid value.
    """
    cls = config_class(algo)
    data = base.to_dict() if base is not None else {}
    data.update(overrides or {})
    data["algo"] = algo
    config = config_from_dict(data) if data else cls()
    config.validate()
    return config
