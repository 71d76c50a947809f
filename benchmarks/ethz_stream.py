"""A real robot-arm stream of flange poses and board poses: ``eyesync solve`` against the reference fits.

The log (``shared/real/inputs/ethz_stream_v2.mcap``: ETH ASL hand_eye_calibration, a real arm with an
SR300, 56 s of continuous motion) is contract v2: ``flange_pose`` at 50 Hz, ``camera/target_pose`` at
30 Hz, a Setup without a robot. It has no ground truth. Its check file holds reference fits made beside
the data: the lag from an AX = XB rotation misfit over a lag grid (contract dt = -lag, +-~10 ms) and
OpenCV Daniilidis on a 1 s subsample at that lag. This script solves the log exactly as ``eyesync solve``
does (``service.batch.solve_log``), prints dt and X with their sigmas and compares them with those
figures, and with the time offset of that repository's own time alignment (its README's
``compute_aligned_poses`` step, ``time_alignment.calculate_time_offset``), redone here from its description
on the two CSVs it was developed on (``shared/real/ethz_robot_arm_stream/``), for comparison only:
both orientation streams resampled by SLERP at the coarser mean step, the angular velocity between
samples, clipped at a percentile (99.5 robot, 99 camera) and smoothed by a 25-sample box, the norms
cross-correlated, the best lag the offset.

    python benchmarks/ethz_stream.py [--log PATH] [--check PATH]

writes ``benchmarks/results/ethz_stream.json`` and prints the comparison.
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
from scipy.spatial.transform import Rotation  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from provenance import git_describe, run_meta, write_json  # noqa: E402
from eyesync.service.batch import estimator_from_log  # noqa: E402

INPUTS = REPO.parent / "shared" / "real" / "inputs"
STREAM = REPO.parent / "shared" / "real" / "ethz_robot_arm_stream"
ROBOT_CSV = STREAM / "robot_arm_complete_bag_color_and_ir_base_link_sr300_hinge.csv"  # base_link -> hinge, 50 Hz
CAMERA_CSV = STREAM / "robot_arm_complete_bag_color_and_ir_target_ir.csv"  # target -> ir camera, 30 Hz
LOG = INPUTS / "ethz_stream_v2.mcap"
CHECK = INPUTS / "ethz_stream_v2.check.json"
REFERENCE_DT_TOLERANCE = 0.010  # s: the reference's lag curve is shallow, +-~10 ms (its README)


def reference_figures(check: dict) -> dict:
    """The check file's figures for the reading the log uses (CSV1, inv(CSV2)) at the lag."""
    used = next(r for r in check["pose_directions_at_lag"]
                if r["T_base_flange"] == "CSV1" and r["T_camera_target"] == "inv(CSV2)")
    d = used["daniilidis"]
    return {"dt_s": check["time_alignment"]["contract_dt_s"], "T_flange_camera": d["T_flange_camera"],
            "X_t_mm": d["t_mm"], "T_base_target_t_mm": d["T_base_target_t_mm"],
            "T_base_target_spread_pos_mm": d["T_base_target_spread_pos_mm"], "method": "Daniilidis, 57 poses 1 s "
            "apart, at the lag of an AX=XB rotation misfit grid"}


def read_pose_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (N,) s and quaternions (N, 4) ``x, y, z, w`` of a ``t, x, y, z, qx, qy, qz, qw`` CSV."""
    rows = np.loadtxt(path, delimiter=",")
    return rows[:, 0], rows[:, 4:8]


def angular_speed_signal(t: np.ndarray, q: np.ndarray, step: float, kernel: int, clip_percentile: float):
    """The ethz alignment's signal: SLERP at ``step``, angular velocity between samples (rad/s), clipped at
    ``clip_percentile`` of its entries, smoothed by a ``kernel``-sample box, its norm; with the samples' times."""
    from scipy import ndimage
    from scipy.spatial.transform import Slerp

    samples = np.linspace(t[0], t[-1], int((t[-1] - t[0]) / step) + 1)
    R = Slerp(t, Rotation.from_quat(q))(samples)
    w = (R[:-1].inv() * R[1:]).as_rotvec() / np.diff(samples)[:, None]  # its norm does not depend on the frame
    cap = np.percentile(w, clip_percentile)
    w = ndimage.uniform_filter1d(np.clip(w, -cap, cap), kernel, axis=0, mode="constant")
    return samples[:-1], np.linalg.norm(w, axis=1)


