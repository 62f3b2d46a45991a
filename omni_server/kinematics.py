"""PHANToM OMNI kinematics: the seed paper's equations 2-20 as numba kernels, with a checked API.

Frame and units: the paper's base frame (the OpenHaptics device frame: Y up, Z toward the user,
origin at the SCC point C of the paper's Fig. 1), metres, radians, newtons. Joint angles are the
paper's theta1..theta3; theta3 is absolute (measured from the vertical), as OpenHaptics reports it.

Two layers:

* private kernels (``_fk``, ``_jac``, ... and the ``*_into`` kernels the servo loop calls) that take
  a flat parameter vector ``arm.params`` and never validate;
* public functions (``forward``, ``inverse``, ...) that accept ``(3,)`` or ``(N, 3)`` input, check it
  once, and return float64 arrays of the matching batch shape.

Admissible joint space: the joint limits (waist, shoulder, and the elbow measured relative,
theta3 - theta2, as in the ROS URDF) intersected with L1 c2 + L2 s3 > 0 (tip in front of the
theta1 axis). The paper's inverse (eqs. 4-13) is exact there and only there.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import tolerances as tol
from .arm import OMNI, Arm  # noqa: F401  (the kernels' arm, and the API's)
from .errors import UnreachableError
from .words import Layout, f8

#: ``Arm.params``, the flat float64 vector every kernel takes.
ARM_PARAMS = Layout("ArmParams",
                    f8("l1", "upper arm (m)"), f8("l2", "forearm (m)"), f8("l3", "base offset (m)"), f8("a", "base offset (m)"),
                    f8("waist_min", "rad"), f8("waist_max", "rad"), f8("shoulder_min", "rad"), f8("shoulder_max", "rad"),
                    f8("elbow_min", "theta3 - theta2 (rad)"), f8("elbow_max", "theta3 - theta2 (rad)"))  # fmt: skip
AP = ARM_PARAMS.at
N_PARAMS = ARM_PARAMS.size

# Status codes of the inverse kernel; ``IK_REASONS`` gives their words.
IK_OK = 0
IK_NONFINITE = 1
IK_OUT_OF_REACH = 2
IK_JOINT_LIMITS = 3
IK_OTHER_BRANCH = 4
IK_REASONS = {
    IK_NONFINITE: "coordinates are not finite",
    IK_OUT_OF_REACH: "farther from the shoulder than L1 + L2 can reach (or exactly at the shoulder)",
    IK_JOINT_LIMITS: "every configuration reaching it is outside the joint limits",
    IK_OTHER_BRANCH: (
        "reachable only on the branch the paper's inverse does not cover "
        "(tip behind the theta1 axis, L1 c2 + L2 s3 < 0, or elbow folded past theta3 - theta2 = +-pi/2)"
    ),
}




# --------------------------------------------------------------------------------------------
# Kernels. Scalar helpers return tuples so that batch loops stay free of temporary arrays.
# --------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _sincos(a):
    """(sin a, cos a) from one tangent of the half angle: a third cheaper than math.sin + math.cos,
    and within a few ulp of them."""
    t = math.tan(0.5 * a)
    d = 1.0 / (1.0 + t * t)
    return 2.0 * t * d, (1.0 - t * t) * d


@njit(cache=True, nogil=True, inline="always")
def _fk(t1, t2, t3, p):
    """Eq. 2: tip position (m) of joint angles (rad)."""
    s1, c1 = _sincos(t1)
    s2, c2 = _sincos(t2)
    s3, c3 = _sincos(t3)
    reach = p[AP.l1] * c2 + p[AP.l2] * s3
    return (
        -s1 * reach,
        p[AP.l3] - p[AP.l2] * c3 + p[AP.l1] * s2,
        -(p[AP.l1] + p[AP.a]) + c1 * reach,
    )


@njit(cache=True, nogil=True, inline="always")
def _jac(t1, t2, t3, p):
    """Eq. 15: the Jacobian d(x, y, z)/d(theta1, theta2, theta3), row-major 9-tuple (m/rad)."""
    L1, L2 = p[AP.l1], p[AP.l2]
    s1, c1 = _sincos(t1)
    s2, c2 = _sincos(t2)
    s3, c3 = _sincos(t3)
    return (
        -(L1 * c1 * c2 + L2 * s3 * c1), L1 * s1 * s2, -L2 * c3 * s1,
        0.0, L1 * c2, L2 * s3,
        -L1 * c2 * s1 - L2 * s3 * s1, -L1 * s2 * c1, L2 * c3 * c1,
    )  # fmt: skip


@njit(cache=True, nogil=True, inline="always")
def _det(t2, t3, p):
    """Eq. 18, as printed: det J (m^3). Equal to -L1 L2 (L1 c2 + L2 s3) cos(theta2 - theta3)."""
    L1, L2 = p[AP.l1], p[AP.l2]
    s2, c2 = _sincos(t2)
    s3, c3 = _sincos(t3)
    d = -L2 * s2 * c3 * c3 + L2 * s3 * c2 * c3
    return -L1 * L2 * (L1 * c2 * s2 * s3 + L1 * c2 * c2 * c3 + L2 * s2 + d)


@njit(cache=True, nogil=True)
def fk_tuple(q, p):
    """Eq. 2 as a tuple: q (3,) rad -> (x, y, z) m, for kernels with no spare array."""
    return _fk(q[0], q[1], q[2], p)


@njit(cache=True, nogil=True)
def fk_into(q, p, x):
    """Eq. 2 in place: q (3,) rad -> x (3,) m."""
    x[0], x[1], x[2] = _fk(q[0], q[1], q[2], p)


@njit(cache=True, nogil=True)
def jacobian_into(q, p, J):
    """Eq. 15 in place: q (3,) rad -> J (3, 3) m/rad."""
    j = _jac(q[0], q[1], q[2], p)
    for r in range(3):
        for c in range(3):
            J[r, c] = j[3 * r + c]


@njit(cache=True, nogil=True)
def torques_into(J, F, tau):
    """Eq. 19 in place: tau = J^T F. J (3, 3) m/rad, F (3,) N -> tau (3,) N m."""
    for c in range(3):
        tau[c] = J[0, c] * F[0] + J[1, c] * F[1] + J[2, c] * F[2]


#: Where a device's base frame sits in the scene: ``x_scene = R x + origin``. A flat vector as
#: the servo loop takes it (``base_pose``); the identity for a device at the scene's origin.
BASE_POSE = Layout("BasePose", f8("rotation", "R, row-major", 9), f8("origin", "m", 3))
BP = BASE_POSE.at


def base_pose(position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """(12,) a base pose (BASE_POSE): turned ``yaw`` rad about the scene's Y axis (up), its origin
    at ``position`` (3,) m."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = np.zeros(BASE_POSE.size)
    out[BP.rotation : BP.rotation + 9] = (c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    out[BP.origin : BP.origin + 3] = position
    return out


def to_scene(pose: np.ndarray, x) -> np.ndarray:
    """Points (..., 3) m from a base frame to the scene's, by ``pose`` (BASE_POSE)."""
    R = pose[BP.rotation : BP.rotation + 9].reshape(3, 3)
    return np.asarray(x, dtype=np.float64) @ R.T + pose[BP.origin : BP.origin + 3]


def to_base(pose: np.ndarray, x) -> np.ndarray:
    """Points (..., 3) m from the scene's frame to a base frame: ``to_scene``'s inverse."""
    R = pose[BP.rotation : BP.rotation + 9].reshape(3, 3)
    return (np.asarray(x, dtype=np.float64) - pose[BP.origin : BP.origin + 3]) @ R


@njit(cache=True, nogil=True)
def to_scene_into(pose, x, J):
    """The tip x (3,) m and the Jacobian J (3, 3) m/rad from the base frame to the scene's, in
    place, by ``pose`` (BASE_POSE): x <- R x + origin, J <- R J. Then J qdot is the scene-frame
    velocity and eq. 19's J^T F takes a scene-frame force (J^T R^T F: the same torques as the
    base-frame force R^T F). |det J| (eq. 20) is unchanged."""
    R = pose[BP.rotation : BP.rotation + 9]
    x0, x1, x2 = x[0], x[1], x[2]
    for r in range(3):
        x[r] = R[3 * r] * x0 + R[3 * r + 1] * x1 + R[3 * r + 2] * x2 + pose[BP.origin + r]
    for c in range(3):
        j0, j1, j2 = J[0, c], J[1, c], J[2, c]
        for r in range(3):
            J[r, c] = R[3 * r] * j0 + R[3 * r + 1] * j1 + R[3 * r + 2] * j2


@njit(cache=True, nogil=True)
def tick_into(q, F, p, x, J, tau):
    """The per-tick kinematics of the servo loop: eqs. 2, 15 and 19 on preallocated arrays."""
    fk_into(q, p, x)
    jacobian_into(q, p, J)
    torques_into(J, F, tau)


@njit(cache=True, nogil=True)
def _forward_batch(Q, p, X):
    """Eq. 2 over a batch: Q (N, 3) rad -> X (N, 3) m, in place."""
    for i in range(Q.shape[0]):
        X[i, 0], X[i, 1], X[i, 2] = _fk(Q[i, 0], Q[i, 1], Q[i, 2], p)


@njit(cache=True, nogil=True)
def _jacobian_batch(Q, p, J):
    """Eq. 15 over a batch: Q (N, 3) rad -> J (N, 3, 3) m/rad, in place."""
    for i in range(Q.shape[0]):
        jacobian_into(Q[i], p, J[i])


@njit(cache=True, nogil=True)
def _forward_jacobian_batch(Q, p, X, J):
    """Eqs. 2 and 15 over a batch: Q (N, 3) rad -> X (N, 3) m and J (N, 3, 3) m/rad, in place.

    One pass shares the trigonometry between the two; the three libm tangents of ``_sincos`` are
    four fifths of its time, the stores the rest. X is bit for bit ``_fk``'s.
    """
    L1, L2, L3, L4 = p[AP.l1], p[AP.l2], p[AP.l3], p[AP.l1] + p[AP.a]
    for i in range(Q.shape[0]):
        s1, c1 = _sincos(Q[i, 0])
        s2, c2 = _sincos(Q[i, 1])
        s3, c3 = _sincos(Q[i, 2])
        reach = L1 * c2 + L2 * s3
        X[i, 0] = -s1 * reach
        X[i, 1] = L3 - L2 * c3 + L1 * s2
        X[i, 2] = -L4 + c1 * reach
        J[i, 0, 0] = -c1 * reach
        J[i, 0, 1] = L1 * s1 * s2
        J[i, 0, 2] = -L2 * c3 * s1
        J[i, 1, 0] = 0.0
        J[i, 1, 1] = L1 * c2
        J[i, 1, 2] = L2 * s3
        J[i, 2, 0] = -s1 * reach
        J[i, 2, 1] = -L1 * s2 * c1
        J[i, 2, 2] = L2 * c3 * c1


@njit(cache=True, nogil=True)
def _det_batch(Q, p, out):
    for i in range(Q.shape[0]):
        out[i] = _det(Q[i, 1], Q[i, 2], p)


@njit(cache=True, nogil=True)
def _tip_velocity_batch(Q, Qd, p, Xd):
    for i in range(Q.shape[0]):
        j = _jac(Q[i, 0], Q[i, 1], Q[i, 2], p)
        for r in range(3):
            Xd[i, r] = j[3 * r] * Qd[i, 0] + j[3 * r + 1] * Qd[i, 1] + j[3 * r + 2] * Qd[i, 2]


@njit(cache=True, nogil=True)
def _torques_batch(Q, F, p, T):
    for i in range(Q.shape[0]):
        j = _jac(Q[i, 0], Q[i, 1], Q[i, 2], p)
        for c in range(3):
            T[i, c] = j[c] * F[i, 0] + j[3 + c] * F[i, 1] + j[6 + c] * F[i, 2]


@njit(cache=True, nogil=True)
def _wrap(a):
    """Angle to (-pi, pi]."""
    return a - 2.0 * math.pi * math.floor((a + math.pi) / (2.0 * math.pi))


@njit(cache=True, nogil=True)
def _within_limits(t1, t2, t3, p):
    s = tol.JOINT_LIMIT_SLACK
    e = _wrap(t3 - t2)
    return (
        p[AP.waist_min] - s <= t1 <= p[AP.waist_max] + s
        and p[AP.shoulder_min] - s <= t2 <= p[AP.shoulder_max] + s
        and p[AP.elbow_min] - s <= e <= p[AP.elbow_max] + s
    )


@njit(cache=True, nogil=True)
def _planar(h, v, elbow, p):
    """Eqs. 5-13 in the arm's vertical plane: (theta2, theta3) putting the tip at horizontal
    distance ``h`` from the theta1 axis and height ``v`` above the shoulder (m).

    ``elbow = +1`` is the paper's branch (gamma > 0, eq. 10); ``-1`` the mirror. Returns
    (theta2, theta3, reachable).
    """
    L1, L2 = p[AP.l1], p[AP.l2]
    r = math.sqrt(h * h + v * v)  # eq. 6
    if r <= tol.REACH_SLACK or r > L1 + L2 + tol.REACH_SLACK or r < abs(L1 - L2) - tol.REACH_SLACK:
        return 0.0, 0.0, False
    beta = math.atan2(v, h)  # eq. 7
    gamma = math.acos(min(1.0, max(-1.0, (L1 * L1 + r * r - L2 * L2) / (2.0 * L1 * r))))  # eq. 9
    alpha = math.acos(min(1.0, max(-1.0, (L1 * L1 + L2 * L2 - r * r) / (2.0 * L1 * L2))))  # eq. 12
    if elbow > 0:
        t2 = gamma + beta  # eq. 10
        t3 = t2 + alpha - 0.5 * math.pi  # eq. 13
    else:
        t2 = beta - gamma
        t3 = t2 - alpha + 1.5 * math.pi
    return _wrap(t2), _wrap(t3), True


@njit(cache=True, nogil=True)
def inverse_into(x, p, q):
    """Eqs. 4-13 in place: x (3,) m -> q (3,) rad. Returns an ``IK_*`` status; q is NaN unless OK.

    The paper's branch is tried first; if it breaks the joint limits, the other three branches
    (theta1 + pi with the tip behind the axis, and the folded elbows) are tried only to tell
    "outside the joint limits" from "only on another branch".
    """
    q[0] = q[1] = q[2] = math.nan
    if not (math.isfinite(x[0]) and math.isfinite(x[1]) and math.isfinite(x[2])):
        return IK_NONFINITE
    zc = x[2] + p[AP.l1] + p[AP.a]
    h = math.sqrt(x[0] * x[0] + zc * zc)  # eq. 5
    v = x[1] - p[AP.l3]
    t1 = -math.atan2(x[0], zc)  # eq. 4
    t2, t3, ok = _planar(h, v, 1, p)
    if not ok:
        return IK_OUT_OF_REACH
    if _within_limits(t1, t2, t3, p):
        q[0], q[1], q[2] = t1, t2, t3
        return IK_OK
    t1_behind = math.atan2(x[0], -zc)
    for side in (1.0, -1.0):
        for elbow in (1, -1):
            if side > 0 and elbow > 0:
                continue
            a2, a3, ok2 = _planar(side * h, v, elbow, p)
            if ok2 and _within_limits(t1 if side > 0 else t1_behind, a2, a3, p):
                return IK_OTHER_BRANCH
    return IK_JOINT_LIMITS


@njit(cache=True, nogil=True)
def _inverse_batch(X, p, Q, status):
    for i in range(X.shape[0]):
        status[i] = inverse_into(X[i], p, Q[i])


@njit(cache=True, nogil=True, inline="always")
def _adj_solve(m, b0, b1, b2, det):
    """adj(M) b / det for a row-major 3x3 ``m`` (eq. 17's J^-1 = adj(J) / det J, applied to b)."""
    out = np.empty(3)
    for r in range(3):
        acc = 0.0
        for c, b in ((0, b0), (1, b1), (2, b2)):
            # adj(M)[r, c] is the cofactor of M[c, r].
            c1, c2 = (c + 1) % 3, (c + 2) % 3
            r1, r2 = (r + 1) % 3, (r + 2) % 3
            acc += (m[3 * c1 + r1] * m[3 * c2 + r2] - m[3 * c1 + r2] * m[3 * c2 + r1]) * b
        out[r] = acc / det
    return out


@njit(cache=True, nogil=True)
def solve3(M, b):
    """x with M x = b for a nonsingular 3x3 M (adjugate over determinant, as eq. 17)."""
    m = (M[0, 0], M[0, 1], M[0, 2], M[1, 0], M[1, 1], M[1, 2], M[2, 0], M[2, 1], M[2, 2])
    det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6])
    return _adj_solve(m, b[0], b[1], b[2], det)


