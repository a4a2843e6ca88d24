"""The seed protocol: N seeds of one configuration, each seed's FINAL model evaluated once.

``python -m nm_gym.train.protocol [--seeds 0-7] [--algo ppo|sac|ars] [--total-timesteps N] [--config JSON]
[--workers 2] [--backend local|ray] [--address ADDR] [--out results/rl_protocol.json]
[--figure results/rl_protocol.png] [--agents-dir train/agents/protocol] [--runs-dir runs/protocol]``;
``--show results/rl_protocol.json`` prints an existing results file's table (``--plot PNG`` also redraws its figure).

Every seed trains the same configuration (``--algo``'s config defaults, PPO's by default,
with ``--config`` on top; default :data:`DEFAULT_CONFIG`: PPO-Lagrangian on the NM-p*
residual, or ``--algo ars``: ARS on it, :class:`nm_gym.train.config.ARSConfig`) for the
same budget (``--total-timesteps``; default the algorithm's config default). Its *final* model (``model.zip``, never a checkpoint chosen
on an evaluation) runs one deterministic episode in the terminate-mode env of its task
(the set-up's cap ends the episode, as in every comparison of this project). The env
is deterministic, so that episode *is* the evaluation, which is why no checkpoint may
be chosen on it: the training run's own periodic evaluations are only drawn, never used.

One row per seed goes to ``--out``: ``seed``, ``distance_m``, ``peak_joint_torque_nm``,
``cap``, ``under_cap`` (the episode kept every limit and its peak torque is ``<= cap``),
``violations`` (training episodes over the cap: cut by a limit, or, under
``constraint="lagrangian"`` or ``"penalty"``, with a positive episode cost, i.e. over
``cost_cap_fraction`` x cap; and of how many), ``wall_s``, ``steps``.
The aggregates are the interquartile mean (IQM, rliable's statistic: the mean of the
middle 50 %, ``scipy.stats.trim_mean(x, 0.25)``) and the mean of learned/NM-3 and
learned/NM-p* (:func:`nm_gym.baselines.nm_power.best_nm_power` under the same cap, when
that module is installed) with 95 % percentile bootstrap confidence intervals over seeds
(:func:`scipy.stats.bootstrap`; with one task the stratified bootstrap of Agarwal et al.
2021, *Deep RL at the Edge of the Statistical Precipice*, is the plain bootstrap over
runs). ``--figure`` shows the per-seed ratios with the IQM and its interval, and every
seed's training curve (its periodic deterministic evaluations) against NM-3, NM-p* and
the time-optimal ceiling.

The default agent is chosen by a rule fixed before the run: the seed at the *lower
median* of the protocol's criterion (the final model's evaluated distance, which a cut
episode already lowers), i.e. rank ``(n - 1) // 2`` in ascending order. ``--agents-dir``
receives every seed's final model (``<seed>/``: ``model.zip``, ``vecnormalize.pkl``,
``config.json``, ``summary.json``) and ``default.json`` naming that seed, so
``python -m nm_gym.train.evaluate --agent train/agents/protocol/<seed>`` re-checks any.

Seeds run on a local process pool (``--workers``, default 2, one seed per worker) or as
Ray tasks (``--backend ray``; ``--address`` of a running cluster, empty: a local
``ray.init()``; needs the ``sweeps`` extra).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shutil
import signal
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from nm_gym.errors import NmGymError

DEFAULT_OUT = Path("results/rl_protocol.json")
DEFAULT_FIGURE = Path("results/rl_protocol.png")
DEFAULT_AGENTS_DIR = Path(__file__).resolve().parent / "agents" / "protocol"
BACKENDS = ("local", "ray")
# The IQM's trim: 25 % at each end (rliable's ``metrics.aggregate_iqm``).
IQM_TRIM = 0.25
CONFIDENCE_LEVEL = 0.95
# The protocol's configuration (on top of the PPOConfig defaults) and budget: PPO-Lagrangian
# on the NM-p* residual, chosen on validation seed 100 against the terminate + penalty recipe
# and the NM base (train/README.md, "What we learnt"); no checkpoints (none is ever chosen);
# 100k steps per seed fit 8 seeds into an hour on 2 shared cores.
# On top of the config defaults (PPOConfig's: the PPO protocol's recipe): bookkeeping only, none of it changes training.
DEFAULT_CONFIG: dict[str, Any] = {"eval_freq": 10_000, "checkpoint_freq": 0, "tensorboard": False}
# Files of a seed's final model copied into --agents-dir/<seed>/.
AGENT_FILES = ("model.zip", "vecnormalize.pkl", "config.json", "summary.json")


@dataclass
class ProtocolSettings:
    """Settings of ``python -m nm_gym.train.protocol``.

    Attributes:
        seeds: the training seeds (>= 2 distinct).
        total_timesteps: env steps per seed (0: the algorithm's config default, PPO's 100k).
        config: config fields on top of the algorithm's defaults (``nm_gym.train.config.PPOConfig``,
            ``ARSConfig``, ...); default :data:`DEFAULT_CONFIG`.
        algo: the algorithm (``"ppo"``, ``"sac"``, ``"ars"``).
        workers: seeds trained at once (local backend).
        backend: ``"local"`` (process pool) or ``"ray"`` (Ray tasks).
        address: Ray cluster address (empty: a local ``ray.init()``).
        runs_dir: parent of the seeds' run directories.
        out: the JSON results file.
        figure: the PNG (empty: none).
        agents_dir: where each seed's final model is copied (empty: nowhere).
        n_resamples: bootstrap resamples.
        ceiling: compute the time-optimal ceiling for the figure.
        nm_power: compute NM-p* (needs ``nm_gym.baselines.nm_power``).
    """

    seeds: list[int] = field(default_factory=lambda: list(range(8)))
    total_timesteps: int = 0
    config: dict[str, Any] = field(default_factory=lambda: dict(DEFAULT_CONFIG))
    algo: str = "ppo"
    workers: int = 2
    backend: str = "local"
    address: str = ""
    runs_dir: str = "runs/protocol"
    out: str = str(DEFAULT_OUT)
    figure: str = str(DEFAULT_FIGURE)
    agents_dir: str = str(DEFAULT_AGENTS_DIR)
    n_resamples: int = 10_000
    ceiling: bool = True
    nm_power: bool = True

    def validate(self) -> None:
        """Raise :class:`NmGymError` naming a bad setting (before any training)."""
        if len(self.seeds) < 2 or len(set(self.seeds)) != len(self.seeds) or not all(isinstance(s, int) and s >= 0 for s in self.seeds):
            raise NmGymError(f"seeds must be >= 2 distinct non-negative integers, got {self.seeds!r}")
        for name in ("total_timesteps", "workers", "n_resamples"):
            value = getattr(self, name)
            least, note = (0, " (0: the algorithm's default)") if name == "total_timesteps" else (1, "")
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise NmGymError(f"{name} must be an integer >= {least}{note}, got {value!r}")
        if self.backend not in BACKENDS:
            raise NmGymError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.address and self.backend != "ray":
            raise NmGymError(f"address is a Ray cluster's; it needs backend ray, got backend {self.backend!r}")
        for name in ("seed", "total_timesteps", "runs_dir", "run_name", "progress_bar", "algo"):
            if name in self.config:
                raise NmGymError(f"config must not set {name!r} (the protocol sets it), got {self.config!r}")
        seed_config(self, self.seeds[0])  # validates the algorithm's name and every field of its config

    def steps_per_seed(self) -> int:
        """``total_timesteps``, or (0) the algorithm's config default."""
        from nm_gym.train.config import config_class

        return self.total_timesteps or int(config_class(self.algo)().total_timesteps)


