"""``nm_gym/PA10CircleTracking-v1``: choose the speed along a circle near a singularity (the configurable env)."""

from __future__ import annotations

import copy
import math
import weakref
from collections import OrderedDict
from itertools import pairwise
from operator import gt, lt, truediv
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike, NDArray

from nm_gym.errors import NmGymError, UnreachablePathError
from nm_gym.ik import make_tracker
from nm_gym.kinematics import PA10Kinematics
from nm_gym.model import (
    ACTIVE_JOINT_NAMES,
    JOINT_NAMES,
    load_model,
)
from nm_gym.params import (  # noqa: F401 (DEFAULT_*: re-exported for baselines and train)
    DEFAULT_CONTROL_DT_S,
    DEFAULT_DURATION_S,
    DEFAULT_MAX_PATH_RATE_RAD_S,
    DEFAULT_RADIUS_M,
    DEFAULT_RAMP_TIME_S,
    EnvParams,
    rate_map,
    rates_to_actions,
)
from nm_gym.path import EllipsePath, check_lap, make_path, move_tip
from nm_gym.physics import (  # noqa: F401 (PHYSICS_INFO_KEYS: re-exported)
    PHYSICS_INFO_KEYS,
    PhysicsTracker,
    PhysicsUnstableError,
    ReferenceKinematics,
    make_physics_tracker,
    make_reference,
)
from nm_gym.ramp import quintic_ramp
from nm_gym.score import normalized_score
from nm_gym.tracking import PathTracker, SingularityError

# det J of the 6x6 tip Jacobian is in m^3 (three rows in m/rad, three in rad/rad); the
# observation divides it by this (about its value at the study's initial pose, 0.011).
DET_J_SCALE_M3 = 0.01
# Tracking error in the observation is in millimetres.
_MM_PER_M = 1000.0

# (name, unit, bound): the observation, field by field. The bound is the Box's
# high (low = -high); values are clipped into it.
OBSERVATION_FIELDS: tuple[tuple[str, str, float], ...] = (
    # Joint angles pass their limits by at most one step's motion before the position-limit
    # termination; the env raises this bound if one step's largest motion needs it.
    *((f"q_{n}", "rad", math.pi * 3.0) for n in ACTIVE_JOINT_NAMES),
    *((f"qdot_{n}", "rad/s", 100.0) for n in ACTIVE_JOINT_NAMES),
    ("cos_q_star", "1", 1.0),
    ("sin_q_star", "1", 1.0),
    ("laps", "q*/(2 pi)", 1000.0),
    ("det_j_scaled", f"det J / {DET_J_SCALE_M3} m^3", 1e4),
    ("time_left_fraction", "1", 1.0),
    ("ramp_factor", "1", 1.0),
    ("last_command", "command c / max_path_rate (max_nm_gain in the adjugate mode)", 1.0),
    ("peak_joint_speed", "rad/s", 1e3),
    ("peak_joint_torque", "N m", 1e6),
    ("tracking_error", "mm", 1e6),
    ("work", "J", 1e9),
)
OBS_INDEX: dict[str, int] = {name: i for i, (name, _, _) in enumerate(OBSERVATION_FIELDS)}

LIMIT_FLAGS = ("singular", "joint_speed_limit", "joint_torque_limit", "joint_position_limit", "tracking_error_limit")
# The episode figures in every info (the study's Table 1 columns and the tracking quality).
EPISODE_METRICS = (
    "distance_m",
    "peak_joint_speed_rad_s",
    "peak_joint_torque_nm",
    "work_j",
    "max_tracking_error_m",
    "min_abs_det_j",
)

# A perturbed start is redrawn at most this many times before reset() gives up.
MAX_START_DRAWS = 20
# Steps of the one-lap reachability check (Radians of q*): the constructor checks the nominal
# start in 0.5 degree steps, a perturbed start in 2 degree steps; both are refined where a
# joint would move more than nm_gym.path.MAX_JOINT_STEP_RAD (near P).
_NOMINAL_CHECK_STEP_RAD = math.radians(0.5)
_START_CHECK_STEP_RAD = math.radians(2.0)
# The nominal check's coarse pass (nm_gym.path.check_lap's coarse_step_rad): 46 samples a lap.
_COARSE_CHECK_STEP_RAD = math.radians(8.0)
# The straight tip move to the start (nm_gym.path.move_tip, predicted): steps of at most this
# (Metres); on 80 drawn tasks the start poses matched those of 2 mm steps within 5e-12 rad.
_START_MOVE_STEP_M = 0.01
# A start pose with abs(det J) below this (m^3) is singular and refused: 1e-4 of the study's
# start (0.0109 m^3); at the shoulder singularity, a wrist centre about 6 um from the S1 axis.
MIN_START_ABS_DET_J_M3 = 1e-6

_D = EnvParams()  # the defaults of the env's keyword arguments
_PARAM_NAMES = frozenset(EnvParams.field_names())


_compiled_models: dict[tuple[bool, bool, bool], mujoco.MjModel] = {}


def _compiled_model(gravity: bool, viscous_friction: bool, armature: bool) -> mujoco.MjModel:
    """The env's own copy of the scene model with these settings.

    Compiled once per process and settings (~23 ms), then copied (~3 ms): each env still
    owns its model, so nothing one env changes in it reaches another.
    """
    key = (gravity, viscous_friction, armature)
    model = _compiled_models.get(key)
    if model is None:
        model = _compiled_models[key] = load_model(gravity=gravity, viscous_friction=viscous_friction, armature=armature, scene=True)
    return copy.deepcopy(model)


# The settings the compiled model and a physics mode's simulated arm are built from: configure() keeps them.
_MODEL_FIELDS = ("gravity", "viscous_friction", "armature", *PhysicsTracker.PLANT_FIELDS)
# The path, nominal start pose and det J's sign there of recent settings, keyed by the fields
# they depend on (the kinematics and the joint ranges are the same in every model variant):
# building an env for settings seen before skips the IK and the lap check (~17 ms).
_GEOMETRY_FIELDS = ("path_shape", "radius", "ellipse_ratio", "singular_distance_m", "start_phase_rad", "plane_tilt_rad", "initial_qpos_deg")
_MAX_CACHED_GEOMETRIES = 4096
_geometry_cache: OrderedDict[tuple[Any, ...], tuple[EllipsePath, NDArray[np.float64], float]] = OrderedDict()


def _geometry_key(params: EnvParams) -> tuple[Any, ...]:
    return tuple(getattr(params, name) for name in _GEOMETRY_FIELDS)


def _action_number(action: object) -> float:
    """The one number of an action (a number or a 1-element array/sequence), strictly."""
    if isinstance(action, (str, bytes)):
        raise NmGymError(f"action must hold one number (a real), got {action!r}")
    try:
        a = np.asarray(action)
    except (TypeError, ValueError) as exc:
        raise NmGymError(f"action must hold one number (a real), got {action!r}") from exc
    if a.size != 1 or a.dtype.kind not in "iuf":  # bools, strings, objects, complex: no
        raise NmGymError(f"action must hold one number (a real), got {action!r}")
    return float(a.reshape(-1)[0])


