"""Hide modules and shared libraries from Python processes, as if they were not installed.

``write_sitecustomize(DIR, modules=..., libraries=...)`` writes a ``sitecustomize.py`` into
``DIR``; every interpreter started with ``DIR`` first on ``PYTHONPATH`` then fails to import
the named top-level modules (``ModuleNotFoundError``) and to load, through ctypes, shared
libraries whose names contain one of the given substrings (``OSError``), which is how MuJoCo
and PyOpenGL load libOSMesa and libEGL. The tests' ``run_hidden`` fixture uses it for single
subprocesses; CI runs the whole suite so (``.ci/run``)::

    python tests/hide_libraries.py DIR --libraries osmesa
    PYTHONPATH=DIR bash dev.sh test
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

SITECUSTOMIZE = '''\
"""Hide modules and shared libraries from this interpreter, as if they were not installed."""
import ctypes
import ctypes.util
import importlib.machinery
import sys

_MODULES = frozenset({modules!r})
_LIBRARIES = tuple({libraries!r})  # lower-case substrings of library names


class _HidingPathFinder(importlib.machinery.PathFinder):
    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        if fullname.partition(".")[0] in _MODULES:
            return None  # as for a module that is not installed: the import raises ModuleNotFoundError
        return super().find_spec(fullname, path, target)


sys.meta_path[:] = [_HidingPathFinder if f is importlib.machinery.PathFinder else f for f in sys.meta_path]


def _hidden(name):
    return name is not None and any(lib in str(name).lower() for lib in _LIBRARIES)


_cdll_init = ctypes.CDLL.__init__


def _cdll_init_hiding(self, name, *args, **kwargs):
    if _hidden(name):
        raise OSError(f"{{name}}: cannot open shared object file: No such file or directory")
    _cdll_init(self, name, *args, **kwargs)


ctypes.CDLL.__init__ = _cdll_init_hiding
_find_library = ctypes.util.find_library
ctypes.util.find_library = lambda name: None if _hidden(name) else _find_library(name)
'''


def write_sitecustomize(directory: Path, modules: Sequence[str] = (), libraries: Sequence[str] = ()) -> Path:
    """Write ``directory/sitecustomize.py`` hiding ``modules`` and ``libraries``; returns its path."""
    code = SITECUSTOMIZE.format(modules=sorted(modules), libraries=[lib.lower() for lib in libraries])
    path = Path(directory) / "sitecustomize.py"
    path.write_text(code)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="write a sitecustomize.py that hides modules and shared libraries")
    parser.add_argument("directory", type=Path, help="an existing directory to put first on PYTHONPATH")
    parser.add_argument("--modules", nargs="*", default=[], help="top-level module names to hide")
    parser.add_argument("--libraries", nargs="*", default=[], help="substrings of shared-library names to hide")
    args = parser.parse_args(argv)
    if not args.directory.is_dir():
        parser.error(f"directory {str(args.directory)!r} does not exist")
    print(write_sitecustomize(args.directory, args.modules, args.libraries))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
