"""Parse and validate every contract message at the boundary (docs/contract.md).

``parse(topic, payload)`` turns one JSON payload into a frozen dataclass with
numpy arrays, or raises ``MessageError`` whose ``reason`` is a short stable
code for counting and whose text names the field and the shape, e.g.
``camera/target: corners[3] must be [u, v], got 3 numbers``. Nothing that
passes here can hold NaN, infinities, booleans posing as numbers or arrays of
the wrong shape, so the estimator never checks again.

Rejection reasons (stable, snake_case):

``bad_json``, ``not_object``, ``missing_field``, ``wrong_type``, ``non_finite``,
``wrong_length``, ``too_large``, ``mismatched_lengths``, ``too_few_points``,
``out_of_range``, ``not_rotation``, ``unknown_topic``, ``unsupported``, ``unknown_joint_names``,
``bad_urdf``, ``unknown_link`` (a URDF robot: not a URDF, a link its chain needs is absent),
``no_robot`` (joint states, but the Setup has no robot: it expects flange poses);
after parsing, ``service.plausibility`` (physically impossible values): ``implausible_camera``,
``implausible_robot``, ``implausible_setup``, ``joint_limit``, ``outside_image``, ``stamp_window``, ``too_far``.

``SCHEMAS`` holds a JSON Schema (draft-07) per logged topic, so that tools such
as Foxglove can open the MCAP logs; validation itself is done here in code,
not by a schema library.
"""

from __future__ import annotations

import contextvars
import json
import logging
import math
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np
import orjson

from eyesync.factors.camera import Camera
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import MAX_JOINTS, Robot

logger = logging.getLogger(__name__)

TOPICS = ("setup", "joint_states", "camera/target", "camera/line", "flange_pose", "camera/target_pose")
_NO_BOOLS: contextvars.ContextVar[bool] = contextvars.ContextVar("eyesync_no_bools", default=False)

MAX_PAYLOAD_BYTES = 8 * 1024 * 1024
MAX_POINTS = 100_000
MAX_ABS_STAMP = 1e10  # s; about 317 years, so any real clock, but not garbage
MAX_SEQ = 2**63  # seq must fit an int64 for whoever stores it
ROTATION_TOL = 1e-6
DEFAULT_SIGMA_ROT = 0.05  # rad
DEFAULT_SIGMA_TRANS = 0.01  # m


class MessageError(EyesyncError, ValueError):
    """A message that breaks the contract.

    Attributes
    ----------
    reason : str
        Short stable snake_case code, used to count rejections by kind.
    topic : str or None
        The topic the message came on, once known.
    """

    def __init__(self, reason: str, message: str, topic: str | None = None):
        super().__init__(message)
        self.reason = reason
        self.topic = topic


# ----------------------------------------------------------------------------
# Parsed messages
# ----------------------------------------------------------------------------
# eq=False: the fields are numpy arrays, whose == is elementwise, so the
# generated __eq__ would raise; identity equality is the honest one.


@dataclass(frozen=True, eq=False)
class JointState:
    """One sample of the robot's joint angles.

    Attributes
    ----------
    stamp : float
        Robot clock at the sampling step (s).
    seq : int
        Sample counter, +1 per sampling step.
    position : ndarray, shape (n,)
        Joint angles ``q`` (rad), read-only; in the robot's joint order unless ``name`` says otherwise.
    name : tuple of str, or None
        The joint of each position (contract version 2): ``joint_state_in_robot_order`` matches them to
        the robot's joints and drops the others (gripper fingers).
    """

    stamp: float
    seq: int
    position: np.ndarray
    name: tuple[str, ...] | None = None


@dataclass(frozen=True, eq=False)
class TargetDetection:
    """Detected corners of the calibration board in one image.

    Attributes
    ----------
    stamp : float
        Camera clock of the image (s).
    seq : int
        Image counter.
    corners : ndarray, shape (N, 2)
        Pixels ``(u, v)`` (OpenCV convention), N >= 4, read-only.
    object_points : ndarray, shape (N, 3)
        The matching board points in the target frame (m), read-only.
    """

    stamp: float
    seq: int
    corners: np.ndarray
    object_points: np.ndarray


@dataclass(frozen=True, eq=False)
class LineDetection:
    """Detected centre pixels of the followed line in one image.

    Attributes
    ----------
    stamp : float
        Camera clock of the image (s).
    seq : int
        Image counter.
    points : ndarray, shape (N, 2)
        Pixels ``(u, v)``, N >= 2, not matched to physical line points, read-only.
    """

    stamp: float
    seq: int
    points: np.ndarray


@dataclass(frozen=True, eq=False)
class FlangePose:
    """One sample of the flange pose, for a robot that reports its tool pose instead of joint angles (v2).

    Attributes
    ----------
    stamp : float
        Robot clock at the sampling step (s).
    seq : int
        Sample counter, +1 per sampling step.
    T_base_flange : ndarray, shape (4, 4)
        Flange pose in the base frame, rotation exactly orthonormal, read-only.
    sigma_rot : float
        1-sigma of the rotation, per axis (rad).
    sigma_trans : float
        1-sigma of the translation, per axis (m).
    """

    stamp: float
    seq: int
    T_base_flange: np.ndarray
    sigma_rot: float
    sigma_trans: float


@dataclass(frozen=True, eq=False)
class TargetPose:
    """The board pose measured in one image, for a vision side that reports poses, not corners (v2).

    Attributes
    ----------
    stamp : float
        Camera clock of the image (s).
    seq : int
        Image counter.
    T_camera_target : ndarray, shape (4, 4)
        Board pose in the camera frame, rotation exactly orthonormal, read-only.
    sigma_rot : float
        1-sigma of the rotation, per axis (rad).
    sigma_trans : float
        1-sigma of the translation, per axis (m).
    """

    stamp: float
    seq: int
    T_camera_target: np.ndarray
    sigma_rot: float
    sigma_trans: float


