"""From accepted line detections to the line block of the graph.

Variables added: ``s0`` dt (s), ``s1`` dz, ``s2`` da (rad), each a Vector1, and
``w0`` the spline coefficients of the line's normal offsets (m) from its
reference curve. The reference is built once from a first reconstruction of
all line points with dt = dz = da = 0 (``factors.line_curve``); it only needs to
be within millimetres of the line, ``w`` takes up the rest.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import gtsam
import numpy as np

from eyesync.factors.camera import undistort, undistort_jacobian
from eyesync.factors.errors import EyesyncError
from eyesync.factors.exposure import corrected_dh_arrays, exposure_flange_poses, fit_half_window
from eyesync.factors.kinematics import Robot
from eyesync.factors.line_curve import (REFERENCE_CELL_M, PlaneFrame, ReferenceCurve, image_outliers, stray_points,
                                        order_points_along_curve)
from eyesync.factors.line_factor import LineImages, reconstruct
from eyesync.service.graph import COEF_KEY, DA_KEY, DT_KEY, DZ_KEY, INTRINSICS_KEY, OFFSETS_KEY, X_KEY, ProblemSpec
from eyesync.service.line_system import LineState, LineSystem
from eyesync.service.messages import LineDetection

log = logging.getLogger(__name__)


@dataclass
class LineConfig:
    dt_prior_sigma: float = 0.05  # s; also the largest |dt| the joint window must cover
    dz_prior_sigma: float = 0.5
    da_prior_sigma: float = 0.1  # rad
    knot_spacing: float = 0.02  # m between spline knots of the curve
    offset_prior_sigma: float = 0.01  # m, weak prior on each curve offset
    smoothness_sigma: float = 1e-3  # m, on each second difference of the offsets
    outlier_px: float = 4.0  # px from its image's smooth line: a gross outlier, dropped
    # dz and dt are reported only when at least ``min_lateral_points`` line points were seen more than
    # ``lateral_offset`` m (on the plane) from the image centre column: with the line held at the centre
    # they are only weakly tied to the data and tiny model errors decide them (a line-following-only
    # log measured 4 sigma errors).
    lateral_offset: float = 0.01
    min_lateral_points: int = 200


@dataclass
class LineBlock:
    """The line images as a ``dense_solver.Block`` over X, dt, dz, da, [c], [intrinsics] and the curve."""

    system: LineSystem
    has_c: bool
    n_c: int = 0  # DH corrections the line rows see
    n_theta: int = 0  # intrinsics the line rows refine (0: held)

    @property
    def cal_keys(self) -> list[tuple[int, slice]]:
        keys = [(X_KEY, slice(0, 6)), (DT_KEY, slice(6, 7)), (DZ_KEY, slice(7, 8)), (DA_KEY, slice(8, 9))]
        if self.has_c:
            keys.append((OFFSETS_KEY, slice(9, 9 + self.n_c)))
        if self.n_theta:
            keys.append((INTRINSICS_KEY, slice(9 + self.n_c, 9 + self.n_c + self.n_theta)))
        return keys

    def state(self, values: gtsam.Values) -> LineState:
        return LineState(values.atPose3(X_KEY).matrix(), float(values.atVector(DT_KEY)[0]),
                         float(values.atVector(DZ_KEY)[0]), float(values.atVector(DA_KEY)[0]),
                         values.atVector(OFFSETS_KEY) if self.has_c else None, values.atVector(COEF_KEY),
                         values.atVector(INTRINSICS_KEY) if self.n_theta else None)

    def normal(self, values: gtsam.Values, jacobians: bool):
        ln = self.system.evaluate(self.state(values), jacobians)
        if not jacobians:
            return ln.chi2, [], []
        H, eta = [], []
        cal = self.cal_keys
        for i, (ki, si) in enumerate(cal):
            eta.append((ki, ln.eta_cal[si]))
            H.append((ki, COEF_KEY, ln.H_cal_w[si]))
            for kj, sj in cal[i:]:
                H.append((ki, kj, ln.H_cal[si, sj]))
        H.append((COEF_KEY, COEF_KEY, ln.H_w))
        eta.append((COEF_KEY, ln.eta_w))
        return ln.chi2, H, eta


@dataclass
class LineData:
    block: LineBlock
    priors: gtsam.NonlinearFactorGraph
    initial: dict  # key -> initial value
    prior_sigmas: dict  # key -> (dim,) prior sigma, for the observability check
    used: int
    skipped: int
    outliers: int  # points dropped as gross outliers of their image, or in a piece too small to be line
    lateral_per_image: np.ndarray  # (M,) points seen more than ``LineConfig.lateral_offset`` from the centre column
    stamp_limit: float = np.inf  # s: detections stamped later were skipped (too near the last joint state)

    @property
    def lateral_points(self) -> int:
        return int(self.lateral_per_image.sum())


def _second_difference(n: int) -> np.ndarray:
    D = np.zeros((max(n - 2, 0), n))
    for i in range(n - 2):
        D[i, i:i + 3] = [1.0, -2.0, 1.0]
    return D


def _linear_prior(key: int, A: np.ndarray, sigma: float) -> gtsam.CustomFactor:
    """``A x ~ N(0, sigma^2 I)`` on one vector variable."""

    def error(this, values, H):
        if H is not None:
            H[0] = np.asfortranarray(A)
        return A @ values.atVector(key)

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(A.shape[0], sigma), gtsam.KeyVector([key]), error)


MIN_LINE_DETECTIONS = 3  # inside the joint states: fewer, and the line solve waits (the board alone is solved)


def detections_inside_joints(detections: list[LineDetection], joint_stamps: np.ndarray,
                             config: LineConfig) -> list[LineDetection]:
    """The detections (sorted by stamp) whose exposure can be placed on the joint states (s, sorted) whatever
    dt within two of its prior sigmas: the line solve's frames."""
    if len(joint_stamps) == 0:
        return []
    W = 2.0 * config.dt_prior_sigma
    return [d for d in sorted(detections, key=lambda d: d.stamp)
            if d.stamp - W >= joint_stamps[0] and d.stamp + W <= joint_stamps[-1]]


