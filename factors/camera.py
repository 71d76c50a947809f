"""OpenCV pinhole camera with k1 k2 p1 p2 [k3] distortion, vectorized, with Jacobians.

The model is GTSAM's ``Cal3DS2`` (plus an optional ``k3``):

    x, y = X/Z, Y/Z
    r2 = x^2 + y^2, g = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    xd = g x + 2 p1 x y + p2 (r2 + 2 x^2)
    yd = g y + p1 (r2 + 2 y^2) + 2 p2 x y
    u = fx xd + s yd + cx,  v = fy yd + cy

The estimated intrinsics are the vector ``theta = [fx, fy, cx, cy, k1, k2, p1, p2(, k3)]``
(pixels, unitless); the skew ``s`` is held at its prior (nobody's board data
determines it and the contract has no sigma for it).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from eyesync.factors.errors import EyesyncError


@dataclass(frozen=True)
class Camera:
    """Image size (px), ``K`` (3, 3) and ``dist`` (4,) or (5,), OpenCV conventions."""

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        dist = np.asarray(self.dist, dtype=float).ravel()
        if K.shape != (3, 3):
            raise EyesyncError(f"camera K must be 3x3, got shape {K.shape}")
        if dist.shape not in ((4,), (5,)):
            raise EyesyncError(f"camera dist must have 4 or 5 coefficients, got {dist.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)

    @property
    def skew(self) -> float:
        return float(self.K[0, 1])

    @property
    def theta(self) -> np.ndarray:
        """Estimated intrinsics ``[fx, fy, cx, cy, *dist]``, shape (4 + len(dist),)."""
        K = self.K
        return np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], self.dist])

    def with_theta(self, theta: np.ndarray) -> "Camera":
        fx, fy, cx, cy = theta[:4]
        K = np.array([[fx, self.skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        return Camera(self.width, self.height, K, np.array(theta[4:], dtype=float))

    def project(self, p_camera: np.ndarray) -> np.ndarray:
        """Pixels ``(N, 2)`` of points ``p_camera`` ``(N, 3)`` in the camera frame (m)."""
        return project(self.theta, self.skew, p_camera)[0]

    def undistort(self, pixels_uv: np.ndarray) -> np.ndarray:
        """Normalized undistorted image coordinates ``(N, 2)`` (x/z, y/z) of pixels ``(N, 2)``."""
        return undistort(self.theta, self.skew, pixels_uv)

    def in_image(self, pixels_uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Boolean mask ``(N,)``: pixel inside the image by at least ``margin`` px."""
        u, v = pixels_uv[:, 0], pixels_uv[:, 1]
        return (u >= margin - 0.5) & (v >= margin - 0.5) & (u <= self.width - 0.5 - margin) & (v <= self.height - 0.5 - margin)


def project(theta: np.ndarray, skew: float, p_camera: np.ndarray, jacobians: bool = False):
    """Project camera-frame points with intrinsics ``theta``.

    Parameters
    ----------
    theta : ndarray, shape (8,) or (9,)
        ``[fx, fy, cx, cy, k1, k2, p1, p2(, k3)]``.
    skew : float
        ``K[0, 1]``, held constant.
    p_camera : ndarray, shape (N, 3)
        Points in the camera frame (m), ``Z > 0``.
    jacobians : bool
        Also return the derivatives.

    Returns
    -------
    uv : ndarray, shape (N, 2)
    d_uv_d_p : ndarray, shape (N, 2, 3), only with ``jacobians``
    d_uv_d_theta : ndarray, shape (N, 2, len(theta)), only with ``jacobians``
    """
    fx, fy, cx, cy = theta[:4]
    k1, k2, p1, p2 = theta[4:8]
    k3 = theta[8] if len(theta) > 8 else 0.0
    X, Y, Z = p_camera[:, 0], p_camera[:, 1], p_camera[:, 2]
    iz = 1.0 / Z
    x, y = X * iz, Y * iz
    r2 = x * x + y * y
    g = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    xd = g * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
    yd = g * y + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
    uv = np.column_stack([fx * xd + skew * yd + cx, fy * yd + cy])
    if not jacobians:
        return uv, None, None

    n = len(X)
    dg = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d g / d r2
    dxd_dx = g + 2.0 * x * x * dg + 2.0 * p1 * y + 6.0 * p2 * x
    dxd_dy = 2.0 * x * y * dg + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dx = 2.0 * x * y * dg + 2.0 * p1 * x + 2.0 * p2 * y
    dyd_dy = g + 2.0 * y * y * dg + 6.0 * p1 * y + 2.0 * p2 * x
    # d(u, v)/d(x, y) = [[fx, s], [0, fy]] @ d(xd, yd)/d(x, y)
    du_dx = fx * dxd_dx + skew * dyd_dx
    du_dy = fx * dxd_dy + skew * dyd_dy
    dv_dx = fy * dyd_dx
    dv_dy = fy * dyd_dy
    d_uv_d_p = np.empty((n, 2, 3))
    d_uv_d_p[:, 0, 0] = du_dx * iz
    d_uv_d_p[:, 0, 1] = du_dy * iz
    d_uv_d_p[:, 0, 2] = -(du_dx * x + du_dy * y) * iz
    d_uv_d_p[:, 1, 0] = dv_dx * iz
    d_uv_d_p[:, 1, 1] = dv_dy * iz
    d_uv_d_p[:, 1, 2] = -(dv_dx * x + dv_dy * y) * iz

    m = len(theta)
    d_uv_d_theta = np.zeros((n, 2, m))
    d_uv_d_theta[:, 0, 0] = xd
    d_uv_d_theta[:, 1, 1] = yd
    d_uv_d_theta[:, 0, 2] = 1.0
    d_uv_d_theta[:, 1, 3] = 1.0
    # d(xd, yd)/d(k1, k2, p1, p2, k3)
    dxd = [x * r2, x * r2 * r2, 2.0 * xy, r2 + 2.0 * x * x]
    dyd = [y * r2, y * r2 * r2, r2 + 2.0 * y * y, 2.0 * xy]
    if m > 8:
        dxd.append(x * r2**3)
        dyd.append(y * r2**3)
    for j, (a, b) in enumerate(zip(dxd, dyd)):
        d_uv_d_theta[:, 0, 4 + j] = fx * a + skew * b
        d_uv_d_theta[:, 1, 4 + j] = fy * b
    return uv, d_uv_d_p, d_uv_d_theta


