"""A board image taken while the robot moves: its flange pose is interpolated at ``stamp + dt``.

Unknowns: X, the board pose, the time offset dt (Vector1), optionally the DH
corrections and the intrinsics. No flange-pose variable: the joint noise of the
interpolated angles enters the image's noise model instead,
``Sigma = sigma_px^2 I + sigma_q^2 w2 U U^T``, ``U = d uv / d q`` (2N x 6), which
is what eliminating a flange variable tied by the robot pose factor would give.
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from eyesync.factors.board_factor import board_residual
from eyesync.factors.errors import EyesyncError
from eyesync.factors.exposure import corrected_dh_arrays, exposure_flange_poses, fit_half_window
from eyesync.factors.kinematics import Robot, adjoint, se3_inverse


def moving_board_residual(uv, p_target, joints, *, stamp: float, robot: Robot, params, X: gtsam.Pose3,
                          T_base_target: gtsam.Pose3, dt: float, c, theta, skew: float, pixel_sigma: float = 1.0,
                          robust: str = "none", robust_k: float = 3.0, jacobians: bool = False,
                          compiled: bool = True, half_window: int | None = None):
    """Residual (2N,) and Jacobians: "X", "T_base_target" (2N, 6), "dt" (2N, 1), "c" (2N, m), "theta", "q" (2N, 6).

    ``compiled``: the corners by ``factors.kernels.board`` (one call instead of ~70 numpy calls per
    linearization); ``False``: ``board_residual``, the reference. ``half_window``: the exposure fit's
    (``factors.exposure.fit_half_window`` of the joint stamps when None; a factor finds it once).
    """
    if half_window is None:
        half_window = fit_half_window(joints[0])
    if compiled and isinstance(robot, Robot) and len(joints[0]) >= 2 * half_window:
        return _moving_board_compiled(uv, p_target, joints, stamp + dt, robot, params, X, T_base_target, c, theta,
                                      skew, pixel_sigma, robust, robust_k, jacobians, half_window)
    T, V, J_c, J_q, w2 = exposure_flange_poses(robot, joints[0], joints[1], np.array([stamp + dt]), params, c,
                                               compiled=compiled)
    if compiled:
        e, H = _board_compiled(uv, p_target, X, T[0], T_base_target, theta, skew, pixel_sigma, robust, robust_k,
                               jacobians)
    else:
        e, H = board_residual(uv, p_target, X, gtsam.Pose3(T[0]), T_base_target, theta, skew, pixel_sigma, robust,
                              robust_k, jacobians)
    if not jacobians:
        return e, None
    H_bf = H.pop("T_base_flange")
    H["dt"] = (H_bf @ V[0])[:, None]
    H["c"] = H_bf @ J_c[0]
    H["q"] = H_bf @ J_q[0]
    H["w2"] = w2[0]
    return e, H


_DEGREE = 3  # smooth_joints' default, as exposure_flange_poses fits them (the window: fit_half_window)


def _moving_board_compiled(uv, p_target, joints, t: float, robot: Robot, params, X: gtsam.Pose3,
                           T_base_target: gtsam.Pose3, c, theta, skew, pixel_sigma, robust, robust_k, jacobians,
                           half_window: int):
    """A DH robot's ``moving_board_residual`` as one kernel call (``factors.kernels.board.moving_board``)."""
    from eyesync.factors.kernels import board as kernel  # numba loads at the first linearization
    from eyesync.factors.kernels.line import ROBUST_CODES

    if robust not in ROBUST_CODES:
        raise EyesyncError(f"robust kind must be one of {tuple(ROBUST_CODES)}, got {robust!r}")
    dh, T_last, joint_cols = corrected_dh_arrays(robot, params, c)
    ok, e, H_X, H_bt, H_dt, H_c, H_th, H_q, w2 = kernel.moving_board(
        joints[0], joints[1], float(t), int(half_window), _DEGREE, dh, robot.modified, T_last, joint_cols,
        np.asarray(params, dtype=np.int64), X.matrix(), T_base_target.matrix(), p_target, uv,
        np.ascontiguousarray(theta, dtype=float), float(skew), float(pixel_sigma), ROBUST_CODES[robust],
        float(robust_k), bool(jacobians))
    if not ok:
        raise EyesyncError("an exposure time lies outside the joint states received")
    if not jacobians:
        return e, None
    return e, {"X": H_X, "T_base_target": H_bt, "theta": H_th, "dt": H_dt, "c": H_c, "q": H_q, "w2": w2}


