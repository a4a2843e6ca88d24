"""The tools around a run: rl-zoo3 files, shipping, training curves and the combined evaluation."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import yaml

from nm_gym.envs.circle_tracking import EPISODE_METRICS
from nm_gym.errors import NmGymError
from nm_gym.train import evaluate, plots, ship, zoo
from nm_gym.train.agent import SHIPPED_AGENT, load_agent, resolve_agent_dir
from nm_gym.train.config import SACConfig, load_config, make_config
from nm_gym.train.core import INFO_KEYWORDS, main, resolve_config
from nm_gym.train.references import cs_metrics, nm_case

SHORT_TASK = {"duration": 10.0, "ramp_time": 2.0}
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A PPO run of 512 steps in a 10 s task (each env ends an episode; two evaluations)."""
    runs = tmp_path_factory.mktemp("runs")
    argv = [
        *("--n-steps", "64", "--batch-size", "64", "--n-epochs", "1", "--total-timesteps", "512"),
        *("--eval-freq", "256", "--checkpoint-freq", "0", "--progress-bar", "false", "--tensorboard", "false"),
        *("--net-arch", "[8]", "--env-kwargs", json.dumps(SHORT_TASK), "--runs-dir", str(runs)),
    ]
    return main("ppo", argv).run_dir


def test_zoo_refuses_what_its_yaml_cannot_express() -> None:
    with pytest.raises(NmGymError, match="constraint"):
        zoo.zoo_hyperparams(make_config("ppo", {"constraint": "lagrangian"}))


def test_zoo_files_are_the_default_configs(tmp_path: Path) -> None:
    assert zoo.main(["--out-dir", str(tmp_path)]) == 0
    for algo, name in (("ppo", "nm_gym.yml"), ("sac", "nm_gym_sac.yml")):
        text = (tmp_path / name).read_text()
        # The shipped files are the generated ones (regenerate after changing a default).
        assert text == (zoo.HYPERPARAMS_DIR / name).read_text(), f"train/hyperparams/{name} is stale"
        config = resolve_config(make_config(algo, zoo.ZOO_OVERRIDES))
        (entry,) = yaml.safe_load(text).values()
        assert entry["n_timesteps"] == config.total_timesteps and entry["n_envs"] == config.n_envs
        assert entry["env_kwargs"] == config.env_kwargs
        assert entry["monitor_kwargs"] == f"dict(info_keywords={tuple(INFO_KEYWORDS)!r})"
        wrappers = [next(iter(w)) for w in entry["env_wrapper"]]
        assert wrappers == ["nm_gym.train.wrappers.NaturalMotionResidual", "nm_gym.train.wrappers.DropObservationFields"]
        nm = entry["env_wrapper"][0]["nm_gym.train.wrappers.NaturalMotionResidual"]
        assert nm == {
            "b_rad_s_m3": config.nm_gain_rad_s_m3,
            "log_step": config.log_gain_step,
            "log_min": config.log_gain_min,
            "log_max": config.log_gain_max,
            "target": True,
            "smoothing": config.log_gain_smoothing,
            "observe": config.observe_log_gain,
        }


def test_ship_copies_the_chosen_model_with_its_stats_and_config(tiny_run: Path, tmp_path: Path) -> None:
    assert ship.main([str(tiny_run), "--name", "tiny", "--model-file", "best_model.zip", "--out-root", str(tmp_path)]) == 0
    out = tmp_path / "tiny"
    assert (out / "model.zip").read_bytes() == (tiny_run / "best_model.zip").read_bytes()
    assert (out / "vecnormalize.pkl").read_bytes() == (tiny_run / "best_vecnormalize.pkl").read_bytes()
    assert load_config(out / "config.json") == load_config(tiny_run / "config.json")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"] == tiny_run.name and summary["model_file"] == "best_model.zip"
    assert (out / "training_curve.png").read_bytes().startswith(_PNG_MAGIC)
    load_agent(out)  # a shipped agent loads as it is
    with pytest.raises(SystemExit) as exit_info:  # a missing model is named
        ship.main([str(tiny_run), "--name", "tiny2", "--model-file", "nope_model.zip", "--out-root", str(tmp_path)])
    assert exit_info.value.code == 2 and not (tmp_path / "tiny2").exists()
    with pytest.raises(NmGymError, match="plain directory name"):
        ship.ship(tiny_run, "../escape", "best_model.zip", tmp_path)


def test_plots_reads_the_run_logs(tiny_run: Path, tmp_path: Path) -> None:
    curve = plots.load_curve(tiny_run)
    monitor_rows = sum(len(p.read_text().splitlines()) - 2 for p in (tiny_run / "monitor").glob("*.monitor.csv"))
    assert curve.train_steps.size == monitor_rows >= 2
    assert curve.train_steps[-1] <= 512 and list(curve.eval_steps) == [256, 512]
    out = tmp_path / "curve.png"
    assert plots.main([str(tiny_run), "--out", str(out), "--cs1-m", "0.3", "--nm3-m", "0.4"]) == 0
    assert out.read_bytes().startswith(_PNG_MAGIC)
    with pytest.raises(SystemExit) as exit_info:
        plots.main([str(tmp_path)])
    assert exit_info.value.code == 2


