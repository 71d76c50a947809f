"""OpenCV FileStorage YAML (``cv2.FileStorage`` reads it; ROS does not: see ros.py's camera_info)."""

from __future__ import annotations

import cv2

from eyesync.clients.exports.camera import intrinsics
from eyesync.clients.exports.frames import Frames, hand_eye


def to_opencv_yaml(estimate: dict, frames: Frames) -> str:
    """``camera_matrix`` (3x3), ``distortion_coefficients`` (1xN, as the Estimate has them), image size
    when known, and ``T_flange_camera`` (4x4) when determined."""
    cam = intrinsics(estimate, "opencv-yaml")
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    if cam.width is not None:
        fs.write("image_width", cam.width)
        fs.write("image_height", cam.height)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_coefficients", cam.dist.reshape(1, -1))
    if estimate.get("T_flange_camera") is not None:
        fs.write("T_flange_camera", hand_eye(estimate, "opencv-yaml"))
    return fs.releaseAndGetString()
