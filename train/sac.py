"""Train SAC: ``python -m train.sac [--field value ...] [--resume CHECKPOINT.zip]``.

Options are the fields of :class:`train.config.SACConfig` (``--help`` lists them).
"""

from train.core import main

if __name__ == "__main__":
    main("sac")
