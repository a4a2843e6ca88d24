"""Training settings: one dataclass per algorithm (CleanRL's ``Args``), one ``--option`` per field.

:class:`PPOConfig`, :class:`SACConfig` and :class:`ARSConfig` share :class:`TrainConfig`'s
fields (the benchmark, the agent's action and observation, the constraint, bookkeeping)
and add their algorithm's hyperparameters. The docstring under each field is its
``--help`` text (:func:`field_help` reads it from the source, as tyro does). The
defaults are the shipped recipes: ``PPOConfig``'s trains the family agent
(``train/agents/family``: PPO-Lagrangian on the task family), ``ARSConfig``'s the
matched-torque agents (``train/agents/matched_torque``: a linear policy by augmented
random search). ``docs/experiments.md`` says how each choice was made.

A config is validated as a whole before anything is created (:meth:`TrainConfig.validate`):
types are strict (a JSON ``"false"`` is not a bool, a seed ``"3"``, ``1.5`` or ``-1`` is
not a seed), numbers finite and inside stated bounds (sizes and budgets too), the
benchmark one of the project's ids (never a module path: ``gym.make("module:Env")``
would import code), the run name one folder inside the runs folder. Every message names
the field and the value.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import itertools
import json
import math
import re
import textwrap
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from nm_gym.benchmarks import BENCHMARK_IDS, FAMILY_IDS, MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.envs.path_tracking import ALL_OBSERVATION_FIELD_NAMES
from nm_gym.errors import NmGymError

# The format of a config.json (bump when a field changes meaning).
CONFIG_FORMAT = 1
# A config.json larger than this is refused before it is parsed (a real one is ~2 kB).
MAX_CONFIG_BYTES = 1_000_000
SEED_BOUND = 2**32  # seeds are integers in [0, 2**32), numpy's and torch's range

CONSTRAINTS = ("none", "lagrangian", "penalty")
# The training envs: one batched nm_gym.vector env (native) or SB3's DummyVecEnv of single envs (dummy); auto: native where the benchmark has one.
VEC_ENVS = ("auto", "native", "dummy")
# The native vector env's step: numba (the 'fast' extra) or numpy; auto: numba when installed.
ACCELERATORS = ("auto", "numpy", "numba")
# The constraints whose training env charges the cap as a cost (limit_mode="cost") instead of ending the episode.
COST_CONSTRAINTS = ("lagrangian", "penalty")
ACTIVATIONS = ("tanh", "relu")
_DEVICE = re.compile(r"^(cpu|auto|mps|cuda(:\d{1,3})?)$")
RUN_NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._-]{0,99}$")

# Observation fields the agent does not see by default: the joint rates and the last
# command respond to the agent's own command within the step (an algebraic loop that
# made policies dither), and the tracking error is an integrator by-product (~1e-3 mm,
# moved two orders of magnitude by another integrator).
DEFAULT_DROP_OBS_FIELDS: tuple[str, ...] = (
    "tracking_error",
    *(f"qdot_{n}" for n in ("S1", "S2", "E1", "E2", "W1", "W2")),
    "last_command",
)
# What ARS's linear policy does not see on top of those: the joint angles (functions of
# the path phase on a fixed path), the work and the peak joint speed. Random search's
# gradient estimate degrades with the number of parameters (Mania et al. 2018); 13 inputs
# learnt faster than 21 on pilot seeds.
ARS_DROP_OBS_FIELDS: tuple[str, ...] = (
    *DEFAULT_DROP_OBS_FIELDS,
    *(f"q_{n}" for n in ("S1", "S2", "E1", "E2", "W1", "W2")),
    "work",
    "peak_joint_speed",
)


def _meta(
    *, low: float | None = None, high: float | None = None, choices: Sequence[Any] | None = None, open_low: bool = False
) -> dict[str, Any]:
    """A field's bounds (closed unless ``open_low``) or choices, as dataclass metadata."""
    return {"low": low, "high": high, "choices": tuple(choices) if choices is not None else None, "open_low": open_low}


def _opt(
    default: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    choices: Sequence[Any] | None = None,
    open_low: bool = False,
) -> Any:
    """A dataclass field of an immutable default with its bounds or choices."""
    return field(default=default, metadata=_meta(low=low, high=high, choices=choices, open_low=open_low))


def exponent_in_range(p: float, offset_min: float, offset_max: float) -> bool:
    """Whether the residual base's exponent ``p + e`` stays in [0, 1) for every offset ``e`` in [offset_min, offset_max]."""
    return p + offset_min >= 0.0 and p + offset_max < 1.0


