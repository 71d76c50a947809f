"""Synthetic board-calibration scenario: static views of a checkerboard from a flange camera.

The scene is the pixel-error paper's theoretical setup (Section 3.1): a KUKA KR6
R900 sixx (Table 2) carries the 3CCD Jai camera of Table 1 and looks at a 7x9
checkerboard of 25 mm squares from ``eta`` positions. The robot holds still at
each view while one image is exposed, and moves between views along a smooth
joint-space path. Errors are the paper's:

- ``delta_A``: a bias on all six reported joint angles, drawn per view and joint
  from ``N(mu_A, 0.05 mu_A)`` in degrees (Section 3.1);
- ``delta_B``: Gaussian pixel noise on every detected corner (Section 3.1);

plus what a live feed adds on top: white noise on every streamed joint sample,
a camera clock offset (contract: a camera message stamped ``t`` was exposed at
robot time ``t + time_offset``) and, optionally, the Table 2 kinematic errors
(the true robot differs from the nominal DH the Setup publishes).

Frames follow the contract: ``T_a_b`` is the pose of b in a, ``p_a = T_a_b @ p_b``;
``camera`` is the OpenCV optical frame. Everything here is pure numpy on top of
``factors``: no file I/O, no global random state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from eyesync.factors.camera import Camera, look_at
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import KR6_R900_NOMINAL, ROBOTS, Robot
from eyesync.factors.line_factor import rot_z

# --- the fixed scene (that of the contract's 10-view example log, board_10views) ---

BOARD_COLS = 8
"""Inner corners along the target's x axis (9 squares)."""
BOARD_ROWS = 6
"""Inner corners along the target's y axis (7 squares)."""
BOARD_SQUARE_M = 0.025
"""Side of one square (m)."""


