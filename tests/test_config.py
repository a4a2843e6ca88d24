"""Training configs (nm_gym.train.config): strict types, bounds, help from the docstrings, the shipped recipes as defaults."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from nm_gym.benchmarks import MATCHED_TORQUE_ID, PATH_FAMILY_ID
from nm_gym.errors import NmGymError
from nm_gym.train import core
from nm_gym.train.config import (
    ARS_DROP_OBS_FIELDS,
    CONFIG_CLASSES,
    DEFAULT_DROP_OBS_FIELDS,
    ARSConfig,
    PPOConfig,
    config_from_dict,
    field_help,
    load_config,
    make_config,
)


@pytest.mark.parametrize("algo", sorted(CONFIG_CLASSES))
def test_every_option_has_its_docstring_as_help(algo: str, capsys: pytest.CaptureFixture[str]) -> None:
    cls = CONFIG_CLASSES[algo]
    helps = field_help(cls)
    assert {f.name for f in dataclasses.fields(cls)} == set(helps)
    assert all(len(text) > 15 for text in helps.values())
    with pytest.raises(SystemExit) as exit_info:
        core.main(["--algo", algo, "--help"])
    assert exit_info.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    for f in dataclasses.fields(cls):
        assert "--" + f.name.replace("_", "-") in out
        assert " ".join(helps[f.name].split())[:40] in out  # the docstring, not only the default


def test_defaults_are_the_shipped_recipes() -> None:
    ars = ARSConfig()
    assert (ars.env_id, ars.constraint, ars.cost_penalty, ars.cost_cap_fraction) == (
        MATCHED_TORQUE_ID,
        "penalty",
        20.0,
        0.98,
    )
    assert (ars.nm_power_p, ars.nm_power_k, ars.nm_gain_fraction, ars.log_gain_smoothing) == (None, None, 0.95, 0.2)
    assert (ars.n_delta, ars.n_top, ars.delta_std, ars.learning_rate, ars.feasible_steps, ars.total_timesteps) == (
        8,
        8,
        0.005,
        0.01,
        3,
        1_600_000,
    )
    assert ars.obs_phase_harmonics == 4 and ars.drop_obs_fields == list(ARS_DROP_OBS_FIELDS)
    ppo = PPOConfig()
    assert (
        ppo.env_id,
        ppo.constraint,
        ppo.nm_power_p,
        ppo.nm_power_k,
        ppo.nm_gain_fraction,
        ppo.cost_cap_fraction,
    ) == (PATH_FAMILY_ID, "lagrangian", 0.2, None, 0.95, 0.94)
    assert (
        ppo.n_envs,
        ppo.n_steps,
        ppo.total_timesteps,
        ppo.checkpoint_freq,
        ppo.batch_size,
        ppo.gamma,
        ppo.log_std_init,
    ) == (8, 300, 300_000, 50_000, 400, 0.995, -2.0)
    assert (ppo.cost_limit, ppo.lagrangian_init, ppo.lagrangian_lr, ppo.lagrangian_max, ppo.log_gain_smoothing) == (
        0.02,
        2.0,
        10.0,
        50.0,
        0.05,
    )
    assert ppo.drop_obs_fields == list(DEFAULT_DROP_OBS_FIELDS) and ppo.net_arch == [64, 64]
    for cls in CONFIG_CLASSES.values():
        cls().validate()


@pytest.mark.parametrize(
    ("fields", "name"),
    [
        ({"norm_reward": "false"}, "norm_reward"),  # a string is not a bool
        ({"seed": "3"}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"seed": -1}, "seed"),
        ({"seed": 2**32}, "seed"),
        ({"seed": True}, "seed"),
        ({"total_timesteps": 10**12}, "total_timesteps"),
        ({"n_envs": 1000}, "n_envs"),
        ({"n_steps": 100_000, "n_envs": 64}, "n_steps x n_envs"),
        ({"net_arch": [5.0]}, "net_arch"),
        ({"net_arch": 5}, "net_arch"),
        ({"net_arch": [64] * 9}, "net_arch"),
        ({"net_arch": [10**6]}, "net_arch"),
        ({"learning_rate": math.nan}, "learning_rate"),
        ({"env_id": "evil_module:Env"}, "env_id"),  # never a module path: gym.make would import it
        ({"env_id": "nm_gym/PA10CircleTracking-v1"}, "env_id"),
        ({"run_name": "../escape"}, "run_name"),
        ({"run_name": "/abs/olute"}, "run_name"),
        ({"run_name": "a/b"}, "run_name"),
        ({"run_name": ".."}, "run_name"),
        ({"drop_obs_fields": "det_j_scaled"}, "drop_obs_fields"),  # not a list: never read a character at a time
        ({"drop_obs_fields": ["no_such_field"]}, "drop_obs_fields"),
        ({"device": "cuda:x"}, "device"),
        ({"constraint": "shield"}, "constraint"),
        ({"nm_power_p": None}, "nm_power_p"),  # NM-p* is the matched-torque task's; the family needs p
        ({"nm_power_p": 1.0}, "nm_power_p"),
        ({"lagrangian_init": 60.0}, "lagrangian_max"),
        ({"use_sde": False}, "use_sde"),  # an option that left the product is an unknown field
        ({"nm_base": "nm-3"}, "nm_base"),
    ],
)
def test_bad_values_are_named(fields: dict, name: str) -> None:
    with pytest.raises(NmGymError, match=name.replace("(", r"\(")):
        make_config("ppo", fields)


def test_ars_refuses_what_it_cannot_use() -> None:
    with pytest.raises(NmGymError, match="lagrangian"):
        make_config("ars", {"constraint": "lagrangian"})
    with pytest.raises(NmGymError, match="n_top"):
        make_config("ars", {"n_top": 9})
    with pytest.raises(NmGymError, match="n_envs"):  # ARS runs one deterministic episode per candidate
        make_config("ars", {"n_envs": 2})
    with pytest.raises(NmGymError, match="nm_power_k"):
        make_config("ars", {"nm_power_k": 3.0})
    assert make_config("ars", {"nm_power_p": 0.3, "nm_power_k": 3.0}).nm_power_k == 3.0


def test_a_config_round_trips_through_json_and_names_its_file(tmp_path: Path) -> None:
    config = make_config("sac", {"seed": 7, "net_arch": [32], "nm_power_k": 2.5})
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config.to_dict()))
    assert load_config(path) == config
    for text, what in (
        ("[" * 100_000, "not valid JSON"),
        ('{"algo": "ppo", "seed": "3"}', "seed"),
        ('{"algo": "dqn"}', "algo"),
        ('{"format": 2, "algo": "ppo"}', "format"),
        ("[]", "JSON object"),
    ):
        path.write_text(text)
        with pytest.raises(NmGymError, match=what) as info:
            load_config(path)
        assert str(path) in str(info.value)
    with pytest.raises(NmGymError, match="unknown"):
        config_from_dict({"algo": "ppo", "setup": "tasks"})


@pytest.mark.parametrize(
    ("argv", "name"),
    [
        (["--seed", "-1"], "seed"),
        (["--seed", "1.5"], "seed"),
        (["--norm-reward", "no"], "norm-reward"),
        (["--net-arch", "5"], "net-arch"),
        (["--drop-obs-fields", '"det_j_scaled"'], "drop-obs-fields"),
        (["--run-name", "../../x"], "run_name"),
        (["--env-id", "os:system"], "env_id"),
        (["--total-timesteps"], "total-timesteps"),
        (["--resume"], "resume"),
        ([], "--algo"),
    ],
)
def test_bad_command_lines_exit_2_with_the_value_and_leave_no_run(
    argv: list[str], name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    algo = [] if not argv or argv[0] == "--resume" else ["--algo", "ppo"]
    with pytest.raises(SystemExit) as exit_info:
        core.main([*algo, *argv, "--runs-dir", str(tmp_path / "runs")] if algo else argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert name in err and "Traceback" not in err
    assert not (tmp_path / "runs").exists()


RECIPES = Path(__file__).resolve().parent.parent / "train" / "recipes"


@pytest.mark.parametrize("recipe", sorted(p.name for p in RECIPES.glob("*.json")))
def test_every_recipe_is_a_valid_config_and_listed_with_its_command(recipe: str) -> None:
    """A recipe is the --config of the command its README row gives (``_ars`` files: ARS, the others PPO)."""
    algo = "ars" if recipe.endswith("_ars.json") else "ppo"
    config_from_dict({"algo": algo, **json.loads((RECIPES / recipe).read_text())}, recipe)
    assert f"`{recipe}`" in (RECIPES / "README.md").read_text()
