"""Train PPO: ``python -m train.ppo [--field value ...] [--resume CHECKPOINT.zip]``.

Options are the fields of :class:`train.config.PPOConfig` (``--help`` lists them).
"""

from train.core import main

if __name__ == "__main__":
    main("ppo")
