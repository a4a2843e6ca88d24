"""Scripted speed profiles of the study, as drop-in replacements for a trained SB3 agent.

Every policy is a deterministic function of the observation alone (it never reads the
simulator) and exposes Stable-Baselines3's ``predict`` signature, so the rollout and
evaluation code treats it exactly like a learned agent. It reads the base env's 23
observation fields, which the task family's 30-field observation starts with, so one
policy runs on every registered id:

* :class:`ConstantSpeed` (CS): ``qdot* = c`` constant.
* :class:`NaturalMotion` (NM, Nenchev 2007): ``qdot* = s b det J`` (study eq. 8), with
  det J read from the observation (``det_j_scaled * DET_J_SCALE_M3``, in m^3).
* :class:`NaturalMotionPower` (NM-p, ours): ``qdot* = s k sgn(det J) |det J|^(1-p)``, the
  power-law family between NM (``p = 0``, ``b = k``) and CS (``p = 1``, rate ``k``); with a
  ``ramp_floor`` it divides the env's ramp out of its command.

``s`` (``direction``, +1 or -1) is the sign of det J at the episode's start: the branch the
arm starts on. Nenchev's natural motion moves along the null space of the augmented
Jacobian in either sense; ``s`` picks the one that moves the tip forward along the path. On
the study's pose det J > 0 (``s = 1``, the study's equations as written); an arm that starts
with the wrist on its other side has det J < 0 along the whole path and needs ``s = -1``.
``from_env`` reads ``s`` from the env's nominal start (``env.unwrapped.start_det_sign``).
* :class:`PhaseModulatedNMPower` (ours, for the black-box search of
  :mod:`nm_gym.baselines.search`): NM-p times ``exp(sum_j a_j cos(j q*) + b_j sin(j q*))``.

The command is the path rate *before* the env's quintic start/stop ramp: the env
multiplies every command by ``rho(t)`` itself, so no policy ramps. NM-p with ``ramp_floor =
f > 0`` commands ``qdot* / max(rho, f)`` (``rho`` the observation's ramp factor), so it runs at
its own rate inside the ramps wherever ``rho >= f`` and comes to rest with ``rho`` below it,
as the ramp-aware time-optimal ceiling may (a rule the ramp scales covers half its steady
distance over each ramp).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nm_gym.envs.circle_tracking import DET_J_SCALE_M3, OBS_INDEX, OBSERVATION_FIELDS
from nm_gym.errors import NmGymError, check_finite
from nm_gym.params import EnvParams, rates_to_actions

_DEFAULTS = EnvParams()  # the env's default action mapping
_OBS_DIM = len(OBSERVATION_FIELDS)
_DET_J_INDEX = OBS_INDEX["det_j_scaled"]
_RAMP_INDEX = OBS_INDEX["ramp_factor"]


def _direction(direction: object) -> float:
    """``direction`` as +1.0 or -1.0 (the sign of det J on the start's branch), else :class:`NmGymError`."""
    if isinstance(direction, bool) or direction not in (1.0, -1.0):
        raise NmGymError(f"direction must be 1 or -1 (the sign of det J at the start), got {direction!r}")
    return float(direction)  # type: ignore[arg-type]


def _direction_of(env: Any) -> float:
    """The sign of det J at ``env``'s nominal start (``start_det_sign``; 1 where the env has none)."""
    return float(getattr(getattr(env, "unwrapped", env), "start_det_sign", 1.0))


def check_ramp_floor(ramp_floor: object) -> float:
    """``ramp_floor`` as a float in [0, 1] (0: the ramp scales the command), else :class:`NmGymError` naming it."""
    floor = check_finite("ramp_floor", ramp_floor)
    if not 0.0 <= floor <= 1.0:
        raise NmGymError(f"ramp_floor must lie in [0, 1] (0: the ramp scales the command), got {ramp_floor!r}")
    return floor


def ramp_divided(rates_rad_s: NDArray[np.float64], ramp_factor: ArrayLike, ramp_floor: float) -> NDArray[np.float64]:
    """Path rates (n,) with the env's ramp divided out: ``rates / max(rho, ramp_floor)`` (``rho`` the ramp factors (n,)); ``ramp_floor`` 0: as given.

    IEEE division and max, the same on every CPU: the residual law and NM-p divide alike.
    """
    if ramp_floor <= 0.0:
        return rates_rad_s
    return rates_rad_s / np.maximum(np.asarray(ramp_factor, dtype=np.float64), ramp_floor)


class _ScriptedPolicy:
    """Shared action mapping and SB3 ``predict`` plumbing.

    Args:
        max_path_rate: path rate (rad/s) that the action +1 stands for; must equal the
            env's ``max_path_rate``.
        signed_rate: the env's ``signed_rate``: action in [-1, 1] maps to
            [-max_path_rate, max_path_rate] instead of [0, max_path_rate].

    Raises:
        NmGymError: ``max_path_rate`` is not a positive finite number.
    """

    def __init__(
        self, max_path_rate: float = _DEFAULTS.max_path_rate, signed_rate: bool = _DEFAULTS.signed_rate
    ) -> None:
        self.max_path_rate = check_finite("max_path_rate", max_path_rate)
        if self.max_path_rate <= 0.0:
            raise NmGymError(f"max_path_rate must be > 0, got {max_path_rate!r}")
        self.signed_rate = bool(signed_rate)

    @property
    def min_path_rate(self) -> float:
        """Lowest path rate the action range can command (rad/s)."""
        return -self.max_path_rate if self.signed_rate else 0.0

    def commanded_rate(self, observation: ArrayLike) -> NDArray[np.float64]:
        """Commanded path rates ``qdot*`` (n,) (rad/s) for observations (n, 23), before the ramp."""
        raise NotImplementedError

    def predict(
        self,
        observation: ArrayLike,
        state: tuple[NDArray[Any], ...] | None = None,
        episode_start: NDArray[np.bool_] | None = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], tuple[NDArray[Any], ...] | None]:
        """SB3-style action for one observation (d,) or a batch (n, d), d >= 23 (the base fields first).

        Args:
            observation: the env's observation(s).
            state: recurrent state; unused, returned as is.
            episode_start: unused (the policy is memoryless).
            deterministic: unused (the policy is deterministic).

        Returns:
            ``(action, state)``: action (1,) for a single observation, (n, 1) for a batch,
            float32 in [-1, 1].

        Raises:
            NmGymError: the observation has fewer than 23 entries per row.
        """
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        batch = obs.reshape(1, -1) if single else obs
        if batch.ndim != 2 or batch.shape[1] < _OBS_DIM:
            raise NmGymError(f"observation must have shape (d,) or (n, d) with d >= {_OBS_DIM} (the base env's fields first), got {obs.shape}")
        rates = self.commanded_rate(batch[:, :_OBS_DIM])
        actions = rates_to_actions(rates, self.max_path_rate, self.signed_rate).astype(np.float32).reshape(-1, 1)
        return (actions[0] if single else actions), state

    def __call__(self, observation: ArrayLike) -> NDArray[np.float32]:
        """The deterministic action for ``observation`` (shortcut for ``predict(obs)[0]``)."""
        return self.predict(observation)[0]

    @staticmethod
    def _mapping_of(env: Any) -> dict[str, Any]:
        """The env's action map (rad/s); refuses the adjugate mode, whose action is a gain, not a path rate."""
        params = getattr(env, "unwrapped", env).params
        if params.inverse_kinematics == "adjugate":
            raise NmGymError(
                'the scripted policies command a path rate (rad/s); with inverse_kinematics="adjugate" the action is '
                "the natural-motion gain b ((rad/s)/m^3): give the env a constant action env.unwrapped.rate_to_action(b) "
                "instead (nm_gym.baselines.nm_at_p does)"
            )
        return {"max_path_rate": params.max_path_rate, "signed_rate": params.signed_rate}


