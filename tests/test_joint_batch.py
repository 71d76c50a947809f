"""Joint states checked many at a time (the live service's fast path) agree with one at a time."""

import dataclasses
import json

import numpy as np
import pytest

from eyesync.service.joint_buffer import JointWindow, SeqWindow
from eyesync.service.messages import MessageError, joint_states_fast, parse
from eyesync.service.plausibility import STAMP_WINDOW, RobotClock


def _payload(stamp=1.0, seq=0, q=(0.1, -0.2, 0.3, 0.4, 0.5, 0.6), **extra):
    return json.dumps({"stamp": stamp, "seq": seq, "position": list(q), **extra}).encode()


def test_plainly_valid_joint_states_parse_as_one_at_a_time():
    payloads = [_payload(1.0 + 0.001 * i, i, np.linspace(-1, 1, 6) * i / 10) for i in range(50)]
    payloads.append(b'{"seq": 50, "position": [0, 1, 2, 3, 4, 5], "stamp": 1}')  # integers are numbers too
    stamps, seqs, positions = joint_states_fast(payloads)
    for i, p in enumerate(payloads):
        one = parse("joint_states", p)
        assert (stamps[i], seqs[i]) == (one.stamp, one.seq)
        np.testing.assert_array_equal(positions[i], one.position)


@pytest.mark.parametrize("bad", [
    b'{"stamp": 1.0, "seq": 1, "position": [true, 0.2]}',  # booleans are not angles
    _payload(name=["a", "b", "c", "d", "e", "f"]),  # named: matched to the robot one at a time
    _payload(seq=1.0), _payload(seq=-1), _payload(seq=2**64), _payload(stamp="1.0"), _payload(seq=None),
    _payload(stamp=None), _payload(q=("0.1", 0.2)), _payload(extra=1),  # types, ranges, other fields
    _payload(stamp=1e11), _payload(q=()), _payload(q=(0.1, None)), _payload(q=(0.1, "x")),
    _payload(q=((0.1, 0.2),)), b'{"stamp": 1.0, "seq": 1}', b'[1.0, 2.0]', b'{"stamp": 1.0}, {"seq": 2}',
    b'{"stamp": 1.0, "seq": 1, "position": [0.1, 0.2', b'\xff',
    b'{"stamp": 1.0, "seq": 1, "position": [1e999, 0.2]}',  # inf
    b'{"stamp": 1.0, "seq": 1, "position": [1' + b"0" * 400 + b', 0.2]}',  # an integer beyond any float
    b'{"stamp": 1e999, "seq": 1, "position": [0.1, 0.2]}', b'{"stamp": [1.0], "seq": 1, "position": [0.1]}',
])
def test_anything_not_plainly_valid_leaves_the_batch_to_one_at_a_time(bad):
    good = [_payload(1.0, 0), _payload(1.001, 1, (0.1, 0.2))]  # a second length: ragged with the first
    assert joint_states_fast([_payload(1.0, 0), bad]) is None
    assert joint_states_fast(good) is None


def _one_at_a_time_clock(clock, stamps, positions):
    ok = []
    for t, q in zip(stamps, positions):
        msg = parse("joint_states", _payload(float(t), len(ok), q))
        try:
            clock.check(msg, None)
        except MessageError:
            ok.append(False)
            continue
        clock.accepted(msg)
        ok.append(True)
    return ok


@pytest.mark.parametrize("case", ["plain", "jump", "limit", "reset"])
def test_the_clock_and_limits_batch_says_yes_only_when_each_would_pass(case):
    rng = np.random.default_rng(1)
    stamps = 100.0 + 0.001 * np.arange(40)
    positions = rng.uniform(-3, 3, (40, 6))
    if case == "jump":
        stamps[20:] += 2 * STAMP_WINDOW
    if case == "limit":
        positions[7, 2] = 20.0
    clock, reference = RobotClock(), RobotClock()
    if case == "reset":  # a refused state just before (the reset rule): each then goes one at a time
        stamps += 2 * STAMP_WINDOW
        for c in (clock, reference):
            c.accepted(parse("joint_states", _payload(0.0, 0)))
            with pytest.raises(MessageError):
                c.check(parse("joint_states", _payload(100.0 + 2 * STAMP_WINDOW, 1)), None)
    each = _one_at_a_time_clock(reference, stamps, positions)
    together = clock.check_joint_batch(stamps.tolist(), positions, None)
    assert together == all(each) or case == "reset"
    assert together == (case == "plain")  # "reset": all would pass, but the batch leaves the rule to each
    if together:
        clock.accepted_batch(stamps.tolist())
        assert clock.stamp == reference.stamp


