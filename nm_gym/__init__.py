"""nm_gym: natural-motion path tracking on a PA-10 arm, as a Gymnasium benchmark.

``import nm_gym`` registers ``nm_gym/PA10CircleTracking-v0``.
"""

from gymnasium.envs.registration import register, registry

__version__ = "0.1.0"

ENV_ID = "nm_gym/PA10CircleTracking-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="nm_gym.envs.circle_tracking:PA10CircleTrackingEnv")

__all__ = ["ENV_ID", "__version__"]
