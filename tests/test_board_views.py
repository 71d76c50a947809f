"""The static views evaluated together (factors/board_views.py) against the per-view factors, to 1e-10.

Each factor of ``BoardViews`` must give what ``board_factor`` gives at the flange pose its joint-noise
variable puts the flange at, ``FK(q; c) Exp(xi)`` (errors and noise), whichever factor GTSAM evaluates
first and however the values move between two evaluations; its Jacobians (also w.r.t. ``xi`` and the
corrections) are checked numerically. ``FlangeOffsets``' prior is ``robot_pose_factor``'s Gaussian: the
same residual (``xi`` itself) and covariance. And ``eyesync solve`` of a board log must not load numba,
scipy.spatial or zenoh (a process's start is most of what a user waits for).
"""

import json
import os
import subprocess
import sys

import gtsam
import numpy as np
import pytest
from jacobians import assert_jacobians_match

from eyesync.factors.board_factor import board_factor
from eyesync.factors.board_views import BoardViews, FlangeOffsets
from eyesync.factors.kinematics import KR6_R900_TABLE2
from eyesync.factors.robot_pose_factor import corrected_robot, robot_pose_factor
from eyesync.factors.robots import PANDA
from test_urdf_chain import URDF_PANDA

X_KEY, BT_KEY, THETA_KEY, C_KEY = 1, 2, 3, 4
FLANGE = [10, 11, 12, 13]
REF_FLANGE = [20, 21, 22, 23]  # the per-view factors' T_base_flange (Pose3)


def assert_close(a, b):
    b = np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(b).max(initial=0.0)))


def _pose(rng, rot, trans) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-rot, rot, 3)), rng.uniform(-trans, trans, 3))


def _scene(rng, robot, params):
    """Four views of one board (20-30 corners each, two of view 1 behind the camera), noisy detections.

    Each camera sees the board from 0.4-0.8 m; the joints are random, so each view's ``xi`` (what puts its
    flange there from FK) is large: Exp's Jacobian is far from the identity. Returns the joints,
    detections, board points, nominal intrinsics, the values of ``BoardViews``' keys and the
    ``FlangeOffsets`` of the scene."""
    X = _pose(rng, 0.3, 0.1)
    T_bt = _pose(rng, np.pi, 1.0)
    c = rng.normal(0, 1e-3, len(params))
    robot_c = corrected_robot(robot, params, c)
    q, xi, T_bf = [], [], []
    for _ in FLANGE:
        # T_base_flange = T_base_target T_camera_target^-1 X^-1, the board 0.4-0.8 m in front of the camera
        T = T_bt.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-0.3, 0.3, 3)),
                                     [rng.uniform(-0.05, 0.05), 0.0, rng.uniform(0.4, 0.8)]).inverse()).compose(
            X.inverse())
        while True:  # joints whose FK is less than 2.5 rad away in rotation (Logmap well inside pi)
            qi = rng.uniform(-1.5, 1.5, robot.n_joints)
            x = gtsam.Pose3.Logmap(gtsam.Pose3(robot_c.fk(qi)).between(T))
            if np.linalg.norm(x[:3]) < 2.5:
                break
        q.append(qi), xi.append(x), T_bf.append(T)
    uv, p_t = [], []
    for i, T in enumerate(T_bf):
        n = int(rng.integers(20, 31))
        p = np.column_stack([rng.uniform(-0.2, 0.2, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)])
        if i == 1:
            p[:2, 2] = -50.0  # behind the camera: no weight
        M = T.compose(X).between(T_bt).matrix()
        pc = p @ M[:3, :3].T + M[:3, 3]
        uv.append(600.0 * pc[:, :2] / np.abs(pc[:, 2:]) + 320.0 + rng.normal(0, 2.0, (n, 2)))
        p_t.append(p)
    theta = np.array([600.0, 610.0, 320.0, 240.0, -0.1, 0.02, 1e-3, -1e-3, 0.01])
    values = gtsam.Values()
    values.insert(X_KEY, X)
    values.insert(BT_KEY, T_bt)
    values.insert(THETA_KEY, theta + rng.normal(0, 0.5, 9) * [1, 1, 1, 1, 1e-3, 1e-3, 1e-4, 1e-4, 1e-3])
    if params:
        values.insert(C_KEY, c)
    for k, x in zip(FLANGE, xi):
        values.insert(k, x)
    flanges = FlangeOffsets(robot, np.array(q), 1e-4, FLANGE, C_KEY if params else None, params)
    return np.array(q), uv, p_t, theta, values, flanges