class PA10CircleTrackingEnv(gym.Env[NDArray[np.float32], NDArray[np.float32]]):
    """The PA-10's tip tracks a 0.2 m circle near its shoulder singularity; the agent sets the speed.

    ## Description
    A Mitsubishi PA-10 arm with S3 locked (6R: S1 S2 E1 E2 W1 W2) moves its tip around a
    horizontal circle that starts 0.07 m from the shoulder singularity P (wrist centre
    on the S1 axis), holding the tip orientation. The path can also be an ellipse
    (``path_shape``), pass closer to P down to through it (``singular_distance_m``) and
    start elsewhere on it (``start_phase_rad``); the defaults are the study's task. A
    resolved-rate loop with feedback
    ``kp`` follows the path (:mod:`nm_gym.tracking`); joint torques come from MuJoCo
    inverse dynamics. The only decision is the path rate ``qdot*`` (rad/s of path
    angle). Near P a constant rate drives joint speeds and torques up; natural motion
    (``qdot* = b det J``) slows down by itself. ``dynamics`` chooses how the arm moves:
    exactly as the loop integrates it (``"kinematic"``, the default: the study's Table 1),
    or simulated by MuJoCo under its drives, velocity servos (``"velocity_servo"``: the
    study's real-robot runs) or computed-torque control (``"computed_torque"``); see
    Physics modes.

    ## Action space
    ``Box(-1, 1, (1,), float32)``: the commanded path rate, ``c = (a + 1) / 2 *
    max_path_rate`` in [0, max_path_rate] rad/s, or ``c = a * max_path_rate`` when
    ``signed_rate=True``. Out-of-range actions are clipped; NaN, strings and anything but
    one real number raise ``NmGymError``. With ``inverse_kinematics="adjugate"`` the action
    commands natural motion's gain instead: ``c = b`` in [0, max_nm_gain] (or
    [-max_nm_gain, max_nm_gain]) (rad/s)/m^3, and the path rate is ``qdot* = s0 b det J``
    (``s0`` the sign of det J at the start), so the tip may reverse where det J changes sign
    (docs/singularity.md).
    The env then applies, to every policy alike: (1) a linear blend inside the control
    step from the previous command to the new one, so ``qddot*`` stays bounded and a
    change of command gives no torque impulse (a step of command becomes a ramp of
    ``control_dt`` seconds); (2) the study's start/stop protocol, ``qdot* = rho(t) c``
    with the quintic ``rho`` of :func:`nm_gym.ramp.quintic_ramp` over the first and last
    ``ramp_time`` seconds (``ramp=False`` switches it off). The episode starts at rest.

    ## Observation space
    ``Box(-high, high, (23,), float32)``; fields in :data:`OBSERVATION_FIELDS` order:

    | index | field | unit |
    |---|---|---|
    | 0-5 | joint angles S1 S2 E1 E2 W1 W2 | rad |
    | 6-11 | joint rates | rad/s |
    | 12, 13 | cos q*, sin q* (path phase; q* = 0 is the point nearest P) | 1 |
    | 14 | laps travelled, (q* - start_phase_rad)/(2 pi) | 1 |
    | 15 | det J / DET_J_SCALE_M3 (0.01 m^3) | 1 |
    | 16 | time left / duration | 1 |
    | 17 | ramp factor rho(t) now | 1 |
    | 18 | last command c / max_path_rate (before the ramp; / max_nm_gain in the adjugate mode) | 1 |
    | 19 | running peak joint speed | rad/s |
    | 20 | running peak joint torque | N m |
    | 21 | tip position error norm | mm |
    | 22 | work so far | J |

    CS (``c`` constant) and NM (``c = b det J``, det J from index 15) are both
    functions of the observation alone. In the physics modes the fields keep their
    meaning for the simulated arm: joint angles and rates are MuJoCo's, det J is at the
    simulated pose, the peak torque and the work are the drives' torques, the tip error
    is the simulated tip's distance to ``x_d(q*)`` (``q*`` advances with the commanded
    rate whatever the arm does).

    ## Rewards
    Per step, with increments over the step (``d``) of the episode quantities:
    ``reward = w_distance d(distance) - w_torque d(peak |tau|) - w_work d(work)
    - w_speed d(peak |qdot|)``, where distance is the arc length travelled along the path
    (m; ``radius * (q* advanced)`` on the circle, :meth:`nm_gym.path.TipPath.distance_m`), peaks
    are over joints and time (N m, rad/s), work = integral of sum_i |tau_i qdot_i| (J).
    The episode sum is therefore ``w_distance distance - w_torque peak|tau| - w_work
    work - w_speed peak|qdot|``. A limit termination also charges ``violation_penalty``
    once (default 0; under ``limit_mode="cost"`` only the ends that still terminate charge
    it, see Episode end). Every term is in ``info``.

    ## Cost
    Every step also reports the joint speed and torque caps as a constraint cost
    (Safety-Gymnasium's ``info["cost"]`` convention), dimensionless, "the fraction of the
    cap": ``cost_torque = max(0, max_i (max over the step's samples of abs(tau_i)) /
    limit_i - 1)``, the largest over the joints (not their sum) of the relative excess of
    the step's own peak torque over the joint's limit; the step's samples are its inner
    samples, the torque just after its start and the sample it starts from. ``cost_speed``
    is the same for joint speeds, and ``cost = cost_torque + cost_speed``. A limit that is
    off (None) costs 0. The cost is reported in both ``limit_mode`` s; ``reset`` reports 0.

    ## Info
    Every ``reset`` and ``step`` returns (``step`` adds the reward terms
    ``reward_distance``, ``reward_torque``, ``reward_work``, ``reward_speed``,
    ``reward_violation``, which sum to the reward):

    | key | unit | meaning |
    |---|---|---|
    | time_s | s | time of the latest sample |
    | q_star_rad, path_rate_rad_s | rad, rad/s | path position q* and rate qdot* (after the ramp) |
    | path_speed_m_s | m/s | abs(d x_d / d q*) qdot* (radius * qdot* on the circle), the tip's speed along the path |
    | command_rad_s | rad/s | the policy's command c (before the ramp) |
    | det_j | m^3 | det J now |
    | tip_position_m | m | tip position (3,) of the latest sample, base frame |
    | joint_speed_rad_s, joint_torque_nm | rad/s, N m | (6,) arrays, S1 S2 E1 E2 W1 W2 |
    | distance_m | m | arc length travelled along the path (radius * (q* advanced) on the circle) |
    | peak_joint_speed_rad_s, peak_joint_speed_joint | rad/s | running peak over joints and time, and its joint |
    | peak_joint_torque_nm, peak_joint_torque_joint | N m | the same for torque |
    | work_j | J | integral of sum_i abs(tau_i qdot_i) |
    | max_tracking_error_m, min_abs_det_j | m, m^3 | running max tip position error, running min abs(det J) |
    | wrist_axis_distance_m, min_wrist_axis_distance_m | m | horizontal distance of the wrist centre to the S1 axis now (of the latest sample), and its running min: the measured closest approach to P |
    | singular, joint_speed_limit, joint_torque_limit, joint_position_limit, tracking_error_limit | bool | why a limit ended the episode (under ``limit_mode="cost"``, joint_speed_limit and joint_torque_limit say the limit was crossed at least once so far) |
    | cost, cost_torque, cost_speed | 1 | this step's constraint cost: relative excess over the caps (see Cost); 0 at reset |

    ## Starting state
    At rest at ``q* = start_phase_rad`` (default 0: the study's start, the path's point
    nearest P). The path comes from the reference pose ``initial_qpos_deg`` (S3 must be
    0): its frame ``x_a, y_a, z_a`` and P (:mod:`nm_gym.path`), the vertex nearest P at
    ``singular_distance_m`` from P along ``-x_a`` (None: the study's path, through the
    pose's own tip, 0.0702 m from P), the centre ``radius`` further along ``-x_a``. The
    start pose is the reference pose itself for the study's path and start; otherwise IK
    from it, by Newton continuation along the straight tip move to ``x_d(start_phase_rad)``
    with the orientation held (:func:`nm_gym.path.move_tip`), which keeps the reference
    pose's branch (sign of det J). The constructor refuses (``NmGymError``) a start outside
    the joint limits or singular (``abs(det J) < MIN_START_ABS_DET_J_M3``, 1e-6 m^3; e.g.
    ``singular_distance_m=0`` with ``start_phase_rad=0`` starts at P) and a path whose lap
    from the start leaves the reach, a joint limit or the start's branch
    (:func:`nm_gym.path.check_lap`: IK continuation in 0.5 degree steps, refined near P; a
    path through P is checked up to 1e-5 m from P on both sides, the crossing itself is
    the point; a coarse pass in 8 degree steps stands for it where every sample keeps a
    margin from the joint limits and from the elbow and wrist singularities). ``initial_qpos_noise_deg`` adds a uniform perturbation of that many
    degrees to the reference pose's active joints, drawn from ``self.np_random`` (default
    0: deterministic); path and start pose are rebuilt from each perturbed pose (so the
    closest approach stays ``singular_distance_m``) and checked as the constructor checks
    the nominal ones (and det J of the nominal start's sign; the lap in 2 degree steps),
    redrawn at most :data:`MAX_START_DRAWS` (20) times; then ``reset`` raises ``NmGymError``.
    The nominal start pose is :attr:`start_qpos_rad`. In the physics modes this pose is
    the reference's; the simulated arm starts at rest where its drives hold it against
    gravity (Physics modes).

    ## Episode end
    ``terminated`` when ``duration`` seconds have passed (the task ends; time is in the
    observation), or when a limit is crossed, flagged in ``info``: ``joint_speed_limit``,
    ``joint_torque_limit``, ``joint_position_limit``, ``tracking_error_limit`` (the tip
    position error passed ``max_tracking_error_m``), or ``singular``: the command would
    need joint rates above ``singular_joint_speed``, or an inner step did not resolve the
    motion between its samples (its error estimate above 1 rad, the joints moving farther
    than twice what the step's sampled rates allow or than ``singular_joint_speed`` allows,
    or, with ``inverse_kinematics="exact"``, det J changing sign; see
    :meth:`nm_gym.tracking.PathTracker.advance`). The step then stops at the last good
    sample instead of diverging: the observation and ``info`` describe that sample. ``truncated`` is never set by the env.
    In the physics modes a MuJoCo warning (the simulation unstable), a non-finite state or
    a simulated joint rate above ``singular_joint_speed`` ends the episode the same way,
    with ``info["physics_unstable"]``.

    ``limit_mode="cost"`` makes the joint speed and torque limits a constraint instead of
    an end: crossing them does not terminate (and charges no ``violation_penalty``); it is
    reported through the cost and the ``joint_speed_limit`` / ``joint_torque_limit`` flags,
    which then stay True from the first crossing on. The ``singular``, position and
    tracking-error ends terminate in both modes.

    ## Arguments
    Held in ``env.params``, an :class:`nm_gym.params.EnvParams` (frozen; build an env from one
    with :meth:`from_params`). Numbers must be real numbers (not bools or strings), flags
    bools; every bad value raises ``NmGymError`` naming the argument. The kind says what a
    setting changes (``EnvParams.fields_of_kind``).

    | argument | default | unit | kind | meaning |
    |---|---|---|---|---|
    | radius | 0.2 | m | physics | circle radius; an ellipse's semi-axis along x_a (towards P) |
    | path_shape | circle | | physics | "circle" or "ellipse" (:class:`nm_gym.path.EllipsePath`: same frame and vertex nearest P) |
    | ellipse_ratio | 1 | | physics | the ellipse's semi-axis along y_a over radius, 0.1 to 10; must be 1 for a circle |
    | singular_distance_m | None | m | physics | closest approach of the path to P (of the wrist centre to the S1 axis), >= 0 (0: through P); None: the study's, 0.0702 m (Starting state) |
    | start_phase_rad | 0 | rad | physics | q* at the start, -2 pi to 2 pi; 0 is the point nearest P (the study's start) |
    | plane_tilt_rad | 0 | rad | physics | the path plane's rotation about x_a, -pi/2 to pi/2 (positive lifts y_a towards +z); the vertex, P and the closest approach stay (:meth:`nm_gym.path.EllipsePath.from_initial_pose`); 0: the study's horizontal plane |
    | duration | 60 | s | physics | episode length |
    | ramp_time | 15 | s | physics | quintic start/stop blend at each end |
    | ramp | True | | physics | apply the blend (False: the command is used as is) |
    | kp | 15 | 1/s | physics | feedback gain of the tracking loop; ``kp * control_dt / n_substeps`` must be below 2.785, the real stability interval of the order-4 RK step |
    | initial_qpos_deg | [15, -37, 0, 80, 15, -45, -15] | deg | physics | S1..W2; S3 must be 0 |
    | initial_qpos_noise_deg | 0 | deg | physics | uniform reset noise on the active joints, at most 10 |
    | control_dt | 0.05 | s | physics | one env step; duration must be a multiple |
    | n_substeps | 1 | | physics | RK4 inner steps per env step, 1 to 1000 (50 = 1 kHz); 1 is within 1% of 1 kHz on CS-1 |
    | max_path_rate | 4 | rad/s | action | action +1 maps to this path rate |
    | signed_rate | False | | action | action -1 maps to -max_path_rate instead of 0 |
    | inverse_kinematics | exact | | physics | "exact" (``qdot = J^-1 v_ref``), "dls" (damped least squares) or "adjugate" (natural motion ``qdot = adj(J) (b t* + f)``, the action sets b); :mod:`nm_gym.ik`, docs/singularity.md |
    | dls_damping | 0.02 | m/rad | physics | DLS damping lambda0 (> 0), alike on the rad/rad orientation rows |
    | dls_threshold_m3 | 0.005 | m^3 | physics | DLS acts where abs(det J) is below this, lambda^2 = lambda0^2 (1 - (det J / w0)^2)^2 (> 0); None: lambda0 everywhere |
    | max_nm_gain | 50 | (rad/s)/m^3 | action | adjugate mode: action +1 maps to this gain b |
    | gravity | False | | physics | gravity in the inverse dynamics (kinematic mode; the physics modes always simulate it, and refuse True) |
    | viscous_friction | False | | physics | joint viscous friction 1 N m s/rad (the same) |
    | armature | False | | physics | link-referred motor inertia (the same) |
    | w_distance | 1 | 1/m | reward | reward per metre of path |
    | w_torque | 1 | 1/(N m) | reward | cost per N m of peak joint torque |
    | w_work | 0.1 | 1/J | reward | cost per joule of work |
    | w_speed | 0 | s/rad | reward | cost per rad/s of peak joint speed |
    | violation_penalty | 0 | | reward | charged once when a limit terminates the episode |
    | joint_speed_limits | pa10 | rad/s | limits | "pa10" (S1..W2: 0.99 0.99 1.99 1.99 6.28 6.28 6.28), a number, 7 numbers, or None (off) |
    | joint_torque_limits | pa10 | N m | limits | "pa10" (158 158 68 68 17 17 17), a number, 7 numbers, or None |
    | position_limits | True | | limits | terminate at the model's joint position limits |
    | singular_joint_speed | 50 | rad/s | limits | joint rate treated as unbounded: terminates with ``singular`` |
    | max_tracking_error_m | 0.01 | m | limits | tip position error that ends the episode with ``tracking_error_limit``; None: off |
    | limit_mode | terminate | | limits | "terminate": crossing a joint speed or torque limit ends the episode; "cost": it only costs (Episode end, Cost) |
    | score_ceiling_m | None | m | score | the distance that scores 1 (the task's ramp-aware time-optimal ceiling): the last step's ``info["score"]``, :mod:`nm_gym.score`; None: no score |
    | render_mode | None | | render | None or "rgb_array" |
    | width | 640 | px | render | render width, 1 to 8192 |
    | height | 480 | px | render | render height, 1 to 8192 |
    | dynamics | kinematic | | physics | "kinematic" (the arm moves as the loop integrates it), "velocity_servo" or "computed_torque" (MuJoCo simulates it under its drives; Physics modes) |
    | physics_dt | None | s | physics | MuJoCo's step in the physics modes, 1e-5 to 0.01; control_dt must be a multiple; None: 0.01 for the servo (its figures within 1 % of 1 ms), 0.001 for computed torque (a digital controller's 1 kHz) |
    | servo_bandwidth_hz | 50 | Hz | physics | velocity_servo: the drives' velocity-loop bandwidth f, kv = 2 pi f J_eff, up to 1000; ``kp * physics_dt`` must be below 2 |
    | torque_pd_frequency_hz | 10 | Hz | physics | computed_torque: natural frequency w / (2 pi) of the critically damped error dynamics (Kp = w^2, Kd = 2 w), up to 1000; ``w * physics_dt`` must be below 0.8284 |
    | model_error | 0 | | physics | computed_torque: the controller's link masses and inertias off by up to this fraction, 0 to 0.5 |
    | model_error_seed | 0 | | physics | computed_torque: the seed of those errors, 0 to 2^32 - 1 |
    | torque_measure | drive | | physics | the torque the peaks, ``joint_torque_limits`` and the cost read: "drive" (the drives' torque, gravity included) or "gravity_removed" (less the model's gravity term at the pose: the study's measured torque; in the kinematic mode it needs gravity=False and changes nothing) |

    ## Physics modes
    With ``dynamics="velocity_servo"`` or ``"computed_torque"`` the tracking loop above is the
    reference, and MuJoCo integrates the arm (gravity, the link-referred motor inertias,
    viscous friction 1 N m s/rad; torque drives saturated at the PA-10's limits) every
    ``physics_dt`` seconds under its drives (:mod:`nm_gym.physics`):

    * ``"velocity_servo"``: the loop's joint rates are the drives' velocity commands,
      ``u = qdot_ref + kp (q_ref - q)``, and each drive is a first-order velocity loop
      ``tau = sat(kv (u - qdot))``, ``kv = 2 pi servo_bandwidth_hz J_eff``
      (:func:`nm_gym.model.velocity_servo_gains`). Gravity leaves a static lag
      ``g(q) / (kv kp)``: about 53 mm Hz / f of tip error at the study's start.
    * ``"computed_torque"``: ``tau = sat(M^(qddot_ref + Kd e' + Kp e) + c^ + g^ + B^ qdot)``
      from the controller's model, exact or perturbed by ``model_error``.

    The arm starts at rest where its drives hold it against gravity. Peaks, work and the
    cost read the drives' torques at every physics step (with ``torque_measure=
    "gravity_removed"`` the peaks, the torque limits and the cost read them less the gravity
    term at each sample's pose; work stays the drives'); the tracking error and det J are
    sampled at the control steps. A torque command past a drive's limit saturates (the
    drive applies its limit) and sets ``torque_saturated``; it does not end the episode
    (``joint_torque_limits`` below the drives' limits still does). Every ``reset`` and
    ``step`` info adds (:data:`nm_gym.physics.PHYSICS_INFO_KEYS`):

    | key | unit | meaning |
    |---|---|---|
    | physics_unstable | bool | the step ended because the simulation became unstable (Episode end) |
    | torque_saturated | bool | a drive's torque command passed its limit during the step |
    | saturated_time_s | s | running time with a drive at its limit |
    | gravity_torque_nm | N m | (6,) the model's gravity term g(q) at the simulated pose |
    | joint_torque_gravity_removed_nm | N m | (6,) joint_torque_nm - gravity_torque_nm: the study's measured quantity (Figs. 4-6) |
    | tracking_error_m | m | the simulated tip's distance to x_d(q*) now |
    | reference_q_rad | rad | (6,) the reference's joint angles now |

    ## Rendering
    ``rgb_array`` uses MuJoCo's offscreen renderer with the path drawn; headless
    machines need ``MUJOCO_GL=egl`` (GPU) or ``MUJOCO_GL=osmesa`` (CPU, Debian's
    ``libosmesa6``) set before mujoco is imported.

    ## Version history
    * v1: the version of the benchmark ids (``nm_gym.benchmarks``). The default task's
      motion is v0's to the last digit; what changed since v0 was first released is what
      non-default settings do: ``inverse_kinematics`` ("exact", the default, is v0's loop),
      ``dls_damping``, ``dls_threshold_m3`` and ``max_nm_gain``; strict checks of every
      setting with physical bounds (an unstable ``kp``, a radius beyond the arm's reach, a
      cap past 1e4 N m are refused at once); inner steps checked between samples
      (``singular``); ``max_tracking_error_m`` and the ``tracking_error_limit`` flag;
      perturbed starts checked and redrawn; the per-step ``cost`` (``cost_torque``,
      ``cost_speed``) and ``limit_mode``; ``path_shape``, ``ellipse_ratio``,
      ``singular_distance_m`` and ``start_phase_rad``; ``wrist_axis_distance_m`` and
      ``min_wrist_axis_distance_m`` in ``info``; ``score_ceiling_m`` and the last step's
      ``info["score"]``; :meth:`configure` (new settings on the same physics); ``dynamics``
      (the physics modes: velocity servos or computed-torque control simulated by MuJoCo),
      ``physics_dt``, ``servo_bandwidth_hz``, ``torque_pd_frequency_hz``, ``model_error`` and
      ``model_error_seed``, ``torque_measure`` (the default, ``"kinematic"``, is the motion above to the last
      digit; the model gained actuators and sensors, which the kinematic mode does not use);
      ``plane_tilt_rad`` (the path plane rotated about x_a; 0, the default, is the study's plane bit for bit).
    * v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        *,
        radius: float = _D.radius,
        path_shape: str = _D.path_shape,
        ellipse_ratio: float = _D.ellipse_ratio,
        singular_distance_m: float | None = _D.singular_distance_m,
        start_phase_rad: float = _D.start_phase_rad,
        plane_tilt_rad: float = _D.plane_tilt_rad,
        duration: float = _D.duration,
        ramp_time: float = _D.ramp_time,
        ramp: bool = _D.ramp,
        kp: float = _D.kp,
        initial_qpos_deg: ArrayLike = _D.initial_qpos_deg,
        initial_qpos_noise_deg: float = _D.initial_qpos_noise_deg,
        control_dt: float = _D.control_dt,
        n_substeps: int = _D.n_substeps,
        max_path_rate: float = _D.max_path_rate,
        signed_rate: bool = _D.signed_rate,
        inverse_kinematics: str = _D.inverse_kinematics,
        dls_damping: float = _D.dls_damping,
        dls_threshold_m3: float | None = _D.dls_threshold_m3,
        max_nm_gain: float = _D.max_nm_gain,
        gravity: bool = _D.gravity,
        viscous_friction: bool = _D.viscous_friction,
        armature: bool = _D.armature,
        w_distance: float = _D.w_distance,
        w_torque: float = _D.w_torque,
        w_work: float = _D.w_work,
        w_speed: float = _D.w_speed,
        violation_penalty: float = _D.violation_penalty,
        joint_speed_limits: ArrayLike | str | None = _D.joint_speed_limits,
        joint_torque_limits: ArrayLike | str | None = _D.joint_torque_limits,
        position_limits: bool = _D.position_limits,
        singular_joint_speed: float = _D.singular_joint_speed,
        max_tracking_error_m: float | None = _D.max_tracking_error_m,
        limit_mode: str = _D.limit_mode,
        score_ceiling_m: float | None = _D.score_ceiling_m,
        render_mode: str | None = _D.render_mode,
        width: int = _D.width,
        height: int = _D.height,
        dynamics: str = _D.dynamics,
        physics_dt: float | None = _D.physics_dt,
        servo_bandwidth_hz: float = _D.servo_bandwidth_hz,
        torque_pd_frequency_hz: float = _D.torque_pd_frequency_hz,
        model_error: float = _D.model_error,
        model_error_seed: int = _D.model_error_seed,
        torque_measure: str = _D.torque_measure,
    ) -> None:
        kwargs = {k: v for k, v in locals().items() if k in _PARAM_NAMES}
        self._init_from_params(EnvParams(**kwargs))

    @classmethod
    def from_params(cls, params: EnvParams) -> PA10CircleTrackingEnv:
        """An env with these settings (``EnvParams`` is validated on construction)."""
        if not isinstance(params, EnvParams):
            raise NmGymError(f"params must be an EnvParams, got {params!r}")
        env = cls.__new__(cls)
        env._init_from_params(params)
        return env

    def _init_from_params(self, params: EnvParams) -> None:
        # The physics modes' env model keeps gravity: its data then gives the gravity term at the
        # simulated pose (nm_gym.physics); nothing else there reads it (the reference's kinematics
        # compute no dynamics, rendering draws).
        gravity = params.gravity or params.dynamics != "kinematic"
        self.model = _compiled_model(gravity, params.viscous_friction, params.armature)
        self.kin = PA10Kinematics(self.model)
        # The physics modes: the simulated arm (built once, reused by every task) and the
        # reference tracker's own kinematics (it keeps its pose between steps; self.kin then
        # holds the simulated arm's).
        self._physics: PhysicsTracker | None = None
        if params.dynamics != "kinematic":
            self._reference_kin = ReferenceKinematics(self.model)
            self._physics = make_physics_tracker(self.kin, params)
        self.joint_range_rad = np.array([self.model.joint(n).range for n in ACTIVE_JOINT_NAMES])
        # Plain-float copies of the joint range for the per-step position check.
        self._joint_lows, self._joint_highs = (list(c) for c in zip(*self.joint_range_rad.tolist()))
        self._renderer: mujoco.Renderer | None = None
        self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.configure(params)

    def configure(self, params: EnvParams) -> None:
        """Give the env new settings on its existing physics (dm_control's ``initialize_episode``).

        The path, the start, the timing, the limits, the reward and the spaces follow
        ``params``; the MuJoCo model stays (so ``params`` must keep the model's
        ``gravity``, ``viscous_friction`` and ``armature``). The task family resets to a
        new task this way, without building another env (memory stays flat). The
        episode ends: call :meth:`reset` next.

        Raises:
            NmGymError: ``params`` is not an ``EnvParams``, changes the model's flags, or
                describes a path or start the arm cannot follow (the constructor's checks).
                A refused ``params`` leaves the env as it was (its settings, its episode and
                the kinematics' pose).
        """
        if not isinstance(params, EnvParams):
            raise NmGymError(f"params must be an EnvParams, got {params!r}")
        current: EnvParams | None = getattr(self, "params", None)
        if current is not None:
            changed = [f for f in _MODEL_FIELDS if getattr(params, f) != getattr(current, f)]
            if changed:
                raise NmGymError(f"configure() keeps the model; {changed} differ from this env's (build a new env instead)")
        # The attributes configure rebinds, and the data its checks move (the arm's pose: in a
        # physics mode the simulated arm's state), copied in place so that the views into it stay.
        kin = self.kin
        saved: mujoco.MjData | None = getattr(self, "_configure_backup", None)
        if saved is None:  # one buffer per env (allocating an MjData takes ~0.7 ms, a copy ~10 us)
            saved = self._configure_backup = mujoco.MjData(self.model)
        mujoco.mj_copyData(saved, self.model, kin.data)
        before = dict(self.__dict__)
        try:
            self._configure(params)
        except BaseException:
            self.__dict__.clear()
            self.__dict__.update(before)
            mujoco.mj_copyData(kin.data, self.model, saved)
            raise

    def _configure(self, params: EnvParams) -> None:
        """:meth:`configure`'s work once the model is known to stay (it rebinds attributes and moves ``kin``)."""
        self._done = True
        self.params: EnvParams = params
        p = params
        self.render_mode = p.render_mode  # Gymnasium's attribute (the wrappers read it)
        self._limits_terminate = p.limit_mode == "terminate"
        # Action +1 is max_path_rate (rad/s), or max_nm_gain ((rad/s)/m^3) in the adjugate mode.
        self._command_scale, self._max_steps = p.command_scale, p.max_steps
        self._rate_map = rate_map(self._command_scale, p.signed_rate)
        self._q0_nominal = np.deg2rad(np.array(p.initial_qpos_deg)[[JOINT_NAMES.index(n) for n in ACTIVE_JOINT_NAMES]])
        geometry = _geometry_cache.get(_geometry_key(p))
        if geometry is None:
            geometry = self._checked_geometry()
            _geometry_cache[_geometry_key(p)] = geometry
            if len(_geometry_cache) > _MAX_CACHED_GEOMETRIES:
                _geometry_cache.popitem(last=False)
        else:
            _geometry_cache.move_to_end(_geometry_key(p))
        self.path, self._q_start_nominal, self._det_sign0 = geometry

        # (smallest, per joint) plain-float copies of the limits for the per-step checks.
        speed, torque = p.joint_speed_limits_rad_s, p.joint_torque_limits_nm
        self._speed_limits = None if speed is None else (float(speed.min()), speed.tolist())
        self._torque_limits = None if torque is None else (float(torque.min()), torque.tolist())

        high = np.array([b for _, _, b in OBSERVATION_FIELDS], dtype=np.float64)
        # Bounds that hold by construction: rates never pass the singular bound and no step
        # moves the joints farther than singular_joint_speed * control_dt (a step that would
        # is cut at its last good sample), nor laps what max_path_rate allows.
        step_rad = p.singular_joint_speed * p.control_dt
        high[: OBS_INDEX["q_W2"] + 1] = max(3.0 * math.pi, float(np.abs(self.joint_range_rad).max()) + step_rad)
        high[OBS_INDEX["qdot_S1"] : OBS_INDEX["qdot_W2"] + 1] = max(100.0, p.singular_joint_speed)
        high[OBS_INDEX["peak_joint_speed"]] = max(1e3, p.singular_joint_speed)
        high[OBS_INDEX["laps"]] = max(1e3, p.path_rate_bound_rad_s * p.duration / (2.0 * math.pi) + 1.0)
        self._obs_high = high.astype(np.float32)
        self._unbounded_obs = [OBS_INDEX[k] for k in ("peak_joint_torque", "tracking_error", "work")]
        # Their bounds as plain floats (exact copies of the float32 bounds), for _get_obs.
        self._unbounded_high = tuple(float(self._obs_high[i]) for i in self._unbounded_obs)
        self.observation_space = spaces.Box(-self._obs_high, self._obs_high, dtype=np.float32)

        self.tracker = self._make_tracker(self.path)
        self._step = 0
        self._command = 0.0

    def _checked_geometry(self) -> tuple[EllipsePath, NDArray[np.float64], float]:
        """The nominal path, start pose and det J's sign there, after the constructor's checks.

        Rejects a path the arm cannot follow (out of reach, through a singularity other than
        P itself, or past a joint limit) and a singular start: the start pose, then one lap
        of IK continuation from it on its branch.
        """
        q_deg = list(self.params.initial_qpos_deg)
        bad = (self._q0_nominal < self.joint_range_rad[:, 0]) | (self._q0_nominal > self.joint_range_rad[:, 1])
        if np.any(bad):
            raise NmGymError(f"initial_qpos_deg {q_deg} is outside the joint limits of {[ACTIVE_JOINT_NAMES[i] for i in np.flatnonzero(bad)]}")
        try:
            path = self._make_path(self._q0_nominal)
        except NmGymError as exc:  # the wrist centre on the S1 axis
            raise NmGymError(f"initial_qpos_deg {q_deg} gives no path: {exc}") from exc
        q_start = self._start_pose(self._q0_nominal, path)
        self.kin.set_qpos(q_start)
        det_sign = math.copysign(1.0, float(np.linalg.det(self.kin.jacobian())))
        try:
            check_lap(
                self.kin, path, q_start, self.params.start_phase_rad, self.joint_range_rad, _NOMINAL_CHECK_STEP_RAD, coarse_step_rad=_COARSE_CHECK_STEP_RAD
            )
        except UnreachablePathError as exc:
            raise UnreachablePathError(f"the arm cannot follow the path ({self._path_arguments()}): {exc}") from exc
        q_start.setflags(write=False)  # shared through the geometry cache
        return path, q_start, det_sign

    @property
    def start_det_sign(self) -> float:
        """The sign of det J at the nominal start (+1.0 or -1.0): the branch the arm starts on.

        det J keeps it along a path that stays off P, so natural motion moves the tip forward
        with ``qdot* = start_det_sign b det J`` (:mod:`nm_gym.policies`). +1 at the study's pose.
        """
        return self._det_sign0

    @property
    def start_qpos_rad(self) -> NDArray[np.float64]:
        """The nominal start pose (6,), active joints S1 S2 E1 E2 W1 W2 (Radians), at ``q* = start_phase_rad``.

        What :func:`nm_gym.path.joint_path` needs with ``env.path`` to continue the joint
        path from the start (a perturbed start is in ``env.tracker.q_rad`` after ``reset``).
        """
        return self._q_start_nominal.copy()

    # -- helpers ------------------------------------------------------------------------------
    def _make_tracker(self, path: EllipsePath) -> PathTracker | PhysicsTracker:
        p = self.params
        if self._physics is not None:  # a physics mode: the tracking loop is the reference the simulated arm follows
            return self._physics.follow(make_reference(self._reference_kin, path, p), path, p)
        return make_tracker(
            self.kin,
            path,
            p.kp,
            p.singular_joint_speed,
            inverse_kinematics=p.inverse_kinematics,
            dls_damping=p.dls_damping,
            dls_threshold_m3=p.dls_threshold_m3,
        )

    def _path_arguments(self) -> str:
        """The arguments that set the path and its start, for error messages."""
        p = self.params
        names = ("path_shape", "radius", "ellipse_ratio", "singular_distance_m", "start_phase_rad", "plane_tilt_rad", "initial_qpos_deg")
        return ", ".join(f"{n}={getattr(p, n)!r}" for n in names)

    def _make_path(self, q_ref: NDArray[np.float64]) -> EllipsePath:
        """The path of a reference pose (active joints, Radians): its frame, P, and the shift to ``singular_distance_m``."""
        p = self.params
        return make_path(self.kin, q_ref, p.path_shape, p.radius, p.ellipse_ratio, p.singular_distance_m, p.plane_tilt_rad)

    def _start_pose(self, q_ref: NDArray[np.float64], path: EllipsePath) -> NDArray[np.float64]:
        """The start pose (active joints, Radians): ``q_ref`` itself for the study's path and
        start, else IK from ``q_ref`` along the straight tip move to ``x_d(start_phase_rad)``
        (on ``q_ref``'s branch, :func:`nm_gym.path.move_tip`). Checked: inside the joint limits
        and ``abs(det J) >= MIN_START_ABS_DET_J_M3``.

        Raises:
            NmGymError: the start is out of reach, singular or outside the joint limits.
        """
        q = q_ref
        p = self.params
        if p.singular_distance_m is not None or p.start_phase_rad != 0.0:
            target = path.position(p.start_phase_rad)
            try:
                q = move_tip(
                    self.kin, q_ref, target, path.rot_base_tip, path.singular_point_m, max_step_m=_START_MOVE_STEP_M, predict=True
                )
            except UnreachablePathError as exc:
                raise UnreachablePathError(f"no start pose at x_d(start_phase_rad) ({self._path_arguments()}): {exc}") from exc
            bad = (q < self.joint_range_rad[:, 0]) | (q > self.joint_range_rad[:, 1])
            if np.any(bad):
                raise NmGymError(
                    f"the start pose {np.round(np.rad2deg(q), 3).tolist()} deg is outside the joint limits of "
                    f"{[ACTIVE_JOINT_NAMES[i] for i in np.flatnonzero(bad)]} ({self._path_arguments()})"
                )
        self.kin.set_qpos(q)
        det = float(np.linalg.det(self.kin.jacobian()))
        if not abs(det) >= MIN_START_ABS_DET_J_M3:
            raise NmGymError(
                f"the start is singular: abs(det J) = {abs(det):.3e} m^3 < {MIN_START_ABS_DET_J_M3} m^3 "
                f"({self._path_arguments()}); start elsewhere on the path"
            )
        return q

    def _draw_start(self) -> tuple[NDArray[np.float64], EllipsePath]:
        """A start pose (active joints, Radians) and its path from a perturbed initial pose,
        checked as the constructor checks the nominal one: inside the joint limits, the start
        pose found and non-singular, det J of the nominal start's sign, and one lap of the
        path reachable on its branch. Redraws up to :data:`MAX_START_DRAWS` times from
        ``self.np_random``.

        Raises:
            NmGymError: no draw passed.
        """
        noise = math.radians(self.params.initial_qpos_noise_deg)
        lo, hi = self.joint_range_rad[:, 0], self.joint_range_rad[:, 1]
        reasons: list[str] = []
        for _ in range(MAX_START_DRAWS):
            q_ref = self._q0_nominal + self.np_random.uniform(-noise, noise, size=self._q0_nominal.shape)
            if np.any(q_ref < lo) or np.any(q_ref > hi):
                reasons.append("outside the joint limits")
                continue
            try:
                path = self._make_path(q_ref)
                q0 = self._start_pose(q_ref, path)
            except NmGymError as exc:  # the wrist on the S1 axis, a singular or unreachable start
                reasons.append(str(exc).split(":")[0])
                continue
            self.kin.set_qpos(q0)
            if np.linalg.det(self.kin.jacobian()) * self._det_sign0 <= 0.0:
                reasons.append("det J of the other sign")
                continue
            try:
                check_lap(self.kin, path, q0, self.params.start_phase_rad, self.joint_range_rad, _START_CHECK_STEP_RAD)
            except NmGymError as exc:  # UnreachablePathError
                reasons.append(str(exc).split(":")[0])
                continue
            return q0, path
        raise NmGymError(
            f"initial_qpos_noise_deg={self.params.initial_qpos_noise_deg!r}: no valid start in {MAX_START_DRAWS} draws "
            f"({'; '.join(sorted(set(reasons)))}); use less noise"
        )

    def _ramp(self, t: float) -> tuple[float, float]:
        p = self.params
        return quintic_ramp(t, p.duration, p.ramp_time) if p.ramp else (1.0, 0.0)

    def _get_obs(self, q: list[float] | None = None) -> NDArray[np.float32]:
        """The observation at the tracker's latest sample; ``q`` is ``tracker.q_rad.tolist()`` where the caller has it."""
        tr, p = self.tracker, self.params
        m = tr.metrics
        t, s = tr.time_s, tr.q_star_rad
        peak_torque, error_mm, work = m.peak_joint_torque_nm, tr.tracking_error_m * _MM_PER_M, m.work_j
        tail = [
            math.cos(s),
            math.sin(s),
            (s - p.start_phase_rad) / (2.0 * math.pi),
            tr.det_j / DET_J_SCALE_M3,
            max(p.duration - t, 0.0) / p.duration,
            self._ramp(t)[0],
            self._command / self._command_scale,
            m.peak_joint_speed_rad_s,
            peak_torque,
            error_mm,
            work,
        ]
        # fromiter: the same float32 values as np.array(list, dtype=np.float32), cheaper.
        obs = np.fromiter((tr.q_rad.tolist() if q is None else q) + tr.qdot_rad_s.tolist() + tail, np.float32)
        # The Box bounds hold every field by construction (see __init__) except these three
        # running quantities, which only a diverging run could push past them. Checked on the
        # float64 values first (cheaper than indexing the array; a value within a float32
        # bound stays within it when rounded to float32), clipped in float32 only if needed.
        hi_torque, hi_error, hi_work = self._unbounded_high
        if not (abs(peak_torque) <= hi_torque and abs(error_mm) <= hi_error and abs(work) <= hi_work):
            for i in self._unbounded_obs:
                if not abs(obs[i]) <= self._obs_high[i]:
                    obs[i] = np.clip(np.nan_to_num(obs[i]), -self._obs_high[i], self._obs_high[i])
        return obs

    def _metrics_info(self) -> dict[str, Any]:
        tr = self.tracker
        m = tr.metrics
        return {
            "time_s": tr.time_s,
            "q_star_rad": tr.q_star_rad,
            "path_rate_rad_s": tr.q_star_dot_rad_s,
            "path_speed_m_s": self.path.speed_m_per_rad(tr.q_star_rad) * tr.q_star_dot_rad_s,
            "command_rad_s": self._command,
            "det_j": tr.det_j,
            "tip_position_m": np.array(tr.tip_position_m),
            "joint_speed_rad_s": tr.qdot_rad_s,
            "joint_torque_nm": tr.tau_nm,
            "distance_m": self.path.distance_between_m(self.params.start_phase_rad, tr.q_star_rad),
            "peak_joint_speed_rad_s": m.peak_joint_speed_rad_s,
            "peak_joint_speed_joint": ACTIVE_JOINT_NAMES[m.peak_joint_speed_joint],
            "peak_joint_torque_nm": m.peak_joint_torque_nm,
            "peak_joint_torque_joint": ACTIVE_JOINT_NAMES[m.peak_joint_torque_joint],
            "work_j": m.work_j,
            "max_tracking_error_m": m.max_tracking_error_m,
            "min_abs_det_j": m.min_abs_det_j,
            "wrist_axis_distance_m": tr.wrist_axis_distance_m,
            "min_wrist_axis_distance_m": m.min_wrist_axis_distance_m,
        }

    def action_to_rate(self, action: ArrayLike) -> float:
        """Commanded path rate (rad/s) for an action, after clipping to [-1, 1].

        Raises:
            NmGymError: ``action`` is not one real number (strings, NaN, several values).
        """
        if type(action) is np.ndarray and action.shape == (1,) and action.dtype.kind == "f":
            x = float(action[0])  # the common case, kept cheap
        else:
            x = _action_number(action)
        if math.isnan(x):
            raise NmGymError(f"action is NaN: {action!r}")
        scale, offset = self._rate_map
        return offset + scale * min(max(x, -1.0), 1.0)

    def rate_to_action(self, rate_rad_s: float) -> NDArray[np.float32]:
        """Inverse of :meth:`action_to_rate` (clipped), for scripted policies."""
        return rates_to_actions([rate_rad_s], self.params.command_scale, self.params.signed_rate).astype(np.float32)

    # -- Gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        q0 = self._q_start_nominal
        if self.params.initial_qpos_noise_deg > 0.0:
            q0, self.path = self._draw_start()
            self.tracker = self._make_tracker(self.path)
        self.tracker.reset(q0, self.params.start_phase_rad)
        self._step = 0
        self._command = 0.0
        self._done = False
        info = self._metrics_info()
        info.update({flag: False for flag in LIMIT_FLAGS})
        info.update(cost=0.0, cost_torque=0.0, cost_speed=0.0)
        if self._physics is not None:
            info.update(self._physics.info(unstable=False))
        return self._get_obs(), info

    def step(self, action: ArrayLike) -> tuple[NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        if self._done:
            raise NmGymError("step() called on a finished episode; call reset() first")
        command = self.action_to_rate(action)
        tr = self.tracker
        m = tr.metrics
        before = (tr.q_star_rad, m.peak_joint_torque_nm, m.work_j, m.peak_joint_speed_rad_s)
        p = self.params
        t0, c0, dt = tr.time_s, self._command, p.control_dt
        dc = (command - c0) / dt
        duration, ramp_time, ramp = p.duration, p.ramp_time, p.ramp

        def rate(t: float) -> tuple[float, float]:
            c = c0 + dc * (t - t0)
            if not ramp:
                return c, dc
            rho, rho_dot = quintic_ramp(t, duration, ramp_time)
            return rho * c, rho_dot * c + rho * dc

        singular = unstable = False
        tr.start_interval()
        try:
            tr.advance(rate, dt, p.n_substeps)
        except SingularityError:
            singular = True
        except PhysicsUnstableError:  # the physics modes only
            unstable = True
        self._command = command
        self._step += 1

        speed_limit = self._exceeds(m.peak_joint_speed_rad_s, m.joint_peak_speeds_rad_s, self._speed_limits)
        torque_limit = self._exceeds(m.peak_joint_torque_nm, m.joint_peak_torques_nm, self._torque_limits)
        q = tr.q_rad.tolist()
        position_limit = p.position_limits and self._outside_range(q)
        error_limit = p.max_tracking_error_m is not None and m.max_tracking_error_m > p.max_tracking_error_m
        violated = singular or position_limit or error_limit or unstable
        if self._limits_terminate:
            violated = violated or speed_limit or torque_limit
        terminated = violated or self._step >= self._max_steps
        self._done = terminated

        reward, info = self._get_rew(before, violated)
        info.update(self._metrics_info())
        info["singular"] = singular
        info["joint_speed_limit"] = speed_limit
        info["joint_torque_limit"] = torque_limit
        info["joint_position_limit"] = position_limit
        info["tracking_error_limit"] = error_limit
        cost_speed = self._interval_excess(m.peak_joint_speed_rad_s, m.interval_peak_speeds_rad_s, self._speed_limits)
        cost_torque = self._interval_excess(m.peak_joint_torque_nm, m.interval_peak_torques_nm, self._torque_limits)
        info["cost"] = cost_torque + cost_speed
        info["cost_torque"] = cost_torque
        info["cost_speed"] = cost_speed
        if terminated and p.score_ceiling_m is not None:
            kept = not (singular or speed_limit or torque_limit or position_limit or error_limit or unstable)
            info["score"] = normalized_score(info["distance_m"], p.score_ceiling_m, kept)
        if self._physics is not None:
            info.update(self._physics.info(unstable))
        return self._get_obs(q), reward, terminated, False, info

    @staticmethod
    def _interval_excess(running_peak: float, peaks: list[float], limits: tuple[float, list[float]] | None) -> float:
        """``max(0, max_i peak_i / limit_i - 1)``: by what fraction a step's peak passed its cap (1).

        ``running_peak`` (the episode's, over joints) bounds every step's: below the smallest
        limit nothing is over its cap.
        """
        if limits is None or running_peak <= limits[0]:
            return 0.0
        excess = max(map(truediv, peaks, limits[1])) - 1.0
        return excess if excess > 0.0 else 0.0

    @staticmethod
    def _exceeds(peak: float, joint_peaks: list[float], limits: tuple[float, list[float]] | None) -> bool:
        """Whether a per-joint running peak passed its limit; ``limits`` is (smallest, per joint)."""
        if limits is None or peak <= limits[0]:  # below every limit: no per-joint check
            return False
        return any(map(gt, joint_peaks, limits[1]))

    def _outside_range(self, q: list[float]) -> bool:
        # map over plain floats: cheaper than a Python loop (or numpy) at n = 6.
        return any(map(lt, q, self._joint_lows)) or any(map(gt, q, self._joint_highs))

    def _get_rew(self, before: tuple[float, float, float, float], violated: bool) -> tuple[float, dict[str, float]]:
        """Reward and its terms for one step, from increments of the episode quantities."""
        tr, p = self.tracker, self.params
        m = tr.metrics
        s0, peak_tau0, work0, peak_v0 = before
        distance_reward = p.w_distance * self.path.distance_between_m(s0, tr.q_star_rad)
        torque_cost = p.w_torque * (m.peak_joint_torque_nm - peak_tau0)
        work_cost = p.w_work * (m.work_j - work0)
        speed_cost = p.w_speed * (m.peak_joint_speed_rad_s - peak_v0)
        violation_cost = p.violation_penalty if violated else 0.0
        reward = distance_reward - torque_cost - work_cost - speed_cost - violation_cost
        return reward, {
            "reward_distance": distance_reward,
            "reward_torque": -torque_cost,
            "reward_work": -work_cost,
            "reward_speed": -speed_cost,
            "reward_violation": -violation_cost,
        }

    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array' to make()")
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, height=self.params.height, width=self.params.width)
            # Close the GL context when the env is collected or, at the latest, at interpreter
            # exit while ctypes still works (Renderer.__del__ at teardown raises there).
            self._renderer_finalizer = weakref.finalize(self, self._renderer.close)
        data = self.kin.data
        mujoco.mj_forward(self.model, data)
        self._renderer.update_scene(data, camera="overview")
        scene = self._renderer.scene
        points = self.path.sample(121)
        for a, b in pairwise(points):
            if scene.ngeom >= scene.maxgeom:
                break
            geom = scene.geoms[scene.ngeom]
            mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.zeros(9), np.array([1.0, 0.6, 0.1, 1.0], dtype=np.float32))
            mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.003, a, b)
            scene.ngeom += 1
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer_finalizer()  # closes the renderer once and detaches the finalizer
            self._renderer = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None  # holds a GL context; rebuilt on the next render()
        state.pop("_renderer_finalizer", None)
        return state


# One env per process that runs the constructor's path and start checks for check_geometry.
_checker: list[PA10CircleTrackingEnv] = []


def check_geometry(params: EnvParams) -> None:
    """Run the constructor's path and start checks of ``params`` without building an env.

    The checks (start pose, joint limits, a singular start, one lap of IK continuation)
    depend on the path and pose settings only; they run on one shared env of this process
    and their result is cached, so an env built later with the same settings skips them.

    Raises:
        NmGymError: the arm cannot follow the path or start as ``params`` set them.
    """
    if _geometry_key(params) in _geometry_cache:
        return
    if not _checker:
        _checker.append(PA10CircleTrackingEnv())
    env = _checker[0]
    env.configure(params.replace(**{name: getattr(env.params, name) for name in _MODEL_FIELDS}))


def _geometry(params: EnvParams) -> tuple[EllipsePath, NDArray[np.float64], float]:
    """The path, nominal start pose and det J's sign there of an env of ``params``, after :func:`check_geometry`'s checks (cached)."""
    check_geometry(params)  # leaves the geometry of params in the cache (found there, or put by configure)
    return _geometry_cache[_geometry_key(params)]


def geometry_path(params: EnvParams) -> EllipsePath:
    """The path an env of ``params`` follows (base frame)."""
    return _geometry(params)[0]


def start_det_sign(params: EnvParams) -> float:
    """The sign of det J at the nominal start of an env of ``params`` (+1.0 or -1.0)."""
    return float(_geometry(params)[2])
