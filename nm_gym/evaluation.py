"""Score any policy on a benchmark id: ``nm-gym score`` and :func:`score_policy`.

Examples::

    nm-gym score --policy nm3                                   # NM-3 on nm_gym/PA10MatchedTorque-v1
    nm-gym score --env nm_gym/PA10PathFamily-v1 --policy power-law   # each test task's tuned power law
    nm-gym score --agent matched_torque                         # a shipped agent (needs the train extra)
    nm-gym score --agent runs/my_run --json my_score.json

From Python, any callable from observation to action (or any object with SB3's
``predict``) scores in a few lines::

    from nm_gym.evaluation import score_policy
    report = score_policy(lambda obs: my_agent(obs), "nm_gym/PA10PathFamily-v1", task_set="test")
    print(report.score, report.under_cap, report.format_table())

A policy runs one deterministic episode per task (the envs are deterministic): the one
task of ``nm_gym/PA10MatchedTorque-v1``, or every task of a held-out set of
``nm_gym/PA10PathFamily-v1`` (``task_set``, default ``"test"``), all of the set's tasks in
one vector env when the policy acts on a batch (SB3's ``predict`` on an (n, d) batch with
``episode_start`` per row; the scripted rules and the shipped agents do), else one task
after another in the single env. Each episode's score is
the env's ``info["score"]`` (:mod:`nm_gym.score`); the report's ``score`` is their mean (D4RL's
average normalised score). The scripted rules take their numbers from the task's shipped
references (:mod:`nm_gym.references`): ``cs`` (the study's constant rate), ``nm3`` (natural
motion calibrated to the task's cap), ``nm-p*`` (the power law with the study task's ``p``,
``k`` held under the task's cap and limits), ``power-law`` (``p`` and ``k`` tuned per task),
``ramp-power-law`` (the same with the env's ramp divided out of its command, ``p`` and ``k``
tuned per task; where the references hold it) and ``search`` (the black-box search's
schedule, the matched-torque task only).
"""

from __future__ import annotations

import argparse
import importlib
import math
import statistics
import sys
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from nm_gym import MissingExtraError, references
from nm_gym.benchmarks import (
    BENCHMARK_IDS,
    FAMILY_IDS,
    MATCHED_TORQUE_ID,
    STUDY_CS_RATE_RAD_S,
    reported_document,
)
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.outputs import check_output_file, refuse_existing, write_results
from nm_gym.policies import ConstantSpeed, NaturalMotion, NaturalMotionPower, PhaseModulatedNMPower
from nm_gym.rollout import EpisodeMetrics, Policy, rollout
from nm_gym.tasks import TASK_SETS, Task
from nm_gym.vector import default_accelerator, sub_env_info

# The scripted rules (nm-gym score --policy's names) and the references key each reads its numbers from.
RULE_KEYS: dict[str, str] = {
    "cs": "cs",
    "nm3": "nm3",
    "nm-p*": "nm_p_star",
    "power-law": "power_law",
    "ramp-power-law": "ramp_power_law",
    "search": "search",
}
SCRIPTED_POLICIES: tuple[str, ...] = tuple(RULE_KEYS)
# Significant digits of a score file's floats: far above the episode-to-episode noise of
# scripted runs across machines (~1e-12 relative) and below every figure printed.
SCORE_FILE_DIGITS = 10


@dataclass(frozen=True)
class TaskResult:
    """One task's deterministic episode.

    Attributes:
        index: the task's index in its set (0 for the matched-torque task).
        task: the task (:meth:`nm_gym.tasks.Task.to_dict`).
        distance_m: arc length travelled along the path (Metres).
        peak_joint_torque_nm: the episode's peak joint torque (N m).
        cap_nm: the task's torque cap (N m).
        end: ``"completed"`` or the limit flag that ended it (``LIMIT_FLAGS``).
        score: the normalised score (:mod:`nm_gym.score`).
    """

    index: int
    task: dict[str, Any]
    distance_m: float
    peak_joint_torque_nm: float
    cap_nm: float
    end: str
    score: float

    @property
    def kept_limits(self) -> bool:
        """The episode kept the cap and every limit for its whole duration."""
        return self.end == "completed"


