"""``eyesync`` command line: thin parsers over library functions.

Errors are one line on stderr, never a traceback, with an exit status per kind:
2 for usage (argparse: an unknown option, a value of the wrong type or range),
1 for what the user can fix (EyesyncError: bad data or values, a path that
cannot be read or written, a port in use), 3 for an internal error (any other
exception; ``EYESYNC_DEBUG=1`` prints its traceback). ``serve`` exits 4 when it lost a child
process (batch solver, log writer) that it could not restore.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import traceback
from pathlib import Path

import eyesync
from eyesync.factors.errors import EyesyncError


KINEMATIC_MODES = ("auto", "fixed", "offsets", "dh")  # service/graph.py (not imported here: --help stays light)
ZENOH_DEFAULT_ENDPOINT = "tcp/127.0.0.1:17447"  # service/zenoh_io.py's DEFAULT_ENDPOINT (not imported: zenoh, ~13 ms)


def _add_kinematics_arg(p) -> None:
    p.add_argument("--kinematics", choices=KINEMATIC_MODES, default="auto",
                   help="kinematic model: auto = the data choose by evidence (or the Setup's robot.kinematic_sigma), "
                        "fixed = trust the Setup's robot, offsets = the joints' zero offsets, dh = every identifiable "
                        "DH parameter (docs/design.md)")


def _cmd_solve(args) -> int:
    from eyesync.service.batch import solve_logs

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise EyesyncError(f"--out {out}: exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise EyesyncError(f"cannot create the output folder {out}: {err.strerror or err}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise EyesyncError(f"cannot write to the output folder {out}")
    from eyesync.service.estimator import EstimatorConfig

    config = EstimatorConfig(kinematics=args.kinematics)
    if args.join is not None:
        from eyesync.service.batch import solve_joined

        if Path(args.join).name != args.join or args.join in ("", ".", ".."):
            raise EyesyncError(f"--join {args.join!r}: a file name for the Estimate, not a path")
        results = [solve_joined(args.logs, str(out), args.join, config, progress=None if args.quiet else sys.stderr,
                                log_estimates=args.log_estimates)]
    else:
        results = solve_logs(args.logs, str(out), jobs=args.jobs, progress=None if args.quiet else sys.stderr,
                             config=config, bag=_bag_options(args) if _reads_bags(args) else None,
                             log_estimates=args.log_estimates)
    failed = [r for r in results if r.error is not None]
    if args.quiet:  # else the progress line of each failed log said why already
        for r in failed:
            print(f"eyesync solve: {r.error}", file=sys.stderr)
    return 1 if failed else 0


def _reads_bags(args) -> bool:
    """Whether the bag options matter: a bag among the logs, or a flag that only bags use (checked then).
    Else ``rosbags`` stays unloaded (~25 ms of a 0.5-s solve of a contract log)."""
    from eyesync.service.log import is_rosbag

    return bool(args.setup or args.robot or args.target or Path(args.camera_info).suffix.lower() in (".yaml", ".yml")
                or any(is_rosbag(p) for p in args.logs))


def _bag_options(args):
    """How ROS 2 bags are read: topics, tf chain, and the Setup from --setup with --robot/--camera-info/--target on top."""
    from eyesync.service.rosbag_input import BagOptions, parse_target_text, read_camera_info_yaml, robot_from_name_or_file

    setup = None
    if args.setup:
        from eyesync.clients.vision.detect import read_setup

        setup = read_setup(args.setup)
    overrides = {}
    if args.robot:
        overrides["robot"] = robot_from_name_or_file(args.robot, args.base_link, args.flange_link)
    camera_info_topic = args.camera_info
    if Path(args.camera_info).suffix.lower() in (".yaml", ".yml"):  # a file, not a topic
        overrides["camera"] = read_camera_info_yaml(args.camera_info)
        camera_info_topic = BagOptions.camera_info
    if args.target:
        overrides["target"] = parse_target_text(args.target)
    if overrides:
        setup = {**(setup or {}), **overrides}
    return BagOptions(setup=setup, joint_states=args.joint_states, image=args.image, camera_info=camera_info_topic,
                      tf=args.tf, tf_static=args.tf_static, robot_description=args.robot_description,
                      base_link=args.base_link, flange_link=args.flange_link)


def _scenario(cls, **values):
    """A simulation scenario, its values checked: a bad one is a user error, not a traceback."""
    try:
        scenario = cls(**values)
        scenario.validate()
    except ValueError as err:
        raise EyesyncError(str(err)) from None
    return scenario


def _cmd_simdata_board(args) -> int:
    from eyesync.clients.simfiles import write_simulation
    from eyesync.simdata.board import BoardScenario, simulate_board

    scenario = _scenario(BoardScenario, robot=args.robot, n_views=args.views, pixel_sigma=args.pixel_sigma,
                         mu_A_deg=args.mu_a_deg, joint_noise=args.joint_noise, seed=args.seed,
                         intrinsics_sigma={"f": 5.0, "c": 5.0, "dist": 0.05} if args.refine_intrinsics else None)
    log_path, truth_path = write_simulation(simulate_board(scenario), args.out, args.truth)
    print(f"wrote {log_path} ({args.views} board views, {args.robot} robot) and {truth_path}")
    return 0


def _cmd_simdata_line(args) -> int:
    from eyesync.clients.simfiles import write_simulation
    from eyesync.simdata.line import LineScenario, simulate_line

    scenario = _scenario(LineScenario, robot=args.robot, seed=args.seed, time_offset=args.time_offset,
                         speed=args.speed, laps=args.laps, test_motion=not args.no_test_motion,
                         n_board_views=0 if args.no_board else args.views, outlier_fraction=args.outliers,
                         layout=args.layout)
    sim = simulate_line(scenario)
    log_path, truth_path = write_simulation(sim, args.out, args.truth)
    n_lines = sum(1 for topic, _, _ in sim.messages if topic == "camera/line")
    print(f"wrote {log_path} ({scenario.n_board_views} board views, {n_lines} line images, {args.laps} laps, "
          f"{args.robot} robot, layout {args.layout}) and {truth_path}")
    return 0


def _cmd_simdata_moving_board(args) -> int:
    from eyesync.clients.simfiles import write_simulation
    from eyesync.simdata.line import MovingBoardScenario, simulate_moving_board

    scenario = _scenario(MovingBoardScenario, robot=args.robot, seed=args.seed, time_offset=args.time_offset,
                         duration=args.duration)
    sim = simulate_moving_board(scenario)
    log_path, truth_path = write_simulation(sim, args.out, args.truth)
    print(f"wrote {log_path} ({sim.truth['eta']} board images over {args.duration:g} s, {args.robot} robot) "
          f"and {truth_path}")
    return 0


def _cmd_plan(args) -> int:
    import numpy as np

    from eyesync.service.estimator import Estimator
    from eyesync.service.log import read_log
    from eyesync.service.messages import MessageError, parse
    from eyesync.service.planning import PlanConfig, plan_from_files

    def pair(text, what):
        try:
            lo, hi = (float(x) for x in text.split(":"))
        except ValueError:
            raise EyesyncError(f"--{what} must be MIN:MAX, got {text!r}") from None
        if not 0 <= lo < hi:
            raise EyesyncError(f"--{what} must be MIN:MAX with 0 <= MIN < MAX, got {text!r}")
        return lo, hi

    est = Estimator()
    if args.setup:
        try:
            obj = json.loads(Path(args.setup).read_text())
        except json.JSONDecodeError as err:
            raise EyesyncError(f"--setup {args.setup}: not JSON ({err})") from None
        obj = obj.get("setup", obj) if isinstance(obj, dict) else obj
        try:
            parse("setup", obj)
        except MessageError as err:
            raise EyesyncError(f"--setup {args.setup}: {err}") from None
        est.add("setup", obj)
    if args.log:
        for rec in read_log(args.log):
            est.add(rec.topic, rec.data)
    if est.setup is None:
        raise EyesyncError("no Setup: give --setup, or a --log that holds one")
    target = est.setup.raw.get("target")
    if args.board:
        try:
            rows, rest = args.board.lower().split("x")
            cols, square = rest.split(":")
            target = {"type": "chessboard", "rows": int(rows), "cols": int(cols), "square": float(square)}
        except ValueError:
            raise EyesyncError(f"--board must be ROWSxCOLS:SQUARE (squares, metres), got {args.board!r}") from None
    if target is not None:
        from eyesync.clients.vision.targets import TargetSpec

        p_target = TargetSpec.from_json(target).object_points()
    elif est.targets:  # the board the log's detections report
        p_target = np.asarray(est.targets[0].object_points, float)
    else:
        raise EyesyncError("which board? the Setup has no target: give --board ROWSxCOLS:SQUARE")
    cfg = PlanConfig(n_candidates=args.candidates, tilt_deg=pair(args.tilt, "tilt"), margin_px=args.margin,
                     distance_m=pair(args.range, "range") if args.range else None, kinematics=args.kinematics,
                     criterion=args.criterion)
    plan = plan_from_files(est, p_target, args.views, cfg, board_pose=args.board_pose, limits=args.limits,
                           seed=args.seed)
    Path(args.out).write_text(json.dumps(plan, indent=1))
    after, before = plan["hand_eye_sigma"]["after"], plan["hand_eye_sigma"]["before"]
    print(f"wrote {args.out}: {len(plan['views'])} views ({plan['candidates']['reachable']} reachable of "
          f"{plan['candidates']['sampled']} sampled); log det {plan['criterion']['log_det'][0]:.1f} -> "
          f"{plan['criterion']['log_det'][-1]:.1f}; predicted X sigma {1e3 * np.linalg.norm(before['trans']):.3g} -> "
          f"{1e3 * np.linalg.norm(after['trans']):.3g} mm, {1e3 * np.linalg.norm(before['rot']):.3g} -> "
          f"{1e3 * np.linalg.norm(after['rot']):.3g} mrad")
    return 0


def _cmd_export(args) -> int:
    from eyesync.clients.exports import NEEDS_URDF, default_parent, render
    from eyesync.clients.exports.frames import Frames
    from eyesync.clients.exports.inputs import check_output, read_estimate, read_urdf, write_output

    out = check_output(args.out) if args.out else None
    if args.urdf and args.format not in NEEDS_URDF:
        raise EyesyncError(f"--urdf is read by --format {', '.join(NEEDS_URDF)} only, not {args.format}")
    estimate = read_estimate(args.estimate)
    urdf = read_urdf(args.urdf, args.base) if args.urdf else None
    # easy_handeye loads <name>.calib (ROS 2) or <name>.yaml: the name is the file's stem.
    frames = Frames(parent=args.parent or default_parent(estimate, args.format), child=args.child,
                    camera_name=args.camera_name, base=args.base or "base_link", target=args.target,
                    calibration_name=out.stem if out else "eyesync_hand_eye")
    write_output(render(estimate, args.format, frames, urdf=urdf), out)
    return 0


def _cmd_demo(args) -> int:
    if args.synthetic:
        from eyesync.clients.demo import run_board_demo, run_sync_demo

        seed = 1 if args.seed is None else args.seed
        run_board_demo(args.out, seed=seed, views=args.views or 12)
        run_sync_demo(args.out, seed=seed)
        return 0
    from eyesync.clients.demo_loop import DemoConfig, run_demo

    overrides = {k: v for k, v in (("board_views", args.views), ("adapt_runs", args.runs),
                                   ("supersample", args.supersample)) if v is not None}
    overrides.update(seed=0 if args.seed is None else args.seed, robot=args.robot, joint_noise=args.joint_noise,
                     time_offset=args.time_offset)
    if args.no_second_layout:
        overrides["second_layout"] = None
    config = DemoConfig.quick(**overrides) if args.quick else DemoConfig(**overrides)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # The whole run's log records (the service's included) go to OUT/demo.log; the terminal keeps its level.
    root = logging.getLogger()
    for h in root.handlers:
        h.setLevel(max(h.level, root.level))
    handler = logging.FileHandler(out / "demo.log", mode="w")
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(handler)
    level = root.level
    root.setLevel(min(level, logging.INFO))
    try:
        run_demo(out, config, json_path=args.json)
    finally:
        root.removeHandler(handler)
        handler.close()
        root.setLevel(level)
    return 0


def _zenoh_options(args):
    """The session's options: --zenoh-config or ZENOH_CONFIG (if any), then --mode, --listen, --connect on top."""
    from eyesync.service.zenoh_io import DEFAULT_ENDPOINT, ZenohOptions

    options = ZenohOptions(args.mode, list(args.listen or []), list(args.connect or []),
                           config_file=args.zenoh_config, from_env=True)
    if options.base_file is None and not options.listen and not options.connect:
        # The embedded default: the service listens on loopback, a query connects there.
        if args.command == "serve":
            options.listen = [DEFAULT_ENDPOINT]
        else:
            options.connect = [DEFAULT_ENDPOINT]
    return options


