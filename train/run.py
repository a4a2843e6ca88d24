"""Train either algorithm: ``python -m train.run --algo ppo|sac [--field value ...]``.

``--resume CHECKPOINT.zip`` without ``--algo`` takes the algorithm from the
checkpoint's ``config.json``.
"""

from train.core import main

if __name__ == "__main__":
    main(None)