def board_object_points(cols: int = BOARD_COLS, rows: int = BOARD_ROWS, square_m: float = BOARD_SQUARE_M) -> np.ndarray:
    """Inner corners of the checkerboard in the target frame.

    Returns
    -------
    p_target : ndarray, shape (cols * rows, 3)
        Corner ``j`` is ``(square * (j % cols), square * (j // cols), 0)`` (m):
        rows along x first, the board face in the target's z = 0 plane.
    """
    j = np.arange(cols * rows)
    return np.column_stack([square_m * (j % cols), square_m * (j // cols), np.zeros(j.size)])


def _table1_camera() -> Camera:
    # Table 1: 1392 x 1040 px, f = 12 mm with 4.65 um pixels; mild distortion.
    f_px = 12e-3 / 4.65e-6
    K = np.array([[f_px, 0.0, 697.3], [0.0, f_px, 518.2], [0.0, 0.0, 1.0]])
    return Camera(1392, 1040, K, np.array([-0.08, 0.12, 1e-4, 1e-4]))


TABLE1_CAMERA = _table1_camera()
"""The true camera (pixel-error paper, Table 1)."""


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _flip_z() -> np.ndarray:
    """Rotation by pi about x: the optical axis along the flange's -z."""
    return np.diag([1.0, -1.0, -1.0])


# Camera looking along the flange's -z, tilted by a few degrees, 88 mm in front of it.
T_FLANGE_CAMERA_TRUE = _pose(
    _flip_z() @ cv2.Rodrigues(np.deg2rad([2.0, -3.0, 1.5]))[0],
    np.array([0.045, -0.012, -0.088]),
)
"""True hand-eye ``X``: camera pose in the flange frame, shape (4, 4)."""


def _board_pose() -> np.ndarray:
    # Board face up (its z points down, into the table), yawed by 8 deg, centred
    # 0.42 m in front of the base and 0.45 m below it.
    R = rot_z(np.deg2rad(8.0))[:3, :3] @ _flip_z()
    centre_target = board_object_points().mean(axis=0)
    return _pose(R, np.array([0.42, 0.0, -0.45]) - R @ centre_target)


T_BASE_TARGET_TRUE = _board_pose()
"""True board pose in the base frame, shape (4, 4)."""

JOINT_LATENCY_S = 0.5e-3
"""Joint state receipt time minus its stamp (s)."""
IMAGE_LATENCY_S = 35e-3
"""Image receipt time minus its exposure (s, robot clock): images arrive after
the joint states that bracket their exposure."""

JOINT_LIMIT_RAD = np.deg2rad(170.0)
MIN_SINGULAR_VALUE = 0.02
IMAGE_MARGIN_PX = 20.0


# --- scenario ----------------------------------------------------------------------


@dataclass
class BoardScenario:
    """Parameters of one board-calibration run.

    Attributes
    ----------
    robot : str
        The TRUE kinematics, a key of ``factors.kinematics.ROBOTS`` ("nominal" or
        "table2"). The Setup always publishes the nominal DH.
    n_views : int
        Number of board views ``eta``.
    pixel_sigma : float
        ``delta_B``: 1-sigma Gaussian noise per corner coordinate (px).
    mu_A_deg : float
        ``mu_A``: the per-view, per-joint bias of the reported angles is drawn from
        ``N(mu_A, 0.05 |mu_A|)`` (deg), Section 3.1.
    joint_noise : float
        1-sigma white noise on every streamed joint sample (rad).
    time_offset : float
        Camera stamp = exposure time (robot clock) - ``time_offset`` (s).
    rate_hz : float
        Joint state rate (Hz).
    hold_s : float
        Time the robot holds still at each view (s); the image is exposed mid-hold.
    move_s : float
        Duration of the quintic joint-space move between views (s).
    intrinsics_sigma : dict or None
        ``{"f": px, "c": px, "dist": unitless}``. If given, the Setup's camera
        carries it as ``"sigma"`` and its intrinsics are the truth perturbed by a
        draw from those sigmas; otherwise the Setup's camera is the truth.
    hand_eye_prior : bool
        Put a ``hand_eye_prior`` (sigma_rot 0.05 rad, sigma_trans 0.01 m, the
        truth perturbed by a draw from those sigmas) in the Setup.
    seed : int
        Seed of everything random.
    t0 : float
        First joint state stamp (s).
    q_views : array-like, shape (n_views, 6), or None
        The views' true joint angles (rad), e.g. planned ones (``eyesync plan``); ``None``: drawn
        by ``view_pool``.
    """

    robot: str = "nominal"
    n_views: int = 10
    pixel_sigma: float = 0.5
    mu_A_deg: float = 0.0
    joint_noise: float = 0.0
    time_offset: float = 0.0
    rate_hz: float = 250.0
    hold_s: float = 0.4
    move_s: float = 0.6
    intrinsics_sigma: dict | None = None
    hand_eye_prior: bool = True
    seed: int = 0
    t0: float = 100.0
    q_views: np.ndarray | None = None

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.robot not in ROBOTS:
            raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {self.robot!r}")
        if int(self.n_views) != self.n_views or self.n_views < 1:
            raise ValueError(f"n_views must be a positive integer, got {self.n_views!r}")
        for name in ("pixel_sigma", "joint_noise", "move_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("rate_hz", "hold_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.intrinsics_sigma is not None:
            for key, value in self.intrinsics_sigma.items():
                if key not in ("f", "c", "dist") or not float(value) >= 0.0:
                    raise ValueError(f"intrinsics_sigma[{key!r}] must be one of f, c, dist and >= 0, got {value!r}")


@dataclass
class BoardSimulation:
    """Output of :func:`simulate_board`.

    Attributes
    ----------
    setup : dict
        The contract's Setup JSON object.
    messages : list of (str, int, dict)
        ``(topic, log_time_ns, payload)`` in receipt order, ``setup`` first, then
        ``joint_states`` and ``camera/target`` interleaved.
    truth : dict
        What the estimator should find: ``scenario``, ``T_flange_camera``, ``T_base_target``,
        ``time_offset``, ``camera_true`` (``width``, ``height``, ``K``, ``dist``), ``true_dh``,
        ``kinematics``, ``q_true`` and the like (the keys of the example logs' truth files), plus ``q_reported``,
        ``joint_offsets_true``, ``joint_bias`` and ``exposure_time``.
    """

    setup: dict
    messages: list[tuple[str, int, dict]] = field(default_factory=list)
    truth: dict = field(default_factory=dict)


# --- view pool -----------------------------------------------------------------------


def _resolve_robot(scenario_or_robot) -> Robot:
    if isinstance(scenario_or_robot, Robot):
        return scenario_or_robot
    if isinstance(scenario_or_robot, BoardScenario):
        return ROBOTS[scenario_or_robot.robot]
    if isinstance(scenario_or_robot, str) and scenario_or_robot in ROBOTS:
        return ROBOTS[scenario_or_robot]
    raise ValueError(f"scenario_or_robot must be a Robot, a BoardScenario or one of {sorted(ROBOTS)}, got {scenario_or_robot!r}")


def _wrap(q: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi): every joint is revolute, so FK is unchanged."""
    return (q + np.pi) % (2.0 * np.pi) - np.pi


def _rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle (rad) of ``Ra^T Rb``: scipy's SO(3) log, sound near 0 and pi (an arccos of the trace is not)."""
    return float(Rotation.from_matrix(Ra.T @ Rb, assume_valid=True).magnitude())


def _sample_camera_pose(rng: np.random.Generator, p_target: np.ndarray) -> np.ndarray:
    """A camera pose ``T_target_camera`` looking at the board from above its face."""
    centre = p_target.mean(axis=0)
    tilt = np.deg2rad(rng.uniform(10.0, 40.0))  # from the board normal
    azimuth = rng.uniform(-np.pi, np.pi)
    distance = rng.uniform(0.25, 0.5)
    roll = rng.uniform(-np.pi, np.pi)
    # The camera side of the board is the target's -z (the target z points into the table).
    direction = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
    p_eye = centre + distance * direction
    # Aim a little off the centre so the board is not always in the middle of the image.
    p_aim = centre + np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), 0.0])
    return _pose(look_at(p_eye, p_aim, np.array([1.0, 0.0, 0.0]), roll), p_eye)


def _corners_visible(camera: Camera, T_camera_target: np.ndarray, p_target: np.ndarray) -> bool:
    p_camera = p_target @ T_camera_target[:3, :3].T + T_camera_target[:3, 3]
    if np.any(p_camera[:, 2] <= 0.05):
        return False
    return bool(np.all(camera.in_image(camera.project(p_camera), margin=IMAGE_MARGIN_PX)))


def view_pool(
    scenario_or_robot,
    camera: Camera,
    T_base_target: np.ndarray,
    T_flange_camera: np.ndarray,
    n: int,
    rng: np.random.Generator,
    *,
    p_target: np.ndarray | None = None,
    max_ik_tries: int = 400,
    min_separation_deg: float = 5.0,
) -> list[np.ndarray]:
    """Reachable, well-conditioned joint configurations that see the whole board.

    Camera poses are drawn around the board (tilt 10-40 deg from its normal, any
    azimuth, any roll about the optical axis, 0.25-0.5 m from its centre); those
    that see every corner at least 20 px inside the image, in front of the camera,
    are solved by IK with the given (true) robot. A solution is kept if, wrapped to
    [-pi, pi), every joint is within +-170 deg, the smallest singular value of the
    flange Jacobian exceeds 0.02 (away from singularities), every link frame stays
    above the board plane, and the camera orientation differs by at least
    ``min_separation_deg`` from every view already kept.

    Parameters
    ----------
    scenario_or_robot : Robot, BoardScenario or str
        The robot that has to reach the views (for a scenario: its TRUE robot).
    camera : Camera
        The true camera.
    T_base_target : ndarray, shape (4, 4)
        Board pose in the base frame.
    T_flange_camera : ndarray, shape (4, 4)
        Camera pose in the flange frame (hand-eye ``X``).
    n : int
        Number of views wanted.
    rng : numpy.random.Generator
        Source of randomness; the result is a function of its state.
    p_target : ndarray, shape (N, 3), optional
        Board points in the target frame (m); the 48 corners by default.
    max_ik_tries : int
        At most this many candidate poses are handed to IK.
    min_separation_deg : float
        Smallest relative rotation between two kept camera orientations (deg).

    Returns
    -------
    list of ndarray, each shape (6,)
        Joint angles (rad), in the order found.

    Raises
    ------
    EyesyncError
        When ``n`` views are not found within ``max_ik_tries`` IK attempts.
    """
    robot = _resolve_robot(scenario_or_robot)
    p_target = board_object_points() if p_target is None else np.asarray(p_target, dtype=float)
    T_camera_flange = np.linalg.inv(T_flange_camera)
    board_height = T_base_target[2, 3]
    views: list[np.ndarray] = []
    R_base_cameras: list[np.ndarray] = []
    ik_tries = 0
    # Visibility is cheap (no IK), so candidates that fail it do not count as tries.
    for _ in range(100 * max_ik_tries):
        if len(views) >= n or ik_tries >= max_ik_tries:
            break
        T_target_camera = _sample_camera_pose(rng, p_target)
        if not _corners_visible(camera, np.linalg.inv(T_target_camera), p_target):
            continue
        T_base_camera = T_base_target @ T_target_camera
        R_bc = T_base_camera[:3, :3]
        if any(_rotation_angle(R_bc, R) < np.deg2rad(min_separation_deg) for R in R_base_cameras):
            continue
        T_base_flange = T_base_camera @ T_camera_flange
        ik_tries += 1
        q = _solve_view(robot, T_base_flange, board_height)
        if q is not None:
            views.append(q)
            R_base_cameras.append(R_bc)
    if len(views) < n:
        raise EyesyncError(f"view_pool found {len(views)} of {n} reachable board views in {ik_tries} IK tries")
    return views


def _solve_view(robot: Robot, T_base_flange: np.ndarray, board_height: float) -> np.ndarray | None:
    """IK from elbow-up, wrist-down seeds; ``None`` if no seed gives an acceptable solution."""
    p = T_base_flange[:3, 3]
    q1 = np.arctan2(p[1], p[0])
    # Elbow up, wrist bent down towards the table (the example's configurations).
    for q4 in (0.0, np.pi / 2, -np.pi / 2):
        seed = np.array([q1, 1.5, -2.0, q4, -1.2, 0.0])
        q = robot.ik(T_base_flange, seed, tol=1e-8, max_iter=60)
        if q is None:
            continue
        q = _wrap(q)
        if np.any(np.abs(q) >= JOINT_LIMIT_RAD):
            continue
        _, J = robot.flange_jacobian(q)
        if np.linalg.svd(J, compute_uv=False)[-1] <= MIN_SINGULAR_VALUE:
            continue
        if min(T[2, 3] for T in robot.link_transforms(q)) <= board_height + 0.05:
            continue
        return q
    return None


# --- trajectory --------------------------------------------------------------------


def _quintic(tau: np.ndarray) -> np.ndarray:
    """Rest-to-rest blend s(tau), s(0) = 0, s(1) = 1, zero velocity and acceleration at both ends."""
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def _hold_and_move(values: np.ndarray, t_rel: np.ndarray, hold_s: float, move_s: float) -> np.ndarray:
    """Piecewise hold / quintic move through ``values`` (n, 6) at times ``t_rel`` (M,) since t0: shape (M, 6)."""
    period = hold_s + move_s
    n = len(values)
    k = np.clip(np.floor(t_rel / period).astype(int), 0, n - 1)
    phase = t_rel - k * period
    moving = (phase > hold_s) & (k < n - 1)
    tau = np.zeros_like(t_rel)
    if move_s > 0.0:
        tau[moving] = np.clip((phase[moving] - hold_s) / move_s, 0.0, 1.0)
    s = _quintic(tau)[:, None]
    k_next = np.minimum(k + 1, n - 1)
    return values[k] + s * (values[k_next] - values[k])


# --- simulation --------------------------------------------------------------------


def _perturbed_hand_eye(T_flange_camera: np.ndarray, sigma_rot: float, sigma_trans: float, rng: np.random.Generator) -> np.ndarray:
    """The truth moved by a Gaussian draw: rotation in the flange frame (rad), translation (m)."""
    w = rng.normal(0.0, sigma_rot, 3)
    v = rng.normal(0.0, sigma_trans, 3)
    T = T_flange_camera.copy()
    T[:3, :3] = cv2.Rodrigues(w)[0] @ T_flange_camera[:3, :3]
    T[:3, 3] = T_flange_camera[:3, 3] + v
    return T


def _camera_dict(camera: Camera) -> dict:
    return {"width": camera.width, "height": camera.height, "K": camera.K.tolist(), "dist": camera.dist.tolist()}


def _setup_camera(camera: Camera, intrinsics_sigma: dict | None, rng: np.random.Generator) -> dict:
    if intrinsics_sigma is None:
        return _camera_dict(camera)
    sigma = {k: float(v) for k, v in intrinsics_sigma.items()}
    nd = len(camera.dist)
    sigma_theta = np.array([sigma.get("f", 0.0)] * 2 + [sigma.get("c", 0.0)] * 2 + [sigma.get("dist", 0.0)] * nd)
    theta = camera.theta + sigma_theta * rng.standard_normal(sigma_theta.size)
    out = _camera_dict(camera.with_theta(theta))
    out["sigma"] = sigma
    return out


def simulate_board(scenario: BoardScenario) -> BoardSimulation:
    """Simulate a board-calibration run: Setup, joint states, board detections and truth.

    Timeline (robot clock, s): view ``k`` is held from ``t0 + k (hold_s + move_s)``
    for ``hold_s`` and exposed in the middle of the hold; between views the true
    joints follow a quintic rest-to-rest path. Joint states are stamped
    ``t0 + m / rate_hz``, ``seq = m``, from ``t0`` to the end of the last hold.

    - Reported joint angles = true angles + the view's bias ``delta_A`` (blended
      with the same quintic during moves) + white noise ``joint_noise``.
    - Corners = projection of the board corners by the TRUE robot at the TRUE
      angles, the true ``X``, board pose and camera, + Gaussian ``delta_B``.
    - Camera stamp = exposure - ``time_offset``.
    - ``log_time_ns``: joint stamp + 0.5 ms; image exposure + 35 ms.

    Parameters
    ----------
    scenario : BoardScenario

    Returns
    -------
    BoardSimulation

    Raises
    ------
    ValueError
        For a bad scenario field.
    EyesyncError
        When the view pool cannot be filled.
    """
    scenario.validate()
    true_robot = ROBOTS[scenario.robot]
    camera = TABLE1_CAMERA
    X = T_FLANGE_CAMERA_TRUE
    T_base_target = T_BASE_TARGET_TRUE
    p_target = board_object_points()
    n = int(scenario.n_views)

    # Independent streams: the views stay the same when only noise settings change.
    rng_pool, rng_bias, rng_joint, rng_pixel, rng_prior = np.random.default_rng(scenario.seed).spawn(5)

    q_true = (np.array(view_pool(true_robot, camera, T_base_target, X, n, rng_pool, p_target=p_target))
              if scenario.q_views is None else np.asarray(scenario.q_views, dtype=float).reshape(n, 6))

    # Section 3.1: delta_A ~ N(mu_A, sigma_A = 0.05 mu_A) deg on all six joints, per view.
    mu_A = scenario.mu_A_deg
    bias = np.deg2rad(rng_bias.normal(mu_A, 0.05 * abs(mu_A), size=(n, 6)))
    q_reported = q_true + bias

    period = scenario.hold_s + scenario.move_s
    exposure_rel = np.arange(n) * period + 0.5 * scenario.hold_s
    end_rel = (n - 1) * period + scenario.hold_s
    m = np.arange(int(np.floor(end_rel * scenario.rate_hz + 1e-9)) + 1)
    t_rel = m / scenario.rate_hz
    position = _hold_and_move(q_true, t_rel, scenario.hold_s, scenario.move_s)
    position += _hold_and_move(bias, t_rel, scenario.hold_s, scenario.move_s)
    if scenario.joint_noise > 0.0:
        position += rng_joint.normal(0.0, scenario.joint_noise, size=position.shape)

    # Pixel-error paper eq. (13): corners seen through the true chain base -> flange -> camera.
    corners = []
    for q in q_true:
        T_camera_target = np.linalg.inv(true_robot.fk(q) @ X) @ T_base_target
        p_camera = p_target @ T_camera_target[:3, :3].T + T_camera_target[:3, 3]
        uv = camera.project(p_camera)
        if scenario.pixel_sigma > 0.0:
            uv = uv + rng_pixel.normal(0.0, scenario.pixel_sigma, size=uv.shape)
        corners.append(uv)

    setup = {
        "robot": {"dh": KR6_R900_NOMINAL.to_dh()},
        "camera": _setup_camera(camera, scenario.intrinsics_sigma, rng_prior),
        "line_plane": {"normal": [0.0, 0.0, 1.0], "offset": float(T_base_target[2, 3])},
        "joint_sigma": float(max(scenario.joint_noise, np.deg2rad(0.05 * abs(mu_A)), 1e-6)),
        "pixel_sigma": float(max(scenario.pixel_sigma, 0.05)),
    }
    if scenario.hand_eye_prior:
        sigma_rot, sigma_trans = 0.05, 0.01
        setup["hand_eye_prior"] = {
            "T_flange_camera": _perturbed_hand_eye(X, sigma_rot, sigma_trans, rng_prior).tolist(),
            "sigma_rot": sigma_rot,
            "sigma_trans": sigma_trans,
        }

    t0 = scenario.t0
    t0_ns = round(t0 * 1e9)
    messages: list[tuple[str, int, dict]] = []
    for mi, pos in zip(m, position):
        stamp = t0 + mi / scenario.rate_hz
        messages.append(("joint_states", round(stamp * 1e9) + round(JOINT_LATENCY_S * 1e9), {"stamp": stamp, "seq": int(mi), "position": pos.tolist()}))
    object_points = p_target.tolist()
    for k in range(n):
        exposure = t0 + exposure_rel[k]
        stamp = exposure - scenario.time_offset
        payload = {"stamp": stamp, "seq": k, "corners": corners[k].tolist(), "object_points": object_points}
        messages.append(("camera/target", round((exposure + IMAGE_LATENCY_S) * 1e9), payload))
    messages.sort(key=lambda msg: msg[1])  # stable: ties keep joint states first
    messages.insert(0, ("setup", t0_ns - round(JOINT_LATENCY_S * 1e9), setup))

    nominal_offsets = np.array([l.theta_offset for l in KR6_R900_NOMINAL.links])
    true_offsets = np.array([l.theta_offset for l in true_robot.links])
    truth = {
        "scenario": "handeye_static",
        "T_flange_camera": X.tolist(),
        "T_base_target": T_base_target.tolist(),
        "time_offset": float(scenario.time_offset),
        "time_offset_note": "static poses: not observable",
        "camera_true": _camera_dict(camera),
        "true_dh": true_robot.to_dh(),
        "kinematics": scenario.robot,
        "eta": n,
        "pool_idx": list(range(n)),  # the pool is drawn to size: every view is used
        "q_true": q_true.tolist(),
        "q_reported": q_reported.tolist(),
        "mu_A_deg": float(mu_A),
        "delta_B_px": float(scenario.pixel_sigma),
        "joint_offsets_true": (true_offsets - nominal_offsets).tolist(),
        "joint_bias": bias.tolist(),
        "exposure_time": (t0 + exposure_rel).tolist(),
    }
    return BoardSimulation(setup=setup, messages=messages, truth=truth)
