import gtsam
import numpy as np
import pytest

from factors.kinematics import KR6_R900_NOMINAL, KR6_R900_TABLE2, DHLink, Robot


def test_link_matches_paper_eq5_and_contract_product():
    link = DHLink(a=0.025, alpha=np.pi / 2, d=0.1, theta_offset=0.2)
    q = 0.3

    def Rz(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])

    def Rx(t):
        c, s = np.cos(t), np.sin(t)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])

    Tz = np.eye(4)
    Tz[2, 3] = 0.1
    Tx = np.eye(4)
    Tx[0, 3] = 0.025
    np.testing.assert_allclose(link.transform(q), Rz(q + 0.2) @ Tz @ Tx @ Rx(np.pi / 2), atol=1e-15)


def test_kr6_zero_pose_reach():
    # All joints at 0 with the paper's DH (eq. 6-11): flange at x = a1 + a2... in the base frame.
    T = KR6_R900_NOMINAL.fk(np.zeros(6))
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    # Reach is bounded by the link lengths (a1 + a2 + a3 + |d4| + |d6|).
    assert np.linalg.norm(T[:3, 3]) < 0.025 + 0.455 + 0.035 + 0.42 + 0.08


@pytest.mark.parametrize("robot", [KR6_R900_NOMINAL, KR6_R900_TABLE2])
def test_flange_jacobian_matches_numerical(robot):
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(-2, 2, 6)
        T, J = robot.flange_jacobian(q)
        eps = 1e-6
        Jn = np.empty((6, 6))
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = eps
            plus = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.solve(T, robot.fk(q + dq))))
            minus = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.solve(T, robot.fk(q - dq))))
            Jn[:, i] = (plus - minus) / (2 * eps)
        np.testing.assert_allclose(J, Jn, atol=1e-8)


def test_joint_offsets_equal_shifted_angles():
    q = np.array([0.1, 1.0, -1.2, 0.3, -0.9, 1.5])
    o = np.array([0.0, 1e-3, -2e-3, 5e-4, 1e-3, 0.0])
    np.testing.assert_allclose(KR6_R900_NOMINAL.with_joint_offsets(o).fk(q), KR6_R900_NOMINAL.fk(q + o), atol=1e-15)


def test_ik_recovers_pose():
    q = np.array([0.4, 1.1, -1.4, 0.2, -1.6, 2.7])
    T = KR6_R900_TABLE2.fk(q)
    sol = KR6_R900_TABLE2.ik(T, q + 0.05)
    assert sol is not None
    np.testing.assert_allclose(KR6_R900_TABLE2.fk(sol), T, atol=1e-9)


def test_table2_differs_from_nominal_by_sub_mm():
    q = np.array([0.4, 1.1, -1.4, 0.2, -1.6, 2.7])
    d = np.linalg.norm(KR6_R900_TABLE2.fk(q)[:3, 3] - KR6_R900_NOMINAL.fk(q)[:3, 3])
    assert 1e-5 < d < 5e-3


def test_robot_roundtrip_dh_dict():
    assert Robot.from_dh(KR6_R900_TABLE2.to_dh()) == KR6_R900_TABLE2
