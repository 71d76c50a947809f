"""Live estimation between batch solves: new line frames folded into the last batch solution.

The live service runs two tiers (docs/service.md):

- a **batch solve** (``Estimator.solve``, the code ``eyesync solve`` runs) in a background process,
  over everything received; it is the periodic relinearization and gives the exact batch answer;
- between two batch solves, each new line frame is **linearized once** at the last batch solution
  (its anchor) and added to the normal equations the anchor summarizes: its posterior information
  over the line's variables ``[X (6), dt, dz, da, c (m), intrinsics (when refined), curve
  coefficients (K)]`` (board pose and flange poses marginalized out). One Gauss-Newton step on that
  small dense system gives the live estimate after every frame, in O(1) however much data came before.
  The live estimate moves X, dt, dz and da; the intrinsics and joint offsets it reports stay at the
  batch solution's until the next one.

This is what iSAM2 with pre-linearized factors (``LinearContainerFactor``) would do here, without its
costs: every line factor touches only the shared calibration variables, so the Bayes tree is one clique
that iSAM2 re-eliminates from all of its factors at each update (docs/service.md, "Why not iSAM2 here":
O(N) updates, and a fallback to full relinearization); a running sum of per-frame Hessians is the same algebra in O(1).
The linearization is refreshed by the next batch solve, which then replaces the anchor; the frames
that arrived after the batch solve's snapshot are linearized again at the new anchor.

New line (the first pass along a cable, or a piece of it away from what the anchor saw) continues the
anchor's reference curve live, with new spline coefficients under the batch solve's priors, so those
frames fold at once too (``IncrementalLine._continue_reference``). Before the first batch solve with line
data, the anchor is the board solution with dt, dz, da at their priors (``LineAnchor.from_board``) and
the first frame starts the curve.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import logging
import time

import gtsam
import numpy as np

from eyesync.factors.errors import EyesyncError
from eyesync.factors.exposure import half_window_for_step
from eyesync.factors.gaussian import (GaussianPrior, NotPositiveDefinite, covariance, information_from_covariance,
                                      scaled_cholesky)
from eyesync.factors.line_curve import _BSPLINE, _BSPLINE_D, ReferenceCurve
from eyesync.service.estimate import hand_eye_covariance_flange
from eyesync.service.graph import COEF_KEY
from eyesync.service.line_problem import frame_pixels, line_images_from, line_points_at
from eyesync.service.line_system import LineNormal, LineState, LineSystem
from eyesync.service.line_variables import calibration_blocks, calibration_x0, curve_block

log = logging.getLogger(__name__)
from eyesync.service.messages import LineDetection

# Points this close to an end of the reference curve (m) are not folded in: the curve does not reach
# past its ends, so their residuals would be wrong.
_END_MARGIN = 2e-3
_MIN_POINTS = 5  # points a frame needs inside the reference to be folded in
_ONE_CALL_IMAGES = 16  # images one call of ``factors.kernels.frame_fold`` folds at most (a refold's chunk is 12)
# Frames on line past an end of the reference (the first pass along a cable) continue it live:
_MIN_CONTINUE = 8  # points past the end needed
_MAX_GAP = 0.01  # m: points farther from the end than this are another piece of line, joined across the gap
_MAX_JOIN = 0.5  # m: line farther ahead than this waits for the batch solve
_PIECE = 0.05  # m of data one continuation follows at most (a quadratic in the end's frame)
_PAD = 0.01  # m the continuation reaches past its farthest point
_BLEND = 0.015  # m over which it turns from the end's tangent onto the points
_MAX_NEW_COEFS = 200  # spline coefficients added between two batch solves (then frames wait for one)
# Frames folded into an anchor without line data (``LineAnchor.from_board``): linearized at dt = dz = da = 0,
# good for the second or so until the first batch solve with lines; if that does not come, frames wait.
_MAX_FRAMES_BEFORE_LINE_SOLVE = 250
_FIRST, _NONE = np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.int64)  # a fold's one frame kept, or none


def _coefficient_band(A: np.ndarray, c: int) -> int:
    """Half-bandwidth of the coefficient block ``A[c:, c:]`` (its entries exactly zero beyond it)."""
    i, j = np.nonzero(A[c:, c:])
    return int(np.max(np.abs(i - j))) if len(i) else 0


def _frame_band(s: np.ndarray, image: np.ndarray, curve: ReferenceCurve) -> int:
    """Half-bandwidth of the coefficients the images' points (arc lengths ``s``, image ``image``) couple.

    Each point touches the 4 coefficients from ``floor(s / h)`` (``ReferenceCurve.basis``); an image's joint
    noise couples all its points. One knot of margin: the evaluation refines the feet a little.
    """
    k = np.minimum(np.maximum(np.floor(s / curve.knot_spacing), 0), curve.n_coefficients - 4)
    if image[0] == image[-1]:  # one image (the usual fold)
        return int(k.max() - k.min()) + 4
    lo, hi = np.full(image[-1] + 1, np.inf), np.full(image[-1] + 1, -np.inf)
    np.minimum.at(lo, image, k)
    np.maximum.at(hi, image, k)
    ok = np.isfinite(lo)
    return int(np.max(hi[ok] - lo[ok])) + 4


def joints_after(step: float) -> int:
    """Joint samples the exposure fit needs after ``stamp + dt`` at a sampling ``step`` (s), plus one
    (``factors.exposure.smooth_joints``: +-20 ms of samples, at least 5)."""
    return half_window_for_step(step) + 1


REFOLD_CHUNK = 12  # frames per fold when many are folded again at a new anchor (one kernel call: 1.2-2.3 ms)
# Further passes (``IncrementalLine.relinearization_due``): the frames they fold again, since the anchor, at most
# this many times the frames there are; due from this fraction of the divergence threshold on. The linearization
# error grows with the step squared: steps of 2.7-2.8 of the estimate's own sigmas left it 3.0-3.5 of the batch's
# off after 80-100 frames on one anchor (the example, every 5th frame after 18 anchors: 13 such checks over 3
# sigma with passes from 3, 6 from 2, at 11 % more folds).
_REFOLDS_PER_FRAME = 4
_PASS_AT = 2.0 / 3.0


def _polyfit(t: np.ndarray, y: np.ndarray, degree: int) -> np.ndarray:
    """Least-squares ``y ~ a0 + a1 t + a2 t^2`` (t, y in m; ``degree`` 0-2): ``[a0, a1, a2]``, unused ones 0."""
    a = np.zeros(3)
    A = np.column_stack([(t / 0.01) ** k for k in range(degree + 1)])  # t in cm: well conditioned
    # the normal equations (at most 3 x 3 of powers of centimetres): lstsq's SVD took ~50 us of a live frame
    a[:degree + 1] = np.linalg.solve(A.T @ A, A.T @ y) / 0.01 ** np.arange(degree + 1)
    return a


def _embedded(M: np.ndarray, c: int, shift: int, n: int) -> np.ndarray:
    """``M`` (c + K0, c + K0) over ``[calibration (c), coefficients (K0)]`` in an (n, n) zero matrix whose
    coefficient ``i + shift`` is ``M``'s ``i``: four block copies (``np.ix_`` took ~40 us a continuing frame)."""
    out = np.zeros((n, n))
    k = M.shape[0] - c
    out[:c, :c] = M[:c, :c]
    out[:c, c + shift:c + shift + k] = M[:c, c:]
    out[c + shift:c + shift + k, :c] = M[c:, :c]
    out[c + shift:c + shift + k, c + shift:c + shift + k] = M[c:, c:]
    return out


