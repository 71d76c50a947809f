"""A simulated robot cell in PyBullet: a KR6 R900 with a flange camera, a checkerboard and a cable on a table.

The board is a chessboard of boxes, or (``CellConfig.board = "charuco"``) an
OpenCV ChArUco board image textured onto a plate of the same size.

The cell renders camera images for :mod:`clients.sim_cell.detectors` and knows
the truth those detections should match. It reuses the synthetic data's scene
(``simdata.board``, ``simdata.line``): the same board pose and design, the same
cable layouts, the same nominal line plane, the same hand-eye, and the
Table-1 camera scaled down for rendering speed. Errors injected, each a
:class:`CellConfig` field, as the contract defines them:

- the TRUE kinematics (``robot``: "nominal" or "table2"); the Setup publishes the nominal DH;
- the TRUE hand-eye ``X_true`` = the nominal (Setup prior) one moved by a few mm / mrad;
- ``table_offset_z``: the table, and the cable on it, lie this far below the
  nominal ``line_plane``, so that ``dz = table_offset_z / h`` for a camera ``h``
  above the nominal plane looking straight down (:meth:`SimCell.truth`);
- ``rotation_error`` (``da``): line images are rendered from
  ``T_base_flange @ X_true @ Rz(da)``, board images from ``T_base_flange @ X_true``;
- optionally a Setup camera prior that differs from the true intrinsics.

PyBullet renders an ideal pinhole: the true camera has no lens distortion.

Frames follow the contract: ``T_a_b`` is the pose of b in a; ``camera`` is the
OpenCV optical frame; the PyBullet world frame is the robot's base frame.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import cv2
import numpy as np
import pybullet as pb

from eyesync.clients.sim_cell.detectors import (
    BOARD_BORDER_SQUARES,
    BOARD_MARKER_RADIUS_SQUARES,
    BOARD_MARKER_SQUARES,
    board_object_points,
)
from eyesync.clients.sim_cell.urdf import FLANGE_LINK_INDEX, write_robot_urdf
from eyesync.factors.camera import Camera, look_at
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import KR6_R900_NOMINAL, ROBOTS
from eyesync.factors.line_factor import rot_z
from eyesync.simdata.board import (
    BOARD_COLS,
    BOARD_ROWS,
    BOARD_SQUARE_M,
    T_BASE_TARGET_TRUE,
    T_FLANGE_CAMERA_TRUE,
    TABLE1_CAMERA,
    _rotation_angle,
    _solve_view,
)
from eyesync.simdata.line import (
    LINE_PLANE_NORMAL,
    LINE_PLANE_OFFSET,
    _downward_camera,
    _render_line,
    line_layout,
)

CABLE_KNOT_STEP = 5
"""The cable mesh uses every 5th knot of the layout's dense polyline (1 mm apart; chord error < 1 um)."""
_TAPE_LIFT_M = 5e-5  # cable surface above the table top: no depth fighting, and side faces too low to see
_BOARD_THICKNESS_M = 0.010
_MARKER_LIFT_M = 1e-4  # the disc lies on the white border (its exact height does not matter)
# Grey levels (0-1) of the materials: dark cable and tiles, light table and board.
_TABLE_GREY, _CABLE_GREY, _WHITE_GREY, _BLACK_GREY = 0.78, 0.08, 0.95, 0.06
BOARD_KINDS = ("chessboard", "charuco")
CHARUCO_DICTIONARY = "DICT_4X4_50"
"""ArUco dictionary of the cell's ChArUco board: 4 x 4 bits, the largest bits for a given marker size."""
CHARUCO_MARKER_M = 0.019
"""Side of a ChArUco marker (m) in the cell's 25 mm squares."""
_TEXTURE_PX_PER_SQUARE = 100  # texels per square of the ChArUco texture: 0.25 mm, about a quarter of an image pixel


def scaled_camera(camera: Camera, scale: float) -> Camera:
    """``camera`` resampled by ``scale`` (pixel centres kept: ``u' = scale (u + 0.5) - 0.5``); distortion dropped.

    Width and height are rounded; ``K`` (3, 3) is scaled exactly.
    """
    K = np.asarray(camera.K, dtype=float)
    Ks = np.array([[scale * K[0, 0], scale * K[0, 1], scale * (K[0, 2] + 0.5) - 0.5],
                   [0.0, scale * K[1, 1], scale * (K[1, 2] + 0.5) - 0.5],
                   [0.0, 0.0, 1.0]])
    return Camera(round(scale * camera.width), round(scale * camera.height), Ks, np.zeros(4))


