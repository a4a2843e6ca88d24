"""A results file's statistics restated against the shipped references: ``nm-gym restate FILE [FILE ...]``.

Examples::

    nm-gym restate train/agents/workspace/results.json            # after nm-gym references added a rule
    nm-gym restate --check train/agents/*/results.json            # exit 1 if a file's statistics are stale

The statistics of ``nm-gym experiment``'s results and of ``nm-gym transfer``'s documents
(:func:`nm_gym.train.experiment.statistics`) compare each task's learned run with the scripted
rules of the shipped references (:mod:`nm_gym.references`): NM-3, the strongest candidate rule
of each task, each candidate on its own. When ``nm-gym references --reuse`` adds a rule, the
runs stand but those comparisons move; this recomputes a file's ``statistics`` from its own
``rows`` (no episode runs, nothing chosen again: the checkpoints, the default seed and every
run are the file's) and writes the file back if they changed, at the results' digits.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nm_gym.benchmarks import BENCHMARK_IDS
from nm_gym.errors import NmGymError, int_argument
from nm_gym.outputs import results_unchanged, write_results
from nm_gym.train import experiment, transfer
from nm_gym.train.config import read_json_file
from nm_gym.train.experiment import DEFAULT_REPS, RESULTS_DIGITS, statistics

# The documents whose statistics this restates: their kind, and the summary each command prints.
KINDS = {"nm-gym experiment": experiment.format_summary, transfer.TRANSFER_KIND: transfer.format_summary}


def restated(doc: Any, where: str, reps: int) -> dict[str, Any]:
    """``doc`` with its statistics recomputed from its rows against the shipped references.

    Raises:
        NmGymError: ``doc`` is not an experiment's results or a transfer's document (naming ``where``).
    """
    if (
        not isinstance(doc, dict)
        or doc.get("kind") not in KINDS
        or doc.get("env_id") not in BENCHMARK_IDS
        or not isinstance(doc.get("rows"), list)
        or not doc["rows"]
    ):
        raise NmGymError(f"{where} is not the results of nm-gym experiment or nm-gym transfer (a kind, a benchmark id and rows)")
    return {**doc, "statistics": statistics(doc["rows"], doc["env_id"], reps)}


def main(argv: Sequence[str] | None = None) -> int:
    """``nm-gym restate``: 0 when every file is (or now is) restated, 1 with ``--check`` when one is stale, 2 on a bad file."""
    parser = argparse.ArgumentParser(
        prog="nm-gym restate", description="Recompute results files' statistics from their rows against the shipped references."
    )
    parser.add_argument("files", nargs="+", type=Path, help="results.json of nm-gym experiment, or a transfer's document")
    parser.add_argument("--reps", type=int_argument("--reps", 100, 1_000_000), default=DEFAULT_REPS, help="rliable's bootstrap replications (the files' own: 50000 unless they were written with another --reps)")
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 if a file's statistics would change")
    args = parser.parse_args(argv)
    docs = []
    for path in args.files:  # every file read and restated before any is written
        try:
            doc = read_json_file(path, "results")
            docs.append((path, doc, restated(doc, str(path), args.reps)))
        except NmGymError as exc:
            parser.error(str(exc))
    stale = []
    for path, doc, new in docs:
        if args.check:
            changed = not results_unchanged(path, new, RESULTS_DIGITS)  # as the file stores them
        else:
            changed = write_results(path, new, RESULTS_DIGITS)
        if changed:
            stale.append(str(path))
        print(f"{path}: {('stale' if args.check else 'restated') if changed else 'unchanged'}")
        if not args.check:
            print(KINDS[doc["kind"]](new))
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
