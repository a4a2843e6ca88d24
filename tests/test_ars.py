"""ARS (nm_gym.train.ars): the lean linear policy is SB3's bit for bit; feasibility-checked steps halve, then drop; batched candidates update as the sequential ones.

The batched update against sb3-contrib's sequential one, under frozen observation statistics
(the same directions from the same torch seed, the same deterministic episodes): a candidate's
return agrees within 2 float32 spacings (the Monitor rounds it to 6 decimals, ARS holds it in
float32; the batched linear map rounds its float32 sums in another order than torch's),
measured 4e-6 at returns of ~16, and the step within 1e-5 of its length (measured 3e-7). The
line search keeps the same halving, bit for bit, and counts the same steps, observations and
episodes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib.ars.policies import ARSLinearPolicy
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import configure

from nm_gym.errors import NmGymError
from nm_gym.train.agent import policy_spec
from nm_gym.train.ars import FeasibleStepARS, LeanLinearPolicy, linear_rows
from nm_gym.train.config import make_config
from nm_gym.train.core import build_model
from nm_gym.train.envs import (
    ShallowInfoDummyVecEnv,
    make_agent_vec_env,
    make_env_fn,
    make_vec_env,
    normalize,
    resolve_vec_env,
)
from nm_gym.train.residual import resolve_base
from nm_gym.train.vec_env import AgentVecEnv

SHORT = {"duration": 10.0, "ramp_time": 2.0}  # 200-step episodes


def _policies(with_bias: bool) -> tuple[ARSLinearPolicy, LeanLinearPolicy]:
    obs_space = spaces.Box(-10.0, 10.0, (5,), np.float32)
    action_space = spaces.Box(-0.5, 0.5, (1,), np.float32)
    sb3 = ARSLinearPolicy(obs_space, action_space, with_bias=with_bias)
    lean = LeanLinearPolicy(obs_space, action_space, with_bias=with_bias)
    th.manual_seed(0)
    for p in sb3.parameters():
        th.nn.init.normal_(p, std=0.3)
    lean.load_state_dict(sb3.state_dict())
    return sb3, lean


@pytest.mark.parametrize("with_bias", [True, False])
def test_lean_linear_policy_predicts_sb3s_actions_bit_for_bit(with_bias: bool) -> None:
    sb3, lean = _policies(with_bias)
    rng = np.random.default_rng(0)
    for batch in (1, 3):
        obs = rng.normal(scale=3.0, size=(batch, 5)).astype(np.float32)
        expected, _ = sb3.predict(obs, deterministic=True)
        actions, state = lean.predict(obs, deterministic=True)
        assert actions.dtype == expected.dtype and actions.shape == expected.shape == (batch, 1)
        np.testing.assert_array_equal(actions, expected)
        assert state is None
    big = np.array([[50.0] * 5, [-50.0] * 5], np.float32)  # far out: clipped, like SB3's
    np.testing.assert_array_equal(lean.predict(big)[0], sb3.predict(big)[0])
    assert np.all(np.abs(lean.predict(big)[0]) == 0.5)
    obs64, one = rng.normal(size=(2, 5)), rng.normal(size=5).astype(np.float32)
    np.testing.assert_array_equal(lean.predict(obs64)[0], sb3.predict(obs64)[0])  # SB3's own path for other inputs
    np.testing.assert_array_equal(lean.predict(one)[0], sb3.predict(one)[0])
    lean.to("cpu")
    assert lean._device == th.device("cpu")


def test_feasible_step_ars_halves_a_step_whose_policy_breaks_the_constraint_then_drops_it() -> None:
    config = resolve_base(make_config("ars", {"n_delta": 2, "n_top": 2, "feasible_steps": 2, "vec_env": "dummy"}))
    name, kwargs = policy_spec(config)
    model = FeasibleStepARS(
        name,
        normalize(make_vec_env(config, None), config),
        policy_kwargs=kwargs,
        seed=0,
        n_delta=2,
        n_top=2,
        feasible_steps=2,
    )
    assert type(model.policy) is LeanLinearPolicy
    model.set_logger(configure(None, []))
    callback = CallbackList([])
    callback.init_callback(model)
    # The check itself: the zero policy (the residual's base at 0.95 x k*) keeps the constraint; full speed does not.
    model.weights = th.zeros_like(model.weights)
    model.policy.load_from_vector(model.weights.numpy())
    assert model._central_episode_feasible(callback)
    bias = th.zeros_like(model.weights)
    bias[-1] = 5.0  # the linear policy's bias: the action clipped at +1, log gain ln 8
    model.policy.load_from_vector(bias.numpy())
    assert not model._central_episode_feasible(callback)
    # Halving: infeasible, infeasible, feasible -> a quarter of the step is kept; never feasible -> dropped.
    for answers, kept, fraction in (((False, False, True), True, 0.25), ((False, False, False), False, 0.0)):
        start = th.full_like(model.weights, 0.01)
        model.weights = start.clone()
        model.policy.load_from_vector(model.weights.numpy())
        replies = iter(answers)
        steps: list[th.Tensor] = []
        model._central_episode_feasible = lambda cb, replies=replies, steps=steps: (
            steps.append(model.weights.clone()),
            next(replies),
        )[1]  # type: ignore[method-assign]
        model.evaluate_candidates = lambda w, cb, a: th.arange(4, dtype=th.float32)  # type: ignore[method-assign]  # no episodes
        model._do_one_update(callback, None)
        full = steps[0] - start
        assert model.feasibility_log[-1][1:] == (2 if kept else 3, kept)
        th.testing.assert_close(model.weights, start + fraction * full)
        th.testing.assert_close(steps[1] - start, full / 2)
        th.testing.assert_close(steps[2] - start, full / 4)
        del model._central_episode_feasible, model.evaluate_candidates
    with pytest.raises(NmGymError, match="feasible_steps"):
        FeasibleStepARS("LinearPolicy", model.env, feasible_steps=1.5)


def _sequential_and_batched(fields: dict, frozen: bool, monitor: Path | None = None) -> list[FeasibleStepARS]:
    """The same ARS config on the single env (sb3-contrib's sequential evaluation) and on the batched vector env, short episodes.

    ``frozen``: both envs' observation statistics set to the same numbers (those of a
    zero-action episode) and not updated.
    """
    config = resolve_vec_env(resolve_base(make_config("ars", {"accelerator": "numpy", **fields})))
    envs = [
        normalize(
            ShallowInfoDummyVecEnv(
                [make_env_fn(config, None if monitor is None else str(monitor / "seq" / "0"), **SHORT)]
            ),
            config,
        ),
        normalize(make_agent_vec_env(config, None if monitor is None else monitor / "batch", **SHORT), config),
    ]
    if frozen:
        rows = [envs[0].venv.reset()] + [envs[0].venv.step(np.zeros((1, 1), np.float32))[0] for _ in range(199)]
        obs = np.concatenate(rows)
        for env in envs:
            env.obs_rms.mean, env.obs_rms.var, env.obs_rms.count = obs.mean(0), obs.var(0) + 1e-4, 200.0
            env.training = False
    models = []
    for env in envs:
        model = build_model(config, env, None)
        model._setup_learn(10**6, None)
        models.append(model)
    assert models[0]._batch_env() is None and isinstance(models[1]._batch_env(), AgentVecEnv)
    return models


def _callback(model: FeasibleStepARS) -> CallbackList:
    callback = CallbackList([])
    callback.init_callback(model)
    return callback


def test_a_batched_update_equals_the_sequential_one_under_frozen_statistics() -> None:
    models = _sequential_and_batched({"n_delta": 4, "n_top": 3, "feasible_steps": 0}, frozen=True)
    theta = th.tensor(np.random.default_rng(0).normal(scale=0.02, size=models[0].weights.shape), dtype=th.float32)
    returns = []
    for model in models:
        model.weights = theta.clone()
        model.policy.load_from_vector(theta.numpy())
        evaluate = model.evaluate_candidates
        model.evaluate_candidates = lambda w, cb, a, f=evaluate: returns.append(f(w, cb, a)) or returns[-1]  # type: ignore[method-assign]
        th.manual_seed(1)  # the same directions
        model._do_one_update(_callback(model), None)
    assert [m.num_timesteps for m in models] == [8 * 200, 8 * 200]
    sequential, batched = returns
    assert len(set(sequential.tolist())) == 8  # eight different candidates
    # The candidates' actions are float32 matmuls, one row at a time or eight at once: BLAS may
    # order the sums differently for a batch (by CPU and kernel), a last-bit change of an action
    # that 200 steps of the tracking loop carry to about 1e-6 of a return (measured 1.3e-6).
    np.testing.assert_allclose(batched.numpy(), sequential.numpy(), rtol=1e-5, atol=0.0)
    step, batched_step = models[0].weights - theta, models[1].weights - theta
    assert float((batched_step - step).norm()) <= 1e-5 * float(step.norm()) and float(step.norm()) > 0.0
    assert [len(m.ep_info_buffer) for m in models] == [8, 8]


@pytest.mark.parametrize(("bias", "halvings", "kept"), [(0.01, 0, True), (0.08, 3, True), (0.16, 4, False)])
def test_the_batched_line_search_keeps_what_the_sequential_one_keeps(
    bias: float, halvings: int, kept: bool, tmp_path: Path
) -> None:
    """From the base (theta = 0) to a bias (the linear policy's constant action): the first halving that keeps 0.98 x the cap stays."""
    models = _sequential_and_batched({"n_delta": 1, "n_top": 1, "feasible_steps": 3}, frozen=False, monitor=tmp_path)
    start = [(m.num_timesteps, float(m.get_vec_normalize_env().obs_rms.count)) for m in models]
    previous = th.zeros_like(models[0].weights)
    for model in models:
        theta = previous.clone()
        theta[-1] = bias
        model.weights = theta
        model.policy.load_from_vector(theta.numpy())
        model._line_search(previous, _callback(model))
    sequential, batched = models
    assert sequential.feasibility_log == batched.feasibility_log == [(0, halvings, kept)]
    assert th.equal(sequential.weights, batched.weights)
    expected = previous.clone()
    expected[-1] = bias / 2**halvings if kept else 0.0
    assert th.equal(batched.weights, expected) and th.equal(
        th.nn.utils.parameters_to_vector(batched.policy.parameters()), expected
    )
    episodes = min(halvings + 1, 4)  # the episodes the check ran
    for model, (steps, count) in zip(models, start):
        assert model.num_timesteps - steps == 200 * episodes
        assert (
            model.get_vec_normalize_env().obs_rms.count - count == 201 * episodes
        )  # each episode's reset and its 200 steps
    batched.env.close()
    sequential.env.close()
    written = [
        sum(len(p.read_text().splitlines()) - 2 for p in (tmp_path / side).glob("*.monitor.csv"))
        for side in ("seq", "batch")
    ]
    assert written == [episodes, episodes]


def test_batched_ars_needs_a_row_per_episode_and_a_linear_policy() -> None:
    config = resolve_vec_env(resolve_base(make_config("ars", {"n_delta": 2, "n_top": 2, "feasible_steps": 1})))
    small = normalize(make_agent_vec_env(config.replace(n_delta=1, n_top=1), None, **SHORT), config)
    model = build_model(config.replace(n_delta=1, n_top=1), small, None)
    model.n_delta, model.pop_size = 2, 4  # as if built for 2 n_delta = 4 rows
    with pytest.raises(NmGymError, match="side by side"):
        model._batch_env()
    small.close()
    mlp = FeasibleStepARS("MlpPolicy", normalize(make_agent_vec_env(config, None, **SHORT), config), n_delta=2)
    with pytest.raises(NmGymError, match="linear policy"):
        linear_rows(mlp.policy, mlp.weights[None])


@pytest.mark.parametrize("common_tasks", [True, False])
def test_common_tasks_run_every_candidate_of_a_batch_on_one_family_task(common_tasks: bool) -> None:
    """On the path family, equal candidates return alike with common tasks (one task per batch) and unlike without (a task each)."""
    config = resolve_vec_env(
        resolve_base(
            make_config(
                "ars",
                {"env_id": "nm_gym/PA10PathFamily-v1", "nm_power_p": 0.2, "n_delta": 2, "n_top": 2, "common_tasks": common_tasks, "accelerator": "numpy"},
            )
        )
    )
    env = normalize(make_agent_vec_env(config, None), config)  # the family's own episodes (its tasks set their timing)
    model = build_model(config, env, None)
    model._setup_learn(10**6, None)
    assert model.common_tasks is common_tasks
    weights = th.zeros((4, model.weights.numel()), dtype=th.float32)
    records, _ = model._batched_episodes(weights, _callback(model), live=4)
    returns = {float(r["r"]) for r in records}
    assert (len(returns) == 1) is common_tasks
    again, _ = model._batched_episodes(weights, _callback(model), live=4)
    if common_tasks:  # the next batch draws another task (its seed follows the steps taken)
        assert {float(r["r"]) for r in again} != returns
    with pytest.raises(NmGymError, match="seed must be an integer"):
        env.venv.reset_alike(-1)


def test_common_tasks_need_the_native_vector_env() -> None:
    with pytest.raises(NmGymError, match="common_tasks"):
        make_config("ars", {"common_tasks": True, "vec_env": "dummy"})
