"""The compiled kernels (factors/kernels/) against their numpy references, to 1e-10, on random inputs."""

import gtsam
import numpy as np
import pytest

from eyesync.factors.exposure import smooth_joints
from eyesync.factors.kinematics import KR6_R900_NOMINAL
from eyesync.factors.line_curve import PlaneFrame, ReferenceCurve, image_outliers
from eyesync.factors.line_factor import LineImages, line_residuals
from eyesync.service.line_system import LineState, LineSystem

PARAMS = (2, 3) + tuple(range(4, 20))
TOL = 1e-10


def _close(a, b, tol=TOL):
    """Equal to ``tol`` relative to the larger array's scale (rounding of sums in another order)."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    scale = max(np.abs(b).max(initial=0.0), 1e-300)
    np.testing.assert_allclose(a, b, rtol=0, atol=tol * scale)


def _joints(rng, K=120, dt=0.004):
    stamps = np.cumsum(rng.uniform(0.8, 1.2, K) * dt)  # jittered samples
    q0 = rng.uniform(-1, 1, 6) + np.array([0.0, 1.2, -1.5, 0.0, -1.1, 0.0])
    positions = q0 + np.outer(stamps, rng.uniform(-0.3, 0.3, 6)) + 0.01 * np.sin(stamps[:, None] * 20)
    return stamps, positions + rng.normal(0, 1e-5, positions.shape)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smooth_joints_kernel_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    stamps, positions = _joints(rng)
    t = np.sort(rng.uniform(stamps[0], stamps[-1], 40))  # the ends too: windows shifted inside the stream
    t[0], t[-1] = stamps[0], stamps[-1]
    got = smooth_joints(stamps, positions, t)
    ref = smooth_joints(stamps, positions, t, compiled=False)
    for g, r in zip(got, ref):
        _close(g, r)
    np.testing.assert_array_equal(got[2], ref[2])


@pytest.mark.parametrize("name", ["kr6_r900", "panda"])  # standard DH; modified DH with 7 joints and T_last_flange
def test_exposure_flange_poses_kernel_equals_numpy(name):
    from eyesync.factors.exposure import exposure_flange_poses
    from eyesync.factors.robots import robot_by_name

    robot = robot_by_name(name)
    rng = np.random.default_rng(5)
    stamps, positions = _joints(rng)
    positions = np.column_stack([positions, positions[:, :robot.n_joints - 6]])  # n joints
    t = np.sort(rng.uniform(stamps[0], stamps[-1], 25))
    params = tuple(sorted(rng.choice(robot.n_params, 6, replace=False)))
    for c in (None, rng.normal(0, 1e-3, len(params))):
        got = exposure_flange_poses(robot, stamps, positions, t, params, c)
        ref = exposure_flange_poses(robot, stamps, positions, t, params, c, compiled=False)
        for g, r in zip(got, ref):
            _close(g, r)


def _scene(rng, n_img=12, per=15, theta=False):
    stamps, positions = _joints(rng)
    q0 = positions[len(stamps) // 2]
    X = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(0, 0.05, 2), 3.1), rng.normal(0, 0.03, 3)).matrix()
    T = KR6_R900_NOMINAL.fk(q0) @ X
    n = T[:3, 2] + rng.normal(0, 0.05, 3)
    plane = PlaneFrame.from_plane(n, n @ (T[:3, 3] + 0.3 * T[:3, 2]))
    rays = np.column_stack([rng.uniform(-0.05, 0.05, n_img * per),
                            np.tile(np.linspace(-0.15, 0.15, per), n_img), np.ones(n_img * per)])
    p2 = plane.to_2d(T[:3, 3] + 0.3 * (rays @ T[:3, :3].T))
    lo, hi = p2.min(axis=0) - 0.1, p2.max(axis=0) + 0.1
    poly = np.column_stack([np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60)])
    poly[:, 1] += 0.02 * np.sin(poly[:, 0] * 10)
    curve = ReferenceCurve.from_polyline(poly)
    cam_stamps = np.sort(rng.uniform(stamps[15], stamps[-15], n_img))
    extra = (None, None)
    if theta:
        n_th = 8
        extra = (rng.normal(0, 1e-4, (n_img * per, 2, n_th)), rng.normal(0, 1, n_th))
    images = LineImages(rays, np.repeat(np.arange(n_img), per), cam_stamps, rng.uniform(5e3, 1.2e4, n_img * per),
                        rng.uniform(-0.33, -0.27, n_img * per), *extra)
    coefs = 1e-3 * rng.normal(size=curve.n_coefficients)
    state = LineState(X, 0.004 * rng.uniform(-1, 1), 0.04 * rng.uniform(-1, 1), 0.005 * rng.uniform(-1, 1),
                      rng.normal(0, 1e-3, len(PARAMS)), coefs,
                      None if not theta else images.theta0 + rng.normal(0, 1e-2, 8))
    return images, (stamps, positions), plane, curve, state


@pytest.mark.parametrize("seed,robust,theta,guess", [(0, "none", False, False), (1, "huber", True, True),
                                                      (2, "cauchy", False, True), (3, "huber", True, False)])
def test_line_residuals_kernel_equals_numpy(seed, robust, theta, guess):
    rng = np.random.default_rng(seed)
    images, joints, plane, curve, st = _scene(rng, theta=theta)
    kw = dict(params=PARAMS, plane=plane, curve=curve, X=st.X, dt=st.dt, dz=st.dz, da=st.da, c=st.c,
              coefs=st.coefs, pixel_sigma=0.3, robust=robust, robust_k=1.5, theta=st.theta)
    if guess:  # the foot-point search from a previous evaluation's arc lengths, a little off
        s0 = line_residuals(images, joints, KR6_R900_NOMINAL, **kw, compiled=False).s
        kw["s_guess"] = s0 + rng.normal(0, 1e-3, len(s0))
    for jac in (False, True):
        got = line_residuals(images, joints, KR6_R900_NOMINAL, **kw, jacobians=jac)
        ref = line_residuals(images, joints, KR6_R900_NOMINAL, **kw, jacobians=jac, compiled=False)
        for name in ("e", "robust_w", "s") + (("J_cal", "J_coef", "de_pose", "J_q", "w2") if jac else ()):
            _close(getattr(got, name), getattr(ref, name))
        if jac:
            np.testing.assert_array_equal(got.coef_idx, ref.coef_idx)
    if robust != "none":  # the robust kernel did weigh some points down
        assert got.robust_w.min() < 0.9


@pytest.mark.parametrize("seed,n_img,chunk", [(0, 6, 2000), (1, 12, 5), (2, 30, 2000)])
def test_normal_equations_kernel_equals_numpy(seed, n_img, chunk):
    """The live path (<= 8 images a chunk: slices) and the batch path (scatter by bincount), joint noise on."""
    rng = np.random.default_rng(seed)
    images, joints, plane, curve, st = _scene(rng, n_img=n_img, theta=seed == 1)
    out = []
    for compiled in (True, False):
        system = LineSystem(images=images, joints=joints, robot=KR6_R900_NOMINAL, params=PARAMS, plane=plane,
                            curve=curve, pixel_sigma=0.3, joint_sigma=2e-5, robust="huber", robust_k=1.5,
                            chunk_images=chunk, compiled=compiled)
        out.append((system.evaluate(st), system.evaluate(st, jacobians=False)))
    (got, got_chi2), (ref, ref_chi2) = out
    assert got.chi2 == pytest.approx(ref.chi2, rel=TOL)
    assert got_chi2.chi2 == pytest.approx(ref_chi2.chi2, rel=TOL)
    for name in ("H_cal", "H_cal_w", "H_w", "eta_cal", "eta_w"):
        _close(getattr(got, name), getattr(ref, name))
    np.testing.assert_array_equal(got.H_cal, got.H_cal.T)


def test_normal_equations_without_joint_noise():
    rng = np.random.default_rng(4)
    images, joints, plane, curve, st = _scene(rng, n_img=10)
    res = [LineSystem(images=images, joints=joints, robot=KR6_R900_NOMINAL, params=PARAMS, plane=plane, curve=curve,
                      pixel_sigma=0.5, joint_sigma=0.0, robust="none", compiled=c).evaluate(st) for c in (True, False)]
    assert res[0].chi2 == pytest.approx(res[1].chi2, rel=TOL)
    for name in ("H_cal", "H_cal_w", "H_w", "eta_cal", "eta_w"):
        _close(getattr(res[0], name), getattr(res[1], name))


@pytest.mark.parametrize("seed,robust,n_theta,with_c", [(0, "none", 8, False), (1, "huber", 9, True),
                                                         (2, "cauchy", 8, True)])
def test_moving_board_kernel_equals_numpy(seed, robust, n_theta, with_c):
    from eyesync.factors.moving_board_factor import moving_board_residual

    rng = np.random.default_rng(seed)
    stamps, positions = _joints(rng)
    q = positions[60]
    X = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(0, 0.05, 3)), rng.normal(0, 0.05, 3))
    T_bc = KR6_R900_NOMINAL.fk(q) @ X.matrix()
    # A board 0.4 m in front of the camera, tilted; its corners' pixels off by up to a few px.
    T_ct = gtsam.Pose3(gtsam.Rot3.RzRyRx(*rng.normal(0, 0.3, 3)), np.array([-0.1, -0.08, 0.4]))
    T_bt = gtsam.Pose3(T_bc @ T_ct.matrix())
    p_target = np.column_stack([rng.uniform(0, 0.2, 30), rng.uniform(0, 0.15, 30), np.zeros(30)])
    theta = np.array([900.0, 905.0, 640.0, 480.0, -0.1, 0.05, 1e-3, -1e-3, 0.01][:n_theta])
    uv = rng.uniform(0, 1000, (30, 2))
    params = (4, 8, 12, 16)
    c = rng.normal(0, 1e-3, 4) if with_c else None
    kw = dict(stamp=float(stamps[60]), robot=KR6_R900_NOMINAL, params=params if with_c else (), X=X,
              T_base_target=T_bt, dt=0.003, c=c, theta=theta, skew=0.4, pixel_sigma=0.5, robust=robust,
              robust_k=2.0, jacobians=True)
    e, H = moving_board_residual(uv, p_target, (stamps, positions), **kw)
    e0, H0 = moving_board_residual(uv, p_target, (stamps, positions), **kw, compiled=False)
    _close(e, e0)
    assert set(H) == set(H0)
    for k in H0:
        _close(H[k], H0[k])
    e1, _ = moving_board_residual(uv, p_target, (stamps, positions), **{**kw, "jacobians": False})
    _close(e1, e0)


def test_a_new_process_loads_the_cached_kernels_ahead_of_their_first_call():
    """After the kernels above ran (and cached their code), a fresh process loads them without inputs."""
    import subprocess
    import sys

    code = ("from eyesync.factors.kernels import load_cached\n"
            "from eyesync.factors.kernels.line import line_eval\n"
            "n = load_cached()\n"
            "print(n, len(line_eval.overloads), load_cached())\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    n, line_overloads, again = map(int, r.stdout.split())
    assert n >= 1 and line_overloads >= 1  # the line kernel ran in this test module: its code is in the cache
    assert again == 0  # loaded once


@pytest.mark.parametrize("seed,n_img", [(0, 1), (1, 40)])
def test_image_outliers_kernel_equals_numpy(seed, n_img):
    """Smooth lines with 2 % gross outliers (and one image too short to judge): the same mask both ways."""
    rng = np.random.default_rng(seed)
    counts = rng.integers(20, 31, n_img)
    if n_img > 1:
        counts[3] = 4  # fewer than degree + 3 points: left alone
    image = np.repeat(np.arange(n_img), counts)
    v = np.concatenate([np.sort(rng.uniform(0, 720, c)) for c in counts])
    u = 640 + rng.normal(0, 50, n_img)[image] + 1e-4 * (v - 360) ** 2 + rng.normal(0, 0.3, len(v))
    hit = rng.random(len(v)) < 0.02
    u[hit] += rng.choice([-1, 1], hit.sum()) * rng.uniform(20, 80, hit.sum())
    uv = np.column_stack([u, v])
    got = image_outliers(uv, image, n_img, 8.0)
    ref = image_outliers(uv, image, n_img, 8.0, compiled=False)
    np.testing.assert_array_equal(got, ref)
    judged = np.repeat(counts >= 6, counts)
    np.testing.assert_array_equal(got, hit & judged)


def _banded_system(rng, c: int, K: int, b: int):
    """A positive definite ``A`` over [cal (c), coefs (K)] whose coefficient block has half-bandwidth ``b``,
    its rows scaled over six decades, split into two parts as the live fold holds it (info + H)."""
    n = c + K
    J = np.zeros((4 * n, n))
    for r in range(4 * n):
        i = rng.integers(0, K - b)
        J[r, c + i:c + i + b + 1] = rng.normal(size=b + 1)
        J[r, :c] = 0.3 * rng.normal(size=c)
    scale = 10.0 ** rng.uniform(-3, 3, n)
    A = (J.T @ J + 1e-3 * np.eye(n)) * np.outer(scale, scale)
    info = 0.4 * A
    return A, info, A - info, rng.normal(size=n) * scale


@pytest.mark.parametrize("c,K,b", [(9, 53, 9), (12, 250, 8), (9, 12, 3)])
def test_arrow_step_equals_the_dense_scaled_cholesky(c, K, b):
    """The live estimate's banded step and calibration covariance against ``scaled_cholesky`` (the dense path)."""
    from eyesync.factors.gaussian import scaled_cholesky
    from eyesync.factors.kernels.arrow import arrow_step

    A, info, H, eta = _banded_system(np.random.default_rng(K), c, K, b)
    H[c:, :c] = 7.0  # the block below left is not maintained by the live fold: it must not be read
    ok, x, cov = arrow_step(info, H, eta, c, b, 9)
    f = scaled_cholesky(A)
    assert ok
    _close(x, f.solve(eta))
    _close(cov, f.leading_covariance(9))


