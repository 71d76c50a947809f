"""The corners of one board image projected, with their robust weights and Jacobians, compiled.

The reference is ``factors.board_factor.board_residual`` (with ``factors.camera.project``): points
``p_target`` (N, 3) seen through ``T_camera_target`` = ``(R, t)``, projected with intrinsics ``theta``
``[fx, fy, cx, cy, k1, k2, p1, p2(, k3)]`` and skew, against the detections ``uv`` (N, 2) px.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from eyesync.factors.kernels.dh import dh_fk_jacobian
from eyesync.factors.kernels.exposure import smooth_fit
from eyesync.factors.kernels.line import robust_gh
from eyesync.factors.kernels.small import adjoint, matmul, matvec


@njit(cache=True)
def board_points(R, t, p_target, uv, theta, skew, pixel_sigma, robust, robust_k, jacobians):
    """Residuals ``e`` (2N,) (``u0, v0, u1, ...``, weighted) and, with ``jacobians``, ``d e / d xi`` of
    ``T_camera_target`` (2N, 6) (right perturbation ``[w, v]``) and ``d e / d theta`` (2N, len(theta)).

    A point behind the camera (z <= 1e-6) gets no weight, as in the reference.
    """
    N = p_target.shape[0]
    m = theta.shape[0]
    fx, fy, cx, cy = theta[0], theta[1], theta[2], theta[3]
    k1, k2, p1, p2 = theta[4], theta[5], theta[6], theta[7]
    k3 = theta[8] if m > 8 else 0.0
    e = np.empty(2 * N)
    J = np.zeros((2 * N, 6) if jacobians else (0, 6))
    Jt = np.zeros((2 * N, m) if jacobians else (0, m))
    pc = np.empty(3)
    for n in range(N):
        for i in range(3):
            pc[i] = R[i, 0] * p_target[n, 0] + R[i, 1] * p_target[n, 1] + R[i, 2] * p_target[n, 2] + t[i]
        front = pc[2] > 1e-6
        X, Y, Z = (pc[0], pc[1], pc[2]) if front else (0.0, 0.0, 1.0)
        iz = 1.0 / Z
        x, y = X * iz, Y * iz
        r2 = x * x + y * y
        g = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xy = x * y
        xd = g * x + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
        yd = g * y + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
        eu = fx * xd + skew * yd + cx - uv[n, 0]
        ev = fy * yd + cy - uv[n, 1]
        # through the robust kernel (factors.robust.robust_scaling): rows g I + h u u^T, u = (eu, ev) / |.|
        w, h, ou, ov = 0.0, 0.0, 0.0, 0.0
        if front:
            nrm = np.sqrt(eu * eu + ev * ev)
            w, h = robust_gh(nrm / pixel_sigma, robust, robust_k)
            if h != 0.0:
                ou, ov = eu / nrm, ev / nrm
        e[2 * n] = eu * w
        e[2 * n + 1] = ev * w
        if not jacobians:
            continue
        dg = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
        dxd_dx = g + 2.0 * x * x * dg + 2.0 * p1 * y + 6.0 * p2 * x
        dxd_dy = 2.0 * x * y * dg + 2.0 * p1 * x + 2.0 * p2 * y
        dyd_dx = dxd_dy
        dyd_dy = g + 2.0 * y * y * dg + 6.0 * p1 * y + 2.0 * p2 * x
        du_dx = fx * dxd_dx + skew * dyd_dx
        du_dy = fx * dxd_dy + skew * dyd_dy
        dv_dx = fy * dyd_dx
        dv_dy = fy * dyd_dy
        # d uv / d p_camera (2, 3), then d p_camera / d xi = [-R [p]x, R]
        a0, a1, a2 = du_dx * iz, du_dy * iz, -(du_dx * x + du_dy * y) * iz
        b0, b1, b2 = dv_dx * iz, dv_dy * iz, -(dv_dx * x + dv_dy * y) * iz
        px, py, pz = p_target[n, 0], p_target[n, 1], p_target[n, 2]
        for j in range(3):
            # column j of -R [p]x, [p]x's columns being (0, pz, -py), (-pz, 0, px), (py, -px, 0)
            if j == 0:
                c0, c1, c2 = R[0, 2] * py - R[0, 1] * pz, R[1, 2] * py - R[1, 1] * pz, R[2, 2] * py - R[2, 1] * pz
            elif j == 1:
                c0, c1, c2 = R[0, 0] * pz - R[0, 2] * px, R[1, 0] * pz - R[1, 2] * px, R[2, 0] * pz - R[2, 2] * px
            else:
                c0, c1, c2 = R[0, 1] * px - R[0, 0] * py, R[1, 1] * px - R[1, 0] * py, R[2, 1] * px - R[2, 0] * py
            J[2 * n, j], J[2 * n + 1, j] = _rows(a0 * c0 + a1 * c1 + a2 * c2, b0 * c0 + b1 * c1 + b2 * c2,
                                                 w, h, ou, ov)
            J[2 * n, 3 + j], J[2 * n + 1, 3 + j] = _rows(a0 * R[0, j] + a1 * R[1, j] + a2 * R[2, j],
                                                         b0 * R[0, j] + b1 * R[1, j] + b2 * R[2, j], w, h, ou, ov)
        Jt[2 * n, 0], Jt[2 * n + 1, 0] = _rows(xd, 0.0, w, h, ou, ov)
        Jt[2 * n, 1], Jt[2 * n + 1, 1] = _rows(0.0, yd, w, h, ou, ov)
        Jt[2 * n, 2], Jt[2 * n + 1, 2] = _rows(1.0, 0.0, w, h, ou, ov)
        Jt[2 * n, 3], Jt[2 * n + 1, 3] = _rows(0.0, 1.0, w, h, ou, ov)
        dxd = (x * r2, x * r2 * r2, 2.0 * xy, r2 + 2.0 * x * x, x * r2 * r2 * r2)
        dyd = (y * r2, y * r2 * r2, r2 + 2.0 * y * y, 2.0 * xy, y * r2 * r2 * r2)
        for j in range(m - 4):
            Jt[2 * n, 4 + j], Jt[2 * n + 1, 4 + j] = _rows(fx * dxd[j] + skew * dyd[j], fy * dyd[j], w, h, ou, ov)
    return e, J, Jt


@njit(cache=True, inline="always")
def _rows(ju, jv, g, h, ou, ov):
    """One Jacobian column of a corner's two rows through the robust kernel: ``(g I + h u u^T) [ju, jv]``."""
    d = h * (ou * ju + ov * jv)
    return g * ju + ou * d, g * jv + ov * d


