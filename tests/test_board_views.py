"""The static views evaluated together (factors/board_views.py) against the per-view factors, to 1e-10.

Each factor of ``BoardViews`` / ``FlangePoses`` must give what ``board_factor`` / ``robot_pose_factor`` give
at the same values (errors, whitened Jacobians, noise), whichever factor GTSAM evaluates first and
however the values move between two evaluations; and ``eyesync solve`` of a board log must not load
numba, scipy.spatial or zenoh (a process's start is most of what a user waits for).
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
from eyesync.factors.board_views import BoardViews, FlangePoses
from eyesync.factors.kinematics import KR6_R900_TABLE2
from eyesync.factors.robot_pose_factor import robot_pose_factor
from eyesync.factors.robots import PANDA

X_KEY, BT_KEY, THETA_KEY, C_KEY = 1, 2, 3, 4
FLANGE = [10, 11, 12, 13]


def assert_close(a, b):
    b = np.asarray(b)
    np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(b).max(initial=0.0)))


def _pose(rng, rot, trans) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-rot, rot, 3)), rng.uniform(-trans, trans, 3))


def _scene(rng, robot, n_c):
    """Four views of one board (20-30 corners each, two of view 1 behind the camera), noisy detections."""
    X = _pose(rng, 0.3, 0.1)
    q = rng.uniform(-1.5, 1.5, (len(FLANGE), robot.n_joints))  # the flange-pose factors' joints
    T_bt = _pose(rng, np.pi, 1.0)
    # each view sees the board from 0.4-0.8 m in front (T_base_flange = T_base_target T_camera_target^-1 X^-1)
    T_bf = [T_bt.compose(gtsam.Pose3(gtsam.Rot3.Expmap(rng.uniform(-0.3, 0.3, 3)),
                                     [rng.uniform(-0.05, 0.05), 0.0, rng.uniform(0.4, 0.8)]).inverse()).compose(
            X.inverse()) for _ in FLANGE]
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
    values.insert(C_KEY, rng.normal(0, 1e-3, n_c))
    for k, T in zip(FLANGE, T_bf):
        values.insert(k, T)
    return q, uv, p_t, theta, values


def _same_factor(f, ref, values):
    assert list(f.keys()) == list(ref.keys())
    assert_close(f.unwhitenedError(values), ref.unwhitenedError(values))
    A, b = f.linearize(values).jacobian()
    A_ref, b_ref = ref.linearize(values).jacobian()
    assert_close(A, A_ref)
    assert_close(b, b_ref)


def _moved(values, rng, keys):
    out = gtsam.Values(values)
    for k in keys:
        try:
            out.update(k, values.atPose3(k).compose(_pose(rng, 1e-3, 1e-3)))
        except RuntimeError:
            out.update(k, values.atVector(k) * (1 + 1e-3 * rng.normal(size=values.atVector(k).shape)))
    return out


@pytest.mark.parametrize("key_theta", [None, THETA_KEY])
@pytest.mark.parametrize("robust", ["none", "huber", "cauchy"])
def test_board_views_are_the_per_view_factors(key_theta, robust):
    rng = np.random.default_rng(hash((key_theta, robust)) % 2**32)
    _, uv, p_t, theta, values = _scene(rng, KR6_R900_TABLE2, 0)
    skew = 0.7
    views = BoardViews(uv, p_t, key_X=X_KEY, key_T_base_target=BT_KEY, flange_keys=FLANGE, pixel_sigma=0.5,
                       theta=theta, skew=skew, key_theta=key_theta, robust=robust, robust_k=3.0)
    refs = [board_factor(u, p, X_KEY, k, BT_KEY, 0.5, theta, skew, key_theta, robust, 3.0)
            for u, p, k in zip(uv, p_t, FLANGE)]
    factors = [views.factor(i) for i in range(len(FLANGE))]
    # The factors in another order than built, at values that move one pose, then every variable
    for at in (values, _moved(values, rng, [FLANGE[2]]), _moved(values, rng, [X_KEY, BT_KEY, THETA_KEY])):
        for i in (2, 0, 3, 1):
            _same_factor(factors[i], refs[i], at)
            assert factors[i].noiseModel().equals(refs[i].noiseModel(), 0.0)
    assert np.count_nonzero(factors[1].unwhitenedError(values) == 0.0) >= 4  # the corners behind the camera


def test_board_views_jacobians():
    rng = np.random.default_rng(5)
    _, uv, p_t, theta, values = _scene(rng, KR6_R900_TABLE2, 0)
    views = BoardViews(uv, p_t, key_X=X_KEY, key_T_base_target=BT_KEY, flange_keys=FLANGE, pixel_sigma=0.5,
                       theta=theta, skew=0.3, key_theta=THETA_KEY)
    for i in (1, 3):
        assert_jacobians_match(views.factor(i), values)


@pytest.mark.parametrize("robot", [KR6_R900_TABLE2, PANDA], ids=["kr6_table2", "panda_modified"])
@pytest.mark.parametrize("with_c", [False, True])
def test_flange_poses_are_the_per_view_factors(robot, with_c):
    rng = np.random.default_rng(7 + with_c)
    params = tuple(range(1, robot.n_params, 2))
    q, _, _, _, values = _scene(rng, robot, len(params))
    key_c = C_KEY if with_c else None
    poses = FlangePoses(robot, q, 1e-4, FLANGE, key_c, params)
    refs = [robot_pose_factor(robot, qi, 1e-4, k, key_c, params) for qi, k in zip(q, FLANGE)]
    factors = [poses.factor(i) for i in range(len(FLANGE))]
    for at in (values, _moved(values, rng, [C_KEY]), _moved(values, rng, [FLANGE[0], FLANGE[3]])):
        for i in (3, 1, 0, 2):
            _same_factor(factors[i], refs[i], at)
            np.testing.assert_allclose(factors[i].noiseModel().covariance(), refs[i].noiseModel().covariance(),
                                       rtol=1e-10, atol=1e-24)
    assert_jacobians_match(factors[2], values)


def test_solve_of_a_board_log_loads_no_numba(tmp_path):
    """The whole process, as a user runs it: numba, scipy and zenoh stay unloaded (their imports were ~0.5 s)."""
    from eyesync.clients.simfiles import write_simulation
    from eyesync.simdata.board import BoardScenario, simulate_board

    log = write_simulation(simulate_board(BoardScenario(robot="table2", n_views=6, seed=3)), tmp_path / "b.mcap")[0]
    code = ("import sys, json; from eyesync.clients.cli import main; rc = main(sys.argv[1:]); "
            "print(json.dumps({'rc': rc, 'modules': sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numba', 'zenoh', 'scipy', 'gtsam'))}))")
    r = subprocess.run([sys.executable, "-c", code, "solve", str(log), "--out", str(tmp_path / "out"), "--quiet"],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["rc"] == 0 and (tmp_path / "out" / "b.json").is_file()
    loaded = out["modules"]
    assert not [m for m in loaded if m.split(".")[0] in ("numba", "zenoh", "scipy")], loaded
    assert "gtsam" in loaded  # the check sees the modules


def test_cli_copy_of_the_default_endpoint():
    from eyesync.clients.cli import ZENOH_DEFAULT_ENDPOINT
    from eyesync.service.zenoh_io import DEFAULT_ENDPOINT

    assert ZENOH_DEFAULT_ENDPOINT == DEFAULT_ENDPOINT  # the CLI's own copy: --help and solve load no zenoh
