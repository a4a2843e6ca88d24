"""numba kernels of the physics modes' per-step work: the optional compiled path of :mod:`nm_gym.physics`.

Where numba is installed (the ``fast`` extra) two pieces of a physics mode's control step run
compiled, each in one call instead of dozens of Python and numpy calls on 6-vectors, whose
overhead costs more than their arithmetic:

* :func:`reference_step`: the reference tracker's control step
  (:meth:`nm_gym.physics.ReferenceTracker.advance`, the exact law of
  :meth:`nm_gym.tracking.PathTracker.advance`). It calls the same C functions as the Python
  path (MuJoCo's ``mj_kinematics``, ``mj_comPos``, ``mj_jacSite``, ``mj_comVel``, ``mj_jacDot``
  from MuJoCo's library, LAPACK's ``dgesv`` and ``dgetrs`` from SciPy's, the BLAS product
  behind numpy's ``dot``) on the same inputs, and makes the same IEEE operations in the same
  order in between (no ``fastmath``: no contraction into fused multiply-adds). Where a step's
  checks do not pass clearly (a singular or unresolved step, a value within 1e-9 of its
  bound: the kernel's Euclidean norms are not CPython's ``math.hypot`` to the last bit) it
  reports so, and the caller runs the Python path from the unchanged state, which raises
  (or passes) exactly as before.
* :func:`servo_samples`: :class:`~nm_gym.physics.ServoTracker`'s bookkeeping of a rollout's samples.

:func:`c_functions` finds the C functions and probes them: it returns None (the Python path)
unless the compiled calls reproduce the Python path's numbers bit for bit here, so the
numbers are the same with numba or without (tests/test_physics.py holds both paths to each other).
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import mujoco
import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import get_cython_function_address, intrinsic
from numpy.typing import NDArray
from scipy.linalg.lapack import dgesv, dgetrs

_jit = numba.njit(cache=True, fastmath=False, nogil=True)

# The C functions the reference kernel calls, in the order of c_functions()' addresses.
MUJOCO_FUNCTIONS = ("mj_kinematics", "mj_comPos", "mj_jacSite", "mj_comVel", "mj_jacDot")
LAPACK_FUNCTIONS = ("dgesv", "dgetrs")
_KINEMATICS, _COM_POS, _JAC_SITE, _COM_VEL, _JAC_DOT, _DGESV, _DGETRS = range(7)
# tracking.STEP_ERROR_LIMIT_RAD and STEP_DISPLACEMENT_FACTOR (the kernel's copies: numba freezes globals).
_STEP_ERROR_LIMIT_RAD = 1.0
_STEP_DISPLACEMENT_FACTOR = 2.0
# A check the kernel's norms pass by less than this fraction is decided by the Python path (far
# more than their rounding, a few ulp; legitimate runs pass by a factor of 3 and 1.8).
_CLEAR_MARGIN = 1e-9
_N = 6  # the 6R's joints


@intrinsic
def _ccall(typingctx, address, args):  # type: ignore[no-untyped-def]
    """Call the C function at ``address`` (returning void) with ``args``, a tuple of pointers (as integers) and int32."""
    if not isinstance(args, types.BaseTuple) or any(t not in (types.intp, types.uintp, types.int32) for t in args.types):
        return None

    def codegen(context, builder, signature, llargs):  # type: ignore[no-untyped-def]
        address_value, packed = llargs
        kinds = args.types
        values = [builder.extract_value(packed, i) for i in range(len(kinds))]
        lltypes = [ir.IntType(32) if t == types.int32 else ir.IntType(8).as_pointer() for t in kinds]
        values = [v if t == types.int32 else builder.inttoptr(v, lt) for v, lt, t in zip(values, lltypes, kinds)]
        function = builder.inttoptr(address_value, ir.FunctionType(ir.VoidType(), lltypes).as_pointer())
        builder.call(function, values)
        return context.get_dummy_value()

    return types.void(address, args), codegen


# -- the reference's evaluations (nm_gym.tracking.PathTracker's, the 6R) ------------------------------
@_jit
def _pose(fn, mp, dp, qpos, jac, site, q):  # type: ignore[no-untyped-def]
    """PathTracker._rates' kinematics: qpos = q, then mj_kinematics, mj_comPos, mj_jacSite into ``jac`` (6, 6)."""
    for i in range(_N):
        qpos[i] = q[i]
    _ccall(fn[_KINEMATICS], (mp, dp))
    _ccall(fn[_COM_POS], (mp, dp))
    _ccall(fn[_JAC_SITE], (mp, dp, jac.ctypes.data, jac[3:].ctypes.data, np.int32(site)))


