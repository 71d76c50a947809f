"""Flange poses instead of joint angles, board poses instead of corners (contract v2)."""

import json
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
import zenoh

from eyesync.factors.errors import EyesyncError
from eyesync.factors.flange_board_factor import flange_board_factor
from eyesync.factors.flange_interpolation import covered, interpolate_flange
from eyesync.factors.pose_pair_factor import pose_pair_factor
from eyesync.service.batch import solve_log
from eyesync.service.estimator import Estimator
from eyesync.service.log import LogWriter
from eyesync.service.messages import MessageError, parse
from eyesync.service.pose_inputs import integrated_autocorrelation_time
from tests.jacobians import assert_jacobians_match

ETHZ = Path(__file__).resolve().parents[2] / "shared" / "real" / "inputs" / "ethz_stream_v2.mcap"
CAMERA = {"width": 640, "height": 480, "K": [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]],
          "dist": [0.0, 0.0, 0.0, 0.0]}
SIGMA_FLANGE = {"rot": 1e-4, "trans": 5e-5}
SIGMA_TARGET = {"rot": 5e-3, "trans": 2e-3}
X_TRUE = gtsam.Pose3(gtsam.Rot3.RzRyRx(-1.5, 0.1, -0.5), np.array([0.002, -0.03, 0.05])).matrix()


def flange_trajectory(t: np.ndarray) -> np.ndarray:
    """A smooth motion (N, 4, 4) turning about three axes by +-0.35 rad and moving +-0.1 m."""
    base = gtsam.Pose3(gtsam.Rot3.RzRyRx(np.pi, 0.0, 0.0), np.array([0.6, -0.2, 0.6]))
    out = []
    for s in t:
        xi = np.array([0.35 * np.sin(0.9 * s), 0.3 * np.sin(0.6 * s + 1.0), 0.35 * np.sin(0.45 * s + 2.0),
                       0.1 * np.sin(0.5 * s), 0.1 * np.sin(0.7 * s + 0.5), 0.05 * np.sin(0.8 * s + 1.5)])
        out.append(base.compose(gtsam.Pose3.Expmap(xi)).matrix())
    return np.stack(out)


# The board 0.6 m in front of the camera at the middle of the motion, its face towards it.
T_BT_TRUE = (flange_trajectory(np.zeros(1))[0] @ X_TRUE
             @ gtsam.Pose3(gtsam.Rot3.RzRyRx(np.pi, 0.0, 0.3), np.array([0.0, 0.0, 0.6])).matrix())


def noisy(T: np.ndarray, sigma: dict, rng) -> np.ndarray:
    xi = np.concatenate([rng.normal(0.0, sigma["rot"], 3), rng.normal(0.0, sigma["trans"], 3)])
    return gtsam.Pose3(T).compose(gtsam.Pose3.Expmap(xi)).matrix()


def simulate(rng, dt=0.015, duration=20.0, t0=1000.0, phi=0.0):
    """(topic, payload) messages: Setup without robot, flange poses at 50 Hz, board poses at 30 Hz.

    ``phi``: the board poses' errors are AR(1) from image to image with that coefficient (stationary, at
    the stated sigmas); 0 is white noise.
    """
    msgs = [("setup", {"camera": CAMERA})]
    t_f = t0 + np.arange(0.0, duration, 0.02)
    for i, (t, T) in enumerate(zip(t_f, flange_trajectory(t_f - t0))):
        msgs.append(("flange_pose", {"stamp": float(t), "seq": i, "T_base_flange": noisy(T, SIGMA_FLANGE, rng).tolist(),
                                     "sigma": SIGMA_FLANGE}))
    t_c = t0 + 0.3 + np.arange(0.0, duration - 0.6, 1 / 30)
    # Stamped t, exposed at robot time t + dt.
    scale = np.repeat([SIGMA_TARGET["rot"], SIGMA_TARGET["trans"]], 3)
    xi = rng.normal(0.0, 1.0, 6) * scale
    for i, (t, T_bf) in enumerate(zip(t_c, flange_trajectory(t_c + dt - t0))):
        Z = np.linalg.inv(T_bf @ X_TRUE) @ T_BT_TRUE
        xi = phi * xi + np.sqrt(1.0 - phi**2) * rng.normal(0.0, 1.0, 6) * scale
        msgs.append(("camera/target_pose", {"stamp": float(t), "seq": i, "T_camera_target":
                                            (gtsam.Pose3(Z) * gtsam.Pose3.Expmap(xi)).matrix().tolist(),
                                            "sigma": SIGMA_TARGET}))
    return msgs


