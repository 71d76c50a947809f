"""A serial chain read from a URDF: ``base_link`` to ``flange_link``, its movable joints the robot's joints.

``UrdfRobot`` offers exactly the interface of ``factors.kinematics.Robot`` that the estimator uses (FK,
body Jacobians w.r.t. the joints and w.r.t. every kinematic correction, batched variants, corrected
copies), so a URDF robot goes through the same factors, identifiability and Estimate as a DH one.

Chain. Joint ``i`` of the URDF maps its parent link to its child link by
``T_parent_child(q) = T_origin @ Rot(axis, q)`` (URDF's joint origin, then the rotation about the axis,
a unit vector in the joint frame; an absent axis is URDF's default ``[1, 0, 0]``). Fixed joints are folded
in: those before a movable joint into ``T_prefix`` (from the previous movable joint's child link, or
``base_link``, to this joint's parent link), those after the last one into ``T_last_flange``. Revolute and
continuous joints are the robot's joints, in chain order; a prismatic, floating or planar joint in the
chain is refused (``UrdfError``, reason ``unsupported``): every correction below is of a revolute axis;
so is a mimic joint (its position is not its own).

Corrections (``n_params = 7 n``, per movable joint, in this order; names after the joint's URDF name):

- ``offset_<joint>`` (rad): the zero offset, ``Rot(axis, q + offset)``; kind ``"joint_offset"``;
- ``origin_rx_<joint>``, ``origin_ry_<joint>``, ``origin_rz_<joint>`` (rad), ``origin_x_<joint>``,
  ``origin_y_<joint>``, ``origin_z_<joint>`` (m): a correction ``c = [r, t]`` of the joint's origin **in
  the origin's own frame**, ``T_origin' = T_origin @ [Exp(r) | t]`` (``Exp`` the SO(3) exponential of
  the rotation vector ``r``); kinds ``"angle"`` and ``"length"``.

Corrections add: ``with_dh_corrections(d)`` adds ``d`` to the robot's accumulated corrections (never
composes), so ``dh_jacobian`` of a corrected robot is the exact derivative at its corrections and a
robot corrected twice equals one corrected once by the sum. The corrected origin is the joint's own URDF
``<origin>`` (in its URDF parent link), so ``to_contract`` gives numbers that drop into the URDF as they are.

Tangent-space convention as ``factors.kinematics``: GTSAM ``Pose3`` body perturbations ``[w, v]``, on
the right: ``fk(q + dq) ~= fk(q) @ Exp(J @ dq)``.

Parser: ``urdf_parser_py`` (ROS's own Python URDF parser), measured against ``yourdfpy`` 0.0.60 on
the 7-joint Franka URDF (kinematics only, 4.9 kB). Parse 1.0 ms against 1.1 ms: the same. Import 29 ms
against 940 ms (yourdfpy imports trimesh), which counts in every CLI run that reads a Setup. And it is
strict: a truncated document, a joint without ``<parent>`` or a bad number is a ``ParseError`` that names
the element path, where yourdfpy quietly recovers a truncated document as a robot with fewer links and
raises a bare ``AttributeError``, ``TypeError`` or ``ValueError`` that names no element on the others.
Both read ROS transmissions; urdf_parser_py warns on unknown tags (``ros2_control``), sent here to the
log instead of stderr.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import MAX_JOINTS, Robot, cross_rows, skew_matrix

log = logging.getLogger(__name__)

MOVABLE = ("revolute", "continuous")
ORIGIN_PARAMS = ("origin_rx", "origin_ry", "origin_rz", "origin_x", "origin_y", "origin_z")
PARAMS_PER_JOINT = 1 + len(ORIGIN_PARAMS)
_KINDS = ("joint_offset", "angle", "angle", "angle", "length", "length", "length")


class UrdfError(EyesyncError):
    """A URDF that cannot be a robot, with a stable ``reason`` code.

    ``reason``: ``bad_urdf`` (not a URDF document), ``unknown_link`` (a link the chain needs is absent, or
    the flange is not below the base), ``unsupported`` (a joint type a chain cannot hold, no movable joint).
    """

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def _so3_right_jacobian(r: np.ndarray) -> np.ndarray:
    """``Jr(r)`` (n, 3, 3) of rotation vectors (n, 3): ``Exp(r + dr) ~= Exp(r) Exp(Jr(r) dr)``."""
    th = np.linalg.norm(r, axis=-1)
    a = 0.5 * np.sinc(th / (2 * np.pi)) ** 2  # (1 - cos th) / th^2, exact at 0
    th3 = np.maximum(th, 1e-3) ** 3
    b = np.where(th < 1e-3, 1 / 6 - th**2 / 120, (th - np.sin(th)) / th3)  # (th - sin th) / th^3
    K = skew_matrix(r)
    return np.eye(3) - a[:, None, None] * K + b[:, None, None] * (K @ K)


def _correction_transforms(c: np.ndarray) -> np.ndarray:
    """``[Exp(r) | t]`` (n, 4, 4) of origin corrections ``c = [r, t]`` (n, 6)."""
    C = np.zeros((len(c), 4, 4))
    C[:, :3, :3] = Rotation.from_rotvec(np.array(c[:, :3])).as_matrix()  # a copy: scipy refuses read-only arrays
    C[:, :3, 3] = c[:, 3:]
    C[:, 3, 3] = 1.0
    return C


@dataclass(frozen=True, eq=False)
class UrdfRobot:
    """The chain ``base_link`` -> ``flange_link`` of a URDF; its n movable (revolute) joints.

    Attributes
    ----------
    joint_names : tuple of str
        The movable joints' URDF names, chain order.
    T_prefix : ndarray, shape (n, 4, 4)
        Fixed joints folded before joint i: the pose of its URDF parent link in the previous movable
        joint's child link (``base_link`` for the first).
    origins : ndarray, shape (n, 4, 4)
        Each joint's URDF ``<origin>`` (its frame in its parent link), as in the URDF.
    axes : ndarray, shape (n, 3)
        Unit rotation axes, joint frame.
    T_last_flange : ndarray, shape (4, 4)
        Pose of ``flange_link`` in the last movable joint's child link (fixed joints folded).
    base_link, flange_link : str
        The chain's ends.
    offsets : ndarray, shape (n,)
        Zero offsets (rad): joint i turns by ``q_i + offsets_i``.
    origin_corrections : ndarray, shape (n, 6)
        ``[rx, ry, rz, x, y, z]`` per joint (rad, m), in the origin's own frame (module docstring).
    """

    joint_names: tuple[str, ...]
    T_prefix: np.ndarray
    origins: np.ndarray
    axes: np.ndarray
    T_last_flange: np.ndarray
    base_link: str
    flange_link: str
    offsets: np.ndarray | None = None
    origin_corrections: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.joint_names)
        if not 1 <= n <= MAX_JOINTS:
            raise UrdfError("unsupported", f"a robot needs 1 to {MAX_JOINTS} movable joints, got {n}")
        put = lambda k, v: object.__setattr__(self, k, _frozen(v))  # noqa: E731 (frozen dataclass)
        put("T_prefix", np.reshape(self.T_prefix, (n, 4, 4)))
        put("origins", np.reshape(self.origins, (n, 4, 4)))
        axes = np.reshape(self.axes, (n, 3))
        put("axes", axes / np.linalg.norm(axes, axis=1, keepdims=True))
        put("T_last_flange", np.reshape(self.T_last_flange, (4, 4)))
        put("offsets", np.zeros(n) if self.offsets is None else np.reshape(self.offsets, (n,)))
        put("origin_corrections", np.zeros((n, 6)) if self.origin_corrections is None
            else np.reshape(self.origin_corrections, (n, 6)))
        put("_K", skew_matrix(self.axes))
        put("_nominal_frames", self.T_prefix @ self.origins)
        self._derive()

    def _derive(self):
        """What the corrections determine: each joint's frame before its rotation (in the previous movable
        joint's child link), and the rotation and right Jacobian of its origin correction."""
        put = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        r = self.origin_corrections[:, :3]
        if not np.any(self.origin_corrections):
            put("_frames", self._nominal_frames)
            put("_R_correction", np.broadcast_to(np.eye(3), (self.n_joints, 3, 3)))
            put("_Jr", self._R_correction)
            return
        C = _correction_transforms(self.origin_corrections)
        put("_frames", self._nominal_frames @ C)
        put("_R_correction", C[:, :3, :3])
        put("_Jr", _so3_right_jacobian(r))

    # -- construction ---------------------------------------------------------------------------

    @classmethod
    def from_urdf(cls, urdf: str, flange_link: str, base_link: str | None = None) -> "UrdfRobot":
        """The chain ``base_link`` -> ``flange_link`` of a URDF document.

        Parameters
        ----------
        urdf : str
            The URDF text itself.
        flange_link : str
            The link whose pose is the flange.
        base_link : str, optional
            The base frame's link; default the URDF's root link.

        Raises
        ------
        UrdfError
            One line, with ``reason`` ``bad_urdf``, ``unknown_link`` or ``unsupported``.
        """
        model = _parse(urdf)
        if base_link is None:
            roots = [l for l in model.link_map if l not in model.parent_map]
            if len(roots) != 1:
                raise UrdfError("bad_urdf", f"the URDF has {len(roots)} root links; name base_link")
            base_link = roots[0]
        for role, name in (("base_link", base_link), ("flange_link", flange_link)):
            if name not in model.link_map:
                known = ", ".join(sorted(model.link_map)[:12])
                raise UrdfError("unknown_link", f"{role} {name!r} is not a link of the URDF (links: {known})")
        chain = []  # URDF joints from flange_link up to base_link
        link = flange_link
        while link != base_link:
            if link not in model.parent_map:
                raise UrdfError("unknown_link", f"flange_link {flange_link!r} is not below base_link {base_link!r}")
            joint_name, link = model.parent_map[link]
            chain.append(model.joint_map[joint_name])
        names, prefixes, origins, axes = [], [], [], []
        T_fixed = np.eye(4)
        for joint in reversed(chain):
            T_origin = _origin(joint)
            if joint.type == "fixed":
                T_fixed = T_fixed @ T_origin
                continue
            if joint.type not in MOVABLE:
                raise UrdfError("unsupported", f"joint {joint.name!r} between {base_link!r} and {flange_link!r} "
                                               f"is {joint.type}; only revolute, continuous and fixed joints "
                                               "are supported")
            if joint.mimic is not None:
                raise UrdfError("unsupported", f"joint {joint.name!r} mimics {joint.mimic.joint!r}: "
                                               "a chain joint must be driven by its own position")
            axis = np.array([1.0, 0.0, 0.0] if joint.axis is None else joint.axis, dtype=float)
            if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) < 1e-9:
                raise UrdfError("bad_urdf", f"joint {joint.name!r} axis must be a non-zero 3-vector, got {joint.axis}")
            names.append(joint.name)
            prefixes.append(T_fixed)
            origins.append(T_origin)
            axes.append(axis)
            T_fixed = np.eye(4)
        if not names:
            raise UrdfError("unsupported", f"no revolute joint between {base_link!r} and {flange_link!r}")
        return cls(tuple(names), np.array(prefixes), np.array(origins), np.array(axes), T_fixed,
                   base_link, flange_link)

    def __eq__(self, other) -> bool:
        if not isinstance(other, UrdfRobot):
            return NotImplemented
        arrays = ("T_prefix", "origins", "axes", "T_last_flange", "offsets", "origin_corrections")
        return (self.joint_names == other.joint_names and self.base_link == other.base_link
                and self.flange_link == other.flange_link
                and all(np.array_equal(getattr(self, a), getattr(other, a)) for a in arrays))

    __hash__ = None

    # -- the parameter layout -------------------------------------------------------------------

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_params(self) -> int:
        """Length of a correction vector: 7 per joint (offset, then the origin's ``[r, t]``)."""
        return PARAMS_PER_JOINT * self.n_joints

    @property
    def param_names(self) -> tuple[str, ...]:
        """``"offset_<joint>", "origin_rx_<joint>", ..., "origin_z_<joint>"`` per joint."""
        return tuple(f"{p}_{j}" for j in self.joint_names for p in ("offset",) + ORIGIN_PARAMS)

    @property
    def param_kinds(self) -> tuple[str, ...]:
        """``"joint_offset"``, ``"angle"`` or ``"length"`` per correction (the key of its prior sigma)."""
        return _KINDS * self.n_joints

    @property
    def param_joints(self) -> tuple[int, ...]:
        """Joint (0-based) of each correction."""
        return tuple(i // PARAMS_PER_JOINT for i in range(self.n_params))

    @property
    def offset_indices(self) -> tuple[int, ...]:
        """Entry of each joint's zero-offset correction in a correction vector."""
        return tuple(range(0, self.n_params, PARAMS_PER_JOINT))

    # -- corrected copies -----------------------------------------------------------------------

    def _replace(self, offsets, origin_corrections) -> "UrdfRobot":
        # The chain is the same: copy what it determines and derive only what the corrections change
        # (a corrected copy per factor evaluation is the estimator's hot path).
        new = object.__new__(UrdfRobot)
        for k in ("joint_names", "T_prefix", "origins", "axes", "T_last_flange", "base_link", "flange_link",
                  "_K", "_nominal_frames"):
            object.__setattr__(new, k, getattr(self, k))
        object.__setattr__(new, "offsets", _frozen(offsets))
        object.__setattr__(new, "origin_corrections", _frozen(origin_corrections))
        new._derive()
        return new

    def with_joint_offsets(self, dtheta: np.ndarray) -> "UrdfRobot":
        """The robot with ``offsets + dtheta`` (rad, shape (n,))."""
        return self._replace(self.offsets + np.asarray(dtheta, dtype=float), self.origin_corrections)

    def with_dh_corrections(self, delta: np.ndarray) -> "UrdfRobot":
        """The robot with every correction added: ``delta`` (7 n,) in ``param_names`` order."""
        d = np.asarray(delta, dtype=float).reshape(self.n_joints, PARAMS_PER_JOINT)
        return self._replace(self.offsets + d[:, 0], self.origin_corrections + d[:, 1:])

    def corrections_to(self, other: "UrdfRobot") -> np.ndarray:
        """``delta`` (7 n,) with ``self.with_dh_corrections(delta) == other`` (same URDF chain)."""
        return np.column_stack([other.offsets - self.offsets,
                                other.origin_corrections - self.origin_corrections]).ravel()

    def corrected_origins(self) -> np.ndarray:
        """Each joint's corrected ``<origin>`` in its URDF parent link, shape (n, 4, 4)."""
        return self.origins @ _correction_transforms(self.origin_corrections)

    def to_contract(self) -> dict:
        """The contract's ``Estimate.kinematics`` form of a URDF robot (without ``parameters`` and ``model``).

        ``{"joints": {name: {"origin": 4x4, "offset": rad}}, "base_link", "flange_link"}``: each movable
        joint's corrected ``<origin>`` (its URDF parent link's frame) and zero offset.
        """
        joints = {name: {"origin": T.tolist(), "offset": float(o)}
                  for name, T, o in zip(self.joint_names, self.corrected_origins(), self.offsets)}
        return {"joints": joints, "base_link": self.base_link, "flange_link": self.flange_link}

    # -- forward kinematics ---------------------------------------------------------------------

    def _joint_rotations(self, theta: np.ndarray) -> np.ndarray:
        """``Rot(axis_i, theta_i)`` as (..., n, 4, 4) for angles (..., n) (Rodrigues)."""
        s, c = np.sin(theta)[..., None, None], np.cos(theta)[..., None, None]
        out = np.zeros(np.shape(theta) + (4, 4))
        out[..., :3, :3] = np.eye(3) + s * self._K + (1.0 - c) * (self._K @ self._K)
        out[..., 3, 3] = 1.0
        return out

    def link_transforms(self, q: np.ndarray) -> list[np.ndarray]:
        """``[T_base_1, ..., T_base_n]``: each movable joint's child link (before ``T_last_flange``), (4, 4)."""
        return list(self.link_transforms_batch(np.asarray(q, dtype=float)[None])[0])

    def fk(self, q: np.ndarray) -> np.ndarray:
        """Flange pose ``T_base_flange`` (4, 4) for joint angles ``q`` (rad, shape (n,))."""
        T = np.eye(4)
        for F, A in zip(self._frames, self._joint_rotations(np.asarray(q, dtype=float) + self.offsets)):
            T = T @ F @ A
        return T @ self.T_last_flange

    def link_transforms_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
        """``T_base_i`` for many joint vectors: ``q`` (M, n) rad -> (M, n, 4, 4) (child links).

        ``delta`` (7 n,) are corrections applied on the fly.
        """
        robot = self if delta is None or not np.any(delta) else self.with_dh_corrections(delta)
        q = np.atleast_2d(np.asarray(q, dtype=float))
        A = robot._joint_rotations(q + robot.offsets)
        out = np.empty(A.shape)
        T = np.broadcast_to(np.eye(4), (len(q), 4, 4))
        for i, F in enumerate(robot._frames):
            T = (T @ F) @ A[:, i]
            out[:, i] = T
        return out

    def fk_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> np.ndarray:
        """``T_base_flange`` for many joint vectors: ``q`` (M, n) rad -> (M, 4, 4)."""
        return self.link_transforms_batch(q, delta)[:, -1] @ self.T_last_flange

    # -- Jacobians ------------------------------------------------------------------------------

    def flange_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose (4, 4) and its body Jacobian w.r.t. the joints (6, n), ``[w, v]`` in the flange frame."""
        T, J = self.dh_jacobian(q)
        return T, np.ascontiguousarray(J[:, list(self.offset_indices)])  # offset columns are the joint columns

    def dh_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange pose and its body Jacobian w.r.t. every correction.

        Returns
        -------
        T_base_flange : ndarray, shape (4, 4)
        J : ndarray, shape (6, 7 n)
            ``d xi / d delta`` in ``param_names`` order, ``xi = [w, v]`` in the flange frame; at this
            robot's corrections. The offset columns equal the joint columns.
        """
        T, J = self.dh_jacobian_batch(np.asarray(q, dtype=float)[None])
        return T[0], J[0]

    def dh_jacobian_batch(self, q: np.ndarray, delta: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``dh_jacobian`` for many joint vectors ``q`` (M, n): ``T`` (M, 4, 4) and ``J`` (M, 6, 7 n).

        ``delta`` (7 n,) are corrections applied on the fly; the Jacobian is the derivative there.
        """
        robot = self if delta is None or not np.any(delta) else self.with_dh_corrections(delta)
        q = np.atleast_2d(np.asarray(q, dtype=float))
        M, n = len(q), robot.n_joints
        A = robot._joint_rotations(q + robot.offsets)
        T = np.broadcast_to(np.eye(4), (M, 4, 4))
        frames = np.empty((M, n, 4, 4))  # each joint's frame before its rotation, base frame
        for i, F in enumerate(robot._frames):
            frames[:, i] = T @ F
            T = frames[:, i] @ A[:, i]
        T_bf = T @ robot.T_last_flange
        R_bf, p_bf = T_bf[:, :3, :3], T_bf[:, :3, 3]
        R_f, o = frames[:, :, :3, :3], frames[:, :, :3, 3]  # (M, n, 3, 3), (M, n, 3)
        # Spatial twists (base frame, flange origin's velocity) of each correction: a rotation about the
        # unit direction u through point o moves the flange by u x (p - o); a translation along u by u.
        W, V = np.zeros((M, n, 3, PARAMS_PER_JOINT)), np.zeros((M, n, 3, PARAMS_PER_JOINT))
        u_axis = np.einsum("mnij,nj->mni", R_f, robot.axes)  # the joint axis (A leaves it unchanged)
        # origin rotation r: body twist Jr(r) dr in the corrected origin frame (= the frame before A)
        u_rot = R_f @ robot._Jr  # (M, n, 3, 3), columns per rx, ry, rz
        # origin translation t: body twist R(r)^T dt there, i.e. along the nominal origin frame's axes
        u_trans = R_f @ np.swapaxes(robot._R_correction, 1, 2)
        lever = (p_bf[:, None, :] - o).reshape(M * n, 3)
        W[..., 0] = u_axis
        V[..., 0] = cross_rows(u_axis.reshape(M * n, 3), lever).reshape(M, n, 3)
        for k in range(3):
            u = u_rot[..., k]
            W[..., 1 + k] = u
            V[..., 1 + k] = cross_rows(u.reshape(M * n, 3), lever).reshape(M, n, 3)
            V[..., 4 + k] = u_trans[..., k]
        W = np.swapaxes(W, 1, 2).reshape(M, 3, n * PARAMS_PER_JOINT)
        V = np.swapaxes(V, 1, 2).reshape(M, 3, n * PARAMS_PER_JOINT)
        Rt = np.swapaxes(R_bf, 1, 2)
        return T_bf, np.concatenate([Rt @ W, Rt @ V], axis=1)

    # One IK for every robot (it needs only n_joints and flange_jacobian): Robot's damped Gauss-Newton.
    ik = Robot.ik


# urdf_parser_py reports unknown tags through a module-level hook that prints to stderr: pointed at the
# log for the duration of one parse (under a lock, the hook being global).
_PARSE_LOCK = threading.Lock()


def _parse(urdf: str):
    """The parsed URDF model (urdf_parser_py ``Robot``), or ``UrdfError("bad_urdf", ...)``."""
    import xml.etree.ElementTree as ET

    from urdf_parser_py import xml_reflection
    from urdf_parser_py.urdf import URDF
    from urdf_parser_py.xml_reflection import core

    if not isinstance(urdf, str) or not urdf.strip():
        raise UrdfError("bad_urdf", "robot.urdf must be the URDF text (a non-empty string)")
    with _PARSE_LOCK:
        hooks = core.on_error, xml_reflection.on_error
        core.on_error = xml_reflection.on_error = lambda message: log.info("URDF: %s", message)
        try:
            # bytes: ElementTree refuses a str that carries an XML encoding declaration
            return URDF.from_xml_string(urdf.encode("utf-8"))
        except (ET.ParseError, core.ParseError, ValueError, TypeError, AssertionError, AttributeError,
                KeyError, IndexError) as e:
            # The parser's own errors and those of its attribute readers on malformed values.
            text = " ".join(str(e).split())
            raise UrdfError("bad_urdf", f"not a valid URDF: {text[:300]}") from None
        finally:
            core.on_error, xml_reflection.on_error = hooks


def _origin(joint) -> np.ndarray:
    """The joint's ``<origin xyz rpy>`` as a (4, 4) pose (URDF rpy: fixed-axis roll, pitch, yaw)."""
    T = np.eye(4)
    if joint.origin is None:
        return T
    xyz = np.zeros(3) if joint.origin.xyz is None else np.asarray(joint.origin.xyz, dtype=float)
    rpy = np.zeros(3) if joint.origin.rpy is None else np.asarray(joint.origin.rpy, dtype=float)
    if xyz.shape != (3,) or rpy.shape != (3,) or not (np.all(np.isfinite(xyz)) and np.all(np.isfinite(rpy))):
        raise UrdfError("bad_urdf", f"joint {joint.name!r} origin must hold finite xyz and rpy 3-vectors")
    T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # lowercase: extrinsic x, y, z = Rz Ry Rx
    T[:3, 3] = xyz
    return T
