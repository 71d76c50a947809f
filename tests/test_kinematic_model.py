"""The kinematic model: identifiable DH subsets, their gauge, the evidence's choice, the published robot.

The Estimate must be the fitted model: a client that computes FK with ``Estimate.kinematics`` and projects
the board with X, ``T_base_target`` and the intrinsics gets eyesync's own residuals.
"""

import numpy as np
import pytest

from eyesync.factors.camera import camera_from_dict
from eyesync.factors.identifiability import data_information, identifiable_subset
from eyesync.factors.kinematics import Robot
from eyesync.service.estimator import Estimator, EstimatorConfig
from eyesync.simdata.board import BoardScenario, simulate_board
from test_kinematics import PANDA


def _estimate(messages, config=None) -> dict:
    est = Estimator(config)
    for topic, payload in messages:
        assert est.add(topic, payload), (topic, est.rejections.as_dict())
    return est.solve()


def _sim(scenario):
    sim = simulate_board(scenario)
    return sim, [(t, p) for t, _, p in sim.messages]


def _predicted_rms(estimate: dict, messages) -> float:
    """RMS corner error (px) predicted from the Estimate alone, through ``Estimate.kinematics``."""
    kin = estimate["kinematics"]
    robot = Robot.from_dh(kin["dh"], kin["convention"], kin.get("T_last_flange"))
    cam = camera_from_dict({**estimate["intrinsics"], **estimate["intrinsics"]["image_size"]})
    X, T_bt = np.array(estimate["T_flange_camera"]), np.array(estimate["T_base_target"])
    joints = {round(p["stamp"], 6): np.array(p["position"]) for t, p in messages if t == "joint_states"}
    err = []
    for t, p in messages:
        if t == "camera/target":
            q = joints[min(joints, key=lambda s: abs(s - p["stamp"]))]
            T_ct = np.linalg.solve(robot.fk(q) @ X, T_bt)
            obj = np.array(p["object_points"])
            err.append(cam.project(obj @ T_ct[:3, :3].T + T_ct[:3, 3]) - np.array(p["corners"]))
    return float(np.sqrt(np.mean(np.sum(np.concatenate(err) ** 2, axis=1))))


def test_pivoted_qr_finds_a_sum_and_names_it():
    # Parameters 0 and 1 are seen only through their sum, 2 on its own, 3 not at all.
    J = np.array([[1.0, 1.0, 0.0, 0.0], [2.0, 2.0, 1.0, 0.0], [0.0, 0.0, 1.0, 0.0]]) * 10
    got = identifiable_subset(J.T @ J, ("d_2", "d_3", "a_3", "alpha_3"), np.full(4, 1e-3))
    assert len(got.selected) == 2 and 2 in got.selected
    carrier = got.names[got.selected.index(0 if 0 in got.selected else 1)]
    assert set(carrier.replace("+", " ").split()) == {"d_2", "d_3"}  # one of them carries the sum
    assert "not seen" in got.gauge["alpha_3"]
    # Data information is the posterior information less the prior's, in prior-sigma units.
    prior = np.array([2.0, 0.5])
    H = np.array([[3.0, 1.0], [1.0, 2.0]])
    C = np.linalg.inv(H + np.diag(1 / prior**2))
    np.testing.assert_allclose(data_information(C, prior), H * np.outer(prior, prior), atol=1e-12)


def test_the_greedy_pivots_are_those_of_lapacks_pivoted_qr_and_ties_go_to_the_first():
    """``greedy_pivots`` (pivoted Cholesky of F) against scipy's column-pivoted QR of a square root of F."""
    import scipy.linalg

    from eyesync.factors.identifiability import greedy_pivots

    rng = np.random.default_rng(11)
    for trial in range(200):
        m = int(rng.integers(2, 20))
        r = int(rng.integers(1, m + 1))
        J = rng.normal(size=(30, r)) @ rng.normal(size=(r, m)) * 10 ** rng.uniform(-1, 3, m)
        F = J.T @ J
        w, U = np.linalg.eigh(F)
        _, R, piv = scipy.linalg.qr((U * np.sqrt(np.clip(w, 0, None))).T, pivoting=True, mode="economic")
        order, added = greedy_pivots(F)
        rank = int(np.sum(np.abs(np.diag(R)) ** 2 >= 3.0))
        assert list(order[:rank]) == list(piv[:rank]), trial
        np.testing.assert_allclose(added[order[:rank]], np.diag(R)[:rank] ** 2, rtol=1e-6)
    # Two parameters the data see only as one (parallel joints' d): the first carries them, not rounding.
    J = rng.normal(size=(30, 4))
    J[:, 2] = J[:, 1]
    order, added = greedy_pivots(J.T @ J)
    assert list(order).index(1) < list(order).index(2) and added[2] < 1e-9 * added[1]


