"""Physical plausibility of messages that already passed the contract's type checks.

``service.messages.parse`` guarantees shapes and finite numbers; it cannot know that a joint angle of
-1e10 rad, a corner a kilometre outside the image or a focal length of 1e-9 px is nonsense. Such values
are finite, so they used to pass and then moved the estimate by tens of sigma, made a batch child ask for
terabytes, or crashed SVD, OpenCV and GTSAM deep inside a solve. The checks here need the Setup (image
size, joint limits) or the robot clock (the newest joint state), so they run where messages are accepted,
after ``parse``: in ``Estimator._accept`` and in the live service's ``_validate``, one function for both
(the batch solver process and the live path must refuse the same messages).

Rejection reasons (stable, counted like ``parse``'s): ``implausible_camera`` (intrinsics no lens has),
``implausible_robot`` (kinematics no arm has), ``implausible_setup`` (another Setup field far outside any
cell), ``joint_limit`` (a joint angle outside the robot's limits), ``outside_image`` (a pixel far outside
the image), ``stamp_window`` (a stamp far from the robot clock: ``RobotClock``), ``too_far`` (a board point or a pose
translation beyond any cell).

The bounds are generous on purpose: they only refuse what cannot be physical, never a merely unusual cell.
"""

from __future__ import annotations

import math
import weakref

import numpy as np

from eyesync.service.messages import (FlangePose, JointState, LineDetection, MessageError, Setup, TargetDetection,
                              TargetPose, joint_states_fast, line_detections_fast)

DEFAULT_JOINT_LIMIT = 4 * math.pi  # rad: |q| beyond two turns either way, when the Setup gives no limits
PIXEL_MARGIN = 0.5  # of the image size: pixels farther outside the image are refused (rectified or undistorted
# pixels, which some vision sides send, can leave the raw frame; synthetic tests put corners 26 % outside)
STAMP_WINDOW = 86_400.0  # s: stamps more than a day from the newest joint state are refused
MAX_DISTANCE = 10.0  # m: board points and camera-frame translations (a cell is a few metres)
MAX_POSE_DISTANCE = 100.0  # m: flange poses in the base frame, the hand-eye prior
MAX_FOCAL_RATIO = 100.0  # fx, fy below 100 x the image size (a 0.6 deg field of view)
MIN_FOCAL_RATIO = 0.01  # and above 1 % of it (a 178 deg field of view: no pinhole lens sees more)
MAX_ABS_DIST = 100.0  # |k1|, |k2|, |p1|, |p2|, |k3|: real lenses stay within a few units
MAX_LINK = 100.0  # m: |a|, |d| of a DH link, the flange offset
MAX_SIGMA = {"joint_sigma": 0.1, "pixel_sigma": 100.0}  # rad, px: noise beyond this measures nothing


def check_setup(setup: Setup) -> None:
    """Refuse a Setup whose camera or robot cannot be physical (``MessageError`` with the reason above)."""
    _check_camera(setup)
    if setup.robot is not None:
        _check_robot(setup)
    for key, bound in MAX_SIGMA.items():
        v = getattr(setup, key)
        if v is not None and v > bound:
            raise MessageError("implausible_setup", f"setup: {key} {v:g} is above {bound:g}")
    if setup.hand_eye_prior is not None:
        t = float(np.linalg.norm(setup.hand_eye_prior.T_flange_camera[:3, 3]))
        if t > MAX_DISTANCE:
            raise MessageError("implausible_setup", f"setup: hand_eye_prior puts the camera {t:.3g} m from the "
                                                    f"flange, at most {MAX_DISTANCE:g}")
    if setup.line_plane_offset is not None and abs(setup.line_plane_offset) > MAX_POSE_DISTANCE:
        raise MessageError("implausible_setup", f"setup: line_plane.offset {setup.line_plane_offset:g} m is beyond "
                                                f"+-{MAX_POSE_DISTANCE:g}")


