"""The seed protocol (nm_gym.train.protocol): statistics, the default-seed rule, bad input, tiny runs."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from nm_gym.errors import NmGymError
from nm_gym.train import protocol
from nm_gym.train.protocol import ProtocolSettings, aggregate, default_seed, iqm, parse_seeds, training_violations

# A tiny task and budget: 10 s episodes, 2 rollouts of 2 envs x 64 steps per seed.
_TINY_CONFIG = {
    "env_kwargs": {"duration": 10.0, "ramp_time": 2.0},
    **{"n_steps": 64, "batch_size": 64, "n_epochs": 1, "eval_freq": 128, "checkpoint_freq": 0, "net_arch": [8], "tensorboard": False},
}


def test_iqm_is_the_mean_of_the_middle_half_and_its_interval_covers_it() -> None:
    x = [8.0, 1.0, 2.0, 7.0, 3.0, 6.0, 4.0, 5.0]
    assert iqm(x) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert iqm([1.0, 2.0, 3.0, 100.0]) == pytest.approx(2.5)  # an outlier does not move it
    agg = aggregate(x, n_resamples=2000)
    assert agg["n"] == 8 and agg["mean"] == pytest.approx(4.5)
    for name in ("iqm", "mean"):
        lo, hi = agg[f"{name}_ci"]
        assert lo < agg[name] < hi and hi - lo < 7.0
    assert aggregate(x, n_resamples=2000) == agg  # seeded: reproducible
    wide = aggregate([1.0, 9.0, 1.0, 9.0, 1.0, 9.0, 1.0, 9.0], n_resamples=2000)
    assert wide["mean_ci"][1] - wide["mean_ci"][0] > agg["mean_ci"][1] - agg["mean_ci"][0] - 1e-9
    assert aggregate([2.0, 2.0, 2.0]) == {"n": 3, "iqm": 2.0, "iqm_ci": [2.0, 2.0], "mean": 2.0, "mean_ci": [2.0, 2.0]}
    with pytest.raises(NmGymError, match="ratios"):
        aggregate([1.0])
    with pytest.raises(NmGymError, match="ratios"):
        aggregate([1.0, np.nan])


def test_default_seed_is_the_lower_median_by_distance() -> None:
    rows = [{"seed": s, "distance_m": d} for s, d in zip(range(8), (4.0, 3.0, 5.0, 1.0, 4.5, 2.0, 3.5, 6.0))]
    # ascending: 1.0 (3), 2.0 (5), 3.0 (1), 3.5 (6), 4.0 (0), ...: rank (8 - 1) // 2 = 3 -> seed 6
    assert default_seed(rows) == 6
    assert default_seed(rows[:3]) == 0  # 3.0, 4.0, 5.0: the median, seed 0


def test_bad_settings_are_refused_before_training(tmp_path: Path) -> None:
    assert parse_seeds("0-3,8") == [0, 1, 2, 3, 8]
    with pytest.raises(NmGymError, match="--seeds"):
        parse_seeds("a-b")
    for kwargs, name in (
        ({"seeds": [1]}, "seeds"),
        ({"seeds": [1, 1]}, "seeds"),
        ({"workers": 0}, "workers"),
        ({"backend": "slurm"}, "backend"),
        ({"address": "auto"}, "address"),
        ({"config": {"seed": 3}}, "seed"),
        ({"config": {"learning_rate": -1.0}}, "learning_rate"),
        ({"config": {"constraint": "lagrangian", "lagrangian_lr": 0.0}}, "lagrangian_lr"),
    ):
        with pytest.raises(NmGymError, match=name):
            ProtocolSettings(**kwargs).validate()
    with pytest.raises(SystemExit) as exit_info:
        protocol.main(["--config", "[1]", "--out", str(tmp_path / "p.json")])
    assert exit_info.value.code == 2 and not (tmp_path / "p.json").exists()


def test_training_violations_count_cut_and_costly_episodes(tmp_path: Path) -> None:
    (tmp_path / "monitor").mkdir()
    header = "r,l,t,distance_m,joint_torque_limit,joint_speed_limit,singular,episode_cost\n"
    rows = ["1,10,1,1.0,False,False,False,0.0", "1,10,1,1.0,True,False,False,0.0", "1,10,1,1.0,False,False,False,0.2"]
    (tmp_path / "monitor" / "0.monitor.csv").write_text('#{"t_start": 0}\n' + header + "\n".join(rows) + "\n")
    (tmp_path / "monitor" / "1.monitor.csv").write_text('#{"t_start": 0}\n' + header + "1,10,1,1.0,False,True,False,0.0\n")
    assert training_violations(tmp_path) == {"training_episodes": 4, "training_episodes_over_cap": 3}


def _tiny(tmp_path: Path, backend: str) -> dict:
    settings = ProtocolSettings(
        seeds=[0, 1],
        total_timesteps=256,
        config=_TINY_CONFIG,
        backend=backend,
        runs_dir=str(tmp_path / "runs"),
        out=str(tmp_path / "rl_protocol.json"),
        figure=str(tmp_path / "rl_protocol.png"),
        agents_dir=str(tmp_path / "agents"),
        n_resamples=200,
        ceiling=False,
        nm_power=False,
    )
    return protocol.run_protocol(settings, show_progress=False)


@pytest.mark.slow
def test_tiny_protocol_on_the_local_pool_evaluates_final_models(tmp_path: Path) -> None:
    from nm_gym.train.agent import load_agent

    doc = _tiny(tmp_path, "local")
    on_disk = json.loads((tmp_path / "rl_protocol.json").read_text())
    assert on_disk["default_seed"] == doc["default_seed"] in (0, 1)
    assert [r["seed"] for r in on_disk["rows"]] == [0, 1]
    for row in on_disk["rows"]:
        assert row["steps"] == 256 and row["cap"] > 0 and row["wall_s"] > 0
        # The row is the FINAL model's episode: the shipped copy evaluates to the same numbers.
        agent = load_agent(tmp_path / "agents" / str(row["seed"]))
        metrics = agent.evaluate(seed=0)
        assert metrics.distance_m == row["distance_m"] and metrics.peak_joint_torque_nm == row["peak_joint_torque_nm"]
        assert row["under_cap"] == (metrics.peak_joint_torque_nm <= row["cap"] and not metrics.joint_torque_limit)
        assert agent.config.run_name == "" and agent.config.runs_dir == "runs"
    ratio = [r["distance_m"] / doc["references"]["NM-3_m"] for r in doc["rows"]]
    assert doc["aggregates"]["learned_vs_nm3"]["mean"] == pytest.approx(np.mean(ratio))
    assert "learned_vs_nm_p_star" not in doc["aggregates"]  # NM-p* not asked for
    assert (tmp_path / "rl_protocol.png").read_bytes().startswith(b"\x89PNG")
    assert json.loads((tmp_path / "agents" / "default.json").read_text())["seed"] == doc["default_seed"]
    assert load_agent(tmp_path / "agents").path == tmp_path / "agents" / str(doc["default_seed"])  # the directory resolves to it


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install 'nm-gym[sweeps]')")
def test_tiny_protocol_on_ray_trains_and_ships_every_seed(tmp_path: Path) -> None:
    import ray

    try:
        doc = _tiny(tmp_path, "ray")
    finally:
        ray.shutdown()
    assert [r["seed"] for r in doc["rows"]] == [0, 1] and all(r["steps"] == 256 for r in doc["rows"])
    assert all((tmp_path / "agents" / str(r["seed"]) / "model.zip").is_file() for r in doc["rows"])
    assert json.loads((tmp_path / "rl_protocol.json").read_text())["settings"]["backend"] == "ray"


_SLEEPER = '''
import os, time
from pathlib import Path

def sleeper(payload, seed):
    Path(payload["dir"], f"{os.getpid()}.pid").write_text(str(seed))
    time.sleep(120)
    return {"seed": seed}
'''


def test_a_terminated_run_leaves_no_worker_training(tmp_path: Path) -> None:
    """SIGTERM to a run stops its pool: no worker goes on with queued seeds (the runs directory stays as it was)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    (tmp_path / "sleeper_mod.py").write_text(_SLEEPER)
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]); import sleeper_mod; from nm_gym.train.protocol import run_seeds; "
        "run_seeds(sleeper_mod.sleeper, {'dir': sys.argv[1]}, [0, 1, 2, 3], lambda row: None, workers=2)"
    )
    env = {**os.environ, "PYTHONPATH": str(tmp_path) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    parent = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], env=env)
    try:
        deadline = time.monotonic() + 60
        while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
            time.sleep(0.2)
        workers = [int(p.stem) for p in tmp_path.glob("*.pid")]
        assert len(workers) == 2
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=30) != 0
    finally:
        if parent.poll() is None:
            parent.kill()

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return True

    deadline = time.monotonic() + 10
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not any(alive(pid) for pid in workers)
    time.sleep(1.0)
    assert len(list(tmp_path.glob("*.pid"))) == 2  # no queued seed started after the signal


