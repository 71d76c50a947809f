"""ROS 2 bags in: a rosbag2 (MCAP or sqlite3 storage) read as the contract's messages.

A bag is read with the ``rosbags`` package (pure Python, no ROS install), its
CDR messages decoded with the typestore of the bag's ROS distribution (Jazzy
when the bag does not say). Each message type becomes what the estimator reads:

- ``sensor_msgs/msg/JointState`` -> ``joint_states``: the header stamp, the names
  kept (the estimator matches them to the robot's joints and ignores the rest,
  e.g. gripper fingers), ``seq`` numbered in the bag's order (ROS has none);
- ``sensor_msgs/msg/Image`` and ``CompressedImage`` -> ``camera/target``: eyesync's
  own detector (:mod:`clients.vision.targets`) on each image, with the Setup's
  ``target``, stamped with the image's header stamp; an image without a usable
  board is counted by reason and skipped;
- an image in which no part of the board is found (``no_board``), when the Setup has a
  ``line_plane``: a line image -> ``camera/line``, the dark line's centre on
  ``BagOptions.line_rows`` rows (:func:`clients.vision.lines.detect_line`), the rows
  whose point is off the image's one line left out (:func:`clients.vision.lines.one_line`); with fewer than
  two points (neither board nor line) it stays skipped as ``no_board``. An image
  showing part of the board (``partial_board``) is never read as a line image;
- ``sensor_msgs/msg/CameraInfo`` -> the Setup's ``camera`` where the Setup has none;
- ``tf2_msgs/msg/TFMessage`` (``/tf``, ``/tf_static``) -> ``flange_pose``: the
  composed chain ``base_link -> flange_link``, only when the bag has no joint
  states;
- ``std_msgs/msg/String`` on ``/robot_description`` -> the Setup's ``robot`` as a
  URDF robot, where the Setup has none and joint states need one.

What the bag holds fills in where the Setup is silent; where both say something
the Setup wins. Topics not named by :class:`BagOptions` are not read.

A ROS message's stamps, image pixels and CDR decoding are read as the live
ROS 2 bridge reads them (:mod:`clients.ros2.messages`),
and the images go through ``eyesync detect``'s detector: a bag gives the
messages that the live robot and camera would have sent. Both live in
``clients/``; this input adapter imports them, the one place in ``service/``
that does.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from eyesync.clients.ros2 import messages as ros2_msgs
from eyesync.factors.errors import EyesyncError

log = logging.getLogger(__name__)

JOINT_STATE = "sensor_msgs/msg/JointState"
IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
STRING = "std_msgs/msg/String"

DEFAULT_TF_SIGMA = {"rot": 1e-4, "trans": 1e-4}
"""1-sigma of a ``flange_pose`` from tf (rad, m): tf carries no uncertainty; about a robot's repeatability."""

class BagError(EyesyncError):
    """A bag that cannot be used, or options that do not fit it."""


@dataclass(frozen=True)
class BagOptions:
    """How a bag is read: its topics, the tf chain, and the user's Setup (what the bag does not say).

    Attributes
    ----------
    setup : dict, optional
        The user's Setup, possibly partial (no robot, camera or target): the bag fills the gaps.
    joint_states, image, camera_info, tf, tf_static, robot_description : str
        Topic names. ``image`` may carry ``sensor_msgs/msg/Image`` or ``CompressedImage``; when the
        named topic is absent but ``<image>/compressed`` is there, that one is read.
    base_link, flange_link : str, optional
        Ends of the tf chain that is the flange pose, and of a URDF robot's chain. By default a URDF
        Setup robot's, else ``base_link`` and ``tool0`` where tf has them, else the two ends of a tf tree
        that is a single chain.
    tf_sigma : dict
        ``{"rot": rad, "trans": m}`` of each ``flange_pose``.
    min_corners : int, optional
        Fewest points of a detection (the detector's default: half the board's).
    line_rows : int
        Rows of a line image the line detector samples: ``round(20 + k (H - 40) / (line_rows - 1))``,
        ``k = 0 .. line_rows - 1`` (20 px clear of the top and bottom), as the simulated cell's vision node.
    """

    setup: dict | None = None
    joint_states: str = "/joint_states"
    image: str = "/camera/color/image_raw"
    camera_info: str = "/camera/color/camera_info"
    tf: str = "/tf"
    tf_static: str = "/tf_static"
    robot_description: str = "/robot_description"
    base_link: str | None = None
    flange_link: str | None = None
    tf_sigma: dict = field(default_factory=lambda: dict(DEFAULT_TF_SIGMA))
    min_corners: int | None = None
    line_rows: int = 30