def build_line_data(spec: ProblemSpec, params: tuple[int, ...], detections: list[LineDetection],
                    joints: tuple[np.ndarray, np.ndarray], theta: np.ndarray, X: np.ndarray, c: np.ndarray | None,
                    plane_normal: np.ndarray, plane_offset: float, config: LineConfig, robust: str, robust_k: float,
                    dt0: float = 0.0, have_dt: bool = False, refine_intrinsics: bool = False) -> LineData:
    """Rays, reference curve, priors and the vectorized block of the line detections.

    With ``refine_intrinsics`` the rays follow the intrinsics variable to first order from ``theta``.
    """
    dets = detections_inside_joints(detections, joints[0], config)
    skipped = len(detections) - len(dets)
    if len(dets) < MIN_LINE_DETECTIONS:
        raise EyesyncError(f"only {len(dets)} line detections lie inside the joint states "
                           f"(+-{2e3 * config.dt_prior_sigma:.0f} ms)")
    plane = PlaneFrame.from_plane(plane_normal, plane_offset)
    # First reconstruction (dt0, dz = da = 0) to place the reference curve and the pixel weights.
    pts = _line_points(dets, spec.robot, params, c, joints, X, dt0, theta, spec.camera.skew, plane,
                       max(config.outlier_px, 8 * spec.pixel_sigma))
    p2 = plane.to_2d(pts.p)
    stray = stray_points(p2)  # not line the reference follows: no residuals either
    if stray.any():
        pts, p2 = pts.without(stray), p2[~stray]
    # The cloud passes the chain's end cells by about a cell (their averages lie inside it): reach 5 cells.
    curve = ReferenceCurve.from_polyline(extended_past_points(order_points_along_curve(p2), p2, config.knot_spacing / 4,
                                                              reach=5 * REFERENCE_CELL_M), config.knot_spacing)
    images = LineImages(pts.rays, pts.image, pts.stamps, _pixels_per_metre(theta, plane, curve, pts),
                        pts.cc @ plane.normal - plane.offset,
                        *(_ray_jacobian(theta, spec.camera.skew, pts.rays) if refine_intrinsics else (None, None)))
    system = LineSystem(images=images, joints=joints, robot=spec.robot, params=params, plane=plane, curve=curve,
                        pixel_sigma=spec.pixel_sigma, joint_sigma=spec.joint_sigma, robust=robust, robust_k=robust_k,
                        gross_px=GROSS_GATE * max(config.outlier_px, 8 * spec.pixel_sigma))

    K = curve.n_coefficients
    priors = gtsam.NonlinearFactorGraph()
    sig = {DT_KEY: config.dt_prior_sigma, DZ_KEY: config.dz_prior_sigma, DA_KEY: config.da_prior_sigma}
    initial = {DT_KEY: np.array([dt0]), DZ_KEY: np.zeros(1), DA_KEY: np.zeros(1), COEF_KEY: np.zeros(K)}
    if have_dt:  # moving board views brought dt (and its prior) already
        del sig[DT_KEY], initial[DT_KEY]
    for key, s in sig.items():
        priors.add(gtsam.PriorFactorVector(key, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, s)))
    priors.add(gtsam.PriorFactorVector(COEF_KEY, np.zeros(K), gtsam.noiseModel.Isotropic.Sigma(K, config.offset_prior_sigma)))
    if K > 2:
        priors.add(_linear_prior(COEF_KEY, _second_difference(K), config.smoothness_sigma))
    log.info("line block: %d images, %d points, reference %.3f m, %d coefficients", len(dets), len(pts.rays),
             curve.length, K)
    block = LineBlock(system, c is not None, len(c) if c is not None else 0, len(theta) if refine_intrinsics else 0)
    return LineData(block, priors, initial,
                    {k: np.array([s]) for k, s in sig.items()},
                    int(np.count_nonzero(np.bincount(pts.image, minlength=len(dets)))),  # frames with points left
                    skipped, int(pts.bad.sum()),
                    np.bincount(pts.image, np.abs(pts.rays[:, 0] * pts.depth) > config.lateral_offset,
                                minlength=len(dets)).astype(int), float(joints[0][-1] - 2.0 * config.dt_prior_sigma))


