"""numba kernel of the servo's per-step bookkeeping: the optional compiled path of :class:`~nm_gym.physics.ServoTracker`.

Where numba is installed (the ``fast`` extra), :meth:`ServoTracker._simulate` hands MuJoCo's
rollout to :func:`servo_samples` instead of its dozen numpy calls on (6, 6) arrays, each of
which costs more in call overhead than in arithmetic. The kernel makes the same IEEE
operations in the same order (no ``fastmath``: no contraction into fused multiply-adds), and
a maximum over exact values does not depend on its order, so its numbers are the numpy
path's to the bit (tests/test_physics.py holds both paths to each other).
"""

from __future__ import annotations

import numba

_jit = numba.njit(cache=True, fastmath=False, nogil=True)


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