def residual_actions(exponent_offset_min: float, exponent_offset_max: float) -> int:
    """The residual agent's action size: 1 (the log gain), 2 with an exponent offset (either bound nonzero)."""
    return 2 if (exponent_offset_min != 0.0 or exponent_offset_max != 0.0) else 1


@dataclass
class TrainConfig:
    """Settings every algorithm shares: the benchmark, the agent's action and observation, the constraint, bookkeeping."""

    algo: ClassVar[str] = ""

    env_id: str = _opt(PATH_FAMILY_ID, choices=BENCHMARK_IDS)
    """the benchmark to train on: nm_gym/PA10MatchedTorque-v1 (the study's circle under CS-1's peak torque), nm_gym/PA10MatchedTorqueServo-v1 (the same under velocity servos, its cap measured there) or nm_gym/PA10PathFamily-v1 (a new task every episode)"""
    seed: int = _opt(0, low=0, high=SEED_BOUND - 1)
    """seed of torch, numpy and the training envs (env i is seeded seed + i): an integer in [0, 2**32)"""
    total_timesteps: int = _opt(300_000, low=1, high=10**9)
    """env steps to train for, over all envs (a resumed run counts the checkpoint's steps)"""
    checkpoint_freq: int = _opt(50_000, low=0, high=10**9)
    """env steps between checkpoints (RUN/checkpoints/STEPS/: an agent plus the learner state that --resume needs), taken at the first rollout boundary past each multiple; 0: none"""
    runs_dir: str = "runs"
    """the folder the run directory is created in"""
    run_name: str = ""
    """the run directory's name inside runs_dir (letters, digits, '.', '_', '-'; one folder, no path); empty: BENCHMARK__ALGO__SEED__UNIXTIME"""

    nm_power_p: float | None = _opt(0.2, low=0.0, high=0.99)
    """exponent p of the residual's base command c = k sgn(det J) |det J|^(1-p) (natural motion to a power; 0 is NM, study eq. 8); none: the matched-torque task's NM-p* from nm_gym.references (p and k written into the run's config when training starts)"""
    nm_power_k: float | None = _opt(None, low=0.0, high=1e4, open_low=True)
    """gain k of the base in (rad/s)/m^(3(1-p)) before nm_gain_fraction; none: each task's k from probe runs at its cap and joint speed limits (or, with nm_power_p none, NM-p*'s k)"""
    nm_gain_fraction: float = _opt(0.95, low=0.0, high=2.0, open_low=True)
    """the base runs at this fraction of k, so that the zero action keeps a margin below the cap"""
    log_gain_step: float = _opt(0.02, low=0.0, high=1.0, open_low=True)
    """largest change per control step (0.05 s) of the log gain l; the command is the base times exp(l)"""
    log_gain_min: float = _opt(math.log(0.25), low=-10.0, high=0.0)
    """lower bound of l (what the action -1 targets)"""
    log_gain_max: float = _opt(math.log(8.0), low=0.0, high=10.0)
    """upper bound of l (what the action +1 targets)"""
    log_gain_smoothing: float = _opt(0.05, low=0.0, high=1.0, open_low=True)
    """fraction of its distance to the action's target that l moves per step, before the log_gain_step limit (a first-order low pass: exploration noise averages out in ~1/smoothing steps)"""
    ramp_floor: float = _opt(0.0, low=0.0, high=1.0)
    """the base divides out the env's start/stop ramp: c = f k sgn(det J) |det J|^(1-p) exp(l) / max(rho, ramp_floor), rho the observed ramp factor (the env's qdot* = rho c), so the path rate is the unramped base's wherever rho >= ramp_floor and falls to rest with rho below it; 0: off (the ramp scales the base)"""
    exponent_offset_min: float = _opt(0.0, low=-1.0, high=0.0)
    """lower bound of the base's exponent offset e (what the second action's -1 targets); with exponent_offset_max, 0 and 0 give the agent one action (the log gain), else two: the second steers e, the base becomes c = f k sgn(det J) |det J|^(1-p) (|det J| / |det J_0|)^(-e) exp(l), det J_0 the episode's first (the exponent p + e, the same command at the start); p + e must stay in [0, 1)"""
    exponent_offset_max: float = _opt(0.0, low=0.0, high=1.0)
    """upper bound of the base's exponent offset e (what the second action's +1 targets; exponent_offset_min)"""
    exponent_offset_step: float = _opt(0.01, low=0.0, high=1.0, open_low=True)
    """largest change per control step (0.05 s) of the exponent offset e, which moves as l does (log_gain_smoothing of its distance to the target per step)"""
    drop_obs_fields: list[str] = field(
        default_factory=lambda: list(DEFAULT_DROP_OBS_FIELDS), metadata=_meta(choices=ALL_OBSERVATION_FIELD_NAMES)
    )
    """observation fields the agent does not see (names of the benchmark's observation: nm_gym.envs.circle_tracking.OBSERVATION_FIELDS, and a family's task, preview and pose fields, nm_gym.envs.path_tracking; as a JSON list)"""
    obs_phase_harmonics: int = _opt(1, low=1, high=16)
    """J: the agent sees the path phase's harmonics cos(j q*), sin(j q*) for j = 1..J (the env observes j = 1; J > 1 appends 2..J, the features of a phase-modulated schedule)"""

    constraint: str = _opt("lagrangian", choices=CONSTRAINTS)
    """how training handles the cap: none (the benchmark's own reward: crossing the cap ends the episode and costs 5 m), lagrangian (PPO-Lagrangian: limit_mode cost, the reward r - lambda c, lambda updated per rollout by dual ascent) or penalty (the same cost at a fixed lambda = cost_penalty)"""
    cost_cap_fraction: float = _opt(0.94, low=0.0, high=1.0, open_low=True)
    """lagrangian and penalty: the cost charges the running peak joint torque above this fraction of the task's cap and the joint speeds above this fraction of their limits (dimensionless excess)"""
    cost_penalty: float = _opt(20.0, low=0.0, high=1e6)
    """penalty: the fixed multiplier, metres of distance per unit of episode cost (a 1 % excess costs 0.01 x this)"""
    cost_limit: float = _opt(0.02, low=0.0, high=10.0)
    """lagrangian: the budget d of the mean episode cost (the fraction by which an episode's peak passes the cost's cap)"""
    lagrangian_init: float = _opt(2.0, low=0.0, high=1e6)
    """lagrangian: the initial multiplier lambda (metres of distance per unit of episode cost)"""
    lagrangian_lr: float = _opt(10.0, low=0.0, high=1e6, open_low=True)
    """lagrangian: the step of lambda per unit of mean episode cost above the budget, per rollout"""
    lagrangian_max: float = _opt(50.0, low=0.0, high=1e6)
    """lagrangian: the upper clip of lambda (at least lagrangian_init; 50 x a 10 % excess is the 5 m penalty of constraint none)"""

    vec_env: str = _opt("auto", choices=VEC_ENVS)
    """the training envs: native (one batched nm_gym.vector env steps every training env in one call; ARS runs its 2 n_delta candidates side by side), dummy (SB3's DummyVecEnv of single envs, one after the other), or auto (native where the benchmark has a vector env; written into the run's config when training starts)"""
    accelerator: str = _opt("auto", choices=ACCELERATORS)
    """the native vector env's step: numba (compiled, the 'fast' extra: pip install 'nm-gym[fast]'), numpy, or auto (numba when installed; written into the run's config when training starts); the same numbers either way"""
    device: str = "cpu"
    """torch device: cpu, cuda, cuda:N, mps or auto"""
    torch_threads: int = _opt(1, low=1, high=256)
    """torch intra-op threads (one per core is the experiment's choice: seeds run side by side)"""
    tensorboard: bool = False
    """write TensorBoard logs to RUN/tb"""
    progress_bar: bool = False
    """show SB3's progress bar"""
    verbose: int = _opt(0, low=0, high=2)
    """SB3's verbosity (0, 1 or 2)"""

    # -- validation --------------------------------------------------------------------------------
    def validate(self) -> None:
        """Check every field's type and bounds, then the settings that depend on each other.

        Raises:
            NmGymError: naming the first bad field and its value.
        """
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            setattr(self, f.name, _checked(f, hints[f.name], getattr(self, f.name)))
        if not _DEVICE.match(self.device):
            raise NmGymError(f"device must be cpu, cuda, cuda:N, mps or auto, got {self.device!r}")
        if not self.runs_dir.strip():
            raise NmGymError(f"runs_dir must name a folder, got {self.runs_dir!r}")
        if self.run_name and (not RUN_NAME_PATTERN.match(self.run_name) or self.run_name in (".", "..")):
            raise NmGymError(
                f"run_name must be one folder name of letters, digits, '.', '_', '-' (at most 100, not starting with '.'), got {self.run_name!r}"
            )
        if len(set(self.drop_obs_fields)) != len(self.drop_obs_fields):
            raise NmGymError(f"drop_obs_fields names a field twice: {self.drop_obs_fields!r}")
        if self.nm_power_p is None:
            if self.env_id in FAMILY_IDS:
                raise NmGymError(
                    f"nm_power_p none means the matched-torque task's NM-p*; {self.env_id} draws new tasks: give nm_power_p (the family recipe: 0.2)"
                )
            if self.nm_power_k is not None:
                raise NmGymError(f"nm_power_k ({self.nm_power_k!r}) needs nm_power_p: NM-p*'s k goes with its own p")
        if self.nm_power_p is not None and not exponent_in_range(
            self.nm_power_p, self.exponent_offset_min, self.exponent_offset_max
        ):
            raise NmGymError(
                f"the base's exponent p + e must stay in [0, 1): nm_power_p {self.nm_power_p!r} with exponent_offset_min "
                f"{self.exponent_offset_min!r} and exponent_offset_max {self.exponent_offset_max!r}"
            )
        if self.nm_power_p is None and self.n_actions > 1:
            raise NmGymError(
                "an exponent offset (exponent_offset_min or _max nonzero) needs nm_power_p: NM-p*'s p is fixed by the references"
            )
        if self.lagrangian_max < self.lagrangian_init:
            raise NmGymError(
                f"lagrangian_max must be >= lagrangian_init ({self.lagrangian_init!r}), got {self.lagrangian_max!r}"
            )

    # -- JSON ----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """``{"format", "algo", every field}``, JSON-ready (what ``config.json`` holds)."""
        return {"format": CONFIG_FORMAT, "algo": self.algo, **dataclasses.asdict(self)}

    def replace(self, **changes: Any) -> TrainConfig:
        """A validated copy with ``changes`` (field names; values checked as from JSON)."""
        return config_from_dict({**self.to_dict(), **changes}, "changes")

    @property
    def n_actions(self) -> int:
        """The agent's action size: 1 (the log gain), 2 with an exponent offset (``exponent_offset_min`` or ``_max`` nonzero)."""
        return residual_actions(self.exponent_offset_min, self.exponent_offset_max)

    @property
    def uses_cost(self) -> bool:
        """Training charges the cap as a cost (``constraint`` lagrangian or penalty): the env runs in ``limit_mode="cost"``."""
        return self.constraint in COST_CONSTRAINTS

    @property
    def n_training_envs(self) -> int:
        """Training envs stepped side by side (1 unless the algorithm has ``n_envs``)."""
        return int(getattr(self, "n_envs", 1))


