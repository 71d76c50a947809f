"""Live updates between batch solves: frames folded into the last batch solution agree with a new batch solve."""

import dataclasses
import json

import numpy as np
import pytest

from eyesync.service.estimator import Estimator, EstimatorConfig
from eyesync.service.incremental import IncrementalLine, refold_at
from eyesync.service.joint_buffer import JointWindow, SeqWindow
from eyesync.service.messages import parse
from example_solves import live_cut, sigma_distances
from eyesync.simdata.line import LineScenario, simulate_line


@pytest.fixture(scope="module")
def two_lap_log():
    # Two laps: the second lap's frames revisit the line the first batch solve reconstructed.
    return simulate_line(LineScenario(seed=4, line_length=0.6, laps=2, n_board_views=8)).messages


def _estimator(messages):
    est = Estimator()
    for topic, _, payload in messages:
        est.add(topic, json.dumps(payload).encode())
    return est


@dataclasses.dataclass
class _Cut:
    """A batch solve of the first 75 % of the two-lap log, and the line frames after it."""
    cut: int  # index of the first message after the solve's snapshot
    anchor: object  # LineAnchor
    joints: tuple  # every joint state of the log (stamps, positions)
    dets: list  # the line detections after the cut


@pytest.fixture(scope="module")
def three_quarters(two_lap_log) -> _Cut:
    lines = [i for i, (t, _, _) in enumerate(two_lap_log) if t == "camera/line"]
    cut = lines[int(len(lines) * 0.75)]
    anchor_est = _estimator(two_lap_log[:cut])
    anchor_est.solve()
    full = _estimator(two_lap_log)
    dets = [parse(t, json.dumps(p).encode()) for t, _, p in two_lap_log[cut:] if t == "camera/line"]
    return _Cut(cut, anchor_est.last_line_anchor, (full.joints.stamps, full.joints.positions), dets)



def _assert_the_banded_step_is_the_dense_one(live: IncrementalLine, banded: bool = True) -> None:
    """The published step and covariance (``factors.kernels.arrow``, by the band the folds tracked, when
    ``banded``; else the dense path for a short curve) equal the dense scaled Cholesky of the same system,
    and no folded entry lies outside that band."""
    from eyesync.factors.gaussian import scaled_cholesky

    c, K = live.n_cal, len(live.eta) - live.n_cal
    A = live.info + live.H
    i, j = np.nonzero(A[c:, c:])
    assert np.max(np.abs(i - j)) <= live._band
    assert (2 * (live._band + 1) <= K) == banded  # the path taken
    dx, cov = live.step_and_covariance(9)
    f = scaled_cholesky(A)
    np.testing.assert_allclose(dx, f.solve(live.eta), rtol=1e-9, atol=1e-10 * np.abs(dx).max())
    ref = f.leading_covariance(9)
    np.testing.assert_allclose(cov, ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())


def test_folded_frames_match_the_batch_solve_within_a_tenth_sigma(two_lap_log):
    lines = [i for i, (t, _, _) in enumerate(two_lap_log) if t == "camera/line"]
    cut = lines[int(len(lines) * 0.75)]
    anchor_est = _estimator(two_lap_log[:cut])
    first = anchor_est.solve()
    live = IncrementalLine(anchor_est.last_line_anchor)
    full = _estimator(two_lap_log)
    joints = (full.joints.stamps, full.joints.positions)
    used = 0
    for topic, _, payload in two_lap_log[cut:]:
        if topic == "camera/line":
            used += live.fold([parse(topic, json.dumps(payload).encode())], joints).used
    assert used > 0.5 * (len(lines) - lines.index(cut))  # most of the last quarter lies on the known line
    got, batch = live.estimate(first), full.solve()
    moved = False
    for name in ("time_offset", "scale_error", "rotation_error"):
        sigma = batch[name]["sigma"]
        assert abs(got[name]["value"] - batch[name]["value"]) < 0.1 * sigma, name
        assert got[name]["sigma"] == pytest.approx(sigma, rel=0.05), name
        moved |= abs(got[name]["value"] - first[name]["value"]) > 0.02 * sigma
    assert moved  # the frames did change the estimate: the check above is not the anchor compared with itself
    dX = np.array(got["T_flange_camera"])[:3, 3] - np.array(batch["T_flange_camera"])[:3, 3]
    assert np.all(np.abs(dX) < 0.1 * np.array(batch["hand_eye_sigma"]["trans"]) + 1e-6)


