"""The live line system's step and calibration covariance by a banded "arrowhead" Cholesky, compiled.

The live system ``A = info + H`` over ``[cal (c), coefs (K)]`` has a banded coefficient block: a
frame's points touch a short run of B-spline coefficients, the smoothness prior couples three, and the
batch anchor's information (a Schur complement of the line's variables) keeps that band. Eliminating
the coefficients first,

    A = [[C, B], [B^T, W]],   W = L_W L_W^T (banded, half-bandwidth b),   Y = B L_W^-T   (c, K),
    S = C - Y Y^T = L_C L_C^T (c, c),

costs O(K b^2 + c K b + c^2 K) instead of the dense O((c + K)^3) (a line of 250 coefficients: ~1 ms of
LAPACK at every estimate), and the calibration covariance is ``S^-1``, from the (c, c) factor alone.
Jacobi-scaled like ``factors.gaussian.scaled_cholesky``, the dense reference it is tested against.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from eyesync.factors.kernels.small import cho_solve, cholesky


@njit(cache=True)
def arrow_step(info, H, eta, c, b, k):
    """``x = A^-1 eta`` (n,) and ``(A^-1)[:k, :k]`` (k, k) for ``A = info + H`` (n, n), ``k <= c``.

    Reads ``info`` whole and of ``H`` the blocks ``[:c, :c]``, ``[:c, c:]`` and ``[c:, c:]`` (its block
    below left may be stale); outside the band ``|i - j| <= b`` of the coefficient block both must be zero.
    Returns ``ok = False`` (and zeros) when ``A`` is not positive definite: the caller's dense path says why.
    """
    n = info.shape[0]
    K = n - c
    x = np.zeros(n)
    cov = np.zeros((k, k))
    d = np.empty(n)
    for i in range(n):
        d[i] = math.sqrt(max(info[i, i] + H[i, i], 1e-300))
    # L_W in band storage: Lw[i, p] = L_W[i, i - p], p = 0 .. b
    Lw = np.zeros((K, b + 1))
    for i in range(K):
        j0 = max(0, i - b)
        for j in range(j0, i + 1):
            s = (info[c + i, c + j] + H[c + i, c + j]) / (d[c + i] * d[c + j])
            for m in range(max(j0, j - b), j):
                s -= Lw[i, i - m] * Lw[j, j - m]
            if j == i:
                if not s > 0.0:
                    return False, x, cov
                Lw[i, 0] = math.sqrt(s)
            else:
                Lw[i, i - j] = s / Lw[j, 0]
    # Y = B L_W^-T: row r solves L_W y = B_s[r]^T (forward, banded)
    Y = np.zeros((c, K))
    for r in range(c):
        for i in range(K):
            s = (info[r, c + i] + H[r, c + i]) / (d[r] * d[c + i])
            for m in range(max(0, i - b), i):
                s -= Lw[i, i - m] * Y[r, m]
            Y[r, i] = s / Lw[i, 0]
    # S = C_s - Y Y^T (the calibration's information, coefficients eliminated), then its Cholesky L_C
    S = np.empty((c, c))
    for r in range(c):
        for q in range(r + 1):
            s = (info[r, q] + H[r, q]) / (d[r] * d[q])
            for i in range(K):
                s -= Y[r, i] * Y[q, i]
            S[r, q] = S[q, r] = s
    try:
        Lc = cholesky(S)  # NaN on the diagonal where S is not positive definite
    except Exception:  # noqa: BLE001 - a zero pivot (numba raises ZeroDivisionError): singular
        return False, x, cov
    for r in range(c):
        if not Lc[r, r] > 0.0:
            return False, x, cov
    # z_w = L_W^-1 g_w (g = eta scaled); x_c = S^-1 (g_c - Y z_w); x_w = L_W^-T (z_w - Y^T x_c)
    z = np.empty(K)
    for i in range(K):
        s = eta[c + i] / d[c + i]
        for m in range(max(0, i - b), i):
            s -= Lw[i, i - m] * z[m]
        z[i] = s / Lw[i, 0]
    rhs = np.empty((c, 1))
    for r in range(c):
        s = eta[r] / d[r]
        for i in range(K):
            s -= Y[r, i] * z[i]
        rhs[r, 0] = s
    x_c = cho_solve(Lc, rhs)
    for r in range(c):
        x[r] = x_c[r, 0]
    for i in range(K - 1, -1, -1):
        s = z[i]
        for r in range(c):
            s -= Y[r, i] * x[r]
        for m in range(i + 1, min(K, i + b + 1)):
            s -= Lw[m, m - i] * x[c + m]
        x[c + i] = s / Lw[i, 0]
    for i in range(n):
        x[i] /= d[i]
    # The calibration's covariance (scaled) S^-1; its leading (k, k), unscaled
    S_inv = cho_solve(Lc, np.eye(c))
    for i in range(k):
        for j in range(k):
            cov[i, j] = S_inv[i, j] / (d[i] * d[j])
    return True, x, cov