@dataclass
class SB3Config(TrainConfig):
    """Settings of Stable-Baselines3's gradient methods (PPO, SAC): envs, network, return normalisation."""

    n_envs: int = _opt(8, low=1, high=64)
    """training envs stepped side by side, one policy call for all (env i seeded seed + i)"""
    learning_rate: float = _opt(3e-4, low=0.0, high=1.0, open_low=True)
    """Adam's step size"""
    batch_size: int = _opt(400, low=2, high=10**6)
    """the minibatch size (transitions)"""
    gamma: float = _opt(0.995, low=0.0, high=1.0)
    """discount factor (also the return scale of the reward normalisation)"""
    net_arch: list[int] = field(default_factory=lambda: [64, 64], metadata=_meta(low=1, high=1024))
    """hidden layer sizes of the actor and the critic (a JSON list, at most 8 layers)"""
    activation: str = _opt("tanh", choices=ACTIVATIONS)
    """activation of the hidden layers: tanh or relu"""
    norm_reward: bool = True
    """scale rewards by the running std of the discounted return (VecNormalize; observations are always normalised)"""

    def validate(self) -> None:
        super().validate()
        if len(self.net_arch) > 8:
            raise NmGymError(f"net_arch has at most 8 layers, got {self.net_arch!r}")


@dataclass
class PPOConfig(SB3Config):
    """PPO (Schulman et al. 2017; SB3's PPO): the shipped family recipe, PPO-Lagrangian on the task family.

    The defaults train ``train/agents/family``: NM-p at p = 0.2 with 0.95 x each task's
    probe-calibrated k as the residual's base, the cost against 0.94 x the cap and the
    joint speed limits, 8 envs x 300 steps per rollout, 300k steps, a checkpoint every 50k
    (the experiment scores them on the validation tasks).
    """

    algo: ClassVar[str] = "ppo"

    n_steps: int = _opt(300, low=1, high=100_000)
    """steps per env per rollout (an update sees n_steps x n_envs transitions, at most 10**6)"""
    n_epochs: int = _opt(10, low=1, high=1000)
    """passes of minibatch updates over each rollout"""
    gae_lambda: float = _opt(0.95, low=0.0, high=1.0)
    """GAE's lambda (the bias-variance trade-off of the advantage estimate)"""
    clip_range: float = _opt(0.2, low=0.0, high=10.0, open_low=True)
    """PPO's probability-ratio clip"""
    ent_coef: float = _opt(0.0, low=0.0, high=1e3)
    """the entropy bonus weight in the loss"""
    vf_coef: float = _opt(0.5, low=0.0, high=1e3)
    """the value loss weight in the loss"""
    max_grad_norm: float = _opt(0.5, low=0.0, high=1e6, open_low=True)
    """the largest gradient norm of an update (clipped above)"""
    log_std_init: float = _opt(-2.0, low=-20.0, high=5.0)
    """initial log standard deviation of the Gaussian policy (-2: exploration noise 0.14 of the action range's half-width)"""

    def validate(self) -> None:
        super().validate()
        if self.n_steps * self.n_envs > 10**6:
            raise NmGymError(f"n_steps x n_envs must be at most 10**6 transitions, got {self.n_steps} x {self.n_envs}")


