"""Speed of the vector env against the single env: ``python -m nm_gym.vector.bench``.

:func:`steps_per_second` builds the single env (``PA10CircleTrackingEnv``, no ``gym.make``
wrappers) and one vector env per batch size in one process, then runs them in interleaved
rounds (every configuration once per round, so a slow spell of a shared machine hits them
alike) and reports the median over rounds. Every configuration sees the same smooth random
actions (a per-sub-env random walk in [-1, 1], the boundary sample active every step) and
autoresets its episodes, so the measured steps include resets at their natural rate.

"Per core": rates are steps per second of this process's own CPU time
(``time.process_time``, all its threads), so they count the work done on one core and stay
steady on a machine whose other cores, or whose turns on this core, go to other jobs.

:func:`resident_memory_mb` measures a fresh interpreter holding one batch (its peak
resident set size, ``VmHWM``), next to the same interpreter with the imports alone.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.vector.env import PA10CircleTrackingVectorEnv

DEFAULT_BATCH_SIZES: tuple[int, ...] = (1, 8, 64, 256)
# Steps of the pre-drawn action stream (reused cyclically).
_ACTION_STEPS = 512
# The random walk's step in the normalised action (about 0.05 rad/s of command per step at the defaults).
_ACTION_WALK = 0.025


@dataclass(frozen=True)
class SpeedRow:
    """One configuration's measured speed (medians over the rounds).

    Attributes:
        num_envs: sub-envs per step (0 for the single env).
        accelerator: the vector env's accelerator (``"numpy"`` or ``"numba"``; ``""`` for the single env).
        batch_steps_per_s: ``step`` calls per second.
        sub_env_steps_per_s: sub-env steps per second (``num_envs`` times the above; the single env's own steps).
        us_per_sub_env_step: microseconds per sub-env step.
        speedup: sub-env steps per second over the single env's steps per second.
    """

    num_envs: int
    accelerator: str
    batch_steps_per_s: float
    sub_env_steps_per_s: float
    us_per_sub_env_step: float
    speedup: float


def smooth_actions(num_envs: int, steps: int = _ACTION_STEPS, seed: int = 0) -> NDArray[np.float32]:
    """(steps, num_envs, 1) actions: independent random walks in [-1, 1] starting at -0.8 (float32)."""
    rng = np.random.default_rng(seed)
    walk = -0.8 + np.cumsum(rng.normal(0.0, _ACTION_WALK, size=(steps, num_envs, 1)), axis=0)
    return np.clip(walk, -1.0, 1.0).astype(np.float32)


def _pin_to_one_core() -> None:
    """Run this process on one CPU (Linux): "per core" figures on a machine with others' jobs on it."""
    if hasattr(os, "sched_setaffinity") and hasattr(os, "sched_getaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def _time_single(env: PA10CircleTrackingEnv, actions: NDArray[np.float32], seconds: float, cursor: list[int]) -> float:
    """Steps per CPU second of the single env over ``seconds`` of CPU time (continuing its episode; autoresets)."""
    k, count = cursor[0], 0
    start = time.process_time()
    while True:
        for _ in range(50):
            _, _, terminated, truncated, _ = env.step(actions[k % len(actions), 0])
            k += 1
            if terminated or truncated:
                env.reset()
        count += 50
        elapsed = time.process_time() - start
        if elapsed >= seconds:
            cursor[0] = k
            return count / elapsed


def _time_vector(
    env: PA10CircleTrackingVectorEnv, actions: NDArray[np.float32], seconds: float, cursor: list[int]
) -> float:
    """``step`` calls per CPU second of the vector env over ``seconds`` of CPU time (it autoresets by itself)."""
    k, count = cursor[0], 0
    start = time.process_time()
    while True:
        for _ in range(5):
            env.step(actions[k % len(actions)])
            k += 1
        count += 5
        elapsed = time.process_time() - start
        if elapsed >= seconds:
            cursor[0] = k
            return count / elapsed


def steps_per_second(
    batch_sizes: Sequence[int] = DEFAULT_BATCH_SIZES,
    *,
    accelerators: Sequence[str] = ("numpy",),
    rounds: int = 5,
    seconds_per_round: float = 1.0,
    env_kwargs: dict[str, Any] | None = None,
    pin: bool = False,
) -> list[SpeedRow]:
    """The single env's and the vector env's speed, measured in interleaved rounds (module docstring).

    Args:
        batch_sizes: the vector env's ``num_envs`` to measure.
        accelerators: the vector env's accelerators to measure (``"numba"`` needs numba).
        rounds: rounds; each configuration runs once per round, the median is reported.
        seconds_per_round: CPU time of each configuration in each round (Seconds).
        env_kwargs: the env's keyword arguments (the defaults: the study's task).
        pin: pin the process to one CPU first (where the OS allows it; CPU time is per core anyway).

    Returns:
        The single env's row (``num_envs`` 0) then one row per accelerator and batch size.
    """
    if rounds < 1 or not seconds_per_round > 0.0:
        raise NmGymError(f"rounds must be >= 1 and seconds_per_round > 0, got {rounds!r}, {seconds_per_round!r}")
    if pin:
        _pin_to_one_core()
    params = EnvParams.from_kwargs(env_kwargs or {})
    single = PA10CircleTrackingEnv.from_params(params)
    single.reset(seed=0)
    configs = [(a, n) for a in accelerators for n in batch_sizes]
    vectors = {c: PA10CircleTrackingVectorEnv.from_params(c[1], params, accelerator=c[0]) for c in configs}
    for env in vectors.values():
        env.reset(seed=0)
    actions = {n: smooth_actions(n) for n in (1, *batch_sizes)}
    single_cursor = [0]
    cursors = {c: [0] for c in configs}
    single_rates: list[float] = []
    rates: dict[tuple[str, int], list[float]] = {c: [] for c in configs}
    _time_single(single, actions[1], 0.1 * seconds_per_round, single_cursor)  # warm-up (and numba's compile)
    for c, env in vectors.items():
        _time_vector(env, actions[c[1]], 0.1 * seconds_per_round, cursors[c])
    for _ in range(rounds):
        single_rates.append(_time_single(single, actions[1], seconds_per_round, single_cursor))
        for c, env in vectors.items():
            rates[c].append(_time_vector(env, actions[c[1]], seconds_per_round, cursors[c]))
    single_rate = statistics.median(single_rates)
    rows = [SpeedRow(0, "", single_rate, single_rate, 1e6 / single_rate, 1.0)]
    for accelerator, n in configs:
        batch_rate = statistics.median(rates[accelerator, n])
        rows.append(
            SpeedRow(n, accelerator, batch_rate, n * batch_rate, 1e6 / (n * batch_rate), n * batch_rate / single_rate)
        )
    return rows


_MEMORY_PROBE = """
import resource, sys, numpy as np
from nm_gym.params import EnvParams
from nm_gym.vector.env import PA10CircleTrackingVectorEnv
from nm_gym.vector.bench import smooth_actions
n, accelerator = int(sys.argv[1]), sys.argv[2]
if n > 0:
    env = PA10CircleTrackingVectorEnv.from_params(n, EnvParams(), accelerator=accelerator)
    env.reset(seed=0)
    actions = smooth_actions(n, 64)
    for k in range(200):
        env.step(actions[k % 64])
try:  # VmHWM: this process's peak since its exec (ru_maxrss would carry the parent's peak across fork + exec)
    with open("/proc/self/status") as f:
        print(next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024.0)
except OSError:
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
"""


def resident_memory_mb(num_envs: int, accelerator: str = "numpy") -> tuple[float, float]:
    """``(peak resident MB of a fresh interpreter holding a num_envs batch after 200 steps, the same with the imports only)``."""

    def probe(n: int) -> float:
        out = subprocess.run(
            [sys.executable, "-c", _MEMORY_PROBE, str(n), accelerator], capture_output=True, text=True, check=True
        )
        return float(out.stdout.strip().splitlines()[-1])

    return probe(num_envs), probe(0)


def format_table(rows: Sequence[SpeedRow]) -> str:
    """The rows as a Markdown table."""
    lines = [
        "| configuration | step calls/s | sub-env steps/s | us per sub-env step | x single env |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        name = "single env" if r.num_envs == 0 else f"vector ({r.accelerator}), N = {r.num_envs}"
        lines.append(
            f"| {name} | {r.batch_steps_per_s:,.0f} | {r.sub_env_steps_per_s:,.0f} | {r.us_per_sub_env_step:.1f} | {r.speedup:.1f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--sizes", type=int, nargs="+", default=list(DEFAULT_BATCH_SIZES), help="batch sizes to measure"
    )
    parser.add_argument("--accelerators", nargs="+", default=["numpy"], help='"numpy" and/or "numba" (needs numba)')
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (the median is reported)")
    parser.add_argument("--seconds", type=float, default=1.0, help="CPU seconds per configuration per round")
    parser.add_argument("--memory", type=int, default=256, help="batch size whose resident memory to measure (0: skip)")
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    rows = steps_per_second(
        args.sizes, accelerators=args.accelerators, rounds=args.rounds, seconds_per_round=args.seconds
    )
    print(format_table(rows))
    out: dict[str, Any] = {"rows": [asdict(r) for r in rows]}
    if args.memory > 0:
        out["memory_mb"] = {}
        for accelerator in args.accelerators:
            batch_mb, base_mb = resident_memory_mb(args.memory, accelerator)
            print(
                f"\nresident memory ({accelerator}), N = {args.memory}: {batch_mb:.0f} MB peak (imports alone: {base_mb:.0f} MB)"
            )
            out["memory_mb"][accelerator] = {
                "num_envs": args.memory,
                "peak_rss_mb": batch_mb,
                "imports_only_mb": base_mb,
            }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