@_jit
def _rates(fn, mp, dp, qpos, xpos, xmat, jac, site, q, path, rd, s, sd, kp, lu_t, piv, ints, err, desired, qdot):  # type: ignore[no-untyped-def]
    """PathTracker._rates: ``qdot`` = J^-1 v_ref at ``q``; J's LU (``lu_t``: its transpose's rows, i.e. column-major)
    and 0-based pivots, the errors and EllipsePath.reference_floats' six values. Returns LAPACK's info."""
    _pose(fn, mp, dp, qpos, jac, site, q)
    c, sn = math.cos(s), math.sin(s)  # EllipsePath.reference_floats
    ts, tc = -sn * sd, c * sd
    xd = path[0, 0] + c * path[1, 0] + sn * path[2, 0]
    yd = path[0, 1] + c * path[1, 1] + sn * path[2, 1]
    zd = path[0, 2] + c * path[1, 2] + sn * path[2, 2]
    vx = ts * path[1, 0] + tc * path[2, 0]
    vy = ts * path[1, 1] + tc * path[2, 1]
    vz = ts * path[1, 2] + tc * path[2, 2]
    ex, ey, ez = xd - xpos[0], yd - xpos[1], zd - xpos[2]
    r = xmat
    m01 = r[0, 0] * rd[1, 0] + r[0, 1] * rd[1, 1] + r[0, 2] * rd[1, 2]
    m02 = r[0, 0] * rd[2, 0] + r[0, 1] * rd[2, 1] + r[0, 2] * rd[2, 2]
    m10 = r[1, 0] * rd[0, 0] + r[1, 1] * rd[0, 1] + r[1, 2] * rd[0, 2]
    m12 = r[1, 0] * rd[2, 0] + r[1, 1] * rd[2, 1] + r[1, 2] * rd[2, 2]
    m20 = r[2, 0] * rd[0, 0] + r[2, 1] * rd[0, 1] + r[2, 2] * rd[0, 2]
    m21 = r[2, 0] * rd[1, 0] + r[2, 1] * rd[1, 1] + r[2, 2] * rd[1, 2]
    ox, oy, oz = 0.5 * (m12 - m21), 0.5 * (m20 - m02), 0.5 * (m01 - m10)
    err[0], err[1], err[2], err[3], err[4], err[5] = ex, ey, ez, ox, oy, oz
    desired[0], desired[1], desired[2], desired[3], desired[4], desired[5] = xd, yd, zd, vx, vy, vz
    qdot[0], qdot[1], qdot[2] = vx + kp * ex, vy + kp * ey, vz + kp * ez
    qdot[3], qdot[4], qdot[5] = kp * ox, kp * oy, kp * oz
    for i in range(_N):
        for j in range(_N):
            lu_t[j, i] = jac[i, j]  # as SciPy's dgesv copies J for LAPACK
    ints[0], ints[1] = _N, 1
    data = ints.ctypes.data
    _ccall(fn[_DGESV], (data, data + 4, lu_t.ctypes.data, data, piv.ctypes.data, qdot.ctypes.data, data, data + 8))
    for i in range(_N):
        piv[i] -= 1  # SciPy's pivots are 0-based
    return ints[2]


