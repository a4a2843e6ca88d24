"""The standing table of each benchmark id: ``nm-gym leaderboard [--env ID]``.

Computed from shipped data only, no episode is run: the scripted rows from the
benchmark's references (:mod:`nm_gym.references`: CS, NM-3, NM-p*, the per-task tuned
power law, the search on the matched-torque task, and the ramp-aware time-optimal
ceiling, which scores 1 by definition), the learned rows from each shipped set's
``results.json`` (``train/agents/NAME/``, written by ``nm-gym experiment --ship NAME``:
rliable's IQM over seeds with its 95 % stratified-bootstrap CI), and the resolution from
the shipped sensitivity measurement (``train/agents/sensitivity.json``, ``nm-gym
sensitivity``). On the family the rows are the 24 **test** tasks (the learned agents chose
their checkpoints on the validation tasks). The score is the mean over a row's tasks of
the normalised score (:mod:`nm_gym.score`: distance over the task's ceiling, 0 for an
episode that crossed its cap or a limit); learned rows are also given as a ratio to the
strongest scripted row (the highest score but the ceiling's). The output is the same on
every machine: the same JSON, the same formatting.
"""

from __future__ import annotations

import argparse
import re
import statistics
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nm_gym import references
from nm_gym.benchmarks import (
    BENCHMARK_IDS,
    FAMILY_IDS,
    MATCHED_TORQUE_ID,
    MATCHED_TORQUE_SERVO_ID,
    PATH_FAMILY_ID,
    WORKSPACE_ID,
    held_out_sets,
    reported_document,
)
from nm_gym.errors import NmGymError
from nm_gym.score import normalized_score
from nm_gym.train.agent import AGENTS_DIR
from nm_gym.train.experiment import cap_use
from nm_gym.train.sensitivity import SENSITIVITY_FILE, load_sensitivity, shipped_sets
from nm_gym.train.transfer import calibration_probe_budget, shipped_calibrations, shipped_transfers

# (references key, the row's name, nm-gym score's --policy) of the scripted rows.
SCRIPTED: tuple[tuple[str, str, str], ...] = (
    ("cs", "CS-1 (the study's 0.279 rad/s)", "cs"),
    ("nm3", "NM-3 (natural motion, b at the cap)", "nm3"),
    ("nm_p_star", "NM-p* (the study task's p*, k at the cap)", "nm-p*"),
    ("power_law", "power law (p and k tuned per task)", "power-law"),
    ("ramp_power_law", "power law over the ramp (the ramp divided out, p and k tuned per task)", "ramp-power-law"),
    ("search", "search (phase-modulated NM-p, CEM)", "search"),
)
# The shipped sets' expected names and the command that creates each (what the table says while one is missing).
EXPECTED_SETS: dict[str, tuple[str, str]] = {
    MATCHED_TORQUE_ID: ("matched_torque", "nm-gym experiment --algo ars --ship matched_torque"),
    PATH_FAMILY_ID: ("family", "nm-gym experiment --algo ppo --ship family"),
    MATCHED_TORQUE_SERVO_ID: (
        "matched_torque_servo",
        f"nm-gym experiment --algo ars --seeds 32-39 --config '{{\"env_id\": \"{MATCHED_TORQUE_SERVO_ID}\", \"total_timesteps\": 400000}}' --ship matched_torque_servo",
    ),
    WORKSPACE_ID: ("workspace", "nm-gym experiment --algo ppo --seeds 40-47 --config @train/recipes/workspace_ramp.json --ship workspace"),
}
# Where the leaderboard's sensitivity file ships (as the message names it, the same on every machine).
SHIPPED_SENSITIVITY = "train/agents/sensitivity.json"
TITLES = {
    MATCHED_TORQUE_ID: "the study's circle under CS-1's peak torque",
    PATH_FAMILY_ID: "the task family, 24 held-out test tasks",
    WORKSPACE_ID: "the family over the workspace (the arm's pose and the path's plane drawn too), 24 held-out test tasks",
    MATCHED_TORQUE_SERVO_ID: "the study's circle under velocity servos, at CS-1's peak gravity-removed torque there",
}
# The ceiling row's name: the kinematic benchmarks' plan is a bound; the servo's is fitted to its runs.
CEILING_NAMES = {
    MATCHED_TORQUE_SERVO_ID: "time-optimal plan fitted to the servo runs (not a bound)",
}
CEILING_NAME = "time-optimal ceiling (ramp-aware, toppra)"
# The command that writes a benchmark's references (the kinematic ones: nm-gym references).
REFERENCES_COMMANDS = {MATCHED_TORQUE_SERVO_ID: "nm-gym references --servo", WORKSPACE_ID: "nm-gym references --workspace"}


