"""Interpolation of the flange pose at exposure: accuracy and derivatives."""

import gtsam
import numpy as np

from eyesync.factors.exposure import exposure_flange_poses, interpolate_joints
from eyesync.factors.kinematics import KR6_R900_NOMINAL


def _trajectory(t):
    """A smooth joint path (M, 6) with accelerations like a fast line-following arm."""
    t = np.asarray(t)[:, None]
    q0 = np.array([0.3, 1.2, -1.5, 0.2, -1.1, 2.0])
    return q0 + 0.4 * np.sin(2.0 * t + np.arange(6)) + 0.1 * t


def test_cubic_interpolation_error_far_below_sync_goal():
    stamps = np.arange(0.0, 2.0, 0.004)  # 250 Hz
    t = np.linspace(0.1, 1.9, 500)
    q, qdot, idx, w = interpolate_joints(stamps, _trajectory(stamps), t)
    err = np.abs(q - _trajectory(t)).max()
    # Pose error at 1 m lever over speed ~0.9 m/s -> equivalent time error.
    speed = 0.4 * 2.0
    assert err / speed < 2e-6  # < 2 us, against the 20 us goal of the synchronization issue
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose((w[:, :, None] * _trajectory(stamps)[idx]).sum(axis=1), q, atol=1e-12)


def test_interpolation_rate_is_derivative():
    stamps = np.arange(0.0, 1.0, 0.004)
    pos = _trajectory(stamps)
    t = np.array([0.2013, 0.5007, 0.7771])
    eps = 1e-7
    q_plus = interpolate_joints(stamps, pos, t + eps)[0]
    q_minus = interpolate_joints(stamps, pos, t - eps)[0]
    np.testing.assert_allclose(interpolate_joints(stamps, pos, t)[1], (q_plus - q_minus) / (2 * eps), rtol=1e-6)


def test_body_velocity_and_dh_jacobian():
    stamps = np.arange(0.0, 1.0, 0.004)
    pos = _trajectory(stamps)
    t = np.array([0.3011, 0.6502])
    params = (2, 3, 4, 9, 13)
    c = np.array([1e-4, -2e-4, 3e-4, 1e-4, -1e-4])
    T, V, J_c, _, _ = exposure_flange_poses(KR6_R900_NOMINAL, stamps, pos, t, params, c)
    eps = 1e-6
    Tp = exposure_flange_poses(KR6_R900_NOMINAL, stamps, pos, t + eps, params, c)[0]
    for m in range(len(t)):
        xi = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.solve(T[m], Tp[m]))) / eps
        np.testing.assert_allclose(xi, V[m], rtol=1e-4, atol=1e-6)
    for j in range(len(params)):
        dc = np.zeros(len(params))
        dc[j] = eps
        Tj = exposure_flange_poses(KR6_R900_NOMINAL, stamps, pos, t, params, c + dc)[0]
        for m in range(len(t)):
            xi = gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.solve(T[m], Tj[m]))) / eps
            np.testing.assert_allclose(xi, J_c[m, :, j], rtol=1e-4, atol=1e-6)


def test_smoothing_fit_accurate_and_phase_independent_noise():
    from eyesync.factors.exposure import smooth_joints

    stamps = np.arange(0.0, 2.0, 0.004)
    t = np.linspace(0.1, 1.9, 400)
    q, qdot, idx, w = smooth_joints(stamps, _trajectory(stamps), t)
    assert np.abs(q - _trajectory(t)).max() / (0.4 * 2.0) < 2e-6
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-10)
    # Noise variance across one sampling interval: nearly flat (a Hermite spline's varies ~2x).
    phases = 0.5 + np.linspace(0.0, 0.004, 9, endpoint=False)
    w2_smooth = (smooth_joints(stamps, _trajectory(stamps), phases)[3] ** 2).sum(axis=1)
    w2_cubic = (interpolate_joints(stamps, _trajectory(stamps), phases)[3] ** 2).sum(axis=1)
    assert np.ptp(w2_smooth) / w2_smooth.mean() < 0.15
    assert np.ptp(w2_cubic) / w2_cubic.mean() > 0.3


def test_the_exposure_fit_spans_the_same_time_at_any_joint_rate():
    """+-20 ms of samples (at least 5): at 1 kHz five samples were 5 ms, and dt came out ~3.5 of its sigmas
    off on 1-minute logs (docs/benchmarks.md, "dt at 1 kHz")."""
    from eyesync.factors.exposure import fit_half_window, smooth_joints

    rng = np.random.default_rng(0)
    for rate, half in ((125.0, 5), (250.0, 5), (500.0, 10), (1000.0, 20), (2000.0, 40)):
        stamps = np.arange(0.0, 1.0, 1.0 / rate)
        assert fit_half_window(stamps) == half, rate
        q = np.column_stack([np.sin(stamps + j) for j in range(6)]) + rng.normal(0, 2e-5, (len(stamps), 6))
        _, qdot, idx, _ = smooth_joints(stamps, q, np.array([0.5003]))
        span = stamps[idx[0, -1]] - stamps[idx[0, 0]]
        assert idx.shape[1] == 2 * half and (rate < 250.0 or abs(span - 0.04) <= 1.0 / rate), (rate, span)
        # The fitted rate's noise is set by the span: ~1e-3 rad/s at every rate (five samples at 1 kHz: ~1e-2).
        assert np.all(np.abs(qdot[0] - np.cos(0.5003 + np.arange(6))) < 5e-3), (rate, qdot)
    _, short, _, _ = smooth_joints(stamps[:2000], q[:2000], np.array([0.5003]), half_window=5)  # 2 kHz, 5 samples
    assert np.max(np.abs(short[0] - np.cos(0.5003 + np.arange(6)))) > 5e-3
    gappy = np.concatenate([np.arange(0.0, 0.5, 1e-3), np.arange(90.0, 90.5, 1e-3)])  # a 90-s gap: the median step
    assert fit_half_window(gappy) == 20
