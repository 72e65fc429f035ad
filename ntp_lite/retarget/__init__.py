"""Human motion -> robot trajectories: scaling, per-frame IK, whole-trajectory optimisation, obs-only episodes.

1. :func:`scale_targets`: GMR-style per-segment scaling of a :class:`~ntp_lite.motion.MotionClip` to the robot
   (legs and root by s_leg from median bone lengths, lateral hip offset, torso / upper-arm / forearm factors,
   ground at the toe-pitch height), resampled to 50 Hz.
2. :meth:`Retargeter.per_frame_ik`: damped least squares per frame, warm-started from the previous frame.
3. :meth:`Retargeter.optimize`: the paper's trajectory optimisation, Gauss-Newton / Levenberg-Marquardt over
   the stacked trajectory (q_t, qdot_t) with a banded normal matrix (``scipy.linalg.solveh_banded``):

       min  sum_t sum_k w_k |FK_k(q_t) - p_k,t|^2  + orientation terms + foot contact terms
            + lam_q |q_t - q_nom|^2 + lam_v |qdot_t|^2 + lam_a |qdot_t+1 - qdot_t|^2 / dt^2
       s.t. q_t+1 = q_t (+) dt (qdot_t+1 + qdot_t) / 2        (trapezoidal integration, a weight-1e6 residual)
            q_min <= q_t <= q_max, |qdot_t| <= qdot_max        (hinge penalties with a margin, then checked)

   in **reduced coordinates** (floating base + the 20 actuated joints): Pinocchio's MJCF parser drops the
   tarsus = c0 - knee equality, so :meth:`Retargeter.expand` writes the tarsus and Jacobians fold
   J_knee <- J_knee - J_tarsus. Limits come from MuJoCo's ``jnt_range`` (``ntp_lite.pinocchio_io``).
4. :func:`observations`: the observation (``ntp_lite.layout``) from the retargeted kinematics, and :func:`run` /
   :func:`run_cli` write obs-only episodes through ``ntp_lite.dataset.generate`` with the cost filter.

Keypoint error = distance between a robot point and its scaled human target, over the 10 tracked points (hips,
ankles -> toe-pitch joints, shoulders, elbows, wrists -> hand sites) and valid frames.
"""

# the targets (scaling), the solver and its numerics, what its trajectories look like (observations, rendering) and
# the stage; the package re-exports them
from ntp_lite.retarget.numerics import (  # noqa: F401
    block_tridiag_solve,
    limit_blas_threads,
    robust_rho,
    robust_weights,
)
from ntp_lite.retarget.observe import (  # noqa: F401
    mujoco_qpos,
    observations,
    render_trajectory,
)
from ntp_lite.retarget.solver import (  # noqa: F401
    RetargetConfig,
    Retargeter,
    RetargetResult,
)
from ntp_lite.retarget.stage import (  # noqa: F401
    RetargetRunConfig,
    add_cli_arguments,
    keep_clip,
    make_episode_from,
    run,
    run_cli,
    summarize,
)
from ntp_lite.retarget.targets import (  # noqa: F401
    ARM_POINTS,
    LEG_POINTS,
    TOE_HEIGHT,
    TRACKED,
    VELOCITY_LIMITS,
    RetargetError,
    Targets,
    scale_targets,
    time_scale_clip,
)
