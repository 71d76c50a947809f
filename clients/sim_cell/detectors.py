"""Board-corner and line detectors: OpenCV and numpy on the pixels only, never the simulator's truth.

Both take an 8-bit grayscale image (H, W) and return pixels in the contract's
convention (u right, v down, (0, 0) the centre of the top-left pixel), so their
output is a ``camera/target`` or ``camera/line`` payload as it stands.

The board they expect (what :mod:`clients.sim_cell.scene` builds, and what a
real one would be printed as): a checkerboard of ``(cols + 1) x (rows + 1)``
squares with ``cols x rows`` inner corners, square ``(0, 0)`` (the one diagonally
outside the first inner corner) black, a white border, and a black disc in the
border diagonally beyond square ``(0, 0)`` at ``BOARD_MARKER_SQUARES``. The
board's 180-degree symmetry (every corner square is black when both square
counts are odd, as for the 9 x 7 board here) leaves ``findChessboardCorners``
free to start at either end; the disc says which end is the target's origin.
"""

from __future__ import annotations

import cv2
import numpy as np

BOARD_BORDER_SQUARES = 0.75
"""Width of the white border beyond the outer squares, in squares."""
BOARD_MARKER_SQUARES = (-1.375, -1.375)
"""Centre of the orientation disc in the target's xy, in squares (inner corner 0 at (0, 0))."""
BOARD_MARKER_RADIUS_SQUARES = 0.25
"""Radius of the orientation disc, in squares."""

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)


def board_object_points(pattern_size: tuple[int, int], square: float) -> np.ndarray:
    """Inner corners in the target frame, in the order :func:`detect_board` returns them.

    Corner ``j`` is ``(square (j % cols), square (j // cols), 0)`` (m), ``pattern_size =
    (cols, rows)``: the order of ``simdata.board.board_object_points``. Shape (cols rows, 3).
    """
    cols, rows = pattern_size
    j = np.arange(cols * rows)
    return np.column_stack([square * (j % cols), square * (j // cols), np.zeros(j.size)])


def detect_board(image: np.ndarray, pattern_size: tuple[int, int], square: float,
                 subpix_window: int | None = None, method: str = "subpix") -> tuple[np.ndarray, np.ndarray] | None:
    """Find the checkerboard's inner corners, ordered as the target frame says.

    ``findChessboardCorners`` then ``cornerSubPix`` (``method="subpix"``), or
    ``findChessboardCornersSB`` with ``CALIB_CB_ACCURACY`` (``method="sb"``: about
    twice as accurate on rendered images, and 10x slower). The order is then
    fixed by two rules that hold for any physical view of the board's face:

    1. handedness: seen from its face (the target's z pointing away from the
       camera), the board's +x and +y grid directions map to image directions
       whose 2-D cross product ``du_x dv_y - dv_x du_y`` is positive; a grid that
       comes back mirrored has its rows reversed;
    2. the orientation disc: the image is sampled at the disc's position for the
       order as found and for the order turned by 180 degrees (through the
       homography of the grid); the darker one is the disc. If the two do not
       differ by half the board's black-white contrast (the disc is out of the
       image or covered), the board is not returned: an unresolved order would
       be a gross error in every corner.

    Parameters
    ----------
    image : ndarray, shape (H, W), uint8
        Grayscale image.
    pattern_size : (int, int)
        ``(cols, rows)`` inner corners, cols along the target's x.
    square : float
        Side of a square (m).
    subpix_window : int, optional
        Half size of ``cornerSubPix``'s window (px); by default 0.35 times the
        smallest corner spacing (the window then holds one corner and most of its
        four edges: on rendered images the larger windows were the more accurate),
        between 2 and 11. Only for ``method="subpix"``.
    method : str
        "subpix" or "sb".

    Returns
    -------
    corners_uv : ndarray, shape (cols rows, 2)
        Pixels of the inner corners.
    object_points : ndarray, shape (cols rows, 3)
        The same corners in the target frame (m), :func:`board_object_points`.
    Or ``None`` when no board is found or its orientation cannot be told.
    """
    cols, rows = pattern_size
    gray = _gray(image)
    if method == "sb":
        # No CALIB_CB_NORMALIZE_IMAGE: its histogram equalization doubled SB's corner errors (0.07 -> 0.14 px).
        found, corners = cv2.findChessboardCornersSB(gray, (cols, rows), flags=cv2.CALIB_CB_ACCURACY)
        if not found:
            return None
        corners = np.asarray(corners, dtype=float).reshape(rows, cols, 2)
    elif method == "subpix":
        found, corners = cv2.findChessboardCorners(gray, (cols, rows),
                                                   flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found:
            return None
        corners = np.asarray(corners, dtype=np.float32).reshape(-1, 2)  # OpenCV 5: (N, 2); 4.x: (N, 1, 2)
        grid = corners.reshape(rows, cols, 2)
        if subpix_window is None:
            spacing = min(np.linalg.norm(np.diff(grid, axis=1), axis=2).min(),
                          np.linalg.norm(np.diff(grid, axis=0), axis=2).min())
            subpix_window = int(np.clip(round(0.35 * spacing), 2, 11))
        corners = cv2.cornerSubPix(gray, corners.reshape(-1, 1, 2), (subpix_window, subpix_window), (-1, -1),
                                   _SUBPIX_CRITERIA).reshape(rows, cols, 2).astype(float)
    else:
        raise ValueError(f"method must be 'subpix' or 'sb', got {method!r}")

    # Rule 1: handedness, from the grid's mean x and y steps.
    dx = (corners[:, -1] - corners[:, 0]).mean(axis=0)
    dy = (corners[-1, :] - corners[0, :]).mean(axis=0)
    if dx[0] * dy[1] - dx[1] * dy[0] < 0.0:
        corners = corners[::-1]
    corners = corners.reshape(-1, 2)

    # Rule 2: the disc, sampled through the homography grid (squares) -> pixels.
    obj = board_object_points(pattern_size, 1.0)[:, :2]
    H, _ = cv2.findHomography(obj, corners, 0)
    if H is None:
        return None
    mx, my = BOARD_MARKER_SQUARES
    here = _mean_around(gray, H, np.array([mx, my]), BOARD_MARKER_RADIUS_SQUARES * 0.5)
    turned = _mean_around(gray, H, np.array([cols - 1 - mx, rows - 1 - my]), BOARD_MARKER_RADIUS_SQUARES * 0.5)
    black = _mean_around(gray, H, np.array([-0.5, -0.5]), 0.25)  # square (0, 0), black at either end
    white = _mean_around(gray, H, np.array([0.5, -0.5]), 0.25)   # square (1, 0), white
    if here is None or turned is None or black is None or white is None:
        return None
    if abs(here - turned) < 0.5 * abs(white - black):
        return None
    if turned < here:
        corners = corners[::-1]
    return corners, board_object_points(pattern_size, square)


def _gray(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY if image.shape[2] == 3 else cv2.COLOR_RGBA2GRAY)
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    return image


def _mean_around(gray: np.ndarray, H: np.ndarray, xy: np.ndarray, radius: float) -> float | None:
    """Mean intensity over a 5x5 grid of board points within ``radius`` of ``xy`` (squares); None off the image."""
    g = np.linspace(-radius, radius, 5)
    pts = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2) + xy
    uv = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), H).reshape(-1, 2)
    h, w = gray.shape
    if np.any(uv < 0.0) or np.any(uv[:, 0] > w - 1) or np.any(uv[:, 1] > h - 1):
        return None
    iu, iv = np.rint(uv).astype(int).T
    return float(gray[iv, iu].mean())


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
    gray = _gray(image)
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
