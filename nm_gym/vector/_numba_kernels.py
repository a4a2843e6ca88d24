"""numba kernel of one control step of the exact law for a batch: the optional accelerator.

:class:`~nm_gym.vector.tracker.BatchTracker` with ``accelerator="numba"`` steps the batch with
:func:`advance_exact` instead of its numpy arrays: the same computation as the single tracker
(:meth:`nm_gym.tracking.PathTracker.advance` with the env's blended, ramped command), written
in its scalar form one sub-env at a time and compiled. It needs numba (not a dependency of
nm_gym; ``pip install numba``) and the spherical-wrist decoupled inverse
(:meth:`~nm_gym.vector.kinematics.BatchKinematics.inverse_jacobian`). Arrays are the
tracker's, batch last; the kernel updates the state arrays in place.

Floating point: IEEE (no ``fastmath``), so every operation rounds as in numpy; the order of
operations follows the numpy path where it can.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, fastmath=False, nogil=True)


@_jit
def _quintic(t: float, duration: float, ramp_time: float) -> tuple[float, float]:
    """nm_gym.ramp.quintic_ramp."""
    if ramp_time <= 0.0:
        return 1.0, 0.0
    if t < ramp_time:
        u, sign = max(t, 0.0) / ramp_time, 1.0
    elif t > duration - ramp_time:
        u, sign = max(duration - t, 0.0) / ramp_time, -1.0
    else:
        return 1.0, 0.0
    u2 = u * u
    return u2 * u * (10.0 - 15.0 * u + 6.0 * u2), sign * 30.0 * u2 * (1.0 - u) * (1.0 - u) / ramp_time


@_jit
def _rate(
    t: float, t0: float, c0: float, dc: float, duration: float, ramp_time: float, ramp: bool
) -> tuple[float, float]:
    """The env's blended, ramped path rate and its derivative at ``t`` (PA10CircleTrackingEnv.step's ``rate``)."""
    c = c0 + dc * (t - t0)
    if not ramp:
        return c, dc
    rho, rho_dot = _quintic(t, duration, ramp_time)
    return rho * c, rho_dot * c + rho * dc


@_jit
def _cross(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> tuple[float, float, float]:
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@_jit
def _forward(q, p0, p1, p2, tc, site_rot, site_pos, ks, kw, wrist_off, rot, org, tip, tip_rot, wrist):  # type: ignore[no-untyped-def]
    """Joint frames ``rot`` (n, 3, 3), ``org`` (n, 3), the tip pose and the wrist centre at ``q`` (BatchKinematics.forward)."""
    n = q.shape[0]
    for k in range(n):
        c, s = math.cos(q[k]), math.sin(q[k])
        for i in range(3):
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            acct = 0.0
            for j in range(3):
                r = (1.0 if i == j else 0.0) if k == 0 else rot[k - 1, i, j]
                acc0 += r * (p0[k, j] * c + p1[k, j] * s)
                acc1 += r * (p1[k, j] * c - p0[k, j] * s)
                acc2 += r * p2[k, j]
                acct += r * tc[k, j]
            rot[k, i, 0], rot[k, i, 1], rot[k, i, 2] = acc0, acc1, acc2
            org[k, i] = acct + (org[k - 1, i] if k > 0 else 0.0)
    for i in range(3):
        acc = 0.0
        accw = 0.0
        for j in range(3):
            acc += rot[ks, i, j] * site_pos[j]
            accw += rot[kw, i, j] * wrist_off[j]
            v = 0.0
            for m in range(3):
                v += rot[ks, i, m] * site_rot[m, j]
            tip_rot[i, j] = v
        tip[i] = acc + org[ks, i]
        wrist[i] = org[kw, i] + accw


@_jit
def _inverse(rot, org, tip, wrist, jinv, scratch):  # type: ignore[no-untyped-def]
    """The decoupled spherical-wrist ``J^-1`` (6, 6) into ``jinv``; returns det J (BatchKinematics.inverse_jacobian)."""
    arm, inv_a, inv_d = (
        scratch[0],
        scratch[1],
        scratch[2],
    )  # arm's columns: the wrist centre's velocity per unit rate of S1, S2, E1
    for j in range(3):
        x, y, z = _cross(
            rot[j, 0, 2], rot[j, 1, 2], rot[j, 2, 2], wrist[0] - org[j, 0], wrist[1] - org[j, 1], wrist[2] - org[j, 2]
        )
        arm[0, j], arm[1, j], arm[2, j] = x, y, z
    det_a = 0.0
    det_d = 0.0
    for j in range(3):
        j1, j2 = (j + 1) % 3, (j + 2) % 3
        ca = _cross(arm[0, j1], arm[1, j1], arm[2, j1], arm[0, j2], arm[1, j2], arm[2, j2])
        cd = _cross(
            rot[3 + j1, 0, 2],
            rot[3 + j1, 1, 2],
            rot[3 + j1, 2, 2],
            rot[3 + j2, 0, 2],
            rot[3 + j2, 1, 2],
            rot[3 + j2, 2, 2],
        )
        for c in range(3):
            inv_a[j, c] = ca[c]
            inv_d[j, c] = cd[c]
        if j == 0:
            det_a = arm[0, 0] * ca[0] + arm[1, 0] * ca[1] + arm[2, 0] * ca[2]
            det_d = rot[3, 0, 2] * cd[0] + rot[3, 1, 2] * cd[1] + rot[3, 2, 2] * cd[2]
    for j in range(3):
        for c in range(3):
            inv_a[j, c] = inv_a[j, c] / det_a
            inv_d[j, c] = inv_d[j, c] / det_d
    d0, d1, d2 = tip[0] - wrist[0], tip[1] - wrist[1], tip[2] - wrist[2]
    for j in range(3):
        x, y, z = _cross(inv_a[j, 0], inv_a[j, 1], inv_a[j, 2], d0, d1, d2)
        for c in range(3):
            jinv[j, c] = inv_a[j, c]
        jinv[j, 3], jinv[j, 4], jinv[j, 5] = x, y, z
    for j in range(3):  # bottom = -(D^-1 C) top + [0 | D^-1]
        dc0 = 0.0
        dc1 = 0.0
        dc2 = 0.0
        for c in range(3):
            dc0 += inv_d[j, c] * rot[0, c, 2]
            dc1 += inv_d[j, c] * rot[1, c, 2]
            dc2 += inv_d[j, c] * rot[2, c, 2]
        for col in range(6):
            jinv[3 + j, col] = -(dc0 * jinv[0, col] + dc1 * jinv[1, col] + dc2 * jinv[2, col])
        for c in range(3):
            jinv[3 + j, 3 + c] += inv_d[j, c]
    return det_a * det_d


@_jit
def _errors(tip, tip_rot, centre, a_vec, b_vec, rd, b, cq, sq, err):  # type: ignore[no-untyped-def]
    """``e = [x_d - x; e_o]`` (6,) into ``err`` (PathTracker._rates)."""
    for i in range(3):
        err[i] = centre[i, b] + cq * a_vec[i, b] + sq * b_vec[i, b] - tip[i]
    for i in range(3):  # 0.5 (m_jk - m_kj) for (j, k) = (1, 2), (2, 0), (0, 1), m = R Rd^T
        j, k = (i + 1) % 3, (i + 2) % 3
        m_jk = 0.0
        m_kj = 0.0
        for c in range(3):
            m_jk += tip_rot[j, c] * rd[k, c, b]
            m_kj += tip_rot[k, c] * rd[j, c, b]
        err[3 + i] = 0.5 * (m_jk - m_kj)


@_jit
def _rates(q, s, sd, kp, k, b, out_qdot, out_err):  # type: ignore[no-untyped-def]
    """``qdot = J^-1 v_ref`` at ``(q, q*)``: fills the frames and J^-1 of ``k`` (the constants and buffers); returns det J."""
    (
        p0,
        p1,
        p2,
        tc,
        site_rot,
        site_pos,
        ks,
        kw,
        wrist_off,
        centre,
        a_vec,
        b_vec,
        rd,
        rot,
        org,
        tip,
        tip_rot,
        wrist,
        jinv,
        scratch,
        vec6,
    ) = k
    _forward(q, p0, p1, p2, tc, site_rot, site_pos, ks, kw, wrist_off, rot, org, tip, tip_rot, wrist)
    det = _inverse(rot, org, tip, wrist, jinv, scratch)
    cq, sq = math.cos(s), math.sin(s)
    _errors(tip, tip_rot, centre, a_vec, b_vec, rd, b, cq, sq, out_err)
    v_ref = vec6[0]
    for i in range(3):
        v_ref[i] = kp * out_err[i] + ((-sq * sd) * a_vec[i, b] + (cq * sd) * b_vec[i, b])
        v_ref[3 + i] = kp * out_err[3 + i]
    for i in range(6):
        v = 0.0
        for j in range(6):
            v += jinv[i, j] * v_ref[j]
        out_qdot[i] = v
    return det


@_jit
def _jdot_qdot(rot, org, tip, qdot, out, joints):  # type: ignore[no-untyped-def]
    """``Jdot qdot`` (6,) at the tip (BatchKinematics.jacobian_dot_qdot); ``joints`` (4, n, 3) is scratch."""
    n = qdot.shape[0]
    u, w, rho, contrib = joints[0], joints[1], joints[2], joints[3]  # w: omega before joint j
    om0 = 0.0
    om1 = 0.0
    om2 = 0.0
    for j in range(n):
        u[j, 0], u[j, 1], u[j, 2] = rot[j, 0, 2] * qdot[j], rot[j, 1, 2] * qdot[j], rot[j, 2, 2] * qdot[j]
        w[j, 0], w[j, 1], w[j, 2] = om0, om1, om2
        om0 += u[j, 0]
        om1 += u[j, 1]
        om2 += u[j, 2]
        for c in range(3):
            rho[j, c] = tip[c] - org[j, c]
        x, y, z = _cross(u[j, 0], u[j, 1], u[j, 2], rho[j, 0], rho[j, 1], rho[j, 2])
        contrib[j, 0], contrib[j, 1], contrib[j, 2] = x, y, z
    su0 = 0.0
    su1 = 0.0
    su2 = 0.0
    for c in range(6):
        out[c] = 0.0
    for j in range(n - 1, -1, -1):
        su0 += contrib[j, 0]
        su1 += contrib[j, 1]
        su2 += contrib[j, 2]
        d1 = w[j, 0] * rho[j, 0] + w[j, 1] * rho[j, 1] + w[j, 2] * rho[j, 2]
        d2 = u[j, 0] * w[j, 0] + u[j, 1] * w[j, 1] + u[j, 2] * w[j, 2]
        x, y, z = _cross(u[j, 0], u[j, 1], u[j, 2], su0, su1, su2)
        out[0] += u[j, 0] * d1 - rho[j, 0] * d2 + x
        out[1] += u[j, 1] * d1 - rho[j, 1] * d2 + y
        out[2] += u[j, 2] * d1 - rho[j, 2] * d2 + z
        ex, ey, ez = _cross(w[j, 0], w[j, 1], w[j, 2], u[j, 0], u[j, 1], u[j, 2])
        out[3] += ex
        out[4] += ey
        out[5] += ez


@_jit
def _rne(rot, org, qdot, qddot, mass, com_local, inertia_local, minus_g, armature, damping, out, joints):  # type: ignore[no-untyped-def]
    """Joint torques (n,) into ``out``: mj_rne plus armature and damping (BatchKinematics.inverse_dynamics); ``joints`` (4, n, 3) is scratch."""
    n = qdot.shape[0]
    sl, force, moment = joints[0], joints[1], joints[2]
    om = joints[3, 0]  # omega
    alpha = joints[3, 1]
    v_o = joints[3, 2]  # linear velocity at the origin
    acc_o = joints[3, 3]
    for c in range(3):
        om[c] = 0.0
        alpha[c] = 0.0
        v_o[c] = 0.0
        acc_o[c] = 0.0
    for j in range(n):
        a0, a1, a2 = rot[j, 0, 2], rot[j, 1, 2], rot[j, 2, 2]
        s0, s1, s2 = _cross(org[j, 0], org[j, 1], org[j, 2], a0, a1, a2)
        sl[j, 0], sl[j, 1], sl[j, 2] = s0, s1, s2
        qd, qdd = qdot[j], qddot[j]
        u0, u1, u2 = a0 * qd, a1 * qd, a2 * qd
        w0, w1, w2 = s0 * qd, s1 * qd, s2 * qd
        e0, e1, e2 = _cross(om[0], om[1], om[2], u0, u1, u2)  # omega_excl x u
        t0, t1, t2 = _cross(om[0], om[1], om[2], w0, w1, w2)
        r0, r1, r2 = _cross(v_o[0], v_o[1], v_o[2], u0, u1, u2)  # v_excl x u
        om[0] += u0
        om[1] += u1
        om[2] += u2
        v_o[0] += w0
        v_o[1] += w1
        v_o[2] += w2
        alpha[0] += a0 * qdd + e0
        alpha[1] += a1 * qdd + e1
        alpha[2] += a2 * qdd + e2
        acc_o[0] += s0 * qdd + (t0 + r0)
        acc_o[1] += s1 * qdd + (t1 + r1)
        acc_o[2] += s2 * qdd + (t2 + r2)
        # This joint frame's composite body: COM c = o + R c_local; inertia R I R^T applied as R (I (R^T v)).
        c0 = org[j, 0] + (
            rot[j, 0, 0] * com_local[j, 0] + rot[j, 0, 1] * com_local[j, 1] + rot[j, 0, 2] * com_local[j, 2]
        )
        c1 = org[j, 1] + (
            rot[j, 1, 0] * com_local[j, 0] + rot[j, 1, 1] * com_local[j, 1] + rot[j, 1, 2] * com_local[j, 2]
        )
        c2 = org[j, 2] + (
            rot[j, 2, 0] * com_local[j, 0] + rot[j, 2, 1] * com_local[j, 1] + rot[j, 2, 2] * com_local[j, 2]
        )
        m_j = mass[j]
        x, y, z = _cross(om[0], om[1], om[2], c0, c1, c2)
        p0_, p1_, p2_ = m_j * (v_o[0] + x), m_j * (v_o[1] + y), m_j * (v_o[2] + z)
        x, y, z = _cross(alpha[0], alpha[1], alpha[2], c0, c1, c2)
        g0, g1, g2 = _cross(om[0], om[1], om[2], p0_, p1_, p2_)
        f0 = m_j * ((acc_o[0] + minus_g[0]) + x) + g0
        f1 = m_j * ((acc_o[1] + minus_g[1]) + y) + g1
        f2 = m_j * ((acc_o[2] + minus_g[2]) + z) + g2
        force[j, 0], force[j, 1], force[j, 2] = f0, f1, f2
        sp0, sp1, sp2 = _inertia_times(rot, inertia_local, j, om[0], om[1], om[2])
        ia0, ia1, ia2 = _inertia_times(rot, inertia_local, j, alpha[0], alpha[1], alpha[2])
        h0, h1, h2 = _cross(om[0], om[1], om[2], sp0, sp1, sp2)
        k0, k1, k2 = _cross(c0, c1, c2, f0, f1, f2)
        moment[j, 0], moment[j, 1], moment[j, 2] = ia0 + h0 + k0, ia1 + h1 + k1, ia2 + h2 + k2
    fs0 = 0.0
    fs1 = 0.0
    fs2 = 0.0
    ns0 = 0.0
    ns1 = 0.0
    ns2 = 0.0
    for j in range(n - 1, -1, -1):
        fs0 += force[j, 0]
        fs1 += force[j, 1]
        fs2 += force[j, 2]
        ns0 += moment[j, 0]
        ns1 += moment[j, 1]
        ns2 += moment[j, 2]
        tau = (
            rot[j, 0, 2] * ns0
            + rot[j, 1, 2] * ns1
            + rot[j, 2, 2] * ns2
            + (sl[j, 0] * fs0 + sl[j, 1] * fs1 + sl[j, 2] * fs2)
        )
        out[j] = tau + armature[j] * qddot[j] + damping[j] * qdot[j]


@_jit
def _inertia_times(rot, inertia_local, j, v0, v1, v2):  # type: ignore[no-untyped-def]
    """``R_j I_j R_j^T v`` (base frame) for joint frame ``j``'s composite body."""
    l0 = rot[j, 0, 0] * v0 + rot[j, 1, 0] * v1 + rot[j, 2, 0] * v2
    l1 = rot[j, 0, 1] * v0 + rot[j, 1, 1] * v1 + rot[j, 2, 1] * v2
    l2 = rot[j, 0, 2] * v0 + rot[j, 1, 2] * v1 + rot[j, 2, 2] * v2
    i0 = inertia_local[j, 0, 0] * l0 + inertia_local[j, 0, 1] * l1 + inertia_local[j, 0, 2] * l2
    i1 = inertia_local[j, 1, 0] * l0 + inertia_local[j, 1, 1] * l1 + inertia_local[j, 1, 2] * l2
    i2 = inertia_local[j, 2, 0] * l0 + inertia_local[j, 2, 1] * l1 + inertia_local[j, 2, 2] * l2
    return (
        rot[j, 0, 0] * i0 + rot[j, 0, 1] * i1 + rot[j, 0, 2] * i2,
        rot[j, 1, 0] * i0 + rot[j, 1, 1] * i1 + rot[j, 1, 2] * i2,
        rot[j, 2, 0] * i0 + rot[j, 2, 1] * i1 + rot[j, 2, 2] * i2,
    )