def solve_messages(msgs) -> dict:
    est = Estimator()
    for topic, payload in msgs:
        assert est.add(topic, json.dumps(payload).encode()), topic
    return est.solve()


def hand_eye_error(est: dict) -> np.ndarray:
    """[rot (rad, flange frame), trans (m)] of the estimated X against the truth."""
    X = np.asarray(est["T_flange_camera"])
    R = X[:3, :3] @ X_TRUE[:3, :3].T
    return np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(R)), X[:3, 3] - X_TRUE[:3, 3]])


# ----------------------------------------------------------------------------
# The math
# ----------------------------------------------------------------------------


def test_interpolation_is_slerp_and_lerp_with_its_time_derivative():
    t_f = np.arange(0.0, 1.0, 0.02)
    T = flange_trajectory(t_f * 5)
    t = np.array([0.013, 0.509, 0.731])  # off the samples: a central difference there spans one interval
    A, V, s, i0 = interpolate_flange(t_f, T, t)
    for k in range(len(t)):
        # Pose3::interpolateRt (not in the Python wrapper): slerp of the rotation, lerp of the translation.
        R = gtsam.Rot3(T[i0[k], :3, :3]).slerp(s[k], gtsam.Rot3(T[i0[k] + 1, :3, :3])).matrix()
        np.testing.assert_allclose(A[k, :3, :3], R, atol=1e-12)
        np.testing.assert_allclose(A[k, :3, 3], (1 - s[k]) * T[i0[k], :3, 3] + s[k] * T[i0[k] + 1, :3, 3], atol=1e-12)
    h = 1e-6
    Ap, _, _, _ = interpolate_flange(t_f, T, t + h)
    Am, _, _, _ = interpolate_flange(t_f, T, t - h)
    for k in range(len(t)):
        num = gtsam.Pose3(Am[k]).localCoordinates(gtsam.Pose3(Ap[k])) / (2 * h)
        np.testing.assert_allclose(V[k], num, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(interpolate_flange(t_f, T, t_f[:-1])[0], T[:-1], atol=1e-12)


def test_coverage_refuses_ends_and_gaps():
    stamps = np.concatenate([np.arange(0.0, 1.0, 0.02), np.arange(1.5, 3.0, 0.02)])  # a 0.52 s gap
    ok = covered(stamps, np.array([0.05, 0.5, 0.95, 1.2, 2.0, 2.95]), margin=0.1, max_gap=0.05)
    assert ok.tolist() == [False, True, False, False, True, False]


def _values(X, T, dt):
    v = gtsam.Values()
    v.insert(1, gtsam.Pose3(X))
    v.insert(2, gtsam.Pose3(T))
    v.insert(3, np.array([dt]))
    return v


def test_pose_pair_factor_jacobians_match_numerical():
    rng = np.random.default_rng(3)
    t_f = np.arange(0.0, 2.0, 0.02)
    T_bf = flange_trajectory(t_f * 3)
    stamps = np.array([0.11, 0.53, 0.9, 1.37])
    # Far from the solution (residuals of tenths of radians), so that Jr^-1 is not the identity.
    Z = np.stack([gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3)).matrix() for _ in stamps])
    X = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 0.1).matrix()
    f = pose_pair_factor(Z, stamps, np.tile([0.01, 0.003], (4, 1)), t_f, T_bf, np.tile([1e-3, 5e-4], (len(t_f), 1)),
                         1, 2, 3, X, T_BT_TRUE, 0.004)
    assert_jacobians_match(f, _values(X, T_BT_TRUE, 0.004), eps=1e-7)
    # Through the robust kernel: the error is 6 rho(s) of each image's whitened RMS s, the Jacobian exact.
    g = pose_pair_factor(Z, stamps, np.tile([0.01, 0.003], (4, 1)), t_f, T_bf, np.tile([1e-3, 5e-4], (len(t_f), 1)),
                         1, 2, 3, X, T_BT_TRUE, 0.004, robust="huber", robust_k=3.0)
    v = _values(X, T_BT_TRUE, 0.004)
    e, e_w = f.whitenedError(v).reshape(-1, 6), g.whitenedError(v).reshape(-1, 6)
    s = np.linalg.norm(e, axis=1) / np.sqrt(6.0)
    assert np.all(s > 3.0)  # residuals of tenths of radians in sigmas of 0.01: all beyond the kernel's k
    np.testing.assert_allclose(0.5 * np.sum(e_w**2, axis=1), 6.0 * (3.0 * s - 4.5), rtol=1e-10)
    assert_jacobians_match(g, v, eps=1e-7)