def undistort(theta: np.ndarray, skew: float, pixels_uv: np.ndarray) -> np.ndarray:
    """Normalized undistorted coordinates ``(N, 2)`` of pixels ``(N, 2)``.

    OpenCV's iterative inverse, run to 1e-14 instead of its default 5 iterations
    (the default leaves errors of ~1e-3 px at the image corners).
    """
    fx, fy, cx, cy = theta[:4]
    pts = np.array(pixels_uv, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return np.zeros((0, 2))
    # OpenCV ignores K[0, 1]: take the skew out first (u - s yd = fx xd + cx, yd = (v - cy) / fy).
    pts[:, 0] -= skew * (pts[:, 1] - cy) / fy
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-14)
    out = cv2.undistortPoints(pts.reshape(-1, 1, 2), K, np.asarray(theta[4:], dtype=float), None, None, None, criteria)
    return out.reshape(-1, 2)


def undistort_jacobian(theta: np.ndarray, skew: float, xy: np.ndarray) -> np.ndarray:
    """``d xy / d theta`` (N, 2, len(theta)) of undistorted coordinates ``xy`` (N, 2) of fixed pixels.

    Implicit derivative of ``project(theta, xy) = uv``: ``-(d uv / d xy)^-1 d uv / d theta``.
    """
    p = np.column_stack([xy, np.ones(len(xy))])
    _, d_uv_d_p, d_uv_d_theta = project(theta, skew, p, jacobians=True)
    return -np.linalg.solve(d_uv_d_p[:, :, :2], d_uv_d_theta)


def camera_from_dict(d: dict) -> Camera:
    """From the contract's ``{"width", "height", "K", "dist"}``."""
    try:
        return Camera(int(d["width"]), int(d["height"]), np.asarray(d["K"], dtype=float), np.asarray(d["dist"], dtype=float))
    except KeyError as e:
        raise EyesyncError(f"camera is missing field {e}") from None


def look_at(p_eye: np.ndarray, p_aim: np.ndarray, x_hint: np.ndarray, roll_rad) -> np.ndarray:
    """Camera orientations (..., 3, 3) whose optical axis z points from ``p_eye`` to ``p_aim`` (..., 3) (m),
    image x as near ``x_hint`` (3,) as z allows, then turned by ``roll_rad`` (...) about z.

    Where ``x_hint`` lies along z, the frame's y axis stands in for it.
    """
    from scipy.spatial.transform import Rotation

    z = np.asarray(p_aim, dtype=float) - np.asarray(p_eye, dtype=float)
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    x_hint = np.asarray(x_hint, dtype=float)
    x = x_hint - (z @ x_hint)[..., None] * z
    fallback = np.array([0.0, 1.0, 0.0]) - z[..., 1:2] * z
    x = np.where(np.linalg.norm(x, axis=-1, keepdims=True) < 1e-6, fallback, x)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    R = np.stack([x, np.cross(z, x), z], axis=-1)
    return R @ Rotation.from_euler("z", np.asarray(roll_rad, dtype=float)[..., None]).as_matrix()