@_jit
def _accel(k, b, qdot, err, sd, sdd, s, kp2, out, joints):  # type: ignore[no-untyped-def]
    """``qddot = J^-1 (a_ref - Jdot qdot)`` at the frames of ``k`` (PathTracker._accel)."""
    (
        _p0,
        _p1,
        _p2,
        _tc,
        _sr,
        _sp,
        _ks,
        _kw,
        _wo,
        _centre,
        a_vec,
        b_vec,
        _rd,
        rot,
        org,
        tip,
        _tip_rot,
        _wrist,
        jinv,
        _scratch,
        vec6,
    ) = k
    jdq, rhs = vec6[1], vec6[2]
    _jdot_qdot(rot, org, tip, qdot, jdq, joints)
    cq, sq = math.cos(s), math.sin(s)
    sd2 = sd * sd
    ua = -sq * sdd - cq * sd2
    ub = cq * sdd - sq * sd2
    for i in range(3):
        rhs[i] = (ua * a_vec[i, b] + ub * b_vec[i, b] - kp2 * err[i]) - jdq[i]
        rhs[3 + i] = -kp2 * err[3 + i] - jdq[3 + i]
    for i in range(6):
        v = 0.0
        for j in range(6):
            v += jinv[i, j] * rhs[j]
        out[i] = v


