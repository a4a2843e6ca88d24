"""Gymnasium environments of nm_gym."""

from nm_gym.envs.circle_tracking import OBSERVATION_FIELDS, PA10CircleTrackingEnv

__all__ = ["OBSERVATION_FIELDS", "PA10CircleTrackingEnv"]
