"""The ``nm-gym`` command: one entry point for the project's jobs.

``nm-gym <command> [options]``; ``nm-gym <command> --help`` lists a command's options.
Each command is the ``main(argv)`` of a module, which also runs as ``python -m <module>``.
A command whose extra is not installed exits with code 1 and names the extra to install.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

import nm_gym

# command -> (module, extra the module needs (None: the core install), one-line description)
COMMANDS: dict[str, tuple[str, str | None, str]] = {
    "score": ("nm_gym.evaluation", None, "score a scripted rule or a trained agent on a benchmark id"),
    "soak": ("nm_gym.soak", None, "long randomised env runs that check the env's invariants"),
    "reproduce": ("nm_gym.baselines.reproduce", "baselines", "the study's Table 1 and figures into results/"),
    "references": ("nm_gym.baselines.references", "baselines", "regenerate the benchmark tasks' reference results (package data)"),
    "evaluate": ("nm_gym.baselines.evaluate", "baselines", "one scripted speed profile (CS, NM, NM-p or a search's schedule) on any settings"),
    "search": ("nm_gym.baselines.search", "baselines", "black-box (CEM) search of a phase-modulated NM-p schedule under CS-1's torque"),
    "time-optimal": ("nm_gym.baselines.time_optimal", "baselines", "the time-optimal ceiling (toppra)"),
    "sweep": ("nm_gym.baselines.singular_sweep", "baselines", "CS, DLS, NM and the ceiling as the path nears the singularity"),
    "modes": ("nm_gym.baselines.modes", "baselines", "the matched-torque task's scripted profiles and plan run unchanged in every physics mode"),
    "nm-at-p": ("nm_gym.baselines.nm_at_p", "baselines", "natural motion at the singular point P: theory table and figure"),
    "bench": ("nm_gym.benchmark", "bench", "env and vector-env steps per second next to Pusher-v5 and Reacher-v5"),
    "train": ("nm_gym.train.core", "train", "train an agent on a benchmark id (--algo ppo|sac|ars; the defaults are the shipped recipes)"),
    "experiment": ("nm_gym.train.experiment", "train", "N seeds of one recipe on a benchmark id: train, choose on validation tasks, report, ship"),
    "leaderboard": ("nm_gym.train.leaderboard", "train", "the standing table of each benchmark id from the shipped results"),
    "sensitivity": ("nm_gym.train.sensitivity", "train", "the spread of shipped agents' and scripted rules' results under tiny start perturbations"),
    "transfer": ("nm_gym.train.transfer", "train", "a shipped agent set run unchanged on another one-task benchmark (the servo mode, say)"),
    "restate": ("nm_gym.train.restate", "train", "recompute results files' statistics from their rows against the shipped references"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: nm-gym <command> [options]   (nm-gym <command> --help: the command's options)", "", "commands:"]
    for name, (_, extra, desc) in COMMANDS.items():
        needs = f"  [needs nm-gym[{extra}]]" if extra is not None else ""
        lines.append(f"  {name:<{width}}  {desc}{needs}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``nm-gym <command> [options]``.

    Args:
        argv: the arguments after ``nm-gym`` (``None``: ``sys.argv[1:]``).

    Returns:
        The exit code: the command's, 2 for a missing or unknown command, 1 when the
        command's extra is not installed.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    if not args:
        print(_usage(), file=sys.stderr)
        return 2
    if args[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        print(f"nm-gym {nm_gym.__version__}")
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"nm-gym: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, _, _ = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except nm_gym.MissingExtraError as exc:
        print(f"nm-gym {name}: {exc}", file=sys.stderr)
        return 1
    result = module.main(rest)
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