@dataclass(frozen=True, eq=False)
class HandEyePrior:
    """Prior on the hand-eye pose.

    Attributes
    ----------
    T_flange_camera : ndarray, shape (4, 4)
        Camera pose in the flange frame, rotation exactly orthonormal, read-only.
    sigma_rot : float
        1-sigma of the rotation, per axis (rad).
    sigma_trans : float
        1-sigma of the translation, per axis (m).
    """

    T_flange_camera: np.ndarray
    sigma_rot: float
    sigma_trans: float


@dataclass(frozen=True, eq=False)
class Setup:
    """The robot, camera and line description sent once by the robot side.

    Attributes
    ----------
    robot : Robot or None
        Nominal kinematics; ``None`` when the robot side sends flange poses instead of joint states
        (contract v2): joint states are then refused.
    camera : Camera
        Prior intrinsics.
    camera_sigma : dict or None
        ``{"f": px, "c": px, "dist": unitless}`` 1-sigma of the intrinsics
        prior; ``None`` holds the intrinsics at the prior.
    hand_eye_prior : HandEyePrior or None
        Prior on ``T_flange_camera``, if any.
    line_plane_normal : ndarray, shape (3,), or None
        Unit normal of the nominal line plane, base frame, read-only; ``None`` when no line is followed
        (contract v2: ``line_plane`` absent).
    line_plane_offset : float or None
        Plane offset (m): the plane is ``normal . p_base = offset``.
    joint_sigma : float or None
        1-sigma of each joint angle per sample (rad).
    pixel_sigma : float or None
        1-sigma of each detected pixel coordinate (px).
    raw : dict
        The validated JSON object as received (unknown fields included).
    kinematic_sigma : dict or None
        ``robot.kinematic_sigma`` as per-link arrays (n,) under "joint_offset", "length", "angle" (None where
        the Setup gives none); ``None`` when absent (eyesync chooses the kinematic model).
    """

    robot: Robot | None
    camera: Camera
    camera_sigma: dict | None
    hand_eye_prior: HandEyePrior | None
    line_plane_normal: np.ndarray | None
    line_plane_offset: float | None
    joint_sigma: float | None
    pixel_sigma: float | None
    raw: dict
    kinematic_sigma: dict | None = None


# ----------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------


def parse(topic: str, payload: bytes | str | dict):
    """Parse and validate one message.

    Parameters
    ----------
    topic : str
        One of ``TOPICS``.
    payload : bytes, str or dict
        The JSON text (UTF-8 bytes or str), or an already decoded object.

    Returns
    -------
    Setup, JointState, TargetDetection, LineDetection, FlangePose or TargetPose

    Raises
    ------
    MessageError
        With ``reason`` and a message ``"<topic>: <field> ..."``.
    """
    if topic == "joint_states" and type(payload) is bytes:
        fast = _joint_state_fast(payload)
        if fast is not None:
            return fast
    parser = _PARSERS.get(topic)
    if parser is None:
        raise MessageError("unknown_topic", f"{topic!r}: unknown topic, expected one of {', '.join(TOPICS)}", topic)
    obj = None
    try:
        obj = _load(payload)
        # The array fast path below cannot tell JSON true/false from 1/0 (numpy casts them):
        # allow it only when the text holds neither word.
        raw = payload if isinstance(payload, (bytes, bytearray)) else (payload.encode() if isinstance(payload, str) else b"true")
        token = _NO_BOOLS.set(b"true" not in raw and b"false" not in raw)
        try:
            return parser(obj)
        finally:
            _NO_BOOLS.reset(token)
    except MessageError as e:
        # Raised from deep helpers without the topic; prefix it once here.
        raise MessageError(e.reason, f"{topic}: {e}", topic) from None


