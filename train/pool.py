"""A local process pool that dies with the run: the experiment's seeds and the sensitivity's runs.

Workers are spawned (a fresh interpreter each: no state forked from the parent, torch's
threads set per worker). On an error, Ctrl-C or SIGTERM the pool is terminated, so no
worker goes on training or writing after the command has ended.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Mapping, Sequence
from multiprocessing import get_context
from typing import Any


def run_pool(
    fn: Callable[[Mapping[str, Any], Any], dict[str, Any]],
    payload: Mapping[str, Any],
    items: Sequence[Any],
    workers: int,
    progress: Callable[[dict[str, Any]], None],
    one_per_process: bool = True,
) -> list[dict[str, Any]]:
    """``fn(payload, item)`` for every item on ``workers`` spawned processes; results in completion order.

    Args:
        fn: a module-level function of plain (picklable) arguments.
        payload: what every call gets (plain JSON-like values).
        items: one call each.
        workers: processes at once (at most one per item).
        progress: called with each result as it arrives.
        one_per_process: a fresh process per item (training: nothing carries over between
            seeds); else the workers keep their caches between items.
    """
    results: list[dict[str, Any]] = []
    pool = get_context("spawn").Pool(
        processes=max(1, min(workers, len(items))), maxtasksperchild=1 if one_per_process else None
    )
    previous = _raise_on_sigterm()
    try:
        for result in pool.imap_unordered(_call, [(fn, dict(payload), item) for item in items]):
            results.append(result)
            progress(result)
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return results


def _call(args: tuple[Callable[[Mapping[str, Any], Any], dict[str, Any]], dict[str, Any], Any]) -> dict[str, Any]:
    fn, payload, item = args
    return fn(payload, item)


def _raise_on_sigterm() -> Any:
    """Turn SIGTERM into KeyboardInterrupt (main thread only); returns the previous handler, or None."""

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread
        return None
