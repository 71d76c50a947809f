"""ROS 2 bags in (service/rosbag_input.py): real rosbag2 files, MCAP and sqlite3, written with rosbags' writer.

The scene: the KR6 R900 (nominal DH, named joints) holds still at views drawn by simdata's view pool
over a ChArUco board; each view's image is the board rendered through the true camera and hand-eye
(OpenCV's board picture warped by the plane's homography). The bag holds what a ROS cell records:
joint states at 100 Hz (with a gripper joint the robot does not have), one image per view,
camera_info, topics eyesync does not read, and two bad images (one of the wrong size, one without
the board).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from eyesync.clients.vision.sources import open_source
from eyesync.clients.vision.targets import TargetDetector, TargetError, TargetSpec
from eyesync.factors.errors import EyesyncError
from eyesync.factors.camera import Camera
from eyesync.factors.kinematics import KR6_R900_NOMINAL, Robot
from eyesync.factors.robots import PANDA
from eyesync.service import messages as contract
from eyesync.service.batch import solve_log
from eyesync.service.estimator import EstimatorConfig
from eyesync.service.log import LogWriter, is_rosbag, read_log
from eyesync.service.rosbag_input import (BagError, BagOptions, RosbagInput, TfChain, camera_from_info,
                                  parse_target_text, read_camera_info_yaml, robot_from_name_or_file, robot_from_urdf)
from eyesync.simdata.board import T_FLANGE_CAMERA_TRUE, view_pool

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
REAL = Path(__file__).resolve().parents[2] / "shared" / "real" / "inputs"
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
JOINTS = [f"joint_a{i}" for i in range(1, 7)]
ROBOT = Robot.from_dh(KR6_R900_NOMINAL.to_dh(), "standard", None, JOINTS)
CAMERA = Camera(960, 720, np.array([[800.0, 0.0, 479.5], [0.0, 800.0, 359.5], [0.0, 0.0, 1.0]]), np.zeros(5))
TARGET = {"type": "charuco", "cols": 5, "rows": 7, "square": 0.03, "marker": 0.022, "dictionary": "DICT_6X6_250"}
N_VIEWS = 6
RATE_HZ = 100.0
T_STATIC = np.array([[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, -0.2], [0.0, 0.0, 1.0, 0.05], [0.0, 0.0, 0.0, 1.0]])
"""tf's base_link -> robot_base (static): the bag's base_link is not the DH base."""


def view_stamp(k: int) -> float:
    return 10.0 + 2.0 * k


# ----------------------------------------------------------------------------
# The scene and its images
# ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    spec = TargetSpec.from_json(TARGET)
    R = Rotation.from_euler("z", 8.0, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    T_base_target = np.eye(4)
    T_base_target[:3, :3] = R
    T_base_target[:3, 3] = np.array([0.42, 0.0, -0.45]) - R @ spec.object_points().mean(axis=0)
    views = view_pool(ROBOT, CAMERA, T_base_target, T_FLANGE_CAMERA_TRUE, N_VIEWS, np.random.default_rng(3),
                      p_target=spec.object_points())
    images = [render(spec, np.linalg.inv(ROBOT.fk(q) @ T_FLANGE_CAMERA_TRUE) @ T_base_target) for q in views]
    return {"spec": spec, "views": views, "images": images, "T_base_target": T_base_target}


def render(spec: TargetSpec, T_camera_target: np.ndarray, px_per_square: int = 100, ss: int = 2) -> np.ndarray:
    """The board seen from ``T_camera_target`` by CAMERA (no distortion): grey (H, W) uint8, supersampled ``ss``."""
    board = TargetDetector(spec).board
    margin = px_per_square
    picture = board.generateImage(((spec.cols + 2) * px_per_square, (spec.rows + 2) * px_per_square),
                                  marginSize=margin, borderBits=1)
    s = px_per_square / spec.square
    A = np.array([[s, 0.0, margin - 0.5], [0.0, s, margin - 0.5], [0.0, 0.0, 1.0]])  # target xy (m) -> picture px
    H = CAMERA.K @ T_camera_target[:3][:, [0, 1, 3]]  # target xy (m) -> image px
    S = np.array([[ss, 0.0, 0.5 * (ss - 1)], [0.0, ss, 0.5 * (ss - 1)], [0.0, 0.0, 1.0]])
    w, h = CAMERA.width, CAMERA.height
    big = cv2.warpPerspective(picture, S @ H @ np.linalg.inv(A), (w * ss, h * ss), flags=cv2.INTER_LINEAR,
                              borderValue=255)
    return np.rint(big.reshape(h, ss, w, ss).mean(axis=(1, 3))).astype(np.uint8)


def setup_json(**drop_or_set) -> dict:
    setup = {"robot": ROBOT.to_contract(), "camera": camera_json(CAMERA), "target": dict(TARGET),
             "line_plane": {"normal": [0.0, 0.0, 1.0], "offset": 0.0}}
    for key, value in drop_or_set.items():
        if value is None:
            setup.pop(key)
        else:
            setup[key] = value
    return setup


def camera_json(camera: Camera) -> dict:
    return {"width": camera.width, "height": camera.height, "K": camera.K.tolist(), "dist": camera.dist.tolist()}


# ----------------------------------------------------------------------------
# Writing bags
# ----------------------------------------------------------------------------


def header(stamp: float, frame: str = ""):
    sec = int(np.floor(stamp))
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=round((stamp - sec) * 1e9)),
                                    frame_id=frame)


def joint_state(stamp: float, q: np.ndarray):
    return T["sensor_msgs/msg/JointState"](header=header(stamp), name=JOINTS + ["gripper_finger_joint"],
                                           position=np.append(q, 0.04), velocity=np.zeros(0), effort=np.zeros(0))


def image_msg(stamp: float, grey: np.ndarray):
    rgb = np.ascontiguousarray(np.repeat(grey[:, :, None], 3, axis=2))
    h, w = grey.shape
    return T["sensor_msgs/msg/Image"](header=header(stamp, "camera_optical_frame"), height=h, width=w,
                                      encoding="rgb8", is_bigendian=0, step=3 * w, data=rgb.ravel())


def camera_info_msg(stamp: float, camera: Camera):
    K = camera.K
    P = np.hstack([K, np.zeros((3, 1))])
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return T["sensor_msgs/msg/CameraInfo"](header=header(stamp, "camera_optical_frame"), height=camera.height,
                                           width=camera.width, distortion_model="plumb_bob",
                                           d=np.array(camera.dist, float), k=K.ravel(), r=np.eye(3).ravel(),
                                           p=P.ravel(), binning_x=0, binning_y=0, roi=roi)


def tf_msg(stamp: float, edges: list[tuple[str, str, np.ndarray]]):
    transforms = []
    for parent, child, M in edges:
        x, y, z, w = Rotation.from_matrix(M[:3, :3]).as_quat()
        transforms.append(T["geometry_msgs/msg/TransformStamped"](
            header=header(stamp, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))))
    return T["tf2_msgs/msg/TFMessage"](transforms=transforms)


def string_msg(text: str):
    return T["std_msgs/msg/String"](data=text)


def write_bag(path: Path, storage: str, records: list[tuple[str, str, int, object]]) -> Path:
    """A rosbag2 at ``path`` holding ``(topic, type, receive time ns, message)`` records."""
    with Writer(path, version=8, storage_plugin=STORAGES[storage]) as writer:
        conns = {}
        for topic, msgtype, t_ns, msg in sorted(records, key=lambda r: r[2]):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
            writer.write(conns[topic], t_ns, TS.serialize_cdr(msg, msgtype))
    return path


def ns(stamp: float) -> int:
    return round(stamp * 1e9)


def cell_records(scene, *, joints: bool = True, tf: bool = False, bad_images: bool = True,
                 camera_info: bool = True, extras: bool = True) -> list:
    """The cell's bag: static views, 101 joint states (or tf) each at 100 Hz, one image each, camera_info."""
    records = []
    for k, q in enumerate(scene["views"]):
        t_k = view_stamp(k)
        for i in range(-50, 51):
            stamp = t_k + i / RATE_HZ
            if joints:
                records.append(("/joint_states", "sensor_msgs/msg/JointState", ns(stamp) + 500_000,
                                joint_state(stamp, q)))
            if tf:
                records.append(("/tf", "tf2_msgs/msg/TFMessage", ns(stamp) + 500_000,
                                tf_msg(stamp, [("robot_base", "tool0", ROBOT.fk(q)),
                                               ("tool0", "gripper", np.eye(4))])))
        records.append(("/camera/color/image_raw", "sensor_msgs/msg/Image", ns(t_k) + 25_000_000,
                        image_msg(t_k, scene["images"][k])))
        if camera_info:
            records.append(("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", ns(t_k) + 25_000_000,
                            camera_info_msg(t_k, CAMERA)))
    if tf:
        records.append(("/tf_static", "tf2_msgs/msg/TFMessage", ns(9.0),
                        tf_msg(9.0, [("base_link", "robot_base", T_STATIC), ("world", "base_link", np.eye(4))])))
    if bad_images:  # between views, while the robot stands: counted and skipped, nothing else
        records.append(("/camera/color/image_raw", "sensor_msgs/msg/Image", ns(11.0),
                        image_msg(11.0, np.zeros((480, 640), np.uint8))))
        records.append(("/camera/color/image_raw", "sensor_msgs/msg/Image", ns(13.0),
                        image_msg(13.0, np.full((CAMERA.height, CAMERA.width), 200, np.uint8))))
    if extras:  # topics eyesync does not read: a known type on another topic, and an unrelated one
        records.append(("/chatter", "std_msgs/msg/String", ns(12.5), string_msg("hello")))
        records.append(("/other/joint_states", "sensor_msgs/msg/JointState", ns(12.6),
                        joint_state(12.6, np.zeros(6))))
    return records


