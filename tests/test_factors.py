"""Every factor's Jacobians against the one numerical check (tests/jacobians.py)."""

import gtsam
import numpy as np
import pytest
from jacobians import assert_jacobians_match

from eyesync.factors.board_factor import board_factor, board_residual
from eyesync.factors.camera import project
from eyesync.factors.kinematics import KR6_R900_NOMINAL
from eyesync.factors.robot_pose_factor import pose_covariance, robot_pose_factor

Q = np.array([0.3, 1.2, -1.5, 0.2, -1.1, 2.0])
THETA = np.array([2580.0, 2570.0, 697.0, 518.0, -0.08, 0.12, 1e-4, 1e-4, 0.01])


def _scene(rng, noise=0.5, n=30):
    X = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, 0.05, 3.1), [0.04, -0.01, -0.09])
    T_bf = gtsam.Pose3(KR6_R900_NOMINAL.fk(Q))
    T_bt = T_bf.compose(X).compose(gtsam.Pose3(gtsam.Rot3.RzRyRx(0.2, -0.1, 0.3), [-0.05, -0.05, 0.4]))
    p_t = np.column_stack([rng.uniform(0, 0.2, n), rng.uniform(0, 0.15, n), np.zeros(n)])
    T_ct = T_bf.compose(X).between(T_bt)
    p_c = p_t @ T_ct.rotation().matrix().T + T_ct.translation()
    uv = project(THETA, 0.5, p_c)[0] + rng.normal(0, noise, (n, 2))
    values = gtsam.Values()
    values.insert(0, X)
    values.insert(1, T_bf)
    values.insert(2, T_bt)
    values.insert(3, THETA)
    values.insert(4, np.array([1e-3, -2e-3, 1e-3, 3e-3]))
    values.insert(5, np.linspace(-1e-3, 1e-3, 18))
    return uv, p_t, values


@pytest.mark.parametrize("key_theta", [None, 3])
@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
def test_board_factor_jacobians(key_theta, robust):
    rng = np.random.default_rng(0)
    uv, p_t, values = _scene(rng, noise=2.0)  # 4 sigma: most corners beyond the kernel's quadratic part
    uv[3] += [40.0, -30.0]
    f = board_factor(uv, p_t, 0, 1, 2, 0.5, THETA, 0.5, key_theta=key_theta, robust=robust)
    assert_jacobians_match(f, values, eps=1e-7)


def test_board_factor_zero_residual_at_truth():
    uv, p_t, values = _scene(np.random.default_rng(0), noise=0.0)
    e, _ = board_residual(uv, p_t, values.atPose3(0), values.atPose3(1), values.atPose3(2), THETA, 0.5)
    assert np.abs(e).max() < 1e-9


def test_board_factor_robust_downweights_only_the_outlier():
    rng = np.random.default_rng(1)
    uv, p_t, values = _scene(rng, noise=0.5)
    uv[3] += [40.0, -30.0]
    args = (uv, p_t, values.atPose3(0), values.atPose3(1), values.atPose3(2), THETA, 0.5, 0.5)
    plain, _ = board_residual(*args, robust="none")
    huber, _ = board_residual(*args, robust="huber", robust_k=3.0)
    cauchy, _ = board_residual(*args, robust="cauchy", robust_k=3.0)
    r_plain, r_huber, r_cauchy = (np.linalg.norm(e.reshape(-1, 2), axis=1) / 0.5 for e in (plain, huber, cauchy))
    inliers = np.arange(len(uv)) != 3
    np.testing.assert_allclose(r_huber[inliers], r_plain[inliers])  # inside 3 sigma: untouched
    # the factor's error is the kernel's cost (what LM judges a step by): rho(s), not w s^2 / 2
    s = r_plain[3]
    np.testing.assert_allclose(0.5 * r_huber[3] ** 2, 3.0 * s - 4.5, rtol=1e-12)
    np.testing.assert_allclose(0.5 * r_cauchy[3] ** 2, 4.5 * np.log1p(s**2 / 9.0), rtol=1e-12)
    assert r_cauchy[3] < r_huber[3] < 0.3 * s


def test_robot_pose_factor_jacobians():
    _, _, values = _scene(np.random.default_rng(2))
    offsets = (4, 8, 12, 16)  # theta_offset of joints 2-5
    f = robot_pose_factor(KR6_R900_NOMINAL, Q + 1e-3, 1e-4, 1, 4, offsets)
    assert_jacobians_match(f, values)
    dh = tuple([2, 3] + list(range(4, 20)))  # every DH parameter the board views can separate
    f = robot_pose_factor(KR6_R900_NOMINAL, Q + 1e-3, 1e-4, 1, 5, dh)
    assert_jacobians_match(f, values)
    f0 = robot_pose_factor(KR6_R900_NOMINAL, Q + 1e-3, 1e-4, 1)
    assert_jacobians_match(f0, values)


def test_pose_covariance_is_joint_noise_through_the_jacobian():
    # Sampled joint noise, pushed through FK, has the covariance J S J^T.
    rng = np.random.default_rng(4)
    sigma = 1e-4
    T = KR6_R900_NOMINAL.fk(Q)
    xi = np.array([gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.solve(T, KR6_R900_NOMINAL.fk(Q + rng.normal(0, sigma, 6)))))
                   for _ in range(4000)])
    C = pose_covariance(KR6_R900_NOMINAL, Q, sigma)
    emp = np.cov(xi.T)
    scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))
    assert np.abs((emp - C) / scale).max() < 0.1


def test_moving_board_factor_jacobians():
    from eyesync.factors.moving_board_factor import moving_board_factor

    uv, p_t, values = _scene(np.random.default_rng(5))
    stamps = np.arange(0.0, 0.2, 0.004)
    positions = Q + np.outer(stamps, [0.1, -0.2, 0.15, 0.3, -0.1, 0.2])
    values.insert(6, np.array([0.012]))
    params = (4, 8, 12, 16)
    for key_c, key_theta in ((None, None), (4, 3)):
        f = moving_board_factor(uv, p_t, (stamps, positions), stamp=0.08, robot=KR6_R900_NOMINAL, params=params,
                                key_X=0, key_T_base_target=2, key_dt=6, key_c=key_c, key_theta=key_theta,
                                theta=THETA, skew=0.5, pixel_sigma=0.5, joint_sigma=2e-5, dt0=0.012,
                                c0=np.zeros(4), X0=values.atPose3(0), T_base_target0=values.atPose3(2))
        assert_jacobians_match(f, values, eps=1e-7)
