"""Training paths (SB3 tests/test_run.py style): tiny runs through the CLI's code path."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import nm_gym
from nm_gym.policies import ConstantSpeed, NaturalMotion
from nm_gym.rollout import rollout
from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.params import EnvParams
from nm_gym.train.agent import AGENTS_DIR, SHIPPED_AGENT, load_agent, resolve_agent_dir
from nm_gym.train.config import PPOConfig, SACConfig, load_config, make_config, parse_overrides
from nm_gym.train.core import MetricsEvalCallback, checkpoint_files, main, resolve_config, run_cli
from nm_gym.train.references import cs_metrics, nm_case, reference_env_kwargs
from nm_gym.train.setups import MATCHED_VIOLATION_PENALTY_M, cap_of, matched_torque_env_kwargs, setup_env_kwargs
from nm_gym.train.wrappers import IncrementalCommand, NaturalMotionResidual, RateLimitedTarget, wrap_env

# Tiny budgets: every callback fires at least once; 10 s episodes (200 steps) so that
# training and evaluation episodes end within the budget.
SHORT_TASK = {"duration": 10.0, "ramp_time": 2.0}
_SMOKE = {
    # The plumbing on the plain residual (the Lagrangian on NM-p* has its own smoke run, test_lagrangian).
    "ppo": ["--n-steps", "64", "--batch-size", "64", "--n-epochs", "2", "--total-timesteps", "256", "--constraint", "none", "--nm-base", "nm-3"],
    "sac": ["--learning-starts", "64", "--batch-size", "64", "--buffer-size", "2000", "--total-timesteps", "256"],
}
_COMMON = [
    *("--eval-freq", "128", "--checkpoint-freq", "128", "--progress-bar", "false", "--net-arch", "[16, 16]"),
    *("--env-kwargs", json.dumps(SHORT_TASK)),
]
# Fields of a run's config.json that do not change what is trained.
_BOOKKEEPING_FIELDS = ("seed", "runs_dir", "run_name", "progress_bar")


def _train(algo: str, tmp_path: Path, *extra: str):
    return main(algo, [*_SMOKE[algo], *_COMMON, "--runs-dir", str(tmp_path), *extra])


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory: pytest.TempPathFactory):
    return _train("ppo", tmp_path_factory.mktemp("runs"))


def test_cli_overrides_parse_into_config() -> None:
    overrides, resume = parse_overrides("ppo", ["--seed", "3", "--use-sde", "true", "--env-kwargs", '{"kp": 10}', "--net-arch", "[8]"])
    config = make_config("ppo", overrides)
    assert resume is None
    assert isinstance(config, PPOConfig)
    assert (config.seed, config.use_sde, config.env_kwargs, config.net_arch) == (3, True, {"kp": 10}, [8])
    with pytest.raises(NmGymError, match="setup"):
        make_config("sac", {"setup": "nope"})


def test_matched_torque_cap_is_cs1_peak_torque() -> None:
    kwargs = matched_torque_env_kwargs()
    cs1 = cs_metrics(kwargs)
    assert kwargs["joint_torque_limits"] == cs1.peak_joint_torque_nm
    assert kwargs["w_torque"] == kwargs["w_work"] == kwargs["w_speed"] == 0.0 and kwargs["w_distance"] == 1.0
    assert kwargs["violation_penalty"] == MATCHED_VIOLATION_PENALTY_M
    assert cap_of("matched-torque", kwargs) == ("peak_joint_torque_nm", cs1.peak_joint_torque_nm)
    # CS-1 itself keeps the cap in the matched env (the cap is measured in its action range).
    env = gym.make(nm_gym.ENV_ID, **kwargs)
    ep = rollout(env, ConstantSpeed.from_env(env, 0.279)).metrics
    assert ep.completed and not ep.joint_torque_limit
    # The cap follows the physics: a shorter task passes P at another phase of the ramp.
    assert matched_torque_env_kwargs(SHORT_TASK)["joint_torque_limits"] != kwargs["joint_torque_limits"]
    assert setup_env_kwargs("default") == {} and cap_of("default", kwargs) is None
    with pytest.raises(NmGymError, match="radius"):
        setup_env_kwargs("matched-speed", {"radius": -0.1})


def test_references_run_in_every_physics_field_and_nothing_else() -> None:
    base = reference_env_kwargs()
    # Every physics field of the env is passed on, so a new one cannot be left out ...
    assert set(EnvParams.fields_of_kind("physics")) <= set(base)
    assert base["joint_torque_limits"] is None and base["joint_speed_limits"] is None
    for name, value in (("n_substeps", 2), ("gravity", True), ("radius", 0.15), ("max_path_rate", 2.0)):
        assert reference_env_kwargs({name: value})[name] == value
    # ... while reward weights and caps do not change a reference run.
    assert reference_env_kwargs({"w_torque": 3.0, "joint_torque_limits": 0.5, "violation_penalty": 1.0}) == base
    assert cs_metrics({"w_torque": 3.0}) is cs_metrics()  # one cached run


# The protocol results file behind each shipped protocol directory (its settings name the recipe).
SHIPPED_PROTOCOL_RESULTS = {
    "protocol": "rl_protocol.json",
    "protocol_ars": "rl_protocol_ars.json",
    "protocol_ars_feasible": "rl_protocol_ars_feasible.json",
    "protocol_ars_1600k": "rl_protocol_ars_1600k.json",
}


@pytest.mark.parametrize("agents", sorted(SHIPPED_PROTOCOL_RESULTS))
def test_shipped_protocol_agents_are_their_protocol_recipe(agents: str) -> None:
    """A protocol's default seed is a seed of that protocol's configuration: every field but the bookkeeping ones matches."""
    import dataclasses

    from nm_gym.train.agent import resolve_agent_dir
    from nm_gym.train.config import config_class
    from nm_gym.train.protocol import DEFAULT_CONFIG, ProtocolSettings, seed_config

    assert SHIPPED_AGENT in SHIPPED_PROTOCOL_RESULTS  # the default agent is a protocol's
    shipped = json.loads((resolve_agent_dir(agents) / "config.json").read_text())
    results = Path(__file__).resolve().parents[1] / "results" / SHIPPED_PROTOCOL_RESULTS[agents]
    recorded = json.loads(results.read_text())
    names = {f.name for f in dataclasses.fields(ProtocolSettings)}
    settings = ProtocolSettings(**{k: v for k, v in recorded["settings"].items() if k in names})
    assert settings.algo == shipped["algo"] and recorded["default_seed"] == shipped["seed"]
    # NM-p*'s exponent and gain are calibrated numbers of the physics: taken from the shipped
    # config (resolving them again costs a minute); the shipped agent's test measures it anew.
    base = seed_config(settings, int(shipped["seed"]))
    base = make_config(settings.algo, {"nm_gain_rad_s_m3": shipped["nm_gain_rad_s_m3"], "nm_power_p": shipped["nm_power_p"]}, base=base)
    resolved = resolve_config(base).to_dict()
    # A field added after the agent was shipped is missing from its config.json and loads as its default.
    defaults = config_class(settings.algo)().to_dict()
    assert set(shipped) <= set(resolved)
    shipped = {**{name: defaults[name] for name in set(resolved) - set(shipped)}, **shipped}
    for name, value in resolved.items():
        if name in _BOOKKEEPING_FIELDS:
            continue
        if name == "env_kwargs":
            ours, theirs = EnvParams.from_kwargs(value).to_kwargs(), EnvParams.from_kwargs(shipped[name]).to_kwargs()
            for key in ours:
                if isinstance(ours[key], float):
                    assert ours[key] == pytest.approx(theirs[key], rel=0.0, abs=1e-9), key
                else:
                    assert ours[key] == theirs[key], key
        elif isinstance(value, float):
            assert value == pytest.approx(shipped[name], rel=0.0, abs=1e-9), name
        else:
            assert value == shipped[name], name
    if agents == "protocol":  # the PPO protocol's recipe is PPOConfig's defaults (the protocol adds bookkeeping only)
        recipe = {**PPOConfig().to_dict(), **DEFAULT_CONFIG}
        assert all(recipe[name] == value for name, value in recorded["settings"]["config"].items())
    # No machine paths in what is shipped.
    for path in AGENTS_DIR.rglob("config.json"):  # shipped agents and the protocol's seeds
        config = json.loads(path.read_text())
        assert (config["runs_dir"], config["run_name"]) == ("runs", ""), str(path)


def test_incremental_command_bounds_the_change_per_step() -> None:
    env = IncrementalCommand(gym.make(nm_gym.ENV_ID, **matched_torque_env_kwargs()), command_step_rad_s=0.02)
    env.reset(seed=0)
    last = 0.0
    for a in (1.0, 1.0, -1.0, 5.0, 0.5):
        env.step(np.array([a], dtype=np.float32))
        assert env.command_rad_s - last == pytest.approx(0.02 * min(max(a, -1.0), 1.0) if last + 0.02 * a >= 0 else -last, abs=1e-6)
        assert env.unwrapped._command == pytest.approx(env.command_rad_s, abs=1e-5)
        last = env.command_rad_s
    with pytest.raises(NmGymError):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(NmGymError, match="PA10CircleTrackingEnv"):  # the rate map is the nm_gym env's
        IncrementalCommand(gym.make("Pendulum-v1"))


def test_rate_limited_target_follows_log_scale_target_at_bounded_rate() -> None:
    env = RateLimitedTarget(gym.make(nm_gym.ENV_ID, **matched_torque_env_kwargs()), 0.02, 0.15)
    env.reset(seed=0)
    assert env.target_rad_s(0.0) == pytest.approx(0.2) and env.target_rad_s(1.0) == pytest.approx(4.0)
    commands = []
    for _ in range(10):
        env.step(np.array([1.0], dtype=np.float32))
        commands.append(env.command_rad_s)
    np.testing.assert_allclose(np.diff([0.15, *commands]), 0.02, atol=1e-9)
    for _ in range(200):  # a constant action settles on its target: constant speed
        env.step(np.array([0.0], dtype=np.float32))
    assert env.command_rad_s == pytest.approx(0.2)


def test_nm_residual_zero_action_is_natural_motion() -> None:
    kwargs = matched_torque_env_kwargs()
    b = 0.9 * nm_case("NM-3", kwargs)[0]
    env = NaturalMotionResidual(gym.make(nm_gym.ENV_ID, **kwargs), b)
    ref = gym.make(nm_gym.ENV_ID, **kwargs)
    nm = NaturalMotion.from_env(ref, b)
    obs, _ = env.reset(seed=0)
    ref_obs, _ = ref.reset(seed=0)
    assert env.observation_space.shape == (25,) and env.observation_space.contains(obs)
    for _ in range(30):  # the zero action sends NM's exact action, step after step
        np.testing.assert_array_equal(obs[:23], ref_obs)
        assert obs[23] == 0.0 and obs[24] == 1.0
        expected = nm(ref_obs)
        obs, *_ = env.step(np.zeros(1, dtype=np.float32))
        ref_obs, *_ = ref.step(expected)
        assert env.unwrapped._command == ref.unwrapped._command
    # The action moves the log gain by at most log_step per step, inside its range.
    for a, want in ((1.0, 0.02), (5.0, 0.04), (-0.5, 0.03)):
        obs, *_ = env.step(np.array([a], dtype=np.float32))
        assert env.log_gain == pytest.approx(want) and obs[23] == pytest.approx(want)
        assert env.command_rad_s == pytest.approx(b * float(obs[15]) * 0.01 * np.exp(want), rel=1e-3)
    env.reset(seed=0)
    assert env.log_gain == 0.0
    for _ in range(200):
        env.step(np.array([-1.0], dtype=np.float32))
    assert env.log_gain == pytest.approx(np.log(0.25))
    # Behind DropObservationFields the appended fields stay.
    wrapped = wrap_env(gym.make(nm_gym.ENV_ID, **kwargs), 0.01, ["tracking_error"], command_mode="nm-residual", nm_gain_rad_s_m3=b)
    assert wrapped.observation_space.shape == (24,) and wrapped.reset(seed=0)[0][-1] == 1.0
    with pytest.raises(NmGymError):
        env.step(np.array([np.nan], dtype=np.float32))
    # Target form: a constant action settles on its target gain, at most log_step per step,
    # or a smoothing fraction of the distance.
    tgt = NaturalMotionResidual(gym.make(nm_gym.ENV_ID, **kwargs), b, target=True)
    tgt.reset(seed=0)
    assert tgt.target_log_gain(1.0) == pytest.approx(np.log(8.0)) and tgt.target_log_gain(-1.0) == pytest.approx(np.log(0.25))
    tgt.step(np.array([0.5], dtype=np.float32))
    assert tgt.log_gain == pytest.approx(0.02)
    for _ in range(100):
        tgt.step(np.array([0.5], dtype=np.float32))
    assert tgt.log_gain == pytest.approx(0.5 * np.log(8.0))
    smooth = NaturalMotionResidual(gym.make(nm_gym.ENV_ID, **kwargs), b, log_step=1.0, target=True, smoothing=0.1)
    smooth.reset(seed=0)
    smooth.step(np.array([1.0], dtype=np.float32))
    assert smooth.log_gain == pytest.approx(0.1 * np.log(8.0))


def test_nm_power_residual_zero_action_is_nm_p_and_resolves_to_nm_p_star() -> None:
    from nm_gym.policies import NaturalMotionPower
    from nm_gym.train.references import nm_power_star

    kwargs = matched_torque_env_kwargs(SHORT_TASK)
    k, p = 2.0, 0.4
    env = NaturalMotionResidual(gym.make(nm_gym.ENV_ID, **kwargs), k, power_p=p, observe=False)
    ref = gym.make(nm_gym.ENV_ID, **kwargs)
    nmp = NaturalMotionPower.from_env(ref, k, p)
    env.reset(seed=0)
    ref_obs, _ = ref.reset(seed=0)
    for _ in range(30):  # the zero action sends NM-p's action, step after step
        expected = nmp(ref_obs)
        env.step(np.zeros(1, dtype=np.float32))
        ref_obs, *_ = ref.step(expected)
        assert env.unwrapped._command == pytest.approx(ref.unwrapped._command, rel=1e-6)
    with pytest.raises(NmGymError, match="power_p"):
        NaturalMotionResidual(gym.make(nm_gym.ENV_ID, **kwargs), k, power_p=1.0)
    # nm_base "nm-p*": the resolved config holds NM-p*'s exponent and nm_gain_fraction x its k.
    config = resolve_config(make_config("ppo", {"nm_base": "nm-p*", "env_kwargs": SHORT_TASK}))
    p_star, k_star, _ = nm_power_star(config.env_kwargs)
    assert config.nm_power_p == p_star > 0.0 and config.nm_gain_rad_s_m3 == pytest.approx(config.nm_gain_fraction * k_star)
    with pytest.raises(NmGymError, match="nm_base"):
        make_config("ppo", {"nm_base": "nm-2"})


def test_search_residual_zero_action_is_the_search_schedule(tmp_path: Path) -> None:
    from nm_gym.policies import PhaseModulatedNMPower

    kwargs = matched_torque_env_kwargs(SHORT_TASK)
    k, p, a, b = 2.0, 0.4, [0.1, -0.2], [0.05, 0.3]
    env = NaturalMotionResidual(gym.make(nm_gym.ENV_ID, **kwargs), k, power_p=p, observe=False, phase_cos=a, phase_sin=b)
    ref = gym.make(nm_gym.ENV_ID, **kwargs)
    schedule = PhaseModulatedNMPower.from_env(ref, k, p, a, b)
    env.reset(seed=0)
    ref_obs, _ = ref.reset(seed=0)
    for _ in range(60):  # the zero action sends the phase-modulated schedule's action, step after step
        expected = schedule(ref_obs)
        env.step(np.zeros(1, dtype=np.float32))
        ref_obs, *_ = ref.step(expected)
        assert env.unwrapped._command == pytest.approx(ref.unwrapped._command, rel=1e-6)
    with pytest.raises(NmGymError, match="phase_cos"):
        NaturalMotionResidual(gym.make(nm_gym.ENV_ID, **kwargs), k, phase_cos=[0.1], phase_sin=[])
    # nm_base "search": the resolved config holds the file's schedule, its k x nm_gain_fraction.
    file = tmp_path / "search.json"
    file.write_text(json.dumps({"best": {"k": k, "p": p, "a": a, "b": b, "distance_m": 1.0}}))
    config = resolve_config(make_config("ppo", {"nm_base": "search", "nm_base_file": str(file), "env_kwargs": SHORT_TASK}))
    assert (config.nm_power_p, config.nm_phase_cos, config.nm_phase_sin) == (p, a, b)
    assert config.nm_gain_rad_s_m3 == pytest.approx(config.nm_gain_fraction * k)
    # Bad input names the field or the file.
    for overrides, needle in (
        ({"nm_base": "search"}, "nm_base_file"),
        ({"nm_base_file": str(file)}, "nm_base_file"),
        ({"nm_phase_cos": [0.1], "nm_phase_sin": []}, "nm_phase_cos"),
        ({"nm_phase_cos": [float("nan")], "nm_phase_sin": [0.0]}, "nm_phase_cos"),
    ):
        with pytest.raises(NmGymError, match=needle):
            make_config("ppo", overrides)
    (tmp_path / "bad.json").write_text("{}")
    for name in ("bad.json", "missing.json"):
        with pytest.raises(NmGymError, match=name):
            resolve_config(make_config("ppo", {"nm_base": "search", "nm_base_file": str(tmp_path / name), "env_kwargs": SHORT_TASK}))


@pytest.mark.slow
def test_nm_residual_smoke_train_and_save_load(tmp_path: Path) -> None:
    result = _train("ppo", tmp_path, "--command-mode", "nm-residual", "--nm-gain-fraction", "0.8", "--observe-log-gain", "true")
    config = load_config(result.run_dir / "config.json")
    # The gain is resolved from NM-3's calibration and stored.
    assert config.command_mode == "nm-residual"
    assert config.nm_gain_rad_s_m3 == pytest.approx(0.8 * nm_case("NM-3", config.env_kwargs)[0])
    assert (result.run_dir / "best_safe_model.zip").is_file()  # NM at 0.8 b keeps the cap
    agent = load_agent(result.run_dir)
    env = agent.make_env()
    obs, _ = env.reset(seed=0)
    observations = [obs]
    for _ in range(20):
        obs, *_ = env.step(np.array([0.5], dtype=np.float32))
        observations.append(obs)
    batch = np.array(observations)
    expected, _ = result.model.predict(agent.normalize_obs(batch), deterministic=True)
    np.testing.assert_array_equal(agent.predict(batch)[0], expected)
    ckpt = sorted((result.run_dir / "checkpoints").glob("model_*_steps.zip"))[0]
    resumed = main(None, ["--resume", str(ckpt), "--total-timesteps", "384", "--runs-dir", str(tmp_path / "resumed")])
    assert load_config(resumed.run_dir / "config.json").nm_gain_rad_s_m3 == config.nm_gain_rad_s_m3


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_smoke_train_writes_run(algo: str, tmp_path: Path) -> None:
    result = _train(algo, tmp_path)
    run = result.run_dir
    assert run.parent == tmp_path and run.name.startswith("nm_gym-PA10CircleTracking-v0__" + algo + "__0__")
    for name in ("config.json", "model.zip", "vecnormalize.pkl", "best_model.zip", "best_vecnormalize.pkl", "summary.json", "eval/metrics.json"):
        assert (run / name).is_file(), name
    assert list((run / "checkpoints").glob("model_*_steps.zip")) and list((run / "checkpoints").glob("model_vecnormalize_*_steps.pkl"))
    assert list((run / "monitor").glob("*.monitor.csv")) and any((run / "tb").rglob("events.out.tfevents.*"))
    config = load_config(run / "config.json")
    assert isinstance(config, {"ppo": PPOConfig, "sac": SACConfig}[algo])
    assert config.env_kwargs["joint_torque_limits"] == matched_torque_env_kwargs(SHORT_TASK)["joint_torque_limits"]
    assert config.command_mode == "nm-residual-target" and config.nm_gain_rad_s_m3 > 0.0
    assert result.timesteps >= 256
    evals = json.loads((run / "eval" / "metrics.json").read_text())
    assert "distance_m" in evals[0]["episodes"][0]


def test_save_load_gives_identical_deterministic_actions(ppo_run) -> None:
    agent = load_agent(ppo_run.run_dir)
    env = agent.make_env()
    obs, _ = env.reset(seed=0)
    observations = [obs]
    for _ in range(20):
        obs, *_ = env.step(np.array([0.5], dtype=np.float32))
        observations.append(obs)
    batch = np.array(observations)
    expected, _ = ppo_run.model.predict(agent.normalize_obs(batch), deterministic=True)
    actual, _ = agent.predict(batch, deterministic=True)
    np.testing.assert_array_equal(actual, expected)
    # The stats are the trained ones, not a fresh VecNormalize.
    assert agent.vec_normalize is not None and agent.vec_normalize.obs_rms.count > 100


def test_resume_continues_from_checkpoint(ppo_run, tmp_path: Path) -> None:
    ckpt = sorted((ppo_run.run_dir / "checkpoints").glob("model_*_steps.zip"))[0]
    _, vecnorm, _, config_path = checkpoint_files(ckpt)
    assert vecnorm.is_file() and config_path == ppo_run.run_dir / "config.json"
    result = main(None, ["--resume", str(ckpt), "--total-timesteps", "384", "--runs-dir", str(tmp_path)])
    config = load_config(result.run_dir / "config.json")
    assert config.resume_from == str(ckpt) and config.algo == "ppo"
    assert config.env_kwargs == load_config(ppo_run.run_dir / "config.json").env_kwargs
    assert result.timesteps >= 384 and result.timesteps - int(ckpt.stem.split("_")[1]) < 384
    with pytest.raises(NmGymError, match="cannot change"):
        main("ppo", ["--resume", str(ckpt), "--setup", "default", "--runs-dir", str(tmp_path)])


@pytest.mark.parametrize("agents", sorted(SHIPPED_PROTOCOL_RESULTS))
def test_every_shipped_protocol_seed_is_its_results_row(agents: str) -> None:
    """The committed protocol tables are what the shipped final models do: each seed's episode, run again."""
    results = json.loads((Path(__file__).resolve().parents[1] / "results" / SHIPPED_PROTOCOL_RESULTS[agents]).read_text())
    assert sorted(int(p.name) for p in (AGENTS_DIR / agents).iterdir() if p.is_dir()) == [r["seed"] for r in results["rows"]]
    for row in results["rows"]:
        metrics = load_agent(AGENTS_DIR / agents / str(row["seed"])).evaluate(seed=0)
        assert metrics.distance_m == pytest.approx(row["distance_m"], rel=1e-6), row["seed"]
        assert metrics.peak_joint_torque_nm == pytest.approx(row["peak_joint_torque_nm"], rel=1e-6), row["seed"]
        assert row["under_cap"] == (metrics.peak_joint_torque_nm <= row["cap"] and not metrics.joint_torque_limit), row["seed"]