@pytest.fixture(scope="module")
def bags(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    return {storage: write_bag(root / f"cell_{storage}", storage, cell_records(scene)) for storage in STORAGES}


def read_all(path, options=None):
    notes = []
    reader = RosbagInput(path, options or BagOptions(setup=setup_json()), on_problem=notes.append)
    return reader, list(reader.messages()), notes


def X_error(estimate: dict) -> tuple[float, float]:
    """Rotation (deg) and translation (m) error of the Estimate's X against the truth."""
    X = np.array(estimate["T_flange_camera"])
    dR = Rotation.from_matrix(X[:3, :3].T @ T_FLANGE_CAMERA_TRUE[:3, :3]).magnitude()
    return float(np.degrees(dR)), float(np.linalg.norm(X[:3, 3] - T_FLANGE_CAMERA_TRUE[:3, 3]))


# ----------------------------------------------------------------------------
# Messages out of a bag
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("storage", list(STORAGES))
def test_bag_gives_joint_states_and_detections(bags, scene, storage):
    reader, messages, notes = read_all(bags[storage])
    topics = [topic for topic, _ in messages]
    assert topics[0] == "setup" and topics.count("setup") == 1
    assert messages[0][1] == setup_json()  # the Setup says everything: the bag adds nothing
    joints = [m for topic, m in messages if topic == "joint_states"]
    targets = [m for topic, m in messages if topic == "camera/target"]
    assert set(topics) == {"setup", "joint_states", "camera/target"}  # /other/joint_states and /chatter not read
    assert len(joints) == 101 * N_VIEWS and len(targets) == N_VIEWS
    assert [m["seq"] for m in joints] == list(range(len(joints)))  # numbered in the bag's order
    expected = [view_stamp(k) + i / RATE_HZ for k in range(N_VIEWS) for i in range(-50, 51)]
    np.testing.assert_allclose([m["stamp"] for m in joints], expected, atol=1e-9)  # header stamps, not receive times
    assert all(m["name"] == JOINTS + ["gripper_finger_joint"] for m in joints)  # names kept: the estimator picks
    np.testing.assert_array_equal(joints[0]["position"][:6], scene["views"][0])
    assert [m["seq"] for m in targets] == list(range(N_VIEWS))
    np.testing.assert_allclose([m["stamp"] for m in targets], [view_stamp(k) for k in range(N_VIEWS)], atol=1e-9)
    assert all(len(m["corners"]) == 24 for m in targets)  # the whole board in every view
    for topic, m in messages:
        contract.parse(topic, m)  # every message is the contract's
    # The two bad images: counted by reason and said once, never a detection.
    assert reader.images.found == N_VIEWS and dict(reader.images.skipped) == {"wrong_size": 1, "no_board": 1}
    assert any("wrong_size 1" in n and "no_board 1" in n for n in notes)
    assert reader.counts == {"setup": 1, "joint_states": 101 * N_VIEWS, "camera/target": N_VIEWS}


def test_detections_match_the_rendered_truth(bags, scene):
    _, messages, _ = read_all(bags["mcap"])
    targets = [m for topic, m in messages if topic == "camera/target"]
    worst = 0.0
    for k, m in enumerate(targets):
        T_camera_target = np.linalg.inv(ROBOT.fk(scene["views"][k]) @ T_FLANGE_CAMERA_TRUE) @ scene["T_base_target"]
        uv_true = CAMERA.project((np.array(m["object_points"]) @ T_camera_target[:3, :3].T) + T_camera_target[:3, 3])
        worst = max(worst, float(np.abs(np.array(m["corners"]) - uv_true).max()))
    assert worst < 0.5  # pixels stamped to the right view, in the contract's pixel convention


@pytest.mark.parametrize("storage", list(STORAGES))
def test_bag_solves_to_the_true_hand_eye(bags, storage):
    estimate = solve_log(bags[storage], EstimatorConfig(kinematics="fixed"), bag=BagOptions(setup=setup_json()))
    assert estimate["stats"]["target_detections"] == N_VIEWS and estimate["stats"]["views_used"] == N_VIEWS
    assert estimate["stats"]["views_moving"] == 0  # 101 joint states around each image: static views
    rot_deg, trans_m = X_error(estimate)
    # Rendered images: corners good to ~0.1 px, so X to ~0.01 deg and ~0.01 mm (measured 0.013 deg, 9 um).
    assert rot_deg < 0.05 and trans_m < 2e-4, (rot_deg, trans_m)
    assert estimate["stats"]["rms_reprojection_px"] < 0.3


def test_the_bag_fills_what_the_setup_leaves_out(bags):
    # No camera in the Setup: the bag's CameraInfo is the camera.
    _, messages, notes = read_all(bags["sqlite3"], BagOptions(setup=setup_json(camera=None)))
    assert messages[0][1]["camera"] == camera_json(CAMERA)
    assert any("camera from /camera/color/camera_info" in n for n in notes)
    # A Setup camera that differs from the bag's: the Setup wins, and it is said.
    other = camera_json(Camera(960, 720, CAMERA.K * np.array([[1.01], [1.01], [1.0]]), np.zeros(5)))
    _, messages, notes = read_all(bags["sqlite3"], BagOptions(setup=setup_json(camera=other)))
    assert messages[0][1]["camera"] == other
    assert any("differs" in n for n in notes)


def test_robot_from_robot_description(scene, tmp_path):
    urdf = chain_urdf()
    records = cell_records(scene, bad_images=False, extras=False)
    records.append(("/robot_description", "std_msgs/msg/String", ns(9.0), string_msg(urdf)))
    bag = write_bag(tmp_path / "with_urdf", "mcap", records)
    _, messages, notes = read_all(bag, BagOptions(setup=setup_json(robot=None)))
    assert messages[0][1]["robot"] == {"urdf": urdf, "base_link": "base_link", "flange_link": "tool0"}
    assert any("robot from /robot_description" in n for n in notes)
    # A Setup robot wins over the bag's.
    _, messages, _ = read_all(bag)
    assert messages[0][1]["robot"] == ROBOT.to_contract()
    # No robot anywhere: a one-line reason.
    bag2 = write_bag(tmp_path / "no_urdf", "mcap", cell_records(scene, bad_images=False, extras=False))
    with pytest.raises(BagError, match="no robot"):
        read_all(bag2, BagOptions(setup=setup_json(robot=None)))


def chain_urdf() -> str:
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/><child link="l{i}"/>'
                     f'<origin xyz="0 0 0.1"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="1" '
                     f'velocity="1"/></joint>' for i in range(1, 4))
    links = "".join(f'<link name="l{i}"/>' for i in range(4))
    return (f'<robot name="r"><link name="base_link"/>{links}<link name="tool0"/><link name="finger"/>'
            f'<joint name="b" type="fixed"><parent link="base_link"/><child link="l0"/></joint>{joints}'
            f'<joint name="t" type="fixed"><parent link="l3"/><child link="tool0"/></joint>'
            f'<joint name="f" type="prismatic"><parent link="tool0"/><child link="finger"/><axis xyz="1 0 0"/>'
            f'<limit lower="0" upper="0.04" effort="1" velocity="1"/></joint></robot>')


