"""Line residuals: numerical Jacobians, joint-noise direction, and the Woodbury normal equations."""

import gtsam
import numpy as np
import pytest

from eyesync.factors.kinematics import KR6_R900_NOMINAL
from eyesync.factors.line_curve import PlaneFrame, ReferenceCurve
from eyesync.factors.line_factor import LineImages, line_residuals
from eyesync.service.line_system import LineState, LineSystem

PARAMS = (2, 3) + tuple(range(4, 20))


@pytest.fixture
def scene():
    rng = np.random.default_rng(0)
    stamps = np.arange(0.0, 0.2, 0.004)
    q0 = np.array([0.3, 1.2, -1.5, 0.2, -1.1, 2.0])
    positions = q0 + np.outer(stamps, [0.1, -0.2, 0.15, 0.3, -0.1, 0.2]) + 0.01 * np.sin(stamps[:, None] * 20)
    X = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.02, 0.03, 3.1), np.array([0.045, -0.012, -0.088])).matrix()
    T = KR6_R900_NOMINAL.fk(q0) @ X
    n = T[:3, 2]
    plane = PlaneFrame.from_plane(n, n @ (T[:3, 3] + 0.3 * n))
    n_img, per = 4, 12
    rays = np.column_stack([rng.uniform(-0.05, 0.05, n_img * per), np.tile(np.linspace(-0.15, 0.15, per), n_img),
                            np.ones(n_img * per)])
    p = T[:3, 3] + 0.3 * (rays @ T[:3, :3].T)
    p2 = plane.to_2d(p)
    lo, hi = p2.min(axis=0) - 0.1, p2.max(axis=0) + 0.1
    poly = np.column_stack([np.linspace(lo[0], hi[0], 60), np.linspace(lo[1], hi[1], 60)])
    poly[:, 1] += 0.02 * np.sin(poly[:, 0] * 10)
    curve = ReferenceCurve.from_polyline(poly)
    # Stamps off the joint samples: the smoothing window shifts (a jump) when an exposure crosses one.
    images = LineImages(rays, np.repeat(np.arange(n_img), per), np.array([0.0513, 0.0807, 0.1109, 0.1391]),
                        rng.uniform(5e3, 1.2e4, n_img * per), rng.uniform(-0.33, -0.27, n_img * per))
    coefs = 1e-3 * np.sin(np.arange(curve.n_coefficients))
    state = LineState(X, 0.012, 0.04, 0.005, np.linspace(-1e-3, 1e-3, len(PARAMS)), coefs)
    return images, (stamps, positions), plane, curve, state


def _eval(scene, st, **kw):
    images, joints, plane, curve, _ = scene
    return line_residuals(images, joints, KR6_R900_NOMINAL, params=PARAMS, plane=plane, curve=curve, X=st.X,
                          dt=st.dt, dz=st.dz, da=st.da, c=st.c, coefs=st.coefs, **kw)


def _perturbed(st, which, j, eps):
    X, dt, dz, da, c, w = st.X, st.dt, st.dz, st.da, st.c.copy(), st.coefs.copy()
    if which == "X":
        xi = np.zeros(6)
        xi[j] = eps
        X = X @ gtsam.Pose3.Expmap(xi).matrix()
    elif which == "dt":
        dt += eps
    elif which == "dz":
        dz += eps
    elif which == "da":
        da += eps
    elif which == "c":
        c[j] += eps
    else:
        w[j] += eps
    return LineState(X, dt, dz, da, c, w)


