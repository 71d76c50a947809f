"""View planning: the next joint configurations to measure, from a Setup and the views so far.

The information a view would give is what the project's own factors give at it: the board factor
(``factors.board_factor``) and the robot pose factor (``factors.robot_pose_factor``) linearized at the
candidate, with the corners where the current estimate predicts them (no noise), the flange pose
marginalized (``factors.view_planning.view_information``). The views so far enter through the graph
of the solve (``service.graph.build_board_problem``) linearized at its solution, priors included.

Candidates are camera poses looking at the board from a spherical cap on its face side (tilt from
its normal, azimuth, distance, roll about the optical axis), turned into joint angles by the robot's
IK (``Robot.ik``) from nearby seeds, and kept when

- the joints are inside their limits and away from singularities,
- every link origin stays on the face side of the board plane (clear of the table it lies on),
- every board point projects inside the image with a margin (current X estimate, or the Setup's
  ``hand_eye_prior``), and the sight lines to them miss the arm (no self-occlusion),
- FK of the joint angles gives back the camera pose asked for (IK-consistent).

The criterion is the log det of the information of X and of the kinematic corrections these views
can identify (``factors.identifiability``: pivoted QR on what ``n`` typical candidates would tell,
as ``service.kinematic_model`` does on real data), every other unknown (board pose, intrinsics,
corrections held at the gauge) marginalized; greedy D-optimal selection picks the views.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from functools import partial

import gtsam
import numpy as np

from eyesync.factors.board_factor import board_factor, board_residual
from eyesync.factors.camera import Camera, look_at
from eyesync.factors.errors import EyesyncError
from eyesync.factors.identifiability import data_information, identifiable_subset
from eyesync.factors.kinematics import Robot, se3_log
from eyesync.factors.robot_pose_factor import corrected_robot, robot_pose_factor
from eyesync.factors.view_planning import (d_criterion, greedy_d_optimal, marginal_information, translation_criterion,
                                           view_information)
from eyesync.service.estimate import hand_eye_covariance_flange
from eyesync.service.graph import (INTRINSICS_KEY, OFFSETS_KEY, TARGET_KEY, X_KEY, BoardView, ProblemSpec,
                           build_board_problem, correction_prior_sigmas, flange_key, kinematic_params)

log = logging.getLogger(__name__)

DEFAULT_LIMIT_RAD = np.deg2rad(170.0)
CRITERIA = ("x_and_kinematics", "x", "x_translation")
_PLAN_FLANGE_KEY = gtsam.symbol("f", 999_999)  # the candidate's own flange pose
_WEAK_TARGET_SIGMA = 10.0  # m and rad: keeps the information invertible before any view; no effect after one


@dataclass
class PlanConfig:
    """Where to look for views and what a view must satisfy.

    Attributes
    ----------
    n_candidates : int
        Camera poses sampled on the cap.
    tilt_deg : (float, float)
        Angle between the optical axis's reverse and the board normal (deg).
    distance_m : (float, float) or None
        Camera centre to board centre (m); ``None``: from the board's size and the camera's field of
        view (the board's longest side spanning the image's longest side, to twice that).
    roll_deg : tuple of (float, float)
        Intervals of the roll about the optical axis (deg; 0: image x along the board's x).
    aim_jitter_m : float or None
        The optical axis aims up to this far from the board centre (m), in the board plane; ``None``: half
        the board's longest side. Off-centre views decouple the camera's orientation from its position:
        on the Table-2 robot they halved the predicted sigma of X's translation along the optical axis,
        which views aimed at the centre leave confounded with the arm's lengths (docs/planning.md).
    margin_px : float
        Every board point at least this far inside the image (px).
    lower, upper : ndarray, shape (n,), or None
        Joint limits (rad); ``None``: +-170 deg.
    min_singular : float
        Smallest singular value of the flange Jacobian (away from singularities).
    clearance_m : float
        Every link origin at least this far on the face side of the board plane (m).
    link_radius_m : float
        The arm drawn as segments between its joint origins (through the DH corner points) of this
        radius (m): the sight lines from the camera to the board points must miss it (no self-occlusion).
    kinematics : str
        Corrections to plan for: "dh" (every DH parameter with a non-zero prior; what "auto" may pick),
        "offsets" or "fixed".
    min_information : float
        Scaled information a correction must reach over the plan to count as identifiable (3: the data
        halve its prior sigma, ``service.kinematic_model``'s rule).
    seed_samples : int
        Random joint vectors scored as IK seeds when there are no views so far.
    criterion : str
        "x_and_kinematics": log det of the information of X and the identifiable corrections (D-optimal);
        "x": of X alone, the corrections marginalized too (Ds-optimal for X); "x_translation": the
        trace of X's translation covariance, everything else marginalized (A-optimal for U_T; its
        ``log_det`` entries are then ``-log tr C_tt``, m^2).
    """

    n_candidates: int = 1500
    tilt_deg: tuple[float, float] = (5.0, 45.0)
    distance_m: tuple[float, float] | None = None
    roll_deg: tuple[tuple[float, float], ...] = ((-180.0, 180.0),)
    aim_jitter_m: float | None = None
    margin_px: float = 20.0
    lower: np.ndarray | None = None
    upper: np.ndarray | None = None
    min_singular: float = 0.02
    clearance_m: float = 0.05
    link_radius_m: float = 0.06
    kinematics: str = "dh"
    min_information: float = 3.0
    seed_samples: int = 4000
    criterion: str = "x_and_kinematics"


@dataclass
class PlanningState:
    """What the planner knows: the linearization point and the information of the views so far.

    The shared unknowns are laid out as ``X (6), T_base_target (6), theta (k, when estimated),
    corrections (m)``; ``slices`` names each block.
    """

    spec: ProblemSpec
    X: np.ndarray  # (4, 4) T_flange_camera
    T_base_target: np.ndarray  # (4, 4)
    theta: np.ndarray  # intrinsics at which to linearize
    params: tuple[int, ...]  # DH indices of the corrections
    c: np.ndarray  # (m,) their current values
    base: np.ndarray  # (d, d) information of the views so far, priors included
    slices: dict
    views_q: list = field(default_factory=list)

    @property
    def robot(self) -> Robot:
        return corrected_robot(self.spec.robot, self.params, self.c)

    @property
    def dim(self) -> int:
        return self.base.shape[0]


@dataclass
class PlannedView:
    """One view of a plan: joint angles, the flange and camera poses they give (base frame), its gain."""

    q: np.ndarray  # (n,) rad
    T_base_flange: np.ndarray  # (4, 4), FK of q (current corrections)
    T_base_camera: np.ndarray  # (4, 4)
    gain: float  # nats the view added to the criterion


@dataclass
class Plan:
    """The outcome of :func:`plan_views`: the views in the order picked, the criterion and what it says."""

    views: list[PlannedView]
    log_det: np.ndarray  # criterion before, then after each view
    unknowns: list[str]  # what the criterion measures
    identifiable: list[str]  # the corrections in it
    selected: tuple[int, ...]  # their entries in the state's corrections
    sigma_before: dict  # X's 1-sigma, flange frame: {"rot": (3,), "trans": (3,)}
    sigma_after: dict
    counts: dict  # candidates sampled, seen, reachable
    seconds: float

    def to_json(self, state: PlanningState) -> dict:
        """JSON-ready (``eyesync plan``'s output file; docs/planning.md)."""
        return {
            "views": [{"q": v.q.tolist(), "T_base_flange": v.T_base_flange.tolist(),
                       "T_base_camera": v.T_base_camera.tolist(), "gain_nats": round(v.gain, 4)} for v in self.views],
            "criterion": {"kind": "log det of the information of the unknowns (greedy)", "unknowns": self.unknowns,
                          "identifiable_corrections": self.identifiable,
                          "log_det": [round(float(x), 4) for x in self.log_det]},
            "hand_eye_sigma": {"before": self.sigma_before, "after": self.sigma_after,
                               "note": "predicted 1-sigma of X (flange frame, rad and m) at the linearization point"},
            "candidates": self.counts,
            "T_flange_camera": state.X.tolist(),
            "T_base_target": state.T_base_target.tolist(),
            "seconds": round(self.seconds, 3),
        }


# --- the information -----------------------------------------------------------------------------


def _planning_spec(spec: ProblemSpec, cfg: PlanConfig) -> ProblemSpec:
    mode = "dh" if cfg.kinematics == "auto" else cfg.kinematics
    spec = dataclasses.replace(spec, kinematics=mode, params=None, robust="none")
    return dataclasses.replace(spec, params=kinematic_params(spec))


def _layout(spec: ProblemSpec) -> tuple[dict, list]:
    k = len(spec.camera.theta) if spec.camera_sigma is not None else 0
    m = len(spec.params)
    slices, at = {}, 0
    for name, dim in (("X", 6), ("T_base_target", 6), ("theta", k), ("c", m)):
        slices[name] = slice(at, at + dim)
        at += dim
    keys = [X_KEY, TARGET_KEY] + ([INTRINSICS_KEY] if k else []) + ([OFFSETS_KEY] if m else [])
    return slices, keys


def _shared_information(lin: gtsam.GaussianFactorGraph, own_keys: list[int], shared_keys: list[int],
                        dims: dict[int, int]) -> np.ndarray:
    ordering = gtsam.Ordering()
    for k in own_keys + shared_keys:
        ordering.push_back(k)
    A = lin.jacobian(ordering)[0]
    n_own = sum(dims[k] for k in own_keys)
    return view_information(A[:, :n_own], A[:, n_own:])


def planning_state(spec: ProblemSpec, views: list[BoardView] = (), T_base_target: np.ndarray | None = None,
                   cfg: PlanConfig | None = None) -> PlanningState:
    """Solve the views so far (if any) and linearize their graph there: the planner's starting point.

    Parameters
    ----------
    spec : ProblemSpec
        From the Setup (``Estimator.spec()``).
    views : list of BoardView
        The views so far (may be empty: then the Setup's ``hand_eye_prior`` gives X).
    T_base_target : ndarray, shape (4, 4), optional
        The board pose in the base; by default the solve's.
    """
    from eyesync.service.kinematic_model import fit_board
    from eyesync.service.solver import key_dims

    cfg = cfg or PlanConfig()
    if spec.robot is None:
        raise EyesyncError("view planning needs the robot's kinematics (the Setup has no robot)")
    pspec = _planning_spec(spec, cfg)
    params = tuple(pspec.params)
    c = np.zeros(len(params))
    theta = spec.camera.theta
    views = list(views)
    if views:
        fit = fit_board(spec, views)
        values = fit.values
        X = values.atPose3(X_KEY).matrix()
        T_bt = values.atPose3(TARGET_KEY).matrix()
        if values.exists(OFFSETS_KEY):
            fitted = dict(zip(fit.problem.kinematic_params, values.atVector(OFFSETS_KEY)))
            c = np.array([fitted.get(i, 0.0) for i in params])
        if values.exists(INTRINSICS_KEY):
            theta = values.atVector(INTRINSICS_KEY)
    elif spec.hand_eye_prior is not None:
        X = np.asarray(spec.hand_eye_prior[0], dtype=float)
        T_bt = None
    else:
        raise EyesyncError("no views so far and no hand_eye_prior in the Setup: nothing says where the camera is")
    if T_base_target is not None:
        T_bt = np.asarray(T_base_target, dtype=float)
    if T_bt is None:
        raise EyesyncError("the board pose is not known: give it (--board-pose) or a log with board views")
    if pspec.hand_eye_prior is None:  # the solve's own weak prior, at the estimate
        pspec = dataclasses.replace(pspec, hand_eye_prior=(X, pspec.weak_sigma_rot, pspec.weak_sigma_trans))

    slices, shared_keys = _layout(pspec)
    problem = build_board_problem(pspec, views)
    values = gtsam.Values()
    values.insert(X_KEY, gtsam.Pose3(X))
    values.insert(TARGET_KEY, gtsam.Pose3(T_bt))
    if INTRINSICS_KEY in shared_keys:
        values.insert(INTRINSICS_KEY, theta)
    if OFFSETS_KEY in shared_keys:
        values.insert(OFFSETS_KEY, c)
    for i in range(len(views)):  # each flange at FK with the current corrections
        values.insert(flange_key(i), np.zeros(6))
    graph = gtsam.NonlinearFactorGraph(problem.graph)
    # A weak prior on the board pose: with no views, its information is otherwise singular.
    graph.add(gtsam.PriorFactorPose3(TARGET_KEY, gtsam.Pose3(T_bt), gtsam.noiseModel.Isotropic.Sigma(6, _WEAK_TARGET_SIGMA)))
    dims = key_dims(values)
    base = _shared_information(graph.linearize(values), [flange_key(i) for i in range(len(views))], shared_keys, dims)
    return PlanningState(pspec, X, T_bt, np.asarray(theta, float), params, c, base, slices,
                         [np.asarray(v.q, float) for v in views])


def candidate_information(state: PlanningState, q: np.ndarray, p_target: np.ndarray) -> np.ndarray:
    """Information (d, d) one view at joint angles ``q`` (rad) would add, its flange pose marginalized.

    The board factor and the robot pose factor of that view, linearized with the corners where the
    current estimate puts them (zero residual).
    """
    spec = state.spec
    robot = state.robot
    T_bf = gtsam.Pose3(robot.fk(q))
    X, T_bt = gtsam.Pose3(state.X), gtsam.Pose3(state.T_base_target)
    uv = board_residual(np.zeros((len(p_target), 2)), p_target, X, T_bf, T_bt, state.theta, spec.camera.skew)[0]
    uv = uv.reshape(-1, 2)
    slices, shared_keys = _layout(spec)
    key_theta = INTRINSICS_KEY if INTRINSICS_KEY in shared_keys else None
    key_c = OFFSETS_KEY if OFFSETS_KEY in shared_keys else None
    values = gtsam.Values()
    values.insert(X_KEY, X)
    values.insert(TARGET_KEY, T_bt)
    values.insert(_PLAN_FLANGE_KEY, T_bf)
    if key_theta is not None:
        values.insert(INTRINSICS_KEY, state.theta)
    if key_c is not None:
        values.insert(OFFSETS_KEY, state.c)
    lin = gtsam.GaussianFactorGraph()
    lin.push_back(robot_pose_factor(spec.robot, q, spec.joint_sigma, _PLAN_FLANGE_KEY, key_c,
                                    state.params).linearize(values))
    lin.push_back(board_factor(uv, p_target, X_KEY, _PLAN_FLANGE_KEY, TARGET_KEY, spec.pixel_sigma, state.theta,
                               spec.camera.skew, key_theta, "none").linearize(values))
    dims = {X_KEY: 6, TARGET_KEY: 6, _PLAN_FLANGE_KEY: 6, INTRINSICS_KEY: len(state.theta),
            OFFSETS_KEY: len(state.c)}
    return _shared_information(lin, [_PLAN_FLANGE_KEY], shared_keys, dims)


def identifiable_corrections(state: PlanningState, typical: np.ndarray, n_views: int,
                             min_information: float) -> tuple[list[int], list[str]]:
    """Entries of the corrections that ``n_views`` typical candidates (mean information ``typical``) would
    identify, with the views so far (``factors.identifiability``), and the combination each estimates."""
    sl = state.slices["c"]
    m = sl.stop - sl.start
    if m == 0:
        return [], []
    info = state.base + n_views * typical
    keep = np.arange(sl.start, sl.stop)
    cov = np.linalg.inv(marginal_information(info, keep))
    sig = correction_prior_sigmas(state.spec, state.params)
    names = tuple(state.spec.robot.param_names[i] for i in state.params)
    ident = identifiable_subset(data_information(cov, sig), names, sig, min_information)
    return list(ident.selected), list(ident.names)


def _x_sigma(info: np.ndarray, state: PlanningState, keep: np.ndarray) -> dict:
    """X's 1-sigma (flange frame) from the information over ``keep`` (X first)."""
    cov = np.linalg.inv(marginal_information(info, np.asarray(keep)))[:6, :6]
    C = hand_eye_covariance_flange(gtsam.Pose3(state.X), cov)
    s = np.sqrt(np.diag(C))
    return {"rot": s[:3].tolist(), "trans": s[3:].tolist()}


# --- candidates ----------------------------------------------------------------------------------


def default_distance(camera: Camera, p_target: np.ndarray) -> tuple[float, float]:
    """The board's longest side spanning the image's longest side, to twice that far (m)."""
    extent = float(np.max(p_target.max(axis=0) - p_target.min(axis=0)))
    f = float(min(camera.K[0, 0], camera.K[1, 1]))
    d = extent * f / max(camera.width, camera.height)
    return d, 2.0 * d


def sample_camera_poses(p_target: np.ndarray, cfg: PlanConfig, distance_m: tuple[float, float],
                        rng: np.random.Generator) -> np.ndarray:
    """Camera poses ``T_target_camera`` (C, 4, 4) on the cap over the board's face (its -z side)."""
    centre = p_target.mean(axis=0)
    n = cfg.n_candidates
    jitter = (0.5 * float(np.max(p_target.max(axis=0) - p_target.min(axis=0))) if cfg.aim_jitter_m is None
              else cfg.aim_jitter_m)
    tilt = np.deg2rad(rng.uniform(*cfg.tilt_deg, size=n))
    azimuth = rng.uniform(-np.pi, np.pi, size=n)
    dist = rng.uniform(*distance_m, size=n)
    widths = np.array([hi - lo for lo, hi in cfg.roll_deg], dtype=float)
    which = rng.choice(len(widths), size=n, p=widths / widths.sum()) if widths.sum() > 0 else np.zeros(n, int)
    roll = np.deg2rad([rng.uniform(*cfg.roll_deg[w]) for w in which])
    out = np.empty((n, 4, 4))
    for i in range(n):
        direction = np.array([np.sin(tilt[i]) * np.cos(azimuth[i]), np.sin(tilt[i]) * np.sin(azimuth[i]),
                              -np.cos(tilt[i])])
        p_eye = centre + dist[i] * direction
        p_aim = centre + np.append(rng.uniform(-jitter, jitter, size=2), 0.0)
        out[i] = np.eye(4)
        out[i, :3, :3] = look_at(p_eye, p_aim, np.array([1.0, 0.0, 0.0]), roll[i])
        out[i, :3, 3] = p_eye
    return out


def sees_board(camera: Camera, theta: np.ndarray, T_camera_target: np.ndarray, p_visible: np.ndarray,
               margin_px: float) -> bool:
    """Every point of ``p_visible`` (N, 3, target frame) in front of the camera and ``margin_px`` inside the image."""
    p = p_visible @ T_camera_target[:3, :3].T + T_camera_target[:3, 3]
    if np.any(p[:, 2] <= 0.05):
        return False
    cam = camera.with_theta(theta)
    return bool(np.all(cam.in_image(cam.project(p), margin=margin_px)))


def joint_limits(n: int, cfg: PlanConfig) -> tuple[np.ndarray, np.ndarray]:
    lower = np.full(n, -DEFAULT_LIMIT_RAD) if cfg.lower is None else np.asarray(cfg.lower, float)
    upper = np.full(n, DEFAULT_LIMIT_RAD) if cfg.upper is None else np.asarray(cfg.upper, float)
    if lower.shape != (n,) or upper.shape != (n,) or np.any(lower >= upper):
        raise EyesyncError(f"joint limits must be {n} lower and {n} upper values with lower < upper")
    return lower, upper


def _within(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray | None:
    """``q`` or its joint-wise 2 pi shift that lies inside the limits (revolute joints), else ``None``."""
    out = q.copy()
    for j in range(len(q)):
        shifts = q[j] + 2.0 * np.pi * np.arange(-2, 3)
        ok = shifts[(shifts >= lower[j]) & (shifts <= upper[j])]
        if not ok.size:
            return None
        out[j] = ok[np.argmin(np.abs(ok))]
    return out


def acceptable(robot: Robot, q: np.ndarray, T_base_flange: np.ndarray, T_base_target: np.ndarray,
               lower: np.ndarray, upper: np.ndarray, cfg: PlanConfig) -> np.ndarray | None:
    """The joint angles put inside the limits if the view passes every rule (module docstring), else ``None``."""
    q = _within(q, lower, upper)
    if q is None:
        return None
    T, J = robot.flange_jacobian(q)
    if np.linalg.norm(se3_log(np.linalg.solve(T, T_base_flange))) > 1e-6:
        return None
    if np.linalg.svd(J, compute_uv=False)[-1] <= cfg.min_singular:
        return None
    n_face, o = -T_base_target[:3, 2], T_base_target[:3, 3]  # the face side of the board plane
    if -n_face @ o > 0.0:  # the base on the face side: the board plane is the table under the robot
        origins = np.array([Ti[:3, 3] for Ti in robot.link_transforms(q)] + [T[:3, 3]])
        if np.min((origins - o) @ n_face) < cfg.clearance_m:
            return None
    return q


def arm_polyline(robot, q: np.ndarray) -> np.ndarray:
    """Points (K, 3) along the arm, base frame: each joint origin and, for a DH link, the corner between
    its two offsets (standard: along z_{i-1} by d then x_i by a; modified: along x_{i-1} by a then z_i by d)."""
    Ts = robot.link_transforms(q)
    points, T_prev = [np.zeros(3)], np.eye(4)
    for i, T in enumerate(Ts):
        link = robot.links[i] if hasattr(robot, "links") else None
        if link is not None:
            offset = (link.a * T_prev[:3, 0] if robot.modified else link.d * T_prev[:3, 2])
            points.append(T_prev[:3, 3] + offset)
        points.append(T[:3, 3])
        T_prev = T
    return np.array(points)


def sight_lines_clear(robot, q: np.ndarray, T_base_camera: np.ndarray, p_base: np.ndarray, radius: float,
                      n_samples: int = 24, skip_m: float = 0.05) -> bool:
    """Whether the segments from the camera centre to the points ``p_base`` (N, 3) miss the arm by ``radius`` (m).

    Each sight line is sampled from ``skip_m`` in front of the camera (the flange and camera body are
    behind it) to its point; each sample's distance to every arm segment (``arm_polyline``) is taken.
    """
    poly = arm_polyline(robot, q)
    a, b = poly[:-1], poly[1:]
    c = T_base_camera[:3, 3]
    ray = p_base - c
    length = np.linalg.norm(ray, axis=1, keepdims=True)
    t = np.linspace(0.0, 1.0, n_samples)[None, :, None]
    start = c + ray * (skip_m / length)
    samples = (start[:, None, :] + (p_base - start)[:, None, :] * t).reshape(-1, 3)  # (N n_samples, 3)
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    u = np.clip(np.einsum("sij,ij->si", samples[:, None, :] - a[None], ab) / denom, 0.0, 1.0)
    closest = a[None] + u[..., None] * ab[None]
    return bool(np.min(np.linalg.norm(samples[:, None, :] - closest, axis=2)) > radius)


def initial_seeds(robot: Robot, X: np.ndarray, T_base_target: np.ndarray, p_target: np.ndarray,
                  distance_m: tuple[float, float], lower: np.ndarray, upper: np.ndarray, n_samples: int,
                  rng: np.random.Generator, n_keep: int = 8) -> list[np.ndarray]:
    """Joint vectors whose camera already looks roughly at the board, from random ones inside the limits."""
    q = rng.uniform(lower, upper, size=(n_samples, robot.n_joints))
    T_bc = robot.fk_batch(q) @ X
    centre = T_base_target[:3, :3] @ p_target.mean(axis=0) + T_base_target[:3, 3]
    to_board = centre - T_bc[:, :3, 3]
    d = np.linalg.norm(to_board, axis=1)
    cos = np.einsum("ij,ij->i", T_bc[:, :3, 2], to_board) / np.maximum(d, 1e-9)
    mid = 0.5 * (distance_m[0] + distance_m[1])
    score = np.abs(d - mid) / mid + (1.0 - cos)
    return [q[i] for i in np.argsort(score)[:n_keep]]


def _pose_distance(T_a: np.ndarray, T_b: np.ndarray) -> float:
    c = np.clip(0.5 * (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1.0), -1.0, 1.0)
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) / 0.1 + np.arccos(c))


def reachable_views(state: PlanningState, p_target: np.ndarray, p_visible: np.ndarray, cfg: PlanConfig,
                    rng: np.random.Generator, seeds: list[np.ndarray] = ()) -> tuple[list, dict]:
    """Candidate views ``(q, T_base_flange, T_base_camera)`` that pass every rule, and their counts."""
    robot = state.robot
    # One IK for every chain: Robot.ik needs only flange_jacobian (a URDF chain has no ik of its own).
    ik = robot.ik if hasattr(robot, "ik") else partial(Robot.ik, robot)
    lower, upper = joint_limits(robot.n_joints, cfg)
    distance = cfg.distance_m or default_distance(state.spec.camera, p_target)
    poses = sample_camera_poses(p_target, cfg, distance, rng)
    X_inv = np.linalg.inv(state.X)
    seen = [T for T in poses if sees_board(state.spec.camera, state.theta, np.linalg.inv(T), p_visible,
                                           cfg.margin_px)]
    start = list(seeds) + list(state.views_q)
    start += initial_seeds(robot, state.X, state.T_base_target, p_target, distance, lower, upper,
                           cfg.seed_samples, rng)
    start_cams = [robot.fk(q) @ state.X for q in start]
    p_visible_base = p_visible @ state.T_base_target[:3, :3].T + state.T_base_target[:3, 3]
    found: list = []
    occluded = 0
    for T_tc in seen:
        T_bc = state.T_base_target @ T_tc
        T_bf = T_bc @ X_inv
        # nearest seeds first: the candidates found so far (continuation), then the starting ones
        near_found = sorted(range(len(found)), key=lambda i: _pose_distance(found[i][2], T_bc))[:2]
        near_start = sorted(range(len(start)), key=lambda i: _pose_distance(start_cams[i], T_bc))[:2]
        for q0 in [found[i][0] for i in near_found] + [start[i] for i in near_start]:
            q = ik(T_bf, q0, max_iter=60)
            q = None if q is None else acceptable(robot, q, T_bf, state.T_base_target, lower, upper, cfg)
            if q is not None:
                T_bc_q = robot.fk(q) @ state.X
                if not sight_lines_clear(robot, q, T_bc_q, p_visible_base, cfg.link_radius_m):
                    occluded += 1
                    break
                found.append((q, robot.fk(q), T_bc_q))
                break
    counts = {"sampled": len(poses), "board_in_view": len(seen), "occluded_by_the_arm": occluded,
              "reachable": len(found),
              "distance_m": [round(float(x), 4) for x in distance]}
    return found, counts


# --- the plan -------------------------------------------------------------------------------------


def plan_views(state: PlanningState, p_target: np.ndarray, n: int, cfg: PlanConfig | None = None,
               rng: np.random.Generator | None = None, p_visible: np.ndarray | None = None,
               seeds: list[np.ndarray] = ()) -> Plan:
    """The next ``n`` views (greedy D-optimal over the reachable candidates).

    Parameters
    ----------
    state : PlanningState
        From :func:`planning_state`.
    p_target : ndarray, shape (N, 3)
        The board points a detection reports (target frame, m): they give the information.
    n : int
        Views wanted.
    p_visible : ndarray, shape (M, 3), optional
        Points that must be in the image (default ``p_target``; e.g. the board plate's outline).
    seeds : list of ndarray
        Extra IK seeds (joint angles, rad).
    """
    t0 = time.perf_counter()
    cfg = cfg or PlanConfig()
    rng = rng or np.random.default_rng(0)
    p_target = np.asarray(p_target, dtype=float)
    p_visible = p_target if p_visible is None else np.asarray(p_visible, dtype=float)
    if n < 1:
        raise EyesyncError(f"views must be at least 1, got {n}")
    found, counts = reachable_views(state, p_target, p_visible, cfg, rng, seeds)
    if len(found) < n:
        raise EyesyncError(f"found {len(found)} reachable views that see the board, {n} wanted "
                           f"({counts['board_in_view']} of {counts['sampled']} sampled camera poses see it): "
                           "widen the tilt, distance or joint limits, or sample more candidates")
    infos = np.array([candidate_information(state, q, p_target) for q, _, _ in found])
    sel_c, names = identifiable_corrections(state, infos.mean(axis=0), n, cfg.min_information)
    dims, keep = criterion_layout(state, sel_c, cfg.criterion)
    sub = np.ix_(dims, dims)
    base = state.base[sub]
    selection = greedy_d_optimal(base, infos[(slice(None),) + sub], n, keep, _criterion_function(cfg.criterion))
    total = base + infos[list(selection.picked)][(slice(None),) + sub].sum(axis=0)
    views = [PlannedView(found[i][0], found[i][1], found[i][2], float(g))
             for i, g in zip(selection.picked, selection.gains)]
    unknowns = [f"X.{a}" for a in ("rx", "ry", "rz", "tx", "ty", "tz")] + (names if len(keep) > 6 else [])
    log.info("planned %d views from %d reachable candidates: log det %.1f -> %.1f", n, len(found),
             selection.log_det[0], selection.log_det[-1])
    return Plan(views, selection.log_det, unknowns, names, tuple(sel_c), _x_sigma(base, state, keep),
                _x_sigma(total, state, keep), counts, time.perf_counter() - t0)


def criterion_layout(state: PlanningState, sel_c, criterion: str = "x_and_kinematics") -> tuple[list[int], list[int]]:
    """The unknowns the criterion sees and, among them, those it measures.

    ``dims``: X, the board pose, the intrinsics (when estimated) and the corrections ``sel_c`` (indices
    into the state's corrections; the others are held at the gauge, as the solve holds them). ``keep``
    (indices into ``dims``): X and those corrections (``criterion`` "x": X alone); the board pose and
    intrinsics are marginalized.
    """
    if criterion not in CRITERIA:
        raise EyesyncError(f"criterion must be one of {CRITERIA}, got {criterion!r}")
    sl = state.slices
    c_idx = [sl["c"].start + int(k) for k in sel_c]
    dims = list(range(sl["X"].start, sl["T_base_target"].stop)) + list(range(sl["theta"].start, sl["theta"].stop))
    dims += c_idx
    keep = list(range(6)) + (list(range(len(dims) - len(c_idx), len(dims))) if criterion == "x_and_kinematics" else [])
    return dims, keep


def _criterion_function(criterion: str):
    """The score ``(info, keep) -> value`` of a criterion name (larger is better)."""
    return translation_criterion if criterion == "x_translation" else d_criterion


def views_information(state: PlanningState, qs, p_target: np.ndarray) -> np.ndarray:
    """Information (d, d) the views at joint angles ``qs`` (each (n,) rad) would add together."""
    return np.sum([candidate_information(state, np.asarray(q, float), p_target) for q in qs], axis=0)


def criterion_with(state: PlanningState, added: np.ndarray, sel_c, criterion: str = "x_and_kinematics") -> float:
    """The plan's criterion after adding the information ``added`` (d, d) to the views so far."""
    dims, keep = criterion_layout(state, sel_c, criterion)
    return float(_criterion_function(criterion)((state.base + added)[np.ix_(dims, dims)], keep))


# --- files ----------------------------------------------------------------------------------------


def _read_json(path, what: str):
    import json
    from pathlib import Path

    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise EyesyncError(f"{what} {path}: not JSON ({err})") from None


def pose_from_json(obj, what: str) -> np.ndarray:
    """A 4x4 pose from ``[[...]]`` or ``{"T_base_target": [[...]]}`` (an Estimate is such an object)."""
    if isinstance(obj, dict):
        obj = obj.get("T_base_target")
    T = np.asarray(obj, dtype=float) if obj is not None else np.zeros(0)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3].T @ T[:3, :3],
                                                                                    np.eye(3), atol=1e-6):
        raise EyesyncError(f"{what}: expected a 4x4 rigid transform (or {{\"T_base_target\": ...}})")
    return T