def seed_config(settings: ProtocolSettings, seed: int) -> Any:
    """The validated config of one seed (the protocol's bookkeeping fields set)."""
    from nm_gym.train.config import make_config

    overrides = {
        **settings.config,
        "seed": seed,
        "total_timesteps": settings.steps_per_seed(),
        "runs_dir": settings.runs_dir,
        "run_name": f"seed_{seed}",
        "progress_bar": False,
    }
    return make_config(settings.algo, overrides)


def training_violations(run_dir: Path) -> dict[str, int]:
    """Training episodes of a run (its Monitor files) and how many went over the cap.

    An episode is over the cap when a limit flag ended it (terminate mode) or, under
    ``constraint="lagrangian"`` or ``"penalty"``, when its ``episode_cost`` is positive.
    """
    from nm_gym.envs.circle_tracking import LIMIT_FLAGS

    episodes = over = 0
    for path in sorted((run_dir / "monitor").glob("*.monitor.csv")):
        with path.open() as f:
            next(f)  # the Monitor's JSON header line
            for row in csv.DictReader(f):
                episodes += 1
                flagged = any(row.get(flag) == "True" for flag in LIMIT_FLAGS)
                costly = float(row.get("episode_cost") or 0.0) > 0.0
                over += flagged or costly
    return {"training_episodes": episodes, "training_episodes_over_cap": over}