@dataclass
class SACConfig(SB3Config):
    """SAC (Haarnoja et al. 2018; SB3's SAC, entropy coefficient tuned automatically) on the same action and observation."""

    algo: ClassVar[str] = "sac"

    total_timesteps: int = _opt(100_000, low=1, high=10**9)
    """env steps to train for, over all envs (a resumed run counts the checkpoint's steps)"""
    constraint: str = _opt("none", choices=CONSTRAINTS)
    """how training handles the cap: none (the benchmark's own reward: crossing the cap ends the episode and costs 5 m), lagrangian (limit_mode cost, the reward r - lambda c, lambda updated per rollout) or penalty (the same cost at a fixed lambda = cost_penalty)"""
    n_envs: int = _opt(1, low=1, high=64)
    """training envs stepped side by side (env i seeded seed + i)"""
    learning_rate: float = _opt(7.3e-4, low=0.0, high=1.0, open_low=True)
    """Adam's step size (actor, critic and entropy coefficient)"""
    batch_size: int = _opt(256, low=2, high=10**6)
    """the minibatch size (transitions)"""
    gamma: float = _opt(0.99, low=0.0, high=1.0)
    """discount factor (also the return scale of the reward normalisation)"""
    buffer_size: int = _opt(300_000, low=1, high=2_000_000)
    """replay buffer capacity (transitions; saved with every checkpoint)"""
    learning_starts: int = _opt(2_000, low=0, high=10**9)
    """random-action steps before the first update"""
    tau: float = _opt(0.02, low=0.0, high=1.0, open_low=True)
    """target network soft-update rate"""
    train_freq: int = _opt(8, low=1, high=10**6)
    """env steps (per env) between updates"""
    gradient_steps: int = _opt(8, low=-1, high=10_000)
    """gradient steps per update (-1: as many as env steps)"""

    def validate(self) -> None:
        super().validate()
        if self.gradient_steps == 0:
            raise NmGymError("gradient_steps must be -1 or >= 1, got 0")


