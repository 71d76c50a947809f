"""Flange poses instead of joint angles, board poses instead of corners (contract v2): their graph and solve.

A robot that reports only its tool pose (e.g. from tf) sends ``flange_pose``; a vision side that reports
only a board pose (e.g. an ArUco node) sends ``camera/target_pose``. Every camera image, a board pose or
corners, is seen from the flange pose interpolated at its ``stamp + dt`` (``factors.flange_interpolation``),
with dt in its factor whether the robot stood or moved. Unknowns: X, ``T_base_target``, dt and, with
corners and camera sigmas, the intrinsics. What these inputs cannot give is said, not guessed: no kinematic
corrections (no joint angles), no intrinsics from board poses (no pixels), no line solve (it needs joints).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np

from eyesync.factors.errors import EyesyncError
from eyesync.factors.flange_board_factor import flange_board_factor
from eyesync.factors.flange_interpolation import covered, interpolate_flange
from eyesync.factors.initialisation import board_pose_in_base, board_pose_pnp, hand_eye_opencv
from eyesync.factors.pose_pair_factor import pose_pair_factor, pose_pair_residual
from eyesync.service.estimate import make_estimate
from eyesync.service.graph import DT_KEY, INTRINSICS_KEY, TARGET_KEY, X_KEY, Problem, ProblemSpec, intrinsics_prior_sigmas
from eyesync.service.joint_buffer import SeqWindow
from eyesync.service.messages import FlangePose, Setup, TargetDetection, TargetPose, check_seq
from eyesync.service.solver import levenberg_marquardt, marginals

log = logging.getLogger(__name__)

INIT_SPACING = 0.5  # s between the images the closed-form hand-eye starts from (consecutive ones barely turn)
MAX_INIT_VIEWS = 200
SOKAL_WINDOW = 5.0  # Sokal's automatic window: sum autocorrelations up to lag M >= 5 tau


def integrated_autocorrelation_time(r: np.ndarray) -> float:
    """Largest integrated autocorrelation time (in samples, >= 1) over the columns of ``r`` (N, m).

    ``tau = 1 + 2 sum_{k=1..M} rho_k`` with Sokal's window (the smallest M >= 5 tau(M)). N samples with
    that correlation carry the information of N / tau independent ones.
    """
    n = len(r)
    if n < 8:
        return 1.0
    x = r - r.mean(axis=0)
    f = np.fft.rfft(x, 2 * n, axis=0)  # zero-padded: the linear, not circular, autocovariance
    acov = np.fft.irfft(f * np.conj(f), axis=0)[:n]
    rho = acov / np.maximum(acov[0], 1e-300)
    worst = 1.0
    for col in rho.T:
        tau = 1.0 + 2.0 * np.cumsum(col[1:])
        m = np.arange(1, n)
        stop = np.flatnonzero(m >= SOKAL_WINDOW * tau)
        worst = max(worst, float(tau[stop[0]] if len(stop) else tau[-1]))
    return worst


@dataclass
class PoseInputs:
    """The flange poses and board poses received, each stream checked for repeated ``seq``."""

    flange: list[FlangePose] = field(default_factory=list)
    targets: list[TargetPose] = field(default_factory=list)
    # Duplicates by every topic's rule (``messages.check_seq``: seq and stamp both seen; a restarted sender
    # counting from 0 again sends new stamps, and its data is kept).
    _seen: dict = field(default_factory=lambda: {"flange_pose": SeqWindow(None), "camera/target_pose": SeqWindow(None)})

    def add(self, topic: str, msg: FlangePose | TargetPose) -> None:
        """Keep one message; the same one twice is a MessageError ``duplicate``."""
        check_seq(topic, msg, self._seen[topic])
        (self.flange if isinstance(msg, FlangePose) else self.targets).append(msg)

    def flange_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stamps (K,), ``T_base_flange`` (K, 4, 4) and ``[sigma_rot, sigma_trans]`` (K, 2), by stamp.

        A sample whose stamp repeats an earlier one is dropped (interpolation needs increasing stamps).
        """
        if not self.flange:
            return np.zeros(0), np.zeros((0, 4, 4)), np.zeros((0, 2))
        msgs = sorted(self.flange, key=lambda m: m.stamp)
        t = np.array([m.stamp for m in msgs])
        keep = np.concatenate([[True], np.diff(t) > 0])
        msgs = [m for m, k in zip(msgs, keep) if k]
        return (t[keep], np.stack([m.T_base_flange for m in msgs]),
                np.array([[m.sigma_rot, m.sigma_trans] for m in msgs]))


