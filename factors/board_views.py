"""The static board views of one problem evaluated together: every image's corners, every view's FK.

Each view's flange is FK of its measured joints offset by the joint noise, a 6-vector variable ``xi_i``
with a linear prior (``FlangeOffsets``):

    T_base_flange_i = FK(q_i; dh + S c) Exp(xi_i),      xi_i ~ N(0, J_q Sigma_q J_q^T)
    e_i = project(theta, T_camera_target_i p_target) - uv_i,   T_camera_target_i = (T_base_flange_i X)^-1 T_base_target

Not a ``T_base_flange`` Pose3 tied to FK by the factor ``Log(FK^-1 T_base_flange)``: with encoder noise
(1e-6 rad) that factor weighs ~1e13 beside the images' ~1e6, and its second-order terms stalled LM (the
linear model promised a decrease of 6e-4 for a step of 2e-6 that raised the error by 0.1; an offsets fit
of 20 views stopped at an error of 3056 where 3051 was reachable). Here the stiff factor is linear (GTSAM's
``PriorFactorVector``, in C++), and FK's nonlinearity sits in the image residual at the images' weight.
The two are the same Gaussian model to first order (the prior's covariance is the pose factor's).

The graph keeps one factor per image, so QR still eliminates view by view. But GTSAM evaluates them one at
a time, and in numpy each image costs ~70 small calls (~350 us with Jacobians) and each DH Jacobian ~175
us. Here the first factor GTSAM evaluates at a linearization point evaluates every view at once (one
pass of numpy over all corners, one batched DH Jacobian over all joint vectors) and the factors after it
take their rows; a factor whose inputs differ from those the batch was computed at recomputes it. The
formulas are the numpy reference's (``board_residual(compiled=False)``), written out over all corners;
``tests/test_board_views.py`` holds every factor to ``board_factor`` at the same flange pose to 1e-10.
No numba kernel runs: a board log's ``eyesync solve`` does not pay numba's load, first dispatch and exit
(~0.5 s).
"""

from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from eyesync.factors.camera import project
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import adjoint
from eyesync.factors.robust import robust_scaling, scale_jacobians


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
        ``u0, v0, u1, ...``, each corner through the robust kernel (``factors.robust.robust_scaling``; 0
        behind the camera).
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
    err = proj - uv
    g, h = robust_scaling(np.sqrt(err[:, 0] ** 2 + err[:, 1] ** 2) / pixel_sigma, robust, robust_k)
    g, h = g * front, h * front
    n = len(uv)
    e = (err * g[:, None]).reshape(2 * n)
    if not jacobians:
        return e, None, None
    a = scale_jacobians(d_uv_d_p, err, g, h)  # d e / d p_camera (n, 2, 3), through the robust kernel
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
    J_theta = scale_jacobians(d_uv_d_theta, err, g, h).reshape(2 * n, -1) if theta_jacobian else None
    return e, J, J_theta


