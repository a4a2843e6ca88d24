"""The sensitivity of a result: ``nm-gym sensitivity --out FILE [--k 8] [--noise-deg 1e-9]``.

A benchmark episode is deterministic, but not smooth in its inputs: the command's clip
and rate limits, the residual's log-gain clip, a learned policy's reading of the running
peak torque (a maximum, so a kink), the episode's end conditions (a limit crossed or not)
and the cap test itself are all discontinuities (or kinks) that turn a tiny change of
the start into a visible change of distance and peak torque. A cross-machine rounding
difference (~1e-13 relative in the env's state, measured between CPUs and MuJoCo builds)
is such a change. This command measures what it does: for every shipped agent's seed
(``train/agents/*/``) and every scripted rule of the references (CS, NM-3, NM-p*, the
per-task tuned power law, the search), each task's nominal episode and ``K`` episodes
whose start is perturbed by ``initial_qpos_noise_deg`` (default 1e-9 deg per joint, about
2e-11 rad: the size of a rounding difference, amplified the same way; reset seeds 1..K).

Per run and task it records the nominal distance (m) and peak joint torque (N m), the
largest relative change of each over the ``K`` perturbed episodes, and how many of them
changed whether the episode kept the cap and limits. The file (``--out``, JSON at
:data:`DIGITS` significant digits with provenance) is what the leaderboard states as its
resolution, and what the test that reruns the shipped seeds takes as its tolerance.
"""

from __future__ import annotations

import argparse
import math
import shlex
import statistics
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from nm_gym import references
from nm_gym.benchmarks import (
    BENCHMARK_IDS,
    FAMILY_IDS,
    held_out_sets,
    reported_document,
)
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.evaluation import RULE_KEYS, reference_policy
from nm_gym.outputs import check_output_file, refuse_existing, write_results
from nm_gym.rollout import EpisodeMetrics, rollout
from nm_gym.train.agent import AGENTS_DIR, CONFIG_FILE, RESULTS_FILE, load_agent
from nm_gym.train.config import read_json_file
from nm_gym.train.envs import make_benchmark_env
from nm_gym.train.pool import run_pool

SENSITIVITY_FORMAT = 1
DIGITS = 6
# The shipped file the leaderboard reads (written by: nm-gym sensitivity --out train/agents/sensitivity.json).
SENSITIVITY_FILE = AGENTS_DIR / "sensitivity.json"
DEFAULT_NOISE_DEG = 1e-9
DEFAULT_K = 8
# Each task family's reported tasks (the learned rows are test-set results).
FAMILY_TASK_SETS: dict[str, str] = {env_id: held_out_sets(env_id)[1] for env_id in FAMILY_IDS}


def shipped_sets(agents_dir: Path = AGENTS_DIR) -> dict[str, dict[str, Any]]:
    """``{set name: its results.json}`` of the shipped agent sets (smoke runs left out).

    Raises:
        NmGymError: a malformed results file, naming it.
    """
    out: dict[str, dict[str, Any]] = {}
    if not agents_dir.is_dir():
        return out
    for path in sorted(agents_dir.glob(f"*/{RESULTS_FILE}")):
        doc = read_json_file(path, "results")
        if (
            not isinstance(doc, dict)
            or doc.get("kind") != "nm-gym experiment"
            or doc.get("env_id") not in BENCHMARK_IDS
            or not isinstance(doc.get("rows"), list)
        ):
            raise NmGymError(f"{str(path)!r} is not the results of nm-gym experiment")
        if not doc.get("smoke_max_tasks"):
            out[path.parent.name] = doc
    return out


def _end(metrics: EpisodeMetrics) -> str:
    return next((flag for flag in LIMIT_FLAGS if getattr(metrics, flag)), "completed")


def _policy(agent: Any, job: Mapping[str, Any], entry: Mapping[str, Any], env: Any) -> Any:
    """A fresh policy of a run: the agent's, or the scripted rule with the task's reference numbers."""
    return agent.policy() if agent is not None else reference_policy(str(job["rule"]), dict(entry), env)