@_jit
def _solve(fn, lu_t, piv, ints, b):  # type: ignore[no-untyped-def]
    """SciPy's dgetrs(lu, piv, b) in place in ``b`` (``lu_t`` column-major, ``piv`` 0-based)."""
    ints[0], ints[1], ints[3] = _N, 1, 78  # 78: "N", no transpose (the int's first byte)
    lapack_piv = np.empty(_N, dtype=np.int32)
    for i in range(_N):
        lapack_piv[i] = piv[i] + 1
    data = ints.ctypes.data
    _ccall(fn[_DGETRS], (data + 12, data, data + 4, lu_t.ctypes.data, data, lapack_piv.ctypes.data, b.ctypes.data, data, data + 8))


@_jit
def _accel(fn, mp, dp, qvel, xpos, jdot, body, qdot, path, s, sd, sdd, kp2, err, lu_t, piv, ints, out):  # type: ignore[no-untyped-def]
    """PathTracker._accel: ``out`` = J^-1 (a_ref - Jdot qdot) at the pose of the latest _rates."""
    c, sn = math.cos(s), math.sin(s)  # EllipsePath.acceleration_floats
    sd2 = sd * sd
    ua, ub = -sn * sdd - c * sd2, c * sdd - sn * sd2
    ax = ua * path[1, 0] + ub * path[2, 0]
    ay = ua * path[1, 1] + ub * path[2, 1]
    az = ua * path[1, 2] + ub * path[2, 2]
    for i in range(_N):
        qvel[i] = qdot[i]
    _ccall(fn[_COM_VEL], (mp, dp))
    _ccall(fn[_JAC_DOT], (mp, dp, jdot.ctypes.data, jdot[3:].ctypes.data, xpos.ctypes.data, np.int32(body)))
    jdq = np.dot(jdot, qvel)  # BLAS, as numpy's dot (c_functions() checks they agree)
    out[0] = ax - kp2 * err[0] - jdq[0]
    out[1] = ay - kp2 * err[1] - jdq[1]
    out[2] = az - kp2 * err[2] - jdq[2]
    out[3] = -kp2 * err[3] - jdq[3]
    out[4] = -kp2 * err[4] - jdq[4]
    out[5] = -kp2 * err[5] - jdq[5]
    _solve(fn, lu_t, piv, ints, out)


@_jit
def _det(lu_t, piv):  # type: ignore[no-untyped-def]
    """PathTracker._det_from_lu: the product of U's diagonal in order, negated for an odd number of row swaps."""
    det = lu_t[0, 0]
    for i in range(1, _N):
        det *= lu_t[i, i]
    swaps = 0
    for i in range(_N):
        if piv[i] != i:
            swaps += 1
    return -det if swaps % 2 else det


@_jit
def _norm(a, b, sign):  # type: ignore[no-untyped-def]
    """|a + sign b| (Euclidean): within a few ulp of math.hypot and math.dist, enough to decide a clear check."""
    total = 0.0
    for i in range(_N):
        x = a[i] + sign * b[i] if sign != 0.0 else a[i]
        total += x * x
    return math.sqrt(total)