def _with_reference_flanges(values, flanges):
    """``values`` and each view's ``T_base_flange`` under ``REF_FLANGE`` (the per-view factors' keys)."""
    out = gtsam.Values(values)
    for k, T in zip(REF_FLANGE, flanges.poses(values)):
        out.insert(k, T)
    return out


def _moved(values, rng, keys):
    out = gtsam.Values(values)
    for k in keys:
        try:
            out.update(k, values.atPose3(k).compose(_pose(rng, 1e-3, 1e-3)))
        except RuntimeError:
            out.update(k, values.atVector(k) + 1e-3 * rng.normal(size=values.atVector(k).shape))
    return out


@pytest.mark.parametrize("key_theta", [None, THETA_KEY])
@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
@pytest.mark.parametrize("with_c", [False, True])
def test_board_views_are_the_per_view_factors(key_theta, robust, with_c):
    rng = np.random.default_rng([0 if key_theta is None else 1, ("none", "huber", "cauchy").index(robust), with_c])
    params = (1, 2, 6, 11, 15) if with_c else ()
    _, uv, p_t, theta, values, flanges = _scene(rng, KR6_R900_TABLE2, params)
    skew = 0.7
    views = BoardViews(uv, p_t, key_X=X_KEY, key_T_base_target=BT_KEY, flanges=flanges, pixel_sigma=0.5,
                       theta=theta, skew=skew, key_theta=key_theta, robust=robust, robust_k=3.0)
    refs = [board_factor(u, p, X_KEY, k, BT_KEY, 0.5, theta, skew, key_theta, robust, 3.0)
            for u, p, k in zip(uv, p_t, REF_FLANGE)]
    factors = [views.factor(i) for i in range(len(FLANGE))]
    # The factors in another order than built, at values that move one view's xi, the corrections, then
    # every variable: the same errors as the per-view factors at the same flange poses, and the same
    # linearization as a fresh batch (nothing left from the last evaluation)
    moves = [[FLANGE[2]], [C_KEY] if with_c else [FLANGE[0]], [X_KEY, BT_KEY, THETA_KEY] + FLANGE]
    for at in [values] + [_moved(values, rng, keys) for keys in moves]:
        ref_at = _with_reference_flanges(at, flanges)
        fresh = BoardViews(uv, p_t, key_X=X_KEY, key_T_base_target=BT_KEY, flanges=FlangeOffsets(
            flanges.robot, flanges.q, 1e-4, FLANGE, flanges.key_corrections, params), pixel_sigma=0.5, theta=theta,
            skew=skew, key_theta=key_theta, robust=robust, robust_k=3.0)
        for i in (2, 0, 3, 1):
            assert_close(factors[i].unwhitenedError(at), refs[i].unwhitenedError(ref_at))
            assert factors[i].noiseModel().equals(refs[i].noiseModel(), 0.0)
            A, b = factors[i].linearize(at).jacobian()
            A_new, b_new = fresh.factor(i).linearize(at).jacobian()
            assert_close(A, A_new)
            assert_close(b, b_new)
    assert np.count_nonzero(factors[1].unwhitenedError(values) == 0.0) >= 4  # the corners behind the camera


