"""Plausibility at the boundary (service/plausibility.py) and quarantine of frames that break a solve."""

import copy
import json
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from eyesync.service.batch import solve_log
from eyesync.service.estimator import Estimator
from eyesync.service.log import LogWriter
from eyesync.service.messages import parse
from eyesync.service.plausibility import check_setup
from eyesync.service.server import EyesyncService, ServiceConfig
from eyesync.service.zenoh_io import ZenohOptions
from eyesync.simdata.board import BoardScenario, simulate_board
from eyesync.simdata.line import LineScenario, simulate_line
from test_service import free_port, publish, wait_for

EYESYNC = [sys.executable, "-m", "eyesync.clients.cli"]


@pytest.fixture(scope="module")
def board_sim():
    return simulate_board(BoardScenario(seed=4, n_views=8))


@pytest.fixture(scope="module")
def line_log():
    return simulate_line(LineScenario(seed=4, line_length=0.6, laps=1, n_board_views=8)).messages


def _estimator(messages, extra=()):
    est = Estimator()
    for topic, _, payload in messages:
        est.add(topic, json.dumps(payload).encode())
    for topic, payload in extra:
        est.add(topic, json.dumps(payload).encode())
    return est


def _setup(messages) -> dict:
    return next(p for t, _, p in messages if t == "setup")


def _last(messages, topic) -> dict:
    return [p for t, _, p in messages if t == topic][-1]


# -- absurd Setups --------------------------------------------------------------------------------


def _k(**kw):
    def edit(s):
        K = s["camera"]["K"]
        for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2)}.items():
            if name in kw:
                K[i][j] = kw[name]
    return edit


def _links(**kw):
    def edit(s):
        for link in s["robot"]["dh"]:
            link.update({k: (v(link) if callable(v) else v) for k, v in kw.items()})
    return edit


def _dist(v):
    def edit(s):
        s["camera"]["dist"] = [v] * len(s["camera"]["dist"])
    return edit


# Measured before these checks: 3 of them crashed eyesync solve inside OpenCV or numpy's SVD ("internal
# error"), the other 7 gave an Estimate of nothing physical.
ABSURD_SETUPS = {
    "fx_tiny": (_k(fx=1e-6, fy=1e-6), "implausible_camera"),
    "fx_huge": (_k(fx=1e9, fy=1e9), "implausible_camera"),
    "f_1px": (_k(fx=1.0, fy=1.0), "implausible_camera"),
    "fy_huge": (_k(fy=1e7), "implausible_camera"),
    "principal_point_far": (_k(cx=1e7, cy=-1e7), "implausible_camera"),
    "dist_huge": (_dist(1e6), "implausible_camera"),
    "dh_all_zero": (_links(a=0.0, d=0.0), "implausible_robot"),
    "dh_huge": (_links(a=1e6), "implausible_robot"),
    "dh_nanometres": (_links(a=lambda l: l["a"] * 1e-9, d=lambda l: l["d"] * 1e-9), "implausible_robot"),
    "theta_offset_huge": (_links(theta_offset=1e9), "implausible_robot"),
}


