"""The static board views of one problem evaluated together: every image's corners, every view's FK.

The graph keeps one factor per image (``factors.board_factor``'s residual) and one per flange pose
(``factors.robot_pose_factor``'s), so QR still eliminates view by view. But GTSAM evaluates them one at a
time, and in numpy each image costs ~70 small calls (~350 us with Jacobians) and each DH Jacobian ~175
us. Here the first factor GTSAM evaluates at a linearization point evaluates every view at once (one
pass of numpy over all corners, one batched DH Jacobian over all joint vectors) and the factors after it
take their rows; a factor whose inputs differ from those the batch was computed at recomputes it. The
formulas are the numpy references' (``board_residual(compiled=False)``, ``pose_residual``), written out
over all corners; ``tests/test_board_views.py`` holds every factor to the per-view factors' numbers to
1e-10. No numba kernel runs: a board log's ``eyesync solve`` does not pay numba's load, first dispatch and
exit (~0.5 s).

    e_i = project(theta, T_camera_target_i p_target) - uv_i,   T_camera_target_i = (T_base_flange_i X)^-1 T_base_target
    e_pose_i = Log( FK(q_i; dh + S c)^-1 T_base_flange_i )
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from eyesync.factors.camera import project
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import Robot
from eyesync.factors.line_factor import adjoint
from eyesync.factors.robot_pose_factor import _log_between
from eyesync.factors.robust import sqrt_weights


def corners_batch(R: np.ndarray, t: np.ndarray, bounds: np.ndarray, p_target: np.ndarray, uv: np.ndarray,
                  theta: np.ndarray, skew: float, pixel_sigma: float, robust: str, robust_k: float,
                  jacobians: bool, theta_jacobian: bool = True):
    """Weighted reprojection residuals of the corners of many images, each through its own pose.

    ``factors.camera.project`` of every corner at once, and ``board_residual``'s chain rule written out
    (as ``factors.kernels.board.board_points`` does per image): ``d e / d p_camera`` is ``a`` (2, 3) per
    corner, and the derivative along ``xi = [w, v]`` is ``[(q x a) R, a R]`` with ``q = R p_target``.

    Parameters
    ----------
    R, t : ndarray, shape (V, 3, 3) and (V, 3)
        ``T_camera_target`` of each image.
    bounds : ndarray of int, shape (V + 1,)
        Image ``j``'s corners are rows ``bounds[j]:bounds[j + 1]`` of ``p_target`` and ``uv``.
    p_target, uv : ndarray, shape (N, 3) and (N, 2)
        Board coordinates (m) and detections (px) of the corners.
    theta, skew, pixel_sigma, robust, robust_k, jacobians
        As ``factors.board_factor.board_residual``.
    theta_jacobian : bool
        Also ``d e / d theta`` (with ``jacobians``; the intrinsics are a variable).

    Returns
    -------
    e : ndarray, shape (2N,)
        ``u0, v0, u1, ...``, each corner weighted by its robust weight (0 behind the camera).
    J_ct : ndarray, shape (2N, 6), or None
        ``d e / d xi`` of each corner's ``T_camera_target`` (right perturbation ``[w, v]``).
    J_theta : ndarray, shape (2N, len(theta)), or None
    """
    views = [slice(bounds[j], bounds[j + 1]) for j in range(len(R))]
    q = np.empty_like(p_target)  # R p_target per image
    for j, c in enumerate(views):
        q[c] = p_target[c] @ R[j].T
    p_cam = q + np.repeat(t, np.diff(bounds), axis=0)
    # A point behind the camera has no projection: no weight rather than a wild residual (board_residual).
    front = p_cam[:, 2] > 1e-6
    p_front = np.where(front[:, None], p_cam, np.array([0.0, 0.0, 1.0]))
    proj, d_uv_d_p, d_uv_d_theta = project(theta, skew, p_front, jacobians=jacobians)
    eu, ev = proj[:, 0] - uv[:, 0], proj[:, 1] - uv[:, 1]
    w = sqrt_weights(np.sqrt(eu * eu + ev * ev) / pixel_sigma, robust, robust_k) * front
    n = len(uv)
    e = np.empty(2 * n)
    e[0::2], e[1::2] = eu * w, ev * w
    if not jacobians:
        return e, None, None
    a = d_uv_d_p * w[:, None, None]  # d e / d p_camera (n, 2, 3), weighted
    # d p_camera / d w = -R [p]x = -[q]x R, so a (-[q]x R) = (q x a)^T R; d p_camera / d v = R
    qa = np.empty((n, 2, 6))
    qx, qy, qz = q[:, 0, None], q[:, 1, None], q[:, 2, None]
    a0, a1, a2 = a[:, :, 0], a[:, :, 1], a[:, :, 2]
    qa[:, :, 0], qa[:, :, 1], qa[:, :, 2] = qy * a2 - qz * a1, qz * a0 - qx * a2, qx * a1 - qy * a0
    qa[:, :, 3:] = a
    qa = qa.reshape(2 * n, 6)
    J = np.empty((2 * n, 6))
    for j, c in enumerate(views):
        r = slice(2 * c.start, 2 * c.stop)
        J[r, :3] = qa[r, :3] @ R[j]
        J[r, 3:] = qa[r, 3:] @ R[j]
    J_theta = (d_uv_d_theta * w[:, None, None]).reshape(2 * n, -1) if theta_jacobian else None
    return e, J, J_theta


class BoardViews:
    """The corners of the static views of one graph, evaluated together at one linearization point.

    ``uv`` and ``p_target``: per view (N_i, 2) px and (N_i, 3) m; ``flange_keys``: each view's
    ``T_base_flange`` variable. Build the factors with :meth:`factor`.
    """

    def __init__(self, uv: list[np.ndarray], p_target: list[np.ndarray], *, key_X: int, key_T_base_target: int,
                 flange_keys: list[int], pixel_sigma: float, theta: np.ndarray, skew: float,
                 key_theta: int | None = None, robust: str = "none", robust_k: float = 3.0):
        if robust not in ("none", "huber", "cauchy"):
            raise EyesyncError(f"robust kind must be one of ('none', 'huber', 'cauchy'), got {robust!r}")
        sizes = [len(u) for u in uv]
        self.bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)  # view i's corners: bounds[i]:bounds[i + 1]
        self.rows = 2 * self.bounds  # and its residual rows
        self.uv = np.concatenate([np.asarray(u, dtype=float).reshape(-1, 2) for u in uv]) if uv else np.zeros((0, 2))
        self.p_target = (np.concatenate([np.asarray(p, dtype=float).reshape(-1, 3) for p in p_target]) if uv
                         else np.zeros((0, 3)))
        self.key_X, self.key_T_base_target, self.flange_keys = key_X, key_T_base_target, list(flange_keys)
        self.pixel_sigma, self.theta, self.skew = float(pixel_sigma), np.array(theta, dtype=float), float(skew)
        self.key_theta, self.robust, self.robust_k = key_theta, robust, float(robust_k)
        self._at = None  # (X, T_base_target, [T_base_flange], theta bytes, jacobians) the rows below are at
        self._e = self._H = None  # per view: residual (2N_i,), Jacobian blocks in the keys' order

    def factor(self, i: int) -> gtsam.CustomFactor:
        """The factor of view ``i``: keys ``X``, its ``T_base_flange``, ``T_base_target`` (, ``theta``)."""
        keys = [self.key_X, self.flange_keys[i], self.key_T_base_target] + (
            [self.key_theta] if self.key_theta is not None else [])
        noise = gtsam.noiseModel.Isotropic.Sigma(int(self.rows[i + 1] - self.rows[i]), self.pixel_sigma)
        return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), partial(self._error, i, keys))

    def _evaluate(self, values: gtsam.Values, X: gtsam.Pose3, T_bt: gtsam.Pose3, theta: np.ndarray,
                  jacobians: bool) -> None:
        """Every view at ``values``: residuals and, with ``jacobians``, each factor's Jacobian blocks."""
        T_bf = [values.atPose3(k) for k in self.flange_keys]
        M = np.array([T.compose(X).between(T_bt).matrix() for T in T_bf])  # T_camera_target per view
        R, t = M[:, :3, :3], M[:, :3, 3]
        e, J_ct, J_theta = corners_batch(R, t, self.bounds, self.p_target, self.uv, theta, self.skew,
                                         self.pixel_sigma, self.robust, self.robust_k, jacobians,
                                         self.key_theta is not None)
        rows = [slice(self.rows[j], self.rows[j + 1]) for j in range(len(T_bf))]
        self._e = [e[r] for r in rows]
        self._H = None
        if jacobians:
            # GTSAM's chain rule, its Jacobians written out: T_camera_target = between(compose(T_bf, X), T_bt),
            # d/d T_base_camera = -Ad(T_camera_target^-1), d T_base_camera / d T_bf = Ad(X^-1); identity for
            # X and T_base_target.
            M_inv = np.zeros_like(M)  # T_target_camera per view
            M_inv[:, :3, :3] = np.swapaxes(R, 1, 2)
            M_inv[:, :3, 3] = -np.einsum("vji,vj->vi", R, t)
            M_inv[:, 3, 3] = 1.0
            H_ct_bc = -adjoint(M_inv)
            H_bc_bf = adjoint(X.inverse().matrix())
            self._H = []
            for j, r in enumerate(rows):
                J_X = J_ct[r] @ H_ct_bc[j]
                self._H.append([J_X, J_X @ H_bc_bf, J_ct[r]] + ([J_theta[r]] if J_theta is not None else []))
        self._at = (X, T_bt, T_bf, theta.tobytes(), jacobians)

    def _error(self, i, keys, this, values, H):
        X, T_bf, T_bt = values.atPose3(keys[0]), values.atPose3(keys[1]), values.atPose3(keys[2])
        theta = values.atVector(keys[3]) if len(keys) > 3 else self.theta
        at = self._at
        # the rows of the last evaluation are this factor's when its own inputs are those it was computed at
        if at is None or (H is not None and not at[4]) or not (
                T_bf.equals(at[2][i], 0.0) and X.equals(at[0], 0.0) and T_bt.equals(at[1], 0.0)
                and theta.tobytes() == at[3]):
            self._evaluate(values, X, T_bt, theta, H is not None)
        if H is not None:
            for k, block in enumerate(self._H[i]):
                H[k] = np.asfortranarray(block)
        return self._e[i].copy()


