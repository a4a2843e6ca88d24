"""``nm-gym bench``: steps per second per core of the env and its vector env, next to Gymnasium's Pusher-v5 and Reacher-v5.

Run ``nm-gym bench`` (or ``python -m nm_gym.benchmark``; needs the ``bench`` extra for
Gymnasium's MuJoCo envs). In one process it builds every configuration, then runs them in
interleaved rounds (each configuration once per round, so a slow spell of a shared machine
hits them alike) and reports the median over the rounds:

* the single env, ``gym.make("nm_gym/PA10CircleTracking-v1")``;
* its vector env, ``gym.make_vec(..., vectorization_mode="vector_entry_point")``, at each
  batch size N, with numpy (the default) and, where numba is installed, the compiled step
  (``accelerator="numba"``);
* Pusher-v5 and Reacher-v5, single (``gym.make``) and ``gym.make_vec(...,
  vectorization_mode="sync")`` at the same N;
* any workload registered with :func:`register_workload` (the hook for the training step
  of a recipe on the single and the vector env).

Every configuration runs ``--steps`` sub-env steps per round (a batch of N counts N steps
per call) and autoresets its episodes, so resets count at their natural rate. Our envs get
smooth random actions (a random walk per sub-env, so the command changes every step and
the boundary sample of the tracking loop is active); Pusher and Reacher uniform random
actions. "Per core": a rate is sub-env steps per second of this process's CPU time
(``time.process_time``), which a machine whose other cores, or whose turns on this core, go
to other jobs does not inflate.

After the table: the ratios the issue's targets name (the vector env at N = 64 over the
single env, and over Pusher-v5's sync vector env at N = 64), the resident memory of a fresh
interpreter holding an N = ``--memory`` batch (its peak resident set size, next to the same
interpreter with the imports alone and, for numba, with numba imported too), and numba's
first call (its compile, or its load from numba's on-disk cache).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import math
import subprocess
import sys
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

import nm_gym
from nm_gym.benchmarks import CONFIGURABLE_ENV_ID
from nm_gym.errors import NmGymError, int_argument
from nm_gym.outputs import check_output_file, refuse_existing, write_results
from nm_gym.timing import ACTION_STEPS, Workload, median_rates, single_env_workload, smooth_actions
from nm_gym.vector import default_accelerator

nm_gym.require_extra("bench", __name__)  # Gymnasium's Pusher-v5 and Reacher-v5 need imageio

DEFAULT_SIZES: tuple[int, ...] = (1, 8, 64, 256)
GYM_MUJOCO_IDS: tuple[str, ...] = ("Pusher-v5", "Reacher-v5")
# The targets compare at this batch size.
TARGET_NUM_ENVS = 64
TARGET_X_SINGLE = 10.0  # the vector env over the single env
TARGET_X_PUSHER_SYNC = 5.0  # the vector env over Pusher-v5's sync vector env
TARGET_MEMORY_MB = 200.0  # a 256-env batch, resident
# Bounds on the options: what keeps a run to minutes and its memory to a few GB.
MAX_STEPS = 1_000_000
MAX_ROUNDS = 100
MAX_NUM_ENVS = 4096
MAX_SIZES = 8
# Significant digits of the --json file's floats (timings: three are already more than they hold).
BENCH_FILE_DIGITS = 4

_WORKLOADS: dict[str, tuple[int, Callable[[], Workload]]] = {}


def register_workload(name: str, factory: Callable[[], Workload], num_envs: int = 1) -> None:
    """Add a row to the table of every later run: the hook for "the training step of a recipe on the old and the new env".

    ``factory()`` builds the workload once per run (untimed, before the rounds); the
    workload does one unit of work (e.g. one training iteration) and returns the env steps
    it took. Each round calls it until ``--steps`` steps are done (at least once) and times
    it in CPU time like every other row, so its rate is env steps per second per core and
    its ratio is over the single env's.

    Args:
        name: the row's name in the table (unique).
        factory: builds the workload.
        num_envs: the envs it steps per call (the table's N column; 1 for a single env).

    Raises:
        NmGymError: an empty or taken name, or a factory that is not callable.
    """
    if not isinstance(name, str) or not name.strip() or name in _WORKLOADS:
        raise NmGymError(f"a workload needs a new non-empty name, got {name!r} (taken: {sorted(_WORKLOADS)})")
    if not callable(factory):
        raise NmGymError(f"a workload's factory must be callable, got {factory!r}")
    _WORKLOADS[name] = (int(num_envs), factory)


# Installed packages add rows through this entry-point group: each entry is a function
# taking register_workload (nm_gym.train adds its ARS recipe's training step on the old and
# the new env: pyproject.toml). The core names no higher layer; a plugin whose extra is
# missing is skipped with a note.
PLUGIN_GROUP = "nm_gym.bench"


def load_plugins() -> list[str]:
    """Call every ``nm_gym.bench`` entry point with :func:`register_workload`; the names of those that loaded."""
    loaded = []
    for entry in importlib.metadata.entry_points(group=PLUGIN_GROUP):
        try:
            plugin = entry.load()
        except ModuleNotFoundError as exc:  # its extra is not installed (MissingExtraError is one)
            print(f"bench: skipping {entry.name} ({exc})", file=sys.stderr)
            continue
        plugin(register_workload)
        loaded.append(entry.name)
    return loaded


@dataclass(frozen=True)
class Row:
    """One configuration's speed (medians over the rounds).

    Attributes:
        name: what ran (``"PA10CircleTracking-v1"``, ``"vector (numpy)"``, ``"Pusher-v5 sync"`` ...).
        num_envs: sub-envs per call (1 for a single env).
        steps_per_s: sub-env steps per second of CPU time (per core).
        us_per_step: microseconds of CPU time per sub-env step.
        x_single: ``steps_per_s`` over the single env's.
    """

    name: str
    num_envs: int
    steps_per_s: float
    us_per_step: float
    x_single: float


# -- the configurations ---------------------------------------------------------------------------
def vector_env_workload(envs: gym.vector.VectorEnv, actions: NDArray[Any]) -> Workload:
    """One step of a vector env per call (``num_envs`` sub-env steps; it autoresets by itself)."""
    envs.reset(seed=0)
    n, k = envs.num_envs, [0]

    def step() -> int:
        envs.step(actions[k[0] % len(actions)])
        k[0] += 1
        return n

    return step


def _random_actions(space: gym.Space, steps: int = ACTION_STEPS) -> NDArray[Any]:
    space.seed(0)
    return np.stack([space.sample() for _ in range(steps)])


def configurations(sizes: Sequence[int], accelerators: Sequence[str]) -> dict[str, tuple[int, Callable[[], Workload]]]:
    """Every row's ``(num_envs, factory)``, in the table's order (our single env first)."""
    out: dict[str, tuple[int, Callable[[], Workload]]] = {}
    ours = CONFIGURABLE_ENV_ID.split("/")[-1]
    out[ours] = (1, lambda: single_env_workload(gym.make(CONFIGURABLE_ENV_ID), smooth_actions(1)[:, 0]))
    for accelerator in accelerators:
        for n in sizes:
            out[f"vector ({accelerator})|{n}"] = (n, _our_vector_factory(n, accelerator))
    for env_id in GYM_MUJOCO_IDS:
        out[env_id] = (1, _gym_single_factory(env_id))
        for n in sizes:
            out[f"{env_id} sync|{n}"] = (n, _gym_sync_factory(env_id, n))
    return out


def _our_vector_factory(n: int, accelerator: str) -> Callable[[], Workload]:
    def make() -> Workload:
        envs = gym.make_vec(
            CONFIGURABLE_ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", accelerator=accelerator
        )
        return vector_env_workload(envs, smooth_actions(n))

    return make


def _gym_single_factory(env_id: str) -> Callable[[], Workload]:
    def make() -> Workload:
        env = gym.make(env_id)
        return single_env_workload(env, _random_actions(env.action_space))

    return make


def _gym_sync_factory(env_id: str, n: int) -> Callable[[], Workload]:
    def make() -> Workload:
        envs = gym.make_vec(env_id, num_envs=n, vectorization_mode="sync")
        return vector_env_workload(envs, _random_actions(envs.action_space))

    return make


# -- timing -------------------------------------------------------------------------------------------
def measure(
    configs: dict[str, tuple[int, Callable[[], Workload]]],
    *,
    steps: int,
    rounds: int,
    progress: Callable[[str], None] | None = None,
) -> list[Row]:
    """Build every configuration, warm each up (one call: numba's load or compile), then time them in interleaved rounds.

    Returns:
        One row per configuration, in ``configs``' order; the first is the reference of ``x_single``.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Gymnasium's MuJoCo envs warn about their own options
        works = {}
        for name, (_, factory) in configs.items():
            works[name] = factory()
            works[name]()
    medians = median_rates(works, steps=steps, rounds=rounds, progress=progress)
    reference = next(iter(medians.values()))
    return [
        Row(name.split("|")[0], configs[name][0], rate, 1e6 / rate, rate / reference) for name, rate in medians.items()
    ]


def ratios(rows: Sequence[Row], num_envs: int = TARGET_NUM_ENVS) -> dict[str, float]:
    """The targets' ratios at ``num_envs``: each vector row over the single env and over Pusher-v5's sync row."""
    by = {(r.name, r.num_envs): r for r in rows}
    pusher = by.get(("Pusher-v5 sync", num_envs))
    out: dict[str, float] = {}
    for r in rows:
        if r.name.startswith("vector (") and r.num_envs == num_envs:
            out[f"{r.name}, N = {num_envs} / single env"] = r.x_single
            if pusher is not None:
                out[f"{r.name}, N = {num_envs} / Pusher-v5 sync, N = {num_envs}"] = r.steps_per_s / pusher.steps_per_s
    return out


# -- memory and numba's first call ---------------------------------------------------------------------
_PROBE = """
import json, sys, time
def peak_mb():
    with open("/proc/self/status") as f:  # VmHWM: this process's peak since its exec
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024.0
import numpy as np
import nm_gym
from nm_gym.params import EnvParams
from nm_gym.vector import PA10CircleTrackingVectorEnv
out = {"imports_mb": peak_mb()}
n, accelerator = int(sys.argv[1]), sys.argv[2]
if accelerator == "numba":
    start = time.perf_counter()
    import numba
    out["numba_import_s"], out["numba_import_mb"] = time.perf_counter() - start, peak_mb()
env = PA10CircleTrackingVectorEnv.from_params(n, EnvParams(), accelerator=accelerator)
env.reset(seed=0)
rng = np.random.default_rng(0)
actions = np.clip(-0.8 + np.cumsum(rng.normal(0.0, 0.025, size=(64, n, 1)), axis=0), -1.0, 1.0).astype(np.float32)
out["before_first_step_mb"] = peak_mb()
start = time.perf_counter()
env.step(actions[0])
out["first_step_s"] = time.perf_counter() - start
out["after_first_step_mb"] = peak_mb()
if accelerator == "numba":
    from nm_gym.vector import _numba_kernels as kernels
    stats = [kernels.advance_exact.stats, kernels.finish_step.stats]
    out["numba_cache_hits"] = sum(sum(s.cache_hits.values()) for s in stats)
    out["numba_cache_misses"] = sum(sum(s.cache_misses.values()) for s in stats)
for k in range(200):
    env.step(actions[k % 64])
out["peak_mb"] = peak_mb()
print(json.dumps(out))
"""


def memory_probe(num_envs: int, accelerator: str) -> dict[str, Any]:
    """A fresh interpreter holding a ``num_envs`` batch after 200 steps: its peak resident MB, with the imports alone,
    with numba imported (``accelerator="numba"``), and the first step's time (numba: compile or cache load, and which)."""
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, str(num_envs), accelerator], capture_output=True, text=True, check=False
    )
    if proc.returncode != 0:
        raise NmGymError(f"the memory probe ({accelerator}, N = {num_envs}) failed: {proc.stderr.strip()[-500:]}")
    doc: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return {"num_envs": num_envs, **doc}