def check_message(msg, setup: Setup | None, newest_joint_stamp: float | None) -> None:
    """Refuse a parsed joint state, detection or pose that cannot be physical.

    Parameters
    ----------
    msg : JointState, TargetDetection, LineDetection, FlangePose or TargetPose
        As ``parse`` returned it; a joint state in the robot's joint order once there is a Setup.
    setup : Setup or None
        The Setup in force (``None``: the checks that need it, image size and joint limits beyond the
        default, wait for it).
    newest_joint_stamp : float or None
        The largest joint-state stamp accepted so far (s, robot clock); ``None`` or -inf before the first.
    """
    stamp = msg.stamp
    if newest_joint_stamp is not None and abs(stamp - newest_joint_stamp) > STAMP_WINDOW:
        if math.isfinite(newest_joint_stamp):  # -inf: no joint state yet
            raise MessageError("stamp_window", f"stamp {stamp:.17g} is {stamp - newest_joint_stamp:+.3g} s from the "
                                               f"newest joint state, beyond +-{STAMP_WINDOW:g} s")
    if isinstance(msg, JointState):
        _check_joints(msg, setup)
    elif isinstance(msg, TargetDetection):
        far = np.max(np.abs(msg.object_points))
        if far > MAX_DISTANCE:
            raise MessageError("too_far", f"camera/target: object_points reach {far:.3g} m, at most {MAX_DISTANCE:g}")
        _check_pixels(msg.corners, setup, "camera/target: corners")
    elif isinstance(msg, LineDetection):
        _check_pixels(msg.points, setup, "camera/line: points")
    elif isinstance(msg, FlangePose):
        _check_translation(msg.T_base_flange, MAX_POSE_DISTANCE, "flange_pose: T_base_flange")
    elif isinstance(msg, TargetPose):
        _check_translation(msg.T_camera_target, MAX_DISTANCE, "camera/target_pose: T_camera_target")


class RobotClock:
    """The robot clock as the joint states tell it: the stamp of the last joint state accepted (s).

    Messages are checked against it (``check``); a joint state refused as ``stamp_window`` is remembered,
    and the next one within 1 s of it is let through: two in a row on a new clock are a reset (a restarted
    controller), not garbage, and the service must not refuse the robot for ever after.
    """

    def __init__(self):
        self.stamp: float | None = None
        self._refused: float | None = None

    def check(self, msg, setup: Setup | None) -> None:
        """``check_message`` against this clock; then call ``accepted`` if the message is kept."""
        ref = self.stamp
        if isinstance(msg, JointState) and self._refused is not None and abs(msg.stamp - self._refused) <= 1.0:
            ref = None  # the second joint state on the clock the last refused one was on
        try:
            check_message(msg, setup, ref)
        except MessageError as err:
            if err.reason == "stamp_window" and isinstance(msg, JointState):
                self._refused = msg.stamp
            raise

    def accepted(self, msg) -> None:
        if isinstance(msg, JointState):
            self.stamp, self._refused = float(msg.stamp), None

    def check_joint_batch(self, stamps: list[float], positions: np.ndarray, setup: Setup | None) -> bool:
        """``check`` of unnamed joint states [B] s, (B, n) rad, each as if the one before was accepted, all at
        once: ``True`` when every one passes (then call ``accepted_batch``), ``False`` when any would not (the
        caller checks each, for its precise error). Changes nothing. The stamps in plain Python: the live
        service checks 1-4 at a time, where each numpy call on so small an array costs more than the loop."""
        if self._refused is not None:
            return False  # the reset rule above: rare, one at a time
        ref = stamps[0] if self.stamp is None else self.stamp
        lo, hi = min(stamps), max(stamps)
        # All within one window of each other: no step between two can exceed it. Else each step is checked.
        if max(hi, ref) - min(lo, ref) > STAMP_WINDOW:
            if any(abs(b - a) > STAMP_WINDOW for a, b in zip([ref, *stamps], stamps)):
                return False
        lim = _limits(setup)
        if lim is None:
            return bool(-DEFAULT_JOINT_LIMIT <= positions.min() and positions.max() <= DEFAULT_JOINT_LIMIT)
        return positions.shape[1] == len(lim[0]) and not bool(((positions < lim[0]) | (positions > lim[1])).any())

    def accepted_batch(self, stamps: list[float]) -> None:
        """``accepted`` of joint states stamped ``stamps`` [B] s, in order."""
        self.stamp, self._refused = float(stamps[-1]), None


