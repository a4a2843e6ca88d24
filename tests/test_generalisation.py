"""Training on the task family and the generalisation protocol (nm_gym.train.generalisation)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import nm_gym
from nm_gym.policies import NaturalMotionPower
from nm_gym.rollout import make_env, rollout
from nm_gym.errors import NmGymError
from nm_gym.tasks import Task, load_task_set
from nm_gym.train.config import make_config
from nm_gym.train.core import make_agent_env, resolve_config
from nm_gym.train.generalisation import (
    GeneralisationSettings,
    choose_checkpoint,
    evaluate_on_tasks,
    lower_median_seed,
    main,
    run_generalisation,
    stratified_iqm,
    validation_score,
)
from nm_gym.train.lagrangian import PeakTorqueCost, relative_excess
from nm_gym.train.references import task_nm_power_gain
from nm_gym.train.wrappers import NaturalMotionResidual

# A short task of the family (fast episodes).
SHORT = Task(torque_cap_nm=0.5, radius_m=0.15, singular_distance_m=0.03, start_phase_rad=3.0, duration_s=12.0, ramp_time_s=3.0)
# A resolved-looking gain and exponent, so that no test runs the NM-p* search.
TASKS_CONFIG = {"setup": "tasks", "env_id": nm_gym.PATH_TRACKING_ENV_ID, "nm_gain_rad_s_m3": 3.6, "nm_power_p": 0.404}


def test_task_gain_puts_nm_p_at_the_task_cap_or_speed_limit() -> None:
    p = 0.404
    k = task_nm_power_gain(SHORT.to_dict(), p)
    env = make_env({**SHORT.env_kwargs(), "joint_torque_limits": None})
    m = rollout(env, NaturalMotionPower.from_env(env, k, p)).metrics
    env.close()
    # Binding: the cap (within the probes' tolerance) or a joint speed limit (S1/S2: 57 deg/s).
    at_cap = abs(m.peak_joint_torque_nm / SHORT.torque_cap_nm - 1.0) < 0.05
    at_speed = abs(m.peak_joint_speed_rad_s / math.radians(57.0) - 1.0) < 0.05
    assert at_cap or at_speed, (m.peak_joint_torque_nm, m.peak_joint_speed_rad_s)
    assert m.peak_joint_torque_nm <= 1.05 * SHORT.torque_cap_nm
    assert task_nm_power_gain(SHORT.to_dict(), p) == k  # cached
    with pytest.raises(NmGymError, match="p must"):
        task_nm_power_gain(SHORT.to_dict(), 1.0)
    with pytest.raises(NmGymError, match="torque_cap_nm"):
        task_nm_power_gain({**SHORT.to_dict(), "torque_cap_nm": -1.0}, p)


def test_residual_takes_each_tasks_gain_on_reset() -> None:
    gains = {}

    def gain_of_task(task: dict) -> float:
        gains[task["radius_m"]] = 1.0 + task["radius_m"]
        return gains[task["radius_m"]]

    env = NaturalMotionResidual(gym.make(nm_gym.PATH_TRACKING_ENV_ID), 99.0, power_p=0.4, observe=False, gain_of_task=gain_of_task)
    for seed in (0, 1):
        _, info = env.reset(seed=seed)
        assert env.b_rad_s_m3 == gains[info["task"]["radius_m"]]
        ref = make_env(Task.from_dict(info["task"]).env_kwargs())
        ref_obs, _ = ref.reset(seed=0)
        nmp = NaturalMotionPower.from_env(ref, env.b_rad_s_m3, 0.4)
        for _ in range(5):  # the zero action is that task's NM-p
            expected = nmp(ref_obs)
            env.step(np.zeros(1, dtype=np.float32))
            ref_obs, *_ = ref.step(expected)
            assert env.unwrapped.base_env._command == pytest.approx(ref.unwrapped._command, rel=1e-6)
    assert len(gains) == 2
    bad = NaturalMotionResidual(gym.make(nm_gym.PATH_TRACKING_ENV_ID), 1.0, gain_of_task=lambda task: -1.0)
    with pytest.raises(NmGymError, match="gain_of_task"):
        bad.reset(seed=0)
    no_task = NaturalMotionResidual(gym.make(nm_gym.ENV_ID), 1.0, gain_of_task=lambda task: 1.0)
    with pytest.raises(NmGymError, match="task"):
        no_task.reset(seed=0)


def test_cost_on_the_task_family_uses_each_tasks_cap_and_charges_speed() -> None:
    env = PeakTorqueCost(gym.make(nm_gym.PATH_TRACKING_ENV_ID, task=SHORT.to_dict(), limit_mode="cost"), None, 1.0, cap_fraction=0.5)
    _, info = env.reset(seed=0)
    assert env.cap_nm == pytest.approx(0.5 * SHORT.torque_cap_nm)
    action = env.unwrapped.rate_to_action(1.5)  # fast: over half the cap and over the S1 speed limit
    done, speed_peak = False, 0.0
    while not done:
        _, _, terminated, truncated, info = env.step(action)
        assert info["cost"] >= 0.0
        speed_peak = max(speed_peak, info["cost_speed"])
        done = terminated or truncated
    assert info["joint_torque_limit"] and speed_peak > 0.0  # crossed, charged, not ended early
    expected = relative_excess(info["peak_joint_torque_nm"], 0.5 * SHORT.torque_cap_nm) + speed_peak
    assert info["episode_cost"] == pytest.approx(expected)
    with pytest.raises(NmGymError, match="limit_mode"):  # the task's cap would end the episode first
        PeakTorqueCost(gym.make(nm_gym.PATH_TRACKING_ENV_ID), None)
    with pytest.raises(NmGymError, match="cap_fraction"):
        PeakTorqueCost(gym.make(nm_gym.PATH_TRACKING_ENV_ID, limit_mode="cost"), None, cap_fraction=0.0)


def test_tasks_setup_trains_in_cost_mode_and_evaluates_with_each_cap() -> None:
    config = resolve_config(make_config("ppo", {**TASKS_CONFIG, "constraint": "lagrangian", "env_kwargs": {"task": SHORT.to_dict()}}))
    train_env, eval_env = make_agent_env(config, training=True), make_agent_env(config)
    assert train_env.unwrapped.params.limit_mode == "cost" and eval_env.unwrapped.params.limit_mode == "terminate"
    train_env.reset(seed=0)
    assert train_env.get_wrapper_attr("cap_nm") == pytest.approx(config.cost_cap_fraction * SHORT.torque_cap_nm)
    assert train_env.get_wrapper_attr("b_rad_s_m3") == pytest.approx(config.nm_gain_fraction * task_nm_power_gain(SHORT.to_dict(), 0.404))


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"setup": "tasks"}, "env_id"),  # the circle env with the tasks set-up
        ({"env_id": nm_gym.PATH_TRACKING_ENV_ID}, "setup"),
        ({**TASKS_CONFIG, "nm_base": "nm-3"}, "nm_base"),
        ({**TASKS_CONFIG, "env_kwargs": {"radius": 0.1}}, "radius"),
        ({**TASKS_CONFIG, "env_kwargs": {"task": {"torque_cap_nm": -1}}}, "torque_cap_nm"),
    ],
)
def test_tasks_setup_refuses_bad_combinations(overrides: dict, field: str) -> None:
    with pytest.raises(NmGymError, match=field):
        make_config("ppo", overrides)


def test_nm_p_base_is_calibrated_to_the_cap_at_the_given_p() -> None:
    from nm_gym.train.references import nm_power_gain

    short = {"duration": 10.0, "ramp_time": 2.0}
    config = resolve_config(make_config("ppo", {"nm_base": "nm-p", "nm_power_p": 0.25, "env_kwargs": short}))
    k = nm_power_gain(config.env_kwargs, 0.25)
    assert config.nm_power_p == 0.25 and config.nm_gain_rad_s_m3 == pytest.approx(config.nm_gain_fraction * k)
    env = make_env({**config.env_kwargs, "joint_torque_limits": None})
    peak = rollout(env, NaturalMotionPower.from_env(env, k, 0.25)).metrics.peak_joint_torque_nm
    assert peak == pytest.approx(config.env_kwargs["joint_torque_limits"], rel=0.005)
    with pytest.raises(NmGymError, match="nm_base"):
        make_config("ppo", {"nm_base": "nm-p", "setup": "default", "constraint": "none"})


def test_stratified_bootstrap_resamples_seeds_within_tasks() -> None:
    tasks_differ = np.tile(np.array([1.0, 2.0, 3.0, 4.0]), (5, 1))  # every seed the same on each task
    agg = stratified_iqm(tasks_differ, n_resamples=500)
    assert agg["iqm_ci"] == [pytest.approx(agg["iqm"])] * 2  # no seed spread: a plain bootstrap over entries would be wide
    rng = np.random.default_rng(0)
    noisy = tasks_differ + rng.normal(0.0, 0.2, size=tasks_differ.shape)
    agg = stratified_iqm(noisy, n_resamples=2000)
    assert agg["iqm_ci"][0] < agg["iqm"] < agg["iqm_ci"][1]
    with pytest.raises(NmGymError, match="matrix"):
        stratified_iqm(np.ones((1, 3)))


def test_validation_score_counts_a_task_over_the_cap_as_zero() -> None:
    refs = [{"NM-3_m": 2.0}, {"NM-3_m": 1.0}, {"NM-3_m": 4.0}]
    episodes = [{"distance_m": 3.0, "under_cap": True}, {"distance_m": 9.0, "under_cap": False}, {"distance_m": 6.0, "under_cap": True}]
    assert validation_score(episodes, refs) == 1.5  # median of 1.5, 0, 1.5
    assert lower_median_seed([{"seed": 3, "x": 2.0}, {"seed": 1, "x": 1.0}, {"seed": 2, "x": 3.0}, {"seed": 0, "x": 2.0}], "x") == 0


@pytest.mark.slow
def test_protocol_smoke_run_chooses_on_validation_and_reports_test(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    settings = GeneralisationSettings(
        seeds=[0, 1],
        total_timesteps=1200,
        checkpoint_every=600,
        config={**TASKS_CONFIG, "n_envs": 2, "n_steps": 300, "batch_size": 300, "n_epochs": 1, "eval_freq": 0, "tensorboard": False},
        runs_dir=str(tmp_path / "runs"),
        out=str(tmp_path / "gen.json"),
        figure=str(tmp_path / "gen.png"),
        agents_dir=str(tmp_path / "generalist"),
        max_tasks=2,
        n_resamples=200,
    )
    doc = run_generalisation(settings, show_progress=False)
    assert json.loads(Path(settings.out).read_text())["median_seed"] == doc["median_seed"]
    assert Path(settings.figure).is_file()
    for row in doc["rows"]:
        curve = row["validation_curve"]
        assert [c["timesteps"] for c in curve] == [600, 1200]
        # Chosen on validation, feasible first: no checkpoint keeps more tasks under the cap,
        # and none that keeps as many scores higher.
        most = max(c["under_cap"] for c in curve)
        assert row["validation_under_cap"] == most
        assert row["validation_score"] == max(c["score"] for c in curve if c["under_cap"] == most)
        assert row["test_n_tasks"] == 2 and len(row["test_tasks"]) == 2
        assert [t["task"] for t in row["test_tasks"]] == [t.to_dict() for t in load_task_set("test")[:2]]
    # --show prints the tables of the results file; a file that is not one exits 2.
    capsys.readouterr()
    assert main(["--show", settings.out]) == 0
    assert f"median seed {doc['median_seed']['seed']}:" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--show", settings.figure])
    # The safety layer's measurement reads the seeds' chosen checkpoints from the results file.
    from nm_gym.train import safety

    capsys.readouterr()
    assert safety.main(["--results", settings.out, "--max-tasks", "1", "--margins", "0"]) == 0
    printed = capsys.readouterr().out
    assert "layer alone, full speed" in printed and all(f"| {r['seed']} | {r['chosen_timesteps']} |" in printed for r in doc["rows"])
    with pytest.raises(SystemExit):
        safety.main(["--results", settings.out, "--margins", "0.7"])
    # --score-run prints the same validation curve for a run directory.
    capsys.readouterr()
    assert main(["--score-run", doc["rows"][0]["run_dir"], "--max-tasks", "2"]) == 0
    printed = capsys.readouterr().out
    for c in doc["rows"][0]["validation_curve"]:
        assert f"| {c['timesteps']} | {c['score']:.3f} | {c['under_cap']}/2 |" in printed
    # The shipped agent is the chosen checkpoint of the shipped seed, and evaluates to its test row.
    from nm_gym.train.agent import load_agent

    agent = load_agent(settings.agents_dir)
    row = next(r for r in doc["rows"] if r["seed"] == doc["shipped_seed"]["seed"])
    episodes = evaluate_on_tasks(agent, [t["task"] for t in row["test_tasks"]])
    assert [e["distance_m"] for e in episodes] == pytest.approx([t["distance_m"] for t in row["test_tasks"]])
    # Lockstep evaluation equals one episode at a time.
    single = agent.evaluate(seed=0, task=row["test_tasks"][1]["task"])
    assert single.distance_m == pytest.approx(episodes[1]["distance_m"])
    # train.evaluate runs a task-family agent on any task, with that task's references, and writes learned.json's keys.
    from nm_gym.envs.circle_tracking import EPISODE_METRICS
    from nm_gym.train import evaluate

    task = row["test_tasks"][0]["task"]
    out = tmp_path / "task0.json"
    assert evaluate.main(["--agent", settings.agents_dir, "--env-kwargs", json.dumps({"task": task}), "--json", str(out), "--no-ceiling", "--no-nm-power"]) == 0
    doc = json.loads(out.read_text())
    assert list(doc["learned"])[: len(EPISODE_METRICS)] == list(EPISODE_METRICS)
    assert doc["learned"]["distance_m"] == pytest.approx(row["test_tasks"][0]["distance_m"])
    assert doc["cap"]["value"] == task["torque_cap_nm"]
    assert doc["ratios"]["distance_vs_nm3"] == pytest.approx(doc["learned"]["distance_m"] / doc["references"]["NM-3"]["distance_m"])
    with pytest.raises(SystemExit) as exc:
        evaluate.main(["--agent", settings.agents_dir, "--env-kwargs", "{}", "--no-ceiling", "--no-nm-power"])
    assert exc.value.code == 2


def test_checkpoint_selection_puts_the_cap_first_or_takes_the_best_score() -> None:
    curve = [
        {"timesteps": 50, "score": 1.30, "under_cap": 22, "n_tasks": 24},
        {"timesteps": 100, "score": 1.10, "under_cap": 24, "n_tasks": 24},
        {"timesteps": 150, "score": 1.20, "under_cap": 24, "n_tasks": 24},
        {"timesteps": 200, "score": 1.30, "under_cap": 23, "n_tasks": 24},
        {"timesteps": 250, "score": 1.20, "under_cap": 24, "n_tasks": 24},
    ]
    assert choose_checkpoint(curve, "feasible-first")["timesteps"] == 250  # most under the cap, best score, later
    assert choose_checkpoint(curve, "score")["timesteps"] == 200  # best score, later
    with pytest.raises(NmGymError, match="selection"):
        choose_checkpoint(curve, "best")
    with pytest.raises(NmGymError, match="no checkpoint"):
        choose_checkpoint([], "score")


@pytest.mark.slow
def test_validation_only_run_scores_checkpoints_and_runs_no_test_episode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Only the validation references exist: a run that needed the test set would stop.
    refs = tmp_path / "refs_{set}.json"
    Path(str(refs).format(set="validation")).write_text((Path(__file__).resolve().parent.parent / "results" / "task_references_validation.json").read_text())
    out = tmp_path / "pilot.json"
    argv = [
        "--validation-only", "--references", str(refs), "--seeds", "0,1", "--total-timesteps", "600", "--checkpoint-every", "300", "--max-tasks", "2",
        "--config", json.dumps({**TASKS_CONFIG, "n_envs": 1, "n_steps": 300, "batch_size": 300, "n_epochs": 1}),
        "--runs-dir", str(tmp_path / "runs"), "--out", str(out), "--figure", str(tmp_path / "f.png"),
        "--agents-dir", str(tmp_path / "agent"), "--workers", "1",
    ]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert doc["validation_only"] is True and doc["settings"]["selection"] == "feasible-first"
    assert not (tmp_path / "f.png").exists() and not (tmp_path / "agent").exists()
    for row in doc["rows"]:
        assert not any(k.startswith("test") for k in row)
        assert row["chosen_timesteps"] == choose_checkpoint(row["validation_curve"], "feasible-first")["timesteps"]
        assert f"| {row['seed']} | " in printed
    assert "no test episode was run" in printed
    assert main(["--show", str(out)]) == 0


@pytest.mark.parametrize(
    ("argv", "name"),
    [
        (["--seeds", "3"], "seeds"),
        (["--total-timesteps", "0"], "total_timesteps"),
        (["--checkpoint-every", "-5"], "checkpoint_every"),
        (["--max-tasks", "-1"], "max_tasks"),
        (["--config", '{"seed": 1}'], "seed"),
        (["--config", '{"setup": "matched-torque", "env_id": "nm_gym/PA10CircleTracking-v0"}'], "tasks"),
        (["--references", "refs.json"], "references"),
        (["--address", "ray://x:10001"], "address"),
        (["--references", "/nonexistent/{set}.json"], "task references"),
    ],
)
def test_bad_settings_exit_2_before_training(argv: list[str], name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--runs-dir", str(tmp_path / "runs"), "--out", str(tmp_path / "g.json"), "--figure", ""])
    assert exc.value.code == 2
    assert name in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_base_sweep_scores_scripted_bases_on_validation_tasks_only(capsys: pytest.CaptureFixture[str]) -> None:
    from nm_gym.train.generalisation import base_sweep

    rows = base_sweep(powers=(0.0, 0.2), fractions=(0.9,), max_tasks=1)
    assert [(r["p"], r["fraction"]) for r in rows] == [(0.0, 0.9), (0.2, 0.9)]
    assert all(r["n_tasks"] == 1 and 0.0 <= r["score"] < 3.0 for r in rows)
    # NM at 0.9 of the task's k is NM a little below that task's NM-3: a score a little below 1.
    assert 0.8 < rows[0]["score"] < 1.0
    assert main(["--base-sweep", "--max-tasks", "1"]) == 0
    assert "| 0.200 | 0.95 |" in capsys.readouterr().out


def test_results_hold_no_machine_path_for_the_agents_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from nm_gym.train.protocol import portable_path

    monkeypatch.chdir(tmp_path)
    assert portable_path(str(tmp_path / "train" / "agents" / "x")) == "train/agents/x"
    assert portable_path("train/agents/x") == "train/agents/x"
    assert portable_path("/elsewhere/agents") == "/elsewhere/agents"  # outside the working directory: kept


@pytest.mark.parametrize("name", ["rl_generalisation.json", "rl_generalisation_2.json"])
def test_readme_shows_the_committed_generalisation_runs_as_show_prints_them(name: str) -> None:
    """The README's generalisation tables are what ``--show results/<name>`` prints of the committed results."""
    from nm_gym.train.generalisation import format_summary

    root = Path(__file__).resolve().parent.parent
    readme = (root / "README.md").read_text()
    assert f"--show results/{name}" in readme
    for line in format_summary(json.loads((root / "results" / name).read_text())).splitlines():
        assert line in readme, line
