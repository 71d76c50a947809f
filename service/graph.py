"""From accepted board views to a GTSAM graph with initial values.

Variables (GTSAM symbols):

- ``x0``  X = T_flange_camera (Pose3)
- ``t0``  T_base_target (Pose3)
- ``k0``  intrinsics theta (Vector, only when the Setup gives camera sigmas)
- ``o0``  corrections of the identifiable DH parameters (Vector, m and rad; ``Problem.kinematic_params``)
- ``f<i>`` joint noise of static view i: ``T_base_flange = FK(q_i; corrections) Exp(f<i>)`` (Vector6,
  ``factors.board_views.FlangeOffsets``)
- ``s0``  dt (s), when images were taken while moving; ``s1``, ``s2``, ``w0``: see ``service/line_problem.py``
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from eyesync.factors.board_views import BoardViews, FlangeOffsets
from eyesync.factors.camera import Camera
from eyesync.factors.errors import EyesyncError
from eyesync.factors.initialisation import board_pose_in_base, board_pose_pnp, hand_eye_opencv
from eyesync.factors.kinematics import Robot
from eyesync.factors.moving_board_factor import moving_board_factor

X_KEY = gtsam.symbol("x", 0)
TARGET_KEY = gtsam.symbol("t", 0)
INTRINSICS_KEY = gtsam.symbol("k", 0)
OFFSETS_KEY = gtsam.symbol("o", 0)
DT_KEY = gtsam.symbol("s", 0)  # time offset dt (s), Vector1
DZ_KEY = gtsam.symbol("s", 1)  # scale error dz, Vector1
DA_KEY = gtsam.symbol("s", 2)  # rotation error da (rad), Vector1
COEF_KEY = gtsam.symbol("w", 0)  # line curve offsets (m), Vector

# Candidate DH corrections per kinematic model, as indices into the robot's 4 n
# (link i, parameter k -> 4 i + k; k: theta_offset, d, a, alpha). Which of them the data
# determine is decided at the solution (service/kinematic_model.py, factors/identifiability.py):
# e.g. joint 1's theta_offset and d act before its rotation and the board pose absorbs them.
KINEMATIC_MODES = ("auto", "fixed", "offsets", "dh")


def candidate_params(robot: Robot, mode: str) -> tuple[int, ...]:
    """Correction indices a kinematic model may fit: "offsets" the joints' zero offsets, "dh" all of them."""
    if mode == "fixed":
        return ()
    if mode == "offsets":
        return robot.offset_indices
    if mode == "dh":
        return tuple(range(robot.n_params))
    raise EyesyncError(f"kinematics must be one of {KINEMATIC_MODES}, got {mode!r}")


def flange_key(i: int) -> int:
    return gtsam.symbol("f", i)


def flange_poses(spec: "ProblemSpec", views: list["BoardView"], values: gtsam.Values) -> list[gtsam.Pose3]:
    """``T_base_flange`` of each static view at ``values``: FK with the corrections ``values`` holds (in
    ``kinematic_params(spec)``'s layout), offset by the view's ``f<i>``."""
    params = kinematic_params(spec) if values.exists(OFFSETS_KEY) else ()
    q = np.array([v.q for v in views]) if views else np.zeros((0, spec.robot.n_joints))
    flanges = FlangeOffsets(spec.robot, q, spec.joint_sigma, [flange_key(i) for i in range(len(views))],
                            OFFSETS_KEY if params else None, params)
    return flanges.poses(values)


@dataclass
class BoardView:
    """One accepted board image with the joint angles (6,) rad measured at its exposure."""

    q: np.ndarray
    corners: np.ndarray  # (N, 2) px
    object_points: np.ndarray  # (N, 3) m, target frame
    stamp: float


@dataclass
class MovingView:
    """A board image taken while the robot moved: placed on the joint stream at ``stamp + dt``."""

    q: np.ndarray  # (6,) rad, interpolated at the stamp (for initial values only)
    corners: np.ndarray
    object_points: np.ndarray
    stamp: float


@dataclass
class ProblemSpec:
    """Everything the graph needs besides the views."""

    robot: Robot
    camera: Camera
    pixel_sigma: float
    joint_sigma: float
    camera_sigma: dict | None = None
    hand_eye_prior: tuple[np.ndarray, float, float] | None = None  # (T_flange_camera, sigma_rot, sigma_trans)
    kinematics: str = "auto"  # kinematic model: one of KINEMATIC_MODES (service/kinematic_model.py)
    joint_offset_sigma: float = 0.05  # rad: weak, a 1-degree mastering bias must fit
    length_sigma: float = 1e-3  # m, prior on a and d corrections
    twist_sigma: float = 2e-3  # rad, prior on alpha corrections
    # The Setup's robot.kinematic_sigma as per-link arrays {"joint_offset", "length", "angle"} (n,), or None
    # for the defaults above; 0 declares that parameter exact (never fitted).
    kinematic_sigma: dict | None = None
    params: tuple[int, ...] | None = None  # the DH corrections fitted (None: the candidates of `kinematics`)
    weak_sigma_rot: float = 1.0
    weak_sigma_trans: float = 1.0
    robust: str = "huber"
    robust_k: float = 3.0
    init_method: str = "PARK"
    dt_prior_sigma: float = 0.05  # s