GROSS_GATE = 3.0  # x the gross-outlier distance (LineConfig.outlier_px or 8 sigma): the second stage's gate


def extended_past_points(xy: np.ndarray, p2: np.ndarray, margin: float, reach: float | None = None) -> np.ndarray:
    """The polyline ``xy`` (K, 2) continued straight along its end tangents to ``margin`` m past the
    farthest of the points ``p2`` (N, 2) beyond each end; with ``reach`` (m), of those within ``reach`` of
    that end only: on a curved line a point far from the end can lie far along its tangent (a stray
    frame's two points mid-cloud had made a 0.61-m reference 1.17 m long).

    The polyline through the points' cell averages can end inside the cloud, and points past a reference's
    end have their foot clamped there: they were measured against the end tangent continued straight, the
    offset spline held at its end value. On a curved line that is a model error (kappa d^2 / 2), and with a
    short reference (a test motion sees ~9 cm of line) it tilted the images' lines against the curve, which
    is what da measures: noise-free (simdata seed 1, 40 test-motion frames) da was 1.43 mrad off at a
    sigma of 0.05; continued 0.5 mm past the points 0.37, 5 mm 0.05, 20 mm 0.21 mrad. With 0.3 px noise
    (seeds 1-3, 40-120 frames) da was 5-9 sigma off, within 1.6 once continued.
    """
    xy = np.asarray(xy, dtype=float)
    out = [xy]
    for end, inner in ((0, min(3, len(xy) - 1)), (len(xy) - 1, max(len(xy) - 4, 0))):
        t = xy[end] - xy[inner]
        norm = float(np.linalg.norm(t))
        if norm < 1e-9:
            continue
        t /= norm
        near = p2 if reach is None else p2[np.linalg.norm(p2 - xy[end], axis=1) <= reach]
        overhang = max(float(np.max((near - xy[end]) @ t, initial=0.0)), 0.0) + margin
        steps = np.linspace(0.0, overhang, max(2, int(np.ceil(overhang / 2e-3)) + 1))[1:]
        ext = xy[end] + steps[:, None] * t
        out = [ext[::-1]] + out if end == 0 else out + [ext]
    return np.concatenate(out)


