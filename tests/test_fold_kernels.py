"""The live fold's kernels (factors/kernels/fold.py) against their numpy references, to 1e-10."""

import dataclasses

import numpy as np
import pytest

from eyesync.factors.camera import undistort
from eyesync.factors.errors import EyesyncError
from eyesync.factors.kinematics import KR6_R900_NOMINAL
from eyesync.factors.robots import robot_by_name
from eyesync.service.line_problem import _line_points, _pixels_per_metre, line_images_from, line_points_at
from eyesync.service.line_system import LineState, LineSystem
from eyesync.service.messages import LineDetection
from test_kernels import PARAMS, TOL, _close, _joints, _scene

THETA = np.array([640.0, 645.0, 321.0, 238.0, -0.12, 0.06, 1.1e-3, -6e-4, 0.015])


@pytest.mark.parametrize("n_theta,skew", [(8, 0.0), (9, 0.7)])
def test_undistort_kernels_equal_opencv_and_numpy(n_theta, skew):
    from eyesync.factors.kernels.fold import undistort_points

    rng = np.random.default_rng(n_theta)
    theta = THETA[:n_theta]
    uv = np.column_stack([rng.uniform(0, 640, 200), rng.uniform(0, 480, 200)])
    uv[:4] = [[0, 0], [639, 0], [0, 479], [639, 479]]  # the corners: the most distortion
    dist = np.zeros(5)
    dist[:n_theta - 4] = theta[4:]
    got = undistort_points(uv[:, 0].copy(), uv[:, 1].copy(), *theta[:4], skew, dist, 50, 1e-14)
    xy = undistort(theta, skew, uv)
    _close(got, xy)
    # and the rays' derivative with the intrinsics (refined ones)
    from eyesync.factors.camera import undistort_jacobian
    from eyesync.factors.kernels.fold import undistort_jacobian as kernel

    _close(kernel(theta, skew, np.column_stack([xy, np.ones(len(xy))])), undistort_jacobian(theta, skew, xy))