def test_compressed_images_and_undecodable_messages(scene, tmp_path):
    records = [r for r in cell_records(scene, bad_images=False, extras=False) if r[0] != "/camera/color/image_raw"]
    for k, grey in enumerate(scene["images"]):
        ok, png = cv2.imencode(".png", grey)
        records.append(("/camera/color/image_raw/compressed", "sensor_msgs/msg/CompressedImage",
                        ns(view_stamp(k)) + 25_000_000, T["sensor_msgs/msg/CompressedImage"](
                            header=header(view_stamp(k)), format="png", data=png.ravel())))
    bag = tmp_path / "compressed"
    write_bag(bag, "mcap", records)
    # A second bag with cut messages: one joint state and one image whose CDR bytes end early.
    cut = tmp_path / "cut"
    with Writer(cut, version=8, storage_plugin=StoragePlugin.MCAP) as writer:
        conns, first_image = {}, True
        for i, (topic, msgtype, t_ns, msg) in enumerate(sorted(records, key=lambda r: r[2])):
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
            data = bytes(TS.serialize_cdr(msg, msgtype))
            if i == 3 or (first_image and msgtype.endswith("CompressedImage")):
                first_image = first_image and not msgtype.endswith("CompressedImage")
                data = data[:len(data) // 3]
            writer.write(conns[topic], t_ns, data)
    reader, messages, _ = read_all(bag)  # /camera/color/image_raw is absent: its /compressed is read
    assert reader.images.found == N_VIEWS and reader.counts["camera/target"] == N_VIEWS
    reader, messages, notes = read_all(cut)
    assert reader.counts["joint_states"] == 101 * N_VIEWS - 1
    assert reader.counts["camera/target"] + reader.counts["joint_states"] == len(records) - N_VIEWS - 2
    assert sum(n for key, n in reader.skipped.items() if key.endswith("bad_cdr")) == 2
    assert any("such messages are skipped" in n for n in notes)


def test_tf_bag_gives_flange_poses(scene, tmp_path):
    bag = write_bag(tmp_path / "tf_bag", "sqlite3", cell_records(scene, joints=False, tf=True, bad_images=False))
    reader, messages, notes = read_all(bag, BagOptions(setup=setup_json(robot=None)))
    poses = [m for topic, m in messages if topic == "flange_pose"]
    assert "robot" not in messages[0][1]  # no joint states: the robot is not needed
    assert not any(topic == "joint_states" for topic, _ in messages)
    assert len(poses) == 101 * N_VIEWS and [m["seq"] for m in poses] == list(range(len(poses)))
    expected_stamps = [view_stamp(k) + i / RATE_HZ for k in range(N_VIEWS) for i in range(-50, 51)]
    np.testing.assert_allclose([m["stamp"] for m in poses], expected_stamps, atol=1e-9)
    # base_link -> robot_base (static) -> tool0 (moving): the composed chain, in the contract's layout.
    for j in (0, 100, 101 * N_VIEWS - 1):
        np.testing.assert_allclose(poses[j]["T_base_flange"], T_STATIC @ ROBOT.fk(scene["views"][j // 101]),
                                   atol=1e-12)
    assert all(m["sigma"] == {"rot": 1e-4, "trans": 1e-4} for m in poses)
    assert any("base_link -> tool0" in n for n in notes)
    # A chain the tf tree does not join: no pose, and it is said.
    reader, messages, notes = read_all(bag, BagOptions(setup=setup_json(robot=None), flange_link="camera"))
    assert reader.counts["flange_pose"] == 0 and any("never connected" in n for n in notes)


def test_tf_bag_solves(scene, tmp_path):
    bag = write_bag(tmp_path / "tf_solve", "mcap", cell_records(scene, joints=False, tf=True, bad_images=False))
    if "flange_pose" not in contract.TOPICS:
        pytest.xfail("the estimator does not read flange_pose messages yet")
    estimate = solve_log(bag, bag=BagOptions(setup=setup_json(robot=None)))
    rot_deg, trans_m = X_error(estimate)
    assert rot_deg < 0.05 and trans_m < 2e-4, (rot_deg, trans_m)  # as from the joint states


def test_tf_chain_composes_and_follows_a_changed_tree():
    chain = TfChain("a", "c")
    Tab, Tbc = np.eye(4), np.eye(4)
    Tab[:3, 3], Tbc[:3, 3] = [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]
    chain.set("b", "c", Tbc)
    assert chain.pose() is None and not chain.on_chain("c")
    chain.set("a", "b", Tab)
    np.testing.assert_allclose(chain.pose(), Tab @ Tbc)
    chain.set("a", "c", Tbc)  # c re-parented straight onto a
    np.testing.assert_allclose(chain.pose(), Tbc)


# ----------------------------------------------------------------------------
# What a user without a Setup gives, and what cannot be used
# ----------------------------------------------------------------------------


def test_user_flags_parse_to_setup_parts(tmp_path):
    assert parse_target_text("charuco:5x7:0.034:0.028:DICT_6X6_250") == {
        "type": "charuco", "cols": 5, "rows": 7, "square": 0.034, "marker": 0.028, "dictionary": "DICT_6X6_250"}
    assert parse_target_text("chessboard:9x7:0.025") == {"type": "chessboard", "cols": 9, "rows": 7, "square": 0.025}
    for bad in ("charuco:5x7", "charuco:5by7:0.03:0.02", "hexagons:5x7:0.03"):
        with pytest.raises((BagError, TargetError)):
            parse_target_text(bad)
    assert robot_from_name_or_file("panda") == PANDA.to_contract()
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(chain_urdf())
    assert robot_from_name_or_file(str(urdf))["flange_link"] == "tool0"
    assert robot_from_name_or_file(str(urdf), flange_link="l2")["flange_link"] == "l2"
    with pytest.raises(BagError, match="not below"):
        robot_from_urdf(chain_urdf(), "l2", "l1", "arm.urdf")
    with pytest.raises(BagError, match="neither a built-in robot"):
        robot_from_name_or_file("kr16")
    # A ROS camera_info YAML (camera_calibration's layout).
    yaml_file = tmp_path / "cam.yaml"
    yaml_file.write_text("image_width: 960\nimage_height: 720\ncamera_name: cam\n"
                         "camera_matrix: {rows: 3, cols: 3, data: [800, 0, 479.5, 0, 800, 359.5, 0, 0, 1]}\n"
                         "distortion_model: plumb_bob\n"
                         "distortion_coefficients: {rows: 1, cols: 5, data: [0.1, -0.2, 0.001, 0.002, 0.05]}\n")
    assert read_camera_info_yaml(yaml_file) == {"width": 960, "height": 720, "K": CAMERA.K.tolist(),
                                                "dist": [0.1, -0.2, 0.001, 0.002, 0.05]}
    with pytest.raises(BagError, match="distortion model 'equidistant'"):
        camera_from_info(960, 720, CAMERA.K, [0.1, 0.0, 0.0, 0.0], "equidistant", "cam")
    with pytest.raises(BagError, match="not a calibrated camera matrix"):
        camera_from_info(960, 720, np.zeros(9), [], "plumb_bob", "cam")


def test_bags_and_contract_logs_are_told_apart(bags, tmp_path):
    assert is_rosbag(bags["mcap"]) and is_rosbag(bags["sqlite3"])
    assert is_rosbag(next(bags["mcap"].glob("*.mcap"))) and is_rosbag(next(bags["sqlite3"].glob("*.db3")))
    for storage in STORAGES:  # a storage file alone reads as its folder does
        whole, _, _ = read_all(bags[storage])
        alone, _, _ = read_all(next(f for f in bags[storage].iterdir() if f.suffix in (".mcap", ".db3")))
        assert alone.counts == whole.counts and alone.images == whole.images
    log = tmp_path / "contract.mcap"
    writer = LogWriter(log)
    writer.write("setup", setup_json())
    writer.close()
    assert not is_rosbag(log) and not is_rosbag(tmp_path)


def test_a_bag_it_cannot_use_is_one_line(bags, scene, tmp_path):
    with pytest.raises(BagError, match="no target"):
        read_all(bags["mcap"], BagOptions(setup=setup_json(target=None)))
    with pytest.raises(BagError, match=r"no topic /cam/image .*its image topics: /camera/color/image_raw"):
        read_all(bags["mcap"], BagOptions(setup=setup_json(), image="/cam/image"))
    with pytest.raises(BagError, match="carries std_msgs/msg/String"):
        read_all(bags["mcap"], BagOptions(setup=setup_json(), joint_states="/chatter"))
    no_info = write_bag(tmp_path / "no_info", "mcap", cell_records(scene, camera_info=False, extras=False))
    with pytest.raises(BagError, match="no camera"):
        read_all(no_info, BagOptions(setup=setup_json(camera=None)))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 99}\n")
    with pytest.raises(BagError, match="cannot read the bag"):
        read_all(broken)


# ----------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------


def run(args, timeout=240):
    return subprocess.run([sys.executable, "-m", "eyesync.clients.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).resolve().parents[1])


def test_cli_solves_a_bag_with_flags(bags, tmp_path):
    setup = tmp_path / "setup.json"
    setup.write_text(json.dumps(setup_json(target=None, camera=None)))  # target and camera from the flags instead
    camera_yaml = tmp_path / "camera.yaml"
    camera_yaml.write_text("image_width: 960\nimage_height: 720\n"
                           "camera_matrix: {rows: 3, cols: 3, data: [800, 0, 479.5, 0, 800, 359.5, 0, 0, 1]}\n"
                           "distortion_model: plumb_bob\ndistortion_coefficients: {rows: 1, cols: 5, data: [0, 0, 0, 0, 0]}\n")
    out = tmp_path / "out"
    r = run(["solve", str(bags["mcap"]), str(bags["sqlite3"]), "--setup", str(setup), "--target",
             "charuco:5x7:0.03:0.022", "--camera-info", str(camera_yaml), "--out", str(out), "--kinematics", "fixed",
             "--jobs", "1"])
    assert r.returncode == 0, r.stderr
    for storage in STORAGES:
        estimate = json.loads((out / f"cell_{storage}.json").read_text())
        rot_deg, trans_m = X_error(estimate)
        assert rot_deg < 0.1 and trans_m < 1e-3
    assert "wrong_size 1" in r.stderr  # the skipped images are reported per bag
    r = run(["solve", str(bags["mcap"]), "--setup", str(setup), "--out", str(out)])
    assert r.returncode == 1 and "no target" in r.stderr and "Traceback" not in r.stderr


def test_detect_reads_a_bags_image_topic_as_solve_does(bags, tmp_path):
    """``eyesync detect BAG``: the image topic alone, the same detections as the bag's solve path."""
    _, messages, _ = read_all(bags["sqlite3"])
    targets = [m for topic, m in messages if topic == "camera/target"]
    setup = tmp_path / "setup.json"
    setup.write_text(json.dumps(setup_json()))
    out = tmp_path / "detected.mcap"
    r = run(["detect", str(bags["sqlite3"]), "--setup", str(setup), "--out", str(out)])
    assert r.returncode == 0, r.stderr
    got = [json.loads(rec.data) for rec in read_log(out)]
    assert got == targets  # stamps, seq, corners: the same detector on the same pixels
    assert f"{N_VIEWS + 2} images: {N_VIEWS} found, 2 skipped (no_board 1, wrong_size 1)" in r.stderr


def test_detect_takes_a_bag_of_images_alone_and_says_which_topics_it_has(scene, tmp_path):
    bag = write_bag(tmp_path / "images_only", "mcap", [r for r in cell_records(scene, bad_images=False, extras=False)
                                                       if r[0] == "/camera/color/image_raw"])
    frames = list(open_source(str(bag)))
    assert [f.name for f in frames] == [f"frame_{k:06d}" for k in range(N_VIEWS)] and not any(f.problem for f in frames)
    np.testing.assert_allclose([f.stamp for f in frames], [view_stamp(k) for k in range(N_VIEWS)], atol=1e-9)
    np.testing.assert_array_equal(frames[0].image[..., 0], scene["images"][0])  # mono8, as BGR
    with pytest.raises(BagError, match="neither joint states"):  # a solve needs joints or tf; detect only images
        list(RosbagInput(bag, BagOptions(setup=setup_json())).messages())
    with pytest.raises(EyesyncError, match="no topic /camera/left in the bag .its image topics: "
                                           "/camera/color/image_raw"):
        open_source(str(bag), topic="/camera/left")
    with pytest.raises(EyesyncError, match="--topic is for a ROS 2 bag only"):
        open_source(str(tmp_path), topic="/camera/left")


# ----------------------------------------------------------------------------
# The Franka bags (shared/real/inputs)
# ----------------------------------------------------------------------------

DANIILIDIS_T_MM = np.array([39.5, -28.7, 64.6])  # the inputs' README: solvePnP + OpenCV Daniilidis, a reference fit


def franka(name: str) -> Path:
    path = REAL / name
    if not path.exists():
        pytest.skip(f"the Franka data is not at {path}")
    return path


def test_franka_bag_end_to_end(tmp_path):
    bag, setup = franka("franka_bag"), franka("franka_setup.json")
    r = run(["solve", str(bag), "--setup", str(setup), "--out", str(tmp_path)])
    assert r.returncode == 0, r.stderr
    estimate = json.loads((tmp_path / "franka_bag.json").read_text())
    stats = estimate["stats"]
    assert stats["joint_states"] == 1212 and stats["target_detections"] == 12
    assert stats["views_used"] == 12 and stats["views_moving"] == 0  # 101 joint states around each image
    assert stats["rms_reprojection_px"] < 1.0
    t_mm = np.array(estimate["T_flange_camera"])[:3, 3] * 1e3
    assert np.linalg.norm(t_mm - DANIILIDIS_T_MM) < 10.0, t_mm


def test_franka_tf_bag_end_to_end(tmp_path):
    bag, setup = franka("franka_bag_tf"), franka("franka_setup.json")
    reader = RosbagInput(bag, BagOptions(setup=json.loads(setup.read_text())), on_problem=lambda _: None)
    poses = [m for topic, m in reader.messages() if topic == "flange_pose"]
    assert len(poses) == 1212 and reader.images.found == 12
    if "flange_pose" not in contract.TOPICS:
        pytest.xfail("the estimator does not read flange_pose messages yet")
    r = run(["solve", str(bag), "--setup", str(setup), "--out", str(tmp_path)])
    assert r.returncode == 0, r.stderr
    t_mm = np.array(json.loads((tmp_path / "franka_bag_tf.json").read_text())["T_flange_camera"])[:3, 3] * 1e3
    assert np.linalg.norm(t_mm - DANIILIDIS_T_MM) < 15.0, t_mm


def test_franka_bag_solves_alike_with_the_dh_and_the_urdf_setup_and_beats_the_dh_fixed_fit():
    """``franka_setup_urdf.json`` (the Panda as its URDF) against ``franka_setup.json`` (modified DH): the same
    Estimate with the kinematics held, and within its sigma with the default model (the corrections differ in
    kind: joint-origin terms of the URDF, DH parameters of the table); the fitted model reproduces the corners
    better than the DH-fixed reprojection fit."""
    bag = franka("franka_bag")
    setups = {name: json.loads(franka(f"{name}.json").read_text()) for name in ("franka_setup", "franka_setup_urdf")}

    def solve(name: str, kinematics: str = "auto") -> dict:
        return solve_log(bag, EstimatorConfig(kinematics=kinematics), on_problem=lambda _: None,
                         bag=BagOptions(setup=setups[name]))

    held = {name: solve(name, "fixed") for name in setups}
    fitted = {name: solve(name) for name in setups}
    np.testing.assert_allclose(held["franka_setup"]["T_flange_camera"], held["franka_setup_urdf"]["T_flange_camera"],
                               atol=1e-9)
    t = {name: np.array(e["T_flange_camera"])[:3, 3] for name, e in fitted.items()}
    sigma = np.array(fitted["franka_setup"]["hand_eye_sigma"]["trans"])
    assert np.all(np.abs(t["franka_setup"] - t["franka_setup_urdf"]) < 1.5 * sigma), (t, sigma)
    for name in setups:
        assert fitted[name]["stats"]["rms_reprojection_px"] < held[name]["stats"]["rms_reprojection_px"]