@njit(cache=True, nogil=True)
def _joint_velocity_batch(Q, Xd, p, w0, lam_max, Qd, damped):
    """Eqs. 16-17 (qdot = adj(J) xdot / det J); damped least squares where |det J| < w0."""
    for i in range(Q.shape[0]):
        j = _jac(Q[i, 0], Q[i, 1], Q[i, 2], p)
        det = _det(Q[i, 1], Q[i, 2], p)
        w = abs(det)
        damped[i] = w < w0
        if not damped[i]:
            Qd[i] = _adj_solve(j, Xd[i, 0], Xd[i, 1], Xd[i, 2], det)
            continue
        # qdot = J^T (J J^T + lam^2 I)^-1 xdot, lam growing as the manipulability falls.
        lam2 = (lam_max * (1.0 - w / w0)) ** 2
        M = np.empty((3, 3))
        for r in range(3):
            for c in range(3):
                M[r, c] = j[3 * r] * j[3 * c] + j[3 * r + 1] * j[3 * c + 1] + j[3 * r + 2] * j[3 * c + 2]
            M[r, r] += lam2
        y = solve3(M, Xd[i])
        for c in range(3):
            Qd[i, c] = j[c] * y[0] + j[3 + c] * y[1] + j[6 + c] * y[2]


@njit(cache=True, nogil=True)
def _singularity_batch(Q, p, out):
    for i in range(Q.shape[0]):
        # Angle from theta3 - theta2 to the nearest of +-pi/2, and tip distance from the axis.
        out[i, 0] = abs(math.asin(max(-1.0, min(1.0, math.cos(Q[i, 2] - Q[i, 1])))))
        out[i, 1] = abs(p[AP.l1] * math.cos(Q[i, 1]) + p[AP.l2] * math.sin(Q[i, 2]))


