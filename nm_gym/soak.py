"""Soak test: many short episodes with random, extreme and noisy settings; counts what went wrong.

    python -m nm_gym.soak --episodes 500 --seed 0 --out soak.json

Every episode draws its keyword arguments (most of them valid, some extreme, a few
invalid) and a policy, builds the env, and runs it to the end. The counts: episodes,
envs built, NaNs (non-finite observations, rewards or info values), observations
outside ``observation_space``, how episodes ended (a limit flag or the full duration),
construction errors by the argument their message names, reset errors, and any
exception that is not an ``NmGymError`` (a bug) by type. A sound env has zero NaNs,
zero out-of-space observations and zero unexpected exceptions.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from collections.abc import Iterable, Iterator
from typing import Any

import numpy as np

from nm_gym.envs.circle_tracking import LIMIT_FLAGS, PA10CircleTrackingEnv
from nm_gym.errors import NmGymError
from nm_gym.outputs import atomic_write_text, check_output_file, refuse_existing
from nm_gym.params import EnvParams
from nm_gym.progress import HAVE_TQDM, progress_iter

# Share of arguments drawn from the invalid values below.
_P_INVALID = 0.03
_INVALID: dict[str, tuple[Any, ...]] = {
    "radius": (-0.1, "0.2", math.nan, True, 2.0),
    "kp": (-1.0, 1e4, "15"),
    "control_dt": (0.0, 0.07, None),
    "n_substeps": (0, 2.5, 10**6),
    "max_path_rate": (0.0, math.inf),
    "initial_qpos_noise_deg": (-1.0, 45.0),
    "gravity": ("false", 1),
    "joint_speed_limits": ("fast", -1.0, [1.0, 2.0]),
    "max_tracking_error_m": (0.0, "0.01"),
    "width": (0, 10**5),
}
_POLICIES = ("random", "bang_bang", "constant", "natural_motion")
# The most episodes one soak runs (about 20 ms each).
MAX_EPISODES = 1_000_000


def draw_kwargs(rng: np.random.Generator) -> dict[str, Any]:
    """Keyword arguments for one soak episode: short, often extreme, sometimes invalid."""
    control_dt = float(rng.choice([0.01, 0.025, 0.05, 0.1]))
    duration = control_dt * int(rng.integers(5, 61))
    kw: dict[str, Any] = {
        "radius": float(rng.choice([rng.uniform(0.02, 0.25), 0.2, 0.3], p=[0.6, 0.3, 0.1])),
        "control_dt": control_dt,
        "duration": duration,
        "ramp": bool(rng.random() < 0.7),
        "ramp_time": float(rng.uniform(0.0, 0.5) * duration),
        "n_substeps": int(rng.integers(1, 5)),
        "max_path_rate": float(np.exp(rng.uniform(np.log(0.05), np.log(8.0)))),
        "signed_rate": bool(rng.random() < 0.3),
        "gravity": bool(rng.random() < 0.3),
        "viscous_friction": bool(rng.random() < 0.3),
        "armature": bool(rng.random() < 0.3),
        "initial_qpos_noise_deg": float(rng.choice([0.0, rng.uniform(0.0, 10.0), 10.0])),
        "joint_speed_limits": rng.choice(np.array(["pa10", None, float(rng.uniform(0.5, 10.0))], dtype=object)),
        "joint_torque_limits": rng.choice(np.array(["pa10", None, float(rng.uniform(1.0, 300.0))], dtype=object)),
        "position_limits": bool(rng.random() < 0.7),
        "singular_joint_speed": float(rng.uniform(5.0, 150.0)),
        "max_tracking_error_m": rng.choice(np.array([None, 0.01, 1e-4], dtype=object)),
        "w_speed": float(rng.uniform(-1.0, 1.0)),
    }
    # The largest stable gain at this step, and beyond it (refused at construction).
    kp_max = 2.785 * kw["n_substeps"] / control_dt
    kw["kp"] = float(rng.choice([rng.uniform(0.0, min(kp_max, 80.0)), 0.0, 0.99 * kp_max]))
    for name, bad in _INVALID.items():
        if rng.random() < _P_INVALID:
            kw[name] = bad[int(rng.integers(len(bad)))]
    return kw


def _named_argument(message: str) -> str:
    """The first env argument a message names (longest names first), else ``"?"``."""
    hits = [(message.find(n), -len(n), n) for n in EnvParams.field_names() if n in message]
    return min(hits)[2] if hits else "?"


def _finite(values: Iterable[Any]) -> bool:
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            return False
        if isinstance(v, np.ndarray) and v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            return False
    return True


def run_episode(rng: np.random.Generator, counts: dict[str, Counter[str]]) -> None:
    """One soak episode; adds to ``counts``."""
    totals = counts["totals"]
    totals["episodes"] += 1
    kwargs = draw_kwargs(rng)
    try:
        env = PA10CircleTrackingEnv(**kwargs)
    except NmGymError as exc:
        counts["construction_errors"][_named_argument(str(exc))] += 1
        return
    except Exception as exc:  # a bug: everything invalid must raise NmGymError
        counts["unexpected_errors"][f"construct {type(exc).__name__}: {str(exc)[:80]}"] += 1
        return
    totals["envs_built"] += 1
    try:
        obs, info = env.reset(seed=int(rng.integers(2**31)))
    except NmGymError as exc:
        counts["reset_errors"][_named_argument(str(exc))] += 1
        return
    policy = _POLICIES[int(rng.integers(len(_POLICIES)))]
    counts["policies"][policy] += 1
    level = float(rng.uniform(-1.0, 1.0))
    b = float(np.exp(rng.uniform(np.log(1.0), np.log(300.0))))
    space = env.observation_space
    terminated = False
    try:
        while not terminated:
            if policy == "random":
                action = rng.uniform(-1.0, 1.0, size=1)
            elif policy == "bang_bang":
                action = np.array([1.0 if rng.random() < 0.5 else -1.0])
            elif policy == "constant":
                action = np.array([level])
            else:
                action = env.rate_to_action(b * info["det_j"]).astype(np.float64)
            obs, reward, terminated, _truncated, info = env.step(action.astype(np.float32))
            totals["steps"] += 1
            if not (np.all(np.isfinite(obs)) and math.isfinite(reward) and _finite(info.values())):
                totals["nans"] += 1
            if not space.contains(obs):
                totals["out_of_space"] += 1
    except Exception as exc:
        counts["unexpected_errors"][f"step {type(exc).__name__}: {str(exc)[:80]}"] += 1
        return
    ended = [f for f in LIMIT_FLAGS if info[f]]
    counts["ends"][ended[0] if ended else "duration"] += 1
    for flag in ended[1:]:
        counts["ends"][f"also {flag}"] += 1


def _progress(n: int) -> Iterator[int]:
    if not HAVE_TQDM:  # the core install: counts on stderr
        step = max(1, n // 20)
        for i in range(n):
            if i % step == 0:
                print(f"soak: {i}/{n} episodes", file=sys.stderr, flush=True)
            yield i
        print(f"soak: {n}/{n} episodes", file=sys.stderr, flush=True)
        return
    yield from progress_iter(range(n), total=n, desc="soak", unit="episode")


def soak(episodes: int, seed: int = 0, progress: bool = True) -> dict[str, dict[str, int]]:
    """Run ``episodes`` soak episodes from ``seed``; the counts as plain dicts.

    Raises:
        NmGymError: ``episodes`` is not a positive integer.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= MAX_EPISODES:
        raise NmGymError(f"episodes must be an integer in [1, {MAX_EPISODES}], got {episodes!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
        raise NmGymError(f"seed must be an integer in [0, 2**32), got {seed!r}")
    rng = np.random.default_rng(seed)
    groups = ("totals", "ends", "construction_errors", "reset_errors", "unexpected_errors", "policies")
    counts: dict[str, Counter[str]] = {g: Counter() for g in groups}
    for key in ("episodes", "envs_built", "steps", "nans", "out_of_space"):
        counts["totals"][key] = 0
    for _ in _progress(episodes) if progress else range(episodes):
        run_episode(rng, counts)
    return {g: dict(sorted(c.items())) for g, c in counts.items()}


def main(argv: list[str] | None = None) -> int:
    """Command line; exit status 1 when a NaN, an out-of-space observation or a bug was met."""
    parser = argparse.ArgumentParser(prog="python -m nm_gym.soak", description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=100, help="number of episodes (default 100)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the settings and policies (default 0)")
    parser.add_argument("--out", default=None, help="write the counts to this JSON file")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar or counter")
    args = parser.parse_args(argv)
    try:
        if args.out is not None:
            check_output_file("--out", args.out)
            refuse_existing("--out", args.out, args.force)
        counts = soak(args.episodes, args.seed, progress=not args.no_progress)
    except NmGymError as exc:
        parser.error(str(exc))
    text = json.dumps(counts, indent=2)
    print(text)
    if args.out is not None:
        atomic_write_text(args.out, text + "\n")
    t = counts["totals"]
    return 1 if t["nans"] or t["out_of_space"] or counts["unexpected_errors"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