def test_flange_board_factor_jacobians_match_numerical():
    t_f = np.arange(0.0, 2.0, 0.02)
    T_bf = flange_trajectory(t_f * 3)
    t = 0.77
    A = interpolate_flange(t_f, T_bf, np.array([t + 0.01]))[0][0]
    T_bt = A @ X_TRUE @ gtsam.Pose3(gtsam.Rot3(), np.array([-0.05, -0.05, 0.5])).matrix()
    p = np.array([[x, y, 0.0] for x in (0.0, 0.05, 0.1) for y in (0.0, 0.04, 0.08)])
    T_ct = np.linalg.inv(A @ X_TRUE) @ T_bt
    pc = p @ T_ct[:3, :3].T + T_ct[:3, 3]
    uv = 500 * pc[:, :2] / pc[:, 2:] + [320, 240] + 0.5
    theta = np.array([500.0, 500.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0])
    f = flange_board_factor(uv, p, t, t_f, T_bf, np.tile([1e-4, 5e-5], (len(t_f), 1)), 1, 2, 3, 4, theta, 0.0, 0.5,
                            gtsam.Pose3(X_TRUE), gtsam.Pose3(T_bt), 0.01)
    v = _values(X_TRUE, T_bt, 0.012)
    v.insert(4, theta + 1.0)
    assert_jacobians_match(f, v, eps=1e-7)


def test_autocorrelation_time_of_white_and_correlated_noise():
    rng = np.random.default_rng(5)
    white = rng.normal(size=(3000, 2))
    assert integrated_autocorrelation_time(white) < 1.5
    # AR(1) with phi = 0.9: tau = (1 + phi) / (1 - phi) = 19.
    x = np.zeros(20000)
    for i in range(1, len(x)):
        x[i] = 0.9 * x[i - 1] + rng.normal()
    assert 14 < integrated_autocorrelation_time(x[:, None]) < 24


# ----------------------------------------------------------------------------
# Recovery
# ----------------------------------------------------------------------------


def test_recovers_dt_and_hand_eye_within_4_sigma():
    est = solve_messages(simulate(np.random.default_rng(11)))
    dt = est["time_offset"]
    assert dt["sigma"] is not None and abs(dt["value"] - 0.015) < 4 * dt["sigma"], dt
    assert dt["sigma"] < 2e-3
    C = np.asarray(est["hand_eye_covariance"])
    err = hand_eye_error(est)
    assert np.all(np.abs(err) < 4 * np.sqrt(np.diag(C))), (err, np.sqrt(np.diag(C)))
    T_bt = np.asarray(est["T_base_target"])
    assert np.linalg.norm(T_bt[:3, 3] - T_BT_TRUE[:3, 3]) < 5e-3
    # White noise: the images count as independent, no inflation; residuals as stated.
    assert est["stats"]["target_pose_correlation"]["sigma_inflation"] < 1.3
    assert 0.7 < est["stats"]["target_pose_residual"]["chi2_per_component"] < 1.3
    assert est["kinematics"]["model"]["reason"] == "no kinematic corrections: the robot sent flange poses, not joint angles"
    assert est["joint_offsets"] is None and "flange poses" in est["stats"]["undetermined"]["joint_offsets"]
    assert est["intrinsics"]["K"] == CAMERA["K"] and est["intrinsics"]["refined"] is False