@dataclass
class ARSConfig(TrainConfig):
    """ARS (augmented random search, Mania, Guy & Recht 2018; sb3-contrib's ARS): the shipped matched-torque recipe.

    Each update runs one deterministic episode of each of ``2 n_delta`` perturbed linear
    policies ``theta +- delta_std delta_i`` and steps ``theta`` along their return
    differences; no action noise, so the constraint is paid by the policies it evaluates.
    One episode per candidate (the benchmark is deterministic: one episode is a candidate's
    exact return); on the native vector env the candidates run side by side, one sub-env
    each (:class:`~nm_gym.train.ars.FeasibleStepARS`).
    The defaults train ``train/agents/matched_torque``: the NM-p* residual at 0.95 x k*,
    log-gain smoothing 0.2, 13 inputs (det J, the phase's harmonics 1..4, laps, time
    left, ramp, running peak torque), the cap as a fixed penalty of 20 m per unit of excess
    over 0.98 x cap, feasibility-checked steps (3 halvings), 1.6M steps.
    """

    algo: ClassVar[str] = "ars"

    env_id: str = _opt(MATCHED_TORQUE_ID, choices=BENCHMARK_IDS)
    """the benchmark to train on: nm_gym/PA10MatchedTorque-v1 (the study's circle under CS-1's peak torque), nm_gym/PA10MatchedTorqueServo-v1 (the same under velocity servos, its cap measured there) or nm_gym/PA10PathFamily-v1 (a new task every episode)"""
    total_timesteps: int = _opt(1_600_000, low=1, high=10**9)
    """env steps to train for (a resumed run counts the checkpoint's steps)"""
    checkpoint_freq: int = _opt(200_000, low=0, high=10**9)
    """env steps between checkpoints (RUN/checkpoints/STEPS/: an agent plus the learner state that --resume needs), taken at the first update boundary past each multiple; 0: none"""
    nm_power_p: float | None = _opt(None, low=0.0, high=0.99)
    """exponent p of the residual's base command c = k sgn(det J) |det J|^(1-p) (0 is NM, study eq. 8); none: the matched-torque task's NM-p* from nm_gym.references (p and k written into the run's config when training starts)"""
    log_gain_smoothing: float = _opt(0.2, low=0.0, high=1.0, open_low=True)
    """fraction of its distance to the action's target that l moves per step, before the log_gain_step limit (a first-order low pass)"""
    drop_obs_fields: list[str] = field(
        default_factory=lambda: list(ARS_DROP_OBS_FIELDS), metadata=_meta(choices=ALL_OBSERVATION_FIELD_NAMES)
    )
    """observation fields the agent does not see (names of the benchmark's observation: nm_gym.envs.circle_tracking.OBSERVATION_FIELDS, and a family's task, preview and pose fields, nm_gym.envs.path_tracking; as a JSON list)"""
    obs_phase_harmonics: int = _opt(4, low=1, high=16)
    """J: the agent sees the path phase's harmonics cos(j q*), sin(j q*) for j = 1..J (J > 1 appends 2..J to the env's j = 1)"""
    constraint: str = _opt("penalty", choices=CONSTRAINTS)
    """how training handles the cap: none (the benchmark's own reward: crossing the cap ends the episode and costs 5 m) or penalty (limit_mode cost, the reward r - cost_penalty c); ARS has no rollouts to update a Lagrange multiplier from"""
    cost_cap_fraction: float = _opt(0.98, low=0.0, high=1.0, open_low=True)
    """penalty: the cost charges the running peak joint torque above this fraction of the cap and the joint speeds above this fraction of their limits"""
    learning_rate: float = _opt(0.01, low=0.0, high=1.0, open_low=True)
    """ARS's step size (divided by n_top x the std of the candidates' returns)"""
    n_delta: int = _opt(8, low=1, high=1024)
    """random directions per update (the update runs 2 n_delta episodes)"""
    n_top: int = _opt(8, low=1, high=1024)
    """best directions used by the update (at most n_delta)"""
    delta_std: float = _opt(0.005, low=0.0, high=10.0, open_low=True)
    """the perturbation's scale (parameter units)"""
    feasible_steps: int = _opt(3, low=0, high=20)
    """after each update the new policy's own deterministic episode must keep the constraint, else the step is halved, up to this many times, then dropped (FeasibleStepARS); 0: sb3-contrib's ARS"""
    common_tasks: bool = False
    """the native vector env: every episode of a batch (an update's 2 n_delta candidates, a line search's halvings) starts from one reset seed, so on a task family they all run one task, drawn anew per batch (common random numbers: the return differences are the directions', not the tasks')"""

    def validate(self) -> None:
        super().validate()
        if self.constraint == "lagrangian":
            raise NmGymError(
                'ARS takes constraint "none" or "penalty": "lagrangian" updates its multiplier from rollouts ARS does not have'
            )
        if self.n_top > self.n_delta:
            raise NmGymError(f"n_top must be <= n_delta ({self.n_delta}), got {self.n_top!r}")
        if self.common_tasks and self.vec_env == "dummy":
            raise NmGymError("common_tasks runs an update's candidates side by side on the native vector env; vec_env dummy has one env")

    @property
    def n_training_envs(self) -> int:
        """Sub-envs of the training env: on the native vector env, one per candidate (2 n_delta) and at least one per
        halving of the feasibility check (``feasible_steps + 1``), run side by side; else one env, one episode after the other."""
        if self.vec_env == "dummy":
            return 1
        return max(2 * self.n_delta, self.feasible_steps + 1)


