"""nm_gym: natural-motion path tracking on a PA-10 arm, as a Gymnasium benchmark.

``import nm_gym`` registers the suite (:mod:`nm_gym.benchmarks`): the configurable env
``nm_gym/PA10CircleTracking-v1`` and the two benchmarks ``nm_gym/PA10MatchedTorque-v1``
(the study's circle under CS-1's peak torque) and ``nm_gym/PA10PathFamily-v1`` (a new
task every episode, :mod:`nm_gym.tasks`). The core install (``pip install nm-gym``) is the
environment, its scripted policies (:mod:`nm_gym.policies`) and the score
(:mod:`nm_gym.score`); ``nm_gym.baselines``, ``nm_gym.train`` and ``nm_gym.benchmark``
need the extras of the same names (:data:`EXTRAS`), and say so on import when one is missing.
"""

from __future__ import annotations

import importlib.util

from gymnasium.envs.registration import register, registry

from nm_gym.benchmarks import (
    BENCHMARK_IDS,
    CONFIGURABLE_ENV_ID,
    MATCHED_TORQUE_ID,
    PATH_FAMILY_ID,
    WORKSPACE_ID,
    registrations,
)
from nm_gym.errors import NmGymError

__version__ = "1.0.0"

# The configurable env's id (the study's circle by default).
ENV_ID = CONFIGURABLE_ENV_ID

for _registration in registrations():
    if _registration["id"] not in registry:
        register(**_registration)

# extra -> the top-level modules it provides (the distributions are listed under
# [project.optional-dependencies] in pyproject.toml; a test holds the two together).
EXTRAS: dict[str, tuple[str, ...]] = {
    "baselines": ("toppra", "matplotlib"),
    "train": ("stable_baselines3", "sb3_contrib", "torch", "tensorboard", "tqdm", "rich", "rliable", "pandas", "toppra", "matplotlib"),
    "bench": ("imageio",),
    "fast": ("numba",),
}


class MissingExtraError(ModuleNotFoundError):
    """A part of nm_gym was imported without the optional dependencies (extra) it needs."""


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` (a key of :data:`EXTRAS`) that cannot be imported here.

    Looks the modules up without importing them, so the check costs no import time.
    """
    if extra not in EXTRAS:
        raise NmGymError(f"extra must be one of {sorted(EXTRAS)}, got {extra!r}")
    missing = []
    for name in EXTRAS[extra]:
        try:
            found = importlib.util.find_spec(name) is not None
        except (ImportError, ValueError):  # ValueError: a module in sys.modules without __spec__
            found = False
        if not found:
            missing.append(name)
    return missing


def require_extra(extra: str, package: str) -> None:
    """Raise :class:`MissingExtraError` if a module of ``extra`` is missing.

    Args:
        extra: the extra ``package`` needs, a key of :data:`EXTRAS`.
        package: the importing package's name, for the message (e.g. ``"nm_gym.baselines"``).
    """
    missing = missing_modules(extra)
    if missing:
        raise MissingExtraError(
            f"{package} needs the {extra!r} extra: pip install 'nm-gym[{extra}]' (missing: {', '.join(missing)})",
            name=missing[0],
        )


__all__ = [
    "BENCHMARK_IDS",
    "ENV_ID",
    "EXTRAS",
    "MATCHED_TORQUE_ID",
    "PATH_FAMILY_ID",
    "WORKSPACE_ID",
    "MissingExtraError",
    "__version__",
    "missing_modules",
    "require_extra",
]