class ConstantSpeed(_ScriptedPolicy):
    """CS: command the same path rate ``qdot* = rate_rad_s`` at every step.

    Args:
        rate_rad_s: commanded path rate (rad/s of path angle; tip speed = radius * rate).
        max_path_rate: the env's ``max_path_rate`` (rad/s).
        signed_rate: the env's ``signed_rate``.

    Raises:
        NmGymError: ``rate_rad_s`` is not finite or outside the commandable range.
    """

    def __init__(
        self,
        rate_rad_s: float,
        max_path_rate: float = _DEFAULTS.max_path_rate,
        signed_rate: bool = _DEFAULTS.signed_rate,
    ) -> None:
        super().__init__(max_path_rate, signed_rate)
        rate = check_finite("rate_rad_s", rate_rad_s)
        if not self.min_path_rate <= rate <= self.max_path_rate:
            raise NmGymError(
                f"rate_rad_s must lie in [{self.min_path_rate}, {self.max_path_rate}] rad/s "
                f"(max_path_rate={self.max_path_rate}, signed_rate={self.signed_rate}), got {rate_rad_s!r}"
            )
        self.rate_rad_s = rate

    @classmethod
    def from_env(cls, env: Any, rate_rad_s: float) -> ConstantSpeed:
        """A CS policy with ``env``'s action mapping (``env`` may be wrapped)."""
        return cls(rate_rad_s, **cls._mapping_of(env))

    def commanded_rate(self, observation: ArrayLike) -> NDArray[np.float64]:
        obs = np.asarray(observation, dtype=np.float64).reshape(-1, _OBS_DIM)
        return np.full(obs.shape[0], self.rate_rad_s)

    def __repr__(self) -> str:
        return f"ConstantSpeed(rate_rad_s={self.rate_rad_s!r}, max_path_rate={self.max_path_rate!r}, signed_rate={self.signed_rate!r})"


