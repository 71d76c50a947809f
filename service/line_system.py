"""The line images' contribution to the normal equations, assembled vectorized.

Why not one GTSAM CustomFactor per image here: a Python factor costs ~1-2 ms
to linearize (hundreds of small numpy calls), so a 10-minute log of 30k line
images would take a minute per iteration. ``factors.line_factor`` evaluates all
images at once in chunks; this module turns that into ``H`` and ``eta`` blocks
for the variables the lines touch (X, dt, dz, da, the DH corrections and the
curve's spline coefficients), to be added to the GTSAM graph's own
linearization (``service/dense_solver.py``).

Each image's points share its pose error from joint noise: with ``U_i = d e /
d q`` the image's covariance is ``Sigma_i = Lambda_i^-1 + s_q^2 w2_i U_i U_i^T``
(``Lambda`` the per-point pixel information, robust weights folded in). Its
inverse by Woodbury, ``Lambda - Lambda U S^-1 U^T Lambda`` with the 6x6
``S = I / (s_q^2 w2) + U^T Lambda U``, needs no per-image 30x30 matrix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eyesync.factors.errors import EyesyncError
from eyesync.factors.exposure import exposure_flange_poses
from eyesync.factors.kinematics import Robot
from eyesync.factors.line_curve import _BSPLINE, _BSPLINE_D, PlaneFrame, ReferenceCurve
from eyesync.factors.line_factor import LineImages, line_residuals

# Up to this many images per evaluation chunk, the coefficient blocks of the Woodbury correction are
# added image by image as slices (a live fold: ~0.1 ms less than the scatter by bincount it replaces).
_SLICE_IMAGES = 8
# A fold's first evaluation of this many images at most runs as three kernel calls (``_evaluate_frames``): the
# live path (one frame, or a refold's dozen). A batch solve's evaluations keep the path they always had (in
# chunks of 2000 images the calls around the kernels cost nothing).
_FRAME_IMAGES = 16
_NO_DRAYS = np.zeros((0, 2, 0))  # intrinsics held: no ray columns

@dataclass
class LineState:
    """The values the line residuals depend on."""

    X: np.ndarray  # (4, 4) T_flange_camera
    dt: float
    dz: float
    da: float
    c: np.ndarray | None  # (m,) DH corrections or None
    coefs: np.ndarray  # (K,) spline coefficients
    theta: np.ndarray | None = None  # intrinsics, when the line images refine them (``LineImages.drays_dtheta``)

    @property
    def n_cal(self) -> int:
        """Calibration unknowns of the line rows: X (6), dt, dz, da, c (m), theta."""
        return 9 + (len(self.c) if self.c is not None else 0) + (len(self.theta) if self.theta is not None else 0)


@dataclass
class LineNormal:
    """``chi2`` and the normal-equation blocks: ``cal`` = [X (6), dt, dz, da, c (m), theta], ``w`` = coefficients."""

    chi2: float
    H_cal: np.ndarray | None = None
    H_cal_w: np.ndarray | None = None
    H_w: np.ndarray | None = None
    eta_cal: np.ndarray | None = None
    eta_w: np.ndarray | None = None


@dataclass(kw_only=True)
class LineSystem:
    """The line images of a solve and what their residuals are evaluated with (all keyword arguments).

    ``images``, ``joints`` and ``curve`` may be left ``None`` by the live anchor, which sets them when
    its first frames arrive; ``compiled=False`` runs the numpy reference of every kernel.
    """

    robot: Robot
    params: tuple[int, ...]
    plane: PlaneFrame
    pixel_sigma: float
    joint_sigma: float
    images: LineImages | None = None
    joints: tuple[np.ndarray, np.ndarray] | None = None
    curve: ReferenceCurve | None = None
    robust: str = "huber"
    robust_k: float = 3.0
    chunk_images: int = 2000
    # Hold the robust weights with the noise model (set per solve): reweighting at every evaluation
    # makes the cost jump by ~1e-5 of itself, which LM cannot tell from a real increase.
    freeze_weights: bool = False
    # With the weights held (a solve's second stage, from the first stage's solution): a point farther than
    # this (px) from the curve gets weight 0, not Huber's (which still pulls with k sigma): a stray frame's
    # two points ~4 cm off the line moved X 11 sigma. None: no gate.
    gross_px: float | None = None
    compiled: bool = True  # the compiled kernels (factors/kernels/); False: their numpy references

    def __post_init__(self):
        self._s_cache: dict[int, np.ndarray] = {}  # foot-point arc lengths per chunk, from the last evaluation
        # The joint-noise part of each image's covariance, (d e / d xi_flange, J_q, w2) per chunk, held fixed
        # between refresh_noise() calls as GTSAM holds a factor's noise model: a covariance that moved with
        # the state would make the cost differ from the quadratic model LM steps on (seen: rejected steps).
        self._noise: dict[int, tuple] = {}

    def seed_foot_points(self, s: np.ndarray) -> None:
        """Foot-point arc lengths (P,) of the images, when known, for the first evaluation's search."""
        s = np.asarray(s)
        if self.images.n_images <= self.chunk_images:  # one chunk (a live fold)
            self._s_cache[0] = s
            return
        for a in range(0, self.images.n_images, self.chunk_images):
            p0, p1 = np.searchsorted(self.images.image, [a, a + self.chunk_images])
            self._s_cache[a] = s[p0:p1]

    @property
    def gated_points(self) -> int:
        """Points the gross gate holds at weight 0 (``gross_px``), over the chunks evaluated since the refresh."""
        if not (self.freeze_weights and self.gross_px is not None):
            return 0
        return int(sum(np.count_nonzero(n[3] == 0.0) for n in self._noise.values()))

    def refresh_noise(self) -> None:
        """Recompute the joint-noise covariances at the next evaluation's state."""
        self._noise.clear()

    def evaluate(self, st: LineState, jacobians: bool = True, flange: tuple | None = None,
                 into: LineNormal | None = None) -> LineNormal:
        """Sum over all images of ``e^T Sigma^-1 e`` and, with ``jacobians``, ``H`` and ``eta = -J^T Sigma^-1 e``.

        ``flange``: the images' ``exposure_flange_poses`` at ``st`` when known (arrays over the images).
        ``into``: blocks (and ``chi2``) to add to in place and return, instead of new ones (the live fold's
        running sums: no (K, K) temporaries to add over, ~25 us a frame); ``H_cal`` is kept symmetric.
        """
        K = self.curve.n_coefficients
        n_cal = st.n_cal
        if (self.compiled and jacobians and self.images.n_images <= min(_FRAME_IMAGES, self.chunk_images)
                and 0 not in self._noise and 0 in self._s_cache):
            return self._evaluate_frames(st, flange, into)
        if into is not None:
            out = into
        elif jacobians:
            out = LineNormal(0.0, np.zeros((n_cal, n_cal)), np.zeros((n_cal, K)), np.zeros((K, K)), np.zeros(n_cal),
                             np.zeros(K))
        else:
            out = LineNormal(0.0)
        for a in range(0, self.images.n_images, self.chunk_images):
            b = min(a + self.chunk_images, self.images.n_images)
            imgs = self.images.chunk(a, b)
            ev = line_residuals(imgs, self.joints, self.robot, params=self.params, plane=self.plane,
                                curve=self.curve, X=st.X, dt=st.dt, dz=st.dz, da=st.da, c=st.c, coefs=st.coefs,
                                pixel_sigma=self.pixel_sigma, robust=self.robust, robust_k=self.robust_k,
                                jacobians=True, s_guess=self._s_cache.get(a), theta=st.theta,
                                flange=None if flange is None else tuple(x[a:b] for x in flange),
                                compiled=self.compiled)
            self._s_cache[a] = ev.s
            if a not in self._noise:
                w = ev.robust_w
                if self.freeze_weights and self.gross_px is not None:
                    w = np.where(np.abs(ev.e) > self.gross_px, 0.0, w)
                self._noise[a] = (ev.de_pose, ev.J_q, ev.w2, w)
            if self.freeze_weights:
                ev.robust_w = self._noise[a][3]
            self._accumulate(imgs, ev, self._noise[a][:3], out, jacobians, K)
        return out

    def _evaluate_frames(self, st: LineState, flange: tuple | None, into: LineNormal | None = None) -> LineNormal:
        """``evaluate`` of one chunk at its first evaluation (a live fold: foot points seeded) as three kernel
        calls: ``factors.kernels.fold.frame_cameras`` (the cameras, adjoints and image starts), ``line_eval``
        and ``accumulate``, without the ~60 small numpy calls ``line_residuals`` and ``_accumulate`` make
        around them. It keeps what the next evaluations hold fixed (foot points, joint noise, robust weights)
        as they do.
        """
        from eyesync.factors.kernels import I8, fold, line, normal, writable

        if self.robust not in line.ROBUST_CODES:
            raise EyesyncError(f"robust kind must be one of {tuple(line.ROBUST_CODES)}, got {self.robust!r}")
        imgs, curve, plane = self.images, self.curve, self.plane
        if flange is None:
            flange = exposure_flange_poses(self.robot, self.joints[0], self.joints[1], imgs.stamps + st.dt,
                                           self.params, st.c)
        _, V, J_c, J_q, w2 = (writable(x) for x in flange)
        image = writable(imgs.image, I8)
        T_cam, ad_inv_xr, ad_rz, starts = fold.frame_cameras(writable(st.X), float(st.da), writable(flange[0]), image)
        rays, k_px = writable(imgs.rays), writable(imgs.k_px)
        with_theta = st.theta is not None and imgs.drays_dtheta is not None
        drays, n_th = _NO_DRAYS, 0
        if with_theta:  # the rays follow the intrinsics to first order, the px per metre the focal length
            drays, n_th = writable(imgs.drays_dtheta), imgs.drays_dtheta.shape[2]
            rays = rays.copy()
            rays[:, :2] += imgs.drays_dtheta @ (np.asarray(st.theta) - imgs.theta0)
            k_px = k_px * (st.theta[0] / imgs.theta0[0])
        e, rw, s, J_cal, idx, J_coef, de_bf = line.line_eval(
            T_cam, image, rays, k_px, writable(imgs.height0), writable(plane.normal), float(plane.offset),
            writable(plane.E), 1.0 + float(st.dz), writable(curve.xy), writable(curve.s),
            writable(curve.seg_tangent), float(curve.knot_spacing), int(curve.n_coefficients), _BSPLINE, _BSPLINE_D,
            writable(st.coefs), writable(self._s_cache[0]), float(self.pixel_sigma), line.ROBUST_CODES[self.robust],
            float(self.robust_k), True, ad_inv_xr, ad_rz, V, J_c, drays, n_th)
        C, K = J_cal.shape[1], curve.n_coefficients
        if with_theta:
            J_cal[:, C - n_th] += e / st.theta[0]  # d rho / d fx
        out = into if into is not None else LineNormal(0.0, np.zeros((C, C)), np.zeros((C, K)), np.zeros((K, K)),
                                                       np.zeros(C), np.zeros(K))
        out.chi2 += normal.accumulate(rw / self.pixel_sigma**2, e, starts, J_cal, idx, J_coef, de_bf, J_q, w2,
                                     float(self.joint_sigma), True, out.H_cal, out.H_cal_w, out.H_w, out.eta_cal,
                                     out.eta_w)
        normal.symmetrize_lower(out.H_cal)
        self._s_cache[0] = s
        self._noise[0] = (de_bf, J_q, w2, rw)
        return out

    def _accumulate(self, imgs: LineImages, ev, noise: tuple, out: LineNormal, jacobians: bool, K: int) -> None:
        """Add one chunk's ``chi2`` (and blocks) to ``out``: ``factors.kernels.normal`` or its numpy reference."""
        if not self.compiled:
            return self._accumulate_numpy(imgs, ev, noise, out, jacobians, K)
        from eyesync.factors.kernels import normal as kernel  # numba loads at the first evaluation

        lam = np.ascontiguousarray(ev.robust_w / self.pixel_sigma**2)
        starts = np.searchsorted(imgs.image, np.arange(imgs.n_images + 1))
        de_pose, Jq, w2 = noise
        f = np.ascontiguousarray
        if jacobians:
            J, idx, Jw = f(ev.J_cal, dtype=float), f(ev.coef_idx, dtype=np.int64), f(ev.J_coef, dtype=float)
            blocks = (out.H_cal, out.H_cal_w, out.H_w, out.eta_cal, out.eta_w)
        else:
            J, idx, Jw = np.zeros((0, 0)), np.zeros((0, 4), dtype=np.int64), np.zeros((0, 4))
            blocks = (np.zeros((0, 0)), np.zeros((0, 0)), np.zeros((0, 0)), np.zeros(0), np.zeros(0))
        out.chi2 += kernel.accumulate(lam, f(ev.e, dtype=float), starts.astype(np.int64), J, idx, Jw,
                                      f(de_pose, dtype=float), f(Jq, dtype=float), f(w2, dtype=float),
                                      float(self.joint_sigma), bool(jacobians), *blocks)
        if jacobians:
            kernel.symmetrize_lower(out.H_cal)

    def _accumulate_numpy(self, imgs: LineImages, ev, noise: tuple, out: LineNormal, jacobians: bool,
                          K: int) -> None:
        lam = ev.robust_w / self.pixel_sigma**2  # (P,) per-point information
        e = ev.e
        P, M = len(e), imgs.n_images
        starts = np.searchsorted(imgs.image, np.arange(M))
        chi2 = float(np.sum(lam * e * e))
        corr = self.joint_sigma > 0
        if corr:
            # Sums over each image's points in the flange tangent first, then through J_q (6 x n per image):
            # U = de_pose J_q is never formed per point.
            de_pose, Jq, w2 = noise
            JqT = np.swapaxes(Jq, 1, 2)
            lD = lam[:, None] * de_pose  # (P, 6)
            G = np.add.reduceat(lD[:, :, None] * de_pose[:, None, :], starts, axis=0)
            S = JqT @ G @ Jq + np.eye(Jq.shape[2])[None] / (self.joint_sigma**2 * w2[:, None, None])  # n joints
            Ue = (JqT @ np.add.reduceat(lD * e[:, None], starts, axis=0)[:, :, None])[:, :, 0]  # (M, 6)
            Sinv = np.linalg.inv(S)
            SUe = np.einsum("mij,mj->mi", Sinv, Ue)
            chi2 -= float(np.sum(Ue * SUe))
        out.chi2 += chi2
        if not jacobians:
            return
        J = ev.J_cal
        # The coefficient columns as a (P, K) matrix with 4 B-spline entries per row: sparse for a batch,
        # dense for the few points of a live frame (scipy.sparse's overhead was half of a frame's fold).
        if P * K <= 50_000:
            Sw = np.zeros((P, K))
            np.add.at(Sw, (np.repeat(np.arange(P), 4), ev.coef_idx.ravel()), ev.J_coef.ravel())
            lSw = lam[:, None] * Sw
            H_w = Sw.T @ lSw
        else:
            import scipy.sparse  # here: a board log's solve loads no scipy (~0.2 s of imports)

            Sw = scipy.sparse.csr_matrix((ev.J_coef.ravel(), ev.coef_idx.ravel(), np.arange(0, 4 * P + 1, 4)),
                                         shape=(P, K))
            lSw = Sw.multiply(lam[:, None]).tocsr()
            H_w = (Sw.T @ lSw).toarray()
        lJ = lam[:, None] * J
        out.H_cal += lJ.T @ J
        out.eta_cal -= lJ.T @ e
        out.H_cal_w += (Sw.T @ lJ).T
        out.H_w += H_w
        out.eta_w -= Sw.T @ (lam * e)
        if not corr:
            return
        # Woodbury correction per image: H -= A S^-1 A^T, eta += A S^-1 U^T Lambda e, A = J^T Lambda U.
        A_cal = np.add.reduceat(J[:, :, None] * lD[:, None, :], starts, axis=0) @ Jq  # (M, n_cal, 6)
        AS = np.einsum("mij,mjk->mik", A_cal, Sinv)
        out.H_cal -= np.einsum("mik,mjk->ij", AS, A_cal)
        out.eta_cal += np.einsum("mik,mk->i", A_cal, SUe)
        # Coefficient part in local slots: slot = idx - first index of the image.
        i0 = np.minimum.reduceat(ev.coef_idx.min(axis=1), starts)
        slot = ev.coef_idx - i0[imgs.image][:, None]
        L = int(slot.max()) + 1
        flat = (imgs.image[:, None] * L + slot).ravel()  # (4P,) image-slot index of each entry
        vals = (ev.J_coef[:, :, None] * lD[:, None, :]).reshape(-1, 6)  # (4P, 6)
        A_w = np.stack([np.bincount(flat, vals[:, j], minlength=M * L) for j in range(6)], axis=1).reshape(M, L, 6)
        A_w = A_w @ Jq
        AwS = np.einsum("mli,mij->mlj", A_w, Sinv)
        cross = np.einsum("mci,mli->mcl", AS, A_w)  # (M, n_cal, L)
        ww = np.einsum("mli,mki->mlk", AwS, A_w)  # (M, L, L)
        if M <= _SLICE_IMAGES:  # a live fold: each image's slots are one run of coefficients, added as slices
            AwSUe = np.einsum("mli,mi->ml", A_w, SUe)
            for m in range(M):
                lo = int(i0[m])
                n = min(L, K - lo)
                out.H_cal_w[:, lo:lo + n] -= cross[m, :, :n]
                out.eta_w[lo:lo + n] += AwSUe[m, :n]
                out.H_w[lo:lo + n, lo:lo + n] -= ww[m, :n, :n]
            return
        cols = i0[:, None] + np.arange(L)[None, :]  # (M, L) global coefficient of each slot
        valid = cols < K
        colc = np.where(valid, cols, 0)
        n_cal = J.shape[1]
        for c in range(n_cal):
            out.H_cal_w[c] -= np.bincount(colc.ravel(), (cross[:, c, :] * valid).ravel(), minlength=K)
        out.eta_w += np.bincount(colc.ravel(), (np.einsum("mli,mi->ml", A_w, SUe) * valid).ravel(), minlength=K)
        vv = (valid[:, :, None] & valid[:, None, :]).ravel()
        rows = np.repeat(colc, L, axis=1).ravel()
        colsf = np.tile(colc, (1, L)).ravel()
        out.H_w -= np.bincount(rows * K + colsf, (ww.ravel() * vv), minlength=K * K).reshape(K, K)