def test_reported_sigmas_are_honest_over_seeds():
    """NEES of (X, dt) over seeds: chi2 with 7 dof per run, mean near 7 (not 70, not 0.7)."""
    nees = []
    for seed in range(4):
        est = solve_messages(simulate(np.random.default_rng(100 + seed), duration=12.0))
        # Covariance of [X rot, X trans] (flange frame) and dt, taken as independent blocks.
        C = np.asarray(est["hand_eye_covariance"])
        e = hand_eye_error(est)
        dt = est["time_offset"]
        nees.append(e @ np.linalg.solve(C, e) + ((dt["value"] - 0.015) / dt["sigma"]) ** 2)
    assert 7 * 0.3 < np.mean(nees) < 7 * 2.5, nees


def test_correlated_pose_errors_widen_the_sigmas_enough():
    """Board-pose errors correlated over ~40 images (AR(1), phi 0.95): the sigmas grow to cover the error."""
    est = solve_messages(simulate(np.random.default_rng(12), phi=0.95))
    corr = est["stats"]["target_pose_correlation"]
    assert 20 < corr["integrated_autocorrelation_time_images"] < 80  # (1 + phi) / (1 - phi) = 39
    dt, C = est["time_offset"], np.asarray(est["hand_eye_covariance"])
    assert abs(dt["value"] - 0.015) < 4 * dt["sigma"]
    assert np.all(np.abs(hand_eye_error(est)) < 4 * np.sqrt(np.diag(C)))


def test_corners_with_flange_poses_recover_dt():
    """camera/target with corners, seen from interpolated flange poses: dt and X too."""
    rng = np.random.default_rng(8)
    msgs = [m for m in simulate(rng, duration=12.0) if m[0] != "camera/target_pose"]
    p = np.array([[x, y, 0.0] for x in np.arange(-0.1, 0.11, 0.05) for y in np.arange(-0.1, 0.11, 0.05)])
    t0, dt = 1000.0, 0.015
    t_c = t0 + 0.3 + np.arange(0.0, 11.4, 0.1)
    for i, (t, T_bf) in enumerate(zip(t_c, flange_trajectory(t_c + dt - t0))):
        T_ct = np.linalg.inv(T_bf @ X_TRUE) @ T_BT_TRUE
        pc = p @ T_ct[:3, :3].T + T_ct[:3, 3]
        uv = 500 * pc[:, :2] / pc[:, 2:] + [320, 240] + rng.normal(0, 0.5, (len(p), 2))
        msgs.append(("camera/target", {"stamp": float(t), "seq": i, "corners": uv.tolist(),
                                       "object_points": p.tolist()}))
    est = solve_messages(msgs)
    assert abs(est["time_offset"]["value"] - dt) < 4 * est["time_offset"]["sigma"]
    C = np.asarray(est["hand_eye_covariance"])
    assert np.all(np.abs(hand_eye_error(est)) < 4 * np.sqrt(np.diag(C)))
    assert est["stats"]["target_detections_used"] == len(t_c)


# ----------------------------------------------------------------------------
# Messages at the boundary
# ----------------------------------------------------------------------------

GOOD = {"stamp": 1.0, "seq": 0, "T_base_flange": np.eye(4).tolist(), "sigma": {"rot": 1e-4, "trans": 1e-5}}


def _with(topic_key, **changes):
    msg = json.loads(json.dumps(GOOD))
    if topic_key != "T_base_flange":
        msg[topic_key] = msg.pop("T_base_flange")
    msg.update(changes)
    return msg