def _anchor_prior(state: LineState, info: np.ndarray) -> GaussianPrior:
    """The anchor's Gaussian: ``info`` over ``[X, dt, dz, da, c, theta, coefs]`` at ``state`` (its optimum: g = 0)."""
    blocks = (calibration_blocks(len(state.c) if state.c is not None else 0,
                                 len(state.theta) if state.theta is not None else 0)
              + ((curve_block(len(state.coefs)),) if len(state.coefs) else ()))
    x0 = calibration_x0(state.X, state.dt, state.dz, state.da, state.c, state.theta)
    if len(state.coefs):
        x0[COEF_KEY] = np.asarray(state.coefs, dtype=float)
    return GaussianPrior(blocks, 0.5 * (info + info.T), np.zeros(len(info)), x0)


@dataclass
class LineAnchor:
    """What a batch solve hands the live updater (picklable: it crosses from the solver process).

    ``prior``: the batch's posterior over ``[X, dt, dz, da, c, theta, coefs]`` (board pose and flange poses
    marginalized) in information form at its solution; ``state`` is the linearization point of the frames
    folded in (the solution; ``IncrementalLine.relinearized`` moves it, the prior stays where it was).
    ``system`` is the batch's line system without its images and joint states.
    """

    system: LineSystem
    state: LineState
    prior: GaussianPrior
    theta: np.ndarray  # intrinsics the rays are undistorted with
    skew: float
    outlier_px: float
    offset_prior_sigma: float = 0.01  # m: the batch solve's priors on the curve (LineConfig), for added coefficients
    smoothness_sigma: float = 1e-3
    knot_spacing: float = 0.02  # m, for a curve started live (``from_board``: ``system.curve`` is None)
    # s: the batch skipped the line frames stamped after this (their joint states had not all arrived);
    # the live updater folds them in like the frames that came after the batch's snapshot
    stamp_limit: float = np.inf

    @property
    def info(self) -> np.ndarray:
        """The prior's information (n, n)."""
        return self.prior.H

    @classmethod
    def from_solution(cls, block, values: gtsam.Values, marginals, theta: np.ndarray, skew: float,
                      outlier_px: float, offset_prior_sigma: float = 0.01,
                      smoothness_sigma: float = 1e-3, stamp_limit: float = np.inf) -> "LineAnchor":
        state = block.state(values)
        keys = [b.key for b in calibration_blocks(len(state.c) if state.c is not None else 0,
                                                  len(state.theta) if state.theta is not None else 0)] + [COEF_KEY]
        try:
            # The information of the line's variables is a Schur complement of the solve's H (the board pose
            # and flange poses eliminated), not the inverse of their covariance block.
            info = marginals.marginal_information(keys)
        except NotPositiveDefinite as e:  # an unknown the data leave free: its pseudo-covariance, inverted
            log.warning("line anchor: %s; the information comes from the covariance", e)
            idx = marginals.layout.index(keys)
            info = information_from_covariance(marginals.cov[np.ix_(idx, idx)], pseudo=True)
        system = dataclasses.replace(block.system, images=None, joints=None, freeze_weights=False)
        return cls(system, state, _anchor_prior(state, info), np.asarray(theta), skew, outlier_px,
                   offset_prior_sigma, smoothness_sigma, stamp_limit=stamp_limit)

    @classmethod
    def from_board(cls, system: LineSystem, state: LineState, info_board: np.ndarray,
                   prior_sigmas: tuple[float, float, float],
                   theta: np.ndarray, skew: float, outlier_px: float, knot_spacing: float,
                   offset_prior_sigma: float, smoothness_sigma: float) -> "LineAnchor":
        """The anchor before any line solve: the board solution, dt, dz, da at their priors, no curve yet.

        ``info_board``: the board solve's marginal information over ``[X, theta]`` (theta when refined;
        a Schur complement of its information, not the inverse of a covariance block);
        ``prior_sigmas``: those of dt, dz, da. The first line frames start the curve (``IncrementalLine``),
        so they enter the live estimate before the first batch solve that has line data.
        """
        n = state.n_cal
        info = np.zeros((n, n))
        cal = np.concatenate([np.arange(6), np.arange(n - (len(state.theta) if state.theta is not None else 0), n)])
        info[np.ix_(cal, cal)] = info_board  # all a board solve hands over
        info[6:9, 6:9] = np.diag(1.0 / np.asarray(prior_sigmas) ** 2)
        return cls(system, state, _anchor_prior(state, info), np.asarray(theta), skew, outlier_px, offset_prior_sigma,
                   smoothness_sigma, knot_spacing, stamp_limit=-np.inf)  # the board solve had no line frame

    @property
    def n_cal(self) -> int:
        return self.state.n_cal


