import cv2
import gtsam
import numpy as np
import pytest

from eyesync.factors.camera import Camera, project


def _camera(k3=None, skew=0.0):
    dist = [-0.08, 0.12, 1e-4, -2e-4] + ([k3] if k3 is not None else [])
    K = np.array([[2580.6, skew, 697.3], [0.0, 2575.1, 518.2], [0.0, 0.0, 1.0]])
    return Camera(1392, 1040, K, np.array(dist))


def _points(rng, n=40):
    return rng.uniform([-0.1, -0.08, 0.25], [0.1, 0.08, 0.6], (n, 3))


def test_projection_equals_opencv():
    rng = np.random.default_rng(0)
    for cam in (_camera(), _camera(k3=0.02)):
        p = _points(rng)
        ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), cam.K, cam.dist)
        np.testing.assert_allclose(cam.project(p), ref.reshape(-1, 2), atol=1e-9)


def test_projection_with_skew_equals_gtsam_cal3ds2():
    # OpenCV ignores K[0, 1]; the contract's K has a skew, and GTSAM's Cal3DS2 uses it.
    rng = np.random.default_rng(5)
    cam = _camera(skew=0.7)
    fx, fy, cx, cy, k1, k2, p1, p2 = cam.theta
    cal = gtsam.Cal3DS2(fx, fy, cam.skew, cx, cy, k1, k2, p1, p2)
    p = _points(rng)
    ref = np.array([cal.uncalibrate(gtsam.Point2(x / z, y / z)) for x, y, z in p])
    np.testing.assert_allclose(cam.project(p), ref, atol=1e-9)


def test_undistort_inverts_projection():
    rng = np.random.default_rng(1)
    cam = _camera(k3=0.02, skew=0.7)
    p = _points(rng)
    np.testing.assert_allclose(cam.undistort(cam.project(p)), p[:, :2] / p[:, 2:], atol=1e-12)


def test_projection_jacobians_numerical():
    rng = np.random.default_rng(2)
    cam = _camera(k3=0.02)
    p = _points(rng, 10)
    theta = cam.theta
    _, Jp, Jt = project(theta, cam.skew, p, jacobians=True)
    eps = 1e-7
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        num = (project(theta, cam.skew, p + d)[0] - project(theta, cam.skew, p - d)[0]) / (2 * eps)
        np.testing.assert_allclose(Jp[:, :, i], num, rtol=1e-6, atol=1e-3)
    for i in range(len(theta)):
        d = np.zeros(len(theta))
        d[i] = eps * max(1.0, abs(theta[i]))
        num = (project(theta + d, cam.skew, p)[0] - project(theta - d, cam.skew, p)[0]) / (2 * d[i])
        np.testing.assert_allclose(Jt[:, :, i], num, rtol=1e-6, atol=1e-6)


def test_in_image_mask():
    cam = _camera()
    uv = np.array([[-0.5, 0.0], [10.0, 10.0], [1391.5, 1039.5], [1392.0, 10.0]])
    assert cam.in_image(uv).tolist() == [True, True, True, False]


def test_look_at_points_the_optical_axis_and_keeps_x_near_the_hint():
    from eyesync.factors.camera import look_at

    eye, aim = np.array([[0.1, 0.2, 0.5], [0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    R = look_at(eye, aim, np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.3]))
    for Ri, e, a, roll in zip(R, eye, aim, (0.0, 0.3)):
        np.testing.assert_allclose(Ri.T @ Ri, np.eye(3), atol=1e-12)
        assert np.linalg.det(Ri) == pytest.approx(1.0)
        np.testing.assert_allclose(Ri[:, 2], (a - e) / np.linalg.norm(a - e), atol=1e-12)
    assert R[0][:, 0] @ [1.0, 0.0, 0.0] > 0.9  # x as near the hint as z allows
    np.testing.assert_allclose(R[1][:, 0], [np.cos(0.3), -np.sin(0.3), 0.0], atol=1e-12)  # z = -e_z, then rolled
    single = look_at(eye[0], aim[0], np.array([1.0, 0.0, 0.0]), 0.0)
    np.testing.assert_allclose(single, R[0], atol=1e-15)
    along = look_at(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]), 0.0)  # hint along z
    np.testing.assert_allclose(along[:, 0], [0.0, 1.0, 0.0], atol=1e-12)
