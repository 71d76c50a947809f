"""Flange poses sampled by the robot, interpolated at the exposure times ``stamp + dt``.

Between two samples ``T0`` (time ``t0``) and ``T1`` (``t1``) the pose is GTSAM's
``Pose3::interpolateRt`` (C++; the Python wrapper lacks it): the rotation along the
geodesic (slerp), the translation along the straight line,

    R(s) = R0 Exp(s w01),   w01 = Log(R0^T R1),      p(s) = p0 + s (p1 - p0),
    s = (t - t0) / (t1 - t0).

Its time derivative in GTSAM's right tangent ``[w, v]`` (``T Exp(xi)``) is the
local velocity ``V = [w01, R(s)^T (p1 - p0)] / (t1 - t0)``: how d(dt) moves the
pose, which is how a factor sees dt.
"""

from __future__ import annotations

import numpy as np


def interpolate_flange(stamps: np.ndarray, T_base_flange: np.ndarray, t: np.ndarray):
    """Flange poses at times ``t`` and their local velocities.

    Parameters
    ----------
    stamps : ndarray, shape (K,)
        Robot-clock stamps of the flange samples (s), strictly increasing, K >= 2.
    T_base_flange : ndarray, shape (K, 4, 4)
        The sampled flange poses in the base frame.
    t : ndarray, shape (N,)
        Robot-clock times to interpolate at (s). Outside ``stamps`` the first or last
        interval is extrapolated (callers keep their times inside).

    Returns
    -------
    T : ndarray, shape (N, 4, 4)
        Interpolated flange poses in the base frame.
    V : ndarray, shape (N, 6)
        ``dT/dt`` as right-tangent ``[w (rad/s), v (m/s)]`` (flange frame).
    s : ndarray, shape (N,)
        Fraction of the way from the earlier sample to the later one.
    i0 : ndarray of int, shape (N,)
        Index of the earlier sample.
    """
    from scipy.spatial.transform import Rotation  # here: a board log's solve never loads scipy.spatial (~80 ms)

    t = np.asarray(t, float)
    i0 = np.clip(np.searchsorted(stamps, t, side="right") - 1, 0, len(stamps) - 2)
    t0, t1 = stamps[i0], stamps[i0 + 1]
    h = t1 - t0
    s = (t - t0) / h
    R0, R1 = T_base_flange[i0, :3, :3], T_base_flange[i0 + 1, :3, :3]
    p0, p1 = T_base_flange[i0, :3, 3], T_base_flange[i0 + 1, :3, 3]
    w01 = Rotation.from_matrix(np.einsum("nji,njk->nik", R0, R1)).as_rotvec()
    R = R0 @ Rotation.from_rotvec(s[:, None] * w01).as_matrix()
    dp = p1 - p0
    T = np.zeros((len(t), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = p0 + s[:, None] * dp
    T[:, 3, 3] = 1.0
    V = np.concatenate([w01, np.einsum("nji,nj->ni", R, dp)], axis=1) / h[:, None]
    return T, V, s, i0


def covered(stamps: np.ndarray, t: np.ndarray, margin: float, max_gap: float) -> np.ndarray:
    """Which times ``t`` (N,) have flange samples no farther apart than ``max_gap`` (s) over ``t +- margin``.

    Returns a bool array (N,). Such a time stays interpolated (never extrapolated, never across a gap of
    lost samples) for any dt within ``margin``.
    """
    t = np.asarray(t, float)
    ok = (t - margin >= stamps[0]) & (t + margin <= stamps[-1])
    gaps = np.diff(stamps)
    a = np.clip(np.searchsorted(stamps, t - margin, side="right") - 1, 0, len(gaps) - 1)
    b = np.clip(np.searchsorted(stamps, t + margin, side="left"), 1, len(gaps))
    # Largest gap over the intervals a .. b-1: a running maximum would do too; N ~ 1e3-1e4, loops are cheap.
    worst = np.array([gaps[i:j].max() if j > i else gaps[i] for i, j in zip(a, b)]) if len(t) else np.zeros(0)
    return ok & (worst <= max_gap)
