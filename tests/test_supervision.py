"""The service's child processes watched: a dead one restarted, what it lost counted, memory bounded in bytes.

Real child processes (killed with SIGKILL, stopped with SIGSTOP), real Zenoh sessions on loopback, real
MCAP files; a full disk and a read-only folder are real tmpfs mounts (root only, else skipped).
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from eyesync.clients.query import fetch
from eyesync.service.estimator import Estimator
from eyesync.service.log import read_log
from eyesync.service.log_process import log_files
from eyesync.service.relinearizer import _bound_joints
from eyesync.service.server import EyesyncService, ServiceConfig
from eyesync.service.zenoh_io import ZenohOptions, key
from eyesync.simdata.board import BoardScenario, simulate_board
from test_service import free_port, publish, wait_for


@pytest.fixture(scope="module")
def board_sim():
    return simulate_board(BoardScenario(n_views=8, seed=21))


def _service(robot, log_dir, **kw):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # The log also carries Estimates (every 0.5 s by default), whose losses log_errors counts too; the exact-count
    # tests compare with the input messages, so no Estimate is logged here.
    kw.setdefault("log_estimate_period", None)
    cfg = ServiceConfig(robot=robot, zenoh=ZenohOptions(listen=[endpoint]), log_dir=log_dir, min_period=0.1, **kw)
    return cfg, ZenohOptions(connect=[endpoint])


def _wire(messages) -> set:
    return {(t, json.dumps(p).encode()) for t, _, p in messages}


def _logged(log_dir: Path, robot: str) -> list[list]:
    return [list(read_log(p)) for p in log_files(log_dir, robot)]


def _taken(service, n) -> bool:
    return sum(service._received.values()) == n and service._queue.empty()


def _log_settled(service) -> bool:
    return service._logp.pending_bytes == 0


# -- the log process ---------------------------------------------------------------------------------


def test_a_killed_log_process_is_restarted_on_a_new_file_and_nothing_is_lost(tmp_path, board_sim):
    msgs = board_sim.messages
    third = len(msgs) // 3
    cfg, client = _service("lk", tmp_path)
    with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        publish(s, "lk", msgs[:1])
        assert wait_for(lambda: service.setup is not None)  # first (joint states come by another path)
        publish(s, "lk", msgs[1:third])
        assert wait_for(lambda: _taken(service, third) and _log_settled(service))  # a first file, flushed
        publish(s, "lk", msgs[third:2 * third])
        dead = service.status()["log_pid"]
        os.kill(dead, signal.SIGKILL)  # with records sent and not yet written
        publish(s, "lk", msgs[2 * third:])  # sent while it is dead and being replaced
        assert wait_for(lambda: service.status()["log_restarts"] == 1)
        assert wait_for(lambda: _taken(service, len(msgs)) and _log_settled(service))
        status = service.status()
        publish(s, "lk", msgs[-30:])  # duplicates, refused
        assert wait_for(lambda: _taken(service, len(msgs) + 30))
        os.kill(status["log_pid"], signal.SIGKILL)  # and once more, as the service stops
    assert status["log_pid"] != dead and status["log_errors"] == 0
    assert "log process died" in status["log_last_error"]
    assert not Path(f"/proc/{dead}").exists()  # reaped: no zombie
    # The second death, as the service stops, is noticed or not depending on the race with the stop; either
    # way nothing may be lost (the files below hold every accepted message).
    assert service._logp.restarts in (1, 2) and service._logp.errors == 0
    files = _logged(tmp_path, "lk")
    # A file per log process that had something to write: the first, its replacement, and one more when the
    # death at stop was noticed and records were left for it.
    assert 2 <= len(files) <= 1 + service._logp.restarts and all(f[0].topic == "setup" for f in files)  # each alone
    assert {(r.topic, r.data) for f in files for r in f} == _wire(msgs)  # every accepted message, in a file


def test_a_log_process_that_keeps_dying_is_given_up_and_its_records_counted(tmp_path):
    from eyesync.service.log_process import LogProcess

    logp = LogProcess(tmp_path, "ld", rotate_bytes=10**6, rotate_seconds=600.0, flush_period=0.05)
    try:
        for _ in range(6):  # killed each time before it writes anything
            pid = logp.pid
            os.kill(pid, signal.SIGKILL)
            assert wait_for(lambda: logp.poll() is not None and (logp.pid != pid or logp.gave_up))
        assert logp.gave_up and logp.restarts == 5 and "giving up" in logp.last_error
        logp.write([("joint_states", b'{"stamp": 1.0, "seq": 0, "position": [0]}', 1)])
        assert logp.errors == 1  # nothing is written any more, and each record says so
    finally:
        logp.close(timeout=2.0)


def _mount(args: list[str], target: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", *args, target], capture_output=True, text=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs (a disk that fills up), unmounted afterwards."""
    d = tmp_path / "disk"
    d.mkdir()
    _mount(["-t", "tmpfs", "-o", "size=1m", "tmpfs"], d)
    yield d
    subprocess.run(["umount", "-l", d], check=False)


