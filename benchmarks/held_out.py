"""Held-out prediction on real static views: calibrate on some, predict the corners of the others.

Real data have no ground truth, so a calibration is judged by what a client of its Estimate can do with
it: FK of the calibrated robot (``Estimate.kinematics``), ``T_flange_camera``, ``T_base_target`` and the
intrinsics predict each held-out view's corners, compared with the detected ones. Shared by
``real_handeye.py`` (JAKA Zu7) and ``real_franka.py`` (Franka Panda).

A view is ``{"q": (n,) rad, "corners": (N, 2) px, "object_points": (N, 3) m}``.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from eyesync.factors.kinematics import Robot
from eyesync.service.estimator import Estimator, EstimatorConfig
from eyesync.service.messages import parse

OPENCV_METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
MODELS = ("auto", "fixed", "offsets", "dh")


def setup_robot(setup: dict):
    """The Setup's robot as eyesync parses it (DH of any convention, or a URDF chain)."""
    return parse("setup", setup).robot


def messages(setup: dict, views: list[dict]) -> list[tuple[str, dict]]:
    """The contract messages of static views: each view's joints held for 1 s at 100 Hz, the image mid-way."""
    out: list[tuple[str, dict]] = [("setup", setup)]
    seq = 0
    for k, v in enumerate(views):
        t = 10.0 + 2.0 * k
        for s in np.arange(-0.5, 0.5001, 0.01):
            out.append(("joint_states", {"stamp": t + s, "seq": seq, "position": np.asarray(v["q"]).tolist()}))
            seq += 1
        out.append(("camera/target", {"stamp": t, "seq": k, "corners": np.asarray(v["corners"]).tolist(),
                                      "object_points": np.asarray(v["object_points"]).tolist()}))
    return out


def solve(setup: dict, views: list[dict], kinematics: str, config: dict | None = None) -> dict:
    """The Estimate of static views; ``config``: more ``EstimatorConfig`` fields."""
    est = Estimator(EstimatorConfig(kinematics=kinematics, **(config or {})))
    for topic, msg in messages(setup, views):
        if not est.add(topic, msg):
            raise RuntimeError(f"rejected {topic}: {est.rejections.as_dict()}")
    return est.solve()


def calibrated_robot(estimate: dict, setup: dict):
    """The robot of ``Estimate.kinematics``: its DH table when it has one, else the Setup's robot with the
    fitted corrections of ``kinematics.parameters`` (a URDF chain)."""
    kin = estimate["kinematics"]
    if "dh" in kin:
        return Robot.from_dh(kin["dh"], kin.get("convention", "standard"), kin.get("T_last_flange"))
    robot = setup_robot(setup)
    delta = np.zeros(robot.n_params)
    names = list(robot.param_names)
    for name, v in zip(kin["parameters"]["indices"], kin["parameters"]["value"]):
        delta[names.index(name)] = v
    return robot.with_dh_corrections(delta)


def predict(estimate: dict, setup: dict, view: dict) -> np.ndarray:
    """Corners (N, 2) px of a view predicted from the Estimate alone, as a contract client computes them.

    ``setup``: the Setup the Estimate was solved with (an answer may carry its own under ``"_setup"``).
    """
    setup = estimate.get("_setup", setup)
    robot = calibrated_robot(estimate, setup) if "kinematics" in estimate else setup_robot(setup)
    T_base_camera = robot.fk(np.asarray(view["q"])) @ np.array(estimate["T_flange_camera"])
    T_ct = np.linalg.solve(T_base_camera, np.array(estimate["T_base_target"]))
    rvec, _ = cv2.Rodrigues(T_ct[:3, :3])
    K, dist = np.array(estimate["intrinsics"]["K"]), np.array(estimate["intrinsics"]["dist"])
    return cv2.projectPoints(np.asarray(view["object_points"], dtype=float), rvec, T_ct[:3, 3], K,
                             dist)[0].reshape(-1, 2)


