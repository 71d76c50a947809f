"""A rosbag2 round trip: one simulated three-phase run as a bag and as the contract log, solved to the same Estimate.

The PyBullet cell (clients/sim_cell/bag_writer.py) runs 8 board views, the test motion and one
line-following run, and writes a real rosbag2 (joint states, mono8 images, camera_info, the URDF on
/robot_description) and the contract MCAP log of the same run with the cell's own detections. The
bag is solved through service/rosbag_input.py (eyesync's board detector, the line detector on the
images without the board), the log as it stands; the two Estimates must agree within the
detectors' noise.
"""

from __future__ import annotations

import copy

import numpy as np
from scipy.spatial.transform import Rotation
import pytest

from eyesync.clients.sim_cell.bag_writer import RoundTripConfig, write_round_trip
from eyesync.service.batch import solve_log
from eyesync.service.log import LogWriter, read_log
from eyesync.service.log import is_rosbag
from eyesync.clients.vision.lines import one_line
from eyesync.service.rosbag_input import BagOptions


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    rt = write_round_trip(tmp_path_factory.mktemp("round_trip"), RoundTripConfig())
    notes: list[str] = []
    return rt, solve_log(rt.log), solve_log(rt.bag, bag=BagOptions(setup=rt.bag_setup), on_problem=notes.append), notes


def test_the_bag_is_a_bag_and_the_log_is_not(solved):
    rt, _, _, notes = solved
    assert is_rosbag(rt.bag) and not is_rosbag(rt.log)
    assert rt.counts["board_images"] == 8 and rt.counts["line_images"] >= 50
    # The camera and the robot came from the bag's own topics.
    assert any("camera from /camera/color/camera_info" in n for n in notes)
    assert any("robot from /robot_description" in n for n in notes)
    assert any(f"{rt.counts['line_images']} line images (camera/line), 8 board images" in n for n in notes)


def test_bag_and_log_give_the_same_detections_counts(solved):
    rt, est_log, est_bag, _ = solved
    assert est_log["stats"]["target_detections"] == est_bag["stats"]["target_detections"] == 8
    # Every line image becomes a line detection, in the log (the cell's) and from the bag (eyesync's).
    assert est_log["stats"]["line_detections"] == est_bag["stats"]["line_detections"] == rt.counts["camera/line"]
    assert rt.counts["camera/line"] == rt.counts["line_images"]
    # A few bag images lose rows to the board beside the cable (the cell's detector has a tracking window).
    assert est_bag["stats"]["line_points"] >= 0.97 * est_log["stats"]["line_points"]
    assert est_bag["stats"]["joint_states"] == est_log["stats"]["joint_states"] == rt.counts["joint_states"]


def _translation_sigma(est: dict) -> np.ndarray:
    return np.asarray(est["hand_eye_sigma"]["trans"], float)


def test_hand_eye_agrees_within_noise(solved):
    _, est_log, est_bag, _ = solved
    X_log, X_bag = np.asarray(est_log["T_flange_camera"]), np.asarray(est_bag["T_flange_camera"])
    d = X_bag[:3, 3] - X_log[:3, 3]
    combined = np.hypot(_translation_sigma(est_log), _translation_sigma(est_bag))
    assert np.all(np.abs(d) < 3e-4), f"translations differ by {d * 1e3} mm"
    assert np.all(np.abs(d) < 3.0 * combined), f"{d * 1e3} mm vs combined sigma {combined * 1e3} mm"
    R = X_log[:3, :3].T @ X_bag[:3, :3]
    angle = Rotation.from_matrix(R).magnitude()
    sigma_rot = np.hypot(est_log["hand_eye_sigma"]["rot"], est_bag["hand_eye_sigma"]["rot"])
    assert angle < 3.0 * np.linalg.norm(sigma_rot), f"rotations differ by {angle * 1e3:.3f} mrad"


@pytest.mark.parametrize("name", ["time_offset", "scale_error", "rotation_error"])
def test_dt_dz_da_agree_within_their_sigmas(solved, name):
    _, est_log, est_bag, _ = solved
    a, b = est_log[name], est_bag[name]
    assert a["value"] is not None and b["value"] is not None, f"{name} not determined"
    assert abs(a["value"] - b["value"]) < 1.0 * max(a["sigma"], b["sigma"]), (name, a, b)


def test_the_estimates_find_the_injected_truth(solved):
    rt, est_log, est_bag, _ = solved
    for est in (est_log, est_bag):
        assert abs(est["time_offset"]["value"] - rt.truth["time_offset"]) < 5.0 * est["time_offset"]["sigma"] + 1e-4
        assert abs(est["scale_error"]["value"] - rt.truth["scale_error"]) < 4.0 * est["scale_error"]["sigma"]


def test_intrinsics_are_the_camera_info_ones(solved):
    rt, est_log, est_bag, _ = solved
    K_true = np.asarray(rt.truth["camera_true"]["K"])
    np.testing.assert_allclose(est_bag["intrinsics"]["K"], est_log["intrinsics"]["K"], atol=1e-9)
    np.testing.assert_allclose(est_bag["intrinsics"]["K"], K_true, atol=1e-9)