def _board_compiled(uv, p_target, X: gtsam.Pose3, T_base_flange: np.ndarray, T_base_target: gtsam.Pose3, theta,
                    skew, pixel_sigma, robust, robust_k, jacobians):
    """``board_residual`` with its per-corner part in ``factors.kernels.board.board_points``."""
    from eyesync.factors.kernels import board as kernel  # numba loads at the first linearization
    from eyesync.factors.kernels.line import ROBUST_CODES

    if robust not in ROBUST_CODES:
        raise EyesyncError(f"robust kind must be one of {tuple(ROBUST_CODES)}, got {robust!r}")
    X_m = X.matrix()
    T_base_camera = T_base_flange @ X_m
    T_camera_target = se3_inverse(T_base_camera) @ T_base_target.matrix()
    e, J_ct, J_theta = kernel.board_points(
        np.ascontiguousarray(T_camera_target[:3, :3]), np.ascontiguousarray(T_camera_target[:3, 3]), p_target, uv,
        np.ascontiguousarray(theta, dtype=float), float(skew), float(pixel_sigma), ROBUST_CODES[robust],
        float(robust_k), bool(jacobians))
    if not jacobians:
        return e, None
    # GTSAM's chain rules: between's d/d T_base_camera is -Ad(T_camera_target^-1); compose's d/d X is I,
    # d/d T_base_flange is Ad(X^-1).
    J_bc = -J_ct @ adjoint(se3_inverse(T_camera_target))
    return e, {"X": J_bc, "T_base_flange": J_bc @ adjoint(se3_inverse(X_m)), "T_base_target": J_ct,
               "theta": J_theta}


def _error(uv, p_target, joints, half_window, stamp, robot, params, theta_fixed, skew, keys, has_c, has_theta,
           sigma, robust, robust_k, this, values, H):
    X, T_bt = values.atPose3(keys[0]), values.atPose3(keys[1])
    dt = float(values.atVector(keys[2])[0])
    i = 3
    c = None
    if has_c:
        c = values.atVector(keys[i])
        i += 1
    theta = values.atVector(keys[i]) if has_theta else theta_fixed
    e, J = moving_board_residual(uv, p_target, joints, stamp=stamp, robot=robot, params=params, X=X,
                                 T_base_target=T_bt, dt=dt, c=c, theta=theta, skew=skew, pixel_sigma=sigma,
                                 robust=robust, robust_k=robust_k, jacobians=H is not None, half_window=half_window)
    if H is not None:
        H[0], H[1], H[2] = (np.asfortranarray(J[k]) for k in ("X", "T_base_target", "dt"))
        i = 3
        if has_c:
            H[i] = np.asfortranarray(J["c"])
            i += 1
        if has_theta:
            H[i] = np.asfortranarray(J["theta"])
    return e


def moving_board_factor(uv, p_target, joints: tuple[np.ndarray, np.ndarray], *, stamp: float, robot: Robot,
                        params: tuple[int, ...], key_X: int, key_T_base_target: int, key_dt: int,
                        key_c: int | None, key_theta: int | None, theta: np.ndarray, skew: float,
                        pixel_sigma: float, joint_sigma: float, dt0: float = 0.0, c0: np.ndarray | None = None,
                        X0: gtsam.Pose3 | None = None, T_base_target0: gtsam.Pose3 | None = None,
                        robust: str = "none", robust_k: float = 3.0) -> gtsam.CustomFactor:
    """The factor of one moving board image; the joint-noise covariance is set at ``dt0, c0, X0, T0``."""
    keys = [key_X, key_T_base_target, key_dt] + ([key_c] if key_c is not None else []) + \
           ([key_theta] if key_theta is not None else [])
    uv, p_target = np.ascontiguousarray(uv, dtype=float), np.ascontiguousarray(p_target, dtype=float)
    joints = (np.ascontiguousarray(joints[0], dtype=float), np.ascontiguousarray(joints[1], dtype=float))
    cov = pixel_sigma**2 * np.eye(2 * len(uv))
    if joint_sigma > 0 and X0 is not None and T_base_target0 is not None:
        _, J = moving_board_residual(uv, p_target, joints, stamp=stamp, robot=robot, params=params, X=X0,
                                     T_base_target=T_base_target0, dt=dt0, c=c0 if key_c is not None else None,
                                     theta=theta, skew=skew, jacobians=True)
        cov += joint_sigma**2 * J["w2"] * J["q"] @ J["q"].T
    noise = gtsam.noiseModel.Gaussian.Covariance(cov)
    fn = partial(_error, uv, p_target, joints, fit_half_window(joints[0]), float(stamp), robot, tuple(params) if key_c is not None else (),
                 np.asarray(theta, float), float(skew), keys, key_c is not None, key_theta is not None,
                 pixel_sigma, robust, robust_k)
    return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), fn)