def test_line_residual_jacobians(scene):
    st = scene[4]
    ev = _eval(scene, st, jacobians=True)
    eps = 1e-7
    cols = [("X", j) for j in range(6)] + [("dt", 0), ("dz", 0), ("da", 0)] + [("c", j) for j in range(len(PARAMS))]
    for col, (which, j) in enumerate(cols):
        num = (_eval(scene, _perturbed(st, which, j, eps)).e - _eval(scene, _perturbed(st, which, j, -eps)).e) / (2 * eps)
        np.testing.assert_allclose(ev.J_cal[:, col], num, rtol=1e-4, atol=1e-3 * max(1.0, np.abs(num).max()) * 1e-3,
                                   err_msg=f"{which}[{j}]")
    K = len(st.coefs)
    dense = np.zeros((len(ev.e), K))
    for a in range(4):
        np.add.at(dense, (np.arange(len(ev.e)), ev.coef_idx[:, a]), ev.J_coef[:, a])
    for j in range(K):
        num = (_eval(scene, _perturbed(st, "w", j, eps)).e - _eval(scene, _perturbed(st, "w", j, -eps)).e) / (2 * eps)
        np.testing.assert_allclose(dense[:, j], num, rtol=1e-5, atol=1e-4)


def test_joint_noise_direction(scene):
    images, (stamps, positions), plane, curve, st = scene
    ev = _eval(scene, st, jacobians=True)
    eps = 1e-7
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        plus = _eval((images, (stamps, positions + dq), plane, curve, st), st).e
        minus = _eval((images, (stamps, positions - dq), plane, curve, st), st).e
        U = np.einsum("pi,pij->pj", ev.de_pose, ev.J_q[images.image])
        np.testing.assert_allclose(U[:, j], (plus - minus) / (2 * eps), rtol=1e-4, atol=1e-2)


def test_normal_equations_equal_brute_force(scene):
    images, joints, plane, curve, st = scene
    sigma, sigma_q = 0.3, 2e-5
    system = LineSystem(images=images, joints=joints, robot=KR6_R900_NOMINAL, params=PARAMS, plane=plane,
                        curve=curve, pixel_sigma=sigma, joint_sigma=sigma_q, robust="none", chunk_images=3)  # two chunks: the chunk boundary is exercised
    got = system.evaluate(st)
    ev = _eval(scene, st, jacobians=True)
    K = curve.n_coefficients
    J = np.zeros((len(ev.e), ev.J_cal.shape[1] + K))
    J[:, :ev.J_cal.shape[1]] = ev.J_cal
    for a in range(4):
        np.add.at(J, (np.arange(len(ev.e)), ev.J_cal.shape[1] + ev.coef_idx[:, a]), ev.J_coef[:, a])
    H = np.zeros((J.shape[1], J.shape[1]))
    eta = np.zeros(J.shape[1])
    chi2 = 0.0
    for i in range(images.n_images):
        r = images.image == i
        U = ev.de_pose[r] @ ev.J_q[i]
        Sig = sigma**2 * np.eye(r.sum()) + sigma_q**2 * ev.w2[i] * U @ U.T
        Si = np.linalg.inv(Sig)
        H += J[r].T @ Si @ J[r]
        eta -= J[r].T @ Si @ ev.e[r]
        chi2 += ev.e[r] @ Si @ ev.e[r]
    n = ev.J_cal.shape[1]
    assert got.chi2 == pytest.approx(chi2, rel=1e-9)
    scale = np.abs(H).max()
    np.testing.assert_allclose(got.H_cal, H[:n, :n], atol=1e-9 * scale)
    np.testing.assert_allclose(got.H_cal_w, H[:n, n:], atol=1e-9 * scale)
    np.testing.assert_allclose(got.H_w, H[n:, n:], atol=1e-9 * scale)
    np.testing.assert_allclose(got.eta_cal, eta[:n], atol=1e-9 * np.abs(eta).max())
    np.testing.assert_allclose(got.eta_w, eta[n:], atol=1e-9 * np.abs(eta).max())