def board_poses_pnp(setup: dict, views: list[dict]) -> list[np.ndarray]:
    K, dist = np.array(setup["camera"]["K"]), np.array(setup["camera"]["dist"])
    out = []
    for v in views:
        _, rvec, tvec = cv2.solvePnP(np.asarray(v["object_points"], dtype=float), np.asarray(v["corners"], dtype=float),
                                     K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        out.append(T)
    return out


def with_mean_board_pose(setup: dict, views: list[dict], X: np.ndarray) -> dict:
    """An Estimate-shaped answer for a given X: the Setup's robot and intrinsics, the board pose averaged."""
    robot = setup_robot(setup)
    T_bt = [robot.fk(np.asarray(v["q"])) @ X @ T for v, T in zip(views, board_poses_pnp(setup, views))]
    mean = np.eye(4)
    mean[:3, :3] = Rotation.from_matrix([T[:3, :3] for T in T_bt]).mean().as_matrix()
    mean[:3, 3] = np.mean([T[:3, 3] for T in T_bt], axis=0)
    return {"T_flange_camera": X.tolist(), "T_base_target": mean.tolist(),
            "intrinsics": {"K": setup["camera"]["K"], "dist": setup["camera"]["dist"]}}


def opencv_estimate(setup: dict, views: list[dict], method: str) -> dict:
    """One OpenCV hand-eye method on the Setup robot's FK and PnP board poses, the board pose averaged."""
    robot = setup_robot(setup)
    T_bf = [robot.fk(np.asarray(v["q"])) for v in views]
    T_ct = board_poses_pnp(setup, views)
    R, t = cv2.calibrateHandEye([T[:3, :3] for T in T_bf], [T[:3, 3] for T in T_bf],
                                [T[:3, :3] for T in T_ct], [T[:3, 3] for T in T_ct],
                                method=getattr(cv2, f"CALIB_HAND_EYE_{method}"))
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t.ravel()
    return with_mean_board_pose(setup, views, X)


def folds(n: int, k: int, seed: int) -> list[np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    return [np.sort(order[i::k]) for i in range(k)]


def cross_validate(setup: dict, views: list[dict], n_folds: int, seed: int, extra: dict | None = None,
                   log=print) -> dict:
    """K-fold held-out RMS (px) per method, X's fold-to-fold translation spread, the model auto chose.

    ``extra``: name -> function(train views) -> Estimate-shaped answer, for more methods (one solved with
    another Setup carries it under ``"_setup"``).
    """
    methods = [f"eyesync {m}" for m in MODELS] + [f"opencv {m}" for m in OPENCV_METHODS] + list(extra or {})
    sq = {m: [] for m in methods}
    per_fold = {m: [] for m in methods}
    X_t = {m: [] for m in methods}
    chosen = []
    for f, test in enumerate(folds(len(views), n_folds, seed)):
        held = set(test.tolist())
        train = [v for i, v in enumerate(views) if i not in held]
        answers = {f"eyesync {m}": solve(setup, train, m) for m in MODELS}
        answers.update({f"opencv {m}": opencv_estimate(setup, train, m) for m in OPENCV_METHODS})
        answers.update({name: fn(train) for name, fn in (extra or {}).items()})
        auto = answers["eyesync auto"]["kinematics"]
        chosen.append({"model": auto["model"].get("kind"), "fitted": auto["parameters"]["names"]})
        for m, est in answers.items():
            err = np.concatenate([predict(est, setup, views[i]) - np.asarray(views[i]["corners"]) for i in test])
            sq[m].append(np.sum(err**2, axis=1))
            per_fold[m].append(float(np.sqrt(np.mean(np.sum(err**2, axis=1)))))
            X_t[m].append(np.array(est["T_flange_camera"])[:3, 3] * 1e3)
        log(f"fold {f + 1}/{n_folds}: " + ", ".join(f"{m} {per_fold[m][-1]:.2f}" for m in methods))
    rows = {}
    for m in methods:
        t = np.array(X_t[m])
        rows[m] = {"heldout_rms_px": float(np.sqrt(np.mean(np.concatenate(sq[m])))), "per_fold_rms_px": per_fold[m],
                   "X_t_mean_mm": t.mean(axis=0).tolist(), "X_t_fold_spread_mm": float(np.sqrt(np.sum(t.std(axis=0) ** 2)))}
    return {"views": len(views), "folds": n_folds, "seed": seed, "methods": rows, "auto_choice_per_fold": chosen}


def x_translation_mm(estimate: dict) -> np.ndarray:
    return np.array(estimate["T_flange_camera"])[:3, 3] * 1e3


def jackknife_x_spread(setup: dict, views: list[dict], kinematics: str, config: dict | None = None,
                       log=print) -> dict:
    """Leave-one-view-out jackknife of X's translation: ``sqrt((n-1)/n sum |t_(i) - mean|^2)`` (mm).

    The jackknife's standard error of the all-views X, and one number per method: a K-fold spread
    depends on how the views fall into folds (``fold_spread_over_partitions``). Also the
    leave-one-view-out RMS (px) of the held-out views' corners.
    """
    t = []
    sq = []
    for i in range(len(views)):
        est = solve(setup, [v for j, v in enumerate(views) if j != i], kinematics, config)
        t.append(x_translation_mm(est))
        sq.append(np.sum((predict(est, setup, views[i]) - np.asarray(views[i]["corners"])) ** 2, axis=1))
    t, n = np.array(t), len(views)
    sd = np.sqrt((n - 1) / n * np.sum((t - t.mean(axis=0)) ** 2, axis=0))
    log(f"jackknife {kinematics}: X sd {np.round(sd, 2)} mm")
    return {"X_t_jackknife_sd_mm": sd.tolist(), "X_t_jackknife_rss_mm": float(np.linalg.norm(sd)),
            "loo_rms_px": float(np.sqrt(np.mean(np.concatenate(sq))))}


def fold_spread_over_partitions(setup: dict, views: list[dict], n_folds: int, seeds, kinematics: str,
                                config: dict | None = None) -> dict:
    """The K-fold held-out RMS (px) and X fold spread (mm) for several random partitions of the views."""
    rms, spread = [], []
    for seed in seeds:
        sq, t = [], []
        for test in folds(len(views), n_folds, seed):
            held = set(test.tolist())
            est = solve(setup, [v for i, v in enumerate(views) if i not in held], kinematics, config)
            sq += [np.sum((predict(est, setup, views[i]) - np.asarray(views[i]["corners"])) ** 2, axis=1) for i in test]
            t.append(x_translation_mm(est))
        rms.append(float(np.sqrt(np.mean(np.concatenate(sq)))))
        spread.append(float(np.sqrt(np.sum(np.array(t).std(axis=0) ** 2))))
    return {"seeds": list(seeds), "heldout_rms_px": rms, "X_t_fold_spread_mm": spread,
            "mean_heldout_rms_px": float(np.mean(rms)), "mean_X_t_fold_spread_mm": float(np.mean(spread))}


def print_table(result: dict) -> None:
    print(f"\n{'method':26s} {'held-out RMS px':>16s} {'X fold spread mm':>17s}  X t mean (mm)")
    for m, r in result["methods"].items():
        print(f"{m:26s} {r['heldout_rms_px']:16.3f} {r['X_t_fold_spread_mm']:17.2f}  "
              + " ".join(f"{v:7.1f}" for v in r["X_t_mean_mm"]))
    print("auto chose:", [c["model"] for c in result["auto_choice_per_fold"]])