CONFIG_CLASSES: dict[str, type[TrainConfig]] = {"ppo": PPOConfig, "sac": SACConfig, "ars": ARSConfig}


def config_class(algo: str) -> type[TrainConfig]:
    """The config dataclass of ``algo`` (``"ppo"``, ``"sac"`` or ``"ars"``)."""
    if algo not in CONFIG_CLASSES:
        raise NmGymError(f"algo must be one of {sorted(CONFIG_CLASSES)}, got {algo!r}")
    return CONFIG_CLASSES[algo]


# -- strict field values ---------------------------------------------------------------------------
_HINTS: dict[str, dict[str, Any]] = {}
_HELP: dict[str, dict[str, str]] = {}


def _hints(cls: type[TrainConfig]) -> dict[str, Any]:
    key = f"{cls.__module__}.{cls.__qualname__}"
    if key not in _HINTS:
        _HINTS[key] = typing.get_type_hints(cls)
    return _HINTS[key]


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _checked(f: dataclasses.Field[Any], hint: Any, value: Any) -> Any:
    """``value`` of field ``f`` checked against its type (strictly, as from JSON) and its bounds or choices."""
    name, meta = f.name, f.metadata
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    optional = origin in (typing.Union, types.UnionType) and type(None) in args
    if optional:
        if value is None:
            return None
        hint = next(a for a in args if a is not type(None))
        origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is bool:
        if not isinstance(value, bool):
            raise NmGymError(f"{name} must be true or false, got {value!r} ({type(value).__name__})")
        return value
    if hint is int:
        if not _is_int(value):
            raise NmGymError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
        _bounds(name, value, meta)
        return value
    if hint is float:
        if not (_is_int(value) or isinstance(value, float)) or not math.isfinite(value):
            raise NmGymError(f"{name} must be a finite number, got {value!r} ({type(value).__name__})")
        _bounds(name, float(value), meta)
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise NmGymError(f"{name} must be a string, got {value!r} ({type(value).__name__})")
        if meta.get("choices") and value not in meta["choices"]:
            raise NmGymError(f"{name} must be one of {list(meta['choices'])}, got {value!r}")
        return value
    if origin is list:
        (item,) = args
        if not isinstance(value, list):
            raise NmGymError(f"{name} must be a JSON list, got {value!r} ({type(value).__name__})")
        if item is str:
            if not all(isinstance(v, str) for v in value):
                raise NmGymError(f"{name} must be a list of strings, got {value!r}")
            unknown = [v for v in value if meta.get("choices") and v not in meta["choices"]]
            if unknown:
                raise NmGymError(f"{name}: unknown {unknown}; known: {list(meta['choices'])}")
        elif item is int:
            if not all(_is_int(v) for v in value):
                raise NmGymError(f"{name} must be a list of integers, got {value!r}")
            for v in value:
                _bounds(name, v, meta)
        return list(value)
    raise NmGymError(f"{name}: unsupported field type {hint!r}")  # pragma: no cover (a new field of another type)


