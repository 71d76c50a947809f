"""Measured board poses against interpolated flange poses: one vectorized factor for many camera images.

For a robot that sends flange poses (not joint angles) and a vision side that sends board poses (not
corners). Unknowns: the hand-eye ``X = T_flange_camera``, the board pose ``T_base_target`` and the time
offset ``dt`` (Vector1). Image i, stamped ``t_i`` with measured ``Z_i = T_camera_target``, is seen from
the flange pose interpolated at ``t_i + dt`` (``factors.flange_interpolation``):

    P_i = (T_base_flange(t_i + dt) X)^-1 T_base_target          (predicted T_camera_target)
    e_i = [Log(R_Zi^T R_Pi), t_Pi - t_Zi]                        (6,): rad (target frame), m (camera frame)

Noise of image i: the board pose's own sigmas plus the flange poses' sigmas carried through the
interpolation, ``Sigma_i = diag(s_rot^2 I, s_trans^2 I) + ((1-s)^2 + s^2) J_A diag(f_rot^2 I, f_trans^2 I) J_A^T``
(``J_A = de/dT_base_flange``; two independent white-noise samples weighted by the interpolation
fraction ``s``), set once at the initial values as ``moving_board_factor`` does. Each residual is
whitened by its own ``Sigma_i^-1/2`` inside the factor, so that 1 700 images are one ``CustomFactor``
with a unit noise model and numpy does the per-image work (one Python call per linearization instead of
1 700).
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from eyesync.factors.flange_interpolation import interpolate_flange
from eyesync.factors.kinematics import adjoint, se3_inverse, skew_matrix
from eyesync.factors.robust import robust_scaling, scale_jacobians


def so3_right_jacobian_inverse(phi: np.ndarray) -> np.ndarray:
    """``Jr^-1(phi)`` (N, 3, 3) of rotation vectors ``phi`` (N, 3): ``Log(R Exp(d)) = phi + Jr^-1 d + O(d^2)``."""
    theta = np.linalg.norm(phi, axis=1)
    S = skew_matrix(phi)
    small = theta < 1e-5
    th = np.where(small, 1.0, theta)
    # 1/th^2 - (1 + cos th) / (2 th sin th); its series near 0 is 1/12 + th^2/720.
    c = np.where(small, 1.0 / 12.0 + theta**2 / 720.0, 1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th)))
    return np.eye(3) + 0.5 * S + c[:, None, None] * (S @ S)


def pose_pair_residual(T_camera_target: np.ndarray, stamps: np.ndarray, flange_stamps: np.ndarray,
                       T_base_flange: np.ndarray, X: np.ndarray, T_base_target: np.ndarray, dt: float,
                       jacobians: bool = False):
    """Unwhitened residuals of N measured board poses, with Jacobians.

    Parameters
    ----------
    T_camera_target : ndarray, shape (N, 4, 4)
        Measured board poses in the camera frame.
    stamps : ndarray, shape (N,)
        Camera stamps (s); exposure at robot-clock ``stamps + dt``.
    flange_stamps : ndarray, shape (K,)
        Robot-clock stamps of the flange samples (s), increasing.
    T_base_flange : ndarray, shape (K, 4, 4)
        Flange samples in the base frame.
    X : ndarray, shape (4, 4)
        ``T_flange_camera``.
    T_base_target : ndarray, shape (4, 4)
        Board pose in the base frame.
    dt : float
        Time offset (s).

    Returns
    -------
    e : ndarray, shape (N, 6)
        ``[rot (rad), trans (m)]`` per image.
    H : dict of ndarray, only with ``jacobians``
        ``"X"``, ``"T_base_target"``, ``"T_base_flange"`` (the interpolated flange pose): (N, 6, 6),
        right-tangent ``[w, v]``; ``"dt"``: (N, 6, 1); ``"s"``: (N,) interpolation fractions.
    """
    from scipy.spatial.transform import Rotation  # here: a board log's solve never loads scipy.spatial (~80 ms)

    A, V, s, _ = interpolate_flange(flange_stamps, T_base_flange, stamps + dt)
    T_bc = A @ X
    R_bc_T = np.transpose(T_bc[:, :3, :3], (0, 2, 1))
    R_P = R_bc_T @ T_base_target[:3, :3]
    t_P = np.einsum("nij,nj->ni", R_bc_T, T_base_target[:3, 3] - T_bc[:, :3, 3])
    R_Z = T_camera_target[:, :3, :3]
    e_rot = Rotation.from_matrix(np.transpose(R_Z, (0, 2, 1)) @ R_P).as_rotvec()
    e = np.concatenate([e_rot, t_P - T_camera_target[:, :3, 3]], axis=1)
    if not jacobians:
        return e, None
    n = len(e)
    Jri = so3_right_jacobian_inverse(e_rot)
    # P' = Exp(-xi) P for X' = X Exp(xi): rotation R_P Exp(-R_P^T w), translation t_P + [t_P]x w - v.
    D_left = np.zeros((n, 6, 6))
    D_left[:, :3, :3] = -Jri @ np.transpose(R_P, (0, 2, 1))
    D_left[:, 3:, :3] = skew_matrix(t_P)
    D_left[:, 3:, 3:] = -np.eye(3)
    H_T = np.zeros((n, 6, 6))
    H_T[:, :3, :3] = Jri
    H_T[:, 3:, 3:] = R_P
    # A' = A Exp(xi_A) acts on P as X's perturbation by Ad_{X^-1} xi_A.
    H_A = D_left @ adjoint(se3_inverse(X))
    H = {"X": D_left, "T_base_target": H_T, "T_base_flange": H_A, "dt": H_A @ V[:, :, None], "s": s}
    return e, H


def pose_pair_sqrt_information(T_camera_target, stamps, flange_stamps, T_base_flange, sigma_target: np.ndarray,
                               sigma_flange: np.ndarray, X0: np.ndarray, T_base_target0: np.ndarray,
                               dt0: float) -> np.ndarray:
    """Whitening matrices ``W_i = L_i^-1`` (N, 6, 6), ``Sigma_i = L_i L_i^T`` at the initial values.

    ``sigma_target`` (N, 2) and ``sigma_flange`` (K, 2) are each message's ``[rot (rad), trans (m)]``.
    """
    _, H = pose_pair_residual(T_camera_target, stamps, flange_stamps, T_base_flange, X0, T_base_target0, dt0, True)
    s = H["s"]
    _, _, _, i0 = interpolate_flange(flange_stamps, T_base_flange, stamps + dt0)
    var_f = (1.0 - s)[:, None] ** 2 * sigma_flange[i0] ** 2 + s[:, None] ** 2 * sigma_flange[i0 + 1] ** 2  # (N, 2)
    Sigma_f = np.zeros((len(s), 6, 6))
    Sigma_f[:, [0, 1, 2], [0, 1, 2]] = var_f[:, :1]
    Sigma_f[:, [3, 4, 5], [3, 4, 5]] = var_f[:, 1:]
    H_A = H["T_base_flange"]
    Sigma = H_A @ Sigma_f @ np.transpose(H_A, (0, 2, 1))
    diag = np.repeat(sigma_target**2, 3, axis=1)  # (N, 6): rot x3, trans x3
    Sigma[:, np.arange(6), np.arange(6)] += diag
    L = np.linalg.cholesky(Sigma)
    return np.linalg.inv(L)


def whitened_pose_pair(T_camera_target, stamps, flange_stamps, T_base_flange, W, X, T_base_target, dt,
                       robust="none", robust_k=3.0, jacobians=False):
    """Whitened residual (6N,) through the robust kernel, and its Jacobians (6N, 6), (6N, 6), (6N, 1).

    The kernel acts per image on its whitened RMS per component ``s = |W e| / sqrt(6)`` (a 6-vector of
    unit-variance noise has RMS ~1), square-rooted as the board corners' (``factors.robust.robust_scaling``):
    ``r' = g(s) W e`` with ``|r'|^2 / 2 = 6 rho(s)``, ``|W e|^2 / 2`` where ``rho`` is quadratic, and the
    exact Jacobian ``(g I + h u u^T) W J``.
    """
    e, H = pose_pair_residual(T_camera_target, stamps, flange_stamps, T_base_flange, X, T_base_target, dt,
                              jacobians)
    ew = np.einsum("nij,nj->ni", W, e)
    g, h = robust_scaling(np.linalg.norm(ew, axis=1) / np.sqrt(6.0), robust, robust_k)
    r = (ew * g[:, None]).ravel()
    if not jacobians:
        return r, None
    return r, {k: scale_jacobians(W @ H[k], ew, g, h).reshape(-1, H[k].shape[2])
               for k in ("X", "T_base_target", "dt")}


def _error(T_ct, stamps, flange_stamps, T_bf, W, keys, robust, robust_k, this, values, H):
    X, T_bt = values.atPose3(keys[0]).matrix(), values.atPose3(keys[1]).matrix()
    dt = float(values.atVector(keys[2])[0])
    r, J = whitened_pose_pair(T_ct, stamps, flange_stamps, T_bf, W, X, T_bt, dt, robust, robust_k, H is not None)
    if H is not None:
        H[0], H[1], H[2] = (np.asfortranarray(J[k]) for k in ("X", "T_base_target", "dt"))
    return r


def pose_pair_factor(T_camera_target: np.ndarray, stamps: np.ndarray, sigma_target: np.ndarray,
                     flange_stamps: np.ndarray, T_base_flange: np.ndarray, sigma_flange: np.ndarray,
                     key_X: int, key_T_base_target: int, key_dt: int, X0: np.ndarray, T_base_target0: np.ndarray,
                     dt0: float = 0.0, robust: str = "none", robust_k: float = 3.0,
                     variance_scale: float = 1.0) -> gtsam.CustomFactor:
    """One factor over N board poses (arrays as in ``pose_pair_residual``; sigmas (N, 2) and (K, 2)).

    The noise (whitening inside, unit model outside) is set at ``X0``, ``T_base_target0``, ``dt0``, every
    covariance times ``variance_scale`` (errors correlated between images: ``service/pose_inputs.py``).
    """
    T_ct = np.ascontiguousarray(T_camera_target, float)
    stamps = np.asarray(stamps, float)
    flange_stamps, T_bf = np.asarray(flange_stamps, float), np.ascontiguousarray(T_base_flange, float)
    W = pose_pair_sqrt_information(T_ct, stamps, flange_stamps, T_bf, np.asarray(sigma_target, float),
                                   np.asarray(sigma_flange, float), X0, T_base_target0, dt0)
    W = W / np.sqrt(variance_scale)
    keys = [key_X, key_T_base_target, key_dt]
    fn = partial(_error, T_ct, stamps, flange_stamps, T_bf, W, keys, robust, robust_k)
    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(6 * len(stamps)), gtsam.KeyVector(keys), fn)
