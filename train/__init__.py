"""Learned speed profiles on the benchmark ids (``pip install 'nm-gym[train]'``).

* ``nm-gym train --algo ppo|sac|ars [--option value ...]`` (:mod:`nm_gym.train.core`):
  the one way to start training; the options are the fields of
  :mod:`nm_gym.train.config`, the defaults the shipped recipes.
* ``nm-gym experiment`` (:mod:`nm_gym.train.experiment`): N seeds of one config by the
  benchmark's protocol, rliable's statistics, ``--ship NAME``.
* ``nm-gym leaderboard`` (:mod:`nm_gym.train.leaderboard`) and ``nm-gym sensitivity``
  (:mod:`nm_gym.train.sensitivity`).
* :func:`nm_gym.train.agent.load_agent`: a shipped or trained agent as a policy on the
  benchmark's raw observation (what ``nm-gym score --agent`` runs).

See ``train/README.md``.
"""

import nm_gym

nm_gym.require_extra("train", __name__)
