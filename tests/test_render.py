"""Rendering, and a test suite that runs on machines that cannot render.

Only the tests here depend on an OpenGL backend (tests/conftest.py picks one that exists);
without one they skip, and every other test still runs.
"""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from conftest import _GL_PROBE

from nm_gym.envs.circle_tracking import PA10CircleTrackingEnv

RENDER_TEST = "tests/test_render.py::test_rgb_array_render"
ENV_TEST = "tests/test_env.py::test_same_seed_same_episode_and_seed_matters"


def test_rgb_array_render(gl_backend: str) -> None:
    env = PA10CircleTrackingEnv(render_mode="rgb_array", width=160, height=120)
    env.reset(seed=0)
    frame = env.render()
    assert frame is not None and frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 5.0  # not a blank image
    env.close()


_UNCLOSED_RENDER = """
import gymnasium as gym
import nm_gym
env = gym.make(nm_gym.ENV_ID, render_mode="rgb_array", width=64, height=48)
env.reset(seed=0)
assert env.render().shape == (48, 64, 3)
"""


def test_interpreter_exit_with_an_unclosed_renderer_is_quiet(gl_backend: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-c", _UNCLOSED_RENDER],
        env={**os.environ, "MUJOCO_GL": gl_backend},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Exception ignored" not in proc.stderr and "Error" not in proc.stderr, proc.stderr


def _outcomes(junit_xml: Path) -> dict[str, tuple[str, str]]:
    """``{test name: (outcome, message)}`` from a pytest JUnit XML report."""
    outcomes = {}
    for case in ET.parse(junit_xml).getroot().iter("testcase"):
        outcome, message = "passed", ""
        for tag in ("failure", "error", "skipped"):
            node = case.find(tag)
            if node is not None:
                outcome, message = tag, node.get("message", "")
        outcomes[case.get("name", "")] = (outcome, message)
    return outcomes


def _run_pytest_hiding(
    run_hidden, tmp_path: Path, libraries: list[str], env: dict[str, str] | None = None, returncode: int = 0
) -> dict[str, tuple[str, str]]:
    report = tmp_path / "report.xml"
    proc = run_hidden(
        ["-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={report}", RENDER_TEST, ENV_TEST],
        libraries=libraries,
        env=env,
    )
    assert proc.returncode == returncode, proc.stdout[-3000:] + proc.stderr[-3000:]
    outcomes = _outcomes(report)
    assert set(outcomes) == {"test_rgb_array_render", ENV_TEST.rsplit("::", 1)[1]}, proc.stdout[-3000:]
    assert outcomes[ENV_TEST.rsplit("::", 1)[1]][0] == "passed"
    return outcomes


def test_suite_runs_without_libosmesa(run_hidden, tmp_path: Path) -> None:
    """Without libOSMesa the suite collects and runs; rendering uses another backend or skips."""
    outcomes = _run_pytest_hiding(run_hidden, tmp_path, ["osmesa"])
    assert outcomes["test_rgb_array_render"][0] in ("passed", "skipped")


@pytest.mark.slow
def test_render_test_skips_with_a_reason_when_no_backend_renders(run_hidden, tmp_path: Path) -> None:
    """Without libOSMesa, libEGL and GLFW the rendering test skips and says why; the rest passes."""
    outcomes = _run_pytest_hiding(run_hidden, tmp_path, ["osmesa", "egl", "glfw"])
    outcome, message = outcomes["test_rgb_array_render"]
    assert outcome == "skipped"
    assert "no OpenGL backend can render" in message and "osmesa" in message and "libosmesa6" in message


@pytest.mark.slow
def test_render_test_fails_when_rendering_is_required_and_no_backend_renders(run_hidden, tmp_path: Path) -> None:
    """NM_GYM_REQUIRE_GL=1 (set by CI) turns the skip into a failure, so CI cannot lose its rendering test."""
    outcomes = _run_pytest_hiding(
        run_hidden, tmp_path, ["osmesa", "egl", "glfw"], env={"NM_GYM_REQUIRE_GL": "1"}, returncode=1
    )
    outcome, message = outcomes["test_rgb_array_render"]
    assert outcome == "error" and "NM_GYM_REQUIRE_GL=1 but no OpenGL backend can render" in message


def test_hiding_a_library_makes_its_backend_fail(run_hidden, gl_backend: str) -> None:
    """The library hider works: with libOSMesa hidden, MUJOCO_GL=osmesa cannot render (mujoco 4 still
    imports, loading OpenGL only for a renderer; mujoco 3 failed at the import already)."""
    if gl_backend != "osmesa":
        pytest.skip(f"this session renders with {gl_backend}, not osmesa: nothing to hide")
    hidden = run_hidden(["-c", _GL_PROBE], libraries=["osmesa"], env={"MUJOCO_GL": "osmesa"})
    assert hidden.returncode != 0 and "OSMesa" in hidden.stderr, hidden.stderr[-2000:]
    shown = run_hidden(["-c", _GL_PROBE], env={"MUJOCO_GL": "osmesa"})
    assert shown.returncode == 0, shown.stderr[-2000:]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["egl", "osmesa"])
def test_a_failing_user_backend_is_replaced(run_hidden, backend: str) -> None:
    """A user's MUJOCO_GL whose library is missing does not break the session: another one is probed."""
    proc = run_hidden(
        ["-m", "pytest", "-p", "no:cacheprovider", "--co", ENV_TEST], libraries=[backend], env={"MUJOCO_GL": backend}
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    header = next(line for line in proc.stdout.splitlines() if line.startswith("MUJOCO_GL="))
    assert not header.startswith(f"MUJOCO_GL={backend} "), header
    assert f"{backend}: " in header and f"{backend}: renders" not in header
