"""Duplicates by seq and stamp; a publisher that counts from 0 again (a restarted bridge) is a new source.

One rule (``service.joint_buffer.SeqWindow``) for the live service and the batch ``Estimator``; tested on
the window alone, on the Estimator, and on the service over real Zenoh sessions on loopback, across a
bridge restart and across a service restart (its logs replayed).
"""

import json
import time

import numpy as np
import pytest
import zenoh

from eyesync.service.estimator import Estimator
from eyesync.service.joint_buffer import JointBuffer, SeqWindow, publisher_restarted
from eyesync.service.messages import JointState, MessageError, check_seq
from eyesync.service.server import EyesyncService, ServiceConfig
from eyesync.service.zenoh_io import ZenohOptions
from eyesync.simdata.board import BoardScenario, simulate_board
from test_service import free_port, publish, wait_for


def test_a_seq_reset_with_newer_stamps_is_a_new_window_and_a_true_duplicate_is_not():
    w = SeqWindow(size=100)
    assert [w.check(i, 10.0 + i) for i in range(50)] == [None] * 50
    assert w.check(49, 59.0) == "duplicate"  # the same message twice
    assert w.check(3, 13.0) == "duplicate"
    assert w.check(0, 60.0) is None and w.restarts == 1  # the publisher restarted: counts from 0 again
    assert [w.check(i, 60.0 + i) for i in range(1, 50)] == [None] * 49
    assert w.check(0, 60.0) == "duplicate" and w.check(10, 20.0) == "duplicate"  # both sources' copies found
    assert w.restarts == 1


def test_stale_is_still_refused_within_one_source():
    w = SeqWindow(size=10)
    assert [w.check(i, float(i)) for i in range(30)] == [None] * 30
    assert w.check(5, 2.5) == "stale"  # far below the window, and not newer: a late message, not a restart
    assert len(w._seen) == 10


def test_the_rule():
    assert publisher_restarted(0, 11.0, 100, 10.0)
    assert not publisher_restarted(0, 9.0, 100, 10.0)  # older: a late or repeated message
    assert not publisher_restarted(101, 11.0, 100, 10.0)  # above the max: the same source going on
    assert not publisher_restarted(0, None, 100, 10.0)  # no stamp, no evidence


def test_joint_buffer_keeps_a_restarted_publishers_states():
    buf = JointBuffer()
    q = np.zeros(6)

    def add(stamp, seq):  # as the Estimator adds one
        msg = JointState(stamp=stamp, seq=seq, position=q)
        check_seq("joint_states", msg, buf.seen)
        buf.add(msg)

    for i in range(100):
        add(1.0 + 0.01 * i, i)
    for i in range(100):
        add(3.0 + 0.01 * i, i)
    with pytest.raises(MessageError, match="received twice"):
        add(3.5, 50)
    assert len(buf) == 200
    buf.prune(buf.stamps > 2.0)  # the window is rebuilt from what is kept: still finds duplicates
    with pytest.raises(MessageError, match="received twice"):
        add(3.0, 0)


@pytest.fixture(scope="module")
def board_sim():
    return simulate_board(BoardScenario(n_views=8, seed=21))


def _restarted_bridge(messages):
    """The messages with the second half numbered again from 0 on every topic (a bridge that restarted)."""
    half = len(messages) // 2
    out = list(messages[:half])
    seq = {}
    for topic, t, payload in messages[half:]:
        if "seq" in payload:
            payload = dict(payload, seq=seq.setdefault(topic, 0))
            seq[topic] += 1
        out.append((topic, t, payload))
    return out, half


def _estimator(messages) -> Estimator:
    est = Estimator()
    for topic, _, payload in messages:
        est.add(topic, json.dumps(payload).encode())
    return est


def test_the_estimator_keeps_a_restarted_bridges_data(board_sim):
    renumbered, _ = _restarted_bridge(board_sim.messages)
    est = _estimator(renumbered + renumbered[-10:])  # and ten true duplicates at the end
    assert est.rejections.as_dict()["by_reason"] == {"duplicate": 10}
    ref = _estimator(board_sim.messages)
    assert len(est.targets) == len(ref.targets) and len(est.joints) == len(ref.joints)
    np.testing.assert_allclose(est.solve()["T_flange_camera"], ref.solve()["T_flange_camera"], atol=1e-9)






def _taken(service, n):
    return sum(service._received.values()) == n and service._queue.empty()


def test_the_service_keeps_a_restarted_bridges_data(tmp_path, board_sim):
    renumbered, half = _restarted_bridge(board_sim.messages)
    n_cam = sum(t == "camera/target" for t, _, _ in renumbered)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(robot="rb", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.1)
    client = ZenohOptions(connect=[endpoint])
    with EyesyncService(cfg) as service:
        with zenoh.open(client.config()) as s:  # the bridge, then the bridge again
            time.sleep(0.3)
            publish(s, "rb", renumbered[:half])
            assert wait_for(lambda: _taken(service, half))
        with zenoh.open(client.config()) as s:
            time.sleep(0.3)
            publish(s, "rb", renumbered[half:] + renumbered[-5:])  # and five true duplicates
            assert wait_for(lambda: _taken(service, len(renumbered) + 5))
            assert wait_for(lambda: service.latest is not None
                             and service.latest["stats"]["target_detections"] == n_cam)
        status = service.status()
    assert status["rejected"]["by_reason"] == {"duplicate": 5}
    assert status["publisher_restarts"]["joint_states"] == 1 and status["publisher_restarts"]["camera/target"] == 1
    ref = _estimator(board_sim.messages).solve()
    np.testing.assert_allclose(service.latest["T_flange_camera"], ref["T_flange_camera"], atol=1e-8)


def test_a_restarted_bridge_after_a_service_restart_is_kept_too(tmp_path, board_sim):
    renumbered, half = _restarted_bridge(board_sim.messages)
    n_cam = sum(t == "camera/target" for t, _, _ in renumbered)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = ZenohOptions(connect=[endpoint])

    def cfg():
        return ServiceConfig(robot="rs", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.1)

    with EyesyncService(cfg()) as first, zenoh.open(client.config()) as s:
        time.sleep(0.3)
        publish(s, "rs", renumbered[:half])
        assert wait_for(lambda: _taken(first, half))
    with EyesyncService(cfg()) as second, zenoh.open(client.config()) as s:
        assert second._replayed == half  # the seq windows hold the old bridge's numbers now
        time.sleep(0.3)
        publish(s, "rs", renumbered[half:])
        assert wait_for(lambda: _taken(second, len(renumbered)))  # the replayed ones count as received
        assert wait_for(lambda: second.latest is not None and second.latest["stats"]["target_detections"] == n_cam)
        status = second.status()
    assert status["rejected"]["total"] == 0
    # The logs of both runs, solved in batch, keep everything too: the same rule reads them.
    from eyesync.service.log import read_log
    from eyesync.service.log_process import log_files

    est = Estimator()
    for path in log_files(tmp_path, "rs"):
        for rec in read_log(path):
            est.add(rec.topic, rec.data)
    assert len(est.targets) == n_cam and len(est.joints) == sum(t == "joint_states" for t, _, _ in renumbered)
    assert est.rejections.total == 0