@dataclass(frozen=True)
class Row:
    """One row of a table (scores dimensionless, distances in metres; ``None``: not applicable)."""

    method: str
    score: str
    distance: str
    under_cap: str
    seeds: str
    vs_strongest: str
    command: str
    sort_key: float


def _score_options(env_id: str) -> str:
    """``nm-gym score``'s options that choose the table's tasks (none for the default benchmark)."""
    if env_id == MATCHED_TORQUE_ID:
        return ""
    return f" --env {env_id}" + (f" --task-set {held_out_sets(env_id)[1]}" if env_id in FAMILY_IDS else "")


def scripted_rows(env_id: str) -> tuple[list[Row], float | None, list[str]]:
    """The scripted rows of a benchmark, the strongest scripted score (the ceiling's aside) and notes on missing references."""
    entries = references.entries(reported_document(env_id))
    ceilings = [references.ceiling_m(e) for e in entries]
    task_set = _score_options(env_id)
    rows, notes, best = [], [], None
    if all(c is not None for c in ceilings):
        mean_ceiling = statistics.fmean(c for c in ceilings if c is not None)
        rows.append(
            Row(
                CEILING_NAMES.get(env_id, CEILING_NAME),
                "1.000",
                f"{mean_ceiling:.3f}",
                "-",
                "-",
                "",
                REFERENCES_COMMANDS.get(env_id, "nm-gym references"),
                2.0,
            )
        )
    for key, name, policy in SCRIPTED:
        runs = [e.get(key) for e in entries]
        if all(r is None for r in runs) and key == "search" and env_id in FAMILY_IDS:
            continue  # the search is the matched-torque task's only
        if all(key not in e for e in entries) and key in references.OPTIONAL_ENTRY_RUNS:
            continue  # documents written before the rule was added
        if any(r is None for r in runs) or any(c is None for c in ceilings):
            notes.append(f"{name}: not in the shipped references of every task (nm-gym references regenerates them)")
            continue
        scores = [
            normalized_score(float(r["distance_m"]), float(c), bool(r["kept_limits"]))
            for r, c in zip(runs, ceilings)
            if r is not None and c is not None
        ]
        kept = sum(bool(r["kept_limits"]) for r in runs if r is not None)
        score = statistics.fmean(scores)
        distance = statistics.fmean(float(r["distance_m"]) for r in runs if r is not None)
        best = score if best is None else max(best, score)
        rows.append(
            Row(
                name,
                f"{score:.3f}",
                f"{distance:.3f}",
                f"{kept}/{len(runs)}",
                "-",
                "",
                f"nm-gym score --policy {policy}{task_set}",
                score,
            )
        )
    return rows, best, notes


def _ci(stat: Mapping[str, Any], key: str = "iqm", scale: float = 1.0) -> str:
    return f"{stat[key] / scale:.3f} [{stat['ci'][0] / scale:.3f}, {stat['ci'][1] / scale:.3f}]"


def shown_command(command: str) -> str:
    """A shipped set's recorded command as the table shows it: without ``--out DIR``.

    Where the runs were written does not change them, and the directory is a path of the
    machine that ran them; every other argument stays.
    """
    return re.sub(r" --out(?:=| )\S+", "", command)


