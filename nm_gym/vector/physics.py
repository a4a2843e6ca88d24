"""The physics modes as a vector env: single envs stepped one after another behind the native vector env's interface.

The native vector env (:class:`~nm_gym.vector.PA10CircleTrackingVectorEnv`) batches the
kinematic tracking loop in array arithmetic; a physics mode's step is MuJoCo's simulation of
each arm (:mod:`nm_gym.physics`), which does not batch that way. :class:`PhysicsVectorEnv`
steps ``num_envs`` single envs in turn (Gymnasium's ``SyncVectorEnv``, next-step autoreset,
``reset(options={"reset_mask": ...})``) and states what the training pipeline reads of a
native vector env: the sub-envs' settings (``params``) and their caps
(``joint_torque_limits_nm``, one column per sub-env). So a learner batches its own work (the
policy, the features, the cost) over the rows while the arms are simulated one by one:
:func:`make_matched_torque_servo_vector_env` is ``nm_gym/PA10MatchedTorqueServo-v1``'s
``vector_entry_point``.
"""

from __future__ import annotations

import math
from typing import Any, cast

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from nm_gym.benchmarks import SERVO_DOCUMENT, matched_torque_params
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams


class PhysicsVectorEnv(gym.vector.SyncVectorEnv):
    """``num_envs`` copies of a single env with these settings, stepped in turn (Gymnasium's ``SyncVectorEnv``).

    Args:
        num_envs: the sub-envs, 1 or more.
        params: every sub-env's settings (any ``dynamics``; meant for the physics modes).

    Raises:
        NmGymError: ``num_envs`` is not a positive integer, or Gymnasium is older than 1.1
            (its ``SyncVectorEnv`` has no ``reset_mask``).
    """

    def __init__(self, num_envs: int, params: EnvParams) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise NmGymError(f"num_envs must be a positive integer, got {num_envs!r}")
        if not hasattr(gym.vector, "AutoresetMode"):
            raise NmGymError(f"the physics vector env needs Gymnasium >= 1.1 (reset_mask), got {gym.__version__}")
        super().__init__([lambda: PA10CircleTrackingEnv.from_params(params) for _ in range(num_envs)])
        self.params = params

    @property
    def joint_torque_limits_nm(self) -> NDArray[np.float64]:
        """The sub-envs' torque caps (6, num_envs) (N m; ``inf`` where a sub-env has none), as the native vector env states them."""
        columns = []
        for env in self.envs:
            limits = cast(PA10CircleTrackingEnv, env.unwrapped).params.joint_torque_limits_nm
            columns.append(np.full(6, math.inf) if limits is None else np.asarray(limits, dtype=np.float64))
        return np.column_stack(columns)


def make_matched_torque_servo_vector_env(num_envs: int = 1, **kwargs: Any) -> PhysicsVectorEnv:
    """The ``vector_entry_point`` of ``nm_gym/PA10MatchedTorqueServo-v1``: ``num_envs`` of its single env, stepped in turn.

    ``accelerator`` (the native vector env's option) is accepted and ignored: the arms are
    simulated by MuJoCo one by one.
    """
    kwargs.pop("accelerator", None)
    return PhysicsVectorEnv(num_envs, matched_torque_params(document=SERVO_DOCUMENT, **kwargs))
