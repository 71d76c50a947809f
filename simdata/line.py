"""Synthetic line-following scenario (Lange & Hirzinger's three phases) and a moving-board run.

:func:`simulate_line` makes one log of the three phases of Lange & Hirzinger,
Sect. II:

1. static images of the calibration board (Sect. II-A), as in
   :func:`simdata.board.simulate_board`;
2. a purely horizontal test motion perpendicular to the line, without visual
   feedback (Sect. II-B, eqs. (4)-(9)): it identifies the time offset and the
   scale error;
3. the application task, following the line (Sect. II-C, eq. (10)): it
   identifies the rotation error about the optical axis as well.

The data follow the contract's model exactly (docs/contract.md, "What the
numbers mean"): a camera message stamped ``t`` was exposed at robot
time ``t + dt``; board images are seen from ``T_base_flange(t + dt) @ X``, line
images from ``T_base_flange(t + dt) @ X @ Rz(da)``; the physical line lies in a
plane parallel to the nominal ``line_plane`` but ``distance_error`` farther
from the camera. With the camera centre at a constant height ``h`` above the
nominal plane, a ray that meets the nominal plane at ``p_nom`` meets the
physical one at ``c + (1 + dz) (p_nom - c)`` with ``dz = distance_error / h``
for every ray, whatever the camera orientation; phases 2 and 3 keep ``h``
constant and the optical axis vertical, so ``dz`` is exactly constant.

The robot is moved by planning the camera path with the true hand-eye ``X``
and solving the TRUE robot's inverse kinematics through ``X^-1`` at every
joint sample and at every exposure (warm-started Newton, vectorized over
samples); the reported joint angles are those true angles plus white noise.
Only the rendering of line images adds ``Rz(da)``: the camera the planner
believes in is not quite the one that sees the line, which is what makes
``da`` an error the board phase did not see.

:func:`simulate_moving_board` makes a hand-eye run with the robot moving
continuously in front of the board (no static views), so that the time offset
is observable from board images alone.

Frames follow the contract: ``T_a_b`` is the pose of b in a, ``p_a = T_a_b @ p_b``;
``camera`` is the OpenCV optical frame. Pure numpy on top of ``factors`` and
``simdata.board``: no file I/O, no global random state.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

from eyesync.factors.camera import Camera, look_at
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import KR6_R900_NOMINAL, ROBOTS, Robot, ik_batch
from eyesync.factors.line_factor import rot_z
from eyesync.simdata.board import (
    BOARD_SQUARE_M,
    JOINT_LATENCY_S,
    MIN_SINGULAR_VALUE,
    T_BASE_TARGET_TRUE,
    T_FLANGE_CAMERA_TRUE,
    TABLE1_CAMERA,
    BoardSimulation,
    _camera_dict,
    _hold_and_move,
    _perturbed_hand_eye,
    _quintic,
    _setup_camera,
    _solve_view,
    board_object_points,
    view_pool,
)

# --- the fixed scene ---------------------------------------------------------------

LINE_PLANE_NORMAL = (0.0, 0.0, 1.0)
"""Normal of the nominal line plane in the base frame (the table, face up)."""
LINE_PLANE_OFFSET = float(T_BASE_TARGET_TRUE[2, 3])
"""Offset of the nominal line plane ``normal . p_base = offset`` (m): the table the board lies on."""

IMAGE_LATENCY_S = 20e-3
"""Line and board image receipt time minus exposure (s, robot clock)."""
DENSE_SPACING_M = 2e-4
"""Spacing of the dense polyline that is the physical line (m): about 2 px in the image."""
LINE_POINTS_SPACING_M = 1e-2
"""Spacing of the polyline written to the truth (m)."""
KEYFRAME_DT_S = 0.05
"""Spacing of the sequentially solved IK keyframes that seed the vectorized solve (s)."""
IK_TOL = 1e-12
"""Newton stops when the pose error ``|[w, v]|`` (rad, m) is below this."""
JOINT_LIMITS_RAD = np.deg2rad([170.0, 170.0, 170.0, 185.0, 170.0, 350.0])
"""Limits checked along continuous paths (joint 6 of the KR6 turns +-350 deg)."""
TRANSITION_JOINT_RATE = 1.5
"""Peak joint speed of the quintic joint-space moves between phases (rad/s)."""
TEST_MOTION_SEGMENTS_S = (0.15, 0.55, 1.1, 0.55, 0.15)
"""Phase 2 timing (s): hold, to +A, to -A, back to 0, hold."""
RAMP_S = 0.3
"""Duration of the smooth speed ramps of the line following (s)."""
FOLLOW_HOLD_S = 0.2
"""Hold at the start and the end of phase 3 (s)."""
LAP_HOLD_S = 0.1
"""Hold between laps of phase 3 (s)."""
_LAYOUT_SALT = 0x11AE  # seeds the layout stream apart from any scenario seed


# --- the line ------------------------------------------------------------------------


@dataclass(frozen=True)
class LineCurve:
    """A smooth planar curve, parametrized by arc length, in a horizontal plane of the base frame.

    Heading ``psi(s) = psi0 + a1 sin(pi s / L) + a2 sin(2 pi s / L)`` (rad, from the
    base x axis), so the curve starts and ends with heading ``psi0``; position
    ``p(s) = start + int_0^s (cos psi, sin psi) ds'``. The physical line is the
    dense polyline through ``p`` at knots ``DENSE_SPACING_M`` apart (each knot
    integrated from the previous one with the midpoint rule); :meth:`points`
    evaluates that polyline at any ``s``, so camera paths planned with it and
    the rendered line agree to rounding.

    Attributes
    ----------
    start_xy : tuple of float
        ``p(0)`` in the base frame (m).
    z : float
        Height of the curve's plane in the base frame (m).
    psi0, a1, a2 : float
        Heading terms (rad).
    length : float
        ``L`` (m).
    """

    start_xy: tuple[float, float]
    z: float
    psi0: float
    a1: float
    a2: float
    length: float

    def to_dict(self) -> dict:
        """The truth's ``"line"`` entry: ``start_xy``, ``z``, ``psi0``, ``a1``, ``a2``, ``L`` (as the example logs' truth)."""
        return {"start_xy": list(self.start_xy), "z": self.z, "psi0": self.psi0, "a1": self.a1, "a2": self.a2,
                "L": self.length, "heading": "psi0 + a1 sin(pi s / L) + a2 sin(2 pi s / L)",
                "dense_spacing_m": self.spacing}

    @classmethod
    def from_dict(cls, d: dict) -> "LineCurve":
        return cls(tuple(float(x) for x in d["start_xy"]), float(d["z"]), float(d["psi0"]), float(d["a1"]),
                   float(d["a2"]), float(d["L"]))

    def heading(self, s: np.ndarray) -> np.ndarray:
        """``psi(s)`` (rad), same shape as ``s`` (m)."""
        u = np.asarray(s, dtype=float) / self.length
        return self.psi0 + self.a1 * np.sin(np.pi * u) + self.a2 * np.sin(2.0 * np.pi * u)

    @functools.cached_property
    def _knots(self) -> tuple[float, np.ndarray]:
        n = int(np.ceil(self.length / DENSE_SPACING_M))
        h = self.length / n
        psi_mid = self.heading((np.arange(n) + 0.5) * h)
        steps = h * np.column_stack([np.cos(psi_mid), np.sin(psi_mid)])
        xy = np.vstack([np.zeros((1, 2)), np.cumsum(steps, axis=0)]) + np.asarray(self.start_xy)
        xy.setflags(write=False)
        return h, xy

    @property
    def spacing(self) -> float:
        """Knot spacing of the dense polyline (m), at most ``DENSE_SPACING_M``."""
        return self._knots[0]

    @property
    def dense_xy(self) -> np.ndarray:
        """Knots of the dense polyline, shape (n + 1, 2), base frame (m); read-only."""
        return self._knots[1]

    def dense(self) -> np.ndarray:
        """Knots of the dense polyline, shape (n + 1, 3), base frame (m)."""
        xy = self.dense_xy
        return np.column_stack([xy, np.full(len(xy), self.z)])

    def points(self, s: np.ndarray) -> np.ndarray:
        """Points of the polyline at arc lengths ``s`` (N,) clipped to [0, L]: shape (N, 2), base xy (m)."""
        h, xy = self._knots
        s = np.clip(np.asarray(s, dtype=float), 0.0, self.length)
        k = np.minimum((s / h).astype(int), len(xy) - 2)
        ds = s - k * h
        psi = self.heading(k * h + 0.5 * h)  # the knot segment's own heading: exactly on the polyline
        return xy[k] + ds[:, None] * np.column_stack([np.cos(psi), np.sin(psi)])

    def polyline(self, spacing: float = LINE_POINTS_SPACING_M) -> np.ndarray:
        """The curve subsampled about ``spacing`` apart, ends included: shape (M, 3), base (m)."""
        n = max(1, int(round(self.length / spacing)))
        s = np.linspace(0.0, self.length, n + 1)
        return np.column_stack([self.points(s), np.full(n + 1, self.z)])

    @functools.cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.dense_xy)

    def distance(self, p_base: np.ndarray) -> np.ndarray:
        """Euclidean distance (m) of points ``p_base`` (N, 3) to the dense polyline: shape (N,)."""
        p = np.atleast_2d(np.asarray(p_base, dtype=float))
        xy = self.dense_xy
        _, k = self._tree.query(p[:, :2])
        best = np.full(len(p), np.inf)
        for j in (k - 1, k):  # the two segments around the nearest knot
            j = np.clip(j, 0, len(xy) - 2)
            a, b = xy[j], xy[j + 1]
            ab = b - a
            t = np.clip(np.einsum("ij,ij->i", p[:, :2] - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
            d_xy = p[:, :2] - (a + t[:, None] * ab)
            best = np.minimum(best, np.hypot(np.hypot(d_xy[:, 0], d_xy[:, 1]), p[:, 2] - self.z))
        return best


def _board_rectangle_xy(margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Board centre, axes (2, 2) and half sizes (2,) in base xy, grown by ``margin`` (m)."""
    p = board_object_points()
    half = 0.5 * (p.max(axis=0) - p.min(axis=0))[:2] + BOARD_SQUARE_M + margin  # a square beyond the outer corners
    centre = (T_BASE_TARGET_TRUE[:3, :3] @ p.mean(axis=0) + T_BASE_TARGET_TRUE[:3, 3])[:2]
    return centre, T_BASE_TARGET_TRUE[:2, :2], half