def test_frames_on_new_line_continue_the_reference_and_are_folded_at_once():
    """First pass along the cable: the anchor's reference covers only the test motion's stretch; the frames
    beyond (after a gap: the following starts at the far end) are folded in without waiting for a batch solve."""
    log = simulate_line(LineScenario(seed=4, line_length=0.6, laps=1, n_board_views=8)).messages
    lines = [i for i, (t, _, _) in enumerate(log) if t == "camera/line"]
    cut = lines[len(lines) // 2]
    anchor_est = _estimator(log[:cut])
    first = anchor_est.solve()
    live = IncrementalLine(anchor_est.last_line_anchor)
    assert live.curve.length < 0.2  # the anchor saw a short stretch of the line only
    full = _estimator(log)
    joints = (full.joints.stamps, full.joints.positions)
    used = [live.fold([parse(t, json.dumps(p).encode())], joints).used for t, _, p in log[cut:] if t == "camera/line"]
    assert sum(used) == len(used)  # every frame, none waits for a batch solve
    assert live.curve.length > 0.55 and live.added_coefs > 10
    _assert_the_banded_step_is_the_dense_one(live)
    got, batch = live.estimate(first), full.solve()
    for name in ("time_offset", "scale_error", "rotation_error"):
        assert abs(got[name]["value"] - batch[name]["value"]) < 2.5 * batch[name]["sigma"], name
    # The anchor's da was 18 sigma off the batch answer on the whole line; the live one is within 2 (1.7 with
    # the kinematics "fixed" that the evidence chooses for this nominal robot; 0.9 with every DH correction).
    assert abs(first["rotation_error"]["value"] - batch["rotation_error"]["value"]) > 5 * batch["rotation_error"]["sigma"]
    assert abs(got["rotation_error"]["value"] - batch["rotation_error"]["value"]) < 2 * batch["rotation_error"]["sigma"]
    dX = np.array(got["T_flange_camera"])[:3, 3] - np.array(batch["T_flange_camera"])[:3, 3]
    assert np.all(np.abs(dX) < 3 * np.array(batch["hand_eye_sigma"]["trans"]))


def test_frames_before_the_first_line_solve_fold_into_the_board_solution():
    """Before any batch solve with line data the anchor is the board solution; the first frame starts the curve."""
    log = simulate_line(LineScenario(seed=4, line_length=0.6, laps=1, n_board_views=8)).messages
    lines = [i for i, (t, _, _) in enumerate(log) if t == "camera/line"]
    board = _estimator(log[:lines[0]])
    first = board.solve()
    anchor = board.last_line_anchor
    assert anchor is not None and anchor.system.curve is None
    live = IncrementalLine(anchor)
    end = lines[59] + 1  # the first 60 frames (1.2 s of test motion); the batch of them is the reference
    ref = _estimator(log[:end] + [m for m in log[end:] if m[0] == "joint_states"])
    joints = (ref.joints.stamps, ref.joints.positions)
    used = [live.fold([parse(t, json.dumps(p).encode())], joints).used for t, _, p in log[lines[0]:end]
            if t == "camera/line"]
    assert sum(used) == 60 and live.curve is not None
    _assert_the_banded_step_is_the_dense_one(live, banded=False)  # a curve of 9 coefficients
    got, batch = live.estimate(first), ref.solve()
    assert got["time_offset"]["value"] is None  # not determined yet: the batch solve reports it
    sigma = np.array(batch["hand_eye_sigma"]["trans"])
    dX = np.array(got["T_flange_camera"])[:3, 3] - np.array(batch["T_flange_camera"])[:3, 3]
    assert np.all(np.abs(dX) < 0.5 * sigma)
    assert not np.allclose(got["T_flange_camera"], first["T_flange_camera"], rtol=0, atol=1e-9)  # it moved


def test_joint_window_stays_bounded_and_sorted():
    w = JointWindow(capacity=100)
    for k in range(1000):
        w.add(k * 1e-3, np.full(6, k))
    w.add(0.9955, np.zeros(6))  # late, out of order
    assert len(w) <= 100 and w.dropped_old > 0
    t, q = w.around(0.99, 0.996, margin=0)
    assert np.all(np.diff(t) >= 0) and 0.9955 in t


def test_seq_window_finds_duplicates_in_bounded_memory():
    s = SeqWindow(size=10)
    assert [s.check(i) for i in range(20)] == [None] * 20
    assert s.check(19) == "duplicate"
    assert s.check(5) == "stale"
    assert len(s._seen) == 10


def test_summarized_old_frames_keep_their_information(two_lap_log):
    """A window of line frames with the older ones summarized: near the full batch, memory bounded."""
    full = _estimator(two_lap_log)
    ref = full.solve()
    lines = sum(t == "camera/line" for t, _, _ in two_lap_log)
    est = Estimator(dataclasses.replace(EstimatorConfig(), max_line_frames=int(0.5 * lines)))
    for i, (topic, _, payload) in enumerate(two_lap_log):
        est.add(topic, json.dumps(payload).encode())
        if topic == "camera/line" and len(est.lines) % 40 == 0 and len(est.lines) > 20:
            est.solve()  # as the service's batch process does, now and then
    got = est.solve()
    assert est.summaries and len(est.lines) <= int(0.5 * lines)
    assert len(est.joints) < 0.8 * len(full.joints)
    for name in ("time_offset", "scale_error", "rotation_error"):
        s = ref[name]["sigma"]
        # Measured on 6 laps: 0.2-1.1 sigma apart (the oldest frames are linearized where the estimate
        # stood when they were summarized), sigma 1.01-1.08x (their information on the curve is given up).
        assert abs(got[name]["value"] - ref[name]["value"]) < 1.5 * s, name
        assert 0.999 * s <= got[name]["sigma"] < 1.3 * s, name


def test_summary_factor_is_the_frames_quadratic():
    """The summary factor's cost is 0.5 d^T H d - g^T d (+ const) and its Jacobian matches at X0."""
    import gtsam

    from jacobians import assert_jacobians_match
    from eyesync.service.graph import DA_KEY, DT_KEY, DZ_KEY, X_KEY
    from eyesync.factors.gaussian import GaussianPrior
    from eyesync.service.line_summary import LineSummary
    from eyesync.service.line_variables import calibration_blocks, calibration_x0

    rng = np.random.default_rng(2)
    A = rng.normal(size=(12, 9))
    H, g = A.T @ A, rng.normal(size=9)
    X0 = gtsam.Pose3(gtsam.Rot3.RzRyRx(0.1, -0.2, 3.0), np.array([0.04, -0.01, -0.09]))
    prior = GaussianPrior(calibration_blocks(), H, g, calibration_x0(X0.matrix(), 0.01, 0.04, 0.005, None, None))
    s = LineSummary(prior, 10, 0)
    f = s.factor()

    def values(d):
        v = gtsam.Values()
        v.insert(X_KEY, X0.retract(d[:6]))
        for k, x0, dk in zip((DT_KEY, DZ_KEY, DA_KEY), (0.01, 0.04, 0.005), d[6:]):
            v.insert(k, np.array([x0 + dk]))
        return v

    e0 = f.error(values(np.zeros(9)))
    for _ in range(3):
        d = 1e-4 * rng.normal(size=9)
        assert f.error(values(d)) - e0 == pytest.approx(0.5 * d @ H @ d - g @ d, rel=1e-6, abs=1e-12)
    assert_jacobians_match(f, values(np.zeros(9)))


def test_folding_more_frames_than_one_chunk_at_once(three_quarters):
    """A new anchor refolds every frame since its snapshot in one call: more images than one evaluation chunk."""
    anchor, joints, dets = three_quarters.anchor, three_quarters.joints, three_quarters.dets
    whole = IncrementalLine(anchor)
    whole.fold(dets, joints)
    chunked = IncrementalLine(dataclasses.replace(anchor, system=dataclasses.replace(anchor.system, chunk_images=7)))
    fold = chunked.fold(dets, joints)
    assert fold.used == whole.frames > 7
    np.testing.assert_allclose(chunked.H, whole.H, rtol=1e-9, atol=1e-9 * np.abs(whole.H).max())
    np.testing.assert_allclose(chunked.step(), whole.step(), rtol=1e-7, atol=1e-13)
    # What each published estimate uses: the step and the calibration block of the covariance in one go.
    dx, cov9 = whole.step_and_covariance(9)
    np.testing.assert_allclose(dx, whole.step(), rtol=1e-9, atol=1e-15)
    full_cov = whole.covariance()[:9, :9]
    np.testing.assert_allclose(cov9, full_cov, rtol=1e-8, atol=1e-10 * np.abs(full_cov).max())
    _assert_the_banded_step_is_the_dense_one(whole)
    _assert_the_banded_step_is_the_dense_one(chunked)


def test_refold_at_a_new_anchor_takes_the_frames_whose_joint_states_came(three_quarters):
    """What the solver process hands back with an answer: the frames after its snapshot, folded at it."""
    from eyesync.service.incremental import REFOLD_CHUNK, joint_step, joints_after, refold_at

    anchor, dets = three_quarters.anchor, three_quarters.dets
    frames = list(enumerate(dets, start=three_quarters.cut))
    # The joint states stop a little after the 20th frame: the frames past it must wait.
    stamps, positions = three_quarters.joints
    n = int(np.searchsorted(stamps, dets[20].stamp + anchor.state.dt)) + joints_after(joint_step(stamps)) + 1
    joints = (stamps[:n], positions[:n])
    live, folded = refold_at(anchor, frames, joints)
    assert 15 <= len(folded) <= 22 and folded == [i for i, _ in frames[:len(folded)]]
    by_hand = IncrementalLine(anchor)
    taken = [d for _, d in frames[:len(folded)]]
    for a in range(0, len(taken), REFOLD_CHUNK):
        by_hand.fold(taken[a:a + REFOLD_CHUNK], joints)
    np.testing.assert_allclose(live.H, by_hand.H, rtol=1e-12, atol=1e-12 * np.abs(by_hand.H).max())
    # Given the updater back, it folds only what it has not folded yet.
    more, again = refold_at(anchor, [f for f in frames if f[0] not in set(folded)], (stamps, positions), live)
    assert more is live and not set(again) & set(folded)
    assert len(again) >= len(frames) - len(folded) - 2  # the last frames lack joint states after them


def test_what_the_solver_process_sends_does_not_carry_the_joints_it_folded_with(three_quarters):
    """The refolded updater travels to the service pickled: the joint window a fold read is not in it (it had
    been ~3.5 MB at 5x real time, 3-14 ms of the service's worker to unpickle each answer)."""
    import pickle

    from eyesync.service.incremental import refold_at

    anchor, dets = three_quarters.anchor, three_quarters.dets
    frames = list(enumerate(dets, start=three_quarters.cut))
    stamps, positions = three_quarters.joints
    sizes = []
    for repeat in (1, 20):  # the same joint states, and a window 20 times as long before them
        early = stamps[0] - (repeat - 1) * (stamps[-1] - stamps[0] + 1.0)
        before = np.linspace(early, stamps[0] - 1.0, (repeat - 1) * len(stamps)) if repeat > 1 else stamps[:0]
        joints = (np.concatenate([before, stamps]), np.vstack([np.zeros((len(before), positions.shape[1])), positions]))
        live, folded = refold_at(anchor, frames, joints)
        assert len(folded) > 20
        sizes.append(len(pickle.dumps(live, protocol=pickle.HIGHEST_PROTOCOL)))
    assert sizes[1] == sizes[0] < stamps.nbytes + positions.nbytes


def test_few_images_add_their_coefficient_blocks_as_slices(three_quarters, monkeypatch):
    """The live fold's slice path of the joint-noise correction equals the batch's scatter."""
    import eyesync.service.line_system as line_system

    def folded() -> IncrementalLine:
        live = IncrementalLine(three_quarters.anchor)
        for a in range(0, 24, 3):  # 3 images a fold
            live.fold(three_quarters.dets[a:a + 3], three_quarters.joints)
        return live

    sliced = folded()
    monkeypatch.setattr(line_system, "_SLICE_IMAGES", 0)
    scattered = folded()
    np.testing.assert_allclose(sliced.H, scattered.H, rtol=1e-12, atol=1e-12 * np.abs(scattered.H).max())
    np.testing.assert_allclose(sliced.eta, scattered.eta, rtol=1e-12, atol=1e-12 * np.abs(scattered.eta).max())


def test_an_undetermined_live_system_names_its_free_unknowns(three_quarters):
    """A live system that does not determine dz (its information removed) raises NotPositiveDefinite naming dz."""
    from eyesync.factors.gaussian import NotPositiveDefinite

    live = IncrementalLine(three_quarters.anchor)
    live.fold(three_quarters.dets[:6], three_quarters.joints)
    assert live.frames > 0
    live.info = live.info.copy()
    live.info[7, :] = live.info[:, 7] = 0.0
    live.H[7, :] = live.H[:, 7] = 0.0
    with pytest.raises(NotPositiveDefinite, match="live line step.*undetermined: dz$") as err:
        live.step_and_covariance(9)
    assert err.value.undetermined == ("dz",)
    assert live.names()[:9] == ["X[0]", "X[1]", "X[2]", "X[3]", "X[4]", "X[5]", "dt", "dz", "da"]
    assert live.names()[-1] == f"coefs[{live.curve.n_coefficients - 1}]"


# --- the live fold against the batch of the same data on the example log (benchmarks/live_fold_accuracy.py) ---

def _live_vs_batch(messages, cut: int, n: int, watched: bool):
    """The batch before line frame ``cut`` as the anchor, the next ``n`` frames folded one at a time as the live
    service does (``watched``: with its further Gauss-Newton passes when due); the live estimate's distance from
    the batch of the same data, in that batch's sigmas (X translation per axis, dt, dz, da)."""
    # Up to the joint state that makes the n-th frame ready (joints_after samples past stamp + dt)
    c = live_cut(messages, cut, n, 0.04)
    anchor, anchor_est, same, frames, joints = c.anchor, c.anchor_estimate, c.same, c.frames, c.joints
    live, folded = IncrementalLine(anchor), []
    for f in frames:
        live, done = refold_at(live.anchor, [f], joints, live)
        folded += done
        live.estimate(anchor_est)
        if watched and live.relinearization_due(3.0):
            again = live.relinearized()
            for g in frames:
                if g[0] in folded:
                    again, _ = refold_at(again.anchor, [g], joints, again)
            live = again
    return sigma_distances(live.estimate(anchor_est), same), live, anchor


def test_live_fold_where_the_following_joins_the_test_motion_stays_with_the_batch(example_messages):
    # The following starts 40 cm from the test motion and runs towards it. The batch reference joined the two
    # pieces with a spline free across the gap (no chain point in its knot spans): 24 m long at 160 frames,
    # and at 162 frames 0.90 m, where the live fold on it went 13 sigma off in X in 42 frames.
    d, live, anchor = _live_vs_batch(example_messages, 162, 42, watched=False)
    assert anchor.system.curve.length < 0.6, anchor.system.curve.length  # the line seen so far: 0.56 m
    assert live.frames >= 40
    assert max(d.values()) < 3.0, d


def test_further_gauss_newton_passes_follow_the_first_pass_along_the_line(example_messages):
    # An anchor of 15 test-motion frames: dt 15.6 ms off (its sigma 2.8 ms); the batch of 20 frames more has a
    # sigma of 18 us. One linear fold stays 14 sigma away, a pass every 0.5 s with the coefficients held at the
    # anchor's 63 sigma; passes when due, the coefficients moving with the rest, reach it.
    d, live, _ = _live_vs_batch(example_messages, 15, 20, watched=True)
    assert live.relinearized_frames > 0  # at least one further pass
    assert max(d.values()) < 3.0, d