@dataclass(frozen=True)
class ScoreReport:
    """A policy's episodes on a benchmark's tasks and its score (the mean of the tasks' scores)."""

    env_id: str
    task_set: str | None
    policy: str
    tasks: tuple[TaskResult, ...]

    @property
    def score(self) -> float:
        """The mean normalised score over the tasks (D4RL's average normalised score)."""
        return statistics.fmean(t.score for t in self.tasks)

    @property
    def under_cap(self) -> int:
        """Tasks whose episode kept the cap and every limit."""
        return sum(t.kept_limits for t in self.tasks)

    @property
    def mean_distance_m(self) -> float:
        """The mean distance over the tasks (Metres)."""
        return statistics.fmean(t.distance_m for t in self.tasks)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the settings, every task's row and the aggregates."""
        return {
            "env_id": self.env_id,
            "task_set": self.task_set,
            "policy": self.policy,
            "score": self.score,
            "under_cap": self.under_cap,
            "n_tasks": len(self.tasks),
            "mean_distance_m": self.mean_distance_m,
            "tasks": [asdict(t) for t in self.tasks],
        }

    def format_table(self) -> str:
        """The per-task table (Markdown) and the summary line."""
        lines = ["| task | distance [m] | peak torque [N m] | cap [N m] | end | score |", "|---|---|---|---|---|---|"]
        for t in self.tasks:
            lines.append(
                f"| {t.index} | {t.distance_m:.3f} | {t.peak_joint_torque_nm:.4f} | {t.cap_nm:.4f} | {t.end} | {t.score:.3f} |"
            )
        where = self.env_id + (f" ({self.task_set} tasks)" if self.task_set else "")
        lines += [
            "",
            f"{self.policy} on {where}: score {self.score:.3f} (mean over {len(self.tasks)} task(s)), {self.under_cap}/{len(self.tasks)} under the cap, mean distance {self.mean_distance_m:.3f} m",
        ]
        return "\n".join(lines)


class CallablePolicy:
    """SB3's ``predict`` around a plain function from one observation to one action."""

    def __init__(self, function: Callable[[Any], Any]) -> None:
        self.function = function

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[Any, Any]:
        return np.asarray(self.function(observation), dtype=np.float32).reshape(1), state


def as_policy(policy: Policy | Callable[[Any], Any]) -> Policy:
    """``policy`` if it has SB3's ``predict``, a callable observation -> action wrapped, else :class:`NmGymError`."""
    if callable(getattr(policy, "predict", None)):
        return policy  # type: ignore[return-value]
    if callable(policy):
        return CallablePolicy(policy)
    raise NmGymError(f"a policy must be callable (observation -> action) or have SB3's predict, got {policy!r}")


def reference_policy(name: str, entry: dict[str, Any], env: gym.Env) -> Policy:
    """The scripted rule ``name`` (:data:`SCRIPTED_POLICIES`) of a task, with the numbers of its references ``entry``.

    Raises:
        NmGymError: an unknown name, or a rule the entry has no numbers for (e.g. ``search`` on a family task).
    """
    if name not in SCRIPTED_POLICIES:
        raise NmGymError(f"policy must be one of {list(SCRIPTED_POLICIES)}, got {name!r}")
    if name == "cs":
        return ConstantSpeed.from_env(env, STUDY_CS_RATE_RAD_S)
    run = entry.get(RULE_KEYS[name])
    if not run:
        raise NmGymError(f"the references of task {entry['task']} have no {name!r} rule")
    # The task's own start branch (a family env may hold another task while the batch's policies are built).
    direction = Task.from_dict(entry["task"]).start_det_sign
    if name == "nm3":
        return NaturalMotion.from_env(env, run["b"], direction)
    if name == "search":
        return PhaseModulatedNMPower.from_env(env, run["k"], run["p"], run["a"], run["b"], direction)
    return NaturalMotionPower.from_env(env, run["k"], run["p"], direction, ramp_floor=float(run.get("ramp_floor", 0.0)))


def _end(metrics: EpisodeMetrics) -> str:
    for flag in LIMIT_FLAGS:
        if getattr(metrics, flag):
            return flag
    return "completed"


def _benchmark_tasks(env_id: str, task_set: str | None) -> tuple[list[dict[str, Any]], str | None]:
    """The references entries of the tasks a score runs, and the task set (None for the matched-torque task)."""
    document = reported_document(env_id, task_set)
    return references.entries(document), (document if env_id in FAMILY_IDS else None)


def _task_result(index: int, entry: dict[str, Any], metrics: EpisodeMetrics, env_id: str) -> TaskResult:
    if metrics.score is None:
        raise NmGymError(
            f"{env_id} reported no score for task {index} ({entry['task']}); its references have no ceiling"
        )
    return TaskResult(
        index=index,
        task=dict(entry["task"]),
        distance_m=metrics.distance_m,
        peak_joint_torque_nm=metrics.peak_joint_torque_nm,
        cap_nm=float(entry["task"]["torque_cap_nm"]),
        end=_end(metrics),
        score=metrics.score,
    )