@pytest.mark.parametrize("topic,key", [("flange_pose", "T_base_flange"), ("camera/target_pose", "T_camera_target")])
@pytest.mark.parametrize("change,reason", [
    ({"sigma": {"rot": 0.0, "trans": 1e-5}}, "out_of_range"),
    ({"sigma": {"rot": 1e-4, "trans": -1.0}}, "out_of_range"),
    ({"sigma": {"rot": 1e-4}}, "missing_field"),
    ({"sigma": None}, "wrong_type"),
    ("no_sigma", "missing_field"),
    ("reflection", "not_rotation"),
    ("sheared", "not_rotation"),
    ("bad_last_row", "out_of_range"),
    ("three_rows", "wrong_length"),
    ("nan", "non_finite"),
    ({"seq": -1}, "out_of_range"),
    ({"stamp": "now"}, "wrong_type"),
])
def test_malformed_pose_messages_are_rejected_by_reason(topic, key, change, reason):
    msg = _with(key)
    T = np.eye(4)
    if change == "no_sigma":
        del msg["sigma"]
    elif change == "reflection":
        T[0, 0] = -1.0
    elif change == "sheared":
        T[0, 1] = 0.1
    elif change == "bad_last_row":
        T[3, 0] = 0.5
    elif isinstance(change, dict):
        msg.update(change)
    if isinstance(change, str) and change not in ("no_sigma",):
        msg[key] = T.tolist()
    if change == "three_rows":
        msg[key] = T[:3].tolist()
    text = json.dumps(msg)
    if change == "nan":
        text = text.replace("1.0", "NaN", 1)  # the matrix's first element
    with pytest.raises(MessageError) as err:
        parse(topic, text.encode())
    assert err.value.reason == reason
    assert topic in str(err.value)


def test_good_pose_messages_parse():
    f = parse("flange_pose", json.dumps(GOOD).encode())
    assert f.sigma_rot == 1e-4 and f.T_base_flange.shape == (4, 4) and not f.T_base_flange.flags.writeable
    t = parse("camera/target_pose", json.dumps(_with("T_camera_target")).encode())
    assert t.T_camera_target.shape == (4, 4)


def test_setup_without_robot_refuses_joint_states_by_reason():
    est = Estimator()
    js = json.dumps({"stamp": 0.5, "seq": 0, "position": [0.0] * 6}).encode()
    assert est.add("joint_states", js)  # before the Setup: held until its joint order is known
    assert est.add("setup", json.dumps({"camera": CAMERA}).encode())
    assert not est.add("joint_states", json.dumps({"stamp": 1.0, "seq": 1, "position": [0.0] * 6}).encode())
    rej = est.rejections.as_dict()
    assert rej["by_reason"] == {"no_robot": 2}
    assert "flange_pose" in rej["examples"]["joint_states/no_robot"]
    assert len(est.joints) == 0
    with pytest.raises(EyesyncError, match="flange pose"):
        est.solve()


def test_setup_with_robot_but_only_flange_poses_takes_the_pose_path():
    from eyesync.simdata.board import BoardScenario, simulate_board

    setup = next(p for t, _, p in simulate_board(BoardScenario(n_views=3, seed=1)).messages if t == "setup")
    msgs = [("setup", {**setup, "camera": CAMERA})] + simulate(np.random.default_rng(9), duration=6.0)[1:]
    est = solve_messages(msgs)
    assert est["kinematics"]["model"]["kind"] == "flange_poses" and est["joint_offsets"] is None
    assert abs(est["time_offset"]["value"] - 0.015) < 4 * est["time_offset"]["sigma"]


def test_joint_states_without_line_plane_still_calibrate():
    from eyesync.simdata.board import BoardScenario, simulate_board

    est = Estimator()
    for topic, _, payload in simulate_board(BoardScenario(n_views=6, seed=1)).messages:
        if topic == "setup":
            payload = {k: v for k, v in payload.items() if k != "line_plane"}
        assert est.add(topic, json.dumps(payload).encode())
    assert est.add("camera/target_pose", json.dumps(_with("T_camera_target")).encode())
    out = est.solve()
    assert out["T_flange_camera"] is not None and out["kinematics"]["model"]["kind"] != "flange_poses"
    assert "1 board poses" in out["stats"]["pose_inputs_unused"]  # said, not silently dropped