@_jit
def advance_exact(  # type: ignore[no-untyped-def]
    consts,
    paths,
    rate_args,
    h,
    n_substeps,
    kp,
    bound,
    error_limit,
    displacement_factor,
    active,
    state,
    metrics,
    failed,
    ramp_now,
):
    """One control step of every active sub-env (PathTracker.advance with the env's blended, ramped command).

    Args:
        consts: model constants ``(p0, p1, p2, tc, site_rot, site_pos, ks, kw, wrist_off, mass,
            com_local, inertia_local, minus_g, armature, damping)``.
        paths: ``(centre, a_vec, b_vec, rot_base_tip)``, batch last.
        rate_args: ``(t0, c0, dc, duration, ramp_time, ramp)``: the command blend ``c0 + dc (t - t0)`` and the ramp.
        state: ``(time, q, qdot, qddot, tau, s, sd, sdd, det, err, power, tip, wrist_axis)``, updated in place.
        metrics: ``(peak_speed, peak_speed_joint, peak_torque, peak_torque_joint, work, max_err, min_det,
            min_wrist, joint_peak_speeds, joint_peak_torques, interval_speeds, interval_torques, abs_speeds, abs_torques)``, in place.
        failed: (B,) set where a sub-env's step failed (it keeps its last good sample).
        ramp_now: (B,) the ramp factor at each active sub-env's latest sample time (its observation).
    """
    (
        p0,
        p1,
        p2,
        tc,
        site_rot,
        site_pos,
        ks,
        kw,
        wrist_off,
        mass,
        com_local,
        inertia_local,
        minus_g,
        armature,
        damping,
    ) = consts
    centre, a_vec, b_vec, rd = paths
    t0s, c0s, dcs, durations, ramp_times, ramp = rate_args
    (time_s, q_st, qdot_st, qddot_st, tau_st, s_st, sd_st, sdd_st, det_st, err_st, power_st, tip_st, wrist_st) = state
    (pk_v, pk_vj, pk_t, pk_tj, work, max_err, min_det, min_wr, jp_v, jp_t, iv_v, iv_t, abs_v, abs_t) = metrics
    n = q_st.shape[0]
    kp2 = kp * kp
    half_h, h2_8, h2_6, h2_3 = 0.5 * h, 0.125 * h * h, h * h / 6.0, h * h / 3.0
    rot = np.empty((n, 3, 3))
    org = np.empty((n, 3))
    tip = np.empty(3)
    tip_rot = np.empty((3, 3))
    wrist = np.empty(3)
    jinv = np.empty((6, 6))
    k = (
        p0,
        p1,
        p2,
        tc,
        site_rot,
        site_pos,
        ks,
        kw,
        wrist_off,
        centre,
        a_vec,
        b_vec,
        rd,
        rot,
        org,
        tip,
        tip_rot,
        wrist,
        jinv,
        np.empty((3, 3, 3)),
        np.empty((3, 6)),
    )
    joints = np.empty((4, n, 3))
    q = np.empty(n)
    f1 = np.empty(n)
    g1 = np.empty(n)
    y = np.empty(n)
    f_mid = np.empty(n)
    g_mid = np.empty(n)
    q_next = np.empty(n)
    f_end = np.empty(n)
    g_end = np.empty(n)
    err = np.empty(6)
    tau = np.empty(n)
    for b in range(q_st.shape[1]):
        if not active[b]:
            continue
        t0, c0, dc, duration, ramp_time = t0s[b], c0s[b], dcs[b], durations[b], ramp_times[b]
        for i in range(n):
            q[i], f1[i], g1[i] = q_st[i, b], qdot_st[i, b], qddot_st[i, b]
        # The boundary sample (PathTracker._boundary_sample): the torques just after qddot* jumps.
        sdd0 = _rate(t0, t0, c0, dc, duration, ramp_time, ramp)[1]
        jump = sdd0 - sdd_st[b]
        if jump != 0.0:
            _rates(q, s_st[b], sd_st[b], kp, k, b, f_mid, err)  # the sample's frames and J^-1 (f_mid: scratch)
            cq, sq = math.cos(s_st[b]), math.sin(s_st[b])
            ua, ub = -sq * jump - cq * 0.0, cq * jump - sq * 0.0
            dx0, dx1, dx2 = (
                ua * a_vec[0, b] + ub * b_vec[0, b],
                ua * a_vec[1, b] + ub * b_vec[1, b],
                ua * a_vec[2, b] + ub * b_vec[2, b],
            )
            for i in range(n):
                g1[i] += jinv[i, 0] * dx0 + jinv[i, 1] * dx1 + jinv[i, 2] * dx2
            _rne(rot, org, f1, g1, mass, com_local, inertia_local, minus_g, armature, damping, tau, joints)
            power = 0.0
            peak = -1.0
            arg = 0
            for i in range(n):
                power += abs(tau[i] * f1[i])
                a = abs(tau[i])
                if a > peak:
                    peak, arg = a, i
                abs_t[i, b] = a
                jp_t[i, b] = max(jp_t[i, b], a)
                iv_t[i, b] = max(iv_t[i, b], a)
            if peak > pk_t[b]:
                pk_t[b], pk_tj[b] = peak, arg
            power_st[b] = power
        s, sd, det0 = s_st[b], sd_st[b], det_st[b]
        rate_start = 0.0
        for i in range(n):
            rate_start += f1[i] * f1[i]
        rate_start = math.sqrt(rate_start)
        for step in range(1, n_substeps + 1):
            t_end = t0 + step * h
            sd_mid, sdd_mid = _rate(t_end - 0.5 * h, t0, c0, dc, duration, ramp_time, ramp)
            sd_end, sdd_end = _rate(t_end, t0, c0, dc, duration, ramp_time, ramp)
            s_mid = s + 0.25 * h * (sd + sd_mid)
            s_end = s + h / 6.0 * (sd + 4.0 * sd_mid + sd_end)
            for i in range(n):
                y[i] = q[i] + f1[i] * half_h + g1[i] * h2_8
            det_mid = _rates(y, s_mid, sd_mid, kp, k, b, f_mid, err)
            _accel(k, b, f_mid, err, sd_mid, sdd_mid, s_mid, kp2, g_mid, joints)
            e2 = 0.0
            for i in range(n):
                e2 += (g_mid[i] - g1[i]) * (g_mid[i] - g1[i])
                q_next[i] = q[i] + f1[i] * h + (g1[i] + g_mid[i] * 2.0) * h2_6
            error_rad = h2_3 * math.sqrt(e2)
            det_end = _rates(q_next, s_end, sd_end, kp, k, b, f_end, err)
            m2 = 0.0
            r2 = 0.0
            fm2 = 0.0
            peak_v = -1.0
            arg_v = 0
            for i in range(n):
                m2 += (q_next[i] - q[i]) * (q_next[i] - q[i])
                r2 += f_end[i] * f_end[i]
                fm2 += f_mid[i] * f_mid[i]
                a = abs(f_end[i])
                if not a <= peak_v:  # NaN too: the check below fails then
                    peak_v, arg_v = a, i
            moved_rad, rate_end = math.sqrt(m2), math.sqrt(r2)
            allowed_rad = h * min(displacement_factor * max(max(rate_start, math.sqrt(fm2)), rate_end), bound)
            if (
                not (error_rad <= error_limit and moved_rad <= allowed_rad)
                or det_mid * det0 <= 0.0
                or det_end * det0 <= 0.0
                or not peak_v <= bound
            ):
                failed[b] = True
                break
            # The sample (PathTracker._sample) at the end of the inner step.
            _accel(k, b, f_end, err, sd_end, sdd_end, s_end, kp2, g_end, joints)
            _rne(rot, org, f_end, g_end, mass, com_local, inertia_local, minus_g, armature, damping, tau, joints)
            power = 0.0
            peak_t = -1.0
            arg_t = 0
            for i in range(n):
                power += abs(tau[i] * f_end[i])
                a = abs(tau[i])
                if a > peak_t:
                    peak_t, arg_t = a, i
            work[b] += 0.5 * (t_end - time_s[b]) * (power + power_st[b])
            if peak_v > pk_v[b]:
                pk_v[b], pk_vj[b] = peak_v, arg_v
            if peak_t > pk_t[b]:
                pk_t[b], pk_tj[b] = peak_t, arg_t
            for i in range(n):
                a_v, a_t = abs(f_end[i]), abs(tau[i])
                jp_v[i, b] = max(jp_v[i, b], a_v)
                iv_v[i, b] = max(iv_v[i, b], a_v)
                jp_t[i, b] = max(jp_t[i, b], a_t)
                iv_t[i, b] = max(iv_t[i, b], a_t)
                abs_v[i, b], abs_t[i, b] = a_v, a_t
                q_st[i, b], qdot_st[i, b], qddot_st[i, b], tau_st[i, b] = q_next[i], f_end[i], g_end[i], tau[i]
            error = math.sqrt(err[0] * err[0] + err[1] * err[1] + err[2] * err[2])
            if error > max_err[b]:
                max_err[b] = error
            if abs(det_end) < min_det[b]:
                min_det[b] = abs(det_end)
            wrist_axis = math.hypot(wrist[0], wrist[1])
            if wrist_axis < min_wr[b]:
                min_wr[b] = wrist_axis
            wrist_st[b] = wrist_axis
            time_s[b], s_st[b], sd_st[b], sdd_st[b], det_st[b] = t_end, s_end, sd_end, sdd_end, det_end
            err_st[b], power_st[b] = error, power
            for i in range(3):
                tip_st[i, b] = tip[i]
            for i in range(n):
                q[i], f1[i], g1[i] = q_next[i], f_end[i], g_end[i]
            s, sd, det0, rate_start = s_end, sd_end, det_end, rate_end
        ramp_now[b] = _quintic(time_s[b], duration, ramp_time)[0] if ramp else 1.0