@dataclass
class Problem:
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    prior_sigmas: dict = field(default_factory=dict)  # key -> (dim,) prior 1-sigma, for observability checks
    n_views: int = 0
    kinematic_params: tuple[int, ...] = ()  # DH indices of the entries of OFFSETS_KEY
    flanges: FlangeOffsets | None = None  # the static views' FK and joint-noise variables f<i>


def kinematic_params(spec: ProblemSpec) -> tuple[int, ...]:
    """The DH corrections this problem fits: ``spec.params``, else every candidate with a non-zero prior."""
    if spec.params is not None:
        return tuple(spec.params)
    cand = candidate_params(spec.robot, "dh" if spec.kinematics == "auto" else spec.kinematics)
    sig = correction_prior_sigmas(spec, cand)
    return tuple(i for i, s in zip(cand, sig) if s > 0)


def correction_prior_sigmas(spec: ProblemSpec, params: tuple[int, ...]) -> np.ndarray:
    """Prior 1-sigma (m,) of each kinematic correction, by the robot's ``param_kinds`` and ``param_joints``."""
    kinds, joints, ks = spec.robot.param_kinds, spec.robot.param_joints, spec.kinematic_sigma
    if ks is None:
        ks = {"joint_offset": spec.joint_offset_sigma, "length": spec.length_sigma, "angle": spec.twist_sigma}
        return np.array([ks[kinds[i]] for i in params], dtype=float)
    return np.array([ks[kinds[i]][joints[i]] for i in params], dtype=float)


def intrinsics_prior_sigmas(camera: Camera, sigma: dict) -> np.ndarray:
    """Prior 1-sigma of theta = [fx, fy, cx, cy, dist...] from the contract's ``{"f", "c", "dist"}``."""
    return np.array([sigma["f"], sigma["f"], sigma["c"], sigma["c"]] + [sigma["dist"]] * len(camera.dist), dtype=float)


def initial_hand_eye(spec: ProblemSpec, views: list[BoardView], T_camera_target: list[np.ndarray]) -> np.ndarray:
    """OpenCV's closed form where it can run, else the Setup's prior."""
    # calibrateHandEye's time grows with the cube of the views (894 moving-board views: 7.6 s CPU, 50: 0.02 s);
    # an initial value needs few: at most 60, evenly spread over the views.
    # (sorted(set()), not np.unique: that loads numpy.ma, 20 ms of a 0.5-s ``eyesync solve``)
    pick = sorted(set(np.linspace(0, len(views) - 1, min(len(views), 60)).round().astype(int).tolist())) if views else []
    T_bf = [spec.robot.fk(views[i].q) for i in pick]
    if len(views) >= 3:
        try:
            X = hand_eye_opencv(T_bf, [T_camera_target[i] for i in pick], spec.init_method)
            if abs(np.linalg.det(X[:3, :3]) - 1.0) < 1e-6:
                return X
        except EyesyncError:
            pass
    if spec.hand_eye_prior is not None:
        return spec.hand_eye_prior[0]
    raise EyesyncError(f"cannot initialise the hand-eye from {len(views)} view(s) without a hand_eye_prior")


@dataclass(frozen=True, eq=False)
class BoardStart:
    """Initial values of a board problem: the same for every kinematic model of one set of views.

    ``X0`` (4, 4) ``T_flange_camera`` (OpenCV's hand-eye, else the Setup's prior); ``T_base_flange0`` a (4, 4)
    FK per view (static views first, then moving ones); ``T_base_target0`` (4, 4), or ``None`` without views.
    """

    X0: np.ndarray
    T_base_flange0: list
    T_base_target0: np.ndarray | None


def board_start(spec: ProblemSpec, views: list[BoardView], moving: list[MovingView] = ()) -> BoardStart:
    """PnP of every view, OpenCV's hand-eye and FK: what ``build_board_problem`` starts from.

    Model selection builds five problems of one set of views (service/kinematic_model.py): computed once,
    the PnPs and the hand-eye (~40 ms for 20 views) are not repeated.
    """
    all_views = list(views) + list(moving)
    T_ct = [board_pose_pnp(spec.camera, v.corners, v.object_points) for v in all_views]
    X0 = initial_hand_eye(spec, all_views, T_ct)
    T_bf0 = [spec.robot.fk(v.q) for v in all_views]
    return BoardStart(X0, T_bf0, board_pose_in_base(T_bf0, X0, T_ct) if all_views else None)