@dataclass
class PoseInputConfig:
    """What the pose-input solve takes from ``EstimatorConfig``."""

    dt_prior_sigma: float
    max_gap: float
    pixel_sigma: float
    robust: str
    robust_k: float
    init_method: str
    undetermined_ratio: float


def _initial_hand_eye(setup: Setup, T_bf: list[np.ndarray], T_ct: list[np.ndarray], stamps: np.ndarray,
                      method: str) -> np.ndarray:
    """OpenCV's closed form on images ``INIT_SPACING`` s apart, else the Setup's prior."""
    order = np.argsort(stamps)
    pick, last = [], -np.inf
    for i in order:
        if stamps[i] - last >= INIT_SPACING:
            pick.append(i)
            last = stamps[i]
    if len(pick) > MAX_INIT_VIEWS:
        pick = [pick[j] for j in np.linspace(0, len(pick) - 1, MAX_INIT_VIEWS).astype(int)]
    if len(pick) >= 3:
        try:
            X = hand_eye_opencv([T_bf[i] for i in pick], [T_ct[i] for i in pick], method)
            if abs(np.linalg.det(X[:3, :3]) - 1.0) < 1e-6:
                return X
        except EyesyncError:
            pass
    if setup.hand_eye_prior is not None:
        return np.array(setup.hand_eye_prior.T_flange_camera)
    raise EyesyncError(f"cannot initialise the hand-eye from {len(pick)} image(s) {INIT_SPACING} s apart without "
                       f"a hand_eye_prior")