@_jit
def reference_step(  # type: ignore[no-untyped-def]
    fn, mp, dp, qpos, qvel, xpos, xmat, jac, jdot, site, body, path, rd, kp, bound, check_det, rates, h,
    q0, f0, g0, s0, sd0, sdd0, det0, lu0_t, piv0, lu_t, piv, q_out, f_out, g_out, err, desired, ints, out,
):  # fmt: skip
    """One control step of the exact law (PathTracker.advance with ReferenceTracker's samples), in place.

    Args:
        fn: the addresses of :func:`c_functions`; ``mp``, ``dp`` the reference kinematics' mjModel and mjData.
        qpos, qvel, xpos, xmat, jac, jdot: its data's views (PA10Kinematics' ``_qpos`` ...).
        path: (3, 3) EllipsePath's centre, a x_a, b y_a; ``rd`` (3, 3) the rows of R_d.
        rates: (1 + 4 n,) qddot* at the step's start, then per inner step qdot* and qddot* at its middle and end.
        q0, f0, g0, s0, sd0, sdd0, det0, lu0_t, piv0: the latest sample's q, qdot, qddot, q*, q*', q*'', det J and LU.
        lu_t, piv, q_out, f_out, g_out: out, the end sample's LU, q, qdot, qddot; ``err``, ``ints`` scratch.
        desired: out, EllipsePath.reference_floats at the end; ``out`` (4,) out: q*, q*', q*'', det J there.

    Returns:
        0, or 1 where a check did not pass clearly (the caller then runs the Python path).
    """
    n = (rates.shape[0] - 1) // 4
    kp2 = kp * kp
    g1 = np.empty(_N)
    jump = rates[0] - sdd0  # ReferenceTracker._boundary_sample
    if jump == 0.0:
        for i in range(_N):
            g1[i] = g0[i]
    else:
        c, sn = math.cos(s0), math.sin(s0)  # acceleration_floats(q*, 0, jump)
        sd2 = 0.0 * 0.0
        ua, ub = -sn * jump - c * sd2, c * jump - sn * sd2
        dq = np.zeros(_N)
        dq[0] = ua * path[1, 0] + ub * path[2, 0]
        dq[1] = ua * path[1, 1] + ub * path[2, 1]
        dq[2] = ua * path[1, 2] + ub * path[2, 2]
        _solve(fn, lu0_t, piv0, ints, dq)
        for i in range(_N):
            g1[i] = g0[i] + dq[i]
    q, f1 = q0.copy(), f0.copy()
    s, sd, det_prev = s0, sd0, det0
    rate_start = _norm(f1, f1, 0.0)
    half_h, h2_8, h2_6, h2_3 = 0.5 * h, 0.125 * h * h, h * h / 6.0, h * h / 3.0
    y, f_mid, g_mid = np.empty(_N), np.empty(_N), np.empty(_N)
    for k in range(n):
        sd_mid, sdd_mid, sd_end, sdd_end = rates[1 + 4 * k], rates[2 + 4 * k], rates[3 + 4 * k], rates[4 + 4 * k]
        s_mid = s + 0.25 * h * (sd + sd_mid)
        s_end = s + h / 6.0 * (sd + 4.0 * sd_mid + sd_end)
        for i in range(_N):
            y[i] = q[i] + f1[i] * half_h + g1[i] * h2_8
        if _rates(fn, mp, dp, qpos, xpos, xmat, jac, site, y, path, rd, s_mid, sd_mid, kp, lu_t, piv, ints, err, desired, f_mid):
            return 1
        det_mid = _det(lu_t, piv) if check_det else det_prev
        _accel(fn, mp, dp, qvel, xpos, jdot, body, f_mid, path, s_mid, sd_mid, sdd_mid, kp2, err, lu_t, piv, ints, g_mid)
        error_rad = h2_3 * _norm(g_mid, g1, -1.0)
        for i in range(_N):
            q_out[i] = q[i] + f1[i] * h + (g1[i] + g_mid[i] * 2.0) * h2_6
        if _rates(fn, mp, dp, qpos, xpos, xmat, jac, site, q_out, path, rd, s_end, sd_end, kp, lu_t, piv, ints, err, desired, f_out):
            return 1
        det_end = _det(lu_t, piv)
        moved_rad = _norm(q_out, q, -1.0)
        rate_end = _norm(f_out, f_out, 0.0)
        allowed_rad = h * min(_STEP_DISPLACEMENT_FACTOR * max(rate_start, _norm(f_mid, f_mid, 0.0), rate_end), bound)
        if not (
            error_rad <= _STEP_ERROR_LIMIT_RAD * (1.0 - _CLEAR_MARGIN)
            and moved_rad * (1.0 + _CLEAR_MARGIN) <= allowed_rad * (1.0 - _CLEAR_MARGIN)
        ) or (check_det and (det_mid * det_prev <= 0.0 or det_end * det_prev <= 0.0)):
            return 1
        peak = 0.0  # ReferenceTracker._sample's max(map(abs, qdot)): NaN goes to the Python path
        for i in range(_N):
            if f_out[i] != f_out[i]:
                return 1
            peak = max(peak, abs(f_out[i]))
        if not peak <= bound:
            return 1
        _accel(fn, mp, dp, qvel, xpos, jdot, body, f_out, path, s_end, sd_end, sdd_end, kp2, err, lu_t, piv, ints, g_out)
        for i in range(_N):
            q[i], f1[i], g1[i] = q_out[i], f_out[i], g_out[i]
        s, sd, det_prev, rate_start = s_end, sd_end, det_end, rate_end
        out[0], out[1], out[2], out[3] = s_end, sd_end, sdd_end, det_end
    return 0


