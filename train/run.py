"""Train any algorithm: ``python -m nm_gym.train.run --algo ppo|sac|ars [--field value ...]``.

``--resume CHECKPOINT.zip`` without ``--algo`` takes the algorithm from the
checkpoint's ``config.json``.
"""

from nm_gym.train.core import run_cli


def main(argv: list[str] | None = None) -> int:
    """Command-line entry (``argv``: the options; ``None``: ``sys.argv[1:]``)."""
    return run_cli(None, argv)


if __name__ == "__main__":
    raise SystemExit(main())