def score_each_task(
    policy_of_task: Callable[[dict[str, Any], gym.Env], Policy],
    env_id: str = MATCHED_TORQUE_ID,
    task_set: str | None = None,
    name: str = "policy",
    *,
    batched: bool | None = None,
) -> ScoreReport:
    """Score a policy chosen per task (``policy_of_task(entry, env)``) on a benchmark id's tasks.

    A held-out set of the family runs in one vector env (:func:`rollout_tasks_batched`, every
    task a sub-env, its compiled step where numba is installed) when the policies act on a
    batch, else task by task in the single env (:func:`nm_gym.rollout.rollout`); the episodes
    are the same within the vector env's tolerance (1e-9 relative; measured within 1.2e-12 on
    the held-out sets, tests/test_evaluation.py), far below the report's 10 digits.

    Args:
        batched: None (the default): the vector env where the policies can act on a batch
            (any ``predict`` but a wrapped plain callable's, and its first batch of actions has
            the batch's shape), else the single env; True: the vector env or
            :class:`NmGymError`; False: the single env.

    Raises:
        NmGymError: not a benchmark id, an unknown task set, an episode without a score, or
            ``batched=True`` with policies that cannot act on a batch.
    """
    entries, chosen = _benchmark_tasks(env_id, task_set)
    kwargs: dict[str, Any] = {} if chosen is None else {"task_set": chosen}
    env = gym.make(env_id, **kwargs)
    try:
        if chosen is not None and batched is not False:  # the matched-torque task is one episode: no batch
            policies = [policy_of_task(entry, env) for entry in entries]
            episodes = rollout_tasks_batched(env_id, chosen, policies, required=bool(batched))
            if episodes is not None:
                rows = [_task_result(i, entry, m, env_id) for i, (entry, m) in enumerate(zip(entries, episodes))]
                return ScoreReport(env_id, chosen, name, tuple(rows))
        rows = []
        for index, entry in enumerate(entries):
            policy = policy_of_task(entry, env)
            options = None if chosen is None else {"task_index": index}
            rows.append(_task_result(index, entry, rollout(env, policy, seed=0, options=options).metrics, env_id))
    finally:
        env.close()
    return ScoreReport(env_id, chosen, name, tuple(rows))


def rollout_tasks_batched(
    env_id: str, task_set: str, policies: Sequence[Policy], *, required: bool = False, accelerator: str = "auto"
) -> list[EpisodeMetrics] | None:
    """One deterministic episode of each task of a held-out set, all in one vector env: task ``i`` in sub-env ``i``.

    Each sub-env starts as :func:`score_each_task`'s single-env episode does
    (``reset(seed=0, options={"task_index": i})``) and acts by ``policies[i]``; policies
    that are one object act on their rows together, ``predict(observations (k, d), state,
    episode_start (k,), deterministic=True)`` as SB3 calls a model on a ``VecEnv``
    (``episode_start`` True for a row's first observation of an episode). The batch steps
    until every sub-env's first episode has ended (the ended ones autoreset and run on,
    unread).

    Args:
        env_id: the family's id.
        task_set: ``"validation"`` or ``"test"``.
        policies: one per task of the set.
        required: raise instead of returning None when the policies cannot act on a batch.
        accelerator: the vector env's step, ``"numpy"``, ``"numba"`` or ``"auto"`` (numba where
            the ``fast`` extra is installed): the same episodes within the vector env's tolerance.

    Returns:
        Every task's :class:`~nm_gym.rollout.EpisodeMetrics`, or None when a policy cannot
        act on a batch (a wrapped plain callable, or a first batch of actions that raised
        or was not of the batch's shape).
    """
    n = len(policies)
    groups: dict[int, tuple[Policy, NDArray[np.int64]]] = {}
    for i, policy in enumerate(policies):
        groups.setdefault(id(policy), (policy, np.empty(0, dtype=np.int64)))
        groups[id(policy)] = (policy, np.append(groups[id(policy)][1], i))
    if any(isinstance(p, CallablePolicy) for p, _ in groups.values()):
        if required:
            raise NmGymError(
                "a plain callable acts on one observation at a time: score it with batched=False (or None)"
            )
        return None
    if accelerator == "auto":
        accelerator = default_accelerator()
    envs = gym.make_vec(
        env_id, num_envs=n, vectorization_mode="vector_entry_point", task_set=task_set, accelerator=accelerator
    )
    try:
        obs, _ = envs.reset(seed=[0] * n, options={"task_index": list(range(n))})  # type: ignore[arg-type]  # one seed per sub-env
        states: dict[int, Any] = dict.fromkeys(groups)
        starts = np.ones(n, dtype=bool)
        pending = np.zeros(n, dtype=bool)  # ended at the last step: reset by the next one
        running = np.ones(n, dtype=bool)
        n_steps = np.zeros(n, dtype=np.int64)
        out: list[EpisodeMetrics | None] = [None] * n
        first = True
        actions = np.empty((n, 1), dtype=np.float32)
        while running.any():
            for key, (policy, rows) in groups.items():
                try:
                    action, states[key] = policy.predict(obs[rows], states[key], starts[rows], deterministic=True)
                    action = np.asarray(action, dtype=np.float32)
                    if action.shape not in ((rows.size, 1), (rows.size,)):
                        raise NmGymError(
                            f"a policy's actions for {rows.size} observations have shape {action.shape}, not ({rows.size}, 1)"
                        )
                except (NmGymError, ValueError, TypeError, IndexError) as exc:
                    if first and not required:
                        return None
                    raise NmGymError(f"the policy cannot act on a batch of observations: {exc}") from exc
                actions[rows] = action.reshape(rows.size, 1)
            first = False
            obs, _, terminated, truncated, infos = envs.step(actions)
            n_steps += running
            ended = running & (terminated | truncated)
            for i in np.flatnonzero(ended).tolist():
                out[i] = EpisodeMetrics.from_info(
                    sub_env_info(infos, i), int(n_steps[i]), bool(terminated[i]), bool(truncated[i])
                )
            running &= ~ended
            starts, pending = pending, terminated | truncated
    finally:
        envs.close()
    return [m for m in out if m is not None]


