"""An Estimate turned into what other tools load: a URDF fixed joint, an OpenCV YAML."""

from __future__ import annotations

import cv2
import numpy as np

from factors.errors import EyesyncError


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw (rad): ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    pitch = float(np.arctan2(-R[2, 0], np.hypot(R[0, 0], R[1, 0])))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return roll, pitch, yaw


def to_urdf(estimate: dict, parent: str = "flange", child: str = "camera_optical") -> str:
    """A URDF fragment with the fixed joint ``parent -> child`` at ``T_flange_camera``."""
    T = estimate.get("T_flange_camera")
    if T is None:
        raise EyesyncError("the Estimate has no T_flange_camera (the data did not determine it)")
    T = np.asarray(T, dtype=float)
    x, y, z = T[:3, 3]
    r, p, yw = rpy_from_matrix(T[:3, :3])
    sig = estimate.get("hand_eye_sigma") or {}
    return (
        '<?xml version="1.0"?>\n'
        f'<!-- eyesync hand-eye calibration; 1-sigma rot (rad) {sig.get("rot")}, trans (m) {sig.get("trans")}.\n'
        f'     {child} is the OpenCV optical frame: x right, y down, z forward. -->\n'
        f'<robot name="eyesync_hand_eye">\n'
        f'  <link name="{parent}"/>\n'
        f'  <link name="{child}"/>\n'
        f'  <joint name="{parent}_to_{child}" type="fixed">\n'
        f'    <parent link="{parent}"/>\n'
        f'    <child link="{child}"/>\n'
        f'    <origin xyz="{x:.9f} {y:.9f} {z:.9f}" rpy="{r:.12f} {p:.12f} {yw:.12f}"/>\n'
        f'  </joint>\n'
        f'</robot>\n'
    )


def to_opencv_yaml(estimate: dict) -> str:
    """OpenCV FileStorage YAML: ``camera_matrix``, ``distortion_coefficients`` (and image size if known)."""
    intr = estimate.get("intrinsics")
    if not intr or intr.get("K") is None:
        raise EyesyncError("the Estimate has no intrinsics")
    fs = cv2.FileStorage(".yaml", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    size = intr.get("image_size")
    if size:
        fs.write("image_width", int(size["width"]))
        fs.write("image_height", int(size["height"]))
    fs.write("camera_matrix", np.asarray(intr["K"], dtype=float))
    fs.write("distortion_coefficients", np.asarray(intr["dist"], dtype=float).reshape(1, -1))
    if estimate.get("T_flange_camera") is not None:
        fs.write("T_flange_camera", np.asarray(estimate["T_flange_camera"], dtype=float))
    return fs.releaseAndGetString()
