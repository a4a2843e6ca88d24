"""Where a PPO training step's time goes: env steps, policy calls, the rest of rollout collection, the update.

``python -m nm_gym.train.throughput [--iterations 1] [--variants default,envs4,subproc2,subproc4,threads2]
[--out results/rl_throughput.json]``; ``python -m nm_gym.train.throughput --algo ars [--episodes 5]``

For each variant of the training set-up (the config defaults with a few fields changed:
number of envs, ``n_steps`` so that a rollout keeps its size, dummy or subprocess vec
env, torch threads) a PPO model is built as :func:`nm_gym.train.core.train` builds it
and trained for ``--iterations`` rollouts + updates, with timers on

* ``env_s``: the vec env's ``step_wait`` under VecNormalize (the envs, their wrappers and
  Monitor; with ``subproc`` the wait for the worker processes);
* ``policy_s``: the policy's forward calls during collection (action sampling, value);
* ``collect_other_s``: the rest of ``collect_rollouts`` (VecNormalize, buffer, tensors,
  callbacks);
* ``update_s``: ``PPO.train`` (the epochs of minibatch gradient steps).

Each line reports env steps per second of the whole iteration. The figures depend on
the machine and on what else runs on it (they are measured, never stored as facts).

``--algo ars [--episodes 5] [--out results/rl_throughput_ars.json]`` times what an ARS
update is made of, deterministic episodes of the ARS default config's training env
(sb3's ``evaluate_policy``, as sb3-contrib's ARS runs its candidates), in two builds:
``sb3`` (SB3's ``DummyVecEnv`` and ``VecNormalize``, sb3-contrib's ``ARSLinearPolicy``)
and ``nm_gym`` (what :func:`nm_gym.train.core.train` builds: ``ShallowInfoDummyVecEnv``,
``RunVecNormalize``, ``LeanLinearPolicy``), with timers on

* ``env_s``: the Monitor-wrapped envs' ``step`` (the env and its wrappers);
* ``vec_env_s``: the rest of the vec env's ``step_wait`` (its info copy, buffers);
* ``normalize_s``: VecNormalize around it (statistics, normalisation);
* ``policy_s``: the policy's ``predict``;
* ``loop_other_s``: the rest of ``evaluate_policy`` (its loop, resets).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from nm_gym.errors import NmGymError

DEFAULT_OUT = Path("results/rl_throughput.json")
# Variant name -> config fields on top of the defaults (2 envs x 1200 steps per rollout).
VARIANTS: dict[str, dict[str, Any]] = {
    "default": {},
    "envs4": {"n_envs": 4, "n_steps": 600},
    "envs8": {"n_envs": 8, "n_steps": 300},
    "subproc2": {"vec_env": "subproc"},
    "subproc4": {"vec_env": "subproc", "n_envs": 4, "n_steps": 600},
    "threads2": {"torch_threads": 2},
}
DEFAULT_VARIANTS = ("default", "envs4", "envs8", "subproc2", "subproc4", "threads2")


class TimedVecEnv(VecEnvWrapper):
    """Adds the wall time of every ``step_wait`` to ``seconds`` (Seconds)."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.seconds = 0.0

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        t0 = time.perf_counter()
        out = self.venv.step_wait()
        self.seconds += time.perf_counter() - t0
        return out


def _timed(fn: Callable[..., Any], totals: dict[str, float], key: str) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - t0

    return wrapper


