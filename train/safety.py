"""A safety layer: the commanded path rate projected, step by step, into the set that keeps the limits.

:class:`LimitShield` runs each step of the env first as a *trial* from a snapshot of the
simulation state: if the step keeps every limit (the joint torque cap and speed limits,
no singular, position or tracking-error end), it is the step; if not, the state is
restored and the largest command between the previous command and the proposed one whose
trial keeps them is found by bisection (the env's own inverse dynamics decide, through
the same order-4 step: no model of the torque is assumed). When none does, a grid of
commands around the previous one is tried, closest to the proposed command first; when
none of those keeps the limits either, the step runs with the previous command and the
env ends the episode as it would have.

The layer looks one control step (0.05 s) ahead: it removes the small overshoots of a
command that is nearly right (a policy at the cap, exploration noise), not a speed that
is already too high to brake from within the torque budget.

Snapshot and restore cover the state a step changes (the tracker's state and running
metrics, the env's command, step count and end flag); the kinematics' scratch buffers
keep the trial's values, so an episode with undone trials agrees with one without them
to rounding (relative 1e-12, tested), not bit for bit.

Measured (``python -m nm_gym.train.safety``): the layer does not make the learned profiles
safer. Alone, under a constant full-speed command on the study's task, it ends on the cap
after 5.9 s (0.424 m): one step ahead there is no command left that keeps the cap (near P
the velocity terms of the torque dominate, and a lower command adds braking torque).
Under the generalisation protocol's chosen checkpoints it changes a few steps on the
validation tasks and none of the episodes that broke a limit keeps it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv
from nm_gym.envs.path_tracking import PA10PathTrackingEnv
from nm_gym.errors import NmGymError

# Bisection steps of a projected command (the bracket shrinks by 2^-n of the proposed change).
DEFAULT_BISECTIONS = 8
# Commands tried when no command between the previous and the proposed one keeps the limits:
# previous x (1 -+ cut), clipped to [0, max_path_rate], the closest to the proposed command
# first. Near P the velocity terms of the torque can oppose the acceleration's, so the
# command that keeps the cap may lie above the previous one as well as below.
GRID_CUTS = (0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.08, 0.12, 0.2, 0.35, 0.5, 0.75, 1.0)
# The ends a trial step is refused for by their flags; the torque and speed limits are
# checked on the step's own peaks instead (under limit_mode "cost" their flags mean
# "crossed at least once so far").
_REFUSED_ENDS = ("singular", "joint_position_limit", "tracking_error_limit")

StepResult = tuple[NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]


def _circle_env(env: gym.Env) -> PA10CircleTrackingEnv:
    base = env.unwrapped
    if isinstance(base, PA10PathTrackingEnv):
        return base.base_env
    if isinstance(base, PA10CircleTrackingEnv):
        return base
    raise NmGymError(f"LimitShield needs a PA10CircleTrackingEnv or PA10PathTrackingEnv, got {type(base).__name__}")


def snapshot(env: PA10CircleTrackingEnv) -> tuple[dict[str, Any], tuple[float, int, bool]]:
    """What one step of ``env`` changes: the tracker's attributes (its metrics' lists copied) and the env's command, step and end flag."""
    state = dict(env.tracker.__dict__)
    state["metrics"] = _copy_metrics(env.tracker.metrics)
    return state, (env._command, env._step, env._done)


def restore(env: PA10CircleTrackingEnv, saved: tuple[dict[str, Any], tuple[float, int, bool]]) -> None:
    """Put ``env`` back to a :func:`snapshot` (which stays usable for another restore)."""
    state, (command, step, done) = saved
    env.tracker.__dict__.clear()
    env.tracker.__dict__.update(state)
    env.tracker.metrics = _copy_metrics(state["metrics"])
    env._command, env._step, env._done = command, step, done


def _copy_metrics(m: Any) -> Any:
    return dataclasses.replace(
        m,
        joint_peak_speeds_rad_s=list(m.joint_peak_speeds_rad_s),
        joint_peak_torques_nm=list(m.joint_peak_torques_nm),
        interval_peak_speeds_rad_s=list(m.interval_peak_speeds_rad_s),
        interval_peak_torques_nm=list(m.interval_peak_torques_nm),
    )


