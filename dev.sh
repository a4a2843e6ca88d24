#!/usr/bin/env bash
# One entry point for a fresh machine with Python 3.10+ and pip: creates (or reuses) the
# local virtual environment .venv, installs the project into it, then runs a job.
#
#   bash dev.sh main        # the study reproduced: python -m nm_gym.baselines.reproduce
#   bash dev.sh test        # the test suite: python -m pytest -n auto (all of it, slow tests included)
#   bash dev.sh test -m "not slow"   # the quick run
#   bash dev.sh bench       # speed figure: python -m nm_gym.benchmark
#   bash dev.sh typecheck   # mypy over nm_gym, nm_gym.baselines and nm_gym.train (.ci/typecheck)
#   bash dev.sh python ...  # anything else inside the venv
#
# Every package is installed at the version constraints.txt pins (pip freeze of the environment
# that wrote the committed results), so the commands reproduce those files; pyproject.toml
# keeps the ranges the project supports. Set NM_GYM_UNPINNED=1 to install the newest releases
# the ranges allow instead.
set -euo pipefail
cd "$(dirname "$0")"

PYTHON="${PYTHON:-python3}"
# These machines carry the CPU wheel of torch 2.13.0 on disk; any other torch release
# would download a multi-GB CUDA build. Override with TORCH_SPEC elsewhere.
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"

if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
stamp=.venv/.nm-gym-installed
pins=()
if [ -z "${NM_GYM_UNPINNED:-}" ] && [ -f constraints.txt ]; then
  # The pins were frozen under Python 3.11 (numpy 2.4 needs 3.11+); older Pythons take the ranges.
  if .venv/bin/python -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
    pins=(-c constraints.txt)
  else
    echo "dev.sh: Python < 3.11: installing the newest releases pyproject.toml allows, not constraints.txt's pins" >&2
  fi
fi
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ dev.sh -nt "$stamp" ] || [ constraints.txt -nt "$stamp" ]; then
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet "$TORCH_SPEC"
  .venv/bin/python -m pip install --quiet ${pins[@]+"${pins[@]}"} -e ".[dev]"
  touch "$stamp"
fi

job="${1:-main}"
[ $# -gt 0 ] && shift
case "$job" in
  main) exec .venv/bin/python -m nm_gym.baselines.reproduce "$@" ;;
  # tests/conftest.py picks an OpenGL backend that renders here (or none: rendering tests skip).
  # One worker per core (pytest-xdist), each test file on one worker (its module fixtures run once).
  # NM_GYM_TEST_WORKERS=0 runs everything in this process.
  test) exec .venv/bin/python -m pytest -n "${NM_GYM_TEST_WORKERS:-auto}" --dist loadfile "$@" ;;
  bench) exec .venv/bin/python -m nm_gym.benchmark "$@" ;;
  soak) exec .venv/bin/python -m nm_gym.soak "$@" ;;
  typecheck) exec bash .ci/typecheck "$@" ;;
  python) exec .venv/bin/python "$@" ;;
  *) echo "usage: bash dev.sh main|test|bench|soak|typecheck|python ARGS" >&2; exit 2 ;;
esac