def solve_pose_inputs(setup: Setup, poses: PoseInputs, detections: list[TargetDetection], cfg: PoseInputConfig,
                      stats_extra: dict) -> dict:
    """The Estimate (contract dict) from flange poses and board poses and/or corner detections.

    Parameters
    ----------
    setup : Setup
        Its camera is the intrinsics' prior; its ``hand_eye_prior``, if any, X's prior.
    poses : PoseInputs
        Flange poses (needed) and board poses.
    detections : list of TargetDetection
        Corner detections, seen from the interpolated flange poses as well.
    cfg : PoseInputConfig
    stats_extra : dict
        Counts the caller adds to ``Estimate.stats`` (rejections, line detections left unused).
    """
    stamps_f, T_bf, sigma_f = poses.flange_arrays()
    if len(stamps_f) < 2:
        raise EyesyncError(f"{len(stamps_f)} flange pose(s): at least 2 are needed to place camera images in time")
    margin = 2.0 * cfg.dt_prior_sigma
    tp = sorted(poses.targets, key=lambda m: m.stamp)
    t_tp = np.array([m.stamp for m in tp])
    ok_tp = covered(stamps_f, t_tp, margin, cfg.max_gap) if tp else np.zeros(0, bool)
    tp = [m for m, ok in zip(tp, ok_tp) if ok]
    dets = sorted(detections, key=lambda d: d.stamp)
    ok_det = covered(stamps_f, np.array([d.stamp for d in dets]), margin, cfg.max_gap) if dets else np.zeros(0, bool)
    dets = [d for d, ok in zip(dets, ok_det) if ok]
    skipped = int((~ok_tp).sum() + (~ok_det).sum())
    if not tp and not dets:
        raise EyesyncError(f"no camera image within the flange poses' time span (with dt up to {margin} s and gaps "
                           f"up to {cfg.max_gap} s): {skipped} image(s) skipped")

    # Initial values at dt = 0.
    T_ct_tp = np.stack([m.T_camera_target for m in tp]) if tp else np.zeros((0, 4, 4))
    T_ct_det = [board_pose_pnp(setup.camera, d.corners, d.object_points) for d in dets]
    t_all = np.concatenate([[m.stamp for m in tp], [d.stamp for d in dets]])
    T_ct_all = list(T_ct_tp) + T_ct_det
    A0 = list(interpolate_flange(stamps_f, T_bf, t_all)[0])
    X0 = _initial_hand_eye(setup, A0, T_ct_all, t_all, cfg.init_method)
    T_bt0 = board_pose_in_base(A0, X0, T_ct_all)

    graph, values, prior_sigmas = gtsam.NonlinearFactorGraph(), gtsam.Values(), {}
    values.insert(X_KEY, gtsam.Pose3(X0))
    values.insert(TARGET_KEY, gtsam.Pose3(T_bt0))
    values.insert(DT_KEY, np.zeros(1))
    if setup.hand_eye_prior is not None:
        X_prior, s_rot, s_trans = setup.hand_eye_prior.T_flange_camera, setup.hand_eye_prior.sigma_rot, \
            setup.hand_eye_prior.sigma_trans
    else:  # weak: a degenerate motion then shows as "undetermined", not as a singular system
        X_prior, s_rot, s_trans = X0, 1.0, 1.0
    sig_X = np.array([s_rot] * 3 + [s_trans] * 3)
    graph.add(gtsam.PriorFactorPose3(X_KEY, gtsam.Pose3(X_prior), gtsam.noiseModel.Diagonal.Sigmas(sig_X)))
    prior_sigmas[X_KEY] = sig_X
    graph.add(gtsam.PriorFactorVector(DT_KEY, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, cfg.dt_prior_sigma)))
    prior_sigmas[DT_KEY] = np.array([cfg.dt_prior_sigma])
    key_theta = None
    if dets and setup.camera_sigma is not None:
        key_theta = INTRINSICS_KEY
        sig_k = intrinsics_prior_sigmas(setup.camera, setup.camera_sigma)
        values.insert(INTRINSICS_KEY, setup.camera.theta)
        graph.add(gtsam.PriorFactorVector(INTRINSICS_KEY, setup.camera.theta, gtsam.noiseModel.Diagonal.Sigmas(sig_k)))
        prior_sigmas[INTRINSICS_KEY] = sig_k
    n_priors = graph.size()
    sigma_tp = np.array([[m.sigma_rot, m.sigma_trans] for m in tp])
    if tp:
        graph.add(pose_pair_factor(T_ct_tp, t_tp[ok_tp], sigma_tp, stamps_f, T_bf, sigma_f, X_KEY, TARGET_KEY, DT_KEY,
                                   X0, T_bt0, 0.0, cfg.robust, cfg.robust_k))
    pixel_sigma = setup.pixel_sigma or cfg.pixel_sigma
    for d in dets:
        graph.add(flange_board_factor(d.corners, d.object_points, d.stamp, stamps_f, T_bf, sigma_f, X_KEY,
                                      TARGET_KEY, DT_KEY, key_theta, setup.camera.theta, setup.camera.skew,
                                      pixel_sigma, gtsam.Pose3(X0), gtsam.Pose3(T_bt0), 0.0, cfg.robust,
                                      cfg.robust_k))

    values, info = levenberg_marquardt(graph, values)
    tau = 1.0
    if tp:
        # Pose errors of a tracker are correlated from image to image (ethz: 0.6 at a 1 s lag), so the images
        # are not independent measurements: the covariance is scaled by the residuals' integrated
        # autocorrelation time (N images count as N / tau), and the pose factor solved again with it.
        e = _whitened_residuals(T_ct_tp, t_tp[ok_tp], sigma_tp, stamps_f, T_bf, values)
        tau = integrated_autocorrelation_time(e)
        if tau > 1.0:
            graph.replace(n_priors, pose_pair_factor(
                T_ct_tp, t_tp[ok_tp], sigma_tp, stamps_f, T_bf, sigma_f, X_KEY, TARGET_KEY, DT_KEY,
                values.atPose3(X_KEY).matrix(), values.atPose3(TARGET_KEY).matrix(),
                float(values.atVector(DT_KEY)[0]), cfg.robust, cfg.robust_k, variance_scale=tau))
            values, info2 = levenberg_marquardt(graph, values)
            info.iterations += info2.iterations
            info.seconds += info2.seconds
            info.final_error, info.converged = info2.final_error, info2.converged
    cov = marginals(graph, values)
    problem = Problem(graph, values, prior_sigmas, len(tp) + len(dets))
    spec = ProblemSpec(robot=None, camera=setup.camera, pixel_sigma=pixel_sigma, joint_sigma=0.0,
                       camera_sigma=setup.camera_sigma if key_theta else None, dt_prior_sigma=cfg.dt_prior_sigma)
    stats = {
        "joint_states": 0,
        "flange_poses": len(poses.flange),
        "target_poses": len(poses.targets),
        "target_poses_used": len(tp),
        "target_detections": len(detections),
        "target_detections_used": len(dets),
        "views_skipped": {"no_flange_poses_at_stamp": skipped} if skipped else {},
        "factors": graph.size(),
        "rms_reprojection_px": None,
        "target_pose_residual": _pose_residual_stats(tp, t_tp[ok_tp], stamps_f, T_bf, values),
        "target_pose_correlation": {"integrated_autocorrelation_time_images": tau,
                                    "sigma_inflation": float(np.sqrt(tau))} if tp else None,
        **stats_extra,
        "solver": {"iterations": info.iterations, "seconds": round(info.seconds, 4),
                   "initial_error": info.initial_error, "final_error": info.final_error,
                   "converged": info.converged},
    }
    est = make_estimate(spec, problem, values, cov, stats, float(stamps_f[-1]), cfg.undetermined_ratio)
    if key_theta is None:
        est["stats"]["undetermined"]["intrinsics"] = (
            "held at the Setup's camera: board poses carry no pixels to refine them" if not dets else
            "held at the Setup's camera: it gives no camera.sigma")
    return est