def measure(overrides: dict[str, Any], iterations: int = 1) -> dict[str, Any]:
    """Train ``iterations`` PPO rollouts + updates of the default config with ``overrides``, timed.

    Returns:
        ``{"env_s", "policy_s", "collect_other_s", "update_s", "total_s", "steps", "steps_per_s"}``
        and the variant's ``n_envs``, ``n_steps``, ``vec_env``, ``torch_threads``.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    from nm_gym.train.config import make_config
    from nm_gym.train.core import make_vec_env, normalize, resolve_config

    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise NmGymError(f"iterations must be an integer >= 1, got {iterations!r}")
    config = resolve_config(make_config("ppo", {**overrides, "eval_freq": 0, "checkpoint_freq": 0, "tensorboard": False, "progress_bar": False}))
    torch.set_num_threads(config.torch_threads)
    set_random_seed(config.seed)
    timed = TimedVecEnv(make_vec_env(config, config.n_envs, None, training=True))
    venv = normalize(timed, config, training=True)  # type: ignore[arg-type]
    model = PPO("MlpPolicy", venv, policy_kwargs=config.policy_kwargs(), seed=config.seed, device=config.device, **config.algo_kwargs())
    totals = {"policy_s": 0.0, "collect_s": 0.0, "update_s": 0.0}
    model.policy.forward = _timed(model.policy.forward, totals, "policy_s")  # type: ignore[method-assign]
    model.collect_rollouts = _timed(model.collect_rollouts, totals, "collect_s")  # type: ignore[method-assign]
    model.train = _timed(model.train, totals, "update_s")  # type: ignore[method-assign]
    steps = iterations * config.n_envs * config.n_steps
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    total_s = time.perf_counter() - t0
    venv.close()
    return {
        "n_envs": config.n_envs,
        "n_steps": config.n_steps,
        "vec_env": config.vec_env,
        "torch_threads": config.torch_threads,
        "env_s": timed.seconds,
        "policy_s": totals["policy_s"],
        "collect_other_s": totals["collect_s"] - timed.seconds - totals["policy_s"],
        "update_s": totals["update_s"],
        "total_s": total_s,
        "steps": int(model.num_timesteps),
        "steps_per_s": model.num_timesteps / total_s,
    }


ARS_BUILDS = ("sb3", "nm_gym")
DEFAULT_OUT_ARS = Path("results/rl_throughput_ars.json")


def measure_ars(build: str, episodes: int = 5, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Time ``episodes`` deterministic episodes of the ARS config's training env (defaults + ``overrides``) in ``build``.

    Returns:
        ``{"env_s", "vec_env_s", "normalize_s", "policy_s", "loop_other_s", "total_s",
        "steps", "steps_per_s", "mean_return"}``.
    """
    import torch
    from sb3_contrib import ARS
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from nm_gym.train.config import make_config
    from nm_gym.train.core import ALGOS, ShallowInfoDummyVecEnv, make_env_fn, normalize, resolve_config

    if build not in ARS_BUILDS:
        raise NmGymError(f"build must be one of {ARS_BUILDS}, got {build!r}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise NmGymError(f"episodes must be an integer >= 1, got {episodes!r}")
    config = resolve_config(make_config("ars", {**(overrides or {}), "eval_freq": 0, "checkpoint_freq": 0, "tensorboard": False, "progress_bar": False}))
    torch.set_num_threads(config.torch_threads)
    set_random_seed(config.seed)
    totals = {"env_s": 0.0, "normalize_s": 0.0, "policy_s": 0.0}
    fns = [make_env_fn(config, None, training=True)]
    inner = DummyVecEnv(fns) if build == "sb3" else ShallowInfoDummyVecEnv(fns)
    for env in inner.envs:
        env.step = _timed(env.step, totals, "env_s")  # type: ignore[method-assign]
    timed = TimedVecEnv(inner)
    venv = normalize(timed, config, training=True, cls=VecNormalize if build == "sb3" else None)  # type: ignore[arg-type]
    algo: type[ARS] = ARS if build == "sb3" else ALGOS["ars"]  # type: ignore[assignment]
    venv.step_wait = _timed(venv.step_wait, totals, "normalize_s")  # type: ignore[method-assign]
    kwargs = config.algo_kwargs()
    if build == "sb3":
        kwargs.pop("feasible_steps")  # FeasibleStepARS's (0 by default: ARS itself)
    model = algo(config.policy_name(), venv, policy_kwargs=config.policy_kwargs(), seed=config.seed, **kwargs)
    model.policy.predict = _timed(model.policy.predict, totals, "policy_s")  # type: ignore[method-assign]
    t0 = time.perf_counter()
    returns, lengths = evaluate_policy(model.policy, venv, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True, warn=False)
    total_s = time.perf_counter() - t0
    venv.close()
    steps = int(sum(lengths))  # type: ignore[arg-type]
    return {
        "build": build,
        "policy_class": type(model.policy).__name__,
        "env_s": totals["env_s"],
        "vec_env_s": timed.seconds - totals["env_s"],
        "normalize_s": totals["normalize_s"] - timed.seconds,
        "policy_s": totals["policy_s"],
        "loop_other_s": total_s - totals["normalize_s"] - totals["policy_s"],
        "total_s": total_s,
        "steps": steps,
        "steps_per_s": steps / total_s,
        "mean_return": float(sum(returns) / len(returns)),  # type: ignore[arg-type]
    }


def format_ars_table(results: dict[str, dict[str, Any]]) -> str:
    """A Markdown table of :func:`measure_ars` results, shares of the total in brackets."""
    keys = ("env_s", "vec_env_s", "normalize_s", "policy_s", "loop_other_s")
    lines = [
        "| build | policy | env [s] | vec env [s] | VecNormalize [s] | predict [s] | loop [s] | steps/s | mean return |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        share = [f"{r[k]:.2f} ({100 * r[k] / r['total_s']:.0f} %)" for k in keys]
        lines.append(f"| {name} | {r['policy_class']} | {' | '.join(share)} | {r['steps_per_s']:.0f} | {r['mean_return']:.6f} |")
    return "\n".join(lines)


def format_table(results: dict[str, dict[str, Any]]) -> str:
    """A Markdown table of :func:`measure` results, shares of the total in brackets."""
    lines = [
        "| variant | envs x steps | vec env | threads | env [s] | policy [s] | other collect [s] | update [s] | steps/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        share = {k: f"{r[k]:.2f} ({100 * r[k] / r['total_s']:.0f} %)" for k in ("env_s", "policy_s", "collect_other_s", "update_s")}
        lines.append(
            f"| {name} | {r['n_envs']} x {r['n_steps']} | {r['vec_env']} | {r['torch_threads']} | {share['env_s']} | "
            f"{share['policy_s']} | {share['collect_other_s']} | {share['update_s']} | {r['steps_per_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry; returns 0, or exits 2 on bad input."""
    p = argparse.ArgumentParser(prog="python -m nm_gym.train.throughput", description=__doc__.splitlines()[0])
    p.add_argument("--algo", choices=("ppo", "ars"), default="ppo", help="ppo: the config variants; ars: SB3's build against ours")
    p.add_argument("--iterations", type=int, default=1, help="rollouts + updates per variant (ppo)")
    p.add_argument("--variants", default=",".join(DEFAULT_VARIANTS), help=f"comma-separated, of {sorted(VARIANTS)} (ppo)")
    p.add_argument("--episodes", type=int, default=5, help="deterministic episodes per build (ars)")
    p.add_argument("--out", default=None, help=f"JSON output ('' for none; default {DEFAULT_OUT}, with --algo ars {DEFAULT_OUT_ARS})")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = str(DEFAULT_OUT_ARS if args.algo == "ars" else DEFAULT_OUT)
    names = [n for n in args.variants.split(",") if n]
    if args.algo == "ppo":
        unknown = [n for n in names if n not in VARIANTS]
        if unknown or not names:
            p.error(f"--variants must name some of {sorted(VARIANTS)}, got {args.variants!r}")
        if args.iterations < 1:
            p.error(f"--iterations must be >= 1, got {args.iterations}")
    elif args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.out:
        from nm_gym.outputs import check_output_file

        try:
            check_output_file("--out", args.out)
        except NmGymError as exc:
            p.error(str(exc))
    from tqdm import tqdm

    if args.algo == "ppo":
        results = {name: measure(VARIANTS[name], args.iterations) for name in tqdm(names, desc="variants", unit="variant")}
        print(format_table(results))
        doc: dict[str, Any] = {"iterations": args.iterations, "variants": {n: {"overrides": VARIANTS[n], **r} for n, r in results.items()}}
    else:
        results = {build: measure_ars(build, args.episodes) for build in tqdm(ARS_BUILDS, desc="builds", unit="build")}
        print(format_ars_table(results))
        doc = {"episodes": args.episodes, "builds": results}
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