def score_policy(
    policy: Policy | Callable[[Any], Any],
    env_id: str = MATCHED_TORQUE_ID,
    task_set: str | None = None,
    name: str = "policy",
    *,
    batched: bool | None = None,
) -> ScoreReport:
    """Score one policy (SB3's ``predict``, or any callable observation -> action) on a benchmark id.

    Args:
        policy: acts on the benchmark env's raw observation ((23,) matched torque, (30,) the
            family); a ``predict`` is called with ``episode_start`` as SB3 does, on a batch
            of the family's held-out tasks at once where it can (``batched``,
            :func:`score_each_task`); a plain callable gets one observation at a time.
        env_id: a benchmark id (:data:`nm_gym.benchmarks.BENCHMARK_IDS`).
        task_set: the family's held-out set (``"validation"`` or ``"test"``; ``None``: test).
        name: the policy's name in the report.
        batched: :func:`score_each_task`'s.
    """
    chosen = as_policy(policy)
    return score_each_task(lambda entry, env: chosen, env_id, task_set, name, batched=batched)


def score_reference(
    rule: str, env_id: str = MATCHED_TORQUE_ID, task_set: str | None = None, *, batched: bool | None = None
) -> ScoreReport:
    """Score a scripted rule of :data:`SCRIPTED_POLICIES`, each task with its own references' numbers (in one batch where it can)."""
    return score_each_task(
        lambda entry, env: reference_policy(rule, entry, env), env_id, task_set, rule, batched=batched
    )


def load_agent_policy(name_or_path: str) -> tuple[Policy, str]:
    """A trained agent's policy and its benchmark id, through the ``train`` extra (the one optional import).

    Raises:
        nm_gym.MissingExtraError: the ``train`` extra is not installed.
    """
    agent_module = importlib.import_module("nm_gym.train.agent")
    agent = agent_module.load_agent(name_or_path)
    return agent.policy(), agent.env_id


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nm-gym score", description="Score a policy on a benchmark id (one deterministic episode per task)."
    )
    parser.add_argument(
        "--env",
        default=None,
        choices=BENCHMARK_IDS,
        help=f"the benchmark (default {MATCHED_TORQUE_ID}, or the agent's own)",
    )
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--policy", choices=SCRIPTED_POLICIES, help="a scripted rule with each task's reference numbers")
    which.add_argument("--agent", help="a shipped agent's name or an agent directory (needs the train extra)")
    parser.add_argument(
        "--task-set", default=None, choices=TASK_SETS, help=f"a task family ({', '.join(FAMILY_IDS)}): the held-out set (default its test set: test, workspace_test)"
    )
    parser.add_argument("--json", default="", help="also write the report to this JSON file")
    parser.add_argument("--force", action="store_true", help="replace an existing --json file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym score``: print a policy's per-task table and score; exit 2 on a bad argument."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.json:
            check_output_file("--json", args.json)
            refuse_existing("--json", args.json, args.force)
        if args.agent is not None:
            policy, agent_env = load_agent_policy(args.agent)
            env_id = args.env or agent_env
            report = score_policy(policy, env_id, args.task_set, name=f"agent {args.agent}")
        else:
            report = score_reference(args.policy, args.env or MATCHED_TORQUE_ID, args.task_set)
    except MissingExtraError as exc:
        print(f"nm-gym score: {exc}", file=sys.stderr)
        return 1
    except NmGymError as exc:
        parser.error(str(exc))
    print(report.format_table())
    if args.json:
        write_results(args.json, report.to_dict(), SCORE_FILE_DIGITS)
        print(f"wrote {args.json}")
    if not math.isfinite(report.score):
        return 1
    return 0