def test_references_run_the_search_schedule_of_a_search_base_in_the_env(tmp_path: Path) -> None:
    from nm_gym.policies import PhaseModulatedNMPower
    from nm_gym.rollout import make_env, rollout

    env_kwargs = {"duration": 10.0, "ramp_time": 2.0}
    k, p, a, b = 2.0, 0.4, [0.1], [-0.05]
    file = tmp_path / "search.json"
    file.write_text(json.dumps({"best": {"k": k, "p": p, "a": a, "b": b, "distance_m": 99.0}}))
    refs = protocol.references(env_kwargs, None, False, False, str(file))
    env = make_env(env_kwargs)
    try:
        want = rollout(env, PhaseModulatedNMPower.from_env(env, k, p, a, b)).metrics.distance_m
    finally:
        env.close()
    assert refs["search_m"] == pytest.approx(want) and refs["search_m"] != 99.0  # run again, not read from the file
    assert refs["search"]["k"] == k and refs["search"]["file"] == str(file)
    assert "search_m" not in protocol.references(env_kwargs, None, False, False)


@pytest.mark.parametrize(
    "name",
    [
        "rl_protocol.json",
        "rl_protocol_search.json",
        "rl_protocol_ars.json",
        "rl_protocol_ars_feasible.json",
        "rl_protocol_ars_1600k.json",
        "rl_protocol_ars_1600k_rep.json",
    ],
)
def test_readme_tables_are_what_show_prints_of_the_committed_results(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    root = Path(__file__).resolve().parents[1]
    assert protocol.main(["--show", str(root / "results" / name)]) == 0
    block = [line.strip() for line in capsys.readouterr().out.splitlines()]
    readme = [line.strip() for line in (root / "README.md").read_text().splitlines()]
    assert any(readme[i : i + len(block)] == block for i in range(len(readme))), f"README.md does not hold --show {name}"


def test_show_names_a_file_it_cannot_read(tmp_path: Path) -> None:
    (tmp_path / "other.json").write_text('{"rows": []}')
    for path in (tmp_path / "missing.json", tmp_path / "other.json"):
        with pytest.raises(SystemExit) as exit_info:
            protocol.main(["--show", str(path)])
        assert exit_info.value.code == 2


def test_plot_redraws_a_results_files_figure_and_needs_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    results = Path(__file__).resolve().parents[1] / "results" / "rl_protocol_ars_1600k.json"
    out = tmp_path / "figure.png"
    assert protocol.main(["--show", str(results), "--plot", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    assert f"wrote {out}" in capsys.readouterr().out
    with pytest.raises(SystemExit) as exit_info:
        protocol.main(["--plot", str(tmp_path / "other.png")])
    assert exit_info.value.code == 2 and not (tmp_path / "other.png").exists()
    assert "--show" in capsys.readouterr().err
