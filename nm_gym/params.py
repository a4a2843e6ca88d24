"""The environment's settings: one frozen, validated object (dm_control's Physics/Task split).

:class:`EnvParams` holds one field per keyword argument of
:class:`nm_gym.envs.circle_tracking.PA10CircleTrackingEnv`, with the same names and
defaults. Every field is tagged with its kind in ``metadata["kind"]``:

* ``"physics"``: changes the motion or the dynamics (path, timing, tracking loop, model);
* ``"action"``: the mapping from action to path rate;
* ``"reward"``: reward weights;
* ``"limits"``: what ends an episode early;
* ``"score"``: the distance that scores 1 (:mod:`nm_gym.score`);
* ``"render"``: rendering only.

The env, the baselines and the training code read settings from here; nobody
re-derives a default. :func:`rates_to_actions` / :func:`actions_to_rates` are the one
mapping between path rate (rad/s) and the normalised action.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nm_gym.errors import NmGymError, check_bool, check_finite, check_int_in, check_non_negative, check_positive
from nm_gym.model import DH_D_M, HOME_QPOS_DEG, JOINT_NAMES, JOINT_SPEED_LIMITS_RAD_S, JOINT_TORQUE_LIMITS_NM, limits_of
from nm_gym.path import MAX_PLANE_TILT_RAD, PATH_SHAPES

# Defaults of the keyword arguments that other modules need too (the study's settings).
DEFAULT_RADIUS_M = 0.2
DEFAULT_DURATION_S = 60.0
DEFAULT_RAMP_TIME_S = 15.0
DEFAULT_CONTROL_DT_S = 0.05
DEFAULT_MAX_PATH_RATE_RAD_S = 4.0
DEFAULT_MAX_TRACKING_ERROR_M = 0.01
# Inverse kinematics (nm_gym.ik, docs/singularity.md): the modes, DLS's damping lambda0
# (m/rad) and the |det J| (m^3) below which it acts (exact IK above: the study's circle,
# |det J| >= 0.0109 m^3, is untouched), and the adjugate mode's largest gain b.
IK_MODES: tuple[str, ...] = ("exact", "dls", "adjugate")
DEFAULT_DLS_DAMPING = 0.02
DEFAULT_DLS_THRESHOLD_M3 = 0.005
DEFAULT_MAX_NM_GAIN = 50.0

KINDS: tuple[str, ...] = ("physics", "action", "reward", "limits", "score", "render")

# How the arm moves (nm_gym.physics): exactly as the tracking loop integrates it (the study's
# Table 1), or simulated by MuJoCo under velocity servos (the study's real-robot runs) or
# computed-torque control (the study's next step).
DYNAMICS_MODES: tuple[str, ...] = ("kinematic", "velocity_servo", "computed_torque")
# Which joint torque the episode's peaks, the torque limits and the cost read in the physics modes:
# the drives' own ("drive", gravity included: what a drive's limit bounds) or the drives' less the
# model's gravity term at the simulated pose ("gravity_removed": the study's measured quantity,
# Figs. 4-6, and the kinematic mode's torque, whose inverse dynamics has no gravity by default).
TORQUE_MEASURES: tuple[str, ...] = ("drive", "gravity_removed")
# MuJoCo's step in the physics modes (Seconds) when physics_dt is None. The servo's: 10 ms (Gymnasium's
# MuJoCo envs' step), where CS-1's and NM-1's figures lie within 1 % of a 1 ms step and 0.3 % of 0.25 ms
# (MuJoCo's implicitfast integrates the velocity loop implicitly; tests/test_physics.py). Computed torque's:
# 1 ms, a digital controller's 1 kHz and the study's sample period (held over a 10 ms step, the torque's
# lag would be most of the tracking error, and the model error would not show).
DEFAULT_SERVO_PHYSICS_DT_S = 0.01
DEFAULT_TORQUE_PHYSICS_DT_S = 0.001
MIN_PHYSICS_DT_S, MAX_PHYSICS_DT_S = 1e-5, 0.01
# Physics steps per control step at most (a control step of 1 s at 0.1 ms).
MAX_PHYSICS_STEPS_PER_CONTROL_STEP = 10_000
# The velocity servos' bandwidth (Hertz; nm_gym.model.velocity_servo_gains). No public value for
# the PA-10's drives: an assumption, docs/model.md#drives.
DEFAULT_SERVO_BANDWIDTH_HZ = 50.0
# The computed-torque controller's error dynamics, critically damped: natural frequency (Hertz).
DEFAULT_TORQUE_PD_FREQUENCY_HZ = 10.0
MAX_DRIVE_FREQUENCY_HZ = 1000.0
# Largest relative error of the computed-torque controller's link masses and inertias.
MAX_MODEL_ERROR = 0.5
MAX_MODEL_ERROR_SEED = 2**32 - 1
# The servo's time constant 1 / (2 pi f) must span at least one physics step (2 pi f dt <= 1):
# beyond, MuJoCo's implicit step still runs but smears the loop (its torques depend on dt).
SERVO_STEP_RESOLUTION_LIMIT = 1.0
# The servo's position correction kp, applied explicitly by MuJoCo at each step, is stable for
# kp * physics_dt below 2 at every bandwidth (implicit velocity term; tests/test_physics.py).
SERVO_POSITION_STABILITY_LIMIT = 2.0
# The computed-torque loop applies its torque held over a step (explicitly) to a semi-implicit
# Euler step; for the critically damped error dynamics that is stable for w dt < 2 (sqrt 2 - 1)
# (w = 2 pi torque_pd_frequency_hz; the spectral radius of the step's matrix, tests/test_physics.py).
TORQUE_PD_STABILITY_LIMIT = 2.0 * (math.sqrt(2.0) - 1.0)

# For e' = -kp e the order-4 two-derivative RK step is the RK4 stability polynomial
# 1 + z + z^2/2 + z^3/6 + z^4/24 (z = -kp h); |R| <= 1 on the real axis for kp h below this.
RK4_REAL_STABILITY_LIMIT = 2.785
# Bounds on sizes: beyond these an env is a mistake, not a setting.
MAX_N_SUBSTEPS = 1000
MAX_RENDER_SIZE_PX = 8192
# The smallest blow-up bound on the joint speed (rad/s): a speed a motion can have. Below it
# the rounding of a pose at rest (joint speeds ~1e-16 rad/s) would end an episode at reset.
MIN_SINGULAR_JOINT_SPEED_RAD_S = 1e-6
# The largest reward weight or penalty magnitude: beyond it a step's reward can overflow to inf.
MAX_REWARD_WEIGHT = 1e6
MAX_EPISODE_STEPS = 10_000_000
# Physical bounds, checked before any computation (a value past them is a mistake, and some
# would otherwise cost minutes of IK before the path is found unreachable, or overflow an
# observation). The arm reaches 1.345 m (the sum of the DH link lengths, nm_gym.model.DH_D_M).
MAX_PATH_SIZE_M = 1.5  # radius (and the ellipse's other semi-axis), singular_distance_m
MAX_DURATION_S = 3600.0  # an hour of motion: 72,000 control steps at the default control_dt
MIN_CONTROL_DT_S, MAX_CONTROL_DT_S = 1e-4, 1.0
MAX_PATH_RATE_BOUND_RAD_S = 100.0  # max_path_rate
MAX_KP_1_S = 1e4
# Per-joint caps: a torque limit within [1e-6, 1e4] N m (the PA-10's largest is 158 N m; the
# observation bounds the running peak torque at 1e6 N m, the cost divides by the limit), a
# speed limit within [1e-6, 100] rad/s (the observation bounds joint rates at 100 rad/s).
MIN_JOINT_LIMIT, MAX_TORQUE_LIMIT_NM, MAX_SPEED_LIMIT_RAD_S = 1e-6, 1e4, 100.0
MAX_SINGULAR_JOINT_SPEED_RAD_S = 1e3
MAX_NM_GAIN_BOUND = 1e4  # max_nm_gain, (rad/s)/m^3
MAX_DLS_DAMPING = 10.0  # m/rad
MAX_TRACKING_ERROR_BOUND_M = 1.0
# A score reference (the distance that scores 1) beyond this is no distance an episode travels.
MAX_SCORE_CEILING_M = 1e6
# Largest uniform reset noise per active joint (Degrees). It keeps starts near the study's
# pose; at this bound about one draw in five fails the start checks and is redrawn.
MAX_INITIAL_QPOS_NOISE_DEG = 10.0
RENDER_MODES: tuple[str | None, ...] = (None, "rgb_array")
# Range of ellipse_ratio (semi-axis along y_a over radius): beyond it an ellipse is a mistake.
MIN_ELLIPSE_RATIO, MAX_ELLIPSE_RATIO = 0.1, 10.0
# |start_phase_rad| bound (Radians): one lap either way; the path is periodic.
MAX_START_PHASE_RAD = 2.0 * math.pi
# What crossing a joint speed or torque limit does: end the episode, or only cost (Safety-Gymnasium style).
LIMIT_MODES: tuple[str, ...] = ("terminate", "cost")


# (field, low, high, unit): the physical bounds of the numeric fields, checked after the types.
_BOUNDS: tuple[tuple[str, float, float, str], ...] = (
    ("radius", 0.0, MAX_PATH_SIZE_M, "m"),
    ("singular_distance_m", 0.0, MAX_PATH_SIZE_M, "m"),
    ("duration", 0.0, MAX_DURATION_S, "s"),
    ("control_dt", MIN_CONTROL_DT_S, MAX_CONTROL_DT_S, "s"),
    ("max_path_rate", 0.0, MAX_PATH_RATE_BOUND_RAD_S, "rad/s"),
    ("kp", 0.0, MAX_KP_1_S, "1/s"),
    ("singular_joint_speed", 0.0, MAX_SINGULAR_JOINT_SPEED_RAD_S, "rad/s"),
    ("max_nm_gain", 0.0, MAX_NM_GAIN_BOUND, "(rad/s)/m^3"),
    ("dls_damping", 0.0, MAX_DLS_DAMPING, "m/rad"),
    ("max_tracking_error_m", 0.0, MAX_TRACKING_ERROR_BOUND_M, "m"),
    ("score_ceiling_m", 0.0, MAX_SCORE_CEILING_M, "m"),
)
# The same for the physics modes' fields (checked with them, after their types).
_PHYSICS_BOUNDS: tuple[tuple[str, float, float, str], ...] = (
    ("physics_dt", MIN_PHYSICS_DT_S, MAX_PHYSICS_DT_S, " s"),
    ("servo_bandwidth_hz", 0.0, MAX_DRIVE_FREQUENCY_HZ, " Hz"),
    ("torque_pd_frequency_hz", 0.0, MAX_DRIVE_FREQUENCY_HZ, " Hz"),
    ("model_error", 0.0, MAX_MODEL_ERROR, " (a fraction)"),
)


def _kind(kind: str, default: Any) -> Any:
    return field(default=default, metadata={"kind": kind})


# -- strict checks (nm_gym.errors) ----------------------------------------------------------------
_real, _positive, _non_negative, _flag, _int_in = check_finite, check_positive, check_non_negative, check_bool, check_int_in


def _numbers(name: str, value: object) -> list[float]:
    """A sequence of real numbers (list, tuple or 1-D array) as floats."""
    if isinstance(value, (str, bytes, Mapping)) or np.ndim(value) != 1:  # type: ignore[arg-type]
        raise NmGymError(f"{name} must be a sequence of numbers, got {value!r}")
    items: list[Any] = list(value)  # type: ignore[call-overload]
    return [_real(f"{name}[{i}]", v) for i, v in enumerate(items)]


def _per_joint(name: str, value: object, high: float) -> str | float | tuple[float, ...] | None:
    """``"pa10"``, ``None``, a number in [MIN_JOINT_LIMIT, high], or 7 such numbers (S1..W2)."""
    if value is None or (isinstance(value, str) and value == "pa10"):
        return value
    if isinstance(value, str):
        raise NmGymError(f'{name} must be "pa10", None, a number or 7 numbers (S1..W2), got {value!r}')
    if np.ndim(value) == 0:  # type: ignore[arg-type]
        number = _positive(name, value.item() if isinstance(value, np.ndarray | np.generic) else value)
        if not MIN_JOINT_LIMIT <= number <= high:
            raise NmGymError(f"{name} must lie in [{MIN_JOINT_LIMIT:g}, {high:g}], got {value!r}")
        return number
    values = _numbers(name, value)
    if len(values) != len(JOINT_NAMES) or not all(MIN_JOINT_LIMIT <= v <= high for v in values):
        raise NmGymError(f"{name} must be one number or 7 (S1..W2), each in [{MIN_JOINT_LIMIT:g}, {high:g}], got {value!r}")
    return tuple(values)


def _limits_vector(value: str | float | tuple[float, ...] | None, pa10: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """The 6 active-joint limits (S1 S2 E1 E2 W1 W2) of a per-joint setting, or None."""
    if value is None:
        return None
    if isinstance(value, str):
        return limits_of(pa10)
    if isinstance(value, float):
        return limits_of(np.full(len(JOINT_NAMES), value))
    return limits_of(np.array(value))


# -- the one mapping between path rate and action -------------------------------------------------
def rate_map(max_path_rate: float, signed_rate: bool) -> tuple[float, float]:
    """``(scale, offset)`` of the affine map ``rate = offset + scale * action`` (rad/s).

    ``c = (a + 1) / 2 * max_path_rate`` in [0, max_path_rate], or ``c = a *
    max_path_rate`` in [-max_path_rate, max_path_rate] when ``signed_rate``. The one
    statement of the mapping: the vectorised functions below and the env's scalar
    path both use it.
    """
    if signed_rate:
        return max_path_rate, 0.0
    return 0.5 * max_path_rate, 0.5 * max_path_rate


def actions_to_rates(actions: ArrayLike, max_path_rate: float, signed_rate: bool) -> NDArray[np.float64]:
    """Commanded path rates (rad/s) of normalised actions, clipped to [-1, 1] first."""
    scale, offset = rate_map(max_path_rate, signed_rate)
    return offset + scale * np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)


def rates_to_actions(rates_rad_s: ArrayLike, max_path_rate: float, signed_rate: bool) -> NDArray[np.float64]:
    """Inverse of :func:`actions_to_rates`, clipped to [-1, 1] (rates in rad/s)."""
    scale, offset = rate_map(max_path_rate, signed_rate)
    return np.clip((np.asarray(rates_rad_s, dtype=np.float64) - offset) / scale, -1.0, 1.0)


@dataclass(frozen=True)
class EnvParams:
    """Every setting of ``PA10CircleTrackingEnv``, validated and normalised.

    Field names, defaults and units are the env's keyword arguments (see its class
    docstring, Arguments table). ``initial_qpos_deg`` is stored as a tuple of 7 floats;
    per-joint limits as ``"pa10"``, ``None``, a float or a tuple of 7 floats.

    Raises:
        NmGymError: on any invalid value, naming the argument and the value.
    """

    radius: float = _kind("physics", DEFAULT_RADIUS_M)
    path_shape: str = _kind("physics", "circle")
    ellipse_ratio: float = _kind("physics", 1.0)
    singular_distance_m: float | None = _kind("physics", None)
    start_phase_rad: float = _kind("physics", 0.0)
    plane_tilt_rad: float = _kind("physics", 0.0)
    duration: float = _kind("physics", DEFAULT_DURATION_S)
    ramp_time: float = _kind("physics", DEFAULT_RAMP_TIME_S)
    ramp: bool = _kind("physics", True)
    kp: float = _kind("physics", 15.0)
    initial_qpos_deg: tuple[float, ...] = _kind("physics", tuple(HOME_QPOS_DEG))
    initial_qpos_noise_deg: float = _kind("physics", 0.0)
    control_dt: float = _kind("physics", DEFAULT_CONTROL_DT_S)
    n_substeps: int = _kind("physics", 1)
    max_path_rate: float = _kind("action", DEFAULT_MAX_PATH_RATE_RAD_S)
    signed_rate: bool = _kind("action", False)
    inverse_kinematics: str = _kind("physics", "exact")
    dls_damping: float = _kind("physics", DEFAULT_DLS_DAMPING)
    dls_threshold_m3: float | None = _kind("physics", DEFAULT_DLS_THRESHOLD_M3)
    max_nm_gain: float = _kind("action", DEFAULT_MAX_NM_GAIN)
    gravity: bool = _kind("physics", False)
    viscous_friction: bool = _kind("physics", False)
    armature: bool = _kind("physics", False)
    w_distance: float = _kind("reward", 1.0)
    w_torque: float = _kind("reward", 1.0)
    w_work: float = _kind("reward", 0.1)
    w_speed: float = _kind("reward", 0.0)
    violation_penalty: float = _kind("reward", 0.0)
    joint_speed_limits: str | float | tuple[float, ...] | None = _kind("limits", "pa10")
    joint_torque_limits: str | float | tuple[float, ...] | None = _kind("limits", "pa10")
    position_limits: bool = _kind("limits", True)
    singular_joint_speed: float = _kind("limits", 50.0)
    max_tracking_error_m: float | None = _kind("limits", DEFAULT_MAX_TRACKING_ERROR_M)
    limit_mode: str = _kind("limits", "terminate")
    score_ceiling_m: float | None = _kind("score", None)
    render_mode: str | None = _kind("render", None)
    width: int = _kind("render", 640)
    height: int = _kind("render", 480)
    dynamics: str = _kind("physics", "kinematic")
    physics_dt: float | None = _kind("physics", None)
    servo_bandwidth_hz: float = _kind("physics", DEFAULT_SERVO_BANDWIDTH_HZ)
    torque_pd_frequency_hz: float = _kind("physics", DEFAULT_TORQUE_PD_FREQUENCY_HZ)
    model_error: float = _kind("physics", 0.0)
    model_error_seed: int = _kind("physics", 0)
    torque_measure: str = _kind("physics", "drive")

    KINDS: ClassVar[tuple[str, ...]] = KINDS

    def __post_init__(self) -> None:
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        for name in ("radius", "duration", "control_dt", "max_path_rate", "singular_joint_speed"):
            put(name, _positive(name, getattr(self, name)))
        if self.singular_joint_speed < MIN_SINGULAR_JOINT_SPEED_RAD_S:
            raise NmGymError(
                f"singular_joint_speed must be >= {MIN_SINGULAR_JOINT_SPEED_RAD_S} rad/s (a joint speed a motion can have; "
                f"the rounding of a pose at rest would pass a smaller bound), got {self.singular_joint_speed!r}"
            )
        for name in ("ramp_time", "kp", "initial_qpos_noise_deg"):
            put(name, _non_negative(name, getattr(self, name)))
        for name in ("w_distance", "w_torque", "w_work", "w_speed", "violation_penalty"):
            put(name, _real(name, getattr(self, name)))
            if abs(getattr(self, name)) > MAX_REWARD_WEIGHT:
                raise NmGymError(f"{name} must lie in [-{MAX_REWARD_WEIGHT:g}, {MAX_REWARD_WEIGHT:g}] (a larger weight can overflow the reward), got {getattr(self, name)!r}")
        for name in ("ramp", "signed_rate", "gravity", "viscous_friction", "armature", "position_limits"):
            put(name, _flag(name, getattr(self, name)))
        put("n_substeps", _int_in("n_substeps", self.n_substeps, 1, MAX_N_SUBSTEPS))
        put("width", _int_in("width", self.width, 1, MAX_RENDER_SIZE_PX))
        put("height", _int_in("height", self.height, 1, MAX_RENDER_SIZE_PX))
        put("joint_speed_limits", _per_joint("joint_speed_limits", self.joint_speed_limits, MAX_SPEED_LIMIT_RAD_S))
        put("joint_torque_limits", _per_joint("joint_torque_limits", self.joint_torque_limits, MAX_TORQUE_LIMIT_NM))
        if self.max_tracking_error_m is not None:
            put("max_tracking_error_m", _positive("max_tracking_error_m", self.max_tracking_error_m))
        if self.score_ceiling_m is not None:
            put("score_ceiling_m", _positive("score_ceiling_m", self.score_ceiling_m))
        if not isinstance(self.path_shape, str) or self.path_shape not in PATH_SHAPES:
            raise NmGymError(f"path_shape must be one of {list(PATH_SHAPES)}, got {self.path_shape!r}")
        put("ellipse_ratio", _positive("ellipse_ratio", self.ellipse_ratio))
        if not MIN_ELLIPSE_RATIO <= self.ellipse_ratio <= MAX_ELLIPSE_RATIO:
            raise NmGymError(
                f"ellipse_ratio must be in [{MIN_ELLIPSE_RATIO}, {MAX_ELLIPSE_RATIO}], got {self.ellipse_ratio!r}"
            )
        if self.path_shape == "circle" and self.ellipse_ratio != 1.0:
            raise NmGymError(f"a circle has ellipse_ratio 1, got {self.ellipse_ratio!r} (use path_shape='ellipse')")
        if self.singular_distance_m is not None:
            put("singular_distance_m", _non_negative("singular_distance_m", self.singular_distance_m))
        put("start_phase_rad", _real("start_phase_rad", self.start_phase_rad))
        if abs(self.start_phase_rad) > MAX_START_PHASE_RAD:
            raise NmGymError(f"start_phase_rad must be in [-2 pi, 2 pi] rad, got {self.start_phase_rad!r}")
        put("plane_tilt_rad", _real("plane_tilt_rad", self.plane_tilt_rad))
        if abs(self.plane_tilt_rad) > MAX_PLANE_TILT_RAD:
            raise NmGymError(f"plane_tilt_rad must be in [-pi/2, pi/2] rad, got {self.plane_tilt_rad!r}")
        if not isinstance(self.limit_mode, str) or self.limit_mode not in LIMIT_MODES:
            raise NmGymError(f"limit_mode must be one of {list(LIMIT_MODES)}, got {self.limit_mode!r}")
        if not isinstance(self.inverse_kinematics, str) or self.inverse_kinematics not in IK_MODES:
            raise NmGymError(f"inverse_kinematics must be one of {list(IK_MODES)}, got {self.inverse_kinematics!r}")
        put("dls_damping", _positive("dls_damping", self.dls_damping))
        if self.dls_threshold_m3 is not None:
            put("dls_threshold_m3", _positive("dls_threshold_m3", self.dls_threshold_m3))
        put("max_nm_gain", _positive("max_nm_gain", self.max_nm_gain))
        if not (self.render_mode is None or isinstance(self.render_mode, str)) or self.render_mode not in RENDER_MODES:
            raise NmGymError(f"render_mode must be one of {list(RENDER_MODES)}, got {self.render_mode!r}")

        q = _numbers("initial_qpos_deg", self.initial_qpos_deg)
        if len(q) != len(JOINT_NAMES):
            raise NmGymError(f"initial_qpos_deg must hold 7 angles (S1..W2, degrees), got {self.initial_qpos_deg!r}")
        if q[JOINT_NAMES.index("S3")] != 0.0:
            raise NmGymError(f"S3 is locked at 0 in this env; initial_qpos_deg has S3 = {q[2]!r}")
        put("initial_qpos_deg", tuple(q))
        if self.initial_qpos_noise_deg > MAX_INITIAL_QPOS_NOISE_DEG:
            raise NmGymError(
                f"initial_qpos_noise_deg must be <= {MAX_INITIAL_QPOS_NOISE_DEG} deg, got {self.initial_qpos_noise_deg!r}"
            )

        for name, low, high, unit in _BOUNDS:
            value = getattr(self, name)
            if value is not None and not low <= value <= high:
                raise NmGymError(f"{name} must lie in [{low:g}, {high:g}] {unit}, got {value!r}")
        if self.radius * self.ellipse_ratio > MAX_PATH_SIZE_M:
            raise NmGymError(f"the ellipse's semi-axis along y_a, radius * ellipse_ratio = {self.radius * self.ellipse_ratio:g} m, must be <= {MAX_PATH_SIZE_M:g} m")
        if self.ramp and 2.0 * self.ramp_time > self.duration:
            raise NmGymError(f"2 * ramp_time ({self.ramp_time!r} s) must not exceed duration ({self.duration!r} s)")
        steps = self.duration / self.control_dt
        n = round(steps)
        if n < 1 or abs(steps - n) > 1e-9 * steps:
            raise NmGymError(
                f"duration ({self.duration!r} s) must be a whole number of control_dt ({self.control_dt!r} s)"
            )
        if n > MAX_EPISODE_STEPS:
            raise NmGymError(
                f"duration / control_dt = {n} steps exceeds {MAX_EPISODE_STEPS} "
                f"(duration={self.duration!r} s, control_dt={self.control_dt!r} s)"
            )
        z = self.kp * self.control_dt / self.n_substeps
        if z >= RK4_REAL_STABILITY_LIMIT:
            need = math.floor(self.kp * self.control_dt / RK4_REAL_STABILITY_LIMIT) + 1
            raise NmGymError(
                f"kp * control_dt / n_substeps = {self.kp!r} * {self.control_dt!r} / {self.n_substeps!r} = {z:.4g} "
                f"is outside the integrator's stability interval (< {RK4_REAL_STABILITY_LIMIT}); "
                f"use n_substeps >= {need}, a smaller kp or a smaller control_dt"
            )
        self._check_dynamics()

    def _check_dynamics(self) -> None:
        """The physics modes' settings (nm_gym.physics): types, bounds, and steps MuJoCo can take."""
        put = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731 (frozen)
        if not isinstance(self.dynamics, str) or self.dynamics not in DYNAMICS_MODES:
            raise NmGymError(f"dynamics must be one of {list(DYNAMICS_MODES)}, got {self.dynamics!r}")
        for name in ("servo_bandwidth_hz", "torque_pd_frequency_hz"):
            put(name, _positive(name, getattr(self, name)))
        if self.physics_dt is not None:
            put("physics_dt", _positive("physics_dt", self.physics_dt))
        put("model_error", _non_negative("model_error", self.model_error))
        put("model_error_seed", _int_in("model_error_seed", self.model_error_seed, 0, MAX_MODEL_ERROR_SEED))
        for name, low, high, unit in _PHYSICS_BOUNDS:
            value = getattr(self, name)
            if value is not None and not low <= value <= high:
                raise NmGymError(f"{name} must lie in [{low:g}, {high:g}]{unit}, got {value!r}")
        if not isinstance(self.torque_measure, str) or self.torque_measure not in TORQUE_MEASURES:
            raise NmGymError(f"torque_measure must be one of {list(TORQUE_MEASURES)}, got {self.torque_measure!r}")
        if self.dynamics == "kinematic":
            if self.torque_measure == "gravity_removed" and self.gravity:
                raise NmGymError(
                    'torque_measure="gravity_removed" in the kinematic mode is its inverse dynamics without gravity: '
                    "it needs gravity=False (got gravity=True)"
                )
            return
        flags = [f for f in ("gravity", "viscous_friction", "armature") if getattr(self, f)]
        if flags:
            raise NmGymError(
                f"{flags} are the kinematic mode's inverse-dynamics options; dynamics={self.dynamics!r} always "
                "simulates gravity, motor inertia and viscous friction (leave them False)"
            )
        dt = self.physics_step_s
        steps = self.control_dt / dt
        n = round(steps)
        if n < 1 or abs(steps - n) > 1e-9 * steps:
            raise NmGymError(f"control_dt ({self.control_dt!r} s) must be a whole number of physics_dt ({dt!r} s)")
        if n > MAX_PHYSICS_STEPS_PER_CONTROL_STEP:
            raise NmGymError(
                f"control_dt / physics_dt = {n} physics steps per control step exceeds {MAX_PHYSICS_STEPS_PER_CONTROL_STEP}"
            )
        if self.dynamics == "velocity_servo":
            if self.kp * dt >= SERVO_POSITION_STABILITY_LIMIT:
                raise NmGymError(
                    f"kp * physics_dt = {self.kp!r} * {dt!r} = {self.kp * dt:.4g} makes the servo's position correction "
                    f"unstable (< {SERVO_POSITION_STABILITY_LIMIT:g}); use physics_dt < {SERVO_POSITION_STABILITY_LIMIT / self.kp:.4g} s"
                )
        else:
            z = 2.0 * math.pi * self.torque_pd_frequency_hz * dt
            if z >= TORQUE_PD_STABILITY_LIMIT:
                raise NmGymError(
                    f"2 pi torque_pd_frequency_hz * physics_dt = {z:.4g} is outside the sampled loop's stability interval "
                    f"(< {TORQUE_PD_STABILITY_LIMIT:.4g}); use physics_dt < "
                    f"{TORQUE_PD_STABILITY_LIMIT / (2.0 * math.pi * self.torque_pd_frequency_hz):.4g} s or a lower torque_pd_frequency_hz"
                )

    @property
    def physics_step_s(self) -> float:
        """MuJoCo's step in the physics modes (Seconds): ``physics_dt``, or the mode's default when it is None
        (:data:`DEFAULT_SERVO_PHYSICS_DT_S` for the servo, :data:`DEFAULT_TORQUE_PHYSICS_DT_S` otherwise)."""
        if self.physics_dt is not None:
            return self.physics_dt
        return DEFAULT_SERVO_PHYSICS_DT_S if self.dynamics == "velocity_servo" else DEFAULT_TORQUE_PHYSICS_DT_S

    @property
    def physics_steps(self) -> int:
        """MuJoCo steps per control step in the physics modes, ``control_dt / physics_step_s``."""
        return round(self.control_dt / self.physics_step_s)

    # -- construction and copies ----------------------------------------------------------------
    @classmethod
    def from_kwargs(cls, mapping: Mapping[str, Any]) -> EnvParams:
        """Parameters from keyword arguments; unknown names raise :class:`NmGymError`."""
        known = cls.field_names()
        unknown = sorted(set(mapping) - set(known))
        if unknown:
            raise NmGymError(f"unknown env arguments {unknown}; known: {list(known)}")
        return cls(**mapping)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """All field names, in declaration order (the env's keyword arguments)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def fields_of_kind(cls, kind: str) -> tuple[str, ...]:
        """Names of the fields of one kind (see :data:`KINDS`)."""
        if kind not in KINDS:
            raise NmGymError(f"kind must be one of {list(KINDS)}, got {kind!r}")
        return tuple(f.name for f in dataclasses.fields(cls) if f.metadata["kind"] == kind)

    def replace(self, **changes: Any) -> EnvParams:
        """A validated copy with some fields changed."""
        return type(self).from_kwargs({**self.to_kwargs(), **changes})

    def to_kwargs(self) -> dict[str, Any]:
        """Every field as JSON-friendly keyword arguments (tuples become lists)."""
        return {name: _jsonable(getattr(self, name)) for name in self.field_names()}

    def changed(self) -> dict[str, Any]:
        """The fields that differ from their defaults, JSON-friendly."""
        default = _defaults()
        return {k: v for k, v in self.to_kwargs().items() if v != default[k]}

    def physics_kwargs(self) -> dict[str, Any]:
        """The physics and action fields: what a reference run of the same motion needs."""
        out = self.to_kwargs()
        return {k: out[k] for k in (*self.fields_of_kind("physics"), *self.fields_of_kind("action"))}

    # -- derived facts --------------------------------------------------------------------------
    @property
    def max_steps(self) -> int:
        """Control steps in a full episode, ``duration / control_dt``."""
        return round(self.duration / self.control_dt)

    @property
    def joint_speed_limits_rad_s(self) -> NDArray[np.float64] | None:
        """Joint speed limits (6,) S1 S2 E1 E2 W1 W2 (rad/s), or None when off."""
        return _limits_vector(self.joint_speed_limits, JOINT_SPEED_LIMITS_RAD_S)

    @property
    def joint_torque_limits_nm(self) -> NDArray[np.float64] | None:
        """Joint torque limits (6,) S1 S2 E1 E2 W1 W2 (N m), or None when off."""
        return _limits_vector(self.joint_torque_limits, JOINT_TORQUE_LIMITS_NM)

    @property
    def max_distance_bound_m(self) -> float:
        """No episode travels farther along the path than this (Metres).

        ``max(radius, ellipse_ratio * radius) * path_rate_bound_rad_s * T`` (the largest path speed
        per unit rate, m/rad, times the largest path angle) with ``T = duration -
        ramp_time`` under the ramp (each quintic blend covers half its time at full rate),
        else ``duration``.
        """
        t = self.duration - self.ramp_time if self.ramp else self.duration
        return max(1.0, self.ellipse_ratio) * self.radius * self.path_rate_bound_rad_s * t

    @property
    def command_scale(self) -> float:
        """What action +1 commands: ``max_nm_gain`` ((rad/s)/m^3, the gain b) in the adjugate
        mode, else ``max_path_rate`` (rad/s)."""
        return self.max_nm_gain if self.inverse_kinematics == "adjugate" else self.max_path_rate

    @property
    def path_rate_bound_rad_s(self) -> float:
        """No path rate passes this (rad/s, before the ramp): ``max_path_rate``, or in the
        adjugate mode ``max_nm_gain`` times Hadamard's bound on abs(det J) (the product of
        the six column norms, each at most ``sqrt(1 + L^2)``, ``L`` the sum of the DH link
        lengths in m: rows in m/rad and rad/rad)."""
        if self.inverse_kinematics != "adjugate":
            return self.max_path_rate
        reach_m = float(sum(DH_D_M))
        return self.max_nm_gain * (1.0 + reach_m * reach_m) ** 3

    def actions_to_rates(self, actions: ArrayLike) -> NDArray[np.float64]:
        """:func:`actions_to_rates` with this env's ``max_path_rate`` and ``signed_rate``."""
        return actions_to_rates(actions, self.max_path_rate, self.signed_rate)

    def rates_to_actions(self, rates_rad_s: ArrayLike) -> NDArray[np.float64]:
        """:func:`rates_to_actions` with this env's ``max_path_rate`` and ``signed_rate``."""
        return rates_to_actions(rates_rad_s, self.max_path_rate, self.signed_rate)


def _jsonable(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _defaults() -> dict[str, Any]:
    return EnvParams().to_kwargs()