def accept_joint_batch(payloads: list[bytes], setup: Setup | None, n_joints: int | None, clock: RobotClock,
                       seen) -> tuple[list[float], list[int], np.ndarray] | None:
    """Parse, check and take unnamed joint states in order, all at once: ``(stamps, seqs, positions)`` when
    every one is plainly valid (``messages.joint_states_fast``), ``n_joints`` long (None: any), plausible
    (``clock.check_joint_batch``) and new (``seen``, a ``SeqWindow``: ``check_batch``); then the clock and
    ``seen`` have taken them. ``None`` changes nothing: the caller checks each, for its own verdict."""
    parsed = joint_states_fast(payloads)
    if (parsed is None or n_joints not in (None, parsed[2].shape[1])
            or not clock.check_joint_batch(parsed[0], parsed[2], setup) or not seen.check_batch(parsed[1], parsed[0])):
        return None
    clock.accepted_batch(parsed[0])
    return parsed


def accept_line_batch(payloads: list[bytes], setup: Setup, clock: RobotClock, seen) -> list[LineDetection] | None:
    """Parse, check and take line detections, all at once: the detections when every one is plainly valid
    (``messages.line_detections_fast``), within the clock's stamp window and the image (``check_message``)
    and new (``seen``: ``SeqWindow.check_batch``), then ``seen`` has taken them. ``None`` changes nothing:
    the caller checks each, for its own verdict. The clock is the one at this call: a log's detections in
    bulk meet joint states a bulk later than one at a time would, which only matters a day from the clock."""
    parsed = line_detections_fast(payloads)
    if parsed is None:
        return None
    stamps, seqs, points, starts = parsed
    if clock.stamp is not None and max(max(stamps) - clock.stamp, clock.stamp - min(stamps)) > STAMP_WINDOW:
        return None
    w, h = setup.camera.width, setup.camera.height
    mu, mv = PIXEL_MARGIN * w, PIXEL_MARGIN * h
    u, v = points[:, 0], points[:, 1]
    if u.min() < -mu or u.max() > w + mu or v.min() < -mv or v.max() > h + mv or not seen.check_batch(seqs, stamps):
        return None
    out = []
    for i, (t, n) in enumerate(zip(stamps, seqs)):
        uv = points[starts[i]:starts[i + 1]].copy()  # each detection owns its points (a window may drop others)
        uv.flags.writeable = False
        out.append(LineDetection(t, n, uv))
    return out


