"""Per-point robust kernels for factors that hold many points in one residual.

GTSAM's robust noise models act on a factor's whole residual: on a factor of a
whole image that would down-weight the image, not the one bad corner in it.
So the kernels act point by point inside the factor, and the factor's error
must still be the robust cost, as GTSAM's robust models report it: LM judges
its steps by that error.

``robust_scaling`` (the board corners and the pose pairs, in GTSAM factors):
each point's whitened residual ``r`` (d,) becomes ``r' = g r`` with
``|r'|^2 / 2 = rho(|r|)``, and its Jacobian rows the exact derivative,
``g I + h u u^T`` (``u = r / |r|``): Gauss-Newton on the robust cost itself
(Triggs et al., "Bundle adjustment: a modern synthesis", section 4.3's
square-rooted cost). Reweighted rows (``sqrt(w) r``, ``w`` held) would report
``w |r|^2 / 2``, which is not ``rho``: GTSAM's LM judged by it stopped at
points that depended on where it started (a board fit of 20 views, Huber: 1.5
sigma apart in a joint offset). ``sqrt_weights`` stays for the line points,
whose own solver (``service/line_system.py``) holds the weights fixed between
refreshes, so the cost it judges by is the quadratic it steps on.
"""

from __future__ import annotations

import numpy as np

from eyesync.factors.errors import EyesyncError

KINDS = ("none", "huber", "cauchy")


def sqrt_weights(r: np.ndarray, kind: str, k: float) -> np.ndarray:
    """Square roots of the robust weights of whitened point residual norms.

    Parameters
    ----------
    r : ndarray, shape (N,)
        Whitened residual norm of each point (in sigmas).
    kind : {"none", "huber", "cauchy"}
    k : float
        Threshold in sigmas (Huber: quadratic inside ``k``; Cauchy: scale ``k``).

    Returns
    -------
    ndarray, shape (N,)
        Multiply each point's residual rows and Jacobian rows by this.
    """
    if kind == "none":
        return np.ones_like(r)
    if kind == "huber":
        w = np.where(r <= k, 1.0, k / np.maximum(r, 1e-300))
    elif kind == "cauchy":
        w = 1.0 / (1.0 + (r / k) ** 2)
    else:
        raise EyesyncError(f"robust kind must be one of {KINDS}, got {kind!r}")
    return np.sqrt(w)


def robust_scaling(r: np.ndarray, kind: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """The square-rooted robust cost of each point: ``r' = g r``, ``d r' / d r = g I + h u u^T``.

    Parameters
    ----------
    r : ndarray, shape (N,)
        Whitened residual norm of each point (in sigmas).
    kind, k
        As ``sqrt_weights``: Huber ``rho = s^2 / 2`` inside ``k``, ``k s - k^2 / 2`` beyond; Cauchy
        ``rho = k^2 / 2 log(1 + s^2 / k^2)``.

    Returns
    -------
    g, h : ndarray, shape (N,)
        ``g = phi(s) / s`` and ``h = phi'(s) - g`` with ``phi = sqrt(2 rho)``; 1 and 0 where ``rho`` is
        quadratic (and at ``s = 0``).
    """
    s = np.asarray(r, dtype=float)
    g, h = np.ones_like(s), np.zeros_like(s)
    if kind == "none":
        return g, h
    if kind == "huber":
        out = s > k
        so = s[out]
        phi = np.sqrt(2.0 * k * so - k * k)
        g[out] = phi / so
        h[out] = k / phi - g[out]
    elif kind == "cauchy":
        out = s > 1e-8  # phi(s) = s (1 - s^2 / (4 k^2) + ...): g = 1, h = 0 to 1e-16 below
        so = s[out]
        q = so / k
        phi = k * np.sqrt(np.log1p(q * q))
        g[out] = phi / so
        h[out] = so / ((1.0 + q * q) * phi) - g[out]
    else:
        raise EyesyncError(f"robust kind must be one of {KINDS}, got {kind!r}")
    return g, h


def scale_jacobians(J: np.ndarray, r: np.ndarray, g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Each point's Jacobian rows through ``robust_scaling``: ``(g I + h u u^T) J``, ``u = r / |r|``.

    ``J`` (N, d, m), ``r`` (N, d) the residuals (any common scale), ``g`` and ``h`` (N,)."""
    out = J * g[:, None, None]
    hit = np.flatnonzero(h)
    if len(hit):  # the points beyond the kernel's quadratic part
        u = r[hit] / np.linalg.norm(r[hit], axis=1)[:, None]
        out[hit] += h[hit, None, None] * u[:, :, None] * np.einsum("ni,nij->nj", u, J[hit])[:, None, :]
    return out
