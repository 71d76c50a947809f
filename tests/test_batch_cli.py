"""The batch command and the CLI on real MCAP files, including the contract's example logs."""

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest

from eyesync.clients.simfiles import write_simulation
from eyesync.service.batch import solve_log, solve_logs
from eyesync.service.estimator import EstimatorConfig
from eyesync.service.log import LogWriter
from eyesync.simdata.board import BoardScenario, simulate_board
from test_board_calibration import hand_eye_error

EYESYNC = [sys.executable, "-m", "eyesync.clients.cli"]


def run(args, **kw):
    return subprocess.run(EYESYNC + args, capture_output=True, text=True, timeout=120, **kw)


@pytest.mark.parametrize("kinematics, max_trans_m", [("dh", 2e-3), ("fixed", 0.5e-3)])
def test_example_board_log_solved_near_truth(examples_dir, kinematics, max_trans_m):
    # The log's robot is exactly nominal: trusting the DH table ("fixed") is right there;
    # the default "dh" fits kinematic corrections too and, honestly, reports a larger sigma
    # along the optical axis (a2 and X's z trade off with these views; docs/design.md).
    estimate = solve_log(examples_dir / "board_10views.mcap", EstimatorConfig(kinematics=kinematics))
    truth = json.loads((examples_dir / "board_10views.truth.json").read_text())
    e = hand_eye_error(estimate, truth)
    sigma = np.sqrt(np.diag(np.asarray(estimate["hand_eye_covariance"])))
    assert np.all(np.abs(e) < 4 * sigma), (e, sigma)
    assert np.linalg.norm(e[3:]) < max_trans_m and np.linalg.norm(e[:3]) < 3e-3
    T_bt, T_bt_true = np.asarray(estimate["T_base_target"]), np.asarray(truth["T_base_target"])
    assert np.linalg.norm(T_bt[:3, 3] - T_bt_true[:3, 3]) < 2e-3
    assert estimate["stats"]["rejected"]["total"] == 0
    assert estimate["stats"]["views_used"] == 10


def test_cli_simdata_solve_export(tmp_path):
    log = tmp_path / "views.mcap"
    r = run(["simdata", "board", "--out", str(log), "--views", "8", "--seed", "4"])
    assert r.returncode == 0, r.stderr
    assert log.exists() and (tmp_path / "views.truth.json").exists()
    truth = json.loads((tmp_path / "views.truth.json").read_text())
    assert b"q_true" not in log.read_bytes()  # the truth stays beside the log, never inside

    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(b"not an mcap file at all")
    out = tmp_path / "out"
    r = run(["solve", str(log), str(bad), "--out", str(out)])
    assert r.returncode != 0
    assert "garbage.mcap" in r.stderr and "not an MCAP file" in r.stderr
    assert not (out / "garbage.json").exists()
    estimate = json.loads((out / "views.json").read_text())
    assert np.linalg.norm(hand_eye_error(estimate, truth)[3:]) < 1e-3

    r = run(["export", str(out / "views.json"), "--format", "urdf"])
    assert r.returncode == 0, r.stderr
    origin = ET.fromstring(r.stdout).find("joint/origin")
    xyz = np.array([float(v) for v in origin.get("xyz").split()])
    np.testing.assert_allclose(xyz, np.asarray(estimate["T_flange_camera"])[:3, 3], atol=1e-8)
    roll, pitch, yaw = (float(v) for v in origin.get("rpy").split())
    Rz = cv2.Rodrigues(np.array([0.0, 0.0, yaw]))[0]
    Ry = cv2.Rodrigues(np.array([0.0, pitch, 0.0]))[0]
    Rx = cv2.Rodrigues(np.array([roll, 0.0, 0.0]))[0]
    np.testing.assert_allclose(Rz @ Ry @ Rx, np.asarray(estimate["T_flange_camera"])[:3, :3], atol=1e-9)

    yaml = tmp_path / "cam.yaml"
    r = run(["export", str(out / "views.json"), "--format", "opencv-yaml", "--out", str(yaml)])
    assert r.returncode == 0, r.stderr
    fs = cv2.FileStorage(str(yaml), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), estimate["intrinsics"]["K"])
    assert int(fs.getNode("image_width").real()) == 1392


def test_cli_reports_known_errors_on_one_line(tmp_path):
    r = run(["export", str(tmp_path / "missing.json"), "--format", "urdf"])
    assert r.returncode == 1
    assert r.stderr.strip().count("\n") == 0 and "cannot read Estimate" in r.stderr