def test_one_line_drops_the_rows_that_found_something_else():
    v = np.arange(20.0, 240.0, 8.0)
    line = np.column_stack([170.0 + 0.05 * v + 2e-4 * (v - 120.0) ** 2, v])  # a gently bent cable
    uv = line.copy()
    uv[[0, 1, 5, 20]] = [[327.5, v[0]], [313.5, v[1]], [299.5, v[5]], [320.5, v[20]]]  # the board's squares
    kept = one_line(uv)
    np.testing.assert_array_equal(kept, np.delete(line, [0, 1, 5, 20], axis=0))
    np.testing.assert_array_equal(one_line(line), line)


INTRINSICS_SIGMA = {"f": 10.0, "c": 5.0, "dist": 0.01}


@pytest.fixture(scope="module")
def refined(solved, tmp_path_factory):
    """The same run with the intrinsics refined: the log's Setup camera given sigmas, the bag read with that camera."""
    rt = solved[0]
    setup = copy.deepcopy(rt.setup)
    setup["camera"]["sigma"] = dict(INTRINSICS_SIGMA)
    log = tmp_path_factory.mktemp("refined") / "log.mcap"
    with LogWriter(log) as writer:
        for record in read_log(rt.log):
            writer.write(record.topic, setup if record.topic == "setup" else record.data, record.log_time_ns)
    bag_setup = {k: v for k, v in setup.items() if k != "robot"}
    return solve_log(log), solve_log(rt.bag, bag=BagOptions(setup=bag_setup), on_problem=lambda _: None)


def test_refined_intrinsics_agree_within_noise(refined):
    est_log, est_bag = refined
    s_log, s_bag = est_log["intrinsics"]["sigma"], est_bag["intrinsics"]["sigma"]
    K_log, K_bag = np.asarray(est_log["intrinsics"]["K"]), np.asarray(est_bag["intrinsics"]["K"])
    for name, (i, j) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
        assert s_log[name] < 0.75 * INTRINSICS_SIGMA[name[0]]  # the images refine them: the comparison says something
        assert abs(K_bag[i, j] - K_log[i, j]) < 2.0 * np.hypot(s_log[name], s_bag[name]), name
    d = np.asarray(est_bag["T_flange_camera"])[:3, 3] - np.asarray(est_log["T_flange_camera"])[:3, 3]
    assert np.all(np.abs(d) < 3.0 * np.hypot(_translation_sigma(est_log), _translation_sigma(est_bag))), d
    for name in ("time_offset", "scale_error", "rotation_error"):
        a, b = est_log[name], est_bag[name]
        assert abs(a["value"] - b["value"]) < max(a["sigma"], b["sigma"]), (name, a, b)


def test_detect_with_lines_gives_the_bags_detections_as_solve_reads_them(solved):
    """``eyesync detect BAG --lines``: board images to camera/target, the others to camera/line, message for
    message what the bag's solve path reads (``service/rosbag_input.py``)."""
    from eyesync.clients.vision.detect import run_detect, target_from_setup
    from eyesync.clients.vision.sources import open_source
    from eyesync.clients.vision.targets import TargetDetector
    from eyesync.service.rosbag_input import RosbagInput

    rt = solved[0]
    spec, _ = target_from_setup(rt.bag_setup)
    got: dict[str, list] = {"camera/target": [], "camera/line": []}
    summary = run_detect(open_source(str(rt.bag)), TargetDetector(spec),
                         [lambda topic, message: got[topic].append(message)], report=None, lines=True)
    read = {"camera/target": [], "camera/line": []}
    for topic, message in RosbagInput(rt.bag, BagOptions(setup=rt.bag_setup), on_problem=lambda _: None).messages():
        if topic in read:
            read[topic].append(message)
    assert len(got["camera/target"]) == rt.counts["board_images"] == 8
    assert len(got["camera/line"]) == rt.counts["line_images"] and summary.lines == rt.counts["line_images"]
    assert got == read
    assert [m["seq"] for m in got["camera/line"]] == list(range(summary.lines))


def test_the_cli_writes_both_kinds_to_a_log_and_says_how_many(solved, tmp_path):
    import json
    import subprocess
    import sys

    rt = solved[0]
    setup = tmp_path / "setup.json"
    setup.write_text(json.dumps(rt.bag_setup))
    out = tmp_path / "detected.mcap"
    r = subprocess.run([sys.executable, "-m", "eyesync.clients.cli", "detect", str(rt.bag), "--setup", str(setup),
                        "--lines", "--out", str(out), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    topics = [rec.topic for rec in read_log(out)]
    n_lines = rt.counts["line_images"]
    assert topics.count("camera/target") == 8 and topics.count("camera/line") == n_lines
    assert f"found (8 board, {n_lines} line)" in r.stderr
