"""Timing workloads in CPU time per core: what ``nm-gym bench`` (:mod:`nm_gym.benchmark`) and
:mod:`nm_gym.physics_study`'s speed check time.

A *workload* is a callable doing one unit of work (an env step, a vector env's step, a
training update) and returning the sub-env steps it took. :func:`median_rates` times several
in interleaved rounds, so that a change of the machine's load falls on all of them alike.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

# One unit of a configuration's work (a step call, a training step); returns the sub-env steps it took.
Workload = Callable[[], int]

# The random walk of our envs' actions: its step in the normalised action, and its start.
ACTION_WALK = 0.025
ACTION_START = -0.8
ACTION_STEPS = 512  # pre-drawn steps, reused cyclically


def smooth_actions(num_envs: int, steps: int = ACTION_STEPS, seed: int = 0) -> NDArray[np.float32]:
    """(steps, num_envs, 1) actions: independent random walks in [-1, 1] from -0.8 (float32)."""
    rng = np.random.default_rng(seed)
    walk = ACTION_START + np.cumsum(rng.normal(0.0, ACTION_WALK, size=(steps, num_envs, 1)), axis=0)
    return np.clip(walk, -1.0, 1.0).astype(np.float32)


def single_env_workload(env: gym.Env, actions: NDArray[Any]) -> Workload:
    """One step of a single env per call, from a cycle of pre-drawn ``actions`` (steps, ...); resets at an episode's end."""
    env.reset(seed=0)
    k = [0]

    def step() -> int:
        _, _, terminated, truncated, _ = env.step(actions[k[0] % len(actions)])
        k[0] += 1
        if terminated or truncated:
            env.reset()
        return 1

    return step


def cpu_rate(work: Workload, steps: int) -> float:
    """Sub-env steps per CPU second over at least ``steps`` steps of ``work`` (at least one call)."""
    done = 0
    start = time.process_time()
    while done < steps:
        done += work()
    elapsed = time.process_time() - start
    return done / max(elapsed, 1e-9)


def median_rates(
    works: Mapping[str, Workload], *, steps: int, rounds: int, progress: Callable[[str], None] | None = None
) -> dict[str, float]:
    """Each workload's median :func:`cpu_rate` over ``rounds`` interleaved rounds of ``steps`` steps (warm them up first)."""
    rates: dict[str, list[float]] = {name: [] for name in works}
    for r in range(rounds):
        for name, work in works.items():
            rates[name].append(cpu_rate(work, steps))
        if progress is not None:
            progress(f"round {r + 1}/{rounds} done")
    return {name: statistics.median(values) for name, values in rates.items()}