def test_setup_without_line_plane_refuses_lines_and_duplicates_are_counted():
    est = Estimator()
    est.add("setup", json.dumps({"camera": CAMERA}).encode())
    assert not est.add("camera/line", json.dumps({"stamp": 1.0, "seq": 0, "points": [[1, 2], [3, 4]]}).encode())
    assert est.add("flange_pose", json.dumps(GOOD).encode())
    assert not est.add("flange_pose", json.dumps(GOOD).encode())
    assert est.rejections.as_dict()["by_reason"] == {"no_line_plane": 1, "duplicate": 1}


# ----------------------------------------------------------------------------
# Logs, the batch command, the live service, the real stream
# ----------------------------------------------------------------------------


def test_log_of_pose_inputs_solves_with_the_cli(tmp_path):
    log = tmp_path / "poses.mcap"
    with LogWriter(log) as w:
        for i, (topic, payload) in enumerate(simulate(np.random.default_rng(4), duration=8.0)):
            w.write(topic, payload, log_time_ns=10**9 + i * 10**6)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "eyesync.clients.cli", "solve", str(log), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    est = json.loads((out / "poses.json").read_text())
    assert abs(est["time_offset"]["value"] - 0.015) < 4 * est["time_offset"]["sigma"]


def test_live_service_forwards_pose_inputs_to_its_solver(tmp_path):
    from eyesync.service.server import EyesyncService, ServiceConfig
    from eyesync.service.zenoh_io import ZenohOptions, key
    from tests.test_service import free_port, wait_for

    msgs = simulate(np.random.default_rng(6), duration=8.0)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(robot="p1", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)
    n_tp = sum(1 for t, _ in msgs if t == "camera/target_pose")
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        assert wait_for(lambda: any(True for _ in s.liveliness().get("eyesync/*/alive", timeout=0.5)))
        pubs = {}
        for topic, payload in msgs:
            if topic not in pubs:
                pubs[topic] = s.declare_publisher(key("eyesync", "p1", topic),
                                                  congestion_control=zenoh.CongestionControl.BLOCK)
            pubs[topic].put(json.dumps(payload).encode())
        assert wait_for(lambda: service.latest is not None and service.latest["stats"].get("target_poses") == n_tp,
                        timeout=60)
        live = service.latest
    assert abs(live["time_offset"]["value"] - 0.015) < 4 * live["time_offset"]["sigma"]
    batch = solve_log(service.log_path)  # its own log gives the live answer
    np.testing.assert_allclose(batch["T_flange_camera"], live["T_flange_camera"], atol=1e-9)


@pytest.mark.skipif(not ETHZ.exists(), reason=f"the real ethz stream is not here ({ETHZ})")
def test_ethz_real_stream_end_to_end(tmp_path):
    """eyesync solve of the real robot-arm stream: dt and X with sigmas, near the reference fits."""
    proc = subprocess.run([sys.executable, "-m", "eyesync.clients.cli", "solve", str(ETHZ), "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    est = json.loads((tmp_path / "ethz_stream_v2.json").read_text())
    dt = est["time_offset"]
    # Reference: camera minus robot lag +0.019 s (+-10 ms, a shallow curve): contract dt -0.019 s.
    assert dt["sigma"] is not None and abs(dt["value"] + 0.019) < 0.010
    X, sig = np.asarray(est["T_flange_camera"]), np.asarray(est["hand_eye_sigma"]["trans"])
    reference = np.array([-1.13, -21.89, -0.01]) * 1e-3  # Daniilidis on a 1 s subsample at the lag
    assert np.all(np.abs(X[:3, 3] - reference) < 4 * sig), (X[:3, 3], sig)
    assert est["joint_offsets"] is None and est["kinematics"]["model"]["kind"] == "flange_poses"
    assert est["stats"]["target_poses_used"] > 1600


def test_pose_messages_and_setup_without_robot_fit_their_json_schemas():
    jsonschema = pytest.importorskip("jsonschema")
    from eyesync.service.messages import SCHEMAS

    msgs = simulate(np.random.default_rng(2), duration=1.0)
    for topic, payload in msgs[:3] + msgs[-2:]:
        jsonschema.validate(payload, SCHEMAS[topic][1])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**msgs[1][1], "T_base_flange": [[1.0, 0.0]]}, SCHEMAS["flange_pose"][1])