def measure_run(payload: Mapping[str, Any], job: Mapping[str, Any]) -> dict[str, Any]:
    """One run (a scripted rule or an agent's seed) on every task: nominal and ``K`` perturbed episodes each (a JSON-ready row)."""
    env_id, k, noise = str(job["env_id"]), int(payload["k"]), float(payload["noise_deg"])
    family = env_id in FAMILY_TASK_SETS
    kwargs: dict[str, Any] = {"task_set": FAMILY_TASK_SETS[env_id]} if family else {}
    nominal_env = make_benchmark_env(env_id, **kwargs)
    noisy_env = make_benchmark_env(env_id, initial_qpos_noise_deg=noise, **kwargs)
    entries = references.entries(reported_document(env_id))[: int(payload["max_tasks"]) or None]
    agent = load_agent(job["agent"]) if job["kind"] == "agent" else None
    tasks = []
    try:
        for index, entry in enumerate(entries):
            options = {"task_index": index} if family else None
            m0 = rollout(nominal_env, _policy(agent, job, entry, nominal_env), seed=0, options=options).metrics
            runs = [
                rollout(noisy_env, _policy(agent, job, entry, noisy_env), seed=s, options=options).metrics
                for s in range(1, k + 1)
            ]
            d0, t0, end0 = m0.distance_m, m0.peak_joint_torque_nm, _end(m0)
            tasks.append(
                {
                    "index": index,
                    "distance_m": d0,
                    "peak_joint_torque_nm": t0,
                    "end": end0,
                    "distance_rel_spread": max(abs(m.distance_m - d0) for m in runs) / d0,
                    "peak_torque_rel_spread": max(abs(m.peak_joint_torque_nm - t0) for m in runs) / t0,
                    "end_changed": sum(_end(m) != end0 for m in runs),
                }
            )
    finally:
        nominal_env.close()
        noisy_env.close()
    return {**{key: job[key] for key in ("env_id", "kind", "name", "seed") if key in job}, "tasks": tasks}


def jobs(env_ids: Sequence[str], agents_dir: Path) -> list[dict[str, Any]]:
    """Every run to measure: each available scripted rule of each benchmark, each shipped seed."""
    out: list[dict[str, Any]] = []
    for env_id in env_ids:
        entries = references.entries(reported_document(env_id))
        for rule, key in RULE_KEYS.items():  # each rule whose numbers every reported task's references hold
            if all(entry.get(key) for entry in entries):
                out.append({"env_id": env_id, "kind": "rule", "name": rule, "rule": rule})
    for set_name, doc in shipped_sets(agents_dir).items():
        if doc["env_id"] in env_ids:
            for row in doc["rows"]:
                seed_dir = agents_dir / set_name / str(row["seed"])
                if (seed_dir / CONFIG_FILE).is_file():
                    out.append(
                        {
                            "env_id": doc["env_id"],
                            "kind": "agent",
                            "name": set_name,
                            "seed": int(row["seed"]),
                            "agent": str(seed_dir),
                        }
                    )
    return out


def summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Per benchmark and kind (scripted rules, each agent set): the largest and the median relative spread of distance and peak torque, and the episodes whose end changed."""
    out: dict[str, Any] = {}
    for row in rows:
        group = out.setdefault(row["env_id"], {}).setdefault(
            "rules" if row["kind"] == "rule" else f"agents:{row['name']}", []
        )
        group.extend(row["tasks"])
    result: dict[str, Any] = {}
    for env_id, groups in out.items():
        result[env_id] = {}
        for group, tasks in groups.items():
            d = [t["distance_rel_spread"] for t in tasks]
            p = [t["peak_torque_rel_spread"] for t in tasks]
            result[env_id][group] = {
                "episodes": len(tasks),
                "distance_rel_spread_max": max(d),
                "distance_rel_spread_median": statistics.median(d),
                "peak_torque_rel_spread_max": max(p),
                "peak_torque_rel_spread_median": statistics.median(p),
                "end_changed": sum(t["end_changed"] for t in tasks),
            }
    return result


def tolerance(doc: Mapping[str, Any], env_id: str, set_name: str, seed: int, index: int) -> dict[str, Any] | None:
    """The measured spread of one shipped seed's task in a sensitivity document: its row's task entry, or ``None``."""
    for row in doc.get("runs", []):
        if (
            row.get("env_id") == env_id
            and row.get("kind") == "agent"
            and row.get("name") == set_name
            and row.get("seed") == seed
        ):
            for task in row["tasks"]:
                if task["index"] == index:
                    return dict(task)
    return None


def load_sensitivity(path: Path = SENSITIVITY_FILE) -> dict[str, Any] | None:
    """The shipped sensitivity document, or ``None`` where it has not been written.

    Raises:
        NmGymError: a malformed file, naming it.
    """
    if not path.is_file():
        return None
    doc = read_json_file(path, "sensitivity")
    if not isinstance(doc, dict) or doc.get("format") != SENSITIVITY_FORMAT or not isinstance(doc.get("summary"), dict):
        raise NmGymError(f"{str(path)!r} is not a sensitivity document of format {SENSITIVITY_FORMAT}")
    return doc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="nm-gym sensitivity",
        description="The spread of distance and peak torque of every shipped agent and scripted rule under tiny perturbations of the start.",
    )
    p.add_argument(
        "--out",
        required=True,
        help="the JSON file to write (the shipped one: train/agents/sensitivity.json); refused if it exists unless --force",
    )
    p.add_argument(
        "--k",
        type=int,
        default=DEFAULT_K,
        help=f"perturbed episodes per run and task (reset seeds 1..K; default {DEFAULT_K})",
    )
    p.add_argument(
        "--noise-deg",
        type=float,
        default=DEFAULT_NOISE_DEG,
        help=f"the start perturbation: initial_qpos_noise_deg of the perturbed episodes (default {DEFAULT_NOISE_DEG:g} deg)",
    )
    p.add_argument(
        "--env", action="append", choices=BENCHMARK_IDS, help="a benchmark to measure (repeatable; default every one)"
    )
    p.add_argument(
        "--max-tasks", type=int, default=0, help="smoke runs: the first N family test tasks only (0: all 24)"
    )
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--force", action="store_true", help="replace an existing --out")
    p.add_argument(
        "--update",
        action="store_true",
        help="measure the --env benchmarks anew into the existing --out, keeping its other benchmarks' runs (same --k, --noise-deg, --max-tasks)",
    )
    return p


def run_sensitivity(
    env_ids: Sequence[str],
    out: str,
    k: int,
    noise_deg: float,
    max_tasks: int = 0,
    workers: int = 2,
    force: bool = False,
    agents_dir: Path = AGENTS_DIR,
    command: str = "",
    update: bool = False,
) -> dict[str, Any]:
    """Measure every run (:func:`jobs`) and write the document; returns it.

    ``update``: ``out`` must be a sensitivity document of the same ``k``, ``noise_deg`` and
    ``max_tasks``; its runs of the benchmarks not in ``env_ids`` are kept (``kept`` names the
    command that measured them), those of ``env_ids`` measured anew.

    Raises:
        NmGymError: a bad argument or output path, or an ``update`` of another document (before any episode).
    """
    for name, value, low, high in (("k", k, 1, 100), ("max_tasks", max_tasks, 0, 24), ("workers", workers, 1, 16)):
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise NmGymError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    if not (isinstance(noise_deg, float) and math.isfinite(noise_deg) and 0.0 < noise_deg <= 1e-3):
        raise NmGymError(f"noise_deg must be in (0, 1e-3] deg (a tiny perturbation), got {noise_deg!r}")
    check_output_file("--out", out)
    kept: list[dict[str, Any]] = []
    earlier: dict[str, Any] = {}
    if update:
        earlier = read_json_file(out, "--update's sensitivity document")
        if not isinstance(earlier, dict) or earlier.get("kind") != "nm-gym sensitivity" or not isinstance(earlier.get("runs"), list):
            raise NmGymError(f"--update: {out!r} is not a sensitivity document")
        theirs = (earlier.get("k"), earlier.get("noise_deg"), earlier.get("max_tasks"))
        if theirs != (k, noise_deg, max_tasks or None):
            raise NmGymError(f"--update: {out!r} was measured with k, noise_deg, max_tasks = {theirs}, not {(k, noise_deg, max_tasks or None)}")
        kept = [row for row in earlier["runs"] if row.get("env_id") not in env_ids]
    else:
        refuse_existing("--out", out, force)
    todo = jobs(env_ids, agents_dir)
    rows = run_pool(
        measure_run,
        {"k": k, "noise_deg": noise_deg, "max_tasks": max_tasks},
        todo,
        workers,
        lambda r: print(f"{r['env_id']} {r['name']} {r.get('seed', '')}: done"),
        one_per_process=False,
    )
    rows = sorted([*kept, *rows], key=lambda r: (r["env_id"], r["kind"], r["name"], r.get("seed", -1)))
    measured = sorted({r["env_id"] for r in rows})
    doc = {
        "format": SENSITIVITY_FORMAT,
        "kind": "nm-gym sensitivity",
        "command": command,
        "noise_deg": noise_deg,
        "k": k,
        "max_tasks": max_tasks or None,
        "family_task_sets": {env_id: FAMILY_TASK_SETS[env_id] for env_id in measured if env_id in FAMILY_TASK_SETS},
        "summary": summary(rows),
        "runs": rows,
    }
    if kept:
        doc["kept"] = {
            "command": earlier.get("kept", {}).get("command", earlier.get("command", "")),
            "benchmarks": sorted({r["env_id"] for r in kept}),
        }
    write_results(out, doc, DIGITS)
    return doc


def format_summary(doc: Mapping[str, Any]) -> str:
    lines = [
        "| benchmark | runs | episodes | distance: max rel. spread | median | peak torque: max rel. spread | median | ends changed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for env_id, groups in doc["summary"].items():
        for group, s in groups.items():
            lines.append(
                f"| {env_id} | {group} | {s['episodes']} | {s['distance_rel_spread_max']:.2e} | {s['distance_rel_spread_median']:.2e} | "
                f"{s['peak_torque_rel_spread_max']:.2e} | {s['peak_torque_rel_spread_median']:.2e} | {s['end_changed']} |"
            )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym sensitivity``: 0 when done, 2 on a bad argument."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(args_list)
    try:
        doc = run_sensitivity(
            tuple(dict.fromkeys(args.env or BENCHMARK_IDS)), args.out, args.k, args.noise_deg, args.max_tasks, args.workers, args.force,
            command="nm-gym sensitivity " + shlex.join(args_list), update=args.update,
        )  # fmt: skip
    except NmGymError as exc:
        parser.error(str(exc))
    print(format_summary(doc))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