@dataclass
class LinePoints:
    """Line points of some images reconstructed on the nominal plane (dz = da = 0)."""

    rays: np.ndarray  # (P, 3) undistorted rays [x, y, 1], camera frame
    image: np.ndarray  # (P,) image index of each point
    stamps: np.ndarray  # (M,) camera stamps (s)
    p: np.ndarray  # (P, 3) base frame, on the plane
    R: np.ndarray  # (P, 3, 3) camera orientation of each point's image
    cc: np.ndarray  # (P, 3) camera centre
    depth: np.ndarray  # (P,) m along the optical axis
    bad: np.ndarray  # (P0,) gross outliers dropped, over the points as received
    flange: tuple  # exposure_flange_poses of the images (T_base_flange (M, 4, 4), V, J_c, J_q, w2)

    def without(self, drop: np.ndarray) -> "LinePoints":
        """These points less ``drop`` (P,) bool, which join ``bad``; the images stay (some may hold none)."""
        keep = ~drop
        bad = self.bad.copy()
        bad[np.flatnonzero(~self.bad)[drop]] = True
        return replace(self, rays=self.rays[keep], image=self.image[keep], p=self.p[keep], R=self.R[keep],
                       cc=self.cc[keep], depth=self.depth[keep], bad=bad)


def _line_points(dets: list[LineDetection], robot, params, c, joints, X: np.ndarray, dt: float, theta: np.ndarray,
                 skew: float, plane: PlaneFrame, outlier_px: float) -> LinePoints:
    counts = np.array([len(d.points) for d in dets])
    pix = np.concatenate([d.points for d in dets])
    image = np.repeat(np.arange(len(dets)), counts)
    # Gross outliers (a reflection, a second edge) are dropped before anything: they would
    # bend the reference curve. Smaller ones are left to the per-point robust kernel.
    bad = image_outliers(pix, image, len(dets), outlier_px)
    pix, image = pix[~bad], image[~bad]
    xy = undistort(theta, skew, pix)
    rays = np.column_stack([xy, np.ones(len(xy))])
    stamps = np.array([d.stamp for d in dets])
    flange = exposure_flange_poses(robot, joints[0], joints[1], stamps + dt, params, c)
    T_cam = flange[0] @ X
    R, cc = T_cam[image, :3, :3], T_cam[image, :3, 3]
    p = reconstruct(R, cc, rays, plane, 0.0)
    depth = np.einsum("pi,pi->p", p - cc, R[:, :, 2])
    return LinePoints(rays, image, stamps, p, R, cc, depth, bad, flange)


def _pixels_per_metre(theta: np.ndarray, plane: PlaneFrame, curve: ReferenceCurve, pts: LinePoints,
                      foot: tuple | None = None, *, compiled: bool = False) -> np.ndarray:
    """(P,) px per metre across the curve at each point, at the state the points were reconstructed at
    (``LineImages.height0`` carries it to other states).

    ``foot``: ``curve.foot`` of the points, when the caller has it already. ``compiled``: by
    ``factors.kernels.fold.pixels_per_metre`` (this function is its reference).
    """
    nrm = (foot or curve.foot(plane.to_2d(pts.p), compiled=compiled))[3]
    if compiled:
        from eyesync.factors.kernels import fold as kernel, writable

        return kernel.pixels_per_metre(float(theta[0]), writable(pts.R), writable(pts.cc), writable(pts.depth),
                                       writable(nrm), writable(plane.normal), float(plane.offset), writable(plane.E))
    row_dir = plane.to_2d(pts.cc + pts.R[:, :, 0]) - plane.to_2d(pts.cc)  # +u direction, in the plane
    row_dir /= np.maximum(np.linalg.norm(row_dir, axis=1, keepdims=True), 1e-12)
    cos = np.abs(np.einsum("pi,pi->p", row_dir, nrm))
    return theta[0] / pts.depth / np.maximum(cos, 0.2)