def gl_projection(camera: Camera, near: float, far: float) -> np.ndarray:
    """OpenGL projection matrix (4, 4) under which TinyRenderer draws exactly ``camera``'s pinhole.

    It maps the OpenGL eye frame (x right, y up, z backward) to clip coordinates.
    TinyRenderer maps NDC [-1, 1] onto [0, W] x [0, H], samples column ``i`` at
    viewport x = i and stores its image bottom-up, so row ``r`` is sampled at
    viewport y = H - 1 - r (measured: with pixel centres at half-integers instead,
    board corners came out shifted by (+0.5, -0.5) px). So for the pixel ``(u, v)``
    of the contract's convention ((0, 0) the centre of the top-left pixel) to be
    ``K @ p_camera``: ``x_ndc = 2 u / W - 1`` and ``y_ndc = 1 - 2 (v + 1) / H``.
    """
    W, H = camera.width, camera.height
    fx, s, cx = camera.K[0]
    fy, cy = camera.K[1, 1], camera.K[1, 2]
    P = np.zeros((4, 4))
    # x_clip = x_ndc w_clip with w_clip = -z_eye = Z, and X = x_eye, Y = -y_eye.
    P[0, 0], P[0, 1], P[0, 2] = 2.0 * fx / W, -2.0 * s / W, 1.0 - 2.0 * cx / W
    P[1, 1], P[1, 2] = 2.0 * fy / H, 2.0 * (cy + 1.0) / H - 1.0
    P[2, 2], P[2, 3] = -(far + near) / (far - near), -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P