@_jit
def _excess(running: float, peaks, limits, smallest: float, b: int) -> float:  # type: ignore[no-untyped-def]
    """PA10CircleTrackingEnv._interval_excess: ``max(0, max_i peak_i / limit_i - 1)``, 0 below every limit."""
    if not running > smallest:
        return 0.0
    worst = peaks[0, b] / limits[0, b]
    for i in range(1, peaks.shape[0]):
        ratio = peaks[i, b] / limits[i, b]
        if ratio > worst:
            worst = ratio
    excess = worst - 1.0
    return excess if excess > 0.0 else 0.0


@_jit
def _exceeds(peak: float, joint_peaks, limits, smallest: float, b: int) -> bool:  # type: ignore[no-untyped-def]
    """PA10CircleTrackingEnv._exceeds: whether a per-joint running peak passed its limit."""
    if not peak > smallest:
        return False
    for i in range(joint_peaks.shape[0]):
        if joint_peaks[i, b] > limits[i, b]:
            return True
    return False


@_jit
def finish_step(  # type: ignore[no-untyped-def]
    stepped, singular, state, metrics, task, settings, step_inputs, flags, terminated, rewards, terms, floats, obs
):
    """The single env's step after ``advance`` for every sub-env: limits, end, reward, cost, observation, info values.

    Sub-envs not ``stepped`` (reset at this step) get the reset's values: no flags, no end, reward
    and cost 0. Everything is written into the output arrays (batch last).

    Args:
        state: ``(time, q, qdot, q*, q*dot, det, tracking_error, wrist_axis)``.
        metrics: ``(peak_speed, peak_torque, work, max_err, min_det, min_wrist, joint_peak_speeds,
            joint_peak_torques, interval_speeds, interval_torques)``.
        task: ``(start_phase, duration, max_steps, speed_limits, torque_limits, min_speed_limit,
            min_torque_limit, max_tracking_error)``, per sub-env.
        settings: ``(joint_low, joint_high, position_limits, limits_terminate, w_distance, w_torque,
            w_work, w_speed, violation_penalty, command_scale, det_scale, mm_per_m)``.
        step_inputs: ``(steps, command, ramp_now, step_distance, distance, speed_m_per_rad, peak_torque0, work0, peak_speed0)``.
        flags: (5, B) bool out, the LIMIT_FLAGS; terminated (B,) out; rewards (B,) out;
        terms: (5, B) out, the reward terms; floats: (17, B) out, the info's float values in
            PA10CircleTrackingVectorEnv's order; obs: (23, B) out, the float64 observations.
    """
    time_s, q, qdot, s, sd, det, error, wrist = state
    pk_v, pk_t, work, max_err, min_det, min_wr, jp_v, jp_t, iv_v, iv_t = metrics
    start_phase, duration, max_steps, speed_lim, torque_lim, min_speed, min_torque, max_err_lim = task
    low, high, position_limits, limits_terminate, w_d, w_t, w_w, w_s, penalty, command_scale, det_scale, mm_per_m = (
        settings
    )
    steps, command, ramp_now, step_distance, distance, speed_per_rad, peak_t0, work0, peak_v0 = step_inputs
    n = q.shape[0]
    for b in range(q.shape[1]):
        cost_t = 0.0
        cost_s = 0.0
        if stepped[b]:
            speed_flag = _exceeds(pk_v[b], jp_v, speed_lim, min_speed[b], b)
            torque_flag = _exceeds(pk_t[b], jp_t, torque_lim, min_torque[b], b)
            position_flag = False
            if position_limits:
                for i in range(n):
                    if q[i, b] < low[i] or q[i, b] > high[i]:
                        position_flag = True
            error_flag = max_err[b] > max_err_lim[b]
            violated = singular[b] or position_flag or error_flag
            if limits_terminate:
                violated = violated or speed_flag or torque_flag
            terminated[b] = violated or steps[b] >= max_steps[b]
            flags[0, b], flags[1, b], flags[2, b], flags[3, b], flags[4, b] = (
                singular[b],
                speed_flag,
                torque_flag,
                position_flag,
                error_flag,
            )
            distance_reward = w_d * step_distance[b]
            torque_cost = w_t * (pk_t[b] - peak_t0[b])
            work_cost = w_w * (work[b] - work0[b])
            speed_cost = w_s * (pk_v[b] - peak_v0[b])
            violation_cost = penalty if violated else 0.0
            rewards[b] = distance_reward - torque_cost - work_cost - speed_cost - violation_cost
            terms[0, b], terms[1, b], terms[2, b], terms[3, b], terms[4, b] = (
                distance_reward,
                -torque_cost,
                -work_cost,
                -speed_cost,
                -violation_cost,
            )
            cost_s = _excess(pk_v[b], iv_v, speed_lim, min_speed[b], b)
            cost_t = _excess(pk_t[b], iv_t, torque_lim, min_torque[b], b)
        else:
            terminated[b] = False
            rewards[b] = 0.0
            for i in range(5):
                flags[i, b] = False
                terms[i, b] = 0.0
        t = time_s[b]
        for i in range(n):
            obs[i, b] = q[i, b]
            obs[n + i, b] = qdot[i, b]
        obs[12, b] = math.cos(s[b])
        obs[13, b] = math.sin(s[b])
        obs[14, b] = (s[b] - start_phase[b]) / (2.0 * math.pi)
        obs[15, b] = det[b] / det_scale
        obs[16, b] = max(duration[b] - t, 0.0) / duration[b]
        obs[17, b] = ramp_now[b]
        obs[18, b] = command[b] / command_scale
        obs[19, b] = pk_v[b]
        obs[20, b] = pk_t[b]
        obs[21, b] = error[b] * mm_per_m
        obs[22, b] = work[b]
        values = (
            t, s[b], sd[b], speed_per_rad[b] * sd[b], command[b], det[b], distance[b], pk_v[b], pk_t[b], work[b],
            max_err[b], min_det[b], wrist[b], min_wr[b], cost_t + cost_s, cost_t, cost_s,
        )  # fmt: skip
        for i in range(17):
            floats[i, b] = values[i]
