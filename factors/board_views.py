"""The static board views of one problem evaluated together: every image's corners, every view's FK.

The graph keeps one factor per image (``factors.board_factor``'s residual) and one per flange pose
(``factors.robot_pose_factor``'s), so QR still eliminates view by view. But GTSAM evaluates them one at a
time, and in numpy each image costs ~70 small calls (~350 us with Jacobians) and each DH Jacobian ~175
us. Here the first factor GTSAM evaluates at a linearization point evaluates every view at once (one
pass of numpy over all corners, one batched DH Jacobian over all joint vectors) and the factors after it
take their rows; a factor whose inputs differ from those the batch was computed at recomputes it. The
numbers are the numpy references' (``board_residual(compiled=False)``, ``pose_residual``), and no numba
kernel runs: a board log's ``eyesync solve`` does not pay numba's load and first dispatch (~0.5 s).

    e_i = project(theta, T_camera_target_i p_target) - uv_i,   T_camera_target_i = (T_base_flange_i X)^-1 T_base_target
    e_pose_i = Log( FK(q_i; dh + S c)^-1 T_base_flange_i )
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from eyesync.factors.board_factor import skew_rows
from eyesync.factors.camera import project
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import Robot
from eyesync.factors.robot_pose_factor import _log_between
from eyesync.factors.robust import sqrt_weights


def corners_batch(R: np.ndarray, t: np.ndarray, view: np.ndarray, p_target: np.ndarray, uv: np.ndarray,
                  theta: np.ndarray, skew: float, pixel_sigma: float, robust: str, robust_k: float,
                  jacobians: bool):
    """Weighted reprojection residuals of the corners of many images, each through its own pose.

    Parameters
    ----------
    R, t : ndarray, shape (V, 3, 3) and (V, 3)
        ``T_camera_target`` of each image.
    view : ndarray of int, shape (N,)
        The image of each corner.
    p_target, uv : ndarray, shape (N, 3) and (N, 2)
        Board coordinates (m) and detections (px) of the corners.
    theta, skew, pixel_sigma, robust, robust_k, jacobians
        As ``factors.board_factor.board_residual``.

    Returns
    -------
    e : ndarray, shape (2N,)
        ``u0, v0, u1, ...``, each corner weighted by its robust weight (0 behind the camera).
    J_ct : ndarray, shape (2N, 6), or None
        ``d e / d xi`` of each corner's ``T_camera_target`` (right perturbation ``[w, v]``).
    J_theta : ndarray, shape (2N, len(theta)), or None
    """
    Rn = R[view]
    p_cam = np.einsum("nij,nj->ni", Rn, p_target) + t[view]
    # A point behind the camera has no projection: no weight rather than a wild residual (board_residual).
    front = p_cam[:, 2] > 1e-6
    p_safe = np.where(front[:, None], p_cam, np.array([0.0, 0.0, 1.0]))
    pred, d_uv_d_p, d_uv_d_theta = project(theta, skew, p_safe, jacobians)
    err = pred - uv
    w = sqrt_weights(np.linalg.norm(err, axis=1) / pixel_sigma, robust, robust_k) * front
    e = (err * w[:, None]).ravel()
    if not jacobians:
        return e, None, None
    n = len(uv)
    D = np.empty((n, 3, 6))
    D[:, :, :3] = -Rn @ skew_rows(p_target)  # d(R (p + w x p))/dw = -R [p]x
    D[:, :, 3:] = Rn
    J_ct = (np.matmul(d_uv_d_p, D) * w[:, None, None]).reshape(2 * n, 6)
    return e, J_ct, (d_uv_d_theta * w[:, None, None]).reshape(2 * n, -1)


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
        self.rows = np.concatenate([[0], np.cumsum(sizes)]) * 2  # view i's residual rows: rows[i]:rows[i + 1]
        self.view = np.repeat(np.arange(len(uv)), sizes)
        self.uv = np.concatenate([np.asarray(u, dtype=float).reshape(-1, 2) for u in uv]) if uv else np.zeros((0, 2))
        self.p_target = (np.concatenate([np.asarray(p, dtype=float).reshape(-1, 3) for p in p_target]) if uv
                         else np.zeros((0, 3)))
        self.key_X, self.key_T_base_target, self.flange_keys = key_X, key_T_base_target, list(flange_keys)
        self.pixel_sigma, self.theta, self.skew = float(pixel_sigma), np.array(theta, dtype=float), float(skew)
        self.key_theta, self.robust, self.robust_k = key_theta, robust, float(robust_k)
        self._M = None  # (V, 4, 4): each view's T_camera_target the batch below was computed at
        self._theta_at = None
        self._jacobians = False
        self._e = self._J = self._J_theta = None

    def factor(self, i: int) -> gtsam.CustomFactor:
        """The factor of view ``i``: keys ``X``, its ``T_base_flange``, ``T_base_target`` (, ``theta``)."""
        keys = [self.key_X, self.flange_keys[i], self.key_T_base_target] + (
            [self.key_theta] if self.key_theta is not None else [])
        noise = gtsam.noiseModel.Isotropic.Sigma(int(self.rows[i + 1] - self.rows[i]), self.pixel_sigma)
        return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), partial(self._error, i, keys))

    def _evaluate(self, values: gtsam.Values, X: gtsam.Pose3, T_bt: gtsam.Pose3, theta: np.ndarray,
                  jacobians: bool) -> None:
        M = np.array([values.atPose3(k).compose(X).between(T_bt).matrix() for k in self.flange_keys])
        self._e, self._J, self._J_theta = corners_batch(
            M[:, :3, :3], M[:, :3, 3], self.view, self.p_target, self.uv, theta, self.skew, self.pixel_sigma,
            self.robust, self.robust_k, jacobians)
        self._M, self._theta_at, self._jacobians = M, theta.copy(), jacobians

    def _error(self, i, keys, this, values, H):
        X, T_bf, T_bt = values.atPose3(keys[0]), values.atPose3(keys[1]), values.atPose3(keys[2])
        theta = values.atVector(keys[3]) if len(keys) > 3 else self.theta
        jac = H is not None
        H_bc_bf, H_bc_X = np.empty((6, 6), order="F"), np.empty((6, 6), order="F")
        H_ct_bc, H_ct_bt = np.empty((6, 6), order="F"), np.empty((6, 6), order="F")
        T_ct = T_bf.compose(X, H_bc_bf, H_bc_X).between(T_bt, H_ct_bc, H_ct_bt)
        if not (self._M is not None and (self._jacobians or not jac) and np.array_equal(self._M[i], T_ct.matrix())
                and np.array_equal(self._theta_at, theta)):
            self._evaluate(values, X, T_bt, theta, jac)
        rows = slice(self.rows[i], self.rows[i + 1])
        if jac:
            J_ct = self._J[rows]
            J_X = J_ct @ H_ct_bc  # compose's and between's Jacobians w.r.t. X and T_base_target: identity
            H[0] = np.asfortranarray(J_X)
            H[1] = np.asfortranarray(J_X @ H_bc_bf)
            H[2] = np.asfortranarray(J_ct)
            if len(keys) > 3:
                H[3] = np.asfortranarray(self._J_theta[rows])
        return self._e[rows].copy()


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
        self._c = None  # corrections the batch below was computed at
        self._jacobians = False
        self._T = self._J = None

    def factor(self, i: int) -> gtsam.CustomFactor:
        """The factor of view ``i``: keys its ``T_base_flange`` (, the corrections)."""
        keys = [self.flange_keys[i]] + ([self.key_corrections] if self.key_corrections is not None else [])
        noise = gtsam.noiseModel.Gaussian.Covariance(self.covariance[i])
        return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), partial(self._error, i, keys))

    def _evaluate(self, c: np.ndarray, jacobians: bool) -> None:
        delta = np.zeros(self.robot.n_params)
        delta[self.idx] = c
        if jacobians:
            self._T, J = self.robot.dh_jacobian_batch(self.q, delta)
            self._J = J[:, :, self.idx]
        else:
            self._T, self._J = self.robot.fk_batch(self.q, delta), None
        self._c, self._jacobians = c.copy(), jacobians

    def _error(self, i, keys, this, values, H):
        T_bf = values.atPose3(keys[0])
        if len(keys) == 1:  # no corrections: FK(q) is a constant of the factor
            if H is None:
                return gtsam.Pose3.Logmap(self.T_fixed[i].between(T_bf))
            H_fk, H_bf, H_log = (np.empty((6, 6), order="F") for _ in range(3))
            e = gtsam.Pose3.Logmap(self.T_fixed[i].between(T_bf, H_fk, H_bf), H_log)
            H[0] = np.asfortranarray(H_log @ H_bf)
            return e
        c = values.atVector(keys[1])
        if not (self._c is not None and (self._jacobians or H is None) and np.array_equal(self._c, c)):
            self._evaluate(c, H is not None)
        if H is None:
            return gtsam.Pose3.Logmap(gtsam.Pose3(self._T[i]).between(T_bf))
        e, H_bf, H_c = _log_between(self._T[i], T_bf, self._J[i])
        H[0] = np.asfortranarray(H_bf)
        H[1] = np.asfortranarray(H_c)
        return e