@njit(cache=True, nogil=True)
def _admissible_batch(Q, p, out):
    for i in range(Q.shape[0]):
        t1, t2, t3 = Q[i, 0], Q[i, 1], Q[i, 2]
        out[i] = (
            math.isfinite(t1) and math.isfinite(t2) and math.isfinite(t3)
            and _within_limits(t1, t2, t3, p)
            and p[AP.l1] * math.cos(t2) + p[AP.l2] * math.sin(t3) > 0.0
        )  # fmt: skip


# --------------------------------------------------------------------------------------------
# Public API: validates once, then calls the kernels.
# --------------------------------------------------------------------------------------------


def _as_points(a, name: str) -> tuple[np.ndarray, bool]:
    """(3,) or (N, 3) -> C-contiguous float64 (N, 3), and whether the input was a single point."""
    arr = np.ascontiguousarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape == (3,):
        return arr.reshape(1, 3), True
    if arr.ndim == 2 and arr.shape[1] == 3:
        return arr, False
    raise ValueError(f"{name} must have shape (3,) or (N, 3), got {arr.shape}")


def _pair(a, b, names: tuple[str, str]):
    A, single = _as_points(a, names[0])
    B, single_b = _as_points(b, names[1])
    if single != single_b or A.shape != B.shape:
        raise ValueError(f"{names[0]} and {names[1]} must have the same shape, got {np.shape(a)} and {np.shape(b)}")
    return A, B, single