def _clear_of_board(xy: np.ndarray, margin: float = 0.03) -> bool:
    centre, axes, half = _board_rectangle_xy(margin)
    local = (xy - centre) @ axes  # coordinates along the board's x and y axes
    return not np.any(np.all(np.abs(local) < half, axis=1))


# --- batched kinematics and IK -----------------------------------------------------


def _solve_pose(robot: Robot, T_base_flange: np.ndarray, floor_z: float) -> np.ndarray:
    """An elbow-up, wrist-down IK solution away from singularities (``simdata.board`` seeds)."""
    q = _solve_view(robot, T_base_flange, floor_z)
    if q is None:
        raise EyesyncError(f"no acceptable IK solution for the flange at {np.round(T_base_flange[:3, 3], 3).tolist()}")
    return q


def _nearest_branch(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """``q`` with whole turns added per joint to come closest to ``q_ref``, within ``JOINT_LIMITS_RAD``."""
    turns = np.round((q_ref - q) / (2.0 * np.pi))
    shifted = q + 2.0 * np.pi * turns
    return np.where(np.abs(shifted) < JOINT_LIMITS_RAD, shifted, q)


def _check_configurations(robot: Robot, q: np.ndarray, floor_z: float, what: str) -> None:
    """Raise ``EyesyncError`` unless every row of ``q`` (N, 6) is in limits, well conditioned, above the table."""
    if np.any(np.abs(q) >= JOINT_LIMITS_RAD):
        raise EyesyncError(f"{what}: a joint leaves its limits")
    _, J = robot.dh_jacobian_batch(q)
    J, frames = J[:, :, list(robot.offset_indices)], robot.link_transforms_batch(q)
    if np.min(np.linalg.svd(J, compute_uv=False)[:, -1]) <= MIN_SINGULAR_VALUE:
        raise EyesyncError(f"{what}: the path comes near a singularity")
    if float(frames[:, :, 2, 3].min()) <= floor_z + 0.05:
        raise EyesyncError(f"{what}: a link comes within 5 cm of the table")


# --- camera paths and their joint trajectories ----------------------------------------


@dataclass(frozen=True)
class _CameraPath:
    """A camera trajectory in local time ``tau`` in [0, duration] (s), at rest at both ends."""

    duration: float
    T_base_camera: Callable[[np.ndarray], np.ndarray]  # tau (N,) -> (N, 4, 4)


@dataclass(frozen=True)
class _Tracked:
    """A camera path and its keyframe IK solution, from which joint angles at any time follow."""

    path: _CameraPath
    tau_key: np.ndarray  # (K,)
    q_key: np.ndarray  # (K, 6)

    @property
    def q_start(self) -> np.ndarray:
        return self.q_key[0]

    @property
    def q_end(self) -> np.ndarray:
        return self.q_key[-1]


def _track(robot: Robot, path: _CameraPath, T_camera_flange: np.ndarray, q_start: np.ndarray, *, floor_z: float,
           what: str) -> _Tracked:
    """Solve IK along ``path`` at keyframes ``KEYFRAME_DT_S`` apart, each seeded by extrapolating the previous ones."""
    n = max(2, int(np.ceil(path.duration / KEYFRAME_DT_S)))
    tau = np.linspace(0.0, path.duration, n + 1)
    T_target = path.T_base_camera(tau) @ T_camera_flange
    q = np.empty((n + 1, 6))
    q_first, ok = ik_batch(robot, T_target[:1], q_start[None], tol=IK_TOL)
    if not ok[0]:
        raise EyesyncError(f"{what}: IK failed at the start")
    q[0] = q_first[0]
    for k in range(1, n + 1):
        if k >= 3:
            seed = 3.0 * q[k - 1] - 3.0 * q[k - 2] + q[k - 3]  # quadratic extrapolation
        elif k == 2:
            seed = 2.0 * q[k - 1] - q[k - 2]
        else:
            seed = q[k - 1]
        qk, ok = ik_batch(robot, T_target[k:k + 1], seed[None], tol=IK_TOL)
        if not ok[0]:
            raise EyesyncError(f"{what}: IK tracking failed at t = {tau[k]:.3f} s")
        q[k] = qk[0]
    _check_configurations(robot, q, floor_z, what)
    return _Tracked(path, tau, q)


def _joint_angles(robot: Robot, tracked: _Tracked, T_camera_flange: np.ndarray, tau: np.ndarray,
                  chunk: int = 20000) -> np.ndarray:
    """TRUE joint angles (N, 6) that put the camera exactly on the path at local times ``tau`` (N,)."""
    seeds = CubicSpline(tracked.tau_key, tracked.q_key, axis=0)(tau)
    out = np.empty((len(tau), 6))
    for a in range(0, len(tau), chunk):
        b = min(a + chunk, len(tau))
        T_target = tracked.path.T_base_camera(tau[a:b]) @ T_camera_flange
        q, ok = ik_batch(robot, T_target, seeds[a:b], tol=IK_TOL)
        if not np.all(ok):
            raise EyesyncError(f"IK did not converge at {int(np.sum(~ok))} samples")
        out[a:b] = q
    return out


def _downward_camera(p_base: np.ndarray, psi: np.ndarray) -> np.ndarray:
    """``T_base_camera`` (N, 4, 4): centre ``p_base`` (N, 3), optical axis straight down, image up along ``psi``.

    The camera's -y (image up) points along the heading ``psi`` (rad), so line
    points ahead are seen at the top rows and travel down the image.
    """
    c, s = np.cos(psi), np.sin(psi)
    T = np.zeros((len(psi), 4, 4))
    T[:, :3, 0] = np.column_stack([s, -c, np.zeros_like(c)])
    T[:, :3, 1] = np.column_stack([-c, -s, np.zeros_like(c)])
    T[:, 2, 2] = -1.0
    T[:, :3, 3] = p_base
    T[:, 3, 3] = 1.0
    return T


def _piecewise_quintic(tau: np.ndarray, knots_t: np.ndarray, knots_x: np.ndarray) -> np.ndarray:
    """Rest-to-rest quintic blends between consecutive knots ``(knots_t[i], knots_x[i])``: shape of ``tau``."""
    tau = np.clip(tau, knots_t[0], knots_t[-1])
    i = np.clip(np.searchsorted(knots_t, tau, side="right") - 1, 0, len(knots_t) - 2)
    width = knots_t[i + 1] - knots_t[i]
    u = np.where(width > 0.0, (tau - knots_t[i]) / np.where(width > 0.0, width, 1.0), 1.0)
    return knots_x[i] + _quintic(u) * (knots_x[i + 1] - knots_x[i])


def _test_motion_path(curve: LineCurve, height: float, amplitude: float) -> tuple[_CameraPath, float]:
    """Phase 2 (Sect. II-B): camera above the line's midpoint, translating perpendicular to it.

    Purely horizontal, constant orientation (yaw along the local tangent, optical
    axis down), no visual feedback: 0 -> +A -> -A -> 0 along the line's normal
    with quintic rest-to-rest profiles, so that the line sweeps across the image
    columns, as eq. (7) assumes (line along the camera y axis).
    """
    s_mid = 0.5 * curve.length
    centre = np.append(curve.points([s_mid])[0], LINE_PLANE_OFFSET + height)
    psi = float(curve.heading(s_mid))
    normal = np.array([-np.sin(psi), np.cos(psi), 0.0])
    knots_t = np.concatenate([[0.0], np.cumsum(TEST_MOTION_SEGMENTS_S)])
    knots_d = np.array([0.0, 0.0, amplitude, -amplitude, 0.0, 0.0])

    def T_base_camera(tau: np.ndarray) -> np.ndarray:
        d = _piecewise_quintic(np.asarray(tau, dtype=float), knots_t, knots_d)
        return _downward_camera(centre + d[:, None] * normal, np.full(len(d), psi))

    return _CameraPath(float(knots_t[-1]), T_base_camera), s_mid


def _lap_profile(tau: np.ndarray, length: float, speed: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Arc length (m) and speed window (0..1) of one rest-to-rest lap at local time ``tau``; its duration (s).

    The speed ramps up and down with a quintic blend over ``ramp = min(RAMP_S, L / speed)``
    (so ``s`` is the integral ``2.5 x^4 - 3 x^5 + x^6`` of the blend), cruising at ``speed`` between.
    """
    ramp = min(RAMP_S, length / speed)
    duration = ramp + length / speed
    s_ramp = lambda x: speed * ramp * (2.5 * x**4 - 3.0 * x**5 + x**6)  # noqa: E731
    tau = np.clip(tau, 0.0, duration)
    up = np.clip(tau / ramp, 0.0, 1.0)
    down = np.clip((duration - tau) / ramp, 0.0, 1.0)
    s = np.where(tau < ramp, s_ramp(up), np.where(duration - tau < ramp, length - s_ramp(down),
                                                   s_ramp(1.0) + speed * (tau - ramp)))
    window = np.minimum(_quintic(up), _quintic(down))
    return s, window, duration


def _line_following_path(curve: LineCurve, height: float, speed: float, laps: int,
                         lateral: tuple[float, float, float]) -> _CameraPath:
    """Phase 3 (Sect. II-C): the camera follows the curve at ``speed``, yaw along the tangent.

    Optical axis down at ``height`` above the nominal plane. Lap ``k`` runs from
    ``s = 0`` to ``L`` (even k) or back (odd k, camera orientation still along
    the tangent), rest to rest, with ``LAP_HOLD_S`` between laps and
    ``FOLLOW_HOLD_S`` at both ends. A small tracking error ``e = A w(t) sin(2 pi f t + phi)``
    (``lateral = (A, f, phi)``, ``w`` the speed window) moves the camera along the
    curve's normal so the line is not frozen at one image column.
    """
    _, _, lap_s = _lap_profile(np.zeros(1), curve.length, speed)
    period = lap_s + LAP_HOLD_S
    duration = 2.0 * FOLLOW_HOLD_S + laps * lap_s + (laps - 1) * LAP_HOLD_S
    amp, freq, phase = lateral

    def T_base_camera(tau: np.ndarray) -> np.ndarray:
        t = np.asarray(tau, dtype=float) - FOLLOW_HOLD_S
        k = np.clip(np.floor(t / period), 0, laps - 1)
        s_lap, window, _ = _lap_profile(t - k * period, curve.length, speed)
        s = np.where(k % 2 == 0, s_lap, curve.length - s_lap)
        e = amp * window * np.sin(2.0 * np.pi * freq * np.asarray(tau) + phase)
        psi = curve.heading(s)
        xy = curve.points(s) + e[:, None] * np.column_stack([-np.sin(psi), np.cos(psi)])
        p = np.column_stack([xy, np.full(len(s), LINE_PLANE_OFFSET + height)])
        return _downward_camera(p, psi)

    return _CameraPath(float(duration), T_base_camera)


# --- layouts -------------------------------------------------------------------------


def _curve_candidate(rng: np.random.Generator, length: float, max_turn_rad: float, z: float) -> LineCurve:
    """A random curve about ``0.5-0.65 m`` from the base axis, running roughly tangentially."""
    b = rng.normal(size=2)
    u = np.linspace(0.0, 1.0, 2001)
    deviation = np.max(np.abs(b[0] * np.sin(np.pi * u) + b[1] * np.sin(2.0 * np.pi * u)))
    a1, a2 = (max_turn_rad / deviation) * b  # the largest heading change is exactly max_turn
    shape = LineCurve((0.0, 0.0), z, 0.0, float(a1), float(a2), length)
    end = shape.dense_xy[-1]
    gamma = np.arctan2(end[1], end[0])
    radius = rng.uniform(0.50, 0.65)
    bearing = rng.uniform(np.deg2rad(-45.0), np.deg2rad(45.0))
    direction = bearing + rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.uniform(np.deg2rad(-25.0), np.deg2rad(25.0))
    psi0 = direction - gamma
    c, s = np.cos(psi0), np.sin(psi0)
    mid = np.array([[c, -s], [s, c]]) @ (0.5 * end)
    start = radius * np.array([np.cos(bearing), np.sin(bearing)]) - mid
    psi0 = float((psi0 + np.pi) % (2.0 * np.pi) - np.pi)
    return LineCurve((float(start[0]), float(start[1])), z, psi0, float(a1), float(a2), length)


@functools.lru_cache(maxsize=32)
def line_layout(layout: int = 0, length: float = 1.0, *, max_turn_deg: float = 20.0, distance_error: float = 0.010,
                height: float = 0.25, max_tries: int = 200) -> LineCurve:
    """The physical line of layout ``layout``: a function of the layout and the geometry only, not of a seed.

    Candidates are drawn from ``default_rng([salt, layout])`` until one keeps 3 cm
    clear of the board and lets the nominal KR6 run both camera paths (the test
    motion with 5 cm to either side, one lap of the line following) within
    joint limits, away from singularities and with every link above the table.

    Parameters
    ----------
    layout : int
        Which curve (different layouts for different cables).
    length : float
        Arc length ``L`` (m).
    max_turn_deg : float
        Largest heading change from the start heading (deg).
    distance_error : float
        The physical plane lies this far below the nominal ``LINE_PLANE_OFFSET`` (m).
    height : float
        Camera height above the nominal plane for the reachability check (m).
    max_tries : int
        Candidates tried before giving up.

    Returns
    -------
    LineCurve
        At ``z = LINE_PLANE_OFFSET - distance_error`` in the base frame.

    Raises
    ------
    EyesyncError
        When no candidate passes.
    """
    rng = np.random.default_rng([_LAYOUT_SALT, int(layout)])
    T_camera_flange = np.linalg.inv(T_FLANGE_CAMERA_TRUE)
    z = LINE_PLANE_OFFSET - distance_error
    for _ in range(max_tries):
        curve = _curve_candidate(rng, length, np.deg2rad(max_turn_deg), z)
        if not _clear_of_board(curve.dense_xy[::25]):
            continue
        try:
            paths = (_test_motion_path(curve, height, 0.05)[0],
                     _line_following_path(curve, height, 0.7, 1, (0.0, 1.0, 0.0)))
            for path in paths:
                T0 = path.T_base_camera(np.zeros(1))[0] @ T_camera_flange
                _track(KR6_R900_NOMINAL, path, T_camera_flange, _solve_pose(KR6_R900_NOMINAL, T0, LINE_PLANE_OFFSET),
                       floor_z=LINE_PLANE_OFFSET, what="layout check")
        except EyesyncError:
            continue
        return curve
    raise EyesyncError(f"line_layout found no reachable curve for layout {layout} in {max_tries} tries")


# --- line images ---------------------------------------------------------------------


def line_rows(camera: Camera, n_rows: int) -> np.ndarray:
    """Image rows (px) where the line is detected: ``round(20 + k (H - 40) / (n - 1))``, shape (n_rows,)."""
    if n_rows == 1:
        return np.array([round(0.5 * (camera.height - 1))], dtype=float)
    return np.round(20.0 + np.arange(n_rows) * (camera.height - 40.0) / (n_rows - 1))


def _render_line(camera: Camera, T_base_camera: np.ndarray, curve: LineCurve, rows_v: np.ndarray,
                 coarse_step: int = 50) -> np.ndarray:
    """Noise-free line points: where the physical polyline crosses each image row.

    The dense polyline near the camera is projected with the true camera; on each
    row ``v`` the crossing ``u`` is interpolated linearly between the two knots
    around it (2 px apart, so the polyline's image is straight there to far below
    1e-6 px). Rows the line does not cross, or crosses outside the image, are
    skipped; where a row is crossed more than once the crossing nearest the
    image centre column is kept.

    Returns
    -------
    pixels_uv : ndarray, shape (M, 2)
        With ``M <= len(rows_v)``, in row order.
    """
    xy = curve.dense_xy
    c = T_base_camera[:3, 3]
    # Only the polyline under the image footprint (half its diagonal, with 50 % to spare) is projected.
    radius = 1.5 * abs(c[2] - curve.z) * np.hypot(camera.width, camera.height) / (2.0 * camera.K[0, 0]) + 0.01
    near = np.flatnonzero(np.hypot(*(xy[::coarse_step] - c[:2]).T) < radius)
    if near.size == 0:
        return np.zeros((0, 2))
    a = max(0, near[0] * coarse_step - coarse_step)
    b = min(len(xy), near[-1] * coarse_step + coarse_step + 1)
    p_base = np.column_stack([xy[a:b], np.full(b - a, curve.z)])
    R = T_base_camera[:3, :3]
    p_camera = (p_base - c) @ R
    uv = camera.project(p_camera)
    u, v = uv[:, 0], uv[:, 1]
    dv = np.diff(v)
    if np.all(dv > 0.0) or np.all(dv < 0.0):
        order = slice(None) if dv[0] > 0.0 else slice(None, None, -1)
        vs, us = v[order], u[order]
        inside = (rows_v >= vs[0]) & (rows_v <= vs[-1])
        out = np.column_stack([np.interp(rows_v[inside], vs, us), rows_v[inside]])
    else:
        out = []
        for row in rows_v:
            d = v - row
            j = np.flatnonzero((d[:-1] * d[1:] <= 0.0) & (d[:-1] != d[1:]))
            if j.size == 0:
                continue
            uj = u[j] + (u[j + 1] - u[j]) * (-d[j] / (d[j + 1] - d[j]))
            out.append([uj[np.argmin(np.abs(uj - camera.K[0, 2]))], row])
        out = np.array(out, dtype=float).reshape(-1, 2)
    return out[camera.in_image(out)] if len(out) else out


# --- scenario ------------------------------------------------------------------------


@dataclass
class LineScenario:
    """Parameters of one three-phase run (Lange & Hirzinger, Sect. II).

    Attributes
    ----------
    robot : str
        The TRUE kinematics ("nominal" or "table2"); the Setup always publishes the nominal DH.
    seed : int
        Seed of everything random except the curve (see ``layout``).
    time_offset : float
        ``dt`` (s): camera stamp = exposure time (robot clock) - ``dt``.
    rotation_error : float
        ``da`` (rad): line images are rendered from ``T_base_flange @ X @ Rz(da)``.
    distance_error : float
        The physical line plane lies this far below the nominal one (m); ``dz = distance_error / height``.
    height : float
        Camera centre above the NOMINAL line plane in phases 2 and 3 (m).
    speed : float
        Cruise speed of the line following (m/s).
    line_length : float
        Arc length of the line (m).
    max_turn_deg : float
        Largest heading change along the line (deg).
    rate_hz : float
        Joint state rate (Hz).
    fps : float
        Camera frame rate (Hz); frames at a random phase to the joint samples.
    pixel_sigma : float
        1-sigma noise on the ``u`` of every line point (px); ``v`` is the row, exact.
    test_pixel_sigma : float or None
        That noise in the test motion's frames alone (None: ``pixel_sigma``). 0 with a large
        ``pixel_sigma`` isolates what the following frames do to the scale (the long-log drift).
    board_pixel_sigma : float
        1-sigma noise per board corner coordinate (px).
    joint_noise : float
        1-sigma white noise on every streamed joint angle (rad).
    n_board_views : int
        Static board views of phase 1; 0 skips phase 1.
    test_motion : bool
        Run phase 2.
    line_following : bool
        Run phase 3.
    laps : int
        Phase 3 repeated back and forth this many times (long logs).
    line_rows : int
        Image rows sampled for line points.
    outlier_fraction : float
        Probability that a line point is a gross outlier: ``u`` shifted by 20-80 px, random sign.
    intrinsics_sigma : dict or None
        As in ``BoardScenario``: the Setup's camera prior and its sigmas.
    hand_eye_prior : bool
        Put a perturbed hand-eye prior (0.05 rad, 0.01 m) in the Setup.
    t0 : float
        First joint state stamp (s).
    layout : int
        Which curve (:func:`line_layout`); the same layout gives the same line for every seed.
    test_amplitude : float
        Half-width of the test motion (m).
    """

    robot: str = "nominal"
    seed: int = 0
    time_offset: float = 0.010
    rotation_error: float = 0.005
    distance_error: float = 0.010
    height: float = 0.25
    speed: float = 0.7
    line_length: float = 1.0
    max_turn_deg: float = 20.0
    rate_hz: float = 250.0
    fps: float = 50.0
    pixel_sigma: float = 0.3
    test_pixel_sigma: float | None = None
    board_pixel_sigma: float = 0.3
    joint_noise: float = 2e-5
    n_board_views: int = 8
    test_motion: bool = True
    line_following: bool = True
    laps: int = 1
    line_rows: int = 30
    outlier_fraction: float = 0.0
    intrinsics_sigma: dict | None = None
    hand_eye_prior: bool = True
    t0: float = 100.0
    layout: int = 0
    test_amplitude: float = 0.04

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.robot not in ROBOTS:
            raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {self.robot!r}")
        for name in ("n_board_views", "laps", "line_rows", "layout", "seed"):
            if int(getattr(self, name)) != getattr(self, name):
                raise ValueError(f"{name} must be an integer, got {getattr(self, name)!r}")
        if self.n_board_views < 0:
            raise ValueError(f"n_board_views must be >= 0, got {self.n_board_views!r}")
        if self.laps < 1:
            raise ValueError(f"laps must be >= 1, got {self.laps!r}")
        if self.line_rows < 2:
            raise ValueError(f"line_rows must be >= 2, got {self.line_rows!r}")
        for name in ("pixel_sigma", "board_pixel_sigma", "joint_noise", "distance_error", "test_amplitude"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if self.test_pixel_sigma is not None and not self.test_pixel_sigma >= 0.0:
            raise ValueError(f"test_pixel_sigma must be >= 0 or None, got {self.test_pixel_sigma!r}")
        for name in ("height", "speed", "line_length", "rate_hz", "fps"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if not 0.0 < self.max_turn_deg < 90.0:
            raise ValueError(f"max_turn_deg must be in (0, 90), got {self.max_turn_deg!r}")
        if not 0.0 <= self.outlier_fraction <= 1.0:
            raise ValueError(f"outlier_fraction must be in [0, 1], got {self.outlier_fraction!r}")
        for name in ("time_offset", "rotation_error", "t0"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not (self.n_board_views or self.test_motion or self.line_following):
            raise ValueError("n_board_views, test_motion and line_following: at least one phase is needed")
        if self.intrinsics_sigma is not None:
            for key, value in self.intrinsics_sigma.items():
                if key not in ("f", "c", "dist") or not float(value) >= 0.0:
                    raise ValueError(f"intrinsics_sigma[{key!r}] must be one of f, c, dist and >= 0, got {value!r}")


def _frame_times(t_start: float, t_end: float, t_first: float, fps: float) -> np.ndarray:
    """Camera frame times ``t_first + k / fps`` (s) that fall in [t_start, t_end]."""
    k0 = int(np.ceil((t_start - t_first) * fps - 1e-9))
    k1 = int(np.floor((t_end - t_first) * fps + 1e-9))
    return t_first + np.arange(k0, k1 + 1) / fps


def _joint_stream_messages(t0: float, rate_hz: float, position: np.ndarray) -> list[tuple[str, int, dict]]:
    latency_ns = round(JOINT_LATENCY_S * 1e9)
    out = []
    for m, pos in enumerate(position.tolist()):
        stamp = t0 + m / rate_hz
        out.append(("joint_states", round(stamp * 1e9) + latency_ns, {"stamp": stamp, "seq": m, "position": pos}))
    return out


def _target_messages(exposures: np.ndarray, corners, time_offset: float) -> list[tuple[str, int, dict]]:
    """``camera/target`` messages of board images exposed at ``exposures`` (s, robot clock), corners (N, P, 2) px:
    stamped ``exposure - dt`` (the contract's dt), received ``IMAGE_LATENCY_S`` after exposure."""
    object_points = board_object_points().tolist()
    return [("camera/target", round((exposure + IMAGE_LATENCY_S) * 1e9),
             {"stamp": float(exposure - time_offset), "seq": k, "corners": c.tolist(), "object_points": object_points})
            for k, (exposure, c) in enumerate(zip(exposures, corners))]


def _setup(camera: Camera, scenario, rng_prior: np.random.Generator, pixel_sigma: float) -> dict:
    setup = {
        "robot": {"dh": KR6_R900_NOMINAL.to_dh()},
        "camera": _setup_camera(camera, scenario.intrinsics_sigma, rng_prior),
        "line_plane": {"normal": list(LINE_PLANE_NORMAL), "offset": LINE_PLANE_OFFSET},
        "joint_sigma": float(scenario.joint_noise if scenario.joint_noise > 0.0 else 1e-6),
        # The contract wants a positive sigma: noise-free data declares a small one (as simdata.board does).
        "pixel_sigma": float(max(pixel_sigma, 0.01)),
    }
    if scenario.hand_eye_prior:
        sigma_rot, sigma_trans = 0.05, 0.01
        setup["hand_eye_prior"] = {
            "T_flange_camera": _perturbed_hand_eye(T_FLANGE_CAMERA_TRUE, sigma_rot, sigma_trans, rng_prior).tolist(),
            "sigma_rot": sigma_rot,
            "sigma_trans": sigma_trans,
        }
    return setup


def _joint_offsets_true(robot: Robot) -> list[float]:
    nominal = np.array([l.theta_offset for l in KR6_R900_NOMINAL.links])
    return (np.array([l.theta_offset for l in robot.links]) - nominal).tolist()


def _board_corners(robot: Robot, q: np.ndarray, camera: Camera, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Corners (N, 48, 2) of the board seen at TRUE angles ``q`` (N, 6) through ``X``, plus ``sigma`` px noise."""
    if len(q) == 0:
        return np.zeros((0, len(board_object_points()), 2))
    T_camera_target = np.linalg.inv(robot.fk_batch(q) @ T_FLANGE_CAMERA_TRUE) @ T_BASE_TARGET_TRUE
    p_target = board_object_points()
    p_camera = np.einsum("nij,mj->nmi", T_camera_target[:, :3, :3], p_target) + T_camera_target[:, None, :3, 3]
    uv = camera.project(p_camera.reshape(-1, 3)).reshape(len(q), -1, 2)
    if sigma > 0.0:
        uv = uv + rng.normal(0.0, sigma, size=uv.shape)
    return uv


def simulate_line(scenario: LineScenario) -> BoardSimulation:
    """Simulate the three phases of Lange & Hirzinger: Setup, joint states, board and line detections, truth.

    Timeline (robot clock, s), phases one after the other, each joined to the
    next by a quintic joint-space move (no images are sent while the camera
    does not see the line):

    1. board (``n_board_views`` > 0): views held 0.4 s, 0.6 s quintic moves
       between them, one image per view on the camera's frame grid nearest the
       middle of the hold (the robot is still while it is exposed);
    2. test motion (Sect. II-B): 2.5 s, perpendicular to the line at its midpoint;
    3. line following (Sect. II-C): ``laps`` rest-to-rest runs along the line.

    - Joint states at ``t0 + m / rate_hz``, ``seq = m``: the TRUE angles + white ``joint_noise``.
    - Camera frames at ``t0 + phase + k / fps``, the phase uniform in one frame period;
      camera stamp = exposure - ``time_offset``; per-topic consecutive ``seq``.
    - Line points: for each of ``line_rows`` rows, where the physical line
      crosses the row in the image of the true camera at
      ``T_base_flange(exposure) @ X @ Rz(da)``, + Gaussian ``pixel_sigma`` on ``u``;
      outliers as ``outlier_fraction`` says; an image with fewer than 2 points is not sent.
    - ``log_time_ns``: joint stamp + 0.5 ms, image exposure + 20 ms; sorted, Setup first.

    Parameters
    ----------
    scenario : LineScenario

    Returns
    -------
    BoardSimulation
        ``truth`` has the keys of the three-phase example log's truth (``T_flange_camera``,
        ``time_offset``, ``rotation_error``, ``scale_error``, ``distance_error_m``, ``height_m``, ``Ts``,
        ``camera_true``, ``T_base_target``, ``true_dh``, ``kinematics``, ``line``,
        ``line_plane_physical``, ``phases``, ``noise``, ``speed``, ``fps``, ``line_exposures``, ...) plus
        ``line_points`` (polyline of the physical line, (M, 3) base, about 1 cm
        apart), ``joint_offsets_true``, ``laps``, ``layout``, ``test_motion``,
        ``outlier_fraction``, ``n_outliers``, ``line_outliers`` ([seq, point index]
        pairs), ``q_true`` and ``board_exposures`` of the board views.

    Raises
    ------
    ValueError
        For a bad scenario field.
    EyesyncError
        When no reachable layout or board view is found.
    """
    scenario.validate()
    robot = ROBOTS[scenario.robot]
    camera = TABLE1_CAMERA
    X = T_FLANGE_CAMERA_TRUE
    T_camera_flange = np.linalg.inv(X)
    floor_z = LINE_PLANE_OFFSET
    # Independent streams: the motion stays the same when only noise settings change.
    (rng_board, rng_frames, rng_track, rng_joint, rng_board_pixel, rng_pixel, rng_outlier,
     rng_prior) = np.random.default_rng(scenario.seed).spawn(8)

    curve = line_layout(int(scenario.layout), float(scenario.line_length), max_turn_deg=float(scenario.max_turn_deg),
                        distance_error=float(scenario.distance_error), height=float(scenario.height))
    t0 = float(scenario.t0)
    frame_first = t0 + rng_frames.uniform(0.0, 1.0 / scenario.fps)
    lateral = (rng_track.uniform(1e-3, 3e-3), rng_track.uniform(0.5, 1.5), rng_track.uniform(-np.pi, np.pi))

    # Phase 1: static board views (pixel-error paper's setup, as simulate_board).
    n_views = int(scenario.n_board_views)
    hold_s, move_s = 0.4, 0.6
    segments = []  # (kind, t_start, t_end, data)
    phases: dict[str, list[float]] = {}
    q_views = np.zeros((0, 6))
    board_exposures = np.zeros(0)
    t = t0
    q_prev = None
    if n_views > 0:
        q_views = np.array(view_pool(robot, camera, T_BASE_TARGET_TRUE, X, n_views, rng_board))
        period = hold_s + move_s
        t_end = t0 + (n_views - 1) * period + hold_s
        segments.append(("board", t0, t_end, q_views))
        mid_hold = t0 + np.arange(n_views) * period + 0.5 * hold_s
        board_exposures = frame_first + np.round((mid_hold - frame_first) * scenario.fps) / scenario.fps
        phases["board"] = [t0, t_end]
        t, q_prev = t_end, q_views[-1]

    # Phases 2 and 3: camera paths, each solved with the TRUE robot through X^-1.
    paths = []
    if scenario.test_motion:
        paths.append(("test_motion", _test_motion_path(curve, scenario.height, scenario.test_amplitude)[0]))
    if scenario.line_following:
        paths.append(("line_following", _line_following_path(curve, scenario.height, scenario.speed,
                                                             int(scenario.laps), lateral)))
    tracked: dict[str, _Tracked] = {}
    for name, path in paths:
        T0 = path.T_base_camera(np.zeros(1))[0] @ T_camera_flange
        q_start = _solve_pose(robot, T0, floor_z)
        if q_prev is not None:
            q_start = _nearest_branch(q_start, q_prev)
            duration = max(0.8, 1.875 * float(np.max(np.abs(q_start - q_prev))) / TRANSITION_JOINT_RATE)
            segments.append(("move", t, t + duration, (q_prev, q_start)))
            t += duration
        tr = _track(robot, path, T_camera_flange, q_start, floor_z=floor_z, what=name)
        tracked[name] = tr
        segments.append((name, t, t + path.duration, tr))
        phases[name] = [t, t + path.duration]
        t, q_prev = t + path.duration, tr.q_end
    t_last = t

    # Joint samples: every sample belongs to the segment that contains it (segments share their ends).
    n_samples = int(np.floor((t_last - t0) * scenario.rate_hz + 1e-9)) + 1
    stamps = t0 + np.arange(n_samples) / scenario.rate_hz
    q_true = np.empty((n_samples, 6))
    starts = np.array([seg[1] for seg in segments])
    which = np.clip(np.searchsorted(starts, stamps, side="right") - 1, 0, len(segments) - 1)
    for i, (kind, ta, tb, data) in enumerate(segments):
        sel = which == i
        if not np.any(sel):
            continue
        if kind == "board":
            q_true[sel] = _hold_and_move(data, stamps[sel] - ta, hold_s, move_s)
        elif kind == "move":
            qa, qb = data
            q_true[sel] = qa + _quintic(np.clip((stamps[sel] - ta) / (tb - ta), 0.0, 1.0))[:, None] * (qb - qa)
        else:
            q_true[sel] = _joint_angles(robot, data, T_camera_flange, stamps[sel] - ta)
    position = q_true + (rng_joint.normal(0.0, scenario.joint_noise, size=q_true.shape)
                         if scenario.joint_noise > 0.0 else 0.0)

    # Line images: the TRUE pose at the exact exposure time, rendered through X Rz(da).
    rows_v = line_rows(camera, int(scenario.line_rows))
    T_flange_line_camera = X @ rot_z(scenario.rotation_error)
    line_exposures, line_points, line_sigma = [], [], []
    for name in ("test_motion", "line_following"):
        if name not in tracked:
            continue
        ta, tb = phases[name]
        exposures = _frame_times(ta, tb, frame_first, scenario.fps)
        q_exp = _joint_angles(robot, tracked[name], T_camera_flange, exposures - ta)
        T_base_line_camera = robot.fk_batch(q_exp) @ T_flange_line_camera
        for t_exp, T_bc in zip(exposures, T_base_line_camera):
            uv = _render_line(camera, T_bc, curve, rows_v)
            if len(uv) >= 2:
                line_exposures.append(float(t_exp))
                line_points.append(uv)
                line_sigma.append(scenario.pixel_sigma if name == "line_following" or scenario.test_pixel_sigma is None
                                  else scenario.test_pixel_sigma)

    # Noise on u only; gross outliers shifted 20-80 px, the sign flipped where it would leave the image.
    outliers = []
    for seq, uv in enumerate(line_points):
        if scenario.pixel_sigma > 0.0:  # a zero sigma still draws: the other frames' noise stays the same
            uv[:, 0] += rng_pixel.normal(0.0, line_sigma[seq], size=len(uv))
        if scenario.outlier_fraction > 0.0:
            hit = np.flatnonzero(rng_outlier.random(len(uv)) < scenario.outlier_fraction)
            shift = rng_outlier.uniform(20.0, 80.0, size=hit.size) * rng_outlier.choice([-1.0, 1.0], size=hit.size)
            u_new = uv[hit, 0] + shift
            leaves = (u_new < -0.5) | (u_new > camera.width - 0.5)
            uv[hit, 0] = np.where(leaves, uv[hit, 0] - shift, u_new)
            outliers.extend([seq, int(k)] for k in hit)

    board_corners = _board_corners(robot, q_views, camera, scenario.board_pixel_sigma, rng_board_pixel)

    setup = _setup(camera, scenario, rng_prior, scenario.pixel_sigma)
    messages = _joint_stream_messages(t0, scenario.rate_hz, position)
    messages += _target_messages(board_exposures, board_corners, scenario.time_offset)
    for seq, (exposure, uv) in enumerate(zip(line_exposures, line_points)):
        payload = {"stamp": exposure - scenario.time_offset, "seq": seq, "points": uv.tolist()}
        messages.append(("camera/line", round((exposure + IMAGE_LATENCY_S) * 1e9), payload))
    messages.sort(key=lambda msg: msg[1])  # stable: ties keep joint states first
    messages.insert(0, ("setup", round(t0 * 1e9) - round(JOINT_LATENCY_S * 1e9), setup))

    z_physical = curve.z
    truth = {
        "scenario": "line_following",
        "seed": int(scenario.seed),
        "T_flange_camera": X.tolist(),
        "time_offset": float(scenario.time_offset),
        "rotation_error": float(scenario.rotation_error),
        "scale_error": float(scenario.distance_error / scenario.height),
        "distance_error_m": float(scenario.distance_error),
        "height_m": float(scenario.height),
        "Ts": 1.0 / scenario.rate_hz,
        "camera_true": _camera_dict(camera),
        "T_base_target": T_BASE_TARGET_TRUE.tolist(),
        "true_dh": robot.to_dh(),
        "kinematics": scenario.robot,
        "line": curve.to_dict(),
        "line_plane_physical": {"normal": list(LINE_PLANE_NORMAL), "offset": float(z_physical)},
        "phases": phases,
        "noise": {"pixel_sigma": float(scenario.pixel_sigma), "board_pixel_sigma": float(scenario.board_pixel_sigma),
                  "joint_sigma": float(scenario.joint_noise),
                  "test_pixel_sigma": float(scenario.pixel_sigma if scenario.test_pixel_sigma is None
                                            else scenario.test_pixel_sigma)},
        "speed": float(scenario.speed),
        "fps": float(scenario.fps),
        "yaw_follow": True,
        "line_exposures": line_exposures,
        "line_points": curve.polyline().tolist(),
        "joint_offsets_true": _joint_offsets_true(robot),
        "laps": int(scenario.laps),
        "layout": int(scenario.layout),
        "line_rows": rows_v.tolist(),
        "test_motion": {"s_m": 0.5 * curve.length, "amplitude_m": float(scenario.test_amplitude)},
        "lateral_error": {"amplitude_m": lateral[0], "frequency_hz": lateral[1], "phase_rad": lateral[2]},
        "outlier_fraction": float(scenario.outlier_fraction),
        "n_outliers": len(outliers),
        "line_outliers": outliers,
        "q_true": q_views.tolist(),
        "board_exposures": board_exposures.tolist(),
    }
    return BoardSimulation(setup=setup, messages=messages, truth=truth)


# --- moving board --------------------------------------------------------------------


@dataclass
class MovingBoardScenario:
    """Parameters of a hand-eye run with the robot moving continuously in front of the board.

    Attributes
    ----------
    robot : str
        The TRUE kinematics ("nominal" or "table2").
    seed : int
        Seed of everything random.
    duration : float
        Length of the run (s); the robot starts and ends at rest (1 s ramps).
    time_offset : float
        Camera stamp = exposure time (robot clock) - ``time_offset`` (s).
    rate_hz : float
        Joint state rate (Hz).
    fps : float
        Camera frame rate (Hz), at a random phase to the joint samples.
    pixel_sigma : float
        1-sigma noise per corner coordinate (px).
    joint_noise : float
        1-sigma white noise on every streamed joint angle (rad).
    intrinsics_sigma : dict or None
        As in ``BoardScenario``.
    hand_eye_prior : bool
        Put a perturbed hand-eye prior in the Setup.
    t0 : float
        First joint state stamp (s).
    """

    robot: str = "nominal"
    seed: int = 0
    duration: float = 30.0
    time_offset: float = 0.010
    rate_hz: float = 250.0
    fps: float = 30.0
    pixel_sigma: float = 0.3
    joint_noise: float = 2e-5
    intrinsics_sigma: dict | None = None
    hand_eye_prior: bool = True
    t0: float = 100.0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.robot not in ROBOTS:
            raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {self.robot!r}")
        if not self.duration >= 3.0:
            raise ValueError(f"duration must be >= 3 s, got {self.duration!r}")
        for name in ("rate_hz", "fps"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("pixel_sigma", "joint_noise"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not np.isfinite(self.time_offset):
            raise ValueError(f"time_offset must be finite, got {self.time_offset!r}")
        if self.intrinsics_sigma is not None:
            for key, value in self.intrinsics_sigma.items():
                if key not in ("f", "c", "dist") or not float(value) >= 0.0:
                    raise ValueError(f"intrinsics_sigma[{key!r}] must be one of f, c, dist and >= 0, got {value!r}")


def _orbit_path(rng: np.random.Generator, duration: float) -> _CameraPath:
    """A smooth random camera path above the board, always looking at (near) its centre.

    Tilt from the board normal 12-32 deg, azimuth swinging up to +-100 deg about
    a random direction on the far side of the board, roll +-8-15 deg about the
    board's long side along the image x axis (the board fills most of the image
    at 0.46-0.54 m, so it has to stay aligned), each a sinusoid of a random 6-15 s
    period and phase; local time is warped by quintic 1 s ramps so the robot
    starts and ends at rest.
    """
    p_target = board_object_points()
    centre = T_BASE_TARGET_TRUE[:3, :3] @ p_target.mean(axis=0) + T_BASE_TARGET_TRUE[:3, 3]
    periods = rng.uniform(6.0, 15.0, size=6)
    phases = rng.uniform(-np.pi, np.pi, size=6)
    az_c = rng.uniform(np.deg2rad(-30.0), np.deg2rad(30.0))
    az_a = rng.uniform(np.deg2rad(60.0), np.deg2rad(100.0))
    roll_c = rng.choice([0.0, np.pi]) + rng.uniform(np.deg2rad(-5.0), np.deg2rad(5.0))
    roll_a = rng.uniform(np.deg2rad(8.0), np.deg2rad(15.0))
    ramp = 1.0

    def warp(tau: np.ndarray) -> np.ndarray:
        # Integral of a speed window rising and falling with quintic blends over `ramp`.
        up = np.clip(tau / ramp, 0.0, 1.0)
        down = np.clip((duration - tau) / ramp, 0.0, 1.0)
        S = lambda x: ramp * (2.5 * x**4 - 3.0 * x**5 + x**6)  # noqa: E731
        return np.where(tau < ramp, S(up), np.where(duration - tau < ramp, (duration - ramp) - S(down),
                                                     S(1.0) + (tau - ramp)))

    def T_base_camera(tau: np.ndarray) -> np.ndarray:
        w = 2.0 * np.pi * warp(np.asarray(tau, dtype=float))[:, None] / periods + phases  # (N, 6)
        tilt = np.deg2rad(22.0) + np.deg2rad(10.0) * np.sin(w[:, 0])
        azimuth = az_c + az_a * np.sin(w[:, 1])
        roll = roll_c + roll_a * np.sin(w[:, 2])
        distance = 0.50 + 0.04 * np.sin(w[:, 3])
        direction = np.column_stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
        p_eye = centre + distance[:, None] * direction  # above the board face (base z up)
        p_aim = centre + 0.015 * np.column_stack([np.sin(w[:, 4]), np.sin(w[:, 5]), np.zeros(len(w))])
        T = np.zeros((len(w), 4, 4))
        T[:, :3, :3] = look_at(p_eye, p_aim, T_BASE_TARGET_TRUE[:3, 0], roll)
        T[:, :3, 3] = p_eye
        T[:, 3, 3] = 1.0
        return T

    return _CameraPath(float(duration), T_base_camera)


def simulate_moving_board(scenario: MovingBoardScenario) -> BoardSimulation:
    """Simulate a hand-eye run with the camera moving continuously above the board.

    The camera path (:func:`_orbit_path`) is solved with the TRUE robot through
    ``X^-1`` at every joint sample and every exposure; a path that leaves the
    joint limits, comes near a singularity or brings a link within 5 cm of the
    table is redrawn. Images at ``t0 + phase + k / fps``; an image in which any
    corner is less than 10 px inside the image (noise-free) is not sent.

    - Joint states at ``t0 + m / rate_hz``: TRUE angles + white ``joint_noise``.
    - Corners: the true chain ``T_base_flange(exposure) @ X`` and camera, + ``pixel_sigma``.
    - Camera stamp = exposure - ``time_offset``; ``log_time_ns`` as :func:`simulate_line`.

    Returns
    -------
    BoardSimulation
        ``truth`` has the board truth's keys (``q_true``, ``exposure_time`` per sent
        image, ...) with ``"scenario": "handeye_moving"`` and ``time_offset``.

    Raises
    ------
    ValueError
        For a bad scenario field.
    EyesyncError
        When no reachable path is drawn in 20 tries.
    """
    scenario.validate()
    robot = ROBOTS[scenario.robot]
    camera = TABLE1_CAMERA
    X = T_FLANGE_CAMERA_TRUE
    T_camera_flange = np.linalg.inv(X)
    floor_z = float(T_BASE_TARGET_TRUE[2, 3])
    rng_path, rng_frames, rng_joint, rng_pixel, rng_prior = np.random.default_rng(scenario.seed).spawn(5)

    tracked = None
    for _ in range(20):
        path = _orbit_path(rng_path, float(scenario.duration))
        try:
            T0 = path.T_base_camera(np.zeros(1))[0] @ T_camera_flange
            tracked = _track(robot, path, T_camera_flange, _solve_pose(robot, T0, floor_z), floor_z=floor_z,
                             what="moving board")
            break
        except EyesyncError:
            continue
    if tracked is None:
        raise EyesyncError("simulate_moving_board drew no reachable camera path in 20 tries")

    t0 = float(scenario.t0)
    n_samples = int(np.floor(scenario.duration * scenario.rate_hz + 1e-9)) + 1
    tau = np.arange(n_samples) / scenario.rate_hz
    q_true = _joint_angles(robot, tracked, T_camera_flange, tau)
    position = q_true + (rng_joint.normal(0.0, scenario.joint_noise, size=q_true.shape)
                         if scenario.joint_noise > 0.0 else 0.0)

    exposures = _frame_times(t0, t0 + scenario.duration, t0 + rng_frames.uniform(0.0, 1.0 / scenario.fps),
                             scenario.fps)
    q_exp = _joint_angles(robot, tracked, T_camera_flange, exposures - t0)
    corners = _board_corners(robot, q_exp, camera, 0.0, rng_pixel)
    visible = np.array([np.all(camera.in_image(c, margin=10.0)) for c in corners])
    exposures, q_exp, corners = exposures[visible], q_exp[visible], corners[visible]
    if scenario.pixel_sigma > 0.0:
        corners = corners + rng_pixel.normal(0.0, scenario.pixel_sigma, size=corners.shape)

    setup = _setup(camera, scenario, rng_prior, scenario.pixel_sigma)
    messages = _joint_stream_messages(t0, scenario.rate_hz, position)
    messages += _target_messages(exposures, corners, scenario.time_offset)
    messages.sort(key=lambda msg: msg[1])
    messages.insert(0, ("setup", round(t0 * 1e9) - round(JOINT_LATENCY_S * 1e9), setup))

    n = len(exposures)
    truth = {
        "scenario": "handeye_moving",
        "seed": int(scenario.seed),
        "T_flange_camera": X.tolist(),
        "T_base_target": T_BASE_TARGET_TRUE.tolist(),
        "time_offset": float(scenario.time_offset),
        "camera_true": _camera_dict(camera),
        "true_dh": robot.to_dh(),
        "kinematics": scenario.robot,
        "eta": n,
        "pool_idx": list(range(n)),
        "q_true": q_exp.tolist(),
        "q_reported": q_exp.tolist(),  # no bias: the stream reports the true angles (+ white noise)
        "mu_A_deg": 0.0,
        "delta_B_px": float(scenario.pixel_sigma),
        "joint_offsets_true": _joint_offsets_true(robot),
        "joint_bias": np.zeros((n, 6)).tolist(),
        "exposure_time": exposures.tolist(),
        "Ts": 1.0 / scenario.rate_hz,
        "fps": float(scenario.fps),
        "duration": float(scenario.duration),
        "noise": {"pixel_sigma": float(scenario.pixel_sigma), "joint_sigma": float(scenario.joint_noise)},
    }
    return BoardSimulation(setup=setup, messages=messages, truth=truth)
