"""One runner for both protocols: ``nm-gym experiment --algo ars|ppo|sac [--seeds 0-7] [--config JSON] [--ship NAME]``.

N seeds, fixed before the run, train one config (the algorithm's defaults, the shipped
recipe, with ``--config`` on top) on a benchmark id, each in a worker of a local process
pool (``--workers``, default 2; the pool dies with the run: an error, Ctrl-C or SIGTERM
terminates it). Then, by the benchmark:

* ``nm_gym/PA10MatchedTorque-v1``: each seed's **final** model runs the task's one
  deterministic episode; nothing is chosen on it (its checkpoints' scores are drawn as the
  learning curve, never used).
* ``nm_gym/PA10PathFamily-v1``: each checkpoint and the final model run the 24
  **validation** tasks; the one with the most validation tasks kept under the cap and
  limits, then the highest mean validation score, then the later one, is chosen
  (feasible-first) and runs once on each of the 24 **test** tasks, which are reported.

Every episode is scored by :func:`nm_gym.evaluation.score_policy` on the raw benchmark env
with the loaded agent (:func:`nm_gym.train.agent.load_agent`), exactly what ``nm-gym score
--agent`` prints. The results file (``OUT/results.json``, :func:`nm_gym.outputs.write_results`
at :data:`RESULTS_DIGITS` significant digits with its provenance) holds one row per seed
(per task: distance, peak torque, end, score), and the statistics from rliable (Agarwal et
al. 2021; IQM with 95 % stratified-bootstrap confidence intervals) of the per-seed
benchmark score (the mean over its tasks of ``info["score"]``), the per-seed mean
distance, learned / NM-3 and learned / the strongest scripted rule of each task (the
scores' ratio, per seed and task: a task the learned episode fails counts 0; the
strongest of ``nm_p_star``, ``power_law``, ``ramp_power_law``, ``search`` on the
matched-torque task, ``power_law`` and ``ramp_power_law`` on the families, each where the
references hold it; each candidate's own ratio too), and the share of episodes under the cap. ``OUT/results.png``
draws them. The default seed is fixed by a rule stated in advance: the lower median of
the selection criterion (matched torque: the final model's score; family: the chosen
checkpoint's validation score).

``--ship NAME`` copies each seed's reported agent, ``results.json`` and ``default.json``
into ``train/agents/NAME/`` (refused if it exists unless ``--force``), built in a
temporary directory and renamed, so a failure leaves the shipped set as it was.
Nothing is written into the package without ``--ship``, and ``OUT`` is refused if it
exists unless ``--force``.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from matplotlib.figure import Figure
from rliable import library as rly
from rliable import metrics

from nm_gym import references
from nm_gym.benchmarks import (
    FAMILY_IDS,
    MATCHED_TORQUE_ID,
    MATCHED_TORQUE_SERVO_ID,
    PATH_FAMILY_ID,
    WORKSPACE_ID,
    held_out_sets,
    matched_torque_entry,
    reported_document,
)
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.evaluation import score_policy
from nm_gym.outputs import check_output_dir, refuse_existing, write_results
from nm_gym.rollout import rollout
from nm_gym.score import normalized_score
from nm_gym.tasks import Task
from nm_gym.train.agent import (
    AGENT_FILES,
    AGENTS_DIR,
    CONFIG_FILE,
    DEFAULT_FILE,
    RESULTS_FILE,
    CalibratedAgentPolicy,
    load_agent,
)
from nm_gym.train.config import (
    CONFIG_CLASSES,
    RUN_NAME_PATTERN,
    SEED_BOUND,
    TrainConfig,
    config_from_dict,
    read_json_file,
)
from nm_gym.train.core import CHECKPOINTS_DIR, LEARNER_FILE, train
from nm_gym.train.envs import resolve_vec_env
from nm_gym.train.pool import run_pool
from nm_gym.train.residual import resolve_base

RESULTS_FORMAT = 1
# Significant digits of a results file: far above what a row's figures mean (a learned
# episode's distance moves at the 1e-4 level under a 1e-11 rad start perturbation,
# nm-gym sensitivity) and far below what would churn the file between machines.
RESULTS_DIGITS = 8
MAX_SEEDS = 64
DEFAULT_REPS = 50_000  # rliable's default bootstrap replications
CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0
# The scripted rules a learned agent is compared with, per benchmark (the strongest of them per task).
STRONGEST_CANDIDATES: dict[str, tuple[str, ...]] = {
    MATCHED_TORQUE_ID: ("nm_p_star", "power_law", "ramp_power_law", "search"),
    PATH_FAMILY_ID: ("power_law", "ramp_power_law"),
    WORKSPACE_ID: ("power_law", "ramp_power_law"),
    MATCHED_TORQUE_SERVO_ID: ("nm_p_star", "power_law", "search"),
}
# The config fields each seed sets (the rest is the experiment's config).
SEED_FIELDS = ("seed", "runs_dir", "run_name", "progress_bar")
SELECTION_RULE = "feasible-first: the most validation tasks kept under the cap and limits, then the highest mean validation score, then the later checkpoint"
DEFAULT_RULE = "the lower median (rank (n - 1) // 2, ties to the lower seed) of the selection criterion: the reported model's validation score (family) or its score on the task (matched torque)"


@dataclass(frozen=True)
class ExperimentSettings:
    """Settings of ``nm-gym experiment`` (validated by :meth:`validate` before anything runs).

    Attributes:
        algo: ``"ppo"``, ``"sac"`` or ``"ars"``.
        seeds: the training seeds (2 to 64 distinct integers in [0, 2**32)).
        config: config fields on top of the algorithm's defaults (JSON values).
        out: the experiment's directory (the seeds' runs, ``results.json``, ``results.png``).
        workers: seeds trained at once (processes).
        reps: rliable's bootstrap replications.
        ship: copy the agents and results into ``train/agents/NAME/`` (empty: nowhere).
        force: replace an existing ``out`` or shipped set.
        command: the command line that ran the experiment (recorded in the results).
        max_tasks: score only the first N tasks of each held-out set (0: all): smoke runs
            only; their results say so, and the leaderboard does not read them.
        agents_dir: where ``ship`` puts the set (empty: ``train/agents``; tests use a scratch folder).
    """

    algo: str
    seeds: tuple[int, ...]
    config: Mapping[str, Any]
    out: str
    workers: int = 2
    reps: int = DEFAULT_REPS
    ship: str = ""
    force: bool = False
    command: str = ""
    max_tasks: int = 0
    agents_dir: str = ""

    @property
    def ship_root(self) -> Path:
        """The folder the shipped set goes into."""
        return Path(self.agents_dir) if self.agents_dir else AGENTS_DIR

    def validate(self) -> TrainConfig:
        """Check every setting and build the seeds' config; returns it resolved (seed 0's fields aside).

        Raises:
            NmGymError: naming the bad setting.
        """
        if self.algo not in CONFIG_CLASSES:
            raise NmGymError(f"algo must be one of {sorted(CONFIG_CLASSES)}, got {self.algo!r}")
        seeds = list(self.seeds)
        if not 2 <= len(seeds) <= MAX_SEEDS or len(set(seeds)) != len(seeds):
            raise NmGymError(f"seeds must be 2 to {MAX_SEEDS} distinct integers, got {len(seeds)} ({seeds[:8]}...)")
        for s in seeds:
            if isinstance(s, bool) or not isinstance(s, int) or not 0 <= s < SEED_BOUND:
                raise NmGymError(f"seeds must be integers in [0, 2**32), got {s!r}")
        for name, low, high in (("workers", 1, 16), ("reps", 100, 1_000_000), ("max_tasks", 0, 24)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise NmGymError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
        if not isinstance(self.config, Mapping):
            raise NmGymError(f"config must be a JSON object of config fields, got {self.config!r}")
        set_here = sorted(set(self.config) & {*SEED_FIELDS, "algo", "format"})
        if set_here:
            raise NmGymError(f"config must not set {set_here}: the experiment sets them per seed")
        if self.ship and (not RUN_NAME_PATTERN.match(self.ship) or self.ship in (".", "..")):
            raise NmGymError(f"ship must be one folder name of letters, digits, '.', '_', '-', got {self.ship!r}")
        check_output_dir("--out", self.out)
        refuse_existing("--out", self.out, self.force)
        if self.ship:
            check_output_dir("--ship", self.ship_root / self.ship)
            refuse_existing("--ship", self.ship_root / self.ship, self.force)
        config = config_from_dict({"algo": self.algo, **dict(self.config)}, "--config")
        return resolve_vec_env(resolve_base(config))


# -- one seed -----------------------------------------------------------------------------------------
def training_violations(run_dir: Path) -> dict[str, int]:
    """A run's training episodes (its Monitor files) and how many went over the cap: a limit flag, or a positive episode cost."""
    episodes = over = 0
    for path in sorted((run_dir / "monitor").glob("*.monitor.csv")):
        with path.open() as f:
            next(f)  # the Monitor's JSON header line
            for row in csv.DictReader(f):
                episodes += 1
                over += (
                    any(row.get(flag) == "True" for flag in LIMIT_FLAGS) or float(row.get("episode_cost") or 0.0) > 0.0
                )
    return {"training_episodes": episodes, "training_episodes_over_cap": over}