def test_arrow_step_says_when_the_system_is_not_positive_definite():
    from eyesync.factors.kernels.arrow import arrow_step

    A, info, H, eta = _banded_system(np.random.default_rng(1), 9, 20, 3)
    for i in (4, 15):  # a calibration unknown, then a coefficient, without information
        bad = info.copy()
        bad[i, :] = bad[:, i] = 0.0
        H0 = H.copy()
        H0[i, :] = H0[:, i] = 0.0
        ok, _, _ = arrow_step(bad, H0, eta, 9, 3, 9)
        assert not ok


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("at_end", [True, False])
def test_reference_continuation_kernel_equals_numpy(seed, at_end):
    rng = np.random.default_rng(seed)
    u = np.linspace(0.0, rng.uniform(0.1, 0.4), 150)
    curve = ReferenceCurve.from_polyline(np.column_stack([u, rng.uniform(0.01, 0.05) * np.sin(5 * u)]))
    a = rng.uniform(-3.0, 3.0)  # a bend of radius >= 0.17 m, zero with zero slope at the end
    bend = lambda t: a * t**2  # noqa: E731
    for length in (0.004, 0.03, 0.07):
        got, shift = curve.continued(at_end, length, bend)
        ref, shift_ref = curve.continued(at_end, length, bend, compiled=False)
        assert shift == shift_ref and got.n_coefficients == ref.n_coefficients
        for name in ("xy", "s", "tangent", "normal", "seg_tangent"):
            _close(getattr(got, name), getattr(ref, name), 1e-12)
