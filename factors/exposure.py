"""The flange pose at an image's exposure, ``stamp + dt``, from the joint states around it.

Everything is in joint space: the joints are what the controller samples and
interpolates, FK is exact on whatever joint path we take, and the time
derivative is simply ``J(q) qdot``. Linear interpolation would have an error
``a h^2 / 8``; at 250 Hz and 1.6 m/s^2 (0.7 m/s on a 0.3 m radius) that is 3 um,
a 5 us time error; the cubic fits below are far more accurate
(tests/test_exposure.py).

With noisy joint samples, an interpolant through them has a noise variance
that changes within each sampling interval (smallest mid-interval). When the
camera runs at a fixed fraction of the joint rate (50 of 250 Hz) every image
sits at the same phase, so shifting dt lowers or raises the noise of all
images at once, and a least-squares fit drifts towards the quietest phase:
measured +0.055 ms (4 sigma) on 32 laps of line following. ``smooth_joints``
(a local cubic least-squares fit over +-``half_window`` samples) has an almost
constant variance across the interval and is what the factors use.

Contract: a camera message stamped ``t`` was exposed at robot time ``t + dt``.
"""

from __future__ import annotations

import weakref

import numpy as np

from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import Robot


def interpolate_joints(stamps: np.ndarray, positions: np.ndarray, t: np.ndarray):
    """Joint angles and rates at times ``t`` by cubic Hermite interpolation.

    Parameters
    ----------
    stamps : ndarray, shape (K,)
        Sorted joint-state stamps (s).
    positions : ndarray, shape (K, 6)
        Joint angles (rad).
    t : ndarray, shape (M,)
        Query times (s), each inside ``[stamps[0], stamps[-1]]``.

    Returns
    -------
    q, qdot : ndarray, shape (M, 6)
        rad and rad/s.
    idx, w : ndarray, shape (M, 4)
        The samples ``k-1 .. k+2`` used and their weights in ``q`` (for noise propagation).
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    K = len(stamps)
    k = np.searchsorted(stamps, t, side="right") - 1
    if np.any(k < 0) or np.any(t > stamps[-1]):
        raise EyesyncError("an exposure time lies outside the joint states received")
    k = np.minimum(k, K - 2)
    km, kp = np.maximum(k - 1, 0), np.minimum(k + 2, K - 1)
    t0, t1 = stamps[k], stamps[k + 1]
    h = t1 - t0
    s = ((t - t0) / h)[:, None]
    # Tangents (rad per unit s) from the neighbours (Catmull-Rom on the actual stamps).
    a0 = (h / (stamps[k + 1] - stamps[km]))[:, None]
    a1 = (h / (stamps[kp] - stamps[k]))[:, None]
    q0, q1 = positions[k], positions[k + 1]
    m0 = (q1 - positions[km]) * a0
    m1 = (positions[kp] - q0) * a1
    s2, s3 = s * s, s * s * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
    q = h00 * q0 + h10 * m0 + h01 * q1 + h11 * m1
    d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
    qdot = (d00 * q0 + d10 * m0 + d01 * q1 + d11 * m1) / h[:, None]
    idx = np.column_stack([km, k, k + 1, kp])
    w = np.column_stack([-h10[:, 0] * a0[:, 0], h00[:, 0] - h11[:, 0] * a1[:, 0],
                         h01[:, 0] + h10[:, 0] * a0[:, 0], h11[:, 0] * a1[:, 0]])
    return q, qdot, idx, w


FIT_HALF_SPAN_S = 0.02  # s of joint samples each side of an exposure that the local fit spans
MIN_HALF_WINDOW = 5


def half_window_for_step(step: float) -> int:
    """Samples each side of an exposure for ``smooth_joints`` at a sampling ``step`` (s): ~``FIT_HALF_SPAN_S``,
    at least ``MIN_HALF_WINDOW``. Five samples were 20 ms at 250 Hz but 5 ms at 1 kHz, where dt came out
    ~3.5 of its sigmas off (1-minute simdata logs, seeds 15-17: +32, -25, +28 us at 7-9 us; with 20 samples
    -0.5, -6.1, -6.2 at 5-6 us)."""
    return max(MIN_HALF_WINDOW, int(round(FIT_HALF_SPAN_S / step))) if step > 0.0 else MIN_HALF_WINDOW


def fit_half_window(stamps: np.ndarray) -> int:
    """``half_window_for_step`` of the median step of (at most 64 steps in the middle of) ``stamps``."""
    K = len(stamps)
    if K < 3:
        return MIN_HALF_WINDOW
    m = min(K - 1, 64)
    a = (K - 1 - m) // 2
    steps = np.diff(stamps[a:a + m + 1])
    steps.sort()  # the median as np.median gives it (~10x its cost: the live fold asks at every frame)
    return half_window_for_step(float(0.5 * (steps[(m - 1) // 2] + steps[m // 2])))


def smooth_joints(stamps: np.ndarray, positions: np.ndarray, t: np.ndarray, half_window: int | None = None,
                  degree: int = 3, *, compiled: bool = True):
    """Joint angles and rates at times ``t`` from a local polynomial least-squares fit.

    The samples ``k - half_window + 1 .. k + half_window`` around each ``t`` (shifted inside the
    stream at its ends) are fitted by a polynomial of ``degree`` in ``tau = stamp - t``; its value
    and slope at ``tau = 0`` are the angles and rates. ``half_window`` None: ``fit_half_window(stamps)``
    (+-20 ms of samples). Same shapes and returns as ``interpolate_joints`` (``idx`` and ``w`` then have
    ``2 half_window`` columns). ``compiled``: the fit as one kernel (``factors.kernels.exposure``);
    ``False``: the numpy reference below.
    """
    t = np.atleast_1d(np.asarray(t, dtype=float))
    K = len(stamps)
    if half_window is None:
        half_window = fit_half_window(stamps)
    n = 2 * half_window
    if K < n:
        return interpolate_joints(stamps, positions, t)
    k = np.searchsorted(stamps, t, side="right") - 1
    if np.any(k < 0) or np.any(t > stamps[-1]):
        raise EyesyncError("an exposure time lies outside the joint states received")
    first = np.minimum(np.maximum(k - half_window + 1, 0), K - n)
    if compiled:
        from eyesync.factors.kernels.exposure import smooth_fit  # numba loads at the first fit

        return smooth_fit(np.ascontiguousarray(stamps, dtype=float), np.ascontiguousarray(positions, dtype=float),
                          t, first.astype(np.int64), n, int(degree), int(half_window))
    idx = first[:, None] + np.arange(n)[None, :]  # (M, n)
    tau = stamps[idx] - t[:, None]  # (M, n)
    # A typical sample step, only to scale tau (the fit does not depend on it): the mean step of the
    # samples used (np.median of every step of a long buffer cost ~0.1 ms per live frame).
    used = stamps[idx]
    scale = max(float(np.mean(used[:, -1] - used[:, 0])) / (n - 1), 1e-6) * half_window
    x = tau / scale
    A = x[:, :, None] ** np.arange(degree + 1)  # (M, n, d+1)
    # Rows 0 and 1 of (A^T A)^-1 A^T give the value and the slope at tau = 0.
    P = np.linalg.solve(np.swapaxes(A, 1, 2) @ A, np.swapaxes(A, 1, 2))  # (M, d+1, n)
    w, wd = P[:, 0, :], P[:, 1, :] / scale
    Q = positions[idx]  # (M, n, 6)
    q = np.einsum("mn,mnj->mj", w, Q)
    qdot = np.einsum("mn,mnj->mj", wd, Q)
    return q, qdot, idx, w


def exposure_flange_poses(robot: Robot, stamps: np.ndarray, positions: np.ndarray, t: np.ndarray,
                          params: tuple[int, ...] = (), c: np.ndarray | None = None, *, compiled: bool = True):
    """Flange poses at robot times ``t`` (M,) and their derivatives.

    Parameters
    ----------
    robot : Robot
        The Setup's kinematics.
    stamps, positions : ndarray, shapes (K,), (K, n)
        The joint states (sorted).
    t : ndarray, shape (M,)
        Exposure times on the robot clock (stamp + dt), s.
    params, c
        DH corrections ``c`` (m,) at indices ``params`` of ``factors.kinematics.DH_PARAMS``.

    Returns
    -------
    T_base_flange : ndarray, shape (M, 4, 4)
    V : ndarray, shape (M, 6)
        Body velocity ``[w, v]`` (flange frame): ``T(t + e) ~= T(t) Exp(V e)``.
    J_c : ndarray, shape (M, 6, m)
        Body Jacobian w.r.t. ``c``.
    J_q : ndarray, shape (M, 6, n)
        Body Jacobian w.r.t. the joint angles (for joint-noise propagation).
    w2 : ndarray, shape (M,)
        Sum of squared sample weights: the interpolated angles' noise variance over one sample's.

    ``compiled``: the fit and, for a DH ``Robot``, FK and its Jacobian as kernels
    (``factors.kernels.exposure``); ``False``: the numpy references (``Robot.dh_jacobian_batch``).
    """
    q, qdot, _, w = smooth_joints(stamps, positions, t, compiled=compiled)
    if compiled and isinstance(robot, Robot):  # a DH robot: FK and Jacobian compiled (URDF: the numpy path)
        from eyesync.factors.kernels.exposure import dh_jacobian_batch

        dh, T_last, _ = corrected_dh_arrays(robot, params, c)
        T, J = dh_jacobian_batch(dh, np.ascontiguousarray(q, dtype=float), robot.modified, T_last)
    else:
        delta = None
        if c is not None and len(params):
            delta = np.zeros(robot.n_params)
            delta[list(params)] = c
        T, J = robot.dh_jacobian_batch(q, delta)
    J_q = J[:, :, list(robot.offset_indices)]  # the zero-offset columns are the joint columns
    return T, np.einsum("mij,mj->mi", J_q, qdot), J[:, :, list(params)], J_q, np.sum(w * w, axis=1)


def corrected_dh_arrays(robot: Robot, params, c) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``dh_arrays`` with the corrections ``c`` (len(params),) added to the DH table (a new array: the cached
    one stays the Setup's)."""
    dh, T_last, joint_cols = dh_arrays(robot)
    if c is not None and len(params):
        delta = np.zeros(robot.n_params)
        delta[list(params)] = c
        dh = dh + delta.reshape(-1, 4)
    return dh, T_last, joint_cols


_DH_ARRAYS: dict[int, tuple] = {}  # id(robot) -> (weak reference, arrays): Robot defines __eq__, so no hash


def dh_arrays(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the DH kernels take of a ``Robot``, made once per robot (a moving-board solve asks ~15k times):
    ``dh`` (n, 4) (``DH_PARAMS`` order), ``T_last_flange`` (4, 4) and the joint columns (n,) of its Jacobian."""
    got = _DH_ARRAYS.get(id(robot))
    if got is not None and got[0]() is robot:
        return got[1]
    dh = np.array([[l.theta_offset, l.d, l.a, l.alpha] for l in robot.links])
    # writable copies: numba compiles a read-only array (Robot freezes its T_last_flange) as another type
    T_last = np.eye(4) if robot.T_last_flange is None else np.array(robot.T_last_flange, dtype=float)
    arrays = (dh, T_last, np.array(robot.offset_indices, dtype=np.int64))
    if len(_DH_ARRAYS) > 64:  # robots made on the fly (corrected copies): keep the cache small
        _DH_ARRAYS.clear()
    _DH_ARRAYS[id(robot)] = (weakref.ref(robot), arrays)
    return arrays
