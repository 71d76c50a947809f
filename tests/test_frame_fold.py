"""The live fold in one kernel call (factors/kernels/frame_fold.py) against the chain of kernels it replaces.

The chain (``IncrementalLine.one_call = False``) is itself tested against the numpy references
(tests/test_fold_kernels.py); here the one call must give the same running sums, band, feet and kept frames,
and it must really be the path taken where it applies.
"""

import dataclasses

import numpy as np
import pytest

from eyesync.factors.errors import EyesyncError
from eyesync.factors.exposure import fit_half_window
from eyesync.factors.kernels import frame_fold
from eyesync.service.incremental import IncrementalLine, _anchor_prior
from test_incremental import three_quarters, two_lap_log  # noqa: F401 - module-scoped fixtures

TOL = 1e-10


@pytest.fixture(scope="module", autouse=True)
def _compiled():
    frame_fold.prepare()  # loads it when tests/conftest.py compiled it already


def _one_calls(live: IncrementalLine) -> list:
    """Count the folds ``_fold_in_one_call`` did (it returns None where it leaves them to the chain)."""
    done, inner = [], live._fold_in_one_call

    def counted(dets, joints):
        got = inner(dets, joints)
        done.append(got is not None)
        return got

    live._fold_in_one_call = counted
    return done


def _assert_same(got: IncrementalLine, ref: IncrementalLine) -> None:
    assert got.frames == ref.frames and got._band == ref._band
    for name in ("H", "eta", "info", "coefs", "_s_last"):
        a, b = getattr(got, name), getattr(ref, name)
        assert a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=TOL, atol=TOL * max(np.abs(b).max(), 1e-300), err_msg=name)


def _with_corrections(anchor, rng):
    """The anchor with three DH corrections fitted (c small, their prior information stiff): the one call must
    add them to the DH table and fill their Jacobian columns as the chain does."""
    params = (1, 6, 13)
    st, n = anchor.state, anchor.n_cal
    m = len(params)
    state = dataclasses.replace(st, c=rng.normal(0, 2e-4, m))
    info = np.zeros((len(anchor.info) + m,) * 2)
    old = np.r_[0:9, 9 + m:len(info)]
    info[np.ix_(old, old)] = anchor.info
    info[9:9 + m, 9:9 + m] = 1e6 * np.eye(m)
    assert n == 9  # the fixture's anchor holds the intrinsics and fits no corrections
    return dataclasses.replace(anchor, state=state, system=dataclasses.replace(anchor.system, params=params),
                               prior=_anchor_prior(state, info))


@pytest.mark.parametrize("per_call,corrections", [(1, False), (3, False), (1, True)])
def test_one_call_fold_equals_the_chain(three_quarters, per_call, corrections):
    """Known line (the second lap over the batch's reference), one frame or three per fold, with and without
    DH corrections: the same normal equations, kept frames and feet, every fold by the one call."""
    anchor, joints, dets = three_quarters.anchor, three_quarters.joints, three_quarters.dets
    if corrections:
        anchor = _with_corrections(anchor, np.random.default_rng(3))
    lives, kept = [], []
    for one_call in (True, False):
        live = IncrementalLine(anchor)
        live.one_call = one_call
        calls = _one_calls(live)
        kept.append([live.fold(dets[i:i + per_call], joints).kept for i in range(0, len(dets), per_call)])
        lives.append(live)
        assert calls == ([True] * len(kept[-1]) if one_call else [])  # the path asked for, every time
    assert kept[0] == kept[1]
    _assert_same(*lives)
    # the frames' point counts vary (the line enters and leaves the image): folds without a search start ran
    assert len({len(d.points) for d in dets}) > 1