def test_published_robot_reproduces_the_fit_and_parallel_joints_share_one_d():
    # The KR6's joints 2 and 3 are parallel (alpha_2 = 0): only d_2 + d_3 is seen, carried by one of them.
    sim, msgs = _sim(BoardScenario(robot="table2", n_views=20, pixel_sigma=0.5, seed=5))
    est = _estimate(msgs, EstimatorConfig(kinematics="dh"))
    kin = est["kinematics"]
    names = kin["parameters"]["names"]
    assert any(set(n.replace("+", " ").replace("-", " ").split()) >= {"d_2", "d_3"} for n in names), names
    assert not {"d_2", "d_3"} <= set(kin["parameters"]["indices"])  # never both: one is the gauge
    assert "theta_offset_1" not in kin["parameters"]["indices"]  # the board pose absorbs it
    cov = np.array(kin["parameters"]["covariance"])
    assert cov.shape == (len(names), len(names)) and np.all(np.linalg.eigvalsh(cov) > 0)
    # From the Estimate alone, the corners come back as the solver saw them (joint noise 1e-4 rad aside).
    rms = _predicted_rms(est, msgs)
    assert abs(rms - est["stats"]["rms_reprojection_px"]) < 0.05 * est["stats"]["rms_reprojection_px"]
    # joint_offsets are a view of the same numbers.
    for name, v in zip(kin["parameters"]["indices"], kin["parameters"]["value"]):
        if name.startswith("theta_offset_"):
            assert est["joint_offsets"]["value"][int(name[-1]) - 1] == v


def test_evidence_prefers_fixed_kinematics_on_an_exact_robot_and_dh_on_a_real_one():
    _, nominal = _sim(BoardScenario(robot="nominal", n_views=20, pixel_sigma=0.5, seed=7))
    model = _estimate(nominal)["kinematics"]["model"]
    assert model["kind"] == "fixed", model
    assert model["log_evidence"]["fixed"] > model["log_evidence"]["dh"]
    # The Table-2 robot, with views that show its errors (1 mu_A-degree biases aside: none here).
    _, table2 = _sim(BoardScenario(robot="table2", n_views=30, pixel_sigma=0.2, seed=7))
    model = _estimate(table2)["kinematics"]["model"]
    assert model["kind"] in ("offsets", "dh"), model
    assert "evidence" in model["criterion"] and model["reason"]


@pytest.mark.parametrize("mode", ["offsets", "dh"])
def test_a_model_is_solved_to_the_same_answer_from_another_start(mode):
    """A fit ends at the minimum of its cost, not at a place its start decides.

    The chosen set's solve starts at the all-candidates fit moved onto the gauge; solved again from the
    board start (corrections 0), it must end at the same cost and corrections. With the Huber-weighted
    rows reporting ``w s^2 / 2`` as their error instead of the kernel's cost, the offsets fit of these
    views ended 1.5 sigma apart in a joint offset from the two starts.
    """
    import dataclasses

    from eyesync.service.graph import OFFSETS_KEY
    from eyesync.service.kinematic_model import _solve, fit_board

    sim, msgs = _sim(BoardScenario(robot="table2", n_views=20, pixel_sigma=0.5, seed=20))
    est = Estimator()
    for topic, payload in msgs:
        assert est.add(topic, payload)
    spec, views = dataclasses.replace(est.spec(), kinematics=mode), est.board_views()[0]
    assert spec.robust == "huber"  # the default, whose kernel acts on the corners this misfit leaves
    fit = fit_board(spec, views)
    again = _solve(fit.spec, views, (), None, None)
    assert again.info.converged and fit.info.converged
    np.testing.assert_allclose(again.problem.graph.error(again.values), fit.problem.graph.error(fit.values),
                               rtol=1e-6)
    sigma = np.sqrt(np.diag(fit.marginals.marginalCovariance(OFFSETS_KEY)))
    diff = again.values.atVector(OFFSETS_KEY) - fit.values.atVector(OFFSETS_KEY)
    assert np.all(np.abs(diff) < 0.02 * sigma), diff / sigma