def test_bad_messages_rejected_by_reason_and_good_ones_solved(tmp_path):
    sim = simulate_board(BoardScenario(n_views=8, seed=9))
    good = next(p for t, _, p in sim.messages if t == "camera/target")
    log = tmp_path / "dirty.mcap"
    bad = [
        ("camera/target", {**good, "seq": 1000, "corners": good["corners"][:-1]}),  # lengths differ
        ("camera/target", {**good, "seq": 1001, "object_points": []}),  # corners without object points
        ("camera/target", b'{"stamp": 1.0, "seq": 1002, "corners": [[NaN, 1]], "object_points": [[0, 0, 0]]}'),
        ("joint_states", {"stamp": "yesterday", "seq": 99999, "position": [0] * 6}),
        ("joint_states", {"stamp": 101.0, "seq": 99998, "position": [0] * 5}),
        ("joint_states", b"{not json"),
    ]
    with LogWriter(log) as w:
        for i, (topic, _, payload) in enumerate(sim.messages):
            w.write(topic, payload, sim.messages[i][1])
            if i < len(bad):
                w.write(bad[i][0], bad[i][1], sim.messages[i][1] + 1)
    clean = solve_log(write_simulation(sim, tmp_path / "clean.mcap")[0])
    estimate = solve_log(log)
    rejected = estimate["stats"]["rejected"]
    assert rejected["total"] == len(bad)
    assert set(rejected["by_reason"]) >= {"mismatched_lengths", "non_finite", "wrong_type", "wrong_length", "bad_json"}
    np.testing.assert_allclose(estimate["T_flange_camera"], clean["T_flange_camera"], atol=1e-9)


def test_many_logs_in_parallel(tmp_path):
    logs = []
    for seed in (1, 2):
        sim = simulate_board(BoardScenario(n_views=6, seed=seed))
        logs.append(str(write_simulation(sim, tmp_path / f"log{seed}.mcap")[0]))
    results = solve_logs(logs, str(tmp_path / "out"), jobs=2, progress=None)
    assert all(r.error is None for r in results)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["log1.json", "log2.json"]


def test_demo_runs_end_to_end(tmp_path):
    r = run(["demo", "--synthetic", "--out", str(tmp_path), "--views", "8"])
    assert r.returncode == 0, r.stderr
    for name in ("board.mcap", "board.truth.json", "board.json", "board_calibration.png", "three_phases.json"):
        assert (tmp_path / name).exists(), name
    assert "| eyesync |" in r.stdout and "time offset dt (ms)" in r.stdout
    estimate = json.loads((tmp_path / "three_phases.json").read_text())
    assert abs(estimate["time_offset"]["value"] - 0.010) < 4 * estimate["time_offset"]["sigma"]


def test_join_solves_a_runs_files_as_one_log(tmp_path):
    # A service's log folder: the run split over files, each starting with the Setup (as the log child writes
    # them), the first file's last messages again in the second (re-sent to a restarted log child). Joined,
    # they are the whole log: the same Estimate as the one file; given in any order.
    sim = simulate_board(BoardScenario(n_views=8, seed=9))
    whole = write_simulation(sim, tmp_path / "whole.mcap")[0]
    setup, rest = sim.messages[0], sim.messages[1:]
    cut = len(rest) // 2
    parts = [[setup] + rest[:cut], [setup] + rest[cut - 20:]]
    for i, part in enumerate(parts):
        with LogWriter(tmp_path / f"r1-{i:04d}.mcap") as w:
            for topic, t, payload in part:
                w.write(topic, payload, t)
    files = [str(tmp_path / "r1-0001.mcap"), str(tmp_path / "r1-0000.mcap")]
    r = run(["solve", "--join", "r1", "--out", str(tmp_path / "out"), *files])
    assert r.returncode == 0, r.stderr
    joined = json.loads((tmp_path / "out" / "r1.json").read_text())
    expected = solve_log(whole)
    np.testing.assert_allclose(joined["T_flange_camera"], expected["T_flange_camera"], atol=1e-9)
    assert joined["stats"]["views_used"] == 8
    assert joined["stats"]["rejected"]["by_reason"].get("duplicate", 0) >= 20  # the re-sent copies, counted once
    # Each file alone is a different (smaller) problem: what --join is for.
    alone = solve_log(files[1])
    assert alone["stats"]["views_used"] < 8

    # One unreadable file: one line naming it, exit 1, no Estimate, no traceback.
    (tmp_path / "r1-0002.mcap").write_bytes(b"not an mcap file")
    r = run(["solve", "--join", "r1b", "--out", str(tmp_path / "out"), *files, str(tmp_path / "r1-0002.mcap")])
    assert r.returncode == 1 and "r1-0002.mcap" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "out" / "r1b.json").exists()
    r = run(["solve", "--join", "../x", "--out", str(tmp_path / "out"), *files])
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
