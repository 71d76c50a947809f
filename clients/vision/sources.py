"""Where images come from: a folder of image files, a video file, a live camera, or a ROS 2 bag's image topic.

Each source yields :class:`Frame`\\ s in order. A frame that cannot be used as an
image (a file OpenCV cannot read, an image without a stamp) comes with its
``problem`` set instead of an image, so that the caller counts and skips it;
a source that cannot be opened at all is an :class:`~factors.errors.EyesyncError`.

Stamps (s) are what the contract calls the camera's clock: from a
``filename,stamp`` CSV or ``index * period`` for a folder, the frames'
presentation times for a video, the images' header stamps for a bag, and the
host's wall clock just after each frame is read for a live camera (the exposure
was earlier by the driver's latency: ``time_offset`` is estimated for exactly this).
"""

from __future__ import annotations

import csv
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from eyesync.factors.errors import EyesyncError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Frame:
    """One image of a source.

    Attributes
    ----------
    name : str
        File name, or ``frame_<index>`` for a video or camera.
    stamp : float or None
        Camera-clock time (s).
    image : ndarray or None
        ``(H, W, 3)`` BGR uint8, as ``cv2.imread`` and ``VideoCapture`` give it; ``None`` with ``problem`` set.
    problem : tuple of (str, str) or None
        ``(reason, detail)`` when the frame is not an image to detect on: ``unreadable``, ``no_stamp``.
    """

    name: str
    stamp: float | None
    image: np.ndarray | None = None
    problem: tuple[str, str] | None = None


def open_source(source: str, *, stamps: str | os.PathLike | None = None, period: float = 1.0,
                max_frames: int | None = None, topic: str | None = None) -> Iterator[Frame]:
    """The frames of ``source``: a ROS 2 bag, a folder, a video file, or a camera index (an integer).

    Parameters
    ----------
    source : str
        A rosbag2 (a folder with ``metadata.yaml``, a ``.db3`` or ROS 2 ``.mcap`` file), a folder of images,
        a video file, or ``"0"``, ``"1"``, ... for a live camera.
    stamps : path, optional
        Folder only: a CSV of ``filename,stamp`` rows (a header row is allowed).
    period : float
        Folder only, without ``stamps``: image ``i`` is stamped ``i * period`` (s).
    max_frames : int, optional
        Stop after this many frames (a live camera runs until then or until interrupted).
    topic : str, optional
        Bag only: its ``sensor_msgs/Image`` or ``CompressedImage`` topic (default ``/camera/color/image_raw``,
        or that name with ``/compressed``).
    """
    from eyesync.service.log import is_rosbag

    if max_frames is not None and max_frames < 1:
        raise EyesyncError(f"max_frames must be >= 1, got {max_frames}")
    bag = is_rosbag(source)
    if stamps is not None and (bag or not Path(source).is_dir()):
        raise EyesyncError("--stamps is for a folder of images only (a video's or a bag's frames carry their times)")
    if topic is not None and not bag:
        raise EyesyncError("--topic is for a ROS 2 bag only")
    if bag:
        frames = bag_frames(source, topic)
    elif source.isdigit():
        frames = camera_frames(int(source))
    elif Path(source).is_dir():
        frames = folder_frames(source, stamps=stamps, period=period)
    elif Path(source).is_file():
        frames = video_frames(source)
    else:
        raise EyesyncError(f"{source}: not a folder, a video file or a camera index")
    if max_frames is None:
        return frames
    return _first(frames, max_frames)


def _first(frames: Iterator[Frame], n: int) -> Iterator[Frame]:
    for i, frame in enumerate(frames):
        yield frame
        if i + 1 >= n:
            frames.close()
            return


