"""Output paths and results files of the command lines.

A command that would fail to write its results only after minutes of work is checked up
front (:func:`check_output_file`, :func:`check_output_dir`): the path must be non-empty,
of the right kind (directory or file) where it exists, and its nearest existing ancestor
a writable directory; an existing one is replaced only with ``--force``
(:func:`refuse_existing`). Results are written atomically (:func:`atomic_write_text`) at a
stated precision with their provenance (:func:`write_results`).
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import platform
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from nm_gym.errors import NmGymError


def _nearest_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path(".")


def check_output_dir(name: str, path: str | os.PathLike[str]) -> Path:
    """``path`` as a directory the command can create or write into.

    Args:
        name: the option, for the message (e.g. ``"--out"``).
        path: the directory; it need not exist yet.

    Raises:
        NmGymError: empty, an existing non-directory, or under a non-directory or an
            unwritable directory.
    """
    text = os.fspath(path)
    if not text.strip():
        raise NmGymError(f"{name} must name a directory, got {text!r}")
    out = Path(text)
    if out.exists() and not out.is_dir():
        raise NmGymError(f"{name} {text!r} exists and is not a directory")
    _check_ancestor(name, text, out if out.exists() else _nearest_existing(out.parent))
    return out


def check_output_file(name: str, path: str | os.PathLike[str]) -> Path:
    """``path`` as a file the command can create or overwrite.

    Args:
        name: the option, for the message (e.g. ``"--json"``).
        path: the file; it need not exist yet.

    Raises:
        NmGymError: empty, an existing directory, or under a non-directory or an
            unwritable directory.
    """
    text = os.fspath(path)
    if not text.strip():
        raise NmGymError(f"{name} must name a file, got {text!r}")
    out = Path(text)
    if out.is_dir():
        raise NmGymError(f"{name} {text!r} is a directory, not a file")
    if out.exists() and not os.access(out, os.W_OK):
        raise NmGymError(f"{name} {text!r} exists and is not writable")
    _check_ancestor(name, text, _nearest_existing(out.parent))
    return out


def _check_ancestor(name: str, text: str, ancestor: Path) -> None:
    if not ancestor.is_dir():
        raise NmGymError(f"{name} {text!r} cannot be created: {str(ancestor)!r} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise NmGymError(f"{name} {text!r} cannot be written: {str(ancestor)!r} is not writable")
    # os.access says yes to root everywhere (and a read-only mount may still refuse): try it.
    try:
        with tempfile.TemporaryFile(dir=ancestor):
            pass
    except OSError as exc:
        raise NmGymError(f"{name} {text!r} cannot be written: {str(ancestor)!r} refuses a new file ({exc.strerror})") from exc


# -- writing results: nothing lost, nothing churned ------------------------------------------------
def refuse_existing(name: str, path: str | os.PathLike[str], force: bool) -> None:
    """Refuse to replace an existing file or directory unless ``force``.

    Raises:
        NmGymError: ``path`` exists and ``force`` is False (the message says how to replace it).
    """
    if not force and Path(os.fspath(path)).exists():
        raise NmGymError(f"{name} {os.fspath(path)!r} exists; pass --force to replace it")


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same directory and a rename.

    A reader sees the old file or the new one, never half of one, and an interrupted write
    leaves the old file as it was.
    """
    out = Path(os.fspath(path))
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it 0600; a results file is as open() would make it
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def round_floats(value: Any, significant_digits: int) -> Any:
    """``value`` with every float rounded to ``significant_digits`` significant digits (containers walked)."""
    if isinstance(value, float):
        if not math.isfinite(value) or value == 0.0:
            return value
        return float(f"{value:.{significant_digits}g}")
    if isinstance(value, dict):
        return {k: round_floats(v, significant_digits) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [round_floats(v, significant_digits) for v in value]
    return value


# The packages whose versions a results file records (distribution names).
PROVENANCE_PACKAGES: tuple[str, ...] = ("nm-gym", "mujoco", "numpy", "scipy", "gymnasium", "toppra", "stable-baselines3", "sb3-contrib", "torch")


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo``; ``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance() -> dict[str, Any]:
    """Where a result came from: Python, the platform, the CPU and the versions of :data:`PROVENANCE_PACKAGES`."""
    versions: dict[str, str | None] = {}
    for name in PROVENANCE_PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return {"python": platform.python_version(), "platform": platform.platform(), "cpu": cpu_name(), "versions": versions}


def results_body(doc: Mapping[str, Any], significant_digits: int) -> dict[str, Any]:
    """A results document as :func:`write_results` writes it, provenance aside: floats rounded, the precision recorded."""
    body = round_floats({k: v for k, v in doc.items() if k != "provenance"}, significant_digits)
    body["precision_significant_digits"] = significant_digits
    return body


def results_unchanged(path: str | os.PathLike[str], doc: Mapping[str, Any], significant_digits: int) -> bool:
    """Whether ``path`` already holds ``doc``'s results at that precision (provenance aside); False for a missing or unreadable file."""
    out = Path(os.fspath(path))
    if not out.is_file():
        return False
    try:
        old = json.loads(out.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return isinstance(old, dict) and {k: v for k, v in old.items() if k != "provenance"} == results_body(
        doc, significant_digits
    )


def write_results(path: str | os.PathLike[str], doc: dict[str, Any], significant_digits: int) -> bool:
    """Write a results document at a stated precision, with its provenance, unless it would not change.

    Floats are rounded to ``significant_digits`` (the document records the precision); the
    ``provenance`` key (:func:`provenance`) says which machine and versions produced it.
    If ``path`` already holds the same results at that precision (provenance aside,
    :func:`results_unchanged`), it is left untouched, so a rerun on another machine that
    reproduces the results leaves a clean tree and keeps the provenance of the machine that
    first wrote them.

    Returns:
        Whether the file was written.
    """
    if results_unchanged(path, doc, significant_digits):
        return False
    body = results_body(doc, significant_digits)
    atomic_write_text(path, json.dumps({**body, "provenance": provenance()}, indent=1) + "\n")
    return True