def ethz_time_offset(robot_csv: Path = ROBOT_CSV, camera_csv: Path = CAMERA_CSV) -> dict:
    """The offset (s) hand_eye_calibration's alignment adds to the robot's stamps to put them on the camera's
    clock, and the contract's dt it means (dt = -offset: a camera stamp t is robot time t + dt)."""
    from scipy import signal

    t_a, q_a = read_pose_csv(robot_csv)
    t_b, q_b = read_pose_csv(camera_csv)
    step = max(np.mean(np.diff(t_a)), np.mean(np.diff(t_b)))  # the coarser of the two, as there
    s_a, w_a = angular_speed_signal(t_a, q_a, step, 25, 99.5)
    s_b, w_b = angular_speed_signal(t_b, q_b, step, 25, 99.0)
    corr = signal.correlate(w_b, w_a)
    lag = np.arange(-len(w_a) + 1, len(w_b))[int(np.argmax(corr))]
    offset = step * lag + s_b[0] - s_a[0]
    return {"offset_s": float(offset), "contract_dt_s": float(-offset), "step_s": float(step),
            "method": "hand_eye_calibration's time alignment (angular-speed cross-correlation at the coarser "
                      "step), redone in this benchmark"}


def compare(est: dict, ref: dict) -> dict:
    """Differences of the Estimate from the reference, in their units and in the Estimate's sigmas."""
    X, X_ref = np.asarray(est["T_flange_camera"]), np.asarray(ref["T_flange_camera"])
    sig_t = np.asarray(est["hand_eye_sigma"]["trans"])
    d_t = X[:3, 3] - X_ref[:3, 3]
    d_rot = Rotation.from_matrix(X[:3, :3] @ X_ref[:3, :3].T).as_rotvec()  # flange frame, as hand_eye_sigma
    sig_r = np.asarray(est["hand_eye_sigma"]["rot"])
    dt, ref_dt = est["time_offset"], ref["dt_s"]
    T_bt = np.asarray(est["T_base_target"])
    return {
        "dt_minus_reference_ms": 1e3 * (dt["value"] - ref_dt),
        "dt_minus_reference_sigmas": (dt["value"] - ref_dt) / dt["sigma"],
        "dt_within_reference_tolerance": bool(abs(dt["value"] - ref_dt) <= REFERENCE_DT_TOLERANCE),
        "X_t_minus_reference_mm": (1e3 * d_t).tolist(),
        "X_t_minus_reference_sigmas": (d_t / sig_t).tolist(),
        "X_t_distance_mm": float(1e3 * np.linalg.norm(d_t)),
        "X_rot_minus_reference_deg": float(np.degrees(np.linalg.norm(d_rot))),
        "X_rot_minus_reference_sigmas": (d_rot / sig_r).tolist(),
        "T_base_target_t_minus_reference_mm": (1e3 * T_bt[:3, 3] - np.asarray(ref["T_base_target_t_mm"])).tolist(),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--log", type=Path, default=LOG)
    ap.add_argument("--check", type=Path, default=CHECK)
    ap.add_argument("--json", type=Path, default=REPO / "benchmarks" / "results" / "ethz_stream.json")
    args = ap.parse_args(argv)
    if not args.log.exists():
        raise SystemExit(f"{args.log}: not found (the real ethz stream is not on this machine)")
    t0 = time.perf_counter()
    estimator = estimator_from_log(args.log)  # read and validate, as eyesync solve does
    t_read = time.perf_counter() - t0
    est = estimator.solve()
    t_solve = time.perf_counter() - t0 - t_read
    ref = reference_figures(json.loads(args.check.read_text()))
    cmp = compare(est, ref)
    s = est["stats"]
    dt, X = est["time_offset"], np.asarray(est["T_flange_camera"])
    inflation = s["target_pose_correlation"]["sigma_inflation"]
    figures = {
        "dt_s": dt["value"], "dt_sigma_s": dt["sigma"], "dt_sigma_white_noise_s": dt["sigma"] / inflation,
        "X_t_mm": (1e3 * X[:3, 3]).tolist(), "X_t_sigma_mm": (1e3 * np.asarray(est["hand_eye_sigma"]["trans"])).tolist(),
        "X_rot_sigma_deg": np.degrees(est["hand_eye_sigma"]["rot"]).tolist(),
        "T_base_target_t_mm": (1e3 * np.asarray(est["T_base_target"])[:3, 3]).tolist(),
        "flange_poses": s["flange_poses"], "target_poses": s["target_poses"], "target_poses_used": s["target_poses_used"],
        "residual": s["target_pose_residual"], "correlation": s["target_pose_correlation"],
        "read_validate_s": t_read, "solve_s": t_solve, "lm_s": s["solver"]["seconds"],
        "lm_iterations": s["solver"]["iterations"], "kinematics": est["kinematics"]["model"]["reason"],
    }
    ethz = ethz_time_offset() if ROBOT_CSV.exists() and CAMERA_CSV.exists() else None
    if ethz is not None:
        ethz["eyesync_dt_minus_this_ms"] = 1e3 * (dt["value"] - ethz["contract_dt_s"])
        ethz["eyesync_dt_minus_this_sigmas"] = (dt["value"] - ethz["contract_dt_s"]) / dt["sigma"]
    result = {"meta": run_meta("ethz_stream.py", argv or [], git_describe(), t_read + t_solve),
              "eyesync": figures, "reference": ref, "comparison": cmp, "ethz_time_alignment": ethz}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, result)

    mm = lambda v: "(" + ", ".join(f"{x:.1f}" for x in v) + ")"  # noqa: E731
    print(f"{args.log.name}: {s['flange_poses']} flange poses, {s['target_poses']} board poses "
          f"({s['target_poses_used']} used)")
    print(f"dt      = {1e3 * dt['value']:+.1f} +- {1e3 * dt['sigma']:.1f} ms   reference {1e3 * ref['dt_s']:+.1f} "
          f"+- {1e3 * REFERENCE_DT_TOLERANCE:.0f} ms   difference {cmp['dt_minus_reference_ms']:+.1f} ms "
          f"({cmp['dt_minus_reference_sigmas']:+.1f} sigma)")
    if ethz is not None:
        print(f"dt of hand_eye_calibration's own time alignment {1e3 * ethz['contract_dt_s']:+.1f} ms (a whole number "
              f"of its {1e3 * ethz['step_s']:.1f}-ms steps from the streams' starts)   eyesync minus it "
              f"{ethz['eyesync_dt_minus_this_ms']:+.1f} ms ({ethz['eyesync_dt_minus_this_ms'] / (1e3 * ethz['step_s']):+.2f}"
              f" of a step)")
    else:
        print(f"(the ethz CSVs are not at {STREAM}: no comparison with its own time alignment)")
    print(f"X t     = {mm(figures['X_t_mm'])} +- {mm(figures['X_t_sigma_mm'])} mm   reference {mm(ref['X_t_mm'])} mm"
          f"   difference {mm(cmp['X_t_minus_reference_mm'])} mm = "
          f"{mm(cmp['X_t_minus_reference_sigmas'])} sigma")
    print(f"X rot   sigma {mm(figures['X_rot_sigma_deg'])} deg, {cmp['X_rot_minus_reference_deg']:.2f} deg from the "
          f"reference")
    print(f"T_base_target t = {mm(figures['T_base_target_t_mm'])} mm   reference {mm(ref['T_base_target_t_mm'])} mm "
          f"(its spread over views {ref['T_base_target_spread_pos_mm']:.1f} mm)")
    r, c = s["target_pose_residual"], s["target_pose_correlation"]
    print(f"residual rms {np.degrees(r['rms_rot_rad']):.2f} deg, {1e3 * r['rms_trans_m']:.2f} mm "
          f"(chi2 per component {r['chi2_per_component']:.2f}); correlated over "
          f"{c['integrated_autocorrelation_time_images']:.0f} images: sigmas x{inflation:.1f}")
    print(f"time: read + validate {t_read:.2f} s, solve {t_solve:.2f} s (LM {s['solver']['seconds']:.2f} s, "
          f"{s['solver']['iterations']} iterations)")
    print(f"kinematics: {figures['kinematics']}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