def _learned_row(method: str, doc: Mapping[str, Any], best: float | None, command: str) -> Row:
    """The row of a results document with nm-gym experiment's statistics (a shipped set's, or a transfer's)."""
    stats = doc["statistics"]
    n_seeds, n_tasks = int(stats["n_seeds"]), int(stats["n_tasks"])
    kept = sum(int(r["under_cap"]) for r in doc["rows"])
    return Row(
        method,
        _ci(stats["score"]),
        _ci(stats["mean_distance_m"]),
        f"{kept}/{n_seeds * n_tasks}",
        str(n_seeds),
        _ci(stats["score"], scale=best) if best else "-",
        command,
        float(stats["score"]["iqm"]),
    )


def study_task_note(name: str, doc: Mapping[str, Any]) -> list[str]:
    """A note of a family set's seeds on the study's own task (``nm-gym experiment``'s ``study_task`` runs), against NM-p* there."""
    runs = [r.get("study_task") for r in doc["rows"]]
    if not runs or any(run is None for run in runs):
        return []
    (entry,) = references.entries("matched_torque")
    seeds = ", ".join(f"{run['distance_m']:.3f}" for run in runs)
    kept = sum(run["end"] == "completed" for run in runs)
    return [
        f"train/agents/{name} on the study's own task (its cap, pinned in this env), per seed: {seeds} m, {kept}/{len(runs)} "
        f"under the cap; NM-p* travels {entry['nm_p_star']['distance_m']:.3f} m there"
    ]


def cap_use_note(label: str, doc: Mapping[str, Any]) -> list[str]:
    """A note of how close a task family set's seeds (``label``: which runs) run to the cap (:func:`~nm_gym.train.experiment.cap_use`, per seed)."""
    if doc["env_id"] not in FAMILY_IDS:
        return []
    uses = [cap_use(row) for row in doc["rows"]]
    if any(use is None for use in uses):
        return []
    seeds = ", ".join(f"{use:.3f}" for use in uses if use is not None)
    rule = [
        e["power_law"]["peak_joint_torque_nm"] / e["task"]["torque_cap_nm"]
        for e in references.entries(reported_document(doc["env_id"]))
        if e.get("power_law") and e["power_law"]["kept_limits"]
    ]
    tuned = f"; the tuned power law's, calibrated to it, {statistics.median(rule):.3f}" if rule else ""
    return [
        f"{label}: its runs that kept the cap peaked at a median (over the test tasks) of {seeds} of it, per seed{tuned}"
    ]


def learned_rows(env_id: str, best: float | None, agents_dir: Path) -> tuple[list[Row], list[str]]:
    """The learned rows of a benchmark from the shipped results, and a note for each expected set that is missing."""
    rows, notes = [], []
    sets = {name: doc for name, doc in shipped_sets(agents_dir).items() if doc["env_id"] == env_id}
    for name, doc in sorted(sets.items()):
        rows.append(_learned_row(f"learned: {doc['algo'].upper()} (train/agents/{name})", doc, best, shown_command(doc["command"])))
        notes.extend(study_task_note(name, doc))
        notes.extend(cap_use_note(f"train/agents/{name}", doc))
    for name, doc in shipped_calibrations(env_id, agents_dir).items():
        method = (
            f"learned + calibrated: {doc['algo'].upper()} (train/agents/{name}, its gain trimmed to each task by at most "
            f"{calibration_probe_budget(doc)})"
        )
        rows.append(_learned_row(method, doc, best, doc["command"]))
        notes.extend(study_task_note(f"{name} calibrated", doc))
        notes.extend(cap_use_note(f"train/agents/{name} calibrated", doc))
    for name, doc in shipped_transfers(env_id, agents_dir).items():
        method = f"learned: {doc['algo'].upper()} (train/agents/{name}, trained on {doc['trained_on']}, run unchanged)"
        rows.append(_learned_row(method, doc, best, doc["command"]))
    expected, command = EXPECTED_SETS[env_id]
    if expected not in sets:
        notes.append(f"learned rows: missing (no shipped train/agents/{expected}/results.json; `{command}` creates it)")
    return rows, notes


