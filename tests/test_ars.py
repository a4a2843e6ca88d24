"""ARS (nm_gym.train.ars): the lean linear policy is SB3's bit for bit; feasibility-checked steps halve, then drop."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib.ars.policies import ARSLinearPolicy
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import configure

from nm_gym.errors import NmGymError
from nm_gym.train.agent import policy_spec
from nm_gym.train.ars import FeasibleStepARS, LeanLinearPolicy
from nm_gym.train.config import make_config
from nm_gym.train.envs import make_vec_env, normalize
from nm_gym.train.residual import resolve_base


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
    config = resolve_base(make_config("ars", {"n_delta": 2, "n_top": 2, "feasible_steps": 2}))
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
