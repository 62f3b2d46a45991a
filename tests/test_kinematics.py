"""Kinematics against independent references: closed forms, finite differences, numpy.linalg."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from omni_server import kinematics as kin
from omni_server import tolerances as tol
from omni_server.analysis.workspace import joint_grid
from omni_server.errors import OmniError, UnreachableError

ARM = kin.OMNI
L1, L2, L3, A = ARM.L1, ARM.L2, ARM.L3, ARM.A
L4 = L1 + A


def fk_reference(q):
    """Eq. 2 written out once more in plain Python, one configuration at a time."""
    t1, t2, t3 = q
    reach = L1 * math.cos(t2) + L2 * math.sin(t3)
    return np.array([-math.sin(t1) * reach, L3 - L2 * math.cos(t3) + L1 * math.sin(t2), -L4 + math.cos(t1) * reach])


def central_difference_jacobian(q, h=1e-6):
    J = np.empty((3, 3))
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = h
        J[:, k] = (fk_reference(q + dq) - fk_reference(q - dq)) / (2 * h)
    return J


@pytest.fixture(scope="module")
def grid():
    return joint_grid(ARM, n=25)


def joint_configs(rng, n):
    """Uniform samples of the whole joint-limit box (admissible or not)."""
    t1 = rng.uniform(*ARM.waist, n)
    t2 = rng.uniform(*ARM.shoulder, n)
    t3 = t2 + rng.uniform(*ARM.elbow, n)
    return np.stack([t1, t2, t3], axis=1)


admissible_q = st.tuples(
    st.floats(*ARM.waist), st.floats(*ARM.shoulder), st.floats(*ARM.elbow)
).map(lambda t: np.array([t[0], t[1], t[1] + t[2]]))


def test_home_pose_matches_the_reported_zero_pose():
    np.testing.assert_allclose(kin.forward(np.zeros(3)), [0.0, -0.110, -0.035], atol=1e-15)


def test_forward_matches_reference_and_batches(grid):
    X = kin.forward(grid)
    ref = np.array([fk_reference(q) for q in grid])
    np.testing.assert_allclose(X, ref, atol=1e-15)
    np.testing.assert_array_equal(kin.forward(grid[7]), X[7])


def test_jacobian_matches_central_differences():
    rng = np.random.default_rng(1)
    Q = rng.uniform(-3, 3, (300, 3))
    J = kin.jacobian(Q)
    assert J.shape == (300, 3, 3)
    for q, Jq in zip(Q, J):
        np.testing.assert_allclose(Jq, central_difference_jacobian(q), atol=1e-9)


def test_forward_jacobian_is_forward_and_jacobian():
    Q = np.random.default_rng(2).uniform(-3, 3, (100, 3))
    X, J = kin.forward_jacobian(Q)
    np.testing.assert_array_equal(X, kin.forward(Q))
    np.testing.assert_allclose(J, kin.jacobian(Q), atol=1e-17)


def test_det_eq18_matches_numpy_and_the_factored_form():
    Q = np.random.default_rng(3).uniform(-3, 3, (500, 3))
    d = kin.jacobian_det(Q)
    np.testing.assert_allclose(d, np.linalg.det(kin.jacobian(Q)), atol=1e-17)
    factored = -L1 * L2 * (L1 * np.cos(Q[:, 1]) + L2 * np.sin(Q[:, 2])) * np.cos(Q[:, 1] - Q[:, 2])
    np.testing.assert_allclose(d, factored, atol=1e-17)


def test_manipulability_matches_svd():
    Q = np.random.default_rng(4).uniform(-3, 3, (500, 3))
    sv = np.linalg.svd(kin.jacobian(Q), compute_uv=False)
    np.testing.assert_allclose(kin.manipulability(Q), sv.prod(axis=1), rtol=1e-9, atol=1e-18)
    J = kin.jacobian(Q)
    yoshikawa = np.sqrt(np.abs(np.linalg.det(J @ np.transpose(J, (0, 2, 1)))))
    np.testing.assert_allclose(kin.manipulability(Q), yoshikawa, rtol=1e-6, atol=1e-12)


def test_tip_velocity_is_the_time_derivative_of_forward():
    rng = np.random.default_rng(5)
    Q = rng.uniform(-2, 2, (100, 3))
    Qd = rng.uniform(-3, 3, (100, 3))
    h = 1e-6
    fd = (kin.forward(Q + h * Qd) - kin.forward(Q - h * Qd)) / (2 * h)
    np.testing.assert_allclose(kin.tip_velocity(Q, Qd), fd, atol=1e-8)


def test_joint_torques_are_J_transpose_F():
    rng = np.random.default_rng(6)
    Q = rng.uniform(-2, 2, (100, 3))
    F = rng.uniform(-3, 3, (100, 3))
    expect = np.einsum("nij,ni->nj", kin.jacobian(Q), F)
    np.testing.assert_allclose(kin.joint_torques(Q, F), expect, atol=1e-15)
    # Virtual work: tau . qdot = F . xdot for any qdot.
    Qd = rng.uniform(-1, 1, (100, 3))
    np.testing.assert_allclose(
        np.sum(kin.joint_torques(Q, F) * Qd, axis=1), np.sum(F * kin.tip_velocity(Q, Qd), axis=1), atol=1e-14
    )


def test_tick_kernel_equals_the_public_api():
    q, F = np.array([0.3, 0.8, 1.1]), np.array([1.0, -2.0, 0.5])
    x, J, tau = np.empty(3), np.empty((3, 3)), np.empty(3)
    kin.tick_into(q, F, ARM.params, x, J, tau)
    np.testing.assert_array_equal(x, kin.forward(q))
    np.testing.assert_array_equal(J, kin.jacobian(q))
    np.testing.assert_allclose(tau, kin.joint_torques(q, F), atol=1e-17)


def test_inverse_round_trip_over_the_dense_admissible_grid(grid):
    X = kin.forward(grid)
    Q, ok = kin.inverse(X)
    assert ok.all()
    assert np.abs(kin.forward(Q) - X).max() < 1e-9
    # Away from the theta1 axis the configuration itself is unique, so it comes back too.
    off_axis = kin.singularity(grid)[:, 1] > 1e-3
    np.testing.assert_allclose(Q[off_axis], grid[off_axis], atol=1e-7)
    assert kin.admissible(Q).all()


@settings(max_examples=400, deadline=None)
@given(admissible_q)
def test_inverse_round_trip_property(q):
    assume(kin.admissible(q))
    x = kin.forward(q)
    q2 = kin.inverse(x)
    assert np.abs(kin.forward(q2) - x).max() < 1e-9
    assert kin.admissible(q2)


def test_unreachable_points_raise_with_reasons():
    with pytest.raises(UnreachableError, match="farther from the shoulder"):
        kin.inverse([0.0, 0.5, 0.0])
    with pytest.raises(UnreachableError, match="not finite"):
        kin.inverse([np.nan, 0.0, 0.0])
    # Straight below the shoulder and low: needs theta2 < 0, outside the shoulder limit.
    with pytest.raises(UnreachableError, match="outside the joint limits"):
        kin.inverse([0.0, L3 - 0.2, -L4 + 0.01])
    assert issubclass(UnreachableError, OmniError)


def test_tip_behind_the_axis_is_reported_as_the_other_branch():
    # Admissible by the joint limits, but with L1 c2 + L2 s3 < 0 (docs/architecture.md).
    q = np.array([0.2, 1.75, 3.0])
    assert L1 * math.cos(q[1]) + L2 * math.sin(q[2]) < 0
    assert not kin.admissible(q)
    with pytest.raises(UnreachableError, match="only on the branch"):
        kin.inverse(kin.forward(q))


def test_batch_inverse_gives_nan_rows_and_a_mask(grid):
    X = kin.forward(grid[:5]).copy()
    X[1] = [0.0, 0.5, 0.0]
    X[3] = [np.inf, 0.0, 0.0]
    Q, ok = kin.inverse(X)
    np.testing.assert_array_equal(ok, [True, False, True, False, True])
    assert np.isnan(Q[[1, 3]]).all() and np.isfinite(Q[ok]).all()


def test_velocity_round_trip_away_from_singularities():
    rng = np.random.default_rng(7)
    Q = joint_configs(rng, 20000)
    Q = Q[kin.manipulability(Q) > 2 * tol.DLS_MANIPULABILITY][:5000]
    assert len(Q) > 1000
    Xd = rng.uniform(-1, 1, Q.shape)
    Qd, damped = kin.joint_velocity(Q, Xd)
    assert not damped.any()
    assert np.abs(kin.tip_velocity(Q, Qd) - Xd).max() < 1e-9


@settings(max_examples=300, deadline=None)
@given(admissible_q, st.tuples(*[st.floats(-1, 1)] * 3))
def test_velocity_round_trip_property(q, xdot):
    assume(kin.manipulability(q) > 2 * tol.DLS_MANIPULABILITY)
    qd, damped = kin.joint_velocity(q, np.array(xdot))
    assert not damped
    assert np.abs(kin.tip_velocity(q, qd) - np.array(xdot)).max() < 1e-9


def axis_singular(theta3):
    """A configuration with the tip on the theta1 axis: L1 c2 + L2 s3 = 0.

    Of the two roots for theta2, the positive one also lies on the elbow set when L1 = L2
    (theta2 = theta3 + pi/2), so take the negative one to test the axis set alone.
    """
    return np.array([0.3, -math.acos(-L2 * math.sin(theta3) / L1), theta3])


def test_joint_velocity_stays_bounded_and_reports_damping_near_singularities():
    xdot = np.array([0.3, -0.2, 0.4])
    bound = np.linalg.norm(xdot) / (2 * tol.DLS_MAX_DAMPING * 1e-3)  # generous: lam >= 1e-3 lam_max here
    for q_sing in (np.array([0.2, 0.6, 0.6 + math.pi / 2]), axis_singular(0.5)):
        assert kin.manipulability(q_sing) < 1e-15
        qd, damped = kin.joint_velocity(q_sing, xdot)
        assert damped and np.isfinite(qd).all()
        assert np.linalg.norm(qd) <= np.linalg.norm(xdot) / (2 * tol.DLS_MAX_DAMPING) + 1e-9
        # Approaching the singular set, the exact inverse would blow up; DLS does not.
        for eps in (1e-2, 1e-4, 1e-6, 1e-9):
            qd, _ = kin.joint_velocity(q_sing + eps, xdot)
            assert np.linalg.norm(qd) < bound


def test_singular_sets_are_classified():
    elbow = np.array([0.2, 0.6, 0.6 + math.pi / 2])
    axis = axis_singular(0.5)
    s_elbow, s_axis = kin.singularity(elbow), kin.singularity(axis)
    assert s_elbow[0] < 1e-12 and s_elbow[1] > 0.05
    assert s_axis[1] < 1e-15 and s_axis[0] > 0.1
    assert kin.near_singular(np.stack([elbow, axis])).all()
    assert not kin.near_singular(np.zeros(3))
    # Column 0 is an angle: pi/2 - |theta3 - theta2| for small elbow angles.
    np.testing.assert_allclose(kin.singularity(np.array([0.0, 0.4, 0.7]))[0], math.pi / 2 - 0.3, atol=1e-12)
    # det J vanishes exactly where one of the two distances does.
    Q = np.random.default_rng(8).uniform(-3, 3, (2000, 3))
    s = kin.singularity(Q)
    expect = L1 * L2 * s[:, 1] * np.sin(s[:, 0])
    np.testing.assert_allclose(kin.manipulability(Q), expect, atol=1e-15)


@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros((4, 2)), np.zeros((2, 3, 3))])
def test_shapes_are_checked(bad):
    with pytest.raises(ValueError, match="shape"):
        kin.forward(bad)


def test_paired_inputs_must_match():
    with pytest.raises(ValueError, match="same shape"):
        kin.joint_torques(np.zeros((2, 3)), np.zeros(3))


def test_geometry_is_a_parameter():
    long_arm = kin.Arm(L1=0.2, L2=0.1)
    np.testing.assert_allclose(kin.forward(np.zeros(3), long_arm), [0.0, 0.025 - 0.1, -0.035], atol=1e-15)
    q = np.array([0.1, 0.5, 0.9])
    np.testing.assert_allclose(kin.forward(kin.inverse(kin.forward(q, long_arm), long_arm), long_arm), kin.forward(q, long_arm), atol=1e-12)


@settings(deadline=None)  # the first call compiles forward
@given(admissible_q)
def test_the_drawn_arm_has_the_papers_links_and_ends_at_the_tip(q):
    foot, shoulder, elbow, tip = kin.arm_points(q)
    assert np.allclose(shoulder - foot, [0.0, L3, 0.0]) and np.allclose(shoulder, [0.0, L3, -L4])
    assert np.linalg.norm(elbow - shoulder) == pytest.approx(L1) and np.linalg.norm(tip - elbow) == pytest.approx(L2)
    assert np.allclose(tip, fk_reference(q), atol=1e-12)
    # The elbow is where eq. 2 puts the tip of an arm with no forearm.
    assert np.allclose(elbow, kin.forward(q, kin.Arm(L1, 0.0, L3, A)), atol=1e-12)


def test_an_arms_parameter_vector_is_in_the_kernels_layout():
    arm = kin.Arm(L1=0.1, L2=0.2, L3=0.03, A=0.04, waist=(-0.5, 0.6), shoulder=(0.1, 1.5), elbow=(-0.7, 1.1))
    ap = kin.ARM_PARAMS.at
    got = [arm.params[getattr(ap, name)] for name in ("l1", "l2", "l3", "a", "waist_min", "waist_max", "shoulder_min", "shoulder_max",
                                                     "elbow_min", "elbow_max")]  # fmt: skip
    assert got == [0.1, 0.2, 0.03, 0.04, -0.5, 0.6, 0.1, 1.5, -0.7, 1.1] and len(arm.params) == kin.N_PARAMS
