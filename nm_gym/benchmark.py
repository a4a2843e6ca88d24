"""Speed figure: environment steps per second next to Gymnasium's Pusher-v5 and Reacher-v5.

Run ``python -m nm_gym.benchmark`` (or ``nm-gym bench``; needs the ``bench`` extra). All environments are built with ``gym.make`` (same
wrappers), stepped with a fixed action, reset when an episode ends (resets are
counted in the time), in interleaved rounds within one process; the median over
rounds is reported. The ratio is ours / Pusher-v5 (> 1: faster per step).
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings

import gymnasium as gym
import numpy as np

import nm_gym
from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv

nm_gym.require_extra("bench", __name__)  # Gymnasium's Pusher-v5 and Reacher-v5 need imageio


def steps_per_second(env: gym.Env, action: np.ndarray, n_steps: int) -> float:
    """Steps per second over ``n_steps`` steps of a fixed action (resets included)."""
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> int:
    """Print the steps-per-second table; ``argv`` as on the command line (``None``: ``sys.argv[1:]``)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=6000, help="steps per environment per round")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds (median reported)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        parser.error(f"--steps and --rounds must be >= 1, got {args.steps} and {args.rounds}")

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Gymnasium's MuJoCo envs warn about their own options
        envs = {
            nm_gym.ENV_ID: gym.make(nm_gym.ENV_ID),
            "Pusher-v5": gym.make("Pusher-v5"),
            "Reacher-v5": gym.make("Reacher-v5"),
        }
    ours = envs[nm_gym.ENV_ID].unwrapped
    if not isinstance(ours, PA10CircleTrackingEnv):
        raise TypeError(f"{nm_gym.ENV_ID} made {type(ours).__name__}")
    actions = {
        nm_gym.ENV_ID: ours.rate_to_action(0.279),  # the study's CS-1
        "Pusher-v5": np.zeros(7, dtype=np.float32),
        "Reacher-v5": np.zeros(2, dtype=np.float32),
    }
    rates: dict[str, list[float]] = {name: [] for name in envs}
    for _ in range(args.rounds):
        for name, env in envs.items():
            rates[name].append(steps_per_second(env, actions[name], args.steps))

    print(f"env steps per second (median of {args.rounds} rounds x {args.steps} steps, one process):")
    median = {name: statistics.median(r) for name, r in rates.items()}
    for name, value in median.items():
        print(f"  {name:32s} {value:9.0f} steps/s   ({1e6 / value:6.1f} us/step)")
    print(f"  ratio {nm_gym.ENV_ID} / Pusher-v5 = {median[nm_gym.ENV_ID] / median['Pusher-v5']:.2f}")
    print(f"  ratio {nm_gym.ENV_ID} / Reacher-v5 = {median[nm_gym.ENV_ID] / median['Reacher-v5']:.2f}")
    print(
        f"  (ours: control_dt {ours.params.control_dt} s, {ours.params.n_substeps} inner step(s) of order-4 two-derivative RK per env step; "
        "Pusher-v5: 5 MuJoCo steps of 0.01 s; Reacher-v5: 2 of 0.01 s)"
    )
    for env in envs.values():
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