def training_curve(run_dir: Path) -> list[dict[str, float]]:
    """The run's periodic deterministic evaluations: ``timesteps``, ``distance_m``, ``limit_hit``."""
    from nm_gym.envs.circle_tracking import LIMIT_FLAGS

    path = run_dir / "eval" / "metrics.json"
    if not path.is_file():
        return []
    curve = []
    for entry in json.loads(path.read_text()):
        episode = entry["episodes"][-1]
        curve.append(
            {
                "timesteps": int(entry["timesteps"]),
                "distance_m": float(episode["distance_m"]),
                "peak_joint_torque_nm": float(episode["peak_joint_torque_nm"]),
                "limit_hit": bool(any(episode.get(flag, 0.0) for flag in LIMIT_FLAGS)),
            }
        )
    return curve


def run_seed(settings_dict: dict[str, Any], seed: int) -> dict[str, Any]:
    """Train one seed and evaluate its final model; the protocol's row (JSON-ready).

    A module-level function of plain arguments, so a process pool or Ray can run it.
    """
    from nm_gym.train.agent import load_agent
    from nm_gym.train.core import train
    from nm_gym.train.setups import cap_of

    settings = ProtocolSettings(**settings_dict)
    t0 = time.perf_counter()
    result = train(seed_config(settings, seed))
    wall_s = time.perf_counter() - t0
    from nm_gym.baselines.task_references import limit_flag

    agent = load_agent(result.run_dir)  # model.zip: the final model
    episode = agent.evaluate(seed=0)
    metrics = episode.to_dict()
    cap = cap_of(agent.config.setup, agent.config.env_kwargs)
    cap_value = None if cap is None else cap[1]
    under_cap = limit_flag(episode, math.inf if cap_value is None else cap_value) is None
    return {
        "seed": seed,
        "distance_m": float(metrics["distance_m"]),
        "peak_joint_torque_nm": float(metrics["peak_joint_torque_nm"]),
        "peak_joint_speed_rad_s": float(metrics["peak_joint_speed_rad_s"]),
        "cap": cap_value,
        "under_cap": bool(under_cap),
        "violations": training_violations(result.run_dir),
        "wall_s": wall_s,
        "steps": int(result.timesteps),
        "run_dir": str(result.run_dir),
        "curve": training_curve(result.run_dir),
    }


def iqm(values: Sequence[float] | np.ndarray, axis: int = -1) -> Any:
    """Interquartile mean: the mean of the middle 50 % (``scipy.stats.trim_mean(x, 0.25)``)."""
    from scipy.stats import trim_mean

    return trim_mean(values, IQM_TRIM, axis=axis)


