"""``eyesync`` command line: thin parsers over library functions.

Known errors (EyesyncError) print one line and exit 1; anything else keeps its traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from factors.errors import EyesyncError


def _cmd_solve(args) -> int:
    from service.batch import solve_logs

    results = solve_logs(args.logs, args.out, jobs=args.jobs, progress=None if args.quiet else sys.stderr)
    failed = [r for r in results if r.error is not None]
    for r in failed:
        print(f"eyesync solve: {r.path}: {r.error}", file=sys.stderr)
    return 1 if failed else 0


def _cmd_simdata_board(args) -> int:
    from clients.simfiles import write_simulation
    from simdata.board import BoardScenario, simulate_board

    scenario = BoardScenario(robot=args.robot, n_views=args.views, pixel_sigma=args.pixel_sigma,
                             mu_A_deg=args.mu_a_deg, joint_noise=args.joint_noise, seed=args.seed,
                             intrinsics_sigma={"f": 5.0, "c": 5.0, "dist": 0.05} if args.refine_intrinsics else None)
    log_path, truth_path = write_simulation(simulate_board(scenario), args.out, args.truth)
    print(f"wrote {log_path} ({args.views} board views, {args.robot} robot) and {truth_path}")
    return 0


def _cmd_export(args) -> int:
    from clients.export import to_opencv_yaml, to_urdf

    try:
        estimate = json.loads(Path(args.estimate).read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise EyesyncError(f"cannot read Estimate {args.estimate}: {err}") from None
    text = to_urdf(estimate) if args.format == "urdf" else to_opencv_yaml(estimate)
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def _cmd_demo(args) -> int:
    from clients.demo import run_board_demo

    run_board_demo(args.out, seed=args.seed, views=args.views)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="eyesync", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("solve", help="solve logs in batch: OUTDIR/<log stem>.json per log")
    s.add_argument("logs", nargs="+", help="MCAP logs (contract format)")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--jobs", type=int, default=None, help="parallel processes (default: one per core)")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=_cmd_solve)

    sd = sub.add_parser("simdata", help="write simulated logs with their truth")
    sds = sd.add_subparsers(dest="scenario", required=True)
    b = sds.add_parser("board", help="static board views at several robot poses")
    b.add_argument("--out", required=True, help="LOG.mcap to write (truth beside it as LOG.truth.json)")
    b.add_argument("--truth", help="truth JSON path")
    b.add_argument("--views", type=int, default=10)
    b.add_argument("--robot", choices=["nominal", "table2"], default="nominal", help="the TRUE kinematics")
    b.add_argument("--pixel-sigma", type=float, default=0.5, help="corner noise (px)")
    b.add_argument("--mu-a-deg", type=float, default=0.0, help="joint bias mean (deg), pixel-error paper 3.1")
    b.add_argument("--joint-noise", type=float, default=0.0, help="white joint noise (rad)")
    b.add_argument("--refine-intrinsics", action="store_true", help="Setup carries intrinsics sigmas")
    b.add_argument("--seed", type=int, default=0)
    b.set_defaults(func=_cmd_simdata_board)

    e = sub.add_parser("export", help="turn an Estimate into a URDF joint or an OpenCV YAML")
    e.add_argument("estimate", help="Estimate JSON (from eyesync solve)")
    e.add_argument("--format", choices=["urdf", "opencv-yaml"], required=True)
    e.add_argument("--out", help="file to write (default stdout)")
    e.set_defaults(func=_cmd_export)

    d = sub.add_parser("demo", help="simulate a board calibration, log it, solve it, compare with the truth")
    d.add_argument("--out", default="eyesync-demo", help="folder for the log, truth, Estimate and plot")
    d.add_argument("--views", type=int, default=12)
    d.add_argument("--seed", type=int, default=1)
    d.set_defaults(func=_cmd_demo)
    return p


def _single_threaded_blas() -> None:
    """One BLAS thread: eyesync's matrices are small, and OpenBLAS threads spinning on a
    loaded 2-core machine made a 2000x150 QR 100x slower (1 s instead of 9 ms). Must run
    before numpy loads, so the subcommands import their modules lazily."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def main(argv: list[str] | None = None) -> int:
    _single_threaded_blas()
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except EyesyncError as err:
        print(f"eyesync {args.command}: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
