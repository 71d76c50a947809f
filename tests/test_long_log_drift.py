"""The line residual does not shrink the scale on long logs (the errors-in-variables drift).

With fixed px-per-metre weights the residual's Jacobian along dz held the measured pixel, and every
following frame pulled the distance down a little: 8 laps at 3 px on the following frames alone
(the test motion noise-free, so it alone fixes the scale) drifted -0.169 +- 0.006 mm (seeds 0-2;
32 laps -0.668, ``benchmarks/long_log_drift.py``). ``LineImages.height0`` carries the weights to
the current state (``factors/line_factor.py``), and the drift is gone.
"""

from eyesync.service.estimator import Estimator, EstimatorConfig
from eyesync.simdata.line import LineScenario, simulate_line


def test_following_frames_do_not_shrink_the_distance():
    sim = simulate_line(LineScenario(seed=0, laps=8, pixel_sigma=3.0, test_pixel_sigma=0.0, joint_noise=0.0))
    est = Estimator(EstimatorConfig(kinematics="fixed"))
    for topic, _, payload in sim.messages:
        est.add(topic, payload)
    estimate = est.solve()
    h = sim.truth["height_m"]
    err_mm = (estimate["scale_error"]["value"] - sim.truth["scale_error"]) * h * 1e3
    sigma_mm = estimate["scale_error"]["sigma"] * h * 1e3
    # Seeds 0-2 scatter by ~0.01 mm about the mean; the old residual was 0.17 mm off, its sigma 0.2.
    assert abs(err_mm) < 0.05, f"distance {err_mm:+.3f} mm off (sigma {sigma_mm:.3f})"
