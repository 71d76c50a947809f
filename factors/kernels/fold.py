"""A live frame's fold as a few compiled calls: its points on the plane, their foot points, its normal equations.

A 30-point line frame folded live (``service.incremental.IncrementalLine.fold``) cost ~0.7 ms in ~200
small numpy calls, the arithmetic itself a few microseconds. These kernels, with those of ``outliers``,
``exposure``, ``line`` and ``normal`` called directly (no numpy around them), make it a few calls. The
references, kept and tested against these to 1e-10 (tests/test_fold_kernels.py):

- ``frame_points``: ``service.line_problem._line_points`` after the outliers and the exposure fit (the
  flange poses' columns, undistortion, the rays met with the nominal plane) for a DH robot, and
  ``exposure_windows``: ``factors.exposure.smooth_joints``' sample windows;
- ``undistort_points``: ``factors.camera.undistort`` (OpenCV's iterative inverse, same iteration), and
  ``undistort_jacobian``: ``factors.camera.undistort_jacobian`` (the rays' derivative when the intrinsics
  are refined);
- ``curve_foot``: ``factors.line_curve.ReferenceCurve.foot`` from known arc lengths;
- ``pixels_per_metre``: ``service.line_problem._pixels_per_metre``;
- ``frame_cameras``: what ``factors.line_factor.line_residuals`` and ``LineSystem._accumulate`` compute in
  numpy around their kernels (``X Rz(da)``, the cameras, two adjoints, each image's first point).

Why not one kernel each for the points and the normal equations (tried): a kernel that calls another
file's kernels links their code and optimizes it again, ~7-8 s of CPU more per fused kernel on a fresh
cache (the suite starts from one), for ~20 us a fold. And numba's disk cache checks only the source file
of the function compiled: ``curve_foot`` calls ``line._foot`` (a few lines), so after an edit there its
cached code is stale until this file changes too (or ``__pycache__`` is cleared).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from eyesync.factors.kernels.line import _foot
from eyesync.factors.kernels.small import adjoint


@njit(cache=True)
def undistort_points(u, v, fx, fy, cx, cy, skew, dist, max_iter, eps):
    """Normalized undistorted ``(x, y)`` (N, 2) of pixels ``u, v`` (N,): ``cv2.undistortPoints``'s iteration.

    ``dist`` (5,) ``[k1, k2, p1, p2, k3]``; the skew is taken out first as ``factors.camera.undistort`` does.
    The loop stops as OpenCV's does (``criteria`` COUNT | EPS): after ``max_iter`` steps or once the
    re-projection of the estimate is within ``eps`` px of the pixel.
    """
    N = u.shape[0]
    out = np.empty((N, 2))
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    ifx, ify = 1.0 / fx, 1.0 / fy
    for p in range(N):
        uu = u[p] - skew * (v[p] - cy) / fy
        vv = v[p]
        x0 = (uu - cx) * ifx
        y0 = (vv - cy) * ify
        x, y = x0, y0
        error = 1.7976931348623157e308
        for _ in range(max_iter):
            if error < eps:
                break
            r2 = x * x + y * y
            icdist = 1.0 / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
            if icdist < 0:  # OpenCV: the iteration diverges, keep the distorted point
                x, y = x0, y0
                break
            dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
            dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
            xn = (x0 - dx) * icdist
            yn = (y0 - dy) * icdist
            if xn == x and yn == y:  # a fixed point to the last bit: every further step returns it (OpenCV's too)
                break
            x, y = xn, yn
            r2 = x * x + y * y  # the re-projection, term by term as OpenCV writes it
            r4 = r2 * r2
            r6 = r4 * r2
            a1 = 2.0 * x * y
            cdist = 1.0 + k1 * r2 + k2 * r4 + k3 * r6
            xd = x * cdist + p1 * a1 + p2 * (r2 + 2.0 * x * x)
            yd = y * cdist + p1 * (r2 + 2.0 * y * y) + p2 * a1
            error = np.sqrt((xd * fx + cx - uu) ** 2 + (yd * fy + cy - vv) ** 2)
        out[p, 0] = x
        out[p, 1] = y
    return out


@njit(cache=True)
def undistort_jacobian(theta, skew, rays):
    """``d [x, y] / d theta`` (N, 2, n) of undistorted rays (N, 3) ``[x, y, 1]`` of fixed pixels at ``theta`` (n,)
    (8 or 9): ``factors.camera.undistort_jacobian``, ``-(d uv / d xy)^-1 d uv / d theta``, the 2x2 inverted
    in closed form."""
    N, n = rays.shape[0], theta.shape[0]
    fx, fy = theta[0], theta[1]
    k1, k2, p1, p2 = theta[4], theta[5], theta[6], theta[7]
    k3 = theta[8] if n > 8 else 0.0
    out = np.zeros((N, 2, n))
    B = np.zeros((2, n))
    for p in range(N):
        x, y = rays[p, 0], rays[p, 1]
        r2 = x * x + y * y
        g = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = x * y
        xd = g * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
        yd = g * y + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
        dg = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        dxd_dx = g + 2.0 * x * x * dg + 2.0 * p1 * y + 6.0 * p2 * x
        dxd_dy = 2.0 * x * y * dg + 2.0 * p1 * x + 2.0 * p2 * y
        dyd_dx = dxd_dy
        dyd_dy = g + 2.0 * y * y * dg + 6.0 * p1 * y + 2.0 * p2 * x
        a00, a01 = fx * dxd_dx + skew * dyd_dx, fx * dxd_dy + skew * dyd_dy
        a10, a11 = fy * dyd_dx, fy * dyd_dy
        B[:, :] = 0.0
        B[0, 0], B[1, 1], B[0, 2], B[1, 3] = xd, yd, 1.0, 1.0
        dx0, dx1, dx2, dx3 = x * r2, x * r2 * r2, 2.0 * xy, r2 + 2.0 * x * x
        dy0, dy1, dy2, dy3 = y * r2, y * r2 * r2, r2 + 2.0 * y * y, 2.0 * xy
        B[0, 4], B[1, 4] = fx * dx0 + skew * dy0, fy * dy0
        B[0, 5], B[1, 5] = fx * dx1 + skew * dy1, fy * dy1
        B[0, 6], B[1, 6] = fx * dx2 + skew * dy2, fy * dy2
        B[0, 7], B[1, 7] = fx * dx3 + skew * dy3, fy * dy3
        if n > 8:
            dx4, dy4 = x * r2**3, y * r2**3
            B[0, 8], B[1, 8] = fx * dx4 + skew * dy4, fy * dy4
        det = a00 * a11 - a01 * a10
        for c in range(n):
            out[p, 0, c] = -(a11 * B[0, c] - a01 * B[1, c]) / det
            out[p, 1, c] = -(a00 * B[1, c] - a10 * B[0, c]) / det
    return out


@njit(cache=True)
def exposure_windows(stamps, t, half_window, n):
    """``factors.exposure.smooth_joints``' windows: whether every time ``t`` (M,) lies inside the sorted
    ``stamps`` (K,), and the first sample (M,) of each ``n``-sample window (numpy's reductions on one
    frame's arrays cost ~15 us)."""
    K, M = stamps.shape[0], t.shape[0]
    first = np.empty(M, dtype=np.int64)
    ok = True
    for m in range(M):
        k = np.searchsorted(stamps, t[m], side="right") - 1
        if k < 0 or t[m] > stamps[K - 1]:
            ok = False
        first[m] = min(max(k - half_window + 1, 0), K - n)
    return ok, first


@njit(cache=True)
def frame_points(pix, counts, bad, theta, skew, T, J, qdot, w, joint_cols, param_cols, X, normal, offset):
    """``_line_points``'s outputs from its images' pixels, outliers and exposure fit (dz = da = 0).

    ``pix`` (P0, 2) the images' pixels in order, ``counts`` (M,) per image, ``bad`` (P0,) their gross
    outliers (``kernels.outliers.image_outliers``); ``T`` (M, 4, 4) and ``J`` (M, 6, 4 n) the flange poses
    and DH Jacobians at the fitted angles (``kernels.exposure.dh_jacobian_batch``), ``qdot`` (M, n) the
    rates and ``w`` (M, k) the value weights of the fit (``kernels.exposure.smooth_fit``); ``joint_cols``
    (n,) and ``param_cols`` (m,) the columns of ``J`` that are the joints and the corrections. Returns
    ``image`` (P,), ``rays`` (P, 3), ``p`` (P, 3), ``R`` (P, 3, 3), ``cc`` (P, 3), ``depth`` (P,) and the
    rest of ``exposure_flange_poses``: ``V`` (M, 6), ``J_c`` (M, 6, m), ``J_q`` (M, 6, n), ``w2`` (M,).
    """
    M, P0 = counts.shape[0], pix.shape[0]
    nq, nc, nw = joint_cols.shape[0], param_cols.shape[0], w.shape[1]
    J_q = np.empty((M, 6, nq))
    J_c = np.empty((M, 6, nc))
    V = np.zeros((M, 6))
    w2 = np.zeros(M)
    for m in range(M):
        for i in range(6):
            for j in range(nq):
                J_q[m, i, j] = J[m, i, joint_cols[j]]
                V[m, i] += J_q[m, i, j] * qdot[m, j]
            for j in range(nc):
                J_c[m, i, j] = J[m, i, param_cols[j]]
        for j in range(nw):
            w2[m] += w[m, j] * w[m, j]
    # The points kept, undistorted, met with the plane from their image's camera T X
    P = 0
    for p in range(P0):
        if not bad[p]:
            P += 1
    image = np.empty(P, dtype=np.int64)
    u = np.empty(P)
    v = np.empty(P)
    j, a = 0, 0
    for m in range(M):
        for p in range(a, a + counts[m]):
            if not bad[p]:
                image[j] = m
                u[j] = pix[p, 0]
                v[j] = pix[p, 1]
                j += 1
        a += counts[m]
    dist = np.zeros(5)
    for i in range(min(theta.shape[0] - 4, 5)):
        dist[i] = theta[4 + i]
    xy = undistort_points(u, v, theta[0], theta[1], theta[2], theta[3], skew, dist, 50, 1e-14)
    T_cam = _times(T, X)
    rays = np.empty((P, 3))
    p_out = np.empty((P, 3))
    R = np.empty((P, 3, 3))
    cc = np.empty((P, 3))
    depth = np.empty(P)
    d = np.empty(3)
    for p in range(P):
        m = image[p]
        rays[p, 0], rays[p, 1], rays[p, 2] = xy[p, 0], xy[p, 1], 1.0
        dn, cn = 0.0, 0.0
        for i in range(3):
            d[i] = T_cam[m, i, 0] * rays[p, 0] + T_cam[m, i, 1] * rays[p, 1] + T_cam[m, i, 2]
            dn += d[i] * normal[i]
            cn += T_cam[m, i, 3] * normal[i]
            cc[p, i] = T_cam[m, i, 3]
            for k in range(3):
                R[p, i, k] = T_cam[m, i, k]
        lam = (offset - cn) / dn
        dep = 0.0
        for i in range(3):
            p_out[p, i] = cc[p, i] + lam * d[i]
            dep += (p_out[p, i] - cc[p, i]) * T_cam[m, i, 2]
        depth[p] = dep
    return image, rays, p_out, R, cc, depth, V, J_c, J_q, w2


@njit(cache=True)
def curve_foot(p2, xy, s_vert, seg_t, s_guess):
    """``ReferenceCurve.foot`` of points (N, 2) from arc lengths ``s_guess`` (N,): ``s``, ``r``, ``t``, ``n``."""
    N = p2.shape[0]
    s = np.empty(N)
    r = np.empty((N, 2))
    t = np.empty((N, 2))
    nrm = np.empty((N, 2))
    for p in range(N):
        i, sp = _foot(p2[p, 0], p2[p, 1], xy, s_vert, seg_t, s_guess[p])
        tx, ty = seg_t[i, 0], seg_t[i, 1]
        s[p] = sp
        r[p, 0] = xy[i, 0] + tx * (sp - s_vert[i])
        r[p, 1] = xy[i, 1] + ty * (sp - s_vert[i])
        t[p, 0], t[p, 1] = tx, ty
        nrm[p, 0], nrm[p, 1] = -ty, tx
    return s, r, t, nrm


@njit(cache=True)
def pixels_per_metre(fx, R, cc, depth, nrm, normal, offset, E):
    """(P,) px per metre across the curve (normals ``nrm`` (P, 2)) along each point's image row ``R[:, :, 0]``."""
    P = depth.shape[0]
    out = np.empty(P)
    for p in range(P):
        a0, a1, b0, b1 = 0.0, 0.0, 0.0, 0.0
        for i in range(3):  # to_2d(cc + R[:, :, 0]) - to_2d(cc), as the reference computes it
            q = cc[p, i] - normal[i] * offset
            qa = cc[p, i] + R[p, i, 0] - normal[i] * offset
            a0 += qa * E[i, 0]
            a1 += qa * E[i, 1]
            b0 += q * E[i, 0]
            b1 += q * E[i, 1]
        r0, r1 = a0 - b0, a1 - b1
        norm = max(np.sqrt(r0 * r0 + r1 * r1), 1e-12)
        cos = abs(r0 / norm * nrm[p, 0] + r1 / norm * nrm[p, 1])
        out[p] = fx / depth[p] / max(cos, 0.2)
    return out


@njit(cache=True)
def _times(T, X):
    """``T[m] @ X`` (M, 4, 4) of poses ``T`` (M, 4, 4) and one ``X`` (4, 4), written out."""
    out = np.empty((T.shape[0], 4, 4))
    for m in range(T.shape[0]):
        for i in range(4):
            for k in range(4):
                out[m, i, k] = T[m, i, 0] * X[0, k] + T[m, i, 1] * X[1, k] + T[m, i, 2] * X[2, k] + T[m, i, 3] * X[3, k]
    return out


@njit(cache=True)
def frame_cameras(X, da, T_bf, image):
    """The cameras ``T_bf X Rz(da)`` (M, 4, 4) of images with flange poses ``T_bf`` (M, 4, 4), ``X`` (4, 4)
    ``T_flange_camera``; ``Ad((X Rz(da))^-1)`` and ``Ad(Rz(-da))`` (6, 6); the first point of each image and
    the point count, ``starts`` (M + 1,), of points ``image`` (P,) sorted by image."""
    M, P = T_bf.shape[0], image.shape[0]
    ca, sa = np.cos(da), np.sin(da)
    XR = X.copy()
    for i in range(4):
        XR[i, 0] = X[i, 0] * ca + X[i, 1] * sa
        XR[i, 1] = -X[i, 0] * sa + X[i, 1] * ca
    T_cam = _times(T_bf, XR)
    Rt = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            Rt[i, j] = XR[j, i]
    ti = np.zeros(3)
    for i in range(3):
        ti[i] = -(Rt[i, 0] * XR[0, 3] + Rt[i, 1] * XR[1, 3] + Rt[i, 2] * XR[2, 3])
    Rz = np.eye(3)
    Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1] = ca, sa, -sa, ca  # Rz(-da)
    starts = np.zeros(M + 1, dtype=np.int64)
    for p in range(P):
        starts[image[p] + 1] += 1
    for m in range(M):
        starts[m + 1] += starts[m]
    return T_cam, adjoint(Rt, ti), adjoint(Rz, np.zeros(3)), starts


