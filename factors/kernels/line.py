"""The line residuals and their Jacobians, one compiled loop over the points.

The reference is ``factors.line_factor.line_residuals_numpy`` (same equations, same symbols: its
module docstring has the model). Here ``T_cam`` (M, 4, 4) are the cameras ``T_base_flange X Rz(da)``
of the images, ``rays`` (P, 3) the camera rays (already moved to ``theta`` when the intrinsics are
refined), ``image`` (P,) each point's image; the curve enters as its vertices ``xy`` (V, 2), arc
lengths ``s_vert`` (V,) and segment tangents ``seg_t`` (V - 1, 2), the spline as its knot spacing and
the uniform cubic B-spline matrices ``bs`` (4, 4) and ``bsd`` (3, 4) (d/dx, not yet divided by the
spacing).
"""

from __future__ import annotations

import numpy as np
from numba import njit

ROBUST_CODES = {"none": 0, "huber": 1, "cauchy": 2}


@njit(cache=True)
def robust_weight(r, kind, k):
    """The robust weight (the square of ``factors.robust.sqrt_weights``) of a whitened norm ``r``."""
    if kind == 1:
        if r <= k:
            return 1.0
        return k / max(r, 1e-300)
    if kind == 2:
        return 1.0 / (1.0 + (r / k) ** 2)
    return 1.0


@njit(cache=True)
def robust_gh(s, kind, k):
    """``factors.robust.robust_scaling`` of one whitened norm ``s``: ``(g, h)``."""
    if kind == 1 and s > k:
        phi = np.sqrt(2.0 * k * s - k * k)
        g = phi / s
        return g, k / phi - g
    if kind == 2 and s > 1e-8:
        q = s / k
        phi = k * np.sqrt(np.log1p(q * q))
        g = phi / s
        return g, s / ((1.0 + q * q) * phi) - g
    return 1.0, 0.0


@njit(cache=True)
def line_points(T_cam, image, rays, normal, offset, E, scale):
    """In-plane coordinates (P, 2) of the physical points of the rays (``reconstruct`` then ``to_2d``)."""
    P = image.shape[0]
    out = np.empty((P, 2))
    for p in range(P):
        m = image[p]
        n_ray, cn, lam_d = 0.0, 0.0, 0.0
        d = np.zeros(3)
        for i in range(3):
            d[i] = T_cam[m, i, 0] * rays[p, 0] + T_cam[m, i, 1] * rays[p, 1] + T_cam[m, i, 2] * rays[p, 2]
            n_ray += normal[i] * d[i]
            cn += T_cam[m, i, 3] * normal[i]
        lam_d = scale * (offset - cn) / n_ray
        for j in range(2):
            acc = 0.0
            for i in range(3):
                acc += (T_cam[m, i, 3] + lam_d * d[i] - normal[i] * offset) * E[i, j]
            out[p, j] = acc
    return out


@njit(cache=True)
def _foot(px, py, xy, s_vert, seg_t, s0):
    """Segment index and foot arc length of one in-plane point (``ReferenceCurve.foot``)."""
    step = s_vert[1]
    n_seg = s_vert.shape[0] - 1
    i = min(max(int(s0 / step), 0), n_seg - 1)
    for _ in range(3):
        ds = (px - xy[i, 0]) * seg_t[i, 0] + (py - xy[i, 1]) * seg_t[i, 1]
        i = min(max(int((s_vert[i] + ds) / step), 0), n_seg - 1)
    ds = (px - xy[i, 0]) * seg_t[i, 0] + (py - xy[i, 1]) * seg_t[i, 1]
    s = min(max(s_vert[i] + ds, 0.0), s_vert[-1])
    return i, s


