"""Hand-eye calibration on a real robot, judged by held-out prediction: JAKA Zu7, 45 static ChArUco views.

The data (``shared/real/jaka_zu7_charuco``, public: MatthewJin001/3Ddata) hold joint angles, "undistorted"
ChArUco corners (they keep the lens's distortion: ``CAMERA_SIGMA``) and no ground truth. So the test is prediction: K-fold over the views, calibrate on the
training views, then predict the corners of each held-out view from the published Estimate alone — FK of
``Estimate.kinematics`` (the calibrated robot), ``T_flange_camera``, ``T_base_target`` and the intrinsics,
exactly as a client of the contract would — and report the RMS pixel error against the detected corners.

Compared: eyesync with each kinematic model ("auto", the default; "fixed" is a DH-fixed joint reprojection
fit of X and the board pose; "offsets"; "dh"), and OpenCV's five hand-eye methods on PnP board poses (the
board pose in the base then averaged over the training views). Also the fold-to-fold spread of X's
translation, a measure of how repeatable each answer is. That spread is one draw of how 45 views fall
into 5 folds; for eyesync's "auto" and "fixed" the leave-one-view-out jackknife of X (one number, no
partition) and, with ``--partitions N``, the fold spread over N partitions (seeds 0..N-1) put it beside
its scatter.

    python benchmarks/real_handeye.py [--folds 5] [--seed 0] [--partitions 8] [--no-jackknife] [--camera-held]

writes ``benchmarks/results/real_handeye.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
if str(REPO / "benchmarks") not in sys.path:
    sys.path.insert(0, str(REPO / "benchmarks"))

from held_out import cross_validate, fold_spread_over_partitions, jackknife_x_spread, print_table  # noqa: E402
from provenance import finish  # noqa: E402

DATA = REPO.parent / "shared" / "real" / "jaka_zu7_charuco"

# The controller's standard-DH table, fitted there to the robot's own TCP poses (its README, section 1).
JAKA_DH = [
    {"a": 0.0, "alpha": np.pi / 2, "d": 0.120462, "theta_offset": 0.0},
    {"a": 0.359902, "alpha": 0.0, "d": 0.0, "theta_offset": 0.0},
    {"a": 0.303788, "alpha": 0.0, "d": 0.0, "theta_offset": 0.0},
    {"a": 0.0, "alpha": np.pi / 2, "d": -0.115117, "theta_offset": 0.0},
    {"a": 0.0, "alpha": -np.pi / 2, "d": 0.113658, "theta_offset": 0.0},
    {"a": 0.0, "alpha": 0.0, "d": 0.107150, "theta_offset": 0.0},
]


# The camera as the data determine it. K is exact for these pixels: the data set's README recovers it from
# the corners' own depth deprojection (residual 1e-5 px). Their "undistortion" is not: with the distortion
# free, all 45 views determine k1 0.099 +- 0.0035, k2 -0.216 +- 0.011, p1 0.0037 +- 0.0003 (12-28 sigma;
# the DH-held fit: 0.078, -0.166, 0.0065), a lens distortion of the size a RealSense D415's colour camera
# has, whose SDK may report it as 0: "undistorted" pixels then keep it. Held at 0, the DH corrections had
# absorbed it: held-out 1.48 px, X jackknife 2.37 mm; free, 1.25 px and 1.74 mm (docs/benchmarks.md, "Real
# robots"). So the Setup declares K exact (a sigma of 0.001 px) and the distortion unknown (0.1: wide).
CAMERA_SIGMA = {"f": 1e-3, "c": 1e-3, "dist": 0.1}


def load_views(data: Path = DATA, camera_sigma: dict | None = CAMERA_SIGMA) -> tuple[dict, list[dict]]:
    """The Setup and the views ``[{"q": (6,), "corners": (24, 2), "object_points": (24, 3)}]``.

    ``camera_sigma``: the Setup camera's ``sigma`` (``CAMERA_SIGMA``: K exact, the distortion free); None holds
    K and a zero distortion, as the data set's README has it (``--camera-held``)."""
    intr = json.loads((data / "derived" / "model_fit.json").read_text())["intrinsics_fit_undistorted_px"]
    K = [[intr["fx"], 0.0, intr["cx"]], [0.0, intr["fy"], intr["cy"]], [0.0, 0.0, 1.0]]
    camera = {"width": 1280, "height": 720, "K": K, "dist": [0.0] * 4}
    if camera_sigma is not None:
        camera["sigma"] = dict(camera_sigma)
    setup = {"robot": {"dh": JAKA_DH}, "camera": camera, "line_plane": {"normal": [0.0, 0.0, 1.0], "offset": 0.0}}
    joints = np.loadtxt(data / "robot" / "exjoint.txt")
    views = []
    with open(data / "derived" / "views.csv") as f:
        for row in csv.DictReader(f):
            pixels, ids = [], []
            for line in (data / row["pointUndistort_file"]).read_text().split("\n"):
                parts = line.split()
                if len(parts) == 4 and float(parts[3]) == 0.0:  # "id u v 0": the pixel line
                    ids.append(int(parts[0]))
                    pixels.append([float(parts[1]), float(parts[2])])
            ids = np.array(ids)
            # Board object points of its generating script: id i at (0.030 (i % 6), 0.030 (i // 6), 0) m.
            obj = np.stack([0.030 * (ids % 6), 0.030 * (ids // 6), np.zeros(len(ids))], axis=1)
            views.append({"view": int(row["view"]), "q": joints[int(row["exjoint_row_1based"]) - 1],
                          "corners": np.array(pixels), "object_points": obj})
    return setup, views


SPREAD_MODELS = ("auto", "fixed")  # the criterion compares these two's X spreads


def run(n_folds: int = 5, seed: int = 0, data: Path = DATA, jackknife: bool = True, partitions: int = 0,
        camera_sigma: dict | None = CAMERA_SIGMA) -> dict:
    setup, views = load_views(data, camera_sigma)
    result = cross_validate(setup, views, n_folds, seed)
    result["camera_sigma"] = camera_sigma
    if jackknife:
        result["jackknife"] = {m: jackknife_x_spread(setup, views, m) for m in SPREAD_MODELS}
    if partitions:
        result["partitions"] = {m: fold_spread_over_partitions(setup, views, n_folds, range(partitions), m)
                                for m in SPREAD_MODELS}
    return result


def print_spreads(result: dict) -> None:
    for m, r in result.get("jackknife", {}).items():
        print(f"eyesync {m:7s} jackknife X sd {r['X_t_jackknife_rss_mm']:.2f} mm "
              f"({', '.join(f'{v:.2f}' for v in r['X_t_jackknife_sd_mm'])}), leave-one-view-out {r['loo_rms_px']:.3f} px")
    for m, r in result.get("partitions", {}).items():
        print(f"eyesync {m:7s} over {len(r['seeds'])} partitions: held-out {r['mean_heldout_rms_px']:.3f} px "
              f"(max {max(r['heldout_rms_px']):.3f}), X fold spread {r['mean_X_t_fold_spread_mm']:.2f} mm "
              f"({min(r['X_t_fold_spread_mm']):.2f}-{max(r['X_t_fold_spread_mm']):.2f})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--partitions", type=int, default=0, help="also the fold spread over this many partitions")
    ap.add_argument("--no-jackknife", action="store_true", help="skip the leave-one-view-out jackknife of X")
    ap.add_argument("--camera-held", action="store_true",
                    help="hold K and a zero distortion, as the data set's README has it (default: the distortion free)")
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "real_handeye.json")
    args = ap.parse_args(argv)
    if not (args.data / "derived" / "views.csv").exists():
        print(f"real_handeye: no JAKA data at {args.data}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    result = run(args.folds, args.seed, args.data, jackknife=not args.no_jackknife, partitions=args.partitions,
                 camera_sigma=None if args.camera_held else CAMERA_SIGMA)
    if result["camera_sigma"] is None:
        print("camera: K and a zero distortion held (--camera-held)")
    else:
        print(f"camera: K exact, the distortion free (sigma {result['camera_sigma']})")
    print_table(result)
    print_spreads(result)
    return finish(result, "real_handeye.py", argv, t0, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