def resolution(env_id: str, path: Path) -> str:
    """The table's resolution line from the shipped sensitivity measurement (relative changes)."""
    doc = load_sensitivity(path)
    if doc is None or env_id not in doc["summary"]:
        return f"Resolution: not measured yet (`nm-gym sensitivity --out {SHIPPED_SENSITIVITY}` measures it)."
    groups = doc["summary"][env_id]
    learned = [g for name, g in groups.items() if name.startswith("agents:")]
    parts = []
    if learned:
        d, t = max(g["distance_rel_spread_max"] for g in learned), max(g["peak_torque_rel_spread_max"] for g in learned)
        parts.append(f"a learned seed's distance moved by up to {d:.1e} (relative; peak torque {t:.1e})")
    if "rules" in groups:
        parts.append(f"a scripted rule's by up to {groups['rules']['distance_rel_spread_max']:.1e}")
    changed = sum(g["end_changed"] for g in groups.values())
    return (
        f"Resolution: under start perturbations of {doc['noise_deg']:g} deg ({doc['k']} per run and task: a change the size of a "
        f"cross-machine rounding difference, amplified by the episode's clips, rate limits and end conditions) "
        + "; ".join(parts)
        + f"; {changed} perturbed episode(s) changed their end. Rows closer than that are ties "
        # The command that writes the shipped file (the file records the command as it ran, paths and all).
        + f"(`nm-gym sensitivity --out {SHIPPED_SENSITIVITY}`)."
    )


def table(env_id: str, agents_dir: Path = AGENTS_DIR, sensitivity: Path = SENSITIVITY_FILE) -> str:
    """The Markdown table of one benchmark id, with its notes and resolution."""
    if env_id not in BENCHMARK_IDS:
        raise NmGymError(f"env_id must be a benchmark id {list(BENCHMARK_IDS)}, got {env_id!r}")
    scripted, best, notes = scripted_rows(env_id)
    learned, learned_notes = learned_rows(env_id, best, agents_dir)
    rows = sorted([*scripted, *learned], key=lambda r: -r.sort_key)
    lines = [
        f"### {env_id}: {TITLES[env_id]}",
        "",
        "| method | score | distance [m] | under the cap | seeds | / strongest scripted | command |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.method} | {r.score} | {r.distance} | {r.under_cap} | {r.seeds} | {r.vs_strongest} | `{r.command}` |"
        )
    lines.append("")
    lines.append(
        "Learned rows: IQM over seeds [95 % stratified-bootstrap CI] (rliable); under the cap: episodes (seeds x tasks) that kept the cap and every limit."
    )
    lines.extend(f"* {note}" for note in (*learned_notes, *notes))
    lines.append(resolution(env_id, sensitivity))
    return "\n".join(lines)


def leaderboard(
    env_ids: Sequence[str] = BENCHMARK_IDS, agents_dir: Path = AGENTS_DIR, sensitivity: Path = SENSITIVITY_FILE
) -> str:
    """Both benchmarks' tables (or those of ``env_ids``), as ``nm-gym leaderboard`` prints them."""
    return "\n\n".join(table(env_id, agents_dir, sensitivity) for env_id in env_ids) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym leaderboard``: print the tables; 2 on a bad argument or a malformed shipped file."""
    parser = argparse.ArgumentParser(
        prog="nm-gym leaderboard",
        description="The standing table of each benchmark id, from the shipped results (no episode is run).",
    )
    parser.add_argument("--env", action="append", choices=BENCHMARK_IDS, help="a benchmark (repeatable; default both)")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        text = leaderboard(tuple(dict.fromkeys(args.env or BENCHMARK_IDS)))
    except NmGymError as exc:
        parser.error(str(exc))
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
