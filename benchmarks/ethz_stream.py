"""A real robot-arm stream of flange poses and board poses: ``eyesync solve`` against the reference fits.

The log (``shared/real/inputs/ethz_stream_v2.mcap``: ETH ASL hand_eye_calibration, a real arm with an
SR300, 56 s of continuous motion) is contract v2: ``flange_pose`` at 50 Hz, ``camera/target_pose`` at
30 Hz, a Setup without a robot. It has no ground truth. Its check file holds reference fits made beside
the data: the lag from an AX = XB rotation misfit over a lag grid (contract dt = -lag, +-~10 ms) and
OpenCV Daniilidis on a 1 s subsample at that lag. This script solves the log exactly as ``eyesync solve``
does (``service.batch.solve_log``), prints dt and X with their sigmas and compares them with those
figures; nothing of the reference method is redone here.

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
    result = {"meta": run_meta("ethz_stream.py", argv or [], git_describe(), t_read + t_solve),
              "eyesync": figures, "reference": ref, "comparison": cmp}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.json, result)

    mm = lambda v: "(" + ", ".join(f"{x:.1f}" for x in v) + ")"  # noqa: E731
    print(f"{args.log.name}: {s['flange_poses']} flange poses, {s['target_poses']} board poses "
          f"({s['target_poses_used']} used)")
    print(f"dt      = {1e3 * dt['value']:+.1f} +- {1e3 * dt['sigma']:.1f} ms   reference {1e3 * ref['dt_s']:+.1f} "
          f"+- {1e3 * REFERENCE_DT_TOLERANCE:.0f} ms   difference {cmp['dt_minus_reference_ms']:+.1f} ms "
          f"({cmp['dt_minus_reference_sigmas']:+.1f} sigma)")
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
