"""A native batched ``gymnasium.vector.VectorEnv`` of the PA-10 tracking envs, in numpy array form.

* :class:`PA10CircleTrackingVectorEnv` (:mod:`nm_gym.vector.env`): ``num_envs`` sub-envs of
  :class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv` stepped in one call, each the
  single env's equal; :func:`make_vector_env` is its Gymnasium ``vector_entry_point``
  (``nm_gym/PA10CircleTracking-v1``), :func:`make_matched_torque_vector_env` that of
  ``nm_gym/PA10MatchedTorque-v1``; :func:`sub_env_info` gives one sub-env's info as the
  single env returns it.
* :class:`PA10PathFamilyVectorEnv` (:mod:`nm_gym.vector.family`): the task family
  ``nm_gym/PA10PathFamily-v1``, a new task per sub-env at each of its resets
  (:func:`make_path_family_vector_env`).
* :class:`BatchTracker` (:mod:`nm_gym.vector.tracker`): the tracking loop for a batch whose
  paths, starts and limits differ per sub-env (:class:`BatchPaths`).
* :class:`BatchKinematics` (:mod:`nm_gym.vector.kinematics`): forward kinematics, Jacobians,
  ``Jdot qdot`` and inverse dynamics of the env's MuJoCo model for a batch of poses.

``nm-gym bench`` (:mod:`nm_gym.benchmark`) measures them against the single env and
Gymnasium's Pusher-v5 and Reacher-v5.
"""

from nm_gym.vector.env import (
    PA10CircleTrackingVectorEnv,
    SubEnvTask,
    make_matched_torque_vector_env,
    make_vector_env,
    sub_env_info,
)
from nm_gym.vector.family import PA10PathFamilyVectorEnv, make_path_family_vector_env
from nm_gym.vector.kinematics import BatchKinematics
from nm_gym.vector.paths import BatchPaths
from nm_gym.vector.tracker import BatchTracker, default_accelerator

__all__ = [
    "BatchKinematics",
    "BatchPaths",
    "BatchTracker",
    "PA10CircleTrackingVectorEnv",
    "PA10PathFamilyVectorEnv",
    "SubEnvTask",
    "default_accelerator",
    "make_matched_torque_vector_env",
    "make_path_family_vector_env",
    "make_vector_env",
    "sub_env_info",
]