def _bounds(name: str, value: float, meta: Mapping[str, Any]) -> None:
    low, high, open_low = meta.get("low"), meta.get("high"), meta.get("open_low", False)
    if low is not None and (value <= low if open_low else value < low):
        raise NmGymError(f"{name} must be {'>' if open_low else '>='} {low:g}, got {value!r}")
    if high is not None and value > high:
        raise NmGymError(f"{name} must be <= {high:g}, got {value!r}")


def config_from_dict(data: Any, where: str = "config") -> TrainConfig:
    """A validated config from its JSON form (:meth:`TrainConfig.to_dict`; missing fields take the defaults).

    Args:
        data: the parsed JSON object; ``"algo"`` picks the class.
        where: what the data came from, for the messages (e.g. a file name).

    Raises:
        NmGymError: not an object, an unknown algo, format or field, or a bad value, naming ``where``.
    """
    if not isinstance(data, dict):
        raise NmGymError(f"{where}: a config must be a JSON object, got {type(data).__name__}")
    body = dict(data)
    fmt = body.pop("format", CONFIG_FORMAT)
    if fmt != CONFIG_FORMAT:
        raise NmGymError(f"{where}: config format must be {CONFIG_FORMAT}, got {fmt!r}")
    algo = body.pop("algo", None)
    try:
        cls = config_class(algo)  # type: ignore[arg-type]
    except NmGymError as exc:
        raise NmGymError(f"{where}: {exc}") from None
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(body) - names)
    if unknown:
        raise NmGymError(f"{where}: unknown {cls.__name__} field(s) {unknown}")
    config = cls()
    for name, value in body.items():
        setattr(config, name, value)
    try:
        config.validate()
    except NmGymError as exc:
        raise NmGymError(f"{where}: {exc}") from None
    return config