def test_intrinsics_columns_match_numerical_derivative(scene):
    """With ``drays_dtheta`` the rays follow the intrinsics: exactly undistorted pixels at theta0, first order off it."""
    from eyesync.factors.camera import project, undistort, undistort_jacobian

    images, joints, plane, curve, st = scene
    theta0 = np.array([2500.0, 2510.0, 690.0, 515.0, -0.08, 0.12, 1e-4, 1e-4])
    uv = project(theta0, 0.0, images.rays)[0]
    xy = undistort(theta0, 0.0, uv)
    np.testing.assert_allclose(xy, images.rays[:, :2], atol=1e-12)
    D = undistort_jacobian(theta0, 0.0, xy)
    eps = 1e-5
    for j in range(len(theta0)):  # the implicit derivative against undistorting again
        t = theta0.copy()
        t[j] += eps
        num = (undistort(t, 0.0, uv) - xy) / eps
        np.testing.assert_allclose(D[:, :, j], num, rtol=1e-3, atol=1e-9 / eps * 1e-3)
    imgs = LineImages(images.rays, images.image, images.stamps, images.k_px, images.height0, D, theta0)

    def ev(theta, jac=False):
        return _eval((imgs, joints, plane, curve, st), st, jacobians=jac, theta=theta)

    e0 = ev(theta0, True)
    np.testing.assert_allclose(e0.e, _eval(scene, st).e, atol=1e-12)  # at theta0 nothing changes
    n_cal = 9 + len(PARAMS)
    for j in range(len(theta0)):
        h = 1e-3 if j < 4 else 1e-6
        t1, t2 = theta0.copy(), theta0.copy()
        t1[j] += h
        t2[j] -= h
        num = (ev(t1).e - ev(t2).e) / (2 * h)
        np.testing.assert_allclose(e0.J_cal[:, n_cal + j], num, rtol=1e-4, atol=1e-4 * np.abs(num).max())


@pytest.mark.parametrize("at_end", [True, False])
def test_continued_reference_keeps_the_old_coefficients_meaning(at_end):
    """A reference continued past an end (live, on new line): old points keep their basis, shifted by whole knots."""
    u = np.linspace(0.0, 0.3, 200)
    curve = ReferenceCurve.from_polyline(np.column_stack([u, 0.05 * np.sin(4 * u)]))
    bend = lambda t: 2.0 * t**2  # noqa: E731 - a 0.25-m radius, zero with zero slope at the end
    longer, shift = curve.continued(at_end, 0.045, bend)
    assert longer.length >= curve.length + 0.045 - 1e-9
    assert shift == (0 if at_end else 3)  # 0.045 m before the start: three whole 2-cm knot spans
    # The old vertices, their tangents and arc lengths (moved by the shift) are unchanged ...
    old = slice(0, len(curve.s)) if at_end else slice(len(longer.s) - len(curve.s), None)
    np.testing.assert_allclose(longer.xy[old], curve.xy, atol=1e-15)
    np.testing.assert_allclose(longer.s[old] - shift * curve.knot_spacing, curve.s, atol=1e-12)
    # ... so are the basis functions of points on the old part, with indices moved by the shift.
    s = np.linspace(0.001, curve.length - 0.001, 50)
    i0, B0, _ = curve.basis(s)
    i1, B1, _ = longer.basis(s + shift * curve.knot_spacing)
    np.testing.assert_array_equal(i1, i0 + shift)
    np.testing.assert_allclose(B1, B0, atol=1e-12)
    # The continuation is smooth, evenly spaced in arc length, and follows the bend asked for.
    seg = np.linalg.norm(np.diff(longer.xy, axis=0), axis=1)
    np.testing.assert_allclose(seg, curve.s[1], rtol=2e-3)
    assert np.max(np.abs(np.diff(np.arctan2(longer.tangent[:, 1], longer.tangent[:, 0])))) < 0.01
    i = -1 if at_end else 0
    T = curve.tangent[i] * (1 if at_end else -1)
    far = longer.xy[i] - curve.xy[i]
    t = far @ T
    assert far @ np.array([-T[1], T[0]]) == pytest.approx(bend(t), rel=0.02)