# -- the servo's samples ------------------------------------------------------------------------
@_jit
def servo_samples(sensors, end_state, qvel_col, samples, absolute, kv, tau_prev, peaks):  # type: ignore[no-untyped-def]
    """The step's samples, their absolute values and peaks from a rollout of N physics steps (in place).

    Args:
        sensors: (1, N, 3 + 2 nv) MuJoCo's sensors at each step's start: tip, joint rates, drive forces.
        end_state: the rollout's last state (mjSTATE_FULLPHYSICS); its joint rates start at ``qvel_col``.
        samples: (3, N+1, nv) out: the joint rates at samples 0 .. N, the torques the drives applied
            (sample 0 ``tau_prev``, sample j the force of the step that ended there less
            ``kv (qdot_j - qdot_{j-1})``) and the forces at samples 1 .. N (row 0 stays as it is).
        absolute: (3, N+1, nv) out: ``abs(samples)``.
        kv: (nv,) the servos' velocity gains.
        tau_prev: (nv,) the previous step's last torque.
        peaks: (3, nv) out: the maximum over the samples of each block of ``absolute`` (NaN if any is NaN).
    """
    n, nv = sensors.shape[1], kv.shape[0]
    rates, torques, forces = samples[0], samples[1], samples[2]
    for j in range(n):
        for i in range(nv):
            rates[j, i] = sensors[0, j, 3 + i]
            forces[j + 1, i] = sensors[0, j, 3 + nv + i]
    for i in range(nv):
        rates[n, i] = end_state[qvel_col + i]
        torques[0, i] = tau_prev[i]
    for j in range(n):
        for i in range(nv):
            change = rates[j + 1, i] - rates[j, i]  # as ServoTracker._simulate's numpy path: (after - before) kv
            change = change * kv[i]
            torques[j + 1, i] = forces[j + 1, i] - change
    for b in range(3):
        for i in range(nv):
            peak = abs(samples[b, 0, i])
            absolute[b, 0, i] = peak
            for j in range(1, n + 1):
                value = abs(samples[b, j, i])
                absolute[b, j, i] = value
                if not (peak >= value or peak != peak):  # numpy.maximum: the larger, NaN if either is NaN
                    peak = value
            peaks[b, i] = peak


# -- finding and checking the C functions ---------------------------------------------------------------
@_jit
def _probe(fn, mp, dp, qpos, qvel, xpos, jac, jdot, site, body, q, qdot, a, b, lu_t, piv, ints, x, y, jdq):  # type: ignore[no-untyped-def]
    """The compiled calls on one input: the pose's J and Jdot qdot, dgesv(a, b) (its LU, pivots, x), dgetrs(LU, b) (y)."""
    _pose(fn, mp, dp, qpos, jac, site, q)
    for i in range(_N):
        qvel[i] = qdot[i]
    _ccall(fn[_COM_VEL], (mp, dp))
    _ccall(fn[_JAC_DOT], (mp, dp, jdot.ctypes.data, jdot[3:].ctypes.data, xpos.ctypes.data, np.int32(body)))
    product = np.dot(jdot, qvel)
    for i in range(_N):
        jdq[i] = product[i]
        x[i] = b[i]
        y[i] = b[i]
    for i in range(_N):
        for j in range(_N):
            lu_t[j, i] = a[i, j]
    ints[0], ints[1] = _N, 1
    data = ints.ctypes.data
    _ccall(fn[_DGESV], (data, data + 4, lu_t.ctypes.data, data, piv.ctypes.data, x.ctypes.data, data, data + 8))
    for i in range(_N):
        piv[i] -= 1
    _solve(fn, lu_t, piv, ints, y)