def _ray_jacobian(theta: np.ndarray, skew: float, rays: np.ndarray, *,
                  compiled: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(d [x, y] / d theta (P, 2, n), theta0)`` of undistorted rays (P, 3) at ``theta``.

    ``compiled``: by ``factors.kernels.fold.undistort_jacobian`` (a live frame's ~0.3 ms of numpy in ~2 us).
    """
    if compiled:
        from eyesync.factors.kernels import fold as kernel, writable

        return kernel.undistort_jacobian(writable(theta), float(skew), writable(rays)), np.array(theta, dtype=float)
    return undistort_jacobian(theta, skew, rays[:, :2]), np.array(theta, dtype=float)


def line_points_at(dets: list[LineDetection], system: LineSystem, X: np.ndarray, dt: float, c: np.ndarray | None,
                   theta: np.ndarray, skew: float, outlier_px: float) -> LinePoints:
    """New frames' points reconstructed on the nominal plane with an existing ``system``'s robot at a solved state.

    With ``system.compiled`` and a DH robot, one kernel (``factors.kernels.fold.frame_points``) does it all;
    else (and as the kernel's reference) ``_line_points``.
    """
    half_window = fit_half_window(system.joints[0])
    if system.compiled and isinstance(system.robot, Robot) and len(system.joints[0]) >= 2 * half_window:
        return _line_points_compiled(dets, system.robot, system.params, c, system.joints, X, dt, theta, skew,
                                     system.plane, outlier_px, half_window)
    return _line_points(dets, system.robot, system.params, c, system.joints, X, dt, theta, skew, system.plane,
                        outlier_px)


_DEGREE = 3  # factors.exposure.smooth_joints' default, which exposure_flange_poses uses


def frame_pixels(dets: list[LineDetection]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frames' points as the kernels take them: pixels (P0, 2) in order, counts (M,) per frame, stamps (M,) s."""
    from eyesync.factors.kernels import I8, writable

    if len(dets) == 1:  # (a live frame: no concatenation)
        return writable(dets[0].points), np.array([len(dets[0].points)], dtype=I8), np.array([dets[0].stamp])
    return (np.concatenate([d.points for d in dets]).astype(float, copy=False),
            np.array([len(d.points) for d in dets], dtype=I8), np.array([d.stamp for d in dets]))


def _line_points_compiled(dets: list[LineDetection], robot: Robot, params, c, joints, X: np.ndarray, dt: float,
                          theta: np.ndarray, skew: float, plane: PlaneFrame, outlier_px: float,
                          half_window: int) -> LinePoints:
    """``_line_points`` of a DH robot's frames as four kernel calls: the outliers, the exposure fit, FK with
    its Jacobian, and ``factors.kernels.fold.frame_points`` (the numpy around them was ~0.2 ms a frame)."""
    from eyesync.factors.kernels import I8, exposure, fold as kernel, outliers, writable

    pix, counts, stamps = frame_pixels(dets)
    # Gross outliers first (image_outliers' defaults: a robust cubic, 6 iterations, 2 px Cauchy scale)
    starts = np.concatenate([[0], np.cumsum(counts[:-1])]) if len(dets) > 1 else np.zeros(1, dtype=I8)
    bad = outliers.image_outliers(pix[:, 0].copy(), pix[:, 1].copy(), starts, counts, float(outlier_px), 3, 6, 2.0)
    # The exposure fit's windows (factors.exposure.smooth_joints) and the flange poses there
    js, jq = writable(joints[0]), writable(joints[1])
    t, n = stamps + dt, 2 * half_window
    inside, first = kernel.exposure_windows(js, t, half_window, n)
    if not inside:
        raise EyesyncError("an exposure time lies outside the joint states received")
    q, qdot, _, w = exposure.smooth_fit(js, jq, t, first, n, _DEGREE, half_window)
    dh, T_last, joint_cols = corrected_dh_arrays(robot, params, c)
    T, J = exposure.dh_jacobian_batch(dh, q, robot.modified, T_last)
    image, rays, p, R, cc, depth, V, J_c, J_q, w2 = kernel.frame_points(
        pix, counts, bad, writable(theta), float(skew), T, J, qdot, w, joint_cols, np.array(params, dtype=I8),
        writable(X), writable(plane.normal), float(plane.offset))
    return LinePoints(rays, image, stamps, p, R, cc, depth, bad, (T, V, J_c, J_q, w2))


def line_images_from(pts: LinePoints, plane: PlaneFrame, curve: ReferenceCurve, theta: np.ndarray, skew: float,
                     refine_intrinsics: bool = False, foot: tuple | None = None, *,
                     compiled: bool = True) -> tuple[LineImages, tuple]:
    """``LineImages`` of reconstructed points for ``curve``, and the foot points ``(s, r, t, n)`` on it.

    Used by the live service to fold in new frames at a solved state. The arc lengths ``s`` tell the
    caller which points fall outside the reference curve. ``foot``: ``curve.foot`` of the points, if known.
    ``compiled``: the px per metre by a kernel (``False``: the numpy reference).
    """
    foot = foot or curve.foot(plane.to_2d(pts.p), compiled=compiled)
    extra = _ray_jacobian(theta, skew, pts.rays, compiled=compiled) if refine_intrinsics else (None, None)
    k_px = _pixels_per_metre(theta, plane, curve, pts, foot, compiled=compiled)
    return LineImages(pts.rays, pts.image, pts.stamps, k_px, pts.cc @ plane.normal - plane.offset, *extra), foot