class LimitShield(gym.Wrapper):
    """Project each step's commanded path rate into the set whose step keeps every limit (see the module).

    Wrap the env itself (under any action wrapper: the command the policy's wrapper sends
    is what is projected). ``info["shield_active"]`` says whether the step's command was
    changed, ``info["shield_command_rad_s"]`` is the command run (rad/s) and
    ``info["shield_trials"]`` the trial steps it took.

    Args:
        env: ``nm_gym/PA10CircleTracking-v0`` or ``nm_gym/PA10PathTracking-v0`` (possibly wrapped).
        torque_cap_nm: the torque cap the layer keeps (N m, one number for every joint);
            ``None``: the env's own ``joint_torque_limits`` (a task's cap on the family).
        margin: keep the step's peak torque and joint speeds at or below ``1 - margin``
            of their limits (in [0, 0.5)).
        bisections: bisection steps of a projection (>= 1).

    Raises:
        NmGymError: bad arguments or env.
    """

    def __init__(self, env: gym.Env, torque_cap_nm: float | None = None, margin: float = 0.0, bisections: int = DEFAULT_BISECTIONS) -> None:
        super().__init__(env)
        _circle_env(env)
        if torque_cap_nm is not None and not (isinstance(torque_cap_nm, (int, float)) and math.isfinite(torque_cap_nm) and torque_cap_nm > 0.0):
            raise NmGymError(f"torque_cap_nm must be a finite torque > 0 (N m) or None, got {torque_cap_nm!r}")
        if not (isinstance(margin, (int, float)) and 0.0 <= margin < 0.5):
            raise NmGymError(f"margin must lie in [0, 0.5), got {margin!r}")
        if isinstance(bisections, bool) or not isinstance(bisections, int) or bisections < 1:
            raise NmGymError(f"bisections must be an integer >= 1, got {bisections!r}")
        self.torque_cap_nm, self.margin, self.bisections = torque_cap_nm, float(margin), bisections

    def _keeps(self, base: PA10CircleTrackingEnv, info: dict[str, Any]) -> bool:
        """The trial step ended on no avoided limit and its own peaks keep ``1 - margin`` of the limits."""
        if any(info.get(flag) for flag in _REFUSED_ENDS):
            return False
        m, scale = base.tracker.metrics, 1.0 - self.margin
        torque = base._torque_limits if self.torque_cap_nm is None else (self.torque_cap_nm, [self.torque_cap_nm] * len(m.interval_peak_torques_nm))
        for limits, peaks in ((torque, m.interval_peak_torques_nm), (base._speed_limits, m.interval_peak_speeds_rad_s)):
            if limits is not None and any(p > scale * lim for p, lim in zip(peaks, limits[1])):
                return False
        return True

    def step(self, action: Any) -> StepResult:
        base = _circle_env(self.env)
        proposed = base.action_to_rate(action)
        previous = base._command
        saved = snapshot(base)
        result = self.env.step(action)
        trials = 1
        if self._keeps(base, result[4]):
            result[4].update(shield_active=False, shield_command_rad_s=proposed, shield_trials=trials)
            return result
        # Bisect between the previous command (assumed to keep the limits) and the proposed one.
        lo, hi, best = previous, proposed, None
        for _ in range(self.bisections):
            mid = 0.5 * (lo + hi)
            restore(base, saved)
            trial = self.env.step(base.rate_to_action(mid))
            trials += 1
            if self._keeps(base, trial[4]):
                lo, best = mid, (mid, trial, snapshot(base))
            else:
                hi = mid
        if best is None:  # nothing between the previous and the proposed command: the grid around the previous one
            top = float(base.max_path_rate)
            grid = sorted(
                {min(max(previous * (1.0 + sign * cut), 0.0), top) for cut in GRID_CUTS for sign in (-1.0, 1.0)} - {previous},
                key=lambda c: abs(c - proposed),
            )
            for command in grid:  # the closest to the proposed command that keeps the limits
                restore(base, saved)
                trial = self.env.step(base.rate_to_action(command))
                trials += 1
                if self._keeps(base, trial[4]):
                    best = (command, trial, snapshot(base))
                    break
        if best is None:  # no command keeps the limits: run the previous one, the env decides
            restore(base, saved)
            command, result = previous, self.env.step(base.rate_to_action(previous))
            trials += 1
        else:
            command, result, after = best
            restore(base, after)
        result[4].update(shield_active=True, shield_command_rad_s=command, shield_trials=trials)
        return result