def _out(arr: np.ndarray, single: bool) -> np.ndarray:
    return arr[0] if single else arr


def forward(q, arm: Arm = OMNI) -> np.ndarray:
    """FKMP, eq. 2. q (3,) or (N, 3) rad -> tip position, same shape, m."""
    Q, single = _as_points(q, "q")
    X = np.empty_like(Q)
    _forward_batch(Q, arm.params, X)
    return _out(X, single)


def jacobian(q, arm: Arm = OMNI) -> np.ndarray:
    """Eq. 15. q (3,) or (N, 3) rad -> J (3, 3) or (N, 3, 3), m/rad."""
    Q, single = _as_points(q, "q")
    J = np.empty((Q.shape[0], 3, 3))
    _jacobian_batch(Q, arm.params, J)
    return _out(J, single)


def forward_jacobian(q, arm: Arm = OMNI) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. 2 and 15 in one pass: (tip position m, Jacobian m/rad)."""
    Q, single = _as_points(q, "q")
    X = np.empty_like(Q)
    J = np.empty((Q.shape[0], 3, 3))
    _forward_jacobian_batch(Q, arm.params, X, J)
    return _out(X, single), _out(J, single)


def jacobian_det(q, arm: Arm = OMNI) -> np.ndarray:
    """Eq. 18, closed form. q (3,) or (N, 3) rad -> det J, scalar array or (N,), m^3."""
    Q, single = _as_points(q, "q")
    d = np.empty(Q.shape[0])
    _det_batch(Q, arm.params, d)
    return _out(d, single)


def tip_velocity(q, qdot, arm: Arm = OMNI) -> np.ndarray:
    """FKMV, eq. 14: xdot = J(q) qdot. q rad, qdot rad/s, (3,) or (N, 3) -> m/s."""
    Q, Qd, single = _pair(q, qdot, ("q", "qdot"))
    Xd = np.empty_like(Q)
    _tip_velocity_batch(Q, Qd, arm.params, Xd)
    return _out(Xd, single)


def joint_velocity(q, xdot, arm: Arm = OMNI) -> tuple[np.ndarray, np.ndarray]:
    """IKMV, eqs. 16-17: qdot = J^-1 xdot. q rad, xdot m/s, (3,) or (N, 3).

    Returns ``(qdot, damped)``: qdot in rad/s, and a bool (or (N,) bool array) that is True where
    |det J| < ``tolerances.DLS_MANIPULABILITY`` and damped least squares was used instead of the
    exact inverse, which keeps qdot bounded near both singular sets.
    """
    Q, Xd, single = _pair(q, xdot, ("q", "xdot"))
    Qd = np.empty_like(Q)
    damped = np.empty(Q.shape[0], dtype=np.bool_)
    _joint_velocity_batch(Q, Xd, arm.params, tol.DLS_MANIPULABILITY, tol.DLS_MAX_DAMPING, Qd, damped)
    return _out(Qd, single), (bool(damped[0]) if single else damped)


def joint_torques(q, F, arm: Arm = OMNI) -> np.ndarray:
    """Eq. 19: tau = J(q)^T F. q rad, F N, (3,) or (N, 3) -> N m."""
    Q, Fa, single = _pair(q, F, ("q", "F"))
    T = np.empty_like(Q)
    _torques_batch(Q, Fa, arm.params, T)
    return _out(T, single)


def manipulability(q, arm: Arm = OMNI) -> np.ndarray:
    """Eq. 20, Yoshikawa's index sqrt(det(J J^T)) = |det J| for this square J (m^3)."""
    return np.abs(jacobian_det(q, arm))


