"""The followed line as a planar curve: a fixed reference plus a spline of normal offsets.

A line pixel constrains only where the line is across itself (the aperture
problem: the sender does not match pixels to physical points). So the physical
line is modelled as

    r(s) + n(s) w(s),   s arc length along a fixed reference polyline r,

``n`` the reference's in-plane normal and ``w`` a uniform cubic B-spline of
offsets whose coefficients are the graph's line variables. A reconstructed
point ``p`` constrains ``w`` at its foot point ``s(p)`` on the reference: the
residual is ``(p - r(s)) . n(s) - w(s)``, the signed distance to the curve,
whatever ``p``'s position along it. Each image touches only the few
coefficients under its points (a chain, friendly to iSAM2), not thousands of
point landmarks.

Coordinates are 2-D in the line plane: ``p2 = E^T (p - origin)``, ``E`` (3, 2)
an orthonormal basis of the plane.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from eyesync.factors.errors import EyesyncError

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

# scipy.interpolate and scipy.spatial are imported where used: together ~0.8 s of import that a
# board-only solve, which imports this module through the graph builder, never needs.


@dataclass(frozen=True)
class PlaneFrame:
    """A plane ``normal . p = offset`` with origin ``normal * offset`` and in-plane basis ``E`` (3, 2)."""

    normal: np.ndarray
    offset: float
    E: np.ndarray

    @classmethod
    def from_plane(cls, normal: np.ndarray, offset: float) -> "PlaneFrame":
        n = np.asarray(normal, dtype=float)
        n = n / np.linalg.norm(n)
        a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = a - n * (a @ n)
        e1 /= np.linalg.norm(e1)
        return cls(n, float(offset), np.column_stack([e1, np.cross(n, e1)]))

    def to_2d(self, p: np.ndarray) -> np.ndarray:
        """In-plane coordinates (N, 2) of points (N, 3) (the normal component is dropped)."""
        return (p - self.normal * self.offset) @ self.E


# Uniform cubic B-spline weights of the 4 coefficients over a knot span, as polynomials in x (rows: powers 0..3):
# B0 = (1 - x)^3 / 6, B1 = (3x^3 - 6x^2 + 4) / 6, B2 = (-3x^3 + 3x^2 + 3x + 1) / 6, B3 = x^3 / 6; and d/dx.
_BSPLINE = np.array([[1.0, 4.0, 1.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [3.0, -6.0, 3.0, 0.0], [-1.0, 3.0, -3.0, 1.0]]) / 6.0
_BSPLINE_D = np.array([[-3.0, 0.0, 3.0, 0.0], [6.0, -12.0, 6.0, 0.0], [-3.0, 9.0, -9.0, 3.0]]) / 6.0


@dataclass(frozen=True)
class ReferenceCurve:
    """A dense reference polyline in the plane: vertices ``xy`` (M, 2) at arc lengths ``s`` (M,)."""

    xy: np.ndarray
    s: np.ndarray
    tangent: np.ndarray  # (M, 2) unit
    normal: np.ndarray  # (M, 2) unit, tangent rotated +90 deg
    knot_spacing: float
    n_coefficients: int
    _tree: cKDTree | None  # of the vertices, built at the first search that needs it (``tree``)
    seg_tangent: np.ndarray  # (M - 1, 2) unit tangent of each segment

    @classmethod
    def from_polyline(cls, xy: np.ndarray, knot_spacing: float = 0.02, step: float = 5e-4,
                      n_coefficients: int | None = None) -> "ReferenceCurve":
        """Resample a polyline (K, 2) every ``step`` m and set up a spline of ``knot_spacing`` m.

        ``n_coefficients`` keeps a given spline size (a rebuilt reference keeps its variables' shape).
        """
        xy = np.asarray(xy, dtype=float)
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        xy = xy[keep]
        s_in = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        if len(xy) < 2 or s_in[-1] < 4 * step:
            raise EyesyncError("the line reference is too short to fit a curve")
        s = np.arange(0.0, s_in[-1], step)
        dense = np.column_stack([np.interp(s, s_in, xy[:, 0]), np.interp(s, s_in, xy[:, 1])])
        t = np.gradient(dense, axis=0)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        n = np.column_stack([-t[:, 1], t[:, 0]])
        # Cubic B-spline over [0, L]: coefficients at knots -1 .. L/spacing + 1.
        n_coef = n_coefficients or int(np.ceil(s[-1] / knot_spacing)) + 3
        seg = np.diff(dense, axis=0)
        seg_t = seg / np.linalg.norm(seg, axis=1, keepdims=True)
        return cls(dense, s, t, n, knot_spacing, n_coef, None, seg_t)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:  # lazily: a curve continued live is searched from known arc lengths only
            from scipy.spatial import cKDTree

            object.__setattr__(self, "_tree", cKDTree(self.xy))
        return self._tree

    def continued(self, at_end: bool, length: float, lateral=None, *,
                  compiled: bool = True) -> tuple["ReferenceCurve", int]:
        """The reference continued past one end, at least ``length`` m further. Returns ``(curve, shift)``.

        The continuation leaves the end along its tangent ``T`` (outward) and bends by ``lateral(t)``
        (m, along ``T`` rotated +90 deg, a function of the distance ``t`` along ``T``; zero with zero slope
        at ``t = 0``, so the reference stays smooth), resampled every reference step of arc length.
        The spline keeps its knots, so the old coefficients keep their meaning: coefficient ``i`` of this
        curve is coefficient ``i + shift`` of the new one, and arc lengths move by ``shift * knot_spacing``
        (a continuation before the start is a whole number of knot spans long; ``shift`` is 0 at the end).
        ``compiled``: the new arc by ``factors.kernels.fold.continuation`` (``False``: numpy, its reference;
        ~40 small calls, 0.3 ms of a live frame that continues the reference).
        """
        step = float(self.s[1] - self.s[0])
        per_knot = int(round(self.knot_spacing / step))
        if abs(per_knot * step - self.knot_spacing) > 1e-9:
            raise EyesyncError("the knot spacing is not a whole number of reference steps")
        knots = max(int(np.ceil(length / self.knot_spacing)), 1)
        n = knots * per_knot
        i = -1 if at_end else 0
        T = self.tangent[i] * (1.0 if at_end else -1.0)
        N = np.array([-T[1], T[0]])
        # Fine samples of the arc, resampled at whole steps of its arc length (the spline's s is arc length).
        t = np.linspace(0.0, 2.0 * n * step, 16 * n + 1)
        y = np.zeros_like(t) if lateral is None else np.asarray(lateral(t), dtype=float)
        if compiled:
            from eyesync.factors.kernels.fold import continuation

            xy, tan, ok = continuation(float(self.xy[i, 0]), float(self.xy[i, 1]), float(T[0]), float(T[1]), t,
                                       np.ascontiguousarray(y), step, n)
        else:
            fine = self.xy[i] + t[:, None] * T + y[:, None] * N
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fine, axis=0), axis=1))])
            sn = step * np.arange(0, n + 1)
            ok = arc[-1] >= sn[-1]
            if ok:
                xy = np.column_stack([np.interp(sn, arc, fine[:, 0]), np.interp(sn, arc, fine[:, 1])])
                tan = np.gradient(xy, axis=0)
                tan /= np.linalg.norm(tan, axis=1, keepdims=True)
                xy, tan = xy[1:], tan[1:]
        if not ok:
            raise EyesyncError("the reference continuation bends too much")
        if at_end:
            xy, tan, shift = np.vstack([self.xy, xy]), np.vstack([self.tangent, tan]), 0
            n_coef = max(self.n_coefficients, int(np.ceil(step * (len(xy) - 1) / self.knot_spacing)) + 3)
        else:
            xy, tan, shift = np.vstack([xy[::-1], self.xy]), np.vstack([-tan[::-1], self.tangent]), knots
            n_coef = self.n_coefficients + knots
        s = step * np.arange(len(xy))
        # Segment tangents: the old ones, and those of the new vertices with the one joining them.
        if at_end:
            seg = np.diff(xy[len(self.xy) - 1:], axis=0)
            seg_t = np.vstack([self.seg_tangent, seg / np.linalg.norm(seg, axis=1, keepdims=True)])
        else:
            seg = np.diff(xy[:n + 1], axis=0)
            seg_t = np.vstack([seg / np.linalg.norm(seg, axis=1, keepdims=True), self.seg_tangent])
        nrm = np.column_stack([-tan[:, 1], tan[:, 0]])
        return ReferenceCurve(xy, s, tan, nrm, self.knot_spacing, n_coef, None, seg_t), shift

    def offset_polyline(self, coefs: np.ndarray) -> np.ndarray:
        """The modelled curve ``r(s) + n(s) w(s)`` at the reference's vertices, (M, 2)."""
        idx, B, _ = self.basis(self.s)
        return self.xy + self.normal * np.sum(B * coefs[idx], axis=1)[:, None]

    def foot(self, p2: np.ndarray, s_guess: np.ndarray | None = None, *, compiled: bool = True):
        """Foot points of in-plane points ``p2`` (N, 2) on the reference.

        Returns ``s`` (N,), ``r(s)`` (N, 2), ``t(s)`` (N, 2), ``n(s)`` (N, 2); ``s`` is
        refined from the nearest vertex by one projection onto its tangent. With
        ``s_guess`` (N,), the arc lengths of a previous call, no KD-tree query is needed.
        ``compiled``: the search from the guess by ``factors.kernels.fold.curve_foot`` (``False``: numpy,
        its reference; a live frame's ~20 small calls).
        """
        if s_guess is None:
            s_guess = self.nearest_vertex_s(p2)
        if compiled:
            from eyesync.factors.kernels import fold as kernel, writable

            return kernel.curve_foot(writable(p2), writable(self.xy), writable(self.s), writable(self.seg_tangent),
                                     writable(s_guess))
        # Segment i holds the foot: a few tangent steps from the guess (vertices evenly spaced),
        # so the result does not depend on where the guess came from.
        step, n_seg = self.s[1], len(self.s) - 1
        # (np.minimum/np.maximum, not np.clip: its Python wrapper costs ~15 us a call, per live frame.)
        i = np.minimum(np.maximum((s_guess / step).astype(int), 0), n_seg - 1)
        for _ in range(3):
            ds = np.einsum("ij,ij->i", p2 - self.xy[i], self.seg_tangent[i])
            i = np.minimum(np.maximum(((self.s[i] + ds) / step).astype(int), 0), n_seg - 1)
        t = self.seg_tangent[i]
        ds = np.einsum("ij,ij->i", p2 - self.xy[i], t)
        s = np.minimum(np.maximum(self.s[i] + ds, 0.0), self.s[-1])
        return s, self.xy[i] + t * (s - self.s[i])[:, None], t, np.column_stack([-t[:, 1], t[:, 0]])

    def nearest_vertex_s(self, p2: np.ndarray) -> np.ndarray:
        """Arc lengths (N,) of the vertices nearest to points (N, 2) (the last one's segment for the end):
        ``foot``'s search start when it has none."""
        _, i = self.tree.query(p2)
        return self.s[np.minimum(i, len(self.s) - 2)]

    def basis(self, s: np.ndarray):
        """Uniform cubic B-spline: coefficient indices (N, 4), weights (N, 4), d weights / ds (N, 4)."""
        u = s / self.knot_spacing
        k = np.minimum(np.maximum(np.floor(u).astype(int), 0), self.n_coefficients - 4)
        X = (u - k)[:, None] ** np.arange(4)  # [1, x, x^2, x^3], x in [0, 1) within the knot span
        return k[:, None] + np.arange(4), X @ _BSPLINE, X[:, :3] @ (_BSPLINE_D / self.knot_spacing)


def _filled_gaps(chain: np.ndarray, cell: float) -> np.ndarray:
    """The chain (K, 2) with points every ``cell`` m along each step longer than two cells (a gap joined).

    The spline through the chain has a knot every 10 cm: across a gap with no chain point in a knot span its
    least-squares fit is free there and swung out (the example log's test motion and following 35-40 cm
    apart: a 24 m reference, the batch's X 6 mm off at 200 of its sigmas, the live fold on it 13 sigma off).
    """
    step = np.linalg.norm(np.diff(chain, axis=0), axis=1)
    if not len(step) or step.max() <= 2 * cell:
        return chain
    out = [chain[:1]]
    for a, b, d in zip(chain[:-1], chain[1:], step):
        n = int(np.ceil(d / cell)) if d > 2 * cell else 1
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


STRAY_POINTS = 100  # a piece of the cloud with fewer points than this and under 1 % of them is a stray
STRAY_FRACTION = 0.01


def _kept_cells(centers: np.ndarray, counts: np.ndarray, link: float) -> np.ndarray:
    """(C,) bool over the cells (C, 2) m: False for the pieces of the cloud too small to be line seen, groups of
    cells within ``link`` m of each other holding fewer than ``STRAY_POINTS`` points and under
    ``STRAY_FRACTION`` of them (``counts`` per cell). Two pixels at the image's corner, ~4 cm off the line, had
    become a detour of the reference (0.61 -> 1.17 m) and moved X 11 sigma. The largest piece is always kept."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    if len(centers) < 2:
        return np.ones(len(centers), dtype=bool)
    pairs = cKDTree(centers).query_pairs(r=link, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(centers),) * 2)
    n, label = connected_components(graph, directed=False)
    if n == 1:
        return np.ones(len(centers), dtype=bool)
    size = np.bincount(label, weights=counts, minlength=n)
    keep = (size >= STRAY_POINTS) | (size >= STRAY_FRACTION * counts.sum())
    keep[np.argmax(size)] = True
    return keep[label]


def _cells(p2: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points (P, 2) m averaged on a grid of ``cell`` m: each point's cell (P,), the cells' centres (C, 2)
    and their point counts (C,)."""
    keys = np.floor(p2 / cell).astype(np.int64)
    keys -= keys.min(axis=0)
    # One int64 per cell: np.unique on rows (axis=0) sorts structured data, 25x slower.
    flat = keys[:, 0] * (int(keys[:, 1].max()) + 1) + keys[:, 1]
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    centers = np.zeros((counts.size, 2))
    np.add.at(centers, inv, p2)
    return inv, centers / counts[:, None], counts


def stray_points(p2: np.ndarray, cell: float | None = None) -> np.ndarray:
    """(P,) bool: the points (P, 2) m in pieces of the cloud too small to be line seen (``_kept_cells``), which
    the reference leaves out (``order_points_along_curve``). A line solve must leave them out too: the first
    frame or two of the following, 40 cm from the test motion, left off the reference but kept as residuals,
    pulled the example's batch of 131-132 line frames to da -0.74 rad, dz -0.23 (truth 0.01, 0.04)."""
    if len(p2) < 3:
        return np.zeros(len(p2), dtype=bool)
    cell = REFERENCE_CELL_M if cell is None else cell
    inv, centers, counts = _cells(p2, cell)
    return ~_kept_cells(centers, counts, 2 * cell)[inv]


REFERENCE_CELL_M = 0.015  # the grid the line's cloud is averaged on to chain it (``order_points_along_curve``)


def order_points_along_curve(p2: np.ndarray, cell: float = REFERENCE_CELL_M, min_count: int = 1,
                             smoothing: float = 1e-3, knot_m: float = 0.1) -> np.ndarray:
    """A polyline (K, 2) through a cloud of points on one open, smooth curve.

    Points are averaged on a grid of ``cell`` m, the cells chained by nearest
    neighbour from the end farthest along the main axis, and a smoothing spline (``smoothing`` m rms) fitted through the chain. Cells wider than the cloud (a few mm before calibration)
    keep the chain from zig-zagging across it.
    """
    if len(p2) < 3:
        raise EyesyncError("too few line points to build a reference curve")
    _, centers, counts = _cells(p2, cell)
    centers, counts = centers[counts >= min_count], counts[counts >= min_count]
    centers = centers[_kept_cells(centers, counts, 2 * cell)]
    mean = centers.mean(axis=0)
    axis = np.linalg.svd(centers - mean, full_matrices=False)[2][0]
    start = int(np.argmin((centers - mean) @ axis))
    from scipy.spatial import cKDTree

    tree = cKDTree(centers)
    visited = np.zeros(len(centers), dtype=bool)
    chain = [start]
    visited[start] = True
    while True:
        cur = centers[chain[-1]]
        k = min(len(centers), 16)
        dist, idx = tree.query(cur, k=k)
        nxt = [j for d, j in zip(np.atleast_1d(dist), np.atleast_1d(idx)) if not visited[j] and d < 10 * cell]
        if not nxt:
            # A gap: the line was seen in pieces (the test motion in one place, the following starting
            # in another). Cells the chain passed by are covered; the nearest piece left is joined on,
            # across the gap by a straight segment that no data constrains (the offsets' priors do).
            near = tree.query_ball_point(centers[chain], r=2.5 * cell)
            visited[np.concatenate([np.asarray(n, dtype=int) for n in near])] = True
            left = np.flatnonzero(~visited)
            if len(left) == 0:
                break
            j = int(left[np.argmin(np.linalg.norm(centers[left] - cur, axis=1))])
            nxt = [j]
        visited[nxt[0]] = True
        chain.append(nxt[0])
    poly = _filled_gaps(centers[chain], cell)
    if len(poly) < 4:
        raise EyesyncError("line points do not form a curve")
    # A least-squares cubic spline through the chain with knots every ``knot_m`` (10 cm: 0.0035 px left
    # in a noise-free test; 5 cm 0.011, 20 cm 0.013): smooth at every scale
    # the 2-cm offset spline cannot follow. (A moving average left 1-cm kinks, 0.1 mm of residual; a
    # smoothing spline kept cell-scale wiggles, 0.026 px and 11 us of dt in a noise-free test.)
    from scipy.interpolate import make_lsq_spline, splev, splprep

    u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(u) > 1e-9])
    poly, u = poly[keep], u[keep]
    n_int = max(1, int(round(u[-1] / knot_m)))
    inner = np.linspace(u[0], u[-1], n_int + 1)[1:-1]
    t = np.concatenate([[u[0]] * 4, inner, [u[-1]] * 4])
    try:
        sx, sy = make_lsq_spline(u, poly[:, 0], t, k=3), make_lsq_spline(u, poly[:, 1], t, k=3)
    except (ValueError, np.linalg.LinAlgError):
        tck, _ = splprep([poly[:, 0], poly[:, 1]], u=u, s=len(poly) * smoothing**2, k=3)
        sx = sy = None
    uu = np.linspace(u[0], u[-1], max(int(u[-1] / 2.5e-4), 10))
    if sx is None:
        x, y = splev(uu, tck)
        return np.column_stack([x, y])
    return np.column_stack([sx(uu), sy(uu)])


