"""Gross outliers of line images: each image's robust cubic ``u(v)``, one compiled loop over the images.

The reference is ``factors.line_curve.image_outliers_numpy`` (same fit, same stopping rule: every
image is iterated until the largest weight change over all images is below ``1e-4``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def image_outliers(u, v, starts, counts, threshold_px, degree, iterations, scale_px):
    """Mask (P,) of points more than ``threshold_px`` from their image's robust cubic ``u(v)``.

    ``starts``/``counts`` (M,): each image's first point and number of points (points grouped by image).
    """
    P, M, d1 = u.shape[0], starts.shape[0], degree + 1
    x = np.empty(P)
    for m in range(M):  # v centred per image and scaled: a well-conditioned Vandermonde matrix
        a, c = starts[m], counts[m]
        mean = 0.0
        for p in range(a, a + c):
            mean += v[p]
        mean /= max(c, 1)
        for p in range(a, a + c):
            x[p] = (v[p] - mean) / 500.0
    w = np.ones(P)
    r = np.zeros(P)
    N = np.empty((d1, d1))
    b = np.empty(d1)
    pw = np.empty(2 * degree + 1)
    for _ in range(iterations):
        change = 0.0
        for m in range(M):
            a, c = starts[m], counts[m]
            N[:, :] = 0.0
            b[:] = 0.0
            for p in range(a, a + c):
                pw[0] = w[p]
                for k in range(1, 2 * degree + 1):
                    pw[k] = pw[k - 1] * x[p]
                for i in range(d1):
                    b[i] += pw[i] * u[p]
                    for j in range(d1):
                        N[i, j] += pw[i + j]
            for i in range(d1):
                N[i, i] += 1e-9
            coef = np.linalg.solve(N, b)
            for p in range(a, a + c):
                fit, xp = 0.0, 1.0
                for i in range(d1):
                    fit += coef[i] * xp
                    xp *= x[p]
                r[p] = u[p] - fit
                w_new = 1.0 / (1.0 + (r[p] / scale_px) ** 2)
                change = max(change, abs(w_new - w[p]))
                w[p] = w_new
        if change < 1e-4:  # converged (a clean frame: after two or three)
            break
    out = np.zeros(P, dtype=np.bool_)
    for m in range(M):
        if counts[m] >= degree + 3:
            for p in range(starts[m], starts[m] + counts[m]):
                out[p] = abs(r[p]) > threshold_px
    return out