def test_kinematic_sigma_declares_what_is_fitted():
    sim, msgs = _sim(BoardScenario(robot="table2", n_views=20, pixel_sigma=0.5, seed=5))
    setup = dict(msgs[0][1])
    assert msgs[0][0] == "setup"
    setup["robot"] = {**setup["robot"], "kinematic_sigma": {"length": 0, "angle": 0, "joint_offset": 0.01}}
    est = _estimate([("setup", setup)] + msgs[1:])
    kin = est["kinematics"]
    assert kin["model"]["kind"] in ("dh", "fixed") and "asked for" in kin["model"]["criterion"]
    assert all(n.startswith("theta_offset_") for n in kin["parameters"]["indices"]), kin["parameters"]
    assert "declared exact" in kin["model"]["gauge"]["a_2"]
    # Everything exact: the Setup's robot, published as it is.
    setup["robot"]["kinematic_sigma"] = {"length": 0, "angle": 0, "joint_offset": 0}
    est = _estimate([("setup", setup)] + msgs[1:])
    assert est["kinematics"]["parameters"]["names"] == []
    assert est["kinematics"]["dh"] == setup["robot"]["dh"]


def _panda_views(n_views: int, pixel_sigma: float, seed: int):
    """Static board views of a 7-joint modified-DH arm, with names and two finger joints in the states."""
    rng = np.random.default_rng(seed)
    cam_dict = {"width": 1280, "height": 720, "K": [[640.0, 0, 640], [0, 640, 360], [0, 0, 1]],
                "dist": [0.0, 0.0, 0.0, 0.0]}
    cam = camera_from_dict(cam_dict)
    X = np.eye(4)
    X[:3, 3] = [0.05, -0.03, 0.06]
    q_home = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    grid = np.stack(np.meshgrid(np.arange(6) * 0.03, np.arange(5) * 0.03), -1).reshape(-1, 2)
    obj = np.hstack([grid - grid.mean(0), np.zeros((len(grid), 1))])
    T_bt = PANDA.fk(q_home) @ X
    T_bt[:3, 3] += T_bt[:3, 2] * 0.45  # the board 0.45 m in front of the home camera, facing it
    names = [f"panda_joint{i}" for i in range(1, 8)]
    setup = {"robot": {**PANDA.to_contract(), "joint_names": names}, "camera": cam_dict,
             "line_plane": {"normal": [0, 0, 1], "offset": 0.0}, "pixel_sigma": pixel_sigma}
    msgs, seq, k = [("setup", setup)], 0, 0
    while k < n_views:
        q = q_home + rng.uniform(-0.25, 0.25, 7)
        T_ct = np.linalg.solve(PANDA.fk(q) @ X, T_bt)
        p_c = obj @ T_ct[:3, :3].T + T_ct[:3, 3]
        uv = cam.project(p_c)
        if np.any(p_c[:, 2] < 0.1) or not np.all(cam.in_image(uv, 20)):
            continue
        t = 10.0 + 2 * k
        for s in np.arange(-0.3, 0.301, 0.01):  # held still: the fingers first, by name
            msgs.append(("joint_states", {"stamp": t + s, "seq": seq, "name": ["panda_finger_joint1"] + names,
                                          "position": [0.04] + q.tolist()}))
            seq += 1
        msgs.append(("camera/target", {"stamp": t, "seq": k, "object_points": obj.tolist(),
                                       "corners": (uv + rng.normal(0, pixel_sigma, uv.shape)).tolist()}))
        k += 1
    return msgs, X