@pytest.mark.parametrize("bad_joint", [None, 0, 5])
def test_the_setups_joint_limits_batch_refuses_what_one_at_a_time_refuses(bad_joint):
    from eyesync.simdata.board import BoardScenario, simulate_board

    raw = simulate_board(BoardScenario(n_views=3, seed=1)).setup
    raw["robot"]["joint_limits"] = [[-1.0 - 0.1 * j, 1.0 + 0.1 * j] for j in range(6)]
    setup = parse("setup", json.dumps(raw).encode())
    positions = np.random.default_rng(4).uniform(-0.9, 0.9, (30, 6))
    positions[3] = [-1.0 - 0.1 * j for j in range(6)]  # on the limits: allowed
    if bad_joint is not None:
        positions[17, bad_joint] = 1.0 + 0.1 * bad_joint + 1e-9
    stamps = (50.0 + 0.001 * np.arange(30)).tolist()
    each = []
    for i, (t, q) in enumerate(zip(stamps, positions)):
        msg = parse("joint_states", _payload(t, i, q))
        try:
            RobotClock().check(msg, setup)
            each.append(True)
        except MessageError:
            each.append(False)
    assert RobotClock().check_joint_batch(stamps, positions, setup) == all(each) == (bad_joint is None)
    assert not RobotClock().check_joint_batch(stamps, positions[:, :5], setup)  # five angles: not this robot


def test_the_seq_batch_remembers_what_one_at_a_time_would_and_refuses_anything_else():
    window, reference = SeqWindow(size=100), SeqWindow(size=100)
    seqs, stamps = np.arange(150), 1.0 + 0.001 * np.arange(150)
    seqs, stamps = seqs.tolist(), stamps.tolist()
    assert window.check_batch(seqs[:60], stamps[:60]) and window.check_batch(seqs[60:], stamps[60:])
    assert all(reference.check(int(n), float(t)) is None for n, t in zip(seqs, stamps))
    assert window._seen == reference._seen and window._max == reference._max  # noqa: SLF001
    assert not window.check_batch([150, 149], [2.0, 2.1])  # not rising
    assert not window.check_batch([150, 150], [2.0, 2.1])  # not strictly
    assert not window.check_batch([120, 151], [1.12, 2.0])  # a duplicate among them
    assert window.check(150, 2.0) is None  # nothing was remembered by the refused batches


def test_a_batch_enters_the_live_window_as_states_one_at_a_time_would():
    rng = np.random.default_rng(2)
    stamps, positions = np.sort(rng.uniform(0, 1, 30)), rng.normal(size=(30, 6))
    stamps[[5, 6]] = stamps[[6, 5]]  # one late state
    a, b = JointWindow(capacity=40), JointWindow(capacity=40)
    a.add_batch(stamps[:20].tolist(), positions[:20])
    a.add_batch(stamps[20:].tolist(), positions[20:])  # past the capacity: the window halves as one at a time does
    for t, q in zip(stamps, positions):
        b.add(t, q)
    for x, y in zip(a.around(0.0, 1.0, margin=0), b.around(0.0, 1.0, margin=0)):
        np.testing.assert_array_equal(x, y)
    assert a.last_stamp == b.last_stamp and a.dropped_old == b.dropped_old


def test_an_estimator_fed_in_bulk_holds_what_one_fed_one_at_a_time_holds():
    from eyesync.service.estimator import Estimator
    from eyesync.simdata.line import LineScenario, simulate_line

    sim = simulate_line(LineScenario(seed=3, n_board_views=3, line_following=False))
    messages = [(t, json.dumps(p).encode()) for t, _, p in sim.messages]
    joints = [i for i, (t, _) in enumerate(messages) if t == "joint_states"]
    for k, bad in zip(joints[50::400], (b'{"stamp": 1.0}', b"nonsense", None, b'{"seq": 1}')):
        messages[k] = ("joint_states", bad if bad is not None else messages[k - 1][1])  # None: a duplicate
    bulk, single = Estimator(), Estimator()
    seen = []
    bulk.add_all(messages, lambda i, topic, ok: seen.append((i, topic, ok)))
    for topic, payload in messages:
        single.add(topic, payload)
    np.testing.assert_array_equal(bulk.joints.stamps, single.joints.stamps)
    np.testing.assert_array_equal(bulk.joints.positions, single.joints.positions)
    assert bulk.rejections.as_dict() == single.rejections.as_dict() and single.rejections.as_dict()["total"] == 4
    assert len(bulk.lines) == len(single.lines) > 0 and len(bulk.targets) == len(single.targets) == 3
    assert [i for i, t, _ in seen] == [i for i, (t, _) in enumerate(messages) if t != "joint_states"]