def aggregate(ratios: Sequence[float], n_resamples: int = 10_000, seed: int = 0) -> dict[str, Any]:
    """IQM and mean of per-seed ratios with 95 % percentile bootstrap intervals over seeds.

    Args:
        ratios: one value per seed (>= 2).
        n_resamples: bootstrap resamples.
        seed: the bootstrap's random generator seed (the intervals are reproducible).

    Returns:
        ``{"iqm": x, "iqm_ci": [lo, hi], "mean": x, "mean_ci": [lo, hi], "n": n}``.
    """
    from scipy.stats import bootstrap

    x = np.asarray(ratios, dtype=float)
    if x.size < 2 or not np.all(np.isfinite(x)):
        raise NmGymError(f"ratios must be >= 2 finite values, got {list(ratios)!r}")
    out: dict[str, Any] = {"n": int(x.size)}
    for name, stat in (("iqm", iqm), ("mean", np.mean)):
        value = float(stat(x))
        if np.all(x == x[0]):  # no spread: the interval is the point
            lo = hi = value
        else:
            ci = bootstrap(
                (x,),
                stat,
                n_resamples=n_resamples,
                confidence_level=CONFIDENCE_LEVEL,
                method="percentile",
                vectorized=True,
                rng=np.random.default_rng(seed),
            ).confidence_interval
            lo, hi = float(ci.low), float(ci.high)
        out[name], out[f"{name}_ci"] = value, [lo, hi]
    return out