def _fill(folder: Path) -> Path:
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError:  # ENOSPC: the disk is full
            pass
    return filler


def _check_exact(log_dir, robot, msgs, status, recovered):
    logged = {(r.topic, r.data) for f in _logged(log_dir, robot) for r in f}
    accepted = _wire(msgs)
    assert status["log_errors"] > 0
    assert len(accepted - logged) == status["log_errors"]  # counted exactly: each record not in a file, once
    assert _wire(recovered) <= logged  # written again once the folder could be written


def test_a_full_disk_is_counted_exactly_and_recovered_from(small_disk, board_sim):
    msgs = board_sim.messages
    a, b = len(msgs) // 3, 2 * len(msgs) // 3
    cfg, client = _service("fd", small_disk, flush_period=0.05)
    with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        publish(s, "fd", msgs[:a])
        # The first Estimate logged before the disk fills (the later ones are held back until the stop).
        assert wait_for(lambda: _taken(service, a) and service.latest is not None and _log_settled(service))
        filler = _fill(small_disk)
        publish(s, "fd", msgs[a:b])
        assert wait_for(lambda: _taken(service, b) and _log_settled(service))
        assert service.status()["log_errors"] > 0
        filler.unlink()  # space again
        time.sleep(5.5)  # past the longest wait before a new file is tried
        publish(s, "fd", msgs[b:])
        assert wait_for(lambda: _taken(service, len(msgs)) and _log_settled(service))
        status = service.status()
    assert status["log_restarts"] == 0 and "No space left" in status["log_last_error"]
    _check_exact(small_disk, "fd", msgs, status, msgs[b:])


def test_a_read_only_folder_is_counted_exactly_and_recovered_from(tmp_path, board_sim):
    msgs = board_sim.messages
    a, b = len(msgs) // 3, 2 * len(msgs) // 3
    log_dir = tmp_path / "logs"
    cfg, client = _service("ro", log_dir, flush_period=0.05, rotate_seconds=0.3)
    with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        publish(s, "ro", msgs[:a])
        assert wait_for(lambda: _taken(service, a) and service.latest is not None and _log_settled(service))
        _mount(["-t", "tmpfs", "-o", "ro,size=64k", "tmpfs"], log_dir)  # new files there: EROFS
        try:
            time.sleep(0.4)  # the file in use is due to rotate: the next one cannot be created
            publish(s, "ro", msgs[a:b])
            assert wait_for(lambda: _taken(service, b) and _log_settled(service))
            assert service.status()["log_errors"] > 0
        finally:
            subprocess.run(["umount", "-l", log_dir], check=True)
        time.sleep(5.5)
        publish(s, "ro", msgs[b:], pace_s=0.0005)
        assert wait_for(lambda: _taken(service, len(msgs)) and _log_settled(service))
        status = service.status()
    assert "read-only" in status["log_last_error"].lower()
    _check_exact(log_dir, "ro", msgs, status, msgs[b:])