class NaturalMotion(_ScriptedPolicy):
    """NM: command ``qdot* = b det J`` (study eq. 8), det J from the observation.

    With ``signed_rate=False`` a negative det J (past the singularity) commands 0; use
    ``signed_rate=True`` to let the tip reverse. Commands beyond ``max_path_rate``
    saturate, as for any policy.

    Args:
        b: natural-motion gain ((rad/s) / m^3: det J of the 6x6 Jacobian is in m^3).
        max_path_rate: the env's ``max_path_rate`` (rad/s).
        signed_rate: the env's ``signed_rate``.

    Raises:
        NmGymError: ``b`` is not finite, or negative with ``signed_rate=False``.
    """

    def __init__(
        self,
        b: float,
        max_path_rate: float = _DEFAULTS.max_path_rate,
        signed_rate: bool = _DEFAULTS.signed_rate,
        direction: float = 1.0,
    ) -> None:
        super().__init__(max_path_rate, signed_rate)
        gain = check_finite("b", b)
        if gain < 0.0 and not self.signed_rate:
            raise NmGymError(f"b must be >= 0 when signed_rate=False (no backward motion), got {b!r}")
        self.b = gain
        self.direction = _direction(direction)
        self._signed_b = gain * self.direction  # b itself on the study's branch (times 1.0: exact)

    @classmethod
    def from_env(cls, env: Any, b: float, direction: float | None = None) -> NaturalMotion:
        """An NM policy with ``env``'s action mapping and start branch (``env`` may be wrapped; ``direction`` given: that branch)."""
        return cls(b, **cls._mapping_of(env), direction=_direction_of(env) if direction is None else direction)

    @staticmethod
    def det_j_m3(observation: ArrayLike) -> NDArray[np.float64]:
        """det J (n,) (m^3) from observations (n, 23)."""
        obs = np.asarray(observation, dtype=np.float64).reshape(-1, _OBS_DIM)
        return obs[:, _DET_J_INDEX] * DET_J_SCALE_M3

    def commanded_rate(self, observation: ArrayLike) -> NDArray[np.float64]:
        return self._signed_b * self.det_j_m3(observation)  # eq. (8), on the start's branch

    def __repr__(self) -> str:
        return f"NaturalMotion(b={self.b!r}, max_path_rate={self.max_path_rate!r}, signed_rate={self.signed_rate!r}, direction={self.direction!r})"