# -- output -------------------------------------------------------------------------------------------
def format_table(rows: Sequence[Row]) -> str:
    """The rows as a Markdown table."""
    lines = [
        "| configuration | N | sub-env steps/s per core | us per sub-env step | x single env |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(f"| {r.name} | {r.num_envs} | {r.steps_per_s:,.0f} | {r.us_per_step:.1f} | {r.x_single:.2f} |")
    return "\n".join(lines)


def format_memory(memory: dict[str, dict[str, Any]]) -> list[str]:
    lines = []
    for accelerator, m in memory.items():
        verdict = "under" if m["peak_mb"] <= TARGET_MEMORY_MB else "over"
        line = f"resident memory ({accelerator}), N = {m['num_envs']}: {m['peak_mb']:.0f} MB peak, {verdict} the {TARGET_MEMORY_MB:.0f} MB target (imports alone: {m['imports_mb']:.0f} MB"
        if "numba_import_mb" in m:
            line += (
                f"; numba's import {m['numba_import_mb'] - m['imports_mb']:.0f} MB, its compiled step loaded at the first"
                f" step {m['after_first_step_mb'] - m['before_first_step_mb']:.0f} MB"
            )
        lines.append(line + ")")
        if "numba_cache_hits" in m:
            how = "loaded from numba's cache" if m["numba_cache_misses"] == 0 else "compiled (no cached machine code)"
            lines.append(
                f"numba's first step, N = {m['num_envs']}: {m['first_step_s']:.2f} s, {how}; numba's import {m['numba_import_s']:.2f} s"
            )
    return lines


def build_parser() -> argparse.ArgumentParser:
    have_numba = default_accelerator() == "numba"
    parser = argparse.ArgumentParser(prog="nm-gym bench", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--steps",
        type=int_argument("--steps", 1, MAX_STEPS),
        default=4096,
        help=f"sub-env steps per configuration per round (default 4096, at most {MAX_STEPS})",
    )
    parser.add_argument(
        "--rounds",
        type=int_argument("--rounds", 1, MAX_ROUNDS),
        default=5,
        help=f"interleaved rounds, the median reported (default 5, at most {MAX_ROUNDS})",
    )
    parser.add_argument(
        "--sizes",
        type=int_argument("--sizes", 1, MAX_NUM_ENVS),
        nargs="+",
        default=list(DEFAULT_SIZES),
        help=f"batch sizes N (default {' '.join(map(str, DEFAULT_SIZES))}; at most {MAX_SIZES} sizes, each at most {MAX_NUM_ENVS})",
    )
    parser.add_argument(
        "--accelerators",
        nargs="+",
        choices=("numpy", "numba"),
        default=["numpy", "numba"] if have_numba else ["numpy"],
        help="the vector env's steps to time (default numpy, and numba where installed)",
    )
    parser.add_argument(
        "--memory",
        type=int_argument("--memory", 0, MAX_NUM_ENVS),
        default=256,
        help="N of the batch whose resident memory to measure in a fresh interpreter (default 256; 0: skip)",
    )
    parser.add_argument("--json", default="", help="also write the figures to this JSON file")
    parser.add_argument("--force", action="store_true", help="replace an existing --json file")
    parser.add_argument("--no-plugins", action="store_true", help=f"skip the rows installed packages add ({PLUGIN_GROUP} entry points: the training step)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Print the table, the targets' ratios and the memory figures; exit 2 on bad input."""
    parser = build_parser()
    args = parser.parse_args(argv)
    sizes = list(dict.fromkeys(args.sizes))
    accelerators = list(dict.fromkeys(args.accelerators))
    if len(sizes) > MAX_SIZES:
        parser.error(f"--sizes takes at most {MAX_SIZES} batch sizes, got {len(sizes)}")
    if "numba" in accelerators and default_accelerator() != "numba":
        parser.error("--accelerators numba needs numba: pip install 'nm-gym[fast]'")
    try:
        if args.json:
            check_output_file("--json", args.json)
            refuse_existing("--json", args.json, args.force)
    except NmGymError as exc:
        parser.error(str(exc))
    configs = configurations(sizes, accelerators)
    if not args.no_plugins:
        load_plugins()
    for name, (n, factory) in _WORKLOADS.items():
        configs[name] = (n, factory)
    rows = measure(configs, steps=args.steps, rounds=args.rounds, progress=lambda text: print(text, file=sys.stderr))
    print(
        f"steps per second per core (CPU time; median of {args.rounds} rounds x {args.steps} sub-env steps, one process):"
    )
    print(format_table(rows))
    targets = ratios(rows)
    if targets:
        print()
    for name, value in targets.items():
        target = TARGET_X_SINGLE if name.endswith("single env") else TARGET_X_PUSHER_SYNC
        print(f"{name}: {value:.2f}x (target {target:g}x: {'met' if value >= target else 'not met'})")
    memory: dict[str, dict[str, Any]] = {}
    if args.memory:
        memory = {a: memory_probe(args.memory, a) for a in accelerators}
        print()
        print("\n".join(format_memory(memory)))
    if args.json:
        doc = {
            "settings": {
                "steps": args.steps,
                "rounds": args.rounds,
                "sizes": sizes,
                "accelerators": accelerators,
                "memory": args.memory,
            },
            "rows": [asdict(r) for r in rows],
            "ratios": targets,
            "memory": memory,
        }
        write_results(args.json, doc, BENCH_FILE_DIGITS)
        print(f"wrote {args.json}")
    return 0 if all(math.isfinite(r.steps_per_s) for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