def test_a_stuck_log_process_costs_counted_records_not_memory(tmp_path, board_sim):
    msgs = board_sim.messages
    cfg, client = _service("sl", tmp_path, log_pending_bytes=16 * 1024)
    with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        stuck = service.status()["log_pid"]
        os.kill(stuck, signal.SIGSTOP)
        try:
            # A few first, sent to the stopped child (under load the worker's first hand-over could hold them
            # all: one blob over the bound, counted lost whole, and nothing left pending), then the rest.
            publish(s, "sl", msgs[:3])
            assert wait_for(lambda: service.status()["pending_bytes"]["log"] > 0)
            publish(s, "sl", msgs[3:])
            assert wait_for(lambda: _taken(service, len(msgs)))
            time.sleep(0.2)
            assert 0 < service.status()["pending_bytes"]["log"] <= 16 * 1024
        finally:
            os.kill(stuck, signal.SIGCONT)
        assert wait_for(lambda: _log_settled(service))
        status = service.status()
    assert status["accepted"] == {t: sum(m[0] == t for m in msgs) for t in status["accepted"]}  # all used
    logged = {(r.topic, r.data) for f in _logged(tmp_path, "sl") for r in f}
    assert status["log_errors"] > 0 and len(_wire(msgs) - logged) == status["log_errors"]


# -- the batch solver process ------------------------------------------------------------------------