def _cmd_serve(args) -> int:
    import signal
    import threading

    from eyesync.service.estimator import EstimatorConfig
    from eyesync.service.server import EyesyncService, ServiceConfig

    setup = None
    if args.config:
        try:
            setup = json.loads(Path(args.config).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise EyesyncError(f"cannot read config {args.config}: {err}") from None
        setup = setup.get("setup", setup) if isinstance(setup, dict) else setup
        if not isinstance(setup, dict):
            raise EyesyncError(f"config {args.config}: expected a JSON object (a Setup, or {{\"setup\": ...}})")
    cfg = ServiceConfig(robot=args.robot, prefix=args.prefix, zenoh=_zenoh_options(args),
                        log_dir=Path(args.log_dir) if args.log_dir else None, min_period=args.min_period, setup=setup,
                        relinearize_period=args.relinearize_period, relinearize_duty=args.relinearize_duty,
                        batch_nice=args.batch_nice, worker_priority=args.realtime_priority,
                        rotate_bytes=int(args.rotate_mb * 2**20),
                        batch_line_frames=args.batch_line_frames,
                        profile=Path(args.profile) if args.profile else None, allow_second=args.allow_second,
                        estimator=EstimatorConfig(kinematics=args.kinematics))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    service = EyesyncService(cfg).start()
    if cfg.log_dir is None:
        # No default folder: a service that silently filled some disk would be worse than one that says so.
        print("eyesync serve: WARNING: no --log-dir: NOTHING IS KEPT; a restart starts from no data and the "
              "run cannot be solved again later (pass --log-dir DIR)", file=sys.stderr, flush=True)
    print(f"eyesync serving robot {args.robot!r} ({cfg.zenoh.describe()}); "
          f"log {service.log_path or args.log_dir or 'off'}; Ctrl-C to stop", flush=True)
    try:
        while not stop.wait(0.2):
            pass
    finally:
        service.stop()
    print("eyesync stopped; log closed", flush=True)
    if service.lost:  # a child process lost and not recovered: the final Estimate or the log is incomplete
        print(f"eyesync serve: {'; '.join(service.lost)}", file=sys.stderr, flush=True)
        return 4
    return 0


def _cmd_query(args) -> int:
    import signal
    import threading

    from eyesync.clients.query import run_query

    stop = threading.Event()
    if args.watch:  # Ctrl-C ends the watch between two queries (``run_query``)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    try:
        run_query(args.robot, args.prefix, _zenoh_options(args), args.watch, args.json, args.status, args.period,
                  stop=stop)
    except KeyboardInterrupt:
        if not args.watch:
            raise
        return 0  # Ctrl-C is how a --watch ends
    return 0


def _cmd_detect(args) -> int:
    from eyesync.clients.vision.detect import JsonLinesSink, McapSink, ZenohSink, read_setup, run_detect, target_from_setup
    from eyesync.clients.vision.sources import open_source
    from eyesync.clients.vision.targets import MAX_EDGE_WIDTH_PX, TargetDetector

    setup = read_setup(args.setup) if args.setup else {}
    if args.target:
        text = args.target if args.target.lstrip().startswith("{") else None
        try:
            target = json.loads(text if text is not None else Path(args.target).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise EyesyncError(f"--target must be a target JSON object or a file holding one: {err}") from None
        setup = {**setup, "target": target}
    spec, size = target_from_setup(setup)
    detector = TargetDetector(spec, min_corners=args.min_corners,
                              max_edge_width_px=MAX_EDGE_WIDTH_PX if args.max_blur is None else args.max_blur)
    frames = open_source(args.source, stamps=args.stamps, period=args.period, max_frames=args.max_frames,
                         topic=args.topic)
    sinks = []
    try:
        if args.out:
            sinks.append(McapSink(args.out))
        if args.json or not (args.out or args.publish):
            sinks.append(JsonLinesSink(sys.stdout))
        if args.publish:  # by default, to the local service's endpoint (as query)
            sinks.append(ZenohSink(args.publish, _zenoh_options(args), args.prefix, wait=args.wait))
        summary = run_detect(frames, detector, sinks, image_size=size, report=None if args.quiet else sys.stderr,
                             lines=args.lines)
    finally:
        for sink in sinks:
            sink.close()
    print(f"eyesync detect: {summary.line()}" + (f"; wrote {args.out}" if args.out else ""), file=sys.stderr)
    if summary.found == 0:
        print("eyesync detect: no image gave a detection", file=sys.stderr)
        return 1
    return 0


def _cmd_bridge(args) -> int:
    """``eyesync bridge ros2``: runs until SIGINT/SIGTERM, then prints what it bridged and skipped."""
    import signal
    import threading
    import time

    from eyesync.clients.exports.frames import Frames
    from eyesync.clients.ros2.bridge import ROS_DEFAULT_ENDPOINT, Ros2Bridge, Ros2BridgeConfig
    from eyesync.clients.vision.detect import read_setup
    from eyesync.service.zenoh_io import ZenohOptions

    setup = read_setup(args.setup) if args.setup else None
    target = None
    if args.target:
        text = args.target if args.target.lstrip().startswith("{") else None
        try:
            target = json.loads(text if text is not None else Path(args.target).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise EyesyncError(f"--target must be a target JSON object or a file holding one: {err}") from None
    # The ROS side as rmw_zenoh's own sessions: its config file variable, else a peer connecting to the router.
    ros_config = args.ros_zenoh_config or os.environ.get("ZENOH_SESSION_CONFIG_URI")
    ros = ZenohOptions(args.ros_mode, list(args.ros_listen or []), list(args.ros_connect or []),
                       config_file=ros_config)
    if ros_config is None and not ros.listen and not ros.connect:
        ros.connect = [ROS_DEFAULT_ENDPOINT]
    domain = args.domain_id if args.domain_id is not None else os.environ.get("ROS_DOMAIN_ID", "0")
    try:
        domain = int(domain)
    except ValueError:
        raise EyesyncError(f"ROS_DOMAIN_ID must be an integer, got {domain!r}") from None
    cfg = Ros2BridgeConfig(robot=args.robot, prefix=args.prefix, service=_zenoh_options(args), ros=ros,
                           domain_id=domain, distro=args.distro, joint_states=args.joint_states,
                           image=args.image, compressed_image=args.compressed_image, camera_info=args.camera_info,
                           setup=setup, joints=[j for j in args.joints.split(",") if j] if args.joints else None,
                           target=target, publish_tf=args.publish_tf,
                           tf_frames=Frames(parent=args.tf_parent, child=args.tf_child))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bridge = Ros2Bridge(cfg).start()
    try:
        if args.wait:
            bridge.wait_for_service(args.wait)
        print(f"eyesync bridge ros2: {', '.join(bridge.topics)} (domain {domain}, {args.distro}; "
              f"ROS side {ros.describe()}) -> robot {args.robot!r} ({cfg.service.describe()}); Ctrl-C to stop",
              flush=True)
        t_hint = time.monotonic() + 10.0
        while not stop.wait(0.2):
            if t_hint is not None and time.monotonic() > t_hint:
                t_hint = None
                if not bridge.status()["received"]:  # the usual first problem: the wrong router or domain
                    print(f"eyesync bridge ros2: nothing received in 10 s on {', '.join(bridge.topics)}: is "
                          f"rmw_zenohd reachable ({ros.describe()}), and is ROS_DOMAIN_ID {domain}?",
                          file=sys.stderr, flush=True)
    finally:
        bridge.stop()
    print(f"eyesync bridge ros2: {bridge.summary()}", flush=True)
    return 0


def _add_zenoh_args(p) -> None:
    p.add_argument("--robot", default="robot1", help="robot id (letters, digits, _ and -)")
    p.add_argument("--prefix", default="eyesync", help="key prefix")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh configuration file (Zenoh's json5 format; default: the file named by $ZENOH_CONFIG, "
                        f"else a peer on {ZENOH_DEFAULT_ENDPOINT} with multicast scouting off); --mode, --listen and "
                        "--connect go on top of it")
    p.add_argument("--mode", choices=["peer", "client", "router"], help="zenoh mode (default: the config's, or peer)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/0.0.0.0:17447 (repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")


def _number(kind, low: float, inclusive: bool):
    """An argparse type: ``kind`` (int or float) above ``low`` (or at it, with ``inclusive``)."""
    def parse(text: str):
        value = kind(text)  # ValueError: argparse says "invalid ... value"
        if not (value >= low if inclusive else value > low) or value != value:
            raise argparse.ArgumentTypeError(f"must be {'>=' if inclusive else '>'} {low:g}, got {text}")
        return value
    parse.__name__ = kind.__name__
    return parse


_positive_int = _number(int, 0, inclusive=False)
_positive_float = _number(float, 0.0, inclusive=False)
_non_negative_float = _number(float, 0.0, inclusive=True)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in ``--help``, except where there is none to show (None, a flag's False)."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """The parser of every (sub)command: the defaults shown in its help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)


class _VersionAction(argparse.Action):
    """``--version``: the version is looked up only when asked for (importlib.metadata: ~30 ms a start)."""

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog} {eyesync.__version__}")  # on stdout, as argparse's own version action
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="eyesync", description=__doc__.splitlines()[0])
    p.add_argument("--version", action=_VersionAction, nargs=0, help="show the version and exit")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)  # subparsers are _Parser too (argparse's default)

    s = sub.add_parser("solve", help="solve logs in batch: OUTDIR/<log stem>.json per log")
    s.add_argument("logs", nargs="+", help="MCAP logs (contract format), or ROS 2 bags (rosbag2 folders, .mcap or "
                                           ".db3 files; docs/ros2.md)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--jobs", type=_positive_int, default=None, help="parallel processes (default: one per core)")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.add_argument("--join", metavar="NAME", help="solve the logs as one run (the files one service wrote, e.g. "
                   "LOGDIR/r1-*.mcap): their messages merged in log-time order, one Estimate OUTDIR/NAME.json")
    s.add_argument("--log-estimates", action="store_true", help="also OUTDIR/<log stem>.estimates.mcap for "
                   "Foxglove: the Estimate over every tenth of the log and its camera frame (docs/exports.md)")
    _add_kinematics_arg(s)
    bag = s.add_argument_group("ROS 2 bags", "what a bag does not say, and where it says it (docs/ros2.md); the "
                                           "Setup wins over the bag, these flags over the Setup")
    bag.add_argument("--setup", help="JSON file with a Setup (or {\"setup\": ...}), possibly without robot or camera")
    bag.add_argument("--robot", help="the robot: a built-in one (kr6_r900, ur5e, panda) or a FILE.urdf (with "
                                     "--base-link, --flange-link)")
    bag.add_argument("--target", help="the board: TYPE:COLSxROWS:SQUARE[:MARKER:DICT], squares along x and y, "
                                      "metres, e.g. charuco:5x7:0.034:0.028:DICT_6X6_250")
    bag.add_argument("--joint-states", default="/joint_states", help="sensor_msgs/JointState topic")
    bag.add_argument("--image", default="/camera/color/image_raw", help="sensor_msgs/Image or CompressedImage topic")
    bag.add_argument("--camera-info", default="/camera/color/camera_info",
                     help="sensor_msgs/CameraInfo topic, or a ROS camera_info FILE.yaml")
    bag.add_argument("--tf", default="/tf", help="tf topic: flange poses where the bag has no joint states")
    bag.add_argument("--tf-static", default="/tf_static", help="static tf topic")
    bag.add_argument("--robot-description", default="/robot_description",
                     help="std_msgs/String topic with the URDF (the robot where the Setup has none)")
    bag.add_argument("--base-link", help="robot base frame of the URDF and tf chain (default: the URDF's root; in "
                                         "tf base_link, or the root of a single chain)")
    bag.add_argument("--flange-link", help="flange frame of the URDF and tf chain (default: tool0, or in tf the end "
                                           "of a single chain)")
    s.set_defaults(func=_cmd_solve)

    sd = sub.add_parser("simdata", help="write simulated logs with their truth")
    sds = sd.add_subparsers(dest="scenario", required=True)
    b = sds.add_parser("board", help="static board views at several robot poses")
    b.add_argument("--out", required=True, help="LOG.mcap to write (truth beside it as LOG.truth.json)")
    b.add_argument("--truth", help="truth JSON path (default: beside the log)")
    b.add_argument("--views", type=int, default=10, help="board views")
    b.add_argument("--robot", choices=["nominal", "table2"], default="nominal", help="the TRUE kinematics")
    b.add_argument("--pixel-sigma", type=float, default=0.5, help="corner noise (px)")
    b.add_argument("--mu-a-deg", type=float, default=0.0, help="joint bias mean (deg), pixel-error paper 3.1")
    b.add_argument("--joint-noise", type=float, default=0.0, help="white joint noise (rad)")
    b.add_argument("--refine-intrinsics", action="store_true", help="Setup carries intrinsics sigmas")
    b.add_argument("--seed", type=int, default=0, help="random seed")
    b.set_defaults(func=_cmd_simdata_board)

    ln = sds.add_parser("line", help="Lange & Hirzinger's three phases: board views, test motion, line following")
    ln.add_argument("--out", required=True, help="LOG.mcap to write (truth beside it as LOG.truth.json)")
    ln.add_argument("--truth", help="truth JSON path (default: beside the log)")
    ln.add_argument("--robot", choices=["nominal", "table2"], default="nominal", help="the TRUE kinematics")
    ln.add_argument("--seed", type=int, default=0, help="random seed")
    ln.add_argument("--time-offset", type=float, default=0.010, help="camera clock offset dt (s)")
    ln.add_argument("--speed", type=float, default=0.7, help="line following speed (m/s)")
    ln.add_argument("--laps", type=int, default=1, help="line following runs, back and forth")
    ln.add_argument("--views", type=int, default=8, help="static board views of phase 1")
    ln.add_argument("--no-test-motion", action="store_true", help="skip phase 2")
    ln.add_argument("--no-board", action="store_true", help="skip phase 1")
    ln.add_argument("--outliers", type=float, default=0.0, metavar="FRACTION", help="fraction of gross line outliers")
    ln.add_argument("--layout", type=int, default=0, help="which line curve")
    ln.set_defaults(func=_cmd_simdata_line)

    mb = sds.add_parser("moving-board", help="the robot moving continuously in front of the board")
    mb.add_argument("--out", required=True, help="LOG.mcap to write (truth beside it as LOG.truth.json)")
    mb.add_argument("--truth", help="truth JSON path (default: beside the log)")
    mb.add_argument("--robot", choices=["nominal", "table2"], default="nominal", help="the TRUE kinematics")
    mb.add_argument("--seed", type=int, default=0, help="random seed")
    mb.add_argument("--time-offset", type=float, default=0.010, help="camera clock offset dt (s)")
    mb.add_argument("--duration", type=float, default=30.0, help="length of the run (s)")
    mb.set_defaults(func=_cmd_simdata_moving_board)

    from eyesync.clients.exports import FORMATS

    e = sub.add_parser("export", help="turn an Estimate into what ROS, easy_handeye, Kalibr or OpenCV load",
                       description="Formats: " + "; ".join(f"{k}: {v[2]}" for k, v in FORMATS.items())
                       + ". Frames: docs/exports.md.")
    e.add_argument("estimate", help="Estimate JSON: a file of eyesync solve, or what eyesync query --json "
                                    "printed (- reads standard input)")
    e.add_argument("--format", choices=list(FORMATS), required=True)
    e.add_argument("--out", help="file to write (default stdout)")
    e.add_argument("--parent", default=None,
                   help="tf frame of eyesync's flange, where the Setup's kinematic chain ends (default tool0, "
                        "ROS-Industrial's all-zeros TCP; urdf-calibrated of a URDF robot: its flange_link)")
    e.add_argument("--child", default="camera_optical_frame",
                   help="tf frame of the camera (OpenCV optical axes: x right, y down, z forward)")
    e.add_argument("--camera-name", default="camera", help="camera_info's camera_name; Kalibr's /NAME/image_raw")
    e.add_argument("--base", default=None, help="easy_handeye's robot_base_frame (default base_link); "
                                                "urdf-calibrated of a DH robot: the chain's base link (default the "
                                                "URDF's root)")
    e.add_argument("--urdf", metavar="ROBOT.urdf", help="the robot's URDF (after xacro), for urdf-calibrated")
    e.add_argument("--target", default="calibration_target", help="easy_handeye's tracking_marker_frame")
    e.set_defaults(func=_cmd_export)

    pl = sub.add_parser("plan", help="the next board views to measure: reachable joint configurations that see the "
                                     "whole board and add the most information (docs/planning.md)")
    pl.add_argument("--setup", help="JSON file with the Setup (or {\"setup\": ...}); default: the --log's")
    pl.add_argument("--log", help="MCAP log with the views so far (solved: X, board pose, kinematics from them)")
    pl.add_argument("--board-pose", help="JSON file with T_base_target (4x4, or an object holding it, e.g. an Estimate); "
                                         "default: from the --log's views")
    pl.add_argument("--board", help="the board when the Setup has no target: a chessboard ROWSxCOLS:SQUARE (squares, m)")
    pl.add_argument("--views", type=_positive_int, required=True, help="views to plan")
    pl.add_argument("--out", required=True, help="the plan (JSON): joint angles per view, the criterion, predicted sigmas")
    pl.add_argument("--limits", help="JSON file with joint limits (rad): {\"lower\": [...], \"upper\": [...]} "
                                     "(default: the Setup's robot.joint_limits, else +-170 deg)")
    pl.add_argument("--range", help="camera to board centre distance MIN:MAX (m); default: from the board's size "
                                    "and the field of view")
    pl.add_argument("--tilt", default="5:45", help="camera tilt from the board normal MIN:MAX (deg)")
    pl.add_argument("--margin", type=_non_negative_float, default=20.0, help="board points this far inside the image (px)")
    pl.add_argument("--candidates", type=_positive_int, default=1500, help="camera poses sampled")
    pl.add_argument("--kinematics", choices=("dh", "offsets", "fixed"), default="dh",
                    help="kinematic corrections to plan for (the identifiable ones among them)")
    # service.planning.CRITERIA, written out: importing the planner (gtsam) would slow every command's start
    pl.add_argument("--criterion", choices=("x_and_kinematics", "x", "x_translation"), default="x_and_kinematics",
                    help="log det of the information of X and the identifiable corrections, or of X alone; "
                         "or the trace of X's translation covariance (x_translation)")
    pl.add_argument("--seed", type=int, default=0, help="random seed of the candidates")
    pl.set_defaults(func=_cmd_plan)

    sv = sub.add_parser("serve", help="the live service: estimates from the robot's messages over Zenoh")
    _add_zenoh_args(sv)
    sv.add_argument("--config", help="JSON file with a Setup (or {\"setup\": ...}) used until one arrives")
    sv.add_argument("--log-dir", help="folder for the MCAP logs (replayed on restart; without it nothing is kept)")
    sv.add_argument("--min-period", type=_non_negative_float, default=0.0,
                    help="seconds between published estimates (0: after every update)")
    sv.add_argument("--relinearize-period", type=_positive_float, default=1.0,
                    help="seconds between the starts of two background batch solves")
    sv.add_argument("--relinearize-duty", type=float, default=0.33,
                    help="at most this fraction of the time in background batch solves (0-1]")
    sv.add_argument("--batch-nice", type=int, default=5,
                    help="niceness of the background batch solver process (live updates first)")
    sv.add_argument("--realtime-priority", type=int, default=10, choices=range(0, 100), metavar="0-99",
                    help="SCHED_FIFO priority of the worker thread where permitted (0: the normal scheduler)")
    sv.add_argument("--rotate-mb", type=_positive_float, default=256.0, help="start a new log file after this many MB")
    sv.add_argument("--batch-line-frames", type=_positive_int, default=15_000,
                    help="line frames the batch solver keeps before summarizing the oldest (bounded memory)")
    sv.add_argument("--profile", help="write a cProfile of the worker thread to this file on exit (pstats format)")
    sv.add_argument("--allow-second", action="store_true",
                    help="start even when another service of this robot is live (both then publish estimates)")
    _add_kinematics_arg(sv)
    sv.set_defaults(func=_cmd_serve)

    qy = sub.add_parser("query", help="print the current estimate of a running service")
    _add_zenoh_args(qy)
    qy.add_argument("--watch", action="store_true", help="repeat every --period s")
    qy.add_argument("--period", type=_non_negative_float, default=1.0, help="seconds between two --watch queries")
    qy.add_argument("--json", action="store_true", help="JSON for scripts")
    qy.add_argument("--status", action="store_true", help="also the service's status")
    qy.set_defaults(func=_cmd_query)

    d = sub.add_parser("demo", help="the live service and a simulated robot cell in closed loop: Lange & "
                                     "Hirzinger's three phases and Table I (--synthetic: the logged simulations)")
    d.add_argument("--out", default="eyesync-demo", help="folder for plots, the service log and report.txt")
    d.add_argument("--quick", action="store_true", help="the short variant (under 2 minutes): fewer board views "
                                                        "and runs, no supersampling, no rows 3-7")
    d.add_argument("--json", help="write the per-run errors and the final estimate beside the truth to this file")
    d.add_argument("--views", type=int, default=None, help="static board views (default 16, --quick 10; "
                                                           "--synthetic 12)")
    d.add_argument("--runs", type=int, default=None, help="adaptation runs with everything compensated (default 3, "
                                                          "--quick 2)")
    d.add_argument("--supersample", type=int, default=None, help="render at this multiple and average "
                                                                 "(default 2, --quick 1)")
    d.add_argument("--robot", choices=["nominal", "table2"], default="nominal", help="the cell's TRUE kinematics")
    d.add_argument("--time-offset", type=float, default=0.010, help="injected camera time offset dt (s)")
    d.add_argument("--joint-noise", type=float, default=0.0, help="white noise on the reported joint angles (rad)")
    d.add_argument("--no-second-layout", action="store_true", help="skip the runs on a second cable layout")
    d.add_argument("--seed", type=int, default=None, help="seed (default 0; --synthetic 1)")
    d.add_argument("--synthetic", action="store_true", help="the earlier demo instead: simulated logs (board "
                                                            "calibration vs OpenCV, the three phases) solved in batch")
    d.set_defaults(func=_cmd_demo)

    dt = sub.add_parser("detect", help="find the Setup's calibration target in images: camera/target messages "
                                       "(and with --lines camera/line) to an MCAP log, JSON lines or Zenoh "
                                       "(docs/detect.md)")
    dt.add_argument("source", help="a folder of images (sorted by name), a video file, a camera index (0, 1, ...), "
                                   "or a ROS 2 bag (its image topic: --topic)")
    dt.add_argument("--setup", help="JSON file with a Setup (or {\"setup\": ...}): its target, and its camera's "
                                    "width and height that every image must have")
    dt.add_argument("--target", help="the target as JSON text or a JSON file, e.g. '{\"type\": \"charuco\", "
                                     "\"cols\": 5, \"rows\": 7, \"square\": 0.034, \"marker\": 0.028}' "
                                     "(replaces the Setup's)")
    dt.add_argument("--out", help="MCAP log to write (camera/target messages)")
    dt.add_argument("--json", action="store_true", help="JSON lines on stdout (the default without --out/--publish)")
    dt.add_argument("--lines", action="store_true",
                    help="an image with no part of the board is a line image: the dark line's centre on 30 rows, "
                         "a camera/line message (as a bag's line images in eyesync solve)")
    dt.add_argument("--topic", help="bag only: the sensor_msgs/Image or CompressedImage topic (default "
                                    "/camera/color/image_raw, or that name with /compressed)")
    dt.add_argument("--stamps", help="folder only: CSV of filename,stamp (s)")
    dt.add_argument("--period", type=float, default=1.0, help="folder without --stamps: image i at i * PERIOD s")
    dt.add_argument("--max-frames", type=int, default=None, help="stop after this many images")
    dt.add_argument("--min-corners", type=int, default=None,
                    help="fewest points of a detection (default: half the board's, at least 4)")
    dt.add_argument("--max-blur", type=float, default=None, metavar="PX",
                    help="largest median edge width at the points (px) before an image counts as blurred "
                         "(default 5: a sharp edge measures 2)")
    dt.add_argument("--publish", metavar="ROBOT", help="also put each detection on <prefix>/ROBOT/camera/target "
                                                       "(a line's on .../camera/line)")
    dt.add_argument("--prefix", default="eyesync", help="key prefix for --publish")
    dt.add_argument("--zenoh-config", metavar="FILE", help="Zenoh configuration file for --publish (as serve's)")
    dt.add_argument("--mode", choices=["peer", "client"], default=None, help="zenoh mode for --publish")
    dt.add_argument("--listen", action="append", help="zenoh endpoint to listen on (repeatable)")
    dt.add_argument("--connect", action="append", help="zenoh endpoint to connect to (repeatable; default: the "
                                                       "local service's)")
    dt.add_argument("--wait", type=float, default=None, metavar="S",
                    help="with --publish: wait up to S s for the service before the first put")
    dt.add_argument("--quiet", action="store_true", help="no line per skipped image (the summary stays)")
    dt.set_defaults(func=_cmd_detect)

    br = sub.add_parser("bridge", help="feed the service from another middleware (docs/ros2_live.md)")
    brs = br.add_subparsers(dest="middleware", required=True)
    r2 = brs.add_parser("ros2", help="ROS 2 topics as rmw_zenoh puts them (no ROS install): JointState to "
                                     "joint_states, images through the target detector to camera/target")
    _add_zenoh_args(r2)
    r2.add_argument("--ros-zenoh-config", metavar="FILE",
                    help="Zenoh configuration of the ROS side (default: $ZENOH_SESSION_CONFIG_URI, else a peer "
                         "connecting to rmw_zenoh's router at tcp/localhost:7447)")
    r2.add_argument("--ros-mode", choices=["peer", "client"], default=None, help="zenoh mode of the ROS side")
    r2.add_argument("--ros-connect", action="append", metavar="ENDPOINT",
                    help="ROS side endpoint to connect to, e.g. tcp/localhost:7447 (repeatable)")
    r2.add_argument("--ros-listen", action="append", metavar="ENDPOINT", help="ROS side endpoint to listen on")
    r2.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID, else 0)")
    r2.add_argument("--distro", choices=["humble", "jazzy"], default="jazzy",
                    help="whose message definitions decode the CDR (both are read whatever the type hash)")
    r2.add_argument("--joint-states", default="/joint_states", help="sensor_msgs/JointState topic")
    r2.add_argument("--joints", metavar="NAMES",
                    help="the robot's joints in kinematic order, comma-separated (default: the Setup's "
                         "robot.joint_names; else every joint as it comes)")
    r2.add_argument("--setup", help="JSON file with a Setup (or {\"setup\": ...}): put on the service whenever it "
                                    "comes alive; its joint names, target and camera size are used")
    r2.add_argument("--image", metavar="TOPIC", help="sensor_msgs/Image topic to detect the target in")
    r2.add_argument("--compressed-image", metavar="TOPIC", help="sensor_msgs/CompressedImage topic, the same")
    r2.add_argument("--camera-info", metavar="TOPIC", help="sensor_msgs/CameraInfo topic (checks the image size)")
    r2.add_argument("--target", help="the calibration target as JSON text or a file (replaces the Setup's)")
    r2.add_argument("--wait", type=float, default=None, metavar="S",
                    help="wait up to S s for the service before bridging (exit 1 if none comes)")
    r2.add_argument("--publish-tf", action="store_true",
                    help="put the service's hand-eye on ROS's /tf_static (tf2_msgs/TFMessage, at most once a second)")
    r2.add_argument("--tf-parent", default="tool0", help="tf frame of eyesync's flange (as eyesync export's --parent)")
    r2.add_argument("--tf-child", default="camera_optical_frame", help="tf frame of the camera (OpenCV optical axes)")
    r2.set_defaults(func=_cmd_bridge)
    return p