def _frames(rng, joints, robot, n_img=5, per=24):
    """Line detections over the joint states' middle (a gross outlier in the second), and a plane they see."""
    stamps, positions = joints
    T = robot.fk(positions[len(stamps) // 2])
    plane_n = T[:3, 2] + rng.normal(0, 0.05, 3)
    v = np.linspace(20, 460, per)
    dets = []
    for i, t in enumerate(np.sort(rng.uniform(stamps[20], stamps[-20], n_img))):
        u = 320 + 60 * np.sin(v / 150 + i) + rng.normal(0, 0.3, per)
        if i == 1:
            u[7] += 40.0
        dets.append(LineDetection(float(t), i, np.column_stack([u, v])))
    plane_n /= np.linalg.norm(plane_n)
    return dets, plane_n, plane_n @ (T[:3, 3] + 0.4 * T[:3, 2])


@pytest.mark.parametrize("name,with_c", [("kr6_r900", True), ("kr6_r900", False), ("panda", True)])
def test_frame_points_kernel_equals_numpy(name, with_c):
    """line_points_at in one kernel (outliers, undistortion, exposure poses, rays met with the plane)."""
    from eyesync.factors.line_curve import PlaneFrame

    robot = robot_by_name(name)
    rng = np.random.default_rng(len(name) + with_c)
    stamps, positions = _joints(rng)
    positions = np.column_stack([positions, positions[:, :robot.n_joints - 6]])
    dets, n, offset = _frames(rng, (stamps, positions), robot)
    params = tuple(sorted(rng.choice(robot.n_params, 5, replace=False)))
    c = rng.normal(0, 1e-3, len(params)) if with_c else None
    X = np.eye(4)
    X[:3, 3] = [0.03, -0.01, 0.08]
    system = LineSystem(robot=robot, params=params, plane=PlaneFrame.from_plane(n, offset), pixel_sigma=0.3,
                        joint_sigma=2e-5, joints=(stamps, positions))
    for frames in (dets[1:2], dets):  # one frame (the live fold) and several
        got = line_points_at(frames, system, X, 0.004, c, THETA, 0.5, 4.0)
        ref = _line_points(frames, robot, params, c, system.joints, X, 0.004, THETA, 0.5, system.plane, 4.0)
        assert ref.bad.sum() == 1
        for f in dataclasses.fields(ref):
            g, r = getattr(got, f.name), getattr(ref, f.name)
            for a, b in zip(g, r) if f.name == "flange" else [(g, r)]:
                if b.dtype.kind in "bi":
                    np.testing.assert_array_equal(a, b)
                else:
                    _close(a, b)
    late = dataclasses.replace(dets[-1], stamp=float(stamps[-1]))
    with pytest.raises(EyesyncError, match="outside the joint states"):
        line_points_at([late], system, X, 0.004, c, THETA, 0.5, 4.0)
    with pytest.raises(EyesyncError, match="outside the joint states"):
        _line_points([late], robot, params, c, system.joints, X, 0.004, THETA, 0.5, system.plane, 4.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_curve_foot_and_pixels_per_metre_kernels_equal_numpy(seed):
    rng = np.random.default_rng(seed)
    images, joints, plane, curve, st = _scene(rng)
    p2 = np.array(curve.xy[rng.integers(0, len(curve.s), 60)]) + rng.normal(0, 2e-3, (60, 2))
    p2[:3] = curve.xy[0] - [0.01, 0.0], curve.xy[-1] + [0.01, 0.0], curve.xy[len(curve.s) // 2]  # ends: clamped
    s0 = curve.foot(p2, compiled=False)[0]
    for guess in (None, s0 + rng.normal(0, 2e-3, len(s0))):
        got, ref = curve.foot(p2, guess), curve.foot(p2, guess, compiled=False)
        for g, r in zip(got, ref):
            _close(g, r)
    # The px per metre of reconstructed points, at the foot points of their in-plane coordinates
    system = LineSystem(robot=KR6_R900_NOMINAL, params=PARAMS, plane=plane, pixel_sigma=0.3, joint_sigma=2e-5,
                        joints=joints)
    dets, _, _ = _frames(rng, joints, KR6_R900_NOMINAL)
    pts = line_points_at(dets, system, st.X, st.dt, st.c, THETA, 0.0, 4.0)
    foot = curve.foot(plane.to_2d(pts.p), compiled=False)
    _close(_pixels_per_metre(THETA, plane, curve, pts, foot, compiled=True),
           _pixels_per_metre(THETA, plane, curve, pts, foot))
    got, _ = line_images_from(pts, plane, curve, THETA, 0.0, refine_intrinsics=True)
    ref, _ = line_images_from(pts, plane, curve, THETA, 0.0, refine_intrinsics=True, compiled=False)
    for f in dataclasses.fields(ref):
        _close(getattr(got, f.name), getattr(ref, f.name))


@pytest.mark.parametrize("seed,robust,theta,n_img", [(0, "huber", False, 1), (1, "cauchy", True, 1),
                                                     (2, "none", True, 6), (3, "huber", False, 3)])
def test_frame_normal_kernel_equals_numpy(seed, robust, theta, n_img, monkeypatch):
    """A fold's first evaluation (foot points seeded) in one kernel: the blocks, and what it leaves cached."""
    rng = np.random.default_rng(seed)
    images, joints, plane, curve, st = _scene(rng, n_img=n_img, per=30, theta=theta)
    systems = [LineSystem(images=images, joints=joints, robot=KR6_R900_NOMINAL, params=PARAMS, plane=plane,
                          curve=curve, pixel_sigma=0.3, joint_sigma=2e-5, robust=robust, robust_k=1.5,
                          compiled=compiled) for compiled in (True, True, False)]
    fused, generic, ref = systems
    generic.evaluate(st, jacobians=False)  # the foot points from a search, as a fold finds them first
    s0 = generic._s_cache[0] + rng.normal(0, 1e-4, images.rays.shape[0])
    for sy in systems:
        sy._s_cache.clear()
        sy._noise.clear()
        sy.seed_foot_points(s0)
    import eyesync.service.line_system as line_system

    def not_here(*args, **kwargs):
        raise AssertionError("the fold's first evaluation went through line_residuals")

    with monkeypatch.context() as m:  # the fused kernel alone, no per-chunk line_residuals
        m.setattr(line_system, "line_residuals", not_here)
        out = [fused.evaluate(st)]
    out += [generic.evaluate(st), ref.evaluate(st)]
    for got in out[:2]:
        assert got.chi2 == pytest.approx(out[2].chi2, rel=TOL)
        for name in ("H_cal", "H_cal_w", "H_w", "eta_cal", "eta_w"):
            _close(getattr(got, name), getattr(out[2], name))
    np.testing.assert_array_equal(out[0].H_cal, out[0].H_cal.T)
    # What the next evaluations hold fixed is what the other paths keep
    _close(fused._s_cache[0], ref._s_cache[0])
    for g, r in zip(fused._noise[0], ref._noise[0]):
        _close(g, r)
    st2 = dataclasses.replace(st, dz=st.dz + 1e-3, coefs=st.coefs + 1e-4)
    again, ref2 = fused.evaluate(st2), ref.evaluate(st2)
    assert again.chi2 == pytest.approx(ref2.chi2, rel=TOL)
    _close(again.H_cal, ref2.H_cal)


def _counted(fold_in_one_call, calls: list):
    """``IncrementalLine._fold_in_one_call`` that appends to ``calls`` whether it folded (None: left to the chain)."""
    def counted(dets, joints):
        got = fold_in_one_call(dets, joints)
        calls.append(got is not None)
        return got

    return counted


@pytest.mark.parametrize("intrinsics_sigma", [None, {"f": 5.0, "c": 5.0, "dist": 0.01}])
def test_fold_kernels_equal_numpy_end_to_end(intrinsics_sigma):
    """Frames folded live from the board solution (the first starts the curve, the others continue it), with
    the intrinsics held or refined: the compiled fold and the numpy references give the same normal equations."""
    import json

    from eyesync.service.estimator import Estimator
    from eyesync.service.incremental import IncrementalLine
    from eyesync.service.messages import parse
    from eyesync.simdata.line import LineScenario, simulate_line

    log = simulate_line(LineScenario(seed=4, line_length=0.6, laps=1, n_board_views=8,
                                     intrinsics_sigma=intrinsics_sigma)).messages
    lines = [i for i, (t, _, _) in enumerate(log) if t == "camera/line"]
    est = Estimator()
    for topic, _, payload in log[:lines[0]]:
        est.add(topic, json.dumps(payload).encode())
    est.solve()
    for topic, _, payload in log[lines[0]:]:
        if topic == "joint_states":
            est.add(topic, json.dumps(payload).encode())
    joints = (est.joints.stamps, est.joints.positions)
    dets = [parse(t, json.dumps(p).encode()) for t, _, p in log[lines[0]:lines[40] + 1] if t == "camera/line"]
    anchor = est.last_line_anchor
    assert (anchor.state.theta is not None) == (intrinsics_sigma is not None)
    from eyesync.factors.kernels import frame_fold

    frame_fold.prepare()
    lives, one_calls = [], []
    for compiled, one_call in ((True, True), (True, False), (False, False)):  # one call, the chain, numpy
        system = dataclasses.replace(anchor.system, compiled=compiled)
        live = IncrementalLine(dataclasses.replace(anchor, system=system))
        live.one_call = one_call
        live._fold_in_one_call = _counted(live._fold_in_one_call, one_calls)
        for d in dets:
            live.fold([d], joints)
        lives.append(live)
    assert one_calls == [True] * (len(dets) - 1)  # the first frame starts the curve (the chain); the rest, one call
    ref = lives[-1]
    for got in lives[:-1]:
        assert got.frames == ref.frames == len(dets) and got.curve.n_coefficients == ref.curve.n_coefficients
        for name in ("H", "eta", "info", "coefs"):
            _close(getattr(got, name), getattr(ref, name))
