"""Hand-eye calibration of a real Franka Panda (7 joints, modified DH or URDF), judged by held-out prediction.

The data (``shared/real/franka_panda_charuco``, public: kvasios/franka-handeye): 12 static views of a
ChArUco board from a wrist RealSense, the arm's 7 joint angles, factory intrinsics, and ChArUco corners
re-detected with OpenCV (``derived_charuco_corners.json``; ``eyesync detect`` finds the same corners on the
images: docs/detect.md). The Setup is the user's own file (``shared/real/inputs/franka_setup.json``: the
Panda in Craig's modified DH with a 0.107 m flange; ``franka_setup_urdf.json``: the same robot as a URDF).

Reported, K-fold over the views (calibrate on the rest, predict the held-out corners from the Estimate
alone): eyesync with each kinematic model and with the robot as DH and as URDF, OpenCV's methods, and the
data set's own published answer (its ``calibration_result.json``: Daniilidis, camera in the hand's TCP
frame, moved to the flange through Franka's ``F_T_EE = Rz(-45 deg) Tz(0.1034 m)``).

    python benchmarks/real_franka.py [--folds 4] [--seed 0]

writes ``benchmarks/results/real_franka.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from held_out import cross_validate, print_table, solve, with_mean_board_pose  # noqa: E402
from provenance import finish  # noqa: E402

REAL = REPO.parent / "shared" / "real"
DATA = REAL / "franka_panda_charuco"
SETUPS = {"dh": REAL / "inputs" / "franka_setup.json", "urdf": REAL / "inputs" / "franka_setup_urdf.json"}


def load_views(data: Path = DATA) -> list[dict]:
    corners = json.loads((data / "derived_charuco_corners.json").read_text())["views"]
    views = []
    for name in sorted(corners):
        c = corners[name]
        pose = json.loads((data / "captured-data" / name / "data.json").read_text())
        views.append({"view": name, "q": np.array(pose["joint_pose"]),
                      "corners": np.array(json.loads(c["corners"]) if isinstance(c["corners"], str) else c["corners"]),
                      "object_points": np.array(json.loads(c["object_points"]) if isinstance(c["object_points"], str)
                                                else c["object_points"])})
    return views


def published_answer(data: Path = DATA) -> np.ndarray:
    """The data set's own X (camera in the hand's TCP frame) as T_flange_camera."""
    T_ee_camera = np.array(json.loads((data / "hand-eye-calibration-output" / "calibration_result.json")
                                      .read_text())["T_cam_gripper"])
    c, s = np.cos(-np.pi / 4), np.sin(-np.pi / 4)
    T_flange_ee = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0.1034], [0, 0, 0, 1.0]])
    return T_flange_ee @ T_ee_camera


def run(n_folds: int = 4, seed: int = 0) -> dict:
    views = load_views()
    setups = {k: json.loads(p.read_text()) for k, p in SETUPS.items()}
    X_pub = published_answer()
    extra = {"eyesync urdf auto": lambda train: {**solve(setups["urdf"], train, "auto"), "_setup": setups["urdf"]},
             "eyesync urdf fixed": lambda train: {**solve(setups["urdf"], train, "fixed"), "_setup": setups["urdf"]},
             "published (Daniilidis)": lambda train: with_mean_board_pose(setups["dh"], train, X_pub)}
    result = cross_validate(setups["dh"], views, n_folds, seed, extra)
    # DH and URDF: the same robot, so the same Estimate (all views).
    dh, urdf = solve(setups["dh"], views, "auto"), solve(setups["urdf"], views, "auto")
    result["dh_vs_urdf_all_views"] = {
        "X_t_difference_mm": float(np.linalg.norm(np.array(dh["T_flange_camera"])[:3, 3]
                                                  - np.array(urdf["T_flange_camera"])[:3, 3]) * 1e3),
        "models": [dh["kinematics"]["model"].get("kind"), urdf["kinematics"]["model"].get("kind")],
        "rms_px": [dh["stats"]["rms_reprojection_px"], urdf["stats"]["rms_reprojection_px"]]}
    return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--folds", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "real_franka.json")
    args = ap.parse_args(argv)
    if not (DATA / "derived_charuco_corners.json").exists() or not all(p.exists() for p in SETUPS.values()):
        print(f"real_franka: no Franka data under {REAL}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    result = run(args.folds, args.seed)
    print_table(result)
    print("DH vs URDF, all views:", result["dh_vs_urdf_all_views"])
    return finish(result, "real_franka.py", argv, t0, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
