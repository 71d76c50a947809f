"""Planned board views against random ones: X's translation error and the Cramer-Rao bounds.

On the simulated KR6 R900 with the Table-2 kinematic errors (``simdata.board``, ``robot="table2"``),
the Setup publishing the nominal DH, 1 px of corner noise, 20 views per solve. Per seed, three view
sets, each simulated with the same noise streams and solved with eyesync's defaults (kinematics auto):

- ``random``: simdata's own 20 random views (``view_pool``);
- ``planned``: 20 views from ``service.planning`` with no views so far (X from the Setup's
  hand_eye_prior, the board pose given: the true one), its default criterion (X and the identifiable
  corrections);
- ``planned_x``: the same with the criterion on X alone (``PlanConfig(criterion="x")``);
- ``planned_xt``: the same with the trace of X's translation covariance (A-optimal for U_T,
  ``PlanConfig(criterion="x_translation")``);
- ``5+15``: simdata's first 5 random views, solved, then 15 planned from that solve (X, board pose and
  kinematic corrections from the 5 views: the ``eyesync plan --log`` path).

Reported per set: U_T (mean translation error of X, mm), its RMSE, the CRB of eyesync's model and the
CRB with exactly known kinematics (``service.crb``, as ``benchmarks/handeye_sensitivity.py``), and the
planner's criterion (log det) of each set on the same linearization.

``python benchmarks/view_planning.py [--seeds 5]`` (about 10 s of CPU per seed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "benchmarks"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

N_VIEWS = 20
PIXEL_SIGMA = 1.0
DEFAULT_JSON = REPO / "benchmarks/results/view_planning.json"


def _solve(scenario):
    from eyesync.clients.demo import hand_eye_errors
    from eyesync.service.estimator import Estimator
    from eyesync.simdata.board import simulate_board

    sim = simulate_board(scenario)
    est = Estimator()
    for topic, _, payload in sim.messages:
        est.add(topic, payload)
    e = est.solve()
    X_true = np.asarray(sim.truth["T_flange_camera"])
    err = hand_eye_errors(np.asarray(e["T_flange_camera"]), X_true) if e["T_flange_camera"] is not None else (np.nan,) * 2
    crb = _crbs(est, e, sim.truth)
    return {"U_T_mm": err[1], "U_R": err[0], "crb_model_T_mm": crb["model"], "crb_fixed_T_mm": crb["fixed"],
            "model": e["kinematics"]["model"]["kind"], "q": sim.truth["q_true"], "est": est}


def _crbs(est, estimate: dict, truth: dict) -> dict:
    """RMS translation error (mm) the CRB allows: with the corrections the solve fitted, and with exact kinematics.

    (``handeye_sensitivity.crb_errors`` bounds the model with every candidate correction, the unidentifiable
    ones under their priors included: with kinematics auto that is not the model the solve fitted.)
    """
    from eyesync.factors.kinematics import KR6_R900_NOMINAL, Robot
    from handeye_sensitivity import dh_corrections
    from eyesync.service.crb import expected_errors, hand_eye_crb

    spec = est.spec()
    names = spec.robot.param_names
    fitted = tuple(names.index(n) for n in estimate["kinematics"]["parameters"]["indices"])
    true_robot = Robot.from_dh(truth["true_dh"])
    args = (est.board_views()[0], np.asarray(truth["T_flange_camera"]), np.asarray(truth["T_base_target"]),
            [true_robot.fk(np.asarray(q)) for q in truth["q_true"]], dh_corrections(true_robot, KR6_R900_NOMINAL))
    model = dataclasses.replace(spec, kinematics="dh", params=fitted)
    fixed = dataclasses.replace(spec, kinematics="fixed", params=None)
    return {"model": expected_errors(hand_eye_crb(model, *args))[1] * 1e3,
            "fixed": expected_errors(hand_eye_crb(fixed, *args))[1] * 1e3}


def run_seed(seed: int, n_candidates: int) -> dict:
    from eyesync.service.planning import PlanConfig, criterion_with, plan_views, planning_state, views_information
    from eyesync.simdata.board import T_BASE_TARGET_TRUE, BoardScenario, board_object_points

    base = BoardScenario(robot="table2", n_views=N_VIEWS, pixel_sigma=PIXEL_SIGMA, seed=seed)
    p = board_object_points()
    cfg = PlanConfig(n_candidates=n_candidates)
    out = {"seed": seed}
    t0 = time.perf_counter()
    random = _solve(base)
    out["random"] = {k: v for k, v in random.items() if k not in ("q", "est")}

    spec = random["est"].spec()
    state = planning_state(spec, [], T_BASE_TARGET_TRUE, cfg)
    plan = plan_views(state, p, N_VIEWS, cfg, np.random.default_rng(seed))
    q_plan = [v.q for v in plan.views]
    planned = _solve(dataclasses.replace(base, q_views=np.array(q_plan)))
    out["planned"] = {k: v for k, v in planned.items() if k not in ("q", "est")}
    # the criterion of both sets, on the planner's linearization and identifiable set
    out["log_det"] = {"random": criterion_with(state, views_information(state, random["q"], p), plan.selected),
                      "planned": float(plan.log_det[-1])}
    out["planned"]["predicted_sigma_T_mm"] = float(np.linalg.norm(plan.sigma_after["trans"]) * 1e3)
    out["planned"]["plan_s"] = plan.seconds
    plan_x = plan_views(state, p, N_VIEWS, dataclasses.replace(cfg, criterion="x"), np.random.default_rng(seed))
    planned_x = _solve(dataclasses.replace(base, q_views=np.array([v.q for v in plan_x.views])))
    out["planned_x"] = {k: v for k, v in planned_x.items() if k not in ("q", "est")}
    out["planned_x"]["predicted_sigma_T_mm"] = float(np.linalg.norm(plan_x.sigma_after["trans"]) * 1e3)
    plan_xt = plan_views(state, p, N_VIEWS, dataclasses.replace(cfg, criterion="x_translation"),
                         np.random.default_rng(seed))
    planned_xt = _solve(dataclasses.replace(base, q_views=np.array([v.q for v in plan_xt.views])))
    out["planned_xt"] = {k: v for k, v in planned_xt.items() if k not in ("q", "est")}
    out["planned_xt"]["predicted_sigma_T_mm"] = float(np.linalg.norm(plan_xt.sigma_after["trans"]) * 1e3)

    # 5 random views, solved; 15 planned from there
    first = _solve(dataclasses.replace(base, n_views=5))
    est5 = first["est"]
    state5 = planning_state(est5.spec(), est5.board_views()[0], None, cfg)
    plan5 = plan_views(state5, p, N_VIEWS - 5, cfg, np.random.default_rng(seed))
    mixed = _solve(dataclasses.replace(base, q_views=np.array(list(first["q"]) + [v.q for v in plan5.views])))
    out["5+15"] = {k: v for k, v in mixed.items() if k not in ("q", "est")}
    out["seconds"] = time.perf_counter() - t0
    return out


def _rms(x) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.nanmean(x**2)))


def summarize(trials: list[dict]) -> dict:
    out = {}
    for kind in ("random", "planned", "planned_x", "planned_xt", "5+15"):
        u = [t[kind]["U_T_mm"] for t in trials]
        out[kind] = {"U_T_mm": float(np.nanmean(u)), "rmse_T_mm": _rms(u),
                     "crb_model_T_mm": _rms([t[kind]["crb_model_T_mm"] for t in trials]),
                     "crb_fixed_T_mm": _rms([t[kind]["crb_fixed_T_mm"] for t in trials]),
                     "models": sorted({t[kind]["model"] for t in trials})}
    out["log_det"] = {k: float(np.mean([t["log_det"][k] for t in trials])) for k in ("random", "planned")}
    for kind in ("planned", "planned_x", "planned_xt"):
        out[kind]["predicted_sigma_T_mm"] = _rms([t[kind]["predicted_sigma_T_mm"] for t in trials])
        out[kind]["U_T_mm_per_seed"] = [round(t[kind]["U_T_mm"], 4) for t in trials]
    out["random"]["U_T_mm_per_seed"] = [round(t["random"]["U_T_mm"], 4) for t in trials]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--candidates", type=int, default=1500)
    ap.add_argument("--json", default=str(DEFAULT_JSON))
    args = ap.parse_args(argv)
    from provenance import git_describe, machine

    t0 = time.perf_counter()
    trials = [run_seed(s, args.candidates) for s in range(args.seeds)]
    summary = summarize(trials)
    for t in trials:
        print(json.dumps({k: t[k] for k in ("seed", "random", "planned", "planned_x", "planned_xt", "5+15", "log_det")}))
    print(json.dumps(summary, indent=1))
    result = {"meta": {"command": " ".join(["python", "benchmarks/view_planning.py"] + (argv or sys.argv[1:])),
                       "git": git_describe(), "machine": machine(), "seconds": round(time.perf_counter() - t0, 1)},
              "summary": summary, "trials": trials}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