def test_new_line_continued_in_python_and_folded_by_the_one_call():
    """A lap folded from the board solution: the frames past an end of the reference continue it in Python
    between two calls (``PAST_END``); every fold is one call, and the sums, the curve and its coefficients are
    the chain's."""
    import json

    from eyesync.service.estimator import Estimator
    from eyesync.service.messages import parse
    from eyesync.simdata.line import LineScenario, simulate_line

    log = simulate_line(LineScenario(seed=4, line_length=0.6, laps=1, n_board_views=8)).messages
    first = next(i for i, (t, _, _) in enumerate(log) if t == "camera/line")
    est = Estimator()
    for topic, _, payload in log[:first]:
        est.add(topic, json.dumps(payload).encode())
    est.solve()
    for topic, _, payload in log[first:]:
        if topic == "joint_states":
            est.add(topic, json.dumps(payload).encode())
    joints = (est.joints.stamps, est.joints.positions)
    dets = [parse(t, json.dumps(p).encode()) for t, _, p in log[first:] if t == "camera/line"]
    lives, calls = [], []
    for one_call in (True, False):
        live = IncrementalLine(est.last_line_anchor)
        live.one_call = one_call
        calls = _one_calls(live) if one_call else calls
        for d in dets:
            live.fold([d], joints)
        lives.append(live)
    assert lives[0].added_coefs == lives[1].added_coefs > 0  # the reference was continued
    assert calls == [True] * (len(dets) - 1)  # all but the first, which starts the curve
    _assert_same(*lives)
    np.testing.assert_array_equal(lives[0].curve.xy, lives[1].curve.xy)


def test_a_fold_outside_the_joint_states_raises_and_adds_nothing(three_quarters):
    anchor, joints, dets = three_quarters.anchor, three_quarters.joints, three_quarters.dets
    live = IncrementalLine(anchor)
    live.fold(dets[:2], joints)
    H, eta = live.H.copy(), live.eta.copy()
    calls = _one_calls(live)
    late = dataclasses.replace(dets[2], stamp=float(joints[0][-1]) + 1.0)
    with pytest.raises(EyesyncError, match="outside the joint states"):
        live.fold([late], joints)
    assert calls == []  # raised inside the one call (the counter saw no return)
    np.testing.assert_array_equal(live.H, H)
    np.testing.assert_array_equal(live.eta, eta)
    assert live.frames == 2


def test_prepare_compiles_the_signature_the_folds_use(three_quarters):
    """A fold after ``prepare`` compiles nothing more: the service's worker never waits for numba."""
    n = len(frame_fold.fold_frames.overloads)
    assert frame_fold.ready()
    live = IncrementalLine(three_quarters.anchor)
    calls = _one_calls(live)
    for d in three_quarters.dets[:5]:
        live.fold([d], three_quarters.joints)
    assert all(calls) and len(calls) == 5
    assert len(frame_fold.fold_frames.overloads) == n


@pytest.mark.parametrize("seed", range(4))
def test_fit_half_window_kernel_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    for K in (1, 2, 3, 10, 65, 200):
        step = [1e-3, 4e-3, 1.0 / 30][seed % 3]
        stamps = np.cumsum(rng.uniform(0.5, 1.5, K) * step)
        if seed == 3 and K > 2:
            stamps[: K // 2] = stamps[0]  # repeated stamps: a zero median step
        want = fit_half_window(stamps)
        got = frame_fold.fit_half_window(stamps, 0.02, 5)
        assert got == want, (K, step)


def test_nearest_vertex_scan_equals_the_kd_tree():
    from eyesync.factors.line_curve import ReferenceCurve

    rng = np.random.default_rng(5)
    t = np.linspace(0, 2 * np.pi, 400)
    curve = ReferenceCurve.from_polyline(np.column_stack([0.3 * np.cos(t), 0.2 * np.sin(2 * t)]))  # crosses itself
    p2 = np.vstack([curve.xy[[0, -1]] + [[-0.01, 0.0], [0.01, 0.0]], rng.uniform(-0.35, 0.35, (200, 2))])
    np.testing.assert_array_equal(frame_fold.nearest_vertex_s(p2, curve.xy, curve.s), curve.nearest_vertex_s(p2))
