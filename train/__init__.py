"""RL training on ``nm_gym/PA10CircleTracking-v0`` (Stable-Baselines3 PPO and SAC).

Entry points: ``python -m train.ppo``, ``python -m train.sac``, ``python -m train.run
--algo ppo|sac`` (training), ``python -m train.evaluate`` (the shipped agent against
the scripted references). See ``train/README.md``.
"""
