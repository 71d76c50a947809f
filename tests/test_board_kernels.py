"""The board calibration's compiled paths against their numpy references (to 1e-10) and numerical Jacobians.

``board_residual(..., compiled=True)`` (``factors.kernels.board``) against ``board_residual``'s numpy
code; ``pose_residual`` / ``pose_covariance`` with ``compiled=True`` (``factors.kernels.dh``) against
``Robot.dh_jacobian``; the factors that use them against tests/jacobians.py.
"""

import gtsam
import numpy as np
import pytest
from jacobians import assert_jacobians_match

from eyesync.factors.board_factor import board_factor, board_residual
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import KR6_R900_NOMINAL, KR6_R900_TABLE2
from eyesync.factors.robot_pose_factor import pose_covariance, pose_residual, robot_pose_factor
from eyesync.factors.robots import PANDA, UR5E


def assert_close(a, b):
    """Equal to 1e-10 of the reference's magnitude (pixels ~1e3, Jacobians up to ~1e4)."""
    b = np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(b).max(initial=0.0)))


def _random_pose(rng, rot=np.pi, trans=1.0) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-rot, rot, 3)), rng.uniform(-trans, trans, 3))


def _random_view(rng, n=25, k3=True):
    """A board 0.3-1 m in front of the camera, some corners behind it, random intrinsics and detections."""
    X = _random_pose(rng, trans=0.1)
    T_bf = _random_pose(rng)
    T_ct = gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-0.4, 0.4, 3)), [rng.uniform(-0.1, 0.1), 0.0,
                                                                      rng.uniform(0.3, 1.0)])
    T_bt = T_bf.compose(X).compose(T_ct)
    p_t = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)])
    p_t[:2, 2] = -5.0  # far behind the board plane: behind the camera, no weight
    theta = np.array([rng.uniform(500, 3000), rng.uniform(500, 3000), rng.uniform(300, 700), rng.uniform(200, 500),
                      rng.normal(0, 0.1), rng.normal(0, 0.05), rng.normal(0, 1e-3), rng.normal(0, 1e-3)]
                     + ([rng.normal(0, 0.01)] if k3 else []))
    uv = rng.uniform(0, 1000, (n, 2))
    return uv, p_t, X, T_bf, T_bt, theta, rng.normal(0, 1.0)


@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
@pytest.mark.parametrize("k3", [False, True])
def test_compiled_board_residual_is_the_numpy_one(robust, k3):
    rng = np.random.default_rng([("none", "huber", "cauchy").index(robust), int(k3)])
    for _ in range(5):
        uv, p_t, X, T_bf, T_bt, theta, skew = _random_view(rng, k3=k3)
        args = (uv, p_t, X, T_bf, T_bt, theta, skew, rng.uniform(0.3, 2.0), robust, rng.uniform(1.0, 5.0))
        for jac in (False, True):
            e_ref, H_ref = board_residual(*args, jacobians=jac)
            e, H = board_residual(*args, jacobians=jac, compiled=True)
            assert np.count_nonzero(e_ref == 0.0) >= 4  # the corners behind the camera: no weight
            assert_close(e, e_ref)
            if jac:
                assert set(H) == set(H_ref)
                for k in H_ref:
                    assert H[k].shape == H_ref[k].shape
                    assert_close(H[k], H_ref[k])
            else:
                assert H is None and H_ref is None


def test_compiled_board_residual_refuses_an_unknown_robust_kind():
    uv, p_t, X, T_bf, T_bt, theta, skew = _random_view(np.random.default_rng(3))
    with pytest.raises(EyesyncError, match="robust kind"):
        board_residual(uv, p_t, X, T_bf, T_bt, theta, skew, 1.0, "tukey", 3.0, compiled=True)