def default_seed(rows: Sequence[Mapping[str, Any]]) -> int:
    """The default agent's seed: the lower median of the final models' evaluated distance.

    Rank ``(n - 1) // 2`` in ascending order of ``distance_m`` (ties: the lower seed).
    """
    ordered = sorted(rows, key=lambda r: (r["distance_m"], r["seed"]))
    return int(ordered[(len(ordered) - 1) // 2]["seed"])


def references(
    env_kwargs: Mapping[str, Any], cap: float | None, want_ceiling: bool, want_nm_power: bool, search_file: str = ""
) -> dict[str, Any]:
    """NM-3, NM-p* (if computable), the time-optimal ceiling and (``search_file``) the search's schedule in the task of ``env_kwargs``.

    ``search_file``: a results JSON of :mod:`nm_gym.baselines.search` (the ``search`` base's);
    its best schedule is run again in this env (``search_m``), not read from the file.
    """
    from nm_gym.train.references import nm_case, nm_power_star

    refs: dict[str, Any] = {"NM-3_m": nm_case("NM-3", env_kwargs)[1].distance_m, "NM-p*_m": None, "NM-p*": None, "ceiling_m": None}
    if search_file:
        from nm_gym.baselines.search import run_best_schedule

        schedule, metrics = run_best_schedule(search_file, env_kwargs)
        refs["search_m"] = float(metrics.distance_m)
        refs["search"] = {"file": search_file, **schedule, "peak_joint_torque_nm": float(metrics.peak_joint_torque_nm)}
    if want_nm_power and cap is not None:
        try:
            import nm_gym.baselines.nm_power  # noqa: F401
        except ImportError:
            refs["NM-p*"] = "nm_gym.baselines.nm_power not installed"
        else:
            p, k, metrics = nm_power_star(env_kwargs)
            refs["NM-p*_m"] = float(metrics.distance_m)
            refs["NM-p*"] = {"p": p, "k": k, "peak_joint_torque_nm": float(metrics.peak_joint_torque_nm)}
    if want_ceiling:
        from nm_gym.train.evaluate import time_optimal_ceiling_m

        refs["ceiling_m"] = time_optimal_ceiling_m(env_kwargs)
    return refs


def portable_path(path: str) -> str:
    """``path`` relative to the working directory when it is absolute and inside it (results hold no machine paths)."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve())) if p.is_absolute() else path
    except ValueError:
        return path


def summarise(rows: list[dict[str, Any]], refs: Mapping[str, Any], settings: ProtocolSettings, config: Mapping[str, Any]) -> dict[str, Any]:
    """The JSON document: the rows, the references and the aggregates."""
    rows = sorted(rows, key=lambda r: r["seed"])
    aggregates: dict[str, Any] = {}
    for name, key in (("learned_vs_nm3", "NM-3_m"), ("learned_vs_nm_p_star", "NM-p*_m"), ("learned_vs_search", "search_m")):
        if refs.get(key):
            aggregates[name] = aggregate([r["distance_m"] / refs[key] for r in rows], settings.n_resamples)
    aggregates["seeds_under_cap"] = int(sum(r["under_cap"] for r in rows))
    return {
        "rows": [{k: v for k, v in r.items() if k != "curve"} for r in rows],
        "aggregates": aggregates,
        "references": dict(refs),
        "default_seed": default_seed(rows),
        "default_rule": "lower median of the final models' evaluated distance (rank (n - 1) // 2 ascending)",
        "settings": {k: portable_path(v) if k == "agents_dir" else v for k, v in asdict(settings).items() if k not in ("out", "figure")},
        "config": dict(config),
        "curves": {str(r["seed"]): r["curve"] for r in rows},
        "statistics": "IQM = scipy.stats.trim_mean(x, 0.25); 95 % percentile bootstrap over seeds (scipy.stats.bootstrap)",
    }


def plot(doc: Mapping[str, Any], out: str | Path) -> Path:
    """Per-seed ratios with IQM and CI (left) and every seed's training curve (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    refs = doc["references"]
    fig, (ax_l, ax_r) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [1, 2]})
    rows = doc["rows"]
    pairs = (("learned_vs_nm3", "NM-3_m", "learned / NM-3"), ("learned_vs_nm_p_star", "NM-p*_m", "learned / NM-p*"), ("learned_vs_search", "search_m", "learned / search"))
    for i, (name, key, label) in enumerate(pairs):
        if name not in doc["aggregates"]:
            continue
        agg = doc["aggregates"][name]
        ys = [r["distance_m"] / refs[key] for r in rows]
        xs = i + np.linspace(-0.15, 0.15, len(ys))
        colours = ["tab:blue" if r["under_cap"] else "tab:red" for r in rows]
        ax_l.scatter(xs, ys, c=colours, s=18, zorder=3)
        lo, hi = agg["iqm_ci"]
        ax_l.errorbar([i + 0.3], [agg["iqm"]], yerr=[[agg["iqm"] - lo], [hi - agg["iqm"]]], fmt="ks", capsize=4, label="IQM, 95 % CI" if i == 0 else None)
        ax_l.text(i, min(ys) - 0.03, label, ha="center", va="top", fontsize=9)
    ax_l.axhline(1.0, color="grey", lw=0.8)
    ax_l.set_xticks([])
    ax_l.set_ylabel("distance ratio (final model; red: over the cap)")
    ax_l.legend(loc="best", fontsize=8)
    for seed, curve in doc["curves"].items():
        if curve:
            ax_r.plot([c["timesteps"] for c in curve], [c["distance_m"] for c in curve], lw=0.9, label=f"seed {seed}")
    for key, style, label in (("NM-3_m", "--", "NM-3"), ("NM-p*_m", "-.", "NM-p*"), ("ceiling_m", ":", "time-optimal ceiling (no ramp)"), ("search_m", (0, (1, 1)), "search schedule")):
        if refs.get(key):
            ax_r.axhline(refs[key], color="k", ls=style, lw=1.0, label=f"{label} {refs[key]:.2f} m")
    ax_r.set_xlabel("env steps")
    ax_r.set_ylabel("deterministic evaluation distance [m]")
    # Beside the axes: inside, any corner hides some seed's curve.
    ax_r.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)
    fig.suptitle(f"seed protocol: {len(rows)} seeds, final models ({doc['aggregates'].get('seeds_under_cap')} under the cap)")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