@pytest.mark.parametrize("kinematics", ["fixed", "auto"])
def test_seven_joint_modified_dh_robot_with_named_joints(kinematics):
    msgs, X = _panda_views(12, 0.5, seed=3)
    est = _estimate(msgs, EstimatorConfig(kinematics=kinematics))
    e_t = np.array(est["T_flange_camera"])[:3, 3] - X[:3, 3]
    sigma_t = np.array(est["hand_eye_sigma"]["trans"])
    assert np.all(np.abs(e_t) < 4 * sigma_t), (e_t, sigma_t)
    assert est["kinematics"]["convention"] == "modified" and len(est["kinematics"]["dh"]) == 7
    assert len(est["joint_offsets"]["value"]) == 7
    if kinematics == "auto":
        assert est["kinematics"]["model"]["kind"] == "fixed"  # the simulated arm is exactly its Setup
    assert _predicted_rms(est, [(t, {**p, "position": p["position"][1:]} if t == "joint_states" else p)
                                for t, p in msgs]) < 0.8


def test_joint_states_matched_by_name_or_rejected_by_reason():
    msgs, _ = _panda_views(4, 0.5, seed=1)
    est = Estimator()
    for topic, payload in msgs:
        est.add(topic, payload)
    n = len(est.joints)
    assert est.joints.positions.shape == (n, 7)
    js = next(p for t, p in msgs if t == "joint_states")
    assert not est.add("joint_states", {"stamp": 1.0, "seq": 10**6, "position": [0.0] * 5})  # unnamed, 5 of 7
    assert not est.add("joint_states", {"stamp": 1.0, "seq": 10**6 + 1, "name": js["name"][:-1],
                                        "position": js["position"][:-1]})  # panda_joint7 missing
    rejected = est.rejections.as_dict()
    assert "wrong_length" in str(rejected) and "unknown_joint_names" in str(rejected)
    assert len(est.joints) == n  # nothing already received is lost


def test_named_joint_states_before_the_setup_are_kept():
    msgs, _ = _panda_views(3, 0.5, seed=2)
    est = Estimator()
    for topic, payload in msgs[1:] + msgs[:1]:  # the Setup last
        est.add(topic, payload)
    assert est.joints.positions.shape[1] == 7 and len(est.joints) == sum(t == "joint_states" for t, _ in msgs)


