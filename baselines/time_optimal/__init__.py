"""Time-optimal speed profiles along the env's path (toppra): the ceiling for every policy.

The tip path fixes the joint path ``q(q*)`` (IK continuation, :func:`nm_gym.path.joint_path`,
along the env's own path from its start pose: any shape, closest approach to P and start
phase; :meth:`TimeOptimal.from_params`); only the speed along it is free. Time-optimal path parameterization (TOPP-RA, Pham & Pham
2018, via ``toppra``) finds the fastest rest-to-rest speed profile ``qdot*(q*)`` under

* joint speed caps ``|qdot_i| = |dq_i/dq*| qdot* <= v_i`` (rad/s),
* joint torque caps ``|tau_i| <= tau_i_max`` (N m), with ``tau`` from MuJoCo inverse
  dynamics of the env's model,
* the env's command range ``0 <= qdot* <= max_path_rate``.

:class:`TimeOptimal` answers the two questions the comparison needs:
:meth:`TimeOptimal.min_time` (shortest time for a distance) and :meth:`TimeOptimal.ceiling`
(largest distance in the episode's duration). :class:`TimeOptimalPolicy` plays a plan in
the env (``ramp=False``) with SB3's ``predict``; :func:`run_plan` runs one episode of it.

Two kinds of plan (``TimeOptimal(control_dt_s=...)``):

* continuous (``control_dt_s=None``): toppra on a fine uniform grid, the time-optimal
  profile of the continuous-time problem, the ceiling proper.
* aligned to the env's control step (default, 0.05 s): re-solved on the grid of its own
  positions at the control instants, so its acceleration is constant over each control
  step as the env's command blend makes it. Played in the env it keeps torque caps
  within about 0.5 % (the continuous plan overshoots them by about 5 %, because the env
  applies the step's average acceleration); it is 0.3 % (torque caps) to 2 % (speed
  caps near the singularity) slower.

With speed caps alone the plan changes speed abruptly (unbounded acceleration) at the
rest-to-rest ends; the env's blend bounds it in execution, so the executed peak torque
can be far below the planned one there.

The env's start/stop ramps bound every policy's path rate by ``rho(t) max_path_rate``;
:mod:`.ramp` plans under that bound too (:func:`ramp_aware_ceiling`, TO-3r: the fair
ceiling) and :class:`RampedTimeOptimalPolicy` plays such a plan with the ramps on.

Modules, one per part (as toppra keeps one file per constraint): :mod:`.caps`,
:mod:`.joint_path`, :mod:`.constraints`, :mod:`.planner`, :mod:`.policy`, :mod:`.ramp` and
the command line :mod:`.command` (``python -m nm_gym.baselines.time_optimal``).
"""

from __future__ import annotations

from nm_gym.baselines.time_optimal.caps import Caps
from nm_gym.baselines.time_optimal.command import main
from nm_gym.baselines.time_optimal.constraints import (
    IntervalJointVelocityConstraint,
    IntervalPathRateConstraint,
    PathRateConstraint,
)
from nm_gym.baselines.time_optimal.joint_path import PeriodicJointPath
from nm_gym.baselines.time_optimal.planner import (
    DEFAULT_ALIGN_ITERATIONS,
    DEFAULT_GRID_STEP_RAD,
    DEFAULT_LAP_SAMPLES,
    TimeOptimal,
    TimeOptimalPlan,
)
from nm_gym.baselines.time_optimal.policy import (
    LOOKAHEADS,
    RampedTimeOptimalPolicy,
    TimeOptimalPolicy,
    run_plan,
    run_ramped_plan,
)
from nm_gym.baselines.time_optimal.ramp import (
    RampAwareCeiling,
    RampAwarePlan,
    ramp_aware_ceiling,
    ramp_aware_ceiling_plan,
)

__all__ = [
    "DEFAULT_ALIGN_ITERATIONS",
    "DEFAULT_GRID_STEP_RAD",
    "DEFAULT_LAP_SAMPLES",
    "LOOKAHEADS",
    "Caps",
    "IntervalJointVelocityConstraint",
    "IntervalPathRateConstraint",
    "PathRateConstraint",
    "PeriodicJointPath",
    "RampAwareCeiling",
    "RampAwarePlan",
    "RampedTimeOptimalPolicy",
    "TimeOptimal",
    "TimeOptimalPlan",
    "TimeOptimalPolicy",
    "main",
    "ramp_aware_ceiling",
    "ramp_aware_ceiling_plan",
    "run_plan",
    "run_ramped_plan",
]
