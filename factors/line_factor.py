"""Line images against the line curve, vectorized over images: one residual row per point.

Per point j of image i (contract, "What the estimated numbers mean"):

    T_base_camera = T_base_flange(stamp_i + dt) X Rz(da)
    d_b = R_bc ray_j                      (undistorted ray, camera -> base)
    lam = (offset - n . c) / (n . d_b)    (meets the nominal plane at p_nom = c + lam d_b)
    p   = c + (1 + dz) lam d_b            (the physical point)
    H   = n . c - offset                  (the camera centre's height over the nominal plane)
    rho = (fx / fx0) H0 / ((1 + dz) H)    (H0, fx0: that height and the focal length when k_j was set)
    e_j = rho k_j [ (p2 - r(s)) . n(s) - w(s) ],  p2 = in-plane coordinates of p, s its foot point

``k_j`` (px/m) turns metres across the curve into pixels along the image row,
the direction the detector measures, so residuals are in pixels. It is fixed
when the images are built; ``rho`` carries it to the current state (a point
at (1 + dz) H instead of H0 spans proportionally fewer pixels per metre, and
the focal length when the intrinsics are refined): a pixel's offset from the
curve then weighs the same at every state. Why
``rho`` must be there: a distance in metres holds the measured pixel in its
Jacobian along every direction that scales the reconstruction (dz, the
camera's height), so with fixed weights the noise sits in the regressor
(errors in variables) and least squares shrinks that scale a little with every
point: a 10-minute log drifted the distance by -0.67 mm at 3 px (32 laps,
``benchmarks/long_log_drift.py``); with ``rho`` +0.015 mm, within its
standard error of 0. Unknowns: X,
dt, dz, da, the DH corrections ``c``, optionally the intrinsics ``theta`` and
the curve's spline coefficients. The rays are undistorted once, at ``theta0``;
with ``drays_dtheta`` they follow ``theta`` to first order (the intrinsics move
by a fraction of a pixel from the board solution the lines start at), so the
line images and the board views agree on one camera.

The joint noise moves all points of an image together; ``U = d e / d q =
de_pose J_q`` (per image, N_i x 6) carries it into each image's covariance
``Sigma_i = diag(sigma^2) + sigma_q^2 w2 U U^T`` (``service/line_system.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eyesync.factors.errors import EyesyncError
from eyesync.factors.exposure import exposure_flange_poses
from eyesync.factors.kinematics import Robot, adjoint, cross_rows, se3_inverse
from eyesync.factors.line_curve import _BSPLINE, _BSPLINE_D, PlaneFrame, ReferenceCurve
from eyesync.factors.robust import sqrt_weights


@dataclass(frozen=True)
class LineImages:
    """The points of many line images.

    rays : (P, 3) undistorted camera rays ``[x, y, 1]`` of every point
    image : (P,) index of each point's image, sorted ascending
    stamps : (M,) camera stamps of the images (s)
    k_px : (P,) px per metre across the curve when the images were built
    height0 : (P,) the camera centre's height over the nominal plane then (m, signed: ``n . c - offset``)
    """

    rays: np.ndarray
    image: np.ndarray
    stamps: np.ndarray
    k_px: np.ndarray
    height0: np.ndarray
    drays_dtheta: np.ndarray | None = None  # (P, 2, n_theta) d [x, y] / d theta at theta0
    theta0: np.ndarray | None = None  # (n_theta,) the intrinsics the rays were undistorted with

    @property
    def n_images(self) -> int:
        return len(self.stamps)

    def chunk(self, start: int, stop: int) -> "LineImages":
        """Images ``start .. stop - 1`` (their points are contiguous), renumbered from 0."""
        a, b = np.searchsorted(self.image, [start, stop])
        return self._take(slice(a, b), self.image[a:b] - start, self.stamps[start:stop])

    def subset(self, images: np.ndarray) -> "LineImages":
        """The images at indices ``images`` (sorted), renumbered 0..len-1."""
        images = np.asarray(images)
        return self.points(np.isin(self.image, images), images)

    def points(self, keep: np.ndarray, images: np.ndarray) -> "LineImages":
        """The points ``keep`` (P,) bool of the images ``images`` (sorted, holding every kept point)."""
        if len(images) == self.n_images and keep.all():  # all of them (a live frame's usual case: ~10 us saved)
            return self
        remap = np.full(self.n_images, -1)
        remap[images] = np.arange(len(images))
        return self._take(keep, remap[self.image[keep]], self.stamps[images])

    def _take(self, sel, image: np.ndarray, stamps: np.ndarray) -> "LineImages":
        """The points ``sel`` (a slice or a (P,) mask) with their new image indices and the images' stamps."""
        return LineImages(self.rays[sel], image, stamps, self.k_px[sel], self.height0[sel],
                          None if self.drays_dtheta is None else self.drays_dtheta[sel], self.theta0)


