"""The kinematic model of a board calibration: which DH corrections to fit, chosen by the data.

Three nested models (``graph.KINEMATIC_MODES``): "fixed" trusts the Setup's kinematics, "offsets" fits
the joints' zero offsets, "dh" every DH parameter. Within a model only the identifiable parameters are
fitted (``factors.identifiability``): a first fit with every candidate under its prior gives their
posterior; pivoted QR on the data's information picks the set the data determine; the rest are held at
the Setup's values (the gauge) and the fit is repeated with the chosen set alone. So the published robot
(``Estimate.kinematics``) is exactly the one X was fitted with, and no direction the data cannot see
is used and then hidden.

With ``kinematics="auto"`` (the default, and what an absent ``robot.kinematic_sigma`` asks for) the model
with the largest Laplace-approximated evidence wins:
``log Z = -E(x*) - 1/2 log det H(x*) - sum_j log sigma_j + const``, with ``E`` the graph's error at the
solution (priors included), ``H`` the information of every unknown and ``sigma_j`` the prior sigmas of the
fitted corrections: more parameters must pay for their Occam factor with a better fit.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import gtsam
import numpy as np

from eyesync.factors.gaussian import others
from eyesync.factors.identifiability import Identifiability, data_information, identifiable_subset
from eyesync.service.graph import (OFFSETS_KEY, BoardStart, BoardView, MovingView, Problem, ProblemSpec, board_start,
                           build_board_problem, candidate_params, correction_prior_sigmas, kinematic_params)
from eyesync.service.solver import DenseMarginals, SolveInfo, levenberg_marquardt, marginals

log = logging.getLogger(__name__)

CANDIDATE_ITERATIONS = 10  # LM steps of the all-candidates solve that decides the identifiable set
BOARD_REL_TOL = 1e-6  # LM relative error decrease at which a board fit stops (_solve)


@dataclass
class BoardFit:
    """A solved board problem and the kinematic model it was solved with.

    ``model`` is JSON-ready: what was fitted and why (``Estimate.kinematics.model``).
    ``names`` names the combination each entry of ``OFFSETS_KEY`` estimates.
    """

    spec: ProblemSpec
    problem: Problem
    values: gtsam.Values
    marginals: DenseMarginals | None
    info: SolveInfo | None
    model: dict
    names: tuple[str, ...] = ()


def log_evidence(fit: BoardFit) -> float:
    """Laplace-approximated log evidence of a solved fit (up to a constant common to all models)."""
    sig = fit.problem.prior_sigmas.get(OFFSETS_KEY, np.zeros(0))
    return float(-fit.problem.graph.error(fit.values) - 0.5 * fit.marginals.log_det_information
                 - np.sum(np.log(sig)))


def _solve(spec: ProblemSpec, views, moving, joints, warm: gtsam.Values | None,
           max_iterations: int = 100, corrections: np.ndarray | None = None, *,
           start: BoardStart | None = None) -> BoardFit:
    """LM from ``warm`` (and the kinematic ``corrections`` of ``spec.params``, when given).

    Relative tolerance 1e-6 of the error: a further decrease of 0.1 % of a chi-square of ~2600 moves no
    estimate by more than ~1e-5 of its sigma (20 views), and it halved the iterations of the "fixed" fit.
    """
    problem = build_board_problem(spec, views, moving, joints, start=start)
    if warm is not None:
        copy_values(problem.values, warm)
    if corrections is not None:
        problem.values.update(OFFSETS_KEY, np.asarray(corrections, dtype=float))
    if not (views or moving):
        return BoardFit(spec, problem, problem.values, marginals(problem.graph, problem.values), None, {})
    values, info = levenberg_marquardt(problem.graph, problem.values, max_iterations=max_iterations,
                                       rel_tol=BOARD_REL_TOL)
    return BoardFit(spec, problem, values, marginals(problem.graph, values), info, {})


def copy_values(dst: gtsam.Values, src: gtsam.Values) -> None:
    """Warm start: every variable of ``dst`` that ``src`` holds too, but the kinematic corrections
    (their layout differs between models)."""
    for key in dst.keys():
        if key == OFFSETS_KEY or not src.exists(key):
            continue
        try:
            dst.update(key, src.atPose3(key))
        except RuntimeError:
            dst.update(key, src.atVector(key))


def _on_gauge(fit: BoardFit, selected: tuple[int, ...]) -> tuple[gtsam.Values, np.ndarray | None]:
    """The start of the chosen set's solve: the all-candidates fit with the left-out corrections at the gauge (0).

    Every other unknown moves to its posterior mean given that (``DenseMarginals.conditional_shift``): each
    view's flange follows FK through its joint noise, held ~1000x tighter than the images hold it, so
    with the left-out corrections merely zeroed the solve began at an error of 5e4-6e4 against a final
    ~3600 (offsets) and ~930 (dh) and took 10 and 9 LM steps; from the conditional mean it takes 2 (20 views).
    Returns the start and the chosen corrections (``OFFSETS_KEY``'s new layout), or none when none is chosen.
    """
    c = fit.values.atVector(OFFSETS_KEY)
    left_out = others(selected, len(c))
    start = fit.values
    if len(left_out):
        start = fit.values.retract(fit.marginals.conditional_shift(OFFSETS_KEY, left_out, -c[left_out]))
    return start, (start.atVector(OFFSETS_KEY)[list(selected)] if selected else None)


def _fit_model(spec: ProblemSpec, mode: str, views, moving, joints, warm, min_information: float,
               start: BoardStart | None = None) -> BoardFit:
    """One kinematic model: every candidate under its prior, then the identifiable set alone.

    ``start``: ``graph.board_start`` of these views, shared by every problem built for them."""
    spec = dataclasses.replace(spec, kinematics=mode, params=None)
    cand = kinematic_params(spec)
    # A few steps near the optimum give the covariance the choice needs, and the identifiable set alone is
    # then solved to convergence. (With the robust rows reporting w s^2 / 2 instead of the kernel's cost,
    # LM crawled here: 57 iterations, 2.3 s for 20 views and 24 DH parameters; now 5-7 steps.)
    fit = _solve(dataclasses.replace(spec, params=cand), views, moving, joints, warm,
                 max_iterations=CANDIDATE_ITERATIONS if cand else 100, start=start)
    if not cand:
        fit.model = {"kind": "fixed", "fitted": [], "gauge": {}}
        return fit
    sig = correction_prior_sigmas(spec, cand)
    names = spec.robot.param_names
    ident: Identifiability = identifiable_subset(
        data_information(fit.marginals.marginalCovariance(OFFSETS_KEY), sig), tuple(names[i] for i in cand), sig,
        min_information)
    chosen = tuple(cand[k] for k in ident.selected)
    not_candidates = [names[i] for i in candidate_params(spec.robot, mode) if i not in cand]
    gauge = dict(ident.gauge)
    gauge.update({name: "declared exact by robot.kinematic_sigma (0)" for name in not_candidates})
    if chosen != cand or not fit.info.converged:
        warm, c0 = _on_gauge(fit, ident.selected)
        fit = _solve(dataclasses.replace(spec, params=chosen), views, moving, joints, warm, corrections=c0,
                     start=start)
    fit.model = {"kind": mode if chosen else "fixed", "fitted": [names[i] for i in chosen], "gauge": gauge}
    fit.names = ident.names
    return fit


def fit_board(spec: ProblemSpec, views: list[BoardView], moving: list[MovingView] = (),
              joints: tuple[np.ndarray, np.ndarray] | None = None, min_information: float = 3.0) -> BoardFit:
    """Solve the board problem with the kinematic model ``spec.kinematics`` asks for (or the data choose).

    ``min_information``: the scaled information a parameter must add to be fitted (3: the data at least
    halve its prior sigma; ``EstimatorConfig.undetermined_ratio`` 0.5).
    """
    solvable = bool(views or moving)
    if spec.kinematics != "auto" or not solvable:
        mode = spec.kinematics if solvable else "fixed"
        fit = _fit_model(spec, mode, views, moving, joints, None, min_information)
        fit.model["criterion"] = ("no board views: nothing to fit" if not solvable
                                  else f"asked for (kinematics = {spec.kinematics!r})")
        return fit
    start = board_start(spec, views, moving)  # the five problems below start alike
    fits = {"fixed": _fit_model(spec, "fixed", views, moving, joints, None, min_information, start)}
    warm = fits["fixed"].values
    for mode in ("offsets", "dh"):
        fits[mode] = _fit_model(spec, mode, views, moving, joints, warm, min_information, start)
    evidence = {mode: log_evidence(f) for mode, f in fits.items()}
    best = max(evidence, key=evidence.get)
    # Nested models that ended up with the same fitted set are the same model: keep the simplest.
    for mode in ("fixed", "offsets", "dh"):
        if fits[mode].model["fitted"] == fits[best].model["fitted"]:
            best = mode
            break
    fit = fits[best]
    ranked = sorted(evidence, key=evidence.get, reverse=True)
    margin = evidence[best] - max((evidence[m] for m in evidence if fits[m].model["fitted"] != fit.model["fitted"]),
                                  default=evidence[best])
    fit.model["criterion"] = "Laplace-approximated evidence (largest wins)"
    fit.model["log_evidence"] = {m: round(evidence[m], 3) for m in ranked}
    fit.model["reason"] = (f"{best!r}: its evidence beats the next model's by {margin:.1f} nats"
                           if margin > 0 else f"{best!r}: the simplest of the models with equal fits")
    log.info("kinematic model %s (evidence %s)", best, fit.model["log_evidence"])
    return fit