ROBOTS = pytest.mark.parametrize("robot", [KR6_R900_TABLE2, PANDA, URDF_PANDA],
                                 ids=["kr6_table2", "panda_modified", "panda_urdf"])


@ROBOTS
@pytest.mark.parametrize("with_c", [False, True])
def test_board_views_jacobians(robot, with_c):
    rng = np.random.default_rng(5 + with_c)
    params = tuple(range(1, robot.n_params, 3)) if with_c else ()
    _, uv, p_t, theta, values, flanges = _scene(rng, robot, params)
    views = BoardViews(uv, p_t, key_X=X_KEY, key_T_base_target=BT_KEY, flanges=flanges, pixel_sigma=0.5,
                       theta=theta, skew=0.3, key_theta=THETA_KEY, robust="huber")
    for i in (1, 3):
        assert_jacobians_match(views.factor(i), values)


@ROBOTS
@pytest.mark.parametrize("with_c", [False, True])
def test_flange_offsets_are_the_robot_pose_factors_gaussian(robot, with_c):
    """``xi``'s prior is ``Log(FK(q; c)^-1 T_base_flange)`` under the pose factor's covariance: one model."""
    rng = np.random.default_rng(7 + with_c)
    params = tuple(range(1, robot.n_params, 2)) if with_c else ()
    q, _, _, _, values, flanges = _scene(rng, robot, params)
    at = _with_reference_flanges(values, flanges)
    key_c = C_KEY if with_c else None
    for i, (qi, k, kr) in enumerate(zip(q, FLANGE, REF_FLANGE)):
        ref = robot_pose_factor(robot, qi, 1e-4, kr, key_c, params)
        prior = flanges.prior(i)
        assert_close(prior.unwhitenedError(values), ref.unwhitenedError(at))
        assert_close(prior.noiseModel().covariance(), ref.noiseModel().covariance())
    c = values.atVector(C_KEY) if with_c else None
    for x, x_back in zip([values.atVector(k) for k in FLANGE], flanges.offsets_of([T.matrix() for T in flanges.poses(values)], c)):
        assert_close(x_back, x)


def test_solve_of_a_board_log_loads_no_numba(tmp_path):
    """The whole process, as a user runs it: numba, scipy and zenoh stay unloaded (their imports were ~0.5 s),
    and so do rosbags, numpy.ma and mcap.writer (~70 ms of a 0.5-s solve)."""
    from eyesync.clients.simfiles import write_simulation
    from eyesync.simdata.board import BoardScenario, simulate_board

    log = write_simulation(simulate_board(BoardScenario(robot="table2", n_views=6, seed=3)), tmp_path / "b.mcap")[0]
    code = ("import sys, json; from eyesync.clients.cli import main; rc = main(sys.argv[1:]); "
            "print(json.dumps({'rc': rc, 'modules': sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numba', 'zenoh', 'scipy', 'gtsam', 'rosbags') or m in ('numpy.ma', 'mcap.writer'))}))")
    r = subprocess.run([sys.executable, "-c", code, "solve", str(log), "--out", str(tmp_path / "out"), "--quiet"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["rc"] == 0 and (tmp_path / "out" / "b.json").is_file()
    loaded = out["modules"]
    # nor rosbags (a contract log is no bag), numpy.ma (np.unique loads it) or mcap.writer (importlib.metadata)
    assert not [m for m in loaded if m.split(".")[0] in ("numba", "zenoh", "scipy", "rosbags")
                or m in ("numpy.ma", "mcap.writer")], loaded
    assert "gtsam" in loaded  # the check sees the modules


def test_cli_copy_of_the_default_endpoint():
    from eyesync.clients.cli import ZENOH_DEFAULT_ENDPOINT
    from eyesync.service.zenoh_io import DEFAULT_ENDPOINT

    assert ZENOH_DEFAULT_ENDPOINT == DEFAULT_ENDPOINT  # the CLI's own copy: --help and solve load no zenoh
