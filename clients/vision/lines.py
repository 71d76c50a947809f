"""Line detection on images: the sub-pixel centre of a dark line on a light background, row by row.

Pixels in the contract's convention (u right, v down, (0, 0) the centre of the
top-left pixel): the output is a ``camera/line`` payload's ``points`` as it stands.
:func:`line_message` makes that payload from an image without the board (``eyesync detect --lines``,
a bag's line images in ``service/rosbag_input.py``).
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

from eyesync.clients.vision.targets import to_gray


def detect_line(image: np.ndarray, rows: np.ndarray | None = None, *, min_contrast: float = 30.0,
                max_width_px: float = 40.0) -> np.ndarray:
    """Sub-pixel centre of a dark line on a light background, on each sampled image row.

    Per row: the background level is the median of every 8th pixel of the row (the
    line covers a small part of it), the darkness ``d = background - I``; the line is the run of
    pixels with ``d`` above half its peak around the darkest pixel, and its centre
    the ``d``-weighted centroid over that run and one pixel either side. Where the
    pixels are area averages (an anti-aliased image, or a real camera), the edge
    pixels weigh by how much of them the line covers, so the centroid is the
    centre of the line's cross-section along the row. A row is skipped when its
    peak darkness is below ``min_contrast`` grey levels, when the run is wider than
    ``max_width_px`` (a larger dark object, not the line) or when it touches the
    image border (the line is cut there).

    Parameters
    ----------
    image : ndarray, shape (H, W), uint8
        Grayscale image.
    rows : ndarray of int, shape (R,), optional
        Rows to sample; every row by default.
    min_contrast : float
        Smallest peak darkness of a line (grey levels).
    max_width_px : float
        Widest run accepted as the line (px).

    Returns
    -------
    pixels_uv : ndarray, shape (M, 2)
        ``(u, v)`` of the line centre, ``v`` the row, ``M <= R``, in the order of ``rows``.
    """
    gray = to_gray(image)
    h, w = gray.shape
    rows = np.arange(h) if rows is None else np.asarray(rows, dtype=int).ravel()
    rows = rows[(rows >= 0) & (rows < h)]
    if rows.size == 0:
        return np.zeros((0, 2))
    P = gray[rows].astype(np.float32)
    # Background: the median of every 8th column (a line up to max_width_px wide covers few of them),
    # by partition (np.median costs 5x more, and the whole budget is a millisecond).
    sample = P[:, ::8]
    d = np.partition(sample, sample.shape[1] // 2, axis=1)[:, sample.shape[1] // 2, None] - P
    r = np.arange(len(rows))
    peak_at = np.argmax(d, axis=1)
    peak = d[r, peak_at]
    # Only a band around the peak is looked at: a run reaching the band's ends is too wide anyway.
    half = int(np.ceil(max_width_px))
    offsets = np.arange(-half - 1, half + 2)
    cols = peak_at[:, None] + offsets
    in_image = (cols >= 0) & (cols < w)
    # The band as a gather of contiguous windows of the row padded with -inf (3x faster than 2-D fancy indexing).
    padded = np.full((len(rows), w + 2 * (half + 1)), -np.inf, dtype=np.float32)
    padded[:, half + 1:half + 1 + w] = d
    band = np.lib.stride_tricks.sliding_window_view(padded, len(offsets), axis=1)[r, peak_at]
    outside = band <= 0.5 * peak[:, None]
    centre = half + 1  # the peak's index in the band
    k = np.arange(len(offsets))
    left = np.where(outside & (k < centre), k, -1).max(axis=1) + 1
    right = np.where(outside & (k > centre), k, len(k)).min(axis=1) - 1
    ok = (peak >= min_contrast) & (left > 0) & (right < len(k) - 1) & (right - left + 1 <= max_width_px)
    # The run touching the image border: the line is cut there.
    ok &= (cols[r, np.maximum(left - 1, 0)] >= 0) & (cols[r, np.minimum(right + 1, len(k) - 1)] < w)
    window = (k >= (left - 1)[:, None]) & (k <= (right + 1)[:, None])
    weight = np.where(window & in_image, np.clip(band, 0.0, None), 0.0)
    total = weight.sum(axis=1)
    ok &= total > 0.0
    u = peak_at + (weight @ offsets.astype(np.float32)) / np.where(total > 0.0, total, 1.0)
    return np.column_stack([u[ok].astype(float), rows[ok].astype(float)])


MIN_LINE_POINTS = 2
"""Fewest line points of a ``camera/line`` message from a line image (the contract's least)."""


def line_image_rows(height: int, n_rows: int) -> np.ndarray:
    """Rows (int, shape (n_rows,)) the line detector samples in an image ``height`` px high:
    ``round(20 + k (H - 40) / (n_rows - 1))``, ``k = 0 .. n_rows - 1`` (20 px clear of the top and bottom), as
    the simulated cell's vision node."""
    if n_rows == 1:
        return np.array([round(0.5 * (height - 1))])
    return np.round(20.0 + np.arange(n_rows) * (height - 40.0) / (n_rows - 1)).astype(int)


LINE_TOLERANCE_PX = 4.0
"""How far a row's line point may lie from the image's line (:func:`one_line`), px."""


def one_line(points_uv: np.ndarray, tolerance_px: float = LINE_TOLERANCE_PX) -> np.ndarray:
    """The points (M, 2) of ``points_uv`` (N, 2) px that lie on one line ``u(v)``: the others are not the line.

    The row-wise detector takes each row's darkest run; where something else dark is in the image
    (a calibration board beside the cable), some rows find that instead. The line is the parabola
    ``u(v)`` through three of the points that most points lie within ``tolerance_px`` of (every triple,
    or 5000 of them drawn with a fixed seed when there are more: a RANSAC without chance for 30 rows), then
    the least-squares parabola through those; the points within ``tolerance_px`` of it are kept, in their
    order. A parabola, not a straight line: a cable curved over the image left a straight line's band at
    its ends (4 of 30 rows of a gentle curve, tests/test_line_detector.py).
    """
    uv = np.asarray(points_uv, dtype=float).reshape(-1, 2)
    if len(uv) < 4:
        return uv
    v, u = uv[:, 1], uv[:, 0]
    i, j, k = _triples(len(uv))
    vi, vj, vk, ui, uj, uk = v[i], v[j], v[k], u[i], u[j], u[k]
    with np.errstate(divide="ignore", invalid="ignore"):  # one point per row: a triple shares no v
        # The parabola c0 + c1 v + c2 v^2 through each triple (Lagrange's form, expanded): (triples,) each
        wi, wj, wk = ui / ((vi - vj) * (vi - vk)), uj / ((vj - vi) * (vj - vk)), uk / ((vk - vi) * (vk - vj))
        c2 = wi + wj + wk
        c1 = -(wi * (vj + vk) + wj * (vi + vk) + wk * (vi + vj))
        c0 = wi * vj * vk + wj * vi * vk + wk * vi * vj
    at = c0[:, None] + v * (c1[:, None] + v * c2[:, None])  # (triples, N)
    near = np.abs(at - u) <= tolerance_px
    best = near[np.argmax(near.sum(axis=1))]
    c = np.polyfit(v[best], u[best], 2 if best.sum() >= 4 else 1)
    return uv[np.abs(np.polyval(c, v) - u) <= tolerance_px]


_MAX_TRIPLES = 5000  # one_line's parabolas tried at most (30 rows: 4060, all of them)


@functools.lru_cache(maxsize=8)
def _triples(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index triples ``i < j < k`` of ``n`` points: all of them, or ``_MAX_TRIPLES`` drawn with a fixed seed."""
    i, j, k = np.array(list(itertools.combinations(range(n), 3)), dtype=np.intp).reshape(-1, 3).T
    if len(i) > _MAX_TRIPLES:
        pick = np.sort(np.random.default_rng(0).choice(len(i), _MAX_TRIPLES, replace=False))
        i, j, k = i[pick], j[pick], k[pick]
    return i, j, k


LINE_ROWS = 30
"""Rows of a line image the detector samples by default (:func:`line_image_rows`)."""


def line_message(image: np.ndarray, stamp: float, seq: int, n_rows: int = LINE_ROWS) -> dict | None:
    """The ``camera/line`` payload of a line image (an image without the board), or None when fewer than
    ``MIN_LINE_POINTS`` rows found the line (neither board nor line: the caller counts it ``no_board``)."""
    points = one_line(detect_line(image, line_image_rows(image.shape[0], n_rows)))
    if len(points) < MIN_LINE_POINTS:
        return None
    return {"stamp": float(stamp), "seq": int(seq), "points": points.tolist()}


def may_hold_board(image: np.ndarray, spec) -> bool:
    """Whether ``image`` may hold the chessboard of ``spec`` (``clients.vision.targets.TargetSpec``): OpenCV's
    quick test (``CALIB_CB_FAST_CHECK``'s, ~2 ms); True for other targets (no such test).

    Where line images are expected, it keeps the full search (~0.15 s on an image without a board:
    ``findChessboardCornersSB``, then the classic search and the partial-board test) to the images
    that may hold the board.
    """
    if spec.type != "chessboard":
        return True
    import cv2

    return bool(cv2.checkChessboard(to_gray(image), tuple(spec.grid_size)))