def test_evaluate_a_run_writes_its_metrics_and_references(tiny_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    assert evaluate.main(["--agent", str(tiny_run), "--no-ceiling", "--no-nm-power", "--json", str(out), "--pareto", ""]) == 0
    data = json.loads(out.read_text())
    agent = load_agent(tiny_run)
    metrics = agent.evaluate(seed=0).to_dict()
    assert list(data["learned"])[: len(EPISODE_METRICS)] == list(EPISODE_METRICS)
    assert {k: data["learned"][k] for k in EPISODE_METRICS} == {k: metrics[k] for k in EPISODE_METRICS}
    kwargs = agent.config.env_kwargs
    assert data["env_kwargs"] == kwargs and data["ceiling_m"] is None
    assert data["references"]["CS-1"]["distance_m"] == cs_metrics(kwargs).distance_m
    b3, nm3 = nm_case("NM-3", kwargs)
    assert data["references"]["NM-3"]["b"] == b3
    assert data["ratios"]["distance_vs_nm3"] == pytest.approx(metrics["distance_m"] / nm3.distance_m)
    assert data["cap"] == {"metric": "peak_joint_torque_nm", "value": kwargs["joint_torque_limits"]}
    # Any task: the env kwargs go on top of the agent's, the references follow them.
    other = tmp_path / "other.json"
    task = tmp_path / "task.json"
    task.write_text(json.dumps({"duration": 6.0, "ramp_time": 1.0}))
    assert evaluate.main(["--agent", str(tiny_run), "--no-ceiling", "--no-nm-power", "--env-kwargs", str(task), "--json", str(other)]) == 0
    moved = json.loads(other.read_text())
    assert moved["env_kwargs"]["duration"] == 6.0 and moved["learned"]["duration_s"] <= 6.0 + 1e-9
    assert moved["references"]["CS-1"]["distance_m"] == cs_metrics({**kwargs, "duration": 6.0, "ramp_time": 1.0}).distance_m
    assert moved["references"]["CS-1"]["distance_m"] < data["references"]["CS-1"]["distance_m"]


def test_evaluate_runs_a_search_schedule_next_to_the_agent(tiny_run: Path, tmp_path: Path) -> None:
    from nm_gym.policies import PhaseModulatedNMPower
    from nm_gym.rollout import make_env, rollout

    search_file = tmp_path / "search.json"
    search_file.write_text(json.dumps({"best": {"k": 2.0, "p": 0.4, "a": [0.1], "b": [0.0], "distance_m": 99.0}}))
    out = tmp_path / "eval.json"
    assert evaluate.main(["--agent", str(tiny_run), "--no-ceiling", "--no-nm-power", "--search", str(search_file), "--json", str(out), "--pareto", ""]) == 0
    data = json.loads(out.read_text())
    env = make_env(load_agent(tiny_run).config.env_kwargs)
    try:
        want = rollout(env, PhaseModulatedNMPower.from_env(env, 2.0, 0.4, [0.1], [0.0])).metrics.distance_m
    finally:
        env.close()
    assert data["references"]["search"]["distance_m"] == pytest.approx(want) and data["references"]["search"]["file"] == str(search_file)
    assert data["ratios"]["distance_vs_search"] == pytest.approx(data["learned"]["distance_m"] / want)


def test_evaluate_refuses_bad_input_with_exit_2(tiny_run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    def refused(*argv: str) -> str:
        with pytest.raises(SystemExit) as exit_info:
            evaluate.main(["--no-ceiling", "--json", "", "--pareto", "", *argv])
        assert exit_info.value.code == 2
        return capsys.readouterr().err

    missing = tmp_path / "missing.json"
    assert str(missing) in refused("--agent", str(tiny_run), "--env-kwargs", str(missing))
    assert "radius" in refused("--agent", str(tiny_run), "--env-kwargs", '{"radius": -1}')
    assert "nope.zip" in refused("--agent", str(tiny_run), "--model-file", "nope.zip")
    assert str(missing) in refused("--agent", str(tiny_run), "--search", str(missing))
    with pytest.raises(SystemExit) as exit_info:  # an output that cannot be written, before any run
        evaluate.main(["--agent", str(tiny_run), "--json", str(tmp_path), "--pareto", ""])
    assert exit_info.value.code == 2 and "--json" in capsys.readouterr().err
    # A model whose spaces do not match the directory's config: the config hides no
    # observation field, the model was trained with eight hidden.
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    for name in ("model.zip", "vecnormalize.pkl"):
        shutil.copyfile(tiny_run / name, wrong / name)
    config = json.loads((tiny_run / "config.json").read_text())
    (wrong / "config.json").write_text(json.dumps({**config, "drop_obs_fields": []}))
    assert "does not fit its config.json" in refused("--agent", str(wrong))
    # ... or of another algorithm.
    sac_fields = {f.name for f in dataclasses.fields(SACConfig)}
    (wrong / "config.json").write_text(json.dumps({k: v for k, v in config.items() if k in sac_fields} | {"algo": "sac"}))
    assert "holds a ppo model" in refused("--agent", str(wrong))


@pytest.mark.skipif(not (resolve_agent_dir(SHIPPED_AGENT) / "model.zip").is_file(), reason="no shipped agent")
def test_evaluate_the_shipped_agent_in_its_own_task(tmp_path: Path) -> None:
    out = tmp_path / "learned.json"
    assert evaluate.main(["--no-ceiling", "--json", str(out), "--pareto", str(tmp_path / "pareto.png")]) == 0
    data = json.loads(out.read_text())
    refs = data["references"]
    # The cap of the matched-torque set-up is CS-1's peak torque, and NM-3 matches it.
    assert data["cap"]["value"] == refs["CS-1"]["peak_joint_torque_nm"]
    assert refs["NM-3"]["peak_joint_torque_nm"] == pytest.approx(data["cap"]["value"], rel=2e-3)
    assert refs["NM-1"]["distance_m"] == pytest.approx(refs["CS-1"]["distance_m"], rel=2e-3)
    assert not data["learned"]["joint_torque_limit"] and data["learned"]["peak_joint_torque_nm"] <= data["cap"]["value"]
    assert data["ratios"]["distance_vs_nm3"] == pytest.approx(data["learned"]["distance_m"] / refs["NM-3"]["distance_m"])
    # NM-p*, the rival a learned profile must beat, under the same cap.
    assert refs["NM-p*"]["peak_joint_torque_nm"] == pytest.approx(data["cap"]["value"], rel=2e-3) and 0.0 < refs["NM-p*"]["p"] < 1.0
    assert refs["NM-p*"]["distance_m"] > refs["NM-3"]["distance_m"]
    assert data["ratios"]["distance_vs_nm_p_star"] == pytest.approx(data["learned"]["distance_m"] / refs["NM-p*"]["distance_m"])
    assert not (tmp_path / "pareto.png").exists()  # no pareto.json next to it: nothing to redraw on
    reproduction = Path(__file__).resolve().parent.parent / "results" / "pareto.json"
    if reproduction.is_file():  # with the reproduction's families: redrawn with the learned point
        shutil.copyfile(reproduction, tmp_path / "pareto.json")
        assert evaluate.main(["--no-ceiling", "--json", "", "--pareto", str(tmp_path / "pareto.png")]) == 0
        assert (tmp_path / "pareto.png").read_bytes().startswith(_PNG_MAGIC)


def test_throughput_parts_are_positive_and_add_up_to_the_iteration() -> None:
    from nm_gym.train.throughput import format_table, measure

    r = measure({"n_steps": 64, "batch_size": 64, "n_epochs": 1, "net_arch": [8], "env_kwargs": {"duration": 10.0, "ramp_time": 2.0}}, iterations=2)
    assert r["steps"] == 2 * 2 * 64 and r["n_envs"] == 2
    parts = [r[k] for k in ("env_s", "policy_s", "collect_other_s", "update_s")]
    assert all(p > 0.0 for p in parts)
    assert sum(parts) <= r["total_s"] * 1.001  # the parts are disjoint pieces of the iteration
    assert r["steps_per_s"] == pytest.approx(r["steps"] / r["total_s"])
    assert "| x |" in format_table({"x": r})
    with pytest.raises(NmGymError, match="iterations"):
        measure({}, iterations=0)


def test_ars_throughput_times_sb3s_build_and_ours_on_the_same_episodes() -> None:
    from nm_gym.train.throughput import format_ars_table, measure_ars

    overrides = {"nm_base": "nm-3", "env_kwargs": {"duration": 10.0, "ramp_time": 2.0}}
    results = {build: measure_ars(build, episodes=2, overrides=overrides) for build in ("sb3", "nm_gym")}
    assert results["sb3"]["policy_class"] == "ARSLinearPolicy" and results["nm_gym"]["policy_class"] == "LeanLinearPolicy"
    for r in results.values():
        assert r["steps"] == 2 * 200  # two 10 s episodes of 0.05 s steps
        # Each part is a difference of nested timers: all positive only if the timers nest as documented.
        assert all(r[k] > 0.0 for k in ("env_s", "vec_env_s", "normalize_s", "policy_s", "loop_other_s"))
    assert results["sb3"]["mean_return"] == results["nm_gym"]["mean_return"]  # the same episodes
    assert "| nm_gym | LeanLinearPolicy |" in format_ars_table(results)
    with pytest.raises(NmGymError, match="build"):
        measure_ars("fast")
    with pytest.raises(NmGymError, match="episodes"):
        measure_ars("sb3", episodes=0)
    from nm_gym.train import throughput

    with pytest.raises(SystemExit) as exit_info:
        throughput.main(["--algo", "ars", "--episodes", "0"])
    assert exit_info.value.code == 2
