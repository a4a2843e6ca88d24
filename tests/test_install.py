"""The core install is the environment alone; each extra's absence is named on import."""

from __future__ import annotations

import importlib.metadata
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import nm_gym
from nm_gym.errors import NmGymError

REPO_ROOT = Path(__file__).resolve().parent.parent

# Everything beyond the core dependencies (gymnasium, mujoco, numpy, scipy) that any extra brings.
OPTIONAL_MODULES = sorted({m for modules in nm_gym.EXTRAS.values() for m in modules})

EPISODE = textwrap.dedent(
    """
    import sys
    import gymnasium as gym
    import nm_gym

    env = gym.make(nm_gym.ENV_ID)
    obs, info = env.reset(seed=0)
    for _ in range(5):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    env.close()
    assert env.observation_space.contains(obs), obs
    loaded = sorted({{m.partition(".")[0] for m in sys.modules}} & set({hidden!r}))
    assert not loaded, loaded
    try:
        import torch  # noqa: F401
    except ModuleNotFoundError:
        print("EPISODE OK, torch absent")
    """
)


def _pyproject() -> dict:
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())


def test_an_episode_runs_without_any_optional_dependency(run_hidden) -> None:
    assert {"torch", "stable_baselines3", "toppra", "matplotlib", "tensorboard", "rliable", "tqdm", "rich"} <= set(
        OPTIONAL_MODULES
    )
    proc = run_hidden(["-c", EPISODE.format(hidden=OPTIONAL_MODULES)], modules=OPTIONAL_MODULES)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "EPISODE OK, torch absent" in proc.stdout


IMPORT_EXTRA = textwrap.dedent(
    """
    import importlib, sys
    import nm_gym
    try:
        importlib.import_module({module!r})
    except nm_gym.MissingExtraError as exc:
        print(exc)
        sys.exit(3)
    """
)


@pytest.mark.parametrize(
    ("module", "hidden", "extra"),
    [
        ("nm_gym.baselines", "toppra", "baselines"),
        ("nm_gym.baselines", "matplotlib", "baselines"),
        ("nm_gym.baselines.reproduce", "toppra", "baselines"),
        ("nm_gym.train", "stable_baselines3", "train"),
        ("nm_gym.train", "rliable", "train"),
        ("nm_gym.train.core", "torch", "train"),
        ("nm_gym.train", "toppra", "train"),
        ("nm_gym.benchmark", "imageio", "bench"),
    ],
)
def test_importing_without_an_extra_names_the_extra(run_hidden, module: str, hidden: str, extra: str) -> None:
    proc = run_hidden(["-c", IMPORT_EXTRA.format(module=module)], modules=[hidden])
    assert proc.returncode == 3, proc.stdout + proc.stderr[-3000:]
    package = "nm_gym.benchmark" if extra == "bench" else f"nm_gym.{extra}"
    assert f"{package} needs the '{extra}' extra: pip install 'nm-gym[{extra}]'" in proc.stdout
    assert hidden in proc.stdout.rsplit("missing:", 1)[1]


@pytest.mark.parametrize(
    ("command", "hidden", "extra"),
    [("reproduce", "toppra", "baselines"), ("train", "torch", "train"), ("bench", "imageio", "bench")],
)
def test_a_command_without_its_extra_exits_1_and_names_the_extra(
    run_hidden, command: str, hidden: str, extra: str
) -> None:
    proc = run_hidden(["-m", "nm_gym.cli", command], modules=[hidden])
    assert proc.returncode == 1, proc.stderr[-3000:]
    assert f"pip install 'nm-gym[{extra}]'" in proc.stderr
    assert "Traceback" not in proc.stderr


def _dev_extras(pyproject: dict) -> set[str]:
    """The extras the ``dev`` extra (what dev.sh installs) brings, itself included."""
    from packaging.requirements import Requirement

    out, todo = set(), ["dev"]
    while todo:
        extra = todo.pop()
        out.add(extra)
        for spec in pyproject["project"]["optional-dependencies"][extra]:
            req = Requirement(spec)
            if req.name == "nm-gym":
                todo += sorted(req.extras - out)
    return out


def test_the_dev_install_has_its_extras_and_missing_modules_checks_its_argument() -> None:
    in_dev = _dev_extras(_pyproject()) & set(nm_gym.EXTRAS)
    assert {"baselines", "train", "bench"} <= in_dev
    for extra in sorted(in_dev):
        assert nm_gym.missing_modules(extra) == [], extra
        nm_gym.require_extra(extra, "tests")
    with pytest.raises(NmGymError, match=r"extra must be one of .*got 'gpu'"):
        nm_gym.missing_modules("gpu")