class NaturalMotionPower(_ScriptedPolicy):
    """NM-p: command ``qdot* = k sgn(det J) |det J|^(1-p)``, det J from the observation.

    ``p = 0`` is NM with ``b = k`` (study eq. 8) exactly; ``p = 1`` commands ``k
    sgn(det J)``, i.e. CS at rate ``k`` wherever det J > 0 (in a running episode det J
    keeps the sign of its start: a sign change ends it as singular). In between, the
    slow-down near the singularity is ``|det J|^(1-p)``: milder than NM's for p > 0.

    Args:
        k: gain ((rad/s) / m^(3 (1 - p)): det J is in m^3), >= 0 unless ``signed_rate``.
        p: exponent in [0, 1] (dimensionless).
        max_path_rate: the env's ``max_path_rate`` (rad/s).
        signed_rate: the env's ``signed_rate``.
        direction: the sign of det J on the start's branch.
        ramp_floor: in [0, 1]; > 0: the command is divided by ``max(rho, ramp_floor)``,
            ``rho`` the observation's ramp factor (module docstring); 0: not divided.

    Raises:
        NmGymError: ``k`` or ``p`` is not finite, ``p`` is outside [0, 1], ``k < 0``
            with ``signed_rate=False``, or ``ramp_floor`` outside [0, 1].
    """

    def __init__(
        self,
        k: float,
        p: float,
        max_path_rate: float = _DEFAULTS.max_path_rate,
        signed_rate: bool = _DEFAULTS.signed_rate,
        direction: float = 1.0,
        ramp_floor: float = 0.0,
    ) -> None:
        super().__init__(max_path_rate, signed_rate)
        gain, power = check_finite("k", k), check_finite("p", p)
        self.ramp_floor = check_ramp_floor(ramp_floor)
        if not 0.0 <= power <= 1.0:
            raise NmGymError(f"p must lie in [0, 1] (0: NM, 1: CS), got {p!r}")
        if gain < 0.0 and not self.signed_rate:
            raise NmGymError(f"k must be >= 0 when signed_rate=False (no backward motion), got {k!r}")
        self.k, self.p = gain, power
        self.direction = _direction(direction)
        self._signed_k = gain * self.direction  # k itself on the study's branch (times 1.0: exact)

    @classmethod
    def from_env(
        cls, env: Any, k: float, p: float, direction: float | None = None, ramp_floor: float = 0.0
    ) -> NaturalMotionPower:
        """An NM-p policy with ``env``'s action mapping and start branch (``env`` may be wrapped; ``direction`` given: that branch)."""
        return cls(
            k, p, **cls._mapping_of(env), direction=_direction_of(env) if direction is None else direction, ramp_floor=ramp_floor
        )

    def commanded_rate(self, observation: ArrayLike) -> NDArray[np.float64]:
        det_j = NaturalMotion.det_j_m3(observation)
        rate = self._signed_k * np.sign(det_j) * np.abs(det_j) ** (1.0 - self.p)
        if self.ramp_floor == 0.0:
            return rate
        rho = np.asarray(observation, dtype=np.float64).reshape(-1, _OBS_DIM)[:, _RAMP_INDEX]
        return ramp_divided(rate, rho, self.ramp_floor)

    def __repr__(self) -> str:
        return (
            f"NaturalMotionPower(k={self.k!r}, p={self.p!r}, max_path_rate={self.max_path_rate!r}, "
            f"signed_rate={self.signed_rate!r}, direction={self.direction!r}, ramp_floor={self.ramp_floor!r})"
        )