def joint_limits(setup: Setup | None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(lower, upper)`` (n,) rad from the Setup's optional ``robot.joint_limits`` ([[lo, hi], ...] per joint),
    or ``None`` (the default +-``DEFAULT_JOINT_LIMIT`` applies)."""
    if setup is None or setup.robot is None or not isinstance(setup.raw.get("robot"), dict):
        return None
    raw = setup.raw["robot"].get("joint_limits")
    if raw is None:
        return None
    n = setup.robot.n_joints
    try:
        lim = np.array(raw, dtype=float)
    except (TypeError, ValueError):
        lim = None
    if lim is None or lim.shape != (n, 2) or not np.all(np.isfinite(lim)) or np.any(lim[:, 0] >= lim[:, 1]):
        raise MessageError("implausible_robot", f"setup: robot.joint_limits must be {n} finite [lower, upper] "
                                                f"pairs (rad) with lower < upper")
    return lim[:, 0], lim[:, 1]


# -- the parts ----------------------------------------------------------------------------------------


_LIMITS: "weakref.WeakKeyDictionary[Setup, tuple | None]" = weakref.WeakKeyDictionary()


def _limits(setup: Setup | None):
    """``joint_limits`` once per Setup (joint states come at 1-5 kHz)."""
    if setup is None:
        return None
    if setup not in _LIMITS:
        _LIMITS[setup] = joint_limits(setup)
    return _LIMITS[setup]


def _check_camera(setup: Setup) -> None:
    cam = setup.camera
    size = max(cam.width, cam.height)
    K = cam.K
    for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not MIN_FOCAL_RATIO * size <= f <= MAX_FOCAL_RATIO * size:
            raise MessageError("implausible_camera", f"setup: camera.K {name} = {f:.6g} px is outside "
                                                     f"[{MIN_FOCAL_RATIO:g}, {MAX_FOCAL_RATIO:g}] x the image size "
                                                     f"{size} px")
    if abs(K[0, 1]) > max(K[0, 0], K[1, 1]):
        raise MessageError("implausible_camera", f"setup: camera.K skew {K[0, 1]:.6g} exceeds the focal length")
    for name, c, n in (("cx", K[0, 2], cam.width), ("cy", K[1, 2], cam.height)):
        if not -PIXEL_MARGIN * n <= c <= (1 + PIXEL_MARGIN) * n:
            raise MessageError("implausible_camera", f"setup: camera.K {name} = {c:.6g} px is outside the image "
                                                     f"(0..{n} px, margin {PIXEL_MARGIN:.0%})")
    d = float(np.max(np.abs(cam.dist)))
    if d > MAX_ABS_DIST:
        raise MessageError("implausible_camera", f"setup: camera.dist holds {d:.6g}, at most {MAX_ABS_DIST:g} in "
                                                 f"magnitude")


def _check_robot(setup: Setup) -> None:
    robot = setup.robot
    if hasattr(robot, "links"):  # DH; a URDF chain's origins are checked by its parser
        lengths = np.array([[abs(link.a), abs(link.d)] for link in robot.links])
        if np.max(lengths) > MAX_LINK:
            raise MessageError("implausible_robot", f"setup: robot.dh has a link length of {np.max(lengths):.6g} m, "
                                                    f"at most {MAX_LINK:g}")
        T = robot.T_last_flange
        if np.sum(lengths) + (0.0 if T is None else float(np.linalg.norm(T[:3, 3]))) < 1e-3:
            # Every joint axis through one point: the flange only turns, the hand-eye translation and the
            # board's position are one unknown (the initial hand-eye SVD and GTSAM failed on it).
            raise MessageError("implausible_robot", "setup: robot.dh has no link length (all a and d zero): the "
                                                    "flange never moves, only turns")
        for i, link in enumerate(robot.links):
            if abs(link.theta_offset) > DEFAULT_JOINT_LIMIT or abs(link.alpha) > DEFAULT_JOINT_LIMIT:
                raise MessageError("implausible_robot", f"setup: robot.dh[{i}] angles must be within "
                                                        f"+-{DEFAULT_JOINT_LIMIT:.4g} rad")
    T = getattr(robot, "T_last_flange", None)
    if T is not None and np.linalg.norm(T[:3, 3]) > MAX_LINK:
        raise MessageError("implausible_robot", f"setup: robot.T_last_flange is {np.linalg.norm(T[:3, 3]):.6g} m "
                                                f"long, at most {MAX_LINK:g}")
    joint_limits(setup)  # malformed limits: refused with the Setup


def _check_joints(msg: JointState, setup: Setup | None) -> None:
    q = msg.position
    lim = _limits(setup)  # with a Setup, msg is in the robot's joint order
    if lim is None and -DEFAULT_JOINT_LIMIT <= q.min() and q.max() <= DEFAULT_JOINT_LIMIT:
        return  # the common case, at 1-5 kHz: two reductions, no temporaries
    if lim is not None and len(q) == len(lim[0]):
        bad = np.flatnonzero((q < lim[0]) | (q > lim[1]))
        if len(bad):
            i = int(bad[0])
            raise MessageError("joint_limit", f"joint_states: position[{i}] = {q[i]:.6g} rad is outside the Setup's "
                                              f"limits [{lim[0][i]:.4g}, {lim[1][i]:.4g}]")
        return
    far = np.flatnonzero(np.abs(q) > DEFAULT_JOINT_LIMIT)
    if len(far):
        i = int(far[0])
        raise MessageError("joint_limit", f"joint_states: position[{i}] = {q[i]:.6g} rad is beyond "
                                          f"+-{DEFAULT_JOINT_LIMIT:.4g} rad (4 pi)")


def _check_pixels(uv: np.ndarray, setup: Setup | None, what: str) -> None:
    if setup is None:
        return
    w, h = setup.camera.width, setup.camera.height
    mu, mv = PIXEL_MARGIN * w, PIXEL_MARGIN * h
    out = (uv[:, 0] < -mu) | (uv[:, 0] > w + mu) | (uv[:, 1] < -mv) | (uv[:, 1] > h + mv)
    if np.any(out):
        i = int(np.flatnonzero(out)[0])
        raise MessageError("outside_image", f"{what}[{i}] = [{uv[i, 0]:.6g}, {uv[i, 1]:.6g}] is outside the "
                                            f"{w}x{h} image (margin {PIXEL_MARGIN:.0%})")


def _check_translation(T: np.ndarray, bound: float, what: str) -> None:
    t = float(np.linalg.norm(T[:3, 3]))
    if t > bound:
        raise MessageError("too_far", f"{what} translation is {t:.3g} m, at most {bound:g}")
