"""The line's reference curve covers every line point: none is measured past an end of it.

A test motion sees only ~9 cm of line. Points past the reference's ends had their foot points clamped
there and were measured against the end tangent continued straight: on a curved line a model error that
tilted the images' lines against the curve, which is what da measures (noise-free: 1.43 mrad off at a
sigma of 0.05 mrad; with 0.3 px noise 5-9 sigma off, the batch answer jumping between nearby prefixes).
"""

import json

import numpy as np
import pytest

from eyesync.factors.line_curve import ReferenceCurve, order_points_along_curve
from eyesync.service.estimator import Estimator
from eyesync.service.line_problem import extended_past_points
from eyesync.simdata.line import LineScenario, simulate_line


def test_the_reference_is_continued_past_the_farthest_points_at_both_ends():
    s = np.linspace(0.0, 0.1, 60)
    p2 = np.column_stack([s, 0.5 * s**2])  # a curved line, 10 cm of it
    xy = p2[5:-8]  # a polyline that ends inside the cloud, as the cell averages do
    curve = ReferenceCurve.from_polyline(extended_past_points(xy, p2, 0.005), 0.02)
    foot_s = curve.foot(p2)[0]
    assert foot_s.min() > 0.004 and foot_s.max() < curve.length - 0.004  # every foot inside, with the margin
    assert curve.length == pytest.approx(0.1 + 0.01, abs=2e-3)
    inner = extended_past_points(p2, p2[10:-10], 0.005)  # points well inside: only the margin is added
    assert np.linalg.norm(inner[0] - p2[0]) == pytest.approx(0.005, abs=1e-4)
    assert np.linalg.norm(inner[-1] - p2[-1]) == pytest.approx(0.005, abs=1e-4)


def test_da_from_a_test_motion_alone_is_unbiased_noise_free():
    sim = simulate_line(LineScenario(seed=1, laps=1, pixel_sigma=0.01, joint_noise=0.0, board_pixel_sigma=0.01))
    msgs = sorted(sim.messages, key=lambda m: m[1])
    lines = [i for i, m in enumerate(msgs) if m[0] == "camera/line"]
    end = lines[39] + 1  # the first 40 line frames: the test motion across the line
    t_end = msgs[end - 1][1] + 200_000_000  # and the joint states the service would have by then
    est = Estimator()
    for i, (topic, t_ns, payload) in enumerate(msgs):
        if t_ns > t_end:
            break
        if topic != "camera/line" or i < end:
            est.add(topic, json.dumps(payload).encode())
    e = est.solve()
    da = e["rotation_error"]
    # Before the reference covered every point: 1.43 mrad off (28 of its sigmas); now ~0.05 mrad.
    assert abs(da["value"] - sim.truth["rotation_error"]) < 0.4e-3, da
    assert abs(da["value"] - sim.truth["rotation_error"]) < 5 * da["sigma"], da


def test_a_line_seen_in_two_pieces_far_apart_is_joined_straight():
    # The test motion in one place, the following starting 40 cm away (the example log): the spline through the
    # chain had knot spans without a point across the gap, and its fit was free there (NaN here; a 24 m
    # reference on the example).
    rng = np.random.default_rng(0)
    s = np.concatenate([rng.uniform(0.0, 0.1, 2000), rng.uniform(0.5, 0.6, 2000)])
    p = np.column_stack([s, s**2]) + rng.normal(0.0, 2e-4, (len(s), 2))  # curvature 2 /m
    poly = order_points_along_curve(p)
    assert np.isfinite(poly).all()
    length = np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()
    arc = np.trapezoid(np.sqrt(1.0 + (2.0 * np.linspace(0, 0.6, 601)) ** 2), dx=1e-3)
    assert np.linalg.norm(poly[-1] - poly[0]) - 0.01 < length < arc + 0.01, (length, arc)
    # and through both pieces: every point within a few mm of the polyline's vertices (0.25 mm apart; the 10-cm
    # spline rounds the kinks where the straight join meets a piece by 2-3 mm, as before with smaller gaps: the
    # offsets absorb that)
    near = np.min(np.linalg.norm(p[::50, None, :] - poly[None, :, :], axis=2), axis=1)
    assert near.max() < 4e-3, near.max()


def test_a_stray_frames_points_off_the_line_are_left_out_of_the_reference():
    """A dense arc of line points and two points 4 cm off it (a stray frame): the chain is the arc's alone,
    and the reference is not continued towards points far from its ends along its end tangents."""
    rng = np.random.default_rng(3)
    a = np.linspace(0.0, 4.0, 6000)
    arc = np.column_stack([0.3 * np.cos(a), 0.3 * np.sin(a)]) + rng.normal(0, 5e-4, (len(a), 2))
    stray = np.array([[0.26, 0.04], [0.2605, 0.0402]])  # 4 cm inside the arc near its start
    length = lambda xy: float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))  # noqa: E731
    clean = order_points_along_curve(arc)
    with_stray = order_points_along_curve(np.vstack([arc, stray]))
    assert abs(length(with_stray) - length(clean)) < 1e-3, (length(with_stray), length(clean))
    # 229 degrees of arc: along the tangent at its end, its start lies 0.23 m past that end.
    end_tangent_far = extended_past_points(clean, np.vstack([arc, stray]), 0.005)
    near_only = extended_past_points(clean, np.vstack([arc, stray]), 0.005, reach=0.075)
    assert length(near_only) < length(clean) + 0.16 and length(end_tangent_far) > length(clean) + 0.2


def test_the_points_the_reference_leaves_out_as_strays_are_named():
    """A dense arc, two points 4 cm off it, and a piece of 30 points 40 cm away (a first frame of line
    elsewhere): the two and the 30 are strays (under 100 points and 1 % of the cloud), the arc is not."""
    from eyesync.factors.line_curve import stray_points

    rng = np.random.default_rng(4)
    a = np.linspace(0.0, 4.0, 6000)
    arc = np.column_stack([0.3 * np.cos(a), 0.3 * np.sin(a)]) + rng.normal(0, 5e-4, (len(a), 2))
    two = np.array([[0.26, 0.04], [0.2605, 0.0402]])
    piece = np.column_stack([np.linspace(0.7, 0.73, 30), np.full(30, 0.1)])
    stray = stray_points(np.vstack([arc, two, piece]))
    assert not stray[:len(arc)].any() and stray[len(arc):].all()
    assert not stray_points(arc).any()


def test_a_batch_of_the_example_with_the_followings_first_frame_left_off_the_reference(examples_dir):
    """The example's messages logged by its 135th line frame (131 frames inside the joint states): the 131st
    is the following's first, 40 cm from the test motion, a stray piece of the reference's cloud. Kept as
    residuals its points had pulled the solve to da -0.74 rad, dz -0.23 (truth 0.01, 0.04); now it is left
    out as the reference leaves it out: the batch of 130 frames (da 0.03, dz 0.04)."""
    from eyesync.service.estimator import Estimator
    from eyesync.service.log import read_log

    recs = list(read_log(examples_dir / "three_phases.mcap"))
    lines = [i for i, r in enumerate(recs) if r.topic == "camera/line"]
    est = Estimator()
    for r in recs[:lines[134] + 1]:
        est.add(r.topic, r.data)
    got = est.solve()
    assert got["stats"]["line_detections_used"] == 130  # the stray frame has no point left
    assert abs(got["rotation_error"]["value"] - 0.01) < 0.05 and abs(got["scale_error"]["value"] - 0.04) < 0.01
