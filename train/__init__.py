"""RL training on ``nm_gym/PA10CircleTracking-v0`` (Stable-Baselines3 PPO and SAC, sb3-contrib ARS).

Entry points: ``python -m nm_gym.train.ppo``, ``python -m nm_gym.train.sac``, ``python -m nm_gym.train.ars``, ``python -m nm_gym.train.run
--algo ppo|sac|ars`` (training; the defaults are the seed protocols' recipes, the shipped
ARS agents' with ``--feasible-steps 3 --total-timesteps 1600000``),
``python -m nm_gym.train.evaluate`` (an agent against the scripted references and the
time-optimal ceiling), ``python -m nm_gym.train.ship``, ``python -m nm_gym.train.plots``
and ``python -m nm_gym.train.zoo``. See ``train/README.md``.
"""

import nm_gym

nm_gym.require_extra("train", __name__)
