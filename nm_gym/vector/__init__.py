"""A native batched ``gymnasium.vector.VectorEnv`` of the PA-10 tracking env, in numpy array form.

* :class:`PA10CircleTrackingVectorEnv` (:mod:`nm_gym.vector.env`): ``num_envs`` sub-envs of
  :class:`~nm_gym.envs.circle_tracking.PA10CircleTrackingEnv` stepped in one call, each the
  single env's equal; :func:`make_vector_env` is its Gymnasium ``vector_entry_point``;
  :func:`sub_env_info` gives one sub-env's info as the single env returns it.
* :class:`BatchTracker` (:mod:`nm_gym.vector.tracker`): the tracking loop for a batch whose
  paths, starts and limits differ per sub-env (:class:`BatchPaths`).
* :class:`BatchKinematics` (:mod:`nm_gym.vector.kinematics`): forward kinematics, Jacobians,
  ``Jdot qdot`` and inverse dynamics of the env's MuJoCo model for a batch of poses.
* :mod:`nm_gym.vector.bench`: the speed against the single env (``python -m nm_gym.vector.bench``).
"""

from nm_gym.vector.env import PA10CircleTrackingVectorEnv, SubEnvTask, make_vector_env, sub_env_info
from nm_gym.vector.kinematics import BatchKinematics
from nm_gym.vector.paths import BatchPaths
from nm_gym.vector.tracker import BatchTracker

__all__ = [
    "BatchKinematics",
    "BatchPaths",
    "BatchTracker",
    "PA10CircleTrackingVectorEnv",
    "SubEnvTask",
    "make_vector_env",
    "sub_env_info",
]