@dataclass(frozen=True)
class FrameFold:
    """The result of folding ``n`` frames in: ``kept``, the positions (in the list folded) of those used;
    the others wait for a batch solve (off the reference, too few points inside it)."""

    n: int
    kept: tuple[int, ...] = ()

    @property
    def used(self) -> int:
        return len(self.kept)

    @property
    def waiting(self) -> int:
        return self.n - len(self.kept)


class IncrementalLine:
    """Running normal equations of the frames since ``anchor``; ``estimate()`` gives the live answer.

    Variables: ``[X, dt, dz, da, c, theta]`` (the anchor's calibration) and the coefficients of
    ``self.curve``: the anchor's reference, continued live past its ends as new line comes into view
    (``ReferenceCurve.continued``; the added coefficients get the batch solve's priors).
    """

    def __init__(self, anchor: LineAnchor):
        self.anchor = anchor
        self.curve = anchor.system.curve  # None before the first line solve: the first frame starts one
        self.coefs = np.array(anchor.state.coefs, dtype=float)  # linearization point of the coefficients
        self.info = anchor.info.copy()  # prior information: the anchor's and the added coefficients' priors
        n = len(anchor.info)
        # The frames' information: the folds add to the blocks right of and below the diagonal's (views
        # into this array, ``_sums``); the block left below is filled from its mirror when read (``H``).
        self._H = np.zeros((n, n))
        self._H_stale = False
        self.eta = np.zeros(n)
        # One LineSystem and one LineState for the folds (set per fold; a dataclasses.replace of each was
        # ~25 us of a ~270-us fold): the anchor's own are left as they are.
        self._system = dataclasses.replace(anchor.system, images=None)
        self._state = dataclasses.replace(anchor.state, coefs=self.coefs)
        # Half-bandwidth of the coefficient block of info + H (``factors.kernels.arrow``): the anchor's, then
        # the widest run of coefficients one folded frame touched.
        self._band = _coefficient_band(self.info, anchor.n_cal)
        self.frames = 0
        self.added_coefs = 0
        self._s_last = np.zeros(0)  # foot arc lengths of the last frame's points (a search start for the next)
        # How far the last estimate() moved [X, dt, dz, da] from this linearization point, in the live estimate's
        # own sigmas (the largest of the nine): a linearization gone stale shows here first (the live service
        # relinearizes). Not in the anchor's sigmas: in the first pass along the line each frame shrinks them
        # x10-100, and a fold that moved dt 1.8 anchor sigmas was 20 sigmas of the batch of the same data off
        # (benchmarks/live_fold_accuracy.py, the example's anchor at 10 line frames); the linearization error
        # grows with the step squared, and what it must stay small against is the new, small sigma.
        self.divergence_sigma = 0.0
        # [X, dt, dz, da] of this linearization point less the anchor's (``relinearized``: a second pass)
        self.prior_offset = np.zeros(9)
        self._X0 = anchor.state.X  # the batch solution's T_flange_camera (4, 4)
        self._coefs0 = self.coefs.copy()  # the batch solution's curve coefficients
        self.relinearized_frames = 0  # frames the pass this one is (``relinearized``) was made to fold again
        self._shift = 0  # index of the anchor's first curve coefficient in self.coefs (a curve continued before its start)
        self.refolded = 0  # frames the further passes since the anchor folded again (``relinearization_due``)
        self.one_call = True  # fold in one kernel call where it applies (``_fold_in_one_call``); False: the chain
        self._one_call_args: tuple | None = None  # its constant arguments, made at the first fold (() : none apply)

    @property
    def n_cal(self) -> int:
        return self.anchor.n_cal

    @property
    def H(self) -> np.ndarray:
        """The frames' information (n, n), symmetric (the array itself: writes go into the running sums)."""
        if self._H_stale:
            c = self.n_cal
            self._H[c:, :c] = self._H[:c, c:].T
            self._H_stale = False
        return self._H

    def _sums(self) -> LineNormal:
        """Views of the running sums that ``LineSystem.evaluate`` adds a fold's blocks to."""
        c, H = self.n_cal, self._H
        self._H_stale = True
        return LineNormal(0.0, H[:c, :c], H[:c, c:], H[c:, c:], self.eta[:c], self.eta[c:])

    def fold(self, dets: list[LineDetection], joints: tuple[np.ndarray, np.ndarray]) -> FrameFold:
        """Linearize ``dets`` at the anchor and add them. ``joints`` ((M,) s, (M, n) rad) must cover each
        ``stamp + dt``; they are not kept."""
        try:
            return self._fold(dets, joints)
        finally:
            # The solver process sends its refolded updater to the service: the joint window a refold had read
            # (~3.5 MB at 5x real time) made unpickling each answer hold the service's worker 3-14 ms.
            self._system.joints = self._system.images = None

    def _fold(self, dets: list[LineDetection], joints: tuple[np.ndarray, np.ndarray]) -> FrameFold:
        a = self.anchor
        st = a.state
        if a.system.curve is None and self.frames >= _MAX_FRAMES_BEFORE_LINE_SOLVE:
            return FrameFold(len(dets))
        if self.curve is not None and self.one_call:
            got = self._fold_in_one_call(dets, joints)
            if got is not None:
                return got
        system = self._system
        system.joints = joints  # (its images were cleared after the last fold: ``fold``)
        system.refresh_noise()
        theta = st.theta if st.theta is not None else a.theta
        pts = line_points_at(dets, system, st.X, st.dt, st.c, theta, a.skew, a.outlier_px)
        p2 = system.plane.to_2d(pts.p)
        if self.curve is None and not self._start_reference(p2):
            return FrameFold(len(dets))
        foot = self._continue_reference(p2)
        system.curve = self.curve
        images, foot = line_images_from(pts, system.plane, self.curve, theta, a.skew,
                                        refine_intrinsics=st.theta is not None, foot=foot)
        s = foot[0]
        # Points whose foot falls at an end of the reference are dropped (their residual would be
        # measured to the clipped end point); a frame left with too few points waits for a batch solve.
        inside = (s >= _END_MARGIN) & (s <= self.curve.length - _END_MARGIN)
        if images.n_images == 1:  # one frame (the usual case live): no counts by image
            keep = _FIRST if np.count_nonzero(inside) >= _MIN_POINTS else _NONE
            sel = inside
        else:
            counts = np.bincount(images.image[inside], minlength=images.n_images)
            keep = np.flatnonzero(counts >= _MIN_POINTS)
            sel = inside & (counts >= _MIN_POINTS)[images.image]  # the points of the images kept (np.isin: ~40 us)
        if len(keep) == 0:
            return FrameFold(len(dets))
        system.images = images.points(sel, keep)
        system.seed_foot_points(s[sel])  # found above: the evaluation needs no KD-tree search
        self._band = max(self._band, _frame_band(s[sel], images.image[sel], self.curve))
        flange = pts.flange if len(keep) == images.n_images else tuple(x[keep] for x in pts.flange)
        system.evaluate(self._state, jacobians=True, flange=flange, into=self._sums())
        self.frames += len(keep)
        return FrameFold(len(dets), tuple(keep.tolist()))

    def _fold_in_one_call(self, dets: list[LineDetection], joints: tuple[np.ndarray, np.ndarray]) -> FrameFold | None:
        """``_fold`` as one kernel call (``factors.kernels.frame_fold``); None where the chain of kernels below must
        fold them (nothing was added): too few joint states for the exposure fit, a URDF robot, the numpy
        references asked for, the kernel not compiled yet in this process (``frame_fold.prepare``).

        The kernels are the chain's: the sums are the same to rounding (tests/test_frame_fold.py). One call
        because a fold in the live service runs on cold caches, where each layer of calls costs several times
        what it does back to back (docs/benchmarks.md, "Live fold alone").
        """
        from eyesync.factors.kernels import frame_fold, writable

        if len(dets) > _ONE_CALL_IMAGES or not frame_fold.ready():
            return None
        args = self._constant_args()
        if args is None:
            return None
        pix, counts, t = frame_pixels(dets)
        t, js, jq, s_guess = t + self._state.dt, writable(joints[0]), writable(joints[1]), self._s_last
        min_continue = _MIN_CONTINUE
        for _ in range(3):
            st, curve = self._state, self.curve
            status, s, kept, band, p2 = frame_fold.fold_frames(
                pix, counts, t, js, jq, *args[0], writable(st.coefs), *args[1], writable(curve.xy), writable(curve.s),
                writable(curve.seg_tangent), float(curve.knot_spacing), int(curve.n_coefficients), _BSPLINE,
                _BSPLINE_D, s_guess, _END_MARGIN, min_continue, _MIN_POINTS, *args[2], self._H, self.eta, self.n_cal)
            if status == frame_fold.NEEDS_FEET:
                s_guess = curve.nearest_vertex_s(p2)  # no search start: as ``ReferenceCurve.foot`` without one
            elif status == frame_fold.PAST_END and min_continue == _MIN_CONTINUE:
                # Line past an end: the reference continued in Python, then the fold on it (its feet the search start)
                s_guess = self._continue_reference(p2)[0]
                min_continue = len(p2) + 1
            else:
                break
        if status == frame_fold.NEEDS_CHAIN:
            return None
        if status == frame_fold.OUTSIDE_JOINTS:
            raise EyesyncError("an exposure time lies outside the joint states received")
        self._H_stale = True
        self._s_last = s
        keep = np.flatnonzero(kept)
        if not len(keep):
            return FrameFold(len(dets))
        self._band = max(self._band, int(band))
        self.frames += len(keep)
        return FrameFold(len(dets), tuple(keep.tolist()))

    def _constant_args(self) -> tuple | None:
        """``fold_frames``' arguments that stay for this linearization point (None: the kernel does not apply)."""
        if self._one_call_args is not None:
            return self._one_call_args or None
        from eyesync.factors.exposure import FIT_HALF_SPAN_S, MIN_HALF_WINDOW, corrected_dh_arrays
        from eyesync.factors.kernels import I8, writable
        from eyesync.factors.kernels.line import ROBUST_CODES
        from eyesync.factors.kinematics import Robot

        system, st, a = self._system, self._state, self.anchor
        if not (system.compiled and isinstance(system.robot, Robot) and system.robust in ROBUST_CODES):
            self._one_call_args = ()
            return None
        dh, T_last, joint_cols = corrected_dh_arrays(system.robot, system.params, st.c)
        theta = st.theta if st.theta is not None else a.theta
        plane = system.plane
        self._one_call_args = (
            (FIT_HALF_SPAN_S, MIN_HALF_WINDOW, float(a.outlier_px), dh, bool(system.robot.modified), T_last, joint_cols,
             np.array(system.params, dtype=I8), writable(theta), float(a.skew), st.theta is not None, writable(st.X),
             float(st.dz), float(st.da)),
            (writable(plane.normal), float(plane.offset), writable(plane.E)),
            (float(system.pixel_sigma), ROBUST_CODES[system.robust], float(system.robust_k), float(system.joint_sigma)))
        return self._one_call_args

    def _start_reference(self, p2: np.ndarray) -> bool:
        """A first reference through points (P, 2): a quadratic along their main axis (the anchor had no line)."""
        if len(p2) < _MIN_CONTINUE:
            return False
        mean = p2.mean(axis=0)
        axis = np.linalg.svd(p2 - mean, full_matrices=False)[2][0]
        normal = np.array([-axis[1], axis[0]])
        t, y = (p2 - mean) @ axis, (p2 - mean) @ normal
        if np.ptp(t) < 0.01:
            return False
        a = _polyfit(t, y, 2)
        tt = np.linspace(t.min() - _PAD, t.max() + _PAD, 200)
        poly = mean + tt[:, None] * axis + (a[0] + a[1] * tt + a[2] * tt * tt)[:, None] * normal
        self._grow(ReferenceCurve.from_polyline(poly, self.anchor.knot_spacing), 0)
        return True

    def _continue_reference(self, p2: np.ndarray) -> tuple:
        """Continue the reference past its ends where points (P, 2) lie beyond them.

        Returns the points' foot on the final curve (``ReferenceCurve.foot``).
        """
        s_guess = self._s_last if len(self._s_last) == len(p2) else None
        for _ in range(20):
            foot = self.curve.foot(p2, s_guess)
            s, L = foot[0], self.curve.length
            shift = None
            for at_end, past in ((True, s >= L - _END_MARGIN), (False, s <= _END_MARGIN)):
                if past.sum() >= _MIN_CONTINUE:
                    shift = self._continue_at(at_end, p2[past])
                    if shift is not None:
                        break
            if shift is None:
                break
            s_guess = s + shift * self.curve.knot_spacing  # the old foot points, on the new curve's arc length
        self._s_last = s
        return foot

    def _continue_at(self, at_end: bool, p2: np.ndarray) -> int | None:
        """Continue the reference past one end towards points (P, 2) beyond it. Returns the coefficient shift
        (``ReferenceCurve.continued``), or None: they are not its continuation, or too much was added already.

        The continuation follows the points (it reaches only ``_PAD`` past them): the offsets' smoothness
        prior lets them absorb millimetres, not a curvature the reference got wrong (tried: extrapolating
        5 cm ahead of the followed line biased dz by 5 sigma over a lap).
        """
        i = -1 if at_end else 0
        T = self.curve.tangent[i] * (1.0 if at_end else -1.0)  # outward
        d = p2 - self.curve.xy[i]
        t, y = d @ T, d @ np.array([-T[1], T[0]])
        near = int(np.argmin(t))
        gap = max(float(t[near]), 0.0)
        if gap > _MAX_JOIN or abs(y[near]) > _MAX_GAP + 0.3 * gap:
            return None  # not ahead of this end
        use = (t > -_END_MARGIN) & (t < gap + _PIECE)
        if use.sum() < _MIN_CONTINUE or t[use].max() <= _END_MARGIN:
            return None
        length = float(t[use].max()) + _PAD
        span = np.ptp(t[use])
        if gap <= _MAX_GAP:
            # The line goes on from the end: a quadratic through the points in the end's frame, turned onto
            # the end's tangent over _BLEND (C1 at t = 0).
            a = _polyfit(t[use], y[use], 2 if span > 0.01 else 1 if span > 0.003 else 0)  # [a0, a1, a2]

            def lateral(tt):
                x = np.minimum(tt / _BLEND, 1.0)
                return a[0] + a[1] * tt + a[2] * tt * tt - (a[0] + a[1] * tt) * (1.0 - 3.0 * x**2 + 2.0 * x**3)
        else:
            # Another piece of line ahead (the following started away from where the test motion was): joined
            # across the gap as the batch reference joins pieces, onto the straight line through its points.
            a = _polyfit(t[use], y[use], 1 if span > 0.003 else 0)

            def lateral(tt):
                x = np.minimum(tt / gap, 1.0)
                return (a[0] + a[1] * tt) * (3.0 * x**2 - 2.0 * x**3)

        try:
            curve, shift = self.curve.continued(at_end, length, lateral)
        except EyesyncError:
            return None
        added = curve.n_coefficients - self.curve.n_coefficients
        if self.added_coefs + added > _MAX_NEW_COEFS:
            return None
        self._grow(curve, shift)
        self.added_coefs += added
        return shift

    def _grow(self, curve, shift: int) -> None:
        """Re-index the normal equations for ``curve`` (old coefficient i is its i + shift), add the new ones' priors."""
        c, K0, K = self.n_cal, (self.curve.n_coefficients if self.curve is not None else 0), curve.n_coefficients
        n = c + K
        info, H, eta = _embedded(self.info, c, shift, n), _embedded(self.H, c, shift, n), np.zeros(n)
        eta[:c], eta[c + shift:c + shift + K0] = self.eta[:c], self.eta[c:]
        w = np.zeros(K)
        w[shift:shift + K0] = self.coefs
        # The new coefficients start on the straight continuation of the old ones (a line is exact for the
        # spline: the smoothness prior is at rest there).
        after = np.arange(shift + K0, K)
        before = np.arange(shift)
        if K0 > 1:
            w[after] = self.coefs[-1] + (self.coefs[-1] - self.coefs[-2]) * (after - (shift + K0 - 1))
            w[before] = self.coefs[0] - (self.coefs[1] - self.coefs[0]) * (shift - before)
        # The batch solve's priors on every coefficient (service/line_problem.py): a weak one on each offset,
        # one on each second difference; here on those the added coefficients take part in.
        new = np.concatenate([before, after])
        cfg = self.anchor
        info[c + new, c + new] += 1.0 / cfg.offset_prior_sigma**2
        eta[c + new] -= w[new] / cfg.offset_prior_sigma**2
        rows = [r for r in range(K - 2) if r < shift or r + 2 >= shift + K0]
        if rows:
            D = np.zeros((len(rows), K))
            for j, r in enumerate(rows):
                D[j, r:r + 3] = [1.0, -2.0, 1.0]
            info[c:, c:] += D.T @ D / cfg.smoothness_sigma**2
            eta[c:] -= D.T @ (D @ w) / cfg.smoothness_sigma**2
        self.info, self._H, self.eta, self.coefs, self.curve = info, H, eta, w, curve
        self._band = max(self._band, 2 if rows else 0)  # the second differences' prior on added coefficients
        self._state = dataclasses.replace(self.anchor.state, coefs=w)
        self._shift += shift
        if shift and len(self._s_last):
            self._s_last = self._s_last + shift * curve.knot_spacing

    def relinearized(self) -> "IncrementalLine":
        """An empty copy linearized at this one's estimate: fold the same frames into it again for another
        Gauss-Newton pass (the live service does when the estimate has moved far from its linearization point).

        X, dt, dz, da and the anchor's curve coefficients move to the estimate; the anchor's prior information
        stays centred on the anchor (its gradient at the new point, ``-info d``, starts the new right-hand
        side); a curve continued live is continued again by the frames. The coefficients must move with the
        rest: held at the anchor's, repeated passes on the example's first pass along the line ran away
        (dt 0.9 ms, dz -0.044 for 10 ms and 0.040) instead of converging, as dz rescales the points they fit.
        """
        dx = self.step() if self.frames else np.zeros(len(self.eta))
        d = self.prior_offset + dx[:9]  # from the batch solution
        c, K0 = self.n_cal, len(self._coefs0)
        w = (self.coefs + dx[c:])[self._shift:self._shift + K0]  # the anchor's coefficients at the estimate
        st = self.anchor.state
        dt0, dz0, da0 = np.array([st.dt, st.dz, st.da]) - self.prior_offset[6:9]
        state = dataclasses.replace(st, X=gtsam.Pose3(self._X0).retract(d[:6]).matrix(), dt=float(dt0 + d[6]),
                                    dz=float(dz0 + d[7]), da=float(da0 + d[8]), coefs=w)
        new = IncrementalLine(dataclasses.replace(self.anchor, state=state))
        new.prior_offset, new._X0, new._coefs0 = d, self._X0, self._coefs0
        new.relinearized_frames = self.frames
        new.refolded = self.refolded + self.frames
        offset = np.zeros(len(new.info))
        offset[:9], offset[c:] = d, w - self._coefs0
        new.eta = -new.info @ offset
        return new

    def relinearization_due(self, threshold_sigma: float) -> bool:
        """Whether another pass (``relinearized``) is due: the last estimate moved more than ``_PASS_AT`` of
        ``threshold_sigma`` from this linearization point (in its own sigmas), a frame came since this pass was
        made, and the passes since the anchor have folded at most ``_REFOLDS_PER_FRAME`` times as many frames
        again as there are (their cost, however long it lasts).

        Gauss-Newton from an anchor far from what the new frames say needs a few passes. Taken whenever the step
        is past the threshold they converge within a few frames, and then each new frame stays near the
        linearization point, so most need none (~2 folds a frame over the example's cuts, 1.6 before). A pass
        only once half as many frames again had come since the last (before) left the estimate 20-40 of the
        batch's sigmas off between passes on the example's test motion (an anchor of 14 frames, 16 ms off in dt),
        and 210 in a live run. Tried and dropped (benchmarks/live_fold_accuracy.py, docs/benchmarks.md): passes
        judged by the frames' real cost, Levenberg-Marquardt style (each pass continues the reference past its
        ends from its own points, its added coefficients at rest, so the cost is not one function across passes:
        most good passes were refused), and by Deuflhard's natural monotonicity test (the Gauss-Newton step
        from the pass shorter than from here: the early passes were refused, the cut-14 anchor stayed ~90 sigma
        off).
        """
        return (self.frames > self.relinearized_frames and self.divergence_sigma > _PASS_AT * threshold_sigma
                and self.refolded + self.frames <= _REFOLDS_PER_FRAME * self.frames)

    def names(self) -> list[str]:
        """One name per unknown of the live system (``"X[2]"``, ``"dz"``, ``"coefs[17]"``), for its errors."""
        K = self.curve.n_coefficients if self.curve is not None else 0
        blocks = [b for b in self.anchor.prior.blocks if b.key != COEF_KEY] + ([curve_block(K)] if K else [])
        return [b.name if b.dim == 1 else f"{b.name}[{i}]" for b in blocks for i in range(b.dim)]

    def step(self) -> np.ndarray:
        """The Gauss-Newton step from the anchor (n,): the anchor is the batch optimum, its gradient zero."""
        if self.frames == 0:
            return np.zeros(len(self.eta))
        return self.step_and_covariance(1)[0]

    def covariance(self) -> np.ndarray:
        return covariance(self.info + self.H, pseudo=True)

    def step_and_covariance(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``step()`` and the covariance of the first ``k <= n_cal`` variables, from one factorization.

        The coefficients eliminated first by their band (``factors.kernels.arrow``: O(K) in the line's
        coefficients, where a dense Cholesky was O(K^3) at every published estimate, up to 250 a second);
        the dense scaled Cholesky where the band is wide or the system not positive definite (it raises
        ``NotPositiveDefinite`` naming the free unknowns).
        """
        if self.frames == 0:
            return np.zeros(len(self.eta)), self.covariance()[:k, :k]
        c = self.n_cal
        K = len(self.eta) - c
        if K > 0 and 2 * (self._band + 1) <= K and k <= c:
            from eyesync.factors.kernels.arrow import arrow_step  # numba loads at the first estimate

            ok, dx, cov = arrow_step(self.info, self._H, self.eta, c, self._band, k)
            if ok:
                return dx, cov
        f = scaled_cholesky(self.info + self.H, names=self.names, what="live line step")
        return f.solve(self.eta), f.leading_covariance(k)

    def estimate(self, anchor_estimate: dict) -> dict:
        """``anchor_estimate`` (the batch solve's Estimate) moved by the frames folded in since."""
        est = dict(anchor_estimate)
        if self.frames == 0:
            return est
        dx, cov = self.step_and_covariance(9)
        self.divergence_sigma = float(np.max(np.abs(dx[:9]) / np.sqrt(np.maximum(np.diag(cov)[:9], 1e-300))))
        X = gtsam.Pose3(self.anchor.state.X).retract(dx[:6])
        if est.get("T_flange_camera") is not None:
            C = hand_eye_covariance_flange(X, cov[:6, :6])
            s = np.sqrt(np.diag(C))
            est["T_flange_camera"] = X.matrix().tolist()
            est["hand_eye_sigma"] = {"rot": s[:3].tolist(), "trans": s[3:].tolist()}
            est["hand_eye_covariance"] = C.tolist()
        st = self.anchor.state
        for i, (name, v0) in enumerate((("time_offset", st.dt), ("scale_error", st.dz), ("rotation_error", st.da))):
            if est.get(name, {}).get("value") is not None:
                est[name] = {"value": float(v0 + dx[6 + i]), "sigma": float(np.sqrt(cov[6 + i, 6 + i]))}
        return est


def joint_step(stamps: np.ndarray) -> float:
    """The joint sampling step (s): median of the last 10 steps; 1 ms, a conservative guess, if fewer."""
    return float(np.median(np.diff(stamps[-11:]))) if len(stamps) > 10 else 1e-3


@dataclass
class Refolded:
    """The line frames after a batch solve's snapshot, folded at its anchor by the solver process."""
    live: IncrementalLine
    folded: list[int]  # their indices in the service's forwarded stream


def refold_at(anchor: LineAnchor, frames: list[tuple[int, LineDetection]],
              joints: tuple[np.ndarray, np.ndarray], live: IncrementalLine | None = None, *,
              deadline: float = np.inf) -> tuple[IncrementalLine, list[int]]:
    """A new anchor's live updater with the line frames it has not seen folded in.

    ``frames``: (index in the service's stream, detection) of the frames the anchor's batch solve did not
    use (and ``live``, if given, has not folded yet); those whose joint states have all arrived
    (``joints_after`` samples past ``stamp + dt``, the service's rule) are folded, ``REFOLD_CHUNK`` at a
    time as the service would, the oldest first, until ``time.perf_counter()`` passes ``deadline``.
    Returns the updater and the indices folded into it now (the service folds the others: those whose joint
    states had not come, those past the deadline, and those the fold left).
    """
    live = IncrementalLine(anchor) if live is None else live
    stamps = joints[0]
    step = joint_step(stamps)
    if len(stamps) < 2 * joints_after(step) or not frames:
        return live, []
    lag = anchor.state.dt + joints_after(step) * step
    ready = sorted((f for f in frames if f[1].stamp + lag <= stamps[-1]), key=lambda f: f[0])
    done, folded = 0, []
    while done < len(ready) and time.perf_counter() < deadline:
        chunk = ready[done:done + REFOLD_CHUNK]
        fold = live.fold([d for _, d in chunk], joints)
        folded += [chunk[k][0] for k in fold.kept]  # those it left wait for the service (its fold leaves them too)
        done += REFOLD_CHUNK
    return live, folded