def image_outliers(points_uv: np.ndarray, image: np.ndarray, n_images: int, threshold_px: float,
                   degree: int = 3, iterations: int = 6, scale_px: float = 2.0, *, compiled: bool = True) -> np.ndarray:
    """Points far from their own image's smooth line, found without any calibration.

    A followed line is smooth across one image, so each image's ``u(v)`` is fitted
    by a cubic, robustly (iteratively reweighted with Cauchy weights of scale
    ``scale_px``), all images at once. Returns a mask (P,) of points more than
    ``threshold_px`` from their image's fit. Images with fewer than ``degree + 3``
    points are left alone.

    Parameters
    ----------
    points_uv : ndarray, shape (P, 2)
        Pixels, grouped by image.
    image : ndarray, shape (P,)
        Image index of each point, sorted.
    compiled : bool
        The per-image loop as one compiled kernel (``factors.kernels.outliers``: a live frame's 0.5 ms
        of small numpy calls in ~10 us); ``False``: the numpy reference below.
    """
    v, u = points_uv[:, 1], points_uv[:, 0]
    if compiled:
        from eyesync.factors.kernels import outliers as kernel

        starts = np.searchsorted(image, np.arange(n_images))
        counts = np.diff(np.append(starts, len(image)))
        return kernel.image_outliers(np.ascontiguousarray(u, dtype=float), np.ascontiguousarray(v, dtype=float),
                                     starts.astype(np.int64), counts.astype(np.int64), float(threshold_px),
                                     int(degree), int(iterations), float(scale_px))
    eye = 1e-9 * np.eye(degree + 1)
    if n_images == 1:  # one live frame: the same fit on plain 2-D arrays, a fraction of the calls' overhead
        A = ((v - v.mean()) / 500.0)[:, None] ** np.arange(degree + 1)
        w = np.ones(len(u))
        for _ in range(iterations):
            coef = np.linalg.solve((A * w[:, None]).T @ A + eye, A.T @ (w * u))
            r = u - A @ coef
            w_prev, w = w, 1.0 / (1.0 + (r / scale_px) ** 2)
            if np.max(np.abs(w - w_prev)) < 1e-4:
                break
        return (np.abs(r) > threshold_px) & (len(u) >= degree + 3)
    starts = np.searchsorted(image, np.arange(n_images))
    counts = np.diff(np.append(starts, len(image)))
    # Centre and scale v per image for a well-conditioned Vandermonde matrix.
    v_mean = np.add.reduceat(v, starts) / np.maximum(counts, 1)
    x = (v - v_mean[image]) / 500.0
    A = np.stack([x**k for k in range(degree + 1)], axis=1)  # (P, d+1)
    powers = np.stack([x**k for k in range(2 * degree + 1)], axis=1)  # (P, 2d+1): N_ij = sum w x^(i+j)
    ij = np.add.outer(np.arange(degree + 1), np.arange(degree + 1))
    w = np.ones(len(u))
    for _ in range(iterations):
        sums = np.add.reduceat(w[:, None] * powers, starts, axis=0)  # (M, 2d+1)
        N = sums[:, ij] + eye
        b = np.add.reduceat((w * u)[:, None] * A, starts, axis=0)
        coef = np.linalg.solve(N, b[:, :, None])[:, :, 0]
        r = u - np.einsum("pi,pi->p", A, coef[image])
        w_prev, w = w, 1.0 / (1.0 + (r / scale_px) ** 2)
        if np.max(np.abs(w - w_prev)) < 1e-4:  # converged (a clean frame: after two or three)
            break
    return (np.abs(r) > threshold_px) & (counts[image] >= degree + 3)