def _load(payload: bytes | str | dict) -> dict:
    """The payload as a JSON object (dict), size- and syntax-checked."""
    if isinstance(payload, dict):
        return payload
    if isinstance(payload, str):
        payload = payload.encode("utf-8", errors="surrogatepass")
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError("wrong_type", f"payload must be JSON bytes, str or dict, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("too_large", f"payload is {len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}")
    try:  # orjson first (a 30-point line frame ~10x faster); the standard decoder says what is wrong
        obj = orjson.loads(payload)
        if type(obj) is dict:
            return obj
    except orjson.JSONDecodeError:  # NaN, Infinity, integers past 64 bits, bad UTF-8 or syntax
        pass
    try:
        text = bytes(payload).decode("utf-8")
    except UnicodeDecodeError as e:
        raise MessageError("bad_json", f"payload is not UTF-8 ({e.reason} at byte {e.start})") from None
    try:
        obj = _DECODER.decode(text)
    except MessageError:
        raise
    except RecursionError:
        raise MessageError("bad_json", "payload nests too deeply") from None
    except ValueError as e:
        # JSONDecodeError, and int() refusing over-long digit strings.
        raise MessageError("bad_json", f"payload is not JSON ({e})") from None
    if not isinstance(obj, dict):
        raise MessageError("not_object", f"payload must be a JSON object, got {_json_type(obj)}")
    return obj


def _reject_constant(name: str):
    # Python's json accepts NaN/Infinity literals, which are not JSON.
    raise MessageError("non_finite", f"payload holds {name}, which is not a finite number")


# One decoder for every message: json.loads with any option builds a new JSONDecoder per call (~5 us, at 1 kHz).
_DECODER = json.JSONDecoder(parse_constant=_reject_constant)


# ----------------------------------------------------------------------------
# Field helpers: each names the field path in its error
# ----------------------------------------------------------------------------


def _json_type(x) -> str:
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "a boolean"
    if isinstance(x, str):
        return "a string"
    if isinstance(x, dict):
        return "an object"
    if isinstance(x, (list, tuple)):
        return f"a list of {len(x)}"
    if _is_number(x):
        return "a number"
    return type(x).__name__


def _numbers(n: int) -> str:
    return "1 number" if n == 1 else f"{n} numbers"


def _is_number(x) -> bool:
    # bool is an int in Python but never a number in the contract.
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _field(obj: dict, key: str, path: str):
    """``obj[key]``, or ``missing_field`` naming ``path``."""
    if key not in obj:
        raise MessageError("missing_field", f"{path} is missing")
    return obj[key]


def _object(x, path: str) -> dict:
    if not isinstance(x, dict):
        raise MessageError("wrong_type", f"{path} must be an object, got {_json_type(x)}")
    return x


def _list(x, path: str, what: str) -> list:
    if isinstance(x, np.ndarray):  # dict payloads built in Python may hold arrays
        x = x.tolist()
    if not isinstance(x, (list, tuple)):
        raise MessageError("wrong_type", f"{path} must be {what}, got {_json_type(x)}")
    return x


def _number(x, path: str) -> float:
    """A finite real number as float."""
    if not _is_number(x):
        raise MessageError("wrong_type", f"{path} must be a number, got {_json_type(x)}")
    try:
        v = float(x)
    except OverflowError:
        raise MessageError("non_finite", f"{path} is too large for a float64") from None
    if not math.isfinite(v):
        raise MessageError("non_finite", f"{path} must be finite, got {v}")
    return v


def _positive(x, path: str) -> float:
    v = _number(x, path)
    if v <= 0.0:
        raise MessageError("out_of_range", f"{path} must be > 0, got {v}")
    return v


def _integer(x, path: str) -> int:
    """An integer; an integral float such as ``3.0`` (as some JSON writers emit) is accepted."""
    if isinstance(x, (float, np.floating)) and not isinstance(x, bool):
        v = _number(x, path)
        if not v.is_integer():
            raise MessageError("wrong_type", f"{path} must be an integer, got {v}")
        return int(v)
    if not _is_number(x):
        raise MessageError("wrong_type", f"{path} must be an integer, got {_json_type(x)}")
    return int(x)


def _vector(x, n: int | tuple[int, ...], path: str, what: str) -> np.ndarray:
    """A list of ``n`` (or any count in ``n``) numbers, shape (n,)."""
    counts = (n,) if isinstance(n, int) else n
    x = _list(x, path, what)
    if len(x) not in counts:
        raise MessageError("wrong_length", f"{path} must be {what}, got {_numbers(len(x))}")
    fast = _fast_array(x, (len(x),))
    if fast is not None:
        return fast
    return np.array([_number(v, f"{path}[{i}]") for i, v in enumerate(x)], dtype=float)


def _matrix(x, rows: int, cols: int, path: str) -> np.ndarray:
    """A nested list of ``rows`` lists of ``cols`` numbers, shape (rows, cols)."""
    x = _list(x, path, f"a {rows}x{cols} matrix (list of {rows} rows)")
    if len(x) != rows:
        raise MessageError("wrong_length", f"{path} must be a {rows}x{cols} matrix, got {len(x)} rows")
    return np.stack([_vector(r, cols, f"{path}[{i}]", f"a row of {cols} numbers") for i, r in enumerate(x)])


def _fast_array(x, shape: tuple[int, ...]) -> np.ndarray | None:
    """``x`` as a finite float array of ``shape`` when it plainly is one (no bools in the text), else None.

    Element-by-element validation costs ~100 us per 30-point detection; a 10-minute log
    holds 180k messages. Anything unusual falls back to the slow path and its precise errors.
    """
    if not _NO_BOOLS.get():
        return None
    try:
        a = np.array(x)
    except (ValueError, TypeError):
        return None
    if a.shape != shape or a.dtype.kind not in "fi" or (a.dtype.kind == "f" and not np.isfinite(a).all()):
        return None
    return a.astype(float, copy=False)


def _points(x, dim: int, path: str, label: str) -> np.ndarray:
    """A list of points of ``dim`` numbers each, shape (N, dim).

    The point count is checked by the caller (``too_large`` first) so that a
    huge list is refused before it is walked.
    """
    fast = _fast_array(x, (len(x), dim))
    if fast is not None:
        return fast
    out = np.empty((len(x), dim))
    for i, p in enumerate(x):
        p = _list(p, f"{path}[{i}]", label)
        if len(p) != dim:
            raise MessageError("wrong_length", f"{path}[{i}] must be {label}, got {_numbers(len(p))}")
        for j, v in enumerate(p):
            out[i, j] = _number(v, f"{path}[{i}][{j}]")
    return out


def _point_list(obj: dict, key: str, path: str, label: str) -> list:
    """The raw list ``obj[key]``, size-limited to ``MAX_POINTS``."""
    x = _list(_field(obj, key, path), path, f"a list of {label}")
    if len(x) > MAX_POINTS:
        raise MessageError("too_large", f"{path} has {len(x)} points, at most {MAX_POINTS}")
    return x


def _stamp(obj: dict) -> float:
    v = _number(_field(obj, "stamp", "stamp"), "stamp")
    if abs(v) >= MAX_ABS_STAMP:
        raise MessageError("out_of_range", f"stamp must be within +-{MAX_ABS_STAMP:g} s, got {v!r}")
    return v


def _seq(obj: dict) -> int:
    v = _integer(_field(obj, "seq", "seq"), "seq")
    if not 0 <= v < MAX_SEQ:
        raise MessageError("out_of_range", f"seq must be a non-negative int64, got {v}")
    return v


def _frozen(a: np.ndarray) -> np.ndarray:
    # The dataclasses are frozen; make their arrays so too.
    a.flags.writeable = False
    return a


# ----------------------------------------------------------------------------
# Per-topic parsers
# ----------------------------------------------------------------------------


def _joint_state_fast(payload: bytes) -> JointState | None:
    """A well-formed joint state in ~3 us (the general path: ~20 us; 1-5 kHz of these, parsed in two processes).

    ``None`` for anything not plainly valid, which then takes the general path and its precise error.
    orjson differs from the standard decoder only where this returns ``None``: it refuses what the
    contract refuses (NaN, Infinity, 1e999), and turns integers beyond 64 bits into floats, which fail
    the ``seq`` type check here (a huge stamp or angle is out of range either way).
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        obj = orjson.loads(payload)
    except orjson.JSONDecodeError:
        return None
    if type(obj) is not dict:
        return None
    stamp, seq, q = obj.get("stamp"), obj.get("seq"), obj.get("position")
    if (type(stamp) is float and abs(stamp) < MAX_ABS_STAMP and type(seq) is int and 0 <= seq < MAX_SEQ
            and type(q) is list and 0 < len(q) <= MAX_JOINTS and all(type(v) is float for v in q)
            and "name" not in obj):
        position = np.array(q)
        position.flags.writeable = False
        return JointState(stamp, seq, position)
    return None


def _plain_objects(payloads: list[bytes]) -> tuple[list[dict], list[float], list[int]] | None:
    """The payloads decoded at once when each is plainly one object of three numeric fields ``stamp``, ``seq``
    and one more: ``(objects, stamps [B] s, seqs [B])``, stamps and seqs in range; else ``None``.

    Booleans would pass as 1.0 / 0.0 and numeric strings as numbers in the arrays the callers build: no
    "true", no "false", and no quote but those of the three keys (no string value, no name, no other field).
    Plain Python on purpose: the live service takes 1-4 joint states at a time, where each numpy call on
    arrays that small costs more than the Python loop over them.
    """
    if not payloads or any(len(p) > MAX_PAYLOAD_BYTES for p in payloads):
        return None
    blob = b"[" + b",".join(payloads) + b"]"
    if b"true" in blob or b"false" in blob or blob.count(b'"') != 6 * len(payloads):
        return None
    try:
        objs = orjson.loads(blob)
        if len(objs) != len(payloads):
            return None  # a payload that was not one object ("1, 2" joins as two)
        stamps = [o["stamp"] for o in objs]
        seqs = [o["seq"] for o in objs]
    except (orjson.JSONDecodeError, KeyError, TypeError, IndexError):  # nested, not objects
        return None
    if not set(map(type, stamps)) <= _NUMBERS or set(map(type, seqs)) != {int}:
        return None  # a null, a list, a float seq
    if not (-MAX_ABS_STAMP < min(stamps) and max(stamps) < MAX_ABS_STAMP and min(seqs) >= 0 and max(seqs) < 2**63):
        return None
    return objs, [float(t) for t in stamps], seqs


_NUMBERS = {float, int}  # the types of JSON numbers as orjson decodes them (bool is refused apart)


def joint_states_fast(payloads: list[bytes]) -> tuple[list[float], list[int], np.ndarray] | None:
    """Many plainly valid, unnamed joint states at once: ``(stamps [B] s, seqs [B], positions (B, n) rad)``.

    ``None`` when any one of them is not plainly valid: the caller then parses each (``parse``), with its
    precise error. Whatever this accepts, ``parse`` accepts with the same values (it is only stricter): at
    5x real time a joint state one at a time cost the live service's worker ~60 us, most of its time.
    The angles become one array (what the caller stores, and checks against the limits) by one numpy call.
    """
    plain = _plain_objects(payloads)
    if plain is None:
        return None
    objs, stamps, seqs = plain
    try:
        rows = [o["position"] for o in objs]
    except KeyError:
        return None
    n = len(rows[0]) if type(rows[0]) is list else 0
    if not 0 < n <= MAX_JOINTS or set(map(type, rows)) != {list} or set(map(len, rows)) != {n}:
        return None  # not lists, ragged
    try:
        positions = np.array(rows, dtype=float)
    except (TypeError, ValueError, OverflowError):  # nested
        return None
    if positions.ndim != 2 or not np.isfinite(positions).all():  # null is NaN; 1e999 parses as inf
        return None
    return stamps, seqs, positions


def line_detections_fast(payloads: list[bytes]) -> tuple[list[float], list[int], np.ndarray, np.ndarray] | None:
    """Many plainly valid line detections at once: ``(stamps [B] s, seqs [B], points (P, 2) px,
    starts (B + 1,))``, detection ``i``'s points ``points[starts[i]:starts[i + 1]]``.

    ``None`` when any one is not plainly valid (the caller then parses each, with its precise error);
    whatever this accepts, ``parse`` accepts with the same values (a 10-minute log's 30k detections one at
    a time were most of its reading).
    """
    plain = _plain_objects(payloads)
    if plain is None:
        return None
    objs, stamps, seqs = plain
    try:
        lists = [o["points"] for o in objs]
        counts = np.array([len(x) for x in lists])
        points = np.array([q for x in lists for q in x], dtype=float)
    except (KeyError, TypeError, ValueError):  # ragged, nested, not lists
        return None
    if points.ndim != 2 or points.shape[1] != 2 or counts.min() < 2 or counts.max() > MAX_POINTS:
        return None
    if len(points) != counts.sum() or not np.all(np.isfinite(points)):
        return None
    return stamps, seqs, points, np.concatenate([[0], np.cumsum(counts)])


def _parse_joint_state(obj: dict) -> JointState:
    # 1 kHz of these: n JSON floats (finite: NaN literals are refused by the loader, 1e999 -> inf is not)
    # skip the general checks; anything else takes them and gets their precise errors.
    q = obj.get("position")
    if type(q) is list and 0 < len(q) <= MAX_JOINTS and all(type(v) is float for v in q) and math.isfinite(sum(q)):
        position = np.array(q)
    else:
        q = _list(_field(obj, "position", "position"), "position", "[q1, ..., qn]")
        if not 0 < len(q) <= MAX_JOINTS:
            raise MessageError("wrong_length", f"position must hold 1 to {MAX_JOINTS} joint angles, got {len(q)}")
        position = _vector(q, len(q), "position", "[q1, ..., qn]")
    names = None
    if obj.get("name") is not None:
        names = _names(obj["name"], "name")
        if len(names) != len(position):
            raise MessageError("mismatched_lengths", f"name has {len(names)} entries but position has {len(position)}")
    return JointState(_stamp(obj), _seq(obj), _frozen(position), names)


def _names(x, path: str) -> tuple[str, ...]:
    names = _list(x, path, "a list of joint names")
    if not all(isinstance(n, str) and n for n in names):
        raise MessageError("wrong_type", f"{path} must hold non-empty strings")
    if len(set(names)) != len(names):
        raise MessageError("out_of_range", f"{path} names a joint twice")
    return tuple(names)


def joint_state_in_robot_order(js: JointState, robot: Robot) -> JointState:
    """``js`` with its positions in ``robot``'s joint order (matched by name when it carries names).

    Names the robot does not have are ignored; a joint of the robot that the state lacks, or an unnamed
    state of the wrong length, is a MessageError.
    """
    if robot is None:
        raise MessageError("no_robot", "joint_states: the Setup has no robot (its kinematics are unknown); send "
                                       "flange_pose instead, or a Setup with a robot")
    n = robot.n_joints
    if js.name is None or (robot.joint_names is None and len(js.name) == n):
        if len(js.position) != n:
            raise MessageError("wrong_length", f"joint_states: position has {len(js.position)} angles, the robot "
                                               f"has {n} joints")
        return js
    if robot.joint_names is None:
        raise MessageError("unknown_joint_names", f"joint_states: {len(js.name)} named joints, but the Setup's "
                                                  f"robot names none of its {n} joints (robot.joint_names)")
    where = {name: i for i, name in enumerate(js.name)}
    missing = [name for name in robot.joint_names if name not in where]
    if missing:
        raise MessageError("unknown_joint_names", f"joint_states: no position for the robot's joint(s) {missing}")
    position = np.array([js.position[where[name]] for name in robot.joint_names])
    return JointState(js.stamp, js.seq, _frozen(position), robot.joint_names)


def _parse_target_detection(obj: dict) -> TargetDetection:
    stamp, seq = _stamp(obj), _seq(obj)
    corners = _point_list(obj, "corners", "corners", "[u, v]")
    object_points = _point_list(obj, "object_points", "object_points", "[x, y, z]")
    if len(corners) != len(object_points):
        raise MessageError(
            "mismatched_lengths", f"corners has {len(corners)} points but object_points has {len(object_points)}"
        )
    if len(corners) < 4:
        raise MessageError("too_few_points", f"corners must hold at least 4 points, got {len(corners)}")
    uv = _points(corners, 2, "corners", "[u, v]")
    xyz = _points(object_points, 3, "object_points", "[x, y, z]")
    return TargetDetection(stamp, seq, _frozen(uv), _frozen(xyz))


def _pose(obj: dict, key: str) -> np.ndarray:
    """``obj[key]`` as a rigid transform (4, 4): finite, last row [0, 0, 0, 1], a proper rotation."""
    x = _field(obj, key, key)
    T = _fast_array(x, (4, 4)) if isinstance(x, list) else None  # 50-1000 Hz of these: the whole matrix at once
    T = _matrix(x, 4, 4, key) if T is None else T.copy()
    if np.any(T[3] != [0.0, 0.0, 0.0, 1.0]):
        raise MessageError("out_of_range", f"{key} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    T[:3, :3] = _proper_rotation(T[:3, :3], key)
    return _frozen(T)


def _pose_sigma(obj: dict) -> tuple[float, float]:
    sigma = _object(_field(obj, "sigma", "sigma"), "sigma")
    return (_positive(_field(sigma, "rot", "sigma.rot"), "sigma.rot"),
            _positive(_field(sigma, "trans", "sigma.trans"), "sigma.trans"))


def _parse_flange_pose(obj: dict) -> FlangePose:
    stamp, seq = _stamp(obj), _seq(obj)
    T = _pose(obj, "T_base_flange")
    return FlangePose(stamp, seq, T, *_pose_sigma(obj))


def _parse_target_pose(obj: dict) -> TargetPose:
    stamp, seq = _stamp(obj), _seq(obj)
    T = _pose(obj, "T_camera_target")
    return TargetPose(stamp, seq, T, *_pose_sigma(obj))


def _parse_line_detection(obj: dict) -> LineDetection:
    stamp, seq = _stamp(obj), _seq(obj)
    points = _point_list(obj, "points", "points", "[u, v]")
    if len(points) < 2:
        raise MessageError("too_few_points", f"points must hold at least 2 points, got {len(points)}")
    return LineDetection(stamp, seq, _frozen(_points(points, 2, "points", "[u, v]")))


def _parse_robot(x) -> tuple[Robot, dict | None]:
    """The Setup's ``robot``: DH links (standard or modified), joint names, a fixed flange, kinematic sigmas."""
    robot = _object(x, "robot")
    if "urdf" in robot and "dh" not in robot:
        return _parse_urdf_robot(robot)
    dh = _list(_field(robot, "dh", "robot.dh"), "robot.dh", "a list of DH links")
    if not 0 < len(dh) <= MAX_JOINTS:
        raise MessageError("wrong_length", f"robot.dh must hold 1 to {MAX_JOINTS} links, got {len(dh)}")
    links = []
    for i, link in enumerate(dh):
        link = _object(link, f"robot.dh[{i}]")
        links.append({k: _number(_field(link, k, f"robot.dh[{i}].{k}"), f"robot.dh[{i}].{k}")
                      for k in ("a", "alpha", "d", "theta_offset")})
    convention = robot.get("convention", "standard")
    if convention not in ("standard", "modified"):
        raise MessageError("out_of_range", f"robot.convention must be 'standard' or 'modified', got {convention!r}")
    names = None
    if robot.get("joint_names") is not None:
        names = _names(robot["joint_names"], "robot.joint_names")
        if len(names) != len(dh):
            raise MessageError("mismatched_lengths", f"robot.joint_names has {len(names)} names for {len(dh)} links")
    T_last = None
    if robot.get("T_last_flange") is not None:
        T_last = _matrix(robot["T_last_flange"], 4, 4, "robot.T_last_flange")
        if np.any(T_last[3] != [0.0, 0.0, 0.0, 1.0]):
            raise MessageError("out_of_range", "robot.T_last_flange last row must be [0, 0, 0, 1]")
        T_last[:3, :3] = _proper_rotation(T_last[:3, :3], "robot.T_last_flange")
    sigma = _parse_kinematic_sigma(robot.get("kinematic_sigma"), len(dh))
    return Robot.from_dh(links, convention, T_last, names), sigma


def _parse_urdf_robot(robot: dict):
    """``robot.urdf`` (the URDF text), ``robot.flange_link``, ``robot.base_link`` (default: the URDF's root).

    Returns a ``factors.urdf_chain.UrdfRobot`` (its movable joints, chain order) and the kinematic sigmas.
    """
    from eyesync.factors.urdf_chain import UrdfError, UrdfRobot  # the URDF parser is imported only for URDF robots

    text = _field(robot, "urdf", "robot.urdf")
    if not isinstance(text, str):
        raise MessageError("wrong_type", f"robot.urdf must be the URDF text (a string), got {_json_type(text)}")
    links = {}
    for key in ("base_link", "flange_link"):
        v = robot.get(key) if key == "base_link" else _field(robot, key, f"robot.{key}")
        if v is not None and not isinstance(v, str):
            raise MessageError("wrong_type", f"robot.{key} must be a link name (a string), got {_json_type(v)}")
        links[key] = v
    try:
        chain = UrdfRobot.from_urdf(text, links["flange_link"], links["base_link"])
    except UrdfError as e:
        raise MessageError(e.reason, f"robot.urdf: {e}") from None
    return chain, _parse_kinematic_sigma(robot.get("kinematic_sigma"), chain.n_joints)


def _parse_kinematic_sigma(x, n: int) -> dict | None:
    """``robot.kinematic_sigma`` as per-link arrays ``{"joint_offset", "length", "angle"}`` (n,); absent keys: None."""
    if x is None:
        return None
    obj = _object(x, "robot.kinematic_sigma")
    out = {}
    for key in ("joint_offset", "length", "angle"):
        v = obj.get(key)
        path = f"robot.kinematic_sigma.{key}"
        if v is None:
            out[key] = None
            continue
        arr = np.full(n, _number(v, path)) if not isinstance(v, list) else _vector(v, n, path, f"{n} numbers")
        if np.any(arr < 0):
            raise MessageError("out_of_range", f"{path} must be >= 0 (0: exact, not fitted)")
        out[key] = arr
    return out


def _parse_size(cam: dict, key: str) -> int:
    path = f"camera.{key}"
    v = _integer(_field(cam, key, path), path)
    if v <= 0:
        raise MessageError("out_of_range", f"{path} must be a positive integer, got {v}")
    return v


def _parse_K(cam: dict) -> np.ndarray:
    K = _matrix(_field(cam, "K", "camera.K"), 3, 3, "camera.K")
    # Exact structure of the contract's K, up to float noise of a writer's arithmetic.
    if max(abs(K[1, 0]), abs(K[2, 0]), abs(K[2, 1]), abs(K[2, 2] - 1.0)) > 1e-12:
        raise MessageError("out_of_range", f"camera.K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    if K[0, 0] <= 0.0 or K[1, 1] <= 0.0:
        raise MessageError("out_of_range", f"camera.K fx and fy must be > 0, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def _parse_camera_sigma(cam: dict) -> dict | None:
    sigma = cam.get("sigma")
    if sigma is None:  # absent or null: intrinsics held at the prior
        return None
    sigma = _object(sigma, "camera.sigma")
    return {k: _positive(_field(sigma, k, f"camera.sigma.{k}"), f"camera.sigma.{k}") for k in ("f", "c", "dist")}


def _parse_camera(x) -> tuple[Camera, dict | None]:
    cam = _object(x, "camera")
    width, height = _parse_size(cam, "width"), _parse_size(cam, "height")
    K = _parse_K(cam)
    dist = _vector(_field(cam, "dist", "camera.dist"), (4, 5), "camera.dist", "[k1, k2, p1, p2] or [k1, k2, p1, p2, k3]")
    return Camera(width, height, K, dist), _parse_camera_sigma(cam)


def _proper_rotation(R: np.ndarray, path: str) -> np.ndarray:
    """``R`` (3, 3) checked orthonormal with det +1, then re-orthonormalized by SVD.

    Matrices printed with ~16 digits are orthonormal only to ~1e-16; the
    projection removes that noise so that GTSAM's Rot3 sees an exact rotation.
    """
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > ROTATION_TOL:
        raise MessageError("not_rotation", f"{path} rotation is not orthonormal (max |R^T R - I| = {err:.3g})")
    det = np.linalg.det(R)
    if det <= 0.0:
        raise MessageError("not_rotation", f"{path} rotation has det {det:.6g}, expected +1 (a reflection)")
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def _parse_hand_eye_prior(x) -> HandEyePrior | None:
    if x is None:
        return None
    prior = _object(x, "hand_eye_prior")
    path = "hand_eye_prior.T_flange_camera"
    T = _matrix(_field(prior, "T_flange_camera", path), 4, 4, path)
    if np.any(T[3] != [0.0, 0.0, 0.0, 1.0]):
        raise MessageError("out_of_range", f"{path} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    T[:3, :3] = _proper_rotation(T[:3, :3], path)
    sigma_rot = _positive(prior.get("sigma_rot", DEFAULT_SIGMA_ROT), "hand_eye_prior.sigma_rot")
    sigma_trans = _positive(prior.get("sigma_trans", DEFAULT_SIGMA_TRANS), "hand_eye_prior.sigma_trans")
    return HandEyePrior(_frozen(T), sigma_rot, sigma_trans)


def _parse_line_plane(x) -> tuple[np.ndarray, float]:
    plane = _object(x, "line_plane")
    normal = _vector(_field(plane, "normal", "line_plane.normal"), 3, "line_plane.normal", "[nx, ny, nz]")
    offset = _number(_field(plane, "offset", "line_plane.offset"), "line_plane.offset")
    norm = float(np.linalg.norm(normal))
    if norm == 0.0:
        raise MessageError("out_of_range", "line_plane.normal must be non-zero")
    # n . p = d and (n/|n|) . p = d/|n| are the same plane.
    return normal / norm, offset / norm


def _optional_positive(obj: dict, key: str) -> float | None:
    x = obj.get(key)
    return None if x is None else _positive(x, key)


def _parse_setup(obj: dict) -> Setup:
    # Contract v2: no robot when the robot side sends flange poses, no line_plane when no line is followed.
    robot, kinematic_sigma = _parse_robot(obj["robot"]) if obj.get("robot") is not None else (None, None)
    camera, camera_sigma = _parse_camera(_field(obj, "camera", "camera"))
    hand_eye_prior = _parse_hand_eye_prior(obj.get("hand_eye_prior"))
    normal, offset = _parse_line_plane(obj["line_plane"]) if obj.get("line_plane") is not None else (None, None)
    return Setup(
        robot=robot,
        camera=camera,
        camera_sigma=camera_sigma,
        hand_eye_prior=hand_eye_prior,
        line_plane_normal=None if normal is None else _frozen(normal),
        line_plane_offset=offset,
        joint_sigma=_optional_positive(obj, "joint_sigma"),
        pixel_sigma=_optional_positive(obj, "pixel_sigma"),
        raw=obj,
        kinematic_sigma=kinematic_sigma,
    )


_PARSERS = {
    "setup": _parse_setup,
    "joint_states": _parse_joint_state,
    "camera/target": _parse_target_detection,
    "camera/line": _parse_line_detection,
    "flange_pose": _parse_flange_pose,
    "camera/target_pose": _parse_target_pose,
}


# ----------------------------------------------------------------------------
# The intake rules the live service and the Estimator share
# ----------------------------------------------------------------------------


def accept_setup(current: Setup | None, msg: Setup) -> bool:
    """The one Setup rule: ``True`` for the first Setup (take it), ``False`` for the same one again (a
    bridge that reconnected: harmless); a different one is refused (``setup_conflict``), the first kept."""
    if current is None:
        return True
    if msg.raw != current.raw:
        raise MessageError("setup_conflict", "setup: a different Setup arrived after the first; kept the first")
    return False


def check_seq(topic: str, msg, seen) -> None:
    """The one duplicate rule: refuse ``msg`` when ``seen`` (a ``service.joint_buffer.SeqWindow`` of its
    topic) already holds its ``(seq, stamp)`` (``duplicate``) or its seq is older than the window (``stale``)."""
    reason = seen.check(msg.seq, getattr(msg, "stamp", None))
    if reason is not None:
        what = "received twice" if reason == "duplicate" else "older than the duplicate window"
        raise MessageError(reason, f"{topic}: seq {msg.seq} {what}")


# ----------------------------------------------------------------------------
# Counting rejections
# ----------------------------------------------------------------------------


class RejectionCounter:
    """Counts rejected messages by reason and topic; logs each kind once.

    A kind is a ``(topic, reason)`` pair. The first rejection of a kind is
    logged as a warning and kept as its example; later ones are only counted,
    so a sender stuck on one mistake cannot flood the log. Thread-safe (Zenoh
    callbacks run on several threads).
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._by_reason: Counter[str] = Counter()
        self._by_topic: Counter[str] = Counter()
        self._examples: dict[str, str] = {}

    def add(self, topic: str, err: MessageError) -> None:
        """Count one rejected message on ``topic``."""
        reason = getattr(err, "reason", "unknown")
        kind = f"{topic}/{reason}"
        with self._lock:
            self._by_reason[reason] += 1
            self._by_topic[topic] += 1
            first = kind not in self._examples
            if first:
                self._examples[kind] = str(err)
        if first:
            logger.warning("rejected a %s message (%s): %s; further ones of this kind are only counted", topic, reason, err)

    @property
    def total(self) -> int:
        """Number of rejected messages."""
        with self._lock:
            return sum(self._by_reason.values())

    def as_dict(self) -> dict:
        """``{"total", "by_reason", "by_topic", "examples"}``, JSON-ready."""
        with self._lock:
            return {
                "total": sum(self._by_reason.values()),
                "by_reason": dict(self._by_reason),
                "by_topic": dict(self._by_topic),
                "examples": dict(self._examples),
            }


# ----------------------------------------------------------------------------
# JSON Schemas (draft-07) for the MCAP channels
# ----------------------------------------------------------------------------
# Built by small functions and inlined (no $ref): some viewers do not resolve
# references. They describe the shape; the bounds above are enforced by parse.

_DRAFT_07 = "http://json-schema.org/draft-07/schema#"


def _num(nullable: bool = False) -> dict:
    return {"type": ["number", "null"]} if nullable else {"type": "number"}


def _array(items: dict, n: int | None = None, min_items: int | None = None, nullable: bool = False) -> dict:
    s: dict = {"type": ["array", "null"] if nullable else "array", "items": items}
    if n is not None:
        s["minItems"] = s["maxItems"] = n
    elif min_items is not None:
        s["minItems"] = min_items
    return s


def _obj(properties: dict, required: list[str] | None = None, nullable: bool = False, **extra) -> dict:
    s = {"type": ["object", "null"] if nullable else "object", "properties": properties, **extra}
    s["required"] = list(properties) if required is None else required
    return s


def _top(name: str, description: str, schema: dict) -> tuple[str, dict]:
    return name, {"$schema": _DRAFT_07, "title": name, "description": description, **schema}


def _matrix_schema(n: int, nullable: bool = False) -> dict:
    return _array(_array(_num(), n), n, nullable=nullable)


def _value_sigma(nullable_value: bool = True) -> dict:
    return _obj({"value": _num(nullable_value), "sigma": _num(True)}, nullable=True)


def _setup_schema() -> dict:
    link = _obj({k: _num() for k in ("a", "alpha", "d", "theta_offset")}, description="standard DH link (m, rad)")
    camera = _obj(
        {
            "width": {"type": "integer", "minimum": 1},
            "height": {"type": "integer", "minimum": 1},
            "K": _matrix_schema(3),
            "dist": {**_array(_num()), "minItems": 4, "maxItems": 5},
            "sigma": _obj({"f": _num(), "c": _num(), "dist": _num()}, nullable=True),
        },
        required=["width", "height", "K", "dist"],
    )
    hand_eye = _obj(
        {"T_flange_camera": _matrix_schema(4), "sigma_rot": _num(), "sigma_trans": _num()},
        required=["T_flange_camera"],
        nullable=True,
    )
    return _obj(
        {
            "robot": _obj({"dh": _array(link, 6)}),
            "camera": camera,
            "hand_eye_prior": hand_eye,
            "line_plane": _obj({"normal": _array(_num(), 3), "offset": _num()}),
            "joint_sigma": _num(True),
            "pixel_sigma": _num(True),
        },
        required=["camera"],  # v2: robot absent with flange poses, line_plane when no line is followed
    )


def _detection_schema(fields: dict) -> dict:
    return _obj({"stamp": _num(), "seq": {"type": "integer", "minimum": 0}, **fields})


def _estimate_schema() -> dict:
    vec3 = _array(_num(True), 3, nullable=True)
    per_joint = _array(_num(True), nullable=True)  # one per joint (v2: any number of joints)
    # v2: the calibrated robot whole; its robot part is the Setup's (DH table or URDF joints).
    kinematics = _obj(
        {
            "dh": _array(_obj({k: _num() for k in ("a", "alpha", "d", "theta_offset")})),
            "convention": {"type": "string", "enum": ["standard", "modified"]},
            "joints": {"type": "object", "description": "URDF robot: each movable joint's corrected origin and offset"},
            "parameters": _obj({"names": _array({"type": "string"}), "value": _array(_num()),
                                "covariance": _array(_array(_num()))}, required=["names", "value", "covariance"]),
            "model": {"type": "object", "description": "what was fitted and why"},
        },
        required=["parameters", "model"],
        nullable=True,
    )
    stats = _obj(
        {
            "joint_states": {"type": "integer"},
            "target_detections": {"type": "integer"},
            "line_detections": {"type": "integer"},
            "factors": {"type": "integer"},
            "rms_reprojection_px": _num(True),
        },
        required=[],
    )
    return _obj(
        {
            "stamp": _num(),
            "T_flange_camera": _matrix_schema(4, nullable=True),
            "hand_eye_sigma": _obj({"rot": vec3, "trans": vec3}, nullable=True),
            "time_offset": _value_sigma(),
            "scale_error": _value_sigma(),
            "rotation_error": _value_sigma(),
            "intrinsics": _obj({"K": _matrix_schema(3), "dist": _array(_num()),
                                "image_size": _obj({"width": {"type": "integer"}, "height": {"type": "integer"}})},
                               required=["K", "dist"], nullable=True),
            "T_base_target": _matrix_schema(4, nullable=True),
            "kinematics": kinematics,
            "joint_offsets": _obj({"value": per_joint, "sigma": per_joint}, nullable=True),
            "stats": stats,
        },
        # All keys but v2's kinematics (a v1 Estimate lacks it): the contract writes null for what is not
        # determined, never omits it.
        required=["stamp", "T_flange_camera", "hand_eye_sigma", "time_offset", "scale_error", "rotation_error",
                  "intrinsics", "T_base_target", "joint_offsets", "stats"],
    )


SCHEMAS: dict[str, tuple[str, dict]] = {
    "setup": _top("eyesync.Setup", "Robot, camera and line description (eyesync contract v1)", _setup_schema()),
    "joint_states": _top(
        "eyesync.JointState",
        "Joint angles (rad) at a robot sampling step",
        _detection_schema({"position": _array(_num(), 6)}),
    ),
    "camera/target": _top(
        "eyesync.TargetDetection",
        "Board corners (px) and their target-frame points (m)",
        _detection_schema(
            {"corners": _array(_array(_num(), 2), min_items=4), "object_points": _array(_array(_num(), 3), min_items=4)}
        ),
    ),
    "camera/line": _top(
        "eyesync.LineDetection",
        "Detected line centre pixels (px)",
        _detection_schema({"points": _array(_array(_num(), 2), min_items=2)}),
    ),
    "flange_pose": _top(
        "eyesync.FlangePose",
        "Flange pose in the base frame (m) at a robot sampling step, with 1-sigma rot (rad) and trans (m)",
        _detection_schema({"T_base_flange": _matrix_schema(4), "sigma": _obj({"rot": _num(), "trans": _num()})}),
    ),
    "camera/target_pose": _top(
        "eyesync.TargetPose",
        "Board pose in the camera frame (m) in one image, with 1-sigma rot (rad) and trans (m)",
        _detection_schema({"T_camera_target": _matrix_schema(4), "sigma": _obj({"rot": _num(), "trans": _num()})}),
    ),
    "estimate": _top("eyesync.Estimate", "The service's estimate; null where not yet observable", _estimate_schema()),
}