def test_absurd_setups_are_refused_by_reason_in_one_line(tmp_path, board_sim):
    for name, (edit, reason) in ABSURD_SETUPS.items():
        setup = copy.deepcopy(_setup(board_sim.messages))
        edit(setup)
        log = tmp_path / f"{name}.mcap"
        with LogWriter(log) as w:
            for topic, t, payload in board_sim.messages:
                w.write(topic, setup if topic == "setup" else payload, t)
        r = subprocess.run(EYESYNC + ["solve", str(log), "--out", str(tmp_path / "out")], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == 1, (name, r.stderr)
        assert f"its Setup was refused ({reason})" in r.stderr, (name, r.stderr)
        assert "internal error" not in r.stderr and "Traceback" not in r.stderr, (name, r.stderr)
        assert not (tmp_path / "out" / f"{name}.json").exists()


def test_plausible_setups_pass(board_sim, line_log):
    for messages in (board_sim.messages, line_log):
        check_setup(parse("setup", json.dumps(_setup(messages))))
    setup = copy.deepcopy(_setup(board_sim.messages))
    setup["robot"]["joint_limits"] = [[-3.0, 3.0]] * len(setup["robot"]["dh"])
    check_setup(parse("setup", json.dumps(setup)))
    setup["robot"]["joint_limits"] = [[3.0, -3.0]] * len(setup["robot"]["dh"])
    with pytest.raises(ValueError, match="joint_limits"):
        check_setup(parse("setup", json.dumps(setup)))


# -- absurd messages ------------------------------------------------------------------------------


def test_absurd_angles_corners_stamps_are_rejected_and_leave_the_estimate_alone(board_sim):
    det, js = _last(board_sim.messages, "camera/target"), _last(board_sim.messages, "joint_states")
    bad = []
    for value in (-1e10, 1e308):
        corner = copy.deepcopy(det)
        corner["seq"] += 1000 + len(bad)
        corner["corners"][3] = [value, 100.0]
        joint = copy.deepcopy(js)
        joint["seq"] += 1000 + len(bad)
        joint["position"][2] = value
        bad += [("camera/target", corner), ("joint_states", joint)]
    far_points = copy.deepcopy(det)
    far_points["seq"] += 2000
    far_points["object_points"][0] = [1e4, 0.0, 0.0]
    late = copy.deepcopy(det)
    late["seq"] += 3000
    late["stamp"] += 2 * 86_400.0
    bad += [("camera/target", far_points), ("camera/target", late)]

    clean = _estimator(board_sim.messages).solve()
    est = _estimator(board_sim.messages, bad)
    got = est.solve()
    assert est.rejections.as_dict()["by_reason"] == {"outside_image": 2, "joint_limit": 2, "too_far": 1,
                                                     "stamp_window": 1}
    np.testing.assert_allclose(got["T_flange_camera"], clean["T_flange_camera"], atol=1e-12)
    assert got["stats"]["solve_status"] == "ok"


def test_detections_before_the_setup_are_checked_when_it_comes(board_sim):
    det = copy.deepcopy(_last(board_sim.messages, "camera/target"))
    det["corners"][0] = [-1e6, 0.0]
    est = Estimator()
    assert est.add("camera/target", json.dumps(det).encode())  # no image size yet
    est.add("setup", json.dumps(_setup(board_sim.messages)).encode())
    assert est.targets == [] and est.rejections.as_dict()["by_reason"] == {"outside_image": 1}


# -- quarantine -----------------------------------------------------------------------------------


def _odd_frame(line_log) -> dict:
    # Two pixels at the image's corner, plausible one by one. Until session 8 the line reference built with
    # them was too short to fit and every batch solve of the log failed; the reference now joins pieces of
    # line straight (factors/line_curve.py), and no frame found since breaks a solve.
    frames = [p for t, _, p in line_log if t == "camera/line"]
    return dict(frames[len(frames) // 2], seq=10**6, points=[[1, 2], [3, 4]])


class _FailingWith(Estimator):
    """Solves fail while the line frame ``seq`` is in use: a failure only that frame causes, standing in for
    one the data could cause; the quarantine's trial solves and culprit search are the real ones."""

    def __init__(self, seq: int):
        super().__init__()
        self.bad_seq = seq

    def _solve_once(self):
        if any(d.seq == self.bad_seq for d in self.lines):
            raise RuntimeError(f"line frame {self.bad_seq} breaks the solve")
        return super()._solve_once()


def test_a_frame_that_breaks_the_solve_is_quarantined_and_later_solves_go_on(line_log):
    clean = _estimator(line_log).solve()
    est = _FailingWith(10**6)
    for topic, _, payload in line_log:
        est.add(topic, json.dumps(payload).encode())
    est.add("camera/line", json.dumps(_odd_frame(line_log)).encode())
    got = est.solve()
    assert est.quarantined == {"camera/line": 1}
    assert got["stats"]["solve_status"].startswith("quarantined 1 frame(s)")
    np.testing.assert_allclose(got["T_flange_camera"], clean["T_flange_camera"], atol=1e-9)
    later = dict(_last(line_log, "camera/line"), seq=10**6 + 1)
    est.add("camera/line", json.dumps(later).encode())
    again = est.solve()
    assert again["stats"]["solve_status"] == "ok" and again["stats"]["quarantined"] == {"camera/line": 1}


def test_a_log_holding_the_once_breaking_frame_is_solved(tmp_path, line_log):
    # The service's restart replays its logs into one batch solve: the frame that broke every solve of the
    # issue's probe stops nothing now, and moves nothing: its two points, ~4 cm off the line, are a stray
    # piece of the cloud (not in the reference) and gross outliers (weight 0). With the reference joined
    # straight and neither of those, X moved 11 sigma and dt 22 us.
    log = tmp_path / "odd.mcap"
    with LogWriter(log) as w:
        for topic, t, payload in line_log:
            w.write(topic, payload, t)
        w.write("camera/line", _odd_frame(line_log), line_log[-1][1] + 1)
    got = solve_log(log)
    assert got["stats"]["solve_status"] == "ok" and got["stats"]["quarantined"] == {}
    clean = _estimator(line_log).solve()
    d = np.abs(np.asarray(got["T_flange_camera"])[:3, 3] - np.asarray(clean["T_flange_camera"])[:3, 3])
    assert np.all(d < 0.5 * np.asarray(clean["hand_eye_sigma"]["trans"])), d
    for name in ("time_offset", "scale_error", "rotation_error"):
        assert abs(got[name]["value"] - clean[name]["value"]) < 0.5 * clean[name]["sigma"], name


def test_a_failure_that_is_not_the_frames_is_raised():
    est = Estimator()
    with pytest.raises(Exception, match="no Setup"):
        est.solve()


# -- the live service runs the same checks ---------------------------------------------------------


def test_live_service_refuses_the_same_messages(tmp_path, board_sim):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    absurd = copy.deepcopy(_setup(board_sim.messages))
    absurd["camera"]["K"][0][0] = 1e-6
    det = copy.deepcopy(_last(board_sim.messages, "camera/target"))
    det["seq"] += 1000
    det["corners"][1] = [-1e10, 5.0]
    js = copy.deepcopy(_last(board_sim.messages, "joint_states"))
    js["seq"] += 1000
    js["position"][0] = -1e10
    cfg = ServiceConfig(robot="p1", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        time.sleep(0.3)
        publish(s, "p1", [("setup", 0, absurd)])
        assert wait_for(lambda: service.rejections.total == 1)
        publish(s, "p1", board_sim.messages + [("camera/target", 0, det), ("joint_states", 0, js)])
        n_cam = sum(1 for t, _, _ in board_sim.messages if t == "camera/target")
        assert wait_for(lambda: service.latest is not None and service.latest["stats"]["target_detections"] == n_cam
                        and service.rejections.total == 3, timeout=60)
        status = service.status()
    assert status["rejected"]["by_reason"] == {"implausible_camera": 1, "outside_image": 1, "joint_limit": 1}
    assert status["accepted"]["camera/target"] == n_cam


def test_live_service_with_the_once_breaking_frame_restarts_with_an_estimate(tmp_path, line_log):
    # Before: every batch solve after this frame failed, and a restarted service, replaying its log, had none.
    # (The quarantine that then kept the service going is tested on the Estimator its batch process runs.)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    messages = line_log + [("camera/line", 0, _odd_frame(line_log))]
    n_lines = sum(1 for t, _, _ in messages if t == "camera/line")

    def config():
        return ServiceConfig(robot="q1", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)

    with EyesyncService(config()) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        time.sleep(0.3)
        publish(s, "q1", messages)
        assert wait_for(lambda: service.status()["accepted"]["camera/line"] == n_lines and service._queue.empty(),
                        timeout=60)
    final = service.latest
    assert final["stats"]["solve_status"] == "ok" and final["stats"]["line_detections"] == n_lines
    with EyesyncService(config()) as again:
        assert wait_for(lambda: again.latest is not None, timeout=120)
        got = again.latest
    assert got["stats"]["solve_status"] == "ok" and got["stats"]["line_detections"] == n_lines
    # Its first estimate (a batch solve of the replayed log) against the last one published before the stop.
    sigma = np.asarray(got["hand_eye_sigma"]["trans"])
    d_t = np.abs(np.asarray(got["T_flange_camera"])[:3, 3] - np.asarray(final["T_flange_camera"])[:3, 3])
    assert np.all(d_t < 3 * sigma), (d_t, sigma)


def test_a_frame_still_waiting_for_its_joint_states_is_not_quarantined(line_log):
    # The first line frame arrives before the joint states around it. That solve had failed ("only 1 line
    # detections lie inside the joint states"), and the quarantine then blamed the frame for it, for good
    # (the live service lost its first line frame every run); before that a board view had been blamed.
    # Now the line solve waits for MIN_LINE_DETECTIONS frames inside the joint states: the board is solved.
    first = next(i for i, (t, _, _) in enumerate(line_log) if t == "camera/line")
    est = _estimator(line_log[:first + 1])
    got = est.solve()
    assert got["stats"]["solve_status"] == "ok" and "1 inside" not in got["stats"]["line_detections_waiting"]
    assert "0 inside the joint states" in got["stats"]["line_detections_waiting"]
    assert got["time_offset"]["value"] is None  # the board alone does not give dt
    assert not est.quarantined and len(est.targets) == 8 and len(est.lines) == 1
    est = _estimator(line_log)
    assert est.solve()["stats"]["solve_status"] == "ok"


def test_a_frame_quarantined_once_for_lack_of_joint_states_is_not(line_log):
    """Two line frames inside the joint states (one fewer than the line solve needs) and one past them: the
    solve is of the board, and once more frames and joint states come every frame is used."""
    lines = [i for i, (t, _, _) in enumerate(line_log) if t == "camera/line"]
    cut = next(i for i in range(lines[1] + 1, len(line_log)) if line_log[i][0] == "camera/line") + 1
    est = _estimator(line_log[:cut])
    got = est.solve()
    assert got["stats"]["solve_status"] == "ok" and "line_detections_waiting" in got["stats"]
    assert not est.quarantined
    est = _estimator(line_log)
    final = est.solve()
    assert final["stats"]["quarantined"] == {} and "line_detections_waiting" not in final["stats"]
    assert final["stats"]["line_detections"] == len(lines)


def test_live_service_keeps_the_board_estimate_while_a_line_frame_waits(tmp_path, line_log):
    first = next(i for i, (t, _, _) in enumerate(line_log) if t == "camera/line")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = ServiceConfig(robot="q2", zenoh=ZenohOptions(listen=[endpoint]), log_dir=tmp_path, min_period=0.2)
    with EyesyncService(cfg) as service, zenoh.open(ZenohOptions(connect=[endpoint]).config()) as s:
        time.sleep(0.3)
        publish(s, "q2", line_log[:first])  # the board views: a good estimate
        n_views = sum(1 for t, _, _ in line_log[:first] if t == "camera/target")
        assert wait_for(lambda: service.latest is not None and service.latest["stats"]["target_detections"] == n_views
                        and service.status()["batch_solve_error"] is None, timeout=60)
        good = service.latest
        publish(s, "q2", line_log[first:first + 1])  # a line frame whose joint states never come
        assert wait_for(lambda: "line_detections_waiting" in (service.latest or {}).get("stats", {}), timeout=60)
        assert service.status()["batch_solve_error"] is None
        # still the board solution (a later board solve with a few more joint states may have replaced it)
        np.testing.assert_allclose(service.latest["T_flange_camera"], good["T_flange_camera"], atol=1e-5)


def test_one_joint_state_off_the_clock_is_refused_but_a_reset_clock_is_followed(board_sim):
    js = _last(board_sim.messages, "joint_states")
    est = _estimator(board_sim.messages)

    def joint(seq, stamp):
        return est.add("joint_states", json.dumps(dict(js, seq=seq, stamp=stamp)).encode())

    assert not joint(10**6, js["stamp"] + 5 * 86_400.0)  # garbage, alone
    assert joint(10**6 + 1, js["stamp"] + 0.004)  # the clock goes on
    t = js["stamp"] + 3 * 86_400.0  # the controller restarted with its clock set: 3 days on
    assert not joint(10**6 + 2, t)
    assert joint(10**6 + 3, t + 0.004)  # a second one on that clock: followed from here
    assert joint(10**6 + 4, t + 0.008)
    assert est.rejections.as_dict()["by_reason"] == {"stamp_window": 2}