def _serve(robot, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "eyesync.clients.cli", "serve", "--robot", robot, "--listen", endpoint,
                             "--log-dir", str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert "eyesync serving" in proc.stdout.readline()
    return proc, ZenohOptions(connect=[endpoint])


def test_a_killed_batch_solver_is_restarted_with_everything_and_gives_the_final_estimate(tmp_path, board_sim):
    msgs = board_sim.messages
    n_cam = sum(t == "camera/target" for t, _, _ in msgs)
    half = next(i for i, m in enumerate(msgs) if m[0] == "camera/target" and i > len(msgs) // 2)
    proc, client = _serve("bk", tmp_path)
    estimates = []  # (arrival, estimate)
    try:
        with zenoh.open(client.config()) as s:
            s.declare_subscriber(key("eyesync", "bk", "estimate"),
                                 lambda smp: estimates.append((time.monotonic(), json.loads(smp.payload.to_bytes()))))
            time.sleep(0.3)
            status = lambda: fetch("bk", "eyesync", client, "status", session=s)  # noqa: E731
            publish(s, "bk", msgs[:half])
            assert wait_for(lambda: estimates and estimates[-1][1]["stats"]["target_detections"] > 0)
            first = status()["batch_solver_pid"]
            os.kill(first, signal.SIGKILL)
            assert wait_for(lambda: status()["batch_restarts"] == 1)
            st = status()
            assert st["batch_solver_pid"] not in (first, None) and not Path(f"/proc/{first}").exists()
            publish(s, "bk", msgs[half:-20])
            # The new process solves with what the dead one had: all the views, none twice.
            assert wait_for(lambda: estimates[-1][1]["stats"]["target_detections"] == n_cam)
            publish(s, "bk", msgs[-20:])  # joint states no solve has: the final one must take them
            assert wait_for(lambda: sum(status()["received"].values()) == len(msgs))
            os.kill(status()["batch_solver_pid"], signal.SIGKILL)  # and at once stop the service
            t_stop = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=120)
            time.sleep(0.3)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    final = [e for t, e in estimates if t > t_stop]
    assert final, "no final estimate after SIGTERM"
    ref = Estimator()
    for topic, _, payload in msgs:
        ref.add(topic, json.dumps(payload).encode())
    expected = ref.solve()
    assert final[-1]["stats"]["joint_states"] == expected["stats"]["joint_states"]
    np.testing.assert_allclose(final[-1]["T_flange_camera"], expected["T_flange_camera"], atol=1e-8)


def test_a_batch_solver_is_rebuilt_from_the_logs_when_the_kept_batches_do_not_reach_back(tmp_path, board_sim):
    msgs = board_sim.messages
    n_cam = sum(t == "camera/target" for t, _, _ in msgs)
    half = len(msgs) // 2
    for log_dir in (tmp_path / "logs", None):
        cfg, client = _service("bl", log_dir, batch_replay_bytes=1)  # keeps only the last batch of messages
        with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
            time.sleep(0.3)
            publish(s, "bl", msgs[:half])
            assert wait_for(lambda: _taken(service, half) and (log_dir is None or _log_settled(service)))
            time.sleep(0.1)  # handed over to both children
            os.kill(service.status()["batch_solver_pid"], signal.SIGKILL)
            assert wait_for(lambda: service.status()["batch_restarts"] == 1)
            if log_dir is not None:
                publish(s, "bl", msgs[half:])
                assert wait_for(lambda: service.latest is not None and _taken(service, len(msgs))
                                and service.latest["stats"]["target_detections"] == n_cam)
            lost = service.lost
        if log_dir is not None:  # everything again, from the log files and the last batch
            assert lost == []
            ref = Estimator()
            for topic, _, payload in msgs:
                ref.add(topic, json.dumps(payload).encode())
            np.testing.assert_allclose(service.latest["T_flange_camera"], ref.solve()["T_flange_camera"], atol=1e-8)
        else:  # nothing to rebuild from: said, and serve would exit 4
            assert len(lost) == 1 and "no log" in lost[0]


def test_a_batch_solver_that_keeps_dying_is_given_up_and_serve_exits_4(tmp_path, board_sim):
    proc, client = _serve("bd", tmp_path)
    try:
        with zenoh.open(client.config()) as s:
            time.sleep(0.3)
            publish(s, "bd", board_sim.messages[:200])
            status = lambda: fetch("bd", "eyesync", client, "status", session=s)  # noqa: E731
            for _ in range(6):  # killed each time before it can answer
                pid = status()["batch_solver_pid"]
                os.kill(pid, signal.SIGKILL)
                assert wait_for(lambda: status()["batch_solver_pid"] != pid or status()["children_lost"])
            assert wait_for(lambda: status()["children_lost"])
            assert "batch solver" in status()["last_error"]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 4
    assert "batch solver process died" in err and "Traceback" not in err


def test_a_stuck_batch_solver_makes_the_service_refuse_input_as_overloaded(tmp_path, board_sim):
    msgs = board_sim.messages
    cfg, client = _service("sb", tmp_path, handover_bytes=16 * 1024)
    with EyesyncService(cfg) as service, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        stuck = service.status()["batch_solver_pid"]
        os.kill(stuck, signal.SIGSTOP)
        try:
            publish(s, "sb", msgs)
            assert wait_for(lambda: _taken(service, len(msgs)))
            status = service.status()
        finally:
            os.kill(stuck, signal.SIGCONT)
    overloaded = status["rejected"]["by_reason"].get("overloaded", 0)
    assert overloaded > 0 and sum(status["accepted"].values()) + overloaded == len(msgs)
    # What was accepted is what the log holds: refused messages are neither used nor logged.
    assert sum(len(f) for f in _logged(tmp_path, "sb")) == sum(status["accepted"].values())


def test_joint_states_without_line_frames_are_bounded_to_those_near_camera_stamps(board_sim):
    est = Estimator()
    for topic, _, payload in board_sim.messages:
        est.add(topic, json.dumps(payload).encode())
    q = board_sim.messages[-1][2]["position"]
    for i in range(7500):  # then 30 s of the arm standing still, no camera
        est.add("joint_states", json.dumps({"stamp": 200.0 + i * 0.004, "seq": 10_000 + i, "position": q}).encode())
    before = {d.stamp: est.joints.interpolate(d.stamp, est.config.max_joint_gap) for d in est.targets}
    solved = est.solve()
    n = len(est.joints)
    _bound_joints(est, max_joints=n // 4)
    pruned = est.solve()
    np.testing.assert_allclose(pruned["T_flange_camera"], solved["T_flange_camera"], atol=1e-12)
    # The Estimate's counts are of what was received, not of what is still held.
    assert pruned["stats"]["joint_states"] == solved["stats"]["joint_states"] == n
    assert pruned["stats"]["joint_state_gaps"] == solved["stats"]["joint_state_gaps"]
    assert len(est.joints) < n // 2
    t, margin = est.joints.stamps, est.config.static_window + 2 * est.config.line.dt_prior_sigma + 0.1
    cams = np.array([d.stamp for d in est.targets])
    far = np.min(np.abs(t[:, None] - cams[None, :]), axis=1) > margin
    assert np.all(t[far] >= t[-1] - 10.0 - margin)  # only the newest seconds are kept away from the views
    for d in est.targets:  # what the views use is unchanged
        got = est.joints.interpolate(d.stamp, est.config.max_joint_gap)
        np.testing.assert_array_equal(got[0], before[d.stamp][0])


# -- memory in bytes ---------------------------------------------------------------------------------


def _vm_hwm_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


_BIG_PUBLISHER = """
import json, sys, time
import numpy as np, zenoh
from eyesync.service.zenoh_io import ZenohOptions, key
rng = np.random.default_rng(3)
n = 95_000  # under the contract's 100k points, and the payload under its 8 MB: parsed in full (0.3 s)
points = np.round(rng.uniform(-1, 1, (n, 3)), 10).tolist()
points[-1] = [0.0, 0.0]  # wrong, and found only at the end
body = json.dumps({"corners": np.round(rng.uniform(0, 2000, (n, 2)), 10).tolist(), "object_points": points})
body = body.encode()[1:]
assert 7e6 < len(body) < 8e6
with zenoh.open(ZenohOptions(connect=[sys.argv[1]]).config()) as s:
    time.sleep(0.5)
    pub = s.declare_publisher(key("eyesync", "mb", "camera/target"), congestion_control=zenoh.CongestionControl.BLOCK)
    for i in range(60):
        pub.put(b'{"stamp": %d.0, "seq": %d, ' % (100 + i, i) + body)
    time.sleep(0.5)
"""


def test_big_slow_messages_are_refused_as_overloaded_within_the_queue_bytes(tmp_path):
    """60 camera messages of 7.6 MB, each parsed (0.3 s) before it is found wrong: the queue holds at most
    ``queue_bytes`` of them; the others are refused at once as overloaded (before: all 456 MB waited)."""
    cfg, client = _service("mb", tmp_path, queue_bytes=32 * 2**20)
    with EyesyncService(cfg) as service:
        base = _vm_hwm_mb(os.getpid())
        pub = subprocess.Popen([sys.executable, "-c", _BIG_PUBLISHER, client.connect[0]])
        peak = 0
        t_end = time.monotonic() + 120
        while service.rejections.total < 60 and time.monotonic() < t_end:
            peak = max(peak, service._queued_bytes)
            time.sleep(0.005)
        assert pub.wait(timeout=60) == 0
        status = service.status()
        grown = _vm_hwm_mb(os.getpid()) - base
    by_reason = status["rejected"]["by_reason"]
    assert by_reason.get("overloaded", 0) > 0 and by_reason["overloaded"] + by_reason["wrong_length"] == 60
    assert 0 < peak <= 32 * 2**20 and status["queue_bytes"] == 0
    print(f"peak queue {peak / 1e6:.0f} MB, process grew {grown:.0f} MB")