def _whitened_residuals(T_ct, stamps, sigma_tp, stamps_f, T_bf, values) -> np.ndarray:
    """Board-pose residuals (N, 6) at ``values``, each component in its message's sigmas, in time order."""
    e, _ = pose_pair_residual(T_ct, stamps, stamps_f, T_bf, values.atPose3(X_KEY).matrix(),
                              values.atPose3(TARGET_KEY).matrix(), float(values.atVector(DT_KEY)[0]))
    return e / np.repeat(sigma_tp, 3, axis=1)


def _pose_residual_stats(tp: list[TargetPose], stamps: np.ndarray, stamps_f, T_bf, values) -> dict | None:
    """RMS of the board-pose residuals at the solution, rotation (rad) and translation (m), and chi2/dof."""
    if not tp:
        return None
    T_ct = np.stack([m.T_camera_target for m in tp])
    dt = float(values.atVector(DT_KEY)[0])
    e, _ = pose_pair_residual(T_ct, stamps, stamps_f, T_bf, values.atPose3(X_KEY).matrix(),
                              values.atPose3(TARGET_KEY).matrix(), dt)
    sig = np.array([[m.sigma_rot] * 3 + [m.sigma_trans] * 3 for m in tp])
    return {"rms_rot_rad": float(np.sqrt(np.mean(e[:, :3] ** 2))),
            "rms_trans_m": float(np.sqrt(np.mean(e[:, 3:] ** 2))),
            "chi2_per_component": float(np.mean((e / sig) ** 2))}