def singularity(q, arm: Arm = OMNI) -> np.ndarray:
    """Distance to each of the two singular sets of det J (docs/architecture.md).

    Returns (2,) or (N, 2): column 0 is the angle (rad) from theta3 - theta2 to the nearest of
    +-pi/2 (the elbow set the paper names, eq. 18); column 1 is the tip's distance (m) from the
    theta1 axis, |L1 c2 + L2 s3| (the set the paper does not name). det J is zero where either is.
    """
    Q, single = _as_points(q, "q")
    out = np.empty((Q.shape[0], 2))
    _singularity_batch(Q, arm.params, out)
    return _out(out, single)


def near_singular(q, arm: Arm = OMNI) -> np.ndarray:
    """True where q is within ``NEAR_ELBOW_SINGULAR`` rad or ``NEAR_AXIS_SINGULAR`` m of a singular set."""
    s = singularity(q, arm)
    return (s[..., 0] < tol.NEAR_ELBOW_SINGULAR) | (s[..., 1] < tol.NEAR_AXIS_SINGULAR)


def admissible(q, arm: Arm = OMNI) -> np.ndarray:
    """True where q is inside the joint limits with the tip in front of the theta1 axis."""
    Q, single = _as_points(q, "q")
    out = np.empty(Q.shape[0], dtype=np.bool_)
    _admissible_batch(Q, arm.params, out)
    return _out(out, single)