@njit(cache=True)
def continuation(x0, y0, Tx, Ty, t, lat, step, n):
    """``ReferenceCurve.continued``'s new arc (its numpy reference): the curve ``end + t T + lat(t) N``
    (``N`` = ``T`` turned +90 deg) sampled at ``t`` (M,) m, resampled every ``step`` of its arc length.

    Returns ``xy`` and ``tan`` (n, 2) of the samples 1..n (unit tangents by central differences, one-sided
    at the ends, as ``np.gradient``), and ``ok``: False when the arc is shorter than ``n step``.
    """
    m = t.shape[0]
    fx, fy, arc = np.empty(m), np.empty(m), np.empty(m)
    for k in range(m):
        fx[k] = x0 + t[k] * Tx - lat[k] * Ty
        fy[k] = y0 + t[k] * Ty + lat[k] * Tx
    arc[0] = 0.0
    for k in range(1, m):
        arc[k] = arc[k - 1] + np.sqrt((fx[k] - fx[k - 1]) ** 2 + (fy[k] - fy[k - 1]) ** 2)
    xy = np.empty((n + 1, 2))
    tan = np.empty((n, 2))
    if arc[m - 1] < step * n:
        return xy[1:], tan, False
    k = 0
    for j in range(n + 1):  # np.interp: linear between the fine samples that bracket s
        s = step * j
        while k < m - 2 and arc[k + 1] <= s:
            k += 1
        if s >= arc[m - 1]:
            xy[j, 0], xy[j, 1] = fx[m - 1], fy[m - 1]
        else:
            f = (s - arc[k]) / (arc[k + 1] - arc[k])
            xy[j, 0] = fx[k] + f * (fx[k + 1] - fx[k])
            xy[j, 1] = fy[k] + f * (fy[k + 1] - fy[k])
    for j in range(1, n + 1):
        if j < n:
            gx, gy = 0.5 * (xy[j + 1, 0] - xy[j - 1, 0]), 0.5 * (xy[j + 1, 1] - xy[j - 1, 1])
        else:
            gx, gy = xy[j, 0] - xy[j - 1, 0], xy[j, 1] - xy[j - 1, 1]
        g = np.sqrt(gx * gx + gy * gy)
        tan[j - 1, 0], tan[j - 1, 1] = gx / g, gy / g
    return xy[1:], tan, True