def read_json_file(path: str | Path, what: str) -> Any:
    """A JSON file's value, refused (naming the file) when missing, larger than 1 MB, nested too deep or malformed."""
    p = Path(path)
    try:
        if p.stat().st_size > MAX_CONFIG_BYTES:
            raise NmGymError(f"{what} {str(p)!r} is larger than {MAX_CONFIG_BYTES} bytes")
        return json.loads(p.read_text())
    except OSError as exc:
        raise NmGymError(f"{what} {str(p)!r} cannot be read: {exc}") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise NmGymError(f"{what} {str(p)!r} is not valid JSON: {type(exc).__name__}: {str(exc)[:200]}") from None


def load_config(path: str | Path) -> TrainConfig:
    """A run's or an agent's ``config.json``, strictly validated.

    Raises:
        NmGymError: naming the file and the bad field.
    """
    return config_from_dict(read_json_file(path, "config"), str(path))


def make_config(algo: str, overrides: Mapping[str, Any] | None = None) -> TrainConfig:
    """The algorithm's defaults (the shipped recipe) with ``overrides`` (JSON-typed values), validated."""
    return config_from_dict({"algo": algo, **dict(overrides or {})}, "config")


# -- --help from the field docstrings --------------------------------------------------------------
def field_help(cls: type[TrainConfig]) -> dict[str, str]:
    """``{field: help text}``: the string literal under each field in the class body (the nearest class's wins).

    Read from the source, as tyro reads CleanRL's ``Args``; cached per class.
    """
    key = f"{cls.__module__}.{cls.__qualname__}"
    if key in _HELP:
        return _HELP[key]
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not (isinstance(klass, type) and issubclass(klass, TrainConfig)):
            continue
        tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        body = tree.body[0].body  # type: ignore[attr-defined]
        for node, nxt in itertools.pairwise(body):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                out[node.target.id] = " ".join(nxt.value.value.split())
    _HELP[key] = out
    return out


def option_name(field_name: str) -> str:
    """``--field-name`` of a field."""
    return "--" + field_name.replace("_", "-")


def _cli_value(hint: Any, text: str) -> Any:
    """A command-line string as the JSON-typed value of a field of type ``hint`` (checked strictly afterwards)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if type(None) in args:
        if text.strip().lower() in ("none", "null"):
            return None
        hint = next(a for a in args if a is not type(None))
        origin = typing.get_origin(hint)
    if hint is bool:
        low = text.strip().lower()
        if low not in ("true", "false"):
            raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
        return low == "true"
    if hint is int:
        if not re.fullmatch(r"\s*[+-]?\d{1,30}\s*", text):
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
        return int(text)
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if origin is list:
        try:
            value = json.loads(text)
        except (json.JSONDecodeError, RecursionError):
            raise argparse.ArgumentTypeError(f"expected a JSON list, got {text!r}") from None
        if not isinstance(value, list):
            raise argparse.ArgumentTypeError(f'expected a JSON list such as ["a", "b"] or [64, 64], got {text!r}')
        return value
    return text


def add_config_options(parser: argparse.ArgumentParser, cls: type[TrainConfig], skip: Sequence[str] = ()) -> None:
    """One ``--field-name`` option per field of ``cls``, its help the field's docstring and default (unset values stay absent)."""
    hints, helps, defaults = _hints(cls), field_help(cls), cls()
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        hint = hints[f.name]
        default = getattr(defaults, f.name)
        parser.add_argument(
            option_name(f.name),
            dest=f.name,
            type=functools.partial(_cli_value, hint),
            default=argparse.SUPPRESS,
            metavar=_metavar(hint, f),
            help=f"{helps.get(f.name, '')} (default: {json.dumps(default)})".replace("%", "%%"),
        )


def _metavar(hint: Any, f: dataclasses.Field[Any]) -> str:
    if f.metadata.get("choices") and hint is str:
        return "{" + ",".join(f.metadata["choices"]) + "}"
    args = typing.get_args(hint)
    base = next((a for a in args if a is not type(None)), hint) if args and type(None) in args else hint
    name = {bool: "true|false", int: "INT", float: "X", str: "TEXT"}.get(base, "JSON")
    return f"{name}|none" if type(None) in args else name


def config_from_namespace(cls: type[TrainConfig], values: Mapping[str, Any]) -> dict[str, Any]:
    """The config fields among parsed ``values`` (the options given on the command line)."""
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in values.items() if k in names}