def rot_z(a: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
    return T


def reconstruct(R: np.ndarray, c: np.ndarray, rays: np.ndarray, plane: PlaneFrame, dz: float):
    """Physical points (P, 3) in base of camera rays (P, 3) seen with rotations R (P, 3, 3) from centres c (P, 3)."""
    d = np.einsum("pij,pj->pi", R, rays)  # ray directions in base
    lam = (plane.offset - c @ plane.normal) / (d @ plane.normal)
    return c + ((1.0 + dz) * lam)[:, None] * d


@dataclass
class LineEvaluation:
    """Residuals and Jacobians of ``LineImages`` at one state (rows = points)."""

    e: np.ndarray  # (P,) px
    J_cal: np.ndarray | None = None  # (P, 9 + m [+ n_theta]): X (6), dt, dz, da, c (m)[, theta]
    coef_idx: np.ndarray | None = None  # (P, 4) spline coefficient indices
    J_coef: np.ndarray | None = None  # (P, 4) d e / d coefs[coef_idx]
    de_pose: np.ndarray | None = None  # (P, 6) d e / d xi_flange (right perturbation)
    J_q: np.ndarray | None = None  # (M, 6, 6) flange body Jacobian of each image: d e / d q = de_pose J_q
    w2: np.ndarray | None = None  # (M,) interpolation weight factor of each image's joint noise
    robust_w: np.ndarray | None = None  # (P,) robust weights (1 inside the threshold)
    s: np.ndarray | None = None  # (P,) foot-point arc lengths (for the next evaluation's s_guess)


def line_residuals(images: LineImages, joints: tuple[np.ndarray, np.ndarray], robot: Robot, *,
                   params: tuple[int, ...], plane: PlaneFrame, curve: ReferenceCurve, X: np.ndarray, dt: float,
                   dz: float, da: float, c: np.ndarray | None, coefs: np.ndarray, pixel_sigma: float = 1.0,
                   robust: str = "none", robust_k: float = 3.0, jacobians: bool = False,
                   s_guess: np.ndarray | None = None, theta: np.ndarray | None = None, flange: tuple | None = None,
                   compiled: bool = True) -> LineEvaluation:
    """Evaluate all line points.

    Parameters
    ----------
    images : LineImages
    joints : (stamps (K,), positions (K, 6))
        Sorted joint states.
    robot, params, c
        The Setup's kinematics and the DH corrections ``c`` (m,) at ``params``.
    plane, curve
        Nominal line plane and the reference curve with its spline.
    X : ndarray, shape (4, 4)
        ``T_flange_camera``.
    dt, dz, da : float
        Time offset (s), scale error, rotation error about the optical axis (rad).
    coefs : ndarray, shape (n_coefficients,)
        Spline coefficients of the curve's normal offsets (m).
    s_guess : ndarray, shape (P,), optional
        Foot-point arc lengths of a previous evaluation (skips the KD-tree search).
    theta : ndarray, optional
        Intrinsics; with ``images.drays_dtheta`` the rays follow them and ``J_cal`` gets their columns.
    flange : tuple, optional
        ``exposure_flange_poses`` of the images at this ``dt`` and ``c``, when the caller has it already
        (the live fold reconstructs the points first at the same state).
    compiled : bool
        The per-point loop as one compiled kernel (``factors.kernels.line``); ``False``: the numpy
        reference below (the kernel's tests compare the two).
    """
    if flange is None:
        flange = exposure_flange_poses(robot, joints[0], joints[1], images.stamps + dt, params, c, compiled=compiled)
    XR = X @ rot_z(da)
    T_cam = flange[0] @ XR  # (M, 4, 4)
    rays = images.rays
    with_theta = theta is not None and images.drays_dtheta is not None
    k_px = images.k_px
    if with_theta:
        rays = rays.copy()
        rays[:, :2] += images.drays_dtheta @ (np.asarray(theta) - images.theta0)
        # The px per metre follow the focal length too (u is measured along the row: fx), or the residuals
        # shrink as fx grows: the live demo's fx ran 4.6 % off, X 32 mm, dz 20 sigma.
        k_px = k_px * (theta[0] / images.theta0[0])
    if compiled:
        ev = _line_residuals_compiled(images, rays, k_px, T_cam, XR, plane, curve, flange, dz=dz, da=da,
                                      coefs=coefs, pixel_sigma=pixel_sigma, robust=robust, robust_k=robust_k,
                                      jacobians=jacobians, s_guess=s_guess, with_theta=with_theta)
    else:
        ev = _line_residuals_numpy(images, rays, k_px, T_cam, XR, plane, curve, flange, dz=dz, da=da, coefs=coefs,
                                   pixel_sigma=pixel_sigma, robust=robust, robust_k=robust_k, jacobians=jacobians,
                                   s_guess=s_guess, with_theta=with_theta)
    if with_theta and ev.J_cal is not None:
        ev.J_cal[:, ev.J_cal.shape[1] - images.drays_dtheta.shape[2]] += ev.e / theta[0]  # d rho / d fx
    return ev


def _line_residuals_numpy(images: LineImages, rays: np.ndarray, k_px: np.ndarray, T_cam: np.ndarray,
                          XR: np.ndarray, plane: PlaneFrame, curve: ReferenceCurve, flange: tuple, *, dz: float,
                          da: float, coefs: np.ndarray, pixel_sigma: float, robust: str, robust_k: float,
                          jacobians: bool, s_guess: np.ndarray | None, with_theta: bool) -> LineEvaluation:
    """The reference of ``factors.kernels.line.line_eval``: ``line_residuals`` in numpy, point by point."""
    _, V, J_c, J_q, w2 = flange
    img, n = images.image, plane.normal
    R = T_cam[img, :3, :3]
    n_cam = (np.swapaxes(T_cam[:, :3, :3], 1, 2) @ n)[img]  # plane normal in the camera frame
    n_ray = np.einsum("pi,pi->p", n_cam, rays)
    H = (T_cam[:, :3, 3] @ n - plane.offset)[img]  # (P,) camera height over the plane, m (signed)
    lam = -H / n_ray  # the ray meets the plane at c + lam R ray
    cc = T_cam[img, :3, 3]
    d = (R @ rays[:, :, None])[:, :, 0]
    scale = 1.0 + dz
    p = cc + (scale * lam)[:, None] * d
    p2 = plane.to_2d(p)
    s, r, t, nrm = curve.foot(p2, s_guess, compiled=False)
    idx, B, dB = curve.basis(s)
    w = np.sum(B * coefs[idx], axis=1)
    rho = images.height0 / (scale * H)
    k = rho * k_px  # px per metre at this state
    e = k * (np.einsum("ij,ij->i", p2 - r, nrm) - w)
    rw = sqrt_weights(np.abs(e) / pixel_sigma, robust, robust_k) ** 2
    if not jacobians:
        return LineEvaluation(e, robust_w=rw, s=s)
    dw = np.sum(dB * coefs[idx], axis=1)
    g3 = (nrm - dw[:, None] * t) @ plane.E.T  # d e_m / d p (base): the foot point slides along the reference
    g_cam = (np.swapaxes(R, 1, 2) @ g3[:, :, None])[:, :, 0]
    g_d = np.einsum("pi,pi->p", g3, d)
    # Right perturbation [w, v] of T_base_camera: c' = c + R v, ray' = ray + w x ray.
    dlam_dw = -(lam / n_ray)[:, None] * cross_rows(rays, n_cam)
    dlam_dv = -n_cam / n_ray[:, None]
    de_cam = np.empty((len(e), 6))
    de_cam[:, :3] = scale * (g_d[:, None] * dlam_dw + lam[:, None] * cross_rows(rays, g_cam))
    de_cam[:, 3:] = g_cam + scale * g_d[:, None] * dlam_dv
    de_cam *= k[:, None]
    de_cam[:, 3:] -= (e / H)[:, None] * n_cam  # rho moves with the height: d H / d v = n_cam
    # T_cam = T_bf X Rz(da): xi_cam = Ad((X Rz)^-1) xi_bf = Ad(Rz^-1) xi_X; d/d da is e_z.
    de_bf = de_cam @ adjoint(se3_inverse(XR))
    m = J_c.shape[2]
    n_th = images.drays_dtheta.shape[2] if with_theta else 0
    J_cal = np.empty((len(e), 9 + m + n_th))
    J_cal[:, :6] = de_cam @ adjoint(rot_z(-da))
    J_cal[:, 6] = np.einsum("pi,pi->p", de_bf, V[img])
    J_cal[:, 7] = k * lam * g_d - e / scale
    J_cal[:, 8] = de_cam[:, 2]
    if m:
        J_cal[:, 9:9 + m] = np.einsum("pi,pij->pj", de_bf, J_c[img])
    if with_theta:
        # d p / d ray = (1 + dz) (lam R - d (dlam/dray)^T), dlam/dray = -lam n_cam / n_ray; only x, y move.
        de_dray = (k * scale * lam)[:, None] * (g_cam - (g_d / n_ray)[:, None] * n_cam)
        J_cal[:, 9 + m:] = np.einsum("pi,pij->pj", de_dray[:, :2], images.drays_dtheta)
    return LineEvaluation(e, J_cal, idx, -B * k[:, None], de_bf, J_q, w2, rw, s)


def _line_residuals_compiled(images: LineImages, rays: np.ndarray, k_px: np.ndarray, T_cam: np.ndarray, XR: np.ndarray,
                             plane: PlaneFrame, curve: ReferenceCurve, flange: tuple, *, dz: float, da: float,
                             coefs: np.ndarray, pixel_sigma: float, robust: str, robust_k: float, jacobians: bool,
                             s_guess: np.ndarray | None, with_theta: bool) -> LineEvaluation:
    """``line_residuals`` by ``factors.kernels.line.line_eval`` (imported here: numba loads at the first frame)."""
    from eyesync.factors.kernels import line as kernel

    if robust not in kernel.ROBUST_CODES:
        raise EyesyncError(f"robust kind must be one of {tuple(kernel.ROBUST_CODES)}, got {robust!r}")
    _, V, J_c, J_q, w2 = flange
    T_cam = np.ascontiguousarray(T_cam, dtype=float)
    img = np.ascontiguousarray(images.image, dtype=np.int64)
    rays = np.ascontiguousarray(rays, dtype=float)
    scale = 1.0 + float(dz)
    if s_guess is None:  # the nearest vertex of each point: a KD-tree query, outside the kernel
        p2 = kernel.line_points(T_cam, img, rays, _c(plane.normal), float(plane.offset), _c(plane.E), scale)
        _, i = curve.tree.query(p2)
        s_guess = curve.s[np.minimum(i, len(curve.s) - 2)]
    n_th = images.drays_dtheta.shape[2] if with_theta else 0
    drays = np.ascontiguousarray(images.drays_dtheta, dtype=float) if with_theta else np.zeros((0, 2, 0))
    e, rw, s, J_cal, idx, J_coef, de_bf = kernel.line_eval(
        T_cam, img, rays, _c(k_px), _c(images.height0), _c(plane.normal), float(plane.offset),
        _c(plane.E), scale, _c(curve.xy), _c(curve.s), _c(curve.seg_tangent), float(curve.knot_spacing),
        int(curve.n_coefficients),
        _BSPLINE, _BSPLINE_D, np.ascontiguousarray(coefs, dtype=float), np.ascontiguousarray(s_guess, dtype=float),
        float(pixel_sigma), kernel.ROBUST_CODES[robust], float(robust_k), bool(jacobians),
        adjoint(se3_inverse(XR)), adjoint(rot_z(-da)), np.ascontiguousarray(V, dtype=float),
        np.ascontiguousarray(J_c, dtype=float), drays, n_th)
    if not jacobians:
        return LineEvaluation(e, robust_w=rw, s=s)
    return LineEvaluation(e, J_cal, idx, J_coef, de_bf, J_q, w2, rw, s)


def _c(a: np.ndarray) -> np.ndarray:
    """A C-contiguous float array (the kernels are compiled for those only: one signature each)."""
    return np.ascontiguousarray(a, dtype=float)