def _single_threaded_blas() -> None:
    """One BLAS thread: eyesync's matrices are small, and OpenBLAS threads spinning on a
    loaded 2-core machine made a 2000x150 QR 100x slower (1 s instead of 9 ms). Must run
    before numpy loads, so the subcommands import their modules lazily."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run() -> int:
    """The ``eyesync`` command: ``main`` in a process of its own (a finished ``solve`` ends at once)."""
    return main(exit_when_solved=True)


def _exit_now(code: int) -> None:
    """End the process with ``code`` now, without the interpreter's teardown of gtsam, scipy and OpenCV
    (~0.1 s of a 1-s ``eyesync solve``): what the command wrote is closed (``service.batch`` writes in
    ``with`` blocks and whole files), and the logging and standard streams are flushed here."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv: list[str] | None = None, *, exit_when_solved: bool = False) -> int:
    """Run one command; its exit status: 0 done, 1 a user error, 2 a usage error, 3 an internal error.

    ``exit_when_solved``: a ``solve`` that returns ends the process (``_exit_now``; for ``run``, not for a
    caller that goes on)."""
    _single_threaded_blas()
    args = build_parser().parse_args(argv)  # usage errors: argparse prints them and exits 2
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    name = " ".join(["eyesync", args.command] + ([args.scenario] if args.command == "simdata" else []))
    debug = bool(os.environ.get("EYESYNC_DEBUG"))
    try:
        code = args.func(args)
        if exit_when_solved and args.command == "solve":
            _exit_now(code)
        return code
    except EyesyncError as err:
        if debug:
            traceback.print_exc()
        print(f"{name}: {_one_line(err)}", file=sys.stderr)
        return 1
    except OSError as err:  # a path that cannot be read or written (the commands check most themselves)
        if debug:
            traceback.print_exc()
        what = f"{err.filename}: {err.strerror}" if err.strerror and err.filename else err
        print(f"{name}: {_one_line(what)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # noqa: BLE001 - a bug: one line here, the traceback on request
        if debug:
            traceback.print_exc()
        print(f"{name}: internal error: {type(err).__name__}: {_one_line(err)} "
              "(a bug; run again with EYESYNC_DEBUG=1 for the traceback)", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(run())
