"""Numerical tolerances, in one place (SI units).

Kernel modules import this; it imports nothing of the project.
"""

#: Slack on joint-limit checks so that configurations on a limit count as inside (rad).
JOINT_LIMIT_SLACK = 1e-9

#: Slack on the reach checks of inverse kinematics (m).
REACH_SLACK = 1e-12

#: Below this manipulability (|det J|, m^3) joint_velocity switches to damped least squares.
#: About 4 % of its value at the home pose q = 0 (L1^2 L2 = 2.46e-3 m^3 for the Omni).
DLS_MANIPULABILITY = 1e-4

#: Largest damping factor of damped least squares (m), reached at zero manipulability.
DLS_MAX_DAMPING = 0.01

#: A configuration counts as near the elbow singularity (theta3 = theta2 +- pi/2) within this
#: angle (rad), and near the axis singularity (tip on the theta1 axis) within this radius (m).
NEAR_ELBOW_SINGULAR = 0.1
NEAR_AXIS_SINGULAR = 0.01