@pytest.mark.skipif(not (resolve_agent_dir(SHIPPED_AGENT) / "model.zip").is_file(), reason="no shipped agent yet")
def test_shipped_agent_keeps_the_cap_and_beats_nm3() -> None:
    agent = load_agent(SHIPPED_AGENT)
    assert agent.config.setup == "matched-torque"
    # The cap and NM-3 are measured now, in the current env, at the study's settings
    # (ramp, pose, 60 s): the agent must hold against today's CS-1, not a stored number.
    kwargs = {k: v for k, v in agent.config.env_kwargs.items() if k != "joint_torque_limits"}
    matched = matched_torque_env_kwargs(kwargs)
    cap = matched["joint_torque_limits"]
    metrics = agent.evaluate(seed=0, joint_torque_limits=cap)
    _, nm3 = nm_case("NM-3", matched)
    assert metrics.completed, metrics
    assert metrics.peak_joint_torque_nm <= cap
    assert nm3.peak_joint_torque_nm <= cap * (1.0 + 2e-3)  # baselines' calibration tolerance
    assert metrics.distance_m > 1.2 * nm3.distance_m  # the target, 1.2 x NM-3; the shipped agent: 1.50 x NM-3


@pytest.mark.parametrize(
    ("option", "value", "field"),
    [
        ("--learning-rate", "-0.001", "learning_rate"),
        ("--clip-obs", "-1", "clip_obs"),
        ("--n-steps", "0", "n_steps"),
        ("--device", "gpu", "device"),
        ("--env-kwargs", '{"radius": 0}', "radius"),
        ("--env-kwargs", '{"no_such_kwarg": 1}', "no_such_kwarg"),
    ],
)
def test_bad_option_is_refused_before_a_run_directory(option: str, value: str, field: str, tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    with pytest.raises(NmGymError, match=field):
        main("ppo", [option, value, "--runs-dir", str(runs)])
    assert not runs.exists()
    with pytest.raises(SystemExit) as exit_info:  # the command line exits 2
        run_cli("ppo", [option, value, "--runs-dir", str(runs)])
    assert exit_info.value.code == 2 and not runs.exists()


def test_sac_config_checks_its_own_options() -> None:
    for overrides, field in (({"tau": 0.0}, "tau"), ({"ent_coef": "lots"}, "ent_coef"), ({"gradient_steps": 0}, "gradient_steps")):
        with pytest.raises(NmGymError, match=field):
            make_config("sac", overrides)
    with pytest.raises(NmGymError, match="gae_lambda"):
        make_config("ppo", {"gae_lambda": 1.5})


def test_resume_refuses_another_algorithm_or_a_reached_target(ppo_run, tmp_path: Path) -> None:
    ckpt = sorted((ppo_run.run_dir / "checkpoints").glob("model_*_steps.zip"))[0]
    steps = int(ckpt.stem.split("_")[1])
    runs = tmp_path / "runs"
    with pytest.raises(NmGymError, match="ppo checkpoint"):
        main("sac", ["--resume", str(ckpt), "--runs-dir", str(runs)])
    with pytest.raises(NmGymError, match="ppo checkpoint"):
        main(None, ["--algo", "sac", "--resume", str(ckpt), "--runs-dir", str(runs)])
    for target in (steps, steps - 1):
        with pytest.raises(NmGymError, match=rf"total_timesteps \({target}\) must exceed the {steps} steps"):
            main(None, ["--resume", str(ckpt), "--total-timesteps", str(target), "--runs-dir", str(runs)])
    assert not runs.exists()


class _FakeModel:
    """What MetricsEvalCallback._maybe_save_safe asks of a model: ``save`` and the stats."""

    def __init__(self) -> None:
        self.saved: list[str] = []

    def save(self, path: str) -> None:
        self.saved.append(path)
        Path(path).write_bytes(b"model")

    def get_vec_normalize_env(self) -> None:
        return None


def _episode(distance_m: float, **flags: bool) -> dict[str, float]:
    return {"distance_m": distance_m, **{f: float(flags.get(f, False)) for f in LIMIT_FLAGS}}


@pytest.mark.parametrize("flag", LIMIT_FLAGS)
def test_best_safe_checkpoint_is_the_farthest_evaluation_that_kept_every_limit(flag: str, tmp_path: Path) -> None:
    eval_env = DummyVecEnv([lambda: gym.make(nm_gym.ENV_ID, **SHORT_TASK)])
    callback = MetricsEvalCallback(eval_env, best_model_save_path=str(tmp_path))
    callback.model = _FakeModel()
    evaluations = [
        (1_000, [_episode(3.0)]),  # safe: kept
        (2_000, [_episode(5.0, **{flag: True})]),  # farther but cut by a limit: skipped
        (3_000, [_episode(4.5), _episode(4.6, **{flag: True})]),  # one of its episodes hit a limit: skipped
        (4_000, [_episode(2.0)]),  # safe but shorter: skipped
        (5_000, [_episode(3.4), _episode(3.6)]),  # safe, farther on average: kept
    ]
    kept = []
    for steps, episodes in evaluations:
        callback.num_timesteps = steps
        callback._episodes = episodes
        before = len(callback.model.saved)
        callback._maybe_save_safe()
        if len(callback.model.saved) > before:
            kept.append(steps)
    assert kept == [1_000, 5_000]
    assert callback.best_safe_distance_m == pytest.approx(3.5)
    chosen = json.loads((tmp_path / "best_safe.json").read_text())
    assert chosen["timesteps"] == 5_000 and (tmp_path / "best_safe_model.zip").is_file()
    eval_env.close()
