"""Reprojection of all corners of one board image: one factor per image.

Unknowns: the hand-eye ``X = T_flange_camera``, the board pose ``T_base_target``,
the flange pose of this view ``T_base_flange`` and, optionally, the intrinsics
``theta`` (see ``factors.camera``). The residual stacks every corner,

    e = project(theta, (T_base_flange X)^-1 T_base_target p_target) - uv_measured,

shape (2N,), ordered ``u0, v0, u1, v1, ...``. One vectorized factor per image is
6-13x cheaper to linearize than one factor per corner (docs/stack.md, "GTSAM from Python").
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from eyesync.factors.camera import project
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import skew_matrix
from eyesync.factors.robust import robust_scaling, scale_jacobians


def transform_points(T: gtsam.Pose3, p: np.ndarray, jacobian: bool = False):
    """``T p`` for points ``p`` (N, 3) and, optionally, ``d(T p)/d xi`` (N, 3, 6).

    ``xi = [w, v]`` perturbs ``T`` on the right (GTSAM's ``Pose3`` chart).
    """
    R = T.rotation().matrix()
    q = p @ R.T + T.translation()
    if not jacobian:
        return q, None
    D = np.empty((len(p), 3, 6))
    D[:, :, :3] = -R @ skew_matrix(p)  # d(R (p + w x p))/dw = -R [p]x
    D[:, :, 3:] = R
    return q, D


def board_residual(
    uv: np.ndarray,
    p_target: np.ndarray,
    X: gtsam.Pose3,
    T_base_flange: gtsam.Pose3,
    T_base_target: gtsam.Pose3,
    theta: np.ndarray,
    skew: float,
    pixel_sigma: float = 1.0,
    robust: str = "none",
    robust_k: float = 3.0,
    jacobians: bool = False,
    *,
    compiled: bool = False,
):
    """Stacked reprojection residual of one image, with its Jacobians.

    Parameters
    ----------
    uv : ndarray, shape (N, 2)
        Detected corners (px).
    p_target : ndarray, shape (N, 3)
        The corners' board coordinates (target frame, m).
    X, T_base_flange, T_base_target : gtsam.Pose3
        ``T_flange_camera``, the flange pose of this view and the board pose.
    theta : ndarray, shape (8,) or (9,)
        Intrinsics ``[fx, fy, cx, cy, k1, k2, p1, p2(, k3)]``.
    skew : float
        ``K[0, 1]``, held fixed.
    pixel_sigma, robust, robust_k
        Only used for the per-point robust kernel (``factors.robust.robust_scaling``).
    compiled : bool
        The corners by ``factors.kernels.board.board_points`` (one call instead of ~70 numpy calls);
        ``False``: ``factors.camera.project`` and numpy, the reference.

    Returns
    -------
    e : ndarray, shape (2N,)
    H : dict of ndarray, only with ``jacobians``
        ``"X"``, ``"T_base_flange"``, ``"T_base_target"``: (2N, 6); ``"theta"``: (2N, len(theta)).
    """
    H_bc_bf, H_bc_X = np.empty((6, 6), order="F"), np.empty((6, 6), order="F")
    H_ct_bc, H_ct_bt = np.empty((6, 6), order="F"), np.empty((6, 6), order="F")
    T_base_camera = T_base_flange.compose(X, H_bc_bf, H_bc_X)
    T_camera_target = T_base_camera.between(T_base_target, H_ct_bc, H_ct_bt)
    if compiled:
        return _corners_compiled(uv, p_target, T_camera_target, theta, skew, pixel_sigma, robust, robust_k,
                                 jacobians, H_bc_bf, H_ct_bc)
    p_cam, D_pose = transform_points(T_camera_target, p_target, jacobians)
    # A point behind the camera has no projection: give it no weight rather than a wild residual.
    front = p_cam[:, 2] > 1e-6
    p_safe = np.where(front[:, None], p_cam, np.array([0.0, 0.0, 1.0]))
    pred, d_uv_d_p, d_uv_d_theta = project(theta, skew, p_safe, jacobians)
    err = pred - uv
    g, h = robust_scaling(np.linalg.norm(err, axis=1) / pixel_sigma, robust, robust_k)
    g, h = g * front, h * front
    e = (err * g[:, None]).ravel()
    if not jacobians:
        return e, None
    n = len(uv)
    d_uv_d_xi = scale_jacobians(np.einsum("nij,njk->nik", d_uv_d_p, D_pose), err, g, h)  # (N, 2, 6)
    J_ct = d_uv_d_xi.reshape(2 * n, 6)
    J_bc = J_ct @ H_ct_bc
    H = {
        "X": J_bc @ H_bc_X,
        "T_base_flange": J_bc @ H_bc_bf,
        "T_base_target": J_ct @ H_ct_bt,
        "theta": scale_jacobians(d_uv_d_theta, err, g, h).reshape(2 * n, -1),
    }
    return e, H


def _corners_compiled(uv, p_target, T_camera_target: gtsam.Pose3, theta, skew, pixel_sigma, robust, robust_k,
                      jacobians, H_bc_bf, H_ct_bc):
    """``board_residual``'s corners by the kernel; GTSAM's chain rule for the poses (compose's and
    between's Jacobians w.r.t. ``X`` and ``T_base_target`` are the identity)."""
    from eyesync.factors.kernels.board import board_points  # numba loads at the first evaluation
    from eyesync.factors.kernels.line import ROBUST_CODES

    if robust not in ROBUST_CODES:
        raise EyesyncError(f"robust kind must be one of {tuple(ROBUST_CODES)}, got {robust!r}")
    M = T_camera_target.matrix()  # column-major from GTSAM: the kernel takes C-ordered arrays
    R, t = np.ascontiguousarray(M[:3, :3]), np.ascontiguousarray(M[:3, 3])
    p, uv = np.ascontiguousarray(p_target, dtype=float), np.ascontiguousarray(uv, dtype=float)
    e, J_ct, J_theta = board_points(R, t, p, uv, np.ascontiguousarray(theta, dtype=float), float(skew),
                                    float(pixel_sigma), ROBUST_CODES[robust], float(robust_k), bool(jacobians))
    if not jacobians:
        return e, None
    J_X = J_ct @ H_ct_bc
    return e, {"X": J_X, "T_base_flange": J_X @ H_bc_bf, "T_base_target": J_ct, "theta": J_theta}


def _error(uv, p_target, theta_fixed, skew, keys, sigma, robust, robust_k, this, values, H):
    k_X, k_bf, k_bt = keys[:3]
    theta = values.atVector(keys[3]) if len(keys) > 3 else theta_fixed
    e, J = board_residual(
        uv, p_target, values.atPose3(k_X), values.atPose3(k_bf), values.atPose3(k_bt),
        theta, skew, sigma, robust, robust_k, jacobians=H is not None, compiled=True,
    )
    if H is not None:
        H[0] = np.asfortranarray(J["X"])
        H[1] = np.asfortranarray(J["T_base_flange"])
        H[2] = np.asfortranarray(J["T_base_target"])
        if len(keys) > 3:
            H[3] = np.asfortranarray(J["theta"])
    return e


def board_factor(
    uv: np.ndarray,
    p_target: np.ndarray,
    key_X: int,
    key_T_base_flange: int,
    key_T_base_target: int,
    pixel_sigma: float,
    theta: np.ndarray,
    skew: float,
    key_theta: int | None = None,
    robust: str = "none",
    robust_k: float = 3.0,
) -> gtsam.CustomFactor:
    """The factor of one board image.

    With ``key_theta`` the intrinsics are a variable (``theta`` is then unused);
    without, they are held at ``theta``.
    """
    keys = [key_X, key_T_base_flange, key_T_base_target] + ([key_theta] if key_theta is not None else [])
    noise = gtsam.noiseModel.Isotropic.Sigma(2 * len(uv), pixel_sigma)
    # Writable C-ordered float64 copies: numba compiles read-only or strided arrays as other types.
    fn = partial(_error, np.array(uv, dtype=float), np.array(p_target, dtype=float), np.array(theta, dtype=float),
                 float(skew), keys, pixel_sigma, robust, robust_k)
    return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), fn)
