"""The training pipeline on the batched vector env: one SB3 ``VecEnv`` over ``nm_gym.vector``, every row in one call.

:class:`AgentVecEnv` is, row for row, what the single-env pipeline
(:mod:`nm_gym.train.envs`) makes of ``num_envs`` copies of the benchmark in SB3's
``DummyVecEnv``::

    DummyVecEnv([Monitor(AgentEnv(PeakTorqueCost(gym.make(id, **kwargs)))) for _ in range(n)])

over one native :class:`gymnasium.vector.VectorEnv` of the id
(:func:`make_native_vector_env`: ``gym.make_vec(id, vectorization_mode="vector_entry_point")``),
with every stage batched: the residual law (:class:`~nm_gym.train.residual.ResidualLaw`,
state per row) and the features on all rows at once, the cost and penalty per row
(:class:`~nm_gym.train.lagrangian.BatchPeakTorqueCost`), and the Monitor's episode records
(:class:`EpisodeRecords`, one ``I.monitor.csv`` per row, what the runner reads).

SB3's ``VecEnv`` semantics, not Gymnasium's: ``reset()`` returns the observations only
(seeds from :meth:`seed`, sub-env ``i`` gets ``seed + i``, used by the next reset only);
``step`` resets a finished row in the same step (the vector env's next-step autoreset is
turned into a ``reset(options={"reset_mask": ...})`` of the finished rows), returns the new
episode's first observation in its place and the last one in
``infos[i]["terminal_observation"]``, with ``infos[i]["TimeLimit.truncated"]`` and the
Monitor's ``infos[i]["episode"]``; rewards are float32 as ``DummyVecEnv``'s. Each row's
info is the single env's (the vector info's entries present for that row, numpy scalars
as Python numbers) plus ``PeakTorqueCost``'s ``cost``, ``episode_cost`` and
``reward_unconstrained``. ``env_method("set_multiplier", value)`` and ``get_attr`` /
``set_attr("multiplier")`` reach the cost's ``lambda`` (what PPO-Lagrangian's callback
sends); ``env_is_wrapped(Monitor)`` is true (the records stand in for it).

A task per sub-env and episode (the task family): at every (auto)reset the rows that
start read their first observation (the law: the family's per-task base gain, by probe
runs on the task the observation states) and their sub-env's cap from the vector env
(:func:`sub_env_caps_nm`: the smallest of ``joint_torque_limits_nm``, one column per
sub-env, set by the vector env for the new episode), so nothing assumes one task per batch.

:meth:`AgentVecEnv.step_arrays` is the step without the per-row info dicts (the arrays and
the finished episodes' records), for a learner that reads no infos: ARS's batched
candidate evaluation (:class:`nm_gym.train.ars.FeasibleStepARS`).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from stable_baselines3.common.monitor import Monitor, ResultsWriter
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from nm_gym.errors import NmGymError
from nm_gym.train.lagrangian import BatchPeakTorqueCost
from nm_gym.train.residual import ObservationFeatures, ResidualLaw

# The warning a benchmark id gives when made with other settings (training's cost mode is deliberate).
NOT_THE_BENCHMARK = r".*is not the benchmark task.*"


# -- the native vector env of a benchmark id ----------------------------------------------------------
def has_native_vector_env(env_id: str) -> bool:
    """Whether ``env_id`` registers a native vector env (a ``vector_entry_point``: every benchmark id of nm_gym does)."""
    return gym.spec(env_id).vector_entry_point is not None


def make_native_vector_env(env_id: str, num_envs: int, accelerator: str, **kwargs: Any) -> gym.vector.VectorEnv:
    """``num_envs`` sub-envs of ``gym.make(env_id, **kwargs)`` in one native vector env (the accelerator ``"numpy"`` or ``"numba"``).

    ``gym.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point",
    accelerator=..., **kwargs)``, without the warning that other settings are not the
    benchmark (training's cost mode is deliberate).

    Raises:
        NmGymError: an id without a vector env (the message says so), or what the vector env refuses.
    """
    if not has_native_vector_env(env_id):
        raise NmGymError(f"{env_id} has no native vector env (no vector_entry_point registered): use vec_env dummy")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=NOT_THE_BENCHMARK)
        return gym.make_vec(
            env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", accelerator=accelerator, **kwargs
        )


def sub_env_caps_nm(vector_env: gym.vector.VectorEnv) -> NDArray[np.float64]:
    """Each sub-env's torque cap (N m, the smallest of its joints'; ``inf`` where none), as its current episode has it.

    The seam of a task per sub-env: the vector env keeps its sub-envs' caps in
    ``joint_torque_limits_nm`` (6, num_envs), one column each, set for each new episode
    (:class:`~nm_gym.vector.PA10CircleTrackingVectorEnv`'s per-sub-env arrays, which a task
    family's vector env sets at every reset).

    Raises:
        NmGymError: a vector env that does not say its sub-envs' caps.
    """
    limits = getattr(vector_env.unwrapped, "joint_torque_limits_nm", None)
    if limits is None:
        raise NmGymError(
            f"{type(vector_env.unwrapped).__name__} does not state its sub-envs' caps (joint_torque_limits_nm)"
        )
    return np.min(np.asarray(limits, dtype=np.float64), axis=0)


def row_infos(infos: dict[str, Any], num_envs: int) -> list[dict[str, Any]]:
    """Gymnasium's vector info (arrays with ``_key`` masks; nested dicts for dict values) as one dict per sub-env.

    A sub-env's dict has the keys whose mask holds for it, as the single env returns them:
    numpy scalars as Python ``float``, ``bool``, ``int`` or ``str``, a vector as its own
    (num,) array, a nested dict as a dict. (Where the vector form is lossy, as a None among
    numbers, which ``SyncVectorEnv`` stores as NaN, the row gets the stored value.)
    """
    rows: list[dict[str, Any]] = [{} for _ in range(num_envs)]
    for key, value in infos.items():
        if key.startswith("_"):
            continue
        mask = infos.get(f"_{key}")
        column: Sequence[Any]
        if isinstance(value, dict):
            column = row_infos(value, num_envs)
        elif isinstance(value, np.ndarray) and value.ndim == 1:
            column = value.tolist()
        elif isinstance(value, np.ndarray):
            column = list(value.copy())  # one fresh array's rows: no row shares memory with the vector env
        else:
            column = list(value)
        if mask is None or bool(np.all(mask)):
            for row, item in zip(rows, column):
                row[key] = item
        else:
            for i in np.flatnonzero(mask).tolist():
                rows[i][key] = column[i]
    return rows


# -- the Monitor's records ---------------------------------------------------------------------------
class EpisodeRecords:
    """SB3's :class:`~stable_baselines3.common.monitor.Monitor` for every row of a vector env: episode records and their CSV files.

    A row's record at the end of its episode is the Monitor's ``info["episode"]``: ``r``
    (the sum of the rewards the learner saw, Python's ``sum`` over the step rewards as
    floats, rounded to 6 decimals), ``l`` (steps), ``t`` (seconds since this object was
    made, rounded to 6 decimals) and the ``keywords`` values of the last step's info. With
    a ``monitor_dir``, row ``i``'s records go to ``monitor_dir/i.monitor.csv`` (the
    Monitor's format: a ``#{"t_start", "env_id"}`` line, then CSV), while
    ``recording[i]`` holds (a learner that runs episodes it does not count clears it and
    writes the ones it counts with :meth:`write`).

    Args:
        num_envs: rows.
        keywords: the info keys each record keeps (the Monitor's ``info_keywords``).
        monitor_dir: the folder of the CSV files (``None``: none written).
        env_id: the id in each file's header line.
    """

    def __init__(self, num_envs: int, keywords: Sequence[str], monitor_dir: Path | None, env_id: str) -> None:
        self.keywords = tuple(keywords)
        self.t_start = time.time()
        self.recording = np.ones(num_envs, dtype=bool)
        self._rewards: list[list[float]] = [[] for _ in range(num_envs)]
        self._writers: list[ResultsWriter] = []
        if monitor_dir is not None:
            monitor_dir.mkdir(parents=True, exist_ok=True)
            header: dict[str, float | str] = {"t_start": self.t_start, "env_id": env_id}
            self._writers = [
                ResultsWriter(str(monitor_dir / str(i)), header=header, extra_keys=self.keywords)
                for i in range(num_envs)
            ]

    def start(self, rows: Iterable[int]) -> None:
        """New episodes in ``rows``: their rewards so far are dropped (the Monitor's reset)."""
        for i in rows:
            self._rewards[i] = []

    def add(self, rewards: NDArray[np.float64]) -> None:
        """Every row's step reward (n,)."""
        for kept, r in zip(self._rewards, rewards.tolist()):
            kept.append(r)

    def finish(self, i: int, final: dict[str, Any]) -> dict[str, Any]:
        """Row ``i``'s record of the episode that ended at this step (``final``: its last info, at least the keywords); written while recording."""
        rewards = self._rewards[i]
        record: dict[str, Any] = {
            "r": round(sum(rewards), 6),
            "l": len(rewards),
            "t": round(time.time() - self.t_start, 6),
        }
        for key in self.keywords:
            record[key] = final[key]
        self._rewards[i] = []
        if self.recording[i]:
            self.write(i, record)
        return record

    def write(self, i: int, record: dict[str, Any]) -> None:
        """Write a record into row ``i``'s CSV file (if there are files)."""
        if self._writers:
            self._writers[i].write_row(record)

    def close(self) -> None:
        """Close the files."""
        for writer in self._writers:
            writer.close()


# -- the VecEnv adapter ------------------------------------------------------------------------------
@dataclass
class StepBatch:
    """What :meth:`AgentVecEnv.step_arrays` returns besides observations, rewards and dones.

    Attributes:
        infos: the vector env's info of the step (Gymnasium's vector form), before any reset.
        terminated, truncated: the vector env's (n,).
        cost, reward_unconstrained: under a cost constraint, each row's step cost and the env's own reward (n,); else ``None``.
        episode_cost: under a cost constraint, each row's episode cost after this step (n,); else ``None``.
        episodes: ``{row: the Monitor record}`` of the rows whose episode ended at this step.
        terminal_raw: those rows' last raw observations (k, n_raw), in ``sorted(episodes)`` order.
    """

    infos: dict[str, Any]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    cost: NDArray[np.float64] | None
    reward_unconstrained: NDArray[np.float64] | None
    episode_cost: NDArray[np.float64] | None
    episodes: dict[int, dict[str, Any]] = field(default_factory=dict)
    terminal_raw: NDArray[np.float32] | None = None


class AgentVecEnv(VecEnv):
    """SB3 ``VecEnv`` of the training pipeline over one native vector env (module docstring).

    Args:
        vector_env: the native vector env (Gymnasium 1.x next-step autoreset, ``reset_mask``).
        law: the residual law (its rows are the sub-envs).
        features: the agent's features of the raw observation.
        cost: the batched cap cost (training under a cost constraint; the vector env in
            ``limit_mode="cost"``), else ``None`` (the env's own reward).
        keywords: the info keys of the episode records.
        monitor_dir: the folder of the records' CSV files (``None``: none).
        env_id: the benchmark id (the files' header).

    Raises:
        NmGymError: a vector env whose observation is not the features' raw one, a cost on a
            vector env not in cost mode or not of ``num_envs`` rows.
    """

    def __init__(
        self,
        vector_env: gym.vector.VectorEnv,
        law: ResidualLaw,
        features: ObservationFeatures,
        cost: BatchPeakTorqueCost | None,
        keywords: Sequence[str],
        monitor_dir: Path | None = None,
        env_id: str = "",
    ) -> None:
        raw = vector_env.single_observation_space
        if not isinstance(raw, spaces.Box) or raw.shape != (features.n_raw,):
            raise NmGymError(
                f"the features expect a raw observation of {features.n_raw} fields, the vector env gives {raw}"
            )
        n = int(vector_env.num_envs)
        if cost is not None:
            mode = getattr(getattr(vector_env.unwrapped, "params", None), "limit_mode", None)
            if mode != "cost":
                raise NmGymError(f'the cap as a cost needs the vector env in limit_mode="cost", got {mode!r}')
            if cost.multiplier.shape != (n,):
                raise NmGymError(f"the cost has {cost.multiplier.size} rows for {n} sub-envs")
        self.vector_env, self.law, self.features, self.cost = vector_env, law, features, cost
        self.records = EpisodeRecords(n, keywords, monitor_dir, env_id)
        self.raw_observations = np.zeros((n, features.n_raw), dtype=np.float32)
        self._actions: NDArray[np.float32] = np.zeros((n, law.n_actions), dtype=np.float32)
        super().__init__(n, features.space(raw), spaces.Box(-1.0, 1.0, shape=(law.n_actions,), dtype=np.float32))

    # -- reset and step ----------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        """Reset every row (seeds from :meth:`seed`, then None); returns the features (n, n_features).

        Raises:
            NmGymError: reset options (``set_options``): the vector env takes one set for all rows.
        """
        if any(self._options):
            raise NmGymError(f"AgentVecEnv takes no per-env reset options, got {self._options!r}")
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        raw, infos = self.vector_env.reset(seed=seeds)  # type: ignore[arg-type]  # nm_gym's vector envs take one seed per sub-env
        self._reset_seeds()
        self._reset_options()
        self._start(np.ones(self.num_envs, dtype=bool), raw, infos)
        return self.features(self.raw_observations)

    def reset_alike(self, seed: int) -> VecEnvObs:
        """Reset every row from the same ``seed``: on a task family every row draws the same task (and start); returns the features.

        What batched ARS's common tasks run (:class:`~nm_gym.train.ars.FeasibleStepARS`): the
        candidates of an update differ only by their policies. Seeds set by :meth:`seed` wait for the next :meth:`reset`.

        Raises:
            NmGymError: ``seed`` is not an integer in [0, 2**32).
        """
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**32:
            raise NmGymError(f"seed must be an integer in [0, 2**32), got {seed!r}")
        raw, infos = self.vector_env.reset(seed=[int(seed)] * self.num_envs)  # type: ignore[arg-type]
        self._start(np.ones(self.num_envs, dtype=bool), raw, infos)
        return self.features(self.raw_observations)

    def _start(self, starts: NDArray[np.bool_], raw: NDArray[np.float32], infos: dict[str, Any]) -> None:
        """The rows ``starts`` begin episodes at ``raw`` (their reset info in ``infos``): the law, the cost and the records start over."""
        rows = np.flatnonzero(starts)
        observations = self.raw_observations.copy()
        observations[rows] = raw[rows]
        self.raw_observations = observations
        self.law.reset(observations, starts)
        if self.cost is not None:
            self.cost.reset(rows, sub_env_caps_nm(self.vector_env), infos["peak_joint_torque_nm"])
        self.records.start(rows.tolist())
        reset_rows = row_infos(infos, self.num_envs)
        for i in rows:
            self.reset_infos[i] = reset_rows[i]

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        features, rewards, dones, batch = self.step_arrays(self._actions)
        infos = row_infos(batch.infos, self.num_envs)
        if batch.cost is not None and batch.episode_cost is not None and batch.reward_unconstrained is not None:
            for info, c, total, r in zip(
                infos, batch.cost.tolist(), batch.episode_cost.tolist(), batch.reward_unconstrained.tolist()
            ):
                info["cost"], info["episode_cost"], info["reward_unconstrained"] = c, total, r
        for info, term, trunc in zip(infos, batch.terminated.tolist(), batch.truncated.tolist()):
            info["TimeLimit.truncated"] = trunc and not term
        if batch.episodes and batch.terminal_raw is not None:
            terminal = self.features(batch.terminal_raw)
            for row, i in enumerate(sorted(batch.episodes)):
                infos[i]["episode"] = batch.episodes[i]
                infos[i]["terminal_observation"] = terminal[row]
        return features, rewards.astype(np.float32), dones, infos

    def step_arrays(
        self, actions: np.ndarray
    ) -> tuple[NDArray[np.float32], NDArray[np.float64], NDArray[np.bool_], StepBatch]:
        """One step of every row without the per-row info dicts: features (n, n_features), the learner's rewards (n,) float64, dones (n,), the rest.

        The law turns the actions (n, n_actions) into the env's, the vector env steps, the cost
        shapes the rewards, the records take them, and the rows whose episode ended are reset
        in the same step (their new first observation in the returned features).
        """
        env_actions = self.law.act(self.raw_observations, np.asarray(actions).reshape(self.num_envs, -1))
        raw, env_rewards, terminated, truncated, infos = self.vector_env.step(env_actions)
        dones = np.logical_or(terminated, truncated)
        rewards = np.asarray(env_rewards, dtype=np.float64)
        cost = episode_cost = unconstrained = None
        if self.cost is not None:
            cost = self.cost.step(infos["peak_joint_torque_nm"], infos["cost_speed"])
            unconstrained, rewards = rewards, self.cost.penalised(rewards, cost)
            episode_cost = self.cost.episode_cost.copy()  # the resets below start the ended rows' anew
        self.records.add(rewards)
        self.raw_observations = raw
        batch = StepBatch(infos, terminated, truncated, cost, unconstrained, episode_cost)
        if dones.any():
            ended = np.flatnonzero(dones)
            for i in ended.tolist():
                batch.episodes[i] = self.records.finish(i, self._final_values(infos, episode_cost, i))
            batch.terminal_raw = raw[ended].copy()
            new_raw, reset_infos = self.vector_env.reset(options={"reset_mask": dones})
            self._start(dones, new_raw, reset_infos)
        return self.features(self.raw_observations), rewards, dones, batch

    def _final_values(self, infos: dict[str, Any], episode_cost: NDArray[np.float64] | None, i: int) -> dict[str, Any]:
        """Row ``i``'s values of the records' keywords in the last info of its episode."""
        out: dict[str, Any] = {}
        for key in self.records.keywords:
            if key == "episode_cost" and episode_cost is not None:
                out[key] = float(episode_cost[i])
            else:
                value = infos[key][i]
                out[key] = value.item() if isinstance(value, np.generic) else value
        return out

    # -- the rest of SB3's VecEnv ------------------------------------------------------------------
    def close(self) -> None:
        self.records.close()
        self.vector_env.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``render_mode`` (None), ``multiplier`` (the cost's ``lambda`` per row) or ``raw_observation`` (per row)."""
        rows = list(self._get_indices(indices))
        if attr_name == "render_mode":
            return [None] * len(rows)
        if attr_name == "multiplier" and self.cost is not None:
            return [float(self.cost.multiplier[i]) for i in rows]
        if attr_name == "raw_observation":
            return [self.raw_observations[i].copy() for i in rows]
        raise AttributeError(f"AgentVecEnv's rows have no attribute {attr_name!r}")

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """``multiplier``: the cost's ``lambda`` of the rows."""
        if attr_name == "multiplier" and self.cost is not None:
            self.cost.set_multiplier(value, list(self._get_indices(indices)))
            return
        raise AttributeError(f"AgentVecEnv's rows have no settable attribute {attr_name!r}")

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        """``set_multiplier(value)``: the cost's ``lambda`` of the rows (what :class:`PeakTorqueCost` has per env)."""
        if method_name == "set_multiplier" and self.cost is not None:
            rows = list(self._get_indices(indices))
            (value,) = (*method_args, *method_kwargs.values())
            self.cost.set_multiplier(value, rows)
            return [None] * len(rows)
        raise AttributeError(f"AgentVecEnv's rows have no method {method_name!r}")

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """True for ``Monitor`` (the episode records stand in for it), else False."""
        return [issubclass(Monitor, wrapper_class)] * len(list(self._get_indices(indices)))
