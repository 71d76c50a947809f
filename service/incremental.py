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
that iSAM2 re-eliminates from all of its factors at each update (shared/NOTES.md: O(N) updates, and a
fallback to full relinearization); a running sum of per-frame Hessians is the same algebra in O(1).
The linearization is refreshed by the next batch solve, which then replaces the anchor; the frames
that arrived after the batch solve's snapshot are linearized again at the new anchor.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.linalg

from service.dense_solver import covariance
from service.estimate import hand_eye_covariance_flange
from service.graph import COEF_KEY, DA_KEY, DT_KEY, DZ_KEY, INTRINSICS_KEY, OFFSETS_KEY, X_KEY
from service.line_problem import line_images_at
from service.line_system import LineState, LineSystem
from service.messages import LineDetection

# Points this close to an end of the reference curve (m) are not folded in: the curve does not reach
# past its ends, so their residuals would be wrong.
_END_MARGIN = 2e-3
_MIN_POINTS = 5  # points a frame needs inside the reference to be folded in


@dataclass
class LineAnchor:
    """What a batch solve hands the live updater (picklable: it crosses from the solver process).

    ``info`` is the inverse of the batch's marginal covariance over ``[X, dt, dz, da, c, theta, coefs]``;
    ``system`` is the batch's line system without its images and joint states.
    """

    system: LineSystem
    state: LineState
    info: np.ndarray  # (n, n)
    theta: np.ndarray  # intrinsics the rays are undistorted with
    skew: float
    outlier_px: float

    @classmethod
    def from_solution(cls, block, values: gtsam.Values, marginals, theta: np.ndarray, skew: float,
                      outlier_px: float) -> "LineAnchor":
        keys = ([X_KEY, DT_KEY, DZ_KEY, DA_KEY] + ([OFFSETS_KEY] if block.has_c else [])
                + ([INTRINSICS_KEY] if block.n_theta else []) + [COEF_KEY])
        sl = marginals.layout.slices
        idx = np.concatenate([np.arange(sl[k].start, sl[k].stop) for k in keys])
        C = marginals.cov[np.ix_(idx, idx)]
        info = covariance(0.5 * (C + C.T))  # the inverse, by the same scaled Cholesky
        system = dataclasses.replace(block.system, images=None, joints=None, freeze_weights=False)
        return cls(system, block.state(values), 0.5 * (info + info.T), np.asarray(theta), skew, outlier_px)

    @property
    def n_cal(self) -> int:
        return self.state.n_cal


@dataclass
class FrameFold:
    """The result of folding frames in: how many were used, how many must wait for a batch solve."""

    used: int
    waiting: int


class IncrementalLine:
    """Running normal equations of the frames since ``anchor``; ``estimate()`` gives the live answer."""

    def __init__(self, anchor: LineAnchor):
        self.anchor = anchor
        n = len(anchor.info)
        self.H = np.zeros((n, n))
        self.eta = np.zeros(n)
        self.frames = 0

    def fold(self, dets: list[LineDetection], joints: tuple[np.ndarray, np.ndarray]) -> FrameFold:
        """Linearize ``dets`` at the anchor and add them. ``joints`` must cover each ``stamp + dt``."""
        a = self.anchor
        st = a.state
        system = dataclasses.replace(a.system, images=None, joints=joints)
        theta = st.theta if st.theta is not None else a.theta
        images, s = line_images_at(dets, system, st.X, st.dt, st.c, theta, a.skew, a.outlier_px,
                                   refine_intrinsics=st.theta is not None)
        # Points whose foot falls at an end of the reference are dropped (their residual would be
        # measured to the clipped end point); a frame left with too few points waits for a batch solve.
        inside = (s >= _END_MARGIN) & (s <= a.system.curve.length - _END_MARGIN)
        counts = np.bincount(images.image[inside], minlength=images.n_images)
        keep = np.flatnonzero(counts >= _MIN_POINTS)
        if len(keep) == 0:
            return FrameFold(0, len(dets))
        pts = inside & np.isin(images.image, keep)
        system.images = images.points(pts, keep)
        system.seed_foot_points(s[pts])  # found above: the evaluation needs no KD-tree search
        ln = system.evaluate(st, jacobians=True)
        c = a.n_cal
        self.H[:c, :c] += ln.H_cal
        self.H[:c, c:] += ln.H_cal_w
        self.H[c:, :c] += ln.H_cal_w.T
        self.H[c:, c:] += ln.H_w
        self.eta[:c] += ln.eta_cal
        self.eta[c:] += ln.eta_w
        self.frames += len(keep)
        return FrameFold(len(keep), len(dets) - len(keep))

    def step(self) -> np.ndarray:
        """The Gauss-Newton step from the anchor (n,): the anchor is the batch optimum, its gradient zero."""
        if self.frames == 0:
            return np.zeros(len(self.eta))
        A = self.anchor.info + self.H
        d = np.sqrt(np.diag(A))
        cf = scipy.linalg.cho_factor(A / np.outer(d, d), lower=True, check_finite=False)
        return scipy.linalg.cho_solve(cf, self.eta / d, check_finite=False) / d

    def covariance(self) -> np.ndarray:
        return covariance(self.anchor.info + self.H)

    def estimate(self, anchor_estimate: dict) -> dict:
        """``anchor_estimate`` (the batch solve's Estimate) moved by the frames folded in since."""
        est = dict(anchor_estimate)
        if self.frames == 0:
            return est
        dx, cov = self.step(), self.covariance()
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