@njit(cache=True)
def line_eval(T_cam, image, rays, k_px, height0, normal, offset, E, scale, xy, s_vert, seg_t, knot_spacing, n_coef, bs, bsd,
              coefs, s_guess, pixel_sigma, robust, robust_k, jacobians, ad_inv_xr, ad_rz, V, J_c, drays, n_theta):
    """Residuals (P,) px, robust weights (P,), foot arc lengths (P,) and, with ``jacobians``:
    ``J_cal`` (P, 9 + m + n_theta), ``coef_idx`` (P, 4), ``J_coef`` (P, 4), ``de_bf`` (P, 6).

    ``ad_inv_xr`` is ``Ad((X Rz(da))^-1)``, ``ad_rz`` is ``Ad(Rz(-da))`` (6, 6); ``V`` (M, 6) and ``J_c``
    (M, 6, m) the images' flange velocities and DH-correction Jacobians; ``drays`` (P, 2, n_theta).
    """
    P = image.shape[0]
    m_c = J_c.shape[2]
    e = np.empty(P)
    rw = np.empty(P)
    s_out = np.empty(P)
    n_cal = 9 + m_c + n_theta
    J_cal = np.empty((P, n_cal) if jacobians else (0, n_cal))
    coef_idx = np.empty((P, 4) if jacobians else (0, 4), dtype=np.int64)
    J_coef = np.empty((P, 4) if jacobians else (0, 4))
    de_bf = np.empty((P, 6) if jacobians else (0, 6))
    d = np.empty(3)
    n_cam = np.empty(3)
    g3 = np.empty(3)
    g_cam = np.empty(3)
    de_cam = np.empty(6)
    B = np.empty(4)
    dB = np.empty(4)
    for p in range(P):
        m = image[p]
        rx, ry, rz = rays[p, 0], rays[p, 1], rays[p, 2]
        n_ray, cn = 0.0, 0.0
        for i in range(3):
            # n_cam = R^T n; d = R ray (base)
            n_cam[i] = T_cam[m, 0, i] * normal[0] + T_cam[m, 1, i] * normal[1] + T_cam[m, 2, i] * normal[2]
            d[i] = T_cam[m, i, 0] * rx + T_cam[m, i, 1] * ry + T_cam[m, i, 2] * rz
            cn += T_cam[m, i, 3] * normal[i]
        n_ray = n_cam[0] * rx + n_cam[1] * ry + n_cam[2] * rz
        H = cn - offset  # the camera's height over the plane (signed)
        lam = -H / n_ray
        sl = scale * lam
        px, py = 0.0, 0.0
        for i in range(3):
            q = T_cam[m, i, 3] + sl * d[i] - normal[i] * offset
            px += q * E[i, 0]
            py += q * E[i, 1]
        iseg, s = _foot(px, py, xy, s_vert, seg_t, s_guess[p])
        tx, ty = seg_t[iseg, 0], seg_t[iseg, 1]
        r0 = xy[iseg, 0] + tx * (s - s_vert[iseg])
        r1 = xy[iseg, 1] + ty * (s - s_vert[iseg])
        nx, ny = -ty, tx
        u = s / knot_spacing
        k0 = min(max(int(np.floor(u)), 0), n_coef - 4)
        x = u - k0
        w, dw = 0.0, 0.0
        for j in range(4):
            B[j] = bs[0, j] + x * (bs[1, j] + x * (bs[2, j] + x * bs[3, j]))
            dB[j] = (bsd[0, j] + x * (bsd[1, j] + x * bsd[2, j])) / knot_spacing
            w += B[j] * coefs[k0 + j]
            dw += dB[j] * coefs[k0 + j]
        k = k_px[p] * height0[p] / (scale * H)  # px per metre at this state (rho k_px)
        ep = k * ((px - r0) * nx + (py - r1) * ny - w)
        e[p] = ep
        rw[p] = robust_weight(abs(ep) / pixel_sigma, robust, robust_k)
        s_out[p] = s
        if not jacobians:
            continue
        # d e_m / d p (base): the foot point slides along the reference
        gx, gy = nx - dw * tx, ny - dw * ty
        g_d = 0.0
        for i in range(3):
            g3[i] = E[i, 0] * gx + E[i, 1] * gy
            g_d += g3[i] * d[i]
        for i in range(3):
            g_cam[i] = T_cam[m, 0, i] * g3[0] + T_cam[m, 1, i] * g3[1] + T_cam[m, 2, i] * g3[2]
        # Right perturbation [w, v] of T_base_camera: c' = c + R v, ray' = ray + w x ray.
        a = -lam / n_ray
        rxn0 = ry * n_cam[2] - rz * n_cam[1]
        rxn1 = rz * n_cam[0] - rx * n_cam[2]
        rxn2 = rx * n_cam[1] - ry * n_cam[0]
        rxg0 = ry * g_cam[2] - rz * g_cam[1]
        rxg1 = rz * g_cam[0] - rx * g_cam[2]
        rxg2 = rx * g_cam[1] - ry * g_cam[0]
        de_cam[0] = k * scale * (g_d * a * rxn0 + lam * rxg0)
        de_cam[1] = k * scale * (g_d * a * rxn1 + lam * rxg1)
        de_cam[2] = k * scale * (g_d * a * rxn2 + lam * rxg2)
        for i in range(3):  # rho moves with the height: d H / d v = n_cam
            de_cam[3 + i] = k * (g_cam[i] + scale * g_d * (-n_cam[i] / n_ray)) - ep / H * n_cam[i]
        vdot = 0.0
        for j in range(6):
            acc_bf, acc_x = 0.0, 0.0
            for i in range(6):
                acc_bf += de_cam[i] * ad_inv_xr[i, j]
                acc_x += de_cam[i] * ad_rz[i, j]
            de_bf[p, j] = acc_bf
            J_cal[p, j] = acc_x
            vdot += acc_bf * V[m, j]
        J_cal[p, 6] = vdot
        J_cal[p, 7] = k * lam * g_d - ep / scale
        J_cal[p, 8] = de_cam[2]
        for c in range(m_c):
            acc = 0.0
            for i in range(6):
                acc += de_bf[p, i] * J_c[m, i, c]
            J_cal[p, 9 + c] = acc
        if n_theta:
            # d p / d ray = (1 + dz) (lam R - d (dlam/dray)^T), dlam/dray = -lam n_cam / n_ray; only x, y move.
            f = k * scale * lam
            dr0 = f * (g_cam[0] - (g_d / n_ray) * n_cam[0])
            dr1 = f * (g_cam[1] - (g_d / n_ray) * n_cam[1])
            for c in range(n_theta):
                J_cal[p, 9 + m_c + c] = dr0 * drays[p, 0, c] + dr1 * drays[p, 1, c]
        for j in range(4):
            coef_idx[p, j] = k0 + j
            J_coef[p, j] = -B[j] * k
    return e, rw, s_out, J_cal, coef_idx, J_coef, de_bf
