"""``eyesync detect``: images in, the contract's ``camera/target`` (and ``camera/line``) messages out.

Every frame of a source (:mod:`clients.vision.sources`) goes through one
:class:`~clients.vision.targets.TargetDetector`; each detection becomes a
TargetDetection (``seq`` counting the detections from 0) for the sinks: an MCAP
log (:class:`service.log.LogWriter`), JSON lines, Zenoh. With ``lines``, an image
in which no part of the board is found is a line image: the dark line's centre
(:func:`clients.vision.lines.line_message`) becomes a LineDetection (its own
``seq``). A frame without a usable board (or line) is skipped with one line naming
its reason and counted; nothing about one image stops the run.
"""

from __future__ import annotations

import json
import logging
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, TextIO

from eyesync.clients.vision.lines import LINE_ROWS, line_message, may_hold_board
from eyesync.clients.vision.sources import Frame
from eyesync.clients.vision.targets import Rejected, TargetDetector, TargetSpec
from eyesync.factors.errors import EyesyncError

log = logging.getLogger(__name__)

TOPIC = "camera/target"
LINE_TOPIC = "camera/line"


@dataclass
class Summary:
    """What a run did.

    Attributes
    ----------
    found : int
        Images that gave a detection (the messages sent), line images among them.
    lines : int
        Of those, line images (``camera/line``).
    skipped : Counter
        Images skipped, by reason: ``no_board``, ``partial_board``, ``blurred``,
        ``unreadable``, ``wrong_size``, ``no_stamp``.
    interrupted : bool
        The run was stopped by Ctrl-C (how a live camera's run ends).
    """

    found: int = 0
    lines: int = 0
    skipped: Counter = field(default_factory=Counter)
    interrupted: bool = False

    @property
    def images(self) -> int:
        return self.found + sum(self.skipped.values())

    def line(self) -> str:
        """``12 images: 9 found, 3 skipped (blurred 1, no_board 2)``."""
        text = f"{self.images} image{'' if self.images == 1 else 's'}: {self.found} found"
        if self.lines:
            text += f" ({self.found - self.lines} board, {self.lines} line)"
        if self.skipped:
            reasons = ", ".join(f"{r} {n}" for r, n in sorted(self.skipped.items()))
            text += f", {sum(self.skipped.values())} skipped ({reasons})"
        return text + ("; interrupted" if self.interrupted else "")

    def as_dict(self) -> dict:
        return {"images": self.images, "found": self.found, "lines": self.lines,
                "skipped": dict(sorted(self.skipped.items()))}


def target_from_setup(setup: dict) -> tuple[TargetSpec, tuple[int, int] | None]:
    """The Setup's ``target`` and its camera's ``(width, height)`` (px; None when the Setup has no camera size)."""
    if not isinstance(setup, dict):
        raise EyesyncError("the Setup must be a JSON object")
    if "target" not in setup:
        raise EyesyncError("the Setup has no target: give --target")
    return TargetSpec.from_json(setup["target"]), camera_size(setup)


def camera_size(setup: dict) -> tuple[int, int] | None:
    cam = setup.get("camera")
    if not isinstance(cam, dict) or "width" not in cam or "height" not in cam:
        return None
    w, h = cam["width"], cam["height"]
    if isinstance(w, bool) or isinstance(h, bool) or not isinstance(w, int) or not isinstance(h, int) or w < 1 or h < 1:
        raise EyesyncError(f"setup.camera width and height must be positive integers, got {w!r} x {h!r}")
    return w, h


def read_setup(path: str) -> dict:
    """A Setup from a JSON file holding the Setup or ``{"setup": ...}`` (the service's config file)."""
    try:
        obj = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise EyesyncError(f"cannot read Setup {path}: {err}") from None
    if isinstance(obj, dict) and isinstance(obj.get("setup"), dict):
        obj = obj["setup"]
    if not isinstance(obj, dict):
        raise EyesyncError(f"{path}: the Setup must be a JSON object")
    return obj