def ship_seeds(rows: Sequence[Mapping[str, Any]], agents_dir: str | Path, default: int) -> Path:
    """Copy each seed's final model into ``agents_dir/<seed>/`` and write ``default.json``."""
    root = Path(agents_dir)
    for row in rows:
        dest = root / str(row["seed"])
        dest.mkdir(parents=True, exist_ok=True)
        src = Path(row["run_dir"])
        for name in AGENT_FILES:
            if (src / name).is_file():
                shutil.copyfile(src / name, dest / name)
        config = json.loads((dest / "config.json").read_text())
        config.update(runs_dir="runs", run_name="")  # no machine paths in what is shipped
        (dest / "config.json").write_text(json.dumps(config, indent=2) + "\n")
    (root / "default.json").write_text(
        json.dumps({"seed": default, "rule": "lower median of the final models' evaluated distance"}, indent=2) + "\n"
    )
    return root


def run_seeds(
    fn: Callable[[dict[str, Any], int], dict[str, Any]],
    payload: dict[str, Any],
    seeds: Sequence[int],
    progress: Callable[[dict[str, Any]], None],
    workers: int = 2,
    backend: str = "local",
    address: str = "",
) -> list[dict[str, Any]]:
    """``fn(payload, seed)`` for every seed on a local process pool or as Ray tasks; rows in completion order.

    ``fn`` must be a module-level function of plain (picklable) arguments. ``backend``
    ``"local"``: ``workers`` spawned processes; ``"ray"``: one Ray task per seed (1 CPU
    each) on the cluster at ``address`` (empty: a local ``ray.init()``).

    Raises:
        NmGymError: ``backend`` ray without the ray package.
    """
    rows: list[dict[str, Any]] = []
    if backend == "ray":
        try:
            import ray
        except ImportError:
            raise NmGymError("backend ray needs the ray package: pip install 'nm-gym[sweeps]'") from None
        ray.init(address=address or None, ignore_reinit_error=True, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(num_cpus=1)(fn)
        pending = [remote.remote(payload, s) for s in seeds]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            row = ray.get(done[0])
            rows.append(row)
            progress(row)
        return rows
    # A pool whose workers die with the run: on an error, Ctrl-C or SIGTERM the pool is
    # terminated, so no worker goes on training queued seeds into the runs directory.
    pool = get_context("spawn").Pool(processes=min(workers, len(seeds)), maxtasksperchild=1)
    previous = _raise_on_sigterm()
    try:
        for row in pool.imap_unordered(_call_seed, [(fn, payload, s) for s in seeds]):
            rows.append(row)
            progress(row)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return rows


def _call_seed(args: tuple[Callable[[dict[str, Any], int], dict[str, Any]], dict[str, Any], int]) -> dict[str, Any]:
    fn, payload, seed = args
    return fn(payload, seed)


def _raise_on_sigterm() -> Any:
    """Turn SIGTERM into KeyboardInterrupt (main thread only); returns the previous handler, or None."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        return None


def _run_all(settings: ProtocolSettings, progress: Callable[[dict[str, Any]], None]) -> list[dict[str, Any]]:
    return run_seeds(run_seed, asdict(settings), settings.seeds, progress, settings.workers, settings.backend, settings.address)


def run_protocol(settings: ProtocolSettings, show_progress: bool = True) -> dict[str, Any]:
    """Train every seed, evaluate the final models, write the JSON, the figure and the agents.

    Raises:
        NmGymError: a bad setting (before any training).
    """
    from tqdm import tqdm

    from nm_gym.outputs import check_output_file
    from nm_gym.train.core import resolve_config

    settings.validate()
    settings = replace(settings, total_timesteps=settings.steps_per_seed())  # the record holds the budget
    check_output_file("--out", settings.out)
    if settings.figure:
        check_output_file("--figure", settings.figure)
    resolved = resolve_config(seed_config(settings, settings.seeds[0]))
    from nm_gym.train.setups import cap_of

    cap = cap_of(resolved.setup, resolved.env_kwargs)
    bar = tqdm(total=len(settings.seeds), desc="seeds", unit="seed", disable=not show_progress)

    def progress(row: dict[str, Any]) -> None:
        bar.update(1)
        bar.write(f"seed {row['seed']}: {row['distance_m']:.3f} m, peak torque {row['peak_joint_torque_nm']:.4f} N m, under cap {row['under_cap']}, {row['wall_s']:.0f} s")

    # The workers get the resolved config (measured cap, calibrated gain): no seed recalibrates.
    bookkeeping = ("seed", "total_timesteps", "runs_dir", "run_name", "progress_bar", "algo")
    worker_settings = replace(settings, config={k: v for k, v in resolved.to_dict().items() if k not in bookkeeping})
    rows = _run_all(worker_settings, progress)
    bar.close()
    search_file = resolved.nm_base_file if resolved.nm_base == "search" else ""
    refs = references(resolved.env_kwargs, None if cap is None else cap[1], settings.ceiling, settings.nm_power, search_file)
    config = {k: v for k, v in resolved.to_dict().items() if k not in ("seed", "run_name", "runs_dir", "progress_bar")}
    doc = summarise(rows, refs, settings, config)
    out = Path(settings.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    if settings.figure:
        plot(doc, settings.figure)
    if settings.agents_dir:
        root = ship_seeds(rows, settings.agents_dir, doc["default_seed"])
        (root / "README.md").write_text(
            "# Seed protocol: every seed's final model\n\n"
            "Written by `python -m nm_gym.train.protocol` (settings and resolved config in "
            f"`{settings.out}`). Re-check a seed: `python -m nm_gym.train.evaluate --agent {root.name}/<seed>`.\n\n"
            + format_summary(doc)
            + "\n"
        )
    return doc


def parse_seeds(text: str) -> list[int]:
    """``"0-7"`` or ``"0,3,5"`` (or both: ``"0-3,8"``) into a list of seeds."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-"))
                seeds.extend(range(lo, hi + 1))
            else:
                seeds.append(int(part))
    except ValueError:
        raise NmGymError(f'--seeds must look like "0-7" or "0,3,5", got {text!r}') from None
    return seeds


