"""Generalisation protocol: train on the task family, choose a checkpoint on the validation tasks, report the test tasks.

``python -m nm_gym.train.generalisation`` (``nm-gym generalise``) trains N seeds of one
PPO configuration on ``nm_gym/PA10PathTracking-v0`` (a new task every episode, drawn from
:class:`nm_gym.tasks.TaskDistribution`; set-up ``tasks``: each task's own torque cap as
the constraint, PPO-Lagrangian, the residual on NM-p* recalibrated per task). For each
seed:

1. every checkpoint (every ``checkpoint_every`` steps, and the final model) runs one
   deterministic episode on each **validation** task (``nm_gym/tasks/validation.json``);
   its score is the median over tasks of ``learned / NM-3`` (that task's NM-3), a task
   whose episode breaks a limit or the cap scoring 0;
2. the seed's model is chosen without a test episode, by ``selection``: ``feasible-first``
   (the default) takes the checkpoint with the most validation tasks under their cap and
   limits, then the highest score, then the later one; ``score`` (the first run's rule)
   takes the highest score, then the later one;
3. that model runs once on each **test** task (``nm_gym/tasks/test.json``): per task the
   distance, peak torque, whether it kept the cap and its limits, ``learned / NM-3`` and
   ``learned / NM-p*`` (NM-p* at the study's p*, ``k`` recalibrated to the task's cap).

The references per task come from ``nm-gym task-references`` (the committed
``results/task_references_{validation,test}.json``). Aggregates: per seed, the median over
test tasks of each ratio and the share of test tasks under the cap; over seeds, the IQM
and mean of the per-seed medians with 95 % percentile bootstrap intervals over seeds
(:func:`nm_gym.train.protocol.aggregate`), and the IQM of all (seed, task) ratios with a
stratified bootstrap (seeds resampled within each task, as rliable's; Agarwal et al.
2021). The *median seed* is the lower median of the per-seed test medians of
``learned / NM-3``; the shipped agent (``train/agents/generalist``) is the seed of the lower
median *validation* score, so no test episode picks it.

``--validation-only`` stops after step 2 (no test episode): the tool for choosing a
configuration on the validation tasks before the test tasks are run.

Writes ``results/rl_generalisation.json`` (one row per seed, its validation curve, every
test task's figures, the aggregates, the settings and the resolved config) and
``results/rl_generalisation.png``.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

import nm_gym
from nm_gym.errors import NmGymError

DEFAULT_OUT = Path("results/rl_generalisation.json")
DEFAULT_FIGURE = Path("results/rl_generalisation.png")
DEFAULT_AGENTS_DIR = Path(__file__).resolve().parent / "agents" / "generalist"
DEFAULT_REFERENCES = "results/task_references_{set}.json"
DEFAULT_TOTAL_TIMESTEPS = 300_000
DEFAULT_CHECKPOINT_EVERY = 50_000
# The PPO fields of the generalisation runs on top of the PPOConfig defaults (PPO-Lagrangian
# on an NM-p residual): the task family; the base NM-p at p = 0.2 and 0.95 x each task's k
# (the best of p in {0, 0.1, 0.2, 0.3, p*} x fraction in {0.9, 0.95} as a scripted schedule on
# the validation tasks: ``--base-sweep``); the cost against 0.94 x the cap and the speed
# limits (a pilot run, seed 100, scored on the validation tasks: 24/24 under the cap at
# 150k-250k steps against 20-24 with 0.97); 8 envs per policy call
# (nm_gym.train.throughput: a small network's per-call overhead is half a step's time with
# 2 envs); no periodic evaluation on drawn tasks (the validation tasks score the checkpoints).
DEFAULT_CONFIG: dict[str, Any] = {
    "setup": "tasks",
    "env_id": nm_gym.PATH_TRACKING_ENV_ID,
    "nm_base": "nm-p",
    "nm_power_p": 0.2,
    "nm_gain_fraction": 0.95,
    "cost_cap_fraction": 0.94,
    "n_envs": 8,
    "n_steps": 300,
    "eval_freq": 0,
    "tensorboard": False,
}
# How a seed's checkpoint is chosen on the validation tasks (choose_checkpoint).
SELECTIONS = ("feasible-first", "score")
SELECTION_RULES = {
    "feasible-first": "per seed, the checkpoint with the most validation tasks under their cap and limits, then the highest validation score (median over validation tasks of learned / NM-3, 0 for a task over its cap or a limit), then the later one",
    "score": "per seed, the checkpoint of the highest validation score: median over validation tasks of learned / NM-3, 0 for a task over its cap or a limit",
}
AGENT_FILES = ("model.zip", "vecnormalize.pkl", "config.json")
_BOOKKEEPING = ("seed", "total_timesteps", "runs_dir", "run_name", "progress_bar", "algo", "checkpoint_freq")


@dataclass
class GeneralisationSettings:
    """Settings of ``python -m nm_gym.train.generalisation``.

    Attributes:
        seeds: the training seeds (>= 2 distinct).
        total_timesteps: env steps per seed.
        checkpoint_every: env steps between the checkpoints the validation tasks score.
        config: PPO config fields on top of the PPOConfig defaults; default :data:`DEFAULT_CONFIG`.
        workers: seeds trained at once (local backend).
        backend: ``"local"`` (process pool) or ``"ray"`` (Ray tasks; the ``sweeps`` extra).
        address: Ray cluster address (empty: a local ``ray.init()``).
        runs_dir: parent of the seeds' run directories.
        out: the JSON results file.
        figure: the PNG (empty: none).
        agents_dir: where the shipped seed's chosen model goes (empty: nowhere).
        references: the task references files, ``{set}`` standing for ``validation`` / ``test``.
        max_tasks: use only the first N tasks of each set (0: all; smoke runs).
        n_resamples: bootstrap resamples.
        selection: how each seed's checkpoint is chosen on the validation tasks, one of
            :data:`SELECTIONS` (:func:`choose_checkpoint`).
        validation_only: train and score the checkpoints on the validation tasks only (no
            test episode, no shipped agent): for choosing a configuration.
    """

    seeds: list[int] = field(default_factory=lambda: list(range(8)))
    total_timesteps: int = DEFAULT_TOTAL_TIMESTEPS
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY
    config: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_CONFIG))
    workers: int = 2
    backend: str = "local"
    address: str = ""
    runs_dir: str = "runs/generalisation"
    out: str = str(DEFAULT_OUT)
    figure: str = str(DEFAULT_FIGURE)
    agents_dir: str = str(DEFAULT_AGENTS_DIR)
    references: str = DEFAULT_REFERENCES
    max_tasks: int = 0
    n_resamples: int = 10_000
    selection: str = "feasible-first"
    validation_only: bool = False

    def validate(self) -> None:
        """Raise :class:`NmGymError` naming a bad setting (before any training)."""
        if len(self.seeds) < 2 or len(set(self.seeds)) != len(self.seeds) or not all(isinstance(s, int) and s >= 0 for s in self.seeds):
            raise NmGymError(f"seeds must be >= 2 distinct non-negative integers, got {self.seeds!r}")
        for name in ("total_timesteps", "checkpoint_every", "workers", "n_resamples"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise NmGymError(f"{name} must be an integer >= 1, got {value!r}")
        from nm_gym.train.protocol import BACKENDS

        if self.backend not in BACKENDS:
            raise NmGymError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.selection not in SELECTIONS:
            raise NmGymError(f"selection must be one of {SELECTIONS}, got {self.selection!r}")
        if self.address and self.backend != "ray":
            raise NmGymError(f"address is a Ray cluster's; it needs backend ray, got backend {self.backend!r}")
        if isinstance(self.max_tasks, bool) or not isinstance(self.max_tasks, int) or self.max_tasks < 0:
            raise NmGymError(f"max_tasks must be an integer >= 0, got {self.max_tasks!r}")
        if "{set}" not in self.references:
            raise NmGymError(f"references must contain '{{set}}' (validation / test), got {self.references!r}")
        for name in _BOOKKEEPING:
            if name in self.config:
                raise NmGymError(f"config must not set {name!r} (the protocol sets it), got {self.config!r}")
        config = seed_config(self, self.seeds[0])
        if config.setup != "tasks":
            raise NmGymError(f'the generalisation protocol trains the "tasks" set-up, got setup {config.setup!r}')


def seed_config(settings: GeneralisationSettings, seed: int) -> Any:
    """The validated PPO config of one seed (the protocol's bookkeeping fields set)."""
    from nm_gym.train.config import make_config

    overrides = {
        **DEFAULT_CONFIG,
        **settings.config,
        "seed": seed,
        "total_timesteps": settings.total_timesteps,
        "checkpoint_freq": settings.checkpoint_every,
        "runs_dir": settings.runs_dir,
        "run_name": f"seed_{seed}",
        "progress_bar": False,
    }
    return make_config("ppo", overrides)


# -- references ------------------------------------------------------------------------------------
def load_references(template: str, name: str, max_tasks: int = 0) -> list[dict[str, Any]]:
    """Per task of the set ``name``: the task and its NM-3 and NM-p* distances (Metres), from the references file.

    Raises:
        NmGymError: the file is missing, incomplete, or its tasks are not the set's.
    """
    from nm_gym.baselines.task_references import nm3_distance_m, nm_power_distance_m
    from nm_gym.tasks import load_task_set

    path = Path(template.format(set=name))
    if not path.is_file():
        raise NmGymError(f"no task references {str(path)!r}: run nm-gym task-references --set {name} --out {path}")
    doc = json.loads(path.read_text())
    tasks = load_task_set(name)
    if max_tasks:
        tasks = tasks[:max_tasks]
    rows = {json.dumps(row["task"], sort_keys=True): row for row in doc.get("tasks", [])}
    out = []
    for task in tasks:
        row = rows.get(json.dumps(task.to_dict(), sort_keys=True))
        if row is None:
            raise NmGymError(f"{str(path)!r} has no references of task {task.to_dict()}: rerun nm-gym task-references --set {name} --out {path}")
        out.append({"task": task.to_dict(), "NM-3_m": nm3_distance_m(row), "NM-p*_m": nm_power_distance_m(row)})
    return out


# -- evaluation on a task set --------------------------------------------------------------------
def evaluate_on_tasks(agent: Any, tasks: Sequence[Mapping[str, Any]], safety_margin: float | None = None) -> list[dict[str, Any]]:
    """One deterministic episode of ``agent`` on each task, all tasks stepped together (one policy call per step).

    Each task runs in the agent's own env pinned to it (``task=``; each task's cap ends
    the episode, as in every comparison), with the one-step safety layer if
    ``safety_margin`` is given. Returns per task the episode metrics, ``under_cap`` (no
    limit ended it and its peak joint torque is <= the task's cap) and
    ``shield_steps`` (steps whose command the layer changed).
    """
    from nm_gym.rollout import EpisodeMetrics
    from nm_gym.baselines.task_references import limit_flag

    envs = [agent.make_env(safety_margin=safety_margin, task=dict(task)) for task in tasks]
    try:
        obs = [env.reset(seed=0)[0] for env in envs]
        steps = [0] * len(envs)
        shielded = [0] * len(envs)
        metrics: list[Any] = [None] * len(envs)
        live = list(range(len(envs)))
        while live:
            actions, _ = agent.predict(np.stack([obs[i] for i in live]), deterministic=True)
            still = []
            for j, i in enumerate(live):
                obs[i], _, terminated, truncated, info = envs[i].step(actions[j])
                steps[i] += 1
                shielded[i] += bool(info.get("shield_active", False))
                if terminated or truncated:
                    metrics[i] = EpisodeMetrics.from_info(info, steps[i], terminated, truncated)
                else:
                    still.append(i)
            live = still
    finally:
        for env in envs:
            env.close()
    rows = []
    for task, m, n_shielded in zip(tasks, metrics, shielded):
        rows.append({**m.to_dict(), "under_cap": limit_flag(m, task["torque_cap_nm"]) is None, "shield_steps": n_shielded})
    return rows


def validation_score(episodes: Sequence[Mapping[str, Any]], refs: Sequence[Mapping[str, Any]]) -> float:
    """Median over tasks of ``distance / NM-3`` (a task over the cap or a limit, or without NM-3, scores 0)."""
    scores = [
        e["distance_m"] / r["NM-3_m"] if e["under_cap"] and r["NM-3_m"] else 0.0 for e, r in zip(episodes, refs)
    ]
    return float(np.median(scores))


def task_rows(episodes: Sequence[Mapping[str, Any]], refs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per task: the episode's figures and its ratios to that task's NM-3 and NM-p* (None without the reference)."""
    out = []
    for e, r in zip(episodes, refs):
        out.append(
            {
                "task": r["task"],
                "distance_m": float(e["distance_m"]),
                "peak_joint_torque_nm": float(e["peak_joint_torque_nm"]),
                "peak_joint_speed_rad_s": float(e["peak_joint_speed_rad_s"]),
                "cap": float(r["task"]["torque_cap_nm"]),
                "under_cap": bool(e["under_cap"]),
                "duration_s": float(e["duration_s"]),
                "vs_nm3": e["distance_m"] / r["NM-3_m"] if r["NM-3_m"] else None,
                "vs_nm_p_star": e["distance_m"] / r["NM-p*_m"] if r["NM-p*_m"] else None,
            }
        )
    return out


def _median(values: Sequence[float | None]) -> float | None:
    xs = [v for v in values if v is not None]
    return float(np.median(xs)) if xs else None


_CHECKPOINT = re.compile(r"^model_(\d+)_steps\.zip$")


def candidates(run_dir: Path) -> list[tuple[int, str, str]]:
    """``(steps, model file, stats file)`` of a run's checkpoints and final model, by steps."""
    out = []
    for path in sorted((run_dir / "checkpoints").glob("model_*_steps.zip")):
        m = _CHECKPOINT.match(path.name)
        if m:
            n = int(m.group(1))
            out.append((n, f"checkpoints/{path.name}", f"checkpoints/model_vecnormalize_{n}_steps.pkl"))
    summary = json.loads((run_dir / "summary.json").read_text())
    final = int(summary["timesteps"])
    if all(n != final for n, _, _ in out):
        out.append((final, "model.zip", "vecnormalize.pkl"))
    return sorted(out)


def score_checkpoints(run_dir: str | Path, refs: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Every checkpoint of a run (and its final model) scored on the tasks of ``refs``: ``timesteps``, ``score``, ``under_cap``, ``n_tasks``."""
    from nm_gym.train.agent import load_agent

    run = Path(run_dir)
    if not (run / "config.json").is_file():
        raise NmGymError(f"{str(run)!r} is not a run directory (no config.json)")
    curve = []
    for steps, model_file, stats_file in candidates(run):
        agent = load_agent(run, model_file, stats_file)
        episodes = evaluate_on_tasks(agent, [r["task"] for r in refs])
        curve.append(
            {
                "timesteps": steps,
                "model": model_file,
                "stats": stats_file,
                "score": validation_score(episodes, refs),
                "under_cap": int(sum(e["under_cap"] for e in episodes)),
                "n_tasks": len(episodes),
            }
        )
    return curve


def choose_checkpoint(curve: Sequence[Mapping[str, Any]], selection: str) -> Mapping[str, Any]:
    """The checkpoint of a validation curve (:func:`score_checkpoints`) that ``selection`` picks.

    ``feasible-first``: most validation tasks under the cap, then score, then the later;
    ``score``: score, then the later.
    """
    if not curve:
        raise NmGymError("no checkpoint to choose from (the run saved none)")
    if selection == "feasible-first":
        return max(curve, key=lambda c: (c["under_cap"], c["score"], c["timesteps"]))
    if selection == "score":
        return max(curve, key=lambda c: (c["score"], c["timesteps"]))
    raise NmGymError(f"selection must be one of {SELECTIONS}, got {selection!r}")


def run_seed(settings_dict: dict[str, Any], seed: int) -> dict[str, Any]:
    """Train one seed, choose its checkpoint on the validation tasks, evaluate it on the test tasks (a JSON-ready row).

    With ``validation_only`` the row stops at the choice: no test field, no test episode.
    """
    from nm_gym.train.agent import load_agent
    from nm_gym.train.core import train

    settings = GeneralisationSettings(**settings_dict)
    val_refs = load_references(settings.references, "validation", settings.max_tasks)
    test_refs = [] if settings.validation_only else load_references(settings.references, "test", settings.max_tasks)
    t0 = time.perf_counter()
    result = train(seed_config(settings, seed))
    train_s = time.perf_counter() - t0
    curve = score_checkpoints(result.run_dir, val_refs)
    best = choose_checkpoint(curve, settings.selection)
    score, steps, model_file, stats_file = best["score"], best["timesteps"], best["model"], best["stats"]
    from nm_gym.train.protocol import training_violations

    row: dict[str, Any] = {
        "seed": seed,
        "chosen_timesteps": steps,
        "chosen_model": model_file,
        "chosen_stats": stats_file,
        "validation_score": score,
        "validation_under_cap": best["under_cap"],
        "validation_n_tasks": best["n_tasks"],
        "violations": training_violations(result.run_dir),
        "train_s": train_s,
        "steps": int(result.timesteps),
        "run_dir": str(result.run_dir),
        "validation_curve": curve,
    }
    if not settings.validation_only:
        agent = load_agent(result.run_dir, model_file, stats_file)
        tests = task_rows(evaluate_on_tasks(agent, [r["task"] for r in test_refs]), test_refs)
        row.update(
            {
                "test_median_vs_nm3": _median([t["vs_nm3"] for t in tests]),
                "test_median_vs_nm_p_star": _median([t["vs_nm_p_star"] for t in tests]),
                "test_under_cap": int(sum(t["under_cap"] for t in tests)),
                "test_n_tasks": len(tests),
                "test_tasks": tests,
            }
        )
    row["wall_s"] = time.perf_counter() - t0
    return row


# -- aggregates ------------------------------------------------------------------------------------
def stratified_iqm(matrix: np.ndarray, n_resamples: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """IQM of a (seeds x tasks) score matrix with a 95 % stratified percentile bootstrap interval.

    Each resample draws, for every task independently, as many seeds with replacement
    (rliable's stratified bootstrap; Agarwal et al. 2021, "Deep RL at the edge of the
    statistical precipice"), and takes the IQM of all the matrix's entries.

    Raises:
        NmGymError: fewer than 2 seeds, or a non-finite entry.
    """
    from nm_gym.train.protocol import CONFIDENCE_LEVEL, iqm

    x = np.asarray(matrix, dtype=float)
    if x.ndim != 2 or x.shape[0] < 2 or not np.all(np.isfinite(x)):
        raise NmGymError(f"matrix must be (seeds >= 2) x tasks of finite values, got shape {x.shape}")
    rng = np.random.default_rng(seed)
    n_seeds, n_tasks = x.shape
    picks = rng.integers(0, n_seeds, size=(n_resamples, n_seeds, n_tasks))
    resampled = np.take_along_axis(np.broadcast_to(x, (n_resamples, n_seeds, n_tasks)), picks, axis=1)
    stats = iqm(resampled.reshape(n_resamples, -1), axis=1)
    alpha = 100.0 * (1.0 - CONFIDENCE_LEVEL) / 2.0
    lo, hi = np.percentile(stats, [alpha, 100.0 - alpha])
    return {"iqm": float(iqm(x.reshape(-1))), "iqm_ci": [float(lo), float(hi)], "n_seeds": n_seeds, "n_tasks": n_tasks}


def lower_median_seed(rows: Sequence[Mapping[str, Any]], key: str) -> int:
    """The seed at rank ``(n - 1) // 2`` in ascending ``key`` (ties: the lower seed)."""
    ordered = sorted(rows, key=lambda r: (r[key], r["seed"]))
    return int(ordered[(len(ordered) - 1) // 2]["seed"])


def summarise(rows: list[dict[str, Any]], settings: GeneralisationSettings, config: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON document: rows, aggregates, the median and shipped seeds, settings, config."""
    from nm_gym.train.protocol import aggregate, portable_path

    rows = sorted(rows, key=lambda r: r["seed"])
    settings_doc = {k: portable_path(v) if k == "agents_dir" else v for k, v in asdict(settings).items() if k not in ("out", "figure")}
    if settings.validation_only:
        return {
            "rows": rows,
            "validation_only": True,
            "selection": SELECTION_RULES[settings.selection],
            "settings": settings_doc,
            "config": dict(config),
        }
    aggregates: dict[str, Any] = {}
    for name, key, per_task in (
        ("test_median_vs_nm3", "test_median_vs_nm3", "vs_nm3"),
        ("test_median_vs_nm_p_star", "test_median_vs_nm_p_star", "vs_nm_p_star"),
    ):
        values = [r[key] for r in rows]
        if all(v is not None for v in values):
            aggregates[name] = aggregate(values, settings.n_resamples)
        matrix = [[t[per_task] for t in r["test_tasks"]] for r in rows]
        if all(v is not None for row in matrix for v in row):
            aggregates[f"all_runs_{per_task}"] = stratified_iqm(np.array(matrix), settings.n_resamples)
    aggregates["test_under_cap_share"] = aggregate([r["test_under_cap"] / r["test_n_tasks"] for r in rows], settings.n_resamples)
    median_seed = lower_median_seed(rows, "test_median_vs_nm3")
    median_row = next(r for r in rows if r["seed"] == median_seed)
    return {
        "rows": rows,
        "aggregates": aggregates,
        "median_seed": {
            "seed": median_seed,
            "rule": "lower median of the per-seed median over test tasks of learned / NM-3",
            "test_median_vs_nm3": median_row["test_median_vs_nm3"],
            "test_under_cap": median_row["test_under_cap"],
            "test_n_tasks": median_row["test_n_tasks"],
            "test_under_cap_share": median_row["test_under_cap"] / median_row["test_n_tasks"],
        },
        "shipped_seed": {
            "seed": lower_median_seed(rows, "validation_score"),
            "rule": "lower median of the chosen checkpoints' validation scores (no test episode picks it)",
        },
        "selection": SELECTION_RULES[settings.selection],
        "statistics": "IQM = scipy.stats.trim_mean(x, 0.25); 95 % percentile bootstrap over seeds (scipy.stats.bootstrap); all_runs_*: IQM of every (seed, task) ratio, stratified bootstrap over seeds within tasks",
        "settings": settings_doc,
        "config": dict(config),
    }



def plot(doc: Mapping[str, Any], out: str | Path) -> Path:
    """Per-seed test medians with the IQM and CI (left), every test task's ratio per seed (middle), validation curves (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = doc["rows"]
    fig, (ax_l, ax_m, ax_r) = plt.subplots(1, 3, figsize=(15, 4.5), gridspec_kw={"width_ratios": [1, 2, 1.5]})
    for i, (name, key, label) in enumerate(
        (("test_median_vs_nm3", "test_median_vs_nm3", "learned / NM-3"), ("test_median_vs_nm_p_star", "test_median_vs_nm_p_star", "learned / NM-p*"))
    ):
        if name not in doc["aggregates"]:
            continue
        agg = doc["aggregates"][name]
        ys = [r[key] for r in rows]
        ax_l.scatter(i + np.linspace(-0.15, 0.15, len(ys)), ys, s=18, zorder=3)
        lo, hi = agg["iqm_ci"]
        ax_l.errorbar([i + 0.3], [agg["iqm"]], yerr=[[agg["iqm"] - lo], [hi - agg["iqm"]]], fmt="ks", capsize=4, label="IQM, 95 % CI" if i == 0 else None)
        ax_l.text(i, min(ys) - 0.02, label, ha="center", va="top", fontsize=9)
    ax_l.axhline(1.0, color="grey", lw=0.8)
    ax_l.set_xticks([])
    ax_l.set_ylabel("median over test tasks")
    ax_l.legend(loc="best", fontsize=8)
    n_tasks = rows[0]["test_n_tasks"]
    for j, r in enumerate(rows):
        xs = np.arange(n_tasks) + (j - len(rows) / 2) * 0.8 / len(rows)
        ys = [t["vs_nm3"] if t["vs_nm3"] is not None else np.nan for t in r["test_tasks"]]
        over = [not t["under_cap"] for t in r["test_tasks"]]
        ax_m.scatter(xs, ys, s=8, c=["tab:red" if o else "tab:blue" for o in over])
    ax_m.axhline(1.0, color="grey", lw=0.8)
    ax_m.set_xlabel("test task")
    ax_m.set_ylabel("learned / NM-3 (red: over the cap or a limit)")
    for r in rows:
        curve = r["validation_curve"]
        ax_r.plot([c["timesteps"] for c in curve], [c["score"] for c in curve], marker=".", lw=0.9, label=f"seed {r['seed']}")
    ax_r.set_xlabel("env steps")
    ax_r.set_ylabel("validation score (median learned / NM-3)")
    ax_r.legend(fontsize=7, ncol=2)
    m = doc["median_seed"]
    fig.suptitle(
        f"generalisation: {len(rows)} seeds on the task family, checkpoints chosen on validation tasks; median seed {m['seed']}: "
        f"{m['test_median_vs_nm3']:.3f} x NM-3, {m['test_under_cap']}/{m['test_n_tasks']} test tasks under the cap"
    )
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def ship(row: Mapping[str, Any], agents_dir: str | Path) -> Path:
    """Copy a seed's chosen model (as ``model.zip`` + ``vecnormalize.pkl``) and config into ``agents_dir``."""
    root = Path(agents_dir)
    root.mkdir(parents=True, exist_ok=True)
    src = Path(row["run_dir"])
    shutil.copyfile(src / row["chosen_model"], root / "model.zip")
    shutil.copyfile(src / row["chosen_stats"], root / "vecnormalize.pkl")
    config = json.loads((src / "config.json").read_text())
    config.update(runs_dir="runs", run_name="")  # no machine paths in what is shipped
    (root / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    return root


def format_validation_summary(doc: Mapping[str, Any]) -> str:
    """A Markdown table of a ``--validation-only`` run: each seed's validation curve and its chosen checkpoint."""
    lines = [
        "| seed | validation curve ([k steps] score, tasks under cap) | chosen at [steps] | validation score | validation tasks under cap | train [s] |",
        "|---|---|---|---|---|---|",
    ]
    for r in doc["rows"]:
        curve = ", ".join(f"[{c['timesteps'] // 1000}k] {c['score']:.3f} {c['under_cap']}" for c in r["validation_curve"])
        lines.append(
            f"| {r['seed']} | {curve} | {r['chosen_timesteps']} | {r['validation_score']:.3f} | "
            f"{r['validation_under_cap']}/{r['validation_n_tasks']} | {r['train_s']:.0f} |"
        )
    curves = [c for r in doc["rows"] for c in r["validation_curve"]]
    full = sum(c["under_cap"] == c["n_tasks"] for c in curves)
    lines.append("")
    lines.append(
        f"checkpoints with every validation task under the cap: {full}/{len(curves)}; "
        f"mean share of validation tasks under the cap over all checkpoints: {np.mean([c['under_cap'] / c['n_tasks'] for c in curves]):.3f}; "
        f"chosen checkpoints' validation scores: median {np.median([r['validation_score'] for r in doc['rows']]):.3f} "
        f"(selection: {doc['selection']}); no test episode was run"
    )
    return "\n".join(lines)


def format_summary(doc: Mapping[str, Any]) -> str:
    """A Markdown table of the seeds and the aggregates (of either kind of run)."""
    if doc.get("validation_only"):
        return format_validation_summary(doc)
    lines = [
        "| seed | chosen at [steps] | validation score | validation tasks under cap | test median learned/NM-3 | test median learned/NM-p* | test tasks under cap | train [s] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    for r in doc["rows"]:
        chosen = next(c for c in r["validation_curve"] if c["timesteps"] == r["chosen_timesteps"])
        lines.append(
            f"| {r['seed']} | {r['chosen_timesteps']} | {r['validation_score']:.3f} | {chosen['under_cap']}/{chosen['n_tasks']} | "
            f"{fmt(r['test_median_vs_nm3'])} | "
            f"{fmt(r['test_median_vs_nm_p_star'])} | {r['test_under_cap']}/{r['test_n_tasks']} | {r['train_s']:.0f} |"
        )
    lines.append("")
    for name, agg in doc["aggregates"].items():
        if "mean" in agg:
            lines.append(
                f"{name}: IQM {agg['iqm']:.3f} [{agg['iqm_ci'][0]:.3f}, {agg['iqm_ci'][1]:.3f}], "
                f"mean {agg['mean']:.3f} [{agg['mean_ci'][0]:.3f}, {agg['mean_ci'][1]:.3f}] (95 % CI over seeds, n = {agg['n']})"
            )
        else:
            lines.append(
                f"{name}: IQM {agg['iqm']:.3f} [{agg['iqm_ci'][0]:.3f}, {agg['iqm_ci'][1]:.3f}] "
                f"(95 % stratified bootstrap CI, {agg['n_seeds']} seeds x {agg['n_tasks']} tasks)"
            )
    missed = {
        r["seed"]: [(i, round(t["peak_joint_torque_nm"] / t["cap"], 3)) for i, t in enumerate(r["test_tasks"]) if not t["under_cap"]]
        for r in doc["rows"]
    }
    lines.append(
        "test tasks over the cap or a limit (task index, peak torque / cap), per seed: "
        + "; ".join(f"{seed}: {items if items else 'none'}" for seed, items in missed.items())
    )
    lines.append(f"selection: {doc['selection']}")
    m = doc["median_seed"]
    lines.append(
        f"median seed {m['seed']}: test median learned/NM-3 {m['test_median_vs_nm3']:.3f}, "
        f"{m['test_under_cap']}/{m['test_n_tasks']} test tasks under the cap ({100 * m['test_under_cap_share']:.0f} %); "
        f"shipped seed {doc['shipped_seed']['seed']} ({doc['shipped_seed']['rule']})"
    )
    return "\n".join(lines)


def _run_all(settings: GeneralisationSettings, progress: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    from nm_gym.train.protocol import run_seeds

    return run_seeds(run_seed, asdict(settings), settings.seeds, progress, settings.workers, settings.backend, settings.address)


def run_generalisation(settings: GeneralisationSettings, show_progress: bool = True) -> dict[str, Any]:
    """Train every seed, choose on validation, evaluate on test; write the JSON, the figure and the shipped agent.

    Raises:
        NmGymError: a bad setting or missing references (before any training).
    """
    from tqdm import tqdm

    from nm_gym.outputs import check_output_file
    from nm_gym.train.core import resolve_config

    settings.validate()
    check_output_file("--out", settings.out)
    if settings.figure and not settings.validation_only:
        check_output_file("--figure", settings.figure)
    for name in ("validation",) if settings.validation_only else ("validation", "test"):
        load_references(settings.references, name, settings.max_tasks)  # missing references fail before training
    resolved = resolve_config(seed_config(settings, settings.seeds[0]))
    bar = tqdm(total=len(settings.seeds), desc="seeds", unit="seed", disable=not show_progress)

    def progress(row: dict[str, Any]) -> None:
        bar.update(1)
        if settings.validation_only:
            bar.write(
                f"seed {row['seed']}: chosen at {row['chosen_timesteps']} steps (validation {row['validation_score']:.3f}, "
                f"{row['validation_under_cap']}/{row['validation_n_tasks']} under the cap), {row['wall_s']:.0f} s"
            )
            return
        bar.write(
            f"seed {row['seed']}: chosen at {row['chosen_timesteps']} steps (validation {row['validation_score']:.3f}); "
            f"test median learned/NM-3 {row['test_median_vs_nm3']:.3f}, {row['test_under_cap']}/{row['test_n_tasks']} under the cap, "
            f"{row['wall_s']:.0f} s"
        )

    # The workers get the resolved config (p* and the study task's gain): no seed searches again.
    worker_settings = replace(settings, config={k: v for k, v in resolved.to_dict().items() if k not in _BOOKKEEPING})
    rows = _run_all(worker_settings, progress)
    bar.close()
    config = {k: v for k, v in resolved.to_dict().items() if k not in ("seed", "run_name", "runs_dir", "progress_bar")}
    doc = summarise(rows, settings, config)
    out = Path(settings.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    if settings.validation_only:
        return doc
    if settings.figure:
        plot(doc, settings.figure)
    if settings.agents_dir:
        row = next(r for r in doc["rows"] if r["seed"] == doc["shipped_seed"]["seed"])
        root = ship(row, settings.agents_dir)
        (root / "README.md").write_text(
            "# The generalist: PPO-Lagrangian on the task family\n\n"
            f"Written by `python -m nm_gym.train.generalisation` (results in `{settings.out}`): seed "
            f"{row['seed']}'s checkpoint at {row['chosen_timesteps']} steps, chosen on the validation tasks; the seed is "
            f"{doc['shipped_seed']['rule']}. Evaluate it on any task: `python -m nm_gym.train.evaluate --agent generalist "
            "--env-kwargs '{\"task\": {...}}' --no-ceiling`.\n\n" + format_summary(doc) + "\n"
        )
    return doc


# The scripted schedules --base-sweep compares on the validation tasks.
BASE_SWEEP_POWERS = (0.0, 0.1, 0.2, 0.3, 0.40419122345911335)
BASE_SWEEP_FRACTIONS = (0.9, 0.95)


def base_sweep(
    powers: Sequence[float] = BASE_SWEEP_POWERS,
    fractions: Sequence[float] = BASE_SWEEP_FRACTIONS,
    references: str = DEFAULT_REFERENCES,
    max_tasks: int = 0,
) -> list[dict[str, Any]]:
    """The residual's candidate bases as scripted schedules on the validation tasks (never the test tasks).

    For each ``p`` and fraction: NM-p at ``fraction`` x each task's probe-calibrated ``k``
    (:func:`nm_gym.train.references.task_nm_power_gain`, as the residual's zero action) run
    once in each validation task's env; the score is :func:`validation_score` (median
    learned/NM-3, 0 for a task over a limit).
    """
    from nm_gym.policies import NaturalMotionPower
    from nm_gym.rollout import make_env, rollout
    from nm_gym.baselines.task_references import limit_flag
    from nm_gym.tasks import Task
    from nm_gym.train.references import task_nm_power_gain

    refs = load_references(references, "validation", max_tasks)
    out = []
    for p in powers:
        for fraction in fractions:
            episodes = []
            for ref in refs:
                task = Task.from_dict(ref["task"])
                env = make_env(task.env_kwargs())
                try:
                    m = rollout(env, NaturalMotionPower.from_env(env, fraction * task_nm_power_gain(ref["task"], p), p)).metrics
                finally:
                    env.close()
                episodes.append({**m.to_dict(), "under_cap": limit_flag(m, task.torque_cap_nm) is None})
            out.append({"p": p, "fraction": fraction, "score": validation_score(episodes, refs), "under_cap": sum(e["under_cap"] for e in episodes), "n_tasks": len(episodes)})
    return out


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m nm_gym.train.generalisation``."""
    d = GeneralisationSettings()
    p = argparse.ArgumentParser(prog="python -m nm_gym.train.generalisation", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0-7", help="seeds: a range 0-7 or a list 0,3,5")
    p.add_argument("--total-timesteps", type=int, default=d.total_timesteps, help="env steps per seed")
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every, help="env steps between scored checkpoints")
    p.add_argument("--config", default="{}", help="PPO config fields on top of DEFAULT_CONFIG and the PPOConfig defaults, as JSON")
    p.add_argument("--workers", type=int, default=d.workers, help="seeds at once (local backend)")
    p.add_argument("--backend", choices=("local", "ray"), default=d.backend, help="local process pool or Ray tasks")
    p.add_argument("--address", default=d.address, help="Ray cluster address (empty: local ray.init())")
    p.add_argument("--runs-dir", default=d.runs_dir, help="parent of the seeds' run directories")
    p.add_argument("--out", default=d.out, help="results JSON")
    p.add_argument("--figure", default=d.figure, help="figure PNG ('' for none)")
    p.add_argument("--agents-dir", default=d.agents_dir, help="copy the shipped seed's chosen model here ('' for nowhere)")
    p.add_argument("--references", default=d.references, help="task references files, {set} = validation / test")
    p.add_argument("--max-tasks", type=int, default=d.max_tasks, help="only the first N tasks of each set (0: all)")
    p.add_argument("--n-resamples", type=int, default=d.n_resamples, help="bootstrap resamples")
    p.add_argument("--selection", choices=SELECTIONS, default=d.selection, help="how each seed's checkpoint is chosen on the validation tasks")
    p.add_argument(
        "--validation-only",
        action="store_true",
        help="train and score the checkpoints on the validation tasks only (no test episode, figure or shipped agent): to choose a configuration",
    )
    p.add_argument("--base-sweep", action="store_true", help="only print the candidate bases (scripted NM-p) scored on the validation tasks")
    p.add_argument("--score-run", default="", help="only score a run directory's checkpoints on the validation tasks and print them")
    p.add_argument("--show", default="", help="only print the tables of an existing results JSON (e.g. results/rl_generalisation.json)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry; returns 0, or exits 2 on bad input."""
    from nm_gym.train.protocol import parse_config, parse_seeds, show_results

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.show:
        return show_results(parser, args.show, format_summary, "generalisation")
    if args.score_run:
        try:
            curve = score_checkpoints(args.score_run, load_references(args.references, "validation", args.max_tasks))
        except NmGymError as exc:
            parser.error(str(exc))
        print("| checkpoint [steps] | validation score (median learned/NM-3, 0 over a limit) | validation tasks under the cap |")
        print("|---|---|---|")
        for c in curve:
            print(f"| {c['timesteps']} | {c['score']:.3f} | {c['under_cap']}/{c['n_tasks']} |")
        return 0
    if args.base_sweep:
        try:
            rows = base_sweep(references=args.references, max_tasks=args.max_tasks)
        except NmGymError as exc:
            parser.error(str(exc))
        print("| p | fraction of each task's k | validation score (median NM-p/NM-3, 0 over a limit) | tasks under the cap |")
        print("|---|---|---|---|")
        for r in rows:
            print(f"| {r['p']:.3f} | {r['fraction']} | {r['score']:.3f} | {r['under_cap']}/{r['n_tasks']} |")
        return 0
    try:
        settings = GeneralisationSettings(
            seeds=parse_seeds(args.seeds),
            total_timesteps=args.total_timesteps,
            checkpoint_every=args.checkpoint_every,
            config={**DEFAULT_CONFIG, **parse_config(args.config)},
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            runs_dir=args.runs_dir,
            out=args.out,
            figure=args.figure,
            agents_dir=args.agents_dir,
            references=args.references,
            max_tasks=args.max_tasks,
            n_resamples=args.n_resamples,
            selection=args.selection,
            validation_only=args.validation_only,
        )
        doc = run_generalisation(settings)
    except NmGymError as exc:
        parser.error(str(exc))
    print(format_summary(doc))
    if settings.validation_only:
        print(f"wrote {settings.out}")
        return 0
    print(f"wrote {settings.out}" + (f", {settings.figure}" if settings.figure else "") + (f", {settings.agents_dir}/" if settings.agents_dir else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
