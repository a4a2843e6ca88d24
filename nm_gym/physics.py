"""The PA-10 as its drives move it: MuJoCo integrates the arm under velocity servos or computed-torque control.

In the kinematic mode (:mod:`nm_gym.tracking`) the arm moves exactly as the tracking loop
integrates it and torques come afterwards from inverse dynamics: the study's simulation
(Table 1). The physics modes keep that loop as the **reference**: the same tracker
(:func:`nm_gym.ik.make_tracker`) integrates the resolved-rate loop of study Sec. 3 at the
env's control steps and gives the ideal joint motion ``q_ref(t)``, ``qdot_ref(t)`` (and
``q*(t)``, which advances with the commanded path rate). Between its samples the reference is
the cubic Hermite interpolant of ``q_ref`` and ``qdot_ref`` (its second derivative is
``qddot_ref``). MuJoCo then integrates the simulated arm, the **plant**
(:func:`plant_model`: gravity, the link-referred motor inertias as armature, viscous
friction 1 N m s/rad; the sourced numbers of :mod:`nm_gym.model`), ``mj_step`` every
``physics_dt`` seconds, under one of two drives:

* ``"velocity_servo"``, the study's real-robot runs (Figs. 4-6): the tracking loop's joint
  rates are the drives' velocity commands,

      u = qdot_ref(t) + kp (q_ref(t) - q),          tau = sat(kv (u - qdot)),

  a first-order velocity loop per joint (:func:`nm_gym.model.velocity_servo_gains`:
  ``kv = 2 pi f J_eff``) saturated at the drive's torque limit. The term ``kp (q_ref - q)``
  is the loop's own tip feedback ``J^-1 kp (x_d - x)`` in joint form: the tip leaves the
  reference only through the drives' lag ``dq = q_ref - q``, and ``J^-1 kp J dq = kp dq``
  to first order in ``dq``. MuJoCo evaluates ``-kv (kp q + qdot)`` at every step from the
  simulated state (the actuator's affine bias, :func:`nm_gym.model.set_velocity_servo`),
  and the whole interval runs in C (``mujoco.rollout``). In steady state under gravity the
  loop holds the arm at ``q_ref - g(q) / (kv kp)``: a static lag of ``g / (2 pi f J_eff kp)``.
* ``"computed_torque"``, the study's stated next step: the controller computes torques from
  a dynamic model of the arm (inverse dynamics, ``mj_inverse`` on its own copy of the
  plant's model), with PD feedback on the joint error,

      tau = sat(M^(q) (qddot_ref + Kd (qdot_ref - qdot) + Kp (q_ref - q)) + c^(q, qdot) + g^(q) + B^ qdot),

  ``Kp = w^2``, ``Kd = 2 w`` (critically damped, ``w = 2 pi torque_pd_frequency_hz``), held
  over each physics step. ``model_error`` gives the controller a perturbed model
  (:func:`perturbed_model`: each link's mass and inertia scaled by a factor drawn
  uniformly in ``[1 - model_error, 1 + model_error]``, seeded by ``model_error_seed``).

Integration (``physics_dt``; None: 10 ms for the servo, 1 ms for computed torque,
:attr:`nm_gym.params.EnvParams.physics_step_s`): MuJoCo's ``implicitfast`` takes the servo's
velocity term ``-kv qdot`` and the viscous friction at the step's end, so the velocity
loop is stable at any bandwidth and its position term at ``kp physics_dt < 2``; the
servo's command is held over each step at its value mid-step. CS-1's and NM-1's figures
at 10 ms are within 1 % of those at 1 ms (tests/test_physics.py). Computed torque's
torque is held over each step (a digital controller): its sampled error dynamics are
stable for ``w physics_dt < 2 (sqrt 2 - 1)``.

What is measured at every physics step (the samples): the simulated joint angles and
rates, and the torques the drives applied, exactly as MuJoCo's step applied them (for the
servo ``kv (ctrl - kp q_start - qdot_end)``, which the sample at the step's end holds; for
computed torque the torque held from the sample's time), saturated at the drive's limit
(``torque_saturated`` when a command passed it). Peaks and work (trapezoidal
``sum_i |tau_i qdot_i|``) are over these samples, each control step's starting with the
previous one's last. The tip's real tracking error (the simulated tip against
``x_d(q*)``), ``det J``, the wrist's distance to the S1 axis and their running extremes
are sampled at the control steps (as the kinematic mode samples them at its inner steps);
:meth:`PhysicsTracker.interval_samples` has every physics sample, the error included. The
torque "with gravity removed" is the study's measured quantity: the drive's torque minus
the model's gravity term at the simulated pose, :meth:`PhysicsTracker.gravity_torque_nm`.

The arm starts at rest where its drives hold it against gravity (:meth:`PhysicsTracker.reset`).
A MuJoCo warning (``mjWARN_BADQACC`` and its kin: the simulation is unstable), a
non-finite state or a joint rate above ``singular_joint_speed`` ends the step at its last
good sample with :class:`PhysicsUnstableError` (the env's ``physics_unstable``), never a NaN.

Where numba is installed (the ``fast`` extra) the exact reference's control step and the
servo's bookkeeping of its samples run compiled (:mod:`nm_gym._physics_kernels`: the same C
functions and the same floating-point operations), with the same numbers to the bit; without
numba the same code runs in Python and numpy.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from operator import gt, itemgetter, lt, mul, ne
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout
from numpy.typing import NDArray
from scipy.linalg.lapack import dgetrf, dgetrs

from nm_gym.errors import NmGymError
from nm_gym.ik import make_tracker
from nm_gym.kinematics import PA10Kinematics
from nm_gym.model import (
    ACTIVE_JOINT_NAMES,
    load_model,
    model_joint_names,
    set_velocity_servo,
    velocity_servo_gains,
)
from nm_gym.params import EnvParams
from nm_gym.path import EllipsePath
from nm_gym.tracking import PathTracker, RateFunction, SingularityError, TrackingMetrics

# MuJoCo's warnings that mean the simulation cannot be trusted (it resets its state after them).
_UNSTABLE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQVEL,
    mujoco.mjtWarning.mjWARN_BADQPOS,
)
# Their counts among all of MuJoCo's warning counters (data.warning.number).
_unstable_warning_counts = itemgetter(*(int(w) for w in _UNSTABLE_WARNINGS))
_FULL_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
# The sensors of pa10.xml that the physics modes read: the tip, then per joint its rate and its drive's torque.
TIP_SENSOR = "tip_pos"
# The start's static balance (PhysicsTracker.reset): Newton steps at most, and the step size (Radians) that ends them.
_SETTLE_ITERATIONS = 50
_SETTLE_TOLERANCE_RAD = 1e-13
# What the physics modes add to every info of the env (its docstring's Physics modes table).
PHYSICS_INFO_KEYS: tuple[str, ...] = (
    "physics_unstable",
    "torque_saturated",
    "saturated_time_s",
    "gravity_torque_nm",
    "joint_torque_gravity_removed_nm",
    "tracking_error_m",
    "reference_q_rad",
)


class PhysicsUnstableError(RuntimeError):
    """MuJoCo flagged the simulation unstable, or its state left the finite or the singular bound."""


class ReferenceKinematics(PA10Kinematics):
    """Kinematics of a physics mode's reference tracker: Jacobians as usual, no inverse dynamics.

    In the physics modes the torques are the simulated drives' (the reference's own
    inverse-dynamics torques are never read), so :meth:`inverse_dynamics_at_state`
    returns zeros instead of running ``mj_rne``.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        super().__init__(model)
        self._no_torque = np.zeros(self.n)
        self._no_torque.setflags(write=False)

    def inverse_dynamics_at_state(
        self, qdot_rad_s: NDArray[np.float64], qddot_rad_s2: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        return self._no_torque


class ReferenceTracker(PathTracker):
    """The exact tracking loop as a physics mode's reference: :class:`~nm_gym.tracking.PathTracker`'s integration
    unchanged, its samples without the torques, errors and metrics that the physics modes do not read.

    Its joint motion (``q_rad``, ``qdot_rad_s``, ``qddot_rad_s2``, ``q_star_*``, ``det_j``) is the
    kinematic mode's to the bit (tests/test_physics.py); what it no longer keeps is the
    metrics, ``tau_nm``, ``tracking_error_m`` and the wrist distance. Where numba is installed
    (the ``fast`` extra) a control step of the 6R along an :class:`~nm_gym.path.EllipsePath` is
    one compiled call (:func:`nm_gym._physics_kernels.reference_step`) with the same numbers.
    """

    def __init__(
        self,
        kin: PA10Kinematics,
        path: EllipsePath,
        kp_1_s: float,
        singular_joint_speed_rad_s: float,
        *,
        check_det_sign: bool = True,
    ) -> None:
        super().__init__(kin, path, kp_1_s, singular_joint_speed_rad_s, check_det_sign=check_det_sign)
        self._compiled = _CompiledReference.of(self)

    def advance(self, rate: RateFunction, duration_s: float, n_substeps: int) -> None:
        compiled = self._compiled
        if compiled is None or not compiled.advance(self, rate, duration_s, n_substeps):
            super().advance(rate, duration_s, n_substeps)  # also where a compiled step's checks did not pass clearly

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_compiled"]  # C addresses of this process: rebuilt on unpickling
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._compiled = _CompiledReference.of(self)

    def _sample(
        self,
        time_s: float,
        q: NDArray[np.float64],
        qdot: NDArray[np.float64],
        q_star: float,
        q_star_dot: float,
        q_star_ddot: float,
        det_j: float | None = None,
        qdot_l: list[float] | None = None,
    ) -> None:
        if qdot_l is None:
            qdot_l = qdot.tolist()
        peak = max(map(abs, qdot_l))
        if not peak <= self.singular_speed:  # also catches NaN
            raise SingularityError(
                f"path rate {q_star_dot:.6g} rad/s needs a joint speed of {peak:.6g} rad/s near "
                f"det J = {self._det_from_lu():.3e} m^3 (bound {self.singular_speed} rad/s)"
            )
        qddot = self._accel(qdot, q_star, q_star_dot, q_star_ddot)
        if det_j is None:
            det_j = self._det_from_lu()
        self.time_s, self.q_rad, self.qdot_rad_s, self.qddot_rad_s2 = time_s, q, qdot, qddot
        self.q_star_rad, self.q_star_dot_rad_s, self.q_star_ddot_rad_s2 = q_star, q_star_dot, q_star_ddot
        self.det_j = det_j

    def _boundary_sample(self, q_star_ddot: float) -> NDArray[np.float64]:
        # PathTracker._boundary_sample's qddot after the step of qddot*, without its torques.
        jump = q_star_ddot - self.q_star_ddot_rad_s2
        if jump == 0.0:
            return self.qddot_rad_s2
        dx, dy, dz = self._acceleration(self.q_star_rad, 0.0, jump)
        dq, _ = dgetrs(self._lu, self._piv, (dx, dy, dz, 0.0, 0.0, 0.0))
        return self.qddot_rad_s2 + dq


class _CompiledReference:
    """A :class:`ReferenceTracker`'s compiled control step: the C functions' addresses, its constants and scratch."""

    def __init__(self, kernels: Any, fn: NDArray[np.intp], tracker: ReferenceTracker, path: EllipsePath) -> None:
        kin = tracker.kin
        self.step, self.fn = kernels.reference_step, fn
        self.model_address, self.data_address = kin.model._address, kin.data._address
        self.path_terms = np.array(path.reference_terms_m)  # (3, 3): centre, a x_a, b y_a
        self.rd = np.array(tracker._rd)
        self.err, self.desired, self.ints, self.out = np.zeros(6), np.zeros(6), np.zeros(4, dtype=np.int32), np.zeros(4)
        self.rates = np.zeros(5)

    @classmethod
    def of(cls, tracker: ReferenceTracker) -> _CompiledReference | None:
        """The compiled step of ``tracker`` where numba is installed and it applies (the 6R, an EllipsePath's
        formulas, C functions that reproduce the Python path's numbers: :func:`nm_gym._physics_kernels.c_functions`), else None."""
        kin, path = tracker.kin, tracker.path
        if not tracker._fast or kin.n != 6 or not isinstance(path, EllipsePath):
            return None
        if type(path).reference_floats is not EllipsePath.reference_floats or (
            type(path).acceleration_floats is not EllipsePath.acceleration_floats
        ):
            return None  # the kernel has EllipsePath's formulas
        kernels = physics_kernels()
        fn = None if kernels is None else kernels.c_functions(kin.model, kin.site_id, kin.body_id)
        return None if fn is None else cls(kernels, fn, tracker, path)

    def advance(self, tr: ReferenceTracker, rate: RateFunction, duration_s: float, n_substeps: int) -> bool:
        """PathTracker.advance compiled; False (``tr`` unchanged) where a check did not pass clearly."""
        h = duration_s / n_substeps
        t0 = tr.time_s
        rates = self.rates
        if len(rates) != 1 + 4 * n_substeps:
            rates = self.rates = np.zeros(1 + 4 * n_substeps)
        # The rates at the times PathTracker.advance asks for, computed as it computes them.
        rates[0] = rate(t0)[1]
        for k in range(1, n_substeps + 1):
            t_end = t0 + k * h
            rates[4 * k - 3], rates[4 * k - 2] = rate(t_end - 0.5 * h)
            rates[4 * k - 1], rates[4 * k] = rate(t_end)
        kin = tr.kin
        q, qdot, qddot, lu_t, piv = np.empty(6), np.empty(6), np.empty(6), np.empty((6, 6)), np.empty(6, dtype=np.int32)
        status = self.step(
            self.fn, self.model_address, self.data_address, kin._qpos, kin._qvel, kin._xpos, kin._xmat, kin._jac,
            kin._jdot_full, kin.site_id, kin.body_id, self.path_terms, self.rd, tr.kp, tr.singular_speed, tr.check_det_sign,
            rates, h, tr.q_rad, tr.qdot_rad_s, tr.qddot_rad_s2, tr.q_star_rad, tr.q_star_dot_rad_s, tr.q_star_ddot_rad_s2,
            tr.det_j, tr._lu.T, tr._piv, lu_t, piv, q, qdot, qddot, self.err, self.desired, self.ints, self.out,
        )  # fmt: skip
        if status:
            return False
        q_star, q_star_dot, q_star_ddot, det_j = self.out.tolist()
        tr.time_s, tr.q_rad, tr.qdot_rad_s, tr.qddot_rad_s2 = t0 + n_substeps * h, q, qdot, qddot
        tr.q_star_rad, tr.q_star_dot_rad_s, tr.q_star_ddot_rad_s2, tr.det_j = q_star, q_star_dot, q_star_ddot, det_j
        tr._lu, tr._piv = lu_t.T, piv  # as SciPy's dgesv returns them: column-major, 0-based
        tr._desired = tuple(self.desired.tolist())
        return True


def make_reference(kin: PA10Kinematics, path: EllipsePath, params: EnvParams) -> PathTracker:
    """The tracking loop of ``params`` as a physics mode's reference, on its own kinematics.

    The exact loop is a :class:`ReferenceTracker`; the DLS and adjugate loops are
    :func:`nm_gym.ik.make_tracker`'s (give them :class:`ReferenceKinematics`: no torques).
    """
    if params.inverse_kinematics == "exact":
        return ReferenceTracker(kin, path, params.kp, params.singular_joint_speed)
    return make_tracker(
        kin,
        path,
        params.kp,
        params.singular_joint_speed,
        inverse_kinematics=params.inverse_kinematics,
        dls_damping=params.dls_damping,
        dls_threshold_m3=params.dls_threshold_m3,
    )


# -- the plant and the controller's model ---------------------------------------------------------
def plant_model(params: EnvParams) -> mujoco.MjModel:
    """The simulated arm of a physics mode: the 6R with gravity, armature and viscous friction, stepping at ``physics_dt``.

    The drives are torque motors (``"computed_torque"``) or velocity servos of bandwidth
    ``servo_bandwidth_hz`` with the tracking loop's ``kp`` as position correction
    (``"velocity_servo"``). The constraint stage is off: the arm has no contacts and no
    friction loss, and the env ends an episode at a joint limit rather than let MuJoCo
    push back (a step costs about 10 % less).

    Raises:
        NmGymError: ``params.dynamics`` is ``"kinematic"``.
    """
    if params.dynamics == "kinematic":
        raise NmGymError('the kinematic mode has no plant; dynamics must be "velocity_servo" or "computed_torque"')
    model = load_model(armature=True, viscous_friction=True, gravity=True)
    model.opt.timestep = params.physics_step_s
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT | mujoco.mjtDisableBit.mjDSBL_CONTACT
    if params.dynamics == "velocity_servo":
        set_velocity_servo(model, velocity_servo_gains(model, params.servo_bandwidth_hz), params.kp)
    return model


def saturated_drives_keep_implicit_damping(model: mujoco.MjModel) -> bool:
    """Whether this MuJoCo's implicit step keeps a velocity servo's ``-kv`` term when its force saturates.

    MuJoCo 3.3 does (the applied torque is then the saturated force less ``kv h qacc``); MuJoCo
    4 drops it (the drive applies its limit exactly). One saturated step of ``model`` (a
    velocity servo, :func:`nm_gym.model.set_velocity_servo`) from the ``home`` pose tells
    which: the torque that moved the arm (inverse dynamics of the step) is compared with both.
    """
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.qvel[:] = 0.3
    data.ctrl[:] = 1e6  # far past every drive's limit
    mujoco.mj_forward(model, data)
    saturated = data.actuator_force.copy()
    qpos, qvel = data.qpos.copy(), data.qvel.copy()
    mujoco.mj_step(model, data)
    change = data.qvel - qvel
    check = mujoco.MjData(model)
    check.qpos[:], check.qvel[:], check.qacc[:] = qpos, qvel, change / model.opt.timestep
    mujoco.mj_inverse(model, check)
    applied = check.qfrc_inverse + model.dof_damping * change  # damping taken at the step's end
    kept = saturated + model.actuator_biasprm[:, 2] * change  # bias[2] = -kv
    return bool(np.abs(applied - kept).max() < np.abs(applied - saturated).max())


def perturbed_model(model: mujoco.MjModel, model_error: float, seed: int) -> mujoco.MjModel:
    """A copy of ``model`` whose link masses and inertias are off by up to ``model_error`` (a fraction).

    Each body with mass gets two factors drawn uniformly in ``[1 - e, 1 + e]`` from
    ``numpy.random.default_rng(seed)``: one scales its mass, the other its principal
    inertias (a uniform scale keeps the tensor physical). Centres of mass, armature and
    friction stay (the drives' datasheet values). The same ``(model_error, seed)`` gives
    the same model; ``model_error = 0`` an exact copy.
    """
    out = copy.deepcopy(model)
    if model_error == 0.0:
        return out
    rng = np.random.default_rng(seed)
    mass_factor = rng.uniform(1.0 - model_error, 1.0 + model_error, size=out.nbody)
    inertia_factor = rng.uniform(1.0 - model_error, 1.0 + model_error, size=out.nbody)
    has_mass = out.body_mass > 0.0
    out.body_mass[has_mass] *= mass_factor[has_mass]
    out.body_inertia[has_mass] *= inertia_factor[has_mass, None]
    mujoco.mj_setConst(out, mujoco.MjData(out))  # what MuJoCo derives from the masses when it compiles
    return out


def mass_matrix(model: mujoco.MjModel, data: mujoco.MjData, q_rad: NDArray[np.float64]) -> NDArray[np.float64]:
    """The joint-space mass matrix ``M(q)`` (nv, nv) (kg m^2), armature included; overwrites ``data``."""
    data.qpos[:] = q_rad
    mujoco.mj_forward(model, data)
    out = np.zeros((model.nv, model.nv))
    for i, unit in enumerate(np.eye(model.nv)):
        mujoco.mj_mulM(model, data, out[i], unit)  # row i = column i (M is symmetric); MuJoCo 3's and 4's signature
    return out


def hermite_bases(
    x: NDArray[np.float64], interval_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Cubic Hermite bases (len(x), 4) at fractions ``x`` of an interval: position, rate, acceleration.

    For the interval's end values stacked as ``[p0; v0; p1; v1]`` (4, k) (``v`` the rates,
    per second), ``B @ values`` gives ``p``, ``dp/dt`` and ``d^2p/dt^2`` at ``t0 + x
    interval_s``.
    """
    x = np.asarray(x, dtype=np.float64)
    x2, x3 = x * x, x * x * x
    h = interval_s
    position = np.column_stack((2 * x3 - 3 * x2 + 1, h * (x3 - 2 * x2 + x), -2 * x3 + 3 * x2, h * (x3 - x2)))
    rate = np.column_stack(((6 * x2 - 6 * x) / h, 3 * x2 - 4 * x + 1, (-6 * x2 + 6 * x) / h, 3 * x2 - 2 * x))
    accel = np.column_stack(((12 * x - 6) / h**2, (6 * x - 4) / h, (-12 * x + 6) / h**2, (6 * x - 2) / h))
    return position, rate, accel


@dataclass(frozen=True)
class IntervalSamples:
    """One control step's physics samples at ``t_j = t0 + j physics_dt``, ``j = 0 .. N`` (``t0`` its start; sample 0
    is the previous step's last).

    Attributes:
        time_s: (N+1,) times (Seconds).
        q_rad, qdot_rad_s: (N+1, 6) simulated joint angles and rates, S1 S2 E1 E2 W1 W2.
        tau_nm: (N+1, 6) the torques the drives applied (saturated), N m: the servo's sample j the torque
            of the step that ended at ``t_j``, computed torque's the torque held from ``t_j``.
        q_ref_rad, qdot_ref_rad_s: (N+1, 6) the reference joint motion (the tracking loop's).
        q_star_rad: (N+1,) the path parameter.
        tracking_error_m: (N+1,) the tip's distance to ``x_d(q*)`` (Metres).
    """

    time_s: NDArray[np.float64]
    q_rad: NDArray[np.float64]
    qdot_rad_s: NDArray[np.float64]
    tau_nm: NDArray[np.float64]
    q_ref_rad: NDArray[np.float64]
    qdot_ref_rad_s: NDArray[np.float64]
    q_star_rad: NDArray[np.float64]
    tracking_error_m: NDArray[np.float64]


class PhysicsTracker:
    """The tracker of a physics mode: a reference tracker, and MuJoCo's simulated arm following it.

    It has the interface of :class:`nm_gym.tracking.PathTracker` that the env reads
    (:meth:`reset`, :meth:`start_interval`, :meth:`advance`, and the latest sample's
    ``time_s``, ``q_rad``, ``qdot_rad_s``, ``tau_nm``, ``q_star_rad``, ``q_star_dot_rad_s``,
    ``det_j``, ``tracking_error_m``, ``tip_position_m``, ``wrist_axis_distance_m``,
    ``metrics``), so the env's step is the same code in every mode; here they describe the
    simulated arm (``q_star`` is the reference's: the path advances with the commanded rate).

    The plant is built once (:func:`plant_model`); :meth:`follow` gives it a new reference
    tracker and path (a new task, a new start) without rebuilding it.

    Args:
        kin: kinematics of the env's model, set to the simulated pose after each step (det J,
            wrist distance, rendering).
        params: the env's settings (``dynamics`` one of the physics modes).
    """

    # The settings the plant is built from: a new task must keep them (the env's configure()).
    PLANT_FIELDS: tuple[str, ...] = (
        "dynamics",
        "physics_dt",
        "servo_bandwidth_hz",
        "torque_pd_frequency_hz",
        "model_error",
        "model_error_seed",
    )

    def __init__(self, kin: PA10Kinematics, params: EnvParams) -> None:
        if kin.model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY or np.any(kin.data.qvel):
            raise NmGymError("the physics tracker needs kinematics with gravity on and at rest (it reads the gravity term there)")
        if model_joint_names(kin.model) != ACTIVE_JOINT_NAMES:
            raise NmGymError(
                f"the physics modes simulate the 6R {ACTIVE_JOINT_NAMES}, got joints {model_joint_names(kin.model)}"
            )
        self.kin = kin
        self.params = params
        self.dynamics = params.dynamics
        self.model = plant_model(params)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.physics_dt_s = params.physics_step_s
        self.torque_limits_nm = m.actuator_forcerange[:, 1].copy()
        # The model's gravity term g(q) for the "gravity-removed" torque: its own data, at rest.
        self._gravity_data = mujoco.MjData(m)
        self._gravity_out = np.zeros(m.nv)
        # Sensor columns: tip (3), joint rates (6), drive torques (6), contiguous in pa10.xml's order.
        tip = int(m.sensor(TIP_SENSOR).adr[0])
        rates = int(m.sensor(f"{ACTIVE_JOINT_NAMES[0]}_vel").adr[0])
        torques = int(m.sensor(f"{ACTIVE_JOINT_NAMES[0]}_torque").adr[0])
        if (tip, rates, torques, m.nsensordata) != (0, 3, 3 + m.nv, 3 + 2 * m.nv):
            raise NmGymError(
                f"pa10.xml's sensors are not tip, joint rates, drive torques (addresses {tip}, {rates}, {torques})"
            )
        self._nstate = mujoco.mj_stateSize(m, _FULL_STATE)
        # FULLPHYSICS starts with time, qpos, qvel (the lowest bits of mjtState in MuJoCo 3 and 4).
        self._qpos_cols, self._qvel_cols = slice(1, 1 + m.nq), slice(1 + m.nq, 1 + m.nq + m.nv)
        self._state = np.zeros(self._nstate)
        self.metrics = TrackingMetrics()
        self.time_s = 0.0
        self.q_rad = np.zeros(m.nv)
        self.qdot_rad_s = np.zeros(m.nv)
        self.tau_nm = np.zeros(m.nv)
        self.q_star_rad = self.q_star_dot_rad_s = 0.0
        self.det_j = 0.0
        self.tracking_error_m = 0.0
        self.power_w = 0.0
        self.tip_position_m: tuple[float, ...] = (0.0, 0.0, 0.0)
        self.wrist_axis_distance_m = math.inf
        self._abs_speeds, self._abs_torques = [0.0] * m.nv, [0.0] * m.nv
        # The pivots of the latest det J's LU (_commit_end) and whether they swap an odd number of rows.
        self._det_piv, self._det_piv_odd = list(range(m.nv)), False
        # Physics-only episode figures (the env's info).
        self.torque_saturated = False  # in the latest step
        self.saturated_time_s = 0.0  # running
        self._saturated_samples = 0  # of the latest step, set by _simulate (the servo's by _saturate)
        self.reference: PathTracker | None = None
        self.path: EllipsePath | None = None
        self.n_steps = 0
        self._bind()
        self._init_drive()

    def _bind(self) -> None:
        # A live view of MuJoCo's warning counters, bound once: one tolist() of it reads them all, where
        # each data.warning[i].number costs a binding call.
        self._warning_numbers = self.data.warning.number
        self._bind_samples()

    def _bind_samples(self) -> None:
        """Views of the step's buffers that every step reads, bound once per buffer (a numpy view costs a call).

        Views do not survive pickling (each would unpickle as a copy of its own), so they are
        dropped by ``__getstate__`` and rebound here.
        """
        if not self.n_steps:
            return
        nv = self.model.nv
        self._qdot_samples, self._tau_samples, self._drive_forces = self._samples
        sensors = self._sensors[0]
        self._sensor_qdot, self._sensor_tau = sensors[:, 3 : 3 + nv], sensors[:, 3 + nv :]
        self._abs_qdot, self._abs_tau, _ = self._absolute
        self._latest_absolute = self._absolute[:2, -1]
        self._end_torque = self._tau_samples[-1]
        self._bind_drive()

    def _bind_drive(self) -> None:
        """The mode's own views of the step's buffers (the subclasses; see :meth:`_bind_samples`)."""

    def follow(self, reference: PathTracker, path: EllipsePath, params: EnvParams) -> PhysicsTracker:
        """Follow a new reference tracker along ``path`` with settings ``params`` (same plant); returns self.

        Raises:
            NmGymError: ``params`` changes a :attr:`PLANT_FIELDS` setting, or the reference
                shares ``kin`` (it keeps its own pose between steps).
        """
        changed = [f for f in self.PLANT_FIELDS if getattr(params, f) != getattr(self.params, f)]
        if changed:
            raise NmGymError(f"the simulated arm was built with other {changed}; build a new env instead")
        if reference.kin is self.kin:
            raise NmGymError("the reference tracker needs kinematics of its own (it keeps its pose between steps)")
        self.reference, self.path, self.params = reference, path, params
        self._exact_reference = isinstance(reference, ReferenceTracker) and reference.path is path
        self.singular_speed = params.singular_joint_speed
        self._gravity_removed = params.torque_measure == "gravity_removed"
        n, m = params.physics_steps, self.model
        if n != self.n_steps:
            self.n_steps = n
            self._bases = hermite_bases(np.linspace(0.0, 1.0, n + 1), params.control_dt)
            # MuJoCo's sensors at the start of each physics step (tip, joint rates, drive torques):
            # (1, N, 15), the rollout's shape.
            self._sensors = np.zeros((1, n, m.nsensordata))
            # The joint rates, the drives' torques and the servo's forces as MuJoCo's sensors read them
            # (at samples 1 .. N; computed torque leaves them zero) at the samples t_0 .. t_N, each a
            # contiguous (N+1, 6) block: numpy's calls on a strided view of the sensors' rows cost about
            # twice as much, and one call on the three blocks gives every peak the step needs, the
            # forces' for the saturation check among them. _absolute holds their absolute values.
            self._samples = np.zeros((3, n + 1, m.nv))
            self._absolute = np.zeros((3, n + 1, m.nv))
            self._q = np.zeros((n + 1, m.nv))
            self._states = np.zeros((1, n, self._nstate))
            self._scratch = np.zeros((n, m.nv))
            self._gravity_samples = np.zeros((n + 1, m.nv))  # torque_measure="gravity_removed": _gravity_rows
        self._ends, self._s_ends = np.zeros((4, m.nv)), (0.0, 0.0, 0.0, 0.0)
        self._limits_list = self.torque_limits_nm.tolist()
        self._has_interval = False
        a, b = path.semi_axes_m
        self._centre = path.centre_m.copy()
        self._axes = np.vstack((a * path.rot_base_circle[:, 0], b * path.rot_base_circle[:, 1]))
        self.path_reference = path.reference_floats  # x_d (and its rate) in plain floats
        self._follow_drive()
        self._bind_samples()
        return self

    # -- the interface the env reads ----------------------------------------------------------
    def reset(self, q0_rad: NDArray[np.float64], q_star0_rad: float = 0.0) -> None:
        """Start at rest at ``q* = q_star0_rad``, the reference at ``q0_rad``, the drives holding the arm.

        The drives have held the arm before the start: it rests where their torque at rest
        balances gravity (Newton's method on ``tau_drive(q) = g(q)``): for the servo the
        static lag ``g / (kv kp)`` below ``q0``, for computed torque the offset its model
        error leaves (none with the exact model).
        """
        ref = self._reference()
        ref.reset(q0_rad, q_star0_rad)
        m, d = self.model, self.data
        n = m.nv
        self.metrics = TrackingMetrics(joint_peak_speeds_rad_s=[0.0] * n, joint_peak_torques_nm=[0.0] * n)
        self.saturated_time_s, self.torque_saturated = 0.0, False
        q_ref, v_ref, a_ref = ref.q_rad.copy(), ref.qdot_rad_s.copy(), ref.qddot_rad_s2.copy()
        zero = np.zeros(n)
        q = q_ref.copy()
        compliance = np.linalg.inv(self._static_stiffness(q_ref))
        for _ in range(_SETTLE_ITERATIONS):
            residual = self._drive_torque(q, zero, q_ref, v_ref, a_ref) - self.gravity_torque_nm(q)
            step = compliance @ residual
            q += step
            if float(np.abs(step).max()) < _SETTLE_TOLERANCE_RAD:
                break
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        mujoco.mj_getState(m, d, self._state, _FULL_STATE)
        tau = np.clip(self._drive_torque(q, zero, q_ref, v_ref, a_ref), -self.torque_limits_nm, self.torque_limits_nm)
        self.q_star_rad, self.q_star_dot_rad_s = ref.q_star_rad, ref.q_star_dot_rad_s
        self.power_w = 0.0
        self._commit_end(0.0, q, zero, tau)
        xd, yd, zd, _, _, _ = self.path_reference(q_star0_rad, 0.0)
        self.tracking_error_m = math.dist(self.tip_position_m, (xd, yd, zd))
        self._gravity_last = self.gravity_torque_nm(q)
        torques = np.abs(tau - self._gravity_last if self._gravity_removed else tau).tolist()
        self._fold([0.0] * n, torques, [0.0] * n, torques, self.tracking_error_m)
        self._has_interval = False

    def start_interval(self) -> None:
        """Start new interval peaks from the latest sample (as :meth:`PathTracker.start_interval`)."""
        m = self.metrics
        m.interval_peak_speeds_rad_s, m.interval_peak_torques_nm = self._abs_speeds, self._abs_torques

    def advance(self, rate: RateFunction, duration_s: float, n_substeps: int) -> None:
        """Advance the reference over ``duration_s`` (in ``n_substeps`` inner steps), then the arm after it.

        ``duration_s`` must be the env's ``control_dt`` (the plant steps ``control_dt /
        physics_dt`` times). Peaks and work are over the physics samples; the tip's
        tracking error is sampled at the end of the step (as the kinematic mode samples it
        at its inner steps; :meth:`interval_samples` has it at every physics sample).

        Raises:
            nm_gym.tracking.SingularityError: the reference's joint rates became unbounded
                (the arm does not move; the attributes keep the last good sample).
            PhysicsUnstableError: MuJoCo's step failed (the same).
        """
        ref = self.reference
        if ref is None:
            raise NmGymError("the physics tracker has no reference yet; call follow() first")
        t0 = ref.time_s
        ends = self._ends  # the reference's [q; qdot] at both ends (and its q*, q*' for interval_samples)
        s0, sd0 = ref.q_star_rad, ref.q_star_dot_rad_s
        ends[0], ends[1] = ref.q_rad, ref.qdot_rad_s
        ref.advance(rate, duration_s, n_substeps)
        self._s_ends = (s0, sd0, ref.q_star_rad, ref.q_star_dot_rad_s)
        ends[2], ends[3] = ref.q_rad, ref.qdot_rad_s
        warnings = self._warning_numbers
        before = _unstable_warning_counts(warnings.tolist())  # _warning_counts(), inlined as the check below
        q_end, qdot_end = self._simulate(ends)
        h, absolute = self.physics_dt_s, self._absolute
        peak_speeds, peak_torques, peak_forces = self._peaks()
        if not all(map(lt, peak_forces, self._limits_list)):  # a force at its drive's limit (or NaN): saturated
            peak_speeds, peak_torques = self._saturate()
        if _unstable_warning_counts(warnings.tolist()) != before or not max(peak_speeds) <= self.singular_speed:  # NaN fails
            self._unstable(before, max(peak_speeds))
        if any(map(gt, peak_torques, self._limits_list)):  # MuJoCo 3's implicit step past a saturated limit: report the limit
            np.clip(self._tau_samples, -self.torque_limits_nm, self.torque_limits_nm, out=self._tau_samples)
            np.abs(self._samples, out=absolute)
            peak_speeds, peak_torques, _ = np.maximum.reduce(absolute, axis=1).tolist()
        self._commit_state()
        latest_speeds, latest_torques = self._latest_absolute.tolist()
        power_end = sum(map(mul, latest_speeds, latest_torques))
        measured_torques = latest_torques
        if self._gravity_removed:  # the peaks (and so the limits and the cost) read tau - g(q) at every sample
            gravity = self._gravity_rows()
            removed = np.abs(self._tau_samples - gravity)
            peak_torques = np.maximum.reduce(removed, axis=0).tolist()
            measured_torques = removed[-1].tolist()
            self._gravity_last = gravity[-1]
        # Work: trapezoids between the samples (sample 0 is the previous step's last).
        m = self.metrics
        work = float(np.vdot(self._abs_qdot, self._abs_tau))  # sum over samples and joints of |qdot| |tau|
        m.work_j += h * (work - 0.5 * (self.power_w + power_end))
        self.power_w = power_end
        self._q_start = self.q_rad  # the step's start (commit_end replaces q_rad; it never writes into it)
        self._commit_end(t0 + duration_s, q_end, qdot_end, self._end_torque.copy())
        self.q_star_rad, self.q_star_dot_rad_s = ref.q_star_rad, ref.q_star_dot_rad_s
        # x_d(q*) at the step's end: the exact reference's last evaluation was there (reference_floats' x_d
        # does not depend on the rate).
        xd, yd, zd, _, _, _ = ref._desired if self._exact_reference else self.path_reference(ref.q_star_rad, 0.0)
        self.tracking_error_m = math.dist(self.tip_position_m, (xd, yd, zd))
        self._fold(peak_speeds, peak_torques, latest_speeds, measured_torques, self.tracking_error_m)
        # The samples of the step whose torque command passed a drive's limit (the drive applied its limit).
        self.torque_saturated = self._saturated_samples > 0
        self.saturated_time_s += h * self._saturated_samples
        self._interval_start_s, self._has_interval = t0, True

    def interval_samples(self) -> IntervalSamples | None:
        """The latest step's physics samples (copies), ``None`` before the first step of an episode.

        The buffers behind them are reused by the next step: call this after each step
        whose samples you keep (:func:`nm_gym.physics_study.run_case` does).
        """
        if not self._has_interval:
            return None
        position, velocity, _ = self._bases
        tips = np.vstack((self._sensors[0, :, :3], self.tip_position_m))  # the end's from _commit_end
        q_star = position @ np.array(self._s_ends)
        desired = self._centre + np.cos(q_star)[:, None] * self._axes[0] + np.sin(q_star)[:, None] * self._axes[1]
        return IntervalSamples(
            self._interval_start_s + self.physics_dt_s * np.arange(self.n_steps + 1, dtype=np.float64),
            self._interval_q(),
            self._qdot_samples.copy(),
            self._tau_samples.copy(),
            position @ self._ends,
            velocity @ self._ends,
            q_star,
            np.linalg.norm(tips - desired, axis=1),
        )

    # -- per mode -----------------------------------------------------------------------------
    def _init_drive(self) -> None:
        """Per-mode set-up when the plant is built (the subclasses)."""

    def _follow_drive(self) -> None:
        """Per-mode settings that follow ``params`` (the subclasses)."""

    def _simulate(self, ends: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Step the plant over the interval whose reference has the end values ``ends = [q0; v0; q1; v1]`` (4, 6).

        Fills ``_sensors`` (MuJoCo's at each physics step's start: the tips of samples 0 .. N-1),
        ``_samples`` (the rates and the drives' saturated torques at samples 0 .. N, the servo's forces) and
        (computed torque) ``_q`` (N+1, 6); the end sample's tip is the caller's. Returns the end
        state ``q, qdot``; leaves ``data`` at the end and ``_state`` at the start
        (:meth:`_commit_state` moves it).
        """
        raise NotImplementedError

    def _peaks(self) -> list[list[float]]:
        """The step's peaks over its samples of the absolute joint rates, torques and forces (per joint); fills ``_absolute``."""
        np.abs(self._samples, out=self._absolute)
        return np.maximum.reduce(self._absolute, axis=1).tolist()

    def _saturate(self) -> tuple[list[float], list[float]]:
        """A drive's force reached its limit in the step just simulated (the servo; see :meth:`advance`).

        Counts the saturated samples (``_saturated_samples``), sets the torques the drives
        applied there, and returns the step's peaks of the absolute joint rates and torques again.
        """
        raise NotImplementedError

    def _commit_state(self) -> None:
        """The step passed its checks: its end becomes the next step's start (``data`` holds it)."""
        mujoco.mj_getState(self.model, self.data, self._state, _FULL_STATE)

    def _interval_q(self) -> NDArray[np.float64]:
        """The joint angles (N+1, 6) at the latest step's samples."""
        return self._q.copy()

    def _end_poses(self) -> NDArray[np.float64]:
        """The joint angles (N, 6) at samples 1 .. N of the step just simulated (sample 0 is the step's start)."""
        return self._q[1:]

    def _gravity_rows(self) -> NDArray[np.float64]:
        """The gravity term (N+1, 6) (N m) at the step's samples: the start's from the previous step, the rest computed.

        The rows are a buffer that the next step overwrites (its row 0 from this step's last row).
        """
        rows = self._gravity_samples
        rows[0] = self._gravity_last
        self._gravity_at(self._end_poses(), rows[1:])
        return rows

    def interval_gravity_nm(self) -> NDArray[np.float64]:
        """The model's gravity term (N, 6) (N m) at the latest step's samples 1 .. N (sample 0 is the previous step's last).

        ``interval_samples().tau_nm[1:]`` less this is the drives' torque "with gravity removed" at
        every physics sample: what ``torque_measure="gravity_removed"`` reads, for a caller that
        keeps the drives' measure and wants both (the study's figures, the singularity sweep).
        """
        out = np.empty((self.n_steps, self.model.nv))
        self._gravity_at(self._end_poses(), out)
        return out

    def _gravity_at(self, poses: NDArray[np.float64], out: NDArray[np.float64]) -> None:
        """:meth:`gravity_torque_nm` at each row of ``poses`` (k, 6), written into the rows of ``out`` (k, 6)."""
        m, d = self.model, self._gravity_data
        qpos = d.qpos
        for q, row in zip(poses, out):
            qpos[:] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            mujoco.mj_rne(m, d, 0, row)  # gravity alone, as gravity_torque_nm says why

    def _drive_torque(
        self,
        q: NDArray[np.float64],
        qdot: NDArray[np.float64],
        q_ref: NDArray[np.float64],
        v_ref: NDArray[np.float64],
        a_ref: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        """The drives' torque command (6,) (N m, before saturation) at a state, for the reference values there."""
        raise NotImplementedError

    def _static_stiffness(self, q_rad: NDArray[np.float64]) -> NDArray[np.float64]:
        """``-d tau_drive / dq`` at rest (6, 6) (N m/rad), for the start's static balance."""
        raise NotImplementedError

    # -- shared -------------------------------------------------------------------------------
    def _reference(self) -> PathTracker:
        if self.reference is None:
            raise NmGymError("the physics tracker has no reference yet; call follow() first")
        return self.reference

    def _unstable(self, warnings_before: tuple[int, int, int], peak_speed_rad_s: float) -> None:
        """Restore the step's start and raise :class:`PhysicsUnstableError` saying why."""
        mujoco.mj_setState(self.model, self.data, self._state, _FULL_STATE)
        warned = [w.name for w, n, n0 in zip(_UNSTABLE_WARNINGS, self._warning_counts(), warnings_before) if n > n0]
        why = (
            f"MuJoCo warning {warned}"
            if warned
            else f"a joint speed of {peak_speed_rad_s:.6g} rad/s (bound {self.singular_speed} rad/s)"
        )
        raise PhysicsUnstableError(f"the simulated arm became unstable in the step from t = {self.time_s:.6g} s: {why}")

    def _warning_counts(self) -> tuple[int, int, int]:
        return _unstable_warning_counts(self._warning_numbers.tolist())

    def _fold(
        self,
        joint_speeds: list[float],
        joint_torques: list[float],
        latest_speeds: list[float],
        latest_torques: list[float],
        error_m: float,
    ) -> None:
        """Fold a step's per-joint peaks (absolute rates, torques), its latest sample's and its largest error."""
        m = self.metrics
        peak_speed, peak_torque = max(joint_speeds), max(joint_torques)
        if peak_speed > m.peak_joint_speed_rad_s:
            m.peak_joint_speed_rad_s, m.peak_joint_speed_joint = peak_speed, joint_speeds.index(peak_speed)
        if peak_torque > m.peak_joint_torque_nm:
            m.peak_joint_torque_nm, m.peak_joint_torque_joint = peak_torque, joint_torques.index(peak_torque)
        m.joint_peak_speeds_rad_s = [p if p > v else v for v, p in zip(joint_speeds, m.joint_peak_speeds_rad_s)]
        m.joint_peak_torques_nm = [p if p > v else v for v, p in zip(joint_torques, m.joint_peak_torques_nm)]
        m.interval_peak_speeds_rad_s = [p if p > v else v for v, p in zip(joint_speeds, m.interval_peak_speeds_rad_s)]
        m.interval_peak_torques_nm = [p if p > v else v for v, p in zip(joint_torques, m.interval_peak_torques_nm)]
        if error_m > m.max_tracking_error_m:
            m.max_tracking_error_m = error_m
        self._abs_speeds, self._abs_torques = latest_speeds, latest_torques

    def _commit_end(
        self, time_s: float, q: NDArray[np.float64], qdot: NDArray[np.float64], tau: NDArray[np.float64]
    ) -> None:
        """The latest sample: the simulated pose in ``kin`` (det J, tip, wrist centre) and the attributes."""
        kin = self.kin
        kin._qpos[:] = q  # PA10Kinematics.set_qpos and jacobian for the 6R, inlined (this runs every step)
        model, data = kin.model, kin.data
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, kin._jacp, kin._jacr, kin.site_id)
        # det J from LAPACK's LU (numpy.linalg.det's checks cost more than the factorisation here).
        lu, piv, _ = dgetrf(kin._jac)
        det = math.prod(lu.diagonal().tolist())
        piv_l = piv.tolist()
        if piv_l != self._det_piv:  # along a path the pivots rarely change: their parity is counted again only then
            self._det_piv, self._det_piv_odd = piv_l, sum(map(ne, range(kin.n), piv_l)) % 2 == 1  # 0-based rows
        if self._det_piv_odd:
            det = -det
        wx, wy, _ = kin._wrist_xpos.tolist()  # kin.wrist_centre, without the property's call
        wrist = math.hypot(wx, wy)
        m = self.metrics
        if abs(det) < m.min_abs_det_j:
            m.min_abs_det_j = abs(det)
        if wrist < m.min_wrist_axis_distance_m:
            m.min_wrist_axis_distance_m = wrist
        self.time_s, self.q_rad, self.qdot_rad_s, self.tau_nm = time_s, q, qdot, tau
        self.det_j, self.wrist_axis_distance_m = det, wrist
        self.tip_position_m = tuple(kin._xpos.tolist())  # kin.tip_position

    def gravity_torque_nm(self, q_rad: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
        """The model's gravity term ``g(q)`` (6,) (N m) at a pose (default: the latest sample's), the plant's masses.

        ``tau - g(q)`` is the torque "with gravity removed", as the study reported its
        measured torques (motor currents less the manufacturer's gravity model).
        """
        if q_rad is None:
            # kin holds the latest sample's pose (_commit_end) with no velocity stage: mj_rne's bias is gravity alone.
            mujoco.mj_rne(self.kin.model, self.kin.data, 0, self._gravity_out)
            return self._gravity_out.copy()
        d = self._gravity_data
        d.qpos[:] = q_rad
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        # qvel is never set in this data: its velocity stage (cvel) stays zero, so mj_rne's
        # bias without accelerations is gravity alone.
        mujoco.mj_rne(self.model, d, 0, self._gravity_out)
        return self._gravity_out.copy()

    def info(self, unstable: bool) -> dict[str, Any]:
        """The env's physics info (:data:`PHYSICS_INFO_KEYS`) at the latest sample.

        Args:
            unstable: whether the latest step ended with :class:`PhysicsUnstableError`.
        """
        kin = self.kin
        # gravity_torque_nm() at the latest sample, inlined (this runs every step).
        mujoco.mj_rne(kin.model, kin.data, 0, self._gravity_out)
        gravity = self._gravity_out.copy()
        return {
            "physics_unstable": bool(unstable),
            "torque_saturated": self.torque_saturated,
            "saturated_time_s": self.saturated_time_s,
            "gravity_torque_nm": gravity,
            "joint_torque_gravity_removed_nm": self.tau_nm - gravity,
            "tracking_error_m": self.tracking_error_m,
            "reference_q_rad": self._reference().q_rad.copy(),
        }

    # Views into data and into the step's buffers (:meth:`_bind`): dropped on pickling, rebound on unpickling.
    _VIEWS: tuple[str, ...] = (
        "_warning_numbers",
        "_qdot_samples",
        "_tau_samples",
        "_sensor_qdot",
        "_sensor_tau",
        "_abs_qdot",
        "_abs_tau",
        "_latest_absolute",
        "_drive_forces",
        "_end_torque",
    )

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for name in self._VIEWS:
            state.pop(name, None)  # the step's views exist once follow() made the buffers
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()


class ServoTracker(PhysicsTracker):
    """``"velocity_servo"``: the drives are velocity servos; each control step runs in C (``mujoco.rollout``).

    Where numba is installed (the ``fast`` extra) the step's bookkeeping of the rollout's samples
    runs compiled (:func:`nm_gym._physics_kernels.servo_samples`), with the numpy path's numbers to the bit.
    """

    def _init_drive(self) -> None:
        self._rollout = mj_rollout.Rollout(nthread=0)
        self._kernel = servo_kernel()
        self._kv = self.model.actuator_gainprm[:, 0].copy()
        self._clamped_keeps_damping = saturated_drives_keep_implicit_damping(self.model)

    def _follow_drive(self) -> None:
        # The position correction is the tracking loop's kp, which a new task may change.
        self._kp = self.params.kp
        set_velocity_servo(self.model, self._kv, self._kp)
        n = self.n_steps
        # The known part of the velocity command, ctrl = qdot_ref + kp q_ref (the drive adds -kp q
        # itself), at the middle of each step: MuJoCo's step holds ctrl for its length, and the
        # midpoint cancels the hold's lag of h/2, which would bias the torque by kv h/2 d ctrl/dt.
        mid_position, mid_velocity, _ = hermite_bases((np.arange(n) + 0.5) / n, self.params.control_dt)
        self._control_basis = mid_velocity + self._kp * mid_position
        self._controls = np.zeros((1, n, self.model.nu))
        self._clamped = np.zeros((n, self.model.nu), dtype=bool)
        # kv and the limits repeated for each step: a ufunc on equal shapes skips broadcasting's set-up,
        # which costs more than the arithmetic at this size.
        self._kv_rows = np.tile(self._kv, (n, 1))
        self._limit_rows = np.tile(self.torque_limits_nm, (n, 1))
        self._peak_rows = np.zeros((3, self.model.nv))  # the compiled path's peaks (_peaks)

    def _drive_torque(
        self,
        q: NDArray[np.float64],
        qdot: NDArray[np.float64],
        q_ref: NDArray[np.float64],
        v_ref: NDArray[np.float64],
        a_ref: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        # MuJoCo's actuator force, gain ctrl + bias, of set_velocity_servo.
        return self._kv * (v_ref + self._kp * q_ref) - self._kv * self._kp * q - self._kv * qdot

    def _static_stiffness(self, q_rad: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.diag(self._kv * self._kp)

    # The servo's views of the step's buffers (PhysicsTracker._bind_samples).
    _VIEWS = (
        *PhysicsTracker._VIEWS,
        "_rollout_models",
        "_rollout_datas",
        "_state0",
        "_control_rows",
        "_qdot_before",
        "_qdot_after",
        "_applied",
        "_forces",
        "_end_state",
        "_end_qpos",
        "_end_qvel",
    )

    def _bind_drive(self) -> None:
        self._rollout_models, self._rollout_datas = [self.model], [self.data]
        self._state0 = self._state[None]
        self._control_rows = self._controls[0]
        self._qdot_before, self._qdot_after = self._qdot_samples[:-1], self._qdot_samples[1:]
        self._applied = self._tau_samples[1:]
        self._forces = self._drive_forces[1:]
        self._end_state = self._states[0, -1]
        self._end_qpos, self._end_qvel = self._end_state[self._qpos_cols], self._end_state[self._qvel_cols]

    def _simulate(self, ends: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        self._control_basis.dot(ends, out=self._control_rows)  # the method: less call overhead than matmul
        self._rollout.rollout(
            self._rollout_models,
            self._rollout_datas,
            self._state0,
            self._controls,
            skip_checks=True,
            nstep=self.n_steps,
            state=self._states,
            sensordata=self._sensors,
        )
        q_end, qdot_end = self._end_qpos.copy(), self._end_qvel.copy()
        self._saturated_samples = 0  # advance's peaks show a force at its limit; _saturate counts them then
        # The drives' torques: sample j >= 1 holds the torque of the step that ended there, as MuJoCo
        # applied it. The torque sensors read the force at each step's start, f = sat(kv (ctrl - kp q
        # - qdot)); implicitfast takes the servo's velocity term at the step's end, so it applied
        # f - kv (qdot_end - qdot_start) = kv (ctrl - kp q_start - qdot_end), except that MuJoCo 4
        # drops the term where f saturated (the drive applied its limit; the caller clips what MuJoCo
        # 3 applied past it). (f alone would be a poor measure: kv h qacc is large beside the torque.)
        # Sample 0 is the previous step's last.
        if self._kernel is not None:  # the numpy calls below and _peaks', compiled (nm_gym._physics_kernels)
            self._kernel(
                self._sensors,
                self._end_state,
                self._qvel_cols.start,
                self._samples,
                self._absolute,
                self._kv,
                self.tau_nm,
                self._peak_rows,
            )
            return q_end, qdot_end
        rates = self._qdot_samples
        rates[:-1] = self._sensor_qdot
        rates[-1] = qdot_end
        forces, scratch = self._forces, self._scratch
        forces[:] = self._sensor_tau
        np.subtract(self._qdot_after, self._qdot_before, out=scratch)
        np.multiply(scratch, self._kv_rows, out=scratch)
        np.subtract(forces, scratch, out=self._applied)
        self._tau_samples[0] = self.tau_nm
        return q_end, qdot_end

    def _peaks(self) -> list[list[float]]:
        return super()._peaks() if self._kernel is None else self._peak_rows.tolist()  # the kernel's, of _simulate

    def _saturate(self) -> tuple[list[float], list[float]]:
        # A command past a drive's limit shows as a force at the limit exactly (MuJoCo's forcerange).
        forces, applied = self._forces, self._applied
        clamped = np.greater_equal(np.abs(forces, out=self._scratch), self._limit_rows, out=self._clamped)
        self._saturated_samples = int(np.count_nonzero(clamped.any(axis=1)))
        if not self._clamped_keeps_damping:
            applied[clamped] = forces[clamped]
        np.abs(self._samples, out=self._absolute)
        speeds, torques, _ = np.maximum.reduce(self._absolute, axis=1).tolist()
        return speeds, torques

    def _interval_q(self) -> NDArray[np.float64]:
        return np.vstack((self._q_start, self._end_poses()))

    def _end_poses(self) -> NDArray[np.float64]:
        return self._states[0][:, self._qpos_cols]

    def _commit_state(self) -> None:
        self._state[:] = self._end_state  # the rollout's last state (data is its scratch)

    def __getstate__(self) -> dict:
        state = super().__getstate__()
        del state["_rollout"], state["_kernel"]  # MuJoCo's rollout runner does not pickle; both rebuilt on unpickling
        return state

    def __setstate__(self, state: dict) -> None:
        super().__setstate__(state)
        self._rollout = mj_rollout.Rollout(nthread=0)
        self._kernel = servo_kernel()


class ComputedTorqueTracker(PhysicsTracker):
    """``"computed_torque"``: inverse dynamics of the controller's model plus PD, every physics step."""

    def _init_drive(self) -> None:
        p = self.params
        self.controller_model = perturbed_model(self.model, p.model_error, p.model_error_seed)
        self._controller = mujoco.MjData(self.controller_model)
        w = 2.0 * math.pi * p.torque_pd_frequency_hz
        self.kp_1_s2, self.kd_1_s = w * w, 2.0 * w

    def _follow_drive(self) -> None:
        self._accel_basis = self._bases[2]

    def _drive_torque(
        self,
        q: NDArray[np.float64],
        qdot: NDArray[np.float64],
        q_ref: NDArray[np.float64],
        v_ref: NDArray[np.float64],
        a_ref: NDArray[np.float64],
    ) -> NDArray[np.float64]:
        c = self._controller
        c.qpos[:], c.qvel[:] = q, qdot
        c.qacc[:] = a_ref + self.kd_1_s * (v_ref - qdot) + self.kp_1_s2 * (q_ref - q)
        mujoco.mj_inverse(self.controller_model, c)
        return c.qfrc_inverse.copy()

    def _static_stiffness(self, q_rad: NDArray[np.float64]) -> NDArray[np.float64]:
        return self.kp_1_s2 * mass_matrix(self.controller_model, mujoco.MjData(self.controller_model), q_rad)

    def _simulate(self, ends: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n, m, d = self.n_steps, self.model, self.data
        position, velocity, accel = self._bases
        ref_q, ref_v, ref_a = position @ ends, velocity @ ends, accel @ ends
        kp, kd = self.kp_1_s2, self.kd_1_s
        # qddot_ref + Kd (qdot_ref - qdot) + Kp (q_ref - q) = known - (Kd qdot + Kp q): the known part at every sample.
        known = ref_a + kd * ref_v + kp * ref_q
        c, cm = self._controller, self.controller_model
        cpos, cvel, cacc, cforce = c.qpos, c.qvel, c.qacc, c.qfrc_inverse
        qpos, qvel, ctrl, sensors = d.qpos, d.qvel, d.ctrl, d.sensordata
        recorded, q = self._sensors[0], self._q
        # Sample j: the state at t_j and the torque held from t_j (decided there, as a digital controller does);
        # MuJoCo saturates it (the motors' ctrlrange is the drives' limit) and its torque sensors read it.
        for j in range(n):
            q[j] = cpos[:] = qpos
            cvel[:] = qvel
            np.subtract(known[j], kd * qvel + kp * qpos, out=cacc)
            mujoco.mj_inverse(cm, c)
            ctrl[:] = cforce
            mujoco.mj_step(m, d)
            recorded[j] = sensors  # the sensors at the state before the step: tip, rates, the torque applied
        q[n] = qpos
        q_end, qdot_end = qpos.copy(), qvel.copy()
        rates, torques = self._qdot_samples, self._tau_samples
        rates[:n], torques[:n] = self._sensor_qdot, self._sensor_tau
        # A command past a drive's limit: MuJoCo applied the limit (the motors' ctrlrange), exactly.
        clamped = np.abs(torques[:n]) >= self.torque_limits_nm
        self._saturated_samples = int(np.count_nonzero(clamped.any(axis=1)))
        rates[n] = qdot_end
        torques[n] = np.clip(
            self._drive_torque(q_end, qdot_end, ref_q[n], ref_v[n], ref_a[n]),
            -self.torque_limits_nm,
            self.torque_limits_nm,
        )
        return q_end, qdot_end


_kernels: list[Any] = []  # physics_kernels()' answer, once per process


def physics_kernels() -> Any | None:
    """:mod:`nm_gym._physics_kernels` where the ``fast`` extra (numba) is installed and imports, else None:
    the physics modes then make the same operations in Python and numpy."""
    if not _kernels:
        _kernels.append(_import_kernels())
    return _kernels[0]


def _import_kernels() -> Any | None:
    from nm_gym import missing_modules  # the package's check, at first use (the package imports this module)

    if missing_modules("fast"):
        return None
    try:
        from nm_gym import _physics_kernels  # the optional extra, imported only here
    except ImportError:  # numba there but not importable (say, built for another numpy)
        return None
    return _physics_kernels


def servo_kernel() -> Callable[..., None] | None:
    """The servo's compiled bookkeeping (:func:`nm_gym._physics_kernels.servo_samples`), or None (numpy)."""
    kernels = physics_kernels()
    return None if kernels is None else kernels.servo_samples


def make_physics_tracker(kin: PA10Kinematics, params: EnvParams) -> PhysicsTracker:
    """The tracker of ``params.dynamics`` (a physics mode); :meth:`PhysicsTracker.follow` gives it its reference."""
    if params.dynamics == "velocity_servo":
        return ServoTracker(kin, params)
    if params.dynamics == "computed_torque":
        return ComputedTorqueTracker(kin, params)
    raise NmGymError(
        f'make_physics_tracker needs dynamics "velocity_servo" or "computed_torque", got {params.dynamics!r}'
    )