def build_board_problem(spec: ProblemSpec, views: list[BoardView], moving: list[MovingView] = (),
                        joints: tuple[np.ndarray, np.ndarray] | None = None, dt0: float = 0.0, *,
                        start: BoardStart | None = None) -> Problem:
    """Graph and initial values of the board calibration (no solve).

    ``moving`` views need the sorted joint states ``joints`` (stamps (K,), positions (K, 6)). ``start``:
    ``board_start`` of these views with this spec's camera, robot and hand-eye prior (computed when absent).
    """
    all_views = list(views) + list(moving)
    if not all_views and spec.hand_eye_prior is None:
        raise EyesyncError("no board views and no hand_eye_prior: nothing fixes the hand-eye")
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior_sigmas: dict[int, np.ndarray] = {}

    start = start or board_start(spec, views, moving)
    X0 = start.X0
    values.insert(X_KEY, gtsam.Pose3(X0))
    if all_views:
        values.insert(TARGET_KEY, gtsam.Pose3(start.T_base_target0))

    # Hand-eye prior: the Setup's, or a weak one so that a degenerate view set stays solvable
    # and shows up as "undetermined" (posterior ~ prior) instead of as a singular system.
    if spec.hand_eye_prior is not None:
        X_prior, s_rot, s_trans = spec.hand_eye_prior
    else:
        X_prior, s_rot, s_trans = X0, spec.weak_sigma_rot, spec.weak_sigma_trans
    sig_X = np.array([s_rot] * 3 + [s_trans] * 3)
    graph.add(gtsam.PriorFactorPose3(X_KEY, gtsam.Pose3(X_prior), gtsam.noiseModel.Diagonal.Sigmas(sig_X)))
    prior_sigmas[X_KEY] = sig_X

    key_theta = None
    if spec.camera_sigma is not None:
        key_theta = INTRINSICS_KEY
        sig_k = intrinsics_prior_sigmas(spec.camera, spec.camera_sigma)
        values.insert(INTRINSICS_KEY, spec.camera.theta)
        graph.add(gtsam.PriorFactorVector(INTRINSICS_KEY, spec.camera.theta, gtsam.noiseModel.Diagonal.Sigmas(sig_k)))
        prior_sigmas[INTRINSICS_KEY] = sig_k

    params = kinematic_params(spec)
    key_off = None
    if params:
        key_off = OFFSETS_KEY
        sig_o = correction_prior_sigmas(spec, params)
        values.insert(OFFSETS_KEY, np.zeros(len(params)))
        graph.add(gtsam.PriorFactorVector(OFFSETS_KEY, np.zeros(len(params)), gtsam.noiseModel.Diagonal.Sigmas(sig_o)))
        prior_sigmas[OFFSETS_KEY] = sig_o

    if moving:
        values.insert(DT_KEY, np.array([dt0]))
        graph.add(gtsam.PriorFactorVector(DT_KEY, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, spec.dt_prior_sigma)))
        prior_sigmas[DT_KEY] = np.array([spec.dt_prior_sigma])
        X_init, T_bt_init = values.atPose3(X_KEY), values.atPose3(TARGET_KEY)
        c0 = np.zeros(len(params)) if key_off else None
        for v in moving:
            graph.add(moving_board_factor(
                v.corners, v.object_points, joints, stamp=v.stamp, robot=spec.robot, params=params, key_X=X_KEY,
                key_T_base_target=TARGET_KEY, key_dt=DT_KEY, key_c=key_off, key_theta=key_theta,
                theta=spec.camera.theta, skew=spec.camera.skew, pixel_sigma=spec.pixel_sigma,
                joint_sigma=spec.joint_sigma, dt0=dt0, c0=c0, X0=X_init, T_base_target0=T_bt_init,
                robust=spec.robust, robust_k=spec.robust_k))
    keys = [flange_key(i) for i in range(len(views))]
    for k in keys:  # FK at the Setup's robot, as board_start's T_base_flange0
        values.insert(k, np.zeros(6))
    q = np.array([v.q for v in views]) if views else np.zeros((0, spec.robot.n_joints))
    flanges = FlangeOffsets(spec.robot, q, spec.joint_sigma, keys, key_off, params)
    # The static views evaluated together (factors/board_views.py: numpy over every view at once, no numba kernel)
    corners = BoardViews([v.corners for v in views], [v.object_points for v in views], key_X=X_KEY,
                         key_T_base_target=TARGET_KEY, flanges=flanges, pixel_sigma=spec.pixel_sigma,
                         theta=spec.camera.theta, skew=spec.camera.skew, key_theta=key_theta, robust=spec.robust,
                         robust_k=spec.robust_k)
    for i in range(len(views)):
        graph.add(flanges.prior(i))
        graph.add(corners.factor(i))
    return Problem(graph, values, prior_sigmas, len(views), params, flanges)