def image_message(image, detector: TargetDetector, stamp: float, seqs: Counter, *, lines: bool = False,
                  line_rows: int = LINE_ROWS) -> tuple[str, dict]:
    """The contract message of one image: ``("camera/target", TargetDetection)``, or with ``lines``, for an image
    with no part of the board (``no_board``), ``("camera/line", LineDetection)``. ``seqs[topic]`` is the message's
    ``seq`` (the caller counts). Raises :class:`Rejected` when there is neither (``no_board`` also when the image
    has no line either). Used by :func:`run_detect` and by a bag's solve (``service/rosbag_input.py``)."""
    try:
        if lines and not may_hold_board(image, detector.spec):
            raise Rejected("no_board", "OpenCV's quick chessboard test failed")
        detection = detector.detect(image)
    except Rejected as rejected:
        if not (lines and rejected.reason == "no_board"):
            raise
        line = line_message(image, stamp, seqs[LINE_TOPIC], line_rows)
        if line is None:
            raise Rejected("no_board", f"{rejected.detail}, and no line either") from None
        return LINE_TOPIC, line
    return TOPIC, detection.message(stamp, seqs[TOPIC])


def run_detect(frames: Iterable[Frame], detector: TargetDetector, sinks: list[Callable[[str, dict], None]], *,
               image_size: tuple[int, int] | None = None, report: TextIO | None = sys.stderr,
               lines: bool = False) -> Summary:
    """Detect the target in every frame and hand each TargetDetection to every sink.

    Parameters
    ----------
    frames : iterable of Frame
    detector : TargetDetector
    sinks : list of callables
        Each called with every message's topic and the message (a dict), in order.
    image_size : (int, int), optional
        The Setup camera's ``(width, height)`` (px): an image of another size is skipped (``wrong_size``).
    report : text stream, optional
        One line per skipped image goes here.
    lines : bool
        An image with no part of the board (``no_board``) is a line image: its LineDetection goes to the
        sinks (``camera/line``); one without a line either stays skipped as ``no_board``.

    Returns
    -------
    Summary
    """
    summary = Summary()
    seqs: Counter = Counter()

    def skip(frame: Frame, reason: str, detail: str) -> None:
        summary.skipped[reason] += 1
        if report is not None:
            print(f"skip {frame.name}: {reason} ({detail})", file=report, flush=True)

    try:
        for frame in frames:
            if frame.problem is not None:
                skip(frame, *frame.problem)
                continue
            h, w = frame.image.shape[:2]
            if image_size is not None and (w, h) != tuple(image_size):
                skip(frame, "wrong_size", f"{w} x {h} px, the Setup's camera is {image_size[0]} x {image_size[1]}")
                continue
            try:
                topic, message = image_message(frame.image, detector, frame.stamp, seqs, lines=lines)
            except Rejected as rejected:
                skip(frame, rejected.reason, rejected.detail)
                continue
            for sink in sinks:
                sink(topic, message)
            seqs[topic] += 1
            summary.found += 1
            summary.lines += topic == LINE_TOPIC
    except KeyboardInterrupt:
        # A live camera runs until interrupted: what was detected is kept, the sinks close normally.
        summary.interrupted = True
        close = getattr(frames, "close", None)
        if close is not None:
            close()  # releases the capture
    return summary


class McapSink:
    """Detections into a contract MCAP log under their topics (``log_time`` = when each was detected)."""

    def __init__(self, path: str | Path):
        from eyesync.service.log import LogWriter

        self._writer = LogWriter(path)

    def __call__(self, topic: str, message: dict) -> None:
        self._writer.write(topic, message)

    def close(self) -> None:
        self._writer.close()


class JsonLinesSink:
    """One compact JSON object per line on a text stream: the message as it stands (a line's has ``points``, a
    board's ``corners``)."""

    def __init__(self, stream: TextIO):
        self._stream = stream

    def __call__(self, topic: str, message: dict) -> None:
        self._stream.write(json.dumps(message, separators=(",", ":")) + "\n")
        self._stream.flush()

    def close(self) -> None:
        pass


class ZenohSink:
    """Puts each message on ``<prefix>/<robot>/camera/target`` (or ``camera/line``) through a robot bridge's session.

    The bridge's ``seq`` counts its puts from 0: the same numbers as the log's,
    since every detection is put. Messages put while no service listens are lost
    (Zenoh keeps no history); ``wait`` s for the service's liveliness token first.
    """

    def __init__(self, robot: str, options, prefix: str, wait: float | None = None):
        from eyesync.clients.robot.bridge import ContractBridge

        self._bridge = ContractBridge(robot, options, prefix)
        try:
            if wait:
                self._bridge.wait_for_service(wait)
        except Exception:
            self._bridge.close()
            raise

    def __call__(self, topic: str, message: dict) -> None:
        if topic == LINE_TOPIC:
            self._bridge.put_line(message["stamp"], message["points"])
        else:
            self._bridge.put_target(message["stamp"], message["corners"], message["object_points"])

    def close(self) -> None:
        self._bridge.close()