def inverse(x, arm: Arm = OMNI):
    """IKMP, eqs. 4-13. x (3,) m -> q (3,) rad, or x (N, 3) -> (q (N, 3), ok (N,) bool).

    The returned configuration lies in the admissible joint space and ``forward`` maps it back
    to x. A single point that has none raises ``UnreachableError`` with the reason; in a batch
    such rows are NaN and ``ok`` is False there.
    """
    X, single = _as_points(x, "x")
    Q = np.empty_like(X)
    status = np.empty(X.shape[0], dtype=np.int8)
    _inverse_batch(X, arm.params, Q, status)
    if single:
        if status[0] != IK_OK:
            raise UnreachableError(X[0], IK_REASONS[int(status[0])])
        return Q[0]
    return Q, status == IK_OK



def arm_points(q, arm: Arm = OMNI) -> np.ndarray:
    """The arm's joints as eq. 2 builds the tip from them, for drawing: q (3,) rad -> (4, 3) m,
    the foot of the turret (L3 below the shoulder), the shoulder, the elbow (the upper arm's
    L1 from the shoulder) and the tip (the forearm's L2 from the elbow)."""
    t1, t2, _ = np.asarray(q, dtype=np.float64)
    s1, c1, s2, c2 = np.sin(t1), np.cos(t1), np.sin(t2), np.cos(t2)
    shoulder = np.array([0.0, arm.L3, -arm.L4])
    elbow = shoulder + arm.L1 * np.array([-s1 * c2, s2, c1 * c2])
    return np.stack([shoulder - [0.0, arm.L3, 0.0], shoulder, elbow, forward(q, arm)])