def _mujoco_library() -> ctypes.CDLL | None:
    """MuJoCo's shared library, the one its Python bindings ship next to themselves."""
    directory = Path(mujoco.__file__).parent
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        for path in sorted(directory.glob(pattern)):
            try:
                return ctypes.CDLL(str(path))
            except OSError:
                continue
    return None


def _find_functions() -> NDArray[np.intp] | None:
    library = _mujoco_library()
    if library is None or not hasattr(mujoco.MjModel, "_address") or not hasattr(mujoco.MjData, "_address"):
        return None
    try:
        mujoco_addresses = [ctypes.cast(getattr(library, name), ctypes.c_void_p).value for name in MUJOCO_FUNCTIONS]
        lapack_addresses = [get_cython_function_address("scipy.linalg.cython_lapack", name) for name in LAPACK_FUNCTIONS]
    except (AttributeError, ValueError, ImportError):
        return None
    return np.array(mujoco_addresses + lapack_addresses, dtype=np.intp)


def _agrees(fn: NDArray[np.intp], model: mujoco.MjModel, site: int, body: int) -> bool:
    """Whether the compiled calls give the Python path's numbers to the bit, on random inputs, on a data of ``model``."""
    data, check = mujoco.MjData(model), mujoco.MjData(model)
    nv = model.nv
    if nv != _N:
        return False
    jac, jdot, jac_check, jdot_check = (np.zeros((_N, nv)) for _ in range(4))
    lu_t, piv, ints, x, y, jdq = np.zeros((_N, _N)), np.zeros(_N, np.int32), np.zeros(4, np.int32), *(np.zeros(_N) for _ in range(3))
    rng = np.random.default_rng(0)
    for _ in range(64):
        q, qdot = rng.uniform(-3.0, 3.0, _N), rng.normal(0.0, 2.0, _N)
        a, b = rng.normal(size=(_N, _N)) * 10.0 ** rng.uniform(-3, 3, (_N, _N)), rng.normal(size=_N)
        _probe(
            fn, model._address, data._address, data.qpos, data.qvel, data.site_xpos[site], jac, jdot, site, body,
            q, qdot, a, b, lu_t, piv, ints, x, y, jdq,
        )  # fmt: skip
        check.qpos[:], check.qvel[:] = q, qdot
        mujoco.mj_kinematics(model, check)
        mujoco.mj_comPos(model, check)
        mujoco.mj_jacSite(model, check, jac_check[:3], jac_check[3:], site)
        mujoco.mj_comVel(model, check)
        mujoco.mj_jacDot(model, check, jdot_check[:3], jdot_check[3:], check.site_xpos[site], body)
        lu, piv_check, x_check, _ = dgesv(a, tuple(b.tolist()))
        y_check = dgetrs(lu, piv_check, tuple(b.tolist()))[0]
        same = (
            np.array_equal(jac, jac_check)
            and np.array_equal(jdot, jdot_check)
            and np.array_equal(jdq, jdot_check.dot(check.qvel))
            and np.array_equal(lu_t.T, lu)
            and np.array_equal(piv, piv_check)
            and np.array_equal(x, x_check)
            and np.array_equal(y, y_check)
        )
        if not same:
            return False
    return True


_checked: dict[str, NDArray[np.intp] | None] = {}


def c_functions(model: mujoco.MjModel, site: int, body: int) -> NDArray[np.intp] | None:
    """The addresses of :data:`MUJOCO_FUNCTIONS` and :data:`LAPACK_FUNCTIONS` for :func:`reference_step`, or None.

    Found once per process and checked on ``model`` (the PA-10, its tip ``site`` on ``body``):
    None where MuJoCo's library, its structs' addresses or SciPy's LAPACK cannot be reached, or
    where the compiled calls do not reproduce the Python bindings', SciPy's and numpy's numbers
    bit for bit.
    """
    if "fn" not in _checked:
        fn = _find_functions()
        _checked["fn"] = fn if fn is not None and _agrees(fn, model, site, body) else None
    return _checked["fn"]
