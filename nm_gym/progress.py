"""Progress bars of the long commands: tqdm where it is installed, nothing otherwise.

tqdm comes with the ``train`` extra (SB3's progress bar), not with the core or ``baselines``:
this module holds the one guard for it, so a command runs the same without it
(:data:`HAVE_TQDM` says which; ``nm-gym soak`` then counts on stderr, the others are silent).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from types import TracebackType
from typing import Any, TypeVar

try:
    from tqdm import tqdm
except ImportError:  # the optional extra: no bar
    tqdm = None

HAVE_TQDM = tqdm is not None

T = TypeVar("T")


class _NoBar:
    """Stands in for a tqdm bar: the same calls, no output."""

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None, tb: TracebackType | None) -> None:
        return None

    def update(self, n: int = 1) -> None:
        pass

    def set_postfix_str(self, text: str) -> None:
        pass

    def set_postfix(self, **kwargs: Any) -> None:
        pass


def progress_bar(*, total: int, desc: str, unit: str, enabled: bool = True) -> Any:
    """A tqdm bar (a context manager with ``update``, ``set_postfix_str``, ``set_postfix``), or a silent stand-in."""
    if not enabled or tqdm is None:
        return _NoBar()
    return tqdm(total=total, desc=desc, unit=unit)


def progress_iter(items: Iterable[T], *, total: int, desc: str, unit: str, enabled: bool = True) -> Iterator[T]:
    """``items`` with a progress bar (tqdm's) where it is installed and ``enabled``."""
    with progress_bar(total=total, desc=desc, unit=unit, enabled=enabled) as bar:
        for item in items:
            yield item
            bar.update(1)