@njit(cache=True)
def _adjoint_of(T):
    """``small.adjoint`` of a pose ``T`` (4, 4)."""
    return adjoint(T[:3, :3], T[:3, 3])


@njit(cache=True)
def _inverse(T):
    """Inverse (4, 4) of a rigid transform: ``[R^T, -R^T t]``."""
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            out[i, j] = T[j, i]
        out[i, 3] = -(T[0, i] * T[0, 3] + T[1, i] * T[1, 3] + T[2, i] * T[2, 3])
    return out


@njit(cache=True)
def moving_board(stamps, positions, t, half_window, degree, dh, modified, T_last, offset_cols, param_cols, X, T_bt,
                 p_target, uv, theta, skew, pixel_sigma, robust, robust_k, jacobians):
    """``factors.moving_board_factor.moving_board_residual`` of a DH robot in one call.

    The flange pose at robot time ``t`` from the local fit of the joint states (``smooth_fit``), FK and
    its DH Jacobian (``dh_fk_jacobian``, columns ``offset_cols`` the joints, ``param_cols`` the
    corrections), the corners (``board_points``) and GTSAM's chain rules. Returns ``ok`` (False: ``t``
    outside the joint states), ``e`` (2N,), the Jacobians w.r.t. X, T_base_target (2N, 6), dt (2N, 1),
    c (2N, m), theta (2N, k), q (2N, n), and ``w2``.
    """
    K = stamps.shape[0]
    n = 2 * half_window
    k = np.searchsorted(stamps, t, side="right") - 1
    nj = offset_cols.shape[0]
    m = param_cols.shape[0]
    N2 = 2 * p_target.shape[0]
    if k < 0 or t > stamps[K - 1]:
        z = np.zeros((0, 0))
        return False, np.zeros(0), z, z, z, z, z, z, 0.0
    first = min(max(k - half_window + 1, 0), K - n)
    q, qdot, _, w = smooth_fit(stamps, positions, np.array([t]), np.array([first]), n, degree, half_window)
    T_bf, J = dh_fk_jacobian(dh, q[0], modified, T_last, True)
    w2 = 0.0
    for j in range(n):
        w2 += w[0, j] * w[0, j]
    T_ct = matmul(_inverse(matmul(T_bf, X)), T_bt)
    e, J_ct, J_th = board_points(np.ascontiguousarray(T_ct[:3, :3]), np.ascontiguousarray(T_ct[:3, 3]), p_target,
                                 uv, theta, skew, pixel_sigma, robust, robust_k, jacobians)
    if not jacobians:
        z = np.zeros((0, 0))
        return True, e, z, z, z, z, z, z, w2
    # between's d/d T_base_camera is -Ad(T_ct^-1); compose's d/d X is I, d/d T_base_flange is Ad(X^-1)
    H_X = -matmul(J_ct, _adjoint_of(_inverse(T_ct)))
    H_bf = matmul(H_X, _adjoint_of(_inverse(X)))
    J_q = np.empty((6, nj))
    for r in range(6):
        for j in range(nj):
            J_q[r, j] = J[r, offset_cols[j]]
    V = matvec(J_q, qdot[0])
    H_dt = np.empty((N2, 1))
    H_c = np.zeros((N2, m))
    H_q = matmul(H_bf, J_q)
    for i in range(N2):
        acc = 0.0
        for r in range(6):
            acc += H_bf[i, r] * V[r]
            for j in range(m):
                H_c[i, j] += H_bf[i, r] * J[r, param_cols[j]]
        H_dt[i, 0] = acc
    return True, e, H_X, J_ct, H_dt, H_c, J_th, H_q, w2