def _requirements_of(pyproject: dict, extra: str) -> set[str]:
    """Normalised distribution names an extra brings, following ``nm-gym[...]`` and one level of others' extras."""
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    out: set[str] = set()
    for spec in pyproject["project"]["optional-dependencies"][extra]:
        req = Requirement(spec)
        name = canonicalize_name(req.name)
        if name == "nm-gym":
            for sub in req.extras:
                out |= _requirements_of(pyproject, sub)
            continue
        out.add(name)
        for sub in req.extras:  # e.g. gymnasium[mujoco] -> imageio
            for dep in importlib.metadata.requires(req.name) or []:
                dep_req = Requirement(dep)
                if dep_req.marker is not None and dep_req.marker.evaluate({"extra": sub}):
                    out.add(canonicalize_name(dep_req.name))
    return out


@pytest.mark.parametrize("extra", sorted(nm_gym.EXTRAS))
def test_extras_import_names_match_pyproject(extra: str) -> None:
    """nm_gym.EXTRAS (what the import checks look for) and pyproject's extras name the same packages."""
    from packaging.utils import canonicalize_name

    pyproject = _pyproject()
    assert extra in pyproject["project"]["optional-dependencies"]
    if nm_gym.missing_modules(extra):  # the distributions' metadata is needed to map import names to them
        pytest.skip(f"the {extra!r} extra is not installed here: pip install 'nm-gym[{extra}]'")
    providers = {m: {canonicalize_name(d) for d in ds} for m, ds in importlib.metadata.packages_distributions().items()}
    modules = nm_gym.EXTRAS[extra]
    brought = _requirements_of(pyproject, extra)
    for module in modules:
        assert providers.get(module, set()) & brought, f"{extra}: no requirement provides {module}"
    checked = set().union(*(providers.get(m, set()) for m in modules))
    for spec in pyproject["project"]["optional-dependencies"][extra]:
        name = canonicalize_name(re.split(r"[\[<>=!~; ]", spec, maxsplit=1)[0])
        if name in ("nm-gym", "gymnasium"):  # nm-gym: covered above; gymnasium[...] brings its extra's packages
            continue
        assert name in checked, f"{extra} installs {name}, which nm_gym.EXTRAS[{extra!r}] does not check"


def test_every_package_directory_is_installed() -> None:
    """[tool.setuptools] packages lists every directory with an __init__.py under the mapped roots."""
    setuptools_cfg = _pyproject()["tool"]["setuptools"]
    package_dir = setuptools_cfg["package-dir"]
    found = set()
    for package, root in package_dir.items():
        for init in (REPO_ROOT / root).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO_ROOT / root)
            found.add(".".join((package, *rel.parts)))
    assert set(setuptools_cfg["packages"]) == found


def test_console_script_is_installed_and_runs() -> None:
    script = Path(sys.executable).parent / "nm-gym"
    if not script.exists():
        pytest.skip(f"no nm-gym console script next to {sys.executable}")
    proc = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == f"nm-gym {nm_gym.__version__}"


@pytest.mark.slow
def test_fresh_core_install_runs_an_episode_without_torch(tmp_path: Path) -> None:
    """``pip install <repo>`` (no extras) into a new venv: an episode runs; torch, SB3, toppra are absent."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns(".git", ".venv", "*.egg-info", "build", "__pycache__", "results", "docs")
    shutil.copytree(REPO_ROOT, src, ignore=ignore)  # pip builds in the tree: keep the checkout clean
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    pip = subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", str(src)], capture_output=True, text=True, timeout=1200
    )
    assert pip.returncode == 0, pip.stderr[-3000:]
    episode = subprocess.run(
        [str(python), "-c", EPISODE.format(hidden=OPTIONAL_MODULES)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert episode.returncode == 0, episode.stderr[-3000:]
    assert "EPISODE OK, torch absent" in episode.stdout
    listed = subprocess.run(
        [str(python), "-m", "pip", "list", "--format=freeze"], capture_output=True, text=True, check=True
    )
    installed = {line.split("==")[0].lower() for line in listed.stdout.splitlines()}
    assert not installed & {"torch", "stable-baselines3", "toppra", "matplotlib", "tensorboard"}, installed
    # The benchmark is the core's: its ids make and NM-3 scores with no extra installed.
    score = subprocess.run(
        [str(venv / "bin" / "nm-gym"), "score", "--policy", "nm3"], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert score.returncode == 0, score.stderr[-3000:]
    assert "nm3 on nm_gym/PA10MatchedTorque-v1: score 0." in score.stdout and "1/1 under the cap" in score.stdout
    family = subprocess.run(
        [str(python), "-c", "import gymnasium as gym, nm_gym; print(gym.make(nm_gym.PATH_FAMILY_ID, task_set='test').reset(seed=0)[0].shape)"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )
    assert family.returncode == 0 and family.stdout.strip() == "(30,)", family.stderr[-3000:]
    reproduce = subprocess.run(
        [str(venv / "bin" / "nm-gym"), "reproduce"], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert reproduce.returncode == 1
    assert "pip install 'nm-gym[baselines]'" in reproduce.stderr
