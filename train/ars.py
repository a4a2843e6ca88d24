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

**Batched** (the training env an :class:`~nm_gym.train.vec_env.AgentVecEnv` of at least
``max(2 n_delta, feasible_steps + 1)`` rows, what ``vec_env`` native builds): the ``2
n_delta`` candidates run side by side, one deterministic episode each, candidate ``i`` in
sub-env ``i`` (a batched linear map of per-row weights, :func:`linear_rows`), instead of
one after the other; and the line search runs the full step and its ``feasible_steps``
halvings side by side, keeping the first that holds. What sb3-contrib's sequential
evaluation does is kept: the update (sb3-contrib's ``_do_one_update`` on the returns,
which are the Monitor's rounded episode returns, as ``evaluate_policy`` reads them), the
observation statistics updated from every counted episode's observations (its first
observation at the reset and every step's, the autoreset's first observation of the next
episode included), the steps counted (the candidates' episodes and the line search's
episodes up to the first that holds, as many as the sequential check runs), the records
(the same episodes, in the Monitor files). What changes is the order: a candidate's
episode is normalised by statistics that include its batch-mates' earlier steps, not
their whole episodes, and the halvings run before it is known which of them count (the
ones that do not are dropped, their steps, observations and records with them). So the
update is ARS's, its numbers statistically, not bitwise, the sequential one's (a test
holds a batched update to the sequential one under frozen statistics).

:class:`LeanLinearPolicy` is sb3-contrib's linear policy with a shorter ``predict`` for a
batch of observations (the same actions, bit for bit): ARS calls ``predict`` once per env
step of every candidate's episode, and SB3's generic ``predict`` (switching every module
to eval mode, checking and reshaping the observation, finding the device by walking the
parameters) cost more than the linear map itself.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from numpy.typing import NDArray
from sb3_contrib import ARS
from sb3_contrib.ars.policies import ARSLinearPolicy
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.running_mean_std import RunningMeanStd

from nm_gym.envs.circle_tracking import LIMIT_FLAGS
from nm_gym.errors import NmGymError
from nm_gym.train.vec_env import AgentVecEnv


def episode_feasible(info: Mapping[str, Any]) -> bool:
    """Whether an episode kept the constraint, from its last info or its record: no positive ``episode_cost``, no limit flag."""
    return float(info.get("episode_cost", 0.0)) <= 0.0 and not any(info.get(flag, False) for flag in LIMIT_FLAGS)


def update_statistics(rms: RunningMeanStd, batch: NDArray[np.float32]) -> None:
    """``rms.update(batch)`` (SB3's running mean and variance) with the batch's moments by plain reductions (numpy's ``mean`` and ``var`` in float32, without their wrappers)."""
    n = batch.shape[0]
    if n == 0:
        return
    mean = np.add.reduce(batch, axis=0) / np.float32(n)
    d = batch - mean
    rms.update_from_moments(mean, np.add.reduce(d * d, axis=0) / np.float32(n), n)