def parse_config(text: str) -> dict[str, Any]:
    """``--config``: a JSON object of config fields.

    Raises:
        NmGymError: not JSON, or not an object, naming the text.
    """
    try:
        config = json.loads(text)
    except json.JSONDecodeError as exc:
        raise NmGymError(f"--config is not valid JSON ({exc}): {text!r}") from None
    if not isinstance(config, dict):
        raise NmGymError(f"--config must be a JSON object of config fields, got {text!r}")
    return config


def format_summary(doc: Mapping[str, Any]) -> str:
    """A Markdown table of the rows and the aggregates."""
    refs = doc["references"]
    lines = ["| seed | distance [m] | peak torque [N m] | under cap | training episodes over cap | wall [s] | steps |", "|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        v = r["violations"]
        lines.append(
            f"| {r['seed']} | {r['distance_m']:.3f} | {r['peak_joint_torque_nm']:.4f} | {r['under_cap']} | "
            f"{v['training_episodes_over_cap']}/{v['training_episodes']} | {r['wall_s']:.0f} | {r['steps']} |"
        )
    lines.append("")
    lines.append(
        f"NM-3 {refs['NM-3_m']:.3f} m; NM-p* {refs['NM-p*_m'] if refs['NM-p*_m'] is None else round(refs['NM-p*_m'], 3)} m; ceiling {refs['ceiling_m']}"
        + (f"; the search's schedule (the base at full gain) {refs['search_m']:.3f} m" if refs.get("search_m") else "")
    )
    for name, agg in doc["aggregates"].items():
        if isinstance(agg, dict):
            lines.append(
                f"{name}: IQM {agg['iqm']:.3f} [{agg['iqm_ci'][0]:.3f}, {agg['iqm_ci'][1]:.3f}], "
                f"mean {agg['mean']:.3f} [{agg['mean_ci'][0]:.3f}, {agg['mean_ci'][1]:.3f}] (95 % CI, n = {agg['n']})"
            )
    lines.append(f"seeds under the cap: {doc['aggregates']['seeds_under_cap']}/{len(doc['rows'])}; default seed {doc['default_seed']}")
    return "\n".join(lines)


def show_results(parser: argparse.ArgumentParser, path_text: str, format_fn: Callable[[Mapping[str, Any]], str], kind: str) -> int:
    """``--show``: print ``format_fn`` of a results JSON; a missing or foreign file is a parser error naming it."""
    path = Path(path_text)
    if not path.is_file():
        parser.error(f"--show: no results file {str(path)!r}")
    try:
        print(format_fn(json.loads(path.read_text())))
    except (ValueError, KeyError, TypeError) as exc:  # bad JSON or text, or another file's keys
        parser.error(f"--show: {str(path)!r} is not a {kind} results file ({type(exc).__name__}: {exc})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The command line of ``python -m nm_gym.train.protocol``."""
    d = ProtocolSettings()
    p = argparse.ArgumentParser(prog="python -m nm_gym.train.protocol", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0-7", help="seeds: a range 0-7 or a list 0,3,5")
    p.add_argument("--algo", default=d.algo, help="ppo, sac or ars (sb3-contrib's ARS)")
    p.add_argument("--total-timesteps", type=int, default=d.total_timesteps, help="env steps per seed (0: the algorithm's config default)")
    p.add_argument("--config", default=json.dumps(DEFAULT_CONFIG), help="config fields on top of the algorithm's config defaults, as JSON")
    p.add_argument("--workers", type=int, default=d.workers, help="seeds at once (local backend)")
    p.add_argument("--backend", choices=BACKENDS, default=d.backend, help="local process pool or Ray tasks")
    p.add_argument("--address", default=d.address, help="Ray cluster address (empty: local ray.init())")
    p.add_argument("--runs-dir", default=d.runs_dir, help="parent of the seeds' run directories")
    p.add_argument("--out", default=d.out, help="results JSON")
    p.add_argument("--figure", default=d.figure, help="figure PNG ('' for none)")
    p.add_argument("--agents-dir", default=d.agents_dir, help="copy each seed's final model here ('' for nowhere)")
    p.add_argument("--n-resamples", type=int, default=d.n_resamples, help="bootstrap resamples")
    p.add_argument("--no-ceiling", dest="ceiling", action="store_false", help="skip the time-optimal ceiling")
    p.add_argument("--no-nm-power", dest="nm_power", action="store_false", help="skip NM-p*")
    p.add_argument("--show", default="", help="only print the table of an existing results JSON (e.g. results/rl_protocol.json)")
    p.add_argument("--plot", default="", help="with --show: also redraw that results file's figure into this PNG")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry; returns 0, or exits 2 on bad input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.plot and not args.show:
        parser.error("--plot redraws the figure of a results file: give the file with --show")
    if args.show:
        code = show_results(parser, args.show, format_summary, "protocol")
        if args.plot:
            print(f"wrote {plot(json.loads(Path(args.show).read_text()), args.plot)}")
        return code
    try:
        settings = ProtocolSettings(
            seeds=parse_seeds(args.seeds),
            total_timesteps=args.total_timesteps,
            config=parse_config(args.config),
            algo=args.algo,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            runs_dir=args.runs_dir,
            out=args.out,
            figure=args.figure,
            agents_dir=args.agents_dir,
            n_resamples=args.n_resamples,
            ceiling=args.ceiling,
            nm_power=args.nm_power,
        )
        doc = run_protocol(settings)
    except NmGymError as exc:
        parser.error(str(exc))
    print(format_summary(doc))
    print(f"wrote {settings.out}" + (f", {settings.figure}" if settings.figure else "") + (f", {settings.agents_dir}/" if settings.agents_dir else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