class FlangePoses:
    """``T_base_flange`` of each static view tied to FK of its measured joints, every view's FK at once.

    ``q`` (V, n) rad; ``params`` the DH corrections (indices into the robot's 4 n) that the variable
    ``key_corrections`` holds, or none (FK is then a constant of each factor). A DH ``Robot`` only.
    """

    def __init__(self, robot: Robot, q: np.ndarray, joint_sigma: float, flange_keys: list[int],
                 key_corrections: int | None = None, params: tuple[int, ...] = ()):
        if not isinstance(robot, Robot):
            raise EyesyncError(f"FlangePoses needs a DH Robot, got {type(robot).__name__}")
        self.robot, self.q = robot, np.ascontiguousarray(np.asarray(q, dtype=float).reshape(len(flange_keys), -1))
        self.flange_keys, self.key_corrections = list(flange_keys), key_corrections
        self.idx = np.asarray(params if key_corrections is not None else (), dtype=np.intp)
        T0, J0 = robot.dh_jacobian_batch(self.q) if len(self.q) else (np.zeros((0, 4, 4)), np.zeros((0, 6, 0)))
        J_q = J0[:, :, 0::4]  # theta_offset columns are the joint columns (pose_covariance)
        # J Sigma_q J^T in the flange tangent space, with a 1e-18 floor for PD-ness (pose_covariance)
        self.covariance = joint_sigma**2 * (J_q @ np.swapaxes(J_q, 1, 2)) + 1e-18 * np.eye(6)
        self.T_fixed = [gtsam.Pose3(T) for T in T0]  # FK at the Setup's robot: the factors without corrections
        self._c = None  # bytes of the corrections the batch below was computed at
        self._jacobians = False
        self._T = self._J = None

    def factor(self, i: int) -> gtsam.NonlinearFactor:
        """The factor of view ``i``: keys its ``T_base_flange`` (, the corrections).

        Without corrections FK is a constant and the residual ``Log(FK^-1 T_base_flange)`` is GTSAM's own
        ``PriorFactorPose3`` on ``FK`` (Pose3's chart is Exp/Log): a C++ factor, ~3 us a linearization where
        the Python one took ~25 us; the same numbers to ~1e-14.
        """
        noise = gtsam.noiseModel.Gaussian.Covariance(self.covariance[i])
        if self.key_corrections is None:
            return gtsam.PriorFactorPose3(self.flange_keys[i], self.T_fixed[i], noise)
        keys = [self.flange_keys[i], self.key_corrections]
        return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), partial(self._error, i, keys))

    def _evaluate(self, c: np.ndarray, jacobians: bool) -> None:
        delta = np.zeros(self.robot.n_params)
        delta[self.idx] = c
        if jacobians:
            self._T, J = self.robot.dh_jacobian_batch(self.q, delta)
            self._J = J[:, :, self.idx]
        else:
            self._T, self._J = self.robot.fk_batch(self.q, delta), None
        self._c, self._jacobians = c.tobytes(), jacobians

    def _error(self, i, keys, this, values, H):
        T_bf = values.atPose3(keys[0])
        c = values.atVector(keys[1])
        if not (self._c is not None and (self._jacobians or H is None) and c.tobytes() == self._c):
            self._evaluate(c, H is not None)
        if H is None:
            return gtsam.Pose3.Logmap(gtsam.Pose3(self._T[i]).between(T_bf))
        e, H_bf, H_c = _log_between(self._T[i], T_bf, self._J[i])
        H[0] = np.asfortranarray(H_bf)
        H[1] = np.asfortranarray(H_c)
        return e
