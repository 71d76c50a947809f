"""The live service on real Zenoh sessions over loopback (multicast scouting off)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from clients.query import fetch, format_estimate
from service.batch import solve_log
from service.server import EyesyncService, ServiceConfig
from service.zenoh_io import ZenohOptions, key
from simdata.board import BoardScenario, simulate_board


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def publish(session, robot, messages, bad=()):
    pubs = {}
    for topic, _, payload in messages:
        if topic not in pubs:
            pubs[topic] = session.declare_publisher(key("eyesync", robot, topic),
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
        pubs[topic].put(json.dumps(payload).encode())
    for topic, payload in bad:
        session.put(key("eyesync", robot, topic), payload)


def wait_for(cond, timeout=20.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.05)
    return False


@pytest.fixture
def board_sim():
    return simulate_board(BoardScenario(n_views=8, seed=21))


def test_service_estimates_logs_and_matches_batch(tmp_path, board_sim):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = ServiceConfig(robot="r1", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)
    client = ZenohOptions(connect=[endpoint])
    with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
        assert wait_for(lambda: any(True for _ in s.liveliness().get("eyesync/*/alive", timeout=0.5)))
        publish(s, "r1", board_sim.messages,
                bad=[("joint_states", b"{not json"), ("camera/target", b'{"stamp": 1, "seq": 1}')])
        n_cam = sum(1 for t, _, _ in board_sim.messages if t == "camera/target")
        assert wait_for(lambda: service.latest is not None
                        and service.latest["stats"]["target_detections"] == n_cam and service._queue.empty())
        time.sleep(0.5)  # let the last update land
        est = fetch("r1", "eyesync", client, session=s)
        status = fetch("r1", "eyesync", client, "status", session=s)
    assert status["rejected"]["by_reason"] == {"bad_json": 1, "missing_field": 1}
    assert status["accepted"]["camera/target"] == n_cam
    assert "T_flange_camera" in format_estimate(est)
    # The service's own log solved in batch gives the live answer.
    batch = solve_log(service.log_path)
    np.testing.assert_allclose(np.asarray(est["T_flange_camera"]), np.asarray(batch["T_flange_camera"]), atol=1e-9)
    X, Xt = np.asarray(est["T_flange_camera"]), np.asarray(board_sim.truth["T_flange_camera"])
    assert np.linalg.norm(X[:3, 3] - Xt[:3, 3]) < 2e-3


def test_restart_replays_its_logs(tmp_path, board_sim):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    half = len(board_sim.messages) // 2
    cfg = ServiceConfig(robot="r2", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)
    client = ZenohOptions(connect=[endpoint])
    with EyesyncService(cfg) as first, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        publish(s, "r2", board_sim.messages[:half])
        assert wait_for(lambda: sum(first._accepted.values()) == half and first._queue.empty())
    with EyesyncService(ServiceConfig(robot="r2", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path,
                                      min_period=0.2)) as second, zenoh.open(client.config()) as s:
        assert second._replayed == half
        time.sleep(0.3)
        publish(s, "r2", board_sim.messages[half:])
        n_cam = sum(1 for t, _, _ in board_sim.messages if t == "camera/target")
        assert wait_for(lambda: second.latest is not None and second.latest["stats"]["target_detections"] == n_cam)
    assert len(list(tmp_path.glob("r2-*.mcap"))) == 2


def test_bad_robot_id_refused():
    from factors.errors import EyesyncError

    for bad in ("../x", "a*", "a/b", "", "$x"):
        with pytest.raises(EyesyncError):
            EyesyncService(ServiceConfig(robot=bad))


def test_serve_cli_stops_cleanly_on_sigterm(tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "clients.cli", "serve", "--robot", "r3", "--listen",
                             f"tcp/127.0.0.1:{port}", "--log-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "eyesync serving" in proc.stdout.readline()
        with zenoh.open(ZenohOptions(connect=[f"tcp/127.0.0.1:{port}"]).config()) as s:
            time.sleep(0.3)
            publish(s, "r3", simulate_board(BoardScenario(n_views=4, seed=2)).messages[:50])
            time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "log closed" in out
    logs = list(tmp_path.glob("r3-*.mcap"))
    assert len(logs) == 1 and logs[0].stat().st_size > 0