def candidates(run_dir: Path) -> list[tuple[int, Path]]:
    """``(steps, agent directory)`` of a run's checkpoints and its final model, by steps."""
    out: dict[int, Path] = {}
    for path in (run_dir / CHECKPOINTS_DIR).glob("*"):
        if path.name.isdigit() and (path / LEARNER_FILE).is_file():
            out[int(path.name)] = path
    final = json.loads((run_dir / LEARNER_FILE).read_text())["num_timesteps"]
    out[int(final)] = run_dir
    return sorted(out.items())


def study_task_run(
    agent_dir: Path, env_id: str, calibration_probes: int = 0, exponent_biases: Sequence[float] = (0.0,)
) -> dict[str, Any]:
    """An agent's deterministic episode on the study's own task (``nm_gym/PA10MatchedTorque-v1``'s: the home pose, the
    study's circle, CS-1's peak torque as the cap) pinned in the family ``env_id``, scored by that task's references
    (``calibration_probes`` > 0: the agent calibrated to it first, at each of ``exponent_biases``,
    :class:`~nm_gym.train.agent.CalibratedAgentPolicy`)."""
    task = Task.from_dict(matched_torque_entry()["task"])
    env = gym.make(env_id, task=task)
    try:
        m = rollout(env, load_agent(agent_dir).policy(calibration_probes, exponent_biases), seed=0).metrics
    finally:
        env.close()
    end = next((flag for flag in LIMIT_FLAGS if getattr(m, flag)), "completed")
    return {"distance_m": m.distance_m, "peak_joint_torque_nm": m.peak_joint_torque_nm, "end": end, "score": m.score}