# -- the measurement: python -m nm_gym.train.safety ------------------------------------------------
def layer_alone(rate_rad_s: float | None = None, margin: float = 0.0) -> dict[str, Any]:
    """The layer under a constant command on the study's matched-torque task (CS-1's cap): distance, peaks, end.

    ``rate_rad_s`` ``None``: full speed, the env's ``max_path_rate`` (action +1).
    """
    from nm_gym.rollout import EpisodeMetrics
    from nm_gym.train.setups import matched_torque_env_kwargs

    env = LimitShield(gym.make("nm_gym/PA10CircleTracking-v0", **matched_torque_env_kwargs({})), margin=margin)
    base = _circle_env(env)
    action = base.rate_to_action(base.max_path_rate if rate_rad_s is None else rate_rad_s)
    env.reset(seed=0)
    n, shielded, done = 0, 0, False
    while not done:
        _, _, terminated, truncated, info = env.step(action)
        n += 1
        shielded += bool(info["shield_active"])
        done = terminated or truncated
    env.close()
    return {**EpisodeMetrics.from_info(info, n, terminated, truncated).to_dict(), "shield_steps": shielded}


def main(argv: Any = None) -> int:
    """``python -m nm_gym.train.safety``: the layer alone, and the generalisation protocol's chosen checkpoints with and without it on the validation tasks."""
    import argparse
    import json
    from pathlib import Path

    from nm_gym.envs.circle_tracking import LIMIT_FLAGS
    from nm_gym.train.agent import load_agent
    from nm_gym.train.generalisation import (
        DEFAULT_OUT,
        DEFAULT_REFERENCES,
        evaluate_on_tasks,
        load_references,
        validation_score,
    )

    parser = argparse.ArgumentParser(prog="python -m nm_gym.train.safety", description=main.__doc__)
    parser.add_argument("--results", default=str(DEFAULT_OUT), help="a generalisation results JSON (its seeds' chosen checkpoints)")
    parser.add_argument("--margins", default="0,0.05", help="layer margins to compare, comma-separated, each in [0, 0.5)")
    parser.add_argument("--max-tasks", type=int, default=0, help="only the first N validation tasks (0: all)")
    args = parser.parse_args(argv)
    try:
        margins = [float(m) for m in args.margins.split(",")]
    except ValueError:
        parser.error(f"--margins must be numbers separated by commas, got {args.margins!r}")
    bad = [m for m in margins if not 0.0 <= m < 0.5]
    if bad:
        parser.error(f"--margins must lie in [0, 0.5), got {bad}")
    if args.max_tasks < 0:
        parser.error(f"--max-tasks must be >= 0, got {args.max_tasks}")
    path = Path(args.results)
    if not path.is_file():
        parser.error(f"--results: no file {str(path)!r} (python -m nm_gym.train.generalisation writes it)")
    doc = json.loads(path.read_text())
    alone = layer_alone()
    flags = [f for f in LIMIT_FLAGS if alone.get(f)] or ["completed"]
    print(
        f"layer alone, full speed (study's task, CS-1's cap): {alone['distance_m']:.3f} m in {alone['duration_s']:.2f} s, "
        f"peak torque {alone['peak_joint_torque_nm']:.4f} N m, end {', '.join(flags)}, {alone['shield_steps']} steps projected"
    )
    refs = load_references(DEFAULT_REFERENCES, "validation", args.max_tasks)
    head = "| seed | checkpoint | no layer: score, under cap | " + " | ".join(f"layer margin {m}: score, under cap, steps projected" for m in margins) + " |"
    print(head)
    print("|" + "---|" * (3 + len(margins)))
    for row in doc["rows"]:
        agent = load_agent(row["run_dir"], row["chosen_model"], row["chosen_stats"])
        cells = []
        for margin in (None, *margins):
            episodes = evaluate_on_tasks(agent, [r["task"] for r in refs], safety_margin=margin)
            cell = f"{validation_score(episodes, refs):.3f}, {sum(e['under_cap'] for e in episodes)}/{len(episodes)}"
            cells.append(cell if margin is None else f"{cell}, {sum(e['shield_steps'] for e in episodes)}")
        print(f"| {row['seed']} | {row['chosen_timesteps']} | " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