def test_cli_kinematics_flag(tmp_path):
    import json
    import subprocess
    import sys

    from eyesync.clients.cli import KINEMATIC_MODES
    from eyesync.clients.simfiles import write_simulation
    from eyesync.service.graph import KINEMATIC_MODES as MODES

    assert KINEMATIC_MODES == MODES  # the CLI keeps its own copy so that --help imports no numpy
    log, _ = write_simulation(simulate_board(BoardScenario(robot="table2", n_views=8, seed=2)), tmp_path / "b.mcap")
    r = subprocess.run([sys.executable, "-m", "eyesync.clients.cli", "solve", str(log), "--out", str(tmp_path / "out"),
                        "--kinematics", "offsets", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    model = json.loads((tmp_path / "out" / "b.json").read_text())["kinematics"]["model"]
    assert model["criterion"] == "asked for (kinematics = 'offsets')"
    assert all(name.startswith("theta_offset_") for name in model["fitted"])


def test_line_numbers_carry_the_uncertainty_of_the_held_kinematics(tmp_path):
    # Table 2's robot: the lines are seen through the board's calibrated robot, held; its corrections' own
    # uncertainty must reach dz and X (before: the distance's sigma 0.03 mm against a 1.4 mm error).
    from eyesync.clients.simfiles import write_simulation
    from eyesync.service.batch import solve_log
    from eyesync.simdata.line import LineScenario, simulate_line

    sim = simulate_line(LineScenario(seed=1, robot="table2"))
    est = solve_log(write_simulation(sim, tmp_path / "t2.mcap")[0])
    assert est["kinematics"]["model"]["kind"] in ("offsets", "dh")
    h = sim.truth["height_m"]
    err = (est["scale_error"]["value"] - sim.truth["scale_error"]) * h
    sigma = est["scale_error"]["sigma"] * h
    assert sigma > 2e-4 and abs(err) < 3 * sigma, (err, sigma)
    e_X = np.array(est["T_flange_camera"])[:3, 3] - np.array(sim.truth["T_flange_camera"])[:3, 3]
    assert np.all(np.abs(e_X) < 4 * np.array(est["hand_eye_sigma"]["trans"]))


def test_seven_joint_robot_board_images_in_motion_give_dt():
    """Board images taken while a 7-joint modified-DH arm moves: dt from the joint stream (moving-board path)."""
    rng = np.random.default_rng(4)
    msgs0, X = _panda_views(1, 0.3, seed=5)
    setup = msgs0[0][1]
    cam = camera_from_dict(setup["camera"])
    q_home = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    T_bt = PANDA.fk(q_home) @ X
    T_bt[:3, 3] += T_bt[:3, 2] * 0.45
    grid = np.stack(np.meshgrid(np.arange(6) * 0.03, np.arange(5) * 0.03), -1).reshape(-1, 2)
    obj = np.hstack([grid - grid.mean(0), np.zeros((len(grid), 1))])
    amp, w, phase = rng.uniform(0.1, 0.2, 7), rng.uniform(1.0, 2.0, 7), rng.uniform(0, 2 * np.pi, 7)

    def q_at(t):
        return q_home + amp * np.sin(w * t + phase)

    dt_true = 0.012
    msgs, seq = [("setup", {k: v for k, v in setup.items() if k != "pixel_sigma"} | {"pixel_sigma": 0.3})], 0
    for t in np.arange(0.0, 6.0, 0.004):  # joint states at 250 Hz, no names
        msgs.append(("joint_states", {"stamp": float(t), "seq": seq, "position": q_at(t).tolist()}))
        seq += 1
    k = 0
    for stamp in np.arange(0.5, 5.5, 0.1):  # images stamped on the camera clock: exposed at stamp + dt
        T_ct = np.linalg.solve(PANDA.fk(q_at(stamp + dt_true)) @ X, T_bt)
        uv = cam.project(obj @ T_ct[:3, :3].T + T_ct[:3, 3])
        if not np.all(cam.in_image(uv, 10)):
            continue
        msgs.append(("camera/target", {"stamp": float(stamp), "seq": k, "object_points": obj.tolist(),
                                       "corners": (uv + rng.normal(0, 0.3, uv.shape)).tolist()}))
        k += 1
    assert k > 20
    est = _estimate(msgs, EstimatorConfig(kinematics="fixed"))
    assert est["stats"]["views_moving"] > 20
    dt = est["time_offset"]
    assert abs(dt["value"] - dt_true) < 4 * dt["sigma"] and dt["sigma"] < 1e-3, dt
    e_t = np.array(est["T_flange_camera"])[:3, 3] - X[:3, 3]
    assert np.all(np.abs(e_t) < 4 * np.array(est["hand_eye_sigma"]["trans"]))


def test_board_stage_reused_while_no_board_image_comes(monkeypatch):
    """The live service's batch solves during line following: the board stage is solved once, and the same."""
    import eyesync.service.estimator as estimator_module
    from eyesync.simdata.line import LineScenario, simulate_line

    calls = []
    real = estimator_module.fit_board
    monkeypatch.setattr(estimator_module, "fit_board", lambda *a, **k: calls.append(1) or real(*a, **k))
    log = simulate_line(LineScenario(seed=3, line_length=0.4, laps=1, n_board_views=8)).messages
    lines = [i for i, (t, _, _) in enumerate(log) if t == "camera/line"]
    est = Estimator()
    for topic, _, payload in log[:lines[len(lines) // 2]]:
        est.add(topic, payload)
    first = est.solve()
    for topic, _, payload in log[lines[len(lines) // 2]:]:
        est.add(topic, payload)
    second = est.solve()
    assert len(calls) == 1  # the board data did not change
    assert first["kinematics"]["model"] == second["kinematics"]["model"]
    assert second["stats"]["line_detections"] > first["stats"]["line_detections"]
    fresh = _estimate([(t, p) for t, _, p in log])  # a new Estimator: the same answer as the cached one
    for name in ("time_offset", "scale_error", "rotation_error"):
        assert fresh[name]["value"] == pytest.approx(second[name]["value"], abs=1e-6 * second[name]["sigma"]), name