def score_agent(
    agent_dir: Path,
    env_id: str,
    task_set: str | None,
    max_tasks: int = 0,
    calibration_probes: int = 0,
    exponent_biases: Sequence[float] = (0.0,),
) -> dict[str, Any]:
    """The benchmark report (:meth:`nm_gym.evaluation.ScoreReport.to_dict`, tasks without their dicts) of an agent directory.

    ``max_tasks`` > 0 (smoke runs): the first tasks of the set only, each episode as
    :func:`nm_gym.evaluation.score_policy` runs it (``rollout(env, policy, seed=0,
    options={"task_index": i})``). ``calibration_probes`` > 0: the agent calibrated to each
    task (:class:`~nm_gym.train.agent.CalibratedAgentPolicy`, at each of ``exponent_biases``);
    the report adds the probe episodes run and each task's trim (and, with more than one bias, its bias).
    """
    agent = load_agent(agent_dir)
    policy = agent.policy(calibration_probes, exponent_biases)
    if max_tasks and task_set is not None:
        report = _first_tasks(policy, env_id, task_set, max_tasks, str(agent_dir))
    else:
        report = score_policy(policy, env_id, task_set, name=str(agent_dir)).to_dict()
    tasks = [{k: v for k, v in t.items() if k != "task"} for t in report.get("tasks", [])]
    if isinstance(policy, CalibratedAgentPolicy):
        report["calibration_probe_episodes"] = policy.probe_episodes
        for row, entry in zip(tasks, references.entries(task_set or reported_document(env_id))):
            key = Task.from_dict(entry["task"]).key()
            row["trim"] = policy.trims.get(key)
            if len(policy.exponent_biases) > 1:
                row["exponent_bias"] = policy.biases.get(key)
    report["tasks"] = tasks
    return report


def _first_tasks(policy: Any, env_id: str, task_set: str, n: int, name: str) -> dict[str, Any]:
    env = gym.make(env_id, task_set=task_set)
    tasks = []
    try:
        for index, entry in enumerate(references.entries(task_set)[:n]):
            m = rollout(env, policy, seed=0, options={"task_index": index}).metrics
            end = next((flag for flag in LIMIT_FLAGS if getattr(m, flag)), "completed")
            cap = float(entry["task"]["torque_cap_nm"])
            tasks.append(
                {
                    "index": index,
                    "distance_m": m.distance_m,
                    "peak_joint_torque_nm": m.peak_joint_torque_nm,
                    "cap_nm": cap,
                    "end": end,
                    "score": m.score,
                }
            )
    finally:
        env.close()
    return {
        "env_id": env_id, "task_set": task_set, "policy": name, "score": float(np.mean([t["score"] for t in tasks])),
        "under_cap": sum(t["end"] == "completed" for t in tasks), "n_tasks": len(tasks),
        "mean_distance_m": float(np.mean([t["distance_m"] for t in tasks])), "tasks": tasks,
    }  # fmt: skip


def choose_checkpoint(curve: Sequence[Mapping[str, Any]]) -> Mapping[str, Any]:
    """Feasible-first: the most validation tasks kept under the cap and limits, then the highest mean validation score, then the later checkpoint.

    Raises:
        NmGymError: an empty curve.
    """
    if not curve:
        raise NmGymError("no checkpoint to choose from")
    return max(curve, key=lambda c: (c["under_cap"], c["score"], c["timesteps"]))


