"""nm_gym: natural-motion path tracking on a PA-10 arm, as a Gymnasium benchmark.

``import nm_gym`` registers ``nm_gym/PA10CircleTracking-v0`` and
``nm_gym/PA10PathTracking-v0`` (a new task every episode, :mod:`nm_gym.tasks`). The core install
(``pip install nm-gym``) is the environment alone; ``nm_gym.baselines``,
``nm_gym.train`` and ``nm_gym.benchmark`` need the extras of the same names
(:data:`EXTRAS`), and say so on import when one is missing.
"""

from __future__ import annotations

import importlib.util

from gymnasium.envs.registration import register, registry

from nm_gym.errors import NmGymError

__version__ = "0.1.0"

ENV_ID = "nm_gym/PA10CircleTracking-v0"

# A new task (path, distance to P, start, timing, torque cap) every episode: nm_gym.tasks.
PATH_TRACKING_ENV_ID = "nm_gym/PA10PathTracking-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="nm_gym.envs.circle_tracking:PA10CircleTrackingEnv")
if PATH_TRACKING_ENV_ID not in registry:
    register(id=PATH_TRACKING_ENV_ID, entry_point="nm_gym.envs.path_tracking:PA10PathTrackingEnv")

# extra -> the top-level modules it provides (the distributions are listed under
# [project.optional-dependencies] in pyproject.toml; a test holds the two together).
EXTRAS: dict[str, tuple[str, ...]] = {
    "baselines": ("toppra", "matplotlib"),
    "train": ("stable_baselines3", "sb3_contrib", "torch", "tensorboard", "yaml", "tqdm", "rich", "toppra", "matplotlib"),
    "bench": ("imageio",),
    "sweeps": ("ray",),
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


__all__ = ["ENV_ID", "EXTRAS", "PATH_TRACKING_ENV_ID", "MissingExtraError", "__version__", "missing_modules", "require_extra"]