@pytest.mark.parametrize("channel", [None, 16])
def test_the_live_service_takes_joint_states_in_bulk_and_refuses_the_bad_ones_among_them(tmp_path, channel):
    """A real service on loopback: a burst of joint states (batches of them) with bad ones mixed in, some
    before the Setup: every message counted, the bad ones refused by reason, the good ones all logged.
    With a joint channel of 16 (bounded memory: ``joint_channel_size``) the burst fills it at once: Zenoh
    then holds the publisher back (congestion control BLOCK) and still nothing is lost."""
    import time

    import zenoh

    from eyesync.service.log import read_log
    from eyesync.service.server import EyesyncService, ServiceConfig
    from eyesync.service.zenoh_io import ZenohOptions, free_port, key
    from eyesync.simdata.board import BoardScenario, simulate_board

    sim = simulate_board(BoardScenario(n_views=3, seed=1))
    setup = json.dumps(sim.setup).encode()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    good = [_payload(100.0 + 0.001 * i, i) for i in range(3000)]
    bad = {500: good[499], 1200: b'{"stamp": 1.0}', 1800: _payload(101.8, 1800, q=(0.1, 0.2)),
           2500: _payload(102.5, 2500, q=(0.1, 20.0, 0.0, 0.0, 0.0, 0.0)), 40: _payload(100.04, 41, q=(0.1,))}
    stream = [bad.get(i, p) for i, p in enumerate(good)]
    cfg = ServiceConfig(robot="jb", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path)
    if channel is not None:
        cfg = dataclasses.replace(cfg, joint_channel_size=channel)
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        time.sleep(0.3)
        pub = s.declare_publisher(key("eyesync", "jb", "joint_states"), congestion_control=zenoh.CongestionControl.BLOCK)
        for p in stream[:100]:  # before the Setup
            pub.put(p)
        time.sleep(0.3)
        s.put(key("eyesync", "jb", "setup"), setup)
        time.sleep(0.3)
        for p in stream[100:]:
            pub.put(p)
        deadline = time.monotonic() + 60
        while service.status()["received"]["joint_states"] < len(stream) and time.monotonic() < deadline:
            time.sleep(0.1)
        status = service.status()
    assert status["received"]["joint_states"] == len(stream)
    assert status["rejected"]["total"] == len(bad)
    assert set(status["rejected"]["by_reason"]) == {"duplicate", "missing_field", "wrong_length", "joint_limit"}
    logged = [r for p in sorted(tmp_path.glob("jb-*.mcap")) for r in read_log(p) if r.topic == "joint_states"]
    assert len(logged) == status["accepted"]["joint_states"] == len(stream) - len(bad)


def test_line_detections_in_bulk_are_those_taken_one_at_a_time():
    """A log's line detections checked 64 at a time (``Estimator.add_all`` without a per-message callback):
    the same detections, the same refusals by reason, bad ones anywhere among them."""
    from eyesync.service.estimator import Estimator
    from eyesync.simdata.line import LineScenario, simulate_line

    sim = simulate_line(LineScenario(seed=3, n_board_views=3, line_following=False))
    messages = [(t, json.dumps(p).encode()) for t, _, p in sim.messages]
    lines = [i for i, (t, _) in enumerate(messages) if t == "camera/line"]
    good = json.loads(messages[lines[0]][1])
    bad = [b'{"stamp": 1.0, "seq": 999999, "points": [[1, 2]]}',  # too few points
           json.dumps({**good, "seq": 999998, "points": [[1e9, 2.0]] * 3}).encode(),  # outside the image
           json.dumps({**good, "seq": 999997, "points": [[True, 2.0]] * 3}).encode(),  # a boolean
           json.dumps({**good, "seq": 999996, "stamp": good["stamp"] + 1e6}).encode(),  # beyond the stamp window
           json.dumps({**good, "seq": 999995, "points": [[1.0, 2.0, 3.0]] * 3}).encode(),  # not [u, v]
           json.dumps({**good, "seq": 999994, "points": [[1.0, None]] * 3}).encode(),  # a null
           json.dumps({**good, "seq": "7"}).encode(),  # a string
           None]  # a duplicate of the one before
    for k, b in zip(lines[5::7], bad):
        messages[k] = ("camera/line", b if b is not None else messages[k - 1][1] if messages[k - 1][0] == "camera/line"
                       else messages[lines[0]][1])
    bulk, single = Estimator(), Estimator()
    bulk.add_all(messages)
    for topic, payload in messages:
        single.add(topic, payload)
    assert len(bulk.lines) == len(single.lines) > 100
    for a, b in zip(sorted(bulk.lines, key=lambda d: d.seq), sorted(single.lines, key=lambda d: d.seq)):
        assert (a.stamp, a.seq) == (b.stamp, b.seq)
        np.testing.assert_array_equal(a.points, b.points)
        assert a.points.dtype == b.points.dtype and not a.points.flags.writeable
    assert bulk.rejections.as_dict() == single.rejections.as_dict()
    assert single.rejections.as_dict()["total"] == len(bad)
    # The bulk path itself took the clean runs (not one at a time throughout).
    from eyesync.service.plausibility import accept_line_batch

    clean = [messages[i][1] for i in lines[:5]]
    assert accept_line_batch(clean, single.setup, single._clock, SeqWindow(None)) is not None  # noqa: SLF001


