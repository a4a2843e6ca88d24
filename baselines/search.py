"""Black-box search over a low-dimensional state-based schedule: the random-search sanity baseline.

Mania, Guy, Recht, "Simple random search of static linear policies is competitive for
reinforcement learning" (NeurIPS 2018) hold RL to this: a derivative-free search over a
small policy class, one number per episode. Ours searches the schedule of
:class:`~nm_gym.policies.PhaseModulatedNMPower`,

    ``qdot* = k sgn(det J) |det J|^(1-p) exp(sum_{j=1..J} a_j cos(j q*) + b_j sin(j q*))``,

``2 + 2 J`` numbers ``theta = (log k, p, a_1, b_1, ..., a_J, b_J)`` (``p`` clipped to [0, 1]),
with the cross-entropy method (CEM; Rubinstein 1999, as in Szita & Lorincz 2006 for
RL): each generation draws ``population`` parameter vectors from a diagonal Gaussian,
runs one episode each, and refits mean and spread to the best ``elite_fraction`` of them.

The score of an episode is its distance (Metres) if it is *feasible*: it ran the whole
duration without any of the env's limits and its peak joint torque is at most the cap
(CS-1's peak torque by default); otherwise ``-1 - max(peak / cap - 1, 0)``, below any
feasible episode. The search starts from NM-p at ``p = 0.5`` with ``k`` giving CS-1's
start rate, and the Fourier terms at 0, or from a given NM-p (``--initial-k``,
``--initial-p``: a warm start, e.g. at NM-p*). The env is deterministic, so the best feasible
episode seen is the search's result; nothing is re-run or tuned afterwards.

Command line (tqdm progress, JSON result)::

    python -m nm_gym.baselines.search --budget 600 --seed 0 --out results/search.json
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from nm_gym.baselines.calibrate import initial_k_guess
from nm_gym.benchmarks import STUDY_CS_RATE_RAD_S
from nm_gym.errors import NmGymError
from nm_gym.outputs import check_output_file, refuse_existing, write_results
from nm_gym.policies import ConstantSpeed, PhaseModulatedNMPower
from nm_gym.progress import progress_bar
from nm_gym.rollout import EpisodeMetrics, make_env, parse_env_kwargs, rollout

# Bounds of the sizes (a search of MAX_BUDGET episodes takes about 4 hours).
MAX_BUDGET = 100_000
MAX_POPULATION = 10_000
MAX_FOURIER = 32
# Significant digits of the output JSON: a run's figures move by ~1e-12 relative between machines.
JSON_DIGITS = 10


@dataclass
class SearchSettings:
    """One search (saved in the output JSON).

    Attributes:
        budget: episodes in all (the CS-1 reference run for the default cap not counted), >= population.
        seed: the search's random seed (numpy ``default_rng``).
        n_fourier: ``J``, Fourier terms of the path phase (0: NM-p alone).
        population: episodes per generation (>= 2).
        elite_fraction: share of each generation the distribution is refitted to.
        initial_std: the first generation's spread of every parameter (log k, p, a_j, b_j).
        min_std: a floor on the spread (keeps the search exploring).
        initial_k: the first generation's mean ``k`` ((rad/s) / m^(3 (1 - p))); ``None``:
            the ``k`` giving CS-1's start rate at ``initial_p``.
        initial_p: the first generation's mean ``p`` in [0, 1].
        cap_nm: the peak torque cap (N m); ``None``: CS-1's in this env.
        env_kwargs: env keyword arguments (empty: the study's settings).
        out: where to write the result JSON, if anywhere.
    """

    budget: int = 600
    seed: int = 0
    n_fourier: int = 2
    population: int = 20
    elite_fraction: float = 0.25
    initial_std: float = 0.3
    min_std: float = 0.02
    initial_k: float | None = None
    initial_p: float = 0.5
    cap_nm: float | None = None
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    out: Path | None = None

    def __post_init__(self) -> None:
        for name, low, high in (("budget", 1, MAX_BUDGET), ("population", 2, MAX_POPULATION), ("n_fourier", 0, MAX_FOURIER)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise NmGymError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
        if self.budget < self.population:
            raise NmGymError(f"budget ({self.budget}) must be at least one generation (population {self.population})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise NmGymError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (isinstance(self.elite_fraction, (int, float)) and 0.0 < self.elite_fraction <= 0.5):
            raise NmGymError(f"elite_fraction must lie in (0, 0.5], got {self.elite_fraction!r}")
        for name in ("initial_std", "min_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise NmGymError(f"{name} must be a positive finite number, got {value!r}")
        if self.initial_k is not None and not (
            isinstance(self.initial_k, (int, float)) and math.isfinite(self.initial_k) and self.initial_k > 0.0
        ):
            raise NmGymError(f"initial_k must be None or a positive finite number, got {self.initial_k!r}")
        if not (isinstance(self.initial_p, (int, float)) and 0.0 <= self.initial_p <= 1.0):
            raise NmGymError(f"initial_p must lie in [0, 1], got {self.initial_p!r}")
        if self.cap_nm is not None and not (
            isinstance(self.cap_nm, (int, float)) and math.isfinite(self.cap_nm) and self.cap_nm > 0.0
        ):
            raise NmGymError(f"cap_nm must be None or a positive finite number (N m), got {self.cap_nm!r}")

    @property
    def dim(self) -> int:
        """Parameters searched: log k, p and the Fourier pairs."""
        return 2 + 2 * self.n_fourier

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        out = asdict(self)
        out["out"] = None if self.out is None else str(self.out)
        return out


def policy_of(theta: NDArray[np.float64], env: Any) -> PhaseModulatedNMPower:
    """The schedule of ``theta = (log k, p, a_1, b_1, ..., a_J, b_J)`` with ``env``'s action mapping (``p`` clipped)."""
    theta = np.asarray(theta, dtype=np.float64)
    fourier = theta[2:].reshape(-1, 2)
    return PhaseModulatedNMPower.from_env(
        env, float(np.exp(theta[0])), float(np.clip(theta[1], 0.0, 1.0)), fourier[:, 0], fourier[:, 1]
    )


def score(metrics: EpisodeMetrics, cap_nm: float) -> float:
    """Distance (m) of a feasible episode; ``-1 - excess`` of an infeasible one (below any feasible)."""
    excess = metrics.peak_joint_torque_nm / cap_nm - 1.0
    if metrics.completed and excess <= 0.0:
        return metrics.distance_m
    return -1.0 - max(excess, 0.0)


@dataclass(frozen=True)
class SearchResult:
    """The search's outcome.

    Attributes:
        settings: the settings.
        cap_nm: the torque cap used (N m).
        best_theta: the best feasible parameters (log k, p, a_1, b_1, ...), or None if no
            episode was feasible.
        best_metrics: that episode's metrics, or None.
        n_episodes: episodes run (the budget).
        n_feasible: feasible episodes among them.
        wall_time_s: the search's wall time (Seconds).
        history: per generation, ``(best feasible distance so far, mean score)``.
    """

    settings: SearchSettings
    cap_nm: float
    best_theta: NDArray[np.float64] | None
    best_metrics: EpisodeMetrics | None
    n_episodes: int
    n_feasible: int
    wall_time_s: float
    history: list[tuple[float, float]]

    @property
    def best_distance_m(self) -> float | None:
        """The best feasible distance (Metres), or None."""
        return None if self.best_metrics is None else self.best_metrics.distance_m

    def to_dict(self) -> dict[str, Any]:
        """The output JSON."""
        theta = self.best_theta
        best: dict[str, Any] | None = None
        if theta is not None and self.best_metrics is not None:
            fourier = theta[2:].reshape(-1, 2)
            best = {
                "theta": theta.tolist(),
                "k": float(np.exp(theta[0])),
                "p": float(np.clip(theta[1], 0.0, 1.0)),
                "a": fourier[:, 0].tolist(),
                "b": fourier[:, 1].tolist(),
                **self.best_metrics.to_dict(),
            }
        return {
            "method": "cross-entropy method over PhaseModulatedNMPower (log k, p, a_j, b_j)",
            "settings": self.settings.to_dict(),
            "cap_nm": self.cap_nm,
            "best_distance_m": self.best_distance_m,
            "best": best,
            "n_episodes": self.n_episodes,
            "n_feasible": self.n_feasible,
            "wall_time_s": self.wall_time_s,
            "history": [{"best_distance_m": b, "mean_score": s} for b, s in self.history],
        }


def run_search(settings: SearchSettings, *, progress: bool = True) -> SearchResult:
    """Run the CEM search of ``settings`` (deterministic given ``settings.seed``).

    Args:
        settings: the search settings.
        progress: show a tqdm bar over episodes (when tqdm is installed).

    Raises:
        NmGymError: bad env kwargs.
    """
    start = time.perf_counter()
    rng = np.random.default_rng(settings.seed)
    env = make_env(settings.env_kwargs)
    try:
        cap = settings.cap_nm
        if cap is None:
            cap = rollout(env, ConstantSpeed.from_env(env, STUDY_CS_RATE_RAD_S)).metrics.peak_joint_torque_nm
        mean = np.zeros(settings.dim)
        k0 = settings.initial_k if settings.initial_k is not None else initial_k_guess(env, STUDY_CS_RATE_RAD_S, settings.initial_p)
        mean[0], mean[1] = math.log(k0), settings.initial_p
        std = np.full(settings.dim, settings.initial_std)
        n_elite = max(1, round(settings.elite_fraction * settings.population))
        best_score, best_theta, best_metrics = -math.inf, None, None
        n_done = n_feasible = 0
        history: list[tuple[float, float]] = []
        generations = settings.budget // settings.population
        with progress_bar(total=generations * settings.population, desc="search", unit="ep", enabled=progress) as bar:
            for _ in range(generations):
                thetas = mean + std * rng.standard_normal((settings.population, settings.dim))
                scores = np.empty(settings.population)
                for i, theta in enumerate(thetas):
                    metrics = rollout(env, policy_of(theta, env)).metrics
                    scores[i] = score(metrics, cap)
                    n_done += 1
                    if scores[i] >= 0.0:
                        n_feasible += 1
                        if scores[i] > best_score:
                            best_score, best_theta, best_metrics = scores[i], theta.copy(), metrics
                    bar.update(1)
                elite = thetas[np.argsort(-scores, kind="stable")[:n_elite]]
                mean = elite.mean(axis=0)
                std = np.maximum(elite.std(axis=0), settings.min_std)
                history.append((float(best_score) if best_metrics is not None else math.nan, float(scores.mean())))
                bar.set_postfix(best=f"{best_score:.4f} m" if best_metrics is not None else "-")
    finally:
        env.close()
    return SearchResult(
        settings, float(cap), best_theta, best_metrics, n_done, n_feasible, time.perf_counter() - start, history
    )


def best_schedule(path: str | Path) -> tuple[float, float, list[float], list[float]]:
    """``(k, p, a, b)`` of the best feasible schedule in a results JSON of :mod:`nm_gym.baselines.search`.

    Raises:
        NmGymError: the file is missing or unreadable, has no feasible schedule, or its
            ``p`` is outside [0, 1) (as the residual's ``power_p`` needs).
    """
    file = Path(path)
    try:
        best = json.loads(file.read_text())["best"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise NmGymError(f"search results {str(file)!r} is not a readable search results JSON ({type(exc).__name__}: {exc})") from None
    if not best:
        raise NmGymError(f"search results {str(file)!r} holds no feasible schedule")
    try:
        k, p, a, b = float(best["k"]), float(best["p"]), [float(x) for x in best["a"]], [float(x) for x in best["b"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise NmGymError(f"search results {str(file)!r}: its best schedule lacks k, p, a or b ({exc})") from None
    if not (math.isfinite(k) and k > 0.0 and 0.0 <= p < 1.0 and len(a) == len(b)):
        raise NmGymError(f"search results {str(file)!r}: need k > 0, p in [0, 1) and as many a as b, got k={k}, p={p}, a={a}, b={b}")
    return k, p, a, b


def run_best_schedule(path: str | Path, env_kwargs: Mapping[str, Any] | None = None, gain_fraction: float = 1.0) -> tuple[dict[str, Any], EpisodeMetrics]:
    """Run the best schedule of a search results file (``k`` x ``gain_fraction``) once in the env of ``env_kwargs``.

    Returns:
        ``({"k", "p", "a", "b"}, metrics)``: the schedule run and its episode.

    Raises:
        NmGymError: as :func:`best_schedule`, or bad env kwargs.
    """
    k, p, a, b = best_schedule(path)
    env = make_env(dict(env_kwargs or {}))
    try:
        metrics = rollout(env, PhaseModulatedNMPower.from_env(env, gain_fraction * k, p, a, b)).metrics
    finally:
        env.close()
    return {"k": gain_fraction * k, "p": p, "a": a, "b": b}, metrics


def build_parser() -> argparse.ArgumentParser:
    """The command's argument parser."""
    parser = argparse.ArgumentParser(
        prog="python -m nm_gym.baselines.search", description=(__doc__ or "").split("\n\n")[0]
    )
    d = SearchSettings()
    parser.add_argument("--budget", type=int, default=d.budget, help=f"episodes in all (at most {MAX_BUDGET}, default %(default)s)")
    parser.add_argument("--seed", type=int, default=d.seed, help="random seed (default %(default)s)")
    parser.add_argument("--fourier", type=int, default=d.n_fourier, help=f"Fourier terms J (at most {MAX_FOURIER}, default %(default)s)")
    parser.add_argument("--population", type=int, default=d.population, help=f"episodes per generation (2 to {MAX_POPULATION}, default %(default)s)")
    parser.add_argument("--initial-k", type=float, default=None, help="first generation's mean k (default: CS-1's start rate)")
    parser.add_argument("--initial-p", type=float, default=d.initial_p, help="first generation's mean p (default %(default)s)")
    parser.add_argument("--initial-std", type=float, default=d.initial_std, help="first generation's spread (default %(default)s)")
    parser.add_argument("--cap", type=float, default=None, help="peak torque cap (N m; default: CS-1's in this env)")
    parser.add_argument("--env-kwargs", default=None, help="JSON object of env keyword arguments")
    parser.add_argument("--out", default=None, help="write the result JSON here (checked before the run)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out file")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit code (2 on bad arguments)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        env_kwargs: Mapping[str, Any] = parse_env_kwargs(args.env_kwargs)
        settings = SearchSettings(
            budget=args.budget,
            seed=args.seed,
            n_fourier=args.fourier,
            population=args.population,
            initial_std=args.initial_std,
            initial_k=args.initial_k,
            initial_p=args.initial_p,
            cap_nm=args.cap,
            env_kwargs=dict(env_kwargs),
            out=None if args.out is None else check_output_file("--out", args.out),
        )
        if settings.out is not None:
            refuse_existing("--out", settings.out, args.force)
        make_env(settings.env_kwargs).close()  # reject bad env kwargs before any work
    except NmGymError as exc:
        parser.error(str(exc))
    result = run_search(settings, progress=not args.no_progress)
    best = result.to_dict()["best"]
    if best is None:
        print(f"no feasible episode in {result.n_episodes} episodes ({result.wall_time_s:.1f} s)")
    else:
        print(
            f"best feasible distance {best['distance_m']:.4f} m at peak torque {best['peak_joint_torque_nm']:.4f} N m "
            f"(cap {result.cap_nm:.4f} N m): k = {best['k']:.6g}, p = {best['p']:.4f}, a = "
            f"{[round(x, 4) for x in best['a']]}, b = {[round(x, 4) for x in best['b']]}"
        )
        print(
            f"episodes {result.n_episodes} ({result.n_feasible} feasible), wall time {result.wall_time_s:.1f} s, "
            f"seed {settings.seed}"
        )
    if settings.out is not None:
        try:
            write_results(settings.out, result.to_dict(), JSON_DIGITS)
        except OSError as exc:
            parser.error(f"cannot write --out {str(settings.out)!r}: {exc}")
        print(f"wrote {settings.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
