"""The live service on real Zenoh sessions over loopback (multicast scouting off)."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from eyesync.clients.query import fetch, format_estimate
from eyesync.service.batch import solve_log
from eyesync.service.server import EyesyncService, ServiceConfig
from eyesync.service.zenoh_io import ZenohOptions, free_port, key
from eyesync.simdata.board import BoardScenario, simulate_board


def publish(session, robot, messages, bad=(), pace_s=0.0):
    """Put ``(topic, stamp, payload)`` messages on the robot's keys (``pace_s`` s apart), then ``bad`` raw ones."""
    pubs = {}
    for topic, _, payload in messages:
        if topic not in pubs:
            pubs[topic] = session.declare_publisher(key("eyesync", robot, topic),
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
        pubs[topic].put(json.dumps(payload).encode())
        if pace_s:
            time.sleep(pace_s)
    for topic, payload in bad:
        session.put(key("eyesync", robot, topic), payload)


def wait_for(cond, timeout=30.0):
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
    from eyesync.factors.errors import EyesyncError

    for bad in ("../x", "a*", "a/b", "", "$x"):
        with pytest.raises(EyesyncError):
            EyesyncService(ServiceConfig(robot=bad))


def test_serve_cli_stops_cleanly_on_sigterm(tmp_path):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "eyesync.clients.cli", "serve", "--robot", "r3", "--listen",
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


def _malformed(rng, n):
    """``n`` hostile payloads: broken JSON, wrong types, NaN/inf, huge arrays, wrong lengths, odd stamps."""
    good_js = {"stamp": 100.0, "seq": 10**6, "position": [0.1] * 6}
    kinds = [
        lambda i: (b"{not json" + bytes([i % 256])),
        lambda i: json.dumps({**good_js, "seq": 10**6 + i, "position": [0.1] * (i % 6)}).encode(),
        lambda i: json.dumps({**good_js, "seq": 10**6 + i, "position": ["a"] * 6}).encode(),
        lambda i: b'{"stamp": NaN, "seq": 1, "position": [0,0,0,0,0,0]}',
        lambda i: b'{"stamp": 1e300, "seq": 1, "position": [0,0,0,0,0,0]}',
        lambda i: json.dumps({"stamp": 1.0, "seq": -i - 1, "position": [0] * 6}).encode(),
        lambda i: json.dumps({"stamp": 1.0, "seq": 1, "corners": [[1, 2]] * 3, "object_points": [[0, 0]] * 3}).encode(),
        lambda i: json.dumps({"stamp": 1.0, "seq": 1, "points": [[1.0, True]] * 4}).encode(),
        lambda i: b"[1, 2, 3]",
        lambda i: json.dumps({"stamp": 1.0, "seq": 1, "points": [[0.0, 0.0]] * 200_001}).encode(),
    ]
    topics = ["joint_states", "joint_states", "joint_states", "joint_states", "joint_states", "joint_states",
              "camera/target", "camera/line", "camera/line", "camera/line"]
    for i in range(n):
        k = int(rng.integers(len(kinds))) if i >= len(kinds) else i
        yield topics[k], kinds[k](i) if k != 9 or i < 20 else kinds[0](i)


def test_fuzz_malformed_messages_counted_and_estimate_unchanged(tmp_path, board_sim):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    client = ZenohOptions(connect=[endpoint])
    rng = np.random.default_rng(0)
    bad = list(_malformed(rng, 10_000))
    cfg = ServiceConfig(robot="fz", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)
    with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        good = board_sim.messages
        step = len(bad) // len(good) + 1
        pubs = {}
        # The Setup first, and taken: joint states and the Setup travel apart (a channel, a callback), and
        # what comes before the Setup is judged by other rules (tests/test_joint_batch.py).
        assert good[0][0] == "setup"
        s.put(key("eyesync", "fz", "setup"), json.dumps(good[0][2]).encode())
        assert wait_for(lambda: service.setup is not None)
        for j, (topic, _, payload) in enumerate(good):
            pubs.setdefault(topic, s.declare_publisher(key("eyesync", "fz", topic),
                                                       congestion_control=zenoh.CongestionControl.BLOCK))
            pubs[topic].put(json.dumps(payload).encode())
            for t, p in bad[j * step:(j + 1) * step]:
                pubs.setdefault(t, s.declare_publisher(key("eyesync", "fz", t),
                                                       congestion_control=zenoh.CongestionControl.BLOCK))
                pubs[t].put(p)
        # Another robot's key never reaches this service; a wildcard put does (Zenoh delivers it to every
        # match) and is validated like any other message.
        s.put("eyesync/other/joint_states", b"{}")
        s.put("eyesync/*/joint_states", b"{}")
        total = len(good) + 1 + len(bad) + 1  # the Setup twice
        assert wait_for(lambda: sum(service._received.values()) == total and service._queue.empty(), timeout=60)
        n_cam = sum(1 for t, _, _ in good if t == "camera/target")
        assert wait_for(lambda: service.latest is not None and service.latest["stats"]["target_detections"] == n_cam)
        time.sleep(0.5)
        live = service.latest
        status = service.status()
    assert status["rejected"]["total"] == len(bad) + 1
    assert status["dropped_queue_full"] == 0
    assert set(status["rejected"]["by_reason"]) >= {"bad_json", "wrong_length", "wrong_type", "non_finite",
                                                    "out_of_range", "too_large", "not_object"}
    clean = solve_log(service.log_path)  # the log holds only what was accepted
    np.testing.assert_allclose(live["T_flange_camera"], clean["T_flange_camera"], atol=1e-9)


def test_kill_9_then_restart_loses_nothing_flushed(tmp_path, board_sim):
    """A service killed with SIGKILL keeps every message it flushed; a restart replays them and goes on."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cmd = [sys.executable, "-m", "eyesync.clients.cli", "serve", "--robot", "k9", "--listen", endpoint,
           "--log-dir", str(tmp_path), "--min-period", "0.2"]
    half = len(board_sim.messages) // 2
    client = ZenohOptions(connect=[endpoint])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "eyesync serving" in proc.stdout.readline()
        with zenoh.open(client.config()) as s:
            time.sleep(0.3)
            publish(s, "k9", board_sim.messages[:half])
            assert wait_for(lambda: sum(fetch("k9", "eyesync", client, "status", session=s)["accepted"].values()) == half)
            time.sleep(0.5)  # past one flush period
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    cfg = ServiceConfig(robot="k9", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)
    with EyesyncService(cfg) as second, zenoh.open(client.config()) as s:
        assert second._replayed == half  # every accepted message survived the kill
        time.sleep(0.3)
        publish(s, "k9", board_sim.messages[half:])
        n_cam = sum(1 for t, _, _ in board_sim.messages if t == "camera/target")
        assert wait_for(lambda: second.latest is not None and second.latest["stats"]["target_detections"] == n_cam
                        and second._queue.empty())
        time.sleep(0.5)
        live = second.latest
    # As without the kill: the whole run solved in batch from the messages themselves.
    from eyesync.service.estimator import Estimator

    ref = Estimator()
    for topic, _, payload in board_sim.messages:
        ref.add(topic, payload)
    np.testing.assert_allclose(live["T_flange_camera"], ref.solve()["T_flange_camera"], atol=1e-8)


def _paced(session_factory, robot, messages, speed, between=lambda: None):
    """Publish ``messages`` at ``speed`` x their log-time pace; a new publisher session for each half,
    ``between()`` called in the pause between them."""
    half = len(messages) // 2
    for i, part in enumerate((messages[:half], messages[half:])):  # the publisher restarts mid-run
        if i == 1:
            between()
        with session_factory() as s:
            pubs = {}
            wall0 = time.time() - (part[0][1] - messages[0][1]) * 1e-9 / speed
            for topic, lt, payload in part:
                d = wall0 + (lt - messages[0][1]) * 1e-9 / speed - time.time()
                if d > 0:
                    time.sleep(d)
                if topic not in pubs:
                    pubs[topic] = s.declare_publisher(key("eyesync", robot, topic),
                                                      congestion_control=zenoh.CongestionControl.BLOCK)
                pubs[topic].put(json.dumps(payload).encode())
            time.sleep(0.3)


def _all_taken(service, messages) -> bool:
    """Every message published has been taken in (joint states wait in Zenoh's channel, uncounted)."""
    st = service.status()
    return sum(st["received"].values()) >= len(messages) and st["queue_depth"] == 0


def test_live_line_frames_folded_and_final_equals_batch(tmp_path):
    from eyesync.simdata.line import LineScenario, simulate_line

    messages = simulate_line(LineScenario(seed=6, line_length=0.5, laps=8, n_board_views=6)).messages
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohOptions(connect=[endpoint])
    cfg = ServiceConfig(robot="ln", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, relinearize_period=0.2)
    live_seen = []
    with EyesyncService(cfg) as service:
        with zenoh.open(client.config()) as s:
            s.declare_subscriber(key("eyesync", "ln", "estimate"),
                                 lambda smp: live_seen.append(json.loads(smp.payload.to_bytes())["stats"]["live"]))
            time.sleep(0.3)
            # Between the halves the robot pauses until a batch solve has the first half (a loaded machine
            # may solve slower than 3x real time): the second half's laps then revisit a known line.
            half = len(messages) // 2
            _paced(lambda: zenoh.open(client.config()), "ln", messages, speed=3.0,
                   between=lambda: wait_for(lambda: (service.latest or {}).get("stats", {}).get("live", {})
                                            .get("batch_messages", 0) >= half, timeout=60))
            assert wait_for(lambda: _all_taken(service, messages))
            status = fetch("ln", "eyesync", client, "status", session=s)
    final = service.latest
    assert status["frames"]["folded"] > 50, status["frames"]  # the later laps revisit the line the batch solves reconstructed
    assert any(x["frames_folded_since_batch"] > 0 for x in live_seen)  # published between batch solves
    assert status["frame_update_s"]["n"] >= status["frames"]["folded"]
    cpu, wall = status["frame_update_cpu_s"], status["frame_update_s"]
    assert cpu["n"] == wall["n"] and 0 < cpu["p50"] <= 1.1 * wall["p50"]  # a fold's CPU time is within its wall time
    assert status["accepted"]["camera/line"] == sum(t == "camera/line" for t, _, _ in messages)
    assert status["rejected"]["total"] == 0 and status["dropped_queue_full"] == 0
    assert status["frames"]["waiting_for_batch"] == 0  # new line continues the reference: no frame waits
    assert status["internal_errors"] == {} and status["log_errors"] == 0
    batch = solve_log(service.log_path)
    # The contract: the same answer "within the solvers' tolerance". The batch child and the log see the same
    # messages, but in the order each took them in (two publisher sessions here, joint states in bulk), and
    # the child's board stage may come from an earlier solve of the same views: LM stops within its
    # tolerance of the same minimum (measured: 3e-8 relative in dt; 2e-3 sigma in dz once), so 1e-2 sigma.
    for name in ("time_offset", "scale_error", "rotation_error"):
        assert final[name]["value"] == pytest.approx(batch[name]["value"], abs=1e-2 * batch[name]["sigma"]), name
    assert final["stats"]["line_detections"] == batch["stats"]["line_detections"]


def test_worker_survives_an_internal_error_and_a_lost_log_folder(tmp_path, monkeypatch):
    """A bug in one live update, and the log folder replaced by a file mid-run: reported, nothing stops."""
    from eyesync.service.incremental import IncrementalLine
    from eyesync.simdata.line import LineScenario, simulate_line

    fold, calls = IncrementalLine.fold, []

    def failing_once(self, dets, joints):
        calls.append(len(dets))
        if len(calls) == 1:  # the first: under load frames are folded many at a time, so calls are few
            raise RuntimeError("injected")
        return fold(self, dets, joints)

    monkeypatch.setattr(IncrementalLine, "fold", failing_once)
    messages = simulate_line(LineScenario(seed=6, line_length=0.4, laps=1, n_board_views=6)).messages
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohOptions(connect=[endpoint])
    log_dir = tmp_path / "logs"
    cfg = ServiceConfig(robot="err", zenoh=ZenohOptions(listen=[endpoint]), log_dir=log_dir, relinearize_period=0.2,
                        rotate_bytes=200_000)
    with EyesyncService(cfg) as service:

        def lose_the_log_folder():
            for f in log_dir.iterdir():
                f.unlink()
            log_dir.rmdir()
            log_dir.write_text("not a folder")  # the next rotation cannot create its file

        # At real time, so that frames come after the first anchor (a slow first batch solve would otherwise
        # leave them to be folded in one go, and the fold after the injected error would never come).
        _paced(lambda: zenoh.open(client.config()), "err", messages, speed=1.0, between=lose_the_log_folder)
        assert wait_for(lambda: _all_taken(service, messages))
        status = service.status()
        n_folded_at_end = status["frames"]["folded"]
    assert len(calls) >= 2 and status["internal_errors"] == {"RuntimeError": 1}
    assert status["log_errors"] > 0  # every message after the folder was lost, counted; each still used:
    assert status["accepted"]["camera/line"] == sum(t == "camera/line" for t, _, _ in messages)
    assert n_folded_at_end > 0  # the live updates went on after the error (and len(calls) >= 2)
    assert service.latest["stats"]["line_detections"] == status["accepted"]["camera/line"]  # the final batch has all


def test_log_rotation_files_stand_alone_and_replay_whole(tmp_path, board_sim):
    from eyesync.service.log import read_log

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohOptions(connect=[endpoint])
    cfg = ServiceConfig(robot="rot", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, rotate_bytes=40_000)
    n_cam = sum(1 for t, _, _ in board_sim.messages if t == "camera/target")
    setup = [m for m in board_sim.messages if m[0] == "setup"]
    with EyesyncService(cfg) as first, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        # The Setup first, and accepted before the rest: Zenoh does not order messages across keys (each
        # may arrive on another of its threads), and a file opened before any Setup cannot start with one.
        publish(s, "rot", setup)
        assert wait_for(lambda: first._accepted["setup"] == 1)
        publish(s, "rot", [m for m in board_sim.messages if m[0] != "setup"])
        assert wait_for(lambda: sum(first._accepted.values()) == len(board_sim.messages) and first._queue.empty())
    live = first.latest
    files = sorted(tmp_path.glob("rot-*.mcap"))
    assert len(files) >= 3
    records = [list(read_log(f)) for f in files]
    assert all(r[0].topic == "setup" for r in records)  # each file starts with the Setup in force
    logged = sum(len(r) for r in records) - (len(files) - 1)  # the Setup is repeated once per extra file
    assert logged == len(board_sim.messages)
    with EyesyncService(ServiceConfig(robot="rot", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path)) as second:
        assert second._replayed == len(board_sim.messages)
        assert wait_for(lambda: second.latest is not None and second.latest["stats"]["target_detections"] == n_cam)
        again = second.latest
    np.testing.assert_allclose(again["T_flange_camera"], live["T_flange_camera"], atol=1e-9)


def test_latency_credits_a_frame_only_with_an_estimate_that_includes_it(tmp_path):
    """The service's ``arrival_to_estimate_s`` against an outside subscriber's timing of the same frames.

    The board views come from a log (replayed at start: no latency); the first batch solve has only them, so
    its anchor folds at most 250 line frames live, and the duty cycle would hold the next solve back for
    minutes: when the first solve with line data comes after that, the frames past the limit are held for a
    batch solve, each credited when the batch answer that includes it is published, and held frames ask for
    that solve early.
    """
    from eyesync.service.log import LogWriter
    from eyesync.simdata.line import LineScenario, simulate_line

    messages = simulate_line(LineScenario(seed=6, line_length=0.5, laps=4, n_board_views=6)).messages
    first_line = next(i for i, m in enumerate(messages) if m[0] == "camera/line")
    n_lines = sum(m[0] == "camera/line" for m in messages)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohOptions(connect=[endpoint])
    with LogWriter(tmp_path / "lat-0000.mcap") as board_log:
        for topic, lt, payload in messages[:first_line]:
            board_log.write(topic, payload, lt)
    cfg = ServiceConfig(robot="lat", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, relinearize_period=0.2,
                        relinearize_duty=0.005, max_batch_interval=600.0)
    seen = []  # (receipt s, line frames, camera messages) of each Estimate, as the subscriber sees it
    counted = []  # (the service's arrival_to_estimate n, line frames its latest Estimate includes) during the run
    put_s = []  # when each line frame was put

    def on_estimate(sample):
        st = json.loads(sample.payload.to_bytes())["stats"]
        seen.append((time.time(), st["line_detections"], st["line_detections"] + st["target_detections"]))

    with zenoh.open(client.config()) as s, EyesyncService(cfg) as service:
        s.declare_subscriber(key("eyesync", "lat", "estimate"), on_estimate)
        assert wait_for(lambda: service.latest is not None, timeout=60)  # the board solve
        time.sleep(0.3)
        pubs = {t: s.declare_publisher(key("eyesync", "lat", t), congestion_control=zenoh.CongestionControl.BLOCK)
                for t in ("joint_states", "camera/line")}
        wall0, lt0 = time.time(), messages[first_line][1]
        for topic, lt, payload in messages[first_line:]:
            d = wall0 + (lt - lt0) * 1e-9 / 3.0 - time.time()  # 3x real time
            if d > 0:
                time.sleep(d)
            if topic == "camera/line":
                put_s.append(time.time())
                if len(put_s) % 10 == 0:
                    n = (service.status()["arrival_to_estimate_s"] or {"n": 0})["n"]
                    counted.append((n, service.latest["stats"]["line_detections"]))  # the board views: not timed
            pubs[topic].put(json.dumps(payload).encode())
        # The robot keeps publishing its joints after the last image (standing still): every frame then has the
        # joint states after it that folding it needs.
        last = next(p for t, _, p in reversed(messages) if t == "joint_states")
        for k in range(1, 101):
            pubs["joint_states"].put(json.dumps(dict(last, seq=last["seq"] + k, stamp=last["stamp"] + 0.01 * k)).encode())
        # Never more messages credited than the published estimate includes (frames held were credited early).
        assert all(n <= included for n, included in counted), counted
        # The held frames come with the batch solve they asked for (else the duty cycle held it ~100 s).
        assert wait_for(lambda: seen and seen[-1][1] == n_lines, timeout=60), seen[-1:]
        status = service.status()
    frames = status["frames"]
    # Whether the fold reached the board-only anchor's limit depends on when the first batch solve with line
    # data answers (on a quiet machine it sometimes comes first); when frames were held, they asked early.
    if frames["waiting_for_batch"] > 0:
        assert frames["early_batch_for_held"] >= 1, frames
    assert frames["held_for_batch"] == 0, frames
    # The subscriber's latency of frame k: the first Estimate that counts k line frames, less its put.
    rx = np.array([r for r, _, _ in seen])
    lines_in = np.maximum.accumulate([n for _, n, _ in seen])
    probe = np.array([rx[np.searchsorted(lines_in, k + 1)] - put_s[k] for k in range(n_lines)])
    ours = status["arrival_to_estimate_s"]
    assert ours["n"] == n_lines  # each frame once (the board views were replayed: not timed)
    # The largest latency (a held frame's, waiting for the batch solve, when any was held) seen alike from both
    # sides (the service's from arrival to publish is the shorter; the subscriber counts frames, not which).
    assert 0.5 * probe.max() <= ours["max"] <= 1.5 * probe.max() + 0.01, (ours, probe.max())
    assert 0.25 * np.median(probe) - 0.005 <= ours["p50"] <= 2.0 * np.median(probe) + 0.005, (ours, np.median(probe))