def run_seed(payload: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """Train one seed and evaluate it by its benchmark's protocol; the results row (JSON-ready).

    A module-level function of plain arguments (what a process pool runs).
    """
    out = Path(payload["out"])
    name, k = f"seed_{seed}", 1
    while (out / "runs" / name).exists():  # a --force rerun into the same directory keeps the earlier runs
        name, k = f"seed_{seed}_{k}", k + 1
    config = config_from_dict(
        {**payload["config"], "seed": seed, "runs_dir": str(out / "runs"), "run_name": name, "progress_bar": False},
        "the experiment's config",
    )
    t0 = time.perf_counter()
    result = train(config)
    train_s = time.perf_counter() - t0
    run_dir = result.run_dir
    family = config.env_id in FAMILY_IDS
    validation, test = held_out_sets(config.env_id) if family else (None, None)
    curve = []
    for steps, agent_dir in candidates(run_dir):
        report = score_agent(agent_dir, config.env_id, validation, payload["max_tasks"])
        curve.append(
            {
                "timesteps": steps,
                "agent": str(agent_dir.relative_to(out)),
                "score": report["score"],
                "under_cap": report["under_cap"],
                "n_tasks": report["n_tasks"],
            }
        )
    if family:
        chosen = choose_checkpoint(curve)
        reported = score_agent(out / chosen["agent"], config.env_id, test, payload["max_tasks"])
        selection = {
            "criterion": chosen["score"],
            "validation_score": chosen["score"],
            "validation_under_cap": chosen["under_cap"],
            "rule": SELECTION_RULE,
        }
    else:
        chosen = curve[-1]  # the final model
        reported = score_agent(run_dir, config.env_id, None)
        selection = {"criterion": reported["score"], "rule": "the final model (nothing chosen)"}
    study = study_task_run(out / chosen["agent"], config.env_id) if config.env_id == WORKSPACE_ID else None
    return {
        "seed": seed,
        "study_task": study,
        "agent": chosen["agent"],
        "reported_timesteps": chosen["timesteps"],
        "steps": int(result.timesteps),
        "train_s": train_s,
        "wall_s": time.perf_counter() - t0,
        **training_violations(run_dir),
        "task_set": reported["task_set"],
        "score": reported["score"],
        "mean_distance_m": reported["mean_distance_m"],
        "under_cap": reported["under_cap"],
        "n_tasks": reported["n_tasks"],
        "tasks": reported["tasks"],
        "selection": selection,
        "curve": curve,
    }


# -- statistics --------------------------------------------------------------------------------------
def interval(matrix: np.ndarray, statistic: str, reps: int) -> dict[str, Any]:
    """rliable's point estimate and 95 % stratified-bootstrap CI of a (runs x tasks) matrix: ``statistic`` ``"iqm"`` or ``"mean"``."""
    func = metrics.aggregate_iqm if statistic == "iqm" else metrics.aggregate_mean
    x = np.asarray(matrix, dtype=np.float64)
    if np.all(x == x.flat[0]):  # no spread: the interval is the point (the bootstrap would say so, slowly)
        value = float(func(x))
        return {statistic: value, "ci": [value, value]}
    # rliable 1.2's StratifiedBootstrap draws its resamples from numpy's global generator
    # (update_indices calls np.random.choice; its random_state argument only seeds arch's
    # unused one), so the interval is made reproducible by seeding that generator here and
    # giving it back its state afterwards.
    state = np.random.get_state()  # noqa: NPY002 (the global generator is rliable's)
    try:
        np.random.seed(BOOTSTRAP_SEED)  # noqa: NPY002
        points, cis = rly.get_interval_estimates(
            {"learned": x}, lambda s: np.array([func(s)]), reps=reps, confidence_interval_size=CONFIDENCE
        )
    finally:
        np.random.set_state(state)  # noqa: NPY002
    return {statistic: float(points["learned"][0]), "ci": [float(cis["learned"][0][0]), float(cis["learned"][1][0])]}


def reference_scores(env_id: str, task_set: str | None) -> list[dict[str, Any]]:
    """Per reported task: NM-3's score and the strongest scripted rule's (name, score), from the shipped references."""
    name = reported_document(env_id, task_set)
    out = []
    for entry in references.entries(name):
        ceiling = references.ceiling_m(entry)
        rules = {rule: _reference_score(entry.get(rule), ceiling) for rule in STRONGEST_CANDIDATES[env_id]}
        known = {rule: s for rule, s in rules.items() if s is not None}
        best = max(known, key=lambda r: known[r]) if known else None
        out.append(
            {
                "nm3": _reference_score(entry.get("nm3"), ceiling),
                "strongest_rule": best,
                "strongest": None if best is None else known[best],
                "rules": known,
            }
        )
    return out


def _reference_score(run: Mapping[str, Any] | None, ceiling: float | None) -> float | None:
    """A reference run's normalised score (``None``: no run or no ceiling)."""
    if run is None or ceiling is None:
        return None
    return normalized_score(float(run["distance_m"]), ceiling, bool(run["kept_limits"]))


def statistics(rows: Sequence[Mapping[str, Any]], env_id: str, reps: int) -> dict[str, Any]:
    """The results' statistics (module docstring), rliable's IQM / mean with 95 % stratified-bootstrap CIs."""
    scores = np.array([[t["score"] for t in r["tasks"]] for r in rows])
    kept = np.array([[t["end"] == "completed" for t in r["tasks"]] for r in rows], dtype=np.float64)
    every = reference_scores(env_id, rows[0]["task_set"])
    refs = [every[t["index"]] for t in rows[0]["tasks"]]
    out: dict[str, Any] = {
        "method": f"rliable {rly.__name__}.get_interval_estimates: IQM (metrics.aggregate_iqm) or mean over runs x tasks, {int(100 * CONFIDENCE)} % percentile stratified-bootstrap CI, {reps} replications, numpy's global generator seeded {BOOTSTRAP_SEED}",
        "n_seeds": len(rows),
        "n_tasks": int(scores.shape[1]),
        "score": interval(scores.mean(axis=1, keepdims=True), "iqm", reps),
        "mean_distance_m": interval(np.array([[r["mean_distance_m"]] for r in rows]), "iqm", reps),
        "under_cap_share": interval(kept, "mean", reps),
    }
    if scores.shape[1] > 1:
        out["task_scores"] = interval(scores, "iqm", reps)
    for key, name in (("nm3", "vs_nm3"), ("strongest", "vs_strongest")):
        denominators = [ref[key] for ref in refs]
        if all(d is not None and d > 0.0 for d in denominators):
            out[name] = interval(scores / np.array(denominators)[None, :], "iqm", reps)
        else:
            out[name] = None  # a task whose reference has no score (not in this references file, or over the cap)
    if out["vs_strongest"] is not None:
        out["vs_strongest"]["rules"] = sorted({str(ref["strongest_rule"]) for ref in refs})
    if scores.shape[1] > 1:
        out["seed_medians"] = seed_medians(scores, kept, refs, reps)
    return out


def seed_medians(scores: np.ndarray, kept: np.ndarray, refs: Sequence[Mapping[str, Any]], reps: int) -> dict[str, Any]:
    """Per seed, the median over tasks of the learned score over NM-3's, over the strongest rule's and itself (the
    distance over the ceiling), and the tasks kept under the cap; each with its IQM over seeds and 95 % CI.

    Scores are distances over the task's ceiling (0 for an episode over its cap or a limit), so a ratio of scores
    is the ratio of distances of two runs that kept the cap. A task whose rule has no score is left out of that ratio.
    """
    out: dict[str, Any] = {"rule": "per seed the median over the reported tasks; IQM over seeds [95 % stratified-bootstrap CI]"}
    for key, name in (("nm3", "over_nm3"), ("strongest", "over_strongest")):
        columns = [i for i, ref in enumerate(refs) if ref[key] is not None and ref[key] > 0.0]
        if not columns:
            out[name] = None
            continue
        denominators = np.array([refs[i][key] for i in columns])
        per_seed = np.median(scores[:, columns] / denominators[None, :], axis=1)
        out[name] = {**interval(per_seed[:, None], "iqm", reps), "per_seed": per_seed.tolist(), "n_tasks": len(columns)}
    # Each candidate rule on its own (the targets name the tuned power law), where its references hold it.
    over_rules: dict[str, Any] = {}
    for rule in sorted({r for ref in refs for r in ref.get("rules", {})}):
        columns = [i for i, ref in enumerate(refs) if (ref.get("rules", {}).get(rule) or 0.0) > 0.0]
        denominators = np.array([refs[i]["rules"][rule] for i in columns])
        per_seed = np.median(scores[:, columns] / denominators[None, :], axis=1)
        over_rules[rule] = {**interval(per_seed[:, None], "iqm", reps), "per_seed": per_seed.tolist(), "n_tasks": len(columns)}
    if len(over_rules) > 1:
        out["over_rules"] = over_rules
    per_seed = np.median(scores, axis=1)
    out["over_ceiling"] = {**interval(per_seed[:, None], "iqm", reps), "per_seed": per_seed.tolist()}
    under = kept.sum(axis=1)
    out["under_cap"] = {"per_seed": under.astype(int).tolist(), "median_seed": float(np.median(under)), "n_tasks": int(kept.shape[1])}
    return out


def cap_use(row: Mapping[str, Any]) -> float | None:
    """The median over a seed's reported tasks that kept the cap of its peak joint torque over the cap (``None``: no such task, or no cap recorded).

    How close to the cap a learned profile runs: the scripted rules are calibrated to it
    (their peaks reach about 0.99 of it), so a median well below 1 is speed left unused.
    """
    used = [t["peak_joint_torque_nm"] / t["cap_nm"] for t in row["tasks"] if t.get("cap_nm") and t["end"] == "completed"]
    return float(np.median(used)) if used else None


def default_seed(rows: Sequence[Mapping[str, Any]]) -> int:
    """The lower median of the selection criterion (rank ``(n - 1) // 2`` ascending, ties to the lower seed)."""
    ordered = sorted(rows, key=lambda r: (r["selection"]["criterion"], r["seed"]))
    return int(ordered[(len(ordered) - 1) // 2]["seed"])


def summarise(rows: Sequence[Mapping[str, Any]], settings: ExperimentSettings, config: TrainConfig) -> dict[str, Any]:
    """The results document (JSON-ready)."""
    ordered = sorted(rows, key=lambda r: r["seed"])
    family = config.env_id in FAMILY_IDS
    return {
        "format": RESULTS_FORMAT,
        "kind": "nm-gym experiment",
        "env_id": config.env_id,
        "algo": config.algo,
        "command": settings.command,
        "protocol": (
            f"checkpoints and the final model scored on the validation tasks, {SELECTION_RULE}; the chosen model reported on the test tasks"
            if family
            else "each seed's final model reported on the task's deterministic episode (nothing chosen)"
        ),
        "seeds": [r["seed"] for r in ordered],
        "smoke_max_tasks": settings.max_tasks or None,
        "default_seed": {"seed": default_seed(ordered), "rule": DEFAULT_RULE},
        "statistics": statistics(ordered, config.env_id, settings.reps),
        "rows": ordered,
        "config": {k: v for k, v in config.to_dict().items() if k not in SEED_FIELDS},
    }


# -- the figure -------------------------------------------------------------------------------------
def plot(doc: Mapping[str, Any], path: Path) -> None:
    """Per-seed scores with the IQM and its CI (left) and every seed's checkpoint curve (right), against NM-3 and the strongest rule."""
    fig = Figure(figsize=(12, 4.5))
    ax_l, ax_r = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 2]})
    rows, stats = doc["rows"], doc["statistics"]
    ys = [r["score"] for r in rows]
    ax_l.scatter(
        np.linspace(-0.15, 0.15, len(ys)),
        ys,
        c=["tab:blue" if r["under_cap"] == r["n_tasks"] else "tab:red" for r in rows],
        s=18,
        zorder=3,
    )
    s = stats["score"]
    ax_l.errorbar(
        [0.3],
        [s["iqm"]],
        yerr=[[s["iqm"] - s["ci"][0]], [s["ci"][1] - s["iqm"]]],
        fmt="ks",
        capsize=4,
        label="IQM, 95 % CI",
    )
    every = reference_scores(doc["env_id"], rows[0]["task_set"])
    refs = [every[t["index"]] for t in rows[0]["tasks"]]
    for key, style, label in (("nm3", "--", "NM-3"), ("strongest", "-.", "strongest scripted rule")):
        values = [r[key] for r in refs if r[key] is not None]
        if values:
            for ax in (ax_l, ax_r):
                ax.axhline(float(np.mean(values)), color="k", ls=style, lw=1.0, label=f"{label} {np.mean(values):.3f}")
    ax_l.set_xticks([])
    ax_l.set_ylabel(f"benchmark score ({rows[0]['task_set'] or 'the task'}; red: a task over the cap)")
    ax_l.legend(loc="best", fontsize=8)
    for r in rows:
        ax_r.plot(
            [c["timesteps"] for c in r["curve"]],
            [c["score"] for c in r["curve"]],
            marker=".",
            lw=0.9,
            label=f"seed {r['seed']}",
        )
    ax_r.set_xlabel("env steps")
    ax_r.set_ylabel("score of the checkpoints (family: validation tasks)")
    ax_r.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)
    fig.suptitle(
        f"{doc['algo']} on {doc['env_id']}: {len(rows)} seeds, score IQM {s['iqm']:.3f} [{s['ci'][0]:.3f}, {s['ci'][1]:.3f}]"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")


# -- shipping ----------------------------------------------------------------------------------------
def ship(doc: Mapping[str, Any], out: Path, name: str, force: bool, root: Path = AGENTS_DIR) -> Path:
    """Copy each seed's reported agent, the results and ``default.json`` into ``root/NAME/`` (``train/agents``), all or nothing.

    Raises:
        NmGymError: the set exists and ``force`` is False.
    """
    target = root / name
    refuse_existing("--ship", target, force)
    root.mkdir(parents=True, exist_ok=True)
    tmp = root / f".{name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for row in doc["rows"]:
            dest = tmp / str(row["seed"])
            dest.mkdir()
            for file in AGENT_FILES:
                shutil.copyfile(out / row["agent"] / file, dest / file)
            config = json.loads((dest / CONFIG_FILE).read_text())
            config.update(runs_dir="runs", run_name="")  # no machine paths in what is shipped
            (dest / CONFIG_FILE).write_text(json.dumps(config, indent=1) + "\n")
        (tmp / DEFAULT_FILE).write_text(json.dumps(doc["default_seed"], indent=1) + "\n")
        # In the set, a row's agent is its seed's folder (the experiment's own path stays as "trained_as").
        rows = [{**row, "agent": str(row["seed"]), "trained_as": row["agent"]} for row in doc["rows"]]
        write_results(tmp / RESULTS_FILE, {**doc, "rows": rows}, RESULTS_DIGITS)
        old = root / f".{name}.old-{os.getpid()}"
        if target.exists():
            os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


# -- the command ------------------------------------------------------------------------------------
def run_experiment(settings: ExperimentSettings, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """Validate, train every seed, evaluate, write the results and the figure, ship if asked; the results document.

    Raises:
        NmGymError: a bad setting (before any training).
    """
    config = settings.validate()
    out = Path(settings.out)
    out.mkdir(parents=True, exist_ok=True)
    payload = {
        "out": str(out),
        "config": {k: v for k, v in config.to_dict().items() if k not in SEED_FIELDS},
        "max_tasks": settings.max_tasks,
    }

    def report(row: dict[str, Any]) -> None:
        progress(
            f"seed {row['seed']}: score {row['score']:.3f}, {row['under_cap']}/{row['n_tasks']} under the cap, mean distance {row['mean_distance_m']:.3f} m, reported at {row['reported_timesteps']} steps ({row['wall_s']:.0f} s)"
        )

    rows = run_pool(run_seed, payload, settings.seeds, settings.workers, report)
    doc = summarise(rows, settings, config)
    write_results(out / RESULTS_FILE, doc, RESULTS_DIGITS)
    plot(doc, out / "results.png")
    if settings.ship:
        progress(f"shipped {ship(doc, out, settings.ship, settings.force, settings.ship_root)}")
    return doc


def format_summary(doc: Mapping[str, Any]) -> str:
    """A Markdown table of the seeds and the statistics."""
    lines = [
        "| seed | reported at [steps] | validation score (under the cap) | score | under the cap | median peak torque / cap | mean distance [m] | training episodes over the cap | train [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        selection = r["selection"]
        chosen = next((c for c in r.get("curve", ()) if c["timesteps"] == r["reported_timesteps"]), None)
        validation = (
            f"{selection['validation_score']:.3f} ({selection['validation_under_cap']}/{chosen['n_tasks']})"
            if "validation_score" in selection and chosen is not None
            else "-"
        )
        use = cap_use(r)
        lines.append(
            f"| {r['seed']} | {r['reported_timesteps']} | {validation} | {r['score']:.3f} | {r['under_cap']}/{r['n_tasks']} | "
            f"{'-' if use is None else f'{use:.3f}'} | {r['mean_distance_m']:.3f} | "
            f"{r['training_episodes_over_cap']}/{r['training_episodes']} | {r['train_s']:.0f} |"
        )
    study = [r.get("study_task") for r in doc["rows"]]
    if study and all(run is not None for run in study):
        lines.append("")
        lines.append("on the study's own task: " + ", ".join(f"seed {r['seed']} {run['distance_m']:.3f} m ({run['end']})" for r, run in zip(doc["rows"], study)))
    lines.append("")
    for key, stat in doc["statistics"].items():
        if key == "seed_medians":
            lines.append(format_seed_medians(stat))
        elif isinstance(stat, dict):
            kind = "iqm" if "iqm" in stat else "mean"
            lines.append(f"{key}: {kind.upper()} {stat[kind]:.3f} [{stat['ci'][0]:.3f}, {stat['ci'][1]:.3f}]")
        elif stat is None:
            lines.append(f"{key}: not available (the references hold no score for every task)")
    lines.append(f"default seed {doc['default_seed']['seed']} ({doc['default_seed']['rule']})")
    return "\n".join(lines)


def format_seed_medians(medians: Mapping[str, Any]) -> str:
    """The per-seed medians over tasks (:func:`seed_medians`), a line each."""
    lines = []
    for key, name in (("over_nm3", "median learned / NM-3"), ("over_strongest", "median learned / strongest rule"), ("over_ceiling", "median learned / ceiling")):
        stat = medians.get(key)
        if stat:
            seeds = ", ".join(f"{v:.3f}" for v in stat["per_seed"])
            lines.append(f"{name}: IQM {stat['iqm']:.3f} [{stat['ci'][0]:.3f}, {stat['ci'][1]:.3f}] (per seed {seeds})")
    for rule, stat in medians.get("over_rules", {}).items():
        seeds = ", ".join(f"{v:.3f}" for v in stat["per_seed"])
        lines.append(f"  median learned / {rule}: IQM {stat['iqm']:.3f} [{stat['ci'][0]:.3f}, {stat['ci'][1]:.3f}] (per seed {seeds}; {stat['n_tasks']} tasks)")
    under = medians["under_cap"]
    lines.append(f"tasks under the cap per seed: {under['per_seed']} of {under['n_tasks']} (median seed {under['median_seed']:g})")
    return "\n".join(lines)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``"0-7"``, ``"0,3,5"`` or both (``"0-3,8"``) into seeds; at most :data:`MAX_SEEDS`.

    Raises:
        NmGymError: malformed, or more than :data:`MAX_SEEDS` seeds (checked before any range is expanded).
    """
    seeds: list[int] = []
    for part in text.split(","):
        bounds = part.strip().split("-")
        if not 1 <= len(bounds) <= 2 or not all(b.strip().isdigit() and len(b.strip()) <= 10 for b in bounds):
            raise NmGymError(f'--seeds must look like "0-7" or "0,3,5" (non-negative integers), got {text!r}')
        lo, hi = int(bounds[0]), int(bounds[-1])
        if hi < lo or hi - lo + 1 + len(seeds) > MAX_SEEDS:
            raise NmGymError(f"--seeds must name 2 to {MAX_SEEDS} seeds in increasing ranges, got {text!r}")
        seeds.extend(range(lo, hi + 1))
    return tuple(seeds)


def parse_config(text: str) -> dict[str, Any]:
    """``--config``: a JSON object of config fields, or ``@FILE`` holding one.

    Raises:
        NmGymError: not JSON, not an object, or an unreadable file, naming it.
    """
    if text.startswith("@"):
        value = read_json_file(text[1:], "--config file")
        if not isinstance(value, dict):
            raise NmGymError(f"--config file {text[1:]!r} must hold a JSON object of config fields")
        return value
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise NmGymError(f"--config is not valid JSON ({type(exc).__name__}): {text[:200]!r}") from None
    if not isinstance(value, dict):
        raise NmGymError(f"--config must be a JSON object of config fields, got {text[:200]!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """``nm-gym experiment``'s parser."""
    p = argparse.ArgumentParser(
        prog="nm-gym experiment",
        description="Train N seeds of one config on a benchmark id, evaluate them by its protocol, report rliable's IQM with 95 % stratified-bootstrap CIs.",
        epilog="The shipped sets: nm-gym experiment --algo ars --ship matched_torque; nm-gym experiment --algo ppo --ship family.",
    )
    p.add_argument(
        "--algo",
        required=True,
        choices=sorted(CONFIG_CLASSES),
        help="the algorithm; its config's defaults are the recipe (ars: matched torque, ppo: the family)",
    )
    p.add_argument(
        "--seeds", default="0-7", help="the seeds, fixed before the run: a range 0-7 or a list 0,3,5 (2 to 64)"
    )
    p.add_argument(
        "--config",
        default="{}",
        help='config fields on top of the algorithm\'s defaults, as a JSON object or @FILE (e.g. \'{"env_id": "nm_gym/PA10PathFamily-v1"}\')',
    )
    p.add_argument(
        "--out",
        default="",
        help="the experiment's directory (default runs/experiments/ALGO-BENCHMARK-UNIXTIME); refused if it exists unless --force",
    )
    p.add_argument("--workers", type=int, default=2, help="seeds trained at once, one process each (default 2)")
    p.add_argument(
        "--reps", type=int, default=DEFAULT_REPS, help=f"rliable's bootstrap replications (default {DEFAULT_REPS})"
    )
    p.add_argument(
        "--ship",
        default="",
        metavar="NAME",
        help="copy the agents and results into train/agents/NAME/ (refused if it exists unless --force)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing --out directory's results or shipped set")
    p.add_argument(
        "--max-tasks",
        type=int,
        default=0,
        help="smoke runs: score only the first N tasks of each held-out set (0: all 24; the leaderboard ignores such results)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym experiment``: 0 when done, 2 on a bad argument (before any training)."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(args_list)
    try:
        config = parse_config(args.config)
        env_id = config.get("env_id", CONFIG_CLASSES[args.algo]().env_id)
        out = args.out or f"runs/experiments/{args.algo}-{str(env_id).split('/')[-1]}-{int(time.time())}"
        settings = ExperimentSettings(
            algo=args.algo, seeds=parse_seeds(args.seeds), config=config, out=out, workers=args.workers, reps=args.reps,
            ship=args.ship, force=args.force, command="nm-gym experiment " + shlex.join(args_list), max_tasks=args.max_tasks,
        )  # fmt: skip
        doc = run_experiment(settings)
    except NmGymError as exc:
        parser.error(str(exc))
    print(format_summary(doc))
    print(f"wrote {Path(settings.out) / RESULTS_FILE}, {Path(settings.out) / 'results.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