def limits_from_json(obj, n: int, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Joint limits (rad) from ``{"lower": [...], "upper": [...]}`` or ``[[lower, upper], ...]``, n joints."""
    try:
        if isinstance(obj, dict):
            lower, upper = np.asarray(obj["lower"], float), np.asarray(obj["upper"], float)
        else:
            lower, upper = np.asarray(obj, float).T
    except (KeyError, TypeError, ValueError):
        raise EyesyncError(f"{what}: expected {{\"lower\": [...], \"upper\": [...]}} or [[lower, upper], ...] "
                           f"(rad)") from None
    if lower.shape != (n,) or upper.shape != (n,) or np.any(lower >= upper) or not np.all(np.isfinite(lower + upper)):
        raise EyesyncError(f"{what}: need {n} finite (lower, upper) pairs with lower < upper (rad)")
    return lower, upper


def plan_from_files(estimator, p_target: np.ndarray, n: int, cfg: PlanConfig, *, board_pose=None, limits=None,
                    seed: int = 0) -> dict:
    """``eyesync plan``: the plan as JSON, from an Estimator holding the Setup (and the views so far).

    ``board_pose`` and ``limits`` are JSON file paths (``pose_from_json``, ``limits_from_json``); the
    limits default to the Setup's ``robot.joint_limits`` (same layout), else +-170 deg.
    """
    spec = estimator.spec()
    if spec.robot is None:
        raise EyesyncError("view planning needs the robot's kinematics (the Setup has no robot)")
    n_j = spec.robot.n_joints
    if limits is not None:
        cfg = dataclasses.replace(cfg, **dict(zip(("lower", "upper"),
                                                  limits_from_json(_read_json(limits, "--limits"), n_j,
                                                                   f"--limits {limits}"))))
    elif isinstance(estimator.setup.raw.get("robot"), dict) and "joint_limits" in estimator.setup.raw["robot"]:
        cfg = dataclasses.replace(cfg, **dict(zip(("lower", "upper"), limits_from_json(
            estimator.setup.raw["robot"]["joint_limits"], n_j, "setup robot.joint_limits"))))
    T_bt = None if board_pose is None else pose_from_json(_read_json(board_pose, "--board-pose"),
                                                          f"--board-pose {board_pose}")
    views = estimator.board_views()[0] if estimator.targets else []
    state = planning_state(spec, views, T_bt, cfg)
    plan = plan_views(state, p_target, n, cfg, np.random.default_rng(seed))
    out = plan.to_json(state)
    out["views_so_far"] = len(views)
    out["joint_names"] = list(spec.robot.joint_names) if spec.robot.joint_names else None
    lower, upper = joint_limits(n_j, cfg)
    out["joint_limits"] = {"lower": lower.tolist(), "upper": upper.tolist()}
    return out


# --- advice for the live service's status -----------------------------------------------------------

_AXES = "xyz"
PLAN_HINT = "eyesync plan --log <the service's log> --views N proposes the joint configurations (docs/planning.md)"


def next_views_advice(estimate: dict | None) -> dict | None:
    """What to measure next, from an Estimate alone (microseconds: no solve, safe in a status query).

    X's rotation is seen through the rotations between views about axes other than its weak direction,
    and its translation along a camera axis through rotations about the two others (AX = XB:
    ``(R_A - I) t_X``); so the advice names the camera axes to rotate about. ``None`` before an Estimate.
    """
    if not estimate:
        return None
    undetermined = (estimate.get("stats") or {}).get("undetermined") or {}
    if estimate.get("T_flange_camera") is None or estimate.get("hand_eye_covariance") is None:
        return {"weak": ["T_flange_camera"], "plan": PLAN_HINT,
                "advice": ["the hand-eye is not determined yet: take board views from at least 3 camera orientations, "
                           "rotated about different axes (tilted 20-40 deg from the board normal from different sides, "
                           "and turned about the optical axis)"]}
    R = np.asarray(estimate["T_flange_camera"], float)[:3, :3]
    C = np.asarray(estimate["hand_eye_covariance"], float)
    advice, weak = [], []
    for block, what, unit, scale in ((slice(3, 6), "translation along", "mm", 1e3), (slice(0, 3), "rotation about",
                                                                                     "mrad", 1e3)):
        w, V = np.linalg.eigh(R.T @ C[block, block] @ R)  # camera frame
        axis = int(np.argmax(np.abs(V[:, -1])))
        others = " and ".join(f"{_AXES[k]}" for k in range(3) if k != axis)
        sigma, best = scale * np.sqrt(max(w[-1], 0.0)), scale * np.sqrt(max(w[0], 0.0))
        weak.append(f"X {what} the camera's {_AXES[axis]} axis ({sigma:.3g} {unit}, 1-sigma; best "
                    f"direction {best:.3g})")
        advice.append(f"rotate the camera about its {others} axes between views: X's {what} its {_AXES[axis]} axis "
                      f"is the weakest ({sigma:.3g} {unit})")
    held = [k for k in ("joint_offsets", "kinematics", "intrinsics") if k in undetermined]
    out = {"weak": weak, "advice": advice, "plan": PLAN_HINT}
    if held:
        out["also_undetermined"] = held
    return out
