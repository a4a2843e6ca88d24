"""Shared test set-up: an OpenGL backend that exists, and subprocesses with parts of the machine hidden.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` when it is first imported, and an
unusable choice (``osmesa`` without libOSMesa) makes ``import mujoco`` itself fail. So
before any test module imports mujoco, each candidate backend is tried in a subprocess
(a user's own ``MUJOCO_GL`` first, then osmesa, egl, glfw) and the first that renders a
frame is used. When none can render, ``MUJOCO_GL=disable``: mujoco imports and simulates
without OpenGL, and only the tests that take the ``gl_backend`` fixture skip.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Callable, Sequence
from pathlib import Path

import pytest
from hide_libraries import write_sitecustomize

REPO_ROOT = Path(__file__).resolve().parent.parent

# Offscreen back-ends of MuJoCo on Linux, most portable first: OSMesa (CPU, Debian's
# libosmesa6), EGL (GPU, or Mesa's software EGL), GLFW (needs a display).
_GL_CANDIDATES = ("osmesa", "egl", "glfw")
_GL_PROBE_TIMEOUT_S = 60.0
_GL_PROBE = textwrap.dedent(
    """
    import mujoco
    model = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
    renderer = mujoco.Renderer(model, height=8, width=8)
    frame = renderer.render()
    renderer.close()
    assert frame.shape == (8, 8, 3), frame.shape
    """
)


def _probe_gl(backend: str) -> str | None:
    """``None`` if MuJoCo renders a frame with ``MUJOCO_GL=backend`` here, else why not (one line)."""
    env = {**os.environ, "MUJOCO_GL": backend}
    try:
        proc = subprocess.run(
            [sys.executable, "-c", _GL_PROBE], env=env, capture_output=True, text=True, timeout=_GL_PROBE_TIMEOUT_S
        )
    except subprocess.TimeoutExpired:
        return f"no frame within {_GL_PROBE_TIMEOUT_S:.0f} s"
    if proc.returncode == 0:
        return None
    lines = [line.strip() for line in proc.stderr.splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {proc.returncode}"


def _pick_gl_backend() -> tuple[str | None, list[str]]:
    """The first backend that renders (or ``None``) and one note per backend tried."""
    user = os.environ.get("MUJOCO_GL", "").strip().lower()
    candidates = ([user] if user else []) + [b for b in _GL_CANDIDATES if b != user]
    notes = []
    for backend in candidates:
        failure = _probe_gl(backend)
        if failure is None:
            notes.append(f"{backend}: renders")
            return backend, notes
        notes.append(f"{backend}: {failure}")
    return None, notes


GL_BACKEND, GL_NOTES = _pick_gl_backend()
os.environ["MUJOCO_GL"] = GL_BACKEND or "disable"


def pytest_report_header(config: pytest.Config) -> str:
    chosen = GL_BACKEND or "disable (no backend renders; rendering tests skip)"
    return f"MUJOCO_GL={chosen} [{'; '.join(GL_NOTES)}]"


@pytest.fixture(scope="session")
def gl_backend() -> str:
    """The ``MUJOCO_GL`` backend this session renders with; skips the test when none can render.

    With ``NM_GYM_REQUIRE_GL=1`` (CI, which installs libosmesa6) the test fails instead.
    """
    if GL_BACKEND is None:
        reason = (
            "no OpenGL backend can render here (" + "; ".join(GL_NOTES) + "): install libosmesa6 (CPU) or an EGL driver"
        )
        if os.environ.get("NM_GYM_REQUIRE_GL") == "1":
            pytest.fail(f"NM_GYM_REQUIRE_GL=1 but {reason}", pytrace=False)
        pytest.skip(reason)
    return GL_BACKEND


# -- subprocesses with modules or shared libraries hidden -----------------------------------------------

RunHidden = Callable[..., subprocess.CompletedProcess]
# The child chooses its GL backend afresh and is not bound by CI's rendering requirement.
_NOT_INHERITED = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "NM_GYM_REQUIRE_GL")


@pytest.fixture
def run_hidden(tmp_path: Path) -> RunHidden:
    """Run ``python ARGS`` in a subprocess where the given modules and shared libraries are missing.

    The returned function takes ``args`` (after the interpreter), ``modules`` (top-level
    import names that fail with ``ModuleNotFoundError``), ``libraries`` (case-insensitive
    substrings of shared-library names that ctypes fails to load, e.g. ``"osmesa"``),
    ``env`` (extra environment variables) and ``timeout_s``; it returns the completed
    process (text output). ``MUJOCO_GL``, ``PYOPENGL_PLATFORM`` and ``NM_GYM_REQUIRE_GL``
    are not passed on unless given in ``env``, so the child chooses as a fresh machine would.
    """

    def run(
        args: Sequence[str],
        *,
        modules: Sequence[str] = (),
        libraries: Sequence[str] = (),
        env: dict[str, str] | None = None,
        timeout_s: float = 300.0,
    ) -> subprocess.CompletedProcess:
        site_dir = tmp_path / "hide"
        site_dir.mkdir(exist_ok=True)
        write_sitecustomize(site_dir, modules=modules, libraries=libraries)
        child_env = {k: v for k, v in os.environ.items() if k not in _NOT_INHERITED}
        child_env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(site_dir), os.environ.get("PYTHONPATH")]))
        child_env.update(env or {})
        return subprocess.run(
            [sys.executable, *args], cwd=REPO_ROOT, env=child_env, capture_output=True, text=True, timeout=timeout_s
        )

    return run
