"""A command's results files, written so that a rerun that reproduces them changes nothing.

A command collects its outputs in a :class:`ResultSet` and writes them at the end:

* JSON documents at a stated precision (:func:`nm_gym.outputs.write_results`: floats rounded
  to significant digits, the provenance of the machine that first wrote them kept while the
  results do not change); :func:`round_keys` rounds the noisier keys coarser first;
* Markdown/text derived from the rounded documents, so that it changes only with them;
* PNG figures, redrawn only when the data they show changes: each PNG carries the SHA-256
  of its data (quantised to :data:`FIGURE_RESOLUTION` of each array's range, far below what
  a figure shows, far above the cross-machine spread of the runs) in a ``tEXt`` chunk, and
  no ``Software`` entry (so a matplotlib upgrade alone does not churn the files).

An existing file whose content would change is replaced only with ``--force``
(:meth:`ResultSet.changed` names them before anything is written); an existing file that
would not change is left as it is.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nm_gym.errors import NmGymError
from nm_gym.outputs import atomic_write_text, results_body, results_unchanged, round_floats, write_results

# Figures' data are compared at this fraction of each array's largest magnitude (a 150 dpi
# figure resolves ~1e-3 of an axis); scalars at FIGURE_DIGITS significant digits.
FIGURE_RESOLUTION = 1e-5
FIGURE_DIGITS = 5
# The PNG text key that holds a figure's data digest.
DIGEST_KEY = "nm-gym data sha256"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def round_decimals(value: Any, decimals: int) -> Any:
    """``value`` with every float rounded to ``decimals`` decimal places (containers walked)."""
    if isinstance(value, float):
        return round(value, decimals) + 0.0 if math.isfinite(value) else value  # + 0.0: no -0.0
    if isinstance(value, Mapping):
        return {k: round_decimals(v, decimals) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [round_decimals(v, decimals) for v in value]
    return value


def round_keys(value: Any, digits_by_key: Mapping[str, int], decimals_by_key: Mapping[str, int] | None = None) -> Any:
    """``value`` with the floats under each key of ``digits_by_key`` (at any depth) rounded to its significant
    digits, and under each key of ``decimals_by_key`` to its decimal places.

    For quantities known to fewer digits than the rest of a document (a tracking error at
    the integrator's noise, a relative error of a calibration: significant digits) or that
    are zero to within their noise (a residual at a critical point: decimal places):
    rounded first, the document's own rounding leaves them as they are.
    """
    decimals = decimals_by_key or {}
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if k in digits_by_key:
                out[k] = round_floats(v, digits_by_key[k])
            elif k in decimals:
                out[k] = round_decimals(v, decimals[k])
            else:
                out[k] = round_keys(v, digits_by_key, decimals)
        return out
    if isinstance(value, (list, tuple)):
        return [round_keys(v, digits_by_key, decimals) for v in value]
    return value


def _quantised(value: Any) -> Any:
    """JSON-ready ``value`` with every number array scaled by its largest magnitude and rounded to :data:`FIGURE_RESOLUTION`."""
    if isinstance(value, Mapping):
        return {str(k): _quantised(v) for k, v in value.items()}
    if isinstance(value, np.ndarray) or (isinstance(value, (list, tuple)) and value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        arr = np.asarray(value, dtype=np.float64)
        finite = arr[np.isfinite(arr)]
        scale = float(np.max(np.abs(finite))) if finite.size else 0.0
        if scale == 0.0:
            return {"scale": 0.0, "shape": list(arr.shape), "q": np.where(np.isfinite(arr), 0, -1).ravel().tolist()}
        q = np.where(np.isfinite(arr), np.round(arr / scale / FIGURE_RESOLUTION), np.nan)
        return {"scale": float(f"{scale:.{FIGURE_DIGITS}g}"), "shape": list(arr.shape), "q": [None if math.isnan(x) else int(x) for x in q.ravel()]}
    if isinstance(value, (list, tuple)):
        return [_quantised(v) for v in value]
    if isinstance(value, float):
        return float(f"{value:.{FIGURE_DIGITS}g}") if math.isfinite(value) else str(value)
    if isinstance(value, (np.floating, np.integer)):
        return _quantised(value.item())
    return value


def figure_digest(data: Any) -> str:
    """The SHA-256 of a figure's data, quantised (:data:`FIGURE_RESOLUTION`)."""
    text = json.dumps(_quantised(data), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def png_text(path: str | os.PathLike[str]) -> dict[str, str]:
    """The ``tEXt`` entries of a PNG file (empty for a missing or unreadable file, or not a PNG)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return {}
    if not data.startswith(_PNG_SIGNATURE):
        return {}
    out: dict[str, str] = {}
    i = len(_PNG_SIGNATURE)
    while i + 8 <= len(data):
        (length,) = struct.unpack(">I", data[i : i + 4])
        kind = data[i + 4 : i + 8]
        body = data[i + 8 : i + 8 + length]
        if kind == b"tEXt" and b"\x00" in body:
            key, _, text = body.partition(b"\x00")
            out[key.decode("latin-1")] = text.decode("latin-1")
        if kind == b"IEND":
            break
        i += 12 + length
    return out


def png_metadata(digest: str) -> dict[str, str | None]:
    """The ``metadata`` of ``savefig`` for a results PNG: the data digest, no ``Software`` entry."""
    return {"Software": None, DIGEST_KEY: digest}


@dataclass
class _Output:
    path: Path
    kind: str  # "json", "text" or "figure"
    payload: Any
    digits: int = 0
    draw: Callable[[Path, dict[str, str | None]], None] | None = None

    def unchanged(self) -> bool:
        if not self.path.is_file():
            return False
        if self.kind == "json":
            return results_unchanged(self.path, self.payload, self.digits)
        if self.kind == "text":
            try:
                return bool(self.path.read_text() == self.payload)
            except OSError:
                return False
        return png_text(self.path).get(DIGEST_KEY) == self.payload


class ResultSet:
    """A command's outputs in one directory, checked and written together (module docstring).

    Args:
        out_dir: the directory (created on :meth:`write`).
    """

    def __init__(self, out_dir: str | os.PathLike[str]) -> None:
        self.out_dir = Path(out_dir)
        self._outputs: dict[str, _Output] = {}

    def _add(self, name: str, output: _Output) -> None:
        if name in self._outputs:
            raise NmGymError(f"output {name!r} added twice")
        self._outputs[name] = output

    def json(self, name: str, doc: Mapping[str, Any], significant_digits: int) -> dict[str, Any]:
        """Add a JSON document; returns it as it will be written (rounded, without provenance), for what derives from it."""
        self._add(name, _Output(self.out_dir / name, "json", dict(doc), significant_digits))
        return results_body(doc, significant_digits)

    def text(self, name: str, text: str) -> None:
        """Add a text file (Markdown derived from a rounded document)."""
        self._add(name, _Output(self.out_dir / name, "text", text))

    def figure(self, name: str, data: Any, draw: Callable[[Path, dict[str, str | None]], None]) -> None:
        """Add a PNG figure drawn by ``draw(path, metadata)`` from ``data`` (its digest decides whether it is redrawn)."""
        self._add(name, _Output(self.out_dir / name, "figure", figure_digest(data), draw=draw))

    @property
    def paths(self) -> list[Path]:
        """Every output's path, in the order added."""
        return [o.path for o in self._outputs.values()]

    def changed(self) -> list[Path]:
        """The existing files that writing would change (replacing them needs ``--force``)."""
        return [o.path for o in self._outputs.values() if o.path.exists() and not o.unchanged()]

    def write(self) -> list[Path]:
        """Write every output that is new or would change; returns those written."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        for out in self._outputs.values():
            if out.unchanged():
                continue
            if out.kind == "json":
                write_results(out.path, out.payload, out.digits)
            elif out.kind == "text":
                atomic_write_text(out.path, out.payload)
            else:
                if out.draw is None:
                    raise NmGymError(f"figure {out.path} has no drawing function")
                # Drawn beside and renamed: a reader never sees half a figure.
                tmp = out.path.with_name(f".{out.path.name}.tmp.png")
                try:
                    out.draw(tmp, png_metadata(out.payload))
                    os.replace(tmp, out.path)
                finally:
                    tmp.unlink(missing_ok=True)
            written.append(out.path)
        return written

    def refuse_changes(self, force: bool) -> None:
        """Raise :class:`NmGymError` naming the existing files that would change, unless ``force``."""
        changed = self.changed()
        if changed and not force:
            names = ", ".join(str(p) for p in changed)
            raise NmGymError(f"these results differ from the existing files: {names}; pass --force to replace them")