# OpenCV optical frame -> OpenGL eye frame: y and z flipped.
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _rotvec_pose(rotvec, trans, T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation turned by ``rotvec`` (rad, in the frame ``T`` is expressed in) and ``trans`` (m) added."""
    out = T.copy()
    out[:3, :3] = cv2.Rodrigues(np.asarray(rotvec, dtype=float))[0] @ T[:3, :3]
    out[:3, 3] = T[:3, 3] + np.asarray(trans, dtype=float)
    return out


def _translation(t) -> np.ndarray:
    """The pose (4, 4) that moves by ``t`` (m, (3,))."""
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _quat_xyzw(R: np.ndarray) -> list[float]:
    """PyBullet quaternion ``[x, y, z, w]`` of a rotation matrix (3, 3)."""
    w = np.sqrt(max(0.0, 1.0 + np.trace(R))) / 2.0
    if w > 1e-3:
        return [(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w]
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    r = np.sqrt(max(0.0, 1.0 + R[i, i] - R[j, j] - R[k, k]))
    q = np.zeros(4)
    q[i] = r / 2.0
    q[j] = (R[j, i] + R[i, j]) / (2.0 * r)
    q[k] = (R[k, i] + R[i, k]) / (2.0 * r)
    q[3] = (R[k, j] - R[j, k]) / (2.0 * r)
    return q.tolist()


@dataclass(frozen=True)
class CellConfig:
    """What the simulated cell is, and which errors it hides from the Setup.

    Attributes
    ----------
    robot : str
        TRUE kinematics, a key of ``factors.kinematics.ROBOTS``; the Setup publishes ``KR6_R900_NOMINAL``.
    layout : int
        Cable layout, ``simdata.line.line_layout(layout)``.
    table_offset_z : float
        The table top and the cable lie this far BELOW the nominal line plane (m); > 0 gives ``dz > 0``.
    rotation_error : float
        ``da`` (rad): line images are rendered through ``X_true @ Rz(da)``.
    hand_eye_error_rot : tuple of float
        ``X_true``'s rotation = ``Rodrigues(this) @`` the nominal one (rad, flange frame).
    hand_eye_error_trans : tuple of float
        ``X_true``'s translation = the nominal one + this (m, flange frame).
    T_flange_camera_nominal : ndarray, shape (4, 4), optional
        The hand-eye the Setup's prior states; ``simdata.board.T_FLANGE_CAMERA_TRUE`` by default.
    T_base_target : ndarray, shape (4, 4), optional
        Board pose in the base frame; ``simdata.board.T_BASE_TARGET_TRUE`` by default.
    image_scale : float
        The true camera is the Table-1 camera resampled by this factor (1/4: 348 x 260 px).
    camera : Camera, optional
        The true camera instead (its ``dist`` must be zero: PyBullet renders no distortion).
    intrinsics_prior_error : tuple of float
        The Setup's ``K`` = the true one + ``[dfx, dfy, dcx, dcy]`` (px).
    intrinsics_sigma : dict, optional
        ``{"f", "c", "dist"}`` 1-sigmas put in the Setup's camera (then the service refines the intrinsics).
    hand_eye_sigma_rot, hand_eye_sigma_trans : float
        The Setup prior's 1-sigmas (rad, m).
    joint_sigma : float
        The Setup's joint sigma (rad); the sim reports the true angles, so a small one.
    pixel_sigma : float
        The Setup's pixel sigma (px): about the detectors' measured accuracy.
    line_height : float
        Camera height above the NOMINAL line plane of the line views (m); ``dz = table_offset_z / line_height``.
    cable_width : float
        Width of the cable's flat top (m).
    supersample : int
        Render at this many times the resolution and average blocks of pixels:
        the edge pixels then carry partial coverage as a real sensor's do.
    board : str
        "chessboard" (boxes, the orientation disc) or "charuco": an OpenCV
        ``CharucoBoard`` image (:meth:`SimCell.target`) textured onto the plate's face.
    near, far : float
        Clip planes (m). Near must clear the robot's own links in front of the
        camera (none here: the camera looks away from the flange) and stay small
        enough for the closest view.
    """

    robot: str = "nominal"
    layout: int = 0
    table_offset_z: float = 0.010
    rotation_error: float = 0.005
    hand_eye_error_rot: tuple[float, float, float] = (0.004, -0.003, 0.002)
    hand_eye_error_trans: tuple[float, float, float] = (0.003, -0.002, 0.004)
    T_flange_camera_nominal: np.ndarray | None = field(default=None, repr=False)
    T_base_target: np.ndarray | None = field(default=None, repr=False)
    image_scale: float = 0.25
    camera: Camera | None = field(default=None, repr=False)
    intrinsics_prior_error: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    intrinsics_sigma: dict | None = None
    hand_eye_sigma_rot: float = 0.05
    hand_eye_sigma_trans: float = 0.01
    joint_sigma: float = 1e-6
    pixel_sigma: float = 0.2
    line_height: float = 0.25
    cable_width: float = 0.004
    supersample: int = 2
    board: str = "chessboard"
    near: float = 0.05
    far: float = 3.0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first bad field."""
        if self.robot not in ROBOTS:
            raise ValueError(f"robot must be one of {sorted(ROBOTS)}, got {self.robot!r}")
        if not 0.0 <= self.table_offset_z < self.line_height:
            raise ValueError(f"table_offset_z must be in [0, line_height), got {self.table_offset_z!r}")
        if not (self.image_scale > 0.0 and self.line_height > 0.0 and self.cable_width > 0.0):
            raise ValueError("image_scale, line_height and cable_width must be > 0")
        if self.board not in BOARD_KINDS:
            raise ValueError(f"board must be one of {BOARD_KINDS}, got {self.board!r}")
        if int(self.supersample) != self.supersample or self.supersample < 1:
            raise ValueError(f"supersample must be a positive integer, got {self.supersample!r}")
        if not 0.0 < self.near < self.far:
            raise ValueError(f"need 0 < near < far, got near={self.near!r}, far={self.far!r}")
        if self.camera is not None and np.any(self.camera.dist != 0.0):
            raise ValueError("camera.dist must be zero: PyBullet renders an ideal pinhole")
        for name, n in (("hand_eye_error_rot", 3), ("hand_eye_error_trans", 3), ("intrinsics_prior_error", 4)):
            if np.shape(getattr(self, name)) != (n,):
                raise ValueError(f"{name} must have {n} values, got {getattr(self, name)!r}")


class SimCell:
    """The cell in its own PyBullet DIRECT client. Use as a context manager, or call :meth:`close`.

    Attributes
    ----------
    config : CellConfig
    robot : factors.kinematics.Robot
        The TRUE kinematics.
    camera : Camera
        The TRUE camera of the rendered images (no distortion).
    X_true : ndarray, shape (4, 4)
        TRUE ``T_flange_camera``.
    X_nominal : ndarray, shape (4, 4)
        The Setup prior's ``T_flange_camera``.
    T_base_target : ndarray, shape (4, 4)
        Board pose in the base frame (the target frame at the board face, its z into the board).
        A ChArUco board's target frame is OpenCV's board frame (origin at the outer corner of
        square (0, 0)); by default it is placed so that its squares cover the chessboard's.
    curve : simdata.line.LineCurve
        The cable's centreline, at the physical height ``LINE_PLANE_OFFSET - table_offset_z``.
    """

    def __init__(self, config: CellConfig | None = None):
        self.config = config = CellConfig() if config is None else config
        config.validate()
        self.robot = ROBOTS[config.robot]
        self.camera = config.camera if config.camera is not None else scaled_camera(TABLE1_CAMERA, config.image_scale)
        self.X_nominal = np.array(T_FLANGE_CAMERA_TRUE if config.T_flange_camera_nominal is None
                                  else config.T_flange_camera_nominal, dtype=float)
        self.X_true = _rotvec_pose(config.hand_eye_error_rot, config.hand_eye_error_trans, self.X_nominal)
        self.T_base_target = np.array(T_BASE_TARGET_TRUE if config.T_base_target is None else config.T_base_target,
                                      dtype=float)
        self.pattern_size = (BOARD_COLS, BOARD_ROWS)
        self.square = BOARD_SQUARE_M
        if config.board == "charuco":
            dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, CHARUCO_DICTIONARY))
            self.charuco_board = cv2.aruco.CharucoBoard((BOARD_COLS + 1, BOARD_ROWS + 1), BOARD_SQUARE_M,
                                                        CHARUCO_MARKER_M, dictionary)
            if config.T_base_target is None:
                # OpenCV's board origin is the outer corner, the chessboard's its first inner corner.
                self.T_base_target = self.T_base_target @ _translation([-self.square, -self.square, 0.0])
        # The layout's xy does not depend on distance_error; its z is the physical cable plane.
        self.curve = line_layout(int(config.layout), distance_error=float(config.table_offset_z),
                                 height=float(config.line_height))
        self._render_camera = scaled_camera(self.camera, config.supersample) if config.supersample > 1 else self.camera
        self._projection = gl_projection(self._render_camera, config.near, config.far).T.ravel().tolist()
        self._client = pb.connect(pb.DIRECT)
        if self._client < 0:
            raise EyesyncError("PyBullet could not open a DIRECT client")
        try:
            self._build()
        except Exception:
            self.close()
            raise

    # --- lifetime ---------------------------------------------------------------------

    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if self._client is not None and self._client >= 0:
            pb.disconnect(physicsClientId=self._client)
        self._client = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- scene ------------------------------------------------------------------------

    def _build(self) -> None:
        cid = self._client
        with tempfile.TemporaryDirectory() as tmp:
            urdf = write_robot_urdf(self.robot, Path(tmp) / "robot.urdf")
            self._robot_id = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=cid)
            # TinyRenderer draws in creation order: the table last, so that most of its pixels behind
            # the board fail the depth test before shading (board images 36 -> 30 ms at 348 x 260).
            if self.config.board == "charuco":
                self._build_charuco_board(Path(tmp))
            else:
                self._build_board()
        self._build_cable()
        z_table = self.curve.z - _TAPE_LIFT_M
        self._box([0.45, 0.0, z_table - 0.02], np.eye(3), [0.75, 0.95, 0.02], _TABLE_GREY)

    def _box(self, centre, R, half_extents, grey: float, batch=None) -> None:
        cid = self._client
        shape = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=[grey, grey, grey, 1.0],
                                     specularColor=[0.0, 0.0, 0.0], physicsClientId=cid)
        if batch is None:
            pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape, basePosition=list(centre),
                               baseOrientation=_quat_xyzw(R), physicsClientId=cid)
        else:
            pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape, batchPositions=[list(p) for p in batch],
                               baseOrientation=_quat_xyzw(R), physicsClientId=cid)

    def _build_board(self) -> None:
        """Black and white square boxes (tops exactly on the target's z = 0), a white border and the disc."""
        sq, (cols, rows) = self.square, self.pattern_size
        T, R = self.T_base_target, self.T_base_target[:3, :3]
        half_t = 0.5 * _BOARD_THICKNESS_M

        def base(p_target):  # target point(s) (N, 3) -> base
            return np.atleast_2d(p_target) @ R.T + T[:3, 3]

        # Square (a, b) spans x in [(a - 1) sq, a sq], y in [(b - 1) sq, b sq]; (0, 0) black.
        a, b = np.meshgrid(np.arange(cols + 1), np.arange(rows + 1), indexing="ij")
        a, b = a.ravel(), b.ravel()
        centres = np.column_stack([(a - 0.5) * sq, (b - 0.5) * sq, np.full(a.size, half_t)])  # target z into the board
        black = (a + b) % 2 == 0
        self._box(None, R, [0.5 * sq, 0.5 * sq, half_t], _BLACK_GREY, batch=base(centres[black]))
        self._box(None, R, [0.5 * sq, 0.5 * sq, half_t], _WHITE_GREY, batch=base(centres[~black]))
        # Border: four white strips around the squares, which span [-sq, cols sq] x [-sq, rows sq].
        bw = BOARD_BORDER_SQUARES * sq
        x0, x1, y0, y1 = -sq, cols * sq, -sq, rows * sq
        strips = [((0.5 * (x0 + x1), y0 - 0.5 * bw), (0.5 * (x1 - x0) + bw, 0.5 * bw)),
                  ((0.5 * (x0 + x1), y1 + 0.5 * bw), (0.5 * (x1 - x0) + bw, 0.5 * bw)),
                  ((x0 - 0.5 * bw, 0.5 * (y0 + y1)), (0.5 * bw, 0.5 * (y1 - y0))),
                  ((x1 + 0.5 * bw, 0.5 * (y0 + y1)), (0.5 * bw, 0.5 * (y1 - y0)))]
        for (cx, cy), (hx, hy) in strips:
            self._box(base([cx, cy, half_t])[0], R, [hx, hy, half_t], _WHITE_GREY)
        # The orientation disc, a hair above the border's face (a cylinder's axis is its z: the board normal).
        cid = self._client
        disc = pb.createVisualShape(pb.GEOM_CYLINDER, radius=BOARD_MARKER_RADIUS_SQUARES * sq, length=_MARKER_LIFT_M,
                                    rgbaColor=[_BLACK_GREY, _BLACK_GREY, _BLACK_GREY, 1.0], physicsClientId=cid)
        mx, my = BOARD_MARKER_SQUARES
        pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=disc,
                           basePosition=base([mx * sq, my * sq, -0.5 * _MARKER_LIFT_M])[0].tolist(),
                           baseOrientation=_quat_xyzw(R), physicsClientId=cid)

    def _build_charuco_board(self, tmp: Path) -> None:
        """The ChArUco plate: OpenCV's board image as the texture of one quad at the target's z = 0.

        The quad spans :meth:`board_outline_target`, the texture ``generateImage`` with a white
        margin of ``BOARD_BORDER_SQUARES``, so that texel columns run along the target's x and
        rows along its y, exactly as OpenCV draws its board frame. TinyRenderer
        takes a texture's v from its LAST row up (v = 0 the image's bottom
        row: a mirrored board decodes nothing, tests/test_detect.py), hence ``v = 1 - y / height``.
        """
        cid = self._client
        cols, rows = self.charuco_board.getChessboardSize()
        ppsq = _TEXTURE_PX_PER_SQUARE
        margin = round(BOARD_BORDER_SQUARES * ppsq)
        size = (cols * ppsq + 2 * margin, rows * ppsq + 2 * margin)
        image = self.charuco_board.generateImage(size, marginSize=margin, borderBits=1)
        path = tmp / "charuco.png"
        if not cv2.imwrite(str(path), image):
            raise EyesyncError(f"could not write the ChArUco texture {path}")
        texture = pb.loadTexture(str(path), physicsClientId=cid)
        if texture < 0:
            raise EyesyncError(f"PyBullet could not load the ChArUco texture {path}")
        outline = self.board_outline_target()
        lo, span = outline[0, :2], outline[2, :2] - outline[0, :2]
        uv = (outline[:, :2] - lo) / span
        uv[:, 1] = 1.0 - uv[:, 1]
        # The face looks along the target's -z (the camera's side): counter-clockwise seen from there.
        # One quad: TinyRenderer interpolates uv perspective-correctly (measured: the quad cut into
        # 8 x 8 gives the same corners to 1e-6 px).
        shape = pb.createVisualShape(pb.GEOM_MESH, vertices=outline.tolist(), indices=[0, 2, 1, 0, 3, 2],
                                     uvs=uv.tolist(), normals=[[0.0, 0.0, -1.0]] * 4,
                                     rgbaColor=[1.0, 1.0, 1.0, 1.0], specularColor=[0.0, 0.0, 0.0],
                                     physicsClientId=cid)
        body = pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape,
                                  basePosition=self.T_base_target[:3, 3].tolist(),
                                  baseOrientation=_quat_xyzw(self.T_base_target[:3, :3]), physicsClientId=cid)
        pb.changeVisualShape(body, -1, textureUniqueId=texture, rgbaColor=[1.0, 1.0, 1.0, 1.0], physicsClientId=cid)

    def _build_cable(self) -> None:
        """A flat dark strip centred on the layout's polyline, its top face in the physical line plane.

        A strip rather than a round cable: the line the contract speaks of lies in a
        plane, and a flat top puts its visible centre exactly on the polyline.
        """
        p = self.cable_polyline_base()
        t = np.gradient(p[:, :2], axis=0)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        n = np.column_stack([-t[:, 1], t[:, 0]])  # left normal
        half = 0.5 * self.config.cable_width
        left = np.column_stack([p[:, :2] + half * n, p[:, 2]])
        right = np.column_stack([p[:, :2] - half * n, p[:, 2]])
        vertices = np.empty((2 * len(p), 3))
        vertices[0::2], vertices[1::2] = left, right
        k = 2 * np.arange(len(p) - 1)
        # Two triangles per segment, counter-clockwise seen from above (+z): right_k, right_k+1, left_k+1, ...
        tri = np.concatenate([np.column_stack([k + 1, k + 3, k + 2]), np.column_stack([k + 1, k + 2, k])])
        cid = self._client
        shape = pb.createVisualShape(pb.GEOM_MESH, vertices=vertices.tolist(), indices=tri.ravel().tolist(),
                                     normals=[[0.0, 0.0, 1.0]] * len(vertices),
                                     rgbaColor=[_CABLE_GREY, _CABLE_GREY, _CABLE_GREY, 1.0], physicsClientId=cid)
        pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=shape, physicsClientId=cid)

    # --- robot and camera -------------------------------------------------------------

    def set_joints(self, q: np.ndarray) -> None:
        """Put the simulated robot at joint angles ``q`` (rad, shape (6,))."""
        q = np.asarray(q, dtype=float).ravel()
        if q.shape != (6,):
            raise ValueError(f"q must have 6 joint angles, got shape {q.shape}")
        for j, qj in enumerate(q):
            pb.resetJointState(self._robot_id, j, float(qj), physicsClientId=self._client)

    def flange_pose(self, q: np.ndarray) -> np.ndarray:
        """``T_base_flange`` (4, 4) of the SIMULATED robot at ``q``: PyBullet's flange link (agrees with FK to ~1e-7)."""
        self.set_joints(q)
        st = pb.getLinkState(self._robot_id, FLANGE_LINK_INDEX, computeForwardKinematics=True,
                             physicsClientId=self._client)
        quat = np.asarray(st[5], dtype=float)
        quat /= np.linalg.norm(quat)  # PyBullet computes in single precision: renormalize
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(quat.tolist())).reshape(3, 3)
        T[:3, 3] = st[4]
        return T

    def T_flange_camera(self, line_camera: bool) -> np.ndarray:
        """The TRUE camera pose in the flange frame: ``X_true @ Rz(da)`` for line images, ``X_true`` for board images."""
        return self.X_true @ rot_z(self.config.rotation_error) if line_camera else self.X_true

    def camera_pose(self, q: np.ndarray, line_camera: bool) -> np.ndarray:
        """TRUE ``T_base_camera`` (4, 4) at ``q`` (rad, (6,)), from the true robot's FK."""
        return self.robot.fk(q) @ self.T_flange_camera(line_camera)

    def render(self, q: np.ndarray, line_camera: bool) -> np.ndarray:
        """Grayscale image (H, W) uint8 of the flange camera at joint angles ``q`` (rad, (6,)).

        The camera sits on PyBullet's flange link through ``T_flange_camera(line_camera)``;
        TinyRenderer, no shadows, a fixed light from above.
        """
        T_base_camera = self.flange_pose(q) @ self.T_flange_camera(line_camera)
        view = (_CV_TO_GL @ np.linalg.inv(T_base_camera)).T.ravel().tolist()  # column-major, as OpenGL
        cam = self._render_camera
        _, _, rgba, _, _ = pb.getCameraImage(cam.width, cam.height, viewMatrix=view, projectionMatrix=self._projection,
                                             lightDirection=[0.3, 0.2, 1.0], shadow=0, lightAmbientCoeff=0.6,
                                             lightDiffuseCoeff=0.4, lightSpecularCoeff=0.0,
                                             renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK,
                                             physicsClientId=self._client)
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)
        gray = cv2.cvtColor(rgba, cv2.COLOR_RGBA2GRAY)
        k = int(self.config.supersample)
        if k > 1:
            # Block means: each output pixel the average over its area, like a sensor's fill factor of 1.
            h, w = self.camera.height, self.camera.width
            gray = gray[: h * k, : w * k].reshape(h, k, w, k).mean(axis=(1, 3))
            gray = np.clip(np.rint(gray), 0, 255).astype(np.uint8)
        return gray

    # --- truth ------------------------------------------------------------------------

    def board_object_points(self) -> np.ndarray:
        """Inner corners (N, 3) in the target frame (m): in the order ``detect_board`` returns them, or by ChArUco id."""
        if self.config.board == "charuco":
            return np.asarray(self.charuco_board.getChessboardCorners(), dtype=float).reshape(-1, 3)
        return board_object_points(self.pattern_size, self.square)

    def board_outline_target(self) -> np.ndarray:
        """Corners (4, 3) of the board plate's face in the target frame (m): what a board view must see."""
        sq, (cols, rows) = self.square, self.pattern_size
        bw = BOARD_BORDER_SQUARES * sq
        x0, x1, y0, y1 = -sq - bw, cols * sq + bw, -sq - bw, rows * sq + bw
        if self.config.board == "charuco":  # the same plate, its origin one square further out
            x0, x1, y0, y1 = x0 + sq, x1 + sq, y0 + sq, y1 + sq
        return np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])

    def target(self) -> dict:
        """The Setup's ``target`` of this cell's board (JSON-ready)."""
        cols, rows = self.pattern_size
        target = {"type": self.config.board, "cols": cols + 1, "rows": rows + 1, "square": self.square}
        if self.config.board == "charuco":
            target.update(marker=CHARUCO_MARKER_M, dictionary=CHARUCO_DICTIONARY)
        return target

    def true_corner_pixels(self, q: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of ``board_object_points()`` in the TRUE board camera at ``q`` (rad, (6,))."""
        T_camera_target = np.linalg.inv(self.camera_pose(q, line_camera=False)) @ self.T_base_target
        p = self.board_object_points()
        return self.camera.project(p @ T_camera_target[:3, :3].T + T_camera_target[:3, 3])

    def cable_polyline_base(self) -> np.ndarray:
        """The physical cable's centreline (M, 3) in the base frame (m), about 1 mm apart: the mesh's own knots."""
        dense = self.curve.dense()
        keep = np.arange(0, len(dense), CABLE_KNOT_STEP)
        if keep[-1] != len(dense) - 1:
            keep = np.append(keep, len(dense) - 1)  # both ends of the cable
        return dense[keep]

    def true_line_pixels(self, q: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Where the cable's centreline crosses image rows ``rows`` (px, (R,)) in the TRUE line camera at ``q``.

        ``simdata.line``'s own noise-free line points (the same polyline, 0.2 mm knots):
        shape (M, 2), ``M <= R``, rows not crossed inside the image left out.
        """
        return _render_line(self.camera, self.camera_pose(q, line_camera=True), self.curve,
                            np.asarray(rows, dtype=float))

    def truth(self, height: float | None = None) -> dict:
        """What a calibration of this cell should find (JSON-ready).

        ``scale_error`` is ``dz = table_offset_z / height`` for a camera ``height`` (m,
        default ``line_height``) above the nominal plane looking straight down: the
        ray through any pixel meets the nominal plane at ``p_nom`` and the cable
        plane at ``c + (1 + dz) (p_nom - c)``.
        """
        h = float(self.config.line_height if height is None else height)
        nominal = np.array([l.theta_offset for l in KR6_R900_NOMINAL.links])
        return {
            "T_flange_camera": self.X_true.tolist(),
            "T_base_target": self.T_base_target.tolist(),
            "rotation_error": float(self.config.rotation_error),
            "scale_error": float(self.config.table_offset_z / h),
            "distance_error_m": float(self.config.table_offset_z),
            "height_m": h,
            "camera_true": {"width": self.camera.width, "height": self.camera.height,
                            "K": self.camera.K.tolist(), "dist": self.camera.dist.tolist()},
            "true_dh": self.robot.to_dh(),
            "kinematics": self.config.robot,
            "joint_offsets_true": (np.array([l.theta_offset for l in self.robot.links]) - nominal).tolist(),
            "line_plane_physical": {"normal": list(LINE_PLANE_NORMAL), "offset": float(self.curve.z)},
            "layout": int(self.config.layout),
            "line": self.curve.to_dict(),
        }

    def setup_message(self) -> dict:
        """The contract's Setup: the NOMINAL DH, the camera prior, the nominal hand-eye, the nominal line plane."""
        c = self.config
        K = self.camera.K.copy()
        K[0, 0] += c.intrinsics_prior_error[0]
        K[1, 1] += c.intrinsics_prior_error[1]
        K[0, 2] += c.intrinsics_prior_error[2]
        K[1, 2] += c.intrinsics_prior_error[3]
        camera = {"width": self.camera.width, "height": self.camera.height, "K": K.tolist(), "dist": [0.0] * 4}
        if c.intrinsics_sigma is not None:
            camera["sigma"] = {k: float(v) for k, v in c.intrinsics_sigma.items()}
        return {
            "robot": {"dh": KR6_R900_NOMINAL.to_dh()},
            "camera": camera,
            "hand_eye_prior": {"T_flange_camera": self.X_nominal.tolist(), "sigma_rot": float(c.hand_eye_sigma_rot),
                               "sigma_trans": float(c.hand_eye_sigma_trans)},
            "line_plane": {"normal": list(LINE_PLANE_NORMAL), "offset": float(LINE_PLANE_OFFSET)},
            "joint_sigma": float(c.joint_sigma),
            "pixel_sigma": float(c.pixel_sigma),
        }

    # --- robot configurations ---------------------------------------------------------

    def _sees(self, T_camera_target: np.ndarray, p_target: np.ndarray, margin_px: float) -> bool:
        p = p_target @ T_camera_target[:3, :3].T + T_camera_target[:3, 3]
        return bool(np.all(p[:, 2] > self.config.near) and
                    np.all(self.camera.in_image(self.camera.project(p), margin=margin_px)))

    def board_views(self, n: int, rng: np.random.Generator, *, distance_m: tuple[float, float] = (0.55, 0.7),
                    tilt_deg: tuple[float, float] = (5.0, 30.0), roll_deg: float = 20.0, margin_px: float = 4.0,
                    min_separation_deg: float = 5.0, max_tries: int = 4000) -> np.ndarray:
        """Joint angles (n, 6) of the TRUE robot from which the board camera sees the whole board plate.

        As ``simdata.board.view_pool``, but farther (``distance_m`` from the board
        centre: the scaled Table-1 camera has a 30 x 23 deg field of view, and the
        detector needs the outer squares and the orientation disc in the image)
        and with the image x within ``roll_deg`` of the board's x or its opposite,
        so both of the board's ends come first in the image. IK and the
        acceptance rules are ``simdata.board``'s (``_solve_view``).
        """
        outline = self.board_outline_target()
        centre = self.board_object_points().mean(axis=0)
        X_inv = np.linalg.inv(self.X_true)
        views, R_seen = [], []
        for _ in range(max_tries):
            if len(views) >= n:
                break
            tilt = np.deg2rad(rng.uniform(*tilt_deg))
            azimuth = rng.uniform(-np.pi, np.pi)
            d = rng.uniform(*distance_m)
            roll = rng.choice([0.0, np.pi]) + np.deg2rad(rng.uniform(-roll_deg, roll_deg))
            # The camera is on the target's -z side (the target z points into the board).
            p_eye = centre + d * np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
            p_aim = centre + np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.0])
            T_target_camera = np.eye(4)
            T_target_camera[:3, :3] = look_at(p_eye, p_aim, np.array([1.0, 0.0, 0.0]), roll)
            T_target_camera[:3, 3] = p_eye
            if not self._sees(np.linalg.inv(T_target_camera), outline, margin_px):
                continue
            T_base_camera = self.T_base_target @ T_target_camera
            if any(_rotation_angle(T_base_camera[:3, :3], R) < np.deg2rad(min_separation_deg) for R in R_seen):
                continue
            q = _solve_view(self.robot, T_base_camera @ X_inv, float(self.T_base_target[2, 3]))
            if q is not None:
                views.append(q)
                R_seen.append(T_base_camera[:3, :3])
        if len(views) < n:
            raise EyesyncError(f"board_views found {len(views)} of {n} reachable board views in {max_tries} tries")
        return np.array(views)

    def line_views(self, n: int, rng: np.random.Generator, *, lateral_m: float = 0.02, yaw_deg: float = 20.0,
                   max_tries: int = 400) -> np.ndarray:
        """Joint angles (n, 6) of the TRUE robot with the camera straight down above the cable.

        The planned camera (``X_true``, without ``Rz(da)``: the planner does not know
        ``da``) is ``line_height`` above the NOMINAL plane, over a random point of
        the middle 80 % of the cable moved up to ``lateral_m`` sideways, image up
        along the cable's heading turned by up to ``yaw_deg``: the cable crosses
        every row. Views that would see the board are skipped. Poses as
        ``simdata.line`` makes them (``_downward_camera``, ``_solve_view``).
        """
        curve, X_inv = self.curve, np.linalg.inv(self.X_true)
        outline = self.board_outline_target()
        views = []
        for _ in range(max_tries):
            if len(views) >= n:
                break
            s = rng.uniform(0.1, 0.9) * curve.length
            psi = float(curve.heading(s))
            e = rng.uniform(-lateral_m, lateral_m)
            xy = curve.points(np.array([s]))[0] + e * np.array([-np.sin(psi), np.cos(psi)])
            p = np.append(xy, LINE_PLANE_OFFSET + self.config.line_height)[None]
            T_base_camera = _downward_camera(p, np.array([psi + np.deg2rad(rng.uniform(-yaw_deg, yaw_deg))]))[0]
            T_camera_target = np.linalg.inv(T_base_camera) @ self.T_base_target
            p_cam = outline @ T_camera_target[:3, :3].T + T_camera_target[:3, 3]
            if _board_in_view(self.camera, p_cam):
                continue
            q = _solve_view(self.robot, T_base_camera @ X_inv, LINE_PLANE_OFFSET)
            if q is not None:
                views.append(q)
        if len(views) < n:
            raise EyesyncError(f"line_views found {len(views)} of {n} reachable line views in {max_tries} tries")
        return np.array(views)


def _board_in_view(camera: Camera, p_camera: np.ndarray, margin_px: float = 40.0) -> bool:
    """Whether the board plate, corners ``p_camera`` (4, 3) in the camera frame, may reach into the image."""
    uv = camera.project(p_camera)
    lo, hi = uv.min(axis=0), uv.max(axis=0)  # the plate's image lies inside its corners' bounding box
    return bool(hi[0] > -margin_px and lo[0] < camera.width + margin_px and hi[1] > -margin_px and
                lo[1] < camera.height + margin_px)