def test_a_joint_state_unlike_the_robot_taken_before_the_setup_is_refused_when_it_comes(tmp_path):
    """Joint states and the Setup travel apart (a channel, a callback): a 1-angle state taken first had made
    every later 6-angle one fail in the live window. At the Setup it is refused (wrong_length), the rest go in."""
    import time

    import zenoh

    from eyesync.service.server import EyesyncService, ServiceConfig
    from eyesync.service.zenoh_io import ZenohOptions, free_port, key
    from eyesync.simdata.board import BoardScenario, simulate_board

    sim = simulate_board(BoardScenario(n_views=3, seed=1))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(robot="jw", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path)
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        time.sleep(0.3)
        pub = s.declare_publisher(key("eyesync", "jw", "joint_states"), congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(_payload(100.0, 0, q=(0.1,)))
        deadline = time.monotonic() + 10
        while service.status()["accepted"]["joint_states"] < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        s.put(key("eyesync", "jw", "setup"), json.dumps(sim.setup).encode())
        while service.setup is None and time.monotonic() < deadline:
            time.sleep(0.05)
        for i in range(1, 201):
            pub.put(_payload(100.0 + 0.001 * i, i))
        while service.status()["received"]["joint_states"] < 201 and time.monotonic() < deadline + 20:
            time.sleep(0.05)
        status = service.status()
    assert status["internal_errors"] == {}
    assert status["rejected"]["by_reason"] == {"wrong_length": 1}
    assert status["accepted"]["joint_states"] == 200


def test_joint_states_before_the_setup_are_judged_when_it_comes_not_by_the_first_of_them(tmp_path):
    """A hostile 1-angle joint state first, then good 6-angle ones, all before the Setup: the first had set
    the length every later one must have, so the good ones were refused (lost) until the Setup. Now all are
    held unjudged (logged, with the batch solver) and judged at the Setup as the batch solver's Estimator
    judges them: the hostile one refused (wrong_length), the good ones in the live window, a duplicate
    refused."""
    import time

    import zenoh

    from eyesync.service.log import read_log
    from eyesync.service.server import EyesyncService, ServiceConfig
    from eyesync.service.zenoh_io import ZenohOptions, free_port, key
    from eyesync.simdata.board import BoardScenario, simulate_board

    sim = simulate_board(BoardScenario(n_views=3, seed=1))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(robot="jh", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path)
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        time.sleep(0.3)
        pub = s.declare_publisher(key("eyesync", "jh", "joint_states"), congestion_control=zenoh.CongestionControl.BLOCK)
        pub.put(_payload(100.0, 0, q=(0.1,)))
        for i in range(1, 101):
            pub.put(_payload(100.0 + 0.001 * i, i))
        pub.put(_payload(100.0 + 0.001 * 100, 100))  # a duplicate: refused at the Setup, as the Estimator does
        deadline = time.monotonic() + 20
        while service.status()["received"]["joint_states"] < 102 and time.monotonic() < deadline:
            time.sleep(0.05)
        before = service.status()
        s.put(key("eyesync", "jh", "setup"), json.dumps(sim.setup).encode())
        while service.setup is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
        status = service.status()
        live = len(service._joints)  # noqa: SLF001 - the live window is what the fold reads
    assert before["rejected"]["total"] == 0 and before["accepted"]["joint_states"] == 0  # nothing judged yet
    assert before["held_before_setup"] == {"joint_states": 102}
    assert status["held_before_setup"] == {"joint_states": 0}
    assert status["internal_errors"] == {}
    assert status["rejected"]["by_reason"] == {"wrong_length": 1, "duplicate": 1}
    assert status["accepted"]["joint_states"] == 100
    assert live == 100
    logged = [r for p in sorted(tmp_path.glob("jh-*.mcap")) for r in read_log(p)]
    assert logged[0].topic == "setup"  # the held states are logged after the Setup that judged them
    assert sum(r.topic == "joint_states" for r in logged) == 100