_COS_INDEX, _SIN_INDEX = OBS_INDEX["cos_q_star"], OBS_INDEX["sin_q_star"]


def phase_modulation(cos_q: ArrayLike, sin_q: ArrayLike, a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """``exp(sum_{j=1..J} a_j cos(j q*) + b_j sin(j q*))`` (n,) from ``cos q*``, ``sin q*`` (n,), via de Moivre.

    ``a``, ``b``: (J,) dimensionless coefficients (J = 0: ones).
    """
    ca, cb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    z = np.asarray(cos_q, dtype=np.float64) + 1j * np.asarray(sin_q, dtype=np.float64)
    powers = z[:, None] ** np.arange(1, ca.size + 1)[None, :]  # (n, J): exp(i j q*)
    return np.exp(powers.real @ ca + powers.imag @ cb)


class PhaseModulatedNMPower(NaturalMotionPower):
    """NM-p modulated by the path phase: ``qdot* = NM-p(k, p) exp(sum_j a_j cos(j q*) + b_j sin(j q*))``.

    A low-dimensional state-based schedule (``2 + 2 J`` numbers) for black-box search
    (:mod:`nm_gym.baselines.search`); with every ``a_j = b_j = 0`` it is NM-p. ``cos(j
    q*)``, ``sin(j q*)`` come from the observation's ``cos q*``, ``sin q*`` as the powers
    ``(cos q* + i sin q*)^j`` (de Moivre).

    Args:
        k: NM-p's gain ((rad/s) / m^(3 (1 - p))).
        p: NM-p's exponent in [0, 1].
        a: (J,) cosine coefficients (dimensionless).
        b: (J,) sine coefficients (dimensionless), as many as ``a``.
        max_path_rate: the env's ``max_path_rate`` (rad/s).
        signed_rate: the env's ``signed_rate``.

    Raises:
        NmGymError: as :class:`NaturalMotionPower`, or ``a`` and ``b`` are not finite 1-D
            sequences of one length.
    """

    def __init__(
        self,
        k: float,
        p: float,
        a: ArrayLike = (),
        b: ArrayLike = (),
        max_path_rate: float = _DEFAULTS.max_path_rate,
        signed_rate: bool = _DEFAULTS.signed_rate,
        direction: float = 1.0,
    ) -> None:
        super().__init__(k, p, max_path_rate, signed_rate, direction)
        ca, cb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        if ca.ndim != 1 or ca.shape != cb.shape or not (np.all(np.isfinite(ca)) and np.all(np.isfinite(cb))):
            raise NmGymError(f"a and b must be finite 1-D sequences of one length, got a={a!r}, b={b!r}")
        self.a, self.b = ca, cb

    @classmethod
    def from_env(  # type: ignore[override]
        cls, env: Any, k: float, p: float, a: ArrayLike = (), b: ArrayLike = (), direction: float | None = None
    ) -> PhaseModulatedNMPower:
        """A phase-modulated NM-p policy with ``env``'s action mapping and start branch (``env`` may be wrapped; ``direction`` given: that branch)."""
        return cls(k, p, a, b, **cls._mapping_of(env), direction=_direction_of(env) if direction is None else direction)

    def commanded_rate(self, observation: ArrayLike) -> NDArray[np.float64]:
        obs = np.asarray(observation, dtype=np.float64).reshape(-1, _OBS_DIM)
        base = super().commanded_rate(obs)
        if self.a.size == 0:
            return base
        return base * phase_modulation(obs[:, _COS_INDEX], obs[:, _SIN_INDEX], self.a, self.b)

    def __repr__(self) -> str:
        return (
            f"PhaseModulatedNMPower(k={self.k!r}, p={self.p!r}, a={self.a.tolist()!r}, b={self.b.tolist()!r}, "
            f"max_path_rate={self.max_path_rate!r}, signed_rate={self.signed_rate!r}, direction={self.direction!r})"
        )