def folder_frames(folder: str | os.PathLike, *, stamps: str | os.PathLike | None = None,
                  period: float = 1.0) -> Iterator[Frame]:
    """Every file of ``folder`` (not its hidden files or sub-folders), sorted by name.

    Stamps from the ``stamps`` CSV when given (a file it does not list gets the
    problem ``no_stamp``), else ``index * period`` with the index in name order.
    """
    folder = Path(folder)
    if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0.0):
        raise EyesyncError(f"period must be a number of seconds > 0, got {period!r}")
    table = read_stamps(stamps) if stamps is not None else None
    skip = Path(stamps).resolve() if stamps is not None else None
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".") and p.resolve() != skip)
    if not files:
        raise EyesyncError(f"{folder}: no files")
    return _folder_frames(files, table, period)


def _folder_frames(files: list[Path], table: dict[str, float] | None, period: float) -> Iterator[Frame]:
    for i, path in enumerate(files):
        stamp = i * period if table is None else table.get(path.name)
        if stamp is None:
            yield Frame(path.name, None, problem=("no_stamp", "not in the stamps file"))
            continue
        # Colour, and grey by the detectors' own conversion: imread's GRAYSCALE goes through the codec's
        # (libpng's) conversion, whose other weights and rounding move corners by hundredths of a pixel.
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            yield Frame(path.name, stamp, problem=("unreadable", "not an image OpenCV can read"))
            continue
        yield Frame(path.name, stamp, image)


def read_stamps(path: str | os.PathLike) -> dict[str, float]:
    """``{file name: stamp (s)}`` from a CSV of ``filename,stamp`` rows (a first row without a number: a header)."""
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    except OSError as err:
        raise EyesyncError(f"cannot read stamps {path}: {err.strerror}") from None
    table: dict[str, float] = {}
    for n, row in enumerate(rows, start=1):
        if len(row) != 2:
            raise EyesyncError(f"{path}: line {n}: expected filename,stamp, got {len(row)} fields")
        name, text = row[0].strip(), row[1].strip()
        try:
            stamp = float(text)
        except ValueError:
            if n == 1:
                continue  # the header
            raise EyesyncError(f"{path}: line {n}: stamp {text!r} is not a number") from None
        if not math.isfinite(stamp):
            raise EyesyncError(f"{path}: line {n}: stamp {text!r} is not finite")
        if name in table:
            raise EyesyncError(f"{path}: line {n}: {name} is listed twice")
        table[Path(name).name] = stamp
    if not table:
        raise EyesyncError(f"{path}: no filename,stamp rows")
    return table


def bag_frames(path: str | os.PathLike, topic: str | None = None) -> Iterator[Frame]:
    """The images of a ROS 2 bag's image ``topic`` (``service.rosbag_input.RosbagInput.image_frames``)."""
    from eyesync.service.rosbag_input import BagOptions, RosbagInput

    options = BagOptions() if topic is None else BagOptions(image=topic)
    frames = RosbagInput(path, options).image_frames()
    # The bag opened and its topic found now (one-line errors before the first frame), not at the first next()
    first = next(frames, None)
    return _chain(first, frames)


def _chain(first: Frame | None, rest: Iterator[Frame]) -> Iterator[Frame]:
    try:
        if first is not None:
            yield first
            yield from rest
    finally:
        rest.close()


def video_frames(path: str | os.PathLike) -> Iterator[Frame]:
    """The frames of a video file, stamped with their presentation times (s from the video's start)."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise EyesyncError(f"{path}: not a video OpenCV can open")
    return _capture_frames(cap, live=False)


def camera_frames(index: int) -> Iterator[Frame]:
    """Frames of live camera ``index`` (``cv2.VideoCapture(index)``), stamped by the wall clock (s since the epoch)."""
    cap = cv2.VideoCapture(index)
    if not cap.isOpened():
        cap.release()
        raise EyesyncError(f"camera {index}: cannot be opened")
    return _capture_frames(cap, live=True)


def _capture_frames(cap: cv2.VideoCapture, live: bool) -> Iterator[Frame]:
    try:
        i = 0
        while True:
            ok, image = cap.read()
            if not ok:
                if live:
                    log.warning("camera stopped delivering frames after %d", i)
                return
            # After read(), POS_MSEC is the just-decoded frame's presentation time.
            stamp = time.time() if live else cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            yield Frame(f"frame_{i:06d}", stamp, image)
            i += 1
    finally:
        cap.release()
