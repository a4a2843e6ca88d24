"""A shipped agent set run unchanged on another one-task benchmark: ``nm-gym transfer --set NAME --env ID``.

The agents of ``train/agents/NAME`` were trained on one benchmark id (``results.json``'s
``env_id``); this runs every seed's shipped agent, as it is, on another id with the same
observation (the matched-torque task in another physics mode, say: does a profile learned
on the kinematic arm still keep the cap when the arm's velocity servos move it?). Each
seed's episode is scored by :func:`nm_gym.evaluation.score_policy` and the seeds are
summarised as ``nm-gym experiment`` summarises them (rliable's IQM, 95 % stratified-bootstrap
CIs, :func:`nm_gym.train.experiment.statistics`). The document goes to
``train/agents/NAME/transfer_<ID's name>.json`` by default, where ``nm-gym leaderboard`` reads
it (a row beside the target benchmark's own)::

    nm-gym transfer --set matched_torque --env nm_gym/PA10MatchedTorqueServo-v1

On a task family ``--task-set`` runs a set on another of its own benchmark's reported sets
instead (the workspace's hidden tasks: ``nm-gym transfer --set workspace --env
nm_gym/PA10Workspace-v1 --task-set workspace_hidden``, into
``transfer_PA10Workspace-v1_workspace_hidden.json``): the seeds' reported agents, chosen on
the validation tasks as shipped, on tasks no choice saw.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nm_gym.benchmarks import BENCHMARK_IDS, FAMILY_IDS, held_out_sets, reported_document
from nm_gym.errors import NmGymError, int_argument
from nm_gym.outputs import check_output_file, refuse_existing, results_unchanged, write_results
from nm_gym.progress import progress_bar
from nm_gym.train.agent import AGENTS_DIR, MAX_CALIBRATION_PROBES
from nm_gym.train.config import read_json_file
from nm_gym.train.experiment import (
    DEFAULT_REPS,
    RESULTS_DIGITS,
    cap_use,
    format_seed_medians,
    score_agent,
    statistics,
    study_task_run,
)
from nm_gym.train.sensitivity import shipped_sets

TRANSFER_FORMAT = 1
TRANSFER_KIND = "nm-gym transfer"
TRANSFER_PREFIX = "transfer_"


CALIBRATED_PREFIX = "calibrated_"


def transfer_file(
    set_name: str, env_id: str, agents_dir: Path = AGENTS_DIR, task_set: str | None = None, calibrated: bool = False
) -> Path:
    """Where a set's transfer to ``env_id`` ships: ``agents_dir/NAME/transfer_<the id's name>[_<task set>].json``
    (calibrated: ``calibrated_<the id's name>_<task set>.json``, the family's reported set unless ``task_set``)."""
    if calibrated and task_set is None and env_id in FAMILY_IDS:
        task_set = held_out_sets(env_id)[1]
    suffix = "" if task_set is None else f"_{task_set}"
    prefix = CALIBRATED_PREFIX if calibrated else TRANSFER_PREFIX
    return agents_dir / set_name / f"{prefix}{env_id.split('/')[-1]}{suffix}.json"


def transfer(
    set_name: str,
    env_id: str,
    reps: int = DEFAULT_REPS,
    agents_dir: Path = AGENTS_DIR,
    *,
    task_set: str | None = None,
    calibration_probes: int = 0,
    exponent_biases: Sequence[float] = (0.0,),
    progress: bool = True,
) -> dict[str, Any]:
    """Every seed of a shipped set on ``env_id`` (a family's: on its ``task_set``), unchanged: the rows and their statistics (JSON-ready).

    ``calibration_probes`` > 0: each seed's agent calibrated to each task by that many probe
    episodes at most (:class:`~nm_gym.train.agent.CalibratedAgentPolicy`), on a family's own
    id, on its reported set (``task_set`` None) or another of its sets; with several
    ``exponent_biases`` that many probes at each of the base's exponent offsets, the
    furthest kept run taken.

    Raises:
        NmGymError: an unknown set or id, the set's own id (without a task set), a family
            (whose observation differs from the one-task benchmarks'), or a task set that is
            not another reported set of the set's own family.
    """
    sets = shipped_sets(agents_dir)
    if set_name not in sets:
        raise NmGymError(f"--set must be a shipped agent set {sorted(sets)}, got {set_name!r}")
    source = sets[set_name]
    if env_id not in BENCHMARK_IDS:
        raise NmGymError(f"--env must be a benchmark id {list(BENCHMARK_IDS)}, got {env_id!r}")
    biases = tuple(float(b) for b in exponent_biases)
    if biases != (0.0,) and not calibration_probes:
        raise NmGymError(f"--calibrate-exponents {','.join(map(str, biases))} needs --calibrate N (the probes at each)")
    if calibration_probes:
        if env_id != source["env_id"] or env_id not in FAMILY_IDS:
            raise NmGymError(f"--calibrate runs a family's set on its own tasks: {set_name!r} was trained on {source['env_id']}, got --env {env_id}")
        reported = held_out_sets(env_id)[1]
        task_set = reported if task_set is None else task_set
        reported_document(env_id, task_set)  # one of the id's sets, or the refusal naming them
        if task_set == held_out_sets(env_id)[0]:
            raise NmGymError(f"--task-set {task_set!r} is the one the set's checkpoints were chosen on; give {reported!r} or another")
    elif task_set is not None:
        if env_id != source["env_id"] or env_id not in FAMILY_IDS:
            raise NmGymError(f"--task-set runs a family's set on another of its own sets: {set_name!r} was trained on {source['env_id']}, got --env {env_id}")
        reported_document(env_id, task_set)  # one of the id's sets, or the refusal naming them
        own = {str(r.get("task_set")) for r in source["rows"]}
        if task_set in own or task_set in held_out_sets(env_id):
            raise NmGymError(f"--task-set {task_set!r} is one the set was chosen or reported on; give another of {env_id}'s sets")
    elif env_id == source["env_id"]:
        raise NmGymError(f"the set {set_name!r} was trained on {env_id}: its own results say how it does there")
    elif env_id in FAMILY_IDS or source["env_id"] in FAMILY_IDS:
        raise NmGymError(f"a transfer runs between one-task benchmarks (the family's observation differs), got {source['env_id']} -> {env_id}")
    rows = []
    with progress_bar(total=len(source["rows"]), desc=f"{set_name} on {env_id}", unit="seed", enabled=progress) as bar:
        for row in source["rows"]:
            agent_dir = agents_dir / set_name / str(row["agent"])
            report = score_agent(
                agent_dir, env_id, task_set, calibration_probes=calibration_probes, exponent_biases=biases
            )
            # A calibrated workspace set on its reported tasks also runs the study's own task (as nm-gym experiment does).
            study = "study_task" in row and calibration_probes and task_set == held_out_sets(env_id)[1]
            rows.append(
                {
                    "seed": int(row["seed"]),
                    "agent": str(row["agent"]),
                    "task_set": task_set,
                    "score": report["score"],
                    "mean_distance_m": report["mean_distance_m"],
                    "under_cap": report["under_cap"],
                    "n_tasks": report["n_tasks"],
                    **({"calibration_probe_episodes": report["calibration_probe_episodes"]} if calibration_probes else {}),
                    **({"study_task": study_task_run(agent_dir, env_id, calibration_probes, biases)} if study else {}),
                    "tasks": report["tasks"],
                }
            )
            bar.update(1)
    command = f"nm-gym transfer --set {set_name} --env {env_id}" + ("" if task_set is None else f" --task-set {task_set}")
    if calibration_probes:
        command += f" --calibrate {calibration_probes}"
        how = f"its gain trimmed to each task of {task_set} by at most {calibration_probes} probe episodes of itself there"
        if len(biases) > 1:
            command += f" --calibrate-exponents {','.join(format(b, 'g') for b in biases)}"
            how += (
                f" at each of the base's exponent offsets {', '.join(format(b, 'g') for b in biases)} "
                f"(at most {calibration_probes * len(biases)} probes a task), the furthest run that kept every limit taken"
            )
        protocol = (
            f"each seed's shipped agent (chosen on {held_out_sets(env_id)[0]} as shipped), {how} "
            "(as the scripted rules are calibrated), then that task's episode (nothing chosen, nothing trained)"
        )
    elif task_set is None:
        protocol = "each seed's shipped agent, unchanged, on the benchmark's deterministic episode (nothing chosen, nothing trained)"
    else:
        protocol = f"each seed's shipped agent (chosen on {held_out_sets(env_id)[0]} as shipped), unchanged, on every task of {task_set} (nothing chosen, nothing trained)"
    return {
        "format": TRANSFER_FORMAT,
        "kind": TRANSFER_KIND,
        "env_id": env_id,
        "trained_on": source["env_id"],
        "set": set_name,
        "algo": source["algo"],
        "command": command,
        "task_set": task_set,
        "calibration_probes": calibration_probes,
        **({"calibration_exponent_biases": list(biases)} if len(biases) > 1 else {}),
        "protocol": protocol,
        "rows": rows,
        "statistics": statistics(rows, env_id, reps),
    }


def _shipped_document(path: Path, env_id: str, calibrated: bool) -> dict[str, Any]:
    """A shipped transfer (``calibrated``: calibrated) document of ``env_id``, checked.

    Raises:
        NmGymError: a malformed file, naming it.
    """
    doc = read_json_file(path, "calibrated results" if calibrated else "transfer results")
    if (
        not isinstance(doc, dict)
        or doc.get("kind") != TRANSFER_KIND
        or doc.get("env_id") != env_id
        or bool(doc.get("calibration_probes")) != calibrated
        or "statistics" not in doc
    ):
        command = "nm-gym transfer --calibrate" if calibrated else "nm-gym transfer"
        raise NmGymError(f"{str(path)!r} is not {command}'s results on {env_id}")
    return doc


def shipped_transfers(env_id: str, agents_dir: Path = AGENTS_DIR) -> dict[str, dict[str, Any]]:
    """``{set name: its transfer document}`` of the shipped sets run on ``env_id``.

    Raises:
        NmGymError: a malformed transfer file, naming it.
    """
    out = {}
    for name in sorted(shipped_sets(agents_dir)):
        path = transfer_file(name, env_id, agents_dir)  # to another benchmark's one task (a family's other sets: not its table's)
        if path.is_file():
            out[name] = _shipped_document(path, env_id, calibrated=False)
    return out


def shipped_calibrations(env_id: str, agents_dir: Path = AGENTS_DIR) -> dict[str, dict[str, Any]]:
    """``{set name: its calibrated run}`` of the shipped sets of a task family ``env_id`` on its reported tasks (``nm-gym transfer --calibrate``).

    Raises:
        NmGymError: a malformed file, naming it.
    """
    if env_id not in FAMILY_IDS:
        return {}
    out = {}
    for name, source in sorted(shipped_sets(agents_dir).items()):
        path = transfer_file(name, env_id, agents_dir, calibrated=True)
        if source["env_id"] == env_id and path.is_file():
            out[name] = _shipped_document(path, env_id, calibrated=True)
    return out


def format_summary(doc: dict[str, Any]) -> str:
    """One line per seed and the statistics."""
    probes = doc.get("calibration_probes", 0)
    how = f"calibrated to each task (at most {calibration_probe_budget(doc)})" if probes else "unchanged"
    lines = [f"{doc['set']} ({doc['algo']}, trained on {doc['trained_on']}) on {doc['env_id']}{'' if doc['task_set'] is None else ' ' + doc['task_set']}, {how}:"]
    for r in doc["rows"]:
        line = f"  seed {r['seed']}: score {r['score']:.3f}, {r['under_cap']}/{r['n_tasks']} under the cap, distance {r['mean_distance_m']:.3f} m"
        use = cap_use(r)
        if use is not None:
            line += f", median peak torque / cap {use:.3f}"
        if "calibration_probe_episodes" in r:
            line += f", {r['calibration_probe_episodes']} probe episodes"
        chosen = [t["exponent_bias"] for t in r.get("tasks", []) if t.get("exponent_bias") is not None]
        if chosen:
            counts = ", ".join(f"{b:g}: {chosen.count(b)}" for b in doc.get("calibration_exponent_biases", sorted(set(chosen))))
            line += f", exponent offsets chosen (tasks) {counts}"
        lines.append(line)
    study = [r.get("study_task") for r in doc["rows"]]
    if study and all(run is not None for run in study):
        lines.append(
            "  on the study's own task: "
            + ", ".join(f"seed {r['seed']} {run['distance_m']:.3f} m ({run['end']})" for r, run in zip(doc["rows"], study))
        )
    s = doc["statistics"]
    for key in ("score", "mean_distance_m", "under_cap_share", "vs_strongest", "vs_nm3"):
        stat = s.get(key)
        if isinstance(stat, dict):
            kind = "iqm" if "iqm" in stat else "mean"
            lines.append(f"{key}: {kind.upper()} {stat[kind]:.3f} [{stat['ci'][0]:.3f}, {stat['ci'][1]:.3f}]")
    medians = s.get("seed_medians")
    if medians:
        lines.append(format_seed_medians(medians))
    return "\n".join(lines)


def calibration_probe_budget(doc: dict[str, Any]) -> str:
    """How a calibrated document's probes were spent: ``N probe episodes`` or ``N probe episodes at each of the base's exponent offsets b1, b2, ...``."""
    text = f"{doc.get('calibration_probes', 0)} probe episodes"
    biases = doc.get("calibration_exponent_biases")
    if not biases:
        return text
    return f"{text} at each of the base's exponent offsets {', '.join(format(b, 'g') for b in biases)}"


def exponent_list(text: str) -> tuple[float, ...]:
    """An argparse ``type`` for ``--calibrate-exponents``: comma-separated finite numbers, else argparse's error naming the value."""
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--calibrate-exponents must be comma-separated numbers, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"--calibrate-exponents must be finite numbers, got {text!r}")
    return values


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym transfer``: run a shipped set on another benchmark, print and write the results; 2 on bad input."""
    parser = argparse.ArgumentParser(prog="nm-gym transfer", description=__doc__.splitlines()[0])
    parser.add_argument("--set", required=True, help="a shipped agent set (train/agents/NAME)")
    parser.add_argument("--env", required=True, choices=BENCHMARK_IDS, help="the benchmark to run it on")
    parser.add_argument("--task-set", default=None, help="a family set's other reported task set (the workspace's workspace_hidden)")
    parser.add_argument(
        "--calibrate",
        type=int_argument("--calibrate", 0, MAX_CALIBRATION_PROBES),
        default=0,
        help=f"trim each seed's gain to each task by at most this many probe episodes of the agent there (1-{MAX_CALIBRATION_PROBES}; on a family's own id, its reported set unless --task-set; 0: unchanged)",
    )
    parser.add_argument(
        "--calibrate-exponents",
        type=exponent_list,
        default=(0.0,),
        help="with --calibrate N: the base's exponent offsets b to calibrate at, comma-separated (e.g. 0,0.25,0.5): N probes at each, the furthest run that kept every limit taken (default 0)",
    )
    parser.add_argument("--out", default="", help="the results file (default train/agents/NAME/transfer_<ID>[_<TASK SET>].json; calibrated: calibrated_<ID>_<TASK SET>.json)")
    parser.add_argument("--reps", type=int_argument("--reps", 100, 1_000_000), default=DEFAULT_REPS, help="rliable's bootstrap replications")
    parser.add_argument("--force", action="store_true", help="replace an existing results file whose results differ")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    try:
        out = Path(args.out) if args.out else transfer_file(args.set, args.env, task_set=args.task_set, calibrated=bool(args.calibrate))
        check_output_file("--out", str(out))
        doc = transfer(
            args.set,
            args.env,
            args.reps,
            task_set=args.task_set,
            calibration_probes=args.calibrate,
            exponent_biases=args.calibrate_exponents,
            progress=not args.no_progress,
        )
        if out.exists() and not results_unchanged(out, doc, RESULTS_DIGITS):
            refuse_existing("--out", out, args.force)
    except NmGymError as exc:
        parser.error(str(exc))
    write_results(out, doc, RESULTS_DIGITS)
    print(format_summary(doc))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