def linear_rows(policy: BasePolicy, weights: th.Tensor) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The per-row linear maps of parameter vectors ``weights`` (m, n_params) of a linear ARS policy: ``W`` (m, a, f) and ``b`` (m, a), float32.

    The vector's layout is ``parameters_to_vector(policy.parameters())``'s: the ``nn.Linear``'s
    weight row by row, then its bias (zeros without one).

    Raises:
        NmGymError: a policy that is not one linear layer (sb3-contrib's ``LinearPolicy``, unsquashed).
    """
    net = getattr(policy, "action_net", None)
    layers = list(net) if isinstance(net, th.nn.Sequential) else []
    if len(layers) != 1 or not isinstance(layers[0], th.nn.Linear) or getattr(policy, "squash_output", True):
        raise NmGymError(f"batched ARS runs a linear policy (LinearPolicy), got {type(policy).__name__}")
    linear = layers[0]
    a, f = linear.out_features, linear.in_features
    x = weights.detach().cpu().numpy().astype(np.float32).reshape(weights.shape[0], -1)
    w = x[:, : a * f].reshape(-1, a, f)
    b = x[:, a * f : a * f + a] if linear.bias is not None else np.zeros((x.shape[0], a), np.float32)
    return w, b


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

    def __init__(self, *args: Any, feasible_steps: int = 0, common_tasks: bool = False, **kwargs: Any) -> None:
        if isinstance(feasible_steps, bool) or not isinstance(feasible_steps, int) or feasible_steps < 0:
            raise NmGymError(f"feasible_steps must be an integer >= 0, got {feasible_steps!r}")
        if not isinstance(common_tasks, bool):
            raise NmGymError(f"common_tasks must be a bool, got {common_tasks!r}")
        self.feasible_steps = feasible_steps
        self.common_tasks = common_tasks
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
        return episode_feasible(ends[-1])

    def _do_one_update(self, callback: BaseCallback, async_eval: Any) -> None:
        if self.feasible_steps == 0:
            super()._do_one_update(callback, async_eval)
            return
        previous = self._theta().clone()
        super()._do_one_update(callback, async_eval)
        self._line_search(previous, callback)

    def _line_search(self, previous: th.Tensor, callback: BaseCallback) -> None:
        """Keep the step from ``previous`` to the current ``theta``, or its first halving, whose own episode keeps the constraint; else go back."""
        if self._batch_env() is not None:
            self._batched_line_search(previous, callback)
            return
        step = self._theta() - previous
        for halvings in range(self.feasible_steps + 1):
            if self._central_episode_feasible(callback):
                self._keep(previous, halvings, True)
                return
            step = step / 2.0
            self.weights = previous + step  # type: ignore[assignment]  # sb3-contrib declares it None until set up
            self.policy.load_from_vector(self._theta().cpu().numpy())
        self._keep(previous, self.feasible_steps + 1, False)

    def _keep(self, previous: th.Tensor, halvings: int, kept: bool) -> None:
        """Log a checked update; a dropped one goes back to ``previous``."""
        if not kept:
            self.weights = previous  # type: ignore[assignment]
            self.policy.load_from_vector(previous.cpu().numpy())
        self.feasibility_log.append((self._n_updates, halvings, kept))
        self.logger.record("train/step_halvings", halvings)

    # -- batched: candidates side by side ----------------------------------------------------------
    def _common_seed(self) -> int:
        """The reset seed every row of a batch of episodes shares: from the learner's seed and the steps taken so far (a resumed run draws as the uninterrupted one)."""
        entropy = [int(self.seed or 0), int(self.num_timesteps)]
        return int(np.random.SeedSequence(entropy).generate_state(1, np.uint32)[0])

    def _batch_env(self) -> AgentVecEnv | None:
        """The training env's rows when they run candidates side by side (an :class:`AgentVecEnv` behind the VecNormalize), else ``None``.

        Raises:
            NmGymError: an :class:`AgentVecEnv` with fewer rows than an update runs side by side.
        """
        vn = self._vec_normalize_env
        env = vn.venv if vn is not None else self.env
        if not isinstance(env, AgentVecEnv):
            return None
        need = max(self.pop_size, self.feasible_steps + 1)
        if env.num_envs < need:
            raise NmGymError(
                f"batched ARS runs {need} episodes side by side (2 n_delta, feasible_steps + 1); the training env has {env.num_envs} rows"
            )
        return env

    def _obs_statistics(self) -> tuple[RunningMeanStd | None, bool]:
        """The training env's observation statistics (``None``: not normalised) and whether training updates them.

        Raises:
            NmGymError: statistics per key of a dict observation (the benchmark's is one array).
        """
        vn = self._vec_normalize_env
        if vn is None or not vn.norm_obs:
            return None, False
        rms = vn.obs_rms
        if not isinstance(rms, RunningMeanStd):
            raise NmGymError("batched ARS normalises one observation array, got statistics per key")
        return rms, bool(vn.training)

    def evaluate_candidates(self, candidate_weights: th.Tensor, callback: BaseCallback, async_eval: Any) -> th.Tensor:
        """sb3-contrib's candidate evaluation; on a batched training env, every candidate's episode side by side (one sub-env each)."""
        if async_eval is not None or self._batch_env() is None:
            return super().evaluate_candidates(candidate_weights, callback, async_eval)
        self.ep_info_buffer = []  # type: ignore[assignment]  # as sb3-contrib: only this update's episodes in the logs
        callback.on_rollout_start()
        records, _ = self._batched_episodes(candidate_weights, callback, live=self.pop_size)
        returns = [float(r["r"]) + self.alive_bonus_offset * int(r["l"]) for r in records]
        self._mimic_monitor_wrapper(np.array([r["r"] for r in records]), np.array([r["l"] for r in records]))
        callback.on_rollout_end()
        return th.tensor(returns, dtype=th.float32, device=self.device)

    def _batched_line_search(self, previous: th.Tensor, callback: BaseCallback) -> None:
        """The feasibility check of the new ``theta`` and its halvings, side by side: the first that keeps the constraint stays.

        Row ``h`` runs ``previous + step / 2**h`` (row 0 ``theta`` itself), as the sequential
        check would run them one after another; row 0's episode counts as it runs, the
        others' once it is known that the sequential check would have reached them.
        """
        env = self._batch_env()
        if env is None:  # pragma: no cover (the caller checked)
            raise NmGymError("the batched line search needs the batched training env")
        theta = self._theta().clone()
        step = theta - previous
        trials = [theta] + [previous + step / 2.0**h for h in range(1, self.feasible_steps + 1)]
        records, deferred = self._batched_episodes(th.stack(trials), callback, live=1)
        feasible = [episode_feasible(r) for r in records]
        chosen = feasible.index(True) if any(feasible) else None
        counted = len(trials) if chosen is None else chosen + 1
        rms, update = self._obs_statistics()
        for h in range(1, counted):  # the halvings the sequential check would have run: steps, statistics, records
            self.num_timesteps += int(records[h]["l"])
            if update and rms is not None:
                update_statistics(rms, deferred[h - 1])
            env.records.write(h, records[h])
        if chosen is None:
            self._keep(previous, self.feasible_steps + 1, False)
            return
        self.weights = trials[chosen]  # type: ignore[assignment]
        self.policy.load_from_vector(trials[chosen].cpu().numpy())
        self._keep(previous, chosen, True)

    def _batched_episodes(
        self, weights: th.Tensor, callback: BaseCallback, live: int
    ) -> tuple[list[dict[str, Any]], list[NDArray[np.float32]]]:
        """One deterministic episode of each linear policy ``weights[i]`` (m, n_params) in sub-env ``i``, side by side.

        Rows ``< live`` count as they run (the steps in ``num_timesteps``, their observations
        in the statistics, their records in the Monitor files), as sb3-contrib's
        ``evaluate_policy`` of each would; rows ``live..m-1`` are held back: their records
        are returned unwritten and their observations (the reset's first, then every step's)
        returned for the caller to count. ``callback.on_step()`` once per batched step.

        Returns:
            The m episodes' records (the Monitor's: ``r``, ``l``, the keywords) and the held
            rows' observations (one (steps + 1, n_features) array per held row).
        """
        env = self._batch_env()
        if env is None:  # pragma: no cover (the callers checked)
            raise NmGymError("batched episodes need the batched training env")
        rms, update = self._obs_statistics()
        vn = self._vec_normalize_env
        clip_obs, epsilon = (vn.clip_obs, vn.epsilon) if vn is not None else (np.inf, 0.0)
        m, n = int(weights.shape[0]), env.num_envs
        w, b = linear_rows(self.policy, weights)
        space = self.action_space
        low, high = (space.low, space.high) if isinstance(space, spaces.Box) else (-np.inf, np.inf)
        records: list[dict[str, Any] | None] = [None] * m
        held: list[list[NDArray[np.float32]]] = [[] for _ in range(live, m)]
        running = np.zeros(n, dtype=bool)
        running[:m] = True
        actions = np.zeros((n, w.shape[1]), dtype=np.float32)
        env.records.recording[:] = False
        try:
            # The features, not yet normalised; with common tasks every row starts alike (the same task).
            obs = np.asarray(env.reset_alike(self._common_seed()) if self.common_tasks else env.reset())
            env.records.recording[:live] = True
            if update and rms is not None:  # as each candidate's evaluate_policy resets its env
                update_statistics(rms, obs[:live])
            for j, i in enumerate(range(live, m)):
                held[j].append(obs[i])
            while running.any():
                x = obs[:m]
                if rms is not None:  # VecNormalize.normalize_obs's formula, without its deepcopy
                    z = (x - rms.mean) / np.sqrt(rms.var + epsilon)
                    x = np.minimum(np.maximum(z, -clip_obs), clip_obs).astype(np.float32)
                actions[:m] = np.minimum(np.maximum(np.matmul(w, x[:, :, None])[..., 0] + b, low), high)
                obs, _, dones, batch = env.step_arrays(actions)
                stepped = running.copy()
                for i in np.flatnonzero(dones & running).tolist():
                    records[i] = batch.episodes[i]
                    running[i] = False
                    env.records.recording[i] = False
                if update and rms is not None:
                    update_statistics(rms, obs[:live][stepped[:live]])
                for j, i in enumerate(range(live, m)):
                    if stepped[i]:
                        held[j].append(obs[i])
                self.num_timesteps += int(stepped[:live].sum())
                callback.on_step()
        finally:
            env.records.recording[:] = True
        done = [r for r in records if r is not None]
        if len(done) != m:  # pragma: no cover (the loop runs until every row's episode ended)
            raise NmGymError(f"{m - len(done)} batched episodes did not end")
        return done, [np.stack(h) for h in held]
