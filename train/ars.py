"""ARS whose every update keeps the constraint: sb3-contrib's ARS with a feasibility-checked step (``--algo ars``).

ARS (Mania, Guy & Recht 2018) never runs the policy it updates: it runs ``theta +-
delta_std delta_i`` and moves ``theta`` along their return differences. Near the cap the
step can carry ``theta`` over it, and the last update decides the final model (measured:
one of eight seeds' final models ended 0.14 % over the cap, ``docs/experiments.md``). :class:`FeasibleStepARS` runs the updated ``theta``'s own deterministic episode
in the training env after every update (one episode per ``2 n_delta``); if that episode
has a positive constraint cost (``info["episode_cost"]``: its peak torque passed
``cost_cap_fraction`` x the cap) or a limit ended it, the step is halved and the episode
run again, up to ``feasible_steps`` times; if no halved step keeps the constraint,
``theta`` stays where it was. A line search on feasibility, as in trust-region methods'
backtracking; it never chooses among iterates by their distance. Those episodes are
training episodes (counted in the steps, recorded by the Monitor).

With ``feasible_steps=0`` it is sb3-contrib's ARS, update for update.

:class:`LeanLinearPolicy` is sb3-contrib's linear policy with a shorter ``predict`` for a
batch of observations (the same actions, bit for bit): ARS calls ``predict`` once per env
step of every candidate's episode, and SB3's generic ``predict`` (switching every module
to eval mode, checking and reshaping the observation, finding the device by walking the
parameters) cost more than the linear map itself.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from sb3_contrib import ARS
from sb3_contrib.ars.policies import ARSLinearPolicy
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.policies import BasePolicy

from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError


class LeanLinearPolicy(ARSLinearPolicy):
    """sb3-contrib's linear ARS policy whose ``predict`` of a batch of Box observations is short.

    The actions are those of :meth:`stable_baselines3.common.policies.BasePolicy.predict`
    (the same linear map in torch on the same float32 tensor, then the same clip to the
    action bounds); any other input (one unbatched observation, another space) takes
    SB3's ``predict``.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._device = self.device

    def _apply(self, *args: Any, **kwargs: Any) -> LeanLinearPolicy:
        # .to() / .cpu() / .cuda() move the parameters: read their device again.
        moved = super()._apply(*args, **kwargs)
        self._device = self.device
        return moved

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        obs_space, action_space = self.observation_space, self.action_space
        if not (
            isinstance(observation, np.ndarray)
            and isinstance(obs_space, spaces.Box)
            and isinstance(action_space, spaces.Box)
            and not self.squash_output
            and observation.shape[1:] == obs_space.shape
            and observation.ndim == len(obs_space.shape) + 1
        ):
            return super().predict(observation, state, episode_start, deterministic)
        if self.training:
            self.set_training_mode(False)
        with th.no_grad():
            # FlattenExtractor is the identity on a (batch, n) float tensor.
            actions = self.action_net(th.as_tensor(observation, device=self._device).float()).cpu().numpy()
        actions = actions.reshape((-1, *action_space.shape))
        return np.clip(actions, action_space.low, action_space.high), state


class FeasibleStepARS(ARS):
    """sb3-contrib's :class:`~sb3_contrib.ARS` whose updates keep the training env's constraint.

    ``"LinearPolicy"`` builds a :class:`LeanLinearPolicy` (same actions, shorter ``predict``).

    Args:
        *args: :class:`~sb3_contrib.ARS`'s.
        feasible_steps: halvings of a step whose policy breaks the constraint before the
            step is dropped (>= 0; 0: plain ARS).
        **kwargs: :class:`~sb3_contrib.ARS`'s.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {**ARS.policy_aliases, "LinearPolicy": LeanLinearPolicy}

    def __init__(self, *args: Any, feasible_steps: int = 0, **kwargs: Any) -> None:
        if isinstance(feasible_steps, bool) or not isinstance(feasible_steps, int) or feasible_steps < 0:
            raise NmGymError(f"feasible_steps must be an integer >= 0, got {feasible_steps!r}")
        self.feasible_steps = feasible_steps
        # (update, halvings tried, kept: True / False) of every checked update.
        self.feasibility_log: list[tuple[int, int, bool]] = []
        super().__init__(*args, **kwargs)

    def _theta(self) -> th.Tensor:
        """The current parameters ``theta`` (set up by sb3-contrib's ``_setup_model``)."""
        if not isinstance(self.weights, th.Tensor):
            raise NmGymError("FeasibleStepARS has no parameters yet (the model is not set up)")
        return self.weights

    def _central_episode_feasible(self, callback: BaseCallback) -> bool:
        """Run the current ``theta``'s deterministic episode in the training env: no cost and no limit end?"""
        ends: list[dict[str, Any]] = []
        env = self.env
        if env is None:
            raise NmGymError("FeasibleStepARS checks its steps in its training env, and has none")

        def on_step(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
            self._trigger_callback(locals_, globals_, callback=callback, n_envs=env.num_envs)
            if locals_["done"]:
                ends.append(locals_["info"])

        evaluate_policy(self.policy, env, n_eval_episodes=1, deterministic=True, callback=on_step, warn=False)
        info = ends[-1]
        return float(info.get("episode_cost", 0.0)) <= 0.0 and not any(info.get(flag, False) for flag in LIMIT_FLAGS)

    def _do_one_update(self, callback: BaseCallback, async_eval: Any) -> None:
        if self.feasible_steps == 0:
            super()._do_one_update(callback, async_eval)
            return
        previous = self._theta().clone()
        super()._do_one_update(callback, async_eval)
        step = self._theta() - previous
        for halvings in range(self.feasible_steps + 1):
            if self._central_episode_feasible(callback):
                self.feasibility_log.append((self._n_updates, halvings, True))
                self.logger.record("train/step_halvings", halvings)
                return
            step = step / 2.0
            self.weights = previous + step  # type: ignore[assignment]  # sb3-contrib declares it None until set up
            self.policy.load_from_vector(self._theta().cpu().numpy())
        self.weights = previous  # type: ignore[assignment]
        self.policy.load_from_vector(previous.cpu().numpy())
        self.feasibility_log.append((self._n_updates, self.feasible_steps + 1, False))
        self.logger.record("train/step_halvings", self.feasible_steps + 1)
