"""The estimator: contract messages in, the contract's Estimate out.

The live service and the batch solve of a log feed it alike, one message at a
time through ``Estimator.add``; only the source differs. Every message is
validated at that boundary: a bad one is counted by reason and never used.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Iterable
import dataclasses
import logging
from dataclasses import dataclass

import gtsam
import numpy as np

from eyesync.factors.board_factor import board_residual
from eyesync.factors.errors import EyesyncError
from eyesync.service.estimate import make_estimate
from eyesync.service.graph import (COEF_KEY, DT_KEY, INTRINSICS_KEY, OFFSETS_KEY, TARGET_KEY, X_KEY, BoardView, MovingView,
                           ProblemSpec, build_board_problem, flange_poses)
from eyesync.service.joint_buffer import JointBuffer, SeqWindow
from eyesync.service.messages import (JointState, LineDetection, MessageError, RejectionCounter, Setup, TargetDetection,
                              accept_setup, check_seq, joint_state_in_robot_order, parse)
from eyesync.service.line_problem import MIN_LINE_DETECTIONS, LineConfig, build_line_data, detections_inside_joints
from eyesync.service.kinematic_model import copy_values, fit_board
from eyesync.service.messages import FlangePose, TargetPose
from eyesync.service.pose_inputs import PoseInputConfig, PoseInputs, solve_pose_inputs
# The line solve's own modules (the live anchor, the line system, the summaries, the dense solver) are
# imported where a solve with line data needs them: a board log's `eyesync solve` never loads them.
from eyesync.service.plausibility import RobotClock, accept_joint_batch, accept_line_batch, check_message, check_setup

log = logging.getLogger(__name__)

_BULK_JOINT_STATES = 256  # joint states checked together by ``add_all``
_BULK_LINE_DETECTIONS = 64  # line detections likewise (a log's: ~30 us each one at a time, ~10 in bulk)
MAX_EARLY_JOINT_STATES = 100_000  # joint states held before the Setup (their joint order needs it)
MAX_TRIAL_SOLVES = 40  # trial solves spent finding the frames that make a solve fail (Estimator._quarantine)


@dataclass
class EstimatorConfig:
    """Tuning that is not in the Setup. Defaults are what the benchmarks use."""

    # Kinematic model (service/kinematic_model.py): "auto" (the data choose by evidence), "fixed" (trust the
    # Setup's DH), "offsets" (the joints' zero offsets), "dh" (every identifiable DH parameter). The Setup's
    # robot.kinematic_sigma, when present, replaces "auto" by "dh" with its priors.
    kinematics: str = "auto"
    joint_offset_sigma: float = 0.05  # rad, weak prior on each joint-offset correction
    length_sigma: float = 1e-3  # m, prior on each a and d correction
    twist_sigma: float = 2e-3  # rad, prior on each alpha correction
    default_joint_sigma: float = 1e-4  # rad, when the Setup gives none (the contract's example value)
    default_pixel_sigma: float = 0.5  # px, likewise
    robust: str = "huber"  # per-corner robust weights: "none", "huber", "cauchy"
    robust_k: float = 3.0  # sigmas
    max_joint_gap: float = 0.05  # s: a camera stamp farther than this from joint states is not placed
    static_rate: float = 1e-3  # rad/s: slower than this, a view counts as taken standing still
    static_window: float = 0.05  # s either side of a board image over which that rate is fitted
    init_method: str = "PARK"  # OpenCV hand-eye method for the initial value
    undetermined_ratio: float = 0.5  # posterior sigma / prior sigma above this: the data did not determine it
    # Which robot the line images are seen with (docs/design.md): "contract" = the calibrated robot of the
    # board solution, held (Estimate.kinematics, as the contract defines it); "joint" = the lines re-estimate
    # the corrections too.
    line_kinematics: str = "contract"
    coarse_images: int = 2000  # more line images than this: solve on a subsample first
    # Bounded memory for the live service: beyond this many line frames the oldest fifth is summarized into
    # one factor on the calibration variables and dropped with its joint states (service/line_summary.py).
    # None (the batch command): keep everything.
    max_line_frames: int | None = None
    min_joint_sigma: float = 1e-5  # rad, floor when lines join (encoder resolution; keeps Cholesky sound)
    line: LineConfig = dataclasses.field(default_factory=LineConfig)


class Estimator:
    """Accumulates messages; ``solve()`` returns the current Estimate (a dict, contract format)."""

    def __init__(self, config: EstimatorConfig | None = None):
        self.config = config or EstimatorConfig()
        self.setup: Setup | None = None
        self.joints = JointBuffer()
        self.targets: list[TargetDetection] = []
        self.lines: list[LineDetection] = []
        self.rejections = RejectionCounter()
        self._target_seqs = SeqWindow(None)  # duplicates: the live service's rule (service/joint_buffer.py)
        self._line_seqs = SeqWindow(None)
        self.last_solution = None  # (spec, views, values) of the last solve(), for plots and diagnostics
        self.last_line_anchor = None  # the last solve's line linearization, for the live service's updates
        self.summaries: list[LineSummary] = []  # old line frames, summarized (max_line_frames)
        self._early_joints: list[JointState] = []  # before the Setup: their joint order is not known yet
        self._board_cache = None  # (key, BoardFit): the board stage of the last solve (_fit_board_cached)
        self.poses = PoseInputs()  # flange_pose and camera/target_pose (contract v2, service/pose_inputs.py)
        self._newest_joint = -np.inf  # s: the newest joint state's stamp (frames after it wait for theirs)
        self._clock = RobotClock()  # plausible stamps lie near it (service/plausibility.py)
        self._unvetted: list = []  # (topic, detection) since the last good solve: the suspects when one fails
        self.quarantined: collections.Counter[str] = collections.Counter()  # frames that made a solve fail, by topic

    # -- intake ---------------------------------------------------------------------------------

    def add(self, topic: str, payload) -> bool:
        """Validate and keep one message. Returns ``False`` for a rejected one (counted by reason)."""
        try:
            msg = parse(topic, payload)
            self._accept(topic, msg)
        except MessageError as err:
            self.rejections.add(topic, err)
            return False
        return True

    def add_all(self, messages: Iterable[tuple[str, object]],
                on_message: Callable[[int, str, bool], None] | None = None) -> None:
        """``add`` of ``(topic, payload)`` pairs, the joint states in bulk (``add_joint_states``: a 10-minute
        log's 150k of them took 9 s one at a time). ``on_message(i, topic, accepted)`` is called after each
        other message, ``i`` its position among ``messages``.

        The joint states between two Setups are added in their order, a camera message when it comes (before
        joint states that preceded it by less than a bulk): the live service takes them in that order too,
        and nothing in a camera message's checks depends on the joint states but a day-wide stamp window.
        """
        run: list[bytes] = []
        lines: list[bytes] = []  # line detections in bulk too, when nobody waits for each one's verdict
        for i, (topic, payload) in enumerate(messages):
            if topic == "joint_states" and type(payload) is bytes:
                run.append(payload)
                if len(run) >= _BULK_JOINT_STATES:
                    self.add_joint_states(run)
                    run = []
                continue
            if topic == "camera/line" and on_message is None and type(payload) is bytes:
                lines.append(payload)
                if len(lines) >= _BULK_LINE_DETECTIONS:
                    self.add_line_detections(lines)
                    lines = []
                continue
            if run and topic in ("setup", "joint_states"):  # the Setup decides how joint states are read
                self.add_joint_states(run)
                run = []
            if lines and topic == "setup":  # and whether there is a line plane
                self.add_line_detections(lines)
                lines = []
            accepted = self.add(topic, payload)
            if on_message is not None:
                on_message(i, topic, accepted)
        if run:
            self.add_joint_states(run)
        if lines:
            self.add_line_detections(lines)

    def add_line_detections(self, payloads: list[bytes]) -> int:
        """``add`` of many line detections in order: at once when all are plainly valid, plausible and new
        (``plausibility.accept_line_batch``), else one at a time. Returns how many were kept."""
        setup = self.setup
        dets = None
        if setup is not None and setup.line_plane_normal is not None:
            dets = accept_line_batch(payloads, setup, self._clock, self._line_seqs)
        if dets is None:
            return sum(self.add("camera/line", p) for p in payloads)
        self.lines.extend(dets)
        self._unvetted.extend(("camera/line", d) for d in dets)
        return len(dets)

    def add_joint_states(self, payloads: list[bytes]) -> int:
        """``add`` of many joint states in order (the log's and the live stream's bulk): at once when all are
        plainly valid and new (``plausibility.accept_joint_batch``), else one at a time. Returns how many were kept."""
        parsed = None
        if self.setup is not None and self.setup.robot is not None:  # before it they wait for it one at a time
            parsed = accept_joint_batch(payloads, self.setup, self.setup.robot.n_joints, self._clock, self.joints.seen)
        if parsed is None:
            return sum(self.add("joint_states", p) for p in payloads)
        stamps, seqs, positions = parsed
        self.joints.add_batch(stamps, seqs, positions)
        self._newest_joint = max(self._newest_joint, max(stamps))
        return len(payloads)

    def _accept(self, topic: str, msg) -> None:
        if isinstance(msg, Setup):
            first = accept_setup(self.setup, msg)  # the live service's rule (service/messages.py)
            if first:
                check_setup(msg)  # service/plausibility.py: a camera or robot that cannot be physical
            self.setup = msg
            if first:
                self._recheck_before_setup()
                self._map_early_joint_states()
            return
        if isinstance(msg, JointState) and self.setup is not None:
            msg = joint_state_in_robot_order(msg, self.setup.robot)
        self._clock.check(msg, self.setup)  # service/plausibility.py; the live service's _validate does too
        if isinstance(msg, JointState):
            if self.setup is None:
                if len(self._early_joints) >= MAX_EARLY_JOINT_STATES:
                    raise MessageError("before_setup", f"joint_states: more than {MAX_EARLY_JOINT_STATES} before "
                                                       f"the Setup; the robot's joints are not known yet")
                self._early_joints.append(msg)
                self._clock.accepted(msg)
                return
            check_seq(topic, msg, self.joints.seen)
            self.joints.add(msg)
            self._clock.accepted(msg)
            self._newest_joint = max(self._newest_joint, msg.stamp)
        elif isinstance(msg, TargetDetection):
            check_seq(topic, msg, self._target_seqs)
            self.targets.append(msg)
            self._unvetted.append((topic, msg))
        elif isinstance(msg, (FlangePose, TargetPose)):
            self.poses.add(topic, msg)
        elif isinstance(msg, LineDetection):
            if self.setup is not None and self.setup.line_plane_normal is None:
                raise MessageError("no_line_plane", "camera/line: the Setup has no line_plane to see the line on")
            check_seq(topic, msg, self._line_seqs)
            self.lines.append(msg)
            self._unvetted.append((topic, msg))

    def _recheck_before_setup(self) -> None:
        """Detections that came before the Setup, checked now against its image size (or dropped, counted)."""
        for topic, kept in (("camera/target", self.targets), ("camera/line", self.lines)):
            ok = []
            for det in kept:
                try:
                    check_message(det, self.setup, None)
                    ok.append(det)
                except MessageError as err:
                    self.rejections.add(topic, err)
            kept[:] = ok

    def _map_early_joint_states(self) -> None:
        """Joint states that came before the Setup, put in the robot's joint order now (or rejected)."""
        early, self._early_joints = self._early_joints, []
        for js in early:
            try:
                self._accept("joint_states", js)
            except MessageError as err:
                self.rejections.add("joint_states", err)

    # -- solve ----------------------------------------------------------------------------------

    def spec(self) -> ProblemSpec:
        s = self.setup
        if s is None:
            raise EyesyncError("no Setup received: the estimator needs the robot and camera model")
        c = self.config
        prior = None
        if s.hand_eye_prior is not None:
            prior = (s.hand_eye_prior.T_flange_camera, s.hand_eye_prior.sigma_rot, s.hand_eye_prior.sigma_trans)
        return ProblemSpec(
            robot=s.robot, camera=s.camera,
            pixel_sigma=s.pixel_sigma or c.default_pixel_sigma,
            joint_sigma=s.joint_sigma or c.default_joint_sigma,
            camera_sigma=s.camera_sigma, hand_eye_prior=prior,
            kinematics=("dh" if c.kinematics == "auto" and s.kinematic_sigma is not None else c.kinematics),
            kinematic_sigma=_kinematic_sigma(s.kinematic_sigma, c, s.robot.n_joints),
            joint_offset_sigma=c.joint_offset_sigma,
            length_sigma=c.length_sigma, twist_sigma=c.twist_sigma,
            robust=c.robust, robust_k=c.robust_k, init_method=c.init_method,
        )

    def board_views(self) -> tuple[list[BoardView], dict, list[MovingView]]:
        """Board detections placed on the joint stream: static views, counts of skipped ones, moving views.

        A view is static when a line fitted to the joint angles within +-``static_window`` s of its
        stamp has no slope above ``static_rate``; then dt does not matter for it.
        """
        views, moving, skipped = [], [], {"no_joint_states_at_stamp": 0}
        stamps, pos = self.joints.stamps, self.joints.positions
        half = self.config.static_window
        for det in sorted(self.targets, key=lambda d: d.stamp):
            got = self.joints.interpolate(det.stamp, self.config.max_joint_gap)
            margin = self.config.line.dt_prior_sigma * 2
            if got is None or det.stamp - margin < stamps[0] or det.stamp + margin > stamps[-1]:
                skipped["no_joint_states_at_stamp"] += 1
                continue
            a, b = np.searchsorted(stamps, [det.stamp - half, det.stamp + half])
            t, q = stamps[a:b] - det.stamp, pos[a:b]
            slope = ((t - t.mean()) @ (q - q.mean(axis=0))) / max(float((t - t.mean()) @ (t - t.mean())), 1e-12)
            if len(t) >= 3 and np.max(np.abs(slope)) <= self.config.static_rate:
                views.append(BoardView(got[0], det.corners, det.object_points, det.stamp))
            else:
                moving.append(MovingView(got[0], det.corners, det.object_points, det.stamp))
        return views, skipped, moving

    def solve(self) -> dict:
        """Batch solve of everything received so far; the contract's Estimate.

        A solve that fails (any exception) while camera frames arrived since the last good one is retried
        without them: when that succeeds the culprits are searched for by removal (``_quarantine``), left out
        for good and counted in ``stats.quarantined``; ``stats.solve_status`` says what happened. A failure
        that remains without the new frames is raised as before.
        """
        try:
            est = self._solve_once()
            status = "ok"
        except Exception as err:  # noqa: BLE001 - attributed to frames below, or raised again
            est, status = self._quarantine(err)
        self._unvetted.clear()
        stats = est.setdefault("stats", {})
        stats["solve_status"] = status
        stats["quarantined"] = dict(self.quarantined)
        return est

    def _quarantine(self, err: Exception) -> tuple[dict, str]:
        """Find the frames since the last good solve that make it fail, drop them, and solve without them.

        A trial solve without all of them must succeed, and one with all of them must fail (frames still
        waiting for their joint states are left out of every trial), else ``err`` is not theirs and is
        raised. Then
        ``_culprits`` searches them in stamp order for the smallest group whose removal lets the solve
        succeed (a lone culprit costs about 4 log4(n) trial solves); after ``MAX_TRIAL_SOLVES`` trials the
        smallest group found so far is quarantined.
        """
        in_use = {id(d) for d in self.lines} | {id(d) for d in self.targets}
        # Only frames whose joint states are all in: a frame still waiting for them fails a solve (no line
        # frame inside the joint states yet) through no fault of its own.
        placed_until = self._newest_joint - 2 * self.config.line.dt_prior_sigma
        suspects = sorted((d for _, d in self._unvetted if id(d) in in_use and d.stamp <= placed_until),
                          key=lambda d: d.stamp)
        pending = [d for _, d in self._unvetted if id(d) in in_use and d.stamp > placed_until]  # left out of trials
        if not suspects:
            raise err
        all_lines, all_targets = list(self.lines), list(self.targets)
        config, trials = self.config, [0]
        self.config = dataclasses.replace(config, max_line_frames=None)  # trials must not summarize frames

        def solves_without(group: list) -> bool:
            if trials[0] >= MAX_TRIAL_SOLVES:
                return False
            trials[0] += 1
            drop = {id(d) for d in group} | {id(d) for d in pending}
            self.lines = [d for d in all_lines if id(d) not in drop]
            self.targets = [d for d in all_targets if id(d) not in drop]
            try:
                self._solve_once()
                return True
            except Exception:  # noqa: BLE001 - a trial: failing is the answer
                return False

        try:
            # The failure must be the suspects': gone without them, still there without only the pending frames
            # (a line frame alone before its joint states fails a solve; that is no frame's fault).
            if (pending and solves_without([])) or not solves_without(suspects):
                raise err
            bad = _culprits(solves_without, suspects)
        finally:
            self.config = config
            self.lines, self.targets = all_lines, all_targets
        if len(bad) == len(all_lines) + len(all_targets):  # nothing of the camera data would be left: not theirs
            raise err
        bad_ids = {id(d) for d in bad}
        self.lines = [d for d in all_lines if id(d) not in bad_ids]
        self.targets = [d for d in all_targets if id(d) not in bad_ids]
        for d in bad:
            self.quarantined["camera/line" if isinstance(d, LineDetection) else "camera/target"] += 1
        log.warning("%d camera frame(s) (seq %s) made the batch solve fail (%s): quarantined, left out of every "
                    "later solve", len(bad), ", ".join(str(d.seq) for d in bad[:5]) + (" ..." if len(bad) > 5 else ""),
                    err)
        est = self._solve_once()
        return est, f"quarantined {len(bad)} frame(s) that made the solve fail: {err}"

    def _solve_once(self) -> dict:
        if self.setup is not None and (self.setup.robot is None or (not len(self.joints) and self.poses.flange)):
            return self._solve_pose_inputs()
        spec = self.spec()
        self.last_line_anchor = None
        views, skipped, moving = self.board_views()
        notes = {k: v for k, v in skipped.items() if v}
        joints = (self.joints.stamps, self.joints.positions)
        if moving or self.lines:
            # The dense normal equations (lines) and the moving views need the joint-sigma floor: information
            # 1e12+ beside priors of 1e2 breaks their Cholesky factorizations.
            spec = dataclasses.replace(spec, joint_sigma=max(spec.joint_sigma, self.config.min_joint_sigma),
                                       dt_prior_sigma=self.config.line.dt_prior_sigma)
        board = self._fit_board_cached(spec, views, moving, joints)
        problem, values, info, spec = board.problem, board.values, board.info, board.spec
        solvable = views or moving
        stats_extra: dict = {"views_moving": len(moving)}
        if self.poses.targets or self.poses.flange:  # the joint path sees corners only (service/pose_inputs.py)
            stats_extra["pose_inputs_unused"] = (f"{len(self.poses.flange)} flange and {len(self.poses.targets)} "
                                                 f"board poses: with joint states, send corners (camera/target)")
        # Fewer than MIN_LINE_DETECTIONS frames placeable on the joint states: the line solve waits for more
        # (it had failed, and the quarantine blamed the service's first line frame for it, for good).
        inside = len(detections_inside_joints(self.lines, self.joints.stamps, self.config.line)) if self.lines else 0
        if self.lines and inside < MIN_LINE_DETECTIONS:
            stats_extra["line_detections_waiting"] = (
                f"{len(self.lines)} line detections, {inside} inside the joint states: the line solve needs "
                f"{MIN_LINE_DETECTIONS}")
        if inside >= MIN_LINE_DETECTIONS:
            problem, values, cov, info, more = self._solve_with_lines(spec, problem, moving, values, views,
                                                                      board.marginals)
            stats_extra.update(more)
        else:
            cov = board.marginals
            if solvable and not moving and self.setup.line_plane_normal is not None:
                self.last_line_anchor = self._board_anchor(spec, problem, values, cov)
        rms = reprojection_rms(spec, views, values)
        self.last_solution = (spec, views, values)
        stats = {
            "joint_states": self.joints.added,  # every one accepted, also those pruned since (bounded memory)
            "target_detections": len(self.targets),
            "line_detections": len(self.lines) + sum(x.frames for x in self.summaries),
            "line_frames_summarized": sum(x.frames for x in self.summaries),
            "factors": problem.graph.size(),
            "rms_reprojection_px": rms,
            "views_used": len(views),
            "views_skipped": notes,
            **stats_extra,
            "rejected": self.rejections.as_dict(),
            "joint_state_gaps": self.joints.gaps,
            "solver": {"iterations": info.iterations, "seconds": round(info.seconds, 4),
                       "initial_error": info.initial_error, "final_error": info.final_error,
                       "converged": info.converged} if info else None,
        }
        stamp = float(self.joints.stamps[-1]) if len(self.joints) else (views[-1].stamp if views else 0.0)
        return make_estimate(spec, problem, values, cov, stats, stamp, self.config.undetermined_ratio, board)

    def _fit_board_cached(self, spec: ProblemSpec, views: list[BoardView], moving: list[MovingView], joints):
        """``fit_board`` of these views, or the last one when the board data have not changed since.

        While the robot follows the line no board image comes, yet every batch solve of the live service
        starts with the board stage: with the kinematic model chosen by evidence that is five board solves
        (0.36 -> 1.0 s a batch solve at 5x real time). The answer is a copy the caller may change.
        """
        key = (id(self.setup), spec.kinematics, spec.joint_sigma, spec.pixel_sigma, spec.dt_prior_sigma,
               tuple((v.stamp, len(v.corners)) for v in views), tuple((m.stamp, len(m.corners)) for m in moving),
               len(self.joints) if moving else 0)  # moving views are placed on the joint stream
        if self._board_cache is None or self._board_cache[0] != key:
            board = fit_board(spec, views, moving, joints, min_information=1.0 / self.config.undetermined_ratio**2 - 1.0)
            self._board_cache = (key, board)
        board = self._board_cache[1]
        return dataclasses.replace(board, values=gtsam.Values(board.values),
                                   problem=dataclasses.replace(board.problem,
                                                               prior_sigmas=dict(board.problem.prior_sigmas)))

    def _solve_pose_inputs(self) -> dict:
        """Flange poses in place of joint states: every camera image on the interpolated flange pose."""
        c = self.config
        cfg = PoseInputConfig(dt_prior_sigma=c.line.dt_prior_sigma, max_gap=c.max_joint_gap,
                              pixel_sigma=c.default_pixel_sigma, robust=c.robust, robust_k=c.robust_k,
                              init_method=c.init_method, undetermined_ratio=c.undetermined_ratio)
        extra = {"line_detections": len(self.lines), "rejected": self.rejections.as_dict()}
        if self.lines:
            extra["line_detections_unused"] = "the line solve needs joint states; flange poses were sent"
        return solve_pose_inputs(self.setup, self.poses, self.targets, cfg, extra)

    def _board_anchor(self, spec: ProblemSpec, problem, values: gtsam.Values, cov) -> LineAnchor | None:
        """The live service's anchor before line data: the board solution with dt, dz, da at their priors."""
        from eyesync.factors.line_curve import PlaneFrame
        from eyesync.service.incremental import LineAnchor
        from eyesync.service.line_system import LineState, LineSystem

        cfg = self.config.line
        spec = dataclasses.replace(spec, joint_sigma=max(spec.joint_sigma, self.config.min_joint_sigma))
        c = values.atVector(OFFSETS_KEY) if values.exists(OFFSETS_KEY) else None
        line_spec, params, c = line_robot(spec, problem.kinematic_params, c, self.config.line_kinematics)
        if c is not None:  # the line rows would re-estimate DH corrections ("joint"): no live start for that
            return None
        refine = values.exists(INTRINSICS_KEY)
        theta = values.atVector(INTRINSICS_KEY) if refine else spec.camera.theta
        X = values.atPose3(X_KEY).matrix()
        keys = [X_KEY] + [INTRINSICS_KEY] * refine
        system = LineSystem(robot=line_spec.robot, params=params, plane=PlaneFrame.from_plane(
                            self.setup.line_plane_normal, self.setup.line_plane_offset), pixel_sigma=spec.pixel_sigma,
                            joint_sigma=spec.joint_sigma, robust=self.config.robust, robust_k=self.config.robust_k)
        state = LineState(X, 0.0, 0.0, 0.0, None, np.zeros(0), theta if refine else None)
        return LineAnchor.from_board(system, state, cov.marginal_information(keys),
                                     (cfg.dt_prior_sigma, cfg.dz_prior_sigma, cfg.da_prior_sigma), theta,
                                     spec.camera.skew, max(cfg.outlier_px, 8 * spec.pixel_sigma), cfg.knot_spacing,
                                     cfg.offset_prior_sigma, cfg.smoothness_sigma)

    def _solve_with_lines(self, spec: ProblemSpec, problem, moving: list[MovingView], board_values: gtsam.Values,
                          views: list[BoardView], board_cov=None):
        """Board solution first (it fixes X, the intrinsics and the kinematics), then everything jointly with
        the lines.

        ``spec`` carries the joint-sigma floor already; ``problem`` is the board problem it was solved with.
        With ``line_kinematics`` "contract" the board views join the line solve at the calibrated robot, held:
        every number is then fitted with exactly the robot ``Estimate.kinematics`` publishes.
        """
        from eyesync.service.incremental import LineAnchor

        dense_spec = spec
        joints = (self.joints.stamps, self.joints.positions)
        dt0 = float(board_values.atVector(DT_KEY)[0]) if board_values.exists(DT_KEY) else 0.0
        values = gtsam.Values(board_values)
        theta = values.atVector(INTRINSICS_KEY) if values.exists(INTRINSICS_KEY) else spec.camera.theta
        c = values.atVector(OFFSETS_KEY) if values.exists(OFFSETS_KEY) else None
        setup = self.setup
        line_spec, line_params, c = line_robot(dense_spec, problem.kinematic_params, c, self.config.line_kinematics)
        held = None  # (board problem with the corrections as variables, their values, covariance) when held
        if line_spec.robot is not spec.robot:  # the corrections are now part of the robot: no longer variables
            held = (problem, board_values.atVector(OFFSETS_KEY), board_cov.marginalCovariance(OFFSETS_KEY))
            problem = build_board_problem(dataclasses.replace(spec, robot=line_spec.robot, params=()), views,
                                          moving, joints, dt0)
            copy_values(problem.values, board_values)
            values = gtsam.Values(problem.values)
        data = build_line_data(line_spec, line_params, self.lines, joints, theta,
                               values.atPose3(X_KEY).matrix(), c, setup.line_plane_normal, setup.line_plane_offset,
                               self.config.line, self.config.robust, self.config.robust_k, dt0, bool(moving),
                               # The rays follow the intrinsics (first order): the lines and the board views then
                               # agree on one camera. Held (rays fixed, intrinsics free in the board factors
                               # alone), the published intrinsics drifted from those X was fitted with (a demo
                               # seed: cx +1.5 -> +3 px, adapted path error 0.60 mm instead of 0.04 mm).
                               refine_intrinsics=values.exists(INTRINSICS_KEY))
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(problem.graph)
        graph.push_back(data.priors)
        for summary in self.summaries:
            graph.add(summary.factor())
        for key, v in data.initial.items():
            values.insert(key, v)
        problem.graph = graph
        problem.prior_sigmas.update(data.prior_sigmas)
        res = solve_two_stage(graph, values, data.block, self.config.coarse_images)
        published_cov = res.marginals
        if held is not None:
            published_cov = self._with_kinematic_uncertainty(held, data, res.values, spec)
        self.last_line_anchor = LineAnchor.from_solution(data.block, res.values, res.marginals, theta,
                                                         spec.camera.skew,
                                                         max(self.config.line.outlier_px, 8 * spec.pixel_sigma),
                                                         self.config.line.offset_prior_sigma,
                                                         self.config.line.smoothness_sigma, data.stamp_limit)
        ev = data.block.system.evaluate(data.block.state(res.values), jacobians=False)
        n_pts = len(data.block.system.images.rays)
        if self.config.max_line_frames is not None and len(self.lines) > self.config.max_line_frames:
            self._summarize_oldest(data.block, res.values, data.lateral_per_image)
        weak = []
        lateral = data.lateral_points + sum(x.lateral_points for x in self.summaries)
        if lateral < self.config.line.min_lateral_points:
            weak = ["scale_error"] + ([] if moving else ["time_offset"])
        stats = {"line_detections_used": data.used, "line_detections_skipped": data.skipped,
                 "line_points_off_centre": lateral, "weakly_excited": weak,
                 "line_points_outliers": data.outliers,
                 "line_points": n_pts, "line_chi2_per_point": ev.chi2 / max(n_pts, 1),
                 "line_reference_length_m": data.block.system.curve.length}
        return problem, res.values, published_cov, res.info, stats

    def _with_kinematic_uncertainty(self, held, data, values: gtsam.Values, spec: ProblemSpec):
        """The line solve's covariance with the held kinematic corrections' uncertainty added ("consider").

        The line images were seen through the calibrated robot held fixed; its corrections are only known to
        the board solution's covariance, and that uncertainty moves X, dt, dz, da too (measured on the Table-2
        robot: without it the distance's sigma was 0.03 mm against errors of 1 mm).
        """
        from eyesync.service.dense_solver import consider_covariance

        board_problem, c, cov_c = held
        params = tuple(board_problem.kinematic_params)
        block = dataclasses.replace(data.block, system=dataclasses.replace(data.block.system, robot=spec.robot,
                                                                           params=params),
                                    has_c=True, n_c=len(params))
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(board_problem.graph)
        graph.push_back(data.priors)
        for summary in self.summaries:
            graph.add(summary.factor())
        at = gtsam.Values(values)
        at.insert(OFFSETS_KEY, c)
        for key in board_problem.values.keys():  # the board views' joint-noise variables, same keys
            if not at.exists(key):
                at.insert(key, board_problem.values.atVector(key))
        return consider_covariance(graph, [block], at, OFFSETS_KEY, cov_c)


    def _summarize_oldest(self, block, values: gtsam.Values, lateral_per_image: np.ndarray) -> None:
        """Summarize the oldest line frames (down to 80 % of ``max_line_frames``) and forget them."""
        from eyesync.service.line_summary import summarize_images

        lines = sorted(self.lines, key=lambda d: d.stamp)
        n_keep = int(0.8 * self.config.max_line_frames)
        t_cut = lines[len(lines) - n_keep - 1].stamp
        idx = np.flatnonzero(block.system.images.stamps <= t_cut)
        if len(idx):
            self.summaries.append(summarize_images(block, values, idx, self.config.line.offset_prior_sigma,
                                                   int(lateral_per_image[idx].sum())))
        self.lines = lines[len(lines) - n_keep:]
        self._line_seqs = SeqWindow(None)
        for d in self.lines:
            self._line_seqs.check(d.seq, d.stamp)
        # Joint states: those the kept frames may need (dt up to its prior's 2 sigma), and those of board views.
        t = self.joints.stamps
        keep = t >= t_cut - 2 * self.config.line.dt_prior_sigma - 0.1
        for det in self.targets:
            keep |= np.abs(t - det.stamp) <= self.config.static_window + 2 * self.config.line.dt_prior_sigma
        self.joints.prune(keep)
        log.info("summarized %d old line frames; keeping %d", len(idx), len(self.lines))


def _culprits(solves_without, candidates: list, ways: int = 4) -> list:
    """The smallest group of ``candidates`` found whose removal lets the solve succeed, given that
    removing them all does (``solves_without(group)``: a trial solve of everything but ``group``).

    The candidates are cut into ``ways`` groups, the newest first; each group whose removal succeeds is
    searched the same way, and the smallest answer is kept (a single frame ends the search). Only removal
    is tested, never a frame beside a part of the others: the [[1, 2], [3, 4]] line frame broke the line
    reference only beside the rest of the lap, and leaving out other large parts of the lap fixed it too.
    """
    if len(candidates) <= 1:
        return list(candidates)
    size = -(-len(candidates) // ways)
    best = list(candidates)
    for start in reversed(range(0, len(candidates), size)):
        group = candidates[start:start + size]
        if solves_without(group):
            found = _culprits(solves_without, group, ways)
            if len(found) < len(best):
                best = found
            if len(best) == 1:
                break
    return best


def _kinematic_sigma(declared: dict | None, config: EstimatorConfig, n: int) -> dict | None:
    """The Setup's ``robot.kinematic_sigma`` per link, the config's defaults where it is silent."""
    if declared is None:
        return None
    default = {"joint_offset": config.joint_offset_sigma, "length": config.length_sigma, "angle": config.twist_sigma}
    return {k: (np.full(n, default[k]) if declared.get(k) is None else np.asarray(declared[k])) for k in default}


def line_robot(spec: ProblemSpec, params: tuple[int, ...], c: np.ndarray | None, mode: str):
    """The spec, DH-correction indices and corrections the line images are seen with.

    ``mode`` (``EstimatorConfig.line_kinematics``): "contract" = the calibrated robot of the board solution,
    held (``Estimate.kinematics``: the robot through which the contract defines dt, dz and da); "joint" = the
    corrections stay variables of the line residuals too.
    """
    if mode not in ("contract", "joint"):
        raise EyesyncError(f"line_kinematics must be contract or joint, got {mode!r}")
    if mode == "joint" or c is None:
        return spec, params, c
    delta = np.zeros(spec.robot.n_params)
    delta[list(params)] = c
    return dataclasses.replace(spec, robot=spec.robot.with_dh_corrections(delta)), (), None


def solve_two_stage(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, block, coarse_images: int):
    """Stage 1: the first, most nonlinear steps (dt from 0 to its value moves every line point by
    millimetres), on every k-th image when there are more than ``coarse_images``. Then the line's reference
    curve is rebuilt from the curve found (the first reference, from a rough reconstruction, deviates at
    scales the offset spline cannot follow: 0.026 px of residual and 11 us of dt in a noise-free test, none
    with the true curve as reference). Stage 2: all images from there, with the joint-noise covariances and
    robust weights set again and held fixed (a solve sees a fixed noise model, as GTSAM factors do)."""
    from eyesync.factors.line_curve import ReferenceCurve
    from eyesync.service.dense_solver import levenberg_marquardt_dense

    system = block.system
    stride = max(1, int(np.ceil(system.images.n_images / coarse_images)))
    first = dataclasses.replace(system, images=system.images.subset(np.arange(0, system.images.n_images, stride)))
    values = levenberg_marquardt_dense(graph, values, [dataclasses.replace(block, system=first)]).values
    curve = system.curve
    rebuilt = ReferenceCurve.from_polyline(curve.offset_polyline(values.atVector(COEF_KEY)), curve.knot_spacing,
                                           n_coefficients=curve.n_coefficients)
    values = gtsam.Values(values)
    values.update(COEF_KEY, np.zeros(curve.n_coefficients))
    block.system = dataclasses.replace(system, curve=rebuilt, freeze_weights=True)
    return levenberg_marquardt_dense(graph, values, [block])


def reprojection_residuals(spec: ProblemSpec, views: list[BoardView], values: gtsam.Values) -> list[np.ndarray]:
    """Corner residuals (N_i, 2) px of each view at ``values``, without robust weights."""
    theta = values.atVector(INTRINSICS_KEY) if values.exists(INTRINSICS_KEY) else spec.camera.theta
    X, T_bt = values.atPose3(X_KEY), values.atPose3(TARGET_KEY)
    return [board_residual(v.corners, v.object_points, X, T_bf, T_bt, theta, spec.camera.skew)[0].reshape(-1, 2)
            for v, T_bf in zip(views, flange_poses(spec, views, values))]


def reprojection_rms(spec: ProblemSpec, views: list[BoardView], values: gtsam.Values) -> float | None:
    """RMS corner reprojection error (px, per corner) over all views (None without views)."""
    if not views:
        return None
    r = np.concatenate(reprojection_residuals(spec, views, values))
    return float(np.sqrt((r**2).sum() / max(len(r), 1)))