class FlangeOffsets:
    """Each static view's flange: FK of its measured joints, offset by its joint noise ``xi_i`` (6,).

    ``q`` (V, n) rad; ``params`` the DH corrections (indices into the robot's ``n_params``) that the
    variable ``key_corrections`` holds, or none (FK is then a constant). Any robot with ``fk_batch``,
    ``dh_jacobian_batch`` and ``offset_indices`` (DH or URDF). ``covariance`` (V, 6, 6) of each ``xi_i``:
    the joint noise through the kinematic Jacobian at the Setup's robot, ``sigma_q^2 J_q J_q^T``, with a
    1e-18 floor for PD-ness.
    """

    def __init__(self, robot, q: np.ndarray, joint_sigma: float, flange_keys: list[int],
                 key_corrections: int | None = None, params: tuple[int, ...] = ()):
        self.robot = robot
        self.q = np.ascontiguousarray(np.asarray(q, dtype=float).reshape(len(flange_keys), robot.n_joints))
        self.flange_keys, self.key_corrections = list(flange_keys), key_corrections
        self.params = tuple(params) if key_corrections is not None else ()
        self.idx = np.asarray(self.params, dtype=np.intp)
        self.joint_sigma = joint_sigma
        # FK at the Setup's robot and the covariances, made when first asked for (``graph.flange_poses`` needs
        # only the FK: the Jacobian for the covariances was ~0.5 ms of a 20-view solve)
        self._T0 = self._covariance = None
        self._at = None  # (bytes of c, jacobians) of the FK below
        self._T = self._J = None

    @property
    def covariance(self) -> np.ndarray:
        """(V, 6, 6) of each view's ``xi_i``."""
        if self._covariance is None:
            robot = self.robot
            T0, J0 = (robot.dh_jacobian_batch(self.q) if len(self.q)
                      else (np.zeros((0, 4, 4)), np.zeros((0, 6, robot.n_params))))
            J_q = J0[:, :, list(robot.offset_indices)]  # the joint-offset columns are the joint columns
            self._covariance = self.joint_sigma**2 * (J_q @ np.swapaxes(J_q, 1, 2)) + 1e-18 * np.eye(6)
            self._T0 = T0 if self._T0 is None else self._T0
        return self._covariance

    def _nominal(self) -> np.ndarray:
        """FK (V, 4, 4) of every view at the Setup's robot."""
        if self._T0 is None:
            self._T0 = self.robot.fk_batch(self.q) if len(self.q) else np.zeros((0, 4, 4))
        return self._T0

    def prior(self, i: int) -> gtsam.PriorFactorVector:
        """View ``i``'s joint noise: ``xi_i ~ N(0, covariance[i])``, linear (a C++ factor)."""
        return gtsam.PriorFactorVector(self.flange_keys[i], np.zeros(6),
                                       gtsam.noiseModel.Gaussian.Covariance(self.covariance[i]))

    def fk(self, c: np.ndarray, jacobians: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """FK of every view at corrections ``c`` (len(params),): ``T`` (V, 4, 4) and, with ``jacobians``,
        ``d xi_fk / d c`` (V, 6, len(params)) in the flange frame (right perturbation)."""
        at = (c.tobytes(), jacobians)
        if self._at is not None and self._at[0] == at[0] and (self._at[1] or not jacobians):
            return self._T, self._J
        if not self.params:
            self._T, self._J = self._nominal(), np.zeros((len(self.q), 6, 0))
        else:
            delta = np.zeros(self.robot.n_params)
            delta[self.idx] = c
            if jacobians:
                self._T, J = self.robot.dh_jacobian_batch(self.q, delta)
                self._J = J[:, :, self.idx]
            else:
                self._T, self._J = self.robot.fk_batch(self.q, delta), None
        self._at = (at[0], jacobians or not self.params)
        return self._T, self._J

    def corrections(self, values: gtsam.Values) -> np.ndarray:
        """The corrections ``values`` holds (none without ``key_corrections``)."""
        return values.atVector(self.key_corrections) if self.params else np.zeros(0)

    def poses(self, values: gtsam.Values) -> list[gtsam.Pose3]:
        """``T_base_flange`` of every view at ``values``."""
        T, _ = self.fk(self.corrections(values), False)
        return [gtsam.Pose3(Ti).compose(gtsam.Pose3.Expmap(values.atVector(k))) for Ti, k in zip(T, self.flange_keys)]

    def offsets_of(self, T_base_flange: list[np.ndarray], c: np.ndarray | None = None) -> list[np.ndarray]:
        """``xi_i`` (6,) that put each view's flange at ``T_base_flange`` (4, 4) with corrections ``c``."""
        T, _ = self.fk(np.zeros(len(self.params)) if c is None else np.asarray(c, dtype=float), False)
        return [gtsam.Pose3.Logmap(gtsam.Pose3(Ti).between(gtsam.Pose3(np.asarray(Tm, dtype=float))))
                for Ti, Tm in zip(T, T_base_flange)]


class BoardViews:
    """The corners of the static views of one graph, evaluated together at one linearization point.

    ``uv`` and ``p_target``: per view (N_i, 2) px and (N_i, 3) m; ``flanges``: each view's FK and its
    offset variable. Build the factors with :meth:`factor`.
    """

    def __init__(self, uv: list[np.ndarray], p_target: list[np.ndarray], *, key_X: int, key_T_base_target: int,
                 flanges: FlangeOffsets, pixel_sigma: float, theta: np.ndarray, skew: float,
                 key_theta: int | None = None, robust: str = "none", robust_k: float = 3.0):
        if robust not in ("none", "huber", "cauchy"):
            raise EyesyncError(f"robust kind must be one of ('none', 'huber', 'cauchy'), got {robust!r}")
        sizes = [len(u) for u in uv]
        self.bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(int)  # view i's corners: bounds[i]:bounds[i + 1]
        self.rows = 2 * self.bounds  # and its residual rows
        self.uv = np.concatenate([np.asarray(u, dtype=float).reshape(-1, 2) for u in uv]) if uv else np.zeros((0, 2))
        self.p_target = (np.concatenate([np.asarray(p, dtype=float).reshape(-1, 3) for p in p_target]) if uv
                         else np.zeros((0, 3)))
        self.key_X, self.key_T_base_target, self.flanges = key_X, key_T_base_target, flanges
        self.pixel_sigma, self.theta, self.skew = float(pixel_sigma), np.array(theta, dtype=float), float(skew)
        self.key_theta, self.robust, self.robust_k = key_theta, robust, float(robust_k)
        self._at = None  # (X, T_base_target, each xi's bytes, theta bytes, c bytes, jacobians) the rows below are at
        self._e = self._H = None  # per view: residual (2N_i,), Jacobian blocks in the keys' order

    def factor(self, i: int) -> gtsam.CustomFactor:
        """The factor of view ``i``: keys ``X``, its ``xi``, ``T_base_target`` (, ``theta``) (, the corrections)."""
        fl = self.flanges
        keys = ([self.key_X, fl.flange_keys[i], self.key_T_base_target]
                + ([self.key_theta] if self.key_theta is not None else [])
                + ([fl.key_corrections] if fl.params else []))
        noise = gtsam.noiseModel.Isotropic.Sigma(int(self.rows[i + 1] - self.rows[i]), self.pixel_sigma)
        return gtsam.CustomFactor(noise, gtsam.KeyVector(keys), partial(self._error, i, keys))

    def _evaluate(self, values: gtsam.Values, X: gtsam.Pose3, T_bt: gtsam.Pose3, theta: np.ndarray,
                  c: np.ndarray, jacobians: bool) -> None:
        """Every view at ``values``: residuals and, with ``jacobians``, each factor's Jacobian blocks."""
        fl = self.flanges
        xi = np.array([values.atVector(k) for k in fl.flange_keys]).reshape(-1, 6)
        T_fk, J_fk = fl.fk(c, jacobians)
        H_exp = [np.empty((6, 6), order="F") for _ in xi]
        E = [gtsam.Pose3.Expmap(x, H) for x, H in zip(xi, H_exp)]  # H: d Exp(xi) / d xi, right perturbation
        T_bf = [gtsam.Pose3(Ti).compose(Ei) for Ti, Ei in zip(T_fk, E)]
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
            # X and T_base_target. T_bf = FK Exp(xi): d/d xi = Exp's right Jacobian, and a right perturbation
            # of FK is one of T_bf by Ad(Exp(xi)^-1).
            M_inv = np.zeros_like(M)  # T_target_camera per view
            M_inv[:, :3, :3] = np.swapaxes(R, 1, 2)
            M_inv[:, :3, 3] = -np.einsum("vji,vj->vi", R, t)
            M_inv[:, 3, 3] = 1.0
            H_ct_bc = -adjoint(M_inv)
            H_bc_bf = adjoint(X.inverse().matrix())
            self._H = []
            for j, r in enumerate(rows):
                J_X = J_ct[r] @ H_ct_bc[j]
                J_bf = J_X @ H_bc_bf
                blocks = [J_X, J_bf @ H_exp[j], J_ct[r]] + ([J_theta[r]] if J_theta is not None else [])
                if fl.params:
                    blocks.append(J_bf @ (E[j].inverse().AdjointMap() @ J_fk[j]))
                self._H.append(blocks)
        self._at = (X, T_bt, [x.tobytes() for x in xi], theta.tobytes(), c.tobytes(), jacobians)

    def _error(self, i, keys, this, values, H):
        X, xi, T_bt = values.atPose3(keys[0]), values.atVector(keys[1]), values.atPose3(keys[2])
        theta = values.atVector(self.key_theta) if self.key_theta is not None else self.theta
        c = self.flanges.corrections(values)
        at = self._at
        # the rows of the last evaluation are this factor's when its own inputs are those it was computed at
        if at is None or (H is not None and not at[5]) or not (
                xi.tobytes() == at[2][i] and X.equals(at[0], 0.0) and T_bt.equals(at[1], 0.0)
                and theta.tobytes() == at[3] and c.tobytes() == at[4]):
            self._evaluate(values, X, T_bt, theta, c, H is not None)
        if H is not None:
            for k, block in enumerate(self._H[i]):
                H[k] = np.asfortranarray(block)
        return self._e[i].copy()
