"""A live line frame folded into the running normal equations in one compiled call.

``service.incremental.IncrementalLine`` folds a frame through about a dozen kernel calls (``outliers``,
``exposure``, ``fold``, ``line``, ``normal``) and the Python between them. Back to back that is ~0.2 ms;
in the live service, where the worker sleeps ~20 ms between frames at real time, every fold finds the
caches cold and each layer costs 3-10x as much (a 1-us numba call ~60 us, a 1-us numpy add ~40 us: the
host runs other work on the core meanwhile; ``benchmarks/live_fold.py --gap-ms 20``). This kernel is that
chain in one call: the same kernels, called in the same order on the same arrays, so its sums equal the
chain's (tests/test_frame_fold.py, to 1e-10), which stays the reference and the path for what this one
leaves to it (``NEEDS_CHAIN``). Continuing the reference past its ends stays in Python (``PAST_END``).

Its cost is compile time: a kernel that calls other kernels compiles them again into itself (~15-20 s of
CPU on a fresh cache, once per machine: ``cache=True``; ``prepare``). numba's cache checks only this file: after an edit
of a kernel it calls, clear ``__pycache__`` (or touch this file) before timing.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from eyesync.factors.kernels.exposure import dh_jacobian_batch, smooth_fit
from eyesync.factors.kernels.fold import (curve_foot, exposure_windows, frame_cameras, frame_points,
                                          pixels_per_metre, undistort_jacobian)
from eyesync.factors.kernels.line import line_eval
from eyesync.factors.kernels.normal import accumulate, symmetrize_lower
from eyesync.factors.kernels.outliers import image_outliers

FOLDED = 0  # the frames' blocks were added (those kept: ``kept``)
OUTSIDE_JOINTS = 1  # an exposure time lies outside the joint states: nothing added
NEEDS_CHAIN = 2  # nothing added: too few joint states for the exposure fit; the chain of kernels must fold these
NEEDS_FEET = 3  # nothing added: ``s_guess`` is not one per point (the last frame had another count) and the
# reference is too long to scan; call again with the search start of the points ``p2`` returned
# (``ReferenceCurve.nearest_vertex_s``, a KD-tree query)
PAST_END = 4  # nothing added: ``min_continue`` points or more lie past an end of the reference (``p2`` returned):
# continue it (``IncrementalLine._continue_reference``) and call again, with ``min_continue`` above the count
_MAX_SCAN_VERTICES = 8000  # 4 m of reference: a scan of 30 points ~0.2 ms, about a KD-tree's build and query

_DEGREE = 3  # the exposure fit's polynomial (factors.exposure.smooth_joints' default)


@njit(cache=True)
def fit_half_window(stamps, half_span, min_half_window):
    """``factors.exposure.fit_half_window``: samples each side of an exposure at the median step of (at most
    64 steps in the middle of) ``stamps`` (K,) s."""
    K = stamps.shape[0]
    if K < 3:
        return min_half_window
    m = min(K - 1, 64)
    a = (K - 1 - m) // 2
    steps = np.sort(stamps[a + 1:a + m + 1] - stamps[a:a + m])
    step = 0.5 * (steps[(m - 1) // 2] + steps[m // 2])
    if step <= 0.0:
        return min_half_window
    return max(min_half_window, int(np.round(half_span / step)))


@njit(cache=True)
def nearest_vertex_s(p2, xy, s_vert):
    """``ReferenceCurve.nearest_vertex_s`` by a scan: arc lengths (N,) of the vertices (V, 2) nearest to points
    (N, 2), the last but one for the last (its segment); a tie goes to the first vertex."""
    N, V = p2.shape[0], xy.shape[0]
    out = np.empty(N)
    for k in range(N):
        best, i_best = np.inf, 0
        for i in range(V):
            dx, dy = xy[i, 0] - p2[k, 0], xy[i, 1] - p2[k, 1]
            d = dx * dx + dy * dy
            if d < best:
                best, i_best = d, i
        out[k] = s_vert[min(i_best, V - 2)]
    return out


@njit(cache=True)
def fold_frames(pix, counts, t, js, jq, half_span, min_half_window, outlier_px,
                dh, modified, T_last, joint_cols, param_cols,
                theta, skew, refine_theta, X, dz, da, coefs,
                normal, offset, E,
                xy, s_vert, seg_t, knot_spacing, n_coef, bs, bsd, s_guess, end_margin, min_continue, min_points,
                pixel_sigma, robust, robust_k, joint_sigma,
                H, eta, n_cal):
    """Fold M line images into the running sums ``H`` (n, n), ``eta`` (n,) over ``[calibration (n_cal), curve]``.

    Inputs, grouped as ``IncrementalLine._fold`` has them:

    - the images: ``pix`` (P0, 2) px, all images' points in order, ``counts`` (M,) per image, ``t`` (M,) s their
      exposure times on the joint clock (stamp + dt); the joint states ``js`` (K,) s, ``jq`` (K, n) rad around
      them, the exposure fit's span ``half_span`` s (at least ``min_half_window`` samples) and the gross-outlier
      gate ``outlier_px``;
    - the robot: DH table ``dh`` (n, 4) with the anchor's corrections added, ``modified``, ``T_last`` (4, 4),
      the Jacobian's joint columns ``joint_cols`` (n,) and correction columns ``param_cols`` (m,);
    - the linearization point: intrinsics ``theta`` and ``skew`` (``refine_theta``: the rays' columns too),
      ``X`` (4, 4) T_flange_camera, ``dz``, ``da`` rad, the curve coefficients ``coefs`` (K,);
    - the plane (``normal`` (3,), ``offset`` m, in-plane axes ``E`` (3, 2)) and the reference curve (vertices
      ``xy`` (V, 2) at arc lengths ``s_vert``, segment tangents ``seg_t``, its spline's ``knot_spacing`` m,
      ``n_coef`` and basis ``bs``, ``bsd``), the feet's search start ``s_guess`` (P,) (the last frame's; of
      another length: none), the margin ``end_margin`` m at its ends, ``min_continue`` points past an end that
      ask for a continuation, ``min_points`` an image needs inside;
    - the noise model: ``pixel_sigma`` px, robust kind code and ``robust_k``, ``joint_sigma`` rad.

    Returns ``(status, s, kept, band, p2)``: ``FOLDED`` or one of the other statuses above; the feet's arc
    lengths (P,) of the points past the outlier gate (the next frame's ``s_guess``); ``kept`` (M,) the images
    added; ``band``, the half-bandwidth of the coefficients they couple (``incremental._frame_band``); the
    points (P, 2) m in the plane.
    """
    M = counts.shape[0]
    no_kept = np.zeros(M, dtype=np.bool_)
    none = np.zeros((0, 2))
    # The points, as ``service.line_problem._line_points_compiled``
    half_window = fit_half_window(js, half_span, min_half_window)
    n_fit = 2 * half_window
    if js.shape[0] < n_fit:
        return NEEDS_CHAIN, np.zeros(0), no_kept, 0, none
    starts0 = np.zeros(M, dtype=np.int64)
    for m in range(1, M):
        starts0[m] = starts0[m - 1] + counts[m - 1]
    bad = image_outliers(pix[:, 0].copy(), pix[:, 1].copy(), starts0, counts, outlier_px, 3, 6, 2.0)
    inside_joints, first = exposure_windows(js, t, half_window, n_fit)
    if not inside_joints:
        return OUTSIDE_JOINTS, np.zeros(0), no_kept, 0, none
    q, qdot, _, w = smooth_fit(js, jq, t, first, n_fit, _DEGREE, half_window)
    T, J = dh_jacobian_batch(dh, q, modified, T_last)
    image, rays, p, R, cc, depth, V, J_c, J_q, w2 = frame_points(pix, counts, bad, theta, skew, T, J, qdot, w,
                                                                 joint_cols, param_cols, X, normal, offset)
    P = image.shape[0]
    p2 = np.empty((P, 2))  # ``PlaneFrame.to_2d``
    for k in range(P):
        for j in range(2):
            acc = 0.0
            for i in range(3):
                acc += (p[k, i] - normal[i] * offset) * E[i, j]
            p2[k, j] = acc
    if s_guess.shape[0] != P:  # no search start (the last frame had another count): the nearest vertices
        if s_vert.shape[0] > _MAX_SCAN_VERTICES:
            return NEEDS_FEET, np.zeros(0), no_kept, 0, p2
        s_guess = nearest_vertex_s(p2, xy, s_vert)
    # Their feet on the reference (``IncrementalLine._continue_reference`` when nothing lies past an end)
    s, _, _, nrm = curve_foot(p2, xy, s_vert, seg_t, s_guess)
    L = s_vert[s_vert.shape[0] - 1]
    past_end, past_start = 0, 0
    for k in range(P):
        if s[k] >= L - end_margin:
            past_end += 1
        if s[k] <= end_margin:
            past_start += 1
    if past_end >= min_continue or past_start >= min_continue:
        return PAST_END, np.zeros(0), no_kept, 0, p2
    # The images (``line_images_from``), those with enough points inside the reference
    k_px = pixels_per_metre(theta[0], R, cc, depth, nrm, normal, offset, E)
    inside = np.empty(P, dtype=np.bool_)
    n_inside = np.zeros(M, dtype=np.int64)
    for k in range(P):
        inside[k] = s[k] >= end_margin and s[k] <= L - end_margin
        if inside[k]:
            n_inside[image[k]] += 1
    kept = np.empty(M, dtype=np.bool_)
    new_index = np.empty(M, dtype=np.int64)
    Mk = 0
    for m in range(M):
        kept[m] = n_inside[m] >= min_points
        new_index[m] = Mk
        Mk += kept[m]
    if Mk == 0:
        return FOLDED, s, kept, 0, p2
    Pk = 0
    for k in range(P):
        Pk += inside[k] and kept[image[k]]
    n_th = theta.shape[0] if refine_theta else 0
    drays_all = undistort_jacobian(theta, skew, rays) if refine_theta else np.zeros((P, 2, 0))
    image_k = np.empty(Pk, dtype=np.int64)
    rays_k = np.empty((Pk, 3))
    k_px_k = np.empty(Pk)
    height_k = np.empty(Pk)
    s_k = np.empty(Pk)
    drays = np.empty((Pk, 2, n_th))
    lo = np.full(M, n_coef)
    hi = np.full(M, -1)
    j = 0
    for k in range(P):
        if not (inside[k] and kept[image[k]]):
            continue
        image_k[j] = new_index[image[k]]
        for i in range(3):
            rays_k[j, i] = rays[k, i]
        k_px_k[j] = k_px[k]
        height_k[j] = cc[k, 0] * normal[0] + cc[k, 1] * normal[1] + cc[k, 2] * normal[2] - offset
        s_k[j] = s[k]
        drays[j] = drays_all[k]
        c0 = min(max(int(np.floor(s[k] / knot_spacing)), 0), n_coef - 4)
        lo[image[k]] = min(lo[image[k]], c0)
        hi[image[k]] = max(hi[image[k]], c0)
        j += 1
    band = 0
    for m in range(M):  # each image's joint noise couples all its points' coefficients (one knot of margin)
        if kept[m]:
            band = max(band, hi[m] - lo[m] + 4)
    T_k = np.empty((Mk, 4, 4))
    V_k = np.empty((Mk, 6))
    J_c_k = np.empty((Mk, 6, J_c.shape[2]))
    J_q_k = np.empty((Mk, 6, J_q.shape[2]))
    w2_k = np.empty(Mk)
    for m in range(M):
        if kept[m]:
            a = new_index[m]
            T_k[a] = T[m]
            V_k[a] = V[m]
            J_c_k[a] = J_c[m]
            J_q_k[a] = J_q[m]
            w2_k[a] = w2[m]
    # The normal equations at the linearization point (``LineSystem._evaluate_frames``)
    T_cam, ad_inv_xr, ad_rz, starts = frame_cameras(X, da, T_k, image_k)
    e, rw, _, J_cal, idx, J_coef, de_bf = line_eval(
        T_cam, image_k, rays_k, k_px_k, height_k, normal, offset, E, 1.0 + dz, xy, s_vert, seg_t, knot_spacing,
        n_coef, bs, bsd, coefs, s_k, pixel_sigma, robust, robust_k, True, ad_inv_xr, ad_rz, V_k, J_c_k, drays, n_th)
    if refine_theta:
        C = J_cal.shape[1]
        for k in range(Pk):
            J_cal[k, C - n_th] += e[k] / theta[0]  # d rho / d fx
    lam = np.empty(Pk)
    for k in range(Pk):
        lam[k] = rw[k] / pixel_sigma**2
    H_cal = H[:n_cal, :n_cal]
    accumulate(lam, e, starts, J_cal, idx, J_coef, de_bf, J_q_k, w2_k, joint_sigma, True, H_cal,
               H[:n_cal, n_cal:], H[n_cal:, n_cal:], eta[:n_cal], eta[n_cal:])
    symmetrize_lower(H_cal)
    return FOLDED, s, kept, band, p2


def _example_arguments() -> tuple:
    """Arguments of ``fold_frames``' one signature (the types ``IncrementalLine._fold_in_one_call`` passes)."""
    f, i, b = 0.0, 0, False
    v, m, iv = np.zeros(1), np.zeros((1, 1)), np.zeros(1, dtype=np.int64)
    return (m, iv, v, v, m, f, i, f,  # the images and joint states
            m, b, m, iv, iv,  # the robot
            v, f, b, m, f, f, v,  # the linearization point
            v, f, m,  # the plane
            m, v, m, f, i, m, m, v, f, i, i,  # the curve
            f, i, f, f,  # the noise model
            m, v, i)  # the sums


def prepare() -> float:
    """Compile ``fold_frames`` for the live fold's signature, or load it from numba's disk cache; returns the
    seconds it took (a fresh cache: ~15-20 s of CPU, once per machine).

    A long-running process calls this off its worker thread (the service's kernel thread): until it returns,
    ``ready()`` is False and the folds take the chain of kernels, so the first fold never waits for a compile.
    """
    import time

    t0 = time.perf_counter()
    fold_frames.compile(_signature())
    return time.perf_counter() - t0


def ready() -> bool:
    """Whether ``fold_frames`` is compiled (or loaded) in this process for the live fold's signature (asked
    at every fold: once true, remembered, not looked up again)."""
    if not _READY:
        _READY.append(_signature() in fold_frames.overloads)
        if not _READY[0]:
            _READY.clear()
    return bool(_READY)


_READY: list = []


_SIGNATURE: list = []


def _signature() -> tuple:
    if not _SIGNATURE:
        from numba import typeof

        _SIGNATURE.append(tuple(typeof(a) for a in _example_arguments()))
    return _SIGNATURE[0]