@pytest.mark.parametrize("robot", [KR6_R900_TABLE2, UR5E, PANDA], ids=["kr6_table2", "ur5e", "panda_modified"])
def test_compiled_pose_residual_is_the_numpy_one(robot):
    rng = np.random.default_rng(robot.n_joints)
    for _ in range(5):
        q = rng.uniform(-2.5, 2.5, robot.n_joints)
        params = tuple(sorted(rng.choice(robot.n_params, size=rng.integers(1, robot.n_params), replace=False)))
        c = rng.normal(0, 1e-3, len(params))
        T_bf = gtsam.Pose3(robot.fk(q)).compose(_random_pose(rng, rot=0.01, trans=0.01))
        for p, cc in ((params, c), ((), None)):
            for jac in (False, True):
                ref = pose_residual(robot, q, p, T_bf, cc, jac)
                out = pose_residual(robot, q, p, T_bf, cc, jac, compiled=True)
                for a, b in zip(out, ref):
                    if b is None:
                        assert a is None
                    else:
                        assert a.shape == b.shape
                        assert_close(a, b)
        assert_close(pose_covariance(robot, q, 1e-4, compiled=True), pose_covariance(robot, q, 1e-4))


def test_compiled_fk_kernel_is_dh_jacobian():
    from eyesync.factors.kernels.dh import dh_fk_jacobian

    rng = np.random.default_rng(7)
    for robot in (KR6_R900_NOMINAL, UR5E, PANDA):
        dh = np.array([[l.theta_offset, l.d, l.a, l.alpha] for l in robot.links])
        T_last = np.eye(4) if robot.T_last_flange is None else np.array(robot.T_last_flange)
        q = rng.uniform(-3, 3, robot.n_joints)
        T_ref, J_ref = robot.dh_jacobian(q)
        T, J = dh_fk_jacobian(dh, q, robot.modified, T_last, True)
        assert_close(T, T_ref)
        assert_close(J, J_ref)
        assert_close(dh_fk_jacobian(dh, q, robot.modified, T_last, False)[0], T_ref)


def _values(robot, q, rng, n_c):
    values = gtsam.Values()
    T_bf = gtsam.Pose3(robot.fk(q)).compose(_random_pose(rng, rot=1e-3, trans=1e-3))
    values.insert(1, T_bf)
    values.insert(5, rng.normal(0, 1e-3, n_c))
    return values


@pytest.mark.parametrize("robot", [KR6_R900_TABLE2, PANDA], ids=["kr6_table2", "panda_modified"])
def test_compiled_robot_pose_factor_jacobians(robot):
    rng = np.random.default_rng(11)
    q = rng.uniform(-2, 2, robot.n_joints)
    params = tuple(range(1, robot.n_params, 2))
    values = _values(robot, q, rng, len(params))
    assert_jacobians_match(robot_pose_factor(robot, q, 1e-4, 1, 5, params), values)
    assert_jacobians_match(robot_pose_factor(robot, q, 1e-4, 1), values)  # FK held: evaluated once


@pytest.mark.parametrize("key_theta", [None, 3])
def test_compiled_board_factor_jacobians(key_theta):
    # k3 and skew, two corners behind the camera; no robust kind: Huber and Cauchy hold their weights
    # constant within a linearization (factors.robust), which a numerical derivative does not.
    from eyesync.factors.camera import project

    rng = np.random.default_rng(5)
    uv, p_t, X, T_bf, T_bt, theta, skew = _random_view(rng)
    T_ct = T_bf.compose(X).between(T_bt)
    p_c = p_t @ T_ct.rotation().matrix().T + T_ct.translation()
    front = p_c[:, 2] > 1e-6
    uv = project(theta, skew, np.where(front[:, None], p_c, [0.0, 0.0, 1.0]))[0] + rng.normal(0, 0.5, (len(p_t), 2))
    values = gtsam.Values()
    for key, v in enumerate((X, T_bf, T_bt, theta)):
        values.insert(key, v)
    f = board_factor(uv, p_t, 0, 1, 2, 0.5, theta, skew, key_theta=key_theta)
    assert_jacobians_match(f, values, eps=1e-7)
