"""Train ARS (sb3-contrib): ``python -m nm_gym.train.ars [--field value ...] [--resume CHECKPOINT.zip]``.

Options are the fields of :class:`nm_gym.train.config.ARSConfig` (``--help`` lists them).
"""

from nm_gym.train.core import run_cli


def main(argv: list[str] | None = None) -> int:
    """Command-line entry (``argv``: the options; ``None``: ``sys.argv[1:]``)."""
    return run_cli("ars", argv)


if __name__ == "__main__":
    raise SystemExit(main())