# ----------------------------------------------------------------------------
# Conversions of single messages
# ----------------------------------------------------------------------------


def camera_from_info(width: int, height: int, K, D, model: str, source: str) -> dict:
    """The contract's Setup ``camera`` from a ROS camera_info's size, K (9 or 3x3), D and distortion model.

    ``plumb_bob`` (and ``rational_polynomial`` whose k4..k6 are 0) is the contract's OpenCV model
    ``[k1, k2, p1, p2, k3]``; an empty D is no distortion. Raises :class:`BagError` naming ``source``
    for a camera the contract cannot express (an uncalibrated K of zeros, another model).
    """
    K = np.asarray(K, dtype=float).reshape(3, 3)
    D = np.asarray(D, dtype=float).ravel()
    if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer)) and width > 0
            and height > 0):
        raise BagError(f"{source}: width and height must be positive, got {width} x {height}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0.0 or K[1, 1] <= 0.0 or K[2, 2] == 0.0:
        raise BagError(f"{source}: K is not a calibrated camera matrix (fx, fy > 0): {K.tolist()}")
    K = K / K[2, 2]
    if np.any(np.abs(K[[1, 2, 2], [0, 0, 1]]) > 1e-12):
        raise BagError(f"{source}: K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    model = (model or "").strip()
    if D.size == 0 or not np.any(D):
        dist = np.zeros(5)
    elif model in ("plumb_bob", "rational_polynomial") and D.size in (4, 5) or (
            model == "rational_polynomial" and D.size == 8 and not np.any(D[5:])):
        dist = D[:5]
    else:
        raise BagError(f"{source}: distortion model {model!r} with {D.size} coefficients is not the contract's "
                       f"[k1, k2, p1, p2, k3] (plumb_bob); give the camera in the Setup")
    if not np.all(np.isfinite(dist)):
        raise BagError(f"{source}: D holds a non-finite value: {D.tolist()}")
    return {"width": int(width), "height": int(height), "K": K.tolist(), "dist": [float(d) for d in dist]}


def read_camera_info_yaml(path: str | Path) -> dict:
    """The Setup ``camera`` from a ROS camera_info YAML file (``camera_calibration``'s, or ``eyesync export``'s)."""
    import yaml

    try:
        obj = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as err:
        raise BagError(f"cannot read camera_info {path}: {err}") from None
    if not isinstance(obj, dict):
        raise BagError(f"{path}: not a camera_info YAML mapping")
    try:
        return camera_from_info(obj["image_width"], obj["image_height"], obj["camera_matrix"]["data"],
                                (obj.get("distortion_coefficients") or {}).get("data") or [],
                                obj.get("distortion_model", "plumb_bob"), str(path))
    except (KeyError, TypeError, ValueError) as err:
        raise BagError(f"{path}: camera_info needs image_width, image_height, camera_matrix.data (9 numbers), "
                       f"distortion_coefficients.data: {type(err).__name__}: {err}") from None


def urdf_links(text: str, source: str) -> tuple[list[str], dict[str, str]]:
    """The links of a URDF and each joint's child -> parent link; raises :class:`BagError` for bad XML."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as err:
        raise BagError(f"{source}: not URDF XML: {err}") from None
    if root.tag != "robot":
        raise BagError(f"{source}: not a URDF (root element <{root.tag}>, expected <robot>)")
    links = [link.get("name") for link in root.findall("link") if link.get("name")]
    parent = {}
    for joint in root.findall("joint"):
        p, c = joint.find("parent"), joint.find("child")
        if p is not None and c is not None:
            parent[c.get("link")] = p.get("link")
    return links, parent


def robot_from_urdf(text: str, base_link: str | None, flange_link: str | None, source: str) -> dict:
    """The Setup's URDF ``robot``: ``{"urdf": text, "base_link", "flange_link"}``.

    ``base_link`` defaults to the URDF's root link, ``flange_link`` to ``tool0`` (ROS-Industrial's
    flange) or ``flange`` where the URDF has one; both must be links of the URDF, the flange below the base.
    """
    links, parent = urdf_links(text, source)
    roots = [link for link in links if link not in parent]
    if base_link is None:
        if len(roots) != 1:
            raise BagError(f"{source}: give --base-link (the URDF's root links: {', '.join(roots) or 'none'})")
        base_link = roots[0]
    if flange_link is None:
        flange_link = next((name for name in ("tool0", "flange") if name in links), None)
        if flange_link is None:
            raise BagError(f"{source}: give --flange-link (no tool0 or flange link; the URDF's links: "
                           f"{', '.join(links)})")
    for name, what in ((base_link, "base link"), (flange_link, "flange link")):
        if name not in links:
            raise BagError(f"{source}: the {what} {name!r} is not a link of the URDF (links: {', '.join(links)})")
    link = flange_link
    while link != base_link:
        if link not in parent:
            raise BagError(f"{source}: {flange_link!r} is not below {base_link!r} in the URDF")
        link = parent[link]
    return {"urdf": text, "base_link": base_link, "flange_link": flange_link}


def robot_from_name_or_file(value: str, base_link: str | None = None, flange_link: str | None = None) -> dict:
    """``--robot``: a built-in robot by name (:data:`factors.robots.BUILTIN_ROBOTS`), or a ``.urdf`` file."""
    from eyesync.factors.robots import BUILTIN_ROBOTS

    if value in BUILTIN_ROBOTS:
        return BUILTIN_ROBOTS[value].to_contract()
    path = Path(value)
    if path.suffix.lower() == ".urdf" or path.is_file():
        try:
            text = path.read_text()
        except OSError as err:
            raise BagError(f"cannot read robot {value}: {err.strerror or err}") from None
        return robot_from_urdf(text, base_link, flange_link, value)
    raise BagError(f"--robot {value!r}: neither a built-in robot ({', '.join(BUILTIN_ROBOTS)}) nor a URDF file")


def parse_target_text(text: str) -> dict:
    """``TYPE:COLSxROWS:SQUARE[:MARKER:DICT]`` (e.g. ``charuco:5x7:0.034:0.028:DICT_6X6_250``) as a Setup ``target``.

    COLS and ROWS count squares (circles) along the target's x and y, SQUARE and MARKER are in m;
    the result is validated as the detector validates a Setup's target.
    """
    from eyesync.clients.vision.targets import TargetSpec

    parts = text.split(":")
    usage = f"--target {text!r}: expected TYPE:COLSxROWS:SQUARE[:MARKER[:DICT]], e.g. charuco:5x7:0.034:0.028"
    if not 3 <= len(parts) <= 5:
        raise BagError(usage)
    try:
        cols, rows = (int(v) for v in parts[1].lower().split("x"))
        target = {"type": parts[0].lower(), "cols": cols, "rows": rows, "square": float(parts[2])}
        if len(parts) >= 4:
            target["marker"] = float(parts[3])
        if len(parts) == 5:
            target["dictionary"] = parts[4]
    except ValueError:
        raise BagError(usage) from None
    TargetSpec.from_json(target)  # a bad value: its TargetError names the field
    return target


def transform_matrix(transform) -> np.ndarray:
    """A ``geometry_msgs/Transform`` as a 4x4 pose, shape (4, 4) (``T_parent_child`` of its tf edge)."""
    from scipy.spatial.transform import Rotation

    q = transform.rotation
    quat_xyzw = np.array([q.x, q.y, q.z, q.w], dtype=float)
    norm = np.linalg.norm(quat_xyzw)
    if not np.isfinite(norm) or abs(norm - 1.0) > 1e-3:
        raise ValueError(f"rotation quaternion has norm {norm:.6g}, expected 1")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat_xyzw / norm).as_matrix()  # scipy's order is (x, y, z, w), as ROS's
    T[:3, 3] = [transform.translation.x, transform.translation.y, transform.translation.z]
    if not np.all(np.isfinite(T)):
        raise ValueError("translation holds a non-finite value")
    return T


def _frame(name: str) -> str:
    return name.lstrip("/")  # tf2 in ROS 2 takes "/a" and "a" alike


class TfChain:
    """The latest transform of each tf edge, and the chain ``T_base_flange`` composed from them.

    Each edge is a child frame's pose in its parent (``T_parent_child``). Edges of ``/tf`` are taken at
    their latest value when another edge of the chain moves: exact when the chain's moving edges are
    published together, as ``robot_state_publisher`` does, at one stamp.

    Parameters
    ----------
    base, flange : str
        Frame names of the chain's ends.
    """

    def __init__(self, base: str, flange: str):
        self.base, self.flange = base, flange
        self._edges: dict[str, tuple[str, np.ndarray]] = {}  # child -> (parent, T_parent_child)
        self._path: list[str] | None = None  # children from the flange up to the base's child

    def set(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        old = self._edges.get(child)
        if old is None or old[0] != parent:
            self._path = None  # the tree changed: find the path again
        self._edges[child] = (parent, T_parent_child)

    def on_chain(self, child: str) -> bool:
        path = self.path()
        return path is not None and child in path

    def path(self) -> list[str] | None:
        """The frames from the flange up to (not including) the base, or None while they do not connect."""
        if self._path is None:
            path, frame = [], self.flange
            while frame != self.base:
                if frame not in self._edges or len(path) > len(self._edges):
                    return None
                path.append(frame)
                frame = self._edges[frame][0]
            self._path = path
        return self._path

    def pose(self) -> np.ndarray | None:
        """``T_base_flange``, shape (4, 4), or None while the chain is incomplete."""
        path = self.path()
        if path is None:
            return None
        T = np.eye(4)
        for child in reversed(path):  # base side first: T_base_a @ T_a_b @ ... @ T_z_flange
            T = T @ self._edges[child][1]
        return T


def infer_chain(edges: set[tuple[str, str]], base: str | None, flange: str | None) -> tuple[str, str]:
    """The tf chain's ends: as given, else ``base_link`` / ``tool0`` where tf has them, else a lone chain's ends."""
    parents = {p for p, _ in edges}
    children = {c for _, c in edges}
    frames = parents | children
    roots, leaves = sorted(parents - children), sorted(children - parents)
    if base is None:
        base = "base_link" if "base_link" in frames else (roots[0] if len(roots) == 1 and len(leaves) == 1 else None)
    if flange is None:
        flange = "tool0" if "tool0" in frames else (leaves[0] if len(roots) == 1 and len(leaves) == 1 else None)
    if base is None or flange is None:
        raise BagError(f"tf: give --base-link and --flange-link (frames in the bag's tf: {', '.join(sorted(frames))})")
    return base, flange


# ----------------------------------------------------------------------------
# The bag
# ----------------------------------------------------------------------------


@dataclass
class BagContents:
    """What a first pass over the small topics found.

    Attributes
    ----------
    camera : dict or None
        The Setup ``camera`` of the first CameraInfo.
    camera_error : str or None
        Why that CameraInfo is not a contract camera (then ``camera`` is None).
    urdf : str or None
        The first ``/robot_description``.
    tf_edges : set of (str, str)
        Every ``(parent, child)`` frame pair of ``/tf`` and ``/tf_static``.
    """

    camera: dict | None = None
    camera_error: str | None = None
    urdf: str | None = None
    tf_edges: set = field(default_factory=set)


class RosbagInput:
    """One bag as contract messages: ``messages()`` yields ``(topic, payload dict)``, the Setup first.

    Parameters
    ----------
    path : str or Path
        A rosbag2 folder, or one of its ``.mcap`` / ``.db3`` files.
    options : BagOptions, optional
    on_problem : callable, optional
        Gets a one-line note for each thing met and set aside (skipped images by reason, undecodable
        messages, where the camera or robot came from); by default logged as warnings.

    Attributes
    ----------
    images : clients.vision.detect.Summary
        Images found and skipped, by reason (after ``messages()`` ran).
    counts : Counter
        Messages produced, by contract topic.
    skipped : Counter
        Bag messages set aside, by ``"<topic>: <reason>"``.
    """

    def __init__(self, path: str | Path, options: BagOptions | None = None,
                 on_problem: Callable[[str], None] | None = None):
        from eyesync.clients.vision.detect import Summary

        self.path = Path(path)
        self.options = options or BagOptions()
        self._note = on_problem or (lambda text: log.warning("%s: %s", self.path, text))
        self.images = Summary()
        self.counts: Counter = Counter()
        self.skipped: Counter = Counter()

    # -- opening --------------------------------------------------------------------------------

    def _open(self):
        from rosbags.rosbag2 import Reader

        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as err:  # rosbags raises its own errors, OSError, YAML errors: all mean unreadable
            raise BagError(f"{self.path}: cannot read the bag: {type(err).__name__}: {err}") from None
        return reader

    def _typestore(self, reader):
        # Humble's store for a Humble bag; Jazzy's otherwise (these types hash alike in both).
        return ros2_msgs.typestore("humble" if (reader.ros_distro or "").lower().startswith("humble") else "jazzy")

    def _image_topic(self, by_topic: dict[str, list]) -> str:
        """The image topic read: ``options.image``, or ``<image>/compressed`` when only that one is there."""
        image_topic = self.options.image
        if image_topic not in by_topic and f"{image_topic}/compressed" in by_topic:
            image_topic = f"{image_topic}/compressed"
        return image_topic

    def _no_image_topic(self, by_topic: dict[str, list]) -> BagError:
        images = sorted(t for t, cs in by_topic.items() if any(c.msgtype in (IMAGE, COMPRESSED_IMAGE) for c in cs))
        return BagError(f"{self.path}: no topic {self.options.image} in the bag (its image topics: "
                        f"{', '.join(images) or 'none'}; --image names another)")

    @staticmethod
    def _by_topic(reader) -> dict[str, list]:
        by_topic: dict[str, list] = {}
        for c in reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        return by_topic

    def _connections(self, reader) -> dict[str, list]:
        """The connections of each role, checked for their types."""
        o = self.options
        by_topic = self._by_topic(reader)
        image_topic = self._image_topic(by_topic)
        roles = {"joint_states": (o.joint_states, (JOINT_STATE,)), "image": (image_topic, (IMAGE, COMPRESSED_IMAGE)),
                 "camera_info": (o.camera_info, (CAMERA_INFO,)), "tf": (o.tf, (TF_MESSAGE,)),
                 "tf_static": (o.tf_static, (TF_MESSAGE,)), "robot_description": (o.robot_description, (STRING,))}
        found = {}
        for role, (topic, types) in roles.items():
            conns = by_topic.get(topic, [])
            wrong = sorted({c.msgtype for c in conns if c.msgtype not in types})
            if wrong:
                raise BagError(f"{self.path}: topic {topic} carries {', '.join(wrong)}, expected "
                               f"{' or '.join(types)} (--{role.replace('_', '-')} names another topic)")
            found[role] = conns
        if not found["image"]:
            raise self._no_image_topic(by_topic)
        if not found["joint_states"] and not (found["tf"] or found["tf_static"]):
            raise BagError(f"{self.path}: neither joint states on {o.joint_states} nor tf on {o.tf} "
                           f"(--joint-states, --tf name other topics)")
        return found

    def _skip(self, topic: str, skip: ros2_msgs.Skip) -> None:
        """Count a bag message set aside; the first of each kind is noted."""
        key = f"{topic}: {skip.reason}"
        if not self.skipped[key]:
            self._note(f"{topic}: {skip.detail}; such messages are skipped")
        self.skipped[key] += 1

    def _decode(self, typestore, raw, conn):
        """The message, or None (counted) when its bytes do not decode."""
        try:
            return ros2_msgs.decode(typestore, raw, conn.msgtype)
        except ros2_msgs.Skip as skip:
            self._skip(conn.topic, skip)
        except Exception as err:  # noqa: BLE001 - rosbags' decoder meets cut bytes with assorted errors
            self._skip(conn.topic, ros2_msgs.Skip("bad_cdr", f"{conn.msgtype}: {type(err).__name__}: {err}"))
        return None

    def _scan(self, reader, typestore, conns: dict[str, list]) -> BagContents:
        """First pass, over the small topics only: camera_info, robot_description, tf frames."""
        contents = BagContents()
        small = conns["camera_info"] + conns["robot_description"]
        if not conns["joint_states"]:  # tf is read only for want of joint states
            small += conns["tf"] + conns["tf_static"]
        if not small:
            return contents
        for conn, _, raw in reader.messages(connections=small):
            msg = self._decode(typestore, raw, conn)
            if msg is None:
                continue
            if conn.msgtype == CAMERA_INFO:
                if contents.camera is None and contents.camera_error is None:
                    try:
                        contents.camera = camera_from_info(int(msg.width), int(msg.height), msg.k, msg.d,
                                                           msg.distortion_model, f"{self.path}: {conn.topic}")
                    except BagError as err:  # an error only where the Setup has no camera of its own
                        contents.camera_error = str(err)
            elif conn.msgtype == STRING:
                if contents.urdf is None:
                    contents.urdf = msg.data
            else:
                contents.tf_edges.update((_frame(t.header.frame_id), _frame(t.child_frame_id)) for t in msg.transforms)
        return contents

    # -- the Setup ------------------------------------------------------------------------------

    def _setup(self, contents: BagContents, conns: dict[str, list]) -> dict:
        """The user's Setup, its gaps filled from the bag: camera from CameraInfo, robot from the URDF."""
        o = self.options
        setup = dict(o.setup or {})
        if "camera" not in setup:
            if contents.camera_error is not None:
                raise BagError(contents.camera_error)
            if contents.camera is None:
                raise BagError(f"{self.path}: no camera: the Setup has none and the bag no CameraInfo on "
                               f"{o.camera_info} (give --camera-info FILE.yaml or a Setup with a camera)")
            setup["camera"] = contents.camera
            self._note(f"camera from {o.camera_info}")
        elif contents.camera is not None and not _same_camera(setup["camera"], contents.camera):
            self._note(f"the Setup's camera differs from {o.camera_info}'s; the Setup's is used")
        if "target" not in setup:
            raise BagError(f"{self.path}: no target: give --target TYPE:COLSxROWS:SQUARE[:MARKER:DICT] or a Setup "
                           f"with one (the detector needs to know the board)")
        if "robot" not in setup and conns["joint_states"]:
            if contents.urdf is None:
                raise BagError(f"{self.path}: no robot: the Setup has none and the bag no {o.robot_description} "
                               f"(give --robot NAME|FILE.urdf or a Setup with a robot)")
            setup["robot"] = robot_from_urdf(contents.urdf, o.base_link, o.flange_link,
                                             f"{self.path}: {o.robot_description}")
            self._note(f"robot from {o.robot_description} ({setup['robot']['base_link']} -> "
                       f"{setup['robot']['flange_link']})")
        return setup

    # -- the messages ---------------------------------------------------------------------------

    def messages(self) -> Iterator[tuple[str, dict]]:
        """``("setup", Setup)``, then ``joint_states``, ``camera/target``, ``camera/line`` or ``flange_pose``, in the
        bag's order."""
        from eyesync.clients.vision.detect import camera_size, target_from_setup
        from eyesync.clients.vision.targets import Rejected, TargetDetector

        reader = self._open()
        try:
            typestore = self._typestore(reader)
            conns = self._connections(reader)
            contents = self._scan(reader, typestore, conns)
            setup = self._setup(contents, conns)
            spec, _ = target_from_setup(setup)
            size = camera_size(setup)
            detector = TargetDetector(spec, min_corners=self.options.min_corners)
            lines = setup.get("line_plane") is not None  # images without the board are line images
            chain = None
            image_topic = conns["image"][0].topic
            wanted = conns["joint_states"] + conns["image"]
            if not conns["joint_states"]:
                robot = setup.get("robot") if isinstance(setup.get("robot"), dict) else {}
                base, flange = infer_chain(contents.tf_edges, self.options.base_link or robot.get("base_link"),
                                           self.options.flange_link or robot.get("flange_link"))
                chain = TfChain(base, flange)
                wanted += conns["tf"] + conns["tf_static"]
                self._note(f"flange poses from tf, {base} -> {flange} (the bag has no joint states)")
            yield "setup", setup
            self.counts["setup"] += 1
            seq = Counter()
            for conn, _, raw in reader.messages(connections=wanted):
                msg = self._decode(typestore, raw, conn)
                if msg is None:
                    continue
                if conn.msgtype == JOINT_STATE:
                    out = self._joint_state(msg, seq["joint_states"], conn.topic)
                    topic = "joint_states"
                elif conn.msgtype == TF_MESSAGE:
                    out = self._flange_pose(msg, chain, seq["flange_pose"], conn.topic)
                    topic = "flange_pose"
                else:
                    topic, out = self._detection(msg, conn, seq, detector, size, Rejected, lines)
                if out is not None:
                    seq[topic] += 1
                    self.counts[topic] += 1
                    yield topic, out
        finally:
            reader.close()
        if self.images.skipped:
            self._note(f"{image_topic}: {self.images.line()}")
        if self.counts["camera/line"]:
            self._note(f"{image_topic}: {self.counts['camera/line']} line images (camera/line), "
                       f"{self.counts['camera/target']} board images")
        if chain is not None and not self.counts["flange_pose"]:
            self._note(f"tf never connected {chain.base} -> {chain.flange}: no flange pose")

    def image_frames(self) -> Iterator:
        """The images of the image topic alone, in the bag's order, as ``clients.vision.sources.Frame``\\ s
        (``eyesync detect BAG``): named ``frame_<index>``, stamped with their header stamps; one whose
        stamp or pixels cannot be used comes with its ``problem`` instead (counted by the caller)."""
        from eyesync.clients.vision.sources import Frame

        reader = self._open()
        try:
            by_topic = self._by_topic(reader)
            conns = [c for c in by_topic.get(self._image_topic(by_topic), [])]
            wrong = sorted({c.msgtype for c in conns if c.msgtype not in (IMAGE, COMPRESSED_IMAGE)})
            if wrong:
                raise BagError(f"{self.path}: topic {conns[0].topic} carries {', '.join(wrong)}, expected "
                               f"{IMAGE} or {COMPRESSED_IMAGE}")
            if not conns:
                raise self._no_image_topic(by_topic)
            typestore = self._typestore(reader)
            for i, (conn, _, raw) in enumerate(reader.messages(connections=conns)):
                name = f"frame_{i:06d}"
                msg = self._decode(typestore, raw, conn)
                if msg is None:
                    yield Frame(name, None, problem=("bad_cdr", f"{conn.msgtype} does not decode"))
                    continue
                try:
                    stamp = ros2_msgs.stamp_seconds(msg.header.stamp)
                    image = ros2_msgs.image_pixels(msg, conn.msgtype)
                except ros2_msgs.Skip as skip:
                    yield Frame(name, None, problem=(skip.reason, skip.detail))
                    continue
                yield Frame(name, stamp, image)
        finally:
            reader.close()

    def _joint_state(self, msg, seq: int, topic: str) -> dict | None:
        """The contract's JointState, names kept (the estimator matches them to the robot's joints)."""
        try:
            stamp = ros2_msgs.stamp_seconds(msg.header.stamp)
            names, position = list(msg.name), np.asarray(msg.position, dtype=float)
            if not position.size:
                raise ros2_msgs.Skip("no_position", "a JointState without positions")
            if names and len(names) != position.size:
                raise ros2_msgs.Skip("bad_lengths", f"{len(names)} names but {position.size} positions")
        except ros2_msgs.Skip as skip:
            self._skip(topic, skip)
            return None
        out = {"stamp": stamp, "seq": seq, "position": position.tolist()}
        if names:
            out["name"] = names
        return out

    def _flange_pose(self, msg, chain: TfChain, seq: int, topic: str) -> dict | None:
        moved = None
        for t in msg.transforms:
            try:
                T = transform_matrix(t.transform)
            except ValueError as err:
                self._skip(topic, ros2_msgs.Skip("bad_transform", f"{_frame(t.header.frame_id)} -> "
                                                                  f"{_frame(t.child_frame_id)}: {err}"))
                continue
            child = _frame(t.child_frame_id)
            chain.set(_frame(t.header.frame_id), child, T)
            if topic == self.options.tf and chain.on_chain(child):
                moved = t.header  # a static edge alone does not make a new pose
        if moved is None:
            return None
        try:
            stamp = ros2_msgs.stamp_seconds(moved.stamp)
        except ros2_msgs.Skip as skip:
            self._skip(topic, skip)
            return None
        T_base_flange = chain.pose()
        return {"stamp": stamp, "seq": seq, "T_base_flange": T_base_flange.tolist(),
                "sigma": dict(self.options.tf_sigma)}

    def _detection(self, msg, conn, seq: Counter, detector, size, Rejected,
                   lines: bool) -> tuple[str, dict | None]:
        """``("camera/target", TargetDetection)``, ``("camera/line", LineDetection)``, or ``(topic, None)``
        (``clients.vision.detect.image_message``: the detector and the line reading of ``eyesync detect``)."""
        from eyesync.clients.vision.detect import image_message

        problem = None
        try:
            stamp = ros2_msgs.stamp_seconds(msg.header.stamp)
            image = ros2_msgs.image_pixels(msg, conn.msgtype)
            h, w = image.shape[:2]
            if size is not None and (w, h) != tuple(size):
                problem = ("wrong_size", f"{w} x {h} px, the Setup's camera is {size[0]} x {size[1]}")
            else:
                topic, message = image_message(image, detector, stamp, seq, lines=lines,
                                               line_rows=self.options.line_rows)
        except ros2_msgs.Skip as skip:
            problem = (skip.reason, skip.detail)
        except Rejected as rejected:
            problem = (rejected.reason, rejected.detail)
        if problem is not None:
            self.images.skipped[problem[0]] += 1
            log.info("%s: image %d skipped: %s (%s)", conn.topic, self.images.images, *problem)
            return "camera/target", None
        self.images.found += 1  # an image that gave a detection, the board's or a line's
        return topic, message


def _same_camera(a: dict, b: dict) -> bool:
    try:
        return (a.get("width") == b["width"] and a.get("height") == b["height"]
                and np.allclose(a["K"], b["K"], rtol=1e-6, atol=1e-9)
                and np.allclose(list(a["dist"]) + [0.0] * (5 - len(a["dist"])), b["dist"], atol=1e-9))
    except (KeyError, TypeError, ValueError):
        return False


def bag_messages(path: str | Path, options: BagOptions | None = None,
                 on_problem: Callable[[str], None] | None = None) -> Iterator[tuple[str, dict]]:
    """The contract messages of one bag, the Setup first (see :class:`RosbagInput`)."""
    return RosbagInput(path, options, on_problem).messages()
