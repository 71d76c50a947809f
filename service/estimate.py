"""A solved graph as the contract's Estimate, with sigmas from the marginal covariances.

A quantity the data did not determine is ``null`` with a reason in
``stats["undetermined"]``: "determined" means the data shrank the prior's
uncertainty, in every direction of the quantity, to below ``ratio`` of it.
"""

from __future__ import annotations

import gtsam
import numpy as np

from service.graph import DA_KEY, DT_KEY, DZ_KEY, INTRINSICS_KEY, OFFSETS_KEY, TARGET_KEY, X_KEY, Problem, ProblemSpec, param_name


def worst_sigma_ratio(cov: np.ndarray, prior_sigma: np.ndarray) -> float:
    """Largest posterior/prior sigma ratio over all directions: ``sqrt(max eig(D^-1 C D^-1))``."""
    d = 1.0 / np.asarray(prior_sigma)
    return float(np.sqrt(max(np.linalg.eigvalsh(cov * np.outer(d, d)).max(), 0.0)))


def hand_eye_covariance_flange(X: gtsam.Pose3, cov: np.ndarray) -> np.ndarray:
    """GTSAM's right-tangent covariance of X (camera frame) moved to the flange frame (6, 6), [rot, trans]."""
    R = X.rotation().matrix()
    B = np.zeros((6, 6))
    B[:3, :3] = R  # rotation: Exp(w_f) X = X Exp(R^T w_f)
    B[3:, 3:] = R  # translation: t + R v
    return B @ cov @ B.T


def _unknown(reason: str, undetermined: dict, name: str) -> dict:
    undetermined[name] = reason
    return {"value": None, "sigma": None}


def make_estimate(spec: ProblemSpec, problem: Problem, values: gtsam.Values, marginals: gtsam.Marginals,
                  stats: dict, stamp: float, ratio: float) -> dict:
    """The Estimate dict (JSON-ready) of a solved board problem."""
    undetermined: dict[str, str] = {}
    est: dict = {"stamp": stamp}

    X = values.atPose3(X_KEY)
    cov_X = marginals.marginalCovariance(X_KEY)
    r = worst_sigma_ratio(cov_X, problem.prior_sigmas[X_KEY])
    if r > ratio:
        est["T_flange_camera"] = None
        est["hand_eye_sigma"] = None
        undetermined["T_flange_camera"] = (
            f"the board views do not determine the hand-eye (posterior/prior sigma {r:.2f} in its worst direction): "
            f"{problem.n_views} view(s); take at least 3 with rotations about different axes")
    else:
        C = hand_eye_covariance_flange(X, cov_X)
        s = np.sqrt(np.diag(C))
        est["T_flange_camera"] = X.matrix().tolist()
        est["hand_eye_sigma"] = {"rot": s[:3].tolist(), "trans": s[3:].tolist()}
        est["hand_eye_covariance"] = C.tolist()

    weak = stats.get("weakly_excited", [])
    for name, key in (("time_offset", DT_KEY), ("scale_error", DZ_KEY), ("rotation_error", DA_KEY)):
        if name in weak:
            est[name] = _unknown(
                f"the line stayed near the image centre (only {stats['line_points_off_centre']} points more than "
                f"1 cm off it): {name} needs {_WHAT[name]}", undetermined, name)
        elif values.exists(key):
            est[name] = _scalar(name, key, problem, values, marginals, ratio, undetermined)
        else:
            reason = {"time_offset": "no camera images taken while the robot moved",
                      "scale_error": "no line detections", "rotation_error": "no line detections"}[name]
            est[name] = _unknown(reason, undetermined, name)

    est["intrinsics"] = _intrinsics(spec, problem, values, marginals, ratio, undetermined)
    est["intrinsics"]["image_size"] = {"width": spec.camera.width, "height": spec.camera.height}
    est["T_base_target"] = values.atPose3(TARGET_KEY).matrix().tolist() if values.exists(TARGET_KEY) else None
    est["joint_offsets"], est["dh_corrections"] = _joint_offsets(problem, values, marginals, ratio, undetermined)
    stats = dict(stats)
    stats["undetermined"] = undetermined
    est["stats"] = stats
    return est


_WHAT = {
    "time_offset": "the camera images seen while moving (a lateral motion across the line, or board images in motion)",
    "scale_error": "line images at varying lateral positions of the line (the test motion across the line)",
    "rotation_error": "line points seen at several image rows while moving along the line",
}


def _scalar(name, key, problem, values, marginals, ratio, undetermined) -> dict:
    v = float(values.atVector(key)[0])
    s = float(np.sqrt(marginals.marginalCovariance(key)[0, 0]))
    r = s / float(problem.prior_sigmas[key][0])
    if r > ratio:
        undetermined[name] = (f"this data does not determine it (posterior/prior sigma {r:.2f}); "
                              f"it needs {_WHAT[name]}")
        return {"value": None, "sigma": None}
    return {"value": v, "sigma": s}


def _intrinsics(spec, problem, values, marginals, ratio, undetermined) -> dict:
    if not values.exists(INTRINSICS_KEY):
        cam = spec.camera
        return {"K": cam.K.tolist(), "dist": cam.dist.tolist(), "sigma": None, "refined": False}
    theta = values.atVector(INTRINSICS_KEY)
    cov = marginals.marginalCovariance(INTRINSICS_KEY)
    sig = np.sqrt(np.diag(cov))
    cam = spec.camera.with_theta(theta)
    r = worst_sigma_ratio(cov, problem.prior_sigmas[INTRINSICS_KEY])
    if r > ratio:
        undetermined["intrinsics"] = (f"the views refine the intrinsics little beyond their prior "
                                      f"(posterior/prior sigma {r:.2f}): reported with their sigmas")
    return {"K": cam.K.tolist(), "dist": cam.dist.tolist(), "refined": True,
            "sigma": {"fx": sig[0], "fy": sig[1], "cx": sig[2], "cy": sig[3], "dist": sig[4:].tolist()}}


def _joint_offsets(problem, values, marginals, ratio, undetermined) -> dict:
    """Contract ``joint_offsets``: the theta_offset corrections; the other DH ones go to ``dh_corrections``."""
    value: list = [None] * 6
    sigma: list = [None] * 6
    if not values.exists(OFFSETS_KEY):
        undetermined["joint_offsets"] = "kinematic corrections not fitted (kinematics = 'fixed')"
        return {"value": value, "sigma": sigma}, {}
    c = values.atVector(OFFSETS_KEY)
    sig = np.sqrt(np.diag(marginals.marginalCovariance(OFFSETS_KEY)))
    prior = problem.prior_sigmas[OFFSETS_KEY]
    weak, others = [], {}
    for j, index in enumerate(problem.kinematic_params):
        determined = sig[j] / prior[j] <= ratio
        if index % 4 == 0:
            if determined:
                value[index // 4], sigma[index // 4] = float(c[j]), float(sig[j])
            else:
                weak.append(index // 4 + 1)
        elif determined:
            others[param_name(index)] = {"value": float(c[j]), "sigma": float(sig[j])}
    reasons = ["joints 1 and 6: a board calibration cannot separate them (the board pose absorbs joint 1, "
               "the hand-eye joint 6)"]
    if weak:
        reasons.append(f"joints {weak}: these views do not determine them")
    undetermined["joint_offsets"] = "; ".join(reasons)
    return {"value": value, "sigma": sigma}, others
